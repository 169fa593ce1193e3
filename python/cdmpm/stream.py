"""A monitor's stream as a value: the last scans, their timestamps, the votes and the time index."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._validate import as_float_matrix, as_float_vector
from .errors import DimensionError, ParameterError
from .votes import VoteState

__all__ = ["StreamState", "as_block", "timestamps"]


@dataclass(frozen=True)
class StreamState:
    """Where a monitor's stream stands (treat as immutable; :meth:`MismatchMonitor.update` makes the next one).

    Attributes
    ----------
    t0 : int
        Sample index of the stream's first scan.
    count : int
        Scans accepted so far.
    y, u : ndarray of shape (k, n_bins), (k, n_actuators)
        The last ``k <= span - 1`` scans (all that a later window can still read: ``span`` is the monitor's
        window, or the identifier's longer ``alignment_window``), oldest first.
    ts : ndarray of shape (k,)
        Their timestamps (NaN where none was given).
    votes : VoteState
    """

    t0: int
    count: int
    y: np.ndarray
    u: np.ndarray
    ts: np.ndarray
    votes: VoteState


def as_block(x, name: str) -> np.ndarray:
    """One scan (n,) or a block (k, n) as a (k, n) float array (NaN allowed: a missing scan)."""
    if isinstance(x, (str, bytes)):
        raise TypeError(f"{name} must be a numeric array of one scan (n,) or a block (k, n), got a string")
    arr = np.asarray(x) if not isinstance(x, np.ndarray) else x
    if arr.ndim == 1:
        return as_float_vector(arr, name, allow_nan=True)[None, :]
    if arr.ndim == 2:
        return as_float_matrix(arr, name, allow_nan=True)
    raise DimensionError(f"{name} must be one scan (n,) or a block of scans (k, n), got shape {arr.shape}")


def timestamps(ts, k: int) -> np.ndarray:
    if ts is None:
        return np.full(k, np.nan)
    arr = np.atleast_1d(np.asarray(ts))
    if not (np.issubdtype(arr.dtype, np.number) and not np.iscomplexobj(arr)) and arr.dtype != bool:
        raise TypeError(f"ts must hold numbers (seconds), got dtype {arr.dtype}")
    arr = arr.astype(float)
    if arr.shape != (k,):
        raise DimensionError(f"ts must have one entry per scan, shape ({k},), got {arr.shape}")
    if np.isinf(arr).any():
        raise ParameterError("ts must be finite (NaN for an unknown time)")
    return arr
