"""One DBC signal compiled to shifts and a linear map (:class:`SignalCodec`):
the input of the code generator (:mod:`canplug.codegen`) and a part of every
message codec (:mod:`canplug.codec`). It imports neither: the generator
reads it, the message codec builds it, from cantools' signals."""

from __future__ import annotations

import struct
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from canplug.device_type_spec import SignalRange

__all__ = ["SignalCodec", "range_mapping", "exact_int", "exact_raw", "FLOAT_FORMATS", "FLOAT_MAX",
           "ID_BYTES"]

ID_BYTES = 4
"""The bytes of the arbitration id (little-endian) before the payload in
what the codec of a message with id fields reads and writes (see
:class:`canplug.codec.MessageCodec`)."""


_EXACT_INT_BITS = 53  # beyond, a float cannot hold every integer


def exact_int(sig: SignalCodec) -> bool:
    """Whether the signal decodes to an exact int (as cantools does): integer
    scale and offset, and values a float cannot always hold."""
    return (not sig.is_float and float(sig.scale).is_integer() and float(sig.offset).is_integer()
            and abs(sig.scale) * 2.0 ** sig.length + abs(sig.offset) > 2.0 ** _EXACT_INT_BITS)


def exact_raw(value: float, offset: int, scale: int) -> int:
    """cantools' raw value of a field of integer scale and offset: the exact
    quotient when it divides, else rounded."""
    quotient, remainder = divmod(value - offset, scale)
    return int(quotient) if remainder == 0 else round((value - offset) / scale)


FLOAT_FORMATS = {32: "<f", 64: "<d"}


FLOAT_MAX = {32: 3.4028234663852886e38, 64: sys.float_info.max}
"""The largest finite IEEE value of each width: a float signal's raw range."""


@dataclass(frozen=True, slots=True)
class SignalCodec:
    """One signal compiled to shifts and a linear map.

    ``shift`` is the position of the signal's least significant bit in the
    message read as one integer: little-endian bytes for Intel signals,
    big-endian bytes for Motorola signals (``big_endian``). An IEEE float
    signal (``is_float``, 32 or 64 bits) is the same bit field holding the
    float's bit pattern, turned into a number with ``struct``; its raw range is
    every finite float of its width. ``choices`` is the DBC value table
    (``VAL_``): raw value -> name.
    """

    name: str
    big_endian: bool
    shift: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    last_byte: int
    is_float: bool = False
    choices: Mapping[int, str] = field(default_factory=dict)
    # derived from length, signed and is_float, stored because the hot path reads them
    mask: int = 0
    raw_low: float = 0
    raw_high: float = 0
    sign_bit: int = 0
    float_format: str = ""
    choices_beyond: frozenset[int] = frozenset()
    """Raw values of the value table whose physical values lie outside
    [minimum, maximum] (a "signal not available" 0xFF): sent as they are,
    not clamped, as cantools' strict encode skips its range check for them."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: derived fields are filled in once, here
        set_(self, "mask", (1 << self.length) - 1)
        if self.is_float:
            set_(self, "float_format", FLOAT_FORMATS[self.length])
            set_(self, "raw_low", -FLOAT_MAX[self.length])
            set_(self, "raw_high", FLOAT_MAX[self.length])
            return
        set_(self, "raw_low", -(1 << (self.length - 1)) if self.signed else 0)
        set_(self, "raw_high", (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1)
        set_(self, "sign_bit", 1 << (self.length - 1) if self.signed else 0)
        set_(self, "choices_beyond", frozenset(
            raw for raw in self.choices
            if self.raw_low <= raw <= self.raw_high
            and not self.minimum <= raw * self.scale + self.offset <= self.maximum))

    @property
    def encodable(self) -> bool:
        """Whether a physical value can be turned into a raw one (scale not 0)."""
        return self.scale != 0

    def to_raw(self, value: float) -> tuple[int, bool]:
        """Clamp ``value`` to [minimum, maximum] and to what the bit field holds;
        return the raw bit field (rounded for integers, the IEEE bit pattern
        for floats) and whether anything was clamped."""
        clamped = False
        if value < self.minimum or value > self.maximum:
            if self.choices_beyond:
                raw = self._rounded(value)
                if raw in self.choices_beyond:
                    return raw, False  # a value of the table beyond the limits: as it is
            value, clamped = (self.minimum, True) if value < self.minimum else (self.maximum, True)
        if self.is_float:
            number = (value - self.offset) / self.scale
            if number < self.raw_low:
                number, clamped = self.raw_low, True
            elif number > self.raw_high:
                number, clamped = self.raw_high, True
            return int.from_bytes(struct.pack(self.float_format, number), "little"), clamped
        raw = self._rounded(value)
        if raw < self.raw_low:
            return int(self.raw_low), True
        if raw > self.raw_high:
            return int(self.raw_high), True
        return raw, clamped

    def _rounded(self, value: float) -> int:
        """The raw integer of an integer signal's physical ``value``, unclamped:
        exact for a wide field of integer scale and offset, as cantools does."""
        if exact_int(self):
            return exact_raw(value, int(self.offset), int(self.scale))
        return round((value - self.offset) / self.scale)

    def from_raw(self, raw: int) -> float:
        """Physical value of a raw bit field (unsigned, as read from the frame)."""
        if self.is_float:
            number: float = struct.unpack(self.float_format, raw.to_bytes(self.length // 8, "little"))[0]
            return number * self.scale + self.offset
        if raw & self.sign_bit:
            raw -= 1 << self.length
        if exact_int(self):  # as cantools gives it: a float cannot hold every such integer
            return raw * int(self.scale) + int(self.offset)
        return raw * self.scale + self.offset


def range_mapping(rng: SignalRange, length: int, signed: bool) -> tuple[float, float]:
    """The scale and offset of a signal range over a ``length``-bit field:
    the lowest raw value (0, or ``-2**(length-1)`` when ``signed``) is
    ``rng.minimum``, the highest is ``rng.maximum`` (the MIT-protocol
    convention)."""
    scale = (rng.maximum - rng.minimum) / ((1 << length) - 1)
    offset = rng.minimum + (scale * (1 << (length - 1)) if signed else 0.0)
    return scale, offset
