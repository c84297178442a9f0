"""A DBC of the traffic as it is on the wire for one configuration.

A device type's DBC describes the type once, at node 0 or 1, with the DBC's
own scaling. What travels on a bus is something else: each device's messages
on its own wire ids (its node id put in by the type's addressing), with the
device's own scaling (``signal_ranges`` of the device type and of the device
replace the DBC's scale and offset), and the replies every device of a
payload-addressed type sends on one shared id, told apart by a signal.
Outside tools (``cantools decode``, SavvyCAN, python-can's viewer with a DBC)
need that picture to decode canplug's traffic; :func:`wire_databases` builds
it from a system that is never configured (no bus opened), with cantools' own
objects:

- one message per device and wire id, named ``<device>_<DBC message>``, its
  signals scaled as the device's compiled codec scales them
  (:class:`~canplug.codec.SignalCodec`: scale, offset, minimum, maximum),
  IEEE float signals kept float (``SIG_VALTYPE_``), value tables kept
  (``VAL_``), units and signal comments kept;
- payload-routed messages (MIT: every actuator replies on id 0, its node id
  in ``driver_id``) as one multiplexed message per wire id: the node signal is
  the multiplexer (its value table names the devices), each device a
  multiplexed group of signals named ``<device>_<signal>`` with that device's
  scaling;
- a comment (``CM_ BO_``) on each message saying its role for its device:
  feedback stream of kind reply (answering which command or action),
  broadcast (with its period) or query (by remote frame or by which request,
  its rate), command with or without a reply, request of a query, and each
  action on it with its payload bytes and the lifecycle events that send it;
  ``GenMsgCycleTime`` on broadcasts;
- the sender of each message a node (``BU_``): ``Host`` (canplug) or the
  device;
- a message whose id carries data (id fields: a torque, a mode, fault bits)
  on its wire id with those bits 0, its id fields named in its comment (a
  DBC id is one number: a tool matching ids exactly decodes only the frames
  whose data bits are 0, which a warning says).

A DBC holds one frame id once, so a configuration of several buses (where one
wire id may be used on each) gives one database per bus.

Values decoded with such a DBC are the signal-level values canplug's codecs
decode, before a device type's Python conversion (ODrive's turns to radians,
say), which no DBC can state.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from cantools.database.can import Bus, Database, Message, Node, Signal
from cantools.database.can.formats.dbc import (DbcAttribute, DbcAttributeDefinition,
                                               DbcSpecifics)
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from canplug.codec import SignalCodec
from canplug.dbc import load_dbc
from canplug.device import Device
from canplug.device_parts import Route
from canplug.device_type import DeviceType
from canplug.device_type_spec import FeedbackSpec, LifecycleEvent, ParameterRef
from canplug.errors import ConfigError
from canplug.system import CanSystem

__all__ = ["WireDbc", "wire_database", "wire_databases", "HOST_NODE"]

HOST_NODE = "Host"
"""The DBC node that stands for canplug (the host) as sender and receiver
(``canplug_host`` if a device already has this name)."""

_FLOAT_LIMIT = {32: 3.4028234663852886e38, 64: 1.7976931348623157e308}
_EVENTS: tuple[LifecycleEvent, ...] = ("activate", "deactivate", "watchdog", "fault", "recover")


@dataclass
class WireDbc:
    """The wire-level DBC of one bus: the cantools database and what could
    not be said exactly (a line each)."""

    bus: str
    database: Database
    warnings: list[str] = field(default_factory=list)

    def text(self) -> str:
        """The database as DBC text (cantools' ``as_dbc_string``)."""
        text: str = self.database.as_dbc_string()
        return text


def wire_databases(system: CanSystem) -> list[WireDbc]:
    """One wire-level DBC per bus of ``system``, in configuration order.

    ``system`` need not be (and is best not) configured: only its devices'
    compiled routes are read. Raises :class:`ConfigError` for traffic a DBC
    cannot describe (a payload-routed message that is itself multiplexed)."""
    return [wire_database(system, bus.name) for bus in system.spec.bus_specs]


def wire_database(system: CanSystem, bus: str) -> WireDbc:
    """The wire-level DBC of bus ``bus`` of ``system`` (see the module docstring)."""
    spec = next((b for b in system.spec.bus_specs if b.name == bus), None)
    if spec is None:
        known = [b.name for b in system.spec.bus_specs]
        raise ConfigError(f"expected a bus of the configuration ({', '.join(known)}), found {bus!r}")
    devices = [d for d in system.devices if d.bus == bus]
    host = HOST_NODE if all(d.name != HOST_NODE for d in devices) else "canplug_host"
    builder = _Builder(host)
    shared: dict[int, list[tuple[Device, Route]]] = {}
    for device in devices:
        for route in device.routes():
            if route.shared:
                group = shared.setdefault(route.key, [])
                if not group:
                    builder.placeholder(route.key)  # keep configuration order in the file
                group.append((device, route))
            else:
                builder.add(_device_message(device, route, host, builder))
    for key, members in shared.items():
        builder.put(key, _multiplexed_message(members, host, builder))
    types = sorted({d.device_type.name for d in devices})
    rate = f"{spec.bitrate} bit/s" + (f", CAN FD data {spec.data_bitrate} bit/s"
                                      if spec.fd and spec.data_bitrate else ", CAN FD" if spec.fd else "")
    comment = (f"canplug wire-level DBC of bus {bus} ({spec.interface} {spec.channel}, {rate}): "
               f"{len(devices)} device(s) of type(s) {', '.join(types) or '-'}. One message per "
               f"device and wire id, named <device>_<message>, with each device's own scaling; "
               f"payload-routed messages multiplexed on their node signal, one group per device "
               f"(signals <device>_<signal>). Values are signal-level: before a device type's "
               f"own conversion (units such as turns to radians).")
    database = Database(
        messages=builder.messages(),
        nodes=[Node(host, comment="canplug, the host"),
               *(Node(d.name, comment=f"{d.device_type.name} at node id {d.node_id}")
                 for d in devices)],
        buses=[Bus(bus, comment=comment, baudrate=spec.bitrate,
                   fd_baudrate=(spec.data_bitrate or spec.bitrate) if spec.fd else None)],
        version=_version(),
        dbc_specifics=_fd_bus() if spec.fd else None,
    )
    return WireDbc(bus, database, builder.warnings)


def _fd_bus() -> DbcSpecifics:
    """``BA_ "BusType" "CAN FD"``: what makes cantools write each message's
    ``VFrameFormat`` (``StandardCAN_FD`` for the CAN FD ones)."""
    definition: DbcAttributeDefinition[str] = DbcAttributeDefinition(
        "BusType", default_value="CAN", type_name="STRING")
    return DbcSpecifics(attributes=OrderedDict(BusType=DbcAttribute("CAN FD", definition)),
                        attribute_definitions=OrderedDict(BusType=definition))


def _version() -> str:
    from canplug import __version__

    return f"canplug {__version__} wire-level"


class _Builder:
    """Messages of one bus in order, with unique message names."""

    def __init__(self, host: str) -> None:
        self.host = host
        self._slots: list[int | Message] = []
        self._names: set[str] = set()
        self.warnings: list[str] = []

    def name(self, wanted: str, wire_id: int) -> str:
        """``wanted``, or ``wanted_<wire id>`` if taken (``a_b`` + ``c`` and
        ``a`` + ``b_c`` are both ``a_b_c``)."""
        name = wanted if wanted not in self._names else f"{wanted}_{wire_id:X}"
        self._names.add(name)
        return name

    def add(self, message: Message) -> None:
        self._slots.append(message)

    def placeholder(self, key: int) -> None:
        self._slots.append(key)

    def put(self, key: int, message: Message) -> None:
        self._slots[self._slots.index(key)] = message

    def messages(self) -> list[Message]:
        return [m for m in self._slots if isinstance(m, Message)]


# ---- signals -------------------------------------------------------------------

def _limits(codec: SignalCodec) -> tuple[float | None, float | None]:
    """The signal's physical range; none for a float signal open to every
    value of its width (a DBC's ``[0|0]``)."""
    if codec.is_float:
        widest = _FLOAT_LIMIT[codec.length]
        ends = sorted((-widest * codec.scale + codec.offset, widest * codec.scale + codec.offset))
        if codec.minimum <= ends[0] and codec.maximum >= ends[1]:
            return None, None
    return codec.minimum, codec.maximum


def _signal(original: Signal, codec: SignalCodec, *, name: str, receivers: list[str],
            comment: str | None = None, choices: Mapping[int, str] | None = None,
            is_multiplexer: bool = False, multiplexer_ids: list[int] | None = None,
            multiplexer_signal: str | None = None) -> Signal:
    """A copy of DBC signal ``original`` with the scaling of the device's
    compiled ``codec`` (its bit layout, unit and comment unchanged)."""
    given = codec.choices if choices is None else choices
    table: OrderedDict[int, str | NamedSignalValue] = OrderedDict(sorted(given.items()))
    minimum, maximum = _limits(codec)
    return Signal(
        name=name,
        start=original.start,
        length=original.length,
        byte_order=original.byte_order,
        is_signed=original.is_signed,
        raw_initial=original.raw_initial,
        raw_invalid=original.raw_invalid,
        conversion=BaseConversion.factory(scale=codec.scale, offset=codec.offset,
                                          choices=table or None, is_float=codec.is_float),
        minimum=minimum,
        maximum=maximum,
        unit=original.unit,
        comment=comment if comment is not None else _text(original.comment),
        receivers=receivers,
        is_multiplexer=is_multiplexer,
        multiplexer_ids=multiplexer_ids,
        multiplexer_signal=multiplexer_signal,
    )


def _text(comment: object) -> str | None:
    """A cantools comment (a string, or per-language comments) as one string."""
    if comment is None or isinstance(comment, str):
        return comment
    if isinstance(comment, Mapping):
        for value in comment.values():
            return str(value)
        return None
    return str(comment)


def _dbc_message(device: Device, route: Route) -> Message:
    """The DBC message behind ``route`` (the device type's DBC, as cantools parsed it)."""
    type_spec = device.device_type.spec
    db = load_dbc(type_spec.dbc, encoding=type_spec.dbc_encoding)  # cached: parsed once
    message: Message = db.get_message_by_name(route.codec.name)
    return message


def _directions(device: Device, route: Route, host: str) -> tuple[list[str], list[str]]:
    """(senders, receivers) of ``route`` for ``device``: the device sends its
    feedback; the host sends commands, actions and query requests."""
    device_sends = any(s.route is route for s in device.streams)
    host_sends = (any(c.route is route for c in device.command_messages)
                  or any(a.route is route for a in device.actions.values())
                  or any(q.request is route for q in device.queries))
    senders = [device.name] if device_sends else []
    if host_sends:
        senders.append(host)
    receivers = [n for n in (host, device.name) if n not in senders] or [host]
    return senders, receivers


def _cycle_time_ms(device: Device, route: Route) -> int | None:
    """``GenMsgCycleTime`` of a broadcast (whole milliseconds, at least 1)."""
    periods = [s.period_ns for s in device.streams
               if s.route is route and s.kind == "broadcast" and s.period_ns]
    if not periods:
        return None
    return max(1, round(min(periods) / 1e6))


def _device_message(device: Device, route: Route, host: str, builder: _Builder) -> Message:
    original = _dbc_message(device, route)
    senders, receivers = _directions(device, route, host)
    signals = []
    for name, codec in route.codec.signals.items():
        if name in route.codec.id_fields:
            continue  # in the id: said in the comment
        source = original.get_signal_by_name(name)  # its own multiplexing, if any, is kept
        signals.append(_signal(source, codec, name=name, receivers=receivers,
                               is_multiplexer=source.is_multiplexer,
                               multiplexer_ids=source.multiplexer_ids,
                               multiplexer_signal=source.multiplexer_signal))
    roles = _roles(device, route)
    comment = (f"{device.name} ({device.device_type.name}, node id {device.node_id}), "
               f"{route.codec.name} of its DBC on wire id 0x{route.wire_id:X}: {'; '.join(roles)}.")
    if route.codec.id_fields:
        comment += f" Id fields: {_id_fields(route)}."
    if route.free_mask:
        data = [n for n in route.codec.id_fields if _field_mask(route, n) & route.free_mask]
        builder.warnings.append(
            f"device {device.name!r}: {route.codec.name} carries data in its id (bits "
            f"0x{route.free_mask:X}: {', '.join(data)}); the DBC gives "
            f"it on wire id 0x{route.wire_id:X}, those bits 0, so a tool matching ids exactly "
            f"decodes only its frames whose data bits are 0")
    return Message(
        frame_id=route.wire_id,
        name=builder.name(f"{device.name}_{route.codec.name}", route.wire_id),
        length=route.codec.length,
        signals=signals,
        comment=comment,
        senders=senders,
        cycle_time=_cycle_time_ms(device, route),
        is_extended_frame=route.extended,
        is_fd=route.fd,
    )


def _multiplexed_message(members: Sequence[tuple[Device, Route]], host: str,
                         builder: _Builder) -> Message:
    """One message for every device on a payload-routed wire id: the node
    signal multiplexes one group of signals per device."""
    first_device, first_route = members[0]
    original = _dbc_message(first_device, first_route)
    node_signal = first_route.node_signal
    assert node_signal is not None  # a shared route has one
    if original.is_multiplexed():
        raise ConfigError(
            f"device type {first_device.device_type.name!r}: message {original.name} is "
            f"payload-routed on signal {node_signal!r} and multiplexed in its DBC; a wire-level "
            f"DBC multiplexes it on the node signal, and cannot nest its own multiplexer")
    node_codec = first_route.codec.signals[node_signal]
    selectors: dict[int, str] = {}
    groups: list[Signal] = []
    senders: list[str] = []
    receivers: set[str] = set()
    comments: list[str] = []
    signal_names: set[str] = {node_signal}
    for device, route in members:
        if type(device.device_type).node_id_of is not DeviceType.node_id_of:
            builder.warnings.append(
                f"device type {device.device_type.name!r} tells its nodes apart on wire id "
                f"0x{route.wire_id:X} by its own node_id_of(); the wire-level DBC multiplexes "
                f"{route.codec.name} on signal {node_signal!r}, which may not be how it does")
        raw, clamped = node_codec.to_raw(float(device.node_id))
        if clamped or node_codec.from_raw(raw & node_codec.mask) != device.node_id:
            raise ConfigError(
                f"device {device.name!r}: node id {device.node_id} is not a value signal "
                f"{route.codec.name}.{node_signal} can hold ({node_codec.minimum:g} to "
                f"{node_codec.maximum:g}, scale {node_codec.scale:g})")
        selector = raw & node_codec.mask
        selectors[selector] = device.name
        device_senders, device_receivers = _directions(device, route, host)
        senders.extend(s for s in device_senders if s not in senders)
        receivers.update(device_receivers)
        for name, codec in route.codec.signals.items():
            if name == node_signal:
                continue
            wanted = f"{device.name}_{name}"
            signal_name = wanted if wanted not in signal_names else f"{wanted}_{device.node_id}"
            signal_names.add(signal_name)
            base = _text(original.get_signal_by_name(name).comment)
            groups.append(_signal(
                original.get_signal_by_name(name), codec, name=signal_name,
                receivers=device_receivers,
                comment=f"{name} of {device.name} ({node_signal}={device.node_id})"
                        + (f": {base}" if base else ""),
                multiplexer_ids=[selector], multiplexer_signal=node_signal))
        comments.append(f"{node_signal}={device.node_id}: {device.name} "
                        f"({device.device_type.name}): {'; '.join(_roles(device, route))}")
    selector_signal = _signal(
        original.get_signal_by_name(node_signal), node_codec, name=node_signal,
        receivers=sorted(receivers), choices=selectors, is_multiplexer=True,
        comment=f"node id of the device the frame is from or for (payload addressing): "
                f"{', '.join(f'{k} {v}' for k, v in sorted(selectors.items()))}")
    comment = (f"{original.name} of every device on wire id 0x{first_route.wire_id:X}, told apart "
               f"by signal {node_signal} (payload addressing; one multiplexed group per device, "
               f"signals <device>_<signal>). " + ". ".join(comments) + ".")
    return Message(
        frame_id=first_route.wire_id,
        name=builder.name(original.name, first_route.wire_id),
        length=first_route.codec.length,
        signals=[selector_signal, *groups],
        comment=comment,
        senders=senders,
        is_extended_frame=first_route.extended,
        is_fd=first_route.fd,
    )


# ---- roles ---------------------------------------------------------------------

def _number(value: float) -> str:
    return f"{value:g}"


def _values(values: Mapping[str, float | ParameterRef]) -> str:
    return ", ".join(f"{k}={v.parameter} (parameter)" if isinstance(v, ParameterRef)
                     else f"{k}={_number(v)}" for k, v in values.items())


def _field_mask(route: Route, name: str) -> int:
    """The bits of id field ``name`` of ``route`` in its id."""
    sig = route.codec.signals[name]
    return ((1 << sig.length) - 1) << sig.shift


def _id_fields(route: Route) -> str:
    """The id fields of a route, for its comment: bits, scaling, and the
    value of each fixed one (the route's wire id has it)."""
    out = []
    for name in route.codec.id_fields:
        sig = route.codec.signals[name]
        top, low = sig.shift + sig.length - 1, sig.shift
        mask = _field_mask(route, name)
        if mask & route.free_mask:
            scaling = "" if (sig.scale, sig.offset) == (1, 0) else \
                f", scale {_number(sig.scale)}, offset {_number(sig.offset)}"
            out.append(f"{name} bits {top}..{low} (data{scaling})")
        else:
            out.append(f"{name} bits {top}..{low} = {(route.wire_id & mask) >> low}")
    return "; ".join(out)


def _hex(payload: bytes) -> str:
    return " ".join(f"{b:02X}" for b in payload) or "(no data)"


def _rate(rate_hz: float | None, once: str) -> str:
    return once if rate_hz is None else f"{_number(rate_hz)} Hz"


def _answered_by(device: Device, stream: str) -> list[str]:
    type_spec = device.device_type.spec
    out = [f"command {n}" for n, c in type_spec.commands.items() if c.reply == stream]
    out += [f"action {n}" for n, a in type_spec.actions.items() if a.reply == stream]
    return out


def _stream_role(device: Device, name: str, spec: FeedbackSpec, period_ns: int | None) -> str:
    match = f", frames whose {_values(spec.match)}" if spec.match else ""
    health = "" if device.device_type.spec.stream_counts_for_health(name) else \
        ", diagnostic (not in the device's health)"
    if spec.kind == "reply":
        by = _answered_by(device, name)
        return (f"feedback stream {name} (kind reply: the answer to "
                f"{', '.join(by) or 'nothing the host sends'}){match}{health}")
    if spec.kind == "broadcast":
        period = (f"every {period_ns / 1e6:g} ms" if period_ns else "on its own timer")
        return f"feedback stream {name} (kind broadcast: sent by the device {period}){match}{health}"
    if spec.kind == "event":
        return f"feedback stream {name} (kind event: sent by the device when it happens){match}"
    how = ("by a remote (RTR) frame on this id" if spec.remote else
           f"by a {spec.request} frame ({_values(spec.payload) or 'no values'})")
    rate = _rate(spec.rate_hz, "once, at activation")
    return (f"feedback stream {name} (kind query: asked {how}, {rate}, timeout "
            f"{_number(spec.timeout_ms)} ms, {spec.retries} retries){match}{health}")


def _events(device: Device, action: str) -> list[str]:
    type_spec = device.device_type.spec
    return [f"on {e}" for e in _EVENTS if action in type_spec.actions_for(e)]


def _roles(device: Device, route: Route) -> list[str]:
    """What ``route``'s message is for ``device``, one phrase per role."""
    type_spec = device.device_type.spec
    roles: list[str] = []
    for stream in device.streams:
        if stream.route is route:
            roles.append(_stream_role(device, stream.name, type_spec.feedback[stream.name],
                                      stream.period_ns))
    for query in device.queries:
        if query.request is route:
            roles.append(f"request of query {query.name} ({_values(query.payload) or 'no values'}"
                         f"), answered by {query.stream.route.codec.name}")
    for command in device.command_messages:
        if command.route is route:
            reply = (f"with reply {command.reply.name}" if command.reply is not None
                     else "without reply (fire and forget)")
            rate = _rate(command.rate_hz, "every cycle the device is commanded")
            interfaces = ", ".join(f"{local} -> {signal}" for local, signal in command.interfaces.items())
            fixed = f"; fixed {_values(command.fixed)}" if command.fixed else ""
            roles.append(f"command {command.name} {reply}, {rate} (interfaces {interfaces or '-'}"
                         f"{fixed})")
    for name, action in device.actions.items():
        if action.route is not route:
            continue
        action_spec = type_spec.actions[name]
        what = (f"raw payload {_hex(action.payload)}" if action_spec.raw is not None
                else f"{_values(action_spec.signals) or 'all signals 0'} (payload {_hex(action.payload)})")
        extra = _events(device, name)
        if action.reply is not None:
            extra.append(f"answered on {action.reply.name}")
        roles.append(f"action {name}: {what}" + (f", {', '.join(extra)}" if extra else ""))
    return roles or ["a message of the device type (no role)"]
