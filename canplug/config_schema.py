"""Old name of :mod:`canplug.config_model` (the pydantic models of a
configuration file), kept so that a plugin written against it still imports:
import from ``canplug`` (``canplug.DeviceSpec``, ``canplug.SystemSpec``, ...)
or :mod:`canplug.config_model` instead."""

from canplug.config_model import *  # noqa: F403
from canplug.config_model import __all__ as __all__
