"""Records in Zarr stores: scans that never have to fit in memory, read lazily as dask arrays.

A record (SPEC section 6: ``y``, ``u``, ``ts`` with ``centres``, ``bin_width``, ``valid_bins``) is kept as a Zarr
group (format 3) holding

- the arrays ``y`` (n_scans, n_bins), ``u`` (n_scans, n_actuators) and ``ts`` (n_scans,), float64, chunked along
  the scans only (``chunk_scans`` scans per chunk, every column of a scan in the same chunk, so a window of
  scans reads whole rows from one or two chunks);
- the group attribute ``cdmpm_record``: ``format``, ``version``, ``n_scans``, ``centres``, ``bin_width``,
  ``valid_bins`` and ``scan_interval`` (seconds, or null).

``ts`` holds one timestamp per scan (seconds, NaN where unknown), as :meth:`cdmpm.MismatchMonitor.score` takes them;
``scan_interval`` is the NPZ data file's ``ts`` (the interval), kept when a data file is converted.

``n_scans`` is the committed length. An append enlarges the arrays, writes the new scans and only then raises
``n_scans``, so a crash during an append leaves the record as it was before it: rows past ``n_scans`` are never
read, and the next append writes over them. Missing scans (rows of NaN) and dead bins (columns of NaN) are stored
as they are, so a window read from the store equals the same window of the arrays in memory, bit for bit.
"""

from __future__ import annotations

import json
import pathlib
import shutil
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._optional import require
from ._validate import as_bool_mask, as_float_vector, check_int, check_positive, check_real, scan_pair
from .errors import DataError, DimensionError, ParameterError
from .stream import timestamps

__all__ = ["DEFAULT_CHUNK_SCANS", "ZarrRecord", "ZarrWriter", "open_zarr", "save_zarr"]

FORMAT = "cdmpm.record"
FORMAT_VERSION = 1
ATTRIBUTE = "cdmpm_record"
#: Scans per chunk: 4096 scans of 222 bins are 7.3 MB of float64, a few windows of 400 scans.
DEFAULT_CHUNK_SCANS = 4096
_ARRAYS = ("y", "u", "ts")


@dataclass(frozen=True)
class ZarrRecord:
    """A record in a Zarr store, its scans as lazy dask arrays (nothing is read until computed).

    Attributes
    ----------
    path : pathlib.Path
    y : dask.array.Array of shape (n_scans, n_bins)
    u : dask.array.Array of shape (n_scans, n_actuators)
    ts : dask.array.Array of shape (n_scans,)
        Timestamps of the scans in seconds (NaN where unknown).
    centres : ndarray of shape (n_actuators,)
    bin_width : float
        Bin width in mm.
    valid_bins : ndarray of bool of shape (n_bins,)
    scan_interval : float or None
        Seconds between scans, if known (the NPZ data file's ``ts``).
    """

    path: pathlib.Path
    y: Any
    u: Any
    ts: Any
    centres: np.ndarray
    bin_width: float
    valid_bins: np.ndarray
    scan_interval: float | None

    @property
    def n_scans(self) -> int:
        return int(self.y.shape[0])

    @property
    def n_bins(self) -> int:
        return int(self.y.shape[1])


class ZarrWriter:
    """Write a record to a Zarr store block by block (bounded memory: one block at a time).

    Parameters
    ----------
    path : path
        The store (a folder).
    centres : array_like of shape (n_actuators,)
    bin_width : float
    valid_bins : array_like of bool of shape (n_bins,), optional
        Default: every bin.
    scan_interval : float, optional
    mode : {"create", "append", "overwrite"}
        A new store (an existing path is refused); add scans to an existing record of the same attributes (or
        start one); replace an existing record (never a path that is not one).
    chunk_scans : int
        Scans per chunk of a new store (an existing store keeps its own).
    """

    def __init__(self, path, *, centres, bin_width, valid_bins=None, scan_interval=None, mode: str = "create",
                 chunk_scans: int = DEFAULT_CHUNK_SCANS):
        self._zarr = require("zarr", "Zarr records")
        self.path = pathlib.Path(path)
        self.centres = as_float_vector(centres, "centres")
        self.bin_width = check_positive(check_real(bin_width, "bin_width"), "bin_width")
        self.scan_interval = None if scan_interval is None else check_positive(check_real(scan_interval,
                                                                                          "scan_interval"),
                                                                               "scan_interval")
        self._valid = valid_bins
        self.chunk_scans = check_int(chunk_scans, "chunk_scans", minimum=1)
        if mode not in ("create", "append", "overwrite"):
            raise ParameterError(f"mode must be 'create', 'append' or 'overwrite', got {mode!r}")
        self._group = None
        self._replace = False
        self.n_scans = 0
        if self.path.exists():
            if mode == "create":
                raise FileExistsError(f"{self.path} exists; pass overwrite=True to replace it (or append=True to add "
                                      f"scans to it)")
            _read_attributes(self.path)  # raises unless it is a record: nothing else is replaced or appended to
            if mode == "overwrite":
                self._replace = True  # removed by the first append, once its scans are checked
            else:
                self._open_existing()

    def _open_existing(self) -> None:
        group = self._zarr.open_group(str(self.path), mode="r+")
        attrs = _read_attributes(self.path)
        n_bins = int(group["y"].shape[1])
        if self._valid is not None:
            self._valid = as_bool_mask(self._valid, "valid_bins", n_bins)
        pairs: tuple[tuple[str, Any, Any], ...] = (
            ("centres", self.centres, np.asarray(attrs["centres"], float)),
            ("bin_width", self.bin_width, attrs["bin_width"]),
            ("valid_bins", self._valid, np.asarray(attrs["valid_bins"], bool)),
            ("scan_interval", self.scan_interval, attrs.get("scan_interval")))
        for key, mine, theirs in pairs:
            if key in ("valid_bins", "scan_interval") and mine is None:
                continue  # not given: the record's own
            if theirs is None or np.shape(mine) != np.shape(theirs) or not np.array_equal(mine, theirs):
                raise DataError(f"cannot append to {self.path}: its {key} differs from the one given")
        self._group = group
        self._attrs = attrs
        self.n_scans = int(attrs["n_scans"])

    def _create(self, n_bins: int, n_act: int) -> None:
        valid = (np.ones(n_bins, bool) if self._valid is None else as_bool_mask(self._valid, "valid_bins", n_bins))
        if self._replace and self.path.exists():
            shutil.rmtree(self.path)
        group = self._zarr.open_group(str(self.path), mode="w-")
        c = self.chunk_scans
        for name, width in (("y", n_bins), ("u", n_act), ("ts", None)):
            shape, chunks = ((0, width), (c, width)) if width is not None else ((0,), (c,))
            group.create_array(name, shape=shape, chunks=chunks, dtype="f8", fill_value=np.nan)
        self._attrs = {"format": FORMAT, "version": FORMAT_VERSION, "n_scans": 0,
                       "centres": self.centres.tolist(), "bin_width": self.bin_width,
                       "valid_bins": valid.tolist(), "scan_interval": self.scan_interval}
        group.attrs.update({ATTRIBUTE: self._attrs})
        self._group = group

    def append(self, y, u, ts=None) -> int:
        """Add the scans ``y`` (k, n_bins), ``u`` (k, n_actuators) and their timestamps ``ts`` (k,) (NaN if
        None); returns the record's number of scans after them. Rows of NaN are missing scans, as in memory."""
        y, u = scan_pair(y, u, self.centres.size)
        t = timestamps(ts, y.shape[0])
        if self._group is None:
            self._create(y.shape[1], u.shape[1])
        group = self._group
        assert group is not None
        if y.shape[1] != group["y"].shape[1]:
            raise DimensionError(f"y has {y.shape[1]} bins but the record at {self.path} has {group['y'].shape[1]}")
        a, b = self.n_scans, self.n_scans + y.shape[0]
        for name, block in (("y", y), ("u", u), ("ts", t)):
            arr = group[name]
            arr.resize((b, *arr.shape[1:]))
            arr[a:b] = block
        # The commit point: until n_scans is raised, readers (and a crash) see the record without these scans.
        self._attrs = {**self._attrs, "n_scans": b}
        group.attrs.update({ATTRIBUTE: self._attrs})
        self.n_scans = b
        return b


def save_zarr(path, *, y, u, ts=None, centres, bin_width, valid_bins=None, scan_interval=None,
              append: bool = False, overwrite: bool = False, chunk_scans: int = DEFAULT_CHUNK_SCANS) -> ZarrRecord:
    """Write a record to a Zarr store (or add scans to one); returns it opened (:func:`open_zarr`).

    ``y``, ``u`` and ``ts`` may be NumPy or dask arrays: they are written ``chunk_scans`` scans at a time, so a
    dask array is never computed whole.

    Parameters
    ----------
    path : path
        The store, a folder (``.zarr`` by convention).
    y : array_like of shape (n_scans, n_bins)
    u : array_like of shape (n_scans, n_actuators)
    ts : array_like of shape (n_scans,), optional
        Timestamps in seconds (default NaN: unknown).
    centres : array_like of shape (n_actuators,)
    bin_width : float
    valid_bins : array_like of bool of shape (n_bins,), optional
        Default every bin (when appending: the record's own).
    scan_interval : float, optional
        Seconds between scans, if known.
    append : bool
        Add the scans after those of the record at ``path`` (which must have the same attributes), or start it.
    overwrite : bool
        Replace the record at ``path``. Without ``append`` or ``overwrite`` an existing path is refused.
    chunk_scans : int
        Scans per chunk of a new store.

    Returns
    -------
    ZarrRecord
    """
    if append and overwrite:
        raise ParameterError("give append=True or overwrite=True, not both")
    n = _length(y, "y")
    if _length(u, "u") != n:
        raise DimensionError(f"y and u must have the same number of scans, got {n} and {_length(u, 'u')}")
    if ts is not None and _length(ts, "ts") != n:
        raise DimensionError(f"ts must have one entry per scan, shape ({n},), got {np.shape(ts)}")
    mode = "append" if append else "overwrite" if overwrite else "create"
    writer = ZarrWriter(path, centres=centres, bin_width=bin_width, valid_bins=valid_bins,
                        scan_interval=scan_interval, mode=mode, chunk_scans=chunk_scans)
    step = writer.chunk_scans
    for a in range(0, max(n, 1), step):
        b = min(a + step, n)
        writer.append(np.asarray(y[a:b]), np.asarray(u[a:b]), None if ts is None else np.asarray(ts[a:b]))
    return open_zarr(path)


def _length(x, name: str) -> int:
    shape = getattr(x, "shape", None)
    if shape is None:
        shape = np.shape(x)
    if len(shape) == 0:
        raise DimensionError(f"{name} must be an array of scans, got a scalar")
    return int(shape[0])


def open_zarr(path) -> ZarrRecord:
    """Open a record written by :func:`save_zarr` (or ``cdmpm convert``): lazy dask arrays and the attributes.

    Raises FileNotFoundError if there is nothing at ``path`` and :class:`~cdmpm.errors.DataError` (naming what
    is wrong) if it is not a readable record.
    """
    zarr = require("zarr", "Zarr records")
    da = require("dask.array", "Zarr records")
    path = pathlib.Path(path)
    attrs = _read_attributes(path)
    try:
        group = zarr.open_group(str(path), mode="r")
        arrays = {name: group[name] for name in _ARRAYS}
    except KeyError as exc:
        raise DataError(f"{path} is not a cdmpm record: it lacks the array {exc}") from None
    except Exception as exc:  # zarr's errors for damaged metadata have no common base class
        raise DataError(f"{path} is not a readable Zarr store: {type(exc).__name__}: {exc}") from None
    try:
        n = check_int(attrs["n_scans"], "n_scans", minimum=0)
        centres = as_float_vector(attrs["centres"], "centres")
        bin_width = check_positive(check_real(attrs["bin_width"], "bin_width"), "bin_width")
        si = attrs.get("scan_interval")
        scan_interval = None if si is None else check_positive(check_real(si, "scan_interval"), "scan_interval")
        y, u, ts = arrays["y"], arrays["u"], arrays["ts"]
        if len(y.shape) != 2 or len(u.shape) != 2 or len(ts.shape) != 1:
            raise DataError(f"y, u, ts must be 2-, 2- and 1-dimensional, got shapes {y.shape}, {u.shape}, {ts.shape}")
        if min(y.shape[0], u.shape[0], ts.shape[0]) < n:
            raise DataError(f"the arrays hold fewer scans ({y.shape[0]}, {u.shape[0]}, {ts.shape[0]}) than the "
                            f"record's n_scans = {n}")
        if u.shape[1] != centres.size:
            raise DataError(f"u has {u.shape[1]} columns but centres has {centres.size} entries")
        valid = as_bool_mask(np.asarray(attrs["valid_bins"]), "valid_bins", int(y.shape[1]))
        for name, arr in arrays.items():
            if not np.issubdtype(arr.dtype, np.floating):
                raise DataError(f"{name} must be floating point, got dtype {arr.dtype}")
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path} is not a valid cdmpm record: {exc}") from None
    # The dask chunks are the store's, so a task reads whole chunks and never a chunk twice over.
    lazy = {name: da.from_zarr(arr)[:n] for name, arr in arrays.items()}
    return ZarrRecord(path=path, y=lazy["y"], u=lazy["u"], ts=lazy["ts"], centres=centres, bin_width=bin_width,
                      valid_bins=valid, scan_interval=scan_interval)


def _read_attributes(path: pathlib.Path) -> dict:
    """The record's attributes from the group's metadata (``zarr.json``), read as JSON, nothing executed."""
    if not path.exists():
        raise FileNotFoundError(f"no Zarr record at {path}")
    meta = path / "zarr.json"
    if not path.is_dir() or not meta.is_file():
        raise DataError(f"{path} is not a cdmpm Zarr record (no zarr.json in a folder)")
    try:
        doc = json.loads(meta.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{meta} is not valid JSON: {exc}") from None
    attrs = doc.get("attributes", {}).get(ATTRIBUTE) if isinstance(doc, dict) else None
    if not isinstance(attrs, dict) or attrs.get("format") != FORMAT:
        raise DataError(f"{path} is a Zarr store but not a cdmpm record (no {ATTRIBUTE!r} attribute)")
    if attrs.get("version") != FORMAT_VERSION:
        raise DataError(f"{path} is a cdmpm record of version {attrs.get('version')!r}; this cdmpm reads version "
                        f"{FORMAT_VERSION}")
    return attrs
