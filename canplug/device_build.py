"""Building a device: a device type and a configuration entry compiled once
into a run-time :class:`~canplug.device.Device`: its codecs (with the
signal ranges of the type and the config), routes, streams and their
freshness, commands, actions and fault monitors. The only module of the
device layer that touches pydantic models and cantools objects; it runs when
a system is built (and for ``canplug check``), never per frame."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from canplug.addressing import (NodeIdField, PayloadSignal, is_shared, node_bits,
                                node_id_field, wire_id)
from canplug.bus import route_key
from canplug.codec import ID_BYTES, MessageCodec, closest_names, compile_message
from canplug.config_model import BusSpec, DeviceSpec, SystemSpec
from canplug.dbc import load_dbc
from canplug.device import Device
from canplug.device_parts import ROUTE_KEY_BITS, Action, Command, FieldRoute, Query, Route, RxStream
from canplug.device_type import DeviceType
from canplug.device_type_spec import (ActionSpec, AddressingSpec, CommandInterfaceSpec,
                                      DeviceTypeSpec, IdFieldSpec, ParameterRef, PolicySpec,
                                      SignalRange, StateInterfaceSpec)
from canplug.errors import ConfigError, DbcError, DeviceTypeError, EncodeError, exception_text
from canplug.fault_monitor import FaultMonitor
from canplug.freshness import Freshness
from canplug.wire_ids import check_wire_ids

__all__ = ["build_device", "build_devices", "check_device_type", "interface_unit", "normal_unit",
           "JOINT_UNITS"]

JOINT_UNITS: dict[str, str] = {"position": "rad", "velocity": "rad/s", "effort": "N·m"}
"""The units of a joint's position, velocity and effort interfaces, as
ros2_control and canplug's interface contract have them."""

_UNIT_SPELLINGS = {"degc": "°C", "deg c": "°C", "c": "°C", "°c": "°C", "celsius": "°C",
                   "n.m": "N·m", "nm": "N·m", "n*m": "N·m", "n m": "N·m", "n-m": "N·m",
                   "m/s2": "m/s²", "m/s^2": "m/s²", "rad/s2": "rad/s²", "rad/s^2": "rad/s²",
                   "n.m/rad": "N·m/rad", "nm/rad": "N·m/rad", "n.m.s/rad": "N·m·s/rad",
                   "nms/rad": "N·m·s/rad", "n.m*s/rad": "N·m·s/rad", "volt": "V", "v": "V",
                   "amp": "A", "a": "A", "pct": "%", "percent": "%"}


def normal_unit(unit: str | None) -> str | None:
    """A DBC unit as people write it: ``degC`` -> ``°C``, ``N.m`` -> ``N·m``,
    ``m/s2`` -> ``m/s²``; an empty one is ``None``."""
    if unit is None or not unit.strip():
        return None
    text = unit.strip()
    return _UNIT_SPELLINGS.get(text.lower(), text)


def interface_unit(local: str, declared: str | None, scope: str, signal_unit: str | None, *,
                   scaled: bool = False) -> str | None:
    """An interface's unit: the one its device type declares, else ``rad``,
    ``rad/s``, ``N·m`` for a joint's position, velocity, effort (canplug's
    contract, whatever the DBC's signal is in: an ODrive's turns are
    converted), else the DBC signal's unit, unless the interface scales it
    (then it is not known)."""
    if declared is not None:
        return normal_unit(declared)
    if scope == "joint" and local in JOINT_UNITS:
        return JOINT_UNITS[local]
    return None if scaled else normal_unit(signal_unit)


_NEVER_NS = 1 << 62  # a timeout that never expires (a query asked once stays fresh)

# J1939 (a DBC message of VFrameFormat J1939PG): the priority is data of the id, the
# DBC's value sent by default, any value received (J1939 receivers ignore it)
_J1939_PRIORITY = IdFieldSpec(lsb=26, width=3)


class _Layout:
    """How one message's frames carry their id in one direction: the
    addressing, the id fields, and from them the wire id (every address bit)
    and the bits of data."""

    __slots__ = ("addressing", "fields", "wire", "free_mask", "defaults", "key")

    def __init__(self, addressing: AddressingSpec, fields: dict[str, IdFieldSpec], wire: int,
                 free_mask: int, defaults: tuple[tuple[str, float], ...], key: object) -> None:
        self.addressing = addressing
        self.fields = fields
        self.wire = wire
        self.free_mask = free_mask
        self.defaults = defaults
        self.key = key
        """What two directions share a route by, and devices a codec: the same
        addressing, the same fields (by value)."""


class _Compiler:
    """Compiles one device's messages once each, with their signal ranges."""

    def __init__(self, spec: DeviceSpec, device_type: DeviceType, bus: BusSpec,
                 cache: dict[object, object] | None = None) -> None:
        type_spec = device_type.spec
        self.type_spec = type_spec
        self.device_type = device_type
        self.bus = bus
        self.type_name = type_spec.name
        dbc_key = ("dbc", str(type_spec.dbc), type_spec.dbc_encoding)
        db = None if cache is None else cache.get(dbc_key)
        if db is None:
            db = load_dbc(type_spec.dbc, encoding=type_spec.dbc_encoding)  # resolves the path: stat calls
            if cache is not None:
                cache[dbc_key] = db
        self.db: Any = db
        self.cache = cache
        self.own_ranges = bool(spec.signal_ranges)
        self.source = str(type_spec.dbc)
        self.node_id = spec.node_id
        self.spec = spec
        self.device_name = spec.name  # names its streams and faults in the log
        self.ranges: dict[str, dict[str, SignalRange]] = {}
        # the device type's ranges are the plugin's business; the config's are the user's,
        # and their errors carry the key path of the config
        type_key = ("type ranges", id(device_type))
        known = None if cache is None else cache.get(type_key)
        if isinstance(known, dict):  # the type's own: checked with its first device
            self.ranges = {message: dict(ranges) for message, ranges in known.items()}
        else:
            self._take_ranges("type", type_spec.signal_ranges)
            if cache is not None:
                cache[type_key] = {message: dict(ranges) for message, ranges in self.ranges.items()}
        self._take_ranges("config", spec.signal_ranges)
        self.addressing: dict[str, AddressingSpec] = {}
        """The device's own addressing of a message, over the type's."""
        used = type_spec.messages_used() if spec.message_addressing else set()
        for message, own in spec.message_addressing.items():
            if message not in used:
                raise ConfigError(f"message_addressing: expected a message the device type "
                                  f"uses ({sorted(used)}), found {message!r}",
                                  key_path=f"message_addressing.{message}")
            self.addressing[message] = own
        self.routes: dict[tuple[str, bool], Route] = {}
        self._by_layout: dict[tuple[str, object], Route] = {}
        self._texts: dict[object, object] = {}
        self.parameters = _parameters(type_spec, spec, bus)
        """The device's parameter values: its own, its bus's, its type's defaults."""
        self.parameters_given = set(spec.parameters) | (set(bus.parameters) & set(self.parameters))
        """The parameters the configuration sets (an error in their value is its)."""

    def _take_ranges(self, origin: str, given: Mapping[str, SignalRange]) -> None:
        """Check and keep the signal ranges of the type (``origin`` "type") or
        of the configuration's entry ("config")."""
        if not given:
            return
        used = self.type_spec.messages_used()
        for key, rng in given.items():
            path = f"signal_ranges.{key}"
            error = ConfigError if origin == "config" else DeviceTypeError
            message, _, signal = key.partition(".")
            if not signal:
                raise error(f"signal range key: expected 'Message.signal', found {key!r}",
                            key_path=path)
            if message not in used:
                raise error(f"signal range for message {message!r}: expected a message the "
                            f"device type uses ({sorted(used)}), found {message!r}",
                            key_path=path)
            signals = sorted(s.name for s in self._message(message).signals)
            if signal not in signals:
                raise error(f"expected a signal of {message} (one of {signals}), "
                            f"found {signal!r}", key_path=path)
            self.ranges.setdefault(message, {})[signal] = rng

    def addressing_of(self, message: str, received: bool = False) -> AddressingSpec | None:
        """The addressing of ``message`` for this device: its own, else the
        type's (for frames the device sends, ``received``, the type's own of
        those first)."""
        own = self.addressing.get(message)
        return own if own is not None else self.type_spec.addressing_of(message, received=received)

    def parameter(self, name: str, where: str) -> float:
        """The value of device parameter ``name`` (``where`` names the key
        that uses it); :class:`ConfigError` when nothing gives it one."""
        value = self.parameters.get(name)
        if value is None:
            raise ConfigError(f"device parameter {name!r} of device type {self.type_name!r} has no "
                              f"value (used by {where}): expected it in the device's parameters, "
                              f"its bus's parameters, or a default of the type",
                              key_path=f"parameters.{name}")
        return value

    def resolved(self, values: Mapping[str, float | ParameterRef], where: str) -> dict[str, float]:
        """Signal values with each ``{parameter: name}`` replaced by its value."""
        return {signal: self.parameter(value.parameter, f"{where}.{signal}")
                if isinstance(value, ParameterRef) else float(value)
                for signal, value in values.items()}

    def id_fields_of(self, message: Any, received: bool) -> dict[str, IdFieldSpec]:
        """The id fields of DBC message ``message`` in that direction: the
        type's, and what the DBC says (a J1939 message's priority)."""
        fields = dict(self.type_spec.id_fields_of(message.name, received=received))
        if message.protocol == "j1939" and message.is_extended_frame and not any(
                f.mask & _J1939_PRIORITY.mask for f in fields.values()):
            fields = {"priority": _J1939_PRIORITY, **fields}
        return fields

    def layout(self, message: Any, received: bool, where: str) -> _Layout:
        """The id layout of DBC message ``message`` for this device: its wire
        id (the DBC id with the node id, constants and parameters in their
        fields) and its data bits. :class:`ConfigError` (at the key at
        fault) for an id that cannot be made."""
        name = message.name
        addressing = self.addressing_of(name, received)
        if addressing is None:
            raise DeviceTypeError(f"message {name} has no addressing; expected 'addressing' "
                                  f"(every message) or 'message_addressing.{name}'",
                                  key_path=where)
        extended = bool(message.is_extended_frame)
        try:
            wire = wire_id(addressing, message.frame_id, self.node_id, extended=extended)
        except ConfigError as exc:
            raise exc.located(key_path="node_id") from None
        fields = self.id_fields_of(message, received)
        key = (self._text(addressing), tuple((n, self._text(f)) for n, f in fields.items()))
        if not fields:
            return _Layout(addressing, fields, wire, 0, (), key)
        own_fields = received and name in self.type_spec.received and \
            self.type_spec.received[name].id_fields is not None
        base = f"received.{name}.id_fields" if own_fields else f"id_fields.{name}"
        bits = 29 if extended else 11
        node = node_bits(addressing, extended=extended)
        node_mask = 0 if node is None else ((1 << node[1]) - 1) << node[0]
        free = 0
        defaults: list[tuple[str, float]] = []
        payload = {s.name for s in message.signals}
        for field_name, spec in fields.items():
            at = f"{base}.{field_name}"
            if field_name in payload:
                raise DeviceTypeError(f"id field {field_name!r} of {name} has the name of a signal of "
                                      f"its payload; expected a name of its own", key_path=at)
            if spec.lsb + spec.width > bits:
                raise DeviceTypeError(f"id field {field_name!r} (bits {spec.lsb + spec.width - 1}.."
                                      f"{spec.lsb}) does not fit the {bits}-bit id of {name}",
                                      key_path=f"{at}.width")
            if spec.mask & node_mask:
                assert node is not None
                raise DeviceTypeError(
                    f"id field {field_name!r} (bits {spec.lsb + spec.width - 1}..{spec.lsb}) "
                    f"overlaps the node id's bits {node[0] + node[1] - 1}..{node[0]} of {name} "
                    f"(addressing {addressing.scheme!r}); expected each bit of the id in one "
                    f"field", key_path=f"{at}.lsb")
            if spec.fixed:
                if spec.parameter is not None:
                    value = self.parameter(spec.parameter, at)
                    origin = f"parameter {spec.parameter!r}"
                else:
                    assert spec.value is not None
                    value, origin = spec.value, "value"
                raw = _field_raw(spec, value)
                if raw is None:
                    holds = _field_values(spec)
                    message_text = (f"id field {field_name!r} of {name} cannot carry {origin} "
                                    f"{value:g} exactly; expected {holds}")
                    if spec.parameter is not None and spec.parameter in self.parameters_given:
                        raise ConfigError(message_text, key_path=f"parameters.{spec.parameter}")
                    raise DeviceTypeError(message_text, key_path=f"{at}.{'parameter' if spec.parameter else 'value'}")
                wire = (wire & ~spec.mask) | (raw << spec.lsb)
            else:
                dbc_bits = (message.frame_id & spec.mask) >> spec.lsb
                if dbc_bits:
                    defaults.append((field_name, _field_physical(spec, dbc_bits)))
                wire &= ~spec.mask
                free |= spec.mask
        return _Layout(addressing, fields, wire, free, tuple(defaults), key)

    def _text(self, spec: AddressingSpec | IdFieldSpec) -> str:
        """A spec's value as text, worked out once per spec object (devices of
        one type share their type's: 10,000 devices, a few dumps)."""
        memo = self.cache if self.cache is not None else self._texts
        key = ("text", id(spec))
        text = memo.get(key)
        if not isinstance(text, str):
            text = spec.model_dump_json()
            memo[key] = text
        return text

    def _message(self, name: str) -> Any:
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise DeviceTypeError(_unknown_message(name, (m.name for m in self.db.messages)),
                                  file=self.source) from None

    def route(self, name: str, where: str, *, received: bool = False) -> Route:
        """The route of DBC message ``name`` (``where`` says which key names
        it), for the frames the host sends or, ``received``, those the device
        sends: one route when both are laid out alike."""
        cached = self.routes.get((name, received))
        if cached is not None:
            return cached
        try:
            message = self._message(name)
        except DeviceTypeError as exc:
            raise exc.located(key_path=where) from None
        layout = self.layout(message, received, where)
        shared = self._by_layout.get((name, layout.key))
        if shared is not None:
            self.routes[(name, received)] = shared
            return shared
        # devices of one type without signal ranges of their own share its codecs:
        # looked up by the type and the id layout, not by the ranges' values (10,000 devices)
        shared_key = (("codec", id(self.device_type), name, layout.key) if not self.own_ranges
                      else None)
        codec = None if shared_key is None or self.cache is None else self.cache.get(shared_key)
        if codec is None:
            try:
                codec = compile_message(self.db, name, self.ranges.get(name, {}),
                                        source=self.source, id_fields=layout.fields or None)
            except DbcError as exc:
                key = where if not layout.fields else f"id_fields.{name}"
                raise DeviceTypeError(exc.message, file=exc.file, line=exc.line,
                                      key_path=key) from None
            if shared_key is not None and self.cache is not None:
                self.cache[shared_key] = codec
        assert isinstance(codec, MessageCodec)
        if codec.is_fd and not self.bus.fd:
            raise ConfigError(
                f"message {codec.name} of device type {self.type_name!r} is a CAN FD frame "
                f"({codec.length} bytes, {self.source}); expected a bus with fd: true, found bus "
                f"{self.bus.name!r} with fd: false", key_path="type")
        addressing = layout.addressing
        node_signal = addressing.signal if is_shared(addressing) else None
        own = name in self.addressing
        if node_signal is not None and node_signal not in codec.signals:
            key = (f"message_addressing.{name}" if own or name in self.type_spec.message_addressing
                   else "addressing")
            error = ConfigError if own else DeviceTypeError
            raise error(f"addressing signal {node_signal!r} is not a signal of "
                        f"{codec.name} in {self.source}", key_path=f"{key}.signal")
        if node_signal is not None and layout.free_mask:
            raise DeviceTypeError(f"message {name} is payload-addressed (one wire id for every "
                                  f"device) and has data in its id: expected one or the other "
                                  f"(a node id field of its id instead: scheme 'field')",
                                  key_path=f"id_fields.{name}")
        kind = FieldRoute if codec.id_bytes else Route
        route = kind(codec=codec, wire_id=layout.wire, extended=codec.is_extended,
                     node_signal=node_signal, fd=codec.is_fd,
                     bitrate_switch=codec.is_fd and self.bus.bitrate_switch,
                     free_mask=layout.free_mask, defaults=layout.defaults)
        self.routes[(name, received)] = route
        self._by_layout[(name, layout.key)] = route
        return route

    def check_node_fields(self) -> None:
        """Every message the device sends and receives can carry its node id,
        in the field its addressing scheme reports
        (:func:`~canplug.addressing.node_id_field`): else its frames would name
        another node (or none), or land on another message's id, and the
        device would stay lost, silently. Judged once every route is compiled,
        after the wire ids' own checks."""
        for (name, received), route in self.routes.items():
            addressing = self.addressing_of(name, received)
            if addressing is not None:
                self._node_fits(route.codec, addressing, route.node_signal, received)

    def _node_fits(self, codec: MessageCodec, addressing: AddressingSpec,
                   node_signal: str | None, received: bool = False) -> None:
        # the same for every device of the type with no addressing or ranges of its own
        shared = self.cache is not None and not self.addressing and not self.own_ranges
        key = ("node field", id(self.device_type), codec.name, received)
        field = self.cache.get(key) if shared and self.cache is not None else None
        if field is None:
            payload = None
            if node_signal is not None:
                sig = codec.signals[node_signal]
                payload = PayloadSignal(node_signal, sig.length, sig.signed, sig.is_float,
                                        sig.scale, sig.offset, sig.minimum, sig.maximum)
            field = node_id_field(addressing, codec.frame_id, extended=codec.is_extended,
                                  signal=payload)
            if shared and self.cache is not None:
                self.cache[key] = field if field is not None else False
        if field is False:
            return
        assert field is None or isinstance(field, NodeIdField)
        if field is not None and not field.carries(self.node_id):
            raise ConfigError(
                f"expected a node id {field.values}, found {self.node_id}: message {codec.name} "
                f"of device type {self.type_name!r} carries the node id in {field.where}, which "
                f"holds no more (or give the device its own addressing of {codec.name} with "
                f"message_addressing)", key_path="node_id")

    def signal(self, route: Route, signal: str, where: str, *, encode: bool = False) -> None:
        """Check that ``signal`` is a signal of ``route``'s message (and that it
        can be encoded, for what the host sends)."""
        codec = route.codec
        if signal not in codec.signals:
            raise DeviceTypeError(_unknown_signal(signal, codec, self.source), key_path=where)
        if encode and not codec.signals[signal].encodable:
            raise DeviceTypeError(f"signal {codec.name}.{signal} has scale 0 in {self.source}, so "
                                  f"no raw value gives a chosen physical one; expected a non-zero "
                                  f"scale", key_path=where)

    def claimed(self) -> tuple[dict[int, str], list[tuple[int, int, str]]]:
        """The device's address space: for every DBC message of the type at
        this node under the type's addressing (messages it cannot address are
        left out), route key -> message, and (route key, key mask, message)
        of those with data in their id (each direction the type lays out)."""
        exact: dict[int, str] = {}
        masked: list[tuple[int, int, str]] = []
        for message in self.db.messages:
            for received in (False, True):
                if received and message.name not in self.type_spec.received:
                    continue
                try:
                    layout = self.layout(message, received, "")
                except ConfigError:
                    continue  # an id this addressing cannot carry: never on the wire
                key = route_key(layout.wire, bool(message.is_extended_frame))
                if layout.free_mask:
                    masked.append((key, ROUTE_KEY_BITS & ~layout.free_mask, message.name))
                else:
                    exact.setdefault(key, message.name)
        return exact, masked


def _parameters(type_spec: DeviceTypeSpec, spec: DeviceSpec, bus: BusSpec) -> dict[str, float]:
    """A device's parameter values: its own over its bus's over its type's
    defaults (a bus's parameter its type does not declare is not its own).
    :class:`ConfigError` for a value of the device's that the type does not
    declare or that is out of the parameter's range."""
    declared = type_spec.parameters
    for name in spec.parameters:
        if name not in declared:
            raise ConfigError(f"expected a parameter of device type {type_spec.name!r} "
                              f"({sorted(declared) or 'none declared'}), found {name!r}",
                              key_path=f"parameters.{name}")
    values: dict[str, float] = {}
    for name, param in declared.items():
        value: float | None
        if name in spec.parameters:
            value = spec.parameters[name]
        elif name in bus.parameters:
            value = bus.parameters[name]
        else:
            value = param.default
        if value is None:
            continue
        low = -math.inf if param.minimum is None else param.minimum
        high = math.inf if param.maximum is None else param.maximum
        if not low <= value <= high:  # (a bus's value is judged at the bus's key before)
            span = f"{low:g}..{high:g}"
            raise ConfigError(f"expected parameter {name!r} of device type {type_spec.name!r} within "
                              f"{span}, found {value:g}", key_path=f"parameters.{name}")
        values[name] = float(value)
    return values


def _field_raw(spec: IdFieldSpec, value: float) -> int | None:
    """The raw bits of an id field carrying ``value`` exactly, or ``None``
    (between two steps of its scale, or beyond its bits or its range)."""
    if spec.minimum is not None and value < spec.minimum or \
            spec.maximum is not None and value > spec.maximum:
        return None
    raw_float = (value - spec.offset) / spec.scale
    raw = round(raw_float)
    if abs(raw - raw_float) > 1e-9 * max(1.0, abs(raw_float)):
        return None
    low, high = ((-(1 << (spec.width - 1)), (1 << (spec.width - 1)) - 1) if spec.signed
                 else (0, (1 << spec.width) - 1))
    if not low <= raw <= high:
        return None
    return raw & ((1 << spec.width) - 1)


def _field_physical(spec: IdFieldSpec, bits: int) -> float:
    """The physical value of an id field's raw ``bits``."""
    if spec.signed and bits >> (spec.width - 1):
        bits -= 1 << spec.width
    return bits * spec.scale + spec.offset


def _field_values(spec: IdFieldSpec) -> str:
    """What an id field can carry, for an error."""
    low, high = ((-(1 << (spec.width - 1)), (1 << (spec.width - 1)) - 1) if spec.signed
                 else (0, (1 << spec.width) - 1))
    ends = sorted((low * spec.scale + spec.offset, high * spec.scale + spec.offset))
    if spec.minimum is not None:
        ends[0] = max(ends[0], spec.minimum)
    if spec.maximum is not None:
        ends[1] = min(ends[1], spec.maximum)
    step = "" if (spec.scale, spec.offset) == (1, 0) else f" in steps of {abs(spec.scale):g}"
    return f"a value {ends[0]:g}..{ends[1]:g}{step} ({spec.width} bits)"


def _unknown_message(name: str, known: Iterable[str]) -> str:
    return f"expected a message of the DBC, found {name!r}; {closest_names(name, known)}"


def _unknown_signal(signal: str, codec: MessageCodec, source: str) -> str:
    return (f"expected a signal of {codec.name} in {source}, found {signal!r}; "
            f"{closest_names(signal, codec.signals)}")


def _merged_policy(type_spec: DeviceTypeSpec, spec: DeviceSpec) -> PolicySpec:
    # A key the config leaves out, or sets to null, keeps the type's value; but
    # max_missed: null and max_late: null mean something, "never stale by count",
    # and are kept.
    given = spec.policy.model_dump(exclude_unset=True)
    merged = {**type_spec.policy.model_dump(),
              **{k: v for k, v in given.items() if v is not None or k in ("max_missed", "max_late")}}
    try:
        return PolicySpec.model_validate(merged)  # the type's defaults and the overrides together
    except ValidationError as exc:
        message = exc.errors()[0]["msg"].removeprefix("Value error, ")
        if spec.policy.stale_timeout_ms is None:
            message += " (stale_timeout_ms is the device type's default)"
        raise ConfigError(message, key_path="policy.lost_timeout_ms") from None


def _streams(comp: _Compiler, policy: PolicySpec) -> tuple[list[RxStream], list[Query]]:
    type_spec = comp.type_spec
    stale_ns = round(policy.stale_timeout_ms * 1e6)
    lost_ns = round(policy.lost_timeout_ms * 1e6)
    streams: list[RxStream] = []
    queries: list[Query] = []
    for name, fb in type_spec.feedback.items():
        where = f"feedback.{name}"
        route = comp.route(fb.message, f"{where}.message", received=True)
        for signal in fb.match:
            comp.signal(route, signal, f"{where}.match.{signal}")
        match = comp.resolved(fb.match, f"{where}.match")
        health = type_spec.stream_counts_for_health(name)
        if fb.kind == "event":
            # never expected: ok from the start and while quiet, never stale or lost
            freshness = Freshness(stale_timeout_ns=_NEVER_NS, lost_timeout_ns=_NEVER_NS,
                                  max_missed=None, recover_after=1,
                                  name=f"device {comp.device_name}, stream {name}", owed_only=True)
            streams.append(RxStream(name, "event", route, freshness, False, match=match))
        elif fb.kind == "reply" and type_spec.owed_by_actions_only(name):
            # an action's answer: owed only when the action goes out, never late for being quiet
            freshness = Freshness(stale_timeout_ns=_NEVER_NS, lost_timeout_ns=_NEVER_NS,
                                  max_missed=policy.max_missed, recover_after=1,
                                  name=f"device {comp.device_name}, stream {name}", owed_only=True)
            streams.append(RxStream(name, "reply", route, freshness, health, match=match))
        elif fb.kind == "reply":
            stale = round(fb.stale_timeout_ms * 1e6) if fb.stale_timeout_ms is not None else stale_ns
            freshness = Freshness(stale_timeout_ns=stale, lost_timeout_ns=max(lost_ns, stale),
                                  max_missed=policy.max_missed, recover_after=policy.recover_after,
                                  name=f"device {comp.device_name}, stream {name}",
                                  max_late=policy.max_late)
            streams.append(RxStream(name, "reply", route, freshness, health, match=match))
        elif fb.kind == "broadcast":
            period_ms = fb.period_ms if fb.period_ms is not None else route.codec.cycle_time_ms
            if fb.stale_timeout_ms is not None:
                stale = round(fb.stale_timeout_ms * 1e6)
            elif period_ms is not None:
                stale = round(fb.stale_after_cycles * period_ms * 1e6)
            else:
                stale = stale_ns
            freshness = Freshness(stale_timeout_ns=stale, lost_timeout_ns=max(lost_ns, 5 * stale),
                                  max_missed=None, recover_after=policy.recover_after,
                                  name=f"device {comp.device_name}, stream {name}")
            streams.append(RxStream(name, "broadcast", route, freshness, health, match=match,
                                    period_ns=None if period_ms is None else round(period_ms * 1e6)))
        else:
            request = comp.route(fb.request, f"{where}.request") if fb.request is not None else None
            if request is None and route.fd:
                raise DeviceTypeError(f"query {name!r}: expected a request message, found remote: "
                                      f"true for {route.codec.name}, a CAN FD frame (CAN FD has no "
                                      f"remote frames) in {comp.source}", key_path=f"{where}.remote")
            payload: dict[str, float] = {}
            if request is not None:
                for signal in fb.payload:
                    comp.signal(request, signal, f"{where}.payload.{signal}", encode=True)
                payload = {**dict(request.defaults), **comp.resolved(fb.payload, f"{where}.payload")}
                if request.node_signal is not None:
                    payload[request.node_signal] = float(comp.node_id)
                _check_sendable(request, payload, comp.node_id, f"{where}.payload",
                                f"query {name!r}")
            if fb.rate_hz is None:
                stale, lost = _NEVER_NS, _NEVER_NS
            else:
                period = 1e9 / fb.rate_hz
                attempt = fb.timeout_ms * 1e6 * (fb.retries + 1)
                stale = round(max(3 * period, period + attempt))
                lost = max(lost_ns, 5 * stale)
            stream = RxStream(name, "query", route, Freshness(
                stale_timeout_ns=stale, lost_timeout_ns=lost, max_missed=policy.max_missed,
                recover_after=1, name=f"device {comp.device_name}, stream {name}"), health,
                match=match, query=name)
            streams.append(stream)
            queries.append(Query(name, fb, request, stream, payload))
    return streams, queries


def _commands(comp: _Compiler, spec: DeviceSpec, streams: list[RxStream]) -> list[Command]:
    type_spec = comp.type_spec
    by_name = {s.name: s for s in streams}
    commands: dict[str, Command] = {}
    for name, cmd in type_spec.commands.items():
        route = comp.route(cmd.message, f"commands.{name}.message")
        for signal in cmd.signals:
            comp.signal(route, signal, f"commands.{name}.signals.{signal}", encode=True)
        # the data id fields no interface sets keep the DBC's bits (added once they are known)
        fixed = comp.resolved(cmd.signals, f"commands.{name}.signals")
        if route.node_signal is not None:
            fixed[route.node_signal] = float(spec.node_id)
        commands[name] = Command(name, route, {}, fixed,
                                 by_name[cmd.reply] if cmd.reply is not None else None, cmd.rate_hz)
    for local, iface in type_spec.command_interfaces.items():
        where = f"command_interfaces.{local}"
        if iface.command is not None:
            owner = commands[iface.command]
        else:
            owners = [c for c in commands.values() if iface.signal in c.route.codec.signals]
            if len(owners) > 1:
                raise DeviceTypeError(f"signal {iface.signal!r} is in the message of several "
                                      f"commands ({sorted(c.name for c in owners)}); say which with "
                                      f"'command'", key_path=where)
            if not owners:
                first = next(iter(commands.values()))
                raise DeviceTypeError(_unknown_signal(iface.signal, first.route.codec, comp.source),
                                      key_path=f"{where}.signal")
            owner = owners[0]
        comp.signal(owner.route, iface.signal, f"{where}.signal", encode=True)
        owner.interfaces[local] = iface.signal
        scale = _scale_of(local, iface, spec)
        if scale != (1.0, 0.0):
            owner.scales[local] = scale
    for local, mode in spec.out_of_range.items():
        if mode == "reject":
            for command in commands.values():
                rejected = command.interfaces.get(local)
                if rejected is not None:
                    codec_signal = command.route.codec.signals[rejected]
                    command.reject[rejected] = (codec_signal.minimum, codec_signal.maximum)
    identity = type(comp.device_type).convert_command is DeviceType.convert_command
    for command in commands.values():
        for id_field, value in command.route.defaults:
            if id_field not in command.fixed and id_field not in command.interfaces.values():
                command.fixed[id_field] = value
        _check_sendable(command.route, command.fixed, spec.node_id,
                        f"commands.{command.name}.signals", f"command {command.name!r}")
        if identity and not command.reject and not command.scales:
            locals_, signals = zip(*command.interfaces.items()) if command.interfaces else ((), ())
            command.direct = command.route.codec.encoder(list(signals), command.fixed, keys=list(locals_))
    return list(commands.values())


def _check_sendable(route: Route, fixed: Mapping[str, float], node_id: int, where: str,
                    what: str) -> None:
    """A frame of ``route`` with these fixed signal values can be sent: of a
    multiplexed message, the values select a frame (a multiplexer value off
    the message's branches would fail every time the frame is built, in the
    control loop)."""
    values = dict(fixed)
    if route.node_signal is not None:
        values[route.node_signal] = float(node_id)
    try:
        route.codec.encode(values)
    except EncodeError as exc:
        raise DeviceTypeError(f"{what} cannot be sent: {exc}", key_path=where) from None


def _actions(comp: _Compiler, device_type: DeviceType, node_id: int,
             streams: list[RxStream]) -> dict[str, Action]:
    by_name = {s.name: s for s in streams}
    out: dict[str, Action] = {}
    for name, action in device_type.spec.actions.items():
        where = f"actions.{name}"
        route = comp.route(action.message, f"{where}.message")
        ident, default = _action_frame(comp, route, action, node_id, where)
        try:
            payload = bytes(device_type.action_payload(name, node_id, default))
        except Exception as exc:  # the plugin's code, run once here: its error is the type's
            raise DeviceTypeError(f"action_payload({name!r}, {node_id}) raised "
                                  f"{type(exc).__name__}: {exception_text(exc)}", key_path=where) from None
        limit = 64 if route.fd else 8
        if len(payload) > limit:
            raise DeviceTypeError(f"expected at most {limit} bytes for {route.codec.name}, "
                                  f"found {len(payload)}", key_path=where)
        out[name] = Action(name, route, payload,
                           by_name[action.reply] if action.reply is not None else None,
                           wire_id=ident if route.codec.id_bytes else None)
    return out


def _action_frame(comp: _Compiler, route: Route, action: ActionSpec, node_id: int,
                  where: str) -> tuple[int, bytes]:
    """The wire id and payload of an action: its signals (id fields among
    them) encoded, or its raw payload on the route's id (with the DBC's bits
    in the data id fields)."""
    raw = action.raw_bytes()
    if raw is not None:
        if not route.codec.id_bytes:
            return route.wire_id, raw
        bits = 0
        for field_name, value in route.defaults:
            sig = route.codec.signals[field_name]
            bits |= (sig.to_raw(value)[0] & sig.mask) << sig.shift
        frame = route.frame(bits.to_bytes(ID_BYTES, "little") + raw)
        return frame.arbitration_id, bytes(frame.data)
    for signal in action.signals:
        comp.signal(route, signal, f"{where}.signals.{signal}", encode=True)
    values = {**dict(route.defaults), **comp.resolved(action.signals, f"{where}.signals")}
    if route.node_signal is not None:
        values[route.node_signal] = float(node_id)
    data, _ = route.codec.encode(values)
    frame = route.frame(data)
    return frame.arbitration_id, bytes(frame.data)


def _faults(comp: _Compiler, streams: list[RxStream]) -> list[FaultMonitor]:
    monitors: list[FaultMonitor] = []
    for name, fault in comp.type_spec.faults.items():
        where = f"faults.{name}"
        if fault.stream is not None:
            carriers = [s for s in streams if s.name == fault.stream]
        else:
            carriers = [s for s in streams if fault.signal in s.route.codec.signals]
            if len({s.route.codec.name for s in carriers}) > 1:
                raise DeviceTypeError(f"signal {fault.signal!r} is in several messages "
                                  f"({sorted({s.route.codec.name for s in carriers})}); say which "
                                      f"with 'stream'", key_path=where)
        if not carriers:
            raise DeviceTypeError(f"expected signal {fault.signal!r} in a feedback stream's "
                                  f"message ({sorted({s.route.codec.name for s in streams})}) of "
                                  f"{comp.source}", key_path=f"{where}.signal")
        comp.signal(carriers[0].route, fault.signal, f"{where}.signal")
        codec_signal = carriers[0].route.codec.signals[fault.signal]
        if codec_signal.is_float:
            raise DeviceTypeError(f"signal {fault.signal!r} is an IEEE float; expected an "
                                  f"integer fault code or bit mask", key_path=f"{where}.signal")
        names = fault.names or codec_signal.choices
        monitors.append(FaultMonitor(name, signal=fault.signal, kind=fault.kind, names=names,
                                     confirm=fault.confirm_for(
                                         all(s.kind == "event" for s in carriers)),
                                     streams=frozenset({fault.stream}) if fault.stream else None,
                                     device=f"device {comp.device_name}",
                                     scale=codec_signal.scale, offset=codec_signal.offset,
                                     ok_codes=frozenset(fault.ok_codes)))
    return monitors


def build_device(spec: DeviceSpec, device_type: DeviceType, *, bus: str | BusSpec = "can0",
                 cache: dict[object, object] | None = None, probing: bool = False) -> Device:
    """Compile a device's codecs, routes, streams, commands, actions and fault
    monitors from its device type and config.

    ``bus`` is the bus the device is on: its :class:`~canplug.config_model.BusSpec`
    (whether it is CAN FD, with a bitrate switch), or only its name for a
    classic CAN bus. The device's CAN FD messages go out as FD frames, with
    the bitrate switch when the bus has a faster data bitrate.

    Raises :class:`ConfigError` (a :class:`~canplug.errors.DbcError` for DBC
    faults) naming what is missing and which key of the device type names it,
    or a CAN FD message on a classic bus (key path ``type``).

    ``cache`` (an empty dict, passed to each device of one system) keeps what
    devices of one type share while they are built (their loaded DBC, their
    codecs). ``probing``: the device is built to probe its node id
    (``canplug scan``), not to run: its node-id fields are not judged, only
    the wire ids' own limits (a scan asks every id the wire can carry, and
    tells what answers apart itself).
    """
    device_type.run_pending_check()  # a plugin's YAML type: its own file's error first
    type_spec = device_type.spec
    bus_spec = BusSpec(name=bus) if isinstance(bus, str) else bus
    comp = _Compiler(spec, device_type, bus_spec, cache)
    policy = _merged_policy(type_spec, spec)
    streams, queries = _streams(comp, policy)
    _assign_interfaces(type_spec.state_interfaces, streams, comp)
    command_messages = _commands(comp, spec, streams)
    actions = _actions(comp, device_type, spec.node_id, streams)
    faults = _faults(comp, streams)
    if not probing:
        comp.check_node_fields()
    unknown_scales = sorted(set(spec.interface_scales) - set(type_spec.state_interfaces)
                            - set(type_spec.command_interfaces))
    if unknown_scales:
        known = sorted(set(type_spec.state_interfaces) | set(type_spec.command_interfaces))
        raise ConfigError(f"expected an interface of {type_spec.name} ({known}), found "
                          f"{unknown_scales[0]!r}", key_path=f"interface_scales.{unknown_scales[0]}")
    for key, given in (("command_defaults", spec.command_defaults), ("out_of_range", spec.out_of_range)):
        unknown = set(given) - set(type_spec.command_interfaces)
        if unknown:
            name = sorted(unknown)[0]
            raise ConfigError(f"expected command interfaces of {type_spec.name} "
                              f"({sorted(type_spec.command_interfaces)}), found {name!r}",
                              key_path=f"{key}.{name}")
    claimed, claimed_masked = comp.claimed()
    device = Device(spec=spec, device_type=device_type, policy=policy, streams=streams,
                    queries=queries, command_messages=command_messages, actions=actions,
                    faults=faults, claimed=claimed, bus=bus_spec.name,
                    addressing=comp.addressing, claimed_masked=claimed_masked,
                    parameters=comp.parameters)
    device.state_units, device.command_units = _units(comp, streams, command_messages)
    return device


def _units(comp: _Compiler, streams: list[RxStream],
           commands: list[Command]) -> tuple[dict[str, str | None], dict[str, str | None]]:
    """Each state and command interface's unit (see :func:`interface_unit`),
    from the DBC signal that feeds it."""
    def signal_unit(message: str, signal: str) -> str | None:
        for received in (True, False):  # an id field: its own unit
            field = spec.id_fields_of(message, received=received).get(signal)
            if field is not None:
                return field.unit or None
        try:
            unit = comp.db.get_message_by_name(message).get_signal_by_name(signal).unit
        except KeyError:
            return None
        return str(unit) if unit else None

    spec = comp.type_spec
    states: dict[str, str | None] = {}
    for local, iface in spec.state_interfaces.items():
        stream = next((s for s in streams if local in s.signals), None)
        dbc_unit = None if stream is None else signal_unit(stream.route.codec.name, iface.signal)
        states[local] = interface_unit(local, iface.unit, iface.scope, dbc_unit,
                                       scaled=bool(getattr(iface, "scaled", False)))
    out: dict[str, str | None] = {}
    for local, ciface in spec.command_interfaces.items():
        command = next((c for c in commands if local in c.interfaces), None)
        dbc_unit = None if command is None else signal_unit(command.route.codec.name, ciface.signal)
        out[local] = interface_unit(local, ciface.unit, ciface.scope, dbc_unit,
                                    scaled=bool(getattr(ciface, "scaled", False)))
    return states, out


def check_device_type(device_type: DeviceType) -> None:
    """Check a device type against its DBC, alone, as a device at node 0 on a
    CAN FD bus would be built: every message and signal it names, every role
    its signals play. Raises :class:`~canplug.errors.DeviceTypeError` with the
    device type's own key path (``feedback.reply.message``); what depends on
    a configuration (node ids, the bus) is judged when a system is built."""
    spec = DeviceSpec(name="check", type=device_type.name, node_id=0)
    try:
        build_device(spec, device_type, bus=BusSpec(name="check", fd=True))
    except DeviceTypeError:
        raise
    except ConfigError:
        pass  # a matter of the configuration (node id 0, say), not of the type


def _scale_of(local: str, iface: StateInterfaceSpec | CommandInterfaceSpec,
              spec: DeviceSpec) -> tuple[float, float]:
    """An interface's (scale, offset): the device's own, else its type's."""
    own = spec.interface_scales.get(local)
    return (own.scale, own.offset) if own is not None else (iface.scale, iface.offset)


def _assign_interfaces(interfaces: Mapping[str, StateInterfaceSpec], streams: list[RxStream],
                       comp: _Compiler) -> None:
    """Attach every state interface to the stream(s) whose frames feed it."""
    for name, iface in interfaces.items():
        where = f"state_interfaces.{name}"
        if iface.streams:
            chosen = [s for s in streams if s.name in iface.streams]
        else:
            chosen = [s for s in streams if iface.signal in s.route.codec.signals]
            messages = {s.route.codec.name for s in chosen}
            if len(messages) > 1:
                raise DeviceTypeError(f"signal {iface.signal!r} is in several messages "
                                      f"({sorted(messages)}); say which stream with 'stream'",
                                      key_path=where)
            if not chosen:
                # the message of the first stream is the one users expect to be named
                raise DeviceTypeError(_unknown_signal(iface.signal, streams[0].route.codec,
                                                      comp.source), key_path=f"{where}.signal")
            # of a multiplexed message, the streams whose frames all hold the signal
            holding = [s for s in chosen if s.route.codec.carries(iface.signal, s.match)]
            if holding or iface.optional:
                chosen = holding or chosen
        for stream in chosen:
            comp.signal(stream.route, iface.signal, f"{where}.signal")
            if not iface.optional and not stream.route.codec.carries(iface.signal, stream.match):
                raise DeviceTypeError(_branch_only(iface.signal, stream, streams, bool(iface.streams)),
                                      key_path=f"{where}.stream" if iface.streams else where)
            stream.signals[name] = iface.signal
            scale = _scale_of(name, iface, comp.spec)
            if scale != (1.0, 0.0):
                stream.scales[name] = scale
            if iface.optional:
                stream.optional = stream.optional | {name}


def _branch_only(signal: str, stream: RxStream, streams: list[RxStream], named: bool) -> str:
    """Why ``stream`` cannot feed ``signal`` (some of its frames lack it), and
    the way out: the streams whose frames all hold it, or the ``match`` that
    would take only those frames."""
    codec = stream.route.codec
    holders = sorted(s.name for s in streams if s.route.codec is codec and codec.carries(signal, s.match))
    branches = " or ".join(", ".join(f"{k}={v}" for k, v in sel.items()) for sel in codec.selectors(signal))
    way = (f"expected 'stream' to name one of {holders}" if holders else
           f"expected a stream of {codec.name} whose 'match' takes only those frames ({branches})")
    chosen = "named" if named else "the one whose message has it"
    return (f"signal {signal!r} is only in the frames of {codec.name} where {branches}, and "
            f"stream {stream.name!r} ({chosen}) takes others too: each of them would be "
            f"malformed; {way}, or 'optional: true' to keep the last value")


def _check_bus_parameters(spec: SystemSpec, device_types: Mapping[str, DeviceType]) -> None:
    """A bus's device parameter that no device type of the bus declares
    would do nothing (a misspelt ``host_id`` must not go unseen), and one
    outside a declaring type's range is wrong for every device: refused at
    the bus's key."""
    for index, bus in enumerate(spec.bus_specs):
        if not bus.parameters:
            continue
        types = {t.name: t for d in spec.devices if spec.bus_of(d) == bus.name
                 and (t := device_types.get(d.type)) is not None}
        declared = {name for t in types.values() for name in t.spec.parameters}
        where = f"buses[{index}]" if spec.buses else "bus"
        for name, value in bus.parameters.items():
            if name not in declared:
                raise ConfigError(f"expected a parameter a device type on bus {bus.name!r} "
                                  f"declares ({sorted(declared) or 'none'}), found {name!r}",
                                  key_path=f"{where}.parameters.{name}")
            for device_type in types.values():
                param = device_type.spec.parameters.get(name)
                if param is None:
                    continue
                low = -math.inf if param.minimum is None else param.minimum
                high = math.inf if param.maximum is None else param.maximum
                if not low <= value <= high:
                    raise ConfigError(f"expected parameter {name!r} of device type "
                                      f"{device_type.name!r} within {low:g}..{high:g}, found "
                                      f"{value:g}", key_path=f"{where}.parameters.{name}")


def build_devices(spec: SystemSpec, device_types: Mapping[str, DeviceType]) -> list[Device]:
    """Every device of configuration ``spec``, built (:func:`build_device`)
    and checked together (:func:`~canplug.wire_ids.check_wire_ids`: wire-id
    collisions, address spaces). Errors are located at the device
    (``devices[i]...``): an unknown device type, what its type or its entry
    says wrong, a wire id two devices would share."""
    for dev_spec in spec.devices:  # a plugin's YAML type is checked, located in its file, first
        used = device_types.get(dev_spec.type)
        if used is not None:
            used.run_pending_check()
    _check_bus_parameters(spec, device_types)
    devices: list[Device] = []
    buses_by_name = {b.name: b for b in spec.bus_specs}
    cache: dict[object, object] = {}  # what devices of one type share while built
    for index, dev_spec in enumerate(spec.devices):
        device_type = device_types.get(dev_spec.type)
        if device_type is None:
            raise ConfigError(f"unknown device type {dev_spec.type!r}; expected one of "
                              f"{sorted(device_types)} (see `canplug plugins`)",
                              key_path=f"devices[{index}].type")
        try:
            devices.append(build_device(dev_spec, device_type, bus=buses_by_name[spec.bus_of(dev_spec)],
                                        cache=cache))
        except DbcError as exc:
            raise DbcError(f"device type {dev_spec.type!r}: {exc}",
                           key_path=f"devices[{index}].type") from None
        except ConfigError as exc:  # device-level key paths are relative to the device's entry
            path = f"devices[{index}]" + (f".{exc.key_path}" if exc.key_path else "")
            raise type(exc)(exc.message, file=exc.file, line=exc.line, key_path=path) from None
    check_wire_ids(devices)
    return devices
