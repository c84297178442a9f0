"""The ROS 2 bridge off the loop, measured: in one run,

1. **the loop with the bridge off and on**: ``examples/arm4.yaml`` and
   ``examples/quadruped.yaml`` at their 1 kHz, the demo controller driving,
   for ``--seconds`` each, with the bridge off, on writing from the loop
   (``publish="inline"``, the default) and on with its publisher thread
   (``"thread"``), a subscriber in another process taking the joint states,
   diagnostics and dynamic joint states (the topic-based interface's QoS):
   the rate, the overruns, the period's p99 and max, the bridge's own time
   per cycle (``update()``, p50 and p99), the cycles whose states a newer
   cycle's replaced before the thread wrote them. ``--repeat`` runs each
   case that many times, interleaved, and keeps the run with the fewest
   overruns (a shared machine's stalls fall on one run or another);
2. **latency**, on arm4 with the bridge as the only controller and a second
   participant (another process, in a session of its own: with Linux's
   autogroup a process of this session would share the loop's CPU share)
   streaming position commands for ``j1`` at
   ``--command-hz`` while taking the states:

   - *command -> CAN frame*: from the peer's ``write()`` of a command (wall
     clock) to the first CAN frame on the bus that carries its position
     (seen by a listener on the virtual bus, the frame's own stamp);
   - *feedback frame -> subscriber*: from the newest reply frame a
     JointState holds (the frame's stamp on the bus) to the JointState's
     arrival in the subscriber's process; and *read -> subscriber*: from
     canplug's reading of that feedback (the JointState's stamp) to the same
     arrival (the loop's wait for its next read left out).

   Both processes are on this machine: the stamps are on its clocks.

DDS stays on this machine (loopback, multicast off, peers on localhost), on
a random domain. The last line is a JSON summary.

    python benchmarks/ros2.py [--seconds 10] [--latency-seconds 10]
        [--configs arm4,quadruped] [--modes off,thread,inline] [--command-hz 100]
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools

from canplug import load_plugins
from canplug.app import App, build_app
from canplug.loop import percentile
from canplug.ros2 import Ros2Bridge, Ros2Config, TopicBasedPeer
from canplug.ros2.dds import loopback_config
from canplug_cubemars import mit_device_type
from _provenance import provenance  # benchmarks/_provenance.py

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
_MIT = cantools.database.load_file(str(mit_device_type("ak80_9").spec.dbc))


# ---- the other process -------------------------------------------------------------------

def peer_main(args: argparse.Namespace) -> int:
    """The second participant: subscribe (and stream commands for one joint
    unless ``--listen``), then write what it saw to ``--out``."""
    states: list[tuple[int, int, int]] = []

    def on_state(msg: Any, wall_ns: int) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        states.append((stamp, wall_ns, time.monotonic_ns()))

    peer = TopicBasedPeer(args.domain, on_state=on_state)
    writes: list[tuple[float, int]] = []
    try:
        peer.wait(lambda: peer.state is not None, 30.0)
        period = 1.0 / args.command_hz
        due = time.monotonic()
        end = due + args.peer_seconds
        k = 0
        while time.monotonic() < end:
            if not args.listen:
                value = 0.05 + 0.001 * (k % 1000)  # unique in a run (2.6 of p_des' LSB apart)
                wall = time.time_ns()
                peer.command([args.joint], [value])
                writes.append((value, wall))
            k += 1
            due += period
            time.sleep(max(0.0, due - time.monotonic()))
        result = {"states": states, "writes": writes, "dynamic": peer.dynamic_received,
                  "diagnostics": peer.diagnostics_received}
        Path(args.out).write_text(json.dumps(result), encoding="utf-8")
    finally:
        peer.close()
    return 0


def _spawn_peer(domain: int, seconds: float, out: Path, *, listen: bool, joint: str = "j1",
                command_hz: float = 100.0) -> subprocess.Popen[bytes]:
    command = [sys.executable, str(Path(__file__).resolve()), "--peer", "--domain", str(domain),
               "--peer-seconds", str(seconds), "--out", str(out), "--joint", joint,
               "--command-hz", str(command_hz)]
    if listen:
        command.append("--listen")
    # a session of its own, as a ROS 2 controller's process would be: with Linux's autogroup
    # the CPU is shared between sessions first, so a peer in this session would take its CPU
    # from the loop's share while other sessions are busy
    return subprocess.Popen(command, env=dict(os.environ), start_new_session=True)


# ---- this process ---------------------------------------------------------------------------

def _gains(app: App) -> dict[str, dict[str, float]]:
    return {joint: {"kp": spec.kp, "kd": spec.kd} for joint, spec in app.spec.controller.items()}


def _wait(predicate: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _ok_share(app: App) -> float:
    snapshot = app.system.snapshot()
    devices = snapshot["devices"]
    return sum(d["health"] == "ok" for d in devices.values()) / max(1, len(devices))


def run_loop(config: str, mode: str, seconds: float, domain: int, registry: Any,
             workdir: Path) -> dict[str, Any]:
    """One configuration's loop at its rate, with the bridge off or on."""
    app = build_app(EXAMPLES / f"{config}.yaml", registry)
    app.start()
    bridge: Ros2Bridge | None = None
    peer: subprocess.Popen[bytes] | None = None
    out = workdir / f"loop-{config}-{mode}.json"
    costs: list[int] = []
    try:
        if mode != "off":
            bridge = Ros2Bridge(app.system, Ros2Config(domain_id=domain, gains=_gains(app)),
                                publish=mode)  # type: ignore[arg-type]
            bridge.start()
            demo = app.loop.controller
            assert demo is not None

            def both(t: float, period: float, _bridge: Ros2Bridge = bridge) -> None:
                demo(t, period)
                start = time.perf_counter_ns()
                _bridge.update(t, period)
                costs.append(time.perf_counter_ns() - start)

            app.loop.controller = both
            peer = _spawn_peer(domain, seconds + 30.0, out, listen=True)
            _wait(lambda: bridge is not None and bridge.stats["state_subscribers"] >= 1, 20.0)
        cpu0 = os.times()
        app.loop.run(duration_s=seconds)
        cpu1 = os.times()
        stats = app.loop.stats()
        row: dict[str, Any] = {
            "config": config, "mode": mode, "rate_hz": round(stats["rate_hz"], 1),
            "cycles": stats["cycles"], "overruns": stats["overruns"],
            "overrun_percent": round(100.0 * stats["overruns"] / max(1, stats["cycles"]), 2),
            "period_p99_us": stats["period_p99_us"], "period_max_us": stats["period_max_us"],
            "cpu_percent": round(100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system))
                                 / seconds, 1),
            "devices_ok_share": round(_ok_share(app), 2)}
        if bridge is not None:
            bstats = bridge.stats
            costs.sort()
            row.update(update_p50_us=round(percentile(costs, 0.5) / 1e3, 1) if costs else None,
                       update_p99_us=round(percentile(costs, 0.99) / 1e3, 1) if costs else None,
                       states_published=bstats["states_published"],
                       states_superseded=bstats["states_superseded"],
                       publish_errors=bstats["publish_errors"])
        return row
    finally:
        if bridge is not None:
            bridge.close()
        if peer is not None:
            peer.terminate()
            peer.wait(timeout=30)
        app.stop()


def _command_frames(frames: list[can.Message], node: int) -> list[tuple[float, float]]:
    """(stamp s, p_des) of each MIT command frame to ``node`` (actions left out)."""
    out = []
    for msg in frames:
        if msg.arbitration_id != node or msg.data[:7] == b"\xff" * 7:
            continue
        out.append((msg.timestamp, _MIT.decode_message("MIT_Command", bytes(msg.data))["p_des"]))
    return out


def _ms(values: list[int]) -> dict[str, float | int | None]:
    values = sorted(values)
    if not values:
        return {"n": 0, "p50_ms": None, "p99_ms": None}
    return {"n": len(values), "p50_ms": round(percentile(values, 0.5) / 1e6, 3),
            "p99_ms": round(percentile(values, 0.99) / 1e6, 3)}


def run_latency(mode: str, seconds: float, command_hz: float, domain: int, registry: Any,
                workdir: Path) -> dict[str, Any]:
    """arm4, the bridge as the controller, a peer streaming j1's position."""
    app = build_app(EXAMPLES / "arm4.yaml", registry)
    channel = app.spec.bus_specs[0].channel
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    out = workdir / f"latency-{mode}.json"
    bridge: Ros2Bridge | None = None
    peer: subprocess.Popen[bytes] | None = None
    frames: list[can.Message] = []
    try:
        app.start()
        bridge = Ros2Bridge(app.system, Ros2Config(domain_id=domain, gains=_gains(app)),
                            publish=mode)  # type: ignore[arg-type]
        bridge.start()
        app.loop.controller = bridge
        # the offset of the wall clock from the monotonic one, on this machine
        offset_ns = time.time_ns() - time.monotonic_ns()
        peer = _spawn_peer(domain, seconds, out, listen=False, command_hz=command_hz)

        def status(loop: Any) -> None:
            while (msg := listener.recv(0.0)) is not None:
                frames.append(msg)
            if peer is not None and peer.poll() is not None:
                loop.stop()

        app.loop.run(duration_s=seconds + 40.0, on_status=status, status_interval_s=0.05)
        while (msg := listener.recv(0.0)) is not None:
            frames.append(msg)
        timed = bool(app.sim is not None and app.sim.timed)
    finally:
        if bridge is not None:
            bridge.close()
        if peer is not None and peer.poll() is None:
            peer.terminate()
        if peer is not None:
            peer.wait(timeout=30)
        app.stop()
        listener.shutdown()
    seen = json.loads(out.read_text(encoding="utf-8"))
    # command -> frame: the host's frames carry wall-clock stamps (python-can's virtual bus)
    commands = _command_frames(frames, 1)
    stamps = [round(t * 1e9) for t, _ in commands]
    to_frame: list[int] = []
    superseded = 0  # commands a newer one replaced before a cycle sent them
    for value, wall in seen["writes"]:
        start = bisect.bisect_left(stamps, wall)
        for index in range(start, len(commands)):
            if abs(commands[index][1] - value) < 0.0004:
                to_frame.append(stamps[index] - wall)
                break
        else:
            superseded += 1
    # feedback frame -> subscriber: a timed simulator stamps its replies on the
    # monotonic clock (its bus model), an untimed one on the wall clock
    replies = sorted(round(m.timestamp * 1e9) - (0 if timed else offset_ns)
                     for m in frames if m.arbitration_id == 0)
    frame_to_sub: list[int] = []
    read_to_sub: list[int] = []
    for stamp, wall_rx, mono_rx in seen["states"]:
        read_to_sub.append(wall_rx - stamp)
        index = bisect.bisect_right(replies, stamp - offset_ns) - 1
        if index >= 0:
            frame_to_sub.append(mono_rx - replies[index])
    return {"mode": mode, "commands_written": len(seen["writes"]), "commands_superseded": superseded,
            "states_received": len(seen["states"]),
            "command_to_frame": _ms(to_frame), "feedback_frame_to_subscriber": _ms(frame_to_sub),
            "read_to_subscriber": _ms(read_to_sub),
            "loop_overruns": app.loop.overruns, "loop_cycles": app.loop.cycles}


def main() -> int:
    """Run every measurement; print a table and a JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="per loop run (default 10)")
    parser.add_argument("--latency-seconds", type=float, default=10.0,
                        help="per latency run (default 10)")
    parser.add_argument("--configs", default="arm4,quadruped")
    parser.add_argument("--modes", default="off,inline,thread")
    parser.add_argument("--repeat", type=int, default=2, help="runs per case, best kept (default 2)")
    parser.add_argument("--latency-modes", default="inline,thread")
    parser.add_argument("--command-hz", type=float, default=100.0)
    parser.add_argument("--domain", type=int, default=None, help="default: random")
    # the second participant's own arguments (this script runs itself as it)
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--listen", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--peer-seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    parser.add_argument("--out", default="", help=argparse.SUPPRESS)
    parser.add_argument("--joint", default="j1", help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ.setdefault("CYCLONEDDS_URI", loopback_config())
    if args.peer:
        return peer_main(args)
    print(provenance())
    domain = args.domain if args.domain is not None else random.SystemRandom().randint(1, 232)
    registry = load_plugins()
    summary: dict[str, Any] = {"benchmark": "ros2", "domain": domain, "loop": [], "latency": []}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        print(f"{'config':10} {'bridge':7} {'rate Hz':>8} {'overruns':>15} {'p99 us':>7} "
              f"{'max us':>7} {'CPU %':>6} {'update us p50/p99':>18} {'superseded':>10} {'ok':>4}")
        cases = [(c, m) for c in args.configs.split(",") for m in args.modes.split(",")]
        runs: dict[tuple[str, str], list[dict[str, Any]]] = {case: [] for case in cases}
        for _ in range(max(1, args.repeat)):
            for config, mode in cases:  # interleaved: a stall falls on one case's run, not all
                runs[(config, mode)].append(run_loop(config, mode, args.seconds, domain, registry,
                                                     workdir))
        for case in cases:
            row = min(runs[case], key=lambda r: r["overruns"])
            row["runs_overruns"] = [r["overruns"] for r in runs[case]]
            summary["loop"].append(row)
            update = (f"{row['update_p50_us']}/{row['update_p99_us']}" if "update_p50_us" in row
                      else "-")
            print(f"{row['config']:10} {row['mode']:7} {row['rate_hz']:8.1f} "
                  f"{row['overruns']:6d} ({row['overrun_percent']:5.2f} %) "
                  f"{row['period_p99_us']:7.0f} {row['period_max_us']:7.0f} "
                  f"{row['cpu_percent']:6.1f} {update:>18} {row.get('states_superseded', '-')!s:>10} "
                  f"{row['devices_ok_share']:4.2f}", flush=True)
        for mode in args.latency_modes.split(","):
            if not mode:
                continue
            result = run_latency(mode, args.latency_seconds, args.command_hz, domain, registry,
                                 workdir)
            summary["latency"].append(result)
            print(f"latency, bridge {mode} ({result['commands_superseded']} of "
                  f"{result['commands_written']} commands superseded before a frame): "
                  f"command -> CAN frame p50 "
                  f"{result['command_to_frame']['p50_ms']} ms p99 "
                  f"{result['command_to_frame']['p99_ms']} ms (n {result['command_to_frame']['n']}); "
                  f"feedback frame -> subscriber p50 "
                  f"{result['feedback_frame_to_subscriber']['p50_ms']} ms p99 "
                  f"{result['feedback_frame_to_subscriber']['p99_ms']} ms; read -> subscriber p50 "
                  f"{result['read_to_subscriber']['p50_ms']} ms p99 "
                  f"{result['read_to_subscriber']['p99_ms']} ms", flush=True)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
