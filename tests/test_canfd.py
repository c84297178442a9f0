"""CAN FD end to end: frame lengths against hand-computed numbers, the bus
configuration, which DBC messages are FD, FD frames out of ``write()`` and
into ``read()`` on python-can's virtual bus, the simulator, the budget, and
``canplug check``.

The device type is ``tests/data/canfd/fd_servo.yaml`` (pure YAML): a 64-byte
command marked CAN FD by its DBC ``VFrameFormat`` and a 32-byte reply that is
FD by its length alone.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from canplug import CanSystem, ConfigError, DbcError, FakeClock, Registry, load_config_text
from canplug.bus import CanBus
from canplug.frame_timing import (
    fd_frame_bits,
    fd_length,
    frame_bit_times,
    frame_bits,
    frame_time_ns,
)
from canplug.budget import Flow
from canplug.config import load_device_type_file, load_system
from canplug.codec import compile_message
from canplug.dbc import load_dbc
from canplug.device_build import build_device
from canplug.sim import simulate_system
from canplug.device_type import DeviceType
from canplug.device_type_spec import FeedbackSpec
from canplug.config_model import BusSpec, DeviceSpec

from conftest import assert_healthy_run, drain

DATA = Path(__file__).resolve().parent / "data" / "canfd"
FD_TYPE = DATA / "fd_servo.yaml"
FD_DBC = cantools.database.load_file(str(DATA / "fd_servo.dbc"), strict=True)
COMMAND_ID = 0x100 + 1  # offset addressing, node 1
REPLY_ID = 0x180 + 1
FD_BUS = "fd: true, data_bitrate: 5000000"


# ---- frame lengths, by hand ---------------------------------------------------
#
# ISO 11898-1:2015. Arbitration phase (nominal bitrate) A + 13, A = 17 (11-bit
# id) or 36 (29-bit id). Data phase 1 + 4 + 8n + 4 + CRC + fixed stuff bits:
# CRC-17 + 6 for n <= 16, CRC-21 + 7 above. Worst case: + floor((A - 1) / 4)
# in the arbitration phase, + floor((A + 5 + 8n - 1) / 4) - floor((A - 1) / 4)
# in the data phase.


@pytest.mark.parametrize(
    ("data_bytes", "extended", "nominal", "worst"),
    [
        # 11-bit, 64 bytes: 30 | 1+4+512+4+21+7 = 549; worst 30+4 | 549 + floor(533/4) - 4 = 678
        (64, False, (30, 549), (34, 678)),
        # 11-bit, 16 bytes, the last CRC-17 size: 1+4+128+4+17+6 = 160; + floor(149/4) - 4 = 33
        (16, False, (30, 160), (34, 193)),
        # 11-bit, 20 bytes, the first CRC-21 size: 1+4+160+4+21+7 = 197; + floor(181/4) - 4 = 41
        (20, False, (30, 197), (34, 238)),
        # 29-bit, 16 bytes: 36+13 = 49 | 160; worst 49 + floor(35/4) = 57 | 160 + floor(168/4) - 8 = 194
        (16, True, (49, 160), (57, 194)),
        # 29-bit, 64 bytes: 49 | 549; worst 57 | 549 + floor(552/4) - 8 = 679
        (64, True, (49, 549), (57, 679)),
        # 11-bit, 0 bytes: 30 | 1+4+4+17+6 = 32; worst 34 | 32 + floor(21/4) - 4 = 33
        (0, False, (30, 32), (34, 33)),
        # 11-bit, 8 bytes: 30 | 1+4+64+4+17+6 = 96; worst 34 | 96 + floor(85/4) - 4 = 113
        (8, False, (30, 96), (34, 113)),
    ],
)
def test_fd_frame_bits(data_bytes: int, extended: bool, nominal: tuple[int, int],
                       worst: tuple[int, int]) -> None:
    assert fd_frame_bits(data_bytes, extended=extended) == nominal
    assert fd_frame_bits(data_bytes, extended=extended, worst_case=True) == worst
    bits = fd_frame_bits(data_bytes, extended=extended)
    assert (bits.arbitration, bits.data) == nominal


def test_worked_example_64_bytes_at_1_and_5_mbit() -> None:
    """The worked example of the budget docstring and docs/config.md."""
    rates = {"bitrate": 1_000_000, "data_bitrate": 5_000_000}
    # 30 bits at 1 Mbit/s + 549 bits at 5 Mbit/s = 30 µs + 109.8 µs
    assert frame_time_ns(64, fd=True, **rates) == pytest.approx(139_800.0, abs=1e-6)
    # worst case: 34 µs + 678 / 5 µs = 34 µs + 135.6 µs
    assert frame_time_ns(64, fd=True, worst_case=True, **rates) == pytest.approx(169_600.0, abs=1e-6)
    # in nominal bit times: 30 + 549 / 5, 34 + 678 / 5, printed as such
    assert frame_bit_times(64, fd=True, **rates) == 139.8
    assert frame_bit_times(64, fd=True, worst_case=True, **rates) == 169.6
    assert str(frame_bit_times(64, fd=True, **rates)) == "139.8"


def test_29_bit_16_bytes_with_bitrate_switch() -> None:
    rates = {"bitrate": 500_000, "data_bitrate": 2_000_000}
    # 49 bits at 500 kbit/s = 98 µs, 160 bits at 2 Mbit/s = 80 µs
    assert frame_time_ns(16, extended=True, fd=True, **rates) == pytest.approx(178_000.0)
    assert frame_bit_times(16, extended=True, fd=True, **rates) == 49 + 160 / 4  # 89
    # worst: 57 bits = 114 µs, 194 bits = 97 µs
    assert frame_time_ns(16, extended=True, fd=True, worst_case=True, **rates) == pytest.approx(211_000.0)
    assert frame_bit_times(16, extended=True, fd=True, worst_case=True, **rates) == 105.5


def test_crc_boundary_16_to_20_bytes() -> None:
    """Four more bytes cost 32 data bits, 4 more CRC bits and one more fixed stuff bit."""
    assert fd_frame_bits(20).data - fd_frame_bits(16).data == 32 + 4 + 1
    rates = {"bitrate": 1_000_000, "data_bitrate": 4_000_000}
    assert frame_bit_times(20, fd=True, **rates) == 30 + 197 / 4  # 79.25
    assert frame_bit_times(20, fd=True, worst_case=True, **rates) == 34 + 238 / 4  # 93.5
    assert frame_time_ns(20, fd=True, **rates) == pytest.approx(79_250.0)


def test_fd_without_bitrate_switch_runs_at_the_nominal_rate() -> None:
    # no data bitrate: both phases at 1 Mbit/s; an 8-byte FD frame is longer than a classic one
    assert frame_bit_times(8, fd=True) == 30 + 96 == 126
    assert frame_bit_times(8, fd=True, worst_case=True) == 34 + 113 == 147
    assert frame_time_ns(8, fd=True, bitrate=1_000_000) == pytest.approx(126_000.0)
    assert frame_bit_times(64, fd=True, bitrate=1_000_000) == 579
    assert frame_time_ns(64, fd=True, worst_case=True, bitrate=1_000_000) == pytest.approx(712_000.0)
    # a data bitrate equal to the bitrate is the same thing
    assert frame_bit_times(64, fd=True, bitrate=1_000_000, data_bitrate=1_000_000) == 579


def test_classic_frames_are_unchanged() -> None:
    assert frame_bit_times(8) == frame_bits(8) == 111
    assert frame_bit_times(8, worst_case=True) == 135
    assert frame_bit_times(8, extended=True, bitrate=1_000_000, data_bitrate=5_000_000) == 131
    assert frame_time_ns(8, bitrate=500_000) == 222_000.0
    assert frame_time_ns(8, bitrate=1_000_000, worst_case=True, data_bitrate=5_000_000) == 135_000.0
    with pytest.raises(ValueError, match="0..8 data bytes, got 12"):
        frame_bit_times(12)


def test_fd_sizes() -> None:
    with pytest.raises(ValueError, match="CAN FD carries 0, 1, .* 48, 64 data bytes, got 10"):
        fd_frame_bits(10)
    with pytest.raises(ValueError, match="needs the \\(nominal\\) bitrate"):
        frame_bit_times(8, fd=True, data_bitrate=5_000_000)
    assert [fd_length(n) for n in (0, 8, 9, 12, 13, 33, 64, 70)] == [0, 8, 12, 12, 16, 48, 64, 64]


def test_measured_wire_bits_count_fd_frames(channel: str) -> None:
    """The engine's own count (``wire_bits``) uses the FD length, not 8 bytes."""
    raw = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    bus = CanBus(raw, name="fd", clock=FakeClock(), bitrate=1_000_000, data_bitrate=5_000_000)
    try:
        def frame(size: int, **flags: bool) -> can.Message:
            return can.Message(arbitration_id=1, data=bytes(size), **{"is_extended_id": False, **flags})

        frames_and_bits: list[tuple[can.Message, float]] = [
            (frame(64, is_fd=True, bitrate_switch=True), 139.8),
            (frame(64, is_fd=True), 579),  # no BRS: both phases at the bitrate
            (frame(10, is_fd=True, bitrate_switch=True), 30 + fd_frame_bits(12).data / 5),  # padded
            (frame(16, is_fd=True, bitrate_switch=True, is_extended_id=True), 49 + 160 / 5),
            (frame(8), 111),  # classic
        ]
        for msg, bits in frames_and_bits:
            before = bus.counters.wire_bits
            assert bus.send(msg, 0.01)
            assert bus.counters.wire_bits - before == pytest.approx(bits)
        for msg, bits in frames_and_bits:
            peer.send(msg)
        before = bus.counters.wire_bits
        assert bus.poll_rx(100, 10**9) == len(frames_and_bits)
        assert bus.counters.wire_bits - before == pytest.approx(sum(b for _, b in frames_and_bits))
    finally:
        bus.close()
        peer.shutdown()


# ---- configuration -------------------------------------------------------------


def _device_line() -> str:
    return "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"


@pytest.mark.parametrize(
    ("bus", "expected"),
    [
        ("{data_bitrate: 5000000}",
         "bus.data_bitrate: data_bitrate is the CAN FD data-phase bitrate: expected fd: true beside "
         "it, found fd: false (data_bitrate 5000000)"),
        ("{fd: false, data_bitrate: 2000000}",
         "bus.data_bitrate: data_bitrate is the CAN FD data-phase bitrate: expected fd: true beside "
         "it, found fd: false (data_bitrate 2000000)"),
        ("{fd: true, bitrate: 1000000, data_bitrate: 500000}",
         "bus.data_bitrate: expected a data bitrate of at least the bitrate 1000000, found 500000"),
        ("{fd: true, data_bitrate: 16000000}",
         "bus.data_bitrate: expected less than or equal to 12000000, found 16000000"),
        ("{fd: true, data_bitrate: 0}", "bus.data_bitrate: expected greater than 0, found 0"),
        ("{options: {fd: true}}", "bus.options: 'fd' belongs beside 'options', not inside it"),
        ("{fd: true, options: {data_bitrate: 5000000}}",
         "bus.options: 'data_bitrate' belongs beside 'options', not inside it"),
    ],
)
def test_bus_fd_settings_are_validated(bus: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config_text(f"bus: {bus}\n" + _device_line(), file="robot.yaml")
    assert str(info.value) == f"robot.yaml:1: {expected}"


def test_bus_fd_settings() -> None:
    classic = BusSpec()
    assert (classic.fd, classic.data_bitrate, classic.bitrate_switch) == (False, None, False)
    assert BusSpec(fd=True).bitrate_switch is False
    assert BusSpec(fd=True, bitrate=1_000_000, data_bitrate=1_000_000).bitrate_switch is False
    assert BusSpec(fd=True, bitrate=1_000_000, data_bitrate=8_000_000).bitrate_switch is True


def test_the_bus_is_opened_with_fd_and_data_bitrate(registry: Registry, channel: str,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[dict[str, Any]] = []
    real_bus = can.Bus

    def recording_bus(**kwargs: Any) -> can.BusABC:
        opened.append(dict(kwargs))
        return real_bus(**kwargs)

    monkeypatch.setattr(can, "Bus", recording_bus)
    for bus, extra in (("fd: true, data_bitrate: 5000000", {"fd": True, "data_bitrate": 5_000_000}),
                       ("fd: true", {"fd": True}),
                       ("fd: false", {})):
        text = (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000, {bus}, "
                "options: {receive_own_messages: false}}\n" + _device_line())
        system = CanSystem(load_config_text(text), registry.device_types)
        system.configure()
        system.shutdown()
        assert opened.pop() == {"interface": "virtual", "channel": channel, "bitrate": 1_000_000,
                                **extra, "receive_own_messages": False}


# ---- which messages are FD -----------------------------------------------------


_FORMATS_DBC = """VERSION ""

NS_ :
	BA_DEF_
	BA_
	BA_DEF_DEF_

BS_:

BU_: Host

BO_ 256 Long: 64 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BO_ 257 Classic: 8 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BO_ 258 ShortFd: 8 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BO_ 2147484160 ExtendedFd: 16 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BO_ 259 Odd: 10 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BO_ 260 OddFd: 33 Host
 SG_ a : 0|16@1- (1,0) [0|0] "" Host

BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 258 14;
BA_ "VFrameFormat" BO_ 2147484160 15;
BA_ "VFrameFormat" BO_ 260 14;
"""


@pytest.fixture
def formats_dbc(tmp_path: Path) -> Path:
    path = tmp_path / "formats.dbc"
    path.write_text(_FORMATS_DBC, encoding="utf-8")
    return path


@pytest.mark.parametrize(("message", "is_fd", "extended"), [
    ("Long", True, False),        # longer than 8 bytes
    ("Classic", False, False),
    ("ShortFd", True, False),     # VFrameFormat StandardCAN_FD, 8 bytes
    ("ExtendedFd", True, True),   # VFrameFormat ExtendedCAN_FD, 29-bit id
])
def test_message_codec_is_fd(formats_dbc: Path, message: str, is_fd: bool, extended: bool) -> None:
    codec = compile_message(load_dbc(formats_dbc), message, source=str(formats_dbc))
    assert (codec.is_fd, codec.is_extended) == (is_fd, extended)


@pytest.mark.parametrize(("message", "length"), [("Odd", 10), ("OddFd", 33)])
def test_fd_length_must_be_a_can_fd_size(formats_dbc: Path, message: str, length: int) -> None:
    with pytest.raises(DbcError) as info:
        compile_message(load_dbc(formats_dbc), message, source=str(formats_dbc))
    assert str(info.value) == (
        f"{formats_dbc}: message {message}: expected a CAN FD payload size (0..8, 12, 16, 20, 24, "
        f"32, 48, 64 bytes), found {length}")


def test_fd_messages_encode_and_decode_past_byte_8() -> None:
    db = load_dbc(DATA / "fd_servo.dbc")
    command = compile_message(db, "FD_Command")
    values = {"position": 1.234, "velocity": -2.5, "kp": 10, "kd": 0.5, "torque": 1.5,
              "limit": 123.4, "sequence": 4_000_000_001}
    data, clamped = command.encode(values)
    assert (len(data), clamped) == (64, 0)
    assert data == FD_DBC.get_message_by_name("FD_Command").encode(values)  # bit-exact with cantools
    assert command.decode(data) == pytest.approx(values)


# ---- a device on an FD bus: write(), read(), refusal on a classic bus ------------


def fd_config(tmp_path: Path, channel: str, bus: str = FD_BUS, *, simulate: bool = False,
              rate_hz: float = 500) -> Path:
    """A config with the FD servo (node 1) and a classic AK80-9 (node 2) on one bus."""
    path = tmp_path / "fd_robot.yaml"
    path.write_text(
        f"device_types: [{FD_TYPE}]\n"
        f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000, {bus}}}\n"
        f"loop: {{rate_hz: {rate_hz}}}\n"
        "devices:\n"
        "  - {name: arm, type: fd_servo, node_id: 1, joint: j1}\n"
        "  - {name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2}\n"
        + ("simulate: true\n" if simulate else ""),
        encoding="utf-8")
    return path


@pytest.fixture
def fd_system(tmp_path: Path, channel: str, registry: Registry, clock: FakeClock
              ) -> Iterator[CanSystem]:
    system = load_system(fd_config(tmp_path, channel), registry.device_types, clock=clock).system
    system.configure()
    system.activate()
    try:
        yield system
    finally:
        system.shutdown()


def _stage(system: CanSystem) -> dict[str, float]:
    values = {"j1/position": 0.75, "j1/velocity": 1.5, "j1/kp": 20.0, "j1/kd": 1.0,
              "j1/effort": -0.25, "arm/limit": 42.0, "arm/sequence": 123_456_789.0,
              "j2/position": 0.5, "j2/kp": 5.0, "j2/kd": 0.1}
    for name, value in values.items():
        system.set_command(name, value)
    return values


def test_write_sends_fd_frames_with_bitrate_switch(fd_system: CanSystem,
                                                   listener_bus: can.BusABC) -> None:
    drain(listener_bus)  # the activation frames
    values = _stage(fd_system)
    assert fd_system.write() == "ok"
    frames = {msg.arbitration_id: msg for msg in drain(listener_bus)}
    fd = frames[COMMAND_ID]
    assert (fd.is_fd, fd.bitrate_switch, fd.dlc, len(fd.data)) == (True, True, 64, 64)
    decoded = FD_DBC.decode_message("FD_Command", bytes(fd.data))
    assert decoded["position"] == pytest.approx(values["j1/position"])
    assert decoded["limit"] == pytest.approx(values["arm/limit"])
    assert decoded["sequence"] == values["arm/sequence"]  # bytes 60-63
    classic = frames[2]  # the AK80-9's MIT command: a classic frame, even on an FD bus
    assert (classic.is_fd, classic.bitrate_switch, len(classic.data)) == (False, False, 8)


@pytest.mark.parametrize("bus", ["fd: true", "fd: true, data_bitrate: 1000000"])
def test_without_a_faster_data_bitrate_there_is_no_bitrate_switch(
        tmp_path: Path, channel: str, registry: Registry, clock: FakeClock,
        listener_bus: can.BusABC, bus: str) -> None:
    system = load_system(fd_config(tmp_path, channel, bus), registry.device_types, clock=clock).system
    system.configure()
    try:
        system.activate()
        _stage(system)
        system.write()
        fd = next(m for m in drain(listener_bus) if m.arbitration_id == COMMAND_ID)
        assert (fd.is_fd, fd.bitrate_switch, len(fd.data)) == (True, False, 64)
    finally:
        system.shutdown()


def test_read_decodes_a_32_byte_fd_reply(fd_system: CanSystem, listener_bus: can.BusABC) -> None:
    reply = {"position": -1.5, "velocity": 3.25, "torque": 0.5, "temperature": 41,
             "status_word": 0xDEADBEEF}
    data = FD_DBC.encode_message("FD_Feedback", reply)
    assert len(data) == 32
    counters = fd_system.buses["can0"].counters
    before = counters.wire_bits
    listener_bus.send(can.Message(arbitration_id=REPLY_ID, is_extended_id=False, data=data,
                                  is_fd=True, bitrate_switch=True))
    assert fd_system.read() == "ok"
    assert fd_system.get_state("j1/position") == pytest.approx(-1.5)
    assert fd_system.get_state("j1/velocity") == pytest.approx(3.25)
    assert fd_system.get_state("arm/temperature") == pytest.approx(41)
    assert fd_system.get_state("arm/status") == 0xDEADBEEF  # bytes 28-31
    assert (counters.decoded, counters.malformed) == (1, 0)
    # 30 arbitration bits + (1+4+256+4+21+7 = 293) data bits at a fifth of the bit time
    assert counters.wire_bits - before == pytest.approx(30 + 293 / 5)
    assert fd_system.device("arm").rx == 1


def test_fd_device_on_a_classic_bus_is_refused(tmp_path: Path, channel: str,
                                               registry: Registry) -> None:
    path = fd_config(tmp_path, channel, "fd: false")
    with pytest.raises(ConfigError) as info:
        load_system(path, registry.device_types)
    assert str(info.value) == (
        f"{path}:5: devices[0].type: message FD_Feedback of device type 'fd_servo' is a CAN FD "
        f"frame (32 bytes, {DATA / 'fd_servo.dbc'}); expected a bus with fd: true, found bus "
        "'can0' with fd: false")


def test_fd_device_on_the_classic_bus_of_several(tmp_path: Path, channel: str,
                                                 registry: Registry) -> None:
    path = tmp_path / "two.yaml"
    path.write_text(
        f"device_types: [{FD_TYPE}]\n"
        "buses:\n"
        f"  - {{name: fast, channel: {channel}-a, fd: true, data_bitrate: 8000000}}\n"
        f"  - {{name: slow, channel: {channel}-b}}\n"
        "devices:\n"
        "  - {name: a1, type: fd_servo, node_id: 1, bus: fast}\n"
        "  - {name: a2, type: fd_servo, node_id: 2, bus: slow}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_system(path, registry.device_types)
    assert str(info.value).startswith(f"{path}:7: devices[1].type: message FD_Feedback ")
    assert str(info.value).endswith("found bus 'slow' with fd: false")


def test_build_device_takes_a_bus_spec() -> None:
    device_type = load_device_type_file(FD_TYPE)
    spec = DeviceSpec(name="arm", type="fd_servo", node_id=3)
    with pytest.raises(ConfigError, match="found bus 'can0' with fd: false"):
        build_device(spec, device_type)  # a name only: a classic bus
    device = build_device(spec, device_type, bus=BusSpec(name="x", fd=True, data_bitrate=2_000_000))
    assert device.bus == "x"
    assert device.command_route is not None and device.feedback_route is not None
    assert (device.command_route.fd, device.command_route.bitrate_switch) == (True, True)
    assert (device.feedback_route.fd, device.feedback_route.bitrate_switch) == (True, True)
    no_switch = build_device(spec, device_type, bus=BusSpec(fd=True))
    assert no_switch.command_route is not None
    assert (no_switch.command_route.fd, no_switch.command_route.bitrate_switch) == (True, False)


def test_a_remote_query_cannot_ask_for_an_fd_message() -> None:
    base = load_device_type_file(FD_TYPE)
    query = FeedbackSpec.model_validate({"message": "FD_Feedback", "kind": "query", "remote": True,
                                         "rate_hz": 10})
    device_type = DeviceType(base.spec.model_copy(
        update={"feedback": {**base.spec.feedback, "state": query}}))
    with pytest.raises(ConfigError, match="query 'state': expected a request message, found "
                                          "remote: true for FD_Feedback, a CAN FD frame"):
        build_device(DeviceSpec(name="arm", type="fd_servo", node_id=1), device_type,
                     bus=BusSpec(fd=True))


# ---- the simulator speaks FD too -------------------------------------------------


def test_simulated_fd_servo_answers_with_fd_frames(tmp_path: Path, channel: str, registry: Registry,
                                                   clock: FakeClock, listener_bus: can.BusABC) -> None:
    system = load_system(fd_config(tmp_path, channel, simulate=True), registry.device_types,
                         clock=clock).system
    sim = simulate_system(system)
    try:
        system.configure()
        system.activate()
        sim.pump()
        _stage(system)
        for _ in range(3):
            assert system.write() == "ok"
            sim.pump()
            clock.advance(0.002)
            assert system.read() == "ok"
        replies = [m for m in drain(listener_bus) if m.arbitration_id == REPLY_ID]
        assert len(replies) == 3
        assert all((m.is_fd, m.bitrate_switch, len(m.data)) == (True, True, 32) for m in replies)
        arm = system.device("arm")
        assert arm.rx == 3 and arm.health_state.value == "ok"
        assert system.get_state("arm/temperature") == pytest.approx(25)
    finally:
        system.shutdown()
        sim.close()


# ---- budget and canplug check ----------------------------------------------------


def test_budget_of_an_fd_bus(tmp_path: Path, channel: str, registry: Registry) -> None:
    loaded = load_system(fd_config(tmp_path, channel), registry.device_types)
    (budget,) = loaded.budgets
    assert (budget.fd, budget.bitrate, budget.data_bitrate) == (True, 1_000_000, 5_000_000)
    flows = {(f.device, f.direction): f for f in budget.flows}
    command, reply = flows[("arm", "tx")], flows[("arm", "rx")]
    assert (command.data_bytes, command.fd, command.bits_nominal, command.bits_worst) == (
        64, True, 139.8, 169.6)
    # 32 bytes: 30 | 293 nominal; worst 34 | 293 + floor((17+5+256-1)/4) - 4 = 358
    assert (reply.data_bytes, reply.fd, reply.bits_nominal, reply.bits_worst) == (
        32, True, 30 + 293 / 5, 34 + 358 / 5)
    ak = flows[("m2", "tx")]
    assert (ak.fd, ak.bits_nominal, ak.bits_worst) == (False, 111, 135)  # classic, as before
    # 500 Hz x (139.8 + 88.6 + 111 + 111) nominal bit times, against 1 Mbit/s
    assert budget.bits_per_s_nominal == pytest.approx(500 * 450.4)
    assert budget.load_percent_nominal == pytest.approx(22.52)
    assert budget.load_percent_worst == pytest.approx(100 * 500 * (169.6 + 105.6 + 135 + 135) / 1e6)
    assert budget.cycle_wire_time_us == pytest.approx(169.6 + 105.6 + 135 + 135)
    assert budget.rate_text == "1,000 kbit/s, CAN FD data 5,000 kbit/s"
    summary = budget.as_dict()
    assert (summary["fd"], summary["data_bitrate"]) == (True, 5_000_000)


def test_fd_budget_over_100_percent_is_refused(tmp_path: Path, channel: str,
                                               registry: Registry) -> None:
    # without a bitrate switch a 64-byte frame is 579 bits: at 1 kHz, 579 + 323 bits per
    # servo cycle plus the AK's 222 are 112 % of 1 Mbit/s
    path = fd_config(tmp_path, channel, "fd: true", rate_hz=1000)
    with pytest.raises(ConfigError) as info:
        load_system(path, registry.device_types)
    message = str(info.value)
    assert "of 1,000 kbit/s, CAN FD: cannot fit" in message
    assert "(112 %)" in message


def test_flow_defaults_are_classic() -> None:
    flow = Flow("d", "tx", "M", 8, False, 100.0)
    assert (flow.fd, flow.bits_nominal, flow.bits_worst) == (False, 111, 135)


def _canplug(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=60, check=False)


def test_canplug_check_prints_the_fd_budget(tmp_path: Path, channel: str) -> None:
    path = fd_config(tmp_path, f"{channel}-{tmp_path.name}")
    result = _canplug("check", str(path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "error:" not in result.stderr
    assert f"{path}: valid: 2 device(s)" in result.stdout
    assert "bus budget can0 at 500 Hz:" in result.stdout
    assert "139.8-169.6" in result.stdout  # the FD command's nominal bit times
    assert "111-135" in result.stdout  # the classic AK frames
    result = _canplug("check", str(path), "--json", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    (budget,) = json.loads(result.stdout)["budget"]
    assert (budget["fd"], budget["data_bitrate"]) == (True, 5_000_000)
    assert budget["load_percent_nominal"] == pytest.approx(22.52)


def test_canplug_check_refuses_fd_on_a_classic_bus(tmp_path: Path, channel: str) -> None:
    path = fd_config(tmp_path, channel, "fd: false")
    result = _canplug("check", str(path), cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        f"error: {path}:5: devices[0].type: message FD_Feedback of device type 'fd_servo' is a CAN FD "
        f"frame (32 bytes, {DATA / 'fd_servo.dbc'}); expected a bus with fd: true, found bus "
        "'can0' with fd: false"]


def test_canplug_run_simulated_fd_bus(tmp_path: Path, channel: str) -> None:
    path = fd_config(tmp_path, f"{channel}-{tmp_path.name}", simulate=True)
    result = _canplug("run", str(path), "--duration", "0.5", "--json", "--status-interval", "0.05",
                      cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    final = json.loads(result.stdout.splitlines()[-1])
    assert_healthy_run(result.stdout, "arm")
    assert final["devices"]["arm"]["rx"] > 50
    bus = final["buses"]["can0"]
    assert bus["load_percent_budget"] == pytest.approx(22.52)
    assert bus["wire_bits"] > 0
