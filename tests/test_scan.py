"""``canplug scan``: node discovery against the simulator: two ODrives at
nodes 3 and 7, a power board at node 1 and an IMU at node 2 on one virtual
channel, their simulators built from canplug.sim's models."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.bus import route_key
from canplug.cli import main
from canplug.config_model import BusSpec
from canplug.device_type import DeviceType
from canplug.device_type_spec import CommandInterfaceSpec, CommandSpec
from canplug.errors import ConfigError
from canplug.tools.scan import parse_bus, parse_nodes, probe_devices, probe_frames, scan_bus
from canplug.sim import Simulation, simulate_system

from conftest import drain


def _rig_text(channel: str) -> str:
    return (f"bus: {{name: rig, interface: virtual, channel: {channel}}}\n"
            "devices:\n"
            "  - {name: left, type: odrive_position, node_id: 3}\n"
            "  - {name: right, type: odrive_position, node_id: 7}\n"
            "  - {name: power, type: canplug_power_board, node_id: 1}\n"
            "  - {name: imu, type: canplug_imu, node_id: 2}\n"
            "simulate: true\n")


@pytest.fixture
def rig(channel: str, clock: FakeClock, registry: Registry) -> Iterator[Simulation]:
    """The simulated devices, answering inline when pumped (the host side of
    the configuration is only used to build them: never configured)."""
    system = CanSystem(load_config_text(_rig_text(channel)), registry.device_types, clock=clock,
                       watchdog_thread=False)
    sim = simulate_system(system, clock=clock, models=registry.sim_models)
    yield sim
    sim.close()


def _bus(channel: str) -> BusSpec:
    return BusSpec(name="scan", interface="virtual", channel=channel)


def test_finds_exactly_the_odrives_and_their_firmware(
        rig: Simulation, channel: str, clock: FakeClock, registry: Registry,
        listener_bus: can.BusABC) -> None:
    odrive = registry.device_types["odrive_position"]
    result = scan_bus(odrive, _bus(channel), parse_nodes("0-15"), timeout_s=0.05, clock=clock,
                      idle=rig.pump)
    assert [n.node_id for n in result.found] == [3, 7]
    for report in result.found:
        assert report.firmware == "0.6.11"
        assert "version" in report.answered and "errors" in report.answered
        assert report.state["bus_voltage"] == pytest.approx(24.0)
        assert report.malformed == 0
    assert result.frames_sent == 16 * 6  # each of 6 queries once, per node id
    # nothing that could move an actuator went out: every host frame was a remote
    # frame, nothing on any node's command or action ids, and the drives stayed idle
    writes = set()
    for device in probe_devices(odrive, range(16), _bus(channel)):
        writes |= {c.route.key for c in device.command_messages}
        writes |= {a.route.key for a in device.actions.values()}
    seen = drain(listener_bus)
    assert sum(m.is_remote_frame for m in seen) == 16 * 6
    assert not [m for m in seen if route_key(m.arbitration_id, m.is_extended_id) in writes]
    for name in ("left", "right"):
        drive = rig.device(name)
        assert drive.axis_state == 1  # type: ignore[attr-defined]
        assert drive.setpoints_received == drive.setpoints_ignored == 0  # type: ignore[attr-defined]


def test_finds_the_power_board_among_overlapping_address_spaces(
        rig: Simulation, channel: str, clock: FakeClock, registry: Registry) -> None:
    # offset addressing: node 17's status id (0x411) is node 1's request id; one
    # node probed at a time, nothing is taken for another's
    board = registry.device_types["canplug_power_board"]
    result = scan_bus(board, _bus(channel), parse_nodes("0-31"), timeout_s=0.05, clock=clock,
                      idle=rig.pump)
    assert [(n.node_id, n.firmware, sorted(n.answered)) for n in result.found] == \
        [(1, "1.4.2", ["firmware", "status"])]
    assert result.found[0].state["firmware_major"] == 1


def test_a_broadcast_heard_counts(rig: Simulation, channel: str, clock: FakeClock,
                                  registry: Registry) -> None:
    result = scan_bus(registry.device_types["canplug_imu"], _bus(channel), parse_nodes("0-4"),
                      timeout_s=0.05, clock=clock, idle=rig.pump)
    assert [n.node_id for n in result.found] == [2]
    assert result.frames_sent == 0  # nothing to ask: it broadcasts
    assert sorted(result.found[0].heard) == ["acceleration", "angular_rate", "orientation"]
    assert result.found[0].firmware is None


def test_a_scan_invents_no_node_from_another_nodes_frames(rig: Simulation, channel: str,
                                                          clock: FakeClock, registry: Registry) -> None:
    """Issue: with an IMU at node 2, a scan of 0-31 reported node 18 too,
    built from node 2's acceleration frame (0x320 + 2 is node 18's angular
    rate id, 0x310 + 18). Node 2, found first, owns those ids; a node probed
    before the one whose frames it hears sees frames that do not decode as
    its own (node 2's 6-byte rate on node 18's 8-byte orientation id)."""
    imu = registry.device_types["canplug_imu"]
    result = scan_bus(imu, _bus(channel), parse_nodes("0-31"), timeout_s=0.05, clock=clock,
                      idle=rig.pump)
    assert [n.node_id for n in result.found] == [2]
    # probed without node 2 (so nothing owns its ids): node 18's window hears node 2's
    # frames, which do not all decode as node 18's, and it is doubtful, not found
    alone = scan_bus(imu, _bus(channel), [18], timeout_s=0.05, clock=clock, idle=rig.pump)
    assert alone.found == []
    assert [n for n, _ in alone.doubtful] == [18]
    assert "did not decode as its own" in alone.doubtful[0][1]


def test_a_type_with_nothing_to_probe_is_refused(registry: Registry, channel: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    mit = registry.device_types["cubemars_ak80_9"]
    with pytest.raises(ConfigError, match="has nothing to probe: no query stream and no broadcast"):
        probe_devices(mit, [1, 2], _bus(channel))
    assert main(["scan", "--type", "cubemars_ak80_9", "--bus", f"virtual:{channel}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "never a command or an action" in err


def test_a_query_sharing_a_frame_with_a_write_is_not_sent(registry: Registry, channel: str) -> None:
    board = registry.device_types["canplug_power_board"]
    spec = board.spec.model_copy(update={
        "name": "writable", "commands": {"set": CommandSpec(message="PWR_Request")},
        "command_interfaces": {"register": CommandInterfaceSpec(signal="register_id",
                                                                scope="device")}})
    device = probe_devices(DeviceType(spec), [1], _bus(channel))[0]
    frames, skipped = probe_frames(device)
    assert skipped == ["firmware"]
    assert [f.is_remote_frame for f in frames] == [True]  # the status RTR only


def test_cli_scan_against_a_threaded_simulator(
        channel: str, registry: Registry, capsys: pytest.CaptureFixture[str]) -> None:
    system = CanSystem(load_config_text(_rig_text(channel)), registry.device_types,
                       watchdog_thread=False)
    sim = simulate_system(system, models=registry.sim_models)
    sim.start()
    try:
        # a generous window: a busy machine must not hide a node (never a timing check)
        status = main(["scan", "--type", "odrive_position", "--bus", f"virtual:{channel}@1000000",
                       "--nodes", "3,5,7", "--timeout-ms", "2000", "--json"])
        out = json.loads(capsys.readouterr().out)
        assert status == 0
        assert [(n["node_id"], n["firmware"]) for n in out["found"]] == [(3, "0.6.11"), (7, "0.6.11")]
        assert out["nodes_probed"] == 3 and out["bus"] == f"virtual:{channel}"
        status = main(["scan", "--type", "canplug_power_board", "--bus", f"virtual:{channel}",
                       "--nodes", "1", "--timeout-ms", "2000"])
        lines = capsys.readouterr().out.splitlines()
        assert status == 0
        assert lines[0].startswith("node 1: answered ") and "firmware 1.4.2" in lines[0]
        assert lines[-1].startswith("1 of 1 node id(s) of canplug_power_board answered")
        status = main(["scan", "--type", "canplug_power_board", "--bus", f"virtual:{channel}",
                       "--nodes", "5-6", "--timeout-ms", "20"])
        assert status == 1  # nobody there
        assert capsys.readouterr().out.startswith("0 of 2 node id(s)")
    finally:
        sim.close()


@pytest.mark.parametrize(("argv", "said"), [
    (["--type", "nope", "--bus", "virtual:x"], "--type: expected a device type"),
    (["--type", "odrive_position", "--bus", "virtual"], "expected INTERFACE:CHANNEL[@BITRATE]"),
    (["--type", "odrive_position", "--bus", "nope:x"], "expected a python-can interface"),
    (["--type", "odrive_position", "--bus", "virtual:x@0"], "bitrate"),
    (["--type", "odrive_position", "--bus", "virtual:x", "--nodes", "60-70"],
     "--nodes: node id 64: addressing 'shift'"),
    (["--type", "odrive_position", "--bus", "virtual:x", "--nodes", "7-3"], "low <= high"),
    (["--type", "odrive_position", "--bus", "virtual:x", "--nodes", "a"], "expected node ids"),
    (["--type", "odrive_position", "--bus", "virtual:x", "--timeout-ms", "0"], "milliseconds > 0"),
])
def test_bad_arguments_are_one_line(argv: list[str], said: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scan", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and said in err, err


def test_parse_bus_and_nodes() -> None:
    bus = parse_bus("virtual:test")
    assert (bus.interface, bus.channel, bus.bitrate) == ("virtual", "test", 1_000_000)
    bus = parse_bus("socketcan:can0@500000")
    assert (bus.channel, bus.bitrate) == ("can0", 500_000)
    bus = parse_bus("slcan:/dev/ttyACM0@115200@250000")  # python-can's own @ in the channel
    assert (bus.channel, bus.bitrate) == ("/dev/ttyACM0@115200", 250_000)
    assert parse_bus("kvaser:0").channel == 0
    assert parse_nodes("0-3") == [0, 1, 2, 3]
    assert parse_nodes("7, 1,3-4,3") == [1, 3, 4, 7]
    with pytest.raises(ValueError, match="at most 4096"):
        parse_nodes("0-5000")


def test_help_says_nothing_moves(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scan", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "Nothing else is ever sent: no command, no action, nothing that could move an actuator" \
        in text
    assert "``" not in text


def test_nodes_are_probed_only_on_their_own_ids(tmp_path: Path, registry: Registry,
                                                channel: str) -> None:
    devices = probe_devices(registry.device_types["odrive_position"], [0, 1], _bus(channel))
    frames, _ = probe_frames(devices[1])
    assert {f.arbitration_id >> 5 for f in frames} == {1}


def test_without_a_type_every_probeable_type_is_tried_and_named(
        rig: Simulation, channel: str, clock: FakeClock, registry: Registry,
        listener_bus: can.BusABC) -> None:
    """No --type: every installed type that can be probed, one after the
    other on one bus; the answer says which answered (the ODrive types at 3
    and 7, the power board at 1, the IMU at 2), which did not, and which
    cannot be probed. No probe is any type's command or action frame."""
    from canplug.tools.scan import scan_types

    types = [registry.device_types[name] for name in sorted(registry.device_types)]
    results = scan_types(types, _bus(channel), parse_nodes("0-7"), timeout_s=0.05, clock=clock,
                         idle=rig.pump)
    found = {r.device_type: [n.node_id for n in r.found] for r in results if r.found}
    assert found["canplug_power_board"] == [1] and found["canplug_imu"] == [2]
    for mode in ("position", "velocity", "torque"):  # one protocol: each ODrive type answers
        assert found[f"odrive_{mode}"] == [3, 7]
    not_scanned = {r.device_type: r.not_scanned for r in results if r.not_scanned}
    assert "nothing to probe" in not_scanned["cubemars_ak80_9"]
    writes: set[int] = set()
    for device_type in types:
        for node in range(8):
            try:
                devices = probe_devices(device_type, [node], _bus(channel))
            except ConfigError:
                continue
            for device in devices:
                writes |= {c.route.key for c in device.command_messages}
                writes |= {a.route.key for a in device.actions.values()}
    seen = drain(listener_bus)
    assert seen and not [m for m in seen if route_key(m.arbitration_id, m.is_extended_id) in writes]
    assert all(rig.device(n).setpoints_received == 0 for n in ("left", "right"))  # type: ignore[attr-defined]


def test_the_cli_without_a_type_says_which_answered(
        rig: Simulation, channel: str, clock: FakeClock, capsys: pytest.CaptureFixture[str],
        tmp_path: Path) -> None:
    import threading
    import time

    stop = threading.Event()
    origin, start = clock.now_ns(), time.monotonic_ns()

    def pump() -> None:  # the CLI runs on real time: the simulator's clock follows it
        while not stop.wait(0.0005):
            clock.set_ns(origin + time.monotonic_ns() - start)
            rig.pump()

    thread = threading.Thread(target=pump, name="test-pump")
    thread.start()
    try:
        status = main(["scan", "--bus", f"virtual:{channel}", "--nodes", "0-3", "--timeout-ms", "40",
                       "--record", str(tmp_path / "scan.log")])
    finally:
        stop.set()
        thread.join()
    out = capsys.readouterr().out.splitlines()
    assert status == 0
    assert "canplug_power_board node 1: answered" in "\n".join(out)
    summary = next(line for line in out if line.startswith("answered on virtual:"))
    assert "canplug_power_board (node 1)" in summary and "canplug_imu (node 2)" in summary
    assert any(line.startswith("not scanned: cubemars_ak80_9: device type 'cubemars_ak80_9' has "
                               "nothing to probe") for line in out)
    # --record: python-can reads back what went out and what came
    with can.LogReader(tmp_path / "scan.log") as reader:
        frames = list(reader)
    assert any(not m.is_rx for m in frames) and any(m.is_rx for m in frames)


def test_bus_takes_python_can_options() -> None:
    spec = parse_bus("udp_multicast:ff11:7079:7468:6f6e:6465:6d6f:6d63:6173,port=43219")
    assert (spec.interface, spec.channel) == ("udp_multicast", "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173")
    assert spec.options == {"port": 43219}
    spec = parse_bus("socketcan:can0,bitrate=500000,receive_own_messages=false")
    assert (spec.channel, spec.bitrate, spec.options) == ("can0", 500000, {"receive_own_messages": False})
    assert parse_bus("virtual:x@250000").bitrate == 250000
    for bad, why in (("socketcan:can0,port", "expected options as KEY=VALUE"),
                     ("socketcan:can0@500000,bitrate=250000", "expected one bitrate"),
                     ("socketcan:can0,channel=can1", "expected the channel before the options")):
        with pytest.raises(ValueError, match=why):
            parse_bus(bad)
