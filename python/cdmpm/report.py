"""The mismatch monitor's report: one row per window, with the fields of SPEC section 6.

Verdicts use the codes of :meth:`cdmpm.scenarios.Scenario.expected_verdict`: ``"normal"``, ``"noise"`` (a
noise-model change only), ``"spatial"``, ``"temporal"``, ``"spatial+temporal"`` (a process mismatch; it takes
precedence over a noise change, which may be present as well), and ``"not identifiable"`` for a window with too
little data or excitation to identify (never scored as a mismatch). A registered part adds its name after the
built-in process parts: with :class:`cdmpm.AlignmentFeatures`, ``"alignment"``, ``"spatial+alignment"``, ...
"""

from __future__ import annotations

import csv
import pathlib
import warnings
from dataclasses import dataclass, field, fields

import numpy as np

from ._validate import refuse_overwrite

__all__ = ["MonitorReport", "NOISE_PART", "NOT_IDENTIFIABLE", "PARTS", "VERDICTS", "verdict_of"]

NOT_IDENTIFIABLE = "not identifiable"
#: Every verdict a report of the built-in parts can hold (a registered part adds its own name).
VERDICTS = ("normal", "noise", "spatial", "temporal", "spatial+temporal", NOT_IDENTIFIABLE)
#: The built-in model parts, in report order.
PARTS = ("temporal", "spatial", "noise")
#: The part whose alarm alone is a noise-model change, not a process mismatch.
NOISE_PART = "noise"
# Process parts in the order a verdict names them.
_VERDICT_ORDER = ("spatial", "temporal")

# The per-window columns besides the per-part ones, in CSV order.
_ESTIMATES = ("output_variance", "gain", "width", "divergence", "attenuation", "f", "excitation", "f_se",
              "gain_se", "width_se", "divergence_se", "attenuation_se", "delta0", "delta1", "delta0_se", "delta1_se")


def verdict_of(identifiable: bool, alarms: dict) -> str:
    """The verdict of one window from its alarms per part (process mismatch first, then a noise change)."""
    if not identifiable:
        return NOT_IDENTIFIABLE
    process = [p for p in _VERDICT_ORDER if alarms.get(p)]
    process += sorted(p for p, on in alarms.items() if on and p != NOISE_PART and p not in _VERDICT_ORDER)
    if process:
        return "+".join(process)
    return "noise" if alarms.get(NOISE_PART) else "normal"


@dataclass(frozen=True)
class MonitorReport:
    """Scores of consecutive windows (arrays of shape (n_windows,), feature arrays (n_windows, k)).

    Per-part columns are ``p_<part>``, ``s_<part>`` and ``alarm_<part>`` for every part of the monitor
    (``temporal``, ``spatial``, ``noise`` and any registered part), also as the dicts :attr:`p`, :attr:`s` and
    :attr:`alarm` keyed by part.

    Attributes
    ----------
    end : ndarray of int
        Index of the scan after each window's last one: the window holds scans ``end - window .. end - 1``
        (indices count from the first scan passed to ``score``, plus its ``t0``, or from the stream's start).
    ts : ndarray of float
        Timestamp of each window's last scan (NaN when no timestamps were given).
    p : dict of str to ndarray of float
        Decision values per part (paper eq. 28): > 0 inside the normal cluster. NaN if not identifiable.
    s : dict of str to ndarray of float
        Fraction of the last ``n_recent`` windows with ``p < 0`` (paper eq. 31).
    alarm : dict of str to ndarray of bool
        ``s >= threshold`` (always False in a window that is not identifiable).
    baseline_index : ndarray of float
        Variance-based index ``min(1, J_train / J)`` (1 = as good as in training).
    verdict : ndarray of str
        See the module docstring.
    identifiable : ndarray of bool
    noise_hold : ndarray of bool
        The process votes of this window were held after the start of a noise-model change.
    output_variance : ndarray of float
        ``J``: mean over bins of the output variance in the window.
    gain, width, divergence, attenuation, f, excitation : ndarray of float
        The window's identified ``theta_S`` (spatial gain, width in mm, divergence, attenuation), the temporal
        pole ``f``, and the excitation diagnostic.
    f_se, gain_se, width_se, divergence_se, attenuation_se : ndarray of float
        Their standard errors (delta method, :mod:`cdmpm.uncertainty`; NaN where unknown).
    delta0, delta1, delta0_se, delta1_se : ndarray of float
        The window's mapping error (shift in bins, stretch as a fraction) and its standard errors
        (:mod:`cdmpm.alignment`; NaN when the mapping was not estimated, as without the alignment part).
    features : dict of str to ndarray
        Feature vectors per part and window (NaN rows if not identifiable); not written to CSV.
    window : int
        Window length in scans.
    calibration : dict of str to dict or None
        Per part, how the monitor's alarm threshold was set (:class:`cdmpm.detectors.Calibration` as a dict;
        None for an uncalibrated SVM); in :meth:`summary`.
    """

    end: np.ndarray
    ts: np.ndarray
    p: dict
    s: dict
    alarm: dict
    baseline_index: np.ndarray
    verdict: np.ndarray
    identifiable: np.ndarray
    noise_hold: np.ndarray
    output_variance: np.ndarray
    gain: np.ndarray
    width: np.ndarray
    divergence: np.ndarray
    attenuation: np.ndarray
    f: np.ndarray
    excitation: np.ndarray
    f_se: np.ndarray
    gain_se: np.ndarray
    width_se: np.ndarray
    divergence_se: np.ndarray
    attenuation_se: np.ndarray
    delta0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    delta1: np.ndarray = field(default_factory=lambda: np.zeros(0))
    delta0_se: np.ndarray = field(default_factory=lambda: np.zeros(0))
    delta1_se: np.ndarray = field(default_factory=lambda: np.zeros(0))
    features: dict = field(default_factory=dict, repr=False)
    window: int = 0
    calibration: dict = field(default_factory=dict, repr=False)

    def __getattr__(self, name: str):
        # p_<part>, s_<part>, alarm_<part> (only called when normal lookup fails).
        for prefix in ("p_", "s_", "alarm_"):
            if name.startswith(prefix):
                table = object.__getattribute__(self, prefix[:-1])
                part = name[len(prefix):]
                if part in table:
                    return table[part]
        if name == "pole":
            warnings.warn("MonitorReport.pole is deprecated; use MonitorReport.f (the temporal pole)",
                          DeprecationWarning, stacklevel=2)
            return object.__getattribute__(self, "f")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # The built-in parts' columns, visible to tools that read the class (SPEC section 6 names).
    p_temporal = property(lambda self: self.p["temporal"])
    p_spatial = property(lambda self: self.p["spatial"])
    p_noise = property(lambda self: self.p["noise"])
    s_temporal = property(lambda self: self.s["temporal"])
    s_spatial = property(lambda self: self.s["spatial"])
    s_noise = property(lambda self: self.s["noise"])
    alarm_temporal = property(lambda self: self.alarm["temporal"])
    alarm_spatial = property(lambda self: self.alarm["spatial"])
    alarm_noise = property(lambda self: self.alarm["noise"])

    def __len__(self) -> int:
        return int(self.end.size)

    @property
    def parts(self) -> tuple:
        """The model parts of the report, in column order."""
        return tuple(self.p)

    @property
    def columns(self) -> tuple:
        """Names of the per-window columns (the CSV header): SPEC section 6 first, then what helps to read them."""
        parts = self.parts
        return ("end", *(f"p_{q}" for q in parts), *(f"s_{q}" for q in parts), *(f"alarm_{q}" for q in parts),
                "baseline_index", "verdict", "ts", "identifiable", "noise_hold", *_ESTIMATES)

    def row(self, i: int) -> dict:
        """Window ``i`` as a dict of plain Python values."""
        out = {}
        for name in self.columns:
            v = getattr(self, name)[i]
            out[name] = v.item() if isinstance(v, np.generic) else v
        return out

    def first_alarm(self, part: str, *, after: int | None = None) -> int | None:
        """``end`` of the first window (ending after ``after``, if given) with an alarm on ``part``, or None."""
        if part not in self.alarm:
            raise ValueError(f"part must be one of {self.parts}, got {part!r}")
        on = self.alarm[part].copy()
        if after is not None:
            on &= self.end > after
        idx = np.flatnonzero(on)
        return int(self.end[idx[0]]) if idx.size else None

    def verdict_timeline(self) -> list:
        """Runs of equal verdicts: a list of ``{"from_end", "to_end", "verdict", "windows"}``."""
        runs: list = []
        for e, v in zip(self.end.tolist(), self.verdict.tolist()):
            if runs and runs[-1]["verdict"] == v:
                runs[-1]["to_end"] = e
                runs[-1]["windows"] += 1
            else:
                runs.append({"from_end": e, "to_end": e, "verdict": v, "windows": 1})
        return runs

    def summary(self) -> dict:
        """First alarm per part, the verdict timeline and counts (JSON-ready)."""
        seen = sorted(set(self.verdict.tolist()) - set(VERDICTS))
        counts = {v: int(np.sum(self.verdict == v)) for v in (*VERDICTS, *seen)}
        return {
            "windows": len(self),
            "window": int(self.window),
            "first_alarm": {part: self.first_alarm(part) for part in self.parts},
            "alarm_fraction": {part: float(np.mean(self.alarm[part])) if len(self) else 0.0 for part in self.parts},
            "verdict_counts": counts,
            "verdict_timeline": self.verdict_timeline(),
            "calibration": self.calibration,
        }

    def to_csv(self, path, *, overwrite: bool = False) -> pathlib.Path:
        """Write one row per window (columns :attr:`columns`); an existing file is kept unless ``overwrite``."""
        path = pathlib.Path(path)
        refuse_overwrite(path, overwrite)
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(self.columns)
            w.writerows(self.csv_rows())
        return path

    def csv_rows(self) -> list:
        """The rows :meth:`to_csv` writes after its header (lists of formatted values), to append to a file."""
        return [[_fmt(v) for v in self.row(i).values()] for i in range(len(self))]

    @classmethod
    def empty(cls, parts, *, window: int = 0, calibration=None, feature_sizes=None) -> MonitorReport:
        """A report of no windows (what :meth:`cdmpm.MismatchMonitor.update` returns before a window completes)."""
        sizes = feature_sizes or {}
        f = lambda dtype=float: np.zeros(0, dtype)  # noqa: E731
        return cls(end=f(np.int64), ts=f(), p={q: f() for q in parts}, s={q: f() for q in parts},
                   alarm={q: f(bool) for q in parts}, baseline_index=f(), verdict=np.array([], dtype=str),
                   identifiable=f(bool), noise_hold=f(bool), **{k: f() for k in _ESTIMATES},
                   features={q: np.zeros((0, sizes.get(q, 0))) for q in parts}, window=window,
                   calibration=dict(calibration or {}))

    @classmethod
    def concat(cls, reports) -> MonitorReport:
        """Join reports (e.g. those :meth:`cdmpm.MismatchMonitor.update` returns) in order."""
        reports = list(reports)
        if not reports:
            raise ValueError("concat needs at least one report")
        kw = {}
        for f in fields(cls):
            first = getattr(reports[0], f.name)
            if f.name in ("window", "calibration"):
                kw[f.name] = first
            elif isinstance(first, dict):
                kw[f.name] = {k: np.concatenate([getattr(r, f.name)[k] for r in reports]) for k in first}
            else:
                kw[f.name] = np.concatenate([getattr(r, f.name) for r in reports])
        return cls(**kw)


def _fmt(v):
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return "" if np.isnan(v) else repr(v)
    return v
