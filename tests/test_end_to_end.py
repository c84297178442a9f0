"""The engine end to end: config -> system -> simulator -> loop, for a few
hundred cycles under a fake clock, and the joints track their trajectories."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from canplug import FakeClock, Registry
from canplug.app import build_app
from canplug.demo_controller import DemoController

from conftest import EXAMPLES


def _tracking_errors(tmp_path: Path, registry: Registry, cycles: int) -> dict[str, float]:
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8")
    config = tmp_path / "arm4.yaml"
    config.write_text(text.replace("channel: canplug-arm4", f"channel: e2e-{tmp_path.name}"),
                      encoding="utf-8")
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    assert app.sim is not None
    app.start()
    errors: dict[str, float] = {}
    try:
        app.loop.run(cycles=cycles)
        t = app.loop.last_cycle_s
        assert t is not None
        snapshot = app.snapshot()
        for joint, spec in app.controller.trajectories.items():
            # the newest feedback answers the last command, sent one period ago
            target, _ = DemoController.target(spec, t - app.loop.period_ns / 1e9)
            errors[joint] = abs(snapshot["joints"][joint]["position"] - target)
        for name, device in snapshot["devices"].items():
            assert device["health"] == "ok", name
            assert device["tx"] == cycles, name
            # every command answered, give or take the enable reply, the last reply still
            # on its way (arm4's firmware answers 150-250 µs late) and one drain that found
            # two replies of a device (the older counted as coalesced)
            assert cycles - 2 <= device["rx"] <= cycles + 1, (name, device["rx"])
            assert device["missed"] == 0, name
        assert snapshot["loop"]["cycles"] == cycles
        assert snapshot["loop"]["overruns"] == 0
        bus = snapshot["buses"]["arm"]
        assert bus["malformed"] == bus["unknown_id"] == bus["tx_errors"] == 0
        # measured load (every frame sent and received, over the run) beside the budget
        assert bus["load_percent_budget"] == pytest.approx(88.8)
        assert bus["load_percent_measured"] == pytest.approx(88.8, abs=1.0)
    finally:
        app.stop()
    return errors


def test_four_actuators_track_sine_trajectories(tmp_path: Path, registry: Registry) -> None:
    errors = _tracking_errors(tmp_path, registry, cycles=1500)
    assert set(errors) == {"j1", "j2", "j3", "j4"}
    for joint, error in errors.items():
        assert error < 0.05, f"{joint} off its trajectory by {error:.4f} rad"


def test_tracking_error_is_not_trivially_zero(tmp_path: Path, registry: Registry) -> None:
    # The simulated joints have inertia: the position moves, it is not copied
    # from the command. After 1.5 s joint 1 (0.25 Hz, 1 rad) is far from 0.
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8")
    config = tmp_path / "arm4.yaml"
    config.write_text(text.replace("channel: canplug-arm4", f"channel: e2e2-{tmp_path.name}"),
                      encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=1500)
        position = app.system.get_state("j1/position")
        assert math.isfinite(position)
        assert abs(position) > 0.5
        sim_position = app.sim.devices[0].physics.position  # type: ignore[union-attr]
        assert abs(sim_position - position) < 0.01
    finally:
        app.stop()
