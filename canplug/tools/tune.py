"""The tuning procedure of the design article, automated (``canplug tune``).

The right command rate, inter-frame delay and frame timeout depend on the
adapter, the bus and each device's firmware, so they are measured, not
guessed. Against the configured bus (simulated with ``simulate: true``, or
real), with every device enabled at every step, :class:`Tuner`:

1. **verify**: runs the engine at a starting point (a low command rate, no
   inter-frame delay by default: no wait inside a plan, a start that
   cannot overrun on its own) and checks every device answers in time;
2. **delay**: finds the delay edge at that rate. From a start that holds,
   the delay is stepped down (divided by ``delay_step``) until a step fails;
   from one that does not (the start is below the devices' edge), it is
   stepped up (times ``delay_step``, from 50 µs) until one holds; then
   bisection between the two. The smallest stable delay is the edge;
3. **rate**: at the recommended delay (the edge times the margin), steps
   the rate up (times ``rate_step``) until a step fails, and bisects: the
   highest stable rate is the rate edge;
4. **confirm**: runs the recommendation (the rate edge divided by the
   margin) for a longer window; if it fails, lowers the rate by the margin
   again. It measures how long a command stayed in the host's TX path;
5. **timeout**: the frame timeout is that time (on a simulated bus, until the
   frame was complete on the wire; else the longest send, at least one
   cycle's frames on the wire) times the margin, run once at the
   recommendation to check no send was refused.

Steps 2 and 3 are one edge search (:meth:`Tuner._edge`): step from a point
until the verdict changes, then bisect between the last two.

A step is the real engine (:func:`canplug.app.build_app` on the configuration
with the step's rate and delay, the demo controller of ``canplug run``) for
a short window, judged by the criteria of :class:`Criteria`: missed and late
replies (the worst device's share of its commands), stale events, loop
overruns (share of cycles) and the measured bus load against a ceiling,
each over the cycles after the start-up, the host's own stalls set apart
(:mod:`canplug.tools.tune_step`). Every step's system is shut down (its
devices' exit frames sent) before the next is built, and :meth:`Tuner.stop`
(a signal handler may call it) ends the current step the same way.

Under a :class:`canplug.FakeClock` (``fake_clock=True``, simulated
configurations only) a tune is deterministic and takes no real time beyond
the engine's own work; on the real clock it measures what the host can hold,
and says so when the host, not the devices, is what limits.
See ``docs/tuning.md``.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from canplug.errors import ConfigError
from canplug.executor import Pacing
from canplug.tools.tune_step import (WARMUP_CYCLES, Criteria, Recorder, Step, counters, judge,
                                     measure, merge_pacing)

if TYPE_CHECKING:
    from canplug.app import App
    from canplug.config import BusOverride
    from canplug.config_model import SystemSpec
    from canplug.plugins import Registry

__all__ = ["Criteria", "TuneSettings", "Step", "Recommendation", "TuneResult", "TuneObserver",
           "Tuner", "tune", "judge", "DEFAULT_MARGIN", "WARMUP_CYCLES", "counters"]

DEFAULT_MARGIN = 1.25
"""The default safety margin: the recommended delay is the smallest stable
delay times it, the recommended rate the highest stable rate divided by it,
the frame timeout the longest time in the TX path times it."""


_DELAY_FLOOR_US = 4.0
"""Below this a delay step goes straight to the smallest delay (0 by
default): a few microseconds are within a host's timing noise."""
_DELAY_UP_FROM_US = 50.0
"""The first delay of an upward search from a start of 0."""
_CONFIRM_TRIES = 3
_TIMING = ("missed", "late", "stale", "overruns", "host")
"""The criteria whose edge moves with the hardware's and the host's timing:
the margin is taken from them. The bus-load ceiling is a bound of its own."""
_HOST = ("overruns", "host")
"""The criteria that are the host's: its loop's own deadlines."""
_MAX_FRAME_TIMEOUT_MS = 10_000.0


@dataclass(frozen=True)
class TuneSettings:
    """Where the procedure starts, how it steps, how long each step runs."""

    start_rate_hz: float | None = None
    """The conservative rate; ``None``: 100 Hz, or the configured rate if lower
    (with per-device command rates: the highest divisor rate of the loop at
    most that)."""
    max_rate_hz: float | None = None
    """The highest rate tried; ``None``: twice the configured rate, at least
    1000 Hz (with per-device command rates: the loop rate)."""
    start_delay_us: float | None = None
    """The inter-frame delay of the first step; ``None``: 0 (no wait inside
    a plan, so the start cannot overrun on its own, however busy the host);
    a start below the devices' delay edge fails and the delay is searched
    upward from it."""
    min_delay_us: float = 0.0
    """The smallest delay tried."""
    max_delay_us: float | None = None
    """The largest delay an upward search tries; ``None``: the delay at which
    a cycle's frames span half the period at the starting rate (of the fixed
    loop, with per-device command rates), at most 100 ms."""
    delay_step: float = 2.0
    """Each delay step divides (or, upward, multiplies) the delay by this."""
    rate_step: float = 1.5
    """Each rate step multiplies the rate by this."""
    precision: float = 0.02
    """Bisection stops when the stable and unstable values are this close
    (relative), or 1 µs / 1 Hz apart."""
    window_s: float = 1.0
    """How long each step runs (the loop's time: simulated under a FakeClock)."""
    confirm_s: float | None = None
    """How long the recommendation is confirmed; ``None``: 3 windows."""
    margin: float = DEFAULT_MARGIN
    """Safety margin (see :data:`DEFAULT_MARGIN`); 1 takes the edge itself."""
    criteria: Criteria = field(default_factory=Criteria)
    grid: int = 0
    """After the procedure, also run an N x N grid over the explored delays and
    rates, to map the stable region (0: no grid)."""
    retries: int | None = None
    """A step that fails is run again this many times, and is unstable only if
    every attempt fails: on the real clock one stall of the host is not the
    bus's edge. ``None``: 1 on the real clock, 0 under a fake clock (whose
    runs are exact: a second attempt is the same run)."""
    tune_frame_timeout: bool = True
    """Whether the frame timeout is tuned (steps 4 and 5)."""

    @property
    def confirm_window_s(self) -> float:
        """The confirmation's window."""
        return self.confirm_s if self.confirm_s is not None else 3 * self.window_s

    def check(self) -> None:
        """Raise :class:`ValueError` naming a setting out of its range."""
        def positive(name: str, value: float | None, *, upper: float = math.inf) -> None:
            if value is not None and not (math.isfinite(value) and 0 < value <= upper):
                raise ValueError(f"{name}: expected a finite number > 0"
                                 + (f" and <= {upper:g}" if math.isfinite(upper) else "")
                                 + f", found {value}")

        positive("start_rate_hz", self.start_rate_hz)
        positive("max_rate_hz", self.max_rate_hz)
        positive("window_s", self.window_s, upper=3600)
        positive("confirm_s", self.confirm_s, upper=3600)
        positive("max_delay_us", self.max_delay_us, upper=100_000)
        start = self.start_delay_us
        if start is not None and not (math.isfinite(start) and 0 <= start <= 100_000):
            raise ValueError(f"start_delay_us: expected 0 <= delay <= 100000 µs, found {start}")
        if not (math.isfinite(self.min_delay_us) and 0 <= self.min_delay_us <= 100_000):
            raise ValueError(f"min_delay_us: expected 0 <= delay <= 100000 µs, found "
                             f"{self.min_delay_us}")
        if start is not None and self.min_delay_us > start:
            raise ValueError(f"min_delay_us: expected at most the start delay ({start:g} µs), "
                             f"found {self.min_delay_us:g}")
        if self.max_delay_us is not None and self.max_delay_us < max(self.min_delay_us, start or 0):
            raise ValueError(f"max_delay_us: expected at least the start and the smallest delay, "
                             f"found {self.max_delay_us:g}")
        if (self.start_rate_hz is not None and self.max_rate_hz is not None
                and self.max_rate_hz < self.start_rate_hz):
            raise ValueError(f"max_rate_hz: expected at least start_rate_hz "
                             f"({self.start_rate_hz:g}), found {self.max_rate_hz:g}")
        for name, value in (("delay_step", self.delay_step), ("rate_step", self.rate_step)):
            if not (math.isfinite(value) and 1 < value <= 10):
                raise ValueError(f"{name}: expected 1 < factor <= 10, found {value}")
        if not (math.isfinite(self.precision) and 0 < self.precision < 1):
            raise ValueError(f"precision: expected 0 < precision < 1, found {self.precision}")
        if not (math.isfinite(self.margin) and 1 <= self.margin <= 10):
            raise ValueError(f"margin: expected 1 <= margin <= 10, found {self.margin}")
        if self.retries is not None and not 0 <= self.retries <= 10:
            raise ValueError(f"retries: expected 0 to 10, found {self.retries}")
        if not 0 <= self.grid <= 20:
            raise ValueError(f"grid: expected 0 (none) to 20 points a side, found {self.grid}")
        self.criteria.check()


@dataclass
class Recommendation:
    """The values to configure, and where they come from."""

    rate_hz: float
    delay_us: float
    rate_key: str
    """``loop.rate_hz``, or ``devices[].command_rate_hz`` (of :attr:`devices`)."""
    devices: list[str]
    """With per-device command rates: the devices whose rate was tuned."""
    delay_edge_us: float
    """The smallest stable delay found (at the starting rate)."""
    delay_edge_found: bool
    """Whether a smaller delay failed (else the delay was stable down to the
    smallest tried, and is recommended as is)."""
    rate_edge_hz: float
    """The highest stable rate found (at the recommended delay)."""
    rate_limited_by: list[str]
    """What failed just above the rate edge (``max_rate`` when nothing did)."""
    margin: float
    rule: str
    """How the recommendation follows from the edges, in words."""
    confirmed: bool
    notes: list[str] = field(default_factory=list)
    frame_timeout_ms: float | None = None
    """The recommended ``tx.frame_timeout_ms`` (``None``: not tuned, or it did
    not hold: the configuration's stays)."""
    frame_timeout_edge_us: float | None = None
    """The longest time a command spent in the host's TX path at the
    recommendation, µs: on a simulated bus until it was complete on the wire,
    else the longest send."""
    frame_timeout_rule: str | None = None
    host_limited: bool = False
    """Whether the host's own loop, not the devices, set the rate edge
    (overruns, or cycles it stalled, just above it)."""
    host_ceiling_hz: float | None = None
    """The lowest rate at which the host's loop failed its own deadlines
    (``None``: it held every rate tried)."""
    delay_host_limited: bool = False
    """Whether the host, not the devices, set the delay edge: at a smaller
    delay the devices held, but the host did not pace the frames at it (more
    than 90 % of the plans had a gap stretched: :attr:`Step.paced`), so that
    step did not vouch for its delay."""
    delay_host_gap_us: float | None = None
    """The median gap the host achieved at the smallest such delay, µs (a
    host preempted now and then keeps the median near the delay; the note
    gives the 90th percentile too)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return asdict(self)


@dataclass
class TuneResult:
    """A tune's explored steps and its recommendation."""

    config: str
    simulated: bool
    fake_clock: bool
    settings: TuneSettings
    load_ceilings: dict[str, float]
    steps: list[Step] = field(default_factory=list)
    recommendation: Recommendation | None = None
    reason: str | None = None
    """Why there is no recommendation, when there is none."""
    host_limited: bool = False
    """Whether the host is why (its loop could not hold the start, or what
    it held left the devices unjudged)."""
    device_edges: dict[str, Any] | None = None
    """The devices' own edges as found (the delay edge at the starting rate,
    the rate edge at the recommended delay, judged over the cycles the host
    met), also when the host kept a recommendation from being made."""
    interrupted: bool = False
    start_rate_hz: float | None = None
    """The starting point and the highest rate, as the procedure chose them."""
    max_rate_hz: float | None = None
    start_delay_us: float | None = None
    grid: list[tuple[float, float]] = field(default_factory=list)
    """The grid's points, (rate, delay): their steps may be the procedure's own."""
    warnings: list[str] = field(default_factory=list)
    """What the OS refused of the ``timing`` settings (each once)."""

    @property
    def loop_time_s(self) -> float:
        """The engine's time over every step (simulated time under a FakeClock)."""
        return sum(s.window_s for s in self.steps)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the settings, the grid of steps and the recommendation."""
        settings = asdict(self.settings)
        settings["confirm_s"] = self.settings.confirm_window_s
        return {
            "config": self.config,
            "simulated": self.simulated,
            "clock": "fake" if self.fake_clock else "real",
            "settings": settings,
            "start": {"rate_hz": self.start_rate_hz, "delay_us": self.start_delay_us,
                      "max_rate_hz": self.max_rate_hz},
            "load_ceilings": self.load_ceilings,
            "grid": [{"rate_hz": r, "delay_us": d} for r, d in self.grid],
            "steps": [s.as_dict() for s in self.steps],
            "loop_time_s": self.loop_time_s,
            "recommendation": None if self.recommendation is None else self.recommendation.as_dict(),
            "reason": self.reason,
            "host_limited": self.host_limited,
            "device_edges": self.device_edges,
            "interrupted": self.interrupted,
            "warnings": self.warnings,
        }


class TuneObserver:
    """What a tune tells its caller as it goes (every method does nothing here)."""

    def step_started(self, index: int, phase: str, rate_hz: float, delay_us: float,
                     window_s: float) -> None:
        """A step begins (its system is about to be built)."""

    def step_progress(self, fraction: float) -> None:
        """The running step has done ``fraction`` of its window."""

    def step_done(self, step: Step) -> None:
        """A step ended, judged."""


class _Stopped(Exception):
    """A stop was asked: the procedure ends after the current step's shutdown."""


@dataclass(frozen=True)
class _RateTarget:
    """What "the rate" is: the loop's, or some devices' command rate (a divisor
    rate of the fixed loop rate)."""

    key: str
    devices: tuple[int, ...]
    loop_rate_hz: float

    @property
    def per_device(self) -> bool:
        return bool(self.devices)

    def down(self, rate: float) -> float:
        """The valid rate nearest ``rate`` at or below it (at least the lowest)."""
        if not self.per_device:
            return _nice_rate(rate, down=True)
        k = max(1, math.ceil(self.loop_rate_hz / rate - 1e-9))
        return self.loop_rate_hz / k

    def between(self, lo: float, hi: float, precision: float) -> float | None:
        """A valid rate strictly between ``lo`` and ``hi``, or ``None`` when they
        are as close as the bisection goes."""
        if hi - lo <= max(precision * lo, 1.0):
            return None
        if self.per_device:
            k_lo, k_hi = round(self.loop_rate_hz / lo), round(self.loop_rate_hz / hi)
            if k_lo - k_hi <= 1:
                return None
            return self.loop_rate_hz / ((k_lo + k_hi) // 2)
        mid = _nice_rate((lo + hi) / 2, down=True)
        return mid if lo < mid < hi else None


def _nice_rate(rate: float, *, down: bool) -> float:
    """Whole hertz from 20 Hz up, tenths below (rounded down when ``down``)."""
    scale = 1.0 if rate >= 20 else 10.0
    value = (math.floor if down else round)(rate * scale) / scale
    return max(value, 0.1)


def _rate_target(spec: SystemSpec) -> _RateTarget:
    tuned = tuple(i for i, d in enumerate(spec.devices) if d.command_rate_hz is not None)
    key = "devices[].command_rate_hz" if tuned else "loop.rate_hz"
    return _RateTarget(key, tuned, spec.loop.rate_hz)


def _fmt(value: float) -> str:
    return f"{value:g}"


@dataclass
class _Edge:
    """Where an edge search ended: the last value that held and the first
    beside it that did not (``None``: the search ran out of values first)."""

    good: float | None
    good_step: Step | None
    bad: float | None
    bad_step: Step | None


class Tuner:
    """Runs the procedure of the module docstring on the configuration at
    ``config``. ``fake_clock``: every step on its own :class:`FakeClock`
    (simulated configurations only). ``observer`` hears of every step."""

    def __init__(self, config: str | Path, registry: Registry,
                 settings: TuneSettings | None = None, *, fake_clock: bool = False,
                 observer: TuneObserver | None = None, bus_override: BusOverride | None = None,
                 on_open: Callable[[App], object] | None = None) -> None:
        self.config = Path(config)
        self.bus_override = bus_override
        """Replaces the bus's transport in every step (``--interface``, ...)."""
        self.on_open = on_open
        """Given each step's engine once its buses are open, before its first
        enable frame (``--record`` taps them)."""
        self.registry = registry
        self.settings = settings if settings is not None else TuneSettings()
        self.fake_clock = fake_clock
        self.observer = observer if observer is not None else TuneObserver()
        self._stop = False
        self._app: App | None = None
        self._cache: dict[tuple[float, float, float | None], Step] = {}
        self._steps: list[Step] = []
        self._data: dict[str, Any] = {}
        self._workdir: Path | None = None
        self._ceilings: dict[str, float] = {}
        self._warnings: list[str] = []
        self._target = _RateTarget("loop.rate_hz", (), 0.0)
        self._frames = 1

    def stop(self) -> None:
        """End the tune: the running step stops (its shutdown sends the exit
        frames) and no other begins. Safe in a signal handler (it sets flags)."""
        self._stop = True
        app = self._app
        if app is not None:
            app.loop.stop()

    # ---- the procedure ------------------------------------------------------
    def run(self) -> TuneResult:
        """Tune; :class:`ConfigError` for a configuration that cannot be tuned
        (located in the file), :class:`ValueError` for bad settings."""
        from canplug.app import check_config
        from canplug.config import load_config, read_config_text

        self.settings.check()
        self._steps, self._cache, self._warnings = [], {}, []  # a second run starts afresh
        spec = load_config(self.config)
        self._target = _rate_target(spec)
        # every check canplug run makes, errors located in the file; the bus
        # budget at the starting rate: finding the rate is the tune's business
        start = None if self._target.per_device else self._start_and_max(spec)[0]
        spec = check_config(self.config, self.registry, rate_hz=start,
                            bus_override=self.bus_override).spec
        if self.fake_clock and not spec.simulate:
            raise ConfigError("simulated time drives simulated devices only: expected simulate: "
                              "true with a fake clock (--fast), found simulate: false",
                              file=str(self.config), key_path="simulate")
        data = yaml.safe_load(read_config_text(self.config))
        assert isinstance(data, dict)  # validated above
        self._data = data
        for index, name in enumerate(spec.device_types):  # the steps' copies live elsewhere
            data["device_types"][index] = str((self.config.parent / name).resolve())
        ceiling = self.settings.criteria.max_load_percent
        self._ceilings = {b.name: ceiling if ceiling is not None else b.warn_load_percent
                          for b in spec.bus_specs}
        result = TuneResult(str(self.config), spec.simulate, self.fake_clock, self.settings,
                            dict(self._ceilings), self._steps, warnings=self._warnings)
        with tempfile.TemporaryDirectory(prefix="canplug-tune-") as workdir:
            self._workdir = Path(workdir)
            try:
                self._procedure(spec, result)
            except _Stopped:
                result.interrupted = True
                result.recommendation = None
                result.reason = "interrupted: no recommendation"
            finally:
                self._workdir = None
        return result

    def _start_and_max(self, spec: SystemSpec) -> tuple[float, float]:
        target, settings = self._target, self.settings
        if target.per_device:
            start = settings.start_rate_hz if settings.start_rate_hz is not None else min(
                100.0, target.loop_rate_hz)
            top = settings.max_rate_hz if settings.max_rate_hz is not None else target.loop_rate_hz
            if top > target.loop_rate_hz:
                raise ConfigError(f"a command rate divides the loop rate: expected a maximum rate "
                                  f"of at most loop.rate_hz {_fmt(target.loop_rate_hz)} Hz, found "
                                  f"{_fmt(top)} Hz", file=str(self.config), key_path="loop.rate_hz")
            return target.down(start), target.down(top)
        from canplug.config_model import MAX_RATE_HZ

        configured = spec.loop.rate_hz
        start = settings.start_rate_hz if settings.start_rate_hz is not None else min(100.0, configured)
        top = settings.max_rate_hz if settings.max_rate_hz is not None else min(
            max(2 * configured, 1000.0), MAX_RATE_HZ)
        return _nice_rate(start, down=False), _nice_rate(max(top, start), down=False)

    def _edge(self, start: float, first: Step, test: Callable[[float], Step],
              next_value: Callable[[float], float | None],
              between: Callable[[float, float], float | None],
              verdict: Callable[[Step], bool] | None = None) -> _Edge:
        """The one edge search of the procedure: from ``start`` (its step
        ``first``), step to ``next_value`` while the verdict stays ``first``'s;
        at the first change, bisect between the two (``between``: a value
        strictly between, or ``None`` when they are close enough). The verdict
        is ``verdict`` (default :meth:`_holds`)."""
        judged = verdict if verdict is not None else self._holds
        holds = judged(first)
        value, step = start, first
        changed: tuple[float, Step] | None = None
        while (nxt := next_value(value)) is not None:
            trial = test(nxt)
            if judged(trial) != holds:
                changed = (nxt, trial)
                break
            value, step = nxt, trial
        if changed is None:
            return _Edge(value, step, None, None) if holds else _Edge(None, None, value, step)
        same, other = (value, step), changed
        while (mid := between(same[0], other[0])) is not None:
            trial = test(mid)
            if judged(trial) == holds:
                same = (mid, trial)
            else:
                other = (mid, trial)
        good, bad = (same, other) if holds else (other, same)
        return _Edge(good[0], good[1], bad[0], bad[1])

    def _delay_between(self, a: float, b: float) -> float | None:
        lo, hi = min(a, b), max(a, b)
        if hi - lo <= max(self.settings.precision * hi, 1.0):
            return None
        mid = round((lo + hi) / 2, 1)
        return mid if lo < mid < hi else None

    def _delay_down(self, d: float) -> float | None:
        settings = self.settings
        if d <= settings.min_delay_us:
            return None
        lower = d / settings.delay_step
        if lower < max(_DELAY_FLOOR_US, settings.min_delay_us):
            lower = settings.min_delay_us
        return round(lower, 1)

    def _delay_up(self, d: float, ceiling: float) -> float | None:
        if d >= ceiling:
            return None
        higher = d * self.settings.delay_step if d > 0 else max(_DELAY_UP_FROM_US,
                                                                self.settings.min_delay_us)
        return round(min(higher, ceiling), 1)

    def _rate_up(self, r: float, top: float) -> float | None:
        target = self._target
        nxt = min(r * self.settings.rate_step, top)
        nxt = target.down(nxt) if target.per_device else _nice_rate(nxt, down=False)
        return nxt if nxt > r else None

    def _rate_between(self, a: float, b: float) -> float | None:
        return self._target.between(min(a, b), max(a, b), self.settings.precision)

    def _holds(self, step: Step) -> bool:
        """Whether a step holds for the edge searches: every criterion, but on
        the real clock the host's overruns are its own (the devices are judged
        over the cycles it met; its ceiling is reported apart), unless the plan
        itself cannot fit the period (a cycle's frames at the delay)."""
        if step.interrupted:
            return False
        failed = set(step.failed)
        if (not self.fake_clock and "overruns" in failed and step.cycles
                and self._frames * step.delay_us * 1e-6 * step.rate_hz < 1):
            failed.discard("overruns")
        return not failed

    def _vouches(self, step: Step) -> bool:
        """Whether a step holds for the delay search: :meth:`_holds`, and on
        the real clock the host paced its plans at the asked delay (a step
        whose gaps the host stretched held at a wider spacing: it does not
        vouch for the delay asked)."""
        return self._holds(step) and (self.fake_clock or step.paced)

    def _unpaced_words(self, step: Step) -> str:
        """What the host did to a step's spacing, in words."""
        return (f"at {_fmt(step.delay_us)} µs the host spaced the frames wider than asked in "
                f"{100 * (step.pacing_plans_slow_ratio or 0):.0f} % of the plans ("
                f"{100 * (step.pacing_slow_ratio or 0):.0f} % of {step.pacing_gaps} gaps; median "
                f"gap {_fmt(step.pacing_gap_p50_us or 0)} µs, 90 % at most "
                f"{_fmt(step.pacing_gap_p90_us or 0)} µs)")

    def _host_failed(self, step: Step) -> bool:
        """Whether, on the real clock, a step failed the host's own criteria
        (whatever else it failed: the devices' figures are then the host's
        stalls' as much as theirs)."""
        return not self.fake_clock and any(name in _HOST for name in step.failed)

    def _host_words(self, step: Step) -> str:
        """What a step's failure says of the host (the real clock) or, under
        a fake clock, of the plan (the engine takes no time there: only its
        own waits overrun)."""
        period = 1e3 / step.rate_hz
        longest = "-" if step.period_max_us is None else f"{step.period_max_us / 1e3:.1f} ms"
        if self.fake_clock:
            return (f"the plan does not fit the period ({100 * step.overrun_ratio:.1f} % of cycles "
                    f"overran; longest period {longest} against {period:.1f} ms)")
        return (f"the host could not hold its own loop ({100 * step.overrun_ratio:.1f} % of cycles "
                f"overran, {step.host_stalls} stalled; longest period {longest} against "
                f"{period:.1f} ms)")

    def _procedure(self, spec: SystemSpec, result: TuneResult) -> None:
        settings = self.settings
        margin = settings.margin
        target = self._target
        r0, r_max = self._start_and_max(spec)
        frames = self._frames = _frames_per_cycle(spec)
        period_us = 1e6 / (target.loop_rate_hz if target.per_device else r0)
        d0 = max(settings.start_delay_us or 0.0, settings.min_delay_us)
        # an upward search stops where a cycle's frames span half the period
        d_top = settings.max_delay_us if settings.max_delay_us is not None else (
            min(100_000.0, math.floor(period_us / 2 / (frames - 1))) if frames > 1 else d0)
        d_top = max(d_top, d0)
        result.start_rate_hz, result.max_rate_hz, result.start_delay_us = r0, r_max, d0

        # 1. verify: every device answers in time at the starting point
        first = self._test("verify", r0, d0)
        if not self._holds(first) and "host" in first.failed:
            # a longer delay only adds waits a stalling host overruns: no search
            result.host_limited = True
            devices = [f for name, f in zip(first.failed, first.failures) if name not in _HOST]
            result.reason = (f"the host is the limit: at the starting point ({_fmt(r0)} Hz, "
                             f"{_fmt(d0)} µs) {self._host_words(first)}; "
                             + (f"what the devices showed there ({'; '.join(devices)}) cannot be "
                                "told from the host's stalls, and " if devices else
                                "the devices held over the cycles it met, but ")
                             + "no edge can be found while the host misses its own deadlines: tune "
                               "on a quieter machine, lower --start-rate, or see docs/timing.md "
                               "(precise waits, priority)")
            return
        if not self._holds(first) and d0 >= d_top:
            result.reason = (f"not stable at the starting point ({_fmt(r0)} Hz, {_fmt(d0)} µs): "
                             f"{'; '.join(first.failures)}"
                             + ("" if frames > 1 else "; a single device: no delay can help")
                             + "; lower the start rate, and check that every device is powered "
                               "and wired")
            return

        # 2. delay: down from a start that holds, up from one that does not
        def at_r0(delay: float) -> Step:
            return self._test("delay", r0, delay)

        if self._vouches(first):
            edge = self._edge(d0, first, at_r0, self._delay_down, self._delay_between,
                              self._vouches)
        else:
            edge = self._edge(d0, first, at_r0, lambda d: self._delay_up(d, d_top),
                              self._delay_between, self._vouches)
        # the steps the devices held but the host did not pace: they vouch for the
        # spacing it achieved, not for their delay
        unpaced = sorted((s for s in self._steps if s.phase in ("verify", "delay") and not s.retried
                          and s.rate_hz == r0 and self._holds(s) and not self._vouches(s)),
                         key=lambda s: s.delay_us)
        if edge.good is None:
            bad = edge.bad_step or first
            result.reason = (f"no delay from {_fmt(d0)} to {_fmt(d_top)} µs held at {_fmt(r0)} Hz "
                             f"(at {_fmt(edge.bad or d0)} µs: {'; '.join(bad.failures)}); lower the "
                             "start rate, and check that every device is powered and wired")
            if "host" in bad.failed:
                result.host_limited = True
                result.reason = (f"the host is the limit: at {_fmt(edge.bad or d0)} µs "
                                 f"{self._host_words(bad)}; " + result.reason.replace(
                                     "; lower the start rate, and check that every device is "
                                     "powered and wired", "; tune on a quieter machine, or lower "
                                     "--start-rate"))
            elif unpaced:
                result.host_limited = True
                result.reason = (f"the host is the limit: the devices held at {_fmt(r0)} Hz only "
                                 f"where the host did not pace the frames at the asked delay "
                                 f"({self._unpaced_words(unpaced[-1])}): no delay was verified; "
                                 "tune on a quieter machine, or see docs/timing.md (precise "
                                 "waits, priority)")
            return
        stable_d = edge.good
        delay_edge_found = edge.bad is not None
        below = [s for s in unpaced if s.delay_us < stable_d]
        delay_host_limited = bool(below)
        delay_host_gap_us = below[0].pacing_gap_p50_us if below else None
        d_rec = float(math.ceil(stable_d * margin)) if delay_edge_found else stable_d
        d_rec = min(d_rec, 100_000.0)

        # 3. rate: step up at the recommended delay, then bisect
        base = self._test("rate", r0, d_rec)
        if not self._holds(base):
            result.reason = (f"not stable at {_fmt(r0)} Hz with the recommended delay "
                             f"{_fmt(d_rec)} µs ({'; '.join(base.failures)}), though "
                             f"{_fmt(stable_d)} µs was: the stable delays do not form one range "
                             "here; try a larger margin or start delay")
            return
        rate_edge = self._edge(r0, base, lambda r: self._test("rate", r, d_rec),
                               lambda r: self._rate_up(r, r_max), self._rate_between)
        assert rate_edge.good is not None  # the base held
        stable_r = rate_edge.good
        unstable = rate_edge.bad_step
        limited_by = ["max_rate"] if unstable is None else list(unstable.failed)
        # the host set the edge: only its criteria failed above it, or it stalled in
        # most of that step's cycles (what the devices showed there is its stalls')
        host_limited = unstable is not None and not self.fake_clock and (
            unstable.host_only or "host" in unstable.failed)
        timing_bound = any(name in _TIMING for name in limited_by)
        if timing_bound:
            r_rec = target.down(stable_r / margin)
            rule = (f"delay: the smallest stable delay x {margin:g}; rate: the highest stable "
                    f"rate / {margin:g} (limited by {', '.join(limited_by)})")
        else:
            r_rec = stable_r
            why = ("no rate up to the maximum tried failed" if unstable is None
                   else "only the bus-load ceiling limits it, a bound of its own")
            rule = (f"delay: the smallest stable delay x {margin:g}; rate: the highest stable "
                    f"rate as is ({why})")
        if not delay_edge_found:
            rule = rule.replace(f"the smallest stable delay x {margin:g}",
                                f"stable down to {_fmt(stable_d)} µs, the smallest tried, as is")
        notes: list[str] = []
        result.device_edges = {"delay_edge_us": stable_d, "delay_edge_found": delay_edge_found,
                               "rate_edge_hz": stable_r, "rate_limited_by": limited_by,
                               "delay_host_limited": delay_host_limited,
                               "delay_host_gap_us": delay_host_gap_us}
        if delay_host_limited:
            notes.append(f"the host limits the delay: {self._unpaced_words(below[0])}, so the "
                         f"devices held there at the spacing it achieved, not at the delay; "
                         f"{_fmt(stable_d)} µs is the smallest delay the host paced and the "
                         "devices held, their own edge may be lower (a quieter host, "
                         "docs/timing.md)")
            rule += (f"; the delay edge is the host's: below {_fmt(stable_d)} µs it did not pace "
                     "at the delay asked")
        # the host's own ceiling: the lowest rate at which its loop overran while
        # the devices held (their verdicts taken over the cycles it met)
        ran = [s for s in self._steps if not s.retried and s.cycles]
        host_ceiling = min((s.rate_hz for s in ran if "overruns" in s.failed and self._holds(s)),
                           default=None)
        if host_ceiling is not None and r_rec >= host_ceiling:
            held = [s.rate_hz for s in ran if "overruns" not in s.failed and self._holds(s)
                    and s.rate_hz < host_ceiling and s.delay_us == d_rec]
            if not held:
                worst = min((s for s in ran if "overruns" in s.failed), key=lambda s: s.rate_hz)
                result.host_limited = True
                result.reason = (f"the host is the limit: its loop overran at every rate tried "
                                 f"({self._host_words(worst)} at {_fmt(worst.rate_hz)} Hz); the "
                                 f"devices' own edges, over the cycles it met: delay "
                                 f"{_fmt(stable_d)} µs at {_fmt(r0)} Hz, rate {_fmt(stable_r)} Hz "
                                 f"(above it: {', '.join(limited_by)}); tune on a quieter machine, "
                                 "or see docs/timing.md (precise waits, priority)")
                return
            r_rec = target.down(max(held)) if target.per_device else max(held)
            host_limited = True
            notes.append(f"the host limits the rate: its loop overran from {_fmt(host_ceiling)} Hz "
                         f"on, while the devices held up to {_fmt(stable_r)} Hz over the cycles it "
                         f"met: recommended {_fmt(r_rec)} Hz, the highest rate it held")
            rule += f"; rate lowered to {_fmt(r_rec)} Hz, the host's"
        if host_limited and unstable is not None:
            notes.append(f"the host limits the rate: above {_fmt(stable_r)} Hz "
                         f"{self._host_words(unstable)}; the devices held every rate tried up to "
                         f"{_fmt(unstable.rate_hz)} Hz over the cycles it met, so their own limit "
                         "is higher; a quieter host (docs/timing.md) moves it")
        elif unstable is not None and self._host_failed(unstable):
            notes.append(f"above {_fmt(stable_r)} Hz the host also failed its own deadlines "
                         f"({self._host_words(unstable)}): what the devices showed there is "
                         "partly its stalls")
        stalled = [s for s in self._steps if s.host_stalls and not s.retried]
        if stalled and not self.fake_clock:
            worst = max(stalled, key=lambda s: s.host_stalls / max(s.cycles, 1))
            notes.append(f"the host stalled in {len(stalled)} step(s) (at {_fmt(worst.rate_hz)} Hz "
                         f"{worst.host_stalls} of {worst.cycles} cycles, longest period "
                         f"{(worst.period_max_us or 0) / 1e3:.1f} ms against "
                         f"{1e3 / worst.rate_hz:.1f} ms): the replies of those cycles were "
                         "judged apart, as the host's (host_missed, host_late)")

        # 4. confirm, with all devices, for longer; lower the rate if it fails
        confirmed = False
        failed_at: list[str] = []
        confirm: Step | None = None
        for attempt in range(_CONFIRM_TRIES):
            confirm = self._test("confirm", r_rec, d_rec, window_s=settings.confirm_window_s)
            if confirm.stable:
                confirmed = True
                break
            failed_at.append(f"{_fmt(r_rec)} Hz ({'; '.join(confirm.failures)})")
            lower = target.down(r_rec / margin)
            if lower >= r_rec or attempt + 1 == _CONFIRM_TRIES:
                break
            notes.append(f"the confirmation at {_fmt(r_rec)} Hz failed "
                         f"({'; '.join(confirm.failures)}): lowered to {_fmt(lower)} Hz")
            r_rec = lower
        if not confirmed:
            host = [n for n in notes if "host" in n]
            result.host_limited = host_limited or (confirm is not None and self._host_failed(confirm))
            result.reason = (("the host is the limit: " if result.host_limited else "")
                             + f"the recommendation did not hold for "
                             f"{_fmt(settings.confirm_window_s)} s at {', nor at '.join(failed_at)}"
                             + (f"; {host[0]}" if host else "")
                             + ": a longer --window lets the steps see what the confirmation saw")
            return
        assert confirm is not None
        if spec.tx.mode == "blocking" and d_rec > 0 and (frames - 1) * d_rec * 1e-6 * r_rec > 0.25:
            notes.append(f"a plan of {frames} frames at {_fmt(d_rec)} µs takes over a quarter of "
                         "the period in tx.mode blocking: tx.mode scheduled gives it back to the "
                         "loop (docs/timing.md)")
        rec = Recommendation(
            rate_hz=r_rec, delay_us=d_rec, rate_key=target.key,
            devices=[spec.devices[i].name for i in target.devices],
            delay_edge_us=stable_d, delay_edge_found=delay_edge_found, rate_edge_hz=stable_r,
            rate_limited_by=limited_by, margin=margin, rule=rule, confirmed=confirmed, notes=notes,
            host_limited=host_limited, host_ceiling_hz=host_ceiling,
            delay_host_limited=delay_host_limited, delay_host_gap_us=delay_host_gap_us)
        result.recommendation = rec

        # 5. the frame timeout: the longest time in the TX path at the recommendation
        if settings.tune_frame_timeout:
            self._frame_timeout(spec, rec, confirm)

        # 6. optionally, a grid over what was explored, to map the stable region
        if settings.grid:
            ran = [s for s in self._steps if "budget" not in s.failed and s.phase != "timeout"]
            delays = [s.delay_us for s in ran]
            rates = [s.rate_hz for s in ran]
            # the recommendation's row and column too: its cells are measured, not guessed
            grid_rates = sorted({r_rec, *(target.down(r) if target.per_device else
                                          _nice_rate(r, down=False) for r in
                                          _spread(min(rates), max(rates), settings.grid,
                                                  geometric=True))})
            grid_delays = sorted({d_rec, *(round(d, 1) for d in
                                           _spread(min(delays), max(delays), settings.grid,
                                                   geometric=False))})
            for rate in grid_rates:
                for delay in grid_delays:
                    result.grid.append((rate, delay))
                    self._test("grid", rate, delay)

    def _frame_timeout(self, spec: SystemSpec, rec: Recommendation, confirm: Step) -> None:
        """Size the frame timeout from the confirmation's longest time in the
        TX path, at least one cycle's frames on the wire, times the margin;
        run it once at the recommendation: no send may be refused."""
        from canplug.frame_timing import frame_time_ns

        # the TX path's own figure where it gives one (the simulator's): a timed send
        # on a busy host also holds the host's preemption, which no timeout is for
        measured = confirm.residence_max_us or confirm.send_wait_max_us or 0.0
        if confirm.residence_max_us:
            basis = measured
            rec.frame_timeout_rule = (
                f"the longest time a command spent in the host's TX path, from its send until "
                f"it was complete on the wire: {measured:.0f} µs x {rec.margin:g}"
                + ("" if not confirm.residence_stalled_max_us
                   or confirm.residence_stalled_max_us <= measured else
                   f" (up to {confirm.residence_stalled_max_us:.0f} µs in the host's stalls, "
                   "left out: a catch-up's wait is the host's)"))
        else:
            # the TX path does not say when a frame left: its longest send, at
            # least the time the bus takes to carry one cycle's frames (what a send
            # may wait for room while the frames before it go)
            cycle_us = max(
                2 * sum(1 for d in spec.devices if spec.bus_of(d) == b.name)
                * frame_time_ns(8, bitrate=b.bitrate, worst_case=True) / 1e3 for b in spec.bus_specs)
            basis = max(measured, cycle_us)
            rec.frame_timeout_rule = (
                f"the longest send ({measured:.0f} µs), at least one cycle's frames on the wire "
                f"({cycle_us:.0f} µs), x {rec.margin:g}")
        timeout_ms = min(_MAX_FRAME_TIMEOUT_MS, math.ceil(basis * rec.margin / 10) / 100)
        rec.frame_timeout_edge_us = round(measured, 1)
        check = self._test("timeout", rec.rate_hz, rec.delay_us, frame_timeout_ms=timeout_ms)
        if check.stable and not check.tx_errors:
            rec.frame_timeout_ms = timeout_ms
        else:
            rec.notes.append(f"the frame timeout {_fmt(timeout_ms)} ms did not hold at the "
                             f"recommendation ({'; '.join(check.failures) or f'{check.tx_errors} '}"
                             f"{'sends refused' if check.tx_errors else ''}): tx.frame_timeout_ms "
                             "is left as configured")

    # ---- one step -------------------------------------------------------------
    def _test(self, phase: str, rate: float, delay: float, *, window_s: float | None = None,
              frame_timeout_ms: float | None = None) -> Step:
        """Run (or recall: a point is run once, except to confirm) one step."""
        if self._stop:
            raise _Stopped
        key = (rate, delay, frame_timeout_ms)
        if phase != "confirm" and key in self._cache:
            return self._cache[key]
        window = self.settings.window_s if window_s is None else window_s
        retries = self.settings.retries
        attempts = 1 + (retries if retries is not None else 0 if self.fake_clock else 1)
        for attempt in range(attempts):
            if attempt:
                self._steps[-1].retried = True
            step = Step(len(self._steps) + 1, phase, rate, delay, window, attempt=attempt + 1,
                        frame_timeout_ms=frame_timeout_ms)
            self.observer.step_started(step.index, phase, rate, delay, window)
            self._run_step(step)
            if self._stop:
                step.interrupted = True
            self._steps.append(step)
            self.observer.step_done(step)
            if step.interrupted:
                raise _Stopped
            if self._holds(step) or "budget" in step.failed:  # a refusal is the same every time
                break
        if phase != "confirm":
            self._cache[key] = step
        return step

    def _step_config(self, step: Step) -> Path:
        data = _deep_copy(self._data)
        target = self._target
        if target.per_device:
            for index in target.devices:
                data["devices"][index]["command_rate_hz"] = step.rate_hz
        else:
            loop = data.get("loop")
            data["loop"] = {**(loop if isinstance(loop, dict) else {}), "rate_hz": step.rate_hz}
        tx = data.get("tx")
        data["tx"] = {**(tx if isinstance(tx, dict) else {}), "inter_frame_delay_us": step.delay_us}
        if step.frame_timeout_ms is not None:
            data["tx"]["frame_timeout_ms"] = step.frame_timeout_ms
        if self.fake_clock:
            _sweep_converter_phases(data, step.window_s)
        assert self._workdir is not None
        path = self._workdir / f"step-{step.index}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True), encoding="utf-8")
        return path

    def _run_step(self, step: Step) -> None:
        from canplug.app import build_app
        from canplug.clock import FakeClock

        path = self._step_config(step)
        try:
            # a step is a probe: one past the edge (a plan that cannot fit) is run, to count
            # how it fails, not refused as check refuses it
            app = build_app(path, self.registry, clock=FakeClock() if self.fake_clock else None,
                            probe=True, bus_override=self.bus_override)
        except ConfigError as exc:
            if exc.key_path is not None and exc.key_path.endswith("bitrate"):
                step.failed.append("budget")  # the bus budget refuses the rate outright
                step.failures.append(f"budget: {exc.message.split('; expected')[0]}")
                return
            raise ConfigError(f"at {_fmt(step.rate_hz)} Hz and {_fmt(step.delay_us)} µs: "
                              f"{exc.message}", file=str(self.config),
                              key_path=exc.key_path) from None
        recorder: Recorder | None = None
        try:
            self._app = app
            app.open()
            if self.on_open is not None:
                self.on_open(app)
            if self._stop:
                return
            for bus in app.system.buses.values():
                bus.time_sends = True  # how long the TX path took each frame: the frame timeout
            recorder = Recorder(app)
            for warning in app.activate():
                if warning not in self._warnings:
                    self._warnings.append(warning)
            window = step.window_s
            last = [0.0]
            progress_every = max(window / 50, 1e-3) if self.fake_clock else 0.5

            def each_cycle(loop: Any) -> None:
                assert recorder is not None
                recorder.cycle(loop)
                elapsed = loop.last_cycle_s or 0.0
                # on the real clock, each report costs the loop its time (a progress
                # bar's refresh is ~0.6 ms): twice a second at most
                if elapsed - last[0] >= progress_every:
                    last[0] = elapsed
                    self.observer.step_progress(min(1.0, elapsed / window) if window else 1.0)

            # the start-up (enable frames, then the first commands right behind
            # them) and the backlog it leaves are told apart by measure(): the
            # window judges the steady state
            app.loop.run(cycles=WARMUP_CYCLES, on_status=each_cycle, status_interval_s=1e-9)
            # the TX path's longest times from here: the enable frames and the first
            # commands back to back are a burst the steady state never sends
            if app.sim is not None:
                app.sim.clear_residence()
                app.sim.log_residences(True)
            for bus in app.system.buses.values():
                bus.counters.tx_wait_max_ns = 0
            # the gaps the host achieves between a plan's frames, against the asked delay
            executors = list(app.system.executors.values())
            for executor in executors:
                executor.pacing = Pacing()
            if not self._stop:
                app.loop.run(duration_s=window, on_status=each_cycle, status_interval_s=1e-9)
            pacing = merge_pacing([e.pacing for e in executors if e.pacing is not None])
            for executor in executors:
                executor.pacing = None
            snapshot = app.snapshot()
            sim_stats = app.sim.stats() if app.sim is not None else None
            residences = app.sim.residences() if app.sim is not None else []
            if app.sim is not None:
                app.sim.log_residences(False)
        finally:
            self._app = None
            if recorder is not None:
                recorder.detach()
            app.stop()  # the exit frames, whatever happened
        assert recorder is not None
        period = round(1e9 / app.loop.rate_hz)
        measured = measure(recorder, period, window_cycles=round(step.window_s * app.loop.rate_hz),
                           host_stalls=not self.fake_clock, residences=residences)
        judge(step, snapshot, self.settings.criteria, self._ceilings, sim_stats, window=measured,
              pacing=pacing)


def _sweep_converter_phases(data: dict[str, Any], window_s: float) -> None:
    """Under simulated time the host's cycles meet a converter's polls at the
    phases an exact clock repeats (a 10 ms period on a 1 ms poll: one phase
    only); a real converter's clock drifts against the host's. Unless the
    configuration says how much, its clock is set to drift one poll per
    window (slower: at worst the edge found is a little high), so a step
    meets every phase."""
    listed = data.get("buses")
    buses: list[Any] = listed if isinstance(listed, list) else [data.get("bus")]
    for bus in buses:
        sim = bus.get("sim") if isinstance(bus, dict) else None
        converter = sim.get("converter") if isinstance(sim, dict) else None
        if not isinstance(converter, dict) or converter.get("drift_ppm") is not None:
            continue
        poll_us = float(converter.get("poll_interval_us", 1000.0))
        converter["drift_ppm"] = min(10_000.0, round(poll_us / (window_s * 1e6) * 1e6, 3))


def _frames_per_cycle(spec: SystemSpec) -> int:
    """The most devices on one bus: a cycle's frames there when all are due."""
    return max(sum(1 for d in spec.devices if spec.bus_of(d) == b.name) for b in spec.bus_specs)


def _spread(lo: float, hi: float, count: int, *, geometric: bool) -> list[float]:
    """``count`` values from ``lo`` to ``hi`` (geometric when both are > 0)."""
    if count <= 1 or hi <= lo:
        return [lo]
    if geometric and lo > 0:
        ratio = (hi / lo) ** (1 / (count - 1))
        return [lo * ratio**i for i in range(count)]
    return [lo + (hi - lo) * i / (count - 1) for i in range(count)]


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deep_copy(v) for v in value]
    return value


def tune(config: str | Path, registry: Registry, settings: TuneSettings | None = None, *,
         fake_clock: bool = False, observer: TuneObserver | None = None) -> TuneResult:
    """:class:`Tuner` in one call."""
    return Tuner(config, registry, settings, fake_clock=fake_clock, observer=observer).run()
