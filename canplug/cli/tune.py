"""``canplug tune CONFIG``: the design article's tuning procedure, automated
(:mod:`canplug.tools.tune`): a table row per step, a recommendation with its
margin, ``--write`` into the configuration, ``--json``, ``--plot``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, EXIT_RUNTIME, error, escape, output_file, warn
from canplug.cli.signals import Signals
from canplug.cli.record import add_record_argument, close_recorder, open_recorder
from canplug.cli.values import add_bus_override, bus_override, bounded, interval, plain, rate, whole

if TYPE_CHECKING:  # imported when the command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry
    from canplug.tools.tune import Step, TuneObserver, TuneResult

__all__ = ["NAME", "configure", "run"]

NAME = "tune"


_percent = bounded("a percentage 0 <= p < 100", lambda v: 0 <= v < 100, suffix="%")
_load = bounded("a percentage 0 < p <= 100", lambda v: 0 < v <= 100, suffix="%")
_delay = bounded("microseconds 0 .. 100000", lambda v: 0 <= v <= 100_000)
_start_delay = _delay
_count = bounded("a whole number >= 0", lambda v: v >= 0, parse=whole)
_factor = bounded("a factor 1 .. 10", lambda v: 1 <= v <= 10)


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``tune`` command to ``sub``."""
    parser = sub.add_parser(
        "tune", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="find the command rate and inter-frame delay the bus and devices hold",
        description=plain(
            "Tune CONFIG's command rate, tx.inter_frame_delay_us and tx.frame_timeout_ms on\n"
            "its own bus (simulated or real): verify every device answers at a starting point,\n"
            "find the delay edge (down from a start that holds, up from one that does not),\n"
            "then the rate edge, with every device enabled, each step the engine of\n"
            "``canplug run`` (and its demo controller: on hardware the joints move) for\n"
            "--window seconds; stop at the edge of the stable region (missed and late replies,\n"
            "stale events, loop overruns, bus load; the host's own stalls judged apart) and\n"
            "recommend values with a margin. Each step's devices get their exit frames before\n"
            "the next; a signal (SIGINT, SIGTERM, SIGHUP) ends the step that way and exits 130,\n"
            "143 or 129. Exit 1 when no stable point was found. See docs/tuning.md."))
    parser.add_argument("config", type=Path)
    parser.add_argument("--fast", action="store_true",
                        help="simulated time (a FakeClock per step): deterministic and quick; "
                             "needs simulate: true")
    parser.add_argument("--window", type=interval, default=1.0, metavar="S",
                        help="seconds each step runs (default 1)")
    parser.add_argument("--confirm", type=interval, default=None, metavar="S",
                        help="seconds the recommendation is confirmed (default 3 windows)")
    parser.add_argument("--start-rate", type=rate, default=None, metavar="HZ",
                        help="the conservative rate to start from (default 100 Hz, or the "
                             "configured rate if lower)")
    parser.add_argument("--max-rate", type=rate, default=None, metavar="HZ",
                        help="the highest rate tried (default twice the configured rate, at "
                             "least 1000 Hz; with per-device command rates the loop rate)")
    parser.add_argument("--start-delay", type=_start_delay, default=None, metavar="US",
                        help="the inter-frame delay to start from (default 0: no wait inside a "
                             "plan; a start below the devices' edge is searched upward)")
    parser.add_argument("--min-delay", type=_delay, default=0.0, metavar="US",
                        help="the smallest inter-frame delay tried (default 0)")
    parser.add_argument("--margin", type=_factor, default=None, metavar="X",
                        help="safety margin: delay x X, rate / X from the edge (default 1.25)")
    parser.add_argument("--max-missed", type=_percent, default=0.1, metavar="PCT",
                        help="most commands without a reply, %% of the worst device's "
                             "(default 0.1)")
    parser.add_argument("--max-late", type=_percent, default=0.1, metavar="PCT",
                        help="most commands whose reply came after the next command, %% of the "
                             "worst device's (default 0.1)")
    parser.add_argument("--max-stale", type=_count, default=0, metavar="N",
                        help="most stale or lost events per step (default 0)")
    parser.add_argument("--max-overruns", type=_percent, default=1.0, metavar="PCT",
                        help="most loop overruns, %% of cycles (default 1)")
    parser.add_argument("--max-load", type=_load, default=None, metavar="PCT",
                        help="ceiling of the measured bus load (default each bus's "
                             "warn_load_percent, 70)")
    parser.add_argument("--grid", type=_count, default=0, metavar="N",
                        help="also run an N x N grid over the explored range, to map the "
                             "stable region (default none)")
    parser.add_argument("--write", action="store_true",
                        help="write the recommendation into CONFIG (loop.rate_hz or the "
                             "devices' command_rate_hz, tx.inter_frame_delay_us, "
                             "tx.frame_timeout_ms), keeping its comments and layout")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (settings, every step, the "
                             "recommendation) instead of the table")
    add_bus_override(parser)
    add_record_argument(parser, "frame of every step")
    parser.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                        help='draw the explored grid and the stable region; needs '
                             'pip install "canplug[plot]"')
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Tune the configuration; the table (or JSON) on standard output."""
    if args.plot is None:
        return _run(args, registry, signals)
    with output_file("--plot", args.plot):  # a FIFO nobody reads: said now, not after the tune
        return _run(args, registry, signals)


def _run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    from canplug.tools.tune import Criteria, Tuner, TuneSettings
    from canplug.tools.tune_plot import require_tune_plot

    if args.plot is not None:
        try:
            require_tune_plot()  # before anything runs: one line naming the extra
        except ImportError as exc:
            error(str(exc))
            return EXIT_BAD_INPUT
    # where the results go is known now: found wanting after a tune, it would waste it
    for option, path in (("--plot", args.plot), ("--write", args.config if args.write else None)):
        if path is not None and not os.access(Path(path).resolve().parent, os.W_OK):
            error(f"{option} {path}: expected a writable directory, found "
                  f"{Path(path).resolve().parent} not writable or missing")
            return EXIT_BAD_INPUT
    settings = TuneSettings(
        start_rate_hz=args.start_rate, max_rate_hz=args.max_rate,
        start_delay_us=args.start_delay, min_delay_us=args.min_delay,
        window_s=args.window, confirm_s=args.confirm, grid=args.grid,
        **({} if args.margin is None else {"margin": args.margin}),
        criteria=Criteria(max_missed_ratio=args.max_missed / 100,
                          max_late_ratio=args.max_late / 100, max_stale_events=args.max_stale,
                          max_overrun_ratio=args.max_overruns / 100,
                          max_load_percent=args.max_load))
    try:
        settings.check()
    except ValueError as exc:
        error(f"canplug tune: {exc} (see canplug tune --help)")
        return EXIT_BAD_INPUT
    table = None if args.json else _Table(sys.stdout)
    from canplug.config import load_config

    recorder = open_recorder(args.record, [b.name for b in load_config(args.config).bus_specs])
    try:
        with _quiet_health(args.log_level), _Progress(table) as observer:
            tuner = Tuner(args.config, registry, settings, fake_clock=args.fast, observer=observer,
                          bus_override=bus_override(args),
                          on_open=None if recorder is None
                          else lambda app: recorder.attach(app.system.buses.values()))
            # from here a signal only stops the tuner: the running step's devices get
            # their exit frames, and no other step begins
            signals.defer(tuner.stop)
            started = time.perf_counter()
            result = tuner.run()
            wall_s = time.perf_counter() - started
    finally:
        close_recorder(recorder)
    for warning in result.warnings:
        warn(warning)
    written: list[str] = []
    write_failed = False
    if not result.interrupted and result.recommendation is not None and args.write:
        try:
            written = _write(args.config, result)
        except (OSError, ValueError) as exc:
            error(f"{args.config}: not written: {getattr(exc, 'strerror', None) or exc}")
            write_failed = True
    if args.plot is not None and not result.interrupted:
        from canplug.tools.tune_plot import plot_result

        try:
            plot_result(result, args.plot)
        except (OSError, ValueError) as exc:  # matplotlib: an unknown format is a ValueError
            error(f"--plot {args.plot}: not written: {getattr(exc, 'strerror', None) or exc}")
            write_failed = True
    if args.json:
        out = {"unix_s": time.time(), **result.as_dict()}  # when it ended, as snapshots say
        out["wall_s"] = wall_s
        out["written"] = written
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
    else:
        assert table is not None
        table.summary(result, wall_s, written, args.plot)
    if result.interrupted:
        return EXIT_OK  # main() turns it into the signal's status
    return EXIT_OK if result.recommendation is not None and not write_failed else EXIT_RUNTIME


class _Quiet(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


@contextmanager
def _quiet_health(level: str) -> Iterator[None]:
    """Devices going stale and coming back is what a tune provokes and counts
    (the stale column): their warnings stay off the terminal, unless
    ``--log-level info`` or ``debug`` asks for them."""
    if level in ("debug", "info"):
        yield
        return
    logger = logging.getLogger("canplug.health")
    quiet = _Quiet()
    logger.addFilter(quiet)
    try:
        yield
    finally:
        logger.removeFilter(quiet)


def _write(config: Path, result: TuneResult) -> list[str]:
    """Write the recommendation into ``config``; the key paths written, as ``key = value``."""
    from canplug.config import load_config
    from canplug.tools.tune_config import write_recommendation

    updates = write_recommendation(config, result, load_config(config))
    names = []
    for path, value in updates.items():
        key = ""
        for part in path:
            key += f"[{part}]" if isinstance(part, int) else (f".{part}" if key else part)
        names.append(f"{key} = {value:g}")
    return names


_COLUMNS = (("step", 4), ("phase", 8), ("rate Hz", 8), ("delay µs", 9), ("replies", 8),
            ("missed", 7), ("late", 6), ("stale", 6), ("load %", 7), ("overruns", 9))


def _row(values: list[str], verdict: str, extra: str | None) -> str:
    cells = [values[0].rjust(_COLUMNS[0][1]), values[1].ljust(_COLUMNS[1][1])]
    cells += [v.rjust(w) for v, (_, w) in zip(values[2:], _COLUMNS[2:])]
    if extra is not None:
        cells.append(extra.rjust(9))
    return " ".join(cells) + "  " + verdict


class _Table:
    """A row per step as it ends, then the recommendation."""

    def __init__(self, out: TextIO) -> None:
        self._out = out
        self._header = False
        self._sim: bool | None = None

    def _print(self, text: str) -> None:
        self._out.write(escape(text) + "\n")
        self._out.flush()

    def step(self, step: Step) -> None:
        simulated = step.sim_rx_dropped is not None
        if not self._header:
            self._header = True
            self._sim = simulated
            self._print(_row([name for name, _ in _COLUMNS], "verdict",
                             "fw drops" if simulated else None))
        ratio = step.reply_ratio
        verdict = ("interrupted" if step.interrupted else "stable" if step.stable
                   else "unstable: " + "; ".join(step.failures))
        if step.startup_missed or step.startup_late:
            verdict += (f" (start-up: {step.startup_missed} missed, {step.startup_late} late, "
                        f"{step.warmup_cycles} cycles)")
        if step.host_stalls:
            verdict += (f" (host: {step.host_stalls} cycles stalled, {step.host_missed} missed, "
                        f"{step.host_late} late apart)")
        if step.attempt > 1:
            verdict = f"(attempt {step.attempt}) {verdict}"
        self._print(_row([
            str(step.index), step.phase, f"{step.rate_hz:g}", f"{step.delay_us:g}",
            "-" if ratio is None else f"{100 * ratio:.2f}%",
            str(step.missed), str(step.late), str(step.stale_events),
            "-" if step.load_percent is None else f"{step.load_percent:.1f}",
            f"{100 * step.overrun_ratio:.2f}%"], verdict,
            (str(step.sim_rx_dropped) if simulated else "-") if self._sim else None))

    def summary(self, result: TuneResult, wall_s: float, written: list[str],
                plot: Path | None) -> None:
        rec = result.recommendation
        clock = "simulated time" if result.fake_clock else "real time"
        self._print(f"{len(result.steps)} steps, {result.loop_time_s:g} s of {clock}, "
                    f"{wall_s:.1f} s in all")
        if rec is None:
            self._print(f"no recommendation: {result.reason}")
            return
        rate_key = (f"command_rate_hz of {', '.join(rec.devices)}" if rec.devices
                    else "loop.rate_hz")
        self._print(f"edges: smallest stable delay {rec.delay_edge_us:g} µs"
                    + ("" if rec.delay_edge_found else " (the smallest tried)")
                    + f", highest stable rate {rec.rate_edge_hz:g} Hz (above it: "
                    + ", ".join(rec.rate_limited_by) + ")"
                    + ("" if rec.frame_timeout_edge_us is None else
                       f", longest in the TX path {rec.frame_timeout_edge_us:g} µs"))
        timeout = ("" if rec.frame_timeout_ms is None
                   else f", tx.frame_timeout_ms {rec.frame_timeout_ms:g}")
        self._print(f"recommended: {rate_key} {rec.rate_hz:g}, tx.inter_frame_delay_us "
                    f"{rec.delay_us:g}{timeout} (margin {rec.margin:g}: {rec.rule}"
                    + (f"; timeout: {rec.frame_timeout_rule}" if timeout and rec.frame_timeout_rule
                       else "") + "); "
                    + ("confirmed" if rec.confirmed else "not confirmed")
                    + f" for {result.settings.confirm_window_s:g} s")
        if rec.host_limited:
            self._print("the host is the limit: the rate above is what this host's loop holds, "
                        "not the devices' edge (see the note)")
        elif rec.host_ceiling_hz is not None:
            self._print(f"host: its loop failed its deadlines at {rec.host_ceiling_hz:g} Hz")
        if rec.delay_host_limited:
            self._print("the host is the limit of the delay: below the delay edge it did not "
                        "space the frames as asked (median gap "
                        f"{rec.delay_host_gap_us or 0:g} µs), so no smaller delay was verified "
                        "(see the note)")
        for note in rec.notes:
            self._print(f"note: {note}")
        if written:
            self._print(f"written to {result.config}: {', '.join(written)}")
        else:
            self._print(f"not written: --write puts these values into {result.config} "
                        "(comments and layout kept)")
        if plot is not None:
            self._print(f"plot: {plot}")


class _Progress:
    """The observer: a progress bar on a terminal's stderr (rich, refreshed
    only when a step reports, at most 10 times a second: no refresh thread),
    and the table's rows."""

    def __init__(self, table: _Table | None) -> None:
        self._table = table
        self._progress: Any = None
        self._task: Any = None
        self._last = 0.0

    def __enter__(self) -> TuneObserver:
        from canplug.tools.tune import TuneObserver

        owner = self

        class Observer(TuneObserver):
            def step_started(self, index: int, phase: str, rate_hz: float, delay_us: float,
                             window_s: float) -> None:
                owner.started(index, phase, rate_hz, delay_us)

            def step_progress(self, fraction: float) -> None:
                owner.advance(fraction)

            def step_done(self, step: Step) -> None:
                owner.done(step)

        if sys.stderr is not None and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                TimeElapsedColumn(), console=Console(stderr=True), auto_refresh=False,
                transient=True, redirect_stdout=sys.stdout is not None and sys.stdout.isatty(),
                redirect_stderr=False)
            self._progress.start()
        return Observer()

    def __exit__(self, *exc_info: object) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def started(self, index: int, phase: str, rate_hz: float, delay_us: float) -> None:
        if self._progress is None:
            return
        if self._task is not None:
            self._progress.remove_task(self._task)
        self._task = self._progress.add_task(
            f"step {index} {phase}: {rate_hz:g} Hz, {delay_us:g} µs", total=1.0)
        self._progress.refresh()
        self._last = time.monotonic()

    def advance(self, fraction: float) -> None:
        if self._progress is None or self._task is None:
            return
        now = time.monotonic()
        self._progress.update(self._task, completed=fraction)
        if now - self._last >= 0.1:
            self._last = now
            self._progress.refresh()

    def done(self, step: Step) -> None:
        if self._table is not None:
            self._table.step(step)
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, completed=1.0)
            self._progress.refresh()
