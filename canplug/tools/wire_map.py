"""What each frame of a recording (or of a live bus) is, for a configuration:
which device, which of its messages (a feedback stream, a command, an action,
a query), and the physical values of its signals. Used by ``canplug
decode``, ``canplug replay`` and ``canplug plot``.

Nothing here decodes on its own: the :class:`WireMap` is built from the
devices the engine builds (:func:`canplug.device_build.build_device`, through a
:class:`~canplug.system.CanSystem` that is never configured), their routes
and their precompiled codecs, and payload-routed replies (one wire id for
every device, the node id in a signal) are told apart by the device type's
own :meth:`~canplug.device_type.DeviceType.node_id_of`.

Reading a log (:func:`read_log`): each frame's bus comes from its
``Message.channel`` (the bus's name, or its 0-based index in the
configuration, as :mod:`canplug.recording` writes it; with one bus, every
frame is on it), its direction from ``Message.is_rx``. A format that keeps
no direction (``.csv``) or a live bus seen from outside (``canplug decode
--follow``) has it inferred from the configuration: a frame on a wire id
that only the host sends (a command, an action, a query request) was sent,
anything else was received (:meth:`WireMap.infer_sent`).
"""

from __future__ import annotations

import contextlib
import gzip
import math
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import can

from canplug.bus import route_key
from canplug.device_parts import Action, Command, Query, Route, RxStream
from canplug.device import Device
from canplug.errors import ConfigError, FrameError, exception_text
from canplug.recording import log_format

if TYPE_CHECKING:
    from canplug.codec import MessageCodec
    from canplug.config_model import BusSpec

__all__ = ["Role", "Decoded", "WireMap", "LogFrame", "read_log", "bus_resolver"]

RoleKind = Literal["stream", "command", "action", "query"]


@dataclass(frozen=True, eq=False)
class Role:
    """One thing a wire id is for one device: a feedback ``stream`` (the
    device sends it), a ``command``, an ``action`` or a ``query`` request (the
    host sends them; ``remote``: the query's RTR frame on its stream's id)."""

    device: Device
    kind: RoleKind
    name: str
    route: Route
    stream: RxStream | None = None
    command: Command | None = None
    action: Action | None = None
    query: Query | None = None
    remote: bool = False

    @property
    def sent(self) -> bool:
        """Whether the host sends frames of this role."""
        return self.kind != "stream"

    @property
    def label(self) -> str:
        """``stream reply``, ``command mit``, ``action enter_motor_mode``, ..."""
        return f"{self.kind} {self.name}" + (" (remote)" if self.remote else "")


Status = Literal["ok", "unknown", "malformed", "error_frame"]


@dataclass
class Decoded:
    """One frame, as the configuration sees it.

    ``status``: ``ok`` (a role of a device, its signals decoded), ``unknown``
    (no device of the configuration has that wire id on that bus, or no
    device has the node id a payload-routed frame names), ``malformed`` (a
    known wire id whose frame does not decode: too long, too short for a
    signal it must carry, a value that is not finite; ``reason`` says which),
    ``error_frame``. ``signals``: the physical value of every signal of the
    DBC message the frame holds (empty for a raw action or a remote frame)."""

    status: Status
    role: Role | None = None
    signals: dict[str, float] = field(default_factory=dict)
    reason: str | None = None

    @property
    def device(self) -> str | None:
        """The device's name, if the wire id is one of a device."""
        return None if self.role is None else self.role.device.name

    @property
    def message(self) -> str | None:
        """The DBC message's name, if the wire id is one of a device."""
        return None if self.role is None else self.role.route.codec.name

    def command_values(self) -> dict[str, float]:
        """A command frame's values by local command interface (``position``,
        ``kp``): the signals the command carries for each interface, as sent
        (after the device type's ``convert_command``, clamped to the signal's
        range and quantized), in the interface's declared unit (its ``scale``
        and ``offset`` applied); empty for any other frame."""
        command = None if self.role is None else self.role.command
        if command is None or self.status != "ok":
            return {}
        out: dict[str, float] = {}
        for local, signal in command.interfaces.items():
            if signal in self.signals:
                scale, offset = command.scales.get(local, (1.0, 0.0))
                out[local] = self.signals[signal] * scale + offset
        return out


def _finite_problem(signals: dict[str, float], message: str) -> str | None:
    for name, value in signals.items():
        if not math.isfinite(value):
            return f"{message}.{name} is {value}, expected a finite number"
    return None


class WireMap:
    """Wire id -> roles, per bus, for the devices of a configuration.

    ``devices``: the run-time devices (``CanSystem(...).devices``, the system
    left unconfigured)."""

    def __init__(self, devices: Sequence[Device]) -> None:
        self.devices = list(devices)
        self._roles: dict[tuple[str, int], list[Role]] = {}
        self._masked: dict[str, list[tuple[int, int, Role]]] = {}  # data in the id
        for device in self.devices:
            for stream in device.streams:
                self._add(Role(device, "stream", stream.name, stream.route, stream=stream))
            for command in device.command_messages:
                self._add(Role(device, "command", command.name, command.route, command=command))
            for action in device.actions.values():
                self._add(Role(device, "action", action.name, action.route, action=action))
            for query in device.queries:
                if query.request is not None:
                    self._add(Role(device, "query", query.name, query.request, query=query))
                else:
                    self._add(Role(device, "query", query.name, query.stream.route, query=query,
                                   remote=True))

    def _add(self, role: Role) -> None:
        route = role.route
        if role.action is not None and role.action.wire_id is not None:
            # an action's id fields are its own: it is known by its whole id
            self._roles.setdefault((role.device.bus, role.action.key), []).append(role)
        elif route.free_mask:
            self._masked.setdefault(role.device.bus, []).append((route.key_mask, route.key, role))
        else:
            self._roles.setdefault((role.device.bus, route.key), []).append(role)

    def roles(self, bus: str, msg: can.Message) -> list[Role]:
        """Every role of ``msg``'s wire id on ``bus`` (empty: unknown): those
        of its exact id, and of the messages with data in their id whose
        other bits it has."""
        key = route_key(msg.arbitration_id, msg.is_extended_id)
        found = self._roles.get((bus, key), [])
        masked = self._masked.get(bus)
        if masked:
            found = [*found, *(role for mask, k, role in masked if key & mask == k)]
        return found

    def infer_sent(self, bus: str, msg: can.Message) -> bool:
        """Whether the host sent ``msg``, judged by its wire id alone: a remote
        frame of a remote query, or a data frame on an id only the host sends
        (commands, actions, query requests), was sent; anything else (a
        feedback stream's id, an unknown id) was received."""
        roles = self.roles(bus, msg)
        if msg.is_remote_frame:
            return any(r.remote for r in roles)
        data_roles = [r for r in roles if not r.remote]
        return bool(data_roles) and all(r.sent for r in data_roles)

    def decode(self, bus: str, msg: can.Message, sent: bool | None) -> Decoded:
        """What ``msg`` on ``bus`` is; ``sent`` is its direction (``None``:
        unknown), which picks the roles to look in first (a frame seen in the
        other direction, such as a command read back by a listener, is still
        decoded by the roles its id has)."""
        if msg.is_error_frame:
            return Decoded("error_frame")
        roles = self.roles(bus, msg)
        if not roles:
            return Decoded("unknown")
        if msg.is_remote_frame:
            remote = [r for r in roles if r.remote]
            return Decoded("ok", remote[0] if remote else roles[0], reason=None if remote else
                           "a remote frame, and no remote query asks on this id")
        roles = [r for r in roles if not r.remote] or roles
        if sent is not None:
            roles = [r for r in roles if r.sent == sent] or roles
        data = bytes(msg.data)
        roles, problem = self._by_node(roles, data)
        if problem is not None:
            return Decoded("malformed", roles[0], reason=problem)
        if not roles:
            return Decoded("unknown")
        # an action is known by its exact payload; then commands, query requests, streams
        for role in roles:
            if role.action is not None and role.action.payload == data:
                return self._action(role, msg)
        order = {"command": 0, "query": 1, "stream": 2, "action": 3}
        roles = sorted(roles, key=lambda r: order[r.kind])
        codec = roles[0].route.codec
        try:
            signals = roles[0].route.decode(msg)
        except FrameError as exc:
            return Decoded("malformed", roles[0], reason=str(exc))
        problem = _finite_problem(signals, codec.name)
        if problem is not None:
            return Decoded("malformed", roles[0], signals, problem)
        roles = [r for r in roles if r.route.codec is codec]  # of the message it was decoded as
        role = _sent_role(roles, signals, codec) or roles[0]
        if role.kind == "stream":
            matching = [r for r in roles if r.stream is not None
                        and all(signals.get(k) == v for k, v in r.stream.match.items())]
            role = matching[0] if matching else role
            stream = role.stream
            assert stream is not None
            for local, signal in stream.signals.items():
                if signal not in signals and local not in stream.optional:
                    return Decoded("malformed", role, signals,
                                   f"{codec.name} of {len(data)} bytes lacks signal {signal!r}")
            if not matching and any(r.stream is not None and r.stream.match for r in roles):
                return Decoded("ok", role, signals, "no stream's match holds (unmatched)")
        elif len(data) != codec.length:
            return Decoded("malformed", role, signals,
                           f"{codec.name}: expected {codec.length} bytes, found {len(data)}")
        return Decoded("ok", role, signals)

    @staticmethod
    def _by_node(roles: list[Role], data: bytes) -> tuple[list[Role], str | None]:
        """The roles of the device whose node id a payload-routed frame names."""
        shared = [r for r in roles if r.route.shared]
        if not shared:
            return roles, None
        route = shared[0].route
        signal = route.node_signal
        assert signal is not None
        try:
            node = shared[0].device.device_type.node_id_of(data, route.codec, signal)
        except Exception as exc:  # the plugin's code: its fault is this frame's
            return roles, f"{route.codec.name}: node_id_of raised {type(exc).__name__}: {exception_text(exc)}"
        if node is None:
            return roles, f"{route.codec.name}: {len(data)} bytes do not hold {signal!r}"
        return [r for r in roles if not r.route.shared or r.device.node_id == node], None

    @staticmethod
    def _action(role: Role, msg: can.Message) -> Decoded:
        spec = role.device.device_type.spec.actions.get(role.name)
        if spec is not None and spec.raw_bytes() is not None:
            return Decoded("ok", role)  # a raw payload: its signals mean nothing
        try:
            signals = role.route.decode(msg)
        except FrameError as exc:
            return Decoded("malformed", role, reason=str(exc))
        return Decoded("ok", role, signals)


def _sent_role(roles: Sequence[Role], signals: Mapping[str, float],
               codec: MessageCodec) -> Role | None:
    """Of the commands and query requests on one wire id (a drive that
    multiplexes every request on a command byte, as MyActuator RMD-X does on
    0x140 + id), the one whose fixed signals (a command's ``signals``, a
    query's ``payload``: the multiplexer value among them) the frame carries,
    the most specific first; ``None`` when none of them has any, or none fits
    and the id has but one kind of frame."""
    candidates: list[tuple[int, Role]] = []
    for role in roles:
        if role.command is not None:
            fixed: Mapping[str, float] = role.command.fixed
        elif role.query is not None and not role.remote:
            fixed = role.query.payload
        else:
            continue
        if all(_carries(codec, signals, name, value) for name, value in fixed.items()):
            candidates.append((len(fixed), role))
    if not candidates:
        return None
    return max(candidates, key=lambda c: c[0])[1]


def _carries(codec: MessageCodec, signals: Mapping[str, float], name: str, value: float) -> bool:
    """Whether a decoded frame holds ``value`` for signal ``name``, to within
    half a step of the signal's scale (what sending ``value`` puts on the wire)."""
    got = signals.get(name)
    sig = codec.signals.get(name)
    if got is None or sig is None:
        return False
    return abs(got - value) <= abs(sig.scale) / 2


class LogFrame(NamedTuple):
    """One frame of a log: its time in the log (s), its bus (by name), whether
    the host sent it (``inferred``: the log did not say; see
    :meth:`WireMap.infer_sent`), and the frame."""

    time_s: float
    bus: str
    sent: bool
    inferred: bool
    msg: can.Message


def bus_resolver(buses: Sequence[BusSpec], channel_kind: str | None,
                 ) -> tuple[dict[object, str], str | None]:
    """How a log's ``Message.channel`` names a bus of the configuration: a
    map from the channel values that can appear (the bus's name, its
    interface channel, its index as the log format stores it) to the bus's
    name, and the bus every frame is on when there is one bus (else ``None``)."""
    names: dict[object, str] = {}
    offset = 1 if channel_kind == "index1" else 0
    for index, bus in enumerate(buses):
        names.setdefault(bus.name, bus.name)
        names.setdefault(str(bus.channel), bus.name)
        names.setdefault(index + offset, bus.name)
    return names, buses[0].name if len(buses) == 1 else None


def _open_reader(path: Path) -> tuple[can.io.generic.MessageReader, contextlib.AbstractContextManager[Any]]:
    """python-can's reader of ``path`` (``can.LogReader``'s choice, by the
    extension), and the file it reads, opened here so that it is closed even
    when the reader's constructor raises (python-can's leave it open)."""
    from can.io.generic import BinaryIOMessageReader, TextIOMessageReader
    from can.io.player import MESSAGE_READERS

    gz = path.name.lower().endswith(".gz")
    suffix, _ = log_format(path)
    reader_type = MESSAGE_READERS.get(suffix)
    try:
        if reader_type is not None and issubclass(reader_type, TextIOMessageReader | BinaryIOMessageReader):
            text = issubclass(reader_type, TextIOMessageReader)
            file: Any
            if gz:
                file = gzip.open(path, "rt" if text else "rb")
            else:
                file = path.open("r" if text else "rb")
            try:
                return reader_type(file=file), file
            except BaseException:
                file.close()
                raise
        return can.LogReader(path), contextlib.nullcontext()  # by name: sqlite, a plugin's format
    except Exception as exc:  # python-can raises ValueError, OSError, ... for what it cannot read
        raise ConfigError(f"{path}: cannot read it as a CAN log: {type(exc).__name__}: {exc}") from None


def read_log(path: str | Path, buses: Sequence[BusSpec], wire: WireMap
             ) -> Generator[LogFrame, None, None]:
    """The frames of the log at ``path`` (any format ``can.LogReader``
    reads), in file order, each with its bus and direction. A file that
    cannot be read, or a frame on a bus the configuration does not have, is
    a :class:`ConfigError` naming the file (and the frame's number)."""
    path = Path(path)
    _, fmt = log_format(path)
    keeps_direction = fmt is None or fmt.direction
    names, only = bus_resolver(buses, None if fmt is None else fmt.channel)
    known = ", ".join(f"{b.name!r} (index {i})" for i, b in enumerate(buses))
    if not path.is_file():
        raise ConfigError(f"{path}: expected a log file, found "
                          f"{'a directory' if path.is_dir() else 'nothing'} at this path")
    reader, opened = _open_reader(path)
    number = 0
    try:
        with reader, opened:
            iterator = iter(reader)
            while True:
                try:
                    msg = next(iterator)
                except StopIteration:
                    return
                except Exception as exc:
                    raise ConfigError(f"{path}: frame {number + 1}: cannot read it: "
                                      f"{type(exc).__name__}: {exc}") from None
                number += 1
                if only is not None:
                    bus = only
                else:
                    found = names.get(msg.channel)
                    if found is None and msg.channel is None:
                        raise ConfigError(
                            f"{path}: frame {number}: the log does not say which bus a frame is "
                            f"on (its format keeps no channel); expected a configuration with "
                            f"one bus, found {len(buses)}")
                    if found is None:
                        raise ConfigError(
                            f"{path}: frame {number}: expected a bus of the configuration "
                            f"({known}), found channel {msg.channel!r}")
                    bus = found
                if keeps_direction:
                    yield LogFrame(float(msg.timestamp), bus, not msg.is_rx, False, msg)
                else:
                    yield LogFrame(float(msg.timestamp), bus, wire.infer_sent(bus, msg), True, msg)
    except ConfigError:
        raise
    except Exception as exc:  # a reader that fails on closing
        raise ConfigError(f"{path}: cannot read it as a CAN log: {type(exc).__name__}: {exc}") from None
