"""Generated per-message codecs: each DBC message's decode and encode written
out as Python source once, when the message is compiled, with its layout
folded in (shifts, masks, sign extension, scale, offset, limits as
constants), then compiled with ``exec``.

A decode of a full-length frame is one or two ``int.from_bytes`` and an
expression per signal, building the result dict in one literal; an
IEEE float signal on a byte boundary is one ``struct.unpack_from``. An
encode takes its values positionally (or from a dict, by the keys it was
made for) and checks each against its limits with one chained comparison on
the common path. The output is bit-exact with cantools and with the
generic shift-and-mask code of :mod:`canplug.codec` (``tests/test_codegen.py``
checks both on random payloads and values of a varied corpus of DBCs).

Integer signals with integer scale and offset whose values a float cannot
always hold (wider than 53 bits) decode to exact ints, as cantools does;
every other signal decodes to a float.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from canplug.errors import EncodeError

if TYPE_CHECKING:
    from canplug.codec import SignalCodec

__all__ = ["Decoder", "Encoder", "MuxNode", "exact_int", "frame_count", "make_decoder", "make_encoder",
           "make_extractor", "make_mux_decoder", "make_mux_encoder", "make_raw_key", "mux_key"]

Decoder = Callable[[bytes | bytearray], dict[str, float]]
"""``decode(data) -> {signal: value}`` for a full-length frame."""
Encoder = Callable[..., tuple[bytes, int]]
"""``encode(v0, v1, ...)`` (or ``encode(values)``) -> ``(payload, clamped)``."""

_EXACT_INT_BITS = 53  # beyond, a float cannot hold every integer


def _namespace() -> dict[str, Any]:
    return {"from_bytes": int.from_bytes, "unpack_from": struct.unpack_from, "unpack": struct.unpack,
            "pack": struct.pack, "INF": math.inf, "NINF": -math.inf, "exact_raw": exact_raw}


def _compile(source: str, name: str, extra: Mapping[str, Any] | None = None) -> Any:
    namespace = _namespace()
    if extra:
        namespace.update(extra)
    exec(compile(source, f"<canplug codec {name}>", "exec"), namespace)  # noqa: S102 - our own source
    return namespace["generated"]


def _is_identity(sig: SignalCodec) -> bool:
    return sig.scale == 1.0 and sig.offset == 0.0


def exact_int(sig: SignalCodec) -> bool:
    """Whether the signal decodes to an exact int (as cantools does): integer
    scale and offset, and values a float cannot always hold."""
    return (not sig.is_float and float(sig.scale).is_integer() and float(sig.offset).is_integer()
            and abs(sig.scale) * 2.0 ** sig.length + abs(sig.offset) > 2.0 ** _EXACT_INT_BITS)


def _byte_offset(sig: SignalCodec, length: int) -> int | None:
    """Where a float signal starts, if it starts on a byte boundary."""
    if not sig.big_endian:
        return sig.shift // 8 if sig.shift % 8 == 0 else None
    start = 8 * length - sig.shift - sig.length  # its MSB, counted from the first byte's MSB
    return start // 8 if start % 8 == 0 else None


_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


def _struct_layout(length: int, sigs: Sequence[SignalCodec]) -> tuple[str, list[SignalCodec]] | None:
    """A ``struct`` format for ``sigs`` when each is a whole number of bytes on
    a byte boundary (8, 16, 32 or 64 bits; integers or IEEE floats), all of one
    byte order, not overlapping: the message is then one ``pack`` or
    ``unpack_from`` (the other bytes are padding, zero when packed).
    Returns the format and the signals in its order, else ``None``."""
    if not sigs or len({s.big_endian for s in sigs}) != 1:
        return None
    placed: list[tuple[int, SignalCodec]] = []
    for sig in sigs:
        start = _byte_offset(sig, length)
        if start is None or sig.length not in (8, 16, 32, 64) or (sig.is_float and sig.length == 8):
            return None
        placed.append((start, sig))
    placed.sort(key=lambda item: item[0])
    fmt = ">" if sigs[0].big_endian else "<"
    at = 0
    for start, sig in placed:
        if start < at:
            return None  # overlapping
        fmt += "x" * (start - at)
        fmt += sig.float_format[1] if sig.is_float else _STRUCT_CODES[(sig.length, sig.signed)]
        at = start + sig.length // 8
    if at > length:
        return None
    fmt += "x" * (length - at)
    return fmt, [sig for _, sig in placed]


def _rounded(v: str, sig: SignalCodec) -> str:
    """The raw integer of physical value ``v`` (an expression): rounded to
    nearest, ties to even; exact for a wide field of integer scale and offset
    (an integer quotient stays an integer), as cantools does."""
    if _is_identity(sig):
        return f"round({v})"
    if exact_int(sig):
        return f"exact_raw({v}, {int(sig.offset)}, {int(sig.scale)})"
    return f"round(({v} - {sig.offset!r}) / {sig.scale!r})"


def exact_raw(value: float, offset: int, scale: int) -> int:
    """cantools' raw value of a field of integer scale and offset: the exact
    quotient when it divides, else rounded."""
    quotient, remainder = divmod(value - offset, scale)
    return int(quotient) if remainder == 0 else round((value - offset) / scale)


def _scaled(raw: str, sig: SignalCodec) -> str:
    """The physical value of a raw field expression (a Python int or float)."""
    if exact_int(sig):
        return f"({raw} * {int(sig.scale)} + {int(sig.offset)})"
    if _is_identity(sig):
        return raw if sig.is_float else f"({raw} * 1.0)"
    return f"({raw} * {sig.scale!r} + {sig.offset!r})"


def _decode_expr(sig: SignalCodec, length: int) -> str:
    word = "m" if sig.big_endian else "w"
    bits = f"(({word} >> {sig.shift}) & {sig.mask:#x})" if sig.shift else f"({word} & {sig.mask:#x})"
    if sig.is_float:
        offset = _byte_offset(sig, length)
        fmt = (">" if sig.big_endian else "<") + sig.float_format[1]
        if offset is not None:
            raw = f"unpack_from({fmt!r}, data, {offset})[0]"
        else:
            raw = f"unpack({sig.float_format!r}, {bits}.to_bytes({sig.length // 8}, 'little'))[0]"
        return raw if _is_identity(sig) else f"({raw} * {sig.scale!r} + {sig.offset!r})"
    if sig.signed:
        bits = f"(({bits} ^ {sig.sign_bit:#x}) - {sig.sign_bit:#x})"
    return _scaled(bits, sig)


def _decode_lines(length: int, signals: Sequence[SignalCodec]) -> list[str]:
    """The body of a decode of the full-length frame ``data``: its reads,
    then one dict literal of the signals' values."""
    layout = _struct_layout(length, signals)
    if layout is not None:  # one unpack for the whole frame
        fmt, order = layout
        fields = ", ".join(f"f{i}" for i in range(len(order)))
        items = ", ".join(f"{s.name!r}: {_scaled(f'f{i}', s)}" for i, s in enumerate(order))
        return [f"    {fields}, = unpack_from({fmt!r}, data)", f"    return {{{items}}}"]
    lines = []
    if any(not s.big_endian and not (s.is_float and _byte_offset(s, length) is not None)
           for s in signals):
        lines.append("    w = from_bytes(data, 'little')")
    if any(s.big_endian and not (s.is_float and _byte_offset(s, length) is not None) for s in signals):
        lines.append("    m = from_bytes(data, 'big')")
    items = ", ".join(f"{s.name!r}: {_decode_expr(s, length)}" for s in signals)
    lines.append(f"    return {{{items}}}")
    return lines


def make_decoder(name: str, length: int, signals: Sequence[SignalCodec],
                 fallback: Decoder) -> Decoder:
    """The decoder of a message of ``length`` bytes: full-length frames by
    generated code, any other length by ``fallback`` (short frames omit
    trailing signals; a longer one is the fallback's to refuse)."""
    lines = ["def generated(data):", f"    if len(data) != {length}:", "        return fallback(data)",
             *_decode_lines(length, signals)]
    decoder: Decoder = _compile("\n".join(lines) + "\n", name, {"fallback": fallback})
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
            lines += _decode_lines(length, [signals[n] for n in acc])
            decoder: Decoder = _compile("\n".join(lines) + "\n", name, {"fallback": fallback})
            return decoder
        mux, branches = queue[0]
        sig = signals[mux]
        subs = {key: build(acc + child.signals, child.muxes + queue[1:], False)
                for key, child in branches.items()}
        table = _mux_table(sig, subs.keys())
        bits = _bits_expr(sig, length)
        if table is not None:
            targets = {raw: subs[key] for raw, key in table.items()}
            lines.append(f"    f = targets.get({bits})")
        else:
            targets = subs
            lines.append(f"    f = targets.get(key_of(sig, {bits}))")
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
    """What ``struct`` packs for an in-range physical value: the rounded raw
    integer (signed as it is), or the float the IEEE field holds."""
    if sig.is_float:
        return (value - sig.offset) / sig.scale
    raw, _ = sig.to_raw(value)
    return raw


def _raw_fits(sig: SignalCodec) -> bool:
    """Whether every value within [minimum, maximum] rounds into the bit field."""
    if sig.is_float:
        return True
    low = round((sig.minimum - sig.offset) / sig.scale)
    high = round((sig.maximum - sig.offset) / sig.scale)
    return min(low, high) >= sig.raw_low and max(low, high) <= sig.raw_high


def _raw_lines(i: int, signal: str, sig: SignalCodec) -> list[str]:
    """Lines turning value ``v<i>`` into its bit field ``r<i>`` (masked),
    counting in ``clamped`` a value limited to the signal's range or to what
    its bit field holds; a NaN or an infinity raises ``bad``."""
    v, r = f"v{i}", f"r{i}"
    low, high = sig.minimum, sig.maximum
    lines = [f"    if {low!r} <= {v} <= {high!r}:"]
    if sig.is_float:
        number = v if _is_identity(sig) else f"({v} - {sig.offset!r}) / {sig.scale!r}"
        lines.append(f"        {r} = from_bytes(pack({sig.float_format!r}, {number}), 'little')")
    else:
        lines.append(f"        {r} = {_rounded(v, sig)}")
        if not _raw_fits(sig):
            lines.append(f"        if {r} < {sig.raw_low}:")
            lines.append(f"            {r} = {int(sig.raw_low)}")
            lines.append("            clamped += 1")
            lines.append(f"        elif {r} > {sig.raw_high}:")
            lines.append(f"            {r} = {int(sig.raw_high)}")
            lines.append("            clamped += 1")
        if sig.signed:
            lines.append(f"        {r} &= {sig.mask:#x}")
    lines.append("    else:")
    lines.append(f"        if {v} != {v} or {v} == INF or {v} == NINF:")
    lines.append(f"            raise bad({signal!r}, {v})")
    lines.append(f"        {r} = {_raw_of(sig, low)} if {v} < {low!r} else {_raw_of(sig, high)}")
    lines.append("        clamped += 1")
    return lines


def _bad(name: str) -> Callable[[str, float], EncodeError]:
    def bad(signal: str, value: float) -> EncodeError:
        return EncodeError(f"{name}.{signal}: expected a finite number, got {value}")
    return bad


def make_encoder(name: str, length: int, signals: Mapping[str, SignalCodec], names: Sequence[str],
                 fixed: Mapping[str, float] | None = None,
                 keys: Sequence[str] | None = None, frame: Collection[str] | None = None) -> Encoder:
    """An encoder of the signals ``names`` (in that order) of a message of
    ``length`` bytes, the ``fixed`` signals set to constant values and every
    other signal 0 raw. It takes the values positionally, or with ``keys``
    one mapping read at those keys (one per name). Returns ``(payload,
    clamped)``: clamped counts the values limited to the signal's range or to
    what its bit field holds. Raises :class:`EncodeError` for a value that is
    not a finite number. With ``frame`` (one frame of a multiplexed
    message), the names and fixed signals not in it are left out: their
    values are taken, and ignored."""
    if frame is not None:
        fixed = {n: v for n, v in (fixed or {}).items() if n in frame}
    fixed = fixed or {}
    sent = [(i, n) for i, n in enumerate(names) if frame is None or n in frame]
    layout = _struct_layout(length, [signals[n] for n in (*(n for _, n in sent), *fixed)])
    if layout is not None:
        return _make_packer(name, layout, signals, names, sent, fixed, keys)
    base_w = base_m = 0
    for signal, value in fixed.items():
        sig = signals[signal]
        if sig.big_endian:
            base_m |= _raw_of(sig, value) << sig.shift
        else:
            base_w |= _raw_of(sig, value) << sig.shift
    lines = [_signature(names, keys), "    clamped = 0"]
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
    if m_terms:
        m = " | ".join(m_terms)
        if w_terms:
            lines.append(f"    return ({w} | from_bytes(({m}).to_bytes({length}, 'big'), 'little'))"
                         f".to_bytes({length}, 'little'), clamped")
        else:
            lines.append(f"    return ({m}).to_bytes({length}, 'big'), clamped")
    else:
        lines.append(f"    return ({w}).to_bytes({length}, 'little'), clamped")
    encoder: Encoder = _compile("\n".join(lines) + "\n", name, {"bad": _bad(name)})
    return encoder


def _signature(names: Sequence[str], keys: Sequence[str] | None) -> str:
    """The ``def`` line of a generated encoder: one mapping, or one value per name."""
    if keys is not None:
        return "def generated(values):"
    return f"def generated({', '.join(f'v{i}' for i in range(len(names)))}):"


def make_mux_encoder(name: str, length: int, signals: Mapping[str, SignalCodec], root: MuxNode,
                     names: Sequence[str], fixed: Mapping[str, float] | None = None,
                     keys: Sequence[str] | None = None) -> Encoder:
    """:func:`make_encoder` for a multiplexed message. A multiplexer among
    ``fixed`` (or absent: 0 raw) selects its frame once, here; one among
    ``names`` selects it per call: its value (limited to its range as any
    value is) picks, with one dict lookup, the encoder generated for the
    frame it selects. The values of signals outside the selected frame are
    ignored (as cantools' non-strict encode ignores them). Raises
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
            return make_encoder(name, length, signals, names, fixed, keys, frame=set(acc))
        mux, branches, eager = queue[0]
        sig = signals[mux]
        expected = ", ".join(map(str, sorted(branches)))
        if mux not in index:  # constant: the frame is chosen once, here
            key = mux_key(sig, _raw_of(sig, fixed[mux]) if mux in fixed else 0)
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
        lines += _raw_lines(i, mux, sig)
        table = _mux_table(sig, subs.keys())
        if table is not None:
            targets = {raw: subs[key] for raw, key in table.items()}
            lines.append(f"    f = targets.get(r{i})")
        else:
            targets = subs
            lines.append(f"    f = targets.get(key_of(sig, r{i}))")
        call = "values" if keys is not None else ", ".join(f"v{j}" for j in range(len(names)))
        lines += ["    if f is None:", f"        raise unselected(v{i})", f"    return f({call})"]

        def unselected(value: float) -> EncodeError:
            return EncodeError(f"{name}.{mux}: the multiplexer is {value!r}, which selects no "
                               f"frame; expected one of {expected}")

        dispatch: Encoder = _compile("\n".join(lines) + "\n", name, {
            "bad": bad, "targets": targets, "key_of": mux_key, "sig": sig, "unselected": unselected})
        return dispatch

    return build(root.signals, under(root, True))


def _check_lines(i: int, signal: str, sig: SignalCodec, number: str, low_raw: str,
                 high_raw: str) -> list[str]:
    """The common path: one chained comparison, then ``number``; else a NaN or
    infinity raises, a value beyond the limits takes the limit's raw value."""
    v, r = f"v{i}", f"r{i}"
    lines = [f"    if {sig.minimum!r} <= {v} <= {sig.maximum!r}:", f"        {r} = {number}"]
    if not sig.is_float and not _raw_fits(sig):
        lines += [f"        if {r} < {sig.raw_low}:", f"            {r} = {int(sig.raw_low)}",
                  "            clamped += 1", f"        elif {r} > {sig.raw_high}:",
                  f"            {r} = {int(sig.raw_high)}", "            clamped += 1"]
    lines += ["    else:", f"        if {v} != {v} or {v} == INF or {v} == NINF:",
              f"            raise bad({signal!r}, {v})",
              f"        {r} = {low_raw} if {v} < {sig.minimum!r} else {high_raw}", "        clamped += 1"]
    return lines


def _make_packer(name: str, layout: tuple[str, list[SignalCodec]], signals: Mapping[str, SignalCodec],
                 names: Sequence[str], sent: Sequence[tuple[int, str]], fixed: Mapping[str, float],
                 keys: Sequence[str] | None) -> Encoder:
    """:func:`make_encoder` for a message ``struct`` packs in one call
    (``sent``: the names it places, with their index in ``names``)."""
    fmt, order = layout
    lines = [_signature(names, keys), "    clamped = 0"]
    if keys is not None:
        lines.extend(f"    v{i} = values[{keys[i]!r}]" for i, _ in sent)
    field_of: dict[str, str] = {signal: repr(_number_of(signals[signal], value))
                                for signal, value in fixed.items()}
    for i, signal in sent:
        sig = signals[signal]
        v = f"v{i}"
        if sig.is_float:
            number = v if _is_identity(sig) else f"({v} - {sig.offset!r}) / {sig.scale!r}"
        else:
            number = _rounded(v, sig)
        lines += _check_lines(i, signal, sig, number, repr(_number_of(sig, sig.minimum)),
                              repr(_number_of(sig, sig.maximum)))
        field_of[signal] = f"r{i}"
    lines.append(f"    return pack({fmt!r}, {', '.join(field_of[s.name] for s in order)}), clamped")
    encoder: Encoder = _compile("\n".join(lines) + "\n", name, {"bad": _bad(name)})
    return encoder


def make_extractor(name: str, length: int, sig: SignalCodec) -> Callable[[bytes | bytearray], Any]:
    """A function of a frame's bytes giving one signal's value (as a full
    decode would), or ``None`` when the frame is too short to hold it: the
    node id of a payload-routed reply, read before anything else."""
    lines = ["def generated(data):", f"    if len(data) <= {sig.last_byte}:", "        return None",
             f"    if len(data) != {length}:",
             f"        data = bytes(data[:{length}]).ljust({length}, b'\\0')"]
    lines.append(f"    {'m' if sig.big_endian else 'w'} = from_bytes(data, "
                 f"{'big' if sig.big_endian else 'little'!r})")
    lines.append(f"    return {_decode_expr(sig, length)}")
    extractor: Callable[[bytes | bytearray], Any] = _compile("\n".join(lines) + "\n", name)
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
