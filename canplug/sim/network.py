"""The simulated side of a bus: simulated devices behind one python-can bus.

In-process (``simulate: true``), that bus is a python-can ``virtual`` bus on
the host's channel; on its own (``canplug sim``), any python-can interface
another process can reach (``udp_multicast``, ``socketcan``, ``remote``).

Without a model of the bus (no ``bus.sim.wire``, no converter, no firmware
limit on any device) the devices answer the moment a frame arrives, as they
always did. With one, a :class:`~canplug.sim.wire.BusModel` decides what
reaches whom and when, from each frame's arrival time: on the in-process
virtual bus a host frame is stamped with the simulation's clock the moment
the host sends it (inside the host's ``send``), so a run under a fake clock
is exact; on other transports it is stamped when it is received.

Two ways to run it: ``pump()`` does what is due up to now, inline, which
keeps tests deterministic under a fake clock; ``start()`` runs a thread that
blocks in ``recv`` (releasing the GIL) until a frame arrives or the model's
next event is due.
"""

from __future__ import annotations

import errno
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import can
import can.interfaces.virtual as virtual

from canplug.bus import route_key
from canplug.clock import Clock, arrival_ns, is_real_time
from canplug.config_model import BusSimSpec, BusSpec, SimSpec
from canplug.errors import exception_text
from canplug.sim.listen import Listeners, listen_masks
from canplug.sim.wire import BusModel

__all__ = ["SimDevice", "SimNetwork", "Simulation", "PumpingClock"]

_IDLE_WAIT_S = 0.05  # the thread's longest wait: how soon it sees stop()


class SimDevice(Protocol):
    """What a simulated device offers the network."""

    name: str
    origin_ns: int

    def listen_keys(self) -> list[int]:
        """Route keys (see :func:`canplug.bus.route_key`) of the frames it answers.
        A model whose frames carry data in their id also says which ids it
        hears by their other bits with ``listen_masks() -> list[tuple[int,
        int]]`` (route key, key mask; optional, see :mod:`canplug.sim.listen`)."""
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


class _ArrivalQueue(queue.Queue[Any]):
    """A virtual bus's receive queue that stamps each frame with ``clock``
    as it is put, which happens inside the sender's ``send``.

    ``admit``, when set, is asked first (inside the send, with the frame's
    stamp) whether the frame finds room on the host's side of the simulated
    bus; a ``False`` refuses the send with ENOBUFS, as a full SocketCAN queue
    does. The stamp is read before ``admit`` runs: what it does (an inline
    model brought up to the stamp, on the sender's thread, for a time that
    varies with the model's backlog) is the simulator's work, not the time
    the host handed the frame over (stamped after it, evenly paced frames
    reached the firmware from 30 µs to 80 µs off their spacing on a real
    clock)."""

    def __init__(self, clock: Clock) -> None:
        super().__init__()
        self._clock = clock
        self.admit: Callable[[int], bool] | None = None

    def _put(self, item: Any) -> None:
        now = self._clock.now_ns()
        admit = self.admit
        if admit is not None and not admit(now):
            raise can.CanOperationError("simulated host TX queue full: no buffer space available",
                                        error_code=errno.ENOBUFS)
        self.queue.append((now, item))


def _virtual_sender(bus: can.BusABC) -> Callable[[can.Message], None] | None:
    """python-can's ``VirtualBus.send`` without its ``deepcopy`` of every frame
    (``None`` for another kind of bus): each receiver gets a new frame of the
    same fields, the payload shared when it is ``bytes`` (immutable), else
    copied. A deep copy is most of what a simulated device's reply costs,
    and the simulated side builds every frame it sends anew, so one
    constructor call does. Timestamps, ``channel``, ``is_rx`` and a closed
    bus as python-can's ``send`` has them."""
    if type(bus) is not virtual.VirtualBus or not isinstance(getattr(bus, "channel", None), list):
        return None
    queues: list[queue.Queue[Any]] = bus.channel
    own = bus.queue
    channel_id = bus.channel_id
    preserve = bus.preserve_timestamps
    echo = bus.receive_own_messages
    check_open = bus._check_if_open
    message = can.Message
    now = time.time

    def send(msg: can.Message) -> None:
        check_open()
        stamp = msg.timestamp if preserve else now()
        payload: bytes | bytearray = msg.data
        data = payload if type(payload) is bytes else bytes(payload)
        full = 0
        for bus_queue in queues:
            if bus_queue is own and not echo:
                continue
            out = message(timestamp=stamp, arbitration_id=msg.arbitration_id,
                          is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                          is_error_frame=msg.is_error_frame, channel=channel_id, dlc=msg.dlc,
                          is_fd=msg.is_fd, is_rx=bus_queue is not own,
                          bitrate_switch=msg.bitrate_switch,
                          error_state_indicator=msg.error_state_indicator, check=False)
            out.data = data  # type: ignore[assignment]  # not through the constructor: it makes a bytearray
            try:
                # never blocks: a receiver opened with a bounded queue (python-can's
                # rx_queue_size) that is full loses the frame, as a driver's full ring
                # does; waiting would hang the inline simulator, the host's own thread
                bus_queue.put_nowait(out)
            except queue.Full:
                full += 1
        if full:
            raise can.CanOperationError(f"frame 0x{msg.arbitration_id:X} dropped: the receive queue "
                                        f"of {full} bus(es) on the channel is full")
    return send


def _stamp_arrivals(bus: can.BusABC, clock: Clock) -> _ArrivalQueue | None:
    """Replace a python-can virtual bus's receive queue by an
    :class:`_ArrivalQueue` (``None`` for another kind of bus)."""
    if not isinstance(bus, virtual.VirtualBus):
        return None
    arrivals = _ArrivalQueue(clock)
    with virtual.channels_lock:
        queues = bus.channel
        index = next(i for i, q in enumerate(queues) if q is bus.queue)
        queues[index] = arrivals
        bus.queue = arrivals
    return arrivals


class SimNetwork:
    """Simulated devices answering on one bus.

    ``channel`` names the host's python-can ``virtual`` channel, on which the
    network opens its own bus, unless ``transport`` (an open python-can bus,
    which the network then owns and closes) is given. ``specs`` are the
    devices' ``sim:`` sections (their firmware), ``bus_spec`` the bus (its
    bitrate and ``sim:`` model).
    """

    def __init__(self, channel: str | int, devices: Sequence[SimDevice], clock: Clock, *,
                 specs: Sequence[SimSpec] | None = None, bus_spec: BusSpec | None = None,
                 transport: can.BusABC | None = None) -> None:
        self.channel = channel
        self.devices = list(devices)
        self.specs = list(specs) if specs is not None else [SimSpec() for _ in self.devices]
        self.bus_spec = bus_spec if bus_spec is not None else BusSpec(channel=channel)
        self._by_id: Listeners[SimDevice] = Listeners.of(
            (device, device.listen_keys(), listen_masks(device)) for device in self.devices)
        self._clock = clock
        origin = clock.now_ns()
        for device in self.devices:
            device.origin_ns = origin  # time zero of fault schedules and signals
        sim: BusSimSpec = self.bus_spec.sim
        self.timed = sim.timed or any(spec.firmware_limited for spec in self.specs)
        """Whether a :class:`BusModel` decides (wire, converter or firmware limits)."""
        if transport is None:
            transport = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                                preserve_timestamps=self.timed)
        self._bus = transport
        self._arrivals = _stamp_arrivals(transport, clock)
        self._wall_stamps = is_real_time(clock)
        self._send_frame = _virtual_sender(transport) or transport.send
        self.model: BusModel | None = None
        if self.timed:
            self.model = BusModel(self.devices, self.specs, sim, bitrate=self.bus_spec.bitrate,
                                  data_bitrate=self.bus_spec.data_bitrate, origin_ns=origin,
                                  deliver=self._send)
            if self._arrivals is not None and sim.timed:
                # the host's send waits for room, as on a real bus (refused while its
                # queue is full, retried until its frame timeout), while pumped inline
                self._arrivals.admit = self._admit
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_handled = 0
        self.frames_sent = 0
        self.errors = 0
        self.thread_error: str | None = None
        """Why the background thread ended, if it ended of an exception."""
        self.tap: Callable[[can.Message, bool], None] | None = None
        """Told of every frame the network takes (``False``) and sends
        (``True``), from the simulator's side (``canplug sim --record``)."""

    @property
    def transport(self) -> can.BusABC:
        """The python-can bus the network sends and receives on."""
        return self._bus

    # ---- receiving and sending ---------------------------------------------
    def _receive(self, timeout_s: float) -> tuple[int, can.Message] | None:
        """The next host frame and when it arrived, waiting up to ``timeout_s``
        (told to :attr:`tap`)."""
        item = self._take(timeout_s)
        tap = self.tap
        if item is not None and tap is not None:
            tap(item[1], False)
        return item

    def _take(self, timeout_s: float) -> tuple[int, can.Message] | None:
        if self._arrivals is not None:
            if timeout_s <= 0:  # the pump's poll: the deque itself (atomic; the queue is unbounded,
                try:            # so no waiting sender needs the queue's notification)
                    item: tuple[int, can.Message] = self._arrivals.queue.popleft()
                except IndexError:
                    return None
                return item
            try:
                stamped: tuple[int, can.Message] = self._arrivals.get(block=True, timeout=timeout_s)
            except queue.Empty:
                return None
            return stamped
        msg = self._bus.recv(timeout=timeout_s)
        if msg is None:
            return None
        # the frame's own stamp where the transport gives one on the wall clock
        # (udp_multicast's and SocketCAN's kernel receive stamps: when it reached
        # this process's socket, however late this process got to it), so a stall
        # of the simulator does not bunch evenly paced frames; else now
        now = self._clock.now_ns()
        return arrival_ns(msg.timestamp, now, self._wall_stamps), msg

    def _send(self, msg: can.Message) -> None:
        try:
            self._send_frame(msg)
            self.frames_sent += 1
        except can.CanError:
            self.errors += 1
            return
        tap = self.tap
        if tap is not None:
            tap(msg, True)

    def _admit(self, now_ns: int) -> bool:
        """Inside the host's send (pumped inline only: the host's thread runs
        the model): bring the model up to the frame's stamp ``now_ns``, and
        whether the frame finds room on the host's side; counted when it
        does not."""
        model = self.model
        if model is None or self._thread is not None:
            return True  # a background thread runs the model: a full queue drops
        self.pump(now_ns)
        if model.host_has_room():
            return True
        model.counters.host_tx_refused += 1
        return False

    def pump(self, until_ns: int | None = None) -> int:
        """Do what is due up to now (or ``until_ns``): take every frame that
        has arrived, send what the devices (and the bus model) have due.
        Returns how many host frames were taken."""
        if self.model is None:
            self._tick()
            count = 0
            while (item := self._receive(0.0)) is not None:
                self._handle(item[1])
                count += 1
            return count
        now = self._clock.now_ns() if until_ns is None else until_ns
        count = 0
        while (item := self._receive(0.0)) is not None:
            if not item[1].is_error_frame:
                self.model.host_frame(min(item[0], now), item[1])
            count += 1
        self.model.run_until(now)
        return count

    def _tick(self) -> None:
        now = self._clock.now_ns()
        for device in self.devices:
            for msg in device.tick(now):
                self._send(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        for device in self._by_id.get(route_key(msg.arbitration_id, msg.is_extended_id)):
            reply = device.handle(msg, self._clock.now_ns())
            self.frames_handled += 1
            if reply is not None:
                self._send(reply)

    def _next_due_ns(self) -> int | None:
        if self.model is not None:
            return self.model.next_event_ns()
        dues = [d for device in self.devices if (d := device.next_tick_ns()) is not None]
        return min(dues) if dues else None

    # ---- the background thread ---------------------------------------------
    def start(self) -> None:
        """Answer frames and run the timers from a background thread until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="canplug-sim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                due = self._next_due_ns()
                now = self._clock.now_ns()
                timeout = _IDLE_WAIT_S if due is None else min(_IDLE_WAIT_S, max(0.0, (due - now) / 1e9))
                item = self._receive(timeout)
                if self.model is None:
                    if item is not None:
                        self._handle(item[1])
                    self._tick()
                    continue
                while item is not None:
                    if not item[1].is_error_frame:
                        self.model.host_frame(item[0], item[1])
                    item = self._receive(0.0)
                self.model.run_until(self._clock.now_ns())
        except BaseException as exc:  # noqa: BLE001 - the simulated devices fall silent; say why
            # (a plugin's model raising SystemExit or KeyboardInterrupt in this
            # thread too: the thread ends, and whoever watches it must be told)
            self.thread_error = f"{type(exc).__name__}: {exception_text(exc) or '(no message)'}"

    def stop(self) -> None:
        """Stop the background thread, if any."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None

    @property
    def running(self) -> bool:
        """Whether the background thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop and shut the simulator's bus down."""
        self.stop()
        self._bus.shutdown()

    def stats(self) -> dict[str, Any]:
        """Counters of the network, its bus model and each device's firmware, JSON-ready."""
        out: dict[str, Any] = {"frames_sent": self.frames_sent, "errors": self.errors,
                               "timed": self.timed}
        if self.thread_error is not None:
            out["thread_error"] = self.thread_error
        model = self.model
        if model is not None:
            out["bus"] = model.counters.as_dict()
            if model.converter is not None:
                out["converter"] = model.converter_counters.as_dict()
            out["devices"] = {d.name: f.counters.as_dict()
                              for d, f in zip(model.devices, model.firmware)}
        return out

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

    @property
    def timed(self) -> bool:
        """Whether a bus model decides on any bus (see :attr:`SimNetwork.timed`)."""
        return any(n.timed for n in self.networks)

    def next_event_ns(self) -> int | None:
        """When the next thing is due on any bus (a device's timer, a frame's
        wire end, a parse, a USB poll), or ``None``."""
        dues = [d for n in self.networks if (d := n._next_due_ns()) is not None]
        return min(dues) if dues else None

    def stats(self) -> dict[str, Any]:
        """Per bus (by the bus's name), :meth:`SimNetwork.stats`."""
        return {str(n.bus_spec.name): n.stats() for n in self.networks}

    def clear_residence(self) -> None:
        """Start the buses' ``host_residence_max_ns`` afresh (after a start-up
        whose burst is not what the steady state sends)."""
        for network in self.networks:
            if network.model is not None:
                network.model.counters.host_residence_max_ns = 0

    def log_residences(self, on: bool) -> None:
        """Start (afresh) or stop logging each host frame's ``(sent_ns,
        residence_ns)`` on the buses' models (:attr:`BusModel.residences`)."""
        for network in self.networks:
            if network.model is not None:
                network.model.residences = [] if on else None

    def residences(self) -> list[tuple[int, int]]:
        """What :meth:`log_residences` logged, every bus together."""
        return [r for n in self.networks if n.model is not None and n.model.residences is not None
                for r in n.model.residences]

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class PumpingClock:
    """A clock whose waits pump an inline :class:`Simulation` at its events.

    With a bus model, replies leave after parse times and latencies, not the
    moment a command arrives; pumped only after each ``write()``, they would
    reach the host a cycle late. A control loop waiting on this clock pumps
    the simulation at each of its event times up to the deadline, so the
    frames reach the host when the model says, on the loop's own thread
    (nothing competes with it for the GIL), and exactly so under a fake clock.
    Reading its time also brings the simulation up to that time: a late
    cycle, which does not wait, reads what the model sent meanwhile (the loop
    reads the time before each ``read()``).
    """

    def __init__(self, inner: Clock, sim: Simulation) -> None:
        self.inner = inner
        self._sim = sim
        self.real_time = bool(getattr(inner, "real_time", False))

    def now_ns(self) -> int:
        """The inner clock's time, the simulation brought up to it."""
        now = self.inner.now_ns()
        due = self._sim.next_event_ns()
        if due is not None and due <= now:
            self._sim.pump()
        return now

    def sleep_until(self, deadline_ns: int) -> None:
        """Wait until ``deadline_ns``, pumping the simulation at each event before it."""
        while (due := self._sim.next_event_ns()) is not None and due < deadline_ns:
            self.inner.sleep_until(due)
            self._sim.pump()
        self.inner.sleep_until(deadline_ns)
