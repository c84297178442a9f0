"""Addressing schemes: how a node id turns a DBC message id into a wire id.

One DBC describes a device type once; addressing lets it serve any number of
devices at different node ids without copying it.
"""

from __future__ import annotations

from canplug.errors import ConfigError
from canplug.device_type_spec import AddressingSpec

__all__ = ["wire_id", "is_shared", "node_bits", "MAX_STANDARD_ID", "MAX_EXTENDED_ID"]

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
            f"expected at most 0x{limit:X} for a {width}-bit id"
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
