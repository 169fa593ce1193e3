"""Windows on every core: an ordered map over threads, for batch work whose items are independent.

The Rust core releases the GIL, and so do most of NumPy's and LAPACK's calls, so threads share one process's
memory and imports and start in microseconds (processes would copy the record and re-import cdmpm). Results
come back in input order and each item is computed by exactly the code a serial run uses, so a report is the
same bit for bit whatever the number of workers. BLAS is held at one thread for the whole map: a
multi-threaded BLAS inside several workers would only oversubscribe the cores, and its reductions could
depend on the thread count.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from ._threads import blas_limited
from .errors import ParameterError

T = TypeVar("T")
R = TypeVar("R")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells it)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not on Linux
        return max(os.cpu_count() or 1, 1)


def effective_n_jobs(n_jobs: int | None) -> int:
    """Workers for ``n_jobs`` in scikit-learn's convention, except that None means all cores.

    ``None`` or ``-1``: every available core; ``-2``: all but one; a positive ``k``: ``k`` workers. 0 and
    anything that is not an integer raise :class:`cdmpm.errors.ParameterError`.
    """
    if n_jobs is None:
        return available_cores()
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, numbers.Integral):
        raise ParameterError(f"n_jobs must be an integer or None, got {n_jobs!r}")
    n_jobs = int(n_jobs)
    if n_jobs == 0:
        raise ParameterError("n_jobs must be a positive worker count, or negative to count back from all cores "
                             "(-1: all); got 0")
    if n_jobs < 0:
        return max(available_cores() + 1 + n_jobs, 1)
    return n_jobs


def map_ordered(fn: Callable[[T], R], items: Sequence[T], n_jobs: int | None,
                progress: Callable[[Iterable[R]], Iterable[R]] | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on ``effective_n_jobs(n_jobs)`` threads, in input order.

    ``progress`` wraps the stream of results (for example a tqdm bar). An exception in any item is raised
    here, after the workers stop.
    """
    workers = min(effective_n_jobs(n_jobs), max(len(items), 1))
    wrap = progress if progress is not None else (lambda it: it)
    if workers == 1:
        return list(wrap(fn(x) for x in items))
    with blas_limited(), ThreadPoolExecutor(max_workers=workers, thread_name_prefix="cdmpm") as pool:
        return list(wrap(pool.map(fn, items)))
