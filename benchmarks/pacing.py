"""TX pacing: canplug's deadline-based waits and scheduled mode against the
naive executor that calls ``time.sleep(delay)`` between frames, in one run.

Part 0, the machine: how often a thread that never sleeps is stalled anyway
(a pure spin loop for one second). No pacing can be more precise than this.

Part 1, gap accuracy: a burst of frames at a requested gap of 50, 100, 200 and
500 µs; the error of each gap (actual - requested) at p50 / p99 and p1
(negative: frames closer than requested, which pacing exists to prevent; a
host stall between the executor's clock read and the send can cause it), and
the CPU used,
for: the sleep-per-gap executor (default 50 µs timer slack); canplug's
``FrameExecutor.execute`` with the default ``timing`` (1 ns slack, adaptive
spin threshold at quantile 0.9, at most 200 µs); the same holding a PM QoS
CPU latency request of 0 (``timing.cpu_latency_us: 0``, if this process may);
and the floor, a pure spin (precise up to the machine's stalls, 100 % CPU).

Part 2, the control loop: 8 devices, 100 µs inter-frame gap, 1 kHz loop, for
``--seconds``: achieved rate, overrun fraction and CPU with TX mode
``scheduled`` (frames released in the loop's idle time) vs ``blocking`` with
the sleep-per-gap executor inside ``write()``, and the same loop with no gap.
The pacing CPU is what the waits between paced frames cost, metered around
each of them (the rest is the loop's work and its wait for the next cycle).
The loop's clocks are made from ``timing`` as ``canplug run`` makes them (its
wait for the next cycle covers 99 % of sleeps, the paced frames' waits 90 %).

A shared VM's noise moves from second to second, so every figure is the
median of ``--repeat`` runs, the variants interleaved within each repeat.

The device side is deliberately absent: frames go to a python-can virtual bus
nobody answers, so no simulator thread competes with the host for the GIL and
the figures are the host side's alone. The last line is a JSON summary.

    python benchmarks/pacing.py [--seconds 2] [--frames 2000] [--repeat 3]
                                [--spin-quantile Q | --spin-us US] [--priority P]
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import can

from canplug import (CanBus, CanSystem, ControlLoop, ExecuteResult, FrameExecutor, MonotonicClock,
                     WritePlan, load_config_text, load_plugins)
from canplug.clock import Clock, reduce_timer_slack
from canplug.loop import percentile
from canplug.realtime import RealtimeSettings
from canplug.config_model import TimingSpec

_channels = itertools.count()


class SleepingExecutor:
    """The baseline: send, then ``time.sleep(delay)``, frame after frame.
    ``wait_cpu_ns`` is the CPU its waits cost."""

    def __init__(self, bus: CanBus) -> None:
        self.bus = bus
        self.wait_cpu_ns = 0

    def execute(self, plan: WritePlan) -> ExecuteResult:
        delay_s = plan.inter_frame_delay_ns / 1e9
        sent = 0
        for index, frame in enumerate(plan.frames):
            if index and delay_s:
                cpu0 = time.thread_time_ns()
                time.sleep(delay_s)
                self.wait_cpu_ns += time.thread_time_ns() - cpu0
            sent += self.bus.send(frame, plan.frame_timeout_ns / 1e9)
        return ExecuteResult(sent, len(plan.frames) - sent, 0)

    def next_due_ns(self) -> None:
        return None  # blocking: nothing is ever left scheduled

    def cancel(self) -> int:
        return 0  # nothing to cancel either

    frames_superseded = frames_skipped = plans_overlong = 0


class MeteredClock:
    """A clock that adds up the CPU its waits cost (``wait_cpu_ns``): put in
    place of the system's clock, it meters the waits between paced frames."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.wait_cpu_ns = 0

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        cpu0 = time.thread_time_ns()
        self.clock.sleep_until(deadline_ns)
        self.wait_cpu_ns += time.thread_time_ns() - cpu0


class _RecordingBus(can.BusABC):
    """A bus that only records when each frame was sent."""

    def __init__(self) -> None:
        super().__init__(channel="record")
        self.stamps: list[int] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.stamps.append(time.perf_counter_ns())

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def machine_stalls(seconds: float = 1.0) -> dict[str, float]:
    """Spin for ``seconds`` reading the clock; every jump of more than 25 µs
    between two reads is a stall no pacing can avoid (the VM's host, IRQs)."""
    clock = time.perf_counter_ns
    start = last = clock()
    end = start + round(seconds * 1e9)
    stalls: list[int] = []
    while last < end:
        now = clock()
        if now - last > 25_000:
            stalls.append(now - last)
        last = now
    elapsed = (last - start) / 1e9
    return {"stalls_per_s": len(stalls) / elapsed,
            "stalls_over_100us_per_s": sum(1 for s in stalls if s > 100_000) / elapsed,
            "stalled_percent": 100 * sum(stalls) / 1e9 / elapsed,
            "longest_us": max(stalls, default=0) / 1e3}


def gap_accuracy(gap_us: int, frames: int, baseline: bool, clock: MonotonicClock) -> dict[str, float]:
    raw = _RecordingBus()
    bus = CanBus(raw, name="rec", clock=clock)
    executor: Any = SleepingExecutor(bus) if baseline else FrameExecutor(bus, clock)
    batch = [can.Message(arbitration_id=1, data=bytes(8), is_extended_id=False) for _ in range(50)]
    plan = WritePlan.of(batch, inter_frame_delay_ns=gap_us * 1000)
    errors: list[int] = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(max(1, frames // len(batch))):
        raw.stamps.clear()
        executor.execute(plan)
        gaps = [b - a for a, b in itertools.pairwise(raw.stamps)]
        errors.extend(g - gap_us * 1000 for g in gaps)
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    bus.close()
    errors.sort()
    return {"p50_us": percentile(errors, 0.5) / 1e3, "p99_us": percentile(errors, 0.99) / 1e3,
            "p1_us": percentile(errors, 0.01) / 1e3, "cpu_percent": 100 * cpu}


def median_row(runs: list[dict[str, float]]) -> dict[str, float]:
    """The median of each figure over repeated runs (robust to a noisy run)."""
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def loop_run(seconds: float, scheduled: bool, timing: TimingSpec, gap_us: int = 100) -> dict[str, float]:
    """The 8-device loop, its clocks made from ``timing`` as ``canplug run`` makes them."""
    registry = load_plugins(strict=True)
    devices = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}" for i in range(1, 9))
    mode = "scheduled" if scheduled else "blocking"
    text = (f"bus: {{interface: virtual, channel: bench-{next(_channels)}}}\n"
            f"loop: {{rate_hz: 1000}}\n"
            f"tx: {{mode: {mode}, inter_frame_delay_us: {gap_us}}}\n"
            f"devices:\n{devices}\n")
    spec = load_config_text(text).model_copy(update={"timing": timing})
    system = CanSystem(spec, registry.device_types)
    metered = MeteredClock(system.clock)
    system.clock = metered  # before configure(): the executors wait on it
    system.configure()
    sleeping = SleepingExecutor(system.buses["can0"])
    if not scheduled:
        system.executors["can0"] = sleeping  # type: ignore[assignment]
    system.activate()
    for i in range(1, 9):
        system.set_command(f"m{i}/position", 0.0)
    loop = ControlLoop(system, 1000)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    loop.run(duration_s=seconds)
    wall = time.perf_counter() - wall0
    cpu = (time.process_time() - cpu0) / wall
    pacing = (metered.wait_cpu_ns + sleeping.wait_cpu_ns) / 1e9 / wall
    stats = loop.stats()
    system.shutdown()
    return {"rate_hz": stats["rate_hz"], "overrun_percent": 100 * stats["overruns"] / stats["cycles"],
            "period_p99_us": stats["period_p99_us"], "cpu_percent": 100 * cpu,
            "pacing_cpu_percent": 100 * pacing}


class Variant:
    """One way of pacing: a clock, the timer slack and OS settings to hold."""

    def __init__(self, name: str, make_clock: Callable[[], MonotonicClock], *, baseline: bool = False,
                 timing: TimingSpec | None = None) -> None:
        self.name = name
        self.make_clock = make_clock
        self.baseline = baseline
        self.timing = timing if timing is not None else TimingSpec()
        self.refused: list[str] = []

    def __enter__(self) -> Variant:
        if self.baseline:
            reduce_timer_slack(0)  # 0 restores the default: a naive executor's setting
            self._settings = None
        else:
            self._settings = RealtimeSettings(self.timing)
            warnings = self._settings.apply()
            self.refused = warnings
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._settings is not None:
            self._settings.release()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each loop run")
    parser.add_argument("--frames", type=int, default=2000, help="frames per gap-accuracy run")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (the median is shown)")
    parser.add_argument("--spin-us", type=float, default=None,
                        help="fixed spin threshold for canplug (default: adaptive)")
    parser.add_argument("--spin-quantile", type=float, default=0.9,
                        help="quantile of sleep lateness the adaptive threshold covers")
    parser.add_argument("--priority", type=int, default=None,
                        help="SCHED_FIFO priority for canplug's runs (timing.priority)")
    args = parser.parse_args()
    timing = TimingSpec(spin_quantile=args.spin_quantile, spin_us=args.spin_us, priority=args.priority)

    def canplug_clock() -> MonotonicClock:
        fixed = None if args.spin_us is None else round(args.spin_us * 1000)
        return MonotonicClock(fixed, spin_quantile=args.spin_quantile)

    def spin_clock() -> MonotonicClock:
        return MonotonicClock(10**9)  # never sleeps

    variants = [
        Variant("sleep", MonotonicClock, baseline=True),
        Variant("canplug", canplug_clock, timing=timing),
        Variant("canplug+qos", canplug_clock, timing=timing.model_copy(update={"cpu_latency_us": 0})),
        Variant("spin floor", spin_clock),
    ]
    spin = "adaptive, quantile %g" % args.spin_quantile if args.spin_us is None else "fixed %g µs" % args.spin_us
    summary: dict[str, Any] = {"benchmark": "pacing", "spin": spin, "gaps": {}, "loop": {}}
    print(f"canplug spin threshold: {spin}, at most {timing.spin_max_us:g} µs; timer slack: sleep "
          "baseline 50 µs (default), the others 1 ns"
          + ("" if args.priority is None else f"; canplug under SCHED_FIFO {args.priority}"))
    print("device side: none (frames go to an unanswered virtual bus, host-side figures only)")
    for variant in list(variants[1:]):  # what the OS refuses, said once, before any figure
        with variant:
            pass
        for warning in variant.refused:
            print(f"{variant.name}: {warning}")
        if variant is variants[2] and any(w.startswith("timing.cpu_latency_us") for w in variant.refused):
            print("canplug+qos: skipped (the PM QoS request was refused)")
            variants.remove(variant)
    if len(variants) == 4:
        print("canplug+qos: canplug holding a PM QoS CPU latency request of 0 (timing.cpu_latency_us: 0)")
    stalls = median_row([machine_stalls(1.0 / args.repeat) for _ in range(args.repeat)])
    summary["machine"] = stalls
    print(f"\nmachine: a pure spin loop was stalled > 25 µs {stalls['stalls_per_s']:.0f} times/s "
          f"(> 100 µs {stalls['stalls_over_100us_per_s']:.0f}/s), {stalls['stalled_percent']:.1f} % of the "
          f"time, longest {stalls['longest_us']:.0f} µs")

    print(f"\ngap error (actual - requested): p50 / p99 / p1, and CPU; median of {args.repeat} runs")
    print(f"{'gap':>6} | " + " | ".join(f"{v.name:^30}" for v in variants))
    for gap in (50, 100, 200, 500):
        runs: dict[str, list[dict[str, float]]] = {v.name: [] for v in variants}
        for _ in range(args.repeat):
            for variant in variants:
                with variant:
                    runs[variant.name].append(
                        gap_accuracy(gap, args.frames, variant.baseline, variant.make_clock()))
        row: dict[str, Any] = {name: median_row(values) for name, values in runs.items()}
        cells = [f"{r['p50_us']:6.1f} {r['p99_us']:7.1f} {r['p1_us']:6.1f}µs {r['cpu_percent']:4.0f}%"
                 for r in row.values()]
        ours = row["canplug"]["p99_us"]
        row["p99_ratio_sleep_to_canplug"] = row["sleep"]["p99_us"] / ours if ours > 0 else float("inf")
        print(f"{gap:>4}µs | " + " | ".join(f"{c:^30}" for c in cells)
              + f" | sleep/canplug p99 {row['p99_ratio_sleep_to_canplug']:.1f}x")
        summary["gaps"][str(gap)] = row

    print(f"\n8 devices, 100 µs gaps, 1 kHz loop, {args.seconds:g} s per run, median of {args.repeat} runs:")
    loop_variants: list[tuple[str, Variant, bool, int]] = [("blocking + sleep per gap", variants[0], False, 100)]
    loop_variants += [(f"{v.name} scheduled", v, True, 100) for v in variants[1:-1]]
    loop_variants.append(("reference: no gap", variants[1], True, 0))
    loop_runs: dict[str, list[dict[str, float]]] = {name: [] for name, *_ in loop_variants}
    for _ in range(args.repeat):
        for name, variant, scheduled, gap_us in loop_variants:
            with variant:
                loop_runs[name].append(loop_run(args.seconds, scheduled, variant.timing, gap_us))
    loop_rows = {name: median_row(values) for name, values in loop_runs.items()}
    for name, row in loop_rows.items():
        print(f"  {name:<26} {row['rate_hz']:7.1f} Hz  overruns {row['overrun_percent']:5.1f} %  "
              f"period p99 {row['period_p99_us']:7.0f} µs  cpu {row['cpu_percent']:4.0f} %, "
              f"of it in paced-frame waits {row['pacing_cpu_percent']:4.1f} %")
    rate_ratio = loop_rows["canplug scheduled"]["rate_hz"] / loop_rows["blocking + sleep per gap"]["rate_hz"]
    print(f"  rate ratio canplug / baseline: {rate_ratio:.2f}x")
    summary["loop"] = {**loop_rows, "rate_ratio": rate_ratio}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
