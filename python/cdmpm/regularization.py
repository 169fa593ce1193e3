"""Kernel-based regularisation of the FIR parts (Chen, Ohlsson and Ljung 2012), tuned by marginal likelihood.

Each FIR block (the noise part ``a``, the temporal part ``b``, the spatial knots ``c``) gets a Gaussian prior
``N(0, scale * K(decay[, corr]))`` with a stable-spline kernel:

- TC (tuned/correlated): ``K_ij = decay^max(i, j)``
- DC (diagonal/correlated): ``K_ij = decay^((i + j) / 2) * corr^|i - j|``

indexed from 1. The hyperparameters maximise the marginal likelihood of the pooled linear regression, computed
from its Gram matrix alone (never from the stacked regressor): with ``P`` the prior covariance, ``P = L L^T``,
``S = I + L^T Gram L / s2``:

    -2 log p(Y) = (y'y - r' theta) / s2 + log det S + n_rows log s2,    theta = L S^-1 L^T r / s2.

The regression then uses the penalty ``s2 P^-1`` (a ridge shaped like the prior).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import optimize
from scipy.linalg import lapack

__all__ = ["KernelPrior", "kernel_matrix", "tune_priors", "neg_log_marginal_likelihood"]

# Hyperparameters are kept where the penalty s2 * K^-1 stays numerically usable (K^-1 grows like decay^-n).
_MIN_DECAY_POWER = 1e-10
_MAX_DECAY = 0.995
# Stopping rules of the tuning (both backends).
_MAX_ITER, _FTOL, _GTOL = 200, 1e-9, 1e-4


@dataclass(frozen=True)
class KernelPrior:
    """Prior ``N(0, scale * K)`` on one FIR block of ``size`` coefficients.

    Attributes
    ----------
    kind : {"tc", "dc"}
    size : int
    scale : float
        Prior variance of the first coefficient.
    decay : float
        Exponential decay per lag, in (0, 1).
    corr : float
        Correlation between neighbouring coefficients (DC only), in (-1, 1).
    """

    kind: str
    size: int
    scale: float
    decay: float
    corr: float = 0.0

    def covariance(self) -> np.ndarray:
        return self.scale * kernel_matrix(self.kind, self.size, self.decay, self.corr)

    def precision(self) -> np.ndarray:
        """``(scale * K)^-1`` in closed form: both kernels have tridiagonal (scaled) inverses."""
        return _precision(self.kind, self.size, self.decay, self.corr) / self.scale

    def sqrt(self) -> np.ndarray:
        """A square root ``L`` with ``L L^T = scale * K``, in closed form."""
        return np.sqrt(self.scale) * _sqrt(self.kind, self.size, self.decay, self.corr)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "size": self.size, "scale": self.scale, "decay": self.decay, "corr": self.corr}

    @classmethod
    def from_dict(cls, d: dict) -> KernelPrior:
        return cls(str(d["kind"]), int(d["size"]), float(d["scale"]), float(d["decay"]), float(d.get("corr", 0.0)))


@functools.lru_cache(maxsize=64)
def _indices(size: int) -> tuple[np.ndarray, ...]:
    """Index grids of a kernel of this size (1-based): ``max(i, j)``, ``i + j`` and ``|i - j|`` (integers, for
    table lookups) and the same as floats (for products), cached: the tuning asks for them at every step."""
    i = np.arange(1, size + 1)
    grids = (np.maximum(i[:, None], i[None, :]), i[:, None] + i[None, :], np.abs(i[:, None] - i[None, :]))
    out = grids + tuple(g.astype(float) for g in grids)
    for g in out:
        g.setflags(write=False)
    return out


def _powers(base: float, top: int) -> np.ndarray:
    """``base**k`` for k = 0..top, by table lookup rather than elementwise ``**`` on a grid (much faster)."""
    return base ** np.arange(top + 1, dtype=float)


def kernel_matrix(kind: str, size: int, decay: float, corr: float = 0.0) -> np.ndarray:
    """The stable-spline kernel ``K`` of shape (size, size), indices 1..size."""
    grid_max, grid_sum, grid_lag = _indices(size)[:3]
    if kind == "tc":
        return _powers(decay, size)[grid_max]
    if kind == "dc":
        return _powers(np.sqrt(decay), 2 * size)[grid_sum] * _powers(corr, size)[grid_lag]
    raise ValueError(f"unknown kernel kind {kind!r}; use 'tc' or 'dc'")


def _precision(kind: str, n: int, decay: float, corr: float) -> np.ndarray:
    """Inverse of the unit-scale kernel.

    TC is the covariance of a Brownian motion run backwards through the times ``decay^i``, DC is an AR(1)
    correlation between ``decay^(i/2)`` scalings: both have tridiagonal inverses.
    """
    P = np.zeros((n, n))
    idx = np.arange(n)
    if kind == "tc":
        s = decay ** np.arange(1, n + 1, dtype=float)  # s_1 > s_2 > ... > s_n
        if n == 1:
            return np.array([[1.0 / s[0]]])
        gaps = s[:-1] - s[1:]
        diag = np.empty(n)
        diag[0] = 1.0 / gaps[0]
        diag[1:-1] = 1.0 / gaps[1:] + 1.0 / gaps[:-1]
        diag[-1] = 1.0 / s[-1] + 1.0 / gaps[-1]
        P[idx, idx] = diag
        P[idx[:-1], idx[1:]] = P[idx[1:], idx[:-1]] = -1.0 / gaps
        return P
    if kind == "dc":
        scale = decay ** (-np.arange(1, n + 1, dtype=float) / 2.0)  # D^-1
        if n == 1:
            return np.array([[1.0 / decay]])
        diag = np.full(n, 1.0 + corr * corr)
        diag[0] = diag[-1] = 1.0
        P[idx, idx] = diag
        P[idx[:-1], idx[1:]] = P[idx[1:], idx[:-1]] = -corr
        return scale[:, None] * (P / (1.0 - corr * corr)) * scale[None, :]
    raise ValueError(f"unknown kernel kind {kind!r}; use 'tc' or 'dc'")


def _sqrt(kind: str, n: int, decay: float, corr: float) -> np.ndarray:
    """Closed-form square root of the unit-scale kernel (see :func:`_precision`)."""
    i = np.arange(n)
    if kind == "tc":
        s = np.append(decay ** np.arange(1, n + 1, dtype=float), 0.0)
        steps = np.sqrt(s[:-1] - s[1:])  # x_i = sum_{k >= i} sqrt(s_k - s_{k+1}) z_k
        return np.where(i[None, :] >= i[:, None], steps[None, :], 0.0)
    if kind == "dc":
        # AR(1): x_0 = z_0, x_i = corr x_{i-1} + sqrt(1 - corr^2) z_i, then scaled by decay^((i+1)/2).
        lag = i[:, None] - i[None, :]
        L = np.where(lag >= 0, corr ** np.maximum(lag, 0), 0.0) * np.sqrt(1.0 - corr * corr)
        L[:, 0] = corr ** i
        return decay ** ((i[:, None] + 1.0) / 2.0) * L
    raise ValueError(f"unknown kernel kind {kind!r}; use 'tc' or 'dc'")


def _dkernel(kind: str, n: int, decay: float, corr: float) -> list[np.ndarray]:
    """Derivatives of the unit-scale kernel with respect to logit(decay) [and atanh(corr)]."""
    _, grid_sum_i, grid_lag_i, grid_max, grid_sum, grid_lag = _indices(n)
    K = kernel_matrix(kind, n, decay, corr)
    if kind == "tc":
        return [K * grid_max * (1.0 - decay)]
    d_decay = K * grid_sum * (0.5 * (1.0 - decay))
    # d corr^l / d atanh(corr) = l corr^(l-1) (1 - corr^2)
    if abs(corr) > 1e-6:
        d_corr = K * grid_lag * ((1.0 - corr * corr) / corr)
    else:  # written without dividing by corr
        shifted = np.concatenate([[0.0], _powers(corr, n - 1)])[grid_lag_i]
        d_corr = _powers(np.sqrt(decay), 2 * n)[grid_sum_i] * shifted * grid_lag * (1.0 - corr * corr)
    return [d_decay, d_corr]


def _nlml(gram, rhs, yty, n_rows, s2, priors, *, gradient: bool):
    """``-2 log p(Y)`` and, optionally, its gradient in the packed hyperparameters (see :func:`_pack`).

    With ``W = Phi' Sigma^-1 Phi`` and ``g = Phi' Sigma^-1 y``, both from the Gram matrix, the derivative along a
    change ``dP`` of the prior covariance is ``tr(W dP) - g' dP g``.
    """
    # The prior is block diagonal: every product with L is done block by block (a third less work than dense).
    blocks, start = [], 0
    for p in priors:
        blocks.append((slice(start, start + p.size), p.sqrt()))
        start += p.size
    LtG = np.empty_like(gram)  # L' G
    for blk, Lb in blocks:
        LtG[blk] = Lb.T @ gram[blk]
    S = np.empty_like(gram)  # I + L' G L / s2
    for blk, Lb in blocks:
        S[:, blk] = LtG[:, blk] @ Lb
    S /= s2
    S[np.diag_indices_from(S)] += 1.0
    Ltr = np.concatenate([Lb.T @ rhs[blk] for blk, Lb in blocks])
    # Raw LAPACK: these matrices are small, and scipy.linalg's wrappers cost more than the factorisation.
    ch, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        return (np.inf, None) if gradient else np.inf
    v, _ = lapack.dtrtrs(ch, Ltr, lower=1)
    value = float((yty - float(v @ v) / s2) / s2 + 2.0 * np.sum(np.log(np.diag(ch))) + n_rows * np.log(s2))
    if not gradient:
        return value
    w, _ = lapack.dtrtrs(ch, v, lower=1, trans=1)
    theta = np.concatenate([Lb @ w[blk] for blk, Lb in blocks]) / s2
    g = (rhs - gram @ theta) / s2
    X, _ = lapack.dtrtrs(ch, LtG, lower=1)  # ch^-1 L' G
    grad: list = []
    for p, (blk, _) in zip(priors, blocks):
        Xb = X[:, blk]
        Wb = gram[blk, blk] / s2 - Xb.T @ Xb / (s2 * s2)  # diagonal block of W = Phi' Sigma^-1 Phi
        gb = g[blk]
        K = p.covariance()
        dPs = [K] + [p.scale * d for d in _dkernel(p.kind, p.size, p.decay, p.corr)]
        grad.extend(float(np.sum(Wb * dP) - gb @ dP @ gb) for dP in dPs)
    return value, np.asarray(grad)


def _nlml_rust(gram, rhs, yty, n_rows, s2, priors, *, gradient: bool):
    """:func:`_nlml` in the Rust core (``cdmpm._core.neg_log_marginal_likelihood``), the GIL released."""
    from . import _core

    value, grad = _core.neg_log_marginal_likelihood(
        gram, rhs, float(yty), float(n_rows), float(s2),
        [(p.kind, p.size, p.scale, p.decay, p.corr) for p in priors], gradient)
    if not gradient:
        return value
    return (value, grad) if np.isfinite(value) else (np.inf, None)


_BACKENDS = {"rust": _nlml_rust, "numpy": _nlml}


def neg_log_marginal_likelihood(gram, rhs, yty, n_rows, s2, priors: list[KernelPrior], *,
                                backend: str = "rust") -> float:
    """``-2 log p(Y)`` of the linear-Gaussian regression (see module docstring), from the normal equations.

    ``backend="numpy"`` is the reference the Rust core is tested against."""
    return _BACKENDS[backend](np.ascontiguousarray(gram, float), np.ascontiguousarray(rhs, float), float(yty),
                              n_rows, s2, priors, gradient=False)


def _pack(p: KernelPrior) -> list[float]:
    x = [np.log(p.scale), np.log(p.decay / (1.0 - p.decay))]
    if p.kind == "dc":
        x.append(np.arctanh(p.corr))
    return x


def _bounds(kind: str, size: int) -> list[tuple[float, float]]:
    min_decay = _MIN_DECAY_POWER ** (1.0 / max(size, 1))
    logit = lambda d: float(np.log(d / (1.0 - d)))  # noqa: E731
    b = [(-60.0, 60.0), (logit(min_decay), logit(_MAX_DECAY))]
    if kind == "dc":
        b.append((-3.0, 3.0))  # |corr| <= 0.995
    return b


def _unpack(kind: str, size: int, x) -> tuple[KernelPrior, int]:
    decay = float(1.0 / (1.0 + np.exp(-x[1])))
    scale = float(np.exp(x[0]))
    if kind == "dc":
        return KernelPrior(kind, size, scale, decay, float(np.tanh(x[2]))), 3
    return KernelPrior(kind, size, scale, decay), 2


@dataclass
class TuningResult:
    priors: list[KernelPrior]
    s2: float
    objective: float
    evaluations: int = 0
    success: bool = True
    message: str = ""


def tune_priors(gram, rhs, yty, n_rows, blocks: list[tuple[str, int]], *, s2: float | None = None,
                initial: list[KernelPrior] | None = None, backend: str = "rust") -> TuningResult:
    """Maximise the marginal likelihood over the hyperparameters of block-diagonal kernel priors.

    Parameters
    ----------
    gram, rhs, yty, n_rows : normal equations of the pooled regression (``n_rows`` stacked rows).
    blocks : list of (kind, size)
        The FIR blocks in the order of the regression's columns.
    s2 : float, optional
        Noise variance; by default the residual variance of a barely regularised least-squares fit.
    initial : list of KernelPrior, optional
        Start point (default: scale from the least-squares coefficients, decay 0.8, corr 0.9).
    backend : {"rust", "numpy"}
        ``"rust"`` (default): the objective, its gradient and the search all in the core, the GIL released
        (a projected quasi-Newton method); ``"numpy"``: scipy's L-BFGS-B on the NumPy objective, the reference.
        Both stop on the same rules and reach the same optimum to the tuning's tolerance.

    Quasi-Newton with the analytic gradient, within bounds that keep the penalty usable.
    """
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be 'rust' or 'numpy', got {backend!r}")
    nlml = _BACKENDS[backend]
    gram = np.ascontiguousarray(gram, dtype=float)
    rhs = np.ascontiguousarray(rhs, dtype=float)
    n = gram.shape[0]
    if sum(size for _, size in blocks) != n:
        raise ValueError("block sizes do not add up to the number of regression columns")
    if s2 is None or initial is None:
        ridge = 1e-8 * max(np.trace(gram) / max(n, 1), 1e-300)
        theta_ls = np.linalg.solve(gram + ridge * np.eye(n), rhs)
    if s2 is None:
        s2 = max((yty - rhs @ theta_ls) / max(n_rows - n, 1), 1e-12 * yty / max(n_rows, 1), 1e-300)
    if initial is None:
        initial, start = [], 0
        for kind, size in blocks:
            seg = theta_ls[start : start + size]
            scale = max(float(np.mean(seg[: max(1, min(3, size))] ** 2)), 1e-12)
            initial.append(KernelPrior(kind, size, scale, 0.8, 0.9 if kind == "dc" else 0.0))
            start += size
    bounds = [b for kind, size in blocks for b in _bounds(kind, size)]
    x0 = np.clip(np.concatenate([_pack(p) for p in initial]), [b[0] for b in bounds], [b[1] for b in bounds])

    def priors_of(x):
        out, i = [], 0
        for kind, size in blocks:
            p, used = _unpack(kind, size, x[i:])
            out.append(p)
            i += used
        return out

    lower, upper = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    if backend == "rust":
        # The whole search in the core, the GIL released: a projected quasi-Newton method on the stopping
        # rules of the L-BFGS-B call below (the same optimum to the tuning's tolerance, not bit for bit).
        from . import _core

        x, fun, _, evaluations, success, message = _core.tune_kernel_priors(
            gram, rhs, float(yty), float(n_rows), float(s2), [(k, int(n)) for k, n in blocks], x0, lower, upper,
            max_iter=_MAX_ITER, ftol=_FTOL, gtol=_GTOL)
        return TuningResult(priors_of(x), float(s2), float(fun), int(evaluations), bool(success), str(message))

    count = [0]

    def objective(x):
        count[0] += 1
        val, grad = nlml(gram, rhs, yty, n_rows, s2, priors_of(x), gradient=True)
        if not np.isfinite(val):
            return 1e300, np.zeros_like(x)
        return val, grad

    res = optimize.minimize(objective, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lower, upper)),
                            options={"maxiter": _MAX_ITER, "ftol": _FTOL, "gtol": _GTOL})
    return TuningResult(priors_of(res.x), float(s2), float(res.fun), count[0], bool(res.success), str(res.message))
