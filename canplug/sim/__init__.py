"""Simulated devices built from the same device types the host uses."""

from __future__ import annotations

from canplug.clock import Clock
from canplug.errors import ConfigError
from canplug.sim.actuator import ActuatorPhysics, SimActuator
from canplug.sim.network import SimNetwork
from canplug.system import CanSystem

__all__ = ["ActuatorPhysics", "SimActuator", "SimNetwork", "simulate_system"]


def simulate_system(system: CanSystem, clock: Clock | None = None) -> SimNetwork:
    """Build a :class:`SimNetwork` answering for every device of ``system``.

    The simulator joins the system's virtual channel; open it before the host
    sends. Raises :class:`ConfigError` for a device type without a simulator.
    """
    sims: list[SimActuator] = []
    for index, device in enumerate(system.devices):
        model = device.device_type.spec.sim_model
        if model != "actuator":
            raise ConfigError(
                f"simulate: true, but device type {device.device_type.name!r} has no simulator "
                f"(sim_model {model!r}; expected 'actuator')",
                key_path=f"devices[{index}].type",
            )
        sims.append(SimActuator(device, system.spec.devices[index].sim))
    return SimNetwork(system.spec.bus.channel, sims, clock if clock is not None else system.clock)
