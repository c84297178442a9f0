"""``canplug bag LOG CONFIG DIR``: a recording (any format ``--record``
writes) made into the rosbag2 bag ``canplug run --bag`` writes (see
:mod:`canplug.tools.bag`; needs the extra ``bag``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_OK, escape
from canplug.cli.signals import Signals
from canplug.cli.values import interval, plain, rate

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "bag"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``bag`` command to ``sub``."""
    parser = sub.add_parser(
        NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="make a recording into a rosbag2 bag (extra: bag)",
        description=plain(
            "Write the rosbag2 bag of LOG (any format --record writes) to DIR, a new\n"
            "directory: every frame on /from_can_bus and /to_can_bus (can_msgs/Frame, as\n"
            "ros2_socketcan), and, through the replay (as ``canplug replay``), the joint\n"
            "states, every interface and the diagnostics, under the ROS 2 bridge's topic\n"
            "names and types: the bag ``canplug run --bag`` writes. Needs rosbags:\n"
            'pip install "canplug[bag]".'))
    parser.add_argument("log", type=Path)
    parser.add_argument("config", type=Path)
    parser.add_argument("out", type=Path, metavar="DIR")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="the bag's storage (default mcap)")
    parser.add_argument("--rate", type=rate, default=None, metavar="HZ",
                        help="replay steps per second, overriding loop.rate_hz")
    parser.add_argument("--interval", type=interval, default=0.25, metavar="S",
                        help="seconds between the diagnostics (and full states) written "
                             "(default 0.25, as canplug run's status refresh)")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Write the bag; one line says what is in it."""
    from canplug.tools.bag import bag_of_log

    signals.check()
    result = bag_of_log(args.log, args.config, registry.device_types, args.out,
                        storage=args.storage, rate_hz=args.rate, interval_s=args.interval)
    topics = ", ".join(f"{topic} {count}" for topic, count in result.counts.items())
    print(escape(f"wrote {result.path}: {result.frames} frames, {result.steps} replay steps over "
                 f"{result.span_s:.3f} s; {topics}"))
    return EXIT_OK
