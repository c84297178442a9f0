"""canplug's ODrive CAN Simple DBC (firmware 0.6.x) against the protocol.

The expected values below are written from ODrive's published protocol
documentation (docs/devices/odrive.md lists the sources), not read back from
the DBC: each test fails if the DBC drifts from the protocol.
"""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Database, Message

import canplug_odrive

DBC_NAME = "odrive_cansimple.dbc"

# cmd_id, DLC and sender of every message of CAN Simple, firmware 0.6.x.
MESSAGES: dict[str, tuple[int, int, str]] = {
    "Get_Version": (0x00, 8, "ODrive"),
    "Heartbeat": (0x01, 8, "ODrive"),
    "Estop": (0x02, 0, "Host"),
    "Get_Error": (0x03, 8, "ODrive"),
    "RxSdo": (0x04, 8, "Host"),
    "TxSdo": (0x05, 8, "ODrive"),
    "Address": (0x06, 8, "Host"),  # both directions
    "Set_Axis_State": (0x07, 8, "Host"),
    "Get_Encoder_Estimates": (0x09, 8, "ODrive"),
    "Set_Controller_Mode": (0x0B, 8, "Host"),
    "Set_Input_Pos": (0x0C, 8, "Host"),
    "Set_Input_Vel": (0x0D, 8, "Host"),
    "Set_Input_Torque": (0x0E, 8, "Host"),
    "Set_Limits": (0x0F, 8, "Host"),
    "Set_Traj_Vel_Limit": (0x11, 8, "Host"),
    "Set_Traj_Accel_Limits": (0x12, 8, "Host"),
    "Set_Traj_Inertia": (0x13, 8, "Host"),
    "Get_Iq": (0x14, 8, "ODrive"),
    "Get_Temperature": (0x15, 8, "ODrive"),
    "Reboot": (0x16, 1, "Host"),
    "Get_Bus_Voltage_Current": (0x17, 8, "ODrive"),
    "Clear_Errors": (0x18, 1, "Host"),
    "Set_Absolute_Position": (0x19, 8, "Host"),
    "Set_Pos_Gain": (0x1A, 8, "Host"),
    "Set_Vel_Gains": (0x1B, 8, "Host"),
    "Get_Torques": (0x1C, 8, "ODrive"),
    "Get_Powers": (0x1D, 8, "ODrive"),
    "Enter_DFU_Mode": (0x1F, 0, "Host"),
}

# IEEE float32 signals, in byte order (bytes 0..3, then 4..7), with their units.
FLOAT_SIGNALS: dict[str, list[tuple[str, str]]] = {
    "Get_Encoder_Estimates": [("Pos_Estimate", "rev"), ("Vel_Estimate", "rev/s")],
    "Set_Input_Pos": [("Input_Pos", "rev")],
    "Set_Input_Vel": [("Input_Vel", "rev/s"), ("Input_Torque_FF", "Nm")],
    "Set_Input_Torque": [("Input_Torque", "Nm")],
    "Set_Limits": [("Velocity_Limit", "rev/s"), ("Current_Limit", "A")],
    "Set_Traj_Vel_Limit": [("Traj_Vel_Limit", "rev/s")],
    "Set_Traj_Accel_Limits": [("Traj_Accel_Limit", "rev/s^2"), ("Traj_Decel_Limit", "rev/s^2")],
    "Set_Traj_Inertia": [("Traj_Inertia", "Nm/(rev/s^2)")],
    "Get_Iq": [("Iq_Setpoint", "A"), ("Iq_Measured", "A")],
    "Get_Temperature": [("FET_Temperature", "degC"), ("Motor_Temperature", "degC")],
    "Get_Bus_Voltage_Current": [("Bus_Voltage", "V"), ("Bus_Current", "A")],
    "Set_Absolute_Position": [("Position", "rev")],
    "Set_Pos_Gain": [("Pos_Gain", "(rev/s)/rev")],
    "Set_Vel_Gains": [("Vel_Gain", "Nm/(rev/s)"), ("Vel_Integrator_Gain", "Nm/rev")],
    "Get_Torques": [("Torque_Target", "Nm"), ("Torque_Estimate", "Nm")],
    "Get_Powers": [("Electrical_Power", "W"), ("Mechanical_Power", "W")],
}

# Limits, gains and the trajectory inertia cannot be negative; every other float
# (setpoints and feedback) has no bound the protocol or physics gives.
NON_NEGATIVE = {"Velocity_Limit", "Current_Limit", "Traj_Vel_Limit", "Traj_Accel_Limit",
                "Traj_Decel_Limit", "Traj_Inertia", "Pos_Gain", "Vel_Gain", "Vel_Integrator_Gain"}

AXIS_STATE = {
    0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
    4: "MOTOR_CALIBRATION", 5: "SENSORLESS_CONTROL", 6: "ENCODER_INDEX_SEARCH",
    7: "ENCODER_OFFSET_CALIBRATION", 8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN",
    10: "ENCODER_DIR_FIND", 11: "HOMING", 12: "ENCODER_HALL_POLARITY_CALIBRATION",
    13: "ENCODER_HALL_PHASE_CALIBRATION", 14: "ANTICOGGING_CALIBRATION",
}

# ODrive.Error (0.6.x): the axis error of the heartbeat, active errors, disarm reason.
ODRIVE_ERROR = {
    0x00000000: "NONE", 0x00000001: "INITIALIZING", 0x00000002: "SYSTEM_LEVEL",
    0x00000004: "TIMING_ERROR", 0x00000008: "MISSING_ESTIMATE", 0x00000010: "BAD_CONFIG",
    0x00000020: "DRV_FAULT", 0x00000040: "MISSING_INPUT", 0x00000100: "DC_BUS_OVER_VOLTAGE",
    0x00000200: "DC_BUS_UNDER_VOLTAGE", 0x00000400: "DC_BUS_OVER_CURRENT",
    0x00000800: "DC_BUS_OVER_REGEN_CURRENT", 0x00001000: "CURRENT_LIMIT_VIOLATION",
    0x00002000: "MOTOR_OVER_TEMP", 0x00004000: "INVERTER_OVER_TEMP",
    0x00008000: "VELOCITY_LIMIT_VIOLATION", 0x00010000: "POSITION_LIMIT_VIOLATION",
    0x01000000: "WATCHDOG_TIMER_EXPIRED", 0x02000000: "ESTOP_REQUESTED",
    0x04000000: "SPINOUT_DETECTED", 0x08000000: "BRAKE_RESISTOR_DISARMED",
    0x10000000: "THERMISTOR_DISCONNECTED", 0x40000000: "CALIBRATION_ERROR",
}

PROCEDURE_RESULT = {
    0: "SUCCESS", 1: "BUSY", 2: "CANCELLED", 3: "DISARMED", 4: "NO_RESPONSE",
    5: "POLE_PAIR_CPR_MISMATCH", 6: "PHASE_RESISTANCE_OUT_OF_RANGE",
    7: "PHASE_INDUCTANCE_OUT_OF_RANGE", 8: "UNBALANCED_PHASES", 9: "INVALID_MOTOR_TYPE",
    10: "ILLEGAL_HALL_STATE", 11: "TIMEOUT", 12: "HOMING_WITHOUT_ENDSTOP", 13: "INVALID_STATE",
    14: "NOT_CALIBRATED", 15: "NOT_CONVERGING",
}

CONTROL_MODE = {0: "VOLTAGE_CONTROL", 1: "TORQUE_CONTROL", 2: "VELOCITY_CONTROL",
                3: "POSITION_CONTROL"}

INPUT_MODE = {0: "INACTIVE", 1: "PASSTHROUGH", 2: "VEL_RAMP", 3: "POS_FILTER",
              4: "MIX_CHANNELS", 5: "TRAP_TRAJ", 6: "TORQUE_RAMP", 7: "MIRROR", 8: "TUNING"}

# How the host gets each ODrive-to-host message.
RTR_QUERIES = {"Get_Version", "Get_Error", "Get_Encoder_Estimates", "Get_Iq", "Get_Temperature",
               "Get_Bus_Voltage_Current", "Get_Torques", "Get_Powers", "Address"}
BROADCASTS = {"Heartbeat": 100, "Get_Encoder_Estimates": 10}  # default period, ms
NO_REPLY = {"Estop", "Set_Axis_State", "Set_Controller_Mode", "Set_Input_Pos", "Set_Input_Vel",
            "Set_Input_Torque", "Set_Limits", "Set_Traj_Vel_Limit", "Set_Traj_Accel_Limits",
            "Set_Traj_Inertia", "Reboot", "Clear_Errors", "Set_Absolute_Position",
            "Set_Pos_Gain", "Set_Vel_Gains", "Enter_DFU_Mode"}

# Limits a tool derives from a float signal's integer raw width: the defect class.
INTEGER_RAW_LIMITS = {0.0, float(2**32 - 1), float(-(2**31)), float(2**31 - 1),
                      float(-(2**63)), float(2**63 - 1), float(2**64 - 1)}
FLOAT32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


@pytest.fixture(scope="module")
def path() -> Path:
    return Path(canplug_odrive.__file__).resolve().parent / DBC_NAME


@pytest.fixture(scope="module")
def db(path: Path) -> Database:
    loaded = cantools.database.load_file(str(path), strict=True)  # cantools' default encoding
    assert isinstance(loaded, Database)
    return loaded


def _message(db: Database, name: str) -> Message:
    return db.get_message_by_name(name)


def _decode(msg: Message, data: bytes, choices: bool = True) -> dict[str, object]:
    """``msg.decode`` of one (non-multiplexed) frame, typed as the dict it is."""
    decoded = msg.decode(data, decode_choices=choices)
    assert isinstance(decoded, dict)
    return dict(decoded)


def _f32(value: float) -> float:
    """``value`` rounded to float32, as it travels on the wire."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def test_file_is_ascii_so_every_dbc_encoding_reads_it(path: Path) -> None:
    path.read_bytes().decode("ascii")


def test_every_protocol_message_at_its_cmd_id_with_its_length(db: Database) -> None:
    found = {m.name: (m.frame_id, m.length) for m in db.messages}
    assert found == {name: (cmd, dlc) for name, (cmd, dlc, _) in MESSAGES.items()}
    assert all(not m.is_extended_frame for m in db.messages)


def test_ids_leave_room_for_the_node_id_shift(db: Database) -> None:
    # wire id = node_id << 5 | cmd_id: cmd ids use 5 bits, node 62 stays within 11 bits
    for m in db.messages:
        assert m.frame_id < 32
        assert (62 << 5 | m.frame_id) <= 0x7FF


def test_senders(db: Database) -> None:
    for name, (_, _, sender) in MESSAGES.items():
        assert _message(db, name).senders[0] == sender, name
    assert set(_message(db, "Address").senders) == {"Host", "ODrive"}


def test_all_multibyte_signals_little_endian(db: Database) -> None:
    for m in db.messages:
        for s in m.signals:
            assert s.byte_order == "little_endian", (m.name, s.name)


@pytest.mark.parametrize("position", [-1.25, -3.14159, -1000.5, 0.0, 2.5, -1e-6])
def test_set_input_pos_negative_position_is_its_float32_bytes(db: Database, position: float) -> None:
    data = _message(db, "Set_Input_Pos").encode(
        {"Input_Pos": position, "Vel_FF": 0.0, "Torque_FF": 0.0}, strict=True)
    assert data[0:4] == struct.pack("<f", position)
    assert data[4:8] == bytes(4)


@pytest.mark.parametrize(("vel_ff", "torque_ff"),
                         [(-0.5, 1.234), (1.0, -2.0), (-32.768, 32.767), (0.001, -0.001)])
def test_set_input_pos_feedforwards_are_int16_thousandths(
        db: Database, vel_ff: float, torque_ff: float) -> None:
    data = _message(db, "Set_Input_Pos").encode(
        {"Input_Pos": -7.5, "Vel_FF": vel_ff, "Torque_FF": torque_ff}, strict=True)
    assert data == struct.pack("<fhh", -7.5, round(vel_ff / 0.001), round(torque_ff / 0.001))
    decoded = _decode(_message(db, "Set_Input_Pos"), data)
    assert decoded["Vel_FF"] == pytest.approx(vel_ff, abs=1e-9)
    assert decoded["Torque_FF"] == pytest.approx(torque_ff, abs=1e-9)


def test_set_input_pos_feedforward_range_is_the_int16_range(db: Database) -> None:
    msg = _message(db, "Set_Input_Pos")
    for name in ("Vel_FF", "Torque_FF"):
        sig = msg.get_signal_by_name(name)
        assert (sig.start, sig.length, sig.is_signed, sig.is_float) == (
            32 if name == "Vel_FF" else 48, 16, True, False)
        assert sig.scale == 0.001
        assert (sig.minimum, sig.maximum) == pytest.approx((-32.768, 32.767))
    assert msg.get_signal_by_name("Vel_FF").unit == "rev/s"
    assert msg.get_signal_by_name("Torque_FF").unit == "Nm"


def test_heartbeat_layout(db: Database) -> None:
    msg = _message(db, "Heartbeat")
    error = 0x02000000 | 0x00000200  # ESTOP_REQUESTED | DC_BUS_UNDER_VOLTAGE
    frame = struct.pack("<IBBB", error, 1, 3, 1) + b"\x00"  # IDLE, DISARMED, trajectory done
    decoded = _decode(msg, frame, choices=False)
    assert decoded == {"Axis_Error": error, "Axis_State": 1, "Procedure_Result": 3,
                       "Trajectory_Done_Flag": 1}
    assert msg.encode(decoded) == frame  # type: ignore[arg-type]
    sig = msg.get_signal_by_name("Trajectory_Done_Flag")
    assert (sig.start, sig.length) == (48, 1)  # bit 0 of byte 6; byte 7 reserved
    closed_loop = _decode(msg, struct.pack("<IBBB", 0, 8, 0, 0) + b"\x00")
    assert closed_loop["Axis_State"] == "CLOSED_LOOP_CONTROL"
    assert closed_loop["Axis_Error"] == "NONE"


def test_heartbeat_all_error_bits_at_once(db: Database) -> None:
    every_bit = sum(ODRIVE_ERROR)
    frame = struct.pack("<IBBB", every_bit, 1, 0, 0) + b"\x00"
    assert _decode(_message(db, "Heartbeat"), frame, choices=False)["Axis_Error"] == every_bit


def test_encoder_estimates_are_two_float32(db: Database) -> None:
    msg = _message(db, "Get_Encoder_Estimates")
    frame = struct.pack("<ff", -12.375, -0.8125)
    assert _decode(msg, frame) == {"Pos_Estimate": -12.375, "Vel_Estimate": -0.8125}
    assert msg.encode({"Pos_Estimate": -12.375, "Vel_Estimate": -0.8125}, strict=True) == frame


@pytest.mark.parametrize("message", sorted(FLOAT_SIGNALS))
def test_float_signals_layout_and_units(db: Database, message: str) -> None:
    msg = _message(db, message)
    expected = FLOAT_SIGNALS[message]
    for index, (name, unit) in enumerate(expected):
        sig = msg.get_signal_by_name(name)
        assert (sig.start, sig.length, sig.is_float, sig.scale, sig.offset) == (
            32 * index, 32, True, 1, 0), name
        assert sig.unit == unit, name
    value = 1.5 if expected[0][0] in NON_NEGATIVE else -1.5
    values = {name: value * (i + 1) for i, (name, _) in enumerate(expected)}
    others = {s.name: 0.0 for s in msg.signals if s.name not in values}  # Set_Input_Pos's FFs
    data = msg.encode(values | others, strict=True)
    packed = struct.pack("<" + "f" * len(expected), *values.values())
    assert data[: len(packed)] == packed
    assert data[len(packed):] == bytes(msg.length - len(packed))
    decoded = _decode(msg, data)
    assert {n: decoded[n] for n in values} == {n: _f32(v) for n, v in values.items()}


def test_every_float_signal_is_signed_and_has_no_integer_raw_limits(db: Database) -> None:
    floats = [(m.name, s) for m in db.messages for s in m.signals if s.is_float]
    assert {(name, s.name) for name, s in floats} == {
        (m, n) for m, signals in FLOAT_SIGNALS.items() for n, _ in signals}
    for message, sig in floats:
        assert sig.is_signed, (message, sig.name)
        if sig.name in NON_NEGATIVE:
            assert (sig.minimum, sig.maximum) == (0, FLOAT32_MAX), (message, sig.name)
        else:
            assert (sig.minimum, sig.maximum) == (None, None), (message, sig.name)
        if sig.maximum is not None:
            assert math.isfinite(sig.maximum) and sig.maximum not in INTEGER_RAW_LIMITS


def test_negative_setpoints_encode_strictly(db: Database) -> None:
    # a signal clamped to [0, 2^32 - 1] rejects these (strict) or sends 0
    for message, name in [("Set_Input_Vel", "Input_Vel"), ("Set_Input_Torque", "Input_Torque"),
                          ("Set_Absolute_Position", "Position")]:
        msg = _message(db, message)
        values = {s.name: -2.75 for s in msg.signals}
        assert msg.encode(values, strict=True)[0:4] == struct.pack("<f", -2.75), name


def test_negative_limit_is_refused(db: Database) -> None:
    with pytest.raises(cantools.database.EncodeError):
        _message(db, "Set_Limits").encode({"Velocity_Limit": -1.0, "Current_Limit": 10.0},
                                          strict=True)


def test_cycle_times_are_the_default_broadcast_rates(db: Database) -> None:
    assert {m.name: m.cycle_time for m in db.messages if m.cycle_time} == BROADCASTS


def test_set_axis_state_arms_and_disarms(db: Database) -> None:
    msg = _message(db, "Set_Axis_State")
    assert msg.encode({"Axis_Requested_State": "CLOSED_LOOP_CONTROL"}) == struct.pack("<II", 8, 0)
    assert msg.encode({"Axis_Requested_State": "IDLE"}) == struct.pack("<II", 1, 0)
    sig = msg.get_signal_by_name("Axis_Requested_State")
    assert (sig.start, sig.length, sig.is_signed) == (0, 32, False)


def test_set_controller_mode_layout(db: Database) -> None:
    data = _message(db, "Set_Controller_Mode").encode(
        {"Control_Mode": "POSITION_CONTROL", "Input_Mode": "PASSTHROUGH"})
    assert data == struct.pack("<II", 3, 1)


def test_get_error_layout(db: Database) -> None:
    frame = struct.pack("<II", 0x01000000, 0x02000000)
    assert _decode(_message(db, "Get_Error"), frame) == {
        "Active_Errors": "WATCHDOG_TIMER_EXPIRED", "Disarm_Reason": "ESTOP_REQUESTED"}


def test_get_version_layout(db: Database) -> None:
    frame = bytes([2, 5, 2, 0, 0, 6, 11, 0])
    decoded = _decode(_message(db, "Get_Version"), frame)
    assert list(decoded.values()) == list(frame)
    assert list(decoded) == ["Protocol_Version", "Hw_Version_Major", "Hw_Version_Minor",
                             "Hw_Version_Variant", "Fw_Version_Major", "Fw_Version_Minor",
                             "Fw_Version_Revision", "Fw_Version_Unreleased"]


def test_address_layout(db: Database) -> None:
    serial = 0x3870_3457_3132
    data = _message(db, "Address").encode(
        {"Node_ID": 5, "Serial_Number": serial, "Connection_ID": 0}, strict=True)
    assert data == bytes([5]) + serial.to_bytes(6, "little") + b"\x00"


def test_sdo_layout(db: Database) -> None:
    data = _message(db, "RxSdo").encode(
        {"Opcode": "WRITE", "Endpoint_ID": 0x0123, "Reserved": 0, "Value": 0xDEADBEEF})
    assert data == struct.pack("<BHBI", 1, 0x0123, 0, 0xDEADBEEF)
    reply = struct.pack("<BHBI", 0, 0x0123, 0, 42)
    assert _decode(_message(db, "TxSdo"), reply) == {
        "Reserved0": 0, "Endpoint_ID": 0x0123, "Reserved1": 0, "Value": 42}


def test_one_byte_actions(db: Database) -> None:
    assert _message(db, "Reboot").encode({"Action": "REBOOT"}) == b"\x00"
    assert _message(db, "Reboot").encode({"Action": "SAVE_CONFIGURATION"}) == b"\x01"
    assert _message(db, "Reboot").encode({"Action": "ERASE_CONFIGURATION"}) == b"\x02"
    assert _message(db, "Clear_Errors").encode({"Identify": 0}) == b"\x00"
    assert _message(db, "Estop").encode({}) == b""
    assert _message(db, "Enter_DFU_Mode").encode({}) == b""


@pytest.mark.parametrize(("message", "signal", "table"), [
    ("Heartbeat", "Axis_State", AXIS_STATE),
    ("Set_Axis_State", "Axis_Requested_State", AXIS_STATE),
    ("Heartbeat", "Axis_Error", ODRIVE_ERROR),
    ("Get_Error", "Active_Errors", ODRIVE_ERROR),
    ("Get_Error", "Disarm_Reason", ODRIVE_ERROR),
    ("Heartbeat", "Procedure_Result", PROCEDURE_RESULT),
    ("Set_Controller_Mode", "Control_Mode", CONTROL_MODE),
    ("Set_Controller_Mode", "Input_Mode", INPUT_MODE),
])
def test_value_tables(db: Database, message: str, signal: str, table: dict[int, str]) -> None:
    choices = _message(db, message).get_signal_by_name(signal).choices
    assert choices is not None
    assert {int(k): str(v) for k, v in choices.items()} == table


def test_error_values_are_single_bits(db: Database) -> None:
    choices = _message(db, "Heartbeat").get_signal_by_name("Axis_Error").choices
    assert choices is not None
    for value in choices:
        assert value == 0 or (int(value) & (int(value) - 1)) == 0, value


def test_comments_say_how_each_message_is_read(db: Database) -> None:
    for name in RTR_QUERIES:
        assert "RTR" in (_message(db, name).comment or ""), name
    for name, period in BROADCASTS.items():
        comment = _message(db, name).comment or ""
        assert "Broadcast" in comment and f"default {period} ms" in comment, name
    for name in NO_REPLY:
        assert "no reply" in (_message(db, name).comment or ""), name


def test_file_comment_names_source_generation_and_addressing(path: Path) -> None:
    text = path.read_text(encoding="ascii")
    match = re.search(r'^CM_ "([^"]*)";', text, flags=re.MULTILINE)
    assert match is not None
    comment = match.group(1)
    assert "https://docs.odriverobotics.com/v/latest/manual/can-protocol.html" in comment
    assert "firmware 0.6.x" in comment
    assert "node_id << 5 | cmd_id" in comment
    assert "canplug" in comment
