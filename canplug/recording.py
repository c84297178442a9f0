"""Recording: every frame a system receives and sends, to a log file written
by python-can's own writers (``canplug run CONFIG --record FILE``).

The format follows the file's extension (see :data:`RECORD_FORMATS`):
``.blf`` and ``.asc`` (Vector), ``.log`` (candump's ``-l`` format), ``.csv``,
``.trc`` (PEAK), ``.mf4`` (ASAM MDF, needs ``asammdf``), the text formats
also gzipped (``.asc.gz``, ...). No format of canplug's own: outside tools
(python-can's ``can.logconvert``, ``can.player``, ``can.viewer``, cantools,
SavvyCAN, CANalyzer) read the files as they are.

Each frame is written with its timestamp, its direction (python-can's
``Message.is_rx``: received ``True``, sent ``False``) and its bus: the bus's
name in ``Message.channel`` for formats that keep a channel name (``.log``),
the bus's index in the configuration (0, 1, ...) for formats that keep a
channel number (``.asc``, ``.blf``, ``.trc``, ``.mf4``; they write it
1-based). ``.csv`` keeps neither the direction nor the bus: see
:data:`RECORD_FORMATS` and :mod:`canplug.tools.wire_map` for how a reader copes.

Timestamps, by default: a received frame keeps the one its driver gave it
(python-can's ``virtual`` bus and SocketCAN stamp with the wall clock,
``time.time()``) when that is within :data:`OWN_STAMP_TOLERANCE_S` of the
wall clock at the drain; one on the host's monotonic clock
(``time.perf_counter``: canplug's simulator stamps its frames with the time
they were complete on its wire) is kept, moved to the wall clock by the
offset between the two at the drain (so a replay matches replies to
commands on the times the live run had; never before the bus's previous
such frame, by the offset's reading jitter: :data:`MOVED_JITTER_S`); else (a driver stamping on a clock
of its own: a device's uptime; a stamp of 0) it is stamped with
``time.time()`` when it was drained, and counted in
:attr:`RecorderStats.restamped`; a sent frame is stamped with
``time.time()`` when :meth:`CanBus.send` succeeded. So the file has one
clock, the one outside tools expect. ``stamp=`` stamps
every frame with a clock of the caller's instead, when the bus tap sees it
(received frames: when they were drained), as a test under a
:class:`~canplug.clock.FakeClock` needs.

Cost to the control loop: :meth:`Recorder.attach` sets each bus's
:attr:`~canplug.bus.CanBus.tap` to a function that appends one tuple to a
:class:`collections.deque` (thread-safe, no lock). A writer thread wakes
every ``flush_interval_s``, takes what is queued and writes it; it waits in a timed ``Event.wait`` (which releases the
GIL) between rounds, and sleeps briefly between chunks of 16 frames, so the
loop thread never waits for the GIL longer than one chunk takes to write
(tens of µs). The queue is **unbounded**: no frame
is ever dropped; if the writer cannot keep up (a disk slower than the bus),
memory grows instead, and :attr:`RecorderStats.peak_backlog` says by how
much. A write that fails (disk full) stops the writing; the frames not
written are counted in :attr:`RecorderStats.not_written` and named in
:attr:`RecorderStats.error`. Nothing of the recording raises into the loop.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Final, NamedTuple, Protocol

import can

from canplug.errors import ConfigError

if TYPE_CHECKING:
    from canplug.bus import CanBus
    from canplug.system import CanSystem

__all__ = ["FRAME_KINDS", "RECORD_FORMATS", "ROTATING_FORMATS", "LogFormat", "Recorder",
           "RecorderStats", "RotatingLogger", "Stamped", "Tap", "add_tap", "expected_frame_kinds", "log_format",
           "remove_tap"]

_LOG = logging.getLogger("canplug.recording")


FRAME_KINDS: Final = ("remote", "error", "fd")
"""Frames beyond classic data frames, by kind: remote (RTR) frames, error
frames, CAN FD frames."""


class LogFormat(NamedTuple):
    """What a log format keeps of a frame besides id, data and time.

    ``channel``: how it keeps the bus: ``"name"`` (the bus's name, as a
    string), ``"index"`` (a number that reads back as written: 0-based),
    ``"index1"`` (a number that reads back one more than written: python-can's
    TRC reader), or ``None`` (not at all). ``direction``: whether it keeps
    ``is_rx``. ``needs``: the package its python-can writer needs, if any."""

    channel: str | None
    direction: bool
    needs: str | None = None
    holds: frozenset[str] = frozenset(FRAME_KINDS)
    """The frame kinds besides classic data frames it can hold (of
    :data:`FRAME_KINDS`); python-can's writer drops the others, with a
    warning per frame."""


RECORD_FORMATS: Final[dict[str, LogFormat]] = {
    ".asc": LogFormat("index", True),
    ".blf": LogFormat("index", True),
    ".log": LogFormat("name", True),
    ".csv": LogFormat(None, False, holds=frozenset({"remote", "error"})),  # no FD flag in its columns
    ".trc": LogFormat("index1", True, holds=frozenset()),  # python-can's TRC writer: data frames only
    ".mf4": LogFormat("index", True, needs="asammdf"),
}
"""The formats ``--record`` writes, by extension (the text ones, ``.asc``,
``.log``, ``.csv`` and ``.trc``, also gzipped: ``FILE.asc.gz``). python-can
reads them all back (``can.LogReader``)."""

_GZIP_OK: Final = frozenset({".asc", ".log", ".csv", ".trc"})

_READ_ONLY_FORMATS: Final[dict[str, LogFormat]] = {
    ".db": LogFormat(None, False),  # python-can's SqliteWriter keeps neither
}


def log_format(path: str | Path) -> tuple[str, LogFormat | None]:
    """The extension of log ``path`` (``.asc``, ``.asc.gz`` -> ``.asc``) and
    what that format keeps (``None`` for a format canplug does not know,
    such as one a python-can plugin adds: then a reader assumes it keeps the
    direction and a bus given by name or 0-based index)."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if len(suffixes) >= 2 and suffixes[-1] == ".gz":
        suffix = suffixes[-2]
    else:
        suffix = suffixes[-1] if suffixes else ""
    return suffix, RECORD_FORMATS.get(suffix) or _READ_ONLY_FORMATS.get(suffix)


def _check_record_path(path: Path) -> LogFormat:
    """The format of ``path`` if ``--record`` can write it, else a
    :class:`ConfigError` naming what is expected."""
    suffix, fmt = log_format(path)
    gz = path.name.lower().endswith(".gz")
    known = ", ".join(RECORD_FORMATS)
    if suffix not in RECORD_FORMATS or fmt is None or (gz and suffix not in _GZIP_OK):
        found = "".join(path.suffixes[-2:] if gz else path.suffixes[-1:]) or "no extension"
        raise ConfigError(f"{path}: expected a log file name ending in one of {known} (or "
                          f"{', '.join(sorted(_GZIP_OK))} with .gz), found {found}")
    if fmt.needs is not None:
        try:
            __import__(fmt.needs)
        except ImportError:
            raise ConfigError(f"{path}: the {suffix} format needs the package {fmt.needs}, which is "
                              f"not installed: pip install {fmt.needs}") from None
    return fmt


@dataclass
class RecorderStats:
    """What a :class:`Recorder` has done: frames ``queued`` (seen by a tap),
    ``written``, ``backlog`` (queued, not yet written), ``peak_backlog`` (the
    most seen waiting when the writer woke), ``not_written`` (lost to a
    failed write, with ``error``; 0 otherwise: the queue never drops a
    frame), ``restamped`` (received frames whose driver's own stamp was on
    another clock, written with the drain's wall-clock time instead: see the
    module's doc), ``writer_cpu_s``."""

    queued: int = 0
    written: int = 0
    backlog: int = 0
    peak_backlog: int = 0
    not_written: int = 0
    error: str | None = None
    restamped: int = 0
    writer_cpu_s: float = 0.0
    """CPU time the writer thread has used: what recording costs besides the taps."""
    not_held: dict[str, int] = field(default_factory=dict)
    """Frames of a kind the format cannot hold (an error frame in a
    ``.trc``), by kind: counted, not handed to python-can's writer, which
    would drop each with a warning."""

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return dict(vars(self))


OWN_STAMP_TOLERANCE_S: Final = 1.0
"""How far a received frame's own timestamp may be from the wall clock at
the drain, in seconds, and still be written: a frame waits in a receive
queue for milliseconds (a backlog: tens), a stamp on another clock is off by
the clock's whole epoch."""

MOVED_JITTER_S: Final = 0.001
"""How far back a received frame's moved stamp (see the module's doc) may
fall behind its bus's previous one and be taken as the offset's reading
jitter (a preemption between reading the two clocks), so put just after
the previous one: frames a bus received in order stay in order in the file."""

_HEAD: Final = struct.Struct("<dddI???????BB")
"""A queued frame's fixed part: the stamp, the frame's own timestamp, its id,
extended, remote, error, fd, bitrate switch, error state indicator, sent,
its dlc and its bus's index; its data follows. One ``bytes`` per frame: the
garbage collector does not track bytes, so the queue (frames alive for tens
of ms) adds nothing to its collections. Queued as tuples or as the frames
themselves, they were promoted to the older generations and made their
collections, of several ms each, frequent: overruns of the loop."""

_Entry = bytes


def expected_frame_kinds(system: CanSystem) -> dict[str, str]:
    """The kinds of frame (beyond classic data frames) a run of ``system``
    will have, each with why: the remote frames of its remote queries, the
    CAN FD frames of its FD messages."""
    out: dict[str, str] = {}
    remote = [f"{d.name}.{q.name}" for d in system.devices for q in d.queries if q.request is None]
    if remote:
        out["remote"] = f"remote queries {', '.join(remote[:3])}" + (" ..." if len(remote) > 3 else "")
    fd = sorted({d.name for d in system.devices for r in d.routes() if r.fd})
    if fd:
        out["fd"] = f"CAN FD messages of {', '.join(fd[:3])}" + (" ..." if len(fd) > 3 else "")
    return out


def _kind(msg: can.Message) -> str | None:
    """A frame's kind of :data:`FRAME_KINDS`, ``None`` for a classic data frame."""
    if msg.is_error_frame:
        return "error"
    if msg.is_remote_frame:
        return "remote"
    return "fd" if msg.is_fd else None


def _check_kinds(path: Path, fmt: LogFormat, expect: Mapping[str, str]) -> None:
    """Refuse a format that cannot hold a kind of frame the run will have
    (``expect``: kind -> why, such as the remote frames of a query), naming
    the formats that can; an unexpected one (an error frame) is counted."""
    missing = {kind: why for kind, why in expect.items() if kind not in fmt.holds}
    if not missing:
        return
    suffix, _ = log_format(path)
    able = [ext for ext, f in RECORD_FORMATS.items() if set(missing) <= f.holds]
    kinds = "; ".join(f"{kind} frames ({why})" for kind, why in missing.items())
    raise ConfigError(f"{path}: the {suffix} format cannot hold {kinds}: python-can's writer "
                      f"would drop every one; expected a format that holds them: "
                      f"{', '.join(able)}")


class Tap(Protocol):
    """A bus tap: called with each frame the bus received (``sent`` false)
    or sent, and, through a fan-out of several, the wall-clock time the
    fan-out took for all (``wall``) with the host's monotonic time
    (``time.perf_counter``) it took beside it (``mono``: a simulator's
    stamps are moved to the wall clock by the two's offset, the same for
    every recording)."""

    def __call__(self, msg: can.Message, sent: bool, wall: float | None = None,
                 mono: float | None = None, /) -> None: ...



class _Writer(Protocol):
    """What a recorder writes to: a python-can ``MessageWriter`` (or any
    ``Listener`` of the frames, such as a rosbag2 bag)."""

    def on_message_received(self, msg: can.Message) -> None: ...

    def stop(self) -> None: ...


class _Taps:
    """Several taps on one bus (``--record`` and ``--bag``, a command's own
    look at the replies): each called in turn, as the bus's one tap."""

    __slots__ = ("taps",)

    def __init__(self, taps: list[Tap]) -> None:
        self.taps = taps

    def __call__(self, msg: can.Message, sent: bool, wall: float | None = None,
                 mono: float | None = None, /) -> None:
        if wall is None:  # one stamp: the recordings agree
            wall, mono = time.time(), time.perf_counter()
        for tap in self.taps:
            tap(msg, sent, wall, mono)


def add_tap(bus: CanBus, tap: Tap) -> None:
    """Add ``tap`` to ``bus``'s taps (:attr:`CanBus.tap`, which holds one:
    several go through a fan-out)."""
    current = bus.tap
    if current is None:
        bus.tap = tap
    elif isinstance(current, _Taps):
        current.taps.append(tap)
    else:
        bus.tap = _Taps([current if isinstance(current, Stamped) else _foreign(current), tap])


class Stamped:
    """A tap that takes the fan-out's stamps (``fn(msg, sent, wall,
    mono)``), as :meth:`Recorder.tap_for` makes them."""

    __slots__ = ("fn",)

    def __init__(self, fn: Tap) -> None:
        self.fn = fn

    def __call__(self, msg: can.Message, sent: bool, wall: float | None = None,
                 mono: float | None = None, /) -> None:
        self.fn(msg, sent, wall, mono)


def _foreign(fn: Callable[[can.Message, bool], None]) -> Tap:
    """A tap set on the bus by other code (two arguments), in a fan-out."""
    def tap(msg: can.Message, sent: bool, wall: float | None = None,
            mono: float | None = None, /) -> None:
        fn(msg, sent)

    return tap


def remove_tap(bus: CanBus, tap: Tap) -> None:
    """Remove ``tap`` from ``bus``'s taps (whatever order they were added in)."""
    current = bus.tap
    if current is tap:
        bus.tap = None
    elif isinstance(current, _Taps) and tap in current.taps:
        rest = [t for t in current.taps if t is not tap]
        bus.tap = rest[0] if len(rest) == 1 else _Taps(rest) if rest else None


ROTATING_FORMATS: Final = frozenset({".asc", ".blf", ".csv", ".log"})
"""The formats python-can's rotating loggers write (``SizedRotatingLogger``)."""


def _check_rotation(path: Path, rotate_bytes: int | None, rotate_s: float | None) -> None:
    """Refuse a rotation python-can cannot do: a format its rotating loggers
    do not write (gzipped, ``.trc``, ``.mf4``), a size or time that is not
    positive."""
    suffix = "".join(s.lower() for s in path.suffixes[-1:])
    if path.name.lower().endswith(".gz") or suffix not in ROTATING_FORMATS:
        raise ConfigError(f"{path}: python-can's rotating loggers write "
                          f"{', '.join(sorted(ROTATING_FORMATS))}, not gzipped; found "
                          f"{''.join(path.suffixes[-2:]) or 'no extension'}")
    if rotate_bytes is not None and rotate_bytes <= 0:
        raise ConfigError(f"{path}: expected a rotation size > 0 bytes, found {rotate_bytes}")
    if rotate_s is not None and not (math.isfinite(rotate_s) and rotate_s > 0):
        raise ConfigError(f"{path}: expected a rotation time > 0 s, found {rotate_s}")


class RotatingLogger(can.SizedRotatingLogger):
    """python-can's :class:`~can.SizedRotatingLogger`, also rolling over by
    time: a new file when the current one holds ``max_bytes`` (0: no size
    limit) or its frames span ``max_seconds`` (``None``: no time limit), by
    the frames' own stamps. The file being written keeps the given name;
    each full one is renamed as python-can renames them,
    ``NAME_<time>_#<n>.EXT``."""

    def __init__(self, base_filename: str | Path, max_bytes: int = 0,
                 max_seconds: float | None = None) -> None:
        super().__init__(base_filename, max_bytes=max_bytes)
        self.max_seconds = max_seconds
        self._file_start: float | None = None

    def should_rollover(self, msg: can.Message) -> bool:
        """Past the size (python-can's check) or the time span of this file."""
        if self._file_start is None:
            self._file_start = msg.timestamp
        if self.max_seconds is not None and msg.timestamp - self._file_start >= self.max_seconds:
            return True
        return bool(super().should_rollover(msg))

    def do_rollover(self) -> None:
        """Rename the full file, start a new one (python-can's), its clock anew."""
        super().do_rollover()
        self._file_start = None


class Recorder:
    """Writes every frame of the buses it is attached to into ``path``.

    Open it (the file is created; bad names and missing writer packages are a
    :class:`~canplug.errors.ConfigError`, before anything is written),
    :meth:`attach` it to the system's buses, and :meth:`close` it after the
    system shut down, so that the exit frames are in the file too. A context
    manager: ``with Recorder(path) as rec: ...`` closes it.

    ``bus_names`` fixes the order of the buses (their index is the channel
    number of ``.asc``/``.blf``/``.trc``/``.mf4`` files): the configuration's
    order. ``stamp``: see the module's doc. ``flush_interval_s``: the most
    time a frame waits in memory before it is handed to the writer (the
    writer's own buffering comes on top; :meth:`close` flushes all).
    ``chunk``: frames written between two pauses of ``pause_s``, in which
    the writer holds no GIL (16 frames: some 50 µs of python-can's writing).
    """

    def __init__(self, path: str | Path, bus_names: Iterable[str], *,
                 stamp: Callable[[], float] | None = None, flush_interval_s: float = 0.05,
                 chunk: int = 16, pause_s: float = 20e-6,
                 expect: Mapping[str, str] | None = None, rotate_bytes: int | None = None,
                 rotate_s: float | None = None, writer: _Writer | None = None) -> None:
        self.path = Path(path)
        if writer is None:
            self.format = _check_record_path(self.path)
            _check_kinds(self.path, self.format, expect or {})
        else:  # a writer of the caller's (a rosbag2 bag): it takes every frame, by bus index
            self.format = LogFormat("index", True)
        if (rotate_bytes is not None or rotate_s is not None) and writer is None:
            _check_rotation(self.path, rotate_bytes, rotate_s)
        self.on_round: Callable[[], None] | None = None
        """Called by the writer thread after each round of frames (and at
        :meth:`close`): a bag writes the messages queued beside the frames."""
        self.bus_names = list(bus_names)
        if not self.bus_names:
            raise ValueError("Recorder: expected at least one bus name")
        if not flush_interval_s > 0:
            raise ValueError(f"Recorder: expected flush_interval_s > 0, found {flush_interval_s!r}")
        self._stamp = stamp
        self._interval = flush_interval_s
        self._chunk = max(1, chunk)
        self._pause = max(0.0, pause_s)
        self._queue: deque[_Entry] = deque()
        self._wake = threading.Event()
        self._closing = False
        self._queued = 0
        self._written = 0
        self._peak = 0
        self._not_written = 0
        self._restamped = 0
        self._moved = [-math.inf] * len(self.bus_names)  # each bus's last moved stamp
        self._not_held: dict[str, int] = {}
        self._error: str | None = None
        self._cpu = 0.0
        self._buses: list[tuple[CanBus, Tap]] = []
        self._closed = False
        kind = self.format.channel
        self._channels: list[str | int | None] = [
            name if kind == "name" else index if kind is not None else None
            for index, name in enumerate(self.bus_names)]
        self._scratch = can.Message(check=False)
        self._unpack = _HEAD.unpack_from
        try:
            self._writer: _Writer | None = (
                writer if writer is not None
                else RotatingLogger(self.path, max_bytes=rotate_bytes or 0, max_seconds=rotate_s)
                if rotate_bytes is not None or rotate_s is not None else can.Logger(self.path))
        except NotImplementedError as exc:  # a writer's missing optional package
            raise ConfigError(f"{self.path}: python-can cannot write this format here: {exc}") from None
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{self.path}: cannot create the log file: {exc}") from None
        self._thread = threading.Thread(target=self._run, name="canplug-recorder", daemon=True)
        self._thread.start()

    # ---- the loop's side -------------------------------------------------
    def tap_for(self, bus_name: str) -> Tap:
        """The tap of bus ``bus_name``: one append to the queue per frame, of
        the frame's fields (the frame itself is not kept: the engine may
        reuse or drop it). With several taps on a bus (:func:`add_tap`), a
        frame gets one wall-clock stamp for all, so two recordings of one run
        agree to the nanosecond."""
        index = self.bus_names.index(bus_name)
        append = self._queue.append
        own = self._stamp
        clock = own if own is not None else time.time
        monotonic = time.perf_counter  # MonotonicClock's: a simulator's stamps

        pack = _HEAD.pack

        def tap(msg: can.Message, sent: bool, wall: float | None = None,
                mono: float | None = None, /) -> None:
            if wall is None or own is not None:
                wall, mono = clock(), monotonic()
            elif mono is None:
                mono = monotonic()
            append(pack(wall, mono, msg.timestamp, msg.arbitration_id, msg.is_extended_id,
                        msg.is_remote_frame, msg.is_error_frame, msg.is_fd, msg.bitrate_switch,
                        msg.error_state_indicator, sent, msg.dlc, index) + msg.data)

        return Stamped(tap)

    def attach(self, buses: Iterable[CanBus]) -> None:
        """Tap each of ``buses`` (a :class:`~canplug.system.CanSystem`'s
        ``buses.values()``, once it is configured)."""
        for bus in buses:
            tap = self.tap_for(bus.name)
            add_tap(bus, tap)
            self._buses.append((bus, tap))

    def detach(self) -> None:
        """Untap the buses :meth:`attach` tapped (frames queued stay queued)."""
        for bus, tap in self._buses:
            remove_tap(bus, tap)
        self._buses.clear()

    # ---- the writer's side ----------------------------------------------
    def _message(self, entry: _Entry) -> can.Message:
        """The frame as the file gets it, in one scratch message the writer
        thread fills anew for each frame (python-can's writers take what they
        need at once and keep no reference; a new ``can.Message`` per frame
        would cost as much as the writing)."""
        (stamp, mono, own, ident, extended, remote, error, fd, brs, esi, sent, dlc,
         index) = self._unpack(entry)
        if not sent and self._stamp is None:
            if -OWN_STAMP_TOLERANCE_S <= stamp - own <= OWN_STAMP_TOLERANCE_S:
                stamp = own  # the driver's own stamp of a received frame, on the wall clock
            elif 0 <= mono - own <= OWN_STAMP_TOLERANCE_S:
                # on the host's monotonic clock (canplug's simulator: when the frame was
                # complete on its wire): kept, moved to the wall clock by the offset then
                stamp = own + (stamp - mono)
                # the offset is read per frame, the wall clock just before the monotonic
                # one: a preemption between the two takes the delay off it, and two frames
                # a bus received in order could come out reversed by microseconds. Always
                # after the bus's last one (the next float: a reader sorting by time keeps
                # the file's order; a step of the wall clock, more than MOVED_JITTER_S
                # back, is taken as it is)
                last = self._moved[index]
                if last - MOVED_JITTER_S < stamp <= last:
                    stamp = math.nextafter(last, math.inf)
                self._moved[index] = stamp
            else:
                self._restamped += 1  # another clock's (or none): the drain's wall-clock time
        out = self._scratch
        out.timestamp = stamp
        out.arbitration_id = ident
        out.is_extended_id = extended
        out.is_remote_frame = remote
        out.is_error_frame = error
        out.channel = self._channels[index]
        out.dlc = dlc
        out.data = bytearray(entry[_HEAD.size:])
        out.is_fd = fd
        out.is_rx = not sent
        out.bitrate_switch = brs
        out.error_state_indicator = esi
        return out

    def _run(self) -> None:
        queue = self._queue
        while True:
            closing = self._closing
            if not closing:
                self._wake.wait(self._interval)
                self._wake.clear()
            self._peak = max(self._peak, len(queue))
            self._drain()
            self._round()
            self._cpu = time.thread_time()
            if closing:
                self._stop_writer()  # on this thread: a writer may be bound to it (sqlite3)
                return

    def _drain(self) -> None:
        """Write what is queued, a chunk at a time, giving the GIL back between chunks."""
        queue = self._queue
        writer = self._writer
        while queue:
            count = min(len(queue), self._chunk)
            batch = [queue.popleft() for _ in range(count)]
            self._queued += count
            if writer is None:  # a write failed before: count, do not write
                self._not_written += count
                continue
            done = 0
            holds = self.format.holds
            try:
                for entry in batch:
                    msg = self._message(entry)
                    kind = _kind(msg)
                    if kind is not None and kind not in holds:
                        self._not_held[kind] = self._not_held.get(kind, 0) + 1
                        self._queued -= 1  # not the file's: the summary counts what it holds
                        continue
                    writer.on_message_received(msg)
                    done += 1
            except Exception as exc:  # disk full, a writer's bug: stop writing, say so
                self._error = f"writing {self.path} failed: {type(exc).__name__}: {exc}"
                self._not_written += count - done
                self._writer = None
                try:  # release the file: the frames that follow are counted, not written
                    writer.stop()
                except Exception:  # it failed already; what closing says adds nothing
                    pass
                writer = None
                _LOG.warning("%s", self._error)
            finally:
                self._written += done
            if not self._closing:
                # A real sleep, not sleep(0): a thread that drops the GIL and asks
                # for it at once gets it back before a waiting thread wakes up. So
                # the loop thread waits for the GIL one chunk at most.
                time.sleep(self._pause)

    def _stop_writer(self) -> None:
        """Flush and close the writer, once; what it raises is noted, never raised."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.stop()
            except Exception as exc:
                self._error = self._error or f"closing {self.path} failed: {type(exc).__name__}: {exc}"

    def _round(self) -> None:
        """The caller's work after a round (:attr:`on_round`); what it raises
        stops it, never the writer thread."""
        hook = self.on_round
        if hook is None:
            return
        try:
            hook()
        except Exception as exc:
            self.on_round = None
            self._error = self._error or f"writing {self.path} failed: {type(exc).__name__}: {exc}"
            _LOG.warning("%s", self._error)

    # ---- results ---------------------------------------------------------
    @property
    def stats(self) -> RecorderStats:
        """What the recorder has done so far."""
        backlog = len(self._queue)
        return RecorderStats(queued=self._queued + backlog, written=self._written, backlog=backlog,
                             peak_backlog=max(self._peak, backlog), not_written=self._not_written,
                             error=self._error, restamped=self._restamped,
                             writer_cpu_s=self._cpu, not_held=dict(self._not_held))

    def close(self) -> RecorderStats:
        """Untap the buses, write what is queued, flush and close the file;
        returns the final :attr:`stats`. Safe to call twice. Never raises
        what the writer raises on closing (it is in ``stats.error``)."""
        if self._closed:
            return self.stats
        self._closed = True
        self.detach()
        self._closing = True
        self._wake.set()
        self._thread.join()
        self._stop_writer()  # the writer thread stopped it, unless it died before
        stats = self.stats
        _LOG.info("recorded %d frames to %s (peak backlog %d, writer CPU %.3f s, %d received "
                  "frames restamped: their own stamps were on another clock)", stats.written,
                  self.path, stats.peak_backlog, stats.writer_cpu_s, stats.restamped)
        if stats.not_held:
            _LOG.warning("%s holds no %s: %s not written", self.path,
                         " or ".join(f"{k} frames" for k in stats.not_held),
                         ", ".join(f"{n} {k} frame(s)" for k, n in stats.not_held.items()))
        return stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
