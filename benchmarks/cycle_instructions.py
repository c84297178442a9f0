"""Instructions per control cycle (read + write) under callgrind: a figure
that does not move with the machine's load, for comparing two canplugs (say,
before and after a change on the hot path) on a shared VM.

Each measurement runs the cycle loop twice in fresh processes under
``valgrind --tool=callgrind``, with ``--cycles`` and with twice as many; the
difference of the two totals, divided by ``--cycles``, is the cost of a
cycle, start-up and teardown cancelled out. The simulator answering inline
is counted too (it is the same in both canplugs: it takes the same frames).
The hand-written python-can + cantools loop of ``benchmarks/cycle.py`` is the
baseline, in the same run.

    python benchmarks/cycle_instructions.py [--config arm4|same8] [--cycles 400]
        [--python PATH ...]

``--python`` (repeatable) names the interpreters of the environments to
compare (each with its own canplug installed); by default this one. The
configs: ``arm4`` (examples/arm4.yaml: four models on one payload-routed
reply id, the case the shared-id decode fix changed) and ``same8`` (eight
AK80-9 on one bus). The last line is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_CONFIGS = {
    "arm4": (ROOT / "examples" / "arm4.yaml").read_text(encoding="utf-8"),
    "same8": ("bus: {interface: virtual, channel: instr-same8, bitrate: 1000000}\n"
              "loop: {rate_hz: 1000}\ndevices:\n"
              + "".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}}}\n"
                        for i in range(1, 9)) + "simulate: true\n"),
}

_CANPLUG = r'''
import sys
from canplug import CanSystem, FakeClock, load_config_text, load_plugins
from canplug.sim import simulate_system
text, cycles = sys.stdin.read(), int(sys.argv[1])
registry = load_plugins(strict=True)
clock = FakeClock()
system = CanSystem(load_config_text(text), registry.device_types, clock=clock, watchdog_thread=False)
sim = simulate_system(system, clock=clock, models=registry.sim_models)
system.configure()
system.activate()
commands = [n for n in system.command_interface_names if n.endswith(("/position", "/kp", "/kd"))]
for k in range(cycles):
    system.read()
    for n in commands:
        system.set_command(n, 20.0 if n.endswith("/kp") else 1.0 if n.endswith("/kd") else 0.001 * (k % 100))
    system.write()
    sim.pump()
    clock.advance(0.001)
system.shutdown()
sim.close()
'''

_HAND = r'''
import sys, can, cantools, yaml
from canplug import load_plugins
text, cycles = sys.stdin.read(), int(sys.argv[1])
spec = yaml.safe_load(text)
registry = load_plugins(strict=True)
from canplug import CanSystem, FakeClock, load_config_text
from canplug.sim import simulate_system
clock = FakeClock()
system = CanSystem(load_config_text(text), registry.device_types, clock=clock, watchdog_thread=False)
sim = simulate_system(system, clock=clock, models=registry.sim_models)  # the same simulated side
db = cantools.database.load_file(registry.device_types["cubemars_ak80_9"].spec.dbc)
command, reply = db.get_message_by_name("MIT_Command"), db.get_message_by_name("MIT_Reply")
bus = can.Bus(interface="virtual", channel=spec["bus"]["channel"])
nodes = [d["node_id"] for d in spec["devices"]]
for node in nodes:
    bus.send(can.Message(arbitration_id=node, is_extended_id=False, data=bytes.fromhex("FFFFFFFFFFFFFFFC")))
latest = {}
for k in range(cycles):
    while (msg := bus.recv(0.0)) is not None:
        if msg.arbitration_id == 0 and not msg.is_remote_frame:
            values = reply.decode(msg.data, decode_choices=False)
            latest[int(values["driver_id"])] = values
    for node in nodes:
        data = command.encode({"p_des": 0.001 * (k % 100), "v_des": 0.0, "kp": 20.0, "kd": 1.0, "t_ff": 0.0})
        bus.send(can.Message(arbitration_id=node, is_extended_id=False, data=data))
    sim.pump()
    clock.advance(0.001)
bus.shutdown()
sim.close()
'''


def _instructions(python: str, program: str, config: str, cycles: int) -> int:
    """Total instructions (callgrind's ``Ir``) of one run of ``program``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", python, "-c",
                        program, str(cycles)], input=config, text=True, capture_output=True,
                       check=True, cwd=tmp, env={**os.environ, "PYTHONHASHSEED": "0"})
        summary = re.search(r"^summary:\s+(\d+)", out.read_text(), re.M)
        assert summary is not None, "callgrind wrote no summary"
        return int(summary.group(1))


def per_cycle(python: str, program: str, config: str, cycles: int) -> float:
    """Instructions of one cycle: the difference of a run of ``2 * cycles``
    and one of ``cycles``, divided by ``cycles``."""
    return (_instructions(python, program, config, 2 * cycles)
            - _instructions(python, program, config, cycles)) / cycles


def _which(python: str) -> str:
    return subprocess.run([python, "-c", "import canplug, os; print(os.path.dirname(canplug.__file__))"],
                          capture_output=True, text=True, check=True, cwd=tempfile.gettempdir()).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", choices=sorted(_CONFIGS), default="arm4")
    parser.add_argument("--cycles", type=int, default=400)
    parser.add_argument("--python", action="append", help="an interpreter to measure (repeatable)")
    args = parser.parse_args()
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind is not installed")
    pythons = args.python or [sys.executable]
    config = _CONFIGS[args.config]
    results: dict[str, dict[str, float]] = {}
    print(f"config {args.config}, {args.cycles} and {2 * args.cycles} cycles, instructions per cycle "
          f"(the inline simulator included in both loops: the hand loop's change between two "
          f"environments is the simulator's)")
    for python in pythons:
        hand = per_cycle(python, _HAND, config, args.cycles)
        cost = per_cycle(python, _CANPLUG, config, args.cycles)
        where = _which(python)
        results[where] = {"hand": hand, "canplug": cost}
        print(f"  {where}: hand loop {hand / 1e6:.3f} M, canplug {cost / 1e6:.3f} M "
              f"({cost / hand:.2f}x the hand loop)")
    if len(pythons) == 2:
        (first, a), (second, b) = results.items()
        sim = b["hand"] - a["hand"]
        engine = (b["canplug"] - a["canplug"]) - sim
        print(f"  second / first: canplug {b['canplug'] / a['canplug']:.3f}, hand loop "
              f"{b['hand'] / a['hand']:.3f}; the engine's own change per cycle, the simulator's "
              f"taken out: {engine / 1e3:+.1f} k instructions")
    print(json.dumps({"config": args.config, "cycles": args.cycles, "results": results}))


if __name__ == "__main__":
    main()
