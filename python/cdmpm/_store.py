"""Saving a JSON document with its NPZ arrays so that a crash at any moment leaves a loadable pair.

The JSON records the SHA-256 of the NPZ it goes with. :func:`write_pair` writes both to ``*.partial`` files and
flushes them to disk, then replaces the NPZ and then the JSON. A crash before the first replacement leaves the
previous pair; between the two, the new NPZ and the previous JSON, whose hash does not match it: :func:`read_pair`
then takes the new JSON from its ``.partial`` file, which was complete before the NPZ was replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import numpy as np

from .errors import DataError

PARTIAL = ".partial"


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_write(path: pathlib.Path, write) -> None:
    with open(path, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())


def write_pair(js: pathlib.Path, nz: pathlib.Path, doc: dict, arrays: dict) -> None:
    """Write ``doc`` (plus the NPZ's hash under ``"npz_sha256"``) to ``js`` and ``arrays`` to ``nz``."""
    js_tmp, nz_tmp = js.with_name(js.name + PARTIAL), nz.with_name(nz.name + PARTIAL)
    _fsync_write(nz_tmp, lambda fh: np.savez(fh, **arrays))
    doc = {**doc, "npz_sha256": _sha256(nz_tmp)}
    text = (json.dumps(doc, indent=2) + "\n").encode("utf-8")
    _fsync_write(js_tmp, lambda fh: fh.write(text))
    os.replace(nz_tmp, nz)
    os.replace(js_tmp, js)


def read_document(js: pathlib.Path, nz: pathlib.Path) -> dict:
    """The JSON document that goes with the NPZ ``nz`` (see the module docstring); DataError if none does."""
    doc = _load_json(js)
    expected = doc.get("npz_sha256") if isinstance(doc, dict) else None
    if expected is None:  # written before hashes were recorded
        return doc
    actual = _sha256(nz)
    if actual == expected:
        return doc
    partial = js.with_name(js.name + PARTIAL)
    if partial.exists():
        try:
            newer = _load_json(partial)
        except DataError:
            newer = None
        if isinstance(newer, dict) and newer.get("npz_sha256") == actual:
            return newer  # a save was interrupted after its NPZ was in place: its JSON is complete
    raise DataError(f"{nz} does not match {js} (its SHA-256 differs from the one recorded): the files come from "
                    f"different saves")


def _load_json(path: pathlib.Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path} is not valid JSON: {exc}") from None
    except UnicodeDecodeError as exc:
        raise DataError(f"{path} is not UTF-8 text: {exc}") from None
