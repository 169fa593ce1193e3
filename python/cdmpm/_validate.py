"""Argument checks at the Python edge: every public function turns its inputs into clean float64 arrays here,
so the Rust core only ever sees contiguous, finite, correctly shaped data."""

from __future__ import annotations

import numbers
import pathlib

import numpy as np

from .errors import DimensionError, ParameterError


def _as_float_array(value, name: str, copy: bool = True) -> np.ndarray:
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be numeric array-like, got {type(value).__name__}")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged lists
        raise DimensionError(f"{name} could not be read as an array: {exc}") from None
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise TypeError(f"{name} must be real, got complex dtype {arr.dtype}")
    # A fresh C-contiguous float64 copy: the caller's array is never modified or aliased (``copy=False``: only
    # when the array is not already that, for readers that never write to it).
    return np.array(arr, dtype=np.float64, order="C", copy=True if copy else None)


def as_float_vector(value, name: str, *, allow_nan: bool = False) -> np.ndarray:
    arr = _as_float_array(value, name)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise DimensionError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if arr.size == 0:
        raise DimensionError(f"{name} must not be empty")
    _check_finite(arr, name, allow_nan)
    return arr


def as_float_matrix(value, name: str, *, allow_nan: bool = False, copy: bool = True) -> np.ndarray:
    arr = _as_float_array(value, name, copy)
    if arr.ndim != 2:
        raise DimensionError(f"{name} must be two-dimensional (n_scans, n_channels), got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DimensionError(f"{name} must not be empty, got shape {arr.shape}")
    _check_finite(arr, name, allow_nan)
    return arr


def scan_pair(y, u, n_actuators: int, *, y_name: str = "y", u_name: str = "u",
              model: str = "centres") -> tuple[np.ndarray, np.ndarray]:
    """``y`` (scans, bins) and ``u`` (scans, actuators) as float matrices (NaN allowed: missing scans), checked
    to hold the same scans and ``n_actuators`` columns of ``u`` (``model`` names where that count comes from)."""
    y = as_float_matrix(y, y_name, allow_nan=True)
    u = as_float_matrix(u, u_name, allow_nan=True)
    if y.shape[0] != u.shape[0]:
        raise DimensionError(f"{y_name} and {u_name} must have the same number of scans, "
                             f"got {y.shape[0]} and {u.shape[0]}")
    if u.shape[1] != n_actuators:
        raise DimensionError(f"{u_name} has {u.shape[1]} actuator columns but {model} has {n_actuators} entries")
    return y, u


def _check_finite(arr: np.ndarray, name: str, allow_nan: bool) -> None:
    if np.isinf(arr).any():
        raise ParameterError(f"{name} contains infinite values")
    if not allow_nan and np.isnan(arr).any():
        raise ParameterError(f"{name} contains NaN values")


def check_positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ParameterError(f"{name} must be finite and > 0, got {value!r}")
    return v


def check_int(value, name: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if not (isinstance(value, numbers.Real) and float(value).is_integer()):
            raise TypeError(f"{name} must be an integer, got {value!r}")
        value = float(value)
    value = int(value)
    if minimum is not None and value < minimum:
        raise ParameterError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ParameterError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_real(value, name: str, *, allow_nan: bool = False) -> float:
    """A finite real scalar (NaN allowed on request) as a float; a 0-d array counts as a scalar."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if np.isinf(value) or (np.isnan(value) and not allow_nan):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return value


def as_bool_mask(value, name: str, size: int) -> np.ndarray:
    """A boolean mask of shape ``(size,)``: booleans, or numbers that are all exactly 0 or 1 (never NaN, 0.5)."""
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be a boolean array, got {type(value).__name__}")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise DimensionError(f"{name} could not be read as an array: {exc}") from None
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have shape ({size},), got {arr.shape}")
    if arr.dtype == bool:
        return arr.copy()
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise TypeError(f"{name} must be a boolean array, got dtype {arr.dtype}")
    bad = ~np.isin(arr, (0, 1))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ParameterError(f"{name} must hold booleans (or 0/1), got {arr[i]!r} at index {i}")
    return arr.astype(bool)


def refuse_overwrite(path, overwrite: bool, *, flag: str = "overwrite=True") -> None:
    """Raise FileExistsError when ``path`` exists and the caller did not ask to replace it: nothing a user
    saved is overwritten silently."""
    if not overwrite and pathlib.Path(path).exists():
        raise FileExistsError(f"{path} exists; pass {flag} to replace it")
