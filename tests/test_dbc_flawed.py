"""A real DBC with one flawed message (issue 21, item 7): the file loads (as
cantools' ``strict=False`` loads it), one warning names the flawed messages,
and only a device type that uses one is refused, in one located line naming
the message and the flaw."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from canplug import load_device_type_file
from canplug.errors import DeviceTypeError
from canplug.codec import compile_message
from canplug.dbc import load_dbc, message_flaw

DBC = Path(__file__).resolve().parent / "data" / "flawed_message.dbc"


def _type_file(tmp_path: Path, message: str) -> Path:
    dbc = tmp_path / "sensor.dbc"
    dbc.write_bytes(DBC.read_bytes())
    path = tmp_path / "sensor.yaml"
    path.write_text(
        "name: flawed_sensor\n"
        "dbc: sensor.dbc\n"
        "addressing: {scheme: offset}\n"
        "feedback:\n"
        f"  data: {{message: {message}, kind: broadcast, period_ms: 10}}\n", encoding="utf-8")
    return path


def test_each_message_is_judged_alone() -> None:
    db = load_dbc(DBC)
    flaws = {m.name: message_flaw(m) for m in db.messages}
    assert flaws["Sensor_Good"] is None
    assert flaws["Sensor_Overlap"] == ("The signals status and counter are overlapping in "
                                       "message Sensor_Overlap")
    assert flaws["Sensor_TooLong"] == "The signal wide does not fit in message Sensor_TooLong"
    codec = compile_message(db, "Sensor_Good")
    assert codec.decode(bytes([0x10, 0x27, 0xF6, 0, 0, 0, 0, 0])) == {"speed": 1000.0,
                                                                        "temperature": -10.0}


def test_a_flawed_message_is_refused_where_it_is_used() -> None:
    db = load_dbc(DBC)
    with pytest.raises(Exception) as err:
        compile_message(db, "Sensor_Overlap", source=str(DBC))
    text = str(err.value)
    assert "Sensor_Overlap" in text and "overlapping" in text and "\n" not in text


def test_a_type_using_only_sound_messages_loads(tmp_path: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="canplug.dbc")
    device_type = load_device_type_file(_type_file(tmp_path, "Sensor_Good"))
    assert device_type.name == "flawed_sensor"
    again = load_device_type_file(_type_file(tmp_path, "Sensor_Good"))
    assert again.name == "flawed_sensor"
    warnings = [r.getMessage() for r in caplog.records if r.name == "canplug.dbc"]
    assert len(warnings) == 1, warnings  # once per file, however often it is used
    assert "2 message(s) with a flawed layout" in warnings[0]
    assert "Sensor_Overlap" in warnings[0] and "Sensor_TooLong" in warnings[0]


def test_a_type_using_a_flawed_message_is_refused_at_its_key(tmp_path: Path) -> None:
    path = _type_file(tmp_path, "Sensor_Overlap")
    with pytest.raises(DeviceTypeError) as err:
        load_device_type_file(path)
    exc = err.value
    assert exc.file == str(path)
    assert exc.line == 5 and exc.key_path == "feedback.data.message"
    assert "message Sensor_Overlap" in exc.message and "overlapping" in exc.message


def test_check_says_it_in_one_line(tmp_path: Path) -> None:
    path = _type_file(tmp_path, "Sensor_TooLong")
    config = tmp_path / "config.yaml"
    config.write_text("device_types: [sensor.yaml]\n"
                      "bus: {interface: virtual, channel: flawed, bitrate: 1000000}\n"
                      "devices:\n  - {name: s1, type: flawed_sensor, node_id: 1}\n",
                      encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "check", str(config)],
                            capture_output=True, text=True, timeout=60, check=False, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, result.stderr
    assert f"{path}:5: feedback.data.message:" in errors[0]
    assert "Sensor_TooLong" in errors[0] and "does not fit" in errors[0]
