"""``canplug plot LOG CONFIG --signals ... --out FILE.png``: time series of
state and command interfaces from a recorded log, health bands shaded (see
:mod:`canplug.tools.plot`; needs the extra ``plot``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, error, escape, output_file
from canplug.cli.signals import Signals
from canplug.cli.values import plain, rate

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "plot"


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected interface names separated by commas, found {text!r}")
    return names


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``plot`` command to ``sub``."""
    parser = sub.add_parser(
        "plot", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="plot state and command interfaces of a recorded log (extra: plot)",
        description=plain(
            "Replay LOG with CONFIG (as ``canplug replay``) and plot the interfaces given\n"
            "with --signals (default: each joint's position, velocity and effort): state\n"
            "interfaces (j1/position) from the replay, command interfaces as\n"
            "PREFIX/command_NAME (j1/command_position) from the command frames the log says\n"
            "were sent, in their state's unit; one panel per unit (rad, rad/s, N·m, V, A,\n"
            "°C), the devices' stale (yellow) and lost (red) stretches shaded, the legend\n"
            "beside the data. Needs matplotlib: pip install \"canplug[plot]\"."))
    parser.add_argument("log", type=Path)
    parser.add_argument("config", type=Path)
    parser.add_argument("--signals", type=_names, default=None, metavar="NAME,...",
                        help="interfaces to plot, e.g. j1/position,j1/command_position (default: "
                             "each joint's position, velocity and effort)")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.png",
                        help="the image to write (PNG; or any format matplotlib writes)")
    parser.add_argument("--rate", type=rate, default=None, metavar="HZ",
                        help="replay steps per second, overriding loop.rate_hz")
    parser.add_argument("--title", default=None, help="the figure's title")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Write the plot."""
    from canplug.tools.plot import plot_log, require_matplotlib

    try:
        require_matplotlib()
    except ImportError as exc:
        error(str(exc))
        return EXIT_BAD_INPUT
    with output_file("--out", args.out):  # a FIFO nobody reads: one line, not a hang
        collected = plot_log(args.log, args.config, registry.device_types, args.signals, args.out,
                             rate_hz=args.rate, title=args.title)
    points = sum(len(s.t) for s in collected.series)
    print(escape(f"wrote {args.out}: {len(collected.series)} series, {points} points, "
                 f"{collected.end_s:.3f} s"))
    return EXIT_OK
