"""The simulated side of a bus: simulated devices on their own python-can
``virtual`` bus instance, on the same channel as the host.

Two ways to run it: ``pump()`` sends what the devices' timers have due and
answers what has arrived, inline, which keeps tests deterministic under a
fake clock; ``start()`` runs a thread that blocks in ``recv`` (releasing the
GIL) until a frame arrives or the next timer is due.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Protocol

import can

from canplug.bus import route_key
from canplug.clock import Clock

__all__ = ["SimDevice", "SimNetwork", "Simulation"]


class SimDevice(Protocol):
    """What a simulated device offers the network."""

    name: str
    origin_ns: int

    def listen_keys(self) -> list[int]:
        """Route keys (see :func:`canplug.bus.route_key`) of the frames it answers."""
        ...

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Take one frame addressed to it; return the answer, if any."""
        ...

    def tick(self, now_ns: int) -> list[can.Message]:
        """Frames its own timers have due by ``now_ns`` (broadcasts)."""
        ...

    def next_tick_ns(self) -> int | None:
        """When its next timed frame is due, or ``None``."""
        ...


class SimNetwork:
    """Simulated devices answering on ``channel`` of python-can's virtual bus."""

    def __init__(self, channel: str | int, devices: Sequence[SimDevice], clock: Clock) -> None:
        self.channel = channel
        self.devices = list(devices)
        self._by_id: dict[int, list[SimDevice]] = {}
        for device in self.devices:
            for key in device.listen_keys():
                self._by_id.setdefault(key, []).append(device)
        self._clock = clock
        origin = clock.now_ns()
        for device in self.devices:
            device.origin_ns = origin  # time zero of fault schedules and signals
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_handled = 0
        self.frames_sent = 0
        self.errors = 0

    def pump(self) -> int:
        """Send due timed frames and answer every frame that has arrived;
        return how many frames were handled."""
        self._tick()
        count = 0
        while (msg := self._bus.recv(timeout=0.0)) is not None:
            self._handle(msg)
            count += 1
        return count

    def _send(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg)
            self.frames_sent += 1
        except can.CanError:
            self.errors += 1

    def _tick(self) -> None:
        now = self._clock.now_ns()
        for device in self.devices:
            for msg in device.tick(now):
                self._send(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        for device in self._by_id.get(route_key(msg.arbitration_id, msg.is_extended_id), ()):
            reply = device.handle(msg, self._clock.now_ns())
            self.frames_handled += 1
            if reply is not None:
                self._send(reply)

    def _next_tick_ns(self) -> int | None:
        dues = [d for device in self.devices if (d := device.next_tick_ns()) is not None]
        return min(dues) if dues else None

    def start(self) -> None:
        """Answer frames and run the timers from a background thread until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="canplug-sim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            due = self._next_tick_ns()
            timeout = 0.05 if due is None else min(0.05, max(0.0, (due - self._clock.now_ns()) / 1e9))
            msg = self._bus.recv(timeout=timeout)
            if msg is not None:
                self._handle(msg)
            self._tick()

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


class Simulation:
    """The simulated side of every bus of a system: one :class:`SimNetwork` each."""

    def __init__(self, networks: Sequence[SimNetwork]) -> None:
        self.networks = list(networks)

    @property
    def devices(self) -> list[SimDevice]:
        """Every simulated device, in configuration order of their buses."""
        return [d for n in self.networks for d in n.devices]

    def device(self, name: str) -> SimDevice:
        """The simulated device called ``name``."""
        for device in self.devices:
            if device.name == name:
                return device
        raise KeyError(f"no simulated device {name!r}")

    def pump(self) -> int:
        """Pump every network (see :meth:`SimNetwork.pump`)."""
        return sum(n.pump() for n in self.networks)

    def start(self) -> None:
        """Run every network in its own thread."""
        for network in self.networks:
            network.start()

    def stop(self) -> None:
        """Stop every network's thread."""
        for network in self.networks:
            network.stop()

    def close(self) -> None:
        """Stop and close every network."""
        for network in self.networks:
            network.close()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
