"""The scan log of the live monitor: an append-only file of the scans accepted since the last checkpoint.

Every record is written and flushed to disk before the scan it holds is used, so a scan the monitor has seen is
always on disk. A process killed while appending leaves at most the last record incomplete; :meth:`ScanLog.open`
finds it (its length prefix runs past the end of the file, or its CRC-32 does not match) and cuts the file back to
the last complete record. That scan was never used: it is read again from the source, or counted as missing.

File layout: the 8 bytes ``MAGIC``, then records of ``<u32 payload length><u32 CRC-32 of the payload><payload>``
(little endian). A payload starts with ``<u8 kind><i64 count><f64 ts><i64 rejected>``, ``rejected`` being the
number of rejected scans so far (so the count survives the restart of the log after a checkpoint):

- kind ``H`` (header, the first record of every file): ``count`` is the last scan count the checkpoint holds
  (-1 before the first one);
- kind ``S`` (an accepted scan): ``count`` its scan count, ``ts`` its timestamp (NaN if unknown), then
  ``<u32 n_bins><u32 n_actuators>`` and the float64 values of y and u;
- kind ``R`` (a rejected scan): ``count`` the scan count read (-1 if it was unreadable), ``rejected`` including
  this one, then the reason code as UTF-8.
"""

from __future__ import annotations

import os
import pathlib
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from .errors import DataError

__all__ = ["MAGIC", "LogRecord", "ScanLog", "read_records"]

MAGIC = b"CDMPMSL1"
_FRAME = struct.Struct("<II")
_HEAD = struct.Struct("<Bqdq")
_SIZES = struct.Struct("<II")
HEADER, SCAN, REJECTED = b"H", b"S", b"R"


@dataclass(frozen=True)
class LogRecord:
    """One record of the scan log (see the module docstring for what each kind holds)."""

    kind: bytes
    count: int
    ts: float = float("nan")
    rejected: int = 0
    y: np.ndarray | None = None
    u: np.ndarray | None = None
    reason: str = ""

    def encode(self) -> bytes:
        head = _HEAD.pack(self.kind[0], int(self.count), float(self.ts), int(self.rejected))
        if self.kind == SCAN:
            assert self.y is not None and self.u is not None
            y = np.ascontiguousarray(self.y, dtype="<f8")
            u = np.ascontiguousarray(self.u, dtype="<f8")
            body = _SIZES.pack(y.size, u.size) + y.tobytes() + u.tobytes()
        elif self.kind == REJECTED:
            body = self.reason.encode("utf-8")
        else:
            body = b""
        payload = head + body
        return _FRAME.pack(len(payload), zlib.crc32(payload)) + payload

    @classmethod
    def decode(cls, payload: bytes) -> LogRecord:
        if len(payload) < _HEAD.size:
            raise ValueError("payload shorter than a record head")
        kind_code, count, ts, rejected = _HEAD.unpack_from(payload)
        kind = bytes([kind_code])
        body = payload[_HEAD.size:]
        if kind == SCAN:
            n_bins, n_act = _SIZES.unpack_from(body)
            values = np.frombuffer(body, dtype="<f8", offset=_SIZES.size)
            if values.size != n_bins + n_act:
                raise ValueError(f"a scan record of {n_bins} + {n_act} values holds {values.size}")
            return cls(SCAN, count, ts, rejected, values[:n_bins].astype(float), values[n_bins:].astype(float))
        if kind == REJECTED:
            return cls(REJECTED, count, ts, rejected, reason=body.decode("utf-8"))
        if kind == HEADER:
            return cls(HEADER, count, ts, rejected)
        raise ValueError(f"unknown record kind {kind!r}")


class ScanLog:
    """An append-only scan log in one file; open it with :meth:`open`, which also recovers from a torn tail.

    Attributes
    ----------
    path : pathlib.Path
    dropped_bytes : int
        Bytes of an incomplete last record that :meth:`open` cut off (0 if the file ended cleanly).
    """

    def __init__(self, path: pathlib.Path, fh, dropped_bytes: int):
        self.path = path
        self._fh = fh
        self.dropped_bytes = dropped_bytes

    @classmethod
    def open(cls, path, *, header: LogRecord | None = None) -> tuple[ScanLog, list[LogRecord]]:
        """Open (or create, starting with ``header``) the log at ``path``; return it and its complete records.

        An incomplete or corrupt tail is cut off (``dropped_bytes``); records after a corrupt one are not trusted
        either, since each record was on disk before the next was written.
        """
        path = pathlib.Path(path)
        if not path.exists() or path.stat().st_size == 0:
            _write_new(path, header if header is not None else LogRecord(HEADER, -1))
        data = path.read_bytes()
        if not data.startswith(MAGIC):
            raise DataError(f"{path} is not a cdmpm scan log (it does not start with {MAGIC!r})")
        records, good = _parse(data)
        # The header is written with the file (beside it, then moved into place), so it is never torn.
        if not records or records[0].kind != HEADER:
            raise DataError(f"{path} does not start with a header record: not a cdmpm scan log, or damaged")
        dropped = len(data) - good
        fh = open(path, "r+b")
        if dropped:
            fh.truncate(good)
            fh.flush()
            os.fsync(fh.fileno())
        fh.seek(0, os.SEEK_END)
        return cls(path, fh, dropped), records

    def append(self, record: LogRecord) -> None:
        """Write one record and flush it to disk before returning (the scan may be used after this)."""
        self._fh.write(record.encode())
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def restart(self, header: LogRecord) -> None:
        """Replace the log by a new one holding only ``header`` (after a checkpoint made its records redundant).

        The new file is written beside the old one and moved over it, so a crash leaves one of the two complete
        files; the old one's records are all covered by the checkpoint and are skipped on replay.
        """
        self._fh.close()
        _write_new(self.path, header)
        self._fh = open(self.path, "r+b")
        self._fh.seek(0, os.SEEK_END)

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> ScanLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_records(path) -> list[LogRecord]:
    """The complete records of the log at ``path`` without changing the file (for ``cdmpm serve --status``)."""
    data = pathlib.Path(path).read_bytes()
    if not data.startswith(MAGIC):
        return []
    return _parse(data)[0]


def _parse(data: bytes) -> tuple[list[LogRecord], int]:
    """The complete records of ``data`` and the offset after the last of them."""
    records = []
    pos = len(MAGIC)
    while pos + _FRAME.size <= len(data):
        length, crc = _FRAME.unpack_from(data, pos)
        end = pos + _FRAME.size + length
        if end > len(data):
            break
        payload = data[pos + _FRAME.size:end]
        if zlib.crc32(payload) != crc:
            break
        try:
            records.append(LogRecord.decode(payload))
        except (ValueError, struct.error):
            break
        pos = end
    return records, pos


def _write_new(path: pathlib.Path, header: LogRecord) -> None:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as fh:
        fh.write(MAGIC + header.encode())
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(folder: pathlib.Path) -> None:
    # The rename itself must reach the disk too, or a power cut could bring the old file back.
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
