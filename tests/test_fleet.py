"""Scoring on a Dask cluster: score(client=) equals the serial score bit for bit; the fleet command; studies.

The cluster is a distributed.LocalCluster of two worker processes started here, listening on 127.0.0.1 only, and
closed at the end of the module; the records are short (tens of windows) to keep the run within its budget.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import cdmpm
import dask
import dask.array as da
import numpy as np
import pytest
from cdmpm import cli, cluster, fleet, io, scenarios
from cdmpm.errors import DataError, DimensionError, ParameterError
from cdmpm.study import run_study


@pytest.fixture(scope="module")
def example2():
    """Example 2 (seed 0) and a monitor trained on its training interval."""
    scen = scenarios.paper_example_2()
    sim = scen.run(0)
    proc = scen.process
    a, b = scen.training
    mon = cdmpm.MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    mon.fit(sim.y[a:b], sim.u[a:b])
    return mon, sim, b


@pytest.fixture(scope="module")
def client():
    with cluster.connect(workers=2, memory_limit="2GiB") as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def _assert_same_report(a, b):
    assert len(a) == len(b) and a.parts == b.parts and a.window == b.window
    for name in a.columns:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
        if x.dtype.kind == "f":  # bit for bit, NaN included
            assert x.tobytes() == y.tobytes(), name
    for part in a.parts:
        assert a.features[part].tobytes() == b.features[part].tobytes(), part
    assert a.calibration == b.calibration


def test_cluster_is_local_and_its_workers_import_this_cdmpm(client):
    here = pathlib.Path(cdmpm.__file__).resolve()
    seen = client.run(lambda: str(pathlib.Path(__import__("cdmpm").__file__).resolve()))
    assert len(seen) == 2 and set(seen.values()) == {str(here)}
    assert all(addr.startswith("tcp://127.0.0.1:") for addr in seen)
    assert client.scheduler.address.startswith("tcp://127.0.0.1:") and client.dashboard_link.startswith(
        "http://127.0.0.1:")
    env = client.run(lambda: os.environ.get("PYTHONPATH"))
    assert set(env.values()) == {os.environ.get("PYTHONPATH")}
    # No statistical profiler on the workers: its samples of the last 1000 s made a worker's memory grow with the
    # length of the record (docs/fleet.md).
    profiling = client.run(lambda: __import__("dask").config.get("distributed.worker.profile.enabled"))
    assert set(profiling.values()) == {False}


def test_score_on_the_cluster_equals_the_serial_score_on_example_2(example2, client):
    mon, sim, b = example2
    serial = mon.score(sim.y[b:], sim.u[b:], t0=b)
    on_cluster = mon.score(sim.y[b:], sim.u[b:], t0=b, client=client)
    assert len(serial) > 70
    _assert_same_report(serial, on_cluster)
    assert np.any(serial.alarm_spatial)  # Example 2's mismatch is seen: the rows are not trivially equal


def test_a_longer_alignment_span_on_the_cluster_equals_the_serial_score(example2, client, monkeypatch):
    # Tasks of two windows each: every task must read the 800 scans before its first window's end, not 400.
    _, sim, b = example2
    proc = scenarios.paper_example_2().process
    mon = cdmpm.MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                                identifier=cdmpm.WindowIdentifier(alignment_window=800),
                                features={"alignment": cdmpm.AlignmentFeatures()})
    mon.fit(sim.y[b - 2400:b], sim.u[b - 2400:b])
    monkeypatch.setattr(cluster, "MAX_WINDOWS_PER_TASK", 2)
    y, u = sim.y[b:b + 1400], sim.u[b:b + 1400]
    serial = mon.score(y, u, t0=b)
    assert np.isnan(serial.delta0[:4]).all() and np.isfinite(serial.delta0[4:]).all()
    _assert_same_report(serial, mon.score(y, u, t0=b, client=client))


def test_report_built_in_blocks_as_rows_arrive_equals_the_serial_score(example2, client, monkeypatch):
    from cdmpm import monitor

    mon, sim, b = example2
    serial = mon.score(sim.y[b:b + 2400], sim.u[b:b + 2400], t0=b)
    monkeypatch.setattr(monitor, "_REPORT_BLOCK", 4)  # blocks of 4 windows, votes carried over
    monkeypatch.setattr(cluster, "AHEAD_PER_THREAD", 1)
    _assert_same_report(serial, mon.score(sim.y[b:b + 2400], sim.u[b:b + 2400], t0=b, client=client))


def test_tasks_never_run_further_ahead_of_the_oldest_than_allowed(client):
    # The client holds the rows that finished after a task still running: at most max_ahead tasks' worth.
    def submit(i):
        return client.submit(time.sleep, 0.6 if i == 0 else 0.01, pure=False)

    waiting, nxt, most = set(), 0, 0
    for i, _ in cluster._pipeline(client, submit, 40, max_ahead=8):
        waiting.add(i)
        while nxt in waiting:
            waiting.remove(nxt)
            nxt += 1
        most = max(most, len(waiting))
    assert nxt == 40 and 3 <= most <= 8


def _short_record(sim, b, n=1500):
    y, u = sim.y[b:b + n].copy(), sim.u[b:b + n].copy()
    y[660:672] = np.nan  # missing scans across the chunk boundary at 666
    y[n // 2] = np.nan
    y[:, 7] = np.nan  # a dead bin
    ts = 1.7e9 + 12.0 * np.arange(n)
    return y, u, ts


def test_zarr_record_on_the_cluster_equals_the_serial_score(example2, client, tmp_path):
    mon, sim, b = example2
    y, u, ts = _short_record(sim, b)
    serial = mon.score(y, u, t0=b, ts=ts)
    # 333 scans per chunk: windows of 400 every 100 straddle one or two chunk boundaries.
    rec = io.save_zarr(tmp_path / "r.zarr", y=y, u=u, ts=ts, centres=mon.centres, bin_width=mon.bin_width,
                       chunk_scans=333)
    _assert_same_report(serial, mon.score(rec.y, rec.u, ts=rec.ts, t0=b, client=client))
    _assert_same_report(serial, mon.score(y, u, ts=ts, t0=b, client=client))
    # A dask array of any chunking, and a mix of dask and memory
    _assert_same_report(serial, mon.score(da.from_array(y, chunks=(250, 111)), u, ts=ts, t0=b, client=client))
    assert serial.ts[0] == ts[mon.window - 1] and serial.end[0] == b + mon.window


def test_tasks_read_only_their_own_scans(example2, client, tmp_path):
    """Each chunk of a dask record is loaded by the tasks whose scans overlap it, on the workers, never on the
    client, and never the whole record at once."""
    mon, sim, b = example2
    y, u, _ = _short_record(sim, b, n=1900)
    np.save(tmp_path / "y.npy", y)
    log = tmp_path / "loads.txt"
    size = 200
    bounds = [(a, min(a + size, y.shape[0])) for a in range(0, y.shape[0], size)]

    def load(path, a, b_, log_path):  # runs on a worker
        with open(log_path, "a") as fh:
            fh.write(f"{os.getpid()} {a} {b_}\n")
        return np.load(path, mmap_mode="r")[a:b_].copy()

    parts = [da.from_delayed(dask.delayed(load, pure=True)(str(tmp_path / "y.npy"), a, b_, str(log)),
                             shape=(b_ - a, y.shape[1]), dtype=float) for a, b_ in bounds]
    lazy = da.concatenate(parts)
    serial = mon.score(y, u)
    _assert_same_report(serial, mon.score(lazy, u, client=client))
    loads = [tuple(int(v) for v in line.split()) for line in log.read_text().splitlines()]
    assert os.getpid() not in {pid for pid, _, _ in loads}
    batches = cluster._batches(np.asarray(serial.end), 2)
    W = mon.window
    needed = {(a, b_): sum(1 for e in batches if a < int(e[-1]) and b_ > int(e[0]) - W) for a, b_ in bounds}
    counts: dict = {}
    for _, a, b_ in loads:
        counts[(a, b_)] = counts.get((a, b_), 0) + 1
    for chunk, n in counts.items():
        assert 1 <= n <= needed[chunk], (chunk, n, needed[chunk])
    assert max(needed.values()) < len(batches)  # no task needs every chunk


def test_lazy_checks_read_nothing_and_values_are_checked_per_task(example2, client, tmp_path):
    mon, sim, b = example2
    y, u, ts = _short_record(sim, b, n=900)
    rec = io.save_zarr(tmp_path / "r.zarr", y=y[:, :100], u=u, centres=mon.centres, bin_width=mon.bin_width)
    store = tmp_path / "r.zarr"
    chunks = [p for p in store.rglob("*") if p.is_file() and "c" in p.relative_to(store).parts]
    assert {c.relative_to(store).parts[0] for c in chunks} == {"y", "u"}  # ts is all NaN, the fill: no chunk
    for chunk in chunks:  # garbage: reading any scan would fail with a codec error
        chunk.write_bytes(b"garbage")
    with pytest.raises(DimensionError, match="100 bins but the monitor was fitted on 222"):
        mon.score(rec.y, rec.u, client=client)
    with pytest.raises(DataError, match="fewer than one window"):
        mon.score(da.from_array(y[:399]), u[:399], client=client)
    rec = io.save_zarr(tmp_path / "ok.zarr", y=y, u=u, centres=mon.centres, bin_width=mon.bin_width)
    bad = da.where(da.arange(900)[:, None] == 555, np.inf, rec.y)  # an infinite reading at scan 555
    with pytest.raises(ParameterError, match=r"infinite values \(in scans \d+\.\.\d+\)"):
        mon.score(bad, rec.u, client=client)
    with pytest.raises(DimensionError, match="ts must have one entry per scan"):
        mon.score(rec.y, rec.u, ts=rec.ts[:10], client=client)


# -- the fleet ------------------------------------------------------------------------------------------------------


def _fleet_files(tmp_path, example2) -> pathlib.Path:
    mon, sim, b = example2
    (tmp_path / "monitors").mkdir()
    mon.save(tmp_path / "monitors" / "pm1")
    for i, name in enumerate(("pm1-weight", "pm1-moisture")):
        a = b + 1000 * i
        io.save_zarr(tmp_path / f"{name}.zarr", y=sim.y[a:a + 1500], u=sim.u[a:a + 1500],
                     ts=12.0 * np.arange(1500), centres=mon.centres, bin_width=mon.bin_width, chunk_scans=500)
    # A loop's data may also be an NPZ data file (scan interval 12 s: the same timestamps).
    io.save_data(tmp_path / "pm2-weight.npz", io.CDData(sim.y[b + 2000:b + 3500], sim.u[b + 2000:b + 3500], 12.0,
                                                        mon.centres, mon.bin_width, np.ones(sim.y.shape[1], bool)))
    # pm1-moisture's store is corrupt: a chunk of y holds garbage (a disk error, a truncated copy).
    chunk = sorted(p for p in (tmp_path / "pm1-moisture.zarr" / "y" / "c").rglob("*") if p.is_file())[1]
    chunk.write_bytes(b"\x00garbage" * 10)
    lines = ['[fleet]', 'name = "mill"']
    for name, data in (("pm1-weight", "pm1-weight.zarr"), ("pm1-moisture", "pm1-moisture.zarr"),
                       ("pm2-weight", "pm2-weight.npz")):
        lines += ["", "[[loop]]", f'name = "{name}"', 'monitor = "monitors/pm1.json"', f'data = "{data}"']
    path = tmp_path / "fleet.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fleet_of_three_loops_with_a_corrupt_store(example2, client, tmp_path, capsys):
    mon, sim, b = example2
    toml = _fleet_files(tmp_path, example2)
    out = tmp_path / "out"
    args = ["fleet", str(toml), "--scheduler", client.scheduler.address, "--out", str(out)]
    assert cli.main(args) == 1  # a loop failed
    err = capsys.readouterr().err
    assert "pm1-moisture: FAILED" in err and "[3/3] pm2-weight" in err
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["fleet_summary.csv", "fleet_summary.json", "fleet_timeline.csv", "pm1-weight_report.csv",
         "pm1-weight_summary.json", "pm2-weight_report.csv", "pm2-weight_summary.json"])
    summary = json.loads((out / "fleet_summary.json").read_text())
    assert summary["loops_ok"] == 2 and summary["loops_failed"] == 1
    status = {entry["name"]: entry for entry in summary["loops"]}
    assert status["pm1-moisture"]["status"] == "failed" and status["pm1-moisture"]["error"]
    for i, name in ((0, "pm1-weight"), (2, "pm2-weight")):
        a = b + 1000 * i
        serial = mon.score(sim.y[a:a + 1500], sim.u[a:a + 1500], ts=12.0 * np.arange(1500))
        entry = status[name]
        assert entry["status"] == "ok" and entry["windows"] == len(serial)
        assert entry["first_alarm"] == serial.summary()["first_alarm"]
        assert entry["verdict_timeline"] == serial.verdict_timeline()
        rows = (out / f"{name}_report.csv").read_text().splitlines()
        assert len(rows) == len(serial) + 1
    csv_rows = (out / "fleet_summary.csv").read_text().splitlines()
    assert csv_rows[0].startswith("loop,status,n_scans,windows,first_alarm_temporal")
    assert csv_rows[2].startswith("pm1-moisture,failed,")
    timeline = (out / "fleet_timeline.csv").read_text().splitlines()
    assert timeline[0] == "loop,from_end,to_end,windows,verdict" and len(timeline) > 2
    # A second run does not write over the outputs unless asked.
    assert cli.main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main([*args, "--overwrite", "--quiet"]) == 1


def test_fleet_file_errors_name_the_key(tmp_path):
    ok = {"name": "a", "monitor": "m.json", "data": "d.zarr"}
    cases = [
        ({}, "at least one loop"),
        ({"loop": [ok], "loops": []}, r"unknown top-level key\(s\) \['loops'\]"),
        ({"loop": [{"name": "a", "monitor": "m.json"}]}, r"loop\[0\] \(a\): missing key 'data'"),
        ({"loop": [dict(ok, montor="x")]}, r"unknown key\(s\) \['montor'\]"),
        ({"loop": [dict(ok, t0="5")]}, "t0 must be a int"),
        ({"loop": [dict(ok, t0=-1)]}, "t0 must be >= 0"),
        ({"loop": [ok, ok]}, "used by an earlier loop"),
        ({"loop": [dict(ok, name="a/b")]}, "name must be letters"),
        ({"loop": [dict(ok, name="fleet")]}, "reserved"),
        ({"fleet": {"nmae": "x"}, "loop": [ok]}, r"unknown key\(s\) \['nmae'\] in \[fleet\]"),
    ]
    for doc, message in cases:
        with pytest.raises(ParameterError, match=message):
            fleet.fleet_from_dict(doc, source="f.toml")
    (tmp_path / "bad.toml").write_text("[[loop]\nname = 1\n")
    with pytest.raises(DataError, match="not valid TOML"):
        fleet.read_fleet(tmp_path / "bad.toml")
    flt = fleet.fleet_from_dict({"loop": [ok]}, base=tmp_path)
    assert flt.loops[0].monitor == tmp_path / "m.json" and flt.loops[0].t0 == 0
    assert cli.main(["fleet", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2


# -- studies --------------------------------------------------------------------------------------------------------


def test_study_on_the_cluster_equals_the_serial_study(client, tmp_path):
    out = tmp_path / "study.json"
    assert cli.main(["study", "--scenarios", "no_change", "--seeds", "0", "1", "--scheduler",
                     client.scheduler.address, "--json", str(out), "--quiet"]) == 0
    on_cluster = json.loads(out.read_text())["results"]
    assert [r["seed"] for r in on_cluster] == [0, 1]
    serial = json.loads(json.dumps(run_study(["no_change"], [1])))
    assert on_cluster[1] == serial[0]


@pytest.mark.slow
def test_grid_on_the_cluster_equals_the_serial_grid(client, tmp_path):
    from cdmpm import grid

    serial = grid.run_grid(["reference"], ["no_change"], [0], cache_dir=tmp_path / "a")
    on_cluster = grid.run_grid(["reference"], ["no_change"], [0], cache_dir=tmp_path / "b", client=client)
    assert json.dumps(serial) == json.dumps(on_cluster)


def test_connect_refuses_both_and_bad_counts(capsys):
    with pytest.raises(ParameterError, match="not both"):
        with cluster.connect("tcp://127.0.0.1:1", 2):
            pass
    with pytest.raises(ParameterError, match="integer >= 1"):
        with cluster.connect(workers=0):
            pass
    with pytest.raises(cdmpm.CdmpmError, match="cannot reach the Dask scheduler"):
        with cluster.connect("tcp://127.0.0.1:1", timeout=1):
            pass
    for extra in (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], ["--workers", "0"]):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["fleet", "f.toml", "--out", "o", *extra])
        assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "not allowed with argument" in err and "must be >= 1" in err
