"""canplug plugin: CubeMars / T-motor AK-series actuators in MIT mode.

Registered through the ``canplug`` entry-point group like any third-party
plugin. One DBC (``cubemars_ak_mit.dbc``) serves every model; the models
differ only in their velocity and torque ranges, given as signal ranges.
"""

from __future__ import annotations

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
    SignalRange,
    StateInterfaceSpec,
    TypeSimSpec,
    hookimpl,
)

_HERE = Path(__file__).resolve().parent  # the DBC files are package data beside this module

__all__ = ["MODELS", "FAULT_CODES", "mit_device_type", "canplug_device_types"]

MODELS: dict[str, tuple[float, float]] = {
    # model: (max |velocity| rad/s, max |torque| N m), AK driver manual
    "ak80_9": (50.0, 18.0),
    "ak60_6": (45.0, 15.0),
    "ak10_9": (50.0, 65.0),
    "ak70_10": (50.0, 25.0),
}

_POSITION = SignalRange(minimum=-12.5, maximum=12.5)
_KP = SignalRange(minimum=0.0, maximum=500.0)
_KD = SignalRange(minimum=0.0, maximum=5.0)

FAULT_CODES: dict[int, str] = {
    # MIT reply byte 7 (AK driver manual)
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder",
    6: "phase-current unbalance",
}

ENTER_MOTOR_MODE = "FFFFFFFFFFFFFFFC"
EXIT_MOTOR_MODE = "FFFFFFFFFFFFFFFD"
SET_ZERO = "FFFFFFFFFFFFFFFE"


def mit_device_type(model: str) -> DeviceType:
    """The device type ``cubemars_<model>`` with that model's ranges."""
    v_max, t_max = MODELS[model]
    velocity = SignalRange(minimum=-v_max, maximum=v_max)
    torque = SignalRange(minimum=-t_max, maximum=t_max)
    spec = DeviceTypeSpec(
        name=f"cubemars_{model}",
        description=f"CubeMars {model.upper().replace('_', '-')} actuator, MIT mode",
        dbc=_HERE / "cubemars_ak_mit.dbc",
        message_addressing={
            # the command's wire id is the node id; every reply comes on host id 0,
            # the node id in its first byte
            "MIT_Command": AddressingSpec(scheme="offset", base=0),
            "MIT_Reply": AddressingSpec(scheme="payload", signal="driver_id"),
        },
        feedback={"reply": FeedbackSpec(message="MIT_Reply", kind="reply")},
        commands={"mit": CommandSpec(message="MIT_Command", reply="reply")},
        actions={
            # raw payloads on the command's id; the firmware answers each with a reply
            "enter_motor_mode": ActionSpec(message="MIT_Command", raw=ENTER_MOTOR_MODE, reply="reply"),
            "exit_motor_mode": ActionSpec(message="MIT_Command", raw=EXIT_MOTOR_MODE, reply="reply"),
            "set_zero": ActionSpec(message="MIT_Command", raw=SET_ZERO, reply="reply"),
        },
        state_interfaces={
            "position": StateInterfaceSpec(signal="position"),
            "velocity": StateInterfaceSpec(signal="velocity"),
            "effort": StateInterfaceSpec(signal="torque"),
            "temperature": StateInterfaceSpec(signal="temperature", scope="device", optional=True),
            "error_code": StateInterfaceSpec(signal="error_code", scope="device", optional=True),
        },
        command_interfaces={
            "position": CommandInterfaceSpec(signal="p_des"),
            "velocity": CommandInterfaceSpec(signal="v_des", default=0.0),
            "effort": CommandInterfaceSpec(signal="t_ff", default=0.0),
            "kp": CommandInterfaceSpec(signal="kp", default=0.0),
            "kd": CommandInterfaceSpec(signal="kd", default=0.0),
        },
        signal_ranges={
            "MIT_Command.p_des": _POSITION,
            "MIT_Command.v_des": velocity,
            "MIT_Command.t_ff": torque,
            "MIT_Command.kp": _KP,
            "MIT_Command.kd": _KD,
            "MIT_Reply.position": _POSITION,
            "MIT_Reply.velocity": velocity,
            "MIT_Reply.torque": torque,
        },
        on_activate=("enter_motor_mode",),
        on_deactivate=("exit_motor_mode",),
        on_watchdog=("exit_motor_mode",),
        policy=PolicySpec(stale_timeout_ms=20.0, lost_timeout_ms=500.0),
        # zero torque: no stiffness, no damping, no feed-forward
        zero_command={"position": 0.0, "velocity": 0.0, "kp": 0.0, "kd": 0.0, "effort": 0.0},
        faults={"error": FaultSpec(signal="error_code", names=FAULT_CODES)},
        sim_model="actuator",
        # the MIT law, and the action that sets the zero (enabling and disabling are the
        # lifecycle roles above)
        sim=TypeSimSpec(position="position", velocity="velocity", effort="effort", kp="kp",
                        kd="kd", zero=("set_zero",)),
    )
    return DeviceType(spec)


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    """Every AK model of :data:`MODELS` as a device type."""
    return [mit_device_type(model) for model in MODELS]
