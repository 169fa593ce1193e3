"""Converting NPZ data files and CSV exports to Zarr records, a block of scans at a time (``cdmpm convert``).

Memory stays bounded by a block whatever the record's length:

- an NPZ data file's ``y`` and ``u`` are read row block by row block from the archive's ``.npy`` members (the
  NPY header gives the shape and dtype; the rows follow in C order), never loaded whole;
- CSV exports (one row per scan, one column per bin or actuator) are parsed by pyarrow's streaming CSV reader,
  which yields record batches of a few MB; ``y`` and ``u`` are read in step and written in blocks of equal scans.

The CSV conventions are those of :func:`cdmpm.io.load_csv`: lines starting with ``#`` are comments, a first line
that is not numeric is a header, empty fields and ``nan`` are missing readings. (A comment line inside the data
whose number of commas equals the data's cannot be told from a row, and is reported as a non-numeric value.)

The record is written to ``<target>.partial`` and moved into place once complete, so a failed conversion leaves
no half record at ``target`` and an existing one (replaced only with ``overwrite``) intact until the new one is
whole.
"""

from __future__ import annotations

import pathlib
import shutil
import zipfile
from collections.abc import Iterator

import numpy as np

from ._optional import require
from ._validate import as_float_vector, check_int, check_positive, check_real, refuse_overwrite
from .errors import DataError, DimensionError, ParameterError
from .zarr_record import DEFAULT_CHUNK_SCANS, ZarrRecord, ZarrWriter, open_zarr

__all__ = ["convert", "read_numbers"]

#: Bytes per pyarrow CSV block: 4 MB of text is some 2,000 scans of 222 bins.
CSV_BLOCK_BYTES = 1 << 22
_PARTIAL = ".partial"


def convert(source, target, *, u=None, centres=None, bin_width=None, scan_interval=None, valid_bins=None,
            chunk_scans: int = DEFAULT_CHUNK_SCANS, overwrite: bool = False, progress: bool = False) -> ZarrRecord:
    """Convert an NPZ data file, or CSV exports of ``y`` and ``u``, to a Zarr record at ``target``.

    Parameters
    ----------
    source : path
        An NPZ data file (``.npz``: keys ``y, u, ts, centres, bin_width``, optional ``valid_bins``) or the CSV
        export of ``y`` (``.csv``).
    target : path
        The Zarr store to write (a folder); an existing one is kept unless ``overwrite``.
    u : path, optional
        CSV only: the export of ``u``, one row per scan as in ``source``.
    centres : array_like, optional
        CSV only (required): the actuator response centres in bin coordinates.
    bin_width : float, optional
        CSV only (required): bin width in mm.
    scan_interval : float, optional
        CSV only: seconds between scans (an NPZ data file's ``ts``). If known, the scans' timestamps are
        ``0, scan_interval, 2 scan_interval, ...`` seconds from the first scan; else NaN.
    valid_bins : array_like of bool, optional
        CSV only: the bins to use (default all).
    chunk_scans : int
        Scans per chunk of the store, and per block written.
    overwrite : bool
    progress : bool
        Print the scans written so far.

    Returns
    -------
    ZarrRecord
        The record written, opened.
    """
    source, target = pathlib.Path(source), pathlib.Path(target)
    refuse_overwrite(target, overwrite)
    chunk_scans = check_int(chunk_scans, "chunk_scans", minimum=1)
    if not source.is_file():
        raise FileNotFoundError(f"no data file at {source}")
    suffix = source.suffix.lower()
    csv_only = {"u": u, "centres": centres, "bin_width": bin_width, "scan_interval": scan_interval,
                "valid_bins": valid_bins}
    if suffix == ".npz":
        given = [k for k, v in csv_only.items() if v is not None]
        if given:
            raise ParameterError(f"{given} are for CSV exports; an NPZ data file holds its own")
        attrs, blocks = _npz_source(source, chunk_scans)
    elif suffix == ".csv":
        if u is None or centres is None or bin_width is None:
            raise ParameterError("a CSV export of y needs u (the CSV export of u), centres and bin_width")
        if not pathlib.Path(u).is_file():
            raise FileNotFoundError(f"no u file at {u}")
        attrs = {"centres": as_float_vector(centres, "centres"),
                 "bin_width": check_positive(check_real(bin_width, "bin_width"), "bin_width"),
                 "scan_interval": None if scan_interval is None else check_positive(
                     check_real(scan_interval, "scan_interval"), "scan_interval"),
                 "valid_bins": valid_bins}
        blocks = _csv_source(source, pathlib.Path(u), chunk_scans)
    else:
        raise ParameterError(f"{source}: convert reads NPZ data files (.npz) and CSV exports (.csv), got "
                             f"{source.suffix!r}")
    partial = target.with_name(target.name + _PARTIAL)
    if partial.exists():  # left by a conversion that failed or was killed
        shutil.rmtree(partial) if partial.is_dir() else partial.unlink()
    try:
        writer = ZarrWriter(partial, centres=attrs["centres"], bin_width=attrs["bin_width"],
                            valid_bins=attrs["valid_bins"], scan_interval=attrs["scan_interval"],
                            chunk_scans=chunk_scans)
        interval = attrs["scan_interval"]
        for y, uu in blocks:
            n0 = writer.n_scans
            ts = None if interval is None else (n0 + np.arange(y.shape[0])) * interval
            writer.append(y, uu, ts)
            if progress:
                print(f"\rwrote {writer.n_scans} scans", end="", flush=True)
        if progress:
            print()
        if writer.n_scans == 0:
            raise DataError(f"{source} holds no scans")
    except BaseException:
        if partial.exists():
            shutil.rmtree(partial)
        raise
    _replace(partial, target)
    return open_zarr(target)


def _replace(partial: pathlib.Path, target: pathlib.Path) -> None:
    """Move the complete record into place; an existing one is removed only after the new one is there."""
    if not target.exists():
        partial.rename(target)
        return
    old = target.with_name(target.name + ".old")
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()
    target.rename(old)
    partial.rename(target)
    shutil.rmtree(old) if old.is_dir() else old.unlink()


# -- NPZ ------------------------------------------------------------------------------------------------------------


def _npz_source(path: pathlib.Path, chunk_scans: int) -> tuple:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise DataError(f"{path} is not an NPZ data file: {exc}") from None
    with zf:
        names = set(zf.namelist())
        missing = [k for k in ("y", "u", "ts", "centres", "bin_width") if f"{k}.npy" not in names]
        if missing:
            raise DataError(f"{path} lacks the keys {missing} (an NPZ data file holds y, u, ts, centres, bin_width)")
        small = {k: _small_member(zf, k, path) for k in ("ts", "centres", "bin_width", "valid_bins")
                 if f"{k}.npy" in names}
    for k in ("ts", "bin_width"):
        if small[k].size != 1:
            raise DataError(f"{path}: {k} must be a single number, got shape {small[k].shape}")
    attrs = {"centres": as_float_vector(small["centres"], "centres"),
             "bin_width": check_positive(check_real(small["bin_width"].reshape(()), "bin_width"), "bin_width"),
             "scan_interval": check_positive(check_real(small["ts"].reshape(()), "ts"), "ts"),
             "valid_bins": small.get("valid_bins")}
    return attrs, _npz_blocks(path, chunk_scans)


def _small_member(zf: zipfile.ZipFile, key: str, path: pathlib.Path) -> np.ndarray:
    with zf.open(f"{key}.npy") as fh:
        try:
            return np.lib.format.read_array(fh, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise DataError(f"{path}: {key} is not a plain array: {exc}") from None


def _npz_blocks(path: pathlib.Path, chunk_scans: int) -> Iterator[tuple]:
    with zipfile.ZipFile(path) as zf, zf.open("y.npy") as fy, zf.open("u.npy") as fu:
        ny, my, ry = _npy_rows(fy, "y", path)
        nu, mu, ru = _npy_rows(fu, "u", path)
        if ny != nu:
            raise DimensionError(f"{path}: y and u must have the same number of scans, got {ny} and {nu}")
        for a in range(0, ny, chunk_scans):
            k = min(chunk_scans, ny - a)
            yield ry(k), ru(k)


def _npy_rows(fh, key: str, path: pathlib.Path) -> tuple:
    """``(n_rows, n_cols, read)`` of a 2-D ``.npy`` stream; ``read(k)`` returns its next k rows."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh)
        else:
            raise ValueError(f"NPY format version {version} is not read in blocks")
    except ValueError as exc:
        raise DataError(f"{path}: {key} is not a plain array: {exc}") from None
    if dtype.hasobject:
        raise DataError(f"{path}: {key} holds Python objects (which would need pickle), not numbers")
    if len(shape) != 2:
        raise DimensionError(f"{path}: {key} must be two-dimensional (n_scans, n_channels), got shape {shape}")
    if fortran and shape[0] > 1 and shape[1] > 1:
        raise DataError(f"{path}: {key} is stored in Fortran order, whose scans cannot be read in blocks; save it "
                        f"in C order (np.ascontiguousarray)")
    n, m = int(shape[0]), int(shape[1])

    def read(k: int) -> np.ndarray:
        want = k * m * dtype.itemsize
        buf = fh.read(want)
        if len(buf) != want:
            raise DataError(f"{path}: {key} is truncated")
        return np.frombuffer(buf, dtype=dtype).reshape(k, m)

    return n, m, read


# -- CSV ------------------------------------------------------------------------------------------------------------


def _csv_layout(path: pathlib.Path, name: str) -> tuple:
    """``(lines before the data, columns)``: comments, blank lines and a header are skipped (read line by line
    up to the first data row only)."""
    skip = 0
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                text = line.strip()
                if not text or text.startswith("#"):
                    skip += 1
                    continue
                fields = text.split(",")
                try:
                    [float(v) if v.strip() else np.nan for v in fields]
                except ValueError:
                    skip += 1  # a header row; the next data line sets the width
                    for line2 in fh:
                        text2 = line2.strip()
                        if text2 and not text2.startswith("#"):
                            return skip, len(text2.split(","))
                        skip += 1
                    raise DataError(f"{path} holds a header but no data rows") from None
                return skip, len(fields)
    except UnicodeDecodeError as exc:
        raise DataError(f"{path} is not a text (UTF-8) CSV file: {exc}") from None
    raise DataError(f"{path} holds no data rows ({name})")


def _csv_batches(path: pathlib.Path, name: str) -> Iterator[np.ndarray]:
    pa = require("pyarrow", "cdmpm convert of CSV exports")
    pacsv = require("pyarrow.csv", "cdmpm convert of CSV exports")
    if not path.is_file():
        raise FileNotFoundError(f"no {name} file at {path}")
    skip, ncols = _csv_layout(path, name)

    def comment_or_error(row) -> str:
        return "skip" if (row.text or "").lstrip().startswith("#") else "error"

    try:
        # Opening reads (and converts) the first block already.
        reader = pacsv.open_csv(
            path,
            read_options=pacsv.ReadOptions(skip_rows=skip, autogenerate_column_names=True,
                                           block_size=CSV_BLOCK_BYTES),
            parse_options=pacsv.ParseOptions(invalid_row_handler=comment_or_error),
            convert_options=pacsv.ConvertOptions(column_types={f"f{i}": pa.float64() for i in range(ncols)}))
        for batch in reader:
            if batch.num_columns != ncols:
                raise DataError(f"{path}: rows have {batch.num_columns} columns, the first data row {ncols}")
            # Null (an empty field, "nan") becomes NaN: a missing reading.
            yield np.column_stack([batch.column(i).to_numpy(zero_copy_only=False) for i in range(ncols)])
    except pa.ArrowInvalid as exc:
        raise DataError(f"{path}: {exc}") from None


def _csv_source(y_path: pathlib.Path, u_path: pathlib.Path, chunk_scans: int) -> Iterator[tuple]:
    """Blocks of ``chunk_scans`` scans of both exports, read in step."""
    ys, us = _Rows(_csv_batches(y_path, "y")), _Rows(_csv_batches(u_path, "u"))
    while True:
        y, u = ys.take(chunk_scans), us.take(chunk_scans)
        if y.shape[0] != u.shape[0]:
            ny, nu = ys.count + y.shape[0], us.count + u.shape[0]
            raise DimensionError(f"{y_path} and {u_path} must hold the same number of scans; they differ from "
                                 f"scan {min(ny, nu)} on")
        if y.shape[0] == 0:
            return
        ys.count += y.shape[0]
        us.count += u.shape[0]
        yield y, u


class _Rows:
    """Rows of a stream of blocks, taken ``k`` at a time (at most one block is held beyond what is taken)."""

    def __init__(self, blocks: Iterator[np.ndarray]):
        self._blocks = blocks
        self._held: list = []
        self._n = 0
        self.count = 0

    def take(self, k: int) -> np.ndarray:
        while self._n < k:
            block = next(self._blocks, None)
            if block is None:
                break
            self._held.append(block)
            self._n += block.shape[0]
        if not self._held:
            return np.zeros((0, 0))
        rows = np.concatenate(self._held)
        out, rest = rows[:k], rows[k:]
        self._held = [rest] if rest.shape[0] else []
        self._n = rest.shape[0]
        return out


def read_numbers(path, name: str) -> np.ndarray:
    """Numbers from a small text file (one per line or comma-separated; ``#`` comments), e.g. ``centres``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {name} file at {path}")
    values = []
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.split("#", 1)[0]
        for v in text.replace(",", " ").split():
            try:
                values.append(float(v))
            except ValueError:
                raise DataError(f"{path}: {name} holds a non-numeric value {v!r}") from None
    if not values:
        raise DataError(f"{path} holds no {name}")
    return np.array(values)
