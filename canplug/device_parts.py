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

if TYPE_CHECKING:
    from canplug.codec import MessageCodec
    from canplug.codegen import Encoder
    from canplug.device_type import FeedbackSpec, StreamKind
    from canplug.freshness import Freshness

__all__ = ["FrameHandler", "Route", "RxStream", "Query", "Command", "Action", "owe_replies"]


FrameHandler = RxHandler
"""``handle(msg, now_ns, skipped=0) -> known``: one received frame of a route
(see :class:`~canplug.bus.RxHandler`), decoded with the device's own codec."""


@dataclass(frozen=True, slots=True)
class Route:
    """Where a device's message travels: its codec, wire id, whether the
    wire id is shared by every device of the type (payload addressing), and
    its frame format: CAN FD (``fd``, the DBC message's), switching to the
    bus's data bitrate (``bitrate_switch``) or not."""

    codec: MessageCodec
    wire_id: int
    extended: bool
    node_signal: str | None
    fd: bool = False
    bitrate_switch: bool = False

    @property
    def shared(self) -> bool:
        """Whether devices are told apart by a payload signal, not by the id."""
        return self.node_signal is not None

    @property
    def key(self) -> int:
        """The wire id as a dictionary key (see :func:`~canplug.bus.route_key`)."""
        return route_key(self.wire_id, self.extended)

    def frame(self, data: bytes) -> can.Message:
        """A data frame of this route carrying ``data``, in the route's frame
        format (classic, or CAN FD with or without a bitrate switch)."""
        msg = can.Message(arbitration_id=self.wire_id, is_extended_id=self.extended, dlc=len(data),
                          is_fd=self.fd, bitrate_switch=self.bitrate_switch, check=False)
        # The payload stays immutable bytes (python-can would copy it into a
        # bytearray): the virtual bus's deepcopy of it is three times cheaper,
        # and CanBus.send hands a bytearray to the backends that want one.
        msg.data = data  # type: ignore[assignment]
        return msg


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
    """A compiled action: its payload on its message's route, and the stream
    the device answers it on (``None``: no answer)."""

    name: str
    route: Route
    payload: bytes
    reply: RxStream | None

    def frame(self) -> can.Message:
        """A new frame of the action (one object per use: the executor tells
        the device which frames did not go out by identity)."""
        return self.route.frame(self.payload)


def owe_replies(streams: Iterable[RxStream]) -> None:
    """Frames owing a reply on each of ``streams`` went out: each is owed one
    now, and one still owed from before the frames counts as missed."""
    for stream in streams:
        if stream.awaiting:
            stream.freshness.on_missed()
        stream.awaiting = True
