"""Typed stub of ``cdmpm._core``, the Rust core (crate ``cdmpm-py`` over ``cdmpm-core``).

Conventions: arrays are float64 and time-major (``y`` of shape ``(N, m)``: N scans, m bins; ``u`` of shape
``(N, n)``: n actuators). Inputs may be non-contiguous (they are copied then). Errors raise
``cdmpm.errors.DimensionError`` (shapes), ``ParameterError`` (out-of-range arguments) or ``DataError`` (non-finite
data, unsolvable systems); all subclass ``ValueError``. The GIL is released while the core works.
"""

from typing import Any, Literal, Self, final, overload

import numpy as np
from numpy.typing import NDArray

__all__ = ["BandedQP", "Basis", "CsrMatrix", "Window", "solve_regularised", "fit_spatial", "fit_spatial_whitened",
           "lfilter", "lag_products", "share_prefilter", "cross_sums", "neg_log_marginal_likelihood",
           "tune_kernel_priors", "prepare_window", "column_stats", "mapping_products", "mapping_loss", "mapping_normal"]

_F = NDArray[np.float64]
_I = NDArray[np.int64]

@final
class CsrMatrix:
    """A compressed-sparse-row matrix whose product with a vector skips SciPy's operator dispatch; the form in which
    :class:`BandedQP` takes its matrices.

    Each row is summed in the order of its stored entries, as SciPy's ``csr_matvec``: the same bits.

    Parameters
    ----------
    shape : (int, int)
        Rows and columns, >= 0.
    indptr : ndarray of int64, shape (rows + 1,)
        Row offsets, non-decreasing from 0 to the number of entries.
    indices : ndarray of int64, shape (nnz,)
        Column of each entry, in ``[0, columns)``.
    data : ndarray of float64, shape (nnz,)
        Finite values.
    """

    def __new__(cls, shape: tuple[int, int], indptr: _I, indices: _I, data: _F) -> Self: ...
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns)."""
    def matvec(self, x: _F) -> _F:
        """``A x`` for ``x`` of shape (columns,)."""
    def __reduce__(self) -> tuple[type[CsrMatrix], tuple[tuple[int, int], _I, _I, _F]]: ...

@final
class BandedQP:
    """The constrained MPC's banded QP path (``cdmpm.qp.BandedQP`` is its front; ``docs/mpc.md`` the method):
    ``min x^T P x / 2 + q^T x`` subject to ``lo <= A x <= hi``, with ``P`` and ``A`` fixed and given in the
    variable order that makes ``P`` banded.

    Parameters
    ----------
    p : CsrMatrix
        ``P``, square, symmetric positive definite (its lower triangle is read).
    a : CsrMatrix
        The rows ``A``, as many columns as ``P``.
    ipm_band_tol : float
        Entries of ``P`` below this fraction of their diagonal's geometric mean are left out of the interior
        point's Newton matrices where that narrows the band; 0 keeps the full band.
    """

    def __new__(cls, p: CsrMatrix, a: CsrMatrix, ipm_band_tol: float = 3e-4) -> Self: ...
    @property
    def bandwidth(self) -> int:
        """Bandwidth of ``P`` (the polish's and the certificate's matrices)."""
    @property
    def ipm_bandwidth(self) -> int:
        """Bandwidth of the interior point's Newton matrices."""
    @property
    def dense_rows(self) -> _I:
        """Rows spanning more than the band (they enter by a Woodbury correction)."""
    @property
    def rho(self) -> float:
        """The polish's penalty."""
    def solve(self, q: _F, lo: _F, hi: _F, warm_x: _F | None = None, warm_y: _F | None = None, *,
              feas_tol: float = 1e-9, ipm_tol: float = 1e-8, max_ipm: int = 50, max_polish: int = 5,
              max_newton: int = 60, ipm_drop: float = 1e-3) -> dict[str, Any]:
        """One solve from a cold start or from ``(warm_x, warm_y)``: a dict of ``x``, ``y`` (multipliers of the
        rows), ``certified``, ``ipm_iterations``, ``polish_factorisations``, ``newton_steps``, ``max_violation``,
        ``stationarity``, ``complementarity``."""
    def augmented_lagrangian(self, q: _F, lo: _F, hi: _F, x: _F, y: _F, *, feas_tol: float = 1e-9,
                             max_newton: int = 60) -> tuple[_F, _F, bool, int]:
        """Stage 3 alone from ``(x, y)``: ``(x, y, certified, newton_steps)``."""
    def __reduce__(self) -> tuple[type[BandedQP], tuple[CsrMatrix, CsrMatrix, float]]: ...

@final
class Basis:
    """Sparse spatial basis ``G(c) = sum_k c_k E_k`` of one mapping.

    For bin ``i`` and actuator ``j`` with ``dd = |i - centres[j]| < p``: ``k0 = floor(dd)``, ``fr = dd - k0``;
    weight ``1 - fr`` on knot ``k0`` and ``fr`` on knot ``k0 + 1`` (when ``fr > 0`` and ``k0 + 1 < p``; knot ``p``
    is an implicit zero), exactly as ``cdmpm.model._interp_weights``.

    Parameters
    ----------
    n_bins : int
        Number of CD bins m, >= 1.
    centres : ndarray of shape (n,)
        Response centre of each actuator in bin coordinates (0-based floats, finite).
    p : int
        Number of knots, >= 1.
    """

    def __new__(cls, n_bins: int, centres: _F, p: int) -> Self: ...
    @property
    def n_bins(self) -> int:
        """Number of bins m."""
    @property
    def n_actuators(self) -> int:
        """Number of actuators n."""
    @property
    def p(self) -> int:
        """Number of knots p."""
    def dense(self, c: _F) -> _F:
        """Dense ``G(c)`` of shape (m, n) from the knots ``c`` of shape (p,)."""
    def apply(self, c: _F, x: _F) -> _F:
        """``G(c) x(t)`` for each row: ``x`` of shape (T, n) gives shape (T, m)."""
    def apply_transpose(self, c: _F, y: _F) -> _F:
        """``G(c)^T y(t)`` for each row: ``y`` of shape (T, m) gives shape (T, n)."""

@final
class Window:
    """One identification window: the data prepared once and queried by the alternating least squares.

    With ``maxlag = max(na, delay + nb)``, a time ``t`` is usable when scans ``t - maxlag .. t`` are all valid;
    the pooled regression rows are (usable t) x (valid bins). Values of ``y`` in invalid bins or scans, and of
    ``u`` in invalid scans, are never read (they may be NaN); other values must be finite.

    Parameters
    ----------
    y : ndarray of shape (N, m)
        Scanner profiles (means already removed if wanted).
    u : ndarray of shape (N, n)
        Actuator profiles.
    basis : Basis
        Basis with ``n_bins == m`` and ``n_actuators == n``.
    delay : int
        Delay d >= 1 in scans.
    na, nb : int
        Orders of ``A`` (monic, ``a`` has ``na`` coefficients) and ``B`` (``b`` has ``nb + 1``), >= 0.
    valid_bins : bool ndarray of shape (m,)
    valid_scans : bool ndarray of shape (N,)
    """

    def __new__(
        cls,
        y: _F,
        u: _F,
        basis: Basis,
        delay: int,
        na: int,
        nb: int,
        valid_bins: NDArray[np.bool_],
        valid_scans: NDArray[np.bool_],
    ) -> Self: ...
    @property
    def n_rows(self) -> int:
        """Pooled regression rows: (number of valid bins) * (number of usable times)."""
    @property
    def usable_times(self) -> NDArray[np.int64]:
        """The usable times t, ascending, shape (T,)."""
    def step1(self, c: _F) -> tuple[_F, _F, float]:
        """Normal equations for ``theta = (a, b)`` given the knots ``c`` of shape (p,).

        Row ``(t, i)`` regressor ``[-y_i(t-1), ..., -y_i(t-na), w_i(t-d), ..., w_i(t-d-nb)]`` with
        ``w = G(c) u``, target ``y_i(t)``. Returns ``(gram, rhs, yty)``: shapes (L, L), (L,), float with
        ``L = na + nb + 1``.
        """
    def step3(self, a: _F, b: _F) -> tuple[_F, _F, float]:
        """Normal equations for the knots ``c`` given ``a`` (na,) and ``b`` (nb + 1,).

        Regressor ``k`` of row ``(t, i)`` is ``(E_k z(t-d))_i`` with ``z = B(q) u``; target
        ``A(q) y_i(t) = y_i(t) + sum_k a_k y_i(t-k)``. Returns ``(gram, rhs, yty)``: shapes (p, p), (p,), float.
        """
    def loss(self, a: _F, b: _F, c: _F) -> float:
        """Sum over the rows of ``(A(q) y_i(t) - (G(c) B(q) u(t-d))_i)^2``, computed from the residuals."""
    def residuals(self, a: _F, b: _F, c: _F) -> _F:
        """The residuals ``e_i(t) = A(q) y_i(t) - (G(c) B(q) u(t-d))_i`` of ``loss``: shape (T, m_valid), rows the
        usable times in order, columns the valid bins in order (Fortran-ordered, no copy). ``loss`` is
        ``sum(e**2)`` and ``residual_covariance`` is ``e.T @ e / T``."""
    def residual_covariance(self, a: _F, b: _F, c: _F) -> _F:
        """``(1/T) sum_t e(t) e(t)^T`` over the usable times, valid bins only: shape (m_valid, m_valid)."""
    def temporal_profile(self, a: _F, c: _F, fs: _F) -> tuple[_F, _F, float]:
        """``(P, Q, syt)``: ``P(f) = sum x_f . A y`` and ``Q(f) = sum x_f . x_f`` at each pole of ``fs`` and
        ``syt = sum (A y)^2`` over the rows of ``temporal_fit``, whose whole sum of squares at ``(h, f)`` is
        ``syt - 2 h P(f) + h^2 Q(f)``."""
    def temporal_lag_sums(self, a: _F, c: _F, f: float) -> tuple[float, float, float, float, float, float]:
        """``(P, Q, Ps, Qxs, Qss, syt)`` of the first-lag fit at the pole ``f``: ``A y = alpha x_f + gamma s``
        with ``s(t) = (A G(c) u)(t - d)`` and ``x_f`` of ``temporal_fit``; ``P = sum x_f . A y``, ``Q = sum x_f .
        x_f``, ``Ps = sum s . A y``, ``Qxs = sum x_f . s``, ``Qss = sum s . s`` over its rows, ``syt = sum (A
        y)^2``."""
    def temporal_step(self, a: _F, c: _F, f_min: float, f_max: float, delta: float) -> tuple[
            tuple[float, float, float], tuple[float, float, float], tuple[float, float, float],
            tuple[float, float, float, float, float, float]]:
        """``((h, f, sse), P, Q, lag sums)``: ``temporal_fit``, ``temporal_profile`` at ``f - delta, f, f + delta``
        and ``temporal_lag_sums`` at ``f``, the same bits from one preparation of the window's data."""
    def alternate(self, c0: _F, n_iter: int, tol: float,
                  priors: str | tuple[tuple[str, int, float, float, float] | None,
                                      tuple[str, int, float, float, float], tuple[str, int, float, float, float]],
                  max_iter: int = 200, ftol: float = 1e-9, gtol: float = 1e-4,
                  shape: _F | None = None) -> dict[str, Any]:
        """Steps 1-3 of Table 1, at most ``n_iter`` times from the knots ``c0``, in one call (the GIL released).
        ``shape``: knots along which step 3's penalty is flat (``identify(prior_shape=)``; None: the paper's).

        ``priors``: ``"kernel"`` (tuned by marginal likelihood on the first iteration's steps 1 and 3, with the
        search's ``max_iter``, ``ftol`` and ``gtol``), ``"none"``, or ``(a or None, b, c)`` prior tuples ``(kind,
        size, scale, decay, corr)``, held (``b`` for ``|c| = 1``). The loop stops once the loss changes by less
        than ``tol`` of itself. Returns a dict: ``a``, ``b`` (``|b| = 1``), ``b_raw``, ``c``, ``loss`` and ``fit``
        per iteration, ``converged``, ``s2``, the last iteration's ``G1``, ``P1``, ``G3``, ``P3`` and the
        posterior covariances ``cov1``, ``cov3`` (``s2 (G + P)^-1``, symmetrised; the pseudo-inverse when ``G + P``
        is not positive definite), ``cond1``, ``cond3``, ``excitation``, ``solver_fallbacks``, ``priors`` (the
        tuples used, or None)
        and ``tunings`` (``(blocks, success, message)`` per tuning). Raises ``NotIdentifiableError`` when step 1
        gives ``B = 0``.
        """
    def temporal_fit(self, a: _F, c: _F, f_min: float, f_max: float) -> tuple[float, float, float]:
        """Pooled first-order output-error fit of ``A y = h / (1 - f q^-1) A G(c) u(t - d)``; returns ``(h, f, sse)``.

        ``x_f(t) = f x_f(t-1) + (A G(c) u)(t-d)`` starts from zero state at ``t = r0 + na + d`` in each run
        ``[r0, r1)`` of valid scans; ``sse = sum_rows (A y_i(t) - h x_f,i(t))^2``. ``h`` is optimal for each ``f``
        (closed form); ``f`` minimises the concentrated loss over a 50-point grid on ``[f_min, f_max]``, refined
        by Brent's bounded method (xatol 1e-10) on the best grid bracket. ``sse`` is recomputed from the residuals.
        """

def solve_regularised(gram: _F, rhs: _F, penalty: _F, condition: bool = True) -> tuple[_F, float, bool]:
    """``x = (gram + penalty)^-1 rhs`` (shapes (L, L), (L,), (L, L)), the condition number, and whether the
    pseudo-inverse fall-back was used.

    With ``condition=False`` the eigendecomposition is skipped when Cholesky succeeds and the condition number
    returned is NaN (the fall-back below still computes it).

    Cholesky of ``gram + penalty`` (lower triangle read, matrix taken symmetric); if it fails or gives a
    non-finite result, the pseudo-inverse from a symmetric eigendecomposition (eigenvalues below
    ``L * eps * max|lambda|`` dropped). The condition number is exact: ``lambda_max / lambda_min`` of
    ``gram + penalty`` from its eigenvalues, ``inf`` when ``lambda_min <= 0``.
    """

def fit_spatial_whitened(knots: _F, w: _F, bin_width: float, start: _F, lower: _F, upper: _F,
                         max_iter: int = 100) -> tuple[_F, float]:
    """``theta_S`` minimising ``|W (b(theta) - knots)|^2`` within ``[lower, upper]`` from ``start`` (``W`` of
    shape (p, p)), by the Levenberg-Marquardt rule of ``cdmpm.reference.whitened_fit``; returns ``(theta,
    cost)``."""

def fit_spatial(knots: _F, bin_width: float, starts: _F, lower: _F, upper: _F) -> tuple[_F, float]:
    """Bounded least-squares fit of ``theta_S = (gamma, xi, beta, alpha)`` to the knots.

    Minimises ``sum_k (b(k * bin_width; theta) - knots[k])^2``, ``k = 0..p-1``, with
    ``b(x) = (phi(x/xi + beta) + phi(x/xi - beta)) / 2``, ``phi(r) = gamma exp(-alpha r^2) cos(pi r)``, by
    bound-respecting Levenberg-Marquardt with the analytic Jacobian from each row of ``starts`` (shape (k, 4));
    ``lower``, ``upper`` of shape (4,). Returns the best ``theta`` (4,) and its cost; never NaN (cost ``inf``
    only if no start reached a finite cost).
    """

def lfilter(num: _F, den: _F, x: _F) -> _F:
    """``scipy.signal.lfilter(num, den, x, axis=0)``: filter each column of ``x`` (T, k) along time, zero initial
    state, ``den`` normalised by ``den[0]`` (which must be non-zero). Returns shape (T, k)."""

def mapping_products(y: _F, u: _F, a: _F, b: _F, delay: int, times: NDArray[np.int64],
                     valid_bins: NDArray[np.bool_]) -> tuple[_F, _F, float]:
    """``(Z, C, y'y)`` of the mapping's criterion (``cdmpm.alignment``): ``z = B(q) u(t - delay)`` and ``A(q) y``
    at the usable ``times`` over the ``valid_bins``; ``Z = z' z`` (n, n), ``C = (A y)' z`` (bins used, n)."""

@overload
def mapping_loss(bins: _F, centres: _F, lever: _F, c: _F, z: _F, cm: _F, yty: float, penalty: _F,
                 derivatives: Literal[False] = False) -> float: ...
@overload
def mapping_loss(bins: _F, centres: _F, lever: _F, c: _F, z: _F, cm: _F, yty: float, penalty: _F,
                 derivatives: Literal[True]) -> tuple[float, _F, _F, _F]: ...
@overload
def mapping_loss(bins: _F, centres: _F, lever: _F, c: _F, z: _F, cm: _F, yty: float, penalty: _F,
                 derivatives: bool) -> float | tuple[float, _F, _F, _F]: ...

def mapping_normal(n_bins: int, used: NDArray[np.int64], centres: _F, p: int, z: _F, cm: _F,
                   penalty: _F) -> tuple[_F, _F]:
    """Step 3's ``(M + P, r)`` at the mapped ``centres`` with the linear basis, from ``Z`` and ``C``."""

def prepare_window(y: _F, u: _F, valid_bins: NDArray[np.bool_] | None, point: str, y_offset: _F | None = None,
                   u_offset: _F | None = None, scale: bool = True) -> tuple[
        _F, _F, NDArray[np.bool_], NDArray[np.bool_], float | None, float | None]:
    """``(y, u, bins, scans, y_scale, u_scale)`` of a window (shapes (N, m) and (N, n), NaN where missing).

    ``bins``: bins with a reading, within ``valid_bins``; ``scans``: scans complete in those bins and in ``u``.
    ``point``: ``"none"``, ``"window"`` (the means over the valid scans removed, 0 in unused bins) or ``"given"``
    (``y_offset`` in the used bins and ``u_offset`` removed). With ``scale``, both divided by the RMS of their valid
    parts; a scale is None when there is no valid scan or no valid column varies (the data are then unscaled).
    Every sum is taken in NumPy's order: the same bits as ``cdmpm.reference.prepare_window``. Raises
    ``NotIdentifiableError`` without a usable bin, ``ParameterError`` for an infinite value or a NaN offset in a
    used bin.
    """

def column_stats(x: _F, columns: NDArray[np.bool_] | None = None) -> tuple[_F, _I, _F, int]:
    """``(mean, count, variance, complete_rows)`` of the ``columns`` (all when None) of ``x`` (N, m): per column
    the mean over the finite entries (0 without any), their number and their variance (``ddof = 1``, NaN with
    fewer than 2), and the rows finite in every selected column."""

def lag_products(e: _F, v: _F, max_lag: int) -> _F:
    """``sum_i (sum_t e[t, i] e[t, i+s]) (sum_t v[t, i] v[t, i+s])`` for the bin lags ``s = 0 .. min(max_lag,
    m - 1)`` of ``e``, ``v`` (T, m) of one shape (empty without a scan or a bin)."""

def share_prefilter(y: _F, v: _F, h: float, f: float, delay: int, na: int, times: _I) -> _F | None:
    """The AR(``na``) coefficients of ``y - h / (1 - f q^-1) v(t - delay)`` (``y``, ``v``: (T, m), NaN in ``y``
    as 0), least squares pooled over the bins at the scans ``times``; None if ``na`` is 0, ``times`` is empty or
    the normal matrix is singular."""

def cross_sums(e: _F, v: _F, max_shift: int) -> _F:
    """``sum_{t, i} e[t, i] v[t + k, i]`` for the scan lags ``k = 1 .. max_shift`` of ``e``, ``v`` (T, m)."""

def neg_log_marginal_likelihood(gram: _F, rhs: _F, yty: float, n_rows: float, s2: float,
                                priors: list[tuple[str, int, float, float, float]],
                                gradient: bool = True) -> tuple[float, _F | None]:
    """``-2 log p(Y)`` of the pooled regression (normal equations ``gram`` (L, L), ``rhs`` (L,), ``yty``,
    ``n_rows``) under block-diagonal stable-spline priors ``(kind, size, scale, decay, corr)`` ("tc" or "dc"),
    at noise variance ``s2``, and its gradient in ``(log scale, logit decay[, atanh corr])`` per block (None
    unless ``gradient``). The value is ``inf`` (and the gradient None) when ``I + L' gram L / s2`` is not
    numerically positive definite. ``cdmpm.regularization._nlml`` is the NumPy reference."""

def tune_kernel_priors(gram: _F, rhs: _F, yty: float, n_rows: float, s2: float, blocks: list[tuple[str, int]],
                       x0: _F, lower: _F, upper: _F, max_iter: int = 200, ftol: float = 1e-9,
                       gtol: float = 1e-4) -> tuple[_F, float, int, int, bool, str]:
    """Minimise :func:`neg_log_marginal_likelihood` over the packed hyperparameters of ``blocks`` (``(kind,
    size)``; per block ``log scale``, ``logit decay`` and for "dc" ``atanh corr``) within ``[lower, upper]``
    from ``x0``: a projected quasi-Newton method that stops when an iteration lowers the objective by less than
    ``ftol * max(|f|, |f_new|, 1)`` or the projected gradient is at most ``gtol``. Returns ``(x, value,
    iterations, evaluations, success, message)``; ``success`` is False at the iteration limit, when the line
    search finds no decrease, or when the objective is not finite at ``x0``."""
