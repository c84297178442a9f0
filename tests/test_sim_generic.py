"""The generic simulator model: a device type with no simulator of its own
is simulated from its declaration (broadcasts, queries, replies, a joint
whose position follows its position target through a lag)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from canplug import CanSystem, FakeClock, Registry
from canplug.config import load_system
from canplug.errors import ConfigError
from canplug.query_scheduler import QueryScheduler
from canplug.sim import GenericSim, Simulation, simulate_system

DBC = '''VERSION ""

NS_ :

BS_:

BU_: Host Servo

BO_ 256 Cmd: 4 Host
 SG_ position : 0|16@1- (0.001,0) [-32.768|32.767] "rad" Servo
 SG_ velocity : 16|16@1- (0.01,0) [-327.68|327.67] "rad/s" Servo

BO_ 384 Fb: 6 Servo
 SG_ position : 0|16@1- (0.001,0) [-32.768|32.767] "rad" Host
 SG_ velocity : 16|16@1- (0.01,0) [-327.68|327.67] "rad/s" Host
 SG_ temperature : 32|8@1+ (1,-40) [-40|215] "degC" Host
 SG_ error : 40|8@1+ (1,0) [0|255] "" Host

BO_ 512 Status: 2 Servo
 SG_ supply : 0|16@1+ (0.01,10) [10|60] "V" Host

BO_ 768 Version: 1 Servo
 SG_ major : 0|8@1+ (1,0) [0|255] "" Host

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 512 10;
'''

TYPE = '''name: plain_servo
dbc: servo.dbc
addressing: {scheme: offset}
feedback:
  fb: {message: Fb, kind: reply}
  status: {message: Status, kind: broadcast}
  version: {message: Version, kind: query, remote: true, rate_hz: 10, timeout_ms: 20}
commands:
  cmd: {message: Cmd, reply: fb}
state_interfaces:
  position: {signal: position, stream: fb}
  velocity: {signal: velocity, stream: fb}
  temperature: {signal: temperature, scope: device}
  supply: {signal: supply, scope: device}
  firmware: {signal: major, scope: device}
command_interfaces:
  position: {signal: position}
  velocity: {signal: velocity, default: 0}
faults:
  error: {signal: error}
'''


def _write(tmp_path: Path, channel: str, sim: str = "") -> Path:
    (tmp_path / "servo.dbc").write_text(DBC, encoding="utf-8")
    (tmp_path / "servo.yaml").write_text(TYPE, encoding="utf-8")
    config = tmp_path / "config.yaml"
    config.write_text(
        "device_types: [servo.yaml]\n"
        f"bus: {{interface: virtual, channel: {channel}}}\n"
        "loop: {rate_hz: 1000}\n"
        f"devices:\n  - {{name: s1, type: plain_servo, node_id: 1, sim: {{{sim}}}}}\n"
        "simulate: true\n", encoding="utf-8")
    return config


@pytest.fixture
def rig(tmp_path: Path, channel: str, clock: FakeClock,
        registry: Registry) -> Iterator[tuple[CanSystem, Simulation]]:
    loaded = load_system(_write(tmp_path, channel, "lag_ms: 20, fault: [[0.5, 7]]"),
                         registry.device_types, clock=clock)
    system = loaded.system
    sim = simulate_system(system, models=registry.sim_models)
    system.configure()
    system.activate()
    try:
        yield system, sim
    finally:
        system.shutdown()
        sim.close()


def _run(system: CanSystem, sim: Simulation, clock: FakeClock, seconds: float,
         position: float) -> None:
    queries = QueryScheduler(system)
    queries.start()
    for _ in range(round(seconds * 1000)):
        clock.advance(0.001)
        sim.pump()
        system.read()
        queries.service()
        system.set_command("s1/position", position)
        system.write()


def test_a_type_without_a_simulator_gets_the_generic_model(rig: tuple[CanSystem, Simulation]) -> None:
    _, sim = rig
    assert isinstance(sim.device("s1"), GenericSim)


def test_state_follows_the_same_named_command_through_a_first_order_lag(
        rig: tuple[CanSystem, Simulation], clock: FakeClock) -> None:
    system, sim = rig
    _run(system, sim, clock, 0.020, 1.0)
    # the first command (written at 1 ms) is applied at the next pump (2 ms); the
    # last reply read was made at 20 ms: 18 ms of a 20 ms time constant
    assert system.get_state("s1/position") == pytest.approx(1 - math.exp(-18 / 20), abs=1e-3)
    _run(system, sim, clock, 0.2, 1.0)
    assert system.get_state("s1/position") == pytest.approx(1.0, abs=0.002)
    assert system.get_state("s1/velocity") == pytest.approx(0.0)  # commanded 0


def test_replies_broadcasts_and_queries_come_as_declared(rig: tuple[CanSystem, Simulation],
                                                          clock: FakeClock) -> None:
    system, sim = rig
    _run(system, sim, clock, 0.1, 0.0)
    device = system.device("s1")
    assert device.missed == 0
    assert device.stream_named("fb").rx >= 99  # a reply to every command
    assert 9 <= device.stream_named("status").rx <= 11  # every 10 ms
    assert device.stream_named("version").rx >= 1  # the query answered


def test_signals_it_cannot_derive_stay_neutral(rig: tuple[CanSystem, Simulation],
                                               clock: FakeClock) -> None:
    system, sim = rig
    _run(system, sim, clock, 0.05, 0.3)
    assert system.get_state("s1/temperature") == 25.0  # the joint's: ambient, no torque
    assert system.get_state("s1/supply") == 10.0  # the bound of [10, 60] nearest 0
    assert system.get_state("s1/firmware") == 0.0
    assert system.device("s1").fault is None


def test_the_fault_schedule_drives_the_types_fault_signal(rig: tuple[CanSystem, Simulation],
                                                          clock: FakeClock) -> None:
    system, sim = rig
    _run(system, sim, clock, 0.6, 0.0)
    assert system.device("s1").fault_code == 7


def test_silent_windows_apply(tmp_path: Path, channel: str, clock: FakeClock,
                              registry: Registry) -> None:
    loaded = load_system(_write(tmp_path, channel, "silent: [[0, 10]]"), registry.device_types,
                         clock=clock)
    system = loaded.system
    with simulate_system(system) as sim:
        system.configure()
        system.activate()
        try:
            _run(system, sim, clock, 0.05, 0.0)
            assert system.device("s1").rx == 0
        finally:
            system.shutdown()


def test_a_sim_model_no_plugin_provides_is_refused(tmp_path: Path, channel: str,
                                                   registry: Registry) -> None:
    config = _write(tmp_path, channel)
    (tmp_path / "servo.yaml").write_text(TYPE + "sim_model: nowhere\n", encoding="utf-8")
    from canplug.app import check_config

    with pytest.raises(ConfigError, match="names simulator model 'nowhere', which no plugin "
                                          "provides") as info:
        check_config(config, registry)
    assert info.value.key_path == "devices[0].type"


# ---- what the model cannot serve, refused with why (issue 21, item 1) ---------------


def _check(tmp_path: Path, channel: str, registry: Registry, type_text: str) -> None:
    config = _write(tmp_path, channel)
    (tmp_path / "servo.yaml").write_text(type_text, encoding="utf-8")
    from canplug.app import check_config

    check_config(config, registry)


def test_a_reply_nothing_names_is_refused(tmp_path: Path, channel: str,
                                          registry: Registry) -> None:
    text = TYPE.replace("  cmd: {message: Cmd, reply: fb}", "  cmd: {message: Cmd}")
    with pytest.raises(ConfigError) as err:
        _check(tmp_path, channel, registry, text)
    assert err.value.key_path == "devices[0].type"
    assert ("cannot serve device type 'plain_servo': stream 'fb' is a reply no command or action "
            "names") in err.value.message


def test_a_broadcast_without_a_period_is_refused(tmp_path: Path, channel: str,
                                                 registry: Registry) -> None:
    text = TYPE.replace("  status: {message: Status, kind: broadcast}",
                        "  status: {message: Version, kind: broadcast}").replace(
        "  version: {message: Version, kind: query, remote: true, rate_hz: 10, timeout_ms: 20}\n",
        "").replace("  supply: {signal: supply, scope: device}\n", "")
    with pytest.raises(ConfigError, match="broadcast 'status' has no period"):
        _check(tmp_path, channel, registry, text)


def test_a_sim_section_names_only_what_the_type_has(tmp_path: Path, channel: str,
                                                    registry: Registry) -> None:
    with pytest.raises(ConfigError) as err:
        _check(tmp_path, channel, registry, TYPE + "sim: {position: positoin}\n")
    assert err.value.key_path == "sim.position" and err.value.line == 21
    assert "expected a command interface of the type (['position', 'velocity'])" in err.value.message
    with pytest.raises(ConfigError, match="both gains"):
        _check(tmp_path, channel, registry, TYPE + "sim: {kp: position}\n")


def test_the_actuator_model_follows_lifecycle_roles_not_action_names(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """Under other action names (arm / disarm) the joint moves all the same:
    enabling is the on_activate role."""
    from canplug import DeviceType, load_config_text

    base = registry.device_types["cubemars_ak80_9"].spec
    actions = {"arm": base.actions["enter_motor_mode"], "disarm": base.actions["exit_motor_mode"],
               "zero": base.actions["set_zero"]}
    renamed = DeviceType(base.model_copy(update={
        "name": "renamed_ak", "actions": actions, "on_activate": ("arm",),
        "on_deactivate": ("disarm",), "on_watchdog": ("disarm",),
        "sim": base.sim.model_copy(update={"zero": ("zero",)}) if base.sim else None}))
    spec = load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                            "devices:\n  - {name: m1, type: renamed_ak, node_id: 1, joint: j1}\n"
                            "simulate: true\n")
    system = CanSystem(spec, {"renamed_ak": renamed}, clock=clock)
    with simulate_system(system) as sim:
        system.configure()
        system.activate()
        try:
            for _ in range(500):
                clock.advance(0.001)
                sim.pump()
                system.read()
                system.set_command("j1/kp", 20.0)
                system.set_command("j1/kd", 1.0)
                system.set_command("j1/position", 0.5)
                system.write()
            assert system.get_state("j1/position") == pytest.approx(0.5, abs=0.02)
            system.act("m1", "zero")
            clock.advance(0.001)
            sim.pump()
            system.read()
            assert system.get_state("j1/position") == pytest.approx(0.0, abs=0.01)
        finally:
            system.shutdown()


PAGED_DBC = '''VERSION ""

NS_ :

BS_:

BU_: Host Sensor

BO_ 640 Pages: 4 Sensor
 SG_ counter : 0|8@1+ (1,0) [0|255] "" Host
 SG_ page M : 8|8@1+ (1,0) [0|255] "" Host
 SG_ temperature m0 : 16|16@1- (0.1,0) [-3276.8|3276.7] "degC" Host
 SG_ flags m1 : 16|16@1+ (1,0) [0|65535] "" Host

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 640 10;
VAL_ 640 flags 1 "overheat" 4 "sensor_open" ;
'''

PAGED_TYPE = '''name: paged_sensor
dbc: paged.dbc
addressing: {scheme: offset}
feedback:
  pages: {message: Pages, kind: broadcast}
state_interfaces:
  counter: {signal: counter, scope: device}
faults:
  flags: {signal: flags, kind: bitmask}
'''


def test_a_fault_in_one_multiplexer_branch_sets_its_selector(
        tmp_path: Path, channel: str, clock: FakeClock, registry: Registry) -> None:
    """sim.fault on a fault signal of one branch of a broadcast whose stream
    leaves the multiplexer open: the frames it sends are that branch's."""
    (tmp_path / "paged.dbc").write_text(PAGED_DBC, encoding="utf-8")
    (tmp_path / "paged.yaml").write_text(PAGED_TYPE, encoding="utf-8")
    config = tmp_path / "config.yaml"
    config.write_text("device_types: [paged.yaml]\n"
                      f"bus: {{interface: virtual, channel: {channel}}}\n"
                      "devices:\n  - {name: p1, type: paged_sensor, node_id: 1,"
                      " sim: {fault: [[0.05, 5]]}}\n"
                      "simulate: true\n", encoding="utf-8")
    system = load_system(config, registry.device_types, clock=clock).system
    with simulate_system(system) as sim:
        system.configure()
        system.activate()
        try:
            for _ in range(100):
                clock.advance(0.001)
                sim.pump()
                system.read()
            assert system.device("p1").fault == "overheat, sensor_open"
            assert system.device("p1").health_state.value == "ok"
        finally:
            system.shutdown()
