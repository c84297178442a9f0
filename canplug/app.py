"""Assembly of what ``canplug run`` runs: config -> system (+ simulator) ->
demo controller -> control loop. Tests use it to run the same engine
in-process."""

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
from canplug.snapshot import AppSnapshot, QuerySnapshot
from canplug.config_model import LoopSpec, SystemSpec
from canplug.system import BusFactory, CanSystem

if TYPE_CHECKING:
    from canplug.sim import Simulation

__all__ = ["App", "build_app", "check_config", "check_loop_rate"]


@dataclass
class App:
    """A configured engine, ready to :meth:`start`."""

    spec: SystemSpec
    system: CanSystem
    controller: DemoController
    loop: ControlLoop
    sim: Simulation | None
    sim_threaded: bool
    budgets: list[BusBudget]
    queries: QueryScheduler
    realtime: RealtimeSettings
    warnings: list[str] = field(default_factory=list)
    """The whole-configuration checks' warnings (located lines), as ``check``
    prints them."""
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
        signal up to this point)."""
        self.realtime.apply_timer_slack()
        self.system.configure()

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
        """Deactivate (the exit frames), shut down, release the ``timing`` OS
        settings, close the simulator. The last two happen whatever the
        shutdown does, even if it raises (its exception then propagates). Safe
        to call twice: the second call does nothing."""
        if self._stopped:
            return
        self._stopped = True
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
        snapshot: AppSnapshot = {
            "loop": self.loop.stats(), **system,
            "timing": {"spin_threshold_us": _spin_us(self.system.clock),
                       "cycle_spin_threshold_us": _spin_us(getattr(self.loop.clock, "inner",
                                                                   self.loop.clock)),
                       "applied": realtime["applied"], "warnings": realtime["warnings"]}}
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


def check_config(path: str | Path, registry: Registry, *, rate_hz: float | None = None,
                 clock: Clock | None = None, bus_factory: BusFactory | None = None,
                 probe: bool = False, bus_override: BusOverride | None = None) -> LoadedSystem:
    """Every check ``canplug run`` makes before it opens a bus, as ``canplug
    check`` runs them: the configuration, the device types, the bus budget,
    and with ``simulate: true`` the simulated side of every device (built,
    not opened), errors located in the file. ``probe``: see
    :func:`canplug.config.load_system`; ``bus_override`` replaces a bus's
    transport (``--interface``, ...)."""
    def simulator(system: CanSystem) -> None:
        if system.spec.simulate:
            from canplug.sim import sim_devices  # a configuration on hardware never loads the simulator

            sim_devices(system, registry.sim_models)

    return load_system(path, registry.device_types, rate_hz=rate_hz, clock=clock,
                       bus_factory=bus_factory, checks=[simulator], probe=probe,
                       bus_override=bus_override)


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
) -> App:
    """Load the config at ``path`` and build everything without opening a bus.

    By default the simulator answers inline, in the loop's idle time: one
    thread polls, sends and simulates in turn, so no thread competes with the
    loop for the GIL, and a run under a :class:`FakeClock` is deterministic.
    ``sim_threaded=True`` answers from a background thread instead.
    ``probe=True`` builds a probe (a tune step): see :func:`check_config`.
    ``bus_override`` replaces a bus's transport (``--interface``, ...).
    """
    if rate_hz is not None:
        try:
            check_loop_rate(rate_hz)
        except ValueError as exc:
            raise ConfigError(f"--rate: {exc}") from None
    loaded = check_config(path, registry, rate_hz=rate_hz, clock=clock, bus_factory=bus_factory,
                          probe=probe, bus_override=bus_override)
    spec, system, budgets = loaded.spec, loaded.system, loaded.budgets
    rate = rate_hz if rate_hz is not None else spec.loop.rate_hz
    sim: Simulation | None = None
    if spec.simulate:
        from canplug.sim import simulate_system

        sim = simulate_system(system, models=registry.sim_models)
    controller = DemoController(system, spec.controller)
    loop = ControlLoop(system, rate, controller)
    app = App(spec, system, controller, loop, sim, sim_threaded, budgets, QueryScheduler(system),
              RealtimeSettings(spec.timing), list(loaded.warnings))
    if app.queries.active or (sim is not None and not sim_threaded):
        loop.idle = app.idle
    if sim is not None and not sim_threaded and sim.timed:
        # replies leave after their firmware's parse and latency: the loop's
        # waits pump the simulation at its event times, on this one thread
        from canplug.sim import PumpingClock

        loop.clock = PumpingClock(loop.clock, sim)
    return app
