"""rosbag2 bags (``canplug run --bag``, ``canplug bag LOG CONFIG DIR``), read
back by two outside readers: rosbags' ``Reader`` (with its typestore's
deserializer) and the ``mcap`` package's reader. Both must agree with the
run's frame counters, with its snapshots at the same instants, and with the
official message definitions."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import yaml

rosbags = pytest.importorskip("rosbags.rosbag2", reason="rosbags (the bag extra) is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="the mcap package is not installed")

from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from canplug.ros2_spec import Ros2Config  # noqa: E402
from canplug.ros2.plan import resolve_topics  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

# The official texts, copied from their packages (not from canplug): can_msgs/msg/Frame.msg of
# ros-industrial/ros_canopen (what ros2_socketcan publishes), control_msgs' InterfaceValue.msg and
# DynamicJointState.msg of ros-controls/control_msgs, comments left out.
OFFICIAL = {
    "can_msgs/msg/Frame": "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\n"
                          "bool is_error\nuint8 dlc\nuint8[8] data\n",
    "control_msgs/msg/InterfaceValue": "string[] interface_names\nfloat64[] values\n",
    "control_msgs/msg/DynamicJointState": "std_msgs/Header header\nstring[] joint_names\n"
                                          "InterfaceValue[] interface_values\n",
}
# Jazzy's published type hashes (generated rosidl code; see tests/test_ros2_hashes.py)
JAZZY_HASHES = {
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "diagnostic_msgs/msg/DiagnosticArray":
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "control_msgs/msg/DynamicJointState":
        "RIHS01_18024c98a62697680f581108eeed40b28fb4542fa0ac5a8e36f56c62b6813d26",
}


@pytest.fixture(scope="module")
def typestore() -> Any:
    """rosbags' own Jazzy definitions, plus the official texts of the types it lacks."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in OFFICIAL.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _canplug(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=180)


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]], Path]:
    """arm4 run for 1.5 s with --bag (MCAP) and --record, its JSON snapshots."""
    work = tmp_path_factory.mktemp("arm_bag")
    result = _canplug("run", str(EXAMPLES / "arm4.yaml"), "--duration", "1.5", "--json",
                      "--bag", "bag", "--record", "run.blf", cwd=work)
    assert result.returncode == 0, result.stderr
    snapshots = [json.loads(line) for line in result.stdout.splitlines()]
    return work / "bag", snapshots, work / "run.blf"


def _rosbags_messages(path: Path, store: Any) -> dict[str, list[tuple[int, Any, bytes]]]:
    """topic -> [(log time ns, deserialized, raw bytes)], by rosbags."""
    out: dict[str, list[tuple[int, Any, bytes]]] = {}
    with Reader(path) as reader:
        for connection, timestamp, raw in reader.messages():
            out.setdefault(connection.topic, []).append(
                (timestamp, store.deserialize_cdr(raw, connection.msgtype), bytes(raw)))
    return out


def _mcap_messages(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], dict[str, Any]]:
    """topic -> [(log time ns, raw bytes)] and topic -> schema, by the mcap package."""
    files = sorted(path.glob("*.mcap"))
    assert len(files) == 1, files
    out: dict[str, list[tuple[int, bytes]]] = {}
    schemas: dict[str, Any] = {}
    with files[0].open("rb") as stream:
        reader = mcap_reader.make_reader(stream)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
            schemas[channel.topic] = (schema, channel)
    return out, schemas


def test_the_bag_has_the_bridges_topics_and_the_official_definitions(arm_run: Any,
                                                                     typestore: Any) -> None:
    path, _, _ = arm_run
    topics = resolve_topics(Ros2Config())  # the ROS 2 bridge's names
    expected = {topics["joint_states_topic"]: "sensor_msgs/msg/JointState",
                topics["dynamic_joint_states_topic"]: "control_msgs/msg/DynamicJointState",
                topics["diagnostics_topic"]: "diagnostic_msgs/msg/DiagnosticArray",
                "/from_can_bus": "can_msgs/msg/Frame", "/to_can_bus": "can_msgs/msg/Frame"}
    assert expected["/robot_joint_states"] == "sensor_msgs/msg/JointState"
    with Reader(path) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == expected
        for connection in reader.connections:
            # the stored definition parses to the official type's fields
            stored = get_types_from_msg(connection.msgdef.data, connection.msgtype)
            official = typestore.fielddefs[connection.msgtype]
            assert stored[connection.msgtype] == official, connection.msgtype
            assert connection.msgdef.format.name == "MSG"
            digest = connection.digest
            assert digest == JAZZY_HASHES.get(connection.msgtype,
                                              typestore.hash_rihs01(connection.msgtype)), \
                connection.msgtype
    _, schemas = _mcap_messages(path)
    for topic, msgtype in expected.items():
        schema, channel = schemas[topic]
        assert (schema.name, schema.encoding, channel.message_encoding) == (msgtype, "ros2msg", "cdr")
        text = schema.data.decode()
        assert text.startswith(OFFICIAL.get(msgtype, "").rstrip("\n")), msgtype
    metadata = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert (metadata["version"], metadata["storage_identifier"]) == (9, "mcap")
    counted = {t["topic_metadata"]["name"]: t["message_count"]
               for t in metadata["topics_with_message_count"]}
    with Reader(path) as reader:
        assert counted == {c.topic: c.msgcount for c in reader.connections}


def test_both_readers_agree_with_the_runs_frame_counters(arm_run: Any, typestore: Any) -> None:
    path, snapshots, _ = arm_run
    final = snapshots[-1]
    assert final["lifecycle"] == "finalized"
    bus = final["buses"]["arm"]
    by_rosbags = _rosbags_messages(path, typestore)
    by_mcap, _ = _mcap_messages(path)
    assert len(by_rosbags["/from_can_bus"]) == bus["rx"] > 500
    assert len(by_rosbags["/to_can_bus"]) == bus["tx"] > 500
    assert {t: len(m) for t, m in by_mcap.items()} == {t: len(m) for t, m in by_rosbags.items()}
    for topic, messages in by_rosbags.items():  # the same bytes, in the same order
        assert [(t, raw) for t, _, raw in messages] == by_mcap[topic], topic
    # each device's frames: its command id out, its replies (node id in byte 0) in
    sent = Counter(m.id for _, m, _ in by_rosbags["/to_can_bus"])
    received = Counter(m.data[0] for _, m, _ in by_rosbags["/from_can_bus"])
    for name, device in final["devices"].items():
        node = device["node_id"]
        # a device's tx counts its cycles' frames; activate() and the shutdown sent one each more
        assert sent[node] == device["tx"] + 2, name
        assert received[node] == device["rx"] + final["devices"][name]["streams"]["reply"]["coalesced"]
    for stamp, frame, _ in by_rosbags["/from_can_bus"][:50]:
        assert frame.header.frame_id == "can"  # ros2_socketcan's
        assert frame.header.stamp.sec * 10**9 + frame.header.stamp.nanosec == stamp
        assert not frame.is_extended and not frame.is_rtr and frame.dlc in (6, 8)
    first, last = by_rosbags["/to_can_bus"][0][1], by_rosbags["/to_can_bus"][-1][1]
    assert bytes(first.data) == bytes.fromhex("fffffffffffffffc")  # enter motor mode, first
    assert bytes(last.data) == bytes.fromhex("fffffffffffffffd")  # exit motor mode, last


def _at(messages: list[tuple[int, Any, bytes]], unix_s: float) -> Any:
    """The newest message logged at or before ``unix_s``."""
    limit = round(unix_s * 1e9)
    before = [m for t, m, _ in messages if t <= limit]
    assert before, unix_s
    return before[-1]


def _same(a: float | None, b: float) -> bool:
    return (a is None and math.isnan(b)) or a == b


def test_the_bag_agrees_with_each_snapshot_at_its_instant(arm_run: Any, typestore: Any) -> None:
    path, snapshots, _ = arm_run
    messages = _rosbags_messages(path, typestore)
    joint_states = messages["/robot_joint_states"]
    dynamic = messages["/dynamic_joint_states"]
    diagnostics = messages["/diagnostics"]
    stamps = [t for t, _, _ in joint_states]
    assert stamps == sorted(stamps)
    # one per cycle that brought feedback (1 kHz asked; a busy machine runs fewer cycles)
    assert len(joint_states) >= min(s["loop"]["cycles"] for s in snapshots[-1:]) // 2
    checked = 0
    for snapshot in snapshots[1:]:
        state = _at(joint_states, snapshot["unix_s"])
        joints = snapshot["joints"]
        assert list(state.name) == list(joints)
        for index, joint in enumerate(state.name):
            for field in ("position", "velocity", "effort"):
                assert _same(joints[joint][field], getattr(state, field)[index]), (joint, field)
        values = _at(dynamic, snapshot["unix_s"])
        for group, interface in zip(values.joint_names, values.interface_values):
            owner = joints.get(group) or snapshot["devices"][group]
            for name, value in zip(interface.interface_names, interface.values):
                assert _same(owner[name], value), (group, name)
        report = _at(diagnostics, snapshot["unix_s"])
        for status in report.status:
            device = snapshot["devices"][status.name.removeprefix("canplug: ")]
            keys = {kv.key: kv.value for kv in status.values}
            assert (keys["rx"], keys["missed"], keys["health"]) == (
                str(device["rx"]), str(device["missed"]), device["health"])
        checked += 1
    assert checked == len(snapshots) - 1 >= 5
    # the joint state's stamp is its feedback's arrival: never after its log time
    for logged, state, _ in joint_states:
        stamp = state.header.stamp.sec * 10**9 + state.header.stamp.nanosec
        assert 0 <= logged - stamp < 5 * 10**8


def test_canplug_bag_makes_the_recording_into_the_same_bag(arm_run: Any, typestore: Any,
                                                           tmp_path: Path) -> None:
    live, snapshots, record = arm_run
    result = _canplug("bag", str(record), str(EXAMPLES / "arm4.yaml"), "converted", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("wrote converted: ")
    converted = _rosbags_messages(tmp_path / "converted", typestore)
    from_live = _rosbags_messages(live, typestore)
    assert set(converted) == set(from_live)
    bus = snapshots[-1]["buses"]["arm"]
    assert (len(converted["/from_can_bus"]), len(converted["/to_can_bus"])) == (bus["rx"], bus["tx"])
    # every frame the same, at the same time (to the µs of the .blf file)
    for topic in ("/from_can_bus", "/to_can_bus"):
        for (t1, m1, _), (t2, m2, _) in zip(converted[topic], from_live[topic]):
            assert (m1.id, bytes(m1.data), m1.dlc) == (m2.id, bytes(m2.data), m2.dlc)
            assert abs(t1 - t2) <= 1_000
    # the replay's last state is the run's last: the same final feedback decoded
    last = converted["/robot_joint_states"][-1][1]
    joints = snapshots[-1]["joints"]
    for index, joint in enumerate(last.name):
        assert last.position[index] == joints[joint]["position"], joint
    assert len(converted["/diagnostics"]) >= 6


def test_sqlite3_storage_and_several_buses(tmp_path: Path, typestore: Any) -> None:
    result = _canplug("run", str(EXAMPLES / "quadruped.yaml"), "--duration", "0.6", "--json",
                      "--bag", "quad", "--bag-storage", "sqlite3", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    final = json.loads(result.stdout.splitlines()[-1])
    assert [p.suffix for p in (tmp_path / "quad").iterdir() if p.suffix != ".yaml"] == [".db3"]
    messages = _rosbags_messages(tmp_path / "quad", typestore)
    for bus in ("front", "rear"):  # one ros2_socketcan per interface, in a namespace of its name
        counters = final["buses"][bus]
        assert len(messages[f"/{bus}/from_can_bus"]) == counters["rx"]
        assert len(messages[f"/{bus}/to_can_bus"]) == counters["tx"]
    dynamic = messages["/dynamic_joint_states"][-1][1]
    groups = dict(zip(dynamic.joint_names, dynamic.interface_values))
    imu = groups["imu"]
    assert "orientation.x" in imu.interface_names and "linear_acceleration.z" in imu.interface_names
    assert dict(zip(imu.interface_names, imu.values))["linear_acceleration.z"] == \
        final["devices"]["imu"]["linear_acceleration.z"]
    assert metadata_storage(tmp_path / "quad") == "sqlite3"


def metadata_storage(path: Path) -> str:
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return str(info["storage_identifier"])


def test_a_bag_that_exists_is_one_error_line_before_anything_opens(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    result = _canplug("run", str(EXAMPLES / "arm4.yaml"), "--duration", "0.2", "--bag", "bag",
                      cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.splitlines()[-1] == ("error: --bag bag: expected a new directory (a bag "
                                              "is written once, never over another), found one "
                                              "there")
    assert list((tmp_path / "bag").iterdir()) == []
    result = _canplug("bag", "missing.blf", str(EXAMPLES / "arm4.yaml"), "out", cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: missing.blf: expected a log file")
    assert not (tmp_path / "out").exists()
