"""What a python-can bus's errors mean: worth retrying (a full TX queue, a
timeout), the end of the bus (closed, unplugged, interface down), and how to
say one in one line. Whatever a driver raises is classified here, never
raised into the control loop."""

from __future__ import annotations

import errno

import can

from canplug.errors import exception_text

__all__ = ["describe", "is_fatal", "is_transient"]


_FATAL_ERRNOS = frozenset({errno.EBADF, errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EPIPE})


_FATAL_WORDS = ("closed", "shut down", "shutdown", "not open", "no such device", "network is down")


_TRANSIENT_WORDS = ("buffer full", "no buffer space", "enobufs", "timed out", "timeout", "busy")


def _error_code(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code if isinstance(code, int) else None


def is_transient(exc: BaseException) -> bool:
    """A send error worth retrying: the TX queue is full or the send timed out
    (SocketCAN's ENOBUFS, python-can's CanTimeoutError, "transmit buffer full")."""
    if isinstance(exc, can.CanTimeoutError | TimeoutError):
        return True
    if not isinstance(exc, can.CanError | OSError | ValueError):
        return False  # a driver bug ("unexpected keyword argument 'timeout'") is not worth retrying
    if _error_code(exc) in (errno.ENOBUFS, errno.EAGAIN, errno.EBUSY):
        return True
    return any(word in str(exc).lower() for word in _TRANSIENT_WORDS)


def is_fatal(exc: BaseException) -> bool:
    """An error that means the bus is gone (closed, adapter unplugged, interface down)."""
    if _error_code(exc) in _FATAL_ERRNOS:
        return True
    return any(word in str(exc).lower() for word in _FATAL_WORDS)


def describe(exc: BaseException) -> str:
    """An exception as error text: python-can's and the OS's errors by their
    own words, anything else (a driver bug: ``KeyError``, ``TypeError``, ...)
    with its type name first, so the text says what kind of fault it was."""
    text = " ".join(exception_text(exc).split())  # one line, whatever the driver put in it
    if isinstance(exc, can.CanError | OSError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
