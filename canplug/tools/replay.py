"""Replay: a recorded log through the engine's own receive path, offline, on
the log's own timestamps (``canplug replay LOG CONFIG``).

The configuration's system is built as ``canplug run`` builds it, with a
:class:`~canplug.clock.FakeClock` and a bus factory that gives each
configured bus a :class:`LogBus`: a python-can bus (``can.BusABC``) whose
``_recv_internal`` yields the log's frames received on that bus once their
time has come on the fake clock. Then, step by step at the loop's rate
(``loop.rate_hz``, or ``rate_hz``), the clock is set to the step's time and
``CanSystem.read()`` runs as the control loop would: the same observers,
codecs, plugin conversions, freshness, health and counters as the live
run. Nothing is ever sent: the system is configured, never activated (no
enable frame, no ``write()``, no query, no watchdog); the bus refuses
``send``.

Time: a frame of log time ``t`` is due at ``start + (t - t0)`` on the fake
clock (``t0``: the log's first frame), to the microsecond. A frame keeps
its stamp in the log (out-of-order frames and duplicates are judged on it,
as they were live); where a reply arrived is its stamp placed on the fake
clock by the same move (``Device.stamp_offset_ns``), to the ns, so replies
are matched to the frames that owe them as live. The steps follow
the live loop's own cycles where the log shows them: a live cycle reads, then
sends each of its commands once, so a step falls on the time of a cycle's
first command frame (the live ``read()`` ran just before it), and the next
step where a command frame repeats one of this cycle's (within one and a
half periods; a loop that caught up after an overrun ran two cycles back to
back, and so does the replay); a stretch without commands goes on at the
nominal period. So a step drains what the
live cycle drained, the frames received up to it, even when the live loop's
period jittered; a log without command frames is stepped at the nominal
period from its first frame.

Missed and late replies: the live engine matches each reply to the frame
that owes it (``RxStream.answer``: by the drain time against each owed
frame's send time and the stream's round trip) and counts an owed frame
as answered on time, late (after the next frame owing a reply went out) or
missed (``max_missed`` and ``max_late`` make a device stale before its
``stale_timeout``). A replay sends nothing, so it takes the frames from the
log: after each step's ``read()``, every command and action frame the log
says was sent in that step's cycle owes its reply from the step's time (the
actions logged just before a cycle's first command are that cycle's: they
went out in its write), as the live ``write()`` owes them from its own
(activation, deactivation and the watchdog's frames owe theirs too, live
and replayed). The replay drains
at the live cycles' times, so it matches as the live run did, within what
the log holds: a frame the log lost, or a live drain the replay's steps do
not reproduce (a cycle without commands), moves the verdicts.

Steps during which every device is lost and no frame comes for more than a
second are skipped (nothing can change in them), so a long quiet stretch
in a log costs nothing.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from canplug.clock import FakeClock
from canplug.config import load_system
from canplug.config_model import BusSpec, LoopSpec, SystemSpec
from canplug.tools.wire_map import Decoded, LogFrame, WireMap, read_log
from canplug.device import Device
from canplug.device_parts import RxStream, owe_replies
from canplug.device_type import DeviceType
from canplug.errors import ConfigError
from canplug.freshness import Health
from canplug.loop import period_ns
from canplug.system import CanSystem

__all__ = ["LogBus", "Transition", "Step", "Replay", "device_counters"]

_START_NS = 1_000_000_000
_Held = tuple[int, LogFrame, Decoded | None]
"""A frame pulled from the log: its due time, the frame, and what it is if sent."""
_ANCHOR_LOOKAHEAD_S = 1.0
_SKIP_AFTER_NS = 1_000_000_000


class LogBus(can.BusABC):
    """A python-can bus that yields the frames :meth:`feed` gave it once
    their due time (ns on ``clock``) has come; it never sends."""

    def __init__(self, channel: str, clock: FakeClock) -> None:
        super().__init__(channel=channel)
        self.channel_info = f"replay of bus {channel}"
        self._clock = clock
        self._frames: deque[tuple[int, can.Message]] = deque()

    def feed(self, due_ns: int, msg: can.Message) -> None:
        """Queue ``msg``, received at ``due_ns`` in the log."""
        self._frames.append((due_ns, msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        frames = self._frames
        if frames and frames[0][0] <= self._clock.now_ns():
            return frames.popleft()[1], False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Refused: a replay sends nothing."""
        raise can.CanOperationError("a replayed bus sends nothing")


@dataclass(frozen=True)
class Transition:
    """A device's health changed at ``t_s`` (seconds since the log's first frame)."""

    t_s: float
    device: str
    before: Health
    after: Health


@dataclass
class Step:
    """One ``read()`` of the replay: its time (``t_s`` since the log's first
    frame, ``t_ns`` on the replay's clock), the health transitions it
    judged, the frames it drained (``received``), and the log's sent frames
    it accounted, decoded (``sent``)."""

    t_s: float
    t_ns: int
    transitions: list[Transition] = field(default_factory=list)
    received: int = 0
    sent: list[tuple[LogFrame, Decoded]] = field(default_factory=list)


def device_counters(device: Device) -> dict[str, int]:
    """A device's receive-side counters, as the snapshot names them."""
    counters = device.counters()
    return {"rx": device.rx, "missed": counters.missed, "late": counters.late,
            "stale_events": counters.stale_events,
            "lost_events": counters.lost_events, "recoveries": counters.recoveries,
            "malformed": device.malformed, "duplicates": device.duplicates,
            "out_of_order": device.out_of_order, "unmatched": device.unmatched,
            "feedback_errors": device.feedback_errors, "faults": device.faults}


def _replay_spec(spec: SystemSpec, rate_hz: float | None) -> SystemSpec:
    """``spec`` for a replay: receive by polling (no thread racing the fake
    clock), no fault injection (the log holds what the faults did)."""
    def clean(bus: BusSpec) -> BusSpec:
        return bus.model_copy(update={"inject": None})

    update: dict[str, Any] = {
        "bus": None if spec.bus is None else clean(spec.bus),
        "buses": [clean(b) for b in spec.buses],
        "rx": spec.rx.model_copy(update={"mode": "poll"}),
    }
    if rate_hz is not None:
        update["loop"] = LoopSpec(rate_hz=rate_hz)
    return spec.model_copy(update=update)


def _command(decoded: Decoded | None) -> bool:
    """Whether a sent frame is one of a device's commands."""
    return decoded is not None and decoded.status == "ok" and decoded.role is not None \
        and decoded.role.kind == "command"


class Replay:
    """A log replayed through a configuration's receive path.

    ``Replay(log, config, device_types)`` checks the configuration (as
    ``canplug check`` does: errors are :class:`ConfigError` located in the
    file); :meth:`steps` runs the replay, yielding one :class:`Step` per
    ``read()``; between steps, :attr:`system` holds the devices' state as of
    that step (``system.devices``, ``system.get_state(...)``). Close it (or
    use it as a context manager) to shut the system down.
    """

    def __init__(self, log: str | Path, config: str | Path,
                 device_types: Mapping[str, DeviceType], *, rate_hz: float | None = None) -> None:
        self.log = Path(log)
        loaded = load_system(config, device_types, rate_hz=rate_hz)
        self.spec = _replay_spec(loaded.spec, rate_hz)
        types = {d.device_type.name: d.device_type for d in loaded.system.devices}
        self.clock = FakeClock(_START_NS)
        self.buses: dict[str, LogBus] = {}
        self.system = CanSystem(self.spec, types, clock=self.clock, bus_factory=self._open,
                                watchdog_thread=False)
        self.wire = WireMap(self.system.devices)
        self.rate_hz = self.spec.loop.rate_hz
        self.period_ns = period_ns(self.rate_hz)
        self.frames = 0
        self.received = 0
        self.sent = 0
        self.sent_by_device: dict[str, int] = {d.name: 0 for d in self.system.devices}
        self.first_s: float | None = None
        self.last_s: float | None = None
        self._closed = False

    def _open(self, spec: BusSpec) -> can.BusABC:
        bus = LogBus(spec.name, self.clock)
        self.buses[spec.name] = bus
        return bus

    def _timed(self) -> Iterator[tuple[int, LogFrame]]:
        """The log's frames with their due time on the replay's clock."""
        t0: float | None = None
        for frame in read_log(self.log, self.spec.bus_specs, self.wire):
            if not math.isfinite(frame.time_s):
                raise ConfigError(f"{self.log}: frame {self.frames + 1}: expected a finite "
                                  f"timestamp, found {frame.time_s}")
            if t0 is None:
                t0 = self.first_s = frame.time_s
                # the frames keep the log's stamps (duplicates judged on them, as
                # live); their arrival is placed on the replay's clock as the
                # frames are, so replies match commands as they did live
                offset = _START_NS - round(t0 * 1e9)
                for device in self.system.devices:
                    device.stamp_offset_ns = offset
            self.frames += 1
            self.last_s = frame.time_s if self.last_s is None else max(self.last_s, frame.time_s)
            # to the µs: what the text formats keep, and a float epoch time's
            # error (~0.2 µs), or BLF's truncation to the ns, must not move a
            # frame across a step
            yield _START_NS + round((frame.time_s - t0) * 1e6) * 1000, frame

    def steps(self) -> Iterator[Step]:
        """Run the replay: one :class:`Step` per ``read()``, from the log's
        first frame to its last."""
        if self.system.lifecycle.value != "unconfigured":
            raise RuntimeError("Replay.steps: a replay runs once")
        self.system.configure()
        source = self._timed()
        held: list[_Held] = []
        # the phase of the live loop: its first command frame (within the first second)
        anchor: int | None = None
        for due, frame in source:
            entry = self._pulled(due, frame)
            held.append(entry)
            if _command(entry[2]):
                anchor = due
                break
            if due - held[0][0] > _ANCHOR_LOOKAHEAD_S * 1e9:
                break
        if not held:
            raise ConfigError(f"{self.log}: expected CAN frames, found none")
        period = self.period_ns
        if anchor is None:
            anchor = held[0][0]
        t = anchor - max(0, (anchor - _START_NS) // period) * period
        pending: tuple[int, LogFrame] | None = None
        exhausted = False
        health = {d.name: d.health_state for d in self.system.devices}
        while True:
            horizon = t + period + period // 2
            # the frames up to the horizon: what this step drains, and where the next begins
            while not exhausted:
                if pending is None:
                    pending = next(source, None)
                    if pending is None:
                        exhausted = True
                        break
                if pending[0] >= horizon:
                    break
                due, frame = pending
                held.append(self._pulled(due, frame))
                pending = None
            step = Step((t - _START_NS) / 1e9, t)
            kept: list[_Held] = []
            before_read: list[_Held] = []  # sent frames logged before a frame this read drains
            for entry in held:
                due, frame, _ = entry
                if not frame.sent and due <= t:
                    self.buses[frame.bus].feed(due, frame.msg)
                    self.received += 1
                    step.received += 1
                    before_read += [e for e in kept if e[1].sent and e[2] is not None]
                    kept = [e for e in kept if not (e[1].sent and e[2] is not None)]
                else:
                    kept.append(entry)
            # frames the log has before a frame this read drains (the activation's,
            # before the first read) went out before the read: their replies are
            # owed before it, as live (from their own time)
            if before_read:
                self._account([(f, d) for _, f, d in before_read if d is not None], step,
                              min(due for due, _, _ in before_read))
            self.clock.set_ns(max(t, self.clock.now_ns()))
            self.system.read()
            for device in self.system.devices:
                now = device.health_state
                if now is not health[device.name]:
                    step.transitions.append(Transition(step.t_s, device.name, health[device.name], now))
                    health[device.name] = now
            # the next step: where the next cycle's commands begin (the first
            # command frame that repeats one of this step's), else a period on
            following, sent_now = self._cycle(kept, t, t + period, horizon)
            chosen = {id(frame) for frame, _ in sent_now}
            held = [entry for entry in kept if id(entry[1]) not in chosen]
            self._account(sent_now, step, t)
            yield step
            if exhausted and not held:
                return
            t = following
            dues = [due for due, _, _ in held] + ([] if pending is None else [pending[0]])
            if dues and min(dues) - t > _SKIP_AFTER_NS and all(h is Health.LOST for h in health.values()):
                t += (min(dues) - t) // period * period  # nothing can change until then

    def _pulled(self, due: int, frame: LogFrame) -> _Held:
        return due, frame, self.wire.decode(frame.bus, frame.msg, True) if frame.sent else None

    def _cycle(self, kept: list[_Held], t: int, nominal: int, horizon: int
               ) -> tuple[int, list[tuple[LogFrame, Decoded]]]:
        """When the step after the one at ``t`` is, and the sent frames of
        this step's cycle (those before it): a live cycle sends each command
        once, so the first command frame that repeats one of this cycle's
        begins the next cycle (at any spacing: a loop catching up after an
        overrun runs cycles back to back); with none before ``horizon``, the
        next step is ``nominal``. A cycle's actions go out before its
        commands (``frames_for_cycle``'s, an ``act()`` between the read and
        the write): the sent frames after this cycle's last command that are
        nearer the next cycle's first command than that one begin the next
        cycle, and owe their replies from its time."""
        seen: set[tuple[str, str]] = set()
        ordered = sorted(kept, key=lambda e: e[0])  # stable: frames of one time in file order
        last = t  # this cycle's newest command frame (before any: the step's time)
        for index, (due, _, decoded) in enumerate(ordered):
            if due >= horizon:
                break
            if decoded is None or not _command(decoded) or decoded.role is None:
                continue
            ident = (decoded.role.device.name, decoded.role.name)
            # a step that is not at a cycle's commands (a nominal one) ends at the next
            # command: the live read() of that cycle came just before it
            if due >= t and (ident in seen or (not seen and due > t)):
                start = index
                while start > 0:
                    before, _, what = ordered[start - 1]
                    if before < t or _command(what) or due - before > before - last:
                        break
                    start -= 1  # an action of the next cycle (or a frame received: not sent)
                return due, [(f, d) for _, f, d in ordered[:start] if d is not None]
            seen.add(ident)
            last = max(last, due)
        return nominal, [(f, d) for due, f, d in ordered if d is not None and due < nominal]

    def _account(self, frames: list[tuple[LogFrame, Decoded]], step: Step, sent_ns: int) -> None:
        """The log's sent ``frames`` of this step: counted, and the replies
        they owe owed from ``sent_ns`` (the replay's clock)."""
        owed: dict[RxStream, int] = {}
        for frame, decoded in frames:
            step.sent.append((frame, decoded))
            self.sent += 1
            role = decoded.role
            if role is None:
                continue
            self.sent_by_device[role.device.name] += 1
            if decoded.status != "ok":
                continue
            reply = (role.command.reply if role.command is not None else
                     role.action.reply if role.action is not None else None)
            if reply is not None:
                owed[reply] = owed.get(reply, 0) + 1
        # as the live write() does for the frames it sends: owed from the cycle's time
        owe_replies(owed, sent_ns)

    def close(self) -> None:
        """Shut the system down (the log buses close). Safe to call twice."""
        if not self._closed:
            self._closed = True
            self.system.shutdown()

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
