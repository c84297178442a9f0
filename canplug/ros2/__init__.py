"""canplug in a ROS 2 robot: the robot side of ros2_control's topic-based
hardware interface, over DDS (Cyclone DDS's Python binding, the ``ros2``
extra), with no ROS 2 install.

The names are imported when first used, so the configuration model
(:class:`Ros2Config`), the naming rules and the plan need no DDS; a name
that does, without the ``ros2`` extra installed, raises :class:`Ros2Error`
saying how to install it. See ``docs/ros2.md``.
"""

from __future__ import annotations

import importlib
import typing

if typing.TYPE_CHECKING:
    from canplug.ros2.bridge import BridgeStats, PublishMode, Ros2Bridge
    from canplug.ros2_spec import Ros2Config
    from canplug.ros2.errors import Ros2Error, require_dds
    from canplug.ros2.msgdefs import dds_type_name, type_hash
    from canplug.ros2.peer import TopicBasedPeer
    from canplug.ros2.plan import BridgePlan, build_plan

__all__ = ["BridgePlan", "BridgeStats", "PublishMode", "Ros2Bridge", "Ros2Config", "Ros2Error",
           "TopicBasedPeer", "build_plan", "dds_type_name", "require_dds", "type_hash"]

_WHERE: dict[str, str] = {
    "BridgePlan": "canplug.ros2.plan",
    "BridgeStats": "canplug.ros2.bridge",
    "PublishMode": "canplug.ros2.bridge",
    "Ros2Bridge": "canplug.ros2.bridge",
    "Ros2Config": "canplug.ros2_spec",
    "Ros2Error": "canplug.ros2.errors",
    "TopicBasedPeer": "canplug.ros2.peer",
    "build_plan": "canplug.ros2.plan",
    "dds_type_name": "canplug.ros2.msgdefs",
    "require_dds": "canplug.ros2.errors",
    "type_hash": "canplug.ros2.msgdefs",
}
"""Where each public name lives."""

_NEEDS_DDS = {"canplug.ros2.bridge", "canplug.ros2.peer"}


def __getattr__(name: str) -> typing.Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'canplug.ros2' has no attribute {name!r}")
    if module in _NEEDS_DDS:
        from canplug.ros2.errors import require_dds

        require_dds()
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
