"""The ROS 2 message definitions canplug speaks, and their type hashes.

The ``.msg`` texts are those of ROS 2 Jazzy (``builtin_interfaces``,
``std_msgs``, ``sensor_msgs``, ``diagnostic_msgs``, ``control_msgs``,
``rmw_dds_common``) and of ros2_socketcan (``can_msgs/Frame`` from
ros_canopen, ``ros2_socketcan_msgs/FdFrame``), comments left out (they change no hash and no byte on
the wire). They are the one source of the field lists here: the type hash,
and a rosbag2 writer's message definitions, are made from them.

The type hash is REP 2016's ``RIHS01``, made as rosidl makes it: the type
description (the type's fields and those of every type it refers to, each
field a type id, capacities and a nested type name; constants and default
values left out) as JSON in rosidl's layout, hashed with SHA-256. A ``.msg``
type becomes an IDL type as ``rosidl_adapter`` converts it (``byte`` is
``octet``, ``char`` is ``char``, ``float64`` is ``double``).

No DDS here: this module only needs the standard library.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from functools import cache
from typing import Any

__all__ = ["MESSAGE_DEFINITIONS", "FieldDef", "MessageDef", "parse_msg", "message_def",
           "dependencies", "type_description", "type_hash", "dds_type_name", "full_definition"]

MESSAGE_DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n"),
    "control_msgs/msg/InterfaceValue": "string[] interface_names\nfloat64[] values\n",
    "control_msgs/msg/DynamicJointState": (
        "std_msgs/Header header\nstring[] joint_names\nInterfaceValue[] interface_values\n"),
    "diagnostic_msgs/msg/KeyValue": "string key\nstring value\n",
    "diagnostic_msgs/msg/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n"),
    "diagnostic_msgs/msg/DiagnosticArray": "std_msgs/Header header\nDiagnosticStatus[] status\n",
    # ros2_socketcan's messages: can_msgs (ros_canopen's, on from_can_bus / to_can_bus) and
    # its own FdFrame (from_can_bus_fd / to_can_bus_fd)
    "can_msgs/msg/Frame": (
        "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
        "uint8 dlc\nuint8[8] data\n"),
    "ros2_socketcan_msgs/msg/FdFrame": (
        "std_msgs/Header header\nuint32 id\nbool is_extended\nbool is_error\nuint8 len\n"
        "uint8[<=64] data\n"),
    "rmw_dds_common/msg/Gid": "char[16] data\n",
    "rmw_dds_common/msg/NodeEntitiesInfo": (
        "string<=256 node_namespace\nstring<=256 node_name\nGid[] reader_gid_seq\n"
        "Gid[] writer_gid_seq\n"),
    "rmw_dds_common/msg/ParticipantEntitiesInfo": "Gid gid\nNodeEntitiesInfo[] node_entities_info_seq\n",
}
"""ROS type name -> its ``.msg`` text (ROS 2 Jazzy)."""

# rosidl's type description field type ids (type_description_interfaces/msg/FieldType)
_NESTED = 1
_PRIMITIVE_IDS = {
    "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8,
    "uint64": 9, "float32": 10, "float64": 11, "char": 13, "wchar": 14, "bool": 15,
    "byte": 16, "string": 17, "wstring": 18,
}
_BOUNDED_STRING = {"string": 21, "wstring": 22}
_ARRAY, _BOUNDED_SEQUENCE, _SEQUENCE = 48, 96, 144

_FIELD = re.compile(
    r"^(?P<type>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*)?)"
    r"(?:<=(?P<strcap>\d+))?"
    r"(?:\[(?P<array>(?:<=)?\d*)\])?"
    r"\s+(?P<name>[a-z][a-z0-9_]*)(?:\s+.*)?$")
_CONSTANT = re.compile(r"^[A-Za-z][A-Za-z0-9_/]*(?:<=\d+)?\s+[A-Z][A-Z0-9_]*\s*=")


@dataclass(frozen=True)
class FieldDef:
    """One field: its name, base type (a primitive, or ``pkg/msg/Type``),
    string capacity, and array form: ``kind`` ``"single"``, ``"array"``
    (fixed ``size``), ``"bounded"`` (at most ``size``) or ``"sequence"``."""

    name: str
    base: str
    kind: str = "single"
    size: int = 0
    string_capacity: int = 0

    @property
    def nested(self) -> bool:
        """Whether the base type is a message."""
        return self.base not in _PRIMITIVE_IDS


@dataclass(frozen=True)
class MessageDef:
    """A parsed message: its ROS type name and fields in order."""

    name: str
    fields: tuple[FieldDef, ...]


def parse_msg(name: str, text: str) -> MessageDef:
    """Parse the ``.msg`` ``text`` of ROS type ``name`` (``pkg/msg/Type``):
    fields in order; constants, comments and default values left out.
    :class:`ValueError` naming the line for what it cannot read."""
    package = name.split("/")[0]
    fields: list[FieldDef] = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line or _CONSTANT.match(line):
            continue
        match = _FIELD.match(line)
        if match is None:
            raise ValueError(f"{name} line {number}: expected '<type> <name>', found {raw!r}")
        base = match["type"]
        if base not in _PRIMITIVE_IDS:
            pkg, _, typ = base.rpartition("/")
            base = f"{pkg or package}/msg/{typ}"
        string_capacity = int(match["strcap"]) if match["strcap"] else 0
        if string_capacity and base not in _BOUNDED_STRING:
            raise ValueError(f"{name} line {number}: only strings take a '<=' bound, found {raw!r}")
        array = match["array"]
        if array is None:
            kind, size = "single", 0
        elif array == "":
            kind, size = "sequence", 0
        elif array.startswith("<="):
            kind, size = "bounded", int(array[2:])
        else:
            kind, size = "array", int(array)
        fields.append(FieldDef(match["name"], base, kind, size, string_capacity))
    return MessageDef(name, tuple(fields))


@cache
def message_def(name: str) -> MessageDef:
    """The parsed definition of ROS type ``name`` (one of :data:`MESSAGE_DEFINITIONS`)."""
    try:
        text = MESSAGE_DEFINITIONS[name]
    except KeyError:
        raise KeyError(f"no message definition {name!r}; known: {sorted(MESSAGE_DEFINITIONS)}") from None
    return parse_msg(name, text)


def dependencies(name: str) -> list[str]:
    """Every message type ``name`` refers to, directly or not, sorted."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        for field in message_def(todo.pop()).fields:
            if field.nested and field.base not in seen:
                seen.add(field.base)
                todo.append(field.base)
    seen.discard(name)
    return sorted(seen)


def _field_type(field: FieldDef) -> dict[str, Any]:
    if field.nested:
        type_id = _NESTED
    elif field.string_capacity:
        type_id = _BOUNDED_STRING[field.base]
    else:
        type_id = _PRIMITIVE_IDS[field.base]
    type_id += {"single": 0, "array": _ARRAY, "bounded": _BOUNDED_SEQUENCE, "sequence": _SEQUENCE}[field.kind]
    return {"type_id": type_id, "capacity": field.size, "string_capacity": field.string_capacity,
            "nested_type_name": field.base if field.nested else ""}


def _individual(name: str) -> dict[str, Any]:
    fields = message_def(name).fields
    described = [{"name": f.name, "type": _field_type(f)} for f in fields]
    if not described:  # as rosidl: an empty structure gets one placeholder member
        described = [{"name": "structure_needs_at_least_one_member",
                      "type": {"type_id": _PRIMITIVE_IDS["uint8"], "capacity": 0,
                               "string_capacity": 0, "nested_type_name": ""}}]
    return {"type_name": name, "fields": described}


def type_description(name: str) -> dict[str, Any]:
    """The hashable type description of ``name``, as rosidl lays it out:
    the type, then every type it refers to sorted by name."""
    return {"type_description": _individual(name),
            "referenced_type_descriptions": [_individual(d) for d in dependencies(name)]}


@cache
def type_hash(name: str) -> str:
    """The REP 2016 type hash of ``name``: ``RIHS01_<64 hex digits>``."""
    text = json.dumps(type_description(name), separators=(", ", ": "), ensure_ascii=True,
                      sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def dds_type_name(name: str) -> str:
    """The DDS type name ROS 2 gives ``pkg/msg/Type``: ``pkg::msg::dds_::Type_``."""
    package, kind, typ = name.split("/")
    return f"{package}::{kind}::dds_::{typ}_"


def full_definition(name: str) -> str:
    """``name``'s ``.msg`` text followed by each type it refers to, as
    rosbag2 stores a message definition (``ros2msg``)."""
    parts = [MESSAGE_DEFINITIONS[name].rstrip("\n")]
    for dependency in dependencies(name):
        package, _, typ = dependency.split("/")
        parts.append("=" * 80 + f"\nMSG: {package}/{typ}\n"
                     + MESSAGE_DEFINITIONS[dependency].rstrip("\n"))
    return "\n".join(parts) + "\n"
