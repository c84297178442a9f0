"""A simulated ODrive (sim model ``odrive``), given to canplug through the
``canplug_sim_models`` hook as a third-party plugin would.

It speaks the device type's own messages, through the host device's
compiled routes, and models what the control loop relies on:

- the axis state machine: ``Set_Axis_State`` 8 arms (closed-loop control)
  unless an error is active, 1 disarms (idle); an error disarms the axis, as
  the drive does, until ``Clear_Errors`` (and a new arm request);
- the cascaded controller of the drive in closed loop: velocity setpoint
  ``pos_gain * (input_pos - pos) + vel_ff``, torque ``vel_gain * (vel_sp -
  vel) + torque_ff`` (position control), ``vel_gain * (input_vel - vel) +
  torque_ff`` (velocity control), ``input_torque`` (torque control), driving
  the rigid joint of :class:`canplug.sim.ActuatorPhysics` (in turns);
- the heartbeat and the encoder estimates broadcast at their periods, and
  the answers to remote frames (bus voltage and current, Iq, torques,
  temperatures, errors, version);
- faults on the ``sim:`` schedule: ``fault: [[t, bits]]`` sets ``Axis_Error``
  (any width) at ``t`` seconds, which disarms the axis; ``silent`` windows in
  which it neither sends nor answers nor applies anything.
"""

from __future__ import annotations

import math

import can

from canplug import Device, Route, SimSpec, route_key
from canplug.sim import ActuatorPhysics, silent_at

__all__ = ["SimOdrive", "POS_GAIN", "VEL_GAIN", "TORQUE_CONSTANT"]

POS_GAIN = 20.0
"""(rev/s) per rev: ODrive's default position gain."""
VEL_GAIN = 1.0
"""N·m per (rev/s): stiffer than ODrive's default (0.16), for a light simulated joint."""
TORQUE_CONSTANT = 0.083
"""N·m per A (8.27 / 100 KV)."""
_TORQUE_LIMIT = 10.0
_BUS_VOLTAGE = 24.0
_TURN = 2 * math.pi
_FW = (0, 6, 11)

_CONTROL_TORQUE, _CONTROL_VELOCITY, _CONTROL_POSITION = 1, 2, 3
_IDLE, _CLOSED_LOOP = 1, 8


class SimOdrive:
    """One simulated ODrive axis, answering on its node's wire ids."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        self._routes: dict[str, Route] = {r.codec.name: r for r in device.routes()}
        self._by_key = {r.key: r for r in self._routes.values()}
        self._broadcasts = [(s.route, s.period_ns) for s in device.streams
                            if s.kind == "broadcast" and s.period_ns]
        self._due: list[int | None] = [None] * len(self._broadcasts)
        # the joint in turns: J [kg m^2] * 2 pi is the inertia felt per rev/s^2
        self.physics = ActuatorPhysics(inertia=sim.inertia * _TURN, damping=sim.damping * _TURN,
                                       torque_limit=_TORQUE_LIMIT, ambient_c=sim.ambient_temperature_c,
                                       position=sim.initial_position / _TURN,
                                       temperature_c=sim.ambient_temperature_c)
        self._silent = sorted(sim.silent)
        self._faults = sorted(sim.fault)
        self._next_fault = 0
        self.axis_state = _IDLE
        self.axis_error = 0
        self.disarm_reason = 0
        self.control_mode = _CONTROL_POSITION
        self.input_pos = self.physics.position
        self.input_vel = 0.0
        self.input_torque = 0.0
        self.vel_ff = 0.0
        self.torque_ff = 0.0
        self.zero_offset = 0.0
        self.setpoints_received = 0
        self.setpoints_ignored = 0  # while not in closed loop
        self.frames_sent = 0
        self._last_ns: int | None = None

    # ---- the network's interface -------------------------------------------------
    def listen_keys(self) -> list[int]:
        """Every wire id of the node: commands, actions and remote requests."""
        return list(self._by_key)

    def is_silent(self, t_s: float) -> bool:
        """Whether ``t_s`` falls in a ``silent`` window (as if unplugged)."""
        return silent_at(self._silent, t_s)

    def next_tick_ns(self) -> int | None:
        """The earliest next broadcast."""
        dues = [d if d is not None else self.origin_ns for d in self._due]
        return min(dues) if dues else None

    def tick(self, now_ns: int) -> list[can.Message]:
        """The broadcasts whose period has come round."""
        self._advance(now_ns)
        out: list[can.Message] = []
        silent = self.is_silent(self._t(now_ns))
        for index, (route, period) in enumerate(self._broadcasts):
            due = self._due[index]
            if due is None:
                due = self.origin_ns
            if now_ns < due:
                continue
            if not silent:
                out.append(self._frame(route))
            due += period
            if due <= now_ns:  # fell behind (a stall): resynchronise, no burst
                due = now_ns + period
            self._due[index] = due
        return out

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Apply one frame at ``now_ns``; the answer to a remote frame, if any."""
        if msg.is_error_frame or self.is_silent(self._t(now_ns)):
            return None
        self._advance(now_ns)
        route = self._by_key.get(route_key(msg.arbitration_id, msg.is_extended_id))
        if route is None:
            return None
        if msg.is_remote_frame:
            return self._frame(route)
        values = route.codec.decode(bytes(msg.data))
        self._apply(route.codec.name, values)
        return None

    # ---- the drive -----------------------------------------------------------------
    def _t(self, now_ns: int) -> float:
        return (now_ns - self.origin_ns) / 1e9

    def _advance(self, now_ns: int) -> None:
        t = self._t(now_ns)
        while self._next_fault < len(self._faults) and self._faults[self._next_fault][0] <= t:
            bits = self._faults[self._next_fault][1]
            self._next_fault += 1
            self.axis_error = bits
            if bits:
                self.disarm_reason = bits
                self.axis_state = _IDLE  # an error disarms the axis
        if self._last_ns is not None and now_ns > self._last_ns:
            self.physics.advance((now_ns - self._last_ns) / 1e9, self._law(), True)
        self._last_ns = now_ns

    def _law(self) -> dict[str, float]:
        """The drive's controller as the physics model's PD law (in turns)."""
        if self.axis_state != _CLOSED_LOOP:
            return {"kp": 0.0, "kd": 0.0, "position": 0.0, "velocity": 0.0, "effort": 0.0}
        if self.control_mode == _CONTROL_POSITION:
            return {"kp": POS_GAIN * VEL_GAIN, "kd": VEL_GAIN, "position": self.input_pos,
                    "velocity": self.vel_ff, "effort": self.torque_ff}
        if self.control_mode == _CONTROL_VELOCITY:
            return {"kp": 0.0, "kd": VEL_GAIN, "position": 0.0, "velocity": self.input_vel,
                    "effort": self.torque_ff}
        return {"kp": 0.0, "kd": 0.0, "position": 0.0, "velocity": 0.0, "effort": self.input_torque}

    def _apply(self, message: str, v: dict[str, float]) -> None:
        if message == "Set_Axis_State":
            requested = int(v.get("Axis_Requested_State", 0))
            if requested == _CLOSED_LOOP and not self.axis_error:
                if self.axis_state != _CLOSED_LOOP:
                    self.input_pos = self.physics.position  # armed where it stands
                self.axis_state = _CLOSED_LOOP
            elif requested == _IDLE:
                self.axis_state = _IDLE
        elif message == "Set_Controller_Mode":
            self.control_mode = int(v.get("Control_Mode", self.control_mode))
        elif message == "Clear_Errors":
            self.axis_error = 0
            self.disarm_reason = 0
        elif message == "Estop":
            self.axis_error |= 0x4000000  # ESTOP_REQUESTED
            self.axis_state = _IDLE
        elif message == "Set_Absolute_Position":
            self.zero_offset = self.physics.position - v.get("Position", 0.0)
        elif message in ("Set_Input_Pos", "Set_Input_Vel", "Set_Input_Torque"):
            if self.axis_state != _CLOSED_LOOP:
                self.setpoints_ignored += 1
                return
            self.setpoints_received += 1
            if message == "Set_Input_Pos":
                self.input_pos = v.get("Input_Pos", 0.0) + self.zero_offset
                self.vel_ff = v.get("Vel_FF", 0.0)
                self.torque_ff = v.get("Torque_FF", 0.0)
            elif message == "Set_Input_Vel":
                self.input_vel = v.get("Input_Vel", 0.0)
                self.torque_ff = v.get("Input_Torque_FF", 0.0)
            else:
                self.input_torque = v.get("Input_Torque", 0.0)

    def _values(self) -> dict[str, float]:
        p = self.physics
        iq = p.torque / TORQUE_CONSTANT
        return {
            "Axis_Error": float(self.axis_error), "Axis_State": float(self.axis_state),
            "Procedure_Result": 0.0, "Trajectory_Done_Flag": 1.0,
            "Pos_Estimate": p.position - self.zero_offset, "Vel_Estimate": p.velocity,
            "Torque_Target": p.torque, "Torque_Estimate": p.torque,
            "Bus_Voltage": _BUS_VOLTAGE, "Bus_Current": abs(p.torque * p.velocity * _TURN) / _BUS_VOLTAGE,
            "Iq_Setpoint": iq, "Iq_Measured": iq,
            "FET_Temperature": p.temperature_c + 5.0, "Motor_Temperature": p.temperature_c,
            "Active_Errors": float(self.axis_error), "Disarm_Reason": float(self.disarm_reason),
            "Protocol_Version": 2.0, "Hw_Version_Major": 4.0, "Hw_Version_Minor": 4.0,
            "Hw_Version_Variant": 58.0, "Fw_Version_Major": float(_FW[0]),
            "Fw_Version_Minor": float(_FW[1]), "Fw_Version_Revision": float(_FW[2]),
            "Fw_Version_Unreleased": 0.0,
            "Electrical_Power": p.torque * p.velocity * _TURN, "Mechanical_Power": p.torque * p.velocity * _TURN,
        }

    def _frame(self, route: Route) -> can.Message:
        values = self._values()
        signals = {name: values[name] for name in route.codec.signals if name in values}
        data, _ = route.codec.encode(signals)
        self.frames_sent += 1
        return route.frame(data)
