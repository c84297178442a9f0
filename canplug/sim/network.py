"""The simulated side of a bus: simulated devices on their own python-can
``virtual`` bus instance, on the same channel as the host.

Two ways to run it: ``pump()`` handles what has arrived, inline, which keeps
tests deterministic under a fake clock; ``start()`` runs a thread that blocks
in ``recv`` (releasing the GIL) and answers as frames arrive.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import can

from canplug.bus import route_key
from canplug.clock import Clock
from canplug.sim.actuator import SimActuator

__all__ = ["SimNetwork"]


class SimNetwork:
    """Simulated devices answering on ``channel`` of python-can's virtual bus."""

    def __init__(self, channel: str | int, devices: Sequence[SimActuator], clock: Clock) -> None:
        self.devices = list(devices)
        self._by_id = {route_key(d.wire_id, d.extended): d for d in self.devices}
        self._clock = clock
        origin = clock.now_ns()
        for device in self.devices:
            device.origin_ns = origin  # time zero of the fault schedules
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_handled = 0
        self.errors = 0

    def pump(self) -> int:
        """Answer every frame that has arrived; return how many were handled."""
        count = 0
        while (msg := self._bus.recv(timeout=0.0)) is not None:
            self._handle(msg)
            count += 1
        return count

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        device = self._by_id.get(route_key(msg.arbitration_id, msg.is_extended_id))
        if device is None:
            return
        reply = device.handle(msg, self._clock.now_ns())
        self.frames_handled += 1
        if reply is not None:
            try:
                self._bus.send(reply)
            except can.CanError:
                self.errors += 1

    def start(self) -> None:
        """Answer frames from a background thread until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="canplug-sim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.05)
            if msg is not None:
                self._handle(msg)

    def stop(self) -> None:
        """Stop the background thread, if any."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None

    def close(self) -> None:
        """Stop and shut the simulator's bus down."""
        self.stop()
        self._bus.shutdown()

    def __enter__(self) -> SimNetwork:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
