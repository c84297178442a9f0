"""The command watchdog: the devices are made safe when ``write()`` stops.

If ``write()`` is not called for ``tx.command_timeout_ms`` while the system
is active (the controller hung, the process is stuck in a callback), the
watchdog fires once: every device's zero command and ``on_watchdog``
actions. The next ``write()`` re-enables the devices (their ``on_recover``
actions) before commanding them again. It is checked from a background
thread (which sleeps, releasing the GIL) or by calling
:meth:`CanSystem.check_watchdog <canplug.system.CanSystem.check_watchdog>`.

It can also be applied on purpose, whatever the timeout (the command
publisher of a ROS 2 bridge went away): :meth:`CanSystem.trip_watchdog
<canplug.system.CanSystem.trip_watchdog>` fires it at once and holds it, so
``write()`` commands nothing until :meth:`CanSystem.release_watchdog
<canplug.system.CanSystem.release_watchdog>`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from canplug.periodic_thread import PeriodicThread

__all__ = ["CommandWatchdog"]

_log = logging.getLogger(__name__)


class CommandWatchdog:
    """The watchdog's state: when ``write()`` last ran, whether it fired.

    ``timeout_ns`` ``None`` disables it. The system holds its TX lock around
    :meth:`note_write`, :meth:`expire` and :meth:`rearm`.
    """

    def __init__(self, timeout_ns: int | None) -> None:
        self.timeout_ns = timeout_ns
        self.last_write_ns = 0
        self.tripped = False
        """Fired, and the devices not yet re-enabled."""
        self.trips = 0
        self.held = False
        """Applied on purpose (:meth:`trip`): ``write()`` commands nothing
        until :meth:`release`."""
        self.held_reason: str | None = None
        """Why it holds (the reason :meth:`trip` was given), while it does."""
        self._thread: PeriodicThread | None = None
        self._stopped: PeriodicThread | None = None  # kept after stop(), for the snapshot
        self._failures_seen = 0

    @property
    def enabled(self) -> bool:
        """Whether a timeout is set."""
        return self.timeout_ns is not None

    def note_write(self, now_ns: int) -> None:
        """``write()`` ran at ``now_ns``."""
        self.last_write_ns = now_ns

    def expire(self, now_ns: int) -> bool:
        """Whether the watchdog fires now (once per silence): marks it tripped."""
        if self.timeout_ns is None or self.tripped or now_ns - self.last_write_ns <= self.timeout_ns:
            return False
        self.tripped = True
        self.trips += 1
        _log.warning("command watchdog fired: no write() for %.1f ms (tx.command_timeout_ms %g): "
                     "zero commands and on_watchdog actions go out (trip %d)",
                     (now_ns - self.last_write_ns) / 1e6, self.timeout_ns / 1e6, self.trips)
        return True

    def trip(self, reason: str) -> bool:
        """Fire now, whatever the timeout, and hold (see :attr:`held`);
        ``reason`` says why in the log. Returns whether it fired now (``False``
        when it had fired already: it holds from now on all the same)."""
        self.held = True
        self.held_reason = reason
        if self.tripped:
            return False
        self.tripped = True
        self.trips += 1
        _log.warning("command watchdog applied: %s: zero commands and on_watchdog actions go out "
                     "(trip %d); nothing is commanded until it is released", reason, self.trips)
        return True

    def release(self) -> None:
        """End a hold: the next ``write()`` re-enables the devices and commands them."""
        if self.held:
            _log.info("command watchdog released: the next write() re-enables the devices")
        self.held = False
        self.held_reason = None

    def rearm(self) -> bool:
        """Whether the devices must be re-enabled now (it had fired, and is
        not held); clears it."""
        if self.held:
            return False
        tripped, self.tripped = self.tripped, False
        if tripped:
            _log.info("command watchdog: write() runs again; the devices are re-enabled "
                      "(on_recover)")
        return tripped

    def start(self, check: Callable[[], object]) -> None:
        """Call ``check`` from a background thread four times per timeout."""
        if self.timeout_ns is None or self._thread is not None:
            return
        self._thread = PeriodicThread("watchdog", self.timeout_ns / 4e9, check)
        self._thread.start()

    def stop(self) -> None:
        """Stop the background thread, if any."""
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.stop()
            self._stopped = thread

    @property
    def failure(self) -> str | None:
        """What the background thread's last failed check raised, if anything."""
        thread = self._thread if self._thread is not None else self._stopped
        return None if thread is None else thread.failure

    @property
    def thread_ok(self) -> bool:
        """Whether the background thread (if started) is alive and no check of
        it failed since this was last asked: a watchdog that cannot check is
        no watchdog, and ``write()`` says so."""
        thread = self._thread
        if thread is None:
            return True
        failed = thread.failures != self._failures_seen
        self._failures_seen = thread.failures
        return thread.alive and not failed

    def as_dict(self) -> dict[str, object]:
        """For a snapshot: trips, whether it is tripped, whether (and why) it
        holds, and its thread's state."""
        thread = self._thread if self._thread is not None else self._stopped
        return {"trips": self.trips, "tripped": self.tripped, "held": self.held,
                "held_reason": self.held_reason,
                "thread": None if thread is None else thread.as_dict()}
