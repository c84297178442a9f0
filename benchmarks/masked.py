"""The cost of id fields and of masked routing (issue 22): a backlog of
CyberGear feedback frames (8 motors, 29-bit ids whose bits 23..16 carry the
mode and six fault bits) drained by ``CanSystem.read()``, three ways:

- ``plain``: a copy of the type with no id fields on its feedback (one
  exact id per motor, its payload decoded, no mode, no id fault): what any
  exact-id device costs;
- ``fixed``: a copy whose mode and fault bits are constant id fields (2 and
  0): the same id fields decoded, the same interfaces and faults as the
  bundled type, but each motor's feedback on one exact id, routed by the
  bus's dictionary;
- ``masked``: the bundled type, mode and fault bits data: routed by the
  masked look-up (one dictionary look-up per key mask, after the exact
  dictionary missed).

``fixed`` minus ``plain`` is what decoding id fields (the id's 4 bytes
before the payload, three more signals, a state interface, a fault) costs;
``masked`` minus ``fixed`` is what masked routing costs. Two measures:

- **drain**: the frames queued on a python-can virtual bus, ``read()`` until
  they are gone, coalescing off (every frame routed and decoded); the median
  frames/s of ``--repeat`` interleaved rounds (the order of the three
  alternating), the virtual bus's own cost included;
- **take**: the bus's per-frame path alone (``CanBus._take``: counters, the
  route look-up, the device's handler), the same frames handed to it in a
  loop, the best of ``--repeat`` rounds of ``--frames`` (the best, not the
  median: on a shared machine a round's time is its own plus others').

The same frames for each (mode 2, no fault, host id 0xFD; ``plain``'s host
bits 0). The last line is a JSON summary.

    python benchmarks/masked.py [--frames 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from collections.abc import Mapping

import can

from canplug import CanSystem, DeviceType, MonotonicClock, load_config_text, load_plugins
from _provenance import provenance  # benchmarks/_provenance.py

DEVICES = 8
HOST = 0xFD
_channels = itertools.count()


def _types() -> dict[str, DeviceType]:
    """The bundled CyberGear, and its ``plain`` and ``fixed`` copies."""
    cybergear = load_plugins(strict=True).device_types["cybergear"]
    spec = cybergear.spec
    fields = {m: dict(f) for m, f in spec.id_fields.items()}
    feedback = fields["Motor_Feedback"]
    fixed = {**feedback, "mode": feedback["mode"].model_copy(update={"value": 2.0}),
             "fault_bits": feedback["fault_bits"].model_copy(update={"value": 0.0})}
    plain = {m: f for m, f in fields.items() if m != "Motor_Feedback"}
    return {
        "masked": cybergear,
        "fixed": DeviceType(spec.model_copy(update={
            "name": "cybergear_fixed", "id_fields": {**fields, "Motor_Feedback": fixed}})),
        "plain": DeviceType(spec.model_copy(update={
            "name": "cybergear_plain", "id_fields": plain, "sim": None,
            "state_interfaces": {k: v for k, v in spec.state_interfaces.items() if k != "mode"},
            "faults": {k: v for k, v in spec.faults.items() if k != "motor"}})),
    }


def _frames(count: int, host: int) -> list[can.Message]:
    """``count`` feedback frames, the motors in turn, in run mode (2), no fault."""
    data = bytes.fromhex("8000800080000140")
    mode = 2 << 22 if host else 0
    return [can.Message(arbitration_id=0x02 << 24 | mode | (1 + i % DEVICES) << 8 | host,
                        is_extended_id=True, data=data) for i in range(count)]


def drain(frames: list[can.Message], variant: str, types: Mapping[str, DeviceType]) -> float:
    """Frames/s of ``read()`` until the queued ``frames`` are gone."""
    channel = f"masked-{next(_channels)}"
    type_name = types[variant].name
    rows = "\n".join(f"  - {{name: m{i}, type: {type_name}, node_id: {i}, joint: j{i}}}"
                     for i in range(1, DEVICES + 1))
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "rx: {coalesce: false, time_budget_us: 1000000, max_frames_per_read: 1000000}\n"
            f"devices:\n{rows}\n")
    system = CanSystem(load_config_text(text), {t.name: t for t in types.values()},
                       clock=MonotonicClock(), watchdog_thread=False)
    try:
        system.configure()
        with can.Bus(interface="virtual", channel=channel) as sender:
            for msg in frames:
                sender.send(msg)
        bus = next(iter(system.buses.values()))
        start = time.perf_counter_ns()
        while bus.counters.rx < len(frames):
            system.read()
        elapsed = time.perf_counter_ns() - start
        assert bus.counters.decoded == len(frames), bus.counters
        assert all(d.rx == len(frames) // DEVICES for d in system.devices)
        return len(frames) / (elapsed / 1e9)
    finally:
        system.shutdown()


def take_us(frames: list[can.Message], variant: str, types: Mapping[str, DeviceType],
            rounds: int) -> float:
    """µs per frame of the bus's per-frame path, the best of ``rounds``."""
    channel = f"masked-{next(_channels)}"
    type_name = types[variant].name
    rows = "\n".join(f"  - {{name: m{i}, type: {type_name}, node_id: {i}, joint: j{i}}}"
                     for i in range(1, DEVICES + 1))
    text = f"bus: {{interface: virtual, channel: {channel}}}\ndevices:\n{rows}\n"
    system = CanSystem(load_config_text(text), {t.name: t for t in types.values()},
                       clock=MonotonicClock(), watchdog_thread=False)
    try:
        system.configure()
        bus = next(iter(system.buses.values()))
        take = bus._take
        ring = frames[:DEVICES]
        best = float("inf")
        stamp = 1.0
        for _ in range(rounds):
            start = time.perf_counter_ns()
            for index in range(len(frames)):
                msg = ring[index & (DEVICES - 1)]
                stamp += 1e-6
                msg.timestamp = stamp  # a new frame each time (not a duplicate)
                take(msg)
            best = min(best, (time.perf_counter_ns() - start) / len(frames) / 1e3)
        assert bus.counters.decoded == rounds * len(frames), bus.counters
        return best
    finally:
        system.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    print(provenance())
    types = _types()
    frames = {"plain": _frames(args.frames, 0), "fixed": _frames(args.frames, HOST),
              "masked": _frames(args.frames, HOST)}
    runs: dict[str, list[float]] = {k: [] for k in frames}
    for round_ in range(args.repeat):
        order = list(frames) if round_ % 2 == 0 else list(reversed(frames))
        for variant in order:
            runs[variant].append(drain(frames[variant], variant, types))
    median = {k: statistics.median(v) for k, v in runs.items()}
    us = {k: 1e6 / v for k, v in median.items()}
    best = {k: take_us(frames[k], k, types, args.repeat) for k in frames}
    print(f"{args.frames} CyberGear feedback frames of {DEVICES} motors: drained from a virtual "
          f"bus (median of {args.repeat} interleaved rounds), and the bus's per-frame path "
          f"alone (best of {args.repeat})")
    print(f"{'feedback':<46}{'drain f/s':>11}{'µs/frame':>10}{'take µs':>9}")
    for variant, label in (("plain", "plain: no id fields, exact ids"),
                           ("fixed", "fixed: id fields decoded, exact ids"),
                           ("masked", "masked: id fields decoded, masked routing")):
        print(f"{label:<46}{median[variant]:>11,.0f}{us[variant]:>10.2f}{best[variant]:>9.2f}")
    print(f"per frame, the bus's path alone: id fields add {best['fixed'] - best['plain']:.2f} µs, "
          f"masked routing {best['masked'] - best['fixed']:.2f} µs more")
    print(json.dumps({"benchmark": "masked", "frames": args.frames, "repeat": args.repeat,
                      "plain_fps": median["plain"], "fixed_fps": median["fixed"],
                      "masked_fps": median["masked"],
                      "take_plain_us": best["plain"], "take_fixed_us": best["fixed"],
                      "take_masked_us": best["masked"],
                      "id_fields_us": best["fixed"] - best["plain"],
                      "masked_routing_us": best["masked"] - best["fixed"]}))

if __name__ == "__main__":
    main()
