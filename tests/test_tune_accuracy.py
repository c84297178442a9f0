"""The tune-accuracy benchmark (issue 23): its event model
(benchmarks/event_model.py, independent of canplug.sim) against cases worked
out by hand and against its own closed forms, and the script itself on a
tiny run. No timing is asserted; the script's figures are what it prints."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

import canplug

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_tuneacc_{name}", BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


em = _load("event_model")
D = em.DeviceLimits
US = 1000  # ns


def test_the_model_imports_nothing_of_canplug() -> None:
    text = (BENCHMARKS / "event_model.py").read_text(encoding="utf-8")
    assert "import canplug" not in text and "from canplug" not in text


@pytest.mark.parametrize(("data", "worst", "bits"), [(8, True, 135), (8, False, 111), (6, True, 115),
                                                     (0, True, 55)])
def test_frame_bits_follow_davis(data: int, worst: bool, bits: int) -> None:
    # g + 8s + 13 (+ floor((g + 8s - 1) / 4)), g = 34: DESIGN.md "Physical facts"
    assert em.frame_bits(data, worst_case=worst) == bits
    assert em.frame_bits(8, extended=True) == 54 + 64 + 13 + (54 + 64 - 1) // 4


def test_one_device_on_a_wire_by_hand() -> None:
    # command 135 µs on the wire, parse 150, latency 200, reply 135: 620 µs
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=200, fifo=2),))
    run = em.simulate(setup, 100, 0, cycles=3)
    assert [run.reply_at[(k, 0)] for k in range(3)] == [620 * US, 10_620 * US, 20_620 * US]
    assert run.residence_max_ns == 135 * US and run.late == run.missed == run.dropped == 0
    limit = em.max_rate_hz(setup, 0)
    assert limit.value == pytest.approx(1e6 / 620, abs=0.05)
    assert em.latency_rate_limit_hz(setup, 0) == pytest.approx(1e6 / 620)
    assert limit.fails_with and "late" in limit.fails_with[0]
    assert em.min_frame_timeout_us(setup, 1000, 0) == 135


def test_two_replies_contend_for_the_wire_by_hand() -> None:
    # c1 0-135, c2 135-270; parses end 285 and 420, replies ready 485 and 620;
    # r1 waits for nothing (485-620), r2 follows it (620-755)
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=200, fifo=2),) * 2)
    run = em.simulate(setup, 100, 0, cycles=2)
    assert run.reply_at[(0, 0)] == 620 * US and run.reply_at[(0, 1)] == 755 * US
    assert em.max_rate_hz(setup, 0).value == pytest.approx(1e6 / 755, abs=0.05)


def test_replies_win_arbitration_and_fill_the_bus_at_the_ceiling() -> None:
    # no firmware limits: c1 r1 c2 r2 ... (reply id 0 beats the next command), 8 x 135 µs
    setup = em.BusSetup((D(),) * 4)
    run = em.simulate(setup, 100, 0, cycles=1)
    assert [run.reply_at[(0, i)] for i in range(4)] == [270 * US, 540 * US, 810 * US, 1080 * US]
    assert em.bus_ceiling_hz(setup) == pytest.approx(1e6 / 1080)
    assert em.max_rate_hz(setup, 0).value == pytest.approx(em.bus_ceiling_hz(setup), abs=0.05)
    # canplug tune's ceiling: 70 % of the nominal bits, 8 x 111 a cycle
    assert em.load_ceiling_hz(setup) == pytest.approx(0.7e6 / 888)


def test_the_fifo_formula_matches_the_docs_worked_run() -> None:
    # docs/tuning.md: the elbow (third frame, p 180, FIFO 2) needs 90 µs, the wrist 80
    assert em.fifo_min_delay_us(180, 2, 2) == 90
    assert em.fifo_min_delay_us(120, 2, 3) == 80
    assert em.fifo_min_delay_us(300, 3, 2) == 0  # fewer frames before it than the FIFO holds


def test_a_software_fifo_of_3_with_5_devices_by_hand() -> None:
    # every frame costs a parse; the replies come long after the burst, so the
    # closed form holds: the fifth command needs 4d >= 2p, d >= 150 µs
    setup = em.BusSetup((D(parse_us=300, reply_latency_us=3000, fifo=3, accept_all=True),) * 5)
    assert em.burst_min_delay_us(setup) == 150
    assert em.simulate(setup, 100, 150, cycles=2).dropped == 0  # a parse end frees its slot first
    short = em.simulate(setup, 100, 149, cycles=2)
    assert short.drops["fifo"] == 2 and short.missed == 2  # the last device's command, each cycle
    limit = em.min_delay_us(setup, 100)
    assert limit.value == pytest.approx(150, abs=0.02)
    # what the others drop of each other's frames costs nothing and is counted apart
    assert em.simulate(setup, 100, 100, cycles=1).foreign_drops > 0


def test_a_converter_buffer_needs_poll_over_buffer_at_every_phase() -> None:
    conv = em.ConverterLimits(poll_us=930, buffer=3)
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=200, fifo=2),) * 4, converter=conv)
    assert em.converter_min_delay_us(conv, 4) == 310
    assert em.converter_min_delay_us(conv, 3) == 0
    # at 310 µs the fourth frame is a whole poll after the first: never in the same poll
    assert em.judge_point(setup, 100, 310, criterion="drops").ok
    # just below, a cycle that starts on a poll puts four frames in one: one is dropped
    below = em.simulate(setup, 100, 309.9, cycles=1, phase_ns=0)
    assert below.drops["buffer"] == 1
    assert em.simulate(setup, 100, 309.9, cycles=1, phase_ns=1 * US).dropped == 0
    assert not em.judge_point(setup, 100, 309.9, criterion="drops").ok
    assert em.min_delay_us(setup, 100).value == pytest.approx(310, abs=0.02)


def test_a_converter_round_trip_by_hand() -> None:
    # sent on a poll: waits the whole 930 µs; the reply is complete 620 µs after
    # that poll and reaches the host at the next: 1860 µs, 537.6 Hz
    conv = em.ConverterLimits(poll_us=930, buffer=3)
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=200, fifo=2),), converter=conv)
    run = em.simulate(setup, 100, 0, cycles=1, phase_ns=0)
    assert run.reply_at[(0, 0)] == 1860 * US and run.residence_max_ns == 1065 * US
    later = em.simulate(setup, 100, 0, cycles=1, phase_ns=1 * US)
    assert later.reply_at[(0, 0)] == 1860 * US  # the same polls, one µs less to wait
    assert em.converter_latency_rate_limit_hz(setup) == pytest.approx(1e6 / 1860)
    assert em.max_rate_hz(setup, 0).value == pytest.approx(1e6 / 1860, abs=0.05)
    assert em.min_frame_timeout_us(setup, 500, 0) == 1065


def test_a_plan_longer_than_the_period_overruns() -> None:
    # each frame a delay after the previous, across cycles too: 4 x 1000 µs per cycle
    setup = em.BusSetup((D(),) * 4)
    assert em.simulate(setup, 400, 1000, cycles=12).overruns > 0
    assert em.judge_point(setup, 250, 1000).ok
    limit = em.max_rate_hz(setup, 1000)
    assert limit.value == pytest.approx(250, abs=0.05)
    assert any("plan" in why for why in limit.fails_with)


def test_the_deadline_is_the_next_cycle_or_the_devices_own_next_command() -> None:
    # device 2's command goes 500 µs into the cycle, its reply 1120 µs in: late
    # for the next cycle (1000 µs), in time for its own next command (1500 µs)
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=200),) * 2)
    assert em.simulate(setup, 1000, 500, cycles=4).late_by_device == {1: 4}
    assert em.simulate(setup, 1000, 500, cycles=4, deadline="own").late == 0


def test_a_reply_always_late_by_less_than_a_period_is_late_every_cycle() -> None:
    # issue 23 item 1 from the model's side: a 720 µs round trip (135 + 150 +
    # 300 + 135) is in time at 1000 Hz; at 2000 Hz the reply is ready 585 µs in,
    # waits for the next command (500-635 µs on the wire) and is complete at
    # 770 µs: 270 µs late in every cycle, never missing
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=300),))
    assert em.simulate(setup, 1000, 0, cycles=10).late == 0
    late = em.simulate(setup, 2000, 0, cycles=10)
    # (the run's last reply has no next command to wait behind: 720 µs, 220 late)
    assert [late.reply_at[(k, 0)] - 500 * k * US for k in range(10)] == [770 * US] * 9 + [720 * US]
    assert late.late == 10 and late.missed == 0 and late.worst_lateness_ns == 270 * US


def test_the_start_up_is_judged_only_when_asked() -> None:
    # the enable frames go first, the first commands right behind them: a burst
    # twice a cycle's, whose replies come late in the first cycle
    setup = em.BusSetup((D(parse_us=150, reply_latency_us=1000, fifo=2),) * 4)
    steady = em.simulate(setup, 500, 0, cycles=6)
    started = em.simulate(setup, 500, 0, cycles=6, startup=True)
    assert steady.late == 0 and started.late > 0
    assert em.simulate(setup, 500, 0, cycles=6, startup=True, judge_from=3).late == 0


def test_the_script_runs_on_limits_of_its_own(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / "tune_accuracy.py"), "--name", "one", "--devices", "1",
         "--parse-us", "150", "--latency-us", "200", "--fifo", "2", "--clock", "sim",
         "--window", "0.2", "--no-points", "--keep", str(tmp_path / "kept")],
        cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    lines = result.stdout.splitlines()
    # the first line says which canplug was measured: the one these tests import
    assert str(Path(canplug.__file__).resolve().parent.parent) in lines[0], lines[0]
    summary = json.loads(lines[-1])
    assert summary["benchmark"] == "tune_accuracy"
    run = summary["presets"]["one"]["runs"][0]
    assert run["clock"] == "sim" and run["true"]["rate_physical_hz"] == pytest.approx(1e6 / 620, abs=0.05)
    assert {row["what"].split(" @")[0] for row in run["rows"]} == {"delay edge", "rate edge",
                                                                   "frame timeout"}
    kept = tmp_path / "kept"
    assert (kept / "one.yaml").is_file() and (kept / "one-0-sim.json").is_file()


def test_the_cpu_hogs_are_stopped(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its neighbours by name
    hogs = _load("tune_accuracy")
    with hogs.cpu_hogs(2) as pids:
        assert len(pids) == 2
        for pid in pids:
            os.kill(pid, 0)  # running
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
