"""The optional ``dask`` extra (Dask, distributed, Zarr, pyarrow), imported only where it is used.

``import cdmpm`` never imports these: the in-memory monitor works without the extra, and a missing package is
reported by the feature that needs it, with the command that installs it.
"""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRA_HINT = "pip install 'cdmpm[dask]'"


def require(module: str, feature: str) -> ModuleType:
    """Import ``module`` (e.g. ``"zarr"``) or raise ImportError naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{feature} needs the optional package {module.split('.')[0]!r} ({exc}); install "
                          f"cdmpm's dask extra: {EXTRA_HINT}") from exc


def is_dask_array(x) -> bool:
    """True for a dask array, without importing dask when it was never imported (then ``x`` cannot be one)."""
    import sys

    da = sys.modules.get("dask.array")
    return da is not None and isinstance(x, da.Array)
