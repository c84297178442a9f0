"""``canplug sim CONFIG``: the simulated devices of a configuration, alone, in
this process, on the configuration's own transport (python-can's
``udp_multicast``, ``socketcan``, ``remote``, ...), so that ``canplug run``
on the same configuration (with ``simulate: false``) talks to them from
another process: a real transport between them, no interpreter lock shared.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.cli.check import add_selection_options
from canplug.cli.output import EXIT_OK, EXIT_RUNTIME, error, escape
from canplug.cli.record import add_record_argument, close_recorder, open_recorder
from canplug.cli.signals import Signals
from canplug.cli.values import duration, interval, plain

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "sim"

_WATCH_S = 0.1
"""How often the simulator threads are looked at: one that ended is reported
within this, not at the next status line."""


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``sim`` command to ``sub``."""
    parser = sub.add_parser(
        "sim", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="run the configuration's simulated devices alone, for a host in another process",
        description=plain(
            "Run the simulated devices of CONFIG (each device's ``sim:`` section, each bus's\n"
            "``sim:`` model) on the configuration's own buses: interface, channel and options\n"
            "as ``canplug run`` opens them, e.g. python-can's udp_multicast. Then ``canplug run\n"
            "CONFIG`` (with ``simulate: false``) in another process talks to them through that\n"
            "transport. The ``simulate`` key itself is not read. One line on standard output\n"
            "says when the devices are listening; until --duration or a signal (SIGINT,\n"
            "SIGTERM, SIGHUP: exit 130, 143, 129). See docs/simulation.md."))
    parser.add_argument("config", type=Path)
    parser.add_argument("--duration", type=duration, default=None, metavar="S",
                        help="stop after S seconds (default: until a signal)")
    parser.add_argument("--json", action="store_true",
                        help="print the simulator's counters as one JSON line per status "
                             "refresh (the first says ready, the last is final)")
    parser.add_argument("--status-interval", type=interval, default=1.0, metavar="S",
                        help="seconds between status lines with --json (default 1)")
    add_selection_options(parser, ros2=False)
    add_record_argument(parser, "frame the simulator takes in and sends (tx: sent by the simulated "
                                "devices)")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Serve the simulated devices until ``--duration`` or a signal."""
    from canplug.config import load_system
    from canplug.sim import build_sim_devices, check_transport, open_simulation

    def simulator(system: Any) -> None:
        check_transport(system.spec)
        build_sim_devices(system.spec, _types(system), registry.sim_models)

    loaded = load_system(args.config, registry.device_types, checks=[simulator], bus=args.bus)
    spec = loaded.spec
    signals.check()
    recorder = open_recorder(args.record, [b.name for b in spec.bus_specs])
    sim = open_simulation(spec, _types(loaded.system), models=registry.sim_models)
    if recorder is not None:  # the simulator's side: what it takes in, what it sends
        for network, bus in zip(sim.networks, spec.bus_specs):
            network.tap = recorder.tap_for(bus.name)
    stop = threading.Event()
    try:
        signals.defer(stop.set)
        sim.start()
        buses = ", ".join(f"{b.name} ({b.interface} {b.channel})" for b in spec.bus_specs)
        if args.json:
            _json({"ready": True, "devices": len(sim.devices), "buses": sim.stats()})
        else:
            print(escape(f"canplug sim: {len(sim.devices)} simulated devices listening on {buses}"),
                  flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        failed: str | None = None
        next_status = time.monotonic() + args.status_interval
        while not stop.is_set():
            now = time.monotonic()
            left = None if deadline is None else deadline - now
            if left is not None and left <= 0:
                break
            # a simulator thread that ended (its model raised) is noticed within
            # _WATCH_S, whatever the status interval
            wait = min(_WATCH_S, max(0.0, next_status - now))
            stop.wait(wait if left is None else min(left, wait))
            failed = next((n.thread_error or "its thread ended" for n in sim.networks
                           if n.thread_error or not n.running), None)
            if failed is not None:
                break
            if time.monotonic() >= next_status:
                next_status += args.status_interval
                if args.json and not stop.is_set():
                    _json({"ready": True, "buses": sim.stats()})
    finally:
        try:
            sim.close()
        finally:
            close_recorder(recorder)
    if args.json:
        _json({"final": True, "buses": sim.stats()})
    if failed is not None:
        error(f"{args.config}: the simulator stopped: {failed}")
        return EXIT_RUNTIME
    return EXIT_OK


def _types(system: Any) -> dict[str, Any]:
    return {d.device_type.name: d.device_type for d in system.devices}


def _json(record: dict[str, Any]) -> None:
    """One JSON line, stamped with the wall-clock ``unix_s`` as snapshots are."""
    sys.stdout.write(json.dumps({"unix_s": time.time(), **record}) + "\n")
    sys.stdout.flush()
