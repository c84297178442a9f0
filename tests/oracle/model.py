"""The oracle: what each device said, decoded without canplug's codec.

For every device of a configuration the oracle loads the device type's DBC
with cantools itself, rewrites the scale, offset and limits of every signal
that has a :class:`~canplug.device_type.SignalRange` (the type's, then the
device's own from the configuration: raw 0 is the minimum, raw ``2**n - 1``
the maximum), and computes the wire id of each feedback message from the
type's declared addressing (``fixed``, ``offset``, ``shift``, ``payload``)
with its own arithmetic. A frame the simulated devices send is routed by
that table (a payload-addressed frame by its node-id signal, decoded with
the candidate device's own DBC), decoded by cantools with that device's
ranges, matched to the device's streams by their ``match`` signals, judged
as the device-type schema says a frame is judged (a missing non-optional
signal, a non-finite value, a value outside its range under policy
``reject``: the frame refreshes nothing), put in each interface's declared
unit (``signal * scale + offset``), passed through the type's
``convert_feedback`` (the plugin's declared conversion), and kept as the
device's newest state. Fault signals are taken raw (the code the device
sent) and confirmed after ``confirm`` consecutive frames, as
:class:`~canplug.device_type.FaultSpec` says.

Id fields (bits of the arbitration id that carry a value, issue 22) are
read with the oracle's own shifts and masks from the declaration
(``id_fields``, ``received``, J1939's priority), their value ``raw * scale
+ offset``; a frame is a device's when the id's bits that are no data field
equal the address the oracle computes (the node id in its ``field``, each
constant and device parameter in its own; the parameters from the device,
its bus, the type's default).

Nothing here imports canplug's codec, router, device or fault monitor; it
reads only the declarations (``DeviceTypeSpec``, the configuration) and
calls the plugin's ``convert_feedback``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import cantools
from cantools.database.conversion import BaseConversion

from canplug import DeviceType
from canplug.config_model import BusSpec, DeviceSpec, SystemSpec
from canplug.device_type_spec import (AddressingSpec, FaultSpec, IdFieldSpec, ParameterRef,
                                      SignalRange)

__all__ = ["Frame", "OracleDevice", "Oracle", "Taken", "Judged", "wire_id_of", "node_range",
           "load_ranged_db", "fault_names"]

_NAN = math.nan


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame a simulated device sent: its stamp, id and payload."""

    stamp: float
    arbitration_id: int
    extended: bool
    remote: bool
    data: bytes


# ---- addressing, from the declaration ---------------------------------------------

def wire_id_of(addressing: AddressingSpec, dbc_id: int, node_id: int) -> int:
    """The wire id of DBC message ``dbc_id`` at ``node_id``, as the schema
    defines each scheme (``fixed`` and ``payload``: the declared or DBC id,
    ``offset``: base or DBC id plus the node, ``shift``: node << k | id,
    ``field``: the DBC id with the node id in bits lsb..lsb+width-1)."""
    if addressing.scheme == "offset":
        return (dbc_id if addressing.base is None else addressing.base) + node_id
    if addressing.scheme == "shift":
        assert addressing.shift is not None
        return (node_id << addressing.shift) | dbc_id
    if addressing.scheme == "field":
        assert addressing.lsb is not None and addressing.width is not None
        bits = ((1 << addressing.width) - 1) << addressing.lsb
        return (dbc_id & ~bits) | (node_id << addressing.lsb)
    return dbc_id if addressing.wire_id is None else addressing.wire_id


_J1939_PRIORITY = (26, 3)  # bits 28..26 of a J1939 message's id: data, any value received


def id_fields_of(device_type: DeviceType, message: Any, received: bool) -> dict[str, IdFieldSpec]:
    """The id fields of a DBC message in one direction, as the schema says:
    the type's (``received`` first for frames the device sends), J1939's
    priority for a message of VFrameFormat J1939PG that has none there."""
    spec = device_type.spec
    fields: dict[str, IdFieldSpec] = dict(spec.id_fields.get(message.name, {}))
    own = spec.received.get(message.name) if received else None
    if own is not None and own.id_fields is not None:
        fields = dict(own.id_fields)
    lsb, width = _J1939_PRIORITY
    if message.protocol == "j1939" and not any(
            (f.lsb < lsb + width and lsb < f.lsb + f.width) for f in fields.values()):
        fields = {"priority": IdFieldSpec(lsb=lsb, width=width), **fields}
    return fields


def addressing_of(device_type: DeviceType, spec: DeviceSpec, message: str,
                  received: bool) -> AddressingSpec:
    """A message's addressing for a device: the device's own, the type's
    ``received`` one for frames it sends, the message's, the type's."""
    own = spec.message_addressing.get(message)
    if own is not None:
        return own
    tspec = device_type.spec
    back = tspec.received.get(message) if received else None
    if back is not None and back.addressing is not None:
        return back.addressing
    addressing = tspec.message_addressing.get(message, tspec.addressing)
    assert addressing is not None, (tspec.name, message)
    return addressing


def field_value(spec: IdFieldSpec, arbitration_id: int) -> tuple[int, float]:
    """An id field's raw bits and physical value in an id."""
    raw = (arbitration_id >> spec.lsb) & ((1 << spec.width) - 1)
    value = raw - (1 << spec.width) if spec.signed and raw >> (spec.width - 1) else raw
    return raw, value * spec.scale + spec.offset


def _raw_of(spec: IdFieldSpec, value: float) -> int:
    """The raw bits of a fixed field's value (the declaration is checked by canplug)."""
    return round((value - spec.offset) / spec.scale) & ((1 << spec.width) - 1)


def node_range(device_type: DeviceType) -> tuple[int, int]:
    """The node ids every message of ``device_type`` can be addressed at: a
    wire id within the id width, a payload node id the node signal can hold."""
    spec = device_type.spec
    db = load_ranged_db(str(spec.dbc), ())
    high = 0x1FFF_FFFF
    for name in sorted(spec.messages_used()):
        message = db.get_message_by_name(name)
        addressing = spec.addressing_of(name)
        assert addressing is not None, (spec.name, name)
        limit = 0x1FFF_FFFF if message.is_extended_frame else 0x7FF
        if addressing.scheme == "offset":
            base = message.frame_id if addressing.base is None else addressing.base
            high = min(high, limit - base)
        elif addressing.scheme == "shift":
            assert addressing.shift is not None
            high = min(high, (limit - message.frame_id) >> addressing.shift)
        elif addressing.scheme == "payload":
            assert addressing.signal is not None
            signal = message.get_signal_by_name(addressing.signal)
            high = min(high, (1 << signal.length) - 1)
        elif addressing.scheme == "field":
            assert addressing.width is not None
            high = min(high, (1 << addressing.width) - 1)
    return 0, high


def _carries(stream: OStream, signal_name: str) -> bool:
    """Whether every frame of ``stream`` holds the signal, as cantools lays the
    message out: a signal of no multiplexer branch always; one of a branch
    when the stream's ``match`` selects that branch (nested branches each)."""
    message = stream.message
    if signal_name in stream.id_fields:
        return True  # in every frame's id
    signal = message.get_signal_by_name(signal_name)
    while signal.multiplexer_signal is not None:
        selected = stream.match.get(signal.multiplexer_signal)
        if selected is None or int(selected) not in (signal.multiplexer_ids or ()):
            return False
        signal = message.get_signal_by_name(signal.multiplexer_signal)
    return True


# ---- cantools, with the ranges rewritten --------------------------------------------

RangeKey = tuple[tuple[str, float, float], ...]
"""Signal ranges as a hashable key: ``(("Message.signal", minimum, maximum), ...)``."""


def range_key(*given: Mapping[str, SignalRange]) -> RangeKey:
    """The ranges of ``given`` (later ones override earlier ones), as a key."""
    merged: dict[str, SignalRange] = {}
    for ranges in given:
        merged.update(ranges)
    return tuple(sorted((k, r.minimum, r.maximum) for k, r in merged.items()))


@cache
def load_ranged_db(path: str, ranges: RangeKey) -> Any:
    """The DBC at ``path``, loaded by cantools, each signal of ``ranges``
    rewritten: scale ``(max - min) / (2**n - 1)``, offset ``min``, limits
    ``[min, max]`` (the documented rule, ``SignalRange``), unless the range
    restates the DBC (the same limits, the DBC's scale and offset the range's
    rounded to the digits written): then the DBC's own numbers stand.
    Cached per (file, ranges): never modified after."""
    db = cantools.database.load_file(path, database_format="dbc", strict=True)
    for key, minimum, maximum in ranges:
        message_name, _, signal_name = key.partition(".")
        signal = db.get_message_by_name(message_name).get_signal_by_name(signal_name)
        assert not signal.is_float, key
        span = (1 << signal.length) - 1
        scale, offset = (maximum - minimum) / span, minimum
        if not (signal.minimum == minimum and signal.maximum == maximum
                and _written(scale, signal.scale) and _written(offset, signal.offset)):
            signal.conversion = BaseConversion.factory(
                scale=scale, offset=offset, choices=signal.choices, is_float=False)
        signal.minimum = minimum
        signal.maximum = maximum
    return db


def _field_limits(spec: IdFieldSpec) -> tuple[float, float]:
    """An id field's physical limits: its ``minimum`` and ``maximum``, else
    what its bits hold."""
    low, high = ((-(1 << (spec.width - 1)), (1 << (spec.width - 1)) - 1) if spec.signed
                 else (0, (1 << spec.width) - 1))
    ends = sorted((low * spec.scale + spec.offset, high * spec.scale + spec.offset))
    return (ends[0] if spec.minimum is None else spec.minimum,
            ends[1] if spec.maximum is None else spec.maximum)


def _written(exact: float, written: float) -> bool:
    """``written`` is ``exact`` rounded to some 4 to 17 significant digits."""
    return written == exact or any(float(f"{exact:.{d}g}") == written for d in range(4, 18))


def fault_names(kind: str, value: int, names: Mapping[int, str]) -> list[str]:
    """What the snapshot should name for a confirmed fault value: a code's
    name (``fault code N`` without one), or one name per set bit of a bit
    mask (``bit n`` without one); nothing for 0."""
    if not value:
        return []
    if kind == "code":
        return [names.get(value, f"fault code {value}")]
    return [names.get(1 << bit, f"bit {bit}") for bit in range(value.bit_length()) if value >> bit & 1]


# ---- one device ---------------------------------------------------------------------

@dataclass(eq=False)
class OStream:
    """A feedback stream as the oracle knows it."""

    name: str
    message: Any  # cantools Message
    match: dict[str, float]
    id_fields: dict[str, IdFieldSpec] = field(default_factory=dict)  # of the frames it sends
    interfaces: dict[str, str] = field(default_factory=dict)  # local -> signal
    optional: set[str] = field(default_factory=set)
    stamp_ns: int | None = None
    rx: int = 0
    frame: bytes | None = None  # the newest frame taken


@dataclass(eq=False)
class OFault:
    """A fault signal and its confirmed value, as FaultSpec defines them."""

    name: str
    spec: FaultSpec
    message: str
    names: dict[int, str]
    value: int = 0
    events: int = 0
    last: int | None = None
    run: int = 0
    event: bool = False
    """Whether every stream carrying it is an event stream."""

    @property
    def confirm(self) -> int:
        """FaultSpec's ``confirm``: as given, else 1 on an event stream, 2 on any other."""
        return self.spec.confirm if self.spec.confirm is not None else 1 if self.event else 2

    def observe(self, raw: int) -> None:
        """One frame's raw value: ``confirm`` consecutive frames of one value
        make it the confirmed value; each confirmed change to a fault (non-zero,
        or a code not among the type's ``ok_codes``) is an event."""
        if raw == self.last:
            self.run += 1
        else:
            self.last, self.run = raw, 1
        if self.run >= self.confirm and raw != self.value:
            self.value = raw
            if raw not in self._ok:
                self.events += 1

    @property
    def _ok(self) -> tuple[int, ...]:
        return self.spec.ok_codes if self.spec.kind == "code" else (0,)

    @property
    def active(self) -> list[str]:
        """The confirmed value's names (none for a no-fault code)."""
        return [] if self.value in self._ok else fault_names(self.spec.kind, self.value, self.names)


@dataclass
class Judged:
    """A frame judged: accepted or not (``reason``, and the counter it
    counts in), its signals (physical, and raw for integers), whether a used
    signal is outside its range, and each matched stream's (converted) values."""

    accepted: bool = False
    reason: str | None = None
    count: str | None = None
    signals: dict[str, float] = field(default_factory=dict)
    raw: dict[str, int] = field(default_factory=dict)
    out_of_range: bool = False
    values: list[tuple[OStream, dict[str, float]]] = field(default_factory=list)


@dataclass
class Taken:
    """What the oracle made of one frame for one device."""

    device: OracleDevice
    message: str
    frame: Frame
    now_ns: int
    accepted: bool
    reason: str | None = None
    streams: list[str] = field(default_factory=list)
    signals: dict[str, float] = field(default_factory=dict)


class OracleDevice:
    """One device of the configuration, decoded by cantools with its own ranges."""

    def __init__(self, spec: DeviceSpec, device_type: DeviceType, bus: BusSpec) -> None:
        tspec = device_type.spec
        self.name = spec.name
        self.joint = spec.joint_name
        self.node_id = spec.node_id
        self.spec = spec
        self.bus = bus.name
        self.device_type = device_type
        self.type_spec = tspec
        self.db = load_ranged_db(str(tspec.dbc), range_key(tspec.signal_ranges, spec.signal_ranges))
        # device parameters: the device's own, its bus's, the type's default
        self.parameters: dict[str, float] = {}
        for pname, param in tspec.parameters.items():
            value = spec.parameters.get(pname, bus.parameters.get(pname, param.default))
            if value is not None:
                self.parameters[pname] = float(value)
        policy = tspec.policy.feedback_out_of_range
        override = getattr(spec.policy, "feedback_out_of_range", None)  # if a config may set it
        if override is not None:
            policy = override
        self.reject_out_of_range = policy == "reject"
        self.converts = type(device_type).convert_feedback is not DeviceType.convert_feedback
        # the node id of a payload-routed frame: a plugin's own lookup is the plugin's declaration
        self.own_node_lookup = type(device_type).node_id_of is not DeviceType.node_id_of
        self.streams: dict[str, OStream] = {}
        self.by_message: dict[str, list[OStream]] = {}
        for name, fb in tspec.feedback.items():
            message = self.db.get_message_by_name(fb.message)
            stream = OStream(name, message, self.values(fb.match),
                             id_fields_of(device_type, message, received=True))
            self.streams[name] = stream
            self.by_message.setdefault(fb.message, []).append(stream)
        self.scope: dict[str, str] = {}
        self.state: dict[str, float] = {}
        self.source: dict[str, tuple[str, bytes]] = {}  # local -> (message, frame) it came from
        for local, iface in tspec.state_interfaces.items():
            self.scope[local] = iface.scope
            self.state[local] = _NAN
            if iface.streams:
                chosen = [self.streams[name] for name in iface.streams]
            else:
                chosen = [s for s in self.streams.values()
                          if iface.signal in {sig.name for sig in s.message.signals} | set(s.id_fields)]
                # of a multiplexed message, the streams whose every frame carries it (the
                # schema's rule): those whose match selects a branch that has the signal
                carrying = [s for s in chosen if _carries(s, iface.signal)]
                chosen = carrying or chosen
            for stream in chosen:
                stream.interfaces[local] = iface.signal
                if iface.optional:
                    stream.optional.add(local)
        self.faults: list[OFault] = []
        for name, fspec in tspec.faults.items():
            if fspec.stream is not None:
                message = tspec.feedback[fspec.stream].message
                id_fields = self.streams[fspec.stream].id_fields
            else:
                carrier = next(s for s in self.streams.values()
                               if fspec.signal in {sig.name for sig in s.message.signals}
                               | set(s.id_fields))
                message, id_fields = carrier.message.name, carrier.id_fields
            if fspec.signal in id_fields:
                choices: Mapping[int, str] = id_fields[fspec.signal].names
            else:
                signal = self.db.get_message_by_name(message).get_signal_by_name(fspec.signal)
                choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
            names = dict(fspec.names) or dict(choices)
            kinds = ({tspec.feedback[fspec.stream].kind} if fspec.stream is not None else
                     {tspec.feedback[s.name].kind for s in self.by_message.get(message, ())})
            self.faults.append(OFault(name, fspec, message, names, event=kinds == {"event"}))
        self.rx = 0
        self.unmatched = 0
        self.malformed = 0
        self.out_of_range = 0
        self.feedback_errors = 0

    def values(self, given: Mapping[str, float | ParameterRef]) -> dict[str, float]:
        """Signal values with each ``{parameter: name}`` its parameter's value."""
        return {k: self.parameters[v.parameter] if isinstance(v, ParameterRef) else float(v)
                for k, v in given.items()}

    # ---- routing ------------------------------------------------------------
    def layout(self, message_name: str, received: bool) -> tuple[int, int | None, str | None]:
        """(address, key mask or ``None`` for an exact id, node signal) of a
        message in one direction: the addressing's id, each fixed id field's
        value in its bits, the data fields' bits out of the mask."""
        message = self.db.get_message_by_name(message_name)
        addressing = addressing_of(self.device_type, self.spec, message_name, received)
        wire = wire_id_of(addressing, message.frame_id, self.node_id)
        data = 0
        for spec in id_fields_of(self.device_type, message, received).values():
            bits = ((1 << spec.width) - 1) << spec.lsb
            if spec.value is not None or spec.parameter is not None:
                value = spec.value if spec.value is not None else self.parameters[str(spec.parameter)]
                wire = (wire & ~bits) | (_raw_of(spec, value) << spec.lsb)
            else:
                wire &= ~bits
                data |= bits
        node_signal = addressing.signal if addressing.scheme == "payload" else None
        return wire, (0x1FFF_FFFF & ~data) if data else None, node_signal

    def routes(self) -> Iterable[tuple[int, int | None, bool, str, str | None]]:
        """(wire id, mask of its address bits or ``None``: exact, extended,
        message, node signal or None) of each feedback message."""
        for message_name in self.by_message:
            message = self.db.get_message_by_name(message_name)
            wire, mask, node_signal = self.layout(message_name, received=True)
            yield wire, mask, bool(message.is_extended_frame), message_name, node_signal

    def claims(self, message_name: str, node_signal: str | None, data: bytes) -> bool:
        """Whether a frame on this device's wire id for ``message_name`` is its own."""
        if node_signal is None:
            return True
        message = self.db.get_message_by_name(message_name)
        if self.own_node_lookup:  # the plugin says how it packs the node id
            raise AssertionError(f"{self.type_spec.name} has its own node_id_of: not modelled")
        try:
            raw = message.decode(data, decode_choices=False, scaling=True, allow_truncated=True)
        except Exception:
            return False
        value = raw.get(node_signal)
        return value is not None and int(value) == self.node_id

    # ---- taking a frame ----------------------------------------------------
    def _used_signals(self, message_name: str) -> set[str]:
        used: set[str] = set()
        for stream in self.by_message.get(message_name, ()):
            used.update(stream.interfaces.values())
            used.update(stream.match)
        used.update(f.spec.signal for f in self.faults if f.message == message_name)
        return used

    def judge(self, message_name: str, data: bytes, arbitration_id: int = 0) -> Judged:
        """What a frame of this device's ``message_name`` (on ``arbitration_id``:
        its id fields) says, judged as the schema says (counters untouched,
        nothing kept)."""
        message = self.db.get_message_by_name(message_name)
        streams = self.by_message.get(message_name, ())
        id_fields = streams[0].id_fields if streams else {}
        out = Judged()
        if len(data) > message.length:
            out.reason, out.count = f"{len(data)} bytes, longer than {message.length}", "malformed"
            return out
        try:
            signals = message.decode(data, decode_choices=False, scaling=True, allow_truncated=True)
            raw = message.decode(data, decode_choices=False, scaling=False, allow_truncated=True)
        except Exception as exc:
            out.reason, out.count = f"cantools: {type(exc).__name__}: {exc}", "malformed"
            return out
        out.signals = {k: float(v) for k, v in signals.items()}
        out.raw = {k: int(v) for k, v in raw.items() if not message.get_signal_by_name(k).is_float}
        for name, spec in id_fields.items():  # the id's bits, by the oracle's own shifts
            out.raw[name], out.signals[name] = field_value(spec, arbitration_id)
        signals = {**signals, **{k: out.signals[k] for k in id_fields}}
        for name in sorted(self._used_signals(message_name)):
            if name not in signals:
                continue
            value = float(signals[name])
            if not math.isfinite(value):
                out.reason, out.count = f"{name} is {value}", "malformed"
                return out
            if name in id_fields:
                low, high = _field_limits(id_fields[name])
            else:
                sig = message.get_signal_by_name(name)
                low, high = sig.minimum, sig.maximum
            if low is not None and high is not None and not low <= value <= high:
                out.out_of_range = True
        if out.out_of_range and self.reject_out_of_range:
            out.reason, out.count = "out of range (policy reject)", "malformed"
            return out
        matched = [s for s in self.by_message.get(message_name, ())
                   if all(k in signals and signals[k] == v for k, v in s.match.items())]
        for stream in matched:
            picked: dict[str, float] = {}
            for local, signal in stream.interfaces.items():
                if signal not in signals:
                    if local in stream.optional:
                        continue
                    out.reason, out.count = f"{len(data)} bytes lack {signal!r}", "malformed"
                    return out
                iface = self.type_spec.state_interfaces[local]
                # the declared units: cantools' value, then the interface's scale and offset
                picked[local] = float(signals[signal]) * iface.scale + iface.offset
            if picked and self.converts:
                try:
                    converted = dict(self.device_type.convert_feedback(dict(picked)))
                    bad = [k for k, v in converted.items()
                           if k not in self.state or not math.isfinite(v)]
                except Exception as exc:  # the plugin's fault: the frame is dropped
                    bad = [f"{type(exc).__name__}: {exc}"]
                if bad:
                    out.reason, out.count = f"convert_feedback: {bad}", "feedback_errors"
                    return out
                picked = converted
            out.values.append((stream, picked))
        out.accepted = True
        return out

    def take(self, message_name: str, frame: Frame, now_ns: int) -> Taken:
        """Take one frame of this device's ``message_name``, drained at ``now_ns``."""
        judged = self.judge(message_name, frame.data, frame.arbitration_id)
        taken = Taken(self, message_name, frame, now_ns, judged.accepted, judged.reason,
                      [s.name for s, _ in judged.values], judged.signals)
        if judged.out_of_range:
            self.out_of_range += 1
        if not judged.accepted:
            if judged.count == "feedback_errors":
                self.feedback_errors += 1
            else:
                self.malformed += 1
            return taken
        self.rx += 1
        if not judged.values:
            self.unmatched += 1
        for stream, picked in judged.values:
            for local, value in picked.items():
                self.state[local] = value
                self.source[local] = (message_name, frame.data)
            stream.stamp_ns = now_ns
            stream.rx += 1
            stream.frame = frame.data
        for fault in self.faults:
            if fault.message != message_name:
                continue
            if fault.spec.stream is not None and fault.spec.stream not in taken.streams:
                continue
            value = judged.raw.get(fault.spec.signal)
            if value is not None:
                fault.observe(value)
        return taken

    # ---- what the host sends ------------------------------------------------
    def host_roles(self) -> Iterable[tuple[str, str, str, int, int | None, bool, bool]]:
        """(kind, name, message, wire id, mask of its address bits or
        ``None``, extended, remote) of every frame the host may send this
        device: commands, actions, query requests (a remote query: a remote
        frame on its stream's id)."""
        spec = self.type_spec
        items: list[tuple[str, str, str, bool]] = []
        items += [("command", n, c.message, False) for n, c in spec.commands.items()]
        items += [("action", n, a.message, False) for n, a in spec.actions.items()]
        for n, fb in spec.feedback.items():
            if fb.kind == "query":
                items.append(("query", n, fb.message if fb.remote else str(fb.request), fb.remote))
        for kind, name, message_name, remote in items:
            message = self.db.get_message_by_name(message_name)
            wire, mask, _ = self.layout(message_name, received=remote)
            yield (kind, name, message_name, wire, mask, bool(message.is_extended_frame), remote)

    def sent_role(self, kind: str, name: str, message_name: str, data: bytes,
                  arbitration_id: int = 0) -> bool:
        """Whether ``data`` on the role's wire id is that role's frame: an
        action's raw payload exactly, or every signal the role fixes (an
        action's, a command's ``signals``, a query's ``payload``, the node id
        of a payload-routed message) at its value."""
        spec = self.type_spec
        if kind == "action":
            raw = spec.actions[name].raw_bytes()
            if raw is not None:
                return data == raw
            fixed = self.values(spec.actions[name].signals)
        elif kind == "command":
            fixed = self.values(spec.commands[name].signals)
        else:
            fixed = self.values(spec.feedback[name].payload)
        addressing = spec.addressing_of(message_name)
        if addressing is not None and addressing.scheme == "payload" and addressing.signal:
            fixed[addressing.signal] = float(self.node_id)
        message = self.db.get_message_by_name(message_name)
        try:
            signals = message.decode(data, decode_choices=False, scaling=True, allow_truncated=True)
        except Exception:
            return False
        for field_name, field_spec in id_fields_of(self.device_type, message, False).items():
            signals[field_name] = field_value(field_spec, arbitration_id)[1]
        return all(k in signals and math.isclose(signals[k], v, rel_tol=1e-12, abs_tol=1e-12)
                   for k, v in fixed.items())

    def interface_name(self, local: str) -> str:
        """``<joint>/x`` or ``<device>/x``."""
        return f"{self.joint if self.scope[local] == 'joint' else self.name}/{local}"


class Oracle:
    """Every device of a configuration, and the routing table of its buses."""

    def __init__(self, spec: SystemSpec, device_types: Mapping[str, DeviceType]) -> None:
        buses = {b.name: b for b in spec.bus_specs}
        self.devices = [OracleDevice(d, device_types[d.type], buses[spec.bus_of(d)])
                        for d in spec.devices]
        self.routes: dict[tuple[str, int, bool], list[tuple[OracleDevice, str, str | None]]] = {}
        self.masked: list[tuple[str, int, int, bool, OracleDevice, str]] = []
        for device in self.devices:
            for wire, mask, extended, message, node_signal in device.routes():
                if mask is not None:
                    self.masked.append((device.bus, wire, mask, extended, device, message))
                    continue
                self.routes.setdefault((device.bus, wire, extended), []).append(
                    (device, message, node_signal))
        self.unknown = 0
        self.ambiguous: list[str] = []

    def sent(self, bus: str, frame: Frame) -> list[tuple[OracleDevice, str, str]]:
        """What a frame the host sent on ``bus`` is: (device, role kind, role
        name), an action's exact payload first, then query requests, then
        commands (most specific first); empty when it is none of them."""
        order = {"action": 0, "query": 1, "command": 2}
        found: list[tuple[int, OracleDevice, str, str]] = []
        for device in self.devices:
            if device.bus != bus:
                continue
            for kind, name, message, wire, mask, extended, remote in device.host_roles():
                ident = frame.arbitration_id if mask is None else frame.arbitration_id & mask
                if (wire, extended) != (ident, frame.extended):
                    continue
                if frame.remote != remote:
                    continue
                if remote or device.sent_role(kind, name, message, frame.data,
                                              frame.arbitration_id):
                    found.append((order[kind], device, kind, name))
        found.sort(key=lambda item: item[0])
        return [(device, kind, name) for rank, device, kind, name in found if rank == found[0][0]]

    def device(self, name: str) -> OracleDevice:
        """The oracle device called ``name``."""
        return next(d for d in self.devices if d.name == name)

    def route(self, bus: str, frame: Frame) -> list[tuple[OracleDevice, str]]:
        """The devices (and their message) whose frame ``frame`` is."""
        if frame.remote:
            return []
        owners = [(device, message)
                  for device, message, node_signal in self.routes.get((bus, frame.arbitration_id,
                                                                       frame.extended), ())
                  if device.claims(message, node_signal, frame.data)]
        owners += [(device, message) for on, wire, mask, extended, device, message in self.masked
                   if on == bus and extended == frame.extended
                   and frame.arbitration_id & mask == wire]
        return owners

    def feed(self, bus: str, frames: Sequence[Frame], now_ns: int) -> list[Taken]:
        """The frames devices sent on ``bus``, all drained at ``now_ns``, in order."""
        routed: list[tuple[Frame, list[tuple[OracleDevice, str]]]] = []
        for frame in frames:
            owners = self.route(bus, frame)
            if not owners:
                self.unknown += 1
            elif len(owners) > 1:
                self.ambiguous.append(f"0x{frame.arbitration_id:X} {frame.data.hex()} claimed by "
                                      f"{[d.name for d, _ in owners]}")
            routed.append((frame, owners))
        return [device.take(message, frame, now_ns) for frame, owners in routed
                for device, message in owners]
