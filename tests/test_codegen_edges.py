"""The generated codecs against cantools at the edges ``tests/test_codegen.py``
does not reach: hand-written DBC text (loaded as canplug loads a file) with
1-bit and 64-bit fields at frame edges, Motorola fields crossing many bytes
at odd start bits, negative and inexact scales (0.1, 1/3), signed fields
with a scale at their ends, big-endian float64, float32 with scale and
offset, messages of 0 and 1 bytes, CAN FD lengths with signals in the last
byte; encode at the limits and one ulp beyond, with int and bool inputs, by
``encode``, by the positional and keyed encoders and by the signal-by-signal
path; decode of ``bytes``, ``bytearray`` and ``memoryview``; multiplexers
that are Motorola, signed, scaled and named by a value table, SG_MUL_VAL_
ranges, extended multiplexing three deep, and ``encoder()`` with the
multiplexer ``fixed``.

Every check compares with cantools directly (``decode(decode_choices=False)``
and ``encode(strict=True)``). Deterministic: fixed seeds, no hypothesis.
"""

from __future__ import annotations

import itertools
import math
import random
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

from canplug import compile_message, load_dbc
from canplug.codec import MessageCodec
from canplug.errors import EncodeError, FrameError

HEADER = 'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: N\n\n'
FD_ATTRIBUTES = (
    'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved",'
    '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
    '"reserved","StandardCAN_FD","ExtendedCAN_FD";\n'
    'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";\n'
)


def _load(tmp_path: Path, body: str, name: str = "edge.dbc") -> Any:
    path = tmp_path / name
    path.write_text(HEADER + body)
    return load_dbc(path)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _assert_same_decode(ours: Mapping[str, object], theirs: Mapping[str, object]) -> None:
    assert set(ours) == set(theirs), (sorted(ours), sorted(theirs))
    for name, value in theirs.items():
        assert _same(ours[name], value), (name, ours[name], value)


def _within(codec: MessageCodec, values: Mapping[str, float]) -> bool:
    """Whether every value lies inside canplug's [minimum, maximum] (a value
    beyond is clamped by design, where cantools may still take it)."""
    return all(codec.signals[n].minimum <= v <= codec.signals[n].maximum for n, v in values.items())


def _view(data: bytes) -> bytes:
    """``data`` as a memoryview: a decoder is declared to take bytes or a
    bytearray, and takes any bytes-like object (what a memoryview of a
    receive buffer is) at run time."""
    view: Any = memoryview(data)
    return view  # type: ignore[no-any-return]


def _payloads(rng: random.Random, size: int, count: int) -> Iterator[bytes]:
    yield bytes(size)
    yield b"\xff" * size
    yield bytes(range(size))
    for _ in range(count):
        yield bytes(rng.randrange(256) for _ in range(size))


# ---------------------------------------------------------------------------
# plain messages at the edges of the frame and of the number formats
# ---------------------------------------------------------------------------

EDGES = FD_ATTRIBUTES + """
BO_ 1 OneByte: 1 N
 SG_ a : 0|1@1- (1,0) [0|0] "" N
 SG_ b : 7|1@0+ (0.5,-3) [0|0] "" N
 SG_ c : 1|6@1- (-0.1,0) [0|0] "" N

BO_ 2 Empty: 0 N

BO_ 3 WideMotorola: 8 N
 SG_ w : 7|64@0- (1,0) [0|0] "" N

BO_ 4 WideIntel: 8 N
 SG_ w : 0|64@1- (0.001,5) [0|0] "" N

BO_ 5 WideUnsigned: 8 N
 SG_ u : 0|64@1+ (1,0) [0|18446744073709551615] "" N

BO_ 6 Fd12: 12 N
 SG_ x : 95|1@1+ (1,0) [0|1] "" N
 SG_ y : 88|7@1- (1,0) [0|0] "" N
 SG_ z : 3|61@0+ (1,0) [0|0] "" N

BO_ 7 FloatFd: 24 N
 SG_ f : 13|64@0- (1,0) [0|0] "" N
 SG_ g : 80|32@1- (0.5,3) [-100|100] "" N
 SG_ h : 119|32@0- (-2,0) [0|0] "" N

BO_ 8 Inexact: 8 N
 SG_ t : 0|20@1- (0.333333333333333333,0.1) [0|0] "" N
 SG_ u : 20|13@1- (0.1,-0.3) [0|0] "" N
 SG_ v : 33|31@1- (1e-07,1000) [0|0] "" N

BO_ 9 SignedEnds: 8 N
 SG_ p : 0|8@1- (0.5,0) [-64|63.5] "" N
 SG_ q : 13|11@0- (-0.25,10) [-245.75|266] "" N
 SG_ r : 24|16@1- (0.1,-40) [-3316.8|3236.7] "" N
 SG_ s : 47|17@0- (3,1) [0|0] "" N

BO_ 10 OddMotorola: 16 N
 SG_ m1 : 3|37@0+ (0.01,0) [0|0] "" N
 SG_ m2 : 45|23@0- (1,0) [0|0] "" N
 SG_ m3 : 77|47@0+ (0.1,-100) [0|0] "" N
 SG_ i1 : 120|6@1+ (1,0) [0|63] "" N

BO_ 11 Fd64Last: 64 N
 SG_ head : 0|8@1+ (1,0) [0|255] "" N
 SG_ mid : 260|33@1- (0.5,0) [0|0] "" N
 SG_ last : 504|8@1+ (1,0) [0|255] "" N
 SG_ lastbit : 495|1@0+ (1,0) [0|1] "" N
 SG_ tail : 489|6@0- (1,0) [0|0] "" N

BO_ 12 Float64Motorola: 8 N
 SG_ d : 7|64@0- (0.1,0) [0|0] "" N

BA_ "VFrameFormat" BO_ 6 14;
BA_ "VFrameFormat" BO_ 7 14;
BA_ "VFrameFormat" BO_ 10 14;
BA_ "VFrameFormat" BO_ 11 14;
SIG_VALTYPE_ 7 f : 2;
SIG_VALTYPE_ 7 g : 1;
SIG_VALTYPE_ 7 h : 1;
SIG_VALTYPE_ 12 d : 2;
"""

EDGE_NAMES = ["OneByte", "Empty", "WideMotorola", "WideIntel", "WideUnsigned", "Fd12", "FloatFd",
              "Inexact", "SignedEnds", "OddMotorola", "Fd64Last", "Float64Motorola"]


@pytest.mark.parametrize("name", EDGE_NAMES)
def test_edge_layouts_decode_as_cantools(tmp_path: Path, name: str) -> None:
    """Full-length payloads as bytes, bytearray and memoryview; every shorter
    length as cantools' truncated decode; a longer one a FrameError (cantools
    refuses it too when told not to allow excess)."""
    from cantools.database.errors import DecodeError

    db = _load(tmp_path, EDGES)
    message = db.get_message_by_name(name)
    codec = compile_message(db, name)
    assert codec.fallback_reason is None
    rng = random.Random(name)
    size = message.length
    for payload in _payloads(rng, size, 150):
        theirs = message.decode(payload, decode_choices=False)
        for data in (payload, bytearray(payload), _view(payload)):
            _assert_same_decode(codec.decode(data), theirs)
        _assert_same_decode(codec._decode_generic(payload), theirs)
        cut = rng.randrange(size + 1)
        short = payload[:cut]
        theirs_short = message.decode(short, decode_choices=False, allow_truncated=True)
        _assert_same_decode(codec.decode(short), theirs_short)
        _assert_same_decode(codec.decode(_view(short)), theirs_short)
        longer = payload + b"\x00"
        with pytest.raises(DecodeError):
            message.decode(longer, decode_choices=False, allow_excess=False)
        with pytest.raises(FrameError, match=f"{name}: expected at most {size} bytes, got {size + 1}"):
            codec.decode(longer)
        with pytest.raises(FrameError):
            codec.decode(_view(longer))


@pytest.mark.parametrize("name", EDGE_NAMES)
def test_edge_layouts_encode_decoded_values_as_cantools(tmp_path: Path, name: str) -> None:
    """What a random payload decodes to, encoded back (when within the
    limits): cantools' strict bytes by every encode path, nothing clamped."""
    db = _load(tmp_path, EDGES)
    message = db.get_message_by_name(name)
    codec = compile_message(db, name)
    rng = random.Random(f"enc-{name}")
    checked = 0
    for payload in _payloads(rng, message.length, 150):
        values = message.decode(payload, decode_choices=False)
        if not _within(codec, values):
            continue
        expected = message.encode(values, strict=True)
        checked += 1
        assert codec.encode(values) == (expected, 0), values
        assert codec._encode_generic(values) == (expected, 0), values
        names = list(values)
        assert codec.encoder(names)(*values.values()) == (expected, 0)
        assert codec.encoder(names, keys=[f"k{n}" for n in names])(
            {f"k{n}": v for n, v in values.items()}) == (expected, 0)
        reordered = names[::-1]
        assert codec.encoder(reordered)(*(values[n] for n in reordered)) == (expected, 0)
        if names:
            first, rest = names[0], names[1:]
            assert codec.encoder(rest, fixed={first: values[first]})(
                *(values[n] for n in rest)) == (expected, 0)
    assert checked


def test_the_empty_message_encodes_and_decodes_nothing(tmp_path: Path) -> None:
    db = _load(tmp_path, EDGES)
    message = db.get_message_by_name("Empty")
    codec = compile_message(db, "Empty")
    assert codec.encode({}) == (message.encode({}, strict=True), 0) == (b"", 0)
    assert codec.decode(b"") == message.decode(b"", decode_choices=False) == {}
    with pytest.raises(FrameError):
        codec.decode(b"\x00")


def test_a_float64_scaled_below_one_at_its_limits_is_cantools(tmp_path: Path) -> None:
    """A float64 of scale 0.1: its limits are the widest raw float scaled;
    at them (and inside) the bytes are cantools'."""
    db = _load(tmp_path, EDGES)
    message = db.get_message_by_name("Float64Motorola")
    codec = compile_message(db, "Float64Motorola")
    sig = codec.signals["d"]
    for value in (sig.maximum, sig.minimum, math.nextafter(sig.maximum, 0.0), 0.0, -0.0, 1e-300,
                  5e-324, 123.456):
        assert codec.encode({"d": value}) == (message.encode({"d": value}, strict=True), 0), value


def test_wide_exact_integers_at_their_ends_are_cantools(tmp_path: Path) -> None:
    """64-bit identity fields decode to exact ints and encode exact ints
    (int inputs) at both ends, as cantools does."""
    db = _load(tmp_path, EDGES)
    for name, signal, values in (
            ("WideUnsigned", "u", (0, 1, 2**53 + 1, 2**63, 2**64 - 1, 2**64 - 2)),
            ("WideMotorola", "w", (-(2**63), 2**63 - 1, -1, 0, 2**53 + 1, -(2**53) - 1))):
        message = db.get_message_by_name(name)
        codec = compile_message(db, name)
        for value in values:
            expected = message.encode({signal: value}, strict=True)
            assert codec.encode({signal: value}) == (expected, 0), value
            decoded = codec.decode(expected)
            assert decoded == message.decode(expected, decode_choices=False) == {signal: value}
            assert isinstance(decoded[signal], int)


def test_int_and_bool_inputs_encode_as_cantools(tmp_path: Path) -> None:
    """Python ints (below 2**53) and bools are numbers like any other."""
    db = _load(tmp_path, EDGES)
    cases: list[tuple[str, dict[str, Any]]] = [
        ("OneByte", {"a": -1, "b": -3, "c": 3}),
        ("OneByte", {"a": False, "b": -2.5, "c": -3}),
        ("SignedEnds", {"p": -64, "q": 266, "r": -40, "s": 1}),
        ("SignedEnds", {"p": True, "q": -245, "r": 100, "s": -196607}),
        ("Fd12", {"x": True, "y": -64, "z": 2**61 - 1}),
        ("FloatFd", {"f": 1, "g": -100, "h": 7}),
        ("FloatFd", {"f": True, "g": False, "h": -(2**40)}),
        ("Inexact", {"t": 1, "u": -3, "v": 1000}),
        ("Fd64Last", {"head": 255, "mid": -(2**31), "last": True, "lastbit": 1, "tail": -32}),
        ("WideIntel", {"w": 5}),
    ]
    for name, values in cases:
        message = db.get_message_by_name(name)
        codec = compile_message(db, name)
        assert _within(codec, values)
        expected = message.encode(values, strict=True)
        assert codec.encode(values) == (expected, 0), (name, values)
        assert codec._encode_generic(values) == (expected, 0), (name, values)
        assert codec.encoder(list(values))(*values.values()) == (expected, 0), (name, values)
        if all(abs(v) <= 2**53 for v in values.values()):  # else a float cannot hold it
            as_floats = {n: float(v) for n, v in values.items()}
            assert codec.encode(as_floats) == (expected, 0), (name, as_floats)


# ---------------------------------------------------------------------------
# random DBC text: limits at the field's ends or on the raw grid inside,
# values at the limits, one ulp inside, one ulp beyond
# ---------------------------------------------------------------------------

SCALES = ("1", "0.1", "0.333333333333333333", "-0.25", "2", "-1", "0.001", "1e-05", "7", "0.5", "-0.1")
OFFSETS = ("0", "-40", "0.1", "1000", "-0.3", "12.5", "3")
WIDTHS = (1, 2, 3, 7, 8, 9, 12, 13, 16, 17, 24, 31, 32, 33, 52, 53, 54, 63, 64)


def _cells(start: int, length: int, big: bool, size: int) -> set[tuple[int, int]] | None:
    if big:
        msb = (start // 8) * 8 + (7 - start % 8)
        if msb + length > 8 * size:
            return None
        return {(j // 8, 7 - j % 8) for j in range(msb, msb + length)}
    if start + length > 8 * size:
        return None
    return {(k // 8, k % 8) for k in range(start, start + length)}


def _random_message(rng: random.Random, frame_id: int) -> tuple[str, str] | None:
    """One random message's ``BO_`` block and its CAN FD attribute line (or "")."""
    size = rng.choice((1, 2, 3, 5, 8, 12, 16, 64))
    used: set[tuple[int, int]] = set()
    lines: list[str] = []
    for i in range(rng.randint(1, 10)):
        length = rng.choice(WIDTHS)
        big = rng.random() < 0.5
        for _ in range(30):
            start = rng.randrange(8 * size)
            cells = _cells(start, length, big, size)
            if cells is not None and not cells & used:
                break
        else:
            continue
        used |= cells
        signed = rng.random() < 0.5
        scale_text, offset_text = rng.choice(SCALES), rng.choice(OFFSETS)
        scale, offset = float(scale_text), float(offset_text)
        low, high = (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)
        kind = rng.random()
        if kind < 0.3:
            limits = "0|0"
        elif kind < 0.7:  # on the raw grid, inside the field
            a, b = sorted((rng.randint(low, high) * scale + offset, rng.randint(low, high) * scale + offset))
            limits = f"{a!r}|{b!r}"
        else:  # the field's ends
            a, b = sorted((low * scale + offset, high * scale + offset))
            limits = f"{a!r}|{b!r}"
        lines.append(f' SG_ s{i} : {start}|{length}@{0 if big else 1}{"-" if signed else "+"} '
                     f'({scale_text},{offset_text}) [{limits}] "" N')
    if not lines:
        return None
    attribute = f'BA_ "VFrameFormat" BO_ {frame_id} 14;\n' if size > 8 else ""
    return f"BO_ {frame_id} R{frame_id}: {size} N\n" + "\n".join(lines) + "\n\n", attribute


def _random_dbc(seed: int, count: int) -> str:
    rng = random.Random(seed)
    messages: list[str] = []
    attributes: list[str] = []
    for frame_id in range(100, 100 + count):
        made = _random_message(rng, frame_id)
        if made is not None:
            messages.append(made[0])
            attributes.append(made[1])
    return "".join(messages) + FD_ATTRIBUTES + "".join(attributes)


def _edge_value(rng: random.Random, low: float, high: float) -> float:
    choice = rng.randrange(6)
    if choice == 0:
        value = low
    elif choice == 1:
        value = high
    elif choice == 2:
        value = math.nextafter(high, -math.inf)
    elif choice == 3:
        value = math.nextafter(low, math.inf)
    elif choice == 4 and math.ceil(low) <= math.floor(high):
        value = float(rng.randint(math.ceil(low), math.floor(high)))  # whole, as a float
    else:
        value = rng.uniform(low, high)
    return min(max(value, low), high)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_values_at_and_beyond_the_limits_are_cantools(tmp_path: Path, seed: int) -> None:
    """In range (limits included, one ulp inside): cantools' strict bytes,
    nothing clamped, by the generated and the signal-by-signal encode (values
    cantools itself cannot place, rounding past the field, are skipped). One
    ulp beyond a limit: the limit's bytes, counted once."""
    db = _load(tmp_path, _random_dbc(seed, 60))
    rng = random.Random(seed)
    checked = 0
    for message in db.messages:
        codec = compile_message(db, message.name)
        for _ in range(8):
            values = {s.name: _edge_value(rng, codec.signals[s.name].minimum, codec.signals[s.name].maximum)
                      for s in message.signals}
            try:
                expected = message.encode(values, strict=True)
            except Exception:  # noqa: BLE001 - a limit whose raw value rounds past the field
                continue
            checked += 1
            assert codec.encode(values) == (expected, 0), (message.name, values)
            assert codec._encode_generic(values) == (expected, 0), (message.name, values)
            names = list(values)
            assert codec.encoder(names, keys=names)(values) == (expected, 0)
        for sig in codec.signals.values():
            if not math.isfinite(2 * sig.maximum) or not math.isfinite(2 * sig.minimum):
                continue
            at_max, at_min = codec.encode({sig.name: sig.maximum}), codec.encode({sig.name: sig.minimum})
            assert codec.encode({sig.name: math.nextafter(sig.maximum, math.inf)}) == (at_max[0], 1)
            assert codec.encode({sig.name: math.nextafter(sig.minimum, -math.inf)}) == (at_min[0], 1)
            assert codec.encode({sig.name: sig.maximum + abs(sig.maximum) + 1e6}) == (at_max[0], 1)
            assert codec.encode({sig.name: sig.minimum - abs(sig.minimum) - 1e6}) == (at_min[0], 1)
            assert codec.encoder([sig.name])(math.nextafter(sig.maximum, math.inf)) == (at_max[0], 1)
    assert checked > 100


# ---------------------------------------------------------------------------
# errors: non-finite values and unknown names, by every path, as cantools refuses them
# ---------------------------------------------------------------------------

ERRORS = """
BO_ 30 Many: 8 N
 SG_ b : 8|8@1+ (1,0) [0|255] "" N
 SG_ c : 16|8@1- (0.5,0) [-64|63.5] "" N
 SG_ d : 31|8@0+ (1,0) [0|255] "" N
 SG_ e : 32|8@1+ (1,0) [0|255] "" N
 SG_ f : 40|8@1+ (1,0) [0|255] "" N
 SG_ g : 48|8@1+ (1,0) [0|255] "" N
"""


def test_non_finite_values_and_unknown_names_raise_encode_error_even_past_the_encoder_cache(
        tmp_path: Path) -> None:
    """More sets of names than are cached go signal by signal: still the same
    bytes as cantools, and still EncodeError where cantools refuses too."""
    db = _load(tmp_path, ERRORS)
    message = db.get_message_by_name("Many")
    codec = compile_message(db, "Many")
    names = "bcdefg"
    every = {n: 1 for n in names}
    zeros = {n: 0 for n in names}  # what canplug sends for a signal not given
    for count in (1, 2, 3):
        for subset in itertools.permutations(names, count):
            values = {n: 1.0 for n in subset}
            expected = message.encode({**zeros, **values}, strict=True)
            assert codec.encode(values) == (expected, 0)
    assert len(codec._encoders) == 32  # full: what follows is the signal-by-signal path
    values = {"c": -64.0, "b": 255, "g": True}
    assert codec.encode(values) == (message.encode({**zeros, **values}, strict=True), 0)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(Exception):  # noqa: B017 - cantools refuses it with one error or another
            message.encode({**every, "c": bad}, strict=True)
        for attempt in ({"c": bad}, {"c": bad, "b": 1}, {**every, "c": bad}, {"b": 2, "e": 1, "c": bad}):
            with pytest.raises(EncodeError, match="Many.c: expected a finite number"):
                codec.encode(attempt)
        with pytest.raises(EncodeError, match="Many.c: expected a finite number"):
            codec.encoder(["b", "c"])(1, bad)
    from cantools.database.errors import EncodeError as CantoolsEncodeError

    with pytest.raises((KeyError, CantoolsEncodeError)):
        message.encode({**every, "nope": 1}, strict=True)
    for attempt in ({"nope": 1.0}, {"b": 1, "nope": 1.0}, {**every, "nope": 1.0}):
        with pytest.raises(EncodeError, match="Many: no signal named 'nope'"):
            codec.encode(attempt)
    with pytest.raises(EncodeError, match="Many: no signal named 'nope'"):
        codec.encoder(["b", "nope"])


# ---------------------------------------------------------------------------
# multiplexed messages
# ---------------------------------------------------------------------------

MUX = """
BO_ 20 ScaledMotorolaMux: 8 N
 SG_ M M : 7|8@0- (2,-4) [-260|250] "" N
 SG_ a m0 : 15|16@0+ (1,0) [0|65535] "" N
 SG_ b m2 : 15|16@0- (0.5,0) [-16384|16383.5] "" N
 SG_ c m4 : 8|8@1+ (1,0) [0|255] "" N
 SG_ k : 63|8@0- (0.1,0) [-12.8|12.7] "" N

BO_ 21 RangedMux: 8 N
 SG_ M M : 0|4@1+ (1,0) [0|15] "" N
 SG_ a m0 : 8|8@1+ (1,0) [0|255] "" N
 SG_ e m1 : 16|8@1+ (1,0) [0|255] "" N
 SG_ f m1 : 31|9@0- (0.25,1) [0|0] "" N

BO_ 22 DeepMux: 8 N
 SG_ A M : 0|2@1+ (1,0) [0|3] "" N
 SG_ B m1M : 2|2@1+ (1,0) [0|3] "" N
 SG_ C m2M : 4|2@1+ (1,0) [0|3] "" N
 SG_ D m3M : 6|2@1+ (1,0) [0|3] "" N
 SG_ x m1 : 8|8@1+ (1,0) [0|255] "" N
 SG_ y m0 : 16|8@1- (1,0) [-128|127] "" N
 SG_ z m2 : 24|16@1+ (0.1,0) [0|6553.5] "" N
 SG_ w m1 : 40|8@1+ (1,0) [0|255] "" N
 SG_ q m0 : 48|8@1+ (1,0) [0|255] "" N
 SG_ r : 56|8@1- (1,0) [-128|127] "" N

BO_ 23 BigFdMux: 12 N
 SG_ Sel M : 39|12@0- (1,0) [-2048|2047] "" N
 SG_ lo m5 : 0|8@1+ (1,0) [0|255] "" N
 SG_ wide m7 : 48|40@1- (0.001,0) [0|0] "" N
 SG_ fl m9 : 64|32@1- (1,0) [-1000|1000] "" N
 SG_ end m7 : 95|1@1+ (1,0) [0|1] "" N

VAL_ 20 M 8 "EIGHT" 250 "BIG" ;
VAL_ 23 Sel 100 "NAMED" ;
SIG_VALTYPE_ 23 fl : 1;
SG_MUL_VAL_ 21 e M 1-3, 5-7, 12-15;
SG_MUL_VAL_ 21 f M 1-1, 14-14;
SG_MUL_VAL_ 22 B A 1-1;
SG_MUL_VAL_ 22 x A 0-0, 2-2;
SG_MUL_VAL_ 22 C B 2-3;
SG_MUL_VAL_ 22 y B 0-1;
SG_MUL_VAL_ 22 D C 3-3;
SG_MUL_VAL_ 22 z C 0-2;
SG_MUL_VAL_ 22 w D 1-1;
SG_MUL_VAL_ 22 q D 0-0, 2-3;
""" + FD_ATTRIBUTES + 'BA_ "VFrameFormat" BO_ 23 14;\n'

MUX_NAMES = ["ScaledMotorolaMux", "RangedMux", "DeepMux", "BigFdMux"]


def _mux_payloads(name: str, rng: random.Random, size: int, count: int) -> Iterator[bytearray]:
    """Random payloads, their multiplexer bits often set to a selecting value."""
    for _ in range(count):
        data = bytearray(rng.randrange(256) for _ in range(size))
        if name == "ScaledMotorolaMux" and rng.random() < 0.8:
            data[0] = rng.choice((2, 3, 4, 6, 8, 20, 127, 0x80, 0xFE, 0xFF, 0x7F, 0x01))
        elif name == "BigFdMux" and rng.random() < 0.8:
            raw = rng.choice((5, 7, 9, 100, -1, 0, 6, 2047, -2048)) & 0xFFF
            data[4] = raw >> 4
            data[5] = (data[5] & 0x0F) | ((raw & 0xF) << 4)
        yield data


@pytest.mark.parametrize("name", MUX_NAMES)
def test_multiplexed_edges_decode_as_cantools(tmp_path: Path, name: str) -> None:
    """Selected frames decode as cantools' (bytes, bytearray, memoryview,
    truncated); a multiplexer value that selects nothing is a FrameError where
    cantools raises DecodeError."""
    from cantools.database.errors import DecodeError

    db = _load(tmp_path, MUX)
    message = db.get_message_by_name(name)
    codec = compile_message(db, name)
    assert codec.is_multiplexed and codec.fallback_reason is None
    rng = random.Random(name)
    selected = unselected = 0
    for data in _mux_payloads(name, rng, message.length, 600):
        payload = bytes(data)
        try:
            theirs = message.decode(payload, decode_choices=False)
        except DecodeError:
            unselected += 1
            for given in (payload, data, _view(payload)):
                with pytest.raises(FrameError, match=f"{name}: expected multiplexer"):
                    codec.decode(given)
            continue
        selected += 1
        for given in (payload, data, _view(payload)):
            _assert_same_decode(codec.decode(given), theirs)
        _assert_same_decode(codec._decode_generic(payload), theirs)
        cut = rng.randrange(message.length + 1)
        theirs_short = message.decode(payload[:cut], decode_choices=False, allow_truncated=True)
        _assert_same_decode(codec.decode(_view(payload[:cut])), theirs_short)
        with pytest.raises(FrameError):
            codec.decode(payload + b"\x00")
    assert selected > 50 and unselected > 10


@pytest.mark.parametrize("name", MUX_NAMES)
def test_multiplexed_edges_encode_as_cantools(tmp_path: Path, name: str) -> None:
    """A selected frame's decoded values encode to cantools' bytes: by
    ``encode`` (ints and floats), by the positional encoder, by one with the
    multiplexers ``fixed``, by the generic path, and with the values of the
    other frames' signals given too (ignored)."""
    from cantools.database.errors import DecodeError

    db = _load(tmp_path, MUX)
    message = db.get_message_by_name(name)
    codec = compile_message(db, name)
    rng = random.Random(f"enc-{name}")
    checked = 0
    for data in _mux_payloads(name, rng, message.length, 400):
        try:
            values = message.decode(bytes(data), decode_choices=False)
        except DecodeError:
            continue
        if not _within(codec, values):
            continue
        expected = message.encode(values, strict=True)
        checked += 1
        assert codec.encode(values) == (expected, 0), values
        assert codec.encode({n: float(v) for n, v in values.items()}) == (expected, 0), values
        assert codec._encode_generic(values) == (expected, 0), values
        names = list(values)
        assert codec.encoder(names)(*values.values()) == (expected, 0)
        assert codec.encoder(names, keys=[f"k{n}" for n in names])(
            {f"k{n}": v for n, v in values.items()}) == (expected, 0)
        muxes = [n for n in names if message.get_signal_by_name(n).is_multiplexer]
        rest = [n for n in names if n not in muxes]
        assert codec.encoder(rest, fixed={m: values[m] for m in muxes})(
            *(values[n] for n in rest)) == (expected, 0)
        # every signal of the message named, the other frames' at 0: ignored
        every = {s.name: 0 for s in message.signals}
        every.update(values)
        assert codec.encode(every)[0] == expected
        others = [n for n in every if n not in values]
        assert codec.encoder([*names, *others])(*values.values(), *(0 for _ in others))[0] == expected
        if checked == 60:
            break
    assert checked > 30


def test_a_fixed_multiplexer_selecting_no_frame_is_refused_as_cantools_refuses_it(tmp_path: Path) -> None:
    from cantools.database.errors import EncodeError as CantoolsEncodeError

    db = _load(tmp_path, MUX)
    message = db.get_message_by_name("DeepMux")
    codec = compile_message(db, "DeepMux")
    # A=1 selects B's frames; B=2 selects C's; C=3 selects D's; D=1 selects w
    values = {"A": 1, "B": 2, "C": 3, "D": 1, "w": 9, "r": -5}
    expected = message.encode(values, strict=True)
    assert codec.encoder(["w", "r"], fixed={"A": 1, "B": 2, "C": 3, "D": 1})(9, -5) == (expected, 0)
    assert codec.encoder(["D", "w", "r"], fixed={"A": 1, "B": 2, "C": 3})(1, 9, -5) == (expected, 0)
    # D not given: 0 raw, which selects q (q then 0)
    assert codec.encoder(["r"], fixed={"A": 1, "B": 2, "C": 3})(-5)[0] == message.encode(
        {"A": 1, "B": 2, "C": 3, "D": 0, "q": 0, "r": -5}, strict=True)
    # the scaled multiplexer: physical 6 (raw 5) selects nothing, in cantools as in canplug
    scaled = db.get_message_by_name("ScaledMotorolaMux")
    with pytest.raises(CantoolsEncodeError):
        scaled.encode({"M": 6, "k": 0}, strict=True)
    scaled_codec = compile_message(db, "ScaledMotorolaMux")
    with pytest.raises(EncodeError, match="ScaledMotorolaMux.M: the multiplexer is 6, which selects no frame"):
        scaled_codec.encoder(["k"], fixed={"M": 6})
    with pytest.raises(EncodeError, match="ScaledMotorolaMux.M: the multiplexer is 6, which selects no frame"):
        scaled_codec.encode({"M": 6, "k": 0})
    # a value named by the value table with no signal of its own is a frame (raw 8 -> physical 12
    # is not: cantools keys the table's raw values as multiplexer values)
    assert scaled_codec.encode({"M": 8, "k": 1.5}) == (scaled.encode({"M": 8, "k": 1.5}, strict=True), 0)
    assert scaled_codec.encode({"M": 250, "k": -12.8}) == (
        scaled.encode({"M": 250, "k": -12.8}, strict=True), 0)


# ---- found by this file's review, fixed in canplug ------------------------------------------

def test_a_scale_0_signal_is_refused_past_the_encoder_cache(tmp_path: Path) -> None:
    """Past the cache of generated encoders a mapping is encoded signal by
    signal: that path refuses a scale-0 signal too (it divided by zero)."""
    db = _load(tmp_path, 'BO_ 30 Z: 8 N\n SG_ a : 0|8@1+ (0,5) [0|0] "" N\n'
               + "".join(f' SG_ {n} : {8 * k}|8@1+ (1,0) [0|255] "" N\n' for k, n in enumerate("bcde", 1)))
    codec = compile_message(db, "Z")
    for size in range(1, 4):
        for names in itertools.permutations("bcde", size):
            codec.encode({n: 1 for n in names})
    with pytest.raises(EncodeError, match="scale is 0"):
        codec.encode({"a": 5})
    with pytest.raises(EncodeError, match="scale is 0"):
        codec._encode_generic({"a": 5})


@pytest.mark.parametrize("fixed", [{"s": math.nan}, {"f": math.nan}, {"f": math.inf},
                                   {"s": -math.inf}, {"M": math.nan}])
def test_a_fixed_value_that_is_not_finite_is_refused_when_the_encoder_is_made(
        tmp_path: Path, fixed: dict[str, float]) -> None:
    """A fixed value is a constant of the generated code: NaN made a
    ValueError or a NameError (``nan`` in the source), infinity was clamped
    silently; now all are an EncodeError, as ``encode`` gives."""
    db = _load(tmp_path, 'BO_ 10 Ch: 8 N\n SG_ s : 0|8@1+ (1,0) [0|100] "" N\n'
               ' SG_ f : 12|32@1- (1,0) [-10|10] "" N\n'
               'BO_ 11 Mx: 8 N\n SG_ M M : 0|8@1+ (1,0) [0|3] "" N\n SG_ e m1 : 8|8@1+ (1,0) [0|9] "" N\n'
               '\nSIG_VALTYPE_ 10 f : 1;\n')
    name = "Mx" if "M" in fixed else "Ch"
    codec = compile_message(db, name)
    sent = {"Ch": ["s", "f"], "Mx": ["e"]}[name]
    with pytest.raises(EncodeError, match="expected a finite number as its fixed value"):
        codec.encoder([n for n in sent if n not in fixed], fixed=fixed)


def test_value_table_entries_beyond_the_limits_are_sent_as_cantools_sends_them(tmp_path: Path) -> None:
    """cantools' strict encode skips its range check for a raw value of the
    value table ("signal not available" 0xFF beyond [0|100]): so does
    canplug, on every path; a value off the table is still clamped."""
    db = _load(tmp_path, 'BO_ 10 V: 8 N\n SG_ s : 0|8@1+ (1,0) [0|100] "" N\n'
               ' SG_ t : 8|16@1- (0.1,0) [-100|100] "" N\n SG_ u : 31|12@0+ (1,0) [0|1000] "" N\n'
               ' SG_ w : 48|16@1+ (1,0) [0|1000] "" N\n\n'
               'VAL_ 10 s 255 "SNA" 254 "ERR" 50 "half" ;\nVAL_ 10 t -32768 "SNA" ;\n'
               'VAL_ 10 u 4095 "SNA" ;\nVAL_ 10 w 65535 "SNA" ;\n')
    codec = compile_message(db, "V")
    message = db.get_message_by_name("V")
    for values in ({"s": 255, "t": -3276.8, "u": 4095, "w": 65535}, {"s": 254, "t": 1.0, "u": 5, "w": 3},
                   {"s": 254.6, "t": -3276.8, "u": 4095.2, "w": 65535}):
        expected = (bytes(message.encode(values)), 0)
        assert codec.encode(values) == expected
        assert codec.encoder(list(values))(*values.values()) == expected
        assert codec._encode_generic(values) == expected
    payload, clamped = codec.encode({"s": 253, "t": 1.0, "u": 5, "w": 3})
    assert (payload[0], clamped) == (100, 1)  # not in the table: clamped to the limit, counted
    message.encode({"s": 100, "t": 1.0, "u": 5, "w": 3})  # (cantools refuses 253 outright)


@pytest.mark.parametrize("message_name, values", [
    ("Rng", {"M": 0.6, "a": 5}), ("Rng", {"M": 3.5, "e": 5}), ("Rng", {"M": 20, "e": 5}),
    ("Sc", {"M": 3, "b": 5}), ("Sc", {"M": 5, "c": 5}), ("Sc", {"M": 300, "c": 5})])
def test_a_multiplexer_value_off_its_grid_or_range_selects_no_frame(
        tmp_path: Path, message_name: str, values: dict[str, float]) -> None:
    """A multiplexer value its bit field does not hold exactly (between two
    raw steps, or beyond its range) was rounded or clamped to some frame's
    value, and the signals of the frame asked for were dropped silently
    (cantools picks a frame by ``int(value)`` but writes the rounded bits: a
    frame that decodes as another); now it selects no frame, on every path."""
    db = _load(tmp_path, 'BO_ 21 Rng: 8 N\n SG_ M M : 0|4@1+ (1,0) [0|15] "" N\n'
               ' SG_ a m0 : 8|8@1+ (1,0) [0|255] "" N\n SG_ e m1 : 16|8@1+ (1,0) [0|255] "" N\n'
               'BO_ 22 Sc: 8 N\n SG_ M M : 7|8@0- (2,-4) [-260|250] "" N\n'
               ' SG_ b m2 : 8|8@1+ (1,0) [0|255] "" N\n SG_ c m4 : 16|8@1+ (1,0) [0|255] "" N\n'
               '\nSG_MUL_VAL_ 21 e M 1-3, 5-7;\n')
    codec = compile_message(db, message_name)
    rest = {k: v for k, v in values.items() if k != "M"}
    with pytest.raises(EncodeError, match="selects no frame"):
        codec.encode(values)
    with pytest.raises(EncodeError, match="selects no frame"):
        codec._encode_generic(values)
    with pytest.raises(EncodeError, match="selects no frame"):
        codec.encoder(list(values))(*values.values())
    with pytest.raises(EncodeError, match="selects no frame"):
        codec.encoder(list(rest), fixed={"M": values["M"]})
    on_grid = {"M": {"Rng": 1, "Sc": 4}[message_name], **rest}
    frame_signal = {"Rng": "e", "Sc": "c"}[message_name]
    good = {"M": on_grid["M"], frame_signal: 5}
    assert codec.encode(good) == (bytes(db.get_message_by_name(message_name).encode(good)), 0)


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("scale,offset", [
    (1.0, 0.0), (0.5, 0.0), (0.5, -0.0), (-0.25, 0.0), (24 / 4095, -12.0), (1.0, 3.0),
    (0.1, 0.1), (-1.0, -0.0), (1e-9, 1e9), (3.0, 0.0)])
def test_a_fields_table_holds_what_its_expression_computes(signed: bool, scale: float,
                                                           offset: float) -> None:
    """A narrow field decodes by its table, built with the scaling's case
    decided once: each entry is what the field's expression gives for its raw
    value, bit for bit (a -0.0 offset, a negative scale, a signed raw)."""
    from canplug.codegen import _physical, _table
    from canplug.signal_codec import SignalCodec

    length = 7
    sig = SignalCodec("table", False, 0, length, signed, scale, offset, 0.0, 0.0, 0)
    table = _table(length, signed, scale.hex(), offset.hex())
    half = 1 << (length - 1)
    for bits in range(1 << length):
        raw = bits - (bits & half) * 2 if signed else bits
        want = _physical(raw, sig)
        got = table[bits]
        assert struct.pack("<d", got) == struct.pack("<d", want), (bits, got, want)
