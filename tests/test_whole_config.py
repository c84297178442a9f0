"""Configurations valid field by field that can never work as a whole
(issue 20, items 1, 3, 4): refused with one located line, or warned where a
user may mean it. The refusals are also cases of the bad-input corpus
(233-246); the warnings are checked here, through ``canplug check`` and the
loader."""

from __future__ import annotations

from pathlib import Path

import pytest

from canplug import ConfigError, FakeClock, Registry
from canplug.app import build_app, check_config
from canplug.bus_open import check_bus_arguments, filters_pass
from canplug.cli import main


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "config.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _warnings(path: Path, registry: Registry, rate_hz: float | None = None) -> list[str]:
    return check_config(path, registry, rate_hz=rate_hz).warnings


MIT = "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"


# ---- item 1: timing ------------------------------------------------------------------------

def test_a_stale_timeout_below_the_gap_is_warned_with_the_figures(tmp_path: Path,
                                                                  registry: Registry) -> None:
    # 10 Hz: a reply every 100 ms against a 20 ms stale timeout; poll keeps it ok
    path = _config(tmp_path, "loop: {rate_hz: 10}\ndevices:\n" + MIT)
    [warning] = _warnings(path, registry)
    assert warning.startswith(f"{path}:3: devices[0].policy.stale_timeout_ms: device 'm1': stream "
                              "'reply' (reply) waits up to 100 ms between two frames (one command a "
                              "cycle), its stale timeout is 20 ms")
    assert "poll judges a frame right after the drain" in warning
    assert "at least 100 ms" in warning
    threaded = _config(tmp_path, "loop: {rate_hz: 10}\nrx: {mode: thread}\ndevices:\n" + MIT)
    assert "rx.mode thread stamps a frame when it arrives" in _warnings(threaded, registry)[0]


def test_the_warned_stream_still_reaches_ok_in_poll_mode(tmp_path: Path, channel: str,
                                                         registry: Registry) -> None:
    """What the warning says: poll keeps it ok (accepted: it can reach ok)."""
    path = _config(tmp_path, f"bus: {{interface: virtual, channel: {channel}}}\n"
                             "loop: {rate_hz: 10}\ndevices:\n" + MIT + "simulate: true\n")
    app = build_app(path, registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=10)
        assert app.snapshot()["devices"]["m1"]["health"] == "ok"
    finally:
        app.stop()


def test_devices_alike_make_one_warning(tmp_path: Path, registry: Registry) -> None:
    devices = "".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}\n" for i in range(1, 6))
    path = _config(tmp_path, "loop: {rate_hz: 10}\ndevices:\n" + devices)
    [warning] = _warnings(path, registry)
    assert "devices 'm1', 'm2', ... (5): stream 'reply'" in warning


def test_the_rate_given_on_the_command_line_is_the_one_judged(tmp_path: Path,
                                                              registry: Registry) -> None:
    # fine at 1 kHz (a reply every 10 ms, stale 20 ms); at --rate 10 every 10th cycle is 1 s
    path = _config(tmp_path, "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1, "
                             "command_rate_hz: 100}\n")
    assert _warnings(path, registry) == []
    with pytest.raises(ConfigError) as info:
        check_config(path, registry, rate_hz=10)
    assert "(10 Hz from --rate)" not in str(info.value)  # the stream's gap says it
    assert "waits up to 1,000 ms between two frames (one command every 10 cycles)" in str(info.value)
    assert "never ok" in str(info.value)


@pytest.mark.parametrize(("tx", "key", "says"), [
    ("{command_timeout_ms: 1.5}", "tx.command_timeout_ms", "less than two periods"),
    ("{inter_frame_delay_us: 200}", "tx.inter_frame_delay_us", "less than half a period (400 µs)"),
    ("{frame_timeout_ms: 5}", "tx.frame_timeout_ms", "longer than the 1 ms loop period"),
])
def test_tx_timing_a_user_may_mean_is_warned(tmp_path: Path, registry: Registry, tx: str, key: str,
                                             says: str) -> None:
    devices = "".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}\n" for i in range(1, 5))
    path = _config(tmp_path, f"tx: {tx}\ndevices:\n" + devices)
    [warning] = _warnings(path, registry)
    assert warning.startswith(f"{path}:1: {key}: ") and says in warning, warning


def test_a_receive_budget_past_the_period_is_warned(tmp_path: Path, registry: Registry) -> None:
    path = _config(tmp_path, "rx: {time_budget_us: 2000}\ndevices:\n" + MIT)
    [warning] = _warnings(path, registry)
    assert warning.startswith(f"{path}:1: rx.time_budget_us: one read() may drain for 2,000 µs")


def test_the_examples_raise_no_whole_config_warning(registry: Registry) -> None:
    from conftest import EXAMPLES

    for path in sorted(EXAMPLES.glob("*.yaml")):
        assert _warnings(path, registry) == [], path


# ---- item 3: bus options against the devices ------------------------------------------------

def test_filters_pass_as_python_can_matches() -> None:
    assert filters_pass(None, 0x123, False) and filters_pass([], 0x123, False)
    mask = [{"can_id": 0x100, "can_mask": 0x700}]
    assert filters_pass(mask, 0x1FF, False) and not filters_pass(mask, 0x200, False)
    extended = [{"can_id": 0, "can_mask": 0, "extended": True}]
    assert filters_pass(extended, 5, True) and not filters_pass(extended, 5, False)


def test_a_filter_that_drops_only_a_diagnostic_query_is_a_warning(tmp_path: Path,
                                                                  registry: Registry) -> None:
    # the ODrive's queries are diagnostics (not in its health); its broadcasts pass
    path = _config(tmp_path, "bus: {interface: virtual, channel: f, options: {can_filters: "
                             "[{can_id: 0x001, can_mask: 0x7FF}, {can_id: 0x009, can_mask: 0x7FF}]}}\n"
                             "devices:\n  - {name: axis0, type: odrive_position, node_id: 0}\n")
    warnings = _warnings(path, registry)
    assert warnings and all("(not counted in its health): its values never arrive" in w
                            for w in warnings), warnings


@pytest.mark.parametrize(("interface", "options", "key", "expected"), [
    ("virtual", {"rx_queue_size": "big"}, "options.rx_queue_size", "expected an integer"),
    ("virtual", {"rx_queue_size": True}, "options.rx_queue_size", "expected an integer"),
    ("virtual", {"preserve_timestamps": "yes"}, "options.preserve_timestamps", "true or false"),
    ("udp_multicast", {"hop_limit": 1.5}, "options.hop_limit", "expected an integer"),
    ("udp_multicast", {"sleep_after_open": "long"}, "options.sleep_after_open", "a number"),
    ("socketcand", {"host": 127, "port": 29536}, "options.host", "a string"),
    ("socketcan", {"local_loopback": "off"}, "options.local_loopback", "true or false"),
])
def test_every_known_option_is_type_checked_per_interface(interface: str, options: dict[str, object],
                                                          key: str, expected: str) -> None:
    problem = check_bus_arguments(interface, "x", 1_000_000, options)
    assert problem is not None and problem.key == key and expected in problem.message, problem


def test_options_of_the_right_type_pass() -> None:
    assert check_bus_arguments("virtual", "x", 1_000_000, {"rx_queue_size": 8,
                                                           "receive_own_messages": False}) is None
    assert check_bus_arguments("udp_multicast", "x", 1_000_000, {"hop_limit": 2,
                                                                 "sleep_after_open": 1}) is None


# ---- item 4: entries that do nothing ---------------------------------------------------------

@pytest.mark.parametrize(("text", "key", "says"), [
    ("controller:\n  m1: {kind: hold, amplitude: 1, frequency_hz: 2}\n", "controller.m1.amplitude",
     "amplitude, frequency_hz of a 'hold' trajectory have no effect"),
    ("rx: {mode: poll, switch_interval_us: 50}\n", "rx.switch_interval_us",
     "no effect with rx.mode poll"),
    ("rx: {mode: thread, coalesce: false}\n", "rx.coalesce", "no effect with rx.mode thread"),
    ("timing: {spin_us: 50, spin_max_us: 300}\n", "timing.spin_max_us", "spin_us (50) fixes both"),
    ("bus: {max_frames_per_cycle: 8}\n", "bus.max_frames_per_cycle", "never reached"),
])
def test_a_key_with_no_effect_is_warned(tmp_path: Path, registry: Registry, text: str, key: str,
                                        says: str) -> None:
    path = _config(tmp_path, text + "devices:\n" + MIT)
    warnings = _warnings(path, registry)
    assert any(f": {key}: " in w and says in w for w in warnings), warnings


@pytest.mark.parametrize(("device", "key", "says"), [
    ("{name: imu, type: canplug_imu, node_id: 1, policy: {max_missed: 5}}", "policy.max_missed",
     "no reply or query stream to miss"),
    ("{name: imu, type: canplug_imu, node_id: 1, policy: {stale_timeout_ms: 50}}",
     "policy.stale_timeout_ms", "a stale timeout of its own"),
    ("{name: imu, type: canplug_imu, node_id: 1, policy: {on_stale: zero}}", "policy.on_stale",
     "takes no commands"),
    ("{name: pwr, type: canplug_power_board, node_id: 1, policy: {recover_after: 5}}",
     "policy.recover_after", "only streams are queries"),
    ("{name: imu, type: canplug_imu, node_id: 1, joint: torso}", "joint", "no joint interface"),
])
def test_a_device_key_with_no_effect_is_warned(tmp_path: Path, registry: Registry, device: str,
                                               key: str, says: str) -> None:
    path = _config(tmp_path, f"devices:\n  - {device}\n")
    warnings = _warnings(path, registry)
    assert any(f"devices[0].{key}: " in w and says in w for w in warnings), warnings


def test_a_bus_without_devices_and_an_unused_device_type_file_are_warned(
        tmp_path: Path, registry: Registry) -> None:
    from conftest import EXAMPLES

    acme = EXAMPLES.parent / "docs" / "tutorial" / "canplug-acme" / "canplug_acme" / "acme_servo.yaml"
    path = _config(tmp_path, f"device_types: [{acme}]\n"
                             "buses:\n  - {name: a, interface: virtual, channel: a}\n"
                             "  - {name: b, interface: virtual, channel: b}\n"
                             "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1, bus: a}\n")
    warnings = _warnings(path, registry)
    assert any(": buses[1]: bus 'b' has no device" in w for w in warnings), warnings
    assert any(f"{path}:1: device_types[0]: device type 'acme_servo' of this file is used by no "
               "device" in w for w in warnings), warnings


def test_check_prints_each_warning_as_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _config(tmp_path, "loop: {rate_hz: 10}\nrx: {switch_interval_us: 50}\ndevices:\n" + MIT)
    assert main(["check", str(path)]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(err) == 2 and all(line.startswith(f"warning: {path}:") for line in err), err
    assert main(["check", str(path), "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert len(summary["warnings"]) == 2


# ---- item 9: the quickstart ----------------------------------------------------------------

def test_the_quickstart_prints_the_one_warning_the_readme_explains(
        capsys: pytest.CaptureFixture[str]) -> None:
    from conftest import EXAMPLES

    readme = (EXAMPLES.parent / "README.md").read_text(encoding="utf-8")
    explained = [line.strip() for line in readme.splitlines() if line.strip().startswith("warning: bus arm")]
    assert main(["check", str(EXAMPLES / "arm4.yaml")]) == 0
    printed = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert printed == explained, (printed, explained)
    # and at the rate the README gives as the way out, none
    assert main(["run", str(EXAMPLES / "arm4.yaml"), "--rate", "750", "--duration", "0", "--json"]) == 0
    assert not [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]


def test_a_controller_entry_for_a_device_without_commands_is_warned(tmp_path: Path,
                                                                    registry: Registry) -> None:
    """The issue's IMU: its entry was accepted in silence; it is one located warning."""
    path = _config(tmp_path, "devices:\n  - {name: imu, type: canplug_imu, node_id: 1}\n"
                             "controller:\n  imu: {kind: sine, amplitude: 0.5, kp: 3}\n")
    warnings = _warnings(path, registry)
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith(f"{path}:4: controller.imu: the demo controller drives")
    assert "this entry does not apply" in warnings[0]


def test_gains_a_joint_never_uses_are_warned(tmp_path: Path, registry: Registry) -> None:
    path = _config(tmp_path, "devices:\n  - {name: axis0, type: odrive_velocity, node_id: 0, joint: w}\n"
                             "controller:\n  w: {kind: sine, amplitude: 1, kp: 3}\n")
    warnings = _warnings(path, registry)
    assert any(": controller.w.kp: " in w and "drives its velocity: kp is never used" in w
               for w in warnings), warnings


def test_a_probe_runs_what_check_refuses(tmp_path: Path, registry: Registry) -> None:
    """canplug tune's steps go past the edge to see how they fail: a probe gets
    the refusal as a warning (tests/test_tune.py counts the missed frames)."""
    path = _config(tmp_path, "tx: {inter_frame_delay_us: 400}\ndevices:\n" + "".join(
        f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}\n" for i in range(1, 5)))
    with pytest.raises(ConfigError):
        check_config(path, registry)
    [warning] = check_config(path, registry, probe=True).warnings
    assert ": tx.inter_frame_delay_us: bus can0: 4 frames a cycle" in warning
