"""Write plans and the executor that sends them.

``write()`` builds a :class:`WritePlan` (what to send, how far apart, how long
each send may take, by when); :class:`FrameExecutor` carries it out. The
inter-frame delay is a minimum spacing, the receiver's protection: frame ``i``
is due at ``start + i * inter_frame_delay`` and never less than one delay after
frame ``i - 1`` began to send. Waits aim at absolute deadlines, so the time a
send takes is not added to the spacing; a wait that wakes late shifts the rest
of the plan later instead of bursting the frames it delayed to catch up.

Two modes. ``execute()`` (TX mode ``blocking``) sends the whole plan before
returning, waiting between frames. ``submit()`` (TX mode ``scheduled``) sends
what is due now and returns; the rest goes out from ``release_due()``, which
the control loop calls in its idle time (or :class:`ScheduledTxThread` for a
loop of the user's own). A newer plan supersedes frames of the previous one
still unsent; they are counted, never sent late.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from canplug.bus import CanBus
from canplug.clock import Clock

__all__ = ["bounded_timeout", "WritePlan", "ExecuteResult", "FrameExecutor", "ScheduledTxThread", "UnsentListener",
           "execute_interleaved", "Pacing", "PACING_TOLERANCE_NS", "PACING_TOLERANCE_SHARE"]

UnsentListener = Callable[[Any, can.Message], None]
"""Told the owner (``WritePlan.owners``) and the frame, for each frame not sent."""


@dataclass(frozen=True, slots=True)
class WritePlan:
    """What one ``write()`` sends.

    ``inter_frame_delay_ns`` spaces the frames; ``frame_timeout_ns`` bounds each
    send; frames not started by ``deadline_ns`` (if given) are skipped.
    ``owners`` (optional, one per frame, ``None`` for none) says whom to tell
    when a frame is not sent (see :attr:`FrameExecutor.on_unsent`).
    """

    frames: tuple[can.Message, ...]
    inter_frame_delay_ns: int = 0
    frame_timeout_ns: int = 1_000_000
    deadline_ns: int | None = None
    owners: tuple[Any, ...] = ()

    def owner(self, index: int) -> Any:
        """The owner of frame ``index``, or ``None``."""
        return self.owners[index] if index < len(self.owners) else None

    def offsets_ns(self) -> list[int]:
        """Planned send time of each frame relative to the plan's start."""
        return [i * self.inter_frame_delay_ns for i in range(len(self.frames))]

    @classmethod
    def of(cls, frames: Sequence[can.Message], *, inter_frame_delay_ns: int = 0,
           frame_timeout_ns: int = 1_000_000, deadline_ns: int | None = None,
           owners: Sequence[Any] = ()) -> WritePlan:
        """Build a plan from any sequence of frames."""
        if owners and len(owners) != len(frames):
            raise ValueError(f"WritePlan: expected one owner per frame ({len(frames)}), got {len(owners)}")
        return cls(tuple(frames), inter_frame_delay_ns, frame_timeout_ns, deadline_ns, tuple(owners))


@dataclass(frozen=True, slots=True)
class ExecuteResult:
    """Outcome of one plan: frames sent, failed (send refused), skipped (past
    the deadline)."""

    sent: int
    failed: int
    skipped: int

    @property
    def ok(self) -> bool:
        """True when every frame of the plan was accepted by the host TX path."""
        return self.failed == 0 and self.skipped == 0


PACING_TOLERANCE_NS = 50_000
"""A gap between two frames of a plan is *stretched* when it is longer than
the asked delay by more than this, or :data:`PACING_TOLERANCE_SHARE` of the
delay if that is more (a host's timer and wake-up noise below it)."""
PACING_TOLERANCE_SHARE = 0.1
_PACING_KEEP = 65_536
"""The most gaps :class:`Pacing` keeps for its percentiles (counts go on)."""


@dataclass
class Pacing:
    """How the real gaps between consecutive frames of a plan compared with
    the asked inter-frame delay (:attr:`FrameExecutor.pacing`; measured only
    when set: a subtraction and a comparison a frame).

    A gap is from one frame's send to the next one's (each taken as its wait
    ended). It is never shorter than asked; it is longer when a wait woke late
    or a send took longer than the delay: a host that is preempted (a busy
    machine) spaces the frames wider than asked, and a receiver then sees the
    wider spacing, not the asked one."""

    gaps: int = 0
    """Gaps measured (frames of a paced plan after its first)."""
    stretched: int = 0
    """Gaps longer than asked by more than the tolerance (see
    :data:`PACING_TOLERANCE_NS`)."""
    plans: int = 0
    """Paced plans with at least one gap."""
    plans_stretched: int = 0
    """Those with at least one stretched gap: a receiver never saw such a
    plan at the asked delay."""
    delay_ns: int = 0
    """The asked delay of the last gap measured."""
    gaps_ns: list[int] = field(default_factory=list)
    """The gaps themselves, the first ``65536`` (for percentiles)."""

    @staticmethod
    def tolerance_ns(delay_ns: int) -> int:
        """How much longer than ``delay_ns`` a gap may be and still count as paced."""
        return max(PACING_TOLERANCE_NS, round(PACING_TOLERANCE_SHARE * delay_ns))

    def add(self, gap_ns: int, delay_ns: int, first_gap: bool) -> bool:
        """Count one gap (``first_gap``: its plan's first); return whether it
        was stretched."""
        self.gaps += 1
        self.plans += first_gap
        self.delay_ns = delay_ns
        if len(self.gaps_ns) < _PACING_KEEP:
            self.gaps_ns.append(gap_ns)
        if gap_ns - delay_ns > self.tolerance_ns(delay_ns):
            self.stretched += 1
            return True
        return False

    def gap_percentile_ns(self, share: float) -> int | None:
        """The gap below which ``share`` of the kept gaps lie (``None``: none)."""
        if not self.gaps_ns:
            return None
        ordered = sorted(self.gaps_ns)
        return ordered[min(len(ordered) - 1, int(share * len(ordered)))]

    @property
    def stretched_plan_ratio(self) -> float:
        """The share of plans with a stretched gap (0 with none measured)."""
        return self.plans_stretched / self.plans if self.plans else 0.0


def bounded_timeout(timeout_s: float, deadline_ns: int | None, now_ns: int) -> float:
    """How long one send may wait for room in the TX path: the frame timeout,
    but never past the plan's deadline (a 10 s frame timeout with a full
    queue must not hold a cycle, nor a shutdown, for 10 s a frame)."""
    if deadline_ns is None:
        return timeout_s
    return min(timeout_s, max(0.0, (deadline_ns - now_ns) / 1e9))


class FrameExecutor:
    """Sends write plans on one bus with deadline-based pacing.

    The spacing holds across plans too: the first frame of a plan waits until
    one delay after the previous plan's last frame began to send.

    ``on_unsent``, if set, is called with the owner and the frame of every
    frame that is not sent: skipped past its plan's deadline, superseded by a
    newer plan, cancelled, or refused by the bus. (The system uses it so that
    a device is not owed a reply to a command that never left.) It is called
    after the executor's lock is released, from the thread that found out.
    """

    def __init__(self, bus: CanBus, clock: Clock, *, on_unsent: UnsentListener | None = None) -> None:
        self.bus = bus
        self.on_unsent = on_unsent
        self._clock = clock
        self.plans = 0
        self.frames_failed = 0
        self.frames_skipped = 0
        self.frames_superseded = 0
        self.plans_overlong = 0
        self._lock = threading.Lock()
        # the scheduled plan; _due holds the send time of each of its frames that
        # may still go (frames the deadline rules out are cut off), _next the next
        self._plan = WritePlan(())
        self._due: list[int] = []
        self._next = 0
        self._last_send_ns: int | None = None
        self._told: list[tuple[Any, can.Message]] = []
        self._wakeup = threading.Condition(self._lock)
        self.pacing: Pacing | None = None
        """Set (to a :class:`Pacing`) to measure the gaps between the frames
        of paced plans; ``None`` (the default): not measured."""
        self._pace_prev: int | None = None
        """Scheduled mode, measuring: when the current plan's previous frame went."""
        self._pace_marked = False
        """Scheduled mode: whether the current plan already counts as stretched."""

    def _pace(self, gap_ns: int, delay_ns: int, first_gap: bool, marked: bool) -> bool:
        """Count one gap in :attr:`pacing` (set); return whether its plan is
        now counted stretched (``marked``: it already was)."""
        pacing = self.pacing
        assert pacing is not None
        if pacing.add(gap_ns, delay_ns, first_gap) and not marked:
            pacing.plans_stretched += 1
            return True
        return marked

    def _first_due(self, now: int, delay: int) -> int:
        """When a new plan's first frame may go: now, or one delay after the
        previous frame began to send."""
        last = self._last_send_ns
        return now if last is None or not delay else max(now, last + delay)

    def execute(self, plan: WritePlan) -> ExecuteResult:
        """Send ``plan``'s frames in order, frame ``i`` no earlier than
        ``start + i * inter_frame_delay`` nor than one delay after frame
        ``i - 1`` began to send; none starts after the plan's deadline."""
        clock = self._clock
        send = self.bus.send
        timeout_s = plan.frame_timeout_ns / 1e9
        delay = plan.inter_frame_delay_ns
        deadline = plan.deadline_ns
        if not delay:
            return self._execute_unpaced(plan, timeout_s)
        with self._lock:
            start = self._first_due(clock.now_ns(), delay)
        ready = start
        sent = failed = 0
        frames = plan.frames
        pacing = self.pacing is not None
        marked = False
        try:
            for index, frame in enumerate(frames):
                due = max(start + index * delay, ready + delay) if index else start
                if deadline is not None and (due > deadline or clock.now_ns() > deadline):
                    # never block the caller past the deadline only to skip the frame
                    return self._skip_rest(plan, index, sent, failed)
                if clock.now_ns() < due:
                    clock.sleep_until(due)
                if pacing and index:
                    now = clock.now_ns()
                    marked = self._pace(now - ready, delay, index == 1, marked)
                    ready = now
                else:
                    ready = clock.now_ns()
                if deadline is not None and ready > deadline:  # the wait woke too late
                    return self._skip_rest(plan, index, sent, failed)
                with self._lock:
                    self._last_send_ns = ready
                if send(frame, bounded_timeout(timeout_s, deadline, ready)):
                    sent += 1
                else:
                    failed += 1
                    self._tell(plan, index)
            self._account(failed, 0)
            return ExecuteResult(sent, failed, 0)
        finally:
            self._flush()

    def _execute_unpaced(self, plan: WritePlan, timeout_s: float) -> ExecuteResult:
        """:meth:`execute` with no inter-frame delay: the frames straight through,
        the clock read only for a deadline."""
        clock = self._clock
        send = self.bus.send
        deadline = plan.deadline_ns
        sent = failed = 0
        try:
            for index, frame in enumerate(plan.frames):
                wait_s = timeout_s
                if deadline is not None:
                    now = clock.now_ns()
                    if now > deadline:
                        return self._skip_rest(plan, index, sent, failed)
                    wait_s = bounded_timeout(timeout_s, deadline, now)
                if send(frame, wait_s):
                    sent += 1
                else:
                    failed += 1
                    self._tell(plan, index)
            self._last_send_ns = clock.now_ns()
            self._account(failed, 0)
            return ExecuteResult(sent, failed, 0)
        finally:
            if self._told:
                self._flush()

    def _skip_rest(self, plan: WritePlan, index: int, sent: int, failed: int) -> ExecuteResult:
        skipped = len(plan.frames) - index
        for rest in range(index, len(plan.frames)):
            self._tell(plan, rest)
        self._account(failed, skipped)
        return ExecuteResult(sent, failed, skipped)

    # ---- scheduled mode ------------------------------------------------
    def submit(self, plan: WritePlan) -> ExecuteResult:
        """Schedule ``plan`` from now, send what is due at once, and return.

        Unsent frames of the previous plan are dropped and counted in
        ``frames_superseded``. A plan whose last frame would be due after its
        deadline is counted in ``plans_overlong``, and the frames due after the
        deadline are skipped at once (``frames_skipped``, and in the result):
        they could never go. Frames released late still keep the spacing (one
        goes out, the next is due a delay later); one that would then start
        past the deadline is skipped when its turn comes, never sent late.
        """
        try:
            with self._lock:
                self._drop_pending()
                now = self._clock.now_ns()
                first = self._first_due(now, plan.inter_frame_delay_ns)
                self._plan = plan
                self._due = [first + offset for offset in plan.offsets_ns()]
                self._next = 0
                self._pace_prev, self._pace_marked = None, False
                self.plans += 1
                skipped = 0
                if plan.deadline_ns is not None and self._due and self._due[-1] > plan.deadline_ns:
                    self.plans_overlong += 1
                    fits = bisect.bisect_right(self._due, plan.deadline_ns)
                    for index in range(fits, len(plan.frames)):
                        self._tell(plan, index)
                    skipped = len(plan.frames) - fits
                    self.frames_skipped += skipped
                    del self._due[fits:]
                result = self._release_locked(now)
                self._wakeup.notify_all()
            return ExecuteResult(result.sent, result.failed, result.skipped + skipped)
        finally:
            self._flush()

    def cancel(self) -> int:
        """Drop the unsent frames of the scheduled plan (counted as superseded)."""
        try:
            with self._lock:
                dropped = self._drop_pending()
                self._due, self._next = [], 0
                return dropped
        finally:
            self._flush()

    def _drop_pending(self) -> int:
        """Count the scheduled plan's unsent frames as superseded (lock held)."""
        dropped = len(self._due) - self._next
        self.frames_superseded += dropped
        for index in range(self._next, len(self._due)):
            self._tell(self._plan, index)
        return dropped

    def _tell(self, plan: WritePlan, index: int) -> None:
        """Note that frame ``index`` of ``plan`` was not sent (told in :meth:`_flush`)."""
        owner = plan.owner(index)
        if owner is not None and self.on_unsent is not None:
            self._told.append((owner, plan.frames[index]))

    def _flush(self) -> None:
        """Tell the owners of unsent frames, outside the lock (their handlers
        take the bus's lock, which a receive thread may hold a while)."""
        if not self._told or self.on_unsent is None:
            return
        with self._lock:
            told, self._told = self._told, []
        for owner, frame in told:
            self.on_unsent(owner, frame)

    def next_due_ns(self) -> int | None:
        """When the next scheduled frame is due, or ``None`` if none is pending."""
        with self._lock:
            return self._due[self._next] if self._next < len(self._due) else None

    def release_due(self) -> ExecuteResult:
        """Send every scheduled frame whose time has come."""
        try:
            with self._lock:
                return self._release_locked(self._clock.now_ns())
        finally:
            self._flush()

    def _release_locked(self, now: int) -> ExecuteResult:
        sent = failed = skipped = 0
        plan = self._plan
        deadline = plan.deadline_ns
        timeout_s = plan.frame_timeout_ns / 1e9
        due = self._due
        while self._next < len(due) and due[self._next] <= now:
            index = self._next
            frame = plan.frames[index]
            self._next += 1
            if deadline is not None and now > deadline:
                skipped += 1
                self._tell(plan, index)
            else:
                if self._next < len(due):
                    # late or not, the next frame keeps its distance from this one
                    due[self._next] = max(due[self._next], now + plan.inter_frame_delay_ns)
                if self.pacing is not None and plan.inter_frame_delay_ns:
                    prev = self._pace_prev
                    if prev is not None:
                        self._pace_marked = self._pace(now - prev, plan.inter_frame_delay_ns,
                                                       index == 1, self._pace_marked)
                    self._pace_prev = now
                self._last_send_ns = now
                if self.bus.send(frame, bounded_timeout(timeout_s, deadline, now)):
                    sent += 1
                else:
                    failed += 1
                    self._tell(plan, index)
            now = self._clock.now_ns()
        self.frames_failed += failed
        self.frames_skipped += skipped
        return ExecuteResult(sent, failed, skipped)

    def wake(self) -> None:
        """Wake a thread blocked in :meth:`wait_for_work`."""
        with self._lock:
            self._wakeup.notify_all()

    def wait_for_work(self, timeout_s: float) -> None:
        """Block until a plan is submitted or ``timeout_s`` passes (TX thread)."""
        with self._lock:
            if self._next >= len(self._due):
                self._wakeup.wait(timeout_s)

    def _account(self, failed: int, skipped: int) -> None:
        with self._lock:
            self.plans += 1
            self.frames_failed += failed
            self.frames_skipped += skipped


@dataclass
class _Job:
    """One bus's plan while several go together (:func:`execute_interleaved`)."""

    executor: FrameExecutor
    plan: WritePlan
    start: int
    due: int
    ready: int = 0
    index: int = 0
    sent: int = 0
    failed: int = 0
    result: ExecuteResult | None = None
    stretched: bool = False
    """Whether a gap of this plan was stretched (:attr:`FrameExecutor.pacing`)."""


def execute_interleaved(jobs: Sequence[tuple[FrameExecutor, WritePlan]], clock: Clock
                        ) -> list[ExecuteResult]:
    """Send several buses' plans together, as :meth:`FrameExecutor.execute`
    sends one: each bus keeps its own spacing, and the buses take turns, one
    frame each whose time has come, so a deadline cuts every bus alike (one
    after another, the buses sent last would lose every frame to it).
    Returns each plan's result, in order."""
    if len(jobs) == 1:
        executor, plan = jobs[0]
        return [executor.execute(plan)]
    if not any(plan.inter_frame_delay_ns for _, plan in jobs):
        return _interleave_unpaced(jobs, clock)
    now = clock.now_ns()
    states: list[_Job] = []
    for executor, plan in jobs:
        with executor._lock:
            first = executor._first_due(now, plan.inter_frame_delay_ns)
        states.append(_Job(executor, plan, first, first))
    pending = [job for job in states if job.plan.frames]
    for job in states:
        if not job.plan.frames:
            job.result = ExecuteResult(0, 0, 0)
    try:
        while pending:
            progressed = False
            for job in tuple(pending):
                now = clock.now_ns()
                if job.due > now:
                    continue
                plan = job.plan
                deadline = plan.deadline_ns
                if deadline is not None and (job.due > deadline or now > deadline):
                    job.result = job.executor._skip_rest(plan, job.index, job.sent, job.failed)
                    pending.remove(job)
                    continue
                if job.index and job.executor.pacing is not None and plan.inter_frame_delay_ns:
                    job.stretched = job.executor._pace(now - job.ready, plan.inter_frame_delay_ns,
                                                       job.index == 1, job.stretched)
                job.ready = now
                job.executor._last_send_ns = now
                if job.executor.bus.send(plan.frames[job.index],
                                         bounded_timeout(plan.frame_timeout_ns / 1e9, deadline, now)):
                    job.sent += 1
                else:
                    job.failed += 1
                    job.executor._tell(plan, job.index)
                job.index += 1
                progressed = True
                if job.index == len(plan.frames):
                    job.executor._account(job.failed, 0)
                    job.result = ExecuteResult(job.sent, job.failed, 0)
                    pending.remove(job)
                    continue
                delay = plan.inter_frame_delay_ns
                job.due = max(job.start + job.index * delay, job.ready + delay)
            if pending and not progressed:
                clock.sleep_until(min(job.due for job in pending))
    finally:
        for job in states:
            job.executor._flush()
    return [job.result if job.result is not None else ExecuteResult(0, 0, 0) for job in states]


def _interleave_unpaced(jobs: Sequence[tuple[FrameExecutor, WritePlan]], clock: Clock
                        ) -> list[ExecuteResult]:
    """:func:`execute_interleaved` with no inter-frame delay on any bus: in
    rounds, frame ``i`` of every plan that has one, the clock read only for a
    deadline; a plan whose deadline has passed skips the rest of its frames."""
    lanes = [(executor, plan, executor.bus.send, plan.frames, plan.frame_timeout_ns / 1e9,
              plan.deadline_ns) for executor, plan in jobs]
    sent = [0] * len(lanes)
    failed = [0] * len(lanes)
    results: list[ExecuteResult | None] = [None] * len(lanes)
    now_ns = clock.now_ns
    try:
        for index in range(max(len(plan.frames) for _, plan in jobs)):
            for lane, (executor, plan, send, frames, timeout_s, deadline) in enumerate(lanes):
                if index >= len(frames) or results[lane] is not None:
                    continue
                wait_s = timeout_s
                if deadline is not None:
                    now = now_ns()
                    if now > deadline:
                        results[lane] = executor._skip_rest(plan, index, sent[lane], failed[lane])
                        continue
                    wait_s = bounded_timeout(timeout_s, deadline, now)
                if send(frames[index], wait_s):
                    sent[lane] += 1
                else:
                    failed[lane] += 1
                    executor._tell(plan, index)
        now = now_ns()
        for lane, (executor, plan, *_) in enumerate(lanes):
            if sent[lane] or failed[lane]:
                executor._last_send_ns = now
            if results[lane] is None:
                if plan.frames:
                    executor._account(failed[lane], 0)
                results[lane] = ExecuteResult(sent[lane], failed[lane], 0)
    finally:
        for executor, *_ in lanes:
            executor._flush()
    return [result if result is not None else ExecuteResult(0, 0, 0) for result in results]


class ScheduledTxThread:
    """Releases a scheduled executor's frames from a background thread, for
    users who call ``write()`` from a loop of their own.

    It sleeps until each frame is due; the sleep releases the GIL, but its
    final spin (see :class:`~canplug.clock.MonotonicClock`) holds it briefly.
    Inside :class:`~canplug.loop.ControlLoop` no thread is needed: the loop
    releases frames cooperatively in its idle time.
    """

    def __init__(self, executor: FrameExecutor, clock: Clock) -> None:
        self._executor = executor
        self._clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="canplug-tx", daemon=True)

    def start(self) -> None:
        """Start releasing frames."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and wait for it."""
        self._stop.set()
        self._executor.wake()
        self._thread.join()

    def _run(self) -> None:
        executor = self._executor
        while not self._stop.is_set():
            due = executor.next_due_ns()
            if due is None:
                executor.wait_for_work(0.05)
                continue
            self._clock.sleep_until(due)
            executor.release_due()
