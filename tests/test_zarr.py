"""Zarr records (cdmpm.io.save_zarr / open_zarr) and their conversion from NPZ and CSV (cdmpm convert)."""

from __future__ import annotations

import json
import subprocess
import sys

import dask.array as da  # the test extra installs cdmpm[dask]: a missing package fails here, never skips
import numpy as np
import pytest
from cdmpm import cli, convert, io
from cdmpm.errors import DataError, DimensionError, ParameterError


def _record(n=1000, m=12, k=4, seed=0):
    rng = np.random.default_rng(seed)
    y = rng.normal(size=(n, m))
    u = rng.normal(size=(n, k))
    y[n // 10:n // 10 + 5] = np.nan  # missing scans
    y[:, 3] = np.nan  # a dead bin
    u[n // 5] = np.nan
    ts = 12.0 * np.arange(n) + 0.25
    centres = np.linspace(1.5, m - 1.5, k)
    valid = np.ones(m, bool)
    valid[3] = False
    return dict(y=y, u=u, ts=ts, centres=centres, bin_width=40.0, valid_bins=valid)


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def test_round_trip_is_exact_and_lazy(tmp_path):
    r = _record()
    rec = io.save_zarr(tmp_path / "r.zarr", chunk_scans=128, scan_interval=12.0, **r)
    again = io.open_zarr(tmp_path / "r.zarr")
    for name in ("y", "u", "ts"):
        arr = getattr(again, name)
        assert isinstance(arr, da.Array)
        assert arr.chunks[0][0] == 128 and all(c == (w,) for c, w in zip(arr.chunks[1:], arr.shape[1:]))
        assert _same(arr.compute(), r[name])
        # NaN rows and columns come back as the same bits (missing scans, dead bins)
        assert arr.compute().tobytes() == np.ascontiguousarray(r[name]).tobytes()
    assert np.array_equal(again.centres, r["centres"]) and again.bin_width == 40.0
    assert np.array_equal(again.valid_bins, r["valid_bins"]) and again.scan_interval == 12.0
    assert rec.n_scans == again.n_scans == 1000 and again.n_bins == 12


def test_open_reads_no_scans(tmp_path):
    """Opening and slicing read metadata only: a record whose chunks are gone opens, and fails when computed."""
    io.save_zarr(tmp_path / "r.zarr", chunk_scans=100, **_record())
    for chunk in (tmp_path / "r.zarr" / "y" / "c").rglob("*"):
        if chunk.is_file():
            chunk.write_bytes(b"not a chunk")
    rec = io.open_zarr(tmp_path / "r.zarr")
    window = rec.y[350:750]
    assert window.shape == (400, 12)
    with pytest.raises(Exception):  # noqa: B017 - whichever error the codec raises on garbage
        window.compute()


def test_appends_equal_one_write(tmp_path):
    r = _record()
    path = tmp_path / "a.zarr"
    for a, b in ((0, 333), (333, 334), (334, 1000)):  # blocks that straddle the chunks
        io.save_zarr(path, y=r["y"][a:b], u=r["u"][a:b], ts=r["ts"][a:b], centres=r["centres"], bin_width=40.0,
                     valid_bins=r["valid_bins"], append=True, chunk_scans=100)
    rec = io.open_zarr(path)
    assert rec.n_scans == 1000
    for name in ("y", "u", "ts"):
        assert _same(getattr(rec, name).compute(), r[name])
    with pytest.raises(DataError, match="centres differs"):
        io.save_zarr(path, y=r["y"][:5], u=r["u"][:5], centres=r["centres"] + 1, bin_width=40.0, append=True)
    with pytest.raises(DataError, match="bin_width differs"):
        io.save_zarr(path, y=r["y"][:5], u=r["u"][:5], centres=r["centres"], bin_width=41.0, append=True)
    with pytest.raises(DimensionError, match="6 bins but the record"):
        io.save_zarr(path, y=r["y"][:5, :6], u=r["u"][:5], centres=r["centres"], bin_width=40.0, append=True)
    assert io.open_zarr(path).n_scans == 1000  # refused appends changed nothing


def test_dask_input_is_written_block_by_block(tmp_path):
    r = _record()
    y = da.from_array(r["y"], chunks=(77, 12))
    rec = io.save_zarr(tmp_path / "d.zarr", y=y, u=r["u"], centres=r["centres"], bin_width=40.0, chunk_scans=250)
    assert _same(rec.y.compute(), r["y"])
    assert np.isnan(rec.ts.compute()).all()  # no timestamps given: unknown


def test_interrupted_append_is_not_seen_and_is_written_over(tmp_path):
    """Rows past the committed n_scans (a crash between writing scans and committing them) are never read."""
    import zarr

    r = _record()
    path = tmp_path / "c.zarr"
    io.save_zarr(path, y=r["y"][:500], u=r["u"][:500], ts=r["ts"][:500], centres=r["centres"], bin_width=40.0)
    group = zarr.open_group(str(path), mode="r+")
    for name, width in (("y", 12), ("u", 4), ("ts", None)):  # what a crash after the writes leaves
        shape = (600, width) if width else (600,)
        group[name].resize(shape)
        group[name][500:600] = 99.0
    assert io.open_zarr(path).n_scans == 500
    io.save_zarr(path, y=r["y"][500:], u=r["u"][500:], ts=r["ts"][500:], centres=r["centres"], bin_width=40.0,
                 append=True)
    rec = io.open_zarr(path)
    assert _same(rec.y.compute(), r["y"]) and _same(rec.ts.compute(), r["ts"])


def test_existing_paths_are_kept(tmp_path):
    r = _record(n=50)
    path = tmp_path / "r.zarr"
    io.save_zarr(path, **r)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        io.save_zarr(path, **r)
    r2 = _record(n=60, seed=1)
    assert io.save_zarr(path, overwrite=True, **r2).n_scans == 60
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    for kw in ({"overwrite": True}, {"append": True}):
        with pytest.raises(DataError, match="not a cdmpm Zarr record"):
            io.save_zarr(other, **r, **kw)
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(ParameterError, match="not both"):
        io.save_zarr(path, append=True, overwrite=True, **r)
    # A refused overwrite (bad scans) leaves the old record.
    bad = dict(r2, y=np.full((60, 12), np.inf))
    with pytest.raises(ParameterError, match="infinite"):
        io.save_zarr(path, overwrite=True, **bad)
    assert io.open_zarr(path).n_scans == 60


def test_open_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError):
        io.open_zarr(tmp_path / "none.zarr")
    (tmp_path / "f.zarr").write_text("x")
    with pytest.raises(DataError, match="not a cdmpm Zarr record"):
        io.open_zarr(tmp_path / "f.zarr")
    path = tmp_path / "r.zarr"
    io.save_zarr(path, **_record(n=50))
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["cdmpm_record"]["n_scans"] = 51
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="fewer scans"):
        io.open_zarr(path)
    meta["attributes"]["cdmpm_record"]["version"] = 99
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="version 99"):
        io.open_zarr(path)


def test_missing_extra_is_named(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "zarr", None)  # what an environment without the extra gives
    with pytest.raises(ImportError, match=r"cdmpm\[dask\]"):
        io.save_zarr(tmp_path / "r.zarr", **_record(n=10))


def test_import_cdmpm_does_not_import_the_extra():
    code = ("import sys, cdmpm, cdmpm.io, cdmpm.cli, cdmpm.monitor; "
            "print(sorted(m for m in ('dask', 'distributed', 'zarr', 'pyarrow') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# -- conversion -----------------------------------------------------------------------------------------------------


def test_convert_npz_in_blocks(tmp_path):
    r = _record(n=1001)
    data = io.CDData(r["y"], r["u"], 12.0, r["centres"], 40.0, r["valid_bins"])
    io.save_data(tmp_path / "d.npz", data)
    rec = convert.convert(tmp_path / "d.npz", tmp_path / "d.zarr", chunk_scans=128)
    assert _same(rec.y.compute(), r["y"]) and _same(rec.u.compute(), r["u"])
    assert np.array_equal(rec.ts.compute(), 12.0 * np.arange(1001))
    assert rec.scan_interval == 12.0 and np.array_equal(rec.valid_bins, r["valid_bins"])
    assert rec.y.chunks[0][0] == 128
    # The reader yields blocks of chunk_scans scans, never the whole array.
    _, blocks = convert._npz_source(tmp_path / "d.npz", 128)
    sizes = [y.shape[0] for y, _ in blocks]
    assert max(sizes) == 128 and sum(sizes) == 1001
    with pytest.raises(FileExistsError):
        convert.convert(tmp_path / "d.npz", tmp_path / "d.zarr")
    with pytest.raises(ParameterError, match="CSV exports"):
        convert.convert(tmp_path / "d.npz", tmp_path / "e.zarr", bin_width=3.0)


def _write_csv(path, x, *, header=None, comments=()):
    lines = [f"# {c}" for c in comments]
    if header:
        lines.append(",".join(f"{header}{j}" for j in range(x.shape[1])))
    for i, row in enumerate(x):
        lines.append(",".join("" if np.isnan(v) and (i + j) % 2 else ("nan" if np.isnan(v) else repr(float(v)))
                              for j, v in enumerate(row)))
        if i == 7:
            lines.append("")  # a blank line inside the data
    path.write_text("\n".join(lines) + "\n")


def test_convert_csv_equals_load_csv(tmp_path):
    r = _record(n=3000)
    _write_csv(tmp_path / "y.csv", r["y"], header="bin", comments=("exported by QCS", "second line"))
    _write_csv(tmp_path / "u.csv", r["u"])
    (tmp_path / "centres.txt").write_text("\n".join(repr(float(c)) for c in r["centres"]))
    mem = io.load_csv(tmp_path / "y.csv", tmp_path / "u.csv", ts=12.0, centres=r["centres"], bin_width=40.0)
    code = cli.main(["convert", str(tmp_path / "y.csv"), str(tmp_path / "y.zarr"), "--u", str(tmp_path / "u.csv"),
                     "--centres", str(tmp_path / "centres.txt"), "--bin-width", "40", "--scan-interval", "12",
                     "--chunk-scans", "500", "--quiet"])
    assert code == 0
    rec = io.open_zarr(tmp_path / "y.zarr")
    assert _same(rec.y.compute(), mem.y) and _same(rec.u.compute(), mem.u)
    assert _same(rec.y.compute(), r["y"])  # repr round-trips every float exactly
    assert np.array_equal(rec.ts.compute(), 12.0 * np.arange(3000))
    assert np.array_equal(rec.centres, r["centres"])


def test_convert_csv_errors_leave_nothing(tmp_path):
    r = _record(n=40)
    _write_csv(tmp_path / "y.csv", r["y"])
    _write_csv(tmp_path / "u.csv", r["u"][:39])
    kw = dict(u=tmp_path / "u.csv", centres=r["centres"], bin_width=40.0)
    with pytest.raises(DimensionError, match="same number of scans"):
        convert.convert(tmp_path / "y.csv", tmp_path / "o.zarr", **kw)
    assert not (tmp_path / "o.zarr").exists() and not (tmp_path / "o.zarr.partial").exists()
    text = (tmp_path / "y.csv").read_text().splitlines()
    text[5] = "1.0,abc" + ",2.0" * 10
    (tmp_path / "y.csv").write_text("\n".join(text) + "\n")
    _write_csv(tmp_path / "u.csv", r["u"])
    with pytest.raises(DataError, match="abc"):
        convert.convert(tmp_path / "y.csv", tmp_path / "o.zarr", **kw)
    assert not (tmp_path / "o.zarr").exists()
    with pytest.raises(ParameterError, match="needs u"):
        convert.convert(tmp_path / "y.csv", tmp_path / "o.zarr", centres=r["centres"], bin_width=40.0)
    (tmp_path / "centres.txt").write_text("1")
    with pytest.raises(ParameterError, match="'.txt'"):
        convert.convert(tmp_path / "centres.txt", tmp_path / "o.zarr")
    code = cli.main(["convert", str(tmp_path / "nothing.npz"), str(tmp_path / "o.zarr")])
    assert code == 2
