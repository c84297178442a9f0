"""CanBus over python-can's virtual bus: non-blocking drain, budgets, routing,
counters, send failures."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import can
import pytest

from canplug import CanBus, FakeClock, FrameError
from canplug.bus import route_key


@pytest.fixture
def pair(channel: str, clock: FakeClock) -> Iterator[tuple[can.BusABC, CanBus]]:
    """A sender and a CanBus on the same virtual channel."""
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    receiver = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    bus = CanBus(receiver, name="test", clock=clock)
    yield sender, bus
    bus.close()
    sender.shutdown()


def _frame(arbitration_id: int, data: bytes = b"\x01", *, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data)


class Recorder:
    """An RX handler that records what it was given."""

    def __init__(self, result: bool = True) -> None:
        self.result = result
        self.frames: list[tuple[bytes, int]] = []

    def __call__(self, msg: can.Message, now_ns: int) -> bool:
        self.frames.append((bytes(msg.data), now_ns))
        return self.result


def test_poll_empty_bus_returns_zero(pair: tuple[can.BusABC, CanBus], clock: FakeClock) -> None:
    _, bus = pair
    before = clock.now_ns()
    assert bus.poll_rx(100, 500_000) == 0
    assert clock.now_ns() == before
    assert clock.waits == []
    assert bus.counters.rx == 0
    assert bus.healthy


def test_poll_drains_everything_waiting(pair: tuple[can.BusABC, CanBus], clock: FakeClock) -> None:
    sender, bus = pair
    handler = Recorder()
    bus.add_observer(0x10, False, handler)
    for i in range(5):
        sender.send(_frame(0x10, bytes([i])))
    assert bus.poll_rx(100, 500_000) == 5
    assert [data for data, _ in handler.frames] == [bytes([i]) for i in range(5)]
    assert all(stamp == clock.now_ns() for _, stamp in handler.frames)
    assert bus.poll_rx(100, 500_000) == 0
    assert bus.counters.decoded == bus.counters.rx == 5


def test_poll_respects_max_frames(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair
    handler = Recorder()
    bus.add_observer(0x10, False, handler)
    for i in range(7):
        sender.send(_frame(0x10, bytes([i])))
    assert bus.poll_rx(3, 10**9) == 3
    assert [d for d, _ in handler.frames] == [b"\x00", b"\x01", b"\x02"]
    assert bus.poll_rx(3, 10**9) == 3
    assert bus.poll_rx(3, 10**9) == 1
    assert [d for d, _ in handler.frames] == [bytes([i]) for i in range(7)]
    assert bus.poll_rx(3, 10**9) == 0


def test_poll_stops_once_the_time_budget_is_spent(pair: tuple[can.BusABC, CanBus],
                                                 clock: FakeClock) -> None:
    # Each frame costs 100 us of handler time; with a 250 us budget the drain
    # has spent 300 us after the third frame and shall not start a fourth.
    sender, bus = pair
    stamps: list[int] = []

    def slow(msg: can.Message, now_ns: int) -> bool:
        stamps.append(now_ns)
        clock.advance(100e-6)
        return True

    bus.add_observer(0x10, False, slow)
    for i in range(10):
        sender.send(_frame(0x10, bytes([i])))
    start = clock.now_ns()
    assert bus.poll_rx(100, 250_000) == 3
    assert stamps == [start, start + 100_000, start + 200_000]
    # the rest stays queued for the next read
    assert bus.poll_rx(100, 10**9) == 7
    assert bus.counters.decoded == 10


def test_poll_with_a_budget_always_handles_at_least_one_frame(pair: tuple[can.BusABC, CanBus],
                                                              clock: FakeClock) -> None:
    sender, bus = pair

    def slow(msg: can.Message, now_ns: int) -> bool:
        clock.advance(1e-3)
        return True

    bus.add_observer(0x10, False, slow)
    sender.send(_frame(0x10))
    sender.send(_frame(0x10))
    assert bus.poll_rx(100, 1) == 1
    assert bus.poll_rx(100, 1) == 1
    assert bus.poll_rx(100, 1) == 0


def test_standard_and_extended_ids_route_apart(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair
    standard = Recorder()
    extended = Recorder()
    bus.add_observer(0x123, False, standard)
    bus.add_observer(0x123, True, extended)
    sender.send(_frame(0x123, b"\x05"))
    sender.send(_frame(0x123, b"\x0e", extended=True))
    sender.send(_frame(0x123, b"\x06"))
    assert bus.poll_rx(100, 10**9) == 3
    assert [d for d, _ in standard.frames] == [b"\x05", b"\x06"]
    assert [d for d, _ in extended.frames] == [b"\x0e"]
    assert route_key(0x123, False) != route_key(0x123, True)


def test_extended_only_observer_does_not_see_standard_frames(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair
    extended = Recorder()
    bus.add_observer(0x123, True, extended)
    sender.send(_frame(0x123))
    assert bus.poll_rx(100, 10**9) == 1
    assert extended.frames == []
    assert bus.counters.unknown_id == 1


def test_one_observer_per_wire_id(pair: tuple[can.BusABC, CanBus]) -> None:
    _, bus = pair
    bus.add_observer(0x123, False, Recorder())
    bus.add_observer(0x123, True, Recorder())  # a different key
    with pytest.raises(ValueError, match=r"^bus test: wire id 0x123 already has an observer$"):
        bus.add_observer(0x123, False, Recorder())


def test_every_received_frame_lands_in_exactly_one_counter(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair

    def malformed(msg: can.Message, now_ns: int) -> bool:
        raise FrameError("short frame")

    def buggy(msg: can.Message, now_ns: int) -> bool:
        raise RuntimeError("plugin bug")

    bus.add_observer(0x10, False, Recorder())
    bus.add_observer(0x11, False, Recorder(result=False))  # e.g. unknown node in payload
    bus.add_observer(0x12, False, malformed)
    bus.add_observer(0x13, False, buggy)
    frames = [
        _frame(0x10), _frame(0x10), _frame(0x10),  # 3 decoded
        _frame(0x11),  # unknown (handler says not mine)
        _frame(0x7AA), _frame(0x10, extended=True),  # unknown (no observer)
        _frame(0x12), _frame(0x12),  # 2 malformed
        can.Message(is_error_frame=True, arbitration_id=0x10, is_extended_id=False),  # error
        can.Message(arbitration_id=0x10, is_extended_id=False, is_remote_frame=True, dlc=8),  # remote
        can.Message(arbitration_id=0x12, is_extended_id=False, is_remote_frame=True, dlc=8),  # remote
        _frame(0x13),  # dispatch error
    ]
    for frame in frames:
        sender.send(frame)
    assert bus.poll_rx(100, 10**9) == len(frames)
    c = bus.counters
    assert (c.decoded, c.unknown_id, c.malformed, c.error_frames, c.remote, c.dispatch_errors) == (
        3, 3, 2, 1, 2, 1)
    assert c.rx == len(frames)
    assert c.rx == c.decoded + c.unknown_id + c.malformed + c.error_frames + c.remote + c.dispatch_errors
    assert c.rx_errors == 0
    assert c.as_dict()["rx"] == len(frames)
    # the newest error names the frame and the exception
    assert bus.last_error == "handler for 0x13 raised RuntimeError: plugin bug"


def test_malformed_frame_error_text(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair

    def malformed(msg: can.Message, now_ns: int) -> bool:
        raise FrameError("MIT_Reply: expected at most 8 bytes, got 9")

    bus.add_observer(0x12, False, malformed)
    sender.send(_frame(0x12))
    bus.poll_rx(10, 10**9)
    assert bus.last_error == "malformed frame 0x12: MIT_Reply: expected at most 8 bytes, got 9"
    assert bus.healthy  # a bad frame is not a transport failure


class FlakyBus(can.BusABC):
    """A bus whose send fails while ``fail`` is set."""

    def __init__(self, **kwargs: Any) -> None:
        self.fail = True
        self.sent: list[can.Message] = []
        self.timeouts: list[float | None] = []
        super().__init__(channel="flaky", **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.timeouts.append(timeout)
        if self.fail:
            raise can.CanOperationError("Transmit buffer full", error_code=105)
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


@pytest.fixture
def flaky(clock: FakeClock) -> Iterator[tuple[FlakyBus, CanBus]]:
    raw = FlakyBus()
    bus = CanBus(raw, name="flaky", clock=clock)
    yield raw, bus
    bus.close()


def test_send_failure_is_counted_not_raised(flaky: tuple[FlakyBus, CanBus]) -> None:
    raw, bus = flaky
    assert bus.send(_frame(0x141), 0.002) is False
    assert bus.counters.tx_errors == 1
    assert bus.counters.tx == 0
    assert not bus.healthy
    assert bus.last_error is not None
    assert bus.last_error.startswith("send 0x141 failed: ")
    assert "Transmit buffer full" in bus.last_error
    # "buffer full" is transient: retried every 50 µs until the 2 ms deadline,
    # each attempt given only the time left
    assert raw.timeouts[0] == pytest.approx(0.002)
    assert len(raw.timeouts) == bus.counters.tx_retries + 1 == 41
    assert raw.timeouts == sorted(raw.timeouts, reverse=True)
    assert bus.up  # a full queue is not a lost bus


def test_send_success_after_failure_restores_health(flaky: tuple[FlakyBus, CanBus]) -> None:
    raw, bus = flaky
    assert not bus.send(_frame(0x1), 0.001)
    raw.fail = False
    assert bus.send(_frame(0x1, b"\xaa"), 0.001) is True
    assert bus.healthy
    assert bus.counters.tx == 1
    assert bus.counters.tx_errors == 1
    assert [bytes(m.data) for m in raw.sent] == [b"\xaa"]


def test_send_reaches_the_other_side(pair: tuple[can.BusABC, CanBus]) -> None:
    sender, bus = pair
    assert bus.send(_frame(0x55, b"\x01\x02"), 0.001)
    received = sender.recv(timeout=0.0)
    assert received is not None
    assert received.arbitration_id == 0x55
    assert bytes(received.data) == b"\x01\x02"
    assert bus.counters.tx == 1


class BrokenRecvBus(FlakyBus):
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("bus off")


def test_receive_failure_is_counted_and_stops_the_drain(clock: FakeClock) -> None:
    raw = BrokenRecvBus()
    bus = CanBus(raw, name="broken", clock=clock)
    try:
        assert bus.poll_rx(100, 10**9) == 0
        assert bus.counters.rx_errors == 1
        assert bus.counters.rx == 0
        assert not bus.healthy
        assert bus.last_error == "receive failed: bus off"
    finally:
        bus.close()


class OnceBrokenRecvBus(FlakyBus):
    """Receive fails once (e.g. a transient ENOBUFS), then works."""

    def __init__(self, **kwargs: Any) -> None:
        self.broken = True
        super().__init__(**kwargs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.broken:
            self.broken = False
            raise can.CanOperationError("No buffer space available")
        return None, False


def test_health_returns_when_receive_recovers(clock: FakeClock) -> None:
    # "healthy while its newest send and receive succeeded": after the receive
    # path recovers, with no send since, the bus is healthy again.
    raw = OnceBrokenRecvBus()
    bus = CanBus(raw, name="transient", clock=clock)
    try:
        bus.poll_rx(100, 10**9)
        assert not bus.healthy
        assert bus.poll_rx(100, 10**9) == 0
        assert bus.counters.rx_errors == 1
        assert bus.healthy
    finally:
        bus.close()
