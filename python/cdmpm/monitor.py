"""Model-plant mismatch monitor (SPEC section 4, paper Sec. 4): moving-window identification, one resampled
one-class SVM per model part, scores, alarms, verdicts, and the variance-based baseline.

How it works
------------
Every ``step`` scans a window of the last ``window`` scans is identified with :func:`cdmpm.identify`. Each window
gives three feature vectors (:mod:`cdmpm.features`): temporal (the unit-gain impulse response, see below),
spatial (by default the knots ``c_als * B(1) / A(1)``; SPEC's ``c`` after step 6 on request, see below) and noise
(coefficients 1..n_noise of ``1/A``). On training data of
normal operation, per part and per coefficient, the mean ``mu_k`` and the standard deviation ``sd_k`` over the
training windows are estimated; each feature is standardised as ``z_k = (x_k - mu_k) / sd_k`` (a coefficient that
never varies in training, such as the IR before the delay, keeps ``sd_k = 1``); ``n_resample`` synthetic vectors
are drawn in these coordinates (see "Resampling" below: by default from the principal components of the
standardised training windows, a deliberate deviation from SPEC's per-coefficient rule), and a scikit-learn
``OneClassSVM`` with an RBF kernel is fitted to them. The decision value ``p`` of a window
(paper eq. 28) is positive inside the normal cluster. The score ``s`` is the fraction of the last ``n_recent``
windows with ``p < 0`` (eq. 31; windows before the first and windows that are not identifiable count as not
negative, and the divisor is always ``n_recent``); an alarm is ``s >= threshold``.

Defaults and the rules behind them
----------------------------------
- ``window=400``, ``step=100``, ``n_recent=5``, ``threshold=0.6``, ``alpha=(3, 1.5, 3)`` for (temporal, spatial,
  noise), ``n_resample=500``: the paper's values (Table 3 and Sec. 5.2).
- Standardisation before the SVM: the RBF kernel compares distances, and the raw coefficients differ in scale by
  orders of magnitude (IR tails against the peak); standardising makes each coefficient count in units of its
  own training spread.
- ``gamma="scale"``: ``1 / (n_features * Var(Z))`` of the resampled set ``Z`` (scikit-learn's rule), which is
  ``~ 1 / (alpha * n_features)``: the kernel width follows the spread of the cluster and its dimension, not one
  example.
- ``nu=0.02``: at most about 2 % of the synthetic normal vectors fall outside the boundary; it is a small
  false-alarm budget per window before the ``n_recent`` vote.

Resampling: decorrelated, not per coefficient (a documented deviation from SPEC section 4)
-------------------------------------------------------------------------------------------
SPEC (paper 4.2.2) draws every coefficient independently from ``N(mu_k, alpha * sd_k^2)``
(``resampling="per_coefficient"``, kept as an option). The FIR coefficients of a window are strongly correlated
(the unit-gain parametric IR is a function of ``f`` alone; the spatial knots move together with the gain), so the
independent draws give an isotropic cloud in standardised units while the real windows vary along a few
correlated directions with up to ``d`` times the per-coefficient variance: a normal window that moves along
such a direction falls outside (the false alarms), and the same miscalibration is what made a one-coordinate
change look small in 100 dimensions. The default ``resampling="covariance"`` applies the per-coefficient rule to
the decorrelated representation instead: with ``lam_j, v_j`` the eigenpairs of the covariance of the
standardised training windows, the leading ``k`` components holding ``variance_kept`` (0.95) of the variance are
drawn at ``alpha * max(lam_j, floor)`` and every other direction at ``alpha * variance_floor`` (0.1 of a
coefficient's variance), i.e. ``N(mu, alpha * (V_k L_k V_k^T + floor (I - V_k V_k^T)))`` in standardised units.
Each part draws from its own random stream (``seed``, part index).

Measured (offline replay of the same windows, seeds 0-4, SPEC alpha, nu=0.02, gamma="scale"; the real monitor
gives the same figures): checks failed of the issue-4 acceptance (Example 2) plus the matrix test
(``tests/test_monitor.py``), summed over 5 seeds and three resampling seeds: per coefficient 40/37/35,
decorrelated 8/11/7. Example 2, spatial / temporal alarm fraction before the width change, per coefficient vs
decorrelated: seed 0 0.00/0.00 vs 0.00/0.00; seed 1 0.05/0.00 vs 0.05/0.00; seed 2 0.00/0.08 vs 0.00/0.00
(temporal after the width change 0.26 vs 0.24); seed 3 0.08/0.00 vs 0.08/0.00. No-change false spatial alarms
seed 0: 0.11 vs 0.00; temporal false alarms before every change on seed 2: 0.14 vs 0.00. ``variance_kept`` 0.9
to 0.99, ``variance_floor`` 0.05 to 0.3, nu 0.01 to 0.05 and half the kernel coefficient gave within +-3
failures of the default; twice the kernel coefficient was much worse (31-48). Whitening (Mahalanobis
coordinates) or a residual-norm coordinate were worse (the in-sample subspace under-estimates new windows).

The temporal feature (measured; see ``benches/study_scenarios.py``)
-------------------------------------------------------------------
SPEC section 4 leaves open the nonparametric unit-gain ``q^-d B/A`` or the fitted ``q^-d h / (1 - f q^-1)``.
Measured on the scenario matrix, seeds 0-2, alarm fraction of windows once the change has settled
(``temporal_features=...``; see the report of issue 4 for the table):

- parametric: time constant x2 -> 1.00, delay + 1 -> ~1.00, noise change -> <= 0.12, no change -> 0.00;
- nonparametric: time constant x2 -> 1.00, delay + 1 -> 0.00-0.37 (missed), noise change -> 0.00.

The parametric IR catches the delay change: the first-order fit with the assumed delay gets slower (``f`` rises),
which moves the whole response, while the high-order ``B/A`` under kernel regularisation absorbs the extra delay
in its first coefficients, a change the window-to-window spread hides. The default ``"combined"`` concatenates
the parametric IR (``n_temporal`` = 50 values) with the first ``n_temporal_nonparametric`` (10) values of the
nonparametric one. The delay change shows there as a drop of the lag-2 coefficient by 7-10 training standard
deviations (seeds 0-2), which 50 nonparametric values (the earlier default) dilute: with the decorrelated
resampling, delay + 1 was found in 0.63 / 0.74 of the settled windows (seeds 1, 2) with 50 values against 0.96
/ 0.89 with 10.

The spatial feature (measured the same way)
-------------------------------------------
``spatial_features="rescaled"`` is SPEC's ``c`` after step 6; it carries the gain of the first-order fit, so a
temporal mismatch leaks into it: spatial alarm fraction after the change 0.38-0.62 (time constant x2) and
0.19-0.67 (delay + 1). The default ``"nonparametric"``, ``c_als * B(1) / A(1)``, gave 0.12-0.50 and 0.00-0.07,
and the same detection of gain and width changes.

Noise-onset hold-off
--------------------
A window that straddles a change of the noise model holds two noise models, which one ``A(q)`` cannot fit; in
closed loop the coloured residual then biases ``B`` and ``c`` for as long as the window overlaps the change (in
Example 2 the spatial part voted "outside" in the 6 windows ending 6100-6600, then returned inside). So when the
noise part turns negative after a window inside (the start of a run outside), the spatial and temporal votes of
that window and of the next ``noise_holdoff - 1`` are counted as not negative (the report's ``noise_hold``
column). If the noise part returns inside during the hold, the onset was a blip: the hold ends and the held
votes count again. A process mismatch that starts with the noise change is found once the hold ends.

Kernel priors per window
------------------------
By default (``priors="window"``) every window tunes its own kernel priors by marginal likelihood. Tuning them once
on training data and holding them fixed (``priors="training"``) is about 30 % faster, but the fixed prior of the
spatial knots is not invariant to a change of the noise model: after Example 2's noise change the spread of the
knots grew about 30-fold in variance and the spatial part alarmed on a pure noise change (the false alarm SPEC
section 4 warns of). With per-window priors it stays at the training spread.

Operating point from the training period
----------------------------------------
SPEC has identification remove each window's per-bin mean of ``y`` and per-actuator mean of ``u``. In closed loop
those means correlate with the noise through the feedback, which biases every window's estimates by about
1/window and adds window-to-window spread (:func:`cdmpm.identify`, parameter ``detrend``). By default
(``operating_point="training"``, with ``detrend=True``) the monitor takes the offsets from the whole training
period instead and removes the same offsets from every window, training and scoring alike; ``"window"`` restores
SPEC's per-window means (use it when the operating point moves between training and scoring, e.g. across grade
changes). Measured with everything else at its default: Example 2 on seeds 0-4 went from 3 of 5 seeds failing the
acceptance (spatial false alarms 0.054 and 0.081 before the width change on seeds 1 and 3, temporal alarms 0.24
after it on seed 2) to all five passing with no false alarm at all; on the scenario matrix (``cdmpm study --seeds
0 1 2 3 4``) every false-alarm rate before a change is 0.00, the changed part alarms in 0.83-1.00 of the settled
windows, and the only check left failing is time constant x2 on seed 2 (spatial alarms in 0.25 of the windows
after the change, limit 0.2; verdict right in 0.75).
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
from .errors import DataError, DimensionError, NotIdentifiableError, ParameterError
from .identify import Regularization, identify
from .model import SpatialParams
from .report import PARTS, MonitorReport, verdict_of

__all__ = ["RESAMPLING_KINDS", "MismatchMonitor", "OneClassModel"]

_FORMAT = "cdmpm.MismatchMonitor"
_FORMAT_VERSION = 1
_MIN_TRAINING_WINDOWS = 3


class OneClassModel:
    """A fitted one-class SVM of one model part, evaluated in NumPy (so it saves and reloads exactly).

    ``decision(X) = sum_i dual_coef_i exp(-gamma |z - sv_i|^2) + intercept`` with ``z = (X - mean) / scale``;
    identical to ``sklearn.svm.OneClassSVM.decision_function`` of the model it was taken from.

    Attributes
    ----------
    mean, scale : ndarray of shape (n_features,)
        Standardisation from the training windows.
    support_vectors : ndarray of shape (n_sv, n_features)
        In standardised coordinates.
    dual_coef : ndarray of shape (n_sv,)
    intercept : float
        ``-rho``.
    gamma : float
    """

    def __init__(self, mean, scale, support_vectors, dual_coef, intercept, gamma):
        self.mean = np.asarray(mean, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.support_vectors = np.asarray(support_vectors, dtype=float)
        self.dual_coef = np.asarray(dual_coef, dtype=float).ravel()
        self.intercept = float(intercept)
        self.gamma = float(gamma)

    @classmethod
    def fit(cls, X, alpha, *, n_resample, nu, gamma, rng, resampling="covariance", variance_kept=0.95,
            variance_floor=0.1) -> OneClassModel:
        """Standardise by the windows ``X``, resample (module docstring), fit an RBF ``OneClassSVM``.

        ``resampling="per_coefficient"``: ``N(0, alpha)`` per standardised coefficient (SPEC's literal rule);
        ``"covariance"``: ``N(0, alpha * (V_k diag(max(lam_k, floor)) V_k^T + floor (I - V_k V_k^T)))``, the
        leading ``k`` principal components of the standardised windows (those that hold ``variance_kept`` of
        their variance) at their own variance and every other direction at ``variance_floor``. The resampled set
        is kept as ``resampled_`` (not saved).
        """
        from sklearn.svm import OneClassSVM

        X = np.asarray(X, dtype=float)
        mean = X.mean(axis=0)
        scale = X.std(axis=0, ddof=1)
        scale[~(scale > 0)] = 1.0
        Z = _resample((X - mean) / scale, alpha, int(n_resample), rng, resampling, variance_kept, variance_floor)
        # Kernel length scale^2 = the mean squared norm of the resampled cloud, d * Var(Z) (module docstring).
        g = 1.0 / (2.0 * Z.shape[1] * Z.var()) if gamma == "scale" else float(gamma)
        svm = OneClassSVM(kernel="rbf", nu=nu, gamma=g).fit(Z)
        model = cls(mean, scale, svm.support_vectors_, svm.dual_coef_, svm.intercept_[0], g)
        model.resampled_ = Z
        return model

    def standardise(self, X) -> np.ndarray:
        return (np.atleast_2d(np.asarray(X, dtype=float)) - self.mean) / self.scale

    def decision(self, X) -> np.ndarray:
        """Decision values of the rows of ``X`` (raw features), shape (n,); NaN rows give NaN."""
        Z = self.standardise(X)
        d2 = np.sum((Z[:, None, :] - self.support_vectors[None, :, :]) ** 2, axis=2)
        # A row-wise sum, not a matrix product: BLAS blocking would make a row's value depend on how many rows are
        # evaluated together, and streaming (one window) must equal batch scoring bit for bit.
        return np.sum(np.exp(-self.gamma * d2) * self.dual_coef, axis=1) + self.intercept

    def arrays(self, prefix: str) -> dict:
        return {f"{prefix}_mean": self.mean, f"{prefix}_scale": self.scale,
                f"{prefix}_support_vectors": self.support_vectors, f"{prefix}_dual_coef": self.dual_coef,
                f"{prefix}_intercept": np.float64(self.intercept), f"{prefix}_gamma": np.float64(self.gamma)}

    @classmethod
    def from_arrays(cls, npz, prefix: str) -> OneClassModel:
        """The model saved under ``prefix``; shapes and values are checked (a saved file is outside data)."""
        names = ("mean", "scale", "support_vectors", "dual_coef", "intercept", "gamma")
        a = {k: np.asarray(npz[f"{prefix}_{k}"]) for k in names}
        for k, v in a.items():
            if not (np.issubdtype(v.dtype, np.number) and not np.iscomplexobj(v)) or not np.all(np.isfinite(v)):
                raise DataError(f"{prefix}_{k} must hold finite real numbers")
        d = a["mean"].size
        sv = a["support_vectors"]
        if (a["mean"].ndim != 1 or d == 0 or a["scale"].shape != (d,) or sv.ndim != 2 or sv.shape[1] != d
                or a["dual_coef"].size != sv.shape[0] or a["intercept"].size != 1 or a["gamma"].size != 1):
            raise DataError(f"{prefix}: inconsistent shapes mean {a['mean'].shape}, scale {a['scale'].shape}, "
                            f"support_vectors {sv.shape}, dual_coef {a['dual_coef'].shape}")
        if not (np.all(a["scale"] > 0) and float(a["gamma"].ravel()[0]) > 0):
            raise DataError(f"{prefix}: scale and gamma must be > 0")
        return cls(a["mean"], a["scale"], sv, a["dual_coef"], float(a["intercept"].ravel()[0]),
                   float(a["gamma"].ravel()[0]))


RESAMPLING_KINDS = ("covariance", "per_coefficient")


def _resample(Zt, alpha, n, rng, kind, kept, floor) -> np.ndarray:
    """``n`` synthetic vectors around the standardised training windows ``Zt`` (``OneClassModel.fit``)."""
    d = Zt.shape[1]
    if kind == "per_coefficient":
        return rng.standard_normal((n, d)) * np.sqrt(alpha)
    if kind != "covariance":
        raise ValueError(f"unknown resampling {kind!r}; use one of {RESAMPLING_KINDS}")
    _, sv, vt = np.linalg.svd(Zt - Zt.mean(axis=0), full_matrices=False)
    lam = sv ** 2 / max(Zt.shape[0] - 1, 1)
    total = lam.sum()
    k = int(np.searchsorted(np.cumsum(lam) / total, kept) + 1) if total > 0 else 0
    k = min(k, lam.size)
    lead = np.maximum(lam[:k], floor)
    E = rng.standard_normal((n, d)) * np.sqrt(floor)
    E += (rng.standard_normal((n, k)) * np.sqrt(lead - floor)) @ vt[:k]
    return E * np.sqrt(alpha)


class _Votes:
    """The last ``n_recent`` negative decisions per part (paper eq. 31), with the noise-onset hold-off."""

    def __init__(self, n_recent: int, holdoff: int):
        self.n = n_recent
        self.holdoff = holdoff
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

    def __init__(self, window: int, m: int, n: int, t0: int, n_recent: int, holdoff: int):
        self.y = np.full((window, m), np.nan)
        self.u = np.full((window, n), np.nan)
        self.count = 0
        self.t0 = t0
        self.votes = _Votes(n_recent, holdoff)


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
        Variance inflation of the resampling for (temporal, spatial, noise), default (3, 1.5, 3);
        ``alpha_temporal``, ``alpha_spatial``, ``alpha_noise`` override single entries.
    n_resample : int
        Synthetic vectors per part (default 500).
    n_temporal, n_noise : int
        Lengths of the temporal (lag 0 first) and noise (lags 1..n) impulse responses (defaults 50, 30).
    n_temporal_nonparametric : int
        Lags of the nonparametric IR in ``temporal_features="combined"`` (default 10, module docstring).
    nu : float
        ``OneClassSVM`` nu (default 0.02).
    resampling : {"covariance", "per_coefficient"}
        Synthetic normal vectors from the leading principal components plus a floor (default) or per coefficient
        as in SPEC section 4 (module docstring).
    variance_kept : float
        Share of the training variance in the leading components (default 0.95).
    variance_floor : float
        Variance of every other direction, in units of a coefficient's training variance (default 0.1).
    gamma : "scale" or float
        RBF kernel coefficient on the standardised features (default ``"scale"``, module docstring).
    noise_holdoff : int, optional
        Windows whose process (spatial, temporal) votes are held after a noise-model change starts (default
        ``ceil(window / step) + 2``, the windows that straddle a change and its ramp; 0 disables).
    temporal_features : {"parametric", "nonparametric", "combined"}
        Temporal feature vector (default ``"combined"``, module docstring).
    priors : {"window", "training"}
        Tune the kernel priors in every window (default) or once on the first training window.
    operating_point : {"training", "window"}
        With ``detrend=True``: take the per-bin and per-actuator offsets removed before each identification from
        the whole training period (default), or from each window (SPEC's convention). Window means correlate with
        the noise through the feedback and bias every window's estimates by about 1/window (module docstring);
        the training means do not. Use ``"window"`` when the operating point drifts (grade changes) between
        training and scoring.
    seed : int
        Seed of the resampling.
    na, nb, p, n_iter, tol, init_spatial, regularization, valid_bins, detrend, backend
        Passed to :func:`cdmpm.identify` (a :class:`cdmpm.Regularization` fixes the priors for every window).

    Attributes
    ----------
    models_ : dict of str to OneClassModel
        One per part.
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
                 n_resample=500, n_temporal=50, n_temporal_nonparametric=10, n_noise=30, nu=0.02, gamma="scale",
                 resampling="covariance", variance_kept=0.95, variance_floor=0.1, noise_holdoff=None,
                 temporal_features="combined", spatial_features="nonparametric", priors="window",
                 operating_point="training", seed=0,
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
               "spatial_features", "priors", "operating_point", "seed", "na", "nb", "p", "n_iter", "tol",
               "init_spatial", "regularization", "valid_bins", "detrend", "backend")

    # -- checks -------------------------------------------------------------------------------------------------------

    def _checked(self) -> dict:
        """Validated copies of the parameters (raises errors that name the parameter)."""
        c = {}
        c["centres"] = as_float_vector(self.centres, "centres")
        c["bin_width"] = check_positive(self.bin_width, "bin_width")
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
            c["noise_holdoff"] = -(-c["window"] // c["step"]) + 2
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

    def _window_row(self, yw, uw, c, regularization) -> dict:
        res = self._identify(yw, uw, c, regularization)
        row = {"variance": _features.output_variance(yw, c["valid_bins"]), "identifiable": res is not None}
        if res is None:
            nan = float("nan")
            row.update(gain=nan, width=nan, divergence=nan, attenuation=nan, pole=nan, excitation=nan)
            n_t = c["n_temporal"] + (c["n_temporal_nonparametric"] if self.temporal_features == "combined" else 0)
            row["features"] = {"temporal": np.full(n_t, nan), "spatial": np.full(int(self.p), nan),
                               "noise": np.full(c["n_noise"], nan)}
            return row
        sp = res.spatial
        row.update(gain=sp.gain, width=sp.width, divergence=sp.divergence, attenuation=sp.attenuation, pole=res.f,
                   excitation=res.diagnostics.excitation)
        row["features"] = {
            "temporal": _features.temporal_features(res, c["n_temporal"], self.temporal_features,
                                                    n_nonparametric=c["n_temporal_nonparametric"]),
            "spatial": _features.spatial_features(res, self.spatial_features),
            "noise": _features.noise_features(res, c["n_noise"]),
        }
        row["result"] = res
        return row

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
            row = self._window_row(y[end - c["window"]:end], u[end - c["window"]:end], c, reg)
            if (self.priors == "training" and reg == "kernel" and row["identifiable"]
                    and self.regularization_ is None):
                # Hold the priors of the first identifiable window fixed; identify that one again under them.
                self.regularization_ = row["result"].regularization
                reg = self.regularization_
                row = self._window_row(y[end - c["window"]:end], u[end - c["window"]:end], c, reg)
            rows.append(row)
        ok = [r for r in rows if r["identifiable"]]
        if len(ok) < _MIN_TRAINING_WINDOWS:
            raise DataError(f"y_train gave {len(ok)} identifiable windows of {len(rows)}; the monitor needs at "
                            f"least {_MIN_TRAINING_WINDOWS} (more training data, or data with more excitation)")
        # One random stream per part, so that one part's feature length does not change another's draws.
        self.models_ = {
            part: OneClassModel.fit(np.array([r["features"][part] for r in ok]), c["alpha"][part],
                                    n_resample=c["n_resample"], nu=c["nu"], gamma=self.gamma,
                                    rng=np.random.default_rng([c["seed"], i]), resampling=self.resampling,
                                    variance_kept=c["variance_kept"], variance_floor=c["variance_floor"])
            for i, part in enumerate(PARTS)
        }
        variances = np.array([r["variance"] for r in rows])
        if not np.isfinite(variances).any():
            raise DataError("y_train has no bin with readings in any window")
        self.variance_train_ = float(np.nanmean(variances))
        self.n_train_windows_ = len(ok)
        self.n_bins_ = int(y.shape[1])
        self.training_report_ = self._report(ends, rows, c, _Votes(c["n_recent"], c["noise_holdoff"]))
        self._stream = None
        return self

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
        return self._report(ends + t0, rows, c, _Votes(c["n_recent"], c["noise_holdoff"]))

    def _report(self, ends, rows, c, votes: _Votes) -> MonitorReport:
        n = len(rows)
        cols = {k: np.zeros(n) for k in ("p_temporal", "p_spatial", "p_noise", "s_temporal", "s_spatial", "s_noise",
                                         "baseline_index", "output_variance", "gain", "width", "divergence",
                                         "attenuation", "pole", "excitation")}
        alarms = {part: np.zeros(n, bool) for part in PARTS}
        ident = np.array([r["identifiable"] for r in rows], bool)
        feats = {part: np.array([r["features"][part] for r in rows]).reshape(n, -1) for part in PARTS}
        p = {part: np.full(n, np.nan) for part in PARTS}
        if ident.any():
            for part in PARTS:
                p[part][ident] = self.models_[part].decision(feats[part][ident])
        verdicts = []
        held = np.zeros(n, bool)
        for i, r in enumerate(rows):
            s, held[i] = votes.push({part: p[part][i] for part in PARTS})
            for part in PARTS:
                cols[f"p_{part}"][i] = p[part][i]
                cols[f"s_{part}"][i] = s[part]
                alarms[part][i] = bool(ident[i] and s[part] >= c["threshold"])
            J = r["variance"]
            cols["baseline_index"][i] = min(1.0, self.variance_train_ / J) if J > 0 else (1.0 if J == 0 else np.nan)
            cols["output_variance"][i] = J
            for k in ("gain", "width", "divergence", "attenuation", "pole", "excitation"):
                cols[k][i] = r[k]
            verdicts.append(verdict_of(bool(ident[i]), alarms["temporal"][i], alarms["spatial"][i],
                                       alarms["noise"][i]))
        return MonitorReport(
            end=np.asarray(ends, dtype=np.int64), **{k: v for k, v in cols.items()},
            alarm_temporal=alarms["temporal"], alarm_spatial=alarms["spatial"], alarm_noise=alarms["noise"],
            verdict=np.array(verdicts, dtype=object).astype(str) if n else np.array([], dtype=str),
            identifiable=ident, noise_hold=held, features=feats, window=c["window"],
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
                                        c["n_recent"], c["noise_holdoff"])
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
        for k in ("bin_width", "threshold", "nu", "tol", "variance_kept", "variance_floor"):
            params[k] = float(params[k])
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
                models = {part: OneClassModel.from_arrays(npz, part) for part in PARTS}
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(f"{nz} is not a saved MismatchMonitor's array file: {exc}") from None
        mon = cls(**params)
        mon.models_ = models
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
        n_feat = {"temporal": c["n_temporal"] + (c["n_temporal_nonparametric"]
                                                 if mon.temporal_features == "combined" else 0),
                  "spatial": check_int(mon.p, "p", minimum=2), "noise": c["n_noise"]}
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


def _window_ends(n_scans: int, window: int, step: int) -> np.ndarray:
    return np.arange(window, n_scans + 1, step, dtype=np.int64)


def _progress(items, show: bool, desc: str):
    if not show:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="window", leave=False)
