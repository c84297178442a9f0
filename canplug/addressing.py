"""Addressing schemes: how a node id turns a DBC message id into a wire id,
and which node ids each can carry.

One DBC describes a device type once; addressing lets it serve any number of
devices at different node ids without copying it. Each scheme reports, per
message, the field that carries the node id (:func:`node_id_field`): a
node id that field cannot hold is never heard (an 8-bit payload node signal
and node 256: the replies say 0, another device's), so a configuration is
refused for it. A new scheme only has to say its own field.
"""

from __future__ import annotations

from dataclasses import dataclass

from canplug.errors import ConfigError
from canplug.device_type_spec import AddressingSpec

__all__ = ["wire_id", "is_shared", "node_bits", "MAX_STANDARD_ID", "MAX_EXTENDED_ID",
           "NodeIdField", "PayloadSignal", "node_id_field"]

MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFF_FFFF


def wire_id(spec: AddressingSpec, dbc_id: int, node_id: int, *, extended: bool) -> int:
    """Return the wire id of DBC message ``dbc_id`` for ``node_id`` under ``device_type``.

    Raises :class:`ConfigError` when the result does not fit the id width.
    """
    if spec.scheme == "offset":
        result = (dbc_id if spec.base is None else spec.base) + node_id
    elif spec.scheme == "shift":
        assert spec.shift is not None  # guaranteed by AddressingSpec
        if dbc_id >> spec.shift:
            raise ConfigError(
                f"addressing 'shift': DBC id 0x{dbc_id:X} does not fit in the low {spec.shift} "
                f"bits (expected at most 0x{(1 << spec.shift) - 1:X}); node ids would alias"
            )
        result = (node_id << spec.shift) | dbc_id
    elif spec.scheme == "field":
        assert spec.lsb is not None and spec.width is not None  # guaranteed by AddressingSpec
        top = spec.lsb + spec.width - 1
        field = ((1 << spec.width) - 1) << spec.lsb
        if node_id >> spec.width:
            raise ConfigError(
                f"addressing 'field': node id {node_id} does not fit the {spec.width}-bit node "
                f"id field (bits {top}..{spec.lsb}); expected 0..{(1 << spec.width) - 1}")
        # the DBC's bits there are a placeholder (J1939 DBCs write a source address)
        dbc_id &= ~field
        result = dbc_id | (node_id << spec.lsb)
    else:  # fixed and payload: one wire id for every device of the type
        result = dbc_id if spec.wire_id is None else spec.wire_id
    limit = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
    if result > limit:
        width = "29" if extended else "11"
        raise ConfigError(
            f"addressing {spec.scheme!r}: node id {node_id} gives wire id 0x{result:X}, "
            f"expected at most 0x{limit:X} for {'an' if width == '11' else 'a'} {width}-bit id"
        )
    return result


def is_shared(spec: AddressingSpec) -> bool:
    """Whether all devices of a type receive on one wire id (routed by payload)."""
    return spec.scheme == "payload"


def node_bits(spec: AddressingSpec, *, extended: bool) -> tuple[int, int] | None:
    """The bits of the wire id that carry the node id, as ``(lsb, width)``:
    ``field``'s own, ``shift``'s bits above the DBC id (up to the id's 11 or
    29 bits); ``None`` for the schemes that put it in no bit field of its
    own (``offset`` adds it, ``fixed`` and ``payload`` keep the id)."""
    if spec.scheme == "field":
        assert spec.lsb is not None and spec.width is not None
        return spec.lsb, spec.width
    if spec.scheme == "shift":
        assert spec.shift is not None
        return spec.shift, max(0, (29 if extended else 11) - spec.shift)
    return None


@dataclass(frozen=True)
class NodeIdField:
    """Which node ids one message's addressing can carry: ``offset + scale *
    raw`` for each integer ``raw`` in ``low..high`` (for an IEEE float signal,
    ``integral`` false: any value of that magnitude that is a whole node id).
    ``where`` says what the field is, for an error: ``the 8-bit payload signal
    driver_id``, ``the 6 id bits above bit 5``."""

    low: int
    high: int
    where: str
    scale: float = 1.0
    offset: float = 0.0
    integral: bool = True
    at_least: float | None = None
    """The least node id a payload signal's declared range allows (its DBC minimum)."""
    at_most: float | None = None
    """The most one allows (its DBC maximum): an encoder clamps to it."""

    def carries(self, node_id: int) -> bool:
        """Whether ``node_id`` is one of the values the field holds exactly."""
        if self.at_least is not None and node_id < self.at_least:
            return False
        if self.at_most is not None and node_id > self.at_most:
            return False
        if self.scale == 0:  # a signal of scale 0 holds its offset only
            return node_id == self.offset
        raw = (node_id - self.offset) / self.scale
        if self.integral:
            whole = round(raw)
            if abs(raw - whole) > 1e-9 * max(1.0, abs(raw)):
                return False
            raw = whole
        return self.low <= raw <= self.high

    @property
    def values(self) -> str:
        """The node ids it carries, for people: ``0 to 255``, ``0 to 510 in steps of 2``."""
        first = self.offset + self.scale * self.low
        last = self.offset + self.scale * self.high
        first, last = min(first, last), max(first, last)
        if self.at_least is not None:
            first = max(first, self.at_least)
        if self.at_most is not None:
            last = min(last, self.at_most)
        text = f"{first:.10g} to {last:.10g}"
        if self.integral and abs(self.scale) != 1:
            text += f" in steps of {abs(self.scale):.10g}"
        return text


@dataclass(frozen=True)
class PayloadSignal:
    """The payload signal that carries a node id, as its codec reads it
    (with the signal ranges that apply)."""

    name: str
    length: int
    signed: bool
    is_float: bool
    scale: float
    offset: float
    minimum: float | None = None
    """Its declared range (the DBC's ``[min|max]``), if any."""
    maximum: float | None = None


def node_id_field(spec: AddressingSpec, dbc_id: int, *, extended: bool,
                  signal: PayloadSignal | None = None) -> NodeIdField | None:
    """The field that carries the node id of DBC message ``dbc_id`` under
    ``spec``, or ``None`` when the scheme carries none (``fixed``: one wire id
    for one device).

    - ``offset``: the node ids from ``base`` up to the id width's limit. A
      node id past the type's next message on the wire is carried too: on a
      bus with one such device its ids are its own; two devices whose ids
      overlap that way are refused by the wire-id checks, which know both;
    - ``shift``: the id bits above the ``shift`` low bits (11 or 29 in all);
    - ``field``: its ``width`` bits from ``lsb`` (within the id's width);
    - ``payload``: the value range of ``signal``, the DBC signal holding the
      node id (its width, sign, scale and offset)."""
    limit = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
    width = 29 if extended else 11
    if spec.scheme == "offset":
        base = dbc_id if spec.base is None else spec.base
        return NodeIdField(0, max(0, limit - base), f"the room offset addressing from 0x{base:X} "
                           f"leaves below the {width}-bit id limit 0x{limit:X}")
    if spec.scheme == "shift":
        assert spec.shift is not None  # guaranteed by AddressingSpec
        bits = max(0, width - spec.shift)
        return NodeIdField(0, (1 << bits) - 1, f"the {bits} id bits above bit {spec.shift - 1} "
                           f"of the {width}-bit id")
    if spec.scheme == "field":
        assert spec.lsb is not None and spec.width is not None  # guaranteed by AddressingSpec
        bits = max(0, min(spec.width, width - spec.lsb))
        return NodeIdField(0, (1 << bits) - 1, f"the {bits}-bit node id field (bits "
                           f"{spec.lsb + bits - 1}..{spec.lsb}) of the {width}-bit id")
    if spec.scheme == "payload" and signal is not None:
        if signal.is_float:
            exact = 1 << (24 if signal.length == 32 else 53)  # whole numbers a float holds exactly
            return NodeIdField(-exact, exact, f"the {signal.length}-bit float payload signal "
                               f"{signal.name}", signal.scale, signal.offset, integral=False,
                               at_least=signal.minimum, at_most=signal.maximum)
        if signal.signed:
            low, high = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
        else:
            low, high = 0, (1 << signal.length) - 1
        mapping = "" if (signal.scale, signal.offset) == (1, 0) else \
            f" (scale {signal.scale:.10g}, offset {signal.offset:.10g})"
        ends = sorted((signal.offset + signal.scale * low, signal.offset + signal.scale * high))
        narrower = ((signal.minimum is not None and signal.minimum > ends[0])
                    or (signal.maximum is not None and signal.maximum < ends[1]))
        declared = (f", declared {signal.minimum:.10g} to {signal.maximum:.10g}" if narrower
                    else "")  # said only when the DBC's range is narrower than its bits
        return NodeIdField(low, high, f"the {signal.length}-bit "
                           f"{'signed ' if signal.signed else ''}payload signal "
                           f"{signal.name}{mapping}{declared}", signal.scale, signal.offset,
                           at_least=signal.minimum, at_most=signal.maximum)
    return None
