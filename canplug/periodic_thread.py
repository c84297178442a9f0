"""`PeriodicThread`: call a function every interval from a background thread.

The thread sleeps in an ``Event.wait`` between calls, which releases the GIL,
so it costs a control loop in another thread nothing while it waits (DESIGN.md:
never spin in one thread while another must react).

The thread does not die silently: a ``work()`` that raises is counted
(:attr:`PeriodicThread.failures`), its error kept (:attr:`PeriodicThread.failure`),
and the calls go on. The interval is bounded (:data:`MAX_INTERVAL_S`), so any
positive interval, however large, can be waited on.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Final

from canplug.errors import exception_text

__all__ = ["MAX_INTERVAL_S", "PeriodicThread"]

MAX_INTERVAL_S: Final = 60.0
"""The longest wait between two calls, in seconds: a longer interval is cut
to this (``Event.wait`` raises ``OverflowError`` past ``threading.TIMEOUT_MAX``,
about 292 years on Linux, and a watchdog for a ``command_timeout_ms`` of
``1e20`` asks for more than that). Calling more often than asked is safe for
the work done here, a check of what is due (the command watchdog, the query
scheduler), and a minute's wake-up costs nothing."""


def _describe(exc: BaseException) -> str:
    text = " ".join(exception_text(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class PeriodicThread:
    """Runs ``work()`` every ``interval_s`` (at most :data:`MAX_INTERVAL_S`)
    until :meth:`stop`; the thread is named ``canplug-<name>``.

    A ``work()`` that raises an ``Exception`` is counted in :attr:`failures`
    with its error in :attr:`failure` (type and text), and is called again at
    the next interval. One that raises a ``BaseException`` (``SystemExit``)
    ends the thread: that is counted and kept too, and :attr:`alive` turns
    ``False``."""

    def __init__(self, name: str, interval_s: float, work: Callable[[], object]) -> None:
        if not interval_s > 0:
            raise ValueError(f"PeriodicThread {name!r}: expected interval_s > 0, got {interval_s}")
        self.name = name
        self._work = work
        self.interval_s = min(float(interval_s), MAX_INTERVAL_S)
        """The wait between calls, in seconds, after the bound."""
        self.failures = 0
        """How many calls of ``work()`` raised."""
        self.failure: str | None = None
        """The newest such error, as ``"Type: text"`` (``None`` if none)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"canplug-{name}", daemon=True)

    def start(self) -> None:
        """Start calling."""
        self._thread.start()

    def stop(self) -> None:
        """Stop and wait for the thread to end."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    @property
    def alive(self) -> bool:
        """Whether the thread is running (started, neither stopped nor ended)."""
        return self._thread.is_alive()

    def as_dict(self) -> dict[str, object]:
        """For a snapshot: ``alive``, ``failures``, ``failure``."""
        return {"alive": self.alive, "failures": self.failures, "failure": self.failure}

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._work()
            except Exception as exc:  # the next call may well succeed; the snapshot shows this one
                self.failures += 1
                self.failure = _describe(exc)
            except BaseException as exc:  # it ends the thread: keep why, as nobody else will
                self.failures += 1
                self.failure = f"thread ended: {_describe(exc)}"
                return
