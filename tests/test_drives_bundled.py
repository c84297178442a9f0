"""The bundled YAML-only drives (issue 21), MyActuator RMD-X and Damiao DM-J,
on the generic simulator under a fake clock: every reply and query
answered on its own multiplexed frame, faults from the state nibble and the
status-1 bit mask, the lifecycle's frames on the wire, values as cantools
decodes them then the declared scale."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import cantools
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.errors import ConfigError
from canplug.query_scheduler import QueryScheduler
from canplug.sim import GenericSim, Simulation, simulate_system

DEG = math.pi / 180


def rmd_yaml(channel: str, extra_device: str = "", sim: str = "") -> str:
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
            "loop: {rate_hz: 500}\n"
            "devices:\n"
            f"  - {{name: base, type: rmdx_position, node_id: 1, joint: j1, sim: {{{sim}}}}}\n"
            "  - {name: wheel, type: rmdx_velocity, node_id: 2, joint: j2}\n"
            "  - {name: arm, type: rmdx_torque, node_id: 3, joint: j3,"
            " interface_scales: {effort: {scale: 2.0}}}\n" + extra_device + "simulate: true\n")


def dm_yaml(channel: str, sim: str = "") -> str:
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
            "loop: {rate_hz: 1000}\n"
            "devices:\n"
            f"  - {{name: hip, type: damiao_dm_j8009, node_id: 1, joint: hip, sim: {{{sim}}}}}\n"
            "  - {name: knee, type: damiao_dm_j4340, node_id: 2, joint: knee}\n"
            "  - {name: ankle, type: damiao_dm_j4310, node_id: 3, joint: ankle,"
            " message_addressing: {DM_Feedback: {scheme: fixed, wire_id: 0x13}}}\n"
            "simulate: true\n")


@dataclass
class Rig:
    """A system, its inline simulation, its query scheduler (started) and a
    listener on the bus that sees every frame."""

    system: CanSystem
    sim: Simulation
    listener: can.BusABC
    queries: QueryScheduler


@contextmanager
def rig(text: str, registry: Registry, clock: FakeClock) -> Iterator[Rig]:
    """The :class:`Rig` of configuration ``text``, active."""
    spec = load_config_text(text)
    system = CanSystem(spec, registry.device_types, clock=clock, watchdog_thread=False)
    sim = simulate_system(system, models=registry.sim_models)
    listener = can.Bus(interface="virtual", channel=spec.bus_specs[0].channel,
                       receive_own_messages=False)
    try:
        system.configure()
        system.activate()
        queries = QueryScheduler(system)
        queries.start()
        yield Rig(system, sim, listener, queries)
    finally:
        system.shutdown()
        sim.close()
        listener.shutdown()


def run(r: Rig, clock: FakeClock, seconds: float, commands: dict[str, float]) -> None:
    """A control loop at the configuration's rate for ``seconds``."""
    period = 1 / r.system.spec.loop.rate_hz
    for _ in range(round(seconds / period)):
        clock.advance(period)
        r.sim.pump()
        r.system.read()
        r.queries.service()
        for name, value in commands.items():
            r.system.set_command(name, value)
        r.system.write()
        r.sim.pump()


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


RMD_COMMANDS = {"j1/position": 1.0, "j2/velocity": 0.5, "j3/effort": 0.0}


# ---- MyActuator RMD-X -----------------------------------------------------------------


def test_rmdx_queries_on_the_command_id_are_answered_as_queries(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """Issue 21, item 1: the status-1 request on 0x140 + id was answered with
    a status-2 reply (0 of 54). Every query now gets its own frame."""
    with rig(rmd_yaml(channel), registry, clock) as r:
        system, sim = r.system, r.sim
        assert isinstance(sim.device("base"), GenericSim)
        run(r, clock, 2.0, RMD_COMMANDS)
        for name, counters in r.queries.snapshot().items():
            for query, c in counters.items():
                assert c["sent"] >= (1 if query == "version" else 19), (name, query, c)
                # one may still be in flight at the end
                assert c["answered"] >= c["sent"] - 1 and c["failed"] == 0, (name, query, c)
        for device in system.devices:
            assert device.missed == 0 and device.health_state.value == "ok", device.name
            assert device.stream_named("reply").rx >= 999
        assert system.get_state("base/voltage") == pytest.approx(48.0)  # the type's sim value
        assert system.get_state("base/firmware_date") == 20220206


def test_rmdx_joints_follow_their_control_law_in_radians(channel: str, clock: FakeClock,
                                                         registry: Registry) -> None:
    with rig(rmd_yaml(channel), registry, clock) as r:
        system, sim = r.system, r.sim
        run(r, clock, 1.0, RMD_COMMANDS)
        # position: 1 rad = 57.3 deg, reported in whole degrees by the reply
        assert system.get_state("j1/position") == pytest.approx(57 * DEG)
        assert system.get_state("base/fine_position") == pytest.approx(1.0, abs=1e-3)  # 0.01 deg
        # velocity 0.5 rad/s = 28.6 deg/s, reported in whole deg/s; the position its integral
        assert system.get_state("j2/velocity") == pytest.approx(29 * DEG)
        assert system.get_state("j2/position") > 0.3
        assert math.isfinite(system.get_state("j3/effort"))


def test_rmdx_frames_are_cantools_frames_with_the_declared_scale(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    with rig(rmd_yaml(channel), registry, clock) as r:
        system, sim, listener = r.system, r.sim, r.listener
        run(r, clock, 0.2, RMD_COMMANDS)
        db = cantools.database.load_file(str(system.device("base").device_type.spec.dbc))
        frames = drain(listener)
        sent = [f for f in frames if f.arbitration_id == 0x141 and f.data[0] == 0xA4]
        assert sent, "no position command"
        request = db.get_message_by_name("RMD_Request").decode(bytes(sent[-1].data))
        assert request["position_target"] == pytest.approx(1.0 / DEG, abs=0.005)  # 57.30 deg
        replies = [f for f in frames if f.arbitration_id == 0x241 and f.data[0] == 0xA4]
        reply = db.get_message_by_name("RMD_Reply").decode(bytes(replies[-1].data),
                                                           decode_choices=False)
        system.read()
        assert system.get_state("j1/position") == reply["angle"] * (math.pi / 180)
        effort = [f for f in frames if f.arbitration_id == 0x143 and f.data[0] == 0xA1]
        assert effort, "no torque command"
        current = db.get_message_by_name("RMD_Request").decode(bytes(effort[-1].data))
        assert current["torque_current"] == pytest.approx(0.0)


def test_rmdx_status1_bitmask_fault_comes_by_query(channel: str, clock: FakeClock,
                                                   registry: Registry) -> None:
    text = rmd_yaml(channel, sim="fault: [[0.5, 22]]")  # 0x16: stall, low voltage, over current
    with rig(text, registry, clock) as r:
        system, sim = r.system, r.sim
        run(r, clock, 0.4, RMD_COMMANDS)
        assert system.device("base").fault is None
        run(r, clock, 0.6, RMD_COMMANDS)
        assert system.device("base").fault == "motor_stall, low_voltage, over_current"
        assert system.get_state("base/error_state") == 22
        assert system.device("wheel").fault is None  # a fault costs its device alone


def test_rmdx_motor_off_at_exit_and_from_the_watchdog(channel: str, clock: FakeClock,
                                                      registry: Registry) -> None:
    text = rmd_yaml(channel).replace("loop: {rate_hz: 500}",
                                     "loop: {rate_hz: 500}\ntx: {command_timeout_ms: 50}")
    with rig(text, registry, clock) as r:
        system, sim, listener = r.system, r.sim, r.listener
        run(r, clock, 0.1, RMD_COMMANDS)
        drain(listener)
        clock.advance(0.06)
        assert system.check_watchdog()
        frames = drain(listener)
        offs = {f.arbitration_id for f in frames if f.data[0] == 0x80}
        assert offs == {0x141, 0x142, 0x143}
        zeroed = [f for f in frames if f.arbitration_id == 0x142 and f.data[0] == 0xA2]
        assert zeroed and bytes(zeroed[0].data[4:8]) == bytes(4)  # the zero command: speed 0
        sim.pump()
        system.read()
        assert system.device("base").stream_named("motor_off_echo").rx == 1
        run(r, clock, 0.1, RMD_COMMANDS)  # commands again: the drive's loop restarts
        drain(listener)
        system.deactivate()
        offs = [f.arbitration_id for f in drain(listener) if f.data[0] == 0x80]
        assert sorted(offs) == [0x141, 0x142, 0x143]


def test_rmdx_action_echoes_warn_nothing_and_set_zero_answers(
        channel: str, clock: FakeClock, registry: Registry,
        caplog: pytest.LogCaptureFixture) -> None:
    """Issue 21, item 2: a stream only actions owe (an echo) never warns lost."""
    with caplog.at_level(logging.WARNING, logger="canplug.health"), \
            rig(rmd_yaml(channel), registry, clock) as r:
        system, sim = r.system, r.sim
        run(r, clock, 1.5, RMD_COMMANDS)
        base = system.device("base")
        assert not [r.getMessage() for r in caplog.records], caplog.records
        echo = base.stream_named("stop_echo")
        assert not echo.counts_for_health and echo.freshness.state.value == "ok"
        system.act("base", "set_zero")
        sim.pump()
        system.read()
        zero = base.stream_named("zero_offset")
        assert zero.rx == 1 and base.missed == 0
        run(r, clock, 1.0, RMD_COMMANDS)
        assert not caplog.records


def test_rmdx_a_device_whose_device_type_cannot_be_served_is_refused(registry: Registry) -> None:
    """check refuses a simulated device the model cannot serve, and says why:
    here a status query whose request is the position command's own frame."""
    base = registry.device_types["rmdx_position"]
    spec = base.spec
    feedback = dict(spec.feedback)
    feedback["status1"] = feedback["status1"].model_copy(update={"payload": {"command": 164}})
    from canplug import DeviceType

    broken = DeviceType(spec.model_copy(update={"name": "rmdx_broken", "feedback": feedback}))
    text = ("bus: {interface: virtual, channel: never-opened}\n"
            "devices:\n  - {name: base, type: rmdx_broken, node_id: 1}\nsimulate: true\n")
    system = CanSystem(load_config_text(text), {"rmdx_broken": broken})
    from canplug.sim import sim_devices

    with pytest.raises(ConfigError) as err:
        sim_devices(system)
    message = str(err.value)
    assert err.value.key_path == "devices[0].type"
    assert "cannot serve" in message and "query 'status1'" in message
    assert "command 'position'" in message


# ---- Damiao DM-J ----------------------------------------------------------------------

DM_COMMANDS = {**{f"{j}/kp": 20.0 for j in ("hip", "knee", "ankle")},
               **{f"{j}/kd": 1.0 for j in ("hip", "knee", "ankle")},
               "hip/position": 0.5, "knee/position": -0.5, "ankle/position": 0.25}


def test_damiao_feedback_routed_by_the_id_nibble_and_an_own_master_id(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    with rig(dm_yaml(channel), registry, clock) as r:
        system, sim, listener = r.system, r.sim, r.listener
        run(r, clock, 1.0, DM_COMMANDS)
        for name, target in (("hip", 0.5), ("knee", -0.5), ("ankle", 0.25)):
            device = system.device(name)
            assert device.health_state.value == "ok" and device.missed == 0, name
            assert system.get_state(f"{name}/position") == pytest.approx(target, abs=0.01)
            assert system.get_state(f"{name}/state") == 1  # enabled: no fault
            assert device.fault is None
        ids = {f.arbitration_id for f in drain(listener)}
        assert {0x01, 0x02, 0x03, 0x00, 0x13} <= ids  # commands, shared and own master ids


def test_damiao_state_nibble_is_a_code_fault_zero_and_one_are_not(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    with rig(dm_yaml(channel, sim="fault: [[0.3, 8], [0.6, 0]]"), registry, clock) as r:
        system, sim = r.system, r.sim
        run(r, clock, 0.25, DM_COMMANDS)
        assert system.device("hip").fault is None
        run(r, clock, 0.2, DM_COMMANDS)
        assert system.device("hip").fault == "over_voltage"
        assert system.device("knee").fault is None
        run(r, clock, 0.3, DM_COMMANDS)
        assert system.device("hip").fault is None  # back to 1: enabled, no fault
        system.deactivate()
        sim.pump()
        system.read()
        assert system.get_state("hip/state") == 0  # disabled: no fault either
        assert system.device("hip").fault is None


def test_damiao_lifecycle_frames_and_set_zero(channel: str, clock: FakeClock,
                                              registry: Registry) -> None:
    with rig(dm_yaml(channel), registry, clock) as r:
        system, sim, listener = r.system, r.sim, r.listener
        enables = [f for f in drain(listener) if bytes(f.data) == bytes([0xFF] * 7 + [0xFC])]
        assert sorted(f.arbitration_id for f in enables) == [1, 2, 3]
        run(r, clock, 1.0, DM_COMMANDS)
        system.act("hip", "set_zero")
        run(r, clock, 0.05, {**DM_COMMANDS, "hip/kp": 0.0, "hip/kd": 0.0,
                                       "hip/position": 0.0})
        assert system.get_state("hip/position") == pytest.approx(0.0, abs=0.01)
        drain(listener)
        system.deactivate()
        disables = [f for f in drain(listener) if bytes(f.data) == bytes([0xFF] * 7 + [0xFD])]
        assert sorted(f.arbitration_id for f in disables) == [1, 2, 3]


def test_damiao_per_model_ranges_decode_as_cantools_with_them(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    with rig(dm_yaml(channel), registry, clock) as r:
        system, sim, listener = r.system, r.sim, r.listener
        run(r, clock, 0.5, {**DM_COMMANDS, "hip/velocity": 20.0})
        hip = system.device("hip").device_type.spec
        assert hip.signal_ranges["DM_Feedback.torque"].maximum == 54
        frames = [f for f in drain(listener) if f.arbitration_id == 0 and (f.data[0] & 0xF) == 1]
        db = cantools.database.load_file(str(hip.dbc))
        message = db.get_message_by_name("DM_Feedback")
        raw = message.decode(bytes(frames[-1].data), scaling=False)
        # the DM-J8009's range: 12 bits over -54..54 N m, 16 bits over -12.5..12.5 rad
        system.read()
        assert system.get_state("hip/effort") == pytest.approx(-54 + raw["torque"] * 108 / 4095)
        assert system.get_state("hip/position") == pytest.approx(
            -12.5 + raw["position"] * 25 / 65535)


def test_damiao_a_shared_master_id_holds_node_ids_up_to_15(registry: Registry) -> None:
    text = ("bus: {interface: virtual, channel: never-opened}\n"
            "devices:\n  - {name: m, type: damiao_dm_j4310, node_id: 17}\n")
    with pytest.raises(ConfigError) as err:
        CanSystem(load_config_text(text), registry.device_types)
    assert err.value.key_path == "devices[0].node_id"
    assert "expected a node id 0 to 15, found 17" in err.value.message
    assert "message_addressing" in err.value.message
    own = text.replace("node_id: 17}", "node_id: 17, message_addressing: "
                                       "{DM_Feedback: {scheme: fixed, wire_id: 0x21}}}")
    CanSystem(load_config_text(own), registry.device_types)  # its own master id: fine


def test_rmdx_a_slow_loop_coalescing_keeps_every_kind_of_answer(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """At 5 Hz a drain finds two status-1 answers and one of each other kind
    on 0x241: coalescing keeps the newest of each kind and hands them over
    oldest first, so none is taken for an out-of-order frame and dropped (the
    multi-turn angle answer was, found by the oracle suite)."""
    text = rmd_yaml(channel).replace("loop: {rate_hz: 500}", "loop: {rate_hz: 5}")
    with rig(text, registry, clock) as r:
        for _ in range(5):  # a 200 ms cycle, the queries serviced in its idle time
            r.system.read()
            for name, value in RMD_COMMANDS.items():
                r.system.set_command(name, value)
            r.system.write()
            for _ in range(200):
                clock.advance(0.001)
                r.queries.service()
                r.sim.pump()
        r.system.read()
        base = r.system.device("base")
        assert r.system.buses["can0"].counters.coalesced > 0
        for stream in ("status1", "status2", "fine_angle", "reply"):
            assert base.stream_named(stream).rx >= 4, stream
        assert base.out_of_order == 0
        assert r.system.get_state("base/fine_position") == pytest.approx(1.0, abs=1e-3)
