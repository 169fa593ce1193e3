"""Routine closed-loop identification of a CD process (paper Table 1, settled in SPEC section 2).

The identified model is the ARX-Hammerstein structure ``A(q) y(t) = B(q) G(c) u(t-d) + e(t)``. Alternating least
squares fits ``(a, b)`` with ``c`` fixed (step 1), normalises ``b`` (step 2) and fits ``c`` with ``(a, b)`` fixed
(step 3); then a first-order temporal model is fitted to the ``A``-filtered data (steps 4-5), the gain is moved
into ``c`` (step 6) and ``theta_S`` is fitted to the knots (step 7).

Regularisation (paper Sec. 5.1 asks for it; SPEC section 2 makes it the default). The criterion is

    J(a, b, c) = V(a, b, c) + s2 [ a'Ka^-1 a / la + |c|^2 b'Kb^-1 b / lb + |b|^2 c'Kc^-1 c / lc ]

with stable-spline kernels (TC for ``a`` and ``b``, DC for ``c``) whose hyperparameters maximise the marginal
likelihood in the first iteration and are then held fixed. The factors ``|c|^2`` and ``|b|^2`` make ``J``
invariant under ``(b, c) -> (b / s, s c)``, so the normalisation of step 2 leaves ``J`` unchanged; steps 1 and 3
minimise ``J`` exactly over their block, hence ``J`` never increases (paper Theorem 1(i) for the regularised
criterion). ``loss_history`` records ``J`` per pooled row; ``fit_history`` the plain mean squared prediction error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from . import reference, uncertainty
from ._params import ParamsMixin
from ._threads import blas_limited, single_threaded_blas
from ._validate import as_bool_mask, as_float_matrix, as_float_vector, check_int, check_positive, check_real
from .alignment import AlignmentEstimate, AlignmentProblem, estimate_alignment
from .errors import DimensionError, NotIdentifiableError, ParameterError
from .model import SpatialParams, knots_to_matrix, spatial_knots
from .regularization import _FTOL, _GTOL, _MAX_ITER, KernelPrior, tune_priors
from .validation import feedback_strength

__all__ = ["identify", "IdentificationResult", "Diagnostics", "Regularization", "ClosedLoopIdentifier"]

# Bounds of the temporal pole in step 5 (SPEC: 0 < f < 1).
_F_MIN, _F_MAX = 1e-4, 0.9999
#: The noise filters ``identify(share_prefilter=)`` fits the first-lag share through.
SHARE_PREFILTERS = ("arx", "refit")
# A window is flagged as poorly excited when the input explains no more of the output than fitting the
# temporal and spatial parameters to pure noise would (excitation < 1, see Diagnostics).
_MIN_EXCITATION = 1.0


@dataclass(frozen=True)
class Regularization:
    """Fixed kernel priors for the three FIR blocks, in the scale-free form used by :func:`identify`.

    ``a`` is the prior of the noise part (None: the noise model unpenalised, ``identify(noise_prior=False)``);
    ``b``'s scale is for ``|c| = 1`` and ``c``'s for ``|b| = 1`` (the
    normalisation of step 2), in units of the window's RMS-normalised ``y`` and ``u`` (identify works in those),
    so priors tuned on one window apply to another. The noise variance is estimated
    per window. Pass ``result.regularization`` to later calls (the monitor does) to identify every window under
    the same prior, which keeps window-to-window differences due to the data, not to the tuning.
    """

    a: KernelPrior | None
    b: KernelPrior
    c: KernelPrior

    def to_dict(self) -> dict:
        return {"a": None if self.a is None else self.a.to_dict(), "b": self.b.to_dict(), "c": self.c.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> Regularization:
        return cls(None if d["a"] is None else KernelPrior.from_dict(d["a"]), KernelPrior.from_dict(d["b"]),
                   KernelPrior.from_dict(d["c"]))


@dataclass(frozen=True)
class Diagnostics:
    """How the identification went.

    Attributes
    ----------
    n_iter : int
        Iterations run (at most ``n_iter`` requested; fewer when the loss converged).
    converged : bool
        The relative change of the loss fell below ``tol``.
    condition_step1, condition_step3 : float
        Condition numbers of the regularised normal matrices in the last iteration.
    n_rows : int
        Pooled regression rows (usable times x bins used).
    valid_bins : ndarray of bool, shape (n_bins,)
        Bins used in the fit.
    n_usable_times : int
        Times whose lags all reach valid scans.
    excitation : float
        Output variation explained by the input, ``|B G(c) u|^2 / s2``, in units of ``nb + 1 + p``: what a
        least-squares fit of that many parameters explains of pure noise. Routine closed-loop windows of the
        paper's Example 1 score about 5, open-loop bump tests hundreds.
    identifiable : bool
        False when ``excitation < 1``: the input explains no more than noise would, estimates are meaningless.
    noise_variance : float
        Residual variance per pooled row (the ``s2`` of the priors).
    temporal_sse, spatial_fit_cost : float
        Residual sums of squares of steps 5 and 7.
    solver_fallbacks : int
        Solves of steps 1 and 3 whose normal matrix was numerically singular, so that the pseudo-inverse was
        used (0 in a well-posed window).
    tuning_success : bool or None
        Whether every marginal-likelihood tuning of the priors converged (None: the priors were not tuned).
    tuning_message : str
        The optimiser's message of each tuning (``"a, b: ..."; "c: ..."``).
    f_window : float
        The pole fitted to the whole window, before the jackknife (``pole_jackknife``); equal to ``f`` without.
    feedback : float
        The largest correlation of the residuals with the mapped input 1-5 scans later, in null standard
        deviations (:func:`cdmpm.validation.feedback_strength`): about 1-3 in open loop, tens in closed loop.
    undetermined : tuple of str
        The ``theta_S`` parameters the window does not determine: at a bound of the fit, or with a standard error
        above a quarter of the value (of 0.25 for the divergence). Their values are one point of a valley; use
        :meth:`IdentificationResult.spatial_ci`.
    """

    n_iter: int
    converged: bool
    condition_step1: float
    condition_step3: float
    n_rows: int
    valid_bins: np.ndarray = field(repr=False)
    n_usable_times: int
    excitation: float
    identifiable: bool
    noise_variance: float
    temporal_sse: float
    spatial_fit_cost: float
    solver_fallbacks: int = 0
    tuning_success: bool | None = None
    tuning_message: str = ""
    f_window: float = float("nan")
    feedback: float = float("nan")
    undetermined: tuple = ()


@dataclass(frozen=True)
class IdentificationResult:
    """Result of :func:`identify`.

    Attributes
    ----------
    spatial : SpatialParams
        Fitted ``theta_S`` (step 7).
    f, h : float
        Temporal pole and gain, ``h = 1 - f`` (step 6 moves the steady-state gain into ``c``).
    delay : int
        The delay assumed, in samples.
    a : ndarray of shape (na,)
        ``A(q) = 1 + a_1 q^-1 + ... + a_na q^-na``, the FIR approximation of ``1/H``.
    b : ndarray of shape (nb+1,)
        ``B(q) = b_0 + ... + b_nb q^-nb``, normalised ``sign(b_0) b / |b|`` (step 2).
    c : ndarray of shape (p,)
        Spatial knots after step 6: the steady-state response at 0, 1, ..., p-1 bins from the centre.
    c_als : ndarray of shape (p,)
        The knots of the ARX-Hammerstein model that goes with ``b`` (before step 6).
    noise_cov : ndarray of shape (n_bins, n_bins)
        Covariance of the residuals ``e(t)`` (NaN in rows and columns of unused bins). Computed on first use from
        ``residuals``: it costs O(n_bins^2 N), more than the whole identification for wide sheets.
    residuals : ndarray of shape (n_usable_times, n_bins_used)
        One-step prediction errors ``e_i(t)`` at the usable times, for the bins used.
    loss_history : ndarray
        Regularised criterion ``J`` per pooled row after each iteration; never increases.
    fit_history : ndarray
        Mean squared one-step prediction error per pooled row after each iteration.
    regularization : Regularization or None
        The priors used (None for ``regularization="none"``).
    diagnostics : Diagnostics
    covariance : dict of str to ndarray
        Posterior covariances (``"a"``, ``"b"``, ``"c_als"``, ``"c"``, ``"h_f"`` of step 5, ``"spatial"``) behind
        the standard errors ``a_se`` ... and intervals ``f_ci``, ``spatial_ci`` (:mod:`cdmpm.uncertainty`), in
        the result's units (inf where data in extreme units make a variance unrepresentable); also the
        standard errors and the window-normalised copies the intervals are computed from, and
        ``"c_given_temporal"``: the sampling covariance of ``c`` with the temporal model held (step 3's
        ``s2 (G + P)^-1 G (G + P)^-1`` times step 6's gain squared and ``"row_correlation"``), which the
        monitor's spatial summary takes its standard errors from.
    centres : ndarray of shape (n_actuators,)
        The mapping the model was identified with (what :func:`cdmpm.resid` and :func:`cdmpm.compare` use).
    alignment : AlignmentEstimate or None
        The window's mapping error (``identify(..., alignment=True)``; None otherwise): ``delta0``, ``delta1``,
        their standard errors, and the knots at the estimated mapping (``c`` in the units of ``c_als``).
    first_lag_share : float
        The response at the delay relative to the first-order model's, with the first lag free, at the window's
        fitted pole (``diagnostics.f_window``; :func:`cdmpm.uncertainty.first_lag_share`): about 1 when the delay
        is right, about 0 when the process's delay is one scan longer than ``delay``.
    """

    spatial: SpatialParams
    f: float
    h: float
    delay: int
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    c_als: np.ndarray
    residuals: np.ndarray = field(repr=False)
    loss_history: np.ndarray
    fit_history: np.ndarray
    regularization: Regularization | None
    diagnostics: Diagnostics
    bin_width: float = field(default=1.0, repr=False)
    covariance: dict = field(default_factory=dict, repr=False)
    centres: np.ndarray | None = field(default=None, repr=False)
    alignment: AlignmentEstimate | None = None
    first_lag_share: float = float("nan")

    # -- standard errors and intervals (cdmpm.uncertainty) ------------------------------------------------------

    def _se(self, key: str) -> np.ndarray:
        cov = self.covariance.get(key)
        if cov is None:
            raise ValueError("this result carries no covariances (it was not made by cdmpm.identify)")
        return np.sqrt(np.maximum(np.diag(cov), 0.0))

    @property
    def a_se(self) -> np.ndarray:
        """Standard errors of ``a`` (posterior of step 1, given the knots)."""
        return self._se("a")

    @property
    def b_se(self) -> np.ndarray:
        """Standard errors of the normalised ``b``."""
        return self._se("b")

    @property
    def c_se(self) -> np.ndarray:
        """Standard errors of the knots ``c`` after step 6 (their shape and the steady-state gain)."""
        self._se("c")
        return self.covariance["c_se"].copy()

    @property
    def f_se(self) -> float:
        """Standard error of the pole ``f`` (NaN when ``f`` is at its bounds)."""
        return float(np.sqrt(self.covariance["h_f"][1, 1])) if "h_f" in self.covariance else float("nan")

    @property
    def first_lag_share_se(self) -> float:
        """Standard error of ``first_lag_share`` (NaN when it is undetermined)."""
        var = self.covariance.get("first_lag_share", float("nan"))
        return float(np.sqrt(var)) if var >= 0 else float("nan")

    @property
    def spatial_se(self) -> SpatialParams:
        """Standard errors of ``theta_S``; a parameter the knots do not determine has a large one (see
        ``diagnostics.undetermined``)."""
        self._se("spatial")
        se = self.covariance["spatial_se"]
        return SpatialParams(float(se[0]), float(max(se[1], 1e-300)), float(se[2]), float(se[3]))

    def f_ci(self, level: float = 0.95) -> tuple:
        """``(lower, upper)`` of a ``level`` interval for ``f``, on the logit scale (it stays in (0, 1))."""
        return uncertainty.interval(self.f, self.f_se, level, "logit", (0.0, 1.0))

    def spatial_ci(self, level: float = 0.95) -> tuple:
        """``(lower, upper)`` ``SpatialParams`` of ``level`` intervals, from the profile over divergence
        (:func:`cdmpm.uncertainty.spatial_profile`): gain, width and divergence trade along a valley that the
        delta method's curvature misses, so the interval holds every fit the knots cannot tell apart. About
        0.1 s (computed on each call)."""
        if "c" not in self.covariance:
            raise ValueError("this result carries no covariances (it was not made by cdmpm.identify)")
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level!r}")
        g = self.covariance["gain_units"]  # the profile runs in the window's normalised units
        start = self.spatial.replace(gain=self.spatial.gain / g)
        lo, hi = uncertainty.spatial_profile(self.c / g, self.covariance["c_normalised"], self.bin_width, start,
                                             level)
        lo[0], hi[0] = lo[0] * g, hi[0] * g
        return SpatialParams(*lo), SpatialParams(*hi)

    @property
    def noise_cov(self) -> np.ndarray:
        cached = self.__dict__.get("_noise_cov")
        if cached is None:
            bins = self.diagnostics.valid_bins
            e = self.residuals
            cached = np.full((bins.size, bins.size), np.nan)
            with blas_limited():  # one BLAS thread: the same bits whatever the machine's thread settings
                cached[np.ix_(bins, bins)] = e.T @ e / max(e.shape[0], 1)
            cached.setflags(write=False)
            object.__setattr__(self, "_noise_cov", cached)
        return cached

    @property
    def time_constant_samples(self) -> float:
        """``Tp / Ts = -1 / ln f`` in samples (multiply by the scan time for seconds)."""
        return float(-1.0 / np.log(self.f)) if 0 < self.f < 1 else float("nan")

    @property
    def time_constant(self) -> float:
        """Deprecated: the time constant in samples (``CDProcess.time_constant`` is in seconds)."""
        import warnings

        warnings.warn("IdentificationResult.time_constant is deprecated; use time_constant_samples (samples)",
                      DeprecationWarning, stacklevel=2)
        return self.time_constant_samples

    def noise_impulse_response(self, n: int = 30) -> np.ndarray:
        """Coefficients 1..n of ``1/A(q)`` (the identified noise model ``H``), shape (n,)."""
        return noise_impulse_response(self, n)

    def noise_impulse_response_se(self, n: int = 30) -> np.ndarray:
        """Standard errors of :meth:`noise_impulse_response` (the delta method from the posterior covariance of
        ``a``, step 1), shape (n,). Not inflated for bins correlated within a scan: over the grid's normal windows
        they are the coefficients' spread with the bins independent and up to 1.2 times too small at rho = 0.6
        (docs/monitoring.md, "0.9")."""
        return noise_impulse_response_se(self.a, self.covariance.get("a", np.zeros((0, 0))), n)

    def temporal_impulse_response(self, n: int = 50, *, parametric: bool = True) -> np.ndarray:
        """First ``n`` coefficients (lag 0 first) of the temporal model at unit steady-state gain.

        ``parametric=True`` gives ``q^-d h / (1 - f q^-1)``; ``False`` the nonparametric ``q^-d B(q) / A(q)``
        scaled to unit steady-state gain.
        """
        return temporal_impulse_response(self, n, parametric=parametric)


def noise_impulse_response(est, n: int) -> np.ndarray:
    """:meth:`IdentificationResult.noise_impulse_response` of anything with ``a``."""
    x = np.zeros(int(n) + 1)
    x[0] = 1.0
    return signal.lfilter([1.0], np.concatenate([[1.0], est.a]), x)[1:]


def noise_impulse_response_se(a, cov_a, n: int) -> np.ndarray:
    """Standard errors of coefficients 1..n of ``1/A(q)`` by the delta method from the covariance of ``a``.

    The coefficients follow ``g_k = -sum_j a_j g_(k-j)`` (``g_0 = 1``), so their Jacobian follows
    ``dg_k/da_i = -g_(k-i) - sum_j a_j dg_(k-j)/da_i``. NaN where ``cov_a`` is missing or not finite.
    """
    a = np.asarray(a, dtype=float)
    cov_a = np.asarray(cov_a, dtype=float)
    n = int(n)
    if cov_a.shape != (a.size, a.size) or not np.all(np.isfinite(cov_a)):
        return np.full(n, np.nan)
    g = np.zeros(n + 1)
    g[0] = 1.0
    J = np.zeros((n + 1, a.size))
    for k in range(1, n + 1):
        for j in range(1, min(k, a.size) + 1):
            g[k] -= a[j - 1] * g[k - j]
            J[k] -= a[j - 1] * J[k - j]
            J[k, j - 1] -= g[k - j]
    J = J[1:]
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov_a, J), 0.0))


def temporal_impulse_response(est, n: int, *, parametric: bool) -> np.ndarray:
    """:meth:`IdentificationResult.temporal_impulse_response` of anything with ``a, b, f, h, delay``."""
    n = int(n)
    out = np.zeros(n)
    delay = int(est.delay)
    if parametric:
        k = np.arange(n - delay) if n > delay else np.zeros(0)
        out[delay:] = est.h * est.f**k
        return out
    x = np.zeros(n)
    x[0] = 1.0
    A = np.concatenate([[1.0], est.a])
    ir = signal.lfilter(est.b, A, x)
    dc = np.sum(est.b) / np.sum(A)
    ir = ir / dc if dc != 0 else ir
    out[delay:] = ir[: n - delay]
    return out


def _default_init(centres: np.ndarray, bin_width: float, p: int) -> SpatialParams:
    # The paper's Table 3 start (0.3, 200 mm, 0.2, 4.0) is 3.2 zones wide on its machine; scale to the mapping.
    spacing = float(np.median(np.abs(np.diff(centres)))) if centres.size > 1 else p / 4.0
    return SpatialParams(0.3, 3.2 * max(spacing, 1e-3) * bin_width, 0.2, 4.0)


def _prepare(y, u, centres, valid_bins, detrend, *, scale: bool = False) -> tuple:
    """``(y, u, bins, scans, y_scale, u_scale)``: the window's data checked, the bins and scans it may use, its
    operating point removed (``detrend``), and with ``scale`` divided by the RMS of their valid parts (the scales
    are None when there is no complete scan or nothing varies; the data are then left unscaled).

    The work is one core call (``_core.prepare_window``), with NumPy's summation orders: the same bits as the
    NumPy expressions it replaced (``benches``-free check in ``tests/test_identify.py``).
    """
    from . import _core

    y = as_float_matrix(y, "y", allow_nan=True, copy=False)  # (read only: the core writes new arrays)
    u = as_float_matrix(u, "u", allow_nan=True, copy=False)
    if y.shape[0] != u.shape[0]:
        raise DimensionError(f"y and u must have the same number of scans, got {y.shape[0]} and {u.shape[0]}")
    if u.shape[1] != centres.size:
        raise DimensionError(f"u has {u.shape[1]} actuator columns but centres has {centres.size} entries")
    m = y.shape[1]
    mask = None if valid_bins is None else as_bool_mask(valid_bins, "valid_bins", m)
    y_off = u_off = None
    if isinstance(detrend, (tuple, list)):
        if len(detrend) != 2:
            raise ParameterError("detrend must be True, False or a pair (y_offset, u_offset)")
        y_off = as_float_vector(detrend[0], "detrend[0] (y_offset)", allow_nan=True)
        u_off = as_float_vector(detrend[1], "detrend[1] (u_offset)")
        if y_off.shape != (m,) or u_off.shape != (u.shape[1],):
            raise DimensionError(f"detrend offsets must have shapes ({m},) and ({u.shape[1]},), got "
                                 f"{y_off.shape} and {u_off.shape}")
        point = "given"
    elif not isinstance(detrend, (bool, np.bool_)):
        raise TypeError(f"detrend must be True, False or a pair (y_offset, u_offset), got {type(detrend).__name__}")
    else:
        point = "window" if detrend else "none"
    return _core.prepare_window(y, u, mask, point, y_off, u_off, scale=scale)


@single_threaded_blas
def identify(
    y,
    u,
    *,
    centres,
    bin_width: float,
    delay: int = 2,
    na: int = 20,
    nb: int = 50,
    p: int = 30,
    n_iter: int = 5,
    tol: float = 1e-6,
    init_spatial: SpatialParams | None = None,
    regularization: str | Regularization = "kernel",
    noise_prior: bool = True,
    prior_shape=None,
    valid_bins=None,
    detrend: bool | tuple = True,
    backend: str = "rust",
    pole_jackknife: bool | None = None,
    alignment: bool = False,
    alignment_history=None,
    share_prefilter: str = "refit",
) -> IdentificationResult:
    """Identify the CD process from one window of (closed-loop) data.

    Parameters
    ----------
    y : array_like of shape (n_scans, n_bins)
        Measured profiles, one row per scan. All-NaN columns (dead or edge bins) and rows with NaN (missing
        scans) are left out of the pooled fit.
    u : array_like of shape (n_scans, n_actuators)
        Actuator setpoints.
    centres : array_like of shape (n_actuators,)
        Response centres in bin coordinates (:func:`cdmpm.uniform_centres`, :func:`cdmpm.zone_centres`).
    bin_width : float
        CD bin width in mm.
    delay : int
        Assumed transport delay ``d >= 1`` in samples.
    na, nb : int
        Orders of ``A`` (noise) and ``B`` (temporal FIR).
    p : int
        Number of spatial knots (the response's half-width in bins).
    n_iter : int
        Maximum number of alternating iterations K.
    tol : float
        Stop when the relative change of the loss falls below this (0 runs all ``n_iter`` iterations).
    init_spatial : SpatialParams, optional
        Start of the spatial model (default: the paper's start scaled to the zone width) and of step 7.
    regularization : {"kernel", "none"} or Regularization
        ``"kernel"`` (default): stable-spline priors tuned by marginal likelihood in the first iteration;
        ``"none"``: plain least squares; a :class:`Regularization`: these priors, fixed.
    noise_prior : bool
        With ``regularization="kernel"``: whether the noise model ``A`` carries a tuned TC prior (default True,
        the paper's choice). False leaves ``A`` unpenalised, its coefficients plain least squares, and tunes
        ``B``'s prior on the marginal likelihood with ``A`` integrated out under a flat prior (``C``'s as
        before); ``result.regularization.a`` is then None. A TC prior shrinks ``A`` toward a smooth decaying
        inverse noise filter, so how much it shrinks depends on the noise spectrum, and a noise change alone
        then moves the process estimates (docs/monitoring.md). With a :class:`Regularization` its ``a`` decides
        (None: unpenalised).
    prior_shape : array_like of shape (p,), optional
        Knots of a reference response (any scale): step 3's penalty is then flat along them, so the priors
        shrink the knots toward a multiple of this shape instead of toward zero. The zero-mean prior biases the
        knots by ``-(G + P)^-1 P c``, which grows with the noise and shrinks the far knots most, so a noise
        change alone moves the response's width and gain; for a response of this shape the flat penalty leaves
        no bias, whatever the noise (docs/monitoring.md, "0.8"). The priors are tuned as without it; the
        posterior covariance of ``c`` is wider along the shape (the prior no longer informs it). Default None
        (the paper's zero-mean priors). Ignored with ``regularization="none"``.
    valid_bins : array_like of bool, shape (n_bins,), optional
        Bins to use (default: every bin that is not all NaN).
    detrend : bool or (y_offset, u_offset)
        ``True`` (default) removes the window's per-bin mean of ``y`` and per-actuator mean of ``u``. In closed loop
        those means correlate with the noise through the feedback, which biases the estimates by about 1/N (on
        Example 1's 400-scan windows the pole by +0.008): when the operating point is known from a longer
        record, pass it as ``(y_offset of shape (n_bins,), u_offset of shape (n_actuators,))`` instead.
        ``False`` uses the data as they are (deviation variables).
    backend : {"rust", "numpy"}
        ``"numpy"`` runs the plain reference implementation (slow; the oracle for tests and benchmarks).
    pole_jackknife : bool, optional
        Remove the O(1/N) bias that the window's own means put on ``f`` under feedback by the split-half
        jackknife, ``f = 2 f_window - (f_first_half + f_second_half) / 2`` (the halves identified under the
        window's priors, each with its own means); ``diagnostics.f_window`` keeps the uncorrected pole. Default:
        on when ``detrend=True`` and the window shows feedback (``diagnostics.feedback`` above 5), off
        otherwise. The variance of ``f`` then includes the halves' jackknife variance ``((f_1 - f_2) / 2)^2``.
        Measured on Example 1, 120 seeds (docs/uncertainty.md): in closed loop the error of ``f`` goes from +1.5
        to 0.0 standard errors of the window, and the 95 % interval covers the truth in 0.91 of the seeds (0.79
        with the window's variance alone; 0.72 without the jackknife on seeds 0-39); forced on in open loop,
        where the bias is absent, it over-corrects. It costs two half-window identifications.
    alignment : bool
        Also estimate the mapping error ``(delta0, delta1)`` of the window (:mod:`cdmpm.alignment`), as
        ``result.alignment``. The rule: after steps 1-7 at the nominal ``centres`` (which stay what every other
        field is identified with), ``(a, b)`` are held and the mapping is found by variable projection of the
        knots (step 3 at the mapping found) over ``|delta0| <= `` one actuator spacing and an edge shift
        ``|delta1| * half_span <=`` one spacing. Default False (a few ms more per window: docs/alignment.md).
    alignment_history : (y_before, u_before), optional
        Scans just before the window, of shapes ``(k, n_bins)`` and ``(k, n_actuators)``, that the mapping estimate
        reads too (``alignment=True`` only): the mapping is then estimated on the ``k + n_scans`` scans, with
        ``(a, b)`` and the priors of this window held, its bins and its operating point (with ``detrend=True``,
        the means of the whole span). Its standard error falls as ``1 / sqrt(scans)``, while every other estimate
        stays the window's (``WindowIdentifier(alignment_window=)``).
    share_prefilter : {"refit", "arx"}
        The noise filter through which ``first_lag_share`` is fitted. ``"refit"`` (default since 0.11): an AR
        model of order ``na`` fitted to the output less the first-order model's response,
        ``y - h / (1 - f q^-1) G(c_als) u(t - d)`` (pooled over the bins, at the fit's usable times), with the
        share corrected for the part of the first lag that this filter absorbs (measured on the window:
        ``_refit_first_lag_share``). ``A`` of the ARX fit is estimated beside the 51
        lags of a regularised ``B``, so a change of the noise spectrum moves its error, and through it the share:
        on the condition grid's noise change at rho = 0.6 (4 seeds) the share moved by -0.93 of its spread over
        normal windows through ``"arx"`` and by +0.08 through ``"refit"``, with the same spread and standard
        error (docs/monitoring.md, "The first-lag share through a refitted filter"). ``"arx"``: the ARX model's
        ``A`` of the alternating fit (0.10's identification, to the bit). The refit costs two AR fits and two
        first-lag sums a window (about 6 ms at the paper's size, in the core). Nothing else reads this filter.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    DimensionError, ParameterError
        Bad shapes or arguments.
    NotIdentifiableError
        No usable rows, or an input without any variation.
    """
    centres = as_float_vector(centres, "centres")
    bin_width = check_positive(bin_width, "bin_width")
    delay = check_int(delay, "delay", minimum=1)
    if share_prefilter not in SHARE_PREFILTERS:
        raise ParameterError(f"share_prefilter must be one of {SHARE_PREFILTERS}, got {share_prefilter!r}")
    na = check_int(na, "na", minimum=0)
    nb = check_int(nb, "nb", minimum=0)
    p = check_int(p, "p", minimum=2)
    n_iter = check_int(n_iter, "n_iter", minimum=1)
    tol = check_real(tol, "tol")
    if tol < 0:
        raise ParameterError(f"tol must be >= 0, got {tol!r}")
    if backend not in ("rust", "numpy"):
        raise ParameterError(f"backend must be 'rust' or 'numpy', got {backend!r}")
    if not (isinstance(regularization, Regularization) or regularization in ("kernel", "none")):
        raise ParameterError(f"regularization must be 'kernel', 'none' or a Regularization, got {regularization!r}")
    if not isinstance(noise_prior, (bool, np.bool_)):
        raise ParameterError(f"noise_prior must be True or False, got {noise_prior!r}")
    if isinstance(regularization, Regularization):
        if not noise_prior and regularization.a is not None:
            raise ParameterError("noise_prior=False contradicts the given regularization, whose a prior is set: "
                                 "pass a Regularization with a=None instead")
        sizes = (None if regularization.a is None else regularization.a.size, regularization.b.size,
                 regularization.c.size)
        if sizes[1:] != (nb + 1, p) or (na > 0 and sizes[0] not in (None, na)):
            raise ParameterError(f"regularization priors have sizes {sizes}, expected ({na}, {nb + 1}, {p})")
    if prior_shape is not None:
        prior_shape = as_float_vector(prior_shape, "prior_shape")
        if prior_shape.size != p:
            raise DimensionError(f"prior_shape must have the p = {p} knots, got shape {prior_shape.shape}")
        if not np.any(prior_shape != 0):
            raise ParameterError("prior_shape must not be all zero: it is the direction the knots' prior leaves free")
    if init_spatial is not None and not isinstance(init_spatial, SpatialParams):
        raise TypeError(f"init_spatial must be a cdmpm.SpatialParams, got {type(init_spatial).__name__}")
    if not isinstance(alignment, (bool, np.bool_)):
        raise TypeError(f"alignment must be True or False, got {type(alignment).__name__}")
    if alignment and centres.size < 2:
        raise ParameterError("alignment=True needs at least 2 actuators (the stretch is about the sheet's centre)")
    if alignment_history is not None and not alignment:
        raise ParameterError("alignment_history is read by the mapping estimate only: pass alignment=True with it")
    init = _default_init(centres, bin_width, p) if init_spatial is None else init_spatial
    y_in, u_in = y, u
    win, u, bins, y_scale, u_scale, y_n = _window_for(y, u, centres, p, delay, na, nb, valid_bins, detrend,
                                                       backend)
    if regularization == "kernel" and not noise_prior:
        regularization = _KERNEL_PROCESS
    als, h, f, temporal_sse, step5 = _fit_window(win, backend, spatial_knots(init, bin_width, p), na, nb, p,
                                                 n_iter, tol, regularization, prior_shape)
    a, b, c_als = als["a"], als["b"], als["c"]
    gain_units = y_scale / u_scale
    # The residuals and the input mapped to the bins, once: for the feedback test, the rows' correlation and the
    # result.
    e_full, v_full = _residuals_and_mapped_input(win, a, b, c_als, u, centres, bins, backend)
    covariance = _covariances(win, als, a, c_als, h, f, temporal_sse, step5, gain_units)
    # Bins of one scan are not independent rows: inflate the pole's covariance by the effective count (the lag
    # products serve the feedback test too).
    products = uncertainty.lag_products(e_full, v_full)
    covariance["row_correlation"] = uncertainty.row_correlation_factor(e_full, v_full, products=products)
    covariance["h_f"] = covariance["h_f"] * covariance["row_correlation"]
    refitted = None
    if share_prefilter == "refit":
        refitted = _refit_first_lag_share(backend, win, y_n[:, bins], v_full, h, f, delay, na, c_als)
    if refitted is None:
        first_lag, first_lag_var = uncertainty.first_lag_share(step5["lag_sums"], int(win.n_rows))
    else:
        first_lag, first_lag_var = refitted
    covariance["first_lag_share"] = first_lag_var * covariance["row_correlation"]
    covariance["c_given_temporal"] = covariance["c_given_temporal"] * covariance["row_correlation"]
    step6 = h / (1.0 - f) * gain_units  # from the normalised c_als to c
    c = c_als * step6
    f_window = f
    feedback = feedback_strength(e_full, v_full, products=products)
    if pole_jackknife is None:
        # The window's own means bias f through the feedback (docs/uncertainty.md): correct it where both are.
        pole_jackknife = detrend is True and bool(feedback > _FEEDBACK)
    if pole_jackknife:
        f, spread = _jackknife_pole(y_in, u_in, f, dict(
            centres=centres, delay=delay, na=na, nb=nb, p=p, n_iter=n_iter, tol=tol, valid_bins=valid_bins,
            detrend=detrend, backend=backend, c0=spatial_knots(init, bin_width, p), prior_shape=prior_shape,
            regularization=als["regularization"] if als["regularization"] is not None else "none"))
        # The correction adds the halves' noise: the delete-a-half jackknife's variance ((f1 - f2) / 2)^2 is
        # added to the pole's (docs/uncertainty.md: coverage 0.79 -> 0.91 over 120 closed-loop seeds).
        covariance["h_f"] = covariance["h_f"].copy()
        covariance["h_f"][1, 1] += spread
        covariance["jackknife_variance"] = spread
    h = 1.0 - f
    spatial, spatial_cost = _fit_spatial(backend, c, bin_width, init)
    spatial, spatial_cost = _refit_spatial(spatial, c, covariance["c_normalised"], gain_units, bin_width)
    # theta_S in the window's normalised units (the gain divided by gain_units), then scaled back: the variances
    # of data in extreme units may not be representable, their standard errors are.
    th_norm = spatial.replace(gain=spatial.gain / gain_units)
    cov_th = uncertainty.spatial_covariance(th_norm, covariance["c_normalised"], bin_width)
    scale = np.array([gain_units, 1.0, 1.0, 1.0])
    covariance["spatial"] = _scaled(cov_th, scale)
    covariance["spatial_se"] = np.sqrt(np.maximum(np.diag(cov_th), 0.0)) * scale

    residuals = e_full[np.asarray(win.usable_times)] * y_scale
    mapping = None
    if alignment:
        span = (y_n, u, win.usable_times)
        if alignment_history is not None and not _empty_history(alignment_history):
            span = _history_span(alignment_history, y_in, u_in, bins, detrend, y_scale, u_scale, max(na, delay + nb))
        mapping = _alignment(span, als, delay, bins, centres, p, covariance["row_correlation"], gain_units, step6,
                             backend)
    c_als = c_als * gain_units
    power = y_scale * y_scale

    diagnostics = Diagnostics(
        n_iter=als["n_iter"],
        converged=als["converged"],
        condition_step1=als["cond1"],
        condition_step3=als["cond3"],
        n_rows=int(win.n_rows),
        valid_bins=bins,
        n_usable_times=int(len(win.usable_times)),
        excitation=als["excitation"],
        identifiable=bool(als["excitation"] >= _MIN_EXCITATION),
        noise_variance=als["s2"] * power,
        temporal_sse=float(temporal_sse) * power,
        spatial_fit_cost=float(spatial_cost),
        f_window=float(f_window),
        feedback=float(feedback),
        solver_fallbacks=int(als["solver_fallbacks"]),
        tuning_success=als["tuning_success"],
        tuning_message=als["tuning_message"],
        undetermined=_undetermined(spatial, covariance["spatial_se"]),
    )
    return IdentificationResult(
        spatial=spatial, f=float(f), h=float(h), delay=delay, a=a, b=b, c=c, c_als=c_als, residuals=residuals,
        loss_history=np.asarray(als["loss"]) * power, fit_history=np.asarray(als["fit"]) * power,
        regularization=als["regularization"], diagnostics=diagnostics, bin_width=bin_width, covariance=covariance,
        centres=centres, alignment=mapping, first_lag_share=first_lag,
    )


def _history_span(history, y, u, bins, detrend, y_scale, u_scale, maxlag) -> tuple:
    """``(y, u, usable times)`` of the scans ``history`` followed by the window's, prepared as the window was
    (its bins and scales; its offsets, or with ``detrend=True`` the span's own means)."""
    y_before = as_float_matrix(history[0], "alignment_history[0] (y_before)", allow_nan=True)
    u_before = as_float_matrix(history[1], "alignment_history[1] (u_before)", allow_nan=True)
    y, u = np.asarray(y, dtype=float), np.asarray(u, dtype=float)
    if y_before.shape[1:] != y.shape[1:] or u_before.shape[1:] != u.shape[1:]:
        raise DimensionError(f"alignment_history has shapes {y_before.shape} and {u_before.shape}; its scans must "
                             f"have the window's {y.shape[1]} bins and {u.shape[1]} actuators")
    if y_before.shape[0] != u_before.shape[0]:
        raise DimensionError(f"alignment_history must hold as many scans of y as of u, got {y_before.shape[0]} "
                             f"and {u_before.shape[0]}")
    ys, us, _, scans, _, _ = _prepare(np.vstack([y_before, y]), np.vstack([u_before, u]), np.zeros(u.shape[1]),
                                      bins, detrend)
    return ys / y_scale, us / u_scale, reference.usable_times(scans, maxlag)


def _empty_history(history) -> bool:
    """Whether ``alignment_history`` holds no scan (a pair of empty arrays reads as no history)."""
    if not (isinstance(history, (tuple, list)) and len(history) == 2):
        raise ParameterError("alignment_history must be a pair (y_before, u_before)")
    return all(np.asarray(h).ndim == 2 and np.asarray(h).shape[0] == 0 for h in history)


def _alignment(span, als, delay, bins, centres, p, inflation, gain_units, step6, backend) -> AlignmentEstimate:
    """The mapping error with ``(a, b)`` of the alternating fit held (``identify(alignment=True)``) on ``span``,
    ``(y, u, usable times)`` in the window's normalised units, its knots in the result's units (``step6``: the
    factor from the window's ``c_als`` to ``c``)."""
    import dataclasses

    y_n, u_n, times = span
    problem = AlignmentProblem(y_n, u_n, als["a"], als["b"], delay, times, bins, centres, p, als["P3"], backend=backend)
    spacing = float(np.median(np.abs(np.diff(centres))))
    est = estimate_alignment(problem, als["c"], s2=float(als["s2"]), max_shift=spacing, max_edge_shift=spacing,
                             inflation=max(float(inflation), 1.0))
    return dataclasses.replace(est, c_als=est.c_als * gain_units, c=est.c_als * step6)


# Feedback strength (null standard deviations) above which the window counts as closed loop.
_FEEDBACK = 5.0


def _window_for(y, u, centres, p, delay, na, nb, valid_bins, detrend, backend) -> tuple:
    """The prepared window in RMS-normalised units: ``(win, u, bins, y_scale, u_scale, y)`` (checks its data)."""
    y, u, bins, scans, y_scale, u_scale = _prepare(y, u, centres, valid_bins, detrend, scale=True)
    n_scans = y.shape[0]
    if not scans.any():
        raise NotIdentifiableError("no complete scan: every scan has a NaN in a used bin or in u")
    if delay + nb >= n_scans or na >= n_scans:
        raise ParameterError(
            f"delay + nb = {delay + nb} and na = {na} lags must be shorter than the window's {n_scans} scans"
        )
    # The window is in RMS-normalised units: the priors, floors and tolerances then mean the same whatever the
    # data's units (grams or tonnes, microns or percent), and the result is scaled back by the caller.
    if u_scale is None:
        raise NotIdentifiableError("u is constant over the window: no excitation to identify the process from")
    if y_scale is None:
        raise NotIdentifiableError("y is constant over the window: nothing to identify the process from")
    win = _make_window(backend, y, u, centres, p, delay, na, nb, bins, scans)
    n_times = len(win.usable_times)
    if n_times <= na + nb + 1:
        raise NotIdentifiableError(
            f"only {n_times} usable scans (with all {max(na, delay + nb)} lags valid) for the {na + nb + 1} "
            f"temporal parameters: the window is too short for delay + nb = {delay + nb} lags, or too many scans "
            f"are missing; usable regression rows: {win.n_rows}"
        )
    return win, u, bins, y_scale, u_scale, y


# The internal mode of ``regularization="kernel", noise_prior=False`` (the core's name for it too).
_KERNEL_PROCESS = "kernel_process"


def _fit_window(win, backend, c0, na, nb, p, n_iter, tol, regularization, shape=None) -> tuple:
    """Steps 1-5: ``(als, h, f, sse, step)`` of the alternating fit and the first-order temporal fit; ``step``
    holds the fit's profile ``(P, Q)`` at ``f -+ PROFILE_DELTA`` and its first-lag sums at ``f`` (one core call).
    ``shape``: the knots along which step 3's penalty is flat (``identify(prior_shape=)``)."""
    if backend == "numpy":
        als = _alternate(win, _solver(backend), c0, na, nb, p, n_iter, tol, regularization, backend, shape)
    else:
        als = _alternate_core(win, c0, na, n_iter, tol, regularization, shape)
    (h, f, sse), P, Q, sums = win.temporal_step(als["a"], als["c"], _F_MIN, _F_MAX, uncertainty.PROFILE_DELTA)
    return als, h, f, sse, {"P": P, "Q": Q, "lag_sums": sums}


def _residuals_and_mapped_input(win, a, b, c_als, u, centres, bins, backend) -> tuple:
    """``(e, v)`` of shape (n_scans, bins used): the residuals at the usable times (0 elsewhere) and the input
    mapped to the bins, ``G(c_als) u(t)``, in the window's units (the sparse basis of the core)."""
    uu = np.nan_to_num(u)
    if backend == "rust":
        from . import _core

        v = np.asarray(_core.Basis(bins.size, centres, c_als.size).apply(c_als, uu))
        if not bins.all():
            v = v.take(np.flatnonzero(bins), axis=1)
    else:
        v = uu @ knots_to_matrix(c_als, bins.size, centres)[bins].T
    # Row-major, as the core's sums over them read it without a copy.
    v = np.ascontiguousarray(v)
    e = np.zeros_like(v)
    e[np.asarray(win.usable_times)] = np.asarray(win.residuals(a, b, c_als))
    return e, v


def _share_prefilter(backend, y, v, h: float, f: float, delay: int, na: int, times: np.ndarray):
    """The AR(``na``) coefficients ``a`` (``A = 1 + a_1 q^-1 + ...``) of the output less the first-order model's
    response, ``r = y - h / (1 - f q^-1) v(t - delay)`` (``y``, ``v``: the window's bins and its mapped input, in
    its units), by least squares pooled over the bins at the rows ``times`` (whose ``na`` lags are valid scans);
    None if the normal matrix is singular or ``na`` is 0. One core call (the NumPy oracle:
    ``reference.share_prefilter``), from the scans' lagged dot products, ``O(na n_scans n_bins)``."""
    if backend == "numpy":
        return reference.share_prefilter(y, v, h, f, delay, na, times)
    from . import _core

    out = _core.share_prefilter(np.ascontiguousarray(y, dtype=float), np.ascontiguousarray(v, dtype=float),
                                float(h), float(f), int(delay), int(na), np.asarray(times, dtype=np.int64))
    return None if out is None else np.asarray(out)


# The first lag's change (in shares) by which the refitted share's absorption is measured, and the least
# absorption factor it accepts (below it the ARX filter's share is used).
_SHARE_PROBE, _MIN_SHARE_RESPONSE = 0.2, 0.1


def _refit_first_lag_share(backend, win, y, v, h: float, f: float, delay: int, na: int, c_als):
    """``(share, variance)`` of the first-lag share through the refitted noise filter (``share_prefilter="refit"``),
    corrected for what the filter absorbs; None where the filter or the correction is undetermined.

    The filter is fitted to the output less the first-order response, so it also absorbs part of whatever first
    lag the data hold: through it the share reads ``1 + k (share - 1)`` with ``k`` about 0.6-0.8 in closed loop
    (measured: 0.61 at rho = 0.6), and the least-squares variance at the filter overstates its spread by ``1 / k``.
    ``k`` is measured on the window itself: the share's response to a first lag of ``_SHARE_PROBE`` added to
    ``y`` (``y + 0.2 alpha v(t - d)``: a refit of the filter; the sums through the new filter follow from the
    window's by linearity, no new window). The share returned is ``1 + (share - 1) / k``, with the variance at the
    filter, which then matches the spread of normal windows as the ARX filter's does."""
    times = np.asarray(win.usable_times)
    a = _share_prefilter(backend, y, v, h, f, delay, na, times)
    if a is None:
        return None
    sums = win.temporal_lag_sums(a, c_als, f)
    fit = _first_lag_fit(sums)
    if fit is None:
        return None
    alpha, share = fit
    shifted = np.zeros_like(y)
    shifted[delay:] = v[:-delay]
    a_probe = _share_prefilter(backend, y + _SHARE_PROBE * alpha * shifted, v, h, f, delay, na, times)
    if a_probe is None:
        return None
    P, Q, Ps, Qxs, Qss, syt = win.temporal_lag_sums(a_probe, c_als, f)
    # (the probe's data are y + e v_d: through a filter A their sums gain e A v_d = e s on the target side)
    e = _SHARE_PROBE * alpha
    probe = _first_lag_fit((P + e * Qxs, Q, Ps + e * Qss, Qxs, Qss, syt))
    if probe is None:
        return None
    k = (probe[1] - share) / _SHARE_PROBE
    if not (np.isfinite(k) and k >= _MIN_SHARE_RESPONSE):
        return None
    _, variance = uncertainty.first_lag_share(sums, int(win.n_rows))
    return 1.0 + (share - 1.0) / k, variance


def _first_lag_fit(sums):
    """``(alpha, share)`` of the first-lag fit from its sums (None if singular or alpha is 0)."""
    P, Q, Ps, Qxs, Qss, _ = (float(x) for x in sums)
    try:
        alpha, gamma = np.linalg.solve([[Q, Qxs], [Qxs, Qss]], [P, Ps])
    except np.linalg.LinAlgError:
        return None
    if not (np.isfinite(alpha) and alpha != 0.0):
        return None
    return float(alpha), float(1.0 + gamma / alpha)


def _jackknife_pole(y, u, f: float, kw: dict) -> tuple:
    """``(2 f - (f_1 + f_2) / 2, ((f_1 - f_2) / 2)^2)`` over the two halves of the window (``(f, 0)`` if a half
    cannot be identified), the pole within the bounds of the fit. The halves run steps 1-5 only."""
    n = np.asarray(y).shape[0] // 2
    halves = []
    for sl in (slice(0, n), slice(n, 2 * n)):
        try:
            win, *_ = _window_for(np.asarray(y)[sl], np.asarray(u)[sl], kw["centres"], kw["p"], kw["delay"],
                                  kw["na"], kw["nb"], kw["valid_bins"], kw["detrend"], kw["backend"])
            _, _, f_half, _, _ = _fit_window(win, kw["backend"], kw["c0"], kw["na"], kw["nb"], kw["p"],
                                             kw["n_iter"], kw["tol"], kw["regularization"], kw["prior_shape"])
        except (NotIdentifiableError, ParameterError):
            return f, 0.0
        halves.append(f_half)
    return (float(np.clip(2.0 * f - 0.5 * (halves[0] + halves[1]), _F_MIN, _F_MAX)),
            float(0.25 * (halves[0] - halves[1]) ** 2))


def _undetermined(theta: SpatialParams, se: np.ndarray) -> tuple:
    """The rule of ``Diagnostics.undetermined`` (``se``: the standard errors of theta_S)."""
    v = theta.as_array()
    out = []
    for i, name in enumerate(("gain", "width", "divergence", "attenuation")):
        at_bound = (name == "divergence" and not 1e-9 < v[i] < 1 - 1e-9) or (name == "attenuation" and v[i] <= 0)
        loose = se[i] > (0.25 if name == "divergence" else 0.25 * abs(v[i]))
        if at_bound or loose or not np.isfinite(se[i]):
            out.append(name)
    return tuple(out)


def _covariances(win, als, a, c_als, h, f, sse, step, gain_units) -> dict:
    """Posterior covariances of a, b, c_als and c, and of (h, f) of step 5 (cdmpm.uncertainty), in the units of
    the result (``c_als`` and ``c`` times ``gain_units``)."""
    na = a.size
    cov_ab, cov_c_als = als["cov1"], als["cov3"]

    cov_hf = uncertainty.temporal_covariance(step["P"], step["Q"], f, h, sse, int(win.n_rows), (_F_MIN, _F_MAX))
    g = h / (1.0 - f)
    var_g = uncertainty.steady_state_gain_variance(cov_hf, h, f)
    cov_c = g * g * cov_c_als + np.outer(c_als, c_als) * var_g
    # The knots' spread over windows given the temporal model: the regularised estimate's sampling covariance
    # s2 (G + P)^-1 G (G + P)^-1, smaller than the posterior's s2 (G + P)^-1 by the prior's share (the caller
    # multiplies it by the rows' correlation across bins). Over normal windows of the condition grid it is the
    # spread of the spatial summary once the temporal summary is conditioned on (docs/monitoring.md, "0.10").
    G3, s2 = np.asarray(als["G3"], dtype=float), float(als["s2"])
    cov_given = g * g * (cov_c_als @ G3 @ cov_c_als) / s2 if s2 > 0 else np.full_like(cov_c_als, np.nan)
    return {
        "a": cov_ab[:na, :na],
        "b": uncertainty.normalised_covariance(cov_ab[na:, na:], als["b_raw"]),
        "c_als": _scaled(cov_c_als, gain_units),
        "c": _scaled(cov_c, gain_units),
        "c_normalised": cov_c,
        "c_given_temporal": _scaled(0.5 * (cov_given + cov_given.T), gain_units),
        "c_se": np.sqrt(np.maximum(np.diag(cov_c), 0.0)) * gain_units,
        "gain_units": gain_units,
        "h_f": cov_hf,
    }


def _scaled(cov: np.ndarray, scale) -> np.ndarray:
    """``D cov D`` with ``D = diag(scale)`` (inf where the product is not representable)."""
    s = np.broadcast_to(np.asarray(scale, dtype=float), cov.shape[:1])
    with np.errstate(over="ignore"):
        return (cov * s[:, None]) * s[None, :]


def _make_window(backend, y, u, centres, p, delay, na, nb, bins, scans):
    if backend == "numpy":
        from .model import basis_matrices

        E = basis_matrices(y.shape[1], centres, p)
        return reference.NumpyWindow(y, u, E, delay, na, nb, bins, scans)
    from . import _core

    basis = _core.Basis(y.shape[1], centres, p)
    return _core.Window(y, u, basis, delay, na, nb, bins, scans)


def _solver(backend):
    if backend == "numpy":
        return reference.solve_regularised
    from . import _core

    return _core.solve_regularised


def _fit_spatial(backend, c, bin_width, init: SpatialParams):
    """Step 7: bounded nonlinear least squares of theta_S to the knots, from several starts."""
    p = c.size
    peak = float(np.max(np.abs(c))) or 1.0
    sign = 1.0 if c[0] >= 0 else -1.0
    lower = np.array([-100.0 * peak, 0.5 * bin_width, 0.0, 0.0])
    upper = np.array([100.0 * peak, 2.0 * p * bin_width, 1.0, 50.0])
    # The fit is not convex (width and divergence trade off): start from the user's guess, its width at
    # several scales, and the knots' own gain.
    widths = init.width * np.array([1.0, 0.6, 1.5, 2.2])
    starts = [[sign * abs(c[0]), w, d, at] for w in widths for d, at in ((init.divergence, init.attenuation),
                                                                           (0.05, 1.0))]
    starts = np.clip(np.asarray(starts, dtype=float), lower, upper)
    if backend == "numpy":
        theta, cost = reference.fit_spatial(c, bin_width, starts, lower, upper)
    else:
        from . import _core

        theta, cost = _core.fit_spatial(c, bin_width, starts, lower, upper)
    theta = np.asarray(theta, dtype=float)
    return SpatialParams(float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3])), float(cost)


def _refit_spatial(start: SpatialParams, c, c_cov_normalised, gain_units: float, bin_width: float) -> tuple:
    """Step 7, weighted: the knots whitened by their posterior covariance (generalised least squares), from the
    unweighted fit, in the window's normalised units. Returns ``(theta_S, unweighted cost at it)``.

    The knots' errors are strongly correlated (the steady-state gain moves them together), so the unweighted fit
    lets that common error pick a point along the gain-width-divergence valley; measured on Example 1 in closed
    loop (30 seeds), the weighted fit halves the median error of the spatial gain (11.6 % -> 5.2 %) and narrows
    its spread over windows (sd 0.101 -> 0.071); in open loop it gives the same fit (docs/uncertainty.md).
    """
    c_n = c / gain_units
    p = c.size
    if not np.all(np.isfinite(c_cov_normalised)):
        return start, float(np.sum((spatial_knots(start, bin_width, p) - c) ** 2))  # no weights: unweighted fit
    peak = float(np.max(np.abs(c_n))) or 1.0
    lower = np.array([-100.0 * peak, 0.5 * bin_width, 0.0, 0.0])
    upper = np.array([100.0 * peak, 2.0 * p * bin_width, 1.0, 50.0])
    try:
        theta_n, _ = uncertainty.whitened_fit(c_n, c_cov_normalised, bin_width,
                                              start.replace(gain=start.gain / gain_units), lower, upper)
    except (np.linalg.LinAlgError, ParameterError):
        return start, float(np.sum((spatial_knots(start, bin_width, p) - c) ** 2))
    theta = theta_n.replace(gain=theta_n.gain * gain_units)
    cost_n = float(np.sum((spatial_knots(theta_n, bin_width, p) - c_n) ** 2))
    with np.errstate(over="ignore"):  # (inf for data in extreme units, as the variances)
        return theta, float(np.float64(cost_n) * gain_units * gain_units)


def _condition(M: np.ndarray) -> float:
    """Ratio of the extreme eigenvalues of a symmetric matrix (inf when it is not positive definite)."""
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    return float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")


def _alternate_core(win, c0, na, n_iter, tol, regularization, shape=None) -> dict:
    """Steps 1-3 of Table 1 in one core call (``Window.alternate``, the GIL released), the priors' tuning
    included; the same rules as :func:`_alternate`, which is its oracle (estimates agree to about 1e-12)."""
    if isinstance(regularization, Regularization):
        arg = tuple(None if prior is None else (prior.kind, prior.size, prior.scale, prior.decay, prior.corr)
                    for prior in (regularization.a if na else None, regularization.b, regularization.c))
    else:
        arg = regularization
    als = win.alternate(np.asarray(c0, dtype=float), n_iter, tol, arg, max_iter=_MAX_ITER, ftol=_FTOL, gtol=_GTOL,
                        shape=None if shape is None else np.asarray(shape, dtype=float))
    priors = als.pop("priors")
    tunings = als.pop("tunings")
    if priors is None:
        als["regularization"] = None
    else:
        prior_a, prior_b, prior_c = priors
        als["regularization"] = Regularization(None if prior_a is None else KernelPrior(*prior_a),
                                               KernelPrior(*prior_b), KernelPrior(*prior_c))
    als["n_iter"] = len(als["loss"])
    als["tuning_success"] = None if not tunings else all(ok for _, ok, _ in tunings)
    als["tuning_message"] = "; ".join(f"{blocks}: {msg}" for blocks, _, msg in tunings)
    return als


def _profile_out(gram, rhs, yy, k) -> tuple:
    """The normal equations of the columns after the first ``k`` with those integrated out under a flat prior
    (the Schur complement; the same ridge as the loop's least-squares start on ``G_aa``)."""
    gaa = gram[:k, :k] + 1e-8 * max(np.trace(gram[:k, :k]) / max(k, 1), 1e-300) * np.eye(k)
    x = np.linalg.solve(gaa, np.column_stack([gram[:k, k:], rhs[:k]]))
    reduced = gram[k:, k:] - gram[k:, :k] @ x[:, :-1]
    return 0.5 * (reduced + reduced.T), rhs[k:] - gram[k:, :k] @ x[:, -1], float(yy - rhs[:k] @ x[:, -1])


def _flat_along(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M - M v (v' M v)^-1 v' M``: the penalty ``M`` with the direction ``v`` left free (``M`` unchanged when
    ``v' M v`` is not positive)."""
    Mv = M @ v
    vMv = float(v @ Mv)
    if not (vMv > 0.0 and np.isfinite(vMv)):
        return M
    out = M - np.outer(Mv, Mv) / vMv
    return 0.5 * (out + out.T)


def _alternate(win, solve, c0, na, nb, p, n_iter, tol, regularization, backend="rust", shape=None):
    """Steps 1-3 of Table 1, K times, under the scale-invariant regularised criterion (module docstring): the
    NumPy backend's loop, and the oracle of the core's (:func:`_alternate_core`). ``shape``: step 3's penalty is
    flat along these knots (``identify(prior_shape=)``)."""
    L = na + nb + 1
    c = np.array(c0, dtype=float)
    tune = regularization in ("kernel", _KERNEL_PROCESS)
    tune_a = regularization == "kernel" and na > 0
    plain = regularization == "none"
    reg = regularization if isinstance(regularization, Regularization) else None
    prec_a = prec_b = prec_c = None
    s2 = None
    losses, fits = [], []
    converged = False
    fallbacks = 0
    tuning = []  # (success, message) of each marginal-likelihood tuning
    a = np.zeros(na)
    b = np.zeros(nb + 1)
    for _ in range(n_iter):
        G1, r1, yy1 = win.step1(c)
        if s2 is None:
            ridge = 1e-8 * max(np.trace(G1) / L, 1e-300)
            theta_ls = np.linalg.solve(G1 + ridge * np.eye(L), r1)
            # Floor relative to the data so noise-free data (a perfect fit) still give a usable prior.
            s2 = float(max((yy1 - r1 @ theta_ls) / max(win.n_rows - L, 1), 1e-12 * yy1 / win.n_rows, 1e-300))
        cc = float(c @ c)
        if tune and prec_b is None:
            if tune_a or na == 0:
                blocks = ([("tc", na)] if na else []) + [("tc", nb + 1)]
                tuned = tune_priors(G1, r1, yy1, win.n_rows, blocks, s2=s2, backend=backend)
                tuning.append((tuned.success, f"a, b: {tuned.message}"))
            else:
                # A unpenalised: b's prior from the marginal likelihood with a integrated out (flat prior).
                Gb, rb, yyb = _profile_out(G1, r1, yy1, na)
                tuned = tune_priors(Gb, rb, yyb, win.n_rows, [("tc", nb + 1)], s2=s2, backend=backend)
                tuning.append((tuned.success, f"b: {tuned.message}"))
            prior_a = tuned.priors[0] if tune_a else None
            pb = tuned.priors[-1]
            # Store b's prior for |c| = 1 (module docstring) so the penalty follows the scale of c.
            prior_b = KernelPrior(pb.kind, pb.size, pb.scale * cc, pb.decay, pb.corr)
            prec_a = None if prior_a is None else s2 * prior_a.precision()
            prec_b = s2 * prior_b.precision()
        elif reg is not None and prec_b is None:
            prior_a, prior_b = reg.a, reg.b
            prec_a = None if (prior_a is None or na == 0) else s2 * prior_a.precision()
            prec_b = s2 * prior_b.precision()
            prec_c = s2 * reg.c.precision()
            prior_c = reg.c

        P1 = np.zeros((L, L))
        if not plain:
            if prec_a is not None:
                P1[:na, :na] = prec_a
            P1[na:, na:] = cc * prec_b
            if prec_c is not None:
                P1[na:, na:] += float(c @ prec_c @ c) * np.eye(nb + 1)
        theta, _, fell_back = solve(G1, r1, P1, condition=False)
        fallbacks += bool(fell_back)
        theta = np.asarray(theta, dtype=float)
        a, b = theta[:na].copy(), theta[na:].copy()

        norm = float(np.linalg.norm(b))
        if not np.isfinite(norm) or norm == 0.0:
            raise NotIdentifiableError("step 1 gave B = 0: the input holds no usable excitation in this window")
        sign = np.sign(b[0]) if b[0] != 0 else (np.sign(np.sum(b)) or 1.0)
        b_raw = b.copy()
        b *= sign / norm

        G3, r3, yy3 = win.step3(a, b)
        if tune and prec_c is None:
            tuned_c = tune_priors(G3, r3, yy3, win.n_rows, [("dc", p)], s2=s2, backend=backend)
            tuning.append((tuned_c.success, f"c: {tuned_c.message}"))
            prior_c = tuned_c.priors[0]  # |b| = 1 here, so its scale is already the scale-free one
            prec_c = s2 * prior_c.precision()
        P3 = np.zeros((p, p))
        if not plain:
            P3 = float(b @ b) * prec_c + float(b @ prec_b @ b) * np.eye(p)
            if shape is not None:
                P3 = _flat_along(P3, np.asarray(shape, dtype=float))
        c, _, fell_back = solve(G3, r3, P3, condition=False)
        fallbacks += bool(fell_back)
        c = np.asarray(c, dtype=float)

        fit = float(yy3 - 2.0 * c @ r3 + c @ G3 @ c)
        penalty = 0.0
        if not plain:
            if shape is None:
                penalty = float(c @ c) * float(b @ prec_b @ b) + float(b @ b) * float(c @ prec_c @ c)
            else:
                penalty = float(c @ P3 @ c)
            if prec_a is not None:
                penalty += float(a @ prec_a @ a)
        losses.append((fit + penalty) / win.n_rows)
        fits.append(fit / win.n_rows)
        if len(losses) > 1 and abs(losses[-2] - losses[-1]) < tol * abs(losses[-2]):
            converged = True
            break

    # Diagnostics once, on the last iteration's matrices (the eigenvalues cost more than the solves).
    cond1, cond3 = _condition(G1 + P1), _condition(G3 + P3)
    excitation = float(c @ G3 @ c) / (s2 * (nb + 1 + p))
    regularization_used = None if plain else Regularization(prior_a if na else None, prior_b, prior_c)
    return {
        "a": a, "b": b, "c": c, "loss": losses, "fit": fits, "n_iter": len(losses), "converged": converged,
        "cond1": float(cond1), "cond3": float(cond3), "s2": s2, "excitation": excitation,
        "regularization": regularization_used, "solver_fallbacks": fallbacks,
        # The last iteration's normal equations and the posterior covariances they give (cdmpm.uncertainty).
        "G1": G1, "P1": P1, "G3": G3, "P3": P3, "b_raw": b_raw,
        "cov1": uncertainty.posterior_covariance(G1, P1, s2), "cov3": uncertainty.posterior_covariance(G3, P3, s2),
        "tuning_success": None if not tuning else all(ok for ok, _ in tuning),
        "tuning_message": "; ".join(msg for _, msg in tuning),
    }


class ClosedLoopIdentifier(ParamsMixin):
    """scikit-learn-style wrapper of :func:`identify`: ``ClosedLoopIdentifier(...).fit(y, u).result_``.

    ``__init__`` only stores its keyword arguments (the estimator contract); see :func:`identify` for them.
    """

    def __init__(self, *, centres=None, bin_width=None, delay=2, na=20, nb=50, p=30, n_iter=5, tol=1e-6,
                 init_spatial=None, regularization="kernel", noise_prior=True, detrend=True, backend="rust"):
        self.centres = centres
        self.bin_width = bin_width
        self.delay = delay
        self.na = na
        self.nb = nb
        self.p = p
        self.n_iter = n_iter
        self.tol = tol
        self.init_spatial = init_spatial
        self.regularization = regularization
        self.noise_prior = noise_prior
        self.detrend = detrend
        self.backend = backend

    _PARAMS = ("centres", "bin_width", "delay", "na", "nb", "p", "n_iter", "tol", "init_spatial",
               "regularization", "noise_prior", "detrend", "backend")

    def fit(self, y, u, valid_bins=None) -> ClosedLoopIdentifier:
        if self.centres is None or self.bin_width is None:
            raise ParameterError("ClosedLoopIdentifier needs centres and bin_width")
        self.result_ = identify(y, u, valid_bins=valid_bins, **self.get_params())
        return self
