"""The ``canplug`` command: ``run``, ``check``, ``plugins``, ``act``, ``record``, ``export-dbc``,
``scan``, ``sim``, ``replay``, ``decode``, ``plot``, ``bag``, ``tune``.

Exit status: 0 success; 1 a runtime failure, such as a bus that cannot open;
2 bad input (configuration, DBC, plugin, command-line value); 128 + the
signal's number when a signal ends the command: 130 for SIGINT (Ctrl-C), 143
for SIGTERM, 129 for SIGHUP, of the first signal received. A signal to
``canplug run`` stops the loop; the exit frame of every device still goes out
before the command exits, and further signals (during that shutdown, or while
the process exits) are noted, not acted on: the status stays the first's.

Every problem is one line on stderr, ``error: FILE:LINE: KEY.PATH: message``
or ``warning: ...``, never a traceback; log records of canplug and the
libraries it uses (python-can, cantools) come out the same way,
``warning: LOGGER: message``, at ``--log-level`` and above.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import TYPE_CHECKING

from canplug.cli import (act, bag, check, decode, export_dbc, plot, plugins, record, replay, run,
                         scan, sim, tune)
from canplug.cli.output import (EXIT_BAD_INPUT, EXIT_RUNTIME, EXIT_SIGNAL_BASE, LineHandler, error,
                                one_line_logging, warn)
from canplug.cli.signals import Signals
from canplug.cli.values import Parser, add_log_level, plain

if TYPE_CHECKING:
    from canplug.plugins import Registry

__all__ = ["main", "entry_point", "COMMANDS"]

COMMANDS: tuple[ModuleType, ...] = (run, check, plugins, act, record, export_dbc, scan, sim, replay,
                                     decode, plot, bag, tune)
"""The subcommands, each a module with ``NAME``, ``configure(sub)`` and
``run(args, registry, signals) -> status``."""


def _parser() -> argparse.ArgumentParser:
    from canplug import __version__

    parser = Parser(prog="canplug", description=plain(__doc__ or ""),
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    add_log_level(parser, "warning")
    parser.add_argument("--version", action="version", version=f"canplug {__version__}")
    parser.add_argument("--strict-plugins", action="store_true",
                        help="treat a plugin that fails to load as an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        # given after the command, --log-level is the same option
        add_log_level(command.configure(sub), argparse.SUPPRESS)
    return parser


def load_plugins(*, strict: bool) -> Registry:
    """:func:`canplug.plugins.load_plugins`, imported when asked (a signal
    during the imports still ends the command quietly)."""
    from canplug.plugins import load_plugins as load

    return load(strict=strict)


def _load_registry(strict: bool, signals: Signals) -> Registry:
    registry = load_plugins(strict=strict)
    signals.check()  # a signal that a plugin's loading swallowed still ends the command
    for failure in registry.failures:
        warn(failure)
    for warning in registry.warnings:  # what a plugin printed while it loaded
        warn(warning)
    return registry


def main(argv: Sequence[str] | None = None, *, exiting: bool = False) -> int:
    """Entry point of the ``canplug`` command; returns the exit status (128 +
    the number of the first signal, if one came).

    ``exiting``: the process exits right after (the console script): from the
    end of the command on, SIGINT, SIGTERM and SIGHUP are ignored instead of
    given back to their previous handlers, so that a later signal cannot end
    the process with another status than the first one's. Without it (a
    caller's own process) the handlers are restored."""
    with Signals(ignore_after=exiting) as signals:
        try:
            status = _main(argv, signals)
        except KeyboardInterrupt:  # a signal before any device was enabled: nothing to undo
            status = EXIT_SIGNAL_BASE + signal.SIGINT
    return signals.status if signals.status is not None else status


def _main(argv: Sequence[str] | None, signals: Signals) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error (its one line printed)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    with one_line_logging(args.log_level):
        return _command(args, signals)


def _command(args: argparse.Namespace, signals: Signals) -> int:
    from canplug.errors import ConfigError, PluginError, TransportError
    from canplug.ros2.errors import Ros2Error

    try:
        registry = _load_registry(args.strict_plugins, signals)
        command = next(c for c in COMMANDS if c.NAME == args.command)
        status: int = command.run(args, registry, signals)
        return status
    except (ConfigError, PluginError) as exc:
        error(str(exc))
        return EXIT_BAD_INPUT
    except (TransportError, Ros2Error) as exc:  # a bus, or DDS, that cannot be had
        error(str(exc))
        return EXIT_RUNTIME
    except BrokenPipeError:
        # the reader went away (`canplug run --json | head`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_RUNTIME


def entry_point() -> None:
    """Console-script entry: exit with :func:`main`'s status.

    For the rest of the process, a log record that finds no handler (a
    library's object collected at interpreter exit, such as python-can's "bus
    was not properly shut down") comes out as one line too, and a signal
    after the command ended is ignored (:func:`main` with ``exiting``): the
    status is the first signal's, whatever follows."""
    logging.lastResort = LineHandler(logging.WARNING)
    try:
        status = main(exiting=True)
    except KeyboardInterrupt as exc:  # before main() handled signals: Ctrl-C
        status = EXIT_SIGNAL_BASE + getattr(exc, "signum", signal.SIGINT)
    sys.exit(status)


if __name__ == "__main__":  # pragma: no cover
    entry_point()
