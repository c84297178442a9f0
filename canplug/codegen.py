"""Generated per-message codecs: each DBC message's decode and encode written
out as Python source once, when the message is compiled, with its layout
folded in (shifts, masks, sign extension, scale, offset, limits as
constants), then compiled with ``exec``.

A frame is laid out once (:func:`_plan`): the fields on byte boundaries
that ``struct`` reads whole (8, 16, 32, 64 bits, integers or IEEE floats, in
the frame's main byte order, every byte field in either) are one
``unpack_from`` / ``pack``; every other field is read from the few bytes that
hold it (a byte index, or an ``int.from_bytes`` of a slice shared by the
fields that overlap there), so no shift ever runs on a 512-bit integer. A
narrow integer field (up to 12 bits) decodes by indexing a table of its
every value, computed by the very expression it replaces. A decode builds
the result dict in one literal. An encode takes its values positionally
(or from a mapping, by the keys it was made for) and checks each against
its limits with one chained comparison on the common path. The output is
bit-exact with cantools and with the generic shift-and-mask code of
:mod:`canplug.codec` (``tests/test_codegen.py`` checks both on random
payloads and values of random layouts and of a corpus of DBCs).

Integer signals with integer scale and offset whose values a float cannot
always hold (wider than 53 bits) decode to exact ints, as cantools does;
every other signal decodes to a float.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from canplug.errors import EncodeError
from canplug.signal_codec import SignalCodec, exact_int, exact_raw

__all__ = ["Decoder", "Encoder", "MuxNode", "exact_int", "frame_count", "make_decoder", "make_encoder",
           "make_extractor", "make_mux_decoder", "make_mux_encoder", "make_raw_key", "mux_key"]

Decoder = Callable[[bytes | bytearray], dict[str, float]]
"""``decode(data) -> {signal: value}`` for a full-length frame."""
Encoder = Callable[..., tuple[bytes, int]]
"""``encode(v0, v1, ...)`` (or ``encode(values)``) -> ``(payload, clamped)``."""


def _namespace() -> dict[str, Any]:
    return {"from_bytes": int.from_bytes, "unpack_from": struct.unpack_from, "unpack": struct.unpack,
            "pack": struct.pack, "INF": math.inf, "NINF": -math.inf, "exact_raw": exact_raw,
            "fround": float.__round__}


def _compile(source: str, name: str, extra: Mapping[str, Any] | None = None) -> Any:
    namespace = _namespace()
    if extra:
        namespace.update(extra)
    exec(compile(source, f"<canplug codec {name}>", "exec"), namespace)  # noqa: S102 - our own source
    return namespace["generated"]


def _is_identity(sig: SignalCodec) -> bool:
    return sig.scale == 1.0 and sig.offset == 0.0


def _byte_offset(sig: SignalCodec, length: int) -> int | None:
    """Where a float signal starts, if it starts on a byte boundary."""
    if not sig.big_endian:
        return sig.shift // 8 if sig.shift % 8 == 0 else None
    start = 8 * length - sig.shift - sig.length  # its MSB, counted from the first byte's MSB
    return start // 8 if start % 8 == 0 else None


_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


def _rounded(v: str, sig: SignalCodec) -> str:
    """The raw integer of physical value ``v`` (an expression): rounded to
    nearest, ties to even; exact for a wide field of integer scale and offset
    (an integer quotient stays an integer), as cantools does. A quotient is
    a float, so ``float.__round__`` rounds it without ``round``'s lookup."""
    if _is_identity(sig):
        return f"round({v})"
    if exact_int(sig):
        return f"exact_raw({v}, {int(sig.offset)}, {int(sig.scale)})"
    if sig.offset == 0.0:  # v - 0.0 is v, a negative zero included
        return f"fround({v} / {sig.scale!r})"
    if sig.scale == 1.0:  # x / 1.0 is x
        return f"fround({v} - {sig.offset!r})"
    return f"fround(({v} - {sig.offset!r}) / {sig.scale!r})"


def _float_number(v: str, sig: SignalCodec) -> str:
    """What an IEEE float field holds for physical value ``v``."""
    if _is_identity(sig):
        return v
    if sig.offset == 0.0:
        return f"{v} / {sig.scale!r}"
    return f"({v} - {sig.offset!r}) / {sig.scale!r}"


def _scaled(raw: str, sig: SignalCodec) -> str:
    """The physical value of a raw field expression (a Python int, signed,
    or the float an IEEE field holds); :func:`_physical` computes the same."""
    if exact_int(sig):
        return f"({raw} * {int(sig.scale)} + {int(sig.offset)})"
    if sig.is_float:
        return raw if _is_identity(sig) else f"({raw} * {sig.scale!r} + {sig.offset!r})"
    if _is_identity(sig):
        return f"({raw} * 1.0)"
    if sig.offset == 0.0 and math.copysign(1.0, sig.offset) > 0 and sig.scale > 0:
        return f"({raw} * {sig.scale!r})"  # + 0.0 changes nothing: the product is no -0.0
    return f"({raw} * {sig.scale!r} + {sig.offset!r})"


def _physical(raw: int, sig: SignalCodec) -> float:
    """What :func:`_scaled`'s expression gives for an integer field's signed raw value."""
    if exact_int(sig):
        return raw * int(sig.scale) + int(sig.offset)
    if _is_identity(sig):
        return raw * 1.0
    if sig.offset == 0.0 and math.copysign(1.0, sig.offset) > 0 and sig.scale > 0:
        return raw * sig.scale
    return raw * sig.scale + sig.offset


_TABLE_BITS = 12  # an integer field this narrow decodes by indexing a table of its values


@functools.lru_cache(maxsize=256)
def _table(length: int, signed: bool, scale: str, offset: str) -> tuple[float, ...]:
    """Every value of a field (indexed by its raw bits; a signed field's
    negative raw value indexes it too), shared by the fields alike."""

    sig = SignalCodec("table", False, 0, length, signed, float.fromhex(scale), float.fromhex(offset),
                      0.0, 0.0, 0)
    half = 1 << (length - 1)
    raws = [bits - (bits & half) * 2 for bits in range(1 << length)] if signed \
        else range(1 << length)
    # _physical's cases decided once for the table, not per value (a 12-bit
    # field has 4,096: start-up time); a tabled field is never an exact int
    factor, shift = sig.scale, sig.offset
    if _is_identity(sig):
        return tuple([raw * 1.0 for raw in raws])
    if shift == 0.0 and math.copysign(1.0, shift) > 0 and factor > 0:
        return tuple([raw * factor for raw in raws])
    return tuple([raw * factor + shift for raw in raws])


def _tabled(sig: SignalCodec) -> bool:
    return not sig.is_float and sig.length <= _TABLE_BITS and not exact_int(sig)


def _value_expr(bits: str, sig: SignalCodec, names: dict[str, Any], *, signed: bool = False) -> str:
    """The physical value of field bits ``bits`` (unsigned, or ``signed``
    already as ``struct`` reads a signed code), by table for a narrow integer
    field (its table added to ``names``)."""
    if sig.is_float:
        if not signed:  # the bit pattern of an IEEE field, not its number
            bits = f"unpack({sig.float_format!r}, {bits}.to_bytes({sig.length // 8}, 'little'))[0]"
        return _scaled(bits, sig)
    if _tabled(sig):
        name = f"T{len(names)}"
        names[name] = _table(sig.length, sig.signed, sig.scale.hex(), sig.offset.hex())
        return f"{name}[{bits}]"
    if sig.signed and not signed:
        bits = f"(({bits} ^ {sig.sign_bit:#x}) - {sig.sign_bit:#x})"
    return _scaled(bits, sig)


def _span(sig: SignalCodec, length: int) -> tuple[int, int]:
    """The first and last byte holding a signal's bits."""
    if sig.big_endian:
        return length - 1 - (sig.shift + sig.length - 1) // 8, length - 1 - sig.shift // 8
    return sig.shift // 8, (sig.shift + sig.length - 1) // 8


@dataclass
class _Region:
    """Bytes ``first..last`` read as one integer in one byte order, and the
    signals lying there."""

    big: bool
    first: int
    last: int
    sigs: list[SignalCodec] = field(default_factory=list)

    @property
    def size(self) -> int:
        return self.last - self.first + 1

    def offset(self, sig: SignalCodec, length: int) -> int:
        """Where ``sig``'s least significant bit lies in the region's integer."""
        return sig.shift - 8 * (length - 1 - self.last) if self.big else sig.shift - 8 * self.first

    def read(self, length: int) -> str:
        if self.size == 1:
            return f"data[{self.first}]"
        order = "big" if self.big else "little"
        if self.size == length:
            return f"from_bytes(data, {order!r})"
        return f"from_bytes(data[{self.first}:{self.last + 1}], {order!r})"

    def bits(self, word: str, sig: SignalCodec, length: int) -> str:
        """An expression of the region's integer ``word`` giving ``sig``'s bits."""
        low = self.offset(sig, length)
        expr = f"({word} >> {low})" if low else word
        return expr if low + sig.length == 8 * self.size else f"({expr} & {sig.mask:#x})"


@dataclass
class _Plan:
    """A frame's layout: ``struct`` reads the ``direct`` fields (byte offset,
    signal) in byte order ``order``; each region holds the others."""

    order: str
    direct: list[tuple[int, SignalCodec]]
    regions: list[_Region]


def _direct_code(sig: SignalCodec, length: int) -> str | None:
    """The ``struct`` code of a field on a byte boundary, 8..64 bits whole."""
    if _byte_offset(sig, length) is None:
        return None
    if sig.is_float:
        return sig.float_format[1]
    return _STRUCT_CODES.get((sig.length, sig.signed))


def _plan(length: int, sigs: Sequence[SignalCodec], *, decode: bool) -> _Plan | None:
    """Lay out a frame's signals. The main byte order is the one most
    direct fields have (a byte field goes in either). Other signals group
    into regions: signals of one byte order whose bytes overlap share one.
    An encode needs regions that share no byte (an Intel and a Motorola
    signal in one byte cannot): ``None`` then. A decode of a classic frame
    may rather read every integer field from one word per byte order (see
    :func:`_decode_cost`)."""
    eligible = [s for s in sigs if _direct_code(s, length) is not None]
    big = sum(s.big_endian for s in eligible if s.length != 8) > sum(
        not s.big_endian for s in eligible if s.length != 8)
    direct: list[tuple[int, SignalCodec]] = []
    rest: list[SignalCodec] = []
    for sig in sigs:
        offset = _byte_offset(sig, length)
        if offset is not None and _direct_code(sig, length) is not None and (
                sig.length == 8 or sig.big_endian == big):
            direct.append((offset, sig))
        else:
            rest.append(sig)
    direct.sort(key=lambda item: item[0])
    regions: list[_Region] = []
    for sig in sorted(rest, key=lambda s: (s.big_endian, _span(s, length))):
        first, last = _span(sig, length)
        if regions and regions[-1].big == sig.big_endian and first <= regions[-1].last:
            regions[-1].last = max(regions[-1].last, last)
        else:
            regions.append(_Region(sig.big_endian, first, last))
        regions[-1].sigs.append(sig)
    plan = _Plan(">" if big else "<", direct, regions)
    if decode and length <= 8:  # or one word per byte order, the floats read whole
        floats = [(offset, sig) for offset, sig in direct if sig.is_float]
        words = [_Region(order, 0, length - 1, [s for s in sigs if s.big_endian == order and all(
            s is not f for _, f in floats)]) for order in (False, True)]
        other = _Plan(plan.order, floats, [w for w in words if w.sigs])
        if _decode_cost(other, length) < _decode_cost(plan, length):
            return other
    if not decode:
        taken: set[int] = set()
        for region in regions:
            held = set(range(region.first, region.last + 1))
            if held & taken:
                return None
            taken |= held
    return plan


def _unpacked_regions(plan: _Plan, length: int) -> list[_Region]:
    """The regions a decode reads in its ``unpack_from`` call (there is one
    for direct fields, or several regions of more than a byte), not alone."""
    parts: list[_Region] = []
    end = -1
    for region in sorted((r for r in plan.regions if r.size != length), key=lambda r: r.first):
        if region.first > end:  # struct reads each byte once: an Intel and a Motorola region
            parts.append(region)  # sharing a byte cannot both be pieces
            end = region.last
    return parts if plan.direct or sum(r.size > 1 for r in parts) >= 2 else []


def _pieces(region: _Region, plan: _Plan) -> list[tuple[int, int, str]]:
    """How ``struct`` reads or writes a region: (byte offset, size, code)
    pieces, integers where they can be (a byte; bytes in the main byte order
    as 8, 4, 2 and 1-byte codes; the two bytes of a region in the other
    order), else the region's bytes as one string."""
    if region.size == 1:
        return [(region.first, 1, "B")]
    if region.big == (plan.order == ">"):
        out = []
        at = region.first
        while at <= region.last:
            size = next(n for n in (8, 4, 2, 1) if at + n <= region.last + 1)
            out.append((at, size, {8: "Q", 4: "I", 2: "H", 1: "B"}[size]))
            at += size
        return out
    if region.size == 2:
        return [(region.first, 1, "B"), (region.first + 1, 1, "B")]
    return [(region.first, region.size, f"{region.size}s")]


def _joined(region: _Region, pieces: Sequence[tuple[int, int, str]], names: Sequence[str]) -> str:
    """The region's integer from its pieces (named ``names``)."""
    if pieces[0][2].endswith("s"):
        return f"from_bytes({names[0]}, {'big' if region.big else 'little'!r})"
    terms = []
    for (offset, size, _), name in zip(pieces, names, strict=True):
        low = 8 * (region.last + 1 - offset - size) if region.big else 8 * (offset - region.first)
        terms.append(f"({name} << {low})" if low else name)
    return " | ".join(terms)


def _split(region: _Region, pieces: Sequence[tuple[int, int, str]], word: str) -> list[str]:
    """The pieces' values from the region's integer ``word`` (an encode)."""
    if pieces[0][2].endswith("s"):
        return [f"{word}.to_bytes({region.size}, {'big' if region.big else 'little'!r})"]
    out = []
    for offset, size, _ in pieces:
        low = 8 * (region.last + 1 - offset - size) if region.big else 8 * (offset - region.first)
        expr = f"({word} >> {low})" if low else word
        top = low + 8 * size == 8 * region.size
        out.append(expr if top else f"({expr} & {(1 << 8 * size) - 1:#x})")
    return out


def _decode_cost(plan: _Plan, length: int) -> float:
    """A decode's cost, roughly in ns on CPython 3.11: a ``struct`` call and
    its fields, the reads of bytes (``from_bytes`` of a slice costs more than
    of the frame, a byte index least), a shift and a mask per field read from
    a region."""
    unpacked = _unpacked_regions(plan, length)
    pieces = [_pieces(r, plan) for r in unpacked]
    count = len(plan.direct) + sum(map(len, pieces))
    cost = 80.0 + 10 * count if count else 0.0
    cost += sum(50 if p[0][2].endswith("s") else 15 * (len(p) - 1) for p in pieces)
    cost += sum(60 if r.size == length else 20 if r.size == 1 else 90
                for r in plan.regions if r not in unpacked)
    return cost + 40 * sum(len(r.sigs) for r in plan.regions)


def _format(order: str, pieces: Sequence[tuple[int, int, str]], start: int, end: int) -> str:
    """A ``struct`` format of ``pieces`` (byte offset, size, code) from byte
    ``start`` to ``end``, the gaps padding."""
    fmt, at = order, start
    for offset, size, code in pieces:
        if offset > at:
            fmt += f"{offset - at}x" if offset - at > 1 else "x"
        fmt += code
        at = offset + size
    if end > at:
        fmt += f"{end - at}x" if end - at > 1 else "x"
    return fmt


_COPY_SIGNALS = 16  # from this many signals, copying a dict beats building one (CPython 3.11)


def _decode_lines(length: int, signals: Sequence[SignalCodec]) -> tuple[list[str], dict[str, Any]]:
    """The body of a decode of the full-length frame ``data``: its reads,
    then one dict literal of the signals' values (or, for many, a copy of a
    dict of their names filled in); and the names it uses (tables)."""
    plan = _plan(length, signals, decode=True)
    assert plan is not None
    names: dict[str, Any] = {}
    lines: list[str] = []
    value: dict[str, str] = {}
    unpacked = _unpacked_regions(plan, length)
    word = {id(region): f"r{k}" for k, region in enumerate(plan.regions)}
    pieces: list[tuple[int, int, str, str]] = []  # byte offset, size, struct code, target
    for i, (offset, sig) in enumerate(plan.direct):
        pieces.append((offset, sig.length // 8, str(_direct_code(sig, length)), f"f{i}"))
        value[sig.name] = _value_expr(f"f{i}", sig, names, signed=True)
    after: list[str] = []
    for region in unpacked:
        parts = _pieces(region, plan)
        if len(parts) == 1 and not parts[0][2].endswith("s"):
            pieces.append((*parts[0], word[id(region)]))
            continue
        targets = [f"p{word[id(region)][1:]}_{j}" for j in range(len(parts))]
        pieces += [(*part, target) for part, target in zip(parts, targets, strict=True)]
        after.append(f"    {word[id(region)]} = {_joined(region, parts, targets)}")
    if pieces:
        pieces.sort(key=lambda piece: piece[0])
        start = pieces[0][0]
        fmt = _format(plan.order, [p[:3] for p in pieces], start, pieces[-1][0] + pieces[-1][1])
        lines.append(f"    {', '.join(p[3] for p in pieces)}, = unpack_from({fmt!r}, data"
                     + (f", {start})" if start else ")"))
    lines += after
    for region in plan.regions:
        if region not in unpacked:
            lines.append(f"    {word[id(region)]} = {region.read(length)}")
        for sig in region.sigs:
            value[sig.name] = _value_expr(region.bits(word[id(region)], sig, length), sig, names)
    if len(signals) >= _COPY_SIGNALS:  # a copy of a dict of these keys, its values replaced
        names["new"] = dict.fromkeys(s.name for s in signals).copy
        lines.append("    d = new()")
        lines += [f"    d[{s.name!r}] = {value[s.name]}" for s in signals]
        lines.append("    return d")
        return lines, names
    items = ", ".join(f"{s.name!r}: {value[s.name]}" for s in signals)
    lines.append(f"    return {{{items}}}")
    return lines, names


def make_decoder(name: str, length: int, signals: Sequence[SignalCodec],
                 fallback: Decoder) -> Decoder:
    """The decoder of a message of ``length`` bytes: full-length frames by
    generated code, any other length by ``fallback`` (short frames omit
    trailing signals; a longer one is the fallback's to refuse)."""
    body, names = _decode_lines(length, signals)
    lines = ["def generated(data):", f"    if len(data) != {length}:", "        return fallback(data)",
             *body]
    decoder: Decoder = _compile("\n".join(lines) + "\n", name, {"fallback": fallback, **names})
    return decoder


@dataclass(frozen=True, slots=True)
class MuxNode:
    """One node of a multiplexed message's signal tree, as cantools builds it:
    the node's own signals (message order, its multiplexers among them) and,
    per multiplexer signal of the node, the child node of each multiplexer
    value. A message that is not multiplexed is one node with no ``muxes``."""

    signals: tuple[str, ...]
    muxes: tuple[tuple[str, Mapping[int, MuxNode]], ...] = ()


def frame_count(node: MuxNode) -> int:
    """How many distinct frames (sets of signals) ``node`` can select: the
    product, over its multiplexers, of the frames of their values."""
    count = 1
    for _, branches in node.muxes:
        count *= sum(frame_count(child) for child in branches.values())
    return count


def mux_key(sig: SignalCodec, bits: int) -> int | None:
    """The multiplexer value a multiplexer's raw bits select, as cantools
    reads it: its physical value made an int (``None`` for a NaN or an
    infinity)."""
    try:
        return int(sig.from_raw(bits))
    except (ValueError, OverflowError):
        return None


def mux_value_fits(sig: SignalCodec, value: float) -> bool:
    """Whether multiplexer value ``value`` is one its bit field holds exactly:
    within its range and on its grid (a raw integer times the scale plus the
    offset, to |scale| x 1e-6 as cantools' range check allows). Any other
    value would select a frame by rounding, which is not what was asked: a
    multiplexed encode refuses it."""
    raw, clamped = sig.to_raw(value)
    return not clamped and abs(sig.from_raw(raw & sig.mask) - value) <= abs(sig.scale) * 1e-6


_MUX_TABLE_BITS = 12  # a multiplexer this narrow has every raw value's key tabled


def _mux_table(sig: SignalCodec, keys: Collection[int]) -> dict[int, int] | None:
    """Raw bits -> multiplexer value, for every raw value that selects one of
    ``keys``; ``None`` when the bits must be turned into a value at run time
    (a wide multiplexer with a scale, or an IEEE float one)."""
    if sig.is_float:
        return None
    if sig.length <= _MUX_TABLE_BITS:
        table: dict[int, int] = {}
        for bits in range(1 << sig.length):
            key = mux_key(sig, bits)
            if key is not None and key in keys:
                table[bits] = key
        return table
    if _is_identity(sig):  # the signed raw value is the key
        return {key & sig.mask: key for key in keys if sig.raw_low <= key <= sig.raw_high}
    return None


def _mux_lookup(sig: SignalCodec, subs: Mapping[int, Any], bits: str) -> tuple[Mapping[int, Any], str]:
    """Where the code of each multiplexer value (``subs``) is found from the
    multiplexer's raw bits (the expression ``bits``): the table of every raw
    value of a narrow multiplexer, or the multiplexer value read as cantools
    reads it; and the lookup expression, ``None`` when nothing is selected."""
    table = _mux_table(sig, subs.keys())
    if table is not None:
        return {raw: subs[key] for raw, key in table.items()}, f"targets.get({bits})"
    return subs, f"targets.get(key_of(sig, {bits}))"


def _bits_expr(sig: SignalCodec, length: int) -> str:
    """An expression of ``data`` (a full-length frame) giving an integer
    field's raw bits, read from the fewest bytes that hold them (one byte
    index for a byte-aligned byte)."""
    if sig.big_endian:
        first, last = length - 1 - (sig.shift + sig.length - 1) // 8, length - 1 - sig.shift // 8
    else:
        first, last = sig.shift // 8, (sig.shift + sig.length - 1) // 8
    low = sig.shift % 8
    if first == last:
        expr = f"data[{first}]"
    else:
        expr = f"from_bytes(data[{first}:{last + 1}], {'big' if sig.big_endian else 'little'!r})"
    if low:
        expr = f"({expr} >> {low})"
    if low + sig.length < 8 * (last - first + 1):
        expr = f"({expr} & {sig.mask:#x})"
    return expr


def make_mux_decoder(name: str, length: int, signals: Mapping[str, SignalCodec], root: MuxNode,
                     fallback: Decoder) -> Decoder:
    """The decoder of a multiplexed message: a full-length frame's
    multiplexer read first, its value picking (one dict lookup) the decoder
    generated for the frame it selects, nested multiplexers in turn; what
    cantools' ``decode(decode_choices=False)`` gives. A frame of another
    length, or one whose multiplexer value selects nothing, goes to
    ``fallback`` (which refuses the latter)."""

    def build(acc: tuple[str, ...], queue: tuple[tuple[str, Mapping[int, MuxNode]], ...],
              top: bool) -> Decoder:
        lines = ["def generated(data):"]
        if top:
            lines += [f"    if len(data) != {length}:", "        return fallback(data)"]
        if not queue:
            body, names = _decode_lines(length, [signals[n] for n in acc])
            decoder: Decoder = _compile("\n".join(lines + body) + "\n", name,
                                        {"fallback": fallback, **names})
            return decoder
        mux, branches = queue[0]
        sig = signals[mux]
        subs = {key: build(acc + child.signals, child.muxes + queue[1:], False)
                for key, child in branches.items()}
        targets, lookup = _mux_lookup(sig, subs, _bits_expr(sig, length))
        lines.append(f"    f = {lookup}")
        lines += ["    if f is None:", "        return fallback(data)", "    return f(data)"]
        dispatch: Decoder = _compile("\n".join(lines) + "\n", name, {
            "fallback": fallback, "targets": targets, "key_of": mux_key, "sig": sig})
        return dispatch

    return build(root.signals, root.muxes, True)


def _raw_of(sig: SignalCodec, value: float) -> int:
    """The bit field of an in-range physical value (masked), as the generic codec gives it."""
    raw, _ = sig.to_raw(value)
    return raw & sig.mask


def _number_of(sig: SignalCodec, value: float) -> int | float:
    """What ``struct`` packs for a physical value, limited as
    :meth:`SignalCodec.to_raw` limits it: the rounded raw integer (signed as
    it is), or the float the IEEE field holds."""
    raw, _ = sig.to_raw(value)
    if sig.is_float:
        number: float = struct.unpack(sig.float_format, raw.to_bytes(sig.length // 8, "little"))[0]
        return number
    return raw


def _raw_fits(sig: SignalCodec) -> bool:
    """Whether every value within [minimum, maximum] rounds into the bit field."""
    if sig.is_float:
        return True
    low = round((sig.minimum - sig.offset) / sig.scale)
    high = round((sig.maximum - sig.offset) / sig.scale)
    return min(low, high) >= sig.raw_low and max(low, high) <= sig.raw_high


def _field_lines(r: str, sig: SignalCodec) -> list[str]:
    """Lines limiting integer raw value ``r`` (of an in-range value) to what
    the bit field holds, counting in ``clamped``: none when every in-range
    value fits (:func:`_raw_fits`)."""
    if _raw_fits(sig):
        return []
    return [f"        if {r} < {sig.raw_low}:", f"            {r} = {int(sig.raw_low)}",
            "            clamped += 1", f"        elif {r} > {sig.raw_high}:",
            f"            {r} = {int(sig.raw_high)}", "            clamped += 1"]


def _raw_lines(i: int, signal: str, sig: SignalCodec) -> list[str]:
    """Lines turning value ``v<i>`` into its bit field ``r<i>`` (masked),
    counting in ``clamped`` a value limited to the signal's range or to what
    its bit field holds; a NaN or an infinity raises ``bad``."""
    v, r = f"v{i}", f"r{i}"
    low, high = sig.minimum, sig.maximum
    lines = [f"    if {low!r} <= {v} <= {high!r}:"]
    if sig.is_float:
        lines.append(f"        {r} = from_bytes(pack({sig.float_format!r}, {_float_number(v, sig)}), "
                     "'little')")
    else:
        lines.append(f"        {r} = {_rounded(v, sig)}")
        lines += _field_lines(r, sig)
        if sig.signed:
            lines.append(f"        {r} &= {sig.mask:#x}")
    lines.append("    else:")
    lines.append(f"        if {v} != {v} or {v} == INF or {v} == NINF:")
    lines.append(f"            raise bad({signal!r}, {v})")
    clamp = [f"{r} = {_raw_of(sig, low)} if {v} < {low!r} else {_raw_of(sig, high)}", "clamped += 1"]
    lines += _beyond_lines(v, r, sig, clamp, mask=sig.signed)
    return lines


def _beyond_lines(v: str, r: str, sig: SignalCodec, clamp: Sequence[str], *, mask: bool) -> list[str]:
    """The lines of a value beyond the limits (``clamp``, at two levels of
    indent), unless its raw value is one of the value table's beyond them
    (:attr:`SignalCodec.choices_beyond`), which is sent as it is."""
    if not sig.choices_beyond:
        return [f"        {line}" for line in clamp]
    table = "{" + ", ".join(map(str, sorted(sig.choices_beyond))) + "}"
    lines = [f"        {r} = {_rounded(v, sig)}", f"        if {r} not in {table}:"]
    lines += [f"            {line}" for line in clamp]
    if mask:
        lines += ["        else:", f"            {r} &= {sig.mask:#x}"]
    return lines


def _bad(name: str) -> Callable[[str, float], EncodeError]:
    def bad(signal: str, value: float) -> EncodeError:
        return EncodeError(f"{name}.{signal}: expected a finite number, got {value}")
    return bad


def make_encoder(name: str, length: int, signals: Mapping[str, SignalCodec], names: Sequence[str],
                 fixed: Mapping[str, float] | None = None,
                 keys: Sequence[str] | None = None, frame: Collection[str] | None = None,
                 exact: bool = False) -> Encoder:
    """An encoder of the signals ``names`` (in that order) of a message of
    ``length`` bytes, the ``fixed`` signals set to constant values and every
    other signal 0 raw. It takes the values positionally, or with ``keys``
    one mapping read at those keys (one per name). Returns ``(payload,
    clamped)``: clamped counts the values limited to the signal's range or to
    what its bit field holds. Raises :class:`EncodeError` for a value that is
    not a finite number. With ``frame`` (one frame of a multiplexed
    message), the names and fixed signals not in it are left out: their
    values are taken, and ignored. An ``exact`` encoder (by ``keys``) is
    :meth:`MessageCodec.encode`'s fast path: it returns ``None`` for a
    mapping of another size than the signals it sends (``KeyError`` for
    one of their size lacking one of them)."""
    if frame is not None:
        fixed = {n: v for n, v in (fixed or {}).items() if n in frame}
    fixed = fixed or {}
    sent = [(i, n) for i, n in enumerate(names) if frame is None or n in frame]
    plan = _plan(length, [signals[n] for n in (*(n for _, n in sent), *fixed)], decode=False)
    if plan is None:
        return _make_word_encoder(name, length, signals, names, sent, fixed, keys, exact)
    index = {n: i for i, n in sent}
    direct = {sig.name for _, sig in plan.direct}
    lines = [_signature(names, keys), "    clamped = 0"]
    if exact:
        lines[1:1] = [f"    if len(values) != {len(sent)}:", "        return None"]
    if keys is not None:
        lines.extend(f"    v{i} = values[{keys[i]!r}]" for i, _ in sent)
    for i, signal in sent:
        sig = signals[signal]
        if signal in direct:  # struct packs the number: the raw integer, or the float
            number = _float_number(f"v{i}", sig) if sig.is_float else _rounded(f"v{i}", sig)
            lines += _check_lines(i, signal, sig, number, repr(_number_of(sig, sig.minimum)),
                                  repr(_number_of(sig, sig.maximum)))
        else:
            lines += _raw_lines(i, signal, sig)
    pieces: list[tuple[int, int, str, str]] = []  # byte offset, size, struct code, value
    for offset, sig in plan.direct:
        value = f"r{index[sig.name]}" if sig.name in index else repr(_number_of(sig, fixed[sig.name]))
        pieces.append((offset, sig.length // 8, str(_direct_code(sig, length)), value))
    for region in plan.regions:
        constant = 0
        terms = []
        for sig in region.sigs:
            low = region.offset(sig, length)
            if sig.name in index:
                terms.append(f"(r{index[sig.name]} << {low})" if low else f"r{index[sig.name]}")
            else:
                constant |= _raw_of(sig, fixed[sig.name]) << low
        word = " | ".join(([f"{constant:#x}"] if constant else []) + terms) or "0"
        order = "big" if region.big else "little"
        if not plan.direct and len(plan.regions) == 1 and region.size == length:
            lines.append(f"    return ({word}).to_bytes({length}, {order!r}), clamped")
            break
        parts = _pieces(region, plan)
        if len(parts) > 1 and not (terms and not constant and len(terms) == 1 and " " not in word):
            k = len(pieces)
            lines.append(f"    w{k} = {word}")
            word = f"w{k}"
        elif parts[0][2].endswith("s"):
            word = f"({word})"
        pieces += [(*part, value) for part, value in zip(parts, _split(region, parts, word), strict=True)]
    else:
        pieces.sort(key=lambda piece: piece[0])
        fmt = _format(plan.order, [p[:3] for p in pieces], 0, length)
        lines.append(f"    return pack({fmt!r}{''.join(', ' + p[3] for p in pieces)}), clamped")
    encoder: Encoder = _compile("\n".join(lines) + "\n", name, {"bad": _bad(name)})
    return encoder


def _make_word_encoder(name: str, length: int, signals: Mapping[str, SignalCodec],
                       names: Sequence[str], sent: Sequence[tuple[int, str]],
                       fixed: Mapping[str, float], keys: Sequence[str] | None,
                       exact: bool) -> Encoder:
    """:func:`make_encoder` for a frame whose Intel and Motorola signals
    share a byte: every field shifted into one integer per byte order."""
    base_w = base_m = 0
    for signal, value in fixed.items():
        sig = signals[signal]
        if sig.big_endian:
            base_m |= _raw_of(sig, value) << sig.shift
        else:
            base_w |= _raw_of(sig, value) << sig.shift
    lines = [_signature(names, keys), "    clamped = 0"]
    if exact:
        lines[1:1] = [f"    if len(values) != {len(sent)}:", "        return None"]
    if keys is not None:
        lines.extend(f"    v{i} = values[{keys[i]!r}]" for i, _ in sent)
    w_terms: list[str] = [f"{base_w:#x}"] if base_w else []
    m_terms: list[str] = [f"{base_m:#x}"] if base_m else []
    for i, signal in sent:
        sig = signals[signal]
        lines += _raw_lines(i, signal, sig)
        term = f"(r{i} << {sig.shift})" if sig.shift else f"r{i}"
        (m_terms if sig.big_endian else w_terms).append(term)
    w = " | ".join(w_terms) or "0"
    m = " | ".join(m_terms) or "0"
    lines.append(f"    return ({w} | from_bytes(({m}).to_bytes({length}, 'big'), 'little'))"
                 f".to_bytes({length}, 'little'), clamped")
    encoder: Encoder = _compile("\n".join(lines) + "\n", name, {"bad": _bad(name)})
    return encoder


def _signature(names: Sequence[str], keys: Sequence[str] | None) -> str:
    """The ``def`` line of a generated encoder: one mapping, or one value per name."""
    if keys is not None:
        return "def generated(values):"
    return f"def generated({', '.join(f'v{i}' for i in range(len(names)))}):"


def make_mux_encoder(name: str, length: int, signals: Mapping[str, SignalCodec], root: MuxNode,
                     names: Sequence[str], fixed: Mapping[str, float] | None = None,
                     keys: Sequence[str] | None = None, exact: bool = False) -> Encoder:
    """:func:`make_encoder` for a multiplexed message. A multiplexer among
    ``fixed`` (or absent: 0 raw) selects its frame once, here; one among
    ``names`` selects it per call: its value picks, with one dict lookup,
    the encoder generated for the frame it selects (a value beyond its range
    or off its grid selects none: :func:`mux_value_fits`). The values of signals outside the selected frame are
    ignored (as cantools' non-strict encode ignores them); ``exact``, each
    frame's encoder takes a mapping of that frame's signals only. Raises
    :class:`EncodeError` for a multiplexer value that selects no frame: a
    constant one here, a given one when called."""
    fixed = dict(fixed or {})
    index = {n: i for i, n in enumerate(names)}
    bad = _bad(name)

    # a queue entry: a multiplexer still to resolve, its frames, and whether one it
    # selects nothing with is an error now (not if it lies under a value given later)
    Queue = tuple[tuple[str, Mapping[int, MuxNode], bool], ...]

    def under(node: MuxNode, eager: bool) -> Queue:
        return tuple((mux, branches, eager) for mux, branches in node.muxes)

    def build(acc: tuple[str, ...], queue: Queue) -> Encoder:
        if not queue:
            return make_encoder(name, length, signals, names, fixed, keys, frame=set(acc), exact=exact)
        mux, branches, eager = queue[0]
        sig = signals[mux]
        expected = ", ".join(map(str, sorted(branches)))
        if mux not in index:  # constant: the frame is chosen once, here
            fits = mux not in fixed or mux_value_fits(sig, fixed[mux])
            key = mux_key(sig, _raw_of(sig, fixed[mux]) if mux in fixed else 0) if fits else None
            child = None if key is None else branches.get(key)
            if child is None:
                given = f"is {fixed[mux]!r}" if mux in fixed else "is not given (0 raw)"
                error = (f"{name}.{mux}: the multiplexer {given}, which selects no frame; "
                         f"expected one of {expected}")
                if eager:
                    raise EncodeError(error)

                def refuse(*_: Any) -> tuple[bytes, int]:  # a frame a given value may never select
                    raise EncodeError(error)
                return refuse
            return build(acc + child.signals, under(child, eager) + queue[1:])
        subs = {key: build(acc + child.signals, under(child, False) + queue[1:])
                for key, child in branches.items()}
        i = index[mux]
        lines = [_signature(names, keys), "    clamped = 0"]
        if keys is not None:
            lines.append(f"    v{i} = values[{keys[i]!r}]")
        # the common case first: a value that is a frame's multiplexer value itself, found by
        # one lookup; any other (another value of the grid, or one to refuse) the long way
        by_value = {key: sub for key, sub in subs.items() if mux_value_fits(sig, key)}
        lines.append(f"    f = by_value.get(v{i})")
        lines.append("    if f is None:")
        lines += ["    " + line for line in _raw_lines(i, mux, sig)]
        targets, lookup = _mux_lookup(sig, subs, f"r{i}")
        lines.append(f"        f = {lookup}")
        call = "values" if keys is not None else ", ".join(f"v{j}" for j in range(len(names)))
        lines += [f"        if f is None or clamped or not fits(sig, v{i}):",
                  f"            raise unselected(v{i})", f"    return f({call})"]

        def unselected(value: float) -> EncodeError:
            return EncodeError(f"{name}.{mux}: the multiplexer is {value!r}, which selects no "
                               f"frame; expected one of {expected}")

        dispatch: Encoder = _compile("\n".join(lines) + "\n", name, {
            "bad": bad, "targets": targets, "key_of": mux_key, "sig": sig, "unselected": unselected,
            "fits": mux_value_fits, "by_value": by_value})
        return dispatch

    return build(root.signals, under(root, True))


def _check_lines(i: int, signal: str, sig: SignalCodec, number: str, low_raw: str,
                 high_raw: str) -> list[str]:
    """The common path: one chained comparison, then ``number``; else a NaN or
    infinity raises, a value beyond the limits takes the limit's raw value."""
    v, r = f"v{i}", f"r{i}"
    lines = [f"    if {sig.minimum!r} <= {v} <= {sig.maximum!r}:", f"        {r} = {number}"]
    if not sig.is_float:
        lines += _field_lines(r, sig)
    lines += ["    else:", f"        if {v} != {v} or {v} == INF or {v} == NINF:",
              f"            raise bad({signal!r}, {v})"]
    lines += _beyond_lines(v, r, sig, [f"{r} = {low_raw} if {v} < {sig.minimum!r} else {high_raw}",
                                       "clamped += 1"], mask=False)
    return lines


def make_extractor(name: str, length: int, sig: SignalCodec) -> Callable[[bytes | bytearray], Any]:
    """A function of a frame's bytes giving one signal's value (as a full
    decode would), or ``None`` when the frame is too short to hold it: the
    node id of a payload-routed reply, read before anything else."""
    names: dict[str, Any] = {}
    value = _value_expr(_bits_expr(sig, length), sig, names)
    lines = ["def generated(data):", f"    if len(data) <= {sig.last_byte}:", "        return None",
             f"    if len(data) != {length}:",
             f"        data = bytes(data[:{length}]).ljust({length}, b'\\0')",
             f"    return {value}"]
    extractor: Callable[[bytes | bytearray], Any] = _compile("\n".join(lines) + "\n", name, names)
    return extractor


def make_raw_key(name: str, length: int, sig: SignalCodec) -> Callable[[bytes | bytearray], int]:
    """A function of a frame's bytes giving one integer signal's raw bits,
    read from the fewest bytes that hold them (one byte index for a byte-
    aligned byte): what tells frames of different nodes apart when a drain
    coalesces a payload-routed id. A frame of another length than the
    message's raises ``LookupError`` (it is not coalesced: judged alone)."""
    if sig.is_float:
        raise ValueError(f"{name}.{sig.name}: a float signal has no raw key")
    lines = ["def generated(data):", f"    if len(data) != {length}:",
             f"        raise LookupError({length})", f"    return {_bits_expr(sig, length)}"]
    key: Callable[[bytes | bytearray], int] = _compile("\n".join(lines) + "\n", f"{name} key")
    return key
