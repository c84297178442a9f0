"""The demo controller drives what a joint has (position, else velocity, else
effort by a PD law on its measured state) and says what it cannot drive
(issue 21, item 3): a controller entry that does not apply to its joint, a
required command interface that nothing sets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from canplug import CanSystem, DeviceType, FakeClock, Registry, load_config_text
from canplug.demo_controller import DemoController
from canplug.sim import simulate_system

CONFIG = """\
bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}
loop: {{rate_hz: 500}}
devices:
  - {{name: arm, type: {type}, node_id: 3, joint: arm_pitch}}
controller:
  arm_pitch: {{kind: hold, offset: 0.4, kp: 5, kd: 0.3}}
simulate: true
"""


def _torque_without_states(registry: Registry) -> DeviceType:
    """rmdx_torque with no position or velocity state: nothing for a PD law."""
    spec = registry.device_types["rmdx_torque"].spec
    states = {k: v for k, v in spec.state_interfaces.items() if k not in ("position", "velocity")}
    return DeviceType(spec.model_copy(update={"name": "blind_torque", "state_interfaces": states}))


def test_a_torque_joint_follows_its_entry_by_a_pd_law(channel: str, clock: FakeClock,
                                                      registry: Registry) -> None:
    spec = load_config_text(CONFIG.format(channel=channel, type="rmdx_torque"))
    system = CanSystem(spec, registry.device_types, clock=clock)
    controller = DemoController(system, spec.controller)
    assert controller.advice() == []
    with simulate_system(system) as sim:
        system.configure()
        system.activate()
        try:
            for cycle in range(1000):  # 2 s
                clock.advance(0.002)
                sim.pump()
                system.read()
                controller(cycle * 0.002, 0.002)
                system.write()
            # the reply's angle is whole degrees: 0.4 rad is 22.9 deg
            assert system.get_state("arm_pitch/position") == pytest.approx(0.4, abs=0.02)
        finally:
            system.shutdown()


def test_what_does_not_apply_is_said(channel: str, registry: Registry) -> None:
    blind = _torque_without_states(registry)
    spec = load_config_text(CONFIG.format(channel=channel, type="blind_torque"))
    system = CanSystem(spec, {"blind_torque": blind})
    advice = DemoController(system, spec.controller).advice()
    assert len(advice) == 2, advice
    assert advice[0].startswith("controller.arm_pitch: the demo controller drives a joint's "
                                "position, velocity or effort")
    assert "has none it can use: this entry does not apply" in advice[0]
    assert advice[1].startswith("devices[0]: command interface 'arm_pitch/effort' has no default")
    assert "stays lost" in advice[1] and "command_defaults: {effort: ...}" in advice[1]


def test_a_default_silences_the_required_interface_word(channel: str, registry: Registry) -> None:
    blind = _torque_without_states(registry)
    text = CONFIG.format(channel=channel, type="blind_torque").replace(
        "joint: arm_pitch}", "joint: arm_pitch, command_defaults: {effort: 0}}")
    spec = load_config_text(text)
    advice = DemoController(CanSystem(spec, {"blind_torque": blind}), spec.controller).advice()
    assert len(advice) == 1 and advice[0].startswith("controller.arm_pitch")


def test_check_prints_the_words_as_warnings(tmp_path: Path) -> None:
    config = tmp_path / "c.yaml"
    # a position joint with no controller entry holds position 0: no word
    text = CONFIG.format(channel="never-opened", type="rmdx_position").replace(
        "controller:\n  arm_pitch: {kind: hold, offset: 0.4, kp: 5, kd: 0.3}\n", "")
    config.write_text(text, encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "check", str(config)],
                            capture_output=True, text=True, timeout=60, check=False, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # the position joint is driven (it holds 0): nothing to say
    orphan = text.replace("simulate: true", "controller:\n  arm_pitch: {kind: hold}\nsimulate: true")
    orphan = orphan.replace("type: rmdx_position, node_id: 3, joint: arm_pitch",
                            "type: canplug_power_board, node_id: 3, joint: arm_pitch")
    config.write_text(orphan, encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "check", str(config)],
                            capture_output=True, text=True, timeout=60, check=False, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and "controller.arm_pitch:" in warnings[0], result.stderr
    assert "this entry does not apply" in warnings[0]
