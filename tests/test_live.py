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
from cdmpm import MismatchMonitor, scenarios
from cdmpm.statedir import status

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
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(WAIT)
        self.loop.close()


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

    def __init__(self, plant, tmp_path, **source_options):
        self.plant, self.tmp = plant, tmp_path
        self.bus = Bus()
        n_bins, n_act = plant["y"].shape[1], plant["u"].shape[1]
        self.source = ControlSystem(self.bus, free_port(), n_bins, n_act)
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
        self.source.stop()
        self.bus.close()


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


@pytest.fixture
def live(plant, tmp_path):
    setup = Live(plant, tmp_path)
    setup.source.start()
    yield setup
    setup.close()


# -- end to end -----------------------------------------------------------------------------------------------------


def test_rows_equal_batch_scoring_and_the_outputs_match_the_last_row(live, plant, tmp_path):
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
    line = _run("serve", "--status", str(live.state_dir)).stdout
    assert f"checkpoint_scan={LAST - 1}" in line and f"windows={len(ref)}" in line and "running=no" in line
    log = live.log_text()
    assert log.count("event=window ") == len(ref) and "event=stopped" in log
    print(f"\nlockstep round trip per scan (publish, service, sink read): {per_scan * 1e3:.1f} ms")


def test_sigkill_three_times_and_restarts_lose_nothing(live, plant, tmp_path):
    rng = random.Random(13)
    kills = sorted(rng.sample(range(FIRST + 20, LAST - 20), 3))
    live.source.publish(FIRST, plant["y"][FIRST], plant["u"][FIRST], plant["ts"][FIRST])
    live.start_service()
    restarts = []
    for k in range(FIRST, LAST):
        if k in kills:
            # publish, then kill after a random delay: before, while or after the scan is logged and used
            p = plant
            live.source.publish(k, p["y"][k], p["u"][k], p["ts"][k])
            time.sleep(rng.uniform(0.0, 0.03))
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
    assert "event=source_unavailable" in log and log.count("event=source_connected") >= 2
    assert f"event=scans_missing first={down} last={down + 29} missing=30" in log


def test_bad_values_are_rejected_counted_and_change_nothing(live, plant, tmp_path):
    p = plant
    live.source.publish(FIRST, p["y"][FIRST], p["u"][FIRST], p["ts"][FIRST])
    live.start_service()
    rejected = 0

    def bad(count, y, u, reason):
        nonlocal rejected
        live.source.publish(count, y, u, p["ts"][min(count, LAST - 1)])
        rejected += 1
        live.sink.wait_for("RejectedScans", rejected)

    injected = {}
    for k in range(FIRST, LAST):
        if k == FIRST + 100:
            bad(k, p["y"][k][:-1], p["u"][k], "wrong_length")
            bad(k, p["y"][k], p["u"][k][:-2], "wrong_length")
            injected[k] = 2
        if k == FIRST + 250:
            bad(k, np.full(p["y"].shape[1], np.nan), p["u"][k], "nan_scan")
            injected[k] = 1
        if k == FIRST + 350:
            bad(k, p["y"][k - 1], p["u"][k], "stale")
            injected[k] = 1
        live.feed(k)
        if k == FIRST + 300:
            bad(k, p["y"][k] + 1.0, p["u"][k], "counter_repeated")
            bad(k - 7, p["y"][k - 7], p["u"][k - 7], "counter_backwards")
            injected[k] = 2
    assert live.sink.read("RejectedScans") == {"RejectedScans": rejected}
    assert live.stop_service() == 0
    ref = reference(plant, range(FIRST, LAST))
    assert (live.state_dir / "report.csv").read_bytes() == csv_text(ref, tmp_path)
    log = live.log_text()
    assert log.count("event=scan_rejected") == rejected
    for reason, n in (("wrong_length", 2), ("nan_scan", 1), ("stale", 1), ("counter_repeated", 1),
                      ("counter_backwards", 1)):
        assert log.count(f"reason={reason} ") == n, reason
    assert status(live.state_dir)["rejected"] == rejected == sum(injected.values())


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
