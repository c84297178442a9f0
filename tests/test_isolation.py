"""One fault, one place: what a plugin's code, a hostile frame or a failing
thread does costs its own device (or its own frame), never the others, and
is counted and shown. Shutdown sends every exit frame it can whatever one
device does.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path

import can
import pytest

from canplug import (CanSystem, ConfigError, DeviceType, FakeClock, Registry, ReturnType,
                     load_config_text, load_plugins)
from canplug.config import load_device_type_file
from canplug.plugins import Registry as _Registry

from conftest import drain

DATA = Path(__file__).resolve().parent / "data" / "floats"
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")


class FaultyConversions(DeviceType):
    """An MIT actuator whose plugin code misbehaves on demand."""

    mode = "ok"

    def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
        if self.mode == "raise":
            return {"position": values["position"] / 0.0}
        if self.mode == "inf":
            return {**values, "position": math.inf}
        if self.mode == "unknown":
            return {**values, "torque": 1.0}
        return values

    def convert_feedback(self, values: Mapping[str, float]) -> Mapping[str, float]:
        if self.mode == "raise":
            raise RuntimeError("feedback conversion bug")
        if self.mode == "inf":
            return {**values, "position": math.inf}
        return values


@pytest.fixture
def two_types(registry: Registry) -> dict[str, DeviceType]:
    base = registry.device_types["cubemars_ak80_9"]
    faulty = FaultyConversions(base.spec.model_copy(update={"name": "faulty"}))
    return {"cubemars_ak80_9": base, "faulty": faulty}


@pytest.fixture
def mixed(two_types: dict[str, DeviceType], channel: str, clock: FakeClock) -> Iterator[CanSystem]:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: good, type: cubemars_ak80_9, node_id: 1}\n"
            "  - {name: bad, type: faulty, node_id: 2}\n")
    system = CanSystem(load_config_text(text), two_types, clock=clock, watchdog_thread=False)
    system.configure()
    system.activate()
    system.set_command("good/position", 0.5)
    system.set_command("bad/position", 0.5)
    yield system
    system.shutdown()


@pytest.mark.parametrize(("mode", "reason"), [
    ("raise", "ZeroDivisionError: float division by zero"),
    ("inf", "returned inf for 'position', expected a finite number"),
    ("unknown", "returned 'torque', not a command interface of mit"),
])
def test_a_failing_convert_command_costs_only_its_device(
        mixed: CanSystem, two_types: dict[str, DeviceType], listener_bus: can.BusABC,
        mode: str, reason: str) -> None:
    drain(listener_bus)
    two_types["faulty"].mode = mode  # type: ignore[attr-defined]
    for _ in range(3):
        assert mixed.write() is ReturnType.ERROR  # said, every cycle it happens
        assert [m.arbitration_id for m in drain(listener_bus)] == [1]  # the good device's command
    bad = mixed.snapshot()["devices"]["bad"]
    assert bad["command_errors"] == 3 and reason in bad["last_error"]
    assert bad["tx"] == 0
    two_types["faulty"].mode = "ok"
    assert mixed.write() is ReturnType.OK
    assert [m.arbitration_id for m in drain(listener_bus)] == [1, 2]


def _reply(system: CanSystem, device: str, position: float) -> can.Message:
    route = system.device(device).feedback_route
    assert route is not None
    data, _ = route.codec.encode({"driver_id": float(system.device(device).node_id),
                                  "position": position, "velocity": 0.0, "torque": 0.0,
                                  "temperature": 30.0, "error_code": 0.0})
    return can.Message(arbitration_id=0, is_extended_id=False, data=data)


@pytest.mark.parametrize("mode", ["raise", "inf"])
def test_a_failing_convert_feedback_costs_only_its_device_that_frame(
        mixed: CanSystem, two_types: dict[str, DeviceType], listener_bus: can.BusABC,
        mode: str) -> None:
    two_types["faulty"].mode = mode  # type: ignore[attr-defined]
    listener_bus.send(_reply(mixed, "bad", 1.0))
    listener_bus.send(_reply(mixed, "good", 1.0))
    assert mixed.read() is ReturnType.OK
    counters = mixed.buses["can0"].counters
    assert (counters.decoded, counters.dispatch_errors, counters.malformed) == (1, 1, 0)
    bad = mixed.device("bad")
    assert (bad.feedback_errors, bad.rx, bad.stamp_ns) == (1, 0, None)
    assert math.isnan(mixed.get_state("bad/position"))  # nothing of that frame was taken
    assert mixed.get_state("good/position") == pytest.approx(1.0, abs=1e-3)


# ---- hostile feedback values --------------------------------------------------------

@pytest.fixture
def drive(tmp_path: Path, channel: str, clock: FakeClock) -> Iterator[CanSystem]:
    """A pure-YAML drive over float32 feedback (vendor style)."""
    (tmp_path / "drive.yaml").write_text(f"""
name: drive
dbc: {DATA / 'vendor_style.dbc'}
addressing: {{scheme: shift, shift: 5}}
feedback:
  encoder: {{message: Get_Encoder_Estimates, kind: broadcast}}
  status: {{message: Status, kind: broadcast, period_ms: 100}}
state_interfaces:
  position: {{signal: Pos_Estimate}}
  velocity: {{signal: Vel_Estimate}}
  temperature: {{signal: Temperature, scope: device}}
policy: {{recover_after: 1}}
""", encoding="utf-8")
    device_type = load_device_type_file(tmp_path / "drive.yaml")
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: d, type: drive, node_id: 1, joint: j}\n")
    system = CanSystem(load_config_text(text), {"drive": device_type}, clock=clock,
                       watchdog_thread=False)
    system.configure()
    yield system
    system.shutdown()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_feedback_is_malformed_and_refreshes_nothing(
        drive: CanSystem, listener_bus: can.BusABC, clock: FakeClock, value: float) -> None:
    encoder = 1 << 5 | 9
    listener_bus.send(can.Message(arbitration_id=encoder, is_extended_id=False,
                                  data=struct.pack("<ff", 1.0, 0.5)))
    drive.read()
    first = drive.device("d").stream_named("encoder").freshness.stamp_ns
    clock.advance(0.005)
    listener_bus.send(can.Message(arbitration_id=encoder, is_extended_id=False,
                                  data=struct.pack("<ff", value, 0.5)))
    drive.read()
    device = drive.device("d")
    assert device.malformed == 1 and drive.buses["can0"].counters.malformed == 1
    assert device.stream_named("encoder").freshness.stamp_ns == first  # freshness untouched
    assert drive.get_state("j/position") == 1.0  # the good frame's, kept
    json.dumps(drive.snapshot(), allow_nan=False)  # still valid JSON


def test_out_of_range_feedback_is_counted_and_follows_its_policy(
        drive: CanSystem, listener_bus: can.BusABC, tmp_path: Path, channel: str) -> None:
    status = 1 << 5 | 3
    listener_bus.send(can.Message(arbitration_id=status, is_extended_id=False,
                                  data=bytes([200, 1])))  # 160 °C: beyond the DBC's [-40|125]
    drive.read()
    device = drive.device("d")
    assert (device.out_of_range_rx, device.malformed) == (1, 0)  # default: accept, counted
    assert drive.get_state("d/temperature") == 160.0
    # policy reject: the same frame is malformed
    text = (tmp_path / "drive.yaml").read_text(encoding="utf-8").replace(
        "policy: {recover_after: 1}", "policy: {recover_after: 1, feedback_out_of_range: reject}")
    (tmp_path / "strict.yaml").write_text(text.replace("name: drive", "name: strict"), encoding="utf-8")
    strict = CanSystem(load_config_text(
        f"bus: {{interface: virtual, channel: {channel}-s}}\n"
        "devices:\n  - {name: d, type: strict, node_id: 1}\n"),
        {"strict": load_device_type_file(tmp_path / "strict.yaml")}, clock=FakeClock())
    sender = can.Bus(interface="virtual", channel=f"{channel}-s", receive_own_messages=False)
    strict.configure()
    try:
        sender.send(can.Message(arbitration_id=status, is_extended_id=False, data=bytes([200, 1])))
        strict.read()
        device = strict.device("d")
        assert (device.out_of_range_rx, device.malformed, device.rx) == (1, 1, 0)
        assert math.isnan(strict.get_state("d/temperature"))
    finally:
        strict.shutdown()
        sender.shutdown()


def test_a_reply_stamped_an_hour_ahead_does_not_make_its_device_lost(
        mixed: CanSystem, listener_bus: can.BusABC, clock: FakeClock, channel: str) -> None:
    stamped = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                      preserve_timestamps=True)
    try:
        now = 1_000_000.0
        future = _reply(mixed, "good", 0.1)
        future.timestamp = now + 3600.0
        stamped.send(future)
        for k in range(1, 6):
            msg = _reply(mixed, "good", 0.1 * k)
            msg.timestamp = now + 0.001 * k
            stamped.send(msg)
            mixed.read()
            clock.advance(0.001)
        good = mixed.device("good")
        coalesced = mixed.buses["can0"].counters.coalesced  # the first read found two of them
        assert (good.rx + coalesced, good.out_of_order) == (6, 0)
        assert good.timestamp_steps == 1 - coalesced
        assert mixed.snapshot()["devices"]["good"]["health"] == "ok"
        assert mixed.get_state("good/position") == pytest.approx(0.5, abs=1e-3)
    finally:
        stamped.shutdown()


# ---- shutdown whatever one device does ------------------------------------------------

def test_a_device_whose_exit_frames_fail_costs_only_its_own(
        mixed: CanSystem, listener_bus: can.BusABC) -> None:
    def broken(event: str, owe_ns: int | None = None) -> list[can.Message]:
        raise AttributeError("plugin bug at deactivate")

    mixed.device("good").lifecycle_messages = broken  # type: ignore[method-assign, assignment]
    drain(listener_bus)
    assert mixed.shutdown() is ReturnType.OK  # the frames it could build went out
    assert [(m.arbitration_id, bytes(m.data)) for m in drain(listener_bus)] == [(2, EXIT)]
    assert any("plugin bug at deactivate" in e for e in mixed.shutdown_errors)
    assert mixed.buses["can0"].raw is None  # and the bus is closed


def test_an_action_payload_override_that_raises_is_refused_at_check(registry: Registry) -> None:
    class Broken(DeviceType):
        def action_payload(self, action: str, node_id: int, default: bytes) -> bytes:
            raise ZeroDivisionError("node table")

    base = registry.device_types["cubemars_ak80_9"]
    broken = Broken(base.spec.model_copy(update={"name": "broken"}))
    with pytest.raises(ConfigError, match=r"devices\[0\]\.type: device type 'broken': actions\."
                                          r"enter_motor_mode: action_payload\('enter_motor_mode', 1\) "
                                          r"raised ZeroDivisionError"):
        CanSystem(load_config_text("devices:\n  - {name: a, type: broken, node_id: 1}\n"),
                  {"broken": broken})


def test_a_failing_watchdog_thread_is_reported_by_write(registry: Registry, channel: str) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "tx: {command_timeout_ms: 4}\n"
            "devices:\n  - {name: m, type: cubemars_ak80_9, node_id: 1}\n")
    system = CanSystem(load_config_text(text), registry.device_types)
    checked = threading.Event()

    def failing_check() -> bool:
        checked.set()
        raise RuntimeError("watchdog check bug")

    system.check_watchdog = failing_check  # type: ignore[method-assign]
    system.configure()
    system.activate()
    try:
        assert checked.wait(10.0)  # a safety net, not a timing: it runs every 1 ms
        thread = system.watchdog._thread
        assert thread is not None
        while thread.failures == 0:
            checked.clear()
            assert checked.wait(10.0)
        assert system.write() is ReturnType.ERROR
        watchdog = system.snapshot()["watchdog"]["thread"]
        assert watchdog["failures"] >= 1 and "watchdog check bug" in watchdog["failure"]
    finally:
        system.shutdown()


# ---- interface names -------------------------------------------------------------------

def test_a_device_interface_may_not_shadow_a_joint_interface(registry: Registry) -> None:
    """Device ``p``'s device-scope temperature is ``p/temperature``; so is the
    joint-scope temperature of joint ``p``: each would hide the other."""
    base = registry.device_types["cubemars_ak80_9"]
    joint_temp = base.spec.model_copy(update={
        "name": "joint_temp",
        "state_interfaces": {**base.spec.state_interfaces,
                             "temperature": base.spec.state_interfaces["temperature"].model_copy(
                                 update={"scope": "joint"})}})
    types = {"cubemars_ak80_9": base, "joint_temp": DeviceType(joint_temp)}
    text = ("devices:\n  - {name: p, type: cubemars_ak80_9, node_id: 1, joint: q}\n"
            "  - {name: m, type: joint_temp, node_id: 2, joint: p}\n")
    with pytest.raises(ConfigError) as info:
        CanSystem(load_config_text(text), types)
    assert "state interface 'p/temperature' of device 'm' is also one of device 'p'" in str(info.value)
    assert info.value.key_path == "devices[1].joint"


# ---- plugins cannot end the command -------------------------------------------------------

def _load(tmp_path: Path, source: str) -> _Registry:
    from importlib.metadata import EntryPoint

    (tmp_path / "rogue_plugin.py").write_text(source, encoding="utf-8")
    import sys
    sys.path.insert(0, str(tmp_path))
    try:
        return load_plugins(discovered=[EntryPoint(name="rogue", value="rogue_plugin",
                                                   group="canplug")])
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("rogue_plugin", None)


@pytest.mark.parametrize(("source", "error"), [
    ("import sys\nsys.exit(0)\n", "import of 'rogue_plugin' failed: SystemExit: 0"),
    ("raise KeyboardInterrupt\n", "import of 'rogue_plugin' failed: KeyboardInterrupt: (no message)"),
    ("from canplug import hookimpl\n@hookimpl\ndef canplug_device_types():\n    raise SystemExit(3)\n",
     "canplug_device_types raised SystemExit: 3"),
    ("from canplug import hookimpl\n@hookimpl\ndef canplug_device_types():\n"
     "    raise KeyboardInterrupt\n", "canplug_device_types raised KeyboardInterrupt: (no message)"),
    ("from canplug import hookimpl\n@hookimpl\ndef canplug_sim_models():\n    return {'actuator': print}\n",
     "canplug_sim_models: 'actuator' is one of canplug's own simulator models"),
])
def test_a_plugin_that_ends_or_breaks_loading_is_a_broken_plugin(tmp_path: Path, source: str,
                                                                 error: str) -> None:
    registry = _load(tmp_path, source)
    assert [f.error for f in registry.failures] == [error]


def test_what_a_plugin_prints_while_loading_stays_off_stdout(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    registry = _load(tmp_path, "print('hello from a plugin')\nfrom canplug import hookimpl\n"
                               "@hookimpl\ndef canplug_device_types():\n    print('listing')\n"
                               "    return []\n")
    assert registry.failures == []
    assert capsys.readouterr().out == ""
    assert registry.warnings == ["plugin 'rogue' printed: hello from a plugin",
                                 "plugin 'rogue' printed: listing"]


# ---- activation and shutdown bounds ------------------------------------------------------

def test_an_activation_that_fails_part_way_still_deactivates(registry: Registry, channel: str,
                                                            listener_bus: can.BusABC) -> None:
    """The first enable frame is refused by a driver that raises: the system is
    active all the same, so shutdown sends every device's exit frame."""
    sends = {"n": 0}

    class FirstSendRaises(can.BusABC):  # type: ignore[misc]
        def __init__(self, inner: can.BusABC) -> None:
            self._inner = inner
            super().__init__(channel=None)

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            sends["n"] += 1
            if sends["n"] == 1:
                raise RuntimeError("USB hiccup")
            self._inner.send(msg, timeout)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return self._inner._recv_internal(timeout)

        def shutdown(self) -> None:
            self._inner.shutdown()
            super().shutdown()

    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: a, type: cubemars_ak80_9, node_id: 1}\n"
            "  - {name: b, type: cubemars_ak80_9, node_id: 2}\n")
    system = CanSystem(load_config_text(text), registry.device_types, clock=FakeClock(),
                       watchdog_thread=False,
                       bus_factory=lambda spec: FirstSendRaises(can.Bus(interface="virtual",
                                                                        channel=spec.channel)))
    system.configure()
    assert system.activate() is ReturnType.ERROR
    assert system.lifecycle.value == "active"
    drain(listener_bus)
    system.shutdown()
    assert sorted(m.arbitration_id for m in drain(listener_bus) if bytes(m.data) == EXIT) == [1, 2]


def test_deactivation_is_bounded_in_time(registry: Registry, channel: str,
                                         listener_bus: can.BusABC) -> None:
    """Exit frames paced 10 ms apart, a bound of 15 ms: two go out, the rest are
    skipped (counted), and the system is inactive and its bus closed."""
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "tx: {inter_frame_delay_us: 10000}\n"
            "devices:\n" + "".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}\n"
                                   for i in range(1, 5)))
    clock = FakeClock()
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    drain(listener_bus)
    clock.advance(1.0)
    assert system.shutdown(timeout_s=0.015) is ReturnType.ERROR
    assert [m.arbitration_id for m in drain(listener_bus)] == [1, 2]
    assert system.executors["can0"].frames_skipped == 2
    assert system.lifecycle.value == "finalized"


def test_a_real_interrupt_while_plugins_load_is_not_a_broken_plugin(tmp_path: Path) -> None:
    class FromAHandler(KeyboardInterrupt):
        """What a signal handler raises (the CLI's is such a subclass)."""

    import builtins
    builtins.canplug_test_interrupt = FromAHandler  # type: ignore[attr-defined]
    try:
        with pytest.raises(FromAHandler):
            _load(tmp_path, "import builtins\nraise builtins.canplug_test_interrupt()\n")
    finally:
        del builtins.canplug_test_interrupt  # type: ignore[attr-defined]


# ---- one read()'s receive budget, shared ---------------------------------------------------

def test_a_backlog_on_one_bus_does_not_starve_another(registry: Registry, channel: str,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """Two buses: 5,000 frames queued on the first, one reply on the second;
    each read() takes at most 200 frames from a bus, in turns: the second
    bus's reply is taken by the first read(). A bus whose reads keep ending
    with frames queued is marked behind (in the snapshot), logged once."""
    import logging

    text = ("buses:\n"
            f"  - {{name: a, channel: {channel}-a}}\n  - {{name: b, channel: {channel}-b}}\n"
            "rx: {max_frames_per_read: 200}\n"
            "devices:\n  - {name: ma, type: cubemars_ak80_9, node_id: 1, bus: a}\n"
            "  - {name: mb, type: cubemars_ak80_9, node_id: 1, bus: b}\n")
    system = CanSystem(load_config_text(text), registry.device_types, clock=FakeClock(),
                       watchdog_thread=False)
    noise = can.Bus(interface="virtual", channel=f"{channel}-a", receive_own_messages=False)
    other = can.Bus(interface="virtual", channel=f"{channel}-b", receive_own_messages=False)
    system.configure()
    try:
        for i in range(5000):
            noise.send(can.Message(arbitration_id=0x500 + i % 16, is_extended_id=False, data=bytes(8)))
        other.send(_reply(system, "mb", 0.25))
        system.read()
        assert system.get_state("mb/position") == pytest.approx(0.25, abs=1e-3)
        assert system.buses["a"].counters.rx == 200 and not system.buses["a"].drained
        with caplog.at_level(logging.WARNING, logger="canplug.system"):
            for _ in range(24):
                system.read()
            assert not system.rx_behind["a"]  # 25 reads: not yet
            for _ in range(100):
                noise.send(can.Message(arbitration_id=0x501, is_extended_id=False, data=bytes(8)))
                for _ in range(200):
                    noise.send(can.Message(arbitration_id=0x502, is_extended_id=False, data=bytes(8)))
                system.read()
        assert system.snapshot()["buses"]["a"]["rx_behind"] is True
        assert system.snapshot()["buses"]["b"]["rx_behind"] is False
        assert [r.getMessage() for r in caplog.records].count(
            "bus a: 100 reads in a row ended with frames still queued (a backlog): raise "
            "rx.time_budget_us or rx.max_frames_per_read, or lower the traffic") == 1
    finally:
        system.shutdown()
        noise.shutdown()
        other.shutdown()
