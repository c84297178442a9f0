"""Which device commands go out in which control cycle.

Each command is sent every ``divider`` cycles: the device's own divider
(``command_rate_hz`` in the configuration), or its command's (``rate_hz`` in
the device type) when that is slower. Dividers are staggered: of the commands
sent every ``d`` cycles, the k-th goes on cycles where ``cycle % d == k % d``,
so their frames spread over the cycles instead of bunching in one.

A bus may have a per-cycle frame budget (``max_frames_per_cycle``): devices
due beyond it wait for the next cycle, and go first then (round robin), so
none starves. The frames of one device are never split across cycles.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

import can

from canplug.device_parts import Command
from canplug.device import Device

__all__ = ["DueDevice", "TxScheduler", "divider_of"]

_CACHE_PHASES = 1024
"""Cycles of the dividers' common period whose due lists are kept: the lists
repeat every period, so with no device waiting they are built once."""


def divider_of(loop_rate_hz: float, rate_hz: float | None) -> int:
    """Cycles between two sends at ``rate_hz`` in a loop at ``loop_rate_hz``
    (1 without a rate; never less than 1)."""
    if rate_hz is None:
        return 1
    return max(1, round(loop_rate_hz / rate_hz))


@dataclass(frozen=True, slots=True)
class DueDevice:
    """A device and the commands of it due this cycle."""

    device: Device
    commands: tuple[Command, ...]


BuildFrames = Callable[[Device, Sequence[Command]], list[can.Message]]
"""Builds one device's frames for its due commands."""


class TxScheduler:
    """The rate dividers, their staggering and the per-bus frame budgets."""

    def __init__(self, devices: Sequence[Device], device_dividers: Sequence[int], loop_rate_hz: float,
                 frame_budgets: Mapping[str, int]) -> None:
        self._entries: list[tuple[Device, Command, int, int]] = []
        seen: dict[int, int] = {}
        for device, device_divider in zip(devices, device_dividers, strict=True):
            for command in device.command_messages:
                divider = max(device_divider, divider_of(loop_rate_hz, command.rate_hz))
                phase = seen.get(divider, 0)
                seen[divider] = phase + 1
                self._entries.append((device, command, divider, phase % divider))
        # by identity: a look-up per device and command (the bus budget asks for
        # each), not a scan of every entry (10,000 devices: 10^8 steps)
        self._dividers = {(id(dev), id(cmd)): d for dev, cmd, d, _ in self._entries}
        self._budgets = dict(frame_budgets)
        self._period = math.lcm(*(d for _, _, d, _ in self._entries)) if self._entries else 1
        self._cache: dict[int, dict[str, list[DueDevice]]] = {}
        self._deferred: dict[Device, list[Command]] = {}
        self._first_in_line: dict[str, Device] = {}
        self.frames_deferred: dict[str, int] = {}
        """Per bus, devices that waited for the next cycle (beyond its frame budget)."""

    def divider(self, device: Device, command: Command) -> int:
        """The divider of ``device``'s ``command``."""
        return self._dividers[(id(device), id(command))]

    def due(self, cycle: int) -> dict[str, list[DueDevice]]:
        """Per bus, the devices with commands due in ``cycle`` (those that waited first)."""
        deferred = self._deferred
        if not deferred:
            phase = cycle % self._period
            cached = self._cache.get(phase)
            if cached is not None:
                return cached
        self._deferred = {}
        by_device: dict[Device, list[Command]] = {}  # in schedule order, for the round robin
        for device, command, divider, phase_ in self._entries:
            if cycle % divider == phase_ or command in deferred.get(device, ()):
                by_device.setdefault(device, []).append(command)
        out: dict[str, list[DueDevice]] = {}
        for device, commands in by_device.items():
            out.setdefault(device.bus, []).append(DueDevice(device, tuple(commands)))
        if not deferred and len(self._cache) < _CACHE_PHASES:
            self._cache[cycle % self._period] = out  # the same every period of the dividers
        return out

    def first_in_line(self, device: Device) -> None:
        """``device`` lost a frame (skipped past the plan's deadline, refused):
        its bus's next cycle starts with it, unless another device of the bus
        lost one first. So a deadline that keeps cutting a bus's plan short
        cuts a different device each time, never the same one."""
        self._first_in_line.setdefault(device.bus, device)

    def build(self, cycle: int, build: BuildFrames,
              lock_of: Callable[[str], AbstractContextManager[object]]
              ) -> Iterator[tuple[str, list[can.Message], list[Device]]]:
        """Per bus: this cycle's frames and, frame by frame, their device,
        within the bus's frame budget; ``build`` runs under ``lock_of(bus)``."""
        for bus, entries in self.due(cycle).items():
            budget = self._budgets.get(bus)
            frames: list[can.Message] = []
            owners: list[Device] = []
            start = self._first_in_line.pop(bus, None) if self._first_in_line else None
            if start is not None:
                devices = [e.device for e in entries]
                if start in devices:  # round robin: who waited goes first
                    at = devices.index(start)
                    entries = entries[at:] + entries[:at]
            if budget is None:
                with lock_of(bus):  # building reads what receiving writes
                    for entry in entries:
                        out = build(entry.device, entry.commands)
                        frames.extend(out)
                        owners.extend([entry.device] * len(out))
                yield bus, frames, owners
                continue
            with lock_of(bus):  # building reads what receiving writes
                for index, entry in enumerate(entries):
                    if len(frames) >= budget:
                        # over the bus's per-cycle budget: these wait for the next cycle
                        for later in entries[index:]:
                            self._deferred[later.device] = list(later.commands)
                        self._first_in_line[bus] = entry.device
                        self.frames_deferred[bus] = (self.frames_deferred.get(bus, 0)
                                                     + len(entries) - index)
                        break
                    out = build(entry.device, entry.commands)
                    frames.extend(out)
                    owners.extend([entry.device] * len(out))
            yield bus, frames, owners
