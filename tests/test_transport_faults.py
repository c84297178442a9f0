"""Transport faults under the engine: transient send errors, a bus that goes
away and comes back, receive errors; read()/write() report, never raise."""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest

from canplug import CanBus, CanSystem, FakeClock, Registry, ReturnType, load_config_text
from canplug.bus_errors import is_fatal, is_transient
from canplug.fault_injection import FaultSchedule, FaultyBus
from canplug.sim import Simulation, simulate_system

from conftest import arm_yaml, drain


@pytest.fixture
def faulty_system(channel: str, clock: FakeClock, registry: Registry
                  ) -> Iterator[tuple[CanSystem, Simulation, FaultSchedule]]:
    """Two simulated actuators behind a fault-injecting bus (hand-driven schedule)."""
    text = arm_yaml(channel, 2).replace("bitrate: 1000000}", "bitrate: 1000000, reopen_backoff_s: [0.1, 0.8]}")
    schedule = FaultSchedule(clock)

    def factory(spec: object) -> can.BusABC:
        return FaultyBus(can.Bus(interface="virtual", channel=channel), schedule)

    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       bus_factory=factory, watchdog_thread=False)
    sim = simulate_system(system)
    system.configure()
    system.activate()
    for joint in ("j1", "j2"):
        system.set_command(f"{joint}/position", 0.0)
    yield system, sim, schedule
    system.shutdown()
    sim.close()


def _cycle(system: CanSystem, sim: Simulation, clock: FakeClock) -> tuple[ReturnType, ReturnType]:
    clock.advance(0.001)
    read = system.read()
    write = system.write()
    sim.pump()
    return read, write


def test_error_classification() -> None:
    import errno

    assert is_transient(can.CanOperationError("Transmit buffer full"))
    assert is_transient(can.CanOperationError("x", error_code=errno.ENOBUFS))
    assert is_transient(can.CanTimeoutError("send timed out"))
    assert not is_transient(can.CanOperationError("Cannot operate on a closed bus"))
    assert is_fatal(can.CanOperationError("Cannot operate on a closed bus"))
    assert is_fatal(OSError(errno.ENETDOWN, "Network is down"))
    assert not is_fatal(can.CanOperationError("Transmit buffer full"))


def test_transient_send_errors_are_retried_within_the_frame_deadline(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock
) -> None:
    system, sim, schedule = faulty_system
    _cycle(system, sim, clock)
    schedule.send_errors = 3  # fewer than fit in the 1 ms frame timeout at 50 µs a retry
    read, write = _cycle(system, sim, clock)
    assert (read, write) == (ReturnType.OK, ReturnType.OK)
    counters = system.buses["can0"].counters
    assert counters.tx_retries == 3 and counters.tx_errors == 0
    assert schedule.injected["send_error"] == 3


def test_persistent_send_errors_fail_the_frame_and_write(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock
) -> None:
    system, sim, schedule = faulty_system
    _cycle(system, sim, clock)
    schedule.send_errors = 10_000
    read, write = _cycle(system, sim, clock)
    assert write is ReturnType.ERROR  # reported, not raised
    counters = system.buses["can0"].counters
    assert counters.tx_errors >= 1
    # retried every 50 µs for the frame's 1 ms: about 20 attempts per frame
    assert 19 <= counters.tx_retries / counters.tx_errors <= 21
    assert system.buses["can0"].up  # a full queue is not a lost bus
    schedule.send_errors = 0
    for _ in range(5):
        read, write = _cycle(system, sim, clock)
    assert (read, write) == (ReturnType.OK, ReturnType.OK)


def test_bus_gone_goes_stale_reopens_with_backoff_and_recovers(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock
) -> None:
    system, sim, schedule = faulty_system
    bus = system.buses["can0"]
    for _ in range(10):
        assert _cycle(system, sim, clock) == (ReturnType.OK, ReturnType.OK)
    assert {d["health"] for d in system.snapshot()["devices"].values()} == {"ok"}
    schedule.down_now = True  # the adapter is unplugged
    results = [_cycle(system, sim, clock) for _ in range(600)]  # 0.6 s
    assert not bus.up
    assert all(r is ReturnType.ERROR for r, _ in results[1:])
    assert {d["health"] for d in system.snapshot()["devices"].values()} == {"lost"}
    kinds = [e.kind for e in bus.events]
    assert kinds[0] == "bus_down"
    # reopen attempts at +0.1, +0.3 (0.2 later), +0.7 would be next: backoff doubles
    failures = [e for e in bus.events if e.kind == "reopen_failed"]
    assert len(failures) == bus.counters.reopen_failures == 2
    gaps = [b.t_ns - a.t_ns for a, b in zip(failures, failures[1:], strict=False)]
    assert gaps == [pytest.approx(200_000_000, abs=2_000_000)]
    schedule.down_now = False  # plugged back in
    results = [_cycle(system, sim, clock) for _ in range(900)]
    assert bus.up and bus.counters.reopens == 1
    assert kinds.count("bus_up") == 0 and [e.kind for e in bus.events][-1] == "bus_up"
    assert results[-1] == (ReturnType.OK, ReturnType.OK)
    snapshot = system.snapshot()
    assert {d["health"] for d in snapshot["devices"].values()} == {"ok"}
    assert snapshot["buses"]["can0"]["up"] is True
    assert [e["kind"] for e in snapshot["buses"]["can0"]["events"]][0] == "bus_down"
    assert all(d["recoveries"] == 1 for d in snapshot["devices"].values())


def test_receive_errors_are_counted_and_three_in_a_row_lose_the_bus(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock
) -> None:
    system, sim, schedule = faulty_system
    bus = system.buses["can0"]
    _cycle(system, sim, clock)
    schedule.recv_errors = 1
    assert _cycle(system, sim, clock)[0] is ReturnType.ERROR
    assert bus.up and bus.counters.rx_errors == 1
    assert _cycle(system, sim, clock)[0] is ReturnType.OK  # one error is not a lost bus
    schedule.recv_errors = 3
    for _ in range(3):
        _cycle(system, sim, clock)
    assert not bus.up
    assert bus.events[-1].kind == "bus_down"


class _StatefulBus(can.BusABC):
    """A virtual bus whose driver-reported state the test sets."""

    def __init__(self, channel: str) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel)
        self._bus_state = can.BusState.ACTIVE
        super().__init__(channel=channel)

    @property
    def state(self) -> can.BusState:
        return self._bus_state

    @state.setter
    def state(self, value: can.BusState) -> None:
        self._bus_state = value

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def test_error_frames_and_bus_state_changes_are_events(channel: str, clock: FakeClock) -> None:
    raw = _StatefulBus(channel)
    sender = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(raw, name="b", clock=clock)
    try:
        sender.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, data=bytes(8)))
        bus.poll_rx(10, 1_000_000)
        assert bus.counters.error_frames == 1
        assert bus.events[-1].kind == "error_frame"
        bus.poll_rx(10, 1_000_000)  # reads the state once: ACTIVE, the first, is no change
        raw.state = can.BusState.PASSIVE  # a driver reporting error-passive
        clock.advance(0.2)
        bus.poll_rx(10, 1_000_000)
        assert (bus.events[-1].kind, bus.events[-1].detail) == ("bus_state", "PASSIVE")
    finally:
        bus.close()
        sender.shutdown()


def test_injected_schedule_from_config(channel: str, clock: FakeClock, registry: Registry) -> None:
    text = arm_yaml(channel, 1).replace(
        "bitrate: 1000000}", "bitrate: 1000000, inject: {down: [[0.05, 0.15]]}}")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    sim = simulate_system(system)
    system.configure()
    system.activate()
    system.set_command("j1/position", 0.0)
    try:
        downs = 0
        for _ in range(400):
            clock.advance(0.001)
            system.read()
            system.write()
            sim.pump()
            downs += not system.buses["can0"].up
        assert 90 <= downs <= 200  # down from 50 ms, back after 150 ms plus the backoff
        assert system.buses["can0"].up
        assert system.fault_schedules["can0"].injected["down"] > 0
        assert system.snapshot()["devices"]["m1"]["health"] == "ok"
    finally:
        system.shutdown()
        sim.close()


# ---- a driver raising anything: counted, and shutdown still sends the exit frames ----

EXIT_MOTOR_MODE = bytes.fromhex("FFFFFFFFFFFFFFFD")


@pytest.mark.parametrize("exc", [RuntimeError("driver state corrupt"),
                                 AttributeError("'NoneType' object has no attribute 'write'")],
                         ids=lambda e: type(e).__name__)
def test_a_send_that_raises_anything_costs_one_frame_and_shutdown_still_sends_exit_frames(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock,
    listener_bus: can.BusABC, exc: Exception,
) -> None:
    system, sim, schedule = faulty_system
    _cycle(system, sim, clock)
    schedule.raises["send"] = [exc]
    read, write = _cycle(system, sim, clock)  # not raised
    assert write is ReturnType.ERROR
    bus = system.buses["can0"]
    assert bus.counters.tx_errors == 1
    assert bus.last_error == f"send 0x1 failed: {type(exc).__name__}: {exc}"
    assert _cycle(system, sim, clock)[1] is ReturnType.OK
    drain(listener_bus)
    schedule.raises["send"] = [type(exc)("again")]  # the first exit frame fails too
    assert system.shutdown() is ReturnType.ERROR  # not raised
    frames = [(m.arbitration_id, bytes(m.data)) for m in drain(listener_bus)]
    assert (2, EXIT_MOTOR_MODE) in frames  # every exit frame it could send went out
    assert bus.raw is None  # and the bus is closed


def test_a_shutdown_of_the_driver_that_raises_does_not_escape(
    faulty_system: tuple[CanSystem, Simulation, FaultSchedule], clock: FakeClock,
    listener_bus: can.BusABC,
) -> None:
    system, sim, schedule = faulty_system
    _cycle(system, sim, clock)
    schedule.raises["shutdown"] = [RuntimeError("USB transfer failed")]
    assert system.shutdown() is ReturnType.OK
    assert {m.arbitration_id for m in drain(listener_bus) if bytes(m.data) == EXIT_MOTOR_MODE} == {1, 2}
    assert system.buses["can0"].last_error == "shutdown failed: RuntimeError: USB transfer failed"


def test_a_bad_can_filters_option_fails_read_not_the_loop(channel: str, clock: FakeClock,
                                                          registry: Registry) -> None:
    # python-can raises KeyError for a filter without can_mask, on every frame
    # (canplug check refuses such a filter: the driver is given it behind the check's back)
    system = CanSystem(load_config_text(arm_yaml(channel, 1)), registry.device_types, clock=clock,
                       watchdog_thread=False,
                       bus_factory=lambda spec: can.Bus(interface="virtual", channel=spec.channel,
                                                        can_filters=[{"can_id": 0}]))
    sim = simulate_system(system)
    system.configure()
    system.activate()
    system.set_command("j1/position", 0.0)
    try:
        _cycle(system, sim, clock)
        read, _ = _cycle(system, sim, clock)  # not raised
        assert read is ReturnType.ERROR
        bus = system.buses["can0"]
        assert bus.counters.rx_errors >= 1
        assert system.snapshot()["buses"]["can0"]["last_error"] == "receive failed: KeyError: 'can_mask'"
    finally:
        system.shutdown()
        sim.close()


def test_with_can_filters_every_reply_is_drained(channel: str, clock: FakeClock,
                                                 registry: Registry) -> None:
    # frames the filter rejects queued before the replies used to end each read()'s
    # drain at the first of them: the replies waited, the devices went stale
    text = arm_yaml(channel, 4).replace(
        "bitrate: 1000000}",
        "bitrate: 1000000, options: {can_filters: [{can_id: 0, can_mask: 0x7FF, extended: false}]}}")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock, watchdog_thread=False)
    sim = simulate_system(system)
    noise = can.Bus(interface="virtual", channel=channel)
    system.configure()
    system.activate()
    for i in range(1, 5):
        system.set_command(f"j{i}/position", 0.0)
    try:
        cycles = 200
        for _ in range(cycles):
            clock.advance(0.001)
            system.read()
            system.write()
            for _ in range(3):  # other nodes' traffic, ahead of the replies in the queue
                noise.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))
            sim.pump()
        assert system.read() is ReturnType.OK
        snapshot = system.snapshot()
        assert {d["health"] for d in snapshot["devices"].values()} == {"ok"}
        bus = snapshot["buses"]["can0"]
        assert bus["filtered"] == 3 * cycles  # the host's own commands do not come back
        # every reply, the enable replies too (a drain that found two of one node's decodes one)
        assert bus["rx"] == bus["decoded"] + bus["coalesced"] >= 4 * cycles
    finally:
        system.shutdown()
        sim.close()
        noise.shutdown()


def test_a_faulty_bus_keeps_the_inner_bus_filters(channel: str, clock: FakeClock) -> None:
    # inject: wraps the bus opened with the configured can_filters
    inner = can.Bus(interface="virtual", channel=channel,
                    can_filters=[{"can_id": 0x10, "can_mask": 0x7FF, "extended": False}])
    sender = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(FaultyBus(inner, FaultSchedule(clock)), name="f", clock=clock)
    try:
        for arbitration_id in (0x20, 0x10, 0x21, 0x10):
            sender.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=b"\x01"))
        assert bus.poll_rx(100, 10**9) == 2
        assert (bus.counters.rx, bus.counters.filtered) == (2, 2)
    finally:
        bus.close()
        sender.shutdown()
