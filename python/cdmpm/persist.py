"""Saving and loading a :class:`cdmpm.MismatchMonitor`: settings, fitted parts and stream state as JSON plus NPZ.

No pickle: the NPZ holds plain arrays and the JSON the settings, so loading runs nothing from the files. The pair
is written atomically (``cdmpm._store``). Format 2 is written; format 1 (cdmpm 0.1) is read through
``cdmpm._legacy``.
"""

from __future__ import annotations

import copy
import pathlib
import zipfile

import numpy as np

from . import _legacy, _store
from ._validate import check_int, check_positive, refuse_overwrite
from .detectors import Calibration, PartDetector
from .errors import DataError, DimensionError, ParameterError
from .features import feature_from_dict
from .stream import StreamState
from .votes import VoteRule, VoteState
from .windows import WindowIdentifier

FORMAT = "cdmpm.MismatchMonitor"
FORMAT_VERSION = 10
# Version 3: the temporal kind "summary" is [logit f, first-lag share]; what versions 1 and 2 saved as "summary"
# (and fitted their detectors on) is now "lag_ratio", and they load as that. Version 4: the spatial part's features
# end with the temporal summary as covariates by default (SpatialFeatures(given_temporal=True)), the default
# noise hold-off is 2 windows shorter and does not hold a raised alarm; earlier versions load with
# given_temporal=False, their hold-off's length and holdoff_raised=True (cdmpm._legacy.upgrade_v3). Version 5: the
# hold-off leaves a part one vote short of its alarm voting; earlier versions load with holdoff_started=True
# (cdmpm._legacy.upgrade_v4). Version 6: the spatial summary's radius follows the training windows' response
# (MismatchMonitor(local_radius="response"), the fitted radius saved); earlier versions load with "zones", the
# actuator-spacing rule they were fitted with (cdmpm._legacy.upgrade_v5). Version 7: the windows are identified
# without the noise model's prior (WindowIdentifier(noise_prior=False)) and the covariates are tapered over 2-3
# training spreads (PartDetector(covariate_taper=(2.0, 3.0))); earlier versions load with the prior and 2.5-3.5
# (cdmpm._legacy.upgrade_v6). Version 8: the knots' prior is flat along the training period's response shape
# (WindowIdentifier(shape_prior="training"), the shape saved); earlier versions load with zero-mean priors
# (cdmpm._legacy.upgrade_v7). Version 9: a detector's default scale is "auto", which pools the training spread
# with the training windows' standard errors where the part has them (the temporal and alignment parts; the
# calibration records error_ratio); earlier versions load with the scale they name, "training" where they name
# none (cdmpm._legacy.upgrade_v8). Since 0.10 the spatial part has standard errors too (its summary's, given the
# temporal model) and pools under "auto" when fitted; a saved monitor keeps the calibration it was fitted with,
# and windows saved before then have none (WindowEstimate.knot_sums_cov NaN), so the format is unchanged.
# Version 10: the identifier saves the noise filter its windows' first-lag share is fitted through
# (WindowIdentifier(share_prefilter=)); earlier versions load with the ARX fit's filter they used, "arx"
# (cdmpm._legacy.upgrade_v9), so that a later default cannot change how they score.
_READS = (1, 2, 3, 4, 5, 6, 7, 8, 9, FORMAT_VERSION)


def save(mon, path, *, overwrite: bool = False) -> tuple:
    """:meth:`cdmpm.MismatchMonitor.save`."""
    mon._check_fitted()
    setup = mon._setup()
    js, nz = _paths(path)
    for f in (js, nz):
        refuse_overwrite(f, overwrite)
    ident_doc, ident_arrays = mon.identifier_.to_dict()
    st = mon.state_
    doc = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "params": {
            "bin_width": float(mon.bin_width), "delay": int(mon.delay), "window": int(mon.window),
            "step": int(mon.step),
            "features": [f.to_dict() for f in setup.features.values()],
            "detector": {part: d.get_params() for part, d in setup.detectors.items()},
            "votes": setup.votes.get_params(),
            "n_jobs": None if mon.n_jobs is None else int(mon.n_jobs),
            "local_radius": mon.local_radius if isinstance(mon.local_radius, str) else float(mon.local_radius),
        },
        "identifier": ident_doc,
        "fitted": {
            "variance_train": mon.variance_train_,
            "n_train_windows": mon.n_train_windows_,
            "n_bins": mon.n_bins_,
            "local_radius": float(mon.local_radius_),
            "calibration": {part: None if d.calibration_ is None else d.calibration_.to_dict()
                            for part, d in mon.detectors_.items()},
        },
        "state": {"t0": st.t0, "count": st.count, "votes": st.votes.to_dict()},
    }
    arrays = {"centres": setup.nominal.centres, **{f"identifier_{k}": v for k, v in ident_arrays.items()},
              "state_y": st.y, "state_u": st.u, "state_ts": st.ts}
    for part, d in mon.detectors_.items():
        arrays.update(d.model_.arrays(part))
    _store.write_pair(js, nz, doc, arrays)
    return js, nz


def load(cls, path):
    """Read a monitor written by :func:`save` (``cls`` is :class:`cdmpm.MismatchMonitor` or a subclass)."""
    js, nz = _paths(path)
    for f in (js, nz):
        if not f.exists():
            raise FileNotFoundError(f"no saved monitor file at {f}")
    doc = _store.read_document(js, nz)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DataError(f"{js} is not a saved MismatchMonitor")
    version = doc.get("version")
    if version not in _READS:
        raise DataError(f"{js} has format version {version!r}; this cdmpm reads versions {_READS}")
    try:
        with open(nz, "rb") as fh:  # opened here so that it is closed even when numpy fails to read it
            npz = np.load(fh, allow_pickle=False)
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise DataError(f"{nz} is a single array, not a saved MismatchMonitor's array file")
            arrays = {k: npz[k] for k in npz.files}
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataError(f"{nz} is not a saved MismatchMonitor's array file: {exc}") from None
    try:
        if version == 1:
            doc, arrays = _legacy.upgrade_v1(cls, doc, arrays)
        elif "npz_sha256" not in doc:
            raise DataError(f"{js} does not record the SHA-256 of its NPZ file")
        if version < 3:
            doc = _legacy.upgrade_v2(doc)
        if version < 4:
            doc = _legacy.upgrade_v3(doc)
        if version < 5:
            doc = _legacy.upgrade_v4(doc)
        if version < 6:
            doc = _legacy.upgrade_v5(doc)
        if version < 7:
            doc = _legacy.upgrade_v6(doc)
        if version < 8:
            doc = _legacy.upgrade_v7(doc)
        if version < 9:
            doc = _legacy.upgrade_v8(doc)
        if version < 10:
            doc = _legacy.upgrade_v9(doc)
        return _load_v2(cls, doc, arrays, js, nz)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        if isinstance(exc, (DataError, ParameterError, DimensionError)):
            raise DataError(f"{js} holds an invalid saved monitor: {exc}") from None
        raise DataError(f"{js} is not a valid saved MismatchMonitor: {type(exc).__name__}: {exc}") from None


def _load_v2(cls, doc, arrays, js, nz):
    params = doc["params"]
    unknown = set(params) - {"bin_width", "delay", "window", "step", "features", "detector", "votes",
                           "n_jobs", "local_radius"}
    if unknown:
        raise DataError(f"unknown parameters {sorted(unknown)}")
    features = {}
    for d in params["features"]:
        f = feature_from_dict(d)
        features[f.name] = f
    unknown = set(params["detector"]) - set(features)
    if unknown:
        raise DataError(f"detectors for unknown parts {sorted(unknown)}")
    # (JSON keeps the taper's pair as a list)
    detector = {part: PartDetector(**{k: tuple(v) if k == "covariate_taper" else v for k, v in kw.items()})
                for part, kw in params["detector"].items()}
    ident_arrays = {k[len("identifier_"):]: v for k, v in arrays.items() if k.startswith("identifier_")}
    identifier = WindowIdentifier.from_dict(doc["identifier"], ident_arrays)
    mon = cls(centres=arrays["centres"], bin_width=params["bin_width"], delay=params["delay"],
              window=params["window"], step=params["step"], identifier=copy.deepcopy(identifier),
              features=features, detector=detector, votes=VoteRule(**params["votes"]),
              n_jobs=params.get("n_jobs"),  # files of 0.2.0 have no n_jobs
              local_radius=params["local_radius"])
    fitted = doc["fitted"]
    if fitted["local_radius"] is not None:
        mon.local_radius_ = check_positive(fitted["local_radius"], "fitted.local_radius")
    setup = mon._setup()  # (with the fitted radius)
    mon.local_radius_ = setup.nominal.local_radius
    mon.identifier_ = identifier
    mon.variance_train_ = check_positive(fitted["variance_train"], "fitted.variance_train")
    mon.n_train_windows_ = check_int(fitted["n_train_windows"], "fitted.n_train_windows", minimum=1)
    mon.n_bins_ = check_int(fitted["n_bins"], "fitted.n_bins", minimum=1)
    _attach_detectors(mon, setup, arrays, fitted["calibration"], js, nz)
    _check_offsets(mon, setup, nz)
    st = doc["state"]
    votes = VoteState.from_dict(st["votes"])
    if set(votes.votes) != set(setup.parts):
        raise DataError(f"{js}: the stream state has votes of parts {sorted(votes.votes)}, not {setup.parts}")
    y, u, ts = (np.asarray(arrays["state_y"], float), np.asarray(arrays["state_u"], float),
                np.asarray(arrays["state_ts"], float))
    n_act = setup.nominal.centres.size
    if (y.ndim != 2 or y.shape[1] != mon.n_bins_ or u.shape != (y.shape[0], n_act) or ts.shape != (y.shape[0],)
            or y.shape[0] > setup.span - 1):
        raise DataError(f"{nz}: the stream buffer has shapes {y.shape}, {u.shape}, {ts.shape}, which do not match "
                        f"the monitor")
    mon.state_ = StreamState(t0=check_int(st["t0"], "state.t0", minimum=0),
                             count=check_int(st["count"], "state.count", minimum=y.shape[0]), y=y, u=u, ts=ts,
                             votes=votes)
    return mon


def _attach_detectors(mon, setup, arrays, calibration, js, nz) -> None:
    sizes = setup.sizes()
    mon.detectors_ = {}
    for part in setup.parts:
        det = setup.detectors[part].clone()
        det.model_ = det.model_class.from_arrays(arrays, part)
        cal = calibration[part]
        det.calibration_ = None if cal is None else Calibration.from_dict(cal)
        det.n_covariates_ = setup.features[part].n_covariates(setup.nominal)
        read = sizes[part] - (0 if det.conditions else det.n_covariates_)
        if det.model_.mean.size != read:
            raise DataError(f"{nz}: the {part} model has {det.model_.mean.size} features but the settings in {js} "
                            f"give {read}")
        if det.conditions and det.model_.n_covariates != det.n_covariates_:
            raise DataError(f"{nz}: the {part} model conditions on {det.model_.n_covariates} covariates but the "
                            f"settings in {js} give {det.n_covariates_}")
        mon.detectors_[part] = det


def _check_offsets(mon, setup, nz) -> None:
    off = mon.identifier_.offsets_
    if off is not None and (off[0].size != mon.n_bins_ or off[1].size != setup.nominal.centres.size):
        raise DataError(f"{nz}: the operating point has {off[0].size} bins and {off[1].size} actuators, which do "
                        f"not match the monitor")


def _paths(path) -> tuple:
    path = pathlib.Path(path)
    base = path.with_suffix("") if path.suffix in (".json", ".npz") else path
    return base.with_name(base.name + ".json"), base.with_name(base.name + ".npz")
