"""Wire-id checks of a configuration's devices: every wire id on a bus
belongs to one device (payload-routed replies of one DBC message excepted, each
node once), and no device's ids fall on another device's messages at that
device's node id. ``CanSystem`` runs them when it is built, so ``canplug
check`` refuses what ``run`` would."""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

from canplug.device import Device
from canplug.device_parts import Route
from canplug.device_type import DeviceType
from canplug.errors import ConfigError

__all__ = ["check_wire_ids"]


@dataclass(frozen=True, slots=True)
class _WireUse:
    """Who uses one wire id of a bus (the first device that does)."""

    device: str
    message: str
    index: int
    share_key: tuple[str, str, str] | None  # (DBC, message, node signal) if payload-routed
    node_reading: Hashable = None  # how the node id is read from a payload-routed frame


def _share_key(device: Device, message: str) -> tuple[str, str, str] | None:
    """What devices sharing one payload-routed wire id have in common."""
    addressing = device.addressing_of(message)
    if addressing is None or addressing.scheme != "payload" or addressing.signal is None:
        return None
    return (str(device.device_type.spec.dbc), message, addressing.signal)


def _node_reading(device: Device, route: Route) -> Hashable:
    """How ``device`` reads the node id of a frame on its shared ``route``:
    its device type's own ``node_id_of``, or the node signal's bit field and
    linear map (a device type's signal range on the node signal changes it).
    Every device on one shared wire id must read it alike, as one router
    reads it for all of them."""
    own = type(device.device_type).node_id_of
    if own is not DeviceType.node_id_of:
        return own
    assert route.node_signal is not None
    sig = route.codec.signals[route.node_signal]
    return (sig.shift, sig.length, sig.big_endian, sig.signed, sig.is_float, sig.scale, sig.offset)


def check_wire_ids(devices: Sequence[Device]) -> None:
    """Raise :class:`ConfigError` (at the later device's ``node_id``) for two
    devices on one wire id of a bus, a payload-routed node id twice, or
    address spaces that overlap."""
    uses: dict[tuple[str, int], _WireUse] = {}
    payload_nodes: dict[tuple[str, int, int], str] = {}
    for index, device in enumerate(devices):
        for route in device.routes():
            key = (device.bus, route.key)
            # Payload-routed replies of one DBC message share a wire id by design.
            shared = _share_key(device, route.codec.name) if route.shared else None
            reading = _node_reading(device, route) if route.shared else None
            use = _WireUse(device.name, route.codec.name, index, shared, reading)
            other = uses.get(key)
            if other is None:
                uses[key] = use
            elif shared is not None and other.share_key == shared and other.node_reading != reading:
                raise ConfigError(
                    f"devices {other.device!r} and {device.name!r} share wire id "
                    f"0x{route.wire_id:X} ({use.message}) but read the node id differently "
                    f"(device type {device.device_type.name!r} has its own node_id_of or a signal "
                    f"range on {route.node_signal!r}); expected every device on a shared wire id "
                    f"to read it alike (bus {device.bus})",
                    key_path=f"devices[{index}].type",
                )
            elif shared is None or other.share_key != shared:
                raise ConfigError(
                    f"wire id 0x{route.wire_id:X} collision: device {other.device!r} message "
                    f"{other.message} and device {device.name!r} message {use.message}; "
                    f"expected every wire id on a bus to belong to one device (bus {device.bus})",
                    key_path=f"devices[{index}].node_id",
                )
            if route.shared:
                node_key = (*key, device.node_id)
                first = payload_nodes.get(node_key)
                if first is not None:
                    raise ConfigError(
                        f"duplicate node id {device.node_id}: devices {first!r} and "
                        f"{device.name!r} both reply on wire id 0x{route.wire_id:X} "
                        f"with {route.node_signal}={device.node_id}",
                        key_path=f"devices[{index}].node_id",
                    )
                payload_nodes[node_key] = device.name
    _check_address_spaces(devices, uses)

def _check_address_spaces(devices: Sequence[Device],
                          uses: dict[tuple[str, int], _WireUse]) -> None:
    """A wire id a device uses must not be the id of any message of another
    device of its bus at that device's node id, used or not: two devices
    whose addressing overlaps (one message left on ``offset`` while the rest
    use ``shift``) put one's setpoints on the other's ids."""
    for index, device in enumerate(devices):
        for key, message in device.claimed_ids.items():
            use = uses.get((device.bus, key))
            if use is None or use.device == device.name:
                continue
            if use.share_key is not None and use.share_key == _share_key(device, message):
                continue  # both receive one payload-routed message
            later = max(index, use.index)
            wire = key & 0x1FFFFFFF
            raise ConfigError(
                f"wire id 0x{wire:X} of device {use.device!r} (message {use.message}) is also "
                f"the id of device {device.name!r}'s message {message} at its node id "
                f"{device.node_id}{'' if message in device.device_type.spec.messages_used() else ' (a message of its DBC the device type does not use)'}: "
                f"expected the devices' address spaces not to overlap (check the addressing "
                f"of {use.message} and the node ids; bus {device.bus})",
                key_path=f"devices[{later}].node_id",
            )
