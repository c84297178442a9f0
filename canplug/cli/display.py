"""The live status of ``canplug run``, drawn off the control loop.

The loop's status callback only takes a snapshot, pickles it and writes it to
a pipe whose other end is a display process (``python -m canplug.cli.display``)
that renders it: a table on a terminal (:class:`StatusTable`, fitted to the
terminal's width by dropping the least important columns, never truncating
one to ``…``), or one plain line per refresh (:func:`status_line`) when
stdout is not a terminal (journald, CI logs, ``| tee``). The pipe is
non-blocking: when the display is behind and the pipe holds a refresh not yet
read, the next refresh is dropped and counted, never waited for. Only the
final snapshot, after the loop ended, waits (a bounded time) for its turn.

On a terminal the display process also prints the command's stderr lines (log
records, warnings) above the table: :class:`StatusFeed` forwards them while
the table is live, so that no line of the loop's process breaks the table.

``--json`` is :class:`JsonPrinter`: one strict JSON line per refresh, written
by the loop's process itself (a reader of the lines wants every one).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import math
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, TextIO

from canplug.cli.output import escape

if TYPE_CHECKING:
    from rich.console import Console, ConsoleOptions, RenderResult

    from canplug.snapshot import AppSnapshot

__all__ = ["JsonPrinter", "StatusFeed", "StatusPrinter", "StatusTable", "Rates", "status_line",
           "COLUMNS", "OUTPUT_GONE", "PLAIN_LINE_MAX", "device_values", "table_meta", "main"]

_HEADER = struct.Struct("!I")  # each message: its length, then its pickle
_PICKLE = pickle.HIGHEST_PROTOCOL
_MAX_MESSAGE = 256 << 20  # a length above this is a broken stream, not a snapshot
_PENDING_LIMIT = 1 << 20  # log lines held for a display that reads nothing
_FINAL_WAIT_S = 3.0  # how long the final snapshot and the display's exit may take
_NICE = 10  # the display process's niceness, above the loop's
_READY_WAIT_S = 3.0  # how long the display's start-up may take before the loop starts anyway
_HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                 if hasattr(signal, name))

OUTPUT_GONE = 3
"""The display process's exit status when its stdout went away (``| head``):
the run then stops as ``--json`` does when its reader goes."""

HEALTH_STYLE = {"ok": "green", "stale": "yellow", "lost": "red"}


# ---- what the display shows ---------------------------------------------------

@dataclass(frozen=True)
class Rates:
    """Frames per second between two snapshots (or over the run, for the first)."""

    seconds: float
    previous: Mapping[str, Any] | None

    @classmethod
    def between(cls, snapshot: Mapping[str, Any], previous: Mapping[str, Any] | None) -> Rates:
        """The rates from ``previous`` (``None``: from the run's start) to ``snapshot``."""
        if previous is not None:
            seconds = _number(snapshot.get("monotonic_s")) - _number(previous.get("monotonic_s"))
            if seconds > 0:
                return cls(seconds, previous)
        return cls(_number(snapshot.get("loop", {}).get("elapsed_s")), None)

    def of(self, current: float, path: Sequence[str]) -> float | None:
        """The rate of the counter at ``path`` (``None``: no time passed yet)."""
        if self.seconds <= 0:
            return None
        before = 0.0
        if self.previous is not None:
            node: Any = self.previous
            for key in path:
                node = node.get(key) if isinstance(node, Mapping) else None
            before = _number(node)
        return max(0.0, (current - before) / self.seconds)


def _number(value: object) -> float:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else 0.0


def _fmt(value: object, spec: str) -> str:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return "-"
    return format(value, spec)


def _ms(age_s: object) -> str:
    if not isinstance(age_s, (int, float)) or not math.isfinite(age_s):
        return "-"
    ms = age_s * 1e3
    return f"{ms:.1f}" if ms < 100 else f"{ms:.0f}"


def _loop_rate(snapshot: Mapping[str, Any], previous: Mapping[str, Any] | None) -> float:
    """The loop's rate since the previous refresh (the run's, for the first)."""
    loop = snapshot.get("loop", {})
    if previous is not None:
        before = previous.get("loop", {})
        seconds = _number(loop.get("elapsed_s")) - _number(before.get("elapsed_s"))
        if seconds > 0:
            return (_number(loop.get("cycles")) - _number(before.get("cycles"))) / seconds
    return _number(loop.get("rate_hz"))


def _loop_text(snapshot: Mapping[str, Any], previous: Mapping[str, Any] | None) -> str:
    loop = snapshot.get("loop", {})
    cycles = loop.get("cycles", 0)
    return (f"loop {_loop_rate(snapshot, previous):.1f}/{_fmt(loop.get('target_hz'), 'g')} Hz, "
            f"period p50 {_fmt(loop.get('period_p50_us'), '.0f')} "
            f"p99 {_fmt(loop.get('period_p99_us'), '.0f')} "
            f"max {_fmt(loop.get('period_max_us'), '.0f')} µs, "
            f"overruns {loop.get('overruns', 0)} of {cycles}")


def _bus_text(name: str, bus: Mapping[str, Any], rates: Rates, *, unit: str = " ") -> str:
    load = (f"load {_fmt(bus.get('load_percent_measured'), '.1f')}{unit}% "
            f"(budget {_fmt(bus.get('load_percent_budget'), '.1f')}{unit}%)")
    rx = rates.of(_number(bus.get("rx")), ("buses", name, "rx"))
    tx = rates.of(_number(bus.get("tx")), ("buses", name, "tx"))
    parts = [f"bus {escape(name)}: {load}", f"rx {_fmt(rx, '.0f')}/s tx {_fmt(tx, '.0f')}/s"]
    errors = [f"{label} {bus[key]}" for key, label in (
        ("tx_errors", "tx errors"), ("unknown_id", "unknown"), ("malformed", "malformed"),
        ("error_frames", "error frames"), ("rx_errors", "rx errors")) if bus.get(key)]
    if errors:
        parts.append(", ".join(errors))
    return ", ".join(parts)


def _stream_ages(device: Mapping[str, Any], health: bool | None = None
                 ) -> list[tuple[str, str, str]]:
    """(stream name, age in ms, health) of each stream of ``device`` (with
    ``health``: only those that make the device's health, or only the others)."""
    return [(str(name), _ms(s.get("age_s")), str(s.get("health", "lost")))
            for name, s in device.get("streams", {}).items()
            if health is None or bool(s.get("counts_for_health", True)) == health]


PLAIN_LINE_MAX = 320
"""The longest plain status line, in characters, whatever the number of
devices: what does not fit is counted (``+6 more``), never cut mid-word."""
_NAMES_MAX = 40  # the names of stale, of lost, of faulted devices: each at most
_POSITIONS_MIN = 70  # the room positions always have


def _listed(items: Sequence[str], room: int, sep: str = " ") -> str:
    """As many of ``items`` as fit in ``room`` characters, then ``+N more``."""
    out: list[str] = []
    used = 0
    for index, item in enumerate(items):
        rest = len(items) - index - 1
        tail = len(f"{sep}+{rest} more") if rest else 0
        cost = len(item) + (len(sep) if out else 0)
        if used + cost + tail > room:
            return sep.join(out + [f"+{len(items) - index} more"])
        out.append(item)
        used += cost
    return sep.join(out)


def _ros2_text(ros2: Mapping[str, Any], *, short: bool = False) -> str:
    """The ROS 2 bridge's line: ``ros2 /canplug domain 7: commands 14 from 1
    publisher(s), states 2500 to 1 subscriber(s)``, what went wrong, and why
    it holds the watchdog when it does; ``short`` (the plain line): ``ros2
    /canplug cmd 14 (1 pub) states 2500 (1 sub)``, the reason cut short."""
    if short:
        text = (f"ros2 {escape(str(ros2.get('node')))} cmd {ros2.get('command_messages', 0)} "
                f"({ros2.get('command_publishers', 0)} pub) states "
                f"{ros2.get('states_published', 0)} ({ros2.get('state_subscribers', 0)} sub)")
    else:
        text = (f"ros2 {escape(str(ros2.get('node')))} domain {ros2.get('domain_id')}: commands "
                f"{ros2.get('command_messages', 0)} from {ros2.get('command_publishers', 0)} "
                f"publisher(s), states {ros2.get('states_published', 0)} to "
                f"{ros2.get('state_subscribers', 0)} subscriber(s)")
    for key in ("unknown_joints", "refused", "malformed", "publish_errors"):
        if ros2.get(key):
            text += f", {key.replace('_', ' ')} {ros2[key]}"
    if ros2.get("held"):
        held = escape(str(ros2["held"]))
        if short and len(held) > _NAMES_MAX:
            held = held[:_NAMES_MAX] + "..."
        text += f"; watchdog held: {held}"
    return text


def status_line(snapshot: Mapping[str, Any], previous: Mapping[str, Any] | None = None,
                *, dropped: int = 0) -> str:
    """One plain line for ``snapshot`` (no table, no escape code, no line
    break, at most :data:`PLAIN_LINE_MAX` characters however many devices):
    ``canplug t=1.25s unix=1738324800.250 loop 999.8/1000Hz p50 1000us p99
    1040us overruns 0 | devices 4: ok 4, missed 0, late 0 | pos j1 +0.302
    j2 -0.988
    ... | bus arm 88.8% rx 4000/s tx 4000/s`` (the bus's measured load). ``unix`` is
    the snapshot's wall-clock ``unix_s`` (to join with other logs); the
    devices' part names those not ok and the faults; positions are the
    joints', in rad; rates since ``previous`` (over the run without it).
    Every name and error text escaped."""
    rates = Rates.between(snapshot, previous)
    loop = snapshot.get("loop", {})
    head = (f"canplug t={_fmt(loop.get('elapsed_s'), '.2f')}s "
            f"unix={_fmt(snapshot.get('unix_s'), '.3f')} "
            f"loop {_loop_rate(snapshot, previous):.1f}/{_fmt(loop.get('target_hz'), 'g')}Hz "
            f"p50 {_fmt(loop.get('period_p50_us'), '.0f')}us "
            f"p99 {_fmt(loop.get('period_p99_us'), '.0f')}us overruns {loop.get('overruns', 0)}"
            + ("" if snapshot.get("lifecycle") in (None, "active")
               else f" {escape(str(snapshot['lifecycle']))}"))
    devices: Mapping[str, Any] = snapshot.get("devices", {})
    by_health: dict[str, list[str]] = {}
    faults: list[str] = []
    missed = late = 0
    for name, device in devices.items():
        by_health.setdefault(str(device.get("health")), []).append(escape(name))
        missed += int(_number(device.get("missed")))
        late += int(_number(device.get("late")))
        if device.get("fault"):
            faults.append(f"{escape(name)}: {escape(str(device['fault']))}")
    health = [f"devices {len(devices)}: ok {len(by_health.get('ok', []))}"]
    for state in ("stale", "lost"):
        names = by_health.get(state, [])
        if names:
            health.append(f"{state} {len(names)} [{_listed(names, _NAMES_MAX, ',')}]")
    health.append(f"missed {missed}")
    health.append(f"late {late}")
    if faults:
        health.append(f"fault {_listed(faults, _NAMES_MAX, '; ')}")
    buses: list[str] = []
    troubled: list[str] = []
    for name, bus in snapshot.get("buses", {}).items():
        rx = rates.of(_number(bus.get("rx")), ("buses", name, "rx"))
        tx = rates.of(_number(bus.get("tx")), ("buses", name, "tx"))
        text = (f"bus {escape(name)} {_fmt(bus.get('load_percent_measured'), '.1f')}% "
                f"rx {_fmt(rx, '.0f')}/s tx {_fmt(tx, '.0f')}/s")
        errors = [f"{label} {bus[key]}" for key, label in (
            ("tx_errors", "tx errors"), ("unknown_id", "unknown"), ("malformed", "malformed"),
            ("error_frames", "error frames"), ("rx_errors", "rx errors")) if bus.get(key)]
        if errors:
            text += " " + ", ".join(errors)
        if not bus.get("healthy", True):
            error = escape(str(bus.get("last_error")))
            text += f" unhealthy: {error if len(error) <= _NAMES_MAX else error[:_NAMES_MAX] + '...'}"
        (troubled if errors or not bus.get("healthy", True) else buses).append(text)
    parts = [head, ", ".join(health), *troubled]  # a bus in trouble before the positions
    if snapshot.get("ros2"):
        parts.append(_ros2_text(snapshot["ros2"], short=True))
    dropped_text = f"display dropped {dropped}" if dropped else ""
    used = sum(len(p) + 3 for p in parts) + (len(dropped_text) + 3 if dropped else 0)
    positions = [f"{escape(joint)} {_fmt(entry.get('position'), '+.3f')}"
                 for joint, entry in snapshot.get("joints", {}).items()
                 if isinstance(entry, Mapping) and "position" in entry]
    if positions:  # the buses take what they need of the rest, positions at least their minimum
        need = sum(len(b) + 3 for b in buses)
        room = max(_POSITIONS_MIN, PLAIN_LINE_MAX - used - need) - len("pos ")
        parts.append("pos " + _listed(positions, room))
        used += len(parts[-1]) + 3
    if buses:
        parts.append(_listed(buses, max(len("+9 more"), PLAIN_LINE_MAX - used), " | "))
    if dropped:
        parts.append(dropped_text)
    line = " | ".join(parts)
    return line if len(line) <= PLAIN_LINE_MAX else line[:PLAIN_LINE_MAX - 4] + " ..."


COLUMNS: tuple[tuple[str, str], ...] = (
    ("device", "left"), ("health", "left"), ("age ms", "left"), ("fault", "left"),
    ("rx/s", "right"), ("missed", "right"), ("late", "right"), ("tx/s", "right"),
    ("joint", "left"), ("position rad", "right"), ("target rad", "right"),
    ("velocity rad/s", "right"), ("effort N·m", "right"), ("temp °C", "right"),
)
"""The table's columns by priority: on a narrow terminal the last ones go
first. Each value column says its unit (a joint's position, velocity and
effort are in rad, rad/s and N·m, whatever the drive's own units)."""
_GAP = 3  # between two columns: a space of padding each side and the (blank) divider
_FAULT_WIDTH = 24
_ORDER = ("device", "joint", "health", "age ms", "rx/s", "tx/s", "missed", "late", "fault",
          "position rad", "target rad", "velocity rad/s", "effort N·m", "temp °C")  # left to right


def table_meta(system: Any) -> dict[str, Any]:
    """What the table needs that a snapshot does not carry, sent to the
    display once: each device's state interfaces' units, and the
    device-scope interfaces shown under the table (an IMU's, a power
    board's, a drive's bus voltage: every one but ``temperature``, which has
    its column, and those of its faults, which the fault column names)."""
    units: dict[str, dict[str, str | None]] = {}
    extras: dict[str, list[str]] = {}
    for device in system.devices:
        units[device.name] = dict(device.state_units)
        faults = {m.signal for m in device.fault_monitors}
        extras[device.name] = [
            local for local, spec in device.state_specs.items()
            if spec.scope == "device" and spec.signal not in faults
            and not (local == "temperature" and device.has_joint)]
    return {"units": units, "extras": extras}


def _value(value: object, unit: str | None) -> str:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return "-"
    text = f"{value:.0f}" if float(value).is_integer() and abs(value) < 1e6 else f"{value:.4g}"
    return f"{text} {unit}" if unit else text


def device_values(name: str, device: Mapping[str, Any], locals_: Sequence[str],
                  units: Mapping[str, str | None]) -> str:
    """One line of a device's values: interfaces grouped by what comes
    before a dot (``orientation w +1.000 x ...``), each with its unit, the
    ``firmware_*`` ones joined (``firmware 1.4.2``)."""
    parts: list[str] = []
    groups: dict[str, list[str]] = {}
    firmware = [device.get(local) for local in locals_ if local.startswith("firmware_")]
    for local in locals_:
        if local.startswith("firmware_"):
            continue
        group, dot, axis = local.partition(".")
        if dot:
            if group not in groups:
                groups[group] = []
                parts.append(group)  # its place, filled below
            unit = units.get(local)
            groups[group].append(f"{axis} {_value(device.get(local), None)}")
            if unit and not groups[group][0].startswith("("):
                groups[group].insert(0, f"({unit})")
        else:
            parts.append(f"{local} {_value(device.get(local), units.get(local))}")
    out = [f"{p} {' '.join(groups[p])}" if p in groups else p for p in parts]
    if firmware:
        known = all(isinstance(v, (int, float)) and math.isfinite(v) for v in firmware)
        out.append("firmware " + (".".join(str(int(v)) for v in firmware  # type: ignore[arg-type]
                                           ) if known else "-"))
    others = [f"{escape(stream)} {age}" for stream, age, _ in _stream_ages(device, health=False)]
    if others:  # the streams that make no health (queries): their ages here, not in the column
        out.append("ages ms " + " ".join(others))
    return f"{escape(name)}: " + ", ".join(out)


class StatusTable:
    """The status as a rich renderable, fitted to the width it is given: the
    device table keeps the columns of :data:`COLUMNS` that fit, in priority
    order (the device's name always; no cell truncated to ``…``), then a line
    for the loop, one per bus, and one for dropped refreshes. Every name and
    text from the snapshot is literal (no markup, no control character)."""

    def __init__(self, snapshot: Mapping[str, Any], previous: Mapping[str, Any] | None = None,
                 *, dropped: int = 0, meta: Mapping[str, Any] | None = None) -> None:
        self.snapshot = snapshot
        self.previous = previous
        self.dropped = dropped
        self.meta: Mapping[str, Any] = meta if meta is not None else {}
        """:func:`table_meta`: the interfaces' units and the values shown under the table."""
        self.columns_shown: list[str] = []
        """The columns of the newest rendering (left to right)."""

    def _cells(self) -> list[dict[str, Any]]:
        from rich.text import Text

        rates = Rates.between(self.snapshot, self.previous)
        joints = self.snapshot.get("joints", {})
        rows = []
        for name, device in self.snapshot.get("devices", {}).items():
            health = str(device.get("health", "lost"))
            ages = Text()  # one line per stream, each age labelled by its stream
            for index, (stream, age, stream_health) in enumerate(_stream_ages(device, True)):
                if index:
                    ages.append("\n")
                ages.append(f"{escape(stream)} ")
                ages.append(age, style=HEALTH_STYLE.get(stream_health, "red"))
            joint = str(device.get("joint", ""))
            state = joints.get(joint, {}) if isinstance(joints, Mapping) else {}
            # a joint named as its device, or none, says nothing more
            joint_text = escape(joint) if joint in joints and joint != name else "-"
            rx = rates.of(_number(device.get("rx")), ("devices", name, "rx"))
            tx = rates.of(_number(device.get("tx")), ("devices", name, "tx"))
            fault = device.get("fault")
            rows.append({
                "device": Text(escape(name)),
                "joint": Text(joint_text),
                "health": Text(health, style=HEALTH_STYLE.get(health, "red")),
                "age ms": ages,
                "rx/s": Text(_fmt(rx, ".0f")),
                "tx/s": Text(_fmt(tx, ".0f")),
                "missed": Text(str(device.get("missed", 0)),
                               style="yellow" if device.get("missed") else ""),
                "late": Text(str(device.get("late", 0)),
                             style="yellow" if device.get("late") else ""),
                "fault": Text(escape(str(fault)), style="red") if fault else Text("-"),
                "position rad": Text(_fmt(state.get("position"), "+.3f")),
                "target rad": Text(_fmt(state.get("command_position"), "+.3f")),
                "velocity rad/s": Text(_fmt(state.get("velocity"), "+.3f")),
                "effort N·m": Text(_fmt(state.get("effort"), "+.3f")),
                "temp °C": Text(_fmt(device.get("temperature"), ".0f")),
            })
        return rows

    def _table(self, columns: list[str], rows: list[dict[str, Any]]) -> Any:
        from rich import box
        from rich.table import Table

        table = Table(box=box.SIMPLE_HEAD, pad_edge=False, show_edge=False, expand=False)
        justify = dict(COLUMNS)
        for column in columns:
            table.add_column(column, justify=justify[column],  # type: ignore[arg-type]
                             overflow="fold", no_wrap=column != "fault")
        for row in rows:
            table.add_row(*(row[column] for column in columns))
        return table

    def fit(self, rows: list[dict[str, Any]], width: int) -> list[str]:
        """The columns shown at ``width``, left to right: by priority, as many
        as fit (never one skipped for a later one); a column with nothing to
        say (every cell ``-``) is left out."""
        widths: dict[str, int] = {}
        for column, _ in COLUMNS:
            cells = [row[column] for row in rows]
            if cells and all(cell.plain == "-" for cell in cells):
                continue
            widest = max([len(column), *(max(map(len, cell.plain.split("\n"))) for cell in cells)])
            # a fault's text wraps in its cell: it needs no more than a short line
            widths[column] = min(widest, _FAULT_WIDTH) if column == "fault" else widest
        chosen: list[str] = []
        used = -_GAP
        for column in widths:
            if chosen and used + _GAP + widths[column] > width:
                break
            chosen.append(column)
            used += _GAP + widths[column]
        return [c for c in _ORDER if c in chosen]

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """Render at ``options.max_width``."""
        from rich.text import Text

        rows = self._cells()
        chosen = self.fit(rows, options.max_width)
        self.columns_shown = chosen
        snapshot = self.snapshot
        loop = snapshot.get("loop", {})
        lifecycle = str(snapshot.get("lifecycle", ""))
        yield Text(f"canplug t={_fmt(loop.get('elapsed_s'), '.2f')} s"
                   + ("" if lifecycle in ("", "active") else f" ({escape(lifecycle)})"),
                   style="bold")
        yield self._table(self.columns_shown, rows)
        extras: Mapping[str, Sequence[str]] = self.meta.get("extras", {})
        units: Mapping[str, Mapping[str, str | None]] = self.meta.get("units", {})
        for name, device in snapshot.get("devices", {}).items():
            shown = extras.get(name, ())
            if shown or _stream_ages(device, False):
                # an IMU's, a power board's values, the queries' ages: a line each, folded, never cut
                yield Text(device_values(name, device, shown, units.get(name, {})), overflow="fold")
        yield Text(_loop_text(snapshot, self.previous), overflow="fold")
        rates = Rates.between(snapshot, self.previous)
        for name, bus in snapshot.get("buses", {}).items():
            text = Text(_bus_text(name, bus, rates), overflow="fold")
            if not bus.get("healthy", True):
                text.append(f" unhealthy: {escape(str(bus.get('last_error')))}", style="red")
            yield text
        ros2 = snapshot.get("ros2")
        if ros2:
            yield Text(_ros2_text(ros2), overflow="fold",
                       style="yellow" if ros2.get("held") else "")
        if self.dropped:
            yield Text(f"display: {self.dropped} refreshes dropped (the display was behind)",
                       style="yellow", overflow="fold")


# ---- the loop's side ------------------------------------------------------------

class StatusPrinter:
    """Shows snapshots: :meth:`show` per refresh, then once with ``final``."""

    def __enter__(self) -> StatusPrinter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        return None

    def show(self, snapshot: AppSnapshot, final: bool = False) -> None:
        """Show one snapshot."""
        raise NotImplementedError

    def close(self) -> None:
        """Release what showing holds (idempotent)."""


class JsonPrinter(StatusPrinter):
    """One line of strict JSON per snapshot on ``out``; the last line is final."""

    def __init__(self, out: TextIO) -> None:
        self._out = out

    def show(self, snapshot: AppSnapshot, final: bool = False) -> None:
        from canplug.snapshot import to_json

        self._out.write(to_json(snapshot) + "\n")
        self._out.flush()


class _Forward(io.TextIOBase):
    """A stderr whose lines go to the display, printed above its table."""

    def __init__(self, feed: StatusFeed, fallback: TextIO) -> None:
        self._feed = feed
        self._fallback = fallback
        self._partial = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self._partial += text
        *lines, self._partial = self._partial.split("\n")
        for one in lines:
            if not self._feed.log(one):
                self._fallback.write(one + "\n")
        return len(text)

    def flush(self) -> None:
        self._fallback.flush()

    def isatty(self) -> bool:
        return self._fallback.isatty()

    def fileno(self) -> int:
        return self._fallback.fileno()


class StatusFeed(StatusPrinter):
    """Feeds snapshots to a display process through a non-blocking pipe.

    ``mode``: ``table`` (a live table on a terminal) or ``plain`` (one line
    per refresh). :meth:`show` never waits: it pickles the snapshot and writes
    what the pipe takes; when the pipe still holds part of an earlier
    message the refresh is dropped (:attr:`dropped`). The final snapshot
    waits up to a few seconds for the display, then the display process is
    ended. On a terminal, while the table is live, the lines written to
    ``sys.stderr`` go to the display too (above the table).

    ``command``: the display process (default ``python -m canplug.cli.display``);
    ``stdout``: where it writes (default: this process's stdout);
    ``forward_stderr``: whether this process's stderr lines go to the display
    while it runs (default: in table mode, when stdout and stderr are the same
    terminal); ``final_wait_s``: how long :meth:`close` waits for the display;
    ``ready_wait_s``: how long the constructor waits for it to be ready (its
    imports done), so that the display's start-up does not compete with the
    loop's first cycles.
    """

    def __init__(self, mode: Literal["table", "plain"], *, command: Sequence[str] | None = None,
                 stdout: TextIO | int | None = None, forward_stderr: bool | None = None,
                 final_wait_s: float = _FINAL_WAIT_S, ready_wait_s: float = _READY_WAIT_S,
                 meta: Mapping[str, Any] | None = None) -> None:
        self.mode = mode
        self.final_wait_s = final_wait_s
        self.sent = 0
        self.dropped = 0
        self._pending = bytearray()
        self._lock = threading.RLock()  # the loop's refreshes and other threads' log lines
        self._closing = False
        self._dead: str | None = None
        self._saved_stderr: TextIO | None = None
        self._forward = (forward_stderr if forward_stderr is not None
                         else mode == "table" and _same_terminal())
        # the display says when it is ready (its imports done), so that its start-up
        # is over before the loop's first cycle rather than competing with it
        ready_r, ready_w = os.pipe()
        argv = list(command) if command is not None else [sys.executable, "-m", "canplug.cli.display",
                                                          f"--{mode}", "--ready-fd", str(ready_w)]
        env = dict(os.environ)
        # the display imports canplug as this process did, installed or not
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self._proc: subprocess.Popen[bytes] | None
        try:
            with _signals_blocked():  # the display lives until its pipe closes, Ctrl-C or not
                self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=stdout, env=env,
                                              close_fds=True, pass_fds=(ready_w,))
        except OSError as exc:
            self._proc = None
            self._dead = f"cannot start the status display: {exc}"
            return
        finally:
            os.close(ready_w)
        try:  # a byte, or end of file if it failed to start: either way, no longer than this
            select.select([ready_r], [], [], ready_wait_s)
        finally:
            os.close(ready_r)
        assert self._proc.stdin is not None
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        if meta is not None:  # once, before the first snapshot: what snapshots do not carry
            self._pending += self._message({"meta": dict(meta)})
            self._flush()

    @property
    def failure(self) -> str | None:
        """Why the display is gone, if it is."""
        return self._dead

    def __enter__(self) -> StatusFeed:
        if self._forward and self._proc is not None:
            self._saved_stderr = sys.stderr
            sys.stderr = _Forward(self, self._saved_stderr)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _restore_stderr(self) -> None:
        saved, self._saved_stderr = self._saved_stderr, None
        if saved is not None:
            sys.stderr = saved

    def _flush(self) -> bool:
        """Write what the pipe takes of the pending bytes; whether none is left."""
        while self._pending and self._dead is None:
            try:
                written = os.write(self._fd, self._pending)
            except BlockingIOError:
                return False
            except OSError as exc:  # the display is gone (EPIPE): say why once, at the end
                self._gone(exc)
                return False
            del self._pending[:written]
        return not self._pending

    def _gone(self, exc: OSError) -> None:
        self._pending.clear()
        status = self._proc.poll() if self._proc is not None else None
        if status is None and self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                status = self._proc.wait(timeout=0.5)
        self._dead = (f"the status display ended (exit status {status})" if status is not None
                      else f"the status display stopped reading ({exc.strerror})")
        self._restore_stderr()
        if status == OUTPUT_GONE:  # its stdout went away: as --json, the run ends quietly
            raise BrokenPipeError(errno.EPIPE, "the status display's output went away")

    def _message(self, message: dict[str, Any]) -> bytes:
        body = pickle.dumps(message, protocol=_PICKLE)
        return _HEADER.pack(len(body)) + body

    def show(self, snapshot: AppSnapshot, final: bool = False) -> None:
        """Send ``snapshot`` if the display has read the previous one, else
        count it dropped; the ``final`` one is sent by :meth:`close`."""
        if final:
            self.close(snapshot)
            return
        with self._lock:  # a log record of another thread may be writing
            if self._dead is not None or self._closing:
                return
            if not self._flush():
                self.dropped += 1
                return
            self._pending += self._message({"snapshot": snapshot, "dropped": self.dropped})
            self.sent += 1
            self._flush()

    def log(self, line: str) -> bool:
        """Queue one line for the display to print above its table; ``False``
        if it cannot take it (gone, closing, or far behind). Thread-safe."""
        with self._lock:
            if self._dead is not None or self._closing or len(self._pending) > _PENDING_LIMIT:
                return False
            self._pending += self._message({"log": line})
            self._flush()
            return True

    def close(self, final: AppSnapshot | None = None) -> None:
        """Send ``final`` (waiting a bounded time), close the pipe, wait for
        the display to end. Without a live display, the final snapshot is one
        plain line on stdout. Idempotent."""
        self._restore_stderr()
        with self._lock:  # from here on only this thread writes to the pipe
            self._closing = True
        proc, self._proc = self._proc, None
        if proc is None:
            if final is not None:
                if self._dead is not None:
                    print(escape(f"warning: {self._dead}"), file=sys.stderr)
                print(status_line(final), flush=True)
            return
        if final is not None and self._dead is None:
            self._pending += self._message({"snapshot": final, "dropped": self.dropped,
                                            "final": True})
        deadline = time.monotonic() + self.final_wait_s
        while self._pending and self._dead is None and time.monotonic() < deadline:
            if not self._flush():
                select.select([], [self._fd], [], max(0.0, deadline - time.monotonic()))
        assert proc.stdin is not None
        with contextlib.suppress(OSError):
            proc.stdin.close()
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        self._proc = None
        if final is not None and (self._dead is not None or self._pending):
            print(escape(f"warning: {self._dead or 'the status display did not keep up'}"),
                  file=sys.stderr)
            print(status_line(final), flush=True)


def _same_terminal() -> bool:
    """Whether stdout and stderr are the same terminal (the table's lines and
    the log's would mix)."""
    try:
        out, err = sys.stdout, sys.stderr
        if out is None or err is None or not (out.isatty() and err.isatty()):
            return False
        return os.path.samestat(os.fstat(out.fileno()), os.fstat(err.fileno()))
    except (OSError, ValueError, AttributeError):
        return False


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP blocked in this thread while a child is
    started: the child inherits the mask, so a Ctrl-C to the terminal's
    process group does not end the display before the final snapshot (it
    ends when its pipe closes). Here, a signal that comes meanwhile waits and
    is handled as the mask is restored."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _HANDLED)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


# ---- the display's side ---------------------------------------------------------

class _Unpickler(pickle.Unpickler):
    """Snapshots are plain data: no class is ever loaded from the pipe."""

    def find_class(self, module: str, name: str) -> Any:
        raise pickle.UnpicklingError(f"the status display takes plain data, not {module}.{name}")


def _messages(fd: int) -> Iterator[list[dict[str, Any]]]:
    """Batches of the messages waiting on ``fd`` (blocking for the first of
    each batch), until end of file."""
    buffer = bytearray()
    while True:
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            return
        buffer += chunk
        while select.select([fd], [], [], 0)[0]:  # take all that waits: show only the newest
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                break
            buffer += chunk
        batch = []
        while len(buffer) >= _HEADER.size:
            (size,) = _HEADER.unpack_from(buffer)
            if size > _MAX_MESSAGE:
                raise ValueError(f"a message of {size} bytes: not a status feed")
            if len(buffer) < _HEADER.size + size:
                break
            body = bytes(buffer[_HEADER.size:_HEADER.size + size])
            del buffer[:_HEADER.size + size]
            batch.append(_Unpickler(io.BytesIO(body)).load())
        if batch:
            yield batch
        if not chunk:
            return


def _run_plain(fd: int, out: TextIO) -> None:
    previous: Mapping[str, Any] | None = None
    skipped = 0
    for batch in _messages(fd):
        snapshots = [m for m in batch if "snapshot" in m]
        for message in batch:
            if "log" in message:
                print(message["log"], file=sys.stderr, flush=True)
        if not snapshots:
            continue
        skipped += len(snapshots) - 1
        newest = snapshots[-1]
        # the final snapshot's rates are the run's (the loop has stopped since the last)
        print(status_line(newest["snapshot"], None if newest.get("final") else previous,
                          dropped=newest["dropped"] + skipped), file=out, flush=True)
        previous = newest["snapshot"]


def _run_table(fd: int) -> None:
    from rich.console import Console
    from rich.live import Live
    from rich.text import Text

    console = Console()
    previous: Mapping[str, Any] | None = None
    meta: Mapping[str, Any] = {}
    skipped = 0
    with Live(console=console, auto_refresh=False, transient=False, redirect_stdout=False,
              redirect_stderr=False) as live:
        for batch in _messages(fd):
            for message in batch:
                if "log" in message:
                    live.console.print(Text(message["log"]), soft_wrap=True)
                if "meta" in message:
                    meta = message["meta"]
            snapshots = [m for m in batch if "snapshot" in m]
            if not snapshots:
                continue
            skipped += len(snapshots) - 1
            newest = snapshots[-1]
            live.update(StatusTable(newest["snapshot"], None if newest.get("final") else previous,
                                    dropped=newest["dropped"] + skipped, meta=meta), refresh=True)
            previous = newest["snapshot"]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m canplug.cli.display --table|--plain``: render the snapshots a
    :class:`StatusFeed` writes to stdin until it closes. Exits with
    :data:`OUTPUT_GONE` if stdout went away."""
    parser = argparse.ArgumentParser(prog="python -m canplug.cli.display",
                                     description="the status display of canplug run")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--table", action="store_true", help="a live table (a terminal)")
    mode.add_argument("--plain", action="store_true", help="one plain line per refresh")
    parser.add_argument("--ready-fd", type=int, default=None, metavar="FD",
                        help="write a byte to FD and close it once ready to draw")
    args = parser.parse_args(argv)
    fd = sys.stdin.fileno()
    if hasattr(os, "nice"):
        # the control loop comes first: on a busy machine the scheduler gives the
        # display what is left (a refresh it is late for is dropped, not waited for)
        with contextlib.suppress(OSError):
            os.nice(_NICE)
    if args.table:
        import rich.live  # noqa: F401  (the imports are the start-up: done before saying ready)
        import rich.table  # noqa: F401
    if args.ready_fd is not None:
        with contextlib.suppress(OSError):
            os.write(args.ready_fd, b"r")
            os.close(args.ready_fd)
    try:
        if args.table:
            _run_table(fd)
        else:
            _run_plain(fd, sys.stdout)
    except BrokenPipeError:
        with contextlib.suppress(OSError):  # nothing more can be said on it
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return OUTPUT_GONE
    except (pickle.UnpicklingError, ValueError, EOFError) as exc:
        print(escape(f"error: status display: {exc}"), file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
