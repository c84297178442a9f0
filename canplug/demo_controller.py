"""The built-in demo controller of ``canplug run``: per joint, hold a
position or follow a sine, through whichever command interfaces the joint
has:

- a **position** interface: the trajectory's position (and its velocity,
  ``kp``, ``kd`` and zero ``effort`` where the joint has those, MIT style);
- else a **velocity** interface: the trajectory's velocity (the drive's own
  loop follows it; the position follows the sine from where it started);
- else an **effort** interface: a PD law on the measured state,
  ``effort = kp (position* - position) + kd (velocity* - velocity)``, with
  the trajectory's ``kp`` and ``kd`` (it needs the joint's ``position`` and
  ``velocity`` state interfaces).

What it cannot drive is said, not skipped in silence: :meth:`DemoController.advice`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from canplug.config_model import TrajectorySpec
from canplug.interface_handles import CommandHandle, StateHandle
from canplug.system import CanSystem

__all__ = ["DemoController"]

_MIT = ("position", "velocity", "kp", "kd", "effort")


class DemoController:
    """Sets each joint's command interfaces from its trajectory every cycle.

    Joints without a trajectory hold position 0 with the default gains.
    """

    def __init__(self, system: CanSystem, trajectories: Mapping[str, TrajectorySpec]) -> None:
        self.trajectories: dict[str, TrajectorySpec] = {}
        self._targets: list[tuple[TrajectorySpec, list[tuple[str, CommandHandle]]]] = []
        self._velocity: list[tuple[TrajectorySpec, CommandHandle]] = []
        self._effort: list[tuple[TrajectorySpec, CommandHandle, StateHandle, StateHandle]] = []
        self._advice: list[str] = []
        commands = set(system.command_interface_names)
        states = set(system.state_interface_names)
        self._system = system
        for index, device in enumerate(system.devices):
            joint = device.joint
            prefix = f"{joint}/"
            spec = trajectories.get(joint, TrajectorySpec())
            if f"{prefix}position" in commands:
                self.trajectories[joint] = spec
                handles = [(local, system.command_handle(f"{prefix}{local}"))
                           for local in _MIT if f"{prefix}{local}" in commands]
                self._targets.append((spec, handles))
            elif f"{prefix}velocity" in commands:
                self.trajectories[joint] = spec
                self._velocity.append((spec, system.command_handle(f"{prefix}velocity")))
            elif (f"{prefix}effort" in commands and f"{prefix}position" in states
                  and f"{prefix}velocity" in states):
                self.trajectories[joint] = spec
                self._effort.append((spec, system.command_handle(f"{prefix}effort"),
                                     system.state_handle(f"{prefix}position"),
                                     system.state_handle(f"{prefix}velocity")))
            elif joint in trajectories:
                self._advice.append(
                    f"controller.{joint}: the demo controller drives a joint's position, velocity "
                    f"or effort interface (effort by a PD law on its position and velocity "
                    f"states), and joint {joint!r} (device {device.name!r}, type "
                    f"{device.device_type.name!r}) has none it can use: this entry does not apply")
            driven = self._driven(joint, commands)
            for local, iface in device.command_specs.items():
                full = device.interface_name(local, iface)
                if local in driven and iface.scope == "joint":
                    continue
                if math.isnan(device.commands[local]):
                    self._advice.append(
                        f"devices[{index}]: command interface {full!r} has no default and nothing "
                        f"in this configuration sets it (the demo controller does not drive it): "
                        f"no command goes out until it is set, so device {device.name!r} gets "
                        f"nothing to answer and stays lost; give it command_defaults: "
                        f"{{{local}: ...}}, or set it from your own controller")

    def _driven(self, joint: str, commands: set[str]) -> set[str]:
        """The local command interfaces of ``joint`` this controller sets."""
        prefix = f"{joint}/"
        if f"{prefix}position" in commands:
            return {local for local in _MIT if f"{prefix}{local}" in commands}
        if f"{prefix}velocity" in commands:
            return {"velocity"}
        if any(h.name == f"{prefix}effort" for _, h, _, _ in self._effort):
            return {"effort"}
        return set()

    def advice(self) -> list[str]:
        """What the configuration asks that this controller cannot do, one
        line each: a controller entry that does not apply to its joint, a
        required command interface nothing sets (its device then sends nothing
        and is never answered). ``canplug check`` and ``run`` print them as
        warnings."""
        return list(self._advice)

    @staticmethod
    def target(spec: TrajectorySpec, t: float) -> tuple[float, float]:
        """Desired (position, velocity) of ``device_type`` at time ``t`` seconds."""
        if spec.kind == "hold":
            return spec.offset, 0.0
        omega = 2 * math.pi * spec.frequency_hz
        phase = omega * t + math.radians(spec.phase_deg)
        return (spec.offset + spec.amplitude * math.sin(phase),
                spec.amplitude * omega * math.cos(phase))

    def __call__(self, t: float, period: float) -> None:
        """Write every joint's commands for time ``t``."""
        for spec, handles in self._targets:
            position, velocity = self.target(spec, t)
            values = {"position": position, "velocity": velocity, "kp": spec.kp, "kd": spec.kd,
                      "effort": 0.0}
            for local, handle in handles:
                handle.value = values[local]
        for spec, handle in self._velocity:
            handle.value = self.target(spec, t)[1]
        for spec, effort, position_state, velocity_state in self._effort:
            position, velocity = self.target(spec, t)
            q, v = position_state.value, velocity_state.value
            if math.isnan(q) or math.isnan(v):
                effort.value = 0.0  # no feedback yet: no torque
                continue
            effort.value = spec.kp * (position - q) + spec.kd * (velocity - v)
