"""Recording: ``CanBus.tap`` sees every frame received and sent; the
:class:`~canplug.recording.Recorder` writes them all, with time, direction
and bus, through python-can's writers; ``canplug run --record FILE``, its
bad names and missing writer packages, and the file complete on every way
out (the duration, a signal)."""

from __future__ import annotations

import gc
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canplug import CanBus, FakeClock, Registry
from canplug.app import App, build_app
from canplug.cli import main
from canplug.errors import ConfigError, FrameError
from canplug.recording import RECORD_FORMATS, Recorder, add_tap, log_format

from conftest import EXAMPLES, arm_yaml

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")


def _read(path: Path) -> list[can.Message]:
    with can.LogReader(path) as reader:
        return list(reader)


# ---- the tap -------------------------------------------------------------------------------

@pytest.fixture
def tapped(channel: str, clock: FakeClock) -> Iterator[tuple[can.BusABC, CanBus, list[tuple[bytes, bool]]]]:
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    bus = CanBus(can.Bus(interface="virtual", channel=channel, receive_own_messages=False),
                 name="b", clock=clock)
    seen: list[tuple[bytes, bool]] = []
    bus.tap = lambda msg, sent: seen.append((bytes(msg.data), sent))
    yield peer, bus, seen
    bus.close()
    peer.shutdown()


def test_the_tap_sees_every_received_frame_whatever_its_outcome(tapped) -> None:  # type: ignore[no-untyped-def]
    peer, bus, seen = tapped

    def malformed(msg: can.Message, now: int) -> bool:
        raise FrameError("bad")

    bus.add_observer(0x10, False, lambda msg, now: True)
    bus.add_observer(0x11, False, malformed)
    peer.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))  # decoded
    peer.send(can.Message(arbitration_id=0x11, data=b"\x02", is_extended_id=False))  # malformed
    peer.send(can.Message(arbitration_id=0x12, data=b"\x03", is_extended_id=False))  # unknown
    peer.send(can.Message(arbitration_id=0x10, is_remote_frame=True, is_extended_id=False))
    peer.send(can.Message(is_error_frame=True, data=b"\x05"))
    assert bus.poll_rx(100, 10**9) == 5
    assert seen == [(b"\x01", False), (b"\x02", False), (b"\x03", False), (b"", False),
                    (b"\x05", False)]
    c = bus.counters
    assert (c.decoded, c.malformed, c.unknown_id, c.remote, c.error_frames) == (1, 1, 1, 1, 1)


def test_the_tap_sees_sent_frames_only_once_sent(tapped) -> None:  # type: ignore[no-untyped-def]
    _, bus, seen = tapped
    assert bus.send(can.Message(arbitration_id=0x20, data=b"\x07", is_extended_id=False), 0.01)
    bus.close()  # a send now fails: not tapped
    assert not bus.send(can.Message(arbitration_id=0x20, data=b"\x08", is_extended_id=False), 0.01)
    assert seen == [(b"\x07", True)]


def test_a_tap_that_raises_costs_nothing_but_a_count(tapped) -> None:  # type: ignore[no-untyped-def]
    peer, bus, _ = tapped
    got: list[int] = []

    def broken(msg: can.Message, sent: bool) -> None:
        raise RuntimeError("recorder bug")

    bus.tap = broken
    bus.add_observer(0x10, False, lambda msg, now: got.append(msg.arbitration_id) is None)
    peer.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
    assert bus.poll_rx(10, 10**9) == 1
    assert bus.send(can.Message(arbitration_id=0x20, data=b"", is_extended_id=False), 0.01)
    assert got == [0x10] and bus.counters.decoded == 1 and bus.counters.tx == 1
    assert bus.tap_errors == 2 and "recorder bug" in (bus.last_error or "")


def test_frames_the_filters_reject_are_not_tapped(channel: str, clock: FakeClock) -> None:
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    raw = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                  can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    bus = CanBus(raw, name="b", clock=clock)
    seen: list[int] = []
    bus.tap = lambda msg, sent: seen.append(msg.arbitration_id)
    try:
        for ident in (0x10, 0x11):
            peer.send(can.Message(arbitration_id=ident, data=b"", is_extended_id=False))
        bus.poll_rx(10, 10**9)
        assert seen == [0x10] and bus.counters.filtered == 1 and bus.counters.rx == 1
    finally:
        bus.close()
        peer.shutdown()


# ---- the recorder ----------------------------------------------------------------------------

def _two_bus_yaml(channel: str) -> str:
    return (
        "buses:\n"
        f"  - {{name: left, interface: virtual, channel: {channel}-l, bitrate: 1000000}}\n"
        f"  - {{name: right, interface: virtual, channel: {channel}-r, bitrate: 1000000}}\n"
        "loop: {rate_hz: 1000}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, bus: left, node_id: 1, joint: j1}\n"
        "  - {name: m2, type: cubemars_ak80_9, bus: right, node_id: 1, joint: j2}\n"
        "simulate: true\n")


def _recorded_run(tmp_path: Path, registry: Registry, text: str, log: Path,
                  cycles: int = 50) -> tuple[App, FakeClock]:
    """``cycles`` of a simulated run under a FakeClock, recorded to ``log``
    (stamped on the fake clock); the app is stopped, the recorder closed."""
    config = tmp_path / "config.yaml"
    config.write_text(text, encoding="utf-8")
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    recorder = Recorder(log, [b.name for b in app.spec.bus_specs],
                        stamp=lambda: clock.now_ns() / 1e9)
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(cycles=cycles)
    finally:
        app.stop()
        stats = recorder.close()
    assert stats.error is None and stats.not_written == 0 and stats.written == stats.queued
    return app, clock


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv", ".trc", ".log.gz", ".asc.gz"])
def test_every_frame_is_in_the_file_with_its_direction_and_bus(
        tmp_path: Path, channel: str, registry: Registry, suffix: str) -> None:
    log = tmp_path / f"run{suffix}"
    app, _ = _recorded_run(tmp_path, registry, _two_bus_yaml(channel), log)
    frames = _read(log)
    counters = {name: bus.counters for name, bus in app.system.buses.items()}
    assert len(frames) == sum(c.rx + c.tx for c in counters.values())
    fmt = log_format(log)[1]
    assert fmt is not None
    if fmt.direction:
        assert sum(m.is_rx for m in frames) == sum(c.rx for c in counters.values())
        # every device's first frame is its enable action, sent; its last its exit action
        sent = [m for m in frames if not m.is_rx]
        assert [bytes(m.data) for m in sent[:2]] == [ENTER, ENTER]
        assert [bytes(m.data) for m in sent[-2:]] == [EXIT, EXIT]
    if fmt.channel == "name":
        assert {m.channel for m in frames} == {"left", "right"}
    elif fmt.channel == "index":
        assert {m.channel for m in frames} == {0, 1}
    elif fmt.channel == "index1":
        assert {m.channel for m in frames} == {1, 2}
    else:
        assert {m.channel for m in frames} == {None}


def test_stamps_are_of_one_clock(tmp_path: Path, channel: str, registry: Registry) -> None:
    """By default a received frame keeps its driver's stamp (the virtual bus:
    time.time() at its send) and a sent one is stamped with time.time() when
    sent: one clock, in order within a cycle's command and its reply."""
    config = tmp_path / "config.yaml"
    config.write_text(arm_yaml(channel, 1), encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    log = tmp_path / "run.log"
    recorder = Recorder(log, ["can0"])
    before = time.time()
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(cycles=20)
    finally:
        app.stop()
        recorder.close()
    after = time.time()
    frames = _read(log)
    # sent: enable, 20 commands, exit; received: the replies to all but the last two,
    # which no read() drained
    assert [m.is_rx for m in frames].count(False) == 22
    assert [m.is_rx for m in frames].count(True) == 20
    assert all(before <= m.timestamp <= after for m in frames)
    # one thread sends, answers and drains in turn: on one clock, the file is in time order
    stamps = [m.timestamp for m in frames]
    assert stamps == sorted(stamps)


def test_a_write_that_fails_is_counted_not_raised(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "run.log", ["can0"], flush_interval_s=0.001)
    assert recorder._writer is not None

    def full(msg: can.Message) -> None:
        raise OSError(28, "No space left on device")

    recorder._writer.on_message_received = full  # type: ignore[method-assign]
    tap = recorder.tap_for("can0")
    for i in range(40):
        tap(can.Message(arbitration_id=i, data=b"", is_extended_id=False), bool(i % 2))
    stats = recorder.close()
    assert (stats.queued, stats.written, stats.not_written) == (40, 0, 40)
    assert stats.error is not None and "No space left" in stats.error


def test_the_tap_leaves_nothing_for_the_garbage_collector(tmp_path: Path) -> None:
    """Frames wait in the queue for tens of ms: held as objects the collector
    tracks, they would reach its older generations and make its collections
    (several ms each, on the loop's thread) frequent."""
    recorder = Recorder(tmp_path / "run.blf", ["can0"], flush_interval_s=60.0)
    tap = recorder.tap_for("can0")
    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
    gc.collect()
    gc.disable()
    try:
        before = gc.get_count()[0]
        for _ in range(1000):
            tap(msg, True)
        assert gc.get_count()[0] - before < 10  # tracked objects made: none per frame
    finally:
        gc.enable()
        recorder.close()


def test_nothing_is_dropped_when_the_writer_lags(tmp_path: Path) -> None:
    """The queue is unbounded: frames queued faster than the writer wakes are
    all written, and the backlog says how far it fell behind."""
    recorder = Recorder(tmp_path / "run.blf", ["can0"], flush_interval_s=60.0)
    tap = recorder.tap_for("can0")
    for i in range(5000):
        tap(can.Message(arbitration_id=i % 0x800, data=bytes([i % 256]), is_extended_id=False),
            False)
    assert recorder.stats.backlog == 5000
    stats = recorder.close()
    assert (stats.written, stats.not_written, stats.peak_backlog) == (5000, 0, 5000)
    assert [m.arbitration_id for m in _read(tmp_path / "run.blf")] == [i % 0x800 for i in range(5000)]


@pytest.mark.parametrize("name", ["run.txt", "run", "run.db", "run.blf.gz", "run.mf4.gz"])
def test_a_name_no_writer_takes_is_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(ConfigError, match="expected a log file name ending in one of") as info:
        Recorder(tmp_path / name, ["can0"])
    assert "\n" not in str(info.value)
    assert not (tmp_path / name).exists()


def test_mf4_without_asammdf_names_what_to_install(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "asammdf", None)  # as if not installed
    with pytest.raises(ConfigError, match="pip install asammdf"):
        Recorder(tmp_path / "run.mf4", ["can0"])
    assert not (tmp_path / "run.mf4").exists()
    assert set(RECORD_FORMATS) >= {".blf", ".asc", ".log", ".csv", ".mf4"}


# ---- canplug run --record ---------------------------------------------------------------------

def _config(tmp_path: Path, channel: str) -> Path:
    config = tmp_path / "config.yaml"
    config.write_text(arm_yaml(channel, 2), encoding="utf-8")
    return config


def test_run_record_writes_the_whole_run(tmp_path: Path, channel: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.blf"
    status = main(["run", str(_config(tmp_path, channel)), "--duration", "0.2", "--json",
                   "--record", str(log)])
    assert status == 0
    final = json.loads(capsys.readouterr().out.splitlines()[-1])
    frames = _read(log)
    bus = final["buses"]["can0"]
    assert len(frames) == bus["rx"] + bus["tx"] > 0
    sent = [bytes(m.data) for m in frames if not m.is_rx]
    assert sent[:2] == [ENTER, ENTER] and sent[-2:] == [EXIT, EXIT]


@pytest.mark.parametrize("name, words", [("run.txt", "expected a log file name ending in"),
                                         ("run.mf4", "pip install asammdf")])
def test_run_record_bad_name_is_one_line_exit_2(tmp_path: Path, channel: str, name: str, words: str,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "asammdf", None)
    status = main(["run", str(_config(tmp_path, channel)), "--duration", "0.1",
                   "--record", str(tmp_path / name)])
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("error: ")]
    assert status == 2 and len(errors) == 1, err
    assert words in errors[0] and "--record" in errors[0] and name in errors[0]
    assert not (tmp_path / name).exists()


def test_a_signal_leaves_the_file_complete_with_the_exit_frames(tmp_path: Path, channel: str) -> None:
    config = _config(tmp_path, channel)
    log = tmp_path / "run.log"
    proc = subprocess.Popen([sys.executable, "-m", "canplug", "run", str(config), "--json",
                             "--status-interval", "0.05", "--record", str(log)],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the loop runs
        assert json.loads(first)["loop"]["cycles"] > 0
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    final = json.loads(out.splitlines()[-1])
    frames = _read(log)
    assert len(frames) == final["buses"]["can0"]["rx"] + final["buses"]["can0"]["tx"]
    sent = [(m.arbitration_id, bytes(m.data)) for m in frames if not m.is_rx]
    assert sent[-2:] == [(1, EXIT), (2, EXIT)]


def test_the_example_configs_record(tmp_path: Path, channel: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    text = (EXAMPLES / "quadruped.yaml").read_text(encoding="utf-8")
    config = tmp_path / "quadruped.yaml"
    config.write_text(text.replace("canplug-quad", channel), encoding="utf-8")
    log = tmp_path / "quad.asc"
    assert main(["run", str(config), "--duration", "0.2", "--json", "--record", str(log)]) == 0
    final = json.loads(capsys.readouterr().out.splitlines()[-1])
    frames = _read(log)
    assert len(frames) == sum(b["rx"] + b["tx"] for b in final["buses"].values())
    assert {m.channel for m in frames} == {0, 1}  # front, rear: their index in the config


def test_a_received_stamp_on_another_clock_is_replaced_by_the_drains(tmp_path: Path) -> None:
    """A driver stamping on a clock of its own (uptime), or with 0 or NaN,
    would put its frames hours away from the sent ones in the file: such a
    frame is written with the wall-clock time it was drained, and counted; a
    stamp on the wall clock is kept as the driver gave it, and one on the
    host's monotonic clock (the simulator's bus model) is moved onto the wall
    clock by the offset at the drain (its time kept, not the drain's)."""
    log = tmp_path / "run.log"
    recorder = Recorder(log, ["can0"])
    tap = recorder.tap_for("can0")
    before = time.time()
    kept = before - 0.002  # waited 2 ms in the receive queue: the driver's own stamp is right
    # the kept one first: the candump writer writes no stamp earlier than its first one
    for ident, own in ((4, kept), (1, time.monotonic()), (2, 0.0), (3, float("nan")),
                       (5, before + 3600.0)):
        tap(can.Message(arbitration_id=ident, data=bytes([ident]), is_extended_id=False,
                        timestamp=own), False)
    tap(can.Message(arbitration_id=6, data=b"", is_extended_id=False, timestamp=12.5), True)
    after = time.time()
    stats = recorder.close()
    assert stats.restamped == 3 and stats.written == 6
    stamps = {m.arbitration_id: m.timestamp for m in _read(log)}
    assert stamps[4] == pytest.approx(kept, abs=1e-6)
    assert all(before <= stamps[i] <= after for i in (2, 3, 5, 6))  # 6: sent, the tap's time
    assert before - 0.001 <= stamps[1] <= after  # its own time, on the wall clock


def test_two_recordings_of_a_bus_stamp_each_frame_alike(tapped) -> None:  # type: ignore[no-untyped-def]
    """Through the fan-out of two recorders' taps on one bus (``--record``
    and ``--bag``), a frame gets one wall-clock stamp for both, and one
    stamped on the host's monotonic clock (the simulator's) is moved onto the
    wall clock by one offset for both: the two agree to the ns."""
    _, bus, seen = tapped

    class Sink:
        def __init__(self) -> None:
            self.stamps: list[tuple[int, float]] = []

        def on_message_received(self, msg: can.Message) -> None:
            self.stamps.append((msg.arbitration_id, msg.timestamp))

        def stop(self) -> None:
            pass

    sinks = [Sink(), Sink()]
    recorders = [Recorder(f"run{i}.log", ["b"], writer=sink) for i, sink in enumerate(sinks)]
    for recorder in recorders:
        add_tap(bus, recorder.tap_for("b"))
    for ident, own in ((1, time.time() - 0.002), (2, time.perf_counter() - 0.001), (3, 0.0)):
        bus.tap(can.Message(arbitration_id=ident, data=b"", is_extended_id=False, timestamp=own),
                False)
    bus.tap(can.Message(arbitration_id=4, data=b"", is_extended_id=False), True)
    for recorder in recorders:
        assert recorder.close().written == 4
    assert len(sinks[0].stamps) == 4 and sinks[0].stamps == sinks[1].stamps
    assert len(seen) == 4  # the bus's tap before them still sees every frame


def test_frames_moved_onto_the_wall_clock_keep_their_order(tmp_path: Path) -> None:
    """A simulator's stamps (the host's monotonic clock) are moved onto the
    wall clock by the offset read at each frame's drain; a preemption between
    reading the two clocks takes microseconds off it. Frames a bus received
    in order stay in order in the file, each within that jitter of its time;
    a step of the wall clock back is taken as it is."""
    class Sink:
        def __init__(self) -> None:
            self.stamps: list[float] = []

        def on_message_received(self, msg: can.Message) -> None:
            self.stamps.append(msg.timestamp)

        def stop(self) -> None:
            pass

    sink = Sink()
    recorder = Recorder("run.log", ["can0"], writer=sink)
    tap = recorder.tap_for("can0")
    wall0, mono0 = 1.7e9, 5000.0
    truth = []
    for k in range(200):
        own = mono0 + k * 2e-6  # a frame every 2 µs, drained 50 µs later
        jitter = 5e-6 if k % 3 == 1 else 0.0  # preempted between the two reads
        step = -2.0 if k >= 150 else 0.0  # the wall clock set back by 2 s
        drained = own + 50e-6
        tap(can.Message(arbitration_id=1, data=b"", timestamp=own), False,
            wall0 + drained + step, drained + jitter)
        truth.append(wall0 + own + step)
    recorder.close()
    assert len(sink.stamps) == 200
    for part in (sink.stamps[:150], sink.stamps[150:]):
        assert all(a < b for a, b in zip(part, part[1:]))  # a reader sorting by time keeps it
    assert all(abs(got - want) <= 5.5e-6 for got, want in zip(sink.stamps, truth))


def test_a_timed_simulation_records_on_one_clock(tmp_path: Path, channel: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """arm4's simulated firmware (a bus model) stamps its replies on the
    simulator's monotonic clock, as a converter's hardware stamps would be:
    the file still has every frame on the wall clock, each reply after the
    command it answers, so a replay counts no reply as missed that the live
    run had."""
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8")
    config = tmp_path / "arm4.yaml"
    config.write_text(text.replace("channel: canplug-arm4", f"channel: {channel}"), encoding="utf-8")
    assert f"channel: {channel}" in config.read_text(encoding="utf-8")
    log = tmp_path / "arm4.blf"
    before = time.time()
    assert main(["run", str(config), "--duration", "0.3", "--json", "--record", str(log)]) == 0
    after = time.time()
    final = json.loads(capsys.readouterr().out.splitlines()[-1])
    frames = _read(log)
    assert len(frames) == final["buses"]["arm"]["rx"] + final["buses"]["arm"]["tx"]
    assert all(before <= m.timestamp <= after for m in frames)
    first_command = next(m.timestamp for m in frames if not m.is_rx)
    assert all(m.timestamp >= first_command for m in frames if m.is_rx)
    # the replay of the file counts the live run's misses (before, with every reply
    # stamped at the file's first instant: about one in twenty commands). What it cannot
    # hold (a frame built and skipped, a reply drained after the next command was
    # built) may move a few.
    assert main(["replay", str(log), str(config), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out.splitlines()[-1])["devices"]
    for name, live in final["devices"].items():
        slack = 3 + live["unsent"]
        assert abs(replayed[name]["missed"] - live["missed"]) <= slack, (name, replayed[name], live)
        assert abs(replayed[name]["late"] - live["late"]) <= slack, (name, replayed[name], live)


def test_mf4_records_and_reads_back(tmp_path: Path, channel: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    """``.mf4`` (ASAM MDF through asammdf, the extra ``mf4``): every frame of
    a run, with its direction, readable by python-can and by canplug decode."""
    pytest.importorskip("asammdf")
    log = tmp_path / "run.mf4"
    assert main(["run", str(_config(tmp_path, channel)), "--duration", "0.2", "--json",
                 "--record", str(log)]) == 0
    final = json.loads(capsys.readouterr().out.splitlines()[-1])
    frames = _read(log)
    bus = final["buses"]["can0"]
    assert [m.is_rx for m in frames].count(False) == bus["tx"] > 0
    assert [m.is_rx for m in frames].count(True) == bus["rx"] > 0
    sent = [bytes(m.data) for m in frames if not m.is_rx]
    assert sent[:2] == [ENTER, ENTER] and sent[-2:] == [EXIT, EXIT]
    assert main(["decode", str(log), str(_config(tmp_path, channel))]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len([line for line in lines if " tx " in line or " rx " in line]) == len(frames)


# ---- frame kinds a format cannot hold ------------------------------------------------

def test_a_format_that_cannot_hold_the_runs_remote_frames_is_refused_at_start(
        tmp_path: Path, channel: str) -> None:
    """Issue: ``.trc`` dropped every remote frame (python-can's writer warns
    per frame) and the summary counted them as recorded. The ODrive's queries
    are remote frames: ``.trc`` is refused before anything is enabled, naming
    the formats that hold them."""
    config = tmp_path / "odrive.yaml"
    config.write_text((EXAMPLES / "odrive2.yaml").read_text(encoding="utf-8")
                      .replace("canplug-odrive2", channel), encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "run", str(config), "--duration", "0.2",
                             "--record", str(tmp_path / "run.trc")], capture_output=True, text=True,
                            timeout=120, check=False)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert "the .trc format cannot hold remote frames (remote queries axis0." in lines[0]
    assert "expected a format that holds them: .asc, .blf, .log, .csv, .mf4" in lines[0]
    assert not (tmp_path / "run.trc").exists()


def test_a_frame_the_format_cannot_hold_is_counted_not_written(tmp_path: Path) -> None:
    """An error frame (a bus event, not foreseeable) into a ``.trc``: not
    handed to python-can's writer (no warning per frame), counted in
    ``not_held``; ``written`` is what the file holds."""
    log = tmp_path / "run.trc"
    recorder = Recorder(log, ["can0"])
    tap = recorder.tap_for("can0")
    tap(can.Message(arbitration_id=0x10, data=b"\x01\x02", is_extended_id=False), False)
    tap(can.Message(arbitration_id=0x0, is_error_frame=True), False)
    tap(can.Message(arbitration_id=0x11, is_remote_frame=True, dlc=8, is_extended_id=False), True)
    stats = recorder.close()
    assert (stats.written, stats.queued, stats.not_held) == (1, 1, {"error": 1, "remote": 1})
    assert [m.arbitration_id for m in _read(log)] == [0x10]


@pytest.mark.parametrize("suffix", sorted(RECORD_FORMATS))
def test_every_format_says_what_it_holds(tmp_path: Path, suffix: str) -> None:
    """What RECORD_FORMATS says a format holds, the file holds: a remote
    frame, an error frame and a CAN FD frame written and read back with
    python-can's own reader (the kinds it does not hold are not written)."""
    fmt = RECORD_FORMATS[suffix]
    if fmt.needs is not None:
        pytest.importorskip(fmt.needs)
    log = tmp_path / f"kinds{suffix}"
    recorder = Recorder(log, ["can0"])
    tap = recorder.tap_for("can0")
    frames = {
        "remote": can.Message(arbitration_id=0x21, is_remote_frame=True, dlc=8, is_extended_id=False),
        "error": can.Message(arbitration_id=0x0, is_error_frame=True),
        "fd": can.Message(arbitration_id=0x22, data=bytes(range(12)), is_fd=True, is_extended_id=False),
    }
    for msg in frames.values():
        tap(msg, False)
    stats = recorder.close()
    read = _read(log)
    kinds = {"remote" if m.is_remote_frame else "error" if m.is_error_frame else
             "fd" if m.is_fd or len(m.data) > 8 else "data" for m in read}
    assert kinds == set(fmt.holds), (suffix, kinds)
    assert stats.written == len(read) == len(fmt.holds)
    assert set(stats.not_held) == set(frames) - set(fmt.holds)
