"""The mismatch monitor's report: one row per window, with the fields of SPEC section 6.

Verdicts use the codes of :meth:`cdmpm.scenarios.Scenario.expected_verdict`: ``"normal"``, ``"noise"`` (a
noise-model change only), ``"spatial"``, ``"temporal"``, ``"spatial+temporal"`` (a process mismatch; it takes
precedence over a noise change, which may be present as well), and ``"not identifiable"`` for a window with too
little data or excitation to identify (never scored as a mismatch).
"""

from __future__ import annotations

import csv
import pathlib
from dataclasses import dataclass, field, fields

import numpy as np

from ._validate import refuse_overwrite

__all__ = ["MonitorReport", "VERDICTS", "NOT_IDENTIFIABLE", "verdict_of"]

NOT_IDENTIFIABLE = "not identifiable"
#: Every verdict a report can hold.
VERDICTS = ("normal", "noise", "spatial", "temporal", "spatial+temporal", NOT_IDENTIFIABLE)
PARTS = ("temporal", "spatial", "noise")

# CSV columns, in order: SPEC section 6 first, then what helps to read them.
_COLUMNS = (
    "end", "p_temporal", "p_spatial", "p_noise", "s_temporal", "s_spatial", "s_noise",
    "alarm_temporal", "alarm_spatial", "alarm_noise", "baseline_index", "verdict",
    "identifiable", "noise_hold", "output_variance", "gain", "width", "divergence", "attenuation", "pole", "excitation",
)


def verdict_of(identifiable: bool, alarm_temporal: bool, alarm_spatial: bool, alarm_noise: bool) -> str:
    """The verdict of one window from its alarms (process mismatch first, then a noise change)."""
    if not identifiable:
        return NOT_IDENTIFIABLE
    process = [name for name, on in (("spatial", alarm_spatial), ("temporal", alarm_temporal)) if on]
    if process:
        return "+".join(process)
    return "noise" if alarm_noise else "normal"


@dataclass(frozen=True)
class MonitorReport:
    """Scores of consecutive windows (arrays of shape (n_windows,), feature arrays (n_windows, k)).

    Attributes
    ----------
    end : ndarray of int
        Index of the scan after each window's last one: the window holds scans ``end - window .. end - 1``
        (indices count from the first scan passed to ``score``, plus its ``t0``).
    p_temporal, p_spatial, p_noise : ndarray of float
        One-class SVM decision values (paper eq. 28): > 0 inside the normal cluster. NaN if not identifiable.
    s_temporal, s_spatial, s_noise : ndarray of float
        Fraction of the last ``n_recent`` windows with ``p < 0`` (paper eq. 31).
    alarm_temporal, alarm_spatial, alarm_noise : ndarray of bool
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
    gain, width, divergence, attenuation, pole, excitation : ndarray of float
        The window's identified ``theta_S`` (width in mm), ``f``, and the excitation diagnostic.
    features : dict of str to ndarray
        ``"temporal"``, ``"spatial"``, ``"noise"`` feature vectors per window (NaN rows if not identifiable);
        not written to CSV.
    window : int
        Window length in scans.
    calibration : dict of str to dict or None
        Per part, how the monitor's alarm threshold was set (:class:`cdmpm.detectors.Calibration` as a dict;
        None for an uncalibrated SVM); in :meth:`summary`.
    """

    end: np.ndarray
    p_temporal: np.ndarray
    p_spatial: np.ndarray
    p_noise: np.ndarray
    s_temporal: np.ndarray
    s_spatial: np.ndarray
    s_noise: np.ndarray
    alarm_temporal: np.ndarray
    alarm_spatial: np.ndarray
    alarm_noise: np.ndarray
    baseline_index: np.ndarray
    verdict: np.ndarray
    identifiable: np.ndarray
    noise_hold: np.ndarray
    output_variance: np.ndarray
    gain: np.ndarray
    width: np.ndarray
    divergence: np.ndarray
    attenuation: np.ndarray
    pole: np.ndarray
    excitation: np.ndarray
    features: dict = field(default_factory=dict, repr=False)
    window: int = 0
    calibration: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return int(self.end.size)

    @property
    def columns(self) -> tuple:
        """Names of the per-window columns (the CSV header)."""
        return _COLUMNS

    def row(self, i: int) -> dict:
        """Window ``i`` as a dict of plain Python values."""
        out = {}
        for name in _COLUMNS:
            v = getattr(self, name)[i]
            out[name] = v.item() if isinstance(v, np.generic) else v
        return out

    def first_alarm(self, part: str, *, after: int | None = None) -> int | None:
        """``end`` of the first window (ending after ``after``, if given) with an alarm on ``part``, or None."""
        if part not in PARTS:
            raise ValueError(f"part must be one of {PARTS}, got {part!r}")
        on = getattr(self, f"alarm_{part}").copy()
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
        counts = {v: int(np.sum(self.verdict == v)) for v in VERDICTS}
        return {
            "windows": len(self),
            "window": int(self.window),
            "first_alarm": {part: self.first_alarm(part) for part in PARTS},
            "alarm_fraction": {part: float(np.mean(getattr(self, f"alarm_{part}"))) if len(self) else 0.0
                               for part in PARTS},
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
            w.writerow(_COLUMNS)
            for i in range(len(self)):
                w.writerow([_fmt(v) for v in self.row(i).values()])
        return path

    @classmethod
    def concat(cls, reports) -> MonitorReport:
        """Join reports (e.g. the rows :meth:`cdmpm.MismatchMonitor.update` emits) in order."""
        reports = list(reports)
        if not reports:
            raise ValueError("concat needs at least one report")
        kw = {}
        for f in fields(cls):
            if f.name == "features":
                kw["features"] = {k: np.concatenate([r.features[k] for r in reports]) for k in reports[0].features}
            elif f.name in ("window", "calibration"):
                kw[f.name] = getattr(reports[0], f.name)
            else:
                kw[f.name] = np.concatenate([getattr(r, f.name) for r in reports])
        return cls(**kw)


def _fmt(v):
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return "" if np.isnan(v) else repr(v)
    return v
