"""Injectable monotonic clocks.

All timing logic in canplug reads time through a :class:`Clock`, so tests can
drive it with :class:`FakeClock` instead of sleeping. Times are integer
nanoseconds from an arbitrary origin.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
import time
from collections import deque
from typing import Protocol

__all__ = ["Clock", "MonotonicClock", "SpinThreshold", "FakeClock", "reduce_timer_slack",
           "is_real_time", "arrival_ns"]

_PR_SET_TIMERSLACK = 29


def reduce_timer_slack(slack_ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``,
    unprivileged; threads it starts later inherit it), so sleeps wake closer
    to their deadline (the default slack is 50 µs; 0 restores the default).
    Returns whether it took effect; elsewhere it does nothing."""
    if not sys.platform.startswith("linux"):
        return False
    libc = _libc()
    if libc is None:
        return False
    try:
        return int(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)) == 0
    except AttributeError:
        return False


@functools.cache
def _libc() -> ctypes.CDLL | None:
    # looked up once: find_library may start a subprocess, which must not
    # happen (nor inherit a real-time policy) in the middle of a run
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None

# Where the adaptive spin threshold starts: at its floor, so that the first
# waits sleep and the threshold learns this machine's sleep lateness from them.
# It only learns from waits longer than itself: started higher than the
# lateness, waits shorter than the start would never sleep, never teach it,
# and spin in full for good.
_INITIAL_SPIN_NS = 10_000


class Clock(Protocol):
    """Source of monotonic time and of waits until a deadline."""

    def now_ns(self) -> int:
        """Return the current monotonic time in nanoseconds."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at ``deadline_ns`` or as soon as possible after it."""
        ...


class SpinThreshold:
    """How long before a deadline a wait stops sleeping and starts spinning.

    ``time.sleep`` wakes late by an amount that depends on the machine (tens
    of microseconds with a 1 ns timer slack, ~85 µs with Linux's default 50 µs
    slack, far more on a loaded VM). A fixed threshold either spins needlessly
    or misses deadlines; this one learns: it keeps the last ``window`` observed
    lateness values and uses their ``quantile`` plus ``margin_ns``, bounded by
    ``floor_ns`` and ``ceiling_ns``, recomputed every ``every`` samples.
    A ``fixed_ns`` threshold never changes.

    The ceiling matters on shared machines: a VM's rare stalls of hundreds of
    microseconds would otherwise pull a high quantile up until every wait
    spins for most of its length, and spinning cannot prevent such a stall.
    """

    def __init__(
        self,
        *,
        fixed_ns: int | None = None,
        initial_ns: int = _INITIAL_SPIN_NS,
        quantile: float = 0.9,
        margin_ns: int = 5_000,
        floor_ns: int = 10_000,
        ceiling_ns: int = 200_000,
        window: int = 256,
        every: int = 32,
    ) -> None:
        if not 0.0 < quantile <= 1.0:
            raise ValueError(f"SpinThreshold: expected 0 < quantile <= 1, got {quantile}")
        if ceiling_ns < floor_ns:
            raise ValueError(f"SpinThreshold: expected ceiling_ns >= floor_ns ({floor_ns}), got {ceiling_ns}")
        self.fixed = fixed_ns is not None
        self.value_ns = fixed_ns if fixed_ns is not None else initial_ns
        self._quantile = quantile
        self._margin_ns = margin_ns
        self._floor_ns = floor_ns
        self._ceiling_ns = ceiling_ns
        self.observed = 0
        """How many sleeps it has learned from."""
        self._samples: deque[int] = deque(maxlen=window)
        self._every = every
        self._pending = 0

    def observe(self, lateness_ns: int) -> None:
        """Record how late one sleep woke (negative values count as 0)."""
        if self.fixed:
            return
        self.observed += 1
        self._samples.append(max(0, lateness_ns))
        self._pending += 1
        if self._pending >= self._every:
            self._pending = 0
            ordered = sorted(self._samples)
            high = ordered[min(len(ordered) - 1, int(self._quantile * len(ordered)))]
            self.value_ns = min(self._ceiling_ns, max(self._floor_ns, high + self._margin_ns))


class MonotonicClock:
    """The real clock: ``time.perf_counter_ns`` with a sleep-then-spin wait.

    The wait sleeps until the spin threshold before the deadline and spins for
    the rest, so it is precise without burning a core for the whole wait. By
    default the threshold adapts to the sleep lateness this machine shows
    (:class:`SpinThreshold`): ``spin_quantile`` trades CPU for precision
    (0.9, the default, covers nine sleeps in ten; 0.99 all but one in a
    hundred and spins longer), ``spin_ceiling_ns`` bounds it.
    ``spin_threshold_ns`` fixes the threshold instead.
    """

    real_time = True
    """Its time passes as the wall clock's does: a frame stamped on the wall
    clock can be placed on it (see :func:`is_real_time`)."""

    def __init__(self, spin_threshold_ns: int | None = None, *, spin_quantile: float = 0.9,
                 spin_ceiling_ns: int = 200_000) -> None:
        self.spin = SpinThreshold(fixed_ns=spin_threshold_ns, quantile=spin_quantile,
                                  ceiling_ns=spin_ceiling_ns)
        if type(self).now_ns is MonotonicClock.now_ns:
            # the builtin itself: the hot paths read the clock per frame, and a
            # method around it costs a Python call each time
            self.now_ns = time.perf_counter_ns  # type: ignore[method-assign]

    def now_ns(self) -> int:
        """Return ``time.perf_counter_ns()``."""
        return time.perf_counter_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        """Sleep, then spin, until ``deadline_ns``."""
        spin = self.spin
        wake_at = deadline_ns - spin.value_ns
        now = time.perf_counter_ns()
        if wake_at > now:
            time.sleep((wake_at - now) / 1e9)
            spin.observe(time.perf_counter_ns() - wake_at)
        while time.perf_counter_ns() < deadline_ns:
            pass


class FakeClock:
    """A clock that only moves when told to; waits advance it to the deadline.

    ``waits`` records every deadline passed to :meth:`sleep_until`, so tests can
    check pacing without sleeping.
    """

    real_time = False

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self._now = start_ns
        self.waits: list[int] = []

    def now_ns(self) -> int:
        """Return the fake time."""
        return self._now

    def sleep_until(self, deadline_ns: int) -> None:
        """Record the deadline and jump to it (never backwards)."""
        self.waits.append(deadline_ns)
        if deadline_ns > self._now:
            self._now = deadline_ns

    def advance(self, seconds: float) -> None:
        """Move the fake time forward by ``seconds``."""
        if seconds < 0:
            raise ValueError(f"FakeClock.advance: expected seconds >= 0, got {seconds}")
        self._now += round(seconds * 1e9)

    def set_ns(self, now_ns: int) -> None:
        """Set the fake time; it may not move backwards."""
        if now_ns < self._now:
            raise ValueError(f"FakeClock.set_ns: time may not go back ({now_ns} < {self._now})")
        self._now = now_ns


def is_real_time(clock: object) -> bool:
    """Whether ``clock``'s time passes as the wall clock's (its ``real_time``
    attribute; ``False`` for a clock that does not say): only then is a
    frame stamped on the wall clock (SocketCAN's, udp_multicast's kernel
    stamps) placed on it by the wall clock's offset."""
    return bool(getattr(clock, "real_time", False))


_WALL_SLACK_NS = 1_000_000  # a wall stamp up to 1 ms ahead of the host's reading of it


def arrival_ns(stamp: object, now_ns: int, wall: bool = False, offset_ns: int | None = None, *,
               window_ns: int = 1_000_000_000) -> int:
    """When a frame drained at ``now_ns`` (the host's clock) arrived: its own
    stamp when that is on the host's clock (the simulator's, a replay's) or,
    with ``wall`` (the host's clock runs in real time), on the wall clock
    (SocketCAN's and udp_multicast's kernel stamps), within ``window_ns``
    before the drain (1 s: :data:`canplug.bus.CLOCK_STEP_S`, no receive
    path delays a frame longer); else the drain's time (an adapter's own
    clock, no stamp). ``offset_ns``, when given, is how the stamps' clock
    stands against the host's (a replay: the log's clock moved to the
    replay's start), and decides."""
    if type(stamp) is not float:
        if not isinstance(stamp, int | float) or isinstance(stamp, bool):
            return now_ns
        stamp = float(stamp)
    ns = stamp * 1e9  # a float: NaN and infinities fail every comparison below
    if offset_ns is not None:
        ns += offset_ns
        if now_ns - window_ns <= ns <= now_ns + _WALL_SLACK_NS:
            return min(round(ns), now_ns)
        return now_ns
    if now_ns - window_ns <= ns <= now_ns:
        return round(ns)  # a stamp of whole ns (the simulator's) comes back whole
    if wall and ns > 0:
        ns -= time.time_ns() - now_ns  # the wall clock's time on the host's
        if now_ns - window_ns <= ns <= now_ns + _WALL_SLACK_NS:
            return min(round(ns), now_ns)
    return now_ns
