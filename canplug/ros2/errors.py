"""The ROS 2 bridge's errors, importable without Cyclone DDS."""

from __future__ import annotations

import importlib

from canplug import CanplugError

__all__ = ["Ros2Error", "MISSING_DDS", "require_dds"]

MISSING_DDS = ('ROS 2 needs Cyclone DDS, which is not installed: pip install "canplug[ros2]" '
               '(from a checkout: pip install ".[ros2]")')
"""What to say when the ``ros2`` extra is missing."""


class Ros2Error(CanplugError, RuntimeError):
    """DDS could not be opened or used as configured, or is not installed
    (one line saying why)."""


def require_dds() -> None:
    """:class:`Ros2Error` (:data:`MISSING_DDS`) unless Cyclone DDS's Python
    binding imports (the import loads its library; it opens nothing)."""
    try:
        importlib.import_module("cyclonedds")
    except ImportError:
        raise Ros2Error(MISSING_DDS) from None
