"""TX pacing: canplug's deadline-based waits and scheduled mode against the
naive executor that calls ``time.sleep(delay)`` between frames, in one run.

Part 1, gap accuracy: a burst of frames at a requested gap of 50, 100, 200 and
500 µs; the error of each gap (actual - requested) at p50 / p99, and the CPU
used, for canplug's ``FrameExecutor.execute`` (sleep until shortly before the
deadline, then spin) vs a sleep-per-gap executor.

Part 2, the control loop: 8 devices, 100 µs inter-frame gap, 1 kHz loop, for
``--seconds``: achieved rate and overrun fraction with TX mode ``scheduled``
(frames released in the loop's idle time) vs ``blocking`` with the
sleep-per-gap executor inside ``write()``.

The device side is deliberately absent: frames go to a python-can virtual bus
nobody answers, so no simulator thread competes with the host for the GIL and
the figures are the host side's alone. The last line is a JSON summary.

    python benchmarks/pacing.py [--seconds 3] [--frames 2000]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from typing import Any

import can

from canplug import (CanBus, CanSystem, ControlLoop, ExecuteResult, FrameExecutor, MonotonicClock,
                     WritePlan, load_config_text, load_plugins)
from canplug.clock import reduce_timer_slack
from canplug.loop import percentile

_channels = itertools.count()


class SleepingExecutor:
    """The baseline: send, then ``time.sleep(delay)``, frame after frame."""

    def __init__(self, bus: CanBus) -> None:
        self.bus = bus

    def execute(self, plan: WritePlan) -> ExecuteResult:
        delay_s = plan.inter_frame_delay_ns / 1e9
        sent = 0
        for index, frame in enumerate(plan.frames):
            if index and delay_s:
                time.sleep(delay_s)
            sent += self.bus.send(frame, plan.frame_timeout_ns / 1e9)
        return ExecuteResult(sent, len(plan.frames) - sent, 0)

    def next_due_ns(self) -> None:
        return None  # blocking: nothing is ever left scheduled

    frames_superseded = frames_skipped = plans_overlong = 0


class _RecordingBus(can.BusABC):
    """A bus that only records when each frame was sent."""

    def __init__(self) -> None:
        super().__init__(channel="record")
        self.stamps: list[int] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.stamps.append(time.perf_counter_ns())

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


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
            "cpu_percent": 100 * cpu}


def loop_run(seconds: float, scheduled: bool, clock: MonotonicClock) -> dict[str, float]:
    registry = load_plugins(strict=True)
    devices = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}" for i in range(1, 9))
    mode = "scheduled" if scheduled else "blocking"
    text = (f"bus: {{interface: virtual, channel: bench-{next(_channels)}}}\n"
            f"loop: {{rate_hz: 1000}}\n"
            f"tx: {{mode: {mode}, inter_frame_delay_us: 100}}\n"
            f"devices:\n{devices}\n")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock)
    system.configure()
    if not scheduled:
        system.executors["can0"] = SleepingExecutor(system.buses["can0"])  # type: ignore[assignment]
    system.activate()
    for i in range(1, 9):
        system.set_command(f"m{i}/position", 0.0)
    loop = ControlLoop(system, 1000)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    loop.run(duration_s=seconds)
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    stats = loop.stats()
    system.shutdown()
    return {"rate_hz": stats["rate_hz"], "overrun_percent": 100 * stats["overruns"] / stats["cycles"],
            "period_p99_us": stats["period_p99_us"], "cpu_percent": 100 * cpu}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--spin-us", type=float, default=None,
                        help="fixed spin threshold for canplug (default: adaptive)")
    parser.add_argument("--spin-quantile", type=float, default=0.99,
                        help="quantile of sleep lateness the adaptive threshold covers")
    args = parser.parse_args()
    def make_clock() -> MonotonicClock:
        fixed = None if args.spin_us is None else round(args.spin_us * 1000)
        return MonotonicClock(fixed, spin_quantile=args.spin_quantile)

    # The baseline runs with the default timer slack (50 µs), as a naive
    # executor would; canplug's rows with the 1 ns slack canplug run sets.
    slack = reduce_timer_slack()
    spin = "adaptive, quantile %g" % args.spin_quantile if args.spin_us is None else "fixed %g µs" % args.spin_us
    print(f"canplug spin threshold: {spin}")
    print(f"timer slack: baseline default, canplug 1 ns ({'set' if slack else 'not available'}); "
          "device side: none (frames go to an unanswered virtual bus, host-side figures only)")
    summary: dict[str, Any] = {"benchmark": "pacing", "spin": spin, "gaps": {}, "loop": {}}
    print(f"\n{'gap':>6} | {'sleep p50':>9} {'p99':>8} {'cpu':>6} | {'canplug p50':>11} {'p99':>8} {'cpu':>6} | p99 ratio")
    for gap in (50, 100, 200, 500):
        reduce_timer_slack(0)  # 0 restores the default
        base = gap_accuracy(gap, args.frames, baseline=True, clock=MonotonicClock())
        reduce_timer_slack(1)
        ours = gap_accuracy(gap, args.frames, baseline=False, clock=make_clock())
        ratio = base["p99_us"] / ours["p99_us"] if ours["p99_us"] > 0 else float("inf")
        print(f"{gap:>4}µs | {base['p50_us']:>7.1f}µs {base['p99_us']:>6.1f}µs {base['cpu_percent']:>5.0f}% | "
              f"{ours['p50_us']:>9.1f}µs {ours['p99_us']:>6.1f}µs {ours['cpu_percent']:>5.0f}% | {ratio:>6.1f}x")
        summary["gaps"][str(gap)] = {"sleep": base, "canplug": ours, "p99_ratio": ratio}
    print(f"\n8 devices, 100 µs gaps, 1 kHz loop, {args.seconds:g} s each:")
    reduce_timer_slack(0)
    base = loop_run(args.seconds, scheduled=False, clock=MonotonicClock())
    reduce_timer_slack(1)
    ours = loop_run(args.seconds, scheduled=True, clock=make_clock())
    for name, row in (("blocking + sleep per gap", base), ("canplug scheduled", ours)):
        print(f"  {name:<26} {row['rate_hz']:7.1f} Hz  overruns {row['overrun_percent']:5.1f} %  "
              f"period p99 {row['period_p99_us']:7.0f} µs  cpu {row['cpu_percent']:4.0f} %")
    print(f"  rate ratio canplug / baseline: {ours['rate_hz'] / base['rate_hz']:.2f}x")
    summary["loop"] = {"blocking_sleep": base, "scheduled": ours,
                       "rate_ratio": ours["rate_hz"] / base["rate_hz"]}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
