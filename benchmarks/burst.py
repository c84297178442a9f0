"""Draining a backlog: 100,000 MIT replies (8 actuators, one payload-routed
wire id) queued on a python-can ``virtual`` bus before the clock starts,
then drained by a hand-written loop (``recv(0)``, cantools
``decode(decode_choices=False)``, the newest per driver id in a dict) and by
canplug's ``CanSystem.read()``, with the default receive budget (one
``read()`` takes at most ``rx.time_budget_us`` = 500 µs and 1000 frames, so
the backlog takes many reads, as it would in a control loop) and with it
raised (one read takes everything). The same frames for each, in one run,
interleaved over ``--repeat`` rounds; the median frames/s of each and its
ratio to the hand loop, and the longest single ``read()`` with the default
budget. The last line is a JSON summary.

    python benchmarks/burst.py [--frames 100000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time

import can

from canplug import CanSystem, MonotonicClock, load_config_text, load_dbc, load_plugins
from _provenance import provenance  # benchmarks/_provenance.py

DEVICES = 8
_channels = itertools.count()


def _queue(channel: str, frames: int, reply_payloads: list[bytes]) -> None:
    """``frames`` replies on ``channel``, the devices in turn, already queued
    for every bus open on it (the virtual bus copies each into their queues)."""
    with can.Bus(interface="virtual", channel=channel) as sender:
        for index in range(frames):
            sender.send(can.Message(arbitration_id=0, is_extended_id=False,
                                    data=reply_payloads[index % DEVICES]))


def _payloads() -> list[bytes]:
    types = load_plugins(strict=True).device_types
    reply = load_dbc(types["cubemars_ak80_9"].spec.dbc).get_message_by_name("MIT_Reply")
    return [reply.encode({"driver_id": node, "position": 0.1 * node, "velocity": 0.0,
                          "torque": 0.0, "temperature": 30.0, "error_code": 0})
            for node in range(1, DEVICES + 1)]


def hand(frames: int, payloads: list[bytes]) -> float:
    """Frames/s of the hand-written drain."""
    types = load_plugins(strict=True).device_types
    reply = load_dbc(types["cubemars_ak80_9"].spec.dbc).get_message_by_name("MIT_Reply")
    channel = f"burst-{next(_channels)}"
    with can.Bus(interface="virtual", channel=channel) as bus:
        _queue(channel, frames, payloads)
        latest: dict[int, dict[str, float]] = {}
        count = 0
        start = time.perf_counter_ns()
        while (msg := bus.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == reply.frame_id and not msg.is_remote_frame:
                values = reply.decode(msg.data, decode_choices=False)
                latest[int(values["driver_id"])] = values
                count += 1
        elapsed = time.perf_counter_ns() - start
    assert count == frames and len(latest) == DEVICES, (count, len(latest))
    return frames / (elapsed / 1e9)


def canplug(frames: int, payloads: list[bytes], raised: bool) -> tuple[float, float, int]:
    """Frames/s of ``read()`` until the backlog is gone, the longest single
    ``read()`` (µs) and how many reads it took."""
    registry = load_plugins(strict=True)
    channel = f"burst-{next(_channels)}"
    rows = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}"
                     for i in range(1, DEVICES + 1))
    rx = "rx: {time_budget_us: 1000000, max_frames_per_read: 1000000}\n" if raised else ""
    text = f"bus: {{interface: virtual, channel: {channel}}}\n{rx}devices:\n{rows}\n"
    system = CanSystem(load_config_text(text), registry.device_types, clock=MonotonicClock(),
                       watchdog_thread=False)
    try:
        system.configure()
        _queue(channel, frames, payloads)
        bus = system.buses["main"] if "main" in system.buses else next(iter(system.buses.values()))
        longest = 0
        reads = 0
        total = 0
        while bus.counters.rx < frames:
            start = time.perf_counter_ns()
            system.read()
            elapsed = time.perf_counter_ns() - start
            total += elapsed
            longest = max(longest, elapsed)
            reads += 1
        assert bus.counters.rx == frames, bus.counters.rx
        assert all(d.rx > 0 for d in system.devices)
        return frames / (total / 1e9), longest / 1e3, reads
    finally:
        system.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(provenance())
    payloads = _payloads()
    runs: dict[str, list[float]] = {"hand": [], "default": [], "raised": []}
    longest: list[float] = []
    reads: list[int] = []
    for _ in range(args.repeat):
        runs["hand"].append(hand(args.frames, payloads))
        rate, worst, count = canplug(args.frames, payloads, raised=False)
        runs["default"].append(rate)
        longest.append(worst)
        reads.append(count)
        runs["raised"].append(canplug(args.frames, payloads, raised=True)[0])
    median = {k: statistics.median(v) for k, v in runs.items()}
    print(f"draining {args.frames} queued MIT replies of {DEVICES} actuators, frames/s "
          f"(median of {args.repeat} interleaved runs)")
    print(f"{'loop':<34}{'frames/s':>12}{'vs hand':>9}")
    print(f"{'hand-written (recv(0) + cantools)':<34}{median['hand']:>12,.0f}{1.0:>8.2f}x")
    print(f"{'canplug read(), default budget':<34}{median['default']:>12,.0f}"
          f"{median['default'] / median['hand']:>8.2f}x")
    print(f"{'canplug read(), budget raised':<34}{median['raised']:>12,.0f}"
          f"{median['raised'] / median['hand']:>8.2f}x")
    print(f"longest read() with the default budget: {statistics.median(longest):.0f} µs "
          f"(worst run {max(longest):.0f} µs); {statistics.median(reads):.0f} reads for the backlog")
    print(json.dumps({"benchmark": "burst", "frames": args.frames, "repeat": args.repeat,
                      "hand_fps": median["hand"], "default_fps": median["default"],
                      "raised_fps": median["raised"],
                      "ratio_default": median["default"] / median["hand"],
                      "ratio_raised": median["raised"] / median["hand"],
                      "longest_read_us": statistics.median(longest),
                      "reads": statistics.median(reads)}))


if __name__ == "__main__":
    main()
