"""`ControlLoop`: a deadline-based periodic runner of read, update, write.

Cycle ``k`` is due at ``start + k * period`` (``due += period``, never
``sleep(period)``), so the rate does not drift with the time each cycle
takes. A cycle that ends after the next one is due counts as an overrun; if
the loop falls more than a period behind it re-anchors instead of bursting
to catch up.

A stop (:meth:`ControlLoop.stop`, from another thread or a signal handler)
or the end of ``duration_s`` ends even a long wait for the next cycle: waits
longer than :data:`WAIT_CHUNK_NS` are cut into chunks, each followed by a look
at the stop flag, and no wait goes past the run's end.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable
from itertools import accumulate
from operator import add

from canplug.clock import Clock
from canplug.snapshot import LoopStats
from canplug.system import CanSystem, ReturnType

__all__ = ["Controller", "ControlLoop", "PeriodHistogram", "percentile", "period_ns", "MAX_PERIOD_S",
           "WAIT_CHUNK_NS"]

MAX_PERIOD_S = 3600.0
"""The longest loop period (the lowest rate is one cycle an hour): a control
loop slower than that is a mistake, and larger periods overflow the clock's
arithmetic long before they mean anything."""

WAIT_CHUNK_NS = 50_000_000
"""A wait for the next cycle longer than this (50 ms) is cut into chunks of at
most this length, with a look at the stop flag after each: how promptly a stop
is noticed in a slow loop. Shorter waits (every period under 50 ms, i.e. any
loop of 20 Hz or more) are one precise sleep-then-spin wait, as before."""

Controller = Callable[[float, float], None]
"""Called each cycle between read and write with (time since start, period), in seconds:
the period measured since the last cycle, at least the loop's."""


def percentile(sorted_values: list[int], fraction: float) -> int:
    """Nearest-rank percentile of an already sorted, non-empty list."""
    index = min(len(sorted_values) - 1, max(0, round(fraction * (len(sorted_values) - 1))))
    return sorted_values[index]


class PeriodHistogram:
    """Percentiles of durations (ns) at a bounded cost: O(1) per value added, a
    query bounded by the number of bins, whatever the number of values.

    Values go into log-spaced bins, HDR-histogram style: below 256 ns one bin
    per nanosecond; above, :data:`SUB_BINS` bins per power of two, so a bin
    spans at most 1/128 of its lower bound. A percentile is the midpoint of
    the bin holding the value of that nearest rank (the rank
    :func:`percentile` takes), hence within 1/256 (0.4 %) of the exact
    percentile, relative; the maximum is exact.

    The window: values go into a current histogram; when it holds ``window``
    values it becomes the previous one and a new current one starts. A query
    covers both: the last ``window`` to ``2 * window`` values (with ``window``
    ``None``, every value since the start or :meth:`clear`).
    """

    SUB_BITS = 7  # add() inlines index() with these numbers
    SUB_BINS = 1 << SUB_BITS
    """Bins per power of two above 256 ns (the resolution: 1/128 of an octave's base)."""
    BINS = (64 - SUB_BITS) * SUB_BINS + 2 * SUB_BINS
    """Enough for any 64-bit value; larger ones count in the top bin (the max stays exact)."""

    def __init__(self, window: int | None = None) -> None:
        if window is not None and window < 1:
            raise ValueError(f"PeriodHistogram: expected a window >= 1 or None, found {window!r}")
        self.window = window
        self.clear()

    def clear(self) -> None:
        """Forget every value."""
        self._current = [0] * self.BINS
        self._previous: list[int] | None = None
        self._count = 0  # in the current histogram
        self._previous_count = 0
        self._lo = self.BINS  # the lowest and highest bins used in the current histogram
        self._hi = -1
        self._previous_span = (self.BINS, -1)  # and in the previous one
        self._max: int | None = None
        self._previous_max: int | None = None

    @classmethod
    def index(cls, value: int) -> int:
        """The bin of ``value`` (>= 0)."""
        if value < 2 * cls.SUB_BINS:
            return max(value, 0)
        shift = value.bit_length() - cls.SUB_BITS - 1
        return min((shift << cls.SUB_BITS) + (value >> shift), cls.BINS - 1)

    @classmethod
    def midpoint(cls, index: int) -> int:
        """The middle of bin ``index`` (its value, below 256 ns)."""
        if index < 2 * cls.SUB_BINS:
            return index
        shift, sub = divmod(index, cls.SUB_BINS)
        shift -= 1
        low = (sub + cls.SUB_BINS) << shift
        return low + ((1 << shift) >> 1)

    def add(self, value: int) -> None:
        """Count one value (ns): O(1)."""
        if value < 256:  # index(), inlined: this runs every cycle
            index = value if value > 0 else 0
        else:
            shift = value.bit_length() - 8
            index = (shift << 7) + (value >> shift)
            if index >= self.BINS:
                index = self.BINS - 1
        if self._count == self.window:
            self._previous, self._previous_count = self._current, self._count
            self._previous_max, self._previous_span = self._max, (self._lo, self._hi)
            self._current, self._count, self._max = [0] * self.BINS, 0, None
            self._lo, self._hi = self.BINS, -1
        self._current[index] += 1
        self._count += 1
        if self._max is None or value > self._max:
            self._max = value
        if index < self._lo:
            self._lo = index
        if index > self._hi:
            self._hi = index

    def __len__(self) -> int:
        """How many values a query covers."""
        return self._count + self._previous_count

    @property
    def max(self) -> int | None:
        """The largest value the window covers, exact (``None`` when empty)."""
        values = [m for m in (self._max, self._previous_max) if m is not None]
        return max(values) if values else None

    def percentiles(self, fractions: tuple[float, ...]) -> list[int | None]:
        """Nearest-rank percentiles (``fraction`` in [0, 1]) of the values the
        window covers, each within 0.4 % of the exact one (never above the
        maximum); ``None`` each when empty."""
        total = len(self)
        if not total:
            return [None] * len(fractions)
        lo, hi = min(self._lo, self._previous_span[0]), max(self._hi, self._previous_span[1]) + 1
        counts = self._current[lo:hi]
        if self._previous is not None:
            counts = list(map(add, counts, self._previous[lo:hi]))
        cumulative = list(accumulate(counts))
        top = self.max
        out: list[int | None] = []
        for fraction in fractions:
            rank = min(total - 1, max(0, round(fraction * (total - 1))))
            value = self.midpoint(lo + bisect_right(cumulative, rank))
            out.append(value if top is None else min(value, top))
        return out


def period_ns(rate_hz: float) -> int:
    """The period of a loop at ``rate_hz``, in whole nanoseconds. Raises
    :class:`ValueError` for a rate that is not a finite number above
    ``1 / MAX_PERIOD_S`` Hz (one cycle an hour) or whose period rounds to 0 ns."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)
            and rate_hz * MAX_PERIOD_S >= 1.0):
        raise ValueError(f"expected a loop rate of at least {1 / MAX_PERIOD_S:.6g} Hz "
                         f"(one cycle an hour) and finite, found {rate_hz!r}")
    period = round(1e9 / rate_hz)
    if period < 1:
        raise ValueError(f"expected a loop rate of at most 1e9 Hz (a period of 1 ns), found {rate_hz!r}")
    return period


def _seconds_ns(name: str, seconds: float, *, minimum: float) -> int:
    """``seconds`` as whole nanoseconds, refused if not finite or below ``minimum``."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds >= minimum):
        raise ValueError(f"ControlLoop.run: expected {name} to be a finite number of seconds "
                         f">= {minimum:g}, found {seconds!r}")
    return round(seconds * 1e9)


class ControlLoop:
    """Runs ``system.read``, ``controller``, ``system.write`` at ``rate_hz``.

    ``idle`` (optional) runs after each write, before the wait: the place for
    work that must not delay the control path, such as pumping an inline
    simulator. Period statistics (:class:`PeriodHistogram`: within 0.4 % of
    the exact percentiles, at a bounded cost) cover the last ``window`` to
    ``2 * window`` cycles.

    It waits for the next cycle on ``system.cycle_clock`` and between paced
    frames on ``system.clock`` (see ``timing`` in the configuration), or on
    ``clock`` for both when given.
    """

    def __init__(
        self,
        system: CanSystem,
        rate_hz: float,
        controller: Controller | None = None,
        *,
        clock: Clock | None = None,
        idle: Callable[[], object] | None = None,
        window: int = 20_000,
    ) -> None:
        try:
            self.period_ns = period_ns(rate_hz)
        except ValueError as exc:
            raise ValueError(f"ControlLoop: {exc}") from None
        self.system = system
        self.rate_hz = rate_hz
        self.controller = controller
        # the cycle wait and the paced-frame waits trade precision for CPU differently
        self.clock = clock if clock is not None else system.cycle_clock
        self.tx_clock = clock if clock is not None else system.clock
        self.idle = idle
        self.cycles = 0
        self.overruns = 0
        self.read_errors = 0
        self.write_errors = 0
        self._periods = PeriodHistogram(window)
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._stop = False

    @property
    def cycle_start_ns(self) -> int | None:
        """When the newest cycle began (its ``read()``), on the loop's clock."""
        return self._last_ns

    @property
    def last_cycle_s(self) -> float | None:
        """Start of the newest cycle, in seconds since the first one began."""
        if self._first_ns is None or self._last_ns is None:
            return None
        return (self._last_ns - self._first_ns) / 1e9

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle, or at once if it
        is waiting for the next one. Thread-safe, and safe in a signal handler
        (it only sets a flag). A stop asked before :meth:`run` makes the next
        run return before its first cycle; each run clears the request as it
        returns."""
        self._stop = True

    @property
    def stopping(self) -> bool:
        """Whether a stop has been asked and :meth:`run` has not yet returned for it."""
        return self._stop

    def _wait_until(self, clock: Clock, deadline_ns: int) -> None:
        """Wait until ``deadline_ns`` on ``clock``, or until a stop is asked.

        A long wait goes in chunks of :data:`WAIT_CHUNK_NS` with a look at the
        stop flag after each (a signal handler cannot cut a sleep short: Python
        resumes the sleep after running it); the last stretch is one precise
        ``sleep_until``."""
        while not self._stop:
            now = clock.now_ns()
            if deadline_ns - now <= WAIT_CHUNK_NS:
                clock.sleep_until(deadline_ns)
                return
            clock.sleep_until(now + WAIT_CHUNK_NS)

    def run(
        self,
        *,
        duration_s: float | None = None,
        cycles: int | None = None,
        on_status: Callable[[ControlLoop], None] | None = None,
        status_interval_s: float = 0.25,
    ) -> None:
        """Run until ``duration_s`` has passed, ``cycles`` have run, or :meth:`stop`.

        ``duration_s`` (>= 0) and ``status_interval_s`` (> 0) must be finite;
        :class:`ValueError` otherwise. Neither a long period nor a long wait
        keeps the loop past ``duration_s`` or past a stop."""
        duration_ns = None if duration_s is None else _seconds_ns("duration_s", duration_s, minimum=0.0)
        status_every = _seconds_ns("status_interval_s", status_interval_s, minimum=1e-9)
        try:
            self._run(duration_ns, cycles, on_status, max(1, status_every))
        finally:
            self._stop = False  # the request is spent: a later run() runs again

    def _run(self, duration_ns: int | None, cycles: int | None,
             on_status: Callable[[ControlLoop], None] | None, status_every: int) -> None:
        clock = self.clock
        tx_clock = self.tx_clock
        system = self.system
        controller = self.controller
        idle = self.idle
        period = self.period_ns
        period_s = period / 1e9
        start = clock.now_ns()
        end = None if duration_ns is None else start + duration_ns
        next_status = start + status_every
        due = start
        done = 0
        while not self._stop and (cycles is None or done < cycles):
            now = clock.now_ns()
            if end is not None and now >= end:
                break
            # read(), the controller and write() are given the period measured
            # since the last cycle, as ros2_control does, but never less than
            # the loop's: a loop that cannot hold its rate drains and sends for
            # as long as its cycles really last (see CanSystem.rx_budget_ns)
            measured_s = period_s
            if self._last_ns is not None:
                self._periods.add(now - self._last_ns)
                measured_s = max(period_s, (now - self._last_ns) / 1e9)
            else:
                self._first_ns = now
            self._last_ns = now
            t = (now - start) / 1e9
            if system.read(t, measured_s) is not ReturnType.OK:
                self.read_errors += 1
            if controller is not None:
                controller(t, measured_s)
            # Scheduled frames must start before the next cycle, which supersedes
            # them (in a late cycle: only what is due at once). A blocking write()
            # gets a period from its start, so a slow cycle still sends its commands.
            deadline = max(due + period - 1, clock.now_ns()) if system.tx_scheduled else None
            if system.write(t, measured_s, deadline_ns=deadline) is not ReturnType.OK:
                self.write_errors += 1
            if idle is not None:
                idle()
            done += 1
            self.cycles += 1
            after = clock.now_ns()
            if on_status is not None and after >= next_status:
                on_status(self)
                next_status += status_every
            due += period
            if after > due:
                self.overruns += 1
                if after - due > period:
                    due = after  # re-anchor: never burst to catch up
            # Scheduled TX: release paced frames in this idle time, one thread
            # doing everything in turn (no second thread spinning on the GIL).
            # A stop leaves what is unsent to the deactivation, which drops it.
            wake = due if end is None else min(due, end)
            next_tx = system.next_tx_due_ns()
            while next_tx is not None and next_tx < wake and not self._stop:
                tx_clock.sleep_until(next_tx)
                system.release_tx()
                if idle is not None:
                    idle()
                next_tx = system.next_tx_due_ns()
            self._wait_until(clock, wake)

    def stats(self) -> LoopStats:
        """Rate achieved, cycles, overruns, and period percentiles (µs): a
        bounded cost (no sort), see :class:`PeriodHistogram`."""
        periods = self._periods
        p50, p99 = periods.percentiles((0.50, 0.99))
        top = periods.max
        elapsed = (
            (self._last_ns - self._first_ns)
            if self._first_ns is not None and self._last_ns is not None else 0
        )
        return {
            "target_hz": self.rate_hz,
            "rate_hz": (self.cycles - 1) / (elapsed / 1e9) if elapsed > 0 else 0.0,
            "elapsed_s": elapsed / 1e9,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "read_errors": self.read_errors,
            "write_errors": self.write_errors,
            "period_p50_us": None if p50 is None else p50 / 1e3,
            "period_p99_us": None if p99 is None else p99 / 1e3,
            "period_max_us": None if top is None else top / 1e3,
        }
