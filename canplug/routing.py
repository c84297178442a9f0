"""The receive router: which handler each received frame goes to, and how a
coalescing drain tells frames apart. A wire id of one device goes straight
to that device's handler; a wire id shared by several devices (payload
addressing: the node id in a signal) goes through a router that reads the
node id from the bytes and hands the frame to that node's device, whose own
codec decodes it (devices of different models on one id each get their own
values). A message whose id carries data (id fields: a mode, fault bits) is
routed by its other bits, the data masked out (:func:`masked_observers`),
which the bus looks at only for a frame no exact id takes: exact-id devices
keep their dictionary look-up and pay nothing for it.
:class:`~canplug.system.CanSystem` registers what :func:`rx_observers` and
:func:`masked_observers` give on its buses when it configures them."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import can

from canplug.bus import CoalesceKey, FlushKey, FrameKey
from canplug.device import Device
from canplug.device_parts import FrameHandler, Route
from canplug.device_type import DeviceType
from canplug.errors import FrameError

__all__ = ["Observer", "MaskedObserver", "rx_observers", "masked_observers"]

Observer = tuple[str, Route, FrameHandler, CoalesceKey | bool, FlushKey | None]
"""One receive observer: the bus's name, the route (its wire id), the frame
handler, the coalescing key (``True``: by wire id alone; ``False``: never)
and the flush key (see :class:`~canplug.bus.CanBus.add_observer`)."""


MaskedObserver = tuple[str, Route, FrameHandler, FrameKey | bool, FrameKey | None]
"""One masked observer: the bus's name, the route (its wire id, and its
``key_mask``: the bits that are not data), the handler, and the coalescing
and flush keys as functions of the frame (see
:meth:`~canplug.bus.CanBus.add_masked_observer`)."""


def rx_observers(devices: Sequence[Device]) -> Iterator[Observer]:
    """Per bus and wire id: its route, its handler, how a coalescing drain
    tells its frames apart (``False``: never coalesced, a device type wants
    every frame), and what makes it hand a kept frame over rather than
    drop it (see :meth:`Device.coalesce_signals`). The routes with data in
    their id are :func:`masked_observers`'."""
    shared: dict[tuple[str, int], _SharedRoute] = {}
    for device in devices:
        every = device.device_type.spec.every_frame
        for route, handler in device.rx_routes():
            if route.free_mask:
                continue
            kinds, faults = device.coalesce_signals(route)
            if not route.shared:
                coalesce: CoalesceKey | bool = (
                    False if every else route.codec.raw_keys(kinds) if kinds else True)
                yield (device.bus, route, handler, coalesce,
                       route.codec.raw_keys(faults) if faults else None)
                continue
            # devices sharing a wire id share the DBC message and read the
            # node id alike (checked in check_wire_ids)
            entry = shared.setdefault((device.bus, route.key), _SharedRoute(route, device.device_type))
            entry.by_node[device.node_id] = handler
            entry.every = entry.every or every
            entry.kinds.extend(k for k in kinds if k not in entry.kinds)
            entry.faults.extend(f for f in faults if f not in entry.faults)
    for (bus_name, _), entry in shared.items():
        handler, node_key = _payload_router(entry.route, entry.device_type, entry.by_node)
        codec = entry.route.codec
        if entry.every:
            coalesce = False
        elif entry.kinds:
            kind_key = codec.raw_keys(entry.kinds)
            coalesce = _pair_key(node_key, kind_key)
        else:
            coalesce = node_key
        yield (bus_name, entry.route, handler, coalesce,
               codec.raw_keys(entry.faults) if entry.faults else None)


def masked_observers(devices: Sequence[Device]) -> Iterator[MaskedObserver]:
    """Per bus, each route with data in its id (one device's: a shared one is
    refused when the device is built): its handler and keys, read from the
    id and the payload as its codec reads them."""
    for device in devices:
        every = device.device_type.spec.every_frame
        for route, handler in device.rx_routes():
            if not route.free_mask:
                continue
            kinds, faults = device.coalesce_signals(route)
            coalesce: FrameKey | bool = (False if every else _frame_key(route, kinds) if kinds
                                         else True)
            yield (device.bus, route, handler, coalesce,
                   _frame_key(route, faults) if faults else None)


def _frame_key(route: Route, names: Sequence[str]) -> FrameKey:
    """:meth:`~canplug.codec.MessageCodec.raw_keys` of ``names`` as a
    function of a frame of ``route`` (its id and its payload)."""
    key = route.codec.raw_keys(names)
    codec_bytes = route.codec_bytes
    return lambda msg: key(codec_bytes(msg))


@dataclass(eq=False)
class _SharedRoute:
    """A wire id shared by several devices (payload addressing) as the
    receive path sets it up: the route, the device type that reads the node
    id, each node's handler, and what its coalescing must tell apart."""

    route: Route
    device_type: DeviceType
    by_node: dict[int, FrameHandler] = field(default_factory=dict)
    every: bool = False
    kinds: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)


def _pair_key(first: CoalesceKey, second: CoalesceKey) -> CoalesceKey:
    """One coalescing key of two: equal when both are."""
    return lambda data: (first(data), second(data))


def _payload_router(route: Route, device_type: DeviceType,
                    by_node: dict[int, FrameHandler]) -> tuple[FrameHandler, CoalesceKey]:
    """The handler of a wire id shared by several devices (payload
    addressing), and what tells its frames apart (the node id): the node
    signal is read from the bytes, and the node's own handler decodes the
    frame with that device's codec, so devices of different models (other
    signal ranges) on one id each get their own values. A device type's own
    ``node_id_of`` is asked when it has one."""
    codec = route.codec
    signal = route.node_signal
    assert signal is not None
    own_lookup = type(device_type).node_id_of is not DeviceType.node_id_of
    node_of: Callable[[bytes | bytearray], float | None]
    if not own_lookup:
        # the node signal's physical value, straight: node 2 is found as 2.0 (an int key
        # and its equal float hash alike), a value no node has (2.5) finds none
        node_of = codec.extractor(signal)
    else:
        node_id_of = device_type.node_id_of

        def node_of(data: bytes | bytearray) -> float | None:
            return node_id_of(bytes(data), codec, signal)
    lookup: dict[float, FrameHandler] = {float(node): handler for node, handler in by_node.items()}

    def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
        data = msg.data
        node = node_of(data)
        if node is None:
            if len(data) > codec.length:
                return False  # too long to be the message, and no node to blame
            raise FrameError(f"{codec.name}: {len(data)} bytes do not hold {signal!r}")
        handler = lookup.get(node)
        if handler is None:
            return False
        return handler(msg, now_ns, skipped) if skipped else handler(msg, now_ns)

    # the node's raw bits, read straight from the bytes, unless the type finds it its own way
    key: CoalesceKey = node_of if own_lookup else codec.raw_key(signal)
    return handle, key
