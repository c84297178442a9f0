"""`ControlLoop`: a deadline-based periodic runner of read, update, write.

Cycle ``k`` is due at ``start + k * period`` (``due += period``, never
``sleep(period)``), so the rate does not drift with the time each cycle
takes. A cycle that ends after the next one is due counts as an overrun; if
the loop falls more than a period behind it re-anchors instead of bursting
to catch up.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from canplug.clock import Clock
from canplug.system import CanSystem, ReturnType

__all__ = ["Controller", "ControlLoop", "percentile"]

Controller = Callable[[float, float], None]
"""Called each cycle between read and write with (time since start, period), in seconds."""


def percentile(sorted_values: list[int], fraction: float) -> int:
    """Nearest-rank percentile of an already sorted, non-empty list."""
    index = min(len(sorted_values) - 1, max(0, round(fraction * (len(sorted_values) - 1))))
    return sorted_values[index]


class ControlLoop:
    """Runs ``system.read``, ``controller``, ``system.write`` at ``rate_hz``.

    ``idle`` (optional) runs after each write, before the wait: the place for
    work that must not delay the control path, such as pumping an inline
    simulator. Period statistics cover the last ``window`` cycles.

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
        if not rate_hz > 0:
            raise ValueError(f"ControlLoop: expected rate_hz > 0, got {rate_hz}")
        self.system = system
        self.rate_hz = rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self.controller = controller
        # the cycle wait and the paced-frame waits trade precision for CPU differently
        self.clock = clock if clock is not None else system.cycle_clock
        self.tx_clock = clock if clock is not None else system.clock
        self.idle = idle
        self.cycles = 0
        self.overruns = 0
        self.read_errors = 0
        self.write_errors = 0
        self._periods: deque[int] = deque(maxlen=window)
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._stop = False

    @property
    def last_cycle_s(self) -> float | None:
        """Start of the newest cycle, in seconds since the first one began."""
        if self._first_ns is None or self._last_ns is None:
            return None
        return (self._last_ns - self._first_ns) / 1e9

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (thread-safe)."""
        self._stop = True

    def run(
        self,
        *,
        duration_s: float | None = None,
        cycles: int | None = None,
        on_status: Callable[[ControlLoop], None] | None = None,
        status_interval_s: float = 0.25,
    ) -> None:
        """Run until ``duration_s`` has passed, ``cycles`` have run, or :meth:`stop`."""
        clock = self.clock
        tx_clock = self.tx_clock
        system = self.system
        controller = self.controller
        idle = self.idle
        period = self.period_ns
        period_s = period / 1e9
        start = clock.now_ns()
        end = None if duration_s is None else start + round(duration_s * 1e9)
        status_every = round(status_interval_s * 1e9)
        next_status = start + status_every
        due = start
        done = 0
        self._stop = False
        while not self._stop and (cycles is None or done < cycles):
            now = clock.now_ns()
            if end is not None and now >= end:
                break
            if self._last_ns is not None:
                self._periods.append(now - self._last_ns)
            else:
                self._first_ns = now
            self._last_ns = now
            t = (now - start) / 1e9
            if system.read(t, period_s) is not ReturnType.OK:
                self.read_errors += 1
            if controller is not None:
                controller(t, period_s)
            # Scheduled frames must start before the next cycle, which supersedes
            # them (in a late cycle: only what is due at once). A blocking write()
            # gets a period from its start, so a slow cycle still sends its commands.
            deadline = max(due + period - 1, clock.now_ns()) if system.tx_scheduled else None
            if system.write(t, period_s, deadline_ns=deadline) is not ReturnType.OK:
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
            next_tx = system.next_tx_due_ns()
            while next_tx is not None and next_tx < due:
                tx_clock.sleep_until(next_tx)
                system.release_tx()
                if idle is not None:
                    idle()
                next_tx = system.next_tx_due_ns()
            clock.sleep_until(due)

    def stats(self) -> dict[str, Any]:
        """Rate achieved, cycles, overruns, and period percentiles (µs)."""
        periods = sorted(self._periods)
        elapsed = (
            (self._last_ns - self._first_ns)
            if self._first_ns is not None and self._last_ns is not None else 0
        )
        return {
            "target_hz": self.rate_hz,
            "rate_hz": (self.cycles - 1) / (elapsed / 1e9) if elapsed > 0 else 0.0,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "read_errors": self.read_errors,
            "write_errors": self.write_errors,
            "period_p50_us": percentile(periods, 0.50) / 1e3 if periods else None,
            "period_p99_us": percentile(periods, 0.99) / 1e3 if periods else None,
            "period_max_us": periods[-1] / 1e3 if periods else None,
        }
