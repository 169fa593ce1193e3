"""Model validation on data: residual analysis (:func:`resid`, after MATLAB's ``resid``) and the fit of predictions
and simulations (:func:`compare`, the NRMSE fit percent).

Both run the identified ARX-Hammerstein model ``A(q) y(t) = B(q) G(c_als) u(t - d) + e(t)`` on ``(y, u)``, with
the window's own means removed (``detrend=True``, as :func:`cdmpm.identify`), or offsets given, or nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal, stats

from ._validate import check_int, check_real, scan_pair
from .errors import DataError, DimensionError, ParameterError
from .model import knots_to_matrix
from .uncertainty import lag_products

__all__ = ["CompareResult", "ResidResult", "compare", "resid"]


@dataclass(frozen=True)
class ResidResult:
    """Residual analysis of a model on data (:func:`resid`).

    Attributes
    ----------
    lags : ndarray of int
        ``1 .. max_lag`` for the autocorrelation.
    autocorrelation : ndarray
        Autocorrelation of the residuals at ``lags``, pooled over bins.
    spatial_autocorrelation : ndarray
        Correlation of residuals ``s = 1 .. max_lag`` bins apart in the same scan (the spatial noise; not tested).
    cross_lags : ndarray of int
        ``-max_lag .. max_lag``: lag ``k`` correlates ``e(t)`` with the mapped input ``G(c_als) u(t - k)``.
        Positive lags are past inputs, which a right model leaves uncorrelated with ``e``; negative lags show
        feedback (the input responds to past residuals) and are not tested.
    cross_correlation : ndarray
        At ``cross_lags``, pooled over bins.
    bound, cross_bound : float
        Half-widths of the ``level`` band under the null (white residuals; residuals independent of past inputs),
        for ``T`` scans and bins that correlate as the residuals do.
    white : bool
        Every autocorrelation within ``bound``.
    independent : bool
        Every cross-correlation at lags ``1 .. max_lag`` within ``cross_bound``.
    level : float
    """

    lags: np.ndarray
    autocorrelation: np.ndarray
    spatial_autocorrelation: np.ndarray
    cross_lags: np.ndarray
    cross_correlation: np.ndarray
    bound: float
    cross_bound: float
    white: bool
    independent: bool
    level: float


@dataclass(frozen=True)
class CompareResult:
    """Fit of a model's predictions to data (:func:`compare`).

    Attributes
    ----------
    fit : ndarray of shape (n_bins,)
        ``100 (1 - |y_i - yhat_i| / |y_i - mean(y_i)|)`` per bin (NaN for unused bins).
    fit_pooled : float
        The same over every used bin.
    prediction : ndarray of shape (n_scans, n_bins)
        ``yhat`` (NaN where the model cannot predict: the first scans, unused bins), in the data's units with the
        removed means added back.
    horizon : int or None
        Prediction steps ahead (None: simulation from the inputs alone).
    """

    fit: np.ndarray
    fit_pooled: float
    prediction: np.ndarray
    horizon: int | None


def _model_arrays(res, y, u, detrend):
    if getattr(res, "centres", None) is None:
        raise ParameterError("res must be an IdentificationResult of cdmpm.identify (it carries the mapping)")
    y, u = scan_pair(y, u, res.centres.size, model="the model's centres")
    bins = np.asarray(res.diagnostics.valid_bins, bool)
    if bins.shape != (y.shape[1],):
        raise DimensionError(f"y has {y.shape[1]} bins but the model was identified on {bins.size}")
    if np.isnan(y[:, bins]).any() or np.isnan(u).any():
        raise DataError("y (in the bins the model uses) and u must not hold NaN: give a stretch of complete scans")
    lag = max(res.a.size, res.delay + res.b.size - 1)
    if y.shape[0] <= lag + 2:
        raise DataError(f"{y.shape[0]} scans are too few for the model's {lag} lags")
    if detrend is True:
        y_off, u_off = y.mean(axis=0), u.mean(axis=0)
    elif detrend is False:
        y_off, u_off = np.zeros(y.shape[1]), np.zeros(u.shape[1])
    else:
        y_off, u_off = (np.asarray(detrend[0], float), np.asarray(detrend[1], float))
    y, u = y - y_off, u - u_off
    G = knots_to_matrix(res.c_als, y.shape[1], res.centres)
    z = signal.lfilter(res.b, [1.0], u, axis=0)  # B(q) u
    w = np.zeros_like(y)
    w[res.delay:] = z[:-res.delay] @ G.T  # G(c_als) B(q) u(t - d)
    return y, u, w, bins, lag, y_off, G


def resid(res, y, u, *, max_lag: int = 25, level: float = 0.99, detrend=True) -> ResidResult:
    """Residual analysis of an identified model on data ``(y, u)`` (the window it was identified on, or other).

    Parameters
    ----------
    res : IdentificationResult
    y : array_like of shape (n_scans, n_bins)
    u : array_like of shape (n_scans, n_actuators)
    max_lag : int
        Largest lag of the correlations (default 25).
    level : float
        Level of the bands (default 0.99).
    detrend : bool or (y_offset, u_offset)
        As in :func:`cdmpm.identify`.

    Returns
    -------
    ResidResult
    """
    max_lag = check_int(max_lag, "max_lag", minimum=1)
    level = check_real(level, "level")
    if not 0 < level < 1:
        raise ParameterError(f"level must be in (0, 1), got {level!r}")
    y, u, w, bins, lag, _, G = _model_arrays(res, y, u, detrend)
    A = np.concatenate([[1.0], res.a])
    e = (signal.lfilter(A, [1.0], y[:, bins], axis=0) - w[:, bins])[lag:]
    v = (u @ G.T)[:, bins][lag:]  # the input mapped to the bins, G(c_als) u(t)
    T, m = e.shape
    if T <= max_lag + 1:
        raise DataError(f"{T} usable scans are too few for max_lag={max_lag}")
    ee = float(np.sum(e * e))
    auto = np.array([np.sum(e[k:] * e[:-k]) for k in range(1, max_lag + 1)]) / ee
    spatial = np.array([np.sum(e[:, s:] * e[:, :-s]) if s < m else np.nan
                        for s in range(1, max_lag + 1)]) / ee
    vv = float(np.sum(v * v))
    cross_lags = np.arange(-max_lag, max_lag + 1)
    cross = np.array([np.sum(e[k:] * v[:-k]) if k > 0 else (np.sum(e * v) if k == 0 else np.sum(e[:k] * v[-k:]))
                      for k in cross_lags]) / np.sqrt(ee * vv) if vv > 0 else np.full(cross_lags.size, np.nan)
    z = float(stats.norm.ppf(0.5 + level / 2))
    bound, cross_bound = (z * s for s in null_sigmas(e, v))
    white = bool(np.all(np.abs(auto) < bound))
    independent = bool(np.all(np.abs(cross[cross_lags > 0]) < cross_bound))
    return ResidResult(np.arange(1, max_lag + 1), auto, spatial, cross_lags, cross, float(bound),
                       float(cross_bound), white, independent, float(level))


def null_sigmas(e: np.ndarray, v: np.ndarray, *, band: int = 10, products=None) -> tuple:
    """Standard deviations of a pooled autocorrelation of ``e`` and of its pooled cross-correlation with ``v``
    (both ``(T, m)``) under the null of white residuals independent of the input.

    Bins correlate within a scan, so the pooled sums have the variance ``sum_ij Ce_ij^2`` (and
    ``sum_ij Ce_ij Cv_ij`` for the cross terms) rather than ``m`` times one bin's; the sums run over bins within
    ``band`` of each other (:func:`cdmpm.uncertainty.lag_products`: O(T m band), not O(T m^2)). ``products``:
    the cross terms' lag products, if already computed.
    """
    T = e.shape[0]
    tr_e, tr_v = float(np.einsum("ti,ti->", e, e)), float(np.einsum("ti,ti->", v, v))
    if not (T > 0 and tr_e > 0 and tr_v > 0):
        return float("nan"), float("nan")
    pe = lag_products(e, e, band)
    return float(np.sqrt(_banded(pe) / T) / tr_e), _cross_sigma(e, v, tr_e, tr_v, band, products)


def _banded(q: np.ndarray) -> float:
    return abs(float(q[0] + 2.0 * q[1:].sum()))


def _cross_sigma(e, v, tr_e: float, tr_v: float, band: int, products) -> float:
    """The cross-correlation's null standard deviation of :func:`null_sigmas` (``e`` with at least one scan;
    ``tr_e``, ``tr_v``: the sums of squares of ``e`` and ``v``, both positive)."""
    pv = lag_products(e, v, band) if products is None else np.asarray(products)
    return float(np.sqrt(_banded(pv) / (tr_e * tr_v * e.shape[0])))


def feedback_strength(e: np.ndarray, v: np.ndarray, max_lag: int = 5, band: int = 10, products=None) -> float:
    """Largest ``|corr(e(t), v(t + k))|``, ``k = 1 .. max_lag``, in null standard deviations: the input reacting
    to past residuals. ``e`` and ``v`` are ``(T, m)`` at the same times. About 1-2 in open loop; tens under
    feedback. ``band`` and ``products`` as in :func:`null_sigmas`."""
    T = e.shape[0]
    if T <= max_lag + 1:
        return float("nan")
    # Only the cross term's sigma: the autocorrelation's lag products (half of null_sigmas) are not needed here.
    tr_e, tr_v = float(np.einsum("ti,ti->", e, e)), float(np.einsum("ti,ti->", v, v))
    sigma = _cross_sigma(e, v, tr_e, tr_v, band, products) if tr_e > 0 and tr_v > 0 else float("nan")
    ee, vv = float(np.sum(e * e)), float(np.sum(v * v))
    if not (ee > 0 and vv > 0 and sigma > 0):
        return float("nan")
    from . import _core

    sums = _core.cross_sums(np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(v, dtype=float), max_lag)
    return float(np.max(np.abs(np.asarray(sums))) / np.sqrt(ee * vv) / sigma)


def compare(res, y, u, *, horizon: int | None = 1, detrend=True) -> CompareResult:
    """Fit percent (NRMSE) of the model's ``horizon``-step predictions of ``y``, per bin and pooled.

    ``horizon=None`` simulates the model from the inputs alone (``A(q) y_sim = B(q) G u(t - d)``); in closed loop
    that is the process response without the noise the controller reacted to, so its fit is lower.
    """
    if horizon is not None:
        horizon = check_int(horizon, "horizon", minimum=1)
    y, _, w, bins, lag, y_off, _ = _model_arrays(res, y, u, detrend)
    a = res.a
    na = a.size
    if horizon is None:
        pred = signal.lfilter([1.0], np.concatenate([[1.0], a]), w, axis=0)
    else:
        # P_h(t) = -sum_{l < h} a_l P_{h-l}(t - l) - sum_{l >= h} a_l y(t - l) + w(t)
        preds: dict = {}
        for h in range(1, horizon + 1):
            p = w.copy()
            for lag_l in range(1, na + 1):
                src = preds[h - lag_l] if lag_l < h else y
                p[lag_l:] -= a[lag_l - 1] * src[:-lag_l]
            preds[h] = p
        pred = preds[horizon]
    first = lag + (horizon or 0)
    out = np.full_like(y, np.nan)
    out[first:, bins] = pred[first:, bins]
    resid_ = y[first:, bins] - pred[first:, bins]
    dev = y[first:, bins] - y[first:, bins].mean(axis=0)
    fit = np.full(y.shape[1], np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit[bins] = 100.0 * (1.0 - np.linalg.norm(resid_, axis=0) / np.linalg.norm(dev, axis=0))
        pooled = float(100.0 * (1.0 - np.linalg.norm(resid_) / np.linalg.norm(dev)))
    return CompareResult(fit, pooled, out + y_off, horizon)
