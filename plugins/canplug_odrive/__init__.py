"""canplug plugin: ODrive motor drives (firmware 0.6.x), CAN Simple protocol.

One DBC (``odrive_cansimple.dbc``, written for canplug from ODrive's
published protocol documentation; see ``docs/devices/odrive.md``) serves
three device types, which differ in the command the control loop sends:

- ``odrive_position``: ``Set_Input_Pos`` (position, velocity and torque
  feed-forward), the drive in position control;
- ``odrive_velocity``: ``Set_Input_Vel`` (velocity, torque feed-forward);
- ``odrive_torque``: ``Set_Input_Torque``.

Every one mixes the roles a real drive has: the heartbeat (10 Hz) and the
encoder estimates (100 Hz) are broadcasts; bus voltage and current, torques,
temperatures, the error registers and the version are read by remote (RTR)
frames as queries; setpoints get no reply; arming and disarming are actions
on ``Set_Axis_State``. Wire id = node id << 5 | command id (addressing
``shift`` 5). Units follow ros2_control: the drive speaks turns (rev, rev/s),
the interfaces radians (rad, rad/s), by the interfaces' declared ``scale``
(2π, data: no conversion code); torque is N·m on both sides.

Registered through the ``canplug`` entry-point group like any plugin; its
simulator comes through the ``canplug_sim_models`` hook.
"""

from __future__ import annotations

import math
from pathlib import Path

from canplug import (
    ActionSpec,
    AddressingSpec,
    CommandInterfaceSpec,
    CommandSpec,
    DeviceType,
    DeviceTypeSpec,
    FaultSpec,
    FeedbackSpec,
    PolicySpec,
    StateInterfaceSpec,
    hookimpl,
)

_HERE = Path(__file__).resolve().parent  # the DBC files are package data beside this module

__all__ = ["CONTROL_MODES", "AXIS_IDLE", "AXIS_CLOSED_LOOP", "TURN", "odrive_device_type",
           "canplug_device_types", "canplug_sim_models"]

AXIS_IDLE = 1
AXIS_CLOSED_LOOP = 8
"""``Axis_Requested_State`` values: disarmed, and closed-loop control (armed)."""

CONTROL_MODES: dict[str, int] = {"torque": 1, "velocity": 2, "position": 3}
"""``Control_Mode`` of each device type (``Input_Mode`` 1: passthrough)."""

TURN = 2 * math.pi
"""rad per rev: the scale of the interfaces the drive counts in turns."""
_SHIFT = AddressingSpec(scheme="shift", shift=5)


def _joint(signal: str, stream: str | None = None, scale: float = 1.0) -> StateInterfaceSpec:
    return StateInterfaceSpec(signal=signal, stream=stream, scale=scale)


def _device(signal: str, stream: str | None = None) -> StateInterfaceSpec:
    return StateInterfaceSpec(signal=signal, scope="device", stream=stream)


_FEEDBACK = {
    # broadcast by the drive on its own timers (axis.config.can.*_msg_rate_ms)
    "heartbeat": FeedbackSpec(message="Heartbeat", kind="broadcast"),
    "encoder": FeedbackSpec(message="Get_Encoder_Estimates", kind="broadcast"),
    # read by remote frames, outside the control path; diagnostic: they do not
    # make the drive's health (a late temperature must not disarm a joint)
    "torques": FeedbackSpec(message="Get_Torques", kind="query", remote=True, rate_hz=20.0,
                            timeout_ms=20.0, retries=1),
    "power": FeedbackSpec(message="Get_Bus_Voltage_Current", kind="query", remote=True,
                          rate_hz=10.0, timeout_ms=20.0, retries=1),
    "iq": FeedbackSpec(message="Get_Iq", kind="query", remote=True, rate_hz=10.0,
                       timeout_ms=20.0, retries=1),
    "temperature": FeedbackSpec(message="Get_Temperature", kind="query", remote=True,
                                rate_hz=1.0, timeout_ms=50.0, retries=2),
    "errors": FeedbackSpec(message="Get_Error", kind="query", remote=True, rate_hz=2.0,
                           timeout_ms=50.0, retries=2),
    "version": FeedbackSpec(message="Get_Version", kind="query", remote=True, timeout_ms=50.0,
                            retries=3),
}

_STATE = {
    "position": _joint("Pos_Estimate", scale=TURN),  # rev -> rad
    "velocity": _joint("Vel_Estimate", scale=TURN),  # rev/s -> rad/s
    "effort": _joint("Torque_Estimate"),
    "axis_state": _device("Axis_State"),
    "axis_error": _device("Axis_Error"),
    "bus_voltage": _device("Bus_Voltage"),
    "bus_current": _device("Bus_Current"),
    "iq_measured": _device("Iq_Measured"),
    "fet_temperature": _device("FET_Temperature"),
    "motor_temperature": _device("Motor_Temperature"),
    "firmware_major": _device("Fw_Version_Major"),
    "firmware_minor": _device("Fw_Version_Minor"),
    "firmware_revision": _device("Fw_Version_Revision"),
}


def _actions(mode: str) -> dict[str, ActionSpec]:
    return {
        # the drive's own state machine: armed (closed loop) and disarmed (idle)
        "closed_loop": ActionSpec(message="Set_Axis_State",
                                  signals={"Axis_Requested_State": AXIS_CLOSED_LOOP}),
        "idle": ActionSpec(message="Set_Axis_State", signals={"Axis_Requested_State": AXIS_IDLE}),
        "control_mode": ActionSpec(message="Set_Controller_Mode",
                                   signals={"Control_Mode": CONTROL_MODES[mode], "Input_Mode": 1}),
        "clear_errors": ActionSpec(message="Clear_Errors", signals={"Identify": 0}),
        "estop": ActionSpec(message="Estop"),
        "set_zero": ActionSpec(message="Set_Absolute_Position", signals={"Position": 0.0}),
        "reboot": ActionSpec(message="Reboot", signals={"Action": 0}),
    }


_COMMANDS: dict[str, tuple[CommandSpec, dict[str, CommandInterfaceSpec], dict[str, float]]] = {
    # setpoints are fire and forget: the drive answers none of them
    "position": (CommandSpec(message="Set_Input_Pos"), {
        "position": CommandInterfaceSpec(signal="Input_Pos", scale=TURN),
        "velocity": CommandInterfaceSpec(signal="Vel_FF", default=0.0, scale=TURN),
        "effort": CommandInterfaceSpec(signal="Torque_FF", default=0.0),
    }, {}),  # no zero command: position 0 is a target, not a safe state; idle is
    "velocity": (CommandSpec(message="Set_Input_Vel"), {
        "velocity": CommandInterfaceSpec(signal="Input_Vel", scale=TURN),
        "effort": CommandInterfaceSpec(signal="Input_Torque_FF", default=0.0),
    }, {"velocity": 0.0, "effort": 0.0}),
    "torque": (CommandSpec(message="Set_Input_Torque"), {
        "effort": CommandInterfaceSpec(signal="Input_Torque"),
    }, {"effort": 0.0}),
}


def odrive_device_type(mode: str) -> DeviceType:
    """The device type ``odrive_<mode>`` (``position``, ``velocity`` or ``torque``)."""
    command, interfaces, zero = _COMMANDS[mode]
    return DeviceType(DeviceTypeSpec(
        name=f"odrive_{mode}",
        description=f"ODrive (firmware 0.6, CAN Simple), {mode} control",
        dbc=_HERE / "odrive_cansimple.dbc",
        addressing=_SHIFT,
        feedback=dict(_FEEDBACK),
        commands={"setpoint": command},
        actions=_actions(mode),
        state_interfaces=dict(_STATE),
        command_interfaces=interfaces,
        # arm: the control mode first, then closed loop; disarm: idle
        on_activate=("control_mode", "closed_loop"),
        on_deactivate=("idle",),
        on_watchdog=("idle",),
        on_recover=("closed_loop",),
        zero_command=zero,
        # the drive disarms itself on an error; its bits come from the DBC's value tables
        faults={
            "axis": FaultSpec(signal="Axis_Error", kind="bitmask", stream="heartbeat"),
            "active": FaultSpec(signal="Active_Errors", kind="bitmask", stream="errors"),
            "disarm": FaultSpec(signal="Disarm_Reason", kind="bitmask", stream="errors"),
        },
        # broadcasts judge the drive's health: the encoder is stale after 3 of its
        # 10 ms periods, the heartbeat after 3 of 100 ms
        policy=PolicySpec(stale_timeout_ms=30.0, lost_timeout_ms=500.0, max_missed=3,
                          recover_after=3),
        sim_model="odrive",
    ))


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    """The position, velocity and torque device types."""
    return [odrive_device_type(mode) for mode in ("position", "velocity", "torque")]


@hookimpl
def canplug_sim_models() -> dict[str, str]:
    """The simulated ODrive (see :mod:`canplug_odrive.sim`), imported only
    when a simulation builds one."""
    return {"odrive": "canplug_odrive.sim:SimOdrive"}
