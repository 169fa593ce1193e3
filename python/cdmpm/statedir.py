"""The live monitor's state directory: the checkpoint, the scan log and the report CSV, kept so that nothing is lost.

Files in ``state_dir``:

- ``checkpoint.json`` / ``checkpoint.npz``: the monitor with its stream state (:meth:`MismatchMonitor.save`, an
  atomic pair), written after every window and at shutdown. Its stream state says how far it is: the last scan
  count it holds is ``t0 + count - 1``.
- ``scans.log``: the scan log (:mod:`cdmpm.scanlog`), restarted after each checkpoint.
- ``report.csv``: one row per window, the columns of :meth:`MonitorReport.to_csv`.
- ``lock``: held (``flock``) by the running service, with its process id.

Protocol of one accepted scan: append it to the log (flushed to disk) -> feed the monitor -> if windows completed,
append their rows to the CSV (flushed) -> checkpoint -> restart the log with a header naming the checkpoint.
On start: load the checkpoint (or, the first time, the configured monitor, which is only read), cut the CSV back
to the rows the checkpoint has produced (a crash after the rows but before the checkpoint left rows that the
replay writes again), replay the log records after the checkpoint (feed, rows), checkpoint once, and continue. A kill
at any point therefore ends with the rows of an uninterrupted run, each scan used once.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import pathlib
from dataclasses import dataclass

import numpy as np

from .errors import DataError, ParameterError
from .monitor import MismatchMonitor
from .report import MonitorReport
from .scangate import Admission, ScanGate, Snapshot
from .scanlog import HEADER, REJECTED, SCAN, LogRecord, ScanLog, read_records

__all__ = ["StateDir", "Taken", "status", "windows_completed"]

CHECKPOINT = "checkpoint"
LOG = "scans.log"
REPORT = "report.csv"
LOCK = "lock"
# Rows end as MonitorReport.to_csv ends them (the csv module's default), so the file reads like its reports.
_EOL = b"\r\n"


def windows_completed(mon: MismatchMonitor) -> int:
    """Windows a stream has completed: they end every ``step`` scans from the ``window``-th scan on."""
    n, w, s = mon.state_.count, int(mon.window), int(mon.step)
    return 0 if n < w else (n - w) // s + 1


@dataclass(frozen=True)
class Taken:
    """What :meth:`StateDir.take` did with one snapshot: the gate's admission and the windows it completed."""

    admission: Admission
    report: MonitorReport | None = None


class StateDir:
    """The state directory of one running service (see the module docstring); open it with :meth:`open`.

    Attributes
    ----------
    monitor : MismatchMonitor
    gate : ScanGate
    rejected : int
        Rejected scans since the state directory was created.
    last_row : dict or None
        The last report row: ``end``, ``verdict``, ``s`` and ``alarm`` per part, ``baseline_index``.
    replayed : int
        Scans replayed from the log when the directory was opened.
    """

    def __init__(self, folder: pathlib.Path, monitor: MismatchMonitor, started: bool, lock_fh, max_gap: int):
        self.folder = folder
        self.monitor = monitor
        self.started = started
        self._lock_fh = lock_fh
        self.parts = tuple(monitor.detectors_)
        self.columns = MonitorReport.empty(self.parts).columns
        self.gate = ScanGate(int(monitor.n_bins_ or 0), np.asarray(monitor.centres).size, max_gap=max_gap)
        self.rejected = 0
        self.last_row: dict | None = None
        self.replayed = 0
        self.dropped_bytes = 0
        self._log: ScanLog | None = None
        self._checkpointed = self.position

    # -- opening ------------------------------------------------------------------------------------------------------

    @classmethod
    def open(cls, folder, monitor_path, *, max_gap: int = 100_000) -> StateDir:
        """Open ``folder`` (created if needed), recover from the checkpoint and the log, and lock it.

        Parameters
        ----------
        folder : path-like
            The state directory.
        monitor_path : path-like
            The saved monitor to start from when there is no checkpoint yet (never written).
        max_gap : int
            See :class:`cdmpm.liveconfig.SourceConfig`.

        Raises
        ------
        ParameterError
            Another service holds the directory, or the checkpoint would be the configured monitor's file.
        DataError
            The files do not fit together (a log that names a later checkpoint than the one present, a CSV of
            other columns).
        """
        folder = pathlib.Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        ckpt = folder / CHECKPOINT
        if _json_of(ckpt).resolve() == _json_of(pathlib.Path(monitor_path)).resolve():
            raise ParameterError(f"[monitor] path {monitor_path} is the state directory's checkpoint; the saved "
                                 f"monitor is only read, so it must be another file")
        lock_fh = _lock(folder / LOCK)
        state = None
        try:
            if _json_of(ckpt).exists():
                mon, started = MismatchMonitor.load(ckpt), True
            else:
                mon, started = MismatchMonitor.load(monitor_path), False
            state = cls(folder, mon, started, lock_fh, max_gap)
            state._recover()
        except BaseException:
            if state is not None:
                state.close(checkpoint=False)
            else:
                lock_fh.close()
            raise
        return state

    @property
    def position(self) -> int:
        """The last scan count the monitor holds (-1 before the stream starts)."""
        st = self.monitor.state_
        return st.t0 + st.count - 1 if self.started else -1

    def _recover(self) -> None:
        mon = self.monitor
        if self.started and mon.state_.count:
            st = mon.state_
            self.gate.accepted(self.position, st.y[-1], st.u[-1])
        self._open_csv(windows_completed(mon) if self.started else 0)
        log, records = ScanLog.open(self.folder / LOG, header=LogRecord(HEADER, self.position))
        self._log, self.dropped_bytes = log, log.dropped_bytes
        head = records[0]
        if head.count > self.position:
            raise DataError(f"{log.path} follows a checkpoint at scan {head.count} but {self.folder / CHECKPOINT} "
                            f"holds scans up to {self.position}: the checkpoint was replaced or removed")
        self.rejected = head.rejected
        for rec in records[1:]:
            self.rejected = max(self.rejected, rec.rejected)
            if rec.kind != SCAN or rec.count <= self.position:
                continue  # rejections, and scans the checkpoint already holds
            assert rec.y is not None and rec.u is not None
            adm = self.gate.admit(Snapshot(rec.count, rec.y, rec.u, rec.ts))
            if adm.action != "accept":
                raise DataError(f"{log.path}: logged scan {rec.count} does not follow scan {self.gate.last_count} "
                                f"({adm.reason or adm.action})")
            self._use(adm, rec.ts, checkpoint=False)
            self.replayed += 1
        # One checkpoint after the replay: the log is restarted only once every record in it has been used again.
        self.checkpoint()

    def _open_csv(self, rows: int) -> None:
        """Create the CSV, or cut it back to its header and the first ``rows`` rows (see the module docstring)."""
        path = self.folder / REPORT
        header = _csv_line(self.columns)
        if not path.exists():
            _write_synced(path, header.encode("utf-8"))
            return
        data = path.read_bytes()
        lines = data.split(_EOL)
        if lines[0] + _EOL != header.encode("utf-8"):
            raise DataError(f"{path} has other columns than this monitor's report: {lines[0][:80]!r}...")
        complete = lines[1:-1]  # the last piece has no line end: empty, or a torn row
        if len(complete) < rows:
            raise DataError(f"{path} has {len(complete)} rows but the checkpoint has produced {rows}")
        keep = sum(len(line) + len(_EOL) for line in lines[:rows + 1])
        if keep != len(data):
            with open(path, "r+b") as fh:
                fh.truncate(keep)
                fh.flush()
                os.fsync(fh.fileno())
        if rows:
            self.last_row = _row_of_csv(self.columns, complete[rows - 1].decode("utf-8"), self.parts)

    # -- scans --------------------------------------------------------------------------------------------------------

    def take(self, snap: Snapshot) -> Taken:
        """Judge one snapshot and, if accepted, log it, feed the monitor and write what it completes."""
        adm = self.gate.admit(snap)
        assert self._log is not None
        if adm.action == "reject":
            self.rejected += 1
            self._log.append(LogRecord(REJECTED, adm.count, snap.ts, self.rejected, reason=adm.reason))
            return Taken(adm)
        if adm.action == "duplicate":
            return Taken(adm)
        assert adm.y is not None and adm.u is not None
        self._log.append(LogRecord(SCAN, adm.count, snap.ts, self.rejected, adm.y, adm.u))
        return Taken(adm, self._use(adm, snap.ts))

    def _use(self, adm: Admission, ts: float, *, checkpoint: bool = True) -> MonitorReport:
        mon = self.monitor
        assert adm.y is not None and adm.u is not None
        if not self.started:
            mon.reset(t0=adm.count)
            self.started = True
        reports = []
        held_u = self.gate.last_u
        left = adm.missing
        while left:  # missing scans: NaN profiles, the set-points held (a control system holds its outputs)
            k = min(left, int(mon.window))
            assert held_u is not None
            reports.append(mon.update(np.full((k, adm.y.size), np.nan), np.repeat(held_u[None], k, axis=0)))
            left -= k
        reports.append(mon.update(adm.y, adm.u, ts=ts))
        self.gate.accepted(adm.count, adm.y, adm.u)
        rep = MonitorReport.concat(reports)
        if len(rep):
            self._append_rows(rep)
            self.last_row = _row_of_report(rep, len(rep) - 1)
            if checkpoint:
                self.checkpoint()
        return rep

    def _append_rows(self, rep: MonitorReport) -> None:
        buf = io.StringIO()
        csv.writer(buf).writerows(rep.csv_rows())
        with open(self.folder / REPORT, "ab") as fh:
            fh.write(buf.getvalue().encode("utf-8"))
            fh.flush()
            os.fsync(fh.fileno())

    def checkpoint(self) -> None:
        """Save the monitor with its stream (atomic) and restart the log after it (nothing to do if up to date)."""
        if not self.started or self.position == self._checkpointed:
            return
        self.monitor.save(self.folder / CHECKPOINT, overwrite=True)
        self._checkpointed = self.position
        assert self._log is not None
        self._log.restart(LogRecord(HEADER, self.position, rejected=self.rejected))

    def close(self, *, checkpoint: bool = True) -> None:
        """Checkpoint (unless told not to), close the log and release the lock."""
        try:
            if checkpoint:
                self.checkpoint()
        finally:
            if self._log is not None:
                self._log.close()
            self._lock_fh.close()


# -- status -----------------------------------------------------------------------------------------------------------


def status(folder) -> dict:
    """What the state directory says, without taking its lock (``cdmpm serve --status``).

    Returns
    -------
    dict
        ``running`` (a service holds the lock), ``pid``, ``checkpoint_scan`` (-1: none yet), ``logged_scans`` (in
        the log after the checkpoint), ``last_scan``, ``rejected``, ``windows`` (CSV rows) and ``verdict`` and
        ``end`` of the last row.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no state directory at {folder}")
    out: dict = {"state_dir": str(folder), "running": False, "pid": None, "checkpoint_scan": -1, "logged_scans": 0,
                 "last_scan": -1, "rejected": 0, "windows": 0, "verdict": "", "end": None}
    lock = folder / LOCK
    if lock.exists():
        with open(lock, "rb") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
                fcntl.flock(fh, fcntl.LOCK_UN)
            except BlockingIOError:
                out["running"] = True
                text = fh.read().decode("ascii", "replace").strip()
                out["pid"] = int(text) if text.isdigit() else None
    ckpt = _json_of(folder / CHECKPOINT)
    if ckpt.exists():
        try:
            st = json.loads(ckpt.read_text(encoding="utf-8"))["state"]
            out["checkpoint_scan"] = out["last_scan"] = int(st["t0"]) + int(st["count"]) - 1
        except (ValueError, KeyError, TypeError):
            pass
    if (folder / LOG).exists():
        records = read_records(folder / LOG)
        scans = [r for r in records if r.kind == SCAN and r.count > out["checkpoint_scan"]]
        out["logged_scans"] = len(scans)
        if scans:
            out["last_scan"] = scans[-1].count
        out["rejected"] = max((r.rejected for r in records), default=0)
    report = folder / REPORT
    if report.exists():
        rows = list(csv.DictReader(io.StringIO(report.read_text(encoding="utf-8"))))
        out["windows"] = len(rows)
        if rows:
            out["verdict"], out["end"] = rows[-1]["verdict"], int(rows[-1]["end"])
    return out


def status_line(folder) -> str:
    """:func:`status` as one line of ``key=value`` fields."""
    return " ".join(f"{k}={_field(v)}" for k, v in status(folder).items())


# -- helpers ----------------------------------------------------------------------------------------------------------


def _field(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    text = str(v)
    return json.dumps(text) if (not text or " " in text or "=" in text) else text


def _json_of(path: pathlib.Path) -> pathlib.Path:
    base = path.with_suffix("") if path.suffix in (".json", ".npz") else path
    return base.with_name(base.name + ".json")


def _lock(path: pathlib.Path):
    fh = open(path, "a+b")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        pid = fh.read().decode("ascii", "replace").strip()
        fh.close()
        raise ParameterError(f"{path.parent} is in use by another cdmpm serve (process {pid or 'unknown'})") from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()).encode("ascii"))
    fh.flush()
    return fh


def _write_synced(path: pathlib.Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _csv_line(values) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerow(values)
    return buf.getvalue()


def _row_of_report(rep: MonitorReport, i: int) -> dict:
    return {"end": int(rep.end[i]), "verdict": str(rep.verdict[i]),
            "s": {p: float(rep.s[p][i]) for p in rep.parts}, "alarm": {p: bool(rep.alarm[p][i]) for p in rep.parts},
            "baseline_index": float(rep.baseline_index[i])}


def _row_of_csv(columns: tuple, line: str, parts: tuple) -> dict:
    values = dict(zip(columns, next(csv.reader([line]))))
    num = lambda text: float(text) if text else float("nan")  # noqa: E731
    return {"end": int(values["end"]), "verdict": values["verdict"], "s": {p: num(values[f"s_{p}"]) for p in parts},
            "alarm": {p: values[f"alarm_{p}"] == "1" for p in parts}, "baseline_index": num(values["baseline_index"])}
