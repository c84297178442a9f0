"""Replay: a simulated run recorded under a FakeClock (a silent window on one
device) and replayed from the log alone gives the live run's state
sequence and health events, step for step; the replay never sends; the
``canplug replay`` command's lines, JSON and CSV; bad logs are one line."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import can
import pytest

from canplug import FakeClock, Registry
from canplug.app import build_app
from canplug.cli import main
from canplug.errors import ConfigError
from canplug.freshness import Health
from canplug.recording import Recorder
from canplug.tools.replay import LogBus, Replay

RATE_HZ = 500
PERIOD_S = 1 / RATE_HZ
SILENT = (0.2, 0.6)
STALE_S, LOST_S = 0.020, 0.100

Trace = list[tuple[int, dict[str, tuple[str, dict[str, float]]]]]


def _config(channel: str, m2_policy: str) -> str:
    return (
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        f"loop: {{rate_hz: {RATE_HZ}}}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
        "  - name: m2\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 2\n"
        "    joint: j2\n"
        f"    policy: {{stale_timeout_ms: {STALE_S * 1e3:g}, lost_timeout_ms: {LOST_S * 1e3:g}, "
        f"recover_after: 5{m2_policy}}}\n"
        f"    sim: {{silent: [[{SILENT[0]}, {SILENT[1]}]]}}\n"
        "controller:\n"
        "  j1: {kind: sine, amplitude: 1.0, frequency_hz: 2}\n"
        "  j2: {kind: sine, amplitude: 0.5, frequency_hz: 2}\n"
        "simulate: true\n")


def _picture(devices: list) -> dict[str, tuple[str, dict[str, float]]]:  # type: ignore[type-arg]
    return {d.name: (d.health_state.value, dict(d.state)) for d in devices}


def _live(config: Path, registry: Registry, log: Path, cycles: int) -> Trace:
    """Run ``config`` for ``cycles`` under a FakeClock, recorded to ``log``
    (stamped on the fake clock); each cycle's health and state after read()."""
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    recorder = Recorder(log, [b.name for b in app.spec.bus_specs],
                        stamp=lambda: clock.now_ns() / 1e9)
    trace: Trace = []
    controller = app.loop.controller
    assert controller is not None

    def watched(t: float, dt: float) -> None:
        trace.append((clock.now_ns(), _picture(app.system.devices)))
        controller(t, dt)

    app.loop.controller = watched
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(cycles=cycles)
    finally:
        app.stop()
        recorder.close()
    return trace


def _replayed(log: Path, config: Path, registry: Registry) -> tuple[Trace, list[tuple[float, str, str, str]]]:
    trace: Trace = []
    events = []
    with Replay(log, config, registry.device_types) as replay:
        for step in replay.steps():
            trace.append((step.t_ns, _picture(replay.system.devices)))
            events += [(tr.t_s, tr.device, tr.before.value, tr.after.value) for tr in step.transitions]
        assert all(bus.counters.tx == 0 for bus in replay.system.buses.values())
        assert all(d.tx == 0 for d in replay.system.devices)
    return trace, events


def _same(a: dict[str, tuple[str, dict[str, float]]], b: dict[str, tuple[str, dict[str, float]]]) -> bool:
    for name, (health, state) in a.items():
        other_health, other = b[name]
        if health != other_health:
            return False
        for key, value in state.items():
            if not (value == other[key] or (math.isnan(value) and math.isnan(other[key]))):
                return False
    return True


def _events(trace: Trace) -> list[tuple[float, str, str, str]]:
    out = []
    start = trace[0][0]
    last = {name: "lost" for name in trace[0][1]}
    for t_ns, picture in trace:
        for name, (health, _) in picture.items():
            if health != last[name]:
                out.append(((t_ns - start) / 1e9, name, last[name], health))
                last[name] = health
    return out


@pytest.mark.parametrize("suffix", [".blf", ".log"])
@pytest.mark.parametrize("max_missed", ["default", "never"])
def test_a_replay_reproduces_the_live_run(tmp_path: Path, channel: str, registry: Registry,
                                          suffix: str, max_missed: str) -> None:
    config = tmp_path / "config.yaml"
    # (a config's max_missed: null leaves the type's 3; a count never reached is "by age alone")
    config.write_text(_config(channel, "" if max_missed == "default" else ", max_missed: 1000000"),
                      encoding="utf-8")
    log = tmp_path / f"run{suffix}"
    cycles = 500  # 1 s: the silent window 0.2 s .. 0.6 s, then recovery
    live = _live(config, registry, log, cycles)
    replayed, events = _replayed(log, config, registry)

    # the replay's steps are the live cycles (and one more: the exit frames' time)
    assert len(replayed) == cycles + 1
    start, replay_start = live[0][0], replayed[0][0]
    for k, ((t_live, seen), (t_replay, got)) in enumerate(zip(live, replayed)):
        assert t_live - start == t_replay - replay_start, k
        assert _same(seen, got), (k, seen, got)
    assert events == _events(live)

    # m2's story, from the log alone
    m2 = [(t, before, after) for t, device, before, after in events if device == "m2"]
    assert [(b, a) for _, b, a in m2] == [("lost", "ok"), ("ok", "stale"), ("stale", "lost"),
                                         ("lost", "ok")]
    stale_t, lost_t, back_t = m2[1][0], m2[2][0], m2[3][0]
    t0, t1 = SILENT
    if max_missed == "never":  # stale by age alone: one stale timeout after the last reply
        assert t0 + STALE_S - PERIOD_S <= stale_t <= t0 + STALE_S + 2 * PERIOD_S
    else:  # three missed replies come first: before the stale timeout
        assert t0 < stale_t < t0 + STALE_S - PERIOD_S
    assert t0 + LOST_S - PERIOD_S <= lost_t <= t0 + LOST_S + 2 * PERIOD_S
    assert t1 < back_t <= t1 + 8 * PERIOD_S  # recover_after: 5 good replies
    assert [device for _, device, _, _ in events].count("m1") == 1  # lost -> ok, once


def test_a_replay_steps_through_a_long_quiet_stretch(tmp_path: Path, channel: str,
                                                     registry: Registry) -> None:
    """A gap of an hour in a log, every device lost: skipped, not stepped at 500 Hz."""
    config = tmp_path / "config.yaml"
    config.write_text(_config(channel, ""), encoding="utf-8")
    log = tmp_path / "gap.log"
    reply = bytes.fromhex("0180008008020000")  # driver 1, mid-range, 25 °C
    writer = can.Logger(log)
    for t in (10.0, 10.002, 3610.0, 3610.002):
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=0, data=reply,
                                               is_extended_id=False, channel="can0"))
    writer.stop()
    with Replay(log, config, registry.device_types) as replay:
        steps = list(replay.steps())
        assert replay.system.device("m1").rx == 4
    assert len(steps) < 100
    assert steps[-1].t_s == pytest.approx(3600.002, abs=1e-6)


def test_the_log_bus_sends_nothing() -> None:
    bus = LogBus("can0", FakeClock())
    try:
        with pytest.raises(can.CanOperationError):
            bus.send(can.Message(arbitration_id=1, data=b""))
        bus.feed(2_000_000_000, can.Message(arbitration_id=3, data=b""))
        assert bus.recv(0) is None  # not due yet at 1 s
    finally:
        bus.shutdown()


def test_injected_faults_and_receive_threads_are_not_replayed(tmp_path: Path, channel: str,
                                                              registry: Registry) -> None:
    """The log holds what the faults did; a replay polls on its fake clock."""
    config = tmp_path / "config.yaml"
    text = _config(channel, "").replace(
        "bitrate: 1000000}", "bitrate: 1000000, inject: {recv_errors: [[0.0, 100.0]]}}")
    config.write_text(text + "rx: {mode: thread}\n", encoding="utf-8")
    log = tmp_path / "run.log"
    writer = can.Logger(log)
    for k in range(20):
        writer.on_message_received(can.Message(timestamp=1.0 + k * PERIOD_S, arbitration_id=0,
                                               data=bytes.fromhex("0180008008020000"),
                                               is_extended_id=False, channel="can0"))
    writer.stop()
    with Replay(log, config, registry.device_types) as replay:
        list(replay.steps())
        assert replay.system.device("m1").rx == 20
        assert replay.system.device("m1").health_state is Health.OK
        bus = replay.system.buses["can0"]
        assert bus.counters.rx_errors == 0 and not bus.rx_threaded


def test_a_replay_judges_duplicates_on_the_logs_own_stamps(tmp_path: Path, channel: str,
                                                           registry: Registry) -> None:
    """A replayed frame keeps its stamp in the log (a .blf's, to the ns): two
    replies with the same bytes 400 ns apart are two frames, as they were
    live; the same frame twice at one stamp is a duplicate."""
    config = tmp_path / "config.yaml"
    config.write_text(_config(channel, "") + "rx: {coalesce: false}\n", encoding="utf-8")
    log = tmp_path / "run.blf"
    reply = bytes.fromhex("0180008008020000")  # driver 1, mid-range, 25 °C
    writer = can.Logger(log)
    for t in (10.0, 10.0000004, 10.002, 10.002):
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=0, data=reply,
                                               is_extended_id=False, channel=0))
    writer.stop()
    with Replay(log, config, registry.device_types) as replay:
        list(replay.steps())
        m1 = replay.system.device("m1")
        assert (m1.rx, m1.duplicates) == (3, 1)


def test_a_cycles_action_logged_before_its_command_owes_from_that_cycle(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """An action a cycle sends goes out before its commands: logged between
    the last cycle's commands and this one's, it is this cycle's (its reply
    is owed from this step's time, not a period earlier)."""
    config = tmp_path / "config.yaml"
    config.write_text(_config(channel, ""), encoding="utf-8")
    log = tmp_path / "run.log"
    enter = bytes.fromhex("FFFFFFFFFFFFFFFC")  # enter_motor_mode
    command = bytes.fromhex("7FFF7FF000000800")
    writer = can.Logger(log)
    for k in range(6):
        t = 1.0 + k * PERIOD_S
        frames = [enter, command] if k == 3 else [command]
        for data in frames:
            writer.on_message_received(can.Message(timestamp=t, arbitration_id=1, data=data,
                                                   is_extended_id=False, is_rx=False,
                                                   channel="can0"))
    writer.stop()
    with Replay(log, config, registry.device_types) as replay:
        sent = [[decoded.role.name for _, decoded in step.sent if decoded.role is not None]
                for step in replay.steps()]
    assert sent[2] == ["mit"] and sorted(sent[3]) == ["enter_motor_mode", "mit"], sent


# ---- canplug replay -------------------------------------------------------------------------

@pytest.fixture
def recorded(tmp_path: Path, channel: str, registry: Registry) -> tuple[Path, Path]:
    config = tmp_path / "config.yaml"
    config.write_text(_config(channel, ""), encoding="utf-8")
    log = tmp_path / "run.blf"
    _live(config, registry, log, 500)
    return log, config


def test_replay_prints_health_transitions_states_and_counters(
        recorded: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    log, config = recorded
    assert main(["replay", str(log), str(config), "--interval", "0.5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"replay of {log} with {config}: read() at 500 Hz")
    transitions = [line.split() for line in lines if "->" in line]
    assert [t[1:] for t in transitions if t[1] == "m2:"] == [
        ["m2:", "lost", "->", "ok"], ["m2:", "ok", "->", "stale"], ["m2:", "stale", "->", "lost"],
        ["m2:", "lost", "->", "ok"]]
    rows = [line.split() for line in lines if line.split()[1:2] == ["m2"]]
    assert [r[0] for r in rows] == ["0.000", "0.500", "1.000", "1.000"]  # every 0.5 s, and the end
    assert rows[1][2] == "lost" and "j2/position=" in " ".join(rows[1])
    summary = next(line for line in lines if line.startswith("m2: rx"))
    assert "stale 1, lost 1, recoveries 1" in summary
    assert any(line.startswith("bus can0: rx") for line in lines)


def test_replay_json_and_csv(recorded: tuple[Path, Path], tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    log, config = recorded
    out = tmp_path / "steps.csv"
    assert main(["replay", str(log), str(config), "--json", "--csv", str(out)]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    health = [(r["device"], r["from"], r["to"]) for r in records if r["event"] == "health"]
    assert ("m2", "ok", "stale") in health and ("m2", "stale", "lost") in health
    states = [r for r in records if r["event"] == "state"]
    assert states and set(states[0]["state"]) == {"j1/position", "j1/velocity", "j1/effort",
                                                  "m1/temperature", "m1/error_code"}
    summary = records[-1]
    assert summary["event"] == "summary" and summary["devices"]["m2"]["lost_events"] == 1
    assert summary["sent"] == summary["devices"]["m1"]["sent"] + summary["devices"]["m2"]["sent"]
    with out.open(encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t_s", "unix_s", "device", "health", "rx", "missed", "late",
                             "position", "velocity", "effort", "temperature", "error_code"]
    # wall-clock time, as the snapshots carry it: the log's own (python-can reads its first frame)
    with can.LogReader(log) as reader:
        first = next(iter(reader)).timestamp
    for record in records[:-1]:
        assert record["unix_s"] == pytest.approx(first + record["t_s"], abs=1e-6), record
    assert summary["first_unix_s"] == pytest.approx(first, abs=1e-6)
    for row in rows[:10]:
        assert float(row["unix_s"]) == pytest.approx(first + float(row["t_s"]), abs=2e-6)
    assert len(rows) == 2 * 501  # one per device per step
    m2 = [r for r in rows if r["device"] == "m2"]
    assert {r["health"] for r in m2} == {"ok", "stale", "lost"}
    assert math.isfinite(float(m2[-1]["position"]))


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_bad_logs_are_one_line(tmp_path: Path, recorded: tuple[Path, Path],
                               capsys: pytest.CaptureFixture[str]) -> None:
    _, config = recorded
    assert main(["replay", str(tmp_path / "none.blf"), str(config)]) == 2
    assert "expected a log file, found nothing" in _error_line(capsys)
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"not a blf file at all" * 10)
    assert main(["replay", str(garbage), str(config)]) == 2
    assert "garbage.blf" in _error_line(capsys)
    text = tmp_path / "run.txt"
    text.write_text("x\n", encoding="utf-8")
    assert main(["replay", str(text), str(config)]) == 2
    assert "cannot read it as a CAN log" in _error_line(capsys)
    empty = tmp_path / "empty.log"
    empty.write_text("", encoding="utf-8")
    assert main(["replay", str(empty), str(config)]) == 2
    assert "expected CAN frames, found none" in _error_line(capsys)
    broken = tmp_path / "broken.log"
    broken.write_text("(1.0) can0 001#00\n(1.1) can0 zz#!!\n", encoding="utf-8")
    assert main(["replay", str(broken), str(config)]) == 2
    assert "frame 2" in _error_line(capsys)


def test_a_frame_on_a_bus_the_config_lacks_is_one_line(tmp_path: Path, channel: str,
                                                      registry: Registry,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "two.yaml"
    config.write_text(
        "buses:\n"
        f"  - {{name: left, interface: virtual, channel: {channel}-l}}\n"
        f"  - {{name: right, interface: virtual, channel: {channel}-r}}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, bus: left, node_id: 1}\n", encoding="utf-8")
    for name, channel_value, words in (("run.log", "middle", "found channel 'middle'"),
                                       ("run.csv", None, "keeps no channel")):
        log = tmp_path / name
        writer = can.Logger(log)
        writer.on_message_received(can.Message(timestamp=1.0, arbitration_id=0, data=b"\x01",
                                               channel=channel_value))
        writer.stop()
        with pytest.raises(ConfigError, match=words):
            with Replay(log, config, registry.device_types) as replay:
                list(replay.steps())
