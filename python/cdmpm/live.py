"""The live monitor: ``cdmpm serve SERVICE.toml`` reads every scan from the control system over OPC UA, feeds a
saved :class:`cdmpm.MismatchMonitor`, and publishes verdicts, scores and alarms on cdmpm's own OPC UA server.

The pieces, each in its own module:

- :mod:`cdmpm.liveconfig`: the configuration file;
- :mod:`cdmpm.scangate`: which scans are accepted (counter gaps, bad data);
- :mod:`cdmpm.statedir` and :mod:`cdmpm.scanlog`: the checkpoint, the scan log and the report CSV, so that a kill
  at any moment loses nothing;
- :mod:`cdmpm.opcua`: the connection to the source and the sink server (asyncua);
- this module: the service loop (connect, follow the counter, reconnect with backoff, shut down cleanly).

Design and operation: ``docs/live.md``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import pathlib
import signal
import threading
import time

from .liveconfig import ServiceConfig, read_config
from .statedir import StateDir, Taken, status, status_line

__all__ = ["Service", "serve", "status", "status_line"]

logger = logging.getLogger("cdmpm.live")


def log_event(level: int, event: str, **fields) -> None:
    """One log line: ``event=<name>`` and ``key=value`` fields (values with spaces quoted)."""
    if logger.isEnabledFor(level):
        logger.log(level, "event=%s%s", event, "".join(f" {k}={_value(v)}" for k, v in fields.items()))


def _value(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    text = str(v)
    return '"' + text.replace('"', "'") + '"' if (not text or any(c in text for c in ' ="')) else text


class Service:
    """One running live monitor (what :func:`serve` runs); for embedding in a program with its own event loop.

    Parameters
    ----------
    config : ServiceConfig
    once : bool
        Take what is available and return instead of following the source (see :func:`serve`).

    Attributes
    ----------
    state : StateDir or None
        The state directory while the service runs.
    """

    def __init__(self, config: ServiceConfig, *, once: bool = False):
        if not isinstance(config, ServiceConfig):
            raise TypeError(f"config must be a cdmpm.liveconfig.ServiceConfig, got {type(config).__name__}")
        self.config = config
        self.once = bool(once)
        self.state: StateDir | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._stop_requested = threading.Event()

    def stop(self) -> None:
        """Ask the service to checkpoint and return (safe to call from any thread or a signal handler)."""
        self._stop_requested.set()
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._set_stop)

    def _set_stop(self) -> None:
        assert self._stop is not None and self._wake is not None
        self._stop.set()
        self._wake.set()

    async def run(self) -> None:
        """Recover, serve until stopped (or, with ``once``, take the current scan), checkpoint, return."""
        from .opcua import Sink

        self._loop = asyncio.get_running_loop()
        self._stop, self._wake = asyncio.Event(), asyncio.Event()
        if self._stop_requested.is_set():
            self._set_stop()
        cfg = self.config
        t0 = time.perf_counter()
        state = await asyncio.to_thread(StateDir.open, cfg.monitor.state_dir, cfg.monitor.path,
                                        max_gap=cfg.source.max_gap)
        self.state = state
        log_event(logging.INFO, "recovered", state_dir=cfg.monitor.state_dir, position=state.position,
                  replayed=state.replayed, rejected=state.rejected, dropped_bytes=state.dropped_bytes,
                  seconds=time.perf_counter() - t0)
        sink = Sink(cfg.sink, state.parts) if cfg.sink is not None and not self.once else None
        signals = self._install_signals()
        try:
            if sink is not None:
                await sink.start()
                await sink.publish_row(state.last_row)
                await sink.publish({"LastScan": state.gate.last_count if state.gate.last_count is not None else -1,
                                    "RejectedScans": state.rejected})
                log_event(logging.INFO, "sink_started", endpoint=cfg.sink.endpoint if cfg.sink else "")
            if self.once:
                await self._take_once(state)
            else:
                await self._follow_with_backoff(state, sink)
        finally:
            self._remove_signals(signals)
            try:
                await asyncio.to_thread(state.close)
            finally:
                if sink is not None:
                    await sink.stop()
            log_event(logging.INFO, "stopped", position=state.position, rejected=state.rejected)

    # -- the source ---------------------------------------------------------------------------------------------------

    async def _take_once(self, state: StateDir) -> None:
        from .opcua import SourceLink

        assert self._wake is not None
        link = SourceLink(self.config.source, self._wake)
        await link.connect()
        try:
            await self._take(state, None, await link.read())
        finally:
            await link.close()

    async def _follow_with_backoff(self, state: StateDir, sink) -> None:
        from .opcua import SourceError, SourceLink

        assert self._stop is not None and self._wake is not None
        cfg = self.config.source
        delay = cfg.reconnect_initial
        while not self._stop.is_set():
            link = SourceLink(cfg, self._wake)
            try:
                await link.connect()
                log_event(logging.INFO, "source_connected", endpoint=cfg.endpoint)
                delay = cfg.reconnect_initial
                await self._follow(state, sink, link)
            except SourceError as exc:
                log_event(logging.WARNING, "source_unavailable", endpoint=cfg.endpoint, error=exc,
                          retry_in=delay)
            finally:
                await link.close()
            if self._stop.is_set():
                break
            try:
                await asyncio.wait_for(self._stop.wait(), delay)
            except TimeoutError:
                pass
            delay = min(2.0 * delay, cfg.reconnect_max)

    async def _follow(self, state: StateDir, sink, link) -> None:
        from .opcua import SourceError

        assert self._stop is not None and self._wake is not None
        self._wake.set()  # read the current scan at once: it may be new, or the one logged before a restart
        while True:
            await self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                return
            if link.lost.is_set():
                raise SourceError(f"the connection to {link.config.endpoint} was lost")
            await self._take(state, sink, await link.read())

    async def _take(self, state: StateDir, sink, snap) -> None:
        t0 = time.perf_counter()
        taken: Taken = await asyncio.to_thread(state.take, snap)
        seconds = time.perf_counter() - t0
        adm = taken.admission
        if adm.action == "reject":
            log_event(logging.WARNING, "scan_rejected", count=adm.count, reason=adm.reason, detail=adm.detail,
                      rejected=state.rejected)
            if sink is not None:
                await sink.publish({"RejectedScans": state.rejected})
            return
        if adm.action == "duplicate":
            log_event(logging.DEBUG, "scan_seen_before", count=adm.count)
            return
        if adm.missing:
            log_event(logging.WARNING, "scans_missing", first=adm.count - adm.missing, last=adm.count - 1,
                      missing=adm.missing)
        log_event(logging.DEBUG, "scan", count=adm.count, seconds=seconds)
        rep = taken.report
        if rep is not None:
            for i in range(len(rep)):
                log_event(logging.INFO, "window", end=int(rep.end[i]), verdict=str(rep.verdict[i]),
                          **{f"s_{p}": float(rep.s[p][i]) for p in rep.parts},
                          baseline_index=float(rep.baseline_index[i]))
        if sink is not None:
            if rep is not None and len(rep):
                await sink.publish_row(state.last_row)
            await sink.publish({"LastScan": adm.count})

    # -- signals ------------------------------------------------------------------------------------------------------

    def _install_signals(self) -> list:
        if threading.current_thread() is not threading.main_thread():
            return []  # embedded in a thread: the host program calls stop()
        assert self._loop is not None
        done = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._loop.add_signal_handler(sig, self.stop)
                done.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # event loops without signal support (Windows' proactor): SIGTERM then ends the process
        return done

    def _remove_signals(self, signals: list) -> None:
        assert self._loop is not None
        for sig in signals:
            self._loop.remove_signal_handler(sig)


def serve(config, *, once: bool = False) -> None:
    """Run the live monitor until SIGTERM or SIGINT (then checkpoint and return).

    Parameters
    ----------
    config : ServiceConfig, dict or path-like
        The configuration: checked, a parsed TOML document, or a ``SERVICE.toml`` file (``docs/live.md``).
    once : bool
        Recover from the state directory (checkpoint and log replay), connect to the source once, take its
        current scan (accepted, a duplicate of the last one, or rejected), checkpoint and return; no sink is
        started. A source that cannot be reached raises :class:`cdmpm.opcua.SourceError` instead of retrying.

    Raises
    ------
    ParameterError
        An invalid configuration, or a state directory in use by another service.
    DataError
        State files that do not fit together.
    """
    if isinstance(config, dict):
        config = ServiceConfig.from_dict(config)
    elif not isinstance(config, ServiceConfig):
        config = read_config(pathlib.Path(config))
    asyncio.run(Service(config, once=once).run())
