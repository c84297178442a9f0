"""The compiled parts of a device, as the receive and transmit paths use
them: where each of its messages travels (:class:`Route`), its feedback
streams (:class:`RxStream`), queries, commands and actions. They are plain
objects, built once by :mod:`canplug.device_build`; nothing here runs
pydantic or cantools."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from canplug.bus import RxHandler, route_key
from canplug.signal_codec import ID_BYTES

if TYPE_CHECKING:
    from canplug.codec import MessageCodec
    from canplug.codegen import Encoder
    from canplug.device_type import FeedbackSpec, StreamKind
    from canplug.freshness import Freshness

__all__ = ["FrameHandler", "Route", "FieldRoute", "RxStream", "Query", "Command", "Action",
           "owe_replies", "ROUTE_KEY_BITS"]

ROUTE_KEY_BITS = (1 << 30) - 1
"""Every bit of a route key: the 29 id bits and the extended flag."""


FrameHandler = RxHandler
"""``handle(msg, now_ns, skipped=0) -> known``: one received frame of a route
(see :class:`~canplug.bus.RxHandler`), decoded with the device's own codec."""


@dataclass(frozen=True, slots=True)
class Route:
    """Where a device's message travels: its codec, wire id, whether the
    wire id is shared by every device of the type (payload addressing), and
    its frame format: CAN FD (``fd``, the DBC message's), switching to the
    bus's data bitrate (``bitrate_switch``) or not.

    A message with data in its id (id fields that are not a constant or a
    parameter) is a :class:`FieldRoute`: ``free_mask`` holds those bits, and
    a received frame is the route's when its other bits equal ``wire_id``'s
    (masked routing); 0 for every other route, received by exact id."""

    codec: MessageCodec
    wire_id: int
    extended: bool
    node_signal: str | None
    fd: bool = False
    bitrate_switch: bool = False
    free_mask: int = 0
    """The bits of the id that carry data (0: none, the id is the address)."""
    defaults: tuple[tuple[str, float], ...] = ()
    """(id field, value) of the data id fields a frame sets none of: the
    DBC id's bits in them (a J1939 message's priority)."""

    @property
    def shared(self) -> bool:
        """Whether devices are told apart by a payload signal, not by the id."""
        return self.node_signal is not None

    @property
    def key(self) -> int:
        """The wire id as a dictionary key (see :func:`~canplug.bus.route_key`)."""
        return route_key(self.wire_id, self.extended)

    @property
    def key_mask(self) -> int:
        """The bits of a route key that say a frame is this route's: all but
        the data of its id (see :attr:`free_mask`)."""
        return ROUTE_KEY_BITS & ~self.free_mask

    def codec_bytes(self, msg: can.Message) -> bytes | bytearray:
        """What :attr:`codec` decodes of a frame of this route: its payload
        (a :class:`FieldRoute`: its id's bytes, then the payload)."""
        return msg.data

    def decode(self, msg: can.Message) -> dict[str, float]:
        """The signals of a received frame of this route (id fields too)."""
        return self.codec.decode(self.codec_bytes(msg))

    def frame(self, data: bytes) -> can.Message:
        """A data frame of this route carrying ``data`` (what :attr:`codec`
        encodes), in the route's frame format (classic, or CAN FD with or
        without a bitrate switch)."""
        msg = can.Message(arbitration_id=self.wire_id, is_extended_id=self.extended, dlc=len(data),
                          is_fd=self.fd, bitrate_switch=self.bitrate_switch, check=False)
        # The payload stays immutable bytes (python-can would copy it into a
        # bytearray): the virtual bus's deepcopy of it is three times cheaper,
        # and CanBus.send hands a bytearray to the backends that want one.
        msg.data = data  # type: ignore[assignment]
        return msg

    def frame_on(self, arbitration_id: int, data: bytes) -> can.Message:
        """A data frame of this route's format with this id and payload."""
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=self.extended,
                          dlc=len(data), is_fd=self.fd, bitrate_switch=self.bitrate_switch,
                          check=False)
        msg.data = data  # type: ignore[assignment]  # bytes: see frame
        return msg


@dataclass(frozen=True, slots=True)
class FieldRoute(Route):
    """A route whose message has id fields: its codec reads and writes the
    id's :data:`~canplug.signal_codec.ID_BYTES` bytes before the payload."""

    def codec_bytes(self, msg: can.Message) -> bytes | bytearray:
        """The frame's id (little-endian), then its payload."""
        return msg.arbitration_id.to_bytes(ID_BYTES, "little") + msg.data

    def frame(self, data: bytes) -> can.Message:
        """A frame of what :attr:`codec` encodes: the id's data bits from its
        first bytes, the rest of the id the route's, then the payload."""
        bits = int.from_bytes(data[:ID_BYTES], "little") & self.free_mask
        return self.frame_on(self.wire_id | bits, data[ID_BYTES:])


@dataclass(eq=False)
class RxStream:
    """One feedback stream: a message (or the frames of it whose signals
    equal ``match``), its kind, the state interfaces it feeds (local name ->
    signal), its freshness, and whether that counts in the device's health.

    ``awaiting``: a reply stream owed an answer to a frame sent (a miss when
    the next one goes out first). ``period_ns``: a broadcast's period.
    """

    name: str
    kind: StreamKind
    route: Route
    freshness: Freshness
    counts_for_health: bool = True
    signals: dict[str, str] = field(default_factory=dict)
    scales: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Local interface -> (scale, offset), for the interfaces that are not
    their signal's value as it is: ``interface = signal * scale + offset``."""
    optional: frozenset[str] = frozenset()
    match: dict[str, float] = field(default_factory=dict)
    query: str | None = None
    period_ns: int | None = None
    rx: int = 0
    awaiting: bool = False
    coalesced: int = 0
    """Frames of this stream that a coalescing drain found behind a newer one
    and did not decode (they arrived: a reply among them answered)."""


@dataclass(frozen=True, eq=False)
class Query:
    """A compiled query: its name and spec (a ``query`` feedback stream), the
    request route (``None`` for a remote frame on the stream's id) and the
    stream its answers feed."""

    name: str
    spec: FeedbackSpec
    request: Route | None
    stream: RxStream
    payload: dict[str, float] = field(default_factory=dict)
    """The request's signal values: the spec's ``payload`` with its
    parameters' values, the node signal, the DBC's data id bits."""


@dataclass(eq=False)
class Command:
    """A compiled command: its route, the local command interfaces it carries
    (local name -> signal), fixed signal values, the reply it owes (or
    ``None``), the most it is sent (``rate_hz``), and the signals whose range
    the device rejects rather than clamps."""

    name: str
    route: Route
    interfaces: dict[str, str]
    fixed: dict[str, float]
    reply: RxStream | None
    rate_hz: float | None = None
    reject: dict[str, tuple[float, float]] = field(default_factory=dict)
    scales: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Local interface -> (scale, offset) of the scaled interfaces: the
    signal sent is ``(interface - offset) / scale``."""
    direct: Encoder | None = None
    """The generated encoder reading the command interfaces' values straight
    from the device's command dict (a device type with no ``convert_command``
    of its own, no interface on ``reject``), else ``None``."""


@dataclass(frozen=True, eq=False)
class Action:
    """A compiled action: its payload on its message's route (on ``wire_id``
    when given: a message with id fields, their values the action's), and
    the stream the device answers it on (``None``: no answer)."""

    name: str
    route: Route
    payload: bytes
    reply: RxStream | None
    wire_id: int | None = None

    @property
    def key(self) -> int:
        """The route key of the id the action goes out on."""
        return route_key(self.route.wire_id if self.wire_id is None else self.wire_id,
                         self.route.extended)

    def frame(self) -> can.Message:
        """A new frame of the action (one object per use: the executor tells
        the device which frames did not go out by identity)."""
        if self.wire_id is None:
            return self.route.frame(self.payload)
        return self.route.frame_on(self.wire_id, self.payload)


def owe_replies(streams: Iterable[RxStream]) -> None:
    """Frames owing a reply on each of ``streams`` went out: each is owed one
    now, and one still owed from before the frames counts as missed."""
    for stream in streams:
        if stream.awaiting:
            stream.freshness.on_missed()
        stream.awaiting = True
