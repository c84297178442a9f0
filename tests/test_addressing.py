"""Addressing schemes: node id + DBC id -> wire id, and their spec validation."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from canplug import AddressingSpec, CanSystem, ConfigError, Registry, load_config_text
from canplug.addressing import MAX_EXTENDED_ID, MAX_STANDARD_ID, is_shared, wire_id


def test_fixed_uses_the_dbc_id_for_every_node() -> None:
    spec = AddressingSpec(scheme="fixed")
    assert wire_id(spec, 0x123, 1, extended=False) == 0x123
    assert wire_id(spec, 0x123, 7, extended=False) == 0x123
    assert not is_shared(spec)


def test_fixed_with_wire_id_override() -> None:
    spec = AddressingSpec(scheme="fixed", wire_id=0x456)
    assert wire_id(spec, 0x123, 3, extended=False) == 0x456


def test_offset_without_base_adds_node_to_dbc_id() -> None:
    spec = AddressingSpec(scheme="offset")
    assert wire_id(spec, 0x140, 0, extended=False) == 0x140
    assert wire_id(spec, 0x140, 5, extended=False) == 0x145


def test_offset_with_base_ignores_the_dbc_id() -> None:
    # MIT command: the DBC id is node 1's (1), the wire id is base 0 + node.
    spec = AddressingSpec(scheme="offset", base=0)
    assert wire_id(spec, 1, 1, extended=False) == 1
    assert wire_id(spec, 1, 4, extended=False) == 4
    base_100 = AddressingSpec(scheme="offset", base=0x100)
    assert wire_id(base_100, 1, 4, extended=False) == 0x104


def test_shift_odrive_style() -> None:
    spec = AddressingSpec(scheme="shift", shift=5)
    assert wire_id(spec, 0x0C, 3, extended=False) == 0x6C
    assert wire_id(spec, 0x0C, 0, extended=False) == 0x0C
    assert wire_id(spec, 0x01, 0x3F, extended=False) == (0x3F << 5) | 0x01 == 0x7E1


def test_shift_rejects_a_dbc_id_wider_than_the_shift() -> None:
    # With shift 5 the DBC id must fit in 5 bits; 0x2C would OR into the node
    # field, so node 1 and node 0 would both send 0x2C (silent aliasing).
    spec = AddressingSpec(scheme="shift", shift=5)
    with pytest.raises(ConfigError, match="0x2C"):
        wire_id(spec, 0x2C, 1, extended=False)


def test_payload_shares_one_wire_id() -> None:
    spec = AddressingSpec(scheme="payload", signal="driver_id")
    assert is_shared(spec)
    assert wire_id(spec, 0, 1, extended=False) == 0
    assert wire_id(spec, 0, 9, extended=False) == 0


def test_payload_with_wire_id_override() -> None:
    spec = AddressingSpec(scheme="payload", signal="driver_id", wire_id=0x7F0)
    assert wire_id(spec, 0, 1, extended=False) == 0x7F0
    assert wire_id(spec, 0, 2, extended=False) == 0x7F0


def test_largest_standard_id_is_accepted() -> None:
    spec = AddressingSpec(scheme="offset", base=0x700)
    assert wire_id(spec, 0, 0xFF, extended=False) == MAX_STANDARD_ID == 0x7FF


def test_too_large_standard_id_raises_config_error() -> None:
    spec = AddressingSpec(scheme="offset", base=0x700)
    with pytest.raises(ConfigError) as info:
        wire_id(spec, 0, 0x100, extended=False)
    text = str(info.value)
    assert "addressing 'offset'" in text
    assert "node id 256" in text
    assert "0x800" in text
    assert "0x7FF" in text
    assert "11-bit" in text


def test_too_large_shifted_id_raises_config_error() -> None:
    spec = AddressingSpec(scheme="shift", shift=5)
    with pytest.raises(ConfigError, match=r"node id 64 gives wire id 0x80C.*11-bit"):
        wire_id(spec, 0x0C, 64, extended=False)


def test_same_id_fits_when_extended() -> None:
    spec = AddressingSpec(scheme="shift", shift=5)
    assert wire_id(spec, 0x0C, 64, extended=True) == 0x80C
    top = AddressingSpec(scheme="offset", base=MAX_EXTENDED_ID - 1)
    assert wire_id(top, 0, 1, extended=True) == MAX_EXTENDED_ID
    with pytest.raises(ConfigError, match=r"0x20000000, expected at most 0x1FFFFFFF for a 29-bit id"):
        wire_id(top, 0, 2, extended=True)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scheme": "payload"}, "scheme 'payload' needs 'signal'"),
        ({"scheme": "fixed", "signal": "driver_id"}, "'signal' is only for scheme 'payload', not 'fixed'"),
        ({"scheme": "offset", "wire_id": 5}, "scheme 'offset' takes 'base', not 'wire_id'"),
        ({"scheme": "fixed", "base": 5}, "'base' is only for scheme 'offset', not 'fixed'"),
        ({"scheme": "shift"}, "scheme 'shift' needs 'shift'"),
        ({"scheme": "offset", "shift": 5}, "scheme 'shift' needs 'shift' (bits), and only it takes one"),
        ({"scheme": "shift", "shift": 5, "wire_id": 1}, "scheme 'shift' takes 'shift', not 'wire_id'"),
        ({"scheme": "shift", "shift": 0}, "greater than or equal to 1"),
        ({"scheme": "shift", "shift": 29}, "less than or equal to 28"),
        ({"scheme": "offset", "base": -1}, "greater than or equal to 0"),
        ({"scheme": "fixed", "wire_id": 0x2000_0000}, "less than or equal to 536870911"),
        ({"scheme": "broadcast"}, "Input should be 'fixed', 'offset', 'shift', 'field' or 'payload'"),
        ({"scheme": "fixed", "bogus": 1}, "Extra inputs are not permitted"),
    ],
)
def test_addressing_spec_rejects(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError) as info:
        AddressingSpec.model_validate(kwargs)
    assert message in str(info.value)


# ---- the node-id field each scheme reports (issue 20, item 2) -------------------------------

from canplug.addressing import NodeIdField, PayloadSignal, node_id_field  # noqa: E402


def test_each_scheme_reports_the_field_that_carries_the_node_id() -> None:
    offset = AddressingSpec(scheme="offset")
    room = node_id_field(offset, 0x100, extended=False)  # the next message does not bound it
    assert room is not None and (room.low, room.high) == (0, 0x6FF)
    top = node_id_field(offset, 0x700, extended=False)
    assert top is not None and top.high == 0xFF  # up to 0x7FF
    wide = node_id_field(offset, 0x700, extended=True)
    assert wide is not None and wide.high == 0x1FFF_FFFF - 0x700
    shift = node_id_field(AddressingSpec(scheme="shift", shift=5), 0x0C, extended=False)
    assert shift is not None and (shift.low, shift.high) == (0, 63)
    assert "6 id bits above bit 4" in shift.where
    assert node_id_field(AddressingSpec(scheme="fixed"), 0x10, extended=False) is None
    eight = PayloadSignal("driver_id", 8, False, False, 1.0, 0.0)
    payload = node_id_field(AddressingSpec(scheme="payload", signal="driver_id"), 0, extended=False,
                            signal=eight)
    assert payload is not None and payload.carries(255) and not payload.carries(256)


def test_a_payload_field_follows_its_signals_sign_scale_and_offset() -> None:
    spec = AddressingSpec(scheme="payload", signal="n")
    signed = node_id_field(spec, 0, extended=False, signal=PayloadSignal("n", 4, True, False, 1, 0))
    assert signed is not None and signed.carries(7) and not signed.carries(8)
    stepped = node_id_field(spec, 0, extended=False, signal=PayloadSignal("n", 8, False, False, 2, 1))
    assert stepped is not None and stepped.carries(1) and stepped.carries(511)
    assert not stepped.carries(2) and not stepped.carries(513)
    assert stepped.values == "1 to 511 in steps of 2"
    floating = node_id_field(spec, 0, extended=False, signal=PayloadSignal("n", 32, False, True, 1, 0))
    assert floating is not None and floating.carries(1 << 20) and not floating.carries((1 << 24) + 2)


def test_a_new_scheme_only_says_its_own_field() -> None:
    """What issue 22's id bit field will report: its width, nothing else."""
    field = NodeIdField(0, (1 << 7) - 1, "the 7-bit node field at bit 8 of the 29-bit id")
    assert field.carries(127) and not field.carries(128) and field.values == "0 to 127"


@pytest.mark.parametrize(("type_name", "node", "carried"), [
    ("cubemars_ak80_9", 256, "0 to 255"),   # the reply's 8-bit payload node signal
])
def test_a_node_id_a_message_cannot_carry_is_refused(registry: Registry, type_name: str, node: int,
                                                     carried: str) -> None:
    text = f"devices:\n  - {{name: d, type: {type_name}, node_id: {node}}}\n"
    with pytest.raises(ConfigError) as info:
        CanSystem(load_config_text(text), registry.device_types, watchdog_thread=False)
    assert info.value.key_path == "devices[0].node_id"
    assert f"expected a node id {carried}, found {node}: message " in str(info.value)
    below = text.replace(f"node_id: {node}", f"node_id: {node - 1}")
    CanSystem(load_config_text(below), registry.device_types, watchdog_thread=False)  # fits
