"""The exception tree of canplug.

Every error canplug raises derives from :class:`CanplugError` and also from the
builtin exception it resembles, so callers may catch either. Messages name the
object at fault, what was expected and what was found.
"""

from __future__ import annotations

__all__ = [
    "CanplugError",
    "printable",
    "exception_text",
    "ConfigError",
    "DbcError",
    "DeviceTypeError",
    "PluginError",
    "EncodeError",
    "FrameError",
    "TransportError",
    "TransportTimeout",
    "LifecycleError",
]


class CanplugError(Exception):
    """Root of every canplug exception."""


def exception_text(exc: BaseException) -> str:
    """``str(exc)``, whatever the exception's own ``__str__`` does: the
    text of a plugin's or a driver's exception is foreign code, and one whose
    ``__str__`` raises (``self.errors[0]`` of an empty list) or does not return
    a string must still make one error line, not a traceback."""
    try:
        text = str(exc)
    except Exception as inner:  # noqa: BLE001 - any of them: the text cannot be had
        return f"(its text cannot be shown: str() raised {type(inner).__name__})"
    return text if isinstance(text, str) else repr(text)


_ESCAPES = {"\t": "\\t", "\n": "\\n", "\r": "\\r"}


def printable(text: str) -> str:
    """``text`` with every non-printable character escaped (``\\x1b``,
    ``\\n``, ``\\u2028``, ...), so that quoting a hostile file cannot send a
    terminal escape or break the line; printable text, ``µ`` and ``°``
    included, is kept as it is."""
    if text.isprintable():
        return text
    out: list[str] = []
    for char in text:
        if char.isprintable():
            out.append(char)
        elif char in _ESCAPES:
            out.append(_ESCAPES[char])
        else:
            code = ord(char)
            out.append(f"\\x{code:02x}" if code < 0x100 else
                       f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")
    return "".join(out)


class ConfigError(CanplugError, ValueError):
    """A configuration file, or a value in it, is not acceptable.

    ``file``, ``line`` and ``key_path`` locate the fault when known; ``str()``
    renders ``FILE:LINE: KEY.PATH: message`` on one printable line (control
    and other non-printable characters escaped, see :func:`printable`).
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
        """Return ``FILE:LINE: KEY.PATH: message``, omitting unknown parts,
        as one printable line."""
        parts: list[str] = []
        if self.file is not None:
            parts.append(self.file if self.line is None else f"{self.file}:{self.line}")
        if self.key_path:
            parts.append(self.key_path)
        parts.append(self.message)
        return printable(": ".join(parts))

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


class DeviceTypeError(DbcError):
    """A device type's declaration does not fit its DBC (a message or signal
    it names is not there, a signal cannot play the role given it, ...).
    ``key_path`` is the key of the device type at fault (``feedback.reply``,
    ``state_interfaces.effort``), so a YAML device type's error points at its
    own file and line."""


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
