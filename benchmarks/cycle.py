"""Host-side cost of one control cycle (read + write) for N MIT actuators, and
the most actuators a 1 kHz loop holds: two hand-written python-can + cantools
loops (the baselines) and canplug's CanSystem, in one run, against the same
inline simulator (its time is not counted in the per-cycle cost).

The hand-written loop does the least a correct loop must: drain each bus
without blocking (``recv(0)``), decode each reply with cantools
(``decode(decode_choices=False)``), keep the newest per driver id in a dict,
then encode (cantools' ``encode``, strict as by default) and send one command
per actuator. The lean hand loop trims what a careful hand writer would: the
messages looked up once, ``encode(strict=False)``, one ``can.Message``
reused per actuator. canplug does that plus freshness per stream, policies,
counters, interfaces, pacing and the bus budget.

Per-cycle cost: the median over ``--repeat`` interleaved runs of each
loop's mean µs per cycle (``time.perf_counter_ns`` around read + write), for N
in ``--devices``, on one bus and with 4 actuators per bus. ``--hold`` then
finds, for each loop, the largest N (in steps of 4, 4 per bus) that runs at
1 kHz on the real clock for ``--hold-seconds`` with at most 1 % overruns
(the simulator pumped in the loop's idle time, as ``canplug run`` does), in
the best of ``--hold-repeat`` runs interleaved between the loops (a shared
VM's stalls make single runs miss at random); the search goes on past one
size that does not hold and stops after two in a row. The
last line is a JSON summary.

    python benchmarks/cycle.py [--devices 1,8,32,64,128] [--cycles 2000] [--repeat 3]
                               [--hold] [--hold-seconds 2] [--hold-repeat 3]
                               [--many 128]

``--many N`` runs N actuators on N/4 buses at a 1 kHz target, which this
machine cannot hold: each loop's rate shows what the CPU allows, and for
canplug whether every device stays ok and how evenly the commands went.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from collections.abc import Callable

import can

from canplug import CanSystem, FakeClock, MonotonicClock, load_config_text, load_dbc, load_plugins
from canplug.sim import Simulation, simulate_system
from _provenance import provenance  # benchmarks/_provenance.py

_channels = itertools.count()
PER_BUS = 4


def _config(devices: int, per_bus: int | None) -> str:
    tag = next(_channels)
    if per_bus is None:
        rows = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}"
                         for i in range(1, devices + 1))
        return f"bus: {{interface: virtual, channel: cycle-{tag}}}\ndevices:\n{rows}\nsimulate: true\n"
    buses = (devices + per_bus - 1) // per_bus
    bus_rows = "\n".join(f"  - {{name: b{k}, channel: cycle-{tag}-{k}}}" for k in range(buses))
    rows = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i % per_bus + 1}, "
                     f"bus: b{i // per_bus}}}" for i in range(devices))
    return f"buses:\n{bus_rows}\ndevices:\n{rows}\nsimulate: true\n"


Step = Callable[[int], None]
"""One cycle of a loop (the cycle's index), read then write."""


class Rig:
    """A loop under test with its simulator: ``step`` is what is timed."""

    def __init__(self, kind: str, devices: int, per_bus: int | None, clock: FakeClock | MonotonicClock):
        registry = load_plugins(strict=True)
        text = _config(devices, per_bus)
        self.kind = kind
        self.system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                                watchdog_thread=False)
        self.sim: Simulation = simulate_system(self.system)
        self._close: list[Callable[[], None]] = [self.sim.close]
        if kind == "canplug":
            self.system.configure()
            self.system.activate()
            self._close.insert(0, self.system.shutdown)
            handles = [self.system.command_handle(f"{d.joint}/position") for d in self.system.devices]
            system = self.system

            def step(cycle: int) -> None:
                system.read()
                target = 0.001 * (cycle % 100)
                for handle in handles:
                    handle.value = target
                system.write()

            self.step: Step = step
        else:
            self.step = self._hand(kind == "lean")
        self.sim.pump()

    def _hand(self, lean: bool) -> Step:
        device_type = load_plugins(strict=True).device_types["cubemars_ak80_9"]
        db = load_dbc(device_type.spec.dbc)
        command = db.get_message_by_name("MIT_Command")
        reply = db.get_message_by_name("MIT_Reply")
        buses: list[tuple[can.BusABC, list[int]]] = []
        for spec in self.system.spec.bus_specs:
            bus = can.Bus(interface="virtual", channel=spec.channel)
            self._close.insert(0, bus.shutdown)
            nodes = [d.node_id for d in self.system.devices if d.bus == spec.name]
            buses.append((bus, nodes))
            for node in nodes:
                bus.send(can.Message(arbitration_id=node, is_extended_id=False,
                                     data=bytes.fromhex("FFFFFFFFFFFFFFFC")))
        latest: dict[tuple[int, int], dict[str, float]] = {}
        self.latest = latest
        reply_id = reply.frame_id
        if not lean:
            def step(cycle: int) -> None:
                for index, (bus, nodes) in enumerate(buses):
                    while (msg := bus.recv(timeout=0.0)) is not None:
                        if msg.arbitration_id == reply_id and not msg.is_remote_frame:
                            values = reply.decode(msg.data, decode_choices=False)
                            latest[(index, int(values["driver_id"]))] = values
                    for node in nodes:
                        data = command.encode({"p_des": 0.001 * (cycle % 100), "v_des": 0.0,
                                               "kp": 0.0, "kd": 0.0, "t_ff": 0.0})
                        bus.send(can.Message(arbitration_id=node, is_extended_id=False, data=data))
            return step
        frames = [[can.Message(arbitration_id=node, is_extended_id=False, data=bytes(8)) for node in nodes]
                  for _, nodes in buses]
        decode = reply.decode
        encode = command.encode

        def lean_step(cycle: int) -> None:
            values_out = {"p_des": 0.001 * (cycle % 100), "v_des": 0.0, "kp": 0.0, "kd": 0.0, "t_ff": 0.0}
            data = encode(values_out, strict=False)
            for index, (bus, _) in enumerate(buses):
                recv = bus.recv
                while (msg := recv(0.0)) is not None:
                    if msg.arbitration_id == reply_id:
                        values = decode(msg.data, decode_choices=False)
                        latest[(index, values["driver_id"])] = values
                send = bus.send
                for frame in frames[index]:
                    frame.data = data
                    send(frame)
        return lean_step

    def close(self) -> None:
        for close in self._close:
            close()


def per_cycle_us(kind: str, devices: int, per_bus: int | None, cycles: int) -> float:
    """Mean µs of read + write per cycle (the simulator's pump not counted)."""
    clock = FakeClock()
    rig = Rig(kind, devices, per_bus, clock)
    try:
        step, pump = rig.step, rig.sim.pump
        total = 0
        for cycle in range(cycles):
            clock.advance(0.001)
            start = time.perf_counter_ns()
            step(cycle)
            total += time.perf_counter_ns() - start
            pump()
        if kind == "canplug":
            unhealthy = [d.name for d in rig.system.devices if d.health_state.value != "ok"]
            assert not unhealthy, unhealthy
        else:
            assert len(rig.latest) == devices, (kind, len(rig.latest))
        return total / cycles / 1e3
    finally:
        rig.close()


def holds(kind: str, devices: int, seconds: float) -> tuple[bool, float, float]:
    """Whether a 1 kHz loop of ``kind`` runs ``seconds`` with <= 1 % overruns
    (the simulator pumped in its idle time) and, for canplug, every device
    ``ok`` at the end; with its rate and overrun share."""
    ok, rate, share, _ = run_at_1khz(kind, devices, seconds)
    return ok, rate, share


def run_at_1khz(kind: str, devices: int, seconds: float) -> tuple[bool, float, float, dict[str, object]]:
    """A loop of ``kind`` at 1 kHz for ``seconds`` (the simulator pumped in its
    idle time), 4 per bus: whether it held, its rate, its overrun share, and
    what it left: for canplug the devices' health and the fewest and most
    commands a device sent; for the hand loops the actuators heard from."""
    clock = MonotonicClock(spin_quantile=0.99, spin_ceiling_ns=1_000_000)
    rig = Rig(kind, devices, PER_BUS, clock)
    try:
        period = 1_000_000
        start = due = clock.now_ns()
        end = start + round(seconds * 1e9)
        cycles = overruns = 0
        step, pump = rig.step, rig.sim.pump
        while clock.now_ns() < end:
            step(cycles)
            pump()
            cycles += 1
            due += period
            after = clock.now_ns()
            if after > due:
                overruns += 1
                if after - due > period:
                    due = after
            clock.sleep_until(due)
        rate = cycles / ((clock.now_ns() - start) / 1e9)
        share = overruns / max(cycles, 1)
        if kind == "canplug":
            devices_ = rig.system.devices
            health = {h: sum(d.health_state.value == h for d in devices_) for h in ("ok", "stale", "lost")}
            sent = [d.tx for d in devices_]
            left: dict[str, object] = {"health": health, "commands_min": min(sent),
                                       "commands_max": max(sent),
                                       "write_errors": rig.system.write_errors}
            healthy = health["ok"] == len(devices_)
        else:
            left = {"heard_from": len(rig.latest)}
            healthy = len(rig.latest) == devices
        return share <= 0.01 and rate >= 990 and healthy, rate, share, left
    finally:
        rig.close()


KINDS = ("hand", "lean", "canplug")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", default="1,8,32,64,128")
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--hold", action="store_true", help="also find the most actuators 1 kHz holds")
    parser.add_argument("--hold-seconds", type=float, default=2.0)
    parser.add_argument("--hold-max", type=int, default=64)
    parser.add_argument("--hold-repeat", type=int, default=3,
                        help="runs per loop and size in --hold; the best counts (default 3)")
    parser.add_argument("--many", type=int, default=0, metavar="N",
                        help="also run N actuators (4 per bus) at 1 kHz for --hold-seconds: the "
                             "rate each loop reaches, and whether canplug's devices all stay ok")
    args = parser.parse_args()
    print(provenance())
    counts = [int(n) for n in args.devices.split(",")]
    summary: dict[str, object] = {"benchmark": "cycle", "cycles": args.cycles, "repeat": args.repeat}
    print(f"host-side read() + write() per cycle, µs (median of {args.repeat} interleaved runs "
          f"of {args.cycles} cycles)")
    print(f"{'layout':<14} {'N':>4} {'hand':>9} {'lean':>9} {'canplug':>9} {'vs hand':>8} {'vs lean':>8}")
    rows = []
    for layout, per_bus in (("one bus", None), (f"{PER_BUS} per bus", PER_BUS)):
        for n in counts:
            samples: dict[str, list[float]] = {k: [] for k in KINDS}
            for _ in range(args.repeat):
                for kind in KINDS:  # interleaved: a slow moment of the machine hits all three
                    samples[kind].append(per_cycle_us(kind, n, per_bus, args.cycles))
            med = {k: statistics.median(v) for k, v in samples.items()}
            row = {"layout": layout, "devices": n, **{f"{k}_us": med[k] for k in KINDS},
                   "ratio_hand": med["canplug"] / med["hand"], "ratio_lean": med["canplug"] / med["lean"]}
            rows.append(row)
            print(f"{layout:<14} {n:>4} {med['hand']:>9.1f} {med['lean']:>9.1f} {med['canplug']:>9.1f} "
                  f"{row['ratio_hand']:>7.2f}x {row['ratio_lean']:>7.2f}x")
    summary["per_cycle"] = rows
    if args.hold:
        print(f"most actuators a 1 kHz loop holds ({PER_BUS} per bus, >= 990 Hz, <= 1 % overruns, "
              f"{args.hold_seconds:g} s each, simulator inline; per N the best of "
              f"{args.hold_repeat} interleaved runs, as a host stall is not the loop's)")
        most = {kind: 0 for kind in KINDS}
        failed = {kind: 0 for kind in KINDS}  # sizes in a row that did not hold
        for n in range(PER_BUS, args.hold_max + 1, PER_BUS):
            kinds = [kind for kind in KINDS if failed[kind] < 2]
            if not kinds:
                break
            runs: dict[str, list[tuple[bool, float, float]]] = {kind: [] for kind in kinds}
            for _ in range(args.hold_repeat):
                for kind in kinds:
                    runs[kind].append(holds(kind, n, args.hold_seconds))
            for kind in kinds:
                ok, rate, share = max(runs[kind], key=lambda run: (run[0], -run[2]))
                print(f"  {kind:<8} N={n:>3}: {rate:7.1f} Hz, overruns {share:6.1%} "
                      f"(runs: {', '.join(f'{r[2]:.1%}' for r in runs[kind])}) {'ok' if ok else 'no'}")
                if ok:
                    most[kind] = n
                    failed[kind] = 0
                else:
                    failed[kind] += 1
        print("  " + ", ".join(f"{k} {v}" for k, v in most.items()))
        summary["most_held_at_1khz"] = most
    if args.many:
        print(f"{args.many} actuators on {args.many // PER_BUS} buses at a 1 kHz target, "
              f"{args.hold_seconds:g} s, simulator inline (rate limited by the CPU)")
        many: dict[str, object] = {}
        for kind in KINDS:
            _, rate, share, left = run_at_1khz(kind, args.many, args.hold_seconds)
            many[kind] = {"rate_hz": rate, "overruns": share, **left}
            print(f"  {kind:<8} {rate:7.1f} Hz, overruns {share:6.1%}, {left}")
        summary["many"] = {"devices": args.many, **many}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
