"""``canplug act CONFIG DEVICE ACTION``: send one of a device's named actions
(zero the encoder, clear errors, reboot) from the shell."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, EXIT_RUNTIME, error, escape
from canplug.cli.signals import Signals

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "act"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``act`` command to ``sub``."""
    parser = sub.add_parser(
        "act", help="send one of a device's actions (e.g. clear_errors, set_zero)",
        description="Open the configuration's buses, send DEVICE's action ACTION once, and close "
                    "them. No device is activated or deactivated: only that frame goes out. "
                    "Exit 0 when the bus took it, 1 when it did not, 2 for an unknown device or "
                    "action (the known ones are listed).")
    parser.add_argument("config", type=Path)
    parser.add_argument("device")
    parser.add_argument("action")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Send the action; one line says what went out."""
    from canplug.app import build_app

    app = build_app(args.config, registry)
    try:
        try:
            device = app.system.device(args.device)
            if args.action not in device.actions:
                device.action_frame(args.action)  # raises, naming the known actions
            action = device.actions[args.action]
        except KeyError as exc:
            error(f"{args.config}: {exc.args[0]}")
            return EXIT_BAD_INPUT
        signals.check()
        app.open()
        result = app.system.act(args.device, args.action)
    finally:
        app.stop()
    route = action.route
    frame = action.frame()  # its own id: an action's id fields are its (a CyberGear's host id)
    where = (f"wire id 0x{frame.arbitration_id:X} ({route.codec.name}), payload "
             f"{bytes(frame.data).hex() or '-'}")
    if result.sent:
        print(escape(f"{args.device}: sent {args.action} on {where}"))
        return EXIT_OK
    error(f"{args.device}: {args.action} was not sent on {where}: "
          f"{app.system.buses[device.bus].last_error or 'the bus refused it'}")
    return EXIT_RUNTIME
