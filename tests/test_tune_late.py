"""canplug tune after issue 23: late replies are a criterion, the start-up is
told apart by the cycle each frame was sent in, a start below the delay edge
searches up, the host's stalls are judged apart (and said when they limit),
the frame timeout is tuned and written, and a converter's poll phases are
swept under simulated time. The edges are checked against the independent
event model of benchmarks/event_model.py."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

from canplug import Registry
from canplug.cli import main
from canplug.tools import tune as tune_module
from canplug.tools.tune import Step, Tuner, TuneSettings, tune
from canplug.device_parts import LATE, MISSED, ON_TIME
from canplug.tools.tune_step import measure

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_tunelate_{name}", BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


em = _load("event_model")


def _config(channel: str, *, devices: int, parse_us: float, latency_us: float, fifo: int = 2,
            accept: str = "own", converter: str = "") -> str:
    lines = [f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, sim: {{rx_fifo: {fifo}, "
             f"parse_time_us: {parse_us}, reply_latency_us: {latency_us}, rx_accept: {accept}}}}}"
             for i in range(1, devices + 1)]
    sim = "{wire: true" + (f", converter: {converter}" if converter else "") + "}"
    return (f"bus: {{name: b, interface: virtual, channel: {channel}, bitrate: 1000000, sim: {sim}}}\n"
            "loop: {rate_hz: 1000}\n"
            "tx: {inter_frame_delay_us: 0, frame_timeout_ms: 1}\n"
            "devices:\n" + "\n".join(lines) + "\nsimulate: true\n")


def test_replies_late_by_less_than_a_period_set_the_rate_edge(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """Issue 23 item 1 in the tuner: four devices whose replies leave 2 ms
    after their command are late, not missed, above the true limit; the tune
    found +80 % over it while a late reply settled the next command's debt."""
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=4, parse_us=150, latency_us=2000), encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.5), fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    setup = em.BusSetup((em.DeviceLimits(parse_us=150, reply_latency_us=2000, fifo=2),) * 4)
    true = em.max_rate_hz(setup, rec.delay_us, start_hz=100, top_hz=1000).value
    assert true is not None
    assert abs(rec.rate_edge_hz - true) <= 0.05 * true, (rec.rate_edge_hz, true)
    assert "late" in rec.rate_limited_by
    above = [s for s in result.steps if s.phase == "rate" and s.rate_hz > rec.rate_edge_hz]
    assert above and all(s.late > 0 and s.missed == 0 for s in above)


def test_a_start_below_the_delay_edge_searches_up(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """Five devices filtering in software behind a FIFO of 3: the default start
    (no delay: a plan with no wait cannot overrun on its own) drops commands;
    the delay is searched up to the edge, which the event model puts at
    300 µs at 100 Hz."""
    config = tmp_path / "fifo3.yaml"
    config.write_text(_config(channel, devices=5, parse_us=300, latency_us=200, fifo=3,
                              accept="all"), encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.5), fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    first = result.steps[0]
    assert first.phase == "verify" and first.delay_us == 0 and not first.stable
    delays = [s.delay_us for s in result.steps if s.phase == "delay"]
    assert delays[:3] == [50, 100, 200]  # up from 0, doubling, then bisection
    setup = em.BusSetup((em.DeviceLimits(parse_us=300, reply_latency_us=200, fifo=3,
                                         accept_all=True),) * 5)
    true = em.min_delay_us(setup, 100.0, start_us=1000.0).value
    assert true is not None and abs(rec.delay_edge_us - true) <= 0.05 * true, (rec.delay_edge_us, true)
    assert rec.delay_edge_found and rec.delay_us >= true


def test_the_start_up_is_judged_by_the_cycle_each_frame_was_sent_in(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """Near the rate edge the start-up's burst leaves a backlog for tens of
    cycles: the steps leave it out (their warm-up), up to a fifth of the
    window; the misses and late replies of the frames sent in it are shown."""
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=4, parse_us=150, latency_us=2000), encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.5, max_rate_hz=360), fake_clock=True)
    steps = [s for s in result.steps if s.phase == "rate" and s.stable]
    assert steps and all(s.warmup_cycles >= 2 for s in steps)
    long = max(steps, key=lambda s: s.warmup_cycles)
    assert long.warmup_cycles > 2 and long.startup_late > 0 and long.late == 0


def test_start_delay_zero_is_accepted(tmp_path: Path, channel: str,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=2, parse_us=50, latency_us=100), encoding="utf-8")
    assert main(["tune", str(config), "--fast", "--window", "0.2", "--start-delay", "0",
                 "--max-rate", "200", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["start"]["delay_us"] == 0 and data["steps"][0]["delay_us"] == 0


def test_the_frame_timeout_is_tuned_confirmed_and_written(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=4, parse_us=150, latency_us=2000), encoding="utf-8")
    assert main(["tune", str(config), "--fast", "--window", "0.3", "--write"]) == 0
    out = capsys.readouterr().out
    data = yaml.safe_load(config.read_text(encoding="utf-8"))
    timeout = data["tx"]["frame_timeout_ms"]
    assert f"tx.frame_timeout_ms = {timeout:g}" in out and "tx.frame_timeout_ms" in out
    assert "timeout " in out  # the row of the step that checked it
    # the model's longest time from a command's send until it is on the wire, at
    # the recommendation, with the margin
    setup = em.BusSetup((em.DeviceLimits(parse_us=150, reply_latency_us=2000, fifo=2),) * 4)
    truth_us = em.min_frame_timeout_us(setup, data["loop"]["rate_hz"],
                                       data["tx"]["inter_frame_delay_us"])
    assert timeout * 1e3 >= truth_us * 1.25 - 10


def test_the_summary_says_how_to_apply_it(tmp_path: Path, channel: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=2, parse_us=50, latency_us=100), encoding="utf-8")
    assert main(["tune", str(config), "--fast", "--window", "0.2", "--max-rate", "200"]) == 0
    assert f"not written: --write puts these values into {config}" in capsys.readouterr().out


def test_an_exact_clock_would_meet_a_converter_at_one_phase_the_tune_sweeps_them(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """Issue 23 item 4: 100 Hz against a 1 ms USB poll meets the polls at one
    phase only under an exact clock, where 4 frames 170 µs apart fit a 3-frame
    buffer by luck. The tune drifts the converter's clock by a poll per
    window (drift_ppm) so its steps meet every phase: the edge is the
    model's, poll / buffer; with the drift set to 0 by hand it is not."""
    converter = "{poll_interval_us: 1000, buffer: 3}"
    config = tmp_path / "conv.yaml"
    config.write_text(_config(channel, devices=4, parse_us=150, latency_us=200,
                              converter=converter), encoding="utf-8")
    settings = TuneSettings(window_s=1.0, max_rate_hz=120, tune_frame_timeout=False)
    rec = tune(config, registry, settings, fake_clock=True).recommendation
    assert rec is not None
    assert 1000 / 3 <= rec.delay_edge_us <= 1.03 * 1000 / 3
    exact = tmp_path / "exact.yaml"
    exact.write_text(config.read_text(encoding="utf-8").replace(
        "buffer: 3}", "buffer: 3, drift_ppm: 0}"), encoding="utf-8")
    rec_exact = tune(exact, registry, settings, fake_clock=True).recommendation
    # one phase, a lucky one at some delays below the edge: not the edge, or no answer
    assert rec_exact is None or not 1000 / 3 <= rec_exact.delay_edge_us <= 1.03 * 1000 / 3


# ---- the host's stalls ------------------------------------------------------------------


class _Stream:
    def __init__(self) -> None:
        self.kind = "reply"


class _Device:
    def __init__(self, name: str) -> None:
        self.name = name
        self.streams = [_Stream()]


class _Cycle:
    def __init__(self, start_ns: int, overran: bool = False) -> None:
        self.start_ns = start_ns
        self.overran = overran
        self.events = 0
        self.unsent = (0,)


class _Recorded:
    """What tune_step.Recorder holds, written by hand."""

    def __init__(self, starts: list[int], verdicts: list[tuple[int, str]]) -> None:
        self.devices = [_Device("m1")]
        self.cycles = [_Cycle(s) for s in starts]
        self.verdicts = [(0, sent, verdict) for sent, verdict in verdicts]


P = 1_000_000


def test_replies_the_host_gave_less_than_a_period_are_its_own() -> None:
    """Cycle 10 starts 0.8 ms late and cycle 11 on time: the reply to cycle
    10's frame had 0.2 ms, and came late; that is the host's stall, judged
    apart, not the device's."""
    starts = [k * P for k in range(30)]
    starts[10] += 800_000
    verdicts = [(s + 1000, ON_TIME) for s in starts]
    verdicts[10] = (starts[10] + 1000, LATE)
    verdicts[20] = (starts[20] + 1000, MISSED)  # the device's own
    window = measure(_Recorded(starts, verdicts), P, window_cycles=28, host_stalls=True)  # type: ignore[arg-type]
    tally = window.tallies["m1"]
    assert (tally.host_late, tally.late, tally.missed) == (1, 0, 1)
    assert window.host_stalls >= 1
    exact = measure(_Recorded(starts, verdicts), P, window_cycles=28, host_stalls=False)  # type: ignore[arg-type]
    assert (exact.tallies["m1"].late, exact.host_stalls) == (1, 0)  # a fake clock: no stall


def test_a_residence_in_the_host_s_stall_is_its_own() -> None:
    """Issue 23, the frame timeout on a busy host: a catch-up after a stall
    sends a cycle's commands into the last one's replies, and a command
    waits on the wire far longer than the TX path ever makes it wait. The
    residences of frames sent in the host's stalls are kept apart."""
    starts = [k * P for k in range(30)]
    starts[10] += 800_000
    verdicts = [(s + 1000, ON_TIME) for s in starts]
    residences = [(s + 1000, 300_000) for s in starts]
    residences[10] = (starts[10] + 1000, 1_100_000)  # the catch-up's frame
    window = measure(_Recorded(starts, verdicts), P, window_cycles=28, host_stalls=True,  # type: ignore[arg-type]
                     residences=residences)
    assert window.residence_max_ns == 300_000 and window.residence_stalled_max_ns == 1_100_000
    exact = measure(_Recorded(starts, verdicts), P, window_cycles=28, host_stalls=False,  # type: ignore[arg-type]
                    residences=residences)
    assert exact.residence_max_ns == 1_100_000 and exact.residence_stalled_max_ns is None
    assert measure(_Recorded(starts, verdicts), P, window_cycles=28,  # type: ignore[arg-type]
                   host_stalls=True).residence_max_ns is None


def test_a_host_that_cannot_hold_its_loop_is_named(
        tmp_path: Path, channel: str, registry: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    """On the real clock the host's overruns are its own: the devices, judged
    over the cycles it met, still give their edges; when it overran at every
    rate tried, the tune names it and gives the devices' edges. When it
    stalled in most cycles at the start, nothing can be judged: it says so
    at once."""
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=2, parse_us=50, latency_us=100), encoding="utf-8")
    stalls = [False]

    def busy(self: Tuner, step: Step) -> None:
        step.cycles, step.commands, step.overruns, step.period_max_us = 100, 200, 30, 21_000.0
        step.worst_missed_ratio = step.worst_late_ratio = 0.0
        step.failed, step.failures = ["overruns"], ["overruns 30.00 % > 1 %"]
        if stalls[0]:
            step.host_stalls = 60
            step.failed.append("host")
            step.failures.append("host: 60 of 100 cycles stalled")

    monkeypatch.setattr(Tuner, "_run_step", busy)
    settings = TuneSettings(window_s=0.1, retries=0, max_rate_hz=400)
    result = Tuner(config, registry, settings).run()
    assert result.recommendation is None and result.host_limited
    assert result.reason is not None and result.reason.startswith(
        "the host is the limit: its loop overran at every rate tried")
    assert result.device_edges is not None and result.device_edges["rate_edge_hz"] == 400
    stalls[0] = True
    result = Tuner(config, registry, settings).run()
    assert result.host_limited and len(result.steps) == 1
    assert result.reason is not None and result.reason.startswith(
        "the host is the limit: at the starting point (100 Hz, 0 µs)")
    assert "21.0 ms against 10.0 ms" in result.reason


def test_a_rate_the_host_cannot_hold_is_lowered_to_the_one_it_held(
        tmp_path: Path, channel: str, registry: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "late.yaml"
    config.write_text(_config(channel, devices=2, parse_us=50, latency_us=100), encoding="utf-8")

    def host_bound(self: Tuner, step: Step) -> None:
        step.cycles, step.commands = 100, 200
        step.worst_missed_ratio = step.worst_late_ratio = 0.0
        if step.rate_hz > 300:
            step.overruns, step.period_max_us = 20, 9_000.0
            step.failed, step.failures = ["overruns"], ["overruns 20.00 % > 1 %"]

    monkeypatch.setattr(Tuner, "_run_step", host_bound)
    settings = TuneSettings(window_s=0.1, retries=0, tune_frame_timeout=False, max_rate_hz=1000)
    result = Tuner(config, registry, settings).run()
    rec = result.recommendation
    assert rec is not None and rec.host_limited and rec.confirmed
    assert rec.rate_edge_hz == 1000  # the devices held every rate over the cycles the host met
    assert rec.host_ceiling_hz is not None and 300 < rec.host_ceiling_hz
    assert rec.rate_hz <= 300  # the highest rate the host held
    assert any(n.startswith("the host limits the rate") for n in rec.notes)


def test_the_edge_search_is_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 25 item 5: one stepping-then-bisecting search serves the delay,
    down and up, and the rate."""
    source = Path(tune_module.__file__).read_text(encoding="utf-8")
    assert source.count("def _edge(") == 1 and source.count("self._edge(") == 3
    assert source.count("while (mid := between(") == 1


def _step(value: float, stable: bool) -> Step:
    step = Step(1, "delay", 100, value, 0.1)
    if not stable:
        step.failed = ["missed"]
    return step


@pytest.mark.parametrize(("edge", "start", "up"), [(37.0, 1000.0, False), (37.0, 0.0, True),
                                                   (612.0, 0.0, True)])
def test_the_edge_search_finds_an_edge_from_either_side(edge: float, start: float, up: bool,
                                                        tmp_path: Path) -> None:
    tuner: Any = Tuner(tmp_path / "none.yaml", Registry())  # type: ignore[call-arg]
    ran: list[float] = []

    def test(value: float) -> Step:
        ran.append(value)
        return _step(value, value >= edge)

    first = _step(start, start >= edge)
    step_to = (lambda d: tuner._delay_up(d, 5000.0)) if up else tuner._delay_down
    found = tuner._edge(start, first, test, step_to, tuner._delay_between)
    assert found.good is not None and found.bad is not None
    assert found.bad < edge <= found.good <= edge * 1.02 + 1


def _paced_step(step: Step, *, device_edge_us: float, host_gap_us: float) -> None:
    """A step of a host that cannot space frames closer than ``host_gap_us``
    (preempted: every gap of a plan asked closer is stretched to it), of
    devices that fail below ``device_edge_us`` of real spacing."""
    step.cycles, step.commands = 100, 400
    step.worst_missed_ratio = step.worst_late_ratio = 0.0
    if step.delay_us:
        achieved = max(step.delay_us, host_gap_us)
        stretched = achieved - step.delay_us > max(50.0, 0.1 * step.delay_us)
        step.pacing_gaps = 300
        step.pacing_slow_ratio = step.pacing_plans_slow_ratio = 1.0 if stretched else 0.0
        step.pacing_gap_p50_us = step.pacing_gap_p90_us = achieved
    else:
        achieved = 0.0  # no delay: a burst, nothing to pace
    if achieved < device_edge_us:
        step.worst_missed_ratio = 0.5
        step.failed, step.failures = ["missed"], ["missed 50.00 % > 0.1 % (m1)"]


def test_a_delay_the_host_did_not_pace_does_not_vouch_for_it(
        tmp_path: Path, channel: str, registry: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 23, the busy host: at a delay below the devices' edge the steps
    held because the host spaced the frames wider than asked (its wake-ups
    late), so the devices never saw the asked delay. Such a step does not
    vouch for its delay: the edge is where the host paced and the devices
    held, and the host is named as what limits it, with the gap it
    achieved."""
    config = tmp_path / "fifo.yaml"
    config.write_text(_config(channel, devices=4, parse_us=50, latency_us=100), encoding="utf-8")
    settings = TuneSettings(window_s=0.1, retries=0, tune_frame_timeout=False, max_rate_hz=200)

    def slow_host(self: Tuner, step: Step) -> None:
        _paced_step(step, device_edge_us=300.0, host_gap_us=320.0)

    monkeypatch.setattr(Tuner, "_run_step", slow_host)
    result = Tuner(config, registry, settings).run()
    rec = result.recommendation
    assert rec is not None, result.reason
    held_unpaced = [s for s in result.steps if s.phase == "delay" and s.stable and not s.paced]
    assert held_unpaced and all(s.delay_us < rec.delay_edge_us for s in held_unpaced)
    # not the 200 µs the stretched gaps showed stable: at most the tolerance (50 µs) below
    # the spacing the host achieved, and the bisection's 2 %
    assert rec.delay_edge_us >= (320 - 50) * 0.98
    assert rec.delay_host_limited and rec.delay_host_gap_us == 320.0
    assert rec.delay_us >= rec.delay_edge_us
    assert any(n.startswith("the host limits the delay: at ") for n in rec.notes)
    assert result.device_edges is not None and result.device_edges["delay_host_limited"]

    def quiet_host(self: Tuner, step: Step) -> None:
        _paced_step(step, device_edge_us=300.0, host_gap_us=0.0)

    monkeypatch.setattr(Tuner, "_run_step", quiet_host)
    quiet = Tuner(config, registry, settings).run().recommendation
    assert quiet is not None and not quiet.delay_host_limited and quiet.delay_host_gap_us is None
    assert abs(quiet.delay_edge_us - 300) <= 0.02 * 300 + 1  # the devices' own edge
    assert not any("limits the delay" in n for n in quiet.notes)


def test_the_summary_names_the_host_of_the_delay(
        tmp_path: Path, channel: str, registry: Registry, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "fifo.yaml"
    config.write_text(_config(channel, devices=4, parse_us=50, latency_us=100), encoding="utf-8")

    def slow_host(self: Tuner, step: Step) -> None:
        _paced_step(step, device_edge_us=300.0, host_gap_us=320.0)

    monkeypatch.setattr(Tuner, "_run_step", slow_host)
    assert main(["tune", str(config), "--window", "0.1", "--max-rate", "200"]) == 0
    out = capsys.readouterr().out
    assert "the host is the limit of the delay: below the delay edge it did not space the " \
           "frames as asked (median gap 320 µs)" in out
    assert "note: the host limits the delay: at " in out


def test_a_host_that_paces_no_delay_the_devices_held_is_named(
        tmp_path: Path, channel: str, registry: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    """The host stretched every gap up to the largest delay tried: the devices
    held only there, nothing was verified at its delay, and the host is the
    answer."""
    config = tmp_path / "fifo.yaml"
    config.write_text(_config(channel, devices=4, parse_us=50, latency_us=100), encoding="utf-8")

    def hopeless(self: Tuner, step: Step) -> None:
        _paced_step(step, device_edge_us=300.0, host_gap_us=1e6)

    monkeypatch.setattr(Tuner, "_run_step", hopeless)
    settings = TuneSettings(window_s=0.1, retries=0, tune_frame_timeout=False, max_rate_hz=200,
                            max_delay_us=800)
    result = Tuner(config, registry, settings).run()
    assert result.recommendation is None and result.host_limited
    assert result.reason is not None and result.reason.startswith(
        "the host is the limit: the devices held at 100 Hz only where the host did not pace")


def test_a_fake_clock_steps_gaps_are_exact(tmp_path: Path, channel: str, registry: Registry) -> None:
    """Under simulated time the host paces exactly: every step that measured
    gaps is paced, and no delay is the host's."""
    config = tmp_path / "fifo3.yaml"
    config.write_text(_config(channel, devices=5, parse_us=300, latency_us=200, fifo=3,
                              accept="all"), encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.3, tune_frame_timeout=False),
                  fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    measured = [s for s in result.steps if s.pacing_gaps]
    assert measured and all(s.paced and s.pacing_slow_ratio == 0 for s in measured)
    assert all(s.pacing_gap_p90_us == s.delay_us for s in measured)
    assert not rec.delay_host_limited
