"""Bus budget arithmetic against hand-computed frame lengths, and the verdicts
of DESIGN.md's examples."""

from __future__ import annotations

import pytest

from canplug import CanSystem, ConfigError, Registry, load_config_text
from canplug.budget import analyse, frame_bits
from canplug.config import check_budget

from conftest import arm_yaml


@pytest.mark.parametrize(
    ("data_bytes", "extended", "nominal", "worst"),
    [
        # standard: 34 + 8n + 13, plus floor((34 + 8n - 1) / 4) stuff bits
        (8, False, 111, 111 + 24),
        (0, False, 47, 47 + 8),
        (6, False, 95, 95 + 20),
        # extended: 54 + 8n + 13, plus floor((54 + 8n - 1) / 4)
        (8, True, 131, 131 + 29),
        (0, True, 67, 67 + 13),
    ],
)
def test_frame_bits(data_bytes: int, extended: bool, nominal: int, worst: int) -> None:
    assert frame_bits(data_bytes, extended=extended) == nominal
    assert frame_bits(data_bytes, extended=extended, worst_case=True) == worst


def test_frame_bits_rejects_fd_lengths() -> None:
    with pytest.raises(ValueError, match="0..8 data bytes, got 12"):
        frame_bits(12)


def _system(registry: Registry, channel: str, count: int, rate_hz: float = 1000) -> CanSystem:
    return CanSystem(load_config_text(arm_yaml(channel, count, rate_hz=rate_hz)), registry.device_types)


def test_eight_actuators_at_1khz_are_refused(registry: Registry, channel: str) -> None:
    system = _system(registry, channel, 8)
    (budget,) = analyse(system)
    assert budget.frames_per_s == 16_000
    assert budget.bits_per_s_nominal == 16_000 * 111
    assert round(budget.load_percent_nominal) == 178
    assert round(budget.load_percent_worst) == 216
    assert budget.error is not None
    with pytest.raises(ConfigError) as info:
        check_budget(system, file="robot.yaml", text=arm_yaml(channel, 8))
    message = str(info.value)
    assert message.startswith("robot.yaml:1: bus.bitrate: ")
    assert "16,000 frames/s" in message and "178 %" in message and "216 %" in message
    # 1e6 / (16 frames x 111 bits) = 563 Hz fits; two buses would carry it
    assert "at most 563 Hz" in message
    assert "2 buses" in message


def test_four_actuators_at_1khz_warn(registry: Registry, channel: str) -> None:
    (budget,) = check_budget(_system(registry, channel, 4))
    assert budget.error is None
    assert round(budget.load_percent_nominal, 1) == 88.8
    assert budget.load_percent_worst == pytest.approx(108.0)
    assert any("worst-case bit stuffing" in w for w in budget.warnings)
    assert any("1,080 µs on the wire, in a 1,000 µs period" in w for w in budget.warnings)
    assert len(budget.warnings) == 1  # the cycle's wire time is the same fact: said once


def test_light_load_has_no_warning(registry: Registry, channel: str) -> None:
    (budget,) = check_budget(_system(registry, channel, 1, rate_hz=500))
    assert budget.error is None and budget.warnings == []
    assert budget.load_percent_nominal == pytest.approx(11.1)


def test_warning_threshold_is_configurable(registry: Registry, channel: str) -> None:
    text = arm_yaml(channel, 3, rate_hz=1000).replace("bitrate: 1000000", "bitrate: 1000000, warn_load_percent: 60")
    system = CanSystem(load_config_text(text), registry.device_types)
    (budget,) = check_budget(system)
    assert round(budget.load_percent_nominal, 1) == 66.6
    assert any("above the 60 % warning threshold" in w for w in budget.warnings)


def test_an_over_budget_bus_of_several_is_located_at_its_own_bitrate(registry: Registry, channel: str) -> None:
    devices = "\n".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}, bus: "
                        f"{'front' if i == 1 else 'rear'}}}" for i in range(1, 10))
    text = ("buses:\n"
            f"  - {{name: front, interface: virtual, channel: {channel}-f}}\n"
            f"  - name: rear\n"
            f"    interface: virtual\n"
            f"    channel: {channel}-r\n"
            f"    bitrate: 1000000\n"
            f"devices:\n{devices}\n")
    system = CanSystem(load_config_text(text), registry.device_types)
    with pytest.raises(ConfigError) as info:
        check_budget(system, file="robot.yaml", text=text)
    assert str(info.value).startswith("robot.yaml:6: buses[1].bitrate: bus rear: 16,000 frames/s")
