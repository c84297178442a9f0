"""End to end over RTPS on the loopback interface: a process of its own
plays ros2_control's topic-based interface (``python -m canplug.ros2.peer``,
the interface's QoS), sees canplug's states, dynamic joint states and
diagnostics, drives four simulated joints to commanded positions, and
leaves; the command watchdog is then seen to apply in canplug's process.

The control loop runs in real time here (250 Hz), the simulator answering
inline in its idle time. No duration is asserted: the run ends when the
peer has left and the watchdog applied, or after a generous bound.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys

import can
import pytest

pytest.importorskip("cyclonedds", reason="the ros2 extra (cyclonedds) is not installed")

from canplug import CanSystem, ControlLoop, Registry, load_config_text  # noqa: E402
from canplug.ros2 import Ros2Bridge, Ros2Config  # noqa: E402
from canplug.ros2.dds import loopback_config  # noqa: E402
from canplug.sim import simulate_system  # noqa: E402
from conftest import arm_yaml, drain  # noqa: E402

TARGETS = {"j1": 0.5, "j2": -0.3, "j3": 0.2, "j4": -0.1}
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")


@pytest.mark.parametrize("scope", ["loopback", "localhost"])
def test_a_separate_participant_drives_the_joints_then_leaves(
        channel: str, registry: Registry, listener_bus: can.BusABC, scope: str) -> None:
    """``loopback``: our CYCLONEDDS_URI (loopback only, multicast off);
    ``localhost``: ROS 2's own ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
    and no Cyclone configuration, as rmw_cyclonedds_cpp turns it into one
    (multicast off, peers on localhost: the traffic stays on this machine)."""
    domain = random.SystemRandom().randint(1, 232)
    env = ({"CYCLONEDDS_URI": loopback_config()} if scope == "loopback"
           else {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "CYCLONEDDS_URI": ""})
    system = CanSystem(load_config_text(arm_yaml(channel, rate_hz=250)), registry.device_types)
    sim = simulate_system(system, models=registry.sim_models)
    config = Ros2Config(domain_id=domain, dynamic_joint_states_hz=25,
                        gains={j: {"kp": 20.0, "kd": 1.0} for j in TARGETS})
    bridge = Ros2Bridge(system, config, environ=env)
    peer: subprocess.Popen[str] | None = None
    try:
        system.configure()
        system.activate()
        sim.pump()
        bridge.start()
        drive = ",".join(f"{j}={p}" for j, p in TARGETS.items())
        peer = subprocess.Popen(
            [sys.executable, "-m", "canplug.ros2.peer", "--domain", str(domain), "--drive", drive,
             "--tolerance", "0.02", "--timeout", "60"],
            env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        loop = ControlLoop(system, 250, bridge, idle=sim.pump)
        frames: list[can.Message] = []

        def status(running: ControlLoop) -> None:
            frames.extend(drain(listener_bus))  # keep the listener's queue short
            if peer is not None and peer.poll() is not None and bridge.held is not None:
                running.stop()

        loop.run(duration_s=120, on_status=status, status_interval_s=0.1)
        frames.extend(drain(listener_bus))
        out, err = peer.communicate(timeout=30)
        assert peer.returncode == 0, (out, err)
        report = json.loads(out.strip().splitlines()[-1])
        # it saw the states (the four joints), the diagnostics (every device ok:
        # idle joints answer their zero command) and the dynamic joint states
        assert report["states_seen"] and report["reached"], report
        assert set(report["first_positions"]) == set(TARGETS)
        for joint, target in TARGETS.items():
            assert report["final_positions"][joint] == pytest.approx(target, abs=0.05)
        assert report["diagnostics_received"] >= 1 and report["dynamic_received"] >= 1
        levels = report["diagnostics"]
        assert {name: level for name, (level, _) in levels.items()} == {
            "canplug: m1": 0, "canplug: m2": 0, "canplug: m3": 0, "canplug: m4": 0,
            "canplug: ros2 bridge": 0}
        assert report["dynamic_names"] == ["j1", "m1", "j2", "m2", "j3", "m3", "j4", "m4"]
        # canplug's side: the commands came, then the publisher left: the watchdog applied
        stats = bridge.stats
        assert stats["command_messages"] >= 1 and stats["unknown_joints"] == 0
        assert bridge.held is not None and "went away" in bridge.held
        assert system.watchdog_trips == 1
        exits = [m.arbitration_id for m in frames if bytes(m.data) == EXIT]
        assert sorted(exits) == [1, 2, 3, 4]  # each device's on_watchdog action, once
        assert stats["publish_errors"] == 0
    finally:
        if peer is not None and peer.poll() is None:
            peer.kill()
            peer.communicate()
        bridge.close()
        system.shutdown()
        sim.close()
