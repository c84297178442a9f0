"""Simulated devices in their own process: round trip and the highest loop
rate each transport holds, against the in-process baseline, in one run.

Transports:

- ``inproc``: the baseline, what ``simulate: true`` does: python-can's
  virtual bus, the simulator pumped inline by the loop's thread;
- ``inproc-thread``: the same with the simulator in a thread of the host's
  process (``--sim-thread``): one interpreter lock for both;
- ``udp_multicast``: ``canplug sim`` in another process, python-can's
  udp_multicast on an interface-local IPv6 group (this machine only);
- ``remote``: python-can-remote's ``remote`` interface through its server
  (a third process, a virtual bus inside), if ``can_remote`` is installed.

Measured for each: the round trip of one command to its reply (p50, p99),
the highest loop rate (4 MIT actuators, demo controller, ``canplug run``'s
engine) held with at most 1 % overruns, each step's overruns, missed
replies and CPU use of the host and of the simulator's process, and the
cost of one send and one receive on the host's side of the transport. The
last line is a JSON summary.

    python benchmarks/crossprocess.py [--step-s 2] [--samples 2000]
        [--rates 250,500,750,1000,1500,2000] [--transports inproc,udp_multicast]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from canplug import load_plugins
from canplug.app import build_app
from canplug.bus_open import open_python_can_bus
from canplug.loop import percentile
from canplug.plugins import Registry

GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"  # interface-local: never leaves the machine
DEVICES = 4


def _config(bus: str, *, simulate: bool) -> str:
    rows = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}}}"
                     for i in range(1, DEVICES + 1))
    joints = "\n".join(f"  j{i}: {{kind: sine, amplitude: 0.5, frequency_hz: 0.5, kp: 20, kd: 1}}"
                       for i in range(1, DEVICES + 1))
    # 8 Mbit/s: only so that the bus budget admits the faster steps; no wire is modelled
    bus = bus.replace("{", "{bitrate: 8000000, ", 1)
    return (f"bus: {bus}\nloop: {{rate_hz: 1000}}\ndevices:\n{rows}\ncontroller:\n{joints}\n"
            f"simulate: {'true' if simulate else 'false'}\n")


def _cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of a process (this one for ``None``)."""
    if pid is None:
        usage = os.times()
        return usage.user + usage.system
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Transport:
    """One way of reaching the simulated devices."""

    def __init__(self, name: str, bus: str, *, simulate: bool, threaded: bool = False) -> None:
        self.name = name
        self.bus = bus
        self.simulate = simulate
        self.threaded = threaded
        self.sim_pid: int | None = None
        self.bus_args: dict[str, Any] = {}

    @contextlib.contextmanager
    def running(self, workdir: Path) -> Iterator[Path]:
        """The configuration file, with the simulator (if separate) serving it."""
        config = workdir / f"{self.name}.yaml"
        config.write_text(_config(self.bus, simulate=self.simulate), encoding="utf-8")
        if self.simulate:
            yield config
            return
        sim = subprocess.Popen([sys.executable, "-m", "canplug", "sim", str(config), "--json",
                                "--status-interval", "60"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        try:
            assert sim.stdout is not None
            line = sim.stdout.readline()
            if not line:
                raise RuntimeError(f"canplug sim did not start: {sim.stderr.read() if sim.stderr else ''}")
            self.sim_pid = sim.pid
            yield config
        finally:
            sim.send_signal(signal.SIGTERM)
            sim.communicate(timeout=30)
            self.sim_pid = None


def round_trip(transport: Transport, config: Path, registry: Registry, samples: int) -> dict[str, Any]:
    """One command, then wait for its reply: send to receive on the host's raw bus."""
    app = build_app(config, registry, sim_threaded=transport.threaded)
    app.open()
    try:
        system = app.system
        app.activate()  # starts a threaded simulator too
        device = system.devices[0]
        frame = device.encode({"position": 0.0, "velocity": 0.0, "kp": 1.0, "kd": 0.1, "effort": 0.0})
        assert frame is not None
        raw = system.buses[device.bus].raw
        assert raw is not None
        inline = app.sim is not None and not transport.threaded
        times: list[int] = []
        lost = 0
        reply_id = device.feedback_route.wire_id if device.feedback_route else 0
        for _ in range(samples + 50):
            while raw.recv(timeout=0) is not None:  # nothing stale in the way
                pass
            start = time.perf_counter_ns()
            raw.send(frame)
            if inline:
                assert app.sim is not None
                app.sim.pump()
            deadline = start + 100_000_000
            got = None
            while time.perf_counter_ns() < deadline:
                msg = raw.recv(timeout=0.1)
                if msg is not None and msg.arbitration_id == reply_id:
                    got = msg
                    break
            if got is None:
                lost += 1
                continue
            times.append(time.perf_counter_ns() - start)
        times = sorted(times[50:])
        return {"p50_us": percentile(times, 0.5) / 1e3, "p99_us": percentile(times, 0.99) / 1e3,
                "max_us": times[-1] / 1e3, "samples": len(times), "lost": lost}
    finally:
        app.stop()


def loop_step(transport: Transport, config: Path, registry: Registry, rate_hz: float,
              seconds: float) -> dict[str, Any]:
    """``canplug run``'s engine for ``seconds`` at ``rate_hz``."""
    app = build_app(config, registry, rate_hz=rate_hz, sim_threaded=transport.threaded)
    cpu_host, cpu_sim, wall = _cpu_s(None), _cpu_s(transport.sim_pid) if transport.sim_pid else 0.0, \
        time.perf_counter()
    try:
        app.start()
        app.loop.run(duration_s=seconds)
    finally:
        app.stop()
    wall = time.perf_counter() - wall
    snapshot = app.snapshot()
    loop = snapshot["loop"]
    devices = snapshot["devices"].values()
    return {
        "rate_hz": rate_hz, "achieved_hz": round(loop["rate_hz"], 1), "cycles": loop["cycles"],
        "overruns": loop["overruns"],
        "overrun_percent": 100.0 * loop["overruns"] / max(1, loop["cycles"]),
        "missed": sum(d["missed"] for d in devices),
        "missed_percent": 100.0 * sum(d["missed"] for d in devices) / max(1, sum(d["tx"] for d in devices)),
        "period_p99_us": loop["period_p99_us"],
        "cpu_host": round((_cpu_s(None) - cpu_host) / wall, 2),
        "cpu_sim": round((_cpu_s(transport.sim_pid) - cpu_sim) / wall, 2) if transport.sim_pid else None,
    }


def per_frame_cost(interface: str, channel: str, options: dict[str, Any], frames: int = 5000
                   ) -> dict[str, float]:
    """µs per send and per receive (send to delivered) of an 8-byte frame on
    the host's side of a transport: two buses of this process on one channel,
    one frame at a time."""
    a = open_python_can_bus(interface=interface, channel=channel, bitrate=1_000_000, options=options)
    b = open_python_can_bus(interface=interface, channel=channel, bitrate=1_000_000, options=options)
    try:
        msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8))
        send_ns = recv_ns = 0
        got = 0
        for _ in range(frames):  # one at a time: no receive buffer overflows
            t0 = time.perf_counter_ns()
            a.send(msg)
            t1 = time.perf_counter_ns()
            if b.recv(timeout=1.0) is None:
                break
            recv_ns += time.perf_counter_ns() - t1
            send_ns += t1 - t0
            got += 1
        return {"send_us": round(send_ns / max(1, got) / 1e3, 2),
                "recv_us": round(recv_ns / max(1, got) / 1e3, 2), "received": got}
    finally:
        a.shutdown()
        b.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--step-s", type=float, default=2.0, help="seconds per loop-rate step")
    parser.add_argument("--samples", type=int, default=2000, help="round trips per transport")
    parser.add_argument("--rates", default="250,500,750,1000,1500,2000")
    # the steps past the held rate make every device stale by design: the figures
    # say so, one warning line per health change on stderr would bury them
    logging.getLogger("canplug").setLevel(logging.ERROR)
    parser.add_argument("--transports", default="inproc,inproc-thread,udp_multicast,remote")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so that the finally clauses stop what started
    rates = [float(r) for r in args.rates.split(",")]
    wanted = args.transports.split(",")
    registry = load_plugins(strict=True)
    port = random.randint(20000, 40000)
    transports = [
        Transport("inproc", "{interface: virtual, channel: xproc-bench}", simulate=True),
        Transport("inproc-thread", "{interface: virtual, channel: xproc-bench-t}", simulate=True,
                  threaded=True),
    ]
    if importlib.util.find_spec("msgpack") is not None:
        transports.append(Transport("udp_multicast", f"{{interface: udp_multicast, channel: '{GROUP}', "
                                    f"options: {{port: {port}}}}}", simulate=False))
    server: subprocess.Popen[str] | None = None
    remote_port = _free_port()
    if "remote" in wanted and importlib.util.find_spec("can_remote") is not None:
        server = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual",
                                   "-c", "xproc-remote", "-H", "127.0.0.1", "-p", str(remote_port)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(100):  # until it listens
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", remote_port), 0.1):
                break
            time.sleep(0.05)
        transports.append(Transport("remote", f"{{interface: remote, channel: "
                                    f"'ws://127.0.0.1:{remote_port}/'}}", simulate=False))
    results: dict[str, Any] = {}
    costs: dict[str, Any] = {"virtual": per_frame_cost("virtual", "xproc-cost", {})}
    if importlib.util.find_spec("msgpack") is not None:
        costs["udp_multicast"] = per_frame_cost("udp_multicast", GROUP, {"port": port + 1})
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for transport in transports:
                if transport.name not in wanted:
                    continue
                with transport.running(Path(tmp)) as config:
                    rt = round_trip(transport, config, registry, args.samples)
                    print(f"{transport.name}: round trip p50 {rt['p50_us']:.0f} µs, p99 "
                          f"{rt['p99_us']:.0f} µs ({rt['samples']} samples, {rt['lost']} lost)",
                          flush=True)
                    steps = []
                    for rate in rates:
                        step = loop_step(transport, config, registry, rate, args.step_s)
                        steps.append(step)
                        print(f"  {rate:6.0f} Hz: {step['achieved_hz']:7.1f} Hz achieved, overruns "
                              f"{step['overrun_percent']:5.2f} %, missed {step['missed_percent']:5.2f} %, "
                              f"cpu host {step['cpu_host']:.2f} sim {step['cpu_sim']}", flush=True)
                    held = [s["rate_hz"] for s in steps if s["overrun_percent"] <= 1.0]
                    results[transport.name] = {"round_trip": rt, "steps": steps,
                                               "highest_rate_hz": max(held) if held else None}
    finally:
        if server is not None:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=10)
    summary = {name: {"p50_us": r["round_trip"]["p50_us"], "p99_us": r["round_trip"]["p99_us"],
                      "highest_rate_hz": r["highest_rate_hz"]} for name, r in results.items()}
    print(json.dumps({"benchmark": "crossprocess", "devices": DEVICES, "cpus": os.cpu_count(),
                      "load_avg": os.getloadavg(), "summary": summary, "per_frame": costs,
                      "results": results}))


if __name__ == "__main__":
    main()
