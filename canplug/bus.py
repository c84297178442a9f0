"""Transport: :class:`CanBus` over any python-can bus.

It drains received frames without blocking, bounded by a frame count and a
time budget, and hands each to the observer registered for its wire id. Every
received frame lands in exactly one counter. A handler that cannot decode a
frame raises :class:`~canplug.errors.FrameError`; the frame is counted as
malformed and skipped, never raised into the control loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import can

from canplug.clock import Clock
from canplug.errors import FrameError, TransportError

__all__ = ["RxHandler", "BusCounters", "CanBus", "frame_bits", "open_python_can_bus", "route_key"]

RxHandler = Callable[[can.Message, int], bool]
"""Called with a received frame and the drain time (ns); returns ``False`` if
the frame is for no known device (counted as ``unknown_id``)."""

_EXTENDED_FLAG = 1 << 29


def route_key(arbitration_id: int, extended: bool) -> int:
    """Dictionary key of a wire id: standard and extended ids never collide."""
    return arbitration_id | _EXTENDED_FLAG if extended else arbitration_id


@dataclass(slots=True)
class BusCounters:
    """Per-bus counters. Each received frame increments exactly one of
    ``decoded``, ``unknown_id``, ``malformed``, ``error_frames``, ``remote``,
    ``dispatch_errors``; ``rx`` is their sum."""

    rx: int = 0
    decoded: int = 0
    unknown_id: int = 0
    malformed: int = 0
    error_frames: int = 0
    remote: int = 0
    dispatch_errors: int = 0
    rx_errors: int = 0
    tx: int = 0
    tx_errors: int = 0
    wire_bits: int = 0
    """Nominal (unstuffed) bits of every frame received or sent."""

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for snapshots)."""
        return asdict(self)


def frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = False) -> int:
    """Bits on the wire for one classic CAN data frame, interframe space included:
    ``g + 8n + 13``, plus ``floor((g + 8n - 1) / 4)`` stuff bits in the worst case
    (Davis et al.), ``g = 34`` for 11-bit ids and ``54`` for 29-bit ids."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {data_bytes}")
    g = 54 if extended else 34
    bits = g + 8 * data_bytes + 13
    if worst_case:
        bits += (g + 8 * data_bytes - 1) // 4
    return bits


def _wire_bits(msg: can.Message) -> int:
    return frame_bits(min(msg.dlc, 8), extended=msg.is_extended_id)


def open_python_can_bus(
    *, interface: str, channel: str | int, bitrate: int, options: dict[str, Any]
) -> can.BusABC:
    """Open a python-can bus; raise :class:`TransportError` naming it on failure."""
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, "bitrate": bitrate}
    kwargs.update(options)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise TransportError(
            f"cannot open CAN bus interface={interface!r} channel={channel!r}: {exc}"
        ) from None


class CanBus:
    """One CAN bus: non-blocking drain, observers keyed by wire id, send with timeout.

    ``last_error`` holds the text of the newest transport or dispatch error.
    ``rx_healthy`` / ``tx_healthy`` say whether the newest receive / send
    succeeded; the bus is ``healthy`` when both did.
    """

    def __init__(self, bus: can.BusABC, *, name: str, clock: Clock) -> None:
        self.name = name
        self.counters = BusCounters()
        self.last_error: str | None = None
        self.rx_healthy = True
        self.tx_healthy = True
        self._bus = bus
        self._clock = clock
        self._observers: dict[int, RxHandler] = {}

    @property
    def healthy(self) -> bool:
        """Whether the newest receive and the newest send both succeeded."""
        return self.rx_healthy and self.tx_healthy

    @property
    def raw(self) -> can.BusABC:
        """The python-can bus underneath."""
        return self._bus

    def add_observer(self, arbitration_id: int, extended: bool, handler: RxHandler) -> None:
        """Route frames with this wire id to ``handler``; one handler per id."""
        key = route_key(arbitration_id, extended)
        if key in self._observers:
            raise ValueError(f"bus {self.name}: wire id 0x{arbitration_id:X} already has an observer")
        self._observers[key] = handler

    def poll_rx(self, max_frames: int, time_budget_ns: int) -> int:
        """Drain up to ``max_frames`` frames or until ``time_budget_ns`` has passed,
        whichever comes first, without waiting for new frames. Returns the count."""
        clock = self._clock
        start = clock.now_ns()
        recv = self._bus.recv
        observers = self._observers
        counters = self.counters
        count = 0
        while count < max_frames:
            try:
                msg = recv(timeout=0.0)
            except (can.CanError, OSError, ValueError) as exc:
                counters.rx_errors += 1
                self.rx_healthy = False
                self.last_error = f"receive failed: {exc}"
                break
            self.rx_healthy = True
            if msg is None:
                break
            count += 1
            counters.rx += 1
            counters.wire_bits += _wire_bits(msg)
            now = clock.now_ns()
            if msg.is_error_frame:
                counters.error_frames += 1
            elif msg.is_remote_frame:
                counters.remote += 1
            else:
                handler = observers.get(
                    msg.arbitration_id | _EXTENDED_FLAG if msg.is_extended_id else msg.arbitration_id
                )
                if handler is None:
                    counters.unknown_id += 1
                else:
                    self._dispatch(handler, msg, now)
            # judged after the handler ran: a slow handler ends the drain
            if clock.now_ns() - start >= time_budget_ns:
                break
        return count

    def _dispatch(self, handler: RxHandler, msg: can.Message, now: int) -> None:
        counters = self.counters
        try:
            known = handler(msg, now)
        except FrameError as exc:
            counters.malformed += 1
            self.last_error = f"malformed frame 0x{msg.arbitration_id:X}: {exc}"
            return
        except Exception as exc:  # a plugin's conversion bug must not stop the loop
            counters.dispatch_errors += 1
            self.last_error = f"handler for 0x{msg.arbitration_id:X} raised {type(exc).__name__}: {exc}"
            return
        if known:
            counters.decoded += 1
        else:
            counters.unknown_id += 1

    def send(self, msg: can.Message, timeout_s: float) -> bool:
        """Send one frame; return whether the host TX path accepted it.

        A success means the frame entered the host transmit path, not that the
        device applied it. Failures are counted, never raised.
        """
        try:
            self._bus.send(msg, timeout=timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters.tx_errors += 1
            self.tx_healthy = False
            self.last_error = f"send 0x{msg.arbitration_id:X} failed: {exc}"
            return False
        self.counters.tx += 1
        self.counters.wire_bits += _wire_bits(msg)
        self.tx_healthy = True
        return True

    def close(self) -> None:
        """Shut the python-can bus down (idempotent)."""
        self._bus.shutdown()
