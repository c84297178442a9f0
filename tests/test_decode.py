"""``canplug decode``: every frame of a log (or of a live bus with
``--follow``) as the configuration sees it, through the engine's own routes
and codecs: commands, actions, replies told apart by their node signal,
query requests; ``unknown`` and ``malformed`` for the rest."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import can
import pytest

from canplug import FakeClock, Registry, load_config_text
from canplug.cli import main
from canplug.tools.wire_map import WireMap
from canplug.recording import Recorder
from canplug.system import CanSystem
from canplug.app import build_app

from conftest import arm_yaml

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
# MIT reply of driver 2: position 0 (0x8000), velocity 0 (0x800), torque 0 (0x800),
# 25 °C (0x41: 40 °C offset), no fault
REPLY_2 = bytes.fromhex("0280008008004100")
COMMAND = bytes.fromhex("8000800000000800")  # position 0, every gain 0


def _config(tmp_path: Path, channel: str) -> Path:
    config = tmp_path / "config.yaml"
    config.write_text(arm_yaml(channel, 2), encoding="utf-8")
    return config


def _wire(channel: str, registry: Registry) -> WireMap:
    system = CanSystem(load_config_text(arm_yaml(channel, 2)), registry.device_types)
    return WireMap(system.devices)


def _msg(ident: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False, **kw)  # type: ignore[arg-type]


def test_the_wire_map_names_every_role(channel: str, registry: Registry) -> None:
    wire = _wire(channel, registry)
    command = wire.decode("can0", _msg(2, COMMAND), True)
    assert (command.status, command.device, command.role and command.role.label) == \
        ("ok", "m2", "command mit")
    assert command.command_values() == pytest.approx(
        {"position": 0.0, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.0}, abs=0.02)
    enter = wire.decode("can0", _msg(1, ENTER), True)
    assert (enter.device, enter.role and enter.role.label, enter.signals) == \
        ("m1", "action enter_motor_mode", {})
    reply = wire.decode("can0", _msg(0, REPLY_2), False)  # one id for all: the node in byte 0
    assert (reply.status, reply.device, reply.message) == ("ok", "m2", "MIT_Reply")
    assert reply.signals["driver_id"] == 2 and reply.signals["temperature"] == 25
    assert reply.command_values() == {}


def test_unknown_and_malformed(channel: str, registry: Registry) -> None:
    wire = _wire(channel, registry)
    assert wire.decode("can0", _msg(0x7FF, b"\x01"), False).status == "unknown"
    assert wire.decode("other", _msg(1, COMMAND), True).status == "unknown"  # not on that bus
    # a reply naming node 9: no device of this config
    assert wire.decode("can0", _msg(0, bytes([9]) + REPLY_2[1:]), False).status == "unknown"
    short = wire.decode("can0", _msg(0, REPLY_2[:3]), False)
    assert (short.status, short.device) == ("malformed", "m2")
    assert "lacks signal" in (short.reason or "")
    empty = wire.decode("can0", _msg(0, b""), False)
    assert empty.status == "malformed" and "do not hold 'driver_id'" in (empty.reason or "")
    cut = wire.decode("can0", _msg(1, COMMAND[:5]), True)
    assert cut.status == "malformed" and "expected 8 bytes, found 5" in (cut.reason or "")
    assert wire.decode("can0", can.Message(is_error_frame=True), False).status == "error_frame"


def test_direction_is_inferred_from_the_wire_id(channel: str, registry: Registry) -> None:
    wire = _wire(channel, registry)
    assert wire.infer_sent("can0", _msg(1, COMMAND))  # only the host sends on a command's id
    assert not wire.infer_sent("can0", _msg(0, REPLY_2))  # a feedback stream's id
    assert not wire.infer_sent("can0", _msg(0x7FF, b""))  # unknown: as received


def _recorded(tmp_path: Path, channel: str, registry: Registry, suffix: str) -> tuple[Path, Path]:
    config = _config(tmp_path, channel)
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    log = tmp_path / f"run{suffix}"
    recorder = Recorder(log, ["can0"], stamp=lambda: clock.now_ns() / 1e9)
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(cycles=5)
    finally:
        app.stop()
        recorder.close()
    return log, config


@pytest.mark.parametrize("suffix, arrow", [(".blf", ""), (".csv", "?")])
def test_decode_a_recorded_run(tmp_path: Path, channel: str, registry: Registry, suffix: str,
                               arrow: str, capsys: pytest.CaptureFixture[str]) -> None:
    log, config = _recorded(tmp_path, channel, registry, suffix)
    assert main(["decode", str(log), str(config)]) == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines()]
    # enable x2, then per cycle: the replies drained, the two commands; exit x2
    assert lines[0][:6] == ["0.000000", "can0", "tx" + arrow, "m1", "action", "enter_motor_mode"]
    assert lines[-1][2:6] == ["tx" + arrow, "m2", "action", "exit_motor_mode"]
    kinds = [(line[2], line[3], line[4], line[5]) for line in lines]
    assert kinds.count(("tx" + arrow, "m1", "command", "mit")) == 5
    assert kinds.count(("rx" + arrow, "m2", "stream", "reply")) == 5
    reply = next(line for line in lines if line[4:6] == ["stream", "reply"])
    assert reply[6] == "(MIT_Reply)" and reply[7].startswith("driver_id=")
    assert {line[1] for line in lines} == {"can0"}


def test_decode_json_and_unknown_lines(tmp_path: Path, channel: str,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    config = _config(tmp_path, channel)
    log = tmp_path / "mixed.log"
    writer = can.Logger(log)
    for t, msg in enumerate([_msg(1, COMMAND, is_rx=False), _msg(0, REPLY_2), _msg(0x123, b"\xab"),
                             _msg(0, REPLY_2[:2])]):
        msg.timestamp = 100.0 + t
        msg.channel = "can0"
        writer.on_message_received(msg)
    writer.stop()
    assert main(["decode", str(log), str(config)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].split()[2:] == ["rx", "-", "unknown", "0x123", "[1]", "ab"]
    assert "m2  stream reply (MIT_Reply)  malformed:" in lines[3]
    assert main(["decode", str(log), str(config), "--json"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["t_s"], r["status"], r["device"], r["direction"]) for r in records] == [
        (0.0, "ok", "m1", "tx"), (1.0, "ok", "m2", "rx"), (2.0, "unknown", None, "rx"),
        (3.0, "malformed", "m2", "rx")]
    assert records[0]["signals"]["p_des"] == pytest.approx(0.0, abs=1e-3)
    # each line carries the frame's own wall-clock time, to join with snapshots and logs
    assert [r["unix_s"] for r in records] == [100.0, 101.0, 102.0, 103.0]


def test_decode_follows_a_live_bus(tmp_path: Path, channel: str,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    """--follow opens the config's bus and decodes what comes until --count."""
    config = _config(tmp_path, channel)
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    stop = threading.Event()
    frames = [_msg(1, COMMAND), _msg(0, REPLY_2), _msg(0x7FF, b"\x01")]

    def send() -> None:  # until the decoder has had its fill: no race with its opening
        k = 0
        while not stop.wait(0.002) and k < 100_000:
            sender.send(frames[k % len(frames)])
            k += 1

    thread = threading.Thread(target=send, name="test-sender")
    thread.start()
    try:
        assert main(["decode", "--follow", str(config), "--count", "9"]) == 0
    finally:
        stop.set()
        thread.join()
        sender.shutdown()
    lines = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 9
    for line in lines:
        if line[3] == "m1":
            assert line[2:6] == ["tx?", "m1", "command", "mit"]
        elif line[3] == "m2":
            assert line[2:6] == ["rx?", "m2", "stream", "reply"]
        else:
            assert line[2:5] == ["rx?", "-", "unknown"]
    assert {line[3] for line in lines} == {"m1", "m2", "-"}


@pytest.mark.parametrize("args, words", [
    (["decode", "{config}"], "expected LOG and CONFIG"),
    (["decode", "--follow", "{log}", "{config}"], "expected CONFIG alone with --follow"),
    (["decode", "{log}", "{config}", "--count", "0"], "expected a count >= 1"),
])
def test_decode_usage_errors_are_one_line(tmp_path: Path, channel: str, args: list[str], words: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    config = _config(tmp_path, channel)
    log = tmp_path / "x.log"
    log.write_text("(1.0) can0 001#00\n", encoding="utf-8")
    argv = [a.format(config=config, log=log) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], err
