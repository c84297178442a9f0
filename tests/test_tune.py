"""``canplug tune``: the article's tuning procedure against simulated firmware
with known limits, under a FakeClock (exact, no real time); the
recommendation written into a copy of the configuration and run; the CLI's
table, ``--json``, ``--write``, ``--plot`` and signals. No timing is
asserted: step counts and simulated time are."""

from __future__ import annotations

import json
import time
import math
import os
import shutil
import signal
import sys
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from canplug import FakeClock, Registry
from canplug.cli import main
from canplug.tools.tune import (WARMUP_CYCLES, Criteria, Step, Tuner, TuneObserver, TuneSettings,
                                judge, tune)
from canplug.tools.tune_config import update_config_text, write_recommendation

from conftest import EXAMPLES

ARM4 = EXAMPLES / "arm4.yaml"
ENTER, EXIT = bytes.fromhex("FFFFFFFFFFFFFFFC"), bytes.fromhex("FFFFFFFFFFFFFFFD")


def _soft_filter_config(channel: str, parse_us: float, devices: int = 4, *,
                        latency_us: float = 2000) -> str:
    """``devices`` actuators whose firmware filters in software (``rx_accept:
    all``: every frame on the bus, its own or not, costs a parse) behind a
    2-frame RX FIFO. The reply latency is long, so that the replies come
    after a cycle's commands are parsed and only the commands compete."""
    lines = [f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, sim: {{rx_fifo: 2, "
             f"parse_time_us: {parse_us}, reply_latency_us: {latency_us}, rx_accept: all}}}}"
             for i in range(1, devices + 1)]
    return (f"bus: {{name: b, interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
            "loop: {rate_hz: 1000}\n"
            "tx: {inter_frame_delay_us: 0}\n"
            "devices:\n" + "\n".join(lines) + "\nsimulate: true\n")


def true_delay_limit(parse_us: float, frames: int, fifo: int = 2) -> float:
    """The smallest inter-frame delay at which a FIFO of ``fifo`` frames
    (the one being parsed included), parsing one frame per ``parse_us``, takes
    a burst of ``frames`` frames without a drop.

    Frame k (k = 0, 1, ...) arrives at k*d. While d < p the parses run back to
    back from t = 0 and end at p, 2p, ...; by the time frame k arrives,
    floor(k*d/p) have ended (a parse that ends as a frame arrives frees its
    slot first), so the FIFO holds k - floor(k*d/p) frames and refuses frame
    k when that is >= ``fifo``, i.e. when k*d < (k - fifo + 1) * p. The bound
    (k - fifo + 1) / k * p grows with k, so the last frame, k = frames - 1,
    decides: d* = p * (frames - fifo) / (frames - 1). (At d >= p every parse
    ends before the next frame arrives: no drop.)

    With ``rx_accept: all`` every device's FIFO sees every command of a
    cycle, ``frames`` = the number of devices; all devices parse alike, so
    the last device drops its own command below d* and its reply is missed.
    (The first cycle follows the enable frames, a burst of twice as many
    frames: its last command is dropped up to p * (2n - 2) / (2n - 1), but
    the enable frame's reply answers for it, so the host misses no reply:
    not a limit the host can see.)"""
    return parse_us * (frames - fifo) / (frames - 1)


def _run_fixed(path: Path, registry: Registry, seconds: float, *,
               warmup: int = 0) -> dict[str, Any]:
    """Run the engine on ``path`` for ``seconds`` of simulated time; the
    snapshot, with ``startup_missed`` per device: what its first ``warmup``
    cycles missed (the enable frames and the first commands, back to back)."""
    from canplug.app import build_app

    from canplug.tools.tune import counters

    app = build_app(path, registry, clock=FakeClock())
    try:
        app.start()
        app.loop.run(cycles=warmup)
        early = {d.name: d.missed for d in app.system.devices}
        baseline = counters(app)
        app.loop.run(duration_s=seconds)
        snapshot = app.snapshot()
    finally:
        app.stop()
    for name, device in snapshot["devices"].items():
        device["startup_missed"] = early[name]
    snapshot["baseline"] = baseline
    return snapshot


def _missed(snapshot: dict[str, Any], *, steady: bool = False) -> int:
    """Replies missed, all devices (``steady``: those of the start-up left out)."""
    return sum(d["missed"] - (d["startup_missed"] if steady else 0)
               for d in snapshot["devices"].values())


# ---- the recommendation against known limits -----------------------------------


@pytest.mark.parametrize("parse_us", [100, 150, 300])
def test_the_recommended_delay_lands_within_10_percent_of_the_firmware_limit(
        parse_us: float, tmp_path: Path, channel: str, registry: Registry) -> None:
    limit = true_delay_limit(parse_us, frames=4)
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, parse_us), encoding="utf-8")
    # the derivation, checked against the model itself: at the limit no reply
    # is missed, 5 % below it replies are (after the start-up, whose burst of
    # enable frames and first commands loses a command up to p (2n-2)/(2n-1);
    # its miss is known two reads later)
    for delay, expect_missed in ((limit, False), (0.95 * limit, True)):
        text = _soft_filter_config(channel, parse_us).replace(
            "inter_frame_delay_us: 0", f"inter_frame_delay_us: {delay:.4f}").replace(
            "rate_hz: 1000", "rate_hz: 100")
        fixed = tmp_path / "fixed.yaml"
        fixed.write_text(text, encoding="utf-8")
        snapshot = _run_fixed(fixed, registry, 0.3, warmup=WARMUP_CYCLES + 3)
        assert (_missed(snapshot, steady=True) > 0) is expect_missed, delay

    result = tune(config, registry, TuneSettings(window_s=0.5), fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    assert rec.confirmed and rec.delay_edge_found
    assert rec.delay_us == math.ceil(rec.delay_edge_us * rec.margin)
    # margin accounted for: the recommendation over the margin is the edge found
    assert abs(rec.delay_us / rec.margin - limit) <= 0.1 * limit, (rec.delay_us, limit)
    assert rec.delay_us >= limit  # on the safe side
    # below the recommendation steps failed by missed replies: the edge was measured
    assert any("missed" in s.failed and s.delay_us < limit for s in result.steps)
    assert all(s.stable for s in result.steps if s.phase == "delay" and s.delay_us >= limit)


def test_arm4_tunes_in_bounded_steps_and_its_recommendation_runs_60_s_without_a_miss(
        tmp_path: Path, registry: Registry) -> None:
    """``canplug tune examples/arm4.yaml`` under simulated time (its wall time is
    measured by hand, docs/tuning.md): a bounded number of steps and of simulated
    seconds; the recommendation written into a copy runs 60 s with no missed reply."""
    result = tune(ARM4, registry, fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    assert rec.confirmed
    assert len(result.steps) <= 40
    assert result.loop_time_s <= 60.0
    assert "load" in rec.rate_limited_by  # 4 x 2 frames a cycle: the bus fills first
    confirm = [s for s in result.steps if s.phase == "confirm"][-1]
    assert confirm.load_percent is not None and confirm.load_percent <= 70.0

    copy = tmp_path / "arm4.yaml"
    shutil.copy(ARM4, copy)
    write_recommendation(copy, result, _spec(copy))
    spec = _spec(copy)
    assert spec.loop.rate_hz == rec.rate_hz and spec.tx.inter_frame_delay_us == rec.delay_us
    snapshot = _run_fixed(copy, registry, 60.0)
    assert snapshot["loop"]["cycles"] >= 60 * rec.rate_hz - 1
    assert _missed(snapshot) == 0
    assert all(d["stale_events"] == 0 and d["health"] == "ok" for d in snapshot["devices"].values())


def _spec(path: Path) -> Any:
    from canplug.config import load_config

    return load_config(path)


def test_per_device_command_rates_are_tuned_as_divisors_of_the_loop_rate(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    text = _soft_filter_config(channel, 50, latency_us=100).replace(
        "node_id: 1,", "node_id: 1, command_rate_hz: 100,").replace(
        "node_id: 2,", "node_id: 2, command_rate_hz: 100,")
    config = tmp_path / "rates.yaml"
    config.write_text(text, encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.3), fake_clock=True)
    rec = result.recommendation
    assert rec is not None, result.reason
    assert rec.rate_key == "devices[].command_rate_hz" and rec.devices == ["m1", "m2"]
    assert all(1000 / s.rate_hz == round(1000 / s.rate_hz) for s in result.steps)
    write_recommendation(config, result, _spec(config))
    spec = _spec(config)
    assert spec.loop.rate_hz == 1000  # the loop keeps its rate
    assert [d.command_rate_hz for d in spec.devices] == [rec.rate_hz, rec.rate_hz, None, None]


# ---- the criteria and the start -------------------------------------------------


def test_a_device_that_does_not_answer_fails_the_verification(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    text = _soft_filter_config(channel, 50, devices=2, latency_us=100).replace(
        "node_id: 2, sim: {", "node_id: 2, sim: {silent: [[0.0, 100.0]], ")
    config = tmp_path / "silent.yaml"
    config.write_text(text, encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.2), fake_clock=True)
    assert result.recommendation is None
    step = result.steps[0]
    # every reply missed but the last commands', still owed when the window ends
    assert step.phase == "verify" and step.worst_device == "m2" and step.unhealthy == ["m2"]
    assert step.failed == ["missed", "stale"]
    assert step.reply_ratio is not None and step.reply_ratio < 0.1
    # a start below a FIFO's delay edge fails too: the delay is searched up, in
    # vain (at most the delay where a cycle's frames span half the period)
    assert [s.phase for s in result.steps[1:]] == ["delay"] * (len(result.steps) - 1)
    assert all(s.worst_device == "m2" and "missed" in s.failed for s in result.steps)
    assert result.steps[-1].delay_us == 5000  # 2 frames, half of 10 ms
    assert result.reason is not None and result.reason.startswith("no delay from 0 to 5000 µs")
    assert "(m2)" in result.reason and "powered and wired" in result.reason


def test_frames_a_plan_cannot_send_within_the_period_count_as_missed(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """Blocking TX: 8 frames 2 ms apart would take 14 ms of a 10 ms period;
    what would pass the period is skipped (unsent), and counts as missed. (The
    configured 1 kHz does not fit the bus: the tune starts at 100 Hz anyway.)
    Who lost a frame goes first next cycle, so the loss goes round the devices."""
    config = tmp_path / "long.yaml"
    config.write_text(_soft_filter_config(channel, 10, devices=8, latency_us=10), encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.2, start_delay_us=2000),
                  fake_clock=True)
    first = result.steps[0]
    assert "missed" in first.failed and first.missed >= first.commands // 4
    assert result.recommendation is None


def test_a_device_that_falls_silent_fails_by_stale_events(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    text = _soft_filter_config(channel, 10, devices=2, latency_us=10).replace(
        "node_id: 1, sim: {", "node_id: 1, sim: {silent: [[0.1, 0.2]], ")
    config = tmp_path / "stale.yaml"
    config.write_text(text, encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.4), fake_clock=True)
    first = result.steps[0]
    assert "stale" in first.failed and first.stale_events >= 1 and not first.unhealthy


def test_each_criterion_has_its_threshold(tmp_path: Path, channel: str, registry: Registry) -> None:
    """judge() on a real run's snapshot, its counters then set by hand."""
    config = tmp_path / "base.yaml"
    config.write_text(_soft_filter_config(channel, 10, devices=2, latency_us=10).replace(
        "rate_hz: 1000", "rate_hz: 200"), encoding="utf-8")
    snapshot = _run_fixed(config, registry, 0.5, warmup=5)
    baseline = snapshot["baseline"]  # the start-up's counters: the enable's reply is late
    assert snapshot["loop"]["cycles"] - baseline["loop"]["cycles"] == 100

    def judged(criteria: Criteria, **loop: int) -> Step:
        snap = json.loads(json.dumps(snapshot))
        snap["loop"].update(loop)
        step = Step(1, "rate", 200, 0, 0.5)
        judge(step, snap, criteria, {"b": 70.0}, baseline=baseline)
        return step

    assert judged(Criteria()).stable
    assert judged(Criteria(), overruns=1).stable  # 1 % of cycles: at the threshold
    assert judged(Criteria(), overruns=2).failed == ["overruns"]
    assert judged(Criteria(max_overrun_ratio=0.05), overruns=5).stable
    load = snapshot["buses"]["b"]["load_percent_measured"]
    assert judged(Criteria(max_load_percent=load * 0.9)).failed == []  # ceilings are given per bus
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snapshot, Criteria(), {"b": load * 0.9}, baseline=baseline)
    assert step.failed == ["load"] and "(bus b)" in step.failures[0]
    snap = json.loads(json.dumps(snapshot))
    snap["devices"]["m2"]["missed"] += 1
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snap, Criteria(), {"b": 70.0}, baseline=baseline)
    assert step.failed == ["missed"] and step.worst_device == "m2"  # 1 of 100 > 0.1 %
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snap, Criteria(max_missed_ratio=0.01), {"b": 70.0}, baseline=baseline)
    assert step.stable
    snap["devices"]["m1"]["late"] += 1
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snap, Criteria(max_missed_ratio=0.01), {"b": 70.0}, baseline=baseline)
    assert step.failed == ["late"] and step.worst_late_device == "m1"
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snap, Criteria(max_missed_ratio=0.01, max_late_ratio=0.01), {"b": 70.0},
          baseline=baseline)
    assert step.stable
    snap["devices"]["m1"]["stale_events"] += 1
    step = Step(1, "rate", 200, 0, 0.5)
    judge(step, snap, Criteria(max_missed_ratio=0.01, max_late_ratio=0.01), {"b": 70.0},
          baseline=baseline)
    assert step.failed == ["stale"]


def test_a_load_ceiling_bounds_the_rate_without_the_margin(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """8 frames of 111 bits a cycle: 30 % of 1 Mbit/s is reached at 338 Hz."""
    config = tmp_path / "load.yaml"
    config.write_text(_soft_filter_config(channel, 10, latency_us=10), encoding="utf-8")
    settings = TuneSettings(window_s=0.2, criteria=Criteria(max_load_percent=30))
    result = tune(config, registry, settings, fake_clock=True)
    rec = result.recommendation
    assert rec is not None and rec.rate_limited_by == ["load"]
    assert rec.rate_hz == rec.rate_edge_hz  # the ceiling is a bound of its own
    assert 300 < rec.rate_hz <= 338


def test_a_recommendation_that_fails_its_confirmation_is_lowered_then_given_up(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """A device silent from 0.8 s to 0.9 s of each run: the 0.5 s steps never
    see it, the 1.5 s confirmation always does."""
    text = _soft_filter_config(channel, 10, devices=2, latency_us=10).replace(
        "node_id: 2, sim: {", "node_id: 2, sim: {silent: [[0.8, 0.9]], ")
    config = tmp_path / "late.yaml"
    config.write_text(text, encoding="utf-8")
    result = tune(config, registry, TuneSettings(window_s=0.5, confirm_s=1.5, max_rate_hz=400),
                  fake_clock=True)
    confirms = [s for s in result.steps if s.phase == "confirm"]
    assert len(confirms) == 3 and not any(s.stable for s in confirms)
    # stable up to --max-rate: recommended as is, then lowered by the margin twice
    assert [s.rate_hz for s in confirms] == [400, 320, 256]
    assert all(s.stable for s in result.steps if s.phase != "confirm")
    assert result.recommendation is None
    assert result.reason is not None
    assert result.reason.startswith("the recommendation did not hold for 1.5 s at 400 Hz (")
    assert "nor at 320 Hz" in result.reason and "nor at 256 Hz" in result.reason


def test_the_start_up_is_shown_not_judged(tmp_path: Path, channel: str, registry: Registry) -> None:
    """Soft-filtering firmware at 125 µs: the enable frames, their replies and
    the first commands arrive together and one reply of the first cycle is
    lost; the steady state that follows loses none."""
    text = (EXAMPLES / "arm4_soft_filter.yaml").read_text(encoding="utf-8")
    config = tmp_path / "soft.yaml"
    config.write_text(text.replace("channel: canplug-arm4-soft", f"channel: {channel}"),
                      encoding="utf-8")
    settings = TuneSettings(window_s=0.3, start_delay_us=125, min_delay_us=125, max_rate_hz=100)
    result = tune(config, registry, settings, fake_clock=True)
    first = result.steps[0]
    assert first.startup_missed >= 1 and first.missed == 0 and first.stable
    assert result.recommendation is not None


def test_bad_settings_are_refused_by_name() -> None:
    for settings, word in ((TuneSettings(margin=0.5), "margin"),
                           (TuneSettings(start_delay_us=100, min_delay_us=2000), "min_delay_us"),
                           (TuneSettings(start_delay_us=-1), "start_delay_us"),
                           (TuneSettings(start_rate_hz=500, max_rate_hz=100), "max_rate_hz"),
                           (TuneSettings(criteria=Criteria(max_load_percent=120)), "max_load")):
        with pytest.raises(ValueError, match=word):
            settings.check()


# ---- never a device left enabled ------------------------------------------------


class _StopAt(TuneObserver):
    """Asks the tuner to stop in the middle of step ``index``."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.current = 0
        self.tuner: Tuner | None = None

    def step_started(self, index: int, phase: str, rate_hz: float, delay_us: float,
                     window_s: float) -> None:
        self.current = index

    def step_progress(self, fraction: float) -> None:
        if self.current == self.index and fraction >= 0.5 and self.tuner is not None:
            self.tuner.stop()


def _enables_and_exits(frames: list[can.Message]) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {}
    for msg in frames:
        if bytes(msg.data) in (ENTER, EXIT):
            out.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
    return out


def _listen(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def test_a_stop_mid_step_ends_the_tune_with_every_device_disabled(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    observer = _StopAt(3)
    tuner = Tuner(config, registry, TuneSettings(window_s=0.3), fake_clock=True, observer=observer)
    observer.tuner = tuner
    listener = _listen(channel)
    try:
        result = tuner.run()
        frames = _drain(listener)
    finally:
        listener.shutdown()
    assert result.interrupted and result.recommendation is None
    assert len(result.steps) == 3 and result.steps[-1].interrupted
    sequences = _enables_and_exits(frames)
    assert sorted(sequences) == [1, 2, 3, 4]
    for node, sequence in sequences.items():
        # each step enabled the device once and disabled it once, the stopped one too
        assert sequence == [ENTER, EXIT] * 3, (node, sequence)


def test_every_step_disables_the_devices_before_the_next_enables_them(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    listener = _listen(channel)
    try:
        result = tune(config, registry, TuneSettings(window_s=0.1, max_rate_hz=200),
                      fake_clock=True)
        frames = _drain(listener)
    finally:
        listener.shutdown()
    ran = [s for s in result.steps if "budget" not in s.failed]
    for node, sequence in _enables_and_exits(frames).items():
        assert sequence == [ENTER, EXIT] * len(ran), node


# ---- writing the configuration --------------------------------------------------


def test_update_keeps_every_byte_but_the_values() -> None:
    text = ("# header\nloop:\n  rate_hz: 1000   # fast\ntx:   {mode: blocking,  inter_frame_delay_us: 0}\n"
            "devices:\n  - name: a   # first\n    type: t\n    node_id: 1\n")
    new = update_config_text(text, {("loop", "rate_hz"): 250, ("tx", "inter_frame_delay_us"): 125})
    assert new == text.replace("1000", "250").replace("delay_us: 0", "delay_us: 125")


def test_update_adds_missing_keys_in_block_and_flow_mappings_and_sections() -> None:
    text = "# c1\nloop:\n  # c2\n  other: 1\ndevices:\n  - {name: a, type: t, node_id: 1}  # c3\n" \
           "  - name: b\n    node_id: 2\n"
    new = update_config_text(text, {("loop", "rate_hz"): 500, ("tx", "inter_frame_delay_us"): 87.5,
                                    ("devices", 0, "command_rate_hz"): 100,
                                    ("devices", 1, "command_rate_hz"): 100})
    for comment in ("# c1", "# c2", "# c3"):
        assert comment in new
    data = yaml.safe_load(new)
    assert data["loop"] == {"rate_hz": 500, "other": 1}
    assert data["tx"] == {"inter_frame_delay_us": 87.5}
    assert [d["command_rate_hz"] for d in data["devices"]] == [100, 100]
    assert "{name: a, type: t, node_id: 1, command_rate_hz: 100}" in new


def test_update_refuses_what_it_cannot_splice_safely() -> None:
    # the rate is an alias of a value used elsewhere: changing it would change both
    for text in ("x: &r 1000\nloop:\n  rate_hz: *r\n", "loop:\n  rate_hz: &r 1000\ny: *r\n",
                 "loop: {rate_hz: !!float 1000}\n"):
        with pytest.raises(ValueError, match="anchor, alias or tag"):
            update_config_text(text, {("loop", "rate_hz"): 250})
    with pytest.raises(ValueError, match="loop: expected a mapping"):
        update_config_text("loop: [1, 2]\n", {("loop", "rate_hz"): 250})


# ---- the command ------------------------------------------------------------------


def _arm4_copy(tmp_path: Path, channel: str) -> Path:
    text = ARM4.read_text(encoding="utf-8")
    path = tmp_path / "arm4.yaml"
    path.write_text(text.replace("channel: canplug-arm4", f"channel: {channel}"), encoding="utf-8")
    return path


def test_cli_write_keeps_the_comments_and_changes_only_the_tuned_lines(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = _arm4_copy(tmp_path, channel)
    before = config.read_text(encoding="utf-8")
    status = main(["tune", str(config), "--fast", "--window", "0.2", "--write"])
    out = capsys.readouterr().out
    assert status == 0, out
    after = config.read_text(encoding="utf-8")
    rate = yaml.safe_load(after)["loop"]["rate_hz"]
    assert f"loop.rate_hz = {rate:g}" in out and "recommended: loop.rate_hz" in out
    old_lines, new_lines = before.splitlines(), after.splitlines()
    assert len(old_lines) == len(new_lines)
    changed = [(a, b) for a, b in zip(old_lines, new_lines) if a != b]
    # the delay stays 0; the frame timeout is tuned (1 ms configured)
    assert [a for a, _ in changed] == ["  rate_hz: 1000", "  frame_timeout_ms: 1"]
    assert f"tx.frame_timeout_ms = {yaml.safe_load(after)['tx']['frame_timeout_ms']:g}" in out
    assert [line for line in old_lines if line.lstrip().startswith("#")] == \
        [line for line in new_lines if line.lstrip().startswith("#")]


def test_cli_write_that_cannot_be_done_safely_is_one_error_line_and_exit_1(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    text = _soft_filter_config(channel, 150).replace(
        "inter_frame_delay_us: 0", "inter_frame_delay_us: &d 0").replace(
        "node_id: 1, sim: {", "node_id: 1, sim: {initial_position: *d, ")
    config = tmp_path / "alias.yaml"
    config.write_text(text, encoding="utf-8")
    status = main(["tune", str(config), "--fast", "--window", "0.3", "--write"])
    captured = capsys.readouterr()
    assert status == 1 and "recommended:" in captured.out
    errors = captured.err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith(f"error: {config}: not written: ")
    assert "anchor" in errors[0]
    assert config.read_text(encoding="utf-8") == text


def test_cli_table_has_a_row_per_step_and_the_recommendation(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    status = main(["tune", str(config), "--fast", "--window", "0.3"])
    out = capsys.readouterr().out.splitlines()
    assert status == 0
    header = out[0].split()
    assert header[:6] == ["step", "phase", "rate", "Hz", "delay", "µs"] and "verdict" in header
    rows = [line for line in out[1:] if line[:4].strip().isdigit()]
    assert rows[0].split()[1] == "verify" and any("unstable: missed" in r for r in rows)
    assert any(line.startswith("recommended: loop.rate_hz") for line in out)


def test_cli_json_is_one_object_with_the_grid_and_the_recommendation(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    status = main(["tune", str(config), "--fast", "--window", "0.3", "--json"])
    out = capsys.readouterr().out
    assert status == 0
    before = time.time()
    data = json.loads(out)  # one object, nothing else on stdout
    assert data["clock"] == "fake" and data["simulated"] is True
    # wall-clock times, as snapshots carry them: when it ended, and when each step ended
    assert data["unix_s"] <= before and data["unix_s"] > before - 600
    stamps = [step["unix_s"] for step in data["steps"]]
    assert stamps == sorted(stamps) and stamps[-1] <= data["unix_s"]
    assert data["steps"][0]["phase"] == "verify"
    assert {"rate_hz", "delay_us", "stable", "failures", "reply_ratio"} <= set(data["steps"][0])
    rec = data["recommendation"]
    assert rec["confirmed"] and rec["margin"] == 1.25 and rec["rate_key"] == "loop.rate_hz"
    assert data["written"] == []


def test_cli_plot_is_written(tmp_path: Path, channel: str,
                             capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    plot = tmp_path / "tune.png"
    status = main(["tune", str(config), "--fast", "--window", "0.2", "--grid", "3",
                   "--plot", str(plot)])
    assert status == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"plot: {plot}" in capsys.readouterr().out


def test_cli_plot_without_matplotlib_is_one_line_naming_the_extra(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib: ImportError
    status = main(["tune", str(ARM4), "--fast", "--plot", str(tmp_path / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1 and err[0].startswith("error: ") and 'pip install "canplug[plot]"' in err[0]
    assert not (tmp_path / "x.png").exists()


def test_cli_an_unwritable_plot_or_config_is_refused_before_the_tune(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["tune", str(ARM4), "--fast", "--plot", str(tmp_path / "no" / "such" / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("error: --plot ")
    assert "expected a writable directory" in err[0]


def test_cli_fast_needs_a_simulated_configuration(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = _arm4_copy(tmp_path, channel)
    config.write_text(config.read_text(encoding="utf-8").replace("simulate: true", "simulate: false"),
                      encoding="utf-8")
    status = main(["tune", str(config), "--fast"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1
    assert err[0].startswith(f"error: {config}") and "simulate" in err[0]


def test_cli_bad_options_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for args in (["--margin", "0.5"], ["--max-missed", "150"], ["--start-delay", "-1"],
                 ["--start-rate", "500", "--max-rate", "100"]):
        status = main(["tune", str(ARM4), "--fast", *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2 and len(err) == 1 and err[0].startswith("error: "), (args, err)


def test_cli_a_signal_mid_step_exits_130_after_the_exit_frames(
        tmp_path: Path, channel: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from canplug.cli import tune as cli_tune

    config = tmp_path / "soft.yaml"
    config.write_text(_soft_filter_config(channel, 150), encoding="utf-8")
    sent: list[int] = []
    original = cli_tune._Progress.advance

    def advance(self: Any, fraction: float) -> None:
        if not sent and fraction >= 0.5:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGINT)  # handled at once, in this (the main) thread
        original(self, fraction)

    monkeypatch.setattr(cli_tune._Progress, "advance", advance)
    listener = _listen(channel)
    try:
        status = main(["tune", str(config), "--fast", "--window", "0.3", "--write"])
        frames = _drain(listener)
    finally:
        listener.shutdown()
    out = capsys.readouterr().out
    assert status == 130
    assert "interrupted" in out and "recommended" not in out
    assert config.read_text(encoding="utf-8") == _soft_filter_config(channel, 150)  # not written
    for node, sequence in _enables_and_exits(frames).items():
        assert sequence == [ENTER, EXIT], node
