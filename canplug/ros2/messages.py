"""The ROS 2 messages canplug puts on DDS, as Cyclone DDS IDL structs.

Each class is the DDS type ROS 2 generates for the message (type name
``<package>::msg::dds_::<Type>_``, fields in the ``.msg`` file's order and
types, final extensibility, XCDR1): serializing one (``msg.serialize()``)
gives the CDR bytes, 4-byte encapsulation header first, that a ROS 2 node
sends, and that rosbag2 stores, so a bag writer can take them as they are.
:data:`ROS_TYPE` names each class's ROS type, whose definition and type hash
are in :mod:`canplug.ros2.msgdefs`.

The one departure: ``rmw_dds_common/msg/Gid`` is ``char[16]`` in ROS 2, and
Cyclone's Python binding packs a ``char`` as a signed byte of a one-letter
string, which a GUID's bytes (0-255) do not fit; it is ``uint8[16]`` here.
The bytes on the wire are the same.
"""

# No ``from __future__ import annotations``: the binding reads these annotations
# as objects (``_Gid16``), and cannot resolve them as strings.
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cyclonedds.idl.types import array, bounded_str, byte, float64, int32, sequence, uint8, uint32

from canplug.ros2.cdr import decode_joint_state
from canplug.ros2.msgdefs import dds_type_name

if TYPE_CHECKING:
    class Message:
        """What the type checker sees of the binding's ``IdlStruct``: the same
        with or without the binding installed (it cannot read the binding's
        typing of a struct's fields, nor subclass it when it is absent)."""

        __idl_typename__: str

        def __init_subclass__(cls, typename: str = "", **options: Any) -> None: ...

        def serialize(self, buffer: Any = None, endianness: Any = None,
                      use_version_2: bool | None = None) -> bytes: ...

        @classmethod
        def deserialize(cls, data: bytes, has_header: bool = True,
                        use_version_2: bool | None = None) -> Any: ...
else:
    from cyclonedds.idl import IdlStruct as Message

# The binding's container types, as the type checker sees their values (it
# cannot read ``_Floats`` as a type) and as the binding reads them.
if TYPE_CHECKING:
    _Strings = list[str]
    _Floats = list[float]
    _Gid16 = bytes
    _Name256 = str
else:
    _Strings = sequence[str]
    _Floats = sequence[float64]
    _Gid16 = array[uint8, 16]
    _Name256 = bounded_str[256]

__all__ = ["Time", "Header", "JointState", "InterfaceValue", "DynamicJointState", "KeyValue",
           "DiagnosticStatus", "DiagnosticArray", "Gid", "NodeEntitiesInfo",
           "ParticipantEntitiesInfo", "JointStateReading", "MalformedSample", "ROS_TYPE", "LEVEL_OK", "LEVEL_WARN", "LEVEL_ERROR",
           "LEVEL_STALE", "time_of_ns"]

LEVEL_OK = 0
"""``diagnostic_msgs/DiagnosticStatus.OK``."""
LEVEL_WARN = 1
"""``diagnostic_msgs/DiagnosticStatus.WARN``."""
LEVEL_ERROR = 2
"""``diagnostic_msgs/DiagnosticStatus.ERROR``."""
LEVEL_STALE = 3
"""``diagnostic_msgs/DiagnosticStatus.STALE``."""


@dataclass
class Time(Message, typename=dds_type_name("builtin_interfaces/msg/Time")):
    """``builtin_interfaces/msg/Time``: seconds and nanoseconds (< 1e9)."""

    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(Message, typename=dds_type_name("std_msgs/msg/Header")):
    """``std_msgs/msg/Header``."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class JointState(Message, typename=dds_type_name("sensor_msgs/msg/JointState")):
    """``sensor_msgs/msg/JointState``: per joint name, position, velocity and
    effort (each list empty, or as long as ``name``)."""

    header: Header = field(default_factory=Header)
    name: _Strings = field(default_factory=list)
    position: _Floats = field(default_factory=list)
    velocity: _Floats = field(default_factory=list)
    effort: _Floats = field(default_factory=list)


class MalformedSample:
    """What a :class:`JointStateReading` reader gives for bytes that are not
    a JointState: ``error`` says why."""

    def __init__(self, error: str) -> None:
        self.error = error


@dataclass
class JointStateReading(Message, typename=dds_type_name("sensor_msgs/msg/JointState")):
    """The same DDS type as :class:`JointState` (same name, same fields, so
    the same type object), for a reader: its samples are read by
    :func:`canplug.ros2.cdr.decode_joint_state` (a few µs; the binding's
    reader takes ten times that) and come out as :class:`JointState` (or
    :class:`MalformedSample`, so that one bad sample never costs the others
    of a take; Cyclone itself refuses bytes that do not fit the type, so it
    is defence in depth)."""

    header: Header = field(default_factory=Header)
    name: _Strings = field(default_factory=list)
    position: _Floats = field(default_factory=list)
    velocity: _Floats = field(default_factory=list)
    effort: _Floats = field(default_factory=list)

    @classmethod
    def deserialize(cls, data: bytes, has_header: bool = True,
                    use_version_2: bool | None = None) -> Any:
        """``data`` as a :class:`JointState` (typed as this class for the
        binding; a :class:`MalformedSample` when it is not one)."""
        try:
            sec, nanosec, frame_id, names, position, velocity, effort = decode_joint_state(data)
        except (ValueError, UnicodeDecodeError) as exc:
            return MalformedSample(str(exc))
        return JointState(Header(Time(sec, nanosec), frame_id), names, position, velocity, effort)


@dataclass
class InterfaceValue(Message, typename=dds_type_name("control_msgs/msg/InterfaceValue")):
    """``control_msgs/msg/InterfaceValue``: interface names and their values."""

    interface_names: _Strings = field(default_factory=list)
    values: _Floats = field(default_factory=list)


if TYPE_CHECKING:
    _SeqInterfaceValue = list[InterfaceValue]
else:
    _SeqInterfaceValue = sequence[InterfaceValue]


@dataclass
class DynamicJointState(Message, typename=dds_type_name("control_msgs/msg/DynamicJointState")):
    """``control_msgs/msg/DynamicJointState``: per joint (or device) name,
    its interfaces' values."""

    header: Header = field(default_factory=Header)
    joint_names: _Strings = field(default_factory=list)
    interface_values: _SeqInterfaceValue = field(default_factory=list)


@dataclass
class KeyValue(Message, typename=dds_type_name("diagnostic_msgs/msg/KeyValue")):
    """``diagnostic_msgs/msg/KeyValue``."""

    key: str = ""
    value: str = ""


if TYPE_CHECKING:
    _SeqKeyValue = list[KeyValue]
else:
    _SeqKeyValue = sequence[KeyValue]


@dataclass
class DiagnosticStatus(Message, typename=dds_type_name("diagnostic_msgs/msg/DiagnosticStatus")):
    """``diagnostic_msgs/msg/DiagnosticStatus``; ``level`` is a byte
    (:data:`LEVEL_OK` ... :data:`LEVEL_STALE`)."""

    level: byte = LEVEL_OK
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: _SeqKeyValue = field(default_factory=list)


if TYPE_CHECKING:
    _SeqDiagnosticStatus = list[DiagnosticStatus]
else:
    _SeqDiagnosticStatus = sequence[DiagnosticStatus]


@dataclass
class DiagnosticArray(Message, typename=dds_type_name("diagnostic_msgs/msg/DiagnosticArray")):
    """``diagnostic_msgs/msg/DiagnosticArray``."""

    header: Header = field(default_factory=Header)
    status: _SeqDiagnosticStatus = field(default_factory=list)


def _zero_gid() -> bytes:
    return bytes(16)


@dataclass
class Gid(Message, typename=dds_type_name("rmw_dds_common/msg/Gid")):
    """``rmw_dds_common/msg/Gid``: a DDS entity's 16-byte GUID (see the
    module's note on ``char``)."""

    data: _Gid16 = field(default_factory=_zero_gid)

    @classmethod
    def of(cls, guid: bytes) -> "Gid":
        """The Gid of a 16-byte GUID."""
        if len(guid) != 16:
            raise ValueError(f"expected a 16-byte GUID, found {len(guid)} bytes")
        return cls(bytes(guid))


if TYPE_CHECKING:
    _SeqGid = list[Gid]
else:
    _SeqGid = sequence[Gid]


@dataclass
class NodeEntitiesInfo(Message, typename=dds_type_name("rmw_dds_common/msg/NodeEntitiesInfo")):
    """``rmw_dds_common/msg/NodeEntitiesInfo``: a node and its readers' and
    writers' GUIDs."""

    node_namespace: _Name256 = "/"
    node_name: _Name256 = ""
    reader_gid_seq: _SeqGid = field(default_factory=list)
    writer_gid_seq: _SeqGid = field(default_factory=list)


if TYPE_CHECKING:
    _SeqNodeEntitiesInfo = list[NodeEntitiesInfo]
else:
    _SeqNodeEntitiesInfo = sequence[NodeEntitiesInfo]


@dataclass
class ParticipantEntitiesInfo(Message,
                              typename=dds_type_name("rmw_dds_common/msg/ParticipantEntitiesInfo")):
    """``rmw_dds_common/msg/ParticipantEntitiesInfo``: what ``ros_discovery_info``
    carries: a participant's GUID and its nodes."""

    gid: Gid = field(default_factory=Gid)
    node_entities_info_seq: _SeqNodeEntitiesInfo = field(default_factory=list)


ROS_TYPE: dict[type[Message], str] = {
    Time: "builtin_interfaces/msg/Time",
    Header: "std_msgs/msg/Header",
    JointState: "sensor_msgs/msg/JointState",
    InterfaceValue: "control_msgs/msg/InterfaceValue",
    DynamicJointState: "control_msgs/msg/DynamicJointState",
    KeyValue: "diagnostic_msgs/msg/KeyValue",
    DiagnosticStatus: "diagnostic_msgs/msg/DiagnosticStatus",
    DiagnosticArray: "diagnostic_msgs/msg/DiagnosticArray",
    Gid: "rmw_dds_common/msg/Gid",
    NodeEntitiesInfo: "rmw_dds_common/msg/NodeEntitiesInfo",
    ParticipantEntitiesInfo: "rmw_dds_common/msg/ParticipantEntitiesInfo",
}
"""Each message class -> its ROS type name (``pkg/msg/Type``)."""


def time_of_ns(unix_ns: int) -> Time:
    """A ``Time`` of nanoseconds since the Unix epoch (before it: 0)."""
    if unix_ns <= 0:
        return Time(0, 0)
    sec, nanosec = divmod(unix_ns, 1_000_000_000)
    return Time(min(sec, 2**31 - 1), nanosec)
