"""``canplug decode LOG CONFIG``: one line per frame of a recorded log (or,
with ``--follow``, of the configuration's live buses): time, bus, direction,
device, message and decoded signals, ``unknown`` or ``malformed`` for the
rest (see :mod:`canplug.tools.wire_map`)."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Generator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.cli.output import EXIT_OK, escape
from canplug.cli.signals import Signals
from canplug.cli.record import add_record_argument
from canplug.cli.values import add_bus_override, bounded, bus_override, plain, whole

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    import can

    from canplug.config_model import BusSpec
    from canplug.tools.wire_map import Decoded, LogFrame, WireMap
    from canplug.plugins import Registry
    from canplug.recording import Recorder

__all__ = ["NAME", "configure", "run"]

NAME = "decode"


_count = bounded("a count >= 1", lambda v: v >= 1, parse=whole)


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``decode`` command to ``sub``."""
    parser = sub.add_parser(
        "decode", formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="canplug decode [options] LOG CONFIG\n       canplug decode --follow [options] CONFIG",
        help="decode every frame of a recorded log, or of a live bus, by a configuration",
        description=plain(
            "One line per frame of LOG (any format python-can reads): its time (seconds since\n"
            "the log's first frame), bus, direction (rx: the host received it, tx: the host\n"
            "sent it; rx?/tx?: inferred from the wire id, for a log format that keeps no\n"
            "direction and for --follow), the device, the role and DBC message (a feedback\n"
            "stream, a command, an action, a query), and its signals' physical values; or\n"
            "``unknown`` (no device of CONFIG has that wire id) or ``malformed`` (a known id\n"
            "that does not decode: wrong length, a value that is not finite).\n"
            "``--follow`` opens CONFIG's buses instead, sends nothing, and decodes what\n"
            "arrives until Ctrl-C (or ``--count`` frames)."))
    parser.add_argument("paths", nargs="+", type=Path, metavar="[LOG] CONFIG")
    parser.add_argument("--follow", action="store_true",
                        help="decode the configuration's live buses instead of a log")
    parser.add_argument("--count", type=_count, default=None, metavar="N",
                        help="stop after N frames")
    parser.add_argument("--json", action="store_true", help="one JSON object per frame")
    add_bus_override(parser)
    add_record_argument(parser)
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Decode the log (or the live buses)."""
    from canplug.config import load_system
    from canplug.tools.wire_map import WireMap, read_log
    from canplug.errors import ConfigError

    want = 1 if args.follow else 2
    if len(args.paths) != want:
        expected = "CONFIG alone with --follow" if args.follow else "LOG and CONFIG"
        raise ConfigError(f"canplug decode: expected {expected}, found "
                          f"{' '.join(map(str, args.paths))}")
    config = args.paths[-1]
    # built, never configured: no bus opens
    loaded = load_system(config, registry.device_types, bus_override=bus_override(args))
    if args.record is not None and not args.follow:
        raise ConfigError("--record: expected --follow (a log is a recording already)")
    wire = WireMap(loaded.system.devices)
    buses = loaded.spec.bus_specs
    recorder = None
    if args.follow:
        from canplug.cli.record import open_recorder

        recorder = open_recorder(args.record, [b.name for b in buses])
    frames = (_follow(buses, wire, signals, recorder) if args.follow
              else read_log(args.paths[0], buses, wire))
    first: float | None = None
    try:
        for count, frame in enumerate(frames, start=1):
            if first is None:
                first = frame.time_s
            decoded = wire.decode(frame.bus, frame.msg, frame.sent)
            line = (json.dumps(_record(frame, decoded, first)) if args.json
                    else escape(_text(frame, decoded, first)))
            print(line, flush=args.follow)
            if args.count is not None and count >= args.count:
                break
    finally:
        try:
            frames.close()  # the log, or the buses of --follow
        finally:
            from canplug.cli.record import close_recorder

            close_recorder(recorder)
    return EXIT_OK


def _follow(buses: list[BusSpec], wire: WireMap, signals: Signals, recorder: Recorder | None = None
            ) -> Generator[LogFrame, None, None]:
    """Frames as the configuration's buses receive them (opened as ``canplug
    run`` opens them; nothing is sent), their direction inferred; each also
    to ``recorder`` (``--record``), as received."""
    from canplug.bus_open import open_python_can_bus
    from canplug.tools.wire_map import LogFrame

    opened: list[tuple[str, can.BusABC]] = []
    try:
        for spec in buses:
            signals.check()
            opened.append((spec.name, open_python_can_bus(
                interface=spec.interface, channel=spec.channel, bitrate=spec.bitrate,
                options=dict(spec.options), fd=spec.fd, data_bitrate=spec.data_bitrate)))
        wait = 0.1 if len(opened) == 1 else 0.01
        taps = {name: recorder.tap_for(name) for name, _ in opened} if recorder is not None else {}
        while True:
            for name, bus in opened:
                msg = bus.recv(timeout=wait)
                if msg is not None:
                    tap = taps.get(name)
                    if tap is not None:
                        tap(msg, False)
                    yield LogFrame(float(msg.timestamp), name, wire.infer_sent(name, msg), True, msg)
    finally:
        for _, bus in opened:
            bus.shutdown()


def _direction(frame: LogFrame) -> str:
    return ("tx" if frame.sent else "rx") + ("?" if frame.inferred else "")


def _signals_text(signals: dict[str, float]) -> str:
    return " ".join(f"{name}={value:.6g}" for name, value in signals.items())


def _raw(msg: can.Message) -> str:
    ident = f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"
    kind = " remote" if msg.is_remote_frame else " fd" if msg.is_fd else ""
    return f"{ident}{kind} [{msg.dlc}] {bytes(msg.data).hex() or '-'}"


def _text(frame: LogFrame, decoded: Decoded, first: float) -> str:
    head = f"{frame.time_s - first:12.6f}  {frame.bus}  {_direction(frame):<3}"
    if decoded.status == "unknown":
        return f"{head}  -  unknown  {_raw(frame.msg)}"
    if decoded.status == "error_frame":
        return f"{head}  -  error frame  {_raw(frame.msg)}"
    role = decoded.role
    assert role is not None
    what = f"{role.device.name}  {role.label} ({role.route.codec.name})"
    if decoded.status == "malformed":
        return f"{head}  {what}  malformed: {decoded.reason}  {_raw(frame.msg)}"
    body = _signals_text(decoded.signals)
    if not decoded.signals and role.action is not None:
        body = f"payload {bytes(frame.msg.data).hex() or '-'}"
    note = f"  ({decoded.reason})" if decoded.reason else ""
    return f"{head}  {what}  {body}{note}".rstrip()


def _json_float(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _record(frame: LogFrame, decoded: Decoded, first: float) -> dict[str, Any]:
    msg = frame.msg
    role = decoded.role
    return {
        "t_s": frame.time_s - first, "unix_s": frame.time_s, "bus": frame.bus, "direction": "tx" if frame.sent else "rx",
        "direction_inferred": frame.inferred, "id": msg.arbitration_id, "extended": msg.is_extended_id,
        "data": bytes(msg.data).hex(), "status": decoded.status,
        "device": decoded.device, "role": None if role is None else role.kind,
        "name": None if role is None else role.name, "message": decoded.message,
        "signals": {k: _json_float(v) for k, v in decoded.signals.items()},
        "reason": decoded.reason,
    }
