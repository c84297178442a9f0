"""Simulated devices, built from a configuration and its device types alone.

The simulated side never borrows the host's engine: each device is built
anew (:func:`canplug.device_build.build_device`) from the configuration's entry and
its device type, so it can run in the host's process (``simulate: true``) or
in a process of its own, on any python-can transport (``canplug sim``).

A device type names its simulator with ``sim_model``: canplug's own
``actuator`` (command-response MIT-style joint), ``imu`` (broadcasting
sensor), ``power_board`` (query-response board), or a model a plugin adds
through the ``canplug_sim_models`` hook (see ``docs/writing-a-plugin.md``).
A type that names none gets the generic model (:class:`GenericSim`), derived
from its declaration. A model is a factory ``factory(device, sim) -> SimDevice``.

Between the host and the devices, each bus may be modelled
(:mod:`canplug.sim.wire`): wire time and arbitration, each device's firmware
(RX FIFO, parse time, reply latency), a USB-CAN converter. See
``docs/simulation.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import can

from canplug.clock import Clock, MonotonicClock
from canplug.config_model import SimSpec, SystemSpec
from canplug.device import Device
from canplug.device_build import build_device
from canplug.device_type import DeviceType
from canplug.errors import ConfigError, DbcError, PluginError, exception_text
from canplug.plugins import LazyFactory
from canplug.sim.actuator import ActuatorPhysics, SimActuator
from canplug.sim.firmware import Firmware, FirmwareCounters
from canplug.sim.generic import GenericSim
from canplug.sim.network import PumpingClock, SimDevice, SimNetwork, Simulation
from canplug.sim.scripted import silent_at
from canplug.sim.sensors import SimImu, SimPowerBoard
from canplug.sim.wire import BusModel

__all__ = ["ActuatorPhysics", "SimActuator", "SimImu", "SimPowerBoard", "GenericSim", "SimDevice",
           "SimNetwork", "PumpingClock", "SimFactory", "Simulation", "BusModel", "Firmware", "FirmwareCounters",
           "SIM_MODELS", "HostSystem", "sim_devices", "build_sim_devices", "build_simulation",
           "simulate_system", "open_simulation", "check_transport", "silent_at"]

SimFactory = Callable[[Device, SimSpec], SimDevice]
"""Builds the simulated side of one device from its run-time device and its
configuration's ``sim:`` section."""

SIM_MODELS: dict[str, SimFactory] = {
    "actuator": SimActuator,
    "imu": SimImu,
    "power_board": SimPowerBoard,
}
"""canplug's own simulator models, by the name a device type gives in
``sim_model``; a type with no ``sim_model`` gets :class:`GenericSim`."""


class HostSystem(Protocol):
    """What :func:`simulate_system` reads of a host system (a
    :class:`canplug.CanSystem`): its configuration, its devices (for their
    device types) and its clock."""

    @property
    def spec(self) -> SystemSpec: ...

    @property
    def devices(self) -> Sequence[Device]: ...

    @property
    def clock(self) -> Clock: ...


def _types_of(system: HostSystem) -> dict[str, DeviceType]:
    return {d.device_type.name: d.device_type for d in system.devices}



def build_sim_devices(spec: SystemSpec, device_types: Mapping[str, DeviceType],
                      models: Mapping[str, Callable[..., Any] | str] | None = None
                      ) -> dict[str, list[tuple[SimDevice, SimSpec]]]:
    """Per bus (by name), the simulated side of every device of ``spec``,
    with its ``sim:`` section, built from the configuration and
    ``device_types`` alone, opening nothing. ``models`` adds simulator
    models (a registry's ``sim_models``) to canplug's own.

    Raises :class:`ConfigError`, located at the device (``devices[i]...``):
    an unknown device type, a device its type cannot build, a ``sim_model``
    that no plugin provides, or one that cannot serve the type.
    """
    known: dict[str, Callable[..., Any]] = {**SIM_MODELS}
    for name, given in (models or {}).items():  # a hook's own result: a factory, or its "module:name"
        known[name] = LazyFactory(given, name) if isinstance(given, str) else given
    per_bus: dict[str, list[tuple[SimDevice, SimSpec]]] = {b.name: [] for b in spec.bus_specs}
    cache: dict[object, object] = {}  # what devices of one type share while built
    buses = {b.name: b for b in spec.bus_specs}  # by name: not a scan per device
    for index, dev_spec in enumerate(spec.devices):
        where = f"devices[{index}]"
        device_type = device_types.get(dev_spec.type)
        if device_type is None:
            raise ConfigError(f"unknown device type {dev_spec.type!r}; expected one of "
                              f"{sorted(device_types)} (see `canplug plugins`)", key_path=f"{where}.type")
        bus_spec = buses[spec.bus_of(dev_spec)]
        try:
            device = build_device(dev_spec, device_type, bus=bus_spec, cache=cache)
        except DbcError as exc:
            raise DbcError(f"device type {dev_spec.type!r}: {exc}", key_path=f"{where}.type") from None
        except ConfigError as exc:
            path = where + (f".{exc.key_path}" if exc.key_path else "")
            raise type(exc)(exc.message, file=exc.file, line=exc.line, key_path=path) from None
        model = device_type.spec.sim_model
        factory: Callable[..., Any] | None = GenericSim if model is None else known.get(model)
        if factory is None:
            raise ConfigError(
                f"simulate: true, but device type {device_type.name!r} names simulator model "
                f"{model!r}, which no plugin provides; expected one of {sorted(known)}, or no "
                f"sim_model for the generic model", key_path=f"{where}.type")
        try:
            sim_device = factory(device, dev_spec.sim)
        except ConfigError as exc:
            raise exc.located(key_path=f"{where}.type") from None
        except PluginError as exc:  # a simulator model that cannot be imported: it says so
            raise ConfigError(str(exc), key_path=f"{where}.type") from None
        except BaseException as exc:  # a plugin's simulator: its bug is a bad device type
            if isinstance(exc, KeyboardInterrupt) and type(exc) is not KeyboardInterrupt:
                raise  # raised by a signal handler: a real interrupt, not the model's fault
            raise ConfigError(f"simulate: true, but simulator model {model or 'generic'!r} of "
                              f"device type {device_type.name!r} failed: {type(exc).__name__}: "
                              f"{exception_text(exc)}", key_path=f"{where}.type") from None
        per_bus[bus_spec.name].append((sim_device, dev_spec.sim))
    return per_bus


def sim_devices(system: HostSystem,
                models: Mapping[str, Callable[..., Any]] | None = None) -> dict[str, list[SimDevice]]:
    """Per bus, the simulated side of every device of ``system`` (built from
    its configuration and device types, see :func:`build_sim_devices`),
    opening nothing: what ``canplug check`` validates of ``simulate: true``."""
    built = build_sim_devices(system.spec, _types_of(system), models)
    return {bus: [device for device, _ in pairs] for bus, pairs in built.items()}


def build_simulation(spec: SystemSpec, device_types: Mapping[str, DeviceType], *, clock: Clock,
                     models: Mapping[str, Callable[..., Any]] | None = None,
                     transports: Mapping[str, can.BusABC] | None = None) -> Simulation:
    """A :class:`Simulation` answering for every device of ``spec``: one
    :class:`SimNetwork` per bus, on ``transports[bus name]`` (an open
    python-can bus the network then owns) or, by default, on the bus's
    virtual channel in this process. Open the host's buses after it, or at
    least before the host sends."""
    per_bus = build_sim_devices(spec, device_types, models)
    transports = transports or {}
    networks: list[SimNetwork] = []
    try:
        for bus in spec.bus_specs:
            pairs = per_bus[bus.name]
            networks.append(SimNetwork(bus.channel, [d for d, _ in pairs], clock,
                                       specs=[s for _, s in pairs], bus_spec=bus,
                                       transport=transports.get(bus.name)))
    except BaseException:
        for network in networks:
            network.close()
        raise
    return Simulation(networks)


def simulate_system(system: HostSystem, clock: Clock | None = None,
                    models: Mapping[str, Callable[..., Any]] | None = None) -> Simulation:
    """Build a :class:`Simulation` for ``system``'s configuration, from its
    device types (see :func:`build_simulation`), in this process, on each
    bus's virtual channel. Open it before the host sends."""
    return build_simulation(system.spec, _types_of(system),
                            clock=clock if clock is not None else system.clock, models=models)


def check_transport(spec: SystemSpec) -> None:
    """Raise :class:`ConfigError` (at the bus's ``interface``) unless every bus
    of ``spec`` is on a transport another process can reach: python-can's
    ``virtual`` bus lives in one process, so ``canplug sim`` cannot serve it."""
    for index, bus in enumerate(spec.bus_specs):
        if bus.interface == "virtual":
            where = f"buses[{index}].interface" if spec.buses else "bus.interface"
            raise ConfigError(
                "canplug sim serves another process: expected an interface it can reach "
                "(udp_multicast, socketcan, remote, ...), found 'virtual', which lives in one "
                "process (use simulate: true for that)", key_path=where)


def open_simulation(spec: SystemSpec, device_types: Mapping[str, DeviceType], *,
                    models: Mapping[str, Callable[..., Any]] | None = None,
                    clock: Clock | None = None) -> Simulation:
    """The simulated devices of ``spec`` on its own buses' transports (their
    interface, channel and options, as the host opens them), for a process of
    their own (``canplug sim``). Raises :class:`ConfigError` for an
    in-process transport (:func:`check_transport`), and
    :class:`~canplug.errors.TransportError` for a bus that does not open."""
    from canplug.bus_open import open_python_can_bus

    check_transport(spec)
    transports: dict[str, can.BusABC] = {}
    try:
        for bus in spec.bus_specs:
            transports[bus.name] = open_python_can_bus(
                interface=bus.interface, channel=bus.channel, bitrate=bus.bitrate,
                options=dict(bus.options), fd=bus.fd, data_bitrate=bus.data_bitrate)
        return build_simulation(spec, device_types, clock=clock or MonotonicClock(),
                                models=models, transports=transports)
    except BaseException:
        for transport in transports.values():
            transport.shutdown()
        raise
