"""``canplug export-dbc CONFIG OUT.dbc``: a DBC of the configuration's
traffic as it is on the wire, for outside tools."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, error, escape, output_file, warn
from canplug.cli.signals import Signals
from canplug.cli.values import plain

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.tools.export_dbc import WireDbc
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run", "out_paths", "DBC_ENCODING"]

NAME = "export-dbc"

DBC_ENCODING = "cp1252"
"""What the files are written in: CANdb++'s encoding, and what cantools reads
a DBC file as by default (a character it lacks is written as ``?``)."""


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``export-dbc`` command to ``sub``."""
    parser = sub.add_parser(
        NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="write a DBC of the configuration's traffic as it is on the wire",
        description=plain(
            "Write a DBC of the traffic of CONFIG as it is on the wire, for cantools,\n"
            "SavvyCAN or python-can's viewer: one message per device and wire id,\n"
            "named <device>_<message>, with each device's own scaling and ranges;\n"
            "payload-routed replies (MIT: every actuator on id 0) as one message\n"
            "multiplexed on the node signal, one group per device; a comment on each\n"
            "message saying its role (feedback stream, command, query request, actions\n"
            "with their payloads). No bus is opened.\n\n"
            "A configuration of several buses gives one file per bus, OUT with the\n"
            "bus name before the suffix (robot.dbc: robot.front.dbc, robot.rear.dbc),\n"
            "unless ``--bus`` names one. OUT ``-`` writes to standard output (one bus).\n"
            "Exit 0, or 2 with one error line."))
    parser.add_argument("config", type=Path)
    parser.add_argument("out", metavar="OUT.dbc")
    parser.add_argument("--bus", default=None, metavar="NAME",
                        help="only this bus of the configuration, written to OUT as given")
    return parser


def out_paths(out: Path, buses: list[str], chosen: str | None) -> dict[str, Path]:
    """Where each bus's DBC goes: ``out`` itself for one bus (or the chosen
    one), else ``out`` with ``.<bus>`` before its suffix."""
    if chosen is not None:
        return {chosen: out}
    if len(buses) == 1:
        return {buses[0]: out}
    suffix = out.suffix or ".dbc"
    return {bus: out.with_name(f"{out.stem if out.suffix else out.name}.{bus}{suffix}")
            for bus in buses}


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Build the wire-level DBC of each bus and write it."""
    from canplug.config import load_system
    from canplug.errors import ConfigError
    from canplug.tools.export_dbc import wire_database

    loaded = load_system(args.config, registry.device_types)
    buses = [b.name for b in loaded.spec.bus_specs]
    if args.bus is not None and args.bus not in buses:
        error(f"--bus: expected a bus of {args.config} ({', '.join(buses)}), found {args.bus!r}")
        return EXIT_BAD_INPUT
    to_stdout = args.out == "-"
    if to_stdout and args.bus is None and len(buses) > 1:
        error(f"OUT -: {args.config} has {len(buses)} buses ({', '.join(buses)}); expected "
              f"--bus NAME to write one of them to standard output")
        return EXIT_BAD_INPUT
    targets = out_paths(Path(args.out), buses, args.bus)
    wires: dict[str, WireDbc] = {}
    for bus in targets:
        signals.check()
        try:
            wire = wire_database(loaded.system, bus)
        except ConfigError as exc:
            raise exc.located(file=str(args.config)) from None
        for warning in wire.warnings:
            warn(f"{args.config}: bus {bus}: {warning}")
        wires[bus] = wire
    if to_stdout:
        sys.stdout.write(next(iter(wires.values())).text())
        sys.stdout.flush()
        return EXIT_OK
    for bus, path in targets.items():
        try:
            with output_file("OUT", path):  # a FIFO nobody reads: one line, not a hang
                path.write_text(wires[bus].text(), encoding=DBC_ENCODING, errors="replace")
        except OSError as exc:
            error(f"{path}: cannot write the DBC of bus {bus}: {exc.strerror or exc}")
            return EXIT_BAD_INPUT
        devices = [d for d in loaded.system.devices if d.bus == bus]
        print(escape(f"{path}: bus {bus}, {len(wires[bus].database.messages)} messages "
                     f"for {len(devices)} device(s)"))
    return EXIT_OK
