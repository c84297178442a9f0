"""Scale and offset on state and command interfaces (issue 21): units as
data. A state interface is ``signal * scale + offset`` (the signal as
cantools decodes it with the DBC), a command's signal ``(interface - offset)
/ scale``, clamped or refused at the signal's own DBC limits."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest

from canplug import DeviceSpec, load_device_type_file
from canplug.device_build import build_device
from canplug.errors import ConfigError

ACME_DBC = (Path(__file__).resolve().parent.parent / "docs" / "tutorial" / "canplug-acme"
            / "canplug_acme" / "acme_servo.dbc")
DEG = math.pi / 180

TYPE = f"""\
name: scaled_servo
dbc: {ACME_DBC}
addressing: {{scheme: shift, shift: 5}}
feedback:
  reply: {{message: ACME_Feedback, kind: reply}}
commands:
  servo: {{message: ACME_Command, reply: reply}}
state_interfaces:
  position: {{signal: position, scale: pi/180}}          # the DBC says degrees here
  velocity: {{signal: velocity, scale: 2*pi}}            # turns per second
  effort: {{signal: torque, scale: -1}}                  # mounted reversed
  temperature: {{signal: temperature, scope: device, scale: 1, offset: 273.15}}   # kelvin
command_interfaces:
  position: {{signal: position, scale: pi/180}}
  velocity: {{signal: velocity, default: 0, scale: 2*pi}}
  effort: {{signal: torque, default: 0, scale: -1}}
  kp: {{signal: kp, default: 0}}
  kd: {{signal: kd, default: 0, scale: 0.5, offset: 0.1}}
"""


@pytest.fixture
def scaled(tmp_path: Path):  # type: ignore[no-untyped-def]
    path = tmp_path / "scaled.yaml"
    path.write_text(TYPE, encoding="utf-8")
    return load_device_type_file(path)


def _device(device_type, **extra):  # type: ignore[no-untyped-def]
    return build_device(DeviceSpec(name="s1", type="scaled_servo", node_id=2, **extra), device_type)


def test_state_interfaces_are_cantools_then_the_declared_scale(scaled) -> None:  # type: ignore[no-untyped-def]
    device = _device(scaled)
    db = cantools.database.load_file(str(ACME_DBC))
    data = bytes(db.get_message_by_name("ACME_Feedback").encode(
        {"position": 12.345, "velocity": -1.5, "torque": 2.25, "temperature": 31}))
    (route, handler), = device.rx_routes()
    assert handler(can.Message(arbitration_id=route.wire_id, data=data, is_extended_id=False), 1)
    oracle = db.get_message_by_name("ACME_Feedback").decode(data, decode_choices=False)
    assert device.state["position"] == oracle["position"] * (math.pi / 180)
    assert device.state["velocity"] == oracle["velocity"] * (2 * math.pi)
    assert device.state["effort"] == oracle["torque"] * -1.0
    assert device.state["temperature"] == oracle["temperature"] * 1.0 + 273.15


def test_commands_are_the_declared_inverse_then_cantools(scaled) -> None:  # type: ignore[no-untyped-def]
    device = _device(scaled)
    values = {"position": 0.3, "velocity": 1.0, "effort": 1.5, "kp": 20.0, "kd": 0.6}
    msg = device.encode_command(device.command_messages[0], values)
    assert msg is not None
    db = cantools.database.load_file(str(ACME_DBC))
    expected = db.get_message_by_name("ACME_Command").encode(
        {"position": 0.3 / (math.pi / 180), "velocity": 1.0 / (2 * math.pi),
         "torque": 1.5 / -1.0, "kp": 20.0, "kd": (0.6 - 0.1) / 0.5})
    assert bytes(msg.data) == bytes(expected)


def test_a_scaled_command_clamps_at_its_signals_limits(scaled) -> None:  # type: ignore[no-untyped-def]
    device = _device(scaled)
    # 1000 rad is 57296 degrees: beyond the signal's 32.767 (its DBC limit, in degrees)
    values = {"position": 1000.0, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.1}
    msg = device.encode_command(device.command_messages[0], values)
    assert msg is not None and device.clamped == 1
    decoded = cantools.database.load_file(str(ACME_DBC)).decode_message(
        "ACME_Command", bytes(msg.data))
    assert decoded["position"] == pytest.approx(32.767)


def test_reject_judges_the_signal_value(scaled) -> None:  # type: ignore[no-untyped-def]
    device = _device(scaled, out_of_range={"position": "reject"})
    command = device.command_messages[0]
    inside = {"position": 30 * DEG, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.1}
    assert device.encode_command(command, inside) is not None  # 30 degrees: inside 32.767
    outside = dict(inside, position=40 * DEG)  # 40 degrees: beyond
    assert device.encode_command(command, outside) is None
    assert device.rejected == 1


@pytest.mark.parametrize(("scale", "expected"), [("pi/180", math.pi / 180), ("2*pi", 2 * math.pi),
                                                   ("-0.01*pi/180", -0.01 * math.pi / 180),
                                                   ("1e-3", 1e-3), (0.5, 0.5)])
def test_a_scale_is_a_number_or_a_product_of_numbers_and_pi(tmp_path: Path, scale: object,
                                                           expected: float) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(TYPE.replace("scale: pi/180}          #", f"scale: {scale}}}  #"),
                    encoding="utf-8")
    spec = load_device_type_file(path).spec
    assert spec.state_interfaces["position"].scale == expected


@pytest.mark.parametrize(("scale", "says"), [
    ("0", "expected a scale of magnitude"), ("pi**2", "expected a number or a product"),
    ("1/0", "no division by 0"), ("1e20", "less than or equal to")])
def test_a_bad_scale_is_one_located_line(tmp_path: Path, scale: str, says: str) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(TYPE.replace("scale: pi/180}          #", f"scale: '{scale}'}}  #"),
                    encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_device_type_file(path)
    exc = err.value
    assert exc.file == str(path) and exc.line == 9, exc
    assert exc.key_path == "state_interfaces.position.scale"
    assert says in exc.message and "\n" not in str(exc)


def test_odrive_is_turns_on_the_wire_radians_at_the_interfaces(registry) -> None:  # type: ignore[no-untyped-def]
    device_type = registry.device_types["odrive_position"]
    assert type(device_type).convert_feedback is type(device_type).__mro__[-2].convert_feedback
    device = build_device(DeviceSpec(name="a0", type="odrive_position", node_id=3), device_type)
    encoder = device.stream_named("encoder")
    db = cantools.database.load_file(str(device_type.spec.dbc))
    message = db.get_message_by_name("Get_Encoder_Estimates")
    data = bytes(message.encode({"Pos_Estimate": 1.25, "Vel_Estimate": -0.5}))
    handler = dict((id(r), h) for r, h in device.rx_routes())[id(encoder.route)]
    handler(can.Message(arbitration_id=encoder.route.wire_id, data=data, is_extended_id=False), 1)
    assert device.state["position"] == 1.25 * (2 * math.pi)
    assert device.state["velocity"] == -0.5 * (2 * math.pi)
    msg = device.encode_command(device.command_messages[0],
                                {"position": math.pi, "velocity": 0.0, "effort": 0.5})
    assert msg is not None
    sent = db.get_message_by_name("Set_Input_Pos").decode(bytes(msg.data))
    assert sent["Input_Pos"] == pytest.approx(0.5)  # half a turn
