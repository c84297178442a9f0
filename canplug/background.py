"""`PeriodicThread`: call a function every interval from a background thread.

The thread sleeps in an ``Event.wait`` between calls, which releases the GIL,
so it costs a control loop in another thread nothing while it waits (DESIGN.md:
never spin in one thread while another must react).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

__all__ = ["PeriodicThread"]


class PeriodicThread:
    """Runs ``work()`` every ``interval_s`` until :meth:`stop`; the thread is
    named ``canplug-<name>``."""

    def __init__(self, name: str, interval_s: float, work: Callable[[], object]) -> None:
        if not interval_s > 0:
            raise ValueError(f"PeriodicThread {name!r}: expected interval_s > 0, got {interval_s}")
        self._work = work
        self._interval_s = interval_s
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

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            self._work()
