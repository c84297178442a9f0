"""Timing a configuration can never hold, or holds only in part.

Every relation between a timeout and the loop period, with the period ``P``
of the loop (``loop.rate_hz``, or ``--rate``):

- **a stream's stale timeout against the gap between its frames.** ``G`` is
  the longest a stream waits for its next frame as configured: a reply, the
  period of the command it answers (``P`` times the command's divider); a
  broadcast, its period; a periodic query, its period or ``P`` when longer
  (queries are asked once a cycle at most). Freshness is judged at each
  ``read()``; between two frames the reads see the stream ``P``, ``2P``, ...
  up to at least ``G - P`` old. A stale timeout below ``G - P`` makes every
  gap stale, and the run of good frames a stream needs to be ``ok`` again
  (``recover_after``) starts over at each: the device is never ``ok``
  (refused). A stale timeout below ``G`` is only warned: ``poll`` judges a
  frame right after the drain that took it, so the device stays ``ok``, but
  the state the controller reads is up to ``G`` old (and with ``rx.mode:
  thread``, which stamps a frame when it arrives, the stream is stale at the
  reads before each frame unless its frames come late in the gap). A lost
  timeout is never below the stale one (the schema says so, and a stream's
  own lost timeout is at least its stale one), so it holds when that does.
- **the command watchdog against the period**: ``tx.command_timeout_ms`` at or
  below ``P`` fires between every two writes (refused); below ``2 P`` one late
  cycle fires it (warned).
- **the inter-frame delay against the period**: the most frames one cycle
  sends on a bus, ``N``, spaced ``tx.inter_frame_delay_us`` apart, take
  ``(N - 1) x delay`` before the last can start; at or past ``P`` the plan
  can never fit in its cycle (refused), past half of it the replies to the
  last frames have less than half a period to come back (warned).
- **the frame timeout against the period**: a ``tx.frame_timeout_ms`` past
  ``P`` lets one send wait longer than a cycle for room (each send is held to
  its cycle's deadline: warned).
- **the receive budget against the period**: an ``rx.time_budget_us`` past
  ``P`` lets one ``read()`` take longer than a cycle (warned).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from canplug.device import Device
from canplug.device_parts import RxStream
from canplug.system import CanSystem

__all__ = ["TimingFinding", "timing_findings", "stream_gap_ns", "frames_per_cycle"]


@dataclass(frozen=True)
class TimingFinding:
    """One timing problem: its key path, its one line, whether it is refused."""

    key_path: str
    message: str
    refused: bool


def _ms(ns: float) -> str:
    return f"{ns / 1e6:,.6g} ms" if ns < 1e12 else f"{ns / 1e9:,.0f} s"


def _us(ns: float) -> str:
    us = ns / 1e3
    return f"{us:,.0f} µs" if us >= 1000 else f"{us:.4g} µs"


def stream_gap_ns(system: CanSystem, device: Device, stream: RxStream, period_ns: int,
                  rate_hz: float) -> int | None:
    """The longest a stream waits for its next frame as configured (see the
    module docstring), or ``None`` when it has no schedule (a reply only an
    action asks for, a query asked once, a broadcast of no known period)."""
    if stream.kind == "reply":
        dividers = [system.scheduler.divider(device, command) for command in device.command_messages
                    if command.reply is stream]
        if not dividers:
            return None
        # dividers count cycles: with --rate the same cycles take the new period
        return min(dividers) * period_ns
    if stream.kind == "broadcast":
        return stream.period_ns
    query = next((q for q in device.queries if q.stream is stream), None)
    if query is None or query.spec.rate_hz is None:
        return None
    return max(round(1e9 / query.spec.rate_hz), period_ns)


def frames_per_cycle(system: CanSystem) -> dict[str, int]:
    """Per bus, the most command frames one cycle sends: over the dividers'
    phases as the scheduler staggers them (each divider's commands spread
    over its cycles), within the bus's ``max_frames_per_cycle``."""
    per_bus: dict[str, dict[int, dict[int, int]]] = {}  # bus -> divider -> phase -> commands
    seen: dict[int, int] = {}
    for device in system.devices:
        for command in device.command_messages:
            divider = system.scheduler.divider(device, command)
            # the k-th command of a divider (over every bus) goes on cycles k % divider,
            # as TxScheduler staggers them
            phase = seen.get(divider, 0)
            seen[divider] = phase + 1
            counts = per_bus.setdefault(device.bus, {}).setdefault(divider, {})
            counts[phase % divider] = counts.get(phase % divider, 0) + 1
    out: dict[str, int] = {}
    budgets = {b.name: b.max_frames_per_cycle for b in system.spec.bus_specs}
    for bus, by_divider in per_bus.items():
        most = sum(max(counts.values()) for counts in by_divider.values())  # phases may align
        budget = budgets.get(bus)
        out[bus] = most if budget is None else min(most, budget)
    return out


def timing_findings(system: CanSystem, *, rate_hz: float | None = None) -> list[TimingFinding]:
    """Every timing finding of ``system`` with its loop at ``rate_hz`` (or
    its configured rate)."""
    spec = system.spec
    rate = rate_hz if rate_hz is not None else spec.loop.rate_hz
    period = round(1e9 / rate)
    loop_text = f"the {_ms(period)} loop period ({rate:g} Hz{' from --rate' if rate_hz else ''})"
    out: list[TimingFinding] = []
    out.extend(_stream_findings(system, period, rate, loop_text))
    tx = spec.tx
    if tx.command_timeout_ms is not None:
        watchdog = tx.command_timeout_ms * 1e6
        if watchdog <= period:
            out.append(TimingFinding("tx.command_timeout_ms", (
                f"the command watchdog's {_ms(watchdog)} is not longer than {loop_text}: it fires "
                f"between every two writes (zero commands and on_watchdog actions each cycle); "
                f"expected at least two periods ({_ms(2 * period)}), or a faster loop"), True))
        elif watchdog < 2 * period:
            out.append(TimingFinding("tx.command_timeout_ms", (
                f"the command watchdog's {_ms(watchdog)} is less than two periods of {loop_text}: "
                f"one cycle late by {_ms(watchdog - period)} fires it; two periods or more "
                f"({_ms(2 * period)}) ride out a late cycle"), False))
    delay = tx.inter_frame_delay_us * 1e3
    if delay > 0:
        for bus, count in sorted(frames_per_cycle(system).items()):
            span = (count - 1) * delay
            if count < 2 or span <= period / 2:
                continue
            where = ("buses", [b.name for b in spec.buses].index(bus)) if spec.buses else None
            fits = int((period - 1) // delay) + 1  # the most N with (N - 1) x delay < period
            if span >= period:
                out.append(TimingFinding("tx.inter_frame_delay_us", (
                    f"bus {bus}: {count} frames a cycle, {_us(delay)} apart, need "
                    f"{_us(span)} before the last can start, more than {loop_text}: the plan can "
                    f"never fit its cycle (its last frames skipped every cycle); expected a delay "
                    f"below {_us(period / (count - 1))}, or a loop below {1e9 / span:,.4g} Hz, "
                    f"or at most {fits} frames a cycle "
                    f"({'buses[i]' if where else 'bus'}.max_frames_per_cycle), or the devices "
                    f"split over more buses"), True))
            else:
                out.append(TimingFinding("tx.inter_frame_delay_us", (
                    f"bus {bus}: {count} frames a cycle, {_us(delay)} apart, take {_us(span)} of "
                    f"{loop_text} before the last starts: its reply has less than half a period "
                    f"({_us(period - span)}) to come back before the next cycle's command"), False))
    if tx.frame_timeout_ms * 1e6 > period:
        out.append(TimingFinding("tx.frame_timeout_ms", (
            f"a send may wait {_ms(tx.frame_timeout_ms * 1e6)} for room in the TX path, longer "
            f"than {loop_text}: a full TX path holds the cycle until its deadline (no send waits "
            f"past it); a frame timeout of at most the period keeps the loop's timing"), False))
    budget = spec.rx.time_budget_us
    if budget is not None and budget * 1e3 > period:
        out.append(TimingFinding("rx.time_budget_us", (
            f"one read() may drain for {_us(budget * 1e3)}, longer than {loop_text}: a backlog "
            f"then takes a whole cycle and more; a budget below the period leaves it time to "
            f"control"), False))
    return out


@dataclass
class _Group:
    """Devices of one type whose stream has the same timing problem."""

    index: int
    devices: list[str]
    stream: str
    kind: str
    gap: int
    stale: int
    refused: bool


def _stream_findings(system: CanSystem, period: int, rate: float,
                     loop_text: str) -> Iterable[TimingFinding]:
    """R1 (refused) and its warning, once per device type and stream (10,000
    devices alike make one line, naming how many)."""
    groups: dict[tuple[str, str, int, int, bool], _Group] = {}
    thread = system.spec.rx.mode == "thread"
    for index, device in enumerate(system.devices):
        for stream in device.streams:
            if not stream.counts_for_health:
                continue
            gap = stream_gap_ns(system, device, stream, period, rate)
            if gap is None:
                continue
            stale = stream.freshness.stale_timeout_ns
            refused = gap - period > stale
            if not refused and stale >= gap:
                continue
            key = (device.device_type.name, stream.name, gap, stale, refused)
            group = groups.get(key)
            if group is None:
                groups[key] = _Group(index, [device.name], stream.name, stream.kind, gap, stale,
                                     refused)
            else:
                group.devices.append(device.name)
    for group in groups.values():
        names = group.devices
        who = (f"device {names[0]!r}" if len(names) == 1
               else f"devices {names[0]!r}, {names[1]!r}{', ...' if len(names) > 2 else ''} "
                    f"({len(names):,})")
        what = (f"{who}: stream {group.stream!r} ({group.kind}) waits up to {_ms(group.gap)} "
                f"between two frames ({_gap_reason(group.kind, group.gap, period)}), its stale "
                f"timeout is {_ms(group.stale)}")
        path = f"devices[{group.index}].policy.stale_timeout_ms"
        if group.refused:
            yield TimingFinding(path, (
                f"{what}: the reads between two frames find it older than that ({_ms(group.gap - period)} "
                f"at the last), so it is stale at every gap and never ok; expected a stale timeout "
                f"of at least {_ms(group.gap - period)} (policy.stale_timeout_ms), or "
                f"{'a higher command_rate_hz' if group.kind == 'reply' else 'frames more often'}"),
                True)
        else:
            how = ("rx.mode thread stamps a frame when it arrives: the reads before each frame find "
                   "it stale unless it comes late in the gap" if thread else
                   "poll judges a frame right after the drain that took it, so it stays ok, but the "
                   "state the controller reads is that old")
            yield TimingFinding(path, (
                f"{what}: between two frames the feedback is older than its stale timeout; {how}; "
                f"a stale timeout of at least {_ms(group.gap)} or a faster loop makes the two agree"),
                False)


def _gap_reason(kind: str, gap: int, period: int) -> str:
    if kind == "reply":
        cycles = round(gap / period)
        return "one command a cycle" if cycles == 1 else f"one command every {cycles} cycles"
    if kind == "broadcast":
        return "its broadcast period"
    return "its query period, at most once a cycle"
