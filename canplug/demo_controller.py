"""The built-in demo controller of ``canplug run``: per joint, hold a
position or follow a sine, through the MIT-style command interfaces
(position, velocity, kp, kd, effort)."""

from __future__ import annotations

import math
from collections.abc import Mapping

from canplug.config_model import TrajectorySpec
from canplug.system import CanSystem
from canplug.interface_handles import CommandHandle

__all__ = ["DemoController"]


class DemoController:
    """Sets each joint's command interfaces from its trajectory every cycle.

    Joints without a trajectory hold position 0 with the default gains.
    """

    def __init__(self, system: CanSystem, trajectories: Mapping[str, TrajectorySpec]) -> None:
        self.trajectories: dict[str, TrajectorySpec] = {}
        self._targets: list[tuple[TrajectorySpec, list[tuple[str, CommandHandle]]]] = []
        commands = set(system.command_interface_names)
        self._system = system
        for device in system.devices:
            joint = device.joint
            prefix = f"{joint}/"
            if f"{prefix}position" not in commands:
                continue
            spec = trajectories.get(joint, TrajectorySpec())
            self.trajectories[joint] = spec
            handles = [(local, system.command_handle(f"{prefix}{local}"))
                       for local in ("position", "velocity", "kp", "kd", "effort")
                       if f"{prefix}{local}" in commands]
            self._targets.append((spec, handles))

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
