"""Injectable monotonic clocks.

All timing logic in canplug reads time through a :class:`Clock`, so tests can
drive it with :class:`FakeClock` instead of sleeping. Times are integer
nanoseconds from an arbitrary origin.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import time
from typing import Protocol

__all__ = ["Clock", "MonotonicClock", "FakeClock", "reduce_timer_slack"]

_PR_SET_TIMERSLACK = 29


def reduce_timer_slack(slack_ns: int = 1) -> bool:
    """Set this process's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``,
    unprivileged), so sleeps wake closer to their deadline (the default slack
    is 50 µs). Returns whether it took effect; elsewhere it does nothing."""
    if not sys.platform.startswith("linux"):
        return False
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    try:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        return int(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False

# Below this remaining time the wait spins instead of sleeping: time.sleep()
# overshoots by tens of microseconds on Linux, a spin does not.
_SPIN_THRESHOLD_NS = 200_000


class Clock(Protocol):
    """Source of monotonic time and of waits until a deadline."""

    def now_ns(self) -> int:
        """Return the current monotonic time in nanoseconds."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at ``deadline_ns`` or as soon as possible after it."""
        ...


class MonotonicClock:
    """The real clock: ``time.perf_counter_ns`` with a sleep-then-spin wait.

    The wait sleeps until shortly before the deadline and spins for the rest,
    so it is precise without burning a core for the whole wait.
    """

    def __init__(self, spin_threshold_ns: int = _SPIN_THRESHOLD_NS) -> None:
        self._spin_threshold_ns = spin_threshold_ns

    def now_ns(self) -> int:
        """Return ``time.perf_counter_ns()``."""
        return time.perf_counter_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        """Sleep, then spin, until ``deadline_ns``."""
        remaining = deadline_ns - time.perf_counter_ns()
        if remaining > self._spin_threshold_ns:
            time.sleep((remaining - self._spin_threshold_ns) / 1e9)
        while time.perf_counter_ns() < deadline_ns:
            pass


class FakeClock:
    """A clock that only moves when told to; waits advance it to the deadline.

    ``waits`` records every deadline passed to :meth:`sleep_until`, so tests can
    check pacing without sleeping.
    """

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
