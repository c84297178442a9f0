"""Golden bytes: every message canplug puts on DDS serializes, byte for byte,
as rosbags' CDR serializer serializes the same message from the official
ROS 2 Jazzy definitions (control_msgs registered from its .msg text): XCDR1,
little-endian, with the 4-byte encapsulation header. And back: rosbags'
bytes deserialize into the same values here."""

from __future__ import annotations

import math
from typing import Any

import pytest

pytest.importorskip("cyclonedds", reason="the ros2 extra (cyclonedds) is not installed")
typesys = pytest.importorskip("rosbags.typesys", reason="rosbags (the independent CDR serializer) "
                                                        "is not installed")
np = pytest.importorskip("numpy", reason="rosbags' arrays need numpy")

from canplug.ros2 import messages as m  # noqa: E402
from canplug.ros2.msgdefs import MESSAGE_DEFINITIONS, dds_type_name  # noqa: E402

NAN = float("nan")


@pytest.fixture(scope="module")
def store() -> Any:
    """rosbags' Jazzy typestore with control_msgs registered from its .msg text."""
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    extra: dict[str, Any] = {}
    for name in ("control_msgs/msg/InterfaceValue", "control_msgs/msg/DynamicJointState"):
        extra.update(typesys.get_types_from_msg(MESSAGE_DEFINITIONS[name], name))
    store.register(extra)
    return store


def _theirs(store: Any, ours: Any) -> Any:
    """The same message built from rosbags' classes."""
    name = m.ROS_TYPE[type(ours)]
    cls = store.types[name]
    values = []
    for field, (_, desc) in zip(vars(ours), store.fielddefs[name][1]):
        value = getattr(ours, field)
        values.append(_convert(store, value, desc))
    return cls(*values)


def _convert(store: Any, value: Any, desc: Any) -> Any:
    kind, inner = desc
    if kind.name == "NAME":
        return _theirs(store, value)
    if kind.name in ("SEQUENCE", "ARRAY"):
        sub = inner[0]
        if isinstance(value, bytes):
            return np.frombuffer(value, dtype=np.uint8).copy()
        if sub[0].name == "BASE" and sub[1][0] != "string":
            dtype = {"float64": np.float64, "char": np.uint8, "uint8": np.uint8}[sub[1][0]]
            return np.array(value, dtype=dtype)
        return [_convert(store, v, sub) for v in value]
    return value


def _stamp() -> m.Header:
    return m.Header(m.Time(1_726_000_000, 123_456_789), "base_link")


SAMPLES: dict[str, Any] = {
    "Time": m.Time(-3, 999_999_999),
    "Header": _stamp(),
    "JointState": m.JointState(_stamp(), ["j1", "shoulder_pitch", "j"], [0.25, -1.5, NAN],
                               [1.0, 2.0, 3.0], []),
    "JointState_empty": m.JointState(),
    "InterfaceValue": m.InterfaceValue(["position", "temperature"], [0.5, 31.25]),
    "DynamicJointState": m.DynamicJointState(
        _stamp(), ["j1", "m1", "m2"],
        [m.InterfaceValue(["position", "velocity", "effort"], [0.1, -0.2, NAN]),
         m.InterfaceValue(["temperature", "error_code"], [25.0, 0.0]),
         m.InterfaceValue([], [])]),
    "KeyValue": m.KeyValue("feedback_age_ms", "0.7"),
    "DiagnosticStatus": m.DiagnosticStatus(m.LEVEL_STALE, "canplug: m1", "lost: no feedback yet",
                                           "cubemars_ak80_9 node 1 on bus arm",
                                           [m.KeyValue("rx", "0"), m.KeyValue("bus", "arm")]),
    "DiagnosticArray": m.DiagnosticArray(_stamp(), [
        m.DiagnosticStatus(m.LEVEL_OK, "a", "ok", "x", []),
        m.DiagnosticStatus(m.LEVEL_ERROR, "bb", "fault: over-current", "y", [m.KeyValue("k", "v")])]),
    "Gid": m.Gid.of(bytes(range(240, 256))),
    "NodeEntitiesInfo": m.NodeEntitiesInfo("/arm", "canplug", [m.Gid.of(bytes(range(16)))],
                                           [m.Gid.of(bytes([255] * 16)), m.Gid.of(bytes(16))]),
    "ParticipantEntitiesInfo": m.ParticipantEntitiesInfo(
        m.Gid.of(bytes(range(100, 116))),
        [m.NodeEntitiesInfo("/", "canplug", [], [m.Gid.of(bytes(range(16)))])]),
}


def test_every_message_class_is_sampled() -> None:
    assert {type(s) for s in SAMPLES.values()} == set(m.ROS_TYPE)


def test_type_names_are_ros2s() -> None:
    for cls, name in m.ROS_TYPE.items():
        assert cls.__idl_typename__ == dds_type_name(name) == {  # type: ignore[attr-defined]
            "JointState": "sensor_msgs::msg::dds_::JointState_",
            "Time": "builtin_interfaces::msg::dds_::Time_",
            "Header": "std_msgs::msg::dds_::Header_",
            "DynamicJointState": "control_msgs::msg::dds_::DynamicJointState_",
            "InterfaceValue": "control_msgs::msg::dds_::InterfaceValue_",
            "DiagnosticArray": "diagnostic_msgs::msg::dds_::DiagnosticArray_",
            "DiagnosticStatus": "diagnostic_msgs::msg::dds_::DiagnosticStatus_",
            "KeyValue": "diagnostic_msgs::msg::dds_::KeyValue_",
            "ParticipantEntitiesInfo": "rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_",
            "NodeEntitiesInfo": "rmw_dds_common::msg::dds_::NodeEntitiesInfo_",
            "Gid": "rmw_dds_common::msg::dds_::Gid_",
        }[cls.__name__]


@pytest.mark.parametrize("key", sorted(SAMPLES))
def test_golden_bytes_against_rosbags(store: Any, key: str) -> None:
    ours = SAMPLES[key]
    name = m.ROS_TYPE[type(ours)]
    expected = bytes(store.serialize_cdr(_theirs(store, ours), name))
    assert expected[:4] == b"\x00\x01\x00\x00"  # CDR little-endian, XCDR1 (final types)
    assert ours.serialize() == expected


@pytest.mark.parametrize("key", sorted(SAMPLES))
def test_rosbags_bytes_deserialize_here(store: Any, key: str) -> None:
    ours = SAMPLES[key]
    name = m.ROS_TYPE[type(ours)]
    back = type(ours).deserialize(bytes(store.serialize_cdr(_theirs(store, ours), name)))
    assert _same(back, ours)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in vars(b))
    return bool(a == b)


def test_time_of_ns() -> None:
    assert m.time_of_ns(1_500_000_000_250_000_000) == m.Time(1_500_000_000, 250_000_000)
    assert m.time_of_ns(-5) == m.Time(0, 0)
    with pytest.raises(ValueError, match="16-byte GUID"):
        m.Gid.of(b"short")


# ---- the fast encoders of the per-cycle messages (canplug.ros2.cdr) ------------------------

@pytest.mark.parametrize("names", [[], ["j1"], ["j1", "shoulder_pitch", "j"], ["gelenk_ü", "ab"]])
def test_joint_state_encoder_is_the_same_bytes(store: Any, names: list[str]) -> None:
    from canplug.ros2.cdr import JointStateEncoder

    n = len(names)
    position, velocity, effort = [0.5 * i - 1 for i in range(n)], [NAN] * n, [1e-9 * i for i in range(n)]
    fast = JointStateEncoder(names).encode(1_726_000_000, 999, position, velocity, effort)
    message = m.JointState(m.Header(m.Time(1_726_000_000, 999), ""), names, position, velocity, effort)
    assert fast == message.serialize()
    assert fast == bytes(store.serialize_cdr(_theirs(store, message), "sensor_msgs/msg/JointState"))


def test_dynamic_joint_state_encoder_is_the_same_bytes(store: Any) -> None:
    from canplug.ros2.cdr import DynamicJointStateEncoder

    groups = [("j1", ["position", "velocity", "effort"]), ("m1", ["temperature", "error_code"]),
              ("board", []), ("imu", ["ax"])]
    values = [[0.1, -0.2, NAN], [25.0, 3.0], [], [9.81]]
    fast = DynamicJointStateEncoder(groups).encode(5, 6, values)
    message = m.DynamicJointState(m.Header(m.Time(5, 6), ""), [g for g, _ in groups],
                                  [m.InterfaceValue(list(i), v) for (_, i), v in zip(groups, values)])
    assert fast == message.serialize()
    assert fast == bytes(store.serialize_cdr(_theirs(store, message),
                                             "control_msgs/msg/DynamicJointState"))


def test_diagnostic_array_encoder_is_the_same_bytes(store: Any) -> None:
    from canplug.ros2.diagnostics import diagnostic_array_cdr

    for key in ("DiagnosticArray",):
        array = SAMPLES[key]
        assert diagnostic_array_cdr(array) == array.serialize()
    odd = m.DiagnosticArray(m.Header(m.Time(7, 8), "frame"), [
        m.DiagnosticStatus(m.LEVEL_WARN, "canplug: m1", "stale: newest feedback 21.3 ms old",
                           "cubemars_ak80_9 node 1 on bus arm", [m.KeyValue("x", "yz")] * 3),
        m.DiagnosticStatus(m.LEVEL_OK, "b", "", "", []),
        m.DiagnosticStatus(m.LEVEL_STALE, "température", "ü", "c", [m.KeyValue("", "")])])
    fast = diagnostic_array_cdr(odd)
    assert fast == odd.serialize()
    assert fast == bytes(store.serialize_cdr(_theirs(store, odd), "diagnostic_msgs/msg/DiagnosticArray"))


# ---- reading commands (canplug.ros2.cdr.decode_joint_state) ----------------------------------

def test_joint_states_decode_as_rosbags_wrote_them(store: Any) -> None:
    from canplug.ros2.cdr import decode_joint_state

    for key in ("JointState", "JointState_empty"):
        message = SAMPLES[key]
        data = bytes(store.serialize_cdr(_theirs(store, message), "sensor_msgs/msg/JointState"))
        sec, nanosec, frame_id, names, position, velocity, effort = decode_joint_state(data)
        assert (sec, nanosec, frame_id) == (message.header.stamp.sec, message.header.stamp.nanosec,
                                            message.header.frame_id)
        assert names == message.name and velocity == message.velocity and effort == message.effort
        assert _same(position, message.position)
    # big-endian too (another machine's byte order)
    message = SAMPLES["JointState"]
    data = bytes(store.serialize_cdr(_theirs(store, message), "sensor_msgs/msg/JointState",
                                     little_endian=False))
    assert data[:2] == b"\x00\x00"
    assert decode_joint_state(data)[3:5][0] == message.name
    # and the reader's type gives a JointState
    back = m.JointStateReading.deserialize(message.serialize())
    assert isinstance(back, m.JointState) and _same(back, message)


@pytest.mark.parametrize(("data", "why"), [
    (b"", "encapsulation header"),
    (b"\x00\x07\x00\x00" + bytes(40), "encapsulation header"),
    (b"\x00\x01\x00\x00\x01\x00", "header.stamp"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x05\x00\x00\x00ab", "header.frame_id"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00x", "NUL-terminated"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00\x00\x00\x00\x00\xff\xff\xff\x7f",
     "do not fit"),
])
def test_bytes_that_are_not_a_joint_state(data: bytes, why: str) -> None:
    from canplug.ros2.cdr import decode_joint_state

    with pytest.raises(ValueError, match=why):
        decode_joint_state(data)
    sample = m.JointStateReading.deserialize(data)
    assert isinstance(sample, m.MalformedSample) and why in sample.error
