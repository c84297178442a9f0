"""Fault injection around any python-can bus, for tests, soaks and demos.

:class:`FaultyBus` wraps a real python-can bus and makes it misbehave on a
:class:`FaultSchedule`: transient send errors ("transmit buffer full", as
SocketCAN's ENOBUFS), send timeouts, receive errors, or the whole bus gone
(every call fails, and opening it again fails, as an unplugged USB adapter).
The schedule can be driven by hand (counters, or exceptions queued to raise:
a driver bug's ``RuntimeError``, ``KeyError``) or by time windows relative to
its origin (from a bus's ``inject:`` configuration).
"""

from __future__ import annotations

import errno
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from canplug.clock import Clock

__all__ = ["FaultSchedule", "FaultyBus"]

Windows = Sequence[tuple[float, float]]


@dataclass
class FaultSchedule:
    """What goes wrong, and when.

    Counters (``send_errors``, ``send_timeouts``, ``recv_errors``) fail that
    many next calls. Windows (``[start_s, end_s]`` from ``origin_ns``) fail
    every call inside them; ``down`` also fails opening the bus. ``down_now``
    switches the bus off and on by hand. ``raises`` queues exceptions by call
    (``"send"``, ``"recv"``, ``"state"``, ``"shutdown"``): each call raises the
    first queued for it, whatever its type (a driver bug), before any other
    fault.
    """

    clock: Clock
    origin_ns: int = 0
    down: Windows = ()
    send_error_windows: Windows = ()
    recv_error_windows: Windows = ()
    send_errors: int = 0
    send_timeouts: int = 0
    recv_errors: int = 0
    down_now: bool = False
    raises: dict[str, list[BaseException]] = field(default_factory=dict)
    injected: dict[str, int] = field(default_factory=lambda: {"send_error": 0, "send_timeout": 0,
                                                              "recv_error": 0, "down": 0,
                                                              "raised": 0})

    def take_raise(self, call: str) -> BaseException | None:
        """The exception queued for the next ``call``, if any (taken off the queue)."""
        queued = self.raises.get(call)
        if not queued:
            return None
        self.injected["raised"] += 1
        return queued.pop(0)

    def _in(self, windows: Windows) -> bool:
        t = (self.clock.now_ns() - self.origin_ns) / 1e9
        return any(start <= t < end for start, end in windows)

    def is_down(self) -> bool:
        """Whether the bus is gone right now."""
        return self.down_now or self._in(self.down)

    def take_send_fault(self) -> BaseException | None:
        """The exception the next send raises, if any."""
        raised = self.take_raise("send")
        if raised is not None:
            return raised
        if self.is_down():
            self.injected["down"] += 1
            return can.CanOperationError("Cannot operate on a closed bus (injected: bus gone)",
                                         error_code=errno.ENETDOWN)
        if self.send_timeouts > 0:
            self.send_timeouts -= 1
            self.injected["send_timeout"] += 1
            return can.CanTimeoutError("send timed out (injected)")
        if self.send_errors > 0 or self._in(self.send_error_windows):
            self.send_errors = max(0, self.send_errors - 1)
            self.injected["send_error"] += 1
            return can.CanOperationError("Transmit buffer full (injected)", error_code=errno.ENOBUFS)
        return None

    def take_recv_fault(self) -> BaseException | None:
        """The exception the next receive raises, if any."""
        raised = self.take_raise("recv")
        if raised is not None:
            return raised
        if self.is_down():
            self.injected["down"] += 1
            return can.CanOperationError("Cannot operate on a closed bus (injected: bus gone)",
                                         error_code=errno.ENETDOWN)
        if self.recv_errors > 0 or self._in(self.recv_error_windows):
            self.recv_errors = max(0, self.recv_errors - 1)
            self.injected["recv_error"] += 1
            return can.CanOperationError("receive failed (injected)", error_code=errno.EIO)
        return None


class FaultyBus(can.BusABC):
    """A python-can bus that misbehaves as its :class:`FaultSchedule` says.

    Construction fails (``CanInitializationError``) while the schedule says
    the bus is down, so a reopen fails too, as with an unplugged adapter.
    Filters are the inner bus's (``can_filters`` given to it, or set here):
    a frame the inner bus filtered in hardware passes as filtered, any other
    is filtered by the caller, as python-can's ``recv`` does.
    """

    def __init__(self, inner: can.BusABC, schedule: FaultSchedule, **kwargs: Any) -> None:
        if schedule.is_down():
            inner.shutdown()
            raise can.CanInitializationError("cannot open the bus (injected: bus gone)")
        self.inner = inner
        self.schedule = schedule
        kwargs.setdefault("can_filters", inner.filters)
        super().__init__(channel=getattr(inner, "channel_info", "faulty"), **kwargs)
        self.channel_info = f"faulty({inner.channel_info})"

    def _apply_filters(self, filters: Any) -> None:
        self.inner.set_filters(filters)

    @property
    def state(self) -> can.BusState:
        """The inner bus's state, unless a fault is queued for the query."""
        fault = self.schedule.take_raise("state")
        if fault is not None:
            raise fault
        return self.inner.state

    @state.setter
    def state(self, value: can.BusState) -> None:
        self.inner.state = value

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the inner bus unless a fault is due."""
        fault = self.schedule.take_send_fault()
        if fault is not None:
            raise fault
        self.inner.send(msg, timeout=timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        fault = self.schedule.take_recv_fault()
        if fault is not None:
            raise fault
        inner = self.inner
        if getattr(type(inner), "recv", None) is can.BusABC.recv:
            # the inner backend's own call: a frame its filter rejects is
            # returned to the caller to count, not dropped as recv() does
            return inner._recv_internal(timeout)
        return inner.recv(timeout=timeout), True  # its own recv() filtered

    def shutdown(self) -> None:
        """Shut the inner bus down; then raise the fault queued for it, if any
        (a driver that fails while closing, having released what it held)."""
        self.inner.shutdown()
        super().shutdown()
        fault = self.schedule.take_raise("shutdown")
        if fault is not None:
            raise fault
