"""Fuzz soak of CanSystem.read(): push random hostile and valid frames through
a configured, active system of four AK80-9 (node ids 1..4, no simulator),
batch by batch (send a batch from a second virtual bus, then read() until the
bus is empty), and check at the end that every frame landed in exactly one
bus counter, the counter an independent classification of the sent frames
expects, and that each device holds what its last accepted reply said.

    python benchmarks/fuzz_soak.py [--frames N] [--seed S] [--batch B]
                                   [--timestamps hostile|ordered]

Traffic: MIT replies on id 0 with known and unknown driver ids and every
length 0..8, CAN FD frames up to 64 bytes, the command ids 1..4, random 11-
and 29-bit ids, remote and error frames, exact repeats; timestamps that
advance, repeat, are 0 (none) or, with ``--timestamps hostile``, go back.

The classification: error -> error_frames; remote -> remote; any id but
standard 0 -> unknown_id; id 0 with 0 bytes -> malformed; driver id not
1..4 -> unknown_id; length not 6..8 -> malformed (whatever the timestamp);
else decoded (a duplicate or out-of-order reply is counted, not applied).

Prints the counters, frames/s, the checks; exit status 1 if any check fails
(or read() raised or returned ERROR). The last line is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
import traceback
from typing import Any

import can

from canplug import CanSystem, ReturnType, load_config_text, load_plugins

NODES = (1, 2, 3, 4)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
COUNTERS = ("decoded", "unknown_id", "malformed", "error_frames", "remote", "dispatch_errors")
STEP = 1e-4


def config_text(channel: str, max_frames: int, budget_us: float) -> str:
    devices = "\n".join(
        f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}}}" for i in NODES
    )
    return (
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        f"loop: {{rate_hz: 1000}}\n"
        f"rx: {{max_frames_per_read: {max_frames}, time_budget_us: {budget_us}}}\n"
        f"devices:\n{devices}\n"
    )


class Source:
    """Random frames with explicit timestamps (the sender keeps them)."""

    def __init__(self, rng: random.Random, hostile: bool) -> None:
        self.rng = rng
        self.now = 1000.0
        self.previous: can.Message | None = None
        # stamp modes: mostly advancing
        self.modes = ["next"] * 17 + ["same", "zero"] + (["back"] if hostile else ["next"])

    def _stamp(self) -> float:
        mode = self.rng.choice(self.modes)
        if mode == "next":
            self.now += STEP
            return self.now
        if mode == "same":
            return self.now
        if mode == "zero":
            return 0.0
        return self.now - STEP * self.rng.randint(1, 50)

    def frame(self) -> can.Message:
        rng = self.rng
        roll = rng.random()
        if roll < 0.04 and self.previous is not None:
            return self.previous  # the very same frame again
        stamp = self._stamp()
        if roll < 0.45:  # MIT reply id
            node = rng.choice(NODES) if rng.random() < 0.85 else rng.randrange(256)
            n = rng.choice((6, 7, 8)) if rng.random() < 0.75 else rng.randrange(9)
            data = bytes([node]) + rng.randbytes(n - 1) if n else b""
            msg = can.Message(timestamp=stamp, arbitration_id=0, is_extended_id=False, data=data,
                              check=False)
        elif roll < 0.52:  # CAN FD, on the reply id or another
            n = rng.choice(FD_LENGTHS)
            node = rng.choice(NODES) if rng.random() < 0.8 else rng.randrange(256)
            data = bytes([node]) + rng.randbytes(n - 1) if n else b""
            msg = can.Message(timestamp=stamp, arbitration_id=0 if rng.random() < 0.6 else rng.randrange(0x800),
                              is_extended_id=False, data=data, is_fd=True, check=False)
        elif roll < 0.60:  # the host's command ids
            msg = can.Message(timestamp=stamp, arbitration_id=rng.choice(NODES), is_extended_id=False,
                              data=rng.randbytes(rng.randrange(9)), check=False)
        elif roll < 0.72:  # random 11-bit
            msg = can.Message(timestamp=stamp, arbitration_id=rng.randrange(0x800), is_extended_id=False,
                              data=rng.randbytes(rng.randrange(9)), check=False)
        elif roll < 0.82:  # random 29-bit, extended 0 and 1 included
            ident = rng.choice((0, 1, rng.randrange(0x2000_0000)))
            msg = can.Message(timestamp=stamp, arbitration_id=ident, is_extended_id=True,
                              data=rng.randbytes(rng.randrange(9)), is_fd=rng.random() < 0.2, check=False)
        elif roll < 0.90:  # remote, any dlc 0..15
            msg = can.Message(timestamp=stamp, arbitration_id=rng.choice((0, rng.randrange(0x800))),
                              is_extended_id=rng.random() < 0.3, is_remote_frame=True,
                              dlc=rng.randrange(16), check=False)
        else:  # error frames, some also flagged remote
            msg = can.Message(timestamp=stamp, arbitration_id=rng.randrange(0x2000_0000),
                              is_extended_id=rng.random() < 0.5, is_error_frame=True,
                              is_remote_frame=rng.random() < 0.2, data=rng.randbytes(rng.randrange(9)),
                              check=False)
        self.previous = msg
        return msg


class DeviceModel:
    __slots__ = ("last", "rx", "duplicates", "out_of_order", "fault_code", "faults", "data",
                 "temperature", "error_code")

    def __init__(self) -> None:
        self.last: tuple[float, bytes] | None = None
        self.rx = self.duplicates = self.out_of_order = self.fault_code = self.faults = 0
        self.data: bytes | None = None
        self.temperature = math.nan
        self.error_code = math.nan

    def accept(self, stamp: float, data: bytes) -> None:
        if len(data) >= 7:
            self.temperature = data[6] - 40.0
        if len(data) == 8:
            code = data[7]
            if code and code != self.fault_code:
                self.faults += 1
            self.fault_code = code
            self.error_code = float(code)
        self.data = data
        self.last = (stamp, data)
        self.rx += 1

    def expected_state(self) -> dict[str, float]:
        if self.data is None:
            return dict.fromkeys(("position", "velocity", "effort"), math.nan) | {
                "temperature": self.temperature, "error_code": self.error_code}
        d = self.data
        return {
            "position": ((d[1] << 8) | d[2]) * (25.0 / 65535) - 12.5,
            "velocity": ((d[3] << 4) | (d[4] >> 4)) * (100.0 / 4095) - 50.0,
            "effort": (((d[4] & 0x0F) << 8) | d[5]) * (36.0 / 4095) - 18.0,
            "temperature": self.temperature,
            "error_code": self.error_code,
        }


class Model:
    """The expected counter of each frame, judged from the message alone."""

    def __init__(self) -> None:
        self.devices = {n: DeviceModel() for n in NODES}
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.stale_malformed = 0  # wrong-length replies older than their device's newest

    def classify(self, msg: can.Message) -> None:
        counts = self.counts
        if msg.is_error_frame:
            counts["error_frames"] += 1
            return
        if msg.is_remote_frame:
            counts["remote"] += 1
            return
        if msg.is_extended_id or msg.arbitration_id != 0:
            counts["unknown_id"] += 1
            return
        data = bytes(msg.data)
        if not data:
            counts["malformed"] += 1
            return
        device = self.devices.get(data[0])
        if device is None:
            counts["unknown_id"] += 1
            return
        stamp = msg.timestamp
        last = device.last
        if not 6 <= len(data) <= 8:
            counts["malformed"] += 1
            if stamp and last is not None and stamp < last[0]:
                self.stale_malformed += 1
            return
        counts["decoded"] += 1
        if stamp and last is not None:
            if stamp < last[0]:
                device.out_of_order += 1
                return
            if stamp == last[0] and data == last[1]:
                device.duplicates += 1
                return
        device.accept(stamp, data)


def _same(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1_000_000, help="frames to push (default 1,000,000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=5000, help="frames sent before each drain")
    parser.add_argument("--timestamps", choices=("hostile", "ordered"), default="hostile",
                        help="hostile: timestamps also go back (out-of-order frames); ordered: never")
    parser.add_argument("--max-frames-per-read", type=int, default=1000)
    parser.add_argument("--time-budget-us", type=float, default=500.0)
    args = parser.parse_args()

    registry = load_plugins(strict=True)
    channel = f"canplug-soak-{os.getpid()}"
    spec = load_config_text(config_text(channel, args.max_frames_per_read, args.time_budget_us))
    system = CanSystem(spec, registry.device_types, watchdog_thread=False)
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False, preserve_timestamps=True)
    rng = random.Random(args.seed)
    source = Source(rng, hostile=args.timestamps == "hostile")
    model = Model()
    crash: str | None = None
    not_ok = reads = sent = rx_start = 0
    gen_ns = send_ns = read_ns = 0
    wall = time.perf_counter()
    try:
        system.configure()
        system.activate()
        while sender.recv(timeout=0.0) is not None:  # the activation frames
            pass
        counters = next(iter(system.buses.values())).counters
        rx_start = counters.rx
        while sent < args.frames:
            n = min(args.batch, args.frames - sent)
            t0 = time.perf_counter_ns()
            batch = [source.frame() for _ in range(n)]
            for msg in batch:
                model.classify(msg)
            t1 = time.perf_counter_ns()
            for msg in batch:
                sender.send(msg)
            t2 = time.perf_counter_ns()
            sent += n
            while True:  # read() until a call drains nothing
                before = counters.rx
                if system.read() is not ReturnType.OK:
                    not_ok += 1
                reads += 1
                if counters.rx == before:
                    break
            t3 = time.perf_counter_ns()
            gen_ns += t1 - t0
            send_ns += t2 - t1
            read_ns += t3 - t2
    except Exception:  # the soak reports a crash instead of dying with it
        crash = traceback.format_exc()
    wall = time.perf_counter() - wall

    bus = next(iter(system.buses.values()), None)
    got: dict[str, Any] = bus.counters.as_dict() if bus is not None else {}
    received = got.get("rx", 0) - rx_start
    checks: dict[str, bool] = {
        "no_crash": crash is None,
        "read_always_ok": not_ok == 0,
        "sum_of_counters_is_rx": sum(got.get(k, 0) for k in COUNTERS) == got.get("rx"),
        "rx_is_frames_sent": received == sent,
        "counters_match_model": all(got.get(k) == model.counts[k] for k in COUNTERS),
        "no_rx_errors": got.get("rx_errors", 0) == 0,
    }
    device_ok = True
    device_rows: list[dict[str, Any]] = []
    for node, expected in model.devices.items():
        device = system.device(f"m{node}")
        row: dict[str, Any] = {"device": device.name, "rx": device.rx, "duplicates": device.duplicates,
               "out_of_order": device.out_of_order, "faults": device.faults,
               "expected": {"rx": expected.rx, "duplicates": expected.duplicates,
                            "out_of_order": expected.out_of_order, "faults": expected.faults}}
        match = (device.rx, device.duplicates, device.out_of_order, device.fault_code, device.faults) == (
            expected.rx, expected.duplicates, expected.out_of_order, expected.fault_code, expected.faults)
        if crash is None:
            for local, want in expected.expected_state().items():
                name = f"j{node}/{local}" if local in ("position", "velocity", "effort") else f"m{node}/{local}"
                match = match and _same(system.get_state(name), want)
        row["ok"] = match
        device_ok = device_ok and match
        device_rows.append(row)
    checks["devices_match_model"] = device_ok
    consistent = all(checks.values())
    system.shutdown()
    sender.shutdown()

    print(f"fuzz soak: {sent:,} frames, seed {args.seed}, batch {args.batch}, timestamps {args.timestamps}, "
          f"rx budget {args.max_frames_per_read} frames / {args.time_budget_us:g} us per read()")
    if crash is not None:
        print("CRASH:\n" + crash)
    print(f"{'counter':<16}{'canplug':>12}{'expected':>12}")
    for name in ("rx", *COUNTERS):
        want = sent if name == "rx" else model.counts[name]
        have = received if name == "rx" else got.get(name)
        flag = "" if have == want else "   <-- differs"
        print(f"{name:<16}{have:>12,}{want:>12,}{flag}")
    print(f"{'rx_errors':<16}{got.get('rx_errors', 0):>12,}")
    if model.stale_malformed:
        print(f"(of the expected malformed, {model.stale_malformed:,} are wrong-length replies older "
              "than their device's newest reply)")
    for row in device_rows:
        exp = row["expected"]
        print(f"{row['device']}: rx {row['rx']:,} (expected {exp['rx']:,}), duplicates {row['duplicates']:,} "
              f"({exp['duplicates']:,}), out_of_order {row['out_of_order']:,} ({exp['out_of_order']:,}), "
              f"faults {row['faults']:,} ({exp['faults']:,}), state {'ok' if row['ok'] else 'DIFFERS'}")
    read_s = read_ns / 1e9
    print(f"wall {wall:.1f} s: generate+classify {gen_ns / 1e9:.1f} s, send {send_ns / 1e9:.1f} s, "
          f"read() {read_s:.1f} s over {reads:,} calls")
    print(f"throughput: {sent / wall:,.0f} frames/s end to end, {sent / read_s if read_s else 0:,.0f} frames/s in read()")
    for name, ok in checks.items():
        print(f"check {name}: {'ok' if ok else 'FAILED'}")
    print("CONSISTENT" if consistent else "INCONSISTENT")
    summary = {
        "frames": sent, "seed": args.seed, "batch": args.batch, "timestamps": args.timestamps,
        "wall_s": round(wall, 2), "read_s": round(read_s, 2), "reads": reads,
        "frames_per_s": round(sent / wall), "read_frames_per_s": round(sent / read_s) if read_s else None,
        "counters": {k: got.get(k) for k in ("rx", *COUNTERS, "rx_errors")},
        "expected": model.counts, "stale_malformed": model.stale_malformed,
        "checks": checks, "consistent": consistent,
    }
    print(json.dumps(summary))
    return 0 if consistent else 1


if __name__ == "__main__":
    sys.exit(main())
