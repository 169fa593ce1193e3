"""Data files: NPZ with keys ``y, u, ts, centres, bin_width`` (optional ``valid_bins``), CSV exports with one
row per scan (SPEC section 6), and records in Zarr stores read lazily as dask arrays (:func:`save_zarr`,
:func:`open_zarr`, from :mod:`cdmpm.zarr_record`; the ``dask`` extra). Nothing here unpickles: NPZ files are read
with ``allow_pickle=False``.

:func:`load_csv` reads a whole export into memory; ``cdmpm convert`` (:func:`cdmpm.convert.convert`) streams a
long one into a Zarr record instead."""

from __future__ import annotations

import pathlib
import zipfile
from dataclasses import dataclass

import numpy as np

from ._validate import (
    as_bool_mask,
    as_float_matrix,
    as_float_vector,
    check_positive,
    check_real,
    refuse_overwrite,
)
from .errors import DataError, DimensionError
from .zarr_record import ZarrRecord, ZarrWriter, open_zarr, save_zarr

__all__ = ["CDData", "ZarrRecord", "ZarrWriter", "load_data", "load_csv", "open_zarr", "save_data", "save_zarr"]


@dataclass(frozen=True)
class CDData:
    """Scanner and actuator profiles of one record.

    Attributes
    ----------
    y : ndarray of shape (n_scans, n_bins)
    u : ndarray of shape (n_scans, n_actuators)
    ts : float
        Scan interval in seconds.
    centres : ndarray of shape (n_actuators,)
        Actuator response centres in bin coordinates.
    bin_width : float
        Bin width in mm.
    valid_bins : ndarray of bool of shape (n_bins,)
    """

    y: np.ndarray
    u: np.ndarray
    ts: float
    centres: np.ndarray
    bin_width: float
    valid_bins: np.ndarray

    def __post_init__(self) -> None:
        if self.y.shape[0] != self.u.shape[0]:
            raise DimensionError(
                f"y and u must have the same number of scans, got {self.y.shape[0]} and {self.u.shape[0]}"
            )
        if self.u.shape[1] != self.centres.size:
            raise DimensionError(f"u has {self.u.shape[1]} columns but centres has {self.centres.size} entries")
        if self.valid_bins.shape != (self.y.shape[1],):
            raise DimensionError(f"valid_bins must have shape ({self.y.shape[1]},), got {self.valid_bins.shape}")

    def window(self, start: int, stop: int) -> CDData:
        return CDData(self.y[start:stop], self.u[start:stop], self.ts, self.centres, self.bin_width, self.valid_bins)


def _build(y, u, ts, centres, bin_width, valid_bins) -> CDData:
    y = as_float_matrix(y, "y", allow_nan=True)
    u = as_float_matrix(u, "u", allow_nan=True)
    centres = as_float_vector(centres, "centres")
    valid = np.ones(y.shape[1], bool) if valid_bins is None else as_bool_mask(valid_bins, "valid_bins", y.shape[1])
    ts = check_positive(check_real(ts, "ts"), "ts")
    bin_width = check_positive(check_real(bin_width, "bin_width"), "bin_width")
    return CDData(y, u, ts, centres, bin_width, valid)


def load_data(path) -> CDData:
    """Read an NPZ data file (keys ``y, u, ts, centres, bin_width``, optional ``valid_bins``)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no data file at {path}")
    keys = ("y", "u", "ts", "centres", "bin_width")
    try:
        # The file is opened here so that it is closed even when numpy fails to read it.
        with open(path, "rb") as fh:
            npz = np.load(fh, allow_pickle=False)
            if not isinstance(npz, np.lib.npyio.NpzFile):  # a bare .npy array, not an archive
                raise DataError(f"{path} is a single array, not an NPZ data file with keys {list(keys)}")
            missing = [k for k in keys if k not in npz.files]
            if missing:
                raise DataError(
                    f"{path} lacks the keys {missing} (an NPZ data file holds y, u, ts, centres, bin_width)"
                )
            fields = {k: npz[k] for k in keys}
            valid = npz["valid_bins"] if "valid_bins" in npz.files else None
    except DataError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        # e.g. object arrays (which would need pickle), a truncated or non-zip file
        raise DataError(f"{path} is not a plain NPZ data file: {exc}") from None
    for k in ("ts", "bin_width"):
        if fields[k].size != 1:
            raise DataError(f"{path}: {k} must be a single number, got shape {fields[k].shape}")
        fields[k] = fields[k].reshape(())
    return _build(fields["y"], fields["u"], fields["ts"], fields["centres"], fields["bin_width"], valid)


def save_data(path, data: CDData, *, overwrite: bool = False) -> pathlib.Path:
    """Write ``data`` as an NPZ data file; an existing file is kept unless ``overwrite=True``."""
    path = pathlib.Path(path)
    refuse_overwrite(path, overwrite)
    with open(path, "wb") as fh:
        np.savez(fh, y=data.y, u=data.u, ts=np.float64(data.ts), centres=data.centres,
                 bin_width=np.float64(data.bin_width), valid_bins=data.valid_bins)
    return path


def load_csv(y_path, u_path, *, ts: float, centres, bin_width: float, valid_bins=None) -> CDData:
    """Read QCS/historian CSV exports: one row per scan, one column per bin (``y``) or actuator (``u``).

    Lines starting with ``#`` are comments; a first line that is not numeric is taken as a header. Empty fields
    and ``nan`` are missing values (dead bins, missing scans).
    """
    y = _read_csv(pathlib.Path(y_path), "y")
    u = _read_csv(pathlib.Path(u_path), "u")
    return _build(y, u, ts, centres, bin_width, valid_bins)


def _read_csv(path: pathlib.Path, name: str) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"no {name} file at {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path} is not a text (UTF-8) CSV file: {exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path} holds no data rows")
    try:
        [float(v) if v.strip() else np.nan for v in lines[0].split(",")]
    except ValueError:
        lines = lines[1:]  # a header row
    if not lines:
        raise DataError(f"{path} holds a header but no data rows")
    try:
        rows = [[float(v) if v.strip() else np.nan for v in ln.split(",")] for ln in lines]
    except ValueError as exc:
        raise DataError(f"{path}: non-numeric value ({exc})") from None
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise DataError(f"{path}: rows have different numbers of columns {sorted(widths)}")
    return np.asarray(rows, dtype=float)
