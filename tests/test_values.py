"""Every value right (issue "every value right"), the deterministic cases:

- a wire id shared by devices of different models (payload addressing) is
  decoded with each device's own signal ranges, whatever the order of the
  devices in the config;
- devices that would read the node id of a shared frame differently are
  refused;
- a coalescing drain never drops a frame that feeds another stream (a query
  answer behind a command reply on one multiplexed id) nor a fault that came
  and went;
- the frame on the wire is the frame cantools makes with the device's own
  ranges (and, where a range restates the DBC, of the DBC itself).

The random differential suite against cantools is ``tests/test_oracle.py``.
"""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest

from canplug import CanSystem, ConfigError, DeviceType, FakeClock, Registry, load_config_text
from canplug.codec import range_mapping
from canplug.config import load_device_type_file

from conftest import drain


def _ranged_db(device_type: DeviceType) -> cantools.database.can.Database:
    """cantools' own reading of the device type's DBC, its signal ranges
    applied as the DBC would say them (the oracle: independent of canplug's codec)."""
    db = cantools.database.load_file(device_type.spec.dbc, strict=True)
    for key, rng in device_type.spec.signal_ranges.items():
        message, _, name = key.partition(".")
        signal = db.get_message_by_name(message).get_signal_by_name(name)
        lowest = -(1 << (signal.length - 1)) if signal.is_signed else 0
        scale = (rng.maximum - rng.minimum) / ((1 << signal.length) - 1)
        offset = rng.minimum - lowest * scale
        if abs(scale - signal.scale) > 1e-9 * scale or abs(offset - signal.offset) > 1e-9 * abs(offset or 1):
            signal.conversion = cantools.database.conversion.LinearConversion(scale, offset, is_float=False)
        signal.minimum, signal.maximum = rng.minimum, rng.maximum
    for message in db.messages:
        message.refresh()
    return db


def _system(text: str, registry: Registry, clock: FakeClock) -> CanSystem:
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    return system


MIXED = [("cubemars_ak10_9", 2), ("cubemars_ak80_9", 1), ("cubemars_ak70_10", 3),
         ("cubemars_ak60_6", 4)]


@pytest.mark.parametrize("order", [MIXED, MIXED[::-1], MIXED[1:] + MIXED[:1]])
def test_a_shared_reply_id_decodes_with_each_devices_own_ranges(
        order: list[tuple[str, int]], channel: str, clock: FakeClock, registry: Registry) -> None:
    """Issue: the AK80-9 listed after an AK10-9 reported effort 0.142857 where
    its frame decodes to 0.0395604 (the AK10-9's ±65 N·m range applied)."""
    rows = "\n".join(f"  - {{name: d{node}, type: {kind}, node_id: {node}, joint: j{node}}}"
                     for kind, node in order)
    system = _system(f"bus: {{interface: virtual, channel: {channel}}}\ndevices:\n{rows}\n",
                     registry, clock)
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            for kind, node in order:
                db = _ranged_db(registry.device_types[kind])
                reply = db.get_message_by_name("MIT_Reply")
                raw = {"driver_id": node, "position": 0x5A5A + node, "velocity": 0x7A1 + node,
                       "torque": 0x812 + 37 * node, "temperature": 70, "error_code": 0}
                data = reply.encode(raw, scaling=False)
                peer.send(can.Message(arbitration_id=0, is_extended_id=False, data=data))
                system.read()
                expected = reply.decode(data, decode_choices=False)
                for local, signal in (("position", "position"), ("velocity", "velocity"),
                                      ("effort", "torque")):
                    got = system.get_state(f"j{node}/{local}")
                    assert got == pytest.approx(expected[signal], rel=1e-12, abs=1e-12), \
                        (kind, local, got, expected[signal])
                assert system.get_state(f"d{node}/temperature") == expected["temperature"]
    finally:
        system.shutdown()


def test_the_minimal_case_of_the_issue(channel: str, clock: FakeClock, registry: Registry) -> None:
    system = _system(f"bus: {{interface: virtual, channel: {channel}}}\ndevices:\n"
                     "  - {name: big, type: cubemars_ak10_9, node_id: 2, joint: j2}\n"
                     "  - {name: small, type: cubemars_ak80_9, node_id: 1, joint: j1}\n",
                     registry, clock)
    try:
        reply = _ranged_db(registry.device_types["cubemars_ak80_9"]).get_message_by_name("MIT_Reply")
        data = reply.encode({"driver_id": 1, "position": 0.0, "velocity": 0.0, "torque": 0.0395604,
                             "temperature": 30, "error_code": 0})
        with can.Bus(interface="virtual", channel=channel) as peer:
            peer.send(can.Message(arbitration_id=0, is_extended_id=False, data=data))
            system.read()
        assert system.get_state("j1/effort") == pytest.approx(0.0395604, abs=0.005)
        assert system.get_state("j1/effort") == pytest.approx(reply.decode(data)["torque"], rel=1e-12)
    finally:
        system.shutdown()


class _OwnNode(DeviceType):
    def node_id_of(self, data: bytes, codec: object, signal: str) -> int | None:
        return data[0] & 0x0F if data else None


def test_devices_reading_a_shared_node_id_differently_are_refused(registry: Registry) -> None:
    """One router reads the node id for every device on a shared wire id, so
    a device type with its own ``node_id_of`` cannot share it with one that
    reads the signal: refused, naming both devices."""
    ak = registry.device_types["cubemars_ak80_9"]
    own = _OwnNode(ak.spec.model_copy(update={"name": "own_node"}))
    text = ("bus: {interface: virtual, channel: x}\ndevices:\n"
            "  - {name: a, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
            "  - {name: b, type: own_node, node_id: 2, joint: j2}\n")
    with pytest.raises(ConfigError, match=r"'a' and 'b' share wire id 0x0 .* read the node id "
                                          r"differently") as caught:
        CanSystem(load_config_text(text), {**registry.device_types, "own_node": own})
    assert caught.value.key_path == "devices[1].type"


# ---- a reply and a query answer on one multiplexed id --------------------------------

_RMD_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Motor

BO_ 320 Request: 8 Host
 SG_ cmd M : 0|8@1+ (1,0) [0|255] "" Motor
 SG_ iq_cmd m161 : 32|16@1- (0.01,0) [-33|33] "A" Motor

BO_ 576 Reply: 8 Motor
 SG_ cmd M : 0|8@1+ (1,0) [0|255] "" Host
 SG_ temperature m161 : 8|8@1- (1,0) [-128|127] "degC" Host
 SG_ iq m161 : 16|16@1- (0.01,0) [-33|33] "A" Host
 SG_ speed m161 : 32|16@1- (1,0) [-32768|32767] "dps" Host
 SG_ voltage m154 : 32|16@1+ (0.1,0) [0|6553.5] "V" Host
 SG_ error m154 : 56|8@1+ (1,0) [0|255] "" Host

VAL_ 320 cmd 161 "torque" 154 "read_status_1" ;
VAL_ 576 error 0 "none" 2 "over-voltage" 4 "under-voltage" ;
"""

_RMD_TYPE = """name: rmd_like
dbc: rmd.dbc
addressing: {scheme: offset}
feedback:
  reply: {message: Reply, kind: reply, match: {cmd: 161}}
  status: {message: Reply, kind: query, request: Request, payload: {cmd: 154},
           match: {cmd: 154}, rate_hz: 10}
commands:
  torque: {message: Request, reply: reply, signals: {cmd: 161}}
state_interfaces:
  effort: {signal: iq, stream: reply}
  velocity: {signal: speed, stream: reply}
  voltage: {signal: voltage, scope: device, stream: status}
command_interfaces:
  effort: {signal: iq_cmd}
faults:
  error: {signal: error, stream: status, confirm: 1}
"""


@pytest.fixture
def rmd_like(tmp_path: Path) -> DeviceType:
    (tmp_path / "rmd.dbc").write_text(_RMD_DBC)
    (tmp_path / "rmd_like.yaml").write_text(_RMD_TYPE)
    return load_device_type_file(tmp_path / "rmd_like.yaml")


def _rmd_system(channel: str, clock: FakeClock, device_type: DeviceType) -> CanSystem:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: m, type: rmd_like, node_id: 1, joint: j}\n")
    system = CanSystem(load_config_text(text), {"rmd_like": device_type}, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    return system


def test_coalescing_keeps_a_query_answer_behind_a_command_reply_on_one_id(
        channel: str, clock: FakeClock, rmd_like: DeviceType) -> None:
    """Issue: with a command reply and a query answer on one wire id (RMD-X on
    0x240 + id), the drain kept only the newest frame of the id, and every
    query answer that a reply followed was lost (counted as missed)."""
    system = _rmd_system(channel, clock, rmd_like)
    db = cantools.database.load_file(str(rmd_like.spec.dbc), strict=True)
    reply = db.get_message_by_name("Reply")
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            status = reply.encode({"cmd": 154, "voltage": 24.3, "error": 0})
            torque = reply.encode({"cmd": 161, "temperature": 40, "iq": 1.25, "speed": -30})
            torque2 = reply.encode({"cmd": 161, "temperature": 41, "iq": 1.5, "speed": -31})
            for data in (status, torque, torque2):  # one drain finds all three
                peer.send(can.Message(arbitration_id=0x241, is_extended_id=False, data=data))
            system.read()
            device = system.device("m")
            assert system.get_state("m/voltage") == pytest.approx(24.3)
            assert (system.get_state("j/effort"), system.get_state("j/velocity")) == (1.5, -31)
            status_stream, reply_stream = device.stream_named("status"), device.stream_named("reply")
            assert (status_stream.rx, reply_stream.rx, reply_stream.coalesced) == (1, 1, 1)
            assert system.buses["can0"].counters.coalesced == 1
    finally:
        system.shutdown()


def test_coalescing_never_drops_a_fault_that_came_and_went(
        channel: str, clock: FakeClock, rmd_like: DeviceType) -> None:
    """A fault frame followed, in one drain, by a frame saying it cleared: the
    fault is seen (an event), then cleared, in order; identical frames are
    still coalesced."""
    system = _rmd_system(channel, clock, rmd_like)
    reply = cantools.database.load_file(str(rmd_like.spec.dbc)).get_message_by_name("Reply")
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            frames = [reply.encode({"cmd": 154, "voltage": v, "error": e})
                      for v, e in ((24.0, 0), (24.1, 0), (30.0, 2), (24.2, 0), (24.3, 0))]
            for data in frames:
                peer.send(can.Message(arbitration_id=0x241, is_extended_id=False, data=data))
            system.read()
        device = system.device("m")
        assert device.faults == 1 and device.fault is None  # it came, and it went
        assert system.get_state("m/voltage") == pytest.approx(24.3)
        # 24.0 behind 24.1, and 24.2 behind 24.3: coalesced; the fault and what
        # came before it were handed over
        stream = device.stream_named("status")
        assert (stream.rx, stream.coalesced) == (3, 2)
    finally:
        system.shutdown()


# ---- the frame on the wire ------------------------------------------------------------

@pytest.mark.parametrize("kind", ["cubemars_ak80_9", "cubemars_ak10_9", "cubemars_ak60_6",
                                  "cubemars_ak70_10"])
@pytest.mark.parametrize("values", [
    {"position": 0.0, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.0},
    {"position": 1.2345, "velocity": -3.3, "effort": 4.4, "kp": 25.0, "kd": 1.1},
    {"position": -12.5, "velocity": 50.0, "effort": -18.0, "kp": 500.0, "kd": 5.0},
])
def test_the_command_on_the_wire_is_cantools_encode_with_the_devices_ranges(
        kind: str, values: dict[str, float], channel: str, clock: FakeClock,
        registry: Registry) -> None:
    """Issue: position 0 went out as 0x8000 (the range's exact scale, ties to
    even) where cantools on the bundled DBC gave 0x7FFF (its scale written
    with 15 digits, a hair above 25/65535). The DBC now writes every scale
    as the float it is, so the range, canplug's codec and cantools agree."""
    device_type = registry.device_types[kind]
    system = _system(f"bus: {{interface: virtual, channel: {channel}}}\n"
                     f"devices:\n  - {{name: m, type: {kind}, node_id: 3, joint: j}}\n",
                     registry, clock)
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            system.activate()
            drain(peer)
            for local, value in values.items():
                system.set_command(f"j/{local}", value)
            system.write()
            sent = [m for m in drain(peer) if m.arbitration_id == 3]
    finally:
        system.shutdown()
    command = _ranged_db(device_type).get_message_by_name("MIT_Command")
    limits = {s.name: (s.minimum, s.maximum) for s in command.signals}
    signals = {"p_des": values["position"], "v_des": values["velocity"], "t_ff": values["effort"],
               "kp": values["kp"], "kd": values["kd"]}
    signals = {k: min(max(v, limits[k][0]), limits[k][1]) for k, v in signals.items()}
    assert len(sent) == 1 and bytes(sent[0].data) == command.encode(signals, strict=True)
    if kind == "cubemars_ak80_9":  # its ranges are the DBC's: cantools on the DBC itself agrees
        plain = cantools.database.load_file(device_type.spec.dbc).get_message_by_name("MIT_Command")
        assert bytes(sent[0].data) == plain.encode(signals, strict=True)
        if values["position"] == 0.0:  # 12.5 * 65535 / 25 = 32767.5: ties to even
            assert bytes(sent[0].data[:2]) == b"\x80\x00"


def test_a_signal_range_maps_the_lowest_raw_to_its_minimum_signed_or_not() -> None:
    from canplug import SignalRange

    rng = SignalRange(minimum=-10.0, maximum=20.0)
    scale, offset = range_mapping(rng, 8, signed=False)
    assert (0 * scale + offset, 255 * scale + offset) == pytest.approx((-10.0, 20.0))
    scale, offset = range_mapping(rng, 8, signed=True)
    assert (-128 * scale + offset, 127 * scale + offset) == pytest.approx((-10.0, 20.0))


def test_a_range_restating_a_dbc_written_with_few_digits_keeps_the_dbcs_numbers(
        tmp_path: Path) -> None:
    """A user's DBC says the MIT mapping with 6 digits and the device type
    restates it as a signal range: the codec sends what cantools makes of
    the DBC (the DBC's numbers), not the range's exact mapping that puts a
    tie on the other side; a range that says something else maps as it says."""
    from canplug import SignalRange, compile_message, load_dbc

    path = tmp_path / "short.dbc"
    path.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
                    'BO_ 1 Cmd: 2 A\n SG_ p : 7|16@0+ (0.000381476,-12.5) [-12.5|12.5] "rad" A\n',
                    encoding="utf-8")
    plain = cantools.database.load_file(path).get_message_by_name("Cmd")
    restated = compile_message(load_dbc(path), "Cmd", {"p": SignalRange(minimum=-12.5, maximum=12.5)})
    for value in (0.0, 1.0, -3.3, 12.4):
        assert restated.encode({"p": value})[0] == plain.encode({"p": value})
    other = compile_message(load_dbc(path), "Cmd", {"p": SignalRange(minimum=-4.0, maximum=4.0)})
    assert other.encode({"p": 4.0})[0] == b"\xff\xff"
    assert other.signals["p"].scale == 8.0 / 65535


# ---- an interface on one multiplexer branch ------------------------------------------

def _rmd_variant(tmp_path: Path, text: str) -> DeviceType:
    (tmp_path / "rmd.dbc").write_text(_RMD_DBC)
    (tmp_path / "variant.yaml").write_text(text)
    return load_device_type_file(tmp_path / "variant.yaml")


def test_an_interface_of_one_branch_goes_to_the_stream_that_takes_only_that_branch(
        tmp_path: Path) -> None:
    """Issue: ``voltage`` (only in frames with cmd=154) declared without
    ``stream:`` was fed by every stream of the message, and each frame of the
    other branch was counted malformed. Now the stream whose ``match`` takes
    only the branch feeds it."""
    device_type = _rmd_variant(tmp_path, _RMD_TYPE.replace(
        "  voltage: {signal: voltage, scope: device, stream: status}",
        "  voltage: {signal: voltage, scope: device}"))
    from canplug import DeviceSpec
    from canplug.device_build import build_device

    device = build_device(DeviceSpec(name="m", type="rmd_like", node_id=1), device_type)
    assert device.stream_named("status").signals == {"voltage": "voltage"}
    assert device.stream_named("reply").signals == {"effort": "iq", "velocity": "speed"}


@pytest.mark.parametrize(("edit", "where", "message"), [
    # a stream on the whole multiplexed message, no match: its other frames lack the signal
    (("  reply: {message: Reply, kind: reply, match: {cmd: 161}}\n"
      "  status: {message: Reply, kind: query, request: Request, payload: {cmd: 154},\n"
      "           match: {cmd: 154}, rate_hz: 10}",
      "  reply: {message: Reply, kind: reply}"),
     "state_interfaces.effort",
     r"signal 'iq' is only in the frames of Reply where cmd=161, and stream 'reply' \(the one "
     r"whose message has it\) takes others too: .*expected a stream of Reply whose 'match' "
     r"takes only those frames \(cmd=161\)"),
    # the stream named takes another branch
    (("  effort: {signal: iq, stream: reply}", "  effort: {signal: iq, stream: status}"),
     "state_interfaces.effort.stream",
     r"signal 'iq' is only in the frames of Reply where cmd=161, and stream 'status' \(named\) "
     r"takes others too: .*expected 'stream' to name one of \['reply'\]"),
])
def test_check_refuses_an_interface_fed_by_frames_that_lack_its_signal(
        tmp_path: Path, edit: tuple[str, str], where: str, message: str) -> None:
    from canplug import DeviceTypeError

    text = _RMD_TYPE.replace(*edit)
    assert text != _RMD_TYPE
    if where == "state_interfaces.effort":  # the one stream left on Reply, the interfaces unnamed
        text = (text.replace(", stream: reply}", "}").replace(", stream: status}", "}")
                .replace("faults:\n  error: {signal: error, stream: status, confirm: 1}\n", "")
                .replace("  voltage: {signal: voltage, scope: device}\n", ""))
    with pytest.raises(DeviceTypeError, match=message) as caught:
        _rmd_variant(tmp_path, text)
    assert caught.value.key_path == where
    assert caught.value.line is not None  # located in the YAML file


def test_an_optional_interface_may_come_from_one_branch(tmp_path: Path) -> None:
    _rmd_variant(tmp_path, _RMD_TYPE.replace(
        "  reply: {message: Reply, kind: reply, match: {cmd: 161}}",
        "  reply: {message: Reply, kind: reply}").replace(
        "  effort: {signal: iq, stream: reply}", "  effort: {signal: iq, stream: reply, optional: true}"
    ).replace("  velocity: {signal: speed, stream: reply}",
              "  velocity: {signal: speed, stream: reply, optional: true}"))
