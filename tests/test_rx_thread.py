"""RX mode ``thread``: a receive thread per bus fills the cache under the bus
lock; read() only takes the snapshot. Real clocks, no timing assertions: the
tests wait (with a generous bound) for things to have happened."""

from __future__ import annotations

import time

import can
import pytest

from canplug import CanBus, CanSystem, ControlLoop, MonotonicClock, Registry, ReturnType, load_config_text
from canplug.fault_injection import FaultSchedule, FaultyBus
from canplug.sim import simulate_system

from conftest import arm_yaml


def _wait_for(condition: object, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return True
        time.sleep(0.001)
    return False


def test_receive_thread_dispatches_every_frame(channel: str) -> None:
    raw = can.Bus(interface="virtual", channel=channel)
    sender = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(raw, name="b", clock=MonotonicClock())
    seen: list[int] = []
    bus.add_observer(0x10, False, lambda msg, now: seen.append(msg.data[0]) is None)
    bus.start_rx_thread()
    try:
        for i in range(100):
            sender.send(can.Message(arbitration_id=0x10 if i % 2 else 0x11, is_extended_id=False,
                                    data=bytes([i])))
        assert _wait_for(lambda: bus.counters.rx == 100)
        with bus.lock:
            assert seen == list(range(1, 100, 2))
            assert (bus.counters.decoded, bus.counters.unknown_id) == (50, 50)
        assert bus.poll_rx(10, 1_000_000) == 0  # nothing left for polling to find
    finally:
        bus.close()
        sender.shutdown()
    assert not bus.rx_threaded


def test_system_in_rx_thread_mode_runs_the_loop(registry: Registry, channel: str) -> None:
    text = arm_yaml(channel, 4, rate_hz=500).replace(
        "simulate: true\n",
        "simulate: true\nrx: {mode: thread}\n")
    text = text.replace("joint: j", "policy: {stale_timeout_ms: 200, lost_timeout_ms: 2000}, joint: j")
    system = CanSystem(load_config_text(text), registry.device_types)
    sim = simulate_system(system)
    system.configure()
    assert all(bus.rx_threaded for bus in system.buses.values())
    sim.start()
    system.activate()
    for i in range(1, 5):
        system.set_command(f"j{i}/position", 0.1 * i)
        system.set_command(f"j{i}/kp", 20.0)
        system.set_command(f"j{i}/kd", 1.0)
    loop = ControlLoop(system, 500)
    try:
        loop.run(cycles=300)
        assert _wait_for(lambda: system.read() is not None and all(
            d["health"] == "ok" for d in system.snapshot()["devices"].values()))
        snapshot = system.snapshot()
        assert all(d["rx"] > 100 for d in snapshot["devices"].values())
        bus = snapshot["buses"]["can0"]
        assert bus["rx"] == bus["decoded"] + bus["unknown_id"] + bus["malformed"]
        # the joints followed their commands through the threaded path
        for i in range(1, 5):
            assert abs(system.get_state(f"j{i}/position") - 0.1 * i) < 0.05
    finally:
        system.shutdown()
        sim.close()


def test_thread_mode_sets_and_restores_the_switch_interval(registry: Registry, channel: str) -> None:
    import sys

    before = sys.getswitchinterval()
    text = arm_yaml(channel, 1).replace("simulate: true\n", "rx: {mode: thread, switch_interval_us: 250}\n")
    system = CanSystem(load_config_text(text), registry.device_types)
    system.configure()
    try:
        assert sys.getswitchinterval() == 0.00025
    finally:
        system.shutdown()
    assert sys.getswitchinterval() == before


# ---- no receive thread dies silently ---------------------------------------------

def _thread_yaml(channel: str, options: str = "") -> str:
    text = arm_yaml(channel, 2).replace("simulate: true\n", "rx: {mode: thread}\n")
    if options:
        text = text.replace("bitrate: 1000000}", f"bitrate: 1000000, options: {options}}}")
    return text


def test_a_driver_error_of_any_type_does_not_kill_the_receive_thread(channel: str,
                                                                     registry: Registry) -> None:
    # a can_filters entry without can_mask makes python-can's filter raise KeyError for
    # every frame: the thread used to die of it with a traceback, the bus still "healthy"
    # (canplug check refuses such a filter: the driver is given it behind the check's back)
    system = CanSystem(load_config_text(_thread_yaml(channel)), registry.device_types,
                       bus_factory=lambda spec: can.Bus(interface="virtual", channel=spec.channel,
                                                        can_filters=[{"can_id": 0}]))
    sender = can.Bus(interface="virtual", channel=channel)
    system.configure()
    bus = system.buses["can0"]
    try:
        sender.send(can.Message(arbitration_id=0, is_extended_id=False, data=bytes(8)))
        assert _wait_for(lambda: bus.counters.rx_errors >= 1)
        assert bus.last_error == "receive failed: KeyError: 'can_mask'"
        assert not bus.rx_healthy
        assert system.read() is ReturnType.ERROR
        snapshot = system.snapshot()["buses"]["can0"]
        assert snapshot["healthy"] is False and snapshot["last_error"] == bus.last_error
        assert bus.rx_thread_error is None  # it counted the fault and went on
    finally:
        system.shutdown()
        sender.shutdown()


def test_a_receive_thread_that_ends_anyway_is_reported(channel: str, registry: Registry) -> None:
    schedule = FaultSchedule(MonotonicClock())
    system = CanSystem(load_config_text(_thread_yaml(channel)), registry.device_types,
                       bus_factory=lambda spec: FaultyBus(
                           can.Bus(interface="virtual", channel=channel), schedule))
    system.configure()
    bus = system.buses["can0"]
    try:
        assert system.read() is ReturnType.OK
        schedule.raises["recv"] = [SystemExit(3)]  # what no round of the thread catches
        assert _wait_for(lambda: bus.rx_thread_error is not None)
        assert bus.rx_thread_error == "receive thread ended: SystemExit: 3"
        assert bus.events[-1].kind == "rx_thread_died"
        assert not bus.rx_healthy and not bus.healthy
        assert system.read() is ReturnType.ERROR
        snapshot = system.snapshot()["buses"]["can0"]
        assert snapshot["healthy"] is False
        assert snapshot["last_error"] == "receive thread ended: SystemExit: 3"
    finally:
        system.shutdown()


def test_a_round_that_raises_is_counted_and_the_thread_goes_on(channel: str,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    raw = can.Bus(interface="virtual", channel=channel)
    sender = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(raw, name="b", clock=MonotonicClock())
    bus.add_observer(0x10, False, lambda msg, now: True)
    real = bus.maintain
    faults = [RuntimeError("clock went away")]

    def maintain() -> None:
        if faults:
            raise faults.pop()
        real()

    monkeypatch.setattr(bus, "maintain", maintain)
    bus.start_rx_thread()
    try:
        assert _wait_for(lambda: bus.counters.rx_thread_errors == 1)
        assert bus.events[0].kind == "rx_thread_error"
        assert bus.events[0].detail == "receive thread: RuntimeError: clock went away"
        sender.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\x01"))
        assert _wait_for(lambda: bus.counters.decoded == 1)  # still receiving
        assert bus.rx_thread_error is None and bus.rx_healthy
    finally:
        bus.close()
        sender.shutdown()


def test_the_receive_thread_drains_past_filtered_frames(channel: str) -> None:
    raw = can.Bus(interface="virtual", channel=channel,
                  can_filters=[{"can_id": 0x10, "can_mask": 0x7FF, "extended": False}])
    sender = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(raw, name="b", clock=MonotonicClock())
    seen: list[int] = []
    bus.add_observer(0x10, False, lambda msg, now: seen.append(msg.data[0]) is None)
    bus.start_rx_thread()
    try:
        for i in range(200):
            sender.send(can.Message(arbitration_id=0x10 if i % 4 == 0 else 0x20 + i % 4,
                                    is_extended_id=False, data=bytes([i])))
        assert _wait_for(lambda: bus.counters.rx + bus.counters.filtered == 200)
        with bus.lock:
            assert seen == list(range(0, 200, 4))
            assert (bus.counters.rx, bus.counters.filtered) == (50, 150)
    finally:
        bus.close()
        sender.shutdown()
