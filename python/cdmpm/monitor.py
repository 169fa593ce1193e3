"""Model-plant mismatch monitor (SPEC section 4, paper Sec. 4), composed of parts with one job each.

- :class:`cdmpm.windows.WindowIdentifier`: every ``step`` scans, the last ``window`` scans -> one
  :class:`cdmpm.features.WindowEstimate`;
- a feature map per model part (:mod:`cdmpm.features`: temporal, spatial, noise, and any registered part):
  estimate -> feature vector;
- a :class:`cdmpm.detectors.PartDetector` per part, fitted on the training windows' features, whose alarm
  threshold is calibrated so that alarms on new normal data come at ``false_alarm_rate`` or less;
- the :class:`cdmpm.votes.VoteRule` over recent windows, with the noise-onset hold-off.

The monitor's stream (the last scans, the votes, the time index) is one value, :class:`StreamState`, kept as
``state_``: :meth:`MismatchMonitor.update` takes a scan or a block of scans and replaces it only once the scans are
accepted, and :meth:`MismatchMonitor.save` writes it with the fitted parts, so a loaded monitor resumes exactly.

The measurements behind each default, on the condition grid of SPEC section 5, are in ``docs/monitoring.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import warnings

import numpy as np

from . import persist
from ._parallel import effective_n_jobs, map_ordered
from ._params import ParamsMixin
from ._validate import as_float_vector, check_int, check_positive, scan_pair
from .detectors import PartDetector, window_correlation, window_rate
from .errors import DataError, DimensionError, ParameterError
from .features import FEATURE_PARTS, FeatureMap, Nominal, WindowEstimate, default_features, response_radius
from .features import output_variance as _output_variance
from .report import MonitorReport, verdict_of
from .stream import StreamState, as_block, timestamps
from .votes import VoteRule, VoteState
from .windows import WindowIdentifier, window_ends

__all__ = ["MismatchMonitor", "StreamState"]

_FORMAT = "cdmpm.MismatchMonitor"
_FORMAT_VERSION = 2
_MIN_TRAINING_WINDOWS = 3
#: What sets the spatial summary's radius (``MismatchMonitor(local_radius=)``), besides a number of bins.
LOCAL_RADII = ("response", "zones")
#: Windows per block of a report built as the rows arrive (``score(client=)``).
_REPORT_BLOCK = 1024


def _radius_rule(r) -> float | None:
    """``local_radius`` checked: the number of bins it gives, or None for a rule's name."""
    if isinstance(r, str):
        if r not in LOCAL_RADII:
            raise ParameterError(f"local_radius must be one of {LOCAL_RADII} or a number of bins > 0, got {r!r}")
        return None
    return check_positive(r, "local_radius")


def _radius_of(mon) -> float | None:
    """The spatial summary's radius of a monitor's setup: the one it was fitted with (the detectors read features
    at that radius, whatever ``local_radius`` has been set to since), else the number ``local_radius`` gives
    (None: the actuator-spacing rule)."""
    rule = _radius_rule(mon.local_radius)
    fitted = getattr(mon, "local_radius_", None)
    return float(fitted) if fitted is not None else rule


class _Setup:
    """The checked configuration of a monitor (built once per call)."""

    def __init__(self, mon: MismatchMonitor):
        centres = as_float_vector(mon.centres, "centres")
        self.window = check_int(mon.window, "window", minimum=2)
        self.step = check_int(mon.step, "step", minimum=1)
        self.identifier = mon.identifier if mon.identifier is not None else WindowIdentifier()
        if not isinstance(self.identifier, WindowIdentifier):
            raise ParameterError(f"identifier must be a cdmpm.WindowIdentifier, got {type(mon.identifier).__name__}")
        self.identifier.check()
        self.nominal = Nominal(centres, check_positive(mon.bin_width, "bin_width"),
                               check_int(mon.delay, "delay", minimum=1), int(self.identifier.p),
                               _radius_of(mon))
        self.features = _features_of(mon.features)
        for f in self.features.values():
            f.check(self.nominal)
        self.parts = tuple(self.features)
        self.needs = tuple(sorted({n for f in self.features.values() for n in getattr(f, "needs", ())}))
        self.identifier.estimates_alignment(self.needs)  # refuses a part whose needs the identifier turns off
        aw = self.identifier.alignment_window
        if aw is not None and int(aw) < self.window:
            raise ParameterError(f"identifier alignment_window ({aw}) must be at least the monitor's window "
                                 f"({self.window})")
        # Scans a window's estimates read (the stream keeps span - 1), and each part's own window: the scans its
        # feature reads, which sets how its windows correlate in the calibration and the vote.
        self.span = self.identifier.span(self.window, self.needs)
        self.part_windows = {part: self.span if "alignment" in getattr(f, "needs", ()) else self.window
                             for part, f in self.features.items()}
        self.process_parts = tuple(part for part, f in self.features.items() if f.process)
        self.detectors = _detectors_of(mon.detector, self.parts)
        for d in self.detectors.values():
            d.check()
        self.votes = mon.votes if mon.votes is not None else VoteRule()
        if not isinstance(self.votes, VoteRule):
            raise ParameterError(f"votes must be a cdmpm.VoteRule, got {type(mon.votes).__name__}")
        self.votes.check()
        if set(self.votes.parts or ()) - set(self.parts):
            raise ParameterError(f"votes.parts names parts {sorted(set(self.votes.parts) - set(self.parts))} that "
                                 f"the monitor does not have (its parts: {self.parts})")
        if int(self.votes.n_average) > 1 and any(d.kind != "gaussian" for d in self.detectors.values()):
            raise ParameterError("n_average > 1 needs the Gaussian detector (the SVM's decision has no known "
                                 "distribution for a mean of windows)")
        if int(self.votes.n_average) > 1 and any(d.by_window for d in self.detectors.values()):
            raise ParameterError("n_average > 1 needs detectors with scale='training' (a mean of windows has no "
                                 "standard errors of its own)")
        # The parts whose detector reads each window's standard errors beside its features.
        self.by_window = tuple(part for part in self.parts if self.detectors[part].by_window)
        for part in self.by_window:
            if self.features[part].n_covariates(self.nominal):
                raise ParameterError(f"detector[{part!r}] has scale='window', which reads the standard errors of "
                                     f"the part's own features, but features[{part!r}] ends with covariates: use "
                                     f"scale='training' or a feature map without them (e.g. "
                                     f"SpatialFeatures(given_temporal=False))")
        self.n_jobs = mon.n_jobs
        effective_n_jobs(self.n_jobs)  # checked here, so a bad value fails before any work
        self.fractions = {part: min(1.0, self.step / w) for part, w in self.part_windows.items()}
        k = int(self.votes.n_average)
        lags = np.arange(k)[:, None] - np.arange(k)[None, :]
        # Variance of the mean of n_average consecutive windows relative to one window, per part.
        self.variance_factors = {part: float(window_correlation(lags, fr).mean()) if k > 1 else 1.0
                                 for part, fr in self.fractions.items()}

    def sizes(self) -> dict:
        return {part: f.size(self.nominal) for part, f in self.features.items()}


def _features_of(features) -> dict:
    out = default_features()
    if features is None:
        return out
    if not isinstance(features, dict):
        raise ParameterError("features must be a dict of part name to feature map (cdmpm.TemporalFeatures, ...)")
    for part, f in features.items():
        if not isinstance(f, FeatureMap) or f.name != part:
            raise ParameterError(f"features[{part!r}] must be a feature map of part {part!r}, got {f!r}")
        out[part] = f
    return out


def _detectors_of(detector, parts) -> dict:
    if detector is None or isinstance(detector, PartDetector):
        base = detector if detector is not None else PartDetector()
        return {part: base for part in parts}
    if not isinstance(detector, dict) or set(detector) - set(parts):
        raise ParameterError(f"detector must be a PartDetector or a dict of part ({parts}) to PartDetector, got "
                             f"{detector!r}")
    out = {}
    for part in parts:
        d = detector.get(part, PartDetector())
        if not isinstance(d, PartDetector):
            raise ParameterError(f"detector[{part!r}] must be a PartDetector, got {d!r}")
        out[part] = d
    return out


class MismatchMonitor(ParamsMixin):
    """Detect model-plant mismatch per model part from routine closed-loop data (module docstring).

    ``__init__`` only stores its keyword arguments (scikit-learn's estimator contract); they are checked by
    :meth:`fit`. Fitted attributes end in ``_``; ``get_params(deep=True)`` reaches the parts' parameters as
    ``identifier__na``, ``votes__n_recent``, and so on.

    Parameters
    ----------
    centres : array_like of shape (n_actuators,)
        The controller's actuator response centres in bin coordinates.
    bin_width : float
        CD bin width in mm.
    delay : int
        The controller's delay in samples.
    window, step : int
        Window length and the scans between window ends (paper: 400 and 100, 80 and 20 min at 12 s).
    identifier : WindowIdentifier, optional
        Identification settings of every window (default ``WindowIdentifier()``).
    features : dict of str to feature map, optional
        Feature maps that replace the defaults of their parts (``TemporalFeatures()``, ``SpatialFeatures()``,
        ``NoiseFeatures()``); a registered part (:func:`cdmpm.features.register_part`) is added this way.
    detector : PartDetector or dict of str to PartDetector, optional
        The detector of every part, or per part (default ``PartDetector()``: the calibrated Gaussian model at a
        false-alarm rate of 0.01, its threshold's scale pooled with the training windows' standard errors where
        the part has them, ``scale="auto"``).
    votes : VoteRule, optional
        The vote over recent windows (default ``VoteRule()``: 3 of the last 5).
    n_jobs : int, optional
        Threads that identify the windows of :meth:`fit` and :meth:`score` (and of a block given to
        :meth:`update`): None or -1 for every core, 1 for serial, -2 for all but one. The windows are
        independent and the rest runs in time order, so the report is the same bit for bit for any value.
    local_radius : {"response", "zones"} or float
        The radius (bins) of the spatial summary's near sum; the far sum's is twice it
        (:func:`cdmpm.features.spatial_summary`). ``"response"`` (default): 1.5 half-widths at half maximum of
        the response the training windows identify (:func:`cdmpm.features.response_radius`, fitted as
        ``local_radius_``; twice the actuator spacing if it has no half maximum); ``"zones"``: twice the median
        actuator spacing rounded to whole bins (the rule of saved formats up to 5); a number: that radius. The
        response's extent, not the actuator spacing, separates the knots that carry its gain from those that
        are mostly noise (docs/monitoring.md). A change takes effect at the next :meth:`fit`.
    **deprecated
        The first release's flat keyword arguments (``na``, ``n_recent``, ``alpha``, ...), mapped to the parts
        with a DeprecationWarning (:data:`DEPRECATED`).

    Attributes
    ----------
    identifier_ : WindowIdentifier
        Fitted on the training period (its operating point and priors).
    detectors_ : dict of str to PartDetector
        Fitted per part (``detectors_[part].model_``, ``.calibration_``).
    calibration_ : dict of str to Calibration or None
        How each part's alarm threshold was set (None: the SVM's own decision).
    variance_train_ : float
        ``J_train``: mean over training windows of the mean output variance over bins.
    n_train_windows_ : int
        Identifiable training windows.
    n_bins_ : int
    local_radius_ : float
        The spatial summary's radius the monitor was fitted with (bins).
    training_report_ : MonitorReport
        The training windows scored by the fitted monitor.
    state_ : StreamState
        The stream (:meth:`update`); saved with the monitor.
    """

    _PARAMS = ("centres", "bin_width", "delay", "window", "step", "identifier", "features", "detector", "votes",
               "n_jobs", "local_radius")
    # The parts that get_params(deep=True) and set_params reach, and what None stands for.
    _PARTS = {
        "identifier": lambda v: WindowIdentifier() if v is None else v,
        "features": lambda v: _features_of(v),
        "detector": lambda v: PartDetector() if v is None else v,
        "votes": lambda v: VoteRule() if v is None else v,
    }

    def __init__(self, *, centres, bin_width, delay=2, window=400, step=100, identifier=None, features=None,
                 detector=None, votes=None, n_jobs=None, local_radius="response", **deprecated):
        self.centres = centres
        self.bin_width = bin_width
        self.delay = delay
        self.window = window
        self.step = step
        self.identifier = identifier
        self.features = features
        self.detector = detector
        self.votes = votes
        self.n_jobs = n_jobs
        self.local_radius = local_radius
        if isinstance(detector, str):  # the first release's detector="gaussian" | "svm"
            self.detector = None
            deprecated = {**deprecated, "detector": detector}
        if deprecated:
            _apply_deprecated(self, deprecated)

    # -- checks -------------------------------------------------------------------------------------------------------

    def _setup(self) -> _Setup:
        return _Setup(self)

    def _arrays(self, y, u, setup: _Setup, y_name: str, u_name: str):
        y, u = scan_pair(y, u, setup.nominal.centres.size, y_name=y_name, u_name=u_name)
        self._check_widths(y, u, setup, y_name, u_name)
        if y.shape[0] < setup.window:
            raise DataError(f"{y_name} has {y.shape[0]} scans, fewer than one window of {setup.window}")
        return y, u

    def _check_widths(self, y, u, setup: _Setup, y_name: str, u_name: str) -> None:
        n_act = setup.nominal.centres.size
        if u.shape[1] != n_act:
            raise DimensionError(f"{u_name} has {u.shape[1]} actuator columns but centres has {n_act} entries")
        n_bins = getattr(self, "n_bins_", None)
        if n_bins is not None and y.shape[1] != n_bins:
            raise DimensionError(f"{y_name} has {y.shape[1]} bins but the monitor was fitted on {n_bins}")
        vb = setup.identifier.valid_mask()
        if vb is not None and vb.shape != (y.shape[1],):
            raise DimensionError(f"valid_bins must have shape ({y.shape[1]},), got {vb.shape}")

    def _check_fitted(self) -> None:
        if not hasattr(self, "detectors_"):
            raise ParameterError("this MismatchMonitor is not fitted yet: call fit(y_train, u_train) or load()")

    # -- windows ------------------------------------------------------------------------------------------------------

    def _row(self, ys, us, identifier: WindowIdentifier, setup: _Setup) -> dict:
        """One identified window from the scans ``ys``, ``us`` that end with it (its ``window`` scans, and before
        them up to ``span - window`` that a longer part reads): its estimate and output variance."""
        W = setup.window
        yw, uw = ys[-W:], us[-W:]
        history = (ys[:-W], us[:-W]) if ys.shape[0] > W else None
        return {"estimate": identifier.estimate(yw, uw, setup.nominal, setup.needs, history),
                "variance": _output_variance(yw, identifier.valid_mask())}

    def _rows(self, y, u, ends, identifier, setup, *, progress=False, desc="windows") -> list:
        """The identified windows ending at ``ends``, in order, on ``n_jobs`` threads."""
        span = setup.span
        return map_ordered(lambda e: self._row(y[max(e - span, 0):e], u[max(e - span, 0):e], identifier, setup),
                           list(ends), setup.n_jobs, progress=_progress(progress, desc, len(ends)))

    def _features(self, est: WindowEstimate, setup: _Setup) -> dict:
        """The feature vector of each part of one window (NaN for a window that is not identifiable)."""
        if not est.identifiable:
            return {part: np.full(n, np.nan) for part, n in setup.sizes().items()}
        return {part: f(est, setup.nominal) for part, f in setup.features.items()}

    def _inputs(self, est: WindowEstimate, feats: dict, setup: _Setup) -> dict:
        """What each part's detector reads of one window: its features, followed by their standard errors for a
        detector with ``scale="window"``."""
        out = dict(feats)
        for part in setup.by_window:
            se = (setup.features[part].standard_errors(est, setup.nominal) if est.identifiable
                  else np.full(feats[part].size, np.nan))
            out[part] = np.concatenate([feats[part], se])
        return out

    # -- fit ----------------------------------------------------------------------------------------------------------

    def fit(self, y_train, u_train, *, progress: bool = False) -> MismatchMonitor:
        """Train on normal operation: identify every window, fit and calibrate one detector per part.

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
        setup = self._setup()
        self.n_bins_ = None  # a refit may change the number of bins
        y, u = self._arrays(y_train, u_train, setup, "y_train", "u_train")
        identifier = copy.deepcopy(setup.identifier).fit(y, u, setup.nominal, window=setup.window, step=setup.step)
        ends = window_ends(y.shape[0], setup.window, setup.step)
        rows = self._rows(y, u, ends, identifier, setup, progress=progress, desc="training windows")
        self.n_bins_ = int(y.shape[1])
        return self._fit_rows(ends, rows, identifier, setup)

    def _fit_rows(self, ends, rows, identifier: WindowIdentifier, setup: _Setup | None = None) -> MismatchMonitor:
        """Fit the detectors of every part on identified training windows."""
        setup = self._setup() if setup is None else setup
        ok = [r for r in rows if r["estimate"].identifiable]
        if len(ok) < _MIN_TRAINING_WINDOWS:
            raise DataError(f"y_train gave {len(ok)} identifiable windows of {len(rows)}; the monitor needs at "
                            f"least {_MIN_TRAINING_WINDOWS} (more training data, or data with more excitation)")
        radius = _radius_rule(self.local_radius)
        if self.local_radius == "response":
            fitted = response_radius([r["estimate"].spatial for r in ok], setup.nominal.bin_width, setup.nominal.p)
            radius = fitted if np.isfinite(fitted) else None
        setup.nominal = dataclasses.replace(setup.nominal, radius=radius)
        self.local_radius_ = setup.nominal.local_radius
        feats = [self._inputs(r["estimate"], self._features(r["estimate"], setup), setup) for r in ok]
        rule = setup.votes
        self.detectors_ = {}
        for i, part in enumerate(setup.parts):
            det = setup.detectors[part]
            fraction = setup.fractions[part]
            # The target is the rate of alarms (a vote over the part's n_recent windows); each window may exceed
            # more often.
            own = rule.of(part)
            rate = 0.0 if det.false_alarm_rate is None else window_rate(
                float(det.false_alarm_rate), n_recent=int(own.n_recent), window_fraction=fraction,
                votes=own.votes_needed, n_average=int(rule.n_average))
            X = np.array([f[part] for f in feats])
            # A window without this part's feature (a longer part window not yet filled) is not a training window
            # of the part.
            has = np.all(np.isfinite(X), axis=1)
            X = X[has]
            if X.shape[0] < _MIN_TRAINING_WINDOWS:
                hint = (" or standard errors (its feature map gives none: use scale='training')"
                        if part in setup.by_window else "")
                raise DataError(f"y_train gave {X.shape[0]} windows with features{hint} of the {part} part; it "
                                f"needs at least {_MIN_TRAINING_WINDOWS} (more training data, or a shorter part "
                                f"window)")
            errors = self._training_errors(part, [r for r, h in zip(ok, has) if h], X.shape[1], setup) \
                if det.pools_errors else None
            if errors is None and det.scale == "pooled":
                raise DataError(f"detector[{part!r}] has scale='pooled', but features[{part!r}] gives no standard "
                                f"errors of the training windows (FeatureMap.standard_errors): use scale='training'")
            # Windows within ceil(part window / step) - 1 of a held-out block share scans with it.
            self.detectors_[part] = det.clone().fit(
                X, part=part, index=i, window_rate=rate, guard=-(-setup.part_windows[part] // setup.step) - 1,
                window_fraction=fraction, n_covariates=setup.features[part].n_covariates(setup.nominal),
                errors=errors)
        variances = np.array([r["variance"] for r in rows])
        if not np.isfinite(variances).any():
            raise DataError("y_train has no bin with readings in any window")
        self.identifier_ = identifier
        self.variance_train_ = float(np.nanmean(variances))
        self.n_train_windows_ = len(ok)
        self.training_report_, _ = self._report(ends, np.full(len(ends), np.nan), rows, rule.start(setup.parts),
                                                setup)
        self.reset()
        return self

    @staticmethod
    def _training_errors(part: str, rows, n_columns: int, setup: _Setup):
        """The standard errors of a part's tested features in its training windows, or None where its feature map
        gives none for some feature (the detector then calibrates on the training spread alone)."""
        n_tested = n_columns - setup.features[part].n_covariates(setup.nominal)
        E = np.array([setup.features[part].standard_errors(r["estimate"], setup.nominal)[:n_tested]
                      for r in rows]).reshape(-1, n_tested)
        with np.errstate(invalid="ignore"):
            ok = np.any(np.isfinite(E) & (E > 0), axis=0)
        return E if E.shape[0] and np.all(ok) else None

    @property
    def calibration_(self) -> dict:
        self._check_fitted()
        return {part: d.calibration_ for part, d in self.detectors_.items()}

    # -- score --------------------------------------------------------------------------------------------------------

    def score(self, y, u, *, t0: int = 0, ts=None, progress: bool = False, client=None) -> MonitorReport:
        """Score every complete window of ``(y, u)``: one report row per window.

        Windows end at ``t0 + window, t0 + window + step, ...`` (``end`` counts scans from ``t0``); the votes start
        fresh (the stream state ``state_`` is neither used nor changed: :meth:`update` continues a stream).

        Parameters
        ----------
        y : array_like of shape (n_scans, n_bins)
        u : array_like of shape (n_scans, n_actuators)
        t0 : int
            Sample index of the first scan (to label ``end`` in the record's own time).
        ts : array_like of shape (n_scans,), optional
            Timestamps of the scans (the report's ``ts`` is that of each window's last scan).
        progress : bool
            Show a progress bar.
        client : distributed.Client, optional
            Identify the windows as tasks on this Dask cluster (:mod:`cdmpm.cluster`; needs the ``dask`` extra);
            ``y``, ``u`` and ``ts`` may then be dask arrays (a :func:`cdmpm.io.open_zarr` record), which are read
            window by window on the workers, never whole. The rows equal those of the serial ``score`` bit for bit.

        Returns
        -------
        MonitorReport
        """
        self._check_fitted()
        setup = self._setup()
        t0 = check_int(t0, "t0", minimum=0)
        if client is None:
            y, u = self._arrays(y, u, setup, "y", "u")
            ts = timestamps(ts, y.shape[0])
            ends = window_ends(y.shape[0], setup.window, setup.step)
            rows = self._rows(y, u, ends, self.identifier_, setup, progress=progress)
            ts_end = ts[ends - 1] if ends.size else ts[:0]
        else:
            from . import cluster

            ends, ts_end, rows = cluster.score_windows(self, y, u, ts, setup, client, progress=progress)
            return self._report_in_blocks(ends + t0, ts_end, rows, setup)
        rep, _ = self._report(ends + t0, ts_end, rows, setup.votes.start(setup.parts), setup)
        return rep

    def _report_in_blocks(self, ends, ts, rows, setup: _Setup) -> MonitorReport:
        """The report of rows that arrive in time order (an iterator), built ``_REPORT_BLOCK`` windows at a time
        with the votes carried over, so only a block of rows (their estimates) is held at once: the same report
        as one :meth:`_report` of them all (as :meth:`update` in chunks equals ``score``)."""
        state = setup.votes.start(setup.parts)
        reports = []
        for a in range(0, max(len(ends), 1), _REPORT_BLOCK):
            block = list(itertools.islice(rows, _REPORT_BLOCK))
            rep, state = self._report(ends[a:a + len(block)], ts[a:a + len(block)], block, state, setup)
            reports.append(rep)
        return MonitorReport.concat(reports)

    def _decision(self, part: str, x, setup: _Setup) -> float:
        return float(self.detectors_[part].decision(x[None], variance_factor=setup.variance_factors[part])[0])

    def _report(self, ends, ts, rows, state: VoteState, setup: _Setup) -> tuple:
        """The report of identified windows in time order, and the vote state after them."""
        n = len(rows)
        parts = setup.parts
        per_window = [self._features(r["estimate"], setup) for r in rows]
        inputs = [self._inputs(r["estimate"], f, setup) for r, f in zip(rows, per_window)]
        sizes = setup.sizes()
        feats = {part: np.array([f[part] for f in per_window]).reshape(n, sizes[part]) for part in parts}
        p = {part: np.full(n, np.nan) for part in parts}
        s = {part: np.zeros(n) for part in parts}
        alarm = {part: np.zeros(n, bool) for part in parts}
        est_cols = {k: np.zeros(n) for k in ("gain", "width", "divergence", "attenuation", "f", "excitation",
                                             "baseline_index", "output_variance", "f_se", "gain_se", "width_se",
                                             "divergence_se", "attenuation_se", "delta0", "delta1", "delta0_se",
                                             "delta1_se")}
        ident = np.array([r["estimate"].identifiable for r in rows], bool)
        held = np.zeros(n, bool)
        verdicts = []
        threshold = {part: float(setup.votes.of(part).threshold) for part in parts}
        for i, r in enumerate(rows):
            if ident[i]:
                state, means = setup.votes.remember(state, {part: inputs[i][part] for part in parts})
                for part, x in means.items():
                    if x is not None:  # scored once n_average windows are in
                        p[part][i] = self._decision(part, x, setup)
            state, s_i, held[i] = setup.votes.push(state, {part: p[part][i] for part in parts},
                                                   window=setup.window, step=setup.step, holds=setup.process_parts)
            for part in parts:
                s[part][i] = s_i[part]
                alarm[part][i] = bool(ident[i] and s_i[part] >= threshold[part])
            J = r["variance"]
            est_cols["baseline_index"][i] = (min(1.0, self.variance_train_ / J) if J > 0
                                             else (1.0 if J == 0 else np.nan))
            est_cols["output_variance"][i] = J
            est = r["estimate"]
            for k, v in zip(("gain", "width", "divergence", "attenuation"), est.spatial):
                est_cols[k][i] = v
            for k, v in zip(("gain_se", "width_se", "divergence_se", "attenuation_se"), est.spatial_se):
                est_cols[k][i] = v
            for k, v in zip(("delta0", "delta1", "delta0_se", "delta1_se"), (*est.alignment, *est.alignment_se)):
                est_cols[k][i] = v
            est_cols["f"][i] = est.f
            est_cols["f_se"][i] = est.f_se
            est_cols["excitation"][i] = est.excitation
            verdicts.append(verdict_of(bool(ident[i]), {part: alarm[part][i] for part in parts}))
        rep = MonitorReport(
            end=np.asarray(ends, dtype=np.int64), ts=np.asarray(ts, dtype=float), p=p, s=s, alarm=alarm,
            verdict=np.array(verdicts, dtype=str) if n else np.array([], dtype=str), identifiable=ident,
            noise_hold=held, features=feats, window=setup.window,
            calibration={part: None if d.calibration_ is None else d.calibration_.to_dict()
                         for part, d in getattr(self, "detectors_", {}).items()},
            **est_cols,
        )
        return rep, state

    # -- streaming ----------------------------------------------------------------------------------------------------

    def reset(self, *, t0: int = 0) -> MismatchMonitor:
        """Start a new stream: the next scan :meth:`update` accepts is scan ``t0``."""
        self._check_fitted()
        setup = self._setup()
        n_act, n_bins = setup.nominal.centres.size, int(self.n_bins_ or 0)
        self.state_ = StreamState(t0=check_int(t0, "t0", minimum=0), count=0, y=np.zeros((0, n_bins)),
                                  u=np.zeros((0, n_act)), ts=np.zeros(0), votes=setup.votes.start(setup.parts))
        return self

    def update(self, y, u, *, ts=None) -> MonitorReport:
        """Add one scan or a block of scans; return the report of the windows they complete (possibly empty).

        Windows end every ``step`` scans once ``window`` scans have been seen, exactly as in :meth:`score` of the
        whole stream: feeding a record in chunks of any sizes gives the rows of ``score`` on the record, and the
        votes continue across calls. A scan of NaN is a missing scan, as in batch. A rejected call (wrong shape
        or type) raises and leaves the stream as it was.

        Parameters
        ----------
        y : array_like of shape (n_bins,) or (k, n_bins)
        u : array_like of shape (n_actuators,) or (k, n_actuators)
        ts : float or array_like of shape (k,), optional
            Timestamps of the scans.

        Returns
        -------
        MonitorReport
        """
        self._check_fitted()
        setup = self._setup()
        y, u = as_block(y, "y"), as_block(u, "u")
        if y.shape[0] != u.shape[0]:
            raise DimensionError(f"y and u must hold the same number of scans, got {y.shape[0]} and {u.shape[0]}")
        self._check_widths(y, u, setup, "y", "u")
        ts = timestamps(ts, y.shape[0])
        st = self.state_
        k, W = y.shape[0], setup.window
        ys, us, tss = (np.concatenate([st.y, y]), np.concatenate([st.u, u]), np.concatenate([st.ts, ts]))
        base = st.count - st.y.shape[0]  # stream index of ys[0]
        first = max(W, st.count + 1)
        first += (-(first - W)) % setup.step
        ends = np.arange(first, st.count + k + 1, setup.step, dtype=np.int64)
        rows = self._rows(ys, us, ends - base, self.identifier_, setup)
        rep, votes = self._report(ends + st.t0, tss[ends - base - 1], rows, st.votes, setup)
        keep = setup.span - 1
        self.state_ = StreamState(t0=st.t0, count=st.count + k, y=ys[-keep:].copy() if keep else ys[:0],
                                  u=us[-keep:].copy() if keep else us[:0], ts=tss[-keep:].copy() if keep else tss[:0],
                                  votes=votes)
        return rep

    # -- save / load --------------------------------------------------------------------------------------------------

    def save(self, path, *, overwrite: bool = False) -> tuple:
        """Write the fitted monitor and its stream state as ``<path>.json`` and ``<path>.npz``. No pickle.

        ``path`` may end in ``.json`` or have no suffix. Existing files are kept unless ``overwrite``. The write is
        atomic: a crash at any moment leaves the previous files or the new ones, never a mix. Returns the two
        paths.
        """
        return persist.save(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path) -> MismatchMonitor:
        """Read a monitor written by :meth:`save` (JSON and NPZ, read without pickle), with its stream state.

        Monitors saved by cdmpm 0.1 (format 1) load too, with a fresh stream.
        """
        return persist.load(cls, path)


# -- the first release's flat arguments ----------------------------------------------------------------------------

#: Flat keyword arguments of the first release: old name -> (part, new name). ``alpha*`` set the SVM's inflation
#: per part; ``regularization`` and ``detrend`` map to the identifier's ``priors`` and ``operating_point``.
DEPRECATED = {
    **{k: ("identifier", k) for k in ("na", "nb", "p", "n_iter", "tol", "init_spatial", "priors",
                                      "operating_point", "valid_bins", "backend")},
    "regularization": ("identifier", "priors"), "detrend": ("identifier", "operating_point"),
    "temporal_features": ("temporal", "kind"), "n_temporal": ("temporal", "n_lags"),
    "n_temporal_nonparametric": ("temporal", "n_nonparametric"), "spatial_features": ("spatial", "kind"),
    "n_noise": ("noise", "n_lags"),
    **{k: ("detector", k) for k in ("false_alarm_rate", "shrinkage", "n_folds", "n_resample", "nu", "resampling",
                                    "variance_kept", "variance_floor", "seed")},
    "detector": ("detector", "kind"), "gamma": ("detector", "rbf_gamma"), "alpha": ("detector", "inflation"),
    "alpha_temporal": ("detector", "inflation"), "alpha_spatial": ("detector", "inflation"),
    "alpha_noise": ("detector", "inflation"),
    **{k: ("votes", k) for k in ("n_recent", "threshold", "noise_holdoff", "n_average")},
}


def _apply_deprecated(mon: MismatchMonitor, kw: dict) -> None:
    unknown = sorted(set(kw) - set(DEPRECATED))
    if unknown:
        raise TypeError(f"MismatchMonitor() got unexpected keyword arguments {unknown}")
    warnings.warn(f"MismatchMonitor({', '.join(sorted(kw))}=...) is deprecated: set them on the parts "
                  f"(identifier=WindowIdentifier(...), features=..., detector=PartDetector(...), votes=VoteRule(...)); "
                  f"see cdmpm.monitor.DEPRECATED", DeprecationWarning, stacklevel=3)
    ident = copy.deepcopy(mon.identifier) if mon.identifier is not None else WindowIdentifier()
    rule = copy.deepcopy(mon.votes) if mon.votes is not None else VoteRule()
    feats = _features_of(mon.features)
    feats = {k: copy.deepcopy(v) for k, v in feats.items()}
    base = mon.detector if isinstance(mon.detector, PartDetector) else PartDetector()
    det_kw: dict = {}
    inflation: dict = {}
    for old, value in kw.items():
        part, new = DEPRECATED[old]
        if old == "regularization" and value == "kernel":
            continue  # "none" or a Regularization are values of priors as they are
        if old == "detrend":
            if value is True:
                continue
            value = "none" if value is False else tuple(value)
        if part == "identifier":
            setattr(ident, new, value)
        elif part == "votes":
            setattr(rule, new, value)
        elif part in FEATURE_PARTS:
            setattr(feats[part], new, value)
        elif old == "alpha":
            try:
                values = [float(a) for a in value]
            except (TypeError, ValueError):
                raise ParameterError(f"alpha must be three numbers (temporal, spatial, noise), got {value!r}") from None
            if len(values) != 3:
                raise ParameterError(f"alpha must be three numbers (temporal, spatial, noise), got {value!r}")
            for name, a in zip(("temporal", "spatial", "noise"), values):
                inflation.setdefault(name, a)
        elif old.startswith("alpha_"):
            if value is not None:
                inflation[old[len("alpha_"):]] = value
        else:
            det_kw[new] = value
    mon.identifier, mon.votes, mon.features = ident, rule, feats
    params = {**base.get_params(), **det_kw}
    if inflation:
        mon.detector = {part: PartDetector(**{**params, "inflation": inflation.get(part)}) for part in feats}
    else:
        mon.detector = PartDetector(**params)


# -- helpers --------------------------------------------------------------------------------------------------------


def _progress(show: bool, desc: str, total: int):
    """A wrapper that shows a progress bar over a stream of windows, or None."""
    if not show:
        return None
    from tqdm import tqdm

    return lambda items: tqdm(items, desc=desc, unit="window", leave=False, total=total)
