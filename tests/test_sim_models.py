"""The simulator's failure models: device firmware (RX FIFO, parse time,
reply latency), wire time and arbitration, the USB-CAN converter.

Every decision comes from frame times and the model, under a FakeClock:
nothing here depends on thread scheduling or measures time."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.frame_timing import frame_time_ns
from canplug.config_model import BusSimSpec, ConverterSpec, SimSpec
from canplug.executor import FrameExecutor, WritePlan
from canplug.sim import SimActuator, Simulation, simulate_system
from canplug.sim.wire import BusModel, arbitration_key

US = 1_000
WORST_8 = round(frame_time_ns(8, bitrate=1_000_000, worst_case=True))  # 135 µs
NOMINAL_8 = round(frame_time_ns(8, bitrate=1_000_000))  # 111 µs


def _config(channel: str, count: int, *, device_sim: str = "", bus_sim: str = "",
            rate_hz: float = 100, delay_us: float = 0) -> str:
    devices = "\n".join(
        f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}, joint: j{i}, sim: {{{device_sim}}}}}"
        for i in range(1, count + 1))
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000, sim: {{{bus_sim}}}}}\n"
            f"loop: {{rate_hz: {rate_hz}}}\n"
            f"tx: {{inter_frame_delay_us: {delay_us}}}\n"
            f"devices:\n{devices}\nsimulate: true\n")


@contextmanager
def _rig(text: str, registry: Registry, clock: FakeClock) -> Iterator[tuple[CanSystem, Simulation]]:
    spec = load_config_text(text)
    system = CanSystem(spec, registry.device_types, clock=clock)
    sim = simulate_system(system)
    try:
        system.configure()
        yield system, sim
    finally:
        system.shutdown()
        sim.close()


def _firmware(sim: Simulation, index: int = 0) -> dict[str, int]:
    return sim.stats()["can0"]["devices"][f"m{index + 1}"]


# ---- firmware: RX FIFO and parse time ----------------------------------------

@pytest.mark.parametrize(("delay_us", "dropped"), [(0, 6), (150, 0), (200, 0)])
def test_a_slow_fifo_drops_an_unpaced_burst_and_none_of_a_paced_plan(
        delay_us: float, dropped: int, channel: str, clock: FakeClock, registry: Registry) -> None:
    """2-frame FIFO, 150 µs parse: an unpaced burst of 8 commands loses 6 (the
    FIFO holds 2); paced at >= the parse time, none (the FrameExecutor waits
    on the fake clock, so each frame arrives as the previous parse ends)."""
    text = _config(channel, 1, device_sim="rx_fifo: 2, parse_time_us: 150")
    with _rig(text, registry, clock) as (system, sim):
        device = system.device("m1")
        frames = [device.encode({"position": 0.1 * i, "velocity": 0.0, "kp": 1.0, "kd": 0.1,
                                 "effort": 0.0}) for i in range(8)]
        executor = FrameExecutor(system.buses["can0"], clock)
        result = executor.execute(WritePlan.of([f for f in frames if f is not None],
                                               inter_frame_delay_ns=round(delay_us * US)))
        assert result.sent == 8  # the host's send succeeded every time
        clock.advance(0.01)
        sim.pump()
        actuator = sim.device("m1")
        assert isinstance(actuator, SimActuator)
        counters = _firmware(sim)
        assert counters["rx_dropped"] == dropped
        assert actuator.commands_received == 8 - dropped
        assert counters["parsed"] == 8 - dropped


def test_pacing_below_the_parse_time_still_loses_frames(channel: str, clock: FakeClock,
                                                        registry: Registry) -> None:
    with _rig(_config(channel, 1, device_sim="rx_fifo: 2, parse_time_us: 150"), registry,
              clock) as (system, sim):
        device = system.device("m1")
        frame = device.encode({"position": 0.0, "velocity": 0.0, "kp": 1.0, "kd": 0.1, "effort": 0.0})
        assert frame is not None
        FrameExecutor(system.buses["can0"], clock).execute(
            WritePlan.of([frame] * 8, inter_frame_delay_ns=100 * US))
        clock.advance(0.01)
        sim.pump()
        assert 0 < _firmware(sim)["rx_dropped"] < 6


def test_the_engines_tx_pacing_keeps_firmware_that_sees_every_frame_whole(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """Eight actuators whose firmware parses every frame on the bus (``rx_accept:
    all``): a write() of 8 commands back to back overflows their FIFOs, so most
    commands are lost and their replies missed; ``tx.inter_frame_delay_us``
    at the parse time loses none."""
    device_sim = "rx_fifo: 2, parse_time_us: 150, reply_latency_us: 5000, rx_accept: all"
    outcome: dict[float, tuple[int, int]] = {}
    for delay in (0.0, 150.0):
        with _rig(_config(f"{channel}-{delay:g}", 8, device_sim=device_sim, delay_us=delay),
                  registry, FakeClock()) as (system, sim):
            clock_ = system.clock
            assert isinstance(clock_, FakeClock)
            system.activate()
            for _ in range(5):
                clock_.advance(0.01)
                sim.pump()
                system.read()
                for i in range(1, 9):
                    system.set_command(f"j{i}/position", 0.0)
                    system.set_command(f"j{i}/kp", 1.0)
                    system.set_command(f"j{i}/kd", 0.1)
                system.write()
            clock_.advance(0.01)
            sim.pump()
            system.read()
            dropped = sum(c["rx_dropped"] for c in sim.stats()["can0"]["devices"].values())
            outcome[delay] = (dropped, sum(d.missed for d in system.devices))
    assert outcome[0.0][0] > 0 and outcome[0.0][1] > 0
    assert outcome[150.0] == (0, 0)


def test_replies_leave_after_the_reply_latency(channel: str, clock: FakeClock,
                                               registry: Registry) -> None:
    text = _config(channel, 1, device_sim="parse_time_us: 150, reply_latency_us: 200")
    with _rig(text, registry, clock) as (system, sim):
        start = clock.now_ns()
        system.act("m1", "enter_motor_mode")
        clock.advance(349e-6)
        sim.pump()
        assert system.buses["can0"].poll_rx(100, 10**9) == 0  # parse 150 + latency 200 not over
        clock.advance(1e-6)
        sim.pump()
        raw = system.buses["can0"].raw
        assert raw is not None
        reply = raw.recv(timeout=0)
        assert reply is not None and reply.timestamp == pytest.approx((start + 350 * US) / 1e9)


# ---- wire time and arbitration --------------------------------------------------

class _Stub:
    """A device for the bus model alone: listens to ``keys``, answers on
    ``reply_id``, sends ``ticks`` frames of ``tick_ids`` every ``period_ns``."""

    def __init__(self, name: str, keys: list[int] = (), reply_id: int | None = None,  # type: ignore[assignment]
                 tick_ids: list[int] = (), period_ns: int | None = None) -> None:  # type: ignore[assignment]
        self.name = name
        self.origin_ns = 0
        self._keys = list(keys)
        self._reply = reply_id
        self._tick_ids = list(tick_ids)
        self._period = period_ns
        self._due = 0 if period_ns is not None else None
        self.handled: list[tuple[int, int]] = []
        self.sent = 0

    def listen_keys(self) -> list[int]:
        return self._keys

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        self.handled.append((now_ns, msg.arbitration_id))
        if self._reply is None:
            return None
        return can.Message(arbitration_id=self._reply, is_extended_id=False, data=bytes(8))

    def tick(self, now_ns: int) -> list[can.Message]:
        assert self._due is not None and self._period is not None
        self._due += self._period
        self.sent += len(self._tick_ids)
        return [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(8)) for i in self._tick_ids]

    def next_tick_ns(self) -> int | None:
        return self._due


def _model(devices: list[_Stub], sim: BusSimSpec, specs: list[SimSpec] | None = None
           ) -> tuple[BusModel, list[can.Message], list[tuple[str, int, int]]]:
    delivered: list[can.Message] = []
    model = BusModel(devices, specs or [SimSpec() for _ in devices], sim, bitrate=1_000_000,
                     data_bitrate=None, origin_ns=0, deliver=delivered.append)
    trace: list[tuple[str, int, int]] = []
    model.trace = lambda what, t, msg: trace.append((what, t, msg.arbitration_id))
    return model, delivered, trace


def _host(arbitration_id: int) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=bytes(8))


@pytest.mark.parametrize(("frame_bits", "length"), [("worst_case", WORST_8), ("nominal", NOMINAL_8)])
def test_a_frame_is_seen_only_after_its_wire_time_and_stamped_then(frame_bits: str,
                                                                   length: int) -> None:
    device = _Stub("d", keys=[0x101], reply_id=0x181)
    model, delivered, _ = _model([device], BusSimSpec(wire=True, frame_bits=frame_bits))  # type: ignore[arg-type]
    model.host_frame(1000, _host(0x101))
    model.run_until(1000 + length - 1)
    assert device.handled == []
    model.run_until(1000 + length)
    assert device.handled == [(1000 + length, 0x101)]
    model.run_until(1000 + 2 * length - 1)
    assert delivered == []
    model.run_until(10**9)
    assert [(m.arbitration_id, m.timestamp) for m in delivered] == [(0x181, (1000 + 2 * length) / 1e9)]
    assert model.counters.wire_busy_ns == 2 * length


def test_the_lowest_identifier_wins_arbitration() -> None:
    a = _Stub("a", tick_ids=[0x300], period_ns=10**9)
    b = _Stub("b", tick_ids=[0x100], period_ns=10**9)
    model, delivered, trace = _model([a, b], BusSimSpec(wire=True))
    model.host_frame(0, _host(0x200))
    model.run_until(10**6)
    starts = [(t, i) for what, t, i in trace if what == "wire_start"]
    assert starts == [(0, 0x100), (WORST_8, 0x200), (2 * WORST_8, 0x300)]
    assert [m.arbitration_id for m in delivered] == [0x100, 0x300]  # the host sees the others


def test_arbitration_order_of_formats() -> None:
    std = can.Message(arbitration_id=0x100, is_extended_id=False)
    std_next = can.Message(arbitration_id=0x101, is_extended_id=False)
    ext_same_base = can.Message(arbitration_id=0x100 << 18, is_extended_id=True)
    remote = can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True)
    keys = [arbitration_key(m) for m in (std, remote, ext_same_base, std_next)]
    assert keys == sorted(keys) and len(set(keys)) == 4


def test_a_bus_past_full_load_backs_up_and_drops() -> None:
    """Two 8-byte frames every 100 µs need 270 µs of wire: the device's TX
    queue (4) fills and the rest is dropped, counted."""
    talker = _Stub("t", tick_ids=[0x10, 0x11], period_ns=100 * US)
    model, delivered, _ = _model([talker], BusSimSpec(wire=True), [SimSpec(tx_queue=4)])
    model.run_until(10_000 * US - 1)
    counters = model.firmware[0].counters
    on_wire = model.counters.frames_on_wire
    assert on_wire == pytest.approx(10_000 * US / WORST_8, abs=1)
    assert counters.tx_dropped > 100
    assert talker.sent == on_wire + counters.tx_dropped + len(model._device_q[0]) + 0
    assert len(delivered) == on_wire - 1  # the one on the wire at the end is not complete


def test_the_host_controller_queue_is_bounded_too() -> None:
    model, _, _ = _model([_Stub("d", keys=[0x101])], BusSimSpec(wire=True, tx_queue=3))
    for _ in range(10):
        model.host_frame(0, _host(0x101))
    model.run_until(10**9)
    # sent at one instant: three fit the queue before the wire takes one, seven do not
    assert model.counters.host_tx_dropped == 7 and model.counters.frames_on_wire == 3


def test_the_wire_through_the_configuration(channel: str, clock: FakeClock,
                                            registry: Registry) -> None:
    """bus.sim.wire: the reply reaches the host two frame times after the
    command left, stamped then (8-byte frames, worst case: 2 x 135 µs)."""
    with _rig(_config(channel, 1, bus_sim="wire: true"), registry, clock) as (system, sim):
        start = clock.now_ns()
        system.act("m1", "enter_motor_mode")
        clock.advance(2 * WORST_8 / 1e9 - 1e-9)
        sim.pump()
        raw = system.buses["can0"].raw
        assert raw is not None and raw.recv(timeout=0) is None
        clock.advance(1e-9)
        sim.pump()
        reply = raw.recv(timeout=0)
        assert reply is not None and reply.timestamp == pytest.approx((start + 2 * WORST_8) / 1e9)


# ---- the USB-CAN converter ----------------------------------------------------

def test_the_converter_releases_frames_in_bursts_at_its_poll_interval() -> None:
    """Frames sent every 100 µs wait for the 1 ms USB poll, then go on the
    wire back to back: bursts on the poll grid, not the host's pacing."""
    device = _Stub("d", keys=[0x101])
    converter = ConverterSpec(poll_interval_us=1000, buffer=16)
    model, _, trace = _model([device], BusSimSpec(converter=converter))
    sent = [50 * US + i * 100 * US for i in range(7)] + [1100 * US + i * 100 * US for i in range(5)]
    for t in sent:
        model.host_frame(t, _host(0x101))
    model.run_until(10**8)
    starts = [t for what, t, _ in trace if what == "wire_start"]
    first = [1000 * US + k * WORST_8 for k in range(7)]  # sent at 50..650 µs
    second = [2000 * US + k * WORST_8 for k in range(5)]  # sent at 1100..1500 µs
    assert starts == first + second
    assert model.converter_counters.largest_burst == 7
    assert model.converter_counters.polls == 2
    assert model.converter_counters.buffer_dropped == 0


def test_the_converter_drops_what_its_full_buffer_cannot_take() -> None:
    device = _Stub("d", keys=[0x101])
    converter = ConverterSpec(poll_interval_us=1000, buffer=4, host_queue=6)
    model, _, _ = _model([device], BusSimSpec(converter=converter))
    for i in range(8):
        model.host_frame(i * 100 * US, _host(0x101))
    model.run_until(10**8)
    counters = model.converter_counters
    assert counters.host_queue_dropped == 2  # the host-side queue holds 6
    assert counters.buffer_dropped == 2  # of the 6 one poll moved, the buffer took 4
    assert len(device.handled) == 4


@pytest.mark.parametrize("batched", [False, True])
def test_a_frame_sent_on_a_poll_waits_for_the_next_however_it_reaches_the_model(
        batched: bool) -> None:
    """Issue 23 item 4, the tie: a frame sent exactly on a poll waits for the
    next one (the first poll strictly after its send), also when the frame
    before it, sent on the poll before, reached the model in the same batch
    (a pump after both sends) and so scheduled that poll after it."""
    device = _Stub("d", keys=[0x101])
    converter = ConverterSpec(poll_interval_us=930, buffer=3)
    model, _, trace = _model([device], BusSimSpec(converter=converter))
    poll = 930 * US
    model.host_frame(poll, _host(0x101))
    if not batched:
        model.run_until(2 * poll - 1)
    model.host_frame(2 * poll, _host(0x102))
    model.run_until(10**8)
    starts = [(t, i) for what, t, i in trace if what == "wire_start"]
    assert starts == [(2 * poll, 0x101), (3 * poll, 0x102)]
    assert model.converter_counters.largest_burst == 1


def test_the_converter_clock_drifts_against_the_hosts() -> None:
    device = _Stub("d", keys=[0x101])
    converter = ConverterSpec(poll_interval_us=1000, drift_ppm=500)
    model, _, trace = _model([device], BusSimSpec(converter=converter))
    for k in range(4):
        model.host_frame(k * 1000 * US + 600 * US, _host(0x101))
    model.run_until(10**8)
    starts = [t for what, t, _ in trace if what == "wire_start"]
    assert starts == [(k + 1) * 1_000_500 for k in range(4)]  # 1000.5 µs a poll


def test_the_time_a_host_frame_spends_until_it_is_on_the_wire_is_measured() -> None:
    device = _Stub("d", keys=[0x101])
    model, _, _ = _model([device], BusSimSpec(converter=ConverterSpec(poll_interval_us=500)))
    model.host_frame(100 * US, _host(0x101))
    model.host_frame(100 * US, _host(0x101))
    model.run_until(10**8)
    # both wait for the poll at 500 µs; the second goes on the wire after the first
    assert model.counters.host_residence_max_ns == 500 * US + 2 * WORST_8 - 100 * US


def test_a_send_to_a_full_host_queue_waits_for_room_until_its_frame_timeout(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """A controller queue of 1 beside the frame on the wire: of a plan of 3
    commands at once, the third is refused, retried, and sent once the wire
    takes the second (135 µs later); with a frame timeout shorter than that
    it is refused for good and owes no reply (unsent)."""
    for timeout_ms, unsent in ((1.0, 0), (0.1, 1)):
        text = _config(f"{channel}-{timeout_ms:g}", 3, bus_sim="wire: true, tx_queue: 1",
                       rate_hz=100).replace("tx: {", f"tx: {{frame_timeout_ms: {timeout_ms}, ")
        with _rig(text, registry, FakeClock()) as (system, sim):
            fake = system.clock
            assert isinstance(fake, FakeClock)
            system.activate()  # 3 enable frames: waits too
            for i in range(1, 4):
                system.set_command(f"j{i}/position", 0.0)
            fake.advance(0.01)
            sim.pump()
            system.read()
            system.write()
            stats = sim.stats()["can0"]["bus"]
            devices = system.snapshot()["devices"]
            assert sum(d["unsent"] for d in devices.values()) == unsent, timeout_ms
            assert stats["host_tx_refused"] > 0 and stats["host_tx_dropped"] == 0
            assert system.buses["can0"].counters.tx_retries > 0


def test_frames_from_the_bus_reach_the_host_at_the_polls() -> None:
    device = _Stub("d", keys=[0x101], reply_id=0x181)
    model, delivered, trace = _model([device], BusSimSpec(converter=ConverterSpec(poll_interval_us=500)))
    model.host_frame(0, _host(0x101))
    model.run_until(10**8)
    # out at the first poll (500 µs), on the wire 135 µs, the reply 135 µs, in at the next poll
    to_host = [t for what, t, _ in trace if what == "to_host"]
    assert to_host == [1000 * US]
    assert delivered[0].timestamp == pytest.approx((500 * US + 2 * WORST_8) / 1e9)  # the wire's time


def test_the_article_bottleneck_a_plan_the_direct_bus_carries_is_lost_behind_a_converter(
        channel: str, registry: Registry) -> None:
    """8 actuators, commands paced at 150 µs (what their firmware needs): on a
    direct bus every command is applied and answered; behind a converter with
    a 1 ms USB poll and a 4-frame buffer, the plan arrives in bursts that the
    buffer cannot hold, and replies are missed, though every host send succeeded."""
    device_sim = "rx_fifo: 2, parse_time_us: 150"
    results = {}
    for name, bus_sim in (("direct", "wire: true"),
                          ("converter", "converter: {poll_interval_us: 1000, buffer: 4}")):
        clock = FakeClock()
        text = _config(f"{channel}-{name}", 8, device_sim=device_sim, bus_sim=bus_sim, delay_us=150)
        with _rig(text, registry, clock) as (system, sim):
            system.activate()
            for _ in range(10):
                clock.advance(0.01)
                sim.pump()
                system.read()
                for i in range(1, 9):
                    system.set_command(f"j{i}/position", 0.0)
                    system.set_command(f"j{i}/kp", 1.0)
                    system.set_command(f"j{i}/kd", 0.1)
                system.write()
                assert system.last_write is not None and system.last_write.ok
            clock.advance(0.01)
            sim.pump()
            system.read()
            stats = sim.stats()["can0"]
            results[name] = (sum(d.missed for d in system.devices),
                             stats.get("converter", {}).get("buffer_dropped", 0),
                             sum(c["rx_dropped"] for c in stats["devices"].values()))
    assert results["direct"] == (0, 0, 0)
    missed, buffer_dropped, _ = results["converter"]
    assert missed > 0 and buffer_dropped > 0


def test_converter_needs_the_wire() -> None:
    with pytest.raises(ValueError, match="expected wire: true"):
        BusSimSpec(wire=False, converter=ConverterSpec())


def test_an_inline_simulation_with_latency_answers_within_the_cycle(
        tmp_path: object, channel: str, registry: Registry) -> None:
    """Replies 350 µs after each command (parse + latency) reach a 1 kHz loop
    before its next read(): the loop's waits pump the model at its events."""
    from pathlib import Path

    from canplug.app import build_app

    assert isinstance(tmp_path, Path)
    config = tmp_path / "config.yaml"
    config.write_text(_config(channel, 4, device_sim="rx_fifo: 2, parse_time_us: 150, "
                              "reply_latency_us: 200", rate_hz=1000), encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    try:
        app.start()
        app.loop.run(cycles=200)
    finally:
        app.stop()
    snapshot = app.snapshot()
    assert snapshot["loop"]["cycles"] == 200
    assert all(d["missed"] == 0 and d["rx"] >= 199 for d in snapshot["devices"].values())


def test_the_actuator_model_takes_a_type_without_an_effort_command(
        channel: str, clock: FakeClock, registry: Registry) -> None:
    """Issue 22: the actuator model needed an ``effort`` command interface; a
    drive with no feed-forward torque has none: the law's is then 0, its
    torque limit the effort state's range."""
    from canplug import DeviceType

    base = registry.device_types["cubemars_ak80_9"].spec
    no_effort = DeviceType(base.model_copy(update={
        "name": "ak_no_feedforward",
        "command_interfaces": {k: v for k, v in base.command_interfaces.items() if k != "effort"},
        "zero_command": {k: v for k, v in base.zero_command.items() if k != "effort"}}))
    text = (f"bus: {{interface: virtual, channel: {channel}}}\nloop: {{rate_hz: 500}}\n"
            "devices:\n  - {name: m, type: ak_no_feedforward, node_id: 1, joint: j}\nsimulate: true\n")
    types = {**registry.device_types, "ak_no_feedforward": no_effort}
    system = CanSystem(load_config_text(text), types, clock=clock, watchdog_thread=False)
    sim = simulate_system(system)
    try:
        assert isinstance(sim.devices[0], SimActuator)
        system.configure()
        system.activate()
        for _ in range(500):
            clock.advance(0.002)
            sim.pump()
            system.read()
            for name, value in (("j/position", 0.7), ("j/velocity", 0.0), ("j/kp", 20.0),
                                ("j/kd", 1.0)):
                system.set_command(name, value)
            system.write()
            sim.pump()
        assert system.get_state("j/position") == pytest.approx(0.7, abs=0.02)
        assert system.snapshot()["devices"]["m"]["health"] == "ok"
    finally:
        system.shutdown()
        sim.close()


def test_a_host_frame_is_stamped_before_the_inline_model_catches_up(
        channel: str, registry: Registry) -> None:
    """Issue 23, the busy host: inside each send the inline model is brought
    up to the frame's time, on the host's thread, for as long as its
    backlog takes (here: the clock moves 120 µs in the second send's pump).
    The frame is stamped when the send hands it over, before that work, so
    evenly paced frames reach the firmware evenly spaced."""
    text = _config(channel, 3, bus_sim="wire: true", rate_hz=100)
    clock = FakeClock()
    with _rig(text, registry, clock) as (system, sim):
        model = sim.networks[0].model
        assert model is not None
        stamps: list[int] = []
        costs = iter([0, 120_000] + [0] * 100)
        run_until, host_frame = model.run_until, model.host_frame

        def slow_run_until(t: int) -> None:
            clock.set_ns(clock.now_ns() + next(costs, 0))
            run_until(t)

        def stamped(t: int, msg: can.Message) -> None:
            stamps.append(t)
            host_frame(t, msg)

        model.run_until = slow_run_until  # type: ignore[method-assign]
        model.host_frame = stamped  # type: ignore[method-assign]
        executor = FrameExecutor(system.buses["can0"], clock)
        frames = [can.Message(arbitration_id=0x1, is_extended_id=False, data=[i]) for i in range(3)]
        start = clock.now_ns()
        executor.execute(WritePlan.of(frames, inter_frame_delay_ns=200_000))
        sim.pump()
        assert [t - start for t in stamps] == [0, 200_000, 400_000]
