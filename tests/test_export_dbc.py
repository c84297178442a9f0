"""``canplug export-dbc``: a DBC of the traffic as it is on the wire.

The main test records simulated runs of three examples (every frame on each
bus, both directions, through a listener on the bus's virtual channel, under
a fake clock), exports the wire-level DBC of each configuration through the
command, and decodes every recorded frame with cantools and that DBC: each
gives exactly the signal values canplug's own codec decodes for the device
and message the frame belongs to (within float rounding). arm4 has MIT
actuators (commands on the node id, replies of every actuator on id 0,
models with their own ranges), odrive2 float signals and shift addressing,
quadruped IMU broadcasts and power-board queries on two buses.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import pytest

from canplug import DeviceType, FakeClock, Registry
from canplug.app import App, build_app
from canplug.bus import route_key
from canplug.cli import main
from canplug.config import load_system
from canplug.dbc import load_dbc
from canplug.device import Device
from canplug.device_parts import Route
from canplug.device_type import MessageCodecLike
from canplug.tools.export_dbc import wire_database, wire_databases
from canplug_cubemars import mit_device_type

from conftest import EXAMPLES, drain


@dataclass
class Recording:
    config: Path
    app: App
    frames: dict[str, list[can.Message]]  # per bus, in arrival order


def _config(tmp_path: Path, example: str) -> Path:
    """The example with channels of its own (tests run side by side)."""
    text = (EXAMPLES / f"{example}.yaml").read_text(encoding="utf-8")
    text = re.sub(r"channel: ([\w-]+)", lambda m: f"channel: {m.group(1)}-x{tmp_path.name}", text)
    path = tmp_path / f"{example}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _record(tmp_path: Path, registry: Registry, example: str, cycles: int) -> Recording:
    config = _config(tmp_path, example)
    app = build_app(config, registry, clock=FakeClock())
    listeners = {b.name: can.Bus(interface="virtual", channel=b.channel, receive_own_messages=False)
                 for b in app.spec.bus_specs}
    try:
        app.start()
        app.loop.run(cycles=cycles)
        app.stop()  # the exit frames are on the wire too
        frames = {name: drain(bus) for name, bus in listeners.items()}
    finally:
        app.stop()
        for bus in listeners.values():
            bus.shutdown()
    return Recording(config, app, frames)


def _export(tmp_path: Path, config: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Path]:
    """Export through the command; the files per bus."""
    out = tmp_path / "wire.dbc"
    assert main(["export-dbc", str(config), str(out)]) == 0
    printed = capsys.readouterr().out
    written = {m.group(2): Path(m.group(1)) for m in re.finditer(r"^(.*\.dbc): bus (\S+),", printed, re.M)}
    assert written and all(p.is_file() for p in written.values()), printed
    return written


def _owner(candidates: list[tuple[Device, Route]], data: bytes) -> tuple[Device, Route]:
    """The device a frame on a wire id belongs to, as canplug routes it."""
    if len(candidates) == 1 and not candidates[0][1].shared:
        return candidates[0]
    for device, route in candidates:
        assert route.node_signal is not None
        if device.device_type.node_id_of(data, route.codec, route.node_signal) == device.node_id:
            return device, route
    raise AssertionError(f"no device owns payload {data.hex()}")


def _close(a: float, b: float, scale: float) -> bool:
    if math.isnan(a) and math.isnan(b):
        return True
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-9 * max(abs(scale), 1e-12))


@dataclass
class Compared:
    frames: int
    remote: int
    per_message: dict[tuple[str, str], int]  # (device, DBC message) -> frames compared
    values: dict[tuple[str, str], list[dict[str, float]]]


def _compare(recording: Recording, dbs: dict[str, cantools.database.can.Database]) -> Compared:
    """Decode every recorded frame with the exported DBC and with canplug's
    codec of its device and message; assert they agree."""
    result = Compared(0, 0, {}, {})
    for bus, frames in recording.frames.items():
        db = dbs[bus]
        routes: dict[int, list[tuple[Device, Route]]] = {}
        for device in recording.app.system.devices:
            if device.bus == bus:
                for route in device.routes():
                    routes.setdefault(route.key, []).append((device, route))
        assert frames, f"nothing recorded on bus {bus}"
        for msg in frames:
            key = route_key(msg.arbitration_id, msg.is_extended_id)
            assert key in routes, f"frame 0x{msg.arbitration_id:X} on bus {bus} is nobody's"
            exported = db.get_message_by_frame_id(msg.arbitration_id)  # KeyError: not in the DBC
            if msg.is_remote_frame:
                result.remote += 1  # a query by RTR: no data to decode, but its id is there
                continue
            data = bytes(msg.data)
            device, route = _owner(routes[key], data)
            expected = route.codec.decode(data)
            decoded = db.decode_message(msg.arbitration_id, data, decode_choices=False)
            if route.shared:
                node_signal = route.node_signal
                assert node_signal is not None
                assert decoded.pop(node_signal) == device.node_id
                expected.pop(node_signal)
                prefix = f"{device.name}_"
                assert all(k.startswith(prefix) for k in decoded), (exported.name, decoded)
                decoded = {k.removeprefix(prefix): v for k, v in decoded.items()}
            else:
                assert exported.name == f"{device.name}_{route.codec.name}"
            assert set(decoded) == set(expected), (exported.name, decoded, expected)
            for name, value in expected.items():
                scale = route.codec.signals[name].scale
                assert _close(float(decoded[name]), value, scale), \
                    (exported.name, name, decoded[name], value, data.hex())
            ident = (device.name, route.codec.name)
            result.per_message[ident] = result.per_message.get(ident, 0) + 1
            result.values.setdefault(ident, []).append(expected)
            result.frames += 1
    return result


@pytest.fixture(scope="module")
def arm4(tmp_path_factory: pytest.TempPathFactory, registry: Registry) -> Iterator[Recording]:
    yield _record(tmp_path_factory.mktemp("arm4"), registry, "arm4", 300)


def test_arm4_every_frame_decodes_as_canplug_decodes_it(
        arm4: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files = _export(tmp_path, arm4.config, capsys)
    assert list(files) == ["arm"] and files["arm"] == tmp_path / "wire.dbc"  # one bus: OUT itself
    db = cantools.database.load_file(str(files["arm"]))
    compared = _compare(arm4, {"arm": db})
    names = ["shoulder_yaw", "shoulder_pitch", "elbow", "wrist"]
    # every node's commands (ids 1..4) and every node's replies (all on id 0)
    for name in names:
        assert compared.per_message[(name, "MIT_Command")] >= 300
        assert compared.per_message[(name, "MIT_Reply")] >= 300
    # the replies are one message multiplexed on driver_id, naming each device
    reply = db.get_message_by_frame_id(0)
    assert reply.is_multiplexed()
    assert reply.get_signal_by_name("driver_id").is_multiplexer
    assert {int(k): str(v) for k, v in reply.get_signal_by_name("driver_id").choices.items()} == \
        dict(enumerate(names, start=1))
    assert db.decode_message(0, bytes([2, 0x80, 0, 0x80, 0x08, 0, 0x41, 0]))["driver_id"] == \
        "shoulder_pitch"


def test_arm4_node_2_and_the_ak10_9_range(arm4: Recording, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    # the bundled DBC holds node 1's command only, with the AK80-9's ±18 N m
    bundled = cantools.database.load_file(str(mit_device_type("ak80_9").spec.dbc))
    command_2 = next(m for m in arm4.frames["arm"] if m.arbitration_id == 2 and not m.is_remote_frame
                     and bytes(m.data) != bytes.fromhex("FFFFFFFFFFFFFFFC"))
    with pytest.raises(KeyError):
        bundled.decode_message(2, bytes(command_2.data))
    db = cantools.database.load_file(str(_export(tmp_path, arm4.config, capsys)["arm"]))
    command = db.get_message_by_frame_id(2)
    assert command.name == "shoulder_pitch_MIT_Command"
    t_ff = command.get_signal_by_name("t_ff")
    assert (t_ff.minimum, t_ff.maximum, t_ff.offset) == (-65.0, 65.0, -65.0)
    torque = db.get_message_by_frame_id(0).get_signal_by_name("shoulder_pitch_torque")
    assert (torque.minimum, torque.maximum) == (-65.0, 65.0)
    assert db.get_message_by_frame_id(1).get_signal_by_name("t_ff").maximum == 18.0  # AK80-9
    # node 2's replies: the bundled DBC's scaling is 3.6 times off, the export's is not
    pitch = arm4.app.system.device("shoulder_pitch")
    replies = [bytes(m.data) for m in arm4.frames["arm"] if m.arbitration_id == 0 and m.data[0] == 2]
    codec = pitch.feedback_route.codec  # type: ignore[union-attr]
    off = 0
    for data in replies:
        ours = codec.decode(data)["torque"]
        assert db.decode_message(0, data)["shoulder_pitch_torque"] == pytest.approx(ours)
        theirs = bundled.decode_message(0, data)["torque"]
        off += abs(ours) > 0.5 and theirs != pytest.approx(ours, rel=0.1)
    assert off > 0, "no reply of node 2 with a torque to tell the scalings apart"


def test_arm4_comments_say_each_role(tmp_path: Path, registry: Registry) -> None:
    system = load_system(EXAMPLES / "arm4.yaml", registry.device_types).system
    db = wire_database(system, "arm").database
    command = db.get_message_by_name("shoulder_yaw_MIT_Command")
    assert command.senders == ["Host"]
    assert "command mit with reply reply" in command.comment
    assert "action enter_motor_mode: raw payload FF FF FF FF FF FF FF FC, on activate" in command.comment
    assert "action exit_motor_mode: raw payload FF FF FF FF FF FF FF FD, on deactivate, on watchdog" \
        in command.comment
    reply = db.get_message_by_name("MIT_Reply")
    assert "driver_id=2: shoulder_pitch (cubemars_ak10_9): feedback stream reply (kind reply" \
        in reply.comment
    assert sorted(reply.senders) == sorted(d.name for d in system.devices)
    assert db.buses[0].name == "arm" and db.buses[0].baudrate == 1_000_000


def test_odrive2_floats_value_tables_broadcast_periods(
        tmp_path: Path, registry: Registry, capsys: pytest.CaptureFixture[str]) -> None:
    recording = _record(tmp_path, registry, "odrive2", 300)
    files = _export(tmp_path, recording.config, capsys)
    db = cantools.database.load_file(str(files["odrive"]))
    compared = _compare(recording, {"odrive": db})
    assert compared.remote > 0  # queries by remote frame, on ids the DBC holds
    for axis, node in (("axis0", 0), ("axis1", 1)):
        for message in ("Heartbeat", "Get_Encoder_Estimates", "Set_Input_Pos", "Get_Version",
                        "Get_Bus_Voltage_Current", "Set_Axis_State"):
            assert compared.per_message.get((axis, message), 0) > 0, (axis, message)
        encoder = db.get_message_by_name(f"{axis}_Get_Encoder_Estimates")
        assert encoder.frame_id == node << 5 | 0x09
        assert encoder.get_signal_by_name("Pos_Estimate").is_float
        assert encoder.cycle_time == 10
        heartbeat = db.get_message_by_name(f"{axis}_Heartbeat")
        assert heartbeat.cycle_time == 100
        assert "broadcast" in heartbeat.comment and "every 100 ms" in heartbeat.comment
        assert heartbeat.get_signal_by_name("Axis_State").choices[8] == "CLOSED_LOOP_CONTROL"
        version = db.get_message_by_name(f"{axis}_Get_Version")
        assert "remote (RTR) frame on this id, once, at activation" in version.comment
        assert "command setpoint without reply (fire and forget)" in \
            db.get_message_by_name(f"{axis}_Set_Input_Pos").comment
    # floats moved: the comparison covered values that are not all zero
    positions = [v["Pos_Estimate"] for v in compared.values[("axis0", "Get_Encoder_Estimates")]]
    assert any(abs(p) > 1e-3 for p in positions)
    # canplug's own (strict) DBC loader takes the file too: one message per id
    assert len(load_dbc(files["odrive"]).messages) == len(db.messages)


def test_quadruped_two_buses_imu_broadcasts_power_queries(
        tmp_path: Path, registry: Registry, capsys: pytest.CaptureFixture[str]) -> None:
    recording = _record(tmp_path, registry, "quadruped", 300)
    files = _export(tmp_path, recording.config, capsys)
    assert files == {"front": tmp_path / "wire.front.dbc", "rear": tmp_path / "wire.rear.dbc"}
    dbs = {bus: cantools.database.load_file(str(path)) for bus, path in files.items()}
    compared = _compare(recording, dbs)
    assert compared.remote > 0  # the power board's status, asked by RTR
    front, rear = dbs["front"], dbs["rear"]
    assert [front.get_message_by_name(n).cycle_time for n in
            ("imu_IMU_Orientation", "imu_IMU_AngularRate", "imu_IMU_Acceleration")] == [10, 10, 20]
    for stream in ("IMU_Orientation", "IMU_AngularRate", "IMU_Acceleration"):
        assert compared.per_message[("imu", stream)] > 0
    version = compared.values[("power", "PWR_Version")]
    assert [(v["major"], v["minor"], v["patch"]) for v in version] == [(1, 4, 2)]
    assert compared.per_message[("power", "PWR_Status")] > 0
    assert compared.per_message[("power", "PWR_Request")] == 1
    assert "asked by a remote (RTR) frame on this id, 10 Hz" in \
        rear.get_message_by_name("power_PWR_Status").comment
    assert "request of query firmware (register_id=1)" in \
        rear.get_message_by_name("power_PWR_Request").comment
    # each bus's actuators reply on its own id 0, each DBC multiplexing its own four
    for db, legs in ((front, ("fl", "fr")), (rear, ("rl", "rr"))):
        choices = db.get_message_by_frame_id(0).get_signal_by_name("driver_id").choices
        assert sorted(str(v) for v in choices.values()) == sorted(
            f"{leg}_{joint}" for leg in legs for joint in ("hip", "knee"))


def test_a_device_s_own_signal_ranges_are_its_alone(tmp_path: Path, registry: Registry) -> None:
    config = tmp_path / "ranges.yaml"
    config.write_text(
        "bus: {name: b, interface: virtual, channel: ranges}\n"
        "devices:\n"
        "  - {name: soft, type: cubemars_ak80_9, node_id: 1,\n"
        "     signal_ranges: {MIT_Command.kp: {minimum: 0, maximum: 100}}}\n"
        "  - {name: stiff, type: cubemars_ak80_9, node_id: 2}\n", encoding="utf-8")
    db = wire_database(load_system(config, registry.device_types).system, "b").database
    assert db.get_message_by_name("soft_MIT_Command").get_signal_by_name("kp").maximum == 100.0
    assert db.get_message_by_name("stiff_MIT_Command").get_signal_by_name("kp").maximum == 500.0
    kp = db.get_message_by_name("soft_MIT_Command").get_signal_by_name("kp")
    assert kp.scale == pytest.approx(100 / 4095)


class _NodeInNibble(DeviceType):
    def node_id_of(self, data: bytes, codec: MessageCodecLike, signal: str) -> int | None:
        return data[0] >> 4 if data else None


def test_a_type_routing_by_its_own_code_is_warned_of(tmp_path: Path, registry: Registry) -> None:
    base = registry.device_types["cubemars_ak80_9"]
    custom = _NodeInNibble(base.spec.model_copy(update={"name": "nibble"}))
    config = tmp_path / "nibble.yaml"
    config.write_text("bus: {name: b, interface: virtual, channel: nibble}\n"
                      "devices:\n  - {name: a, type: nibble, node_id: 1}\n", encoding="utf-8")
    wire = wire_database(load_system(config, {"nibble": custom}).system, "b")
    assert len(wire.warnings) == 1 and "node_id_of" in wire.warnings[0]


def test_cli_one_bus_to_stdout_and_bad_arguments(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    arm = EXAMPLES / "arm4.yaml"
    assert main(["export-dbc", str(arm), "-"]) == 0
    text = capsys.readouterr().out
    assert cantools.database.load_string(text).get_message_by_frame_id(4).name == "wrist_MIT_Command"
    quad = EXAMPLES / "quadruped.yaml"
    assert main(["export-dbc", str(quad), "-"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--bus NAME" in err
    assert main(["export-dbc", str(quad), str(tmp_path / "rear.dbc"), "--bus", "rear"]) == 0
    assert (tmp_path / "rear.dbc").is_file() and not (tmp_path / "rear.front.dbc").exists()
    capsys.readouterr()
    assert main(["export-dbc", str(quad), str(tmp_path / "x.dbc"), "--bus", "middle"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "front, rear" in err and "'middle'" in err
    assert main(["export-dbc", str(arm), str(tmp_path / "missing" / "x.dbc")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write" in err and "Traceback" not in err


def test_every_bus_of_every_example_exports(registry: Registry) -> None:
    for config in sorted(EXAMPLES.glob("*.yaml")):
        system = load_system(config, registry.device_types).system
        for wire in wire_databases(system):
            db = cantools.database.load_string(wire.text())
            ids = {r.wire_id for d in system.devices if d.bus == wire.bus for r in d.routes()}
            assert {m.frame_id for m in db.messages} == ids, config.name


def test_can_fd_messages_stay_can_fd(tmp_path: Path) -> None:
    fd_type = Path(__file__).resolve().parent / "data" / "canfd" / "fd_servo.yaml"
    name = next(line.split(":", 1)[1].strip() for line in fd_type.read_text("utf-8").splitlines()
                if line.startswith("name:"))
    config = tmp_path / "fd.yaml"
    config.write_text(f"device_types: [{fd_type}]\n"
                      "bus: {name: fdb, interface: virtual, channel: fdx, fd: true, "
                      "data_bitrate: 5000000}\n"
                      f"devices:\n  - {{name: s1, type: {name}, node_id: 1}}\n", encoding="utf-8")
    system = load_system(config, {}).system
    db = cantools.database.load_string(wire_database(system, "fdb").text())
    device = system.device("s1")
    for route in device.routes():
        exported = db.get_message_by_frame_id(route.wire_id)
        assert exported.is_fd == route.fd and exported.length == route.codec.length
        values = {n: (s.minimum + s.maximum) / 3 for n, s in route.codec.signals.items()}
        data, _ = route.codec.encode(values)
        decoded = db.decode_message(route.wire_id, data, decode_choices=False)
        for signal, value in route.codec.decode(data).items():
            assert _close(float(decoded[signal]), value, route.codec.signals[signal].scale)
    assert any(r.fd for r in device.routes())


_MUX_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Board

BO_ 16 Board_Status: 8 Board
 SG_ node : 0|8@1+ (1,0) [0|255] "" Host
 SG_ page M : 8|8@1+ (1,0) [0|255] "" Host
 SG_ volts m0 : 16|16@1+ (0.01,0) [0|655.35] "V" Host
 SG_ amps m1 : 16|16@1- (0.01,0) [-327.68|327.67] "A" Host
"""


def test_a_payload_routed_message_multiplexed_itself_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "board.dbc").write_text(_MUX_DBC, encoding="utf-8")
    (tmp_path / "board.yaml").write_text(
        "name: paged_board\ndbc: board.dbc\n"
        "addressing: {scheme: payload, signal: node}\n"
        "feedback:\n  status: {message: Board_Status, kind: broadcast, period_ms: 10}\n"
        "state_interfaces:\n  volts: {signal: volts, scope: device, optional: true}\n",
        encoding="utf-8")  # optional: volts is in one page only (check refuses it otherwise)
    config = tmp_path / "boards.yaml"
    config.write_text("device_types: [board.yaml]\n"
                      "bus: {name: b, interface: virtual, channel: paged}\n"
                      "devices:\n  - {name: one, type: paged_board, node_id: 1}\n"
                      "  - {name: two, type: paged_board, node_id: 2}\n", encoding="utf-8")
    assert main(["export-dbc", str(config), str(tmp_path / "out.dbc")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot nest its own multiplexer" in err, err
    assert str(config) in err and not (tmp_path / "out.dbc").exists()
