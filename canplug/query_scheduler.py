"""`QueryScheduler`: query-response traffic, outside the control path.

Each query of each device has its own rate (or is asked once, at start), a
response matcher (the response message's wire id, plus payload fields), a
timeout, retries, and a limit of queries in flight per device. The scheduler
never waits: :meth:`QueryScheduler.service` sends what is due and expires what
timed out, and returns; answers arrive through the normal receive path (the
system's ``read()``), which tells the scheduler. Inside
:class:`~canplug.loop.ControlLoop` it runs in the loop's idle time; a loop of
the user's own can run :class:`QueryThread` instead.

A query whose answer never comes is retried, then counted as failed (a missed
reply of its stream, which goes stale); it never blocks ``read()`` or
``write()``.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from typing import Any

from canplug.periodic_thread import PeriodicThread
from canplug.clock import Clock
from canplug.device import Device
from canplug.device_parts import Query
from canplug.system import CanSystem

__all__ = ["QueryCounters", "QueryScheduler", "QueryThread"]

_RETRY_ONCE_AFTER_NS = 1_000_000_000  # a failed ask-once query is asked again after 1 s
_SEND_TIMEOUT_S = 0.0  # never wait for room in the TX path: try again next service


@dataclass(slots=True)
class QueryCounters:
    """What happened to one query.

    ``sent``: request frames sent, retries included; ``answered``: answers in
    time; ``retries``: requests sent again after a timeout; ``failed``: rounds
    whose every attempt timed out; ``late``: answers after their timeout (or
    never asked for); ``send_errors``: requests the TX path refused (tried
    again at the next service); ``skipped``: rounds of a periodic query never
    asked because the next round fell due before this one could go: the
    device's in-flight limit was taken (another query retrying, say), the TX
    path refused the request (the bus down), or nobody serviced the scheduler.
    """

    sent: int = 0
    answered: int = 0
    retries: int = 0
    failed: int = 0
    late: int = 0
    send_errors: int = 0
    skipped: int = 0


@dataclass(eq=False)
class _Entry:
    device: Device
    query: Query
    period_ns: int | None
    next_due_ns: int | None = None
    sent_ns: int | None = None
    attempts: int = 0
    answered_once: bool = False

    def __post_init__(self) -> None:
        self.counters = QueryCounters()
        self.timeout_ns = round(self.query.spec.timeout_ms * 1e6)


class QueryScheduler:
    """Runs every device's queries of ``system`` (see the module docstring)."""

    def __init__(self, system: CanSystem, clock: Clock | None = None) -> None:
        self._system = system
        self._clock = clock if clock is not None else system.clock
        self._lock = threading.Lock()
        self._entries: list[_Entry] = []
        self._by_key: dict[tuple[str, str], _Entry] = {}
        for device in system.devices:
            if not device.queries:
                continue
            device.query_listener = self._on_answer
            for query in device.queries:
                rate = query.spec.rate_hz
                entry = _Entry(device, query, None if rate is None else round(1e9 / rate))
                self._entries.append(entry)
                self._by_key[(device.name, query.name)] = entry
        self._limit = {d.name: d.device_type.spec.max_queries_in_flight for d in system.devices}

    @property
    def active(self) -> bool:
        """Whether any device has queries."""
        return bool(self._entries)

    def start(self) -> None:
        """Make every query due now (call after ``activate()``)."""
        now = self._clock.now_ns()
        with self._lock:
            for entry in self._entries:
                entry.next_due_ns = now
                entry.sent_ns = None
                entry.attempts = 0

    def service(self) -> int:
        """Expire timed-out queries, send due ones; return how many frames were sent."""
        if not self._entries:
            return 0
        sent = 0
        failed: list[_Entry] = []
        with self._lock:
            now = self._clock.now_ns()
            in_flight: dict[str, int] = {}
            for entry in self._entries:
                if entry.sent_ns is not None:
                    if now - entry.sent_ns > entry.timeout_ns:
                        sent += self._expire(entry, now, failed)
                if entry.sent_ns is not None:
                    in_flight[entry.device.name] = in_flight.get(entry.device.name, 0) + 1
            for entry in self._entries:
                due = entry.next_due_ns
                name = entry.device.name
                if entry.sent_ns is None and due is not None and due <= now \
                        and in_flight.get(name, 0) < self._limit[name]:
                    entry.attempts = 0
                    if self._send(entry, now):
                        sent += 1
                        in_flight[name] = in_flight.get(name, 0) + 1
        # A failure is a miss of the query's stream. The stream is the receive
        # path's (under the bus lock, which is taken before ours there): mark it
        # after letting go of our lock, never while holding it.
        for entry in failed:
            with self._system.buses[entry.device.bus].lock:
                entry.query.stream.freshness.on_missed()
        return sent

    def _send(self, entry: _Entry, now: int) -> bool:
        bus = self._system.buses[entry.device.bus]
        if not bus.send(entry.device.query_message(entry.query), _SEND_TIMEOUT_S):
            entry.counters.send_errors += 1
            return False
        entry.counters.sent += 1
        entry.attempts += 1
        entry.sent_ns = now
        if entry.attempts == 1:  # the first attempt fixes when the next round is due
            period = entry.period_ns
            if period is None:
                entry.next_due_ns = None
            else:
                scheduled = entry.next_due_ns if entry.next_due_ns is not None else now
                due = scheduled + period
                if due > now:
                    entry.next_due_ns = due
                else:  # fell behind by whole rounds: skip them (counted), never burst
                    entry.counters.skipped += (now - scheduled) // period
                    entry.next_due_ns = now + period
        return True

    def _expire(self, entry: _Entry, now: int, failed: list[_Entry]) -> int:
        if entry.attempts <= entry.query.spec.retries:
            entry.counters.retries += 1
            entry.sent_ns = None
            return 1 if self._send(entry, now) else 0
        entry.counters.failed += 1
        failed.append(entry)
        entry.sent_ns = None
        if entry.period_ns is None:
            entry.next_due_ns = now + _RETRY_ONCE_AFTER_NS
        return 0

    def _on_answer(self, device: Device, query: str, now_ns: int) -> None:
        with self._lock:
            entry = self._by_key.get((device.name, query))
            if entry is None:
                return
            if entry.sent_ns is None:
                entry.counters.late += 1  # answered after its timeout, or unasked
                return
            entry.counters.answered += 1
            entry.answered_once = True
            entry.sent_ns = None

    def next_due_ns(self) -> int | None:
        """The next time :meth:`service` has something to do, or ``None``."""
        with self._lock:
            times = []
            for entry in self._entries:
                if entry.sent_ns is not None:
                    times.append(entry.sent_ns + entry.timeout_ns + 1)
                elif entry.next_due_ns is not None:
                    times.append(entry.next_due_ns)
            return min(times) if times else None

    def counters(self, device: str, query: str) -> QueryCounters:
        """The counters of one device's query."""
        return self._by_key[(device, query)].counters

    def snapshot(self) -> dict[str, dict[str, Any]]:
        """Per device, per query: counters and whether one is in flight."""
        out: dict[str, dict[str, Any]] = {}
        with self._lock:
            for entry in self._entries:
                out.setdefault(entry.device.name, {})[entry.query.name] = {
                    **asdict(entry.counters), "in_flight": entry.sent_ns is not None}
        return out


class QueryThread(PeriodicThread):
    """A background thread servicing ``scheduler`` every ``interval_s``, for
    loops of the user's own (:class:`~canplug.loop.ControlLoop` needs none)."""

    def __init__(self, scheduler: QueryScheduler, interval_s: float = 0.002) -> None:
        super().__init__("queries", interval_s, scheduler.service)
