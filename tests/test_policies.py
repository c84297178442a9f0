"""Freshness and safety policies on the wire: on_stale (hold, zero, disable,
error), out-of-range commands (clamp, reject), non-finite commands, duplicate
and out-of-order feedback, the command watchdog, device-reported faults, the
simulator's scheduled faults, and an end-to-end run of the app.

Frames are read from a second virtual bus on the host's channel, so the tests
see exactly what the host sent. Time is a FakeClock unless a test says
otherwise; cycle k of ``_run`` starts k ms after the simulator was created.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from canplug import CanSystem, DeviceType, FakeClock, Registry, ReturnType, load_config_text
from canplug.app import build_app
from canplug.device import Device
from canplug.sim import SimActuator, Simulation, simulate_system

from conftest import arm_yaml, drain

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
# the AK zero command: every interface 0 (p_des 0x8000, v_des 0x800, kp 0, kd 0, t_ff 0x800)
ZERO = bytes.fromhex("8000800000000800")
# position 1.0 rad, every other interface at its default 0
POSITION_1 = bytes.fromhex("8A3D800000000800")
REPLY_ID = 0  # MIT replies of every actuator, driver id in byte 0

Sent = list[tuple[int, bytes]]


def _actuator(sim: Simulation, name: str) -> SimActuator:
    device = sim.device(name)
    assert isinstance(device, SimActuator)
    return device


def _commands(bus: can.BusABC) -> Sent:
    """What the host sent since the last call (replies on id 0 left out)."""
    return [(m.arbitration_id, bytes(m.data)) for m in drain(bus) if m.arbitration_id != REPLY_ID]


def _two_devices(channel: str, m2: str = "", tx: str = "") -> str:
    """Config text: m1 with the type's defaults, m2 with the flow-mapping
    entries ``m2`` (e.g. ``policy: {on_stale: zero}``)."""
    extra = f", {m2}" if m2 else ""
    return (
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        "loop: {rate_hz: 1000}\n"
        + (f"tx: {tx}\n" if tx else "")
        + "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
        f"  - {{name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2{extra}}}\n"
        "simulate: true\n"
    )


@dataclass
class _Cycle:
    k: int
    read: ReturnType
    health: str  # m2's health as judged by this cycle's read()
    sent: Sent


class _Rig:
    """A system with an inline simulator under a FakeClock, and a listener."""

    def __init__(self, text: str, clock: FakeClock, registry: Registry, listener: can.BusABC) -> None:
        self.clock = clock
        self.listener = listener
        self.system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                                watchdog_thread=False)
        self.sim = simulate_system(self.system)
        self.k = 0

    def start(self) -> Sent:
        self.system.configure()
        self.system.activate()
        self.sim.pump()
        return _commands(self.listener)

    def cycle(self) -> _Cycle:
        self.k += 1
        self.clock.advance(0.001)
        result = self.system.read()
        health = self.system.device("m2").freshness.state.value
        self.system.write()
        self.sim.pump()
        return _Cycle(self.k, result, health, _commands(self.listener))

    def run(self, cycles: int) -> list[_Cycle]:
        return [self.cycle() for _ in range(cycles)]

    def close(self) -> None:
        self.system.shutdown()
        self.sim.close()


RigFactory = Callable[..., _Rig]
"""``make(m2="...", tx="...")``: a :class:`_Rig` of :func:`_two_devices`, not yet started."""


@pytest.fixture
def rig_factory(channel: str, clock: FakeClock, registry: Registry,
                listener_bus: can.BusABC) -> Iterator[RigFactory]:
    rigs: list[_Rig] = []

    def make(m2: str = "", tx: str = "") -> _Rig:
        rig = _Rig(_two_devices(channel, m2, tx), clock, registry, listener_bus)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


def _not_ok(cycles: list[_Cycle]) -> list[int]:
    return [c.k for c in cycles if c.health != "ok"]


# m2 unplugged for the commands of cycles 10..49: its last reply (to cycle 9)
# is drained at cycle 10; the misses of cycles 10, 11, 12 are noted at writes
# 11, 12, 13, so read 14 judges it stale (max_missed 3, age 4 ms). The reply to
# cycle 50 starts the run; with recover_after 3 it is ok at read 53. At start-up
# (lost until 3 good frames: the replies to enter-motor-mode, cycle 1, cycle 2)
# it is not ok at reads 1 and 2.
SILENT_10_50 = "sim: {silent: [[0.010, 0.050]]}"
NOT_OK = [1, 2, *range(14, 53)]


def _set_position(system: CanSystem, value: float = 1.0) -> None:
    system.set_command("j1/position", value)
    system.set_command("j2/position", value)


# ---- on_stale ----------------------------------------------------------------

def test_on_stale_hold_keeps_sending_the_command(rig_factory: RigFactory) -> None:
    rig = rig_factory(f"policy: {{on_stale: hold}}, {SILENT_10_50}")
    assert rig.start() == [(1, ENTER), (2, ENTER)]
    _set_position(rig.system)
    cycles = rig.run(80)
    assert _not_ok(cycles) == NOT_OK
    for c in cycles:
        assert c.sent == [(1, POSITION_1), (2, POSITION_1)], c
        assert c.read is ReturnType.OK
    assert _actuator(rig.sim, "m2").frames_ignored == 40
    m2 = rig.system.device("m2")
    assert (m2.freshness.counters.stale_events, m2.freshness.counters.recoveries) == (1, 1)


def test_on_stale_zero_sends_the_zero_command(rig_factory: RigFactory) -> None:
    rig = rig_factory(f"policy: {{on_stale: zero}}, {SILENT_10_50}")
    rig.start()
    _set_position(rig.system)
    cycles = rig.run(80)
    assert _not_ok(cycles) == NOT_OK
    for c in cycles:
        expected = ZERO if c.health != "ok" else POSITION_1
        assert c.sent == [(1, POSITION_1), (2, expected)], c
    m2 = rig.system.device("m2")
    # the controller's command is untouched; the zero command is not remembered as sent
    assert m2.commands["position"] == 1.0
    assert m2.last_command is not None and m2.last_command["position"] == 1.0
    assert rig.system.snapshot()["devices"]["m2"]["on_stale"] == "zero"


def test_zero_matches_the_codec(registry: Registry, channel: str) -> None:
    system = CanSystem(load_config_text(_two_devices(channel)), registry.device_types)
    m1 = system.device("m1")
    assert m1.zero_command == {"position": 0.0, "velocity": 0.0, "kp": 0.0, "kd": 0.0, "effort": 0.0}
    assert m1.command_route is not None
    data, clamped = m1.command_route.codec.encode(
        {"p_des": 0.0, "v_des": 0.0, "kp": 0.0, "kd": 0.0, "t_ff": 0.0})
    assert (data, clamped) == (ZERO, 0)


def test_on_stale_zero_sends_even_without_a_controller_command(rig_factory: RigFactory) -> None:
    rig = rig_factory("policy: {on_stale: zero}")
    rig.start()
    # position was never set (required): no command frame for m1, but m2 is
    # not ok yet at start-up and gets the zero command
    cycles = rig.run(4)
    assert [c.health for c in cycles] == ["lost", "lost", "ok", "ok"]
    assert [c.sent for c in cycles] == [[(2, ZERO)], [(2, ZERO)], [], []]


def test_on_stale_disable_sends_exit_then_enter_on_recovery(rig_factory: RigFactory) -> None:
    rig = rig_factory(f"policy: {{on_stale: disable}}, {SILENT_10_50}")
    rig.start()
    _set_position(rig.system)
    actuator = _actuator(rig.sim, "m2")
    cycles = []
    enabled: list[bool] = []
    for _ in range(80):
        cycles.append(rig.cycle())
        enabled.append(actuator.enabled)
    assert _not_ok(cycles) == NOT_OK
    by_k = {c.k: c for c in cycles}
    for c in cycles:
        if c.health != "ok":
            expected = [(2, EXIT)]
        elif c.k - 1 in NOT_OK:  # first cycle ok again: enable once, then command
            expected = [(2, ENTER), (2, POSITION_1)]
        else:
            expected = [(2, POSITION_1)]
        assert c.sent == [(1, POSITION_1), *expected], c
    assert by_k[3].sent == [(1, POSITION_1), (2, ENTER), (2, POSITION_1)]
    assert by_k[53].sent == [(1, POSITION_1), (2, ENTER), (2, POSITION_1)]
    assert by_k[54].sent == [(1, POSITION_1), (2, POSITION_1)]
    # the simulated motor left motor mode when the exit frames reached it
    # (after the silence, cycles 50..52) and entered it again at cycle 53
    assert enabled[52 - 1] is False
    assert enabled[53 - 1] is True
    assert enabled[-1] is True


def test_on_stale_error_makes_read_fail_and_holds(rig_factory: RigFactory) -> None:
    rig = rig_factory(f"policy: {{on_stale: error}}, {SILENT_10_50}")
    rig.start()
    _set_position(rig.system)
    cycles = rig.run(80)
    assert _not_ok(cycles) == NOT_OK
    for c in cycles:
        assert c.read is (ReturnType.ERROR if c.k in NOT_OK else ReturnType.OK), c
        assert c.sent == [(1, POSITION_1), (2, POSITION_1)], c
    assert rig.system.read_errors == len(NOT_OK)


def test_on_stale_hold_of_another_device_does_not_fail_read(rig_factory: RigFactory) -> None:
    # m1 has the type's default policy (hold); its start-up does not fail read()
    rig = rig_factory()
    rig.start()
    _set_position(rig.system)
    assert [c.read for c in rig.run(3)] == [ReturnType.OK] * 3
    assert rig.system.read_errors == 0


def test_policy_follows_the_health_judged_by_read_not_by_snapshot(
        rig_factory: RigFactory, clock: FakeClock) -> None:
    """write() applies on_stale to the health the last read() judged; a
    snapshot() taken between read() and write() (diagnostics from the
    controller) reports, but must not change that judgement or the counters."""
    rig = rig_factory("policy: {on_stale: zero}")
    rig.start()
    _set_position(rig.system)
    assert [c.health for c in rig.run(5)][-1] == "ok"
    assert rig.system.read() is ReturnType.OK  # the reply to cycle 5: fresh
    clock.advance(0.025)  # older than stale_timeout (20 ms) by now
    rig.system.snapshot()
    rig.system.write()
    assert _commands(rig.listener) == [(1, POSITION_1), (2, POSITION_1)]
    assert rig.system.device("m2").freshness.counters.stale_events == 0


# ---- missed replies through the simulator -------------------------------------------

def test_three_lost_replies_make_the_device_stale(rig_factory: RigFactory) -> None:
    """m2 does not answer the commands of cycles 10, 11, 12 (max_missed 3): the
    misses are noted at writes 11, 12, 13; three consecutive missed replies, so
    read 14 must judge it stale, although the reply to cycle 13 came; it is ok
    again once recover_after (3) good frames followed the misses."""
    rig = rig_factory("sim: {silent: [[0.010, 0.013]]}")
    rig.start()
    _set_position(rig.system)
    cycles = rig.run(30)
    m2 = rig.system.device("m2")
    assert _actuator(rig.sim, "m2").frames_ignored == 3
    assert m2.missed == 3
    assert cycles[14 - 1].health == "stale"
    assert m2.freshness.counters.stale_events == 1
    assert m2.freshness.counters.recoveries == 1
    assert cycles[-1].health == "ok"


def test_drop_every_third_reply_with_max_missed_two_stays_ok(rig_factory: RigFactory) -> None:
    rig = rig_factory("policy: {max_missed: 2, recover_after: 2}, sim: {drop_every: 3}")
    rig.start()
    _set_position(rig.system)
    cycles = rig.run(30)
    actuator = _actuator(rig.sim, "m2")
    m2 = rig.system.device("m2")
    # replies are counted from the enter-motor-mode reply: the 3rd, 6th, ... are
    # lost, i.e. those to the commands of cycles 2, 5, ..., 29; a miss is known
    # once the next command's reply could have come instead (read k + 2), so
    # cycle 29's is not yet
    assert actuator.replies_dropped == 10
    assert m2.missed == 9 and m2.late == 0
    # ok at start-up after two good frames (the replies to enter and cycle 1),
    # then one lost reply at a time is tolerated
    assert [c.health for c in cycles[:2]] == ["lost", "ok"]
    assert {c.health for c in cycles[1:]} == {"ok"}
    assert m2.freshness.counters.stale_events == 0
    assert rig.system.device("m1").missed == 0


def test_drop_every_third_reply_with_max_missed_one_goes_stale(rig_factory: RigFactory) -> None:
    """With max_missed 1 every lost reply is one miss too many. Replies 4, 8, ...
    are lost (those to cycles 3, 7, ..., 39); each miss is noted at the read
    after the next (when the next command's reply could have come instead:
    the lost one cannot come late any more), so reads 5, 9, ..., 37 judge the
    device stale, and 2 good frames later it is ok again. The loss of cycle
    39 is not yet noted."""
    rig = rig_factory("policy: {max_missed: 1, recover_after: 2}, sim: {drop_every: 4}")
    rig.start()
    _set_position(rig.system)
    cycles = rig.run(40)
    m2 = rig.system.device("m2")
    assert _actuator(rig.sim, "m2").replies_dropped == 10
    assert m2.missed == 9 and m2.late == 0
    assert [c.k for c in cycles if c.health == "stale"] == list(range(5, 40, 4))
    assert m2.freshness.counters.stale_events == 9
    assert m2.freshness.counters.recoveries == 9


# ---- out of range -------------------------------------------------------------------

@pytest.fixture
def bare(channel: str, clock: FakeClock, registry: Registry) -> Iterator[CanSystem]:
    """m1 (clamp, the default) and m2 (position: reject), no simulator, active."""
    text = _two_devices(channel, "out_of_range: {position: reject}").replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    yield system
    system.shutdown()


def test_clamp_sends_the_limit_and_reject_sends_nothing(bare: CanSystem, listener_bus: can.BusABC) -> None:
    system = bare
    m1, m2 = system.device("m1"), system.device("m2")
    drain(listener_bus)
    _set_position(system, 20.0)  # above +12.5 rad
    assert system.write() is ReturnType.OK
    assert _commands(listener_bus) == [(1, bytes.fromhex("FFFF800000000800"))]
    assert (m1.clamped, m1.rejected) == (1, 0)
    assert (m2.clamped, m2.rejected) == (0, 1)
    assert m2.last_command is None
    _set_position(system, -20.0)
    system.write()
    assert _commands(listener_bus) == [(1, bytes.fromhex("0000800000000800"))]
    assert (m1.clamped, m2.rejected) == (2, 2)
    # the limit itself is in range
    _set_position(system, 12.5)
    system.write()
    assert _commands(listener_bus) == [(1, bytes.fromhex("FFFF800000000800")),
                                       (2, bytes.fromhex("FFFF800000000800"))]
    assert (m1.clamped, m2.clamped, m2.rejected) == (2, 0, 2)
    snapshot = system.snapshot()["devices"]
    assert (snapshot["m1"]["clamped"], snapshot["m1"]["rejected"]) == (2, 0)
    assert (snapshot["m2"]["clamped"], snapshot["m2"]["rejected"]) == (0, 2)


def test_reject_applies_only_to_its_interface(bare: CanSystem, listener_bus: can.BusABC) -> None:
    system = bare
    m2 = system.device("m2")
    drain(listener_bus)
    _set_position(system, 1.0)
    system.set_command("j2/kp", 600.0)  # above 500, and kp is clamped on m2
    system.write()
    assert _commands(listener_bus) == [(1, POSITION_1), (2, bytes.fromhex("8A3D800FFF000800"))]
    assert (m2.clamped, m2.rejected) == (1, 0)


def test_rejected_cycle_does_not_stop_later_cycles(bare: CanSystem, listener_bus: can.BusABC) -> None:
    system = bare
    drain(listener_bus)
    system.set_command("j2/position", 13.0)
    system.write()
    system.set_command("j2/position", 1.0)
    system.write()
    assert _commands(listener_bus) == [(2, POSITION_1)]
    assert system.device("m2").rejected == 1


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("interface", ["position", "kd", "effort"])
def test_non_finite_commands_never_reach_the_wire(bare: CanSystem, listener_bus: can.BusABC,
                                                  interface: str, value: float) -> None:
    system = bare
    drain(listener_bus)
    _set_position(system, 1.0)
    system.set_command(f"j1/{interface}", value)
    system.set_command(f"j2/{interface}", value)  # m2 rejects out-of-range positions
    assert system.write() is ReturnType.OK
    assert _commands(listener_bus) == []
    for name in ("m1", "m2"):
        device = system.device(name)
        assert (device.tx, device.clamped, device.last_command) == (0, 0, None)


# ---- duplicates and out-of-order feedback ---------------------------------------------

@pytest.fixture
def frame_by_frame(channel: str, clock: FakeClock, registry: Registry) -> Iterator[CanSystem]:
    """``bare``, with every frame of a drain decoded (``rx.coalesce: false``):
    the frame-by-frame rules, several frames per read()."""
    text = _two_devices(channel, "out_of_range: {position: reject}").replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text + "rx: {coalesce: false}\n"), registry.device_types,
                       clock=clock, watchdog_thread=False)
    system.configure()
    system.activate()
    yield system
    system.shutdown()


@pytest.fixture
def stamped_bus(channel: str) -> Iterator[can.BusABC]:
    """A virtual bus on ``channel`` that keeps the timestamps of what it sends."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                  preserve_timestamps=True)
    yield bus
    bus.shutdown()


def _reply(device: Device, *, position: float, error_code: int = 0, timestamp: float = 0.0) -> can.Message:
    route = device.feedback_route
    assert route is not None
    data, clamped = route.codec.encode({"driver_id": float(device.node_id), "position": position,
                                        "velocity": 0.0, "torque": 0.0, "temperature": 25.0,
                                        "error_code": float(error_code)})
    assert clamped == 0
    return can.Message(arbitration_id=REPLY_ID, is_extended_id=False, data=data, timestamp=timestamp)


POSITION_LSB = 25 / 65535


def test_duplicate_and_out_of_order_frames_are_counted_and_ignored(
        frame_by_frame: CanSystem, clock: FakeClock, stamped_bus: can.BusABC) -> None:
    system = frame_by_frame
    m1 = system.device("m1")
    stamped_bus.send(_reply(m1, position=1.0, timestamp=100.0))
    system.read()
    assert m1.rx == 1
    assert system.get_state("j1/position") == pytest.approx(1.0, abs=POSITION_LSB)
    first_stamp = m1.stamp_ns
    assert first_stamp == clock.now_ns()
    clock.advance(0.005)
    # the very same frame again, then an older one
    stamped_bus.send(_reply(m1, position=1.0, timestamp=100.0))
    stamped_bus.send(_reply(m1, position=2.0, timestamp=99.5))
    system.read()
    assert (m1.rx, m1.duplicates, m1.out_of_order) == (1, 1, 1)
    assert system.get_state("j1/position") == pytest.approx(1.0, abs=POSITION_LSB)
    assert m1.stamp_ns == first_stamp  # freshness untouched
    assert m1.age_ns(clock.now_ns()) == 5_000_000
    # same timestamp, other bytes: a new frame; a later timestamp with the same bytes too
    stamped_bus.send(_reply(m1, position=3.0, timestamp=100.0))
    stamped_bus.send(_reply(m1, position=3.0, timestamp=100.001))
    system.read()
    assert (m1.rx, m1.duplicates, m1.out_of_order) == (3, 1, 1)
    assert system.get_state("j1/position") == pytest.approx(3.0, abs=POSITION_LSB)
    assert m1.stamp_ns == clock.now_ns()
    entry = system.snapshot()["devices"]["m1"]
    assert (entry["rx"], entry["duplicates"], entry["out_of_order"]) == (3, 1, 1)
    assert system.device("m2").rx == 0


def test_duplicates_do_not_count_towards_recovery(frame_by_frame: CanSystem, clock: FakeClock,
                                                  stamped_bus: can.BusABC) -> None:
    system = frame_by_frame
    m2 = system.device("m2")
    stamped_bus.send(_reply(m2, position=0.5, timestamp=200.0))
    stamped_bus.send(_reply(m2, position=0.5, timestamp=200.0))
    stamped_bus.send(_reply(m2, position=0.5, timestamp=200.0))
    system.read()
    assert (m2.rx, m2.duplicates) == (1, 2)
    assert system.snapshot()["devices"]["m2"]["health"] == "lost"  # one good frame, not three
    clock.advance(0.001)
    stamped_bus.send(_reply(m2, position=0.5, timestamp=200.001))
    stamped_bus.send(_reply(m2, position=0.5, timestamp=200.002))
    system.read()
    assert m2.rx == 3
    assert system.snapshot()["devices"]["m2"]["health"] == "ok"
    assert m2.freshness.counters.recoveries == 0  # start-up, not a recovery


def test_a_drain_decodes_the_newest_frame_of_each_node_only(
        bare: CanSystem, clock: FakeClock, stamped_bus: can.BusABC) -> None:
    """rx.coalesce (the default): of the frames one read() finds for a node
    on the shared reply id, the newest by stamp is taken (one reordered a
    little behind it is not), every other is counted in ``coalesced``;
    another node's frames are kept apart."""
    system = bare
    m1, m2 = system.device("m1"), system.device("m2")
    for stamp, position in ((100.0, 1.0), (100.002, 2.0), (100.001, 1.5)):  # the last reordered
        stamped_bus.send(_reply(m1, position=position, timestamp=stamp))
    stamped_bus.send(_reply(m2, position=-1.0, timestamp=100.0))
    system.read()
    bus = system.buses["can0"].counters
    assert (bus.rx, bus.decoded, bus.coalesced) == (4, 2, 2)
    assert (m1.rx, m2.rx) == (1, 1)
    assert system.get_state("j1/position") == pytest.approx(2.0, abs=POSITION_LSB)
    assert system.get_state("j2/position") == pytest.approx(-1.0, abs=POSITION_LSB)
    # a clock step is no reorder: the later to arrive wins
    stamped_bus.send(_reply(m1, position=3.0, timestamp=5000.0))
    stamped_bus.send(_reply(m1, position=4.0, timestamp=200.0))
    system.read()
    assert system.get_state("j1/position") == pytest.approx(4.0, abs=POSITION_LSB)
    assert m1.timestamp_steps == 0 and bus.coalesced == 3


def test_a_device_type_that_asks_for_every_frame_sees_every_frame(
        channel: str, clock: FakeClock, registry: Registry, stamped_bus: can.BusABC) -> None:
    base = registry.device_types["cubemars_ak80_9"]
    every = DeviceType(base.spec.model_copy(update={"name": "every", "every_frame": True}))
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: m1, type: every, node_id: 1}\n")
    system = CanSystem(load_config_text(text), {"every": every}, clock=clock, watchdog_thread=False)
    system.configure()
    try:
        m1 = system.device("m1")
        for k in range(3):
            stamped_bus.send(_reply(m1, position=float(k), timestamp=100.0 + k / 1000))
        system.read()
        assert (m1.rx, system.buses["can0"].counters.coalesced) == (3, 0)
    finally:
        system.shutdown()


# ---- device-reported faults -----------------------------------------------------------

def test_fault_code_is_surfaced_and_cleared(bare: CanSystem, listener_bus: can.BusABC) -> None:
    system = bare
    m1 = system.device("m1")
    assert (m1.fault, m1.fault_code, m1.faults) == (None, 0, 0)
    listener_bus.send(_reply(m1, position=0.0, error_code=2))
    system.read()
    # one frame is not a fault yet (a corrupt frame must raise no fault event)
    assert (m1.fault, m1.fault_code, m1.faults) == (None, 0, 0)
    assert system.get_state("m1/error_code") == 2.0  # the interface shows what came
    listener_bus.send(_reply(m1, position=0.0, error_code=2))
    system.read()
    assert (m1.fault, m1.fault_code, m1.faults) == ("over-current", 2, 1)
    entry = system.snapshot()["devices"]["m1"]
    assert (entry["fault"], entry["faults"], entry["error_code"]) == ("over-current", 1, 2.0)
    assert entry["fault_signals"] == {"error": {"value": 2, "active": ["over-current"], "events": 1}}
    # still reported: one fault, not one per frame
    listener_bus.send(_reply(m1, position=0.0, error_code=2))
    system.read()
    assert m1.faults == 1
    for _ in range(2):  # cleared by two replies without a fault, too
        listener_bus.send(_reply(m1, position=0.0, error_code=0))
        system.read()
    assert (m1.fault, m1.fault_code, m1.faults) == (None, 0, 1)
    assert system.snapshot()["devices"]["m1"]["fault"] is None
    for _ in range(2):
        listener_bus.send(_reply(m1, position=0.0, error_code=1))
        system.read()
    assert (m1.fault, m1.faults) == ("over-temperature", 2)
    for _ in range(2):
        listener_bus.send(_reply(m1, position=0.0, error_code=9))  # not in the type's table
        system.read()
    assert (m1.fault, m1.fault_code, m1.faults) == ("fault code 9", 9, 3)
    assert m1.fault_changes == 3  # 2 -> 0 -> 1 -> 9, frame to frame
    assert system.device("m2").fault is None


def test_one_corrupt_frame_raises_no_fault_event(bare: CanSystem, listener_bus: can.BusABC) -> None:
    """Garbage on a live node's reply id between good replies: its fault byte
    changes the raw code (counted) but never confirms a fault."""
    system = bare
    m1 = system.device("m1")
    for code in (0, 7, 0, 3, 0, 5, 0):
        listener_bus.send(_reply(m1, position=0.0, error_code=code))
        system.read()
    assert (m1.fault, m1.faults, m1.fault_changes) == (None, 0, 6)


def test_every_ak_fault_code_has_its_name(bare: CanSystem, listener_bus: can.BusABC) -> None:
    system = bare
    m1 = system.device("m1")
    names = []
    for code in range(1, 7):
        for _ in range(2):  # confirmed by two consecutive replies
            listener_bus.send(_reply(m1, position=0.0, error_code=code))
            system.read()
        names.append(m1.fault)
    assert names == ["over-temperature", "over-current", "over-voltage", "under-voltage", "encoder",
                     "phase-current unbalance"]
    assert m1.faults == 6


# ---- simulator faults -------------------------------------------------------------------

def test_sim_fault_schedule_reports_the_code_from_then_on(rig_factory: RigFactory) -> None:
    rig = rig_factory("sim: {fault: [[0.005, 2], [0.010, 0]]}")
    rig.start()
    _set_position(rig.system)
    m2 = rig.system.device("m2")
    faults: list[str | None] = []
    for _ in range(15):
        rig.cycle()
        faults.append(m2.fault)
    # the reply to the command of cycle k (t = k ms) is read at cycle k + 1, and
    # a code counts once two replies carry it
    assert faults == [None] * 6 + ["over-current"] * 5 + [None] * 4
    assert m2.faults == 1
    assert rig.system.device("m1").fault is None


def test_sim_silent_window_neither_applies_nor_answers(rig_factory: RigFactory) -> None:
    rig = rig_factory("sim: {silent: [[0.005, 0.010]]}")
    rig.start()
    actuator = _actuator(rig.sim, "m2")
    _set_position(rig.system, 0.0)
    rig.run(4)  # commands of cycles 1..4 answered; the reply to k is read at k + 1
    assert (actuator.commands_received, actuator.frames_ignored, rig.system.device("m2").rx) == (4, 0, 4)
    _set_position(rig.system, 1.0)
    rig.run(5)  # cycles 5..9: silent
    assert actuator.commands_received == 4
    assert actuator.frames_ignored == 5
    assert actuator.command is not None and actuator.command["position"] == pytest.approx(0.0, abs=1e-3)
    assert rig.system.device("m2").rx == 5  # enter, cycles 1..4
    assert rig.system.device("m1").rx == 9  # enter, cycles 1..8
    rig.run(1)  # cycle 10: answered again
    assert actuator.commands_received == 5
    assert actuator.command is not None
    assert actuator.command["position"] == pytest.approx(1.0, abs=POSITION_LSB)
    rig.run(1)
    assert rig.system.device("m2").rx == 6


# ---- command watchdog -------------------------------------------------------------------

@pytest.fixture
def guarded(channel: str, clock: FakeClock, registry: Registry) -> Iterator[CanSystem]:
    """Two devices, a 50 ms command watchdog checked by the test, no simulator."""
    text = arm_yaml(channel, 2, extra="tx: {command_timeout_ms: 50}\n").replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    yield system
    system.shutdown()


def test_watchdog_does_not_fire_while_writes_come(guarded: CanSystem, clock: FakeClock,
                                                  listener_bus: can.BusABC) -> None:
    system = guarded
    _set_position(system)
    drain(listener_bus)
    for _ in range(10):
        clock.advance(0.040)
        assert system.check_watchdog() is False
        system.write()
    clock.advance(0.050)  # exactly the timeout: not yet
    assert system.check_watchdog() is False
    assert _commands(listener_bus) == [(1, POSITION_1), (2, POSITION_1)] * 10
    assert system.watchdog_trips == 0


def test_watchdog_fires_once_and_rearms(guarded: CanSystem, clock: FakeClock,
                                        listener_bus: can.BusABC) -> None:
    system = guarded
    _set_position(system)
    system.write()
    drain(listener_bus)
    clock.advance(0.051)
    assert system.check_watchdog() is True
    assert _commands(listener_bus) == [(1, ZERO), (1, EXIT), (2, ZERO), (2, EXIT)]
    assert system.watchdog_trips == 1
    assert system.snapshot()["buses"]["can0"]["watchdog_trips"] == 1
    # once: not again while write() stays away
    clock.advance(1.0)
    assert system.check_watchdog() is False
    assert _commands(listener_bus) == []
    assert system.watchdog_trips == 1
    # the next write enables the motors again before commanding
    assert system.write() is ReturnType.OK
    # (each device enabled just before its own command)
    assert _commands(listener_bus) == [(1, ENTER), (1, POSITION_1), (2, ENTER), (2, POSITION_1)]
    system.write()
    assert _commands(listener_bus) == [(1, POSITION_1), (2, POSITION_1)]
    # re-armed: fires again after another timeout
    clock.advance(0.049)
    assert system.check_watchdog() is False
    clock.advance(0.002)
    assert system.check_watchdog() is True
    assert _commands(listener_bus) == [(1, ZERO), (1, EXIT), (2, ZERO), (2, EXIT)]
    assert system.watchdog_trips == 2


def test_watchdog_fires_when_write_never_came(guarded: CanSystem, clock: FakeClock,
                                              listener_bus: can.BusABC) -> None:
    # armed by activate(); no command was ever set: the zero command still goes out
    drain(listener_bus)
    clock.advance(0.051)
    assert guarded.check_watchdog() is True
    assert _commands(listener_bus) == [(1, ZERO), (1, EXIT), (2, ZERO), (2, EXIT)]


def test_watchdog_is_quiet_when_inactive_or_unconfigured(guarded: CanSystem, clock: FakeClock,
                                                         listener_bus: can.BusABC, channel: str,
                                                         registry: Registry) -> None:
    guarded.deactivate()
    drain(listener_bus)
    clock.advance(1.0)
    assert guarded.check_watchdog() is False
    assert _commands(listener_bus) == []
    # without tx.command_timeout_ms there is no watchdog
    text = arm_yaml(channel, 1).replace("simulate: true\n", "")
    plain = CanSystem(load_config_text(text), registry.device_types, clock=clock, watchdog_thread=False)
    try:
        plain.configure()
        plain.activate()
        drain(listener_bus)
        clock.advance(10.0)
        assert plain.check_watchdog() is False
        assert _commands(listener_bus) == []
    finally:
        plain.shutdown()


def test_watchdog_thread_sends_the_exit_frame(channel: str, registry: Registry,
                                             listener_bus: can.BusABC) -> None:
    text = arm_yaml(channel, 1, extra="tx: {command_timeout_ms: 30}\n").replace("simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types)  # MonotonicClock, thread on
    received: Sent = []
    try:
        system.configure()
        system.activate()
        while (msg := listener_bus.recv(timeout=5)) is not None:
            received.append((msg.arbitration_id, bytes(msg.data)))
            if bytes(msg.data) == EXIT:
                break
        assert received == [(1, ENTER), (1, ZERO), (1, EXIT)]
        assert system.watchdog_trips == 1
    finally:
        system.shutdown()


# ---- end to end -----------------------------------------------------------------------

def test_end_to_end_unplugged_device_with_zero_policy(channel: str, registry: Registry,
                                                      listener_bus: can.BusABC, tmp_path: Path) -> None:
    path = tmp_path / "faults.yaml"
    path.write_text(
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        "loop: {rate_hz: 1000}\n"
        "devices:\n"
        "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
        "  - name: m2\n"
        "    type: cubemars_ak80_9\n"
        "    node_id: 2\n"
        "    joint: j2\n"
        "    policy: {on_stale: zero}\n"
        "    sim: {silent: [[1.0, 2.0]]}\n"
        "simulate: true\n",
        encoding="utf-8",
    )
    clock = FakeClock()
    app = build_app(path, registry, clock=clock)
    assert app.sim is not None
    origin = clock.now_ns()  # the simulator's time zero
    # the demo controller holds position 0 with kp 20, kd 1
    hold = bytes.fromhex("80008000A4333800")
    m2 = app.system.device("m2")
    times: list[int] = []
    health: list[str] = []
    m1_health: list[str] = []
    sent: list[Sent] = []
    try:
        app.start()
        assert _commands(listener_bus) == [(1, ENTER), (2, ENTER)]
        for _ in range(3000):
            times.append((clock.now_ns() - origin) // 1_000_000)  # ms since the simulator started
            app.loop.run(cycles=1)
            health.append(m2.freshness.state.value)
            m1_health.append(app.system.device("m1").freshness.state.value)
            sent.append(_commands(listener_bus))
    finally:
        app.stop()
    assert times == list(range(3000))  # one cycle per ms
    changes = [(times[i], h) for i, h in enumerate(health) if i == 0 or health[i - 1] != h]
    # ok from start-up to the silence; stale 3 missed replies into it; lost
    # 500 ms after its last reply (drained at 1.000 s); ok 3 good replies after it
    assert changes == [(0, "lost"), (2, "ok"), (1004, "stale"), (1501, "lost"), (2003, "ok")]
    assert set(m1_health[2:]) == {"ok"}
    for t, frames in zip(times, sent, strict=True):
        m2_frames = [data for wire, data in frames if wire == 2]
        assert m2_frames == [ZERO if health[t] != "ok" else hold], t
        assert [data for wire, data in frames if wire == 1] == [hold], t
    assert _actuator(app.sim, "m2").frames_ignored == 1000
    counters = m2.freshness.counters.as_dict()
    assert {k: counters[k] for k in ("stale_events", "lost_events", "recoveries")} == {
        "stale_events": 1, "lost_events": 1, "recoveries": 1}
    assert app.system.device("m1").freshness.counters.as_dict() == {
        "missed": 0, "late": 0, "stale_events": 0, "lost_events": 0, "recoveries": 0}
