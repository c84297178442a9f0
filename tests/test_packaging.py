"""The distribution holds every package of the source tree: a subpackage
missing from pyproject.toml's list installs nowhere, and only a
non-editable install (CI's) would tell. A YAML-only plugin (a package
without ``__init__.py``) counts as a package by its device-type files."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_of_the_tree_is_distributed() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    listed = set(config["packages"])
    dirs = config["package-dir"]
    assert set(dirs) == listed
    found = set()
    for top, where in dirs.items():
        if "." in top:
            continue
        base = ROOT / where
        for init in base.rglob("__init__.py"):
            relative = init.parent.relative_to(base)
            found.add(".".join((top, *relative.parts)))
    # a YAML-only plugin is a package without __init__.py: its device-type files make it one
    found.update(folder.name for folder in (ROOT / "plugins").iterdir()
                 if folder.is_dir() and any(folder.glob("*.yaml")))
    assert found - listed == set(), f"packages of the tree not in pyproject.toml: {sorted(found - listed)}"
    for name in listed:
        folder = ROOT / dirs[name]
        assert (folder / "__init__.py").is_file() or any(folder.glob("*.yaml")), name


def test_a_yaml_only_plugin_ships_its_files_and_its_entry_point() -> None:
    """Each bundled package without Python is registered by an entry point
    naming the package, and its DBCs and YAML files are package data."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    dirs = project["tool"]["setuptools"]["package-dir"]
    data = project["tool"]["setuptools"]["package-data"]
    entry_points = project["project"]["entry-points"]["canplug"]
    yaml_only = [name for name, where in dirs.items()
                 if not (ROOT / where / "__init__.py").exists()]
    assert sorted(yaml_only) == ["canplug_cybergear", "canplug_damiao", "canplug_myactuator"]
    for name in yaml_only:
        assert name in entry_points.values(), name
        assert {"*.dbc", "*.yaml"} <= set(data[name]), data[name]
