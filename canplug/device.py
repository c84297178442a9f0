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
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import can

from canplug.bus import CLOCK_STEP_S
from canplug.clock import arrival_ns
from canplug.device_parts import (MAX_PENDING, Action, Command, FrameHandler, Query, Route,
                                  RxStream, owe_replies)
from canplug.device_type import DeviceType
from canplug.errors import EncodeError, FrameError, PluginError, exception_text
from canplug.freshness import FreshnessCounters, Health
from canplug.signal_codec import ID_BYTES

if TYPE_CHECKING:
    from canplug.config_model import DeviceSpec
    from canplug.device_type_spec import (AddressingSpec, CommandInterfaceSpec, LifecycleEvent,
                                          PolicySpec, StateInterfaceSpec)
    from canplug.fault_monitor import FaultMonitor
    from canplug.freshness import Freshness
    from canplug.signal_codec import SignalCodec

__all__ = ["Health", "Route", "RxStream", "Query", "Command", "Action", "Device", "CLOCK_STEP_S"]

_NAN = math.nan
_STEP_NS = round(CLOCK_STEP_S * 1e9)
_WORST = {Health.OK: 0, Health.STALE: 1, Health.LOST: 2}

QueryListener = Callable[["Device", str, int], None]
"""Told (device, query name, drain time) when a query's answer arrives."""


def _range_covers_field(sig: SignalCodec) -> bool:
    """Whether an integer signal's DBC range holds every value its bit field
    can carry (so no decoded value can be out of range)."""
    ends = (sig.raw_low * sig.scale + sig.offset, sig.raw_high * sig.scale + sig.offset)
    return sig.minimum <= min(ends) and max(ends) <= sig.maximum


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
        addressing: Mapping[str, AddressingSpec] | None = None,
        claimed_masked: Sequence[tuple[int, int, str]] = (),
        parameters: Mapping[str, float] | None = None,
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
        self.claimed_masked = list(claimed_masked)
        """(route key, key mask, DBC message) of its messages with data in
        their id: the rest of its address space (a frame whose key, masked,
        is the key)."""
        self.parameters: dict[str, float] = dict(parameters or {})
        """The device's parameter values (see :class:`~canplug.device_type_spec.ParameterSpec`)."""
        self._addressing: Mapping[str, AddressingSpec] = dict(addressing or {})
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
        self.state_units: dict[str, str | None] = {}
        """Local state interface -> its unit (``rad``, ``°C``; ``None``: not known)."""
        self.command_units: dict[str, str | None] = {}
        """Local command interface -> its unit."""
        self.interface_streams: dict[str, RxStream] = {}
        """Local state interface -> the (first) stream feeding it."""
        self.interface_sources: dict[str, list[RxStream]] = {}
        """Local state interface -> every stream feeding it (the newest frame wins)."""
        for stream in streams:
            for local in stream.signals:
                self.interface_streams.setdefault(local, stream)
                self.interface_sources.setdefault(local, []).append(stream)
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
        self._now_ns = 0  # the host's time as the device last saw it (a read(), a write())
        self._owe_ns = 0  # when this cycle's frames owing replies went out
        self._reuse = False
        # a command with data in its id changes its frame's id each time: a new frame
        self._fixed_ids = not any(c.route.codec.id_bytes for c in command_messages)
        self._frames: dict[int, can.Message] = {}  # the reused frame of each command, by id(command)
        self.wall_stamps = False
        """Whether a frame stamped on the wall clock is placed on the host's
        clock by the wall clock's offset (the host's clock runs in real time;
        see :func:`arrival_ns`). Set by :class:`~canplug.system.CanSystem`."""
        self.stamp_offset_ns: int | None = None
        """How the frames' stamps stand against the host's clock, when that is
        known (a replay: the log's clock moved to the replay's start)."""
        self._reject_feedback = policy.feedback_out_of_range == "reject"

    @property
    def reuse_frames(self) -> bool:
        """Whether :meth:`frames_for_cycle` may hand out the same frame object
        for a command cycle after cycle, its payload replaced: only when every
        frame is sent before ``write()`` returns, by a backend that only reads
        it (see :attr:`~canplug.bus.CanBus.reads_frames_only`), and no command
        carries data in its id. Set by :class:`~canplug.system.CanSystem`."""
        return self._reuse

    @reuse_frames.setter
    def reuse_frames(self, value: bool) -> None:
        self._reuse = value and self._fixed_ids

    def addressing_of(self, message: str) -> AddressingSpec | None:
        """How DBC message ``message`` is addressed for this device: the
        device's own addressing (its configuration's ``message_addressing``),
        else its type's."""
        own = self._addressing.get(message)
        return own if own is not None else self.device_type.spec.addressing_of(message)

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
        """The reply stream of the first command that owes one, else the first
        reply stream, if the device has one (an action's echo is no main stream)."""
        owed = next((c.reply for c in self.command_messages if c.reply is not None), None)
        return owed or next((s for s in self.streams if s.kind == "reply"), None)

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
    def late(self) -> int:
        """Replies that came after the next frame owing one had gone out."""
        return sum(s.freshness.counters.late for s in self.streams)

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
            total.late += c.late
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
        scaled = tuple((local, k, o) for local, (k, o) in only.scales.items())
        freshness = only.freshness
        step_ns = _STEP_NS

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

        def observe_faults(signals: Mapping[str, float], taken: Sequence[RxStream],
                           frames: int) -> None:
            for monitor in monitors:
                if monitor.streams is not None and not any(s.name in monitor.streams for s in taken):
                    continue
                value = signals.get(monitor.signal)
                # the coalesced frames carried the same fault bits (a change is never coalesced)
                if value is not None and monitor.observe(
                        int(value) if monitor.unscaled else monitor.raw(value), frames):
                    self._pending_actions.extend(self.device_type.spec.on_fault)

        prefixed = bool(codec.id_bytes)  # id fields: the codec reads the id, then the payload

        def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
            data: bytes | bytearray = msg.data
            if prefixed:
                data = msg.arbitration_id.to_bytes(ID_BYTES, "little") + data
            signals = decode(data)
            if checks:
                validate(signals)
            if simple:
                try:
                    values = {local: signals[signal] for local, signal in pairs}
                except KeyError:
                    return general(msg, data, now_ns, signals, skipped)  # a short frame: judged in full
                for local, k, o in scaled:  # the declared units: signal * scale + offset
                    values[local] = values[local] * k + o
                newest = judged(msg, data)
                if newest is None:
                    return True
                if not identity:
                    values = self._converted(convert, values, codec.name)
                last[0] = newest
                self.rx += 1
                state.update(values)
                self.dirty = True
                if only.pending:  # a reply owed: which frame it answers, on time or late
                    stamp = msg.timestamp
                    # arrival_ns's first case inlined: a stamp on the host's clock
                    at = stamp * 1e9 if type(stamp) is float else -1.0
                    offset = self.stamp_offset_ns
                    only.answer(round(at) if offset is None and now_ns - step_ns <= at <= now_ns
                                else arrival_ns(stamp, now_ns, self.wall_stamps, offset),
                                1 + skipped)
                freshness.on_good_frame(now_ns)
                only.rx += 1
                if skipped:
                    only.coalesced += skipped
                if monitors:
                    observe_faults(signals, streams, 1 + skipped)
                return True
            return general(msg, data, now_ns, signals, skipped)

        def general(msg: can.Message, data: bytes | bytearray, now_ns: int,
                    signals: Mapping[str, float], skipped: int = 0) -> bool:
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
                            f"{self.name}: {codec.name} of {len(msg.data)} bytes lacks signal "
                            f"{signal!r}")
                    scale = stream.scales.get(local)
                    values[local] = value if scale is None else value * scale[0] + scale[1]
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
                if stream.pending:
                    stream.answer(arrival_ns(msg.timestamp, now_ns, self.wall_stamps,
                                             self.stamp_offset_ns), 1 + skipped)
                stream.freshness.on_good_frame(now_ns)
                stream.rx += 1
                if skipped:
                    stream.coalesced += skipped
                if stream.query is not None and self.query_listener is not None:
                    self.query_listener(self, stream.query, now_ns)
            if monitors:
                observe_faults(signals, [stream for stream, _ in taken], 1 + skipped)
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
                               f"{exception_text(exc)}")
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
        self._now_ns = now_ns
        for stream in self.streams:
            if stream.pending:
                stream.settle(now_ns)  # owed frames no reply can answer any more: missed
            state = stream.freshness.evaluate(now_ns)
            if stream.counts_for_health and _WORST[state] > _WORST[worst]:
                worst = state
        self.health_state = worst
        return worst

    # ---- transmit ------------------------------------------------------
    def stage(self, local: str, value: float) -> None:
        """Set a command interface value (NaN clears it)."""
        self.commands[local] = value

    def frames_for_cycle(self, due: Sequence[Command] | None = None,
                         now_ns: int | None = None) -> list[can.Message]:
        """This cycle's frames for the device: the ``due`` commands (default:
        all), with its ``on_stale`` policy applied to the health judged by the
        last ``read()``, re-enabling actions first when due, and the actions of
        faults confirmed since the last cycle. A command that fails to encode
        is skipped and counted (see :attr:`cycle_failed`). ``now_ns``: when
        they go out, on the host's clock (default: the last ``read()``'s
        time), the time the replies they owe are matched against."""
        self._cycle.clear()
        self._owed.clear()
        self._cycle_error = False
        if now_ns is not None:
            self._now_ns = now_ns
        self._owe_ns = self._now_ns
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
        owe_replies(self._owed, self._owe_ns)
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
                    msg = reused.get(id(command)) if self._reuse else None
                    if msg is None:
                        msg = command.route.frame(data)
                        if self._reuse:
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
        if owed:
            sent = self._owe_ns
            for stream, count in owed.items():
                pending = stream.pending
                if count == 1 and len(pending) < MAX_PENDING:
                    pending.append(sent)  # RxStream.owe, inlined: once per command
                else:
                    stream.owe(sent, count)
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
            scales = command.scales
            for name, value in converted.items():
                signal = command.interfaces.get(name)
                if signal is None:
                    raise ValueError(f"returned {name!r}, not a command interface of "
                                     f"{command.name} ({sorted(command.interfaces)})")
                if not math.isfinite(value):
                    raise ValueError(f"returned {value} for {name!r}, expected a finite number")
                scale = scales.get(name)
                # the declared units: interface = signal * scale + offset
                signals[signal] = value if scale is None else (value - scale[1]) / scale[0]
            for signal, (low, high) in command.reject.items():
                if signal in signals and not low <= signals[signal] <= high:
                    self.rejected += 1
                    return None
            signals.update(command.fixed)
            data, clamped = route.codec.encode(signals)
        except Exception as exc:  # a plugin's bug costs this device this frame
            self.command_errors += 1
            self._cycle_error = True
            self.last_error = f"command {command.name} failed: {type(exc).__name__}: {exception_text(exc)}"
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
            reply.withdraw(self._owe_ns)
        if kind == _ENABLE:
            self._disabled = True
        elif kind == _ACTION and action in self.device_type.spec.on_fault and action is not None:
            self._pending_actions.append(action)

    def require_reenable(self) -> None:
        """The device was made safe behind the control loop's back (the command
        watchdog): its next cycle sends the ``on_recover`` actions before any
        command."""
        self._disabled = True

    def safe_frames(self, owe_ns: int | None = None) -> list[can.Message]:
        """What the command watchdog sends: the zero command (of every command
        the zero command sets), then the ``on_watchdog`` actions. With
        ``owe_ns`` (when they go out), the replies they owe are owed."""
        frames: list[can.Message] = []
        owed: dict[RxStream, int] = {}
        if self.zero_command:
            values = {**self.commands, **self.zero_command}
            for command in self.command_messages:
                if set(command.interfaces) & set(self.zero_command):
                    msg = self.encode_command(command, values)
                    if msg is not None:
                        frames.append(msg)
                        if command.reply is not None:
                            owed[command.reply] = owed.get(command.reply, 0) + 1
        if owe_ns is not None and owed:
            owe_replies(owed, owe_ns)
        frames.extend(self.lifecycle_messages("watchdog", owe_ns))
        return frames

    def lifecycle_messages(self, event: LifecycleEvent, owe_ns: int | None = None) -> list[can.Message]:
        """The frames of the device type's actions for ``event``. With
        ``owe_ns`` (when they go out) the replies they owe are owed: a reply
        nobody owes would be matched to the next command's debt."""
        names = self.device_type.spec.actions_for(event)
        if owe_ns is not None:
            owe_replies([a.reply for n in names if (a := self.actions[n]).reply is not None], owe_ns)
        return [self.actions[name].frame() for name in names]

    def action_frame(self, name: str, owe_ns: int | None = None) -> can.Message:
        """A frame of action ``name`` (its reply owed at ``owe_ns``, if given);
        :class:`KeyError` naming the known ones."""
        try:
            action = self.actions[name]
        except KeyError:
            raise KeyError(f"device {self.name!r} has no action {name!r}; known: "
                           f"{sorted(self.actions)}") from None
        if owe_ns is not None and action.reply is not None:
            action.reply.owe(owe_ns)
        return action.frame()

    def query_message(self, query: Query) -> can.Message:
        """The request frame of ``query``: a data frame, or a remote frame on
        the response's wire id."""
        if query.request is None:
            response = query.stream.route
            return can.Message(arbitration_id=response.wire_id, is_extended_id=response.extended,
                               is_remote_frame=True, dlc=response.codec.length)
        route = query.request
        data, _ = route.codec.encode(query.payload)
        return route.frame(data)


# ---- building a device -----------------------------------------------------


