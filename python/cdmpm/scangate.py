"""Which scans read from the source the live monitor accepts: the counter rules and the bad-data rules.

A read of the source is a :class:`Snapshot` (the scan counter, y and u as one read request returned them).
:meth:`ScanGate.admit` decides, without changing anything, whether it is

- ``accept``: a new scan; ``missing`` scans were skipped by the counter since the last accepted one (the service
  was down, the link dropped, or scans were rejected) and become missing scans, as in batch;
- ``duplicate``: the scan already accepted, read again (a second notification, or the first read after a
  reconnection): ignored without a rejection;
- ``reject``: bad data, with one of the :data:`REASONS` codes.

A rejected scan does not use up its count: a good scan with the same count read afterwards is accepted (a
source that corrects a bad value loses nothing); if the counter moves on instead, the count becomes missing.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

__all__ = ["REASONS", "Admission", "ScanGate", "Snapshot"]

#: Reason codes of rejected scans (they appear in log lines and in the scan log).
REASONS = {
    "unreadable": "the read did not return good values for the counter, y and u",
    "bad_counter": "the scan counter is not a non-negative integer",
    "counter_repeated": "the counter did not move but y or u changed",
    "counter_backwards": "the counter is below the last accepted scan's",
    "counter_jump": "the counter moved by more than [source] max_gap scans",
    "wrong_length": "y or u does not have the monitor's number of bins or actuators",
    "nan_scan": "every bin of y is NaN",
    "non_finite": "y holds an infinite value, or u a NaN or infinite one",
    "stale": "y is bit for bit the last accepted scan's although the counter moved",
}


@dataclass(frozen=True)
class Snapshot:
    """The scan counter, y and u as read together from the source (raw values), and y's timestamp (s)."""

    count: object
    y: object
    u: object
    ts: float = float("nan")


@dataclass(frozen=True)
class Admission:
    """What :meth:`ScanGate.admit` decided about one snapshot.

    Attributes
    ----------
    action : str
        ``"accept"``, ``"duplicate"`` or ``"reject"``.
    count : int
        The scan count read (-1 if it was not an integer).
    missing : int
        Accepted scans only: counts skipped since the last accepted scan.
    reason, detail : str
        Rejected scans only: the :data:`REASONS` code and what exactly was wrong.
    y, u : ndarray or None
        Accepted scans only: the values as float64.
    """

    action: str
    count: int
    missing: int = 0
    reason: str = ""
    detail: str = ""
    y: np.ndarray | None = None
    u: np.ndarray | None = None


class ScanGate:
    """The rules of the module docstring for a monitor of ``n_bins`` bins and ``n_actuators`` actuators.

    Parameters
    ----------
    n_bins, n_actuators : int
    max_gap : int
        The largest counter step taken as missing scans.
    last : tuple of (int, ndarray, ndarray), optional
        The last accepted scan (count, y, u), when a stream is resumed.
    """

    def __init__(self, n_bins: int, n_actuators: int, *, max_gap: int, last: tuple | None = None):
        self.n_bins = int(n_bins)
        self.n_actuators = int(n_actuators)
        self.max_gap = int(max_gap)
        self.last_count: int | None = None
        self.last_y: np.ndarray | None = None
        self.last_u: np.ndarray | None = None
        if last is not None:
            self.accepted(*last)

    def accepted(self, count: int, y: np.ndarray, u: np.ndarray) -> None:
        """Record that the scan ``count`` was accepted (the next one is judged against it)."""
        self.last_count, self.last_y, self.last_u = int(count), np.array(y, float), np.array(u, float)

    def admit(self, snap: Snapshot) -> Admission:
        """Judge one snapshot against the last accepted scan (the gate itself is not changed)."""
        count = _as_count(snap.count)
        if count is None:
            return Admission("reject", -1, reason="bad_counter", detail=f"scan counter {snap.count!r}")
        y, u = _as_values(snap.y), _as_values(snap.u)
        if y is None or u is None:
            which = "y" if y is None else "u"
            return Admission("reject", count, reason="unreadable", detail=f"{which} is not an array of numbers")
        last = self.last_count
        if last is not None:
            if count == last:
                if _same(y, self.last_y) and _same(u, self.last_u):
                    return Admission("duplicate", count)
                return Admission("reject", count, reason="counter_repeated",
                                 detail=f"counter still {count} but the values changed")
            if count < last:
                return Admission("reject", count, reason="counter_backwards",
                                 detail=f"counter {count} after accepted scan {last}")
            if count - last - 1 > self.max_gap:
                return Admission("reject", count, reason="counter_jump",
                                 detail=f"counter {count} after {last}: {count - last - 1} missing scans > max_gap "
                                        f"{self.max_gap}")
        if y.size != self.n_bins or u.size != self.n_actuators:
            return Admission("reject", count, reason="wrong_length",
                             detail=f"y has {y.size} values (monitor: {self.n_bins}), u {u.size} "
                                    f"(monitor: {self.n_actuators})")
        if np.isnan(y).all():
            return Admission("reject", count, reason="nan_scan", detail="every bin of y is NaN")
        if np.isinf(y).any() or not np.isfinite(u).all():
            return Admission("reject", count, reason="non_finite", detail="y holds inf, or u NaN or inf")
        if last is not None and _same(y, self.last_y):
            return Admission("reject", count, reason="stale",
                             detail=f"y of count {count} equals that of accepted scan {last}")
        missing = 0 if last is None else count - last - 1
        return Admission("accept", count, missing=missing, y=y, u=u)


def _as_count(value) -> int | None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    if isinstance(value, numbers.Integral):
        count = int(value)
    elif np.isfinite(float(value)) and float(value).is_integer():
        count = int(float(value))
    else:
        return None
    return count if count >= 0 else None


def _as_values(value) -> np.ndarray | None:
    if value is None or isinstance(value, (str, bytes)):
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    return arr.ravel() if arr.ndim == 1 else (arr.reshape(1) if arr.ndim == 0 else None)


def _same(a: np.ndarray, b: np.ndarray | None) -> bool:
    return b is not None and a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))
