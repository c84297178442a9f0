"""The gaps a mutation run found in the run-time core (issue "every value
right", item 10): two planted bugs that no test caught. Each test here
fails with its bug planted (``scripts/mutation_score.py`` plants both, among
the others, and checks it)."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest

from canplug import CanSystem, FakeClock, Registry, compile_message, load_config_text, load_dbc
from canplug.config import load_device_type_file
from canplug.signal_codec import SignalCodec

_TWO_MATCH_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Dev

BO_ 80 Answer: 4 Dev
 SG_ page : 0|8@1+ (1,0) [0|255] "" Host
 SG_ index : 8|8@1+ (1,0) [0|255] "" Host
 SG_ value : 16|16@1- (0.5,0) [-16384|16383.5] "" Host
"""

_TWO_MATCH_TYPE = """name: two_match
dbc: answer.dbc
addressing: {scheme: fixed}
feedback:
  first: {message: Answer, kind: broadcast, period_ms: 10, match: {page: 1, index: 2}}
  second: {message: Answer, kind: broadcast, period_ms: 10, match: {page: 1, index: 3}}
state_interfaces:
  first: {signal: value, scope: device, stream: first}
  second: {signal: value, scope: device, stream: second}
"""


def test_a_stream_matched_by_two_signals_takes_only_frames_equal_in_both(
        tmp_path: Path, channel: str) -> None:
    """A frame that equals a stream's ``match`` in one signal but not the
    other is not that stream's (the mutant: every signal must differ to skip
    a stream, ``any`` made ``all``)."""
    (tmp_path / "answer.dbc").write_text(_TWO_MATCH_DBC)
    (tmp_path / "two_match.yaml").write_text(_TWO_MATCH_TYPE)
    device_type = load_device_type_file(tmp_path / "two_match.yaml")
    system = CanSystem(load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                                        "devices: [{name: d, type: two_match, node_id: 0}]\n"
                                        "rx: {coalesce: false}\n"),
                       {"two_match": device_type}, clock=FakeClock(), watchdog_thread=False)
    answer = cantools.database.load_string(_TWO_MATCH_DBC).get_message_by_name("Answer")
    system.configure()
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            for page, index, value in ((1, 2, 10.5), (1, 3, -4.0), (1, 4, 99.0), (2, 2, 77.0)):
                peer.send(can.Message(arbitration_id=0x50, is_extended_id=False,
                                      data=answer.encode({"page": page, "index": index,
                                                          "value": value})))
            system.read()
        device = system.device("d")
        assert (system.get_state("d/first"), system.get_state("d/second")) == (10.5, -4.0)
        assert (device.stream_named("first").rx, device.stream_named("second").rx) == (1, 1)
        assert device.unmatched == 2  # (1, 4) and (2, 2): equal to a match in one signal only
    finally:
        system.shutdown()


def _signal(minimum: float, maximum: float, length: int = 8, scale: float = 1.0) -> SignalCodec:
    return SignalCodec("s", False, 0, length, False, scale, 0.0, minimum, maximum, 0)


@pytest.mark.parametrize(("signal", "value", "raw"), [
    (_signal(10, 100), 3.0, 10),         # below the DBC minimum, inside the bit field
    (_signal(10, 100), -1e9, 10),
    (_signal(0, 100), 150.0, 100),       # above the DBC maximum, inside the bit field
    (_signal(0, 100), 1e9, 100),
    (_signal(0, 1000), 500.0, 255),      # inside a sloppy DBC range, beyond the 8-bit field
    (_signal(-5, 5, length=4, scale=0.5), 7.0, 10),
])
def test_the_generic_path_clamps_beyond_the_limits(signal: SignalCodec, value: float, raw: int) -> None:
    """:meth:`SignalCodec.to_raw`, what actions, the generic encoder and the
    DBC export use, clamps a value beyond the signal's limits (and beyond
    what its bit field holds) and says so (the mutants: a clamp dropped)."""
    assert signal.to_raw(value) == (raw, True)
    top = min(signal.maximum, signal.raw_high * signal.scale + signal.offset)
    limit = top if value >= signal.minimum else signal.minimum
    assert signal.to_raw(limit) == (raw, False)  # the limit itself: no clamp


_WIDE_MUX_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Dev

BO_ 96 Wide: 8 Host
 SG_ sel M : 0|16@1+ (1,0) [0|65535] "" Dev
 SG_ level m1 : 16|8@1+ (1,0) [0|100] "" Dev
"""


def test_a_message_coded_signal_by_signal_clamps_above_the_maximum(tmp_path: Path) -> None:
    """A multiplexed message whose value table selects more frames than are
    generated is coded signal by signal: a value above the maximum is
    clamped there too, as cantools' range would refuse it."""
    table = " ".join(f'{v} "v{v}"' for v in range(300))
    path = tmp_path / "wide.dbc"
    path.write_text(_WIDE_MUX_DBC + f"\nVAL_ 96 sel {table} ;\n", encoding="utf-8")
    codec = compile_message(load_dbc(path), "Wide")
    assert codec.fallback_reason is not None  # the signal-by-signal path
    data, clamped = codec.encode({"sel": 1.0, "level": 250.0})
    assert clamped == 1 and data[2] == 100


def test_a_coalescing_key_of_two_signals_tells_frames_apart_by_either(tmp_path: Path) -> None:
    """What a coalescing drain keeps one frame of: frames equal in one of two
    key signals but not the other are of two kinds (the mutant: the second
    signal ignored, and a query answer coalesced into a reply)."""
    path = tmp_path / "answer.dbc"
    path.write_text(_TWO_MATCH_DBC, encoding="utf-8")
    codec = compile_message(load_dbc(path), "Answer")
    answer = cantools.database.load_string(_TWO_MATCH_DBC).get_message_by_name("Answer")
    key = codec.raw_keys(["page", "index"])

    def frame(page: int, index: int, value: float) -> bytes:
        return bytes(answer.encode({"page": page, "index": index, "value": value}))

    assert key(frame(1, 2, 0.5)) == key(frame(1, 2, -7.0))  # one kind: the value is no key
    assert key(frame(1, 2, 0.5)) != key(frame(1, 3, 0.5))
    assert key(frame(1, 2, 0.5)) != key(frame(2, 2, 0.5))
    three = codec.raw_keys(["page", "index", "value"])
    assert three(frame(1, 2, 0.5)) != three(frame(1, 2, 1.0))


# ---- survivors of the first scripts/mutation_score.py run ----------------------------

def test_ok_codes_are_no_fault() -> None:
    """A code fault's ``ok_codes`` (a state field: 0 disabled, 1 enabled)
    are no fault: no event, no name; another code is, and clears back to an
    ok code (the mutant: ok_codes ignored, 1 taken for a fault)."""
    from canplug.fault_monitor import FaultMonitor

    monitor = FaultMonitor("state", signal="state", kind="code", names={8: "over-voltage"},
                           confirm=1, streams=None, ok_codes=frozenset({0, 1}))
    assert monitor.observe(1) is False and (monitor.value, monitor.active, monitor.events) == (1, [], 0)
    assert monitor.observe(8) is True and monitor.active == ["over-voltage"]
    assert monitor.observe(1) is False and (monitor.active, monitor.events) == ([], 1)


def test_ok_codes_are_only_for_code_faults() -> None:
    from canplug import FaultSpec

    with pytest.raises(ValueError, match="'ok_codes' is only for kind: code"):
        FaultSpec(signal="flags", kind="bitmask", ok_codes=(0, 1))


_SHARED_MUX_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Dev

BO_ 256 Reply: 4 Dev
 SG_ node : 0|8@1+ (1,0) [0|255] "" Host
 SG_ kind M : 8|8@1+ (1,0) [0|255] "" Host
 SG_ a m1 : 16|16@1- (1,0) [-32768|32767] "" Host
 SG_ b m2 : 16|16@1- (1,0) [-32768|32767] "" Host

BO_ 512 Cmd: 2 Host
 SG_ x : 0|16@1- (1,0) [-32768|32767] "" Dev
"""

_SHARED_MUX_TYPE = """name: shared_mux
dbc: shared.dbc
message_addressing:
  Cmd: {scheme: offset}
  Reply: {scheme: payload, signal: node}
feedback:
  reply: {message: Reply, kind: reply, match: {kind: 1}}
  status: {message: Reply, kind: broadcast, period_ms: 10, match: {kind: 2}}
commands:
  set: {message: Cmd, reply: reply}
state_interfaces:
  a: {signal: a, scope: device, stream: reply}
  b: {signal: b, scope: device, stream: status}
command_interfaces:
  x: {signal: x, scope: device}
"""


def test_coalescing_on_a_shared_id_keeps_one_frame_per_node_and_kind(
        tmp_path: Path, channel: str) -> None:
    """On a wire id shared by devices (payload addressing) whose frames are
    of several kinds (a multiplexer saying which stream), a drain keeps the
    newest of each node *and* kind (the mutant: by node alone, so a status
    behind a reply of the same node was dropped)."""
    (tmp_path / "shared.dbc").write_text(_SHARED_MUX_DBC)
    (tmp_path / "shared_mux.yaml").write_text(_SHARED_MUX_TYPE)
    device_type = load_device_type_file(tmp_path / "shared_mux.yaml")
    system = CanSystem(load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                                        "devices: [{name: d1, type: shared_mux, node_id: 1},\n"
                                        "          {name: d2, type: shared_mux, node_id: 2}]\n"),
                       {"shared_mux": device_type}, clock=FakeClock(), watchdog_thread=False)
    reply = cantools.database.load_string(_SHARED_MUX_DBC).get_message_by_name("Reply")
    system.configure()
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            for node, kind, value in ((1, 2, 5), (2, 2, 6), (1, 1, 7), (1, 1, 8), (2, 1, 9)):
                field = "a" if kind == 1 else "b"
                peer.send(can.Message(arbitration_id=256, is_extended_id=False,
                                      data=reply.encode({"node": node, "kind": kind, field: value})))
            system.read()
        assert [system.get_state(f"d{n}/{f}") for n in (1, 2) for f in "ab"] == [8, 5, 9, 6]
        assert system.buses["can0"].counters.coalesced == 1  # (1, 1, 7) behind (1, 1, 8)
    finally:
        system.shutdown()


def test_one_payload_node_id_twice_is_refused_though_the_command_ids_differ(
        registry: Registry) -> None:
    """Two devices of types with different command ids (another offset
    base) both at node 1 on one payload-routed reply id: their replies could
    not be told apart (the mutant: the duplicate-node check skipped, shadowed
    elsewhere by the command-id collision)."""
    from canplug import AddressingSpec, ConfigError, DeviceType

    ak = registry.device_types["cubemars_ak80_9"]
    based = ak.spec.model_copy(update={"name": "ak_based", "message_addressing": {
        **ak.spec.message_addressing, "MIT_Command": AddressingSpec(scheme="offset", base=0x40)}})
    text = ("bus: {interface: virtual, channel: x}\ndevices:\n"
            "  - {name: a, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
            "  - {name: b, type: ak_based, node_id: 1, joint: j2}\n")
    with pytest.raises(ConfigError, match=r"duplicate node id 1: devices 'a' and 'b' both reply on "
                                          r"wire id 0x0 with driver_id=1"):
        CanSystem(load_config_text(text), {**registry.device_types, "ak_based": DeviceType(based)})


_RATES_TYPE = """name: two_rates
dbc: rates.dbc
addressing: {scheme: offset}
feedback:
  reply: {message: Reply, kind: reply, match: {kind: 1}}
commands:
  fast: {message: Cmd, reply: reply}
  slow: {message: Slow, rate_hz: 250}
state_interfaces:
  a: {signal: a, scope: device}
command_interfaces:
  x: {signal: x, scope: device, command: fast}
  y: {signal: y, scope: device, command: slow}
"""


def test_a_commands_own_rate_sends_it_every_nth_cycle(tmp_path: Path, channel: str) -> None:
    """A command with ``rate_hz: 250`` in a 1 kHz loop goes out every 4th
    cycle, the other every cycle (the mutant: the command's rate ignored)."""
    dbc = _SHARED_MUX_DBC.replace('BO_ 512 Cmd: 2 Host', 'BO_ 768 Slow: 2 Host\n SG_ y : 0|16@1- (1,0) '
                                  '[-32768|32767] "" Dev\n\nBO_ 512 Cmd: 2 Host')
    (tmp_path / "rates.dbc").write_text(dbc)
    (tmp_path / "two_rates.yaml").write_text(_RATES_TYPE)
    device_type = load_device_type_file(tmp_path / "two_rates.yaml")
    system = CanSystem(load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                                        "loop: {rate_hz: 1000}\n"
                                        "devices: [{name: d, type: two_rates, node_id: 1}]\n"),
                       {"two_rates": device_type}, clock=FakeClock(), watchdog_thread=False)
    system.configure()
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            system.activate()
            system.set_command("d/x", 1.0)
            system.set_command("d/y", 2.0)
            for _ in range(12):
                system.write()
            sent = [m.arbitration_id for m in iter(lambda: peer.recv(0.0), None)]
    finally:
        system.shutdown()
    assert sent.count(512 + 1) == 12 and sent.count(768 + 1) == 3
