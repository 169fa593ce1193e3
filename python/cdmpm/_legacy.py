"""Monitors saved by earlier releases, upgraded so that one loader reads them all and scores as they did: format 1
(the first release: flat parameters, no stream state) to the document and arrays of format 2, format 2 to 3
(the temporal features saved as ``"summary"`` were the nonparametric lag ratio, ``"lag_ratio"`` since format 3;
the windows were identified without recentring), format 3 to 4 (the spatial part had no covariates), and on to
format 10 (``upgrade_v4`` to ``upgrade_v9``: the hold-off, the spatial radius, the noise prior, the covariate
taper, the knots' zero-mean prior, the training-only scale and the first-lag share's ARX filter of the release
that wrote them)."""

from __future__ import annotations

import copy
import warnings

import numpy as np

from .errors import DataError
from .identify import Regularization
from .model import SpatialParams


def upgrade_v1(cls, doc: dict, arrays: dict) -> tuple:
    """``(doc, arrays)`` of format 2 for a format-1 monitor (``cls`` is :class:`cdmpm.MismatchMonitor`)."""
    params = dict(doc["params"])
    if isinstance(params.get("init_spatial"), dict):
        params["init_spatial"] = SpatialParams(**params["init_spatial"])
    if isinstance(params.get("regularization"), dict):
        params["regularization"] = Regularization.from_dict(params["regularization"]["priors"])
    params["alpha"] = tuple(params["alpha"])
    params["centres"] = arrays["centres"]
    params["valid_bins"] = arrays.get("valid_bins")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        setup = cls(**params)._setup()
    fitted = dict(doc["fitted"])
    ident = copy.deepcopy(setup.identifier)
    reg = fitted.get("regularization")
    ident.regularization_ = None if reg is None else Regularization.from_dict(reg)
    ident.offsets_ = None
    if "operating_point_y" in arrays:
        ident.offsets_ = (np.asarray(arrays["operating_point_y"], float),
                          np.asarray(arrays["operating_point_u"], float))
    n_bins = fitted.get("n_bins")
    if n_bins is None:
        if ident.offsets_ is None:
            raise DataError("the saved monitor does not record its number of bins")
        n_bins = ident.offsets_[0].size
    ident_doc, ident_arrays = ident.to_dict()
    new_doc = {
        "params": {"bin_width": params["bin_width"], "delay": params["delay"], "window": params["window"],
                   "step": params["step"],
                   "features": [_format_2_features(f.to_dict()) for f in setup.features.values()],
                   "detector": {part: _without(d.get_params(), "covariate_taper") for part, d in
                                setup.detectors.items()},
                   "votes": setup.votes.get_params()},
        "identifier": {**ident_doc, "params": _without(_without(ident_doc["params"], "noise_prior"), "shape_prior")},
        "fitted": {"variance_train": fitted["variance_train"], "n_train_windows": fitted["n_train_windows"],
                   "n_bins": n_bins, "calibration": fitted["calibration"]},
        "state": {"t0": 0, "count": 0, "votes": setup.votes.start(setup.parts).to_dict()},
    }
    new_arrays = {k: v for k, v in arrays.items() if not k.startswith("operating_point_") and k != "valid_bins"}
    new_arrays.update({f"identifier_{k}": v for k, v in ident_arrays.items()})
    new_arrays.update(state_y=np.zeros((0, int(n_bins))), state_u=np.zeros((0, setup.nominal.centres.size)),
                      state_ts=np.zeros(0))
    return new_doc, new_arrays


def _without(params: dict, key: str) -> dict:
    """``params`` without a setting added after format 2 (a later upgrade sets what the file was made with)."""
    return {k: v for k, v in params.items() if k != key}


def _format_2_features(d: dict) -> dict:
    """A feature map's saved form as format 2 wrote it (without the settings added since)."""
    if d["part"] == "spatial":
        d["params"].pop("given_temporal", None)
    return d


def upgrade_v2(doc: dict) -> dict:
    """The document of format 3 for one of format 2 (or 1, upgraded): a temporal part saved with ``kind="summary"``
    was fitted on ``[logit f, ir_d / ir_(d+1)]``, which format 3 calls ``"lag_ratio"``; and its windows were
    identified without recentring (``WindowIdentifier(recentre=False)``), as they go on being."""
    doc = copy.deepcopy(doc)
    doc["identifier"]["params"]["recentre"] = False
    for f in doc["params"]["features"]:
        if f.get("part") == "temporal" and f.get("params", {}).get("kind") == "summary":
            f["params"]["kind"] = "lag_ratio"
    return doc


def upgrade_v3(doc: dict) -> dict:
    """The document of format 4 for one of format 3 (or earlier, upgraded): its spatial part was fitted on the
    spatial features alone, which format 4 calls ``SpatialFeatures(given_temporal=False)``; its default
    noise-onset hold-off was ``ceil(window / step) + 2 + n_average - 1`` windows, which it keeps; and the hold
    held a part whose alarm was raised too (``VoteRule(holdoff_raised=True)``)."""
    doc = copy.deepcopy(doc)
    for f in doc["params"]["features"]:
        if f.get("part") == "spatial":
            f.setdefault("params", {}).setdefault("given_temporal", False)
    params = doc["params"]
    votes = params["votes"]
    votes["holdoff_raised"] = True  # the hold held every process part then
    if votes.get("noise_holdoff") is None:
        window, step = int(params["window"]), int(params["step"])
        votes["noise_holdoff"] = -(-window // step) + 2 + int(votes.get("n_average", 1)) - 1
    return doc


def upgrade_v4(doc: dict) -> dict:
    """The document of format 5 for one of format 4 (or earlier, upgraded): its noise-onset hold-off held a part
    one vote short of its alarm too (``VoteRule(holdoff_started=True)``)."""
    doc = copy.deepcopy(doc)
    doc["params"]["votes"]["holdoff_started"] = True
    return doc


def upgrade_v6(doc: dict) -> dict:
    """The document of format 7 for one of format 6 (or earlier, upgraded): its windows were identified with the
    noise model's prior (``WindowIdentifier(noise_prior=True)``) and its detectors tapered the covariates over
    2.5-3.5 training spreads (``PartDetector(covariate_taper=(2.5, 3.5))``), which the loaded monitor keeps."""
    from .detectors import LEGACY_COVARIATE_TAPER

    doc = copy.deepcopy(doc)
    doc["identifier"]["params"].setdefault("noise_prior", True)
    for params in doc["params"]["detector"].values():
        params.setdefault("covariate_taper", list(LEGACY_COVARIATE_TAPER))
    return doc


def upgrade_v7(doc: dict) -> dict:
    """The document of format 8 for one of format 7 (or earlier, upgraded): its windows were identified with
    zero-mean knot priors (``WindowIdentifier(shape_prior="none")``), which the loaded monitor keeps."""
    doc = copy.deepcopy(doc)
    doc["identifier"]["params"].setdefault("shape_prior", "none")
    return doc


def upgrade_v8(doc: dict) -> dict:
    """The document of format 9 for one of format 8 (or earlier, upgraded): its detectors set their thresholds'
    scale from the training windows alone (``PartDetector(scale="training")``, where a file of a release before
    the scale existed names none), which the loaded monitor keeps."""
    doc = copy.deepcopy(doc)
    for params in doc["params"]["detector"].values():
        params.setdefault("scale", "training")
    return doc


def upgrade_v9(doc: dict) -> dict:
    """The document of format 10 for one of format 9 (or earlier, upgraded): its windows' first-lag share was
    fitted through the ARX fit's noise filter (``WindowIdentifier(share_prefilter="arx")``), which the loaded
    monitor keeps whatever the default becomes."""
    doc = copy.deepcopy(doc)
    doc["identifier"]["params"].setdefault("share_prefilter", "arx")
    return doc


def upgrade_v5(doc: dict) -> dict:
    """The document of format 6 for one of format 5 (or earlier, upgraded): its spatial summary's radius was twice
    the actuator spacing (``MismatchMonitor(local_radius="zones")``), which the loaded monitor keeps."""
    doc = copy.deepcopy(doc)
    doc["params"]["local_radius"] = "zones"
    doc["fitted"]["local_radius"] = None
    return doc
