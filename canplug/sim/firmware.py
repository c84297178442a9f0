"""The firmware of a simulated device: how fast it takes frames in.

A real device's CAN controller hands received frames to firmware through a
small RX FIFO, and the firmware parses them one at a time. A burst that
arrives faster than the firmware parses fills the FIFO, and the frames that
find it full are lost: the host's send succeeded, the command was never
applied. This model (per device, from its ``sim:`` section) is:

- ``rx_fifo`` frames at most held unparsed, the one being parsed included
  (``None``: unbounded); a frame arriving to a full FIFO is dropped and
  counted (``rx_dropped``);
- ``parse_time_us`` per frame, one frame after the other: a frame is applied
  (the model's ``handle``) when its parse ends;
- ``rx_accept``: ``own``, only frames the device listens to (its
  controller's acceptance filter, the model's ``listen_keys``) reach the
  FIFO; ``all``, every frame on the bus does, and costs a parse;
- ``reply_latency_us`` from the end of the parse until the reply enters the
  device's CAN TX queue, ``tx_queue`` frames deep (a reply or broadcast
  finding it full is dropped, ``tx_dropped``).

Every time is a frame's own (its arrival,
its parse's end), never a thread's wake-up, so a run under a fake clock is
exact.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import can

from canplug.config_model import SimSpec

__all__ = ["Firmware", "FirmwareCounters"]


@dataclass(slots=True)
class FirmwareCounters:
    """What one device's firmware did with the frames addressed to it."""

    received: int = 0
    """Frames that reached the FIFO (addressed to the device)."""
    rx_dropped: int = 0
    """Frames that found the FIFO full: never applied."""
    parsed: int = 0
    replies: int = 0
    """Frames the device queued for sending (replies and broadcasts)."""
    tx_dropped: int = 0
    """Frames that found the device's TX queue full."""
    fifo_peak: int = 0
    """Most frames the FIFO held at once."""

    def as_dict(self) -> dict[str, int]:
        """JSON-ready."""
        return asdict(self)


class Firmware:
    """The RX FIFO, parser and reply timing of one simulated device (see the
    module docstring). The bus model drives it: :meth:`arrive` when a frame
    is complete on the wire, :meth:`finish_parse` when a parse ends."""

    def __init__(self, spec: SimSpec) -> None:
        self.depth = spec.rx_fifo
        self.parse_ns = round(spec.parse_time_us * 1e3)
        self.latency_ns = round(spec.reply_latency_us * 1e3)
        self.tx_depth = spec.tx_queue
        self.accept_all = spec.rx_accept == "all"
        self.fifo: deque[can.Message] = deque()
        self.parsing = False
        self.counters = FirmwareCounters()

    def arrive(self, msg: can.Message) -> bool:
        """Take a frame into the FIFO; ``False`` if it was full (counted).
        Whether a parse must start is :attr:`parsing`'s business."""
        counters = self.counters
        counters.received += 1
        if self.depth is not None and len(self.fifo) >= self.depth:
            counters.rx_dropped += 1
            return False
        self.fifo.append(msg)
        if len(self.fifo) > counters.fifo_peak:
            counters.fifo_peak = len(self.fifo)
        return True

    def finish_parse(self) -> can.Message:
        """The frame whose parse just ended, out of the FIFO."""
        self.counters.parsed += 1
        return self.fifo.popleft()
