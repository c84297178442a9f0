"""WritePlan and FrameExecutor under a FakeClock: order, deadline-based pacing,
deadlines, failed sends."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import can
import pytest

from canplug import CanBus, ExecuteResult, FakeClock, FrameExecutor, WritePlan
from canplug.executor import Pacing, execute_interleaved


class TimedBus(can.BusABC):
    """Records each frame with the fake time it was sent; a send may cost time
    and frames whose first data byte is in ``fail`` are refused."""

    def __init__(self, clock: FakeClock, *, send_cost_ns: int = 0, fail: frozenset[int] = frozenset(),
                 **kwargs: Any) -> None:
        self.clock = clock
        self.send_cost_ns = send_cost_ns
        self.fail = fail
        self.sent: list[tuple[int, int]] = []  # (time, first data byte)
        self.timeouts: list[float | None] = []
        super().__init__(channel="timed", **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.timeouts.append(timeout)
        if self.send_cost_ns:
            self.clock.set_ns(self.clock.now_ns() + self.send_cost_ns)
        if msg.data[0] in self.fail:
            raise can.CanOperationError("No buffer space available", error_code=105)
        self.sent.append((self.clock.now_ns(), msg.data[0]))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


@pytest.fixture
def make_executor(clock: FakeClock) -> Iterator[Any]:
    buses: list[CanBus] = []

    def make(**kwargs: Any) -> tuple[TimedBus, FrameExecutor]:
        raw = TimedBus(clock, **kwargs)
        bus = CanBus(raw, name="tx", clock=clock)
        buses.append(bus)
        return raw, FrameExecutor(bus, clock)

    yield make
    for bus in buses:
        bus.close()


def _frames(count: int) -> list[can.Message]:
    return [can.Message(arbitration_id=index + 1, is_extended_id=False, data=[index])
            for index in range(count)]


def test_offsets_are_multiples_of_the_delay() -> None:
    plan = WritePlan.of(_frames(4), inter_frame_delay_ns=50_000)
    assert plan.offsets_ns() == [0, 50_000, 100_000, 150_000]
    assert WritePlan.of(_frames(3)).offsets_ns() == [0, 0, 0]
    assert WritePlan.of([], inter_frame_delay_ns=10).offsets_ns() == []


def test_plan_of_copies_into_a_tuple() -> None:
    frames = _frames(2)
    plan = WritePlan.of(frames, inter_frame_delay_ns=5, frame_timeout_ns=7, deadline_ns=9)
    frames.append(_frames(1)[0])
    assert len(plan.frames) == 2
    assert isinstance(plan.frames, tuple)
    assert (plan.inter_frame_delay_ns, plan.frame_timeout_ns, plan.deadline_ns) == (5, 7, 9)


def test_frames_go_out_in_plan_order(make_executor: Any) -> None:
    raw, executor = make_executor()
    frames = _frames(5)[::-1]
    result = executor.execute(WritePlan.of(frames))
    assert result == ExecuteResult(sent=5, failed=0, skipped=0)
    assert result.ok
    assert [byte for _, byte in raw.sent] == [4, 3, 2, 1, 0]


def test_waits_are_absolute_deadlines(make_executor: Any, clock: FakeClock) -> None:
    # Each send costs 30 us; with a 100 us spacing the frames still go out at
    # start + i * 100 us: lateness of one send is not carried into the next.
    raw, executor = make_executor(send_cost_ns=30_000)
    start = clock.now_ns()
    result = executor.execute(WritePlan.of(_frames(5), inter_frame_delay_ns=100_000))
    assert result.ok
    assert clock.waits == [start + i * 100_000 for i in range(1, 5)]
    assert [t for t, _ in raw.sent] == [start + i * 100_000 + 30_000 for i in range(5)]


def test_slow_sends_are_not_added_to_the_spacing(make_executor: Any, clock: FakeClock) -> None:
    # A send that costs more than the spacing: the next frame is already due and
    # goes at once; the one after is due a delay after that one began to send
    # (250 µs), passed too by the time the send returns (300 µs).
    raw, executor = make_executor(send_cost_ns=150_000)
    start = clock.now_ns()
    executor.execute(WritePlan.of(_frames(3), inter_frame_delay_ns=100_000))
    assert clock.waits == []  # each frame is due by the time the previous send returns
    assert [t for t, _ in raw.sent] == [start + 150_000, start + 300_000, start + 450_000]


class LateClock(FakeClock):
    """A fake clock whose waits wake ``late_ns`` after the deadline, for the
    waits listed in ``late_waits`` (by index)."""

    def __init__(self, late_ns: int, late_waits: set[int]) -> None:
        super().__init__()
        self.late_ns = late_ns
        self.late_waits = late_waits

    def sleep_until(self, deadline_ns: int) -> None:
        late = self.late_ns if len(self.waits) in self.late_waits else 0
        super().sleep_until(deadline_ns)
        self.set_ns(max(self.now_ns(), deadline_ns + late))


def test_a_late_wake_shifts_the_rest_instead_of_bursting() -> None:
    # The wait before frame 1 wakes 250 us late. Frames 2 and 3, whose planned
    # times have passed by then, still go a full delay apart.
    clock = LateClock(250_000, {0})
    raw = TimedBus(clock)
    bus = CanBus(raw, name="tx", clock=clock)
    try:
        start = clock.now_ns()
        result = FrameExecutor(bus, clock).execute(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000))
        assert result.ok
        times = [t - start for t, _ in raw.sent]
        assert times == [0, 350_000, 450_000, 550_000]
    finally:
        bus.close()


def test_zero_delay_never_waits(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    start = clock.now_ns()
    assert executor.execute(WritePlan.of(_frames(6))).sent == 6
    assert clock.waits == []
    assert clock.now_ns() == start
    assert len(raw.sent) == 6


def test_frame_timeout_is_passed_in_seconds(make_executor: Any) -> None:
    raw, executor = make_executor()
    executor.execute(WritePlan.of(_frames(2), frame_timeout_ns=2_500_000))
    assert raw.timeouts == [0.0025, 0.0025]


def test_deadline_in_the_past_skips_everything(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    result = executor.execute(WritePlan.of(_frames(3), deadline_ns=clock.now_ns() - 1))
    assert result == ExecuteResult(sent=0, failed=0, skipped=3)
    assert not result.ok
    assert raw.sent == []
    assert executor.frames_skipped == 3
    assert executor.plans == 1


def test_deadline_now_still_sends(make_executor: Any, clock: FakeClock) -> None:
    _, executor = make_executor()
    assert executor.execute(WritePlan.of(_frames(2), deadline_ns=clock.now_ns())).ok


def test_deadline_mid_plan_skips_the_rest(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    start = clock.now_ns()
    plan = WritePlan.of(_frames(5), inter_frame_delay_ns=100_000, deadline_ns=start + 150_000)
    result = executor.execute(plan)
    assert (result.sent, result.failed, result.skipped) == (2, 0, 3)
    assert not result.ok
    assert [byte for _, byte in raw.sent] == [0, 1]
    assert executor.frames_skipped == 3


def test_deadline_mid_plan_does_not_wait_past_the_deadline(make_executor: Any, clock: FakeClock) -> None:
    # Frame 2 is due at +200 us, after the +150 us deadline: it is skipped, and
    # the executor shall not block the caller until +200 us to find that out.
    _, executor = make_executor()
    start = clock.now_ns()
    deadline = start + 150_000
    executor.execute(WritePlan.of(_frames(5), inter_frame_delay_ns=100_000, deadline_ns=deadline))
    assert clock.now_ns() <= deadline
    assert all(wait <= deadline for wait in clock.waits)


def test_failed_sends_are_counted(make_executor: Any) -> None:
    raw, executor = make_executor(fail=frozenset({1, 3}))
    result = executor.execute(WritePlan.of(_frames(5)))
    assert result == ExecuteResult(sent=3, failed=2, skipped=0)
    assert not result.ok
    assert [byte for _, byte in raw.sent] == [0, 2, 4]
    assert executor.frames_failed == 2
    assert executor.bus.counters.tx_errors == 2
    assert executor.bus.counters.tx == 3
    result = executor.execute(WritePlan.of(_frames(2)))
    assert result == ExecuteResult(sent=1, failed=1, skipped=0)
    assert executor.frames_failed == 3
    assert executor.plans == 2


def test_empty_plan_is_ok(make_executor: Any, clock: FakeClock) -> None:
    _, executor = make_executor()
    result = executor.execute(WritePlan.of([], inter_frame_delay_ns=100_000))
    assert result == ExecuteResult(0, 0, 0)
    assert result.ok
    assert clock.waits == []


def test_owners_of_frames_not_sent_are_told(make_executor: Any, clock: FakeClock) -> None:
    # frame 1 is refused by the bus, frames 3 and 4 fall past the deadline
    raw, executor = make_executor(fail=frozenset({1}))
    told: list[str] = []
    executor.on_unsent = lambda owner, frame: told.append(owner)
    start = clock.now_ns()
    plan = WritePlan.of(_frames(5), inter_frame_delay_ns=100_000, deadline_ns=start + 250_000,
                        frame_timeout_ns=0, owners=["a", "b", None, "d", "e"])  # no retry
    result = executor.execute(plan)
    assert (result.sent, result.failed, result.skipped) == (2, 1, 2)
    assert told == ["b", "d", "e"]


def test_owners_of_superseded_and_cancelled_frames_are_told(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    told: list[str] = []
    executor.on_unsent = lambda owner, frame: told.append(owner)
    executor.submit(WritePlan.of(_frames(3), inter_frame_delay_ns=100_000, owners=["a", "b", "c"]))
    assert told == []  # "a" went out at once
    executor.submit(WritePlan.of(_frames(2), inter_frame_delay_ns=100_000, owners=["x", "y"]))
    assert told == ["b", "c"]
    assert executor.cancel() == 2  # "x" was to go a delay after "a"
    assert told == ["b", "c", "x", "y"]
    assert [byte for _, byte in raw.sent] == [0]


def test_a_plan_needs_one_owner_per_frame() -> None:
    with pytest.raises(ValueError, match="one owner per frame"):
        WritePlan.of(_frames(2), owners=["a"])


def test_a_wait_that_wakes_past_the_deadline_sends_nothing_more() -> None:
    clock = LateClock(300_000, {0})  # the wait before frame 1 wakes 300 µs late
    raw = TimedBus(clock)
    bus = CanBus(raw, name="tx", clock=clock)
    try:
        start = clock.now_ns()
        plan = WritePlan.of(_frames(3), inter_frame_delay_ns=100_000, deadline_ns=start + 250_000)
        result = FrameExecutor(bus, clock).execute(plan)
        assert (result.sent, result.skipped) == (1, 2)
        assert [t - start for t, _ in raw.sent] == [0]
    finally:
        bus.close()


def test_the_spacing_holds_from_one_plan_to_the_next(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    start = clock.now_ns()
    executor.execute(WritePlan.of(_frames(2), inter_frame_delay_ns=100_000))
    executor.execute(WritePlan.of(_frames(2), inter_frame_delay_ns=100_000))
    assert [t - start for t, _ in raw.sent] == [0, 100_000, 200_000, 300_000]


def test_pacing_is_measured_only_when_asked(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    executor.execute(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000))
    assert executor.pacing is None
    executor.pacing = Pacing()
    executor.execute(WritePlan.of(_frames(4), inter_frame_delay_ns=100_000))
    executor.execute(WritePlan.of(_frames(3), inter_frame_delay_ns=0))  # unpaced: nothing to measure
    pacing = executor.pacing
    assert (pacing.gaps, pacing.stretched, pacing.plans, pacing.plans_stretched) == (3, 0, 1, 0)
    assert pacing.gaps_ns == [100_000] * 3 and pacing.delay_ns == 100_000
    assert pacing.gap_percentile_ns(0.9) == 100_000 and pacing.stretched_plan_ratio == 0.0


def test_late_wakes_are_measured_as_stretched_gaps() -> None:
    # Waits 1 and 4 wake 200 µs late (the host preempted): plan one has one
    # gap stretched, plan two one; a gap late by 40 µs is within the
    # tolerance (max(50 µs, 10 % of the delay)).
    clock = LateClock(200_000, {1, 4})
    raw = TimedBus(clock)
    bus = CanBus(raw, name="tx", clock=clock)
    try:
        executor = FrameExecutor(bus, clock)
        executor.pacing = Pacing()
        for _ in range(3):
            executor.execute(WritePlan.of(_frames(3), inter_frame_delay_ns=100_000))
        pacing = executor.pacing
        assert (pacing.gaps, pacing.stretched, pacing.plans, pacing.plans_stretched) == (6, 2, 3, 2)
        assert sorted(pacing.gaps_ns) == [100_000] * 4 + [300_000] * 2
        assert pacing.stretched_plan_ratio == 2 / 3
        assert pacing.gap_percentile_ns(0.9) == 300_000
        assert Pacing.tolerance_ns(100_000) == 50_000 and Pacing.tolerance_ns(1_000_000) == 100_000
        slightly = Pacing()
        assert not slightly.add(140_000, 100_000, True) and slightly.add(151_000, 100_000, False)
    finally:
        bus.close()


def test_pacing_in_scheduled_mode_counts_late_releases(make_executor: Any, clock: FakeClock) -> None:
    raw, executor = make_executor()
    executor.pacing = Pacing()
    executor.submit(WritePlan.of(_frames(3), inter_frame_delay_ns=100_000))
    clock.advance(100e-6)
    executor.release_due()
    clock.advance(400e-6)  # the loop came back late: this gap is stretched
    executor.release_due()
    pacing = executor.pacing
    assert (pacing.gaps, pacing.stretched, pacing.plans, pacing.plans_stretched) == (2, 1, 1, 1)
    assert pacing.gaps_ns == [100_000, 400_000]


def test_pacing_of_interleaved_plans(make_executor: Any, clock: FakeClock) -> None:
    raw_a, a = make_executor(send_cost_ns=180_000)  # each send outlasts the delay
    raw_b, b = make_executor()
    a.pacing, b.pacing = Pacing(), Pacing()
    execute_interleaved([(a, WritePlan.of(_frames(3), inter_frame_delay_ns=100_000)),
                         (b, WritePlan.of(_frames(3), inter_frame_delay_ns=100_000))], clock)
    assert a.pacing.gaps == b.pacing.gaps == 2
    assert a.pacing.stretched == 2 and a.pacing.plans_stretched == 1  # 360 µs apart, asked 100
    assert all(gap >= 100_000 for gap in b.pacing.gaps_ns)
