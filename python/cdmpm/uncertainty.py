"""Standard errors of the identified model (the empirical-Bayes posterior, propagated by the delta method).

What :func:`cdmpm.identify` computes, in the window's RMS-normalised units (``identify`` scales them back):

- ``(a, B)`` given the knots of the last iteration: the posterior covariance of the regularised least squares,
  ``s2 (G1 + P1)^-1`` (``G1`` the normal matrix of step 1, ``P1 = s2 K^-1`` its penalty), mapped through the
  normalisation ``b = sign B / |B|``;
- ``c_als`` given ``(a, b)``: ``s2 (G3 + P3)^-1`` of step 3;
- ``(h, f)`` of the first-order fit (step 5): ``2 sigma2 H^-1`` with ``H`` the Hessian of its sum of squares in
  ``(h, f)``, from that sum's terms at ``f`` and ``f +- delta`` (the core's ``temporal_step``) and
  ``sigma2 = sse / (n_rows - 2)``;
- the first-lag share of the temporal response (:func:`first_lag_share`): the least-squares variance of its two
  coefficients at the fitted pole, by the delta method;
- ``c = c_als * g`` with the steady-state gain ``g = h / (1 - f)`` (step 6): ``g^2 Cov(c_als) + c_als c_als' Var(g)``;
- ``theta_S`` (step 7, unweighted least squares to the knots): ``J^+ Cov(c) J^+'`` with ``J`` the Jacobian of
  the knots in ``theta_S`` (central differences) and ``J^+`` its pseudo-inverse, so that a direction the knots do
  not determine gets a large standard error rather than an error.

Each block is conditional on the others' estimates (the alternating fit's blocks). The pole's covariance and the
first-lag share's variance are multiplied by :func:`row_correlation_factor` (bins of one scan are correlated
rows); the other blocks take the rows as independent. ``docs/uncertainty.md`` has the coverage measured over seeds.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from .model import SpatialParams, spatial_knots

__all__ = ["posterior_covariance", "normalised_covariance", "temporal_covariance", "first_lag_share",
           "spatial_covariance", "interval"]


def posterior_covariance(gram: np.ndarray, penalty: np.ndarray, s2: float) -> np.ndarray:
    """``s2 (gram + penalty)^-1`` (pseudo-inverse if singular), symmetrised."""
    M = 0.5 * ((gram + penalty) + (gram + penalty).T)
    try:
        inv = np.linalg.inv(M)
        if not np.all(np.isfinite(inv)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(M, hermitian=True)
    cov = s2 * inv
    return 0.5 * (cov + cov.T)


def normalised_covariance(cov: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """Covariance of ``sign * raw / |raw|`` from that of ``raw`` (the sign drops out of a covariance)."""
    norm = float(np.linalg.norm(raw))
    unit = raw / norm
    J = (np.eye(raw.size) - np.outer(unit, unit)) / norm
    return J @ cov @ J.T


#: The step of the central differences of the first-order fit's sum of squares in ``f``.
PROFILE_DELTA = 1e-3


def temporal_covariance(P, Q, f: float, h: float, sse: float, n_rows: int, f_bounds: tuple,
                        delta: float = PROFILE_DELTA) -> np.ndarray:
    """Covariance of ``(h, f)`` of the first-order fit (module docstring).

    ``P``, ``Q``: the terms of the whole sum of squares ``syt - 2 h P(f) + h^2 Q(f)`` at ``f - delta, f,
    f + delta`` (the core's ``Window.temporal_step``, or ``temporal_profile`` at those poles). Returns NaN entries
    when the pole lies within ``delta`` of its bounds, or the sum of squares is not a minimum at this resolution.
    """
    lo, hi = f_bounds
    if not (lo + delta < f < hi - delta):
        return np.full((2, 2), np.nan)
    P, Q = np.asarray(P, dtype=float), np.asarray(Q, dtype=float)
    dP, dQ = (P[2] - P[0]) / (2 * delta), (Q[2] - Q[0]) / (2 * delta)
    ddP, ddQ = (P[2] - 2 * P[1] + P[0]) / delta**2, (Q[2] - 2 * Q[1] + Q[0]) / delta**2
    H = np.array([[2 * Q[1], -2 * dP + 2 * h * dQ], [-2 * dP + 2 * h * dQ, -2 * h * ddP + h * h * ddQ]])
    sigma2 = sse / max(n_rows - 2, 1)
    try:
        cov = 2.0 * sigma2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full((2, 2), np.nan)
    if not (cov[0, 0] > 0 and cov[1, 1] > 0):
        return np.full((2, 2), np.nan)
    return cov


def first_lag_share(sums, n_rows: int) -> tuple:
    """The response at the delay relative to the first-order model's, and its variance: ``(share, variance)``.

    At the fitted pole ``f``, the first-order model ``h / (1 - f q^-1) q^-d`` gets a free first lag:
    ``A y = alpha x_f + gamma s + e`` with ``s(t) = (A G(c) u)(t - d)``, the impulse response
    ``(alpha + gamma, alpha f, alpha f^2, ...)``. The share is ``(alpha + gamma) / alpha``: 1 for a first-order
    response with the nominal delay, 0 when the true delay is one scan longer (the response then starts a lag
    later). It is an output-error estimate with a noise filter ``A`` as the prefilter, so a change of the noise
    model alone does not move it as it moves the nonparametric ``B / A``; with ``A`` refitted to the output less
    the first-order response (:func:`cdmpm.identify`'s ``share_prefilter="refit"``) it moves less still
    (docs/monitoring.md).

    ``sums`` = ``(P, Q, Ps, Qxs, Qss, syt)`` of the core's ``Window.temporal_lag_sums``; ``n_rows`` the fit's
    pooled rows. The variance is ``J s2 M^-1 J'`` (``M`` the 2 x 2 normal matrix, ``s2 = sse / (n_rows - 2)``,
    ``J`` the gradient of the share in ``(alpha, gamma)``), for independent rows. NaN when the normal matrix is
    singular or ``alpha`` is zero.
    """
    P, Q, Ps, Qxs, Qss, syt = (float(v) for v in sums)
    M = np.array([[Q, Qxs], [Qxs, Qss]])
    r = np.array([P, Ps])
    try:
        M_inv = np.linalg.inv(M)  # 2 x 2: the estimate and its covariance from one inverse
    except np.linalg.LinAlgError:
        return float("nan"), float("nan")
    alpha, gamma = M_inv @ r
    if not (np.isfinite(alpha) and alpha != 0.0):
        return float("nan"), float("nan")
    sse = max(syt - float(alpha * P + gamma * Ps), 0.0)  # at the least-squares optimum
    s2 = sse / max(int(n_rows) - 2, 1)
    J = np.array([-gamma / alpha**2, 1.0 / alpha])
    return float(1.0 + gamma / alpha), float(s2 * J @ M_inv @ J)


def row_correlation_factor(e: np.ndarray, v: np.ndarray, max_lag: int = 10, products=None) -> float:
    """How much bins correlated within a scan inflate the variance of a pooled fit, against independent rows.

    The score of a pooled least squares is ``sum_t sum_i e_i(t) g_i(t)``; with residuals correlated across bins
    its variance is ``sum_t g(t)' Sigma_e g(t)`` instead of ``sum_t sum_i Sigma_e,ii g_i(t)^2``. The regressor
    ``g`` of the temporal fit is the input mapped to the bins (``v``, the same spatial smoothing), so the factor
    is ``1 + 2 sum_{l=1..max_lag} sum_i Se_l(i) Sv_l(i) / sum_i Se_0(i) Sv_0(i)`` over the bins' lag-``l``
    products ``Se_l(i) = mean_t e_i(t) e_(i+l)(t)`` and ``Sv_l(i) = sum_t v_i(t) v_(i+l)(t)``. ``e`` and ``v``
    are ``(T, m)``. At least 1e-3 (NaN input gives 1). ``products``: :func:`lag_products`, if already computed.
    """
    terms = lag_products(e, v, max_lag) if products is None else np.asarray(products)
    if terms.size == 0 or not (np.isfinite(terms).all() and terms[0] > 0):
        return 1.0
    return float(max(1.0 + 2.0 * terms[1:].sum() / terms[0], 1e-3))


def lag_products(e: np.ndarray, v: np.ndarray, max_lag: int = 10) -> np.ndarray:
    """``sum_i (sum_t e_i e_(i+l)) (sum_t v_i v_(i+l))`` for bin lags ``l = 0 .. max_lag`` (``e``, ``v``:
    ``(T, m)``): the banded ``sum_ij Ce_ij Cv_ij`` that pooled sums over correlated bins need, in O(T m max_lag)."""
    from . import _core

    e, v = (np.ascontiguousarray(x, dtype=float) for x in (e, v))
    return np.asarray(_core.lag_products(e, v, int(max_lag)))  # (the NumPy oracle: reference.lag_products)


def steady_state_gain_variance(cov_hf: np.ndarray, h: float, f: float) -> float:
    """Variance of ``g = h / (1 - f)`` from that of ``(h, f)``."""
    grad = np.array([1.0 / (1.0 - f), h / (1.0 - f) ** 2])
    return float(grad @ cov_hf @ grad)


def spatial_covariance(theta: SpatialParams, c_cov: np.ndarray, bin_width: float) -> np.ndarray:
    """Covariance of ``theta_S`` (gain, width, divergence, attenuation) fitted to knots of covariance ``c_cov``."""
    _, J = knots_jacobian(theta.as_array(), bin_width, c_cov.shape[0])
    Jp = np.linalg.pinv(J)
    cov = Jp @ c_cov @ Jp.T
    return 0.5 * (cov + cov.T)


def interval(value: float, se: float, level: float, kind: str = "linear", bounds=(-np.inf, np.inf)) -> tuple:
    """A two-sided ``level`` interval: ``value +- z se`` on the linear, log (positive parameters) or logit
    (parameters in (0, 1)) scale, then clipped to ``bounds``."""
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if not (np.isfinite(se) and np.isfinite(value)):
        return (float("nan"), float("nan"))
    z = float(stats.norm.ppf(0.5 + level / 2))
    if kind == "log" and value > 0:
        w = z * se / value
        lo, hi = value * np.exp(-w), value * np.exp(w)
    elif kind == "logit" and 0 < value < 1:
        w = z * se / (value * (1 - value))
        lg = np.log(value / (1 - value))
        lo, hi = 1 / (1 + np.exp(-(lg - w))), 1 / (1 + np.exp(-(lg + w)))
    else:
        lo, hi = value - z * se, value + z * se
    return (float(np.clip(lo, *bounds)), float(np.clip(hi, *bounds)))


def whitener(cov: np.ndarray) -> np.ndarray:
    """``W`` with ``W cov W' = I`` (eigenvalues floored at 1e-10 of the largest)."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    floor = max(float(w.max()), 1e-300) * 1e-10
    return (V / np.sqrt(np.maximum(w, floor))).T


def knots_jacobian(x: np.ndarray, bin_width: float, p: int) -> tuple:
    """The knots ``b(k * bin_width)``, ``k = 0 .. p-1``, of ``theta_S = x`` (gain, width, divergence,
    attenuation) and their Jacobian ``(p, 4)``, analytically (:func:`cdmpm.spatial_response`)."""
    gain, width, beta, alpha = (float(v) for v in x)
    d = np.arange(p) * float(bin_width)
    out_b = np.zeros(p)
    J = np.zeros((p, 4))
    for sgn in (1.0, -1.0):
        r = d / width + sgn * beta
        env = np.exp(-alpha * r * r)
        cos, sin = np.cos(np.pi * r), np.sin(np.pi * r)
        phi = gain * env * cos
        dphi = gain * env * (-2.0 * alpha * r * cos - np.pi * sin)  # d phi / d r
        out_b += 0.5 * phi
        J[:, 0] += 0.5 * env * cos
        J[:, 1] += 0.5 * dphi * (-d / width**2)
        J[:, 2] += 0.5 * sgn * dphi
        J[:, 3] += 0.5 * (-r * r) * phi
    return out_b, J


def whitened_fit(c: np.ndarray, c_cov: np.ndarray, bin_width: float, start: SpatialParams, lower, upper,
                 max_iter: int = 100) -> tuple:
    """``theta_S`` minimising ``|W (knots(theta_S) - c)|^2`` within bounds, from ``start`` (generalised least
    squares: knots weighted by their posterior covariance, ``W = whitener(c_cov)``), by Levenberg-Marquardt with
    the analytic Jacobian and steps projected on the bounds, in the core (``cdmpm._core.fit_spatial_whitened``;
    the NumPy oracle is ``cdmpm.reference.whitened_fit``). Returns ``(theta_S, whitened cost)``."""
    from . import _core

    W = np.ascontiguousarray(whitener(c_cov))
    theta, cost = _core.fit_spatial_whitened(np.ascontiguousarray(c, dtype=float), W, float(bin_width),
                                             start.as_array(), np.asarray(lower, float), np.asarray(upper, float),
                                             int(max_iter))
    return SpatialParams(*np.asarray(theta)), float(cost)


def spatial_profile(c: np.ndarray, c_cov: np.ndarray, bin_width: float, start: SpatialParams,
                    level: float = 0.95, n_grid: int = 41) -> tuple:
    """``level`` intervals of ``theta_S`` from the profile over divergence (the direction the knots barely see).

    The knots are whitened by their covariance; for each divergence on a grid over [0, 1] the other three
    parameters are fitted by least squares (continuing from the neighbour's fit). Divergences whose whitened sum
    of squares lies within ``chi2_1(level)`` of the best are accepted; each parameter's interval is the hull of
    its conditional ``level`` intervals (delta method, divergence held) over the accepted divergences.
    Returns ``(lower, upper)`` as arrays (gain, width, divergence, attenuation).
    """
    from scipy import optimize

    p = c.size
    W = whitener(c_cov)
    thr = float(stats.chi2.ppf(level, 1))
    peak = float(np.max(np.abs(c))) or 1.0
    lower = np.array([-100.0 * peak, 0.5 * bin_width, 0.0])
    upper = np.array([100.0 * peak, 2.0 * p * bin_width, 50.0])

    def resid(x, beta):
        return W @ (spatial_knots(SpatialParams(x[0], x[1], beta, x[2]), bin_width, p) - c)

    x = np.clip([start.gain, start.width, start.attenuation], lower + 1e-9, upper - 1e-9)
    rows = []
    for beta in np.linspace(0.0, 1.0, n_grid):
        r = optimize.least_squares(resid, x, args=(beta,), bounds=(lower, upper), method="trf")
        x = r.x
        J = r.jac
        try:
            cov = np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(J.T @ J)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        rows.append((beta, float(2.0 * r.cost), x.copy(), se))
    best = min(chi for _, chi, _, _ in rows)
    ok = [row for row in rows if row[1] - best <= thr]
    vals = np.array([row[2] for row in ok])
    ses = np.array([row[3] for row in ok])
    # Profile of a parameter: min over divergence of (its excess there) + ((value - fit) / se)^2, quadratic in
    # the value given the divergence; the interval is where it stays within the threshold.
    half = np.sqrt(np.maximum(thr - (np.array([row[1] for row in ok]) - best), 0.0))[:, None] * ses
    lo3, hi3 = (vals - half).min(axis=0), (vals + half).max(axis=0)
    betas = [row[0] for row in ok]
    step = 1.0 / (n_grid - 1)
    lo = np.array([lo3[0], max(lo3[1], 1e-300), max(min(betas) - step, 0.0), max(lo3[2], 0.0)])
    hi = np.array([hi3[0], hi3[1], min(max(betas) + step, 1.0), hi3[2]])
    return lo, hi


def knot_band(res, level: float = 0.95) -> tuple:
    """Pointwise ``level`` band ``c +- z c_se`` of the knots."""
    z = float(stats.norm.ppf(0.5 + level / 2))
    return res.c - z * res.c_se, res.c + z * res.c_se


def temporal_band(res, n: int = 50, level: float = 0.95) -> tuple:
    """Pointwise band of the unit-gain temporal impulse response ``(1 - f) f^(k - d)`` over the ``level``
    interval of ``f`` (the envelope over 21 poles spanning it)."""
    lo, hi = res.f_ci(level)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        nan = np.full(n, np.nan)
        return nan, nan.copy()
    k = np.arange(n) - int(res.delay)
    irs = np.array([np.where(k >= 0, (1.0 - f) * f ** np.maximum(k, 0), 0.0) for f in np.linspace(lo, hi, 21)])
    return irs.min(axis=0), irs.max(axis=0)
