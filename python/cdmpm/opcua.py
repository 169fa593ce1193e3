"""OPC UA in and out for the live monitor, on ``asyncua`` (the optional extra ``cdmpm[opcua]``).

- :class:`SourceLink`: one connection to the control system's server. It subscribes to the scan counter (every
  write of it notifies, even of an unchanged value, so that a repeated counter is seen) and reads the counter, y
  and u in one Read request, so the three come from the same moment of the server.
- :class:`Sink`: cdmpm's own server, publishing the outputs in its namespace (NodeIds ``ns=<index>;s=<Name>``).
"""

from __future__ import annotations

import asyncio
import datetime
import math

from .errors import CdmpmError, ParameterError
from .liveconfig import SinkConfig, SourceConfig
from .scangate import Snapshot

try:
    from asyncua import Client, Server, ua
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("cdmpm serve needs asyncua: pip install 'cdmpm[opcua]'") from exc

__all__ = ["SINK_OUTPUTS", "SourceError", "SourceLink", "Sink", "output_name"]

#: The sink's outputs besides the per-part ``Score<Part>`` (Double, the vote score s) and ``Alarm<Part>``
#: (Boolean): name -> OPC UA type.
SINK_OUTPUTS = {"Verdict": "String", "BaselineIndex": "Double", "WindowEnd": "Int64", "LastScan": "Int64",
                "RejectedScans": "Int64"}
# The monitored item's client handle; the subscription holds only this one item.
_COUNTER_HANDLE = 1


class SourceError(CdmpmError, ConnectionError):
    """The source server cannot be reached, or lost the connection, or lacks a configured node."""


def output_name(kind: str, part: str) -> str:
    """``Score``/``Alarm`` and a part name as the sink's variable name: ``ScoreSpatial``, ``AlarmMyPart``."""
    return kind + "".join(word.capitalize() for word in part.split("_"))


class SourceLink:
    """A connection to the source server (``[source]`` of the configuration).

    Attributes
    ----------
    wake : asyncio.Event
        Set on every notification of the counter and when the connection is lost.
    lost : asyncio.Event
        Set when the connection is lost.
    """

    def __init__(self, config: SourceConfig, wake: asyncio.Event):
        self.config = config
        self.wake = wake
        self.lost = asyncio.Event()
        self._client: Client | None = None
        self._nodes: list = []

    async def connect(self) -> None:
        """Connect, check the three nodes and subscribe to the counter; SourceError if any of it fails."""
        cfg = self.config
        client = Client(cfg.endpoint, timeout=cfg.timeout, watchdog_intervall=min(1.0, cfg.timeout))
        client.connection_lost_callback = self._on_lost
        try:
            await asyncio.wait_for(client.connect(), cfg.timeout)
        except (TimeoutError, OSError, ua.UaError) as exc:
            raise SourceError(f"cannot connect to {cfg.endpoint}: {_describe(exc)}") from None
        self._client = client
        try:
            self._nodes = [client.get_node(n) for n in (cfg.scan_counter, cfg.y, cfg.u)]
            values = await asyncio.wait_for(client.read_attributes(self._nodes), cfg.timeout)
            for key, dv in zip(("scan_counter", "y", "u"), values):
                if dv.StatusCode is not None and dv.StatusCode.value in (ua.StatusCodes.BadNodeIdUnknown,
                                                                          ua.StatusCodes.BadNodeIdInvalid):
                    raise SourceError(f"[source] {key} = {getattr(cfg, key)!r}: no such node on {cfg.endpoint}")
            sub = await client.create_subscription(cfg.publishing_interval * 1000.0, self)
            handles = await sub.create_monitored_items([_counter_request(self._nodes[0].nodeid)])
            if isinstance(handles[0], ua.StatusCode):
                raise SourceError(f"cannot subscribe to [source] scan_counter on {cfg.endpoint}: {handles[0]}")
        except (TimeoutError, OSError, ua.UaError) as exc:
            await self.close()
            raise SourceError(f"cannot subscribe on {cfg.endpoint}: {_describe(exc)}") from None
        except SourceError:
            await self.close()
            raise

    async def read(self) -> Snapshot:
        """The counter, y and u in one Read request (a value with a bad status reads as None)."""
        if self._client is None or self.lost.is_set():
            raise SourceError(f"the connection to {self.config.endpoint} was lost")
        try:
            values = await asyncio.wait_for(self._client.read_attributes(self._nodes), self.config.timeout)
        except (TimeoutError, OSError, ua.UaError) as exc:
            raise SourceError(f"reading from {self.config.endpoint} failed: {_describe(exc)}") from None
        count, y, u = (dv.Value.Value if dv.Value is not None and (dv.StatusCode is None or dv.StatusCode.is_good())
                       else None for dv in values)
        return Snapshot(count, y, u, _seconds(values[1]))

    async def close(self) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        try:
            await asyncio.wait_for(client.disconnect(), self.config.timeout)
        except (TimeoutError, OSError, ua.UaError, RuntimeError):
            pass  # the server is gone already; nothing to close on its side

    # asyncua's subscription handler interface
    def datachange_notification(self, node, val, data) -> None:
        self.wake.set()

    def status_change_notification(self, status) -> None:
        self._mark_lost()

    async def _on_lost(self, exc: Exception) -> None:
        self._mark_lost()

    def _mark_lost(self) -> None:
        self.lost.set()
        self.wake.set()


class Sink:
    """cdmpm's OPC UA server with the outputs of a monitor of the given parts (``[sink]``).

    Outputs: ``Verdict`` (String, empty before the first window), ``Score<Part>`` (Double: the score ``s`` of
    the last window), ``Alarm<Part>`` (Boolean), ``BaselineIndex`` (Double), ``WindowEnd`` (Int64, the last
    window's ``end``, -1 before one), ``LastScan`` (Int64, the last accepted scan count, -1 before one) and
    ``RejectedScans`` (Int64).
    """

    def __init__(self, config: SinkConfig, parts: tuple):
        self.config = config
        self.parts = tuple(parts)
        self._server: Server | None = None
        self._nodes: dict = {}

    async def start(self) -> None:
        server = Server()
        await server.init()
        server.set_endpoint(self.config.endpoint)
        server.set_server_name("cdmpm live monitor")
        # The control network's own security applies; certificates are not configured (docs/live.md).
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(self.config.namespace)
        node_id = lambda name: ua.NodeId(ua.String(name), ua.Int16(idx))  # noqa: E731
        folder = await server.nodes.objects.add_object(node_id("cdmpm"), ua.QualifiedName("cdmpm", idx))
        types = dict(SINK_OUTPUTS)
        for part in self.parts:
            types[output_name("Score", part)] = "Double"
            types[output_name("Alarm", part)] = "Boolean"
        for name, kind in types.items():
            vtype = getattr(ua.VariantType, kind)
            initial = ua.Variant(_initial(kind), vtype)
            node = await folder.add_variable(node_id(name), ua.QualifiedName(name, idx), initial)
            self._nodes[name] = (node, vtype)
        try:
            await server.start()
        except OSError as exc:
            raise ParameterError(f"[sink] endpoint {self.config.endpoint}: cannot listen there ({exc})") from None
        self._server = server

    async def publish(self, values: dict) -> None:
        """Write outputs by name (``{"LastScan": 120, "ScoreSpatial": 0.2}``)."""
        if self._server is None:
            return
        for name, value in values.items():
            node, vtype = self._nodes[name]
            await self._server.write_attribute_value(node.nodeid, ua.DataValue(ua.Variant(value, vtype)))

    async def publish_row(self, row: dict | None) -> None:
        """Write the outputs of one report row (the dict form of :attr:`cdmpm.statedir.StateDir.last_row`)."""
        if row is None:
            return
        values: dict = {"Verdict": row["verdict"], "BaselineIndex": row["baseline_index"], "WindowEnd": row["end"]}
        for part in self.parts:
            values[output_name("Score", part)] = row["s"][part]
            values[output_name("Alarm", part)] = row["alarm"][part]
        await self.publish(values)

    async def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            await server.stop()


def _initial(kind: str):
    return {"String": "", "Double": math.nan, "Boolean": False, "Int64": -1}[kind]


def _counter_request(nodeid) -> ua.MonitoredItemCreateRequest:
    params = ua.MonitoringParameters()
    params.ClientHandle = _COUNTER_HANDLE
    params.SamplingInterval = 0.0
    params.QueueSize = 1  # a wake-up only: the values are read afterwards in one request
    params.DiscardOldest = True
    # StatusValueTimestamp: a rewrite of the same count notifies too, so a repeated counter is seen and rejected.
    params.Filter = ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp)
    item = ua.ReadValueId()
    item.NodeId = nodeid
    item.AttributeId = ua.AttributeIds.Value
    request = ua.MonitoredItemCreateRequest()
    request.ItemToMonitor = item
    request.MonitoringMode = ua.MonitoringMode.Reporting
    request.RequestedParameters = params
    return request


def _seconds(dv) -> float:
    """The source timestamp of a value (else the server's) as POSIX seconds; NaN if it has none."""
    stamp = dv.SourceTimestamp or dv.ServerTimestamp
    if not isinstance(stamp, datetime.datetime):
        return math.nan
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=datetime.UTC)
    return stamp.timestamp()


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
