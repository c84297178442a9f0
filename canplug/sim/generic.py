"""The generic simulator model: any device type, from its declaration alone.

A device type that names no simulator (``sim_model`` unset) is simulated by
:class:`GenericSim`, driven by its per-message roles, never by the names of
its actions:

- every frame the host sends is told apart by its role
  (:mod:`canplug.sim.frame_roles`): an action by its payload, a query
  request by its ``payload`` signals, a command by its fixed ``signals``, so
  a status request multiplexed on a command's id is answered as the query it
  is (on its own stream, with the stream's ``match`` values: the multiplexer
  of a multiplexed reply);
- a command or action that names a ``reply`` stream is answered on it,
  every ``query`` on its stream (a remote frame on the stream's id, or a
  request whose payload signals equal the query's ``payload``), every
  ``broadcast`` with a period is sent on that period;
- the joint follows the control law of the type's ``sim:`` section (or its
  interfaces' names): see :class:`~canplug.sim.joint.SimJoint`; it is
  enabled by the type's ``on_activate`` / ``on_recover`` actions (by its
  commands when it has none) and disabled by its ``on_deactivate`` /
  ``on_watchdog`` actions; its position, velocity, effort and temperature
  feed the state interfaces of those names;
- a state interface with the name of a command interface the law does not
  use follows that command through a first-order lag (``sim.lag_ms``);
- everything is in the interfaces' units: commands are read through their
  declared ``scale`` and ``offset``, states written through theirs;
- every other signal stays neutral (0, or the bound of its range nearest
  0), a ``sim.values`` constant where the type gives one; a stream's
  ``match`` signals and the node-id signal of payload addressing carry their
  values; the ``sim.status`` signal says enabled or disabled; the faults the
  type's ``sim.fault`` names (default: its first) carry the device's
  ``sim.fault`` schedule, code or bit mask, in every frame that has them (a
  stream whose ``match`` leaves a multiplexer open sends the branch that
  carries the fault: its selector is set too);
- id fields are signals like the payload's: a command's torque in its id
  is read as its interface says, a reply's mode or fault bits in its id
  are written as the status and the fault schedule say; the frames it hears
  on a message with data in its id are those whose other id bits are the
  message's (``listen_masks``);
- an ``event`` stream is sent when its ``sim.events`` trigger happens: the
  schedule's fault code changes (``fault``), or the device is enabled or
  disabled (``status``), at the next tick.

``silent`` windows and ``drop_every`` of ``sim:`` apply as for the other
models. A device the model cannot serve (frames of two roles it cannot
tell apart, a stream it would never send that the device's health counts
on) is refused when it is built, which ``canplug check`` does.
"""

from __future__ import annotations

import math

import can

from canplug.config_model import SimSpec
from canplug.device import Device
from canplug.device_parts import Action, Command, Query, RxStream
from canplug.errors import ConfigError
from canplug.sim.actuator import ActuatorPhysics
from canplug.sim.frame_roles import FrameRoles
from canplug.sim.joint import SimJoint
from canplug.sim.scripted import fault_code_at, silent_at

__all__ = ["GenericSim"]

_JOINT_STATES = ("position", "velocity", "effort", "temperature")
_NO_TORQUE_LIMIT = 1e6  # N m: no effort interface, nothing to clamp to


class _Lagged:
    """One state value following its target: ``ds/dt = (target - s) / tau``."""

    __slots__ = ("value", "target", "t_ns", "tau_ns")

    def __init__(self, tau_ns: int) -> None:
        self.value = 0.0
        self.target = 0.0
        self.t_ns: int | None = None
        self.tau_ns = tau_ns

    def at(self, now_ns: int) -> float:
        """The value at ``now_ns`` (exact for a piecewise-constant target)."""
        if self.t_ns is not None and now_ns > self.t_ns:
            if self.tau_ns <= 0:
                self.value = self.target
            else:
                decay = math.exp(-(now_ns - self.t_ns) / self.tau_ns)
                self.value = self.target + (self.value - self.target) * decay
        if self.t_ns is None or now_ns > self.t_ns:
            self.t_ns = now_ns
        return self.value

    def aim(self, target: float, now_ns: int) -> None:
        """A new target from ``now_ns`` on."""
        self.at(now_ns)
        self.target = target
        if self.tau_ns <= 0:
            self.value = target


class GenericSim:
    """A simulated device derived from its device type's declaration (see
    the module docstring). Raises :class:`ConfigError` naming why, for a
    device it cannot serve."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        type_spec = device.device_type.spec
        hints = type_spec.sim_hints()
        self._roles = FrameRoles(device)
        problems = self._roles.problems() + self._unsent(device)
        if problems:
            raise ConfigError(f"device {device.name!r}: the generic simulator cannot serve device "
                              f"type {type_spec.name!r}: {'; '.join(problems)}")
        self._silent = sorted(sim.silent)
        self._drop_every = sim.drop_every
        self._faults = sorted(sim.fault)
        self._states = dict(device.state_specs)
        self._command_specs = dict(device.command_specs)
        tau_ns = round(sim.lag_ms * 1e6)
        targets = hints.targets()
        self._target_of = {name: role for role, name in targets.items()}  # interface -> law role
        physics = ActuatorPhysics(inertia=sim.inertia, damping=sim.damping,
                                  torque_limit=self._torque_limit(device, targets.get("effort")),
                                  ambient_c=sim.ambient_temperature_c,
                                  position=sim.initial_position,
                                  temperature_c=sim.ambient_temperature_c)
        self.joint = SimJoint.of(hints, physics, tau_ns)
        # state interface -> the joint quantity it reports: by name, and the sim: section's
        self._joint_states: dict[str, str] = {}
        if self.joint is not None:
            self._joint_states = {n: n for n in self._states if n in _JOINT_STATES}
            self._joint_states.update(hints.states)
        self._lagged = {n: _Lagged(tau_ns) for n in self._states
                        if n in self._command_specs and n not in self._joint_states}
        self._values = dict(hints.values)
        self._enabling = set(type_spec.on_activate) | set(type_spec.recover_actions)
        self._disabling = set(type_spec.on_deactivate) | set(type_spec.on_watchdog)
        self._zeroing = set(hints.zero)
        self._status = hints.status
        fault_names = list(type_spec.faults)
        faults = hints.faults or tuple(fault_names[:1])
        self._fault_signals = list(dict.fromkeys(type_spec.faults[f].signal for f in faults))
        self._fault_selectors = {id(s): sel for s in device.streams
                                 if (sel := self._fault_selector(s)) is not None}
        by_name = {s.name: s for s in device.streams}
        self._events = [(by_name[name], trigger) for name, trigger in hints.events.items()]
        self._pending_events: list[RxStream] = []
        self._last_code = 0
        self._last_enabled = False
        self._checked_ns = 0  # triggers judged up to here
        self._broadcasts = [s for s in device.streams if s.kind == "broadcast" and s.period_ns]
        self._due: list[int | None] = [None] * len(self._broadcasts)
        self.commands_received = 0
        self.replies_sent = 0
        self.replies_dropped = 0
        self.frames_sent = 0
        self.frames_ignored = 0
        self._answers = 0
        for stream in device.streams:  # every frame it may send, built once now
            try:
                self._frame(stream, 0)
            except Exception as exc:
                raise ConfigError(f"device {device.name!r}: the generic simulator cannot build "
                                  f"{stream.route.codec.name} for stream {stream.name!r}: "
                                  f"{type(exc).__name__}: {exc}") from None
        if self._status is not None and not any(self._status.signal in s.route.codec.signals
                                                for s in device.streams):
            raise ConfigError(f"device {device.name!r}: sim.status.signal "
                              f"{self._status.signal!r} is in no feedback stream's message")
        self.frames_sent = 0
        self._lagged = {n: _Lagged(tau_ns) for n in self._lagged}  # untouched by the trial
        self.joint = SimJoint.of(hints, physics, tau_ns)

    def _fault_selector(self, stream: RxStream) -> dict[str, int] | None:
        """The multiplexer values that put a fault's signal in ``stream``'s
        frames, when its ``match`` leaves them open and the signal is in one
        branch only (a status page among a broadcast's pages): ``None`` when
        the frames carry them anyway, or no branch keeps the stream's own
        signals."""
        codec = stream.route.codec
        for signal in self._fault_signals:
            if signal not in codec.signals or codec.carries(signal, stream.match):
                continue
            for selector in codec.selectors(signal):
                if any(k in stream.match and stream.match[k] != v for k, v in selector.items()):
                    continue
                chosen = {**selector, **stream.match}
                if all(codec.carries(sig, chosen) for sig in stream.signals.values()):
                    return selector
        return None

    @staticmethod
    def _unsent(device: Device) -> list[str]:
        """Streams the model would never send while the device's health
        counts on them (the device would stay lost)."""
        owed = {c.reply.name for c in device.command_messages if c.reply is not None}
        owed |= {a.reply.name for a in device.actions.values() if a.reply is not None}
        out = []
        for stream in device.streams:
            if not stream.counts_for_health:
                continue
            if stream.kind == "reply" and stream.name not in owed:
                out.append(f"stream {stream.name!r} is a reply no command or action names, so it "
                           f"would never be sent (and the device never ok)")
            elif stream.kind == "broadcast" and not stream.period_ns:
                out.append(f"broadcast {stream.name!r} has no period (period_ms, or the DBC's "
                           f"GenMsgCycleTime), so it would never be sent")
        return out

    @staticmethod
    def _torque_limit(device: Device, effort: str | None) -> float:
        """The effort interface's range, in its unit: what the MIT law clamps to."""
        if effort is None:
            return _NO_TORQUE_LIMIT
        for command in device.command_messages:
            signal = command.interfaces.get(effort)
            if signal is not None:
                sig = command.route.codec.signals[signal]
                scale, offset = command.scales.get(effort, (1.0, 0.0))
                ends = [abs(sig.minimum * scale + offset), abs(sig.maximum * scale + offset)]
                limit = max(e for e in ends if math.isfinite(e))
                return limit if limit > 0 else _NO_TORQUE_LIMIT
        return _NO_TORQUE_LIMIT

    # ---- the network's interface -------------------------------------------
    def listen_keys(self) -> list[int]:
        """Every wire id a command, action or query request (or a remote
        query) comes on."""
        return sorted(self._roles.keys())

    def listen_masks(self) -> list[tuple[int, int]]:
        """(route key, key mask) of the messages with data in their id that
        commands and query requests come on (see :mod:`canplug.sim.listen`)."""
        return self._roles.masks()

    def is_silent(self, t_s: float) -> bool:
        """Whether ``t_s`` falls in a ``silent`` window (as if unplugged)."""
        return silent_at(self._silent, t_s)

    def state(self, local: str, now_ns: int) -> float:
        """The simulated value of state interface ``local`` at ``now_ns``, in
        its unit (0 for one the model has nothing for)."""
        if local in self._values:
            return self._values[local]
        quantity = self._joint_states.get(local)
        if quantity is not None and self.joint is not None:
            return self.joint.reading(now_ns)[quantity]
        lagged = self._lagged.get(local)
        return 0.0 if lagged is None else lagged.at(now_ns)

    def _knows(self, local: str) -> bool:
        """Whether the model has a value of its own for state interface ``local``."""
        return local in self._values or local in self._lagged or (
            self.joint is not None and local in self._joint_states)

    def next_tick_ns(self) -> int | None:
        """The earliest next broadcast, or event (one due now; the schedule's
        next fault code change, for a ``fault`` event)."""
        dues = [d if d is not None else self.origin_ns for d in self._due]
        if self._pending_events:
            dues.append(self.origin_ns)
        if any(trigger == "fault" for _, trigger in self._events):
            changes = [self.origin_ns + round(t * 1e9) for t, _ in self._faults]
            dues.extend(c for c in changes if c > self._checked_ns)
        return min(dues) if dues else None

    def tick(self, now_ns: int) -> list[can.Message]:
        """The broadcasts whose period has come round, and the event frames
        whose trigger happened."""
        out: list[can.Message] = []
        silent = self.is_silent((now_ns - self.origin_ns) / 1e9)
        if self._events:
            self._trigger(now_ns)
            events, self._pending_events = self._pending_events, []
            if not silent:
                out.extend(self._frame(stream, now_ns) for stream in events)
        for index, stream in enumerate(self._broadcasts):
            due = self._due[index]
            if due is None:
                due = self.origin_ns
            if now_ns < due:
                continue
            if not silent:
                out.append(self._frame(stream, now_ns))
            assert stream.period_ns is not None
            due += stream.period_ns
            if due <= now_ns:  # fell behind (a stall): resynchronise, no burst
                due = now_ns + stream.period_ns
            self._due[index] = due
        return out

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Take one frame addressed to the device; the answer it owes, if any."""
        if msg.is_error_frame or self.is_silent((now_ns - self.origin_ns) / 1e9):
            if not msg.is_error_frame:
                self.frames_ignored += 1
            return None
        found = self._roles.classify(msg)
        if found is None:
            return None
        role, values = found
        part = role.part
        if isinstance(part, Action):
            self._act(part.name, now_ns)
            reply = part.reply
        elif isinstance(part, Command):
            self._command(part, values, now_ns)
            reply = part.reply
        else:
            assert isinstance(part, Query)
            reply = part.stream
        return None if reply is None else self._answer(reply, now_ns)

    def _trigger(self, now_ns: int) -> None:
        """Queue the event streams whose trigger happened by ``now_ns``."""
        self._checked_ns = max(self._checked_ns, now_ns)
        code = self.fault_code((now_ns - self.origin_ns) / 1e9)
        enabled = self.joint is not None and self.joint.enabled
        for stream, trigger in self._events:
            fired = code != self._last_code if trigger == "fault" else enabled != self._last_enabled
            if fired and stream not in self._pending_events:
                self._pending_events.append(stream)
        self._last_code = code
        self._last_enabled = enabled

    # ---- what the frames do ----------------------------------------------------
    def _act(self, name: str, now_ns: int) -> None:
        joint = self.joint
        if joint is None:
            return
        if name in self._disabling and name not in self._enabling:
            joint.enable(False, now_ns)
        elif name in self._enabling:
            joint.enable(True, now_ns)
        if name in self._zeroing:
            joint.set_zero(now_ns)
        if self._events:
            self._trigger(now_ns)  # a status event: sent at the next tick

    def _command(self, command: Command, values: dict[str, float], now_ns: int) -> None:
        self.commands_received += 1
        targets: dict[str, float] = {}
        for local, signal in command.interfaces.items():
            if signal not in values:
                continue
            scale, offset = command.scales.get(local, (1.0, 0.0))
            value = values[signal] * scale + offset  # the interface's unit
            role = self._target_of.get(local)
            if role is not None:
                targets[role] = value
            lagged = self._lagged.get(local)
            if lagged is not None:
                lagged.aim(value, now_ns)
        joint = self.joint
        if joint is not None:
            if not self._enabling and not joint.enabled:
                joint.enable(True, now_ns)  # no enabling action: its commands start its loop
                if self._events:
                    self._trigger(now_ns)
            joint.command(targets, now_ns)

    # ---- frames --------------------------------------------------------------
    def _answer(self, stream: RxStream, now_ns: int) -> can.Message | None:
        self._answers += 1
        if self._drop_every is not None and self._answers % self._drop_every == 0:
            self.replies_dropped += 1
            return None
        self.replies_sent += 1
        return self._frame(stream, now_ns)

    def fault_code(self, t_s: float) -> int:
        """The fault code the schedule reports at ``t_s`` (0: none)."""
        return fault_code_at(self._faults, t_s)

    def _frame(self, stream: RxStream, now_ns: int) -> can.Message:
        route = stream.route
        codec = route.codec
        signals = {name: 0.0 for name, sig in codec.signals.items() if sig.encodable}
        defaults = dict(route.defaults)
        signals.update(defaults)
        for local, signal in stream.signals.items():
            if signal in defaults and not self._knows(local):
                continue  # the DBC's bits in a data id field (J1939's priority)
            if signal in signals:
                value = self.state(local, now_ns)
                scale, offset = stream.scales.get(local, (1.0, 0.0))
                signals[signal] = (value - offset) / scale  # the signal's unit
        status = self._status
        if status is not None and status.signal in signals:
            enabled = self.joint is not None and self.joint.enabled
            signals[status.signal] = status.enabled if enabled else status.disabled
        code = self.fault_code((now_ns - self.origin_ns) / 1e9)
        for fault_signal in self._fault_signals:
            if fault_signal in signals and (
                    code or not (status is not None and status.signal == fault_signal)):
                signals[fault_signal] = float(code)
        selector = self._fault_selectors.get(id(stream))
        if selector is not None:
            signals.update(selector)  # the branch that carries the fault
        signals.update(stream.match)
        if route.node_signal is not None:
            signals[route.node_signal] = float(self.node_id)
        data, _ = codec.encode(signals)
        self.frames_sent += 1
        return route.frame(data)
