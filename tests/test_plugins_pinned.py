"""What else is installed cannot change what canplug (or its test suite)
runs: ``CANPLUG_PLUGINS`` pins the plugins that load, by entry-point name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from canplug.plugins import PLUGINS_VARIABLE, load_plugins

from conftest import PINNED_PLUGINS


def _site(tmp_path: Path, name: str = "extra") -> Path:
    """A site directory holding one more installed plugin (an entry point of
    group ``canplug`` and its module, providing a device type)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / f"{name}_plugin.py").write_text(
        "from canplug import hookimpl\n"
        "from canplug_cubemars import mit_device_type\n"
        "@hookimpl\n"
        "def canplug_device_types():\n"
        "    t = mit_device_type('ak80_9')\n"
        f"    return [type(t)(t.spec.model_copy(update={{'name': '{name}_servo'}}))]\n",
        encoding="utf-8")
    info = site / f"{name}_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}-plugin\nVersion: 1.0\n",
                                   encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[canplug]\n{name} = {name}_plugin\n", encoding="utf-8")
    return site


def test_the_suite_runs_with_the_bundled_plugins_only() -> None:
    assert os.environ[PLUGINS_VARIABLE] == PINNED_PLUGINS
    assert sorted(p.plugin for p in load_plugins().plugins) == sorted(PINNED_PLUGINS.split(","))


def test_a_pin_keeps_an_installed_plugin_out_and_unset_lets_it_in(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(_site(tmp_path)))
    assert "extra_servo" not in load_plugins(strict=True).device_types
    monkeypatch.setenv(PLUGINS_VARIABLE, f"{PINNED_PLUGINS} extra")  # commas or spaces
    assert "extra_servo" in load_plugins(strict=True).device_types
    monkeypatch.delenv(PLUGINS_VARIABLE)
    registry = load_plugins(strict=True)
    assert "extra_servo" in registry.device_types and "cubemars_ak80_9" in registry.device_types
    monkeypatch.setenv(PLUGINS_VARIABLE, "")
    assert load_plugins(strict=True).plugins == []
    sys.modules.pop("extra_plugin", None)


def test_a_pinned_name_that_is_not_installed_is_a_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(PLUGINS_VARIABLE, "cubemars,nosuch")
    registry = load_plugins()
    assert [str(f) for f in registry.failures] == [
        "plugin 'nosuch' (not installed): named by CANPLUG_PLUGINS but no installed plugin has "
        "this entry-point name"]
    assert [p.plugin for p in registry.plugins] == ["cubemars"]


def test_the_command_follows_the_pin(tmp_path: Path) -> None:
    site = _site(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(site)}
    listed = subprocess.run([sys.executable, "-m", "canplug", "plugins", "--json"], env=env,
                            cwd=tmp_path, capture_output=True, text=True, timeout=60, check=True)
    assert "extra" not in {row["plugin"] for row in json.loads(listed.stdout)}
    env[PLUGINS_VARIABLE] = f"{PINNED_PLUGINS},extra"
    listed = subprocess.run([sys.executable, "-m", "canplug", "plugins", "--json"], env=env,
                            cwd=tmp_path, capture_output=True, text=True, timeout=60, check=True)
    assert "extra" in {row["plugin"] for row in json.loads(listed.stdout)}
