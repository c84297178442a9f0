"""Scheduled TX, superseding, rate dividers and staggering, with a fake clock."""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest

from canplug import (CanBus, CanSystem, ConfigError, ControlLoop, FakeClock, FrameExecutor, Registry,
                     WritePlan, load_config_text)
from canplug.device_parts import UNKNOWN_LAG
from canplug.executor import ScheduledTxThread

from conftest import arm_yaml, drain


def _frames(count: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i])) for i in range(count)]


@pytest.fixture
def executor(channel: str, clock: FakeClock) -> Iterator[FrameExecutor]:
    bus = CanBus(can.Bus(interface="virtual", channel=channel), name="t", clock=clock)
    yield FrameExecutor(bus, clock)
    bus.close()


def test_submit_sends_due_frames_and_releases_the_rest_on_time(
    executor: FrameExecutor, clock: FakeClock, listener_bus: can.BusABC
) -> None:
    start = clock.now_ns()
    result = executor.submit(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000))
    assert (result.sent, result.failed, result.skipped) == (1, 0, 0)
    assert [m.arbitration_id for m in drain(listener_bus)] == [0x100]
    assert executor.next_due_ns() == start + 100_000
    clock.advance(50e-6)
    assert executor.release_due().sent == 0  # not yet due
    clock.advance(50e-6)
    assert executor.release_due().sent == 1
    clock.advance(250e-6)  # late: both remaining frames are due, but only one goes
    assert executor.release_due().sent == 1
    assert executor.next_due_ns() == clock.now_ns() + 100_000  # the spacing is kept
    clock.advance(100e-6)
    assert executor.release_due().sent == 1
    assert [m.arbitration_id for m in drain(listener_bus)] == [0x101, 0x102, 0x103]
    assert executor.next_due_ns() is None


def test_a_newer_plan_supersedes_unsent_frames(executor: FrameExecutor, clock: FakeClock,
                                               listener_bus: can.BusABC) -> None:
    executor.submit(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000))
    clock.advance(100e-6)
    executor.release_due()
    executor.submit(WritePlan.of(_frames(2), inter_frame_delay_ns=100_000))
    assert executor.frames_superseded == 2
    # the new plan keeps its distance from the old plan's last frame, sent just now
    assert executor.next_due_ns() == clock.now_ns() + 100_000
    for _ in range(2):
        clock.advance(100e-6)
        assert executor.release_due().sent == 1
    assert [m.arbitration_id for m in drain(listener_bus)] == [0x100, 0x101, 0x100, 0x101]


def test_overlong_plan_is_reported_and_late_frames_skipped(executor: FrameExecutor, clock: FakeClock) -> None:
    deadline = clock.now_ns() + 250_000
    executor.submit(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000, deadline_ns=deadline))
    assert executor.plans_overlong == 1
    # frame 3, due at 300 µs, after the 250 µs deadline, could never go: skipped at once
    assert executor.frames_skipped == 1
    for _ in range(2):
        clock.advance(100e-6)
        assert executor.release_due().sent == 1
    assert executor.next_due_ns() is None


def test_a_frame_pushed_past_the_deadline_by_a_late_release_is_skipped(
        executor: FrameExecutor, clock: FakeClock) -> None:
    deadline = clock.now_ns() + 250_000
    executor.submit(WritePlan.of(_frames(3), inter_frame_delay_ns=100_000, deadline_ns=deadline))
    assert executor.plans_overlong == 0  # on time, it fits: 0, 100, 200 µs
    clock.advance(180e-6)  # released 80 µs late: frame 2 is now due at 280 µs
    assert executor.release_due().sent == 1
    clock.advance(100e-6)
    result = executor.release_due()
    assert (result.sent, result.skipped) == (0, 1)
    assert executor.frames_skipped == 1


def _system(registry: Registry, channel: str, clock: FakeClock, extra: str, count: int = 4) -> CanSystem:
    text = arm_yaml(channel, count, extra=extra).replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock)
    system.configure()
    system.activate()
    return system


def test_control_loop_releases_scheduled_frames_at_their_offsets(
    registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC
) -> None:
    system = _system(registry, channel, clock, "tx: {mode: scheduled, inter_frame_delay_us: 100}\n")
    drain(listener_bus)  # activation frames
    sent_at: list[tuple[int, int]] = []
    original = system.buses["can0"].send

    def recording_send(msg: can.Message, timeout_s: float) -> bool:
        sent_at.append((msg.arbitration_id, clock.now_ns()))
        return original(msg, timeout_s)

    system.buses["can0"].send = recording_send  # type: ignore[method-assign]
    for i in range(1, 5):
        system.set_command(f"j{i}/position", 0.1 * i)
    loop = ControlLoop(system, 1000)
    start = clock.now_ns()
    loop.run(cycles=2)
    try:
        assert [i for i, _ in sent_at] == [1, 2, 3, 4, 1, 2, 3, 4]
        offsets = [t - start for _, t in sent_at]
        # the first frame keeps its distance from the activation frames, sent at start
        assert offsets == [100_000, 200_000, 300_000, 400_000, 1_000_000, 1_100_000, 1_200_000, 1_300_000]
        assert loop.overruns == 0
    finally:
        system.shutdown()


def test_tx_thread_releases_frames_for_a_users_own_loop(
    registry: Registry, channel: str, listener_bus: can.BusABC
) -> None:
    from canplug import MonotonicClock

    clock = MonotonicClock()
    bus = CanBus(can.Bus(interface="virtual", channel=channel), name="t", clock=clock)
    executor = FrameExecutor(bus, clock)
    thread = ScheduledTxThread(executor, clock)
    thread.start()
    try:
        executor.submit(WritePlan.of(_frames(3), inter_frame_delay_ns=200_000))
        received = [listener_bus.recv(timeout=5.0) for _ in range(3)]
    finally:
        thread.stop()
        bus.close()
    assert [m.arbitration_id for m in received if m is not None] == [0x100, 0x101, 0x102]


def _commanded_system(registry: Registry, text: str, clock: FakeClock,
                      listener_bus: can.BusABC) -> CanSystem:
    """An active system (no simulator) with a position command on every joint."""
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    drain(listener_bus)  # the activation frames
    for device in system.devices:
        system.set_command(f"{device.joint}/position", 0.0)
    return system


def _ids_per_write(system: CanSystem, listener_bus: can.BusABC, writes: int) -> list[list[int]]:
    """The wire ids each of ``writes`` calls of write() put on the bus."""
    out = []
    for _ in range(writes):
        system.write()
        out.append([m.arbitration_id for m in drain(listener_bus)])
    return out


def test_rate_divider_and_staggering(registry: Registry, channel: str, clock: FakeClock,
                                     listener_bus: can.BusABC) -> None:
    text = arm_yaml(channel, 4).replace("simulate: true\n", "")
    # every device at 250 Hz in a 1 kHz loop: one device per cycle, in turn
    text = text.replace("joint: j", "command_rate_hz: 250, joint: j")
    system = _commanded_system(registry, text, clock, listener_bus)
    try:
        assert _ids_per_write(system, listener_bus, 8) == [[1], [2], [3], [4], [1], [2], [3], [4]]
    finally:
        system.shutdown()


def test_command_rate_must_divide_the_loop_rate(channel: str) -> None:
    text = arm_yaml(channel, 1).replace("joint: j1", "joint: j1, command_rate_hz: 300")
    with pytest.raises(ConfigError) as info:
        load_config_text(text, file="x.yaml")
    assert "x.yaml:4: devices[0].command_rate_hz: expected a command rate that divides the loop rate 1000 Hz" in str(info.value)
    assert "found 300 Hz" in str(info.value)


def test_per_cycle_frame_budget_defers_devices_fairly(registry: Registry, channel: str,
                                                      clock: FakeClock, listener_bus: can.BusABC) -> None:
    text = arm_yaml(channel, 4).replace("simulate: true\n", "").replace(
        "bitrate: 1000000}", "bitrate: 1000000, max_frames_per_cycle: 3}")
    system = _commanded_system(registry, text, clock, listener_bus)
    try:
        # 4 devices due, 3 fit: the 4th goes first next cycle, and so on round the ring
        assert _ids_per_write(system, listener_bus, 3) == [[1, 2, 3], [4, 1, 2], [3, 4, 1]]
        assert system.frames_deferred["can0"] == 3
        assert system.snapshot()["buses"]["can0"]["deferred"] == 3
    finally:
        system.shutdown()


def test_a_device_whose_command_was_skipped_owes_no_reply(
    registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC
) -> None:
    # 4 devices 400 µs apart in a 1 ms period (and 400 µs after the previous
    # plan's last frame): not every frame fits, and a device whose frame was
    # skipped goes first next cycle, so the cuts go round: over 5 cycles each
    # device sends 3 and loses 2 (before, m4's frame never fitted, every cycle).
    # Nobody answers: a frame sent owes a reply until it is written off as
    # missed, but a frame that never left owes none, and is not counted as sent.
    system = _system(registry, channel, clock, "tx: {mode: scheduled, inter_frame_delay_us: 400}\n")
    try:
        for i in range(1, 5):
            system.set_command(f"j{i}/position", 0.0)
        ControlLoop(system, 1000).run(cycles=5)
        devices = system.snapshot()["devices"]
        assert {name: (d["tx"], d["unsent"]) for name, d in devices.items()} == {
            name: (3, 2) for name in ("m1", "m2", "m3", "m4")}
        for name, device in devices.items():
            # every frame sent (the activation's enter-motor-mode too, which tx does
            # not count) is missed or still owed (a device that never answered is
            # written off UNKNOWN_LAG frames behind at a read), never one that was not sent
            owed = len(system.device(name).stream_named("reply").pending)
            assert device["missed"] + owed == device["tx"] + 1 and owed <= UNKNOWN_LAG + 2, name
    finally:
        system.shutdown()


class _CycleWaits:
    """A clock reading the same fake time, recording the waits made on it."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.waits: list[int] = []

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        self.waits.append(deadline_ns)
        self.clock.sleep_until(deadline_ns)


def test_the_loop_waits_for_cycles_and_for_paced_frames_on_their_own_clocks(
    registry: Registry, channel: str, clock: FakeClock
) -> None:
    system = _system(registry, channel, clock, "tx: {mode: scheduled, inter_frame_delay_us: 100}\n")
    try:
        cycle_clock = _CycleWaits(clock)
        system.cycle_clock = cycle_clock
        for i in range(1, 5):
            system.set_command(f"j{i}/position", 0.0)
        start = clock.now_ns()
        clock.waits.clear()
        ControlLoop(system, 1000).run(cycles=2)
        assert cycle_clock.waits == [start + 1_000_000, start + 2_000_000]
        paced = [w - start for w in clock.waits if w not in cycle_clock.waits]
        # after the activation frames at start: 100 µs on; cycle 2's first frame goes at write()
        assert paced == [100_000, 200_000, 300_000, 400_000, 1_100_000, 1_200_000, 1_300_000]
    finally:
        system.shutdown()
