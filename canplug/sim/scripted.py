"""A simulated device's scripted behaviour from its ``sim:`` section: the
``silent`` windows (as if unplugged) and the ``fault`` schedule, judged on
the device's own time since the network started (seconds). Every model,
canplug's and a plugin's, asks these the same way."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["silent_at", "fault_code_at"]


def silent_at(windows: Sequence[tuple[float, float]], t_s: float) -> bool:
    """Whether ``t_s`` falls in one of the ``[start, end)`` ``windows``."""
    return any(start <= t_s < end for start, end in windows)


def fault_code_at(schedule: Sequence[tuple[float, int]], t_s: float) -> int:
    """The code of the latest ``(start, code)`` of a time-ordered ``schedule``
    that has begun by ``t_s`` (0: none yet)."""
    code = 0
    for start, scheduled in schedule:
        if start <= t_s:
            code = scheduled
    return code
