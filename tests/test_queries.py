"""The query-response pattern: `QueryScheduler` against the simulated power
board and against a peer the test drives by hand (a second virtual bus on the
host's channel), under a FakeClock.

The power board (``canplug_power_board``, node 1) has two queries:
``status``, a remote frame on PWR_Status (0x401, DLC 6) at 10 Hz, timeout
20 ms, 1 retry; ``firmware``, a data request PWR_Request (0x411, payload
register_id = 1) answered by PWR_Version (0x419) with register_id = 1, asked
once, timeout 50 ms, 3 retries. At most one query is in flight per device.

Cycle ``k`` of a rig runs at k ms after start: ``read()`` (answers arrive
here), then the app's idle work (``queries.service()``, then the inline
simulator if any), then the peer answers what the host sent, then 1 ms
passes. So an answer the peer gives in cycle k is read in cycle k + 1.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from canplug import CanSystem, DeviceType, FakeClock, Registry, load_config_text
from canplug.app import App, build_app
from canplug.query_scheduler import QueryCounters, QueryScheduler
from canplug.sim.sensors import power_board_values

from conftest import drain

STATUS_ID = 0x401  # PWR_Status 0x400 + node 1: the remote query and its answer
REQUEST_ID = 0x411  # PWR_Request 0x410 + node 1
VERSION_ID = 0x419  # PWR_Version 0x418 + node 1

# bus_voltage 24.00 V (2400), current -1.50 A (-150), temperature 45 degC (85),
# state_of_charge 80 % (160), little-endian as in plugins/canplug_boards/canplug_power.dbc
STATUS = bytes.fromhex("6009" "6AFF" "55" "A0")
# 20.00 V, 3.00 A, 30 degC, 100 %
STATUS_2 = bytes.fromhex("D007" "2C01" "46" "C8")
FIRMWARE_1_4_2 = bytes.fromhex("01" "01" "04" "02")  # register 1: version 1.4.2
OTHER_REGISTER = bytes.fromhex("02" "09" "08" "07")  # register 2: nobody asked

Answer = Callable[[int], bytes | None]
"""What the peer answers to a request sent in cycle k (``None``: nothing)."""


def _config(channel: str, *, simulate: bool, power: str = "", actuator: bool = False) -> str:
    """One bus with the power board at node 1 (flow-mapping entries ``power``
    added), optionally an AK80-9 at node 1 (joint j1)."""
    extra = f", {power}" if power else ""
    return (
        f"bus: {{name: rear, interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
        "loop: {rate_hz: 1000}\n"
        "devices:\n"
        f"  - {{name: power, type: canplug_power_board, node_id: 1{extra}}}\n"
        + ("  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n" if actuator else "")
        + f"simulate: {'true' if simulate else 'false'}\n"
    )


def _from_host(msg: can.Message) -> bool:
    """Whether a frame seen on the listener was sent by the host (the
    simulated board only sends PWR_Status data frames and PWR_Version)."""
    return msg.is_remote_frame or msg.arbitration_id not in (STATUS_ID, VERSION_ID)


class _Rig:
    """An app under a FakeClock, driven cycle by cycle; without a simulator
    the listener answers as the board would (see the module docstring)."""

    def __init__(self, app: App, clock: FakeClock, listener: can.BusABC) -> None:
        self.app = app
        self.clock = clock
        self.listener = listener
        self.k = 0
        self.answer_status: Answer = lambda k: STATUS
        self.answer_firmware: Answer = lambda k: FIRMWARE_1_4_2
        self.host: list[tuple[int, can.Message]] = []  # (cycle, frame) the host sent
        self.seen: list[can.Message] = []  # every frame on the bus, in order
        self.states: list[dict[str, str]] = []  # per cycle: stream -> health judged by read()

    def start(self) -> None:
        self.app.start()
        self.seen.extend(drain(self.listener))

    def send(self, arbitration_id: int, data: bytes) -> None:
        """The peer sends a data frame now (read by the next cycle)."""
        self.listener.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data))

    def cycle(self) -> list[can.Message]:
        system = self.app.system
        system.read()
        self.states.append({s.name: s.freshness.state.value for s in system.device("power").streams})
        self.app.idle()
        frames = drain(self.listener)
        self.seen.extend(frames)
        host = [m for m in frames if _from_host(m)]
        for msg in host:
            self.host.append((self.k, msg))
            if self.app.sim is not None:
                continue
            if msg.arbitration_id == STATUS_ID and msg.is_remote_frame:
                data = self.answer_status(self.k)
                if data is not None:
                    self.send(STATUS_ID, data)
            elif msg.arbitration_id == REQUEST_ID:
                data = self.answer_firmware(self.k)
                if data is not None:
                    self.send(VERSION_ID, data)
        self.clock.advance(0.001)
        self.k += 1
        return host

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.cycle()

    def run_until(self, k: int) -> None:
        """Run the cycles before cycle ``k`` (the clock then reads k ms)."""
        while self.k < k:
            self.cycle()

    def sends(self, query: str) -> list[int]:
        """Cycles in which the host sent ``query``'s request."""
        if query == "status":
            return [k for k, m in self.host if m.arbitration_id == STATUS_ID and m.is_remote_frame]
        return [k for k, m in self.host if m.arbitration_id == REQUEST_ID]

    def counters(self, query: str) -> QueryCounters:
        return self.app.queries.counters("power", query)

    def state(self, name: str) -> float:
        return self.app.system.get_state(f"power/{name}")


RigFactory = Callable[..., _Rig]
"""``make(simulate=..., power="...", actuator=...)``: a started :class:`_Rig`."""


@pytest.fixture
def make_rig(tmp_path: Path, channel: str, clock: FakeClock, registry: Registry,
             listener_bus: can.BusABC) -> Iterator[RigFactory]:
    apps: list[App] = []

    def make(*, simulate: bool = False, power: str = "", actuator: bool = False) -> _Rig:
        path = tmp_path / f"power{len(apps)}.yaml"
        path.write_text(_config(channel, simulate=simulate, power=power, actuator=actuator),
                        encoding="utf-8")
        app = build_app(path, registry, clock=clock)
        apps.append(app)
        rig = _Rig(app, clock, listener_bus)
        rig.start()
        return rig

    yield make
    for app in apps:
        app.stop()


def _counters(**given: int) -> dict[str, int]:
    return {**{k: 0 for k in ("sent", "answered", "retries", "failed", "late", "send_errors", "skipped")},
            **given}


# ---- the frames on the wire --------------------------------------------------------------

def test_status_query_is_a_remote_frame_on_the_status_id_with_dlc_6(make_rig: RigFactory) -> None:
    rig = make_rig()
    host = rig.cycle()
    assert len(host) == 1  # firmware waits: one query in flight per device
    msg = host[0]
    assert (msg.arbitration_id, msg.is_remote_frame, msg.is_extended_id, msg.dlc) == \
        (STATUS_ID, True, False, 6)
    assert rig.counters("status").sent == 1
    assert rig.counters("firmware").sent == 0


def test_firmware_query_is_a_data_request_for_register_1(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.cycle()  # status asked, answered by the peer
    host = rig.cycle()  # its answer read; the firmware query goes out
    assert [(m.arbitration_id, m.is_remote_frame, m.is_extended_id, bytes(m.data)) for m in host] == \
        [(REQUEST_ID, False, False, b"\x01")]


# ---- answers through the normal receive path ------------------------------------------------

def test_answers_update_the_state_interfaces_in_read(make_rig: RigFactory) -> None:
    rig = make_rig()
    system = rig.app.system
    rig.cycle()  # the peer answered status with STATUS
    # the answer waits on the bus: neither the scheduler nor the state knows it yet
    assert rig.counters("status").answered == 0
    assert math.isnan(rig.state("bus_voltage"))
    system.read()
    assert rig.counters("status").answered == 1
    assert rig.counters("status").sent == 1
    assert rig.state("bus_voltage") == pytest.approx(24.0)
    assert rig.state("current") == pytest.approx(-1.5)
    assert rig.state("temperature") == 45.0
    assert rig.state("state_of_charge") == 80.0
    assert math.isnan(rig.state("firmware_major"))
    rig.run(2)  # cycle 1: firmware asked and answered; cycle 2 reads it
    assert (rig.state("firmware_major"), rig.state("firmware_minor"), rig.state("firmware_patch")) == \
        (1.0, 4.0, 2.0)
    assert rig.counters("firmware") == QueryCounters(sent=1, answered=1)
    # the next status round brings new values
    rig.answer_status = lambda k: STATUS_2
    rig.run_until(102)  # round 100 answered, read in cycle 101
    assert rig.sends("status") == [0, 100]
    assert (rig.state("bus_voltage"), rig.state("current"), rig.state("temperature"),
            rig.state("state_of_charge")) == pytest.approx((20.0, 3.0, 30.0, 100.0))
    assert rig.app.system.snapshot()["devices"]["power"]["health"] == "ok"


def test_simulated_board_answers_both_queries(make_rig: RigFactory) -> None:
    rig = make_rig(simulate=True)
    rig.run(1000)
    # status at 10 Hz, on its own schedule; firmware asked once
    assert rig.sends("status") == list(range(0, 1000, 100))
    assert rig.sends("firmware") == [1]
    assert rig.counters("status") == QueryCounters(sent=10, answered=10)
    assert rig.counters("firmware") == QueryCounters(sent=1, answered=1)
    # the values of the last status answer, given by the board at t = 0.9 s
    # (encoded to the nearest raw step of each signal)
    expected = power_board_values(0.9)
    assert rig.state("bus_voltage") == pytest.approx(expected["bus_voltage"], abs=0.005 + 1e-9)
    assert rig.state("current") == pytest.approx(expected["current"], abs=0.005 + 1e-9)
    assert rig.state("temperature") == pytest.approx(expected["temperature"], abs=0.5)
    assert rig.state("state_of_charge") == pytest.approx(expected["state_of_charge"], abs=0.25)
    assert rig.state("firmware_major") == 1.0
    assert (rig.state("firmware_minor"), rig.state("firmware_patch")) == (4.0, 2.0)
    snapshot = rig.app.snapshot()
    power = snapshot["devices"]["power"]
    assert power["health"] == "ok"
    assert power["queries"] == {
        "status": {**_counters(sent=10, answered=10), "in_flight": False},
        "firmware": {**_counters(sent=1, answered=1), "in_flight": False},
    }
    assert {name: m["health"] for name, m in power["streams"].items()} == \
        {"status": "ok", "firmware": "ok"}
    assert (power["streams"]["status"]["rx"], power["streams"]["firmware"]["rx"]) == (10, 1)
    bus = snapshot["buses"]["rear"]
    assert (bus["malformed"], bus["unknown_id"], bus["remote"]) == (0, 0, 0)


def test_one_query_in_flight_orders_the_frames_on_the_bus(make_rig: RigFactory) -> None:
    rig = make_rig(simulate=True)
    rig.run(3)
    assert [(m.arbitration_id, m.is_remote_frame, bytes(m.data)) for m in rig.seen] == [
        (STATUS_ID, True, b""),  # host: status (RTR)
        (STATUS_ID, False, rig.seen[1].data),  # board: its status
        (REQUEST_ID, False, b"\x01"),  # host: firmware, only once status is answered
        (VERSION_ID, False, FIRMWARE_1_4_2),  # board: version 1.4.2
    ]
    assert len(rig.seen[1].data) == 6


def test_firmware_query_waits_while_status_is_in_flight(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_status = lambda k: None  # the peer answers status late, by hand
    rig.run_until(10)
    assert rig.sends("status") == [0]
    assert rig.sends("firmware") == []  # due since start, but status is in flight
    rig.send(STATUS_ID, STATUS)  # within status's 20 ms
    rig.cycle()
    # the answer read in cycle 10 frees the slot; firmware goes out in the same cycle
    assert [k for k, _ in rig.host] == [0, 10]
    assert rig.sends("firmware") == [10]
    assert rig.counters("status") == QueryCounters(sent=1, answered=1)


def test_two_queries_in_flight_when_the_device_type_allows_it(
        channel: str, clock: FakeClock, registry: Registry, listener_bus: can.BusABC) -> None:
    base = registry.device_types["canplug_power_board"]
    wide = DeviceType(base.spec.model_copy(update={"name": "power_wide", "max_queries_in_flight": 2}))
    text = _config(channel, simulate=False).replace("canplug_power_board", "power_wide")
    system = CanSystem(load_config_text(text), {**registry.device_types, "power_wide": wide},
                       clock=clock, watchdog_thread=False)
    scheduler = QueryScheduler(system)
    system.configure()
    try:
        system.activate()
        scheduler.start()
        assert scheduler.service() == 2
        assert [(m.arbitration_id, m.is_remote_frame) for m in drain(listener_bus)] == \
            [(STATUS_ID, True), (REQUEST_ID, False)]
    finally:
        system.shutdown()


# ---- timeouts, retries, failures ------------------------------------------------------------

def test_unanswered_status_is_retried_after_its_timeout_then_failed(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_status = lambda k: None
    rig.run(300)
    # sent at 0; not answered within 20 ms: retried at 21 (the first service
    # more than 20 ms later); the retry unanswered: failed at 42. The next
    # round is due 100 ms after the first attempt of the last one.
    assert rig.sends("status") == [0, 21, 100, 121, 200, 221]
    assert rig.counters("status") == QueryCounters(sent=6, answered=0, retries=3, failed=3)
    # the slot was free once status failed at 42
    assert rig.sends("firmware") == [42]
    assert rig.counters("firmware") == QueryCounters(sent=1, answered=1)
    queries = rig.app.snapshot()["devices"]["power"]["queries"]
    assert queries == {
        "status": {**_counters(sent=6, retries=3, failed=3), "in_flight": False},
        "firmware": {**_counters(sent=1, answered=1), "in_flight": False},
    }
    power = rig.app.system.device("power")
    status = next(s for s in power.streams if s.name == "status")
    assert status.freshness.counters.missed == 3
    assert power.missed == 3


def test_rounds_missed_while_another_query_holds_the_slot_are_counted(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_firmware = lambda k: None  # firmware is never answered: 4 attempts of 50 ms
    rig.run(320)
    # status at 0, answered in cycle 1, which frees the slot for firmware: sent at 1,
    # retried at 52, 103, 154, failed at 205. Status was due at 100 and waited for the
    # slot until 205: the round due at 200 was never asked.
    assert rig.sends("firmware") == [1, 52, 103, 154]
    assert rig.sends("status") == [0, 205, 305]
    assert rig.counters("status") == QueryCounters(sent=3, answered=3, skipped=1)
    assert rig.counters("firmware") == QueryCounters(sent=4, retries=3, failed=1)


def test_answer_to_the_retry_counts_as_answered(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_status = lambda k: None if k == 0 else STATUS
    rig.run(30)
    assert rig.sends("status") == [0, 21]
    assert rig.counters("status") == QueryCounters(sent=2, answered=1, retries=1)
    assert rig.sends("firmware") == [22]
    assert rig.state("bus_voltage") == pytest.approx(24.0)


@pytest.mark.parametrize(("max_missed", "first_stale"), [
    (1, 343),  # round 300 failed at 342 (retry at 321), judged by read 343
    (2, 443),  # round 400 failed at 442
    # With the default 3 the stream goes stale by age first: its stale timeout
    # is 300 ms (3 periods) and the last answer was read at 201.
    (3, 502),
])
def test_failed_queries_make_their_stream_stale_after_max_missed(
        make_rig: RigFactory, max_missed: int, first_stale: int) -> None:
    rig = make_rig(power=f"policy: {{max_missed: {max_missed}}}")
    rig.answer_status = lambda k: STATUS if k < 300 else None
    rig.run(first_stale + 1)
    status = [s["status"] for s in rig.states]
    assert status[0] == "lost"  # nothing yet
    assert set(status[1:first_stale]) == {"ok"}
    assert status[first_stale] == "stale"
    assert rig.counters("status").failed == min(max_missed, 2)
    assert rig.app.system.device("power").health_state.value == "stale"
    messages = rig.app.system.snapshot()["devices"]["power"]["streams"]
    assert {name: m["health"] for name, m in messages.items()} == {"status": "stale", "firmware": "ok"}
    assert messages["status"]["missed"] == min(max_missed, 2)
    assert messages["status"]["age_s"] == pytest.approx((first_stale + 1 - 201) / 1000)  # now: one cycle on


def test_stream_recovers_with_the_next_answer(make_rig: RigFactory) -> None:
    rig = make_rig(power="policy: {max_missed: 1}")
    rig.answer_status = lambda k: None if 300 <= k < 400 else STATUS
    rig.run(402)
    status = [s["status"] for s in rig.states]
    assert status[343] == "stale"
    assert set(status[343:401]) == {"stale"}
    assert status[401] == "ok"  # recover_after is 1 for query streams
    power = rig.app.system.device("power")
    stream = next(s for s in power.streams if s.name == "status")
    assert (stream.freshness.counters.stale_events, stream.freshness.counters.recoveries) == (1, 1)


def test_late_answer_is_counted_late(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_status = lambda k: None if k < 100 else STATUS
    rig.run_until(50)  # status failed at 42 (retry at 21)
    assert rig.counters("status") == QueryCounters(sent=2, retries=1, failed=1)
    rig.send(STATUS_ID, STATUS)  # the board answers, 29 ms after the retry timed out
    rig.cycle()
    assert rig.counters("status") == QueryCounters(sent=2, retries=1, failed=1, late=1)
    rig.run_until(102)  # round 100, answered in time
    assert rig.counters("status") == QueryCounters(sent=3, answered=1, retries=1, failed=1, late=1)
    assert rig.app.snapshot()["devices"]["power"]["queries"]["status"]["late"] == 1


def test_response_for_another_register_updates_nothing(make_rig: RigFactory) -> None:
    rig = make_rig()
    rig.answer_firmware = lambda k: OTHER_REGISTER if k == 1 else FIRMWARE_1_4_2
    rig.run(3)  # firmware asked in cycle 1, answered with register 2, read in cycle 2
    power = rig.app.system.device("power")
    firmware = next(s for s in power.streams if s.name == "firmware")
    assert power.unmatched == 1
    assert (firmware.rx, firmware.freshness.stamp_ns) == (0, None)
    for name in ("firmware_major", "firmware_minor", "firmware_patch"):
        assert math.isnan(rig.state(name)), name
    assert rig.state("bus_voltage") == pytest.approx(24.0)  # status is untouched
    assert rig.counters("firmware") == QueryCounters(sent=1)
    assert rig.app.queries.snapshot()["power"]["firmware"]["in_flight"] is True
    # still waiting for register 1: retried after its 50 ms, then answered
    rig.run_until(54)
    assert rig.sends("firmware") == [1, 52]
    assert rig.counters("firmware") == QueryCounters(sent=2, answered=1, retries=1)
    assert (rig.state("firmware_major"), rig.state("firmware_minor"), rig.state("firmware_patch")) == \
        (1.0, 4.0, 2.0)
    assert power.unmatched == 1


# ---- outside the control path -----------------------------------------------------------------

def test_service_never_waits(make_rig: RigFactory, clock: FakeClock) -> None:
    rig = make_rig()
    rig.answer_status = lambda k: None
    rig.answer_firmware = lambda k: None
    app = rig.app
    total = 0
    for _ in range(300):
        app.system.read()
        before, waits = clock.now_ns(), list(clock.waits)
        total += app.queries.service()
        assert clock.now_ns() == before
        assert clock.waits == waits
        clock.advance(0.001)
    assert clock.waits == []
    # it sent first attempts and retries, and expired queries, all without waiting
    status, firmware = app.queries.counters("power", "status"), app.queries.counters("power", "firmware")
    assert total == status.sent + firmware.sent > 0
    assert status.retries > 0 and status.failed > 0 and firmware.retries > 0


def test_read_and_write_send_no_query_frames(make_rig: RigFactory, listener_bus: can.BusABC,
                                            clock: FakeClock) -> None:
    rig = make_rig(actuator=True)  # queries due since start, never serviced below
    system = rig.app.system
    system.set_command("j1/position", 0.5)
    for _ in range(300):
        system.read()
        system.write()
        clock.advance(0.001)
    frames = drain(listener_bus)
    assert len(frames) == 300
    assert {(m.arbitration_id, m.is_remote_frame) for m in frames} == {(1, False)}  # m1's commands
    assert rig.counters("status").sent == rig.counters("firmware").sent == 0
    # the queries were due all along: the next service sends one
    assert rig.app.queries.service() == 1
    assert [(m.arbitration_id, m.is_remote_frame) for m in drain(listener_bus)] == [(STATUS_ID, True)]
