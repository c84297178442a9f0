"""SIGINT, SIGTERM and SIGHUP for the length of one command: before any
device is enabled they end it at once; after, they only stop the loop, so
that the shutdown sends every exit frame."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any

from canplug.cli.output import EXIT_SIGNAL_BASE

__all__ = ["Interrupted", "Signals"]


class Interrupted(KeyboardInterrupt):
    """A signal that arrived before any device was enabled: the command ends
    at once, with nothing to make safe."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class Signals:
    """SIGINT, SIGTERM and SIGHUP for the length of one command.

    Until :meth:`defer`, the first of them raises :class:`Interrupted`:
    loading plugins and checking a configuration stop at once, and a bus that
    was opening is closed again, with no device enabled. From :meth:`defer`
    on (before the first enable frame), a signal only calls the stop function
    given, :meth:`ControlLoop.stop`, which sets a flag: nothing is raised in
    the middle of a send, and the normal shutdown sends the exit frames. Only
    the first signal acts; every one is recorded in :attr:`received`, so one
    during the shutdown is noted and the shutdown goes on.

    "First" is the order the signals arrived in, not the order their Python
    handlers run: signals that arrive together (SIGTERM, then SIGINT, then
    SIGHUP, before the interpreter gets to its handlers) are handled by
    Python in the order of their numbers. The C-level handler writes each
    signal's number to a wakeup pipe (:func:`signal.set_wakeup_fd`) as it
    arrives, and the handler reads the arrival order from it.

    Handlers are installed only in the main thread (the only one Python
    delivers signals to) and the previous ones are restored on exit.
    """

    HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                    if hasattr(signal, name))

    def __init__(self, *, ignore_after: bool = False) -> None:
        self.ignore_after = ignore_after
        """Whether, when the command ends, the signals are ignored (``SIG_IGN``)
        instead of given back to their previous handlers: for a process that
        exits right after. Python's own teardown gives a signal that has a
        Python handler its default action back, so a second signal arriving
        while the process exits would otherwise end it with -15 (or -2, or -1)
        instead of the first signal's status."""
        self.received: list[int] = []
        self._closing = False  # the command is over: a signal is only noted
        self._stop: Callable[[], None] | None = None
        self._saved: dict[int, Any] = {}
        self._pipe: tuple[int, int] | None = None
        self._saved_wakeup = -1
        self._unmatched: list[int] = []  # arrivals read from the pipe, handler not yet run

    def __enter__(self) -> Signals:
        if threading.current_thread() is threading.main_thread():
            try:
                read_end, write_end = os.pipe()
                os.set_blocking(read_end, False)
                os.set_blocking(write_end, False)
                self._saved_wakeup = signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
                self._pipe = (read_end, write_end)
            except (OSError, ValueError):  # no pipe: the handlers' order is the best known
                self._pipe = None
            for signum in self.HANDLED:
                self._saved[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._closing = True
        for signum, previous in self._saved.items():
            if self.ignore_after:
                signal.signal(signum, signal.SIG_IGN)  # kept through the interpreter's teardown
            else:
                signal.signal(signum, signal.SIG_DFL if previous is None else previous)
        self._saved.clear()
        if self._pipe is not None:
            signal.set_wakeup_fd(self._saved_wakeup)
            for fd in self._pipe:
                os.close(fd)
            self._pipe = None

    def _arrivals(self, signum: int) -> list[int]:
        """The signals that arrived since the last look, in arrival order (the
        wakeup pipe's bytes), with ``signum``, the one being handled, among
        them even if the pipe missed it."""
        new: list[int] = []
        if self._pipe is not None:
            try:
                while chunk := os.read(self._pipe[0], 64):
                    new.extend(b for b in chunk if b in self.HANDLED)
            except OSError:  # nothing more to read (BlockingIOError), or the pipe is gone
                pass
        self._unmatched.extend(new)
        if signum in self._unmatched:
            self._unmatched.remove(signum)
        else:
            new.append(signum)  # the pipe did not have it (full, or none)
        return new

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        acted = bool(self.received)
        self.received.extend(self._arrivals(signum))
        if acted or self._closing:
            return  # noted, never acted on twice: the shutdown must finish
        if self._stop is None:
            raise Interrupted(self.received[0])
        self._stop()

    def check(self) -> None:
        """Raise :class:`Interrupted` if a signal came (and was swallowed on
        its way up, by code that catches everything) before :meth:`defer`."""
        if self.received and self._stop is None:
            raise Interrupted(self.received[0])

    def defer(self, stop: Callable[[], None]) -> None:
        """From now on a signal calls ``stop`` instead of raising; one that
        already came calls it at once."""
        self._stop = stop
        if self.received:
            stop()

    @property
    def status(self) -> int | None:
        """The exit status the first signal asks for, if one came."""
        return EXIT_SIGNAL_BASE + self.received[0] if self.received else None
