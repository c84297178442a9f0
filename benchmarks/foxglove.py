"""What ``canplug run --foxglove`` costs the control loop, with a client
subscribed to every channel: the loop's rate and overruns with Foxglove on
against off, for examples/arm4.yaml (4 actuators, 1 kHz, ~8,000 frames/s)
and examples/quadruped.yaml (10 devices on two buses, ~16,000 frames/s), in
one run. The target: the rate with Foxglove within 1 % of the rate without.

Each measurement is a real ``canplug run CONFIG --duration S --json``
process (the simulator inline); with Foxglove on, ``--foxglove 0`` and, in
this process, a WebSocket client (the ``websockets`` package on the
``foxglove.sdk.v1`` subprotocol) that subscribes to every channel the server
advertises and takes every message until the run ends (counted per
channel). The runs are interleaved (off, on, off, on, ...) so that a machine
whose load drifts hurts both alike; the status refresh is set to the whole
run. Per config: the median rate and overruns (per 1,000 cycles) of each
variant, the ratio on / off, and the CPU time the run's process used (start-up
included; a machine's load moves the rate, far less what a run needs). The
last line is a JSON summary.

    python benchmarks/foxglove.py [--duration 3] [--repeats 3] [--configs arm4,quadruped]

Needs foxglove-sdk (the foxglove extra) and websockets. Run it on a quiet
machine: overruns measure the machine as much as canplug.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import statistics
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path
from typing import Any

from _provenance import provenance

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


async def _subscribe_all(port: int, counts: Counter[str], ready: threading.Event) -> None:
    """Subscribe to every advertised channel and take messages until the
    server closes (the run ended)."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        topics: dict[int, str] = {}
        while not topics:
            message = json.loads(await ws.recv())
            if message["op"] == "advertise":
                topics = {c["id"]: c["topic"] for c in message["channels"]}
        subscriptions = dict(enumerate(topics))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": cid} for sid, cid in subscriptions.items()]}))
        ready.set()
        try:
            async for data in ws:
                if isinstance(data, bytes) and data[:1] == b"\x01":
                    counts[topics[subscriptions[int.from_bytes(data[1:5], "little")]]] += 1
        except websockets.ConnectionClosed:
            return


def run_once(config: Path, duration: float, foxglove: bool) -> dict[str, Any]:
    """One ``canplug run``; its final loop figures, and with Foxglove the
    messages the client took per channel."""
    command = [sys.executable, "-m", "canplug", "run", str(config), "--json", "--duration",
               str(duration), "--status-interval", str(duration)]
    if foxglove:
        command += ["--foxglove", "0"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    counts: Counter[str] = Counter()
    client: threading.Thread | None = None
    subscribed = threading.Event()
    assert proc.stderr is not None and proc.stdout is not None
    if foxglove:
        port = None
        for line in proc.stderr:
            if line.startswith("foxglove: serving ws://127.0.0.1:"):
                port = int(line.split("ws://127.0.0.1:")[1].split()[0])
                break
        if port is None:
            raise SystemExit(f"{' '.join(command)}: no Foxglove line")
        client = threading.Thread(target=lambda: asyncio.run(_subscribe_all(port, counts,
                                                                             subscribed)),
                                  name="bench-client", daemon=True)
        client.start()
    out, err = proc.communicate(timeout=duration + 120)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the run's process, reaped
    if client is not None:
        client.join(timeout=30)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({proc.returncode}): {err.strip()}")
    loop = json.loads(out.splitlines()[-1])["loop"]
    row: dict[str, Any] = {"cycles": loop["cycles"], "overruns": loop["overruns"],
                           "rate_hz": loop["rate_hz"],
                           # what the run's process used, start-up included: a machine's load
                           # moves the rate, far less the CPU a run needs
                           "cpu_s": (after.ru_utime + after.ru_stime)
                           - (before.ru_utime + before.ru_stime)}
    if foxglove:
        row["subscribed"] = subscribed.is_set()
        row["messages"] = dict(counts)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per run (default 3)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per variant (default 3)")
    parser.add_argument("--configs", default="arm4,quadruped",
                        help="examples to run, comma-separated (default arm4,quadruped)")
    args = parser.parse_args()
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    print(provenance(), flush=True)
    results: dict[str, dict[str, list[dict[str, Any]]]] = {c: {"off": [], "on": []} for c in configs}
    for repeat in range(args.repeats):
        for name in configs:
            for variant in ("off", "on"):
                row = run_once(EXAMPLES / f"{name}.yaml", args.duration, variant == "on")
                results[name][variant].append(row)
                taken = sum(row.get("messages", {}).values())
                print(f"  {name:<10} foxglove {variant:<3} #{repeat + 1}: {row['cycles']} cycles, "
                      f"{row['overruns']} overruns, {row['rate_hz']:.1f} Hz, CPU {row['cpu_s']:.2f} s"
                      + (f", client took {taken} messages on {len(row['messages'])} channels"
                         if variant == "on" else ""), flush=True)
    print(f"\n{args.duration:g} s runs, {args.repeats} repeats each, median")
    print(f"{'config':<10} {'rate off Hz':>12} {'rate on Hz':>11} {'on/off':>8} {'ovr/1k off':>11} "
          f"{'ovr/1k on':>10} {'msgs/s on':>10} {'CPU off s':>10} {'CPU on s':>9}")
    summary: dict[str, Any] = {}
    for name in configs:
        off, on = results[name]["off"], results[name]["on"]
        rate_off = statistics.median(r["rate_hz"] for r in off)
        rate_on = statistics.median(r["rate_hz"] for r in on)
        ovr_off = statistics.median(1000 * r["overruns"] / r["cycles"] for r in off)
        ovr_on = statistics.median(1000 * r["overruns"] / r["cycles"] for r in on)
        per_s = statistics.median(sum(r["messages"].values()) / args.duration for r in on)
        ratio = rate_on / rate_off if rate_off else float("nan")
        cpu_off = statistics.median(r["cpu_s"] for r in off)
        cpu_on = statistics.median(r["cpu_s"] for r in on)
        print(f"{name:<10} {rate_off:>12.1f} {rate_on:>11.1f} {ratio:>8.4f} {ovr_off:>11.2f} "
              f"{ovr_on:>10.2f} {per_s:>10.0f} {cpu_off:>10.2f} {cpu_on:>9.2f}")
        summary[name] = {"rate_off_hz": rate_off, "rate_on_hz": rate_on, "ratio_rate": ratio,
                         "within_1_percent": abs(ratio - 1.0) <= 0.01,
                         "overruns_per_1000_off": ovr_off, "overruns_per_1000_on": ovr_on,
                         "messages_per_s_on": per_s, "cpu_off_s": cpu_off, "cpu_on_s": cpu_on,
                         "runs": results[name]}
    print(json.dumps({"benchmark": "foxglove", "duration_s": args.duration,
                      "repeats": args.repeats, "results": summary}))


if __name__ == "__main__":
    main()
