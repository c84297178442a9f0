"""CanSystem: lifecycle frames, command validity, state interfaces, freshness,
missed replies, payload routing, snapshot, wire-id validation."""

from __future__ import annotations

import math
from collections.abc import Iterator

import can
import pytest

from canplug import CanSystem, ConfigError, FakeClock, LifecycleError, Registry, ReturnType, load_config_text
from canplug.sim import Simulation, simulate_system
from canplug.system import LifecycleState

from conftest import arm_yaml, drain

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
POSITION_LSB = 25 / 65535


@pytest.fixture
def fresh_system(channel: str, clock: FakeClock, registry: Registry) -> Iterator[CanSystem]:
    """Four AK80-9 devices at node ids 1..4, unconfigured, no simulator."""
    system = CanSystem(load_config_text(arm_yaml(channel)), registry.device_types, clock=clock)
    yield system
    system.shutdown()


def _sent(bus: can.BusABC) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in drain(bus)]


def _set_positions(system: CanSystem, joints: list[str], value: float = 0.0) -> None:
    for joint in joints:
        system.set_command(f"{joint}/position", value)


ALL_JOINTS = ["j1", "j2", "j3", "j4"]


def _lifecycle(system: CanSystem) -> str:
    return system.lifecycle.value


# ---- lifecycle -------------------------------------------------------------

def test_lifecycle_frames_on_the_bus(fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    system = fresh_system
    assert _lifecycle(system) == "unconfigured"
    assert system.configure() is ReturnType.OK
    assert _lifecycle(system) == "inactive"
    assert _sent(listener_bus) == []
    assert system.activate() is ReturnType.OK
    assert _lifecycle(system) == "active"
    assert _sent(listener_bus) == [(node, ENTER) for node in (1, 2, 3, 4)]
    assert system.deactivate() is ReturnType.OK
    assert _lifecycle(system) == "inactive"
    assert _sent(listener_bus) == [(node, EXIT) for node in (1, 2, 3, 4)]


def test_shutdown_from_active_exits_motor_mode(fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    system = fresh_system
    system.configure()
    system.activate()
    drain(listener_bus)
    assert system.shutdown() is ReturnType.OK
    assert system.lifecycle is LifecycleState.FINALIZED
    assert _sent(listener_bus) == [(node, EXIT) for node in (1, 2, 3, 4)]
    assert system.shutdown() is ReturnType.OK  # safe twice, sends nothing more
    assert _sent(listener_bus) == []


def test_shutdown_from_inactive_sends_nothing(fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    fresh_system.configure()
    fresh_system.shutdown()
    assert _sent(listener_bus) == []


def test_read_before_configure_raises(fresh_system: CanSystem) -> None:
    with pytest.raises(LifecycleError) as info:
        fresh_system.read()
    assert str(info.value) == "expected lifecycle state inactive or active, found unconfigured"
    with pytest.raises(LifecycleError, match="^expected lifecycle state inactive or active, found unconfigured$"):
        fresh_system.write()
    with pytest.raises(LifecycleError, match="^expected lifecycle state inactive, found unconfigured$"):
        fresh_system.activate()
    with pytest.raises(LifecycleError, match="^expected lifecycle state active, found unconfigured$"):
        fresh_system.deactivate()


def test_read_after_shutdown_raises(fresh_system: CanSystem) -> None:
    fresh_system.configure()
    fresh_system.shutdown()
    with pytest.raises(LifecycleError, match="found finalized$"):
        fresh_system.read()
    with pytest.raises(LifecycleError, match="^expected lifecycle state unconfigured, found finalized$"):
        fresh_system.configure()


def test_write_when_inactive_sends_nothing(fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    system = fresh_system
    system.configure()
    _set_positions(system, ALL_JOINTS, 0.5)
    assert system.write() is ReturnType.OK
    assert _sent(listener_bus) == []
    assert all(device.tx == 0 for device in system.devices)
    system.activate()
    drain(listener_bus)
    system.deactivate()
    drain(listener_bus)
    assert system.write() is ReturnType.OK
    assert _sent(listener_bus) == []


# ---- command validity ------------------------------------------------------

def test_unset_required_command_sends_no_frame(fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    system = fresh_system
    system.configure()
    system.activate()
    drain(listener_bus)
    assert math.isnan(system.get_command("j4/position"))  # required: no default
    assert system.get_command("j4/kp") == 0.0  # defaulted
    _set_positions(system, ["j1", "j2", "j3"], 1.0)
    assert system.write() is ReturnType.OK
    sent = _sent(listener_bus)
    assert [wire for wire, _ in sent] == [1, 2, 3]
    # position 1.0 with every other command at its default 0
    assert all(data == bytes.fromhex("8A3D800000000800") for _, data in sent)
    m4 = system.device("m4")
    assert m4.tx == 0
    assert m4.last_command is None
    assert system.device("m1").last_command == {
        "position": 1.0, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.0}


def test_nan_command_sends_no_frame_and_clears_last_command(
        fresh_system: CanSystem, listener_bus: can.BusABC) -> None:
    system = fresh_system
    system.configure()
    system.activate()
    _set_positions(system, ALL_JOINTS, 0.0)
    system.write()
    drain(listener_bus)
    assert system.device("m2").last_command is not None
    system.set_command("j2/position", math.nan)
    assert system.write() is ReturnType.OK
    assert [wire for wire, _ in _sent(listener_bus)] == [1, 3, 4]
    assert system.device("m2").last_command is None
    assert system.device("m2").tx == 1
    # a non-finite defaulted command blocks the frame too
    system.set_command("j3/kd", math.inf)
    system.write()
    assert [wire for wire, _ in _sent(listener_bus)] == [1, 4]
    assert system.device("m3").last_command is None
    # setting it again resumes
    system.set_command("j2/position", 0.25)
    system.set_command("j3/kd", 0.5)
    system.write()
    assert [wire for wire, _ in _sent(listener_bus)] == [1, 2, 3, 4]
    last = system.device("m2").last_command
    assert last is not None
    assert last["position"] == 0.25


def test_unknown_interface_names_known_ones(fresh_system: CanSystem) -> None:
    with pytest.raises(KeyError, match=r"no command interface 'j9/position'; known: \['j1/effort'"):
        fresh_system.set_command("j9/position", 1.0)
    with pytest.raises(KeyError, match=r"no state interface 'j1/torque'; known: \['j1/effort'"):
        fresh_system.get_state("j1/torque")


# ---- read ----------------------------------------------------------------

def test_read_copies_feedback_into_state_interfaces(sim_system: tuple[CanSystem, Simulation]) -> None:
    system, sim = sim_system
    positions = [0.5, -1.0, 2.0, -3.25]
    for actuator, position in zip(sim.devices, positions, strict=True):
        actuator.physics.position = position
    sim.devices[0].physics.temperature_c = 47.4
    assert math.isnan(system.get_state("j1/position"))  # nothing read yet
    _set_positions(system, ALL_JOINTS, 0.0)
    system.write()
    sim.pump()
    assert system.read() is ReturnType.OK
    for joint, position in zip(ALL_JOINTS, positions, strict=True):
        assert abs(system.get_state(f"{joint}/position") - position) <= POSITION_LSB / 2
        assert abs(system.get_state(f"{joint}/velocity")) < 0.03
    assert system.get_state("m1/temperature") == 47.0
    assert system.get_state("m2/temperature") == 25.0
    assert system.get_state("m1/error_code") == 0.0
    snapshot = system.snapshot()
    assert snapshot["joints"]["j3"]["position"] == system.get_state("j3/position")
    assert snapshot["devices"]["m1"]["temperature"] == 47.0


def test_state_interfaces_only_change_on_read(sim_system: tuple[CanSystem, Simulation]) -> None:
    system, sim = sim_system
    system.read()
    before = system.get_state("j1/position")
    sim.devices[0].physics.position = 1.5
    _set_positions(system, ALL_JOINTS)
    system.write()
    sim.pump()
    assert system.get_state("j1/position") == before
    system.read()
    assert abs(system.get_state("j1/position") - 1.5) <= POSITION_LSB / 2


def _cycle(system: CanSystem, clock: FakeClock, sim: Simulation | None) -> None:
    clock.advance(0.001)
    system.read()
    system.write()
    if sim is not None:
        sim.pump()


def test_silent_device_goes_stale_then_lost(sim_system: tuple[CanSystem, Simulation], clock: FakeClock,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    system, sim = sim_system
    m2 = system.device("m2")
    assert m2.freshness.stale_timeout_ns == 20_000_000
    assert m2.freshness.lost_timeout_ns == 500_000_000
    # this test is about the timeouts; staleness by missed replies is in test_health.py
    m2.freshness.max_missed = None
    _set_positions(system, ALL_JOINTS)
    for _ in range(3):
        _cycle(system, clock, sim)
    assert {d["health"] for d in system.snapshot()["devices"].values()} == {"ok"}
    # m2's firmware stops answering; the reply to its last command is still queued
    monkeypatch.setattr(sim.devices[1], "handle", lambda msg, now_ns: None)
    _cycle(system, clock, sim)
    assert m2.stamp_ns == clock.now_ns()  # its last feedback, drained just now
    health: list[str] = []
    for elapsed_ms in range(1, 521):
        _cycle(system, clock, sim)
        devices = system.snapshot()["devices"]
        health.append(devices["m2"]["health"])
        assert devices["m2"]["age_s"] == pytest.approx(elapsed_ms / 1000)
        assert devices["m2"]["has_fresh_rx"] == (devices["m2"]["health"] == "ok")
        for other in ("m1", "m3", "m4"):
            assert devices[other]["health"] == "ok", (other, elapsed_ms)
    first_stale = health.index("stale") + 1
    first_lost = health.index("lost") + 1
    assert 20 <= first_stale <= 21, health[:25]
    assert set(health[: first_stale - 1]) == {"ok"}
    assert 500 <= first_lost <= 501
    assert set(health[first_stale - 1: first_lost - 1]) == {"stale"}
    assert set(health[first_lost - 1:]) == {"lost"}
    # every silent command was missed, the others answered (the last one's
    # miss is known at the next read, when the next command's reply is due)
    assert m2.missed == 519
    assert all(system.device(n).missed == 0 for n in ("m1", "m3", "m4"))


def test_missed_counts_commands_without_reply(sim_system: tuple[CanSystem, Simulation],
                                             clock: FakeClock) -> None:
    system, sim = sim_system
    _set_positions(system, ALL_JOINTS)
    _cycle(system, clock, sim)
    _cycle(system, clock, sim)
    assert [d.missed for d in system.devices] == [0, 0, 0, 0]
    # no reply to the commands of cycles 3 and 4 (the simulator is not pumped):
    # cycle 3's is missed once a reply could only be cycle 4's (the read of cycle 5)
    _cycle(system, clock, None)
    _cycle(system, clock, None)
    assert [d.missed for d in system.devices] == [0, 0, 0, 0]
    _cycle(system, clock, None)
    assert [d.missed for d in system.devices] == [1, 1, 1, 1]
    # the simulator answers the three queued commands: cycle 4's reply is late
    # (cycle 5's went out first), cycle 5's on time; cycle 3's was written off
    sim.pump()
    _cycle(system, clock, sim)
    _cycle(system, clock, sim)
    assert [(d.missed, d.late) for d in system.devices] == [(1, 1)] * 4
    assert system.snapshot()["devices"]["m3"]["missed"] == 1


def test_never_answered_device_is_lost(fresh_system: CanSystem, clock: FakeClock) -> None:
    fresh_system.configure()
    fresh_system.activate()
    fresh_system.read()
    entry = fresh_system.snapshot()["devices"]["m1"]
    assert entry["health"] == "lost"
    assert entry["age_s"] is None
    assert entry["has_fresh_rx"] is False


class _TransientRecvBus(can.BusABC):
    """Receive fails on the first call only; sends are accepted and dropped."""

    def __init__(self) -> None:
        self.failures = 1
        super().__init__(channel="transient")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.failures:
            self.failures -= 1
            raise can.CanOperationError("No buffer space available")
        return None, False


def test_read_recovers_after_a_transient_receive_failure(channel: str, clock: FakeClock,
                                                         registry: Registry) -> None:
    system = CanSystem(load_config_text(arm_yaml(channel)), registry.device_types, clock=clock,
                       bus_factory=lambda spec: _TransientRecvBus())
    try:
        system.configure()
        assert system.read() is ReturnType.ERROR
        assert system.read_errors == 1
        # the receive path works again: read() reports OK (no send happened since)
        assert system.read() is ReturnType.OK
        assert system.read_errors == 1
    finally:
        system.shutdown()


# ---- payload routing -------------------------------------------------------

def test_reply_for_unknown_driver_id_is_counted_unknown(sim_system: tuple[CanSystem, Simulation],
                                                       listener_bus: can.BusABC) -> None:
    system, _ = sim_system
    system.read()
    before = system.snapshot()["buses"]["can0"]
    listener_bus.send(can.Message(arbitration_id=0, is_extended_id=False,
                                  data=bytes.fromhex("63 80 00 80 08 00 41 00")))  # driver 99
    system.read()
    after = system.snapshot()["buses"]["can0"]
    assert after["unknown_id"] == before["unknown_id"] + 1
    assert after["decoded"] == before["decoded"]
    assert after["malformed"] == before["malformed"]
    assert all(device.rx == 1 for device in system.devices)


def test_reply_too_short_for_the_node_id_is_malformed(sim_system: tuple[CanSystem, Simulation],
                                                      listener_bus: can.BusABC) -> None:
    system, _ = sim_system
    system.read()
    before = system.snapshot()["buses"]["can0"]
    listener_bus.send(can.Message(arbitration_id=0, is_extended_id=False, data=b""))
    system.read()
    after = system.snapshot()["buses"]["can0"]
    assert after["malformed"] == before["malformed"] + 1
    assert after["unknown_id"] == before["unknown_id"]
    assert after["last_error"] == "malformed frame 0x0: MIT_Reply: 0 bytes do not hold 'driver_id'"


def test_reply_lacking_required_signals_is_malformed(sim_system: tuple[CanSystem, Simulation],
                                                     listener_bus: can.BusABC) -> None:
    system, _ = sim_system
    system.read()
    position = system.get_state("j1/position")
    before = system.snapshot()["buses"]["can0"]
    listener_bus.send(can.Message(arbitration_id=0, is_extended_id=False, data=bytes.fromhex("01 FF FF")))
    system.read()
    after = system.snapshot()["buses"]["can0"]
    assert after["malformed"] == before["malformed"] + 1
    assert after["last_error"] == "malformed frame 0x0: m1: MIT_Reply of 3 bytes lacks signal 'velocity'"
    assert system.get_state("j1/position") == position
    assert system.device("m1").rx == 1


def test_reply_is_routed_by_driver_id(sim_system: tuple[CanSystem, Simulation],
                                      listener_bus: can.BusABC) -> None:
    system, _ = sim_system
    system.read()
    # driver 3, position raw 0xFFFF = +12.5, 6-byte short firmware reply
    listener_bus.send(can.Message(arbitration_id=0, is_extended_id=False,
                                  data=bytes.fromhex("03 FF FF 80 08 00")))
    system.read()
    assert system.get_state("j3/position") == pytest.approx(12.5)
    assert system.get_state("m3/temperature") == 25.0  # optional: kept from the last full reply
    assert system.device("m3").rx == 2
    assert [system.device(n).rx for n in ("m1", "m2", "m4")] == [1, 1, 1]


# ---- snapshot ------------------------------------------------------------

def test_snapshot_shape(sim_system: tuple[CanSystem, Simulation], clock: FakeClock) -> None:
    system, _ = sim_system
    system.read()
    clock.advance(0.005)
    snapshot = system.snapshot()
    assert {"lifecycle", "devices", "joints", "buses"} <= set(snapshot)
    assert snapshot["lifecycle"] == "active"
    assert set(snapshot["devices"]) == {"m1", "m2", "m3", "m4"}
    assert set(snapshot["joints"]) == set(ALL_JOINTS)
    assert set(snapshot["buses"]) == {"can0"}
    m1 = snapshot["devices"]["m1"]
    for key in ("type", "joint", "node_id", "health", "age_s", "has_fresh_rx", "transport_healthy",
                "rx", "tx", "missed", "clamped", "temperature", "error_code"):
        assert key in m1, key
    assert m1["type"] == "cubemars_ak80_9"
    assert (m1["joint"], m1["node_id"]) == ("j1", 1)
    assert m1["age_s"] == pytest.approx(0.005)
    assert m1["has_fresh_rx"] is True
    j1 = snapshot["joints"]["j1"]
    assert {"position", "velocity", "effort", "command_position", "command_kp"} <= set(j1)
    assert j1["command_position"] is None  # NaN is not JSON
    bus = snapshot["buses"]["can0"]
    for key in ("rx", "decoded", "unknown_id", "malformed", "error_frames", "remote",
                "dispatch_errors", "tx", "tx_errors", "healthy", "last_error"):
        assert key in bus, key
    assert bus["decoded"] == 4
    assert bus["tx"] == 4


# ---- wire-id validation ------------------------------------------------------

def _devices_yaml(channel: str, devices: list[tuple[str, str, int]]) -> str:
    lines = "\n".join(f"  - {{name: {name}, type: {kind}, node_id: {node}}}" for name, kind, node in devices)
    return f"bus: {{interface: virtual, channel: {channel}}}\ndevices:\n{lines}\n"


def test_same_node_id_twice_is_a_wire_id_collision(channel: str, registry: Registry) -> None:
    spec = load_config_text(_devices_yaml(channel, [
        ("left", "cubemars_ak80_9", 3), ("right", "cubemars_ak80_9", 3)]))
    with pytest.raises(ConfigError) as info:
        CanSystem(spec, registry.device_types)
    text = str(info.value)
    assert "'left'" in text and "'right'" in text
    assert "wire id 0x3 collision" in text
    assert info.value.key_path == "devices[1].node_id"


def test_same_node_id_on_different_models_collides(channel: str, registry: Registry) -> None:
    spec = load_config_text(_devices_yaml(channel, [
        ("hip", "cubemars_ak80_9", 2), ("knee", "cubemars_ak60_6", 2)]))
    with pytest.raises(ConfigError, match=r"wire id 0x2 collision: device 'hip' .* device 'knee'"):
        CanSystem(spec, registry.device_types)


def test_node_id_zero_collides_with_the_reply_id(channel: str, registry: Registry) -> None:
    spec = load_config_text(_devices_yaml(channel, [("m0", "cubemars_ak80_9", 0)]))
    with pytest.raises(ConfigError, match=r"wire id 0x0 collision: device 'm0' message MIT_Command "
                                          r"and device 'm0' message MIT_Reply"):
        CanSystem(spec, registry.device_types)


def test_different_models_share_the_reply_id(channel: str, clock: FakeClock, registry: Registry) -> None:
    spec = load_config_text(_devices_yaml(channel, [
        ("a", "cubemars_ak80_9", 1), ("b", "cubemars_ak60_6", 2), ("c", "cubemars_ak10_9", 3)]))
    system = CanSystem(spec, registry.device_types, clock=clock)
    assert {d.feedback_route.wire_id for d in system.devices if d.feedback_route} == {0}
    sim = simulate_system(system)
    try:
        system.configure()
        system.activate()
        for actuator, position in zip(sim.devices, (0.5, 1.0, 1.5), strict=True):
            actuator.physics.position = position
        sim.pump()
        system.read()
        assert [d.rx for d in system.devices] == [1, 1, 1]
        for name, position in (("a", 0.5), ("b", 1.0), ("c", 1.5)):
            assert abs(system.get_state(f"{name}/position") - position) <= POSITION_LSB / 2
        assert system.snapshot()["buses"]["can0"]["unknown_id"] == 0
    finally:
        system.shutdown()
        sim.close()
