"""The device types the oracle suite draws from: every bundled one (from the
bundled plugins' own modules) and the tutorial's (from its files under
``docs/tutorial/canplug-acme``), with the simulator models they need.

Built from modules and files, not from the entry points, so the suite is the
same whatever plugins are installed (the tutorial's plugin or not, a user's
own plugins or not).
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable, Mapping
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import canplug_boards
import canplug_cubemars
import canplug_odrive

from canplug import DeviceType, load_device_types_file

REPO = Path(__file__).resolve().parents[2]
TUTORIAL_PLUGIN = REPO / "docs" / "tutorial" / "canplug-acme" / "canplug_acme"
_TUTORIAL_MODULE = "_oracle_tutorial_canplug_acme"

BUNDLED = ("cubemars_ak80_9", "cubemars_ak60_6", "cubemars_ak10_9", "cubemars_ak70_10",
           "odrive_position", "odrive_velocity", "odrive_torque", "canplug_imu",
           "canplug_power_board", "rmdx_position", "rmdx_velocity", "rmdx_torque",
           "damiao_dm_j4310", "damiao_dm_j4340", "damiao_dm_j8009", "cybergear")
YAML_PLUGINS = ("canplug_myactuator", "canplug_damiao", "canplug_cybergear")
"""The bundled plugins that are YAML files alone (read from their folders)."""
TUTORIAL = ("acme_servo", "acme_servo_geared")


def _tutorial_module() -> ModuleType:
    """The tutorial's plugin module, imported from its file under a private
    name (an installed ``canplug_acme``, if any, is not touched)."""
    module = sys.modules.get(_TUTORIAL_MODULE)
    if module is not None:
        return module
    spec = importlib.util.spec_from_file_location(
        _TUTORIAL_MODULE, TUTORIAL_PLUGIN / "__init__.py",
        submodule_search_locations=[str(TUTORIAL_PLUGIN)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[_TUTORIAL_MODULE] = module
    spec.loader.exec_module(module)
    return module


@cache
def device_types() -> Mapping[str, DeviceType]:
    """Every device type under test, by name."""
    found: list[DeviceType] = []
    for plugin in (canplug_cubemars, canplug_odrive, canplug_boards, _tutorial_module()):
        found.extend(plugin.canplug_device_types())
    for folder in YAML_PLUGINS:
        for path in sorted((REPO / "plugins" / folder).glob("*.yaml")):
            found.extend(load_device_types_file(path))
    types = {t.name: t for t in found}
    assert set(types) == set(BUNDLED) | set(TUTORIAL), sorted(types)
    return types


@cache
def sim_models() -> Mapping[str, Callable[..., Any]]:
    """The simulator models plugins add (ODrive's)."""
    return dict(canplug_odrive.canplug_sim_models())


@cache
def probe_types() -> Mapping[str, DeviceType]:
    """The device types under test plus the oracle's probe types (``tests/oracle/probe``)."""
    from oracle.probe import probe_rmd, probe_sensor

    return {**device_types(), "probe_rmd": probe_rmd(), "probe_sensor": probe_sensor(),
            "probe_rmd_scaled_code": _renamed(probe_rmd(scaled_code=True), "probe_rmd_scaled_code")}


@cache
def probe_sim_models() -> Mapping[str, Callable[..., Any]]:
    """The simulator models, the probe's too."""
    from oracle.probe import ProbeRmdSim, ProbeSensorSim

    return {**sim_models(), "probe_rmd": ProbeRmdSim, "probe_sensor": ProbeSensorSim}


def _renamed(device_type: DeviceType, name: str) -> DeviceType:
    return DeviceType(device_type.spec.model_copy(update={"name": name}))
