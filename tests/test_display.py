"""The status display of ``canplug run``: a table that fits an 80-column
terminal by dropping columns by priority (never a cell cut to ``…``), one plain
line per refresh when stdout is not a terminal, and a display process fed
through a pipe that never blocks the loop (a refresh it is behind on is
dropped and counted)."""

from __future__ import annotations

import copy
import io
import itertools
import os
import pickle
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from canplug import FakeClock, Registry
from canplug.app import build_app
from canplug.cli.display import (COLUMNS, OUTPUT_GONE, PLAIN_LINE_MAX, StatusFeed, StatusTable,
                                _Unpickler, status_line)

from conftest import EXAMPLES

PRIORITY = [name for name, _ in COLUMNS]
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
MOVE = re.compile(r"\x1b\[[0-9;?]*[A-Za-ln-z]")  # any escape but a colour's
_runs = itertools.count()


def example_snapshots(tmp_path: Path, registry: Registry, example: str, channel: str,
                      cycles: int = 300) -> tuple[dict[str, Any], dict[str, Any]]:
    """Two snapshots (a refresh apart) of an example run under a fake clock."""
    text = (EXAMPLES / example).read_text(encoding="utf-8")
    text = re.sub(r"channel: ([\w-]+)", lambda m: f"channel: {m.group(1)}-{channel}", text)
    path = tmp_path / f"run{next(_runs)}-{example}"
    path.write_text(text, encoding="utf-8")
    app = build_app(path, registry, clock=FakeClock())
    try:
        app.start()
        app.loop.run(cycles=cycles)
        first = copy.deepcopy(dict(app.snapshot()))
        app.loop.run(cycles=250)
        second = copy.deepcopy(dict(app.snapshot()))
    finally:
        app.stop()
    return first, second


@pytest.fixture
def quadruped(tmp_path: Path, registry: Registry, channel: str) -> tuple[dict[str, Any], dict[str, Any]]:
    return example_snapshots(tmp_path, registry, "quadruped.yaml", channel)


def render(view: StatusTable, width: int, color: bool = False) -> str:
    out = io.StringIO()
    Console(file=out, width=width, color_system="standard" if color else None,
            force_terminal=color, legacy_windows=False).print(view)
    return out.getvalue()


# ---- the table --------------------------------------------------------------------

def test_the_quadruped_fits_80_columns_by_priority_without_truncation(
        quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    previous, snapshot = quadruped
    view = StatusTable(snapshot, previous)
    text = render(view, 80)
    lines = text.splitlines()
    assert all(len(line) <= 80 for line in lines), [len(line) for line in lines]
    assert "…" not in text and "..." not in text
    shown = view.columns_shown
    kept = [c for c in PRIORITY if c in shown]
    # the columns kept are the most important ones, none skipped for a later one
    # (a column with nothing to say, such as fault without faults, aside)
    considered = [c for c in PRIORITY if c != "fault" and c != "joint"]
    assert [c for c in considered if c in shown] == considered[:len([c for c in considered
                                                                      if c in shown])]
    assert {"device", "health", "age ms", "rx/s", "tx/s", "missed"} <= set(kept)
    assert len(shown) < len(PRIORITY)  # something had to go at 80 columns
    for name in snapshot["devices"]:
        assert re.search(rf"^{name}\s", text, flags=re.MULTILINE), name  # whole, at the line start
    header = next(line for line in lines if line.startswith("device"))
    assert header.split()[:3] == ["device", "health", "age"]
    assert "loop " in text and "overruns" in text
    assert "bus front: load" in text and "bus rear: load" in text and "budget" in text


@pytest.mark.parametrize("width", [30, 50, 80, 120, 200])
def test_every_width_keeps_a_prefix_of_the_priorities(
        quadruped: tuple[dict[str, Any], dict[str, Any]], width: int) -> None:
    previous, snapshot = quadruped
    view = StatusTable(snapshot, previous)
    text = render(view, width)
    assert "…" not in text
    assert all(len(line) <= width for line in text.splitlines())
    assert "device" in view.columns_shown
    wider = StatusTable(snapshot, previous)
    render(wider, width + 40)
    assert set(view.columns_shown) <= set(wider.columns_shown)
    if width >= 200:
        # all with something to say: the quadruped has joints and temperatures, no fault
        assert set(wider.columns_shown) == set(PRIORITY) - {"fault", "joint"}


def test_ages_per_stream_rates_faults_and_colours(
        quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    previous, snapshot = quadruped
    snapshot = copy.deepcopy(snapshot)
    snapshot["devices"]["fl_knee"]["fault"] = "over temperature, over current, under voltage"
    snapshot["devices"]["rr_hip"]["health"] = "lost"
    snapshot["devices"]["imu"]["streams"]["angular_rate"]["health"] = "stale"
    view = StatusTable(snapshot, previous)
    plain = render(view, 80)
    assert "…" not in plain
    assert "fault" in view.columns_shown
    # the fault wraps in its cell rather than being cut
    assert "over temperature" in plain and "under voltage" in plain.replace("\n", " ")
    lines = plain.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("imu "))
    # one age per stream, each on a line of the cell, labelled by its stream
    for offset, stream in enumerate(("orientation", "angular_rate", "acceleration")):
        assert re.search(rf"\b{stream} \d+\.\d\b", lines[start + offset]), lines[start + offset]
    # rates between the two refreshes: 1 kHz actuators, 250 cycles apart under a fake clock
    row = next(line for line in plain.splitlines() if line.startswith("fl_hip"))
    assert re.search(r"\b1000\b", row), row
    coloured = render(StatusTable(snapshot, previous), 80, color=True)
    assert re.search(r"\x1b\[32mok\s*\x1b\[0m", coloured)  # health colours: green, yellow, red
    assert re.search(r"\x1b\[31mlost\s*\x1b\[0m", coloured)
    rate_line = next(line for line in coloured.splitlines() if "angular_rate" in line)
    assert "\x1b[33m" in rate_line  # the stale stream's age
    assert "\x1b[31mover temperature" in coloured


def test_units_in_the_headers_and_the_boards_values_under_the_table(
        quadruped: tuple[dict[str, Any], dict[str, Any]], registry: Registry) -> None:
    from canplug.cli.display import table_meta
    from canplug.config import load_system

    previous, snapshot = quadruped
    meta = table_meta(load_system(EXAMPLES / "quadruped.yaml", registry.device_types).system)
    assert meta["extras"]["imu"][:2] == ["orientation.w", "orientation.x"]
    assert "temperature" not in meta["extras"]["fl_hip"]  # it has its column
    assert "error_code" not in meta["extras"]["fl_hip"]  # a fault: the fault column names it
    text = render(StatusTable(snapshot, previous, meta=meta), 200)
    header = next(line for line in text.splitlines() if line.startswith("device"))
    for column in ("position rad", "target rad", "velocity rad/s", "effort N·m", "temp °C"):
        assert column in header, header
    imu = next(line for line in text.splitlines() if line.startswith("imu: "))
    assert re.match(r"imu: orientation w [\d.-]+ x [\d.e-]+ y [\d.e-]+ z [\d.e-]+, angular_velocity "
                    r"\(rad/s\) x [\d.-]+ y [\d.-]+ z [\d.-]+, linear_acceleration \(m/s²\) x", imu)
    z = float(re.search(r"linear_acceleration \(m/s²\) .* z ([\d.-]+)", imu).group(1))  # type: ignore[union-attr]
    assert z == pytest.approx(snapshot["devices"]["imu"]["linear_acceleration.z"], rel=1e-3)
    power = next(line for line in text.splitlines() if line.startswith("power: "))
    assert re.match(r"power: bus_voltage [\d.]+ V, current [\d.]+ A, temperature [\d.]+ °C, "
                    r"state_of_charge [\d.]+ %, firmware 1\.4\.2", power), power
    # at 80 columns the values fold onto more lines, never cut
    narrow = render(StatusTable(snapshot, previous, meta=meta), 80)
    assert "…" not in narrow and all(len(line) <= 80 for line in narrow.splitlines())
    assert "firmware 1.4.2" in narrow.replace("\n", " ")


def test_names_and_errors_are_literal_text(quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    _, snapshot = quadruped
    snapshot = copy.deepcopy(snapshot)
    bus = snapshot["buses"]["front"]
    bus["healthy"] = False
    bus["last_error"] = "[/red] closing \x1b[31m [bold]x"
    text = render(StatusTable(snapshot), 200)
    assert "unhealthy: [/red] closing \\x1b[31m [bold]x" in text
    assert "\x1b" not in text


# ---- not a terminal: one plain line ---------------------------------------------------

def test_the_plain_line(quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    previous, snapshot = quadruped
    line = status_line(snapshot, previous, dropped=2)
    assert "\n" not in line and "\x1b" not in line
    assert len(line) <= PLAIN_LINE_MAX
    assert re.match(r"canplug t=\d+\.\d\ds unix=\d+\.\d{3} loop \d+\.\d/1000Hz p50 \d+us "
                    r"p99 \d+us overruns \d+ \| ", line), line
    # the wall clock, to join the line with snapshots and other logs
    assert f"unix={snapshot['unix_s']:.3f} " in line
    parts = line.split(" | ")
    assert parts[1] == "devices 10: ok 10, missed 0, late 0"
    # the joints' positions, in rad, as the snapshot has them
    assert parts[2].startswith("pos fl_hip ")
    for joint, value in re.findall(r"(\w+) ([+-]\d+\.\d{3})", parts[2]):
        assert float(value) == pytest.approx(snapshot["joints"][joint]["position"], abs=5e-4)
    assert re.match(r"bus front \d+\.\d% rx \d+/s tx \d+/s$", parts[-3]), parts
    assert parts[-2].startswith("bus rear ")
    assert parts[-1] == "display dropped 2"


def test_the_plain_line_is_bounded_however_many_devices(
        quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    """128 joints, long names, every one lost: the line stays one bounded
    line, counting what it leaves out."""
    _, snapshot = quadruped
    snapshot = copy.deepcopy(snapshot)
    template = snapshot["devices"]["fl_hip"]
    joint = snapshot["joints"]["fl_hip"]
    snapshot["devices"] = {f"a_rather_long_device_name_{i}": {**template, "health": "lost",
                                                               "fault": "over temperature"}
                           for i in range(128)}
    snapshot["joints"] = {f"a_rather_long_joint_name_{i}": joint for i in range(128)}
    line = status_line(snapshot)
    assert len(line) <= PLAIN_LINE_MAX
    assert "devices 128: ok 0, lost 128 [a_rather_long_device_name_0," in line
    assert re.search(r"\+\d+ more\]", line)  # the names not shown, counted
    assert re.search(r"pos a_rather_long_joint_name_0 [+-]\d\.\d{3} .*\+\d+ more", line)


def test_the_plain_line_escapes_and_names_faults(
        quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    _, snapshot = quadruped
    snapshot = copy.deepcopy(snapshot)
    snapshot["devices"]["imu"]["fault"] = "bad\nline\x1b[2J"
    snapshot["devices"]["rr_hip"]["health"] = "stale"
    snapshot["buses"]["rear"]["healthy"] = False
    snapshot["buses"]["rear"]["last_error"] = "gone\r\n"
    line = status_line(snapshot)
    assert "\n" not in line and "\r" not in line and "\x1b" not in line
    assert "devices 10: ok 9, stale 1 [rr_hip]" in line
    assert "fault imu: bad\\nline\\x1b[2J" in line
    assert "unhealthy: gone\\r\\n" in line


def test_the_ros2_bridge_has_a_line(quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    """With ROS 2 on, the plain line (short, within its bound) and the table
    say the bridge's node, its traffic and why it holds the watchdog (escaped)."""
    _, snapshot = quadruped
    snapshot = copy.deepcopy(snapshot)
    snapshot["ros2"] = {"node": "/canplug_front", "domain_id": 7, "held": None,
                        "command_messages": 14, "command_publishers": 1,
                        "states_published": 2500, "state_subscribers": 1, "unknown_joints": 0,
                        "refused": 0, "malformed": 0, "publish_errors": 0}
    line = status_line(snapshot)
    assert " | ros2 /canplug_front cmd 14 (1 pub) states 2500 (1 sub) | pos " in line, line
    assert len(line) <= PLAIN_LINE_MAX
    snapshot["ros2"].update(held="the last command publisher of /robot_joint_commands went\naway",
                            unknown_joints=3)
    line = status_line(snapshot)
    assert ("ros2 /canplug_front cmd 14 (1 pub) states 2500 (1 sub), unknown joints 3; "
            "watchdog held: the last command publisher of /robot_joi...") in line, line
    assert len(line) <= PLAIN_LINE_MAX
    console = Console(file=io.StringIO(), width=300, color_system=None)
    console.print(StatusTable(snapshot))
    assert ("ros2 /canplug_front domain 7: commands 14 from 1 publisher(s), states 2500 to 1 "
            "subscriber(s), unknown joints 3; watchdog held: the last command publisher of "
            "/robot_joint_commands went\\naway") in console.file.getvalue()


# ---- the feed ----------------------------------------------------------------------

@pytest.fixture
def out_file(tmp_path: Path) -> Iterator[Any]:
    with open(tmp_path / "display.out", "w+", encoding="utf-8") as out:
        yield out


def test_a_feed_shows_each_refresh_and_the_final_one_as_lines(
        quadruped: tuple[dict[str, Any], dict[str, Any]], out_file: Any) -> None:
    previous, snapshot = quadruped
    with StatusFeed("plain", stdout=out_file) as feed:
        feed.show(previous)  # type: ignore[arg-type]
        feed.show(snapshot)  # type: ignore[arg-type]
        feed.show(snapshot, final=True)  # type: ignore[arg-type]
    out_file.seek(0)
    lines = out_file.read().splitlines()
    assert feed.sent + feed.dropped == 2
    assert 1 <= len(lines) <= 3 and all(line.startswith("canplug t=") for line in lines)
    assert lines[-1] == status_line(snapshot, None, dropped=feed.dropped + 3 - len(lines))


def test_a_display_that_reads_nothing_never_blocks_the_feed(
        quadruped: tuple[dict[str, Any], dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    _, snapshot = quadruped
    big = copy.deepcopy(snapshot)
    big["shutdown_errors"] = ["x" * 50_000]  # a few refreshes fill the pipe
    feed = StatusFeed("plain", command=[sys.executable, "-c", "import time; time.sleep(60)"],
                      final_wait_s=0.2, ready_wait_s=0.0)
    with feed:
        for _ in range(50):
            feed.show(big)  # type: ignore[arg-type]
        assert feed.dropped > 0 and feed.sent + feed.dropped == 50
        feed.show(snapshot, final=True)  # type: ignore[arg-type]
    out, err = capsys.readouterr()
    # the final snapshot could not go: printed here, with why
    assert out.splitlines()[-1] == status_line(snapshot)
    assert "warning: " in err


def test_a_display_that_ended_costs_nothing_and_the_final_line_still_comes(
        quadruped: tuple[dict[str, Any], dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    _, snapshot = quadruped
    feed = StatusFeed("plain", command=[sys.executable, "-c", "raise SystemExit(1)"])
    with feed:
        assert feed._proc is not None
        feed._proc.wait()
        for _ in range(3):
            feed.show(snapshot)  # type: ignore[arg-type]
        feed.show(snapshot, final=True)  # type: ignore[arg-type]
    assert feed.failure is not None and "exit status 1" in feed.failure
    out, err = capsys.readouterr()
    assert out.splitlines()[-1] == status_line(snapshot)
    assert "status display ended" in err


def test_a_display_whose_output_went_away_ends_the_run_as_json_does(
        quadruped: tuple[dict[str, Any], dict[str, Any]]) -> None:
    _, snapshot = quadruped
    feed = StatusFeed("plain", command=[sys.executable, "-c", f"raise SystemExit({OUTPUT_GONE})"])
    try:
        assert feed._proc is not None
        feed._proc.wait()
        with pytest.raises(BrokenPipeError):
            for _ in range(3):
                feed.show(snapshot)  # type: ignore[arg-type]
    finally:
        feed.close()


def test_stderr_lines_go_above_the_table(
        quadruped: tuple[dict[str, Any], dict[str, Any]], out_file: Any) -> None:
    _, snapshot = quadruped
    saved = sys.stderr
    with StatusFeed("table", stdout=out_file, forward_stderr=True) as feed:
        assert sys.stderr is not saved
        print("warning: canplug.health: device m2, stream reply: stale", file=sys.stderr)
        feed.show(snapshot, final=True)  # type: ignore[arg-type]
    assert sys.stderr is saved
    out_file.seek(0)
    text = ANSI.sub("", out_file.read())
    assert "warning: canplug.health: device m2, stream reply: stale" in text
    assert "device" in text and "fl_hip" in text and "bus front: load" in text
    assert text.index("stale") < text.index("fl_hip")


def test_lines_from_other_threads_and_refreshes_never_mix_on_the_pipe(
        quadruped: tuple[dict[str, Any], dict[str, Any]], out_file: Any) -> None:
    # the watchdog's or a receive thread's log record may come while the loop
    # writes a refresh: each message reaches the display whole
    import threading

    _, snapshot = quadruped
    with StatusFeed("table", stdout=out_file, forward_stderr=True) as feed:
        def chatter(index: int) -> None:
            for line in range(100):
                print(f"warning: thread {index} line {line}", file=sys.stderr)

        threads = [threading.Thread(target=chatter, args=(i,)) for i in range(4)]
        for thread in threads:
            thread.start()
        for _ in range(40):
            feed.show(snapshot)  # type: ignore[arg-type]
        for thread in threads:
            thread.join()
        feed.show(snapshot, final=True)  # type: ignore[arg-type]
    assert feed.failure is None
    out_file.seek(0)
    text = ANSI.sub("", out_file.read())
    for index in range(4):
        for line in range(100):
            assert f"warning: thread {index} line {line}\n" in text, (index, line)
    assert "bus rear: load" in text


def test_the_display_unpickles_plain_data_only() -> None:
    class Evil:
        def __reduce__(self) -> tuple[Any, tuple[str]]:
            return (os.system, ("echo pwned",))

    with pytest.raises(pickle.UnpicklingError, match="plain data"):
        _Unpickler(io.BytesIO(pickle.dumps({"snapshot": Evil()}))).load()
    assert _Unpickler(io.BytesIO(pickle.dumps({"a": [1, 2.5, None, "x", True]}))).load() == \
        {"a": [1, 2.5, None, "x", True]}


def test_the_display_process_refuses_a_broken_stream() -> None:
    result = subprocess.run([sys.executable, "-m", "canplug.cli.display", "--plain"],
                            input=b"\xff\xff\xff\xff garbage", capture_output=True, timeout=60,
                            check=False)
    assert result.returncode == 2
    assert result.stderr.decode().startswith("error: status display:")
    assert b"Traceback" not in result.stderr


# ---- canplug run ---------------------------------------------------------------------

def arm4(tmp_path: Path, channel: str) -> Path:
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8")
    path = tmp_path / "arm4.yaml"
    path.write_text(text.replace("channel: canplug-arm4", f"channel: {channel}-{tmp_path.name}"),
                    encoding="utf-8")
    return path


def test_run_into_a_pipe_prints_one_plain_line_per_refresh(tmp_path: Path, channel: str) -> None:
    config = arm4(tmp_path, channel)
    result = subprocess.run([sys.executable, "-m", "canplug", "run", config.name, "--duration", "1",
                             "--status-interval", "0.1"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) >= 2  # refreshes (the display may skip some on a busy host) and the final one
    assert "\x1b" not in result.stdout
    for line in lines:
        assert re.match(r"canplug t=[\d.]+s unix=[\d.]+ loop [\d.]+/1000Hz p50 \d+us p99 \d+us "
                        r"overruns \d+", line)
        assert " | devices 4: ok " in line
        assert re.search(r" \| pos j1 [+-][\d.]+ j2 [+-][\d.]+ j3 [+-][\d.]+ j4 [+-][\d.]+ \| ", line)
        assert " | bus arm " in line and len(line) <= PLAIN_LINE_MAX
    assert " finalized | " in lines[-1]  # the final snapshot, after the shutdown
    assert "Traceback" not in result.stderr


def test_run_into_a_pipe_closed_by_its_reader_stops_quietly(tmp_path: Path, channel: str) -> None:
    # `canplug run CONFIG | head -1`: the display's output goes away, and the run
    # stops as with --json (the robot does not run on, unseen, for the duration)
    config = arm4(tmp_path, channel)
    proc = subprocess.Popen([sys.executable, "-m", "canplug", "run", config.name, "--duration", "60",
                             "--status-interval", "0.05"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        assert proc.stdout.readline().startswith("canplug t=")
        proc.stdout.close()
        stderr = proc.stderr.read()
        status = proc.wait(timeout=50)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    assert status == 1, stderr
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr


def test_run_on_a_terminal_draws_the_table_in_80_columns(tmp_path: Path, channel: str) -> None:
    pty = pytest.importorskip("pty")
    import fcntl
    import struct
    import termios

    config = arm4(tmp_path, channel)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 80, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "NO_COLOR", "TERM")}
    env["TERM"] = "xterm-256color"
    proc = subprocess.Popen([sys.executable, "-m", "canplug", "run", config.name, "--duration", "1",
                             "--status-interval", "0.1"], cwd=tmp_path, stdin=slave, stdout=slave,
                            stderr=slave, env=env)
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                chunk = os.read(master, 1 << 16)
            except OSError:  # EIO: every writer of the terminal is gone
                break
            if not chunk:
                break
            chunks.append(chunk)
        status = proc.wait(timeout=60)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    raw = b"".join(chunks).decode("utf-8", "replace")
    assert status == 0, raw
    assert "\x1b[" in raw  # a live table: colours and cursor moves
    # a cursor move ends a line of the table (the next frame is drawn over it)
    text = ANSI.sub("", MOVE.sub("\n", raw)).replace("\r", "")
    assert "Traceback" not in text
    assert "…" not in text
    table = [line for line in text.splitlines() if not line.startswith("warning: ")]
    assert all(len(line) <= 80 for line in table), max(table, key=len)
    # the budget warnings, then the table (the last one: the final snapshot)
    assert text.index("warning: bus arm:") < text.index("device")
    final = text[text.rindex("canplug t="):]
    assert "(finalized)" in final.splitlines()[0]
    header = next(line for line in final.splitlines() if line.startswith("device"))
    assert header.split()[:4] == ["device", "joint", "health", "age"]  # arm4's joints: j1..j4
    for joint, name in enumerate(("shoulder_yaw", "shoulder_pitch", "elbow", "wrist"), 1):
        assert re.search(rf"^{name}\s+j{joint}\s+(ok|stale|lost)\s", final, flags=re.MULTILINE), final
    assert "bus arm: load" in final and "loop " in final
