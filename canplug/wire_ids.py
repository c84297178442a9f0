"""Wire-id checks of a configuration's devices: every wire id on a bus
belongs to one device (payload-routed replies of one DBC message excepted, each
node once), and no device's ids fall on another device's messages at that
device's node id. A message with data in its id (id fields) owns every id
whose other bits are its address (masked routing): it must not share one
with another route, exact or masked. ``CanSystem`` runs them when it is
built, so ``canplug check`` refuses what ``run`` would."""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass

from canplug.device import Device
from canplug.device_parts import ROUTE_KEY_BITS, Route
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


@dataclass(frozen=True, slots=True)
class _MaskedUse:
    """A route with data in its id: the ids whose bits under ``mask`` are
    ``key`` are its (route keys)."""

    key: int
    mask: int
    use: _WireUse

    def describe(self) -> str:
        """``0x2000003FD (data bits 0xFF0000 masked)``."""
        data = ~self.mask & 0x1FFFFFFF
        return f"0x{self.key & 0x1FFFFFFF:X} (its data bits 0x{data:X} any)"


def _masked_overlap(a_key: int, a_mask: int, b_key: int, b_mask: int) -> bool:
    """Whether an id exists that both masked address sets hold."""
    common = a_mask & b_mask
    return (a_key & common) == (b_key & common)


def check_wire_ids(devices: Sequence[Device]) -> None:
    """Raise :class:`ConfigError` (at the later device's ``node_id``) for two
    devices on one wire id of a bus, a payload-routed node id twice, or
    address spaces that overlap."""
    uses: dict[tuple[str, int], _WireUse] = {}
    masked: dict[str, list[_MaskedUse]] = {}
    payload_nodes: dict[tuple[str, int, int], str] = {}
    for index, device in enumerate(devices):
        for route in device.routes():
            if route.free_mask:
                _add_masked(masked.setdefault(device.bus, []), device, index, route)
                continue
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
    _check_masked(devices, uses, masked)
    _check_address_spaces(devices, uses)
    _check_masked_spaces(devices, uses, masked)


def _add_masked(known: list[_MaskedUse], device: Device, index: int, route: Route) -> None:
    """Record a masked route (judged against the others by :func:`_check_masked`)."""
    known.append(_MaskedUse(route.key, route.key_mask,
                            _WireUse(device.name, route.codec.name, index, None)))


def _overlaps(first: Sequence[_MaskedUse], second: Sequence[_MaskedUse],
              ) -> Iterator[tuple[_MaskedUse, _MaskedUse]]:
    """Pairs of ``first`` and ``second`` (each of them of one mask) that hold
    a common id; of one list (the same object), its own pairs. Keyed look-ups,
    never every pair: a common id exists exactly when the keys agree on the
    bits both masks keep."""
    if not first or not second:
        return
    common = first[0].mask & second[0].mask
    seen: dict[int, _MaskedUse] = {}
    for use in first:
        key = use.key & common
        if second is first and key in seen:
            yield seen[key], use
        seen.setdefault(key, use)
    if second is not first:
        for use in second:
            hit = seen.get(use.key & common)
            if hit is not None:
                yield hit, use


def _groups(known: Sequence[_MaskedUse]) -> list[list[_MaskedUse]]:
    """Masked uses grouped by their mask."""
    out: dict[int, list[_MaskedUse]] = {}
    for use in known:
        out.setdefault(use.mask, []).append(use)
    return list(out.values())


def _check_masked(devices: Sequence[Device], uses: dict[tuple[str, int], _WireUse],
                  masked: dict[str, list[_MaskedUse]]) -> None:
    """No two masked routes of a bus hold a common id, and no exact wire id
    of a bus is one a masked route of it holds."""
    for bus, known in masked.items():
        groups = _groups(known)
        for i, first in enumerate(groups):
            for second in groups[i:]:
                for one, other in _overlaps(first, second):
                    a, b = sorted((one, other), key=lambda u: u.use.index)
                    raise ConfigError(
                        f"wire id collision: device {a.use.device!r} message {a.use.message} "
                        f"(wire id {a.describe()}) and device {b.use.device!r} message "
                        f"{b.use.message} (wire id {b.describe()}) can carry the same id; "
                        f"expected every wire id on a bus to belong to one device (check their "
                        f"id fields and node ids; bus {bus})",
                        key_path=f"devices[{b.use.index}].node_id")
        for group in groups:
            mask = group[0].mask
            table = {use.key: use for use in group}
            for (use_bus, key), use in uses.items():
                hit = table.get(key & mask) if use_bus == bus else None
                if hit is None:
                    continue
                later = max(use.index, hit.use.index)
                raise ConfigError(
                    f"wire id 0x{key & 0x1FFFFFFF:X} collision: device {use.device!r} message "
                    f"{use.message} and device {hit.use.device!r} message {hit.use.message} "
                    f"(wire id {hit.describe()}); expected every wire id on a bus to belong to "
                    f"one device (bus {bus})", key_path=f"devices[{later}].node_id")


def _check_masked_spaces(devices: Sequence[Device], uses: dict[tuple[str, int], _WireUse],
                         masked: dict[str, list[_MaskedUse]]) -> None:
    """The address spaces of :func:`_check_address_spaces`, with masked ids:
    a device's message with data in its id (used or not) must not hold an id
    another device uses, exact or masked, and its exact ids must not be
    another's masked ones."""
    groups = {bus: _groups(known) for bus, known in masked.items()}
    # masked routes of one mask never share a key across devices (refused before)
    tables = {bus: [(g[0].mask, {u.key: u for u in g}) for g in bus_groups]
              for bus, bus_groups in groups.items()}
    exact: dict[str, list[tuple[int, _WireUse]]] = {}
    for (bus, key), use in uses.items():
        exact.setdefault(bus, []).append((key, use))
    by_mask: dict[tuple[str, int], dict[int, list[_WireUse]]] = {}  # exact uses under a mask
    commons: dict[tuple[str, int, int], dict[int, list[_MaskedUse]]] = {}  # masked, under two
    for index, device in enumerate(devices):
        bus_groups = groups.get(device.bus, [])
        for key, message in device.claimed_ids.items():
            for mask, table in tables.get(device.bus, ()):
                hit = table.get(key & mask)
                if hit is not None and hit.use.device != device.name:
                    _space_error(device, index, key, message, hit.use)
        for key, mask, message in device.claimed_masked:
            for group in bus_groups:
                common = group[0].mask & mask
                held = commons.get((device.bus, group[0].mask, mask))
                if held is None:
                    held = commons[(device.bus, group[0].mask, mask)] = {}
                    for masked_use in group:
                        held.setdefault(masked_use.key & common, []).append(masked_use)
                for held_use in held.get(key & common, ()):
                    if held_use.use.device != device.name:
                        _space_error(device, index, key, message, held_use.use)
            under = by_mask.get((device.bus, mask))
            if under is None:
                under = by_mask[(device.bus, mask)] = {}
                for used, use in exact.get(device.bus, ()):
                    under.setdefault(used & mask, []).append(use)
            for found in under.get(key, ()):
                if found.device != device.name:
                    _space_error(device, index, key, message, found)


def _space_error(device: Device, index: int, key: int, message: str, use: _WireUse) -> None:
    later = max(index, use.index)
    raise ConfigError(
        f"wire id 0x{key & 0x1FFFFFFF:X} of device {use.device!r} (message {use.message}) falls "
        f"among the ids of device {device.name!r}'s message {message} at its node id "
        f"{device.node_id}: expected the devices' address spaces not to overlap (check the "
        f"addressing and id fields of {use.message} and the node ids; bus {device.bus})",
        key_path=f"devices[{later}].node_id")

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
