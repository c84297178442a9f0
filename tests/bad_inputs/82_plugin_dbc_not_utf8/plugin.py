"""A plugin whose DBC file is Latin-1, not UTF-8."""

from __future__ import annotations

from pathlib import Path

from canplug import (AddressingSpec, DeviceType, DeviceTypeSpec, InterfaceSpec, MessageSpec,
                     hookimpl)


HERE = Path(__file__).resolve().parent


def acme_servo_spec(pattern: str = "command_response") -> DeviceTypeSpec:
    return DeviceTypeSpec(
        name="acme_servo",
        dbc=HERE / "acme_servo.dbc",
        pattern=pattern,  # type: ignore[arg-type]
        messages={
            "command": MessageSpec(message="Servo_Command",
                                   addressing=AddressingSpec(scheme="offset")),
            "feedback": MessageSpec(message="Servo_Feedback",
                                    addressing=AddressingSpec(scheme="offset")),
        },
        state_interfaces={
            "position": InterfaceSpec(signal="position"),
            "velocity": InterfaceSpec(signal="velocity"),
            "effort": InterfaceSpec(signal="current"),
        },
        command_interfaces={
            "position": InterfaceSpec(signal="position"),
            "velocity": InterfaceSpec(signal="velocity", default=0.0),
        },
    )


def acme_servo(pattern: str = "command_response") -> DeviceType:
    return DeviceType(acme_servo_spec(pattern))


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    return [acme_servo()]
