"""The fast MessageCodec against cantools and against hand-computed MIT frames,
and the errors of load_dbc."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Database, Message
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from canplug import DbcError, DeviceSpec, EncodeError, FrameError, Registry, compile_message, load_dbc
from canplug.codec import MessageCodec
from canplug.device_build import build_device

# ---------------------------------------------------------------------------
# (a) bit-exact with cantools
# ---------------------------------------------------------------------------

SYNTHETIC_DBC = """\
VERSION ""


NS_ :

BS_:

BU_: Host Node


BO_ 256 Intel_Mix: 8 Host
 SG_ u12 : 0|12@1+ (0.5,10) [10|2057.5] "" Node
 SG_ s10 : 12|10@1- (0.25,0) [-128|127.75] "" Node
 SG_ flag : 22|1@1+ (1,0) [0|1] "" Node
 SG_ s9 : 23|9@1- (1,-3) [-259|252] "" Node
 SG_ u32 : 32|32@1+ (1,0) [0|4294967295] "" Node

BO_ 2147484160 Mixed_Ext: 8 Host
 SG_ be_s16 : 7|16@0- (0.01,0) [-327.68|327.67] "" Node
 SG_ le_u12 : 16|12@1+ (1,0) [0|4095] "" Node
 SG_ le_s12 : 28|12@1- (0.1,-5) [-209.8|199.7] "" Node
 SG_ be_u8 : 47|8@0+ (2,1) [1|511] "" Node
 SG_ le_free : 48|16@1- (0.001,2) [0|0] "" Node

BO_ 300 Short_Frame: 5 Node
 SG_ a : 0|12@1- (1,0) [-2048|2047] "" Host
 SG_ b : 12|20@1+ (0.0001,-50) [-50|54.8575] "" Host
 SG_ c : 39|8@0+ (1,0) [0|255] "" Host
"""


@pytest.fixture(scope="module")
def synthetic_db(tmp_path_factory: pytest.TempPathFactory) -> Database:
    path = tmp_path_factory.mktemp("dbc") / "synthetic.dbc"
    path.write_text(SYNTHETIC_DBC, encoding="utf-8")
    return load_dbc(path)


@pytest.fixture(scope="module")
def mit_db(registry: Registry) -> Database:
    """The bundled MIT-mode DBC, found through the installed plugin."""
    path = registry.device_types["cubemars_ak80_9"].spec.dbc
    assert path.name == "cubemars_ak_mit.dbc"
    return load_dbc(path)


def _bounds(message: Message, name: str) -> tuple[float, float]:
    """Physical range cantools accepts in strict mode (raw range for [0|0])."""
    sig = message.get_signal_by_name(name)
    if sig.minimum is not None and sig.maximum is not None:
        return float(sig.minimum), float(sig.maximum)
    n = sig.length
    low, high = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    ends = (low * sig.scale + sig.offset, high * sig.scale + sig.offset)
    return min(ends), max(ends)


def _values_for(message: Message) -> st.SearchStrategy[dict[str, float]]:
    return st.fixed_dictionaries({
        s.name: st.floats(*_bounds(message, s.name), allow_nan=False, allow_infinity=False)
        for s in message.signals
    })


def _assert_bit_exact_encode(codec: MessageCodec, message: Message, values: Mapping[str, float]) -> None:
    ours, clamped = codec.encode(values)
    reference = bytes(message.encode(dict(values)))  # strict: values are in range
    assert clamped == 0
    assert ours == reference, f"{message.name} {dict(values)}: {ours.hex()} != {reference.hex()}"


def _cantools_decode(message: Message, data: bytes, *, allow_truncated: bool = False) -> dict[str, float]:
    decoded = message.decode(data, decode_choices=False, allow_truncated=allow_truncated)
    assert isinstance(decoded, Mapping)
    out: dict[str, float] = {}
    for name, value in decoded.items():
        assert isinstance(value, int | float), (name, value)
        out[name] = float(value)
    return out


def _assert_decode_matches(codec: MessageCodec, message: Message, data: bytes) -> None:
    ours = codec.decode(data)
    reference = _cantools_decode(message, data, allow_truncated=True)
    assert set(ours) == set(reference)
    for name, value in reference.items():
        assert ours[name] == pytest.approx(value, rel=1e-12, abs=1e-12), name


@pytest.mark.parametrize("name", ["MIT_Command", "MIT_Reply"])
def test_mit_messages_take_the_fast_path(mit_db: Database, name: str) -> None:
    codec = compile_message(mit_db, name)
    assert codec._fast  # otherwise the comparisons below compare cantools with itself
    assert codec.frame_id == mit_db.get_message_by_name(name).frame_id
    assert codec.length == 8


@settings(max_examples=300, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", ["MIT_Command", "MIT_Reply"])
def test_mit_encode_bit_exact(mit_db: Database, name: str, data: st.DataObject) -> None:
    message = mit_db.get_message_by_name(name)
    codec = compile_message(mit_db, name)
    _assert_bit_exact_encode(codec, message, data.draw(_values_for(message)))


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8))
@pytest.mark.parametrize("name", ["MIT_Command", "MIT_Reply"])
def test_mit_decode_matches_cantools(mit_db: Database, name: str, payload: bytes) -> None:
    codec = compile_message(mit_db, name)
    _assert_decode_matches(codec, mit_db.get_message_by_name(name), payload)


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=0, max_size=8))
def test_mit_reply_truncated_decode_matches_cantools(mit_db: Database, payload: bytes) -> None:
    codec = compile_message(mit_db, "MIT_Reply")
    _assert_decode_matches(codec, mit_db.get_message_by_name("MIT_Reply"), payload)


@pytest.mark.parametrize("name", ["Intel_Mix", "Mixed_Ext", "Short_Frame"])
def test_synthetic_messages_take_the_fast_path(synthetic_db: Database, name: str) -> None:
    codec = compile_message(synthetic_db, name)
    assert codec._fast
    assert codec.is_extended == (name == "Mixed_Ext")
    if name == "Mixed_Ext":
        assert codec.frame_id == 0x200


@settings(max_examples=300, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", ["Intel_Mix", "Mixed_Ext", "Short_Frame"])
def test_synthetic_encode_bit_exact(synthetic_db: Database, name: str, data: st.DataObject) -> None:
    message = synthetic_db.get_message_by_name(name)
    codec = compile_message(synthetic_db, name)
    _assert_bit_exact_encode(codec, message, data.draw(_values_for(message)))


@settings(max_examples=300, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", ["Intel_Mix", "Mixed_Ext", "Short_Frame"])
def test_synthetic_decode_matches_cantools(synthetic_db: Database, name: str, data: st.DataObject) -> None:
    message = synthetic_db.get_message_by_name(name)
    codec = compile_message(synthetic_db, name)
    payload = data.draw(st.binary(min_size=0, max_size=message.length))
    _assert_decode_matches(codec, message, payload)


def test_synthetic_signed_extremes_hand_checked(synthetic_db: Database) -> None:
    codec = compile_message(synthetic_db, "Intel_Mix")
    values = {"u12": 10.0, "s10": -128.0, "flag": 1.0, "s9": -259.0, "u32": 4294967295.0}
    data, clamped = codec.encode(values)
    assert clamped == 0
    # u12 raw 0 at bits 0..11; s10 raw -512 = 0x200 at bits 12..21; flag at bit 22;
    # s9 raw -256 = 0x100 at bits 23..31; u32 all ones at bits 32..63.
    word = 0x000 | (0x200 << 12) | (1 << 22) | (0x100 << 23) | (0xFFFF_FFFF << 32)
    assert data == word.to_bytes(8, "little")
    assert codec.decode(data) == pytest.approx(values)
    # cantools agrees
    assert bytes(synthetic_db.get_message_by_name("Intel_Mix").encode(values)) == data


# ---------------------------------------------------------------------------
# (b) MIT packing against hand-computed bytes (AK80-9 ranges)
# ---------------------------------------------------------------------------

AK80_9_RANGES: dict[str, tuple[float, float, int]] = {
    # command signal: (min, max, bits)
    "p_des": (-12.5, 12.5, 16),
    "v_des": (-50.0, 50.0, 12),
    "kp": (0.0, 500.0, 12),
    "kd": (0.0, 5.0, 12),
    "t_ff": (-18.0, 18.0, 12),
}


def _mit_uint(x: float, lo: float, hi: float, bits: int) -> int:
    x = min(max(x, lo), hi)
    return round((x - lo) * ((1 << bits) - 1) / (hi - lo))


def _mit_frame(p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    r = AK80_9_RANGES
    pu = _mit_uint(p, *r["p_des"])
    vu = _mit_uint(v, *r["v_des"])
    kpu = _mit_uint(kp, *r["kp"])
    kdu = _mit_uint(kd, *r["kd"])
    tu = _mit_uint(t, *r["t_ff"])
    return bytes([
        pu >> 8,
        pu & 0xFF,
        vu >> 4,
        ((vu & 0xF) << 4) | (kpu >> 8),
        kpu & 0xFF,
        kdu >> 4,
        ((kdu & 0xF) << 4) | (tu >> 8),
        tu & 0xFF,
    ])


def _not_a_tie(x: float, lo: float, hi: float, bits: int) -> bool:
    """Away from a .5 raw step, where the MIT formula and a float scale may
    legitimately round apart by one ulp."""
    exact = (x - lo) * ((1 << bits) - 1) / (hi - lo)
    return abs(exact - int(exact) - 0.5) > 1e-6


@pytest.fixture(scope="module")
def ak80_9_codecs(registry: Registry) -> tuple[MessageCodec, MessageCodec]:
    device = build_device(DeviceSpec(name="m1", type="cubemars_ak80_9", node_id=1),
                          registry.device_types["cubemars_ak80_9"])
    assert device.command_route is not None and device.feedback_route is not None
    return device.command_route.codec, device.feedback_route.codec


def _command(p: float, v: float, kp: float, kd: float, t: float) -> dict[str, float]:
    return {"p_des": p, "v_des": v, "kp": kp, "kd": kd, "t_ff": t}


def test_mit_all_minimum_is_all_zero(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    command, _ = ak80_9_codecs
    assert command.encode(_command(-12.5, -50.0, 0.0, 0.0, -18.0)) == (bytes.fromhex("0000000000000000"), 0)


def test_mit_all_maximum_is_all_ones(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    command, _ = ak80_9_codecs
    assert command.encode(_command(12.5, 50.0, 500.0, 5.0, 18.0)) == (bytes.fromhex("FFFFFFFFFFFFFFFF"), 0)


def test_mit_zero_command_literal(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    # p: 12.5*65535/25 = 32767.5 -> 32768 = 0x8000 (ties to even);
    # v: 50*4095/100 = 2047.5 -> 2048 = 0x800; kp = kd = 0; t: 2047.5 -> 0x800.
    command, _ = ak80_9_codecs
    data, clamped = command.encode(_command(0.0, 0.0, 0.0, 0.0, 0.0))
    assert clamped == 0
    assert data == bytes.fromhex("80 00 80 00 00 00 08 00")


def test_mit_mid_command_literal(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    # p=1:   13.5*65535/25 = 35388.9 -> 35389 = 0x8A3D
    # v=-10: 40*4095/100   = 1638    -> 0x666
    # kp=100: 100*4095/500 = 819     -> 0x333
    # kd=1:  1*4095/5      = 819     -> 0x333
    # t=3:   21*4095/36    = 2388.75 -> 2389 = 0x955
    # bytes: 8A 3D | 66 | 6<<4|3 = 63 | 33 | 33 | 3<<4|9 = 39 | 55
    command, _ = ak80_9_codecs
    data, clamped = command.encode(_command(1.0, -10.0, 100.0, 1.0, 3.0))
    assert clamped == 0
    assert data == bytes.fromhex("8A 3D 66 63 33 33 39 55")


@pytest.mark.parametrize(
    "values",
    [
        (0.0, 0.0, 0.0, 0.0, 0.0),
        (1.0, -10.0, 100.0, 1.0, 3.0),
        (-3.14159, 7.25, 12.5, 0.3, -17.9),
        (12.4999, -49.99, 499.9, 4.999, 17.99),
        (-12.4999, 49.99, 0.01, 0.001, -17.99),
        (0.123456, -0.0244, 250.0, 2.5, 0.0088),
        (6.25, 25.0, 375.0, 3.75, 9.0),
        (-6.2, -33.3, 42.0, 0.05, -1.234),
    ],
)
def test_mit_encode_matches_formula(ak80_9_codecs: tuple[MessageCodec, MessageCodec],
                                    values: tuple[float, float, float, float, float]) -> None:
    command, _ = ak80_9_codecs
    data, clamped = command.encode(_command(*values))
    assert clamped == 0
    assert data == _mit_frame(*values)


@settings(max_examples=300, deadline=None)
@given(
    p=st.floats(-12.5, 12.5), v=st.floats(-50.0, 50.0), kp=st.floats(0.0, 500.0),
    kd=st.floats(0.0, 5.0), t=st.floats(-18.0, 18.0),
)
def test_mit_encode_matches_formula_random(ak80_9_codecs: tuple[MessageCodec, MessageCodec],
                                           p: float, v: float, kp: float, kd: float, t: float) -> None:
    for name, x in zip(AK80_9_RANGES, (p, v, kp, kd, t), strict=True):
        assume(_not_a_tie(x, *AK80_9_RANGES[name]))
    command, _ = ak80_9_codecs
    assert command.encode(_command(p, v, kp, kd, t))[0] == _mit_frame(p, v, kp, kd, t)


def test_mit_out_of_range_values_are_clamped_and_counted(
        ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    command, _ = ak80_9_codecs
    data, clamped = command.encode(_command(20.0, -100.0, 600.0, 2.5, 0.0))
    assert clamped == 3
    assert data == _mit_frame(12.5, -50.0, 500.0, 2.5, 0.0)
    assert data[:2] == b"\xff\xff"           # p clamped to +12.5
    assert data[2] == 0 and data[3] >> 4 == 0  # v clamped to -50
    assert data[3] & 0xF == 0xF and data[4] == 0xFF  # kp clamped to 500
    # in range, even exactly at the bounds, is not counted
    assert command.encode(_command(12.5, -50.0, 500.0, 0.0, 18.0))[1] == 0


def test_value_beyond_the_bit_field_is_clamped_and_counted(tmp_path: Path) -> None:
    # A sloppy DBC whose range [0|1000] is wider than its 8-bit field can hold
    # (0..255): 500 is within the DBC range but cannot be sent; the codec clamps
    # it to the raw maximum, and a clamp shall be counted (cantools refuses it).
    path = tmp_path / "wide.dbc"
    path.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
                    'BO_ 5 Wide: 1 A\n SG_ x : 0|8@1+ (1,0) [0|1000] "" A\n', encoding="utf-8")
    codec = compile_message(load_dbc(path), "Wide")
    assert codec.encode({"x": 200.0}) == (b"\xc8", 0)
    assert codec.encode({"x": 500.0}) == (b"\xff", 1)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_mit_non_finite_value_raises(ak80_9_codecs: tuple[MessageCodec, MessageCodec], bad: float) -> None:
    command, _ = ak80_9_codecs
    with pytest.raises(EncodeError) as info:
        command.encode(_command(0.0, bad, 0.0, 0.0, 0.0))
    assert str(info.value) == f"MIT_Command.v_des: expected a finite number, got {bad}"


def test_unknown_signal_raises(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    command, _ = ak80_9_codecs
    with pytest.raises(EncodeError, match=r"^MIT_Command: no signal named 'torque'$"):
        command.encode({"torque": 1.0})


def test_mit_reply_decode_hand_computed(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    _, reply = ak80_9_codecs
    # driver 3, position 0x8000, velocity 0x800, torque 0x955, 65 - 40 = 25 degC, error 2
    values = reply.decode(bytes.fromhex("03 80 00 80 09 55 41 02"))
    assert values == pytest.approx({
        "driver_id": 3.0,
        "position": -12.5 + 0x8000 * 25 / 65535,
        "velocity": -50.0 + 0x800 * 100 / 4095,
        "torque": -18.0 + 0x955 * 36 / 4095,
        "temperature": 25.0,
        "error_code": 2.0,
    }, rel=1e-12, abs=1e-12)


def test_mit_reply_short_frame_omits_trailing_signals(
        ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    _, reply = ak80_9_codecs
    values = reply.decode(bytes.fromhex("01 FF FF 00 0F FF"))
    assert set(values) == {"driver_id", "position", "velocity", "torque"}
    assert values["driver_id"] == 1.0
    assert values["position"] == pytest.approx(12.5)
    assert values["velocity"] == pytest.approx(-50.0)
    assert values["torque"] == pytest.approx(18.0)
    assert reply.extract(bytes.fromhex("01 FF FF 00 0F FF"), "temperature") is None
    assert reply.extract(bytes.fromhex("01"), "driver_id") == 1.0
    assert reply.extract(b"", "driver_id") is None


def test_mit_reply_too_long_raises(ak80_9_codecs: tuple[MessageCodec, MessageCodec]) -> None:
    _, reply = ak80_9_codecs
    with pytest.raises(FrameError) as info:
        reply.decode(bytes(9))
    assert str(info.value) == "MIT_Reply: expected at most 8 bytes, got 9"


def test_signal_range_for_unknown_signal_is_a_dbc_error(mit_db: Database) -> None:
    from canplug import SignalRange

    with pytest.raises(DbcError) as info:
        compile_message(mit_db, "MIT_Reply", {"speed": SignalRange(minimum=-1, maximum=1)},
                        source="x.dbc")
    assert "MIT_Reply.speed" in str(info.value)
    assert str(info.value).startswith("x.dbc: ")


def test_compile_unknown_message_names_the_known_ones(mit_db: Database) -> None:
    with pytest.raises(DbcError) as info:
        compile_message(mit_db, "MIT_Status", source="cubemars.dbc")
    assert str(info.value) == (
        "cubemars.dbc: expected a message of the DBC, found 'MIT_Status'; "
        "known: MIT_Command, MIT_Reply"
    )


def test_compile_unknown_message_of_a_big_dbc_suggests_a_few(mit_db: Database) -> None:
    import cantools.database.can as dbc

    names = [f"Message_{i:03d}" for i in range(216)]
    big = dbc.Database(messages=[dbc.Message(frame_id=i, name=n, length=8, signals=[])
                                 for i, n in enumerate(names)])
    with pytest.raises(DbcError) as info:
        compile_message(big, "Mesage_017")
    text = str(info.value)
    assert "did you mean 'Message_017'" in text and len(text) < 200
    with pytest.raises(DbcError) as info:
        compile_message(big, "Zzz")
    assert str(info.value).endswith("Message_007, ... (216 in all)")


# ---------------------------------------------------------------------------
# (c) cantools decodes what our codec produced for the AK80-9
# ---------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(
    p=st.floats(-12.5, 12.5), v=st.floats(-50.0, 50.0), kp=st.floats(0.0, 500.0),
    kd=st.floats(0.0, 5.0), t=st.floats(-18.0, 18.0),
)
def test_cantools_decodes_our_ak80_9_commands(ak80_9_codecs: tuple[MessageCodec, MessageCodec],
                                              mit_db: Database, p: float, v: float, kp: float,
                                              kd: float, t: float) -> None:
    command, _ = ak80_9_codecs
    values = _command(p, v, kp, kd, t)
    data, _ = command.encode(values)
    decoded = _cantools_decode(mit_db.get_message_by_name("MIT_Command"), data)
    for name, (lo, hi, bits) in AK80_9_RANGES.items():
        lsb = (hi - lo) / ((1 << bits) - 1)
        assert abs(decoded[name] - values[name]) <= lsb, name


@settings(max_examples=200, deadline=None)
@given(
    node=st.integers(0, 255), p=st.floats(-12.5, 12.5), v=st.floats(-50.0, 50.0),
    t=st.floats(-18.0, 18.0), temp=st.integers(-40, 215), err=st.integers(0, 6),
)
def test_cantools_decodes_our_ak80_9_replies(ak80_9_codecs: tuple[MessageCodec, MessageCodec],
                                             mit_db: Database, node: int, p: float, v: float,
                                             t: float, temp: int, err: int) -> None:
    _, reply = ak80_9_codecs
    values = {"driver_id": float(node), "position": p, "velocity": v, "torque": t,
              "temperature": float(temp), "error_code": float(err)}
    data, clamped = reply.encode(values)
    assert clamped == 0
    decoded = _cantools_decode(mit_db.get_message_by_name("MIT_Reply"), data)
    assert decoded["driver_id"] == node
    assert decoded["temperature"] == temp
    assert decoded["error_code"] == err
    for name, lsb in (("position", 25 / 65535), ("velocity", 100 / 4095), ("torque", 36 / 4095)):
        assert abs(decoded[name] - values[name]) <= lsb, name


# ---------------------------------------------------------------------------
# (d) load_dbc errors
# ---------------------------------------------------------------------------

def test_load_dbc_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nothing.dbc"
    with pytest.raises(DbcError) as info:
        load_dbc(path)
    text = str(info.value)
    assert str(path.resolve()) in text
    assert "DBC file not found" in text
    assert info.value.file == str(path.resolve())


def test_load_dbc_neither_utf8_nor_cp1252(tmp_path: Path) -> None:
    # cp1252 (what CANdb++ writes) is read since the fallback: 0x81 is undefined in both
    path = tmp_path / "latin1.dbc"
    path.write_bytes(SYNTHETIC_DBC.replace('"" Node', '"\x81C" Node', 1).encode("latin-1"))
    with pytest.raises(DbcError) as info:
        load_dbc(path)
    text = str(info.value)
    assert str(path.resolve()) in text
    assert "expected UTF-8 or cp1252 text, found byte 0x81" in text


def test_load_dbc_syntax_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.dbc"
    path.write_text(SYNTHETIC_DBC.replace("SG_ u12 : 0|12@1+", "SG_ u12 : 0|12@@1+"), encoding="utf-8")
    with pytest.raises(DbcError) as info:
        load_dbc(path)
    text = str(info.value)
    assert f"{path.resolve()}:12: invalid DBC" in text
    assert info.value.line == 12


def test_load_dbc_directory_is_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(DbcError, match="DBC file not found"):
        load_dbc(tmp_path)


def test_load_dbc_is_cached_per_path(tmp_path: Path) -> None:
    path = tmp_path / "ok.dbc"
    path.write_text(SYNTHETIC_DBC, encoding="utf-8")
    first = load_dbc(path)
    assert load_dbc(str(path)) is first
    assert [m.name for m in first.messages] == ["Intel_Mix", "Mixed_Ext", "Short_Frame"]
    assert isinstance(cantools.database.load_string(SYNTHETIC_DBC), Database)
