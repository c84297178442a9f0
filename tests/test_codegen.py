"""The generated codecs against cantools, on random messages: random layouts
(any bit position, Intel and Motorola mixed, signed and unsigned, 1..64-bit
integers with exact wide values, IEEE float32 / float64 on and off byte
boundaries, with and without DBC limits, scale and offset, value tables,
classic and CAN FD lengths), random payloads and random in-range values.

Each example builds a cantools message from the random layout, compiles it
with canplug, and checks: decode of a full-length payload equals cantools'
(NaN as NaN, exact ints for wide identity-scaled fields), decode of a
truncated payload equals cantools' ``allow_truncated`` one, encode of
in-range values equals cantools' strict encode and clamps nothing, and the
positional and mapping encoders agree with ``encode``.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools
import cantools.database.can as candb
import pytest
from cantools.database.conversion import BaseConversion
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from canplug import compile_message, load_dbc
from canplug.codec import MessageCodec

LENGTHS = (1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@dataclass(frozen=True)
class Layout:
    """One random signal, in cantools' terms."""

    start: int
    length: int
    big_endian: bool
    signed: bool
    is_float: bool
    scale: float
    offset: float
    limits: tuple[float, float] | None
    choices: bool


def _physical_bits(start: int, length: int, big_endian: bool) -> set[tuple[int, int]]:
    """(byte, bit) cells a signal covers: Intel counts LSB-first from bit 0 of
    byte 0; Motorola's start is the MSB in cantools' sawtooth numbering."""
    cells = set()
    if big_endian:
        msb = (start // 8) * 8 + (7 - start % 8)  # network index, MSB first
        for j in range(msb, msb + length):
            cells.add((j // 8, 7 - j % 8))
    else:
        for k in range(start, start + length):
            cells.add((k // 8, k % 8))
    return cells


def _fits(start: int, length: int, big_endian: bool, size: int) -> bool:
    if big_endian:
        msb = (start // 8) * 8 + (7 - start % 8)
        return msb + length <= 8 * size
    return start + length <= 8 * size


def _random_layout(rng: random.Random, size: int, used: set[tuple[int, int]]) -> Layout | None:
    """One random signal placed in the free cells of a ``size``-byte frame
    (``used`` grows by its cells), or ``None`` when no room was found."""
    is_float = rng.random() < 0.25
    length = rng.choice((32, 64)) if is_float else rng.choice((1, 2, 7, 8, 12, 16, 20, 31, 32, 53, 54, 63, 64))
    big = rng.random() < 0.4
    aligned = rng.random() < 0.5
    for _ in range(20):  # find room for it
        start = rng.randrange(0, 8 * size)
        if aligned:
            start = (start // 8) * 8 + (7 if big else 0)
        if not _fits(start, length, big, size):
            continue
        cells = _physical_bits(start, length, big)
        if cells & used:
            continue
        break
    else:
        return None
    used |= cells
    scale = rng.choice((1.0, 1.0, 0.5, 0.1, 0.001, 2.0, -0.25, 3.7e-5))
    offset = rng.choice((0.0, 0.0, -40.0, 12.5, 1000.0))
    if is_float and rng.random() < 0.5:
        scale, offset = 1.0, 0.0
    limits = None
    if rng.random() < 0.5:
        span = 1e6 if is_float else abs(scale) * (2 ** min(length, 52) - 1)
        low = offset - span * rng.random() * (0.5 if not is_float else 1.0)
        high = low + span * rng.random()
        limits = (low, high) if high > low else None
    return Layout(start, length, big, rng.random() < 0.5 and not is_float or is_float,
                  is_float, scale, offset, limits, rng.random() < 0.2 and not is_float)


def _signal(name: str, sig: Layout, **mux: object) -> candb.Signal:
    choices = {0: "ZERO", 1: "ONE"} if sig.choices else None
    return candb.Signal(
        name=name, start=sig.start, length=sig.length,
        byte_order="big_endian" if sig.big_endian else "little_endian",
        is_signed=sig.signed,
        conversion=BaseConversion.factory(scale=sig.scale, offset=sig.offset, choices=choices,
                                          is_float=sig.is_float),
        minimum=None if sig.limits is None else sig.limits[0],
        maximum=None if sig.limits is None else sig.limits[1], **mux)  # type: ignore[arg-type]


@st.composite
def messages(draw: st.DrawFn) -> tuple[candb.Message, int]:
    size = draw(st.sampled_from(LENGTHS))
    used: set[tuple[int, int]] = set()
    rng = random.Random(draw(st.integers(0, 2**32)))
    signals = [sig for sig in (_random_layout(rng, size, used) for _ in range(draw(st.integers(1, 24))))
               if sig is not None]
    assume(signals)
    message = candb.Message(frame_id=0x123, name="Random", length=size,
                            signals=[_signal(f"s{i}", sig) for i, sig in enumerate(signals)],
                            is_fd=size > 8, strict=True)
    return message, size


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(spec=messages(), data=st.data())
def test_decode_is_cantools_decode(spec: tuple[candb.Message, int], data: st.DataObject) -> None:
    message, size = spec
    codec = MessageCodec(message, {})
    payload = data.draw(st.binary(min_size=size, max_size=size))
    ours = codec.decode(payload)
    theirs = message.decode(payload, decode_choices=False)
    assert set(ours) == set(theirs)
    for name, value in theirs.items():
        assert _same(ours[name], value), (name, ours[name], value)
        sig = message.get_signal_by_name(name)
        if sig.length > 53 and sig.scale == 1 and sig.offset == 0 and not sig.is_float:
            assert isinstance(ours[name], int)  # exact, not a float's approximation


@SETTINGS
@given(spec=messages(), data=st.data())
def test_truncated_decode_is_cantools_truncated_decode(spec: tuple[candb.Message, int],
                                                       data: st.DataObject) -> None:
    message, size = spec
    codec = MessageCodec(message, {})
    payload = data.draw(st.binary(min_size=0, max_size=size))
    ours = codec.decode(payload)
    theirs = message.decode(payload, decode_choices=False, allow_truncated=True)
    assert set(ours) == set(theirs)
    for name, value in theirs.items():
        assert _same(ours[name], value), name


@SETTINGS
@given(spec=messages(), data=st.data())
def test_the_raw_key_of_a_signal_is_its_raw_bits(spec: tuple[candb.Message, int],
                                                 data: st.DataObject) -> None:
    """What a coalescing drain groups payload-routed frames by: the raw bits
    of the node signal, read from the fewest bytes, as cantools reads them."""
    message, size = spec
    codec = MessageCodec(message, {})
    payload = bytearray(data.draw(st.binary(min_size=size, max_size=size)))
    raw = message.decode(bytes(payload), decode_choices=False, scaling=False)
    for sig in message.signals:
        key = codec.raw_key(sig.name)
        if sig.is_float:
            assert _same(key(payload), codec.decode(payload)[sig.name])
            continue
        bits = raw[sig.name] & ((1 << sig.length) - 1)  # cantools' raw is signed for a signed signal
        assert key(payload) == bits == key(bytes(payload)), sig.name
        with pytest.raises(LookupError):
            key(payload[:-1])
        with pytest.raises(LookupError):
            key(payload + b"\0")


def _value(sig: candb.Signal, rng: random.Random) -> float:
    """A random physical value within what cantools' strict encode accepts."""
    if sig.is_float:
        low, high = (sig.minimum, sig.maximum) if sig.minimum is not None else (-1e6, 1e6)
        value = rng.uniform(low, high)
        width = "<f" if sig.length == 32 else "<d"
        raw = struct.unpack(width, struct.pack(width, (value - sig.offset) / sig.scale))[0]
        return raw * sig.scale + sig.offset if sig.minimum is None else value
    n = sig.length
    low_raw, high_raw = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    raw = rng.randint(low_raw, high_raw)
    value = raw * sig.scale + sig.offset
    if sig.minimum is not None and not sig.minimum <= value <= sig.maximum:
        value = rng.uniform(sig.minimum, sig.maximum)
    return value


@SETTINGS
@given(spec=messages(), seed=st.integers(0, 2**32))
def test_encode_is_cantools_strict_encode(spec: tuple[candb.Message, int], seed: int) -> None:
    message, _ = spec
    codec = MessageCodec(message, {})
    rng = random.Random(seed)
    values = {sig.name: _value(sig, rng) for sig in message.signals}
    try:
        expected = message.encode(values, strict=True)
    except Exception:  # noqa: BLE001 - a value cantools itself cannot place (raw rounding at the edge)
        assume(False)
    data, clamped = codec.encode(values)
    assert data == expected, values
    assert clamped == 0
    names = list(values)
    positional = codec.encoder(names)
    assert positional(*values.values()) == (data, 0)
    by_key = codec.encoder(names, keys=[f"k{n}" for n in names])
    assert by_key({f"k{n}": v for n, v in values.items()}) == (data, 0)
    # fixed values folded in give the same frame
    first, rest = names[0], names[1:]
    folded = codec.encoder(rest, fixed={first: values[first]})
    assert folded(*(values[n] for n in rest))[0] == data


@SETTINGS
@given(spec=messages(), seed=st.integers(0, 2**32))
def test_out_of_range_is_clamped_to_the_limit_and_counted(spec: tuple[candb.Message, int],
                                                          seed: int) -> None:
    message, _ = spec
    codec = MessageCodec(message, {})
    rng = random.Random(seed)
    name = rng.choice([s.name for s in message.signals])
    sig = codec.signals[name]
    beyond = sig.maximum + abs(sig.maximum) + 1.0 if math.isfinite(sig.maximum * 2) else math.inf
    assume(math.isfinite(beyond))
    data, clamped = codec.encode({name: beyond})
    if not sig.is_float and sig._rounded(beyond) in sig.choices_beyond:
        # a value of the signal's value table beyond its limits is sent as it is, not
        # clamped, as cantools' strict encode takes it (tests/test_codegen_edges.py)
        raw = sig._rounded(beyond)
        assert clamped == 0
        assert codec.decode(data)[name] == sig.from_raw(raw & sig.mask)
        return
    assert clamped == 1
    assert codec.encode({name: sig.maximum})[0] == data  # the limit's frame (itself clamped
    # to the bit field when the DBC's limit lies beyond it)


def test_a_float_field_on_a_byte_boundary_is_one_unpack() -> None:
    """The aligned layout is one struct call both ways (the fast path for
    ODrive-style messages), and a NaN decodes as NaN."""
    message = candb.Message(frame_id=1, name="Aligned", length=8, signals=[
        candb.Signal("pos", 0, 32, conversion=BaseConversion.factory(is_float=True), is_signed=True),
        candb.Signal("vel", 32, 16, is_signed=True, conversion=BaseConversion.factory(scale=0.001)),
        candb.Signal("torque", 48, 16, is_signed=True, conversion=BaseConversion.factory(scale=0.001)),
    ])
    codec = MessageCodec(message, {})
    data, _ = codec.encode({"pos": -1.5, "vel": 0.25, "torque": -0.5})
    assert data == struct.pack("<fhh", -1.5, 250, -500)
    decoded = codec.decode(struct.pack("<fhh", math.nan, 1, -1))
    assert math.isnan(decoded["pos"]) and decoded["vel"] == 0.001 and decoded["torque"] == -0.001


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_raises_in_every_generated_encoder(bad: float) -> None:
    from canplug.errors import EncodeError

    message = candb.Message(frame_id=1, name="M", length=8, signals=[
        candb.Signal("a", 0, 12, conversion=BaseConversion.factory(scale=0.5)),
        candb.Signal("f", 32, 32, conversion=BaseConversion.factory(is_float=True), is_signed=True)])
    codec = MessageCodec(message, {})
    for name in ("a", "f"):
        with pytest.raises(EncodeError, match=f"M.{name}: expected a finite number"):
            codec.encode({name: bad})
        with pytest.raises(EncodeError, match=f"M.{name}: expected a finite number"):
            codec.encoder([name])(bad)


# ---------------------------------------------------------------------------
# multiplexed messages: a multiplexer, several values each with its own random
# signals, signals in every frame, sometimes a nested multiplexer, a second
# multiplexer beside the first, a value table naming a value with no signals
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """One frame of a multiplexed message: the raw bits each multiplexer on
    the way holds, and the names of the signals the frame carries."""

    bits: tuple[tuple[Layout, int], ...]
    signals: tuple[str, ...]


@dataclass(frozen=True)
class MuxCase:
    message: candb.Message
    size: int
    paths: tuple[Frame, ...]
    unselected: tuple[tuple[Layout, int], ...]  # raw bits of the root multiplexer selecting nothing


def _key(sig: Layout, raw: int) -> int:
    """The multiplexer value raw bits hold, as cantools reads it: int(physical)."""
    if sig.is_float:
        width = "<f" if sig.length == 32 else "<d"
        return int(struct.unpack(width, raw.to_bytes(sig.length // 8, "little"))[0] * sig.scale + sig.offset)
    if sig.signed and raw & (1 << (sig.length - 1)):
        raw -= 1 << sig.length
    return int(raw * sig.scale + sig.offset)


def _put(payload: bytearray, sig: Layout, raw: int) -> None:
    """Write ``raw`` into ``sig``'s bits, cell by cell (independently of the codec)."""
    for k in range(sig.length):
        bit = (raw >> k) & 1
        if sig.big_endian:
            network = (sig.start // 8) * 8 + (7 - sig.start % 8) + (sig.length - 1 - k)
            byte, pos = network // 8, 7 - network % 8
        else:
            byte, pos = (sig.start + k) // 8, (sig.start + k) % 8
        payload[byte] = (payload[byte] & ~(1 << pos)) | (bit << pos)


def _mux_layout(rng: random.Random, size: int, used: set[tuple[int, int]]) -> Layout | None:
    """A multiplexer: mostly a small unsigned integer, sometimes signed, scaled,
    16 bits wide, or an IEEE float."""
    if rng.random() < 0.05 and size >= 4:
        length, is_float, signed = 32, True, True
    else:
        length, is_float, signed = rng.choice((1, 2, 3, 4, 8, 8, 8, 12, 16)), False, rng.random() < 0.15
    big = rng.random() < 0.4
    for _ in range(40):
        start = rng.randrange(0, 8 * size)
        if rng.random() < 0.5 or is_float:
            start = (start // 8) * 8 + (7 if big else 0)
        if _fits(start, length, big, size) and not _physical_bits(start, length, big) & used:
            break
    else:
        return None
    used |= _physical_bits(start, length, big)
    scale, offset = (1.0, 0.0) if rng.random() < 0.75 or is_float else rng.choice(
        ((2.0, 0.0), (0.5, 0.0), (1.0, 3.0), (3.0, -1.0)))
    return Layout(start, length, big, signed, is_float, scale, offset, None, False)


def _mux_values(rng: random.Random, sig: Layout, count: int) -> dict[int, int]:
    """Multiplexer value -> raw bits holding it, for up to ``count`` random values."""
    out: dict[int, int] = {}
    for _ in range(count * 4):
        if len(out) >= count:
            break
        if sig.is_float:
            raw = int.from_bytes(struct.pack("<f", float(rng.randrange(0, 40))), "little")
        else:
            raw = rng.randrange(0, 1 << sig.length)
        out.setdefault(_key(sig, raw), raw)
    return out


def _mux_signal(name: str, sig: Layout, choices: dict[int, str] | None = None,
                **parent: object) -> candb.Signal:
    return candb.Signal(
        name, sig.start, sig.length, byte_order="big_endian" if sig.big_endian else "little_endian",
        is_signed=sig.signed, is_multiplexer=True,
        conversion=BaseConversion.factory(scale=sig.scale, offset=sig.offset, choices=choices,
                                          is_float=sig.is_float), **parent)  # type: ignore[arg-type]


def _cells(sig: Layout) -> set[tuple[int, int]]:
    return _physical_bits(sig.start, sig.length, sig.big_endian)


@st.composite
def mux_messages(draw: st.DrawFn) -> MuxCase:
    size = draw(st.sampled_from(LENGTHS))
    rng = random.Random(draw(st.integers(0, 2**32)))
    root_used: set[tuple[int, int]] = set()
    mux = _mux_layout(rng, size, root_used)
    assume(mux is not None)
    assert mux is not None
    values = _mux_values(rng, mux, rng.randint(1, 5))
    signals: list[candb.Signal] = []
    every = []
    for i in range(rng.randint(0, 3)):  # in every frame
        sig = _random_layout(rng, size, root_used)
        if sig is not None:
            every.append(f"all{i}")
            signals.append(_signal(f"all{i}", sig))
    # each value's own signals, placed beside the frame-wide ones (they overlap each other's)
    used_by: dict[int, set[tuple[int, int]]] = {}
    names_of: dict[int, list[str]] = {}
    for key in values:
        used, names = set(root_used), []
        for j in range(rng.randint(0, 4)):
            sig = _random_layout(rng, size, used)
            if sig is not None:
                name = f"b{key}_{j}".replace("-", "n")
                names.append(name)
                signals.append(_signal(name, sig, multiplexer_ids=[key], multiplexer_signal="M"))
        used_by[key], names_of[key] = used, names
    keys = list(values)
    if len(keys) >= 2 and rng.random() < 0.3:  # one signal in two frames
        k1, k2 = keys[:2]
        used = used_by[k1] | used_by[k2]
        sig = _random_layout(rng, size, used)
        if sig is not None:
            signals.append(_signal("shared", sig, multiplexer_ids=[k1, k2], multiplexer_signal="M"))
            for k in (k1, k2):
                used_by[k] |= used
                names_of[k].append("shared")
    # M's frames: (multiplexer bits on the way, signal names)
    frames: dict[int, list[tuple[tuple[tuple[Layout, int], ...], list[str]]]] = {
        k: [(((mux, values[k]),), ["M", *every, *names_of[k]])] for k in keys}
    if rng.random() < 0.3:  # a nested multiplexer in the first value's frame
        k0 = keys[0]
        inner = _mux_layout(rng, size, used_by[k0])
        if inner is not None and not inner.is_float:
            inner_values = _mux_values(rng, inner, rng.randint(1, 3))
            signals.append(_mux_signal("N", inner, multiplexer_ids=[k0], multiplexer_signal="M"))
            nested = []
            for ik, iraw in inner_values.items():
                used, names = set(used_by[k0]), []
                for j in range(rng.randint(1, 3)):
                    sig = _random_layout(rng, size, used)
                    if sig is not None:
                        name = f"n{ik}_{j}".replace("-", "n")
                        names.append(name)
                        signals.append(_signal(name, sig, multiplexer_ids=[ik], multiplexer_signal="N"))
                if names:  # a value with no signal is no multiplexer value (nor in cantools)
                    nested.append((((mux, values[k0]), (inner, iraw)), ["M", *every, *names_of[k0], "N",
                                                                       *names]))
                used_by[k0] |= used
            if nested:
                frames[k0] = nested
            else:
                signals.pop()  # N selects nothing: drop it
    # a value with no signal of its own is a multiplexer value only if the value table names it
    named = rng.random() < 0.2 and not mux.is_float
    choices = {k: f"V{k}".replace("-", "n") for k in values} if named else None
    defined = {k for k in keys if named or len(frames[k][0][1]) > 1 + len(every)}
    if named:
        assert choices is not None
        for extra in range(1 << min(mux.length, 8)):
            if _key(mux, extra) not in values and _key(mux, extra) == extra:
                choices[extra] = "NAMED_ONLY"
                defined.add(extra)
                frames[extra] = [(((mux, extra),), ["M", *every])]
                break
    assume(defined)  # else M multiplexes nothing: not a multiplexed message
    signals.insert(0, _mux_signal("M", mux, choices))
    paths = [frame for k in sorted(defined) for frame in frames[k]]
    if rng.random() < 0.15:  # a second multiplexer beside M: its frames combine with each of M's
        taken = set(root_used).union(*used_by.values())
        second = _mux_layout(rng, size, taken)
        if second is not None and not second.is_float:
            x_frames = []
            for xk, xraw in _mux_values(rng, second, rng.randint(1, 2)).items():
                sig = _random_layout(rng, size, taken)
                if sig is not None:
                    name = f"x{xk}".replace("-", "n")
                    signals.append(_signal(name, sig, multiplexer_ids=[xk], multiplexer_signal="X"))
                    x_frames.append(((second, xraw), [name]))
            if x_frames:
                signals.append(_mux_signal("X", second))
                paths = [((*bits, x_bits), [*names, "X", *x_names])
                         for bits, names in paths for x_bits, x_names in x_frames]
    unselected = tuple((mux, raw) for raw in (range(1 << mux.length) if not mux.is_float and mux.length <= 8
                                               else ()) if _key(mux, raw) not in defined)[:3]
    message = candb.Message(frame_id=0x321, name="Muxed", length=size, signals=signals,
                            is_fd=size > 8, strict=True)
    return MuxCase(message, size, tuple(Frame(tuple(b), tuple(n)) for b, n in paths), unselected)


def _framed(case: MuxCase, path: Frame, payload: bytes) -> bytes:
    data = bytearray(payload)
    for layout, raw in path.bits:
        _put(data, layout, raw)
    return bytes(data)


MUX_SETTINGS = settings(max_examples=250, deadline=None,
                        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def _assert_same_decode(ours: dict[str, float], theirs: dict[str, object]) -> None:
    assert set(ours) == set(theirs), (sorted(ours), sorted(theirs))
    for name, value in theirs.items():
        assert _same(ours[name], value), (name, ours[name], value)


@MUX_SETTINGS
@given(case=mux_messages(), data=st.data())
def test_multiplexed_decode_is_cantools_decode(case: MuxCase, data: st.DataObject) -> None:
    codec = MessageCodec(case.message, {})
    assert case.message.is_multiplexed()
    assert codec.is_multiplexed and codec.fallback_reason is None
    for path in case.paths:
        payload = _framed(case, path, data.draw(st.binary(min_size=case.size, max_size=case.size)))
        theirs = case.message.decode(payload, decode_choices=False)
        assert set(theirs) == set(path.signals)  # the test's own picture of the frame is right
        _assert_same_decode(codec.decode(payload), theirs)
        _assert_same_decode(codec.decode(bytearray(payload)), theirs)
        _assert_same_decode(codec._decode_generic(payload), theirs)  # the signal-by-signal path
        for name in case.message.signals:
            value = codec.extractor(name.name)(payload)
            expected = theirs.get(name.name)
            assert (value is None and expected is None) or _same(value, expected), name.name
        cut = data.draw(st.integers(0, case.size))
        theirs_short = case.message.decode(payload[:cut], decode_choices=False, allow_truncated=True)
        _assert_same_decode(codec.decode(payload[:cut]), theirs_short)


@MUX_SETTINGS
@given(case=mux_messages(), data=st.data())
def test_a_multiplexer_value_that_selects_nothing_is_a_frame_error(case: MuxCase,
                                                                   data: st.DataObject) -> None:
    from cantools.database.errors import DecodeError

    from canplug.errors import FrameError

    assume(case.unselected)
    codec = MessageCodec(case.message, {})
    for layout, raw in case.unselected:
        payload = bytearray(data.draw(st.binary(min_size=case.size, max_size=case.size)))
        _put(payload, layout, raw)
        with pytest.raises(DecodeError):
            case.message.decode(bytes(payload), decode_choices=False)
        with pytest.raises(FrameError, match="Muxed: expected multiplexer [MX] to be one of"):
            codec.decode(payload)
        short = bytes(payload[:-1])  # as cantools: an error while the multiplexer is inside
        try:
            case.message.decode(short, decode_choices=False, allow_truncated=True)
        except DecodeError:
            with pytest.raises(FrameError, match="Muxed: expected multiplexer [MX] to be one of"):
                codec.decode(short)
        else:
            assert "M" not in codec.decode(short)


def _path_values(case: MuxCase, path: Frame, rng: random.Random) -> dict[str, float]:
    """Random in-range values of a frame's signals, its multiplexers at the
    values that select it."""
    values = {}
    muxes = {id(layout): raw for layout, raw in path.bits}
    for name in path.signals:
        sig = case.message.get_signal_by_name(name)
        if sig.is_multiplexer:
            layout = next(layout for layout, _ in path.bits
                          if (layout.start, layout.length) == (sig.start, sig.length))
            raw = muxes[id(layout)]
            if layout.is_float:
                values[name] = struct.unpack("<f", raw.to_bytes(4, "little"))[0]
            else:
                signed = raw - (1 << sig.length) if sig.is_signed and raw >> (sig.length - 1) else raw
                values[name] = signed * sig.scale + sig.offset
        else:
            values[name] = _value(sig, rng)
    return values


@MUX_SETTINGS
@given(case=mux_messages(), seed=st.integers(0, 2**32))
def test_multiplexed_encode_is_cantools_strict_encode(case: MuxCase, seed: int) -> None:
    codec = MessageCodec(case.message, {})
    rng = random.Random(seed)
    checked = 0
    for path in case.paths:
        values = _path_values(case, path, rng)
        try:
            expected = case.message.encode(values, strict=True)
        except Exception:  # noqa: BLE001 - a value cantools itself cannot place (raw rounding at the edge)
            continue
        checked += 1
        assert codec.encode(values) == (expected, 0), (path, values)
        assert codec._encode_generic(values) == (expected, 0)  # the signal-by-signal path
        names = list(values)
        assert codec.encoder(names)(*values.values()) == (expected, 0)
        assert codec.encoder(names, keys=[f"k{n}" for n in names])(
            {f"k{n}": v for n, v in values.items()}) == (expected, 0)
        # the multiplexers fixed: the frame chosen once, the other values given
        muxes = [n for n in names if case.message.get_signal_by_name(n).is_multiplexer]
        rest = [n for n in names if n not in muxes]
        folded = codec.encoder(rest, fixed={n: values[n] for n in muxes})
        assert folded(*(values[n] for n in rest))[0] == expected
        # the values of the other frames' signals are ignored (every signal given)
        everything = {s.name: 0.0 for s in case.message.signals if codec.signals[s.name].encodable}
        everything.update(values)
        assert codec.encode(everything)[0] == expected
        assert codec._encode_generic(everything)[0] == expected
    assume(checked)


@MUX_SETTINGS
@given(case=mux_messages(), seed=st.integers(0, 2**32))
def test_a_multiplexer_value_that_selects_nothing_cannot_be_encoded(case: MuxCase, seed: int) -> None:
    from canplug.errors import EncodeError

    assume(case.unselected)
    codec = MessageCodec(case.message, {})
    layout, raw = case.unselected[0]
    sig = case.message.get_signal_by_name("M")
    value = (raw - (1 << sig.length) if sig.is_signed and raw >> (sig.length - 1) else raw) * sig.scale + sig.offset
    # a second multiplexer beside M at a value that selects a frame
    others = {n: v for n, v in _path_values(case, case.paths[0], random.Random(seed)).items()
              if n == "X"}
    match = "Muxed.M: the multiplexer is .*, which selects no frame; expected one of"
    with pytest.raises(EncodeError, match=match):
        codec.encode({"M": value, **others})
    with pytest.raises(EncodeError, match=match):
        codec._encode_generic({"M": value, **others})
    with pytest.raises(EncodeError, match=match):
        codec.encoder(["M", *others])(value, *others.values())
    with pytest.raises(EncodeError, match=match):
        codec.encoder(list(others), fixed={"M": value})


# ---------------------------------------------------------------------------
# the corpus: hand-written DBC files (tests/data/dbc_corpus/), every message
# ---------------------------------------------------------------------------

CORPUS = Path(__file__).parent / "data" / "dbc_corpus"


def _corpus() -> list[tuple[str, str]]:
    return [(path.name, message.name) for path in sorted(CORPUS.glob("*.dbc"))
            for message in load_dbc(path).messages]


def _frames_of(tree: list[Any]) -> list[tuple[dict[str, int], list[str]]]:
    """Every frame of a cantools signal tree: (multiplexer -> value, signal names)."""
    frames: list[tuple[dict[str, int], list[str]]] = [({}, [])]
    for node in tree:
        if isinstance(node, str):
            frames = [(muxes, [*names, node]) for muxes, names in frames]
            continue
        ((mux, branches),) = node.items()
        options = [({mux: value, **inner}, [mux, *names]) for value, subtree in branches.items()
                   for inner, names in _frames_of(subtree)]
        frames = [({**a, **b}, [*x, *y]) for a, x in frames for b, y in options]
    return frames


def _layout_of(sig: candb.Signal) -> Layout:
    return Layout(sig.start, sig.length, sig.byte_order == "big_endian", bool(sig.is_signed),
                  bool(sig.is_float), float(sig.scale), float(sig.offset), None, False)


def _mux_raw(sig: candb.Signal, value: int) -> int:
    """The raw bits that make a multiplexer read ``value`` (cantools: int(physical))."""
    raw = round((value - sig.offset) / sig.scale)
    assert int(raw * sig.scale + sig.offset) == value
    return raw & ((1 << sig.length) - 1)


def test_the_corpus_is_varied() -> None:
    """What the corpus is for: each kind of layout is in it."""
    messages = [load_dbc(path).get_message_by_name(name) for path, name in
                ((CORPUS / file, name) for file, name in _corpus())]
    signals = [s for m in messages for s in m.signals]
    assert any(m.is_multiplexed() for m in messages)
    assert any(s.multiplexer_signal is not None and s.is_multiplexer for s in signals)  # nested
    assert any(m.length == 64 and len(m.signals) >= 20 for m in messages)
    assert {s.length for s in signals if s.is_float} == {32, 64}
    assert any(s.is_float and s.minimum is None for s in signals)
    assert any(s.is_float and s.minimum is not None for s in signals)
    assert any(s.length == 64 and not s.is_float and s.is_signed for s in signals)
    assert any(s.length == 64 and not s.is_float and not s.is_signed for s in signals)
    assert any(s.choices for s in signals)
    assert any(s.start % 8 not in (0, 7) for s in signals)
    assert any(m.is_extended_frame for m in messages)
    assert any(len({s.byte_order for s in m.signals}) == 2 for m in messages)


@pytest.mark.parametrize(("file", "name"), _corpus())
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), seed=st.integers(0, 2**32))
def test_every_corpus_message_is_cantools(file: str, name: str, data: st.DataObject, seed: int) -> None:
    db = load_dbc(CORPUS / file)
    message = db.get_message_by_name(name)
    codec = compile_message(db, name)
    assert codec.fallback_reason is None
    assert codec.is_multiplexed == message.is_multiplexed()
    rng = random.Random(seed)
    size = message.length
    for muxes, names in _frames_of(message.signal_tree):
        payload = bytearray(data.draw(st.binary(min_size=size, max_size=size)))
        for mux, value in muxes.items():
            sig = message.get_signal_by_name(mux)
            _put(payload, _layout_of(sig), _mux_raw(sig, value))
        theirs = message.decode(bytes(payload), decode_choices=False)
        assert sorted(theirs) == sorted(names)
        _assert_same_decode(codec.decode(payload), theirs)
        cut = data.draw(st.integers(0, size))
        _assert_same_decode(codec.decode(payload[:cut]),
                            message.decode(bytes(payload[:cut]), decode_choices=False, allow_truncated=True))
        values = {n: float(muxes[n]) if n in muxes else _value(message.get_signal_by_name(n), rng)
                  for n in names}
        for mux, value in muxes.items():
            sig = message.get_signal_by_name(mux)
            values[mux] = _mux_raw(sig, value) * sig.scale + sig.offset if not sig.is_signed else value
        try:
            expected = message.encode(values, strict=True)
        except Exception:  # noqa: BLE001 - a value cantools itself cannot place (raw rounding at the edge)
            continue
        assert codec.encode(values) == (expected, 0), values
        rest = [n for n in names if n not in muxes]
        assert codec.encoder(rest, fixed={m: values[m] for m in muxes})(
            *(values[n] for n in rest)) == (expected, 0)


def test_a_multiplexed_corpus_frame_by_hand(tmp_path: Frame) -> None:
    """SimpleMux, frame 1: Mux 1 in byte 0, Counter 5 in bits 8..11, Mode 3 in
    bits 16..18, Speed -1.5 (raw -150, 21 bits) in bits 19..39."""
    from canplug.errors import EncodeError, FrameError

    codec = compile_message(load_dbc(CORPUS / "multiplexed.dbc"), "SimpleMux")
    frame = bytes.fromhex("010553fbff000000")
    values = {"Mux": 1, "Counter": 5, "Mode": 3, "Speed": -1.5}
    assert codec.encode(values) == (frame, 0)
    assert codec.decode(frame) == values
    # value 7 is named by the value table and carries no signal of its own
    assert codec.decode(bytes.fromhex("0705000000000000")) == {"Mux": 7, "Counter": 5}
    with pytest.raises(FrameError, match=r"^SimpleMux: expected multiplexer Mux to be one of 0, 1, 2, 7, "
                                         r"found 3$"):
        codec.decode(bytes.fromhex("0305000000000000"))
    with pytest.raises(EncodeError, match=r"^SimpleMux.Mux: the multiplexer is 3, which selects no "
                                          r"frame; expected one of 0, 1, 2, 7$"):
        codec.encode({"Mux": 3, "Counter": 1})
    # the values of another frame's signals are ignored; a short frame keeps what it holds
    assert codec.encode({**values, "Temp": 20.0, "Pos": 7})[0] == frame
    assert codec.decode(frame[:3]) == {"Mux": 1, "Counter": 5, "Mode": 3}
    assert codec.extractor("Speed")(frame) == -1.5 and codec.extractor("Temp")(frame) is None
    assert codec.raw_key("Counter")(frame) == 5


@settings(max_examples=100, deadline=None)
@given(data=st.data(), seed=st.integers(0, 2**32))
def test_a_message_of_too_many_frames_goes_signal_by_signal_as_cantools_decodes(data: st.DataObject, seed: int) -> None:
    """Three multiplexers of 8 values each select 512 frames: not generated
    (``fallback_reason`` says why), decoded and encoded by the generic path,
    as cantools does."""
    from canplug.errors import FrameError
    from test_check_verbose import huge_dbc

    message = cantools.database.load_string(huge_dbc(), strict=True).get_message_by_name("Huge")
    codec = MessageCodec(message, {})
    assert codec.fallback_reason is not None and "512 distinct frames" in codec.fallback_reason
    assert codec.decoder == codec._decode_generic
    a, b, c = (data.draw(st.integers(0, 15)) for _ in range(3))
    payload = bytearray(data.draw(st.binary(min_size=8, max_size=8)))
    payload[0], payload[1] = a | (b << 4), (payload[1] & 0xF0) | c
    if max(a, b, c) > 7:
        with pytest.raises(FrameError, match="Huge: expected multiplexer [ABC] to be one of 0, 1, 2"):
            codec.decode(payload)
        return
    _assert_same_decode(codec.decode(payload), message.decode(bytes(payload), decode_choices=False))
    rng = random.Random(seed)
    values = {"A": a, "B": b, "C": c, **{f"{n}{v}": rng.randrange(65536) for n, v in zip("ABC", (a, b, c))}}
    expected = message.encode(values, strict=True)
    assert codec.encode(values) == (expected, 0)
    rest = [n for n in values if len(n) == 2]
    assert codec.encoder(rest, fixed={"A": a, "B": b, "C": c})(*(values[n] for n in rest)) == (expected, 0)
    assert codec.encoder(list(values), keys=list(values))(values) == (expected, 0)
