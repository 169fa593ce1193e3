"""Reference scenarios (SPEC section 5): the paper's two examples and the scenario matrix, with ground truth.

A :class:`Scenario` holds everything needed to reproduce a simulation (process, noise, controller, scheduled
changes, length, warmup), the interval to train or identify on, and the ground truth the monitor must find: which
model part changes when, and the verdict expected before and after. ``Scenario.run(seed)`` simulates it;
``to_toml`` / ``from_toml`` write and read it as a TOML scenario file (read with the standard library's
``tomllib``; written by the small writer below, so there is no extra dependency).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from dataclasses import dataclass, field

import numpy as np

from ._validate import check_int, refuse_overwrite
from .errors import ParameterError
from .model import CDProcess, NoiseModel, SpatialParams
from .mpc import MPCConfig
from .simulate import PlantChange, Realism, SimulationResult, simulate

__all__ = [
    "ALIGNMENT_CASES",
    "EXAMPLE_1_LOWPASS_NOISE",
    "EXAMPLE_2_NOISE",
    "EXAMPLE_2_NOISE_AFTER",
    "PARTS",
    "Scenario",
    "TruthEvent",
    "condition_grid",
    "get",
    "names",
    "paper_example_1",
    "paper_example_2",
    "scenario_matrix",
]

#: Model parts, in the order verdicts name them (``alignment``: the mapping, :class:`cdmpm.AlignmentFeatures`).
PARTS = ("spatial", "temporal", "alignment", "noise")
#: The process parts, in the order verdicts name them.
PROCESS_PARTS = ("spatial", "temporal", "alignment")

#: Example 2's noise filter before the change, H = (1 - 0.6 q^-1) / (1 + 0.4 q^-1).
EXAMPLE_2_NOISE = NoiseModel((1.0, -0.6), (1.0, 0.4), 0.01)
#: Example 2's noise filter after the change, H = (1 + 0.7 q^-1) / (1 - 0.5 q^-1).
EXAMPLE_2_NOISE_AFTER = NoiseModel((1.0, 0.7), (1.0, -0.5), 0.01)
#: Example 1's low-pass variant, H = (1 + 0.7 q^-1 + 0.4 q^-2) / (1 - 0.5 q^-1 + 0.1 q^-2).
EXAMPLE_1_LOWPASS_NOISE = NoiseModel((1.0, 0.7, 0.4), (1.0, -0.5, 0.1), 0.01)


@dataclass(frozen=True)
class TruthEvent:
    """One model part changing: from ``start`` on it differs from normal, in full from ``end`` on.

    Attributes
    ----------
    part : str
        ``"spatial"``, ``"temporal"``, ``"alignment"`` or ``"noise"``.
    parameter : str
        The plant parameter that changes (see :class:`cdmpm.PlantChange`).
    start, end : int
        First sample of the change and the sample from which it holds in full (``start + ramp``).
    """

    part: str
    parameter: str
    start: int
    end: int


@dataclass(frozen=True)
class Scenario:
    """A reproducible simulation case with its ground truth.

    Parameters
    ----------
    name : str
        Short identifier (also the key in :func:`scenario_matrix`).
    description : str
        What happens, in a sentence.
    process : CDProcess
        The plant at t = 0 (and the controller's nominal model); its ``noise`` is the noise at t = 0.
    n_samples : int
        Samples kept (after warmup).
    warmup : int
        Samples simulated first and dropped.
    controller : MPCConfig or None
        None for open loop with white inputs of standard deviation ``input_std``.
    changes : tuple of PlantChange
        Scheduled plant changes (sample indices after warmup).
    training : tuple of (int, int)
        ``[start, stop)`` of the normal-operation interval to train the monitor on (Example 1: the window to
        identify on).
    realism : Realism
        Imperfections (off by default).
    input_std : float
        Open-loop input standard deviation (used only without a controller).
    """

    name: str
    description: str
    process: CDProcess
    n_samples: int
    warmup: int = 200
    controller: MPCConfig | None = field(default_factory=MPCConfig)
    changes: tuple = ()
    training: tuple = (0, 4000)
    realism: Realism = field(default_factory=Realism)
    input_std: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.process, CDProcess):
            raise TypeError(f"Scenario.process must be a CDProcess, got {type(self.process).__name__}")
        object.__setattr__(self, "n_samples", check_int(self.n_samples, "Scenario.n_samples", minimum=1))
        object.__setattr__(self, "warmup", check_int(self.warmup, "Scenario.warmup", minimum=0))
        object.__setattr__(self, "changes", tuple(self.changes))
        for c in self.changes:
            if not isinstance(c, PlantChange):
                raise TypeError(f"Scenario.changes must hold PlantChange objects, got {type(c).__name__}")
        if len(self.training) != 2:
            raise ParameterError(f"Scenario.training must be (start, stop), got {self.training!r}")
        a = check_int(self.training[0], "Scenario.training start", minimum=0)
        b = check_int(self.training[1], "Scenario.training stop", minimum=a + 1, maximum=self.n_samples)
        object.__setattr__(self, "training", (a, b))
        if self.controller is not None and not isinstance(self.controller, MPCConfig):
            raise TypeError(f"Scenario.controller must be an MPCConfig or None, got {type(self.controller).__name__}")
        if not isinstance(self.realism, Realism):
            raise TypeError(f"Scenario.realism must be a Realism, got {type(self.realism).__name__}")

    # -- ground truth ---------------------------------------------------------------------------------------------

    @property
    def noise(self) -> NoiseModel:
        """The noise at t = 0 (``process.noise``)."""
        return self.process.noise

    @property
    def truth(self) -> tuple:
        """The ground-truth timeline: one :class:`TruthEvent` per scheduled change, in order of start."""
        events = [TruthEvent(c.part, c.parameter, c.start, c.end) for c in self.changes]
        return tuple(sorted(events, key=lambda e: (e.start, PARTS.index(e.part))))

    def changed(self, t: int, *, settled: bool = False) -> dict:
        """Which parts differ from normal at sample ``t`` (from a change's start, or from its end if ``settled``)."""
        out = {p: False for p in PARTS}
        for ev in self.truth:
            if t >= (ev.end if settled else ev.start):
                out[ev.part] = True
        return out

    def expected_verdict(self, t: int, *, settled: bool = False) -> str:
        """The verdict a correct monitor gives at sample ``t``.

        ``"normal"``, ``"noise"`` (a noise-model change only), or the mismatched process parts: ``"spatial"``,
        ``"temporal"``, ``"alignment"`` and their combinations such as ``"spatial+temporal"`` (a process mismatch
        takes precedence over a noise change), in the order of :func:`cdmpm.report.verdict_of`.
        """
        ch = self.changed(t, settled=settled)
        process = [p for p in PROCESS_PARTS if ch[p]]
        if process:
            return "+".join(process)
        return "noise" if ch["noise"] else "normal"

    def expected_alarms(self, t: int, *, settled: bool = True) -> dict:
        """Per part, whether its alarm should be on at sample ``t`` (by default once the change has settled)."""
        return self.changed(t, settled=settled)

    # -- running --------------------------------------------------------------------------------------------------

    def run(self, seed: int = 0, *, progress: bool = False, **overrides) -> SimulationResult:
        """Simulate the scenario; ``overrides`` go to :func:`cdmpm.simulate` (e.g. ``n_samples=...``)."""
        kwargs: dict = {
            "controller": self.controller,
            "changes": self.changes,
            "realism": self.realism,
            "warmup": self.warmup,
            "seed": seed,
            "progress": progress,
        }
        if self.controller is None:
            kwargs["input_std"] = self.input_std
        kwargs.update(overrides)
        n = kwargs.pop("n_samples", self.n_samples)
        return simulate(self.process, n, **kwargs)

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)

    # -- files ----------------------------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """Plain nested dict of the scenario (the TOML document)."""
        p = self.process
        doc: dict = {
            "name": self.name,
            "description": self.description,
            "n_samples": self.n_samples,
            "warmup": self.warmup,
            "training": list(self.training),
            "input_std": float(self.input_std),
            "process": {
                "n_bins": p.n_bins,
                "bin_width": float(p.bin_width),
                "pole": float(p.pole),
                "delay": p.delay,
                "ts": float(p.ts),
                "p": p.p,
                "centres": [float(c) for c in p.centres],
                "spatial": dataclasses.asdict(p.spatial),
            },
            "noise": {
                "num": list(p.noise.num),
                "den": list(p.noise.den),
                "variance": float(p.noise.variance),
                "rho": float(p.noise.rho),
            },
        }
        if self.controller is not None:
            doc["controller"] = self.controller.to_dict()
        if not self.realism.is_default:
            doc["realism"] = self.realism.to_dict()
        if self.changes:
            doc["changes"] = [c.to_dict() for c in self.changes]
        return doc

    @classmethod
    def from_dict(cls, doc: dict) -> Scenario:
        doc = dict(doc)
        try:
            proc = dict(doc.pop("process"))
            noise = dict(doc.pop("noise", {}))
        except KeyError as exc:
            raise ParameterError(f"scenario has no [{exc.args[0]}] table") from None
        spatial = SpatialParams(**proc.pop("spatial"))
        nm = NoiseModel(
            tuple(noise.pop("num", (1.0,))),
            tuple(noise.pop("den", (1.0,))),
            float(noise.pop("variance", 0.01)),
            float(noise.pop("rho", 0.0)),
        )
        if noise:
            raise ParameterError(f"scenario [noise] has unknown key(s) {sorted(noise)}")
        try:
            process = CDProcess(spatial=spatial, noise=nm, **proc)
        except TypeError as exc:
            raise ParameterError(f"scenario [process]: {exc}") from None
        controller = MPCConfig(**doc.pop("controller")) if "controller" in doc else None
        realism = Realism.from_dict(doc.pop("realism")) if "realism" in doc else Realism()
        changes = tuple(PlantChange.from_dict(c) for c in doc.pop("changes", ()))
        if "training" in doc:
            doc["training"] = tuple(doc["training"])
        unknown = set(doc) - {"name", "description", "n_samples", "warmup", "training", "input_std"}
        if unknown:
            raise ParameterError(f"scenario has unknown key(s) {sorted(unknown)}")
        return cls(process=process, controller=controller, realism=realism, changes=changes, **doc)

    def to_toml(self, path, *, overwrite: bool = False) -> pathlib.Path:
        """Write the scenario as a TOML file; refuses to replace an existing file unless ``overwrite=True``."""
        path = pathlib.Path(path)
        refuse_overwrite(path, overwrite)
        text = dumps_toml(self.to_dict())
        path.write_text(text, encoding="utf-8")
        return path

    @classmethod
    def from_toml(cls, path) -> Scenario:
        """Read a scenario written by :meth:`to_toml` (or by hand, with the same tables)."""
        import tomllib  # stdlib from Python 3.11; imported here so the package itself imports on 3.10

        with open(path, "rb") as fh:
            try:
                doc = tomllib.load(fh)
            except tomllib.TOMLDecodeError as exc:
                raise ParameterError(f"{path} is not valid TOML: {exc}") from None
        return cls.from_dict(doc)


# -- a minimal TOML writer (tables, arrays of tables, scalars, flat arrays) ---------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        # repr round-trips exactly; TOML needs a '.' or exponent in a float, which repr always gives.
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table(v) -> bool:
    return isinstance(v, dict)


def _is_table_array(v) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _emit(table: dict, prefix: list, lines: list) -> None:
    scalars = [(k, v) for k, v in table.items() if not _is_table(v) and not _is_table_array(v)]
    for k, v in scalars:
        lines.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        if _is_table(v):
            lines.append("")
            lines.append("[" + ".".join(_key(p) for p in prefix + [k]) + "]")
            _emit(v, prefix + [k], lines)
    for k, v in table.items():
        if _is_table_array(v):
            for item in v:
                lines.append("")
                lines.append("[[" + ".".join(_key(p) for p in prefix + [k]) + "]]")
                _emit(item, prefix + [k], lines)


def dumps_toml(doc: dict) -> str:
    """Serialise a nested dict of scalars, flat arrays, tables and arrays of tables as TOML."""
    lines: list = []
    _emit(doc, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


# -- the built-in scenarios -----------------------------------------------------------------------------------------


def paper_example_1(*, lowpass: bool = False) -> Scenario:
    """Example 1 (paper Sec. 5.1): 600 closed-loop samples with no mismatch; identify on the last 400.

    ``lowpass=True`` swaps in the low-pass noise filter of the paper's second run.
    """
    noise = EXAMPLE_1_LOWPASS_NOISE if lowpass else None
    return Scenario(
        name="paper_example_1_lowpass" if lowpass else "paper_example_1",
        description="Paper Example 1: accurate model, closed loop, noise the only excitation; identify on the last 400",
        process=CDProcess.paper_example(noise=noise),
        n_samples=600,
        warmup=0,
        training=(200, 600),
    )


def paper_example_2() -> Scenario:
    """Example 2 (paper Sec. 5.2): 12,000 samples after 200 dropped; the noise ramps to a new filter over 300
    samples from 6000, the width ramps to 1.5x over 300 samples from 8000. Train on 0..3999."""
    return Scenario(
        name="paper_example_2",
        description="Paper Example 2: noise change from 6000 (300-sample ramp), width x1.5 from 8000 (300-sample ramp)",
        process=CDProcess.paper_example(noise=EXAMPLE_2_NOISE),
        n_samples=12000,
        warmup=200,
        changes=(
            PlantChange("noise", 6000, value=EXAMPLE_2_NOISE_AFTER, ramp=300),
            PlantChange("width", 8000, factor=1.5, ramp=300),
        ),
        training=(0, 4000),
    )


#: Length and change time of the scenario matrix: train on 0..3999, the change from 5000, 3000 samples after it.
MATRIX_SAMPLES = 8000
MATRIX_CHANGE = 5000
MATRIX_RAMP = 300
#: Period of the scenario matrix's sheet wander, in scans.
WANDER_PERIOD = 2000
#: The scenario matrix's mapping-error cases (the alignment part's).
ALIGNMENT_CASES = ("shift_0.5", "shift_1", "shrinkage_1pct", "shrinkage_2pct", "wander_1")
#: Spatial correlation of the noise between neighbouring bins in the scenario matrix and at the centre of the
#: condition grid (SPEC section 1: real profiles are correlated; the paper's examples are rho = 0).
MATRIX_RHO = 0.3


def _with(noise: NoiseModel, *, variance: float | None = None, rho: float | None = None) -> NoiseModel:
    return NoiseModel(noise.num, noise.den, noise.variance if variance is None else variance,
                      noise.rho if rho is None else rho)


def scenario_matrix(*, noise: NoiseModel | None = None, noise_after: NoiseModel | None = None,
                    controller: MPCConfig | None = None, training: tuple = (0, 4000), tag: str = "") -> dict:
    """The SPEC section 5 scenario matrix, by name.

    Each case is Example 2's plant under the Table 2 MPC, 8000 samples after 200 dropped, trained on 0..3999,
    with one change starting at sample 5000 (a 300-sample ramp, except the delay, a step): ``no_change``,
    ``noise_change``, ``gain_x1.5``, ``width_x1.5``, ``time_constant_x2``, ``delay_plus_1``, ``noise_and_width``
    (both at once); and the mapping errors (:data:`ALIGNMENT_CASES`; the controller keeps the nominal centres):
    ``shift_0.5`` and ``shift_1`` (every true centre moves by half a bin, one bin), ``shrinkage_1pct`` and
    ``shrinkage_2pct`` (the sheet shrinks 1 %, 2 % more: ``delta1 = -0.01, -0.02``, about 1.1 and 2.2 bins at
    the edges), ``wander_1`` (``delta0`` oscillates with an amplitude of 1 bin and a period of 2000 scans).

    Parameters
    ----------
    noise : NoiseModel, optional
        The noise before any change (default Example 2's filter with ``rho = MATRIX_RHO``).
    noise_after : NoiseModel, optional
        The noise after a noise change (default Example 2's filter after its change, with the variance and rho of
        ``noise``: only the filter changes).
    controller : MPCConfig, optional
        Default: Table 2.
    training : (int, int)
        The normal interval to train on.
    tag : str
        Appended to each scenario's description (the condition of :func:`condition_grid`).
    """
    noise = _with(EXAMPLE_2_NOISE, rho=MATRIX_RHO) if noise is None else noise
    if noise_after is None:
        noise_after = _with(EXAMPLE_2_NOISE_AFTER, variance=noise.variance, rho=noise.rho)
    controller = MPCConfig() if controller is None else controller
    base = CDProcess.paper_example(noise=noise)
    s, r = MATRIX_CHANGE, MATRIX_RAMP
    cases = {
        "no_change": ((), "no change"),
        "noise_change": ((PlantChange("noise", s, value=noise_after, ramp=r),), "noise filter change only"),
        "gain_x1.5": ((PlantChange("gain", s, factor=1.5, ramp=r),), "spatial gain x1.5"),
        "width_x1.5": ((PlantChange("width", s, factor=1.5, ramp=r),), "spatial width x1.5"),
        "time_constant_x2": ((PlantChange("time_constant", s, factor=2.0, ramp=r),), "time constant x2"),
        "delay_plus_1": ((PlantChange("delay", s, offset=1),), "delay + 1 sample (step)"),
        "noise_and_width": (
            (
                PlantChange("noise", s, value=noise_after, ramp=r),
                PlantChange("width", s, factor=1.5, ramp=r),
            ),
            "noise filter change and spatial width x1.5 together",
        ),
        "shift_0.5": ((PlantChange("delta0", s, value=0.5, ramp=r),), "mapping shift by 0.5 bin"),
        "shift_1": ((PlantChange("delta0", s, value=1.0, ramp=r),), "mapping shift by 1 bin"),
        "shrinkage_1pct": ((PlantChange("delta1", s, value=-0.01, ramp=r),), "shrinkage 1 % more"),
        "shrinkage_2pct": ((PlantChange("delta1", s, value=-0.02, ramp=r),), "shrinkage 2 % more"),
        "wander_1": ((PlantChange("wander", s, value=1.0, period=WANDER_PERIOD, ramp=r),),
                     f"sheet wander, amplitude 1 bin over {WANDER_PERIOD} scans"),
    }
    suffix = f" ({tag})" if tag else ""
    return {
        name: Scenario(
            name=name,
            description=f"Scenario matrix: {text} from sample {s}{suffix}",
            process=base,
            n_samples=MATRIX_SAMPLES,
            warmup=200,
            controller=controller,
            changes=changes,
            training=tuple(training),
        )
        for name, (changes, text) in cases.items()
    }


def condition_grid() -> dict:
    """The SPEC section 5 condition grid: one factor at a time around the scenario matrix's centre.

    The centre (``"reference"``) is Example 2's noise filter with variance 0.01 and ``rho = 0.3``, the Table 2
    MPC, training on 4000 scans. The other conditions change one factor: ``rho`` 0 or 0.6, the variance 0.005 or
    0.02, the noise filter of Example 1 (high-pass) or its low-pass variant, a detuned MPC (``q2`` x 4), training
    on 2000 scans. A noise change always swaps the filter only (variance and rho stay); from the low-pass filter it
    goes to Example 2's (high-pass) one, from the others to Example 2's low-pass one after its change.

    Returns
    -------
    dict of str to dict of str to Scenario
        ``grid[condition][case]``, each case as in :func:`scenario_matrix`.
    """
    ref = _with(EXAMPLE_2_NOISE, rho=MATRIX_RHO)
    ex1 = CDProcess.paper_example().noise
    detuned = MPCConfig(q2=4 * MPCConfig().q2)
    settings: dict[str, dict] = {
        "reference": {},
        "rho=0": {"noise": _with(ref, rho=0.0)},
        "rho=0.6": {"noise": _with(ref, rho=0.6)},
        "variance=0.005": {"noise": _with(ref, variance=0.005)},
        "variance=0.02": {"noise": _with(ref, variance=0.02)},
        "noise=example_1": {"noise": _with(ex1, variance=ref.variance, rho=ref.rho)},
        "noise=lowpass": {"noise": _with(EXAMPLE_1_LOWPASS_NOISE, variance=ref.variance, rho=ref.rho),
                          "noise_after": ref},
        "mpc=detuned": {"controller": detuned},
        "training=2000": {"training": (0, 2000)},
    }
    return {name: scenario_matrix(tag=name, **kw) for name, kw in settings.items()}


def names() -> list:
    """Names of every built-in scenario."""
    return ["paper_example_1", "paper_example_1_lowpass", "paper_example_2", *scenario_matrix()]


def get(name: str) -> Scenario:
    """A built-in scenario by name (see :func:`names`)."""
    if name == "paper_example_1":
        return paper_example_1()
    if name == "paper_example_1_lowpass":
        return paper_example_1(lowpass=True)
    if name == "paper_example_2":
        return paper_example_2()
    matrix = scenario_matrix()
    if name not in matrix:
        raise ParameterError(f"no built-in scenario {name!r}; choose one of {names()}")
    return matrix[name]
