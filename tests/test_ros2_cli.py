"""ROS 2 from the command line and the app (issue 19 items 6, 7, 8):
``canplug run CONFIG --ros2`` (or a ``ros2:`` section) with a separate
participant commanding it and seeing its states; SIGTERM with ROS 2 on
(every exit frame, exit 143); the one-line errors (no extra: exit 2; no
usable network interface: exit 1); ``canplug check`` of the section without
DDS; the snapshot's bridge and hold; one process per bus of one robot, in
one domain.

DDS stays on this machine (loopback only, multicast off: ``CYCLONEDDS_URI``
from :func:`canplug.ros2.dds.loopback_config`), on a random domain. No
duration is asserted: each wait has a generous bound.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, get_type_hints

import pytest

from canplug import FakeClock, Registry
from canplug.app import App, build_app
from canplug.snapshot import Ros2Snapshot, WatchdogSnapshot

from conftest import EXAMPLES

HAS_DDS = importlib.util.find_spec("cyclonedds") is not None
needs_dds = pytest.mark.skipif(not HAS_DDS, reason="the ros2 extra (cyclonedds) is not installed")

ROS2_ARM4 = EXAMPLES / "ros2_arm4.yaml"
DOMAIN = random.SystemRandom().randint(1, 232)
TARGETS = {"j1": 0.5, "j2": -0.3, "j3": 0.2, "j4": -0.1}
EXIT = "FFFFFFFFFFFFFFFD"
MISSING = ('error: ROS 2 needs Cyclone DDS, which is not installed: pip install "canplug[ros2]" '
           '(from a checkout: pip install ".[ros2]")')
WAIT_S = 60.0
# run the CLI in a process where cyclonedds cannot be imported: the extra not installed
NO_DDS = ("import sys; sys.modules['cyclonedds'] = None\n"
          "from canplug.cli import main\nsys.exit(main(sys.argv[1:]))\n")


def _loopback() -> str:
    if not HAS_DDS:
        return ""
    from canplug.ros2.dds import loopback_config

    return loopback_config()


ENV = {"CYCLONEDDS_URI": _loopback(), "ROS_DOMAIN_ID": str(DOMAIN)}


def copy_of(path: Path, tmp_path: Path, *, extra: str = "") -> Path:
    """``path`` on virtual channels of this test's own."""
    text = re.sub(r"channel: ([\w-]+)", lambda m: f"channel: {m.group(1)}-{tmp_path.name}",
                  path.read_text(encoding="utf-8"))
    out = tmp_path / path.name
    out.write_text(text + extra, encoding="utf-8")
    return out


def canplug(*args: str | Path, env: dict[str, str] | None = None, hide_dds: bool = False,
            timeout: float = 120) -> subprocess.CompletedProcess[str]:
    command = ([sys.executable, "-c", NO_DDS] if hide_dds else [sys.executable, "-m", "canplug"])
    return subprocess.run([*command, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **ENV, **(env or {})})


def errors(result: subprocess.CompletedProcess[str]) -> list[str]:
    assert "Traceback" not in result.stderr, result.stderr
    return [line for line in result.stderr.splitlines() if line.startswith("error: ")]


# ---- without DDS -----------------------------------------------------------------------------

def test_check_checks_the_section_without_dds() -> None:
    result = canplug("check", ROS2_ARM4, hide_dds=True)
    assert result.returncode == 0, result.stderr
    assert ("ros2: node /canplug (domain ROS_DOMAIN_ID or 0), publishing /robot_joint_states "
            "(4 joints), /dynamic_joint_states, /diagnostics; taking /robot_joint_commands for "
            "j1, j2, j3, j4") in result.stdout
    summary = json.loads(canplug("check", ROS2_ARM4, "--json", hide_dds=True).stdout)
    assert summary["ros2"]["gains"]["j2"] == {"kp": 40.0, "kd": 2.0}
    assert summary["ros2"]["commanded"] == ["j1", "j2", "j3", "j4"]
    off = json.loads(canplug("check", ROS2_ARM4, "--json", "--no-ros2", hide_dds=True).stdout)
    assert off["ros2"] is None


def test_run_without_the_extra_is_one_line_exit_2(tmp_path: Path) -> None:
    config = copy_of(ROS2_ARM4, tmp_path)
    result = canplug("run", config, "--duration", "0.2", hide_dds=True)
    assert result.returncode == 2 and errors(result) == [MISSING], result.stderr
    # --no-ros2: the same file runs on the demo controller, no DDS needed
    result = canplug("run", config, "--duration", "0.2", "--no-ros2", "--json", hide_dds=True)
    assert result.returncode == 0, result.stderr
    assert "ros2" not in json.loads(result.stdout.splitlines()[-1])


def test_ros2_asked_of_a_file_without_the_section(tmp_path: Path) -> None:
    result = canplug("run", copy_of(EXAMPLES / "arm4.yaml", tmp_path), "--ros2", "--duration",
                     "0.2", hide_dds=True)
    assert result.returncode == 2
    assert errors(result) == [
        f"error: {tmp_path / 'arm4.yaml'}: ros2.gains.j1: joint 'j1' needs kp, kd (command "
        f"interfaces a JointState cannot carry): expected ros2.gains.j1: {{kp: ..., kd: ...}} "
        f"(--ros2, and the file has no ros2: section: add one)"]


# ---- with DDS --------------------------------------------------------------------------------

@needs_dds
def test_no_usable_network_interface_is_one_line_exit_1(tmp_path: Path) -> None:
    bad = ("<CycloneDDS><Domain><General><Interfaces><NetworkInterface name=\"no_such_if0\"/>"
           "</Interfaces></General></Domain></CycloneDDS>")
    record = tmp_path / "frames.log"
    result = canplug("run", copy_of(ROS2_ARM4, tmp_path), "--duration", "0.5", "--record", record,
                     env={"CYCLONEDDS_URI": bad})
    assert result.returncode == 1, result.stderr
    (line,) = errors(result)
    assert line.startswith(f"error: DDS: cannot open domain {DOMAIN}: ")
    assert "check the network interfaces and CYCLONEDDS_URI" in line
    assert "#FFFFFFFFFFFFFFFC" not in record.read_text(encoding="utf-8")  # nothing was enabled


def _exit_frames(record: Path) -> list[int]:
    """Node ids of the exit frames (exit motor mode) in a candump log."""
    found = re.findall(r"^\(\S+\) \S+ ([0-9A-F]{3})#" + EXIT + r"\b",
                       record.read_text(encoding="utf-8"), flags=re.MULTILINE)
    return [int(node, 16) for node in found]


@needs_dds
def test_a_participant_drives_canplug_run_then_sigterm_sends_every_exit_frame(
        tmp_path: Path) -> None:
    """``canplug run examples/ros2_arm4.yaml`` in a process of its own; this
    process plays the topic-based interface (its QoS), sees the states, drives
    the four joints to their targets; then, the publisher still there,
    SIGTERM: canplug exits 143 having sent each device's exit frame once
    (closing the bridge is no reason to trip the watchdog)."""
    from canplug.ros2 import TopicBasedPeer

    record = tmp_path / "frames.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "canplug", "run", str(copy_of(ROS2_ARM4, tmp_path)), "--json",
         "--status-interval", "0.1", "--record", str(record)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **ENV})
    peer = TopicBasedPeer(DOMAIN, environ=ENV)
    try:
        names = list(TARGETS)
        assert peer.wait(lambda: set(names) <= set(peer.positions()), WAIT_S), "no states came"

        def reached() -> bool:
            positions = peer.positions()
            if all(abs(positions[n] - TARGETS[n]) < 0.02 for n in names):
                return True
            peer.command(names, [TARGETS[n] for n in names])  # as the interface: while off target
            return False

        assert peer.wait(reached, WAIT_S, poll_s=0.02), peer.positions()
        assert peer.command_subscribers == 1
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        peer.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err and "error:" not in err, err
    assert "ros2: node /canplug on DDS domain" in err
    assert sorted(_exit_frames(record)) == [1, 2, 3, 4], "each device's exit frame, once"
    final = json.loads(out.strip().splitlines()[-1])
    ros2 = final["ros2"]
    assert set(ros2) == set(get_type_hints(Ros2Snapshot))  # typed: every field, no other
    assert ros2["node"] == "/canplug" and ros2["domain_id"] == DOMAIN
    assert ros2["command_messages"] >= 1 and ros2["unknown_joints"] == 0
    assert ros2["watchdog_trips"] == 0 and ros2["held"] is None
    assert ros2["states_published"] > 0 and ros2["publish_errors"] == 0
    assert final["watchdog"]["trips"] == 0


# ---- in-process: the app with its bridge -----------------------------------------------------

class Cycler:
    """Apps under fake clocks, cycled by hand (DDS delivers on its own threads)."""

    def __init__(self, *apps: App) -> None:
        self.apps = apps

    def cycle(self) -> None:
        for app in self.apps:
            system = app.system
            system.read()
            assert app.bridge is not None
            app.bridge.update()
            system.write()
            app.idle()
            clock = system.clock
            assert isinstance(clock, FakeClock)
            clock.advance(0.001)

    def until(self, predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.cycle()
            if predicate():
                return True
            time.sleep(0.0005)
        return False


@pytest.fixture
def make_app(registry: Registry, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., App]]:
    for key, value in ENV.items():
        monkeypatch.setenv(key, value)
    apps: list[App] = []

    def make(path: Path, **options: Any) -> App:
        app = build_app(path, registry, clock=FakeClock(), **options)
        apps.append(app)
        app.open()
        app.activate()
        return app

    yield make
    for app in apps:
        app.stop()


@needs_dds
def test_the_hold_is_in_the_snapshot(tmp_path: Path, make_app: Callable[..., App]) -> None:
    from canplug.ros2 import TopicBasedPeer

    app = make_app(copy_of(ROS2_ARM4, tmp_path))
    assert app.controller is None and app.loop.controller is app.bridge
    bridge = app.bridge
    assert bridge is not None
    rig = Cycler(app)
    peer = TopicBasedPeer(DOMAIN, environ=ENV)
    try:
        assert rig.until(lambda: bridge.stats["command_publishers"] == 1)
        peer.command(["j1"], [0.25])
        assert rig.until(lambda: app.system.get_command("j1/position") == 0.25)
        watchdog = app.snapshot()["watchdog"]
        assert set(watchdog) == set(get_type_hints(WatchdogSnapshot))
        assert not watchdog["held"] and watchdog["held_reason"] is None
    finally:
        peer.close()
    assert rig.until(lambda: bridge.held is not None)
    snapshot = app.snapshot()
    reason = "the last command publisher of /robot_joint_commands went away"
    assert snapshot["watchdog"]["held"] is True
    assert snapshot["watchdog"]["held_reason"] == f"ros2: {reason}"
    assert snapshot["ros2"]["held"] == reason and snapshot["ros2"]["watchdog_trips"] == 1
    if importlib.util.find_spec("prometheus_client") is not None:  # every field has a name
        from test_metrics import _exposition, _parse

        samples, _ = _parse(_exposition(dict(snapshot)))
        assert not [labels for name, labels in samples if name == "canplug_snapshot_value"]
        assert samples[("canplug_watchdog_held", ())] == 1
        assert samples[("canplug_ros2_held", ())] == 1
        assert samples[("canplug_ros2_command_messages_total", ())] >= 1


QUADRUPED_ROS2 = """
ros2:
  dynamic_joint_states_hz: 20
  gains:
    fl_hip: {kp: 40, kd: 1.5}
    fl_knee: {kp: 40, kd: 1.5}
    fr_hip: {kp: 40, kd: 1.5}
    fr_knee: {kp: 40, kd: 1.5}
    rl_hip: {kp: 40, kd: 1.5}
    rl_knee: {kp: 40, kd: 1.5}
    rr_hip: {kp: 40, kd: 1.5}
    rr_knee: {kp: 40, kd: 1.5}
"""
LEGS = {"front": ["fl_hip", "fl_knee", "fr_hip", "fr_knee"],
        "rear": ["rl_hip", "rl_knee", "rr_hip", "rr_knee"]}


@needs_dds
def test_one_process_per_bus_in_one_domain(tmp_path: Path, make_app: Callable[..., App]) -> None:
    """The quadruped's two buses as two engines (``--bus front``, ``--bus
    rear``) in one domain: two nodes, each publishing its own joints; one
    controller's command names all eight joints, and each engine takes its
    own, the other bus's quietly (not unknown)."""
    from canplug.ros2 import TopicBasedPeer

    config = copy_of(EXAMPLES / "quadruped.yaml", tmp_path, extra=QUADRUPED_ROS2)
    front, rear = make_app(config, bus="front"), make_app(config, bus="rear")
    assert front.bridge is not None and rear.bridge is not None
    assert (front.bridge.node, rear.bridge.node) == ("/canplug_front", "/canplug_rear")
    assert sorted(front.bridge.plan.commanded) == sorted(LEGS["front"])
    seen: set[str] = set()
    lock = threading.Lock()

    def on_state(message: Any, _wall_ns: int) -> None:
        with lock:
            seen.update(message.name)

    rig = Cycler(front, rear)
    peer = TopicBasedPeer(DOMAIN, environ=ENV, on_state=on_state)
    try:
        every = LEGS["front"] + LEGS["rear"]
        assert rig.until(lambda: seen >= set(every)), seen  # states from both engines
        assert rig.until(lambda: front.bridge is not None and rear.bridge is not None
                         and front.bridge.stats["command_publishers"] == 1
                         and rear.bridge.stats["command_publishers"] == 1)
        peer.command(every, [0.1 * (i + 1) for i in range(8)])
        for app, legs in ((front, LEGS["front"]), (rear, LEGS["rear"])):
            index = every.index(legs[-1])
            assert rig.until(lambda app=app, legs=legs, index=index:
                             app.system.get_command(f"{legs[-1]}/position")
                             == pytest.approx(0.1 * (index + 1)))
    finally:
        peer.close()
    for app, other in ((front, "rear"), (rear, "front")):
        assert app.bridge is not None
        stats = app.bridge.stats
        assert stats["command_messages"] >= 1 and stats["unknown_joints"] == 0, stats
        assert stats["other_bus_joints"] >= 4, stats  # the other bus's legs: theirs
        assert not {d.joint for d in app.system.devices} & set(LEGS[other])
