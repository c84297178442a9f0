"""Assembly of what ``canplug run`` runs: config -> system (+ simulator) ->
demo controller, or the ROS 2 bridge -> control loop. Tests use it to run
the same engine in-process."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, cast

from pydantic import ValidationError

from canplug.clock import Clock, MonotonicClock
from canplug.errors import ConfigError
from canplug.budget import BusBudget
from canplug.config import BusOverride, LoadedSystem, load_system
from canplug.demo_controller import DemoController
from canplug.loop import ControlLoop, period_ns
from canplug.plugins import Registry
from canplug.query_scheduler import QueryScheduler
from canplug.realtime import RealtimeSettings
from canplug.snapshot import AppSnapshot, QuerySnapshot, TimingSnapshot
from canplug.config_model import LoopSpec, SystemSpec
from canplug.ros2_spec import Ros2Config
from canplug.system import BusFactory, CanSystem

if TYPE_CHECKING:
    from canplug.ros2 import Ros2Bridge
    from canplug.sim import Simulation

__all__ = ["App", "build_app", "check_config", "check_loop_rate", "ros2_section"]


@dataclass
class App:
    """A configured engine, ready to :meth:`start`.

    With ROS 2 on, ``bridge`` is the loop's controller (``controller``, the
    demo controller, is then ``None``): :meth:`open` starts it, :meth:`stop`
    closes it before the system's shutdown."""

    spec: SystemSpec
    system: CanSystem
    controller: DemoController | None
    loop: ControlLoop
    sim: Simulation | None
    sim_threaded: bool
    budgets: list[BusBudget]
    queries: QueryScheduler
    realtime: RealtimeSettings
    warnings: list[str] = field(default_factory=list)
    """The whole-configuration checks' warnings (located lines), as ``check``
    prints them."""
    bridge: Ros2Bridge | None = None
    other_joints: tuple[str, ...] = ()
    """With a bus selected (``--bus``): the joints of the configuration's other buses."""
    _stopped: bool = False

    def start(self) -> list[str]:
        """:meth:`open`, then :meth:`activate`; returns the warnings for settings
        the OS refused."""
        self.open()
        return self.activate()

    def open(self) -> None:
        """Apply the timer slack (first: the threads started later inherit it)
        and configure the system: the buses open, nothing is sent yet. Until
        :meth:`activate`, no device has been enabled, so a command may abandon
        the run here with no frame to send (``canplug run`` ends at once on a
        signal up to this point). With ROS 2 on, the bridge starts here (DDS
        opens: :class:`~canplug.ros2.Ros2Error` if it cannot)."""
        self.realtime.apply_timer_slack()
        self.system.configure()
        if self.bridge is not None:
            self.bridge.start()

    def activate(self) -> list[str]:
        """Start a threaded simulator, activate the system (the enable frames go
        out), make every query due, then apply the ``timing`` OS settings to the
        calling thread, the one that will run the loop (canplug's background
        threads, started before, inherit only the timer slack). Returns the
        warnings for settings the OS refused. From here on, only :meth:`stop`
        leaves the devices safe."""
        if self.sim is not None and self.sim_threaded:
            self.sim.start()
        self.system.activate()
        self.queries.start()
        if self.sim is not None and not self.sim_threaded:
            self.sim.pump()
        return self.realtime.apply()

    def idle(self) -> None:
        """The loop's idle work: queries first, then the inline simulator."""
        self.queries.service()
        if self.sim is not None and not self.sim_threaded:
            self.sim.pump()

    def stop(self) -> None:
        """Close the ROS 2 bridge (no DDS callback can then apply the
        watchdog during the shutdown), deactivate (the exit frames), shut
        down, release the ``timing`` OS settings, close the simulator. What
        follows the bridge happens whatever it does, and the last two
        whatever the shutdown does, even if it raises (its exception then
        propagates). Safe to call twice: the second call does nothing."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self.bridge is not None:
                self.bridge.close()
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        try:
            self.system.shutdown()
        finally:
            try:
                self.realtime.release()
            finally:
                if self.sim is not None:
                    self.sim.close()

    def snapshot(self) -> AppSnapshot:
        """The system snapshot plus the loop statistics, the timing settings,
        each device's queries and each bus's load measured and budgeted:
        typed (:class:`~canplug.snapshot.AppSnapshot`, every field in
        ``docs/snapshot.md``) and JSON-ready (:func:`~canplug.snapshot.to_json`)."""
        system = self.system.snapshot()
        realtime = self.realtime.as_dict()
        timing: TimingSnapshot = {
            "spin_threshold_us": _spin_us(self.system.clock),
            "cycle_spin_threshold_us": _spin_us(getattr(self.loop.clock, "inner", self.loop.clock)),
            "applied": realtime["applied"], "warnings": realtime["warnings"]}
        # (a literal with **system cannot hold the optional ros2 key for mypy: cast, then set)
        snapshot = cast(AppSnapshot, {"loop": self.loop.stats(), **system, "timing": timing})
        if self.bridge is not None:
            snapshot["ros2"] = self.bridge.snapshot()
        devices = snapshot["devices"]
        for name, queries in self.queries.snapshot().items():
            devices[name]["queries"] = cast(dict[str, QuerySnapshot], queries)
        elapsed = self.loop.last_cycle_s
        buses = snapshot["buses"]
        # the budgets do not change: their loads are summed over the flows once
        loads: list[tuple[str, int, float]] | None = getattr(self, "_budget_loads", None)
        if loads is None:
            loads = [(b.bus, b.bitrate, b.load_percent_nominal) for b in self.budgets]
            self._budget_loads = loads
        for name, bitrate, load in loads:
            bus = buses.get(name)
            if bus is not None:
                bus["load_percent_measured"] = (100.0 * bus["wire_bits"] / elapsed / bitrate
                                                if elapsed else None)
                bus["load_percent_budget"] = load
        return snapshot


def _spin_us(clock: Clock) -> float | None:
    """A real clock's current spin threshold, in µs."""
    return clock.spin.value_ns / 1e3 if isinstance(clock, MonotonicClock) else None


def _bridge(system: CanSystem, config: Ros2Config, other_joints: tuple[str, ...]) -> Ros2Bridge:
    """The ROS 2 bridge of ``system`` (built, DDS not opened); without the
    ``ros2`` extra a :class:`ConfigError` naming it."""
    from canplug.ros2.errors import Ros2Error, require_dds

    try:
        require_dds()
    except Ros2Error as exc:  # bad input, as a missing extra is for --metrics-port: exit 2
        raise ConfigError(str(exc)) from None
    from canplug.ros2.bridge import Ros2Bridge

    return Ros2Bridge(system, config, other_joints=other_joints)


def check_loop_rate(rate_hz: float) -> None:
    """Raise :class:`ValueError` (``expected ..., found ...``) unless ``rate_hz``
    is a rate ``loop.rate_hz`` accepts (the schema's bounds) and the loop can
    time: a rate that overrides the configuration's (``--rate``) is held to
    the same bounds."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"expected a finite loop rate > 0 Hz, found {rate_hz!r}")
    try:
        LoopSpec(rate_hz=rate_hz)
    except ValidationError as exc:
        message = str(exc.errors()[0]["msg"])
        raise ValueError(message.removeprefix("Value error, ") + ("" if "found" in message
                                                                  else f", found {rate_hz!r}")) from None
    period_ns(rate_hz)


def ros2_section(spec: SystemSpec, ros2: bool | None = None,
                 bus: str | None = None) -> Ros2Config | None:
    """The ``ros2`` section a run uses, or ``None`` with ROS 2 off: on with
    the section, or when ``ros2`` (``--ros2``) says so (the defaults then
    stand in for a missing section); ``ros2=False`` (``--no-ros2``) turns it
    off. With ``bus`` (``--bus``), the section of that bus's process
    (:meth:`~canplug.ros2_spec.Ros2Config.for_bus`: its own node name)."""
    if not (ros2 if ros2 is not None else spec.ros2 is not None):
        return None
    config = spec.ros2 if spec.ros2 is not None else Ros2Config()
    return config if bus is None else config.for_bus(bus)


def check_config(path: str | Path, registry: Registry, *, rate_hz: float | None = None,
                 clock: Clock | None = None, bus_factory: BusFactory | None = None,
                 probe: bool = False, bus_override: BusOverride | None = None,
                 ros2: bool | None = None, bus: str | None = None) -> LoadedSystem:
    """Every check ``canplug run`` makes before it opens a bus, as ``canplug
    check`` runs them: the configuration, the device types, the bus budget,
    with ``simulate: true`` the simulated side of every device (built, not
    opened), and with ROS 2 on (see :func:`ros2_section`) the ``ros2``
    section against the devices (:func:`canplug.ros2.build_plan`: no DDS
    opened, none needed), errors located in the file. ``probe``: see
    :func:`canplug.config.load_system`; ``bus_override`` replaces a bus's
    transport (``--interface``, ...); ``bus``: the whole file is checked,
    then that bus alone is built (``--bus``)."""
    def simulator(system: CanSystem) -> None:
        if system.spec.simulate:
            from canplug.sim import sim_devices  # a configuration on hardware never loads the simulator

            sim_devices(system, registry.sim_models)

    def ros2_plan(system: CanSystem) -> None:
        config = ros2_section(system.spec, ros2)
        if config is None:
            return
        from canplug.ros2.plan import build_plan  # no DDS: the section against the devices

        try:
            build_plan(system, config)
        except ConfigError as exc:
            if system.spec.ros2 is not None:
                raise  # located in the file's section
            raise ConfigError(f"{exc.message} (--ros2, and the file has no ros2: section: add "
                              f"one)", file=str(path), key_path=exc.key_path) from None

    return load_system(path, registry.device_types, rate_hz=rate_hz, clock=clock,
                       bus_factory=bus_factory, checks=[simulator, ros2_plan], probe=probe,
                       bus_override=bus_override, bus=bus)


def build_app(
    path: str | Path,
    registry: Registry,
    *,
    rate_hz: float | None = None,
    clock: Clock | None = None,
    bus_factory: BusFactory | None = None,
    sim_threaded: bool = False,
    probe: bool = False,
    bus_override: BusOverride | None = None,
    ros2: bool | None = None,
    bus: str | None = None,
) -> App:
    """Load the config at ``path`` and build everything without opening a bus.

    By default the simulator answers inline, in the loop's idle time: one
    thread polls, sends and simulates in turn, so no thread competes with the
    loop for the GIL, and a run under a :class:`FakeClock` is deterministic.
    ``sim_threaded=True`` answers from a background thread instead.
    ``probe=True`` builds a probe (a tune step): see :func:`check_config`.
    ``bus_override`` replaces a bus's transport (``--interface``, ...).

    ROS 2 (:func:`ros2_section`: the config's ``ros2`` section, or ``ros2``
    forcing it on or off): the bridge replaces the demo controller; without
    the ``ros2`` extra, a :class:`ConfigError` naming it (nothing opened).
    ``bus``: only that bus of the configuration, its devices and their
    joints (``--bus``); the others' joints are the bridge's
    ``other_joints``.
    """
    if rate_hz is not None:
        try:
            check_loop_rate(rate_hz)
        except ValueError as exc:
            raise ConfigError(f"--rate: {exc}") from None
    loaded = check_config(path, registry, rate_hz=rate_hz, clock=clock, bus_factory=bus_factory,
                          probe=probe, bus_override=bus_override, ros2=ros2, bus=bus)
    spec, system, budgets = loaded.spec, loaded.system, loaded.budgets
    rate = rate_hz if rate_hz is not None else spec.loop.rate_hz
    ros2_config = ros2_section(spec, ros2, bus)
    bridge: Ros2Bridge | None = None
    if ros2_config is not None:
        bridge = _bridge(system, ros2_config, loaded.other_joints)
    sim: Simulation | None = None
    if spec.simulate:
        from canplug.sim import simulate_system

        sim = simulate_system(system, models=registry.sim_models)
    controller = DemoController(system, spec.controller) if bridge is None else None
    loop = ControlLoop(system, rate, controller if bridge is None else bridge)
    app = App(spec, system, controller, loop, sim, sim_threaded, budgets, QueryScheduler(system),
              RealtimeSettings(spec.timing), list(loaded.warnings), bridge, loaded.other_joints)
    if app.queries.active or (sim is not None and not sim_threaded):
        loop.idle = app.idle
    if sim is not None and not sim_threaded and sim.timed:
        # replies leave after their firmware's parse and latency: the loop's
        # waits pump the simulation at its event times, on this one thread
        from canplug.sim import PumpingClock

        loop.clock = PumpingClock(loop.clock, sim)
    return app
