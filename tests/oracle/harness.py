"""A drawn scenario run on canplug's simulator, every value of every cycle
compared with the oracle.

The run is the control loop's, inline under a :class:`~canplug.FakeClock`
(as ``tests/conftest.py``'s ``sim_system``): ``read()``, compare, set random
command targets, ``write()``, then the idle time until the next cycle in
steps of at most 1 ms, each step servicing the queries and pumping the
simulator (so broadcasts come at their periods and queries are answered).

Every frame the simulated devices send goes through a :class:`RecordingBus`,
the simulated side's own python-can virtual bus (``build_simulation``'s
``transports``), which keeps a copy of it and stamps it with the fake clock
(strictly increasing, so no frame is a duplicate). A frame sent before a
``read()`` is drained by that read (checked: every bus drained, and the
host's ``rx`` is the count of frames the devices sent), so the oracle is fed
exactly the frames of each drain, in order, stamped with the read's time.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import yaml
from can.interfaces.virtual import VirtualBus

from canplug import CanSystem, DeviceType, FakeClock, load_config_text
from canplug.config_model import SystemSpec
from canplug.errors import ConfigError
from canplug.query_scheduler import QueryScheduler
from canplug.recording import Recorder
from canplug.sim import Simulation, build_simulation

from oracle import catalog
from oracle.model import Frame, OFault, Oracle, OracleDevice

__all__ = ["DeviceDraw", "Scenario", "RecordingBus", "Run", "Refused", "run_scenario", "same",
           "REL", "ABS"]

REL = 1e-12
ABS = 1e-12
"""Float rounding, no more: a one-LSB error of any signal is far outside it
(RMD-X's multi-turn angle, int32 x 0.01 deg, is 21474836.47 at its end: one
step there is 4.7e-10 of it)."""

KNOWN_ISSUES: dict[str, str] = {}
"""Engine behaviour the oracle tolerates, each for an open issue (remove the
entry with the fix: its strict-xfail test then passes and fails the run).
None is left: coalescing now counts the frames it keeps one of toward a
fault's confirmation."""

_channels = itertools.count()
_STEP_NS = 1_000_000  # the idle time is pumped in steps of at most 1 ms


EXACT_BEYOND = float(1 << 29)
"""An integral value beyond this (a 32-bit register, a bit mask) must be
equal: there one LSB is within ``REL``."""


def same(got: float | None, expected: float | None) -> bool:
    """Equal up to float rounding (NaN equals NaN, ``None`` only ``None``;
    a large integral value exactly)."""
    if got is None or expected is None:
        return got is None and expected is None
    if math.isnan(got) or math.isnan(expected):
        return math.isnan(got) and math.isnan(expected)
    if abs(expected) > EXACT_BEYOND and float(expected).is_integer():
        return got == expected
    return math.isclose(got, expected, rel_tol=REL, abs_tol=ABS)


class Refused(Exception):
    """canplug refused the drawn configuration (its own checks: a wire-id
    collision, a duplicate node id, ...): not a scenario to run."""


@dataclass(frozen=True)
class DeviceDraw:
    """One device of a drawn configuration."""

    type: str
    node_id: int
    bus: int = 0
    ranges: tuple[tuple[str, float, float], ...] = ()
    faults: tuple[tuple[float, int], ...] = ()
    short_reply: bool = False
    drop_every: int | None = None
    silent: tuple[tuple[float, float], ...] = ()
    on_stale: str | None = None


@dataclass(frozen=True)
class Scenario:
    """A drawn configuration and how it is run."""

    devices: tuple[DeviceDraw, ...]
    buses: int = 1
    rate_hz: float = 500.0
    cycles: int = 20
    coalesce: bool = True
    seed: int = 0
    act: tuple[int, int, str] | None = None
    """(cycle, device index, action): an action sent by ``CanSystem.act`` in that cycle."""

    def config(self, channels: Sequence[str]) -> dict[str, Any]:
        """The configuration, as the YAML a user would write holds it."""
        devices = []
        for index, d in enumerate(self.devices):
            entry: dict[str, Any] = {"name": f"d{index}", "type": d.type, "node_id": d.node_id,
                                     "joint": f"j{index}", "bus": f"b{d.bus}"}
            if d.ranges:
                entry["signal_ranges"] = {k: {"minimum": lo, "maximum": hi} for k, lo, hi in d.ranges}
            sim: dict[str, Any] = {}
            if d.faults:
                sim["fault"] = [[t, code] for t, code in d.faults]
            if d.short_reply:
                sim["short_reply"] = True
            if d.drop_every is not None:
                sim["drop_every"] = d.drop_every
            if d.silent:
                sim["silent"] = [list(w) for w in d.silent]
            if d.on_stale is not None:
                entry["policy"] = {"on_stale": d.on_stale}
            if sim:
                entry["sim"] = sim
            devices.append(entry)
        return {
            "buses": [{"name": f"b{i}", "interface": "virtual", "channel": channels[i],
                       "bitrate": 1_000_000} for i in range(self.buses)],
            "loop": {"rate_hz": self.rate_hz},
            "rx": {"coalesce": self.coalesce},
            "devices": devices,
            "simulate": True,
        }

    def yaml(self, channels: Sequence[str] | None = None) -> str:
        """The configuration as YAML text."""
        names = channels or [f"oracle-b{i}" for i in range(self.buses)]
        return yaml.safe_dump(self.config(names), sort_keys=False, default_flow_style=None)


class RecordingBus(VirtualBus):  # type: ignore[misc]
    """The simulated side's virtual bus: every frame it sends is kept
    (:attr:`sent`), stamped with ``stamp()`` (seconds), strictly increasing."""

    def __init__(self, channel: str, stamp: Callable[[], float]) -> None:
        super().__init__(channel=channel, receive_own_messages=False, preserve_timestamps=True)
        self.sent: list[Frame] = []
        self._stamp = stamp
        self._last = 0.0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        stamp = max(self._stamp(), self._last + 1e-9)
        self._last = stamp
        msg.timestamp = stamp
        super().send(msg, timeout)
        self.sent.append(Frame(stamp, msg.arbitration_id, bool(msg.is_extended_id),
                               bool(msg.is_remote_frame), bytes(msg.data)))


@dataclass
class Run:
    """What one run found."""

    scenario: Scenario
    spec: SystemSpec
    mismatches: list[str] = field(default_factory=list)
    cycles: int = 0
    frames: int = 0
    owned: int = 0
    """Frames the oracle routed to a device."""
    accepted: int = 0
    trace: list[tuple[int, dict[str, float], dict[str, float]]] = field(default_factory=list)
    """Per read: its time (ns), the engine's state interfaces, the oracle's."""
    missed: list[dict[str, dict[str, int]]] = field(default_factory=list)
    """Per cycle (as :attr:`trace`), after its ``write()``: each device's
    missed replies, per stream (a replay's step accounts its cycle's commands)."""
    config_text: str = ""
    oracle: Oracle | None = None
    first_frame_ns: int | None = None
    """With a recording: the fake time its first frame was taken (the replay's time 0)."""


def _target(rng: random.Random, local: str) -> float:
    """A random command target for interface ``local`` (in joint units)."""
    if local == "position":
        return rng.uniform(-2.0, 2.0)
    if local == "velocity":
        return rng.uniform(-3.0, 3.0)
    if local == "kp":
        return rng.uniform(0.0, 30.0)
    if local == "kd":
        return rng.uniform(0.0, 1.5)
    return rng.uniform(-1.0, 1.0)


def build(scenario: Scenario, device_types: Mapping[str, DeviceType] | None = None,
          ) -> tuple[SystemSpec, str, CanSystem, FakeClock]:
    """The configuration (through the YAML loader, as a user's file) and its
    system, unconfigured; :class:`~canplug.errors.ConfigError` when canplug
    refuses it (a wire-id collision, say)."""
    types = device_types if device_types is not None else catalog.device_types()
    run_id = next(_channels)
    channels = [f"oracle-{run_id}-b{i}" for i in range(scenario.buses)]
    text = scenario.yaml(channels)
    spec = load_config_text(text)
    clock = FakeClock()
    system = CanSystem(spec, types, clock=clock, watchdog_thread=False)
    return spec, text, system, clock


def _fault_view(faults: Sequence[OFault]) -> dict[str, Any]:
    """What the snapshot should show of a device's faults (every fault
    signal's confirmed value, names and events; the names joined; the events
    summed), as the device sent them: a coalescing drain must not change it."""
    names = [n for f in faults for n in f.active]
    return {"fault_signals": {f.name: {"value": f.value, "active": f.active, "events": f.events}
                              for f in faults},
            "fault": ", ".join(names) if names else None,
            "faults": sum(f.events for f in faults)}


def _fault_shown(device: Any) -> dict[str, Any]:
    """The same, as the snapshot shows it."""
    return {"fault_signals": device["fault_signals"], "fault": device["fault"],
            "faults": device["faults"]}


def _metrics_of(snap: Any, oracle: Oracle) -> dict[tuple[str, ...], float] | None:
    """The state and fault values the Prometheus metrics serve of ``snap``
    (``canplug.metrics.snapshot_metrics``, what ``--metrics-port`` serves),
    by (family, labels...); ``None`` without prometheus-client."""
    try:
        from canplug.metrics import metric_name, snapshot_metrics
    except ImportError:  # pragma: no cover - the dev extra has it
        return None
    scopes = {d.name: [k for k, v in d.scope.items() if v != "joint"] for d in oracle.devices}
    # each interface is a metric of its own (its unit in the name): the name back to the interface
    joint_units = {"position": "rad", "velocity": "rad/s", "effort": "N·m"}
    joint_metrics = {metric_name("canplug_joint", local, joint_units.get(local))[0]: local
                     for od in oracle.devices for local, scope in od.scope.items() if scope == "joint"}
    device_metrics = {metric_name("canplug_device", local, None)[0]: local
                      for od in oracle.devices for local, scope in od.scope.items() if scope != "joint"}
    out: dict[tuple[str, ...], float] = {}
    for family in snapshot_metrics(snap, scopes):
        for sample in family.samples:
            labels = sample.labels
            if family.name in joint_metrics and "joint" in labels:
                out[("joint", labels["joint"], joint_metrics[family.name])] = sample.value
            elif family.name in device_metrics and "device" in labels:
                out[("device", labels["device"], device_metrics[family.name])] = sample.value
            elif family.name == "canplug_device_fault_code":
                out[("fault", labels["device"], labels["signal"])] = sample.value
            elif family.name == "canplug_device_fault_active":
                out[("active", labels["device"], labels["signal"], labels["fault"])] = sample.value
    return out


def _expected_metrics(oracle: Oracle) -> dict[tuple[str, ...], float]:
    out: dict[tuple[str, ...], float] = {}
    for od in oracle.devices:
        for local, value in od.state.items():
            if math.isfinite(value):
                key = ("joint", od.joint, local) if od.scope[local] == "joint" else ("device", od.name, local)
                out[key] = value
        for fault in od.faults:
            out[("fault", od.name, fault.name)] = float(fault.value)
            for name in fault.active:
                out[("active", od.name, fault.name, name)] = 1.0
    return out


def _compare(system: CanSystem, oracle: Oracle, cycle: int, now_ns: int, coalesce: bool,
             spec: SystemSpec) -> list[str]:
    """Every value the engine reports now, against the oracle."""
    out: list[str] = []
    snap = system.snapshot()
    served = _metrics_of(snap, oracle)
    if served is not None:
        views = [_expected_metrics(oracle)]
        if not any(set(served) == set(v) and all(same(served[k], v[k]) for k in v) for v in views):
            wanted = views[0]
            diff = sorted(k for k in set(served) | set(wanted)
                          if k not in served or k not in wanted or not same(served[k], wanted[k]))
            out.append(f"cycle {cycle}: metrics (canplug.metrics.snapshot_metrics): "
                       + "; ".join(f"{'/'.join(k)}: served {served.get(k)!r}, oracle {wanted.get(k)!r}"
                                   for k in diff[:6]))
    t_ms = f"{(now_ns - 1_000_000_000) / 1e6:g} ms"

    def bad(what: str, got: object, expected: object, device: OracleDevice, local: str | None = None) -> None:
        where = ""
        if local is not None and local in device.source:
            message, data = device.source[local]
            where = f" (newest {message} frame {data.hex()})"
        out.append(f"cycle {cycle} ({t_ms}), {device.name} [{device.type_spec.name} node "
                   f"{device.node_id} bus {device.bus}]: {what}: engine {got!r}, oracle {expected!r}{where}")

    for od in oracle.devices:
        dsnap: Any = snap["devices"][od.name]
        for local, expected in od.state.items():
            full = od.interface_name(local)
            got = system.get_state(full)
            if not same(got, expected):
                bad(f"state {full}", got, expected, od, local)
            shown = snap["joints"][od.joint][local] if od.scope[local] == "joint" else dsnap[local]
            if not same(shown, expected if math.isfinite(expected) else None):
                bad(f"snapshot {full}", shown, expected, od, local)
        for name, stream in od.streams.items():
            ssnap = dsnap["streams"][name]
            age = None if stream.stamp_ns is None else (now_ns - stream.stamp_ns) / 1e9
            if not same(ssnap["age_s"], age):
                bad(f"stream {name} age_s", ssnap["age_s"], age, od)
            if not coalesce and ssnap["rx"] != stream.rx:
                bad(f"stream {name} rx", ssnap["rx"], stream.rx, od)
        if not coalesce:
            for key, value in (("rx", od.rx), ("unmatched", od.unmatched), ("malformed", od.malformed),
                               ("out_of_range_rx", od.out_of_range),
                               ("feedback_errors", od.feedback_errors)):
                if dsnap[key] != value:
                    bad(key, dsnap[key], value, od)
        views = [_fault_view(od.faults)]
        shown = _fault_shown(dsnap)
        if shown not in views:
            bad("faults", shown, views[0], od)
    return out


def run_scenario(scenario: Scenario, *, record: Path | None = None,
                 device_types: Mapping[str, DeviceType] | None = None,
                 models: Mapping[str, Callable[..., Any]] | None = None,
                 stop_at_first: bool = True) -> Run:
    """Run ``scenario`` and compare every cycle; :class:`~canplug.errors.ConfigError`
    if canplug refuses the configuration. ``record``: also record the run
    to that log file (stamped with the fake clock)."""
    types = device_types if device_types is not None else catalog.device_types()
    try:
        spec, text, system, clock = build(scenario, types)
    except ConfigError as exc:
        raise Refused(str(exc)) from None
    result = Run(scenario, spec, config_text=text)
    oracle = Oracle(spec, types)
    result.oracle = oracle
    stamp = lambda: clock.now_ns() / 1e9  # noqa: E731
    transports = {b.name: RecordingBus(str(b.channel), stamp) for b in spec.bus_specs}
    sim: Simulation | None = None
    recorder: Recorder | None = None
    try:
        sim = build_simulation(spec, types, clock=clock,
                               models=models if models is not None else catalog.sim_models(),
                               transports=transports)
        queries = QueryScheduler(system)
        system.configure()
        if record is not None:
            def record_stamp() -> float:
                now_ns = clock.now_ns()
                if result.first_frame_ns is None:
                    result.first_frame_ns = now_ns  # when the log's first frame was taken
                return now_ns / 1e9

            recorder = Recorder(record, [b.name for b in spec.bus_specs], stamp=record_stamp)
            recorder.attach(system.buses.values())
        system.activate()
        queries.start()
        sim.pump()
        rng = random.Random(scenario.seed)
        period_ns = round(1e9 / scenario.rate_hz)
        fed = {name: 0 for name in transports}
        commands = [(d, local, d.interface_name(local, iface))
                    for d in system.devices for local, iface in d.command_specs.items()]
        for cycle in range(scenario.cycles):
            now = clock.now_ns()
            for name, bus in transports.items():
                frames = bus.sent[fed[name]:]
                fed[name] = len(bus.sent)
                result.frames += len(frames)
                taken = oracle.feed(name, frames, now)
                result.owned += len(taken)
                result.accepted += sum(t.accepted for t in taken)
            system.read()
            result.cycles += 1
            problems = []
            for name, bus in transports.items():
                host = system.buses[name]
                if not host.drained or host.counters.rx != len(bus.sent):
                    problems.append(f"cycle {cycle}: bus {name}: the host drained {host.counters.rx} "
                                    f"of the {len(bus.sent)} frames the devices sent "
                                    f"(drained: {host.drained})")
            problems.extend(oracle.ambiguous)
            oracle.ambiguous.clear()
            problems.extend(_compare(system, oracle, cycle, now, scenario.coalesce, spec))
            result.trace.append((now, {n: system.get_state(n) for n in system.state_interface_names},
                                 {d.interface_name(k): v for d in oracle.devices for k, v in d.state.items()}))
            if problems:
                result.mismatches.extend(problems)
                if stop_at_first:
                    break
            for device, local, full in commands:
                system.set_command(full, _target(rng, local))
            if scenario.act is not None and scenario.act[0] == cycle:
                _, index, action = scenario.act
                system.act(f"d{index}", action)
            system.write()
            result.missed.append({d.name: {s.name: s.freshness.counters.missed for s in d.streams}
                                  for d in system.devices})
            sim.pump()
            end = now + period_ns
            while (t := clock.now_ns()) < end:
                clock.set_ns(min(end, t + _STEP_NS))
                queries.service()
                sim.pump()
    finally:
        system.shutdown()
        if sim is not None:
            sim.close()
        else:
            for bus in transports.values():
                bus.shutdown()
        if recorder is not None:
            stats = recorder.close()
            assert stats.error is None and stats.not_written == 0, stats
    return result
