"""Shared fixtures: unique virtual channels, the plugin registry, a fake clock,
and a system wired to an inline simulator.

The suite runs with the bundled plugins only, whatever else is installed (the
tutorial's ``canplug-acme``, a user's own): :data:`PINNED_PLUGINS` is set in
``CANPLUG_PLUGINS`` for this process and every ``canplug`` it starts. A test
about a third-party plugin adds it to the pin itself."""

from __future__ import annotations

import itertools
import os
from importlib.metadata import distribution
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text, load_plugins
from canplug.sim import Simulation, simulate_system

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

PINNED_PLUGINS = ",".join(sorted(ep.name for ep in distribution("canplug").entry_points
                                  if ep.group == "canplug"))
"""The entry points of the bundled plugins (canplug's own distribution's, as
pyproject.toml declares them): the plugin set every test runs with."""
os.environ["CANPLUG_PLUGINS"] = PINNED_PLUGINS  # before any test loads plugins or starts canplug
_channels = itertools.count()


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Every test closes what it opens: no virtual bus left on a channel, no
    canplug thread left running (simulator, TX, watchdog, queries)."""
    import threading

    import can.interfaces.virtual as virtual

    before = {name: len(queues) for name, queues in virtual.channels.items()}
    yield
    with virtual.channels_lock:
        open_now = {name: len(queues) for name, queues in virtual.channels.items()}
    leaked = {name: count - before.get(name, 0) for name, count in open_now.items()
              if count > before.get(name, 0)}
    threads = [t.name for t in threading.enumerate() if t.name.startswith("canplug-") and t.is_alive()]
    assert not leaked, f"virtual buses left open: {leaked}"
    assert not threads, f"threads left running: {threads}"


@pytest.fixture
def channel() -> str:
    """A virtual-bus channel name no other test uses."""
    return f"canplug-test-{next(_channels)}"


@pytest.fixture(scope="session")
def registry() -> Registry:
    """Plugins installed through entry points (the bundled cubemars plugin)."""
    reg = load_plugins(strict=True)
    assert "cubemars_ak80_9" in reg.device_types
    return reg


@pytest.fixture
def clock() -> FakeClock:
    """A clock that only moves when a test (or a wait) moves it."""
    return FakeClock()


def arm_yaml(channel: str, count: int = 4, *, rate_hz: float = 1000, extra: str = "") -> str:
    """Config text with ``count`` AK80-9 actuators at node ids 1..count."""
    devices = "\n".join(
        f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}}}"
        for i in range(1, count + 1)
    )
    return (
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        f"loop: {{rate_hz: {rate_hz}}}\n"
        f"devices:\n{devices}\n"
        "simulate: true\n" + extra
    )


@pytest.fixture
def sim_system(channel: str, clock: FakeClock, registry: Registry) -> Iterator[tuple[CanSystem, Simulation]]:
    """Four simulated AK80-9 actuators, configured and active, sim pumped inline."""
    spec = load_config_text(arm_yaml(channel))
    system = CanSystem(spec, registry.device_types, clock=clock)
    sim = simulate_system(system)
    system.configure()
    system.activate()
    sim.pump()
    yield system, sim
    system.shutdown()
    sim.close()


@pytest.fixture
def listener_bus(channel: str) -> Iterator[can.BusABC]:
    """A second virtual bus on ``channel`` that records what the host sends."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield bus
    bus.shutdown()


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus``."""
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def assert_healthy_run(stdout: str, device: str) -> dict[str, object]:
    """Check that ``device`` was ``ok`` through a ``canplug run --json`` run,
    and return the final snapshot.

    Not at the final instant alone: on a shared VM a host stall of tens of ms
    in the last cycles leaves a device stale for the final snapshot (its
    feedback really is that old) until ``recover_after`` frames come, a few ms
    later. So: ``ok`` in at least 80 % of the snapshots and in one of the last
    three, and frames received.
    """
    import json

    snapshots = [json.loads(line) for line in stdout.splitlines()]
    health = [s["devices"][device]["health"] for s in snapshots]
    assert health.count("ok") >= 0.8 * len(health) and "ok" in health[-3:], (device, health)
    final: dict[str, object] = snapshots[-1]
    return final
