"""The exception tree of canplug.

Every error canplug raises derives from :class:`CanplugError` and also from the
builtin exception it resembles, so callers may catch either. Messages name the
object at fault, what was expected and what was found.
"""

from __future__ import annotations

__all__ = [
    "CanplugError",
    "ConfigError",
    "DbcError",
    "PluginError",
    "EncodeError",
    "FrameError",
    "TransportError",
    "TransportTimeout",
    "LifecycleError",
]


class CanplugError(Exception):
    """Root of every canplug exception."""


class ConfigError(CanplugError, ValueError):
    """A configuration file, or a value in it, is not acceptable.

    ``file``, ``line`` and ``key_path`` locate the fault when known; ``str()``
    renders ``FILE:LINE: KEY.PATH: message``.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        line: int | None = None,
        key_path: str | None = None,
    ) -> None:
        self.message = message
        self.file = file
        self.line = line
        self.key_path = key_path
        super().__init__(self.render())

    def render(self) -> str:
        """Return ``FILE:LINE: KEY.PATH: message``, omitting unknown parts."""
        parts: list[str] = []
        if self.file is not None:
            parts.append(self.file if self.line is None else f"{self.file}:{self.line}")
        if self.key_path:
            parts.append(self.key_path)
        parts.append(self.message)
        return ": ".join(parts)

    def located(
        self, *, file: str | None = None, line: int | None = None, key_path: str | None = None
    ) -> ConfigError:
        """Return a copy with missing location parts filled in."""
        return type(self)(
            self.message,
            file=self.file if self.file is not None else file,
            line=self.line if self.line is not None else line,
            key_path=self.key_path if self.key_path else key_path,
        )


class DbcError(ConfigError):
    """A DBC file cannot be read, or lacks a message or signal a device type names."""


class PluginError(CanplugError):
    """A plugin failed to import, or returned something that is not a device type."""


class EncodeError(CanplugError, ValueError):
    """A command cannot be encoded into a frame (unknown signal, not a number)."""


class FrameError(CanplugError, ValueError):
    """A received frame cannot be decoded (wrong length, unknown node id)."""


class TransportError(CanplugError, OSError):
    """The CAN transport failed (bus cannot open, send failed)."""


class TransportTimeout(TransportError, TimeoutError):
    """A send did not complete within its timeout."""


class LifecycleError(CanplugError, RuntimeError):
    """A lifecycle method was called in a state that does not allow it."""
