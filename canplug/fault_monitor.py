"""Faults a device reports: a fault signal's value, confirmed, and named.

A :class:`FaultMonitor` watches one fault signal (see
:class:`~canplug.device_type.FaultSpec`). A new value becomes the signal's
*confirmed* value only once ``confirm`` consecutive frames carry it, so one
corrupt frame (8 bytes of garbage on a live node's reply id) raises no fault
and clears none. Each confirmed change to a nonzero value is a fault event;
every change of the raw value, confirmed or not, is counted apart.

A confirmed change is a record of the ``canplug.fault_monitor`` logger: a
fault (or another set of flags) a WARNING, its clearing an INFO; an
unconfirmed value, however often it comes, none.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from canplug.device_type_spec import FaultKind

__all__ = ["FaultMonitor", "fault_names"]

_log = logging.getLogger("canplug.faults")  # what devices report


def fault_names(kind: FaultKind, value: int, names: Mapping[int, str]) -> list[str]:
    """The names of ``value``: its code's name, or one name per set bit of a
    bit mask (``bit n`` for a bit without a name); empty for 0."""
    if not value:
        return []
    if kind == "code":
        return [names.get(value, f"fault code {value}")]
    out = []
    bit = 0
    rest = value
    while rest:
        if rest & 1:
            flag = 1 << bit
            out.append(names.get(flag, f"bit {bit}"))
        rest >>= 1
        bit += 1
    return out


class FaultMonitor:
    """The confirmed value of one fault signal, its names and its counters.

    ``events``: confirmed changes to a nonzero value (a new fault, or another
    set of flags); ``changes``: changes of the raw value from one frame to the
    next, confirmed or not. ``device`` names its device in the log.
    """

    def __init__(self, name: str, *, signal: str, kind: FaultKind, names: Mapping[int, str],
                 confirm: int, streams: frozenset[str] | None, device: str = "a device",
                 scale: float = 1.0, offset: float = 0.0,
                 ok_codes: frozenset[int] = frozenset({0})) -> None:
        if confirm < 1:
            raise ValueError(f"FaultMonitor {name!r}: expected confirm >= 1, got {confirm}")
        self.name = name
        self.scale = scale
        self.offset = offset
        """The signal's linear map: a decoded (physical) value is turned back
        into the raw code its value table and ``names`` are keyed by."""
        self.unscaled = scale == 1.0 and offset == 0.0
        """Whether the physical value is the raw code (the common case, read per frame)."""
        self.ok_codes = ok_codes if kind == "code" else frozenset({0})
        """The codes that are no fault (``kind: code``): 0, and those a device
        type lists (a state field: 0 disabled, 1 enabled)."""
        self.device = device
        self.signal = signal
        self.kind = kind
        self.names = dict(names)
        self.confirm = confirm
        self.streams = streams
        """The streams whose frames carry it (``None``: every stream of its message)."""
        self.value = 0
        """The confirmed value (0: no fault)."""
        self.events = 0
        self.changes = 0
        self._last: int | None = None
        self._run = 0

    def raw(self, value: float) -> int:
        """The raw code of a decoded (physical) value of the signal."""
        if self.unscaled:
            return int(value)
        return round((value - self.offset) / self.scale)

    def observe(self, raw: int, frames: int = 1) -> bool:
        """The raw value of ``frames`` consecutive frames (more than one when a
        coalescing drain kept one of several alike); returns whether it
        confirmed a new fault (an event)."""
        if raw != self._last:
            if self._last is not None:
                self.changes += 1
            self._last = raw
            self._run = 0
        self._run += frames
        if self._run < self.confirm or raw == self.value:
            return False
        previous, self.value = self.value, raw
        if raw not in self.ok_codes:  # a new fault, or another code or set of flags
            self.events += 1
            _log.warning("%s: fault %s: %s (%s %d, confirmed by %d frames)", self.device, self.name,
                         ", ".join(self.active), self.signal, raw, self.confirm)
            return True
        if previous not in self.ok_codes:  # not from one no-fault state to another
            _log.info("%s: fault %s cleared (was %s)", self.device, self.name,
                      ", ".join(fault_names(self.kind, previous, self.names)))
        return False

    @property
    def active(self) -> list[str]:
        """The names of the confirmed value (empty: no fault)."""
        if self.value in self.ok_codes:
            return []
        return fault_names(self.kind, self.value, self.names)
