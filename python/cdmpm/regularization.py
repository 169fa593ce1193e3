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

from dataclasses import dataclass, field

import numpy as np
from scipy import optimize

__all__ = ["KernelPrior", "kernel_matrix", "tune_priors", "neg_log_marginal_likelihood"]

# Hyperparameters are kept where the penalty s2 * K^-1 stays numerically usable (K^-1 grows like decay^-n).
_MIN_DECAY_POWER = 1e-10
_MAX_DECAY = 0.995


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
        """``(scale * K)^-1`` (TC has a closed-form tridiagonal inverse; DC is inverted numerically)."""
        if self.kind == "tc":
            return _tc_inverse(self.size, self.decay) / self.scale
        K = self.covariance()
        return np.linalg.inv(0.5 * (K + K.T))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "size": self.size, "scale": self.scale, "decay": self.decay, "corr": self.corr}

    @classmethod
    def from_dict(cls, d: dict) -> "KernelPrior":
        return cls(str(d["kind"]), int(d["size"]), float(d["scale"]), float(d["decay"]), float(d.get("corr", 0.0)))


def kernel_matrix(kind: str, size: int, decay: float, corr: float = 0.0) -> np.ndarray:
    """The stable-spline kernel ``K`` of shape (size, size), indices 1..size."""
    i = np.arange(1, size + 1, dtype=float)
    if kind == "tc":
        return decay ** np.maximum(i[:, None], i[None, :])
    if kind == "dc":
        return decay ** ((i[:, None] + i[None, :]) / 2.0) * corr ** np.abs(i[:, None] - i[None, :])
    raise ValueError(f"unknown kernel kind {kind!r}; use 'tc' or 'dc'")


def _tc_inverse(n: int, decay: float) -> np.ndarray:
    """Inverse of the TC kernel: it is the covariance of a Brownian motion run backwards, so tridiagonal."""
    s = decay ** np.arange(1, n + 1, dtype=float)  # s_1 > s_2 > ... > s_n
    if n == 1:
        return np.array([[1.0 / s[0]]])
    gaps = s[:-1] - s[1:]  # s_k - s_{k+1} > 0
    P = np.zeros((n, n))
    diag = np.empty(n)
    diag[0] = 1.0 / gaps[0]
    diag[1:-1] = 1.0 / gaps[1:] + 1.0 / gaps[:-1]
    diag[-1] = 1.0 / s[-1] + 1.0 / gaps[-1]
    P[np.arange(n), np.arange(n)] = diag
    off = -1.0 / gaps
    P[np.arange(n - 1), np.arange(1, n)] = off
    P[np.arange(1, n), np.arange(n - 1)] = off
    return P


def _block_sqrt(priors: list[KernelPrior]) -> np.ndarray:
    """Block-diagonal lower square root ``L`` of the joint prior covariance (``P = L L^T``)."""
    total = sum(p.size for p in priors)
    L = np.zeros((total, total))
    start = 0
    for p in priors:
        K = p.covariance()
        w, V = np.linalg.eigh(0.5 * (K + K.T))
        L[start : start + p.size, start : start + p.size] = V * np.sqrt(np.clip(w, 0.0, None))
        start += p.size
    return L


def neg_log_marginal_likelihood(gram, rhs, yty, n_rows, s2, priors: list[KernelPrior]) -> float:
    """``-2 log p(Y)`` of the linear-Gaussian regression (see module docstring), from the normal equations."""
    L = _block_sqrt(priors)
    S = np.eye(L.shape[0]) + L.T @ gram @ L / s2
    try:
        ch = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return np.inf
    v = np.linalg.solve(ch, L.T @ rhs)
    fit = (yty - float(v @ v) / s2) / s2
    return float(fit + 2.0 * np.sum(np.log(np.diag(ch))) + n_rows * np.log(s2))


def _pack(p: KernelPrior) -> list[float]:
    x = [np.log(p.scale), np.log(p.decay / (1.0 - p.decay))]
    if p.kind == "dc":
        x.append(np.arctanh(p.corr))
    return x


def _unpack(kind: str, size: int, x) -> tuple[KernelPrior, int]:
    min_decay = _MIN_DECAY_POWER ** (1.0 / max(size, 1))
    decay = float(np.clip(1.0 / (1.0 + np.exp(-x[1])), min_decay, _MAX_DECAY))
    scale = float(np.exp(np.clip(x[0], -60.0, 60.0)))
    if kind == "dc":
        return KernelPrior(kind, size, scale, decay, float(np.tanh(np.clip(x[2], -4.0, 4.0)))), 3
    return KernelPrior(kind, size, scale, decay), 2


@dataclass
class TuningResult:
    priors: list[KernelPrior]
    s2: float
    objective: float
    evaluations: int = 0
    success: bool = True
    message: str = ""
    history: list = field(default_factory=list)


def tune_priors(gram, rhs, yty, n_rows, blocks: list[tuple[str, int]], *, s2: float | None = None,
                initial: list[KernelPrior] | None = None) -> TuningResult:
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
    """
    gram = np.asarray(gram, dtype=float)
    rhs = np.asarray(rhs, dtype=float)
    n = gram.shape[0]
    if sum(size for _, size in blocks) != n:
        raise ValueError("block sizes do not add up to the number of regression columns")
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
    x0 = np.concatenate([_pack(p) for p in initial])

    def priors_of(x):
        out, i = [], 0
        for kind, size in blocks:
            p, used = _unpack(kind, size, x[i:])
            out.append(p)
            i += used
        return out

    count = [0]

    def objective(x):
        count[0] += 1
        val = neg_log_marginal_likelihood(gram, rhs, yty, n_rows, s2, priors_of(x))
        return val if np.isfinite(val) else 1e300

    res = optimize.minimize(objective, x0, method="Nelder-Mead",
                            options={"xatol": 1e-3, "fatol": 1e-3, "maxfev": 400 * x0.size})
    return TuningResult(priors_of(res.x), float(s2), float(res.fun), count[0], bool(res.success), str(res.message))
