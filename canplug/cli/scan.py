"""``canplug scan --type TYPE --bus INTERFACE:CHANNEL[@BITRATE]``: which
node ids of a device type answer, and what they report."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, EXIT_RUNTIME, error, escape, warn
from canplug.cli.record import add_record_argument, close_recorder, open_recorder
from canplug.cli.signals import Signals
from canplug.cli.values import bounded, plain

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.bus import CanBus
    from canplug.config_model import BusSpec
    from canplug.plugins import Registry
    from canplug.recording import Recorder
    from canplug.tools.scan import NodeReport, ScanResult

__all__ = ["NAME", "configure", "run", "nodes", "timeout_ms"]

NAME = "scan"


def nodes(text: str) -> list[int]:
    """``--nodes``: ``0-63``, ``7``, ``1,3,8-15``."""
    from canplug.tools.scan import parse_nodes

    try:
        return parse_nodes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


timeout_ms = bounded("milliseconds > 0 and at most 60000", lambda v: 0 < v <= 60_000)
"""``--timeout-ms``: milliseconds > 0, at most a minute."""


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``scan`` command to ``sub``."""
    parser = sub.add_parser(
        NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="find which node ids of a device type answer on a bus (sends only queries)",
        description=plain(
            "Find which node ids of device type TYPE answer on a bus, and print each with\n"
            "what it reported: the streams that answered, its decoded state interfaces,\n"
            "its firmware version where the type has one.\n\n"
            "Each node id in turn is probed with the type's query streams, each asked\n"
            "once (a remote frame, or the query's request frame); a broadcast of the\n"
            "type heard in the node's window counts too. Nothing else is ever sent: no\n"
            "command, no action, nothing that could move an actuator. A type with\n"
            "neither a query nor a broadcast has nothing to probe and is refused.\n\n"
            "A node's window closes when all its queries answered and all its broadcasts\n"
            "were heard, else after ``--timeout-ms``: an absent node costs the full\n"
            "timeout. Exit 0 when a node answered, 1 when none did (or the bus cannot\n"
            "open), 2 for bad input.\n\n"
            "Without --type, every installed type that can be probed is tried in turn on\n"
            "the same bus, and the summary says which answered; a probe that is another\n"
            "type's command or action frame is not sent."))
    parser.add_argument("--type", default=None, dest="device_type", metavar="TYPE",
                        help="device type name (see `canplug plugins`); default: every installed "
                             "type that can be probed, one after the other")
    parser.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL[@BITRATE][,KEY=VALUE]",
                        help="the python-can bus, e.g. socketcan:can0@1000000 (default bitrate "
                             "1000000), udp_multicast:ff11::1,port=43219 (python-can options "
                             "after commas)")
    parser.add_argument("--nodes", type=nodes, default=list(range(64)), metavar="IDS",
                        help="node ids to probe: 0-63 (the default), 7, or 1,3,8-15")
    parser.add_argument("--timeout-ms", type=timeout_ms, default=50.0, metavar="MS",
                        help="how long each node has to answer (default 50)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object with every node found, at the end")
    add_record_argument(parser)
    return parser


def _line(report: NodeReport) -> str:
    parts = []
    if report.answered:
        parts.append(f"answered {', '.join(report.answered)}")
    if report.heard:
        parts.append(f"heard {', '.join(report.heard)}")
    if report.firmware is not None:
        parts.append(f"firmware {report.firmware}")
    if report.malformed:
        parts.append(f"{report.malformed} malformed frame(s)")
    state = " ".join(f"{k}={v:g}" for k, v in report.state.items())
    return f"node {report.node_id}: {'; '.join(parts)}" + (f"; {state}" if state else "")


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Scan the node ids; one line per node that answered, then a summary."""
    from canplug.tools.scan import parse_bus

    if args.device_type is not None and args.device_type not in registry.device_types:
        error(f"--type: expected a device type ({', '.join(sorted(registry.device_types))}), "
              f"found {args.device_type!r} (see `canplug plugins`)")
        return EXIT_BAD_INPUT
    try:
        bus = parse_bus(args.bus)
    except ValueError as exc:
        error(f"--bus: {exc}")
        return EXIT_BAD_INPUT
    signals.check()
    recorder = open_recorder(args.record, [bus.name])
    try:
        if args.device_type is None:
            return _scan_all(args, registry, bus, recorder)
        return _scan_one(args, registry, bus, recorder)
    finally:
        close_recorder(recorder)


def _scan_one(args: argparse.Namespace, registry: Registry, bus: BusSpec,
              recorder: Recorder | None) -> int:
    from canplug.tools.scan import scan_bus

    device_type = registry.device_types[args.device_type]

    def found(report: NodeReport) -> None:
        if not args.json:
            print(escape(_line(report)), flush=True)

    result = scan_bus(device_type, bus, args.nodes, timeout_s=args.timeout_ms / 1e3,
                      on_found=found, on_open=_tapper(recorder))
    _warnings(result)
    where = f"{bus.interface}:{bus.channel}"
    if args.json:
        print(json.dumps({**result.as_dict(), "bus": where}))
    else:
        print(escape(f"{len(result.found)} of {len(result.nodes)} node id(s) of {device_type.name} "
                     f"answered on {where} ({result.frames_sent} probe frame(s) sent"
                     + (f", {result.send_failures} refused: {result.last_error}"
                        if result.send_failures else "") + ")"))
    return EXIT_OK if result.found else EXIT_RUNTIME


def _scan_all(args: argparse.Namespace, registry: Registry, bus: BusSpec,
              recorder: Recorder | None) -> int:
    """Every installed type that can be probed, one after the other, on one bus."""
    from canplug.tools.scan import scan_types

    types = [registry.device_types[name] for name in sorted(registry.device_types)]

    def found(type_name: str, report: NodeReport) -> None:
        if not args.json:
            print(escape(f"{type_name} {_line(report)}"), flush=True)

    results = scan_types(types, bus, args.nodes, timeout_s=args.timeout_ms / 1e3, on_found=found,
                         on_open=_tapper(recorder))
    for result in results:
        _warnings(result)
    where = f"{bus.interface}:{bus.channel}"
    answered = [r for r in results if r.found]
    silent = [r.device_type for r in results if r.not_scanned is None and not r.found]
    skipped = [(r.device_type, r.not_scanned) for r in results if r.not_scanned is not None]
    if args.json:
        print(json.dumps({"bus": where, "types": [r.as_dict() for r in results],
                          "answered": [r.device_type for r in answered]}))
    else:
        said = "; ".join(f"{r.device_type} (node{'s' if len(r.found) > 1 else ''} "
                         f"{', '.join(str(n.node_id) for n in r.found)})" for r in answered)
        print(escape(f"answered on {where}: {said or 'none'}"))
        if silent:
            print(escape(f"no answer: {', '.join(silent)}"))
        for name, why in skipped:
            print(escape(f"not scanned: {name}: {why}"))
        sent = sum(r.frames_sent for r in results)
        print(escape(f"{len(results) - len(skipped)} of {len(results)} device type(s) probed over "
                     f"{len(args.nodes)} node id(s) ({sent} probe frame(s) sent)"))
    return EXIT_OK if answered else EXIT_RUNTIME


def _tapper(recorder: Recorder | None) -> Callable[[CanBus], None] | None:
    """``--record``: the scan's bus tapped once it opens."""
    if recorder is None:
        return None
    return lambda bus: recorder.attach([bus])


def _warnings(result: ScanResult) -> None:
    for node, why in result.doubtful:
        warn(f"{result.device_type} node {node}: heard, but not taken for a {result.device_type}: "
             f"{why} (frames of another node whose ids its address space shares)")
    for query in result.skipped_queries:
        warn(f"query {query!r} of {result.device_type} was not sent: its request is also a "
             f"command or action frame of the type")
    if result.withheld:
        warn(f"{result.device_type}: probes of node(s) {', '.join(map(str, result.withheld[:8]))}"
             f"{' ...' if len(result.withheld) > 8 else ''} not sent: they are another installed "
             f"type's command or action frames")
