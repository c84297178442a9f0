"""Host-side cost of one control cycle (read + write) for N MIT actuators:
a hand-written python-can + cantools loop (baseline) vs canplug's CanSystem,
in one run, against the same inline simulator (its time is not counted).

The baseline does the least a correct loop must: drain the bus without
blocking, decode each reply with cantools and route it by driver id, then
encode and send one command per actuator. canplug does that plus freshness,
policies, counters and interfaces. The last line is a JSON summary.

    python benchmarks/cycle.py [--devices 4] [--cycles 5000]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import can

from canplug import CanSystem, FakeClock, load_config_text, load_dbc, load_plugins
from canplug.loop import percentile
from canplug.sim import simulate_system

_channels = itertools.count()


def _config(devices: int) -> str:
    rows = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}" for i in range(1, devices + 1))
    return (f"bus: {{interface: virtual, channel: cycle-bench-{next(_channels)}}}\n"
            f"devices:\n{rows}\nsimulate: true\n")


def run_canplug(devices: int, cycles: int) -> list[int]:
    registry = load_plugins(strict=True)
    clock = FakeClock()
    system = CanSystem(load_config_text(_config(devices)), registry.device_types, clock=clock,
                       watchdog_thread=False)
    sim = simulate_system(system)
    system.configure()
    system.activate()
    sim.pump()
    costs = []
    for cycle in range(cycles):
        clock.advance(0.001)
        start = time.perf_counter_ns()
        system.read()
        for i in range(1, devices + 1):
            system.set_command(f"m{i}/position", 0.001 * (cycle % 100))
        system.write()
        costs.append(time.perf_counter_ns() - start)
        sim.pump()
    assert all(d.health_state.value == "ok" for d in system.devices)
    system.shutdown()
    sim.close()
    return costs


def run_baseline(devices: int, cycles: int) -> list[int]:
    registry = load_plugins(strict=True)
    device_type = registry.device_types["cubemars_ak80_9"]
    db = load_dbc(device_type.spec.dbc)
    command = db.get_message_by_name("MIT_Command")
    reply = db.get_message_by_name("MIT_Reply")
    clock = FakeClock()
    # the same simulator, driven by a system object that is never configured
    shadow = CanSystem(load_config_text(_config(devices)), registry.device_types, clock=clock)
    sim = simulate_system(shadow)
    channel = shadow.spec.bus_specs[0].channel
    bus = can.Bus(interface="virtual", channel=channel)
    for node in range(1, devices + 1):
        bus.send(can.Message(arbitration_id=node, is_extended_id=False, data=bytes.fromhex("FFFFFFFFFFFFFFFC")))
    sim.pump()
    latest: dict[int, dict[str, float]] = {}
    costs = []
    for cycle in range(cycles):
        clock.advance(0.001)
        start = time.perf_counter_ns()
        while (msg := bus.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == reply.frame_id and not msg.is_remote_frame:
                values = reply.decode(msg.data, decode_choices=False)
                latest[int(values["driver_id"])] = values
        for node in range(1, devices + 1):
            data = command.encode({"p_des": 0.001 * (cycle % 100), "v_des": 0.0, "kp": 0.0,
                                   "kd": 0.0, "t_ff": 0.0})
            bus.send(can.Message(arbitration_id=node, is_extended_id=False, data=data))
        costs.append(time.perf_counter_ns() - start)
        sim.pump()
    assert len(latest) == devices
    bus.shutdown()
    sim.close()
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--devices", type=int, default=4)
    parser.add_argument("--cycles", type=int, default=5000)
    args = parser.parse_args()
    rows = {"python-can + cantools": run_baseline(args.devices, args.cycles),
            "canplug CanSystem": run_canplug(args.devices, args.cycles)}
    print(f"host-side read() + write() per cycle, {args.devices} MIT actuators, {args.cycles} cycles")
    print(f"{'':<24} {'p50 µs':>8} {'p99 µs':>8} {'mean µs':>8}")
    summary = {}
    for name, costs in rows.items():
        ordered = sorted(costs)
        p50, p99 = percentile(ordered, 0.5) / 1e3, percentile(ordered, 0.99) / 1e3
        mean = sum(costs) / len(costs) / 1e3
        print(f"{name:<24} {p50:>8.1f} {p99:>8.1f} {mean:>8.1f}")
        summary[name] = {"p50_us": p50, "p99_us": p99, "mean_us": mean}
    base = summary["python-can + cantools"]["mean_us"]
    ours = summary["canplug CanSystem"]["mean_us"]
    print(f"canplug / baseline (mean): {ours / base:.2f}x")
    print(json.dumps({"benchmark": "cycle", "devices": args.devices, "cycles": args.cycles, **summary,
                      "ratio_mean": ours / base}))


if __name__ == "__main__":
    main()
