"""canplug plugin for the ACME servo (the writing-a-plugin tutorial).

Two device types: ``acme_servo``, the pure-YAML type beside this file, and
``acme_servo_geared``, the same servo behind a 6:1 gearbox mounted reversed,
which needs a few lines of Python the DBC cannot say.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib.resources import files

from canplug import DeviceType, hookimpl
from canplug import load_device_type_file


class GearedServo(DeviceType):
    """A servo behind a gearbox: joint = motor / ratio, times direction (+1/-1).

    Stiffness and damping scale with the square of the ratio: a joint
    stiffness kp_j is kp_j / ratio**2 at the motor.
    """

    def __init__(self, base: DeviceType, *, name: str, ratio: float, direction: int) -> None:
        super().__init__(base.spec.model_copy(update={"name": name}))
        self.ratio = ratio
        self.direction = direction

    def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """Joint units to motor units."""
        r, d = self.ratio, self.direction
        return {
            "position": values["position"] * r * d,
            "velocity": values["velocity"] * r * d,
            "effort": values["effort"] / r * d,
            "kp": values["kp"] / r**2,
            "kd": values["kd"] / r**2,
        }

    def convert_feedback(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """Motor units to joint units."""
        r, d = self.ratio, self.direction
        out = dict(values)
        for name, factor in (("position", 1 / r), ("velocity", 1 / r), ("effort", r)):
            if name in out:
                out[name] = out[name] * factor * d
        return out


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    """The plain servo and the geared one."""
    base = load_device_type_file(str(files(__name__) / "acme_servo.yaml"))
    return [base, GearedServo(base, name="acme_servo_geared", ratio=6.0, direction=-1)]
