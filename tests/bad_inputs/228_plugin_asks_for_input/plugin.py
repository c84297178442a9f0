"""A plugin that asks for input at import (a licence prompt): with nobody to
answer, it must fail at once instead of waiting for ever."""

from __future__ import annotations

from pathlib import Path

from canplug import (AddressingSpec, CommandInterfaceSpec, CommandSpec, DeviceType, DeviceTypeSpec,
                     FeedbackSpec, StateInterfaceSpec, hookimpl)

LICENCE = input("licence key: ")


HERE = Path(__file__).resolve().parent


def acme_servo_spec(kind: str = "reply") -> DeviceTypeSpec:
    return DeviceTypeSpec(
        name="acme_servo",
        dbc=HERE / "acme_servo.dbc",
        addressing=AddressingSpec(scheme="offset"),
        feedback={"feedback": FeedbackSpec(message="Servo_Feedback", kind=kind)},  # type: ignore[arg-type]
        commands={"servo": CommandSpec(message="Servo_Command", reply="feedback")},
        state_interfaces={
            "position": StateInterfaceSpec(signal="position"),
            "velocity": StateInterfaceSpec(signal="velocity"),
            "effort": StateInterfaceSpec(signal="current"),
        },
        command_interfaces={
            "position": CommandInterfaceSpec(signal="position"),
            "velocity": CommandInterfaceSpec(signal="velocity", default=0.0),
        },
    )


def acme_servo(kind: str = "reply") -> DeviceType:
    return DeviceType(acme_servo_spec(kind))


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    return [acme_servo()]
