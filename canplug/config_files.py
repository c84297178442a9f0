"""Bounded reading of the files a configuration names: only regular files, of
at most :data:`MAX_FILE_BYTES`; and a look at the files canplug writes
(:func:`output_ready`) before it writes them.

A configuration file, a YAML device-type file or a DBC file may be given as
any path, and a path may name something that never ends (``/dev/zero``,
``/dev/urandom``), something that blocks the reader forever (a FIFO with no
writer, a terminal) or something huge. :func:`read_regular_file` looks before
it reads: it ``stat``\\s the path (which opens nothing, so a device with a
side effect on open is never opened), opens it with ``O_NONBLOCK`` (so a FIFO
swapped in meanwhile cannot block the open), checks again on the open file,
and reads at most one byte past the limit.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from collections.abc import Iterator
from pathlib import Path

__all__ = ["MAX_FILE_BYTES", "UnreadableFile", "UnwritableFile", "read_regular_file", "output_ready"]

MAX_FILE_BYTES = 64 * 1024 * 1024
"""Largest file read: generous for a configuration (a 20 MB one loads) and for
the largest vendor DBC files, small enough that a mistake cannot eat memory."""

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class UnreadableFile(Exception):
    """A file that :func:`read_regular_file` refuses or cannot read.

    ``reason`` is one line, "expected ..., found ..." where it can be;
    ``missing`` is true when there is nothing at the path, so a caller can say
    what it expected there.
    """

    def __init__(self, reason: str, *, missing: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.missing = missing


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "a special file"


def _mib(size: int) -> str:
    return f"{size / (1024 * 1024):.1f} MiB"


def _refuse_unless_regular(mode: int) -> None:
    if not stat.S_ISREG(mode):
        raise UnreadableFile(f"expected a regular file, found {_kind(mode)}")


def _too_large(limit: int, found: str) -> UnreadableFile:
    return UnreadableFile(f"expected a file of at most {_mib(limit)}, found {found}")


def read_regular_file(path: str | Path, *, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the regular file at ``path``; :class:`UnreadableFile` if
    nothing is there, it is not a regular file (directory, FIFO, device,
    socket), it holds more than ``limit`` bytes, or it cannot be read."""
    try:
        _refuse_unless_regular(os.stat(path).st_mode)  # look without opening
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise UnreadableFile("found nothing at this path", missing=True) from None
    except NotADirectoryError:  # a path through a regular file: a/b where a is a file
        raise UnreadableFile("found nothing at this path (a part of it is not a directory)",
                             missing=True) from None
    except OSError as exc:
        raise UnreadableFile(f"cannot read the file: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        _refuse_unless_regular(info.st_mode)  # what was opened, if the path changed since
        if info.st_size > limit:
            raise _too_large(limit, _mib(info.st_size))
        chunks: list[bytes] = []
        total = 0
        while total <= limit:  # st_size may be 0 (/proc) or stale: read at most limit + 1
            chunk = os.read(fd, min(1 << 20, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:
            raise _too_large(limit, f"more than {_mib(limit)}")
        return b"".join(chunks)
    except OSError as exc:
        raise UnreadableFile(f"cannot read the file: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


class UnwritableFile(Exception):
    """A path :func:`output_ready` refuses to write: ``reason`` is one line."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@contextlib.contextmanager
def output_ready(path: str | os.PathLike[str]) -> Iterator[None]:
    """Say now, before anything starts, whether ``path`` can be written
    without waiting for ever; the writer opens it inside the block.

    Opening a FIFO for writing waits until a process opens it for reading:
    a FIFO nobody reads (``--record``, ``--log-file``, ``replay --csv``,
    ``export-dbc`` given one) would block the command for ever, at a moment
    it cannot say why. So a FIFO is opened here with ``O_NONBLOCK``, which
    fails at once (``ENXIO``) when nobody reads it: :class:`UnwritableFile`.
    When a reader is there, this end stays open until the block ends, so a
    reader that stops at the end of its input (``cat``) does not see one
    before the writer has opened its own. A directory is refused too;
    anything else (a regular file, a missing one, ``/dev/null``, a terminal)
    is the writer's to open."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        yield  # nothing there (or not reachable): the writer creates it, or says why
        return
    if stat.S_ISDIR(mode):
        raise UnwritableFile("expected a file to write, found a directory")
    if not stat.S_ISFIFO(mode):
        yield
        return
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            raise UnwritableFile("a FIFO that no process reads: writing to it would wait for a "
                                 "reader for ever; expected a regular file, or a FIFO whose "
                                 "reader is started first") from None
        raise UnwritableFile(f"cannot write it: {exc.strerror or exc}") from None
    try:
        yield
    finally:
        os.close(fd)
