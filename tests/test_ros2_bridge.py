"""The ROS 2 bridge over real DDS, in this process: a second participant
plays ros2_control's topic-based interface (its QoS exactly), and a
simulated arm is cycled by hand on a fake clock.

DDS stays on this machine: loopback only, multicast off, peers on localhost
(``loopback_config()`` as ``CYCLONEDDS_URI``), on a domain drawn at random
for this run so that nobody else's DDS traffic meets ours. No test asserts
a duration: a DDS event is waited for, with a generous bound.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

pytest.importorskip("cyclonedds", reason="the ros2 extra (cyclonedds) is not installed")

from cyclonedds.builtin import (  # noqa: E402
    BuiltinDataReader,
    BuiltinTopicDcpsParticipant,
    BuiltinTopicDcpsPublication,
    BuiltinTopicDcpsSubscription,
)
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

from canplug import CanSystem, FakeClock, Registry, load_config_text  # noqa: E402
from canplug.ros2 import Ros2Bridge, Ros2Config, Ros2Error, TopicBasedPeer  # noqa: E402
from canplug.ros2.dds import (  # noqa: E402
    DISCOVERY_TOPIC,
    default_qos,
    discovery_qos,
    domain_config,
    domain_id,
    loopback_config,
    type_hash_user_data,
)
from canplug.ros2.messages import (  # noqa: E402
    LEVEL_OK,
    LEVEL_STALE,
    LEVEL_WARN,
    JointState,
    ParticipantEntitiesInfo,
)
from canplug.ros2.msgdefs import type_hash  # noqa: E402
from canplug.sim import Simulation, simulate_system  # noqa: E402
from conftest import arm_yaml, drain  # noqa: E402

DOMAIN = random.SystemRandom().randint(1, 232)
"""This run's DDS domain."""
ENV = {"CYCLONEDDS_URI": loopback_config()}
GAINS = {f"j{i}": {"kp": 20.0, "kd": 1.0} for i in range(1, 5)}
ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
ZERO = bytes.fromhex("8000800000000800")
WAIT_S = 20.0


class Rig:
    """A simulated arm behind a bridge, cycled by hand: read, update, write,
    then the simulator answers and the fake clock moves 1 ms."""

    def __init__(self, system: CanSystem, sim: Simulation, clock: FakeClock, bridge: Ros2Bridge):
        self.system = system
        self.sim = sim
        self.clock = clock
        self.bridge = bridge

    def cycle(self, count: int = 1, *, pump: bool = True) -> None:
        for _ in range(count):
            self.system.read()
            self.bridge.update()
            self.system.write()
            if pump:
                self.sim.pump()
            self.clock.advance(0.001)

    def until(self, predicate: Callable[[], bool], *, pump: bool = True,
              timeout_s: float = WAIT_S) -> bool:
        """Cycle until ``predicate()`` (DDS delivers on its own threads)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.cycle(pump=pump)
            if predicate():
                return True
            time.sleep(0.0005)
        return False


def _make_rig(channel: str, clock: FakeClock, registry: Registry, config: Ros2Config, *,
              publish: str = "thread", text: str | None = None, pump: bool = True) -> Rig:
    spec = load_config_text(text if text is not None else arm_yaml(channel))
    system = CanSystem(spec, registry.device_types, clock=clock)
    sim = simulate_system(system, models=registry.sim_models)
    system.configure()
    system.activate()
    if pump:
        sim.pump()
    bridge = Ros2Bridge(system, config, publish=publish, environ=ENV)  # type: ignore[arg-type]
    try:
        bridge.start()
    except BaseException:
        system.shutdown()
        sim.close()
        raise
    return Rig(system, sim, clock, bridge)


@pytest.fixture
def make_rig(channel: str, clock: FakeClock, registry: Registry) -> Iterator[Callable[..., Rig]]:
    """Build a rig (closed at the end): ``make_rig(publish=..., **ros2_config)``."""
    rigs: list[Rig] = []

    def make(publish: str = "inline", text: str | None = None, pump: bool = True,
             **fields: Any) -> Rig:
        fields.setdefault("domain_id", DOMAIN)
        fields.setdefault("gains", GAINS)
        rig = _make_rig(channel, clock, registry, Ros2Config(**fields), publish=publish,
                        text=text, pump=pump)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.bridge.close()
        rig.system.shutdown()
        rig.sim.close()


@pytest.fixture
def rig(make_rig: Callable[..., Rig]) -> Rig:
    """The arm with the default ros2 section (inline publishing)."""
    return make_rig()


@pytest.fixture
def make_peer() -> Iterator[Callable[..., TopicBasedPeer]]:
    """ros2_control's side, with the topic-based interface's QoS unless told."""
    peers: list[TopicBasedPeer] = []

    def make(**options: Any) -> TopicBasedPeer:
        peer = TopicBasedPeer(DOMAIN, environ=ENV, **options)
        peers.append(peer)
        return peer

    yield make
    for peer in peers:
        peer.close()


def _sent(bus: can.BusABC) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in drain(bus) if m.arbitration_id != 0]


# ---- states --------------------------------------------------------------------------------

@pytest.mark.parametrize("publish", ["thread", "inline"])
def test_states_reach_a_sensor_data_subscriber(make_rig: Callable[..., Rig],
                                               make_peer: Callable[..., TopicBasedPeer],
                                               publish: str) -> None:
    rig = make_rig(publish=publish)
    peer = make_peer()
    before = time.time_ns()
    assert rig.until(lambda: peer.state is not None)
    state = peer.state
    assert state is not None
    assert state.name == ["j1", "j2", "j3", "j4"]
    assert len(state.position) == len(state.velocity) == len(state.effort) == 4
    assert all(math.isfinite(v) for v in state.position + state.velocity + state.effort)
    # stamped with the wall-clock time of the newest feedback (here: this run's)
    stamp_ns = state.header.stamp.sec * 1_000_000_000 + state.header.stamp.nanosec
    assert before - 60_000_000_000 < stamp_ns < time.time_ns() + 60_000_000_000
    assert rig.bridge.stats["states_published"] >= 1
    assert rig.bridge.stats["state_subscribers"] == 1


def test_peers_there_before_the_bridge_are_counted(make_rig: Callable[..., Rig],
                                                   make_peer: Callable[..., TopicBasedPeer]) -> None:
    """A controller that was running before canplug started: Cyclone calls no
    matched listener for the matches made while an endpoint is created, so
    the bridge reads the counts then (else it would never write its states,
    thinking nobody listens)."""
    peer = make_peer()
    rig = make_rig(publish="inline")
    assert rig.bridge.stats["state_subscribers"] == 1
    assert rig.bridge.stats["command_publishers"] == 1
    assert rig.until(lambda: peer.state is not None)
    peer.command(["j1"], position=[0.3])
    assert rig.until(lambda: rig.system.get_command("j1/position") == 0.3)
    peer.close()  # and its leaving applies the watchdog as for any other
    assert rig.until(lambda: rig.bridge.held is not None)


def test_states_every_cycle_while_someone_listens(make_rig: Callable[..., Rig],
                                                  make_peer: Callable[..., TopicBasedPeer]) -> None:
    rig = make_rig(publish="inline")
    rig.cycle(5)
    assert rig.bridge.stats["states_published"] == 0  # nobody listens: nothing written
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["state_subscribers"] == 1)
    published = rig.bridge.stats["states_published"]
    rig.cycle(5)
    assert rig.bridge.stats["states_published"] == published + 5  # one per cycle
    rig.system.set_command("j2/position", 0.4)  # as another controller would
    assert rig.until(lambda: abs(peer.positions().get("j2", 0.0)) > 0.05)
    # what the subscriber got is what the state interface said then
    assert peer.positions()["j2"] == pytest.approx(rig.system.get_state("j2/position"), abs=0.05)


def test_a_joint_without_feedback_is_left_out(make_rig: Callable[..., Rig],
                                              make_peer: Callable[..., TopicBasedPeer]) -> None:
    rig = make_rig(publish="inline", pump=False)  # the simulator never answers
    make_peer()
    assert rig.until(lambda: rig.bridge.stats["state_subscribers"] == 1, pump=False)
    rig.cycle(20, pump=False)
    assert rig.bridge.stats["states_published"] == 0


# ---- commands --------------------------------------------------------------------------------

def test_commands_drive_the_joints(rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    # idle until the first command: the AK's zero command, gains at 0 (limp, answering)
    assert rig.system.get_command("j1/kp") == 0.0 and rig.system.get_command("j1/position") == 0.0
    peer.command(["j1", "j2"], position=[0.5, -0.3])
    assert rig.until(lambda: rig.system.get_command("j1/position") == 0.5)
    assert rig.system.get_command("j2/position") == -0.3
    # the gains came on with each joint's first command, from the configuration
    assert rig.system.get_command("j1/kp") == 20.0 and rig.system.get_command("j2/kd") == 1.0
    assert rig.system.get_command("j3/kp") == 0.0  # not commanded: still idle
    assert rig.until(lambda: abs(peer.positions().get("j1", 0.0) - 0.5) < 0.02
                     and abs(peer.positions().get("j2", 0.0) + 0.3) < 0.02)
    stats = rig.bridge.stats
    assert stats["command_messages"] == 1 and stats["commands_staged"] == 2
    peer.command(["j1"], position=[0.1], velocity=[0.2], effort=[0.3])
    assert rig.until(lambda: rig.system.get_command("j1/effort") == 0.3)
    assert rig.system.get_command("j1/velocity") == 0.2
    assert rig.system.get_command("j1/position") == 0.1


def test_out_of_range_goes_through_the_clamp_policy(rig: Rig,
                                                    make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    clamped = rig.system.device("m1").clamped
    peer.command(["j1"], position=[40.0])  # the AK's p_des range is +-12.5 rad
    assert rig.until(lambda: rig.system.get_command("j1/position") == 40.0)
    rig.cycle(2)
    assert rig.system.device("m1").clamped > clamped


def test_unknown_names_are_counted_and_warned_once(rig: Rig, make_peer: Callable[..., TopicBasedPeer],
                                                   caplog: pytest.LogCaptureFixture) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    with caplog.at_level(logging.WARNING, logger="canplug.ros2.bridge"):
        peer.command(["gripper", "j1"], position=[0.1, 0.2])
        peer.command(["gripper"], position=[0.3])
        assert rig.until(lambda: rig.bridge.stats["command_messages"] == 2)
    assert rig.bridge.stats["unknown_joints"] == 2
    warnings = [r.getMessage() for r in caplog.records if "gripper" in r.getMessage()]
    assert len(warnings) == 1 and "no device drives here" in warnings[0]
    assert rig.until(lambda: rig.system.get_command("j1/position") == 0.2)


def test_non_finite_values_are_refused(rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    peer.command(["j1", "j2"], position=[0.25, 0.5])
    assert rig.until(lambda: rig.system.get_command("j2/position") == 0.5)
    peer.command(["j1", "j2"], position=[math.nan, math.inf], velocity=[-math.inf, 0.5])
    assert rig.until(lambda: rig.bridge.stats["command_messages"] == 2)
    rig.cycle(2)
    assert rig.bridge.stats["refused"] == 3
    assert rig.system.get_command("j1/position") == 0.25  # kept, not cleared by a NaN
    assert rig.system.get_command("j2/position") == 0.5
    assert rig.system.get_command("j1/velocity") == 0.0
    assert rig.system.get_command("j2/velocity") == 0.5  # the finite one was taken


def test_arrays_not_as_long_as_the_names_are_dropped(rig: Rig,
                                                     make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    peer.command(["j1", "j2"], position=[0.1, 0.2], velocity=[0.7])
    assert rig.until(lambda: rig.system.get_command("j2/position") == 0.2)
    assert rig.bridge.stats["malformed"] == 1
    assert rig.system.get_command("j1/velocity") == 0.0


def test_an_interface_the_joint_lacks(channel: str, make_rig: Callable[..., Rig],
                                      make_peer: Callable[..., TopicBasedPeer]) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
            "devices:\n  - {name: axis0, type: odrive_velocity, node_id: 0, joint: wheel}\n"
            "simulate: true\n")
    rig = make_rig(text=text, gains={})
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    peer.command(["wheel"], position=[1.0], velocity=[2.0])
    assert rig.until(lambda: rig.system.get_command("wheel/velocity") == 2.0)
    assert rig.bridge.stats["unsupported"] == 1


# ---- QoS -------------------------------------------------------------------------------------

def test_a_reliable_states_subscriber_still_matches(rig: Rig,
                                                    make_peer: Callable[..., TopicBasedPeer]) -> None:
    reliable = make_peer(state_qos=default_qos(JointState))
    transient = make_peer(state_qos=Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
        Policy.History.KeepLast(1), Policy.DataRepresentation(use_cdrv0_representation=True)))
    assert rig.until(lambda: reliable.state is not None and transient.state is not None)
    assert rig.bridge.stats["state_subscribers"] == 2


def test_a_transient_local_command_publisher_still_matches(
        rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer(command_qos=Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
        Policy.History.KeepLast(1), Policy.DataRepresentation(use_cdrv0_representation=True),
        Policy.Userdata(type_hash_user_data(JointState))))
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    peer.command(["j3"], position=[0.7])
    assert rig.until(lambda: rig.system.get_command("j3/position") == 0.7)


def test_a_best_effort_command_publisher_does_not_match(
        rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    """The boundary of the choice: commands are taken reliably (a command the
    interface sends once, when it stops, must arrive), so a best-effort
    publisher, outside the topic-based interface's contract, is not heard."""
    peer = make_peer(command_qos=Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1),
                                     Policy.DataRepresentation(use_cdrv0_representation=True)))
    assert rig.until(lambda: peer.state is not None)  # discovery is done both ways
    rig.cycle(50)
    assert rig.bridge.stats["command_publishers"] == 0 and peer.command_subscribers == 0


# ---- dynamic joint states, diagnostics, discovery ---------------------------------------------

def test_dynamic_joint_states_hold_every_state_interface(
        make_rig: Callable[..., Rig], make_peer: Callable[..., TopicBasedPeer]) -> None:
    rig = make_rig(dynamic_joint_states_hz=100)
    peer = make_peer()
    assert rig.until(lambda: peer.dynamic_received >= 2)
    dynamic = peer.dynamic
    assert dynamic is not None
    assert dynamic.joint_names == ["j1", "m1", "j2", "m2", "j3", "m3", "j4", "m4"]
    assert dynamic.interface_values[0].interface_names == ["position", "velocity", "effort"]
    assert dynamic.interface_values[1].interface_names == ["temperature", "error_code"]
    assert dynamic.interface_values[1].values[0] == pytest.approx(25.0)
    # at its rate: about one per 10 cycles of 1 ms (fake time: exact)
    published = rig.bridge.stats["dynamic_published"]
    rig.cycle(100)
    assert rig.until(lambda: rig.bridge.stats["dynamic_published"] >= published + 10)
    assert rig.bridge.stats["dynamic_published"] <= published + 12


def test_dynamic_joint_states_off(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(dynamic_joint_states_hz=0, publish="inline")
    rig.cycle(50)
    assert rig.bridge.stats["dynamic_published"] == 0
    assert rig.bridge.participant is not None
    assert "/dynamic_joint_states" not in rig.bridge.participant.writers


def test_diagnostics_per_device_and_on_health_change(
        rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    peer = make_peer()

    def levels() -> dict[str, tuple[int, str]]:
        array = peer.diagnostics
        return {} if array is None else {s.name: (s.level, s.message) for s in array.status}

    assert rig.until(lambda: levels().get("canplug: m1", (None,))[0] == LEVEL_OK)
    status = levels()
    assert sorted(status) == ["canplug: m1", "canplug: m2", "canplug: m3", "canplug: m4",
                              "canplug: ros2 bridge"]
    array = peer.diagnostics
    assert array is not None
    m1 = array.status[0]
    values = {kv.key: kv.value for kv in m1.values}
    assert m1.hardware_id == "cubemars_ak80_9 node 1 on bus can0"
    assert {"rx", "missed", "faults", "feedback_age_ms", "bus", "temperature"} <= set(values)
    assert values["bus"] == "can0" and int(values["rx"]) > 0
    # at 1 Hz on the system's clock: 2 s of cycles make two more
    published = rig.bridge.stats["diagnostics_published"]
    rig.cycle(2000)
    assert rig.until(lambda: rig.bridge.stats["diagnostics_published"] >= published + 2)
    assert rig.bridge.stats["diagnostics_published"] <= published + 3
    # the simulator goes silent: lost after 500 ms, published in that cycle
    published = rig.bridge.stats["diagnostics_published"]
    rig.cycle(30, pump=False)
    assert rig.until(lambda: levels()["canplug: m1"][0] == LEVEL_WARN, pump=False)  # stale
    rig.cycle(500, pump=False)
    assert rig.until(lambda: levels()["canplug: m1"][0] == LEVEL_STALE, pump=False)
    assert levels()["canplug: m1"][1].startswith("lost: no feedback for ")
    assert rig.bridge.stats["diagnostics_published"] >= published + 2  # sooner than 1 Hz


def test_discovery_info_and_user_data(make_rig: Callable[..., Rig],
                                      make_peer: Callable[..., TopicBasedPeer]) -> None:
    rig = make_rig(namespace="/arm", node_name="canplug")
    peer = make_peer()
    participant = peer.participant.participant
    graph = DataReader(participant, Topic(participant, DISCOVERY_TOPIC, ParticipantEntitiesInfo),
                       discovery_qos())
    infos: list[ParticipantEntitiesInfo] = []
    bridge_gid = rig.bridge.participant.gid if rig.bridge.participant else b""

    def seen() -> bool:
        infos.extend(s for s in graph.take(N=16) if isinstance(s, ParticipantEntitiesInfo))
        return any(bytes(i.gid.data) == bridge_gid for i in infos)

    assert rig.until(seen)
    info = next(i for i in infos if bytes(i.gid.data) == bridge_gid)
    node = info.node_entities_info_seq[0]
    assert (node.node_namespace, node.node_name) == ("/arm", "canplug")
    assert rig.bridge.participant is not None
    assert sorted(bytes(g.data) for g in node.writer_gid_seq) == sorted(
        rig.bridge.participant.writers.values())
    assert [bytes(g.data) for g in node.reader_gid_seq] == list(rig.bridge.participant.readers.values())
    assert len(node.writer_gid_seq) == 3 and len(node.reader_gid_seq) == 1
    # the participant's user data, and each endpoint's topic, type and type hash
    participants = BuiltinDataReader(participant, BuiltinTopicDcpsParticipant)
    publications = BuiltinDataReader(participant, BuiltinTopicDcpsPublication)
    subscriptions = BuiltinDataReader(participant, BuiltinTopicDcpsSubscription)
    found: dict[str, Any] = {}

    def endpoints() -> bool:
        for sample in participants.take(N=64):
            if getattr(sample, "key", None) is not None and sample.key.bytes == bridge_gid:
                found["participant"] = sample
        for reader in (publications, subscriptions):
            for sample in reader.take(N=64):
                if getattr(sample, "participant_key", None) is not None and \
                        sample.participant_key.bytes == bridge_gid:
                    found[sample.topic_name] = sample
        return {"participant", "rt/robot_joint_states", "rt/robot_joint_commands",
                "rt/diagnostics", "ros_discovery_info"} <= set(found)

    assert rig.until(endpoints)
    assert found["participant"].qos[Policy.Userdata].data == b"enclave=/;"
    states = found["rt/robot_joint_states"]
    assert states.type_name == "sensor_msgs::msg::dds_::JointState_"
    assert states.qos[Policy.Userdata].data == (
        b"typehash=RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e;")
    assert found["rt/robot_joint_commands"].type_name == "sensor_msgs::msg::dds_::JointState_"
    assert found["rt/diagnostics"].qos[Policy.Userdata].data == (
        f"typehash={type_hash('diagnostic_msgs/msg/DiagnosticArray')};".encode())
    assert found["ros_discovery_info"].type_name == (
        "rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_")


# ---- the watchdog ------------------------------------------------------------------------------

def test_watchdog_applies_when_the_last_publisher_leaves(
        rig: Rig, make_peer: Callable[..., TopicBasedPeer], listener_bus: can.BusABC) -> None:
    first, second = make_peer(), make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 2)
    first.command(["j1", "j2", "j3", "j4"], position=[0.2, 0.2, 0.2, 0.2])
    assert rig.until(lambda: rig.system.get_command("j4/position") == 0.2)
    first.close()  # one publisher is left: nothing happens
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    rig.cycle(5)
    assert rig.bridge.held is None and rig.system.watchdog_trips == 0
    drain(listener_bus)
    second.close()
    assert rig.until(lambda: rig.bridge.held is not None)
    assert "the last command publisher of /robot_joint_commands went away" in rig.bridge.held
    assert rig.system.watchdog_trips == 1 and rig.system.watchdog_held
    assert rig.system.snapshot()["watchdog"]["trips"] == 1
    # the on_watchdog actions went out at once: each device's zero command, then exit
    sent = _sent(listener_bus)
    for node in (1, 2, 3, 4):
        assert sent.index((node, ZERO)) < sent.index((node, EXIT))
    # held: nothing more is commanded, and every joint went back to idle
    rig.cycle(10)
    assert _sent(listener_bus) == []
    assert rig.system.get_command("j1/position") == 0.0 and rig.system.get_command("j1/kp") == 0.0


def test_a_command_after_the_trip_releases_it(rig: Rig, make_peer: Callable[..., TopicBasedPeer],
                                              listener_bus: can.BusABC) -> None:
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    peer.command(["j1"], position=[0.3])
    assert rig.until(lambda: rig.system.get_command("j1/position") == 0.3)
    peer.close()
    assert rig.until(lambda: rig.bridge.held is not None)
    again = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    rig.cycle(5)
    assert rig.bridge.held is not None  # a publisher alone does not release it: a command does
    drain(listener_bus)
    again.command(["j1"], position=[-0.2])
    assert rig.until(lambda: rig.bridge.held is None)
    rig.cycle(2)
    sent = _sent(listener_bus)
    for node in (1, 2, 3, 4):  # re-enabled (on_recover) before its first frame
        assert sent[[n for n, _ in sent].index(node)] == (node, ENTER)
    assert (2, ZERO) in sent and (4, ZERO) in sent  # idle joints: their zero command
    assert [data for node, data in sent if node == 1 and data != ENTER][0] != ZERO  # j1: commanded
    assert rig.system.get_command("j1/kp") == 20.0
    assert not rig.system.watchdog_held


def test_idle_joints_keep_answering(rig: Rig, listener_bus: can.BusABC) -> None:
    """Before any ROS command an AK joint gets its zero command each cycle,
    so its feedback (and its health) keeps coming."""
    drain(listener_bus)
    rig.cycle(600)  # past the 500 ms lost timeout
    assert {device.health_state.value for device in rig.system.devices} == {"ok"}
    assert _sent(listener_bus)[-4:] == [(1, ZERO), (2, ZERO), (3, ZERO), (4, ZERO)]


def test_command_timeout_for_streaming_controllers(make_rig: Callable[..., Rig],
                                                   make_peer: Callable[..., TopicBasedPeer]) -> None:
    rig = make_rig(command_timeout_ms=50)
    peer = make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    rig.cycle(200)
    assert rig.bridge.held is None  # no command yet: nothing to time out
    peer.command(["j2"], position=[0.1])
    assert rig.until(lambda: rig.system.get_command("j2/position") == 0.1)
    rig.cycle(40)
    assert rig.bridge.held is None
    rig.cycle(20)  # 60 ms of fake time without a command
    assert rig.bridge.held is not None and "command_timeout_ms 50" in rig.bridge.held
    assert rig.system.watchdog_trips == 1
    peer.command(["j2"], position=[0.2])
    assert rig.until(lambda: rig.bridge.held is None)
    assert rig.system.get_command("j2/position") == 0.2


def test_closing_the_bridge_does_not_trip(rig: Rig, make_peer: Callable[..., TopicBasedPeer]) -> None:
    make_peer()
    assert rig.until(lambda: rig.bridge.stats["command_publishers"] == 1)
    rig.bridge.close()
    rig.cycle(5)  # update() after close does nothing
    assert rig.system.watchdog_trips == 0 and rig.bridge.held is None


# ---- the environment ---------------------------------------------------------------------------

def test_domain_id_from_the_configuration_or_environment() -> None:
    assert domain_id(7, {"ROS_DOMAIN_ID": "3"}) == 7
    assert domain_id(None, {"ROS_DOMAIN_ID": " 3 "}) == 3
    assert domain_id(None, {}) == 0
    for bad in ("233", "-1", "x"):
        with pytest.raises(Ros2Error, match=r"^ROS_DOMAIN_ID: expected a domain id from 0 to 232, "):
            domain_id(None, {"ROS_DOMAIN_ID": bad})


def test_discovery_range_as_rmw_cyclonedds_makes_it(caplog: pytest.LogCaptureFixture) -> None:
    assert domain_config({}) is None  # SUBNET, no peers, no CYCLONEDDS_URI: Cyclone's defaults
    local = domain_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"})
    assert local is not None
    assert "<AllowMulticast>false</AllowMulticast>" in local
    assert '<Peer address="localhost"/>' in local and "<ParticipantIndex>auto" in local
    assert domain_config({"ROS_LOCALHOST_ONLY": "1", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}) == local
    off = domain_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"})
    assert off is not None and "<Tag>ros_discovery_off_" in off and "<Peers>" not in off
    peers = domain_config({"ROS_STATIC_PEERS": "10.0.0.2; robot.local"})
    assert peers is not None and '<Peer address="10.0.0.2"/><Peer address="robot.local"/>' in peers
    assert domain_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
                          "ROS_STATIC_PEERS": "10.0.0.2"}) is None
    # the user's own configuration comes last, so it has the last word
    both = domain_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                          "CYCLONEDDS_URI": "file:///etc/cyclone.xml"})
    assert both is not None and both.startswith("<CycloneDDS>") and both.endswith(
        ",file:///etc/cyclone.xml")
    with caplog.at_level(logging.WARNING):
        assert domain_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "EVERYWHERE"}) == local
    assert "assuming LOCALHOST" in caplog.text


def test_dds_that_cannot_open_is_one_line(channel: str, clock: FakeClock, registry: Registry) -> None:
    system = CanSystem(load_config_text(arm_yaml(channel)), registry.device_types, clock=clock)
    bad = ("<CycloneDDS><Domain><General><Interfaces><NetworkInterface name=\"no_such_if0\"/>"
           "</Interfaces></General></Domain></CycloneDDS>")
    other = DOMAIN % 232 + 1  # not this run's domain, which other tests may have open
    bridge = Ros2Bridge(system, Ros2Config(domain_id=other, gains=GAINS), dds_config=bad)
    with pytest.raises(Ros2Error) as info:
        bridge.start()
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"DDS: cannot open domain {other}: ")
    assert "network interfaces and CYCLONEDDS_URI" in message
    assert bridge.participant is None
