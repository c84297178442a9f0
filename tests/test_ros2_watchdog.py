"""CanSystem.trip_watchdog / release_watchdog: the command watchdog applied on
purpose (the ROS 2 bridge's command publisher went away), held until released.
No DDS here: this is the engine's side of the contract."""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest

from canplug import CanSystem, FakeClock, Registry, ReturnType, load_config_text
from conftest import arm_yaml, drain

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
ZERO = bytes.fromhex("8000800000000800")  # every AK interface 0
POSITION_1 = bytes.fromhex("8A3D800000000800")  # position 1.0 rad, the rest at its defaults

Sent = list[tuple[int, bytes]]


def _sent(bus: can.BusABC) -> Sent:
    return [(m.arbitration_id, bytes(m.data)) for m in drain(bus) if m.arbitration_id != 0]


def _system(channel: str, clock: FakeClock, registry: Registry, tx: str = "") -> CanSystem:
    text = arm_yaml(channel, 2, extra=tx).replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    return system


@pytest.fixture
def system(channel: str, clock: FakeClock, registry: Registry) -> Iterator[CanSystem]:
    """Two AK actuators, no timeout watchdog, no simulator."""
    system = _system(channel, clock, registry)
    yield system
    system.shutdown()


def _command(system: CanSystem) -> None:
    system.set_command("j1/position", 1.0)
    system.set_command("j2/position", 1.0)


def test_trip_applies_at_once_without_a_timeout(system: CanSystem, listener_bus: can.BusABC) -> None:
    _command(system)
    system.write()
    drain(listener_bus)
    assert system.watchdog.enabled is False  # no tx.command_timeout_ms: only the trip applies it
    assert system.trip_watchdog("the command publisher went away") is True
    assert _sent(listener_bus) == [(1, ZERO), (1, EXIT), (2, ZERO), (2, EXIT)]
    assert system.watchdog_trips == 1 and system.watchdog_tripped and system.watchdog_held
    snapshot = system.snapshot()
    assert snapshot["watchdog"]["trips"] == 1 and snapshot["watchdog"]["tripped"] is True
    assert snapshot["buses"]["can0"]["watchdog_trips"] == 1


def test_held_writes_command_nothing_until_released(system: CanSystem,
                                                    listener_bus: can.BusABC) -> None:
    _command(system)
    system.write()
    system.trip_watchdog("gone")
    drain(listener_bus)
    for _ in range(5):
        assert system.write() is ReturnType.OK
    assert _sent(listener_bus) == []
    assert system.watchdog_held
    # a second trip while held sends nothing more and counts nothing
    assert system.trip_watchdog("gone again") is False
    assert _sent(listener_bus) == [] and system.watchdog_trips == 1
    system.release_watchdog()
    assert not system.watchdog_held
    assert system.write() is ReturnType.OK
    # each device re-enabled (on_recover = on_activate) before its own command
    assert _sent(listener_bus) == [(1, ENTER), (1, POSITION_1), (2, ENTER), (2, POSITION_1)]
    system.write()
    assert _sent(listener_bus) == [(1, POSITION_1), (2, POSITION_1)]
    assert not system.watchdog_tripped


def test_trip_is_quiet_when_inactive(channel: str, clock: FakeClock, registry: Registry,
                                     listener_bus: can.BusABC) -> None:
    system = _system(channel, clock, registry)
    try:
        system.deactivate()
        drain(listener_bus)
        assert system.trip_watchdog("gone") is False
        assert _sent(listener_bus) == [] and system.watchdog_trips == 0
    finally:
        system.shutdown()


def test_activation_ends_a_hold(channel: str, clock: FakeClock, registry: Registry,
                                listener_bus: can.BusABC) -> None:
    system = _system(channel, clock, registry)
    try:
        _command(system)
        system.trip_watchdog("gone")
        system.deactivate()
        system.activate()
        assert not system.watchdog_held
        drain(listener_bus)
        system.write()
        assert (1, POSITION_1) in _sent(listener_bus)
    finally:
        system.shutdown()


def test_a_timeout_trip_then_a_purposeful_one_holds(channel: str, clock: FakeClock,
                                                    registry: Registry,
                                                    listener_bus: can.BusABC) -> None:
    system = _system(channel, clock, registry, "tx: {command_timeout_ms: 50}\n")
    try:
        _command(system)
        system.write()
        clock.advance(0.051)
        assert system.check_watchdog() is True
        drain(listener_bus)
        # already fired by the timeout: no second round of frames, but it holds now
        assert system.trip_watchdog("gone") is False
        assert _sent(listener_bus) == []
        system.write()
        assert _sent(listener_bus) == [] and system.watchdog_trips == 1
        clock.advance(1.0)
        assert system.check_watchdog() is False  # held: the timeout does not fire it again
        system.release_watchdog()
        system.write()
        assert _sent(listener_bus) == [(1, ENTER), (1, POSITION_1), (2, ENTER), (2, POSITION_1)]
    finally:
        system.shutdown()
