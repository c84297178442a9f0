"""The lean paths of the engine keep its meaning: interface handles, the
state copy of dirty devices only, the unpaced send path with a deadline,
the scheduler's cached due lists."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.executor import FrameExecutor, WritePlan

from conftest import arm_yaml, drain


def test_handles_read_and_write_what_the_names_do(sim_system: tuple[CanSystem, object],
                                                 listener_bus: can.BusABC) -> None:
    system, sim = sim_system
    command = system.command_handle("j1/position")
    state = system.state_handle("j1/position")
    command.value = 0.75
    assert system.get_command("j1/position") == 0.75 and command.value == 0.75
    system.set_command("j2/position", -0.5)
    assert system.command_handle("j2/position").value == -0.5
    for _ in range(3):
        system.write()
        sim.pump()  # type: ignore[attr-defined]
        system.read()
    assert state.value == system.get_state("j1/position")
    assert repr(command) == "CommandHandle('j1/position', value=0.75)"
    command.value = math.nan  # clears it, as set_command does
    assert math.isnan(system.get_command("j1/position"))
    with pytest.raises(KeyError, match="no state interface 'j9/position'"):
        system.state_handle("j9/position")
    with pytest.raises(KeyError, match="no command interface 'j9/position'"):
        system.command_handle("j9/position")


def test_a_device_that_received_nothing_keeps_its_state(sim_system: tuple[CanSystem, object]) -> None:
    system, sim = sim_system
    for i in range(1, 5):
        system.set_command(f"j{i}/position", 0.1 * i)
    system.write()
    sim.pump()  # type: ignore[attr-defined]
    system.read()
    before = {n: system.get_state(n) for n in system.state_interface_names}
    system.set_command("j1/position", math.nan)  # j1 sends nothing: it gets no reply
    system.write()
    sim.pump()  # type: ignore[attr-defined]
    system.read()
    assert system.get_state("j1/position") == before["j1/position"]
    assert not system.device("m1").dirty and not system.device("m2").dirty


def test_the_unpaced_path_skips_past_its_deadline(channel: str, clock: FakeClock,
                                                 listener_bus: can.BusABC) -> None:
    from canplug.bus import CanBus

    bus = CanBus(can.Bus(interface="virtual", channel=channel), name="b", clock=clock)
    skipped = []
    executor = FrameExecutor(bus, clock, on_unsent=lambda owner, frame: skipped.append(owner))
    frames = [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(8)) for i in range(4)]

    original = bus.send

    def slow_send(msg: can.Message, timeout_s: float) -> bool:
        clock.advance(0.0004)  # each send takes 400 µs of the plan's 1 ms
        return original(msg, timeout_s)

    bus.send = slow_send  # type: ignore[method-assign]
    try:
        result = executor.execute(WritePlan.of(frames, deadline_ns=clock.now_ns() + 1_000_000,
                                               owners=["a", "b", "c", "d"]))
        assert (result.sent, result.skipped) == (3, 1)
        assert skipped == ["d"] and executor.frames_skipped == 1
        assert [m.arbitration_id for m in drain(listener_bus)] == [0, 1, 2]
    finally:
        bus.close()


def test_rate_dividers_repeat_from_the_cache(registry: Registry, channel: str, clock: FakeClock,
                                             listener_bus: can.BusABC) -> None:
    """Dividers 1, 2 and 4 (and their staggering) give the same frames per
    cycle over many periods, from the cached due lists."""
    text = arm_yaml(channel, 3).replace(
        "node_id: 2, joint: j2}", "node_id: 2, joint: j2, command_rate_hz: 500}").replace(
        "node_id: 3, joint: j3}", "node_id: 3, joint: j3, command_rate_hz: 250}").replace(
        "simulate: true\n", "")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    try:
        for i in range(1, 4):
            system.set_command(f"j{i}/position", 0.0)
        drain(listener_bus)
        seen = []
        for _ in range(16):
            system.write()
            seen.append(sorted(m.arbitration_id for m in drain(listener_bus)))
        assert seen[:4] == [[1, 2, 3], [1], [1, 2], [1]]
        assert seen[4:] == seen[:4] * 3
    finally:
        system.shutdown()


def test_a_deadline_cuts_every_bus_alike(registry: Registry, channel: str) -> None:
    """Four buses of four actuators; each send takes 100 µs and the plan has
    1 ms: eleven frames go, spread over the buses in turns (sent one bus after
    another, the last buses got none: 24 sent, 10,040 skipped on one of 32
    buses, as measured)."""
    text = ("buses:\n" + "".join(f"  - {{name: b{k}, channel: {channel}-{k}}}\n" for k in range(4))
            + "devices:\n" + "".join(
                f"  - {{name: m{k}{i}, type: cubemars_ak80_9, node_id: {i}, bus: b{k}, joint: j{k}{i}}}\n"
                for k in range(4) for i in range(1, 5)))
    clock = FakeClock()
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    try:
        for name in system.command_interface_names:
            if name.endswith("/position"):
                system.set_command(name, 0.0)
        for bus in system.buses.values():
            original = bus.send

            def slow(msg: can.Message, timeout_s: float, original: object = original) -> bool:
                clock.advance(0.0001)
                return original(msg, timeout_s)  # type: ignore[operator]

            bus.send = slow  # type: ignore[method-assign]
        system.write(period=0.001)
        sent = {name: system.executors[name].bus.counters.tx for name in system.buses}
        skipped = {name: system.executors[name].frames_skipped for name in system.buses}
        # the enable frames, then this plan's: at 0, 100, ..., 1000 µs (the deadline
        # itself still starts one)
        assert sum(sent.values()) - 16 == 11
        assert sorted(n - 4 for n in sent.values()) == [2, 3, 3, 3]  # in turns
        assert sorted(skipped.values()) == [1, 1, 1, 2]
    finally:
        system.shutdown()


class _PaddingBus(can.BusABC):
    """A backend that writes to the payload it is given, as ``gs_usb`` pads it."""

    def __init__(self) -> None:
        super().__init__(channel="pad")
        self.sent: list[bytearray] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.data.extend(bytes(8 - len(msg.data)))  # AttributeError on bytes
        self.sent.append(msg.data)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_frames_carry_bytes_except_to_a_backend_that_writes_to_them(
        channel: str, clock: FakeClock, listener_bus: can.BusABC) -> None:
    from canplug.bus import CanBus
    from canplug.codec import MessageCodec
    from canplug.device_parts import Route

    codec = MessageCodec(cantools.database.can.Message(frame_id=0x10, name="M", length=4, signals=[]), {})
    frame = Route(codec, 0x10, False, None).frame(b"\x01\x02")
    assert type(frame.data) is bytes and frame.dlc == 2
    virtual = CanBus(can.Bus(interface="virtual", channel=channel), name="v", clock=clock)
    padding = CanBus(_PaddingBus(), name="p", clock=clock)
    try:
        assert virtual.send(frame, 0.01)
        assert type(frame.data) is bytes  # the virtual bus only copies it
        assert [bytes(m.data) for m in drain(listener_bus)] == [b"\x01\x02"]
        assert padding.send(frame, 0.01), padding.last_error
        assert padding._bus.sent == [bytearray(b"\x01\x02" + bytes(6))]  # type: ignore[union-attr]
        assert padding.counters.tx_errors == 0
    finally:
        virtual.close()
        padding.close()


def test_unpaced_buses_together_tell_what_failed(clock: FakeClock) -> None:
    from canplug.bus import CanBus
    from canplug.executor import execute_interleaved

    class Refusing(_PaddingBus):
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("refused")

    told: list[tuple[str, int]] = []
    good = CanBus(_PaddingBus(), name="good", clock=clock)
    bad = CanBus(Refusing(), name="bad", clock=clock)
    empty = CanBus(_PaddingBus(), name="empty", clock=clock)
    executors = [FrameExecutor(bus, clock, on_unsent=lambda owner, frame: told.append(
        (owner, frame.arbitration_id))) for bus in (good, bad, empty)]
    frames = [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(2)) for i in range(3)]
    try:
        results = execute_interleaved([
            (executors[0], WritePlan.of(frames, owners=["g0", "g1", "g2"])),
            (executors[1], WritePlan.of(frames[:2], owners=["b0", "b1"])),
            (executors[2], WritePlan.of([]))], clock)
        assert [(r.sent, r.failed, r.skipped) for r in results] == [(3, 0, 0), (0, 2, 0), (0, 0, 0)]
        assert told == [("b0", 0), ("b1", 1)]
        assert [e.plans for e in executors] == [1, 1, 0]
        assert executors[1].frames_failed == 2 and good.counters.tx == 3
    finally:
        for bus in (good, bad, empty):
            bus.close()


def _cycle_frames(system: CanSystem, sim: object, values: list[float]) -> list[can.Message]:
    """The frame objects m1's command went out in, one per value."""
    device = system.device("m1")
    seen = []
    original = device.frames_for_cycle

    def spy(due: object = None, now_ns: int | None = None) -> list[can.Message]:
        frames = original(due, now_ns)  # type: ignore[arg-type]
        seen.extend(frames)
        return frames

    device.frames_for_cycle = spy  # type: ignore[method-assign]
    for value in values:
        system.set_command("j1/position", value)
        system.write()
        sim.pump()  # type: ignore[attr-defined]
        system.read()
    return seen


def test_a_command_frame_is_reused_only_where_the_backend_only_reads_it(
        registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC) -> None:
    from canplug.sim import simulate_system

    for mode, reused in (("blocking", True), ("scheduled", False)):
        text = arm_yaml(channel, 1, extra=f"tx: {{mode: {mode}}}\n")
        system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                           watchdog_thread=False)
        sim = simulate_system(system)
        system.configure()
        system.activate()
        drain(listener_bus)
        try:
            values = [0.25, -0.5, 1.0, 0.5, -1.0, 0.125, 2.0, -2.0]
            frames = _cycle_frames(system, sim, values)
            assert len(frames) == 8
            assert system.device("m1").health_state.value == "ok"
            # once healthy (three good replies), the same object each cycle
            assert (len({id(f) for f in frames[4:]}) == 1) is reused, mode
            if mode == "blocking":
                # each cycle's payload went out as it was then, not as the frame is now
                sent = [m for m in drain(listener_bus) if m.arbitration_id == 1]
                decode = system.device("m1").command_messages[0].route.codec.decode
                assert [round(decode(m.data)["p_des"], 3) for m in sent][-8:] == values
        finally:
            system.shutdown()
            sim.close()


def test_a_backend_that_may_keep_the_frame_gets_a_new_one_each_cycle(
        registry: Registry, channel: str, clock: FakeClock) -> None:
    from canplug.sim import simulate_system

    from can.interfaces.virtual import VirtualBus

    class KeepingBus(VirtualBus):
        """A backend canplug does not know: it might keep or write to a frame."""

    def keeping_factory(spec: object) -> can.BusABC:
        return KeepingBus(channel=channel)

    system = CanSystem(load_config_text(arm_yaml(channel, 1)), registry.device_types, clock=clock,
                       watchdog_thread=False, bus_factory=keeping_factory)
    sim = simulate_system(system)
    system.configure()
    system.activate()
    try:
        assert not system.buses[system.device("m1").bus].reads_frames_only
        frames = _cycle_frames(system, sim, [0.25, -0.5, 1.0, 0.5, -1.0, 0.125])
        assert system.device("m1").health_state.value == "ok"
        assert len(frames) == 6 and len({id(f) for f in frames}) == 6
        assert all(type(f.data) is bytearray for f in frames)  # as the backend wants it
    finally:
        system.shutdown()
        sim.close()


def test_a_deadline_that_keeps_cutting_cuts_a_different_device_each_time(
        registry: Registry, channel: str) -> None:
    """Four actuators on one bus, room for three frames a cycle: the device
    that lost its frame goes first next cycle, so over four cycles each loses
    one (cut at the tail every time, the last device would never be commanded)."""
    clock = FakeClock()
    system = CanSystem(load_config_text(arm_yaml(channel, 4)), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    try:
        for name in system.command_interface_names:
            if name.endswith("/position"):
                system.set_command(name, 0.0)
        bus = next(iter(system.buses.values()))
        original = bus.send

        def slow(msg: can.Message, timeout_s: float) -> bool:
            clock.advance(0.0004)  # 0, 400 and 800 µs start within the 1 ms plan; 1200 does not
            return original(msg, timeout_s)

        bus.send = slow  # type: ignore[method-assign]
        before = {d.name: d.unsent for d in system.devices}
        lost_by_cycle = []
        for _ in range(4):
            system.write(period=0.001)
            lost = [d.name for d in system.devices if d.unsent != before[d.name]]
            before = {d.name: d.unsent for d in system.devices}
            lost_by_cycle.append(lost)
        assert all(len(lost) == 1 for lost in lost_by_cycle), lost_by_cycle
        assert sorted(sum(lost_by_cycle, [])) == ["m1", "m2", "m3", "m4"]
    finally:
        system.shutdown()


def _four_buses(channel: str, extra: str = "") -> str:
    return ("buses:\n" + "".join(f"  - {{name: b{k}, channel: {channel}-{k}}}\n" for k in range(4))
            + "devices:\n" + "".join(
                f"  - {{name: m{k}, type: cubemars_ak80_9, node_id: 1, bus: b{k}, joint: j{k}}}\n"
                for k in range(4)) + extra)


def test_a_receive_budget_too_short_for_all_buses_cuts_each_in_turn(
        registry: Registry, channel: str) -> None:
    """Each bus's drain uses up the whole budget: every read() reaches one bus,
    a different one each time, and the buses not reached count as behind."""
    clock = FakeClock()
    system = CanSystem(load_config_text(_four_buses(channel, "rx: {time_budget_us: 100}\n")),
                       registry.device_types, clock=clock, watchdog_thread=False)
    system.configure()
    try:
        order: list[str] = []
        for bus in system.buses.values():
            original = bus.poll_rx

            def poll(max_frames: int, budget_ns: int, bus: object = bus,
                     original: object = original) -> int:
                order.append(bus.name)  # type: ignore[attr-defined]
                clock.advance(budget_ns / 1e9)  # this drain takes all that is left
                return original(max_frames, budget_ns)  # type: ignore[operator]

            bus.poll_rx = poll  # type: ignore[method-assign]
        for _ in range(8):
            system.read()
        assert order == ["b0", "b1", "b2", "b3"] * 2
        # reads in a row each bus was not emptied in: b3 was reached last, b0 three reads ago
        assert system._behind == {"b0": 3, "b1": 2, "b2": 1, "b3": 0}
    finally:
        system.shutdown()


def test_an_unset_receive_budget_grows_with_the_period_read_is_given(
        registry: Registry, channel: str) -> None:
    auto = CanSystem(load_config_text(_four_buses(channel)), registry.device_types,
                     clock=FakeClock(), watchdog_thread=False)
    fixed = CanSystem(load_config_text(_four_buses(channel + "f", "rx: {time_budget_us: 300}\n")),
                      registry.device_types, clock=FakeClock(), watchdog_thread=False)
    try:
        assert auto.rx_budget_ns() == auto.rx_budget_ns(0.001) == 500_000  # 500 µs at 1 kHz
        assert auto.rx_budget_ns(0.006) == 1_500_000  # a quarter of a 6 ms cycle
        assert auto.rx_budget_ns(math.inf) == auto.rx_budget_ns(1.0) == 250_000_000
        assert auto.rx_budget_ns(math.nan) == 500_000
        assert fixed.rx_budget_ns(0.006) == fixed.rx_budget_ns() == 300_000  # configured: fixed
    finally:
        auto.shutdown()
        fixed.shutdown()


def test_the_loop_gives_read_and_write_the_period_it_measured(
        registry: Registry, channel: str) -> None:
    from canplug import ControlLoop

    clock = FakeClock()
    system = CanSystem(load_config_text(arm_yaml(channel, 1)), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    given: list[tuple[str, float | None]] = []
    read, write = system.read, system.write

    def spy_read(time: float | None = None, period: float | None = None) -> object:
        given.append(("read", period))
        return read(time, period)

    def spy_write(time: float | None = None, period: float | None = None, **kw: object) -> object:
        given.append(("write", period))
        return write(time, period, **kw)  # type: ignore[arg-type]

    system.read, system.write = spy_read, spy_write  # type: ignore[method-assign, assignment]
    cycle = iter(range(100))

    def controller(t: float, period: float) -> None:
        if next(cycle) == 1:
            clock.advance(0.006)  # the second cycle overruns: 6 ms
    try:
        ControlLoop(system, 1000, controller=controller).run(cycles=4)
        periods = [round(p, 6) for kind, p in given if kind == "read" and p is not None]
        assert periods[0] == 0.001 and periods[1] == 0.001  # at least the loop's period
        assert periods[2] >= 0.006  # after the long cycle: what it measured
        assert periods[3] == 0.001  # re-anchored, on time again
        assert [p for kind, p in given if kind == "write"] == [p for kind, p in given if kind == "read"]
    finally:
        system.shutdown()


def test_a_read_without_a_period_drains_for_the_cycle_it_measured(
        registry: Registry, channel: str) -> None:
    clock = FakeClock()
    system = CanSystem(load_config_text(arm_yaml(channel, 1)), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    try:
        bus = next(iter(system.buses.values()))
        budgets: list[int] = []
        original = bus.poll_rx

        def poll(max_frames: int, budget_ns: int) -> int:
            budgets.append(budget_ns)
            return original(max_frames, budget_ns)

        bus.poll_rx = poll  # type: ignore[method-assign]
        system.read()
        clock.advance(0.008)  # a loop of the caller's own, 8 ms between reads
        system.read()
        clock.advance(0.001)
        system.read(period=0.004)  # a period longer than measured is taken as given
        assert budgets == [500_000, 2_000_000, 1_000_000]
    finally:
        system.shutdown()
