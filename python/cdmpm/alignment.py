"""Where the actuators really act on the sheet: the mapping error of one window, by variable projection.

The controller assumes the response centres ``centres``; the plant's are ``mapped_centres(centres, delta0,
delta1)`` (:func:`cdmpm.model.mapped_centres`): a global shift ``delta0`` in bins and a stretch ``delta1`` about
the sheet's centre (a change of shrinkage). With the identified ``(a, b)`` held, the model of one window,

    A(q) y(t) = G(c; delta) z(t) + e(t),    z(t) = B(q) u(t - d),

is linear in the knots ``c`` for any mapping and nonlinear in the two mapping parameters. The rule
(``identify(..., alignment=True)``): after the identification at the nominal mapping, alternate (i) a
Gauss-Newton search of the mapping with the knots held, on ``L(delta) = |A y - G(c; delta) z|^2``, from the best
point of a grid of shifts, and (ii) the regularised step 3 for the knots at the mapping found (the core's basis
with the moved centres), ``n_rounds`` times: a variable projection whose inner solve is exact and whose outer
solve sees the knots at the last mapping (the knots are even about each centre, a shift is odd, so the two are
nearly orthogonal and two rounds suffice; measured in docs/alignment.md).

Everything in ``delta`` runs in the actuators' space: ``Z = sum_t z z'`` (n x n) and ``C = sum_t (A y) z'``
(m x n) once per window; then ``L = yy - 2 <G, C> + <G Z, G>``, its gradient and its Gauss-Newton Hessian
``2 <dG_a Z, dG_b>`` cost three m x n x n products per step, whatever the window's length.

Why a cubic basis in the search, not the linear interpolation of the identification (SPEC section 1). The linear
interpolation of even knots has a corner at distance 0 (and at every knot), so with the uniform mapping, whose
distances are all integers, ``G`` is not differentiable in ``delta`` at 0: ``L`` has a kink there that pulls
small shifts to zero and makes its curvature (the standard error) meaningless. The Catmull-Rom cubic through the
knots, extended evenly (``c_-k = c_k``), is smooth at 0 and equals the knots at integer distances.

Standard errors: ``cov = s2 (J'J)^-1`` of the Gauss-Newton fit at the final knots, inflated by the rows'
correlation across bins; they leave out the uncertainty of the knots and of ``(a, b)`` (measured coverage in
docs/alignment.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from ._validate import check_positive
from .errors import ParameterError
from .features import FeatureMap, register_part

__all__ = ["ALIGNMENT_KINDS", "AlignmentEstimate", "AlignmentFeatures", "AlignmentProblem", "estimate_alignment"]


@dataclass(frozen=True)
class AlignmentEstimate:
    """The mapping error of one window (``res.alignment``).

    Attributes
    ----------
    delta0 : float
        Shift of every true centre against the nominal ``centres``, in bins (positive: towards higher bins).
    delta1 : float
        Stretch of the mapping about the sheet's centre, a fraction (``-0.01``: the sheet shrinks 1 % more).
    delta0_se, delta1_se : float
        Their standard errors (NaN when the criterion's curvature is not positive definite).
    edge_shift : float
        ``delta1`` times half the span of the centres: the shift it gives at the outermost actuators, in bins.
    covariance : ndarray of shape (2, 2)
        Covariance of ``(delta0, delta1)``.
    c_als : ndarray of shape (p,)
        The knots fitted with the estimated mapping (as ``IdentificationResult.c_als``: before step 6).
    c : ndarray of shape (p,)
        The same after step 6 (times the steady-state gain of step 5, as ``IdentificationResult.c``).
    improvement : float
        ``L(0) - L(delta)`` at the final knots, in units of the noise variance: how much better the estimated
        mapping explains the window than the nominal one (about 2 for two parameters fitted to pure noise).
    n_evaluations : int
        Evaluations of the profiled criterion.
    at_bound : bool
        The estimate sits at the edge of the search range (the true error may be larger).
    """

    delta0: float
    delta1: float
    delta0_se: float
    delta1_se: float
    edge_shift: float
    covariance: np.ndarray = field(repr=False)
    c_als: np.ndarray = field(repr=False)
    c: np.ndarray = field(repr=False)
    improvement: float = float("nan")
    n_evaluations: int = 0
    at_bound: bool = False

    def as_array(self) -> np.ndarray:
        """``(delta0, delta1)``."""
        return np.array([self.delta0, self.delta1])

    def se_array(self) -> np.ndarray:
        """``(delta0_se, delta1_se)``."""
        return np.array([self.delta0_se, self.delta1_se])


# -- the basis of one candidate mapping ------------------------------------------------------------------------------


def _catmull_rom(t: np.ndarray) -> np.ndarray:
    """Weights (len(t), 4) on the knots ``k0 - 1 .. k0 + 2`` of the cubic at fraction ``t`` past knot ``k0``."""
    t2, t3 = t * t, t * t * t
    return 0.5 * np.stack([-t + 2 * t2 - t3, 2 - 5 * t2 + 3 * t3, t + 4 * t2 - 3 * t3, -t2 + t3], axis=1)


# -- the problem of one window ---------------------------------------------------------------------------------------


def _catmull_rom_slope(t: np.ndarray) -> np.ndarray:
    """``d/dt`` of :func:`_catmull_rom`."""
    t2 = t * t
    return 0.5 * np.stack([-1 + 4 * t - 3 * t2, -10 * t + 9 * t2, 1 + 8 * t - 9 * t2, -2 * t + 3 * t2], axis=1)


class AlignmentProblem:
    """One window's step-3 problem with ``(a, b)`` held, as a function of the mapping (module docstring).

    Parameters
    ----------
    y : ndarray of shape (n_scans, n_bins)
        The window's output as identified (offsets removed, normalised); NaN where it is not used.
    u : ndarray of shape (n_scans, n_actuators)
        The window's input, likewise.
    a, b : ndarray
        ``A`` and ``B`` of the alternating fit (``b`` normalised).
    delay, na : int
    usable_times : ndarray of int
        The rows' times (``Window.usable_times``).
    valid_bins : ndarray of bool, shape (n_bins,)
    centres : ndarray of shape (n_actuators,)
        The nominal mapping.
    p : int
        Number of knots.
    penalty : ndarray of shape (p, p)
        The regularisation of step 3 (``P3`` of the alternating fit; zeros without priors).
    backend : {"rust", "numpy"}
        ``"rust"`` (default): the products, the criterion with its derivatives and step 3's normal equations in
        the core (``cdmpm_core::mapping``, the GIL released); ``"numpy"``: this module's NumPy, their oracle
        (the same values to rounding).
    """

    def __init__(self, y, u, a, b, delay: int, usable_times, valid_bins, centres, p: int, penalty,
                 backend: str = "rust") -> None:
        if backend not in ("rust", "numpy"):
            raise ParameterError(f"backend must be 'rust' or 'numpy', got {backend!r}")
        self.backend = backend
        t = np.asarray(usable_times, dtype=np.intp)
        bins = np.asarray(valid_bins, dtype=bool)
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self.delay = int(delay)
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
        self._scans = ~np.isnan(y[:, bins]).any(axis=1) & ~np.isnan(u).any(axis=1)
        # The core reads only the valid part; zeros elsewhere, once (every knot refit builds a window on them).
        self._y, self._u, self._valid_bins = np.nan_to_num(y), np.nan_to_num(u), bins
        if backend == "rust":
            from . import _core

            self.Z, self.C, self.yy = _core.mapping_products(self._y, self._u, self.a, self.b, self.delay,
                                                             t.astype(np.int64), bins)
        else:
            yv = self._y[:, bins]
            Ay = yv[t].copy()
            for k, ak in enumerate(self.a, start=1):
                Ay += ak * yv[t - k]
            z = signal.lfilter(self.b, [1.0], self._u, axis=0)[t - self.delay]
            self.Z = z.T @ z
            self.C = Ay.T @ z  # (valid bins, n)
            self.yy = float(np.sum(Ay * Ay))
        self._used = np.flatnonzero(bins)
        self.bins = self._used.astype(float)
        self.centres = np.asarray(centres, dtype=float)
        self.p = int(p)
        self.penalty = np.asarray(penalty, dtype=float)
        mid = 0.5 * float(self.centres[0] + self.centres[-1])
        self._offset = self.centres - mid
        self.half_span = max(0.5 * float(self.centres[-1] - self.centres[0]), 1e-12)
        # d centre_j / d theta for theta = (delta0, edge shift): 1, and (centre_j - mid) / half_span.
        self._lever = (self.centres - mid) / self.half_span
        self.n_evaluations = 0

    def centres_at(self, theta) -> np.ndarray:
        """The mapped centres at ``theta = (delta0, edge shift)`` (bins): :func:`cdmpm.model.mapped_centres`,
        without its argument checks (called for every evaluation)."""
        return self.centres + float(theta[0]) + (float(theta[1]) / self.half_span) * self._offset

    def _dense(self, rows, cols, values) -> np.ndarray:
        m, n = self.bins.size, self.centres.size
        return np.bincount(rows * n + cols, values, minlength=m * n).reshape(m, n)

    def loss(self, theta, c, *, derivatives: bool = False):
        """``F = L(theta, c) + c' P c`` (cubic basis). With ``derivatives`` also ``(gradient, JJ, JK)``: the
        gradient of ``F`` in ``(theta, c)`` (2 + p,), and the Gauss-Newton blocks ``J_theta' J_theta`` (2, 2) and
        ``J_theta' J_c`` (2, p) (the knots' block ``J_c' J_c`` is step 3's normal matrix, :meth:`normal_matrix`)."""
        self.n_evaluations += 1
        p = self.p
        centres = self.centres_at(theta)
        if self.backend == "rust":
            from . import _core

            return _core.mapping_loss(self.bins, centres, self._lever, np.asarray(c, dtype=float), self.Z, self.C,
                                      self.yy, self.penalty, derivatives)
        x = self.bins[:, None] - centres[None, :]
        rows, cols = np.nonzero(np.abs(x) < p)
        signed = x[rows, cols]
        d = np.abs(signed)
        k0 = np.floor(d).astype(np.intp)
        frac = d - k0
        knots = np.abs(k0[:, None] + np.arange(-1, 3)[None, :])  # even extension: c_-1 = c_1
        c = np.asarray(c, dtype=float)
        cext = np.concatenate([c, np.zeros(3)])  # knots p, p + 1 are zeros
        ck = cext[knots]
        W = _catmull_rom(frac)
        G = self._dense(rows, cols, np.einsum("ek,ek->e", W, ck))
        GZ = G @ self.Z
        F = float(self.yy - 2.0 * np.sum(G * self.C) + np.sum(GZ * G) + c @ self.penalty @ c)
        if not derivatives:
            return F
        # d G_ij / d centre_j = -sign(i - centre_j) * b'(|i - centre_j|)
        slope = -np.sign(signed) * np.einsum("ek,ek->e", _catmull_rom_slope(frac), ck)
        dG = [self._dense(rows, cols, slope), self._dense(rows, cols, slope * self._lever[cols])]
        resid = self.C - GZ  # d L / d G = -2 (C - G Z)
        inside = knots < p
        flat_knots = knots[inside]

        def to_knots(X: np.ndarray) -> np.ndarray:
            """``<E_k, X>`` for every knot k (``X`` of shape (m, n))."""
            return np.bincount(flat_knots, (W * X[rows, cols][:, None])[inside], minlength=p)

        grad_c = -2.0 * to_knots(resid) + 2.0 * self.penalty @ c
        grad = np.concatenate([[-2.0 * np.sum(dGa * resid) for dGa in dG], grad_c])
        dGZ = [dGa @ self.Z for dGa in dG]
        JJ = np.array([[np.sum(dGZ[i] * dG[j]) for j in range(2)] for i in range(2)])
        JK = np.stack([to_knots(X) for X in dGZ])
        return F, grad, 0.5 * (JJ + JJ.T), JK

    def normal_matrix(self, theta) -> np.ndarray:
        """Step 3's regularised normal matrix ``M + P`` at the mapping ``theta`` (the core's linear basis: it
        stands in for the cubic one in the Gauss-Newton steps and the standard errors, where only curvature is
        needed)."""
        return self._step3(theta)[0]

    def _step3(self, theta) -> tuple:
        from . import _core

        if self.backend == "rust":  # from Z and C: sum_i E_i' Z E_i + P and <E_k, C>
            return _core.mapping_normal(self._y.shape[1], self._used.astype(np.int64), self.centres_at(theta),
                                        self.p, self.Z, self.C, self.penalty)
        basis = _core.Basis(self._y.shape[1], self.centres_at(theta), self.p)
        win = _core.Window(self._y, self._u, basis, self.delay, self.a.size, self.b.size - 1, self._valid_bins,
                           self._scans)
        M, r, _ = win.step3(self.a, self.b)
        return np.asarray(M) + self.penalty, np.asarray(r)

    def knots(self, theta) -> np.ndarray:
        """The regularised step-3 knots at the mapping ``theta`` (the core's linear basis)."""
        M, r = self._step3(theta)
        try:
            return np.linalg.solve(M, r)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(M, r, rcond=None)[0]


# -- the search -----------------------------------------------------------------------------------------------------


def _joint_gauss_newton(problem: AlignmentProblem, theta, c, lo, hi, n_steps: int, tol: float = 1e-4) -> tuple:
    """Levenberg-Marquardt on ``F(theta, c)`` jointly in the mapping and the knots, ``theta`` within
    ``[lo, hi]``: ``(theta, c, F, JJ, JK, MP)`` at the end (``MP`` the knots' block, refreshed when the mapping
    has moved by more than a tenth of a bin since it was formed)."""
    p = c.size
    F, g, JJ, JK = problem.loss(theta, c, derivatives=True)
    MP, theta_M = problem.normal_matrix(theta), theta.copy()
    lam = 1e-3
    for _ in range(n_steps):
        H = np.block([[JJ, JK], [JK.T, MP]])
        scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
        Hs = H / scale[:, None] / scale[None, :]
        try:
            step = -np.linalg.solve(Hs + lam * np.eye(p + 2), 0.5 * g / scale) / scale
        except np.linalg.LinAlgError:
            break
        cand_theta = np.clip(theta + step[:2], lo, hi)
        cand_c = c + step[2:]
        # The derivatives at once: most steps are accepted, and they cost a third more than the criterion alone.
        Fc, gc, JJc, JKc = problem.loss(cand_theta, cand_c, derivatives=True)
        if Fc < F:
            moved = float(np.max(np.abs(cand_theta - theta)))
            theta, c = cand_theta, cand_c
            F, g, JJ, JK = Fc, gc, JJc, JKc
            if float(np.max(np.abs(theta - theta_M))) > 0.1:
                MP, theta_M = problem.normal_matrix(theta), theta.copy()
            lam = max(lam * 0.3, 1e-9)
            if moved < tol:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    if float(np.max(np.abs(theta - theta_M))) > 0.0:
        MP = problem.normal_matrix(theta)
    return theta, c, F, JJ, JK, MP


def estimate_alignment(problem: AlignmentProblem, c0, *, s2: float, max_shift: float, max_edge_shift: float,
                       inflation: float = 1.0, grid_step: float = 1.0, n_steps: int = 12) -> AlignmentEstimate:
    """The rule of the module docstring.

    Parameters
    ----------
    problem : AlignmentProblem
    c0 : ndarray of shape (p,)
        The knots of the identification at the nominal mapping (the start).
    s2 : float
        Noise variance per row (the window's ``s2``, in its normalised units).
    max_shift, max_edge_shift : float
        Search range in bins: ``|delta0| <= max_shift``, ``|delta1| * half_span <= max_edge_shift``.
    inflation : float
        Variance factor of the standard errors for rows correlated across bins (>= 1).
    grid_step : float
        Spacing of the grid of shifts that picks the start, in bins.
    n_steps : int
        Most joint Gauss-Newton steps.

    Returns
    -------
    AlignmentEstimate
    """
    max_shift = check_positive(max_shift, "max_shift")
    max_edge_shift = check_positive(max_edge_shift, "max_edge_shift")
    if not (np.isfinite(s2) and s2 > 0):
        raise ParameterError(f"s2 must be a positive noise variance, got {s2!r}")
    hs = problem.half_span
    lo, hi = np.array([-max_shift, -max_edge_shift]), np.array([max_shift, max_edge_shift])
    c0 = np.asarray(c0, dtype=float)
    F0 = problem.loss(np.zeros(2), c0)
    # The start: the best of a grid of shifts at the nominal knots (F is not convex in the shift beyond about
    # half the response's width, a local search from 0 may stop in a side valley).
    shifts = np.linspace(-max_shift, max_shift, 2 * int(np.ceil(max_shift / grid_step)) + 1)
    grid = [problem.loss(np.array([sh, 0.0]), c0) if sh != 0 else F0 for sh in shifts]
    theta0 = np.array([shifts[int(np.argmin(grid))], 0.0])
    theta, c, F, JJ, JK, MP = _joint_gauss_newton(problem, theta0, c0, lo, hi, n_steps)
    # Curvature of the criterion profiled over the knots: the Schur complement of the knots' block.
    try:
        prof = JJ - JK @ np.linalg.solve(MP, JK.T)
    except np.linalg.LinAlgError:
        prof = np.full((2, 2), np.nan)
    cov_theta = np.full((2, 2), np.nan)
    if np.all(np.isfinite(prof)) and np.linalg.eigvalsh(0.5 * (prof + prof.T))[0] > 0:
        cov_theta = s2 * float(inflation) * np.linalg.inv(0.5 * (prof + prof.T))
    D = np.diag([1.0, 1.0 / hs])  # (delta0, edge shift) -> (delta0, delta1)
    cov = D @ cov_theta @ D
    var = np.diag(cov)
    se = np.sqrt(np.where(var > 0, var, np.nan))
    at_bound = bool(np.any(np.isclose(theta, lo) | np.isclose(theta, hi)))
    return AlignmentEstimate(
        delta0=float(theta[0]), delta1=float(theta[1] / hs), delta0_se=float(se[0]), delta1_se=float(se[1]),
        edge_shift=float(theta[1]), covariance=cov, c_als=c, c=c, improvement=float((F0 - F) / s2),
        n_evaluations=problem.n_evaluations, at_bound=at_bound,
    )


# -- the monitor's fourth part ----------------------------------------------------------------------------------------

#: The alignment feature vectors :class:`AlignmentFeatures` can build.
ALIGNMENT_KINDS = ("mapping", "shift")


@register_part
class AlignmentFeatures(FeatureMap):
    """The alignment part's feature vector: the window's mapping error (:func:`estimate_alignment`).

    ``"mapping"`` (default): ``[delta0, delta1 * half_span]``, the shift and the shift the stretch gives at the
    outermost actuators, both in bins (so the detector's standardisation treats them alike); ``"shift"``:
    ``[delta0]`` alone. The identifier estimates the mapping for this part (``needs``); a window without that
    estimate gives NaN.

    Parameters
    ----------
    kind : {"mapping", "shift"}
    """

    name = "alignment"
    needs = ("alignment",)
    _PARAMS = ("kind",)

    def __init__(self, kind="mapping"):
        self.kind = kind

    def check(self, nominal) -> None:
        if self.kind not in ALIGNMENT_KINDS:
            raise ParameterError(f"alignment features kind must be one of {ALIGNMENT_KINDS}, got {self.kind!r}")
        if np.asarray(nominal.centres).size < 2:
            raise ParameterError("the alignment part needs at least 2 actuators")

    def size(self, nominal) -> int:
        return 2 if self.kind == "mapping" else 1

    def __call__(self, est, nominal) -> np.ndarray:
        return self._in_bins(est.alignment, nominal)

    def standard_errors(self, est, nominal) -> np.ndarray:
        """The standard errors of ``delta0`` and of the edge shift, from ``alignment_se``."""
        return self._in_bins(est.alignment_se, nominal)

    def _in_bins(self, values, nominal) -> np.ndarray:
        centres = np.asarray(nominal.centres, dtype=float)
        half_span = max(0.5 * float(centres[-1] - centres[0]), 1e-12)
        d0, d1 = np.asarray(values, dtype=float)
        return np.array([d0, d1 * half_span]) if self.kind == "mapping" else np.array([d0])
