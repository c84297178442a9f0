"""Foxglove live (``canplug run --foxglove``), seen by a real WebSocket client:
the ``websockets`` package speaking foxglove-sdk's ``foxglove.sdk.v1``
subprotocol subscribes to the channels and decodes what it gets (the CDR
ones with rosbags' deserializer and the official definitions)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (the foxglove extra) is not installed")
websockets = pytest.importorskip("websockets", reason="the websockets package is not installed")
typesys = pytest.importorskip("rosbags.typesys", reason="rosbags (its CDR deserializer) is not "
                                                        "installed")

from canplug.ros2_spec import Ros2Config  # noqa: E402
from canplug.ros2.plan import resolve_topics  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
OFFICIAL = {  # the types rosbags' Jazzy store lacks, from their packages (see test_rosbag.py)
    "can_msgs/msg/Frame": "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\n"
                          "bool is_error\nuint8 dlc\nuint8[8] data\n",
    "control_msgs/msg/InterfaceValue": "string[] interface_names\nfloat64[] values\n",
    "control_msgs/msg/DynamicJointState": "std_msgs/Header header\nstring[] joint_names\n"
                                          "InterfaceValue[] interface_values\n",
}
_MESSAGE_DATA = 0x01  # foxglove.sdk.v1's binary opcode: subscription id u32, log time u64, payload


@pytest.fixture(scope="module")
def store() -> Any:
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in OFFICIAL.items():
        types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


def _start(config: Path, *args: str, cwd: Path) -> tuple[subprocess.Popen[str], int]:
    """``canplug run CONFIG --foxglove 0``, and the port it printed; its
    JSON lines go to ``cwd/run.jsonl`` (a pipe nobody reads would fill, and
    block the run)."""
    out = (cwd / "run.jsonl").open("w", encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "canplug", "run", str(config), "--json",
                             "--foxglove", "0", *args], cwd=cwd, stdout=out,
                            stderr=subprocess.PIPE, text=True)
    out.close()  # the child has its own
    assert proc.stderr is not None
    for line in proc.stderr:
        if line.startswith("foxglove: serving ws://127.0.0.1:"):
            return proc, int(line.split("ws://127.0.0.1:")[1].split()[0])
    proc.wait(timeout=30)
    raise AssertionError(f"no Foxglove line; exit {proc.returncode}")


async def _session(port: int, topics: list[str], count: int) -> tuple[str | None, dict[str, Any],
                                                                      dict[str, list[tuple[int, bytes]]]]:
    """Connect, read the advertised channels, subscribe to ``topics``, take
    ``count`` messages and at least one of each: (subprotocol, channels by
    topic, messages by topic)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        channels: dict[str, Any] = {}
        while not channels:
            message = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if message["op"] == "advertise":
                channels = {c["topic"]: c for c in message["channels"]}
        subscriptions = {index: topic for index, topic in enumerate(topics)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": index, "channelId": channels[topic]["id"]}
            for index, topic in subscriptions.items()]}))
        got: dict[str, list[tuple[int, bytes]]] = {topic: [] for topic in topics}
        taken = 0
        # until each channel has sent something and ``count`` messages came (a bound: 100,000)
        while (taken < count or not all(got.values())) and taken < 100_000:
            taken += 1
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, str):
                continue  # a status or a new advertisement
            assert data[0] == _MESSAGE_DATA
            subscription, log_time = struct.unpack_from("<IQ", data, 1)
            got[subscriptions[subscription]].append((log_time, bytes(data[13:])))
        return ws.subprotocol, channels, got


def test_a_websocket_client_subscribes_and_decodes(tmp_path: Path, store: Any) -> None:
    proc, port = _start(EXAMPLES / "quadruped.yaml", "--duration", "60", "--foxglove-frames",
                        cwd=tmp_path)
    try:
        bridge = resolve_topics(Ros2Config())
        wanted = [bridge["joint_states_topic"], bridge["dynamic_joint_states_topic"],
                  bridge["diagnostics_topic"], "/front/from_can_bus", "/rear/to_can_bus",
                  "/canplug/devices/imu", "/canplug/devices/power"]
        protocol, channels, got = asyncio.run(_session(port, wanted, 600))
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    out = (tmp_path / "run.jsonl").read_text(encoding="utf-8")
    assert proc.returncode == 130, err
    assert protocol == "foxglove.sdk.v1"
    # the bridge's and the bag's topics and types, CDR with the .msg definitions
    expected = {bridge["joint_states_topic"]: "sensor_msgs/msg/JointState",
                bridge["dynamic_joint_states_topic"]: "control_msgs/msg/DynamicJointState",
                bridge["diagnostics_topic"]: "diagnostic_msgs/msg/DiagnosticArray",
                **{f"/{b}/{d}": "can_msgs/msg/Frame" for b in ("front", "rear")
                   for d in ("from_can_bus", "to_can_bus")}}
    for topic, msgtype in expected.items():
        channel = channels[topic]
        assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == \
            ("cdr", msgtype, "ros2msg")
        parsed = typesys.get_types_from_msg(channel["schema"], msgtype)
        assert parsed[msgtype] == store.fielddefs[msgtype], topic
    devices = sorted(t.removeprefix("/canplug/devices/") for t in channels
                     if t.startswith("/canplug/devices/"))
    assert len(devices) == 10 and "imu" in devices
    for topic in wanted:
        assert got[topic], f"nothing on {topic}"
    for _, data in got[bridge["joint_states_topic"]]:
        state = store.deserialize_cdr(data, "sensor_msgs/msg/JointState")
        assert set(state.name) <= {"fl_hip", "fl_knee", "fr_hip", "fr_knee", "rl_hip", "rl_knee",
                                   "rr_hip", "rr_knee"}
        assert all(math.isfinite(p) and abs(p) < 13 for p in state.position)
    dynamic = store.deserialize_cdr(got[bridge["dynamic_joint_states_topic"]][-1][1],
                                    "control_msgs/msg/DynamicJointState")
    imu = dict(zip(dynamic.joint_names, dynamic.interface_values))["imu"]
    assert "orientation.w" in imu.interface_names
    for _, data in got["/front/from_can_bus"]:
        frame = store.deserialize_cdr(data, "can_msgs/msg/Frame")
        assert frame.header.frame_id == "can" and frame.dlc <= 8
    diagnostics = store.deserialize_cdr(got[bridge["diagnostics_topic"]][-1][1],
                                        "diagnostic_msgs/msg/DiagnosticArray")
    assert {s.name for s in diagnostics.status} == {f"canplug: {d}" for d in devices}
    # a device's JSON channel: its schema names its interfaces with their units
    schema = json.loads(channels["/canplug/devices/imu"]["schema"])
    assert schema["properties"]["angular_velocity.z"]["description"] == "rad/s"
    assert schema["properties"]["linear_acceleration.z"]["description"] == "m/s²"
    for _, data in got["/canplug/devices/imu"]:
        value = json.loads(data)
        assert set(value) <= set(schema["properties"])
        assert value["linear_acceleration.z"] is None or 9 < value["linear_acceleration.z"] < 10.5
    power = json.loads(got["/canplug/devices/power"][-1][1])
    assert json.loads(channels["/canplug/devices/power"]["schema"])["properties"]["bus_voltage"] \
        == {"type": ["number", "null"], "description": "V"}
    assert power["health"] in ("ok", "stale", "lost")
    final = json.loads(out.splitlines()[-1])
    assert final["lifecycle"] == "finalized"  # the exit frames went out after the signal


def test_foxglove_without_the_extra_or_on_a_taken_port_is_one_line(tmp_path: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "canplug", "run", str(EXAMPLES / "arm4.yaml"),
                                 "--duration", "0.2", "--foxglove", str(port)], cwd=tmp_path,
                                capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: --foxglove {port}: cannot serve on 127.0.0.1: "), last
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    (tmp_path / "foxglove.py").write_text("raise ImportError('not installed here')\n")
    result = subprocess.run([sys.executable, "-m", "canplug", "run", str(EXAMPLES / "arm4.yaml"),
                             "--duration", "0.2", "--foxglove"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == (
        'error: --foxglove needs foxglove-sdk, which is not installed: pip install '
        '"canplug[foxglove]"')


def test_the_frames_are_served_only_when_asked(tmp_path: Path) -> None:
    proc, port = _start(EXAMPLES / "arm4.yaml", "--duration", "60", cwd=tmp_path)
    try:
        protocol, channels, got = asyncio.run(_session(port, ["/robot_joint_states"], 20))
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    assert "/from_can_bus" not in channels and "/to_can_bus" not in channels
    assert {"/robot_joint_states", "/dynamic_joint_states", "/diagnostics",
            "/canplug/devices/elbow"} <= set(channels)
    assert len(got["/robot_joint_states"]) >= 15
