"""The :class:`DeviceType` a plugin declares: its declarative spec (the
schema of :mod:`canplug.device_type_spec`) plus the small conversion methods
a plugin may override for what a DBC cannot say.

This module imports no pydantic at run time: the engine's per-frame path
asks a device type's methods without loading the schema. The schema's names
are importable from here too (``canplug.device_type.DeviceTypeSpec``, the
path plugins used before the schema had a module of its own), loaded when
first asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from canplug.device_type_spec import DeviceTypeSpec

__all__ = ["DeviceType", "MessageCodecLike"]


class MessageCodecLike(Protocol):
    """What :meth:`DeviceType.node_id_of` may use of a message codec."""

    def extract(self, data: bytes | bytearray, name: str) -> float | None:
        """Physical value of one signal, or ``None`` if ``data`` is too short."""
        ...


class DeviceType:
    """A device type: its declarative :class:`DeviceTypeSpec` plus conversions.

    The engine calls the conversion methods with plain dicts of interface
    values; a plugin overrides them for what a DBC cannot express (gear ratio,
    joint direction, units). The defaults pass values through unchanged. They
    run on the hot path, once per frame: keep them cheap and pure. What one
    raises or returns wrongly costs only its own device that frame (counted in
    the device's ``command_errors`` / ``feedback_errors``).
    """

    def __init__(self, spec: DeviceTypeSpec) -> None:
        self.spec = spec
        self.pending_check: Callable[[], None] | None = None
        """A check of the type against its DBC still to run before its first
        device is built (a YAML-only plugin's types are checked when used, so
        that loading plugins compiles no codec): raises the error located in
        the type's own file. Run by :meth:`run_pending_check`."""

    def run_pending_check(self) -> None:
        """Run :attr:`pending_check` once, if there is one."""
        check, self.pending_check = self.pending_check, None
        if check is not None:
            check()

    @property
    def name(self) -> str:
        """The device type's name, as configs refer to it."""
        return self.spec.name

    def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """Map command interface values (joint units) to signal-level units.

        Called once per command frame with the interfaces of that command (for
        a type with one command: all of them); return the same keys."""
        return values

    def convert_feedback(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """Map state interface values decoded from a feedback frame to joint units."""
        return values

    def action_payload(self, action: str, node_id: int, default: bytes) -> bytes:
        """The payload of ``action`` for the device at ``node_id``. ``default``
        is what the spec says (its raw payload, or its signals encoded); override
        for payloads that depend on the node id in ways a signal cannot say.
        Called once per device when the system is built, not per frame."""
        return default

    def node_id_of(self, data: bytes, codec: MessageCodecLike, signal: str) -> int | None:
        """Which node sent ``data`` on a wire id shared by many devices
        (``payload`` addressing). By default the value of ``signal``; override
        for a node id packed in a way a DBC signal cannot say. ``None`` when
        the payload is too short to tell."""
        value = codec.extract(data, signal)
        return None if value is None else int(value)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec.name!r})"


def __getattr__(name: str) -> Any:
    """The schema's names, from their module of their own (old import path)."""
    if name.startswith("__"):  # what the import system asks of any module (__path__, ...)
        raise AttributeError(f"module 'canplug.device_type' has no attribute {name!r}")
    spec = importlib.import_module("canplug.device_type_spec")
    if name in spec.__all__:
        return getattr(spec, name)
    raise AttributeError(f"module 'canplug.device_type' has no attribute {name!r}")
