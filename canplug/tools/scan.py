"""Discovery: which node ids of a device type answer on a bus.

For each node id in turn, the device of that type at that node id is built
(:func:`~canplug.device_build.build_device`, the same routes and codecs a running
system uses) and probed, by the one rule that never moves anything:

- **its query streams, each asked once**: the request frame of each query
  (a remote frame on the response's id, or the request message with its
  payload), nothing else: never a command, never an action;
- **its broadcasts**: a frame of any of its broadcast streams heard in its
  window counts as much as an answer.

Its window closes when every query has its answer and every broadcast has
been heard, else ``timeout`` after the probes went out. A node id is *found*
when any frame of it (an answer or a broadcast, on its own wire ids; on a
payload-routed id, carrying its node id) arrived in its window; what those
frames said is decoded through the device's own streams (the device type's
conversions included) and reported: the state interfaces, the streams that
answered, and the firmware version where the type has one (its state
interfaces named ``firmware_*``, joined with dots: ODrive's version query,
the power board's firmware query).

A device type with neither a query nor a broadcast has nothing to probe and
is refused (:class:`~canplug.errors.ConfigError`). A query whose request
message is also one of the type's commands or actions is not sent (a read
that shares a frame with a write): it is named in
:attr:`ScanResult.skipped_queries`.

Nodes are probed one after the other, so the answers of one cannot be taken
for another's even when their address spaces overlap (``offset`` addressing
over a range wider than the ids' spacing): a node is *found* only when no
frame in its window was malformed for it, and a frame on a wire id of a
node found before (its address space) is no evidence for a later one. A node
heard but not taken is named in :attr:`ScanResult.doubtful`, with why. A node
absent costs its full timeout.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
from pydantic import ValidationError

from canplug.bus import CanBus, RxHandler, route_key
from canplug.bus_open import check_bus_arguments, open_python_can_bus
from canplug.clock import Clock, MonotonicClock
from canplug.config_model import BusSpec, DeviceSpec
from canplug.device import Device
from canplug.device_parts import Route
from canplug.device_build import build_device
from canplug.device_type import DeviceType
from canplug.errors import ConfigError, TransportError

__all__ = ["NodeReport", "ScanResult", "parse_nodes", "parse_bus", "probe_devices", "probe_frames",
           "scan", "scan_bus", "scan_types", "firmware_version", "MAX_NODES"]

MAX_NODES = 4096
"""Most node ids one scan probes (each absent one costs its timeout)."""

_POLL_NS = 1_000_000  # how often the receive queue is drained while a window is open
_SEND_TIMEOUT_S = 0.05


@dataclass
class NodeReport:
    """What one node id that answered reported."""

    node_id: int
    answered: list[str]
    """Its query streams that answered."""
    heard: list[str]
    """Its other streams (broadcasts) whose frames came."""
    state: dict[str, float]
    """The state interfaces its frames set (local names, ``position``), decoded
    and converted as a running system would."""
    firmware: str | None
    """``major.minor.patch`` from its ``firmware_*`` state interfaces, if the type has them."""
    malformed: int = 0
    """Frames on its ids that did not decode."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"node_id": self.node_id, "answered": self.answered, "heard": self.heard,
                "firmware": self.firmware, "state": self.state, "malformed": self.malformed}


@dataclass
class ScanResult:
    """A scan: the type, the node ids probed, those found, and what went out."""

    device_type: str
    nodes: list[int]
    found: list[NodeReport] = field(default_factory=list)
    frames_sent: int = 0
    send_failures: int = 0
    skipped_queries: list[str] = field(default_factory=list)
    last_error: str | None = None
    doubtful: list[tuple[int, str]] = field(default_factory=list)
    """Node ids heard but not taken, each with why (frames that did not
    decode as that node's: another node's frames on ids its address space
    shares)."""
    withheld: list[int] = field(default_factory=list)
    """Node ids some of whose probes were not sent: they are another scanned
    type's command or action frames (which could move an actuator)."""
    not_scanned: str | None = None
    """Why the type was not scanned at all (scanning every type), if it was not."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"type": self.device_type, "nodes_probed": len(self.nodes),
                "found": [n.as_dict() for n in self.found], "frames_sent": self.frames_sent,
                "send_failures": self.send_failures, "skipped_queries": self.skipped_queries,
                "doubtful": [{"node_id": n, "why": why} for n, why in self.doubtful],
                "withheld": self.withheld, "not_scanned": self.not_scanned}


_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


def parse_nodes(text: str) -> list[int]:
    """``0-63``, ``3``, ``1,3,8-15``: the node ids, ascending, each once.
    :class:`ValueError` (``expected ..., found ...``) otherwise."""
    nodes: set[int] = set()
    for part in text.split(","):
        match = _RANGE.match(part)
        if match is None:
            raise ValueError(f"expected node ids such as 0-63 or 1,3,8-15, found {text!r}")
        first = int(match.group(1))
        last = int(match.group(2)) if match.group(2) is not None else first
        if last < first:
            raise ValueError(f"expected a range low-high with low <= high, found {part.strip()!r}")
        if last - first >= MAX_NODES or len(nodes) + last - first >= MAX_NODES:
            raise ValueError(f"expected at most {MAX_NODES} node ids, found more in {text!r}")
        nodes.update(range(first, last + 1))
    return sorted(nodes)


def _option_value(text: str) -> Any:
    """An option's value as python-can wants it: true/false, a number, else text."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_bus(text: str) -> BusSpec:
    """``INTERFACE:CHANNEL[@BITRATE][,KEY=VALUE...]`` (``socketcan:can0@500000``,
    ``virtual:test``, ``udp_multicast:ff11::1,port=43219``, ``pcan:PCAN_USBBUS1,
    bitrate=250000``; bitrate 1 Mbit/s by default) as a bus named ``scan``:
    each ``KEY=VALUE`` a python-can option (``fd``, ``data_bitrate`` and
    ``bitrate`` its own). A channel of digits only is a number (``kvaser:0``).
    :class:`ValueError` naming what is wrong otherwise."""
    interface, colon, rest = text.partition(":")
    if not colon or not interface or not rest:
        raise ValueError(f"expected INTERFACE:CHANNEL[@BITRATE][,KEY=VALUE...] (e.g. "
                         f"socketcan:can0@1000000), found {text!r}")
    head, *pairs = rest.split(",")
    channel_text, at, bitrate_text = head.rpartition("@")
    if not at or not bitrate_text.isdigit():
        channel_text, bitrate_text = head, ""
    if not channel_text:
        raise ValueError(f"expected a channel after {interface + ':'!r}, found {text!r}")
    channel: str | int = int(channel_text) if channel_text.isdigit() else channel_text
    values: dict[str, Any] = {"name": "scan", "interface": interface, "channel": channel}
    if bitrate_text:
        values["bitrate"] = int(bitrate_text)
    options: dict[str, Any] = {}
    for pair in pairs:
        key, equals, value = pair.partition("=")
        key = key.strip()
        if not equals or not key:
            raise ValueError(f"expected options as KEY=VALUE after the channel (port=43219), "
                             f"found {pair!r} in {text!r}")
        if key in ("interface", "channel"):
            raise ValueError(f"expected the {key} before the options, not as {pair!r}")
        if key in ("bitrate", "fd", "data_bitrate"):
            if key == "bitrate" and bitrate_text:
                raise ValueError(f"expected one bitrate, found @{bitrate_text} and {pair!r}")
            values[key] = _option_value(value.strip())
        else:
            options[key] = _option_value(value.strip())
    values["options"] = options
    try:
        spec = BusSpec.model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "bus"
        raise ValueError(f"{where}: {str(first['msg']).removeprefix('Value error, ')}") from None
    problem = check_bus_arguments(spec.interface, spec.channel, spec.bitrate, dict(spec.options),
                                  spec.fd, spec.data_bitrate)
    if problem is not None:
        raise ValueError(problem.message)
    return spec


def firmware_version(device: Device) -> str | None:
    """The device's firmware version, from its state interfaces named
    ``firmware_*`` in the type's order (``0.6.11``), when all are known."""
    values = [device.state[name] for name in device.state_specs if name.startswith("firmware_")]
    if not values or not all(math.isfinite(v) for v in values):
        return None
    return ".".join(str(int(v)) if float(v).is_integer() else f"{v:g}" for v in values)


def _writes(device: Device) -> set[int]:
    """Route keys of what the device type writes: commands and actions."""
    keys = {c.route.key for c in device.command_messages}
    keys.update(a.route.key for a in device.actions.values())
    return keys


def probe_frames(device: Device) -> tuple[list[can.Message], list[str]]:
    """The frames that probe ``device``: each query's request, once (a
    remote frame, or a data frame of a request message that is neither a
    command nor an action of the type); and the queries left out."""
    writes = _writes(device)
    frames: list[can.Message] = []
    skipped: list[str] = []
    for query in device.queries:
        if query.request is not None and query.request.key in writes:
            skipped.append(query.name)
            continue
        frames.append(device.query_message(query))
    return frames, skipped


def probe_devices(device_type: DeviceType, nodes: Sequence[int], bus: BusSpec) -> list[Device]:
    """The device of ``device_type`` at each node id, built as a system would
    build it; :class:`ConfigError` when the type has nothing to probe, or a
    node id its addressing cannot carry (key path ``--nodes``)."""
    devices: list[Device] = []
    for node in nodes:
        spec = DeviceSpec(name=f"node{node}", type=device_type.name, node_id=node)
        try:
            devices.append(build_device(spec, device_type, bus=bus, probing=True))
        except ConfigError as exc:
            if exc.key_path == "node_id":
                raise ConfigError(f"--nodes: node id {node}: {exc.message}") from None
            raise
    if devices:
        first = devices[0]
        frames, _ = probe_frames(first)
        if not frames and not any(s.kind == "broadcast" for s in first.streams):
            queries = "its queries share a frame with a command or action" if first.queries \
                else "no query stream"
            raise ConfigError(
                f"device type {device_type.name!r} has nothing to probe: {queries} and no "
                f"broadcast; a scan sends only query requests and remote frames, never a command "
                f"or an action (which could move an actuator)")
    return devices


class _Dispatch:
    """One observer per wire id of any probed node, handing each frame to
    the handler of the node whose window is open (others: unknown)."""

    def __init__(self) -> None:
        self.handlers: dict[int, RxHandler] = {}

    def observer(self, key: int) -> RxHandler:
        def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
            handler = self.handlers.get(key)
            return False if handler is None else handler(msg, now_ns, skipped)

        return handle


def _node_handlers(device: Device) -> dict[int, RxHandler]:
    """The device's frame handlers by route key; on a payload-routed id,
    only frames carrying its node id reach it."""
    out: dict[int, RxHandler] = {}
    for route, handler in device.rx_routes():
        out[route.key] = _own_node(device, route, handler) if route.shared else handler
    return out


def _own_node(device: Device, route: Route, handler: RxHandler) -> RxHandler:
    node_of = device.device_type.node_id_of
    codec = route.codec
    signal = route.node_signal
    assert signal is not None

    def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
        if node_of(bytes(msg.data), codec, signal) != device.node_id:
            return False
        return handler(msg, now_ns, skipped)

    return handle


def _complete(device: Device) -> bool:
    return all(s.rx > 0 for s in device.streams if s.kind in ("query", "broadcast"))


def scan(bus: CanBus, devices: Sequence[Device], *, timeout_ns: int, clock: Clock,
         idle: Callable[[], object] | None = None,
         on_found: Callable[[NodeReport], object] | None = None,
         withhold: frozenset[int] = frozenset()) -> ScanResult:
    """Probe each of ``devices`` (one device type, one per node id) in turn
    on ``bus`` (see the module docstring); ``timeout_ns`` is each node's
    window after its probes went out. ``idle`` runs between drains of the
    receive queue (an inline simulator); ``on_found`` is told of each node
    found as it is. A probe on a route key of ``withhold`` (another type's
    command or action id, when several types are scanned) is not sent: it
    is named in :attr:`ScanResult.withheld`."""
    if not devices:
        return ScanResult("", [])
    result = ScanResult(devices[0].device_type.name, [d.node_id for d in devices])
    dispatch = _Dispatch()
    keys: dict[int, Route] = {}
    for device in devices:
        for route, _ in device.rx_routes():
            keys.setdefault(route.key, route)
    for key, route in keys.items():
        if route.free_mask:  # data in its id: heard by its address bits
            bus.add_masked_observer(route.wire_id, route.extended, route.key_mask,
                                    dispatch.observer(key))
        else:
            bus.add_observer(route.wire_id, route.extended, dispatch.observer(key))
    try:
        return _probe_each(bus, devices, result, dispatch, keys, timeout_ns=timeout_ns, clock=clock,
                           idle=idle, on_found=on_found, withhold=withhold)
    finally:  # the bus may scan another type next
        for route in keys.values():
            if route.free_mask:
                bus.remove_masked_observer(route.wire_id, route.extended, route.key_mask)
            else:
                bus.remove_observer(route.wire_id, route.extended)


def _probe_each(bus: CanBus, devices: Sequence[Device], result: ScanResult, dispatch: _Dispatch,
                keys: dict[int, Route], *, timeout_ns: int, clock: Clock,
                idle: Callable[[], object] | None,
                on_found: Callable[[NodeReport], object] | None,
                withhold: frozenset[int]) -> ScanResult:
    """:func:`scan`'s probing, node by node, its observers in place."""
    taken: set[int] = set()  # the wire ids of the nodes found so far: no evidence for another
    for device in devices:
        frames, skipped = probe_frames(device)
        if device is devices[0]:
            result.skipped_queries = skipped
        if withhold:
            kept = [f for f in frames if route_key(f.arbitration_id, f.is_extended_id) not in withhold]
            if len(kept) < len(frames):
                result.withheld.append(device.node_id)
            frames = kept
        dispatch.handlers = {key: handler for key, handler in _node_handlers(device).items()
                             if key not in taken or keys[key].shared}
        malformed_before = bus.counters.malformed + bus.counters.dispatch_errors
        for frame in frames:
            if bus.send(frame, _SEND_TIMEOUT_S):
                result.frames_sent += 1
            else:
                result.send_failures += 1
                result.last_error = bus.last_error
        deadline = clock.now_ns() + timeout_ns
        while True:
            if idle is not None:
                idle()
            bus.poll_rx(1024, _POLL_NS)
            if _complete(device):
                break
            now = clock.now_ns()
            if now >= deadline:
                break
            clock.sleep_until(min(deadline, now + _POLL_NS))
        dispatch.handlers = {}
        heard = [s for s in device.streams if s.rx > 0]
        malformed = device.malformed + device.feedback_errors
        if not heard and not malformed:
            continue
        if malformed:  # another node's frames on ids of this one's: not this node talking
            result.doubtful.append((device.node_id, f"{malformed} frame(s) on its ids did not "
                                                    f"decode as its own"))
            continue
        report = NodeReport(
            node_id=device.node_id,
            answered=[s.name for s in heard if s.kind == "query"],
            heard=[s.name for s in heard if s.kind != "query"],
            state={k: v for k, v in device.state.items() if math.isfinite(v)},
            firmware=firmware_version(device),
            malformed=bus.counters.malformed + bus.counters.dispatch_errors - malformed_before)
        result.found.append(report)
        taken.update(key for key in device.claimed_ids if key not in keys or not keys[key].shared)
        if on_found is not None:
            on_found(report)
    return result


def _open(bus_spec: BusSpec, clock: Clock) -> CanBus:
    raw = open_python_can_bus(interface=bus_spec.interface, channel=bus_spec.channel,
                              bitrate=bus_spec.bitrate, options=dict(bus_spec.options),
                              fd=bus_spec.fd, data_bitrate=bus_spec.data_bitrate)
    return CanBus(raw, name=bus_spec.name, clock=clock, bitrate=bus_spec.bitrate)


def scan_bus(device_type: DeviceType, bus_spec: BusSpec, nodes: Sequence[int], *,
             timeout_s: float, clock: Clock | None = None,
             idle: Callable[[], object] | None = None,
             on_found: Callable[[NodeReport], object] | None = None,
             on_open: Callable[[CanBus], object] | None = None) -> ScanResult:
    """Open ``bus_spec``, :func:`scan` the node ids ``nodes`` of
    ``device_type``, close it. Raises :class:`ConfigError` (nothing to
    probe, a node id out of reach) before anything is opened, and
    :class:`~canplug.errors.TransportError` when the bus cannot open or not
    one probe went out. ``on_open`` is given the bus before the first probe
    (``--record`` taps it)."""
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ConfigError(f"--timeout-ms: expected a timeout > 0, found {timeout_s * 1e3:g} ms")
    devices = probe_devices(device_type, nodes, bus_spec)
    clock = clock if clock is not None else MonotonicClock()
    bus = _open(bus_spec, clock)
    try:
        if on_open is not None:
            on_open(bus)
        result = scan(bus, devices, timeout_ns=round(timeout_s * 1e9), clock=clock, idle=idle,
                      on_found=on_found)
    finally:
        bus.close()
    if result.frames_sent == 0 and result.send_failures:
        raise TransportError(f"bus {bus_spec.interface}:{bus_spec.channel}: no probe frame went "
                             f"out: {result.last_error or 'the bus refused every frame'}")
    return result


def scan_types(device_types: Sequence[DeviceType], bus_spec: BusSpec, nodes: Sequence[int], *,
               timeout_s: float, clock: Clock | None = None,
               idle: Callable[[], object] | None = None,
               on_found: Callable[[str, NodeReport], object] | None = None,
               on_open: Callable[[CanBus], object] | None = None) -> list[ScanResult]:
    """Scan ``nodes`` for each of ``device_types`` in turn on one bus (what
    ``canplug scan`` does without ``--type``): a type with nothing to probe,
    or whose addressing cannot carry the node ids, is not scanned (its
    result's :attr:`~ScanResult.not_scanned` says why). Never moving
    anything holds across types: a probe whose id is any other type's
    command or action id, at any of the node ids, is withheld.
    :class:`~canplug.errors.TransportError` when the bus cannot open, or
    no probe of any type went out."""
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ConfigError(f"--timeout-ms: expected a timeout > 0, found {timeout_s * 1e3:g} ms")
    probes: list[tuple[DeviceType, list[Device] | None, str | None]] = []
    writes: dict[str, set[int]] = {}
    for device_type in device_types:
        try:
            devices = probe_devices(device_type, nodes, bus_spec)
        except ConfigError as exc:
            probes.append((device_type, None, exc.message))
            devices = []
            for node in nodes:  # its writes still count, where it can be addressed
                try:
                    devices.append(build_device(DeviceSpec(name=f"node{node}", type=device_type.name,
                                                           node_id=node), device_type, bus=bus_spec))
                except ConfigError:
                    continue
        else:
            probes.append((device_type, devices, None))
        writes[device_type.name] = {key for d in devices for key in _writes(d)}
    clock = clock if clock is not None else MonotonicClock()
    bus = _open(bus_spec, clock)
    results: list[ScanResult] = []
    try:
        if on_open is not None:
            on_open(bus)
        for device_type, probed, why in probes:
            if probed is None:
                result = ScanResult(device_type.name, list(nodes))
                result.not_scanned = why
                results.append(result)
                continue
            others = frozenset(k for name, keys in writes.items() if name != device_type.name
                               for k in keys)

            def found(report: NodeReport, name: str = device_type.name) -> None:
                if on_found is not None:
                    on_found(name, report)

            result = scan(bus, probed, timeout_ns=round(timeout_s * 1e9), clock=clock, idle=idle,
                          on_found=found, withhold=others)
            results.append(result)
    finally:
        bus.close()
    if not any(r.frames_sent for r in results) and any(r.send_failures for r in results):
        error = next(r.last_error for r in results if r.send_failures)
        raise TransportError(f"bus {bus_spec.interface}:{bus_spec.channel}: no probe frame went "
                             f"out: {error or 'the bus refused every frame'}")
    return results
