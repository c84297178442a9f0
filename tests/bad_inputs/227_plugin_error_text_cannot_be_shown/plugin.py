"""A plugin that fails at import with an exception whose text cannot be had
(its ``__str__`` indexes an empty list, as a vendor SDK's error class did)."""

from __future__ import annotations

from pathlib import Path

from canplug import (AddressingSpec, CommandInterfaceSpec, CommandSpec, DeviceType, DeviceTypeSpec,
                     FeedbackSpec, StateInterfaceSpec, hookimpl)



class SdkError(Exception):
    def __init__(self) -> None:
        super().__init__()
        self.errors: list[str] = []

    def __str__(self) -> str:
        return self.errors[0]


raise SdkError()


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
