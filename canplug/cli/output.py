"""One line per problem: escaped error and warning lines on stderr, log
records and Python warnings in the same shape, and the exit statuses."""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

from canplug.errors import exception_text

__all__ = ["EXIT_OK", "EXIT_RUNTIME", "EXIT_BAD_INPUT", "EXIT_SIGNAL_BASE", "LOG_LEVELS", "escape",
           "line", "error", "warn", "LineHandler", "one_line_logging", "output_file"]

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_BAD_INPUT = 2
EXIT_SIGNAL_BASE = 128
"""A command ended by signal N exits with 128 + N, as a shell reports it."""

LOG_LEVELS = ("debug", "info", "warning", "error")


def escape(text: str) -> str:
    """``text`` with every character that is not printable (control characters,
    ANSI escapes, line and paragraph separators) written as its Python escape,
    so that a quoted value can neither break the line nor drive the terminal."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def line(text: str) -> None:
    """Print ``text`` as one escaped line on the current stderr."""
    stream = sys.stderr
    if stream is not None:  # None at interpreter teardown, or without a console
        print(escape(text), file=stream, flush=True)


def error(message: str) -> None:
    """Print ``error: message`` as one line."""
    line(f"error: {message}")


def warn(message: object) -> None:
    """Print ``warning: message`` as one line."""
    line(f"warning: {message}")


class LineHandler(logging.Handler):
    """Each log record as one line, ``LEVEL: LOGGER: message``, on the stderr of
    the moment (so a caller's redirection holds); WARNING and above (also a
    library's ERROR, which is not canplug's verdict) are ``warning``. An
    exception attached to the record adds its type and text, no traceback."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            level = "warning" if record.levelno >= logging.WARNING else record.levelname.lower()
            message = record.getMessage()
            if record.exc_info and record.exc_info[1] is not None:
                exc = record.exc_info[1]
                message = f"{message}: {type(exc).__name__}: {exception_text(exc)}"
            line(f"{level}: {record.name}: {message}")
        except Exception:  # a record that cannot be rendered must not end the command
            self.handleError(record)

    def handleError(self, record: logging.LogRecord) -> None:
        """Drop a record that cannot be rendered (no multi-line report)."""


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    """A Python warning (``warnings.warn`` in a library) as one line."""
    warn(f"{category.__name__}: {message} ({filename}:{lineno})")


@contextmanager
def output_file(option: str, path: str | os.PathLike[str]) -> Iterator[None]:
    """A file the command writes (``--record FILE``, ``--csv OUT``, ...),
    opened by the writer inside the block: a path that would make it wait for
    ever (a FIFO nobody reads) or that is a directory is one error line now,
    naming ``option``, before anything runs (see
    :func:`canplug.config_files.output_ready`)."""
    from canplug.config_files import UnwritableFile, output_ready
    from canplug.errors import ConfigError

    try:
        with output_ready(path):
            yield
    except UnwritableFile as exc:
        raise ConfigError(f"{option} {os.fspath(path)}: {exc.reason}") from None


@contextmanager
def one_line_logging(level: str) -> Iterator[None]:
    """Route every log record at ``level`` and above, and every Python warning,
    to one-line output for the length of a command; undo it after."""
    root = logging.getLogger()
    handler = LineHandler()
    saved_level, saved_show = root.level, warnings.showwarning
    root.addHandler(handler)
    root.setLevel(level.upper())
    warnings.showwarning = _show_warning
    try:
        yield
    finally:
        warnings.showwarning = saved_show
        root.removeHandler(handler)
        root.setLevel(saved_level)
