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
