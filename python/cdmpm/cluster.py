"""Windows as tasks on a Dask cluster (``distributed``): what ``MismatchMonitor.score(..., client=)`` runs.

Scoring has two stages (``docs/fleet.md``): identifying the windows, each on its own scans (parallel), and the
votes, which run through the windows in time order (sequential, milliseconds). Only the first goes to the
cluster. :func:`score_windows` cuts the window ends into batches of consecutive windows; a task receives one
batch and the scans it covers, ``batch[0] - span .. batch[-1]`` (``span``: the window, or the identifier's
longer ``alignment_window``; neighbouring tasks overlap by ``span - step`` scans, so a window that straddles a
chunk boundary of the store is read whole), and identifies
its windows with the monitor's own ``_row``, exactly as the serial ``score`` does. The rows come back, are put in
time order, and the client runs the votes on them a block at a time (the votes carried from block to block), so
it holds a block of rows, not the record's: the report equals the serial one bit for bit.

A dask array (a :func:`cdmpm.io.open_zarr` record) is never computed whole: each task's graph is the slice of
its scans, read by the worker from the store. An array in memory is sent slice by slice (scattered to the
workers). At most a few tasks per worker thread are in flight at once, so the memory of the client and of each
worker is bounded by a few slices, whatever the record's length.

The monitor, its fitted identifier and its checked configuration are sent to every worker once.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from ._optional import is_dask_array, require
from ._validate import as_float_matrix
from .errors import CdmpmError, DataError, DimensionError, ParameterError
from .stream import timestamps
from .windows import window_ends

__all__ = ["connect", "map_unordered", "score_windows", "window_rows"]

#: Windows identified by one task at most: enough to amortise a task's overhead (about a millisecond against
#: some 40 ms per window) and small enough to balance the load at the end of a record.
MAX_WINDOWS_PER_TASK = 16
#: Tasks per worker thread in flight: the next task is queued before the last one finishes, and no more.
TASKS_PER_THREAD = 3
#: How far (in tasks per worker thread) the windows' tasks may run ahead of the oldest unfinished one.
AHEAD_PER_THREAD = 8


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, *, threads_per_worker: int = 1,
            memory_limit: str | float | None = "auto", timeout: float = 30.0,
            profile: bool = False) -> Iterator[Any]:
    """A ``distributed.Client`` for the block: of the scheduler at ``scheduler``, or of a local cluster.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``); its workers need cdmpm installed and the data
        stores at the same paths.
    workers : int, optional
        Worker processes of the local cluster (default: one per core). The local cluster listens on 127.0.0.1
        only (its HTTP endpoint on a free port) and is closed when the block ends.
    threads_per_worker : int
        One by default: a window's identification is single-threaded numerics with Python in between, which
        processes, not threads, run in parallel.
    memory_limit : str or float or None
        Of each local worker (distributed's ``memory_limit``).
    timeout : float
        Seconds to wait for the scheduler at ``scheduler``.
    profile : bool
        Run distributed's statistical profiler on the local workers (off by default). It samples every thread
        every 10 ms and keeps the last 1000 seconds of samples, so a worker's memory grows by tens of MB over its
        first quarter of an hour (measured: +60 MB per worker scoring a loop-year, docs/fleet.md); without it a
        worker's memory stays flat. Only the dashboard's profile page reads these samples.

    Raises
    ------
    CdmpmError
        The scheduler cannot be reached.
    """
    distributed = require("distributed", "cdmpm on a Dask cluster")
    if scheduler is not None and workers is not None:
        raise ParameterError("give a scheduler address or a number of local workers, not both")
    if scheduler is not None:
        try:
            remote = distributed.Client(scheduler, timeout=timeout)
        except OSError as exc:  # refused, unreachable, timed out
            raise CdmpmError(f"cannot reach the Dask scheduler at {scheduler!r}: {exc}") from None
        with remote as client:
            yield client
        return
    n = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"workers must be an integer >= 1, got {workers!r}")
    # The scheduler's HTTP server runs even with dashboard_address=None (on port 8787, so a second cluster fails
    # to start); a free port of 127.0.0.1 keeps it local and lets several clusters run side by side.
    # The nanny hands the client's configuration to the worker processes it starts.
    dask = require("dask", "cdmpm on a Dask cluster")
    with dask.config.set({"distributed.worker.profile.enabled": bool(profile)}), \
            distributed.LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                                     host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                     memory_limit=memory_limit) as cluster:
        with distributed.Client(cluster) as client:
            yield client


def _threads(client) -> int:
    return max(1, sum(client.nthreads().values()))


# -- the monitor's windows ------------------------------------------------------------------------------------------


def _check_lazy(mon, y, u, setup) -> None:
    """The checks of ``MismatchMonitor._arrays`` that need no data: dimensions, dtypes and widths.

    Values (infinities; NaN is a missing reading) are checked by each task on the scans it reads.
    """
    for name, x in (("y", y), ("u", u)):
        if len(x.shape) != 2:
            raise DimensionError(f"{name} must be two-dimensional (n_scans, n_channels), got shape {x.shape}")
        if x.shape[0] == 0 or x.shape[1] == 0:
            raise DimensionError(f"{name} must not be empty, got shape {x.shape}")
        dt = np.dtype(x.dtype)
        if not (np.issubdtype(dt, np.number) or dt.kind == "b") or np.issubdtype(dt, np.complexfloating):
            raise TypeError(f"{name} must hold real numbers, got dtype {dt}")
    if y.shape[0] != u.shape[0]:
        raise DimensionError(f"y and u must have the same number of scans, got {y.shape[0]} and {u.shape[0]}")
    mon._check_widths(y, u, setup, "y", "u")
    if y.shape[0] < setup.window:
        raise DataError(f"y has {y.shape[0]} scans, fewer than one window of {setup.window}")


def _end_times(ts, n: int, ends: np.ndarray) -> np.ndarray:
    """Timestamps of the windows' last scans; of a dask array only those entries are read."""
    if ts is None or not is_dask_array(ts):
        t = timestamps(ts, n)
        return t[ends - 1] if ends.size else t[:0]
    if ts.shape != (n,):
        raise DimensionError(f"ts must have one entry per scan, shape ({n},), got {ts.shape}")
    t = np.asarray(ts[ends - 1].compute(), dtype=float) if ends.size else np.zeros(0)
    return timestamps(t, t.size)


def score_windows(mon, y, u, ts, setup, client, *, progress: bool = False) -> tuple:
    """The window ends, their end timestamps and their rows of ``score(..., client=)``: an iterator that identifies
    them on the cluster and yields them in time order (:func:`window_rows`)."""
    lazy = is_dask_array(y) or is_dask_array(u)
    if lazy:
        # An array in memory beside a dask one is converted and checked whole, as without a client.
        y = y if is_dask_array(y) else as_float_matrix(y, "y", allow_nan=True)
        u = u if is_dask_array(u) else as_float_matrix(u, "u", allow_nan=True)
        _check_lazy(mon, y, u, setup)
    else:
        y, u = mon._arrays(y, u, setup, "y", "u")
    n = int(y.shape[0])
    ends = window_ends(n, setup.window, setup.step)
    ts_end = _end_times(ts, n, ends)
    return ends, ts_end, window_rows(mon, y, u, ends, mon.identifier_, setup, client, progress=progress)


def _batch_rows(job: tuple, ys, us, local_ends, start: int) -> list:
    """Worker side: the rows of the windows ending at ``start + local_ends`` from their scans ``ys``, ``us``."""
    mon, identifier, setup = job
    span = setup.span
    stop = start + ys.shape[0]
    try:
        ys = as_float_matrix(ys, "y", allow_nan=True)
        us = as_float_matrix(us, "u", allow_nan=True)
    except ParameterError as exc:
        raise ParameterError(f"{exc} (in scans {start}..{stop - 1})") from None
    return [mon._row(ys[max(e - span, 0):e], us[max(e - span, 0):e], identifier, setup) for e in local_ends]


def _batches(ends: np.ndarray, threads: int) -> list:
    """Consecutive window ends cut into about four batches per thread, at most MAX_WINDOWS_PER_TASK each."""
    per_task = int(np.clip(-(-ends.size // (4 * threads)), 1, MAX_WINDOWS_PER_TASK))
    return [ends[i:i + per_task] for i in range(0, ends.size, per_task)]


def window_rows(mon, y, u, ends: np.ndarray, identifier, setup, client, *, progress: bool = False,
                desc: str = "windows") -> Iterator[dict]:
    """The rows (``MismatchMonitor._row``) of the windows ending at ``ends``, identified as tasks on ``client``
    and yielded in the order of ``ends``.

    The tasks run a few ahead of the oldest unfinished one and no further, so the rows waiting for an earlier one
    are a few tasks' worth, and a caller that consumes them as they come holds a bounded number whatever the
    length of ``ends``.

    Parameters
    ----------
    mon : MismatchMonitor
    y, u : ndarray or dask.array.Array
        Checked arrays in memory, or dask arrays (read slice by slice on the workers).
    ends : ndarray of int
        Window ends (exclusive) in scans of ``y``.
    identifier : WindowIdentifier
        The fitted identifier every window is identified with.
    setup
        The monitor's checked configuration (``MismatchMonitor._setup()``).
    client : distributed.Client
    progress : bool
        A progress bar of the windows identified.
    desc : str
        Its label.

    Yields
    ------
    dict
        One row per window, in the order of ``ends``.
    """
    if ends.size == 0:
        return
    dask = require("dask", "score(client=)")
    span = setup.span
    batches = _batches(np.asarray(ends, dtype=np.int64), _threads(client))
    # Sent once to every worker, not once per task.
    [job] = client.scatter([(mon, identifier, setup)], broadcast=True, hash=False)

    def submit(i: int):
        e = batches[i]
        a, b = max(int(e[0]) - span, 0), int(e[-1])
        ys, us = y[a:b], u[a:b]
        local = e - a
        if is_dask_array(ys) or is_dask_array(us):
            # The task's graph reads these scans from the store on a worker; an array in memory rides along.
            ys = ys if is_dask_array(ys) else client.scatter(ys, hash=False)
            us = us if is_dask_array(us) else client.scatter(us, hash=False)
            return client.compute(dask.delayed(_batch_rows, pure=False)(job, ys, us, local, a))
        return client.submit(_batch_rows, job, client.scatter(ys, hash=False), client.scatter(us, hash=False),
                             local, a, pure=False)

    waiting: dict = {}  # finished batches after one that is still running
    nxt = 0
    bar = _bar(progress, int(ends.size), desc)
    try:
        for i, rows in _pipeline(client, submit, len(batches), max_ahead=AHEAD_PER_THREAD * _threads(client)):
            waiting[i] = rows
            if bar is not None:
                bar.update(len(rows))
            while nxt in waiting:
                yield from waiting.pop(nxt)
                nxt += 1
    finally:
        if bar is not None:
            bar.close()
        client.cancel([job])


def _pipeline(client, submit: Callable[[int], Any], n_tasks: int, *, max_ahead: int | None = None) -> Iterator[tuple]:
    """Run ``submit(0..n_tasks-1)`` with a bounded number in flight; yield ``(i, result)`` as they complete.

    ``max_ahead``: never submit task ``i`` while task ``i - max_ahead`` (or an earlier one) is still running, so
    a consumer that puts the results in order waits for at most ``max_ahead`` of them. A task's error is raised
    here (its remaining siblings are cancelled).
    """
    distributed = require("distributed", "cdmpm on a Dask cluster")
    limit = TASKS_PER_THREAD * _threads(client)
    ahead = n_tasks if max_ahead is None else max(int(max_ahead), limit)
    index: dict = {}
    done = distributed.as_completed()
    nxt = 0

    def fill() -> None:
        nonlocal nxt
        while nxt < n_tasks and len(index) < limit and nxt < min(index.values(), default=nxt) + ahead:
            fut = submit(nxt)
            index[fut] = nxt
            done.add(fut)
            nxt += 1

    try:
        fill()
        for fut in done:
            i = index.pop(fut)
            result = fut.result()
            fut.release()
            fill()
            yield i, result
    finally:
        if index:
            client.cancel(list(index))


def _bar(show: bool, total: int, desc: str):
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="window", leave=False)


# -- studies --------------------------------------------------------------------------------------------------------


def map_unordered(client, fn: Callable, items: Sequence | Iterable) -> Iterator[tuple]:
    """``fn(item)`` for every item as tasks on ``client``, a few per worker thread in flight at a time.

    Parameters
    ----------
    client : distributed.Client
    fn : callable
        A function the workers can import (a module-level function of cdmpm or of the caller's module).
    items : sequence
        Its arguments, one task each (small: seeds, names).

    Yields
    ------
    (int, object)
        The item's index and ``fn(item)``, in the order the tasks finish. A task's error is raised here.
    """
    items = list(items)

    def submit(i: int):
        return client.submit(fn, items[i], pure=False)

    yield from _pipeline(client, submit, len(items))
