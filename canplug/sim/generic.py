"""The generic simulator model: any device type, from its declaration alone.

A device type that names no simulator (``sim_model`` unset) is simulated by
:class:`GenericSim`, derived from its per-message roles:

- every ``broadcast`` stream with a period is sent on that period;
- every ``query`` is answered: a remote frame on the stream's id, or a
  request frame whose payload signals equal the query's ``payload``;
- a command (or action) that names a ``reply`` stream is answered on it;
  commands without one are taken silently;
- a state interface with the name of a command interface follows that
  command's value through a first-order lag of time constant ``lag_ms``
  (the device's ``sim:``), at the signal level (the plugin's conversions
  apply on the host as for a real device);
- every other signal stays at a neutral value: 0, or the bound of the
  signal's range nearest to 0; a stream's ``match`` signals and the node-id
  signal of payload addressing carry their values; the device type's first
  fault signal carries the ``fault`` schedule of ``sim:``.

``silent`` windows and ``drop_every`` of ``sim:`` apply as for the other
models. So ``simulate: true`` works for a new plugin's wiring tests the day
the plugin is written.
"""

from __future__ import annotations

import math

import can

from canplug.bus import route_key
from canplug.config_model import SimSpec
from canplug.device_parts import Command, Query, Route, RxStream
from canplug.device import Device
from canplug.errors import ConfigError
from canplug.sim.scripted import fault_code_at, silent_at

__all__ = ["GenericSim"]


class _Lagged:
    """One state value following its target: ``ds/dt = (target - s) / tau``."""

    __slots__ = ("value", "target", "t_ns", "tau_ns")

    def __init__(self, tau_ns: int) -> None:
        self.value = 0.0
        self.target = 0.0
        self.t_ns: int | None = None
        self.tau_ns = tau_ns

    def at(self, now_ns: int) -> float:
        """The value at ``now_ns`` (exact for a piecewise-constant target)."""
        if self.t_ns is not None and now_ns > self.t_ns:
            if self.tau_ns <= 0:
                self.value = self.target
            else:
                decay = math.exp(-(now_ns - self.t_ns) / self.tau_ns)
                self.value = self.target + (self.value - self.target) * decay
        if self.t_ns is None or now_ns > self.t_ns:
            self.t_ns = now_ns
        return self.value

    def aim(self, target: float, now_ns: int) -> None:
        """A new target from ``now_ns`` on."""
        self.at(now_ns)
        self.target = target
        if self.tau_ns <= 0:
            self.value = target


class GenericSim:
    """A simulated device derived from its device type's declaration (see the
    module docstring). Raises :class:`ConfigError` if a stream's frame cannot
    be built (a message cantools cannot encode from neutral values)."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        self._silent = sorted(sim.silent)
        self._drop_every = sim.drop_every
        self._faults = sorted(sim.fault)
        tau_ns = round(sim.lag_ms * 1e6)
        commanded = set(device.command_specs)
        self._states = {local: _Lagged(tau_ns) for local in device.state_specs if local in commanded}
        fault_specs = list(device.device_type.spec.faults.values())
        self._fault_signal = fault_specs[0].signal if fault_specs else None
        self._broadcasts = [s for s in device.streams if s.kind == "broadcast" and s.period_ns]
        self._due: list[int | None] = [None] * len(self._broadcasts)
        self._commands: dict[int, list[Command]] = {}
        for command in device.command_messages:
            self._commands.setdefault(command.route.key, []).append(command)
        self._actions: dict[int, dict[bytes, RxStream | None]] = {}
        for action in device.actions.values():
            self._actions.setdefault(action.route.key, {})[action.payload] = action.reply
        self._remote: dict[int, list[Query]] = {}
        self._requests: dict[int, list[Query]] = {}
        for query in device.queries:
            if query.request is None:
                self._remote.setdefault(query.stream.route.key, []).append(query)
            else:
                self._requests.setdefault(query.request.key, []).append(query)
        self.commands_received = 0
        self.replies_sent = 0
        self.replies_dropped = 0
        self.frames_sent = 0
        self.frames_ignored = 0
        self._answers = 0
        for stream in device.streams:  # every frame it may send, built once now
            try:
                self._frame(stream, 0)
            except Exception as exc:
                raise ConfigError(f"device {device.name!r}: the generic simulator cannot build "
                                  f"{stream.route.codec.name} for stream {stream.name!r}: "
                                  f"{type(exc).__name__}: {exc}") from None
        self.frames_sent = 0
        self._states = {local: _Lagged(tau_ns) for local in self._states}  # untouched by the trial

    # ---- the network's interface -------------------------------------------
    def listen_keys(self) -> list[int]:
        """Command, action and query-request ids, and the ids of remote queries."""
        return list({*self._commands, *self._actions, *self._remote, *self._requests})

    def is_silent(self, t_s: float) -> bool:
        """Whether ``t_s`` falls in a ``silent`` window (as if unplugged)."""
        return silent_at(self._silent, t_s)

    def state(self, local: str, now_ns: int) -> float:
        """The simulated value of state interface ``local`` at ``now_ns``
        (signal level; 0 for one that follows no command)."""
        lagged = self._states.get(local)
        return 0.0 if lagged is None else lagged.at(now_ns)

    def next_tick_ns(self) -> int | None:
        """The earliest next broadcast."""
        dues = [d if d is not None else self.origin_ns for d in self._due]
        return min(dues) if dues else None

    def tick(self, now_ns: int) -> list[can.Message]:
        """The broadcasts whose period has come round."""
        out: list[can.Message] = []
        silent = self.is_silent((now_ns - self.origin_ns) / 1e9)
        for index, stream in enumerate(self._broadcasts):
            due = self._due[index]
            if due is None:
                due = self.origin_ns
            if now_ns < due:
                continue
            if not silent:
                out.append(self._frame(stream, now_ns))
            assert stream.period_ns is not None
            due += stream.period_ns
            if due <= now_ns:  # fell behind (a stall): resynchronise, no burst
                due = now_ns + stream.period_ns
            self._due[index] = due
        return out

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Take one frame addressed to the device; the answer it owes, if any."""
        if msg.is_error_frame or self.is_silent((now_ns - self.origin_ns) / 1e9):
            if not msg.is_error_frame:
                self.frames_ignored += 1
            return None
        key = route_key(msg.arbitration_id, msg.is_extended_id)
        if msg.is_remote_frame:
            queries = self._remote.get(key)
            return self._answer(queries[0].stream, now_ns) if queries else None
        data = bytes(msg.data)
        actions = self._actions.get(key)
        if actions is not None and data in actions:
            reply = actions[data]
            return None if reply is None else self._answer(reply, now_ns)
        for command in self._commands.get(key, ()):
            if len(data) < command.route.codec.length:
                continue  # firmware ignores frames of the wrong length
            values = command.route.codec.decode(data)
            if not self._mine(command.route, values):
                continue
            self.commands_received += 1
            for local, signal in command.interfaces.items():
                lagged = self._states.get(local)
                if lagged is not None and signal in values:
                    lagged.aim(values[signal], now_ns)
            return None if command.reply is None else self._answer(command.reply, now_ns)
        for query in self._requests.get(key, ()):
            assert query.request is not None
            values = query.request.codec.decode(data)
            if self._mine(query.request, values) and all(
                    values.get(k) == v for k, v in query.spec.payload.items()):
                return self._answer(query.stream, now_ns)
        return None

    # ---- frames --------------------------------------------------------------
    def _mine(self, route: Route, values: dict[str, float]) -> bool:
        """Whether a frame on a shared (payload-addressed) id is for this node."""
        signal = route.node_signal
        return signal is None or values.get(signal) == float(self.node_id)

    def _answer(self, stream: RxStream, now_ns: int) -> can.Message | None:
        self._answers += 1
        if self._drop_every is not None and self._answers % self._drop_every == 0:
            self.replies_dropped += 1
            return None
        self.replies_sent += 1
        return self._frame(stream, now_ns)

    def fault_code(self, t_s: float) -> int:
        """The fault code the schedule reports at ``t_s`` (0: none)."""
        return fault_code_at(self._faults, t_s)

    def _frame(self, stream: RxStream, now_ns: int) -> can.Message:
        route = stream.route
        codec = route.codec
        signals = {name: 0.0 for name, sig in codec.signals.items() if sig.encodable}
        for local, signal in stream.signals.items():
            if signal in signals:
                signals[signal] = self.state(local, now_ns)
        if self._fault_signal is not None and self._fault_signal in signals:
            signals[self._fault_signal] = float(self.fault_code((now_ns - self.origin_ns) / 1e9))
        signals.update(stream.match)
        if route.node_signal is not None:
            signals[route.node_signal] = float(self.node_id)
        data, _ = codec.encode(signals)
        self.frames_sent += 1
        return route.frame(data)
