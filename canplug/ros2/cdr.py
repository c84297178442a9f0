"""Fast CDR encoders of the messages canplug sends every cycle.

Cyclone's Python binding serializes an IDL struct field by field in Python
(100 µs for a 4-joint JointState on this machine under load); the control
loop cannot spend that every cycle. What changes from cycle to cycle in a
JointState or a DynamicJointState is only the stamp and the doubles: the
names, and so every offset, stay. :class:`Layout` lays a message out once
as constant bytes and runs of doubles, and packs a cycle's values with one
``struct`` call (a few µs).

:func:`decode_joint_state` reads a JointState the other way (the commands),
both byte orders, every length checked against the sample's size.

The bytes are the whole serialized sample: the 4-byte encapsulation header
(CDR little-endian), then XCDR1 with its alignment (a ``uint32`` on 4, a
``double`` on 8, counted from after the header), exactly as
:meth:`IdlStruct.serialize` and rosbags give them (tested), so a rosbag2
writer can store them as they are. No DDS here: the standard library only.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")

__all__ = ["ENCAPSULATION", "Layout", "JointStateEncoder", "DynamicJointStateEncoder",
           "Status", "encode_diagnostic_array", "DecodedJointState", "decode_joint_state",
           "FrameEncoder"]

ENCAPSULATION = b"\x00\x01\x00\x00"
"""CDR little-endian (the representation identifier), options 0."""


class Layout:
    """A message laid out as constant bytes and runs of doubles, after a
    leading ``builtin_interfaces/Time`` (the header's stamp, at offset 0).

    Build it with :meth:`string`, :meth:`strings`, :meth:`u32` and
    :meth:`doubles` in field order, then :meth:`pack` each sample's stamp
    and runs (one sequence of floats per :meth:`doubles`, of that length)."""

    def __init__(self) -> None:
        self._format = ["<4siI"]  # the encapsulation, then the stamp's sec and nanosec
        self._consts: list[bytes] = []  # the constant bytes before each run, and the last
        self._pending = bytearray()
        self._offset = 8  # XCDR offsets count from after the encapsulation header
        self.runs: list[int] = []
        """The length of each run of doubles."""
        self._struct: struct.Struct | None = None

    def _raw(self, data: bytes) -> None:
        self._pending += data
        self._offset += len(data)

    def _align(self, size: int) -> None:
        self._raw(b"\0" * (-self._offset % size))

    def u32(self, value: int) -> None:
        """A ``uint32`` (a sequence's length, ...)."""
        self._align(4)
        self._raw(struct.pack("<I", value))

    def string(self, text: str) -> None:
        """A ``string``: its length with the terminating NUL, the UTF-8 bytes, NUL."""
        data = text.encode("utf-8")
        self.u32(len(data) + 1)
        self._raw(data + b"\0")

    def strings(self, texts: Sequence[str]) -> None:
        """A ``string[]``."""
        self.u32(len(texts))
        for text in texts:
            self.string(text)

    def doubles(self, count: int) -> None:
        """A ``float64[]`` of ``count`` values, given at :meth:`pack`."""
        self.u32(count)
        if count:
            self._align(8)
            self._flush()
            self._format.append(f"{count}d")
            self._offset += 8 * count
        self.runs.append(count)

    def _flush(self) -> None:
        self._format.append(f"{len(self._pending)}s")
        self._consts.append(bytes(self._pending))
        self._pending = bytearray()

    def finish(self) -> None:
        """No more fields (:meth:`pack` finishes on its own when needed)."""
        if self._struct is None:
            self._flush()
            self._struct = struct.Struct("".join(self._format))
            self._nonempty = [i for i, n in enumerate(self.runs) if n]

    def pack(self, sec: int, nanosec: int, runs: Sequence[Sequence[float]]) -> bytes:
        """The whole sample for this stamp and these runs of doubles."""
        if self._struct is None:
            self.finish()
        assert self._struct is not None
        consts = self._consts
        args: list[object] = [ENCAPSULATION, sec, nanosec, consts[0]]
        for index, run in enumerate(self._nonempty, 1):
            args.extend(runs[run])
            args.append(consts[index])
        return self._struct.pack(*args)


class JointStateEncoder:
    """``sensor_msgs/JointState`` for a fixed list of names: each of
    position, velocity and effort as long as ``names``."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.names = tuple(names)
        layout = Layout()
        layout.string(frame_id)
        layout.strings(self.names)
        for _ in range(3):
            layout.doubles(len(self.names))
        layout.finish()
        self._layout = layout

    def encode(self, sec: int, nanosec: int, position: Sequence[float], velocity: Sequence[float],
               effort: Sequence[float]) -> bytes:
        """One JointState's bytes."""
        return self._layout.pack(sec, nanosec, (position, velocity, effort))


class DynamicJointStateEncoder:
    """``control_msgs/DynamicJointState`` for fixed groups: each a name and
    its interface names, the values given per sample."""

    def __init__(self, groups: Sequence[tuple[str, Sequence[str]]], frame_id: str = "") -> None:
        self.groups = tuple((name, tuple(interfaces)) for name, interfaces in groups)
        layout = Layout()
        layout.string(frame_id)
        layout.strings([name for name, _ in self.groups])
        layout.u32(len(self.groups))
        for _, interfaces in self.groups:
            layout.strings(interfaces)
            layout.doubles(len(interfaces))
        layout.finish()
        self._layout = layout

    def encode(self, sec: int, nanosec: int, values: Sequence[Sequence[float]]) -> bytes:
        """One DynamicJointState's bytes: ``values`` per group, in order."""
        return self._layout.pack(sec, nanosec, values)


Status = tuple[int, str, str, str, Sequence[tuple[str, str]]]
"""A ``diagnostic_msgs/DiagnosticStatus``: level, name, message, hardware
id, and its key-value pairs."""


def encode_diagnostic_array(sec: int, nanosec: int, frame_id: str,
                            statuses: Sequence[Status]) -> bytes:
    """One ``diagnostic_msgs/DiagnosticArray``'s bytes (strings throughout:
    laid out anew each time, in one pass; ~25 times the binding's speed)."""
    buf = bytearray(ENCAPSULATION)
    u32 = _U32.pack

    def string(text: str) -> None:
        data = text.encode("utf-8")
        buf.extend(b"\0" * (-(len(buf) - 4) % 4))
        buf.extend(u32(len(data) + 1))
        buf.extend(data)
        buf.append(0)

    def count(value: int) -> None:
        buf.extend(b"\0" * (-(len(buf) - 4) % 4))
        buf.extend(u32(value))

    buf.extend(_STAMP.pack(sec, nanosec))
    string(frame_id)
    count(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        buf.append(level)  # an octet: a struct aligns as its first member, here on 1
        string(name)
        string(message)
        string(hardware_id)
        count(len(values))
        for key, value in values:
            string(key)
            string(value)
    return bytes(buf)


DecodedJointState = tuple[int, int, str, list[str], list[float], list[float], list[float]]
"""A JointState as (sec, nanosec, frame_id, name, position, velocity, effort)."""


def decode_joint_state(data: bytes) -> DecodedJointState:
    """A serialized ``sensor_msgs/JointState`` (encapsulation header first,
    CDR little- or big-endian). :class:`ValueError` saying what is wrong for
    bytes that are not one."""
    size = len(data)
    if size < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"expected a CDR encapsulation header, found {data[:4].hex() or 'nothing'}")
    order = "<" if data[1] == 1 else ">"
    u32 = struct.Struct(order + "I").unpack_from
    offset = 4

    def aligned(size_of: int) -> int:
        return offset + (-(offset - 4) % size_of)

    def count(what: str, width: int) -> int:
        nonlocal offset
        offset = aligned(4)
        if offset + 4 > size:
            raise ValueError(f"{what}: the sample ends at byte {size}")
        (value,) = u32(data, offset)
        offset += 4
        if value * width > size - offset:
            raise ValueError(f"{what}: {value} items do not fit in the {size - offset} bytes left")
        return int(value)

    def string(what: str) -> str:
        nonlocal offset
        length = count(what, 1)
        if length == 0 or data[offset + length - 1] != 0:
            raise ValueError(f"{what}: expected a NUL-terminated string")
        text = data[offset:offset + length - 1].decode("utf-8")
        offset += length
        return text

    if size < 12:
        raise ValueError(f"header.stamp: the sample ends at byte {size}")
    sec, nanosec = struct.unpack_from(order + "iI", data, 4)
    offset = 12
    frame_id = string("header.frame_id")
    names = [string(f"name[{i}]") for i in range(count("name", 4))]
    arrays: list[list[float]] = []
    for field in ("position", "velocity", "effort"):
        items = count(field, 8)
        if items:
            offset = aligned(8)
            if offset + 8 * items > size:
                raise ValueError(f"{field}: {items} doubles do not fit in the sample")
            arrays.append(list(struct.unpack_from(f"{order}{items}d", data, offset)))
            offset += 8 * items
        else:
            arrays.append([])
    return sec, nanosec, frame_id, names, arrays[0], arrays[1], arrays[2]


class FrameEncoder:
    """``can_msgs/msg/Frame`` and ``ros2_socketcan_msgs/msg/FdFrame`` (what
    ros2_socketcan publishes on ``from_can_bus`` and ``from_can_bus_fd``),
    with a fixed ``header.frame_id`` (ros2_socketcan's is ``"can"``)."""

    def __init__(self, frame_id: str = "can") -> None:
        name = frame_id.encode("utf-8") + b"\0"
        pad = b"\0" * (-len(name) % 4)
        # stamp (8) + frame_id's length (4) + its bytes, padded: then the uint32 id is aligned
        self._name = struct.pack("<I", len(name)) + name + pad
        self._classic = struct.Struct(f"<4siI{len(self._name)}sI???B8s")
        self._fd_head = struct.Struct(f"<4siI{len(self._name)}sI??B")

    def classic(self, sec: int, nanosec: int, ident: int, remote: bool, extended: bool,
                error: bool, dlc: int, data: bytes) -> bytes:
        """One ``can_msgs/msg/Frame``: ``data`` padded with zeros to its 8 bytes."""
        return self._classic.pack(ENCAPSULATION, sec, nanosec, self._name, ident, remote, extended,
                                  error, dlc, bytes(data[:8]))

    def fd(self, sec: int, nanosec: int, ident: int, extended: bool, error: bool,
           data: bytes) -> bytes:
        """One ``ros2_socketcan_msgs/msg/FdFrame`` (``len`` the data's length, up to 64)."""
        payload = bytes(data[:64])
        head = self._fd_head.pack(ENCAPSULATION, sec, nanosec, self._name, ident, extended, error,
                                  len(payload))
        # the uint8[<=64]'s length is a uint32: aligned on 4 from after the encapsulation
        head += b"\0" * (-(len(head) - 4) % 4)
        return head + struct.pack("<I", len(payload)) + payload
