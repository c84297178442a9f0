"""The ``canplug`` command, run as a subprocess (exit status, stdout, the
one-line stderr error contract), and plugin loading in-process."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import pytest

import canplug
from canplug import DeviceType, PluginError, Registry, load_plugins
from canplug.plugins import PluginFailure
from canplug_cubemars import mit_device_type

from conftest import EXAMPLES, assert_healthy_run

ARM4 = EXAMPLES / "arm4.yaml"
ARM4_DEVICES = ["shoulder_yaw", "shoulder_pitch", "elbow", "wrist"]


def canplug_cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run ``python -m canplug ARGS`` in ``cwd``."""
    return subprocess.run(
        [sys.executable, "-m", "canplug", *map(str, args)],
        cwd=cwd, capture_output=True, text=True, timeout=60, check=False,
    )


def error_line(result: subprocess.CompletedProcess[str]) -> str:
    """The single ``error:`` line a bad-input run shall print, checked."""
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2, (result.returncode, result.stderr)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, result.stderr
    other = [line for line in result.stderr.splitlines()
             if line and not line.startswith(("error: ", "warning: "))]
    assert not other, result.stderr
    return errors[0]


def arm4_copy(tmp_path: Path, channel: str) -> Path:
    """examples/arm4.yaml on a channel of its own."""
    text = ARM4.read_text(encoding="utf-8")
    assert "channel: canplug-arm4" in text
    path = tmp_path / "arm4.yaml"
    path.write_text(text.replace("channel: canplug-arm4", f"channel: {channel}-{tmp_path.name}"),
                    encoding="utf-8")
    return path


# ---- check -------------------------------------------------------------------


def test_check_example(tmp_path: Path) -> None:
    result = canplug_cli("check", ARM4, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert "error:" not in result.stderr
    assert result.stdout.startswith(f"{ARM4}: valid: 4 device(s) on bus arm")


def test_check_json(tmp_path: Path) -> None:
    result = canplug_cli("check", ARM4, "--json", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["valid"] is True
    assert summary["file"] == str(ARM4)
    assert summary["simulate"] is True
    assert summary["bus"]["interface"] == "virtual"
    assert [d["name"] for d in summary["devices"]] == ARM4_DEVICES
    assert [d["node_id"] for d in summary["devices"]] == [1, 2, 3, 4]


BAD_CONFIGS = {
    "unknown_type": (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
        "  - {name: m2, type: acme_servo, node_id: 2}\n",
        "bad.yaml:3: devices[1].type: unknown device type 'acme_servo'; expected one of [",
    ),
    "yaml_syntax": (
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9: x\n",
        "bad.yaml:3: YAML syntax error: mapping values are not allowed here",
    ),
    "duplicate_node_id": (
        "devices:\n"
        "  - {name: a, type: cubemars_ak80_9, node_id: 2, joint: j1}\n"
        "  - {name: b, type: cubemars_ak80_9, node_id: 2, joint: j2}\n",
        "bad.yaml:3: devices[1].node_id: wire id 0x2 collision: device 'a'",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_check_bad_config(tmp_path: Path, case: str) -> None:
    text, expected = BAD_CONFIGS[case]
    (tmp_path / "bad.yaml").write_text(text, encoding="utf-8")
    result = canplug_cli("check", "bad.yaml", cwd=tmp_path)
    line = error_line(result)
    assert line.startswith(f"error: {expected}"), line
    assert result.stdout == ""


def test_check_missing_file(tmp_path: Path) -> None:
    result = canplug_cli("check", "missing.yaml", cwd=tmp_path)
    line = error_line(result)
    assert line == "error: missing.yaml: expected a configuration file, found nothing at this path"


def test_check_json_of_bad_config(tmp_path: Path) -> None:
    text, expected = BAD_CONFIGS["unknown_type"]
    (tmp_path / "bad.yaml").write_text(text, encoding="utf-8")
    result = canplug_cli("check", "bad.yaml", "--json", cwd=tmp_path)
    line = error_line(result)
    report = json.loads(result.stdout)
    assert report["valid"] is False
    assert report["error"].startswith(expected)
    assert line == f"error: {report['error']}"


# ---- run -----------------------------------------------------------------------


def test_run_bad_config(tmp_path: Path) -> None:
    text, expected = BAD_CONFIGS["unknown_type"]
    (tmp_path / "bad.yaml").write_text(text, encoding="utf-8")
    result = canplug_cli("run", "bad.yaml", "--duration", "0.2", cwd=tmp_path)
    line = error_line(result)
    assert line.startswith(f"error: {expected}"), line
    assert result.stdout == ""


def test_run_with_zero_rate_is_bad_input(tmp_path: Path, channel: str) -> None:
    # --rate 0 is bad input like loop.rate_hz: 0: one error line, status 2
    config = arm4_copy(tmp_path, channel)
    result = canplug_cli("run", config.name, "--rate", "0", "--duration", "0.2", "--json",
                         cwd=tmp_path)
    line = error_line(result)
    assert "rate" in line and "0" in line, line


def test_run_json(tmp_path: Path, channel: str) -> None:
    config = arm4_copy(tmp_path, channel)
    result = canplug_cli("run", config.name, "--duration", "1", "--json", "--status-interval", "0.1",
                         cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert "error:" not in result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) >= 2  # at least one status refresh and the final line
    snapshots: list[dict[str, Any]] = [json.loads(line) for line in lines]
    final = snapshots[-1]
    assert {"loop", "devices", "joints", "buses"} <= set(final)
    assert final["loop"]["cycles"] > 0
    assert final["loop"]["target_hz"] == 1000
    assert list(final["devices"]) == ARM4_DEVICES
    for name, device in final["devices"].items():
        assert_healthy_run(result.stdout, name)
        assert device["rx"] > 0, (name, device)
        assert device["tx"] > 0, (name, device)
    assert set(final["joints"]) == {"j1", "j2", "j3", "j4"}
    for joint, state in final["joints"].items():
        assert isinstance(state["position"], float), (joint, state)
    bus = final["buses"]["arm"]
    assert bus["healthy"] is True
    assert bus["rx"] > 0 and bus["tx"] > 0
    # the snapshots are a sequence in time
    cycles = [s["loop"]["cycles"] for s in snapshots]
    assert cycles == sorted(cycles)


def test_run_table(tmp_path: Path, channel: str) -> None:
    config = arm4_copy(tmp_path, channel)
    result = canplug_cli("run", config.name, "--duration", "0.5", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert "error:" not in result.stderr
    assert "canplug" in result.stdout
    assert " | bus arm " in result.stdout  # not a terminal: the plain lines
    assert "loop " in result.stdout


def test_run_json_into_a_closed_pipe(tmp_path: Path, channel: str) -> None:
    # `canplug run --json | head -1`: the reader goes away; the command shall
    # stop quietly, not print a BrokenPipeError traceback.
    config = arm4_copy(tmp_path, channel)
    proc = subprocess.Popen(
        [sys.executable, "-m", "canplug", "run", config.name, "--duration", "0.5", "--json",
         "--status-interval", "0.01"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        first = proc.stdout.readline()
        assert json.loads(first)["devices"]
        proc.stdout.close()
        stderr = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    assert "Traceback" not in stderr, stderr
    assert "BrokenPipeError" not in stderr, stderr


# ---- plugins -----------------------------------------------------------------


def test_plugins_json(tmp_path: Path) -> None:
    result = canplug_cli("plugins", "--json", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)
    assert isinstance(rows, list)
    cubemars = [row for row in rows if row["plugin"] == "cubemars"]
    assert len(cubemars) == 1
    row = cubemars[0]
    assert row["distribution"] == f"canplug {canplug.__version__}"
    assert "cubemars_ak80_9" in row["device_types"]
    assert set(row["device_types"]) == {"cubemars_ak80_9", "cubemars_ak60_6",
                                        "cubemars_ak10_9", "cubemars_ak70_10"}


# ---- plugin loading, in-process ------------------------------------------------


def plugin_module(name: str, returns: object = None, *, raises: Exception | None = None) -> types.ModuleType:
    """A module-shaped plugin whose hook returns ``returns`` or raises ``raises``."""
    module = types.ModuleType(name)

    @canplug.hookimpl
    def canplug_device_types() -> object:
        if raises is not None:
            raise raises
        return returns

    module.canplug_device_types = canplug_device_types  # type: ignore[attr-defined]
    return module


def good_type(name: str = "good_actuator") -> DeviceType:
    """A valid device type: the AK80-9's spec under another name."""
    spec = mit_device_type("ak80_9").spec
    return DeviceType(spec.model_copy(update={"name": name}))


def only_failure(registry: Registry) -> PluginFailure:
    assert len(registry.failures) == 1, registry.failures
    return registry.failures[0]


def test_plugin_that_raises_is_reported_and_others_load() -> None:
    good = plugin_module("good_plugin", [good_type()])
    bad = plugin_module("bad_plugin", raises=RuntimeError("firmware table missing"))
    registry = load_plugins(discovered=[], extra=[("bad", bad), ("good", good)])
    failure = only_failure(registry)
    assert failure.plugin == "bad"
    assert failure.error == "canplug_device_types raised RuntimeError: firmware table missing"
    assert str(failure).startswith("plugin 'bad' (")
    assert list(registry.device_types) == ["good_actuator"]
    assert [p.plugin for p in registry.plugins] == ["good"]
    assert registry.plugins[0].device_types == ("good_actuator",)


def test_plugin_class_instance_with_hookimpl_method() -> None:
    class Plugin:
        @canplug.hookimpl
        def canplug_device_types(self) -> list[DeviceType]:
            return [good_type("class_actuator")]

    registry = load_plugins(discovered=[], extra=[("klass", Plugin())])
    assert registry.failures == []
    assert list(registry.device_types) == ["class_actuator"]


@pytest.mark.parametrize(
    ("returns", "expected"),
    [
        (None, "expected a list of DeviceType, got NoneType"),
        ({"good_actuator": "x"}, "expected a list of DeviceType, got dict"),
        ("cubemars", "expected a list of DeviceType, got str"),
        (["cubemars_ak80_9"], "expected DeviceType items, got str ('cubemars_ak80_9')"),
        ([42], "expected DeviceType items, got int (42)"),
    ],
)
def test_plugin_returning_the_wrong_thing(returns: object, expected: str) -> None:
    bad = plugin_module("wrong_plugin", returns)
    good = plugin_module("good_plugin", [good_type()])
    registry = load_plugins(discovered=[], extra=[("wrong", bad), ("good", good)])
    failure = only_failure(registry)
    assert failure.plugin == "wrong"
    assert failure.error == f"canplug_device_types: {expected}"
    assert "good_actuator" in registry.device_types


def test_plugin_returning_a_spec_instead_of_a_device_type() -> None:
    spec = mit_device_type("ak80_9").spec
    registry = load_plugins(discovered=[], extra=[("specs", plugin_module("specs", [spec]))])
    failure = only_failure(registry)
    assert failure.error.startswith("canplug_device_types: expected DeviceType items, got DeviceTypeSpec")
    assert registry.device_types == {}


def test_entry_point_of_a_missing_module() -> None:
    ghost = EntryPoint(name="ghost", value="canplug_no_such_module_xyz", group="canplug")
    real = EntryPoint(name="cubemars", value="canplug_cubemars", group="canplug")
    registry = load_plugins(discovered=[ghost, real])
    failure = only_failure(registry)
    assert failure.plugin == "ghost"
    assert failure.error.startswith("import of 'canplug_no_such_module_xyz' failed: ModuleNotFoundError")
    assert "canplug_no_such_module_xyz" in str(failure)
    assert "cubemars_ak80_9" in registry.device_types


def test_plugin_without_hooks() -> None:
    registry = load_plugins(discovered=[], extra=[("empty", types.ModuleType("empty"))])
    failure = only_failure(registry)
    assert failure.error == ("implements no canplug hook (expected canplug_device_types or "
                             "canplug_sim_models; a YAML-only plugin is a package without "
                             "__init__.py, its *.yaml files its device types)")


def test_plugin_with_a_hook_signature_the_spec_does_not_have() -> None:
    module = types.ModuleType("odd")

    @canplug.hookimpl
    def canplug_device_types(bus: object) -> list[DeviceType]:
        return []

    module.canplug_device_types = canplug_device_types  # type: ignore[attr-defined]
    registry = load_plugins(discovered=[], extra=[("odd", module)])
    failure = only_failure(registry)
    assert failure.error.startswith("not a valid plugin: ")
    assert "bus" in failure.error


def test_two_plugins_with_one_device_type_name() -> None:
    first = plugin_module("first", [good_type("twin")])
    second = plugin_module("second", [good_type("twin")])
    registry = load_plugins(discovered=[], extra=[("first", first), ("second", second)])
    failure = only_failure(registry)
    assert failure.plugin == "second"
    assert failure.error == "device type 'twin' is already provided by plugin 'first'"
    assert [p.plugin for p in registry.plugins] == ["first"]


def test_strict_raises_plugin_error() -> None:
    bad = plugin_module("bad_plugin", raises=ValueError("boom"))
    with pytest.raises(PluginError) as info:
        load_plugins(strict=True, discovered=[], extra=[("bad", bad)])
    message = str(info.value)
    assert message.startswith("plugin 'bad' (")
    assert message.endswith("canplug_device_types raised ValueError: boom")


def test_strict_with_good_plugins_loads() -> None:
    registry = load_plugins(strict=True, discovered=[],
                            extra=[("good", plugin_module("good", [good_type()]))])
    assert list(registry.device_types) == ["good_actuator"]
    assert registry.failures == []


def test_run_on_hardware_that_is_not_there_is_a_clear_runtime_error(tmp_path: Path) -> None:
    # socketcan stays a real code path, selected by config; where the kernel has no
    # AF_CAN (or no can0), opening fails and canplug says so, exit status 1
    config = tmp_path / "hw.yaml"
    config.write_text("bus: {interface: socketcan, channel: can0}\n"
                      "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n",
                      encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "run", str(config), "--duration", "0.1"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    if result.returncode == 0:
        pytest.skip("this machine has a working can0")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1
    assert errors[0].startswith("error: cannot open CAN bus interface='socketcan' channel='can0': ")


# ---- command-line values, one-line output, help ----------------------------------


def run_main(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """``canplug.cli.main(argv)`` in-process: (status, stdout, stderr)."""
    from canplug.cli import main

    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_error_line(status: int, err: str) -> str:
    assert status == 2, (status, err)
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


BAD_VALUES = [
    ("--duration", "nan"), ("--duration", "inf"), ("--duration", "-inf"), ("--duration", "-1"),
    ("--duration", "soon"),
    ("--status-interval", "nan"), ("--status-interval", "0"), ("--status-interval", "inf"),
    ("--status-interval", "-0.5"),
    ("--rate", "1e-300"), ("--rate", "nan"), ("--rate", "inf"), ("--rate", "0"), ("--rate", "-100"),
    ("--rate", "1e6"), ("--rate", "0.0001"),
]


@pytest.mark.parametrize(("option", "value"), BAD_VALUES)
def test_out_of_range_run_options_are_one_error_line(capsys: pytest.CaptureFixture[str],
                                                     option: str, value: str) -> None:
    status, out, err = run_main(capsys, "run", str(ARM4), f"{option}={value}")  # = for -inf
    line = assert_one_error_line(status, err)
    assert line.startswith(f"error: canplug run: argument {option}: expected "), line
    assert " found " in line, line  # what was found, as the option's check or the schema words it
    assert out == ""


def test_a_bad_run_option_from_the_command_line(tmp_path: Path) -> None:
    # the same through a real process: the exit status and nothing but one line
    result = canplug_cli("run", ARM4, "--rate", "1e-300", cwd=tmp_path)
    line = error_line(result)
    assert line == ("error: canplug run: argument --rate: expected at least 0.01 Hz (one per 100 s), "
                    "found 1e-300 (see canplug run --help)")
    assert result.stderr == line + "\n"


@pytest.mark.parametrize("argv", [("run",), ("frobnicate", "x.yaml"), ("check",),
                                  ("--log-level", "loud", "plugins"), ("check", "x.yaml", "--nope")])
def test_usage_errors_are_one_line(capsys: pytest.CaptureFixture[str], argv: tuple[str, ...]) -> None:
    status, out, err = run_main(capsys, *argv)
    assert_one_error_line(status, err)
    assert out == ""


@pytest.mark.parametrize("config", ["rate", "option"])
def test_a_long_period_does_not_outlast_the_duration(tmp_path: Path, channel: str, config: str) -> None:
    # one cycle every 100 s: --duration 0.5 must still end the run (it waited the whole period)
    path = arm4_copy(tmp_path, channel)
    extra: tuple[str, ...] = ()
    if config == "rate":
        path.write_text(path.read_text(encoding="utf-8").replace("rate_hz: 1000", "rate_hz: 0.01"),
                        encoding="utf-8")
    else:
        extra = ("--rate", "0.01")
    result = canplug_cli("run", path.name, "--duration", "0.5", "--json", *extra, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    final = json.loads(result.stdout.splitlines()[-1])
    assert final["loop"]["cycles"] == 1
    assert final["loop"]["target_hz"] == 0.01


@pytest.mark.parametrize("argv", [(), ("run",), ("check",), ("plugins",)])
def test_help_is_plain_text(capsys: pytest.CaptureFixture[str], argv: tuple[str, ...]) -> None:
    status, out, err = run_main(capsys, *argv, "--help")
    assert status == 0, err
    assert "``" not in out and ":func:" not in out and ":meth:" not in out, out
    assert "usage: canplug" in out
    assert "--log-level" in out
    if not argv:
        assert "130 for SIGINT" in out and "143" in out and "129" in out, out
    if argv == ("run",):
        assert "SIGTERM" in out and "--duration" in out, out


def test_escape_writes_every_non_printable_character_as_an_escape() -> None:
    from canplug.cli.output import escape as _escape

    assert _escape("plain µs °C 'x'") == "plain µs °C 'x'"
    assert _escape("a\x1b[31mred\x1b[0m\vb\fc\nd\re\tf\x00g\u2028h\x7f") == (
        "a\\x1b[31mred\\x1b[0m\\x0bb\\x0cc\\nd\\re\\tf\\x00g\\u2028h\\x7f")


def test_an_error_quoting_control_characters_stays_one_inert_line(tmp_path: Path) -> None:
    # the path is quoted in the error: an ANSI escape, \v and \f in it must not reach the terminal
    name = "evil\x1b[2J\x1b[31m\vname\f.yaml"
    result = canplug_cli("check", name, cwd=tmp_path)
    line = error_line(result)
    assert "\x1b" not in result.stderr and "\v" not in result.stderr and "\f" not in result.stderr
    assert line == ("error: evil\\x1b[2J\\x1b[31m\\x0bname\\x0c.yaml: expected a configuration file, "
                    "found nothing at this path")


def test_library_log_records_are_one_escaped_line_each(capsys: pytest.CaptureFixture[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import logging

    import canplug.app

    real = canplug.app.load_system

    def chatty(*args: Any, **kwargs: Any) -> Any:
        logging.getLogger("can.interfaces.acme").warning("driver %s\nmissing\x1b[31m", "x")
        logging.getLogger("cantools.database").error("Overwriting message 'A' with 'B'")
        logging.getLogger("can").info("an info record")
        try:
            raise OSError("no device")
        except OSError:
            logging.getLogger("can.bus").exception("open failed")
        return real(*args, **kwargs)

    monkeypatch.setattr(canplug.app, "load_system", chatty)
    status, out, err = run_main(capsys, "check", str(ARM4))
    assert status == 0, err
    lines = err.splitlines()
    assert "warning: can.interfaces.acme: driver x\\nmissing\\x1b[31m" in lines
    assert "warning: cantools.database: Overwriting message 'A' with 'B'" in lines
    assert "warning: can.bus: open failed: OSError: no device" in lines
    assert not any("info record" in line for line in lines)
    assert all(line.startswith("warning: ") for line in lines), err
    # --log-level info, before or after the command, shows the info record too
    for argv in (("--log-level", "info", "check", str(ARM4)), ("check", str(ARM4), "--log-level", "info")):
        status, out, err = run_main(capsys, *argv)
        assert status == 0, err
        assert "info: can: an info record" in err.splitlines(), err


def test_python_warnings_are_one_line(capsys: pytest.CaptureFixture[str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import warnings

    import canplug.app

    real = canplug.app.load_system

    def warns(*args: Any, **kwargs: Any) -> Any:
        warnings.warn("old\nAPI", DeprecationWarning, stacklevel=1)
        return real(*args, **kwargs)

    monkeypatch.setattr(canplug.app, "load_system", warns)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        status, out, err = run_main(capsys, "check", str(ARM4))
    assert status == 0, err
    [line] = [line for line in err.splitlines() if "DeprecationWarning" in line]
    assert line.startswith("warning: DeprecationWarning: old\\nAPI ("), line
    assert all(line.startswith("warning: ") for line in err.splitlines()), err


def test_main_restores_signal_handlers_and_logging(capsys: pytest.CaptureFixture[str]) -> None:
    import logging
    import signal
    import warnings

    root = logging.getLogger()
    before = ({s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)},
              list(root.handlers), root.level, warnings.showwarning)
    status, _, err = run_main(capsys, "--log-level", "debug", "check", str(ARM4))
    assert status == 0, err
    after = ({s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)},
             list(root.handlers), root.level, warnings.showwarning)
    assert after == before


@pytest.mark.parametrize("interface", ["cantact", "neousys", "slcan"])
def test_a_driver_that_cannot_open_prints_only_one_line_lines(tmp_path: Path, interface: str) -> None:
    # python-can logs its own line for these (a missing module or driver), some
    # at interpreter exit: each comes out as a `warning:` line, nothing raw
    config = tmp_path / "hw.yaml"
    config.write_text(f"bus: {{interface: {interface}, channel: '0'}}\n"
                      "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n",
                      encoding="utf-8")
    result = canplug_cli("run", config.name, "--duration", "0.1", cwd=tmp_path)
    if result.returncode == 0:
        pytest.skip(f"this machine has a working {interface} adapter")
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert [line for line in lines if line.startswith("error: ")] != [], result.stderr
    assert all(line.startswith(("error: ", "warning: ")) for line in lines), result.stderr
    assert len([line for line in lines if line.startswith("error: ")]) == 1, result.stderr


def test_rich_table_shows_names_and_driver_text_literally(tmp_path: Path, channel: str,
                                                          registry: Registry) -> None:
    # a driver's error text with rich markup or escapes in it must not be read as markup
    import io

    from rich.console import Console

    from canplug.app import build_app
    from canplug.cli.run import _render

    app = build_app(arm4_copy(tmp_path, channel), registry)
    try:
        app.start()
        snapshot = app.snapshot()
    finally:
        app.stop()
    bus = snapshot["buses"]["arm"]
    bus["healthy"] = False
    bus["last_error"] = "[/red] closing \x1b[31m [bold]x"
    out = io.StringIO()
    Console(file=out, width=200, color_system=None).print(_render(snapshot))
    text = out.getvalue()
    assert "unhealthy: [/red] closing \\x1b[31m [bold]x" in text, text
    assert "\x1b" not in text


def test_a_signal_swallowed_by_plugin_loading_still_ends_the_command(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    # a plugin's import (or a loader isolating it) that catches everything takes the
    # interrupt for a broken plugin: the command must end anyway, with no report of it
    import signal

    import canplug.cli

    def swallowing_loader(*, strict: bool) -> Registry:
        registry = Registry()
        try:
            signal.raise_signal(signal.SIGTERM)
        except BaseException as exc:  # what an isolating loader does
            registry.failures.append(PluginFailure("rogue", "rogue 1.0", f"{type(exc).__name__}"))
        return registry

    monkeypatch.setattr(canplug.cli, "load_plugins", swallowing_loader)
    status, out, err = run_main(capsys, "check", str(ARM4))
    assert status == 143
    assert out == "" and err == ""


def test_what_a_plugin_printed_while_loading_is_a_warning_line(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    import canplug.cli

    real = canplug.cli.load_plugins

    def loader(*, strict: bool) -> Registry:
        registry = real(strict=strict)
        registry.warnings.append("plugin 'rogue' printed: hello\x1b[31m")
        return registry

    monkeypatch.setattr(canplug.cli, "load_plugins", loader)
    status, out, err = run_main(capsys, "plugins", "--json")
    assert status == 0, err
    json.loads(out)  # stdout stays JSON
    assert "warning: plugin 'rogue' printed: hello\\x1b[31m" in err.splitlines(), err
