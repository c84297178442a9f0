"""The broadcast pattern (the IMU), several buses, and the quadruped example
end to end (in-process under a FakeClock, and ``canplug run`` as a subprocess).

The IMU (``canplug_imu``) broadcasts IMU_Orientation (0x300 + node, 8 bytes,
every 10 ms), IMU_AngularRate (0x310 + node, 6 bytes, 10 ms) and
IMU_Acceleration (0x320 + node, 6 bytes, 20 ms), each its own stream with a
stale timeout of 3 DBC cycles. In the IMU rig, cycle ``k`` pumps the inline
simulator at k ms (a broadcast due then goes out), then 1 ms passes, then
``read()`` drains: a frame sent at t ms is read at t + 1 ms.
"""

from __future__ import annotations

import json
import math
import warnings
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from canplug import CanSystem, ConfigError, FakeClock, Registry, load_config_text
from canplug.app import build_app
from canplug.budget import analyse
from canplug.sim import SimImu, Simulation, simulate_system
from canplug.sim.sensors import imu_values, power_board_values

from conftest import EXAMPLES, drain

ORIENTATION, ANGULAR_RATE, ACCELERATION = 0x301, 0x311, 0x321  # node 1
IMU_IDS = {ORIENTATION, ANGULAR_RATE, ACCELERATION}
STREAMS = ["orientation", "angular_rate", "acceleration"]
IMU_INTERFACES = ["orientation.w", "orientation.x", "orientation.y", "orientation.z",
                  "angular_velocity.x", "angular_velocity.y", "angular_velocity.z",
                  "linear_acceleration.x", "linear_acceleration.y", "linear_acceleration.z"]
QUADRUPED = EXAMPLES / "quadruped.yaml"
QUAD_DEVICES = ["fl_hip", "fl_knee", "fr_hip", "fr_knee", "rl_hip", "rl_knee", "rr_hip", "rr_knee",
                "imu", "power"]


def _imu_yaml(channel: str, *, imu: str = "", actuator: bool = False, simulate: bool = True) -> str:
    extra = f", {imu}" if imu else ""
    return (
        f"bus: {{name: front, interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        "loop: {rate_hz: 1000}\n"
        "devices:\n"
        f"  - {{name: imu, type: canplug_imu, node_id: 1{extra}}}\n"
        + ("  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n" if actuator else "")
        + f"simulate: {'true' if simulate else 'false'}\n"
    )


class _ImuRig:
    """A system with the simulated IMU under a FakeClock (see the module docstring)."""

    def __init__(self, text: str, clock: FakeClock, registry: Registry) -> None:
        self.clock = clock
        self.system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                                watchdog_thread=False)
        self.sim: Simulation = simulate_system(self.system)
        self.system.configure()
        self.system.activate()
        self.k = 0
        self.health: list[str] = []  # per cycle: the IMU's health judged by that cycle's read()

    def cycle(self) -> None:
        self.sim.pump()
        self.clock.advance(0.001)
        self.system.read()
        self.health.append(self.system.device("imu").health_state.value)
        self.k += 1

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.cycle()

    def close(self) -> None:
        self.system.shutdown()
        self.sim.close()


@pytest.fixture
def imu_rig(channel: str, clock: FakeClock, registry: Registry,
            listener_bus: can.BusABC) -> Iterator[_ImuRig]:
    rig = _ImuRig(_imu_yaml(channel), clock, registry)
    yield rig
    rig.close()


def _runs(values: list[str]) -> list[tuple[str, int]]:
    """(value, first index) of each run of equal values; index i is read i + 1 (ms)."""
    out: list[tuple[str, int]] = []
    for i, value in enumerate(values):
        if not out or out[-1][0] != value:
            out.append((value, i + 1))
    return out


# ---- broadcast: the IMU ---------------------------------------------------------------------

def test_imu_streams_go_stale_after_three_dbc_cycles(registry: Registry, channel: str) -> None:
    system = CanSystem(load_config_text(_imu_yaml(channel)), registry.device_types)
    imu = system.device("imu")
    assert [s.name for s in imu.streams] == STREAMS
    assert [s.route.wire_id for s in imu.streams] == [ORIENTATION, ANGULAR_RATE, ACCELERATION]
    assert [s.route.codec.cycle_time_ms for s in imu.streams] == [10, 10, 20]
    assert [s.freshness.stale_timeout_ns for s in imu.streams] == [30_000_000, 30_000_000, 60_000_000]
    # lost: the type's lost timeout (500 ms), at least 5 stale timeouts
    assert [s.freshness.lost_timeout_ns for s in imu.streams] == [500_000_000] * 3
    assert {s.freshness.max_missed for s in imu.streams} == {None}  # nothing is expected of it
    assert imu.command_route is None and imu.queries == []


def test_sim_imu_broadcasts_at_its_dbc_rates(imu_rig: _ImuRig, listener_bus: can.BusABC) -> None:
    imu_rig.run(1000)  # pumps at 0..999 ms
    frames = drain(listener_bus)
    assert Counter(m.arbitration_id for m in frames) == {ORIENTATION: 100, ANGULAR_RATE: 100,
                                                        ACCELERATION: 50}
    assert {m.arbitration_id: m.dlc for m in frames} == {ORIENTATION: 8, ANGULAR_RATE: 6, ACCELERATION: 6}
    sim_imu = imu_rig.sim.device("imu")
    assert isinstance(sim_imu, SimImu)
    # every frame on the bus is the simulator's: the host sent none
    assert sim_imu.frames_sent == len(frames) == 250
    imu = imu_rig.system.device("imu")
    assert [s.rx for s in imu.streams] == [100, 100, 50]
    assert imu.rx == 250
    bus = imu_rig.system.snapshot()["buses"]["front"]
    assert (bus["rx"], bus["decoded"], bus["unknown_id"], bus["malformed"], bus["tx"]) == (250, 250, 0, 0, 0)


def test_imu_values_land_in_the_state_interfaces(imu_rig: _ImuRig) -> None:
    system = imu_rig.system
    norms: list[float] = []
    for _ in range(500):
        imu_rig.cycle()
        q = [system.get_state(f"imu/orientation.{c}") for c in "wxyz"]
        norms.append(math.sqrt(sum(v * v for v in q)))
    assert all(abs(n - 1.0) < 1e-4 for n in norms), max(abs(n - 1.0) for n in norms)
    # pumped last at 499 ms: orientation and rate sent at 490 ms, acceleration at 480 ms
    expected = {**imu_values(0.49)}
    expected.update({k: v for k, v in imu_values(0.48).items() if k.startswith("linear_acceleration")})
    steps = {"orientation": 1 / 32767, "angular_velocity": 0.001, "linear_acceleration": 0.001}
    for name in IMU_INTERFACES:
        step = steps[name.split(".")[0]]
        assert system.get_state(f"imu/{name}") == pytest.approx(expected[name], abs=step / 2 + 1e-9), name
    assert system.get_state("imu/angular_velocity.z") == pytest.approx(0.2)
    assert system.get_state("imu/linear_acceleration.z") == pytest.approx(9.81, abs=0.02)
    assert imu_rig.health[-1] == "ok"
    # the values move: the body yaws at 0.2 rad/s
    z_at_490 = system.get_state("imu/orientation.z")
    imu_rig.run(500)
    assert system.get_state("imu/orientation.z") == pytest.approx(imu_values(0.99)["orientation.z"],
                                                                   abs=1 / 65534 + 1e-9)
    assert system.get_state("imu/orientation.z") - z_at_490 > 0.04


def test_the_imus_old_interface_names_work_with_one_warning(imu_rig: _ImuRig) -> None:
    """The IMU's interfaces were renamed to ros2_control's IMU sensor
    broadcaster names; the old ones still read the same value, for one
    release, each warning once."""
    system = imu_rig.system
    imu_rig.run(50)
    with pytest.warns(FutureWarning, match=r"'imu/orientation_z' is now called 'imu/orientation\.z'"):
        old = system.get_state("imu/orientation_z")
    assert old == system.get_state("imu/orientation.z")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second use is quiet
        assert system.get_state("imu/orientation_z") == old
    with pytest.warns(FutureWarning, match="linear_acceleration_x"):
        handle = system.state_handle("imu/linear_acceleration_x")
    assert handle.name == "imu/linear_acceleration.x"
    assert handle.value == system.get_state("imu/linear_acceleration.x")
    assert "imu/orientation_z" not in system.state_interface_names
    with pytest.raises(KeyError, match="no state interface 'imu/orientation_q'"):
        system.get_state("imu/orientation_q")


def test_engine_never_transmits_to_the_imu(channel: str, clock: FakeClock, registry: Registry,
                                           listener_bus: can.BusABC) -> None:
    system = CanSystem(load_config_text(_imu_yaml(channel, actuator=True, simulate=False)),
                       registry.device_types, clock=clock, watchdog_thread=False)
    system.configure()
    try:
        system.activate()
        system.set_command("j1/position", 0.5)
        for _ in range(200):
            system.read()
            system.write()
            clock.advance(0.001)
        frames = drain(listener_bus)
        # m1's enter-motor-mode frame and its 200 commands, nothing on an IMU id
        assert len(frames) == 201
        assert {m.arbitration_id for m in frames} == {1}
        assert system.device("imu").tx == 0
        assert system.device("m1").tx == 200  # commands (lifecycle frames are not counted)
    finally:
        system.shutdown()


def test_silent_imu_goes_stale_then_lost_and_recovers(channel: str, clock: FakeClock,
                                                      registry: Registry) -> None:
    rig = _ImuRig(_imu_yaml(channel, imu="sim: {silent: [[0.1, 1.0]]}"), clock, registry)
    try:
        rig.run(130)
        # Last frames before the silence: orientation and rate at 90 ms (read 91),
        # acceleration at 80 ms (read 81). Stale 30 ms / 60 ms later.
        messages = rig.system.snapshot()["devices"]["imu"]["streams"]
        assert list(messages) == STREAMS
        assert {n: m["health"] for n, m in messages.items()} == {
            "orientation": "stale", "angular_rate": "stale", "acceleration": "ok"}
        assert {n: m["rx"] for n, m in messages.items()} == {
            "orientation": 10, "angular_rate": 10, "acceleration": 5}
        assert {n: m["age_s"] for n, m in messages.items()} == {
            "orientation": pytest.approx(0.039), "angular_rate": pytest.approx(0.039),
            "acceleration": pytest.approx(0.049)}
        assert rig.system.snapshot()["devices"]["imu"]["health"] == "stale"  # the worst stream
        rig.run(455)  # to read 585
        messages = rig.system.snapshot()["devices"]["imu"]["streams"]
        assert {n: m["health"] for n, m in messages.items()} == {
            "orientation": "stale", "angular_rate": "stale", "acceleration": "lost"}
        assert rig.system.snapshot()["devices"]["imu"]["health"] == "lost"
        rig.run(615)  # to read 1200; broadcasts again from 1000 ms
        # ok after 3 good frames of every stream (recover_after 3): start-up at
        # read 41, again at 1041; stale at 122 (orientation), lost at 582
        # (acceleration, 500 ms after read 81)
        assert _runs(rig.health) == [("lost", 1), ("ok", 41), ("stale", 122), ("lost", 582),
                                     ("ok", 1041)]
        imu = rig.system.device("imu")
        assert (imu.counters().stale_events, imu.counters().lost_events, imu.counters().recoveries) == \
            (3, 3, 3)
        messages = rig.system.snapshot()["devices"]["imu"]["streams"]
        assert {m["health"] for m in messages.values()} == {"ok"}
    finally:
        rig.close()


# ---- several buses ----------------------------------------------------------------------

def _buses_yaml(channel: str, devices: list[str], *, simulate: bool = False, head: str = "") -> str:
    """Buses ``a`` and ``b`` on channels derived from ``channel``; ``devices``
    are flow mappings."""
    return (
        (head or
         "buses:\n"
         f"  - {{name: a, interface: virtual, channel: {channel}-a, bitrate: 1000000}}\n"
         f"  - {{name: b, interface: virtual, channel: {channel}-b, bitrate: 1000000}}\n")
        + "loop: {rate_hz: 1000}\n"
        "devices:\n"
        + "".join(f"  - {d}\n" for d in devices)
        + f"simulate: {'true' if simulate else 'false'}\n"
    )


# pairs of devices whose wire ids collide on one bus
COLLIDING = [
    pytest.param("{name: left, type: cubemars_ak80_9, node_id: 1, joint: l}",
                 "{name: right, type: cubemars_ak70_10, node_id: 1, joint: r}",
                 "wire id 0x1 collision: device 'left' message MIT_Command and device 'right' "
                 "message MIT_Command", id="same node id"),
    # (offset ranges overlapping within a type, or an IMU at node 0x101 meeting a power
    # board's ids, are node ids the IMU's 16 ids of room cannot carry: refused before, by
    # test_a_node_id_past_the_room_of_its_type_is_refused_whatever_the_bus)
    pytest.param("{name: imu, type: canplug_imu, node_id: 1}",
                 "{name: axis, type: odrive_position, node_id: 24}",
                 "wire id 0x301 collision: device 'imu' message IMU_Orientation and device 'axis' "
                 "message Heartbeat", id="offset and shift ranges overlap across types"),
]


def test_a_node_id_past_the_id_limit_of_its_type_is_refused_whatever_the_bus(
        registry: Registry, channel: str) -> None:
    for node in (1248, 0x601):  # the IMU's acceleration, 0x320 + node, past 0x7FF
        spec = load_config_text(_buses_yaml(channel, [f"{{name: imu, type: canplug_imu, "
                                                      f"node_id: {node}, bus: b}}"]))
        with pytest.raises(ConfigError) as info:
            CanSystem(spec, registry.device_types)
        assert "expected at most 0x7FF for an 11-bit id" in info.value.message
        assert info.value.key_path == "devices[0].node_id"
    # past its next message's id (0x310 - 0x300) but alone on its bus: its ids are its own
    CanSystem(load_config_text(_buses_yaml(channel, ["{name: imu, type: canplug_imu, node_id: 16, "
                                                     "bus: b}"])), registry.device_types)


def _on(device: str, bus: str) -> str:
    return device[:-1] + f", bus: {bus}}}"


@pytest.mark.parametrize(("first", "second", "message"), COLLIDING)
def test_colliding_wire_ids_on_one_bus_are_refused(registry: Registry, channel: str, first: str,
                                                   second: str, message: str) -> None:
    spec = load_config_text(_buses_yaml(channel, [_on(first, "a"), _on(second, "a")]))
    with pytest.raises(ConfigError) as info:
        CanSystem(spec, registry.device_types)
    assert message in info.value.message
    assert "(bus a)" in info.value.message
    assert info.value.key_path == "devices[1].node_id"


@pytest.mark.parametrize(("first", "second", "message"), COLLIDING)
def test_the_same_wire_ids_on_two_buses_are_accepted(registry: Registry, channel: str, first: str,
                                                     second: str, message: str) -> None:
    spec = load_config_text(_buses_yaml(channel, [_on(first, "a"), _on(second, "b")]))
    system = CanSystem(spec, registry.device_types)
    assert [d.bus for d in system.devices] == ["a", "b"]


def test_identical_devices_on_two_buses_are_accepted(registry: Registry, channel: str) -> None:
    devices = [f"{{name: {kind}_{bus}, type: {kind_type}, node_id: 1, bus: {bus}{joint}}}"
               for bus in ("a", "b")
               for kind, kind_type, joint in (("m", "cubemars_ak80_9", f", joint: j_{bus}"),
                                              ("imu", "canplug_imu", ""),
                                              ("power", "canplug_power_board", ""))]
    system = CanSystem(load_config_text(_buses_yaml(channel, devices)), registry.device_types)
    ids = {bus: sorted(r.wire_id for d in system.devices if d.bus == bus for r in d.routes())
           for bus in ("a", "b")}
    assert ids["a"] == ids["b"] == [0x0, 0x1, 0x301, 0x311, 0x321, 0x401, 0x411, 0x419]


def test_device_without_bus_among_several_buses_is_refused(channel: str) -> None:
    text = _buses_yaml(channel, ["{name: m1, type: cubemars_ak80_9, node_id: 1, bus: a}",
                                 "{name: m2, type: cubemars_ak80_9, node_id: 2}"])
    with pytest.raises(ConfigError) as info:
        load_config_text(text, file="two.yaml")
    assert info.value.key_path == "devices[1]"
    assert "missing 'bus'" in info.value.message
    assert "['a', 'b']" in info.value.message
    assert info.value.line == 7  # the device's line


def test_unknown_bus_name_is_refused(channel: str) -> None:
    text = _buses_yaml(channel, ["{name: m1, type: cubemars_ak80_9, node_id: 1, bus: c}"])
    with pytest.raises(ConfigError) as info:
        load_config_text(text)
    assert info.value.key_path == "devices[0].bus"
    assert info.value.message == "expected a bus of this configuration (['a', 'b']), found 'c'"


def test_bus_and_buses_together_are_refused(channel: str) -> None:
    head = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            f"buses:\n  - {{name: a, interface: virtual, channel: {channel}-a}}\n")
    text = _buses_yaml(channel, ["{name: m1, type: cubemars_ak80_9, node_id: 1}"], head=head)
    with pytest.raises(ConfigError) as info:
        load_config_text(text)
    assert info.value.key_path == "buses"
    assert info.value.message == "expected either 'bus' or 'buses', found both"


def test_duplicate_bus_names_are_refused(channel: str) -> None:
    head = ("buses:\n"
            f"  - {{name: a, interface: virtual, channel: {channel}-a}}\n"
            f"  - {{name: a, interface: virtual, channel: {channel}-b}}\n")
    text = _buses_yaml(channel, ["{name: m1, type: cubemars_ak80_9, node_id: 1, bus: a}"], head=head)
    with pytest.raises(ConfigError) as info:
        load_config_text(text)
    assert info.value.key_path == "buses[1].name"
    assert "duplicate bus name 'a'" in info.value.message


def test_snapshot_has_each_bus_with_its_own_counters(channel: str, clock: FakeClock,
                                                     registry: Registry) -> None:
    # m_a on bus a and m_b on bus b share node id 1 (and so wire ids); n_b is node 2 on b
    text = _buses_yaml(channel, ["{name: m_a, type: cubemars_ak80_9, node_id: 1, bus: a, joint: ja}",
                                 "{name: m_b, type: cubemars_ak80_9, node_id: 1, bus: b, joint: jb}",
                                 "{name: n_b, type: cubemars_ak80_9, node_id: 2, bus: b, joint: kb}"],
                       simulate=True)
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    sim = simulate_system(system)
    assert [n.channel for n in sim.networks] == [f"{channel}-a", f"{channel}-b"]
    system.configure()
    try:
        system.activate()
        sim.pump()
        for joint, position in (("ja", 1.0), ("jb", -1.0), ("kb", 0.0)):
            system.set_command(f"{joint}/position", position)
            system.set_command(f"{joint}/kp", 20.0)
            system.set_command(f"{joint}/kd", 1.0)
        cycles = 300
        for _ in range(cycles):
            clock.advance(0.001)
            system.read()
            system.write()
            sim.pump()
        clock.advance(0.001)
        system.read()
        snapshot = system.snapshot()
        assert set(snapshot["buses"]) == {"a", "b"}
        a, b = snapshot["buses"]["a"], snapshot["buses"]["b"]
        # enter-motor-mode plus one command per cycle per device, each answered
        assert (a["tx"], a["rx"], a["decoded"]) == (1 + cycles, 1 + cycles, 1 + cycles)
        assert (b["tx"], b["rx"], b["decoded"]) == (2 * (1 + cycles), 2 * (1 + cycles), 2 * (1 + cycles))
        for bus in (a, b):
            assert (bus["unknown_id"], bus["malformed"], bus["tx_errors"]) == (0, 0, 0)
        devices = snapshot["devices"]
        assert {n: (d["bus"], d["health"], d["rx"]) for n, d in devices.items()} == {
            "m_a": ("a", "ok", 1 + cycles), "m_b": ("b", "ok", 1 + cycles), "n_b": ("b", "ok", 1 + cycles)}
        # the same wire ids, kept apart: each joint follows its own command
        assert snapshot["joints"]["ja"]["position"] > 0.5
        assert snapshot["joints"]["jb"]["position"] < -0.5
    finally:
        system.shutdown()
        sim.close()


def test_budget_has_one_entry_per_bus(registry: Registry, channel: str) -> None:
    text = _buses_yaml(channel, ["{name: m_a, type: cubemars_ak80_9, node_id: 1, bus: a, joint: ja}",
                                 "{name: imu, type: canplug_imu, node_id: 1, bus: a}",
                                 "{name: m_b, type: cubemars_ak80_9, node_id: 1, bus: b, joint: jb}",
                                 "{name: n_b, type: cubemars_ak80_9, node_id: 2, bus: b, joint: kb}",
                                 "{name: power, type: canplug_power_board, node_id: 1, bus: b}"])
    budgets = analyse(CanSystem(load_config_text(text), registry.device_types))
    assert [b.bus for b in budgets] == ["a", "b"]
    a, b = budgets

    def flows(budget: Any) -> list[tuple[str, str, str, int, float]]:
        return [(f.device, f.direction, f.message, f.data_bytes, f.frames_per_s) for f in budget.flows]

    assert flows(a) == [
        ("m_a", "tx", "MIT_Command", 8, 1000.0),
        ("m_a", "rx", "MIT_Reply", 8, 1000.0),
        ("imu", "rx", "IMU_Orientation", 8, 100.0),
        ("imu", "rx", "IMU_AngularRate", 6, 100.0),
        ("imu", "rx", "IMU_Acceleration", 6, 50.0),
    ]
    # the status query at 10 Hz (a remote frame carries no data); firmware is asked once
    assert flows(b)[4:] == [("power", "tx", "status request", 0, 10.0),
                            ("power", "rx", "status response", 6, 10.0)]
    assert [f.device for f in b.flows[:4]] == ["m_b", "m_b", "n_b", "n_b"]
    assert a.frames_per_s == 2250.0
    assert b.frames_per_s == 4020.0
    assert a.error is None and b.error is None


# ---- the quadruped example -------------------------------------------------------------------

def _quadruped_copy(tmp_path: Path, channel: str) -> Path:
    text = QUADRUPED.read_text(encoding="utf-8")
    for bus in ("front", "rear"):
        assert f"channel: canplug-quad-{bus}," in text
        text = text.replace(f"channel: canplug-quad-{bus},", f"channel: {channel}-{bus},")
    path = tmp_path / "quadruped.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def test_quadruped_end_to_end(tmp_path: Path, channel: str, registry: Registry) -> None:
    app = build_app(_quadruped_copy(tmp_path, channel), registry, clock=FakeClock())
    assert app.sim is not None
    assert [b.bus for b in app.budgets] == ["front", "rear"]
    app.start()
    try:
        app.loop.run(cycles=1500)
        first = app.snapshot()
        app.loop.run(cycles=1500)
        final = app.snapshot()
    finally:
        app.stop()
    assert final["loop"]["cycles"] == 3000
    assert final["loop"]["overruns"] == 0
    devices = final["devices"]
    assert list(devices) == QUAD_DEVICES
    assert {n: d["health"] for n, d in devices.items()} == {n: "ok" for n in QUAD_DEVICES}
    for name in QUAD_DEVICES[:8]:
        assert (devices[name]["tx"], devices[name]["missed"]) == (3000, 0), name
    assert {n: d["bus"] for n, d in devices.items()} == {
        **{n: "front" for n in ("fl_hip", "fl_knee", "fr_hip", "fr_knee", "imu")},
        **{n: "rear" for n in ("rl_hip", "rl_knee", "rr_hip", "rr_knee", "power")}}
    imu, power = devices["imu"], devices["power"]
    for snapshot in (first, final):
        for name in IMU_INTERFACES:
            assert isinstance(snapshot["devices"]["imu"][name], float), name
        for name in ("bus_voltage", "current", "temperature", "state_of_charge"):
            assert isinstance(snapshot["devices"]["power"][name], float), name
    # values move with time: the last broadcasts at 1.49 s / 2.99 s, the last
    # status answers at 1.4 s / 2.9 s (0.01 A steps)
    for snapshot, t_imu, t_power in ((first, 1.49, 1.4), (final, 2.99, 2.9)):
        assert snapshot["devices"]["imu"]["orientation.z"] == pytest.approx(
            imu_values(t_imu)["orientation.z"], abs=1 / 65534 + 1e-9)
        assert snapshot["devices"]["power"]["current"] == pytest.approx(
            power_board_values(t_power)["current"], abs=0.005 + 1e-9)
    assert imu["orientation.z"] - first["devices"]["imu"]["orientation.z"] > 0.1
    assert power["current"] - first["devices"]["power"]["current"] > 0.4
    assert (power["firmware_major"], power["firmware_minor"], power["firmware_patch"]) == (1.0, 4.0, 2.0)
    assert power["queries"]["status"]["sent"] == power["queries"]["status"]["answered"] == 30
    assert power["queries"]["status"]["failed"] == 0
    assert power["queries"]["firmware"]["sent"] == power["queries"]["firmware"]["answered"] == 1
    assert set(final["buses"]) == {"front", "rear"}
    for name, bus in final["buses"].items():
        assert (bus["malformed"], bus["unknown_id"], bus["tx_errors"], bus["dispatch_errors"]) == \
            (0, 0, 0, 0), name
        assert bus["healthy"] is True, name
    # per bus: the front carries the IMU (250 frames/s), the rear the status query (20 frames/s)
    front_budget, rear_budget = (final["buses"][b]["load_percent_budget"] for b in ("front", "rear"))
    assert front_budget > rear_budget


def test_canplug_run_quadruped_json(tmp_path: Path, channel: str) -> None:
    """Issue 3's done criterion: ``canplug run examples/quadruped.yaml
    --duration 3 --json`` exits 0 and ends with 10 devices ok (real time)."""
    config = _quadruped_copy(tmp_path, channel)
    result = subprocess.run(
        [sys.executable, "-m", "canplug", "run", config.name, "--duration", "3", "--json"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert "error:" not in result.stderr
    final: dict[str, Any] = json.loads(result.stdout.splitlines()[-1])
    devices = final["devices"]
    assert list(devices) == QUAD_DEVICES
    assert {n: d["health"] for n, d in devices.items()} == {n: "ok" for n in QUAD_DEVICES}, \
        {n: (d["health"], d["missed"], d.get("queries")) for n, d in devices.items()}
    assert devices["power"]["firmware_major"] == 1.0
    assert set(final["buses"]) == {"front", "rear"}
