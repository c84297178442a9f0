"""What a frame the host sent is, told from the device type's roles alone:
an action (its exact payload), a query request (its ``payload`` signals),
or a command (its fixed ``signals``), on the wire id it came on.

Several roles may share one wire id (a drive that multiplexes commands,
queries and actions on one request id by a command byte): a data frame is
decoded once per codec and taken for the role whose fixed values it
carries, the most specific first (a status request ``command=0x9A`` is not
the position command ``command=0xA4``, and a command with no fixed values
takes what no other role claims). A remote frame is a remote query on the
stream's own id. A message with data in its id (a torque in a command's
id) is heard by its id's other bits, and its id fields decoded with its
payload. :meth:`FrameRoles.problems` says which of the type's own frames
would be taken for another role: a device the simulator cannot serve.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import can

from canplug.bus import route_key
from canplug.device import Device
from canplug.device_parts import Action, Command, Query, Route
from canplug.errors import EncodeError, FrameError

__all__ = ["Role", "FrameRoles"]


@dataclass(frozen=True, eq=False)
class Role:
    """One thing a frame can be: ``kind`` ``action``, ``command`` or
    ``query``, its name, and the compiled part."""

    kind: str
    name: str
    part: Action | Command | Query
    route: Route
    fixed: Mapping[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        """``command 'position'``, for messages."""
        return f"{self.kind} {self.name!r}"


class FrameRoles:
    """The roles of ``device`` by the wire id their frames come on."""

    def __init__(self, device: Device) -> None:
        self.device = device
        self._payloads: dict[int, dict[bytes, Role]] = {}  # by the action's exact id
        self._decoded: dict[int, list[Role]] = {}
        self._masked: dict[tuple[int, int], list[Role]] = {}  # (key mask, key): data in the id
        self._remote: dict[int, Role] = {}
        for action in device.actions.values():
            role = Role("action", action.name, action, action.route)
            self._payloads.setdefault(action.key, {}).setdefault(action.payload, role)
        for command in device.command_messages:
            self._roles_of(command.route).append(
                Role("command", command.name, command, command.route, dict(command.fixed)))
        for query in device.queries:
            if query.request is None:
                self._remote.setdefault(query.stream.route.key,
                                        Role("query", query.name, query, query.stream.route))
                continue
            self._roles_of(query.request).append(
                Role("query", query.name, query, query.request, dict(query.payload)))
        for roles in (*self._decoded.values(), *self._masked.values()):
            roles.sort(key=lambda r: -len(r.fixed))  # the most specific first; declared order kept

    def _roles_of(self, route: Route) -> list[Role]:
        if route.free_mask:
            return self._masked.setdefault((route.key_mask, route.key), [])
        return self._decoded.setdefault(route.key, [])

    def keys(self) -> set[int]:
        """Every exact wire id (route key) a role's frames come on."""
        return {*self._payloads, *self._decoded, *self._remote}

    def masks(self) -> list[tuple[int, int]]:
        """(route key, key mask) of the routes with data in their id."""
        return [(key, mask) for mask, key in self._masked]

    def classify(self, msg: can.Message) -> tuple[Role, dict[str, float]] | None:
        """The role ``msg`` plays, with its decoded signals (empty for an
        action or a remote query), or ``None`` for a frame of no role."""
        key = route_key(msg.arbitration_id, msg.is_extended_id)
        if msg.is_remote_frame:
            remote = self._remote.get(key)
            return None if remote is None else (remote, {})
        data = bytes(msg.data)
        action = self._payloads.get(key, {}).get(data)
        if action is not None:
            return action, {}
        roles = self._decoded.get(key, [])
        for mask, masked in self._masked:
            if key & mask == masked:
                roles = [*roles, *self._masked[(mask, masked)]]
        decoded: dict[int, dict[str, float] | None] = {}
        for role in roles:
            codec = role.route.codec
            if len(data) != codec.length:
                continue  # firmware ignores a frame of the wrong length
            values = decoded.get(id(codec), {})
            if id(codec) not in decoded:
                try:
                    values = role.route.decode(msg)
                except FrameError:
                    values = None  # no frame of the message (a multiplexer value it lacks)
                decoded[id(codec)] = values
            if values is not None and all(values.get(k) == v for k, v in role.fixed.items()):
                return role, values
        return None

    def problems(self) -> list[str]:
        """Each of the type's own frames that would be taken for another role
        (or for none): why the simulator cannot serve the device."""
        out: list[str] = []
        for action in self.device.actions.values():
            first = self._payloads[action.key][action.payload]
            if first.part is not action:
                out.append(f"actions {first.name!r} and {action.name!r} send the same frame "
                           f"({action.payload.hex()}) on wire id 0x{action.frame().arbitration_id:X}: "
                           f"it cannot tell them apart")
        for query in self.device.queries:
            if query.request is not None:
                self._expect(self.device.query_message(query), "query", query.name, out)
        for command in self.device.command_messages:
            frame = self._neutral_command(command)
            if frame is not None:
                self._expect(frame, "command", command.name, out)
        return out

    def _neutral_command(self, command: Command) -> can.Message | None:
        values = {signal: 0.0 for signal in command.interfaces.values()}
        values.update(command.fixed)
        try:
            data, _ = command.route.codec.encode(values)
        except EncodeError:
            return None  # cannot be built: check refuses that elsewhere
        return command.route.frame(data)

    def _expect(self, frame: can.Message, kind: str, name: str, out: list[str]) -> None:
        found = self.classify(frame)
        if found is not None and found[0].kind == kind and found[0].name == name:
            return
        taken = "no role at all" if found is None else found[0].describe()
        fixed = {k: v for k, v in (self._role(kind, name).fixed.items())}
        out.append(f"{kind} {name!r} sends {bytes(frame.data).hex()} on wire id "
                   f"0x{frame.arbitration_id:X} (fixed {fixed or 'nothing'}), which it takes for "
                   f"{taken}: give the {kind} signal values that tell it apart")

    def _role(self, kind: str, name: str) -> Role:
        for roles in (*self._decoded.values(), *self._masked.values()):
            for role in roles:
                if role.kind == kind and role.name == name:
                    return role
        raise KeyError(name)  # pragma: no cover - only asked for roles it holds
