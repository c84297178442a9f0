"""YAML-only plugins (issue 21): an entry point naming a package with no Python
module of its own (no ``__init__.py``) provides the device types of its
``*.yaml`` files, each read with located errors; one bad file costs that
file's device types alone; nothing of the package is imported."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest

from canplug import load_device_types_file, load_plugins
from canplug.errors import ConfigError, PluginError
from canplug.plugins import data_package

ROOT = Path(__file__).resolve().parent.parent
ACME = ROOT / "docs" / "tutorial" / "canplug-acme" / "canplug_acme"
BUNDLED_YAML = {"myactuator": ("canplug_myactuator", ["rmdx_position", "rmdx_velocity", "rmdx_torque"]),
                "damiao": ("canplug_damiao", ["damiao_dm_j4310", "damiao_dm_j4340", "damiao_dm_j8009"]),
                "cybergear": ("canplug_cybergear", ["cybergear"])}

SECOND = """\
- &base
  name: yaml_servo_a
  dbc: acme_servo.dbc
  addressing: {scheme: shift, shift: 5}
  feedback: {reply: {message: ACME_Feedback, kind: reply}}
  commands: {servo: {message: ACME_Command, reply: reply}}
  state_interfaces: {position: {signal: position}}
  command_interfaces: {position: {signal: position}}
- <<: *base
  name: yaml_servo_b
  signal_ranges: {ACME_Command.position: {minimum: -3, maximum: 3}}
"""


@pytest.fixture
def package(tmp_path: Path) -> Iterator[Path]:
    """A package ``yaml_only_<n>`` on sys.path with no __init__.py: the tutorial's
    servo type and a file of two more."""
    name = f"yaml_only_{tmp_path.name.replace('-', '_')}"
    folder = tmp_path / name
    folder.mkdir()
    (folder / "acme_servo.dbc").write_bytes((ACME / "acme_servo.dbc").read_bytes())
    (folder / "acme_servo.yaml").write_text((ACME / "acme_servo.yaml").read_text(encoding="utf-8"),
                                            encoding="utf-8")
    (folder / "more.yaml").write_text(SECOND, encoding="utf-8")
    sys.path.insert(0, str(tmp_path))
    try:
        yield folder
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop(name, None)


def _entry(folder: Path) -> EntryPoint:
    return EntryPoint(name="yamlonly", value=folder.name, group="canplug")


def test_a_package_without_python_is_a_plugin_of_its_yaml_files(package: Path) -> None:
    registry = load_plugins(discovered=[_entry(package)], strict=True)
    info, = registry.plugins
    assert info.plugin == "yamlonly"
    assert sorted(info.device_types) == ["acme_servo", "yaml_servo_a", "yaml_servo_b"]
    assert [Path(f).name for f in info.files] == ["acme_servo.yaml", "more.yaml"]
    assert package.name not in sys.modules  # found, never imported
    ranged = registry.device_types["yaml_servo_b"].spec
    assert ranged.signal_ranges["ACME_Command.position"].maximum == 3
    assert ranged.commands == registry.device_types["yaml_servo_a"].spec.commands  # the anchor's
    assert registry.device_types["yaml_servo_a"].spec.dbc == (package / "acme_servo.dbc").resolve()


def test_one_bad_file_costs_its_own_types_with_a_located_line(package: Path) -> None:
    (package / "more.yaml").write_text(SECOND.replace("signal: position}}\n- <<",
                                                      "signal: positoin}}\n- <<"), encoding="utf-8")
    registry = load_plugins(discovered=[_entry(package)])
    # loading compiles nothing: each type is checked against its DBC when first used
    assert registry.failures == []
    registry.check_pending()  # what `canplug plugins` does, and load_plugins(strict=True)
    # both types of the file merge the bad interface; the other file's type is kept
    assert registry.plugins[0].device_types == ("acme_servo",)
    assert [f.plugin for f in registry.failures] == ["yamlonly", "yamlonly"]
    failure = registry.failures[0]
    assert f"{package / 'more.yaml'}:8: [0].command_interfaces.position.signal:" in failure.error
    assert "positoin" in failure.error and "\n" not in failure.error
    with pytest.raises(PluginError, match="more.yaml:8"):
        load_plugins(discovered=[_entry(package)], strict=True)


def test_a_package_with_neither_yaml_nor_python_says_so(tmp_path: Path) -> None:
    folder = tmp_path / f"empty_{tmp_path.name.replace('-', '_')}"
    folder.mkdir()
    sys.path.insert(0, str(tmp_path))
    try:
        registry = load_plugins(discovered=[_entry(folder)])
    finally:
        sys.path.remove(str(tmp_path))
    failure, = registry.failures
    assert "neither __init__.py nor a device-type *.yaml file" in failure.error


def test_what_is_not_a_data_package() -> None:
    assert data_package("canplug_odrive") is None  # a package with code
    assert data_package("canplug_odrive.sim:SimOdrive") is None  # an object reference
    assert data_package("no_such_package_anywhere") is None
    assert data_package("json") is None  # a module


def test_the_bundled_yaml_plugins_have_no_python_and_load_from_their_entry_points() -> None:
    eps = {ep.name: ep for ep in entry_points(group="canplug")}
    registry = load_plugins(strict=True)
    for plugin, (package, types) in BUNDLED_YAML.items():
        assert eps[plugin].value == package
        folders = data_package(package)
        assert folders, package
        tree = ROOT / "plugins" / package
        assert list(tree.rglob("*.py")) == [], f"{package} has Python"
        info = next(p for p in registry.plugins if p.plugin == plugin)
        assert list(info.device_types) == types
        # the package's own files, where it is installed (the checkout's tree when editable)
        assert {Path(f).parent.resolve() for f in info.files} <= {d.resolve() for d in folders}
        assert sorted(Path(f).name for f in info.files) == sorted(p.name for p in tree.glob("*.yaml"))


def test_a_file_of_types_is_refused_where_one_is_expected(package: Path) -> None:
    from canplug import load_device_type_file

    with pytest.raises(ConfigError, match="expected one device type, found 2"):
        load_device_type_file(package / "more.yaml")
    assert [t.name for t in load_device_types_file(package / "more.yaml")] == ["yaml_servo_a",
                                                                               "yaml_servo_b"]


@pytest.mark.parametrize(("text", "says", "line"), [
    ("[]\n", "expected a device type (a mapping) or a list of them, found an empty list", 1),
    ("- 3\n", "expected a device type (a mapping), found int", 1),
    (SECOND.replace("name: yaml_servo_b", "name: yaml_servo_a"), "'yaml_servo_a' twice", 10),
])
def test_a_bad_list_of_types_is_one_located_line(package: Path, text: str, says: str,
                                                 line: int) -> None:
    path = package / "more.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_device_types_file(path)
    assert says in err.value.message and err.value.line == line and err.value.file == str(path)
