"""``canplug record CONFIG FILE``: listen to the configuration's buses and
write every frame to FILE through python-can's writers (rotating by size or
time through python-can's rotating loggers), driving nothing: no device is
enabled, no frame is sent. Also the ``--record FILE`` option of the other
commands that open a bus (:func:`add_record_argument`, :func:`open_recorder`)."""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.cli.output import EXIT_OK, escape, line, warn
from canplug.cli.signals import Signals
from canplug.cli.values import bounded, duration, interval, plain, whole

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.bus import CanBus
    from canplug.plugins import Registry
    from canplug.recording import Recorder

__all__ = ["NAME", "configure", "run", "add_record_argument", "open_recorder", "close_recorder"]

NAME = "record"

_POLL_S = 0.002  # how often the buses are drained while listening
_DRAIN_FRAMES = 100_000
_DRAIN_BUDGET_NS = 20_000_000


def add_record_argument(parser: argparse.ArgumentParser, what: str = "frame") -> None:
    """``--record FILE``: every frame the command receives and sends, to
    FILE through python-can's writers."""
    parser.add_argument("--record", type=Path, default=None, metavar="FILE",
                        help=f"write every {what} received and sent, with its time, direction and "
                             "bus, to FILE through python-can's writers (.blf .asc .log .csv .trc "
                             ".mf4, the text ones also .gz; see docs/observability.md)")


def open_recorder(path: Path | None, bus_names: Sequence[str], *, expect: Any = None,
                  rotate_bytes: int | None = None, rotate_s: float | None = None,
                  what: str = "--record") -> Recorder | None:
    """The recorder of ``--record`` (``None`` without one), its file
    created; a name no writer takes is one line naming the option."""
    if path is None:
        return None
    from canplug.errors import ConfigError
    from canplug.recording import Recorder

    try:
        return Recorder(path, bus_names, expect=expect, rotate_bytes=rotate_bytes,
                        rotate_s=rotate_s)
    except ConfigError as exc:
        raise ConfigError(f"{what} {exc.message}") from None


def close_recorder(recorder: Recorder | None, what: str = "--record") -> None:
    """Close the recording; one warning line if frames could not be written."""
    if recorder is None:
        return
    stats = recorder.close()
    if stats.error is not None or stats.not_written:
        warn(f"{what} {recorder.path}: {stats.not_written} of {stats.queued} frames not "
             f"written: {stats.error}")


def attach(recorder: Recorder | None, buses: Iterable[CanBus]) -> None:
    """Tap ``buses`` for the recording, if there is one."""
    if recorder is not None:
        recorder.attach(buses)


_size = bounded("a size in bytes >= 1 (a suffix k, M or G allowed)", lambda v: v >= 1,
                parse=lambda text: _bytes(text))


def _bytes(text: str) -> int:
    """``1000000``, ``500k``, ``10M``, ``1G`` (powers of 1000, as disks count)."""
    factor = {"k": 10**3, "m": 10**6, "g": 10**9}.get(text[-1:].lower(), 1)
    digits = text[:-1] if factor != 1 else text
    return whole(digits) * factor


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``record`` command to ``sub``."""
    parser = sub.add_parser(
        NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="record every frame on the configuration's buses, driving nothing",
        description=plain(
            "Open CONFIG's buses (as ``canplug run`` opens them) and write every frame that\n"
            "arrives to FILE through python-can's writers, the format by FILE's extension\n"
            "(.blf .asc .log .csv .trc .mf4, the text ones also .gz). Nothing is sent: no\n"
            "device is enabled, no query asked, no frame written to a bus; a simulated\n"
            "configuration's devices run (their broadcasts come), undriven. With\n"
            "--rotate-bytes or --rotate-s a new file begins when the current one is that\n"
            "big or spans that long (python-can's rotating loggers; .asc .blf .csv .log):\n"
            "FILE is the one being written, each full one renamed NAME_<time>_#<n>.EXT.\n"
            "Ends at --duration or on a signal (Ctrl-C: exit 130), the file complete."))
    parser.add_argument("config", type=Path)
    parser.add_argument("file", type=Path, metavar="FILE")
    parser.add_argument("--duration", type=duration, default=None, metavar="S",
                        help="stop after S seconds (default: until a signal, e.g. Ctrl-C)")
    parser.add_argument("--rotate-bytes", type=_size, default=None, metavar="N",
                        help="start a new file when the current one holds N bytes (500k, 10M)")
    parser.add_argument("--rotate-s", type=interval, default=None, metavar="S",
                        help="start a new file when the current one's frames span S seconds")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Listen and record until ``--duration`` or a signal; one line at the
    start, one at the end."""
    from canplug.app import build_app

    app = build_app(args.config, registry)
    recorder: Recorder | None = None
    started = time.monotonic()
    try:  # the simulator's buses are open from here: app.stop() closes them
        names = [bus.name for bus in app.spec.bus_specs]
        recorder = open_recorder(args.file, names, rotate_bytes=args.rotate_bytes,
                                 rotate_s=args.rotate_s, what="canplug record")
        signals.check()
        app.open()  # the buses open; activate() never runs: no enable frame, no query
        attach(recorder, app.system.buses.values())
        stop = threading.Event()
        signals.defer(stop.set)
        where = ", ".join(f"{b.name} ({b.interface} {b.channel})" for b in app.spec.bus_specs)
        line(f"canplug record: listening on {where}, writing {args.file}; nothing is sent")
        deadline = None if args.duration is None else started + args.duration
        buses, sim = list(app.system.buses.values()), app.sim
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            if sim is not None:
                sim.pump()  # a simulated bus's broadcasts; nobody drives the actuators
            for bus in buses:  # drained into the taps; no read(): nobody judges an undriven device
                bus.poll_rx(_DRAIN_FRAMES, _DRAIN_BUDGET_NS)
            stop.wait(_POLL_S)
    finally:
        try:
            app.stop()  # never activated: closing sends nothing
        finally:
            if recorder is not None:
                close_recorder(recorder, "canplug record")
                stats = recorder.stats
                sent = sum(b.counters.tx for b in app.system.buses.values())
                print(escape(f"recorded {stats.written} frames to {args.file} over "
                             f"{time.monotonic() - started:.1f} s ({sent} sent)"), flush=True)
    return EXIT_OK
