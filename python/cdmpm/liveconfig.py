"""The live monitor's configuration (``SERVICE.toml``), read and checked in one place.

Every error names the table and key (``[source] endpoint``), so a wrong file is fixed in one go. Relative paths
(``[monitor] path``, ``state_dir``) are taken relative to the folder of the TOML file, so a service folder can be
moved as a whole.
"""

from __future__ import annotations

import math
import pathlib
import re
import tomllib
from dataclasses import dataclass, field, fields
from urllib.parse import urlparse

from .errors import ParameterError

__all__ = ["MonitorConfig", "ServiceConfig", "SinkConfig", "SourceConfig", "read_config"]

# The string form of an OPC UA NodeId (OPC 10000-6, 5.3.1.10): an optional namespace, then one identifier.
_NODE_ID = re.compile(r"^(ns=\d+;|nsu=[^;]+;)?(i=\d+|s=.+|g=[0-9A-Fa-f]{8}-([0-9A-Fa-f]{4}-){3}[0-9A-Fa-f]{12}|b=.+)$")


@dataclass(frozen=True)
class SourceConfig:
    """``[source]``: the control system's OPC UA server and the nodes of one scan.

    Attributes
    ----------
    endpoint : str
        ``opc.tcp://host:port/...`` of the source server.
    y, u, scan_counter : str
        NodeIds of the profile (Double array of n_bins), the set-points (Double array of n_actuators) and the
        scan counter (an integer that increments once per scan).
    publishing_interval : float
        Seconds between the source's data-change notifications of the counter (default 0.5; a scan every 10 s or
        more needs no less).
    timeout : float
        Seconds a connect or a read may take (default 5).
    reconnect_initial, reconnect_max : float
        The first wait after a lost or failed connection and the cap of the doubling waits (defaults 1 and 60).
    max_gap : int
        The largest counter step taken as missing scans (default 100000); a larger jump is rejected as
        ``counter_jump``.
    """

    endpoint: str
    y: str
    u: str
    scan_counter: str
    publishing_interval: float = 0.5
    timeout: float = 5.0
    reconnect_initial: float = 1.0
    reconnect_max: float = 60.0
    max_gap: int = 100_000


@dataclass(frozen=True)
class MonitorConfig:
    """``[monitor]``: the saved monitor (read only, never written) and the state directory.

    Attributes
    ----------
    path : pathlib.Path
        A saved :class:`cdmpm.MismatchMonitor` (``path.json`` + ``path.npz``).
    state_dir : pathlib.Path
        Where the service keeps its checkpoint, scan log and report CSV.
    """

    path: pathlib.Path
    state_dir: pathlib.Path


@dataclass(frozen=True)
class SinkConfig:
    """``[sink]``: cdmpm's own OPC UA server that publishes the outputs.

    Attributes
    ----------
    endpoint : str
    namespace : str
        The namespace URI of the output nodes (clients look its index up by URI).
    """

    endpoint: str
    namespace: str = "urn:cdmpm"


@dataclass(frozen=True)
class ServiceConfig:
    """A whole ``SERVICE.toml``: ``[source]``, ``[monitor]`` and the optional ``[sink]`` (no outputs without it)."""

    source: SourceConfig
    monitor: MonitorConfig
    sink: SinkConfig | None = None
    origin: pathlib.Path | None = field(default=None, compare=False)

    @classmethod
    def from_dict(cls, doc: dict, *, base=".", origin=None) -> ServiceConfig:
        """Check a parsed TOML document; relative paths are resolved against ``base``."""
        if not isinstance(doc, dict):
            raise ParameterError(f"the service configuration must be a table, got {type(doc).__name__}")
        _no_unknown(doc, {"source", "monitor", "sink"}, "the top level")
        base = pathlib.Path(base)
        src = _table(doc, "source", required=True)
        _no_unknown(src, {f.name for f in fields(SourceConfig)}, "[source]")
        source = SourceConfig(
            endpoint=_endpoint(src, "source"),
            y=_node_id(src, "source", "y"),
            u=_node_id(src, "source", "u"),
            scan_counter=_node_id(src, "source", "scan_counter"),
            publishing_interval=_seconds(src, "source", "publishing_interval", 0.5),
            timeout=_seconds(src, "source", "timeout", 5.0),
            reconnect_initial=_seconds(src, "source", "reconnect_initial", 1.0),
            reconnect_max=_seconds(src, "source", "reconnect_max", 60.0),
            max_gap=_positive_int(src, "source", "max_gap", 100_000),
        )
        if source.reconnect_max < source.reconnect_initial:
            raise ParameterError(f"[source] reconnect_max ({source.reconnect_max}) must be >= reconnect_initial "
                                 f"({source.reconnect_initial})")
        mon = _table(doc, "monitor", required=True)
        _no_unknown(mon, {"path", "state_dir"}, "[monitor]")
        monitor = MonitorConfig(path=base / _string(mon, "monitor", "path"),
                                state_dir=base / _string(mon, "monitor", "state_dir"))
        sink = None
        snk = _table(doc, "sink", required=False)
        if snk is not None:
            _no_unknown(snk, {"endpoint", "namespace"}, "[sink]")
            sink = SinkConfig(endpoint=_endpoint(snk, "sink"), namespace=_string(snk, "sink", "namespace",
                                                                                   "urn:cdmpm"))
            if _host_port(sink.endpoint) == _host_port(source.endpoint):
                raise ParameterError(f"[sink] endpoint {sink.endpoint!r} is the source's address; the sink needs "
                                     f"a port of its own")
        return cls(source=source, monitor=monitor, sink=sink, origin=origin)


def read_config(path) -> ServiceConfig:
    """Read and check a ``SERVICE.toml`` file (see ``docs/live.md`` for every key).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    ServiceConfig

    Raises
    ------
    FileNotFoundError
        No such file.
    ParameterError
        Invalid TOML, or a missing, unknown or invalid key (the message names it).
    """
    path = pathlib.Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path} is not valid TOML: {exc}") from None
    return ServiceConfig.from_dict(doc, base=path.parent, origin=path)


# -- checks -----------------------------------------------------------------------------------------------------------


def _no_unknown(table: dict, known: set, where: str) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise ParameterError(f"unknown key(s) {unknown} in {where} (known: {sorted(known)})")


def _table(doc: dict, name: str, *, required: bool):
    if name not in doc:
        if required:
            raise ParameterError(f"the [{name}] table is missing")
        return None
    table = doc[name]
    if not isinstance(table, dict):
        raise ParameterError(f"[{name}] must be a table, got {type(table).__name__}")
    return table


def _string(table: dict, where: str, key: str, default: str | None = None) -> str:
    if key not in table:
        if default is None:
            raise ParameterError(f"[{where}] {key} is missing")
        return default
    value = table[key]
    if not isinstance(value, str) or not value.strip():
        raise ParameterError(f"[{where}] {key} must be a non-empty string, got {value!r}")
    return value


def _endpoint(table: dict, where: str) -> str:
    value = _string(table, where, "endpoint")
    url = urlparse(value)
    if url.scheme != "opc.tcp" or not url.hostname:
        raise ParameterError(f"[{where}] endpoint must be an opc.tcp://host:port/ address, got {value!r}")
    try:
        port = url.port
    except ValueError:
        port = None
    if port is None:
        raise ParameterError(f"[{where}] endpoint must name a port (opc.tcp://host:port/), got {value!r}")
    return value


def _host_port(endpoint: str) -> tuple:
    url = urlparse(endpoint)
    return url.hostname, url.port


def _node_id(table: dict, where: str, key: str) -> str:
    value = _string(table, where, key)
    if not _NODE_ID.match(value):
        raise ParameterError(f"[{where}] {key} must be an OPC UA NodeId such as 'ns=2;s=CD.Moisture.Profile', "
                             f"got {value!r}")
    return value


def _seconds(table: dict, where: str, key: str, default: float) -> float:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ParameterError(f"[{where}] {key} must be a number of seconds > 0, got {value!r}")
    return float(value)


def _positive_int(table: dict, where: str, key: str, default: int) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ParameterError(f"[{where}] {key} must be an integer >= 1, got {value!r}")
    return value
