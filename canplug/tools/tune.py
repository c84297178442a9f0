"""The tuning procedure of the design article, automated (``canplug tune``).

The right command rate and inter-frame delay depend on the adapter, the bus
and each device's firmware, so they are measured, not guessed. Against the
configured bus (simulated with ``simulate: true``, or real), with every
device enabled at every step, :class:`Tuner`:

1. **verify**: runs the engine at a conservative point (a low command rate,
   a generous ``tx.inter_frame_delay_us``) and checks every device answers;
2. **delay**: at that rate, steps the delay down (divided by ``delay_step``
   each step) until a step fails, then bisects between the last stable and
   the first unstable delay: the smallest stable delay is the delay edge;
3. **rate**: at the recommended delay (the edge times the margin), steps
   the rate up (times ``rate_step``) until a step fails, and bisects: the
   highest stable rate is the rate edge;
4. **confirm**: runs the recommendation (the rate edge divided by the margin)
   for a longer window; if it fails, lowers the rate by the margin again.

A step is the real engine (:func:`canplug.app.build_app` on the configuration
with the step's rate and delay, the demo controller of ``canplug run``) for
a short window, judged by four criteria, each with a threshold
(:class:`Criteria`): missed replies (the worst device's share of commands
without a reply), stale events, loop overruns (share of cycles) and the
measured bus load against a ceiling. Every step's system is shut down (its
devices' exit frames sent) before the next is built, and :meth:`Tuner.stop`
(a signal handler may call it) ends the current step the same way.

Under a :class:`canplug.FakeClock` (``fake_clock=True``, simulated
configurations only) a tune is deterministic and takes no real time beyond
the engine's own work; on the real clock it measures what the host can hold.
See ``docs/tuning.md``.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from canplug.errors import ConfigError

if TYPE_CHECKING:
    from canplug.app import App
    from canplug.config import BusOverride
    from canplug.config_model import SystemSpec
    from canplug.plugins import Registry

__all__ = ["Criteria", "TuneSettings", "Step", "Recommendation", "TuneResult", "TuneObserver",
           "Tuner", "tune", "judge", "DEFAULT_MARGIN", "WARMUP_CYCLES", "counters"]

DEFAULT_MARGIN = 1.25
"""The default safety margin: the recommended delay is the smallest stable
delay times it, the recommended rate the highest stable rate divided by it."""


_DELAY_FLOOR_US = 4.0
"""Below this a delay step goes straight to the smallest delay (0 by
default): a few microseconds are within a host's timing noise."""
WARMUP_CYCLES = 2
"""Cycles after the enable frames that a step does not judge: the first
commands follow the enable frames one delay behind, the enable replies
among them, and the first cycle's misses are counted in the second."""
_CONFIRM_TRIES = 3
_DEFAULT_START_DELAY_US = 1000.0
_TIMING = ("missed", "stale", "overruns")
"""The criteria whose edge moves with the hardware's and the host's timing:
the margin is taken from them. The bus-load ceiling is a bound of its own."""


@dataclass(frozen=True)
class Criteria:
    """When a step is stable: every threshold holds."""

    max_missed_ratio: float = 0.001
    """Most commands without a reply, as a share of a device's commands (the
    worst device's): a miss is a command whose reply did not come before the
    next command, or a command that was never sent (a skipped frame)."""
    max_stale_events: int = 0
    """Most stale and lost events, all devices together (a device not ``ok``
    when a step ends counts as one)."""
    max_overrun_ratio: float = 0.01
    """Most loop overruns, as a share of cycles."""
    max_load_percent: float | None = None
    """Ceiling of the measured bus load (per bus, nominal bits); ``None``:
    each bus's ``warn_load_percent`` (70 % by default)."""

    def check(self) -> None:
        """Raise :class:`ValueError` naming a threshold out of its range."""
        if not (math.isfinite(self.max_missed_ratio) and 0 <= self.max_missed_ratio < 1):
            raise ValueError(f"max_missed_ratio: expected 0 <= ratio < 1, found {self.max_missed_ratio}")
        if self.max_stale_events < 0:
            raise ValueError(f"max_stale_events: expected >= 0, found {self.max_stale_events}")
        if not (math.isfinite(self.max_overrun_ratio) and 0 <= self.max_overrun_ratio < 1):
            raise ValueError(f"max_overrun_ratio: expected 0 <= ratio < 1, found {self.max_overrun_ratio}")
        load = self.max_load_percent
        if load is not None and not (math.isfinite(load) and 0 < load <= 100):
            raise ValueError(f"max_load_percent: expected 0 < percent <= 100, found {load}")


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
    """The generous inter-frame delay of the first step; ``None``: 1000 µs, or
    less if a cycle's frames would then span more than half the period (of
    the loop at the starting rate, or of the fixed loop with per-device
    command rates)."""
    min_delay_us: float = 0.0
    """The smallest delay tried."""
    delay_step: float = 2.0
    """Each delay step divides the delay by this."""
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
        positive("start_delay_us", self.start_delay_us, upper=100_000)
        start = _DEFAULT_START_DELAY_US if self.start_delay_us is None else self.start_delay_us
        if not (math.isfinite(self.min_delay_us) and 0 <= self.min_delay_us <= start):
            raise ValueError(f"min_delay_us: expected 0 <= delay <= the start delay "
                             f"({start:g} µs), found {self.min_delay_us}")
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
class Step:
    """One run of the engine at one point, and its verdict."""

    index: int
    phase: str
    """``verify``, ``delay``, ``rate``, ``confirm`` or ``grid``."""
    rate_hz: float
    delay_us: float
    window_s: float
    cycles: int = 0
    commands: int = 0
    """Commands owing a reply, every device together (sent or not)."""
    missed: int = 0
    startup_missed: int = 0
    """Replies missed in the first :data:`WARMUP_CYCLES` cycles (the enable
    frames and the first commands, back to back): shown, not judged."""
    worst_missed_ratio: float | None = None
    """The worst device's share of commands without a reply (``None``: no
    device owes replies)."""
    worst_device: str | None = None
    stale_events: int = 0
    """Stale and lost events, plus one for each device not ``ok`` when the
    step ends (a device that never became healthy has no event of its own)."""
    unhealthy: list[str] = field(default_factory=list)
    """The devices not ``ok`` when the step ended."""
    overruns: int = 0
    period_max_us: float | None = None
    """The loop's longest period: far above the nominal one, the host stalled."""
    load_percent: float | None = None
    """The most loaded bus's measured load, % of its bitrate (nominal bits)."""
    load_bus: str | None = None
    sim_rx_dropped: int | None = None
    """Simulated configurations: frames the devices' firmware dropped (a
    cause, not a criterion: the host cannot see it on hardware)."""
    failures: list[str] = field(default_factory=list)
    """The criteria that failed, each ``name: measured > threshold``."""
    failed: list[str] = field(default_factory=list)
    """Their names (``missed``, ``stale``, ``overruns``, ``load``, ``budget``)."""
    interrupted: bool = False
    attempt: int = 1
    """Which attempt at this point it is (see :attr:`TuneSettings.retries`)."""
    retried: bool = False
    """It failed and was run again: the point's verdict is the next attempt's."""
    unix_s: float | None = None
    """Wall-clock time of the snapshot that ended the step (as a snapshot's
    ``unix_s``), to join the step with recordings and logs."""

    @property
    def stable(self) -> bool:
        """Whether every criterion held (and the step ran to its end)."""
        return not self.failed and not self.interrupted

    @property
    def reply_ratio(self) -> float | None:
        """The worst device's share of commands answered."""
        return None if self.worst_missed_ratio is None else 1.0 - self.worst_missed_ratio

    @property
    def overrun_ratio(self) -> float:
        """Overruns as a share of cycles."""
        return self.overruns / self.cycles if self.cycles else 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, with the verdict."""
        out = asdict(self)
        out["stable"] = self.stable
        out["reply_ratio"] = self.reply_ratio
        out["overrun_ratio"] = self.overrun_ratio
        return out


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
        self._cache: dict[tuple[float, float], Step] = {}
        self._steps: list[Step] = []
        self._data: dict[str, Any] = {}
        self._workdir: Path | None = None
        self._ceilings: dict[str, float] = {}
        self._warnings: list[str] = []
        self._target = _RateTarget("loop.rate_hz", (), 0.0)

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

    def _procedure(self, spec: SystemSpec, result: TuneResult) -> None:
        settings = self.settings
        margin = settings.margin
        target = self._target
        r0, r_max = self._start_and_max(spec)
        d0 = settings.start_delay_us
        if d0 is None:
            # generous, but a cycle's frames within half the period
            frames = _frames_per_cycle(spec)
            period_us = 1e6 / (target.loop_rate_hz if target.per_device else r0)
            d0 = _DEFAULT_START_DELAY_US
            if frames > 1:
                d0 = min(d0, math.floor(period_us / 2 / (frames - 1)))
            d0 = max(d0, settings.min_delay_us)
        result.start_rate_hz, result.max_rate_hz, result.start_delay_us = r0, r_max, d0

        # 1. verify: every device answers at the conservative point
        first = self._test("verify", r0, d0)
        if not first.stable:
            result.reason = (f"not stable at the starting point ({_fmt(r0)} Hz, {_fmt(d0)} µs): "
                             f"{'; '.join(first.failures)}; lower the start rate or raise the "
                             "start delay, and check that every device is powered and wired")
            return

        # 2. delay: step down at the starting rate, then bisect
        stable_d, unstable_d = d0, None
        while stable_d > settings.min_delay_us:
            d = stable_d / settings.delay_step
            if d < max(_DELAY_FLOOR_US, settings.min_delay_us):
                d = settings.min_delay_us
            step = self._test("delay", r0, round(d, 1))
            if step.stable:
                stable_d = step.delay_us
            else:
                unstable_d = step.delay_us
                break
        if unstable_d is not None:
            while True:
                lo, hi = unstable_d, stable_d
                if hi - lo <= max(settings.precision * hi, 1.0):
                    break
                step = self._test("delay", r0, round((lo + hi) / 2, 1))
                if step.stable:
                    stable_d = step.delay_us
                else:
                    unstable_d = step.delay_us
        delay_edge_found = unstable_d is not None
        d_rec = float(math.ceil(stable_d * margin)) if delay_edge_found else stable_d
        d_rec = min(d_rec, 100_000.0)

        # 3. rate: step up at the recommended delay, then bisect
        base = self._test("rate", r0, d_rec)
        if not base.stable:
            result.reason = (f"not stable at {_fmt(r0)} Hz with the recommended delay "
                             f"{_fmt(d_rec)} µs ({'; '.join(base.failures)}), though "
                             f"{_fmt(stable_d)} µs was: the stable delays do not form one range "
                             "here; try a larger margin or start delay")
            return
        stable_r = r0
        unstable: Step | None = None
        while stable_r < r_max:
            r = min(stable_r * settings.rate_step, r_max)
            r = target.down(r) if target.per_device else _nice_rate(r, down=False)
            if r <= stable_r:
                break
            step = self._test("rate", r, d_rec)
            if step.stable:
                stable_r = step.rate_hz
            else:
                unstable = step
                break
        if unstable is not None:
            while True:
                mid = target.between(stable_r, unstable.rate_hz, settings.precision)
                if mid is None:
                    break
                step = self._test("rate", mid, d_rec)
                if step.stable:
                    stable_r = step.rate_hz
                else:
                    unstable = step
        limited_by = ["max_rate"] if unstable is None else list(unstable.failed)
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

        # 4. confirm, with all devices, for longer; lower the rate if it fails
        confirmed = False
        failed_at: list[str] = []
        for attempt in range(_CONFIRM_TRIES):
            step = self._test("confirm", r_rec, d_rec, window_s=settings.confirm_window_s)
            if step.stable:
                confirmed = True
                break
            failed_at.append(f"{_fmt(r_rec)} Hz ({'; '.join(step.failures)})")
            lower = target.down(r_rec / margin)
            if lower >= r_rec or attempt + 1 == _CONFIRM_TRIES:
                break
            notes.append(f"the confirmation at {_fmt(r_rec)} Hz failed "
                         f"({'; '.join(step.failures)}): lowered to {_fmt(lower)} Hz")
            r_rec = lower
        stalls = [s for s in self._steps if "missed" in s.failed and s.period_max_us is not None
                  and s.period_max_us > 2e6 / s.rate_hz]
        if stalls and not self.fake_clock:
            worst = max(stalls, key=lambda s: s.period_max_us or 0.0)
            notes.append(f"{len(stalls)} step(s) missed replies while the host stalled "
                         f"(at {_fmt(worst.rate_hz)} Hz the longest period was "
                         f"{(worst.period_max_us or 0) / 1e3:.1f} ms against "
                         f"{1e3 / worst.rate_hz:.1f} ms): a cycle that starts late may command "
                         "before the previous reply is back, so some misses may be the host's, "
                         "not the bus's; tune on a quiet machine, or see docs/timing.md")
        if not confirmed:
            stalled = [n for n in notes if "host stalled" in n]
            result.reason = (f"the recommendation did not hold for {_fmt(settings.confirm_window_s)} s "
                             f"at {', nor at '.join(failed_at)}"
                             + (f"; {stalled[0]}" if stalled else "")
                             + ": a longer --window lets the steps see what the confirmation saw")
            return
        frames = _frames_per_cycle(spec)
        if spec.tx.mode == "blocking" and d_rec > 0 and (frames - 1) * d_rec * 1e-6 * r_rec > 0.25:
            notes.append(f"a plan of {frames} frames at {_fmt(d_rec)} µs takes over a quarter of "
                         "the period in tx.mode blocking: tx.mode scheduled gives it back to the "
                         "loop (docs/timing.md)")
        result.recommendation = Recommendation(
            rate_hz=r_rec, delay_us=d_rec, rate_key=target.key,
            devices=[spec.devices[i].name for i in target.devices],
            delay_edge_us=stable_d, delay_edge_found=delay_edge_found, rate_edge_hz=stable_r,
            rate_limited_by=limited_by, margin=margin, rule=rule, confirmed=confirmed, notes=notes)

        # 5. optionally, a grid over what was explored, to map the stable region
        if settings.grid:
            ran = [s for s in self._steps if "budget" not in s.failed]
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

    # ---- one step -------------------------------------------------------------
    def _test(self, phase: str, rate: float, delay: float, *, window_s: float | None = None) -> Step:
        """Run (or recall: a point is run once, except to confirm) one step."""
        if self._stop:
            raise _Stopped
        key = (rate, delay)
        if phase != "confirm" and key in self._cache:
            return self._cache[key]
        window = self.settings.window_s if window_s is None else window_s
        retries = self.settings.retries
        attempts = 1 + (retries if retries is not None else 0 if self.fake_clock else 1)
        for attempt in range(attempts):
            if attempt:
                self._steps[-1].retried = True
            step = Step(len(self._steps) + 1, phase, rate, delay, window, attempt=attempt + 1)
            self.observer.step_started(step.index, phase, rate, delay, window)
            self._run_step(step)
            if self._stop:
                step.interrupted = True
            self._steps.append(step)
            self.observer.step_done(step)
            if step.interrupted:
                raise _Stopped
            if step.stable or "budget" in step.failed:  # a refusal is the same every time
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
        try:
            self._app = app
            app.open()
            if self.on_open is not None:
                self.on_open(app)
            if self._stop:
                return
            for warning in app.activate():
                if warning not in self._warnings:
                    self._warnings.append(warning)
            window = step.window_s

            def progress(loop: Any) -> None:
                elapsed = loop.last_cycle_s or 0.0
                self.observer.step_progress(min(1.0, elapsed / window) if window else 1.0)

            # on the real clock, each report costs the loop its time (a progress bar's
            # refresh is ~0.6 ms): twice a second at most; simulated time costs nothing
            # the start-up (enable frames, then the first commands right behind them)
            # is counted apart: the window judges the steady state
            app.loop.run(cycles=WARMUP_CYCLES)
            baseline = counters(app)
            if not self._stop:
                app.loop.run(duration_s=window, on_status=progress,
                             status_interval_s=max(window / 50, 1e-3) if self.fake_clock else 0.5)
            snapshot = app.snapshot()
            sim_stats = app.sim.stats() if app.sim is not None else None
        finally:
            self._app = None
            app.stop()  # the exit frames, whatever happened
        judge(step, snapshot, self.settings.criteria, self._ceilings, sim_stats, baseline=baseline)


def counters(app: App) -> dict[str, Any]:
    """The counters :func:`judge` subtracts, now: the loop's cycles and overruns,
    each device's commands, misses and freshness events (cheap: no snapshot)."""
    loop = app.loop
    devices = {}
    for device in app.system.devices:
        events = device.counters()
        devices[device.name] = {"tx": device.tx, "unsent": device.unsent, "missed": device.missed,
                                "stale_events": events.stale_events,
                                "lost_events": events.lost_events}
    return {"loop": {"cycles": loop.cycles, "overruns": loop.overruns}, "devices": devices}


def judge(step: Step, snapshot: Mapping[str, Any], criteria: Criteria,
          load_ceilings: Mapping[str, float], sim_stats: Mapping[str, Any] | None = None, *,
          baseline: Mapping[str, Any] | None = None) -> None:
    """Fill ``step`` in from an engine's snapshot (:meth:`canplug.app.App.snapshot`,
    at the end of the step's window) and judge it by ``criteria``, each bus's
    load against its entry in ``load_ceilings`` (100 % if absent). The
    counters of ``baseline`` (:func:`counters`, at the start-up's end) are
    taken off (what they missed is :attr:`Step.startup_missed`); the
    simulator's counters (``sim_stats``), if given, add the firmware's drops."""
    base = baseline if baseline is not None else {}
    base_loop: Mapping[str, Any] = base.get("loop", {})
    base_devices: Mapping[str, Any] = base.get("devices", {})

    def was(name: str, key: str) -> int:
        return int(base_devices.get(name, {}).get(key, 0))

    loop = snapshot["loop"]
    unix = snapshot.get("unix_s")
    step.unix_s = float(unix) if isinstance(unix, (int, float)) else None
    step.cycles = int(loop["cycles"]) - int(base_loop.get("cycles", 0))
    step.overruns = int(loop["overruns"]) - int(base_loop.get("overruns", 0))
    step.period_max_us = loop.get("period_max_us")
    for name, device in snapshot["devices"].items():
        step.stale_events += (int(device["stale_events"]) + int(device["lost_events"])
                              - was(name, "stale_events") - was(name, "lost_events"))
        if device["health"] != "ok":
            step.stale_events += 1
            step.unhealthy.append(name)
        if not any(s["kind"] == "reply" for s in device["streams"].values()):
            continue
        step.startup_missed += was(name, "missed") + was(name, "unsent")
        owed = int(device["tx"]) + int(device["unsent"]) - was(name, "tx") - was(name, "unsent")
        missed = (int(device["missed"]) + int(device["unsent"])
                  - was(name, "missed") - was(name, "unsent"))
        step.commands += owed
        step.missed += missed
        ratio = missed / owed if owed else 1.0  # owing replies, commanded never: a failure
        if step.worst_missed_ratio is None or ratio > step.worst_missed_ratio:
            step.worst_missed_ratio, step.worst_device = ratio, name
    for name, bus in snapshot["buses"].items():
        load = bus.get("load_percent_measured")
        if load is None:
            continue
        ceiling = load_ceilings.get(name, 100.0)
        if step.load_percent is None or load > step.load_percent:
            step.load_percent, step.load_bus = float(load), name
        if load > ceiling:
            if "load" not in step.failed:
                step.failed.append("load")
            step.failures.append(f"load {load:.1f} % > {ceiling:g} % (bus {name})")
    if sim_stats is not None:
        step.sim_rx_dropped = sum(int(c["rx_dropped"]) for bus in sim_stats.values()
                                  for c in bus.get("devices", {}).values())
    worst = step.worst_missed_ratio
    if worst is not None and worst > criteria.max_missed_ratio:
        step.failed.insert(0, "missed")
        step.failures.insert(0, f"missed {100 * worst:.2f} % > {100 * criteria.max_missed_ratio:g} % "
                                f"({step.worst_device})")
    if step.stale_events > criteria.max_stale_events:
        step.failed.append("stale")
        step.failures.append(f"stale {step.stale_events} > {criteria.max_stale_events}"
                             + (f" ({', '.join(step.unhealthy)} not ok at the end)"
                                if step.unhealthy else ""))
    if step.overrun_ratio > criteria.max_overrun_ratio:
        step.failed.append("overruns")
        step.failures.append(f"overruns {100 * step.overrun_ratio:.2f} % > "
                             f"{100 * criteria.max_overrun_ratio:g} %")
    if step.cycles == 0:
        step.failed.append("overruns")
        step.failures.append("no cycle ran")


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


# ---- writing the recommendation into the configuration --------------------------


# ---- the plot ---------------------------------------------------------------------


