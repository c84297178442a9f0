"""A third-party plugin, as a separate distribution registering through entry
points, and pure-YAML device types: the tutorial's own files, run for real."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from canplug import FakeClock, Registry, load_plugins
from canplug.app import build_app
from canplug.config import load_device_type_file, load_system
from canplug.errors import ConfigError
from canplug.plugins import ENTRY_POINT_GROUP

from conftest import PINNED_PLUGINS, assert_healthy_run

TUTORIAL = Path(__file__).resolve().parent.parent / "docs" / "tutorial"
ACME = TUTORIAL / "canplug-acme"
ACME_YAML = TUTORIAL / "canplug-acme-yaml"


@pytest.fixture
def acme_site(tmp_path: Path) -> Path:
    """A site directory holding the canplug-acme distribution as an installer
    would leave it: the package and its dist-info with the entry point."""
    site = tmp_path / "site"
    shutil.copytree(ACME / "canplug_acme", site / "canplug_acme")
    info = site / "canplug_acme-1.0.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: canplug-acme\nVersion: 1.0.0\n",
                                   encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nacme = canplug_acme\n",
                                           encoding="utf-8")
    return site


def _canplug(args: list[str], site: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    # the suite's pin widened to the plugins of this site only (a canplug-acme installed
    # beside it, as the tutorial has one do, would provide acme_servo twice)
    names = [line.split("=")[0].strip() for info in site.glob("*.dist-info")
             for line in (info / "entry_points.txt").read_text(encoding="utf-8").splitlines()
             if "=" in line]
    env = {**os.environ, "PYTHONPATH": str(site),
           "CANPLUG_PLUGINS": ",".join([PINNED_PLUGINS, *names])}
    return subprocess.run([sys.executable, "-m", "canplug", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)


def test_canplug_plugins_lists_the_third_party_plugin(acme_site: Path, tmp_path: Path) -> None:
    result = _canplug(["plugins", "--json"], acme_site, tmp_path)
    assert result.returncode == 0, result.stderr
    rows = {row["plugin"]: row for row in json.loads(result.stdout)}
    assert rows["acme"] == {"plugin": "acme", "distribution": "canplug-acme 1.0.0",
                            "device_types": ["acme_servo", "acme_servo_geared"]}
    assert "cubemars" in rows  # the bundled plugins still load beside it


def test_a_config_using_the_third_party_type_runs(acme_site: Path, tmp_path: Path) -> None:
    config = tmp_path / "robot.yaml"
    config.write_text((TUTORIAL / "robot.yaml").read_text(encoding="utf-8")
                      .replace("tutorial-plugin", f"tp-{tmp_path.name}"), encoding="utf-8")
    result = _canplug(["run", str(config), "--duration", "1", "--json", "--status-interval", "0.1"],
                      acme_site, tmp_path)
    assert result.returncode == 0, result.stderr
    final = json.loads(result.stdout.splitlines()[-1])
    elbow = final["devices"]["elbow"]
    assert elbow["type"] == "acme_servo_geared"
    assert_healthy_run(result.stdout, "elbow")
    assert elbow["rx"] > 100


def test_without_the_distribution_the_type_is_unknown(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "canplug", "check", str(TUTORIAL / "robot.yaml")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "unknown device type 'acme_servo_geared'" in result.stderr


def test_geared_servo_converts_joint_and_motor_units(acme_site: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(acme_site))  # the dist-info is found by entry points
    monkeypatch.setenv("CANPLUG_PLUGINS", f"{PINNED_PLUGINS},acme")
    registry = load_plugins(strict=True)
    assert "acme_servo_geared" in registry.device_types
    config = tmp_path / "robot.yaml"
    config.write_text((TUTORIAL / "robot.yaml").read_text(encoding="utf-8")
                      .replace("tutorial-plugin", f"gear-{tmp_path.name}"), encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    assert app.sim is not None
    app.start()
    try:
        app.loop.run(cycles=1000)  # 2 s at 500 Hz
        app.system.read()  # take the reply to the last command, sent at the sim's present
        joint = app.system.get_state("elbow/position")
        motor = app.sim.devices[0].physics.position  # type: ignore[attr-defined]
        # 6:1 reversed: the motor turns six times as far, the other way
        assert motor == pytest.approx(-6.0 * joint, abs=0.002)  # one LSB of 1 mrad
        t = app.loop.last_cycle_s
        assert t is not None
        target, _ = app.controller.target(app.controller.trajectories["elbow"], t)
        assert abs(joint - target) < 0.05
        assert abs(joint) > 0.01  # it moved
    finally:
        app.stop()
    sys.modules.pop("canplug_acme", None)


@pytest.fixture
def acme_yaml_site(tmp_path: Path) -> Path:
    """The YAML-only canplug-acme-yaml distribution as an installer leaves it:
    a package directory with no __init__.py, and the entry point naming it."""
    site = tmp_path / "yaml-site"
    shutil.copytree(ACME_YAML / "canplug_acme_yaml", site / "canplug_acme_yaml")
    assert not list((site / "canplug_acme_yaml").glob("*.py"))
    info = site / "canplug_acme_yaml-1.0.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: canplug-acme-yaml\nVersion: 1.0.0\n", encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nacme_yaml = canplug_acme_yaml\n",
                                           encoding="utf-8")
    return site


def test_a_yaml_only_distribution_is_a_plugin(acme_yaml_site: Path, tmp_path: Path) -> None:
    """Step 5 of the tutorial: the same YAML and DBC, installed, no Python."""
    result = _canplug(["plugins", "--json"], acme_yaml_site, tmp_path)
    assert result.returncode == 0, result.stderr
    rows = {row["plugin"]: row for row in json.loads(result.stdout)}
    assert rows["acme_yaml"] == {"plugin": "acme_yaml", "distribution": "canplug-acme-yaml 1.0.0",
                                 "device_types": ["acme_servo"]}
    config = tmp_path / "robot.yaml"
    text = (TUTORIAL / "robot_yaml_only.yaml").read_text(encoding="utf-8")
    text = "\n".join(line for line in text.splitlines() if not line.startswith("device_types"))
    config.write_text(text.replace("tutorial-yaml", f"yp-{tmp_path.name}") + "\n", encoding="utf-8")
    result = _canplug(["run", str(config), "--duration", "1", "--json", "--status-interval", "0.1"],
                      acme_yaml_site, tmp_path)
    assert result.returncode == 0, result.stderr
    assert_healthy_run(result.stdout, "left")


def test_the_tutorials_two_copies_of_the_yaml_type_agree() -> None:
    for name in ("acme_servo.yaml", "acme_servo.dbc"):
        assert (ACME_YAML / "canplug_acme_yaml" / name).read_bytes() == \
            (ACME / "canplug_acme" / name).read_bytes(), name


def test_pure_yaml_device_type_runs(registry: Registry, tmp_path: Path) -> None:
    config = tmp_path / "robot.yaml"
    text = (TUTORIAL / "robot_yaml_only.yaml").read_text(encoding="utf-8")
    text = text.replace("canplug-acme/", f"{ACME}/").replace("tutorial-yaml", f"yaml-{tmp_path.name}")
    config.write_text(text, encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=500)
        snapshot = app.snapshot()
    finally:
        app.stop()
    assert {d["health"] for d in snapshot["devices"].values()} == {"ok"}
    assert {d["type"] for d in snapshot["devices"].values()} == {"acme_servo"}
    # shift addressing, k = 5: node 2's command (DBC id 12) is on 2 << 5 | 12 = 0x4C
    assert app.system.device("right").command_route.wire_id == 0x4C  # type: ignore[union-attr]


def test_yaml_device_type_errors_are_located(tmp_path: Path) -> None:
    (tmp_path / "bad.yaml").write_text("name: x\ndbc: a.dbc\npattern: command_respons\nmessages: {}\n",
                                       encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_device_type_file(tmp_path / "bad.yaml")
    # the schema before per-message roles: told where each key went
    assert str(info.value).startswith(f"{tmp_path / 'bad.yaml'}:3: pattern: device type 'x' uses "
                                      "the schema before per-message roles: 'pattern' -> ")
    assert "'messages' -> 'commands'" in str(info.value)


@pytest.mark.parametrize(("line", "old", "new", "key", "says"), [
    (7, "{message: ACME_Feedback, kind: reply}", "{message: ACME_Feedbak, kind: reply}",
     "feedback.reply.message", "found 'ACME_Feedbak'; did you mean 'ACME_Feedback' or"),
    (13, "effort:   {signal: torque}", "effort:   {signal: torqe}",
     "state_interfaces.effort.signal", "found 'torqe'; did you mean 'torque'?"),
    (22, 'enter_motor_mode: {message: ACME_Command, raw: "01", reply: reply}',
     'enter_motor_mode: {message: ACME_Cmd, raw: "01", reply: reply}',
     "actions.enter_motor_mode.message", "found 'ACME_Cmd'"),
])
def test_a_yaml_device_type_mistake_points_at_its_own_file_and_line(
        tmp_path: Path, line: int, old: str, new: str, key: str, says: str) -> None:
    """The mistake is in the device-type file: the error names that file, the
    line and the key there, and suggests the closest names of the DBC."""
    source = ACME / "canplug_acme" / "acme_servo.yaml"
    text = source.read_text(encoding="utf-8")
    assert old in text
    (tmp_path / "acme.yaml").write_text(
        text.replace(old, new).replace("dbc: acme_servo.dbc", f"dbc: {source.parent / 'acme_servo.dbc'}"),
        encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_device_type_file(tmp_path / "acme.yaml")
    assert str(info.value).startswith(f"{tmp_path / 'acme.yaml'}:{line}: {key}: ")
    assert says in str(info.value)


def test_yaml_device_type_value_errors_are_located(tmp_path: Path) -> None:
    (tmp_path / "bad.yaml").write_text("name: x\ndbc: a.dbc\nfeedback:\n  r: {message: M, kind: replyy}\n",
                                       encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_device_type_file(tmp_path / "bad.yaml")
    assert str(info.value).startswith(f"{tmp_path / 'bad.yaml'}:4: feedback.r.kind: expected ")
    assert "found 'replyy'" in str(info.value)


def test_yaml_device_type_may_not_shadow_a_plugin(registry: Registry, tmp_path: Path) -> None:
    text = (ACME / "canplug_acme" / "acme_servo.yaml").read_text(encoding="utf-8")
    (tmp_path / "t.yaml").write_text(text.replace("name: acme_servo", "name: cubemars_ak80_9")
                                     .replace("dbc: acme_servo.dbc", f"dbc: {ACME / 'canplug_acme' / 'acme_servo.dbc'}"),
                                     encoding="utf-8")
    (tmp_path / "c.yaml").write_text("device_types: [t.yaml]\ndevices:\n"
                                     "  - {name: m, type: cubemars_ak80_9, node_id: 1}\n",
                                     encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_system(tmp_path / "c.yaml", registry.device_types)
    assert f"{tmp_path / 'c.yaml'}:1: device_types[0]: device type 'cubemars_ak80_9'" in str(info.value)
    assert "already provided" in str(info.value)


def test_the_tutorial_check_names_its_bus_and_channel(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """The tutorial's bus was called can0 (the default name) beside channel
    tutorial-yaml: it names its bus, and check shows the channel beside it."""
    from canplug.cli import main

    config = tmp_path / "robot.yaml"
    config.write_text((TUTORIAL / "robot_yaml_only.yaml").read_text(encoding="utf-8")
                      .replace("canplug-acme/", f"{ACME}/"), encoding="utf-8")
    assert main(["check", str(config)]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert "on bus tutorial (virtual channel 'tutorial-yaml', 1000000 bit/s)" in head, head
