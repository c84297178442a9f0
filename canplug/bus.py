"""Transport: :class:`CanBus` over any python-can bus.

It drains received frames without blocking, bounded by a frame count and a
time budget, and hands each to the observer registered for its wire id. Every
received frame lands in exactly one counter (see :class:`BusCounters`). A
handler that cannot decode a frame raises :class:`~canplug.errors.FrameError`;
the frame is counted as malformed and skipped, never raised into the control
loop. Whatever the python-can driver raises (an ``Exception`` of any type) is
counted and reported too, never raised.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import asdict, dataclass
from typing import Final, Protocol

import can

from canplug.bus_errors import describe, is_fatal, is_transient
from canplug.clock import Clock
from canplug.errors import FrameError, exception_text
from canplug.frame_timing import wire_bits

__all__ = ["RxHandler", "Tap", "BusCounters", "BusEvent", "CanBus", "Reopen", "CLOCK_STEP_S",
           "CoalesceKey", "FlushKey", "FrameKey", "route_key"]

Tap = Callable[[can.Message, bool], None]
"""Told of each frame a :class:`CanBus` received (``False``) or sent (``True``)."""


class RxHandler(Protocol):
    """Called with a received frame and the drain time (ns); returns ``False``
    if the frame is for no known device (counted as ``unknown_id``).
    ``skipped`` is how many older frames of the same kind (wire id, node and
    coalescing key) a coalescing drain found behind this one and did not hand
    over: they arrived, and answer what they answer, but their values are
    superseded. It is passed only when not 0, so a handler of two arguments
    serves a bus that does not coalesce."""

    def __call__(self, msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
        """Take one frame; see the class docstring."""
        ...

_EXTENDED_FLAG = 1 << 29

_Pending = dict[Hashable, tuple[RxHandler, can.Message, Hashable, int]]
"""A coalescing drain's kept frames: per slot (wire id and coalescing key)
the handler, the newest frame, its flush key, and how many it superseded."""

_log = logging.getLogger(__name__)  # bus lost, reopened, reopen failed: never per frame


CLOCK_STEP_S = 1.0
"""A frame stamped this much before the newest one taken is not "out of
order" (no receive path reorders by a second) but a step of the stamping
clock: SocketCAN stamps with the wall clock, which NTP or a user may step, and
one frame stamped far in the future must not make every later one look old.
It is taken as the newest (and its device counts it in ``timestamp_steps``)."""

CoalesceKey = Callable[[bytes | bytearray], Hashable]
"""What tells apart, by their payload, the frames of one wire id that a
coalescing drain keeps one of each (the node id of a payload-routed reply,
the multiplexer value that says which stream a frame feeds); raising means
the frame is not coalesced (handed over alone)."""

FlushKey = Callable[[bytes | bytearray], Hashable]
"""A function of a frame's payload (its fault signals' raw bits) that, when
it differs between a frame a coalescing drain keeps and a newer frame of the
same kind, makes the drain hand the kept frame over first rather than drop
it: a fault that came and went within one drain is still seen."""


FrameKey = Callable[[can.Message], Hashable]
"""A coalescing or flush key of a masked observer (see
:meth:`CanBus.add_masked_observer`): a function of the whole frame, whose
id carries data too."""

_Masked = tuple[RxHandler, "FrameKey | bool", "FrameKey | None"]


def route_key(arbitration_id: int, extended: bool) -> int:
    """Dictionary key of a wire id: standard and extended ids never collide."""
    return arbitration_id | _EXTENDED_FLAG if extended else arbitration_id


@dataclass(slots=True)
class BusCounters:
    """Per-bus counters.

    Every frame the driver hands over lands in exactly one counter:

    - a frame the bus's filters (python-can's ``can_filters``) reject, when
      the driver left the filtering to software, counts in ``filtered`` only
      (not in ``rx``, not in ``wire_bits``): ``rx`` is what the filters let
      through, the same whether the driver, the kernel or canplug filtered;
    - every other frame counts in ``rx`` and in exactly one of ``decoded``,
      ``unknown_id``, ``malformed``, ``error_frames``, ``remote``,
      ``dispatch_errors``, ``coalesced`` (a frame a drain found older than
      another of its wire id and node, so not decoded: see
      :meth:`CanBus.poll_rx`); ``rx`` is their sum.

    ``rx_errors`` counts failed receive calls (no frame), ``rx_thread_errors``
    exceptions the receive thread caught outside those paths (it goes on)."""

    rx: int = 0
    decoded: int = 0
    unknown_id: int = 0
    malformed: int = 0
    error_frames: int = 0
    remote: int = 0
    dispatch_errors: int = 0
    coalesced: int = 0
    filtered: int = 0
    rx_errors: int = 0
    rx_thread_errors: int = 0
    tx: int = 0
    tx_errors: int = 0
    tx_retries: int = 0
    tx_wait_max_ns: int = 0
    """The longest a send waited for the TX path to take its frame: from its
    first refusal (a full queue) until it was taken or given up (with
    :attr:`CanBus.time_sends`, every send's whole call)."""
    reopens: int = 0
    reopen_failures: int = 0
    wire_bits: float = 0
    """Nominal (unstuffed) bits of every frame received or sent, in nominal
    bit times: the data phase of a CAN FD frame sent with a bitrate switch
    counts ``bitrate / data_bitrate`` per bit (see :func:`frame_bit_times`),
    so the sum divided by the bitrate is the bus time used. An integer on a
    classic bus."""

    def as_dict(self) -> dict[str, float]:
        """The counters as a plain dict (for snapshots)."""
        return asdict(self)


@dataclass(frozen=True, slots=True)
class BusEvent:
    """Something that happened to a bus: ``bus_down``, ``bus_up``,
    ``reopen_failed``, ``bus_state``, ``error_frame``."""

    t_ns: int
    kind: str
    detail: str

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {"t_ns": self.t_ns, "kind": self.kind, "detail": self.detail}


Reopen = Callable[[], can.BusABC]
"""Opens the python-can bus again after it was lost."""


_REJECTED: Final = can.Message(arbitration_id=0)
"""What :meth:`CanBus._receive` returns for a frame the bus's filters rejected."""


def _reads_recv_internal(bus: can.BusABC) -> bool:
    """Whether :class:`CanBus` may read ``bus`` through ``_recv_internal``:
    only when its class keeps :meth:`can.BusABC.recv`, which is nothing but
    that call, the software filter and a timeout loop. A bus that overrides
    ``recv`` (a legacy backend, :class:`can.ThreadSafeBus` and its lock) is
    read through its ``recv``."""
    return getattr(type(bus), "recv", None) is can.BusABC.recv


def _reads_frames_only(bus: can.BusABC) -> bool:
    """Whether ``bus``'s ``send`` only reads the frame it is given: copies or
    packs it before returning, never writes to it nor keeps it. Such a bus is
    handed frames whose ``data`` is immutable ``bytes`` (python-can's
    ``virtual`` bus deep-copies every frame it sends, and a ``bytes`` payload
    copies in a third of the time of a ``bytearray``) and, cycle after cycle,
    the same frame object per command. Another backend (``gs_usb`` pads the
    payload in place, ``ixxat`` wraps it in a writable buffer, an unknown one
    may keep it) gets a ``bytearray`` as python-can makes, in a new frame."""
    return type(bus).__name__ in _BYTES_PAYLOAD_BACKENDS


_BYTES_PAYLOAD_BACKENDS: Final = frozenset({
    "VirtualBus",       # deepcopy(msg.data)
    "SocketcanBus",     # bytes(msg.data) into the packed frame
    "PcanBus",          # slice assignment into the ctypes message
    "slcanBus",         # msg.data.hex()
    "UdpMulticastBus",  # msgpack packs bytes
    "KvaserBus",        # ArrayConstructor(*msg.data)
})


def _kept_stamp(entry: tuple[RxHandler, can.Message, Hashable, int]) -> float:
    """A coalescing drain's kept frame's timestamp (0 when it has none: first)."""
    stamp = entry[1].timestamp
    return stamp if isinstance(stamp, int | float) and stamp == stamp else 0.0


class CanBus:
    """One CAN bus: non-blocking drain, observers keyed by wire id, send with timeout.

    ``last_error`` holds the text of the newest transport or dispatch error.
    ``rx_healthy`` / ``tx_healthy`` say whether the newest receive / send
    succeeded (and, for ``rx_healthy``, that no receive thread died); the bus
    is ``healthy`` when both did.

    Nothing the python-can bus raises (any ``Exception``: a ``CanError``, an
    ``OSError``, or a driver's ``KeyError``, ``TypeError``, ``AttributeError``)
    leaves :meth:`send`, :meth:`poll_rx`, :meth:`maintain` or :meth:`close`:
    it is counted and named in ``last_error``.
    """

    def __init__(self, bus: can.BusABC, *, name: str, clock: Clock, reopen: Reopen | None = None,
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 5.0,
                 bitrate: int | None = None, data_bitrate: int | None = None,
                 coalesce: bool = False) -> None:
        self.name = name
        self.bitrate = bitrate
        """Nominal bitrate (bit/s), if known: with :attr:`data_bitrate`, how
        ``wire_bits`` counts the data phase of CAN FD frames that switch bitrate."""
        self.data_bitrate = data_bitrate
        """CAN FD data-phase bitrate (bit/s), if any."""
        self.counters = BusCounters()
        self.last_error: str | None = None
        self.tx_healthy = True
        self.up = True
        self.rx_thread_error: str | None = None
        """Why the receive thread ended, if it ended other than by
        :meth:`stop_rx_thread` (``rx_healthy`` is then ``False`` until a new
        thread starts)."""
        self.events: deque[BusEvent] = deque(maxlen=64)
        self._rx_ok = True
        self._bus: can.BusABC | None = bus
        self._internal = _reads_recv_internal(bus)
        self._reads_only = _reads_frames_only(bus)
        self._clock = clock
        self._observers: dict[int, tuple[RxHandler, CoalesceKey | bool, FlushKey | None]] = {}
        self._masked: list[tuple[int, dict[int, _Masked]]] = []
        """Per key mask, the masked observers by their masked route key: looked
        at only for a frame no exact observer takes."""
        self.coalesce = coalesce
        """Whether :meth:`poll_rx` keeps only the newest frame per wire id (and
        per node on a payload-routed id) of one drain; see :meth:`add_observer`."""
        self._bits: dict[tuple[bool, int, bool, bool, bool], float] = {}
        self.drained = True
        """Whether the last :meth:`poll_rx` found the queue empty (else its
        frame count or time budget ended it, with frames maybe still waiting)."""
        self._reopen = reopen
        self._backoff_initial_ns = round(backoff_initial_s * 1e9)
        self._backoff_max_ns = round(backoff_max_s * 1e9)
        self._backoff_ns = self._backoff_initial_ns
        self._next_attempt_ns = 0
        self._state: can.BusState | None = None
        self._state_failing = False
        self.lock = threading.RLock()
        self.time_sends = False
        """Time every send's whole call into ``counters.tx_wait_max_ns`` (a
        clock read each side of it; off: only the sends a full queue refused)."""
        """Held while an observer runs; hold it to read what observers write."""
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._next_state_check_ns = 0
        self._rx_error_run = 0
        self.tap: Tap | None = None
        """Told of every frame this bus receives (``False``: each frame counted
        in ``rx``, whatever its outcome, coalesced ones too; not those its
        filters rejected) and of every frame it sent (``True``: after ``send``
        succeeded), from the thread that received or sent it (a recorder:
        :mod:`canplug.recording`). It must be quick and not block; what it
        raises is counted in ``tap_errors``, never raised. ``None`` (the
        default) costs one attribute test per frame."""
        self.tap_errors = 0

    @property
    def reads_frames_only(self) -> bool:
        """Whether the python-can bus underneath only reads the frames it
        sends (see :func:`_reads_frames_only`): they may then be reused."""
        return self._reads_only

    @property
    def rx_healthy(self) -> bool:
        """Whether the newest receive succeeded and no receive thread died."""
        return self._rx_ok and self.rx_thread_error is None

    @property
    def healthy(self) -> bool:
        """Whether the bus is up and its newest receive and send both succeeded."""
        return self.up and self.rx_healthy and self.tx_healthy

    def _event(self, kind: str, detail: str) -> None:
        self.events.append(BusEvent(self._clock.now_ns(), kind, detail))

    def _lost(self, detail: str) -> None:
        """The bus is gone: close what is left and plan a reopen."""
        if not self.up:
            return
        self.up = False
        self._rx_ok = self.tx_healthy = False
        self._event("bus_down", detail)
        self._close_quietly()
        self.last_error = detail  # why it is lost, not what closing the rest said
        self._backoff_ns = self._backoff_initial_ns
        self._next_attempt_ns = self._clock.now_ns() + self._backoff_ns
        _log.warning("bus %s lost: %s", self.name, detail if self._reopen is None else
                     f"{detail}; reopening in {self._backoff_ns / 1e9:g} s")

    def _close_quietly(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # it is gone already; nothing more to release, but say so
                self.last_error = f"shutdown failed: {describe(exc)}"
                self._event("shutdown_failed", self.last_error)

    def maintain(self) -> None:
        """Reopen a lost bus when its backoff has passed (exponential, capped),
        and note bus-state changes (error active / passive / bus off) as events.
        Called by :meth:`poll_rx`; cheap when nothing is due."""
        now = self._clock.now_ns()
        if not self.up:
            if self._reopen is None or now < self._next_attempt_ns:
                return
            try:
                bus = self._reopen()
            except Exception as exc:
                self.counters.reopen_failures += 1
                self._backoff_ns = min(2 * self._backoff_ns, self._backoff_max_ns)
                self._next_attempt_ns = now + self._backoff_ns
                self._event("reopen_failed", f"{describe(exc)}; next try in {self._backoff_ns / 1e9:g} s")
                _log.warning("bus %s: reopen failed: %s; next try in %g s", self.name, describe(exc),
                             self._backoff_ns / 1e9)
                return
            self._bus = bus
            self._internal = _reads_recv_internal(bus)
            self._reads_only = _reads_frames_only(bus)
            self.up = True
            self._rx_ok = self.tx_healthy = True
            self.counters.reopens += 1
            self._rx_error_run = 0
            self._event("bus_up", "reopened")
            _log.warning("bus %s reopened (reopen %d)", self.name, self.counters.reopens)
            return
        if now >= self._next_state_check_ns and self._bus is not None:
            self._next_state_check_ns = now + 100_000_000  # some drivers make this a query
            try:
                state = self._bus.state
            except NotImplementedError:
                return  # a driver that cannot tell
            except Exception as exc:
                self.last_error = f"bus state query failed: {describe(exc)}"
                if not self._state_failing:  # one event per run of failures, not one per query
                    self._event("bus_state_failed", self.last_error)
                self._state_failing = True
                return
            self._state_failing = False
            if state != self._state:
                if self._state is not None:
                    self._event("bus_state", getattr(state, "name", repr(state)))
                self._state = state

    @property
    def raw(self) -> can.BusABC | None:
        """The python-can bus underneath (``None`` while the bus is lost)."""
        return self._bus

    def add_observer(self, arbitration_id: int, extended: bool, handler: RxHandler, *,
                     coalesce: CoalesceKey | bool = True, flush: FlushKey | None = None) -> None:
        """Route frames with this wire id to ``handler``; one handler per id.

        ``coalesce`` says how a drain with :attr:`coalesce` on may keep only
        the newest of several frames on this id: ``True`` by the id alone, a
        function of the frame's payload (the node id of a payload-routed
        reply, the multiplexer value of a frame) to keep the newest per its
        value, ``False`` never (every frame is handed over). ``flush``: a
        :data:`FlushKey`; a kept frame whose key differs from a newer one's is
        handed over, in order, instead of being dropped."""
        key = route_key(arbitration_id, extended)
        if key in self._observers:
            raise ValueError(f"bus {self.name}: wire id 0x{arbitration_id:X} already has an observer")
        self._observers[key] = (handler, coalesce, flush)

    def add_masked_observer(self, arbitration_id: int, extended: bool, mask: int,
                            handler: RxHandler, *, coalesce: FrameKey | bool = True,
                            flush: FrameKey | None = None) -> None:
        """Route frames whose id, with only the bits of ``mask`` kept, is
        ``arbitration_id`` to ``handler``: a message whose other id bits
        carry data (a mode, fault bits, a torque). Looked at only when no
        exact observer (:meth:`add_observer`) takes the frame's id, so those
        cost nothing more. ``coalesce`` and ``flush`` are those of
        :meth:`add_observer`, functions of the frame (its id carries data):
        with ``True`` the frames of one masked id are kept one per drain."""
        key_mask = (mask & 0x1FFF_FFFF) | _EXTENDED_FLAG
        key = route_key(arbitration_id, extended) & key_mask
        for known, table in self._masked:
            if known == key_mask:
                break
        else:
            table = {}
            self._masked.append((key_mask, table))
        if key in table:
            raise ValueError(f"bus {self.name}: wire id 0x{arbitration_id:X} under mask "
                             f"0x{mask:X} already has an observer")
        table[key] = (handler, coalesce, flush)

    def remove_observer(self, arbitration_id: int, extended: bool) -> None:
        """Forget the observer of a wire id (its frames are unknown again);
        nothing if it has none. Not for the hot path: a scan of one device
        type after another on one bus."""
        self._observers.pop(route_key(arbitration_id, extended), None)

    def remove_masked_observer(self, arbitration_id: int, extended: bool, mask: int) -> None:
        """Forget a masked observer (see :meth:`remove_observer`); nothing if
        there is none."""
        key_mask = (mask & 0x1FFF_FFFF) | _EXTENDED_FLAG
        for known, table in self._masked:
            if known == key_mask:
                table.pop(route_key(arbitration_id, extended) & key_mask, None)
        self._masked = [(known, table) for known, table in self._masked if table]

    def poll_rx(self, max_frames: int, time_budget_ns: int) -> int:
        """Drain up to ``max_frames`` frames or until ``time_budget_ns`` has passed,
        whichever comes first, without waiting for new frames. Returns the count.

        Frames the bus's filters reject (counted in ``filtered``) do not end
        the drain and do not count toward ``max_frames``: the time budget
        bounds them.

        With :attr:`coalesce`, of the frames one drain finds on one wire id
        (one node of a payload-routed id), only the newest is decoded: the
        others are counted in ``coalesced`` (newest by timestamp when both are
        stamped, else the later to arrive). A backlog then costs one decode
        per id, and the state taken is the newest, as frame by frame."""
        self.maintain()
        clock = self._clock
        start = clock.now_ns()
        count = 0
        receive = self._receive
        take = self._take
        pending: _Pending | None = {} if self.coalesce else None
        self.drained = False
        bus = self._bus
        # The common case read without a call of our own per frame: the
        # backend's _recv_internal, no software filter to apply.
        fast = self._internal and self.up and bus is not None and bus.filters is None
        recv_internal = bus._recv_internal if fast and bus is not None else None
        received = False
        with self.lock:  # once per drain: observers and counters are the receive path's
            while count < max_frames:
                if recv_internal is not None:
                    try:
                        msg = recv_internal(0.0)[0]
                    except Exception as exc:
                        msg = self._receive_failed(exc)
                        recv_internal = None  # the rest of this drain the careful way
                    else:
                        if not received:  # a receive succeeded: any run of errors ended
                            received = True
                            self._rx_ok = True
                            self._rx_error_run = 0
                else:
                    msg = receive(0.0)
                if msg is None:
                    self.drained = True
                    break
                if msg is not _REJECTED:
                    count += 1
                    take(msg, pending)
                # judged after the handler ran: a slow handler ends the drain
                if clock.now_ns() - start >= time_budget_ns:
                    break
            if pending:
                now = clock.now_ns()
                dispatch = self._dispatch
                kept: Iterable[tuple[RxHandler, can.Message, Hashable, int]] = pending.values()
                if len(pending) > 1:
                    # oldest first: a kind's kept frame (its newest) may be newer than another
                    # kind's, and a route takes a frame older than its last one as out of order
                    kept = sorted(kept, key=_kept_stamp)
                for handler, msg, _, skipped in kept:
                    dispatch(handler, msg, now, skipped)
        return count

    def _receive(self, timeout_s: float) -> can.Message | None:
        """One frame (waiting up to ``timeout_s``), :data:`_REJECTED` for a
        frame the bus's filters rejected (counted), or ``None`` when there is
        none; errors are counted, and three in a row, or a fatal one, lose
        the bus.

        python-can's ``recv(0)`` returns ``None`` for a frame its software
        filter rejects, the same as for an empty queue, so a drain would stop
        at the first one. So the backend's ``_recv_internal`` (the call
        python-can documents for backends to implement, and ``recv`` makes)
        is called here directly, and the filter applied as ``recv`` does
        when the backend did not filter."""
        bus = self._bus
        if not self.up or bus is None:
            return None
        try:
            if self._internal:
                try:
                    msg, filtered = bus._recv_internal(timeout=timeout_s)
                except NotImplementedError:
                    self._internal = False  # a backend with only its own recv()
                    msg = bus.recv(timeout=timeout_s)
                else:
                    if msg is not None and not filtered and not bus._matches_filters(msg):
                        self.counters.filtered += 1
                        msg = _REJECTED
            else:
                msg = bus.recv(timeout=timeout_s)
        except Exception as exc:  # whatever the driver raises: counted, never raised
            self._count_rx_error(exc)
            return None
        self._rx_ok = True
        self._rx_error_run = 0
        return msg

    def _receive_failed(self, exc: Exception) -> can.Message | None:
        """After the drain's own ``_recv_internal`` call raised ``exc``: a
        backend with only its own ``recv`` is read through it from now on
        (what :meth:`_receive` gives); another error is counted."""
        if isinstance(exc, NotImplementedError):
            self._internal = False
            return self._receive(0.0)
        self._count_rx_error(exc)
        return None

    def _count_rx_error(self, exc: Exception) -> None:
        """Count a failed receive; three in a row, or a fatal one, lose the bus."""
        self.counters.rx_errors += 1
        self._rx_ok = False
        self.last_error = f"receive failed: {describe(exc)}"
        self._rx_error_run += 1
        if is_fatal(exc) or self._rx_error_run >= 3:
            self._lost(self.last_error)

    def _frame_bits(self, msg: can.Message) -> float:
        """:func:`~canplug.frame_timing.wire_bits` of a frame, looked up by its shape (computed once per shape)."""
        shape = (msg.is_remote_frame or msg.is_error_frame, msg.dlc, msg.is_extended_id, msg.is_fd,
                 msg.bitrate_switch)
        bits = self._bits.get(shape)
        if bits is None:
            bits = self._bits[shape] = wire_bits(msg, self.bitrate, self.data_bitrate)
        return bits

    def _tell_tap(self, msg: can.Message, sent: bool) -> None:
        tap = self.tap
        if tap is None:
            return
        try:
            tap(msg, sent)
        except Exception as exc:  # a recorder's fault must not reach the loop
            self.tap_errors += 1
            self.last_error = f"tap raised {describe(exc)}"

    def _take(self, msg: can.Message, pending: _Pending | None = None) -> None:
        """Count one received frame and hand it to its observer (or, coalescing,
        keep it as the newest of its id); the caller holds :attr:`lock`."""
        if self.tap is not None:
            self._tell_tap(msg, False)
        counters = self.counters
        counters.rx += 1
        try:
            remote, error = msg.is_remote_frame, msg.is_error_frame
            extended = msg.is_extended_id
            shape = (remote or error, msg.dlc, extended, msg.is_fd, msg.bitrate_switch)
            bits = self._bits.get(shape)
            counters.wire_bits += self._frame_bits(msg) if bits is None else bits
            key = msg.arbitration_id | _EXTENDED_FLAG if extended else msg.arbitration_id
        except Exception as exc:  # not a frame python-can could have made: a driver bug
            counters.malformed += 1
            self.last_error = f"unreadable frame from the driver: {describe(exc)}"
            return
        if error:
            counters.error_frames += 1
            self._event("error_frame", f"0x{msg.arbitration_id:X} {bytes(msg.data).hex()}")
            return
        if remote:
            counters.remote += 1
            return
        route = self._observers.get(key)
        if route is None:
            if self._masked:
                self._take_masked(msg, key, pending)
            else:
                counters.unknown_id += 1
            return
        handler, by, flush = route
        if pending is None or by is False:
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        slot: Hashable = key
        token: Hashable = None
        try:
            if by is not True:
                slot = (key, by(msg.data))
            if flush is not None:
                token = flush(msg.data)
        except Exception:  # a frame the node cannot be told from: dispatched, judged there
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        kept = pending.get(slot)
        if kept is None:  # the first of its kind in this drain (the common case: no call)
            pending[slot] = (handler, msg, token, 0)
            return
        self._merge_kept(pending, slot, kept, handler, msg, token)

    def _merge_kept(self, pending: _Pending, slot: Hashable,
                    kept: tuple[RxHandler, can.Message, Hashable, int], handler: RxHandler,
                    msg: can.Message, token: Hashable) -> None:
        """A second frame of one kind in a drain (:meth:`_take`, :meth:`_take_masked`):
        the newer kept, the older counted coalesced, unless their fault bits
        (``token``) differ, when the kept frame is seen first, in order."""
        if kept[2] != token:
            self._dispatch(kept[0], kept[1], self._clock.now_ns(), kept[3])
            pending[slot] = (handler, msg, token, 0)
            return
        self.counters.coalesced += 1
        stamp, before = msg.timestamp, kept[1].timestamp
        if stamp and before and 0 < before - stamp <= CLOCK_STEP_S:
            # reordered on its way in: the one kept is the newer
            pending[slot] = (handler, kept[1], token, kept[3] + 1)
            return
        pending[slot] = (handler, msg, token, kept[3] + 1)

    def _take_masked(self, msg: can.Message, key: int, pending: _Pending | None) -> None:
        """:meth:`_take` of a frame no exact observer takes: to the masked
        observer whose mask and id it matches, if any (first by mask, in the
        order the masks came; configurations whose masked ids overlap are
        refused before they run)."""
        for key_mask, table in self._masked:
            masked = key & key_mask
            entry = table.get(masked)
            if entry is not None:
                break
        else:
            self.counters.unknown_id += 1
            return
        handler, by, flush = entry
        if pending is None or by is False:
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        slot: Hashable = (key_mask, masked)
        token: Hashable = None
        try:
            if by is not True:
                slot = (key_mask, masked, by(msg))
            if flush is not None:
                token = flush(msg)
        except Exception:  # a frame the kind cannot be told of: dispatched, judged there
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        kept = pending.get(slot)
        if kept is None:  # the first of its kind in this drain (the common case: no call)
            pending[slot] = (handler, msg, token, 0)
            return
        self._merge_kept(pending, slot, kept, handler, msg, token)

    # ---- RX thread mode ---------------------------------------------------
    def start_rx_thread(self) -> None:
        """Receive from a background thread instead of :meth:`poll_rx`: it
        blocks in ``recv`` (releasing the GIL), hands every frame to its
        observer under :attr:`lock`, and reopens a lost bus. Hold the lock to
        read what the observers write.

        The thread does not die of a fault: an exception in one of its
        rounds is counted (``rx_thread_errors``), named in ``last_error`` and
        an ``rx_thread_error`` event, and it goes on. If it ends anyway (a
        ``SystemExit`` from a handler), :attr:`rx_thread_error` says why, an
        ``rx_thread_died`` event is logged and ``rx_healthy`` stays ``False``."""
        if self._rx_thread is not None:
            return
        self._rx_stop.clear()
        self.rx_thread_error = None
        self._rx_thread = threading.Thread(target=self._rx_run, name=f"canplug-rx-{self.name}",
                                           daemon=True)
        self._rx_thread.start()

    def stop_rx_thread(self) -> None:
        """Stop the receive thread, if any, and wait for it."""
        thread, self._rx_thread = self._rx_thread, None
        if thread is not None:
            self._rx_stop.set()
            thread.join()

    @property
    def rx_threaded(self) -> bool:
        """Whether the bus receives from its thread (started, not stopped;
        see :attr:`rx_thread_error` for one that ended on its own)."""
        return self._rx_thread is not None

    def _rx_run(self) -> None:
        try:
            while not self._rx_stop.is_set():
                try:
                    self._rx_round()
                except Exception as exc:  # the thread goes on; the fault is counted and shown
                    self.counters.rx_thread_errors += 1
                    self._rx_ok = False
                    self.last_error = f"receive thread: {describe(exc)}"
                    self._event("rx_thread_error", self.last_error)
                    self._rx_stop.wait(0.01)  # a fault that repeats must not spin
        except BaseException as exc:  # the thread ends: say so, as nobody else will
            self.rx_thread_error = f"receive thread ended: {describe(exc)}"
            self.last_error = self.rx_thread_error
            self._event("rx_thread_died", self.rx_thread_error)

    def _rx_round(self) -> None:
        self.maintain()
        if not self.up:
            self._rx_stop.wait(0.01)  # lost: the backoff decides when to try again
            return
        msg = self._receive(0.01)
        if msg is not None and msg is not _REJECTED:
            with self.lock:
                self._take(msg)

    def _dispatch(self, handler: RxHandler, msg: can.Message, now: int, skipped: int = 0) -> None:
        counters = self.counters
        try:
            known = handler(msg, now, skipped) if skipped else handler(msg, now)
        except FrameError as exc:
            counters.malformed += 1
            self.last_error = f"malformed frame 0x{msg.arbitration_id:X}: {exc}"
            return
        except Exception as exc:  # a plugin's conversion bug must not stop the loop
            counters.dispatch_errors += 1
            self.last_error = f"handler for 0x{msg.arbitration_id:X} raised {type(exc).__name__}: {exception_text(exc)}"
            return
        if known:
            counters.decoded += 1
        else:
            counters.unknown_id += 1

    def send(self, msg: can.Message, timeout_s: float) -> bool:
        """Send one frame; return whether the host TX path accepted it.

        A success means the frame entered the host transmit path, not that the
        device applied it. Transient errors (TX queue full, timeout) are
        retried until ``timeout_s`` has passed; then, or on any other error
        (whatever the driver raises, ``RuntimeError`` and ``AttributeError``
        included), the frame is counted as failed, never raised. An error
        that means the bus is gone marks it lost (see :meth:`maintain`).
        """
        bus = self._bus
        if not self.up or bus is None:
            self.counters.tx_errors += 1
            return False
        if not self._reads_only and type(msg.data) is not bytearray:
            msg.data = bytearray(msg.data)  # what this backend may write to
        if self.time_sends:
            return self._timed_send(bus, msg, timeout_s)
        try:
            bus.send(msg, timeout=timeout_s)
        except Exception as exc:  # the rare path: retries, counting, loss
            return self._send_failed(msg, timeout_s, exc)
        counters = self.counters
        counters.tx += 1
        counters.wire_bits += self._frame_bits(msg)
        self.tx_healthy = True
        if self.tap is not None:
            self._tell_tap(msg, True)
        return True

    def _timed_send(self, bus: can.BusABC, msg: can.Message, timeout_s: float) -> bool:
        """:meth:`send` with its whole call timed (:attr:`time_sends`): a driver
        that blocks inside its own send for room (SocketCAN with a timeout)."""
        clock = self._clock
        start = clock.now_ns()
        try:
            bus.send(msg, timeout=timeout_s)
        except Exception as exc:
            return self._send_failed(msg, timeout_s, exc, start)
        waited = clock.now_ns() - start
        counters = self.counters
        if waited > counters.tx_wait_max_ns:
            counters.tx_wait_max_ns = waited
        counters.tx += 1
        counters.wire_bits += self._frame_bits(msg)
        self.tx_healthy = True
        if self.tap is not None:
            self._tell_tap(msg, True)
        return True

    def _send_failed(self, msg: can.Message, timeout_s: float, exc: Exception,
                     start_ns: int | None = None) -> bool:
        """After a first send raised: retry transient errors until the frame's
        timeout (counted from now), else count the failure."""
        clock = self._clock
        first = clock.now_ns()
        deadline = first + round(timeout_s * 1e9)
        if start_ns is not None:
            first = start_ns
        try:
            return self._retry(msg, exc, deadline)
        finally:
            waited = clock.now_ns() - first
            if waited > self.counters.tx_wait_max_ns:
                self.counters.tx_wait_max_ns = waited

    def _retry(self, msg: can.Message, exc: Exception, deadline: int) -> bool:
        clock = self._clock
        while True:
            now = clock.now_ns()
            if is_transient(exc) and now < deadline:
                self.counters.tx_retries += 1
                clock.sleep_until(min(deadline, now + 50_000))
                bus = self._bus
                if not self.up or bus is None:
                    self.counters.tx_errors += 1
                    return False
                try:
                    bus.send(msg, timeout=max(0.0, (deadline - clock.now_ns()) / 1e9))
                except Exception as again:
                    exc = again
                    continue
                self.counters.tx += 1
                self.counters.wire_bits += self._frame_bits(msg)
                self.tx_healthy = True
                if self.tap is not None:
                    self._tell_tap(msg, True)
                return True
            self.counters.tx_errors += 1
            self.tx_healthy = False
            self.last_error = f"send 0x{msg.arbitration_id:X} failed: {describe(exc)}"
            if is_fatal(exc):
                self._lost(self.last_error)
            return False

    def close(self) -> None:
        """Stop the receive thread, shut the python-can bus down (idempotent);
        no reopen after this. Never raises what the driver's shutdown raises
        (it is named in ``last_error``)."""
        self._reopen = None
        self.stop_rx_thread()
        self._close_quietly()
