"""Interface handles: one state or command interface of a ``CanSystem`` held
by reference, for loops that read and set them every cycle without a
name lookup (``system.state_handle("j1/position").value``)."""

from __future__ import annotations

__all__ = ["StateHandle", "CommandHandle"]


class StateHandle:
    """One state interface, held by reference (:meth:`CanSystem.state_handle`):
    ``.value`` is its value as of the last ``read()``, NaN before feedback."""

    __slots__ = ("name", "_values")

    def __init__(self, name: str, values: dict[str, float]) -> None:
        self.name = name
        self._values = values

    @property
    def value(self) -> float:
        """The value as of the last ``read()``."""
        return self._values[self.name]

    def __repr__(self) -> str:
        return f"StateHandle({self.name!r}, value={self.value})"


class CommandHandle:
    """One command interface, held by reference (:meth:`CanSystem.command_handle`):
    setting ``.value`` stages it for the next ``write()`` (NaN clears it)."""

    __slots__ = ("name", "_values", "_key")

    def __init__(self, name: str, values: dict[str, float], key: str) -> None:
        self.name = name
        self._values = values
        self._key = key

    @property
    def value(self) -> float:
        """The value staged for the next ``write()``."""
        return self._values[self._key]

    @value.setter
    def value(self, value: float) -> None:
        self._values[self._key] = float(value)

    def __repr__(self) -> str:
        return f"CommandHandle({self.name!r}, value={self.value})"
