"""Configuration errors: every fault in a YAML config (or in what a device
type says about its DBC) becomes one error naming the file, the line, the key
path, what was expected and what was found."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from canplug import (
    CanSystem,
    ConfigError,
    DbcError,
    DeviceType,
    StateInterfaceSpec,
    Registry,
    SystemSpec,
    load_config,
    load_config_text,
    validate_system,
)
from canplug.config_model import DeviceSpec
from canplug_cubemars import mit_device_type

from conftest import arm_yaml

_MIT_DBC = mit_device_type("ak80_9").spec.dbc

FILE = "robot.yaml"
CUBEMARS_TYPES = ["cubemars_ak10_9", "cubemars_ak60_6", "cubemars_ak70_10", "cubemars_ak80_9"]


def config_error(text: str) -> ConfigError:
    """The error ``load_config_text`` raises for ``text`` (named ``FILE``)."""
    with pytest.raises(ConfigError) as info:
        load_config_text(text, file=FILE)
    return info.value


def system_error(text: str, device_types: dict[str, DeviceType]) -> ConfigError:
    """The error ``validate_system`` raises for ``text``, which must load."""
    spec = load_config_text(text, file=FILE)
    with pytest.raises(ConfigError) as info:
        validate_system(spec, device_types, file=FILE, text=text)
    return info.value


def listed(message: str) -> list[str]:
    """The Python list literal after 'expected one of' in ``message``."""
    match = re.search(r"expected one of (\[[^\]]*\])", message)
    assert match is not None, message
    value = ast.literal_eval(match.group(1))
    assert isinstance(value, list)
    return value


def assert_located(err: ConfigError, *, line: int | None, key_path: str | None) -> None:
    """``err`` names ``FILE``, ``line`` and ``key_path``, in its attributes and its text."""
    assert err.file == FILE
    assert err.line == line, str(err)
    assert err.key_path == key_path, str(err)
    prefix = FILE if line is None else f"{FILE}:{line}"
    if key_path:
        prefix += f": {key_path}"
    assert str(err).startswith(prefix + ": "), str(err)


# ---- YAML and file level ----------------------------------------------------


def test_valid_config_loads(channel: str) -> None:
    spec = load_config_text(arm_yaml(channel), file=FILE)
    assert isinstance(spec, SystemSpec)
    assert [d.name for d in spec.devices] == ["m1", "m2", "m3", "m4"]
    assert spec.bus.channel == channel


def test_yaml_syntax_error_names_the_line() -> None:
    text = (
        "bus: {interface: virtual}\n"
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9: oops\n"
        "    node_id: 1\n"
    )
    err = config_error(text)
    assert_located(err, line=4, key_path=None)
    assert "YAML syntax error" in err.message
    assert "mapping values are not allowed here" in err.message


def test_yaml_syntax_error_at_end_of_file_points_at_the_unclosed_bracket() -> None:
    # The '{' on line 4, the last line, is never closed; PyYAML notices at the
    # end of the stream, line 5, past the last line. The error must point to a
    # line that exists: the one with the unclosed '{', which the user must fix.
    text = (
        "bus: {interface: virtual}\n"
        "devices:\n"
        "  - {name: m0, type: cubemars_ak80_9, node_id: 1}\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 2\n"
    )
    err = config_error(text)
    assert "expected ',' or '}'" in err.message
    assert err.line is not None and err.line <= text.count("\n"), str(err)
    assert err.line == 4 or "line 4" in err.message, str(err)


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_empty_file(text: str) -> None:
    err = config_error(text)
    assert err.file == FILE
    assert err.key_path is None
    assert "expected a mapping with at least 'devices'" in err.message
    assert "found an empty file" in err.message


def test_empty_file_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_bytes(b"")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.file == str(path)
    assert str(info.value).startswith(f"{path}: ")
    assert "empty file" in str(info.value)


def test_top_level_list_instead_of_mapping() -> None:
    err = config_error("- name: m1\n  type: cubemars_ak80_9\n  node_id: 1\n")
    assert_located(err, line=1, key_path=None)
    assert err.message == "expected a mapping at the top level, found list"


def test_top_level_scalar_instead_of_mapping() -> None:
    err = config_error("just a string\n")
    assert_located(err, line=1, key_path=None)
    assert err.message == "expected a mapping at the top level, found str"


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert err.file == str(path)
    assert str(err).startswith(f"{path}: ")
    assert "expected a configuration file, found nothing" in err.message


def test_non_utf8_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes(b"devices:\n  - name: m1\n    joint: caf\xe9\n    type: cubemars_ak80_9\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert err.file == str(path)
    assert err.line == 3
    assert str(err).startswith(f"{path}:3: ")
    assert err.message == "expected UTF-8 text, found byte 0xe9"


def test_load_config_reads_a_file(tmp_path: Path, channel: str) -> None:
    path = tmp_path / "ok.yaml"
    path.write_text(arm_yaml(channel, count=2), encoding="utf-8")
    spec = load_config(path)
    assert [d.node_id for d in spec.devices] == [1, 2]


def test_error_in_file_names_the_file_path(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: -1}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}:2: devices[0].node_id: ")


# ---- keys and values ---------------------------------------------------------


def test_unknown_top_level_key() -> None:
    text = (
        "bus: {interface: virtual}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
        "devicse: []\n"
    )
    err = config_error(text)
    assert_located(err, line=4, key_path="devicse")
    assert err.message.startswith("unknown key 'devicse'; expected one of [")
    assert listed(err.message) == sorted(SystemSpec.model_fields)


def test_unknown_nested_key_beside_the_right_one() -> None:
    text = (
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 1\n"
        "    nodeid: 1\n"
    )
    err = config_error(text)
    assert_located(err, line=5, key_path="devices[0].nodeid")
    assert err.message.startswith("unknown key 'nodeid'; expected one of [")
    assert listed(err.message) == sorted(DeviceSpec.model_fields)


def test_misspelt_required_key_is_reported_as_unknown_key() -> None:
    # The usual typo: 'nodeid' for 'node_id'. Pydantic reports both "node_id
    # missing" and "nodeid not permitted"; the useful one names the typo, on
    # the typo's line, with the keys that are allowed.
    text = (
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9\n"
        "    nodeid: 1\n"
    )
    err = config_error(text)
    assert_located(err, line=4, key_path="devices[0].nodeid")
    assert err.message.startswith("unknown key 'nodeid'; expected one of ["), str(err)
    assert "node_id" in listed(err.message)


def test_unknown_key_deeper_down() -> None:
    text = (
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 1\n"
        "    sim:\n"
        "      inertia: 0.02\n"
        "      intertia: 0.02\n"
    )
    err = config_error(text)
    assert_located(err, line=7, key_path="devices[0].sim.intertia")
    assert "unknown key 'intertia'" in err.message
    assert "inertia" in listed(err.message)


def test_wrong_type() -> None:
    text = (
        "devices:\n"
        "  - name: m1\n"
        "    type: cubemars_ak80_9\n"
        '    node_id: "abc"\n'
    )
    err = config_error(text)
    assert_located(err, line=4, key_path="devices[0].node_id")
    assert "expected a valid integer" in err.message
    assert "found 'abc'" in err.message


def test_negative_rate() -> None:
    text = (
        "loop:\n"
        "  rate_hz: -100\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
    )
    err = config_error(text)
    assert_located(err, line=2, key_path="loop.rate_hz")
    assert err.message == "expected greater than 0, found -100"


def test_missing_required_key_in_second_device() -> None:
    text = (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
        "  - name: m2\n"
        "    node_id: 2\n"
    )
    err = config_error(text)
    # the key is absent, so the line is that of the device that lacks it
    assert_located(err, line=3, key_path="devices[1].type")
    assert err.message == "missing required key 'type'"


def test_missing_devices() -> None:
    err = config_error("bus: {interface: virtual}\n")
    assert err.key_path == "devices"
    assert err.message == "missing required key 'devices'"


def test_empty_device_list_says_what_was_expected() -> None:
    err = config_error("devices: []\n")
    assert_located(err, line=1, key_path="devices")
    assert "expected" in err.message and "found" in err.message, str(err)


def test_invalid_device_name() -> None:
    err = config_error("devices:\n  - {name: 'left arm', type: cubemars_ak80_9, node_id: 1}\n")
    assert_located(err, line=2, key_path="devices[0].name")
    assert "expected an identifier" in err.message
    assert "found 'left arm'" in err.message


def test_duplicate_device_name() -> None:
    text = (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 2, joint: j2}\n"
    )
    err = config_error(text)
    assert_located(err, line=3, key_path="devices[1].name")
    assert err.message == "duplicate device name 'm1': also devices[0]"


def test_two_devices_on_one_joint() -> None:
    text = (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: elbow}\n"
        "  - name: m2\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 2\n"
        "    joint: elbow\n"
    )
    err = config_error(text)
    assert_located(err, line=6, key_path="devices[1].joint")
    assert "joint 'elbow' is driven by both 'm1' and 'm2'" in err.message


def test_controller_joint_that_no_device_drives() -> None:
    text = (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
        "controller:\n"
        "  j1: {kind: hold}\n"
        "  j9: {kind: sine, amplitude: 1}\n"
    )
    err = config_error(text)
    assert_located(err, line=5, key_path="controller.j9")
    assert err.message == "expected a joint of a device (['j1']), found 'j9'"


def test_unknown_python_can_interface() -> None:
    text = (
        "bus:\n"
        "  channel: can0\n"
        "  interface: nosuchcan\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
    )
    err = config_error(text)
    assert_located(err, line=3, key_path="bus.interface")
    assert err.message.startswith("expected a python-can interface (")
    assert "virtual" in err.message and "socketcan" in err.message
    assert err.message.endswith("found 'nosuchcan'")


def test_simulate_needs_the_virtual_interface() -> None:
    text = (
        "bus:\n"
        "  interface: socketcan\n"
        "  channel: can0\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
        "simulate: true\n"
    )
    err = config_error(text)
    assert_located(err, line=2, key_path="bus.interface")
    assert "expected interface 'virtual', found 'socketcan'" in err.message


def test_several_errors_report_the_first_and_count_the_rest() -> None:
    text = (
        "loop: {rate_hz: 0}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: -3}\n"
    )
    err = config_error(text)
    assert_located(err, line=1, key_path="loop.rate_hz")
    assert err.message.endswith("(and 1 more error)")


# ---- checks that need the device types ---------------------------------------


def test_validate_system_accepts_a_valid_config(channel: str, registry: Registry) -> None:
    text = arm_yaml(channel)
    system = validate_system(load_config_text(text, file=FILE), registry.device_types,
                             file=FILE, text=text)
    assert isinstance(system, CanSystem)
    assert [d.node_id for d in system.devices] == [1, 2, 3, 4]


def test_unknown_device_type(registry: Registry) -> None:
    text = (
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
        "  - name: m2\n"
        "    type: cubemars_ak99_9\n"
        "    node_id: 2\n"
    )
    err = system_error(text, registry.device_types)
    assert_located(err, line=4, key_path="devices[1].type")
    assert err.message.startswith("unknown device type 'cubemars_ak99_9'; expected one of [")
    assert listed(err.message) == sorted(registry.device_types)
    assert set(CUBEMARS_TYPES) <= set(listed(err.message))


def test_unknown_device_type_without_file_is_not_located(registry: Registry) -> None:
    spec = load_config_text("devices:\n  - {name: m1, type: nosuch, node_id: 1}\n")
    with pytest.raises(ConfigError) as info:
        validate_system(spec, registry.device_types)
    assert info.value.file is None
    assert str(info.value).startswith("devices[0].type: unknown device type 'nosuch'")


def test_duplicate_node_id(registry: Registry) -> None:
    text = (
        "devices:\n"
        "  - {name: left, type: cubemars_ak80_9, node_id: 2, joint: j1}\n"
        "  - name: right\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 2\n"
        "    joint: j2\n"
    )
    err = system_error(text, registry.device_types)
    assert_located(err, line=5, key_path="devices[1].node_id")
    assert "collision" in err.message
    assert "'left'" in err.message and "'right'" in err.message
    assert "0x2" in err.message


def test_distinct_node_ids_do_not_collide(registry: Registry, channel: str) -> None:
    # payload-routed replies share one wire id by design: no false collision
    text = arm_yaml(channel, count=3)
    system = validate_system(load_config_text(text), registry.device_types)
    routes = {d.feedback_route.wire_id for d in system.devices if d.feedback_route is not None}
    assert routes == {0}


# ---- DBC faults of a device type --------------------------------------------

DEVICE_TEXT = (
    "devices:\n"
    "  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
    "  - name: m2\n"
    "    type: test_mit\n"
    "    node_id: 2\n"
)


def mit_like(
    dbc: Path,
    *,
    command: str = "MIT_Command",
    feedback: str = "MIT_Reply",
    position_signal: str = "position",
) -> DeviceType:
    """A device type shaped like the cubemars plugin's, with parts replaceable."""
    base = mit_device_type("ak80_9").spec
    commands = {"mit": base.commands["mit"].model_copy(update={"message": command})}
    feedback_ = {"reply": base.feedback["reply"].model_copy(update={"message": feedback})}
    actions = {n: a.model_copy(update={"message": command}) for n, a in base.actions.items()}
    addressing = {command: base.message_addressing["MIT_Command"],
                  feedback: base.message_addressing["MIT_Reply"]}
    state = {**base.state_interfaces, "position": StateInterfaceSpec(signal=position_signal)}
    spec = base.model_copy(update={"name": "test_mit", "dbc": dbc, "commands": commands,
                                   "feedback": feedback_, "actions": actions,
                                   "message_addressing": addressing,
                                   "state_interfaces": state, "signal_ranges": {}})
    return DeviceType(spec)


def types_with(registry: Registry, device_type: DeviceType) -> dict[str, DeviceType]:
    return {"cubemars_ak80_9": registry.device_types["cubemars_ak80_9"], device_type.name: device_type}


def test_mit_like_type_is_valid(registry: Registry) -> None:
    # the baseline of the DBC tests below: unchanged, it validates
    device_type = mit_like(_MIT_DBC)
    system = validate_system(load_config_text(DEVICE_TEXT, file=FILE),
                             types_with(registry, device_type), file=FILE, text=DEVICE_TEXT)
    assert system.device("m2").device_type is device_type


def test_missing_dbc_file(tmp_path: Path, registry: Registry) -> None:
    dbc = tmp_path / "no_such_device.dbc"
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc)))
    assert isinstance(err, DbcError)
    assert str(dbc) in str(err)
    assert "DBC file not found" in err.message
    assert "devices[1]" in str(err)


def test_missing_dbc_file_error_also_names_the_config_location(tmp_path: Path,
                                                              registry: Registry) -> None:
    # The error carries the key path devices[1], a key of the config, so it
    # must name the config file too (and that device's line): today it is
    # rendered as "<dbc path>: devices[1]: ...", a key path of a file it is not in.
    dbc = tmp_path / "no_such_device.dbc"
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc)))
    assert re.search(rf"{re.escape(FILE)}:[345]\b", str(err)), str(err)  # lines of devices[1]
    assert str(dbc) in str(err)


def test_invalid_dbc_file_names_its_line(tmp_path: Path, registry: Registry) -> None:
    dbc = tmp_path / "broken.dbc"
    dbc.write_text('VERSION "x"\n\nBO_ not a message\n', encoding="utf-8")
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc)))
    assert isinstance(err, DbcError)
    assert f"{dbc.resolve()}:3: " in str(err), str(err)
    assert "invalid DBC" in str(err)


def test_message_absent_from_dbc(registry: Registry) -> None:
    dbc = _MIT_DBC
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc, feedback="MIT_Feedback")))
    assert isinstance(err, DbcError)
    assert str(dbc) in str(err)
    assert "feedback.reply.message: expected a message of the DBC, found 'MIT_Feedback'" in err.message
    assert err.message.endswith("known: MIT_Command, MIT_Reply")


def test_signal_absent_from_dbc(registry: Registry) -> None:
    dbc = _MIT_DBC
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc, position_signal="angle")))
    assert_located(err, line=4, key_path="devices[1].type")  # the device type is at fault
    assert "device type 'test_mit': state_interfaces.position.signal: " in err.message
    assert "expected a signal of MIT_Reply" in err.message and "found 'angle'" in err.message
    assert str(dbc) in err.message
    assert "position" in err.message.split("known:", 1)[1]


def test_misspelt_names_get_the_closest_suggested(registry: Registry) -> None:
    dbc = _MIT_DBC
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc, feedback="MIT_Replay")))
    assert "found 'MIT_Replay'; did you mean 'MIT_Reply'? (2 known)" in err.message
    err = system_error(DEVICE_TEXT, types_with(registry, mit_like(dbc, position_signal="positon")))
    assert "found 'positon'; did you mean 'position'? (6 known)" in err.message
