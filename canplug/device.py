"""A device at run time: its codecs and wire ids, the latest-state cache,
freshness, and command staging.

Feedback is timestamped with the time the host drained it. It is the newest
state the device reported, not necessarily the state after the last command
was applied: firmware may answer with a measurement taken before it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import can

from canplug.addressing import is_shared, wire_id
from canplug.dbc import MessageCodec, compile_message, load_dbc
from canplug.errors import ConfigError, FrameError
from canplug.health import Freshness, Health
from canplug.spec import DeviceType, InterfaceSpec, MessageSpec, PolicySpec, SignalRange
from canplug.sysspec import DeviceSpec

__all__ = ["Health", "Route", "Device", "build_device"]

_NAN = math.nan


@dataclass(frozen=True, slots=True)
class Route:
    """Where a device's message travels: its codec, wire id, and whether the
    wire id is shared by every device of the type (payload addressing)."""

    codec: MessageCodec
    wire_id: int
    extended: bool
    node_signal: str | None

    @property
    def shared(self) -> bool:
        """Whether devices are told apart by a payload signal, not by the id."""
        return self.node_signal is not None


class Device:
    """One device instance: cache, freshness and commands.

    State interface values live in :attr:`state` keyed by the local interface
    name (``position``); :attr:`stamp_ns` is when the newest valid feedback was
    drained. Commands are staged by local name and persist until set again,
    like ros2_control command interfaces; ``NaN`` means "not set".
    """

    def __init__(
        self,
        *,
        spec: DeviceSpec,
        device_type: DeviceType,
        policy: PolicySpec,
        command: Route | None,
        feedback: Route | None,
    ) -> None:
        self.name = spec.name
        self.node_id = spec.node_id
        self.joint = spec.joint_name
        self.device_type = device_type
        self.policy = policy
        self.command_route = command
        self.feedback_route = feedback
        self.freshness = Freshness(
            stale_timeout_ns=round(policy.stale_timeout_ms * 1e6),
            lost_timeout_ns=round(policy.lost_timeout_ms * 1e6),
            max_missed=policy.max_missed,
            recover_after=policy.recover_after,
        )
        self.on_stale = policy.on_stale
        type_spec = device_type.spec
        self._expects_reply = type_spec.pattern == "command_response" and feedback is not None
        self.state_specs: Mapping[str, InterfaceSpec] = type_spec.state_interfaces
        self.command_specs: Mapping[str, InterfaceSpec] = type_spec.command_interfaces
        self.state: dict[str, float] = {name: _NAN for name in self.state_specs}
        defaults = {n: (s.default if s.default is not None else _NAN) for n, s in self.command_specs.items()}
        defaults.update(spec.command_defaults)
        self.commands: dict[str, float] = defaults
        self.last_command: dict[str, float] | None = None
        self.zero_command: dict[str, float] = dict(type_spec.zero_command)
        self.rx = 0
        self.tx = 0
        self.clamped = 0
        self.rejected = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.faults = 0
        self.fault_code = 0
        self.fault: str | None = None
        self.awaiting_reply = False
        self._disabled = False
        self._last_rx: tuple[float, bytes] | None = None
        self._feedback_signals = {n: s.signal for n, s in self.state_specs.items()}
        self._command_signals = {n: s.signal for n, s in self.command_specs.items()}
        self._fault_interface = type_spec.fault_interface
        self._fault_codes = type_spec.fault_codes
        self._reject: dict[str, tuple[float, float]] = {}
        if command is not None:
            for local, mode in spec.out_of_range.items():
                if mode == "reject":
                    signal = command.codec.signals[self._command_signals[local]]
                    self._reject[self._command_signals[local]] = (signal.minimum, signal.maximum)

    @property
    def stamp_ns(self) -> int | None:
        """When the newest valid feedback was drained, or ``None``."""
        return self.freshness.stamp_ns

    @property
    def missed(self) -> int:
        """Expected replies that did not come."""
        return self.freshness.counters.missed

    def interface_name(self, local: str, spec: InterfaceSpec) -> str:
        """The full interface name: ``<joint>/x`` or ``<device>/x``."""
        return f"{self.joint if spec.scope == 'joint' else self.name}/{local}"

    # ---- receive -------------------------------------------------------
    def on_frame(self, msg: can.Message, now_ns: int) -> bool:
        """Decode a feedback frame into the cache. Raises :class:`FrameError`
        if the payload lacks a signal a state interface needs."""
        route = self.feedback_route
        assert route is not None
        # A frame older than the newest one taken, or the very same frame again
        # (same timestamp, same bytes), must not overwrite newer state.
        stamp = msg.timestamp
        data = bytes(msg.data)
        last = self._last_rx
        if stamp and last is not None:
            if stamp < last[0]:
                self.out_of_order += 1
                return True
            if stamp == last[0] and data == last[1]:
                self.duplicates += 1
                return True
        signals = route.codec.decode(data)
        values: dict[str, float] = {}
        for local, signal in self._feedback_signals.items():
            value = signals.get(signal)
            if value is None:
                if self.state_specs[local].optional:
                    continue  # optional in short frames: keep the previous value
                raise FrameError(
                    f"{self.name}: {route.codec.name} of {len(msg.data)} bytes lacks signal {signal!r}"
                )
            values[local] = value
        self.state.update(self.device_type.convert_feedback(values))
        if self._fault_interface is not None and self._fault_interface in values:
            self._note_fault(int(values[self._fault_interface]))
        self._last_rx = (stamp, data)
        self.freshness.on_good_frame(now_ns)
        self.rx += 1
        self.awaiting_reply = False
        return True

    def _note_fault(self, code: int) -> None:
        if code and code != self.fault_code:
            self.faults += 1
        self.fault_code = code
        self.fault = (self._fault_codes.get(code, f"fault code {code}")) if code else None

    def age_ns(self, now_ns: int) -> int | None:
        """Time since the newest valid feedback, or ``None`` if none came yet."""
        return self.freshness.age_ns(now_ns)

    def health(self, now_ns: int) -> Health:
        """Advance the freshness state machine to ``now_ns`` and return it."""
        return self.freshness.evaluate(now_ns)

    # ---- transmit ------------------------------------------------------
    def stage(self, local: str, value: float) -> None:
        """Set a command interface value (NaN clears it)."""
        self.commands[local] = value

    def frames_for_cycle(self) -> list[can.Message]:
        """This cycle's frames for the device, with its ``on_stale`` policy
        applied to the freshness state of the last ``read()``."""
        if self.command_route is None:
            return []
        spec = self.device_type.spec
        degraded = self.freshness.state is not Health.OK
        if degraded and self.on_stale == "disable":
            self._disabled = True
            frames = [self.special_message(n) for n in spec.on_deactivate]
        else:
            frames = []
            if self._disabled:  # recovered: enable again before commanding
                self._disabled = False
                frames = [self.special_message(n) for n in spec.on_activate]
            if degraded and self.on_stale == "zero":
                msg = self.encode({**self.commands, **self.zero_command})
            else:
                msg = self.encode(self.commands)
                self.last_command = None if msg is None else dict(self.commands)
            if msg is not None:
                frames.append(msg)
        if frames:
            self._expect_reply()
            self.tx += len(frames)
        return frames

    def encode(self, values: Mapping[str, float]) -> can.Message | None:
        """A command frame for ``values``, or ``None`` when a value is unset or
        not finite, or out of range on an interface configured to ``reject``."""
        route = self.command_route
        if route is None:
            return None
        for value in values.values():
            if not math.isfinite(value):
                return None
        converted = self.device_type.convert_command(values)
        signals = {self._command_signals[k]: v for k, v in converted.items()}
        for signal, (low, high) in self._reject.items():
            if not low <= signals[signal] <= high:
                self.rejected += 1
                return None
        data, clamped = route.codec.encode(signals)
        self.clamped += clamped
        return can.Message(arbitration_id=route.wire_id, is_extended_id=route.extended,
                           data=data, check=False)

    def _expect_reply(self) -> None:
        if not self._expects_reply:
            return
        if self.awaiting_reply:
            self.freshness.on_missed()
        self.awaiting_reply = True

    def safe_frames(self) -> list[can.Message]:
        """What the command watchdog sends: the zero command, then the safe frames."""
        frames: list[can.Message] = []
        if self.zero_command:
            msg = self.encode({**self.commands, **self.zero_command})
            if msg is not None:
                frames.append(msg)
        frames.extend(self.special_message(n) for n in self.device_type.spec.safe_frames)
        return frames

    def special_message(self, name: str) -> can.Message:
        """A raw special frame (e.g. enter motor mode) on the command wire id."""
        route = self.command_route
        assert route is not None  # DeviceTypeSpec guarantees a command message
        return can.Message(arbitration_id=route.wire_id, is_extended_id=route.extended,
                           data=self.device_type.spec.special_payload(name))


def _route(spec: MessageSpec, codec: MessageCodec, node_id: int) -> Route:
    return Route(
        codec=codec,
        wire_id=wire_id(spec.addressing, codec.frame_id, node_id, extended=codec.is_extended),
        extended=codec.is_extended,
        node_signal=spec.addressing.signal if is_shared(spec.addressing) else None,
    )


def build_device(spec: DeviceSpec, device_type: DeviceType) -> Device:
    """Compile a device's codecs and routes from its device type and config.

    Raises :class:`ConfigError` (a :class:`~canplug.errors.DbcError` for DBC
    faults) naming what is missing.
    """
    type_spec = device_type.spec
    db = load_dbc(type_spec.dbc)
    source = str(type_spec.dbc)
    ranges: dict[str, dict[str, SignalRange]] = {}
    for key, rng in {**type_spec.signal_ranges, **spec.signal_ranges}.items():
        message, _, signal = key.partition(".")
        if not signal:
            raise ConfigError(f"signal range key: expected 'Message.signal', found {key!r}")
        ranges.setdefault(message, {})[signal] = rng
    routes: dict[str, Route] = {}
    for role, msg_spec in type_spec.messages.items():
        codec = compile_message(db, msg_spec.message, ranges.pop(msg_spec.message, {}), source=source)
        routes[role] = _route(msg_spec, codec, spec.node_id)
    if ranges:
        name = next(iter(ranges))
        raise ConfigError(f"signal range for message {name!r}: expected a message the device "
                          f"type uses ({sorted(m.message for m in type_spec.messages.values())})")
    _check_signals(type_spec.state_interfaces, routes.get("feedback"), "state", source)
    _check_signals(type_spec.command_interfaces, routes.get("command"), "command", source)
    for key, given in (("command_defaults", spec.command_defaults), ("out_of_range", spec.out_of_range)):
        unknown = set(given) - set(type_spec.command_interfaces)
        if unknown:
            raise ConfigError(f"{key}: expected command interfaces of {type_spec.name} "
                              f"({sorted(type_spec.command_interfaces)}), found {sorted(unknown)[0]!r}")
    feedback = routes.get("feedback")
    if feedback is not None and feedback.node_signal is not None:
        if feedback.node_signal not in feedback.codec.signals:
            raise ConfigError(f"addressing signal {feedback.node_signal!r} is not a signal of "
                              f"{feedback.codec.name} in {source}")
    policy = type_spec.policy.model_copy(
        update={k: v for k, v in spec.policy.model_dump().items() if v is not None}
    )
    policy = PolicySpec.model_validate(policy.model_dump())  # re-check the ordering rule
    return Device(spec=spec, device_type=device_type, policy=policy,
                  command=routes.get("command"), feedback=feedback)


def _check_signals(interfaces: Mapping[str, InterfaceSpec], route: Route | None,
                   kind: str, source: str) -> None:
    if not interfaces:
        return
    if route is None:
        raise ConfigError(f"{kind} interfaces need a {'feedback' if kind == 'state' else 'command'} message")
    for name, iface in interfaces.items():
        if iface.signal not in route.codec.signals:
            raise ConfigError(
                f"{kind} interface {name!r}: expected signal {iface.signal!r} in "
                f"{route.codec.name} of {source}, found only {sorted(route.codec.signals)}"
            )
