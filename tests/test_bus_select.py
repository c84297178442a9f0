"""``--bus NAME``: one bus of a multi-bus configuration, so that a robot's
buses run as one process each (issue 19 item 6). The whole file is checked
as without it (errors where they are in the file); then that bus alone is
built: its devices, the demo controller's targets of their joints, its
budget; the other buses' joints are named (``other_joints``). No DDS here:
tests/test_ros2_cli.py runs the processes with ROS 2 on."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from canplug import ConfigError, FakeClock, Registry
from canplug.app import build_app
from canplug.cli import main
from canplug.config import load_config, load_system, select_bus

from conftest import EXAMPLES

QUADRUPED = EXAMPLES / "quadruped.yaml"
FRONT = ["fl_hip", "fl_knee", "fr_hip", "fr_knee", "imu"]
REAR = ["rl_hip", "rl_knee", "rr_hip", "rr_knee", "power"]


def quadruped_copy(tmp_path: Path, extra: str = "") -> Path:
    """examples/quadruped.yaml on channels of this test's own."""
    text = QUADRUPED.read_text(encoding="utf-8").replace("channel: canplug-quad-",
                                                          f"channel: {tmp_path.name}-")
    path = tmp_path / "quadruped.yaml"
    path.write_text(text + extra, encoding="utf-8")
    return path


def run_main(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_select_bus_keeps_that_bus_its_devices_and_their_targets() -> None:
    spec = load_config(QUADRUPED)
    rear = select_bus(spec, "rear")
    assert [b.name for b in rear.bus_specs] == ["rear"]
    assert [d.name for d in rear.devices] == REAR
    assert sorted(rear.controller) == ["rl_hip", "rl_knee", "rr_hip", "rr_knee"]
    assert rear.loop == spec.loop and rear.timing == spec.timing and rear.simulate
    single = load_config(EXAMPLES / "arm4.yaml")
    assert select_bus(single, "arm") == single  # a one-bus file: its own bus is all of it


def test_a_bus_the_file_does_not_have_or_with_no_device() -> None:
    spec = load_config(QUADRUPED)
    with pytest.raises(ConfigError) as info:
        select_bus(spec, "middle", file="q.yaml")
    assert str(info.value) == ("q.yaml: --bus: expected a bus of this configuration (front, "
                               "rear), found 'middle'")
    empty = spec.model_copy(update={"buses": [*spec.buses, spec.buses[0].model_copy(
        update={"name": "spare", "channel": "spare"})]})
    with pytest.raises(ConfigError, match=r"^--bus spare: no device of this configuration is "
                                          r"on bus 'spare'$"):
        select_bus(empty, "spare")


def test_load_system_builds_that_bus_alone(registry: Registry) -> None:
    loaded = load_system(QUADRUPED, registry.device_types, bus="front")
    assert [d.name for d in loaded.system.devices] == FRONT
    assert [b.name for b in loaded.system.spec.bus_specs] == ["front"]
    assert [b.bus for b in loaded.budgets] == ["front"]
    assert loaded.other_joints == ("rl_hip", "rl_knee", "rr_hip", "rr_knee", "power")
    whole = load_system(QUADRUPED, registry.device_types)
    assert whole.other_joints == () and len(whole.system.devices) == 10


def test_errors_are_found_in_the_whole_file_where_they_are(tmp_path: Path,
                                                           registry: Registry) -> None:
    """A mistake on the rear bus is an error with --bus front too, at its own line
    and key path (the file's index, not the selection's)."""
    text = QUADRUPED.read_text(encoding="utf-8").replace(
        "{name: rr_knee, type: cubemars_ak80_9,", "{name: rr_knee, type: cubemars_ak80_99,")
    path = tmp_path / "bad.yaml"
    path.write_text(text, encoding="utf-8")
    line = next(n for n, row in enumerate(text.splitlines(), 1) if "ak80_99" in row)
    with pytest.raises(ConfigError) as info:
        load_system(path, registry.device_types, bus="front")
    assert info.value.line == line and info.value.key_path == "devices[7].type"


def test_build_app_runs_one_bus(tmp_path: Path, registry: Registry) -> None:
    app = build_app(quadruped_copy(tmp_path), registry, clock=FakeClock(), bus="rear")
    try:
        assert [d.name for d in app.system.devices] == REAR
        assert app.controller is not None
        assert sorted(app.controller.trajectories) == ["rl_hip", "rl_knee", "rr_hip", "rr_knee"]
        assert app.other_joints == ("fl_hip", "fl_knee", "fr_hip", "fr_knee", "imu")
        app.start()
        app.loop.run(cycles=300)
        snapshot = app.snapshot()
        assert sorted(snapshot["devices"]) == sorted(REAR)
        assert list(snapshot["buses"]) == ["rear"]
        assert all(d["health"] == "ok" for d in snapshot["devices"].values()), snapshot["devices"]
    finally:
        app.stop()


def test_check_with_bus(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_main(capsys, "check", str(QUADRUPED), "--bus", "front", "--json")
    assert status == 0, err
    summary = json.loads(out)
    assert [d["name"] for d in summary["devices"]] == FRONT
    assert [b["name"] for b in summary["buses"]] == ["front"]
    assert [b["bus"] for b in summary["budget"]] == ["front"]
    assert summary["other_joints"] == ["rl_hip", "rl_knee", "rr_hip", "rr_knee", "power"]
    assert summary["ros2"] is None
    status, out, err = run_main(capsys, "check", str(QUADRUPED), "--bus", "rear")
    assert status == 0, err
    assert "5 device(s) on bus rear" in out and "bus budget front" not in out
    assert "--bus rear: the devices of bus rear alone; the joints of the other buses (fl_hip, " \
           "fl_knee, fr_hip, fr_knee, imu) are other processes'" in out


@pytest.mark.parametrize("command", ["check", "run"])  # sim: test_sim_with_bus
def test_an_unknown_bus_is_one_line(capsys: pytest.CaptureFixture[str], command: str) -> None:
    status, out, err = run_main(capsys, command, str(QUADRUPED), "--bus", "middle")
    assert status == 2
    assert err.strip() == (f"error: {QUADRUPED}: --bus: expected a bus of this configuration "
                           f"(front, rear), found 'middle'")


def test_run_with_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_main(capsys, "run", str(quadruped_copy(tmp_path)), "--bus", "front",
                                "--duration", "0.5", "--json")
    assert status == 0, err
    final = json.loads(out.strip().splitlines()[-1])
    assert sorted(final["devices"]) == sorted(FRONT) and list(final["buses"]) == ["front"]


def test_sim_with_bus(tmp_path: Path) -> None:
    """``canplug sim CONFIG --bus rear`` serves the rear bus's devices alone."""
    pytest.importorskip("msgpack", reason="udp_multicast needs the 'udp' extra (msgpack)")
    import can

    port = random.randint(20000, 40000)
    groups = ["ff11:7079:7468:6f6e:6465:6d6f:6d63:6173", "ff11:7079:7468:6f6e:6465:6d6f:6d63:6174"]
    try:
        can.Bus(interface="udp_multicast", channel=groups[0], port=port).shutdown()
    except (can.CanError, OSError) as exc:
        pytest.skip(f"no IPv6 multicast here: {exc}")
    text = QUADRUPED.read_text(encoding="utf-8").replace("simulate: true", "simulate: false")
    for name, group in zip(("front", "rear"), groups):
        text = text.replace(f"interface: virtual, channel: canplug-quad-{name},",
                            f"interface: udp_multicast, channel: '{group}', "
                            f"options: {{port: {port}}},")
    config = tmp_path / "quadruped_udp.yaml"
    config.write_text(text, encoding="utf-8")
    assert main(["sim", str(config), "--bus", "middle"]) == 2
    sim = subprocess.Popen([sys.executable, "-m", "canplug", "sim", str(config), "--bus", "rear",
                            "--json", "--duration", "60"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        ready = json.loads(sim.stdout.readline())
        assert ready["ready"] is True and ready["devices"] == len(REAR)
        assert list(ready["buses"]) == ["rear"]
    finally:
        sim.send_signal(signal.SIGTERM)
        _, err = sim.communicate(timeout=30)
    assert sim.returncode == 128 + signal.SIGTERM, err
