"""Real drives: per-message roles, float signals, faults from the DBC, the
budget by role, the address-space check, and the bundled ODrive plugin.

One test (or a few) per numbered finding of the "Real drives" issue:

1. float signals take their limits from the DBC, never the integer raw range,
   and are compiled (bit-exact with cantools);
2. roles are per message: a fire-and-forget command owes nothing, a device
   mixes broadcasts, queries and commands, actions are callable;
3. faults from the DBC's value tables, bit masks, several fault signals;
4. per-stream freshness: a joint's age is its own stream's;
5. the bus budget follows the roles and matches the measured load;
6. a device's wire ids must not collide with another device's address space.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canplug import (CanSystem, ConfigError, DeviceType, DeviceTypeSpec, FakeClock, Registry,
                     load_config_text)
from canplug.app import build_app
from canplug.codec import MessageCodec
from canplug.config import load_device_type_file

from conftest import EXAMPLES, drain

DATA = Path(__file__).resolve().parent / "data" / "floats"
VENDOR = DATA / "vendor_style.dbc"
ODRIVE2 = EXAMPLES / "odrive2.yaml"
TURN = 2 * math.pi


def _db() -> cantools.database.can.Database:
    db = cantools.database.load_file(VENDOR, strict=True)
    assert isinstance(db, cantools.database.can.Database)
    return db


# ---- 1. float signals --------------------------------------------------------------

@pytest.mark.parametrize("position", [-1.5, -1e6, -0.001, 3.25])
def test_an_unsigned_float_signal_takes_negative_values_as_cantools_does(position: float) -> None:
    """The vendor declares every float `@1+`: its limits were [0, 4294967295]
    and every negative setpoint went out as 0. Now the bytes equal cantools'
    strict encode, nothing clamped."""
    message = _db().get_message_by_name("Set_Input_Pos")
    codec = MessageCodec(message, {})
    values = {"Input_Pos": position, "Vel_FF": -1.25, "Torque_FF": 0.5}
    data, clamped = codec.encode(values)
    assert data == message.encode(values, strict=True)
    assert clamped == 0
    assert data[:4] == struct.pack("<f", position)
    assert codec.decode(data)["Input_Pos"] == pytest.approx(position, rel=1e-6)


def test_float_limits_come_from_the_dbc_or_the_float_range() -> None:
    db = _db()
    limits = MessageCodec(db.get_message_by_name("Set_Limits"), {}).signals
    assert (limits["Velocity_Limit"].minimum, limits["Velocity_Limit"].maximum) == (0.0, 100.0)
    data, clamped = MessageCodec(db.get_message_by_name("Set_Limits"), {}).encode(
        {"Velocity_Limit": -5.0, "Current_Limit": 70.0})
    assert clamped == 2 and struct.unpack("<ff", data) == (0.0, 60.0)
    free = MessageCodec(db.get_message_by_name("Set_Input_Vel"), {}).signals["Input_Vel"]
    assert free.minimum == -3.4028234663852886e38 and free.maximum == 3.4028234663852886e38
    # beyond the float32 range: clamped to its largest value, never an OverflowError
    data, clamped = MessageCodec(db.get_message_by_name("Set_Input_Vel"), {}).encode(
        {"Input_Vel": -1e300, "Input_Torque_FF": 0.0})
    assert clamped == 1 and struct.unpack("<f", data[:4])[0] == -3.4028234663852886e38


def test_float_messages_compile_to_the_fast_codec() -> None:
    for message in _db().messages:
        codec = MessageCodec(message, {})
        assert codec._fast, message.name  # no cantools fallback for floats


_FLOAT_MESSAGES = ["Set_Input_Pos", "Set_Input_Vel", "Set_Limits", "Mixed", "Get_Encoder_Estimates"]


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(_FLOAT_MESSAGES), data=st.data())
def test_float_codecs_are_bit_exact_with_cantools(name: str, data: st.DataObject) -> None:
    """Random payloads decode as cantools decodes them (NaN as NaN), and
    random in-range values encode to cantools' bytes (strict where in range)."""
    message = _db().get_message_by_name(name)
    codec = MessageCodec(message, {})
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    ours = codec.decode(payload)
    theirs = message.decode(payload, decode_choices=False)
    assert set(ours) == set(theirs)
    for key, value in theirs.items():
        assert (math.isnan(value) and math.isnan(ours[key])) or ours[key] == value, key
    values = {}
    for sig in message.signals:
        low = sig.minimum if sig.minimum is not None else -1e6
        high = sig.maximum if sig.maximum is not None else 1e6
        values[sig.name] = data.draw(st.floats(low, high, allow_nan=False))
    encoded, clamped = codec.encode(values)
    assert clamped == 0
    assert encoded == message.encode(values, strict=True), values


# ---- 2. roles per message -----------------------------------------------------------------

def _odrive_copy(tmp_path: Path, extra: str = "", devices: str | None = None) -> Path:
    text = ODRIVE2.read_text(encoding="utf-8").replace(
        "channel: canplug-odrive2", f"channel: roles-{tmp_path.name}")
    if devices is not None:
        start = text.index("devices:")
        end = text.index("controller:")
        text = text[:start] + devices + text[end:]
    path = tmp_path / "odrive2.yaml"
    path.write_text(text + extra, encoding="utf-8")
    return path


def test_odrive2_runs_ok_with_no_reply_owed(tmp_path: Path, registry: Registry) -> None:
    """Two drives at 1 kHz for 2 s: setpoints fire and forget (no missed
    replies, ever), broadcasts at their periods, queries answered; the joint's
    age is its encoder's, the heartbeat's is ~100 ms, each stream shown."""
    app = build_app(_odrive_copy(tmp_path), registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=2000)
        snapshot = app.snapshot()
    finally:
        app.stop()
    json.dumps(snapshot, allow_nan=False)  # valid JSON, always
    for name in ("axis0", "axis1"):
        device = snapshot["devices"][name]
        assert device["health"] == "ok", name
        assert device["missed"] == 0 and device["command_errors"] == 0, name
        streams = device["streams"]
        assert streams["encoder"]["rx"] == pytest.approx(200, abs=2)
        assert streams["heartbeat"]["rx"] == pytest.approx(20, abs=1)
        assert streams["encoder"]["age_s"] <= 0.010
        assert 0.0 <= streams["heartbeat"]["age_s"] <= 0.100
        assert {streams[q]["kind"] for q in ("torques", "power", "iq", "errors", "version")} == {"query"}
        queries = device["queries"]
        assert queries["torques"]["answered"] == queries["torques"]["sent"] >= 39
        assert queries["version"]["answered"] == 1 and device["firmware_minor"] == 6.0
        assert device["axis_state"] == 8.0  # closed-loop control: armed by on_activate
        assert device["fault"] is None
    for joint in ("hip", "knee"):
        state = snapshot["joints"][joint]
        # 4. the joint's age is the 100 Hz encoder's, not the stalest stream's
        assert state["age_s"] == state["ages_s"]["position"] <= 0.010
        assert state["ages_s"]["effort"] > state["age_s"]  # torques come by query at 20 Hz
    # tracking the sine (1 rad, 0.5 Hz) through rad <-> rev conversions
    hip = snapshot["joints"]["hip"]
    assert abs(hip["position"] - hip["command_position"]) < 0.15


def test_odrive_setpoint_on_the_wire_is_cantools_strict_bytes(tmp_path: Path, registry: Registry) -> None:
    path = _odrive_copy(tmp_path)
    app = build_app(path, registry, clock=FakeClock())
    channel = app.spec.bus_specs[0].channel
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    app.start()
    try:
        drain(listener)
        app.system.set_command("knee/position", -1.2)  # rad
        app.system.set_command("knee/velocity", -0.3)
        app.system.write()
        sent = [m for m in drain(listener) if m.arbitration_id == (1 << 5 | 0x0C)]
    finally:
        app.stop()
        listener.shutdown()
    db = cantools.database.load_file(Path(__file__).parent.parent / "plugins" / "canplug_odrive" / "odrive_cansimple.dbc")
    expected = db.get_message_by_name("Set_Input_Pos").encode(
        {"Input_Pos": -1.2 / TURN, "Vel_FF": -0.3 / TURN, "Torque_FF": 0.0}, strict=True)
    assert [bytes(m.data) for m in sent] == [expected]
    assert struct.unpack("<f", expected[:4])[0] < 0


def test_a_command_without_reply_owes_nothing(registry: Registry, channel: str) -> None:
    """No feedback at all for 100 cycles: the setpoints go out, nobody counts
    a missed reply (the device goes stale by its broadcasts' age alone)."""
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: a, type: odrive_torque, node_id: 3, joint: j}\n")
    clock = FakeClock()
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    try:
        system.set_command("j/effort", 0.5)
        for _ in range(100):
            system.read()
            system.write()
            clock.advance(0.001)
        device = system.device("a")
        assert device.tx == 100 and device.missed == 0 and not device.awaiting_reply
    finally:
        system.shutdown()


def test_actions_are_callable(registry: Registry, channel: str, listener_bus: can.BusABC) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: a, type: odrive_position, node_id: 2, joint: j}\n")
    system = CanSystem(load_config_text(text), registry.device_types, clock=FakeClock(),
                       watchdog_thread=False)
    system.configure()
    try:
        result = system.act("a", "clear_errors")  # while inactive, too
        assert (result.sent, result.failed) == (1, 0)
        result = system.act("a", "set_zero")
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(listener_bus)]
        assert frames == [(2 << 5 | 0x18, b"\x00"), (2 << 5 | 0x19, struct.pack("<f", 0.0) + bytes(4))]
        with pytest.raises(KeyError, match="no action 'warp'; known: .*'clear_errors'"):
            system.act("a", "warp")
        with pytest.raises(KeyError, match="no device 'b'"):
            system.act("b", "idle")
    finally:
        system.shutdown()


def test_lifecycle_sends_the_actions_it_names(registry: Registry, channel: str,
                                              listener_bus: can.BusABC) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: a, type: odrive_velocity, node_id: 1, joint: j}\n")
    system = CanSystem(load_config_text(text), registry.device_types, clock=FakeClock(),
                       watchdog_thread=False)
    system.configure()
    system.activate()
    activated = [(m.arbitration_id, bytes(m.data)) for m in drain(listener_bus)]
    system.shutdown()
    deactivated = [(m.arbitration_id, bytes(m.data)) for m in drain(listener_bus)]
    mode = struct.pack("<II", 2, 1)  # velocity control, passthrough
    assert activated == [(1 << 5 | 0x0B, mode), (1 << 5 | 0x07, struct.pack("<I", 8) + bytes(4))]
    assert deactivated == [(1 << 5 | 0x07, struct.pack("<I", 1) + bytes(4))]


def test_the_old_schema_is_refused_with_where_each_key_went(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'special_frames' -> 'actions' with a raw payload"):
        DeviceTypeSpec.model_validate({"name": "x", "dbc": "x.dbc", "pattern": "broadcast",
                                       "special_frames": {"a": "00"}})


# ---- 3. faults from the DBC -------------------------------------------------------------

def test_bitmask_faults_are_named_bit_by_bit_from_the_value_table(tmp_path: Path,
                                                                  registry: Registry) -> None:
    """An injected axis error of two bits (wider than a byte) disarms the
    simulated drive; the heartbeat's bit mask is named bit by bit from the
    DBC's VAL_ table, and the error register read by query too."""
    bits = 0x1000 | 0x2000 | (1 << 7)  # current limit, motor over temperature, an unnamed bit
    path = _odrive_copy(tmp_path, devices=(
        "devices:\n  - {name: axis0, type: odrive_position, node_id: 0, joint: hip}\n"
        f"  - {{name: axis1, type: odrive_position, node_id: 1, joint: knee, "
        f"sim: {{fault: [[0.3, {bits}]]}}}}\n"))
    app = build_app(path, registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=1200)
        snapshot = app.snapshot()
    finally:
        app.stop()
    axis1 = snapshot["devices"]["axis1"]
    assert axis1["fault_signals"]["axis"]["active"] == ["bit 7", "CURRENT_LIMIT_VIOLATION",
                                                        "MOTOR_OVER_TEMP"]
    assert axis1["fault_signals"]["active"]["active"] == ["bit 7", "CURRENT_LIMIT_VIOLATION",
                                                          "MOTOR_OVER_TEMP"]
    assert axis1["fault"].startswith("bit 7, CURRENT_LIMIT_VIOLATION, MOTOR_OVER_TEMP")
    assert axis1["faults"] >= 2  # the heartbeat's and the error register's
    assert axis1["axis_state"] == 1.0  # the drive disarmed itself
    assert snapshot["devices"]["axis0"]["fault"] is None


# ---- 5. the budget follows the roles ---------------------------------------------------

BUNDLED = {"arm4.yaml": 2.0, "quadruped.yaml": 2.0, "single_actuator.yaml": 2.0, "odrive2.yaml": 2.0,
           # its m2 is unplugged from 1 s on by design: measured before that
           "faults.yaml": 0.95}


@pytest.mark.parametrize(("example", "seconds"), BUNDLED.items())
def test_budget_is_within_ten_percent_of_the_measured_load(example: str, seconds: float,
                                                           tmp_path: Path, registry: Registry) -> None:
    text = (EXAMPLES / example).read_text(encoding="utf-8")
    text = text.replace("channel: canplug-", f"channel: budget-{tmp_path.name}-")
    path = tmp_path / example
    path.write_text(text, encoding="utf-8")
    app = build_app(path, registry, clock=FakeClock())
    app.start()
    try:
        app.loop.run(cycles=round(seconds * app.loop.rate_hz))  # every periodic flow many times
        snapshot = app.snapshot()
    finally:
        app.stop()
    for budget in app.budgets:
        measured = snapshot["buses"][budget.bus]["load_percent_measured"]
        assert measured == pytest.approx(budget.load_percent_nominal, rel=0.10), (budget.bus, measured)


# ---- 6. address spaces --------------------------------------------------------------------

def test_a_message_left_on_another_addressing_is_refused(registry: Registry) -> None:
    """Node 1's position setpoints on `offset` land on node 0's
    Set_Input_Vel id (0x0D) under `shift`: refused, naming both."""
    base = registry.device_types["odrive_position"]
    spec = base.spec.model_copy(update={
        "name": "odrive_mixed",
        "message_addressing": {"Set_Input_Pos": base.spec.addressing.model_copy(  # type: ignore[union-attr]
            update={"scheme": "offset", "shift": None})}})
    mixed = type(base)(spec)
    text = ("devices:\n  - {name: axis0, type: odrive_mixed, node_id: 0}\n"
            "  - {name: axis1, type: odrive_mixed, node_id: 1}\n")
    with pytest.raises(ConfigError) as info:
        CanSystem(load_config_text(text), {"odrive_mixed": mixed})
    message = str(info.value)
    assert "wire id 0xD of device 'axis1' (message Set_Input_Pos)" in message
    assert "device 'axis0''s message Set_Input_Vel at its node id 0" in message
    assert info.value.key_path == "devices[1].node_id"
    # alone on its bus, the same device at node 1 is heard: its ids are its own
    CanSystem(load_config_text("devices:\n  - {name: axis1, type: odrive_mixed, node_id: 1}\n"),
              {"odrive_mixed": mixed})


def test_an_unused_message_of_the_dbc_counts_in_the_address_space(registry: Registry,
                                                                    tmp_path: Path) -> None:
    """The device type uses only some DBC messages; another device's used id
    on one of the others is still a collision (its firmware listens there)."""
    base = registry.device_types["odrive_torque"]
    text = ("devices:\n  - {name: t0, type: odrive_torque, node_id: 0}\n"
            "  - {name: s, type: single, node_id: 0x0D}\n")
    (tmp_path / "single.dbc").write_text(
        'VERSION ""\nBS_:\nBU_: A\nBO_ 0 Solo: 8 A\n SG_ x : 0|8@1+ (1,0) [0|0] "" A\n',
        encoding="utf-8")
    single = DeviceType(DeviceTypeSpec.model_validate({
        "name": "single", "dbc": tmp_path / "single.dbc", "addressing": {"scheme": "offset"},
        "feedback": {"solo": {"message": "Solo", "kind": "broadcast", "period_ms": 10}},
        "state_interfaces": {"x": {"signal": "x", "scope": "device"}}}))
    with pytest.raises(ConfigError) as info:
        CanSystem(load_config_text(text), {"odrive_torque": base, "single": single})
    assert "Set_Input_Vel at its node id 0 (a message of its DBC the device type does not use)" in \
        str(info.value)


def test_yaml_device_type_with_floats_and_bitmask(tmp_path: Path, registry: Registry) -> None:
    """A pure-YAML type over the vendor-style DBC: a broadcast encoder, a
    fire-and-forget command, a bit-mask fault from VAL_."""
    (tmp_path / "drive.yaml").write_text(f"""
name: drive
dbc: {VENDOR}
addressing: {{scheme: shift, shift: 5}}
feedback:
  heartbeat: {{message: Heartbeat, kind: broadcast}}
  encoder: {{message: Get_Encoder_Estimates, kind: broadcast}}
commands:
  setpoint: {{message: Set_Input_Pos}}
state_interfaces:
  position: {{signal: Pos_Estimate}}
command_interfaces:
  position: {{signal: Input_Pos}}
faults:
  axis: {{signal: Axis_Error, kind: bitmask}}
""", encoding="utf-8")
    device_type = load_device_type_file(tmp_path / "drive.yaml")
    system = CanSystem(load_config_text("devices:\n  - {name: d, type: drive, node_id: 2}\n"),
                       {"drive": device_type})
    device = system.device("d")
    assert [(s.name, s.kind, s.period_ns) for s in device.streams] == [
        ("heartbeat", "broadcast", 100_000_000), ("encoder", "broadcast", 10_000_000)]
    assert device.fault_monitors[0].names[4096] == "CURRENT_LIMIT_VIOLATION"
    assert device.command_messages[0].reply is None


# ---- canplug act ------------------------------------------------------------------------

def test_canplug_act_sends_one_action_and_nothing_else(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from canplug.cli import main

    path = _odrive_copy(tmp_path)
    channel = f"roles-{tmp_path.name}"
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        status = main(["act", str(path), "axis1", "set_zero"])
        out, err = capsys.readouterr()
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(listener)]
    finally:
        listener.shutdown()
    assert (status, err) == (0, "")
    assert out == "axis1: sent set_zero on wire id 0x39 (Set_Absolute_Position), payload 0000000000000000\n"
    assert frames == [(1 << 5 | 0x19, bytes(8))]  # no enable, no exit frame: only the action


@pytest.mark.parametrize(("device", "action", "says"), [
    ("axis0", "warp", "device 'axis0' has no action 'warp'; known: ['clear_errors', "),
    ("axis9", "idle", "no device 'axis9'; known: ['axis0', 'axis1']"),
])
def test_canplug_act_names_what_is_known(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                         device: str, action: str, says: str) -> None:
    from canplug.cli import main

    path = _odrive_copy(tmp_path)
    status = main(["act", str(path), device, action])
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    assert err.startswith(f"error: {path}: {says}") and err.count("\n") == 1
