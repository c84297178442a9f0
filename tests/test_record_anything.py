"""Record anything, drive nothing: ``canplug record CONFIG FILE`` only
listens (no device enabled, no frame sent), rotating through python-can's
rotating loggers; ``--record`` on ``act``, ``scan`` (tests/test_scan.py),
``tune``, ``sim`` (tests/test_sim_process.py) and ``decode --follow``; ``act``
waits for the reply an action declares and shows it; ``--interface`` /
``--channel`` replace the configuration's bus. Every recording is read back
by python-can's own reader."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from canplug.cli import main

from conftest import EXAMPLES, drain

IMU_IDS = {0x300, 0x310, 0x320}  # the IMU's broadcasts at node 0: orientation, rate, acceleration


def _frames(path: Path) -> list[can.Message]:
    with can.LogReader(path) as reader:
        return list(reader)


def _quad(tmp_path: Path, channel: str) -> Path:
    text = (EXAMPLES / "quadruped.yaml").read_text(encoding="utf-8")
    text = re.sub(r"channel: ([\w-]+)", lambda m: f"channel: {m.group(1)}-{channel}", text)
    path = tmp_path / "quad.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _arm(tmp_path: Path, channel: str, extra: str = "") -> Path:
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8").replace(
        "channel: canplug-arm4", f"channel: {channel}")
    path = tmp_path / "arm4.yaml"
    path.write_text(text + extra, encoding="utf-8")
    return path


def test_record_listens_and_sends_nothing(tmp_path: Path, channel: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """The quadruped, simulated: only the IMU talks unasked. Recorded are its
    broadcasts, every one received; on the bus (a second listener) not one
    frame of the host: no enable frame, no query, no command."""
    config = _quad(tmp_path, channel)
    front = f"canplug-quad-front-{channel}"
    listener = can.Bus(interface="virtual", channel=front, receive_own_messages=False)
    try:
        assert main(["record", str(config), str(tmp_path / "quiet.log"), "--duration", "0.5"]) == 0
        seen = drain(listener)
    finally:
        listener.shutdown()
    out = capsys.readouterr()
    assert re.fullmatch(r"recorded \d+ frames to .*quiet\.log over 0\.\d s \(0 sent\)\n", out.out)
    assert "nothing is sent" in out.err and "warning" not in out.err
    frames = _frames(tmp_path / "quiet.log")
    assert frames and all(m.is_rx for m in frames)
    assert {m.arbitration_id - 1 for m in frames} <= IMU_IDS  # the IMU is node 1
    assert seen and {m.arbitration_id - 1 for m in seen} <= IMU_IDS  # only the IMU spoke


def test_record_rotates_by_size_and_by_time(tmp_path: Path, channel: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    config = _quad(tmp_path, channel)
    sized = tmp_path / "sized" / "bus.log"
    sized.parent.mkdir()
    assert main(["record", str(config), str(sized), "--duration", "0.8", "--rotate-bytes", "2k"]) == 0
    total = int(re.search(r"recorded (\d+) frames", capsys.readouterr().out).group(1))  # type: ignore[union-attr]
    files = sorted(sized.parent.iterdir())
    assert len(files) >= 3 and sized in files  # the newest keeps the name; python-can renames the full
    assert all(re.fullmatch(r"bus(_\d{4}-\d\d-\d\dT\d{6}_#\d{3})?\.log", f.name) for f in files)
    counts = [len(_frames(f)) for f in files]
    assert sum(counts) == total
    assert all(f.stat().st_size <= 2000 + 100 for f in files if f != sized)  # rolled at 2 kB
    timed = tmp_path / "timed" / "bus.blf"
    timed.parent.mkdir()
    assert main(["record", str(config), str(timed), "--duration", "1.0", "--rotate-s", "0.3"]) == 0
    capsys.readouterr()
    files = sorted(timed.parent.iterdir())
    assert 3 <= len(files) <= 5, files
    for path in files:
        stamps = [m.timestamp for m in _frames(path)]
        assert stamps and stamps[-1] - stamps[0] < 0.3 + 0.05, path  # each file spans < 0.3 s
    bad = main(["record", str(config), str(tmp_path / "x.trc"), "--rotate-s", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert bad == 2 and err[-1] == ("error: canplug record " + str(tmp_path / "x.trc") +
                                    ": python-can's rotating loggers write .asc, .blf, .csv, .log, "
                                    "not gzipped; found .trc")


def test_record_ends_on_a_signal_with_the_file_complete(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "canplug", "record",
                             str(EXAMPLES / "quadruped.yaml"), "sig.blf"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    assert "listening on" in proc.stderr.readline()
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130
    frames = _frames(tmp_path / "sig.blf")
    assert out.startswith(f"recorded {len(frames)} frames to sig.blf") and "(0 sent)" in out
    assert frames and all(m.is_rx for m in frames)


def test_act_waits_for_the_reply_and_shows_it(tmp_path: Path, channel: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """set_zero declares a reply (the MIT reply): act shows it, decoded, and
    the state interfaces it sets: the new position, near 0 (the offset)."""
    config = _arm(tmp_path, channel)
    log = tmp_path / "act.log"
    assert main(["act", str(config), "elbow", "set_zero", "--record", str(log)]) == 0
    line = capsys.readouterr().out.strip()
    assert re.match(r"elbow: sent set_zero on wire id 0x3 \(MIT_Command\), payload fffffffffffffffe; "
                    r"reply \(stream reply, MIT_Reply\) after [\d.]+ ms: driver_id=3 position=[-\d.e]+ "
                    r"velocity=[-\d.e]+ torque=[-\d.e]+ temperature=25 error_code=0; so position "
                    r"[-\d.e]+ rad, velocity [-\d.e]+ rad/s, effort [-\d.e]+ N·m, temperature 25 °C",
                    line), line
    frames = _frames(log)  # python-can reads it: the action out, the reply in, nothing else
    assert [(m.is_rx, m.arbitration_id, bytes(m.data)[:1]) for m in frames] == [
        (False, 3, b"\xff"), (True, 0, b"\x03")]
    assert main(["act", str(config), "elbow", "set_zero", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["reply"]["message"] == "MIT_Reply"
    assert abs(record["reply"]["state"]["position"]) < 1e-3  # zeroed: the new offset
    assert record["reply"]["signals"]["driver_id"] == 3 and record["unix_s"] > 1e9


def test_act_says_so_when_the_reply_does_not_come(tmp_path: Path, channel: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n"
            "  - {name: m1, type: cubemars_ak80_9, node_id: 1, sim: {silent: [[0, 60]]}}\n"
            "simulate: true\n")
    config = tmp_path / "silent.yaml"
    config.write_text(text, encoding="utf-8")
    assert main(["act", str(config), "m1", "set_zero", "--timeout-ms", "50"]) == 1
    captured = capsys.readouterr()
    assert captured.out.strip().endswith("no reply on stream reply (MIT_Reply) within 50 ms")
    assert captured.err.strip() == "error: m1: set_zero: the reply it declares did not come"


def test_channel_and_interface_replace_the_configurations_bus(
        tmp_path: Path, channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    config = _arm(tmp_path, channel)
    other = f"{channel}-other"
    listener = can.Bus(interface="virtual", channel=other, receive_own_messages=False)
    try:
        assert main(["act", str(config), "wrist", "set_zero", "--channel", other]) == 0
        assert main(["run", str(config), "--channel", other, "--duration", "0.2", "--json"]) == 0
        seen = drain(listener)
    finally:
        listener.shutdown()
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("wrist: sent set_zero on wire id 0x4")
    assert json.loads(out[-1])["lifecycle"] == "finalized"
    assert any(m.arbitration_id == 4 for m in seen)  # the frames went out on the other channel
    assert main(["run", str(config), "--interface", "nonesuch", "--duration", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --interface nonesuch: interface: expected a "
                                               "python-can interface")
    assert main(["decode", "--follow", str(_quad(tmp_path, channel)), "--interface", "virtual"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --interface virtual: the configuration has 2 buses (front, rear); "
                   "expected one, or the bus to replace named (--bus NAME)"]


def test_decode_follow_records_what_it_decodes(tmp_path: Path, channel: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    config = _arm(tmp_path, channel, "").read_text(encoding="utf-8").replace("simulate: true",
                                                                                "simulate: false")
    path = tmp_path / "live.yaml"
    path.write_text(config, encoding="utf-8")
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    stop = threading.Event()

    def send() -> None:
        k = 0
        while not stop.wait(0.002) and k < 10_000:
            sender.send(can.Message(arbitration_id=0, data=bytes([1 + k % 4, 0x7F, 0xFF, 0x80, 8,
                                                                  0, 0x41, 0]), is_extended_id=False))
            k += 1

    thread = threading.Thread(target=send, name="test-sender")
    thread.start()
    try:
        assert main(["decode", "--follow", str(path), "--count", "6", "--json",
                     "--record", str(tmp_path / "follow.log")]) == 0
    finally:
        stop.set()
        thread.join()
        sender.shutdown()
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    frames = _frames(tmp_path / "follow.log")
    assert len(frames) >= 6 and all(m.is_rx for m in frames)
    assert [round(m.timestamp, 6) for m in frames[:6]] == [round(r["unix_s"], 6) for r in records]
    assert main(["decode", str(tmp_path / "follow.log"), str(path), "--record", "x.log"]) == 2
    assert "expected --follow" in capsys.readouterr().err


def test_tune_records_every_step(tmp_path: Path, channel: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    config = _arm(tmp_path, channel)
    log = tmp_path / "tune.blf"
    status = main(["tune", str(config), "--fast", "--window", "0.1", "--grid", "2", "--json",
                   "--record", str(log)])
    capsys.readouterr()
    assert status in (0, 1)
    frames = _frames(log)
    sent = [m for m in frames if not m.is_rx]
    assert sent and len(frames) > len(sent)
    # every step enabled its actuators: more than one enter-motor-mode per device
    enters = [m for m in sent if bytes(m.data) == bytes.fromhex("fffffffffffffffc")]
    assert len(enters) >= 2 * 4


def test_act_shows_the_rmdx_set_zero_offset(tmp_path: Path, channel: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """RMD-X's 0x64 (write the current position as zero) answers with the
    encoder offset it wrote: act shows it, decoded, in its unit."""
    text = (EXAMPLES / "rmdx3.yaml").read_text(encoding="utf-8")
    config = tmp_path / "rmdx3.yaml"
    config.write_text(re.sub(r"channel: ([\w-]+)", f"channel: {channel}", text), encoding="utf-8")
    assert main(["act", str(config), "base", "set_zero", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    reply = record["reply"]
    assert (reply["stream"], reply["message"]) == ("zero_offset", "RMD_Reply")
    assert reply["signals"]["command"] == 0x64 and "encoder_offset" in reply["signals"]
    assert reply["state"] == {"encoder_offset": reply["signals"]["encoder_offset"]}


def test_a_bag_without_rosbags_is_one_line_naming_the_extra(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "rosbags", None)  # as if not installed
    for argv in (["run", str(EXAMPLES / "arm4.yaml"), "--duration", "0", "--bag", str(tmp_path / "b")],
                 ["bag", str(tmp_path / "x.blf"), str(EXAMPLES / "arm4.yaml"), str(tmp_path / "c")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].endswith('needs rosbags, which is not installed: '
                                                 'pip install "canplug[bag]"'), err
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
