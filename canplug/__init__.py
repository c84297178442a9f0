"""canplug: declarative CAN device plugins and a generic engine between an
event-driven CAN bus and a periodic control loop.

The public names are those of the one table below (the ``TYPE_CHECKING``
block: name, and the module it lives in); ``__all__`` is made from it, and
modules whose names are not there are internal and may change. A plugin
imports only from here and from :mod:`canplug.sim`.

The names are imported when first used (PEP 562), so ``import canplug`` is
quick: the ``canplug`` command installs its signal handlers before the
heavy imports, and a Ctrl-C during them ends it quietly. Type checkers read
the table as the explicit re-exports it is; at run time the same lines are
read (once, when a first public name is asked for) to know where each name
lives, so the table cannot disagree with itself.
"""

from __future__ import annotations

import ast as _ast
import functools as _functools
import importlib as _importlib
import typing
from pathlib import Path as _Path

__version__ = "0.1.0"

if typing.TYPE_CHECKING:  # the table of public names
    from canplug.app import App as App
    from canplug.app import build_app as build_app
    from canplug.bus import BusCounters as BusCounters
    from canplug.bus import CanBus as CanBus
    from canplug.bus import route_key as route_key
    from canplug.clock import Clock as Clock
    from canplug.clock import FakeClock as FakeClock
    from canplug.clock import MonotonicClock as MonotonicClock
    from canplug.codec import MessageCodec as MessageCodec
    from canplug.codec import compile_message as compile_message
    from canplug.config import load_config as load_config
    from canplug.config import load_config_text as load_config_text
    from canplug.config import load_device_type_file as load_device_type_file
    from canplug.config import load_device_types_file as load_device_types_file
    from canplug.config import validate_system as validate_system
    from canplug.config_model import DeviceSpec as DeviceSpec
    from canplug.config_model import SimSpec as SimSpec
    from canplug.config_model import SystemSpec as SystemSpec
    from canplug.config_model import TimingSpec as TimingSpec
    from canplug.loop import ControlLoop as ControlLoop
    from canplug.dbc import load_dbc as load_dbc
    from canplug.device import Device as Device
    from canplug.device_parts import Route as Route
    from canplug.device_type import DeviceType as DeviceType
    from canplug.device_type_spec import ActionSpec as ActionSpec
    from canplug.device_type_spec import AddressingSpec as AddressingSpec
    from canplug.device_type_spec import CommandInterfaceSpec as CommandInterfaceSpec
    from canplug.device_type_spec import CommandSpec as CommandSpec
    from canplug.device_type_spec import DeviceTypeSpec as DeviceTypeSpec
    from canplug.device_type_spec import FaultSpec as FaultSpec
    from canplug.device_type_spec import FeedbackSpec as FeedbackSpec
    from canplug.device_type_spec import PolicySpec as PolicySpec
    from canplug.device_type_spec import SignalRange as SignalRange
    from canplug.device_type_spec import SimStatusSpec as SimStatusSpec
    from canplug.device_type_spec import StateInterfaceSpec as StateInterfaceSpec
    from canplug.device_type_spec import TypeSimSpec as TypeSimSpec
    from canplug.errors import CanplugError as CanplugError
    from canplug.errors import ConfigError as ConfigError
    from canplug.errors import DbcError as DbcError
    from canplug.errors import DeviceTypeError as DeviceTypeError
    from canplug.errors import EncodeError as EncodeError
    from canplug.errors import FrameError as FrameError
    from canplug.errors import LifecycleError as LifecycleError
    from canplug.errors import PluginError as PluginError
    from canplug.errors import TransportError as TransportError
    from canplug.errors import TransportTimeout as TransportTimeout
    from canplug.executor import ExecuteResult as ExecuteResult
    from canplug.executor import FrameExecutor as FrameExecutor
    from canplug.executor import WritePlan as WritePlan
    from canplug.freshness import Health as Health
    from canplug.hookspecs import hookimpl as hookimpl
    from canplug.interface_handles import CommandHandle as CommandHandle
    from canplug.interface_handles import StateHandle as StateHandle
    from canplug.lifecycle import LifecycleState as LifecycleState
    from canplug.lifecycle import ReturnType as ReturnType
    from canplug.plugins import Registry as Registry
    from canplug.plugins import load_plugins as load_plugins
    from canplug.realtime import RealtimeSettings as RealtimeSettings
    from canplug.system import CanSystem as CanSystem


@_functools.cache
def _where() -> dict[str, str]:
    """Public name -> its module, read from the table above."""
    tree = _ast.parse(_Path(__file__).read_text(encoding="utf-8"))
    table = next(node for node in tree.body if isinstance(node, _ast.If)
                 and _ast.unparse(node.test) == "typing.TYPE_CHECKING")
    return {alias.name: node.module for node in table.body
            if isinstance(node, _ast.ImportFrom) and node.module
            for alias in node.names}


def __getattr__(name: str) -> typing.Any:
    if name == "__all__":
        return [*_where(), "__version__"]
    module = _where().get(name)
    if module is None:
        raise AttributeError(f"module 'canplug' has no attribute {name!r}")
    value = getattr(_importlib.import_module(module), name)
    globals()[name] = value  # once: the next look-up is a plain one
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_where()))
