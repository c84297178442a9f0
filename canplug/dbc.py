"""DBC loading through cantools: one parse per file, errors naming the file.

cantools parses the DBC and stays the reference for what a signal means; the
hot path's codecs are compiled from it in :mod:`canplug.codec`.

Files are read as vendors write them: UTF-8 (a BOM allowed) or, failing that,
cp1252 (what CANdb++ writes, and cantools' own default for DBC files), unless
an encoding is given. Only a regular file of bounded size is read
(:mod:`canplug.config_files`). Two messages on one frame id (or with one name) are an
error naming both: cantools would log a warning and keep only the last.
Whatever cantools logs while loading is captured, so the one line canplug
prints is the only output.

A message whose layout is flawed (two signals overlapping, a signal beyond
the message's length: what cantools' strict mode refuses) does not make the
whole file unusable, as files people use have such a message here and
there: the file is loaded as cantools' ``strict=False`` loads it, each
message is then judged alone (:func:`message_flaw`), the flawed ones are
named in one warning (logger ``canplug.dbc``) when the file is first loaded,
and only a device type that uses one is refused
(:func:`~canplug.codec.compile_message`).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import cantools
import cantools.database
from cantools.database.can import Database, Message

from canplug.errors import DbcError
from canplug.config_files import UnreadableFile, read_regular_file

__all__ = ["load_dbc", "message_flaw", "DEFAULT_ENCODINGS"]

DEFAULT_ENCODINGS = ("utf-8-sig", "cp1252")
"""Tried in turn when no encoding is given: UTF-8 (with or without a BOM),
then cp1252."""

_log = logging.getLogger("canplug.dbc")

_LINE = re.compile(r"line (\d+)")
_MESSAGE_LINE = re.compile(r"^[ \t]*BO_[ \t]+(\d+)[ \t]+([A-Za-z0-9_]+)", re.MULTILINE)


def load_dbc(path: Path | str, encoding: str | None = None) -> Database:
    """Load and cache a DBC file; raise :class:`DbcError` naming the file.

    ``encoding`` (a Python codec name, e.g. ``"cp1252"``, ``"latin-1"``)
    decodes the file; by default UTF-8 is tried, then cp1252."""
    return _load_dbc_cached(str(Path(path).resolve()), encoding)


@lru_cache(maxsize=64)
def _load_dbc_cached(path: str, encoding: str | None) -> Database:
    try:
        raw = read_regular_file(path)
    except UnreadableFile as exc:
        if exc.missing:
            raise DbcError(f"DBC file not found: expected a readable file, found nothing at {path}",
                           file=path) from None
        if exc.reason.startswith("expected a regular file"):
            raise DbcError(f"DBC file not found: {exc.reason}", file=path) from None
        raise DbcError(f"cannot read DBC file: {exc.reason}", file=path) from None
    text = _decode(raw, path, encoding)
    with _captured_logging("cantools"):
        try:
            # not strict: a flawed message is judged alone, below, not the whole file
            db = cantools.database.load_string(text, database_format="dbc", strict=False)
        except Exception as exc:  # cantools raises several unrelated types for bad files
            detail = " ".join(str(exc).split()) or type(exc).__name__
            match = _LINE.search(detail)
            raise DbcError(f"invalid DBC: {detail}", file=path,
                           line=int(match.group(1)) if match else None) from None
    if not isinstance(db, Database):
        raise DbcError("expected a CAN database, found another kind of database", file=path)
    _refuse_duplicates(db, text, path)
    flawed = [(m.name, flaw) for m in db.messages if (flaw := message_flaw(m)) is not None]
    if flawed:
        shown = "; ".join(f"{name}: {flaw}" for name, flaw in flawed[:5])
        more = f"; ... ({len(flawed)} in all)" if len(flawed) > 5 else ""
        _log.warning("%s: %d message(s) with a flawed layout, left out (a device type that uses "
                     "one is refused): %s%s", path, len(flawed), shown, more)
    return db


def message_flaw(message: Message) -> str | None:
    """What is wrong with ``message``'s layout, as cantools' strict mode says
    it (``The signals a and b are overlapping in message M.``), or ``None``
    for a message whose every signal has bits of its own inside the message
    (each multiplexed frame judged alone)."""
    bits: list[str | None] = [None] * (8 * message.length)
    try:
        message._check_signal_tree(bits, message.signal_tree)  # cantools' own strict check
    except Exception as exc:  # cantools.database.errors.Error, and whatever a layout raises
        return " ".join(str(exc).split()).rstrip(".") or type(exc).__name__
    return None


def _decode(raw: bytes, path: str, encoding: str | None) -> str:
    """The text of a DBC: ``encoding`` if given, else UTF-8 then cp1252."""
    candidates = DEFAULT_ENCODINGS if encoding is None else (encoding,)
    for candidate in candidates:
        try:
            return raw.decode(candidate)
        except LookupError:  # unknown, or not a text encoding ('rot13')
            raise DbcError(f"expected a text encoding (e.g. 'utf-8', 'cp1252'), found "
                           f"{candidate!r}", file=path) from None
        except UnicodeDecodeError as exc:
            failure = exc  # the last candidate's is reported: no candidate read this byte
    names = " or ".join("UTF-8" if c.startswith("utf-8") else c for c in candidates)
    line = raw[: failure.start].count(b"\n") + 1
    raise DbcError(f"expected {names} text, found byte 0x{raw[failure.start]:02x} "
                   f"at offset {failure.start}", file=path, line=line)


def _refuse_duplicates(db: Database, text: str, path: str) -> None:
    """Two messages on one frame id, or with one name: cantools keeps the last
    in its lookup tables (and logs a warning); canplug refuses the file."""
    lines: dict[str, list[int]] = {}  # message name -> lines of its BO_ definitions
    for match in _MESSAGE_LINE.finditer(text):
        lines.setdefault(match.group(2), []).append(text.count("\n", 0, match.start()) + 1)
    by_id: dict[tuple[int, bool], str] = {}
    by_name: set[str] = set()
    for message in db.messages:
        name = message.name
        key = (message.frame_id, bool(message.is_extended_frame))
        found = lines.get(name, [])
        if name in by_name:
            raise DbcError(f"two messages named {name!r}; expected one message per name",
                           file=path, line=found[1] if len(found) > 1 else None)
        by_name.add(name)
        if key in by_id:
            kind = "extended" if key[1] else "standard"
            raise DbcError(
                f"two messages on {kind} frame id 0x{key[0]:x}: {by_id[key]!r} and {name!r}; "
                "expected one message per frame id", file=path, line=found[0] if found else None)
        by_id[key] = name


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextmanager
def _captured_logging(name: str) -> Iterator[list[logging.LogRecord]]:
    """Hold what logger ``name`` (and its children) log meanwhile, instead of
    letting it reach stderr: canplug reports a DBC's faults itself, in one line."""
    logger = logging.getLogger(name)
    handler = _Capture()
    propagate = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield handler.records
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate
