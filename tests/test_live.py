"""The live monitor (cdmpm serve): rows equal to batch scoring, outputs on the sink, SIGKILL and restarts that lose
nothing, a source that goes away and comes back, bad data rejected and counted; the scan log, the scan gate, the
state directory and the configuration on their own.

The OPC UA servers run on 127.0.0.1 at ports picked free at run time. The control system's server and a client
of cdmpm's sink live in one background event loop (:class:`Bus`); the service runs as a ``cdmpm serve``
subprocess, as in a mill. The test source is paced by the service: it publishes the next scan once the sink
shows the last one accepted (or rejected), so that no scan is missed because the test machine is slow; the
missing scans of a stopped source are made on purpose.
"""

from __future__ import annotations

import asyncio
import datetime
import os
import pathlib
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import cdmpm
import numpy as np
import pytest
from asyncua import Client, Server, ua
from cdmpm import MismatchMonitor, cli, scenarios
from cdmpm.errors import DataError, ParameterError
from cdmpm.liveconfig import ServiceConfig, read_config
from cdmpm.scangate import ScanGate, Snapshot
from cdmpm.scanlog import HEADER, MAGIC, SCAN, LogRecord, ScanLog
from cdmpm.statedir import StateDir, status

FIRST, LAST = 1200, 1600  # the scans streamed: after the training period 0..1199
WINDOW, STEP = 200, 50
T_SCAN = 12.0  # seconds between scans in the source timestamps
T0 = datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC).timestamp()
NS = "urn:cdmpm:test:dcs"
NODES = {"y": "CD.Moisture.Profile", "u": "CD.SteamBox.Setpoints", "scan_counter": "CD.Moisture.ScanCount"}
WAIT = 60.0  # seconds any one wait may take before the test fails (nothing here should come near it)


# -- data ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """Example 2 shortened (a width change inside the streamed scans), a small-window monitor fitted and saved."""
    scen = scenarios.paper_example_2()
    scen = scen.replace(n_samples=LAST, training=(0, FIRST),
                        changes=(cdmpm.PlantChange("width", 1500, factor=1.5, ramp=50),))
    sim = scen.run(0)
    proc = scen.process
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, window=WINDOW,
                          step=STEP).fit(sim.y[:FIRST], sim.u[:FIRST])
    folder = tmp_path_factory.mktemp("plant")
    mon.save(folder / "monitor")
    ts = T0 + T_SCAN * np.arange(LAST)
    return {"y": sim.y, "u": sim.u, "ts": ts, "monitor": mon, "path": folder / "monitor"}


def reference(plant, counts) -> cdmpm.MonitorReport:
    """Batch scoring of the scans ``counts`` (ascending): the counts in between are missing scans (NaN profiles,
    set-points held, no timestamp), as the service records them."""
    counts = np.asarray(sorted(counts))
    first = int(counts[0])
    n = int(counts[-1]) - first + 1
    y = np.full((n, plant["y"].shape[1]), np.nan)
    u = np.zeros((n, plant["u"].shape[1]))
    ts = np.full(n, np.nan)
    y[counts - first], ts[counts - first] = plant["y"][counts], plant["ts"][counts]
    held = np.maximum.accumulate(np.where(np.isin(np.arange(first, first + n), counts), np.arange(n), 0))
    u[:] = plant["u"][first + held]
    return plant["monitor"].score(y, u, t0=first, ts=ts)


def csv_text(rep: cdmpm.MonitorReport, tmp_path) -> bytes:
    path = tmp_path / f"reference-{time.monotonic_ns()}.csv"
    rep.to_csv(path)
    return path.read_bytes()


# -- OPC UA harness -----------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bus:
    """An event loop in a background thread for the test's own OPC UA server and client."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def call(self, coro, timeout: float = WAIT):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self) -> None:
        self.call(self._cancel_tasks())  # asyncua's background tasks end here, not in a later test's GC
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(WAIT)
        self.loop.close()

    @staticmethod
    async def _cancel_tasks() -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


class ControlSystem:
    """The control system's OPC UA server: the latest scan's profile, set-points and counter."""

    def __init__(self, bus: Bus, port: int, n_bins: int, n_act: int):
        self.bus, self.port, self.n_bins, self.n_act = bus, port, n_bins, n_act
        self.server: Server | None = None
        self.nodes: dict = {}
        self.last: tuple | None = None

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://127.0.0.1:{self.port}/dcs/"

    def start(self) -> None:
        self.bus.call(self._start())

    async def _start(self) -> None:
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(NS)
        cd = await server.nodes.objects.add_object(idx, "CD")
        initial = {"y": ua.Variant([0.0] * self.n_bins, ua.VariantType.Double),
                   "u": ua.Variant([0.0] * self.n_act, ua.VariantType.Double),
                   "scan_counter": ua.Variant(0, ua.VariantType.Int64)}
        for key, name in NODES.items():
            self.nodes[key] = await cd.add_variable(ua.NodeId(name, idx), name, initial[key])
        await server.start()
        self.server = server
        if self.last is not None:  # a restarted server comes back with the scan it holds now
            await self._publish(*self.last)

    def stop(self) -> None:
        self.bus.call(self._stop())

    async def _stop(self) -> None:
        server, self.server = self.server, None
        if server is not None:
            await server.stop()

    def publish(self, count: int, y, u, ts: float | None = None) -> None:
        """Write y and u, then the counter (the order a control system keeps: the count says the scan is there)."""
        self.last = (count, list(map(float, y)), list(map(float, u)), ts)
        if self.server is not None:
            self.bus.call(self._publish(*self.last))

    async def _publish(self, count, y, u, ts) -> None:
        assert self.server is not None
        # y carries the scan's time; the counter the time it was written, so every write of it is a change (a
        # repeated count included), as on a real server.
        stamp = datetime.datetime.fromtimestamp(ts, datetime.UTC) if ts is not None else None
        now = datetime.datetime.now(datetime.UTC)
        for key, value, vtype, when in (("y", y, ua.VariantType.Double, stamp), ("u", u, ua.VariantType.Double, now),
                                        ("scan_counter", count, ua.VariantType.Int64, now)):
            status = await self.server.write_attribute_value(
                self.nodes[key].nodeid, ua.DataValue(ua.Variant(value, vtype), SourceTimestamp=when))
            assert status is None or status.is_good(), status


class SinkReader:
    """A client of the service's sink that follows LastScan and RejectedScans by subscription (no polling that
    would take CPU from the service) and reconnects when the service has gone (killed, restarting)."""

    FOLLOWED = ("LastScan", "RejectedScans")

    def __init__(self, bus: Bus, endpoint: str):
        self.bus, self.endpoint = bus, endpoint
        self.client: Client | None = None
        self.idx = None
        self.values: dict = {}
        self.lost = False
        self.changed: asyncio.Event | None = None

    def read(self, *names) -> dict | None:
        return self.bus.call(self._read(names))

    async def _connect(self) -> None:
        if self.client is not None and not self.lost:
            return
        await self._drop()
        self.changed = self.changed or asyncio.Event()
        client = Client(self.endpoint, timeout=2)
        await asyncio.wait_for(client.connect(), 2)
        self.client, self.lost, self.values = client, False, {}
        client.connection_lost_callback = self._on_lost
        self.idx = await client.get_namespace_index("urn:cdmpm")
        sub = await client.create_subscription(1, self)
        await sub.subscribe_data_change([client.get_node(f"ns={self.idx};s={n}") for n in self.FOLLOWED])

    def datachange_notification(self, node, val, data) -> None:
        self.values[node.nodeid.Identifier] = val
        assert self.changed is not None
        self.changed.set()

    def status_change_notification(self, status) -> None:
        self.lost = True

    async def _on_lost(self, exc) -> None:
        self.lost = True

    async def _read(self, names) -> dict | None:
        try:
            await self._connect()
            assert self.client is not None
            nodes = [self.client.get_node(f"ns={self.idx};s={n}") for n in names]
            values = await asyncio.wait_for(self.client.read_values(nodes), 2)
            return dict(zip(names, values))
        except (OSError, TimeoutError, ua.UaError, ValueError):
            await self._drop()
            return None

    async def _wait_for(self, name: str, at_least: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                await self._connect()
            except (OSError, TimeoutError, ua.UaError, ValueError):
                await self._drop()
                await asyncio.sleep(0.05)  # the service is starting (again)
                continue
            assert self.changed is not None
            self.changed.clear()
            if self.values.get(name, -1) >= at_least:
                return
            try:
                await asyncio.wait_for(self.changed.wait(), 0.2)
            except TimeoutError:
                pass
        raise AssertionError(f"the sink's {name} did not reach {at_least} in {timeout} s")

    def wait_for(self, name: str, at_least: int, timeout: float = WAIT) -> None:
        self.bus.call(self._wait_for(name, at_least, timeout), timeout + 10)

    async def _drop(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), 2)
            except (OSError, TimeoutError, ua.UaError, RuntimeError):
                pass

    def close(self) -> None:
        self.bus.call(self._drop())


class Live:
    """Everything one live test needs: the source, a ``cdmpm serve`` subprocess, a sink reader."""

    def __init__(self, plant, tmp_path, bus: Bus, source: ControlSystem, **source_options):
        self.plant, self.tmp = plant, tmp_path
        self.bus, self.source = bus, source
        self.sink_endpoint = f"opc.tcp://127.0.0.1:{free_port()}/cdmpm/"
        self.state_dir = tmp_path / "state"
        self.config = tmp_path / "service.toml"
        options = {"publishing_interval": 0.001, "timeout": 2.0, "reconnect_initial": 0.05,
                   "reconnect_max": 0.4, **source_options}
        lines = ["[source]", f'endpoint = "{self.source.endpoint}"']
        lines += [f'{key} = "ns=2;s={name}"' for key, name in NODES.items()]
        lines += [f"{k} = {v}" for k, v in options.items()]
        lines += ["[monitor]", f'path = "{plant["path"]}"', 'state_dir = "state"',
                  "[sink]", 'namespace = "urn:cdmpm"', f'endpoint = "{self.sink_endpoint}"']
        self.config.write_text("\n".join(lines) + "\n")
        self.sink = SinkReader(self.bus, self.sink_endpoint)
        self.process: subprocess.Popen | None = None
        self.runs = 0

    def start_service(self, *args) -> None:
        self.runs += 1
        log = open(self.tmp / f"service-{self.runs}.log", "wb")
        self.process = _cdmpm("serve", str(self.config), "--log-level", "DEBUG", *args, stderr=log)
        log.close()

    def kill_service(self) -> None:
        assert self.process is not None
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(WAIT)

    def stop_service(self) -> int:
        assert self.process is not None
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(WAIT)

    def feed(self, count: int) -> None:
        """Publish scan ``count`` and wait until the service has accepted it."""
        p = self.plant
        self.source.publish(count, p["y"][count], p["u"][count], p["ts"][count])
        self.sink.wait_for("LastScan", count)

    def log_text(self) -> str:
        return "".join((self.tmp / f"service-{i}.log").read_text() for i in range(1, self.runs + 1))

    def close(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(WAIT)
        self.sink.close()


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(pathlib.Path(cdmpm.__file__).parents[1]), env.get("PYTHONPATH", "")])
    env["PYTHONWARNINGS"] = "error"  # the service is held to the test suite's rule: no unhandled warnings
    return env


def _cdmpm(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cdmpm.cli", *args], env=_env(), **kw)


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cdmpm.cli", *args], capture_output=True, text=True, timeout=WAIT,
                          env=_env())


@pytest.fixture(scope="module")
def control_system(plant):
    """One control system's server for the module (its start takes asyncua a second or two of CPU)."""
    bus = Bus()
    source = ControlSystem(bus, free_port(), plant["y"].shape[1], plant["u"].shape[1])
    yield bus, source
    source.stop()
    bus.close()


@pytest.fixture
def live(plant, tmp_path, control_system):
    bus, source = control_system
    if source.server is None:  # a test before stopped it
        source.start()
    setup = Live(plant, tmp_path, bus, source)
    yield setup
    setup.close()


# -- end to end -----------------------------------------------------------------------------------------------------


def test_rows_equal_batch_scoring_and_the_outputs_match_the_last_row(live, plant, tmp_path, capsys):
    live.source.publish(FIRST, plant["y"][FIRST], plant["u"][FIRST], plant["ts"][FIRST])
    live.start_service()
    t0 = time.perf_counter()
    for k in range(FIRST, LAST):
        live.feed(k)
    per_scan = (time.perf_counter() - t0) / (LAST - FIRST)
    ref = reference(plant, range(FIRST, LAST))
    assert len(ref) == (LAST - FIRST - WINDOW) // STEP + 1
    assert (live.state_dir / "report.csv").read_bytes() == csv_text(ref, tmp_path)
    parts = ref.parts
    names = ["Verdict", "BaselineIndex", "WindowEnd", "LastScan", "RejectedScans"]
    names += [f"Score{p.capitalize()}" for p in parts] + [f"Alarm{p.capitalize()}" for p in parts]
    out = live.sink.read(*names)
    assert out is not None
    last = ref.row(len(ref) - 1)
    assert out["Verdict"] == last["verdict"] and out["WindowEnd"] == last["end"]
    assert out["BaselineIndex"] == last["baseline_index"]
    for p in parts:
        assert out[f"Score{p.capitalize()}"] == last[f"s_{p}"] and out[f"Alarm{p.capitalize()}"] == last[f"alarm_{p}"]
    assert out["LastScan"] == LAST - 1 and out["RejectedScans"] == 0
    # SIGTERM: a checkpoint of every scan, the log emptied, exit 0
    assert live.stop_service() == 0
    st = status(live.state_dir)
    assert st["checkpoint_scan"] == LAST - 1 and st["logged_scans"] == 0 and not st["running"]
    assert st["windows"] == len(ref) and st["verdict"] == last["verdict"]
    capsys.readouterr()
    assert cli.main(["serve", "--status", str(live.state_dir)]) == 0
    line = capsys.readouterr().out
    assert f"checkpoint_scan={LAST - 1}" in line and f"windows={len(ref)}" in line and "running=no" in line
    log = live.log_text()
    assert log.count("event=window ") == len(ref) and "event=stopped" in log
    print(f"\nlockstep round trip per scan (publish, service, sink read): {per_scan * 1e3:.1f} ms")


def test_sigkill_three_times_and_restarts_lose_nothing(live, plant, tmp_path):
    rng = random.Random(13)
    # Three random scans, one of them a scan that completes a window, killed 0-60 ms after it is published: before,
    # while or after it is logged, used, its rows written and the monitor checkpointed (about 40 ms in all).
    window_scans = list(range(FIRST + WINDOW - 1, LAST - 20, STEP))
    kills = sorted({*rng.sample(range(FIRST + 20, LAST - 20), 2), rng.choice(window_scans[1:])})
    assert len(kills) == 3
    live.source.publish(FIRST, plant["y"][FIRST], plant["u"][FIRST], plant["ts"][FIRST])
    live.start_service()
    restarts = []
    for k in range(FIRST, LAST):
        if k in kills:
            # publish, then kill after a random delay: before, while or after the scan is logged and used
            p = plant
            live.source.publish(k, p["y"][k], p["u"][k], p["ts"][k])
            time.sleep(rng.uniform(0.0, 0.06))
            live.kill_service()
            t = time.perf_counter()
            live.start_service()
            live.sink.wait_for("LastScan", k)
            restarts.append(time.perf_counter() - t)
        else:
            live.feed(k)
    assert live.stop_service() == 0
    ref = reference(plant, range(FIRST, LAST))
    assert (live.state_dir / "report.csv").read_bytes() == csv_text(ref, tmp_path)
    back = MismatchMonitor.load(live.state_dir / "checkpoint")
    assert back.state_.t0 == FIRST and back.state_.count == LAST - FIRST  # every scan once, none twice
    log = live.log_text()
    assert log.count("event=recovered") == 4 and "event=scan_rejected" not in log
    print(f"\nrestart to the scan accepted again: {', '.join(f'{s:.2f}' for s in restarts)} s")


def test_a_stopped_source_is_reconnected_and_its_missed_scans_are_missing(live, plant, tmp_path):
    live.source.publish(FIRST, plant["y"][FIRST], plant["u"][FIRST], plant["ts"][FIRST])
    live.start_service()
    down = FIRST + 250  # the source is away for scans down .. down + 29
    for k in range(FIRST, down):
        live.feed(k)
    live.source.stop()
    for k in range(down, down + 30):  # the control system keeps scanning; nobody can read it
        live.source.publish(k, plant["y"][k], plant["u"][k], plant["ts"][k])
    time.sleep(0.5)  # long enough for the service to see the loss and back off
    live.source.start()
    for k in range(down + 30, LAST):
        live.feed(k)
    assert live.stop_service() == 0
    seen = [k for k in range(FIRST, LAST) if not down <= k < down + 30]
    ref = reference(plant, seen)
    assert (live.state_dir / "report.csv").read_bytes() == csv_text(ref, tmp_path)
    assert csv_text(ref, tmp_path) != csv_text(reference(plant, range(FIRST, LAST)), tmp_path)  # the gap shows
    log = live.log_text()
    assert log.count("event=source_connected") == 2
    # the waits between attempts double from reconnect_initial and stop growing at reconnect_max
    waits = [float(line.split("retry_in=")[1].split()[0]) for line in log.splitlines() if "retry_in=" in line]
    assert len(waits) >= 3 and waits[0] == 0.05
    assert all(b == min(2 * a, 0.4) for a, b in zip(waits, waits[1:])), waits
    assert f"event=scans_missing first={down} last={down + 29} missing=30" in log


def test_bad_values_are_rejected_counted_and_change_nothing(live, plant, tmp_path):
    p = plant
    live.source.publish(FIRST, p["y"][FIRST], p["u"][FIRST], p["ts"][FIRST])
    live.start_service()
    expected: list = []

    def bad(count, y, u, reason):
        live.source.publish(count, y, u, p["ts"][count])
        expected.append(reason)
        live.sink.wait_for("RejectedScans", len(expected))

    end = FIRST + WINDOW + STEP + 10  # two windows; the bad values go into the first
    for k in range(FIRST, end):
        # before the good scan k, with its count: the good one is then taken as if nothing had happened
        if k == FIRST + 60:
            bad(k, p["y"][k][:-1], p["u"][k], "wrong_length")
            bad(k, p["y"][k], p["u"][k][:-2], "wrong_length")
        if k == FIRST + 120:
            bad(k, np.full(p["y"].shape[1], np.nan), p["u"][k], "nan_scan")
        if k == FIRST + 180:
            bad(k, p["y"][k - 1], p["u"][k], "stale")
        live.feed(k)
        # after the good scan k: its count again with other values, then a count from the past
        if k == FIRST + 150:
            bad(k, p["y"][k] + 1.0, p["u"][k], "counter_repeated")
            bad(k - 7, p["y"][k - 7], p["u"][k - 7], "counter_backwards")
    assert live.sink.read("RejectedScans") == {"RejectedScans": len(expected)}
    assert live.stop_service() == 0
    ref = reference(plant, range(FIRST, end))
    assert len(ref) == 2
    assert (live.state_dir / "report.csv").read_bytes() == csv_text(ref, tmp_path)
    logged = [line.split("reason=")[1].split()[0] for line in live.log_text().splitlines()
              if "event=scan_rejected" in line]
    assert logged == expected
    assert status(live.state_dir)["rejected"] == len(expected) == 6


def test_once_takes_the_current_scan_and_exits(live, plant):
    p = plant
    live.source.publish(FIRST, p["y"][FIRST], p["u"][FIRST], p["ts"][FIRST])
    run = _run("serve", str(live.config), "--once")
    assert run.returncode == 0, run.stderr
    assert status(live.state_dir)["checkpoint_scan"] == FIRST
    run = _run("serve", str(live.config), "--once", "--log-level", "DEBUG")  # the same scan again: not used twice
    assert run.returncode == 0 and "event=scan_seen_before count=1200" in run.stderr, run.stderr
    st = status(live.state_dir)
    assert st["checkpoint_scan"] == FIRST and st["rejected"] == 0 and not st["running"]
    assert MismatchMonitor.load(live.state_dir / "checkpoint").state_.count == 1
    live.source.stop()
    run = _run("serve", str(live.config), "--once")
    assert run.returncode == 2 and "cannot connect" in run.stderr


# -- the scan log ---------------------------------------------------------------------------------------------------


def _scan(count, rng, rejected=0):
    return LogRecord(SCAN, count, T0 + count, rejected, rng.normal(size=7), rng.normal(size=3))


def test_the_scan_log_keeps_complete_records_and_cuts_a_torn_last_one(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "scans.log"
    records = [_scan(k, rng) for k in range(5)] + [LogRecord(b"R", 9, rejected=1, reason="stale")]
    log, got = ScanLog.open(path)
    assert [r.kind for r in got] == [HEADER]
    for r in records:
        log.append(r)
    log.close()
    whole = path.read_bytes()
    last = len(records[-1].encode())
    for cut in sorted({1, 4, 8, 9, last // 2, last - 1}):  # inside the frame, the CRC, the payload
        path.write_bytes(whole[:-cut])
        log, got = ScanLog.open(path)
        assert log.dropped_bytes == last - cut
        assert len(got) == len(records)  # the header and every record but the torn one
        for a, b in zip(got[1:], records[:-1]):
            assert (a.kind, a.count, a.ts) == (b.kind, b.count, b.ts)
            np.testing.assert_array_equal(a.y, b.y)
            np.testing.assert_array_equal(a.u, b.u)
        log.append(records[-1])  # appending continues after the last complete record
        log.close()
        assert path.read_bytes() == whole
    # a flipped bit in the last payload fails its CRC: the record is dropped, the others kept
    path.write_bytes(whole[:-3] + bytes([whole[-3] ^ 0x10]) + whole[-2:])
    log, got = ScanLog.open(path)
    assert len(got) == len(records) and log.dropped_bytes == last
    log.close()
    path.write_bytes(b"not a scan log at all")
    with pytest.raises(DataError, match="not a cdmpm scan log"):
        ScanLog.open(path)
    assert MAGIC not in path.read_bytes()  # a file that is not ours is left as it was


def test_restarting_the_log_keeps_one_complete_file(tmp_path):
    rng = np.random.default_rng(1)
    log, _ = ScanLog.open(tmp_path / "scans.log")
    log.append(_scan(3, rng))
    log.restart(LogRecord(HEADER, 3, rejected=2))
    log.append(_scan(4, rng, rejected=2))
    log.close()
    again, got = ScanLog.open(tmp_path / "scans.log")
    again.close()
    assert [(r.kind, r.count, r.rejected) for r in got] == [(HEADER, 3, 2), (SCAN, 4, 2)]
    assert not (tmp_path / "scans.log.partial").exists()


# -- the scan gate --------------------------------------------------------------------------------------------------


def test_the_gate_accepts_gaps_as_missing_and_rejects_bad_data():
    rng = np.random.default_rng(2)
    y0, u0, y1, u1 = rng.normal(size=5), rng.normal(size=2), rng.normal(size=5), rng.normal(size=2)
    gate = ScanGate(5, 2, max_gap=100)
    first = gate.admit(Snapshot(10, y0, u0))
    assert (first.action, first.missing) == ("accept", 0)
    gate.accepted(10, y0, u0)

    def judged(count, y, u):
        adm = gate.admit(Snapshot(count, y, u))
        return adm.reason or adm.action

    assert judged(10, y0, u0) == "duplicate"  # read again (a reconnection, a second notification)
    assert judged(10, y1, u1) == "counter_repeated"
    assert judged(9, y1, u1) == "counter_backwards"
    assert judged(111, y1, u1) != "counter_jump" and judged(112, y1, u1) == "counter_jump"  # 101 missing
    assert judged(11, y1[:4], u1) == judged(11, y1, np.ones(3)) == "wrong_length"
    assert judged(11, np.full(5, np.nan), u1) == "nan_scan"
    assert judged(11, np.r_[y1[:4], np.inf], u1) == judged(11, y1, [np.nan, 1.0]) == "non_finite"
    assert judged(12, y0, u1) == "stale"  # the profile did not change although the counter moved
    assert judged(-1, y1, u1) == judged(11.5, y1, u1) == judged(True, y1, u1) == judged(None, y1, u1) == "bad_counter"
    assert judged(11, None, u1) == judged(11, "scan", u1) == "unreadable"
    part = y1.copy()
    part[:2] = np.nan  # dead bins are not a missing scan
    adm = gate.admit(Snapshot(14.0, part, u1))  # an integral Double counter is a count
    assert (adm.action, adm.count, adm.missing) == ("accept", 14, 3)
    assert gate.last_count == 10  # admit() judges; only accepted() moves the gate


# -- the state directory on its own: a crash between the rows and the checkpoint -----------------------------------


class _Killed(BaseException):
    """Stands for SIGKILL inside the service (BaseException: nothing on the way catches it)."""


def _feed_dir(plant, folder, counts, *, kill_at_save=None, monkeypatch=None):
    state = StateDir.open(folder, plant["path"])
    saves = 0
    if kill_at_save is not None:
        real = MismatchMonitor.save

        def save(self, *a, **kw):
            nonlocal saves
            saves += 1
            if saves == kill_at_save:
                raise _Killed  # the rows of this window are in the CSV, the checkpoint is not written
            return real(self, *a, **kw)

        monkeypatch.setattr(MismatchMonitor, "save", save)
    try:
        for k in counts:
            state.take(Snapshot(k, plant["y"][k], plant["u"][k], plant["ts"][k]))
    except _Killed:
        monkeypatch.undo()
        state.close(checkpoint=False)
        return False
    state.close()
    return True


def test_a_crash_after_the_rows_and_before_the_checkpoint_writes_each_row_once(plant, tmp_path, monkeypatch):
    counts = range(FIRST, FIRST + 330)
    assert _feed_dir(plant, tmp_path / "whole", counts)
    assert not _feed_dir(plant, tmp_path / "cut", counts, kill_at_save=2, monkeypatch=monkeypatch)
    cut = tmp_path / "cut"
    rows = (cut / "report.csv").read_bytes().count(b"\r\n") - 1
    assert rows == 2 and status(cut)["checkpoint_scan"] == FIRST + WINDOW - 1  # one row ahead of the checkpoint
    with open(cut / "report.csv", "ab") as fh:
        fh.write(b"1500,0.3,0.1")  # and a torn row after it
    with open(cut / "scans.log", "ab") as fh:
        fh.write(_scan(FIRST + 251, np.random.default_rng(3)).encode()[:-5])  # and a torn record
    state = StateDir.open(cut, plant["path"])
    assert state.replayed == STEP and state.dropped_bytes > 0 and state.position == FIRST + WINDOW + STEP - 1
    st = status(cut)  # the replay ended with a checkpoint, and only then was the log restarted
    assert st["checkpoint_scan"] == state.position and st["logged_scans"] == 0 and st["windows"] == 2
    state.close()
    assert _feed_dir(plant, cut, range(FIRST + WINDOW + STEP, FIRST + 330))
    assert (cut / "report.csv").read_bytes() == (tmp_path / "whole" / "report.csv").read_bytes()
    assert (tmp_path / "whole" / "report.csv").read_bytes() == csv_text(reference(plant, counts), tmp_path)


def test_the_state_directory_is_locked_and_never_writes_the_saved_monitor(plant, tmp_path):
    before = {p.name: p.read_bytes() for p in plant["path"].parent.iterdir()}
    state = StateDir.open(tmp_path / "state", plant["path"])
    with pytest.raises(ParameterError, match="in use by another cdmpm serve"):
        StateDir.open(tmp_path / "state", plant["path"])
    assert status(tmp_path / "state")["running"] and status(tmp_path / "state")["pid"] == os.getpid()
    for k in range(FIRST, FIRST + WINDOW):
        state.take(Snapshot(k, plant["y"][k], plant["u"][k], plant["ts"][k]))
    state.close()
    assert {p.name: p.read_bytes() for p in plant["path"].parent.iterdir()} == before
    with pytest.raises(ParameterError, match="only read"):
        StateDir.open(plant["path"].parent, plant["path"].parent / "checkpoint")


# -- configuration ----------------------------------------------------------------------------------------------------


def _doc(**changes):
    doc = {"source": {"endpoint": "opc.tcp://127.0.0.1:4840/", "y": "ns=2;s=CD.Moisture.Profile",
                      "u": "ns=2;s=CD.SteamBox.Setpoints", "scan_counter": "ns=2;s=CD.Moisture.ScanCount"},
           "monitor": {"path": "monitor", "state_dir": "state"},
           "sink": {"namespace": "urn:cdmpm", "endpoint": "opc.tcp://127.0.0.1:4841/"}}
    for key, value in changes.items():
        table, _, name = key.partition("__")
        if value is None:
            del doc[table][name]
        else:
            doc[table][name] = value
    return doc


@pytest.mark.parametrize("changes, match", [
    ({"source__endpoint": None}, r"\[source\] endpoint is missing"),
    ({"source__endpoint": "http://127.0.0.1:4840/"}, r"\[source\] endpoint must be an opc.tcp"),
    ({"source__endpoint": "opc.tcp://127.0.0.1/"}, r"\[source\] endpoint must name a port"),
    ({"source__y": "CD.Moisture.Profile"}, r"\[source\] y must be an OPC UA NodeId"),
    ({"source__scan_counter": 7}, r"\[source\] scan_counter must be a non-empty string"),
    ({"source__timeout": 0}, r"\[source\] timeout must be a number of seconds > 0"),
    ({"source__max_gap": 1.5}, r"\[source\] max_gap must be an integer"),
    ({"source__reconnect_max": 0.1}, r"\[source\] reconnect_max .* must be >= reconnect_initial"),
    ({"source__poll": 1}, r"unknown key\(s\) \['poll'\] in \[source\]"),
    ({"monitor__state_dir": None}, r"\[monitor\] state_dir is missing"),
    ({"sink__endpoint": "opc.tcp://127.0.0.1:4840/"}, r"\[sink\] endpoint .* is the source's address"),
])
def test_configuration_errors_name_the_key(changes, match):
    with pytest.raises(ParameterError, match=match):
        ServiceConfig.from_dict(_doc(**changes))


def test_a_configuration_file_reads_with_paths_beside_it(tmp_path):
    doc = _doc()
    doc["source"]["publishing_interval"] = 0.25
    text = "\n".join(f"[{t}]\n" + "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in tab.items())
                     for t, tab in doc.items())
    (tmp_path / "service.toml").write_text(text)
    cfg = read_config(tmp_path / "service.toml")
    assert cfg.monitor.path == tmp_path / "monitor" and cfg.monitor.state_dir == tmp_path / "state"
    assert cfg.source.publishing_interval == 0.25 and cfg.source.max_gap == 100_000
    assert cfg.sink is not None and cfg.sink.namespace == "urn:cdmpm"
    (tmp_path / "bad.toml").write_text("[source\nendpoint = 1")
    with pytest.raises(ParameterError, match="not valid TOML"):
        read_config(tmp_path / "bad.toml")
    no_sink = _doc()
    del no_sink["sink"]
    assert ServiceConfig.from_dict(no_sink).sink is None


def test_the_command_line_reports_a_bad_configuration_in_one_line(tmp_path, capsys):
    (tmp_path / "service.toml").write_text('[source]\nendpoint = "opc.tcp://127.0.0.1:4840/"\n')
    assert cli.main(["serve", str(tmp_path / "service.toml")]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "cdmpm serve: error: [source] y is missing" in err
    assert cli.main(["serve"]) == 2 and "serve needs SERVICE.toml" in capsys.readouterr().err
    assert cli.main(["serve", "--status", str(tmp_path / "nowhere")]) == 2
    assert "no state directory" in capsys.readouterr().err


def test_the_sink_publishes_every_part_the_monitor_has(tmp_path):
    from cdmpm.liveconfig import SinkConfig
    from cdmpm.opcua import Sink, output_name

    parts = ("temporal", "spatial", "noise", "valve_stiction")  # a registered part next to the built-in three
    assert output_name("Score", "valve_stiction") == "ScoreValveStiction"
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/cdmpm/"
    row = {"end": 1450, "verdict": "valve_stiction", "baseline_index": 0.75,
           "s": {p: 0.2 * i for i, p in enumerate(parts)}, "alarm": {p: p == "valve_stiction" for p in parts}}

    async def publish_and_read():
        sink = Sink(SinkConfig(endpoint), parts)
        await sink.start()
        try:
            await sink.publish_row(row)
            await sink.publish({"LastScan": 1460, "RejectedScans": 3})
            async with Client(endpoint, timeout=2) as client:
                idx = await client.get_namespace_index("urn:cdmpm")
                names = ["Verdict", "BaselineIndex", "WindowEnd", "LastScan", "RejectedScans"]
                names += [output_name(k, p) for k in ("Score", "Alarm") for p in parts]
                values = await client.read_values([client.get_node(f"ns={idx};s={n}") for n in names])
                return dict(zip(names, values))
        finally:
            await sink.stop()

    out = asyncio.run(asyncio.wait_for(publish_and_read(), WAIT))
    assert out["Verdict"] == "valve_stiction" and out["WindowEnd"] == 1450 and out["BaselineIndex"] == 0.75
    assert out["LastScan"] == 1460 and out["RejectedScans"] == 3
    for p in parts:
        assert out[output_name("Score", p)] == row["s"][p] and out[output_name("Alarm", p)] == row["alarm"][p]


def test_an_older_checkpoint_under_a_later_log_is_refused(plant, tmp_path):
    folder = tmp_path / "state"
    assert _feed_dir(plant, folder, range(FIRST, FIRST + WINDOW))
    old = {p: (folder / p).read_bytes() for p in ("checkpoint.json", "checkpoint.npz")}
    assert _feed_dir(plant, folder, range(FIRST + WINDOW, FIRST + WINDOW + STEP + 5))
    for name, data in old.items():  # someone puts back the first checkpoint: 55 scans would be lost
        (folder / name).write_bytes(data)
    with pytest.raises(DataError, match="was replaced or removed"):
        StateDir.open(folder, plant["path"])
    assert not status(folder)["running"]  # the failed start let go of the lock


def test_a_service_embedded_in_a_thread_stops_on_request(live, plant):
    from cdmpm.live import Service

    p = plant
    live.source.publish(FIRST, p["y"][FIRST], p["u"][FIRST], p["ts"][FIRST])
    service = Service(read_config(live.config))
    errors: list = []

    def run():
        try:
            asyncio.run(service.run())
        except BaseException as exc:  # reported to the test below
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        for k in range(FIRST, FIRST + WINDOW + 5):
            live.feed(k)
        out = live.sink.read("WindowEnd", "LastScan")
        assert out == {"WindowEnd": FIRST + WINDOW, "LastScan": FIRST + WINDOW + 4}
    finally:
        service.stop()
        thread.join(WAIT)
    assert not thread.is_alive() and not errors, errors
    st = status(live.state_dir)
    assert st["checkpoint_scan"] == FIRST + WINDOW + 4 and st["logged_scans"] == 0 and not st["running"]
    with pytest.raises(TypeError, match="ServiceConfig"):
        Service({"source": {}})
