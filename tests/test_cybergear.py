"""The bundled CyberGear drive (issue 22): Xiaomi's 29-bit protocol as data
alone (plugins/canplug_cybergear: a DBC and a YAML file, no Python), on the
generic simulator under a fake clock. One device type for every motor id;
the feed-forward torque in the command's id; mode and fault bits read from
the reply's id; the host's id a parameter; parameter reads answered by
index; the fault report an event; every frame on the wire checked against
the manual's layout (ids by plain shifts, payloads by cantools)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from canplug import FakeClock, Registry
from canplug.errors import ConfigError

from test_drives_bundled import drain, rig, run

PLUGIN = Path(__file__).resolve().parent.parent / "plugins" / "canplug_cybergear"
DB = cantools.database.load_file(str(PLUGIN / "xiaomi_cybergear.dbc"))
HOST = 0xFD


def cg_yaml(channel: str, *, motors: tuple[int, ...] = (1, 2, 127), sim: str = "",
            bus_parameters: str = "", device_extra: str = "") -> str:
    devices = "".join(
        f"  - {{name: m{n}, type: cybergear, node_id: {n}, joint: j{n}"
        f"{', sim: {' + sim + '}' if sim and n == motors[0] else ''}{device_extra}}}\n"
        for n in motors)
    parameters = f", parameters: {{{bus_parameters}}}" if bus_parameters else ""
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000{parameters}}}\n"
            f"loop: {{rate_hz: 500}}\ndevices:\n{devices}simulate: true\n")


def kind(msg: can.Message) -> int:
    """The communication type: bits 28..24."""
    return msg.arbitration_id >> 24


def uint(x: float, low: float, high: float) -> int:
    """The manual's float_to_uint, rounded (see docs/devices/cybergear.md)."""
    return round((min(max(x, low), high) - low) * 65535 / (high - low))


COMMANDS = {"j1/position": 0.5, "j1/velocity": 0.0, "j1/kp": 20.0, "j1/kd": 1.0, "j1/effort": 1.5}


def test_one_type_every_motor_id_and_the_host_id_from_the_bus(channel: str, clock: FakeClock,
                                                              registry: Registry) -> None:
    with rig(cg_yaml(channel, bus_parameters="host_id: 0x21"), registry, clock) as r:
        frames = drain(r.listener)
        run(r, clock, 0.1, {f"j{n}/position": 0.0 for n in (1, 2, 127)})
        frames += drain(r.listener)
        for n in (1, 2, 127):
            mine = [m for m in frames if m.arbitration_id & 0xFF == n and kind(m) != 2]
            # activation: run_mode 0 (type 18), then enable (type 3), host id in bits 15..8
            assert [(hex(m.arbitration_id), bytes(m.data).hex()) for m in mine[:2]] == [
                (hex(0x12_00_21_00 | n), "0570000000000000"), (hex(0x03_00_21_00 | n), "00" * 8)]
            replies = [m for m in frames if kind(m) == 2 and (m.arbitration_id >> 8) & 0xFF == n]
            assert replies and all(m.arbitration_id & 0xFF == 0x21 and m.is_extended_id
                                   for m in replies)
            assert r.system.snapshot()["devices"][f"m{n}"]["health"] == "ok"


def test_the_torque_goes_in_the_commands_id_the_rest_big_endian(channel: str, clock: FakeClock,
                                                                registry: Registry) -> None:
    with rig(cg_yaml(channel, motors=(5,)), registry, clock) as r:
        drain(r.listener)
        commands = {"j5/position": 0.5, "j5/velocity": -1.25, "j5/kp": 20.0, "j5/kd": 1.0}
        for effort in (1.5, -12.0, 40.0):
            run(r, clock, 0.004, {**commands, "j5/effort": effort})
            sent = [m for m in drain(r.listener) if kind(m) == 1]
            assert sent
            last = sent[-1]
            assert last.arbitration_id & 0xFF == 5
            assert (last.arbitration_id >> 8) & 0xFFFF == uint(effort, -12, 12)
            data = bytes(last.data)
            assert data == (uint(0.5, -4 * math.pi, 4 * math.pi).to_bytes(2, "big")
                            + uint(-1.25, -30, 30).to_bytes(2, "big")
                            + uint(20, 0, 500).to_bytes(2, "big") + uint(1, 0, 5).to_bytes(2, "big"))
            decoded = DB.get_message_by_name("Motion_Control").decode(data)
            assert decoded["velocity"] == pytest.approx(-1.25, abs=60 / 65535)
        assert r.system.devices[0].clamped >= 1  # 40 N m: clamped at the id field's 12


def test_mode_and_fault_bits_come_from_the_reply_id_and_a_fault_report_follows(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    # raw 2 in the id's fault bits is bit 17, over-current; in the report's word, bit 1
    sim = "fault: [[0.2, 2], [0.5, 0]]"
    with rig(cg_yaml(channel, motors=(1, 2), sim=sim), registry, clock) as r:
        seen: list[tuple[float, str | None]] = []
        frames: list[can.Message] = []
        for _ in range(40):
            run(r, clock, 0.02, COMMANDS)
            frames += drain(r.listener)
            snap = r.system.snapshot()["devices"]["m1"]
            seen.append((snap["mode"], snap["fault"]))
        assert ("over_current, driver_chip_fault" in {f for _, f in seen})
        assert seen[-1] == (2.0, None)  # run mode, the fault cleared
        assert r.system.snapshot()["devices"]["m2"]["faults"] == 0
        ids = [m.arbitration_id for m in frames if kind(m) == 2 and (m.arbitration_id >> 8) & 0xFF == 1]
        assert {(i >> 16) & 0x3F for i in ids} == {0, 2} and {i >> 22 & 3 for i in ids} == {2}
        reports = [m for m in frames if kind(m) == 21]
        assert [(hex(m.arbitration_id), int.from_bytes(m.data[:4], "little")) for m in reports] == [
            (hex(0x15_00_01_FD), 2), (hex(0x15_00_01_FD), 0)]  # on the fault, and as it cleared
        streams = r.system.snapshot()["devices"]["m1"]["streams"]
        assert streams["fault_report"]["kind"] == "event" and streams["fault_report"]["rx"] == 2
        assert not streams["fault_report"]["counts_for_health"]


def test_parameters_read_by_index_on_one_message_both_ways(channel: str, clock: FakeClock,
                                                           registry: Registry) -> None:
    with rig(cg_yaml(channel, motors=(3,)), registry, clock) as r:
        run(r, clock, 0.5, {"j3/position": 0.8, "j3/kp": 30.0, "j3/kd": 1.0})
        frames = drain(r.listener)
        requests = [m for m in frames if kind(m) == 17 and m.arbitration_id & 0xFF == 3]
        replies = [m for m in frames if kind(m) == 17 and m.arbitration_id & 0xFFFF == 0x03FD]
        assert {bytes(m.data[:2]) for m in requests} == {b"\x19\x70", b"\x1c\x70", b"\x05\x70"}
        assert {(m.arbitration_id >> 8) & 0xFF for m in requests} == {HOST}
        assert len(replies) == len(requests)
        device = r.system.snapshot()["devices"]["m3"]
        assert device["bus_voltage"] == 24.0 and device["run_mode"] == 0.0
        assert device["mech_position"] == pytest.approx(r.system.get_state("j3/position"), abs=0.05)
        assert device["mcu_uid"] == 0 and isinstance(device["mcu_uid"], int)
        for query in r.queries.snapshot()["m3"].values():
            assert query["answered"] >= 1 and query["failed"] == 0


def test_set_zero_clear_fault_and_stop_at_exit_and_from_the_watchdog(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    with rig(cg_yaml(channel, motors=(4,)), registry, clock) as r:
        run(r, clock, 0.6, {"j4/position": 1.0, "j4/kp": 40.0, "j4/kd": 1.0})
        assert r.system.get_state("j4/position") == pytest.approx(1.0, abs=0.05)
        drain(r.listener)
        assert r.system.act("m4", "set_zero").sent
        r.system.act("m4", "clear_fault")
        r.sim.pump()
        frames = drain(r.listener)
        assert [(hex(m.arbitration_id), bytes(m.data).hex()) for m in frames if kind(m) != 2] == [
            (hex(0x06_00_FD_04), "0100000000000000"), (hex(0x04_00_FD_04), "0100000000000000")]
        r.system.read()
        assert r.system.get_state("j4/position") == pytest.approx(0.0, abs=1e-3)
        safe = r.system.devices[0].safe_frames()
        assert [(hex(m.arbitration_id), bytes(m.data).hex()) for m in safe] == [
            (hex(0x01_00_00_00 | uint(0, -12, 12) << 8 | 4),
             "".join(f"{x:04x}" for x in (uint(0, -4 * math.pi, 4 * math.pi), uint(0, -30, 30),
                                          0, 0))),
            (hex(0x04_00_FD_04), "00" * 8)]
        r.system.deactivate()
        r.sim.pump()
        stops = [m for m in drain(r.listener) if kind(m) == 4]
        assert [bytes(m.data).hex() for m in stops] == ["00" * 8]
        r.system.read()
        assert r.system.get_state("m4/mode") == 0.0  # reset mode, from the reply's id


def test_a_motor_id_beyond_the_field_and_a_second_motor_on_one_id_are_refused(
        registry: Registry) -> None:
    from canplug import CanSystem, load_config_text

    for motors, message in (((1, 256), "node id 256 does not fit the 8-bit node id field"),
                            ((1, 1), "collision")):
        text = cg_yaml("unused", motors=motors).replace("name: m1, type: cybergear, node_id: 1,"
                                                        " joint: j1}\n  - {name: m1",
                                                        "name: m1, type: cybergear, node_id: 1,"
                                                        " joint: j1}\n  - {name: other")
        text = text.replace("joint: j1}\n  - {name: other, type: cybergear, node_id: 1, joint: j1",
                            "joint: j1}\n  - {name: other, type: cybergear, node_id: 1, joint: k1")
        with pytest.raises(ConfigError, match=message):
            CanSystem(load_config_text(text), registry.device_types)


def test_two_hosts_on_one_bus_one_motor_each(channel: str, clock: FakeClock,
                                             registry: Registry) -> None:
    """The host id is a device parameter: a motor set to answer another host
    (host_id 0x10) is told apart by it (its replies' bits 7..0)."""
    text = cg_yaml(channel, motors=(1, 2)).replace(
        "name: m2, type: cybergear, node_id: 2, joint: j2",
        "name: m2, type: cybergear, node_id: 2, joint: j2, parameters: {host_id: 0x10}")
    with rig(text, registry, clock) as r:
        run(r, clock, 0.1, {"j1/position": 0.0, "j2/position": 0.0})
        frames = drain(r.listener)
        assert {m.arbitration_id & 0xFF for m in frames
                if kind(m) == 2 and (m.arbitration_id >> 8) & 0xFF == 2} == {0x10}
        assert all(r.system.snapshot()["devices"][d]["health"] == "ok" for d in ("m1", "m2"))


# ---- the command line, as a user runs the example -----------------------------------------

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "cybergear3.yaml"


def _cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120, check=False)


def test_act_sends_each_action_on_its_29_bit_id(tmp_path: Path) -> None:
    config = tmp_path / "cg.yaml"
    config.write_text(EXAMPLE.read_text(encoding="utf-8").replace(
        "channel: canplug-cybergear3", f"channel: canplug-cybergear3-act-{tmp_path.name}"),
        encoding="utf-8")
    for action, ident, payload in (("set_zero", 0x06_00_FD_02, "0100000000000000"),
                                   ("clear_fault", 0x04_00_FD_02, "0100000000000000"),
                                   ("operation_mode", 0x12_00_FD_02, "0570000000000000"),
                                   ("enable", 0x03_00_FD_02, "0000000000000000")):
        acted = _cli("act", config, "knee", action, cwd=tmp_path)
        assert acted.returncode == 0, acted.stderr
        assert f"knee: sent {action} on wire id 0x{ident:X}" in acted.stdout, acted.stdout
        assert f"payload {payload}" in acted.stdout
    unknown = _cli("act", config, "knee", "fly", cwd=tmp_path)
    assert unknown.returncode == 2 and "known:" in unknown.stderr
    assert len(unknown.stderr.strip().splitlines()) == 1 and "Traceback" not in unknown.stderr


def test_scan_finds_the_motors_by_their_parameter_reads(channel: str, clock: FakeClock,
                                                        registry: Registry) -> None:
    """``canplug scan`` hears the replies whose ids carry data (masked), and
    sends nothing that could move a motor (queries only: types 17 and 0)."""
    from canplug import CanSystem, load_config_text
    from canplug.config_model import BusSpec
    from canplug.sim import simulate_system
    from canplug.tools.scan import parse_nodes, scan_bus

    system = CanSystem(load_config_text(cg_yaml(channel, motors=(1, 5))), registry.device_types,
                       clock=clock, watchdog_thread=False)
    sim = simulate_system(system, clock=clock)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        result = scan_bus(registry.device_types["cybergear"],
                          BusSpec(name="scan", interface="virtual", channel=channel),
                          parse_nodes("0-7"), timeout_s=0.05, clock=clock, idle=sim.pump)
        assert [n.node_id for n in result.found] == [1, 5]
        assert sorted(result.found[0].answered) == ["device_id", "mech_pos", "run_mode", "vbus"]
        assert result.found[0].state["bus_voltage"] == 24.0
        assert {kind(m) for m in drain(listener) if m.arbitration_id & 0xFF != HOST} <= {0, 17}
    finally:
        sim.close()
        listener.shutdown()
