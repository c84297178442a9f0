"""canplug's MyActuator RMD-X, Damiao DM-J and Xiaomi CyberGear DBCs against their
protocol documents, and canplug's codec against cantools on each of them.

The expected values are written from the vendors' documents (docs/devices/myactuator-rmdx.md,
damiao.md and cybergear.md list them): byte strings from the documents' worked examples where
there are some, else frames built by hand from the documented formulas. They are not read back
from the DBCs, so a test fails when a DBC drifts from its protocol.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Database, Message, Signal
from hypothesis import given, settings
from hypothesis import strategies as st

from canplug import FrameError, compile_message, load_dbc
from canplug.codec import MessageCodec

RMDX = "myactuator_rmdx_v3.dbc"
DAMIAO = "damiao_dm_mit.dbc"
CYBERGEAR = "xiaomi_cybergear.dbc"
DBCS = (RMDX, DAMIAO, CYBERGEAR)

EXT = 0x8000_0000  # how a DBC marks a 29-bit id (cantools strips it into is_extended_frame)

# name -> (DBC frame id, extended, length, multiplexed)
MESSAGES: dict[str, dict[str, tuple[int, bool, int, bool]]] = {
    RMDX: {
        # every id is node 1's: 0x140/0x240/0x400/0x500 + 1; 0x300 fixed
        "RMD_Request": (0x141, False, 8, True),
        "RMD_Reply": (0x241, False, 8, True),
        "RMD_CanId": (0x300, False, 8, True),
        "RMD_Motion_Command": (0x401, False, 8, False),
        "RMD_Motion_Reply": (0x501, False, 8, False),
    },
    DAMIAO: {
        "DM_MIT_Command": (0x001, False, 8, False),
        "DM_Feedback": (0x000, False, 8, False),
        "DM_PosVel_Command": (0x101, False, 8, False),
        "DM_Vel_Command": (0x201, False, 8, False),
        "DM_PosForce_Command": (0x301, False, 8, False),
        "DM_Param": (0x7FF, False, 8, True),
    },
    CYBERGEAR: {
        # communication type in bits 28..24; every variable id field zero
        "Get_Device_Id": (0 << 24, True, 8, False),
        "Device_Id": (0 << 24 | 0xFE, True, 8, False),
        "Motion_Control": (1 << 24, True, 8, False),
        "Motor_Feedback": (2 << 24, True, 8, False),
        "Enable": (3 << 24, True, 8, False),
        "Stop": (4 << 24, True, 8, False),
        "Set_Zero": (6 << 24, True, 8, False),
        "Set_Can_Id": (7 << 24, True, 8, False),
        "Read_Param": (17 << 24, True, 8, True),
        "Write_Param": (18 << 24, True, 8, True),
        "Fault_Feedback": (21 << 24, True, 8, False),
        "Set_Baud_Rate": (22 << 24, True, 8, False),
    },
}

ALL_MESSAGES = [(dbc, name) for dbc in DBCS for name in MESSAGES[dbc]]


@pytest.fixture(scope="module", params=DBCS)
def any_dbc(request: pytest.FixtureRequest) -> str:
    name: str = request.param
    return name


_PLUGINS = Path(__file__).resolve().parent.parent / "plugins"
_PACKAGE = {RMDX: "canplug_myactuator", DAMIAO: "canplug_damiao", CYBERGEAR: "canplug_cybergear",
            "cubemars_ak_mit.dbc": "canplug_cubemars"}


def _path(name: str) -> Path:
    """The DBC in its plugin's package folder (the plugins' device types come later)."""
    return _PLUGINS / _PACKAGE[name] / name


_CANTOOLS: dict[str, Database] = {}


def _db(name: str) -> Database:
    """The DBC as cantools reads it, strict."""
    if name not in _CANTOOLS:
        loaded = cantools.database.load_file(str(_path(name)), strict=True)
        assert isinstance(loaded, Database)
        _CANTOOLS[name] = loaded
    return _CANTOOLS[name]


def _codec(dbc: str, name: str) -> MessageCodec:
    return compile_message(load_dbc(_path(dbc)), name)


def _decode(dbc: str, name: str, data: bytes) -> dict[str, float]:
    """cantools' decode of ``data`` (numbers, no value-table names), checked equal to
    canplug's compiled codec on the same bytes."""
    decoded = _db(dbc).get_message_by_name(name).decode(data, decode_choices=False)
    assert isinstance(decoded, Mapping)
    reference = {k: v for k, v in decoded.items() if isinstance(v, int | float)}
    assert len(reference) == len(decoded)
    ours = _codec(dbc, name).decode(data)
    _assert_same_values(ours, reference)
    return {k: float(v) for k, v in reference.items()}


def _assert_same_values(ours: Mapping[str, float], reference: Mapping[str, object]) -> None:
    assert set(ours) == set(reference)
    for key, value in reference.items():
        assert isinstance(value, int | float)
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(ours[key]), key
        elif isinstance(value, int):
            assert ours[key] == value, key  # 64-bit integers kept exact
        else:
            assert ours[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


def _f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


# ---------------------------------------------------------------------------
# loading and the message tables
# ---------------------------------------------------------------------------

def test_file_is_ascii(any_dbc: str) -> None:
    _path(any_dbc).read_bytes().decode("ascii")


def test_loads_in_cantools_strict_and_in_canplug(any_dbc: str) -> None:
    strict = _db(any_dbc)
    ours = load_dbc(_path(any_dbc))
    assert [m.name for m in ours.messages] == [m.name for m in strict.messages]


def test_every_message_at_its_id(any_dbc: str) -> None:
    found = {m.name: (m.frame_id, bool(m.is_extended_frame), m.length, m.is_multiplexed())
             for m in _db(any_dbc).messages}
    assert found == MESSAGES[any_dbc]


@pytest.mark.parametrize(("dbc", "name"), ALL_MESSAGES)
def test_every_message_compiles_to_the_generated_codec(dbc: str, name: str) -> None:
    codec = _codec(dbc, name)
    expected = MESSAGES[dbc][name]
    assert codec._fast  # otherwise the bit-exact tests below compare cantools with itself
    assert codec.fallback_reason is None
    assert (codec.frame_id, codec.is_extended, codec.length, codec.is_multiplexed) == expected


def test_cybergear_ids_are_extended_and_fit_29_bits() -> None:
    text = _path(CYBERGEAR).read_text(encoding="ascii")
    for message in _db(CYBERGEAR).messages:
        assert f"BO_ {EXT | message.frame_id} {message.name}:" in text
        assert message.frame_id <= 0x1FFF_FFFF
        assert message.frame_id & 0x00FF_FF00 == 0, message.name  # data area 2 zero
    # bits 7..0 are the destination: zero (the motor id) except the 0xFE of the id reply
    assert {m.frame_id & 0xFF for m in _db(CYBERGEAR).messages} == {0x00, 0xFE}


# ---------------------------------------------------------------------------
# codec bit-exact with cantools on every message and every multiplexed frame
# ---------------------------------------------------------------------------

def _frames(message: Message) -> list[tuple[dict[str, int], list[Signal]]]:
    """Every frame of ``message``: the multiplexer values choosing it and its signals."""
    signals = list(message.signals)

    def values_of(mux: Signal) -> list[int]:
        named = set(mux.choices or {})
        used = {v for s in signals if s.multiplexer_signal == mux.name for v in s.multiplexer_ids or ()}
        return sorted(named | used)

    def expand(active: dict[str, int]) -> Iterator[dict[str, int]]:
        open_muxes = [s for s in signals if s.is_multiplexer and s.name not in active
                      and (s.multiplexer_signal is None
                           or active.get(s.multiplexer_signal) in (s.multiplexer_ids or ()))]
        if not open_muxes:
            yield active
            return
        mux = open_muxes[0]
        for value in values_of(mux):
            yield from expand({**active, mux.name: value})

    frames = []
    for active in expand({}):
        chosen = [s for s in signals
                  if s.multiplexer_signal is None
                  or active.get(s.multiplexer_signal) in (s.multiplexer_ids or ())]
        frames.append((active, chosen))
    return frames


def _value_strategy(sig: Signal) -> st.SearchStrategy[float | int]:
    if sig.is_float:
        lo = sig.minimum if sig.minimum is not None else 0.0
        hi = sig.maximum if sig.maximum is not None else 0.0
        if lo == hi == 0:  # [0|0]: no limit
            return st.floats(allow_nan=False, allow_infinity=False, width=32)
        return st.floats(float(lo), float(hi), allow_nan=False, width=32)
    if sig.scale == 1 and sig.offset == 0:  # integers, given as ints: exact up to 64 bits
        assert sig.minimum is not None and sig.maximum is not None
        return st.integers(int(sig.minimum), int(sig.maximum))
    assert sig.minimum is not None and sig.maximum is not None
    return st.floats(float(sig.minimum), float(sig.maximum), allow_nan=False)


def _encode_cases(dbc: str, name: str) -> st.SearchStrategy[dict[str, float | int]]:
    message = _db(dbc).get_message_by_name(name)
    cases = []
    for active, chosen in _frames(message):
        fixed: dict[str, st.SearchStrategy[float | int]] = {k: st.just(v) for k, v in active.items()}
        free = {s.name: _value_strategy(s) for s in chosen if s.name not in active}
        cases.append(st.fixed_dictionaries({**fixed, **free}))
    return st.one_of(cases)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize(("dbc", "name"), ALL_MESSAGES)
def test_encode_bit_exact_with_cantools(dbc: str, name: str, data: st.DataObject) -> None:
    values = data.draw(_encode_cases(dbc, name))
    message = _db(dbc).get_message_by_name(name)
    reference = bytes(message.encode(dict(values), strict=True))
    ours, clamped = _codec(dbc, name).encode(values)
    assert clamped == 0
    assert ours == reference, f"{name} {values}: {ours.hex()} != {reference.hex()}"


def _payload_strategy(dbc: str, name: str) -> st.SearchStrategy[bytes]:
    """Random 8-byte payloads whose multiplexers select a frame of the message."""
    message = _db(dbc).get_message_by_name(name)
    frames = _frames(message)

    @st.composite
    def build(draw: st.DrawFn) -> bytes:
        raw = bytearray(draw(st.binary(min_size=message.length, max_size=message.length)))
        active, _ = draw(st.sampled_from(frames))
        word = int.from_bytes(raw, "little")
        for mux_name, value in active.items():
            mux = message.get_signal_by_name(mux_name)
            assert mux.byte_order == "little_endian"
            mask = ((1 << mux.length) - 1) << mux.start
            word = (word & ~mask) | (value << mux.start)
        return word.to_bytes(message.length, "little")

    return build()


@settings(max_examples=80, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize(("dbc", "name"), ALL_MESSAGES)
def test_decode_matches_cantools_on_random_payloads(dbc: str, name: str, data: st.DataObject) -> None:
    payload = data.draw(_payload_strategy(dbc, name))
    _decode(dbc, name, payload)


@pytest.mark.parametrize(("dbc", "name", "payload"), [
    (RMDX, "RMD_Reply", bytes.fromhex("76 00 00 00 00 00 00 00")),   # reset: never answered
    (RMDX, "RMD_Reply", bytes.fromhex("B6 60 01 01 00 00 00 00")),   # active reply: no answer
    (RMDX, "RMD_Request", bytes.fromhex("FF 00 00 00 00 00 00 00")),
    (DAMIAO, "DM_Param", bytes.fromhex("01 00 33 FF 00 00 00 00")),  # unknown register
    (CYBERGEAR, "Read_Param", bytes.fromhex("00 20 00 00 00 00 00 00")),  # 0x2000: not on CAN
])
def test_a_multiplexer_value_the_protocol_lacks_is_a_malformed_frame(
        dbc: str, name: str, payload: bytes) -> None:
    with pytest.raises(FrameError):
        _codec(dbc, name).decode(payload)


# ---------------------------------------------------------------------------
# MyActuator RMD-X: the worked examples of the Servo Motor Control Protocol V4.2
# (section numbers of that document). Every example is motor 1: 0x141 / 0x241.
# ---------------------------------------------------------------------------

RMD_REPLY_EXAMPLES: list[tuple[str, str, dict[str, float]]] = [
    # 2.1.5 read PID: index 1 (current KP) = 0x3F800000 = 1.0
    ("2.1.5", "30 01 00 00 00 00 80 3F", {"command": 0x30, "pid_index": 1, "pid_value": 1.0}),
    # 2.4.5 read acceleration: position planning acceleration 10000 dps/s
    ("2.4.5", "42 00 00 00 10 27 00 00", {"command": 0x42, "acceleration_index": 0, "acceleration": 10000}),
    # 2.6.4 multi-turn encoder position 10000 pulses
    ("2.6.4", "60 00 00 00 10 27 00 00", {"command": 0x60, "encoder_position": 10000}),
    ("2.7.4", "61 00 00 00 10 27 00 00", {"command": 0x61, "encoder_raw": 10000}),
    ("2.8.4", "62 00 00 00 10 27 00 00", {"command": 0x62, "encoder_offset": 10000}),
    # 2.10.4 set zero at the current position: the reply carries the new offset
    ("2.10.4", "64 00 00 00 10 27 00 00", {"command": 0x64, "encoder_offset": 10000}),
    # 2.11.4 single-turn encoder 2099, raw 11454, offset 9355
    ("2.11.4", "90 00 33 08 BE 2C 8B 24", {"command": 0x90, "single_turn_encoder": 2099,
                                           "single_turn_encoder_raw": 11454,
                                           "single_turn_encoder_offset": 9355}),
    # 2.12.4 multi-turn angle 36000 x 0.01 = 360 deg
    ("2.12.4", "92 00 00 00 A0 8C 00 00", {"command": 0x92, "multi_turn_angle": 360.0}),
    # 2.13.4 single-turn angle 10000 x 0.01 = 100 deg
    ("2.13.4", "94 00 00 00 00 00 10 27", {"command": 0x94, "single_turn_angle": 100.0}),
    # 2.14.4 status 1: 50 degC, brake released, 48.5 V, error 0x0004 low voltage
    ("2.14.4", "9A 32 00 01 E5 01 04 00", {"command": 0x9A, "temperature": 50, "brake": 1,
                                           "voltage": 48.5, "error_state": 0x0004}),
    # 2.15.4 status 2: 50 degC, 1 A, 500 dps, 45 deg
    ("2.15.4", "9C 32 64 00 F4 01 2D 00", {"command": 0x9C, "temperature": 50, "torque_current": 1.0,
                                           "speed": 500, "angle": 45}),
    # 2.16.4 status 3: 50 degC, phases 30.1 A, -15.2 A, -16 A
    ("2.16.4", "9D 32 C2 0B 10 FA C0 F9", {"command": 0x9D, "temperature": 50, "phase_a_current": 30.1,
                                           "phase_b_current": -15.2, "phase_c_current": -16.0}),
    # 2.17 / 2.18 motor off and stop: the reply echoes the request
    ("2.17.3", "80 00 00 00 00 00 00 00", {"command": 0x80}),
    ("2.18.3", "81 00 00 00 00 00 00 00", {"command": 0x81}),
    # 2.19.4 torque control, examples 1 and 2 (the same reply layout as status 2)
    ("2.19.4", "A1 32 64 00 F4 01 2D 00", {"command": 0xA1, "temperature": 50, "torque_current": 1.0,
                                           "speed": 500, "angle": 45}),
    ("2.19.4", "A1 32 9C FF 0C FE D3 FF", {"command": 0xA1, "temperature": 50, "torque_current": -1.0,
                                           "speed": -500, "angle": -45}),
    ("2.20.4", "A2 32 9C FF 0C FE D3 FF", {"command": 0xA2, "temperature": 50, "torque_current": -1.0,
                                           "speed": -500, "angle": -45}),
    ("2.21.4", "A4 32 64 00 F4 01 2D 00", {"command": 0xA4, "temperature": 50, "torque_current": 1.0,
                                           "speed": 500, "angle": 45}),
    # 2.22.4 single-turn position: the encoder (1000 pulses) instead of the angle
    ("2.22.4", "A6 32 64 00 F4 01 E8 03", {"command": 0xA6, "temperature": 50, "torque_current": 1.0,
                                           "speed": 500, "encoder": 1000}),
    ("2.23.4", "A8 32 9C FF 0C FE D3 FF", {"command": 0xA8, "temperature": 50, "torque_current": -1.0,
                                           "speed": -500, "angle": -45}),
    # 2.24.4 operating mode 3: position loop
    ("2.24.4", "70 00 00 00 00 00 00 03", {"command": 0x70, "operating_mode": 3}),
    # 2.28.4 runtime 0x10000000 ms
    ("2.28.4", "B1 00 00 00 00 00 00 10", {"command": 0xB1, "runtime": 268435456}),
    # 2.29.4 version date 20220206
    ("2.29.4", "B2 00 00 00 2E 89 34 01", {"command": 0xB2, "version_date": 20220206}),
    # 2.30.4 communication timeout: the reply of example 2 as printed (all zero)
    ("2.30.4", "B3 00 00 00 00 00 00 00", {"command": 0xB3, "comm_timeout": 0}),
    # 2.32.4 motor model "X8S2V10" in ASCII
    ("2.32.4", "B5 58 38 53 32 56 31 30", {"command": 0xB5,
                                           "motor_model": int.from_bytes(b"X8S2V10", "big")}),
    # 2.34.5 function control, example 2: CAN id filter on (echo)
    ("2.34.5", "20 02 00 00 01 00 00 00", {"command": 0x20, "function_index": 2, "function_value": 1}),
]


@pytest.mark.parametrize(("section", "payload", "expected"), RMD_REPLY_EXAMPLES,
                         ids=[f"{s}-{p[:2]}" for s, p, _ in RMD_REPLY_EXAMPLES])
def test_rmdx_reply_examples_decode_to_the_documented_values(
        section: str, payload: str, expected: dict[str, float]) -> None:
    decoded = _decode(RMDX, "RMD_Reply", bytes.fromhex(payload))
    assert decoded == pytest.approx(expected, rel=1e-12, abs=1e-9), section


RMD_REQUEST_EXAMPLES: list[tuple[str, str, dict[str, float]]] = [
    ("2.1.5", "30 01 00 00 00 00 00 00", {"command": 0x30, "pid_index": 1}),
    # 2.2.5 write current KP 1.5 (0x3FC00000) to RAM
    ("2.2.5", "31 01 00 00 00 00 C0 3F", {"command": 0x31, "pid_index": 1, "pid_value": 1.5}),
    ("2.3.5", "32 01 00 00 00 00 C0 3F", {"command": 0x32, "pid_index": 1, "pid_value": 1.5}),
    ("2.5.5", "43 02 00 00 10 27 00 00", {"command": 0x43, "acceleration_index": 2, "acceleration": 10000}),
    ("2.9.4", "63 00 00 00 10 27 00 00", {"command": 0x63, "encoder_offset": 10000}),
    ("2.10.4", "64 00 00 00 00 00 00 00", {"command": 0x64}),
    ("2.14.4", "9A 00 00 00 00 00 00 00", {"command": 0x9A}),
    # 2.19.4 torque control 1 A and -1 A
    ("2.19.4", "A1 00 00 00 64 00 00 00", {"command": 0xA1, "torque_current": 1.0}),
    ("2.19.4", "A1 00 00 00 9C FF 00 00", {"command": 0xA1, "torque_current": -1.0}),
    # 2.20.4 speed control 100 dps and -100 dps (0.01 dps per bit)
    ("2.20.4", "A2 00 00 00 10 27 00 00", {"command": 0xA2, "speed_target": 100.0}),
    ("2.20.4", "A2 00 00 00 F0 D8 FF FF", {"command": 0xA2, "speed_target": -100.0}),
    # 2.21.4 absolute position 360 deg and -360 deg at 500 dps
    ("2.21.4", "A4 00 F4 01 A0 8C 00 00", {"command": 0xA4, "max_speed": 500, "position_target": 360.0}),
    ("2.21.4", "A4 00 F4 01 60 73 FF FF", {"command": 0xA4, "max_speed": 500, "position_target": -360.0}),
    # 2.22.4 single-turn position, counterclockwise (the example sends 36000)
    ("2.22.4", "A6 01 F4 01 A0 8C 00 00", {"command": 0xA6, "spin_direction": 1, "max_speed": 500,
                                           "single_turn_target": 360.0}),
    ("2.23.4", "A8 00 F4 01 60 73 FF FF", {"command": 0xA8, "max_speed": 500, "position_increment": -360.0}),
    ("2.25.4", "76 00 00 00 00 00 00 00", {"command": 0x76}),
    ("2.30.4", "B3 00 00 00 E8 03 00 00", {"command": 0xB3, "comm_timeout": 1000}),
    ("2.31.4", "B4 00 00 00 00 00 00 01", {"command": 0xB4, "baud_rate": 1}),
    # 2.33.4 active reply of 0x60, on, interval 1 (x 10 ms)
    ("2.33.4", "B6 60 01 01 00 00 00 00", {"command": 0xB6, "active_reply_command": 0x60,
                                           "active_reply_enable": 1, "active_reply_interval": 10}),
    ("2.34.5", "20 01 00 00 00 00 00 00", {"command": 0x20, "function_index": 1, "function_value": 0}),
]


@pytest.mark.parametrize(("section", "payload", "expected"), RMD_REQUEST_EXAMPLES,
                         ids=[f"{s}-{p[:2]}" for s, p, _ in RMD_REQUEST_EXAMPLES])
def test_rmdx_request_examples_decode_and_encode(section: str, payload: str,
                                                 expected: dict[str, float]) -> None:
    data = bytes.fromhex(payload)
    assert _decode(RMDX, "RMD_Request", data) == pytest.approx(expected, rel=1e-12, abs=1e-9), section
    encoded, clamped = _codec(RMDX, "RMD_Request").encode(expected)
    if expected.get("single_turn_target") == 360.0:
        # the example sends 36000, beyond the documented 0..35999: canplug clamps and counts it
        assert (encoded, clamped) == (data[:4] + (35999).to_bytes(2, "little") + data[6:], 1)
    else:
        assert (encoded, clamped) == (data, 0), section


@pytest.mark.parametrize("command", [0x60, 0x61, 0x62, 0x64, 0x70, 0x76, 0x77, 0x78, 0x80, 0x81,
                                     0x90, 0x92, 0x94, 0x9A, 0x9C, 0x9D, 0xB1, 0xB2, 0xB5])
def test_rmdx_requests_without_data_are_the_command_byte_then_zeros(command: int) -> None:
    assert _codec(RMDX, "RMD_Request").encode({"command": command}) == (bytes([command]) + bytes(7), 0)


# which signals each command byte's reply carries: the frame the multiplexer selects
RMD_REPLY_FRAMES: dict[int, set[str]] = {
    0x20: {"function_index", "function_value"},
    **{c: {"pid_index", "pid_value"} for c in (0x30, 0x31, 0x32)},
    **{c: {"acceleration_index", "acceleration"} for c in (0x42, 0x43)},
    0x60: {"encoder_position"}, 0x61: {"encoder_raw"},
    **{c: {"encoder_offset"} for c in (0x62, 0x63, 0x64)},
    0x70: {"operating_mode"},
    **{c: set() for c in (0x77, 0x78, 0x80, 0x81)},
    0x90: {"single_turn_encoder", "single_turn_encoder_raw", "single_turn_encoder_offset"},
    0x92: {"multi_turn_angle"}, 0x94: {"single_turn_angle"},
    0x9A: {"temperature", "brake", "voltage", "error_state"},
    **{c: {"temperature", "torque_current", "speed", "angle"} for c in (0x9C, 0xA1, 0xA2, 0xA4, 0xA8)},
    0x9D: {"temperature", "phase_a_current", "phase_b_current", "phase_c_current"},
    0xA6: {"temperature", "torque_current", "speed", "encoder"},
    0xB1: {"runtime"}, 0xB2: {"version_date"}, 0xB3: {"comm_timeout"}, 0xB5: {"motor_model"},
}


@pytest.mark.parametrize("command", sorted(RMD_REPLY_FRAMES))
def test_rmdx_reply_multiplexed_per_command_byte(command: int) -> None:
    decoded = _decode(RMDX, "RMD_Reply", bytes([command]) + bytes(range(1, 8)))
    assert set(decoded) == {"command"} | RMD_REPLY_FRAMES[command]


def test_rmdx_status_1_error_flags_are_named_bits() -> None:
    choices = _db(RMDX).get_message_by_name("RMD_Reply").get_signal_by_name("error_state").choices
    assert choices is not None
    assert {int(k): str(v) for k, v in choices.items()} == {
        0x0000: "none", 0x0002: "motor_stall", 0x0004: "low_voltage", 0x0008: "over_voltage",
        0x0010: "over_current", 0x0040: "power_overrun", 0x0080: "calibration_parameter_write_error",
        0x0100: "speeding", 0x1000: "motor_over_temperature", 0x2000: "encoder_calibration_error"}


def test_rmdx_can_id_setting_on_0x300() -> None:
    # 4.4 example 1: write CAN id 2; example 2: read, the reply carries 0x242
    assert _decode(RMDX, "RMD_CanId", bytes.fromhex("79 00 00 00 00 00 00 02")) == {
        "command": 0x79, "read_write": 0, "new_can_id": 2}
    assert _decode(RMDX, "RMD_CanId", bytes.fromhex("79 00 01 00 00 00 42 02")) == {
        "command": 0x79, "read_write": 1, "reply_id": 0x242}


def _mit_uint(x: float, lo: float, hi: float, bits: int) -> int:
    return round((min(max(x, lo), hi) - lo) * ((1 << bits) - 1) / (hi - lo))


def test_rmdx_motion_mode_example() -> None:
    # 5.4: p 0xE666, v 0x82E, kp 0x052, kd 0x333, t_ff 0xB55 (motor 1, id 0x401). The document
    # maps p with /65536 (9.99 rad) and the 12-bit fields with /4095; the DBC uses 2^n - 1
    # throughout, as the MIT layout does: p = 58982 * 25 / 65535 - 12.5 = 10.0002 rad.
    decoded = _decode(RMDX, "RMD_Motion_Command", bytes.fromhex("E6 66 82 E0 52 33 3B 55"))
    assert decoded == pytest.approx({
        "p_des": 58982 * 25 / 65535 - 12.5, "v_des": 2094 * 90 / 4095 - 45,
        "kp": 82 * 500 / 4095, "kd": 819 * 5 / 4095, "t_ff": 2901 * 48 / 4095 - 24}, rel=1e-12)
    assert decoded["p_des"] == pytest.approx(9.99, abs=0.011)
    assert decoded["v_des"] == pytest.approx(1.021, abs=0.001)
    assert decoded["kp"] == pytest.approx(10.012, abs=0.001)
    assert decoded["kd"] == pytest.approx(1.0, abs=1e-12)
    assert decoded["t_ff"] == pytest.approx(10.004, abs=0.001)
    # the reply, as the document gives its values (it prints byte 2 as 0x65 but the value 0xE666)
    reply = _decode(RMDX, "RMD_Motion_Reply", bytes.fromhex("01 E6 66 82 EB 55 00 00"))
    assert reply == pytest.approx({"can_id": 1, "position": decoded["p_des"],
                                   "velocity": decoded["v_des"], "torque": decoded["t_ff"]},
                                  rel=1e-12)


# ---------------------------------------------------------------------------
# Damiao DM-J in MIT mode: frames built by hand from the documented layout and
# formulas (the DM-J4310-2EC ranges: 12.5 rad, 30 rad/s, 10 N.m; kp 0..500, kd 0..5)
# ---------------------------------------------------------------------------

DM4310 = {"p": (-12.5, 12.5, 16), "v": (-30.0, 30.0, 12), "kp": (0.0, 500.0, 12),
          "kd": (0.0, 5.0, 12), "t": (-10.0, 10.0, 12)}


def _dm_mit_frame(p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    r = DM4310
    pu, vu, kpu = _mit_uint(p, *r["p"]), _mit_uint(v, *r["v"]), _mit_uint(kp, *r["kp"])
    kdu, tu = _mit_uint(kd, *r["kd"]), _mit_uint(t, *r["t"])
    # the vendor SDK's controlMIT packing
    return bytes([pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (kpu >> 8), kpu & 0xFF,
                  kdu >> 4, ((kdu & 0xF) << 4) | (tu >> 8), tu & 0xFF])


def test_damiao_mit_command_hand_computed() -> None:
    # p=1: 13.5*65535/25 = 35388.9 -> 0x8A3D; v=-10: 20*4095/60 = 1365 -> 0x555;
    # kp=100: 819 -> 0x333; kd=1: 819 -> 0x333; t=3: 13*4095/20 = 2661.75 -> 2662 = 0xA66
    values = {"p_des": 1.0, "v_des": -10.0, "kp": 100.0, "kd": 1.0, "t_ff": 3.0}
    expected = bytes.fromhex("8A 3D 55 53 33 33 3A 66")
    assert _dm_mit_frame(1.0, -10.0, 100.0, 1.0, 3.0) == expected
    assert _codec(DAMIAO, "DM_MIT_Command").encode(values) == (expected, 0)
    assert bytes(_db(DAMIAO).get_message_by_name("DM_MIT_Command").encode(values)) == expected


@pytest.mark.parametrize("values", [(0.0, 0.0, 0.0, 0.0, 0.0), (-12.5, -30.0, 0.0, 0.0, -10.0),
                                    (12.5, 30.0, 500.0, 5.0, 10.0), (-3.3, 7.7, 42.0, 0.37, -9.1)])
def test_damiao_mit_command_is_the_mit_layout(values: tuple[float, float, float, float, float]) -> None:
    names = ("p_des", "v_des", "kp", "kd", "t_ff")
    data, clamped = _codec(DAMIAO, "DM_MIT_Command").encode(dict(zip(names, values, strict=True)))
    assert clamped == 0
    assert data == _dm_mit_frame(*values)


def test_damiao_mit_layout_is_the_cubemars_layout() -> None:
    # same bit positions and widths as canplug's CubeMars (mini-cheetah) DBC
    cube = cantools.database.load_file(str(_path("cubemars_ak_mit.dbc")), strict=True)
    assert isinstance(cube, Database)
    ours = _db(DAMIAO)
    for a, b in (("DM_MIT_Command", "MIT_Command"), ("DM_Feedback", "MIT_Reply")):
        layout_a = {(s.start, s.length, s.byte_order, s.is_signed)
                    for s in ours.get_message_by_name(a).signals if s.length > 8}
        layout_b = {(s.start, s.length, s.byte_order, s.is_signed)
                    for s in cube.get_message_by_name(b).signals if s.length > 8}
        assert layout_a == layout_b, a


def test_damiao_feedback_hand_computed() -> None:
    # byte 0 = id | state << 4: motor 1 enabled; position 0x8000, velocity 0x800,
    # torque 0x800; T_MOS 30 degC, T_rotor 32 degC
    decoded = _decode(DAMIAO, "DM_Feedback", bytes.fromhex("11 80 00 80 08 00 1E 20"))
    assert decoded == pytest.approx({
        "motor_id": 1, "state": 1,
        "position": 0x8000 * 25 / 65535 - 12.5, "velocity": 0x800 * 60 / 4095 - 30,
        "torque": 0x800 * 20 / 4095 - 10, "t_mos": 30, "t_rotor": 32}, rel=1e-12, abs=1e-12)
    # motor 3 in state B (MOS over-temperature), all ranges at their ends
    decoded = _decode(DAMIAO, "DM_Feedback", bytes.fromhex("B3 FF FF 00 0F FF 64 41"))
    assert decoded == pytest.approx({"motor_id": 3, "state": 0xB, "position": 12.5, "velocity": -30.0,
                                     "torque": 10.0, "t_mos": 100, "t_rotor": 65})


def test_damiao_state_nibble_is_a_code() -> None:
    choices = _db(DAMIAO).get_message_by_name("DM_Feedback").get_signal_by_name("state").choices
    assert choices is not None
    assert {int(k): str(v) for k, v in choices.items()} == {
        0x0: "disabled", 0x1: "enabled", 0x8: "over_voltage", 0x9: "under_voltage",
        0xA: "over_current", 0xB: "mos_over_temperature", 0xC: "rotor_over_temperature",
        0xD: "communication_loss", 0xE: "overload"}


def test_damiao_float_modes_little_endian() -> None:
    data = struct.pack("<ff", -1.25, 3.5)
    assert _decode(DAMIAO, "DM_PosVel_Command", data) == {"p_des": -1.25, "v_des": 3.5}
    assert _decode(DAMIAO, "DM_Vel_Command", struct.pack("<f", -2.0) + bytes(4)) == {"v_des": -2.0}
    # force-position: v_limit 10.00 rad/s = 1000, i_limit 0.5 = 5000
    data = struct.pack("<fHH", 0.75, 1000, 5000)
    assert _decode(DAMIAO, "DM_PosForce_Command", data) == pytest.approx(
        {"p_des": 0.75, "v_limit": 10.0, "i_limit": 0.5})


def test_damiao_register_access() -> None:
    # read PMAX (RID 21) of motor 1: 01 00 33 15; the answer carries 12.5 as float32
    assert _codec(DAMIAO, "DM_Param").encode({"can_id": 1, "command": 0x33, "rid": 21,
                                               "value_float": 0.0}) == (
        bytes.fromhex("01 00 33 15 00 00 00 00"), 0)
    answer = bytes.fromhex("01 00 33 15") + struct.pack("<f", 12.5)
    assert _decode(DAMIAO, "DM_Param", answer) == {"can_id": 1, "command": 0x33, "rid": 21,
                                                    "value_float": 12.5}
    # write CTRL_MODE (RID 10, a uint32 register) = 1 (MIT)
    data = bytes.fromhex("01 00 55 0A 01 00 00 00")
    assert _decode(DAMIAO, "DM_Param", data) == {"can_id": 1, "command": 0x55, "rid": 10, "value_uint": 1}
    # save (byte 3 = 1) and refresh
    assert _decode(DAMIAO, "DM_Param", bytes.fromhex("01 00 AA 01 00 00 00 00")) == {
        "can_id": 1, "command": 0xAA, "save": 1}
    assert _decode(DAMIAO, "DM_Param", bytes.fromhex("01 00 CC 00 00 00 00 00")) == {
        "can_id": 1, "command": 0xCC}


def test_damiao_uint_registers_are_the_sdks() -> None:
    # is_in_ranges() of the vendor SDK: 7..10, 13..16 and 35..36 are uint32, the others float32
    param = _db(DAMIAO).get_message_by_name("DM_Param")
    assert set(param.get_signal_by_name("value_uint").multiplexer_ids or ()) == {
        *range(7, 11), *range(13, 17), 35, 36}
    floats = set(param.get_signal_by_name("value_float").multiplexer_ids or ())
    assert {21, 22, 23} <= floats and not floats & {7, 8, 9, 10}


# ---------------------------------------------------------------------------
# Xiaomi CyberGear: frames built by hand from the manual's formulas, and two
# parameter-read replies seen on hardware / in a sibling manual
# ---------------------------------------------------------------------------

FOUR_PI = 4 * math.pi


def _cg_uint(x: float, lo: float, hi: float) -> int:
    return round((x - lo) * 65535 / (hi - lo))


def test_cybergear_motion_control_hand_computed() -> None:
    # angle 0: 32767.5 -> 32768 (ties to even); velocity 0 -> 32768; kp 100: 13107 = 0x3333;
    # kd 1: 13107 = 0x3333. Big-endian, high byte first.
    values = {"angle": 0.0, "velocity": 0.0, "kp": 100.0, "kd": 1.0}
    expected = bytes.fromhex("80 00 80 00 33 33 33 33")
    assert _codec(CYBERGEAR, "Motion_Control").encode(values) == (expected, 0)
    # a target of 1 rad at 2 rad/s, kp 20, kd 0.5
    values = {"angle": 1.0, "velocity": 2.0, "kp": 20.0, "kd": 0.5}
    raw = [_cg_uint(1.0, -FOUR_PI, FOUR_PI), _cg_uint(2.0, -30, 30), _cg_uint(20, 0, 500),
           _cg_uint(0.5, 0, 5)]
    assert _codec(CYBERGEAR, "Motion_Control").encode(values) == (
        b"".join(r.to_bytes(2, "big") for r in raw), 0)


def test_cybergear_feedback_hand_computed() -> None:
    # angle 0x8000, velocity 0x7FFF, torque 0xFFFF, temperature 0x0146 = 326 -> 32.6 degC
    # (326 is the value a CyberGear driver's author reports reading at room temperature)
    decoded = _decode(CYBERGEAR, "Motor_Feedback", bytes.fromhex("80 00 7F FF FF FF 01 46"))
    assert decoded == pytest.approx({
        "angle": 0x8000 * 8 * math.pi / 65535 - FOUR_PI, "velocity": 0x7FFF * 60 / 65535 - 30,
        "torque": 12.0, "temperature": 32.6}, rel=1e-12, abs=1e-12)
    decoded = _decode(CYBERGEAR, "Motor_Feedback", bytes.fromhex("00 00 FF FF 00 00 00 00"))
    assert decoded == pytest.approx({"angle": -FOUR_PI, "velocity": 30.0, "torque": -12.0,
                                     "temperature": 0.0})


def test_cybergear_read_param_replies() -> None:
    # run_mode read back on hardware by an open driver's author: 05 70 00 00 01 e5 01 46 --
    # index 0x7005, value 1 (position mode) in byte 4, bytes 5..7 left over from before
    assert _decode(CYBERGEAR, "Read_Param", bytes.fromhex("05 70 00 00 01 E5 01 46")) == {
        "index": 0x7005, "run_mode": 1}
    # loc_kp = 30.0 (0x41F00000), the worked example of the RobStride RS00 manual, whose
    # type 17 layout is the CyberGear's (30 is also the CyberGear's loc_kp default)
    assert _decode(CYBERGEAR, "Read_Param", bytes.fromhex("1E 70 00 00 00 00 F0 41")) == {
        "index": 0x701E, "loc_kp": 30.0}
    # the request: index, then zeros
    assert _codec(CYBERGEAR, "Read_Param").encode({"index": 0x701E, "loc_kp": 0.0}) == (
        bytes.fromhex("1E 70 00 00 00 00 00 00"), 0)
    assert _decode(CYBERGEAR, "Read_Param", bytes.fromhex("1D 70 00 00 FE FF 00 00")) == {
        "index": 0x701D, "rotation": -2}


def test_cybergear_write_param() -> None:
    codec = _codec(CYBERGEAR, "Write_Param")
    # run_mode 0 (operation control) before enabling; limit_spd 10 rad/s = 0x41200000
    assert codec.encode({"index": 0x7005, "run_mode": 0}) == (bytes.fromhex("05 70 00 00 00 00 00 00"), 0)
    assert codec.encode({"index": 0x7017, "limit_spd": 10.0}) == (
        bytes.fromhex("17 70 00 00 00 00 20 41"), 0)
    assert codec.encode({"index": 0x7016, "loc_ref": -1.5}) == (
        bytes.fromhex("16 70 00 00") + struct.pack("<f", -1.5), 0)
    # the read-only parameters cannot be written
    write = _db(CYBERGEAR).get_message_by_name("Write_Param")
    assert not {"mech_pos", "iqf", "mech_vel", "vbus"} & {s.name for s in write.signals}


def test_cybergear_simple_frames() -> None:
    assert _codec(CYBERGEAR, "Stop").encode({"clear_fault": 1}) == (bytes([1]) + bytes(7), 0)
    assert _codec(CYBERGEAR, "Stop").encode({"clear_fault": 0}) == (bytes(8), 0)
    assert _codec(CYBERGEAR, "Set_Zero").encode({"set_zero": 1}) == (bytes([1]) + bytes(7), 0)
    assert _codec(CYBERGEAR, "Enable").encode({}) == (bytes(8), 0)
    assert _codec(CYBERGEAR, "Set_Baud_Rate").encode({"baud_rate": 2}) == (bytes([2]) + bytes(7), 0)
    # type 7: the new id goes in id bits 23..16; byte 0 = 1 per the manual's table
    assert _codec(CYBERGEAR, "Set_Can_Id").encode({"flag": 1}) == (bytes([1]) + bytes(7), 0)


def test_cybergear_device_id_keeps_64_bits_exact() -> None:
    uid = 0xF2_34_56_78_9A_BC_DE_F1
    decoded = _codec(CYBERGEAR, "Device_Id").decode(uid.to_bytes(8, "big"))
    assert decoded == {"mcu_uid": uid}
    assert int(decoded["mcu_uid"]) == uid


def test_cybergear_fault_word() -> None:
    # bit 2 under-voltage and bit 16 A phase over-current; warning bit 0
    data = (0x0001_0004).to_bytes(4, "little") + (1).to_bytes(4, "little")
    assert _decode(CYBERGEAR, "Fault_Feedback", data) == {"fault": 0x0001_0004, "warning": 1}
    choices = _db(CYBERGEAR).get_message_by_name("Fault_Feedback").get_signal_by_name("fault").choices
    assert choices is not None
    names = {int(k): str(v) for k, v in choices.items()}
    assert names[1] == "motor_over_temperature" and names[0x10000] == "a_phase_over_current"
    assert {names[1 << b] for b in range(8, 16)} == {"overload"}


def test_cybergear_parameter_types() -> None:
    read = _db(CYBERGEAR).get_message_by_name("Read_Param")
    by_index = {s.multiplexer_ids[0]: s for s in read.signals if s.multiplexer_ids}
    assert sorted(by_index) == [0x7005, 0x7006, 0x700A, 0x700B, 0x7010, 0x7011, 0x7014, 0x7016,
                                0x7017, 0x7018, 0x7019, 0x701A, 0x701B, 0x701C, 0x701D, 0x701E,
                                0x701F, 0x7020]
    assert by_index[0x7005].length == 8 and not by_index[0x7005].is_float
    assert by_index[0x701D].length == 16 and by_index[0x701D].is_signed
    assert all(s.is_float and s.length == 32 and s.start == 32 and s.byte_order == "little_endian"
               for i, s in by_index.items() if i not in (0x7005, 0x701D))
    assert _f32(by_index[0x7006].maximum or 0) == 23.0  # iq_ref -23..23 A
