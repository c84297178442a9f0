"""A simulated command-response actuator (sim model ``"actuator"``).

It speaks the device type's own protocol, through the same compiled codecs and
wire ids as the host side, and models a rigid joint: the command's PD law plus
feed-forward torque, clamped to the torque range, drives
``inertia * acceleration = torque - damping * velocity``, integrated with
semi-implicit Euler in steps of at most 0.25 ms. Temperature rises with
torque squared and relaxes to ambient.

Contract with the device type: command interfaces named ``position``,
``velocity``, ``kp``, ``kd``, ``effort``; state interfaces among
``position``, ``velocity``, ``effort``, ``temperature``, ``error_code``;
actions on the command message's wire id, whatever their names, playing
the type's lifecycle roles: the ``on_activate`` and ``on_recover`` actions
enable the joint, the ``on_deactivate`` and ``on_watchdog`` ones disable
it, and those the type's ``sim.zero`` lists set the zero. Commands and
replies are read and written in the interfaces' declared units.

Faults on a schedule (``sim:`` of a device, times in seconds since the
simulator started): ``silent`` windows in which the device neither applies nor
answers frames (as if unplugged), ``drop_every`` N-th reply lost, ``fault``
codes reported in the reply from a given time on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

from canplug.bus import route_key
from canplug.device import Device
from canplug.errors import ConfigError
from canplug.config_model import SimSpec
from canplug.sim.scripted import fault_code_at, silent_at

__all__ = ["ActuatorPhysics", "SimActuator", "REQUIRED_COMMANDS"]

REQUIRED_COMMANDS = ("position", "velocity", "kp", "kd")
"""The command interfaces the actuator model needs (the MIT law's); an
``effort`` (feed-forward torque) is optional: 0 without one."""

_NO_TORQUE_LIMIT = 1e6  # N m: neither an effort command nor an effort state to clamp to
_QUANTITIES = ("position", "velocity", "effort", "temperature", "error_code")
"""What the simulated actuator reports, as state interfaces of these names."""
_MAX_STEP_S = 0.25e-3
_HEATING = 0.02  # K/s per (N m)^2
_COOLING_S = 60.0  # thermal time constant


@dataclass
class ActuatorPhysics:
    """State and parameters of the simulated joint."""

    inertia: float
    damping: float
    torque_limit: float
    ambient_c: float
    position: float = 0.0
    velocity: float = 0.0
    torque: float = 0.0
    temperature_c: float = 25.0

    def advance(self, dt: float, command: dict[str, float] | None, enabled: bool) -> None:
        """Integrate ``dt`` seconds under ``command`` (zero-order hold)."""
        if dt <= 0:
            return
        steps = max(1, math.ceil(dt / _MAX_STEP_S))
        h = dt / steps
        limit = self.torque_limit
        # locals, not attributes and dict entries, in the loop: a slow host cycle
        # means many steps, and 128 simulated joints integrate in the loop's time
        position, velocity, tau = self.position, self.velocity, 0.0
        damping, inertia = self.damping, self.inertia
        if enabled and command is not None:
            kp, kd = command["kp"], command["kd"]
            target, target_velocity, effort = command["position"], command["velocity"], command["effort"]
            for _ in range(steps):
                tau = kp * (target - position) + kd * (target_velocity - velocity) + effort
                tau = -limit if tau < -limit else limit if tau > limit else tau
                velocity += (tau - damping * velocity) / inertia * h
                position += velocity * h
        else:
            for _ in range(steps):
                velocity += (0.0 - damping * velocity) / inertia * h
                position += velocity * h
        self.position, self.velocity, self.torque = position, velocity, tau
        self.temperature_c += (_HEATING * self.torque**2
                               - (self.temperature_c - self.ambient_c) / _COOLING_S) * dt


class SimActuator:
    """One simulated actuator, answering every frame on its command wire id."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        command = device.command_route
        feedback = device.feedback_route
        if command is None or feedback is None:
            raise ConfigError(f"device {device.name!r}: the actuator simulator needs command "
                              "and feedback messages")
        missing = [n for n in REQUIRED_COMMANDS if n not in device.command_specs]
        if missing:
            raise ConfigError(f"device {device.name!r}: the actuator simulator needs command "
                              f"interfaces {list(REQUIRED_COMMANDS)}, missing {missing}")
        self.name = device.name
        self.node_id = device.node_id
        self.wire_id = command.wire_id
        self.extended = command.extended
        self._command = command
        self._feedback = feedback
        self._command_signals = {n: s.signal for n, s in device.command_specs.items()}
        self._state_signals = {n: s.signal for n, s in device.state_specs.items()}
        # actions on the command's wire id, by payload, and the lifecycle role each plays
        self._specials = {a.payload: a.name for a in device.actions.values()
                          if a.route.wire_id == command.wire_id}
        type_spec = device.device_type.spec
        self._enabling = set(type_spec.on_activate) | set(type_spec.recover_actions)
        self._disabling = (set(type_spec.on_deactivate) | set(type_spec.on_watchdog)) - self._enabling
        self._zeroing = set(type_spec.sim_hints().zero)
        first = device.command_messages[0]  # the command on the command route, as compiled
        self._command_scales = {n: first.scales.get(n, (1.0, 0.0)) for n in device.command_specs}
        self.physics = ActuatorPhysics(
            inertia=sim.inertia, damping=sim.damping,
            torque_limit=self._torque_limit(device),
            ambient_c=sim.ambient_temperature_c, position=sim.initial_position,
            temperature_c=sim.ambient_temperature_c,
        )
        self.short_reply = sim.short_reply
        # the reply's encoder, generated once: the quantities this device has,
        # in _QUANTITIES order, and its node id fixed (payload addressing)
        self._reply_picks = [i for i, n in enumerate(_QUANTITIES) if n in self._state_signals]
        reply = device.reply_stream
        scales = {n: (reply.scales.get(n, (1.0, 0.0)) if reply is not None else (1.0, 0.0))
                  for n in device.state_specs}
        self._reply_scales = [scales[_QUANTITIES[i]] for i in self._reply_picks]
        self._scaled_reply = any(k != (1.0, 0.0) for k in self._reply_scales)
        node = feedback.node_signal
        self._encode_reply = feedback.codec.encoder(
            [self._state_signals[_QUANTITIES[i]] for i in self._reply_picks],
            None if node is None else {node: float(self.node_id)})
        self._silent = sorted(sim.silent)
        self._drop_every = sim.drop_every
        self._faults = sorted(sim.fault)
        self.origin_ns = 0
        """Time zero of the fault schedule (set by the network when it starts)."""
        self.replies_dropped = 0
        self.frames_ignored = 0
        self.enabled = False
        self.zero_offset = 0.0
        self.command: dict[str, float] | None = None
        self.commands_received = 0
        self.replies_sent = 0
        self._last_ns: int | None = None
        self._replies = 0

    def _torque_limit(self, device: Device) -> float:
        """What the law clamps its torque to, in N m: the effort command's
        range, else the effort state's (a drive without feed-forward torque)."""
        command = device.command_messages[0]
        if "effort" in self._command_signals:
            sig = command.route.codec.signals[self._command_signals["effort"]]
            scale, offset = self._command_scales["effort"]
        elif "effort" in self._state_signals and device.reply_stream is not None:
            stream = device.reply_stream
            sig = stream.route.codec.signals[self._state_signals["effort"]]
            scale, offset = stream.scales.get("effort", (1.0, 0.0))
        else:
            return _NO_TORQUE_LIMIT
        return max(abs(sig.minimum * scale + offset), abs(sig.maximum * scale + offset))

    def fault_code(self, t_s: float) -> int:
        """The fault code the schedule reports at ``t_s`` (0: none)."""
        return fault_code_at(self._faults, t_s)

    def is_silent(self, t_s: float) -> bool:
        """Whether ``t_s`` falls in a ``silent`` window (as if unplugged)."""
        return silent_at(self._silent, t_s)

    def listen_keys(self) -> list[int]:
        """Route keys of the frames this device answers."""
        return [] if self._command.free_mask else [route_key(self.wire_id, self.extended)]

    def listen_masks(self) -> list[tuple[int, int]]:
        """The command's (route key, key mask) when its id carries data."""
        route = self._command
        return [(route.key, route.key_mask)] if route.free_mask else []

    def tick(self, now_ns: int) -> list[can.Message]:
        """An actuator sends nothing on its own."""
        return []

    def next_tick_ns(self) -> int | None:
        """An actuator has no timer."""
        return None

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Apply one received frame at ``now_ns`` and return the reply, if any."""
        if msg.is_remote_frame:
            return None
        t_s = (now_ns - self.origin_ns) / 1e9
        if self._silent and self.is_silent(t_s):
            self.frames_ignored += 1  # unplugged: neither applied nor answered
            return None
        if self._last_ns is not None:
            self.physics.advance((now_ns - self._last_ns) / 1e9, self.command, self.enabled)
        self._last_ns = now_ns
        data = bytes(msg.data)
        special = self._specials.get(data)
        if special is not None:
            if special in self._enabling:
                self.enabled = True
            elif special in self._disabling:
                self.enabled = False
                self.command = None
            if special in self._zeroing:
                self.zero_offset = self.physics.position
        else:
            if len(data) != self._command.codec.length:
                return None  # firmware ignores frames of the wrong length
            signals = self._command.decode(msg)
            scales = self._command_scales
            self.command = {"effort": 0.0}  # no feed-forward interface: none
            self.command.update({n: signals[s] * scales[n][0] + scales[n][1]
                                 for n, s in self._command_signals.items()})
            self.command["position"] += self.zero_offset
            self.commands_received += 1
        self._replies += 1
        if self._drop_every is not None and self._replies % self._drop_every == 0:
            self.replies_dropped += 1
            return None
        return self.reply(self.fault_code(t_s))

    def reply(self, fault_code: int = 0) -> can.Message:
        """The feedback frame for the current state."""
        p = self.physics
        quantities = (p.position - self.zero_offset, p.velocity, p.torque,
                      round(p.temperature_c), float(fault_code))
        values = [quantities[i] for i in self._reply_picks]
        if self._scaled_reply:  # the interfaces' units back to the signals'
            values = [(v - o) / k for v, (k, o) in zip(values, self._reply_scales, strict=True)]
        data, _ = self._encode_reply(*values)
        if self.short_reply:
            data = data[:6]
        self.replies_sent += 1
        return self._feedback.frame(data)
