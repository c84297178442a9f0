"""Many engines, one robot (issue 19 item 6): the most MIT actuators held at
1 kHz by one process running every bus of a configuration, and by one
process per bus (``canplug run --bus NAME``'s engine), on this machine's
cores, in one run.

The configuration: ``--buses`` buses (default 2: two processes on two
cores), ``n`` AK80-9 actuators on each, simulated inline (each process
simulates the devices of its own buses, as ``canplug run`` does), the loop
at 1 kHz. The same file either way: *one* process runs it whole; *per bus*
runs one process per bus, each with ``bus=NAME`` (``--bus``). The buses are
python-can's ``virtual`` bus at 8 Mbit/s: the simulated wire is off (frames
arrive at once), so the bitrate only sets the bus budget check, which at 1
Mbit/s would refuse more than 4 actuators a bus at 1 kHz; what is measured
is the CPU.

Held: every process ran at >= 990 Hz with <= 1 % overruns for ``--seconds``
and ended with every device ``ok``. For each ``n`` (in steps of
``--step``), each layout runs ``--repeat`` times, interleaved, the best run
counting (a shared machine's stall falls on one run or another); the search
of a layout stops after two sizes in a row that do not hold. Every process
opens its buses, then waits for a common start time before enabling its
devices and running, so the per-bus processes run side by side the whole
time, each in a session of its own (as services or terminals of their own
would be: with Linux's autogroup the CPU is shared between sessions first,
so two processes of one session would share what one gets while other
sessions are busy). ``--ros2``: each process also runs its ROS 2 bridge (no subscriber:
diagnostics and dynamic joint states are written, the joint states are not).

    python benchmarks/per_bus.py [--buses 2] [--seconds 3] [--repeat 2] [--start 4]
                                 [--step 4] [--max 48] [--budget-us 800] [--ros2]

On a machine others share, *held* follows their load as much as canplug (a
process that must wake every millisecond waits for a core another holds), so
each process also measures its **work per cycle in CPU time** (from the start
of ``read()`` to the end of the simulator's pump: read, controller, write,
simulator; ``time.thread_time_ns``, so neither the wait for the next cycle
nor the time another process held the core counts). The *CPU model* then
gives the most actuators whose busiest process's median work fits
``--budget-us`` of the 1 ms cycle (default 800 µs, the rest for the wait and
the wake-up's jitter), one core per process: what the machine allows with
its cores to itself. The search of a layout goes on until it both stopped
holding and passed the budget.

The last line is a JSON summary; ``ratio`` is per bus's most held over
one's, ``work_ratio`` the same in the CPU model.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _provenance import provenance  # benchmarks/_provenance.py

BITRATE = 8_000_000


def config_text(buses: int, per_bus: int, tag: str, ros2: bool) -> str:
    """``buses`` buses of ``per_bus`` simulated AK80-9 at 1 kHz."""
    lines = ["buses:"]
    for b in range(buses):
        lines.append(f"  - {{name: b{b}, interface: virtual, channel: per-bus-{tag}-{b}, "
                     f"bitrate: {BITRATE}}}")
    lines += ["loop: {rate_hz: 1000}", "devices:"]
    for b in range(buses):
        for i in range(1, per_bus + 1):
            lines.append(f"  - {{name: b{b}_m{i}, type: cubemars_ak80_9, bus: b{b}, node_id: {i}, "
                         f"joint: b{b}_j{i}}}")
    lines.append("controller:")
    for b in range(buses):
        for i in range(1, per_bus + 1):
            lines.append(f"  b{b}_j{i}: {{kind: sine, amplitude: 0.5, frequency_hz: 0.5, "
                         f"phase_deg: {(37 * i) % 360}, kp: 20, kd: 1}}")
    if ros2:
        lines += ["ros2:", "  gains:"]
        for b in range(buses):
            for i in range(1, per_bus + 1):
                lines.append(f"    b{b}_j{i}: {{kp: 20, kd: 1}}")
    lines.append("simulate: true")
    return "\n".join(lines) + "\n"


# ---- a worker: one process --------------------------------------------------------------------

def worker(args: argparse.Namespace) -> int:
    """Open the configuration (``--bus``: that bus alone), wait for the
    common start, enable and run; print one JSON line."""
    from canplug import load_plugins
    from canplug.app import build_app

    app = build_app(args.config, load_plugins(), bus=args.bus or None, ros2=args.ros2 or None)
    work = _WorkTimer(app)
    try:
        app.open()
        time.sleep(max(0.0, args.start_at - time.time()))
        late_s = time.time() - args.start_at
        app.activate()
        cpu0 = os.times()
        app.loop.run(duration_s=args.seconds)
        cpu1 = os.times()
        snapshot = app.snapshot()
    finally:
        app.stop()
    costs = sorted(work.samples)
    loop = snapshot["loop"]
    health = [d["health"] for d in snapshot["devices"].values()]
    share = loop["overruns"] / max(1, loop["cycles"])
    print(json.dumps({
        "bus": args.bus or "all", "devices": len(health), "rate_hz": round(loop["rate_hz"], 1),
        "cycles": loop["cycles"], "overruns": loop["overruns"], "overrun_share": round(share, 4),
        "ok": health.count("ok"), "late_start_s": round(late_s, 3),
        "cpu_percent": round(100 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system))
                             / args.seconds, 1),
        "work_us_p50": round(costs[len(costs) // 2] / 1e3, 1) if costs else None,
        "work_us_p90": round(costs[len(costs) * 9 // 10] / 1e3, 1) if costs else None,
        "held": loop["rate_hz"] >= 990 and share <= 0.01 and health.count("ok") == len(health)}),
        flush=True)
    return 0


class _WorkTimer:
    """Each cycle's work in CPU time of the loop's thread, from the start of
    ``read()`` to the end of the loop's idle work (the inline simulator):
    read, controller (or bridge), write, simulator. CPU time leaves out the
    time the thread waited (for its next cycle, or for a core another process
    held), so it is the work a cycle needs whatever else the machine runs."""

    def __init__(self, app: Any) -> None:
        self.samples: list[int] = []
        self._start = 0
        system, loop = app.system, app.loop
        read, idle = system.read, loop.idle
        clock = time.thread_time_ns

        def timed_read(*a: Any, **k: Any) -> Any:
            self._start = clock()
            return read(*a, **k)

        def timed_idle() -> None:
            if idle is not None:
                idle()
            self.samples.append(clock() - self._start)

        system.read = timed_read  # an instance attribute: the loop looks it up each cycle
        loop.idle = timed_idle


# ---- the parent ------------------------------------------------------------------------------

def run_layout(config: Path, buses: int, split: bool, seconds: float, ros2: bool,
               startup_s: float) -> dict[str, Any]:
    """One run: one process for every bus, or one per bus, side by side."""
    start_at = time.time() + startup_s
    names = [f"b{b}" for b in range(buses)] if split else [""]
    procs = []
    for name in names:
        command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--config",
                   str(config), "--bus", name, "--seconds", str(seconds), "--start-at",
                   str(start_at)]
        if ros2:
            command.append("--ros2")
        # a session of its own, as a service or a terminal of its own would run it: with
        # Linux's autogroup (sched_autogroup_enabled) the CPU is shared between sessions
        # first, so processes of one session share what one process would get
        procs.append(subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, start_new_session=True))
    results = []
    for proc in procs:
        out, err = proc.communicate(timeout=seconds + startup_s + 120)
        if proc.returncode != 0:
            raise RuntimeError(f"worker failed ({proc.returncode}): {err[-2000:]}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    late = max(r["late_start_s"] for r in results)
    work = [r["work_us_p50"] for r in results if r["work_us_p50"] is not None]
    return {"processes": results, "held": all(r["held"] for r in results) and late < 0.5,
            "work_us_p50": max(work) if work else None,
            "rate_hz": min(r["rate_hz"] for r in results),
            "overrun_share": max(r["overrun_share"] for r in results),
            "ok": sum(r["ok"] for r in results), "devices": sum(r["devices"] for r in results),
            "late_start_s": late}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--buses", type=int, default=2, help="buses, and per-bus processes (2)")
    parser.add_argument("--seconds", type=float, default=3.0, help="per run (default 3)")
    parser.add_argument("--repeat", type=int, default=2, help="runs per layout and size (2)")
    parser.add_argument("--start", type=int, default=4, help="first actuators per bus (4)")
    parser.add_argument("--step", type=int, default=4, help="actuators per bus added a size (4)")
    parser.add_argument("--max", type=int, default=48, help="most actuators per bus tried (48)")
    parser.add_argument("--startup", type=float, default=4.0,
                        help="seconds the processes get to start before the common start (4)")
    parser.add_argument("--ros2", action="store_true", help="each process runs its ROS 2 bridge")
    parser.add_argument("--budget-us", type=float, default=800.0,
                        help="work per 1 ms cycle a process may take in the CPU model (800)")
    # a worker's own arguments (this script runs itself as one)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--config", default="", help=argparse.SUPPRESS)
    parser.add_argument("--bus", default="", help=argparse.SUPPRESS)
    parser.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.ros2:
        from canplug.ros2.dds import loopback_config

        os.environ.setdefault("CYCLONEDDS_URI", loopback_config())
        os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    if args.worker:
        return worker(args)
    print(provenance())
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"{args.buses} buses of n AK80-9 at 1 kHz, simulated inline; one process for all, or "
          f"one per bus; {args.seconds:g} s a run, best of {args.repeat}; held: >= 990 Hz, "
          f"<= 1 % overruns, every device ok, every process (load average {load:.2f} at the "
          f"start, {os.cpu_count()} CPUs)")
    layouts = {"one": False, "per_bus": True}
    most = {name: 0 for name in layouts}
    misses = {name: 0 for name in layouts}
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for per_bus in range(args.start, args.max + 1, args.step):
            active = [name for name in layouts if misses[name] < 2
                      or not any(r["layout"] == name and r["work_us_p50_best"] is not None
                                 and r["work_us_p50_best"] > args.budget_us for r in rows)]
            if not active:
                break
            config = Path(tmp) / f"n{per_bus}.yaml"
            config.write_text(config_text(args.buses, per_bus, f"{os.getpid()}-{per_bus}",
                                          args.ros2), encoding="utf-8")
            runs: dict[str, list[dict[str, Any]]] = {name: [] for name in active}
            for _ in range(max(1, args.repeat)):
                for name in active:  # interleaved: a stall falls on one layout's run, not all
                    runs[name].append(run_layout(config, args.buses, layouts[name], args.seconds,
                                                 args.ros2, args.startup))
            for name in active:
                best = max(runs[name], key=lambda r: (r["held"], -r["overrun_share"], r["rate_hz"]))
                total = per_bus * args.buses
                shares = ", ".join(f"{r['overrun_share']:.2%}" for r in runs[name])
                rows.append({"layout": name, "per_bus": per_bus, "actuators": total, **best,
                             "runs_overrun_share": [r["overrun_share"] for r in runs[name]]})
                work = min((r["work_us_p50"] for r in runs[name] if r["work_us_p50"] is not None),
                           default=None)
                rows[-1]["work_us_p50_best"] = work
                print(f"  {name:8} {total:3d} actuators ({per_bus} a bus): "
                      f"work {work} us/cycle (CPU, busiest process), "
                      f"{best['rate_hz']:7.1f} Hz (slowest process), overruns "
                      f"{best['overrun_share']:6.2%} (runs: "
                      f"{shares}), ok "
                      f"{best['ok']}/{best['devices']}, CPU "
                      f"{'+'.join(str(p['cpu_percent']) for p in best['processes'])} % "
                      f"{'held' if best['held'] else 'no'}", flush=True)
                if best["held"]:
                    most[name] = total
                    misses[name] = 0
                else:
                    misses[name] += 1
    ratio = most["per_bus"] / most["one"] if most["one"] else None
    print(f"most held at 1 kHz: one process {most['one']}, one process per bus "
          f"({args.buses} processes) {most['per_bus']}"
          + (f": {ratio:.2f}x" if ratio is not None else ""))
    # what the CPU allows, whatever else the machine runs: the most actuators whose busiest
    # process's work fits --budget-us of the 1 ms cycle (the rest for its wait and jitter)
    fits = {name: max((r["actuators"] for r in rows if r["layout"] == name
                       and r["work_us_p50_best"] is not None
                       and r["work_us_p50_best"] <= args.budget_us), default=0)
            for name in layouts}
    fit_ratio = fits["per_bus"] / fits["one"] if fits["one"] else None
    print(f"work within {args.budget_us:g} us of the cycle (CPU time, one core per process): "
          f"one process {fits['one']}, one per bus {fits['per_bus']}"
          + (f": {fit_ratio:.2f}x" if fit_ratio is not None else ""))
    try:
        load_end = os.getloadavg()[0]
    except OSError:
        load_end = float("nan")
    print(json.dumps({"benchmark": "per_bus", "buses": args.buses, "seconds": args.seconds,
                      "repeat": args.repeat, "ros2": args.ros2, "load_average": load,
                      "load_average_end": load_end, "most_held": most, "ratio": ratio,
                      "budget_us": args.budget_us, "work_fits": fits, "work_ratio": fit_ratio,
                      "runs": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
