"""A fleet of loops scored on a Dask cluster (``cdmpm fleet FLEET.toml``).

A fleet file (TOML) lists the loops of a mill: for each, a saved monitor (:meth:`cdmpm.MismatchMonitor.save`)
and the record it scores (a Zarr record, :func:`cdmpm.io.open_zarr`, or an NPZ data file)::

    [fleet]
    name = "PM3"                           # optional

    [[loop]]
    name = "pm3-weight"                    # letters, digits, '-', '_', '.': it names the loop's output files
    monitor = "monitors/pm3_weight.json"   # relative paths are relative to the fleet file's folder
    data = "records/pm3_weight.zarr"
    t0 = 0                                 # optional: sample index of the record's first scan

:func:`run_fleet` scores the loops one after the other, each with its windows as tasks on the cluster
(:mod:`cdmpm.cluster`), so the cluster is kept busy by one loop's windows at a time. A loop that fails (its
monitor or data cannot be read, a chunk of its store is corrupt) is recorded with its error and the others go
on. :func:`write_outputs` writes one report per loop and the fleet summary (first alarm per part and loop, the
verdict timelines) as CSV and JSON.
"""

from __future__ import annotations

import csv
import json
import pathlib
import re
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ._validate import refuse_overwrite
from .errors import DataError, ParameterError
from .report import PARTS, MonitorReport

__all__ = ["Fleet", "FleetLoop", "LoopResult", "output_paths", "read_fleet", "run_fleet", "write_outputs"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_LOOP_KEYS = {"name": str, "monitor": str, "data": str, "t0": int, "description": str}
_REQUIRED = ("name", "monitor", "data")
SUMMARY_JSON, SUMMARY_CSV, TIMELINE_CSV = "fleet_summary.json", "fleet_summary.csv", "fleet_timeline.csv"


@dataclass(frozen=True)
class FleetLoop:
    """One loop of a fleet: its name, saved monitor and record (absolute paths)."""

    name: str
    monitor: pathlib.Path
    data: pathlib.Path
    t0: int = 0
    description: str = ""


@dataclass(frozen=True)
class Fleet:
    """The loops of a fleet file, in its order."""

    name: str
    loops: tuple
    source: pathlib.Path | None = None


@dataclass
class LoopResult:
    """What scoring one loop gave: its report, or the error that stopped it.

    Attributes
    ----------
    loop : FleetLoop
    status : {"ok", "failed"}
    report : MonitorReport or None
    error : str or None
        ``"<ExceptionType>: <message>"`` of a failed loop.
    n_scans : int or None
    seconds : float
    """

    loop: FleetLoop
    status: str
    report: MonitorReport | None = None
    error: str | None = None
    n_scans: int | None = None
    seconds: float = 0.0


def read_fleet(path) -> Fleet:
    """Read and check a fleet file (module docstring).

    Parameters
    ----------
    path : path
        The TOML file; relative paths in it are taken from its folder.

    Returns
    -------
    Fleet

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    DataError
        Not valid TOML.
    ParameterError
        A key is unknown, missing or of the wrong type, or a loop's name is unsafe or used twice; the message names
        the file, the loop and the key.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no fleet file at {path}")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path} is not valid TOML: {exc}") from None
    return fleet_from_dict(doc, base=path.parent, source=path)


def fleet_from_dict(doc: dict, *, base=".", source=None) -> Fleet:
    """A :class:`Fleet` from a parsed fleet file (relative paths are taken from ``base``)."""
    where = str(source) if source is not None else "fleet"
    unknown = sorted(set(doc) - {"fleet", "loop"})
    if unknown:
        raise ParameterError(f"{where}: unknown top-level key(s) {unknown}; a fleet file has [fleet] and [[loop]]")
    head = doc.get("fleet", {})
    if not isinstance(head, dict):
        raise ParameterError(f"{where}: 'fleet' must be a table ([fleet])")
    bad = sorted(set(head) - {"name"})
    if bad:
        raise ParameterError(f"{where}: unknown key(s) {bad} in [fleet]; it takes 'name'")
    name = head.get("name", pathlib.Path(where).stem)
    if not isinstance(name, str):
        raise ParameterError(f"{where}: fleet.name must be a string, got {name!r}")
    loops = doc.get("loop")
    if not isinstance(loops, list) or not loops or not all(isinstance(x, dict) for x in loops):
        raise ParameterError(f"{where}: needs at least one loop, as [[loop]] tables with name, monitor, data")
    base = pathlib.Path(base)
    out, seen = [], set()
    for i, entry in enumerate(loops):
        label = f"{where}: loop[{i}]" + (f" ({entry['name']})" if isinstance(entry.get("name"), str) else "")
        extra = sorted(set(entry) - set(_LOOP_KEYS))
        if extra:
            raise ParameterError(f"{label}: unknown key(s) {extra}; a loop takes {sorted(_LOOP_KEYS)}")
        for key in _REQUIRED:
            if key not in entry:
                raise ParameterError(f"{label}: missing key {key!r}")
        for key, kind in _LOOP_KEYS.items():
            if key in entry and (not isinstance(entry[key], kind) or isinstance(entry[key], bool)):
                raise ParameterError(f"{label}: {key} must be a {kind.__name__}, got {entry[key]!r}")
        if not _NAME.match(entry["name"]):
            raise ParameterError(f"{label}: name must be letters, digits, '-', '_' or '.' (it names the loop's "
                                 f"files), got {entry['name']!r}")
        if entry["name"] == "fleet":  # fleet_summary.json is the fleet's own file
            raise ParameterError(f"{label}: the name 'fleet' is reserved for the fleet summary's files")
        if entry["name"] in seen:
            raise ParameterError(f"{label}: name {entry['name']!r} is used by an earlier loop")
        seen.add(entry["name"])
        t0 = entry.get("t0", 0)
        if t0 < 0:
            raise ParameterError(f"{label}: t0 must be >= 0, got {t0}")
        out.append(FleetLoop(name=entry["name"], monitor=base / entry["monitor"], data=base / entry["data"],
                             t0=t0, description=entry.get("description", "")))
    return Fleet(name=name, loops=tuple(out), source=None if source is None else pathlib.Path(source))


# -- scoring --------------------------------------------------------------------------------------------------------


def _record(path: pathlib.Path) -> tuple:
    """``(y, u, ts)`` of a loop's data: lazy dask arrays of a Zarr record, or the arrays of an NPZ data file."""
    if path.suffix.lower() == ".npz":
        from .io import load_data

        data = load_data(path)
        return data.y, data.u, np.arange(data.y.shape[0]) * data.ts
    from .zarr_record import open_zarr

    rec = open_zarr(path)
    return rec.y, rec.u, rec.ts


def run_fleet(fleet: Fleet, client, *, progress: bool = False,
              on_loop: Callable[[int, LoopResult], None] | None = None) -> list:
    """Score every loop of ``fleet`` with its windows as tasks on ``client``.

    Parameters
    ----------
    fleet : Fleet
    client : distributed.Client
    progress : bool
        A progress bar of each loop's windows.
    on_loop : callable, optional
        ``on_loop(i, result)`` as each loop finishes (to write its report and say so).

    Returns
    -------
    list of LoopResult
        In the fleet's order; a loop that failed has ``status == "failed"`` and its error, the others their
        report (equal to the serial ``score`` of their record).
    """
    from .monitor import MismatchMonitor

    results = []
    for i, loop in enumerate(fleet.loops):
        t = time.perf_counter()
        try:
            mon = MismatchMonitor.load(loop.monitor)
            y, u, ts = _record(loop.data)
            rep = mon.score(y, u, ts=ts, t0=loop.t0, client=client, progress=progress)
            res = LoopResult(loop, "ok", report=rep, n_scans=int(y.shape[0]), seconds=time.perf_counter() - t)
        # Any error of one loop (unreadable files, a corrupt chunk raised on a worker, whatever codec or OS error it
        # is) is that loop's result, so that the other loops are scored; interrupts are not caught.
        except Exception as exc:
            res = LoopResult(loop, "failed", error=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - t)
        results.append(res)
        if on_loop is not None:
            on_loop(i, res)
    return results


# -- outputs --------------------------------------------------------------------------------------------------------


def output_paths(fleet: Fleet, out) -> dict:
    """Every file a run writes in ``out``: per loop its report CSV and summary JSON, then the fleet summaries."""
    out = pathlib.Path(out)
    paths: dict[str, tuple] = {loop.name: _loop_paths(loop, out) for loop in fleet.loops}
    paths["fleet"] = (out / SUMMARY_JSON, out / SUMMARY_CSV, out / TIMELINE_CSV)
    return paths


def _loop_paths(loop: FleetLoop, out: pathlib.Path) -> tuple:
    return out / f"{loop.name}_report.csv", out / f"{loop.name}_summary.json"


def check_outputs(fleet: Fleet, out, overwrite: bool) -> None:
    """Refuse to start if any output exists (unless ``overwrite``): nothing is written over unasked."""
    existing = [str(p) for ps in output_paths(fleet, out).values() for p in ps if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(existing)} exist(s); pass --overwrite to replace them")


def write_loop(result: LoopResult, out, *, overwrite: bool) -> None:
    """A finished loop's report and summary (a failed loop's stale files from an earlier run are removed)."""
    csv_path, json_path = _loop_paths(result.loop, pathlib.Path(out))
    if result.report is None:
        if overwrite:
            for p in (csv_path, json_path):
                p.unlink(missing_ok=True)
        return
    result.report.to_csv(csv_path, overwrite=overwrite)
    refuse_overwrite(json_path, overwrite, flag="--overwrite")
    doc = {"loop": result.loop.name, "n_scans": result.n_scans, **_jsonable(result.report.summary())}
    json_path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def _parts(results) -> list:
    seen = [p for r in results if r.report is not None for p in r.report.parts]
    return [p for p in PARTS if p in seen or not seen] + sorted(set(seen) - set(PARTS))


def _first_alarm_ts(rep: MonitorReport, end) -> float | None:
    if end is None:
        return None
    t = float(rep.ts[int(np.flatnonzero(rep.end == end)[0])])
    return None if np.isnan(t) else t


def fleet_summary(fleet: Fleet, results) -> dict:
    """The fleet summary (JSON-ready): per loop its status, first alarm per part and verdict timeline."""
    loops = []
    for r in results:
        entry: dict = {"name": r.loop.name, "status": r.status, "monitor": str(r.loop.monitor),
                       "data": str(r.loop.data), "seconds": round(r.seconds, 3)}
        if r.report is None:
            entry["error"] = r.error
        else:
            s = r.report.summary()
            entry.update(n_scans=r.n_scans, windows=s["windows"], first_alarm=s["first_alarm"],
                         first_alarm_ts={p: _first_alarm_ts(r.report, e) for p, e in s["first_alarm"].items()},
                         last_verdict=str(r.report.verdict[-1]) if len(r.report) else None,
                         verdict_counts=s["verdict_counts"], verdict_timeline=s["verdict_timeline"])
        loops.append(entry)
    return {"fleet": fleet.name, "loops_ok": sum(r.status == "ok" for r in results),
            "loops_failed": sum(r.status != "ok" for r in results), "loops": loops}


def write_outputs(fleet: Fleet, results, out, *, overwrite: bool = False) -> dict:
    """Write the fleet summary as JSON, a CSV of one row per loop and a CSV of the verdict timelines."""
    json_path, csv_path, timeline_path = output_paths(fleet, out)["fleet"]
    summary = fleet_summary(fleet, results)
    for p in (json_path, csv_path, timeline_path):
        refuse_overwrite(p, overwrite, flag="--overwrite")
    json_path.write_text(json.dumps(_jsonable(summary), indent=2) + "\n", encoding="utf-8")
    parts = _parts(results)
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["loop", "status", "n_scans", "windows", *(f"first_alarm_{p}" for p in parts),
                    *(f"first_alarm_ts_{p}" for p in parts), "last_verdict", "error"])
        for entry in summary["loops"]:
            fa, fts = entry.get("first_alarm", {}), entry.get("first_alarm_ts", {})
            w.writerow([entry["name"], entry["status"], entry.get("n_scans", ""), entry.get("windows", ""),
                        *(_cell(fa.get(p)) for p in parts), *(_cell(fts.get(p)) for p in parts),
                        entry.get("last_verdict") or "", entry.get("error") or ""])
    with open(timeline_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["loop", "from_end", "to_end", "windows", "verdict"])
        for entry in summary["loops"]:
            for run in entry.get("verdict_timeline", []):
                w.writerow([entry["name"], run["from_end"], run["to_end"], run["windows"], run["verdict"]])
    return summary


def _cell(v) -> str:
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)


def _jsonable(obj):
    """NaN and infinities as null (strict JSON), NumPy scalars as Python numbers."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def say_loop(i: int, n: int, result: LoopResult, stream=None) -> None:
    """One progress line per finished loop (on ``stream``, default standard error)."""
    stream = sys.stderr if stream is None else stream
    if result.report is None:
        print(f"[{i + 1}/{n}] {result.loop.name}: FAILED ({result.error})", file=stream, flush=True)
        return
    first = ", ".join(f"{p} {'-' if e is None else e}" for p, e in result.report.summary()["first_alarm"].items())
    print(f"[{i + 1}/{n}] {result.loop.name}: {len(result.report)} windows of {result.n_scans} scans in "
          f"{result.seconds:.1f} s; first alarms {first}", file=stream, flush=True)
