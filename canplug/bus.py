"""Transport: :class:`CanBus` over any python-can bus.

It drains received frames without blocking, bounded by a frame count and a
time budget, and hands each to the observer registered for its wire id. Every
received frame lands in exactly one counter (see :class:`BusCounters`). A
handler that cannot decode a frame raises :class:`~canplug.errors.FrameError`;
the frame is counted as malformed and skipped, never raised into the control
loop. Whatever the python-can driver raises (an ``Exception`` of any type) is
counted and reported too, never raised.
"""

from __future__ import annotations

import contextlib
import errno
import inspect
import logging
import threading
from collections import deque
from collections.abc import Callable, Hashable, Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import Any, Final, NamedTuple, Protocol

import can

from canplug.clock import Clock
from canplug.codec import CAN_FD_LENGTHS
from canplug.echo import ECHOING_INTERFACES, DropOwnEchoes
from canplug.errors import FrameError, TransportError

__all__ = ["RxHandler", "Tap", "BusArgumentProblem", "BusCounters", "BusEvent", "CanBus", "Reopen",
           "CAN_FD_LENGTHS", "CLOCK_STEP_S", "CoalesceKey", "FlushKey", "FdFrameBits", "check_bus_arguments", "fd_frame_bits", "fd_length",
           "frame_bit_times", "frame_bits", "frame_time_ns", "is_fatal", "is_transient",
           "open_python_can_bus", "route_key"]

Tap = Callable[[can.Message, bool], None]
"""Told of each frame a :class:`CanBus` received (``False``) or sent (``True``)."""

class RxHandler(Protocol):
    """Called with a received frame and the drain time (ns); returns ``False``
    if the frame is for no known device (counted as ``unknown_id``).
    ``skipped`` is how many older frames of the same kind (wire id, node and
    coalescing key) a coalescing drain found behind this one and did not hand
    over: they arrived, and answer what they answer, but their values are
    superseded. It is passed only when not 0, so a handler of two arguments
    serves a bus that does not coalesce."""

    def __call__(self, msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
        """Take one frame; see the class docstring."""
        ...

_EXTENDED_FLAG = 1 << 29

_Pending = dict[Hashable, tuple[RxHandler, can.Message, Hashable, int]]
"""A coalescing drain's kept frames: per slot (wire id and coalescing key)
the handler, the newest frame, its flush key, and how many it superseded."""

_log = logging.getLogger(__name__)  # bus lost, reopened, reopen failed: never per frame


CLOCK_STEP_S = 1.0
"""A frame stamped this much before the newest one taken is not "out of
order" (no receive path reorders by a second) but a step of the stamping
clock: SocketCAN stamps with the wall clock, which NTP or a user may step, and
one frame stamped far in the future must not make every later one look old.
It is taken as the newest (and its device counts it in ``timestamp_steps``)."""

CoalesceKey = Callable[[bytes | bytearray], Hashable]
"""What tells apart, by their payload, the frames of one wire id that a
coalescing drain keeps one of each (the node id of a payload-routed reply,
the multiplexer value that says which stream a frame feeds); raising means
the frame is not coalesced (handed over alone)."""

FlushKey = Callable[[bytes | bytearray], Hashable]
"""A function of a frame's payload (its fault signals' raw bits) that, when
it differs between a frame a coalescing drain keeps and a newer frame of the
same kind, makes the drain hand the kept frame over first rather than drop
it: a fault that came and went within one drain is still seen."""


def route_key(arbitration_id: int, extended: bool) -> int:
    """Dictionary key of a wire id: standard and extended ids never collide."""
    return arbitration_id | _EXTENDED_FLAG if extended else arbitration_id


@dataclass(slots=True)
class BusCounters:
    """Per-bus counters.

    Every frame the driver hands over lands in exactly one counter:

    - a frame the bus's filters (python-can's ``can_filters``) reject, when
      the driver left the filtering to software, counts in ``filtered`` only
      (not in ``rx``, not in ``wire_bits``): ``rx`` is what the filters let
      through, the same whether the driver, the kernel or canplug filtered;
    - every other frame counts in ``rx`` and in exactly one of ``decoded``,
      ``unknown_id``, ``malformed``, ``error_frames``, ``remote``,
      ``dispatch_errors``, ``coalesced`` (a frame a drain found older than
      another of its wire id and node, so not decoded: see
      :meth:`CanBus.poll_rx`); ``rx`` is their sum.

    ``rx_errors`` counts failed receive calls (no frame), ``rx_thread_errors``
    exceptions the receive thread caught outside those paths (it goes on)."""

    rx: int = 0
    decoded: int = 0
    unknown_id: int = 0
    malformed: int = 0
    error_frames: int = 0
    remote: int = 0
    dispatch_errors: int = 0
    coalesced: int = 0
    filtered: int = 0
    rx_errors: int = 0
    rx_thread_errors: int = 0
    tx: int = 0
    tx_errors: int = 0
    tx_retries: int = 0
    reopens: int = 0
    reopen_failures: int = 0
    wire_bits: float = 0
    """Nominal (unstuffed) bits of every frame received or sent, in nominal
    bit times: the data phase of a CAN FD frame sent with a bitrate switch
    counts ``bitrate / data_bitrate`` per bit (see :func:`frame_bit_times`),
    so the sum divided by the bitrate is the bus time used. An integer on a
    classic bus."""

    def as_dict(self) -> dict[str, float]:
        """The counters as a plain dict (for snapshots)."""
        return asdict(self)


def frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = False) -> int:
    """Bits on the wire for one classic CAN data frame, interframe space included:
    ``g + 8n + 13``, plus ``floor((g + 8n - 1) / 4)`` stuff bits in the worst case
    (Davis et al.), ``g = 34`` for 11-bit ids and ``54`` for 29-bit ids.
    CAN FD frames: :func:`fd_frame_bits`, :func:`frame_bit_times`."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {data_bytes}")
    g = 54 if extended else 34
    bits = g + 8 * data_bytes + 13
    if worst_case:
        bits += (g + 8 * data_bytes - 1) // 4
    return bits


class FdFrameBits(NamedTuple):
    """The bits of one CAN FD frame, by the rate they go at: ``arbitration``
    at the nominal bitrate, ``data`` at the data bitrate when the frame
    switches bitrate (BRS), else also at the nominal bitrate."""

    arbitration: int
    data: int


def fd_frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = False) -> FdFrameBits:
    """Bits on the wire for one CAN FD data frame (ISO 11898-1:2015),
    interframe space included, split by bitrate phase.

    Arbitration phase: ``A + 13`` bits, ``A = 17`` for 11-bit ids (SOF, 11 id
    bits, RRS, IDE, FDF, res, BRS) or ``36`` for 29-bit ids (SOF, 11, SRR, IDE,
    18, RRS, FDF, res, BRS), and 13 = CRC delimiter, ACK slot, ACK delimiter,
    7 EOF, 3 IFS; BRS and the CRC delimiter are counted at the nominal rate,
    the conservative side. Data phase: ESI 1 + DLC 4 + ``8n`` + stuff count 4
    + CRC (17 bits for ``n <= 16``, else 21) + its fixed stuff bits (6 for
    CRC-17, 7 for CRC-21). In the worst case of dynamic bit stuffing (SOF to
    the end of the data field) the arbitration phase gains
    ``floor((A - 1) / 4)`` bits and the data phase
    ``floor((A + 5 + 8n - 1) / 4) - floor((A - 1) / 4)``.

    An 11-bit id, 64-byte frame: 30 + 549 bits, worst case 34 + 678.
    Raises :class:`ValueError` unless ``data_bytes`` is in :data:`CAN_FD_LENGTHS`.
    """
    if data_bytes not in CAN_FD_LENGTHS:
        raise ValueError(f"CAN FD carries {', '.join(map(str, CAN_FD_LENGTHS))} data bytes, "
                         f"got {data_bytes}")
    a = 36 if extended else 17
    crc, fixed_stuff = (17, 6) if data_bytes <= 16 else (21, 7)
    arbitration = a + 13
    data = 1 + 4 + 8 * data_bytes + 4 + crc + fixed_stuff
    if worst_case:
        arbitration_stuff = (a - 1) // 4
        arbitration += arbitration_stuff
        data += (a + 5 + 8 * data_bytes - 1) // 4 - arbitration_stuff
    return FdFrameBits(arbitration, data)


def fd_length(dlc: int) -> int:
    """The CAN FD payload size that carries ``dlc`` bytes: the next size in
    :data:`CAN_FD_LENGTHS` (a driver pads a 10-byte payload to 12), at most 64."""
    for size in CAN_FD_LENGTHS:
        if size >= dlc:
            return size
    return 64


def _check_rates(bitrate: int | None, data_bitrate: int | None) -> None:
    if bitrate is not None and bitrate <= 0:
        raise ValueError(f"expected a bitrate > 0, got {bitrate}")
    if data_bitrate is not None:
        if data_bitrate <= 0:
            raise ValueError(f"expected a data bitrate > 0, got {data_bitrate}")
        if bitrate is None:
            raise ValueError("a data bitrate needs the (nominal) bitrate beside it")


def frame_bit_times(data_bytes: int, *, extended: bool = False, worst_case: bool = False,
                    fd: bool = False, bitrate: int | None = None,
                    data_bitrate: int | None = None) -> float:
    """Length of one data frame in nominal bit times (bits at ``bitrate``),
    interframe space included: what a frame costs of a bus's time, in the
    unit of the bus budget's bits/s.

    A classic frame is :func:`frame_bits`. A CAN FD frame (``fd``) is
    ``arbitration + data * bitrate / data_bitrate`` (:func:`fd_frame_bits`)
    when it switches bitrate (``data_bitrate`` given, with ``bitrate``), else
    ``arbitration + data``. At 1 / 5 Mbit/s an 11-bit id, 64-byte frame is
    ``30 + 549 / 5 = 139.8`` (worst case ``34 + 678 / 5 = 169.6``).
    """
    if not fd:
        return frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    _check_rates(bitrate, data_bitrate)
    arbitration, data = fd_frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    if data_bitrate is None or bitrate is None:
        return arbitration + data
    # one division of integers: correctly rounded (139.8, not 139.79999999999998)
    return (arbitration * data_bitrate + data * bitrate) / data_bitrate


def frame_time_ns(data_bytes: int, *, bitrate: int, extended: bool = False, worst_case: bool = False,
                  fd: bool = False, data_bitrate: int | None = None) -> float:
    """Wire time of one data frame in nanoseconds, interframe space included,
    at ``bitrate`` bit/s; a CAN FD frame (``fd``) that switches bitrate sends
    its data phase at ``data_bitrate`` (see :func:`fd_frame_bits`). An 11-bit
    id, 64-byte FD frame at 1 / 5 Mbit/s takes 30 + 109.8 = 139.8 µs."""
    _check_rates(bitrate, data_bitrate)
    if not fd:
        return frame_bits(data_bytes, extended=extended, worst_case=worst_case) * 10**9 / bitrate
    arbitration, data = fd_frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    data_rate = bitrate if data_bitrate is None else data_bitrate
    return (arbitration * data_rate + data * bitrate) * 10**9 / (bitrate * data_rate)


def _wire_bits(msg: can.Message, bitrate: int | None = None, data_bitrate: int | None = None) -> float:
    """Nominal bit times of a sent or received frame (:func:`frame_bit_times`):
    an FD frame by its padded payload size, its data phase at ``data_bitrate``
    if it switches bitrate and the bus has one."""
    # a remote frame's DLC asks for data; the frame itself carries none
    if msg.is_remote_frame or msg.is_error_frame:
        return frame_bits(0, extended=msg.is_extended_id)
    if msg.is_fd:
        switch = msg.bitrate_switch and data_bitrate is not None and bitrate is not None
        return frame_bit_times(fd_length(msg.dlc), extended=msg.is_extended_id, fd=True,
                               bitrate=bitrate, data_bitrate=data_bitrate if switch else None)
    return frame_bits(min(msg.dlc, 8), extended=msg.is_extended_id)


_FATAL_ERRNOS = frozenset({errno.EBADF, errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EPIPE})
_FATAL_WORDS = ("closed", "shut down", "shutdown", "not open", "no such device", "network is down")
_TRANSIENT_WORDS = ("buffer full", "no buffer space", "enobufs", "timed out", "timeout", "busy")


def _error_code(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code if isinstance(code, int) else None


def is_transient(exc: BaseException) -> bool:
    """A send error worth retrying: the TX queue is full or the send timed out
    (SocketCAN's ENOBUFS, python-can's CanTimeoutError, "transmit buffer full")."""
    if isinstance(exc, can.CanTimeoutError | TimeoutError):
        return True
    if not isinstance(exc, can.CanError | OSError | ValueError):
        return False  # a driver bug ("unexpected keyword argument 'timeout'") is not worth retrying
    if _error_code(exc) in (errno.ENOBUFS, errno.EAGAIN, errno.EBUSY):
        return True
    return any(word in str(exc).lower() for word in _TRANSIENT_WORDS)


def is_fatal(exc: BaseException) -> bool:
    """An error that means the bus is gone (closed, adapter unplugged, interface down)."""
    if _error_code(exc) in _FATAL_ERRNOS:
        return True
    return any(word in str(exc).lower() for word in _FATAL_WORDS)


@dataclass(frozen=True, slots=True)
class BusEvent:
    """Something that happened to a bus: ``bus_down``, ``bus_up``,
    ``reopen_failed``, ``bus_state``, ``error_frame``."""

    t_ns: int
    kind: str
    detail: str

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {"t_ns": self.t_ns, "kind": self.kind, "detail": self.detail}


Reopen = Callable[[], can.BusABC]
"""Opens the python-can bus again after it was lost."""


def _describe(exc: BaseException) -> str:
    """An exception as error text: python-can's and the OS's errors by their
    own words, anything else (a driver bug: ``KeyError``, ``TypeError``, ...)
    with its type name first, so the text says what kind of fault it was."""
    text = " ".join(str(exc).split())  # one line, whatever the driver put in it
    if isinstance(exc, can.CanError | OSError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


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
            failure = _describe(exc)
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
    raise TransportError(
        f"cannot open CAN bus interface={interface!r} channel={channel!r}: {failure}{tail}"
    ) from None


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
    return None


_REJECTED: Final = can.Message(arbitration_id=0)
"""What :meth:`CanBus._receive` returns for a frame the bus's filters rejected."""


def _reads_recv_internal(bus: can.BusABC) -> bool:
    """Whether :class:`CanBus` may read ``bus`` through ``_recv_internal``:
    only when its class keeps :meth:`can.BusABC.recv`, which is nothing but
    that call, the software filter and a timeout loop. A bus that overrides
    ``recv`` (a legacy backend, :class:`can.ThreadSafeBus` and its lock) is
    read through its ``recv``."""
    return getattr(type(bus), "recv", None) is can.BusABC.recv


def _reads_frames_only(bus: can.BusABC) -> bool:
    """Whether ``bus``'s ``send`` only reads the frame it is given: copies or
    packs it before returning, never writes to it nor keeps it. Such a bus is
    handed frames whose ``data`` is immutable ``bytes`` (python-can's
    ``virtual`` bus deep-copies every frame it sends, and a ``bytes`` payload
    copies in a third of the time of a ``bytearray``) and, cycle after cycle,
    the same frame object per command. Another backend (``gs_usb`` pads the
    payload in place, ``ixxat`` wraps it in a writable buffer, an unknown one
    may keep it) gets a ``bytearray`` as python-can makes, in a new frame."""
    return type(bus).__name__ in _BYTES_PAYLOAD_BACKENDS


_BYTES_PAYLOAD_BACKENDS: Final = frozenset({
    "VirtualBus",       # deepcopy(msg.data)
    "SocketcanBus",     # bytes(msg.data) into the packed frame
    "PcanBus",          # slice assignment into the ctypes message
    "slcanBus",         # msg.data.hex()
    "UdpMulticastBus",  # msgpack packs bytes
    "KvaserBus",        # ArrayConstructor(*msg.data)
})


class CanBus:
    """One CAN bus: non-blocking drain, observers keyed by wire id, send with timeout.

    ``last_error`` holds the text of the newest transport or dispatch error.
    ``rx_healthy`` / ``tx_healthy`` say whether the newest receive / send
    succeeded (and, for ``rx_healthy``, that no receive thread died); the bus
    is ``healthy`` when both did.

    Nothing the python-can bus raises (any ``Exception``: a ``CanError``, an
    ``OSError``, or a driver's ``KeyError``, ``TypeError``, ``AttributeError``)
    leaves :meth:`send`, :meth:`poll_rx`, :meth:`maintain` or :meth:`close`:
    it is counted and named in ``last_error``.
    """

    def __init__(self, bus: can.BusABC, *, name: str, clock: Clock, reopen: Reopen | None = None,
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 5.0,
                 bitrate: int | None = None, data_bitrate: int | None = None,
                 coalesce: bool = False) -> None:
        self.name = name
        self.bitrate = bitrate
        """Nominal bitrate (bit/s), if known: with :attr:`data_bitrate`, how
        ``wire_bits`` counts the data phase of CAN FD frames that switch bitrate."""
        self.data_bitrate = data_bitrate
        """CAN FD data-phase bitrate (bit/s), if any."""
        self.counters = BusCounters()
        self.last_error: str | None = None
        self.tx_healthy = True
        self.up = True
        self.rx_thread_error: str | None = None
        """Why the receive thread ended, if it ended other than by
        :meth:`stop_rx_thread` (``rx_healthy`` is then ``False`` until a new
        thread starts)."""
        self.events: deque[BusEvent] = deque(maxlen=64)
        self._rx_ok = True
        self._bus: can.BusABC | None = bus
        self._internal = _reads_recv_internal(bus)
        self._reads_only = _reads_frames_only(bus)
        self._clock = clock
        self._observers: dict[int, tuple[RxHandler, CoalesceKey | bool, FlushKey | None]] = {}
        self.coalesce = coalesce
        """Whether :meth:`poll_rx` keeps only the newest frame per wire id (and
        per node on a payload-routed id) of one drain; see :meth:`add_observer`."""
        self._bits: dict[tuple[bool, int, bool, bool, bool], float] = {}
        self.drained = True
        """Whether the last :meth:`poll_rx` found the queue empty (else its
        frame count or time budget ended it, with frames maybe still waiting)."""
        self._reopen = reopen
        self._backoff_initial_ns = round(backoff_initial_s * 1e9)
        self._backoff_max_ns = round(backoff_max_s * 1e9)
        self._backoff_ns = self._backoff_initial_ns
        self._next_attempt_ns = 0
        self._state: can.BusState | None = None
        self._state_failing = False
        self.lock = threading.RLock()
        """Held while an observer runs; hold it to read what observers write."""
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._next_state_check_ns = 0
        self._rx_error_run = 0
        self.tap: Tap | None = None
        """Told of every frame this bus receives (``False``: each frame counted
        in ``rx``, whatever its outcome, coalesced ones too; not those its
        filters rejected) and of every frame it sent (``True``: after ``send``
        succeeded), from the thread that received or sent it (a recorder:
        :mod:`canplug.recording`). It must be quick and not block; what it
        raises is counted in ``tap_errors``, never raised. ``None`` (the
        default) costs one attribute test per frame."""
        self.tap_errors = 0

    @property
    def reads_frames_only(self) -> bool:
        """Whether the python-can bus underneath only reads the frames it
        sends (see :func:`_reads_frames_only`): they may then be reused."""
        return self._reads_only

    @property
    def rx_healthy(self) -> bool:
        """Whether the newest receive succeeded and no receive thread died."""
        return self._rx_ok and self.rx_thread_error is None

    @property
    def healthy(self) -> bool:
        """Whether the bus is up and its newest receive and send both succeeded."""
        return self.up and self.rx_healthy and self.tx_healthy

    def _event(self, kind: str, detail: str) -> None:
        self.events.append(BusEvent(self._clock.now_ns(), kind, detail))

    def _lost(self, detail: str) -> None:
        """The bus is gone: close what is left and plan a reopen."""
        if not self.up:
            return
        self.up = False
        self._rx_ok = self.tx_healthy = False
        self._event("bus_down", detail)
        self._close_quietly()
        self.last_error = detail  # why it is lost, not what closing the rest said
        self._backoff_ns = self._backoff_initial_ns
        self._next_attempt_ns = self._clock.now_ns() + self._backoff_ns
        _log.warning("bus %s lost: %s", self.name, detail if self._reopen is None else
                     f"{detail}; reopening in {self._backoff_ns / 1e9:g} s")

    def _close_quietly(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # it is gone already; nothing more to release, but say so
                self.last_error = f"shutdown failed: {_describe(exc)}"
                self._event("shutdown_failed", self.last_error)

    def maintain(self) -> None:
        """Reopen a lost bus when its backoff has passed (exponential, capped),
        and note bus-state changes (error active / passive / bus off) as events.
        Called by :meth:`poll_rx`; cheap when nothing is due."""
        now = self._clock.now_ns()
        if not self.up:
            if self._reopen is None or now < self._next_attempt_ns:
                return
            try:
                bus = self._reopen()
            except Exception as exc:
                self.counters.reopen_failures += 1
                self._backoff_ns = min(2 * self._backoff_ns, self._backoff_max_ns)
                self._next_attempt_ns = now + self._backoff_ns
                self._event("reopen_failed", f"{_describe(exc)}; next try in {self._backoff_ns / 1e9:g} s")
                _log.warning("bus %s: reopen failed: %s; next try in %g s", self.name, _describe(exc),
                             self._backoff_ns / 1e9)
                return
            self._bus = bus
            self._internal = _reads_recv_internal(bus)
            self._reads_only = _reads_frames_only(bus)
            self.up = True
            self._rx_ok = self.tx_healthy = True
            self.counters.reopens += 1
            self._rx_error_run = 0
            self._event("bus_up", "reopened")
            _log.warning("bus %s reopened (reopen %d)", self.name, self.counters.reopens)
            return
        if now >= self._next_state_check_ns and self._bus is not None:
            self._next_state_check_ns = now + 100_000_000  # some drivers make this a query
            try:
                state = self._bus.state
            except NotImplementedError:
                return  # a driver that cannot tell
            except Exception as exc:
                self.last_error = f"bus state query failed: {_describe(exc)}"
                if not self._state_failing:  # one event per run of failures, not one per query
                    self._event("bus_state_failed", self.last_error)
                self._state_failing = True
                return
            self._state_failing = False
            if state != self._state:
                if self._state is not None:
                    self._event("bus_state", getattr(state, "name", repr(state)))
                self._state = state

    @property
    def raw(self) -> can.BusABC | None:
        """The python-can bus underneath (``None`` while the bus is lost)."""
        return self._bus

    def add_observer(self, arbitration_id: int, extended: bool, handler: RxHandler, *,
                     coalesce: CoalesceKey | bool = True, flush: FlushKey | None = None) -> None:
        """Route frames with this wire id to ``handler``; one handler per id.

        ``coalesce`` says how a drain with :attr:`coalesce` on may keep only
        the newest of several frames on this id: ``True`` by the id alone, a
        function of the frame's payload (the node id of a payload-routed
        reply, the multiplexer value of a frame) to keep the newest per its
        value, ``False`` never (every frame is handed over). ``flush``: a
        :data:`FlushKey`; a kept frame whose key differs from a newer one's is
        handed over, in order, instead of being dropped."""
        key = route_key(arbitration_id, extended)
        if key in self._observers:
            raise ValueError(f"bus {self.name}: wire id 0x{arbitration_id:X} already has an observer")
        self._observers[key] = (handler, coalesce, flush)

    def poll_rx(self, max_frames: int, time_budget_ns: int) -> int:
        """Drain up to ``max_frames`` frames or until ``time_budget_ns`` has passed,
        whichever comes first, without waiting for new frames. Returns the count.

        Frames the bus's filters reject (counted in ``filtered``) do not end
        the drain and do not count toward ``max_frames``: the time budget
        bounds them.

        With :attr:`coalesce`, of the frames one drain finds on one wire id
        (one node of a payload-routed id), only the newest is decoded: the
        others are counted in ``coalesced`` (newest by timestamp when both are
        stamped, else the later to arrive). A backlog then costs one decode
        per id, and the state taken is the newest, as frame by frame."""
        self.maintain()
        clock = self._clock
        start = clock.now_ns()
        count = 0
        receive = self._receive
        take = self._take
        pending: _Pending | None = {} if self.coalesce else None
        self.drained = False
        bus = self._bus
        # The common case read without a call of our own per frame: the
        # backend's _recv_internal, no software filter to apply.
        fast = self._internal and self.up and bus is not None and bus.filters is None
        recv_internal = bus._recv_internal if fast and bus is not None else None
        received = False
        with self.lock:  # once per drain: observers and counters are the receive path's
            while count < max_frames:
                if recv_internal is not None:
                    try:
                        msg = recv_internal(0.0)[0]
                    except Exception as exc:
                        msg = self._receive_failed(exc)
                        recv_internal = None  # the rest of this drain the careful way
                    else:
                        if not received:  # a receive succeeded: any run of errors ended
                            received = True
                            self._rx_ok = True
                            self._rx_error_run = 0
                else:
                    msg = receive(0.0)
                if msg is None:
                    self.drained = True
                    break
                if msg is not _REJECTED:
                    count += 1
                    take(msg, pending)
                # judged after the handler ran: a slow handler ends the drain
                if clock.now_ns() - start >= time_budget_ns:
                    break
            if pending:
                now = clock.now_ns()
                dispatch = self._dispatch
                for handler, msg, _, skipped in pending.values():
                    dispatch(handler, msg, now, skipped)
        return count

    def _receive(self, timeout_s: float) -> can.Message | None:
        """One frame (waiting up to ``timeout_s``), :data:`_REJECTED` for a
        frame the bus's filters rejected (counted), or ``None`` when there is
        none; errors are counted, and three in a row, or a fatal one, lose
        the bus.

        python-can's ``recv(0)`` returns ``None`` for a frame its software
        filter rejects, the same as for an empty queue, so a drain would stop
        at the first one. So the backend's ``_recv_internal`` (the call
        python-can documents for backends to implement, and ``recv`` makes)
        is called here directly, and the filter applied as ``recv`` does
        when the backend did not filter."""
        bus = self._bus
        if not self.up or bus is None:
            return None
        try:
            if self._internal:
                try:
                    msg, filtered = bus._recv_internal(timeout=timeout_s)
                except NotImplementedError:
                    self._internal = False  # a backend with only its own recv()
                    msg = bus.recv(timeout=timeout_s)
                else:
                    if msg is not None and not filtered and not bus._matches_filters(msg):
                        self.counters.filtered += 1
                        msg = _REJECTED
            else:
                msg = bus.recv(timeout=timeout_s)
        except Exception as exc:  # whatever the driver raises: counted, never raised
            self._count_rx_error(exc)
            return None
        self._rx_ok = True
        self._rx_error_run = 0
        return msg

    def _receive_failed(self, exc: Exception) -> can.Message | None:
        """After the drain's own ``_recv_internal`` call raised ``exc``: a
        backend with only its own ``recv`` is read through it from now on
        (what :meth:`_receive` gives); another error is counted."""
        if isinstance(exc, NotImplementedError):
            self._internal = False
            return self._receive(0.0)
        self._count_rx_error(exc)
        return None

    def _count_rx_error(self, exc: Exception) -> None:
        """Count a failed receive; three in a row, or a fatal one, lose the bus."""
        self.counters.rx_errors += 1
        self._rx_ok = False
        self.last_error = f"receive failed: {_describe(exc)}"
        self._rx_error_run += 1
        if is_fatal(exc) or self._rx_error_run >= 3:
            self._lost(self.last_error)

    def _frame_bits(self, msg: can.Message) -> float:
        """:func:`_wire_bits` of a frame, looked up by its shape (computed once per shape)."""
        shape = (msg.is_remote_frame or msg.is_error_frame, msg.dlc, msg.is_extended_id, msg.is_fd,
                 msg.bitrate_switch)
        bits = self._bits.get(shape)
        if bits is None:
            bits = self._bits[shape] = _wire_bits(msg, self.bitrate, self.data_bitrate)
        return bits

    def _tell_tap(self, msg: can.Message, sent: bool) -> None:
        tap = self.tap
        if tap is None:
            return
        try:
            tap(msg, sent)
        except Exception as exc:  # a recorder's fault must not reach the loop
            self.tap_errors += 1
            self.last_error = f"tap raised {_describe(exc)}"

    def _take(self, msg: can.Message, pending: _Pending | None = None) -> None:
        """Count one received frame and hand it to its observer (or, coalescing,
        keep it as the newest of its id); the caller holds :attr:`lock`."""
        if self.tap is not None:
            self._tell_tap(msg, False)
        counters = self.counters
        counters.rx += 1
        try:
            remote, error = msg.is_remote_frame, msg.is_error_frame
            extended = msg.is_extended_id
            shape = (remote or error, msg.dlc, extended, msg.is_fd, msg.bitrate_switch)
            bits = self._bits.get(shape)
            counters.wire_bits += self._frame_bits(msg) if bits is None else bits
            key = msg.arbitration_id | _EXTENDED_FLAG if extended else msg.arbitration_id
        except Exception as exc:  # not a frame python-can could have made: a driver bug
            counters.malformed += 1
            self.last_error = f"unreadable frame from the driver: {_describe(exc)}"
            return
        if error:
            counters.error_frames += 1
            self._event("error_frame", f"0x{msg.arbitration_id:X} {bytes(msg.data).hex()}")
            return
        if remote:
            counters.remote += 1
            return
        route = self._observers.get(key)
        if route is None:
            counters.unknown_id += 1
            return
        handler, by, flush = route
        if pending is None or by is False:
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        slot: Hashable = key
        token: Hashable = None
        try:
            if by is not True:
                slot = (key, by(msg.data))
            if flush is not None:
                token = flush(msg.data)
        except Exception:  # a frame the node cannot be told from: dispatched, judged there
            self._dispatch(handler, msg, self._clock.now_ns())
            return
        kept = pending.get(slot)
        if kept is None:
            pending[slot] = (handler, msg, token, 0)
            return
        if kept[2] != token:  # its fault bits differ: the kept frame is seen first, in order
            self._dispatch(kept[0], kept[1], self._clock.now_ns(), kept[3])
            pending[slot] = (handler, msg, token, 0)
            return
        counters.coalesced += 1
        stamp, before = msg.timestamp, kept[1].timestamp
        if stamp and before and 0 < before - stamp <= CLOCK_STEP_S:
            # reordered on its way in: the one kept is the newer
            pending[slot] = (handler, kept[1], token, kept[3] + 1)
            return
        pending[slot] = (handler, msg, token, kept[3] + 1)

    # ---- RX thread mode ---------------------------------------------------
    def start_rx_thread(self) -> None:
        """Receive from a background thread instead of :meth:`poll_rx`: it
        blocks in ``recv`` (releasing the GIL), hands every frame to its
        observer under :attr:`lock`, and reopens a lost bus. Hold the lock to
        read what the observers write.

        The thread does not die of a fault: an exception in one of its
        rounds is counted (``rx_thread_errors``), named in ``last_error`` and
        an ``rx_thread_error`` event, and it goes on. If it ends anyway (a
        ``SystemExit`` from a handler), :attr:`rx_thread_error` says why, an
        ``rx_thread_died`` event is logged and ``rx_healthy`` stays ``False``."""
        if self._rx_thread is not None:
            return
        self._rx_stop.clear()
        self.rx_thread_error = None
        self._rx_thread = threading.Thread(target=self._rx_run, name=f"canplug-rx-{self.name}",
                                           daemon=True)
        self._rx_thread.start()

    def stop_rx_thread(self) -> None:
        """Stop the receive thread, if any, and wait for it."""
        thread, self._rx_thread = self._rx_thread, None
        if thread is not None:
            self._rx_stop.set()
            thread.join()

    @property
    def rx_threaded(self) -> bool:
        """Whether the bus receives from its thread (started, not stopped;
        see :attr:`rx_thread_error` for one that ended on its own)."""
        return self._rx_thread is not None

    def _rx_run(self) -> None:
        try:
            while not self._rx_stop.is_set():
                try:
                    self._rx_round()
                except Exception as exc:  # the thread goes on; the fault is counted and shown
                    self.counters.rx_thread_errors += 1
                    self._rx_ok = False
                    self.last_error = f"receive thread: {_describe(exc)}"
                    self._event("rx_thread_error", self.last_error)
                    self._rx_stop.wait(0.01)  # a fault that repeats must not spin
        except BaseException as exc:  # the thread ends: say so, as nobody else will
            self.rx_thread_error = f"receive thread ended: {_describe(exc)}"
            self.last_error = self.rx_thread_error
            self._event("rx_thread_died", self.rx_thread_error)

    def _rx_round(self) -> None:
        self.maintain()
        if not self.up:
            self._rx_stop.wait(0.01)  # lost: the backoff decides when to try again
            return
        msg = self._receive(0.01)
        if msg is not None and msg is not _REJECTED:
            with self.lock:
                self._take(msg)

    def _dispatch(self, handler: RxHandler, msg: can.Message, now: int, skipped: int = 0) -> None:
        counters = self.counters
        try:
            known = handler(msg, now, skipped) if skipped else handler(msg, now)
        except FrameError as exc:
            counters.malformed += 1
            self.last_error = f"malformed frame 0x{msg.arbitration_id:X}: {exc}"
            return
        except Exception as exc:  # a plugin's conversion bug must not stop the loop
            counters.dispatch_errors += 1
            self.last_error = f"handler for 0x{msg.arbitration_id:X} raised {type(exc).__name__}: {exc}"
            return
        if known:
            counters.decoded += 1
        else:
            counters.unknown_id += 1

    def send(self, msg: can.Message, timeout_s: float) -> bool:
        """Send one frame; return whether the host TX path accepted it.

        A success means the frame entered the host transmit path, not that the
        device applied it. Transient errors (TX queue full, timeout) are
        retried until ``timeout_s`` has passed; then, or on any other error
        (whatever the driver raises, ``RuntimeError`` and ``AttributeError``
        included), the frame is counted as failed, never raised. An error
        that means the bus is gone marks it lost (see :meth:`maintain`).
        """
        bus = self._bus
        if not self.up or bus is None:
            self.counters.tx_errors += 1
            return False
        if not self._reads_only and type(msg.data) is not bytearray:
            msg.data = bytearray(msg.data)  # what this backend may write to
        try:
            bus.send(msg, timeout=timeout_s)
        except Exception as exc:  # the rare path: retries, counting, loss
            return self._send_failed(msg, timeout_s, exc)
        counters = self.counters
        counters.tx += 1
        counters.wire_bits += self._frame_bits(msg)
        self.tx_healthy = True
        if self.tap is not None:
            self._tell_tap(msg, True)
        return True

    def _send_failed(self, msg: can.Message, timeout_s: float, exc: Exception) -> bool:
        """After a first send raised: retry transient errors until the frame's
        timeout (counted from now), else count the failure."""
        clock = self._clock
        deadline = clock.now_ns() + round(timeout_s * 1e9)
        while True:
            now = clock.now_ns()
            if is_transient(exc) and now < deadline:
                self.counters.tx_retries += 1
                clock.sleep_until(min(deadline, now + 50_000))
                bus = self._bus
                if not self.up or bus is None:
                    self.counters.tx_errors += 1
                    return False
                try:
                    bus.send(msg, timeout=max(0.0, (deadline - clock.now_ns()) / 1e9))
                except Exception as again:
                    exc = again
                    continue
                self.counters.tx += 1
                self.counters.wire_bits += self._frame_bits(msg)
                self.tx_healthy = True
                if self.tap is not None:
                    self._tell_tap(msg, True)
                return True
            self.counters.tx_errors += 1
            self.tx_healthy = False
            self.last_error = f"send 0x{msg.arbitration_id:X} failed: {_describe(exc)}"
            if is_fatal(exc):
                self._lost(self.last_error)
            return False

    def close(self) -> None:
        """Stop the receive thread, shut the python-can bus down (idempotent);
        no reopen after this. Never raises what the driver's shutdown raises
        (it is named in ``last_error``)."""
        self._reopen = None
        self.stop_rx_thread()
        self._close_quietly()
