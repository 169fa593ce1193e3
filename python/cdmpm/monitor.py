"""Model-plant mismatch monitor (SPEC section 4, paper Sec. 4): moving-window identification, one detector per
model part with a calibrated false-alarm rate, scores, alarms, verdicts, and the variance-based baseline.

How it works
------------
Every ``step`` scans the last ``window`` scans are identified with :func:`cdmpm.identify`. Each window gives one
feature vector per part (:mod:`cdmpm.features`); the defaults are low-dimensional summaries:

- temporal (``temporal_features="summary"``): ``logit f`` of the first-order fit and the ratio of the first two
  lags of the nonparametric unit-gain response ``B/A`` after the delay;
- spatial (``spatial_features="summary"``): the logarithms of the steady-state response summed within about two
  and about four zones of an actuator's centre (from SPEC's knots ``c``);
- noise: coefficients 1..``n_noise`` of ``1/A``.

A detector per part (:mod:`cdmpm.detectors`) is fitted on the training windows: by default
(``detector="gaussian"``) a Gaussian model with a shrunk correlation matrix whose statistic is the squared
Mahalanobis distance per feature; ``detector="svm"`` is the paper's resampled one-class SVM. Its alarm threshold
is calibrated on training windows that it did not see (blocked cross-validation in time, with a guard of the
windows that share scans), so that alarms on new normal data come at about ``false_alarm_rate`` or less: the
per-window exceedance rate is chosen so that the vote below fires at that rate for overlapping windows
(:func:`cdmpm.detectors.window_rate`), and the threshold is a prediction bound of the held-out statistics at
that rate (:func:`cdmpm.detectors.calibrate`). The decision value ``p = threshold - g(statistic)``
is positive inside the normal cluster, as the paper's eq. 28. ``false_alarm_rate=None`` with ``detector="svm"``
keeps the paper's uncalibrated SVM decision.

The score ``s`` is the fraction of the last ``n_recent`` windows with ``p < 0`` (eq. 31; windows before the first
and windows that are not identifiable count as not negative, and the divisor is always ``n_recent``); an alarm is
``s >= threshold``. With ``n_average > 1`` each window is scored on the mean of the features of the last
``n_average`` identifiable windows (the statistic rescaled by the variance of such a mean, so the calibration
holds); windows before ``n_average`` are in do not vote.

Noise-onset hold-off: a window that straddles a change of the noise model holds two noise models, which one
``A(q)`` cannot fit; in closed loop the coloured residual then biases the process estimates for as long as the
window overlaps the change. So when the noise part turns negative after a window inside, the spatial and temporal
votes of that window and of the next ``noise_holdoff - 1`` are counted as not negative (the report's
``noise_hold`` column); if the noise part returns inside during the hold, the held votes count again.

Operating point: by default (``operating_point="training"``) every window has the training period's per-bin and
per-actuator means removed rather than its own (in closed loop a window's means correlate with the noise through
the feedback); use ``"window"`` when the operating point moves between training and scoring.

The measurements behind each default, on the condition grid of SPEC section 5, are in ``docs/monitoring.md``.
"""

from __future__ import annotations

import collections
import json
import pathlib
import zipfile

import numpy as np

from . import features as _features
from ._params import ParamsMixin
from ._validate import (
    as_bool_mask,
    as_float_matrix,
    as_float_vector,
    check_int,
    check_positive,
    check_real,
    refuse_overwrite,
)
from .detectors import (
    DETECTORS,
    RESAMPLING_KINDS,
    Calibration,
    GaussianModel,
    OneClassModel,
    calibrate,
    window_correlation,
    window_rate,
)
from .errors import DataError, DimensionError, NotIdentifiableError, ParameterError
from .identify import Regularization, identify
from .model import SpatialParams
from .report import PARTS, MonitorReport, verdict_of

__all__ = ["RESAMPLING_KINDS", "MismatchMonitor", "OneClassModel", "GaussianModel"]

_FORMAT = "cdmpm.MismatchMonitor"
_FORMAT_VERSION = 1
_MIN_TRAINING_WINDOWS = 3


class _Votes:
    """The last ``n_recent`` negative decisions per part (paper eq. 31), with the noise-onset hold-off."""

    def __init__(self, n_recent: int, holdoff: int, n_average: int = 1):
        self.n = n_recent
        self.holdoff = holdoff
        # Feature vectors of the last n_average identifiable windows, per part (their mean is what is scored).
        self.history = {part: collections.deque(maxlen=n_average) for part in PARTS}
        self.hold = 0
        self.noise_was_negative = False
        # per part: [negative, held] of the last n_recent windows
        self.votes = {part: collections.deque(maxlen=n_recent) for part in PARTS}

    def push(self, p: dict) -> tuple:
        noise_neg = bool(p["noise"] < 0)
        if self.hold and not noise_neg:
            # The noise part is back inside: the onset was a blip, not a change. Count the held votes again.
            self.hold = 0
            for part in ("spatial", "temporal"):
                for v in self.votes[part]:
                    v[1] = False
        elif noise_neg and not self.noise_was_negative:
            self.hold = self.holdoff  # a noise-model change starts: hold the process votes (module docstring)
        self.noise_was_negative = noise_neg
        held = self.hold > 0
        self.hold = max(self.hold - 1, 0)
        s = {}
        for part in PARTS:
            negative = bool(p[part] < 0)  # NaN (not identifiable) is not negative
            self.votes[part].append([negative, held and part != "noise"])
            s[part] = sum(neg and not h for neg, h in self.votes[part]) / self.n
        return s, held


class _Stream:
    """Ring buffer of the last ``window`` scans for :meth:`MismatchMonitor.update` (memory stays flat)."""

    def __init__(self, window: int, m: int, n: int, t0: int, n_recent: int, holdoff: int, n_average: int):
        self.y = np.full((window, m), np.nan)
        self.u = np.full((window, n), np.nan)
        self.count = 0
        self.t0 = t0
        self.votes = _Votes(n_recent, holdoff, n_average)


class MismatchMonitor(ParamsMixin):
    """Detect model-plant mismatch per model part from routine closed-loop data (module docstring).

    ``__init__`` only stores its keyword arguments (scikit-learn's estimator contract); they are checked by
    :meth:`fit`. Fitted attributes end in ``_``.

    Parameters
    ----------
    centres : array_like of shape (n_actuators,)
        Actuator response centres in bin coordinates.
    bin_width : float
        CD bin width in mm.
    delay : int
        Assumed delay in samples (the controller's model).
    window, step : int
        Window length and the number of scans between window ends (paper: 400 and 100, 80 and 20 min at 12 s).
    n_recent : int
        Windows in the score ``s`` (paper ``n_T``, default 5).
    threshold : float
        Alarm when ``s >= threshold`` (default 0.6: 3 of the last 5 windows outside).
    alpha : tuple of 3 floats
        SVM only: variance inflation of the resampling for (temporal, spatial, noise), default (3, 1.5, 3);
        ``alpha_temporal``, ``alpha_spatial``, ``alpha_noise`` override single entries.
    n_resample : int
        Synthetic vectors per part (default 500).
    n_temporal, n_noise : int
        Lengths of the temporal impulse response (lag 0 first; ``"parametric"``, ``"nonparametric"`` and
        ``"combined"`` temporal features, default 50) and of the noise feature (lags 1..n of ``1/A``, default 5:
        SPEC's 30 coefficients add dimensions that the few training windows cannot calibrate, and the first five
        carry every noise change of the condition grid; docs/monitoring.md).
    n_temporal_nonparametric : int
        Lags of the nonparametric IR in ``temporal_features="combined"`` (default 10).
    nu : float
        ``OneClassSVM`` nu (default 0.02).
    resampling : {"covariance", "per_coefficient"}
        Synthetic normal vectors from the leading principal components plus a floor (default) or per coefficient
        as in SPEC section 4 (SVM only; :meth:`cdmpm.detectors.OneClassModel.fit`).
    variance_kept : float
        Share of the training variance in the leading components (default 0.95).
    variance_floor : float
        Variance of every other direction, in units of a coefficient's training variance (default 0.1).
    gamma : "scale" or float
        SVM only: RBF kernel coefficient on the standardised features (default ``"scale"``: ``1 / (2 d Var(Z))``
        of the resampled set ``Z``).
    noise_holdoff : int, optional
        Windows whose process (spatial, temporal) votes are held after a noise-model change starts (default
        ``ceil(window / step) + 2 + n_average - 1``, the windows that straddle a change and its ramp and the means
        that still hold one of them; 0 disables).
    temporal_features : {"summary", "parametric", "nonparametric", "combined"}
        Temporal feature vector (default ``"summary"``, module docstring; :func:`cdmpm.features.temporal_features`).
    spatial_features : {"summary", "nonparametric", "rescaled"}
        Spatial feature vector (default ``"summary"``; :func:`cdmpm.features.spatial_features`).
    priors : {"window", "training"}
        Tune the kernel priors in every window (default) or once on the first training window.
    operating_point : {"training", "window"}
        With ``detrend=True``: take the per-bin and per-actuator offsets removed before each identification from
        the whole training period (default), or from each window (SPEC's convention). Window means correlate with
        the noise through the feedback and bias every window's estimates by about 1/window (module docstring);
        the training means do not. Use ``"window"`` when the operating point drifts (grade changes) between
        training and scoring.
    seed : int
        Seed of the SVM's resampling.
    detector : {"gaussian", "svm"}
        The detector of every part (default ``"gaussian"``, :mod:`cdmpm.detectors`).
    false_alarm_rate : float or None
        Target rate of alarms per part on normal windows (default 0.01); None (SVM only) keeps the SVM's own
        decision uncalibrated, as in the paper.
    shrinkage : float
        Weight of the identity in the Gaussian model's correlation matrix, in (0, 1] (default 0.3).
    n_folds : int
        Blocks of the cross-validation that calibrates the thresholds (default 5).
    n_average : int
        Windows whose mean features are scored (default 1: each window alone; Gaussian detector only).
    na, nb, p, n_iter, tol, init_spatial, regularization, valid_bins, detrend, backend
        Passed to :func:`cdmpm.identify` (a :class:`cdmpm.Regularization` fixes the priors for every window).

    Attributes
    ----------
    models_ : dict of str to GaussianModel or OneClassModel
        One detector per part.
    calibration_ : dict of str to Calibration or None
        How each part's alarm threshold was set (None: the SVM's own decision, ``false_alarm_rate=None``).
    variance_train_ : float
        ``J_train``: mean over training windows of the mean output variance over bins.
    regularization_ : Regularization or None
        The fixed priors (``priors="training"`` or a ``Regularization`` given), else None.
    n_train_windows_ : int
        Identifiable training windows.
    training_report_ : MonitorReport
        The training windows scored by the fitted monitor.
    """

    def __init__(self, *, centres, bin_width, delay=2, window=400, step=100, n_recent=5, threshold=0.6,
                 alpha=(3.0, 1.5, 3.0), alpha_temporal=None, alpha_spatial=None, alpha_noise=None,
                 n_resample=500, n_temporal=50, n_temporal_nonparametric=10, n_noise=5, nu=0.02, gamma="scale",
                 resampling="covariance", variance_kept=0.95, variance_floor=0.1, noise_holdoff=None,
                 temporal_features="summary", spatial_features="summary", priors="window",
                 operating_point="training", seed=0, detector="gaussian", false_alarm_rate=0.01, shrinkage=0.3,
                 n_folds=5, n_average=1,
                 na=20, nb=50, p=30, n_iter=5,
                 tol=1e-6, init_spatial=None, regularization="kernel", valid_bins=None, detrend=True,
                 backend="rust"):
        self.centres = centres
        self.bin_width = bin_width
        self.delay = delay
        self.window = window
        self.step = step
        self.n_recent = n_recent
        self.threshold = threshold
        self.alpha = alpha
        self.alpha_temporal = alpha_temporal
        self.alpha_spatial = alpha_spatial
        self.alpha_noise = alpha_noise
        self.n_resample = n_resample
        self.n_temporal = n_temporal
        self.n_temporal_nonparametric = n_temporal_nonparametric
        self.resampling = resampling
        self.variance_kept = variance_kept
        self.variance_floor = variance_floor
        self.n_noise = n_noise
        self.nu = nu
        self.gamma = gamma
        self.noise_holdoff = noise_holdoff
        self.temporal_features = temporal_features
        self.spatial_features = spatial_features
        self.priors = priors
        self.operating_point = operating_point
        self.seed = seed
        self.detector = detector
        self.false_alarm_rate = false_alarm_rate
        self.shrinkage = shrinkage
        self.n_folds = n_folds
        self.n_average = n_average
        self.na = na
        self.nb = nb
        self.p = p
        self.n_iter = n_iter
        self.tol = tol
        self.init_spatial = init_spatial
        self.regularization = regularization
        self.valid_bins = valid_bins
        self.detrend = detrend
        self.backend = backend

    _PARAMS = ("centres", "bin_width", "delay", "window", "step", "n_recent", "threshold", "alpha", "alpha_temporal",
               "alpha_spatial", "alpha_noise", "n_resample", "n_temporal", "n_temporal_nonparametric", "n_noise",
               "nu", "resampling", "variance_kept", "variance_floor", "gamma", "noise_holdoff", "temporal_features",
               "spatial_features", "priors", "operating_point", "seed", "detector", "false_alarm_rate",
               "shrinkage", "n_folds", "n_average", "na", "nb", "p", "n_iter", "tol",
               "init_spatial", "regularization", "valid_bins", "detrend", "backend")

    # -- checks -------------------------------------------------------------------------------------------------------

    def _checked(self) -> dict:
        """Validated copies of the parameters (raises errors that name the parameter)."""
        c = {}
        c["centres"] = as_float_vector(self.centres, "centres")
        c["bin_width"] = check_positive(self.bin_width, "bin_width")
        spacing = float(np.median(np.abs(np.diff(c["centres"])))) if c["centres"].size > 1 else 1.0
        # The local gain of spatial_features="summary" sums the knots within about two zones of the centre.
        c["n_local"] = max(2, int(round(2.0 * spacing)))
        c["delay"] = check_int(self.delay, "delay", minimum=1)
        c["window"] = check_int(self.window, "window", minimum=2)
        c["step"] = check_int(self.step, "step", minimum=1)
        c["n_recent"] = check_int(self.n_recent, "n_recent", minimum=1)
        thr = self.threshold
        if isinstance(thr, bool) or not isinstance(thr, (int, float, np.floating)) or not 0 < thr <= 1:
            raise ParameterError(f"threshold must be in (0, 1], got {thr!r}")
        c["threshold"] = float(thr)
        try:
            alpha = [float(a) for a in self.alpha]
        except (TypeError, ValueError):
            raise ParameterError(
                f"alpha must be three numbers (temporal, spatial, noise), got {self.alpha!r}"
            ) from None
        if len(alpha) != 3:
            raise ParameterError(f"alpha must be three numbers (temporal, spatial, noise), got {self.alpha!r}")
        for i, name in enumerate(("alpha_temporal", "alpha_spatial", "alpha_noise")):
            if getattr(self, name) is not None:
                alpha[i] = check_positive(getattr(self, name), name)
            elif not (np.isfinite(alpha[i]) and alpha[i] > 0):
                raise ParameterError(f"alpha entries must be finite and > 0, got {self.alpha!r}")
        c["alpha"] = dict(zip(PARTS, alpha))
        c["n_resample"] = check_int(self.n_resample, "n_resample", minimum=10)
        c["n_temporal"] = check_int(self.n_temporal, "n_temporal", minimum=c["delay"] + 1)
        c["n_temporal_nonparametric"] = check_int(self.n_temporal_nonparametric, "n_temporal_nonparametric",
                                                  minimum=c["delay"] + 1)
        c["n_noise"] = check_int(self.n_noise, "n_noise", minimum=1)
        if self.resampling not in RESAMPLING_KINDS:
            raise ParameterError(f"resampling must be one of {RESAMPLING_KINDS}, got {self.resampling!r}")
        kept = self.variance_kept
        if isinstance(kept, bool) or not isinstance(kept, (int, float, np.floating)) or not 0 < kept <= 1:
            raise ParameterError(f"variance_kept must be in (0, 1], got {kept!r}")
        c["variance_kept"] = float(kept)
        c["variance_floor"] = check_positive(self.variance_floor, "variance_floor")
        nu = self.nu
        if isinstance(nu, bool) or not isinstance(nu, (int, float, np.floating)) or not 0 < nu <= 1:
            raise ParameterError(f"nu must be in (0, 1], got {nu!r}")
        c["nu"] = float(nu)
        if not (self.gamma == "scale" or (isinstance(self.gamma, (int, float, np.floating))
                                          and not isinstance(self.gamma, bool) and np.isfinite(self.gamma)
                                          and self.gamma > 0)):
            raise ParameterError(f"gamma must be 'scale' or a number > 0, got {self.gamma!r}")
        if self.noise_holdoff is None:
            # The windows that straddle the change and its ramp, and the averages that still hold one of them.
            n_average = check_int(self.n_average, "n_average", minimum=1)
            c["noise_holdoff"] = -(-c["window"] // c["step"]) + 2 + n_average - 1
        else:
            c["noise_holdoff"] = check_int(self.noise_holdoff, "noise_holdoff", minimum=0)
        if self.temporal_features not in _features.TEMPORAL_KINDS:
            raise ParameterError(f"temporal_features must be one of {_features.TEMPORAL_KINDS}, "
                                 f"got {self.temporal_features!r}")
        if self.spatial_features not in _features.SPATIAL_KINDS:
            raise ParameterError(f"spatial_features must be one of {_features.SPATIAL_KINDS}, "
                                 f"got {self.spatial_features!r}")
        if self.priors not in ("window", "training"):
            raise ParameterError(f"priors must be 'window' or 'training', got {self.priors!r}")
        if self.operating_point not in ("training", "window"):
            raise ParameterError(f"operating_point must be 'training' or 'window', got {self.operating_point!r}")
        c["seed"] = check_int(self.seed, "seed", minimum=0)
        if self.detector not in DETECTORS:
            raise ParameterError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        rate = self.false_alarm_rate
        if rate is None:
            if self.detector != "svm":
                raise ParameterError("false_alarm_rate=None (the paper's uncalibrated decision) needs detector='svm'")
        elif isinstance(rate, bool) or not isinstance(rate, (int, float, np.floating)) or not 0 < rate < 0.5:
            raise ParameterError(f"false_alarm_rate must be in (0, 0.5) or None, got {rate!r}")
        c["false_alarm_rate"] = None if rate is None else float(rate)
        sh = self.shrinkage
        if isinstance(sh, bool) or not isinstance(sh, (int, float, np.floating)) or not 0 < sh <= 1:
            raise ParameterError(f"shrinkage must be in (0, 1], got {sh!r}")
        c["shrinkage"] = float(sh)
        c["n_folds"] = check_int(self.n_folds, "n_folds", minimum=2)
        c["n_average"] = check_int(self.n_average, "n_average", minimum=1)
        if c["n_average"] > 1 and self.detector != "gaussian":
            raise ParameterError("n_average > 1 needs detector='gaussian' (the SVM's decision has no known "
                                 "distribution for a mean of windows)")
        if self.init_spatial is not None and not isinstance(self.init_spatial, SpatialParams):
            raise ParameterError(f"init_spatial must be a SpatialParams or None, got {self.init_spatial!r}")
        if self.valid_bins is not None:
            vb = self.valid_bins if isinstance(self.valid_bins, (str, bytes)) else np.asarray(self.valid_bins)
            if isinstance(vb, np.ndarray) and vb.ndim != 1:
                raise DimensionError(f"valid_bins must be one-dimensional (n_bins,), got shape {vb.shape}")
            c["valid_bins"] = as_bool_mask(vb, "valid_bins", getattr(vb, "size", 0))
        else:
            c["valid_bins"] = None
        tol = check_real(self.tol, "tol")
        if tol < 0:
            raise ParameterError(f"tol must be >= 0, got {self.tol!r}")
        return c

    def _arrays(self, y, u, c, y_name: str, u_name: str):
        y = as_float_matrix(y, y_name, allow_nan=True)
        u = as_float_matrix(u, u_name, allow_nan=True)
        if y.shape[0] != u.shape[0]:
            raise DimensionError(f"{y_name} and {u_name} must have the same number of scans, "
                                 f"got {y.shape[0]} and {u.shape[0]}")
        if u.shape[1] != c["centres"].size:
            raise DimensionError(f"{u_name} has {u.shape[1]} actuator columns but centres has "
                                 f"{c['centres'].size} entries")
        n_bins = getattr(self, "n_bins_", None)
        if n_bins is not None and y.shape[1] != n_bins:
            raise DimensionError(f"{y_name} has {y.shape[1]} bins but the monitor was fitted on {n_bins}")
        if c["valid_bins"] is not None and c["valid_bins"].shape != (y.shape[1],):
            raise DimensionError(f"valid_bins must have shape ({y.shape[1]},), got {c['valid_bins'].shape}")
        if y.shape[0] < c["window"]:
            raise DataError(f"{y_name} has {y.shape[0]} scans, fewer than one window of {c['window']}")
        return y, u

    def _check_fitted(self) -> None:
        if not hasattr(self, "models_"):
            raise ParameterError("this MismatchMonitor is not fitted yet: call fit(y_train, u_train) or load()")

    # -- one window ---------------------------------------------------------------------------------------------------

    def _identify(self, yw, uw, c, regularization):
        try:
            res = identify(yw, uw, centres=c["centres"], bin_width=c["bin_width"], delay=c["delay"], na=self.na,
                           nb=self.nb, p=self.p, n_iter=self.n_iter, tol=self.tol, init_spatial=self.init_spatial,
                           regularization=regularization, valid_bins=c["valid_bins"], detrend=self._offsets(),
                           backend=self.backend)
        except NotIdentifiableError:
            return None
        return res if res.diagnostics.identifiable else None

    def _offsets(self):
        """What identify removes from each window: the training operating point, or ``detrend`` as given."""
        point = getattr(self, "operating_point_", None)
        return self.detrend if point is None else point

    def _window_row(self, yw, uw, c, regularization, *, keep_result: bool = False) -> dict:
        """Identify one window: its output variance and :class:`~cdmpm.features.WindowEstimate` (and the whole
        result if ``keep_result``: it holds the residuals, about a window of data)."""
        res = self._identify(yw, uw, c, regularization)
        est = (_features.WindowEstimate.missing(int(self.na), int(self.nb), int(self.p), c["delay"]) if res is None
               else _features.WindowEstimate.from_result(res))
        row = {"variance": _features.output_variance(yw, c["valid_bins"]), "identifiable": res is not None,
               "estimate": est}
        if res is not None and keep_result:
            row["result"] = res
        return row

    def _feature_sizes(self, c) -> dict:
        n_t = {"summary": 2, "pole": 1, "parametric": c["n_temporal"], "nonparametric": c["n_temporal"],
               "combined": c["n_temporal"] + c["n_temporal_nonparametric"]}[self.temporal_features]
        n_s = 2 if self.spatial_features == "summary" else int(self.p)
        return {"temporal": n_t, "spatial": n_s, "noise": c["n_noise"]}

    def _features(self, est, c) -> dict:
        """The feature vector of each part of one window (NaN for a window that is not identifiable)."""
        if not est.identifiable:
            nan = float("nan")
            n = self._feature_sizes(c)
            return {part: np.full(n[part], nan) for part in PARTS}
        return {
            "temporal": _features.temporal_features(est, c["n_temporal"], self.temporal_features,
                                                    n_nonparametric=c["n_temporal_nonparametric"]),
            "spatial": _features.spatial_features(est, self.spatial_features, n_local=c["n_local"]),
            "noise": _features.noise_features(est, c["n_noise"]),
        }

    def _regularization_for_windows(self):
        if isinstance(self.regularization, Regularization):
            return self.regularization
        if self.regularization == "none":
            return "none"
        return self.regularization_ if self.regularization_ is not None else "kernel"

    # -- fit ----------------------------------------------------------------------------------------------------------

    def fit(self, y_train, u_train, *, progress: bool = False) -> MismatchMonitor:
        """Train on normal operation: identify every window, resample, fit one one-class SVM per part.

        Parameters
        ----------
        y_train : array_like of shape (n_scans, n_bins)
        u_train : array_like of shape (n_scans, n_actuators)
        progress : bool
            Show a progress bar.

        Returns
        -------
        self
        """
        ends, rows = self._training_rows(y_train, u_train, progress=progress)
        return self._fit_rows(ends, rows)

    def _training_rows(self, y_train, u_train, *, progress: bool = False) -> tuple:
        """Checks, the operating point and the priors of the training period, and its identified windows."""
        c = self._checked()
        self.n_bins_ = None  # a refit may change the number of bins
        y, u = self._arrays(y_train, u_train, c, "y_train", "u_train")
        ends = _window_ends(y.shape[0], c["window"], c["step"])
        self.operating_point_ = None
        if self.operating_point == "training" and self.detrend is True:
            self.operating_point_ = (_column_means(y), _column_means(u))
        self.regularization_ = None
        reg = self.regularization
        rows = []
        for end in _progress(ends, progress, "training windows"):
            row = self._window_row(y[end - c["window"]:end], u[end - c["window"]:end], c, reg,
                                   keep_result=self.priors == "training")
            if (self.priors == "training" and reg == "kernel" and row["identifiable"]
                    and self.regularization_ is None):
                # Hold the priors of the first identifiable window fixed; identify that one again under them.
                self.regularization_ = row["result"].regularization
                reg = self.regularization_
                row = self._window_row(y[end - c["window"]:end], u[end - c["window"]:end], c, reg)
            rows.append(row)
        self.n_bins_ = int(y.shape[1])
        return ends, rows

    def _fit_rows(self, ends, rows) -> MismatchMonitor:
        """Fit the detectors of every part on identified training windows."""
        c = self._checked()
        ok = [r for r in rows if r["identifiable"]]
        if len(ok) < _MIN_TRAINING_WINDOWS:
            raise DataError(f"y_train gave {len(ok)} identifiable windows of {len(rows)}; the monitor needs at "
                            f"least {_MIN_TRAINING_WINDOWS} (more training data, or data with more excitation)")
        feats = [self._features(r["estimate"], c) for r in ok]
        k = c["n_average"]
        self.models_, self.calibration_ = {}, {}
        fraction = min(1.0, c["step"] / c["window"])
        if c["false_alarm_rate"] is not None:
            # The target is the rate of alarms (a vote over n_recent windows); each window may exceed more often.
            rate = window_rate(c["false_alarm_rate"], n_recent=c["n_recent"], window_fraction=fraction,
                               votes=int(np.ceil(c["threshold"] * c["n_recent"] - 1e-9)), n_average=k)
        for i, part in enumerate(PARTS):
            X = np.array([f[part] for f in feats])
            fit = self._detector_fit(part, i, c)
            if c["false_alarm_rate"] is None:
                self.models_[part], self.calibration_[part] = fit(X), None
                continue
            # Windows within ceil(window / step) - 1 of a held-out block share scans with it.
            self.models_[part], self.calibration_[part] = calibrate(
                X, fit, rate=rate, guard=-(-c["window"] // c["step"]) - 1, n_folds=c["n_folds"],
                window_fraction=fraction, alarm_rate=c["false_alarm_rate"])
        variances = np.array([r["variance"] for r in rows])
        if not np.isfinite(variances).any():
            raise DataError("y_train has no bin with readings in any window")
        self.variance_train_ = float(np.nanmean(variances))
        self.n_train_windows_ = len(ok)
        self.training_report_ = self._report(ends, rows, c, self._votes(c))
        self._stream = None
        return self

    def _detector_fit(self, part: str, index: int, c: dict):
        """``fit(X) -> detector`` of one part (the same for the final fit and every cross-validation fold)."""
        if self.detector == "gaussian":
            return lambda X: GaussianModel.fit(X, shrinkage=c["shrinkage"])
        # One random stream per part, so that one part's feature length does not change another's draws.
        return lambda X: OneClassModel.fit(X, c["alpha"][part], n_resample=c["n_resample"], nu=c["nu"],
                                           gamma=self.gamma, rng=np.random.default_rng([c["seed"], index]),
                                           resampling=self.resampling, variance_kept=c["variance_kept"],
                                           variance_floor=c["variance_floor"])

    def _decision(self, part: str, X, c) -> np.ndarray:
        """Decision values ``p`` of one part (> 0 inside) of features averaged over ``n_average`` windows:
        calibrated, or the SVM's own without calibration.

        The detector and its threshold are those of one window; the mean of ``n_average`` overlapping windows has
        ``kappa`` times the covariance of one (:func:`cdmpm.detectors.window_correlation`), so its Gaussian
        statistic is divided by ``kappa`` and keeps the calibrated distribution.
        """
        model, cal = self.models_[part], self.calibration_.get(part)
        if cal is None:
            return model.decision(X)
        stat = model.statistic(X)
        if c["n_average"] > 1:
            stat = stat / _averaging_factor(c)
        return cal.threshold - model.transform(stat)

    def _votes(self, c=None) -> _Votes:
        c = self._checked() if c is None else c
        return _Votes(c["n_recent"], c["noise_holdoff"], c["n_average"])

    # -- score --------------------------------------------------------------------------------------------------------

    def score(self, y, u, *, t0: int = 0, progress: bool = False) -> MonitorReport:
        """Score every complete window of ``(y, u)``: one report row per window.

        Windows end at ``t0 + window, t0 + window + step, ...`` (``end`` counts scans from ``t0``); the score of
        the first windows uses the windows of this call only.

        Parameters
        ----------
        y : array_like of shape (n_scans, n_bins)
        u : array_like of shape (n_scans, n_actuators)
        t0 : int
            Sample index of the first scan (to label ``end`` in the record's own time).
        progress : bool
            Show a progress bar.

        Returns
        -------
        MonitorReport
        """
        self._check_fitted()
        c = self._checked()
        t0 = check_int(t0, "t0", minimum=0)
        y, u = self._arrays(y, u, c, "y", "u")
        ends = _window_ends(y.shape[0], c["window"], c["step"])
        reg = self._regularization_for_windows()
        rows = [self._window_row(y[e - c["window"]:e], u[e - c["window"]:e], c, reg)
                for e in _progress(ends, progress, "windows")]
        return self._report(ends + t0, rows, c, self._votes(c))

    def _report(self, ends, rows, c, votes: _Votes) -> MonitorReport:
        n = len(rows)
        cols = {k: np.zeros(n) for k in ("p_temporal", "p_spatial", "p_noise", "s_temporal", "s_spatial", "s_noise",
                                         "baseline_index", "output_variance", "gain", "width", "divergence",
                                         "attenuation", "pole", "excitation")}
        alarms = {part: np.zeros(n, bool) for part in PARTS}
        ident = np.array([r["identifiable"] for r in rows], bool)
        per_window = [self._features(r["estimate"], c) for r in rows]
        feats = {part: np.array([f[part] for f in per_window]).reshape(n, -1) for part in PARTS}
        p = {part: np.full(n, np.nan) for part in PARTS}
        verdicts = []
        held = np.zeros(n, bool)
        for i, r in enumerate(rows):
            for part in PARTS:
                if ident[i]:
                    votes.history[part].append(feats[part][i])
                    # Scored once n_average windows are in (before that the window does not vote).
                    if len(votes.history[part]) == votes.history[part].maxlen:
                        p[part][i] = self._decision(part, np.mean(votes.history[part], axis=0)[None], c)[0]
            s, held[i] = votes.push({part: p[part][i] for part in PARTS})
            for part in PARTS:
                cols[f"p_{part}"][i] = p[part][i]
                cols[f"s_{part}"][i] = s[part]
                alarms[part][i] = bool(ident[i] and s[part] >= c["threshold"])
            J = r["variance"]
            cols["baseline_index"][i] = min(1.0, self.variance_train_ / J) if J > 0 else (1.0 if J == 0 else np.nan)
            cols["output_variance"][i] = J
            est = r["estimate"]
            for k, v in zip(("gain", "width", "divergence", "attenuation"), est.spatial):
                cols[k][i] = v
            cols["pole"][i] = est.f
            cols["excitation"][i] = est.excitation
            verdicts.append(verdict_of(bool(ident[i]), alarms["temporal"][i], alarms["spatial"][i],
                                       alarms["noise"][i]))
        return MonitorReport(
            end=np.asarray(ends, dtype=np.int64), **{k: v for k, v in cols.items()},
            alarm_temporal=alarms["temporal"], alarm_spatial=alarms["spatial"], alarm_noise=alarms["noise"],
            verdict=np.array(verdicts, dtype=object).astype(str) if n else np.array([], dtype=str),
            identifiable=ident, noise_hold=held, features=feats, window=c["window"],
            calibration={part: None if cal is None else cal.to_dict()
                         for part, cal in getattr(self, "calibration_", {}).items()},
        )

    # -- streaming ----------------------------------------------------------------------------------------------------

    def reset(self, *, t0: int = 0) -> MismatchMonitor:
        """Forget the streamed scans; the next :meth:`update` is scan ``t0``."""
        self._check_fitted()
        self._stream = None
        self._stream_t0 = check_int(t0, "t0", minimum=0)
        return self

    def update(self, y_t, u_t) -> MonitorReport | None:
        """Add one scan; return a one-row report when it completes a window, else None.

        Windows end every ``step`` scans once ``window`` scans have been seen, exactly as in :meth:`score` of the
        same scans (and with the same scores). Memory stays flat: a ring buffer of ``window`` scans.

        Parameters
        ----------
        y_t : array_like of shape (n_bins,)
        u_t : array_like of shape (n_actuators,)
        """
        self._check_fitted()
        c = self._checked()
        y_t = as_float_vector(y_t, "y_t", allow_nan=True)
        u_t = as_float_vector(u_t, "u_t", allow_nan=True)
        if u_t.size != c["centres"].size:
            raise DimensionError(f"u_t has {u_t.size} entries but centres has {c['centres'].size}")
        st = getattr(self, "_stream", None)
        if st is None:
            st = self._stream = _Stream(c["window"], y_t.size, u_t.size, getattr(self, "_stream_t0", 0),
                                        c["n_recent"], c["noise_holdoff"], c["n_average"])
        n_bins = getattr(self, "n_bins_", None)
        if n_bins is not None and y_t.size != n_bins:
            raise DimensionError(f"y_t has {y_t.size} entries but the monitor was fitted on {n_bins} bins")
        if y_t.size != st.y.shape[1]:
            raise DimensionError(f"y_t has {y_t.size} entries but earlier scans had {st.y.shape[1]}")
        W = c["window"]
        st.y[st.count % W] = y_t
        st.u[st.count % W] = u_t
        st.count += 1
        if st.count < W or (st.count - W) % c["step"]:
            return None
        order = (np.arange(W) + st.count) % W  # oldest first
        row = self._window_row(st.y[order], st.u[order], c, self._regularization_for_windows())
        return self._report(np.array([st.t0 + st.count]), [row], c, st.votes)

    # -- save / load ------------------------------------------------------------------------------------------------

    def save(self, path, *, overwrite: bool = False) -> tuple:
        """Write the fitted monitor as ``<path>.json`` (settings) and ``<path>.npz`` (arrays). No pickle.

        ``path`` may end in ``.json`` or have no suffix. Existing files are kept unless ``overwrite``.
        Returns the two paths. The streaming buffer and the training report are not saved.
        """
        self._check_fitted()
        c = self._checked()
        js, nz = _paths(path)
        for f in (js, nz):
            refuse_overwrite(f, overwrite)
        params = {k: getattr(self, k) for k in self._PARAMS if k not in ("centres", "valid_bins")}
        params["alpha"] = [float(a) for a in params["alpha"]]
        for k in ("bin_width", "threshold", "nu", "tol", "variance_kept", "variance_floor", "shrinkage"):
            params[k] = float(params[k])
        if params["false_alarm_rate"] is not None:
            params["false_alarm_rate"] = float(params["false_alarm_rate"])
        if isinstance(params["gamma"], (int, float, np.floating)):
            params["gamma"] = float(params["gamma"])
        if isinstance(self.init_spatial, SpatialParams):
            s = self.init_spatial
            params["init_spatial"] = {"gain": s.gain, "width": s.width, "divergence": s.divergence,
                                      "attenuation": s.attenuation}
        if isinstance(self.regularization, Regularization):
            params["regularization"] = {"priors": self.regularization.to_dict()}
        doc = {
            "format": _FORMAT,
            "version": _FORMAT_VERSION,
            "params": params,
            "fitted": {
                "variance_train": self.variance_train_,
                "n_train_windows": self.n_train_windows_,
                "n_bins": getattr(self, "n_bins_", None),
                "regularization": None if self.regularization_ is None else self.regularization_.to_dict(),
                "calibration": {part: None if cal is None else cal.to_dict()
                                for part, cal in self.calibration_.items()},
            },
        }
        arrays = {"centres": c["centres"]}
        if c["valid_bins"] is not None:
            arrays["valid_bins"] = c["valid_bins"]
        if getattr(self, "operating_point_", None) is not None:
            arrays["operating_point_y"], arrays["operating_point_u"] = self.operating_point_
        for part in PARTS:
            arrays.update(self.models_[part].arrays(part))
        js.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        with open(nz, "wb") as fh:
            np.savez(fh, **arrays)
        return js, nz

    @classmethod
    def load(cls, path) -> MismatchMonitor:
        """Read a monitor written by :meth:`save` (JSON and NPZ, read without pickle)."""
        js, nz = _paths(path)
        for f in (js, nz):
            if not f.exists():
                raise FileNotFoundError(f"no saved monitor file at {f}")
        try:
            doc = json.loads(js.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise DataError(f"{js} is not valid JSON: {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
            raise DataError(f"{js} is not a saved MismatchMonitor")
        if doc.get("version") != _FORMAT_VERSION:
            raise DataError(f"{js} has format version {doc.get('version')!r}; this cdmpm reads {_FORMAT_VERSION}")
        # Everything below reads outside data: any malformed entry becomes a DataError naming the file.
        try:
            params = dict(doc["params"])
            unknown = set(params) - set(cls._PARAMS)
            if unknown:
                raise DataError(f"unknown parameters {sorted(unknown)}")
            if isinstance(params.get("init_spatial"), dict):
                params["init_spatial"] = SpatialParams(**params["init_spatial"])
            if isinstance(params.get("regularization"), dict):
                params["regularization"] = Regularization.from_dict(params["regularization"]["priors"])
            params["alpha"] = tuple(params["alpha"])
            fitted = doc["fitted"]
            variance_train = check_positive(fitted["variance_train"], "fitted.variance_train")
            n_train = check_int(fitted["n_train_windows"], "fitted.n_train_windows", minimum=1)
            n_bins = fitted.get("n_bins")
            n_bins = None if n_bins is None else check_int(n_bins, "fitted.n_bins", minimum=1)
            reg = fitted.get("regularization")
            regularization_ = None if reg is None else Regularization.from_dict(reg)
            calibration = {part: None if fitted["calibration"][part] is None
                           else Calibration.from_dict(fitted["calibration"][part]) for part in PARTS}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(f"{js} is not a valid saved MismatchMonitor: {type(exc).__name__}: {exc}") from None
        try:
            with open(nz, "rb") as fh:  # opened here so that it is closed even when numpy fails to read it
                npz = np.load(fh, allow_pickle=False)
                if not isinstance(npz, np.lib.npyio.NpzFile):
                    raise DataError(f"{nz} is a single array, not a saved MismatchMonitor's array file")
                params["centres"] = npz["centres"]
                params["valid_bins"] = npz["valid_bins"] if "valid_bins" in npz.files else None
                point = None
                if "operating_point_y" in npz.files:
                    point = (as_float_vector(npz["operating_point_y"], "operating_point_y"),
                             as_float_vector(npz["operating_point_u"], "operating_point_u"))
                kind = GaussianModel if params.get("detector", "gaussian") == "gaussian" else OneClassModel
                models = {part: kind.from_arrays(npz, part) for part in PARTS}
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(f"{nz} is not a saved MismatchMonitor's array file: {exc}") from None
        mon = cls(**params)
        mon.models_ = models
        mon.calibration_ = calibration
        mon.variance_train_ = variance_train
        mon.n_train_windows_ = n_train
        mon.n_bins_ = n_bins
        mon.regularization_ = regularization_
        if point is not None and ((n_bins is not None and point[0].size != n_bins)
                                  or point[1].size != np.asarray(params["centres"]).size):
            raise DataError(f"{nz}: the operating point has {point[0].size} bins and {point[1].size} actuators, "
                            f"which do not match the monitor")
        mon.operating_point_ = point
        mon._stream = None
        try:
            c = mon._checked()
        except (TypeError, ValueError) as exc:
            raise DataError(f"{js} holds invalid monitor settings: {exc}") from None
        n_feat = mon._feature_sizes(c)
        for part in PARTS:
            if models[part].mean.size != n_feat[part]:
                raise DataError(f"{nz}: the {part} model has {models[part].mean.size} features but the settings "
                                f"in {js} give {n_feat[part]}")
        return mon


def _paths(path) -> tuple:
    path = pathlib.Path(path)
    base = path.with_suffix("") if path.suffix in (".json", ".npz") else path
    return base.with_name(base.name + ".json"), base.with_name(base.name + ".npz")


def _column_means(x: np.ndarray) -> np.ndarray:
    """Per-column mean over the finite entries (0 for a column without any), without NaN warnings."""
    finite = np.isfinite(x)
    count = finite.sum(axis=0)
    total = np.where(finite, x, 0.0).sum(axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def _averaging_factor(c) -> float:
    """Variance of the mean of ``n_average`` consecutive windows relative to one window."""
    k = c["n_average"]
    lags = np.arange(k)[:, None] - np.arange(k)[None, :]
    return float(window_correlation(lags, min(1.0, c["step"] / c["window"])).mean())


def _window_ends(n_scans: int, window: int, step: int) -> np.ndarray:
    return np.arange(window, n_scans + 1, step, dtype=np.int64)


def _progress(items, show: bool, desc: str):
    if not show:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="window", leave=False)
