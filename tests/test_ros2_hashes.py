"""REP 2016 type hashes (RIHS01) of every message canplug speaks, checked two
independent ways: against hashes published for ROS 2 Jazzy (generated
rosidl code and projects that check their own against Jazzy), and against
rosbags' own implementation over its own copy of the official definitions.
No DDS needed."""

from __future__ import annotations

import json

import pytest

from canplug.ros2.msgdefs import (
    MESSAGE_DEFINITIONS,
    dds_type_name,
    dependencies,
    full_definition,
    parse_msg,
    type_description,
    type_hash,
)

# Hashes published for Jazzy, not computed here:
# - sensor_msgs/JointState, std_msgs/Header, builtin_interfaces/Time, the three
#   diagnostic_msgs types: listed by several projects that check against
#   Jazzy's generated code (e.g. zenoh key expressions captured from a Jazzy
#   robot: ".../sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3...");
# - control_msgs/DynamicJointState: the TYPE_HASH bytes of rosidl_generator_c's
#   dynamic_joint_state__struct.h as shipped by micro-ROS (0x18, 0x02, 0x4c, ...).
PUBLISHED = {
    "builtin_interfaces/msg/Time":
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "std_msgs/msg/Header":
        "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "diagnostic_msgs/msg/KeyValue":
        "RIHS01_d68081eaa540288c5440753baecef0c4e16e81a5f78ad68902ded5100413bb42",
    "diagnostic_msgs/msg/DiagnosticStatus":
        "RIHS01_b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8a7d2724ed47bf0e4",
    "diagnostic_msgs/msg/DiagnosticArray":
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "control_msgs/msg/DynamicJointState":
        "RIHS01_18024c98a62697680f581108eeed40b28fb4542fa0ac5a8e36f56c62b6813d26",
}


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_hash_is_the_published_jazzy_one(name: str) -> None:
    assert type_hash(name) == PUBLISHED[name]


@pytest.fixture(scope="module")
def typestore():  # type: ignore[no-untyped-def]
    """rosbags' Jazzy store, with control_msgs registered from the .msg text."""
    typesys = pytest.importorskip("rosbags.typesys", reason="rosbags (the second, independent "
                                                            "hash implementation) is not installed")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    extra = {}
    for name in ("control_msgs/msg/InterfaceValue", "control_msgs/msg/DynamicJointState"):
        extra.update(typesys.get_types_from_msg(MESSAGE_DEFINITIONS[name], name))
    # ros2_socketcan's messages, as their packages have them (ros_canopen's can_msgs/msg/Frame.msg,
    # ros2_socketcan_msgs/msg/FdFrame.msg): not canplug's copies, so the field check means something
    for name, text in (("can_msgs/msg/Frame", "std_msgs/Header header\nuint32 id\nbool is_rtr\n"
                                              "bool is_extended\nbool is_error\nuint8 dlc\n"
                                              "uint8[8] data\n"),
                       ("ros2_socketcan_msgs/msg/FdFrame", "std_msgs/Header header\nuint32 id\n"
                                                           "bool is_extended\nbool is_error\n"
                                                           "uint8 len\nuint8[<=64] data\n")):
        extra.update(typesys.get_types_from_msg(text, name))
    store.register(extra)
    return store


@pytest.mark.parametrize("name", sorted(MESSAGE_DEFINITIONS))
def test_hash_agrees_with_rosbags(typestore, name: str) -> None:  # type: ignore[no-untyped-def]
    # rmw_dds_common's three and control_msgs/InterfaceValue have no published
    # value we could find: these two implementations are their check
    assert type_hash(name) == typestore.hash_rihs01(name)


def test_fields_agree_with_rosbags_jazzy_definitions(typestore) -> None:  # type: ignore[no-untyped-def]
    """Our .msg texts hold the official field names in the official order."""
    for name in MESSAGE_DEFINITIONS:
        ours = [f.name for f in parse_msg(name, MESSAGE_DEFINITIONS[name]).fields]
        theirs = [field for field, _ in typestore.fielddefs[name][1]]
        assert ours == theirs, name


def test_type_description_layout() -> None:
    description = type_description("sensor_msgs/msg/JointState")
    assert list(description) == ["type_description", "referenced_type_descriptions"]
    assert [r["type_name"] for r in description["referenced_type_descriptions"]] == [
        "builtin_interfaces/msg/Time", "std_msgs/msg/Header"]
    fields = {f["name"]: f["type"] for f in description["type_description"]["fields"]}
    assert fields["header"] == {"type_id": 1, "capacity": 0, "string_capacity": 0,
                                "nested_type_name": "std_msgs/msg/Header"}
    assert fields["name"]["type_id"] == 17 + 144  # unbounded sequence of string
    assert fields["position"]["type_id"] == 11 + 144  # of double
    status = {f["name"]: f["type"] for f in
              type_description("diagnostic_msgs/msg/DiagnosticStatus")["type_description"]["fields"]}
    assert status["level"]["type_id"] == 16  # byte (octet), not uint8
    info = {f["name"]: f["type"] for f in
            type_description("rmw_dds_common/msg/NodeEntitiesInfo")["type_description"]["fields"]}
    assert info["node_name"] == {"type_id": 21, "capacity": 0, "string_capacity": 256,
                                 "nested_type_name": ""}
    gid = type_description("rmw_dds_common/msg/Gid")["type_description"]["fields"][0]["type"]
    assert gid == {"type_id": 13 + 48, "capacity": 16, "string_capacity": 0, "nested_type_name": ""}
    json.dumps(description)  # JSON as it is hashed


def test_parser_reads_the_msg_forms() -> None:
    msg = parse_msg("pkg/msg/T", "# a comment\nint32 A=1\nstring<=5 s  # trailing\n"
                                 "float64[3] a\nuint8[<=4] b\nOther[] c\nother_pkg/Thing d 7\n")
    assert [(f.name, f.base, f.kind, f.size, f.string_capacity) for f in msg.fields] == [
        ("s", "string", "single", 0, 5), ("a", "float64", "array", 3, 0),
        ("b", "uint8", "bounded", 4, 0), ("c", "pkg/msg/Other", "sequence", 0, 0),
        ("d", "other_pkg/msg/Thing", "single", 0, 0)]
    with pytest.raises(ValueError, match="line 1"):
        parse_msg("pkg/msg/T", "float64[x] y\n")


def test_names_and_full_definitions() -> None:
    assert dds_type_name("sensor_msgs/msg/JointState") == "sensor_msgs::msg::dds_::JointState_"
    assert dependencies("control_msgs/msg/DynamicJointState") == [
        "builtin_interfaces/msg/Time", "control_msgs/msg/InterfaceValue", "std_msgs/msg/Header"]
    text = full_definition("sensor_msgs/msg/JointState")
    assert text.startswith("std_msgs/Header header\nstring[] name\n")
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in text
