"""Assembly of what ``canplug run`` runs: config -> system (+ simulator) ->
demo controller -> control loop. Tests use it to run the same engine
in-process."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from canplug.clock import Clock
from canplug.config import load_config, validate_system
from canplug.demo import DemoController
from canplug.loop import ControlLoop
from canplug.plugins import Registry
from canplug.sim import SimNetwork, simulate_system
from canplug.sysspec import SystemSpec
from canplug.system import BusFactory, CanSystem

__all__ = ["App", "build_app"]


@dataclass
class App:
    """A configured engine, ready to :meth:`start`."""

    spec: SystemSpec
    system: CanSystem
    controller: DemoController
    loop: ControlLoop
    sim: SimNetwork | None
    sim_threaded: bool
    _stopped: bool = False

    def start(self) -> None:
        """Configure and activate the system (starting the simulator first)."""
        self.system.configure()
        if self.sim is not None and self.sim_threaded:
            self.sim.start()
        self.system.activate()
        if self.sim is not None and not self.sim_threaded:
            self.sim.pump()

    def stop(self) -> None:
        """Deactivate, shut down, close the simulator. Safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self.system.shutdown()
        finally:
            if self.sim is not None:
                self.sim.close()

    def snapshot(self) -> dict[str, Any]:
        """Loop statistics plus the system snapshot, JSON-ready."""
        return {"loop": self.loop.stats(), **self.system.snapshot()}


def build_app(
    path: str | Path,
    registry: Registry,
    *,
    rate_hz: float | None = None,
    clock: Clock | None = None,
    bus_factory: BusFactory | None = None,
    sim_threaded: bool = False,
) -> App:
    """Load the config at ``path`` and build everything without opening a bus.

    By default the simulator answers inline, in the loop's idle time: one
    thread polls, sends and simulates in turn, so no thread competes with the
    loop for the GIL, and a run under a :class:`FakeClock` is deterministic.
    ``sim_threaded=True`` answers from a background thread instead.
    """
    spec = load_config(path)
    system = validate_system(spec, registry.device_types, file=str(path),
                             text=Path(path).read_text(encoding="utf-8"),
                             clock=clock, bus_factory=bus_factory)
    sim = simulate_system(system) if spec.simulate else None
    controller = DemoController(system, spec.controller)
    idle = sim.pump if sim is not None and not sim_threaded else None
    loop = ControlLoop(system, rate_hz if rate_hz is not None else spec.loop.rate_hz,
                       controller, idle=idle)
    return App(spec, system, controller, loop, sim, sim_threaded)
