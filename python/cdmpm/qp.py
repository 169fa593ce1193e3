"""QP solvers for the CD-MPC's condensed problem: a banded interior point with a certified exact polish, and the
clarabel reference.

Problem: ``minimise x^T H x + 2 g^T x  subject to  lo <= A x <= hi`` with ``H`` symmetric positive definite
and fixed, ``A`` fixed and sparse, and ``g``, ``lo``, ``hi`` changing from solve to solve (one CD-MPC step each).
Rows are two-sided (``lo < hi``; infinite bounds allowed). :class:`BandedQP` solves it in three stages:

1. **Interior point** (Mehrotra predictor-corrector) on the rows stacked one-sided. Its Newton matrix
   ``2 H + A^T diag(w) A`` is banded in a suitable variable order (for the CD-MPC, actuator-major): ``H`` is, and
   so are the outer products of rows that touch nearby variables only (bounds, rate limits, bend limits). One
   banded Cholesky factorisation (cost ``n * bandwidth^2 / 2``) per iteration; the few rows that
   span the whole profile (the average limits) enter by a Woodbury correction. It starts from the previous
   solve's solution and stops at ``mu = 1e-8``, where the active set is evident.
2. **Exact solve on that active set** (the polish): the rows on their bounds held as equalities, solved by the
   method of multipliers with one banded factorisation of ``2 H + rho A_W^T A_W`` (two or three solves), which
   copes with dependent rows; a guarded block exchange corrects a wrong guess.
3. **Fallback**: the augmented Lagrangian ``x^T H x + 2 g^T x + (rho/2) sum dist(a_i x + y_i/rho, [lo_i, hi_i])^2``
   minimised by semismooth Newton steps with an exact line search (``phi'`` is piecewise linear and increasing,
   so its root follows from the sorted breakpoints) and the multiplier update ``y = rho (z - clip(z, lo, hi))``:
   globally convergent and slower; it finishes 4 % of issue 11's reproduction's steps, started first from the
   polish's best feasible point.

No dense ``n x n`` or ``r x r`` matrix is formed per solve. The three stages run in the numerical core
(``rust/core/src/qp.rs``, ``banded.rs``, ``augmented.rs``): one call a solve, where the same algorithm in NumPy
made some 40 small calls an interior-point iteration.

Why it is exact. A solve returns ``certified=True`` only when the returned point and multipliers satisfy the KKT
conditions of the QP, checked on those values with the exact ``H``: stationarity
``||2 H x + 2 g + A^T y||_inf <= 1e-9 (1 + ||2 g||_inf)``, every bound to ``feas_tol`` (1e-9), every multiplier of
the sign of its side (``y_i > 0`` only at an upper bound, ``< 0`` only at a lower bound) and complementarity (a
row with ``y_i != 0`` lies within ``feas_tol`` of its bound). Such a point is the minimiser of the QP with bounds
moved by at most ``feas_tol``; the problem being strictly convex, that is the unique optimum up to that
perturbation. Degenerate active sets (a bound and a rate limit on the same value; bend rows that imply each
other) need no special handling: the penalty keeps every Newton matrix positive definite whatever the rank of
``A_W``, and the multipliers converge to one of the many valid ones. Without a certificate within the budgets
(an infeasible problem, or a failure), ``certified`` is False and the caller falls back to :class:`ClarabelQP`.
See ``docs/mpc.md`` for the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from . import _core
from ._threads import single_threaded_blas

__all__ = ["BandedQP", "ClarabelQP", "QPResult"]

@dataclass
class QPResult:
    """What :meth:`BandedQP.solve` found.

    Attributes
    ----------
    x : ndarray of shape (n,)
        The certified minimiser, or the last iterate when ``certified`` is False.
    y : ndarray of shape (r,)
        Multipliers of the rows for the cost ``x^T H x + 2 g^T x`` (positive at an upper bound, negative at a
        lower bound, zero off the bounds).
    certified : bool
        True when ``(x, y)`` passed the KKT check (see the module docstring).
    status : str
        ``"optimal"`` or ``"not certified"``.
    ipm_iterations : int
        Interior-point iterations (stage 1).
    polish_factorisations : int
        Active sets tried by the polish (stage 2); 1 when the interior point identified the set.
    newton_steps : int
        Newton steps of the augmented-Lagrangian fallback (stage 3); 0 when the polish certified.
    max_violation : float
        Largest bound violation of ``x`` (<= 0 when feasible).
    stationarity : float
        ``||2 H x + 2 g + A^T y||_inf / (1 + ||2 g||_inf)``.
    complementarity : float
        Largest distance to its bound of a row with a nonzero multiplier.
    """

    x: np.ndarray
    y: np.ndarray
    certified: bool
    status: str
    ipm_iterations: int
    polish_factorisations: int
    newton_steps: int
    max_violation: float
    stationarity: float
    complementarity: float


def _csr(M) -> _core.CsrMatrix:
    """The core's copy of a SciPy CSR matrix."""
    M = sp.csr_matrix(M, dtype=float)
    return _core.CsrMatrix(M.shape, np.asarray(M.indptr, dtype=np.int64), np.asarray(M.indices, dtype=np.int64),
                           np.asarray(M.data, dtype=float))


class BandedQP:
    """Solver for ``min x^T H x + 2 g^T x`` s.t. ``lo <= A x <= hi`` with ``H`` and ``A`` fixed.

    The three stages run in the core (``cdmpm._core.BandedQP``, one call a solve, the GIL released); this class
    checks the input, orders the variables and keeps the budgets.

    Parameters
    ----------
    H : ndarray or sparse matrix of shape (n, n)
        Symmetric positive definite Hessian of the cost ``x^T H x + 2 g^T x``.
    A : sparse matrix or ndarray of shape (r, n)
        Constraint rows.
    order : array_like of int of shape (n,), optional
        A permutation of the variables under which ``H`` is banded (for the CD-MPC: actuator-major). Default:
        reverse Cuthill-McKee on the pattern of ``H``.
    feas_tol : float
        Largest bound violation (and complementarity gap) a certified solution may have, in units of ``A x``.
    ipm_tol : float
        Where the interior point stops and hands over to the polish (complementarity ``mu`` and relative
        residuals); the active set is then evident from the slacks and multipliers.
    max_ipm, max_polish, max_newton : int
        Budgets of the three stages; past them the result is ``certified=False``.
    ipm_band_tol : float
        The interior point's Newton matrices leave out entries of ``2 H`` below this fraction of the geometric mean
        of their diagonal entries, where that narrows the band (its residuals use the full ``H``; the polish and
        the certificate too). Measured on issue 11's reproduction (2,000 steps): 1e-4 narrows the band from 79 to
        56, 3e-4 to 52 with 2 % more iterations and 11 % fewer multiply-adds in all the factorisations; 2e-3 gives
        40 and almost twice the iterations. 0 keeps the full band.

    Attributes
    ----------
    bandwidth : int
        Bandwidth of ``H`` in ``order`` (of the polish's and the certificate's banded matrices).
    dense_rows : ndarray of int
        Rows whose variables lie further apart (in ``order``) than the bandwidth: they are kept out of the banded
        factor and enter each Newton step through a Woodbury correction of their number.
    """

    def __init__(
        self,
        H,
        A,
        *,
        order=None,
        feas_tol: float = 1e-9,
        ipm_tol: float = 1e-8,
        max_ipm: int = 50,
        max_polish: int = 5,
        max_newton: int = 60,
        ipm_band_tol: float = 3e-4,
    ) -> None:
        Hs = sp.csr_matrix(H, dtype=float)
        n = Hs.shape[0]
        if Hs.shape != (n, n):
            raise ValueError(f"H must be square, got {Hs.shape}")
        A = sp.csr_matrix(A, dtype=float)
        if A.shape[1] != n:
            raise ValueError(f"A has {A.shape[1]} columns, H is {n} x {n}")
        if order is None:
            from scipy.sparse.csgraph import reverse_cuthill_mckee

            order = reverse_cuthill_mckee(Hs, symmetric_mode=True)
        order = np.asarray(order, dtype=np.intp)
        if order.shape != (n,) or not np.array_equal(np.sort(order), np.arange(n)):
            raise ValueError("order must be a permutation of range(n)")
        self.n, self.n_rows = n, A.shape[0]
        self.order = order
        # The core works in the permuted order on P = 2 H (its cost is x^T P x / 2 + q^T x, q = 2 g).
        P = (2.0 * Hs[order][:, order]).tocsr()
        P = (0.5 * (P + P.T)).tocsr()
        P.sum_duplicates()
        A = A[:, order].tocsr()
        A.sum_duplicates()
        self._core = _core.BandedQP(_csr(P), _csr(A), ipm_band_tol=float(ipm_band_tol))
        self.bandwidth = int(self._core.bandwidth)
        self.dense_rows = np.asarray(self._core.dense_rows, dtype=np.intp)
        self.feas_tol = float(feas_tol)
        self.ipm_tol = float(ipm_tol)
        self.max_ipm = int(max_ipm)
        self.max_polish = int(max_polish)
        self.max_newton = int(max_newton)

    def solve(self, g, lo, hi, *, warm: QPResult | None = None) -> QPResult:
        """Minimise ``x^T H x + 2 g^T x`` subject to ``lo <= A x <= hi``.

        Parameters
        ----------
        g : ndarray of shape (n,)
        lo, hi : ndarray of shape (r,)
            Bounds (``-inf``/``inf`` for none), ``lo < hi``.
        warm : QPResult, optional
            The solution of a similar QP (the previous MPC step): the interior point starts from its ``x`` and
            ``y``, pushed ``0.1`` into the interior (measured: 12 instead of 13.5 iterations on issue 11's
            reproduction; interior points gain little more from a warm start).

        Returns
        -------
        QPResult
        """
        o = self.order
        g = np.asarray(g, dtype=float)
        if g.shape != (self.n,):
            raise ValueError(f"g must have shape ({self.n},), got {g.shape}")
        if not np.all(np.isfinite(g)):
            raise ValueError("g must be finite")
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        if lo.shape != (self.n_rows,) or hi.shape != (self.n_rows,):
            raise ValueError(f"lo and hi must have shape ({self.n_rows},), got {lo.shape} and {hi.shape}")
        if np.any(~(lo < hi)):
            raise ValueError("every row needs lo < hi")
        wx = wy = None
        if warm is not None:
            wx, wy = np.ascontiguousarray(warm.x[o]), np.asarray(warm.y, dtype=float)
        out = self._core.solve(np.ascontiguousarray(2.0 * g[o]), lo, hi, wx, wy, feas_tol=self.feas_tol,
                               ipm_tol=self.ipm_tol, max_ipm=self.max_ipm, max_polish=self.max_polish,
                               max_newton=self.max_newton)
        x = np.empty(self.n)
        x[o] = out["x"]
        certified = bool(out["certified"])
        return QPResult(
            x=x,
            y=out["y"],
            certified=certified,
            status="optimal" if certified else "not certified",
            ipm_iterations=int(out["ipm_iterations"]),
            polish_factorisations=int(out["polish_factorisations"]),
            newton_steps=int(out["newton_steps"]),
            max_violation=float(out["max_violation"]),
            stationarity=float(out["stationarity"]),
            complementarity=float(out["complementarity"]),
        )


class ClarabelQP:
    """The reference path: clarabel's interior point on the condensed dense problem, then an active-set polish.

    Solves ``min x^T H x + 2 g^T x`` s.t. ``C x <= d`` (one nonnegative cone). The problem is built once (no
    presolve, so ``q`` and ``d`` are updated in place); clarabel's point is then refined on its active set.

    Parameters
    ----------
    H : ndarray of shape (n, n)
        The Hessian (dense; clarabel gets its upper triangle as ``P = 2 H``).
    C : sparse matrix of shape (k, n)
        One-sided constraint rows.
    chol : tuple
        ``scipy.linalg.cho_factor(H, lower=False)``, for the polish.
    """

    def __init__(self, H: np.ndarray, C, chol) -> None:
        self.H = np.asarray(H, dtype=float)
        self.C = sp.csc_matrix(C, dtype=float)
        self._C_csr = self.C.tocsr()
        self._chol = chol
        self._HiCT: np.ndarray | None = None  # H^-1 C^T, built on the first polish (69 MB at 2000 x 300)
        n = self.H.shape[0]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        # No presolve, so the problem keeps its shape and clarabel accepts in-place updates of q and b.
        settings.presolve_enable = False
        # 1e-12: at 1e-10 clarabel's point (even polished) was up to 3e-5 off the optimum on issue 11's
        # reproduction (KKT residual 3e-5, cost 4e-9 above the certified optimum); at 1e-12 it agrees to 3e-9.
        settings.tol_gap_abs = 1e-12
        settings.tol_gap_rel = 1e-12
        settings.tol_feas = 1e-12
        settings.max_iter = 200
        self._settings = settings
        self._P = sp.triu(sp.csc_matrix(2.0 * self.H), format="csc")
        self._cones = [clarabel.NonnegativeConeT(self.C.shape[0])]
        self._solver = clarabel.DefaultSolver(self._P, np.zeros(n), self.C, np.zeros(self.C.shape[0]), self._cones,
                                              settings)
        self._can_update = bool(self._solver.is_data_update_allowed())

    @single_threaded_blas
    def solve(self, g: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, int, str]:
        """``(x, iterations, status)``; ``x`` polished when clarabel solved the problem."""
        q = 2.0 * np.asarray(g, dtype=float)
        if self._can_update:
            self._solver.update(q=q, b=d)
        else:  # pragma: no cover - only if a clarabel version refuses updates
            self._solver = clarabel.DefaultSolver(self._P, q, self.C, d, self._cones, self._settings)
        sol = self._solver.solve()
        status = str(sol.status)
        x = np.asarray(sol.x, dtype=float)
        if status in ("Solved", "AlmostSolved"):
            x = self._polish(x, np.asarray(sol.z, dtype=float), np.asarray(sol.s, dtype=float), g, d)
        return x, int(sol.iterations), status

    def _polish(self, x, z, s, g, d) -> np.ndarray:
        """Refine an interior-point solution on its active set (exact up to rounding).

        Clarabel stops at a relative gap, which on this QP's large objective leaves moves ~1e-5 off the optimum.
        With the active rows guessed from complementarity (``z > s``), the equality-constrained minimiser follows
        from the cached factor. It is kept when it is feasible and no worse than clarabel's point (it minimises
        over a set that holds the optimum); otherwise clarabel's point is kept.
        """
        act = np.flatnonzero(z > s)
        if act.size == 0:
            return x
        if self._HiCT is None:
            self._HiCT = scipy.linalg.cho_solve(self._chol, self.C.toarray().T, check_finite=False)
        Ca = self._C_csr[act]
        HiC = self._HiCT[:, act]
        K = (Ca @ HiC).T  # dense (k, k); the transpose keeps the sparse-times-dense product's layout
        x_u = scipy.linalg.cho_solve(self._chol, -g, check_finite=False)
        rhs = Ca @ x_u - d[act]
        lam = None
        try:
            lam = scipy.linalg.cho_solve(scipy.linalg.cho_factor(K, check_finite=False), rhs, check_finite=False)
        except np.linalg.LinAlgError:
            pass
        if lam is None or not np.all(np.isfinite(lam)) or np.linalg.norm(K @ lam - rhs) > 1e-9 * (
            1.0 + np.linalg.norm(rhs)
        ):
            # Degenerate active sets make K singular; least squares still gives the unique x.
            lam = scipy.linalg.lstsq(K, rhs, cond=1e-13, check_finite=False)[0]
        xp = x_u - HiC @ lam
        feasible = float(np.max(self._C_csr @ xp - d)) <= 1e-9
        H = self.H
        no_worse = xp @ H @ xp + 2.0 * g @ xp <= x @ H @ x + 2.0 * g @ x + 1e-12 * (1.0 + abs(g @ x))
        return xp if feasible and no_worse else x
