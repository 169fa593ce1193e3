"""Keep BLAS single-threaded inside cdmpm's numerics.

cdmpm's dense algebra works on small matrices (tens to a few hundred rows), where a multi-threaded BLAS only
spins: on a loaded 2-core machine OpenBLAS's threads made the marginal-likelihood tuning 25x slower (228 ms
against 9 ms). The limit applies only while a decorated function runs and is restored afterwards.
"""

from __future__ import annotations

import functools

from threadpoolctl import ThreadpoolController

_controller = ThreadpoolController()  # inspecting the loaded libraries once; limit() is then ~10 us


def single_threaded_blas(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with blas_limited():
            return fn(*args, **kwargs)

    return wrapper


def blas_limited():
    """Context manager: one BLAS thread inside the block."""
    return _controller.limit(limits=1, user_api="blas")
