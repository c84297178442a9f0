"""Soak: the quadruped example under scheduled faults, for a long time.

Runs the engine in-process on ``examples/quadruped.yaml`` (8 actuators on two
buses, an IMU, a power board, all simulated) in real time, with faults on a
schedule: one actuator silent for ``--silent-s`` every ``--silent-every`` s,
the rear bus gone for ``--down-s`` every ``--down-every`` s. It samples the
process's resident memory every few seconds and at the end prints memory over
time, exceptions (escaped: the run would stop; caught and counted: dispatch
errors), the consistency of every bus's counters, and how many stale episodes
and recoveries the faults caused. Exit status 1 if a check fails; the last
line is a JSON summary.

    python benchmarks/soak.py                      # 600 s
    python benchmarks/soak.py --duration 20 --silent-every 8 --down-every 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import yaml

from canplug import load_plugins
from canplug.app import build_app
from canplug.freshness import Health

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "quadruped.yaml"
SILENT_DEVICE = "fl_knee"


def rss_mib() -> float:
    """Resident set size of this process, MiB (Linux /proc; 0 elsewhere)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def soak_config(args: argparse.Namespace, directory: Path) -> Path:
    config = yaml.safe_load(EXAMPLE.read_text(encoding="utf-8"))
    tag = f"soak-{os.getpid()}"
    for bus in config["buses"]:
        bus["channel"] = f"{tag}-{bus['name']}"
        if bus["name"] == "rear":
            bus["inject"] = {"down": [[t, t + args.down_s] for t in
                                      _times(args.down_every, args.duration)]}
    for device in config["devices"]:
        if device["name"] == SILENT_DEVICE:
            device["sim"] = {"silent": [[t, t + args.silent_s] for t in
                                        _times(args.silent_every, args.duration)]}
    path = directory / "soak.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    return path


def _times(every: float, duration: float) -> list[float]:
    out, t = [], every
    while t < duration:
        out.append(t)
        t += every
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--silent-every", type=float, default=30.0)
    parser.add_argument("--silent-s", type=float, default=2.0)
    parser.add_argument("--down-every", type=float, default=60.0)
    parser.add_argument("--down-s", type=float, default=1.0)
    parser.add_argument("--sample-every", type=float, default=5.0, help="seconds between memory samples")
    parser.add_argument("--max-growth-mib", type=float, default=20.0,
                        help="allowed RSS growth from the first sample after warm-up to the end")
    parser.add_argument("--settle-s", type=float, default=1.0,
                        help="after the run, keep cycling up to this long until every device is ok")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        app = build_app(soak_config(args, Path(tmp)), load_plugins(strict=True))
        samples: list[tuple[float, float]] = []
        escaped: list[str] = []
        start = time.monotonic()
        next_sample = 0.0

        def on_status(_loop: Any) -> None:
            nonlocal next_sample
            elapsed = time.monotonic() - start
            if elapsed >= next_sample:
                samples.append((elapsed, rss_mib()))
                next_sample += args.sample_every

        app.start()  # applies the config's timing settings (1 ns timer slack...)
        settle_s: float | None = None
        try:
            app.loop.run(duration_s=args.duration, on_status=on_status, status_interval_s=0.5)
            # The end checks judge recovery from the scheduled faults, not whether the
            # VM stalled in the last tens of milliseconds: a host stall then leaves a
            # device stale until recover_after good frames came (~40 ms for the IMU's
            # 50 Hz stream). Cycle on, bounded, until every device is ok; a device that
            # really does not recover stays not ok and fails the check.
            settle_start = time.monotonic()
            while (any(d.health_state is not Health.OK for d in app.system.devices)
                   and time.monotonic() - settle_start < args.settle_s):
                app.loop.run(cycles=10)
            settle_s = time.monotonic() - settle_start
        except Exception:  # the point of a soak: report anything that escapes
            escaped.append(traceback.format_exc())
        finally:
            snapshot = app.snapshot()
            app.stop()
    samples.append((time.monotonic() - start, rss_mib()))

    print(f"soak: {args.duration:g} s of examples/quadruped.yaml; {SILENT_DEVICE} silent "
          f"{args.silent_s:g} s every {args.silent_every:g} s; rear bus down {args.down_s:g} s "
          f"every {args.down_every:g} s")
    print("memory (RSS MiB) over time:")
    for t, mib in samples:
        print(f"  {t:8.1f} s  {mib:8.1f}")
    warm = samples[min(1, len(samples) - 1)][1]  # after start-up allocations
    growth = samples[-1][1] - warm
    checks: dict[str, bool] = {}
    checks["no_exception_escaped"] = not escaped
    dispatch_errors = sum(b["dispatch_errors"] for b in snapshot["buses"].values())
    checks["no_exception_caught"] = dispatch_errors == 0
    checks["memory_flat"] = growth <= args.max_growth_mib
    consistent = True
    for name, bus in snapshot["buses"].items():
        total = sum(bus[k] for k in ("decoded", "unknown_id", "malformed", "error_frames", "remote",
                                     "dispatch_errors", "coalesced"))
        ok = total == bus["rx"]
        consistent = consistent and ok
        print(f"bus {name}: rx {bus['rx']:,} = sum of counters {total:,}: {'ok' if ok else 'MISMATCH'};"
              f" reopens {bus['reopens']}, reopen failures {bus['reopen_failures']}, "
              f"tx errors {bus['tx_errors']}, up {bus['up']}")
    checks["counters_consistent"] = consistent
    silent = snapshot["devices"][SILENT_DEVICE]
    expected_silences = len(_times(args.silent_every, args.duration))
    checks["silences_seen_and_recovered"] = (silent["stale_events"] + silent["lost_events"]
                                             >= expected_silences and silent["health"] == "ok")
    expected_downs = len(_times(args.down_every, args.duration))
    rear = snapshot["buses"]["rear"]
    checks["bus_losses_reopened"] = rear["reopens"] >= expected_downs and rear["up"]
    checks["all_devices_ok_at_end"] = all(d["health"] == "ok" for d in snapshot["devices"].values())
    loop = snapshot["loop"]
    print(f"loop: {loop['cycles']:,} cycles at {loop['rate_hz']:.1f} Hz, {loop['overruns']:,} overruns, "
          f"period p99 {loop['period_p99_us']:.0f} µs")
    print(f"{SILENT_DEVICE}: stale events {silent['stale_events']}, lost events {silent['lost_events']}, "
          f"recoveries {silent['recoveries']} (silences scheduled: {expected_silences})")
    print(f"memory growth after warm-up: {growth:+.1f} MiB (bound {args.max_growth_mib:g})")
    print(f"exceptions: escaped {len(escaped)}, caught in dispatch {dispatch_errors}")
    settled = "n/a" if settle_s is None else f"{settle_s * 1e3:.1f} ms"
    print(f"settled at the end in {settled} (bound {args.settle_s:g} s)")
    for text in escaped:
        print(text, file=sys.stderr)
    for name, ok in checks.items():
        print(f"check {name}: {'ok' if ok else 'FAILED'}")
    passed = all(checks.values())
    print(json.dumps({"benchmark": "soak", "duration_s": args.duration, "rss_mib": samples,
                      "rss_growth_mib": growth, "exceptions_escaped": len(escaped),
                      "dispatch_errors": dispatch_errors, "loop": loop, "settle_s": settle_s,
                      "checks": checks,
                      "passed": passed}))
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
