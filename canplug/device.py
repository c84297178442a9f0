"""A device at run time: its codecs and wire ids, the latest-state cache,
freshness, command staging, actions and faults.

A device receives one or more feedback streams (:class:`RxStream`), each
with its own freshness: the replies to its commands, each message it
broadcasts, each query's answers. Its health is the worst of the streams that
count for health. It sends commands (:class:`Command`), each with its
interfaces, its rate and the reply it owes, or none, and actions: named
frames prebuilt when the device is.

Feedback is timestamped with the time the host drained it. It is the newest
state the device reported, not necessarily the state after the last command
was applied: firmware may answer with a measurement taken before it.

What the device type's Python code does wrong (a conversion that raises,
returns a non-finite value or an unknown key) costs only this device, only
that frame: counted in ``command_errors`` / ``feedback_errors`` with the
reason in ``last_error``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
from pydantic import ValidationError

from canplug.addressing import is_shared, wire_id
from canplug.bus import CLOCK_STEP_S, RxHandler, route_key
from canplug.codec import MessageCodec, SignalCodec, closest_names, compile_message
from canplug.config_schema import BusSpec, DeviceSpec
from canplug.dbc import load_dbc
from canplug.device_faults import FaultMonitor
from canplug.device_type import (ActionSpec, CommandInterfaceSpec, DeviceType, DeviceTypeSpec,
                                 FeedbackSpec, LifecycleEvent, PolicySpec, SignalRange,
                                 StateInterfaceSpec, StreamKind)
from canplug.codegen import Encoder
from canplug.errors import ConfigError, DbcError, DeviceTypeError, EncodeError, FrameError, PluginError
from canplug.health import Freshness, FreshnessCounters, Health

__all__ = ["Health", "Route", "RxStream", "Query", "Command", "Action", "Device", "build_device",
           "check_device_type", "CLOCK_STEP_S"]

_NAN = math.nan
_NEVER_NS = 1 << 62  # a timeout that never expires (a query asked once stays fresh)
_WORST = {Health.OK: 0, Health.STALE: 1, Health.LOST: 2}

QueryListener = Callable[["Device", str, int], None]
"""Told (device, query name, drain time) when a query's answer arrives."""

FrameHandler = RxHandler
"""``handle(msg, now_ns, skipped=0) -> known``: one received frame of a route
(see :class:`~canplug.bus.RxHandler`), decoded with the device's own codec."""


def _range_covers_field(sig: SignalCodec) -> bool:
    """Whether an integer signal's DBC range holds every value its bit field
    can carry (so no decoded value can be out of range)."""
    ends = (sig.raw_low * sig.scale + sig.offset, sig.raw_high * sig.scale + sig.offset)
    return sig.minimum <= min(ends) and max(ends) <= sig.maximum


@dataclass(frozen=True, slots=True)
class Route:
    """Where a device's message travels: its codec, wire id, whether the
    wire id is shared by every device of the type (payload addressing), and
    its frame format: CAN FD (``fd``, the DBC message's), switching to the
    bus's data bitrate (``bitrate_switch``) or not."""

    codec: MessageCodec
    wire_id: int
    extended: bool
    node_signal: str | None
    fd: bool = False
    bitrate_switch: bool = False

    @property
    def shared(self) -> bool:
        """Whether devices are told apart by a payload signal, not by the id."""
        return self.node_signal is not None

    @property
    def key(self) -> int:
        """The wire id as a dictionary key (see :func:`~canplug.bus.route_key`)."""
        return route_key(self.wire_id, self.extended)

    def frame(self, data: bytes) -> can.Message:
        """A data frame of this route carrying ``data``, in the route's frame
        format (classic, or CAN FD with or without a bitrate switch)."""
        msg = can.Message(arbitration_id=self.wire_id, is_extended_id=self.extended, dlc=len(data),
                          is_fd=self.fd, bitrate_switch=self.bitrate_switch, check=False)
        # The payload stays immutable bytes (python-can would copy it into a
        # bytearray): the virtual bus's deepcopy of it is three times cheaper,
        # and CanBus.send hands a bytearray to the backends that want one.
        msg.data = data  # type: ignore[assignment]
        return msg


@dataclass(eq=False)
class RxStream:
    """One feedback stream: a message (or the frames of it whose signals
    equal ``match``), its kind, the state interfaces it feeds (local name ->
    signal), its freshness, and whether that counts in the device's health.

    ``awaiting``: a reply stream owed an answer to a frame sent (a miss when
    the next one goes out first). ``period_ns``: a broadcast's period.
    """

    name: str
    kind: StreamKind
    route: Route
    freshness: Freshness
    counts_for_health: bool = True
    signals: dict[str, str] = field(default_factory=dict)
    optional: frozenset[str] = frozenset()
    match: dict[str, float] = field(default_factory=dict)
    query: str | None = None
    period_ns: int | None = None
    rx: int = 0
    awaiting: bool = False
    coalesced: int = 0
    """Frames of this stream that a coalescing drain found behind a newer one
    and did not decode (they arrived: a reply among them answered)."""


@dataclass(frozen=True, eq=False)
class Query:
    """A compiled query: its name and spec (a ``query`` feedback stream), the
    request route (``None`` for a remote frame on the stream's id) and the
    stream its answers feed."""

    name: str
    spec: FeedbackSpec
    request: Route | None
    stream: RxStream


@dataclass(eq=False)
class Command:
    """A compiled command: its route, the local command interfaces it carries
    (local name -> signal), fixed signal values, the reply it owes (or
    ``None``), the most it is sent (``rate_hz``), and the signals whose range
    the device rejects rather than clamps."""

    name: str
    route: Route
    interfaces: dict[str, str]
    fixed: dict[str, float]
    reply: RxStream | None
    rate_hz: float | None = None
    reject: dict[str, tuple[float, float]] = field(default_factory=dict)
    direct: Encoder | None = None
    """The generated encoder reading the command interfaces' values straight
    from the device's command dict (a device type with no ``convert_command``
    of its own, no interface on ``reject``), else ``None``."""


@dataclass(frozen=True, eq=False)
class Action:
    """A compiled action: its payload on its message's route, and the stream
    the device answers it on (``None``: no answer)."""

    name: str
    route: Route
    payload: bytes
    reply: RxStream | None

    def frame(self) -> can.Message:
        """A new frame of the action (one object per use: the executor tells
        the device which frames did not go out by identity)."""
        return self.route.frame(self.payload)


def owe_replies(streams: Iterable[RxStream]) -> None:
    """Frames owing a reply on each of ``streams`` went out: each is owed one
    now, and one still owed from before the frames counts as missed."""
    for stream in streams:
        if stream.awaiting:
            stream.freshness.on_missed()
        stream.awaiting = True


_ENABLE = "enable"  # a frame kind: re-enabling actions after disable / the watchdog
_ACTION = "action"
_COMMAND = "command"


class Device:
    """One device instance: cache, freshness, commands, actions, faults.

    State interface values live in :attr:`state` keyed by the local interface
    name (``position``). Commands are staged by local name in
    :attr:`commands` and persist until set again, like ros2_control command
    interfaces; ``NaN`` means "not set".
    """

    def __init__(
        self,
        *,
        spec: DeviceSpec,
        device_type: DeviceType,
        policy: PolicySpec,
        streams: list[RxStream],
        queries: list[Query],
        command_messages: list[Command],
        actions: dict[str, Action],
        faults: list[FaultMonitor],
        claimed: dict[int, str],
        bus: str,
    ) -> None:
        self.name = spec.name
        self.node_id = spec.node_id
        self.joint = spec.joint_name
        self.bus = bus
        self.device_type = device_type
        self.policy = policy
        self.streams = streams
        self.queries = queries
        self.command_messages = command_messages
        self.actions = actions
        self.fault_monitors = faults
        self.claimed_ids = claimed
        """Route key -> DBC message, for every message of the type at this node
        (used or not): the device's address space on its bus."""
        type_spec = device_type.spec
        self.on_stale = policy.on_stale
        self.health_state = Health.LOST
        self.state_specs: Mapping[str, StateInterfaceSpec] = type_spec.state_interfaces
        self.command_specs: Mapping[str, CommandInterfaceSpec] = type_spec.command_interfaces
        self.state: dict[str, float] = {name: _NAN for name in self.state_specs}
        defaults = {n: (s.default if s.default is not None else _NAN) for n, s in self.command_specs.items()}
        defaults.update(spec.command_defaults)
        self.commands: dict[str, float] = defaults
        self.last_command: dict[str, float] | None = None
        self.zero_command: dict[str, float] = dict(type_spec.zero_command)
        self.query_listener: QueryListener | None = None
        self.interface_streams: dict[str, RxStream] = {}
        """Local state interface -> the (first) stream feeding it."""
        for stream in streams:
            for local in stream.signals:
                self.interface_streams.setdefault(local, stream)
        self.rx = 0
        self.dirty = False
        """Set when a frame changed :attr:`state` (the system clears it when it
        has copied the state)."""
        self.tx = 0
        self.unsent = 0  # frames of this device's cycles that did not go out
        self.clamped = 0
        self.rejected = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.timestamp_steps = 0
        self.unmatched = 0
        self.malformed = 0
        self.out_of_range_rx = 0
        self.command_errors = 0
        self.feedback_errors = 0
        self.last_error: str | None = None
        self._disabled = False
        self._pending_actions: list[str] = []
        self._cycle_error = False
        # this cycle's frames: id(frame) -> (frame, kind, reply stream or None, action name)
        self._cycle: dict[int, tuple[can.Message, str, RxStream | None, str | None]] = {}
        self._owed: dict[RxStream, int] = {}
        self.reuse_frames = False
        """Whether :meth:`frames_for_cycle` may hand out the same frame object
        for a command cycle after cycle, its payload replaced: only when every
        frame is sent before ``write()`` returns, by a backend that only reads
        it (see :attr:`~canplug.bus.CanBus.reads_frames_only`). Set by
        :class:`~canplug.system.CanSystem`."""
        self._frames: dict[int, can.Message] = {}  # the reused frame of each command, by id(command)
        self._reject_feedback = policy.feedback_out_of_range == "reject"

    # ---- summaries -----------------------------------------------------
    @property
    def health_streams(self) -> list[RxStream]:
        """The streams whose freshness makes the device's health."""
        return [s for s in self.streams if s.counts_for_health]

    def stream_named(self, name: str) -> RxStream:
        """The feedback stream called ``name``."""
        for stream in self.streams:
            if stream.name == name:
                return stream
        raise KeyError(f"device {self.name!r} has no stream {name!r}; known: "
                       f"{[s.name for s in self.streams]}")

    @property
    def reply_stream(self) -> RxStream | None:
        """The first reply stream, if the device has one."""
        return next((s for s in self.streams if s.kind == "reply"), None)

    @property
    def freshness(self) -> Freshness:
        """The freshness of the device's main stream (its first reply stream,
        else its first stream counting for health, else its first)."""
        main = self.reply_stream or next(iter(self.health_streams), None) or self.streams[0]
        return main.freshness

    @property
    def stamp_ns(self) -> int | None:
        """When the newest frame of the main stream was drained, or ``None``."""
        return self.freshness.stamp_ns

    @property
    def command_route(self) -> Route | None:
        """The route of the first command, if any."""
        return self.command_messages[0].route if self.command_messages else None

    @property
    def feedback_route(self) -> Route | None:
        """The route of the first reply stream, if any."""
        stream = self.reply_stream
        return None if stream is None else stream.route

    @property
    def missed(self) -> int:
        """Expected replies (and failed queries) that did not come."""
        return sum(s.freshness.counters.missed for s in self.streams)

    @property
    def fault(self) -> str | None:
        """The confirmed faults' names, joined, or ``None`` when there is none."""
        names = [n for monitor in self.fault_monitors for n in monitor.active]
        return ", ".join(names) if names else None

    @property
    def fault_code(self) -> int:
        """The first fault signal's confirmed value (0: none)."""
        return self.fault_monitors[0].value if self.fault_monitors else 0

    @property
    def faults(self) -> int:
        """Fault events: confirmed changes to a nonzero value, over every fault signal."""
        return sum(m.events for m in self.fault_monitors)

    @property
    def fault_changes(self) -> int:
        """Changes of a fault signal's raw value from frame to frame, confirmed or not."""
        return sum(m.changes for m in self.fault_monitors)

    def counters(self) -> FreshnessCounters:
        """Freshness events summed over the device's streams."""
        total = FreshnessCounters()
        for stream in self.streams:
            c = stream.freshness.counters
            total.missed += c.missed
            total.stale_events += c.stale_events
            total.lost_events += c.lost_events
            total.recoveries += c.recoveries
        return total

    def routes(self) -> list[Route]:
        """Every route the device uses: commands, actions, streams, query requests."""
        out = [c.route for c in self.command_messages]
        out.extend(a.route for a in self.actions.values())
        out.extend(s.route for s in self.streams)
        out.extend(q.request for q in self.queries if q.request is not None)
        return list({id(r): r for r in out}.values())  # a route may serve several roles

    @property
    def has_joint(self) -> bool:
        """Whether any of the device's interfaces is joint-scoped."""
        return (any(i.scope == "joint" for i in self.state_specs.values())
                or any(i.scope == "joint" for i in self.command_specs.values()))

    def interface_name(self, local: str, spec: StateInterfaceSpec | CommandInterfaceSpec) -> str:
        """The full interface name: ``<joint>/x`` or ``<device>/x``."""
        return f"{self.joint if spec.scope == 'joint' else self.name}/{local}"

    # ---- receive -------------------------------------------------------
    def rx_routes(self) -> list[tuple[Route, FrameHandler]]:
        """Each distinct route the device receives on, with its frame handler."""
        by_route: dict[int, tuple[Route, list[RxStream]]] = {}
        for stream in self.streams:
            by_route.setdefault(id(stream.route), (stream.route, []))[1].append(stream)
        return [(route, self._handler(route, streams)) for route, streams in by_route.values()]

    def coalesce_signals(self, route: Route) -> tuple[list[str], list[str]]:
        """What a coalescing drain must tell apart on ``route``, as signal
        names: the signals that say which of the device's streams a frame
        feeds (the message's multiplexers, the streams' ``match`` signals),
        and the fault signals whose change must not be coalesced away."""
        codec = route.codec
        kinds = list(codec.multiplexers)
        faults: list[str] = []
        for stream in self.streams:
            if stream.route is route:
                kinds.extend(s for s in stream.match if s not in kinds)
                faults.extend(m.signal for m in self.fault_monitors
                              if m.signal in codec.signals and m.signal not in faults
                              and (m.streams is None or stream.name in m.streams))
        return kinds, faults

    def _handler(self, route: Route, streams: list[RxStream]) -> FrameHandler:
        codec = route.codec
        decode = codec.decoder
        last: list[tuple[float, bytes | bytearray] | None] = [None]
        convert = self.device_type.convert_feedback
        identity = type(self.device_type).convert_feedback is DeviceType.convert_feedback
        state = self.state
        monitors = [m for m in self.fault_monitors if m.signal in codec.signals
                    and (m.streams is None or any(s.name in m.streams for s in streams))]
        # The signals whose values are used and could be bad: IEEE floats (NaN,
        # infinities) and integers whose DBC range is narrower than their bit
        # field (out of range). Any other integer field is always good.
        checks: list[tuple[str, float, float]] = []
        for name in {sig for s in streams for sig in (*s.signals.values(), *s.match)} | {
                m.signal for m in monitors}:
            sig = codec.signals[name]
            if sig.is_float or not _range_covers_field(sig):
                checks.append((name, sig.minimum, sig.maximum))
        isfinite = math.isfinite
        # one stream, every frame its own: full frames take the short path (a short
        # frame, lacking a signal, is judged by the general one: optional or malformed)
        simple = len(streams) == 1 and not streams[0].match and streams[0].query is None
        only = streams[0]
        pairs = tuple(only.signals.items())
        freshness = only.freshness

        def validate(signals: Mapping[str, float]) -> None:
            """Validate first: a malformed frame is malformed, however it is stamped."""
            out_of_range = False
            for name, low, high in checks:
                value = signals.get(name)
                if value is None:
                    continue
                if not isfinite(value):
                    self.malformed += 1
                    raise FrameError(f"{self.name}: {codec.name}.{name} is {value}, expected a "
                                     f"finite number")
                if not low <= value <= high:
                    out_of_range = True
            if out_of_range:
                self.out_of_range_rx += 1
                if self._reject_feedback:
                    self.malformed += 1
                    raise FrameError(f"{self.name}: {codec.name} carries a value outside its "
                                     f"signal's DBC range (policy feedback_out_of_range: reject)")

        def judged(msg: can.Message, data: bytes | bytearray) -> tuple[float, bytes | bytearray] | None:
            """A frame older than the newest one taken, or the very same frame
            again (same timestamp, same bytes), must not overwrite newer state:
            ``None`` for such a frame (counted), else what to remember of it."""
            stamp = msg.timestamp
            if not (isinstance(stamp, int | float) and isfinite(stamp) and stamp > 0):
                stamp = 0.0  # no (usable) timestamp: never judged
            previous = last[0]
            if stamp and previous is not None:
                if stamp < previous[0]:
                    if previous[0] - stamp <= CLOCK_STEP_S:
                        self.out_of_order += 1
                        return None
                    self.timestamp_steps += 1  # the stamping clock stepped: a new baseline
                elif stamp == previous[0] and data == previous[1]:
                    self.duplicates += 1
                    return None
            return (stamp, data)  # an unstamped frame resets the baseline

        def observe_faults(signals: Mapping[str, float], taken: Sequence[RxStream]) -> None:
            for monitor in monitors:
                if monitor.streams is not None and not any(s.name in monitor.streams for s in taken):
                    continue
                value = signals.get(monitor.signal)
                if value is not None and monitor.observe(int(value)):
                    self._pending_actions.extend(self.device_type.spec.on_fault)

        def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
            data = msg.data
            signals = decode(data)
            if checks:
                validate(signals)
            if simple:
                try:
                    values = {local: signals[signal] for local, signal in pairs}
                except KeyError:
                    return general(msg, now_ns, signals, skipped)  # a short frame: judged in full
                newest = judged(msg, data)
                if newest is None:
                    return True
                if not identity:
                    values = self._converted(convert, values, codec.name)
                last[0] = newest
                self.rx += 1
                state.update(values)
                self.dirty = True
                freshness.on_good_frame(now_ns)
                only.rx += 1
                if skipped:
                    only.coalesced += skipped
                only.awaiting = False
                if monitors:
                    observe_faults(signals, streams)
                return True
            return general(msg, now_ns, signals, skipped)

        def general(msg: can.Message, now_ns: int, signals: Mapping[str, float],
                    skipped: int = 0) -> bool:
            data = msg.data
            taken: list[tuple[RxStream, dict[str, float]]] = []
            for stream in streams:
                if stream.match and any(signals.get(k) != v for k, v in stream.match.items()):
                    continue
                values: dict[str, float] = {}
                for local, signal in stream.signals.items():
                    value = signals.get(signal)
                    if value is None:
                        if local in stream.optional:
                            continue  # optional in short frames: keep the previous value
                        self.malformed += 1
                        raise FrameError(
                            f"{self.name}: {codec.name} of {len(data)} bytes lacks signal {signal!r}"
                        )
                    values[local] = value
                taken.append((stream, values))
            newest = judged(msg, data)
            if newest is None:
                return True
            converted = taken if identity else [
                (stream, self._converted(convert, values, codec.name)) for stream, values in taken]
            last[0] = newest
            self.rx += 1
            if not taken:
                self.unmatched += 1  # e.g. the answer to a register nobody asked for
            for stream, values in converted:
                state.update(values)
                self.dirty = True
                stream.freshness.on_good_frame(now_ns)
                stream.rx += 1
                if skipped:
                    stream.coalesced += skipped
                stream.awaiting = False
                if stream.query is not None and self.query_listener is not None:
                    self.query_listener(self, stream.query, now_ns)
            if monitors:
                observe_faults(signals, [stream for stream, _ in taken])
            return True

        return handle

    def _converted(self, convert: Callable[[Mapping[str, float]], Mapping[str, float]],
                   values: dict[str, float], message: str) -> dict[str, float]:
        """The plugin's conversion of one stream's values, checked: a conversion
        that raises, or returns a non-finite value or a key that is not a state
        interface, is a feedback error of this device: the frame is dropped,
        and the bus counts it in ``dispatch_errors`` (a fault of the code, not
        of the frame)."""
        if not values:
            return values
        try:
            out = dict(convert(values))
            for key, value in out.items():
                if key not in self.state:
                    raise ValueError(f"returned {key!r}, not a state interface "
                                     f"({sorted(self.state)})")
                if not math.isfinite(value):
                    raise ValueError(f"returned {value} for {key!r}, expected a finite number")
        except Exception as exc:  # a plugin's bug costs this device this frame
            self.feedback_errors += 1
            self.last_error = (f"convert_feedback of {message} failed: {type(exc).__name__}: "
                               f"{exc}")
            raise PluginError(self.last_error) from None
        return out

    def age_ns(self, now_ns: int) -> int | None:
        """Age of the stalest health stream's newest frame, or ``None`` if one
        has not received anything yet."""
        ages = [s.freshness.age_ns(now_ns) for s in self.health_streams]
        if not ages or any(a is None for a in ages):
            return None
        return max(a for a in ages if a is not None)

    def has_fresh_rx(self, now_ns: int) -> bool:
        """Every health stream's newest frame is younger than its stale timeout."""
        streams = self.health_streams
        for stream in streams:
            age = stream.freshness.age_ns(now_ns)
            if age is None or age > stream.freshness.stale_timeout_ns:
                return False
        return bool(streams)

    def health(self, now_ns: int) -> Health:
        """Advance every stream's state machine to ``now_ns``; return the worst
        of those that count for health."""
        worst = Health.OK
        for stream in self.streams:
            state = stream.freshness.evaluate(now_ns)
            if stream.counts_for_health and _WORST[state] > _WORST[worst]:
                worst = state
        self.health_state = worst
        return worst

    # ---- transmit ------------------------------------------------------
    def stage(self, local: str, value: float) -> None:
        """Set a command interface value (NaN clears it)."""
        self.commands[local] = value

    def frames_for_cycle(self, due: Sequence[Command] | None = None) -> list[can.Message]:
        """This cycle's frames for the device: the ``due`` commands (default:
        all), with its ``on_stale`` policy applied to the health judged by the
        last ``read()``, re-enabling actions first when due, and the actions of
        faults confirmed since the last cycle. A command that fails to encode
        is skipped and counted (see :attr:`cycle_failed`)."""
        self._cycle.clear()
        self._owed.clear()
        self._cycle_error = False
        commands = self.command_messages if due is None else due
        degraded = self.health_state is not Health.OK
        if not degraded and not self._disabled and not self._pending_actions:
            return self._commands_only(commands)
        frames: list[can.Message] = []
        pending, self._pending_actions = self._pending_actions, []
        for name in pending:
            self._add_action(frames, name, _ACTION)
        if degraded and self.on_stale == "disable":
            self._disabled = True
            for name in self.device_type.spec.on_deactivate:
                self._add_action(frames, name, _ACTION)
        else:
            if self._disabled:
                self._disabled = False  # recovered: enable again before commanding
                for name in self.device_type.spec.recover_actions:
                    self._add_action(frames, name, _ENABLE)
            zero = degraded and self.on_stale == "zero"
            values = {**self.commands, **self.zero_command} if zero else self.commands
            sent_any = False
            for command in commands:
                msg = self.encode_command(command, values)
                if msg is None:
                    continue
                sent_any = True
                self._note(frames, msg, _COMMAND, command.reply, None)
            if commands and not zero:
                self.last_command = dict(self.commands) if sent_any else None
        owe_replies(self._owed)
        self.tx += len(frames)
        return frames

    def _commands_only(self, commands: Sequence[Command]) -> list[can.Message]:
        """:meth:`frames_for_cycle` of a healthy device with no action to send:
        the commands' frames, those with a generated encoder without a call of
        their own, in reused frame objects when :attr:`reuse_frames`."""
        values = self.commands
        cycle = self._cycle
        owed = self._owed
        reused = self._frames
        frames: list[can.Message] = []
        for command in commands:
            direct = command.direct
            msg: can.Message | None
            if direct is None:
                msg = self.encode_command(command, values)
            else:
                try:
                    data, clamped = direct(values)
                except EncodeError:
                    msg = self.encode_command(command, values)  # unset: judged the careful way
                else:
                    if clamped:
                        self.clamped += clamped
                    msg = reused.get(id(command)) if self.reuse_frames else None
                    if msg is None:
                        msg = command.route.frame(data)
                        if self.reuse_frames:
                            reused[id(command)] = msg
                    else:
                        msg.data = data  # type: ignore[assignment]  # bytes: see Route.frame
                        msg.dlc = len(data)
            if msg is None:
                continue
            frames.append(msg)
            reply = command.reply
            cycle[id(msg)] = (msg, _COMMAND, reply, None)
            if reply is not None:
                owed[reply] = owed.get(reply, 0) + 1
        if commands:
            self.last_command = dict(values) if frames else None
        owe_replies(owed)
        self.tx += len(frames)
        return frames

    @property
    def awaiting_reply(self) -> bool:
        """Whether a reply is owed on one of the device's reply streams."""
        return any(s.awaiting for s in self.streams if s.kind == "reply")

    @property
    def reenable_pending(self) -> bool:
        """Whether the next cycle sends the ``on_recover`` actions first (the
        device was disabled by its policy or the watchdog, or those actions did
        not go out)."""
        return self._disabled

    @property
    def cycle_failed(self) -> bool:
        """Whether a command of the last :meth:`frames_for_cycle` failed to encode."""
        return self._cycle_error

    def _note(self, frames: list[can.Message], msg: can.Message, kind: str,
              reply: RxStream | None, action: str | None) -> None:
        frames.append(msg)
        self._cycle[id(msg)] = (msg, kind, reply, action)
        if reply is not None:
            self._owed[reply] = self._owed.get(reply, 0) + 1

    def _add_action(self, frames: list[can.Message], name: str, kind: str) -> None:
        action = self.actions[name]
        self._note(frames, action.frame(), kind, action.reply, name)

    def encode_command(self, command: Command, values: Mapping[str, float]) -> can.Message | None:
        """The frame of ``command`` for interface ``values``, or ``None`` when a
        value is unset or not finite, out of range on an interface configured
        to ``reject``, or the conversion failed (counted in ``command_errors``)."""
        route = command.route
        direct = command.direct
        if direct is not None:
            try:
                data, clamped = direct(values)
            except EncodeError:
                if any(not math.isfinite(values[name]) for name in command.interfaces):
                    return None  # unset (NaN): not sent, no error
                raise  # pragma: no cover - the encoder raises only for non-finite values
            self.clamped += clamped
            return route.frame(data)
        local = {name: values[name] for name in command.interfaces}
        for value in local.values():
            if not math.isfinite(value):
                return None
        try:
            converted = self.device_type.convert_command(local) if local else local
            signals: dict[str, float] = {}
            for name, value in converted.items():
                signal = command.interfaces.get(name)
                if signal is None:
                    raise ValueError(f"returned {name!r}, not a command interface of "
                                     f"{command.name} ({sorted(command.interfaces)})")
                if not math.isfinite(value):
                    raise ValueError(f"returned {value} for {name!r}, expected a finite number")
                signals[signal] = value
            for signal, (low, high) in command.reject.items():
                if signal in signals and not low <= signals[signal] <= high:
                    self.rejected += 1
                    return None
            signals.update(command.fixed)
            data, clamped = route.codec.encode(signals)
        except Exception as exc:  # a plugin's bug costs this device this frame
            self.command_errors += 1
            self._cycle_error = True
            self.last_error = f"command {command.name} failed: {type(exc).__name__}: {exc}"
            return None
        self.clamped += clamped
        return route.frame(data)

    def encode(self, values: Mapping[str, float]) -> can.Message | None:
        """The first command's frame for ``values`` (see :meth:`encode_command`)."""
        if not self.command_messages:
            return None
        return self.encode_command(self.command_messages[0], values)

    def withdraw_frame(self, frame: can.Message) -> None:
        """``frame``, one of this device's cycle frames, was not sent after all
        (skipped past the plan's deadline, superseded, refused by the bus): it
        does not count in ``tx``. A reply it owed is owed no more (once no frame
        of the cycle owing that reply went out); a re-enabling action is sent
        again next cycle, a fault's action too."""
        entry = self._cycle.pop(id(frame), None)
        if entry is None or entry[0] is not frame:
            return
        _, kind, reply, action = entry
        self.tx -= 1
        self.unsent += 1
        if reply is not None:
            left = self._owed.get(reply, 0) - 1
            self._owed[reply] = left
            if left <= 0:
                reply.awaiting = False
        if kind == _ENABLE:
            self._disabled = True
        elif kind == _ACTION and action in self.device_type.spec.on_fault and action is not None:
            self._pending_actions.append(action)

    def require_reenable(self) -> None:
        """The device was made safe behind the control loop's back (the command
        watchdog): its next cycle sends the ``on_recover`` actions before any
        command."""
        self._disabled = True

    def safe_frames(self) -> list[can.Message]:
        """What the command watchdog sends: the zero command (of every command
        the zero command sets), then the ``on_watchdog`` actions."""
        frames: list[can.Message] = []
        if self.zero_command:
            values = {**self.commands, **self.zero_command}
            for command in self.command_messages:
                if set(command.interfaces) & set(self.zero_command):
                    msg = self.encode_command(command, values)
                    if msg is not None:
                        frames.append(msg)
        frames.extend(self.lifecycle_messages("watchdog"))
        return frames

    def lifecycle_messages(self, event: LifecycleEvent) -> list[can.Message]:
        """The frames of the device type's actions for ``event``."""
        return [self.actions[name].frame() for name in self.device_type.spec.actions_for(event)]

    def action_frame(self, name: str) -> can.Message:
        """A frame of action ``name``; :class:`KeyError` naming the known ones."""
        try:
            return self.actions[name].frame()
        except KeyError:
            raise KeyError(f"device {self.name!r} has no action {name!r}; known: "
                           f"{sorted(self.actions)}") from None

    def query_message(self, query: Query) -> can.Message:
        """The request frame of ``query``: a data frame, or a remote frame on
        the response's wire id."""
        if query.request is None:
            response = query.stream.route
            return can.Message(arbitration_id=response.wire_id, is_extended_id=response.extended,
                               is_remote_frame=True, dlc=response.codec.length)
        route = query.request
        values = dict(query.spec.payload)
        if route.node_signal is not None:
            values[route.node_signal] = float(self.node_id)
        data, _ = route.codec.encode(values)
        return route.frame(data)


# ---- building a device -----------------------------------------------------

class _Compiler:
    """Compiles one device's messages once each, with their signal ranges."""

    def __init__(self, spec: DeviceSpec, device_type: DeviceType, bus: BusSpec) -> None:
        type_spec = device_type.spec
        self.type_spec = type_spec
        self.device_type = device_type
        self.bus = bus
        self.type_name = type_spec.name
        self.db = load_dbc(type_spec.dbc, encoding=type_spec.dbc_encoding)
        self.source = str(type_spec.dbc)
        self.node_id = spec.node_id
        self.device_name = spec.name  # names its streams and faults in the log
        self.ranges: dict[str, dict[str, SignalRange]] = {}
        used = type_spec.messages_used()
        # the device type's ranges are the plugin's business; the config's are the user's,
        # and their errors carry the key path of the config
        for origin, given in (("type", type_spec.signal_ranges), ("config", spec.signal_ranges)):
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
        self.routes: dict[str, Route] = {}

    def _message(self, name: str) -> Any:
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise DeviceTypeError(_unknown_message(name, (m.name for m in self.db.messages)),
                                  file=self.source) from None

    def route(self, name: str, where: str) -> Route:
        """The route of DBC message ``name`` (``where`` says which key names it)."""
        if name not in self.routes:
            try:
                codec = compile_message(self.db, name, self.ranges.get(name, {}), source=self.source)
            except DbcError as exc:
                raise DeviceTypeError(exc.message, file=exc.file, line=exc.line,
                                      key_path=where) from None
            if codec.is_fd and not self.bus.fd:
                raise ConfigError(
                    f"message {codec.name} of device type {self.type_name!r} is a CAN FD frame "
                    f"({codec.length} bytes, {self.source}); expected a bus with fd: true, found bus "
                    f"{self.bus.name!r} with fd: false", key_path="type")
            addressing = self.type_spec.addressing_of(name)
            if addressing is None:
                raise DeviceTypeError(f"message {name} has no addressing; expected 'addressing' "
                                      f"(every message) or 'message_addressing.{name}'",
                                      key_path=where)
            try:
                wire = wire_id(addressing, codec.frame_id, self.node_id, extended=codec.is_extended)
            except ConfigError as exc:
                raise exc.located(key_path="node_id") from None
            node_signal = addressing.signal if is_shared(addressing) else None
            if node_signal is not None and node_signal not in codec.signals:
                key = (f"message_addressing.{name}" if name in self.type_spec.message_addressing
                       else "addressing")
                raise DeviceTypeError(f"addressing signal {node_signal!r} is not a signal of "
                                      f"{codec.name} in {self.source}", key_path=f"{key}.signal")
            self.routes[name] = Route(codec=codec, wire_id=wire, extended=codec.is_extended,
                                      node_signal=node_signal, fd=codec.is_fd,
                                      bitrate_switch=codec.is_fd and self.bus.bitrate_switch)
        return self.routes[name]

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

    def claimed(self) -> dict[int, str]:
        """Route key -> message, for every DBC message of the type at this node
        under the type's addressing (messages it cannot address are left out)."""
        out: dict[int, str] = {}
        for message in self.db.messages:
            addressing = self.type_spec.addressing_of(message.name)
            if addressing is None:
                continue
            try:
                wire = wire_id(addressing, message.frame_id, self.node_id,
                               extended=bool(message.is_extended_frame))
            except ConfigError:
                continue  # an id this addressing cannot carry: never on the wire
            out.setdefault(route_key(wire, bool(message.is_extended_frame)), message.name)
        return out


def _unknown_message(name: str, known: Iterable[str]) -> str:
    return f"expected a message of the DBC, found {name!r}; {closest_names(name, known)}"


def _unknown_signal(signal: str, codec: MessageCodec, source: str) -> str:
    return (f"expected a signal of {codec.name} in {source}, found {signal!r}; "
            f"{closest_names(signal, codec.signals)}")


def _merged_policy(type_spec: DeviceTypeSpec, spec: DeviceSpec) -> PolicySpec:
    # A key the config leaves out, or sets to null, keeps the type's value;
    # but max_missed: null means something, "never stale by count", and is kept.
    given = spec.policy.model_dump(exclude_unset=True)
    merged = {**type_spec.policy.model_dump(),
              **{k: v for k, v in given.items() if v is not None or k == "max_missed"}}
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
        route = comp.route(fb.message, f"{where}.message")
        for signal in fb.match:
            comp.signal(route, signal, f"{where}.match.{signal}")
        health = type_spec.stream_counts_for_health(name)
        if fb.kind == "reply":
            stale = round(fb.stale_timeout_ms * 1e6) if fb.stale_timeout_ms is not None else stale_ns
            freshness = Freshness(stale_timeout_ns=stale, lost_timeout_ns=max(lost_ns, stale),
                                  max_missed=policy.max_missed, recover_after=policy.recover_after,
                                  name=f"device {comp.device_name}, stream {name}")
            streams.append(RxStream(name, "reply", route, freshness, health, match=dict(fb.match)))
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
            streams.append(RxStream(name, "broadcast", route, freshness, health, match=dict(fb.match),
                                    period_ns=None if period_ms is None else round(period_ms * 1e6)))
        else:
            request = comp.route(fb.request, f"{where}.request") if fb.request is not None else None
            if request is None and route.fd:
                raise DeviceTypeError(f"query {name!r}: expected a request message, found remote: "
                                      f"true for {route.codec.name}, a CAN FD frame (CAN FD has no "
                                      f"remote frames) in {comp.source}", key_path=f"{where}.remote")
            if request is not None:
                for signal in fb.payload:
                    comp.signal(request, signal, f"{where}.payload.{signal}", encode=True)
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
                match=dict(fb.match), query=name)
            streams.append(stream)
            queries.append(Query(name, fb, request, stream))
    return streams, queries


def _commands(comp: _Compiler, spec: DeviceSpec, streams: list[RxStream]) -> list[Command]:
    type_spec = comp.type_spec
    by_name = {s.name: s for s in streams}
    commands: dict[str, Command] = {}
    for name, cmd in type_spec.commands.items():
        route = comp.route(cmd.message, f"commands.{name}.message")
        fixed = dict(cmd.signals)
        for signal in fixed:
            comp.signal(route, signal, f"commands.{name}.signals.{signal}", encode=True)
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
    for local, mode in spec.out_of_range.items():
        if mode == "reject":
            for command in commands.values():
                rejected = command.interfaces.get(local)
                if rejected is not None:
                    codec_signal = command.route.codec.signals[rejected]
                    command.reject[rejected] = (codec_signal.minimum, codec_signal.maximum)
    identity = type(comp.device_type).convert_command is DeviceType.convert_command
    for command in commands.values():
        if identity and not command.reject:
            locals_, signals = zip(*command.interfaces.items()) if command.interfaces else ((), ())
            command.direct = command.route.codec.encoder(list(signals), command.fixed, keys=list(locals_))
    return list(commands.values())


def _actions(comp: _Compiler, device_type: DeviceType, node_id: int,
             streams: list[RxStream]) -> dict[str, Action]:
    by_name = {s.name: s for s in streams}
    out: dict[str, Action] = {}
    for name, action in device_type.spec.actions.items():
        where = f"actions.{name}"
        route = comp.route(action.message, f"{where}.message")
        default = _action_payload(comp, route, action, node_id, where)
        try:
            payload = bytes(device_type.action_payload(name, node_id, default))
        except Exception as exc:  # the plugin's code, run once here: its error is the type's
            raise DeviceTypeError(f"action_payload({name!r}, {node_id}) raised "
                                  f"{type(exc).__name__}: {exc}", key_path=where) from None
        limit = 64 if route.fd else 8
        if len(payload) > limit:
            raise DeviceTypeError(f"expected at most {limit} bytes for {route.codec.name}, "
                                  f"found {len(payload)}", key_path=where)
        out[name] = Action(name, route, payload,
                           by_name[action.reply] if action.reply is not None else None)
    return out


def _action_payload(comp: _Compiler, route: Route, action: ActionSpec, node_id: int,
                    where: str) -> bytes:
    raw = action.raw_bytes()
    if raw is not None:
        return raw
    values = dict(action.signals)
    for signal in values:
        comp.signal(route, signal, f"{where}.signals.{signal}", encode=True)
    if route.node_signal is not None:
        values[route.node_signal] = float(node_id)
    data, _ = route.codec.encode(values)
    return data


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
                                     confirm=fault.confirm,
                                     streams=frozenset({fault.stream}) if fault.stream else None,
                                     device=f"device {comp.device_name}"))
    return monitors


def build_device(spec: DeviceSpec, device_type: DeviceType, *, bus: str | BusSpec = "can0") -> Device:
    """Compile a device's codecs, routes, streams, commands, actions and fault
    monitors from its device type and config.

    ``bus`` is the bus the device is on: its :class:`~canplug.config_schema.BusSpec`
    (whether it is CAN FD, with a bitrate switch), or only its name for a
    classic CAN bus. The device's CAN FD messages go out as FD frames, with
    the bitrate switch when the bus has a faster data bitrate.

    Raises :class:`ConfigError` (a :class:`~canplug.errors.DbcError` for DBC
    faults) naming what is missing and which key of the device type names it,
    or a CAN FD message on a classic bus (key path ``type``).
    """
    type_spec = device_type.spec
    bus_spec = BusSpec(name=bus) if isinstance(bus, str) else bus
    comp = _Compiler(spec, device_type, bus_spec)
    policy = _merged_policy(type_spec, spec)
    streams, queries = _streams(comp, policy)
    _assign_interfaces(type_spec.state_interfaces, streams, comp)
    command_messages = _commands(comp, spec, streams)
    actions = _actions(comp, device_type, spec.node_id, streams)
    faults = _faults(comp, streams)
    for key, given in (("command_defaults", spec.command_defaults), ("out_of_range", spec.out_of_range)):
        unknown = set(given) - set(type_spec.command_interfaces)
        if unknown:
            name = sorted(unknown)[0]
            raise ConfigError(f"expected command interfaces of {type_spec.name} "
                              f"({sorted(type_spec.command_interfaces)}), found {name!r}",
                              key_path=f"{key}.{name}")
    return Device(spec=spec, device_type=device_type, policy=policy, streams=streams,
                  queries=queries, command_messages=command_messages, actions=actions,
                  faults=faults, claimed=comp.claimed(), bus=bus_spec.name)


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


def _assign_interfaces(interfaces: Mapping[str, StateInterfaceSpec], streams: list[RxStream],
                       comp: _Compiler) -> None:
    """Attach every state interface to the stream(s) whose frames feed it."""
    for name, iface in interfaces.items():
        where = f"state_interfaces.{name}"
        if iface.stream is not None:
            chosen = [s for s in streams if s.name == iface.stream]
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
        for stream in chosen:
            comp.signal(stream.route, iface.signal, f"{where}.signal")
            stream.signals[name] = iface.signal
            if iface.optional:
                stream.optional = stream.optional | {name}
