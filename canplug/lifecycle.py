"""The lifecycle states of a system and the result of ``read()`` /
``write()``, as ros2_control names them. A module of their own: the system,
its snapshot and the control loop all speak of them, and none of the others
needs the system to do so."""

from __future__ import annotations

from enum import Enum

__all__ = ["LifecycleState", "ReturnType"]


class ReturnType(str, Enum):
    """Result of ``read()`` / ``write()``, as ros2_control's ``return_type``."""

    OK = "ok"
    ERROR = "error"


class LifecycleState(str, Enum):
    """Lifecycle states, as ros2_control's hardware components."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
