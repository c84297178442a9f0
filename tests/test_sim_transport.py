"""The simulated side's send on python-can's virtual bus: what
``VirtualBus.send`` does (every other bus of the channel gets the frame,
stamped, with the channel and ``is_rx``), without its deep copy."""

from __future__ import annotations

import time

import can
import pytest

from canplug.sim.network import _virtual_sender


def _frame(data: bytes | bytearray, **fields: object) -> can.Message:
    msg = can.Message(arbitration_id=0x123, is_extended_id=False, dlc=len(data), check=False,
                      **fields)  # type: ignore[arg-type]
    msg.data = data  # type: ignore[assignment]  # as the simulator's routes build them
    return msg


@pytest.mark.parametrize("preserve", [False, True])
def test_each_receiver_gets_its_own_frame_as_python_can_would(channel: str, preserve: bool) -> None:
    sim = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                  preserve_timestamps=preserve)
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    other = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        send = _virtual_sender(sim)
        assert send is not None
        payload = bytes(range(8))
        before = time.time()
        send(_frame(payload, timestamp=12.5))
        after = time.time()
        sim.send(_frame(payload, timestamp=12.5))  # python-can's own, for the comparison
        for bus in (host, other):
            ours, theirs = bus.recv(0.1), bus.recv(0.1)
            assert ours is not None and theirs is not None
            assert ours.equals(theirs, timestamp_delta=None)
            assert ours.is_rx and ours.channel == theirs.channel == channel
            assert bytes(ours.data) == payload
            if preserve:
                assert ours.timestamp == theirs.timestamp == 12.5
            else:
                assert before <= ours.timestamp <= after
        assert sim.recv(0) is None  # no echo, as asked
        first, second = (b.recv(0.1) for b in (host, other))
        assert first is None and second is None
    finally:
        for bus in (sim, host, other):
            bus.shutdown()


def test_receivers_do_not_share_a_payload_they_could_change(channel: str) -> None:
    sim = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    a = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    b = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        send = _virtual_sender(sim)
        assert send is not None
        source = bytearray(b"\x01\x02")
        send(_frame(source))
        got_a, got_b = a.recv(0.1), b.recv(0.1)
        assert got_a is not None and got_b is not None and got_a is not got_b
        source[0] = 0xFF  # the sender's buffer changes after the send: nobody sees it
        assert bytes(got_a.data) == bytes(got_b.data) == b"\x01\x02"
        assert got_a.data is not source
    finally:
        for bus in (sim, a, b):
            bus.shutdown()


def test_a_closed_bus_refuses_as_python_can_does(channel: str) -> None:
    sim = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    send = _virtual_sender(sim)
    assert send is not None
    sim.shutdown()
    with pytest.raises(can.CanOperationError):
        send(_frame(b"\x00"))
    host.shutdown()


def test_another_kind_of_bus_keeps_its_own_send(channel: str) -> None:
    """Only python-can's own virtual bus: a subclass may send otherwise."""

    class Counting(can.interfaces.virtual.VirtualBus):
        pass

    bus = Counting(channel=channel)
    try:
        assert _virtual_sender(bus) is None
    finally:
        bus.shutdown()


class _Queued(can.BusABC):
    """A transport holding frames that reached it while the simulator was
    busy, each with the receive stamp its kernel gave it (the wall clock)."""

    def __init__(self, frames: list[can.Message]) -> None:
        super().__init__(channel="queued")
        self.frames = frames

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.frames.pop(0) if self.frames else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


def test_across_a_transport_frames_keep_the_time_they_arrived_not_when_they_were_read() -> None:
    """Issue 23 item 4: a simulator process that stalls reads a backlog at
    once; taken at the time it read them, three commands paced 1 ms apart
    would reach its bus model as one burst. The transport's stamp (the
    kernel's receive time on the wall clock, as udp_multicast's and
    SocketCAN's) keeps their spacing."""
    from canplug.clock import MonotonicClock
    from canplug.config_model import BusSimSpec, BusSpec
    from canplug.sim.network import SimNetwork

    device = _Listener()
    frames: list[can.Message] = []
    clock = MonotonicClock()
    network = SimNetwork("queued", [device], clock, bus_spec=BusSpec(
        channel="queued", bitrate=1_000_000, sim=BusSimSpec(wire=True)), transport=_Queued(frames))
    time.sleep(0.005)  # the simulator busy elsewhere while the frames come in
    now = time.time()
    frames += [can.Message(arbitration_id=0x101, data=bytes(8), timestamp=now - 0.004 + 0.001 * k)
               for k in range(3)]
    hosts: list[int] = []
    assert network.model is not None
    network.model.trace = lambda what, t, msg: hosts.append(t) if what == "host" else None
    try:
        network.pump()
    finally:
        network.close()
    assert len(hosts) == 3
    gaps = [b - a for a, b in zip(hosts, hosts[1:])]
    assert all(0.9e6 <= gap <= 1.1e6 for gap in gaps), gaps  # 1 ms apart, as they arrived


class _Listener:
    name = "d"
    origin_ns = 0

    def listen_keys(self) -> list[int]:
        return [0x101]

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        return None

    def tick(self, now_ns: int) -> list[can.Message]:
        return []

    def next_tick_ns(self) -> int | None:
        return None
