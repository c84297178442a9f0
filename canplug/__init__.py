"""canplug: declarative CAN device plugins and a generic engine between an
event-driven CAN bus and a periodic control loop.

The public names are listed in ``__all__``; modules whose names are not here
are internal and may change.

The names are imported when first used (PEP 562), so ``import canplug`` is
quick: the ``canplug`` command installs its signal handlers before the
heavy imports, and a Ctrl-C during them ends it quietly.
"""

from __future__ import annotations

import importlib
import typing

if typing.TYPE_CHECKING:
    from canplug.bus import BusCounters, CanBus
    from canplug.clock import Clock, FakeClock, MonotonicClock
    from canplug.config import load_config, load_config_text, validate_system
    from canplug.codec import MessageCodec, compile_message
    from canplug.dbc import load_dbc
    from canplug.device import Device, Health
    from canplug.errors import (
        CanplugError,
        ConfigError,
        DbcError,
        EncodeError,
        FrameError,
        LifecycleError,
        PluginError,
        TransportError,
        TransportTimeout,
    )
    from canplug.executor import ExecuteResult, FrameExecutor, WritePlan
    from canplug.hookspecs import hookimpl
    from canplug.loop import ControlLoop
    from canplug.plugins import Registry, load_plugins
    from canplug.device_type import (
        ActionSpec,
        AddressingSpec,
        CommandInterfaceSpec,
        CommandSpec,
        DeviceType,
        DeviceTypeSpec,
        FaultSpec,
        FeedbackSpec,
        PolicySpec,
        SignalRange,
        StateInterfaceSpec,
    )
    from canplug.realtime import RealtimeSettings
    from canplug.config_schema import DeviceSpec, SystemSpec, TimingSpec
    from canplug.system import CanSystem, CommandHandle, LifecycleState, ReturnType, StateHandle

__version__ = "0.1.0"

__all__ = [
    "ActionSpec",
    "AddressingSpec",
    "BusCounters",
    "CanBus",
    "CanSystem",
    "CanplugError",
    "Clock",
    "CommandHandle",
    "CommandInterfaceSpec",
    "CommandSpec",
    "ConfigError",
    "ControlLoop",
    "DbcError",
    "Device",
    "DeviceSpec",
    "DeviceType",
    "DeviceTypeSpec",
    "EncodeError",
    "ExecuteResult",
    "FakeClock",
    "FaultSpec",
    "FeedbackSpec",
    "FrameError",
    "FrameExecutor",
    "Health",
    "LifecycleError",
    "LifecycleState",
    "MessageCodec",
    "MonotonicClock",
    "PluginError",
    "PolicySpec",
    "Registry",
    "RealtimeSettings",
    "ReturnType",
    "SignalRange",
    "StateHandle",
    "StateInterfaceSpec",
    "SystemSpec",
    "TimingSpec",
    "TransportError",
    "TransportTimeout",
    "WritePlan",
    "__version__",
    "compile_message",
    "hookimpl",
    "load_config",
    "load_config_text",
    "load_dbc",
    "load_plugins",
    "validate_system",
]


_WHERE: dict[str, str] = {
    "ActionSpec": "canplug.device_type",
    "AddressingSpec": "canplug.device_type",
    "BusCounters": "canplug.bus",
    "CanBus": "canplug.bus",
    "CanSystem": "canplug.system",
    "CommandHandle": "canplug.handles",
    "CanplugError": "canplug.errors",
    "Clock": "canplug.clock",
    "CommandInterfaceSpec": "canplug.device_type",
    "CommandSpec": "canplug.device_type",
    "ConfigError": "canplug.errors",
    "ControlLoop": "canplug.loop",
    "DbcError": "canplug.errors",
    "Device": "canplug.device",
    "DeviceSpec": "canplug.config_schema",
    "DeviceType": "canplug.device_type",
    "DeviceTypeSpec": "canplug.device_type",
    "EncodeError": "canplug.errors",
    "ExecuteResult": "canplug.executor",
    "FakeClock": "canplug.clock",
    "FaultSpec": "canplug.device_type",
    "FeedbackSpec": "canplug.device_type",
    "FrameError": "canplug.errors",
    "FrameExecutor": "canplug.executor",
    "Health": "canplug.device",
    "LifecycleError": "canplug.errors",
    "LifecycleState": "canplug.system",
    "MessageCodec": "canplug.codec",
    "MonotonicClock": "canplug.clock",
    "PluginError": "canplug.errors",
    "PolicySpec": "canplug.device_type",
    "RealtimeSettings": "canplug.realtime",
    "Registry": "canplug.plugins",
    "ReturnType": "canplug.system",
    "SignalRange": "canplug.device_type",
    "StateHandle": "canplug.handles",
    "StateInterfaceSpec": "canplug.device_type",
    "SystemSpec": "canplug.config_schema",
    "TimingSpec": "canplug.config_schema",
    "TransportError": "canplug.errors",
    "TransportTimeout": "canplug.errors",
    "WritePlan": "canplug.executor",
    "compile_message": "canplug.codec",
    "hookimpl": "canplug.hookspecs",
    "load_config": "canplug.config",
    "load_config_text": "canplug.config",
    "load_dbc": "canplug.dbc",
    "load_plugins": "canplug.plugins",
    "validate_system": "canplug.config",
}
"""Where each public name lives."""


def __getattr__(name: str) -> typing.Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'canplug' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: the next look-up is a plain one
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
