"""The joint behind a generic simulated device: one of four control laws
(:class:`~canplug.device_type_spec.TypeSimSpec`), in the interfaces' units.

- ``mit``: ``torque = kp (p* - p) + kd (v* - v) + tau_ff``, clamped to the
  torque range, on the rigid joint of :class:`~canplug.sim.actuator.ActuatorPhysics`;
- ``position``: the drive's own position loop, seen from outside as a
  first-order lag to the target (time constant ``tau``), the velocity its
  derivative;
- ``velocity``: a first-order lag of the velocity to its target, the
  position its integral;
- ``effort``: the commanded torque on the rigid joint.

Disabled, the joint applies no torque: it coasts (``mit``, ``effort``) or
stops where it is (``position``, ``velocity``: the drive's loop is off).
A zero offset makes the current position read 0. Each law is exact for
a piecewise-constant command, whatever the steps between calls.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from canplug.device_type_spec import TypeSimSpec
from canplug.sim.actuator import ActuatorPhysics

__all__ = ["SimJoint"]

_ROLES = ("position", "velocity", "effort", "kp", "kd")


class SimJoint:
    """One simulated joint under ``law`` (see the module docstring).

    ``physics`` carries the rigid joint (inertia, damping, torque limit,
    temperature); ``tau_ns`` is the lag of the ``position`` and ``velocity``
    laws (0: the target at once)."""

    def __init__(self, law: str, physics: ActuatorPhysics, tau_ns: int) -> None:
        self.law = law
        self.physics = physics
        self.tau_ns = tau_ns
        self.enabled = False
        self.zero_offset = 0.0
        self.targets: dict[str, float] = dict.fromkeys(_ROLES, 0.0)
        self._t_ns: int | None = None

    @classmethod
    def of(cls, hints: TypeSimSpec, physics: ActuatorPhysics, tau_ns: int) -> SimJoint | None:
        """The joint the ``sim:`` hints describe, or ``None`` (no law)."""
        law = hints.law
        return None if law is None else cls(law, physics, tau_ns)

    # ---- the device's frames ------------------------------------------------
    def command(self, values: Mapping[str, float], now_ns: int) -> None:
        """New targets from ``now_ns`` on (role -> value, interface units)."""
        self.advance(now_ns)
        for role, value in values.items():
            if role in self.targets and math.isfinite(value):
                self.targets[role] = value + (self.zero_offset if role == "position" else 0.0)

    def enable(self, on: bool, now_ns: int) -> None:
        """The drive enabled (its loop running) or disabled (no torque)."""
        self.advance(now_ns)
        if on and not self.enabled and self.law in ("position", "velocity"):
            # a drive's own loop starts from where the joint is, not from an old target
            self.targets["position"] = self.physics.position
            self.targets["velocity"] = 0.0
        self.enabled = on

    def set_zero(self, now_ns: int) -> None:
        """The current position reads 0 from now on."""
        self.advance(now_ns)
        self.zero_offset = self.physics.position

    # ---- what it reports ------------------------------------------------------
    def reading(self, now_ns: int) -> dict[str, float]:
        """Position, velocity, effort and temperature at ``now_ns``."""
        self.advance(now_ns)
        p = self.physics
        return {"position": p.position - self.zero_offset, "velocity": p.velocity,
                "effort": p.torque, "temperature": p.temperature_c}

    # ---- the laws ------------------------------------------------------------
    def advance(self, now_ns: int) -> None:
        """Bring the joint to ``now_ns`` (never backwards)."""
        last, self._t_ns = self._t_ns, now_ns if self._t_ns is None else max(self._t_ns, now_ns)
        if last is None or now_ns <= last:
            return
        dt = (now_ns - last) / 1e9
        p = self.physics
        if self.law == "mit" or self.law == "effort":
            t = self.targets
            command = dict(t) if self.law == "mit" else {"position": 0.0, "velocity": 0.0,
                                                         "kp": 0.0, "kd": 0.0, "effort": t["effort"]}
            p.advance(dt, command, self.enabled)
            return
        if not self.enabled:  # the drive's loop is off: it stays where it is
            p.velocity = 0.0
            p.torque = 0.0
            return
        tau = self.tau_ns / 1e9
        decay = math.exp(-dt / tau) if tau > 0 else 0.0
        if self.law == "position":
            target = self.targets["position"]
            p.position = target + (p.position - target) * decay
            p.velocity = (target - p.position) / tau if tau > 0 else 0.0
        else:
            target = self.targets["velocity"]
            start = p.velocity
            p.velocity = target + (start - target) * decay
            p.position += target * dt + (start - target) * tau * (1.0 - decay)
        p.torque = p.damping * p.velocity  # what holds it against the damping
