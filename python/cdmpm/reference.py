"""Plain NumPy implementation of the identification window: the oracle and the baseline for the Rust core.

It builds the stacked regressors explicitly and solves with ``numpy.linalg``; nothing here uses the structure
of the problem. :class:`NumpyWindow` has the same interface as ``cdmpm._core.Window`` so
:func:`cdmpm.identify` runs on either (``backend="numpy"`` or ``"rust"``), and tests compare the two.

Definitions (shared with the Rust core): with ``maxlag = max(na, delay + nb)``, a time ``t`` is usable when
scans ``t, t-1, ..., t-maxlag`` are all valid; the pooled rows are (usable t) x (valid bins).
"""

from __future__ import annotations

import numpy as np
from scipy import optimize, signal

__all__ = ["NumpyWindow", "usable_times", "solve_regularised", "fit_spatial", "lag_products", "cross_sums",
           "whitened_fit", "prepare_window"]


def usable_times(valid_scans: np.ndarray, maxlag: int) -> np.ndarray:
    """Times ``t`` whose scans ``t-maxlag .. t`` are all valid, ascending."""
    valid = np.asarray(valid_scans, dtype=bool)
    n = valid.size
    if n <= maxlag:
        return np.zeros(0, dtype=np.int64)
    # run[t] = number of consecutive valid scans ending at t
    ok = np.array([valid[t - maxlag : t + 1].all() for t in range(maxlag, n)], dtype=bool)
    return np.nonzero(ok)[0].astype(np.int64) + maxlag


def prepare_window(y, u, valid_bins, point: str, y_offset=None, u_offset=None, scale: bool = True) -> tuple:
    """The oracle of the core's ``prepare_window``: ``(y, u, bins, scans, y_scale, u_scale)`` in NumPy.

    Bins with a reading (within ``valid_bins``), scans complete in them and in ``u``; the operating point removed
    (``point``: ``"none"``, ``"window"`` for the window's means over its valid scans, ``"given"``); with ``scale``,
    both divided by the RMS of their valid part (the peak of the columns' extremes divided out first), a scale
    being None when no valid column varies.
    """
    y, u = np.array(y, dtype=float), np.array(u, dtype=float)
    nan_y = np.isnan(y)
    bins = ~nan_y.all(axis=0)
    if valid_bins is not None:
        bins &= np.asarray(valid_bins, dtype=bool)
    scans = ~(nan_y if bins.all() else nan_y[:, bins]).any(axis=1) & ~np.isnan(u).any(axis=1)
    if point == "given":
        y -= np.where(bins, y_offset, 0.0)
        u -= u_offset
    elif point == "window" and scans.any():
        y_mean = (y if scans.all() else y[scans]).mean(axis=0)
        y_mean[~bins] = 0.0
        y -= y_mean
        u -= (u if scans.all() else u[scans]).mean(axis=0)
    y_scale = u_scale = None
    if scale and scans.any():
        u_scale, y_scale = _rms_if_varies(u, scans, None), _rms_if_varies(y, scans, bins)
        if y_scale is not None and u_scale is not None:
            y /= y_scale
            u /= u_scale
    return y, u, bins, scans, y_scale, u_scale


def _rms_if_varies(x: np.ndarray, scans: np.ndarray, columns) -> float | None:
    rows = x if scans.all() else x[scans]
    rows = rows if columns is None or columns.all() else rows[:, columns]
    top, bottom = rows.max(axis=0), rows.min(axis=0)
    if not np.any(top > bottom):
        return None
    peak = float(max(np.max(np.abs(top)), np.max(np.abs(bottom))))  # divide first: squares near 1e308 overflow
    return peak * float(np.sqrt(np.mean(np.square(rows / peak))))


def lag_products(e: np.ndarray, v: np.ndarray, max_lag: int = 10) -> np.ndarray:
    """The oracle of the core's ``lag_products``: ``sum_i (sum_t e_i e_(i+s)) (sum_t v_i v_(i+s))``."""
    T, m = e.shape
    if T == 0 or m == 0:
        return np.zeros(0)
    return np.array([float(np.einsum("ti,ti->i", e[:, s:], e[:, :m - s]) @ np.einsum("ti,ti->i", v[:, s:],
                                                                                     v[:, :m - s]))
                     for s in range(0, min(max_lag, m - 1) + 1)])


def share_prefilter(y: np.ndarray, v: np.ndarray, h: float, f: float, delay: int, na: int, times: np.ndarray):
    """The oracle of the core's ``share_prefilter``: the AR(``na``) coefficients of ``y - h / (1 - f q^-1)
    v(t - delay)`` (NaN in ``y`` as 0), least squares pooled over the bins at the scans ``times``, from the scans'
    lagged dot products; None if ``na`` is 0, ``times`` is empty or the normal matrix is singular."""
    if na == 0 or times.size == 0:
        return None
    # (time along the last axis: the filter and the dot products then run over contiguous memory)
    r = np.nan_to_num(y).T.copy()
    r[:, delay:] -= signal.lfilter([h], [1.0, -f], v.T[:, :-delay], axis=-1)
    # (the response before the window is unknown: its transient f^t enters the first rows only)
    n = r.shape[1]
    lagged = np.zeros((na + 1, n))
    for lag in range(na + 1):
        lagged[lag, : n - lag] = np.einsum("it,it->t", r[:, : n - lag], r[:, lag:])  # (m n per lag)
    # S[l, k] = sum over the rows t of P_l(t - k): the normal matrix M[j, k] = S[k - j, k] (j <= k), the
    # right-hand side S[k, k].
    rows = np.zeros((n, na + 1))
    for k in range(na + 1):
        np.add.at(rows[:, k], times - k, 1.0)
    S = lagged @ rows
    jj, kk = np.meshgrid(np.arange(1, na + 1), np.arange(1, na + 1), indexing="ij")
    M = S[np.abs(kk - jj), np.maximum(jj, kk)]
    rhs = S[np.arange(1, na + 1), np.arange(1, na + 1)]
    try:
        a = -np.linalg.solve(M, rhs)
    except np.linalg.LinAlgError:
        return None
    return a if np.isfinite(a).all() else None


def cross_sums(e: np.ndarray, v: np.ndarray, max_shift: int) -> np.ndarray:
    """The oracle of the core's ``cross_sums``: ``sum e[t] v[t + k]`` for ``k = 1 .. max_shift``."""
    return np.array([float(np.sum(e[:-k] * v[k:])) if k < e.shape[0] else 0.0 for k in range(1, max_shift + 1)])


def whitened_fit(c: np.ndarray, W: np.ndarray, bin_width: float, start, lower, upper, max_iter: int = 100) -> tuple:
    """The oracle of the core's ``fit_spatial_whitened``: ``theta_S`` minimising ``|W (knots(theta_S) - c)|^2``
    within bounds from ``start`` (a ``SpatialParams``), by Levenberg-Marquardt with the analytic Jacobian and steps
    projected on the bounds. Returns ``(theta as an array, whitened cost)``."""
    from .uncertainty import knots_jacobian

    p = c.size
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    x = np.clip(start.as_array(), lower, upper)
    x[1] = max(x[1], 1e-12)

    def evaluate(x):
        b, J = knots_jacobian(x, bin_width, p)
        r = W @ (b - c)
        return r, W @ J, float(r @ r)

    r, Jw, cost = evaluate(x)
    lam = 1e-3
    for _ in range(max_iter):
        A, g = Jw.T @ Jw, Jw.T @ r
        improved = False
        while lam < 1e10:
            try:
                step = np.linalg.solve(A + lam * np.diag(np.maximum(np.diag(A), 1e-300)), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            xn = np.clip(x + step, lower, upper)
            xn[1] = max(xn[1], 1e-12)
            rn, Jn, cn = evaluate(xn)
            if cn < cost:
                done = cost - cn <= 1e-12 * max(cost, 1e-300)
                x, r, Jw, cost, improved = xn, rn, Jn, cn, True
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved or done:
            break
    return x, cost


def _lagged(x: np.ndarray, times: np.ndarray, lags) -> np.ndarray:
    """Stack ``x[times - lag]`` for each lag: shape (len(times), n_channels, len(lags))."""
    return np.stack([x[times - lag] for lag in lags], axis=-1)


class NumpyWindow:
    """One identification window in plain NumPy (explicit regressors).

    Parameters
    ----------
    y : ndarray of shape (n_scans, n_bins)
    u : ndarray of shape (n_scans, n_actuators)
    E : ndarray of shape (p, n_bins, n_actuators)
        Dense spatial basis (:func:`cdmpm.basis_matrices`).
    delay, na, nb : int
    valid_bins : bool ndarray of shape (n_bins,)
    valid_scans : bool ndarray of shape (n_scans,)
    """

    def __init__(self, y, u, E, delay, na, nb, valid_bins, valid_scans):
        self.E = np.asarray(E, dtype=float)
        self.delay, self.na, self.nb = int(delay), int(na), int(nb)
        self.valid_bins = np.asarray(valid_bins, dtype=bool)
        valid_scans = np.asarray(valid_scans, dtype=bool)
        # Zero what must never be read, so a stray NaN cannot leak into a sum.
        self.y = np.where(self.valid_bins[None, :] & valid_scans[:, None], y, 0.0)
        self.u = np.where(valid_scans[:, None], u, 0.0)
        self.maxlag = max(self.na, self.delay + self.nb)
        self.usable_times = usable_times(valid_scans, self.maxlag)
        self.valid_scans = valid_scans
        self.n_rows = int(self.usable_times.size * self.valid_bins.sum())

    # -- helpers -------------------------------------------------------------------------------------------------
    def _target(self, a) -> np.ndarray:
        """``A(q) y_i(t)`` at the usable times, valid bins: shape (T, m_valid)."""
        t = self.usable_times
        yv = self.y[:, self.valid_bins]
        out = yv[t].copy()
        for k in range(1, self.na + 1):
            out += a[k - 1] * yv[t - k]
        return out

    def _w(self, c) -> np.ndarray:
        G = np.tensordot(c, self.E, axes=1)
        return self.u @ G.T

    def regressor_step1(self, c) -> tuple[np.ndarray, np.ndarray]:
        """Stacked regressor (rows, na+nb+1) and target (rows,) of step 1, rows ordered (t, bin)."""
        t = self.usable_times
        yv = self.y[:, self.valid_bins]
        wv = self._w(c)[:, self.valid_bins]
        Py = -_lagged(yv, t, range(1, self.na + 1)) if self.na else np.zeros((t.size, yv.shape[1], 0))
        Pw = _lagged(wv, t, range(self.delay, self.delay + self.nb + 1))
        Phi = np.concatenate([Py, Pw], axis=-1).reshape(-1, self.na + self.nb + 1)
        return Phi, yv[t].reshape(-1)

    def regressor_step3(self, a, b) -> tuple[np.ndarray, np.ndarray]:
        """Stacked regressor (rows, p) and target (rows,) of step 3, rows ordered (t, bin)."""
        t = self.usable_times
        z = signal.lfilter(np.asarray(b, dtype=float), [1.0], self.u, axis=0) if len(b) else 0 * self.u
        zd = z[t - self.delay]  # (T, n)
        # (E_k z)_i for every k: (T, m, p)
        spread = np.einsum("kmn,tn->tmk", self.E, zd)[:, self.valid_bins, :]
        return spread.reshape(-1, self.E.shape[0]), self._target(a).reshape(-1)

    # -- the Window interface ------------------------------------------------------------------------------------
    def step1(self, c):
        Phi, target = self.regressor_step1(np.asarray(c, dtype=float))
        return Phi.T @ Phi, Phi.T @ target, float(target @ target)

    def step3(self, a, b):
        Phi, target = self.regressor_step3(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        return Phi.T @ Phi, Phi.T @ target, float(target @ target)

    def _residuals(self, a, b, c) -> np.ndarray:
        Phi, target = self.regressor_step1(np.asarray(c, dtype=float))
        theta = np.concatenate([np.asarray(a, dtype=float), np.asarray(b, dtype=float)])
        return (target - Phi @ theta).reshape(self.usable_times.size, -1)

    def residuals(self, a, b, c) -> np.ndarray:
        """Residuals of shape (usable times, valid bins)."""
        return self._residuals(a, b, c)

    def loss(self, a, b, c) -> float:
        e = self._residuals(a, b, c)
        return float(np.sum(e * e))

    def residual_covariance(self, a, b, c) -> np.ndarray:
        e = self._residuals(a, b, c)
        return e.T @ e / max(e.shape[0], 1)

    def temporal_fit(self, a, c, f_min, f_max):
        """Fit ``(h, f)`` of ``A y = h/(1 - f q^-1) A G(c) u(t-d)`` by pooled output error (concentrated in h)."""
        xf, ytt = self._temporal_parts(a, c)

        def concentrated(f):
            x = xf(f)
            xx = float(np.sum(x * x))
            xy = float(np.sum(x * ytt))
            return float(np.sum(ytt * ytt)) - (xy * xy / xx if xx > 0 else 0.0), xy, xx

        grid = np.linspace(f_min, f_max, 50)
        vals = [concentrated(f)[0] for f in grid]
        i = int(np.argmin(vals))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = optimize.minimize_scalar(lambda f: concentrated(f)[0], bounds=(lo, hi), method="bounded",
                                       options={"xatol": 1e-10})
        f = float(res.x) if res.fun <= vals[i] else float(grid[i])
        sse, xy, xx = concentrated(f)
        h = xy / xx if xx > 0 else 0.0
        return h, f, sse

    def temporal_profile(self, a, c, fs):
        """``(P(f), Q(f))`` = ``(sum x_f yt, sum x_f^2)`` at each pole of ``fs``, and ``sum yt^2``."""
        xf, ytt = self._temporal_parts(a, c)
        xs = [xf(float(f)) for f in np.atleast_1d(fs)]
        return (np.array([float(np.sum(x * ytt)) for x in xs]), np.array([float(np.sum(x * x)) for x in xs]),
                float(np.sum(ytt * ytt)))

    def temporal_lag_sums(self, a, c, f):
        """``(P, Q, Ps, Qxs, Qss, syt)`` of the first-lag fit at the pole ``f`` (``A y = alpha x_f + gamma s``,
        ``s(t) = (A G(c) u)(t - d)``)."""
        xf, ytt = self._temporal_parts(a, c)
        x = xf(float(f))
        A = np.concatenate([[1.0], np.asarray(a, dtype=float)])
        ut = signal.lfilter(A, [1.0], self._w(c)[:, self.valid_bins], axis=0)
        s = ut[self.usable_times - self.delay]
        return (float(np.sum(x * ytt)), float(np.sum(x * x)), float(np.sum(s * ytt)), float(np.sum(x * s)),
                float(np.sum(s * s)), float(np.sum(ytt * ytt)))

    def temporal_step(self, a, c, f_min, f_max, delta):
        """``((h, f, sse), P, Q, lag sums)``: :meth:`temporal_fit`, :meth:`temporal_profile` at ``f - delta, f,
        f + delta`` and :meth:`temporal_lag_sums` at ``f``."""
        h, f, sse = self.temporal_fit(a, c, f_min, f_max)
        P, Q, _ = self.temporal_profile(a, c, np.array([f - delta, f, f + delta]))
        return (h, f, sse), P, Q, self.temporal_lag_sums(a, c, f)

    def _temporal_parts(self, a, c):
        """``x_f(f)`` at the usable times, and the target ``A y`` there."""
        a = np.asarray(a, dtype=float)
        A = np.concatenate([[1.0], a])
        yt = signal.lfilter(A, [1.0], self.y[:, self.valid_bins], axis=0)
        ut = signal.lfilter(A, [1.0], self._w(c)[:, self.valid_bins], axis=0)
        runs = _runs(self.valid_scans)
        t = self.usable_times
        d, na = self.delay, self.na

        def xf(f):
            x = np.zeros_like(ut)
            for start, stop in runs:
                # A(q) w is defined from start+na on; the filter runs from there with zero state.
                lo = start + na + d
                src = np.zeros_like(ut[lo:stop])
                src[:] = ut[lo - d : stop - d]
                x[lo:stop] = signal.lfilter([1.0], [1.0, -f], src, axis=0)
            return x[t]

        return xf, yt[t]


def _runs(valid_scans: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs ``[start, stop)`` of valid scans."""
    runs, start = [], None
    for t, ok in enumerate(valid_scans):
        if ok and start is None:
            start = t
        elif not ok and start is not None:
            runs.append((start, t))
            start = None
    if start is not None:
        runs.append((start, valid_scans.size))
    return runs


def solve_regularised(gram, rhs, penalty, condition: bool = True):
    """``(gram + penalty)^-1 rhs``, the condition number of ``gram + penalty`` (ratio of extreme eigenvalues; NaN
    with ``condition=False``) and whether the pseudo-inverse fall-back was used (the matrix is singular)."""
    M = np.asarray(gram) + np.asarray(penalty)
    try:
        x, fallback = np.linalg.solve(M, rhs), False
    except np.linalg.LinAlgError:
        x, fallback = np.linalg.pinv(0.5 * (M + M.T), hermitian=True) @ rhs, True
    if not condition:
        return x, float("nan"), fallback
    ev = np.linalg.eigvalsh(M)
    return x, float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf"), fallback


def fit_spatial(knots, bin_width, starts, lower, upper):
    """Bounded nonlinear least squares of ``theta_S`` to the knots (scipy), best over the start points."""
    from .model import SpatialParams, spatial_knots

    knots = np.asarray(knots, dtype=float)
    best, best_cost = None, np.inf
    for start in np.atleast_2d(starts):
        def resid(th):
            return spatial_knots(SpatialParams(*th), bin_width, knots.size) - knots

        r = optimize.least_squares(resid, np.clip(start, lower, upper), bounds=(lower, upper), method="trf")
        cost = float(np.sum(r.fun**2))
        if cost < best_cost:
            best, best_cost = r.x, cost
    return np.asarray(best), best_cost
