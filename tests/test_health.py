"""The freshness state machine (canplug.freshness.Freshness), driven with plain
integers: no bus, no clock. One time unit stands for a millisecond; the
timeouts are 20 (stale) and 500 (lost) units unless a test says otherwise."""

from __future__ import annotations

import pytest

from canplug.freshness import Freshness, FreshnessCounters, Health

STALE = 20
LOST = 500


def _machine(*, max_missed: int | None = 3, recover_after: int = 3,
             stale: int = STALE, lost: int = LOST) -> Freshness:
    return Freshness(stale_timeout_ns=stale, lost_timeout_ns=lost, max_missed=max_missed,
                     recover_after=recover_after)


def _counters(machine: Freshness) -> dict[str, int]:
    return machine.counters.as_dict()


def _make_ok(machine: Freshness, start: int = 0) -> int:
    """Feed good frames one unit apart until the machine is ok; return the
    time of the last one."""
    t = start
    for i in range(machine.recover_after):
        machine.on_good_frame(t)
        state = machine.evaluate(t)
        expected = Health.OK if i == machine.recover_after - 1 else Health.LOST
        assert state is expected, (i, state)
        if i < machine.recover_after - 1:
            t += 1
    return t


def _cycle(machine: Freshness, t: int, replied: bool) -> Health:
    """One cycle in the order of the unit test model: the reply came (a good
    frame) or it did not (a miss), then the machine is judged."""
    if replied:
        machine.on_good_frame(t)
    else:
        machine.on_missed()
    return machine.evaluate(t)


def _system_cycle(machine: Freshness, t: int, previous_replied: bool, replied: bool) -> Health:
    """One cycle in the order CanSystem drives the machine: write() notes a miss
    when the previous command got no reply, the reply to this command is
    drained by the next read(), and read() judges the machine."""
    if not previous_replied:
        machine.on_missed()
    if replied:
        machine.on_good_frame(t)
    return machine.evaluate(t)


# ---- start-up ----------------------------------------------------------------

def test_initial_state_is_lost_without_an_age() -> None:
    machine = _machine()
    assert machine.state is Health.LOST
    assert machine.stamp_ns is None
    assert machine.age_ns(123) is None
    assert machine.evaluate(0) is Health.LOST
    assert machine.evaluate(10_000) is Health.LOST
    # staying lost from the start is not a lost event
    assert _counters(machine) == {"missed": 0, "late": 0, "stale_events": 0, "lost_events": 0, "recoveries": 0}


def test_startup_needs_recover_after_frames_and_is_not_a_recovery() -> None:
    machine = _machine(recover_after=3)
    machine.on_good_frame(0)
    assert machine.evaluate(0) is Health.LOST
    machine.on_good_frame(1)
    assert machine.evaluate(1) is Health.LOST  # fresh, but not yet 3 good frames
    assert machine.age_ns(1) == 0
    machine.on_good_frame(2)
    assert machine.evaluate(2) is Health.OK
    assert machine.stamp_ns == 2
    assert _counters(machine) == {"missed": 0, "late": 0, "stale_events": 0, "lost_events": 0, "recoveries": 0}


def test_startup_with_recover_after_one() -> None:
    machine = _machine(recover_after=1)
    machine.on_good_frame(5)
    assert machine.evaluate(5) is Health.OK
    assert machine.counters.recoveries == 0


def test_never_answering_device_stays_lost_and_counts_misses() -> None:
    machine = _machine(max_missed=3)
    for t in range(10):
        assert _cycle(machine, t, replied=False) is Health.LOST  # lost, never stale
    assert machine.consecutive_missed == 10
    assert _counters(machine) == {"missed": 10, "late": 0, "stale_events": 0, "lost_events": 0, "recoveries": 0}


def test_recover_after_below_one_is_refused() -> None:
    with pytest.raises(ValueError) as info:
        _machine(recover_after=0)
    assert str(info.value) == "Freshness: expected recover_after >= 1, got 0"


# ---- a silent device ------------------------------------------------------------

def test_silent_device_goes_stale_then_lost() -> None:
    machine = _machine(max_missed=None)  # judged by age alone
    last = _make_ok(machine)
    assert last == 2
    states = {t: machine.evaluate(t) for t in range(last, last + 600)}
    # stale when the age exceeds the stale timeout (strictly), lost past the lost timeout
    assert states[last + STALE] is Health.OK
    assert states[last + STALE + 1] is Health.STALE
    assert states[last + LOST] is Health.STALE
    assert states[last + LOST + 1] is Health.LOST
    assert {states[t] for t in range(last, last + STALE + 1)} == {Health.OK}
    assert {states[t] for t in range(last + STALE + 1, last + LOST + 1)} == {Health.STALE}
    assert {states[t] for t in range(last + LOST + 1, last + 600)} == {Health.LOST}
    assert machine.age_ns(last + 600) == 600
    assert _counters(machine) == {"missed": 0, "late": 0, "stale_events": 1, "lost_events": 1, "recoveries": 0}


def test_silent_device_judged_late_goes_straight_to_lost() -> None:
    machine = _machine()
    last = _make_ok(machine)
    assert machine.evaluate(last + LOST + 1) is Health.LOST
    assert _counters(machine) == {"missed": 0, "late": 0, "stale_events": 0, "lost_events": 1, "recoveries": 0}


def test_lost_device_stays_lost_until_it_recovers() -> None:
    machine = _machine(recover_after=3)
    last = _make_ok(machine)
    t = last + LOST + 1
    assert machine.evaluate(t) is Health.LOST
    # replies resume: fresh again, but lost (not stale) until 3 good frames
    machine.on_good_frame(t)
    assert machine.evaluate(t) is Health.LOST
    assert machine.evaluate(t + STALE) is Health.LOST  # fresh but not recovered, still not stale
    machine.on_missed()  # and a miss does not make a lost device stale either
    assert machine.evaluate(t + STALE) is Health.LOST
    assert _counters(machine)["stale_events"] == 0
    states = [_cycle(machine, t + STALE + i, replied=True) for i in range(1, 4)]
    assert states == [Health.LOST, Health.LOST, Health.OK]
    assert _counters(machine) == {"missed": 1, "late": 0, "stale_events": 0, "lost_events": 1, "recoveries": 1}


# ---- missed replies ---------------------------------------------------------------

def test_max_missed_consecutive_misses_make_it_stale() -> None:
    machine = _machine(max_missed=3)
    last = _make_ok(machine)
    assert _cycle(machine, last + 1, replied=False) is Health.OK
    assert _cycle(machine, last + 2, replied=False) is Health.OK
    assert _cycle(machine, last + 3, replied=False) is Health.STALE  # third miss, age 3 only
    assert machine.age_ns(last + 3) == 3
    assert machine.consecutive_missed == 3
    assert _counters(machine) == {"missed": 3, "late": 0, "stale_events": 1, "lost_events": 0, "recoveries": 0}
    # more misses: still one stale event
    assert _cycle(machine, last + 4, replied=False) is Health.STALE
    assert machine.counters.stale_events == 1


def test_misses_that_are_not_consecutive_do_not_make_it_stale() -> None:
    machine = _machine(max_missed=3)
    t = _make_ok(machine)
    for _ in range(20):  # miss, miss, reply: never three in a row
        for replied in (False, False, True):
            t += 1
            assert _cycle(machine, t, replied) is Health.OK
    assert machine.consecutive_missed == 0
    assert _counters(machine) == {"missed": 40, "late": 0, "stale_events": 0, "lost_events": 0, "recoveries": 0}


def test_max_missed_none_never_goes_stale_by_count() -> None:
    machine = _machine(max_missed=None)
    t = _make_ok(machine)
    machine.on_good_frame(t + 5)
    for _ in range(100):
        machine.on_missed()
    assert machine.evaluate(t + 5 + STALE) is Health.OK
    assert machine.evaluate(t + 5 + STALE + 1) is Health.STALE
    assert machine.counters.missed == 100


@pytest.mark.parametrize(
    ("max_missed", "recover_after", "expected_states", "stale_events", "recoveries"),
    [
        # every 3rd reply lost, max_missed 1: stale at the first loss; two good
        # frames between losses never reach recover_after 3
        (1, 3, {Health.STALE}, 1, 0),
        # max_missed 2: one loss at a time is tolerated
        (2, 3, {Health.OK}, 0, 0),
        # recover_after 2: stale at each loss, ok again after the two good frames
        (1, 2, {Health.OK, Health.STALE}, 100, 99),
    ],
)
def test_every_third_reply_dropped(max_missed: int, recover_after: int, expected_states: set[Health],
                                   stale_events: int, recoveries: int) -> None:
    machine = _machine(max_missed=max_missed, recover_after=recover_after)
    t = _make_ok(machine)
    states = []
    for i in range(300):  # replies 3, 6, 9, ... of the run are lost
        t += 1
        states.append(_cycle(machine, t, replied=(i + 1) % 3 != 0))
    assert set(states[2:]) == expected_states
    assert states[:2] == [Health.OK, Health.OK]
    assert _counters(machine) == {"missed": 100, "late": 0, "stale_events": stale_events, "lost_events": 0,
                                  "recoveries": recoveries}


@pytest.mark.parametrize(
    ("max_missed", "recover_after", "expected_state", "stale_events"),
    [(1, 3, Health.STALE, 1), (2, 3, Health.OK, 0)],
)
def test_every_third_reply_dropped_in_the_system_order(
        max_missed: int, recover_after: int, expected_state: Health, stale_events: int) -> None:
    """As CanSystem drives the machine: the miss of command k is noted at write
    k+1, the reply to command k+1 is drained by the following read(), which
    judges. A lost reply is still a missed reply: with max_missed 1 the device
    must go stale (and, with recover_after 3, stay stale)."""
    machine = _machine(max_missed=max_missed, recover_after=recover_after)
    t = _make_ok(machine)
    previous = True
    states = []
    for i in range(300):
        t += 1
        replied = (i + 1) % 3 != 0
        states.append(_system_cycle(machine, t, previous, replied))
        previous = replied
    assert machine.counters.missed == 99  # the 100th loss is noted by the next write
    assert states[-1] is expected_state
    assert machine.counters.stale_events == stale_events
    assert machine.counters.recoveries == 0


# ---- hysteresis -----------------------------------------------------------------

def _make_stale_by_misses(machine: Freshness, t: int) -> int:
    assert machine.max_missed is not None
    for _ in range(machine.max_missed):
        t += 1
        machine.on_missed()
    assert machine.evaluate(t) is Health.STALE
    return t


def test_one_lucky_frame_does_not_make_it_ok() -> None:
    machine = _machine(max_missed=1, recover_after=3)
    t = _make_stale_by_misses(machine, _make_ok(machine))
    assert [_cycle(machine, t + i, replied=True) for i in (1, 2)] == [Health.STALE, Health.STALE]
    assert _cycle(machine, t + 3, replied=False) is Health.STALE  # a miss restarts the run
    states = [_cycle(machine, t + 3 + i, replied=True) for i in (1, 2, 3)]
    assert states == [Health.STALE, Health.STALE, Health.OK]
    assert _counters(machine) == {"missed": 2, "late": 0, "stale_events": 1, "lost_events": 0, "recoveries": 1}


def test_a_gap_longer_than_the_stale_timeout_restarts_the_run() -> None:
    machine = _machine(max_missed=1, recover_after=3)
    t = _make_stale_by_misses(machine, _make_ok(machine))
    assert [_cycle(machine, t + i, replied=True) for i in (1, 2)] == [Health.STALE, Health.STALE]
    t += 2 + STALE + 1
    assert machine.evaluate(t) is Health.STALE  # the run of two is not fresh any more
    states = [_cycle(machine, t + i, replied=True) for i in (0, 1, 2)]
    assert states == [Health.STALE, Health.STALE, Health.OK]
    assert machine.counters.recoveries == 1


def test_a_gap_at_the_stale_timeout_keeps_the_run() -> None:
    machine = _machine(max_missed=1, recover_after=3)
    t = _make_stale_by_misses(machine, _make_ok(machine))
    assert [_cycle(machine, t + i, replied=True) for i in (1, 2)] == [Health.STALE, Health.STALE]
    t += 2 + STALE
    assert machine.evaluate(t) is Health.STALE  # age == stale timeout: still fresh
    assert _cycle(machine, t, replied=True) is Health.OK


def test_ok_device_does_not_need_a_run_to_stay_ok() -> None:
    machine = _machine(max_missed=3, recover_after=3)
    t = _make_ok(machine)
    # miss, reply, miss, reply...: the run never reaches 3, but an ok device stays ok
    for i in range(1, 41):
        assert _cycle(machine, t + i, replied=i % 2 == 0) is Health.OK
    assert machine.counters.recoveries == 0


# ---- counters over several episodes ------------------------------------------------

def test_counters_over_several_episodes() -> None:
    machine = _machine(max_missed=2, recover_after=2)
    t = _make_ok(machine)
    # episode 1: stale by misses, recovers
    t = _make_stale_by_misses(machine, t)
    assert [_cycle(machine, t + i, replied=True) for i in (1, 2)] == [Health.STALE, Health.OK]
    t += 2
    # episode 2: silent: stale by age, then lost, then recovers
    assert machine.evaluate(t + STALE + 1) is Health.STALE
    assert machine.evaluate(t + LOST + 1) is Health.LOST
    t += LOST + 1
    assert [_cycle(machine, t + i, replied=True) for i in (0, 1)] == [Health.LOST, Health.OK]
    t += 1
    # episode 3: lost straight from ok, recovers
    assert machine.evaluate(t + LOST + 1) is Health.LOST
    t += LOST + 1
    assert [_cycle(machine, t + i, replied=True) for i in (0, 1)] == [Health.LOST, Health.OK]
    assert machine.counters == FreshnessCounters(missed=2, stale_events=2, lost_events=2, recoveries=3)
    assert _counters(machine) == {"missed": 2, "late": 0, "stale_events": 2, "lost_events": 2, "recoveries": 3}


def test_evaluate_is_idempotent_at_one_time() -> None:
    machine = _machine(max_missed=1)
    t = _make_ok(machine)
    machine.on_missed()
    assert [machine.evaluate(t + 1) for _ in range(5)] == [Health.STALE] * 5
    assert machine.counters.stale_events == 1


def test_health_values_are_the_snapshot_strings() -> None:
    assert [h.value for h in Health] == ["ok", "stale", "lost"]
