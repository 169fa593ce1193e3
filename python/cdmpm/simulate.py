"""Closed-loop simulation of a time-varying CD plant under the CD-MPC (SPEC section 3).

Plant: ``y(t) = g_t(q^-1) G(t) u(t - d(t)) + v(t) + disturbance(t)``, ``g_t = h_t / (1 - f_t q^-1)``,
``h_t = 1 - f_t``, ``v(t) = H_t(q^-1) e(t)``, ``e(t) ~ N(0, Sigma_t)``, ``Sigma_ij = s2 rho^|i-j|``.
The temporal filter acts on ``G(t) u(t-d(t))`` in bin space, so a change of ``G`` reaches the output through the
process dynamics, as a real actuator-response change would. Any plant parameter can change at a scheduled
sample, as a step or a linear ramp (:class:`PlantChange`); the controller keeps the model it started with.

Time convention, per sample t: the plant produces ``y(t)``, the scanner measures it (with dead bins or a missing
scan as NaN), the controller computes ``u(t)`` from it, the actuators apply it (deadband, quantisation, stuck
actuators), and it reaches the output from ``y(t + d)`` on. Inputs before t = 0 are zero.
"""

from __future__ import annotations

import dataclasses
import numbers
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from ._threads import single_threaded_blas
from ._validate import as_float_matrix, as_float_vector, check_int, refuse_overwrite
from .errors import DimensionError, ParameterError
from .model import CDProcess, NoiseModel, SpatialParams, mapped_centres, response_matrix
from .mpc import CDMPC, CONSTRAINT_TYPES, QP_PATHS, MPCConfig

__all__ = [
    "ALIGNMENT_PARAMETERS",
    "CHANGE_PARAMETERS",
    "SPATIAL_PARAMETERS",
    "TEMPORAL_PARAMETERS",
    "PlantChange",
    "PlantHistory",
    "Realism",
    "SimulationResult",
    "SolverStats",
    "simulate",
]

SPATIAL_PARAMETERS = ("gain", "width", "divergence", "attenuation")
TEMPORAL_PARAMETERS = ("pole", "time_constant", "delay")
#: The mapping error: where the actuators really act on the sheet against the controller's ``centres``
#: (:func:`cdmpm.model.mapped_centres`): the global shift ``delta0`` (bins), the stretch ``delta1`` (the shift per
#: bin of distance from the sheet's centre, so -0.01 is a sheet that shrinks 1 % more) and ``wander`` (a slow
#: oscillation of ``delta0`` of amplitude ``value`` bins and period ``period`` samples).
ALIGNMENT_PARAMETERS = ("delta0", "delta1", "wander")
#: Parameters a :class:`PlantChange` can schedule.
CHANGE_PARAMETERS = SPATIAL_PARAMETERS + TEMPORAL_PARAMETERS + ("noise",) + ALIGNMENT_PARAMETERS


def _real(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if not np.isfinite(float(value)):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class PlantChange:
    """A scheduled change of one plant parameter: a step, or a linear ramp over ``ramp`` samples.

    Give exactly one of ``value`` (the new value), ``factor`` (multiplies the value in force at ``start``) or
    ``offset`` (added to it).

    Parameters
    ----------
    parameter : str
        One of ``"gain"``, ``"width"`` (mm), ``"divergence"``, ``"attenuation"`` (the spatial ``theta_S``),
        ``"pole"`` (f), ``"time_constant"`` (Tp in s; ramps linearly in Tp), ``"delay"`` (samples, steps only) or
        ``"noise"`` (``value`` a :class:`NoiseModel`; a ramp interpolates the filter coefficients, the variance and
        rho), or a mapping error (``ALIGNMENT_PARAMETERS``): ``"delta0"`` (shift of every true centre, bins),
        ``"delta1"`` (stretch of the mapping about the sheet's centre, a fraction) or ``"wander"`` (``value`` the
        amplitude in bins of a sine of ``period`` samples added to ``delta0``; a ramp ramps the amplitude). The
        mapping errors start at 0 and take ``value`` or ``offset``; the controller keeps the nominal centres.
    start : int
        Sample (after any warmup, i.e. an index into the result's arrays) where the change begins.
    value : float, int or NoiseModel, optional
        The new value.
    factor : float, optional
        New value = ``factor`` x the value in force at ``start``.
    offset : float, optional
        New value = the value in force at ``start`` + ``offset``.
    ramp : int
        0 for a step (the new value holds from ``start``); else the value moves linearly from the old value at
        ``start`` to the new one at ``start + ramp`` and stays there.
    period : int, optional
        ``"wander"`` only (and required there): the period of the oscillation in samples, >= 2.
    """

    parameter: str
    start: int
    value: object = None
    factor: float | None = None
    offset: float | None = None
    ramp: int = 0
    period: int | None = None

    def __post_init__(self) -> None:
        if self.parameter not in CHANGE_PARAMETERS:
            raise ParameterError(f"PlantChange.parameter must be one of {CHANGE_PARAMETERS}, got {self.parameter!r}")
        object.__setattr__(self, "start", check_int(self.start, "PlantChange.start", minimum=0))
        object.__setattr__(self, "ramp", check_int(self.ramp, "PlantChange.ramp", minimum=0))
        given = [k for k in ("value", "factor", "offset") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ParameterError(
                f"PlantChange({self.parameter!r}) needs exactly one of value, factor, offset; got {given or 'none'}"
            )
        if self.parameter == "noise":
            if not isinstance(self.value, NoiseModel):
                raise ParameterError(
                    "PlantChange('noise') needs value=NoiseModel(...) (factor and offset do not apply)"
                )
        else:
            for k in given:
                object.__setattr__(self, k, _real(getattr(self, k), f"PlantChange.{k}"))
        if self.parameter == "wander":
            if self.period is None:
                raise ParameterError("PlantChange('wander') needs period= (samples of one oscillation)")
            object.__setattr__(self, "period", check_int(self.period, "PlantChange.period", minimum=2))
        elif self.period is not None:
            raise ParameterError(f"PlantChange.period is for 'wander' only, not {self.parameter!r}")
        if self.parameter in ALIGNMENT_PARAMETERS and self.factor is not None:
            raise ParameterError(f"PlantChange({self.parameter!r}) takes value or offset, not factor (a mapping "
                                 "error starts at 0)")
        if self.parameter == "delta1" and isinstance(self.value, float) and not -0.5 < self.value < 0.5:
            raise ParameterError(f"PlantChange('delta1').value must be a fraction in (-0.5, 0.5), got {self.value!r}")
        if self.parameter == "delay":
            if self.ramp:
                raise ParameterError(
                    "PlantChange('delay') must be a step (ramp=0): a delay is a whole number of samples"
                )
            if self.factor is not None:
                raise ParameterError("PlantChange('delay') takes value or offset, not factor")
            for k in ("value", "offset"):
                v = getattr(self, k)
                if v is not None and not float(v).is_integer():
                    raise ParameterError(f"PlantChange('delay').{k} must be a whole number of samples, got {v!r}")

    @property
    def part(self) -> str:
        """The model part this change affects: ``"spatial"``, ``"temporal"``, ``"noise"`` or ``"alignment"``."""
        if self.parameter in SPATIAL_PARAMETERS:
            return "spatial"
        if self.parameter in ALIGNMENT_PARAMETERS:
            return "alignment"
        return "temporal" if self.parameter in TEMPORAL_PARAMETERS else "noise"

    @property
    def end(self) -> int:
        """Sample from which the new value holds in full."""
        return self.start + self.ramp

    def to_dict(self) -> dict:
        out: dict = {"parameter": self.parameter, "start": self.start, "ramp": self.ramp}
        if self.period is not None:
            out["period"] = self.period
        if self.parameter == "noise":
            nm = self.value
            assert isinstance(nm, NoiseModel)  # checked in __post_init__
            out.update(num=list(nm.num), den=list(nm.den), variance=nm.variance, rho=nm.rho)
        else:
            for k in ("value", "factor", "offset"):
                if getattr(self, k) is not None:
                    out[k] = getattr(self, k)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> PlantChange:
        d = dict(d)
        if d.get("parameter") == "noise":
            nm = NoiseModel(
                tuple(d.pop("num")), tuple(d.pop("den")), float(d.pop("variance", 0.01)), float(d.pop("rho", 0.0))
            )
            d["value"] = nm
        unknown = set(d) - {"parameter", "start", "value", "factor", "offset", "ramp", "period"}
        if unknown:
            raise ParameterError(f"PlantChange has no field(s) {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class Realism:
    """Imperfections of a real machine; every option is off by default.

    Parameters
    ----------
    deadband : float
        An actuator moves only when the commanded change exceeds this (units of u); else it stays put.
    quantisation : float
        Applied actuator values are rounded to multiples of this (units of u); 0 for none.
    dead_bins : tuple of int
        Bins that never give a reading (NaN columns in ``y``).
    edge_bins : int
        Bins at each sheet edge without readings (NaN columns), e.g. off-sheet bins.
    missing_scans : tuple of int
        Samples (after warmup) without a scan (NaN rows in ``y``); the controller holds its profile.
    missing_scan_rate : float
        Probability that a scan is missing, drawn independently per sample from the seeded generator.
    stuck_actuators : tuple of (int, int)
        ``(actuator, sample)``: from ``sample`` (after warmup) on, the actuator stops responding and keeps the
        value it had then.
    """

    deadband: float = 0.0
    quantisation: float = 0.0
    dead_bins: tuple = ()
    edge_bins: int = 0
    missing_scans: tuple = ()
    missing_scan_rate: float = 0.0
    stuck_actuators: tuple = ()

    def __post_init__(self) -> None:
        for name in ("deadband", "quantisation"):
            v = _real(getattr(self, name), f"Realism.{name}")
            if v < 0:
                raise ParameterError(f"Realism.{name} must be >= 0, got {v!r}")
            object.__setattr__(self, name, v)
        rate = _real(self.missing_scan_rate, "Realism.missing_scan_rate")
        if not 0.0 <= rate < 1.0:
            raise ParameterError(f"Realism.missing_scan_rate must lie in [0, 1), got {rate!r}")
        object.__setattr__(self, "missing_scan_rate", rate)
        object.__setattr__(self, "edge_bins", check_int(self.edge_bins, "Realism.edge_bins", minimum=0))
        object.__setattr__(
            self, "dead_bins", tuple(check_int(b, "Realism.dead_bins[]", minimum=0) for b in self.dead_bins)
        )
        object.__setattr__(
            self, "missing_scans", tuple(check_int(s, "Realism.missing_scans[]", minimum=0) for s in self.missing_scans)
        )
        stuck = []
        for item in self.stuck_actuators:
            if len(item) != 2:
                raise ParameterError(f"Realism.stuck_actuators entries must be (actuator, sample), got {item!r}")
            stuck.append(
                (
                    check_int(item[0], "Realism.stuck_actuators actuator", minimum=0),
                    check_int(item[1], "Realism.stuck_actuators sample", minimum=0),
                )
            )
        object.__setattr__(self, "stuck_actuators", tuple(stuck))

    @property
    def is_default(self) -> bool:
        return self == Realism()

    def valid_bins(self, n_bins: int) -> np.ndarray:
        """Boolean mask of shape (n_bins,): the bins that give readings."""
        valid = np.ones(n_bins, dtype=bool)
        if 2 * self.edge_bins >= n_bins:
            raise ParameterError(f"Realism.edge_bins={self.edge_bins} leaves no bins out of {n_bins}")
        if self.edge_bins:
            valid[: self.edge_bins] = False
            valid[n_bins - self.edge_bins :] = False
        for b in self.dead_bins:
            if b >= n_bins:
                raise ParameterError(f"Realism.dead_bins holds bin {b}, but the process has {n_bins} bins")
            valid[b] = False
        if not valid.any():
            raise ParameterError("Realism leaves no valid bins")
        return valid

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dead_bins"] = list(self.dead_bins)
        d["missing_scans"] = list(self.missing_scans)
        d["stuck_actuators"] = [list(s) for s in self.stuck_actuators]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Realism:
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ParameterError(f"Realism has no field(s) {sorted(unknown)}")
        for k in ("dead_bins", "missing_scans"):
            if k in d:
                d[k] = tuple(d[k])
        if "stuck_actuators" in d:
            d["stuck_actuators"] = tuple(tuple(s) for s in d["stuck_actuators"])
        return cls(**d)


@dataclass
class PlantHistory:
    """The true plant's parameters at every sample (the ground truth of a simulation).

    Attributes
    ----------
    gain, width, divergence, attenuation : ndarray of shape (n_samples,)
        ``theta_S`` over time (width in mm).
    pole : ndarray of shape (n_samples,)
        Temporal pole ``f`` (``h = 1 - f``).
    delay : ndarray of int of shape (n_samples,)
        Delay in samples.
    noise_num, noise_den : ndarray of shape (n_samples, L)
        Coefficients of ``H`` (zero-padded to a common length L).
    noise_variance, noise_rho : ndarray of shape (n_samples,)
        ``s2`` and ``rho`` of ``Sigma``.
    noise_index : ndarray of shape (n_samples,)
        Noise changes completed so far: 0 before the first, ramping to 1 over the first change, and so on.
    delta0, delta1 : ndarray of shape (n_samples,)
        The mapping error (``ALIGNMENT_PARAMETERS``): the shift in bins (wander included) and the stretch of the
        true centres against the controller's (:func:`cdmpm.model.mapped_centres`); empty in histories made
        before they were kept (read as zero).
    """

    gain: np.ndarray
    width: np.ndarray
    divergence: np.ndarray
    attenuation: np.ndarray
    pole: np.ndarray
    delay: np.ndarray
    noise_num: np.ndarray
    noise_den: np.ndarray
    noise_variance: np.ndarray
    noise_rho: np.ndarray
    noise_index: np.ndarray
    delta0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    delta1: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    def mapping_at(self, t: int) -> tuple:
        """``(delta0, delta1)`` at sample ``t`` (zeros when the history holds none)."""
        if self.delta0.size == 0:
            return 0.0, 0.0
        return float(self.delta0[t]), float(self.delta1[t])

    def spatial_at(self, t: int) -> SpatialParams:
        return SpatialParams(
            float(self.gain[t]), float(self.width[t]), float(self.divergence[t]), float(self.attenuation[t])
        )

    def noise_at(self, t: int) -> NoiseModel:
        num = np.trim_zeros(self.noise_num[t], "b")
        den = np.trim_zeros(self.noise_den[t], "b")
        return NoiseModel(tuple(num), tuple(den), float(self.noise_variance[t]), float(self.noise_rho[t]))

    def process_at(self, process: CDProcess, t: int) -> CDProcess:
        """The true plant at sample ``t`` as a :class:`CDProcess` (``process`` gives the nominal mapping, which the
        history's mapping error moves)."""
        d0, d1 = self.mapping_at(t)
        return process.replace(
            spatial=self.spatial_at(t), pole=float(self.pole[t]), delay=int(self.delay[t]), noise=self.noise_at(t),
            centres=mapped_centres(process.centres, d0, d1),
        )


@dataclass
class SolverStats:
    """What the MPC's QP solver did over the returned samples.

    Attributes
    ----------
    used_clarabel : ndarray of bool of shape (n_samples,)
        Steps clarabel solved.
    iterations : ndarray of int of shape (n_samples,)
        Interior-point iterations of the path that solved each step (0 when unconstrained).
    solve_time : ndarray of shape (n_samples,)
        QP wall time per step in seconds.
    n_failed : int
        Steps where clarabel did not solve the QP (the profile was held).
    total_time : float
        Wall time of the whole simulation in seconds (including warmup).
    path : ndarray of int8 of shape (n_samples,)
        Which path solved each step, as an index into :data:`cdmpm.mpc.QP_PATHS` ("unconstrained", "banded",
        "clarabel", "missing scan"); see :meth:`path_counts`.
    fallback : ndarray of bool of shape (n_samples,)
        Steps where the banded path gave no certificate and clarabel solved the QP instead.
    """

    used_clarabel: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    n_failed: int = 0
    total_time: float = 0.0
    path: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    fallback: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    @property
    def n_steps(self) -> int:
        return int(self.used_clarabel.size)

    @property
    def n_clarabel(self) -> int:
        return int(self.used_clarabel.sum())

    @property
    def clarabel_fraction(self) -> float:
        return self.n_clarabel / max(self.n_steps, 1)

    @property
    def clarabel_time(self) -> float:
        return float(self.solve_time[self.used_clarabel].sum())

    @property
    def n_fallback(self) -> int:
        """Steps where the banded path failed to certify and clarabel ran."""
        return int(self.fallback.sum())

    def path_counts(self) -> dict:
        """Steps per solver path, ``{"unconstrained": k, "banded": k, "clarabel": k, "missing scan": k}``."""
        counts = np.bincount(self.path, minlength=len(QP_PATHS)) if self.path.size else np.zeros(len(QP_PATHS))
        return {name: int(c) for name, c in zip(QP_PATHS, counts, strict=True)}

    def summary(self) -> str:
        paths = ", ".join(f"{k} {v}" for k, v in self.path_counts().items() if v)
        return (
            f"{self.n_steps} steps ({paths}; {self.n_fallback} fallbacks to clarabel), "
            f"{self.n_clarabel}/{self.n_steps} by clarabel ({100 * self.clarabel_fraction:.2f}%), "
            f"{int(self.iterations.sum())} iterations, {self.clarabel_time:.2f} s in clarabel, "
            f"{self.solve_time.sum():.2f} s in the QP, {self.total_time:.2f} s in total"
        )


@dataclass
class SimulationResult:
    """The data of one simulation (time-major, float64; warmup samples already dropped).

    Attributes
    ----------
    y : ndarray of shape (n_samples, n_bins)
        Measured output (NaN for dead bins and missing scans).
    u : ndarray of shape (n_samples, n_actuators)
        Actuator profile applied to the plant (after deadband, quantisation and stuck actuators).
    u_command : ndarray of shape (n_samples, n_actuators)
        Profile the controller (or the open-loop input) commanded; equals ``u`` without realism options.
    v : ndarray of shape (n_samples, n_bins)
        Output noise ``H(q^-1) e(t)``.
    e : ndarray of shape (n_samples, n_bins)
        Innovations ``e(t)``.
    plant : PlantHistory
        True plant parameters over time.
    active : dict of str to ndarray of bool of shape (n_samples,)
        Per constraint type (``"u_min", "u_max", "du_max", "avg_min", "avg_max", "bend_max"``): whether the
        applied move sat on it. All False in open loop.
    solver : SolverStats or None
        QP statistics (None in open loop).
    ts : float
        Sampling interval in s.
    centres : ndarray of shape (n_actuators,)
        Actuator response centres in bin coordinates.
    bin_width : float
        Bin width in mm.
    valid_bins : ndarray of bool of shape (n_bins,)
        Bins with readings.
    process : CDProcess
        The plant at t = 0 (the controller's nominal model).
    controller : MPCConfig or None
    changes : tuple of PlantChange
    seed : int
    warmup : int
        Samples simulated before ``y[0]`` and dropped.
    """

    y: np.ndarray
    u: np.ndarray
    u_command: np.ndarray
    v: np.ndarray
    e: np.ndarray
    plant: PlantHistory
    active: dict
    solver: SolverStats | None
    ts: float
    centres: np.ndarray
    bin_width: float
    valid_bins: np.ndarray
    process: CDProcess
    controller: MPCConfig | None
    changes: tuple = ()
    seed: int = 0
    warmup: int = 0

    @property
    def n_samples(self) -> int:
        return int(self.y.shape[0])

    def to_npz(self, path, *, overwrite: bool = False) -> None:
        """Write the data file of SPEC section 6 (keys ``y, u, ts, centres, bin_width, valid_bins``) plus the noise
        and the true parameters over time; refuses to overwrite unless ``overwrite=True``."""
        import pathlib

        path = pathlib.Path(path)
        refuse_overwrite(path, overwrite)
        extra = {f"true_{k}": v for k, v in dataclasses.asdict(self.plant).items()}
        with open(path, "wb") as fh:
            np.savez(
                fh,
                y=self.y,
                u=self.u,
                ts=np.float64(self.ts),
                centres=self.centres,
                bin_width=np.float64(self.bin_width),
                valid_bins=self.valid_bins,
                v=self.v,
                **extra,
            )


# ---------------------------------------------------------------------------------------------------------------
# Schedules


def _scalar_timeline(base: float, changes, T: int, offset: int) -> np.ndarray:
    """Value of one parameter at every internal sample, changes applied in order of their start."""
    vals = np.full(T, float(base))
    for ch in sorted(changes, key=lambda c: c.start):
        vals = _apply_change(vals, ch, offset)
    return vals


def _mapping_timeline(by_param: dict, T: int, offset: int) -> tuple:
    """``(delta0, delta1)`` at every internal sample: the stepped or ramped errors, plus each wander's sine (its
    amplitude stepped or ramped, its phase 0 at the change's start)."""
    delta0 = _scalar_timeline(0.0, by_param["delta0"], T, offset)
    delta1 = _scalar_timeline(0.0, by_param["delta1"], T, offset)
    t = np.arange(T, dtype=float)
    for ch in by_param["wander"]:
        amplitude = _apply_change(np.zeros(T), ch, offset)
        s = ch.start + offset
        delta0 = delta0 + amplitude * np.sin(2.0 * np.pi * (t - s) / float(ch.period)) * (t >= s)
    return delta0, delta1


def _check_parameter_range(name: str, vals: np.ndarray) -> None:
    if name == "width" and not np.all(vals > 0):
        raise ParameterError("scheduled changes drive the width to <= 0 mm")
    if name == "attenuation" and not np.all(vals >= 0):
        raise ParameterError("scheduled changes drive the attenuation below 0")
    if name == "pole" and not np.all((vals >= 0) & (vals < 1)):
        raise ParameterError("scheduled changes drive the pole f out of [0, 1)")
    if name == "delay" and not np.all(vals >= 1):
        raise ParameterError("scheduled changes drive the delay below 1 sample")


def _noise_timeline(base: NoiseModel, changes, T: int, offset: int):
    """Per-sample noise filter coefficients (T, L), variance, rho and the change index."""
    changes = sorted(changes, key=lambda c: c.start)
    L = max([len(base.num), len(base.den)] + [max(len(c.value.num), len(c.value.den)) for c in changes])

    def pad(p):
        out = np.zeros(L)
        out[: len(p)] = p
        return out

    num = np.tile(pad(base.num), (T, 1))
    den = np.tile(pad(base.den), (T, 1))
    var = np.full(T, base.variance)
    rho = np.full(T, base.rho)
    index = np.zeros(T)
    for n_done, ch in enumerate(changes):
        s = ch.start + offset
        if s >= T:
            continue
        k = np.arange(T - s, dtype=float)
        frac = np.ones_like(k) if ch.ramp == 0 else np.clip(k / ch.ramp, 0.0, 1.0)
        nm = ch.value
        for arr, new in ((num, pad(nm.num)), (den, pad(nm.den))):
            old = arr[s].copy()
            arr[s:] = (1.0 - frac[:, None]) * old + frac[:, None] * new
        for arr, new in ((var, nm.variance), (rho, nm.rho)):
            old = arr[s]
            arr[s:] = (1.0 - frac) * old + frac * new
        index[s:] = n_done + frac
        if ch.ramp:
            # A convex combination of stable polynomials need not be stable: check the filters along the ramp.
            for j in np.unique(np.linspace(0, min(ch.ramp, T - s - 1), min(ch.ramp, 2000) + 1).astype(int)):
                for poly, what in ((den[s + j], "stable"), (num[s + j], "inversely stable")):
                    p = np.trim_zeros(poly, "b")
                    if p.size > 1 and np.max(np.abs(np.roots(p))) >= 1.0:
                        raise ParameterError(
                            f"the noise ramp starting at sample {ch.start} passes through a filter that is not "
                            f"{what}; use a step or a different target"
                        )
    return num, den, var, rho, index


def _innovations(rng: np.random.Generator, T: int, m: int, var: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """``e(t) ~ N(0, Sigma_t)``, ``Sigma_ij = s2 rho^|i-j|``: an AR(1) recursion across bins of white noise."""
    w = rng.standard_normal((T, m))
    if np.all(rho == rho[0]):
        r = float(rho[0])
        if r != 0.0:
            w[:, 1:] *= np.sqrt(1.0 - r * r)
            # e_0 = w_0 starts the recursion stationary; lfilter runs along the bins, vectorised over time.
            w = signal.lfilter([1.0], [1.0, -r], w, axis=1)
    else:
        # Time-varying rho: recursion along the bins with one coefficient per scan (vectorised over time).
        scale = np.sqrt(1.0 - rho * rho)
        for i in range(1, m):
            w[:, i] = rho * w[:, i - 1] + scale * w[:, i]
    return w * np.sqrt(var)[:, None]


def _noise(e: np.ndarray, num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``v = H_t(q^-1) e`` in direct form with per-sample coefficients (zero initial state), vectorised over bins.

    ``v(t) = sum_k num_k(t) e(t-k) - sum_{k>=1} den_k(t) v(t-k)``: the moving-average part is formed for all t at
    once, the autoregressive part by a recursion over t.
    """
    T, L = num.shape
    ma = num[:, :1] * e
    for k in range(1, L):
        if np.any(num[:, k]):
            ma[k:] += num[k:, k : k + 1] * e[:-k]
    ar_orders = [k for k in range(1, L) if np.any(den[:, k])]
    if not ar_orders:
        return ma
    const = all(np.all(den[:, k] == den[0, k]) for k in range(L))
    if const:
        return signal.lfilter([1.0], den[0, : max(ar_orders) + 1], ma, axis=0)
    v = ma
    for t in range(1, T):
        acc = v[t]
        for k in ar_orders:
            if t - k >= 0:
                acc -= den[t, k] * v[t - k]
    return v


def _series(arr, name: str, T: int, N: int, width: int, *, allow_nan: bool = False) -> np.ndarray:
    """An (N, width) or (warmup + N, width) array as (T, width), zero over the warmup; a (width,) vector broadcast."""
    a = np.asarray(arr)
    if a.ndim == 1:
        v = as_float_vector(a, name, allow_nan=allow_nan)
        if v.shape != (width,):
            raise DimensionError(f"{name} must have shape ({width},) or (n_samples, {width}), got {v.shape}")
        return np.broadcast_to(v, (T, width))
    mat = as_float_matrix(a, name, allow_nan=allow_nan)
    if mat.shape[1] != width or mat.shape[0] not in (N, T):
        want = f"({N}, {width})" + (f" or ({T}, {width})" if T != N else "")
        raise DimensionError(f"{name} must have shape {want}, got {mat.shape}")
    if mat.shape[0] == T:
        return mat
    out = np.zeros((T, width))
    out[T - N :] = mat
    return out


#: The default controller of :func:`simulate`: the paper's Table 2 tuning (frozen, so safe to share).
DEFAULT_MPC = MPCConfig()


@single_threaded_blas
def simulate(
    process: CDProcess,
    n_samples: int,
    *,
    controller: MPCConfig | CDMPC | None = DEFAULT_MPC,
    noise: NoiseModel | None = None,
    changes=(),
    disturbance=None,
    inputs=None,
    input_std: float = 1.0,
    realism: Realism | None = None,
    warmup: int = 0,
    seed: int = 0,
    progress: bool = False,
) -> SimulationResult:
    """Simulate the CD plant in closed loop under the CD-MPC, or in open loop.

    Parameters
    ----------
    process : CDProcess
        The plant at t = 0; also the controller's nominal model.
    n_samples : int
        Number of samples returned (N).
    controller : MPCConfig, CDMPC or None
        The CD-MPC (default: Table 2 tuning). A :class:`CDMPC` instance is reset and reused (its nominal model is
        its own). None runs open loop with ``inputs``.
    noise : NoiseModel, optional
        Output noise at t = 0; default ``process.noise``.
    changes : sequence of PlantChange
        Scheduled changes of the plant; sample indices count from the first returned sample.
    disturbance : array_like of shape (n_bins,) or (N, n_bins), optional
        Added to the output (a measured profile, a drifting disturbance). A (n_bins,) profile acts during warmup
        too; an (N, n_bins) array starts after it (or give (warmup + N, n_bins)).
    inputs : array_like of shape (N, n_actuators), optional
        Open loop only: the actuator profiles (zero during warmup, unless (warmup + N, n_actuators) is given).
        Default: white Gaussian profiles of standard deviation ``input_std``.
    input_std : float
        Standard deviation of the default open-loop input (units of u).
    realism : Realism, optional
        Deadband, quantisation, dead/edge bins, missing scans, stuck actuators (all off by default).
    warmup : int
        Samples simulated first and dropped (the initial transient; Example 2 uses 200).
    seed : int
        Seed of the numpy Generator: the same seed gives the same data. Noise, open-loop input and missing scans
        draw from independent streams, so open- and closed-loop runs with one seed share the noise.
    progress : bool
        Show a progress bar (tqdm).

    Returns
    -------
    SimulationResult
    """
    t_start = time.perf_counter()
    if not isinstance(process, CDProcess):
        raise TypeError(f"process must be a CDProcess, got {type(process).__name__}")
    N = check_int(n_samples, "n_samples", minimum=1)
    warmup = check_int(warmup, "warmup", minimum=0)
    seed = check_int(seed, "seed", minimum=0)
    T = N + warmup
    m, n = process.n_bins, process.n_actuators
    noise = process.noise if noise is None else noise
    if not isinstance(noise, NoiseModel):
        raise TypeError(f"noise must be a NoiseModel or None, got {type(noise).__name__}")
    realism = Realism() if realism is None else realism
    if not isinstance(realism, Realism):
        raise TypeError(f"realism must be a Realism or None, got {type(realism).__name__}")
    changes = tuple(changes)
    for c in changes:
        if not isinstance(c, PlantChange):
            raise TypeError(f"changes must hold PlantChange objects, got {type(c).__name__}")
    valid = realism.valid_bins(m)
    for j, _ in realism.stuck_actuators:
        if j >= n:
            raise ParameterError(f"Realism.stuck_actuators names actuator {j}, but the process has {n}")

    if controller is None:
        mpc = None
    elif isinstance(controller, CDMPC):
        mpc = controller
        if (mpc.n_bins, mpc.n_actuators) != (m, n):
            raise DimensionError(
                f"controller was built for {mpc.n_bins} bins and {mpc.n_actuators} actuators, the process has {m}, {n}"
            )
        mpc.reset()
    elif isinstance(controller, MPCConfig):
        mpc = CDMPC(process, controller, valid_bins=valid)
    else:
        raise TypeError(f"controller must be an MPCConfig, a CDMPC or None, got {type(controller).__name__}")
    if mpc is not None and inputs is not None:
        raise ParameterError("inputs are for open loop (controller=None); the MPC computes u in closed loop")

    ss = np.random.SeedSequence(seed)
    rng_noise, rng_input, rng_scan = (np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(3))

    # -- schedules ------------------------------------------------------------------------------------------------
    by_param = {p: [c for c in changes if c.parameter == p] for p in CHANGE_PARAMETERS}
    sp0 = process.spatial
    hist = {}
    for name in SPATIAL_PARAMETERS:
        hist[name] = _scalar_timeline(getattr(sp0, name), by_param[name], T, warmup)
        _check_parameter_range(name, hist[name])
    ts = process.ts
    pole_changes = sorted(by_param["pole"] + by_param["time_constant"], key=lambda c: c.start)
    pole = np.full(T, process.pole)
    for c in pole_changes:
        if c.parameter == "pole":
            pole = _apply_change(pole, c, warmup)
        else:
            pole = _apply_change(
                pole,
                c,
                warmup,
                to_lin=lambda f: -ts / np.log(f) if f > 0 else 0.0,
                from_lin=lambda tp: np.exp(-ts / np.maximum(tp, 1e-300)),
            )
    _check_parameter_range("pole", pole)
    delay = np.rint(_scalar_timeline(process.delay, by_param["delay"], T, warmup)).astype(int)
    _check_parameter_range("delay", delay)
    num, den, var, rho, nindex = _noise_timeline(noise, by_param["noise"], T, warmup)
    delta0, delta1 = _mapping_timeline(by_param, T, warmup)
    if np.any(delta1 <= -0.5) or np.any(delta1 >= 0.5):
        raise ParameterError("scheduled changes drive delta1 (the mapping's stretch) out of (-0.5, 0.5)")
    mapped = bool(np.any(delta0) or np.any(delta1))
    if np.any(np.abs(rho) >= 1) or np.any(var < 0):
        raise ParameterError("scheduled noise changes give |rho| >= 1 or a negative variance")

    # -- noise, disturbance, inputs -------------------------------------------------------------------------------
    e = _innovations(rng_noise, T, m, var, rho)
    v = _noise(e, num, den)
    dist = None if disturbance is None else _series(disturbance, "disturbance", T, N, m)
    if mpc is None:
        if inputs is None:
            std = _real(input_std, "input_std")
            if std < 0:
                raise ParameterError(f"input_std must be >= 0, got {std!r}")
            u_open = std * rng_input.standard_normal((T, n))
        else:
            u_open = _series(inputs, "inputs", T, N, n)
    missing = np.zeros(T, dtype=bool)
    for s in realism.missing_scans:
        if s >= N:
            raise ParameterError(f"Realism.missing_scans holds sample {s}, but n_samples is {N}")
        missing[s + warmup] = True
    if realism.missing_scan_rate > 0:
        missing[warmup:] |= rng_scan.random(N) < realism.missing_scan_rate
    stuck_from = np.full(n, T + 1)
    for j, s in realism.stuck_actuators:
        stuck_from[j] = min(stuck_from[j], s + warmup)
    plain_actuators = realism.deadband == 0 and realism.quantisation == 0 and not realism.stuck_actuators

    # -- the loop ---------------------------------------------------------------------------------------------------
    y_out = np.empty((T, m))
    u_app = np.zeros((T, n))
    u_cmd = np.zeros((T, n))
    active = np.zeros((T, len(CONSTRAINT_TYPES)), dtype=bool)
    used = np.zeros(T, dtype=bool)
    path = np.zeros(T, dtype=np.int8)
    fallback = np.zeros(T, dtype=bool)
    path_code = {name: i for i, name in enumerate(QP_PATHS)}
    iters = np.zeros(T, dtype=int)
    qp_time = np.zeros(T)
    n_failed = 0
    x = np.zeros(m)  # plant state g_t(q^-1) [G u(t-d)] in bin space
    G_cache: dict = {}
    key_prev: tuple | None = None
    G = np.zeros((m, n))  # set at t = 0 (the key always differs from None)
    zeros_n = np.zeros(n)
    applied_prev = np.zeros(n)
    nan_cols = ~valid
    any_nan_cols = bool(nan_cols.any())

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=T, desc="simulate", unit="scan")
    for t in range(T):
        key = (hist["gain"][t], hist["width"][t], hist["divergence"][t], hist["attenuation"][t], delta0[t],
               delta1[t])
        if key != key_prev:
            cached = G_cache.get(key)
            if cached is None:
                centres = mapped_centres(process.centres, key[4], key[5]) if mapped else process.centres
                cached = response_matrix(SpatialParams(*key[:4]), m, centres, process.bin_width, process.p)
                # A wandering mapping gives a new matrix every sample: cap the cache's memory, not its count.
                if len(G_cache) < min(4096, (256 << 20) // max(cached.nbytes, 1)):
                    G_cache[key] = cached
            G = cached
            key_prev = key
        d = delay[t]
        ud = u_app[t - d] if t - d >= 0 else zeros_n
        f = pole[t]
        x = f * x + (1.0 - f) * (G @ ud)
        yt = x + v[t]
        if dist is not None:
            yt = yt + dist[t]
        if missing[t]:
            yt = np.full(m, np.nan)
        elif any_nan_cols:
            yt = yt.copy()
            yt[nan_cols] = np.nan
        y_out[t] = yt

        if mpc is not None:
            sol = mpc.step(yt)
            cmd = sol.moves[0]
            active[t] = [sol.active[k] for k in CONSTRAINT_TYPES]
            used[t] = sol.used_clarabel
            path[t] = path_code[sol.path]
            fallback[t] = sol.fallback
            iters[t] = sol.iterations
            qp_time[t] = sol.solve_time
            if sol.used_clarabel and sol.status not in ("Solved", "AlmostSolved"):
                n_failed += 1
        else:
            cmd = u_open[t]
        u_cmd[t] = cmd
        if plain_actuators:
            applied = cmd
        else:
            applied = _actuate(cmd, applied_prev, realism, t >= stuck_from)
        u_app[t] = applied
        applied_prev = applied
        if bar is not None and (t % 100 == 99 or t == T - 1):
            bar.update(t + 1 - bar.n)
    if bar is not None:
        bar.close()

    keep = slice(warmup, T)
    plant = PlantHistory(
        gain=hist["gain"][keep].copy(),
        width=hist["width"][keep].copy(),
        divergence=hist["divergence"][keep].copy(),
        attenuation=hist["attenuation"][keep].copy(),
        pole=pole[keep].copy(),
        delay=delay[keep].copy(),
        noise_num=num[keep].copy(),
        noise_den=den[keep].copy(),
        noise_variance=var[keep].copy(),
        noise_rho=rho[keep].copy(),
        noise_index=nindex[keep].copy(),
        delta0=delta0[keep].copy(),
        delta1=delta1[keep].copy(),
    )
    solver = None
    if mpc is not None:
        solver = SolverStats(
            used_clarabel=used[keep].copy(),
            iterations=iters[keep].copy(),
            solve_time=qp_time[keep].copy(),
            n_failed=n_failed,
            total_time=time.perf_counter() - t_start,
            path=path[keep].copy(),
            fallback=fallback[keep].copy(),
        )
    return SimulationResult(
        y=y_out[keep].copy(),
        u=u_app[keep].copy(),
        u_command=u_cmd[keep].copy(),
        v=v[keep].copy(),
        e=e[keep].copy(),
        plant=plant,
        active={k: active[keep, i].copy() for i, k in enumerate(CONSTRAINT_TYPES)},
        solver=solver,
        ts=float(process.ts),
        centres=np.array(process.centres),
        bin_width=float(process.bin_width),
        valid_bins=valid,
        process=process.replace(noise=noise),
        controller=mpc.config if mpc is not None else None,
        changes=changes,
        seed=seed,
        warmup=warmup,
    )


def _apply_change(vals: np.ndarray, ch: PlantChange, offset: int, *, to_lin=None, from_lin=None) -> np.ndarray:
    """Apply one change to a timeline: from the value in force at its start to the target, stepped or ramped.

    ``to_lin``/``from_lin`` map to the space the ramp is linear in (the time constant, for a pole change given as
    ``time_constant``).
    """
    vals = vals.copy()
    T = vals.size
    s = ch.start + offset
    if s >= T:
        return vals
    lin = to_lin or (lambda x: x)
    inv = from_lin or (lambda x: x)
    v0 = lin(vals[s])
    # (a number for every parameter but the noise, which has its own timeline)
    v1 = (float(ch.value) if ch.value is not None  # type: ignore[arg-type]
          else (v0 * ch.factor if ch.factor is not None else v0 + ch.offset))
    k = np.arange(T - s, dtype=float)
    frac = np.ones_like(k) if ch.ramp == 0 else np.clip(k / ch.ramp, 0.0, 1.0)
    # (1 - frac) v0 + frac v1 lands exactly on v1 once the ramp is over.
    vals[s:] = inv((1.0 - frac) * v0 + frac * v1)
    return vals


def _actuate(cmd: np.ndarray, prev: np.ndarray, realism: Realism, stuck: np.ndarray) -> np.ndarray:
    """The profile the actuators reach: quantised, moving only past the deadband, frozen when stuck."""
    target = cmd
    if realism.quantisation > 0:
        target = np.round(cmd / realism.quantisation) * realism.quantisation
    if realism.deadband > 0:
        target = np.where(np.abs(cmd - prev) > realism.deadband, target, prev)
    if stuck.any():
        target = np.where(stuck, prev, target)
    return np.array(target, dtype=float)
