"""``canplug replay LOG CONFIG``: a recorded log through the engine's receive
path, offline (see :mod:`canplug.tools.replay`): each device's decoded state,
health transitions and counters over time; nothing is sent."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from canplug.cli.output import EXIT_OK, escape, output_file
from canplug.cli.signals import Signals
from canplug.cli.values import interval, plain, rate

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.device import Device
    from canplug.plugins import Registry
    from canplug.tools.replay import Replay, Step

__all__ = ["NAME", "configure", "run"]

NAME = "replay"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``replay`` command to ``sub``."""
    parser = sub.add_parser(
        "replay", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="replay a recorded log through the engine's receive path, offline",
        description=plain(
            "Feed LOG (any format python-can reads: .blf .asc .log .csv .trc .mf4 ...) through\n"
            "CONFIG's receive path on the log's own timestamps: read() at the loop's rate,\n"
            "the same decoding, freshness and health as the live run; nothing is sent.\n"
            "Prints one line per health transition and each device's state every\n"
            "``--interval`` seconds (``--json``: one JSON object per line), then the\n"
            "counters; ``--csv OUT`` writes one row per device per step."))
    parser.add_argument("log", type=Path)
    parser.add_argument("config", type=Path)
    parser.add_argument("--rate", type=rate, default=None, metavar="HZ",
                        help="steps per second, overriding loop.rate_hz (as the run's --rate)")
    parser.add_argument("--interval", type=interval, default=0.25, metavar="S",
                        help="seconds between state rows (default 0.25)")
    parser.add_argument("--json", action="store_true",
                        help="one JSON object per line: health events, state rows, a summary")
    parser.add_argument("--csv", type=Path, default=None, metavar="OUT",
                        help="write one row per device per step to OUT: t_s, unix_s, device, health, "
                             "counters, every state interface")
    return parser


def _number(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _states(device: Device) -> dict[str, float | None]:
    return {device.interface_name(local, spec): _number(device.state[local])
            for local, spec in device.state_specs.items()}


class _Out:
    """The replay's lines: text or JSON."""

    def __init__(self, out: TextIO, as_json: bool) -> None:
        self.out = out
        self.json = as_json

    def emit(self, record: dict[str, Any], text: str) -> None:
        self.out.write((json.dumps(record) if self.json else escape(text)) + "\n")


def _state_text(t_s: float, device: Device, counters: dict[str, int]) -> str:
    values = " ".join(f"{name}={'-' if v is None else format(v, '+.4f')}"
                      for name, v in _states(device).items())
    return (f"{t_s:9.3f}  {device.name}  {device.health_state.value:<5}  {values}  "
            f"rx {counters['rx']} missed {counters['missed']} late {counters['late']}")


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Replay the log; print what the devices did."""
    from canplug.errors import ConfigError
    from canplug.tools.replay import Replay

    replay = Replay(args.log, args.config, registry.device_types, rate_hz=args.rate)
    with replay:
        sink: TextIO | None = None
        try:
            if args.csv is not None:
                try:
                    with output_file("--csv", args.csv):  # a FIFO nobody reads: one line
                        sink = args.csv.open("w", encoding="utf-8", newline="")
                except OSError as exc:
                    raise ConfigError(f"--csv {args.csv}: cannot write it: {exc.strerror or exc}") from None
            _replay(replay, args, _Out(sys.stdout, args.json), sink)
        finally:
            if sink is not None:
                sink.close()
    return EXIT_OK


def _replay(replay: Replay, args: argparse.Namespace, out: _Out, sink: TextIO | None) -> None:
    from canplug.tools.replay import device_counters

    devices = replay.system.devices
    locals_ = list(dict.fromkeys(local for d in devices for local in d.state_specs))
    writer = None
    if sink is not None:
        writer = csv.writer(sink)
        writer.writerow(["t_s", "unix_s", "device", "health", "rx", "missed", "late", *locals_])
    if not out.json:
        out.emit({}, f"replay of {args.log} with {args.config}: read() at {replay.rate_hz:g} Hz")
    every = round(args.interval * 1e9)
    next_row: int | None = None
    step: Step | None = None
    for step in replay.steps():
        for tr in step.transitions:
            out.emit({"t_s": tr.t_s, "unix_s": _unix(replay, tr.t_s), "event": "health",
                      "device": tr.device, "from": tr.before.value, "to": tr.after.value},
                     f"{tr.t_s:9.3f}  {tr.device}: {tr.before.value} -> {tr.after.value}")
        if next_row is None:
            next_row = step.t_ns
        if step.t_ns >= next_row:
            next_row += max(1, (step.t_ns - next_row) // every + 1) * every
            _rows(out, step.t_s, devices, replay)
        if writer is not None:
            unix = _unix(replay, step.t_s)
            for device in devices:
                counters = device_counters(device)
                writer.writerow([f"{step.t_s:.6f}", f"{unix:.6f}", device.name,
                                 device.health_state.value,
                                 counters["rx"], counters["missed"], counters["late"],
                                 *(_csv(device.state.get(local)) for local in locals_)])
    if step is not None:
        _rows(out, step.t_s, devices, replay)  # the final state
    _summary(replay, out)


def _unix(replay: Replay, t_s: float) -> float:
    """Seconds since the log's first frame as the log's own wall-clock time
    (``unix_s``, as a snapshot's): the frames' stamps are the wall clock's."""
    return (replay.first_s or 0.0) + t_s


def _csv(value: float | None) -> str:
    return "" if value is None or not math.isfinite(value) else repr(value)


def _rows(out: _Out, t_s: float, devices: list[Device], replay: Replay) -> None:
    from canplug.tools.replay import device_counters

    for device in devices:
        counters = device_counters(device)
        out.emit({"t_s": t_s, "unix_s": _unix(replay, t_s), "event": "state", "device": device.name,
                  "health": device.health_state.value, "state": _states(device),
                  "counters": counters}, _state_text(t_s, device, counters))


def _summary(replay: Replay, out: _Out) -> None:
    from canplug.tools.replay import device_counters

    span = (replay.last_s or 0.0) - (replay.first_s or 0.0)
    devices = {d.name: {**device_counters(d), "sent": replay.sent_by_device[d.name]}
               for d in replay.system.devices}
    buses = {name: bus.counters.as_dict() for name, bus in replay.system.buses.items()}
    record = {"event": "summary", "unix_s": replay.last_s, "first_unix_s": replay.first_s,
              "frames": replay.frames, "received": replay.received,
              "sent": replay.sent, "duration_s": span, "devices": devices, "buses": buses}
    if out.json:
        out.emit(record, "")
        return
    out.emit(record, f"frames: {replay.frames} ({replay.received} received, {replay.sent} sent) "
                     f"over {span:.3f} s")
    for name, c in devices.items():
        out.emit(record, f"{name}: rx {c['rx']}, sent {c['sent']}, missed {c['missed']}, late "
                         f"{c['late']}, stale "
                         f"{c['stale_events']}, lost {c['lost_events']}, recoveries "
                         f"{c['recoveries']}, malformed {c['malformed']}, faults {c['faults']}")
    for name, b in buses.items():
        out.emit(record, f"bus {name}: rx {b['rx']:g}, decoded {b['decoded']:g}, coalesced "
                         f"{b.get('coalesced', 0):g}, unknown {b['unknown_id']:g}, malformed "
                         f"{b['malformed']:g}, remote {b['remote']:g}, error frames "
                         f"{b['error_frames']:g}")
