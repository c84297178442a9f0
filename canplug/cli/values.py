"""Command-line values and the argument parser's one-line errors."""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable
from typing import TYPE_CHECKING, NoReturn, TypeVar, overload

from canplug.cli.output import EXIT_BAD_INPUT, LOG_LEVELS, error

if TYPE_CHECKING:
    from canplug.config import BusOverride

__all__ = ["plain", "number", "whole", "bounded", "duration", "interval", "rate", "Parser",
           "add_log_level", "add_bus_override", "bus_override", "channel", "bitrate"]

_N = TypeVar("_N", int, float)


def plain(text: str) -> str:
    """reStructuredText inline markup (````literal````, ``:role:`target```) as
    plain text, for ``--help``."""
    text = re.sub(r":[a-z]+(?::[a-z]+)?:`~?([^`]*)`", lambda m: m.group(1).rsplit(".", 1)[-1], text)
    return text.replace("``", "")


def number(text: str) -> float:
    """A finite number, or argparse's one-line error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, found {text!r}")
    return value


def whole(text: str) -> int:
    """A whole number, or argparse's one-line error."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, found {text!r}") from None


@overload
def bounded(expected: str, accept: Callable[[float], bool], *, suffix: str = "") -> Callable[[str], float]:
    ...


@overload
def bounded(expected: str, accept: Callable[[int], bool], *, parse: Callable[[str], int],
            suffix: str = "") -> Callable[[str], int]:
    ...


def bounded(expected: str, accept: Callable[[_N], bool], *,
            parse: Callable[[str], _N] | None = None, suffix: str = "") -> Callable[[str], _N]:
    """The argument type of a number that ``accept`` takes (a finite
    :func:`number`, or what ``parse`` reads: :func:`whole`), ``suffix`` (a
    ``%``) allowed after it; any other value is argparse's one-line error
    ``expected EXPECTED, found 'TEXT'``. The one bounded-number type of the
    command line."""
    read: Callable[[str], _N] = parse if parse is not None else number  # type: ignore[assignment]

    def argument(text: str) -> _N:
        value = read(text.removesuffix(suffix) if suffix else text)
        if not accept(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, found {text!r}")
        return value

    return argument


duration = bounded("seconds >= 0", lambda v: v >= 0)
"""``--duration``: finite seconds, 0 or more."""
interval = bounded("seconds > 0", lambda v: v > 0)
"""``--status-interval``: finite seconds, more than 0."""


def rate(text: str) -> float:
    """``--rate``: a loop rate in Hz that ``loop.rate_hz`` would accept."""
    from canplug.app import check_loop_rate  # the schema's bounds, imported when asked

    value = number(text)
    try:
        check_loop_rate(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``error: MESSAGE``, status 2, no usage block."""

    def error(self, message: str) -> NoReturn:
        """Print one error line naming the command, and exit with status 2."""
        error(f"{self.prog}: {message} (see {self.prog} --help)")
        self.exit(EXIT_BAD_INPUT)


def add_log_level(parser: argparse.ArgumentParser, default: str) -> None:
    # one action per parser: argparse's parents= would share it, and a default set
    # on the shared action would let the command's copy override the option given before it
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=default,
                        help="show log records of canplug and its libraries from this level "
                             "on, one line each (default warning)")


def channel(text: str) -> str | int:
    """``--channel``: a python-can channel; one of digits only is a number (``kvaser``'s 0)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a channel, found ''")
    return int(text) if text.isdigit() else text


bitrate = bounded("a bitrate in bit/s, 1 to 8000000", lambda v: 0 < v <= 8_000_000, parse=whole)
"""``--bitrate``: bit/s."""


def add_bus_override(parser: argparse.ArgumentParser) -> None:
    """``--interface``, ``--channel`` and ``--bitrate``: the transport of the
    configuration's bus, replaced (as moteus_tool's ``--can-iface`` and
    ``--can-chan``)."""
    parser.add_argument("--interface", default=None, metavar="IF",
                        help="the python-can interface of the bus, replacing the configuration's "
                             "(socketcan, pcan, udp_multicast, ...)")
    parser.add_argument("--channel", type=channel, default=None, metavar="CH",
                        help="the bus's channel, replacing the configuration's (can0, ...)")
    parser.add_argument("--bitrate", type=bitrate, default=None, metavar="BPS",
                        help="the bus's bitrate, replacing the configuration's")


def bus_override(args: argparse.Namespace, bus: str | None = None) -> BusOverride | None:
    """The :class:`~canplug.config.BusOverride` of ``args`` for bus ``bus``
    (``None``: the configuration's only one), or ``None`` when none is given."""
    from canplug.config import BusOverride

    override = BusOverride(getattr(args, "interface", None), getattr(args, "channel", None),
                           getattr(args, "bitrate", None), bus)
    return None if override.empty else override
