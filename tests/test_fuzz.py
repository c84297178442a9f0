"""Fuzzing CanSystem.read(): hostile and valid frames from a second virtual bus.

Every frame the host receives lands in exactly one bus counter. These tests
send random traffic (random 11- and 29-bit ids, the MIT reply id 0 and the
command ids 1..4 with every length, remote, error and CAN FD frames, empty
frames, bursts of hundreds, repeated and reordered timestamps), drain it with
``read()`` and compare every counter with an independent classification of
what was sent (:class:`Model`), down to each device's cache.

The classification, for a configured system of four AK80-9 at node ids 1..4:

- error frame -> ``error_frames``; else remote frame -> ``remote``;
- any id but standard 0 (the command ids 1..4 included: the host observes
  only its reply id) -> ``unknown_id``;
- standard id 0, 0 bytes -> ``malformed`` (no driver id);
- driver id (byte 0) not in 1..4 -> ``unknown_id``, whatever the length;
- known driver id, length not 6..8 (short, or CAN FD longer than 8) ->
  ``malformed``, whatever its timestamp;
- else ``decoded``: a fresh reply updates the device; one whose timestamp is
  older than the device's newest (out of order), or the same frame again
  (same timestamp, same bytes: duplicate) is counted but changes nothing.
  A zero timestamp means "no timestamp" and is never judged.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canplug import CanSystem, FakeClock, Registry, ReturnType, load_config_text
from canplug.frame_timing import fd_frame_bits, frame_bits

from conftest import arm_yaml, drain

NODES = (1, 2, 3, 4)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
COUNTERS = ("decoded", "unknown_id", "malformed", "error_frames", "remote", "dispatch_errors",
            "coalesced")
MAX_FRAMES_PER_READ = 64  # small, so one burst takes many read() calls
START_STAMP = 1000.0
STEP = 1e-4

_channels = itertools.count()


# ---- the reference classification ------------------------------------------

@dataclass
class DeviceModel:
    """What one AK80-9 device should hold after the frames routed to it."""

    last: tuple[float, bytes] | None = None  # (timestamp, data) of the newest accepted reply
    rx: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    fault_code: int = 0  # the confirmed code: carried by two consecutive replies
    faults: int = 0
    fault_changes: int = 0
    last_code: int | None = None
    code_run: int = 0
    timestamp_steps: int = 0
    position: float = math.nan
    velocity: float = math.nan
    effort: float = math.nan
    temperature: float = math.nan
    error_code: float = math.nan

    def accept(self, stamp: float, data: bytes) -> None:
        # AK80-9 MIT reply: position 16 bits in +-12.5, velocity 12 bits in +-50,
        # torque 12 bits in +-18, temperature byte 6 (-40), error code byte 7.
        self.position = ((data[1] << 8) | data[2]) * (25.0 / 65535) - 12.5
        self.velocity = ((data[3] << 4) | (data[4] >> 4)) * (100.0 / 4095) - 50.0
        self.effort = (((data[4] & 0x0F) << 8) | data[5]) * (36.0 / 4095) - 18.0
        if len(data) >= 7:
            self.temperature = data[6] - 40.0
        if len(data) >= 8:
            code = data[7]
            if code != self.last_code:
                self.fault_changes += self.last_code is not None
                self.last_code, self.code_run = code, 0
            self.code_run += 1
            if self.code_run >= 2 and code != self.fault_code:
                self.faults += code != 0
                self.fault_code = code
            self.error_code = float(code)
        self.last = (stamp, data)
        self.rx += 1


@dataclass
class Model:
    """Independent classification of every frame the host receives."""

    devices: dict[int, DeviceModel] = field(default_factory=lambda: {n: DeviceModel() for n in NODES})
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTERS, 0))
    wire_bits: int = 0
    stale_malformed: int = 0
    """Malformed replies older than their device's newest reply (for messages)."""

    def classify(self, msg: can.Message) -> str:
        # remote and error frames carry no data field, whatever their DLC
        if msg.is_remote_frame or msg.is_error_frame:
            self.wire_bits += frame_bits(0, extended=msg.is_extended_id)
        elif msg.is_fd:  # the bus is classic CAN: no data bitrate, both phases at the bitrate
            self.wire_bits += sum(fd_frame_bits(msg.dlc, extended=msg.is_extended_id))
        else:
            self.wire_bits += frame_bits(min(msg.dlc, 8), extended=msg.is_extended_id)
        kind = self._kind(msg)
        self.counts[kind] += 1
        return kind

    def _kind(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return "error_frames"
        if msg.is_remote_frame:
            return "remote"
        if msg.is_extended_id or msg.arbitration_id != 0:
            return "unknown_id"
        data = bytes(msg.data)
        if not data:
            return "malformed"
        device = self.devices.get(data[0])
        if device is None:
            return "unknown_id"
        stamp = msg.timestamp if msg.timestamp > 0 else 0.0  # a stamp before 1970 is no stamp
        if not 6 <= len(data) <= 8:
            if stamp and device.last is not None and stamp < device.last[0]:
                self.stale_malformed += 1
            return "malformed"
        if stamp and device.last is not None:
            if stamp < device.last[0] - 1.0:
                device.timestamp_steps += 1  # the stamping clock stepped: taken
            elif stamp < device.last[0]:
                device.out_of_order += 1
                return "decoded"
            if stamp == device.last[0] and data == device.last[1]:
                device.duplicates += 1
                return "decoded"
        device.accept(stamp, data)
        return "decoded"


# ---- frames ------------------------------------------------------------------

@dataclass(frozen=True)
class FrameSpec:
    """One frame to send; ``stamp`` says how its timestamp relates to the last one."""

    arbitration_id: int
    extended: bool = False
    data: bytes = b""
    fd: bool = False
    remote: bool = False
    error: bool = False
    dlc: int | None = None
    stamp: str = "next"  # next | same | back | jump | zero
    repeat: bool = False  # send the previous frame again, timestamp and all


def _data(lengths: st.SearchStrategy[int], first: st.SearchStrategy[int] | None = None
          ) -> st.SearchStrategy[bytes]:
    def build(n: int) -> st.SearchStrategy[bytes]:
        if n == 0 or first is None:
            return st.binary(min_size=n, max_size=n)
        return st.builds(lambda b, rest: bytes([b]) + rest, first, st.binary(min_size=n - 1, max_size=n - 1))
    return lengths.flatmap(build)


_node = st.one_of(st.sampled_from(NODES), st.integers(0, 255))
_std_id = st.integers(0, 0x7FF)
_ext_id = st.one_of(st.integers(0, 8), st.integers(0, 0x1FFF_FFFF))

_replies = st.builds(  # the MIT reply id: every length, mostly known driver ids
    FrameSpec, arbitration_id=st.just(0), data=_data(st.integers(0, 8), _node))
_valid_replies = st.builds(
    FrameSpec, arbitration_id=st.just(0), data=_data(st.integers(6, 8), st.sampled_from(NODES)))
_fd_frames = st.builds(
    FrameSpec, arbitration_id=st.one_of(st.just(0), _std_id), data=_data(st.sampled_from(FD_LENGTHS), _node),
    fd=st.just(True))
_command_ids = st.builds(  # the host's own command ids, sent by someone else
    FrameSpec, arbitration_id=st.sampled_from(NODES), data=_data(st.integers(0, 8), _node))
_standard = st.builds(FrameSpec, arbitration_id=_std_id, data=_data(st.integers(0, 8)))
_extended = st.builds(FrameSpec, arbitration_id=_ext_id, extended=st.just(True),
                      data=_data(st.integers(0, 8), _node), fd=st.booleans())
_remote = st.builds(FrameSpec, arbitration_id=st.one_of(st.just(0), _std_id), remote=st.just(True),
                    dlc=st.integers(0, 15), extended=st.booleans())
_error = st.builds(FrameSpec, arbitration_id=st.one_of(st.just(0), st.integers(0, 0x1FFF_FFFF)),
                   error=st.just(True), data=_data(st.integers(0, 8)), extended=st.booleans(),
                   remote=st.booleans())
_repeat = st.just(FrameSpec(arbitration_id=0, repeat=True))

ANY_FRAME = st.one_of(_replies, _valid_replies, _fd_frames, _command_ids, _standard, _extended,
                      _remote, _error, _repeat)


def _with_stamp(frames: st.SearchStrategy[FrameSpec], modes: list[str]) -> st.SearchStrategy[FrameSpec]:
    weights = st.sampled_from(["next"] * 6 + modes)
    return st.builds(lambda f, s: replace(f, stamp=s), frames, weights)


def random_frame(rng: random.Random, modes: list[str]) -> FrameSpec:
    """One frame drawn without hypothesis (bulk bursts of hundreds)."""
    roll = rng.random()
    stamp = rng.choice(["next"] * 6 + modes)
    if roll < 0.40:
        node = rng.choice(NODES) if rng.random() < 0.85 else rng.randrange(256)
        n = rng.choice((6, 7, 8)) if rng.random() < 0.7 else rng.randrange(0, 9)
        data = bytes([node]) + rng.randbytes(n - 1) if n else b""
        return FrameSpec(0, data=data, stamp=stamp)
    if roll < 0.48:
        n = rng.choice(FD_LENGTHS)
        data = bytes([rng.choice(NODES)]) + rng.randbytes(n - 1) if n else b""
        return FrameSpec(rng.choice((0, rng.randrange(0x800))), data=data, fd=True, stamp=stamp)
    if roll < 0.58:
        return FrameSpec(rng.choice(NODES), data=rng.randbytes(rng.randrange(9)), stamp=stamp)
    if roll < 0.70:
        return FrameSpec(rng.randrange(0x800), data=rng.randbytes(rng.randrange(9)), stamp=stamp)
    if roll < 0.80:
        return FrameSpec(rng.choice((0, 1, rng.randrange(0x2000_0000))), extended=True,
                         data=rng.randbytes(rng.randrange(9)), stamp=stamp)
    if roll < 0.87:
        return FrameSpec(rng.choice((0, rng.randrange(0x800))), remote=True, dlc=rng.randrange(16),
                         stamp=stamp)
    if roll < 0.94:
        return FrameSpec(rng.randrange(0x2000_0000), error=True, data=rng.randbytes(rng.randrange(9)),
                         extended=rng.random() < 0.5, stamp=stamp)
    return FrameSpec(0, repeat=True)


def to_message(spec: FrameSpec, stamp: float) -> can.Message:
    """The python-can message of ``spec`` with timestamp ``stamp``."""
    data_frame = not spec.remote or spec.error
    return can.Message(
        timestamp=stamp, arbitration_id=spec.arbitration_id, is_extended_id=spec.extended,
        data=spec.data if data_frame else None, is_fd=spec.fd, is_remote_frame=spec.remote,
        is_error_frame=spec.error, dlc=None if data_frame else spec.dlc, check=False,
    )


class Stamper:
    """Turns FrameSpecs into messages with explicit timestamps."""

    def __init__(self) -> None:
        self.now = START_STAMP
        self.previous: can.Message | None = None

    def message(self, spec: FrameSpec, rng: random.Random) -> can.Message:
        if spec.repeat and self.previous is not None:
            return self.previous
        if spec.stamp == "next":
            self.now += STEP
            stamp = self.now
        elif spec.stamp == "same":
            stamp = self.now
        elif spec.stamp == "back":
            stamp = self.now - STEP * rng.randint(1, 50)
        elif spec.stamp == "jump":  # a clock step, or a frame stamped an hour off
            stamp = self.now + rng.choice((-3600.0, -2.0, 2.0, 3600.0))
            if rng.random() < 0.5:
                self.now = stamp  # the clock stepped and stays there
        else:
            stamp = 0.0
        msg = to_message(spec, stamp)
        self.previous = msg
        return msg


# ---- the system under test -------------------------------------------------

@contextmanager
def armed_system(registry: Registry, *, max_frames: int = MAX_FRAMES_PER_READ
                 ) -> Iterator[tuple[CanSystem, can.BusABC]]:
    """Four AK80-9 at node ids 1..4, configured and active, no simulator, and a
    sender on the same virtual channel that keeps the timestamps it is given."""
    channel = f"canplug-fuzz-{next(_channels)}"
    # frame by frame (no coalescing): the model classifies every frame
    extra = f"rx: {{max_frames_per_read: {max_frames}, time_budget_us: 1000000, coalesce: false}}\n"
    system = CanSystem(load_config_text(arm_yaml(channel, extra=extra)), registry.device_types,
                       clock=FakeClock(), watchdog_thread=False)
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                     preserve_timestamps=True)
    try:
        system.configure()
        system.activate()
        drain(sender)  # the activation frames
        yield system, sender
    finally:
        system.shutdown()
        sender.shutdown()


def read_until_drained(system: CanSystem, sent: int) -> None:
    """Call read() until one adds no frame; every call must return OK."""
    counters = system.buses["can0"].counters
    for _ in range(sent // MAX_FRAMES_PER_READ + 3):
        before = counters.rx
        assert system.read() is ReturnType.OK
        if counters.rx == before:
            return
    pytest.fail(f"read() still draining after {sent // MAX_FRAMES_PER_READ + 3} calls for {sent} frames")


def check_against_model(system: CanSystem, model: Model, sent: int, rx_before: int, bits_before: int) -> None:
    counters = system.buses["can0"].counters
    got = {name: getattr(counters, name) for name in COUNTERS}
    assert counters.rx - rx_before == sent, "frames sent vs frames received"
    assert sum(got.values()) == counters.rx, f"counters {got} do not sum to rx={counters.rx}"
    assert got == model.counts, (
        f"counters {got}, expected {model.counts}; of the expected malformed, "
        f"{model.stale_malformed} are replies of a wrong length older than their device's newest")
    assert counters.wire_bits - bits_before == model.wire_bits
    assert counters.rx_errors == 0
    for node, expected in model.devices.items():
        device = system.device(f"m{node}")
        assert (device.rx, device.duplicates, device.out_of_order) == (
            expected.rx, expected.duplicates, expected.out_of_order), f"device m{node}"
        assert (device.fault_code, device.faults, device.fault_changes, device.timestamp_steps) == (
            expected.fault_code, expected.faults, expected.fault_changes, expected.timestamp_steps), \
            f"device m{node}"
        for local, iface in (("position", f"j{node}/position"), ("velocity", f"j{node}/velocity"),
                             ("effort", f"j{node}/effort"), ("temperature", f"m{node}/temperature"),
                             ("error_code", f"m{node}/error_code")):
            want = getattr(expected, local)
            value = system.get_state(iface)
            if math.isnan(want):
                assert math.isnan(value), f"{iface}: expected NaN (no reply yet), got {value}"
            else:
                assert value == pytest.approx(want, rel=1e-12, abs=1e-12), iface


def run_fuzz(registry: Registry, bursts: list[list[FrameSpec]], seed: int,
             reads_between: list[int]) -> None:
    rng = random.Random(seed)
    model = Model()
    stamper = Stamper()
    with armed_system(registry) as (system, sender):
        counters = system.buses["can0"].counters
        rx_before, bits_before = counters.rx, counters.wire_bits
        sent = 0
        for burst, reads in zip(bursts, itertools.cycle(reads_between or [0])):
            for spec in burst:
                msg = stamper.message(spec, rng)
                sender.send(msg)
                model.classify(msg)
                sent += 1
            for _ in range(reads):  # a partial drain between bursts
                assert system.read() is ReturnType.OK
        read_until_drained(system, sent)
        check_against_model(system, model, sent, rx_before, bits_before)


def _bursts(modes: list[str]) -> st.SearchStrategy[list[list[FrameSpec]]]:
    frames = _with_stamp(ANY_FRAME, modes)
    drawn = st.lists(st.lists(frames, max_size=40), min_size=1, max_size=6)

    def add_bulk(bursts: list[list[FrameSpec]], bulk_seed: int, bulk: int) -> list[list[FrameSpec]]:
        rng = random.Random(bulk_seed)
        return [*bursts, [random_frame(rng, modes) for _ in range(bulk)]]

    return st.builds(add_bulk, drawn, st.integers(0, 2**32 - 1),
                     st.one_of(st.just(0), st.integers(100, 600)))


FUZZ = settings(deadline=None, max_examples=100, suppress_health_check=[HealthCheck.too_slow])


# ---- the properties -----------------------------------------------------------

@FUZZ
@given(bursts=_bursts(["same", "zero"]), seed=st.integers(0, 2**32 - 1),
       reads_between=st.lists(st.integers(0, 2), max_size=4))
def test_read_counts_every_frame_once(registry: Registry, bursts: list[list[FrameSpec]], seed: int,
                                      reads_between: list[int]) -> None:
    """Non-decreasing timestamps (repeats and zeros included): read() never
    raises, returns OK, and every frame lands in the counter the model says."""
    run_fuzz(registry, bursts, seed, reads_between)


@FUZZ
@given(bursts=_bursts(["same", "zero", "back", "back"]), seed=st.integers(0, 2**32 - 1),
       reads_between=st.lists(st.integers(0, 2), max_size=4))
def test_read_counts_every_frame_once_with_reordered_timestamps(
        registry: Registry, bursts: list[list[FrameSpec]], seed: int, reads_between: list[int]) -> None:
    """As above, with timestamps that go back: an out-of-order frame is still
    judged for its length first (malformed stays malformed)."""
    run_fuzz(registry, bursts, seed, reads_between)


@FUZZ
@given(bursts=_bursts(["same", "zero", "back", "jump"]), seed=st.integers(0, 2**32 - 1),
       reads_between=st.lists(st.integers(0, 2), max_size=4))
def test_read_survives_timestamps_far_from_the_clock(
        registry: Registry, bursts: list[list[FrameSpec]], seed: int, reads_between: list[int]) -> None:
    """Frames stamped an hour off, and clock steps of seconds either way: a
    step is taken and counted (timestamp_steps), never makes every later frame
    "out of order" (one reply stamped in the future used to make its device
    lost until the wall clock passed the stamp)."""
    run_fuzz(registry, bursts, seed, reads_between)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bursts_with_bus_timestamps(channel: str, registry: Registry, clock: FakeClock,
                                    listener_bus: can.BusABC, seed: int) -> None:
    """Bursts of hundreds from the ``listener_bus`` fixture, timestamped by
    the virtual bus itself (wall clock, ties possible): bus counters as the model
    says (device-level duplicates are not predictable here, counters are)."""
    extra = f"rx: {{max_frames_per_read: {MAX_FRAMES_PER_READ}, time_budget_us: 1000000, coalesce: false}}\n"
    system = CanSystem(load_config_text(arm_yaml(channel, extra=extra)), registry.device_types,
                       clock=clock, watchdog_thread=False)
    rng = random.Random(seed)
    model = Model()
    try:
        system.configure()
        system.activate()
        drain(listener_bus)
        counters = system.buses["can0"].counters
        rx_before = counters.rx
        sent = 0
        for _ in range(5):
            burst = [random_frame(rng, ["same", "zero"]) for _ in range(rng.randint(200, 600))]
            previous: can.Message | None = None
            for spec in burst:
                # timestamp 0 here: the virtual bus stamps its copy with the wall clock
                msg = previous if spec.repeat and previous is not None else to_message(spec, 0.0)
                previous = msg
                listener_bus.send(msg)
                # classified unstamped: the real stamps never go back, so repeats
                # and ties change device counters only, never the bus counters
                model.classify(msg)
                sent += 1
            assert system.read() is ReturnType.OK
        read_until_drained(system, sent)
        got = {name: getattr(counters, name) for name in COUNTERS}
        assert counters.rx - rx_before == sent
        assert sum(got.values()) == counters.rx
        assert got == model.counts
        assert sum(system.device(f"m{n}").rx for n in NODES) <= model.counts["decoded"]
    finally:
        system.shutdown()


# ---- pinned examples of the classification ----------------------------------

REPLY = bytes.fromhex("01 80 00 80 08 00 41 00")  # driver 1, all signals mid-range, 25 degC


@pytest.mark.parametrize(("spec", "counter"), [
    (FrameSpec(0, data=REPLY), "decoded"),
    (FrameSpec(0, data=REPLY[:6]), "decoded"),  # short firmware reply: no temperature, no error code
    (FrameSpec(0, data=REPLY[:7]), "decoded"),
    (FrameSpec(0, data=REPLY[:5]), "malformed"),
    (FrameSpec(0, data=REPLY[:1]), "malformed"),
    (FrameSpec(0, data=b""), "malformed"),
    (FrameSpec(0, data=bytes([99]) + REPLY[1:]), "unknown_id"),
    (FrameSpec(0, data=bytes([0]) + REPLY[1:]), "unknown_id"),
    (FrameSpec(0, data=REPLY, fd=True), "decoded"),
    (FrameSpec(0, data=REPLY + bytes(4), fd=True), "malformed"),  # CAN FD 12 bytes, driver 1
    (FrameSpec(0, data=bytes([99]) + bytes(11), fd=True), "unknown_id"),  # CAN FD 12 bytes, driver 99
    (FrameSpec(0, data=REPLY, extended=True), "unknown_id"),
    (FrameSpec(1, data=REPLY), "unknown_id"),  # a command id: the host does not observe it
    (FrameSpec(0, remote=True, dlc=8), "remote"),
    (FrameSpec(0, data=REPLY, error=True), "error_frames"),
    (FrameSpec(0, data=REPLY, error=True, remote=True), "error_frames"),
])
def test_single_frame_classification(registry: Registry, spec: FrameSpec, counter: str) -> None:
    rng = random.Random(0)
    with armed_system(registry) as (system, sender):
        msg = Stamper().message(spec, rng)
        sender.send(msg)
        assert Model().classify(msg) == counter  # the model agrees with the table
        before = system.buses["can0"].counters.as_dict()
        assert system.read() is ReturnType.OK
        after = system.buses["can0"].counters.as_dict()
        changed = {k for k in (*COUNTERS, "rx") if after[k] != before[k]}
        assert changed == {counter, "rx"}
        assert after[counter] == before[counter] + 1


def test_duplicate_and_out_of_order_replies_count_as_decoded(registry: Registry) -> None:
    with armed_system(registry) as (system, sender):
        newer = bytes.fromhex("01 FF FF 80 08 00 41 00")
        for stamp, data in ((2.0, newer), (2.0, newer), (1.0, REPLY)):
            sender.send(can.Message(timestamp=stamp, arbitration_id=0, is_extended_id=False, data=data))
        assert system.read() is ReturnType.OK
        counters = system.buses["can0"].counters
        device = system.device("m1")
        assert (counters.rx, counters.decoded) == (3, 3)
        assert (device.rx, device.duplicates, device.out_of_order) == (1, 1, 1)
        assert system.get_state("j1/position") == pytest.approx(12.5)  # the older frame did not win


@pytest.mark.parametrize("data", [REPLY[:2], REPLY + bytes(4)], ids=["2 bytes", "CAN FD 12 bytes"])
def test_out_of_order_malformed_reply_is_malformed(registry: Registry, data: bytes) -> None:
    """A reply that cannot be decoded is malformed whatever its timestamp; the
    out-of-order check is for frames that could be decoded."""
    with armed_system(registry) as (system, sender):
        sender.send(can.Message(timestamp=2.0, arbitration_id=0, is_extended_id=False, data=REPLY))
        sender.send(can.Message(timestamp=1.0, arbitration_id=0, is_extended_id=False, data=data,
                                is_fd=len(data) > 8))
        assert system.read() is ReturnType.OK
        counters = system.buses["can0"].counters
        device = system.device("m1")
        assert (counters.rx, counters.decoded, counters.malformed) == (2, 1, 1)
        assert device.out_of_order == 0
