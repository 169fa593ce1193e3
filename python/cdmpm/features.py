"""Per-window features of the mismatch monitor (SPEC section 4) and the variance-based baseline.

Each identified window gives three vectors, one per model part:

- temporal: the first ``n_temporal`` impulse-response coefficients (lag 0 first) of the identified temporal model
  at unit steady-state gain (:func:`temporal_features`; which model is chosen is documented in
  :mod:`cdmpm.monitor`),
- spatial: the steady-state spatial response at 0..p-1 bins from an actuator's centre (:func:`spatial_features`:
  the knots ``c`` after step 6, or those of the ARX-Hammerstein model itself, ``c_als * B(1) / A(1)``),
- noise: coefficients 1..``n_noise`` of the impulse response of ``1/A(q)``.

The baseline is the variance-based performance index ``eta = min(1, J_train / J)``, ``J`` the mean over bins of
the output variance in a window (paper Fig. 5, after Lu et al. 2017a).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SPATIAL_KINDS",
    "TEMPORAL_KINDS",
    "noise_features",
    "output_variance",
    "spatial_features",
    "temporal_features",
]

#: The temporal feature vectors :func:`temporal_features` can build.
TEMPORAL_KINDS = ("parametric", "nonparametric", "combined")
#: The spatial feature vectors :func:`spatial_features` can build.
SPATIAL_KINDS = ("nonparametric", "rescaled")


def temporal_features(res, n: int, kind: str, *, n_nonparametric: int | None = None) -> np.ndarray:
    """Temporal feature vector of an :class:`~cdmpm.IdentificationResult`.

    ``"parametric"``: the unit-gain IR of ``q^-d h / (1 - f q^-1)`` (``n`` values); ``"nonparametric"``: the
    unit-gain IR of ``q^-d B(q) / A(q)`` (``n`` values); ``"combined"``: the parametric IR (``n`` values)
    followed by the first ``n_nonparametric`` (default ``n``) values of the nonparametric one.
    """
    if kind == "parametric":
        return res.temporal_impulse_response(n, parametric=True)
    if kind == "nonparametric":
        return res.temporal_impulse_response(n, parametric=False)
    if kind == "combined":
        m = n if n_nonparametric is None else int(n_nonparametric)
        return np.concatenate([res.temporal_impulse_response(n, parametric=True),
                               res.temporal_impulse_response(m, parametric=False)])
    raise ValueError(f"unknown temporal feature kind {kind!r}; use one of {TEMPORAL_KINDS}")


def spatial_features(res, kind: str = "nonparametric") -> np.ndarray:
    """Steady-state spatial response at the knots, shape (p,).

    ``"rescaled"``: ``c`` after step 6 (gain from the first-order fit of step 5); ``"nonparametric"``: the knots of
    the identified ARX-Hammerstein model times its steady-state temporal gain, ``c_als * B(1) / A(1)``, which does
    not lean on the first-order fit (so a temporal mismatch moves it less).
    """
    if kind == "rescaled":
        return np.asarray(res.c, dtype=float).copy()
    if kind == "nonparametric":
        gain = float(np.sum(res.b) / (1.0 + np.sum(res.a)))
        return np.asarray(res.c_als, dtype=float) * gain
    raise ValueError(f"unknown spatial feature kind {kind!r}; use one of {SPATIAL_KINDS}")


def noise_features(res, n: int) -> np.ndarray:
    """Coefficients 1..n of the impulse response of ``1/A(q)``, shape (n,)."""
    return res.noise_impulse_response(n)


def output_variance(y: np.ndarray, valid_bins: np.ndarray | None = None) -> float:
    """Mean over bins of the per-bin variance of ``y`` in one window (NaN scans and bins ignored).

    Returns NaN when no bin holds two readings.
    """
    y = np.asarray(y, dtype=float)
    if valid_bins is not None:
        y = y[:, np.asarray(valid_bins, bool)]
    counts = np.sum(~np.isnan(y), axis=0)
    ok = counts >= 2
    if not ok.any():
        return float("nan")
    return float(np.mean(np.nanvar(y[:, ok], axis=0, ddof=1)))
