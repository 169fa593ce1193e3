"""The CD process model: spatial response, actuator-to-bin mapping, spatial basis, temporal and noise filters.

Conventions (SPEC section 1): arrays are time-major float64, ``y`` of shape ``(n_scans, n_bins)`` and ``u`` of
shape ``(n_scans, n_actuators)``; lengths in millimetres; actuator ``j`` responds around the float bin coordinate
``centres[j]`` (bin ``i``'s centre is at ``i``).

The plant is ``y(t) = g(q^-1) G u(t-d) + v(t)`` with ``g = h / (1 - f q^-1)``, ``h = 1 - f`` (unit steady-state
gain: all gain lives in ``G``) and ``v(t) = H(q^-1) e(t)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from ._validate import as_float_vector, check_int, check_positive, check_real
from .errors import DimensionError, ParameterError

__all__ = [
    "SpatialParams",
    "NoiseModel",
    "CDProcess",
    "spatial_response",
    "spatial_knots",
    "uniform_centres",
    "zone_centres",
    "mapped_centres",
    "basis_matrices",
    "response_matrix",
    "knots_to_matrix",
    "pole_from_time_constant",
]


@dataclass(frozen=True)
class SpatialParams:
    """Parameters ``theta_S`` of the spatial response (paper eq. 3-4).

    Attributes
    ----------
    gain : float
        Steady-state gain ``gamma`` (output units per actuator unit).
    width : float
        Response width ``xi`` in millimetres.
    divergence : float
        Divergence ``beta`` (dimensionless): separation of the two lobes of the response.
    attenuation : float
        Attenuation ``alpha`` (dimensionless): how fast the Gaussian envelope decays.
    """

    gain: float
    width: float
    divergence: float
    attenuation: float

    def __post_init__(self) -> None:
        for name in ("gain", "width", "divergence", "attenuation"):
            object.__setattr__(self, name, check_real(getattr(self, name), f"SpatialParams.{name}"))
        check_positive(self.width, "SpatialParams.width")
        if self.attenuation < 0:
            raise ParameterError(f"SpatialParams.attenuation must be >= 0, got {self.attenuation!r}")

    def as_array(self) -> np.ndarray:
        """``(gain, width, divergence, attenuation)`` as an array of shape (4,)."""
        return np.array([self.gain, self.width, self.divergence, self.attenuation], dtype=float)

    @classmethod
    def from_array(cls, values) -> SpatialParams:
        v = as_float_vector(values, "spatial parameters")
        if v.shape != (4,):
            raise ParameterError(
                f"spatial parameters need 4 values (gain, width, divergence, attenuation), got {v.shape}"
            )
        return cls(float(v[0]), float(v[1]), float(v[2]), float(v[3]))

    def replace(self, **changes) -> SpatialParams:
        return dataclasses.replace(self, **changes)


def spatial_response(x, params: SpatialParams) -> np.ndarray:
    """Spatial response ``b(x)`` of one actuator at CD distance ``x`` (mm) from its response centre.

    ``b(x) = (phi(x/xi + beta) + phi(x/xi - beta)) / 2``, ``phi(r) = gamma exp(-alpha r^2) cos(pi r)``.
    """
    x = np.asarray(x, dtype=float)
    r = x / params.width

    def phi(r):
        return params.gain * np.exp(-params.attenuation * r * r) * np.cos(np.pi * r)

    return 0.5 * (phi(r + params.divergence) + phi(r - params.divergence))


def spatial_knots(params: SpatialParams, bin_width: float, p: int) -> np.ndarray:
    """Knot values ``c_k = b((k-1) * bin_width)``, k = 1..p: the spatial model in the basis of the ``E_k``."""
    check_positive(bin_width, "bin_width")
    return spatial_response(np.arange(check_int(p, "p", minimum=1)) * float(bin_width), params)


def uniform_centres(n_actuators: int, bins_per_actuator: int) -> np.ndarray:
    """Response centres of a uniform mapping: ``centres[j] = k*j + (k-1)/2`` with ``k`` bins per actuator."""
    n_actuators = check_int(n_actuators, "n_actuators", minimum=1)
    k = check_int(bins_per_actuator, "bins_per_actuator", minimum=1)
    return k * np.arange(n_actuators, dtype=float) + (k - 1) / 2.0


def zone_centres(
    n_actuators: int,
    zone_width: float,
    bin_width: float,
    *,
    offset: float = 0.0,
    shrinkage: float = 0.0,
) -> np.ndarray:
    """Response centres (float bin coordinates) of actuator zones mapped onto the scanner's bins.

    Actuator ``j``'s zone centre sits at ``(j + 1/2) * zone_width`` across the headbox. The sheet shrinks by the
    fraction ``shrinkage`` between the actuators and the scanner, and its edge lands ``offset`` mm from the start of
    bin 0, so the centre reaches the scanner at ``offset + (1 - shrinkage) * (j + 1/2) * zone_width`` mm; bin ``i``
    spans ``[i, i+1) * bin_width`` with its centre at coordinate ``i``.

    With ``zone_width = k * bin_width`` and no offset or shrinkage this equals :func:`uniform_centres`.
    """
    zone_width = check_positive(zone_width, "zone_width")
    bin_width = check_positive(bin_width, "bin_width")
    offset = check_real(offset, "offset")
    shrinkage = check_real(shrinkage, "shrinkage")
    if not 0.0 <= shrinkage < 1.0:
        raise ParameterError(f"shrinkage must be a fraction in [0, 1), got {shrinkage!r}")
    n_actuators = check_int(n_actuators, "n_actuators", minimum=1)
    position = offset + (1.0 - shrinkage) * (np.arange(n_actuators) + 0.5) * zone_width
    return position / bin_width - 0.5


def mapped_centres(centres, delta0: float = 0.0, delta1: float = 0.0) -> np.ndarray:
    """Centres moved by a mapping error: ``centres + delta0 + delta1 * (centres - mid)``.

    ``mid`` is the sheet's centre in the actuators' frame, halfway between the first and the last centre, so
    ``delta0`` (bins) shifts every centre alike and ``delta1`` (a fraction) stretches the mapping about the middle:
    the shift grows linearly from 0 there to ``delta1 * half_span`` bins at the edges. A sheet that shrinks 1 %
    more than the controller assumes has ``delta1 = -0.01``.
    """
    centres = as_float_vector(centres, "centres")
    delta0 = check_real(delta0, "delta0")
    delta1 = check_real(delta1, "delta1")
    mid = 0.5 * (centres[0] + centres[-1])
    return centres + delta0 + delta1 * (centres - mid)


def _interp_weights(n_bins: int, centres: np.ndarray, p: int):
    """Yield (bin i, actuator j, knot k, weight) of the linear interpolation of |i - centres[j]| onto the knots.

    A distance ``d`` in ``[k, k+1)`` bins puts weight ``1 - (d - k)`` on knot ``k`` and ``d - k`` on knot ``k+1``.
    Knot ``p`` is an implicit zero: the response tapers linearly to 0 over ``[p-1, p)`` and is 0 from ``p`` on, so
    integer distances give exactly the paper's 0/1 basis (distance ``p-1`` uses knot ``p-1``, i.e. ``c_p``).
    """
    rows, cols, knots, weights = [], [], [], []
    bins = np.arange(n_bins, dtype=float)
    for j, centre in enumerate(centres):
        dist = np.abs(bins - centre)
        inside = np.nonzero(dist < p)[0]
        d = dist[inside]
        k0 = np.floor(d).astype(int)
        frac = d - k0
        for i, k, fr in zip(inside, k0, frac):
            for knot, weight, use in ((k, 1.0 - fr, fr < 1.0), (k + 1, fr, fr > 0.0 and k + 1 < p)):
                if use:
                    rows.append(i)
                    cols.append(j)
                    knots.append(knot)
                    weights.append(weight)
    return (
        np.asarray(rows, dtype=np.intp),
        np.asarray(cols, dtype=np.intp),
        np.asarray(knots, dtype=np.intp),
        np.asarray(weights, dtype=float),
    )


def basis_matrices(n_bins: int, centres, p: int) -> np.ndarray:
    """Dense spatial basis ``E`` of shape ``(p, n_bins, n_actuators)`` with ``G(c) = sum_k c_k E_k``.

    Dense on purpose: this is the plain reference the Rust core (which applies ``E_k`` as a sparse operator) is
    tested against, and what small studies use.
    """
    centres = as_float_vector(centres, "centres")
    n_bins = check_int(n_bins, "n_bins", minimum=1)
    p = check_int(p, "p", minimum=1)
    E = np.zeros((p, n_bins, centres.size))
    rows, cols, knots, weights = _interp_weights(n_bins, centres, p)
    np.add.at(E, (knots, rows, cols), weights)
    return E


def knots_to_matrix(c, n_bins: int, centres, p: int | None = None) -> np.ndarray:
    """``G(c) = sum_k c_k E_k`` of shape ``(n_bins, n_actuators)`` from knot values ``c`` of shape (p,)."""
    c = as_float_vector(c, "c")
    if p is not None and check_int(p, "p", minimum=1) != c.size:
        raise DimensionError(f"c has {c.size} knots but p = {p}")
    E = basis_matrices(n_bins, centres, c.size)
    return np.tensordot(c, E, axes=1)


def response_matrix(params: SpatialParams, n_bins: int, centres, bin_width: float, p: int) -> np.ndarray:
    """``G(theta_S)`` of shape ``(n_bins, n_actuators)``: ``G_ij = b_p((i - centres[j]) * bin_width)``.

    Truncated at ``p`` bins: entries with ``|i - centres[j]| >= p`` are zero.
    """
    if not isinstance(params, SpatialParams):
        raise TypeError(f"params must be a SpatialParams, got {type(params).__name__}")
    centres = as_float_vector(centres, "centres")
    check_positive(bin_width, "bin_width")
    n_bins = check_int(n_bins, "n_bins", minimum=1)
    p = check_int(p, "p", minimum=1)
    dist = np.arange(n_bins, dtype=float)[:, None] - centres[None, :]
    G = spatial_response(dist * bin_width, params)
    G[np.abs(dist) >= p] = 0.0
    return G


def pole_from_time_constant(time_constant: float, ts: float) -> float:
    """``f = exp(-Ts / Tp)`` of the first-order temporal model."""
    check_positive(time_constant, "time_constant")
    check_positive(ts, "ts")
    return float(np.exp(-ts / time_constant))


@dataclass(frozen=True)
class NoiseModel:
    """Output noise ``v(t) = H(q^-1) e(t)``: one monic, stable, inversely stable filter for all bins.

    ``e(t)`` is white in time with spatial covariance ``Sigma_ij = variance * rho^|i-j|``.

    Parameters
    ----------
    num, den : sequence of float
        Coefficients of ``H`` in powers of ``q^-1``; both must start with 1 (monic).
    variance : float
        Variance ``s2`` of ``e(t)`` per bin (default 0.01).
    rho : float
        Correlation between neighbouring bins, ``|rho| < 1`` (default 0: spatially white).
    """

    num: tuple = (1.0,)
    den: tuple = (1.0,)
    variance: float = 0.01
    rho: float = 0.0

    def __post_init__(self) -> None:
        num = tuple(float(v) for v in as_float_vector(self.num, "NoiseModel.num"))
        den = tuple(float(v) for v in as_float_vector(self.den, "NoiseModel.den"))
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        object.__setattr__(self, "variance", check_real(self.variance, "NoiseModel.variance"))
        object.__setattr__(self, "rho", check_real(self.rho, "NoiseModel.rho"))
        for name, poly in (("num", num), ("den", den)):
            if abs(poly[0] - 1.0) > 1e-12:
                raise ParameterError(f"NoiseModel.{name} must be monic (first coefficient 1), got {poly!r}")
            if len(poly) > 1 and np.max(np.abs(np.roots(poly))) >= 1.0:
                what = "stable" if name == "den" else "inversely stable"
                raise ParameterError(f"NoiseModel.{name} has a root on or outside the unit circle: H must be {what}")
        if not (np.isfinite(self.variance) and self.variance >= 0):
            raise ParameterError(f"NoiseModel.variance must be >= 0, got {self.variance!r}")
        if not (np.isfinite(self.rho) and abs(self.rho) < 1):
            raise ParameterError(f"NoiseModel.rho must satisfy |rho| < 1, got {self.rho!r}")

    @classmethod
    def white(cls, variance: float = 0.01, rho: float = 0.0) -> NoiseModel:
        return cls((1.0,), (1.0,), variance, rho)

    def impulse_response(self, n: int) -> np.ndarray:
        """First ``n`` impulse-response coefficients of ``H`` (starting with h_0 = 1)."""
        x = np.zeros(check_int(n, "n", minimum=1))
        x[0] = 1.0
        return signal.lfilter(self.num, self.den, x)

    def inverse_impulse_response(self, n: int) -> np.ndarray:
        """First ``n`` coefficients of ``1/H``: the true ``A(q^-1)`` the identification approximates."""
        x = np.zeros(check_int(n, "n", minimum=1))
        x[0] = 1.0
        return signal.lfilter(self.den, self.num, x)

    def covariance(self, n_bins: int) -> np.ndarray:
        """Spatial covariance ``Sigma`` of ``e(t)``, shape (n_bins, n_bins)."""
        idx = np.arange(check_int(n_bins, "n_bins", minimum=1))
        return self.variance * self.rho ** np.abs(idx[:, None] - idx[None, :])

    def replace(self, **changes) -> NoiseModel:
        return dataclasses.replace(self, **changes)


#: Example 1's high-pass noise filter (paper Sec. 5.1).
PAPER_NOISE_EXAMPLE_1 = NoiseModel((1.0, -0.6, 0.3, -0.1), (1.0, 0.4, 0.1, 0.05), 0.01)


@dataclass(frozen=True)
class CDProcess:
    """A cross-directional process: ``y(t) = g(q^-1) G u(t-d) + v(t)``.

    Parameters
    ----------
    n_bins : int
        Number of CD measurement bins ``m``.
    centres : array_like of shape (n_actuators,)
        Response centre of each actuator in bin coordinates (see :func:`uniform_centres`, :func:`zone_centres`).
    bin_width : float
        Width of one CD bin in mm.
    spatial : SpatialParams
        Spatial response parameters ``theta_S``.
    pole : float
        Temporal pole ``f = exp(-Ts/Tp)``, ``0 <= f < 1``; the temporal gain is ``h = 1 - f``.
    delay : int
        Transport delay ``d >= 1`` in samples.
    ts : float
        Sampling interval (scan time) in seconds.
    p : int
        Truncation of the spatial response in bins (the number of knots of the spatial model).
    noise : NoiseModel
        The output noise.
    """

    n_bins: int
    centres: np.ndarray
    bin_width: float
    spatial: SpatialParams
    pole: float
    delay: int = 1
    ts: float = 12.0
    p: int = 30
    noise: NoiseModel = field(default_factory=NoiseModel)

    def __post_init__(self) -> None:
        centres = as_float_vector(self.centres, "centres").copy()
        centres.setflags(write=False)
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "n_bins", check_int(self.n_bins, "n_bins", minimum=1))
        object.__setattr__(self, "bin_width", check_positive(self.bin_width, "bin_width"))
        object.__setattr__(self, "ts", check_positive(self.ts, "ts"))
        pole = check_real(self.pole, "pole")
        if not 0.0 <= pole < 1.0:
            raise ParameterError(f"pole must lie in [0, 1), got {self.pole!r}")
        object.__setattr__(self, "pole", pole)
        object.__setattr__(self, "delay", check_int(self.delay, "delay", minimum=1))
        object.__setattr__(self, "p", check_int(self.p, "p", minimum=2))
        if not isinstance(self.spatial, SpatialParams):
            raise TypeError(f"spatial must be a SpatialParams, got {type(self.spatial).__name__}")
        if not isinstance(self.noise, NoiseModel):
            raise TypeError(f"noise must be a NoiseModel, got {type(self.noise).__name__}")

    @property
    def n_actuators(self) -> int:
        return int(self.centres.size)

    @property
    def h(self) -> float:
        """Temporal gain ``h = 1 - f`` (unit steady-state gain; the spatial gain is ``spatial.gain``)."""
        return 1.0 - self.pole

    @property
    def gain(self) -> float:
        """Deprecated: the temporal gain ``h`` (``gain`` means the spatial gain everywhere else)."""
        import warnings

        warnings.warn("CDProcess.gain is deprecated; use CDProcess.h (temporal) or CDProcess.spatial.gain",
                      DeprecationWarning, stacklevel=2)
        return self.h

    @property
    def time_constant(self) -> float:
        """Time constant ``Tp = -Ts / ln f`` in seconds."""
        return float("inf") if self.pole >= 1 else (-self.ts / np.log(self.pole) if self.pole > 0 else 0.0)

    @property
    def G(self) -> np.ndarray:
        """Steady-state response matrix ``G(theta_S)`` of shape (n_bins, n_actuators)."""
        return response_matrix(self.spatial, self.n_bins, self.centres, self.bin_width, self.p)

    @property
    def knots(self) -> np.ndarray:
        """True knot values ``c_k = b((k-1) * bin_width)`` of shape (p,)."""
        return spatial_knots(self.spatial, self.bin_width, self.p)

    def temporal_impulse_response(self, n: int) -> np.ndarray:
        """First ``n`` coefficients of ``q^-d g(q^-1)``, lag 0 first (unit steady-state gain)."""
        k = np.arange(int(n))
        out = np.zeros(int(n))
        after = k >= self.delay
        out[after] = self.h * self.pole ** (k[after] - self.delay)
        return out

    def replace(self, **changes) -> CDProcess:
        return dataclasses.replace(self, **changes)

    @classmethod
    def paper_example(cls, noise: NoiseModel | None = None) -> CDProcess:
        """The Example 1 plant (paper Sec. 5.1; SPEC section 5).

        m = 222 bins of 20.8398 mm, n = 74 actuators (3 bins each), Ts = 12 s, Tp = 126.5 s (f = 0.9095), d = 2,
        theta_S = (0.38, 269 mm, 0.10, 1.5), and the high-pass noise of Example 1 with variance 0.01.
        """
        ts = 12.0
        return cls(
            n_bins=222,
            centres=uniform_centres(74, 3),
            bin_width=20.8398,
            spatial=SpatialParams(0.38, 269.0, 0.10, 1.5),
            pole=pole_from_time_constant(126.5, ts),
            delay=2,
            ts=ts,
            p=30,
            noise=PAPER_NOISE_EXAMPLE_1 if noise is None else noise,
        )
