"""One step of ``canplug tune``: the real engine at one rate and delay for a
window, and its verdict (:mod:`canplug.tools.tune` runs the procedure).

A step is :func:`canplug.app.build_app` on the configuration with the step's
rate, delay and frame timeout, started as ``canplug run`` starts it (the
enable frames, then the loop), for a warm-up and a window. Every frame that
owes a reply ends on time, late or missed (``RxStream.answer``); the step
hears each verdict with the time the frame was sent (``RxStream.listener``),
and the loop's cycles as they run, so it judges by the cycle a frame was
sent in:

- **the start-up** (the enable frames and the first commands back to back,
  and the backlog they leave) is not judged: from :data:`WARMUP_CYCLES` on,
  the first cycle whose every frame was answered on time ends it, or, when
  none is, a fifth of the window does (a device late in the steady state is
  late there too). What the start-up missed is shown (``startup_missed``);
- **the host's stalls** are not the devices' (real clock): a frame whose
  reply had less time than the loop's period gives it (its cycle, or the
  next, started late: a stall of the host, or a catch-up after one) is
  judged apart, ``host_missed`` / ``host_late``, with the stale events
  around such cycles (``host_stale``); the cycles themselves are counted
  (``host_stalls``). So a busy host does not make a device look slow, and a
  host that stalls in most cycles is a failure of its own (``host``);
- **the host's pacing** (real clock): the executors measure the real gaps
  between the frames of each plan (:class:`canplug.executor.Pacing`). A host
  that is preempted spaces them wider than asked, and the devices see the
  wider spacing: a step whose plans were nearly all stretched
  (``pacing_plans_slow_ratio`` above :data:`HOST_PACING_FAILS_AT`) held at
  the spacing the host achieved, not at the asked delay (:attr:`Step.paced`);
  it is no criterion of its own, the delay search reads it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from canplug.device_parts import LATE, MISSED
from canplug.executor import Pacing

if TYPE_CHECKING:
    from canplug.app import App

__all__ = ["Criteria", "Step", "Tally", "Window", "judge", "counters", "measure", "WARMUP_CYCLES",
           "WARMUP_SHARE", "HOST_SLACK", "HOST_FAILS_AT", "HOST_PACING_FAILS_AT", "merge_pacing"]

WARMUP_CYCLES = 2
"""Cycles after the enable frames that a step never judges: the first
commands follow the enable frames one delay behind, the enable replies
among them."""
WARMUP_SHARE = 0.2
"""The most of a window the warm-up may take (in cycles) when no cycle is
clean before: the steady state is judged from there."""
HOST_SLACK = 0.1
"""A reply had its full time when the next cycle began no earlier than this
share of the period before it should have (a cycle of the host's late by
more took it away)."""
HOST_FAILS_AT = 0.5
"""When more than this share of a step's cycles are the host's stalls, the
devices cannot be judged: the step fails (``host``)."""
HOST_PACING_FAILS_AT = 0.9
"""When more than this share of a step's plans had a gap stretched past the
asked delay (beyond :func:`canplug.executor.Pacing.tolerance_ns`), the host
did not pace at the delay: what held there held at a wider spacing. Below
it, at least a tenth of the plans reached the devices at the delay asked
throughout, and a device that fails at that spacing would have failed in
each of them, far above the missed criterion (0.1 %): the step vouches for
its delay. (On a 2-core host with a CPU hog a core, a third to three
quarters of 1-2 ms plans had a gap stretched by a preemption of 3-5 ms;
their median gap was the delay asked.)"""
_STALE_AROUND = 3
"""Stale events within this many cycles after a stall are the host's."""


@dataclass(frozen=True)
class Criteria:
    """When a step is stable: every threshold holds."""

    max_missed_ratio: float = 0.001
    """Most commands without a reply, as a share of a device's commands (the
    worst device's): a miss is a command whose reply never came, or a
    command that was never sent (a skipped frame)."""
    max_late_ratio: float = 0.001
    """Most commands whose reply came late (after the next command owing one
    went out: the feedback was a cycle old), as a share of a device's
    commands (the worst device's)."""
    max_stale_events: int = 0
    """Most stale and lost events, all devices together (a device not ``ok``
    when a step ends counts as one)."""
    max_overrun_ratio: float = 0.01
    """Most loop overruns, as a share of cycles."""
    max_load_percent: float | None = None
    """Ceiling of the measured bus load (per bus, nominal bits); ``None``:
    each bus's ``warn_load_percent`` (70 % by default)."""

    def check(self) -> None:
        """Raise :class:`ValueError` naming a threshold out of its range."""
        for name, ratio in (("max_missed_ratio", self.max_missed_ratio),
                            ("max_late_ratio", self.max_late_ratio),
                            ("max_overrun_ratio", self.max_overrun_ratio)):
            if not (math.isfinite(ratio) and 0 <= ratio < 1):
                raise ValueError(f"{name}: expected 0 <= ratio < 1, found {ratio}")
        if self.max_stale_events < 0:
            raise ValueError(f"max_stale_events: expected >= 0, found {self.max_stale_events}")
        load = self.max_load_percent
        if load is not None and not (math.isfinite(load) and 0 < load <= 100):
            raise ValueError(f"max_load_percent: expected 0 < percent <= 100, found {load}")


@dataclass
class Step:
    """One run of the engine at one point, and its verdict."""

    index: int
    phase: str
    """``verify``, ``delay``, ``rate``, ``confirm``, ``timeout`` or ``grid``."""
    rate_hz: float
    delay_us: float
    window_s: float
    frame_timeout_ms: float | None = None
    """The step's ``tx.frame_timeout_ms`` (``None``: the configuration's)."""
    cycles: int = 0
    """The cycles judged (the warm-up's not among them)."""
    warmup_cycles: int = 0
    commands: int = 0
    """Commands owing a reply in the judged cycles, every device together
    (sent or not; those in the host's stalls left out)."""
    missed: int = 0
    late: int = 0
    startup_missed: int = 0
    """Replies missed in the warm-up (the enable frames and the first
    commands, back to back, and the backlog they leave): shown, not judged."""
    startup_late: int = 0
    worst_missed_ratio: float | None = None
    """The worst device's share of commands without a reply (``None``: no
    device owes replies)."""
    worst_device: str | None = None
    worst_late_ratio: float | None = None
    worst_late_device: str | None = None
    stale_events: int = 0
    """Stale and lost events, plus one for each device not ``ok`` when the
    step ends (a device that never became healthy has no event of its own)."""
    unhealthy: list[str] = field(default_factory=list)
    """The devices not ``ok`` when the step ended."""
    overruns: int = 0
    period_max_us: float | None = None
    """The loop's longest period: far above the nominal one, the host stalled."""
    host_stalls: int = 0
    """Judged cycles whose replies had less time than the period gives: the
    host started the next cycle late, or caught up after a late one."""
    host_missed: int = 0
    """Misses of frames sent in the host's stalls: the host's, not judged
    against the device."""
    host_late: int = 0
    host_stale: int = 0
    """Stale events right after the host's stalls, not judged."""
    load_percent: float | None = None
    """The most loaded bus's measured load, % of its bitrate (nominal bits)."""
    load_bus: str | None = None
    sim_rx_dropped: int | None = None
    """Simulated configurations: frames the devices' firmware dropped (a
    cause, not a criterion: the host cannot see it on hardware)."""
    residence_max_us: float | None = None
    """Simulated buses: the longest a command took from its send until it was
    complete on the wire."""
    residence_stalled_max_us: float | None = None
    """The longest residence of a command sent in the host's stalls (real
    clock), left out of :attr:`residence_max_us`."""
    send_wait_max_us: float | None = None
    """The longest a send waited for the host's TX path to take a frame."""
    tx_errors: int = 0
    """Sends the TX path refused for good (a frame timeout ran out)."""
    pacing_gaps: int = 0
    """Gaps measured between consecutive frames of the judged cycles' plans
    (a delay of 0: none; a fake clock: none either, its gaps are exact)."""
    pacing_slow_ratio: float | None = None
    """The share of those gaps longer than asked by more than the tolerance
    (max(50 µs, 10 % of the delay)): the host's wake-ups and sends late."""
    pacing_plans_slow_ratio: float | None = None
    """The share of plans with such a gap: no device saw them at the asked delay."""
    pacing_gap_p50_us: float | None = None
    """The median gap, µs (the spacing the devices mostly saw)."""
    pacing_gap_p90_us: float | None = None
    """The gap 90 % of gaps were at most, µs."""
    failures: list[str] = field(default_factory=list)
    """The criteria that failed, each ``name: measured > threshold``."""
    failed: list[str] = field(default_factory=list)
    """Their names (``missed``, ``late``, ``stale``, ``overruns``, ``host``,
    ``load``, ``budget``, ``tx``)."""
    interrupted: bool = False
    attempt: int = 1
    """Which attempt at this point it is (see ``TuneSettings.retries``)."""
    retried: bool = False
    """It failed and was run again: the point's verdict is the next attempt's."""
    unix_s: float | None = None
    """Wall-clock time of the snapshot that ended the step (as a snapshot's
    ``unix_s``), to join the step with recordings and logs."""

    @property
    def stable(self) -> bool:
        """Whether every criterion held (and the step ran to its end)."""
        return not self.failed and not self.interrupted

    @property
    def paced(self) -> bool:
        """Whether the host paced the step's plans at the asked delay (not
        measured: taken as paced). When not, what the devices did was at the
        wider spacing the host achieved (:attr:`pacing_gap_p50_us`)."""
        ratio = self.pacing_plans_slow_ratio
        return ratio is None or ratio <= HOST_PACING_FAILS_AT

    @property
    def host_only(self) -> bool:
        """Whether only the host's criteria failed (overruns, its stalls):
        what the devices did, judged over the cycles the host met, held."""
        return bool(self.failed) and set(self.failed) <= {"overruns", "host"}

    @property
    def reply_ratio(self) -> float | None:
        """The worst device's share of commands answered in time."""
        if self.worst_missed_ratio is None:
            return None
        return 1.0 - max(self.worst_missed_ratio, self.worst_late_ratio or 0.0)

    @property
    def overrun_ratio(self) -> float:
        """Overruns as a share of cycles."""
        return self.overruns / self.cycles if self.cycles else 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, with the verdict."""
        out = asdict(self)
        out["stable"] = self.stable
        out["reply_ratio"] = self.reply_ratio
        out["overrun_ratio"] = self.overrun_ratio
        out["host_only"] = self.host_only
        out["paced"] = self.paced
        return out


@dataclass
class Tally:
    """One device's owed frames in a step's judged cycles."""

    owed: int = 0
    """Frames that owed a reply, answered or not (sent); unsent ones are added."""
    missed: int = 0
    late: int = 0
    host_missed: int = 0
    host_late: int = 0
    startup_missed: int = 0
    startup_late: int = 0


@dataclass
class Window:
    """What a step's judged cycles held (see :func:`measure`)."""

    cycles: int
    warmup_cycles: int
    overruns: int
    stale_events: int
    host_stalls: int = 0
    host_stale: int = 0
    tallies: dict[str, Tally] = field(default_factory=dict)
    residence_max_ns: int | None = None
    """The longest a host frame took from its send until complete on the
    wire (simulated buses, ``residences`` given), its cycle not a host's stall."""
    residence_stalled_max_ns: int | None = None
    """The same over the frames sent in the host's stalls (``None``: none)."""


def counters(app: App) -> dict[str, Any]:
    """The counters :func:`judge` subtracts, now: the loop's cycles and overruns,
    each device's commands, misses, late replies and freshness events."""
    loop = app.loop
    devices = {}
    for device in app.system.devices:
        events = device.counters()
        devices[device.name] = {"tx": device.tx, "unsent": device.unsent, "missed": device.missed,
                                "late": events.late, "stale_events": events.stale_events,
                                "lost_events": events.lost_events}
    return {"loop": {"cycles": loop.cycles, "overruns": loop.overruns}, "devices": devices}


@dataclass
class _Cycle:
    start_ns: int
    overran: bool
    events: int
    """Stale and lost events of every device, as the cycle ended."""
    unsent: tuple[int, ...]
    """Each device's unsent frames, as the cycle ended."""


class Recorder:
    """What a running step records: each cycle (from the loop's status
    callback, every cycle) and each owed frame's verdict (the reply streams'
    listener)."""

    def __init__(self, app: App) -> None:
        self.app = app
        self.cycles: list[_Cycle] = []
        self.verdicts: list[tuple[int, int, str]] = []
        """(device index, sent_ns, verdict)."""
        self._overruns = 0
        self.devices = list(app.system.devices)
        for index, device in enumerate(self.devices):
            for stream in device.streams:
                if stream.kind == "reply":
                    stream.listener = self._listener(index)

    def _listener(self, index: int) -> Any:
        verdicts = self.verdicts

        def heard(sent_ns: int, verdict: str) -> None:
            verdicts.append((index, sent_ns, verdict))
        return heard

    def cycle(self, loop: Any) -> None:
        """After each cycle (``ControlLoop.run``'s ``on_status``)."""
        start = loop.cycle_start_ns
        if start is None:
            return
        overran = loop.overruns != self._overruns
        self._overruns = loop.overruns
        events = 0
        unsent = []
        for device in self.devices:
            for stream in device.streams:
                c = stream.freshness.counters
                events += c.stale_events + c.lost_events
            unsent.append(device.unsent)
        self.cycles.append(_Cycle(start, overran, events, tuple(unsent)))

    def detach(self) -> None:
        for device in self.devices:
            for stream in device.streams:
                stream.listener = None


def measure(recorder: Recorder, period_ns: int, *, window_cycles: int,
            host_stalls: bool, residences: Sequence[tuple[int, int]] = ()) -> Window:
    """The judged window of a recorded step: the warm-up found (see the
    module docstring), the verdicts of the frames sent in the judged cycles
    tallied per device (a frame still owed at the end is not judged), the
    host's stalls (``host_stalls``: the real clock) set apart. The simulated
    wire's ``(sent_ns, residence_ns)`` of each host frame, if given, give the
    longest residence outside the host's stalls and inside them apart (a
    stall's catch-up sends a cycle's commands into the last one's replies:
    that wait is the host's)."""
    cycles = recorder.cycles
    starts = [c.start_ns for c in cycles]
    n = len(cycles)
    names = [d.name for d in recorder.devices]
    owing = [any(s.kind == "reply" for s in d.streams) for d in recorder.devices]

    def cycle_of(sent_ns: int) -> int:
        return bisect.bisect_right(starts, sent_ns) - 1

    # the warm-up: from WARMUP_CYCLES on, the first cycle whose every verdict is on time
    by_cycle: dict[int, list[str]] = {}
    for _, sent, verdict in recorder.verdicts:
        by_cycle.setdefault(cycle_of(sent), []).append(verdict)
    cap = max(WARMUP_CYCLES, min(n - 1, round(WARMUP_SHARE * window_cycles)))
    first = cap
    for k in range(WARMUP_CYCLES, cap):
        verdicts = by_cycle.get(k)
        if verdicts and all(v not in (LATE, MISSED) for v in verdicts):
            first = k
            break
    first = min(first, max(n - 1, 0))
    # a reply's time: from its frame's send to the next cycle's read; the host
    # took some away when that came early against the period (a catch-up), or
    # the frame went out late in its own cycle
    stalled: set[int] = set()
    if host_stalls and n > 2:
        offsets = sorted(sent - starts[k] for _, sent, _ in recorder.verdicts
                         if 0 <= (k := cycle_of(sent)) < n)
        offset = offsets[len(offsets) // 2] if offsets else 0
        slack = HOST_SLACK * period_ns
        for k in range(max(first, 1), n - 1):
            if starts[k + 1] - starts[k] < period_ns - slack or starts[k] - starts[k - 1] > period_ns + slack:
                stalled.add(k)
        for _, sent, _ in recorder.verdicts:
            k = cycle_of(sent)
            if first <= k < n - 1 and starts[k + 1] - sent < period_ns - offset - slack:
                stalled.add(k)
    tallies = {name: Tally() for name, owes in zip(names, owing) if owes}
    for index, sent, verdict in recorder.verdicts:
        tally = tallies.get(names[index])
        k = cycle_of(sent)
        if tally is None or k >= n:
            continue
        if k < first:
            tally.startup_missed += verdict == MISSED
            tally.startup_late += verdict == LATE
            continue
        if k in stalled:
            tally.host_missed += verdict == MISSED
            tally.host_late += verdict == LATE
            continue
        tally.owed += 1
        tally.missed += verdict == MISSED
        tally.late += verdict == LATE
    if n:
        for index, name in enumerate(names):
            tally = tallies.get(name)
            if tally is not None:  # a frame that never went out owes nothing, but was a miss
                unsent = cycles[-1].unsent[index] - cycles[first].unsent[index] if first < n else 0
                tally.owed += unsent
                tally.missed += unsent
    judged = range(first + 1, n)
    events = sum(cycles[k].events - cycles[k - 1].events for k in judged)
    host_stale = sum(cycles[k].events - cycles[k - 1].events for k in judged
                     if any(k - j in stalled for j in range(_STALE_AROUND + 1)))
    inside = [r for sent, r in residences if cycle_of(sent) in stalled]
    outside = [r for sent, r in residences if cycle_of(sent) not in stalled]
    return Window(cycles=max(0, n - first), warmup_cycles=first,
                  overruns=sum(1 for k in range(first, n) if cycles[k].overran),
                  stale_events=events - host_stale, host_stalls=len(stalled), host_stale=host_stale,
                  tallies=tallies, residence_max_ns=max(outside, default=None),
                  residence_stalled_max_ns=max(inside, default=None))


def merge_pacing(measured: Sequence[Pacing]) -> Pacing:
    """Several buses' :class:`Pacing` as one (a step's)."""
    out = Pacing()
    for pacing in measured:
        out.gaps += pacing.gaps
        out.stretched += pacing.stretched
        out.plans += pacing.plans
        out.plans_stretched += pacing.plans_stretched
        out.delay_ns = max(out.delay_ns, pacing.delay_ns)
        out.gaps_ns.extend(pacing.gaps_ns)
    return out


def judge(step: Step, snapshot: Mapping[str, Any], criteria: Criteria,
          load_ceilings: Mapping[str, float], sim_stats: Mapping[str, Any] | None = None, *,
          baseline: Mapping[str, Any] | None = None, window: Window | None = None,
          pacing: Pacing | None = None) -> None:
    """Fill ``step`` in from an engine's snapshot (:meth:`canplug.app.App.snapshot`,
    at the end of the step's window) and judge it by ``criteria``, each bus's
    load against its entry in ``load_ceilings`` (100 % if absent).

    ``window`` (:func:`measure`): the judged cycles' counts, per owed frame,
    the warm-up and the host's stalls left out. Without it, the counters of
    ``baseline`` (:func:`counters`, at the start-up's end) are taken off the
    snapshot's (what they missed is :attr:`Step.startup_missed`). The
    simulator's counters (``sim_stats``), if given, add the firmware's drops
    and the TX path's residence; the executors' ``pacing`` (:func:`merge_pacing`),
    if given, the gaps the host achieved (:attr:`Step.paced`: no criterion)."""
    if pacing is not None and pacing.gaps:
        step.pacing_gaps = pacing.gaps
        step.pacing_slow_ratio = pacing.stretched / pacing.gaps
        step.pacing_plans_slow_ratio = pacing.stretched_plan_ratio
        for share, name in ((0.5, "pacing_gap_p50_us"), (0.9, "pacing_gap_p90_us")):
            gap = pacing.gap_percentile_ns(share)
            setattr(step, name, None if gap is None else round(gap / 1e3, 1))
    base = baseline if baseline is not None else {}
    base_loop: Mapping[str, Any] = base.get("loop", {})
    base_devices: Mapping[str, Any] = base.get("devices", {})

    def was(name: str, key: str) -> int:
        return int(base_devices.get(name, {}).get(key, 0))

    loop = snapshot["loop"]
    unix = snapshot.get("unix_s")
    step.unix_s = float(unix) if isinstance(unix, (int, float)) else None
    step.period_max_us = loop.get("period_max_us")
    if window is not None:
        step.cycles, step.warmup_cycles = window.cycles, window.warmup_cycles
        step.overruns, step.stale_events = window.overruns, window.stale_events
        step.host_stalls, step.host_stale = window.host_stalls, window.host_stale
    else:
        step.cycles = int(loop["cycles"]) - int(base_loop.get("cycles", 0))
        step.overruns = int(loop["overruns"]) - int(base_loop.get("overruns", 0))
    for name, device in snapshot["devices"].items():
        if window is None:
            step.stale_events += (int(device["stale_events"]) + int(device["lost_events"])
                                  - was(name, "stale_events") - was(name, "lost_events"))
        if device["health"] != "ok":
            step.stale_events += 1
            step.unhealthy.append(name)
        if not any(s["kind"] == "reply" for s in device["streams"].values()):
            continue
        if window is not None:
            tally = window.tallies.get(name, Tally())
            owed, missed, late = tally.owed, tally.missed, tally.late
            step.startup_missed += tally.startup_missed
            step.startup_late += tally.startup_late
            step.host_missed += tally.host_missed
            step.host_late += tally.host_late
        else:
            step.startup_missed += was(name, "missed") + was(name, "unsent")
            step.startup_late += was(name, "late")
            owed = int(device["tx"]) + int(device["unsent"]) - was(name, "tx") - was(name, "unsent")
            missed = (int(device["missed"]) + int(device["unsent"])
                      - was(name, "missed") - was(name, "unsent"))
            late = int(device.get("late", 0)) - was(name, "late")
        step.commands += owed
        step.missed += missed
        step.late += late
        ratio = missed / owed if owed else 1.0  # owing replies, commanded never: a failure
        late_ratio = late / owed if owed else 0.0
        if step.worst_missed_ratio is None or ratio > step.worst_missed_ratio:
            step.worst_missed_ratio, step.worst_device = ratio, name
        if step.worst_late_ratio is None or late_ratio > step.worst_late_ratio:
            step.worst_late_ratio, step.worst_late_device = late_ratio, name
    for name, bus in snapshot["buses"].items():
        load = bus.get("load_percent_measured")
        step.tx_errors += int(bus.get("tx_errors", 0) or 0)
        wait = bus.get("tx_wait_max_ns")
        if wait is not None and (step.send_wait_max_us is None or wait / 1e3 > step.send_wait_max_us):
            step.send_wait_max_us = wait / 1e3
        if load is None:
            continue
        ceiling = load_ceilings.get(name, 100.0)
        if step.load_percent is None or load > step.load_percent:
            step.load_percent, step.load_bus = float(load), name
        if load > ceiling:
            if "load" not in step.failed:
                step.failed.append("load")
            step.failures.append(f"load {load:.1f} % > {ceiling:g} % (bus {name})")
    if sim_stats is not None:
        step.sim_rx_dropped = sum(int(c["rx_dropped"]) for bus in sim_stats.values()
                                  for c in bus.get("devices", {}).values())
        longest = 0
        for stats in sim_stats.values():
            longest = max(longest, int(stats.get("bus", {}).get("host_residence_max_ns", 0)))
        if longest:
            step.residence_max_us = longest / 1e3
        if window is not None and window.residence_max_ns is not None:
            # the host's stalls' frames apart: a catch-up's wait is not the TX path's
            step.residence_max_us = window.residence_max_ns / 1e3
            if window.residence_stalled_max_ns is not None:
                step.residence_stalled_max_us = window.residence_stalled_max_ns / 1e3
    worst = step.worst_missed_ratio
    if worst is not None and worst > criteria.max_missed_ratio:
        step.failed.insert(0, "missed")
        step.failures.insert(0, f"missed {100 * worst:.2f} % > {100 * criteria.max_missed_ratio:g} % "
                                f"({step.worst_device})")
    worst_late = step.worst_late_ratio
    if worst_late is not None and worst_late > criteria.max_late_ratio:
        at = 1 if "missed" in step.failed else 0
        step.failed.insert(at, "late")
        step.failures.insert(at, f"late {100 * worst_late:.2f} % > {100 * criteria.max_late_ratio:g} % "
                                 f"({step.worst_late_device}: replies after the next command)")
    if step.stale_events > criteria.max_stale_events:
        step.failed.append("stale")
        step.failures.append(f"stale {step.stale_events} > {criteria.max_stale_events}"
                             + (f" ({', '.join(step.unhealthy)} not ok at the end)"
                                if step.unhealthy else ""))
    if step.overrun_ratio > criteria.max_overrun_ratio:
        step.failed.append("overruns")
        step.failures.append(f"overruns {100 * step.overrun_ratio:.2f} % > "
                             f"{100 * criteria.max_overrun_ratio:g} % (the host's loop: longest "
                             f"period {_ms(step.period_max_us)} against {1e3 / step.rate_hz:.1f} ms)")
    if step.cycles and step.host_stalls > HOST_FAILS_AT * step.cycles:
        step.failed.append("host")
        step.failures.append(f"host: {step.host_stalls} of {step.cycles} cycles stalled, too few "
                             "left to judge the devices by")
    if step.cycles == 0:
        step.failed.append("overruns")
        step.failures.append("no cycle ran")


def _ms(us: float | None) -> str:
    return "-" if us is None else f"{us / 1e3:.1f} ms"


def steady(steps: Sequence[Step]) -> list[Step]:
    """The steps whose verdict counts (not retried)."""
    return [s for s in steps if not s.retried]
