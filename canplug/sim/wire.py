"""The simulated bus between the host and the simulated devices: wire time,
arbitration, the devices' firmware and an optional USB-CAN converter.

A discrete-event model. Every decision is taken at a frame's own time (when
the host sent it, when it is complete on the wire, when a parse ends), never
at a thread's wake-up, so under a fake clock a run is exact, and under the
real clock only *when* a frame reaches the host depends on scheduling, not
*whether* it does.

- **Wire** (``bus.sim.wire``): a frame occupies the wire for its length at the
  bus's bitrate (:func:`canplug.frame_timing.frame_time_ns`; worst-case bit stuffing or
  nominal, ``bus.sim.frame_bits``; CAN FD frames by their phases). When the
  wire is free, the pending frames arbitrate: each node (the host's
  controller or converter, each device) offers the oldest frame of its TX
  queue, and the lowest identifier wins, bit by bit as on a real bus (an
  11-bit id before a 29-bit one with the same first 11 bits, a data frame
  before a remote frame). Receivers see a frame only when it is complete,
  stamped with that time. Every TX queue is bounded: on a bus past 100 %
  load the queues back up and the frames that find one full are dropped
  and counted. Without the wire, frames arrive the instant they are sent.
- **Firmware** (per device, :mod:`canplug.sim.firmware`): RX FIFO, parse
  time, reply latency, TX queue.
- **Converter** (``bus.sim.converter``): frames the host sends wait in the
  host-side queue until the next USB poll (a grid of ``poll_interval_us``
  from the model's origin, stretched by ``drift_ppm``: the converter's
  clock against the host's), which moves them, up to ``frames_per_poll``,
  into the converter's buffer: they reach the wire in bursts. The buffer
  drains onto the wire at the bitrate; frames that find it full are
  dropped. Frames from the bus wait in the converter's RX buffer and reach
  the host at the polls, stamped with the time they were complete on the
  wire (a converter's hardware timestamp).

Time is integer nanoseconds of the simulation's clock.
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import can

from canplug.frame_timing import frame_time_ns, fd_length
from canplug.bus import route_key
from canplug.config_model import BusSimSpec, SimSpec
from canplug.sim.firmware import Firmware
from canplug.sim.listen import Listeners, listen_masks

__all__ = ["BusModel", "BusModelCounters", "ConverterCounters", "ModelDevice", "arbitration_key",
           "wire_time_ns"]

# event kinds, in the order they are taken at one instant: a parse that ends
# frees its FIFO slot for a frame arriving then; a USB poll takes what waited
# before it (a frame sent, or complete on the wire, at the poll's very instant
# waits for the next one, however the frames reached the model: one at a time,
# or a batch at a later pump); frames enter queues; then the wire arbitrates
# among everything pending
_HOST, _POLL, _WIRE_END, _PARSE_END, _QUEUE_TX, _ARBITRATE = range(6)
_PRIORITY = {_PARSE_END: 0, _POLL: 1, _HOST: 2, _WIRE_END: 2, _QUEUE_TX: 2, _ARBITRATE: 3}
_TIMERS = 2  # the devices' own timers: after the polls, before the frames of the instant
_HOST_NODE = -1


class ModelDevice(Protocol):
    """What the bus model uses of a simulated device (see :class:`canplug.sim.SimDevice`)."""

    name: str

    def listen_keys(self) -> list[int]:
        """Route keys of the frames it takes in."""
        ...

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Apply one frame; the answer, if any."""
        ...

    def tick(self, now_ns: int) -> list[can.Message]:
        """Frames its timers have due by ``now_ns``."""
        ...

    def next_tick_ns(self) -> int | None:
        """When its next timed frame is due."""
        ...


def arbitration_key(msg: can.Message) -> int:
    """An integer that orders frames as CAN arbitration does (lower wins):
    the identifier bit by bit from the most significant, with an 11-bit
    frame's RTR and IDE bits against a 29-bit frame's SRR and IDE (both
    recessive), so a standard data frame wins against an extended frame with
    the same first 11 bits, and a data frame against a remote frame."""
    rtr = 1 if msg.is_remote_frame else 0
    if msg.is_extended_id:
        ident = msg.arbitration_id & 0x1FFF_FFFF
        base, low = ident >> 18, ident & 0x3FFFF
        return (((base << 2) | 0b11) << 19) | (low << 1) | rtr
    return (((msg.arbitration_id & 0x7FF) << 2) | (rtr << 1)) << 19


def wire_time_ns(msg: can.Message, bitrate: int, data_bitrate: int | None,
                 worst_case: bool) -> int:
    """How long ``msg`` occupies the wire, interframe space included."""
    if msg.is_remote_frame or msg.is_error_frame:
        return round(frame_time_ns(0, bitrate=bitrate, extended=msg.is_extended_id,
                                   worst_case=worst_case))
    if msg.is_fd:
        return round(frame_time_ns(fd_length(msg.dlc), bitrate=bitrate, extended=msg.is_extended_id,
                                   worst_case=worst_case, fd=True,
                                   data_bitrate=data_bitrate if msg.bitrate_switch else None))
    return round(frame_time_ns(min(msg.dlc, 8), bitrate=bitrate, extended=msg.is_extended_id,
                               worst_case=worst_case))


@dataclass(slots=True)
class ConverterCounters:
    """What the USB-CAN converter did."""

    polls: int = 0
    to_bus: int = 0
    """Frames moved from the host-side queue into the converter's buffer."""
    to_host: int = 0
    host_queue_dropped: int = 0
    buffer_dropped: int = 0
    rx_buffer_dropped: int = 0
    largest_burst: int = 0
    """Most frames one poll moved toward the bus."""

    def as_dict(self) -> dict[str, int]:
        """JSON-ready."""
        return asdict(self)


@dataclass(slots=True)
class BusModelCounters:
    """What happened on the simulated bus."""

    host_frames: int = 0
    """Frames the host sent (as they reached the model)."""
    host_tx_dropped: int = 0
    """Host frames that found the host's controller queue full (direct bus)."""
    host_tx_refused: int = 0
    """Sends refused for want of room in the host's side (its controller queue,
    or before a converter its USB queue), the host retrying until its frame
    timeout (an in-process simulation pumped inline: see
    :meth:`BusModel.host_has_room`)."""
    host_residence_max_ns: int = 0
    """The longest time a host frame spent from its send until it was complete
    on the wire (queues, USB polls, arbitration and its own wire time)."""
    frames_on_wire: int = 0
    wire_busy_ns: int = 0
    to_host: int = 0
    late_arrivals: int = 0
    """Host frames stamped before the model's time (a thread race): taken then."""

    def as_dict(self) -> dict[str, int]:
        """JSON-ready."""
        return asdict(self)


class BusModel:
    """One bus's discrete-event model (see the module docstring).

    ``deliver`` hands a frame to the host's side of the transport; its
    ``timestamp`` is set (seconds of the clock). Feed the host's frames with
    :meth:`host_frame` and move time with :meth:`run_until`.
    """

    def __init__(self, devices: Sequence[ModelDevice], specs: Sequence[SimSpec], sim: BusSimSpec,
                 *, bitrate: int, data_bitrate: int | None, origin_ns: int,
                 deliver: Callable[[can.Message], None]) -> None:
        self.devices = list(devices)
        self.firmware = [Firmware(spec) for spec in specs]
        self._deliver = deliver
        self._wire = sim.timed
        self._worst = sim.frame_bits == "worst_case"
        self._bitrate = bitrate
        self._data_bitrate = data_bitrate
        self.counters = BusModelCounters()
        self.converter = sim.converter
        self.converter_counters = ConverterCounters()
        self._origin = origin_ns
        self.now_ns = origin_ns
        """The model's time: everything up to it has happened."""
        self._own: list[Listeners[int]] = [
            Listeners.of([(i, d.listen_keys(), listen_masks(d))]) for i, d in enumerate(self.devices)]
        self._accept_all = [i for i, f in enumerate(self.firmware) if f.accept_all]
        self._listeners: Listeners[int] = Listeners.of(
            (index, device.listen_keys(), listen_masks(device))
            for index, device in enumerate(self.devices) if not self.firmware[index].accept_all)
        self._events: list[tuple[int, int, int, int, int, Any]] = []
        self._seq = 0
        # per node, the TX queue (FIFO; arbitration keys beside the frames)
        self._host_q: deque[tuple[int, can.Message]] = deque()
        self._host_depth = sim.tx_queue
        self._device_q: list[deque[tuple[int, can.Message]]] = [deque() for _ in self.devices]
        self._wire_busy = False
        self._arbitration_due = False
        # converter
        self._usb_out: deque[can.Message] = deque()
        self._usb_in: deque[can.Message] = deque()
        # the converter's clock is not the host's: drift_ppm stretches its poll grid
        self._poll_ns = 0 if sim.converter is None else round(
            sim.converter.poll_interval_us * 1e3 * (1 + sim.converter.drift_ppm * 1e-6))
        self._sent_at: dict[int, int] = {}  # id(host frame) -> when the host sent it
        self.residences: list[tuple[int, int]] | None = None
        """When a list (``None``: off), each host frame's ``(sent_ns,
        residence_ns)`` as it completes on the wire (what
        ``host_residence_max_ns`` is the longest of), for a caller that
        judges them apart (``canplug tune``: not those of the host's stalls)."""
        self._poll_due: int | None = None
        self._tick_floor = [0] * len(self.devices)
        self.trace: Callable[[str, int, can.Message], None] | None = None
        """Called ``(what, time_ns, frame)`` for what the model does to frames:
        ``host`` (sent by the host), ``wire_start``, ``wire_end``, ``parse``
        (applied by a device), ``to_host``, ``drop_<where>``. For tests and tools."""

    # ---- the host's side ---------------------------------------------------
    def host_frame(self, t_ns: int, msg: can.Message) -> None:
        """A frame the host sent at ``t_ns`` (taken at the model's time if that
        is later: frames are never applied in the model's past)."""
        if t_ns < self.now_ns:
            self.counters.late_arrivals += 1
            t_ns = self.now_ns
        self._push(t_ns, _HOST, 0, msg)

    def host_has_room(self) -> bool:
        """Whether a frame the host sends now (at :attr:`now_ns`, everything
        up to then carried out) finds room on the host's side: the
        controller's queue on a direct bus, the USB driver's queue before a
        converter (always, without a wire)."""
        if not self._wire:
            return True
        if self.converter is not None:
            return len(self._usb_out) < self.converter.host_queue
        return len(self._host_q) < self._host_depth

    def next_event_ns(self) -> int | None:
        """When the model next has something to do (``None``: nothing, until
        the host sends)."""
        times = [self._events[0][0]] if self._events else []
        for index, device in enumerate(self.devices):
            due = device.next_tick_ns()
            if due is not None:
                times.append(max(due, self._tick_floor[index]))
        return min(times) if times else None

    def run_until(self, now_ns: int) -> None:
        """Carry out everything due up to ``now_ns``, in time order (at one
        instant: parses that end, then device timers, then frames that
        arrive, then arbitration)."""
        devices = self.devices
        floor = self._tick_floor
        events = self._events
        while True:
            tick_at: int | None = None
            for index, device in enumerate(devices):
                due = device.next_tick_ns()
                if due is not None:
                    due = max(due, floor[index])
                    if tick_at is None or due < tick_at:
                        tick_at = due
            if tick_at is not None and tick_at <= now_ns and (
                    not events or (tick_at, _TIMERS) <= (events[0][0], events[0][1])):
                self.now_ns = max(self.now_ns, tick_at)
                for index, device in enumerate(devices):
                    due = device.next_tick_ns()
                    if due is not None and max(due, floor[index]) <= tick_at:
                        floor[index] = tick_at + 1  # a model that does not move its timer on
                        for msg in device.tick(tick_at):
                            self._queue_tx(index, msg, tick_at)
                continue
            if not events or events[0][0] > now_ns:
                break
            t, _, _, kind, node, payload = heapq.heappop(events)
            self.now_ns = max(self.now_ns, t)
            self._take(t, kind, node, payload)
        self.now_ns = max(self.now_ns, now_ns)

    # ---- events ------------------------------------------------------------
    def _push(self, t: int, kind: int, node: int, payload: Any) -> None:
        self._seq += 1
        heapq.heappush(self._events, (t, _PRIORITY[kind], self._seq, kind, node, payload))

    def _note(self, what: str, t: int, msg: can.Message) -> None:
        if self.trace is not None:
            self.trace(what, t, msg)

    def _take(self, t: int, kind: int, node: int, payload: Any) -> None:
        if kind == _HOST:
            self._from_host(t, payload)
        elif kind == _ARBITRATE:
            self._arbitration_due = False
            self._arbitrate(t)
        elif kind == _WIRE_END:
            self._wire_end(t, node, payload)
        elif kind == _PARSE_END:
            self._parse_end(t, node)
        elif kind == _QUEUE_TX:
            self._queue_tx(node, payload, t)
        elif kind == _POLL:
            self._poll(t)

    def _from_host(self, t: int, msg: can.Message) -> None:
        self.counters.host_frames += 1
        self._note("host", t, msg)
        if not self._wire:
            self._arrive(t, msg, _HOST_NODE)
        elif self.converter is not None:
            if len(self._usb_out) >= self.converter.host_queue:
                self.converter_counters.host_queue_dropped += 1
                self._note("drop_host_queue", t, msg)
                return
            self._sent_at[id(msg)] = t
            self._usb_out.append(msg)
            self._schedule_poll(t)
        else:
            if len(self._host_q) >= self._host_depth:
                self.counters.host_tx_dropped += 1
                self._note("drop_host_tx", t, msg)
                return
            self._sent_at[id(msg)] = t
            self._host_q.append((arbitration_key(msg), msg))
            self._want_arbitration(t)

    def _queue_tx(self, index: int, msg: can.Message, t: int) -> None:
        """A device's frame (reply or broadcast) enters its TX queue at ``t``."""
        firmware = self.firmware[index]
        firmware.counters.replies += 1
        if not self._wire:
            self._arrive(t, msg, index)
            return
        queue = self._device_q[index]
        if len(queue) >= firmware.tx_depth:
            firmware.counters.tx_dropped += 1
            self._note("drop_device_tx", t, msg)
            return
        queue.append((arbitration_key(msg), msg))
        self._want_arbitration(t)

    def _want_arbitration(self, t: int) -> None:
        if not self._wire_busy and not self._arbitration_due:
            self._arbitration_due = True
            self._push(t, _ARBITRATE, 0, None)

    def _arbitrate(self, t: int) -> None:
        if self._wire_busy:
            return
        best_key: int | None = None
        best_node = _HOST_NODE
        if self._host_q:
            best_key = self._host_q[0][0]
        for index, queue in enumerate(self._device_q):
            if queue and (best_key is None or queue[0][0] < best_key):
                best_key, best_node = queue[0][0], index
        if best_key is None:
            return
        queue = self._host_q if best_node == _HOST_NODE else self._device_q[best_node]
        _, msg = queue.popleft()
        duration = wire_time_ns(msg, self._bitrate, self._data_bitrate, self._worst)
        self._wire_busy = True
        self.counters.frames_on_wire += 1
        self.counters.wire_busy_ns += duration
        self._note("wire_start", t, msg)
        self._push(t + duration, _WIRE_END, best_node, msg)

    def _wire_end(self, t: int, sender: int, msg: can.Message) -> None:
        self._wire_busy = False
        self._note("wire_end", t, msg)
        if sender == _HOST_NODE:
            sent = self._sent_at.pop(id(msg), None)
            if sent is not None:
                if t - sent > self.counters.host_residence_max_ns:
                    self.counters.host_residence_max_ns = t - sent
                if self.residences is not None:
                    self.residences.append((sent, t - sent))
        self._arrive(t, msg, sender)
        self._want_arbitration(t)

    def _arrive(self, t: int, msg: can.Message, sender: int) -> None:
        """``msg`` is complete on the bus at ``t``: every other node sees it."""
        key = route_key(msg.arbitration_id, msg.is_extended_id)
        receivers: Sequence[int] = self._listeners.get(key)
        if self._accept_all:
            receivers = sorted({*receivers, *self._accept_all})
        for index in receivers:
            if index == sender:
                continue
            firmware = self.firmware[index]
            if not firmware.arrive(msg):
                self._note("drop_device_rx", t, msg)
                continue
            if not firmware.parsing:
                self._start_parse(index, t)
        if sender != _HOST_NODE:
            self._toward_host(t, msg)

    def _start_parse(self, index: int, t: int) -> None:
        firmware = self.firmware[index]
        firmware.parsing = True
        if firmware.parse_ns:
            self._push(t + firmware.parse_ns, _PARSE_END, index, None)
        else:
            self._parse_end(t, index)

    def _parse_end(self, t: int, index: int) -> None:
        firmware = self.firmware[index]
        msg = firmware.finish_parse()
        reply = None
        if self._own[index].hears(route_key(msg.arbitration_id, msg.is_extended_id)):
            self._note("parse", t, msg)
            reply = self.devices[index].handle(msg, t)
        if reply is not None:
            if firmware.latency_ns:
                self._push(t + firmware.latency_ns, _QUEUE_TX, index, reply)
            else:
                self._queue_tx(index, reply, t)
        if firmware.fifo:
            if firmware.parse_ns:
                self._push(t + firmware.parse_ns, _PARSE_END, index, None)
            else:
                self._parse_end(t, index)
        else:
            firmware.parsing = False

    def _toward_host(self, t: int, msg: can.Message) -> None:
        msg.timestamp = t / 1e9
        if self.converter is None:
            self._to_host(t, msg)
            return
        if len(self._usb_in) >= self.converter.rx_buffer:
            self.converter_counters.rx_buffer_dropped += 1
            self._note("drop_rx_buffer", t, msg)
            return
        self._usb_in.append(msg)
        self._schedule_poll(t)

    def _to_host(self, t: int, msg: can.Message) -> None:
        self.counters.to_host += 1
        self._note("to_host", t, msg)
        self._deliver(msg)

    # ---- the converter -----------------------------------------------------
    # The converter's buffer is the host node's TX queue, _host_q: frames from
    # it go on the wire one at a time as they win arbitration.
    def _schedule_poll(self, t: int) -> None:
        """The first USB poll strictly after ``t`` on the poll grid, unless one
        is due already (it takes whatever waits then)."""
        if self._poll_due is not None:
            return
        period = self._poll_ns
        due = self._origin + ((t - self._origin) // period + 1) * period
        self._poll_due = due
        self._push(due, _POLL, 0, None)

    def _poll(self, t: int) -> None:
        spec = self.converter
        assert spec is not None
        self._poll_due = None
        counters = self.converter_counters
        counters.polls += 1
        limit = spec.frames_per_poll
        moved = 0
        while self._usb_out and (limit is None or moved < limit):
            msg = self._usb_out.popleft()
            moved += 1
            if len(self._host_q) >= spec.buffer:
                counters.buffer_dropped += 1
                self._sent_at.pop(id(msg), None)
                self._note("drop_buffer", t, msg)
                continue
            counters.to_bus += 1
            self._host_q.append((arbitration_key(msg), msg))
        counters.largest_burst = max(counters.largest_burst, moved)
        if moved:
            self._want_arbitration(t)
        delivered = 0
        while self._usb_in and (limit is None or delivered < limit):
            counters.to_host += 1
            delivered += 1
            self._to_host(t, self._usb_in.popleft())
        if self._usb_out or self._usb_in:
            self._schedule_poll(t)
