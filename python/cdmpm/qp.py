"""QP solvers for the CD-MPC's condensed problem: a banded interior point with a certified exact polish, and the
clarabel reference.

Problem: ``minimise x^T H x + 2 g^T x  subject to  lo <= A x <= hi`` with ``H`` symmetric positive definite
and fixed, ``A`` fixed and sparse, and ``g``, ``lo``, ``hi`` changing from solve to solve (one CD-MPC step each).
Rows are two-sided (``lo < hi``; infinite bounds allowed). :class:`BandedQP` solves it in three stages:

1. **Interior point** (Mehrotra predictor-corrector) on the rows stacked one-sided. Its Newton matrix
   ``2 H + A^T diag(w) A`` is banded in a suitable variable order (for the CD-MPC, actuator-major): ``H`` is, and
   so are the outer products of rows that touch nearby variables only (bounds, rate limits, bend limits). One
   banded Cholesky factorisation (LAPACK ``dpbtrf``, cost ``n * bandwidth^2``) per iteration; the few rows that
   span the whole profile (the average limits) enter by a Woodbury correction. It starts from the previous
   solve's solution and stops at ``mu = 1e-8``, where the active set is evident.
2. **Exact solve on that active set** (the polish): the rows on their bounds held as equalities, solved by the
   method of multipliers with one banded factorisation of ``2 H + rho A_W^T A_W`` (two or three solves), which
   copes with dependent rows; a guarded block exchange corrects a wrong guess.
3. **Fallback**: the augmented Lagrangian ``x^T H x + 2 g^T x + (rho/2) sum dist(a_i x + y_i/rho, [lo_i, hi_i])^2``
   minimised by semismooth Newton steps with an exact line search (``phi'`` is piecewise linear and increasing,
   so its root follows from the sorted breakpoints) and the multiplier update ``y = rho (z - clip(z, lo, hi))``:
   globally convergent, slower, rarely needed.

No dense ``n x n`` or ``r x r`` matrix is formed per solve.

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
from scipy.linalg.blas import dsbmv as _dsbmv
from scipy.linalg.lapack import dpbtrf as _dpbtrf
from scipy.linalg.lapack import dpbtrs as _dpbtrs

from . import _core
from ._threads import single_threaded_blas

__all__ = ["BandedQP", "ClarabelQP", "QPResult"]

# Stationarity accepted in a certificate, relative to 1 + ||2 g||_inf: the polish solves with a matrix of condition
# up to ~1e8 (the penalty), so its rounding sits near 1e-10; 1e-9 bounds the move error by ~1e-8.
_STAT_TOL = 1e-9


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


@dataclass
class _IPMState:
    """The interior point's iterate (one-sided stacked rows, see :meth:`BandedQP._ipm_iterate`)."""

    x: np.ndarray
    Cx: np.ndarray
    v: np.ndarray  # [s; z]: slacks and multipliers in one array, so one step-length test covers both
    d: np.ndarray
    fin: np.ndarray
    masked: bool
    m: int
    gscale: float
    bscale: float

    @property
    def s(self) -> np.ndarray:
        return self.v[: self.d.size]

    @property
    def z(self) -> np.ndarray:
        return self.v[self.d.size :]


class _Direction:
    """The interior point's Newton direction for a complementarity target ``rc`` (predictor ``s z``, corrector
    ``s z + ds dz - sigma mu``), with the iteration's factor and residuals bound once. Returns ``(dx, A dx, dv)``
    with ``dv = [ds; dz]``."""

    def __init__(self, qp: BandedQP, fac, rd, rp, s, z, st: _IPMState) -> None:
        self.qp, self.fac, self.rd, self.rp, self.s, self.z, self.st = qp, fac, rd, rp, s, z, st
        self.zrp = z * rp

    def __call__(self, rc):
        qp, s, r, k = self.qp, self.s, self.qp.n_rows, self.s.size
        t = (self.zrp - rc) / s
        dx = qp._apply(self.fac, -self.rd - qp._AT.matvec(t[:r] - t[r:]))
        Adx = qp._A.matvec(dx)
        dv = np.empty(2 * k)
        ds, dz = dv[:k], dv[k:]
        np.negative(self.rp, out=ds)
        ds[:r] -= Adx
        ds[r:] += Adx
        np.multiply(self.z, ds, out=dz)
        dz += rc
        dz /= s
        np.negative(dz, out=dz)
        if self.st.masked:  # sides without a bound keep s = 1, z = 0
            ds[~self.st.fin] = 0.0
            dz[~self.st.fin] = 0.0
        return dx, Adx, dv


def _csr(M) -> _core.CsrMatrix:
    """The core's copy of a SciPy CSR matrix (``.matvec(x)``: its product with a vector)."""
    return _core.CsrMatrix(M.shape, np.asarray(M.indptr, dtype=np.int64), np.asarray(M.indices, dtype=np.int64),
                           np.asarray(M.data, dtype=float))


def _bandwidth(M) -> int:
    coo = sp.coo_matrix(M)
    return int(np.max(np.abs(coo.row - coo.col))) if coo.nnz else 0


class BandedQP:
    """Solver for ``min x^T H x + 2 g^T x`` s.t. ``lo <= A x <= hi`` with ``H`` and ``A`` fixed.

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
        the certificate too). Measured on issue 11's reproduction: 1e-4 narrows the band from 79 to 56 at the
        same iteration count; 1e-3 gives 52; 3e-3 gives 40 and twice the iterations. 0 keeps the full band.

    Notes
    -----
    Rows whose variables lie further apart (in ``order``) than the bandwidth of ``H`` are "dense": they are kept
    out of the banded factor and enter each Newton step through a Woodbury correction of their number.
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
        ipm_band_tol: float = 1e-4,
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
        # Everything below lives in the permuted variable order.
        P = (2.0 * Hs[order][:, order]).tocsr()
        P = (0.5 * (P + P.T)).tocsr()
        self._P = P
        A = A[:, order].tocsr()
        # The iterations' products with A and A^T (some 70 a QP) go through the core's CSR matrix: the same sums
        # in the same order as SciPy's, without its dispatch (0.4 ms of a 4.5 ms QP at paper size, docs/mpc.md).
        self._A, self._AT = _csr(A), _csr(A.T.tocsr())
        bw = _bandwidth(P)
        # Rows spanning more than the band go to the Woodbury correction.
        coo = A.tocoo()
        lo_col = np.full(self.n_rows, n, dtype=np.intp)
        hi_col = np.full(self.n_rows, -1, dtype=np.intp)
        np.minimum.at(lo_col, coo.row, coo.col)
        np.maximum.at(hi_col, coo.row, coo.col)
        dense = (hi_col - lo_col) > bw
        self._dense_rows = np.flatnonzero(dense)
        self._Ad = A[self._dense_rows].toarray()  # (p, n)
        self._dense_sq = np.sum(self._Ad**2, axis=1)
        self.bandwidth = bw
        # LAPACK's banded upper storage ab[bw + i - j, j] = P[i, j] (i <= j), column-major and flat (so the
        # factorisation reads it without a copy), and for every local row the positions and values of its outer
        # product a_i a_i^T in that storage.
        Pc = sp.triu(P).tocoo()
        self._ab0 = np.zeros((bw + 1) * n)
        self._ab0[Pc.col * (bw + 1) + bw + Pc.row - Pc.col] = Pc.data
        self._abP = self._ab0.reshape(n, bw + 1).T  # a read-only Fortran view for the banded products P x
        local = np.flatnonzero(~dense)
        Al = A[local].tocsr()
        ent_row, ent_pos, ent_val = [], [], []
        for k in range(Al.shape[0]):
            cols = Al.indices[Al.indptr[k] : Al.indptr[k + 1]]
            vals = Al.data[Al.indptr[k] : Al.indptr[k + 1]]
            ii, jj = np.meshgrid(np.arange(cols.size), np.arange(cols.size), indexing="ij")
            up = cols[ii] <= cols[jj]
            ci, cj = cols[ii][up], cols[jj][up]
            ent_row.append(np.full(ci.size, local[k]))
            ent_pos.append(np.stack([ci, cj]))
            ent_val.append(vals[ii][up] * vals[jj][up])
        self._ent_row = np.concatenate(ent_row) if ent_row else np.zeros(0, dtype=np.intp)
        ent_ij = np.concatenate(ent_pos, axis=1) if ent_pos else np.zeros((2, 0), dtype=np.intp)
        self._ent_pos = ent_ij[1] * (bw + 1) + bw + ent_ij[0] - ent_ij[1]
        self._ent_val = np.concatenate(ent_val) if ent_val else np.zeros(0)
        # The interior point's Newton matrices may use a narrower band: entries of P far from the diagonal are
        # tiny (G^T G decays with the actuator distance), and an interior point only needs its directions to a
        # small relative error (its residuals use the exact P). The polish and the certificate use the full band.
        a_ij = np.abs(Pc.data) / np.sqrt(P.diagonal()[Pc.row] * P.diagonal()[Pc.col])
        far = Pc.row - Pc.col
        span = int(np.max(np.abs(far[a_ij > ipm_band_tol]), initial=0))
        local_span = int(np.max(np.abs(ent_ij[0] - ent_ij[1]), initial=0))
        bi = max(span, local_span)
        self._bw_ipm = bi
        keep = np.abs(far) <= bi
        self._ab0_ipm = np.zeros((bi + 1) * n)
        self._ab0_ipm[Pc.col[keep] * (bi + 1) + bi + Pc.row[keep] - Pc.col[keep]] = Pc.data[keep]
        self._ent_pos_ipm = ent_ij[1] * (bi + 1) + bi + ent_ij[0] - ent_ij[1]
        diagP = float(P.diagonal().mean())
        self._diagP = diagP
        row_sq = float(np.asarray(A.multiply(A).sum(axis=1)).mean()) if self.n_rows else 1.0
        # The polish's penalty: large against the Hessian, so its multiplier iteration contracts by ~1e-6 a step.
        self.rho = 1e6 * diagP / max(row_sq, 1e-300)
        self._wcap = 1e14 * diagP / max(row_sq, 1e-300)
        self.feas_tol = float(feas_tol)
        self.ipm_tol = float(ipm_tol)
        self.ipm_drop = 1e-3  # see _factor: 98 % of the reproduction's factorisations then skip the Woodbury term
        self.max_ipm = int(max_ipm)
        self.max_polish = int(max_polish)
        self.max_newton = int(max_newton)

    # -- linear algebra -------------------------------------------------------------------------------------------

    def _Px(self, x: np.ndarray) -> np.ndarray:
        """``P x`` by the symmetric banded BLAS product (faster than the sparse product at these sizes)."""
        return _dsbmv(self.bandwidth, 1.0, self._abP, x, lower=0)

    def _factor(self, weight: np.ndarray, drop: float = 0.0, ipm: bool = False):
        """Factor ``P + A^T diag(weight) A`` (weight >= 0 per row): banded Cholesky plus a Woodbury term.

        ``drop > 0`` leaves out dense rows whose term ``weight ||a||^2`` is below ``drop`` times the mean diagonal
        of ``P`` (the interior point's inactive average rows: an error of that relative size in a Newton
        direction, whose residuals are computed exactly, and 0.1 ms saved per factorisation). Raises
        ``numpy.linalg.LinAlgError`` when the banded matrix is numerically not positive definite.
        """
        n = self.n
        bw, ab0, pos = (self._bw_ipm, self._ab0_ipm, self._ent_pos_ipm) if ipm else (
            self.bandwidth, self._ab0, self._ent_pos)
        ab = ab0 + np.bincount(pos, weights=self._ent_val * weight[self._ent_row], minlength=(bw + 1) * n)
        cb, info = _dpbtrf(ab.reshape(n, bw + 1).T, lower=0, overwrite_ab=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded Newton matrix not positive definite (info {info})")
        wd = weight[self._dense_rows]
        on = wd * self._dense_sq > drop * self._diagP
        if not on.any():
            return cb, None
        U = np.asfortranarray(self._Ad[on].T * np.sqrt(wd[on]))  # (n, p)
        BiU, _ = _dpbtrs(cb, U, lower=0)
        # (I + U^T B^-1 U) is p x p with p <= the number of dense rows (the control horizon for the CD-MPC).
        cap_inv = np.linalg.inv(np.eye(U.shape[1]) + U.T @ BiU)
        return cb, (U, BiU, cap_inv)

    def _apply(self, fac, r: np.ndarray) -> np.ndarray:
        """``(P + A^T diag(weight) A)^-1 r`` from :meth:`_factor`'s result."""
        cb, wood = fac
        x, _ = _dpbtrs(cb, r, lower=0)
        if wood is not None:
            U, BiU, cap_inv = wood
            x = x - BiU @ (cap_inv @ (U.T @ x))
        return x

    # -- the solve ------------------------------------------------------------------------------------------------

    @single_threaded_blas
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
        q = 2.0 * np.asarray(g, dtype=float)[o]
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        if lo.shape != (self.n_rows,) or hi.shape != (self.n_rows,):
            raise ValueError(f"lo and hi must have shape ({self.n_rows},), got {lo.shape} and {hi.shape}")
        if np.any(~(lo < hi)):
            raise ValueError("every row needs lo < hi")
        st = self._ipm_start(q, lo, hi, None if warm is None else (warm.x[o], warm.y))
        n_ipm = self._ipm_iterate(st, q, self.ipm_tol, self.max_ipm)
        x0, y0, side = self._ipm_guess(st)
        x, y, certified, n_polish = self._polish(q, lo, hi, x0, y0, side)
        n_newton = 0
        if not certified:
            # From the interior point (not the polish's last set, which may be far off), the globally convergent
            # augmented Lagrangian finishes the job. (Continuing the interior point further was tried: at
            # mu < 1e-10 its Newton matrices are too ill-conditioned to make progress.)
            x, y, certified, n_newton = self._augmented_lagrangian(q, lo, hi, x0, y0)
        Ax = self._A.matvec(x)
        viol, stat, comp = self._kkt(x, y, q, Ax, lo, hi)
        xo = np.empty(self.n)
        xo[o] = x
        return QPResult(
            x=xo,
            y=y,
            certified=certified,
            status="optimal" if certified else "not certified",
            ipm_iterations=n_ipm,
            polish_factorisations=n_polish,
            newton_steps=n_newton,
            max_violation=viol,
            stationarity=stat,
            complementarity=comp,
        )

    def _certified(self, x, y, q, Ax, lo, hi) -> bool:
        viol, stat, comp = self._kkt(x, y, q, Ax, lo, hi)
        return viol <= self.feas_tol and stat <= _STAT_TOL and comp <= self.feas_tol

    def _kkt(self, x, y, q, Ax, lo, hi) -> tuple[float, float, float]:
        """(max violation, relative stationarity, complementarity gap) of ``(x, y)``; the signs of ``y`` are
        those of the sides by construction (checked here too: a wrong sign counts as an infinite gap)."""
        viol = float(np.max(np.maximum(Ax - hi, lo - Ax))) if self.n_rows else -np.inf
        gscale = 1.0 + float(np.max(np.abs(q)))
        stat = float(np.max(np.abs(self._Px(x) + q + self._AT.matvec(y)))) / gscale
        with np.errstate(invalid="ignore"):
            gap_hi = np.where(y > 0, np.abs(hi - Ax), 0.0)
            gap_lo = np.where(y < 0, np.abs(Ax - lo), 0.0)
        comp = float(max(gap_hi.max(initial=0.0), gap_lo.max(initial=0.0)))
        return viol, stat, comp

    # -- stage 1: interior point ----------------------------------------------------------------------------------

    def _ipm_start(self, q, lo, hi, warm=None) -> _IPMState:
        """The interior point's start: cold, ``x = 0`` with unit slacks and multipliers (slacks at least the
        bound); warm, ``(x, y)`` of a similar QP with slacks and multipliers at least ``0.1``."""
        r = self.n_rows
        fin = np.concatenate([np.isfinite(hi), np.isfinite(lo)])
        d = np.where(fin, np.concatenate([hi, -lo]), 0.0)
        if warm is None:
            x = np.zeros(self.n)
            Cx = np.zeros(2 * r)
            s = np.where(fin, np.maximum(d, 1.0), 1.0)
            z = fin.astype(float)
        else:
            x = np.array(warm[0], dtype=float)
            Ax = self._A.matvec(x)
            Cx = np.concatenate([Ax, -Ax])
            s = np.where(fin, np.maximum(d - Cx, 0.1), 1.0)
            z = np.where(fin, np.maximum(np.concatenate([warm[1], -warm[1]]), 0.0) + 0.1, 0.0)
        return _IPMState(
            x=x,
            Cx=Cx,
            v=np.concatenate([s, z]),
            d=d,
            fin=fin,
            masked=not fin.all(),
            m=max(int(fin.sum()), 1),
            gscale=1.0 + float(np.max(np.abs(q))),
            bscale=1.0 + float(np.max(np.abs(d), initial=0.0)),
        )

    def _ipm_iterate(self, st: _IPMState, q, tol: float, budget: int) -> int:
        """Mehrotra predictor-corrector iterations on ``st`` (in place) until ``mu`` and the residuals are below
        ``tol`` (relative); returns the iterations taken.

        The two sides of every row are stacked as one-sided rows ``C x <= d`` with ``C = [A; -A]``,
        ``d = [hi; -lo]``, slacks ``s`` and multipliers ``z``; sides with an infinite bound carry ``s = 1, z = 0``
        and are masked out. Each iteration factors ``P + C^T diag(z/s) C = P + A^T diag(z_hi/s_hi + z_lo/s_lo) A``
        once and solves with it twice.
        """
        AT = self._AT
        r = self.n_rows
        x, Cx, v, d, fin, masked, m = st.x, st.Cx, st.v, st.d, st.fin, st.masked, st.m
        s, z = st.s, st.z  # views into v
        k = s.size
        fin2 = np.concatenate([fin, fin]) if masked else fin
        taken = 0
        while taken < budget:
            rd = self._Px(x) + q + AT.matvec(z[:r] - z[r:])
            rp = Cx + s - d
            if masked:
                rp[~fin] = 0.0
            mu = float(s @ z) / m
            if (
                mu <= tol
                and np.max(np.abs(rd)) <= tol * st.gscale
                and np.max(np.abs(rp), initial=0.0) <= tol * st.bscale
            ):
                break
            ws = z / s
            try:
                # Weights of rows at their bounds grow like 1/mu; the cap only guards the factorisation.
                fac = self._factor(np.minimum(ws[:r] + ws[r:], self._wcap), drop=self.ipm_drop, ipm=True)
            except np.linalg.LinAlgError:
                break
            taken += 1
            sz = s * z
            direction = _Direction(self, fac, rd, rp, s, z, st)
            dx, Adx, dv = direction(sz)
            alpha = _max_step(v, dv) if not masked else _max_step(v[fin2], dv[fin2])
            ds, dz = dv[:k], dv[k:]
            mu_aff = float((s + alpha * ds) @ (z + alpha * dz)) / m
            sigma = (mu_aff / mu) ** 3
            dx, Adx, dv = direction(sz + ds * dz - sigma * mu)
            alpha = _max_step(v, dv) if not masked else _max_step(v[fin2], dv[fin2])
            alpha = min(1.0, 0.995 * alpha)
            x += alpha * dx
            Cx[:r] += alpha * Adx
            Cx[r:] = -Cx[:r]
            v += alpha * dv
        return taken

    def _ipm_guess(self, st: _IPMState):
        """``(x, y, side)`` of the interior point: ``y = z_hi - z_lo``, ``side`` (+1 / -1 / 0 per row) the bound
        whose slack is below its multiplier (the active set's guess)."""
        r = self.n_rows
        side = np.zeros(r, dtype=np.int8)
        near = st.s < st.z
        side[near[:r]] = 1
        side[near[r:]] = -1
        return st.x.copy(), st.z[:r] - st.z[r:], side

    # -- stage 2: the exact solve on the identified active set ------------------------------------------------------

    def _polish(self, q, lo, hi, x, y, side):
        """Solve with the rows ``side != 0`` held at their bounds, and certify.

        The equality-constrained QP is solved by the method of multipliers with one banded factorisation of
        ``P + rho A_W^T A_W``: ``x = argmin f + y^T (A_W x - t) + rho/2 ||A_W x - t||^2``, ``y += rho (A_W x - t)``,
        which converges (at ``1 / (1 + rho mu)`` per step) even when ``A_W`` has dependent rows, to a
        multiplier near the interior-point one. Up to ``max_polish`` sets are tried (see the block exchange
        below); returns ``(x, y, certified, factorisations)``.
        """
        A, AT, rho = self._A, self._AT, self.rho
        y = np.where(side > 0, np.maximum(y, 0.0), np.where(side < 0, np.minimum(y, 0.0), 0.0))
        n_fac = 0
        worst = self.n_rows + 1
        for _ in range(self.max_polish):
            act = side != 0
            t = np.where(side > 0, hi, np.where(side < 0, lo, 0.0))
            weight = np.where(act, rho, 0.0)
            try:
                fac = self._factor(weight)
            except np.linalg.LinAlgError:
                break
            n_fac += 1
            tscale = 1e-14 * (1.0 + float(np.max(np.abs(t), initial=0.0)))
            for _ in range(30):
                x = self._apply(fac, -q - AT.matvec(y - weight * t))
                Ax = A.matvec(x)
                r = np.where(act, Ax - t, 0.0)
                y = y + weight * r
                if float(np.max(np.abs(r))) <= tscale:
                    break
            # Multipliers of dependent rows may come out with a tiny wrong sign: clipped, the certificate below
            # (stationarity with the clipped y) decides whether that was harmless.
            wrong = side * y < 0
            yc = np.where(wrong, 0.0, y)
            if self._certified(x, yc, q, Ax, lo, hi):
                return x, yc, True, n_fac
            # Block exchange (rows with wrong-sign multipliers leave, violated rows enter), kept only while it
            # reduces the number of offending rows: such exchanges can cycle or run away on degenerate sets.
            over = Ax - hi > self.feas_tol
            under = lo - Ax > self.feas_tol
            offending = int(wrong.sum() + over.sum() + under.sum())
            if offending >= worst:
                break
            worst = offending
            side = side.copy()
            side[wrong] = 0
            side[over] = 1
            side[under] = -1
            y = np.where(side == 0, 0.0, yc)
        return x, y, False, n_fac

    # -- stage 3 (fallback): augmented Lagrangian with semismooth Newton steps ------------------------------------

    def _augmented_lagrangian(self, q, lo, hi, x, y):
        """The globally convergent fallback: minimise the augmented Lagrangian by Newton steps, update ``y``."""
        rho = self.rho
        A, AT = self._A, self._AT
        gscale = 1.0 + float(np.max(np.abs(q)))
        newton = 0
        Ax = A.matvec(x)
        while newton < self.max_newton:
            shift = y / rho
            while newton < self.max_newton:
                z = Ax + shift
                psi = np.maximum(z - hi, 0.0) + np.minimum(z - lo, 0.0)
                grad = self._Px(x) + q + rho * AT.matvec(psi)
                if float(np.max(np.abs(grad))) <= 1e-13 * gscale:
                    break
                out = psi != 0.0
                try:
                    d = -self._apply(self._factor(np.where(out, rho, 0.0)), grad)
                except np.linalg.LinAlgError:
                    return x, y, False, newton
                newton += 1
                w = A.matvec(d)
                if np.array_equal(_outside(z + w, lo, hi), out):
                    # The full step keeps the same rows outside: phi is the quadratic the step minimised on that
                    # piece, so x + d is its exact minimiser (and, phi being convex, the global one).
                    x = x + d
                    Ax = Ax + w
                    break
                tau = _line_search(float(d @ grad), float(d @ self._Px(d)), z, w, lo, hi, rho)
                x = x + tau * d
                Ax = Ax + tau * w
            z = Ax + shift
            y = rho * (np.maximum(z - hi, 0.0) + np.minimum(z - lo, 0.0))
            if self._certified(x, y, q, Ax, lo, hi):
                return x, y, True, newton
        return x, y, False, newton


def _outside(z, lo, hi) -> np.ndarray:
    return (z > hi) | (z < lo)


def _line_search(slope0: float, curv: float, z, w, lo, hi, rho: float) -> float:
    """Exact minimiser ``tau >= 0`` of ``phi(x + tau d)``, a piecewise quadratic along the Newton direction.

    ``phi'(tau) = slope0 + curv tau + rho sum_i w_i [psi_i(z_i + tau w_i) - psi_i(z_i)]`` with ``psi`` the
    distance-to-box residual: piecewise linear and nondecreasing, so the root is found by walking the sorted
    breakpoints (where a row crosses one of its bounds). ``slope0`` already contains ``rho w^T psi(z)``.
    """
    if slope0 >= 0.0:
        return 0.0
    moving = w != 0.0
    zm, wm, lm, hm = z[moving], w[moving], lo[moving], hi[moving]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (hm - zm) / wm
        t_lo = (lm - zm) / wm
    # Slope of phi' at tau = 0+: rows outside (or leaving) the box along w contribute rho w^2.
    out0 = (zm > hm) | ((zm == hm) & (wm > 0)) | (zm < lm) | ((zm == lm) & (wm < 0))
    slope = curv + rho * float(np.sum(wm[out0] ** 2))
    # Breakpoints: a row outside moving in becomes free at the bound it crosses; a free row becomes outside at
    # the bound it reaches; a row may cross both (from above hi to below lo): free at t_hi, outside at t_lo.
    bp_t, bp_d = [], []
    rw2 = rho * wm**2
    up = wm > 0
    # moving up: crosses lo at t_lo (enters the box) and hi at t_hi (leaves it).
    for sel, t_in, t_out in ((up, t_lo, t_hi), (~up, t_hi, t_lo)):
        tin, tout, r2 = t_in[sel], t_out[sel], rw2[sel]
        m_in = tin > 0
        bp_t.append(tin[m_in])
        bp_d.append(-r2[m_in])
        m_out = tout > 0
        bp_t.append(tout[m_out])
        bp_d.append(r2[m_out])
    t = np.concatenate(bp_t)
    dl = np.concatenate(bp_d)
    fin = np.isfinite(t)
    t, dl = t[fin], dl[fin]
    order = np.argsort(t, kind="stable")
    t, dl = t[order], dl[order]
    # phi' at each breakpoint: phi'(t_k) = slope0 + sum over segments of slope * length.
    seg_start = np.concatenate([[0.0], t])
    slopes = slope + np.concatenate([[0.0], np.cumsum(dl)])
    lengths = np.diff(seg_start)
    dphi = slope0 + np.concatenate([[0.0], np.cumsum(slopes[:-1] * lengths)])  # phi' at seg_start
    # The root lies in the first segment whose end has phi' >= 0 (the last segment is unbounded).
    ends = np.append(dphi[1:], np.inf)
    k = int(np.argmax(ends >= 0.0))
    s = max(float(slopes[k]), 1e-300)
    return float(seg_start[k] - dphi[k] / s)


def _max_step(v: np.ndarray, dv: np.ndarray) -> float:
    """Largest ``alpha <= 1`` keeping ``v + alpha dv >= 0`` (v > 0)."""
    # 1 / max(-dv / v) without masks: the largest step is 1 / t for t > 1, else the full step.
    t = float(np.max(-dv / v))
    return 1.0 if t <= 1.0 else 1.0 / t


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
