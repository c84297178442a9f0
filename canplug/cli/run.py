"""``canplug run CONFIG``: the engine with the demo controller, a live status
drawn off the loop by a display process (a table on a terminal, one plain line
per refresh otherwise; JSON lines with ``--json``), safe on every way out."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from canplug.cli.check import add_selection_options, warn_budget
from canplug.cli.output import EXIT_OK, line, output_file, warn
from canplug.cli.signals import Signals
from canplug.cli.values import (add_bus_override, bounded, bus_override, duration, interval, plain,
                                rate, whole)

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.app import App
    from canplug.cli.display import StatusPrinter
    from canplug.metrics import MetricsServer
    from canplug.plugins import Registry
    from canplug.recording import Recorder
    from canplug.foxglove import LiveFoxglove
    from canplug.rosbag import LiveBag

__all__ = ["NAME", "configure", "run", "log_file"]

NAME = "run"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``run`` command to ``sub``."""
    parser = sub.add_parser(
        "run", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="run the engine with the demo controller",
        description=plain(
            "Run the engine with the demo controller (with ROS 2 on, the commands of\n"
            "ros2_control's topic-based interface instead) until ``--duration`` has passed\n"
            "or a signal comes. SIGINT (Ctrl-C), SIGTERM and SIGHUP stop the loop; the\n"
            "exit frames of every device go out (a second signal does not cut them\n"
            "short), then ``canplug`` exits with 130, 143 or 129."))
    parser.add_argument("config", type=Path)
    parser.add_argument("--duration", type=duration, default=None, metavar="S",
                        help="stop after S seconds (default: until a signal, e.g. Ctrl-C)")
    parser.add_argument("--rate", type=rate, default=None, metavar="HZ",
                        help="loop rate, overriding loop.rate_hz")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON snapshot per status refresh (strict JSON, with time, "
                             "unix_s and monotonic_s); the last line is final")
    parser.add_argument("--sim-thread", action="store_true",
                        help="run simulated devices in a background thread instead of inline")
    add_selection_options(parser)
    parser.add_argument("--status-interval", type=interval, default=0.25, metavar="S",
                        help="seconds between status refreshes (default 0.25)")
    parser.add_argument("--metrics-port", type=port, default=None, metavar="PORT",
                        help="serve Prometheus metrics of each status refresh on "
                             "http://127.0.0.1:PORT/metrics (0: a free port, printed); needs "
                             'pip install "canplug[metrics]"')
    parser.add_argument("--metrics-linger", type=duration, default=1.0, metavar="S",
                        help="after the run, keep serving the final snapshot until a scrape "
                             "has seen it, at most S seconds (default 1; 0: exit at once)")
    parser.add_argument("--log-file", type=log_file, default=None, metavar="FILE",
                        help="also append log records (INFO and above: health transitions, "
                             "faults, bus loss) to FILE, with timestamps")
    parser.add_argument("--bag", type=Path, default=None, metavar="DIR",
                        help="write a rosbag2 bag to DIR (a new directory): the joint states, "
                             "every interface, the diagnostics, every frame (can_msgs/Frame on "
                             "/from_can_bus, /to_can_bus), as the ROS 2 bridge names them; needs "
                             'pip install "canplug[bag]"')
    parser.add_argument("--bag-storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="the bag's storage (default mcap, as rosbag2 since Iron)")
    parser.add_argument("--foxglove", type=port, nargs="?", const=8765, default=None,
                        metavar="PORT",
                        help="serve the joint states, every interface, the diagnostics, each "
                             "device's signals and every frame to Foxglove on "
                             "ws://127.0.0.1:PORT (default 8765; 0: a free port, printed); "
                             'needs pip install "canplug[foxglove]"')
    parser.add_argument("--foxglove-frames", action="store_true",
                        help="also serve every frame to Foxglove (can_msgs/Frame on "
                             "/from_can_bus, /to_can_bus, as the bag)")
    add_bus_override(parser)
    parser.add_argument("--record", type=Path, default=None, metavar="FILE",
                        help="write every frame received and sent, with its time, direction "
                             "and bus, to FILE through python-can's writers; the format is "
                             "FILE's extension: .blf .asc .log (candump) .csv .trc .mf4, the "
                             "text ones also .gz (see docs/observability.md)")
    return parser


port = bounded("a port number 0..65535", lambda v: 0 <= v <= 65535, parse=whole)
"""``--metrics-port``: a TCP port, 0 to 65535 (0: the OS picks a free one)."""


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Run the configuration until ``--duration`` or a signal."""
    from canplug.app import build_app

    if args.metrics_port is not None:
        from canplug.metrics import require_prometheus

        require_prometheus()  # before anything opens: one line naming the extra
    if args.bag is not None:
        from canplug.rosbag import require_rosbags

        require_rosbags()
    if args.foxglove is not None:
        from canplug.foxglove import require_foxglove

        require_foxglove()
    with _log_file(args.log_file, args.log_level):
        app = build_app(args.config, registry, rate_hz=args.rate, sim_threaded=args.sim_thread,
                        bus_override=bus_override(args, args.bus), ros2=args.ros2, bus=args.bus)
        metrics: MetricsServer | None = None
        printer: StatusPrinter | None = None
        recorder: Recorder | None = None
        bag: LiveBag | None = None
        foxglove: LiveFoxglove | None = None
        try:  # from here on the simulator's buses are open: app.stop() closes them
            signals.check()
            if args.record is not None:
                recorder = _recorder(args.record, app)
            if args.bag is not None:
                bag = _bag(args.bag, args.bag_storage, app)
            warn_budget(app.budgets)
            for warning in app.warnings:  # as check prints them
                warn(warning)
            if args.metrics_port is not None:
                metrics = _serve_metrics(app, args.metrics_port)
            if args.foxglove is not None:
                foxglove = _serve_foxglove(app, args.foxglove, args.foxglove_frames)
            app.open()  # the buses open (and DDS with ROS 2 on); nothing is enabled yet
            if app.bridge is not None:
                line(f"ros2: node {app.bridge.node} on DDS domain {app.bridge.domain_id}, "
                     f"publishing {app.bridge.plan.joint_states_topic}, taking "
                     f"{app.bridge.plan.joint_commands_topic}")
            if recorder is not None:  # before the first enable frame: every frame is in the file
                recorder.attach(app.system.buses.values())
            for live in (bag, foxglove):  # states after each read(), frames through the taps
                if live is not None:
                    from canplug.rosbag import then

                    live.attach(list(app.system.buses.values()))
                    app.loop.controller = then(app.loop.controller, live.sampler.cycle)
            # From the first enable frame on, a signal only asks the loop to stop: the
            # shutdown below then sends every exit frame, whatever signal follows.
            signals.defer(app.loop.stop)
            if signals.received:
                return EXIT_OK  # main() turns it into the signal's status
            printer = shown = _printer(args, app)
            app.activate()  # a setting the OS refuses is a warning of canplug.realtime's log

            def refresh(final: bool = False) -> None:
                snapshot = app.snapshot()
                if metrics is not None:
                    metrics.publish(snapshot)  # scrapes read this one, never the live engine
                if bag is not None:
                    bag.refresh(snapshot)
                if foxglove is not None:
                    foxglove.refresh(snapshot)
                shown.show(snapshot, final=final)

            if metrics is not None:
                metrics.publish(app.snapshot())  # something to scrape before the first refresh
            with shown:
                app.loop.run(duration_s=args.duration, status_interval_s=args.status_interval,
                             on_status=lambda _loop: refresh())
                app.stop()
                refresh(final=True)
        finally:
            steps: list[Callable[[], object]] = [app.stop]  # the exit frames first
            steps += [printer.close] if printer is not None else []
            # after the exit frames, so that they are in the files
            steps += [lambda: _close_recorder(recorder)] if recorder is not None else []
            steps += [lambda: _close_bag(bag)] if bag is not None else []
            steps += [foxglove.close] if foxglove is not None else []
            if metrics is not None:  # last: the final snapshot served until the exit
                steps.append(lambda: _close_metrics(metrics, app, args.metrics_linger))
            _each(steps)
    return EXIT_OK


def _each(steps: Sequence[Callable[[], object]]) -> None:
    """Run every step, whatever the others raise; then raise the first
    exception, if one came (a failing output never keeps the others open)."""
    first: BaseException | None = None
    for step in steps:
        try:
            step()
        except BaseException as exc:  # noqa: B902 - re-raised below, after the rest ran
            first = first if first is not None else exc
    if first is not None:
        raise first


def _close_metrics(metrics: MetricsServer, app: App, linger_s: float) -> None:
    """Serve the final snapshot until a scrape saw it (at most ``linger_s``),
    then stop serving."""
    if app.system.lifecycle.value == "finalized":
        metrics.linger(linger_s)
    metrics.close()


def _recorder(path: Path, app: App) -> Recorder:
    """The recording of ``--record`` (see :mod:`canplug.recording`), its file
    created; a name no writer takes is one line naming ``--record``."""
    from canplug.errors import ConfigError
    from canplug.recording import Recorder, expected_frame_kinds

    try:
        with output_file("--record", path):  # a FIFO nobody reads: one line, not a hang
            return Recorder(path, [bus.name for bus in app.spec.bus_specs],
                            expect=expected_frame_kinds(app.system))
    except ConfigError as exc:
        if exc.message.startswith("--record "):
            raise
        raise ConfigError(f"--record {exc.message}") from None


def _bag(path: Path, storage: str, app: App) -> LiveBag:
    """The bag of ``--bag`` (see :mod:`canplug.rosbag`), created: its topics
    the ROS 2 bridge's, under the configuration's ``ros2:`` names."""
    from canplug.rosbag import LiveBag, ros2_config

    return LiveBag(path, app.system, storage=storage, config=ros2_config(app.spec))


def _serve_foxglove(app: App, port_number: int, frames: bool) -> LiveFoxglove:
    """Start the Foxglove server (see :mod:`canplug.foxglove`); a port that
    cannot be had is a runtime failure."""
    from canplug.foxglove import LiveFoxglove
    from canplug.rosbag import ros2_config

    live = LiveFoxglove(app.system, port=port_number, config=ros2_config(app.spec), frames=frames)
    line(f"foxglove: serving {live.foxglove.url} (Foxglove: Open connection, Foxglove WebSocket)")
    return live


def _close_bag(bag: LiveBag) -> None:
    """Close the bag; one warning line if messages could not be written."""
    counts = bag.close()
    stats = bag.recorder.stats
    error = bag.bag.error or stats.error
    if error is not None or bag.bag.not_written or stats.not_written:
        warn(f"--bag {bag.bag.path}: {bag.bag.not_written + stats.not_written} message(s) not "
             f"written: {error}")
    logging.getLogger("canplug.rosbag").info(
        "bag %s: %s", bag.bag.path, ", ".join(f"{topic} {n}" for topic, n in counts.items()))


def _close_recorder(recorder: Recorder) -> None:
    """Close the recording; one warning line if frames could not be written."""
    stats = recorder.close()
    if stats.error is not None or stats.not_written:
        warn(f"--record {recorder.path}: {stats.not_written} of {stats.queued} frames not "
             f"written: {stats.error}")


def _serve_metrics(app: App, port_number: int) -> MetricsServer:
    """Start the metrics server (see :mod:`canplug.metrics`); a port that
    cannot be had is a runtime failure."""
    from canplug.errors import TransportError
    from canplug.metrics import MetricsServer

    interfaces = {d.name: [n for n, s in d.state_specs.items() if s.scope == "device"]
                  for d in app.system.devices}
    units = {d.name: dict(d.state_units) for d in app.system.devices}
    joint_units = {d.joint: {**{local: d.state_units.get(local) for local, spec in d.state_specs.items()
                                if spec.scope == "joint"},
                             **{f"command_{local}": d.command_units.get(local)
                                for local, cspec in d.command_specs.items() if cspec.scope == "joint"}}
                   for d in app.system.devices if d.has_joint}
    try:
        server = MetricsServer(port_number, state_interfaces=interfaces, units=units,
                               joint_units=joint_units)
    except OSError as exc:
        raise TransportError(f"--metrics-port {port_number}: cannot serve on 127.0.0.1: "
                             f"{exc.strerror or exc}") from None
    line(f"metrics: serving {server.url}")
    return server


class _FileFormatter(logging.Formatter):
    """The log file's records: ``2025-01-31T12:00:00.250000Z WARNING
    canplug.health [MainThread]: ...``, times in UTC, tracebacks in full."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s [%(threadName)s]: %(message)s")

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:
        """ISO 8601 in UTC, to the microsecond (as a snapshot's ``time``)."""
        from canplug.snapshot import iso_utc

        return iso_utc(record.created)


@contextmanager
def _log_file(path: Path | None, level: str) -> Iterator[None]:
    """``--log-file``: every record at INFO and above (DEBUG with ``--log-level
    debug``) appended to ``path`` in full, for the length of the command; the
    stderr lines stay at ``--log-level``."""
    if path is None:
        yield
        return
    root = logging.getLogger()
    file_level = min(logging.INFO, logging.getLevelName(level.upper()))
    with output_file("--log-file", path):  # a FIFO nobody reads: one line, not a hang
        handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(_FileFormatter())
    handler.setLevel(file_level)
    saved_root = root.level
    lower = saved_root > file_level  # NOTSET (0): everything passes already
    # the stderr handlers keep the threshold the root logger had for them
    quiet = [h for h in root.handlers if h.level == logging.NOTSET] if lower else []
    for other in quiet:
        other.setLevel(saved_root)
    root.addHandler(handler)
    if lower:
        root.setLevel(file_level)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved_root)
        for other in quiet:
            other.setLevel(logging.NOTSET)
        handler.close()


def log_file(text: str) -> Path:
    """``--log-file``: a file that can be appended to (created if missing);
    a FIFO is looked at when the command starts (opening it here would wait
    for its reader)."""
    path = Path(text)
    if path.is_fifo():
        return path
    try:
        with open(path, "a", encoding="utf-8"):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot append to {text!r}: {exc.strerror}") from None
    return path


def _printer(args: argparse.Namespace, app: App) -> StatusPrinter:
    """``--json``: JSON lines written here; else the status display, a process
    of its own fed through a pipe that never blocks the loop: a live table on
    a terminal (told the interfaces' units once), one plain line per refresh
    otherwise."""
    from canplug.cli.display import JsonPrinter, StatusFeed, table_meta

    if args.json:
        return JsonPrinter(sys.stdout)
    table = _is_terminal(sys.stdout)
    return StatusFeed("table" if table else "plain", meta=table_meta(app.system) if table else None)


def _is_terminal(stream: TextIO | None) -> bool:
    try:
        return stream is not None and stream.isatty()
    except (ValueError, OSError):  # closed, or no real file
        return False


def _render(snapshot: Mapping[str, Any]) -> Any:
    """The status table of ``snapshot`` (a rich renderable)."""
    from canplug.cli.display import StatusTable

    return StatusTable(snapshot)
