"""Id fields (issue 22): data in the arbitration id, a node id as a bit
field, masked routing, device parameters, event streams, a state interface
fed by several streams, 64-bit integers kept exact.

A small 29-bit drive of the test's own (``idf.dbc``), CyberGear-like but not
the CyberGear: a command whose id carries a feed-forward torque, a reply
whose id carries a mode and fault flags and the host's id, an event, a
register read whose reply comes back with its ids swapped, a 64-bit uid.
Every value is checked against the DBC through cantools for the payload and
plain shifts for the id."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import cantools
import pytest

from canplug import CanSystem, FakeClock, load_config_text, load_device_types_file
from canplug.codec import compile_message
from canplug.config import load_system
from canplug.dbc import load_dbc
from canplug.device_type_spec import DeviceTypeSpec, IdFieldSpec
from canplug.errors import ConfigError, DeviceTypeError
from canplug.sim import simulate_system
from canplug.snapshot import to_json

DBC = '''VERSION ""

NS_ :

BS_:

BU_: Host Drive

BO_ 2164260864 Cmd: 4 Host
 SG_ position : 7|16@0+ (0.001,-32.768) [-32.768|32.767] "rad" Drive

BO_ 2181038080 Fb: 4 Drive
 SG_ position : 7|16@0+ (0.001,-32.768) [-32.768|32.767] "rad" Host
 SG_ temperature : 23|16@0+ (0.1,0) [0|6553.5] "degC" Host

BO_ 2197815296 Enable: 8 Host

BO_ 2214592512 Reset_Fb: 4 Drive
 SG_ position : 7|16@0+ (0.001,-32.768) [-32.768|32.767] "rad" Host

BO_ 2432696320 Read: 8 Host
 SG_ index M : 0|16@1+ (1,0) [0|65535] "" Drive,Host
 SG_ volts m1 : 32|32@1- (1,0) [0|0] "V" Drive,Host
 SG_ uid m2 : 32|32@1+ (1,0) [0|4294967295] "" Drive,Host

BO_ 2499805184 Event: 4 Drive
 SG_ code : 0|32@1+ (1,0) [0|4294967295] "" Host

BO_ 2147483902 Uid: 8 Drive
 SG_ uid64 : 7|64@0+ (1,0) [0|18446744073709551615] "" Host

BO_ 2147483648 Get_Uid: 8 Host

SIG_VALTYPE_ 2432696320 volts : 1;
VAL_ 2499805184 code 1 "overheat" 2 "stall" ;
'''

TYPE = '''name: idf_drive
dbc: idf.dbc
parameters:
  host_id: {default: 0xFD, minimum: 0, maximum: 255}
addressing: {scheme: field, lsb: 0, width: 8}
message_addressing:
  Fb: {scheme: field, lsb: 8, width: 8}
  Reset_Fb: {scheme: field, lsb: 8, width: 8}
  Event: {scheme: field, lsb: 8, width: 8}
  Uid: {scheme: field, lsb: 8, width: 8}
id_fields:
  Cmd: {torque: {lsb: 8, width: 16, scale: 24/65535, offset: -12, minimum: -12, maximum: 12}}
  Fb:
    mode: {lsb: 22, width: 2, names: {0: reset, 2: run}}
    flags: {lsb: 16, width: 6, names: {1: under_voltage, 4: over_temperature}}
    host: &low {lsb: 0, width: 8, parameter: host_id}
  Reset_Fb: {host: *low}
  Event: {host: *low}
  Enable: &high {host: {lsb: 8, width: 8, parameter: host_id}}
  Read: *high
  Get_Uid: *high
received:
  Read:
    addressing: {scheme: field, lsb: 8, width: 8}
    id_fields: {host: *low, status: {lsb: 16, width: 8}}
feedback:
  fb: {message: Fb, kind: reply}
  reset: {message: Reset_Fb, kind: reply, health: false}   # sent after a reset: not owed
  event: {message: Event, kind: event}
  volts: {message: Read, kind: query, request: Read, payload: {index: 1}, match: {index: 1},
          rate_hz: 10}
  uid: {message: Uid, kind: query, request: Get_Uid}
commands:
  cmd: {message: Cmd, reply: fb}
state_interfaces:
  position: {signal: position, stream: [fb, reset]}
  temperature: {signal: temperature, scope: device}
  mode: {signal: mode, scope: device}
  volts: {signal: volts, scope: device}
  event_code: {signal: code, scope: device}
  uid: {signal: uid64, scope: device}
command_interfaces:
  position: {signal: position}
  effort: {signal: torque, default: 0}
actions:
  enable: {message: Enable, reply: fb}
on_activate: [enable]
faults:
  flags: {signal: flags, kind: bitmask}
  event: {signal: code, kind: bitmask, stream: event}
sim: {effort: effort, status: {signal: mode, enabled: 2, disabled: 0}, fault: [flags, event],
      events: {event: fault}, values: {volts: 24}}
'''

HOST = 0xFD


def _types(tmp_path: Path, text: str = TYPE) -> dict[str, object]:
    (tmp_path / "idf.dbc").write_text(DBC, encoding="utf-8")
    (tmp_path / "idf.yaml").write_text(text, encoding="utf-8")
    return {t.name: t for t in load_device_types_file(tmp_path / "idf.yaml")}


def _config(channel: str, devices: str, bus_extra: str = "") -> str:
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 1000000{bus_extra}}}\n"
            f"loop: {{rate_hz: 500}}\ndevices:\n{devices}")


def fb_id(node: int, *, mode: int = 2, flags: int = 0, host: int = HOST) -> int:
    """A feedback id, by the protocol's own layout."""
    return 0x02 << 24 | mode << 22 | flags << 16 | node << 8 | host


@pytest.fixture
def system_of(tmp_path: Path, channel: str) -> Iterator[Callable[..., tuple[CanSystem, can.BusABC]]]:
    """A configured system of the given devices and a peer bus to talk to it."""
    opened: list[tuple[CanSystem, can.BusABC]] = []

    def make(devices: str, bus_extra: str = "", *, types: dict[str, object] | None = None,
             ) -> tuple[CanSystem, can.BusABC]:
        known = types if types is not None else _types(tmp_path)
        spec = load_config_text(_config(channel, devices, bus_extra))
        system = CanSystem(spec, known, clock=FakeClock(), watchdog_thread=False)  # type: ignore[arg-type]
        peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                       preserve_timestamps=True)  # the frames' own stamps reach the host
        system.configure()
        opened.append((system, peer))
        return system, peer

    yield make
    for system, peer in opened:
        system.shutdown()
        peer.shutdown()


def _position_raw(value: float) -> int:
    return round((value + 32.768) / 0.001)


# ---- the codec: id fields are signals of the frame, bit-exact ---------------------------------

def test_id_fields_decode_and_encode_as_shifts_of_the_id_beside_cantools_payload() -> None:
    """Random ids and payloads: each id field is ``(id >> lsb) & mask`` scaled,
    the payload exactly what cantools decodes; an encode puts them back."""
    path = Path(__file__).parent.parent / "plugins" / "canplug_cybergear" / "xiaomi_cybergear.dbc"
    db = load_dbc(path)
    fields = {"mode": IdFieldSpec(lsb=22, width=2), "flags": IdFieldSpec(lsb=16, width=6),
              "signed_bits": IdFieldSpec(lsb=0, width=8, signed=True, scale=0.5, offset=1)}
    codec = compile_message(db, "Motor_Feedback", id_fields=fields)
    reference = cantools.database.load_file(str(path)).get_message_by_name("Motor_Feedback")
    rng = random.Random(22)
    for _ in range(300):
        ident = rng.getrandbits(29)
        data = bytes(rng.getrandbits(8) for _ in range(8))
        got = codec.decode(ident.to_bytes(4, "little") + data)
        want = reference.decode(data, decode_choices=False)
        for name, value in want.items():
            assert got[name] == value, name
        assert got["mode"] == (ident >> 22) & 3
        assert got["flags"] == (ident >> 16) & 0x3F
        raw = ident & 0xFF
        assert got["signed_bits"] == (raw - 256 if raw > 127 else raw) * 0.5 + 1
        buffer, clamped = codec.encode(got)
        assert clamped == 0
        assert int.from_bytes(buffer[:4], "little") == ident & 0xFF_00FF  # the fields' bits only
        assert buffer[4:] == data


def test_an_id_field_named_as_a_payload_signal_is_refused(tmp_path: Path) -> None:
    text = TYPE.replace("mode: {lsb: 22, width: 2, names: {0: reset, 2: run}}",
                        "temperature: {lsb: 22, width: 2}")
    with pytest.raises(DeviceTypeError, match="id field 'temperature' of Fb has the name of a "
                                              "signal of its payload") as info:
        _types(tmp_path, text)
    assert info.value.key_path == "id_fields.Fb.temperature" and info.value.line == 14


@pytest.mark.parametrize(("fields", "message"), [
    ("{a: {lsb: 20, width: 10}}", "expected lsb \\+ width <= 29"),
    ("{a: {lsb: 8, width: 8}, b: {lsb: 12, width: 8}}", "overlaps id field 'a'"),
    ("{a: {lsb: 8, width: 8, value: 1, parameter: host_id}}", "a constant 'value' or a 'parameter'"),
    ("{a: {lsb: 8, width: 8, parameter: nobody}}", "expected a parameter of the type"),
])
def test_bad_id_fields_are_refused_where_they_are(fields: str, message: str) -> None:
    text = TYPE.replace("  Cmd: {torque: {lsb: 8, width: 16, scale: 24/65535, offset: -12, "
                        "minimum: -12, maximum: 12}}", f"  Cmd: {fields}")
    import yaml
    with pytest.raises(ValueError, match=message):
        DeviceTypeSpec.model_validate({**yaml.safe_load(text), "dbc": "idf.dbc"})


# ---- a node id as a bit field ---------------------------------------------------------------

def test_one_device_type_for_every_node_id_the_field_holds(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    devices = "".join(f"  - {{name: d{n}, type: idf_drive, node_id: {n}, joint: j{n}}}\n"
                      for n in (0, 1, 127, 255))
    system, _ = system_of(devices)
    for device in system.devices:
        n = device.node_id
        routes = {r.codec.name: r for r in device.routes()}
        assert routes["Cmd"].wire_id == 0x01_000000 | n  # the torque's bits 0: data
        assert routes["Cmd"].free_mask == 0xFFFF00
        assert routes["Enable"].wire_id == 0x03_000000 | HOST << 8 | n
        assert routes["Fb"].wire_id == 0x02_000000 | n << 8 | HOST
        assert routes["Fb"].free_mask == 0xFF_0000  # mode and flags
        assert device.actions["enable"].frame().arbitration_id == 0x0300FD00 | n


def test_a_node_id_the_field_cannot_hold_is_refused_at_its_line(tmp_path: Path) -> None:
    types = _types(tmp_path)
    (tmp_path / "c.yaml").write_text(
        _config("unused", "  - {name: a, type: idf_drive, node_id: 1}\n"
                          "  - {name: b, type: idf_drive, node_id: 256}\n"), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_system(tmp_path / "c.yaml", types)  # type: ignore[arg-type]
    assert "node id 256 does not fit the 8-bit node id field (bits " in str(info.value)
    assert info.value.key_path == "devices[1].node_id"


@pytest.mark.parametrize(("devices", "why"), [
    ("  - {name: a, type: idf_drive, node_id: 3}\n  - {name: b, type: idf_drive, node_id: 3}\n",
     "collision"),
    # another host id does not part them: the messages with no host id in their id collide
    ("  - {name: a, type: idf_drive, node_id: 1}\n"
     "  - {name: b, type: idf_drive, node_id: 1, parameters: {host_id: 0x10}}\n",
     "collision: device 'a' message Uid and device 'b' message Uid"),
])
def test_two_devices_on_one_address_are_refused(system_of: Callable[..., object], devices: str,
                                                 why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        system_of(devices)


PLAIN = '''name: idf_plain
dbc: idf.dbc
addressing: {scheme: field, lsb: 0, width: 8}
feedback: {fb: {message: Fb, kind: reply}}
state_interfaces: {position: {signal: position}}
'''


def test_a_masked_id_over_an_exact_device_id_is_refused(tmp_path: Path, channel: str) -> None:
    """A device whose exact id falls among a masked message's ids (any mode,
    any flags) is another's: refused, naming both."""
    types = _types(tmp_path)
    path = tmp_path / "plain.yaml"
    path.write_text(PLAIN, encoding="utf-8")
    types.update({t.name: t for t in load_device_types_file(path)})

    def config(wire: int) -> str:
        return _config(channel, "  - {name: a, type: idf_drive, node_id: 1}\n"
                                "  - {name: b, type: idf_plain, node_id: 2, message_addressing: "
                                f"{{Fb: {{scheme: fixed, wire_id: {wire:#x}}}}}}}\n")

    CanSystem(load_config_text(config(0x020001FC)), types)  # type: ignore[arg-type]  # another host's
    # 0x020001FD is a's reply in mode 0 with no flag: a's, whatever b is configured to
    with pytest.raises(ConfigError, match=r"wire id 0x20001FD collision: device 'b' message Fb and "
                                          r"device 'a' message Fb \(wire id 0x20001FD \(its data "
                                          r"bits 0xFF0000 any\)\)") as info:
        CanSystem(load_config_text(config(0x020001FD)), types)  # type: ignore[arg-type]
    assert info.value.key_path == "devices[1].node_id"


# ---- masked routing --------------------------------------------------------------------------

def test_a_reply_whose_id_carries_mode_and_flags_is_the_devices_whatever_they_are(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 5, joint: j}\n"
                             "  - {name: e, type: idf_drive, node_id: 6, joint: k}\n")
    bus = system.buses["can0"]
    for mode, flags in ((0, 0), (2, 0), (2, 4), (2, 4), (1, 0x3F)):
        peer.send(can.Message(arbitration_id=fb_id(5, mode=mode, flags=flags), is_extended_id=True,
                              data=_position_raw(1.5).to_bytes(2, "big") + (321).to_bytes(2, "big")))
        system.read()
        assert system.get_state("d/mode") == mode
        assert system.get_state("j/position") == pytest.approx(_position_raw(1.5) * 0.001 - 32.768)
        assert system.get_state("d/temperature") == pytest.approx(32.1)
        if (mode, flags) == (2, 4):
            confirmed = system.snapshot()["devices"]["d"]["fault_signals"]["flags"]["value"]
    assert confirmed == 4  # two frames in a row: over_temperature, read from the id
    assert math.isnan(system.get_state("k/position"))  # node 6 heard nothing
    decoded = bus.counters.decoded
    # another host's reply, another node's, and a frame of no message: none is the device's
    for ident in (fb_id(5, host=0x10), fb_id(9), 0x1F_FFFFFF):
        peer.send(can.Message(arbitration_id=ident, is_extended_id=True, data=bytes(4)))
    system.read()
    assert bus.counters.decoded == decoded and bus.counters.unknown_id == 3


def test_a_coalescing_drain_keeps_the_newest_masked_frame_and_every_fault_change(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 5, joint: j}\n")
    bus = system.buses["can0"]
    for index, flags in enumerate((0, 0, 4, 4, 4)):
        peer.send(can.Message(arbitration_id=fb_id(5, flags=flags), is_extended_id=True,
                              data=_position_raw(index).to_bytes(2, "big") + bytes(2),
                              timestamp=1.0 + index / 1000))
    system.read()
    assert system.get_state("j/position") == pytest.approx(4.0)  # the newest
    # the flags changed inside the drain: the kept frame of the old flags was handed over first
    assert bus.counters.coalesced == 3 and bus.counters.decoded == 2
    assert system.snapshot()["devices"]["d"]["fault_signals"]["flags"]["value"] == 4


def test_exact_id_devices_beside_masked_ones_keep_their_dictionary(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]], tmp_path: Path) -> None:
    """An exact id is found by the dictionary alone: the masked tables are
    not looked at for it (they are empty of it), and a frame of neither is
    unknown after them."""
    from canplug import load_plugins
    types = {**_types(tmp_path), **load_plugins(strict=True).device_types}
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 5, joint: j}\n"
                             "  - {name: m, type: cubemars_ak80_9, node_id: 1, joint: a}\n",
                             types=types)
    bus = system.buses["can0"]
    assert [mask for mask, _ in bus._masked] and 0 in bus._observers  # the MIT reply: exact
    looked: list[int] = []
    original = bus._take_masked
    bus._take_masked = lambda msg, key, pending: (looked.append(key), original(msg, key, pending))[1]  # type: ignore[method-assign]
    peer.send(can.Message(arbitration_id=0, is_extended_id=False,
                          data=bytes([1, 0x80, 0, 0x80, 0x08, 0x00, 0x41, 0])))
    system.read()
    assert not looked and system.get_state("a/velocity") is not None
    peer.send(can.Message(arbitration_id=fb_id(5), is_extended_id=True, data=bytes(4)))
    system.read()
    assert len(looked) == 1


# ---- sending id fields -----------------------------------------------------------------------

def test_the_effort_interface_travels_in_the_commands_id(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 7, joint: j}\n")
    system.activate()
    while peer.recv(timeout=0) is not None:
        pass
    for effort in (0.0, 0.5, -12.0, 11.99, 30.0):
        system.set_command("j/position", 0.25)
        system.set_command("j/effort", effort)
        system.write()
        frame = peer.recv(timeout=0)
        assert frame is not None and frame.arbitration_id & 0xFF0000FF == 0x01000007
        raw = (frame.arbitration_id >> 8) & 0xFFFF
        expected = min(max(effort, -12.0), 12.0)
        assert raw == round((expected + 12) * 65535 / 24)  # clamped at the field's range
        assert frame.data == _position_raw(0.25).to_bytes(2, "big") + bytes(2)
    assert system.devices[0].clamped == 1


def test_device_parameters_come_from_the_device_the_bus_or_the_type(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, _ = system_of("  - {name: a, type: idf_drive, node_id: 1}\n"
                          "  - {name: b, type: idf_drive, node_id: 2, parameters: {host_id: 0x11}}\n",
                          ", parameters: {host_id: 0x22}")
    a, b = system.devices
    assert a.parameters == {"host_id": 0x22} and b.parameters == {"host_id": 0x11}
    assert a.actions["enable"].frame().arbitration_id == 0x03_00_22_01
    assert {r.codec.name: r for r in b.routes()}["Fb"].wire_id == 0x02_00_02_11


@pytest.mark.parametrize(("devices", "message", "where"), [
    ("  - {name: a, type: idf_drive, node_id: 1, parameters: {guest_id: 1}}\n",
     "expected a parameter of device type 'idf_drive' \\(\\['host_id'\\]\\), found 'guest_id'",
     "devices[0].parameters.guest_id"),
    ("  - {name: a, type: idf_drive, node_id: 1, parameters: {host_id: 300}}\n",
     "expected parameter .host_id. of device type .idf_drive. within 0..255, found 300",
     "devices[0].parameters.host_id"),
    ("  - {name: a, type: idf_drive, node_id: 1, parameters: {host_id: 2.5}}\n",
     "id field 'host' of [A-Za-z]+ cannot carry parameter 'host_id' 2.5 exactly",
     "devices[0].parameters.host_id"),
])
def test_a_bad_parameter_is_one_located_line(tmp_path: Path, devices: str, message: str,
                                             where: str) -> None:
    types = _types(tmp_path)
    (tmp_path / "c.yaml").write_text(_config("unused", devices), encoding="utf-8")
    with pytest.raises(ConfigError, match=message) as info:
        load_system(tmp_path / "c.yaml", types)  # type: ignore[arg-type]
    assert info.value.key_path == where


def test_a_parameter_without_a_value_is_refused(tmp_path: Path) -> None:
    types = _types(tmp_path, TYPE.replace("host_id: {default: 0xFD, minimum: 0, maximum: 255}",
                                          "host_id: {minimum: 0, maximum: 255}"))
    spec = load_config_text(_config("unused", "  - {name: a, type: idf_drive, node_id: 1}\n"))
    with pytest.raises(ConfigError, match="device parameter 'host_id' of device type 'idf_drive' "
                                          "has no value"):
        CanSystem(spec, types)  # type: ignore[arg-type]


def test_a_parameter_as_a_payload_signals_value(tmp_path: Path, channel: str) -> None:
    """``{parameter: name}`` sets a payload signal (here a query's index)."""
    text = TYPE.replace("payload: {index: 1}, match: {index: 1}",
                        "payload: {index: {parameter: volts_index}}, "
                        "match: {index: {parameter: volts_index}}").replace(
        "  host_id: {default: 0xFD, minimum: 0, maximum: 255}\n",
        "  host_id: {default: 0xFD, minimum: 0, maximum: 255}\n  volts_index: {default: 1}\n")
    types = _types(tmp_path, text)
    spec = load_config_text(_config(channel, "  - {name: a, type: idf_drive, node_id: 1}\n"))
    system = CanSystem(spec, types)  # type: ignore[arg-type]
    query = system.devices[0].queries[0]
    assert query.payload["index"] == 1 and system.devices[0].streams[3].match == {"index": 1.0}
    frame = system.devices[0].query_message(query)
    assert frame.arbitration_id == 0x11_00FD01 and frame.data[:2] == b"\x01\x00"


# ---- one message both ways, events, several streams, 64 bits -----------------------------------

def test_a_reply_on_the_request_message_with_its_ids_swapped(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 4}\n")
    device = system.devices[0]
    query = device.queries[0]
    request = device.query_message(query)
    assert request.arbitration_id == 0x11_00_FD_04  # host id high, node low
    reply_route = query.stream.route
    assert reply_route is not query.request
    assert reply_route.wire_id == 0x11_00_04_FD and reply_route.free_mask == 0xFF0000
    for status in (0, 1):
        data = (1).to_bytes(2, "little") + bytes(2) + struct.pack("<f", 23.5)
        peer.send(can.Message(arbitration_id=0x11_00_04_FD | status << 16, is_extended_id=True,
                              data=data))
        system.read()
    assert system.get_state("d/volts") == 23.5
    assert query.stream.rx == 2


def test_an_event_stream_is_never_expected_and_feeds_its_fault(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 4}\n")
    device = system.devices[0]
    event = device.stream_named("event")
    assert event.kind == "event" and not event.counts_for_health
    clock = system.clock
    for _ in range(3):
        clock.advance(10.0)  # type: ignore[attr-defined]
        system.read()
        assert system.snapshot()["devices"]["d"]["streams"]["event"]["health"] == "ok"
    for _ in range(2):
        peer.send(can.Message(arbitration_id=0x15_00_04_FD, is_extended_id=True,
                              data=(2).to_bytes(4, "little")))
        system.read()
    snap = system.snapshot()["devices"]["d"]
    assert snap["fault_signals"]["event"]["active"] == ["stall"] and snap["event_code"] == 2


def test_a_state_interface_fed_by_two_streams_takes_the_newest(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 4, joint: j}\n")
    clock = system.clock
    peer.send(can.Message(arbitration_id=fb_id(4), is_extended_id=True,
                          data=_position_raw(1.0).to_bytes(2, "big") + bytes(2), timestamp=2.0))
    peer.send(can.Message(arbitration_id=0x04_00_04_FD, is_extended_id=True,
                          data=_position_raw(-1.0).to_bytes(2, "big"), timestamp=1.0))
    system.read()
    assert system.get_state("j/position") == pytest.approx(1.0)  # the newer frame, sent first
    clock.advance(0.5)  # type: ignore[attr-defined]
    peer.send(can.Message(arbitration_id=0x04_00_04_FD, is_extended_id=True,
                          data=_position_raw(-2.0).to_bytes(2, "big"), timestamp=3.0))
    system.read()
    assert system.get_state("j/position") == pytest.approx(-2.0)
    joint = system.snapshot()["joints"]["j"]
    assert joint["ages_s"]["position"] == 0.0  # the newest of its streams: just now


def test_a_64_bit_integer_is_kept_exact_to_the_snapshot_json(
        system_of: Callable[..., tuple[CanSystem, can.BusABC]]) -> None:
    system, peer = system_of("  - {name: d, type: idf_drive, node_id: 4}\n")
    uid = 0xFEDC_BA98_7654_3211
    peer.send(can.Message(arbitration_id=0x00_00_04_FE, is_extended_id=True,
                          data=uid.to_bytes(8, "big")))
    system.read()
    got = system.get_state("d/uid")
    assert got == uid and isinstance(got, int)
    assert f'"uid":{uid}' in to_json(system.snapshot())


# ---- the simulator serves it ------------------------------------------------------------------

def test_the_generic_simulator_reads_the_id_and_answers_with_mode_flags_and_events(
        tmp_path: Path, channel: str) -> None:
    types = _types(tmp_path)
    spec = load_config_text(_config(channel, "  - {name: d, type: idf_drive, node_id: 9, joint: j,"
                                             " sim: {fault: [[0.5, 4], [1.0, 0]]}}\n")
                            + "simulate: true\n")
    clock = FakeClock()
    system = CanSystem(spec, types, clock=clock, watchdog_thread=False)  # type: ignore[arg-type]
    sim = simulate_system(system)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        system.configure()
        system.activate()
        sim.pump()
        modes, flags, events = [], [], []
        for _ in range(750):  # 1.5 s at 500 Hz
            clock.advance(0.002)
            sim.pump()
            system.read()
            system.set_command("j/position", 0.0)
            system.set_command("j/effort", 2.0)
            system.write()
            sim.pump()
            modes.append(system.get_state("d/mode"))
            flags.append(system.snapshot()["devices"]["d"]["fault_signals"]["flags"]["value"])
        frames = []
        while (msg := listener.recv(timeout=0)) is not None:
            frames.append(msg)
        for msg in frames:
            if msg.arbitration_id >> 24 == 0x15:
                events.append(int.from_bytes(msg.data[:4], "little"))
        assert modes[-1] == 2  # enabled: run, from the reply's id
        assert 4 in flags and flags[-1] == 0
        assert events == [4, 0]  # one report as the fault came, one as it went
        torque = [m for m in frames if m.arbitration_id >> 24 == 0x01]
        assert {(m.arbitration_id >> 8) & 0xFFFF for m in torque} == {round(14 * 65535 / 24)}
        # the effort law on the simulated joint: the id's 2 N m accelerate it
        assert system.get_state("j/position") > 0.1
        assert system.snapshot()["devices"]["d"]["health"] == "ok"
    finally:
        system.shutdown()
        sim.close()
        listener.shutdown()


def test_a_bus_parameter_no_device_type_of_the_bus_declares_is_refused(tmp_path: Path) -> None:
    types = _types(tmp_path)
    (tmp_path / "c.yaml").write_text(_config("unused", "  - {name: a, type: idf_drive, node_id: 1}\n",
                                             ", parameters: {hots_id: 0x10}"), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"expected a parameter a device type on bus 'can0' "
                                          r"declares \(\['host_id'\]\), found 'hots_id'") as info:
        load_system(tmp_path / "c.yaml", types)  # type: ignore[arg-type]
    assert info.value.key_path == "bus.parameters.hots_id" and info.value.line == 1


def test_can_filters_must_pass_every_value_of_a_replys_data_bits(tmp_path: Path) -> None:
    """A python-can filter on a reply whose id carries data (mode, flags)
    must ignore those bits: one that pins them drops the motor's frames."""
    types = _types(tmp_path)

    def config(mask: int) -> Path:
        path = tmp_path / f"c{mask:x}.yaml"
        path.write_text(_config("unused", "  - {name: a, type: idf_drive, node_id: 1}\n",
                                f", options: {{can_filters: [{{can_id: 0x020001FD, can_mask: "
                                f"{mask:#x}, extended: true}}, {{can_id: 0, can_mask: 0x00FFFF00, "
                                f"extended: true}}]}}"), encoding="utf-8")
        return path

    from canplug.feasibility import check_system
    ok = load_system(config(0x1F00FFFF), types)  # type: ignore[arg-type]
    assert not [f for f in check_system(ok.system) if "(Fb)" in f.message]
    with pytest.raises(ConfigError, match=r"no filter lets wire id 0x20001FD \(whatever its data "
                                          r"bits 0xFF0000\) through.*can_mask: 0x1F00FFFF") as info:
        load_system(config(0x1FFFFFFF), types)  # type: ignore[arg-type]
    assert info.value.key_path == "bus.options.can_filters"
