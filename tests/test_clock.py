"""Clock logic that needs no sleeping: the adaptive spin threshold, FakeClock and
where a drained frame arrived (``arrival_ns``)."""

from __future__ import annotations

import pytest

from canplug import FakeClock
from canplug.clock import MonotonicClock, SpinThreshold, arrival_ns


def test_spin_threshold_learns_the_lateness_quantile() -> None:
    spin = SpinThreshold(initial_ns=50_000, quantile=0.9, margin_ns=5_000, floor_ns=1_000,
                         window=100, every=10)
    for lateness in range(0, 100_000, 1_000):  # 0 .. 99 µs, uniform
        spin.observe(lateness)
    # the 90th of 100 sorted samples is 90 µs; plus the 5 µs margin
    assert spin.value_ns == 95_000


def test_spin_threshold_waits_for_enough_samples_and_clamps() -> None:
    spin = SpinThreshold(initial_ns=50_000, floor_ns=20_000, ceiling_ns=300_000, every=4)
    for _ in range(3):
        spin.observe(10_000_000)
    assert spin.value_ns == 50_000  # not recomputed before `every` samples
    spin.observe(10_000_000)
    assert spin.value_ns == 300_000  # a 10 ms stall is capped at the ceiling
    for _ in range(256):
        spin.observe(-5)  # woke early: counts as 0
    assert spin.value_ns == 20_000  # the floor


def test_fixed_threshold_never_moves() -> None:
    spin = SpinThreshold(fixed_ns=200_000, every=1)
    spin.observe(1_000_000)
    assert spin.fixed and spin.value_ns == 200_000
    assert MonotonicClock(123_000).spin.value_ns == 123_000


def test_spin_threshold_rejects_a_bad_quantile() -> None:
    with pytest.raises(ValueError, match="expected 0 < quantile <= 1, got 1.5"):
        SpinThreshold(quantile=1.5)


def test_monotonic_clock_sleep_until_is_never_early() -> None:
    clock = MonotonicClock()
    deadline = clock.now_ns() + 300_000
    clock.sleep_until(deadline)
    assert clock.now_ns() >= deadline  # an ordering fact, not a timing bound


def test_fake_clock_waits_jump_forward_never_back() -> None:
    clock = FakeClock(start_ns=1_000)
    clock.sleep_until(500)
    assert clock.now_ns() == 1_000
    clock.sleep_until(2_000)
    assert clock.now_ns() == 2_000 and clock.waits == [500, 2_000]
    with pytest.raises(ValueError, match="may not go back"):
        clock.set_ns(10)
    with pytest.raises(ValueError, match="expected seconds >= 0"):
        clock.advance(-1)


def test_short_waits_teach_the_default_threshold() -> None:
    # The threshold learns only from waits longer than itself; it starts at its
    # floor, so even a burst of 30 µs waits sleeps first and teaches it (a start
    # above the waits would spin through every one of them forever).
    clock = MonotonicClock()
    assert clock.spin.value_ns == 10_000
    for _ in range(40):
        clock.sleep_until(clock.now_ns() + 30_000)
    assert clock.spin.observed >= 32


def test_a_frame_arrived_at_its_own_stamp_on_the_hosts_clock_else_when_drained() -> None:
    now = 5_000_000_000
    assert arrival_ns(4.9995, now) == 4_999_500_000  # the simulator's stamp, on the host's clock
    assert arrival_ns(3.0, now) == now  # more than a second before the drain: another clock's
    assert arrival_ns(5.001, now) == now  # after the drain: another clock's
    for unusable in (None, True, "4.9", float("nan"), float("inf")):
        assert arrival_ns(unusable, now) == now


def test_a_replays_stamps_arrive_moved_by_its_offset() -> None:
    """A replay's frames keep the log's stamps (epoch seconds); moved by the
    offset from the log's clock to the replay's, they are where they arrived,
    never after the drain (a stamp's sub-µs part against the µs-rounded time
    the frame came due)."""
    now = 1_002_000_000
    offset = 1_000_000_000 - 1_700_000_000_000_000_000  # the log's first frame at 1.7e9 s
    assert arrival_ns(1_700_000_000.0015, now, offset_ns=offset) == \
        pytest.approx(1_001_500_000, abs=1_000)  # a float epoch stamp: ~0.2 µs
    assert arrival_ns(1_700_000_000.0020004, now, offset_ns=offset) == now
    assert arrival_ns(1_699_999_990.0, now, offset_ns=offset) == now  # 10 s before: not its arrival
    assert arrival_ns(0.0015, now, offset_ns=1_000_000_000) == 1_001_500_000  # a relative log
