"""A probe device type for the oracle suite, written as a new user would
write a plugin for an RMD-X-like drive (issue 18, items 3 and 5): commands
and query requests multiplexed on one host id (``0x140 + node``), the
command reply and the query answers multiplexed on one drive id (``0x240 +
node``), a bit-mask fault inside one multiplexer branch, and a scaled fault
code whose DBC value table is keyed by raw values. Its simulator model
(``probe_rmd``) answers as the drive does, through the host device's routes.
"""

from __future__ import annotations

import math
from pathlib import Path

import can

from canplug import (AddressingSpec, CommandInterfaceSpec, CommandSpec, Device, DeviceType,
                     DeviceTypeSpec, FaultSpec, FeedbackSpec, StateInterfaceSpec)
from canplug.bus import route_key
from canplug.config_schema import SimSpec
from canplug.sim.scripted import fault_code_at, silent_at

__all__ = ["probe_rmd", "ProbeRmdSim", "probe_sensor", "ProbeSensorSim", "TORQUE", "STATUS",
           "ERRORS"]

DBC = Path(__file__).resolve().parent / "probe_rmd.dbc"
SENSOR_DBC = Path(__file__).resolve().parent / "probe_sensor.dbc"
TORQUE, STATUS, ERRORS = 161, 156, 154  # the command bytes 0xA1, 0x9C, 0x9A


def _device(signal: str, stream: str) -> StateInterfaceSpec:
    return StateInterfaceSpec(signal=signal, scope="device", stream=stream)


def probe_rmd(*, scaled_code: bool = False) -> DeviceType:
    """The probe type ``probe_rmd``; ``scaled_code`` adds the fault ``motor``
    on the scaled code ``motor_code`` (issue 18, item 5)."""
    faults = {"error": FaultSpec(signal="error_state", kind="bitmask", stream="errors")}
    if scaled_code:
        faults["motor"] = FaultSpec(signal="motor_code", kind="code", stream="errors")
    return DeviceType(DeviceTypeSpec(
        name="probe_rmd",
        description="RMD-X-like drive (oracle probe): replies and query answers on one id",
        dbc=DBC,
        addressing=AddressingSpec(scheme="offset"),
        feedback={
            "reply": FeedbackSpec(message="RMD_Reply", kind="reply", match={"cmd": TORQUE}),
            "status": FeedbackSpec(message="RMD_Reply", kind="query", match={"cmd": STATUS},
                                   request="RMD_Command", payload={"cmd": STATUS},
                                   rate_hz=100.0, timeout_ms=5.0, retries=1),
            "errors": FeedbackSpec(message="RMD_Reply", kind="query", match={"cmd": ERRORS},
                                   request="RMD_Command", payload={"cmd": ERRORS},
                                   rate_hz=50.0, timeout_ms=5.0, retries=1),
        },
        commands={"torque": CommandSpec(message="RMD_Command", signals={"cmd": TORQUE},
                                        reply="reply")},
        state_interfaces={
            "effort": StateInterfaceSpec(signal="iq", stream="reply"),
            "velocity": StateInterfaceSpec(signal="speed", stream="reply"),
            "position": StateInterfaceSpec(signal="angle", stream="reply"),
            "temperature": _device("temperature", "reply"),
            "board_temperature": _device("board_temperature", "status"),
            "voltage": _device("voltage", "status"),
        },
        command_interfaces={"effort": CommandInterfaceSpec(signal="iq_target", default=0.0)},
        faults=faults,
        sim_model="probe_rmd",
    ))


class ProbeRmdSim:
    """The simulated drive: answers a torque command with its reply, a status
    or error read with its answer, all on the drive's one answer id. The
    ``fault`` schedule of ``sim:`` sets ``error_state``; ``motor_code`` steps
    through its codes (physical 0, 2, 4, 6: raw 0..3) every 100 ms."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        command = device.command_messages[0]
        self._command = command.route
        self._streams = {s.name: s for s in device.streams}
        self._faults = sorted(sim.fault)
        self._silent = sorted(sim.silent)
        self.iq = 0.0
        self.frames_sent = 0

    def listen_keys(self) -> list[int]:
        """The host's command id."""
        return [route_key(self._command.wire_id, self._command.extended)]

    def tick(self, now_ns: int) -> list[can.Message]:
        """Nothing on its own."""
        return []

    def next_tick_ns(self) -> int | None:
        """No timer."""
        return None

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Answer one host frame."""
        t = (now_ns - self.origin_ns) / 1e9
        if msg.is_remote_frame or silent_at(self._silent, t):
            return None
        values = self._command.codec.decode(bytes(msg.data))
        cmd = int(values.get("cmd", -1))
        if cmd == TORQUE:
            self.iq = values.get("iq_target", 0.0)
            signals = {"cmd": TORQUE, "temperature": 30 + round(t) % 5, "iq": self.iq,
                       "speed": round(100 * math.sin(7 * t)), "angle": round(1000 * t) % 3000}
            stream = "reply"
        elif cmd == STATUS:
            signals = {"cmd": STATUS, "board_temperature": 35 + round(10 * t) % 7,
                       "voltage": round(480 + 10 * math.sin(11 * t)) / 10}
            stream = "status"
        elif cmd == ERRORS:
            signals = {"cmd": ERRORS, "error_state": fault_code_at(self._faults, t),
                       "motor_code": 2 * (int(t * 10) % 4)}
            stream = "errors"
        else:
            return None
        route = self._streams[stream].route
        data, _ = route.codec.encode(signals)
        self.frames_sent += 1
        return route.frame(data)


def probe_sensor() -> DeviceType:
    """The probe type ``probe_sensor``: a broadcast on a fixed 29-bit id
    (addressing ``fixed``), with a bit-mask fault."""
    return DeviceType(DeviceTypeSpec(
        name="probe_sensor",
        description="J1939-style sensor (oracle probe): one broadcast on a fixed extended id",
        dbc=SENSOR_DBC,
        addressing=AddressingSpec(scheme="fixed"),
        feedback={"sensor": FeedbackSpec(message="PROBE_Sensor", kind="broadcast")},
        state_interfaces={"pressure": _device("pressure", "sensor"),
                          "flow": _device("flow", "sensor"),
                          "counter": _device("counter", "sensor")},
        faults={"status": FaultSpec(signal="status", kind="bitmask")},
        sim_model="probe_sensor",
    ))


class ProbeSensorSim:
    """The simulated sensor: its broadcast at the stream's period, values
    moving with time, ``status`` from the ``fault`` schedule of ``sim:``."""

    def __init__(self, device: Device, sim: SimSpec) -> None:
        self.name = device.name
        self.node_id = device.node_id
        self.origin_ns = 0
        self._stream = device.streams[0]
        assert self._stream.period_ns is not None
        self._period = self._stream.period_ns
        self._due: int | None = None
        self._faults = sorted(sim.fault)
        self._count = 0

    def listen_keys(self) -> list[int]:
        """It listens to nothing."""
        return []

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """Never called."""
        return None

    def next_tick_ns(self) -> int | None:
        """Its next broadcast."""
        return self.origin_ns if self._due is None else self._due

    def tick(self, now_ns: int) -> list[can.Message]:
        """The broadcast, when due."""
        due = self.origin_ns if self._due is None else self._due
        if now_ns < due:
            return []
        self._due = max(due + self._period, now_ns)
        t = (now_ns - self.origin_ns) / 1e9
        self._count = (self._count + 1) % 16
        route = self._stream.route
        data, _ = route.codec.encode({"pressure": 101.3 + 50 * math.sin(3 * t),
                                      "flow": 12.5 * math.cos(5 * t),
                                      "status": fault_code_at(self._faults, t),
                                      "counter": self._count})
        return [route.frame(data)]
