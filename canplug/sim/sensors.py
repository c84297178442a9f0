"""Simulated sensor boards: a broadcasting IMU (sim model ``"imu"``) and a
query-answering power board (sim model ``"power_board"``).

Both speak their device type's protocol through the host's own compiled
codecs and routes, and produce values by state-interface name:

- ``imu``: ``orientation.w/x/y/z`` (a body yawing at 0.2 rad/s and pitching
  by ±0.05 rad), ``angular_velocity.x/y/z``, ``linear_acceleration.x/y/z``
  (gravity seen by the tilted body); each broadcast message at its DBC cycle
  time (``GenMsgCycleTime``).
- ``power_board``: ``bus_voltage``, ``current``, ``temperature``,
  ``state_of_charge``, ``firmware_major/minor/patch`` (1.4.2); it answers
  remote frames on a response's id and data queries whose payload matches.

``silent`` windows of the device's ``sim:`` section apply as for actuators.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can

from canplug.bus import route_key
from canplug.device import Device
from canplug.device_parts import Query, RxStream
from canplug.config_model import SimSpec
from canplug.sim.scripted import silent_at

__all__ = ["SimImu", "SimPowerBoard", "imu_values", "power_board_values"]

Model = Callable[[float], dict[str, float]]

_YAW_RATE = 0.2
_PITCH_AMPLITUDE = 0.05
_GRAVITY = 9.81


def imu_values(t: float) -> dict[str, float]:
    """IMU readings at ``t`` seconds."""
    yaw = _YAW_RATE * t
    pitch = _PITCH_AMPLITUDE * math.sin(t)
    pitch_rate = _PITCH_AMPLITUDE * math.cos(t)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return {
        # q = q_yaw(z) * q_pitch(y)
        "orientation.w": cy * cp,
        "orientation.x": -sy * sp,
        "orientation.y": cy * sp,
        "orientation.z": sy * cp,
        "angular_velocity.x": -math.sin(pitch) * _YAW_RATE * 0.0,
        "angular_velocity.y": pitch_rate,
        "angular_velocity.z": _YAW_RATE,
        "linear_acceleration.x": -_GRAVITY * math.sin(pitch),
        "linear_acceleration.y": 0.0,
        "linear_acceleration.z": _GRAVITY * math.cos(pitch),
    }


def power_board_values(t: float) -> dict[str, float]:
    """Power-board readings at ``t`` seconds."""
    current = 3.0 + 1.5 * math.sin(0.5 * t)
    return {
        "bus_voltage": 48.0 - 0.05 * current,
        "current": current,
        "temperature": 30.0 + 5.0 * (1.0 - math.exp(-t / 60.0)),
        "state_of_charge": max(0.0, 95.0 - t / 120.0),
        "firmware_major": 1.0,
        "firmware_minor": 4.0,
        "firmware_patch": 2.0,
    }


class _SimBoard:
    def __init__(self, device: Device, sim: SimSpec, model: Model) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        self._model = model
        self._silent = sorted(sim.silent)
        self.frames_sent = 0

    def is_silent(self, t_s: float) -> bool:
        """Whether ``t_s`` falls in a ``silent`` window."""
        return silent_at(self._silent, t_s)

    def _frame(self, stream: RxStream, t_s: float) -> can.Message:
        values = self._model(t_s)
        route = stream.route
        signals = {sig: values[local] for local, sig in stream.signals.items() if local in values}
        signals.update(stream.match)
        if route.node_signal is not None:
            signals[route.node_signal] = float(self.node_id)
        data, _ = route.codec.encode(signals)
        self.frames_sent += 1
        return route.frame(data)


class SimImu(_SimBoard):
    """Broadcasts every broadcast stream of its device at the stream's period."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        super().__init__(device, sim, imu_values)
        self._streams = [(s, s.period_ns) for s in device.streams
                         if s.kind == "broadcast" and s.period_ns]
        self._due: list[int | None] = [None] * len(self._streams)

    def listen_keys(self) -> list[int]:
        """A broadcasting sensor listens to nothing."""
        return []

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Never called: nothing is addressed to it."""
        return None

    def tick(self, now_ns: int) -> list[can.Message]:
        """Every broadcast whose period has come round."""
        out: list[can.Message] = []
        t_s = (now_ns - self.origin_ns) / 1e9
        for index, (stream, period) in enumerate(self._streams):
            due = self._due[index]
            if due is None:
                due = self.origin_ns
            if now_ns < due:
                continue
            if not self.is_silent(t_s):
                out.append(self._frame(stream, t_s))
            due += period
            if due <= now_ns:  # fell behind (a stall): resynchronise, no burst
                due = now_ns + period
            self._due[index] = due
        return out

    def next_tick_ns(self) -> int | None:
        """The earliest next broadcast."""
        dues = [d if d is not None else self.origin_ns for d in self._due]
        return min(dues) if dues else None


class SimPowerBoard(_SimBoard):
    """Answers its device type's queries: remote frames and data requests."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        super().__init__(device, sim, power_board_values)
        self._remote: dict[int, list[Query]] = {}
        self._data: dict[int, list[Query]] = {}
        for query in device.queries:
            if query.request is None:
                route = query.stream.route
                self._remote.setdefault(route_key(route.wire_id, route.extended), []).append(query)
            else:
                route = query.request
                self._data.setdefault(route_key(route.wire_id, route.extended), []).append(query)
        self.queries_answered = 0

    def listen_keys(self) -> list[int]:
        """Response ids (for remote frames) and request ids (for data queries)."""
        return [*self._remote, *self._data]

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Answer a query addressed to the board."""
        t_s = (now_ns - self.origin_ns) / 1e9
        if self.is_silent(t_s):
            return None
        key = route_key(msg.arbitration_id, msg.is_extended_id)
        if msg.is_remote_frame:
            candidates = self._remote.get(key, [])
        else:
            candidates = []
            for query in self._data.get(key, []):
                assert query.request is not None
                payload = query.request.codec.decode(bytes(msg.data))
                if all(payload.get(k) == v for k, v in query.payload.items()):
                    candidates.append(query)
        if not candidates:
            return None
        self.queries_answered += 1
        return self._frame(candidates[0].stream, t_s)

    def tick(self, now_ns: int) -> list[can.Message]:
        """The board only answers."""
        return []

    def next_tick_ns(self) -> int | None:
        """No timer."""
        return None
