"""A J1939-style device as data (issue 22: other 29-bit drives are tried
too): priority, PGN and source address in the id, said by the DBC where a
DBC can (``VFrameFormat`` ``J1939PG``: cantools' ``protocol == 'j1939'``)
and by the device type for the rest. The device's address is the source
address of what it sends (bits 7..0) and the destination of a PDU1 message
sent to it (bits 15..8); the host's own address is a device parameter
(``source_address``); the priority is data of the id: sent as the DBC's,
received whatever it is. Ids are checked with cantools' own J1939 helpers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can
import cantools.j1939 as j1939
import pytest

from canplug import CanSystem, FakeClock, load_config_text, load_device_types_file
from canplug.query_scheduler import QueryScheduler
from canplug.sim import simulate_system

DBC = '''VERSION ""

NS_ :

BS_:

BU_: Host Drive

BO_ 2364540158 EEC1: 8 Drive
 SG_ speed : 24|16@1+ (0.125,0) [0|8031.875] "rpm" Host

BO_ 2566844158 ET1: 8 Drive
 SG_ coolant : 0|8@1+ (1,-40) [-40|210] "degC" Host

BO_ 2565800190 Prop_A: 8 Host
 SG_ target : 0|16@1+ (0.125,0) [0|8031.875] "rpm" Drive,Host

BO_ 2565472510 Request: 3 Host
 SG_ pgn : 0|24@1+ (1,0) [0|262143] "" Drive

BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";
BA_DEF_DEF_ "VFrameFormat" "J1939PG";
BA_ "VFrameFormat" BO_ 2364540158 3;
BA_ "VFrameFormat" BO_ 2566844158 3;
BA_ "VFrameFormat" BO_ 2565800190 3;
BA_ "VFrameFormat" BO_ 2565472510 3;
'''

TYPE = '''name: j1939_drive
dbc: j1939_drive.dbc
parameters:
  source_address: {default: 0xF9, minimum: 0, maximum: 253}   # the host's own address
addressing: {scheme: field, lsb: 0, width: 8}       # what the device sends: its address the SA
message_addressing:                                  # PDU1 to the device: its address the DA
  Prop_A: {scheme: field, lsb: 8, width: 8}
  Request: {scheme: field, lsb: 8, width: 8}
id_fields:                                           # and the host's address the SA
  Prop_A: {sa: &host_sa {lsb: 0, width: 8, parameter: source_address}}
  Request: {sa: *host_sa}
received:
  Prop_A:                                            # its answer: SA the device, DA the host
    addressing: {scheme: field, lsb: 0, width: 8}
    id_fields: {da: {lsb: 8, width: 8, parameter: source_address}}
feedback:
  engine: {message: EEC1, kind: broadcast, period_ms: 10}
  answer: {message: Prop_A, kind: reply}
  temperature: {message: ET1, kind: query, request: Request, payload: {pgn: 0xFEEE},
                rate_hz: 5, timeout_ms: 20}
commands:
  speed: {message: Prop_A, reply: answer}
state_interfaces:
  velocity: {signal: speed, stream: engine}
  target_echo: {signal: target, scope: device}
  coolant: {signal: coolant, scope: device}
  priority: {signal: priority, scope: device, stream: engine}   # the DBC says it: J1939
command_interfaces:
  velocity: {signal: target}
sim: {velocity: velocity, values: {coolant: 85}}
'''


def _types(tmp_path: Path) -> dict[str, object]:
    (tmp_path / "j1939_drive.dbc").write_text(DBC, encoding="utf-8")
    (tmp_path / "j1939_drive.yaml").write_text(TYPE, encoding="utf-8")
    return {t.name: t for t in load_device_types_file(tmp_path / "j1939_drive.yaml")}


def _config(channel: str, extra: str = "") -> str:
    return (f"bus: {{interface: virtual, channel: {channel}, bitrate: 250000{extra}}}\n"
            "loop: {rate_hz: 100}\n"
            "devices:\n"
            "  - {name: engine, type: j1939_drive, node_id: 0x00, joint: e0}\n"
            "  - {name: pump, type: j1939_drive, node_id: 0x21, joint: e1}\n")


@pytest.fixture
def system(tmp_path: Path, channel: str) -> Iterator[tuple[CanSystem, can.BusABC]]:
    spec = load_config_text(_config(channel, ", parameters: {source_address: 0x2A}"))
    system = CanSystem(spec, _types(tmp_path), clock=FakeClock(), watchdog_thread=False)  # type: ignore[arg-type]
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    system.configure()
    try:
        yield system, peer
    finally:
        system.shutdown()
        peer.shutdown()


def test_ids_are_priority_pgn_and_addresses_as_cantools_j1939_packs_them(
        system: tuple[CanSystem, can.BusABC]) -> None:
    sys_, _ = system
    for device in sys_.devices:
        address = device.node_id
        routes = {(r.codec.name, r.free_mask != 0, r.wire_id): r for r in device.routes()}
        wire = {name: r.wire_id for (name, _, _), r in routes.items()}
        command = device.command_messages[0].route
        query = device.queries[0]
        # to the device (PDU1): DA its address, SA the host's, the DBC's priority sent
        sent = device.encode_command(device.command_messages[0], {"velocity": 1500.0})
        assert sent is not None
        assert j1939.frame_id_unpack(sent.arbitration_id) == j1939.FrameId(6, 0, 0, 0xEF, address,
                                                                             0x2A)
        assert int.from_bytes(sent.data[:2], "little") == 1500 * 8
        request = device.query_message(query)
        assert j1939.frame_id_unpack(request.arbitration_id) == j1939.FrameId(6, 0, 0, 0xEA,
                                                                                address, 0x2A)
        assert bytes(request.data) == (0xFEEE).to_bytes(3, "little")
        # from the device: its address the SA, any priority (bits 28..26 are data)
        assert wire["EEC1"] == 0x00F00400 | address
        answer = device.stream_named("answer").route
        assert answer is not command and answer.wire_id == 0x00EF2A00 | address
        assert all(r.free_mask == 0x1C00_0000 for r in (answer, device.stream_named("engine").route))
        assert wire["ET1"] == 0x00FEEE00 | address
        assert len(routes) == 5


def test_a_broadcast_is_the_devices_whatever_its_priority(system: tuple[CanSystem, can.BusABC]) -> None:
    sys_, peer = system
    bus = sys_.buses["can0"]
    for priority, rpm in ((3, 800.0), (6, 1200.0), (0, 950.5)):
        ident = j1939.frame_id_pack(priority, 0, 0, 0xF0, 0x04, 0x21)
        peer.send(can.Message(arbitration_id=ident, is_extended_id=True,
                              data=bytes(3) + round(rpm * 8).to_bytes(2, "little") + bytes(3)))
        sys_.read()
        assert sys_.get_state("e1/velocity") == rpm
        assert sys_.get_state("pump/priority") == priority
    assert sys_.get_state("e0/velocity") != sys_.get_state("e0/velocity")  # NaN: not its address
    # from another source address, or a PGN it does not send: unknown
    for ident in (j1939.frame_id_pack(3, 0, 0, 0xF0, 0x04, 0x22),
                  j1939.frame_id_pack(6, 0, 0, 0xFE, 0xEF, 0x21)):
        peer.send(can.Message(arbitration_id=ident, is_extended_id=True, data=bytes(8)))
    sys_.read()
    assert bus.counters.unknown_id == 2


def test_the_same_pgn_to_the_host_is_the_answer_and_to_another_host_is_not(
        system: tuple[CanSystem, can.BusABC]) -> None:
    sys_, peer = system
    for da, expected in ((0x2A, 1.0), (0x77, 1.0)):  # the second one is to another host
        peer.send(can.Message(arbitration_id=j1939.frame_id_pack(6, 0, 0, 0xEF, da, 0x21),
                              is_extended_id=True,
                              data=round(expected * 8).to_bytes(2, "little") + bytes(6)))
        sys_.read()
    assert sys_.get_state("pump/target_echo") == 1.0
    assert sys_.devices[1].stream_named("answer").rx == 1
    assert sys_.buses["can0"].counters.unknown_id == 1


def test_it_runs_simulated_from_dbc_and_yaml(tmp_path: Path, channel: str) -> None:
    types = _types(tmp_path)
    spec = load_config_text(_config(channel) + "simulate: true\n")
    clock = FakeClock()
    system = CanSystem(spec, types, clock=clock, watchdog_thread=False)  # type: ignore[arg-type]
    sim = simulate_system(system)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        system.configure()
        system.activate()
        queries = QueryScheduler(system)
        queries.start()
        for _ in range(100):
            clock.advance(0.01)
            sim.pump()
            system.read()
            queries.service()
            system.set_command("e0/velocity", 600.0)
            system.set_command("e1/velocity", 2400.0)
            system.write()
            sim.pump()
        frames = []
        while (msg := listener.recv(timeout=0)) is not None:
            frames.append(msg)
        snapshot = system.snapshot()
        for name, joint, rpm, address in (("engine", "e0", 600.0, 0x00), ("pump", "e1", 2400.0, 0x21)):
            assert snapshot["devices"][name]["health"] == "ok"
            assert system.get_state(f"{joint}/velocity") == pytest.approx(rpm, rel=0.02)
            assert system.get_state(f"{name}/coolant") == 85.0
            assert system.get_state(f"{name}/priority") == 3.0  # EEC1's, as the DBC has it
            mine = [j1939.frame_id_unpack(m.arbitration_id) for m in frames
                    if m.arbitration_id & 0xFF == address]
            assert {(f.priority, j1939.pgn_pack(0, 0, f.pdu_format, f.pdu_specific if
                     f.pdu_format >= 240 else 0)) for f in mine} >= {(3, 0xF004), (6, 0xFEEE)}
        assert sum(q["answered"] for q in queries.snapshot()["pump"].values()) >= 1
    finally:
        system.shutdown()
        sim.close()
        listener.shutdown()
