"""The compiled parts of a device, as the receive and transmit paths use
them: where each of its messages travels (:class:`Route`), its feedback
streams (:class:`RxStream`), queries, commands and actions. They are plain
objects, built once by :mod:`canplug.device_build`; nothing here runs
pydantic or cantools."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Mapping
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
           "owe_replies", "ROUTE_KEY_BITS", "VerdictListener", "ON_TIME", "LATE", "MISSED",
           "UNKNOWN_LAG", "MAX_PENDING"]

ROUTE_KEY_BITS = (1 << 30) - 1
"""Every bit of a route key: the 29 id bits and the extended flag."""

ON_TIME = "on_time"
LATE = "late"
MISSED = "missed"
UNKNOWN_LAG = 2
"""Before a stream's first reply: how many newer frames owing a reply may
have gone out before an owed frame is written off (a device late by up to
two cycles from its start is matched in order)."""
MAX_PENDING = 16
"""The most owed frames a stream keeps; older ones are missed."""


VerdictListener = Callable[[int, str], None]
"""Told ``(sent_ns, verdict)``: an owed frame sent at ``sent_ns`` was answered
on time, late, or missed (:data:`ON_TIME`, :data:`LATE`, :data:`MISSED`)."""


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
    ``period_ns``: a broadcast's period.

    A reply stream matches replies to the frames that owe them (see
    :meth:`owe`, :meth:`answer`, :meth:`settle`): each owed frame ends
    answered on time, answered **late** (after the next frame owing a reply
    went out: it answers an older command) or **missed** (written off, no
    reply for it will be taken).

    Replies carry no sequence number, so which frame a reply answers is
    judged by time: a device answers its frames in order, with a round trip
    (send to drain) that changes slowly. A reply is matched to the owed frame
    whose expected reply (its send time plus the stream's round trip,
    :attr:`round_trip_ns`, a running mean of the matched replies') is nearest
    the reply's arrival (the frame's own stamp, when it is on the host's
    clock or the wall clock, else the time it was drained); the owed frames
    before it are missed, and the older replies of a coalescing drain answer
    the frames just before it. The frames of one cycle (an action and a
    command) are owed from one time, so none of them is newer than another:
    a reply to one is not late for the other having gone out, and a drain's
    replies answer all of them before the frames of older cycles. So a
    dropped reply costs one miss, and later replies on time stay on time (a
    counter matched first come, first served would call every later reply
    late), while a device whose replies always come a cycle late is late in
    every cycle (a flag any reply clears calls it on time).

    Before the first reply the round trip is unknown: replies are matched in
    order, the oldest owed frame first, and at most :data:`UNKNOWN_LAG`
    newer frames may have gone out before an owed frame is written off.
    When frames were written off that way (a device that never answered),
    the next reply is taken as an answer to the newest owed frame.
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
    coalesced: int = 0
    """Frames of this stream that a coalescing drain found behind a newer one
    and did not decode (they arrived: a reply among them answered)."""
    pending: deque[int] = field(default_factory=deque)
    """The send times (ns, the host's clock) of the frames owing a reply
    that none has answered yet, oldest first."""
    round_trip_ns: int | None = None
    """The running mean of the matched replies' round trips (send to
    arrival), ``None`` before the first."""
    listener: VerdictListener | None = None
    """Told ``(sent_ns, verdict)`` for every owed frame's verdict (``on_time``,
    ``late``, ``missed``): for tools that judge by the cycle a frame was sent
    in (``canplug tune``); ``None`` on the run-time path."""
    _resync: bool = False

    @property
    def awaiting(self) -> bool:
        """Whether a frame sent owes this stream a reply that has not come."""
        return bool(self.pending)

    def owe(self, sent_ns: int, count: int = 1) -> None:
        """``count`` frames owing a reply on this stream went out at ``sent_ns``."""
        pending = self.pending
        pending.append(sent_ns)
        for _ in range(count - 1):
            pending.append(sent_ns)
        if len(pending) > MAX_PENDING:
            while len(pending) > MAX_PENDING:
                self._verdict(pending.popleft(), MISSED)

    def withdraw(self, sent_ns: int) -> bool:
        """One frame owing a reply, noted at ``sent_ns``, did not go out after
        all: it owes nothing. Whether it was still owed."""
        pending = self.pending
        for index in range(len(pending) - 1, -1, -1):
            if pending[index] == sent_ns:
                del pending[index]
                return True
        return False

    def answer(self, arrival_ns: int, count: int = 1) -> None:
        """``count`` replies arrived by ``arrival_ns`` (a coalescing drain's
        older frames of the stream, then the one it decoded, which arrived
        then): match them to the owed frames (see the class docstring), each
        on time or late, and write off the owed frames they passed over."""
        pending = self.pending
        n = len(pending)
        if n == 1 and count == 1 and pending[0] <= arrival_ns:
            # the common case, one frame owed: this is its reply, in time
            sent = pending.pop()
            self.freshness.consecutive_late = 0  # Freshness.on_time, inlined
            if self.listener is not None:
                self.listener(sent, ON_TIME)
            trip = arrival_ns - sent
            rtt = self.round_trip_ns
            self.round_trip_ns = trip if rtt is None else (rtt + trip) // 2
            self._resync = False
            return
        # a reply answers a frame sent before it arrived
        while n and pending[n - 1] > arrival_ns:
            n -= 1
        if not n:
            return  # owed nothing: a reply to a frame written off, or unasked
        rtt = self.round_trip_ns
        if rtt is None:  # in order: the oldest owed frames, one for each reply
            newest = n - 1 if self._resync else min(count, n) - 1
        else:
            # the owed frame whose expected reply is nearest (ties: the older);
            # |arrival - sent - rtt| falls, then rises, along the frames
            newest, best = 0, abs(arrival_ns - pending[0] - rtt)
            for index in range(1, n):
                distance = abs(arrival_ns - pending[index] - rtt)
                if distance >= best:
                    break
                newest, best = index, distance
        # frames that went out together (a cycle's action and command) share one
        # expected reply: a coalesced drain's replies answer as many of them
        # first, the frames before only with the replies left over
        end = newest
        while end + 1 < n and pending[end + 1] == pending[newest]:
            end += 1
        newest = min(newest + count - 1, end)
        # the older replies of a coalesced drain answer the frames before; more of
        # them than frames before: they answered frames already written off
        first = max(newest - count + 1, 0)
        latest = pending[n - 1]  # the newest owed frame out before the reply arrived
        verdict = self._verdict
        for _ in range(first):
            verdict(pending.popleft(), MISSED)
        sent = 0
        for _ in range(first, newest + 1):
            sent = pending.popleft()
            # late: a newer frame owing a reply (of a later cycle: a cycle's frames
            # go out at one time) went out before this one arrived
            verdict(sent, LATE if sent < latest else ON_TIME)
        trip = arrival_ns - sent
        # a mean of the last few (half weight on the newest): a growing backlog is
        # followed a reply behind, and one odd reply moves it only half way
        self.round_trip_ns = trip if rtt is None else (rtt + trip) // 2
        self._resync = False

    def settle(self, now_ns: int) -> None:
        """At a drain (``now_ns``: every reply that arrived by then is
        answered): write off the owed frames no reply can answer any more:
        those whose next owed frame's reply is due (its send time plus the
        round trip has passed), for a reply to the older one, answered in
        order, would have come before it."""
        pending = self.pending
        if len(pending) < 2:
            return
        rtt = self.round_trip_ns
        verdict = self._verdict
        if rtt is None:
            while len(pending) > UNKNOWN_LAG + 1:
                verdict(pending.popleft(), MISSED)
                self._resync = True  # the order is lost: take the next reply as the newest's
            return
        # the next owed frame's reply is due: a reply to the one before would come
        # before it (in order), and none did
        while len(pending) >= 2 and now_ns - rtt >= pending[1]:
            verdict(pending.popleft(), MISSED)

    def _verdict(self, sent_ns: int, verdict: str) -> None:
        freshness = self.freshness
        if verdict is MISSED:
            freshness.on_missed()
        elif verdict is LATE:
            freshness.on_late()
        else:
            freshness.on_time()
        if self.listener is not None:
            self.listener(sent_ns, verdict)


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


def owe_replies(streams: Mapping[RxStream, int] | Iterable[RxStream], sent_ns: int) -> None:
    """Frames owing a reply on each of ``streams`` (with how many each, or one)
    went out at ``sent_ns``."""
    if type(streams) is dict or isinstance(streams, Mapping):
        for stream, count in streams.items():
            if count > 0:
                stream.owe(sent_ns, count)
    else:
        for stream in streams:
            stream.owe(sent_ns)
