"""The hooks a canplug plugin may implement.

A plugin is a module (or object) registered under the ``canplug`` entry-point
group. Its hooks are called once, when plugins load, with keyword arguments;
none is ever called per frame.
"""

from __future__ import annotations

from typing import Any

import pluggy

from canplug.device_type import DeviceType

__all__ = ["PROJECT_NAME", "hookspec", "hookimpl", "canplug_device_types", "canplug_sim_models"]

PROJECT_NAME = "canplug"
hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def canplug_device_types() -> list[DeviceType]:  # type: ignore[empty-body]
    """Return the device types this plugin provides.

    Shall return a list (possibly empty) of :class:`canplug.DeviceType`
    instances, each with a name unique across all installed plugins. It is
    called once at load; a plugin that raises, or returns anything else, is
    reported by name and skipped, and the other plugins still load.
    """


@hookspec
def canplug_sim_models() -> dict[str, Any]:  # type: ignore[empty-body]
    """Return the simulator models this plugin provides, by name.

    Shall return a dict from a model name (what a device type's ``sim_model``
    says) to a factory, or to the factory's ``"module:attribute"`` name
    (imported only when a simulation first builds one: the way to keep
    ``canplug plugins`` and a run on hardware from loading simulators). A
    factory is called as ``factory(device, sim)`` with the run-time
    :class:`canplug.Device` and its configuration's ``sim:`` section
    (:class:`canplug.SimSpec`), returning an object with the
    interface of :class:`canplug.sim.SimDevice`. Names must be unique across
    plugins and canplug's own models (``actuator``, ``imu``, ``power_board``).
    Called once at load, like :func:`canplug_device_types`; a plugin may
    implement either hook or both.
    """
