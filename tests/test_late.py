"""Late replies: a reply that arrives after the next frame owing one went out
answers an older command (its feedback is a cycle old). Each owed frame ends
on time, late or missed (``RxStream.answer`` / ``settle``); ``late`` is
counted per cycle beside ``missed``, and ``max_late`` late replies in a row
make the device stale.

The matching is tested on its own (times in µs, one cycle of the host =
``owe`` at the write, then the replies drained by the next read), then
through the simulator: a device whose reply latency makes every reply come
after the next command, but before the one after (late by less than a
period), under a FakeClock, live and replayed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from canplug import FakeClock, Registry
from canplug.app import build_app
from canplug.cli import main
from canplug.device_parts import LATE, MISSED, ON_TIME, UNKNOWN_LAG, RxStream
from canplug.freshness import Freshness, Health
from canplug.recording import Recorder

US = 1000
P = 1000 * US  # the host's period in the unit tests


def _stream(max_late: int | None = 3, max_missed: int | None = 3) -> tuple[RxStream, list[str]]:
    freshness = Freshness(stale_timeout_ns=20 * P, lost_timeout_ns=500 * P, max_missed=max_missed,
                          recover_after=3, max_late=max_late)
    stream = RxStream("reply", "reply", None, freshness)  # type: ignore[arg-type]  # no wire here
    verdicts: list[str] = []
    stream.listener = lambda sent, verdict: verdicts.append(verdict)
    return stream, verdicts


def _run(stream: RxStream, cycles: int, reply_at: dict[int, list[int]]) -> list[Health]:
    """Cycle k: read at k * P (the replies that arrived by then are drained,
    each with its arrival time, then the stream is judged), write right after
    (a frame owing a reply, sent at k * P). ``reply_at[k]``: the arrival
    times (µs) of the replies drained at read k."""
    health = []
    for k in range(cycles):
        now = k * P
        for arrival in reply_at.get(k, []):
            stream.answer(arrival * US)
            stream.freshness.on_good_frame(now)
        stream.settle(now)
        health.append(stream.freshness.evaluate(now))
        stream.owe(now)
    return health


def _late_by(fraction: float, cycles: int, skip: frozenset[int] = frozenset()) -> dict[int, list[int]]:
    """The reply to cycle k's frame arrives ``fraction`` of a period after the
    next frame went out (1 + fraction periods after its own), drained by the
    read of cycle k + 2; those in ``skip`` never come."""
    out: dict[int, list[int]] = {}
    for k in range(cycles):
        if k not in skip:
            out.setdefault(k + 2, []).append(round((k + 1 + fraction) * P / US))
    return out


def _on_time(delay: float, cycles: int, skip: frozenset[int] = frozenset()) -> dict[int, list[int]]:
    """The reply to cycle k's frame arrives ``delay`` of a period after it,
    before the next frame: drained by the read of cycle k + 1."""
    out: dict[int, list[int]] = {}
    for k in range(cycles):
        if k not in skip:
            out.setdefault(k + 1, []).append(round((k + delay) * P / US))
    return out


# ---- the matching -----------------------------------------------------------------

@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.95])
def test_a_device_always_late_by_less_than_a_period_is_late_every_cycle(fraction: float) -> None:
    stream, verdicts = _stream(max_late=None)
    _run(stream, 100, _late_by(fraction, 100))
    # cycles 0..97 answered (the last two replies are not drained yet): all late
    assert verdicts == [LATE] * 98
    counters = stream.freshness.counters
    assert (counters.late, counters.missed) == (98, 0)
    assert stream.round_trip_ns == round((1 + fraction) * P)


def test_a_flag_any_reply_clears_would_call_it_on_time() -> None:
    """The defect of issue 23: the old rule, "a reply owed when the next frame
    goes out is a miss, any reply clears the debt", counts 1 miss in a run
    where every reply is late. The matching counts each one late."""
    owed, misses = False, 0
    replies = _late_by(0.5, 100)
    for k in range(100):
        if replies.get(k):
            owed = False
        if owed:
            misses += 1
        owed = True
    assert misses == 1
    stream, _ = _stream(max_late=None)
    _run(stream, 100, replies)
    assert stream.freshness.counters.late == 98 and stream.freshness.counters.missed == 0


def test_a_dropped_reply_is_one_miss_and_the_next_replies_stay_on_time() -> None:
    """The trap of a counter matched first come, first served: a dropped reply
    would make every later one look late. Old debts are written off by age."""
    stream, verdicts = _stream()
    _run(stream, 40, _on_time(0.3, 40, skip=frozenset({10, 20, 21})))
    assert verdicts.count(MISSED) == 3 and verdicts.count(LATE) == 0
    assert verdicts[10] == MISSED and verdicts[20:22] == [MISSED, MISSED]
    assert verdicts.count(ON_TIME) == 36  # 0..39 but the three, and the last (not drained yet)


def test_a_dropped_reply_of_a_late_device_is_one_miss_and_the_rest_stay_late() -> None:
    stream, verdicts = _stream(max_late=None)
    _run(stream, 60, _late_by(0.4, 60, skip=frozenset({30})))
    assert verdicts.count(MISSED) == 1 and verdicts[30] == MISSED
    assert verdicts.count(LATE) == 57 and verdicts.count(ON_TIME) == 0


def test_a_miss_is_known_when_a_late_reply_could_no_longer_come() -> None:
    # replies 0.3 P after their frame: the one to cycle 5's frame is missed at the
    # read of cycle 7, where the reply to cycle 6's frame is drained instead
    stream, verdicts = _stream()
    replies = _on_time(0.3, 10, skip=frozenset({5}))
    health = _run(stream, 7, replies)
    assert MISSED not in verdicts and health[-1] is Health.OK
    _run_one(stream, 7, replies)
    assert verdicts[5] == MISSED


def _run_one(stream: RxStream, k: int, replies: dict[int, list[int]]) -> None:
    for arrival in replies.get(k, []):
        stream.answer(arrival * US)
        stream.freshness.on_good_frame(k * P)
    stream.settle(k * P)


def test_replies_a_drain_coalesced_answer_the_frames_before() -> None:
    """A coalescing drain decodes the newest reply and counts the others: they
    arrived too, and answer the owed frames before it (late: a newer frame had
    gone out)."""
    stream, verdicts = _stream()
    _run(stream, 5, _on_time(0.3, 5))
    stream.owe(5 * P)
    stream.owe(6 * P)
    stream.answer(6 * P + 300 * US, 2)  # cycle 5's and cycle 6's replies, drained together
    assert verdicts[-2:] == [LATE, ON_TIME] and not stream.pending


def test_the_frames_of_one_cycle_are_none_of_them_newer_than_another() -> None:
    """An action and a command of one cycle owe two replies from the cycle's
    time: the first reply is not late because the command went out behind the
    action, drained apart or together."""
    for coalesced in (False, True):
        stream, verdicts = _stream()
        replies = _on_time(0.3, 5)
        _run(stream, 5, replies)
        _run_one(stream, 5, replies)  # cycle 4's reply
        stream.owe(5 * P, 2)  # cycle 5: an action and a command
        if coalesced:
            stream.answer(5 * P + 300 * US, 2)  # both replies, one drain, the newer decoded
        else:
            stream.answer(5 * P + 250 * US)
            stream.answer(5 * P + 300 * US)
        assert verdicts[-2:] == [ON_TIME, ON_TIME] and not stream.pending, coalesced
        stream.settle(6 * P)
        assert stream.freshness.counters.missed == stream.freshness.counters.late == 0


def test_a_cycles_frames_answered_after_the_next_cycles_went_out_are_late() -> None:
    stream, verdicts = _stream(max_late=None)
    stream.owe(0)
    stream.owe(P)
    stream.answer(P + P // 2)  # cycle 0's: 1.5 periods, after cycle 1's frame
    stream.owe(2 * P, 2)  # cycle 2: an action and a command
    stream.answer(2 * P + P // 2)  # cycle 1's
    stream.owe(3 * P)
    stream.answer(3 * P + P // 2)  # cycle 2's action's
    stream.answer(3 * P + P // 2 + 1)  # and its command's
    stream.owe(4 * P)
    stream.answer(4 * P + P // 2)  # cycle 3's
    assert verdicts == [LATE] * 5 and list(stream.pending) == [4 * P]


def test_a_device_that_never_answered_is_written_off_unknown_lag_frames_behind() -> None:
    stream, verdicts = _stream()
    _run(stream, 10, {})  # owed at reads 0..9; the judgement at read 9 keeps 3, then 9 is owed
    assert verdicts == [MISSED] * (10 - UNKNOWN_LAG - 2)
    assert len(stream.pending) == UNKNOWN_LAG + 2
    # it starts answering the newest frame in time: taken as that one's answer
    stream.answer(9 * P + 300 * US)
    assert verdicts[-UNKNOWN_LAG - 2:] == [MISSED] * (UNKNOWN_LAG + 1) + [ON_TIME]
    assert stream.round_trip_ns == 300 * US


def test_a_first_reply_after_its_own_frame_and_the_next_is_taken_in_order() -> None:
    """Before any reply, order decides: a device late from its start is late."""
    stream, verdicts = _stream(max_late=None)
    _run(stream, 10, _late_by(0.7, 10))
    assert verdicts == [LATE] * 8


def test_a_reply_before_a_newer_frame_went_out_answers_the_older_one() -> None:
    stream, verdicts = _stream()
    stream.owe(0)
    stream.owe(P)
    stream.answer(P - 1)  # arrived just before the second frame went out: on time
    assert verdicts == [ON_TIME] and list(stream.pending) == [P]


def test_a_withdrawn_frame_owes_nothing() -> None:
    stream, verdicts = _stream()
    stream.owe(0)
    stream.owe(P)
    assert stream.withdraw(P) and not stream.withdraw(2 * P)
    stream.answer(P + 300 * US)  # the first frame's reply, late only if a newer frame had left
    assert verdicts == [ON_TIME] and not stream.awaiting


# ---- the health policy --------------------------------------------------------------

def _drifting(trips: list[float]) -> dict[int, list[int]]:
    """The reply to cycle k's frame arrives ``trips[k]`` periods after it."""
    out: dict[int, list[int]] = {}
    for k, trip in enumerate(trips):
        arrival = (k + trip) * P
        drained = int(arrival // P) + 1  # by the first read after it arrived
        out.setdefault(drained, []).append(round(arrival / US))
    return out


def test_max_late_late_replies_in_a_row_make_the_stream_stale_and_in_time_ones_recover() -> None:
    """In time (0.3 of a period) for 20 cycles, then slower, cycle by cycle,
    to 1.5 periods: after the next command. The round trip is followed as it
    grows; the third late reply in a row makes the stream stale. Then quicker
    again: ok once recover_after (3) replies came in time."""
    up = [0.3 + 0.2 * i for i in range(1, 7)]  # 0.5 .. 1.5
    down = [1.5 - 0.2 * i for i in range(1, 7)]  # 1.3 .. 0.3
    trips = [0.3] * 20 + up + [1.5] * 20 + down + [0.3] * 20
    verdicts_expected = [ON_TIME if t < 1 else LATE for t in trips]
    stream, verdicts = _stream(max_late=3)
    health = _run(stream, len(trips), _drifting(trips))
    assert verdicts == verdicts_expected[:len(verdicts)]
    assert stream.freshness.counters.missed == 0
    first_late = verdicts.index(LATE)  # cycle 23's frame: 1.1 periods
    assert first_late == 23
    first_stale = health.index(Health.STALE, 3)
    assert first_stale == first_late + 2 + 2  # the third late reply is drained at read 27
    back = first_stale + health[first_stale:].index(Health.OK)
    last_late = len(verdicts) - 1 - verdicts[::-1].index(LATE)
    assert back == last_late + 1 + 3  # three replies in time drained after the last late one
    assert set(health[back:]) == {Health.OK}
    assert stream.freshness.counters.stale_events == 1 and stream.freshness.counters.recoveries == 1


def test_max_late_none_counts_late_replies_but_never_goes_stale_by_them() -> None:
    stream, _ = _stream(max_late=None)
    health = _run(stream, 50, _late_by(0.5, 50))
    assert set(health[4:]) == {Health.OK}
    assert stream.freshness.counters.late == 48


def test_late_replies_below_max_late_are_good_frames() -> None:
    """A device answering at 0.9 of a period, twice two replies at 1.1."""
    trips = [0.9] * 40
    for k in (10, 11, 20, 21):
        trips[k] = 1.1
    stream, verdicts = _stream(max_late=3)
    health = _run(stream, 40, _drifting(trips))
    assert set(health[3:]) == {Health.OK}
    assert stream.freshness.counters.late == 4 and stream.freshness.counters.missed == 0
    assert [k for k, v in enumerate(verdicts) if v == LATE] == [10, 11, 20, 21]


# ---- through the simulator -------------------------------------------------------------

def _late_config(channel: str, *, policy: str = "", latency_us: int = 1300) -> str:
    """One AK actuator on a 1 Mbit/s wire at 1 kHz whose reply leaves 1.3 ms
    (+ its parse and the wire) after its command: after the next command,
    before the one after."""
    return (
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000, sim: {{wire: true}}}}\n"
        "loop: {rate_hz: 1000}\n"
        "devices:\n"
        f"  - {{name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1, {policy}"
        f"sim: {{parse_time_us: 100, reply_latency_us: {latency_us}}}}}\n"
        "controller: {j1: {kind: hold}}\n"
        "simulate: true\n")


def _simulated(tmp_path: Path, registry: Registry, text: str, cycles: int,
               log: Path | None = None) -> dict[str, object]:
    config = tmp_path / "late.yaml"
    config.write_text(text, encoding="utf-8")
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    recorder = None
    try:
        app.open()
        if log is not None:
            recorder = Recorder(log, [b.name for b in app.spec.bus_specs],
                                stamp=lambda: clock.now_ns() / 1e9)
            recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(cycles=cycles)
        device = app.snapshot()["devices"]["m1"]
    finally:
        app.stop()
        if recorder is not None:
            recorder.close()
    return dict(device)


def test_a_simulated_device_late_by_less_than_a_period_is_late_every_cycle(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    device = _simulated(tmp_path, registry, _late_config(channel), 500)
    reply = device["streams"]["reply"]  # type: ignore[index]
    assert device["missed"] == 0
    assert device["late"] >= 500 - 3  # type: ignore[operator]  # the last ones not yet drained
    # send to arrival: the command's wire time, the parse, the latency, the reply's wire time
    assert 1.5e-3 < reply["round_trip_s"] < 2e-3
    # heard every cycle, but late: stale (max_late 3), not lost, from the start
    assert device["health"] == "stale" and device["stale_events"] == 1 and device["lost_events"] == 0


def test_max_late_null_keeps_a_late_device_ok_and_still_counts(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    device = _simulated(tmp_path, registry, _late_config(channel, policy="policy: {max_late: null}, "),
                        300)
    assert device["health"] == "ok" and device["late"] >= 300 - 3 and device["missed"] == 0  # type: ignore[operator]


def test_a_device_in_time_is_late_only_in_the_start_up(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    # 100 + 600 µs (+ the wire: about 970 µs): before the next command. At the
    # start the enable frame and the first command come back to back, and the
    # second reply is late; the backlog takes a few cycles to go
    config = tmp_path / "in_time.yaml"
    config.write_text(_late_config(channel, latency_us=600), encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    try:
        app.open()
        app.activate()
        app.loop.run(cycles=20)
        start = app.snapshot()["devices"]["m1"]
        app.loop.run(cycles=280)
        device = app.snapshot()["devices"]["m1"]
    finally:
        app.stop()
    assert 1 <= start["late"] <= 10 and start["missed"] == 0
    assert (device["late"], device["missed"], device["health"]) == (start["late"], 0, "ok")


def test_a_replay_counts_the_late_replies_of_the_live_run(
        tmp_path: Path, channel: str, registry: Registry,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "late.log"
    live = _simulated(tmp_path, registry, _late_config(channel), 400, log=log)
    assert main(["replay", str(log), str(tmp_path / "late.yaml"), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out.splitlines()[-1])["devices"]["m1"]
    assert (replayed["late"], replayed["missed"]) == (live["late"], live["missed"])
    assert replayed["stale_events"] == live["stale_events"] == 1
