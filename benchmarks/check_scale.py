"""How ``canplug check`` scales with the number of devices and buses.

Each shape is a configuration of N MIT actuators (``cubemars_ak80_9``) spread
evenly over B virtual buses at 1 Hz (so that no bus budget refuses it), with
``simulate: true`` or not (the simulated side of every device is then built
and checked too). Each is checked ``--repeat`` times by ``canplug check`` in
a process of its own; the figure is the median wall time and the median CPU
time (user + system, of the child: on a shared machine the wall time also
holds the time other processes took the CPUs). The last line is a JSON
summary.

    python benchmarks/check_scale.py [--repeat 3] [--shapes 10000x100,10000x1000,10000x100sim]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_SHAPES = "1000x10,10000x100,10000x1000,10000x100sim,20000x200"


def config_text(devices: int, buses: int, simulate: bool) -> str:
    """N devices over B buses, node ids 1.. on each bus."""
    per = -(-devices // buses)
    lines = ["loop: {rate_hz: 1}", "buses:"]
    lines += [f"  - {{name: b{b}, interface: virtual, channel: scale-{b}}}" for b in range(buses)]
    lines.append("devices:")
    for index in range(devices):
        bus, node = divmod(index, per)
        lines.append(f"  - {{name: d{index}, type: cubemars_ak80_9, node_id: {node + 1}, bus: b{bus}}}")
    if simulate:
        lines.append("simulate: true")
    return "\n".join(lines) + "\n"


def measure(path: Path) -> tuple[float, float]:
    """One ``canplug check``: (wall s, CPU s of the child)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "canplug", "check", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            check=False)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise SystemExit(f"{path}: canplug check exited {result.returncode}: {result.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--shapes", default=DEFAULT_SHAPES,
                        help=f"DEVICESxBUSES[sim], comma-separated (default {DEFAULT_SHAPES})")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for shape in args.shapes.split(","):
            simulate = shape.endswith("sim")
            devices, buses = (int(part) for part in shape.removesuffix("sim").split("x"))
            path = Path(tmp) / f"{shape}.yaml"
            path.write_text(config_text(devices, buses, simulate), encoding="utf-8")
            runs = [measure(path) for _ in range(args.repeat)]
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            rows.append({"devices": devices, "buses": buses, "simulate": simulate,
                         "wall_s": round(wall, 2), "cpu_s": round(cpu, 2)})
            print(f"{devices:>6} devices on {buses:>5} buses{' (simulate)' if simulate else '':<11}"
                  f" wall {wall:6.2f} s   cpu {cpu:6.2f} s", flush=True)
    print(json.dumps({"load_average": os.getloadavg(), "cpus": os.cpu_count(), "rows": rows}))


if __name__ == "__main__":
    main()
