"""Per-window features of the mismatch monitor (SPEC section 4) and the variance-based baseline.

Each identified window (kept as a :class:`WindowEstimate`) gives three vectors, one per model part:

- temporal (:func:`temporal_features`): by default the summary ``[logit f, ir_d / ir_(d+1)]``
  (:func:`temporal_summary`); or impulse-response coefficients of the temporal model at unit steady-state gain
  (parametric, nonparametric, or both),
- spatial (:func:`spatial_features`): by default the summary of two log gains, near and far from an actuator's
  centre (:func:`spatial_summary`); or the steady-state response at 0..p-1 bins (the knots ``c`` after step 6,
  or those of the ARX-Hammerstein model itself, ``c_als * B(1) / A(1)``),
- noise: coefficients 1..``n_noise`` of the impulse response of ``1/A(q)``.

Why the summaries are the defaults, measured on the condition grid: ``docs/monitoring.md``.

The baseline is the variance-based performance index ``eta = min(1, J_train / J)``, ``J`` the mean over bins of
the output variance in a window (paper Fig. 5, after Lu et al. 2017a).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._params import ParamsMixin
from ._validate import check_int
from .errors import DataError, DimensionError, ParameterError
from .model import SpatialParams, spatial_response

__all__ = [
    "FEATURE_PARTS",
    "FeatureMap",
    "Nominal",
    "NoiseFeatures",
    "SpatialFeatures",
    "TemporalFeatures",
    "WindowEstimate",
    "default_features",
    "register_part",
    "SPATIAL_KINDS",
    "TEMPORAL_KINDS",
    "noise_features",
    "output_variance",
    "spatial_features",
    "temporal_features",
]

#: Coefficients of ``1/A`` whose standard errors a :class:`WindowEstimate` keeps (SPEC's noise feature length).
NOISE_SE_LAGS = 30


@dataclass(frozen=True)
class WindowEstimate:
    """What the monitor keeps of one window's identification: enough to build every feature, in plain arrays.

    Attributes
    ----------
    a, b, c, c_als, f, h, delay
        As in :class:`cdmpm.IdentificationResult`.
    spatial : ndarray of shape (4,)
        ``theta_S`` as (gain, width, divergence, attenuation).
    excitation : float
    identifiable : bool
        False for a window that could not be identified (every other field is then NaN).
    f_se : float
        Standard error of ``f`` (NaN if unknown).
    spatial_se : ndarray of shape (4,)
        Delta-method standard errors of ``theta_S`` (NaN if unknown).
    alignment, alignment_se : ndarray of shape (2,)
        The window's mapping error ``(delta0, delta1)`` and its standard errors (:mod:`cdmpm.alignment`; NaN when
        the identifier did not estimate it).
    alignment_c, alignment_c_als : ndarray of shape (p,)
        The knots fitted with the estimated mapping, after and before step 6 (NaN likewise).
    first_lag_share, first_lag_share_se : float
        As in :class:`cdmpm.IdentificationResult` (NaN in records written before it was kept).
    knot_sums_cov : ndarray of shape (p, 3)
        Row ``K - 1`` for ``K = 1 .. p``: the variance of the knot sum ``c_0 + 2 (c_1 + ... + c_(K-1))``, its
        covariance with ``c_K`` and the variance of ``c_K`` (0 for ``K = p``), from the knots' covariance with
        the temporal model held (``IdentificationResult.covariance["c_given_temporal"]``): what the spatial
        summary's standard errors need at any radius (:func:`spatial_summary_se`). NaN in records written before
        it was kept.
    noise_se : ndarray of shape (NOISE_SE_LAGS,)
        Standard errors of coefficients 1..30 of ``1/A`` (:meth:`cdmpm.IdentificationResult.noise_impulse_response_se`;
        NaN in records written before they were kept). Kept for studies of the noise part; its detector does not
        use them (:class:`NoiseFeatures`).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    c_als: np.ndarray
    f: float
    h: float
    delay: int
    spatial: np.ndarray
    excitation: float
    identifiable: bool
    f_se: float = float("nan")
    spatial_se: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    alignment: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    alignment_se: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    alignment_c: np.ndarray = field(default_factory=lambda: np.zeros(0))
    alignment_c_als: np.ndarray = field(default_factory=lambda: np.zeros(0))
    first_lag_share: float = float("nan")
    first_lag_share_se: float = float("nan")
    noise_se: np.ndarray = field(default_factory=lambda: np.full(NOISE_SE_LAGS, np.nan))
    knot_sums_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    _ARRAYS = ("a", "b", "c", "c_als", "spatial", "spatial_se", "alignment", "alignment_se", "alignment_c",
               "alignment_c_als", "noise_se", "knot_sums_cov")
    # Arrays added after the first records were written: (name, shape of a missing one given p).
    _LATER = {"alignment": lambda p: (2,), "alignment_se": lambda p: (2,), "alignment_c": lambda p: (p,),
              "alignment_c_als": lambda p: (p,), "noise_se": lambda p: (NOISE_SE_LAGS,),
              "knot_sums_cov": lambda p: (p, 3)}
    _SCALARS = ("f", "h", "delay", "excitation", "identifiable", "f_se", "first_lag_share", "first_lag_share_se")
    # Scalars added after the first records were written (NaN in a record without them).
    _LATER_SCALARS = ("first_lag_share", "first_lag_share_se")

    @classmethod
    def from_result(cls, res) -> WindowEstimate:
        s = res.spatial
        p = np.asarray(res.c).size
        al = getattr(res, "alignment", None)
        mapping = {"alignment": np.full(2, np.nan), "alignment_se": np.full(2, np.nan),
                   "alignment_c": np.full(p, np.nan), "alignment_c_als": np.full(p, np.nan)}
        if al is not None:
            mapping = {"alignment": al.as_array(), "alignment_se": al.se_array(),
                       "alignment_c": np.asarray(al.c, float), "alignment_c_als": np.asarray(al.c_als, float)}
        return cls(np.asarray(res.a, float), np.asarray(res.b, float), np.asarray(res.c, float),
                   np.asarray(res.c_als, float), float(res.f), float(res.h), int(res.delay),
                   np.array([s.gain, s.width, s.divergence, s.attenuation]), float(res.diagnostics.excitation), True,
                   float(res.f_se), res.spatial_se.as_array() if res.covariance else np.full(4, np.nan), **mapping,
                   first_lag_share=float(res.first_lag_share), first_lag_share_se=float(res.first_lag_share_se),
                   noise_se=res.noise_impulse_response_se(NOISE_SE_LAGS),
                   knot_sums_cov=knot_sums_covariance(res.covariance.get("c_given_temporal"), p))

    @property
    def has_alignment(self) -> bool:
        """Whether the window's mapping error was estimated."""
        return bool(np.all(np.isfinite(self.alignment)))

    def shape_at_mapping(self) -> WindowEstimate:
        """This estimate with the knots ``c`` and ``c_als`` fitted with the estimated mapping (itself when the
        mapping was not estimated): what the shape part reads under ``WindowIdentifier(shape_at_mapping=True)``,
        so that a misaligned mapping is not taken for a changed shape."""
        if not (self.identifiable and self.has_alignment):
            return self
        return replace(self, c=self.alignment_c.copy(), c_als=self.alignment_c_als.copy())

    @classmethod
    def missing(cls, na: int, nb: int, p: int, delay: int) -> WindowEstimate:
        nan = float("nan")
        return cls(np.full(na, nan), np.full(nb + 1, nan), np.full(p, nan), np.full(p, nan), nan, nan, int(delay),
                   np.full(4, nan), nan, False, alignment_c=np.full(p, nan), alignment_c_als=np.full(p, nan),
                   knot_sums_cov=np.full((p, 3), nan))

    def noise_impulse_response(self, n: int = 30) -> np.ndarray:
        from .identify import noise_impulse_response

        return noise_impulse_response(self, n)

    def temporal_impulse_response(self, n: int = 50, *, parametric: bool = True) -> np.ndarray:
        from .identify import temporal_impulse_response

        return temporal_impulse_response(self, n, parametric=parametric)

    @staticmethod
    def stack(estimates) -> dict:
        """Arrays of a list of estimates, one row per window (for NPZ files)."""
        estimates = list(estimates)
        return {k: np.array([getattr(e, k) for e in estimates])
                for k in WindowEstimate._ARRAYS + WindowEstimate._SCALARS}

    @staticmethod
    def unstack(arrays) -> list:
        """The inverse of :meth:`stack`."""
        n = len(arrays["f"])
        row = lambda k, i: np.asarray(arrays[k][i], float)  # noqa: E731
        # (records written before the standard errors were kept have none: NaN)
        f_se = arrays["f_se"] if "f_se" in arrays else np.full(n, np.nan)
        spatial_se = arrays["spatial_se"] if "spatial_se" in arrays else np.full((n, 4), np.nan)
        p = np.asarray(arrays["c"]).shape[1] if n else 0
        later = {k: (arrays[k] if k in arrays else np.full((n, *shape(p)), np.nan))
                 for k, shape in WindowEstimate._LATER.items()}
        scalars = {k: (arrays[k] if k in arrays else np.full(n, np.nan)) for k in WindowEstimate._LATER_SCALARS}

        def added(i: int) -> dict[str, Any]:
            return {**{k: np.asarray(v[i], float) for k, v in later.items()},
                    **{k: float(v[i]) for k, v in scalars.items()}}

        return [WindowEstimate(row("a", i), row("b", i), row("c", i), row("c_als", i), float(arrays["f"][i]),
                               float(arrays["h"][i]), int(arrays["delay"][i]), row("spatial", i),
                               float(arrays["excitation"][i]), bool(arrays["identifiable"][i]), float(f_se[i]),
                               np.asarray(spatial_se[i], float), **added(i)) for i in range(n)]


#: The temporal feature vectors :func:`temporal_features` can build.
TEMPORAL_KINDS = ("summary", "lag_ratio", "pole", "parametric", "nonparametric", "combined")
#: The spatial feature vectors :func:`spatial_features` can build.
SPATIAL_KINDS = ("summary", "nonparametric", "rescaled")


def temporal_features(res, n: int, kind: str, *, n_nonparametric: int | None = None) -> np.ndarray:
    """Temporal feature vector of an :class:`~cdmpm.IdentificationResult` or :class:`WindowEstimate`.

    ``"summary"``: :func:`temporal_summary` (2 values); ``"lag_ratio"``: the first release's summary, ``[logit f,
    ir_d / ir_(d+1)]`` of the nonparametric response; ``"pole"``: the first value of either, ``logit f``;
    ``"parametric"``: the unit-gain IR of ``q^-d h / (1 - f q^-1)`` (``n`` values); ``"nonparametric"``: the
    unit-gain IR of ``q^-d B(q) / A(q)`` (``n`` values); ``"combined"``: the parametric IR (``n`` values)
    followed by the first ``n_nonparametric`` (default ``n``) values of the nonparametric one.
    """
    if kind == "summary":
        return temporal_summary(res)
    if kind == "lag_ratio":
        return temporal_lag_ratio(res)
    if kind == "pole":
        return temporal_summary(res)[:1]
    if kind == "parametric":
        return res.temporal_impulse_response(n, parametric=True)
    if kind == "nonparametric":
        return res.temporal_impulse_response(n, parametric=False)
    if kind == "combined":
        m = n if n_nonparametric is None else int(n_nonparametric)
        return np.concatenate([res.temporal_impulse_response(n, parametric=True),
                               res.temporal_impulse_response(m, parametric=False)])
    raise ValueError(f"unknown temporal feature kind {kind!r}; use one of {TEMPORAL_KINDS}")


def _logit_pole(res) -> float:
    f = float(np.clip(res.f, 1e-12, 1 - 1e-12))
    return float(np.log(f / (1.0 - f)))


def temporal_summary(res) -> np.ndarray:
    """``[logit f, first-lag share]``: the first-order pole on a scale where its spread is symmetric, and the
    response at the delay relative to the first-order model's (``first_lag_share``: 1 with the nominal delay, 0
    when the delay is a scan longer). Both come from the output-error fit, which a change of the noise model
    alone moves little (docs/monitoring.md)."""
    return np.array([_logit_pole(res), float(res.first_lag_share)])


def temporal_lag_ratio(res) -> np.ndarray:
    """``[logit f, ir_d / ir_(d+1)]``: the pole, and the ratio of the first two lags of the nonparametric
    unit-gain response ``B / A`` (which a longer delay lowers, and a change of the noise model moves too)."""
    d = int(res.delay)
    ir = res.temporal_impulse_response(d + 2, parametric=False)
    return np.array([_logit_pole(res), ir[d] / ir[d + 1] if ir[d + 1] != 0 else np.nan])


def spatial_summary(res, radius: float) -> np.ndarray:
    """``[log g_near, log g_far]``: the logarithms of the steady-state response summed over the bins closer than
    ``radius`` and ``2 radius`` to an actuator's centre, SPEC's knots ``c`` after step 6: ``c_0 + 2 (c_1 + ... +
    c_(K-1)) + 2 (r - K) c_K`` with ``K = floor(r)`` (the knot at the boundary weighted by the fraction of it
    within ``r``, so the sums move smoothly with the radius; an integer ``r`` sums the knots ``0 .. r - 1``).

    A gain change moves both alike; a wider (or narrower) response moves the far sum against the near one. Sums
    of knots average out the knot-to-knot noise of a closed-loop window, and neither leans on the four-parameter
    fit of step 7 (whose gain, width and divergence trade along a flat valley).
    """
    c = np.asarray(res.c, dtype=float)
    out = []
    for r in (float(radius), 2.0 * float(radius)):
        k = int(min(max(np.floor(r), 1), c.size))
        total = c[0] + 2.0 * np.sum(c[1:k])
        frac = r - k
        if 0.0 < frac and k < c.size:
            total += 2.0 * frac * c[k]
        out.append(np.log(total) if total > 0 else np.nan)
    return np.array(out)


def _knot_weights(r: float, p: int) -> np.ndarray:
    """The weights of the knots in :func:`spatial_summary`'s sum within radius ``r``."""
    w = np.zeros(p)
    k = int(min(max(np.floor(r), 1), p))
    w[0] = 1.0
    w[1:k] = 2.0
    if 0.0 < r - k and k < p:
        w[k] = 2.0 * (r - k)
    return w


def knot_sums_covariance(cov, p: int) -> np.ndarray:
    """:attr:`WindowEstimate.knot_sums_cov` of the knots' covariance ``cov`` (p x p; NaN rows where it is None or
    not finite)."""
    out = np.full((p, 3), np.nan)
    if cov is None:
        return out
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (p, p) or not np.all(np.isfinite(cov)):
        return out
    for K in range(1, p + 1):
        w = _knot_weights(float(K), p)  # the sum of knots 0 .. K - 1
        out[K - 1, 0] = w @ cov @ w
        out[K - 1, 1] = w @ cov[:, K] if K < p else 0.0
        out[K - 1, 2] = cov[K, K] if K < p else 0.0
    return out


def spatial_summary_se(est, radius: float) -> np.ndarray:
    """Standard errors of :func:`spatial_summary` ``[log g_near, log g_far]`` of a :class:`WindowEstimate`, with
    the temporal model held (delta method on :attr:`WindowEstimate.knot_sums_cov`; NaN where it is unknown).

    They leave out the step-5 gain's error that the spatial part removes by conditioning on the temporal summary
    (:class:`SpatialFeatures`, ``given_temporal``), so they are the spread of normal windows given it: over the
    condition grid's normal windows, that spread is 0.98-1.08 times the median standard error (medians over 20
    seeds by condition; ``benches/se_spread.py``, docs/monitoring.md "0.10").
    """
    V = np.asarray(est.knot_sums_cov, dtype=float)
    c = np.asarray(est.c, dtype=float)
    out = np.full(2, np.nan)
    if V.shape != (c.size, 3):
        return out
    for i, r in enumerate((float(radius), 2.0 * float(radius))):
        k = int(min(max(np.floor(r), 1), c.size))
        frac = r - k if k < c.size and r > k else 0.0  # (the boundary knot's share, as spatial_summary)
        var = V[k - 1, 0] + 4.0 * frac * V[k - 1, 1] + 4.0 * frac * frac * V[k - 1, 2]
        total = float(_knot_weights(r, c.size) @ c)
        if np.isfinite(var) and var >= 0.0 and total > 0.0:
            out[i] = np.sqrt(var) / total
    return out


#: The near sum's radius in half-widths at half maximum of the response (``MismatchMonitor(local_radius=
#: "response")``; the far sum's is twice it): about where the main lobe has fallen to a fifth of its peak.
RADIUS_PER_HALF_WIDTH = 1.5


def response_radius(spatial, bin_width: float, p: int) -> float:
    """The spatial summary's radius (bins) for the response of the training windows: ``RADIUS_PER_HALF_WIDTH``
    half-widths at half maximum of the step-7 response at the median of their ``theta_S`` (rows of ``spatial``,
    shape ``(n, 4)``; rows that are not finite are left out), rounded to whole bins and at least 2.

    The response's own extent, not the actuator spacing, is what separates the knots that carry its gain from
    those that are mostly noise; the parametric fit's median reads the half-width to about 3 % on the condition
    grid. Whole bins, because the median's error then moves the radius of few runs, and those by a whole knot
    (measured against the unrounded radius in docs/monitoring.md). NaN when no row is finite or the response has
    no half maximum within its ``p`` knots.
    """
    S = np.asarray(spatial, dtype=float).reshape(-1, 4)
    S = S[np.all(np.isfinite(S), axis=1)]
    if S.shape[0] == 0:
        return float("nan")
    med = np.median(S, axis=0)
    if not (med[0] != 0 and med[1] > 0):
        return float("nan")
    params = SpatialParams(abs(float(med[0])), float(med[1]), float(med[2]), float(med[3]))
    x = np.linspace(0.0, (int(p) - 1) * float(bin_width), 40 * int(p))
    b = spatial_response(x, params) / spatial_response(0.0, params)
    below = np.flatnonzero(b < 0.5)
    if below.size == 0 or below[0] == 0:
        return float("nan")
    i = int(below[0])
    half = x[i - 1] + (b[i - 1] - 0.5) / (b[i - 1] - b[i]) * (x[i] - x[i - 1])  # (linear between grid points)
    return float(max(2, round(RADIUS_PER_HALF_WIDTH * half / float(bin_width))))


def spatial_features(res, kind: str = "nonparametric", *, radius: float = 6, n_local: int | None = None) -> np.ndarray:
    """Spatial feature vector: ``"summary"``, :func:`spatial_summary` at ``radius`` bins (2 values), or the
    steady-state response at the knots, shape (p,). (``n_local``: the name of ``radius`` before 0.6, deprecated.)

    ``"rescaled"``: ``c`` after step 6 (gain from the first-order fit of step 5); ``"nonparametric"``: the knots of
    the identified ARX-Hammerstein model times its steady-state temporal gain, ``c_als * B(1) / A(1)``, which does
    not lean on the first-order fit (so a temporal mismatch moves it less).
    """
    if n_local is not None:
        import warnings

        warnings.warn("spatial_features(n_local=) is deprecated: use radius=", DeprecationWarning, stacklevel=2)
        radius = n_local
    if kind == "summary":
        return spatial_summary(res, radius)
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
    from . import _core

    y = np.ascontiguousarray(y, dtype=float)
    if y.ndim != 2:
        raise DimensionError(f"y must be two-dimensional (n_scans, n_bins), got shape {y.shape}")
    mask = None if valid_bins is None else np.ascontiguousarray(valid_bins, dtype=bool)
    _, count, variance, _ = _core.column_stats(y, mask)  # one pass each for the means and the squares
    ok = count >= 2
    if not ok.any():
        return float("nan")
    return float(np.mean(variance[ok]))


# -- the feature map of each model part -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Nominal:
    """The model the monitor's windows are read against: the controller's actuator centres (bins), the bin width
    (mm), the delay (samples), and the number ``p`` of spatial knots identified."""

    centres: np.ndarray
    bin_width: float
    delay: int
    p: int
    radius: float | None = None

    @property
    def local_radius(self) -> float:
        """The spatial summary's radius in bins (:func:`spatial_summary`): ``radius`` (the training windows'
        response, :func:`response_radius`) or, when None, twice the median actuator spacing rounded to whole bins
        (at least 2; about two zones of a centre: the rule of saved formats up to 5)."""
        if self.radius is not None:
            return float(self.radius)
        c = np.asarray(self.centres, dtype=float)
        spacing = float(np.median(np.abs(np.diff(c)))) if c.size > 1 else 1.0
        return float(max(2, int(round(2.0 * spacing))))


class FeatureMap(ParamsMixin, abc.ABC):
    """A model part's feature map: ``part(est, nominal)`` is the feature vector of one window.

    Subclasses set ``name`` (the part's name in reports) and ``process`` (True for a part of the process model,
    whose votes the noise-onset hold-off holds), and implement ``size``, ``check`` and ``__call__``.
    """

    name = ""
    process = True
    #: What the part needs the identifier to estimate beyond the defaults (``"alignment"``: the mapping error).
    needs: tuple = ()

    @abc.abstractmethod
    def check(self, nominal) -> None:
        """Raise :class:`~cdmpm.errors.ParameterError` naming a bad parameter."""

    @abc.abstractmethod
    def size(self, nominal) -> int:
        """Length of the feature vector."""

    @abc.abstractmethod
    def __call__(self, est: WindowEstimate, nominal) -> np.ndarray:
        """The feature vector of one identifiable window."""

    def standard_errors(self, est: WindowEstimate, nominal) -> np.ndarray:
        """The window's own standard errors of its feature vector (delta method), shape ``(size,)``; NaN where the
        part has none (the default). ``PartDetector(scale="window")`` scales the features by them."""
        return np.full(self.size(nominal), np.nan)

    def n_covariates(self, nominal) -> int:
        """Trailing entries of the feature vector that the detector conditions on instead of testing (0)."""
        return 0

    def to_dict(self) -> dict:
        return {"part": self.name, "params": self.get_params()}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.get_params() == other.get_params()

    __hash__ = None  # type: ignore[assignment]  # mutable, as scikit-learn's estimators


class TemporalFeatures(FeatureMap):
    """Temporal feature vector (:func:`temporal_features`).

    Parameters
    ----------
    kind : {"summary", "lag_ratio", "pole", "parametric", "nonparametric", "combined"}
        Default ``"summary"``, ``[logit f, first-lag share]`` (:func:`temporal_summary`, docs/monitoring.md);
        ``"lag_ratio"`` the first release's ``[logit f, ir_d / ir_(d+1)]``.
    n_lags : int
        Impulse-response length of the IR kinds (lag 0 first, default 50, at least ``delay + 1``).
    n_nonparametric : int
        Lags of the nonparametric IR in ``"combined"`` (default 10).
    given_spatial : bool
        Append the spatial summary ``[log g_near, log g_far]`` (:func:`spatial_summary`) as covariates that the
        detector conditions on (:meth:`n_covariates`): the pole's estimation error moves the window's gains
        with it, so the gains tell how much of a pole's deviation is error (:class:`SpatialFeatures`,
        ``given_temporal``, the other way round).
    """

    name = "temporal"
    _PARAMS = ("kind", "n_lags", "n_nonparametric", "given_spatial")

    def __init__(self, kind="summary", n_lags=50, n_nonparametric=10, given_spatial=False):
        self.kind = kind
        self.n_lags = n_lags
        self.n_nonparametric = n_nonparametric
        self.given_spatial = given_spatial

    def check(self, nominal) -> None:
        if self.kind not in TEMPORAL_KINDS:
            raise ParameterError(f"temporal features kind must be one of {TEMPORAL_KINDS}, got {self.kind!r}")
        check_int(self.n_lags, "n_lags", minimum=nominal.delay + 1)
        check_int(self.n_nonparametric, "n_nonparametric", minimum=nominal.delay + 1)
        if not isinstance(self.given_spatial, (bool, np.bool_)):
            raise ParameterError(f"temporal features given_spatial must be True or False, got {self.given_spatial!r}")

    def size(self, nominal) -> int:
        return {"summary": 2, "lag_ratio": 2, "pole": 1, "parametric": int(self.n_lags),
                "nonparametric": int(self.n_lags),
                "combined": int(self.n_lags) + int(self.n_nonparametric)}[self.kind] + self.n_covariates(nominal)

    def n_covariates(self, nominal) -> int:
        return 2 if self.given_spatial else 0

    def __call__(self, est, nominal) -> np.ndarray:
        x = temporal_features(est, int(self.n_lags), self.kind, n_nonparametric=int(self.n_nonparametric))
        return np.concatenate([x, spatial_summary(est, nominal.local_radius)]) if self.given_spatial else x

    def standard_errors(self, est, nominal) -> np.ndarray:
        """``"summary"`` and ``"pole"``: ``f_se / (f (1 - f))`` (the delta method for ``logit f``) and
        ``first_lag_share_se``; NaN for the other kinds."""
        if self.kind not in ("summary", "pole"):
            return super().standard_errors(est, nominal)
        f = float(np.clip(est.f, 1e-12, 1 - 1e-12))
        se = np.array([float(est.f_se) / (f * (1.0 - f)), float(est.first_lag_share_se)])
        return se[:self.size(nominal) - self.n_covariates(nominal)]


class SpatialFeatures(FeatureMap):
    """Spatial feature vector (:func:`spatial_features`).

    Parameters
    ----------
    kind : {"summary", "nonparametric", "rescaled"}
        Default ``"summary"``: the log gains within the monitor's ``local_radius`` of a centre and within twice it
        (:attr:`Nominal.local_radius`; by default 1.5 half-widths of the training windows' response).
    given_temporal : bool
        Append the temporal summary ``[logit f, first-lag share]`` (:func:`temporal_summary`) as covariates that
        the detector conditions on (:meth:`n_covariates`). A window's steady-state gains are its step-5 gain
        ``h / (1 - f)`` times the knots, so an error of the pole moves them with it: over normal windows they
        correlate with ``logit f`` by 0.7-0.9. Conditioning removes that share of their spread while the temporal
        summary is within its normal range, and does not condition on one that really moved (a temporal change;
        :func:`cdmpm.detectors.covariate_taper`).
    """

    name = "spatial"
    _PARAMS = ("kind", "given_temporal")

    def __init__(self, kind="summary", given_temporal=True):
        self.kind = kind
        self.given_temporal = given_temporal

    def check(self, nominal) -> None:
        if self.kind not in SPATIAL_KINDS:
            raise ParameterError(f"spatial features kind must be one of {SPATIAL_KINDS}, got {self.kind!r}")
        if not isinstance(self.given_temporal, (bool, np.bool_)):
            raise ParameterError(f"spatial features given_temporal must be True or False, got {self.given_temporal!r}")

    def size(self, nominal) -> int:
        return (2 if self.kind == "summary" else int(nominal.p)) + self.n_covariates(nominal)

    def n_covariates(self, nominal) -> int:
        return 2 if self.given_temporal else 0

    def __call__(self, est, nominal) -> np.ndarray:
        x = spatial_features(est, self.kind, radius=nominal.local_radius)
        return np.concatenate([x, temporal_summary(est)]) if self.given_temporal else x

    def standard_errors(self, est, nominal) -> np.ndarray:
        """``"summary"``: :func:`spatial_summary_se` (given the temporal model: the spread left once the
        temporal summary is conditioned on), NaN for the covariates; NaN for the other kinds."""
        if self.kind != "summary":
            return super().standard_errors(est, nominal)
        return np.concatenate([spatial_summary_se(est, nominal.local_radius),
                               np.full(self.n_covariates(nominal), np.nan)])


class NoiseFeatures(FeatureMap):
    """Noise feature vector: coefficients 1..``n_lags`` of ``1/A(q)`` (default 5).

    SPEC's 30 coefficients add dimensions that the few training windows cannot calibrate; the first five carry
    every noise change of the condition grid (docs/monitoring.md).
    """

    name = "noise"
    process = False
    _PARAMS = ("n_lags",)

    def __init__(self, n_lags=5):
        self.n_lags = n_lags

    def check(self, nominal) -> None:
        check_int(self.n_lags, "n_lags", minimum=1)

    def size(self, nominal) -> int:
        return int(self.n_lags)

    def __call__(self, est, nominal) -> np.ndarray:
        return noise_features(est, int(self.n_lags))

    # No standard_errors: the windows keep theirs (WindowEstimate.noise_se), but they are up to 1.2 times too small
    # where the bins are correlated, and pooling them into the threshold's scale raised the noise part's false
    # alarms on the grid (rho = 0: 1.2 % -> 2.0 % of normal windows, seeds 0-19; benches/noise_errors.py).


#: Feature maps by part name; :func:`register_part` adds one (reports and verdicts name parts by these keys).
FEATURE_PARTS: dict = {"temporal": TemporalFeatures, "spatial": SpatialFeatures, "noise": NoiseFeatures}


def register_part(cls) -> type:
    """Make a :class:`FeatureMap` subclass available to monitors and their saved files under ``cls.name``.

    The class sets ``name``, ``process`` and ``_PARAMS`` (its keyword arguments) and implements ``check``,
    ``size`` and ``__call__``; usable as a decorator.
    """
    if not (isinstance(cls, type) and issubclass(cls, FeatureMap)) or not cls.name:
        raise ParameterError("register_part needs a feature-map class with a name")
    FEATURE_PARTS[cls.name] = cls
    return cls


def default_features() -> dict:
    """The default feature map of every built-in part, in report order (temporal, spatial, noise)."""
    return {"temporal": TemporalFeatures(), "spatial": SpatialFeatures(), "noise": NoiseFeatures()}


def feature_from_dict(d: dict) -> FeatureMap:
    """The inverse of ``part.to_dict()``."""
    try:
        cls = FEATURE_PARTS[d["part"]]
        return cls(**d["params"])
    except (KeyError, TypeError) as exc:
        raise DataError(f"not a saved feature map: {type(exc).__name__}: {exc}") from None
