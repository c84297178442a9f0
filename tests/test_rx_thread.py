"""RX mode ``thread``: a receive thread per bus fills the cache under the bus
lock; read() only takes the snapshot. Real clocks, no timing assertions: the
tests wait (with a generous bound) for things to have happened."""

from __future__ import annotations

import time

import can

from canplug import CanBus, CanSystem, ControlLoop, MonotonicClock, Registry, load_config_text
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
