"""An independent discrete-event model of one CAN bus behind a periodic host,
to check ``canplug tune`` (and ``canplug.sim``) against: the *true* limits of a
set of firmware, wire and converter parameters.

It deliberately imports nothing of canplug: it is written from the physical
description (DESIGN.md "Physical facts", docs/simulation.md's firmware, wire
and converter models, the article's procedure), so an error in the simulator
or the engine does not carry over into the reference it is judged against.

What is modelled (times are integer nanoseconds; every tie is settled by a
rule written down here, never by the order code happens to run in):

- **The host**: a loop at rate ``f``; cycle ``k`` is due at ``phase + k/f``.
  Each cycle sends one command per device, device ``i`` (0-based) at
  ``start + i*d`` and never less than ``d`` after the previous frame (the
  previous cycle's too), as a blocking ``write()`` does; the cycle ends with
  its last send. A cycle that ends after the next is due is an *overrun*;
  the next then starts when this one ends (re-anchored if over a period late,
  as canplug's loop does). Commands are 8-byte classic frames on ids
  ``1..N`` (MIT style), replies ``reply_bytes`` on ``reply_id`` (0).
- **The deadline of a reply**: the reply to cycle ``k``'s command must have
  reached the host by the start of cycle ``k+1`` (``deadline="cycle"``: the
  next ``read()``, after which ``write()`` sends the next commands), or by
  the device's own next command (``deadline="own"``). Later is *late*; never
  is *missed* (a frame was dropped).
- **The wire** (``wire=True``): a frame occupies it for its length at the
  bitrate, worst-case bit stuffing by default (Davis et al.:
  ``g + 8n + 13 + floor((g + 8n - 1)/4)``, ``g`` = 34 / 54; interframe space
  included), and every other node receives it when it is complete. When the
  wire is free the nodes' TX queues arbitrate: each node offers the oldest
  frame of its queue, the lowest id wins; equal ids (every device's reply on
  id 0, which a real bus would turn into an error frame) go in node order,
  the host first. Without the wire a frame arrives the instant it is sent.
- **A USB-CAN converter** (optional, needs the wire): a frame the host sends
  waits in the host's USB queue (``host_queue`` frames) until the first poll
  *strictly after* it was sent (polls every ``poll_us`` on a grid from time
  0; a frame sent exactly on a poll waits for the next); a poll moves up to
  ``frames_per_poll`` frames (all by default) into the converter's TX buffer
  (``buffer`` frames; a frame finding it full is dropped), which is the
  host's node on the wire. Frames from the bus wait in its RX buffer
  (``rx_buffer``) for the first poll strictly after they were complete.
- **Each device's firmware**: an RX FIFO of ``fifo`` frames, the one being
  parsed included (a frame arriving to a full FIFO is dropped), drained one
  frame per ``parse_us``; a parse that ends frees its slot *before* a frame
  arriving at the same instant takes one. ``accept_all``: every frame on the
  bus enters the FIFO and costs a parse (software filtering), else only its
  own commands. The reply to an own command enters the device's TX queue
  (``tx_queue`` frames, else dropped) ``reply_latency_us`` after the parse
  ends; parsing goes on meanwhile (the latency is a pipeline, not a stall).

At one instant events are taken in this order: parse ends; polls; frames
that become complete, are sent or are ready to send; then the wire
arbitrates among everything queued.

The **true limits** (:func:`min_delay_us`, :func:`max_rate_hz`,
:func:`min_frame_timeout_us`) are judged over a run of ``cycles`` cycles from
an idle bus; behind a converter, over every phase of the host's cycles
against the poll grid (the run is repeated with the cycle start on each
phase where a host frame lands exactly on a poll: between those phases what
reaches the bus is the same and a later start only helps, so these are the
worst). "No frame dropped" counts the frames that matter: a command that
does not reach its own device's parser, a reply that does not reach the host.
A software-filtering FIFO dropping *another* device's frame costs nothing
and is reported apart (``foreign_drops``).

Limits of the model: the stuffing is worst case for every frame (real frames
lie between nominal and worst); no error frames, retransmissions or bus-off;
no host jitter (the host is exact, as under canplug's FakeClock); the
searches scan the delay down / the rate up in small geometric steps and
bisect the first failure, so an unstable band narrower than a step between
two stable points is not seen; a backlog that grows slower than ``cycles``
cycles reveal is not seen either (checks of the wire's and each parser's
work per cycle, and of ``N * d`` against the period, catch the sustained
cases). The steady state is judged: with ``startup`` the enable frames go
first, as canplug's ``activate()`` sends them, and ``judge_from`` says from
which cycle on the run is judged.
"""

from __future__ import annotations

import heapq
from collections import Counter, deque
from dataclasses import dataclass, field

__all__ = ["DeviceLimits", "ConverterLimits", "BusSetup", "Run", "frame_bits", "wire_time_ns",
           "simulate", "judge_run", "judge_point", "Verdict", "Limit", "min_delay_us", "max_rate_hz", "min_frame_timeout_us",
           "bus_ceiling_hz", "load_ceiling_hz", "fifo_min_delay_us", "burst_min_delay_us",
           "converter_min_delay_us", "latency_rate_limit_hz", "converter_latency_rate_limit_hz",
           "ASSUMPTIONS"]

ASSUMPTIONS = __doc__ or ""

_NS = 1000  # ns per µs


def frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = True) -> int:
    """Bits of one classic data frame, interframe space included (Davis et al.)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN: 0..8 data bytes, got {data_bytes}")
    g = 54 if extended else 34
    bits = g + 8 * data_bytes + 13
    return bits + (g + 8 * data_bytes - 1) // 4 if worst_case else bits


def wire_time_ns(data_bytes: int, bitrate: int, *, worst_case: bool = True) -> int:
    """Wire time of one 11-bit-id classic frame, whole ns."""
    return round(frame_bits(data_bytes, worst_case=worst_case) * 1e9 / bitrate)


@dataclass(frozen=True)
class DeviceLimits:
    """One device's firmware."""

    parse_us: float = 0.0
    reply_latency_us: float = 0.0
    fifo: int | None = None
    """RX FIFO depth, the frame being parsed included (None: unbounded)."""
    accept_all: bool = False
    """Software filtering: every frame on the bus enters the FIFO."""
    tx_queue: int = 8
    replies: bool = True


@dataclass(frozen=True)
class ConverterLimits:
    """A USB-CAN converter in front of the bus."""

    poll_us: float
    buffer: int = 16
    host_queue: int = 64
    frames_per_poll: int | None = None
    rx_buffer: int = 64


@dataclass(frozen=True)
class BusSetup:
    """One bus, its devices (node ids 1..N in this order) and the host side."""

    devices: tuple[DeviceLimits, ...]
    bitrate: int = 1_000_000
    worst_case: bool = True
    wire: bool = True
    command_bytes: int = 8
    reply_bytes: int = 8
    reply_id: int = 0
    host_tx_queue: int = 10
    """The host controller's TX queue on a direct bus (Linux txqueuelen 10)."""
    converter: ConverterLimits | None = None

    def __post_init__(self) -> None:
        if not self.devices:
            raise ValueError("expected at least one device")
        if self.converter is not None and not self.wire:
            raise ValueError("a converter drains onto the wire: expected wire=True")

    @property
    def command_ns(self) -> int:
        return wire_time_ns(self.command_bytes, self.bitrate, worst_case=self.worst_case) if self.wire else 0

    @property
    def reply_ns(self) -> int:
        return wire_time_ns(self.reply_bytes, self.bitrate, worst_case=self.worst_case) if self.wire else 0


@dataclass
class Run:
    """One simulated run and what it measured."""

    rate_hz: float
    delay_us: float
    phase_ns: int
    cycles: int
    starts: list[int] = field(default_factory=list)
    """Each cycle's start, and one more: the next cycle's (the last deadline)."""
    sends: list[list[int]] = field(default_factory=list)
    reply_at: dict[tuple[int, int], int] = field(default_factory=dict)
    """(cycle, device) -> when the reply reached the host."""
    command_done: dict[tuple[int, int], int] = field(default_factory=dict)
    """(cycle, device) -> when the command was complete on the wire (parsed-to-be)."""
    drops: Counter[str] = field(default_factory=Counter)
    """Frames that matter, dropped, by where: fifo, device_tx, host_tx,
    host_queue, buffer, rx_buffer."""
    foreign_drops: int = 0
    overruns: int = 0
    late: int = 0
    missed: int = 0
    late_by_device: Counter[int] = field(default_factory=Counter)
    worst_lateness_ns: int = 0
    residence_max_ns: int = 0
    """Longest time from a command's send to its end on the wire."""
    wire_busy_ns: int = 0
    last_reply_ns: int = 0
    """Latest reply arrival relative to its cycle's start."""
    judge_from: int = 0
    """The first cycle judged: the frames of earlier ones (and the enable
    frames) are not counted in ``drops``, late or missed."""
    unjudged_drops: int = 0

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())


# event kinds and their order at one instant
_PARSE_END, _POLL, _SEND, _WIRE_END, _READY, _ARBITRATE = range(6)
_PRIORITY = {_PARSE_END: 0, _POLL: 1, _SEND: 2, _WIRE_END: 2, _READY: 2, _ARBITRATE: 3}
_HOST = -1


@dataclass(slots=True)
class _Frame:
    ident: int
    wire_ns: int
    cycle: int
    device: int  # the device it is for (a command) or from (a reply)
    is_reply: bool
    sent_ns: int = 0


class _Model:
    def __init__(self, setup: BusSetup) -> None:
        self.s = setup
        self.events: list[tuple[int, int, int, int, object]] = []
        self.seq = 0
        n = len(setup.devices)
        self.fifo: list[deque[_Frame]] = [deque() for _ in range(n)]
        self.parsing = [False] * n
        self.dev_q: list[deque[_Frame]] = [deque() for _ in range(n)]
        self.host_q: deque[_Frame] = deque()  # the controller's queue or the converter's buffer
        self.usb_out: deque[_Frame] = deque()
        self.usb_in: deque[_Frame] = deque()
        self.poll_due: int | None = None
        self.wire_busy = False
        self.arb_due = False
        self.parse_ns = [round(d.parse_us * _NS) for d in setup.devices]
        self.latency_ns = [round(d.reply_latency_us * _NS) for d in setup.devices]
        self.poll_ns = 0 if setup.converter is None else round(setup.converter.poll_us * _NS)
        self.run: Run | None = None

    # -- plumbing --
    def push(self, t: int, kind: int, payload: object = None) -> None:
        self.seq += 1
        heapq.heappush(self.events, (t, _PRIORITY[kind], self.seq, kind, payload))

    def go(self, run: Run) -> None:
        self.run = run
        while self.events:
            t, _, _, kind, payload = heapq.heappop(self.events)
            if kind == _SEND:
                assert isinstance(payload, _Frame)
                self.host_send(t, payload)
            elif kind == _POLL:
                self.poll(t)
            elif kind == _WIRE_END:
                assert isinstance(payload, tuple)
                self.wire_end(t, *payload)
            elif kind == _PARSE_END:
                assert isinstance(payload, int)
                self.parse_end(t, payload)
            elif kind == _READY:
                assert isinstance(payload, _Frame)
                self.device_tx(t, payload)
            else:
                self.arb_due = False
                self.arbitrate(t)

    def drop(self, where: str, frame: _Frame, matters: bool = True) -> None:
        run = self.run
        assert run is not None
        if not matters:
            run.foreign_drops += 1
        elif frame.cycle < run.judge_from:
            run.unjudged_drops += 1
        else:
            run.drops[where] += 1

    # -- host side --
    def host_send(self, t: int, frame: _Frame) -> None:
        s = self.s
        frame.sent_ns = t
        if not s.wire:
            self.complete(t, frame, _HOST)
            return
        conv = s.converter
        if conv is not None:
            if len(self.usb_out) >= conv.host_queue:
                self.drop("host_queue", frame)
                return
            self.usb_out.append(frame)
            self.want_poll(t)
            return
        if len(self.host_q) >= s.host_tx_queue:
            self.drop("host_tx", frame)
            return
        self.host_q.append(frame)
        self.want_arbitration(t)

    def want_poll(self, t: int) -> None:
        if self.poll_due is None:
            due = (t // self.poll_ns + 1) * self.poll_ns  # strictly after t
            self.poll_due = due
            self.push(due, _POLL)

    def poll(self, t: int) -> None:
        conv = self.s.converter
        assert conv is not None
        self.poll_due = None
        limit = conv.frames_per_poll
        moved = 0
        while self.usb_out and (limit is None or moved < limit):
            frame = self.usb_out.popleft()
            moved += 1
            if len(self.host_q) >= conv.buffer:
                self.drop("buffer", frame)
                continue
            self.host_q.append(frame)
        if moved:
            self.want_arbitration(t)
        handed = 0
        while self.usb_in and (limit is None or handed < limit):
            self.to_host(t, self.usb_in.popleft())
            handed += 1
        if self.usb_out or self.usb_in:
            self.want_poll(t)

    def to_host(self, t: int, frame: _Frame) -> None:
        run = self.run
        assert run is not None
        if frame.is_reply:
            key = (frame.cycle, frame.device)
            if key not in run.reply_at:
                run.reply_at[key] = t

    # -- wire --
    def want_arbitration(self, t: int) -> None:
        if not self.wire_busy and not self.arb_due:
            self.arb_due = True
            self.push(t, _ARBITRATE)

    def arbitrate(self, t: int) -> None:
        if self.wire_busy:
            return
        best: tuple[int, int] | None = None  # (id, node)
        if self.host_q:
            best = (self.host_q[0].ident, _HOST)
        for node, queue in enumerate(self.dev_q):
            if queue and (best is None or queue[0].ident < best[0]):
                best = (queue[0].ident, node)
        if best is None:
            return
        node = best[1]
        frame = (self.host_q if node == _HOST else self.dev_q[node]).popleft()
        self.wire_busy = True
        assert self.run is not None
        self.run.wire_busy_ns += frame.wire_ns
        self.push(t + frame.wire_ns, _WIRE_END, (frame, node))

    def wire_end(self, t: int, frame: _Frame, sender: int) -> None:
        self.wire_busy = False
        self.complete(t, frame, sender)
        self.want_arbitration(t)

    def complete(self, t: int, frame: _Frame, sender: int) -> None:
        """``frame`` is complete on the bus at ``t``: every other node sees it."""
        run = self.run
        assert run is not None
        if not frame.is_reply:
            run.command_done[(frame.cycle, frame.device)] = t
            run.residence_max_ns = max(run.residence_max_ns, t - frame.sent_ns)
        for index, dev in enumerate(self.s.devices):
            if index == sender:
                continue
            own = not frame.is_reply and frame.device == index
            if own or dev.accept_all:
                self.arrive(t, index, frame, own)
        if sender != _HOST:
            conv = self.s.converter
            if conv is None:
                self.to_host(t, frame)
            elif len(self.usb_in) >= conv.rx_buffer:
                self.drop("rx_buffer", frame)
            else:
                self.usb_in.append(frame)
                self.want_poll(t)

    # -- firmware --
    def arrive(self, t: int, index: int, frame: _Frame, own: bool) -> None:
        depth = self.s.devices[index].fifo
        fifo = self.fifo[index]
        if depth is not None and len(fifo) >= depth:
            self.drop("fifo", frame, matters=own)
            return
        fifo.append(frame)
        if not self.parsing[index]:
            self.start_parse(t, index)

    def start_parse(self, t: int, index: int) -> None:
        self.parsing[index] = True
        if self.parse_ns[index]:
            self.push(t + self.parse_ns[index], _PARSE_END, index)
        else:
            self.parse_end(t, index)

    def parse_end(self, t: int, index: int) -> None:
        frame = self.fifo[index].popleft()
        dev = self.s.devices[index]
        if not frame.is_reply and frame.device == index and dev.replies:
            reply = _Frame(self.s.reply_id, self.s.reply_ns, frame.cycle, index, True)
            if self.latency_ns[index]:
                self.push(t + self.latency_ns[index], _READY, reply)
            else:
                self.device_tx(t, reply)
        if self.fifo[index]:
            self.start_parse(t, index)
        else:
            self.parsing[index] = False

    def device_tx(self, t: int, frame: _Frame) -> None:
        index = frame.device
        if not self.s.wire:
            self.complete(t, frame, index)
            return
        queue = self.dev_q[index]
        if len(queue) >= self.s.devices[index].tx_queue:
            self.drop("device_tx", frame)
            return
        queue.append(frame)
        self.want_arbitration(t)


def _schedule(n: int, period_ns: int, delay_ns: int, phase_ns: int, cycles: int,
              startup: bool = False) -> tuple[list[int], list[list[int]], int, list[int]]:
    """The host's side as canplug's blocking loop does it under an exact
    clock: the start and send times of ``cycles + 1`` cycles (the last one's
    only as the deadline of the run's last replies), how many of the first
    ``cycles`` overran (ended after the next was due), and with ``startup``
    the enable frames' send times (one per device from ``phase_ns``, paced
    like a plan; the loop starts when they are sent, its first frame one
    delay behind the last of them, as ``activate()`` then ``run()`` do)."""
    starts: list[int] = []
    sends: list[list[int]] = []
    overruns = 0
    due = phase_ns
    after: int | None = None
    last_send: int | None = None
    enable: list[int] = []
    if startup:
        enable = [phase_ns + i * delay_ns for i in range(n)]
        last_send = enable[-1]
        due = enable[-1]
    for k in range(cycles + 1):
        start = due if after is None else max(due, after)
        starts.append(start)
        first = start if last_send is None or not delay_ns else max(start, last_send + delay_ns)
        times = [first + i * delay_ns for i in range(n)]
        sends.append(times)
        last_send = times[-1]
        after = times[-1] if delay_ns else start  # a blocking write ends with its last send
        due += period_ns
        if after > due:
            overruns += k < cycles
            if after - due > period_ns:
                due = after  # re-anchored: never a burst to catch up
    return starts, sends, overruns, enable


def simulate(setup: BusSetup, rate_hz: float, delay_us: float, *, cycles: int = 12,
             phase_ns: int = 0, deadline: str = "cycle", startup: bool = False,
             judge_from: int = 0) -> Run:
    """One run of ``cycles`` cycles from an idle bus, the first due at
    ``phase_ns`` (the converter's poll grid is at multiples of its interval).
    ``startup``: each device's enable frame (a command-sized frame it
    answers) goes first, as ``activate()`` sends them; cycles before
    ``judge_from`` are not judged (canplug tune leaves out 2)."""
    if deadline not in ("cycle", "own"):
        raise ValueError(f"deadline: expected 'cycle' or 'own', found {deadline!r}")
    n = len(setup.devices)
    starts, sends, overruns, enable = _schedule(n, round(1e9 / rate_hz), round(delay_us * _NS),
                                                phase_ns, cycles, startup)
    run = Run(rate_hz, delay_us, phase_ns, cycles, starts, sends, overruns=overruns,
              judge_from=judge_from)
    model = _Model(setup)
    cmd_ns = setup.command_ns
    for i, t in enumerate(enable):
        model.push(t, _SEND, _Frame(i + 1, cmd_ns, -1, i, False))
    for k in range(cycles):
        for i in range(n):
            model.push(sends[k][i], _SEND, _Frame(i + 1, cmd_ns, k, i, False))
    model.go(run)
    judge_run(run, setup, deadline)
    return run


def judge_run(run: Run, setup: BusSetup, deadline: str = "cycle") -> None:
    """Count ``run``'s late and missed replies against ``deadline`` (see the
    module docstring) and its lateness figures."""
    run.late = run.missed = 0
    run.late_by_device.clear()
    run.worst_lateness_ns = 0
    run.last_reply_ns = 0
    for k in range(run.judge_from, run.cycles):
        for i, dev in enumerate(setup.devices):
            if not dev.replies:
                continue
            due = run.starts[k + 1] if deadline == "cycle" else run.sends[k + 1][i]
            at = run.reply_at.get((k, i))
            if at is None:
                run.missed += 1
                run.late_by_device[i] += 1
                continue
            run.last_reply_ns = max(run.last_reply_ns, at - run.starts[k])
            if at > due:
                run.late += 1
                run.late_by_device[i] += 1
                run.worst_lateness_ns = max(run.worst_lateness_ns, at - due)


def _phases(setup: BusSetup, rate_hz: float, delay_us: float, cycles: int) -> list[int]:
    """Cycle-start phases to try: 0 on a direct bus (nothing there depends on
    it); behind a converter, every phase that puts one of the run's host
    frames exactly on a poll (the host's schedule shifts rigidly with the
    phase), and 0."""
    conv = setup.converter
    if conv is None:
        return [0]
    poll = round(conv.poll_us * _NS)
    _, sends, _, _ = _schedule(len(setup.devices), round(1e9 / rate_hz), round(delay_us * _NS), 0,
                            cycles)
    return sorted({0, *((-t) % poll for times in sends[:cycles] for t in times)})


def _overloaded(setup: BusSetup, rate_hz: float, delay_us: float) -> str | None:
    """A sustained overload the run might be too short to show: the wire's
    or a parser's work per cycle over the period, or a plan that cannot start
    on time (each frame at least a delay after the one before, the previous
    cycle's too: ``N * d`` over the period slips a little every cycle)."""
    period = 1e9 / rate_hz
    n = len(setup.devices)
    if n * delay_us * _NS > period:
        return "plan (N x delay over the period)"
    replies = sum(1 for d in setup.devices if d.replies)
    if setup.wire and n * setup.command_ns + replies * setup.reply_ns > period:
        return "bus"
    for index, dev in enumerate(setup.devices):
        frames = (n + replies - (1 if dev.replies else 0)) if dev.accept_all else 1
        if not dev.accept_all and dev.parse_us * _NS > period:
            return f"parse (device {index + 1})"
        if dev.accept_all and frames * dev.parse_us * _NS > period and dev.fifo is None:
            return f"parse (device {index + 1})"
    return None


@dataclass
class Verdict:
    """A point judged over its phases."""

    ok: bool
    why: list[str]
    worst: Run
    """The first failing run (else the one whose last reply came latest)."""
    runs: int
    residence_max_ns: int
    """The longest send-to-wire-end time of any command, over the runs."""


def _bad(run: Run, criterion: str) -> bool:
    return run.dropped > 0 or (criterion == "all" and bool(run.late or run.missed or run.overruns))


def judge_point(setup: BusSetup, rate_hz: float, delay_us: float, *, cycles: int = 12,
                criterion: str = "all", deadline: str = "cycle", startup: bool = False,
                judge_from: int = 0) -> Verdict:
    """Run the point at every phase that matters (see :func:`_phases`);
    ``criterion``: ``drops`` (no frame that matters dropped), or ``all``
    (also no late or missed reply, no overrun, no sustained overload of the
    wire or a parser)."""
    if criterion not in ("drops", "all"):
        raise ValueError(f"criterion: expected 'drops' or 'all', found {criterion!r}")
    worst: Run | None = None
    residence = 0
    phases = _phases(setup, rate_hz, delay_us, cycles)
    for phase in phases:
        run = simulate(setup, rate_hz, delay_us, cycles=cycles, phase_ns=phase, deadline=deadline,
                       startup=startup, judge_from=judge_from)
        residence = max(residence, run.residence_max_ns)
        if worst is None or (not _bad(worst, criterion) and (
                _bad(run, criterion) or run.last_reply_ns > worst.last_reply_ns)):
            worst = run
    assert worst is not None
    why: list[str] = []
    if worst.dropped:
        why.append("drops: " + ", ".join(f"{k} {v}" for k, v in sorted(worst.drops.items())))
    if criterion == "all":
        if worst.late or worst.missed:
            why.append(f"late {worst.late}, missed {worst.missed} of {worst.cycles} cycles (devices "
                       + ", ".join(str(i + 1) for i in sorted(worst.late_by_device)) + ")")
        if worst.overruns:
            why.append(f"overruns {worst.overruns} (the plan is longer than the period)")
        over = _overloaded(setup, rate_hz, delay_us)
        if over is not None:
            why.append(f"sustained overload: {over}")
    return Verdict(not why, why, worst, len(phases), residence)


@dataclass
class Limit:
    """A limit found by a search, and what fails just past it."""

    value: float | None
    """``None``: not even the first point holds."""
    fails_with: list[str]
    evaluations: int
    at_bound: bool = False
    """Nothing failed within the search range (``value`` is its end)."""


def min_delay_us(setup: BusSetup, rate_hz: float, *, start_us: float = 1000.0, step: float = 1.03,
                 resolution_us: float = 0.01, cycles: int = 12, criterion: str = "drops",
                 startup: bool = False, judge_from: int = 0) -> Limit:
    """The smallest inter-frame delay ``d`` such that every delay from ``d`` up
    to ``start_us`` holds at ``rate_hz`` (by ``criterion``, see
    :func:`judge_point`): the delay scanned down in steps of ``step`` (below
    1 µs: straight to 0), the first failure bisected to ``resolution_us``."""
    evaluations = 0

    def ok(d: float) -> tuple[bool, list[str]]:
        nonlocal evaluations
        evaluations += 1
        v = judge_point(setup, rate_hz, d, cycles=cycles, criterion=criterion, startup=startup,
                        judge_from=judge_from)
        return v.ok, v.why

    good, why = ok(start_us)
    if not good:
        return Limit(None, why, evaluations)
    stable, failed = start_us, None
    fails_with: list[str] = []
    while stable > 0:
        d = stable / step
        if d < 1.0:
            d = 0.0
        good, why = ok(d)
        if good:
            stable = d
        else:
            failed, fails_with = d, why
            break
    if failed is None:
        return Limit(0.0, [], evaluations, at_bound=True)
    while stable - failed > resolution_us:
        mid = (stable + failed) / 2
        good, why = ok(mid)
        if good:
            stable = mid
        else:
            failed, fails_with = mid, why
    return Limit(stable, fails_with, evaluations)


def max_rate_hz(setup: BusSetup, delay_us: float, *, start_hz: float = 100.0, top_hz: float = 20000.0,
                step: float = 1.02, resolution_hz: float = 0.01, cycles: int = 12,
                deadline: str = "cycle", startup: bool = False, judge_from: int = 0) -> Limit:
    """The highest rate ``f`` such that every rate from ``start_hz`` up to ``f``
    holds at ``delay_us`` (no frame dropped, every reply before its deadline,
    no overrun): scanned up in steps of ``step``, the first failure bisected
    to ``resolution_hz``."""
    evaluations = 0

    def ok(f: float) -> tuple[bool, list[str]]:
        nonlocal evaluations
        evaluations += 1
        v = judge_point(setup, f, delay_us, cycles=cycles, criterion="all", deadline=deadline,
                        startup=startup, judge_from=judge_from)
        return v.ok, v.why

    good, why = ok(start_hz)
    if not good:
        return Limit(None, why, evaluations)
    stable, failed = start_hz, None
    fails_with: list[str] = []
    while stable < top_hz:
        f = min(stable * step, top_hz)
        good, why = ok(f)
        if good:
            stable = f
        else:
            failed, fails_with = f, why
            break
    if failed is None:
        return Limit(stable, [], evaluations, at_bound=True)
    while failed - stable > resolution_hz:
        mid = (stable + failed) / 2
        good, why = ok(mid)
        if good:
            stable = mid
        else:
            failed, fails_with = mid, why
    return Limit(stable, fails_with, evaluations)


def min_frame_timeout_us(setup: BusSetup, rate_hz: float, delay_us: float, *,
                         cycles: int = 12) -> float:
    """The smallest frame timeout at which no command is dropped or late at
    this rate and delay, if the timeout bounds a frame's time in the host's
    TX path until it is complete on the wire (a send that waits for its TX
    confirmation, or for room in a queue that drains at that pace): the
    longest such time of any command, over every phase."""
    return judge_point(setup, rate_hz, delay_us, cycles=cycles).residence_max_ns / _NS


# ---- closed forms -------------------------------------------------------------------

def bus_ceiling_hz(setup: BusSetup) -> float:
    """The rate at which the cycle's frames (every command and reply, at
    their wire length) fill the bus: 100 % load."""
    replies = sum(1 for d in setup.devices if d.replies)
    return 1e9 / (len(setup.devices) * setup.command_ns + replies * setup.reply_ns)


def load_ceiling_hz(setup: BusSetup, percent: float = 70.0) -> float:
    """The rate at which the *nominal* bits (no stuffing) of a cycle's frames
    reach ``percent`` of the bitrate: canplug tune's load criterion."""
    replies = sum(1 for d in setup.devices if d.replies)
    bits = (len(setup.devices) * frame_bits(setup.command_bytes, worst_case=False)
            + replies * frame_bits(setup.reply_bytes, worst_case=False))
    return percent / 100 * setup.bitrate / bits


def fifo_min_delay_us(parse_us: float, fifo: int, position: int) -> float:
    """A burst of frames ``delta`` apart, all entering one FIFO of ``fifo``
    frames (parse-end frees a slot before an arrival at the same instant)
    from empty, nothing else arriving: frame ``j`` (0-based) finds it full
    when ``j - floor(j*delta/p) >= fifo``, so frame ``position`` and all
    before it get in when ``delta >= p * (position - fifo + 1) / position``
    (0 when ``position < fifo``)."""
    if position < fifo:
        return 0.0
    return parse_us * (position - fifo + 1) / position


def burst_min_delay_us(setup: BusSetup) -> float:
    """The smallest delay at which every software-filtering device's own
    command survives the cycle's burst (:func:`fifo_min_delay_us` at its
    position, commands only: valid while the replies come after the burst),
    given that the wire spaces frames at least a command's wire time apart."""
    need = 0.0
    for index, dev in enumerate(setup.devices):
        if dev.accept_all and dev.fifo is not None:
            need = max(need, fifo_min_delay_us(dev.parse_us, dev.fifo, index))
    return need if need > setup.command_ns / _NS else 0.0


def converter_min_delay_us(conv: ConverterLimits, frames_per_cycle: int) -> float:
    """Every poll window (half-open: a frame on a poll waits for the next)
    must hold at most ``buffer`` frames, for every phase: ``buffer`` delays
    must span a poll, ``d >= poll / buffer``, once a cycle has more frames
    than the buffer (valid while the buffer empties between polls and
    ``frames_per_poll`` is unset)."""
    if frames_per_cycle <= conv.buffer or conv.frames_per_poll is not None:
        return 0.0
    return conv.poll_us / conv.buffer


def latency_rate_limit_hz(setup: BusSetup, delay_us: float) -> float:
    """Direct bus, every device's own command only, and no two frames ever
    contending for the wire (commands at least a wire time apart, each reply
    queued while the wire is free): device ``i``'s reply is complete at
    ``i*d + C_cmd + p_i + L_i + C_reply``, and the last must come within the
    period."""
    last = max(i * delay_us * _NS + setup.command_ns + d.parse_us * _NS + d.reply_latency_us * _NS
               + setup.reply_ns for i, d in enumerate(setup.devices) if d.replies)
    return 1e9 / last


def converter_latency_rate_limit_hz(setup: BusSetup) -> float:
    """One device behind a converter: the command leaves at the first poll
    after the send (up to a poll later, worst when sent on a poll), its reply
    is complete ``X = C_cmd + p + L + C_reply`` after that poll and reaches
    the host at the first poll strictly after: the worst round trip is
    ``T * (floor(X / T) + 2)``."""
    conv = setup.converter
    if conv is None or len(setup.devices) != 1:
        raise ValueError("one device behind a converter")
    dev = setup.devices[0]
    poll = round(conv.poll_us * _NS)
    x = setup.command_ns + round(dev.parse_us * _NS) + round(dev.reply_latency_us * _NS) + setup.reply_ns
    return 1e9 / (poll * (x // poll + 2))
