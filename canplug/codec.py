"""Precompiled per-message codecs: a DBC message packed and unpacked with
integer shifts, bit-exact with cantools.

For the hot path each message is compiled once into a :class:`MessageCodec`
that packs and unpacks with integer shifts; its output is bit-exact with
cantools (``tests/test_dbc.py`` and ``tests/test_codegen.py`` check it on
random values). A multiplexed message is compiled per multiplexer value
(nested multiplexers too); one whose multiplexers select more frames than
are worth generating is decoded and encoded signal by signal
(:attr:`MessageCodec.fallback_reason` says so), never by cantools. IEEE float
signals (32 and 64 bits) are compiled too: their limits are the DBC's
``[min|max]`` when it gives them (not ``[0|0]``), else every finite value,
never the integer range of their bit field.

Encoding rounds to the nearest raw value (ties to even, as Python's ``round``
and cantools do) after clamping to the signal's range; many drivers truncate
instead, which biases every command by up to one step.

A message is a CAN FD frame (:attr:`MessageCodec.is_fd`) when the DBC says so
(``BA_ "VFrameFormat" BO_ <id> 14;``, ``StandardCAN_FD``, or ``15``,
``ExtendedCAN_FD``) or when it is longer than 8 bytes; its length must then be
a CAN FD payload size (0..8, 12, 16, 20, 24, 32, 48 or 64 bytes).
"""

from __future__ import annotations

import difflib
import math
import struct
import sys
import threading
import weakref
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from typing import Any

from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion

from canplug.codegen import (
    Decoder,
    Encoder,
    MuxNode,
    frame_count,
    make_decoder,
    make_encoder,
    make_extractor,
    make_mux_decoder,
    make_mux_encoder,
    make_raw_key,
    mux_key,
    mux_value_fits,
)
from canplug.device_type_spec import IdFieldSpec, SignalRange
from canplug.dbc import message_flaw
from canplug.errors import DbcError, EncodeError, FrameError
from canplug.frame_timing import CAN_FD_LENGTHS
from canplug.signal_codec import (FLOAT_FORMATS, FLOAT_MAX, ID_BYTES, SignalCodec, range_mapping)

__all__ = ["CAN_FD_LENGTHS", "SignalCodec", "MessageCodec", "compile_message", "closest_names",
           "range_mapping", "ID_BYTES"]


_MAX_MADE_ENCODERS = 4096
"""Most encoders :meth:`MessageCodec.encoder` keeps for reuse (one per set of
names, fixed values and keys: devices with their node id fixed in the frame
each have their own)."""
_MAX_CACHED_ENCODERS = 32  # encode() generates one per set of names; past this, the loop
_MAX_FRAMES = 256  # a multiplexed message's frames generated; beyond, signal by signal


class MessageCodec:
    """Packs and unpacks one DBC message.

    ``encode`` takes physical values (a value for every signal the codec was
    asked to send) and returns the frame payload and how many values were
    clamped; ``decode`` returns the physical value of every signal that lies
    within the received bytes (some firmware sends short frames). Integer and
    IEEE float signals, Intel and Motorola, are compiled to shifts and masks.
    A multiplexed message is compiled per multiplexer value: its decode reads
    the multiplexer, then the frame that value selects (nested multiplexers
    in turn), and gives what cantools' ``decode(decode_choices=False)`` gives;
    its encode places the signals of the frame the given multiplexer value
    selects (the values of other signals are ignored), and refuses a
    multiplexer value off its grid or range rather than round it onto another
    frame. A value of a signal's value table beyond its limits is sent as it
    is (as cantools' strict encode does); any other value beyond them is
    clamped and counted.

    A message with **id fields** (bits of its arbitration id that carry data,
    :class:`~canplug.device_type_spec.IdFieldSpec`) is compiled as one frame
    of :data:`ID_BYTES` more: the 29 id bits (little-endian, bit ``k`` of the
    id bit ``k`` of the frame), then the payload. Its id fields are signals
    of that frame like the payload's (``signals``, ranges, value tables,
    multiplexed payloads, keys): ``decode`` takes the id's bytes then the
    payload (:meth:`canplug.device_parts.Route.codec_bytes`), ``encode``
    gives them (:meth:`~canplug.device_parts.Route.frame` puts them on the
    wire). ``length`` stays the payload's; ``id_bytes`` is 4 (0 without id
    fields).
    """

    decode: Decoder
    """``decode(data)``: the physical values of the signals inside ``data`` (a
    float signal may decode to NaN or an infinity: judging that is the
    caller's business). Raises :class:`FrameError` if ``data`` is longer
    than the message, or (multiplexed) if its multiplexer value selects no
    frame. It is the generated function itself (:attr:`decoder`), not a
    method calling it: a frame's decode is one call."""

    def __init__(self, message: Message, ranges: Mapping[str, SignalRange],
                 id_fields: Mapping[str, IdFieldSpec] | None = None) -> None:
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended: bool = bool(message.is_extended_frame)
        self.length: int = message.length
        """The payload's length (bytes)."""
        self.id_bytes: int = ID_BYTES if id_fields else 0
        """The bytes of the arbitration id before the payload in what
        ``decode`` takes and ``encode`` gives (0: the payload alone)."""
        self.id_fields: tuple[str, ...] = tuple(id_fields or ())
        """The signals that are fields of the id."""
        self._span = self.length + self.id_bytes  # what the generated code reads and writes
        self.is_fd: bool = bool(message.is_fd) or message.length > 8
        """Whether the message travels as a CAN FD frame: its DBC ``VFrameFormat``
        says ``StandardCAN_FD`` / ``ExtendedCAN_FD``, or it is longer than 8 bytes."""
        if self.is_fd and self.length not in CAN_FD_LENGTHS:
            sizes = ", ".join(map(str, CAN_FD_LENGTHS[9:]))
            raise DbcError(f"message {self.name}: expected a CAN FD payload size (0..8, {sizes} "
                           f"bytes), found {self.length}")
        self.cycle_time_ms: float | None = float(message.cycle_time) if message.cycle_time else None
        if id_fields:
            message = _with_id_fields(message, id_fields)
        unknown = set(ranges) - {s.name for s in message.signals}
        if unknown:
            raise DbcError(
                f"signal range for {self.name}.{sorted(unknown)[0]}: expected a signal of "
                f"{self.name} (one of {sorted(s.name for s in message.signals)}), found none"
            )
        self.signals: dict[str, SignalCodec] = {
            s.name: _compile_signal(s, message, ranges.get(s.name))
            for s in message.signals
        }
        self._tree = _mux_tree(message)
        self.is_multiplexed: bool = bool(self._tree.muxes)
        """Whether the message is multiplexed (its frames carry different
        signals, chosen by a multiplexer signal's value)."""
        frames = frame_count(self._tree)
        self.fallback_reason: str | None = None
        """Why the message is not decoded and encoded by generated code (it
        then is signal by signal, still bit-exact), or ``None``: what
        ``canplug check --verbose`` reports."""
        if frames > _MAX_FRAMES:
            self.fallback_reason = (f"its multiplexers select {frames} distinct frames, more than "
                                    f"the {_MAX_FRAMES} generated per message")
        self._fast = self.fallback_reason is None
        self._everywhere = frozenset(self._tree.signals)  # the signals of every frame
        self.decoder: Decoder
        """The decode function itself (what :attr:`decode` is), for the hot path."""
        if not self._fast:
            self.decoder = self._decode_generic
        elif self.is_multiplexed:
            self.decoder = make_mux_decoder(self.name, self._span, self.signals, self._tree,
                                            self._decode_generic)
        else:
            self.decoder = make_decoder(self.name, self._span,
                                        tuple(self.signals[n] for n in self._tree.signals),
                                        self._decode_generic)
        self.decode = self.decoder
        self._encoders: dict[tuple[str, ...], Encoder] = {}
        self._made: dict[Hashable, Encoder] = {}  # encoder()'s, by what it was asked
        # of every signal (of a frame), read by name: made when first used
        self._whole: Callable[[Mapping[str, float]], tuple[bytes, int] | None] | None = None

    def _whole_encoder(self) -> Callable[[Mapping[str, float]], tuple[bytes, int] | None]:
        """What :meth:`encode` tries first: an encoder of a mapping of every
        signal (of a multiplexed message: of the frame its multiplexers
        select), ``None`` or ``KeyError`` for any other mapping."""
        names = list(self.signals)
        if not self._fast or not all(s.encodable for s in self.signals.values()):
            return lambda values: None
        if self.is_multiplexed:
            whole = make_mux_encoder(self.name, self._span, self.signals, self._tree, names,
                                     keys=names, exact=True)
        else:
            whole = make_encoder(self.name, self._span, self.signals, names, keys=names, exact=True)
        return whole

    def encoder(self, names: Sequence[str], fixed: Mapping[str, float] | None = None,
                keys: Sequence[str] | None = None) -> Encoder:
        """A generated encoder of the signals ``names`` (in that order), the
        ``fixed`` signals set to constant values, every other signal 0 raw:
        called with the values positionally, or with ``keys`` with one mapping
        read at those keys (one per name). Returns ``(payload, clamped)``
        like :meth:`encode`. Raises :class:`EncodeError` for a name that is
        not a signal of the message, or one whose scale is 0. Of a
        multiplexed message it sends the frame the multiplexer's value selects
        (fixed, given, or 0 raw when neither): :class:`EncodeError` for a value
        that selects none, here for a fixed one, else when called."""
        signals = self.signals
        for name in (*names, *(fixed or {})):
            sig = signals.get(name)
            if sig is None:
                raise EncodeError(f"{self.name}: no signal named {name!r}")
            if not sig.encodable:
                raise EncodeError(f"{self.name}.{name}: the DBC scale is 0, so no raw value "
                                  f"gives a chosen physical one; expected a non-zero scale")
        for name, value in (fixed or {}).items():  # constants of the generated code: checked now
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise EncodeError(f"{self.name}.{name}: expected a finite number as its fixed "
                                  f"value, got {value!r}")
        if keys is not None and len(keys) != len(names):
            raise ValueError(f"{self.name}: expected one key per signal ({len(names)}), got {len(keys)}")
        if not self._fast:
            return self._generic_encoder(names, fixed, keys)
        # devices of one type share this codec, and their encoders are mostly alike
        # (the same interfaces, no fixed node id): each is generated once
        key = (tuple(names), tuple(sorted((fixed or {}).items())),
               None if keys is None else tuple(keys))
        made = self._made.get(key)
        if made is not None:
            return made
        if self.is_multiplexed:
            made = make_mux_encoder(self.name, self._span, signals, self._tree, names, fixed, keys)
        else:
            made = make_encoder(self.name, self._span, signals, names, fixed, keys)
        if len(self._made) < _MAX_MADE_ENCODERS:
            self._made[key] = made
        return made

    def _generic_encoder(self, names: Sequence[str], fixed: Mapping[str, float] | None,
                         keys: Sequence[str] | None) -> Encoder:
        """What :meth:`encoder` gives for a message it does not generate code for."""
        constant = dict(fixed or {})
        if self.is_multiplexed:
            self._frame_of(constant, names)  # a fixed multiplexer that selects nothing: now

        def encode(*args: Any) -> tuple[bytes, int]:
            given = [args[0][k] for k in keys] if keys is not None else list(args)
            return self._encode_generic({**dict(zip(names, given, strict=True)), **constant})
        return encode

    def encode(self, values: Mapping[str, float]) -> tuple[bytes, int]:
        """Return ``(payload, clamped)``; signals absent from ``values`` are 0 raw.

        Raises :class:`EncodeError` for a value that is not a finite number, a
        name that is not a signal of the message, or (multiplexed) a
        multiplexer value that selects no frame.
        """
        whole = self._whole
        if whole is None:
            whole = self._whole = self._whole_encoder()
        try:  # every signal (of the frame the multiplexer selects): one generated function
            out = whole(values)
        except KeyError:
            out = None  # another set of names of that many
        if out is not None:
            return out
        names = tuple(values)
        encoder = self._encoders.get(names)
        if encoder is None:
            if not self._fast or len(self._encoders) >= _MAX_CACHED_ENCODERS:
                return self._encode_generic(values)
            encoder = self._encoders[names] = self.encoder(names)
        return encoder(*values.values())

    def _frame_of(self, values: Mapping[str, float], given: Iterable[str] = ()) -> frozenset[str]:
        """The signals of the frame the multiplexers' ``values`` select (0 raw
        for one absent); :class:`EncodeError` for a value that selects none.
        A multiplexer among ``given`` (a value that comes later) is not
        resolved: the signals of its every frame are included, and a frame
        under it that selects nothing is an error only once selected."""
        signals = self.signals
        later = set(given)
        out: set[str] = set()

        def walk(node: MuxNode, eager: bool) -> None:
            out.update(node.signals)
            for mux, branches in node.muxes:
                sig = signals[mux]
                if mux in later:
                    for every in branches.values():
                        walk(every, False)
                    continue
                value = values.get(mux)
                bits = 0 if value is None else sig.to_raw(value)[0] & sig.mask
                key = mux_key(sig, bits) if value is None or mux_value_fits(sig, value) else None
                child = None if key is None else branches.get(key)
                if child is None:
                    if not eager:
                        continue
                    what = "is not given (0 raw)" if value is None else f"is {value!r}"
                    raise EncodeError(f"{self.name}.{mux}: the multiplexer {what}, which selects "
                                      f"no frame; expected one of "
                                      f"{', '.join(map(str, sorted(branches)))}")
                walk(child, eager)

        walk(self._tree, True)
        return frozenset(out)

    def _encode_generic(self, values: Mapping[str, float]) -> tuple[bytes, int]:
        """:meth:`encode` signal by signal (no generated code)."""
        signals = self.signals
        isfinite = math.isfinite
        for name, value in values.items():
            sig = signals.get(name)
            if sig is None:
                raise EncodeError(f"{self.name}: no signal named {name!r}")
            if not isfinite(value):
                raise EncodeError(f"{self.name}.{name}: expected a finite number, got {value}")
            if not sig.encodable:
                raise EncodeError(f"{self.name}.{name}: the DBC scale is 0, so no raw value "
                                  f"gives a chosen physical one; expected a non-zero scale")
        if self.is_multiplexed:
            frame = self._frame_of(values)
            values = {name: value for name, value in values.items() if name in frame}
        clamped = 0
        intel = 0
        motorola = 0
        pack = struct.pack
        for name, value in values.items():
            sig = signals[name]
            # SignalCodec.to_raw, inlined for floats: this loop runs for every signal
            limited = False
            if sig.is_float:
                if value < sig.minimum:
                    value, limited = sig.minimum, True
                elif value > sig.maximum:
                    value, limited = sig.maximum, True
                number = (value - sig.offset) / sig.scale
                if number < sig.raw_low:
                    number, limited = sig.raw_low, True
                elif number > sig.raw_high:
                    number, limited = sig.raw_high, True
                raw = int.from_bytes(pack(sig.float_format, number), "little")
            else:
                raw, fitted = sig.to_raw(value)
                limited = limited or fitted
                raw &= sig.mask
            clamped += limited
            if sig.big_endian:
                motorola |= raw << sig.shift
            else:
                intel |= raw << sig.shift
        n = self._span
        if motorola:
            intel |= int.from_bytes(motorola.to_bytes(n, "big"), "little")
        return intel.to_bytes(n, "little"), clamped

    def _decode_generic(self, data: bytes | bytearray) -> dict[str, float]:
        """:meth:`decode` for any length, signal by signal (short frames)."""
        n = len(data)
        if n > self._span:
            raise FrameError(f"{self.name}: expected at most {self._span} bytes, got {n}")
        padded = bytes(data) + bytes(self._span - n) if n < self._span else bytes(data)
        intel = int.from_bytes(padded, "little")
        motorola = int.from_bytes(padded, "big")
        signals = self.signals
        out: dict[str, float] = {}

        def walk(node: MuxNode) -> None:
            for name in node.signals:
                sig = signals[name]
                if sig.last_byte < n:
                    word = motorola if sig.big_endian else intel
                    out[name] = sig.from_raw((word >> sig.shift) & sig.mask)
            for mux, branches in node.muxes:
                if mux not in out:
                    continue  # a short frame without its multiplexer: the rest is unknown
                sig = signals[mux]
                word = motorola if sig.big_endian else intel
                key = mux_key(sig, (word >> sig.shift) & sig.mask)
                child = None if key is None else branches.get(key)
                if child is None:
                    raise FrameError(f"{self.name}: expected multiplexer {mux} to be one of "
                                     f"{', '.join(map(str, sorted(branches)))}, found "
                                     f"{_number_text(out[mux])}")
                walk(child)

        walk(self._tree)
        return out

    def extractor(self, name: str) -> Callable[[bytes | bytearray], float | None]:
        """A generated function of a frame's bytes giving signal ``name``'s
        value, or ``None`` when the frame is too short (see :meth:`extract`)."""
        sig = self.signals[name]
        if name not in self._everywhere:
            return lambda data: self.extract(data, name)
        return make_extractor(self.name, self._span, sig)

    def raw_key(self, name: str) -> Callable[[bytes | bytearray], Hashable]:
        """A function of a frame's bytes that is equal for two frames exactly
        when integer signal ``name``'s raw bits are (the node id of a payload-
        routed reply, as a coalescing drain groups frames), read without a
        decode; it raises ``LookupError`` for a frame not of the message's
        length. A float signal's key is its decoded value (as is a signal of
        some frames of a multiplexed message: ``None`` in the others)."""
        sig = self.signals[name]
        if name not in self._everywhere or sig.is_float:
            extract = self.extractor(name)

            def key(data: bytes | bytearray) -> Hashable:
                if len(data) != self._span:
                    raise LookupError(self._span)
                return extract(data)
            return key
        return make_raw_key(self.name, self._span, sig)

    @property
    def multiplexers(self) -> tuple[str, ...]:
        """The multiplexer signals every frame of the message carries (those at
        the root of its signal tree): their values say which frame it is."""
        return tuple(mux for mux, _ in self._tree.muxes)

    def carries(self, name: str, match: Mapping[str, float]) -> bool:
        """Whether every frame whose signals equal ``match`` holds signal
        ``name`` (a signal of one multiplexer branch is held only by the
        frames whose ``match`` selects that branch)."""
        node = self._tree
        while name not in node.signals:
            chosen = None
            for mux, branches in node.muxes:
                if mux in match:
                    child = branches.get(int(match[mux])) if math.isfinite(match[mux]) else None
                    if child is not None and name in _subtree_signals(child):
                        chosen = child
            if chosen is None:
                return False
            node = chosen
        return True

    def selectors(self, name: str) -> list[dict[str, int]]:
        """The multiplexer values that select the frames holding signal
        ``name``: one mapping per branch (``[{}]`` for a signal of every
        frame), what a stream's ``match`` says to take only those frames."""
        out: list[dict[str, int]] = []

        def walk(node: MuxNode, path: dict[str, int]) -> None:
            if name in node.signals:
                out.append(path)
                return
            for mux, branches in node.muxes:
                for value, child in branches.items():
                    walk(child, {**path, mux: value})

        walk(self._tree, {})
        return out

    def raw_keys(self, names: Sequence[str]) -> Callable[[bytes | bytearray], Hashable]:
        """:meth:`raw_key` of several signals at once: a function of a frame's
        bytes equal for two frames exactly when each signal's raw bits are
        (one signal: its key itself, else the tuple of their keys)."""
        keys = [self.raw_key(name) for name in names]
        if len(keys) == 1:
            return keys[0]
        if len(keys) == 2:
            first, second = keys
            return lambda data: (first(data), second(data))
        return lambda data: tuple(key(data) for key in keys)

    def extract(self, data: bytes | bytearray, name: str) -> float | None:
        """Physical value of one signal, or ``None`` if ``data`` is too short
        (or, multiplexed, if the signal is not in the frame ``data`` is)."""
        sig = self.signals[name]
        if sig.last_byte >= len(data):
            return None
        if name not in self._everywhere:
            return self._decode_generic(bytes(data[: self._span])).get(name)
        padded = bytes(data[: self._span]).ljust(self._span, b"\0")
        word = int.from_bytes(padded, "big") if sig.big_endian else int.from_bytes(padded, "little")
        return sig.from_raw((word >> sig.shift) & sig.mask)


def _number_text(value: float) -> str:
    """A decoded value as an error shows it: ``5``, not ``5.0``."""
    return str(int(value)) if isinstance(value, float) and value.is_integer() else repr(value)


def _subtree_signals(node: MuxNode) -> set[str]:
    """Every signal of ``node`` and of the branches under it."""
    out = set(node.signals)
    for _, branches in node.muxes:
        for child in branches.values():
            out |= _subtree_signals(child)
    return out


def _mux_tree(message: Message) -> MuxNode:
    """The message's signal tree as cantools' codec builds it: the signals of
    no multiplexer at the root; under each multiplexer signal, per value (the
    values its signals name, and those of its value table), the signals of
    that value, each of them possibly a multiplexer itself."""
    by_parent: dict[str | None, list[Signal]] = {}
    for signal in message.signals:
        by_parent.setdefault(signal.multiplexer_signal, []).append(signal)

    def node(parent: str | None, value: int | None) -> MuxNode:
        names: list[str] = []
        muxes: list[tuple[str, Mapping[int, MuxNode]]] = []
        for signal in by_parent.get(parent, []):
            if value is not None and (signal.multiplexer_ids is None
                                      or value not in signal.multiplexer_ids):
                continue
            if signal.is_multiplexer:
                values: set[int] = set()
                for child in by_parent.get(signal.name, []):
                    values.update(child.multiplexer_ids or ())
                values.update(int(k) for k in (signal.conversion.choices or {}))
                if values:
                    muxes.append((signal.name, {v: node(signal.name, v) for v in sorted(values)}))
            names.append(signal.name)
        return MuxNode(tuple(names), tuple(muxes))

    return node(None, None)


def _with_id_fields(message: Message, id_fields: Mapping[str, IdFieldSpec]) -> Message:
    """``message`` as an id-field codec reads it: the id's :data:`ID_BYTES`
    (its fields little-endian signals at their bits), then the payload (every
    signal moved :data:`ID_BYTES` bytes on: a Motorola start bit in cantools'
    sawtooth numbering moves by whole bytes alike)."""
    clash = sorted(set(id_fields) & {s.name for s in message.signals})
    if clash:
        raise DbcError(f"message {message.name}: id field {clash[0]!r} has the name of a signal of "
                       f"its payload; expected names of their own")
    signals: list[Signal] = []
    for name, spec in id_fields.items():
        choices: Any = dict(spec.names) or None
        signals.append(Signal(
            name, start=spec.lsb, length=spec.width, byte_order="little_endian",
            is_signed=spec.signed, conversion=BaseConversion.factory(
                scale=spec.scale, offset=spec.offset, choices=choices),
            minimum=spec.minimum, maximum=spec.maximum, unit=spec.unit or None))
    for signal in message.signals:
        moved = Signal(
            signal.name, start=signal.start + 8 * ID_BYTES, length=signal.length,
            byte_order=signal.byte_order, is_signed=signal.is_signed,
            conversion=signal.conversion, minimum=signal.minimum, maximum=signal.maximum,
            unit=signal.unit, is_multiplexer=signal.is_multiplexer,
            multiplexer_ids=signal.multiplexer_ids, multiplexer_signal=signal.multiplexer_signal)
        signals.append(moved)
    return Message(message.frame_id, message.name, message.length + ID_BYTES, signals,
                   is_extended_frame=message.is_extended_frame, is_fd=message.is_fd,
                   cycle_time=message.cycle_time, strict=False)


def _finite(message: Message, signal: Signal, what: str, value: float) -> float:
    if not math.isfinite(value):
        raise DbcError(f"signal {message.name}.{signal.name}: expected a finite {what}, found {value}")
    return value


def _written_as(exact: float, written: float) -> bool:
    """Whether ``written`` is ``exact`` rounded to the significant digits
    someone wrote it with (4 or more), or ``exact`` itself."""
    return written == exact or any(float(f"{exact:.{digits}g}") == written
                                   for digits in range(4, 18))


def _restates_dbc(signal: Signal, scale: float, offset: float, minimum: float,
                  maximum: float) -> bool:
    """Whether a signal range maps the signal as its DBC already does: the
    same limits, and the DBC's scale and offset those of the range rounded to
    the digits the DBC wrote them with."""
    return (signal.minimum is not None and signal.maximum is not None
            and float(signal.minimum) == minimum and float(signal.maximum) == maximum
            and _written_as(scale, float(signal.scale))
            and _written_as(offset, float(signal.offset)))


def _compile_signal(signal: Signal, message: Message, override: SignalRange | None) -> SignalCodec:
    """One signal's codec; :class:`DbcError` for what no frame can carry
    (a float that is not 32 or 64 bits, non-finite scaling or limits)."""
    message_length = message.length
    if signal.byte_order == "big_endian":
        # cantools numbers a Motorola start bit as the MSB in "sawtooth" order;
        # turn it into an MSB-first bit index of the big-endian message integer.
        msb_index = (signal.start // 8) * 8 + (7 - signal.start % 8)
        shift = 8 * message_length - (msb_index + signal.length)
        last_byte = (msb_index + signal.length - 1) // 8
        big = True
    else:
        shift = signal.start
        last_byte = (signal.start + signal.length - 1) // 8
        big = False
    is_float = bool(signal.is_float)
    if is_float and signal.length not in FLOAT_FORMATS:
        raise DbcError(f"signal {message.name}.{signal.name}: expected an IEEE float of 32 or 64 "
                       f"bits, found {signal.length} bits")
    if override is not None:
        if is_float:
            raise DbcError(f"signal range for {message.name}.{signal.name}: a signal range maps "
                           f"an integer's raw range, and this signal is an IEEE float; "
                           f"expected an integer signal")
        scale, offset = range_mapping(override, signal.length, bool(signal.is_signed))
        minimum, maximum = override.minimum, override.maximum
        if _restates_dbc(signal, scale, offset, minimum, maximum):
            # the DBC's own mapping, its scale rounded to the digits it was written with:
            # keep the DBC's numbers, so the engine sends what cantools makes of the DBC
            scale, offset = float(signal.scale), float(signal.offset)
    else:
        scale = _finite(message, signal, "scale", float(signal.scale))
        offset = _finite(message, signal, "offset", float(signal.offset))
        if is_float:
            low_raw, high_raw = -FLOAT_MAX[signal.length], FLOAT_MAX[signal.length]
        elif signal.is_signed:
            low_raw, high_raw = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
        else:
            low_raw, high_raw = 0, (1 << signal.length) - 1
        ends = (low_raw * scale + offset, high_raw * scale + offset)
        minimum = float(signal.minimum) if signal.minimum is not None else min(ends)
        maximum = float(signal.maximum) if signal.maximum is not None else max(ends)
        if minimum == maximum == 0.0:  # DBC "[0|0]" means unbounded
            minimum, maximum = min(ends), max(ends)
        if is_float:
            # beyond the float range the physical value is what the widest raw float gives
            # (a float64 scaled by more than 1 reaches the infinities: the finite range is it)
            limit = sys.float_info.max
            minimum = max(minimum, min(ends), -limit)
            maximum = min(maximum, max(ends), limit)
        _finite(message, signal, "minimum", minimum)
        _finite(message, signal, "maximum", maximum)
    choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
    return SignalCodec(
        name=signal.name,
        big_endian=big,
        shift=shift,
        length=signal.length,
        signed=bool(signal.is_signed),
        scale=scale,
        offset=offset,
        minimum=minimum,
        maximum=maximum,
        last_byte=last_byte,
        is_float=is_float,
        choices=choices,
    )


def closest_names(name: str, known: Iterable[str]) -> str:
    """``did you mean 'A' or 'B'? (N known)`` for a misspelt ``name``, else a
    short list of the known names (never all of a 216-message DBC)."""
    names = sorted(set(known))
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    if close:
        return "did you mean " + " or ".join(repr(c) for c in close) + f"? ({len(names)} known)"
    shown = ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")
    return f"known: {shown}"


def compile_message(
    db: Database, name: str, ranges: Mapping[str, SignalRange] | None = None, *, source: str = "",
    id_fields: Mapping[str, IdFieldSpec] | None = None,
) -> MessageCodec:
    """Compile DBC message ``name`` (with the fields of its id, if any: see
    :class:`MessageCodec`); raise :class:`DbcError` if it is absent."""
    try:
        message = db.get_message_by_name(name)
    except KeyError:
        raise DbcError(f"expected a message of the DBC, found {name!r}; "
                       f"{closest_names(name, (m.name for m in db.messages))}",
                       file=source or None) from None
    flaw = message_flaw(message)
    if flaw is not None:
        raise DbcError(f"message {name}: expected a layout whose signals each have bits of their "
                       f"own inside the message, found: {flaw} (the DBC's other messages are "
                       f"usable)", file=source or None)
    key = (name, tuple(sorted((n, r.minimum, r.maximum) for n, r in (ranges or {}).items())),
           tuple((n, f.model_dump_json()) for n, f in (id_fields or {}).items()))
    with _COMPILED_LOCK:
        per_db = _COMPILED.setdefault(db, {})
        codec = per_db.get(key)
    if codec is not None:
        return codec
    try:
        codec = MessageCodec(message, ranges or {}, id_fields)
    except DbcError as exc:
        raise exc.located(file=source or None) from None
    with _COMPILED_LOCK:
        return per_db.setdefault(key, codec)


_COMPILED: weakref.WeakKeyDictionary[Database, dict[Hashable, MessageCodec]] = \
    weakref.WeakKeyDictionary()
"""The codecs compiled of each loaded DBC, by message and signal ranges:
devices of one type (and their simulated side) share them, as they share the
parsed DBC (:func:`canplug.dbc.load_dbc`). A codec is immutable once made,
but for caches of what it generates; 10,000 devices of a few types compile a
few codecs, not 10,000 (``canplug check`` on them took 70 s)."""
_COMPILED_LOCK = threading.Lock()
