"""Opening a python-can bus, and checking its arguments before it opens:
the backend's class, the arguments python-can would refuse at open (refused
at config time instead, with a located error), and python-can's own log
records captured while it opens (one line each, never a traceback)."""

from __future__ import annotations

import collections.abc
import contextlib
import enum
import inspect
import logging
import math
import threading
import types
import typing
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import can

from canplug.bus_errors import describe
from canplug.errors import ConfigError, TransportError
from canplug.own_echoes import ECHOING_INTERFACES, DropOwnEchoes

if TYPE_CHECKING:
    from canplug.config_model import SystemSpec

__all__ = ["BusArgumentProblem", "check_bus_arguments", "open_python_can_bus", "cannot_open",
           "filters_pass", "filters_pass_every", "KNOWN_OPTION_TYPES"]


_PYTHON_CAN_LOGGERS: Final = ("can", "seeedbus")
"""The top-level loggers python-can logs through: ``can`` and its children,
and the ``seeedstudio`` backend's own ``seeedbus``."""


class _CanLogCapture(logging.Handler):
    """Takes the records python-can (:data:`_PYTHON_CAN_LOGGERS` and their
    children) logs from a thread that is opening a bus, so they can be folded
    into the open's one error line instead of printing lines of their own.

    Installed on those loggers (with ``propagate`` off) while at least one
    thread captures; a record from any other thread goes on to the root
    logger's handlers as if the capture were not there. Captures nest: a
    record goes to the innermost one of its thread."""

    def __init__(self) -> None:
        super().__init__()
        self._guard = threading.Lock()
        self._takers: dict[int, list[list[logging.LogRecord]]] = {}
        self._propagate: dict[str, bool] = {}

    def emit(self, record: logging.LogRecord) -> None:
        """Keep a capturing thread's record; pass any other on."""
        stack = self._takers.get(record.thread or 0)
        if stack:
            stack[-1].append(record)
        else:
            self._propagate_on(record)

    def _propagate_on(self, record: logging.LogRecord) -> None:
        """Hand ``record`` to the root logger's handlers, as its propagation
        would have (the handlers below, and this one's siblings, had it)."""
        if self._propagate.get(record.name.partition(".")[0], True):
            logging.getLogger().callHandlers(record)

    @contextlib.contextmanager
    def capture(self) -> Iterator[list[logging.LogRecord]]:
        """Capture this thread's python-can records until the block ends; what
        is left in the yielded list then goes on to the root logger's
        handlers, as it would have."""
        me = threading.get_ident()
        records: list[logging.LogRecord] = []
        with self._guard:
            if not self._takers:
                for name in _PYTHON_CAN_LOGGERS:
                    logger = logging.getLogger(name)
                    self._propagate[name] = logger.propagate
                    logger.addHandler(self)
                    logger.propagate = False
            self._takers.setdefault(me, []).append(records)
        try:
            yield records
        finally:
            with self._guard:
                stack = self._takers[me]
                stack.pop()
                if stack:  # an outer capture of this thread takes what is left
                    stack[-1].extend(records)
                    records.clear()
                else:
                    del self._takers[me]
                if not self._takers:
                    for name in _PYTHON_CAN_LOGGERS:
                        logger = logging.getLogger(name)
                        logger.removeHandler(self)
                        logger.propagate = self._propagate[name]
            for record in records:
                self._propagate_on(record)


_CAN_LOG: Final = _CanLogCapture()
"""The one capture of python-can's logger (the logger itself is process-wide)."""


_IMPORT_NOTES: dict[str, list[logging.LogRecord]] = {}
"""The warnings python-can logged while importing an interface's backend
module ("Kvaser canlib is unavailable."): logged once, at import, so kept
beside the import cache: folded into every open failure of that interface,
logged as usual by its first successful open."""


_BUS_LEVEL_KEYS: Final = frozenset({"config_context", "ignore_config", "context", "bustype"})
"""Keyword arguments ``can.Bus`` itself consumes; the backend never sees them."""


def _take_warnings(records: list[logging.LogRecord]) -> list[logging.LogRecord]:
    """Take the warnings and errors out of ``records`` (the rest stays, to be
    logged as usual)."""
    taken = [r for r in records if r.levelno >= logging.WARNING]
    records[:] = [r for r in records if r.levelno < logging.WARNING]
    return taken


def _one_line(record: logging.LogRecord) -> str:
    return " ".join(record.getMessage().split())


def _backend_class(interface: str) -> type[can.BusABC]:
    """python-can's backend class for ``interface``, found through
    python-can's own lookup (:data:`can.interfaces.BACKENDS`, entry points
    included); the warnings the import logs are kept in :data:`_IMPORT_NOTES`.
    Raises what that lookup raises."""
    with _CAN_LOG.capture() as records:
        try:
            return can.interface._get_class_for_interface(interface)
        finally:
            taken = _take_warnings(records)
            if taken:
                _IMPORT_NOTES.setdefault(interface, []).extend(taken)


def open_python_can_bus(
    *, interface: str, channel: str | int, bitrate: int, options: dict[str, Any],
    fd: bool = False, data_bitrate: int | None = None,
) -> can.BusABC:
    """Open a python-can bus; raise :class:`TransportError` naming it on failure.

    ``fd`` and ``data_bitrate`` (CAN FD) are passed as python-can's common
    ``fd=True`` and ``data_bitrate=...`` keyword arguments, and only when set:
    a classic bus is opened exactly as before. Interfaces that want their FD
    bit timing in other terms (pcan: ``f_clock``, ``nom_brp``, ``data_brp``,
    ...) take it from ``options``.

    Any exception of ``can.Bus()`` (a ``TypeError`` for a missing argument, a
    driver's ``NameError``...) becomes that one :class:`TransportError` line;
    the warnings python-can logs while opening (and logged when it imported
    the backend: "Kvaser canlib is unavailable.") are folded into it, so
    nothing else is printed. A successful open logs them as usual."""
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, "bitrate": bitrate}
    if fd:
        kwargs["fd"] = True
        if data_bitrate is not None:
            kwargs["data_bitrate"] = data_bitrate
    kwargs.update(options)
    failure = ""
    with _CAN_LOG.capture() as records:
        try:
            with contextlib.suppress(Exception):  # can.Bus() raises it again, below
                _backend_class(interface)
            bus = can.Bus(**kwargs)
        except Exception as exc:
            failure = describe(exc)
        else:
            records[:0] = _IMPORT_NOTES.pop(interface, [])  # logged as usual, below
            if interface in ECHOING_INTERFACES:  # its own frames come back: not traffic
                return DropOwnEchoes(bus)
            return bus
        # the exception and its traceback are gone here, and with them a half-built
        # bus: its __del__ ("NeousysBus was not properly shut down") logged inside the capture
        said = [_one_line(r) for r in (*_IMPORT_NOTES.get(interface, ()), *_take_warnings(records))]
    # a half-built bus's "was not properly shut down" says nothing the failure does not
    said = [note for note in dict.fromkeys(said)
            if note and note not in failure and not note.endswith("was not properly shut down")]
    tail = f" (python-can: {'; '.join(said)})" if said else ""
    raise cannot_open(interface, channel, failure + tail) from None


def cannot_open(interface: str, channel: str | int, why: str | BaseException) -> TransportError:
    """The one error of a bus that does not open, whoever found it (python-can,
    a bus factory of one's own, an injected ``down`` window covering the
    start): ``cannot open CAN bus interface='...' channel='...': why``."""
    text = why if isinstance(why, str) else describe(why)
    return TransportError(f"cannot open CAN bus interface={interface!r} channel={channel!r}: {text}")


class BusArgumentProblem(NamedTuple):
    """Why a bus configuration cannot open, found without opening it:
    ``key`` is the offending key relative to the bus's configuration
    (``options``, ``options.can_filters[1]``, ``bitrate``), ``message`` says
    what was expected and what was found."""

    key: str
    message: str

    def __str__(self) -> str:
        return f"{self.key}: {self.message}"


def _check_can_filters(filters: object) -> BusArgumentProblem | None:
    """python-can's ``can_filters``: ``None`` or a list of mappings with
    integer ``can_id`` and ``can_mask`` and, optionally, a bool ``extended``
    (python-can reads them for every frame: a bad one raises on each)."""
    if filters is None:
        return None
    if not isinstance(filters, list | tuple):
        return BusArgumentProblem("options.can_filters", "expected a list of filters "
                                  "{can_id: INT, can_mask: INT[, extended: BOOL]}, "
                                  f"found {type(filters).__name__} {filters!r}")
    for index, entry in enumerate(filters):
        key = f"options.can_filters[{index}]"
        if not isinstance(entry, Mapping):
            return BusArgumentProblem(key, "expected a mapping {can_id: INT, can_mask: INT"
                                      f"[, extended: BOOL]}}, found {type(entry).__name__} {entry!r}")
        unknown = sorted(str(k) for k in entry if k not in ("can_id", "can_mask", "extended"))
        if unknown:
            return BusArgumentProblem(f"{key}.{unknown[0]}", "expected only can_id, can_mask and "
                                      f"extended, found {unknown[0]!r}")
        for name in ("can_id", "can_mask"):
            value = entry.get(name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 1 << 29:
                found = "nothing" if name not in entry else f"{value!r}"
                return BusArgumentProblem(f"{key}.{name}", "expected an integer 0..0x1FFFFFFF, "
                                          f"found {found}")
        if "extended" in entry and not isinstance(entry["extended"], bool):
            return BusArgumentProblem(f"{key}.extended", f"expected true or false, found "
                                      f"{entry['extended']!r}")
    return None


KNOWN_OPTION_TYPES: Final[Mapping[str, Any]] = {
    "receive_own_messages": bool, "local_loopback": bool, "preserve_timestamps": bool,
    "ignore_rx_error_frames": bool, "rtscts": bool, "monitor": bool, "log_errors": bool,
    "can_termination": bool, "tcp_tune": bool,
    "rx_queue_size": int, "tty_baudrate": int, "ttyBaudrate": int, "baudrate": int, "port": int,
    "hop_limit": int, "device_id": int | None, "serial": int | None,
    "sleep_after_open": float, "poll_interval": float, "timeout": float,
    "host": str, "app_name": str | None,
}
"""Types of the python-can options canplug knows (python-can's common keyword
arguments and its backends' documented ones), for a backend whose signature
does not say (it takes ``**kwargs``, or gives no annotation)."""


def _type_text(annotation: Any) -> str | None:
    """An annotation in words (``an integer``, ``true or false or null``), or
    ``None`` for one this check cannot judge."""
    if annotation is bool:
        return "true or false"
    if annotation is int:
        return "an integer"
    if annotation is float:
        return "a number"
    if annotation is str:
        return "a string"
    if annotation is type(None):
        return "null"
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        parts = [_type_text(arg) for arg in typing.get_args(annotation)]
        return None if any(p is None for p in parts) else " or ".join(p for p in parts if p)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(annotation))
    if origin in (list, tuple, Sequence, collections.abc.Sequence):
        return "a list"
    if origin in (dict, Mapping, collections.abc.Mapping) or annotation in (dict, Mapping):
        return "a mapping"
    if isinstance(annotation, type) and not issubclass(annotation, enum.Enum):
        return f"a python-can {annotation.__qualname__} object (which YAML cannot give)"
    return None


def _matches(value: Any, annotation: Any) -> bool:
    """Whether ``value`` is of the annotation :func:`_type_text` describes."""
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        return isinstance(value, int) or math.isfinite(value)  # a huge int: no float() of it
    if annotation is str:
        return isinstance(value, str)
    if annotation is type(None):
        return value is None
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, arg) for arg in typing.get_args(annotation))
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if origin in (list, tuple, Sequence, collections.abc.Sequence):
        return isinstance(value, list | tuple)
    if origin in (dict, Mapping, collections.abc.Mapping) or annotation in (dict, Mapping):
        return isinstance(value, Mapping)
    return isinstance(annotation, type) and isinstance(value, annotation)


def _check_option_types(backend: str, params: Mapping[str, inspect.Parameter],
                        given: Mapping[str, Any]) -> BusArgumentProblem | None:
    """Each option of a type the backend's signature (or
    :data:`KNOWN_OPTION_TYPES`) says, of that type: python-can passes it on
    unchecked, and a wrong one ends in a traceback deep inside it
    (``rx_queue_size: big``: ``'>' not supported between 'str' and 'int'``)."""
    for name, value in given.items():
        if name == "can_filters":
            continue  # its own check, in full
        param = params.get(name)
        annotation = param.annotation if param is not None else inspect.Parameter.empty
        if annotation is inspect.Parameter.empty or annotation is Any:
            annotation = KNOWN_OPTION_TYPES.get(name, inspect.Parameter.empty)
        if annotation is inspect.Parameter.empty:
            continue
        if param is not None and param.default is None and value is None:
            continue  # None is the backend's own default
        text = _type_text(annotation)
        if text is None or _matches(value, annotation):
            continue
        key = name if name in ("bitrate", "fd", "data_bitrate") else f"options.{name}"
        return BusArgumentProblem(key, f"expected {text}, as {backend} takes {name}, found "
                                       f"{type(value).__name__} {value!r}")
    return None


def filters_pass(filters: Sequence[Mapping[str, Any]] | None, arbitration_id: int,
                 extended: bool) -> bool:
    """Whether python-can's ``can_filters`` let a frame of this id through,
    as its ``BusABC._matches_filters`` judges it (no filters, or an empty
    list: every frame; an entry with ``extended`` matches only that id kind)."""
    if not filters:
        return True
    for entry in filters:
        if "extended" in entry and bool(entry["extended"]) != extended:
            continue
        if (entry["can_id"] ^ arbitration_id) & entry["can_mask"] == 0:
            return True
    return False


def filters_pass_every(filters: Sequence[Mapping[str, Any]] | None, arbitration_id: int,
                       extended: bool, data_mask: int) -> bool:
    """Whether ``can_filters`` let through every frame of an id whose bits
    ``data_mask`` carry data (any value): one entry matching the other bits
    and ignoring those (judged entry by entry: an id range that only several
    entries cover together is not taken to)."""
    if not filters:
        return True
    for entry in filters:
        if "extended" in entry and bool(entry["extended"]) != extended:
            continue
        mask = entry["can_mask"]
        if mask & data_mask == 0 and (entry["can_id"] ^ arbitration_id) & mask == 0:
            return True
    return False


def check_bus_arguments(interface: str, channel: str | int, bitrate: int,
                        options: Mapping[str, Any], fd: bool = False,
                        data_bitrate: int | None = None) -> BusArgumentProblem | None:
    """Whether python-can's backend for ``interface`` accepts the arguments
    :func:`open_python_can_bus` would give it, found without opening
    anything (for ``canplug check``): ``None`` if it does, or cannot tell,
    else the :class:`BusArgumentProblem`.

    Checks python-can's ``can_filters`` option (see :func:`_check_can_filters`),
    then binds the arguments to the signature of the backend class's
    ``__init__`` (``channel`` positionally, the rest by keyword, as ``can.Bus``
    does): a required argument missing (``socketcand`` without ``host`` and
    ``port``) or a keyword the backend does not take is a problem. A backend
    that cannot even be imported (its driver library is not installed) gives
    ``None``: that is for opening to report, at run time. Arguments a
    python-can configuration file or ``CAN_*`` environment variable adds at
    open time are not seen."""
    problem = _check_can_filters(options.get("can_filters"))
    if problem is not None:
        return problem
    given: dict[str, Any] = {"bitrate": bitrate}
    if fd:
        given["fd"] = True
        if data_bitrate is not None:
            given["data_bitrate"] = data_bitrate
    given.update((k, v) for k, v in options.items() if k not in _BUS_LEVEL_KEYS)
    try:
        cls = _backend_class(interface)
        signature = inspect.signature(cls)
    except Exception:  # not importable here, or no signature to read: a run-time matter
        return None
    params = list(signature.parameters.values())
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        unexpected: list[str] = []
    else:
        names = {p.name for p in params if p.kind is not inspect.Parameter.POSITIONAL_ONLY}
        unexpected = [k for k in given if k not in names]
    positional = [p for p in params if p.kind in (inspect.Parameter.POSITIONAL_ONLY,
                                                  inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    channel_param = positional[0].name if positional else None
    missing = [p.name for p in params
               if p.default is inspect.Parameter.empty and p.name != channel_param
               and p.name not in given
               and p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)]
    backend = f"interface {interface!r} (python-can {cls.__name__})"
    typed = _check_option_types(backend, signature.parameters, given)
    if channel_param is None and not any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params):
        return BusArgumentProblem("channel", f"{backend} takes no channel, found {channel!r}")
    if missing:
        them = "it" if len(missing) == 1 else "them"
        found = ", ".join(sorted(options)) or "none"
        return BusArgumentProblem("options", f"{backend} requires {' and '.join(missing)}: expected "
                                  f"{them} under options, found options: {found}")
    if unexpected:
        key = unexpected[0] if unexpected[0] in ("bitrate", "fd", "data_bitrate") \
            else f"options.{unexpected[0]}"
        accepted = ", ".join(p.name for p in params[1:] if p.kind is not inspect.Parameter.VAR_POSITIONAL)
        return BusArgumentProblem(key, f"{backend} does not take {unexpected[0]!r}; expected one of: "
                                  f"{accepted or 'nothing but the channel'}")
    return typed


def check_bus_specs(spec: SystemSpec) -> None:
    """What python-can's backend would refuse at open, for every bus of a
    configuration (``socketcand`` without host and port, a bad
    ``can_filters``, an option of the wrong type): a
    :class:`~canplug.errors.ConfigError` located at the bus's key."""
    for index, bus in enumerate(spec.bus_specs):
        problem = check_bus_arguments(bus.interface, bus.channel, bus.bitrate, dict(bus.options),
                                      bus.fd, bus.data_bitrate)
        if problem is not None:
            where = f"buses[{index}]" if spec.buses else "bus"
            raise ConfigError(problem.message, key_path=f"{where}.{problem.key}")
