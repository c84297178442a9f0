"""The snapshot: a typed, JSON-ready picture of a running system.

:meth:`CanSystem.snapshot() <canplug.system.CanSystem.snapshot>` returns a
:class:`SystemSnapshot`, :meth:`App.snapshot() <canplug.app.App.snapshot>` an
:class:`AppSnapshot` (plus the loop and the OS timing settings). Both are
plain dicts typed by :class:`~typing.TypedDict` (``snapshot["devices"]["m1"]
["health"]``), so they cost nothing to convert; every field, its meaning and
its unit is listed in ``docs/snapshot.md``. :func:`to_json` writes one as a
line of strict JSON (no ``NaN``, no ``Infinity``, whatever a plugin or a
driver put in it).

:class:`SnapshotBuilder` makes a system's snapshot cheaply: what does not
change while the system runs (names, types, the streams of each device, the
scope of each interface) is looked up once, and each call only reads the
counters and states.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import fields
from datetime import datetime, timezone
from operator import attrgetter
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal, NotRequired, Protocol, TypedDict, cast

from canplug.bus import BusCounters

if TYPE_CHECKING:
    from canplug.bus import CanBus
    from canplug.clock import Clock
    from canplug.device import Device
    from canplug.device_parts import RxStream
    from canplug.executor import FrameExecutor
    from canplug.freshness import Freshness
    from canplug.lifecycle import LifecycleState
    from canplug.watchdog import CommandWatchdog

__all__ = ["AppSnapshot", "BridgeStats", "BusEventSnapshot", "BusSnapshot", "DeviceSnapshot", "FaultSignalSnapshot",
           "JointSnapshot", "LoopStats", "QuerySnapshot", "Ros2Snapshot", "SnapshotBuilder", "SnapshotSource", "StreamSnapshot",
           "SystemSnapshot", "ThreadSnapshot", "TimingSnapshot", "WatchdogSnapshot", "finite",
           "iso_utc", "to_json"]


class StreamSnapshot(TypedDict):
    """One feedback stream of a device."""

    kind: Literal["reply", "broadcast", "query", "event"]
    health: Literal["ok", "stale", "lost"]
    counts_for_health: bool
    age_s: float | None
    rx: int
    coalesced: int
    missed: int
    late: int
    round_trip_s: float | None


class FaultSignalSnapshot(TypedDict):
    """One fault signal of a device: its confirmed value and names."""

    value: int
    active: list[str]
    events: int


class QuerySnapshot(TypedDict):
    """One query of a device (:class:`~canplug.query_scheduler.QueryScheduler`)."""

    sent: int
    answered: int
    retries: int
    failed: int
    late: int
    send_errors: int
    skipped: int
    in_flight: bool


class DeviceSnapshot(TypedDict):
    """One device. Besides these keys, one key per state interface of device
    scope (``temperature``, ``firmware_major``: a float, ``None`` when not
    finite or never received)."""

    type: str
    joint: str
    node_id: int
    health: Literal["ok", "stale", "lost"]
    age_s: float | None
    has_fresh_rx: bool
    transport_healthy: bool
    bus: str
    rx: int
    tx: int
    unsent: int
    missed: int
    late: int
    stale_events: int
    lost_events: int
    recoveries: int
    on_stale: str
    clamped: int
    rejected: int
    duplicates: int
    out_of_order: int
    timestamp_steps: int
    unmatched: int
    malformed: int
    out_of_range_rx: int
    command_errors: int
    feedback_errors: int
    last_error: str | None
    fault: str | None
    faults: int
    fault_changes: int
    fault_signals: dict[str, FaultSignalSnapshot]
    streams: dict[str, StreamSnapshot]
    queries: NotRequired[dict[str, QuerySnapshot]]


class JointSnapshot(TypedDict, total=False):
    """One joint: ``ages_s`` and ``age_s``, plus one key per state interface
    of joint scope (``position``, ``velocity``, ``effort``) and one
    ``command_<name>`` per command interface of joint scope, each a float or
    ``None``."""

    ages_s: dict[str, float | None]
    age_s: float | None


class BusEventSnapshot(TypedDict):
    """One of a bus's newest events."""

    t_ns: int
    kind: str
    detail: str


class BusSnapshot(TypedDict):
    """One bus: the :class:`~canplug.bus.BusCounters`, its health, the newest
    events, the executor's counters; the load with :class:`AppSnapshot`."""

    rx: int
    decoded: int
    unknown_id: int
    malformed: int
    error_frames: int
    remote: int
    dispatch_errors: int
    coalesced: int
    filtered: int
    rx_errors: int
    rx_thread_errors: int
    tx: int
    tx_errors: int
    tx_retries: int
    tx_wait_max_ns: int
    reopens: int
    reopen_failures: int
    wire_bits: float
    healthy: bool
    last_error: str | None
    rx_thread_error: str | None
    rx_behind: bool
    transport_healthy: bool
    has_fresh_rx: bool
    up: bool
    deferred: int
    events: list[BusEventSnapshot]
    watchdog_trips: int
    tx_superseded: int
    tx_skipped: int
    plans_overlong: int
    load_percent_measured: NotRequired[float | None]
    load_percent_budget: NotRequired[float]


class ThreadSnapshot(TypedDict):
    """A background thread."""

    alive: bool
    failures: int
    failure: str | None


class WatchdogSnapshot(TypedDict):
    """The command watchdog."""

    trips: int
    tripped: bool
    held: bool
    """Applied on purpose (``CanSystem.trip_watchdog``: a ROS 2 command
    publisher gone): nothing is commanded until it is released."""
    held_reason: str | None
    thread: ThreadSnapshot | None


class SystemSnapshot(TypedDict):
    """What :meth:`CanSystem.snapshot() <canplug.system.CanSystem.snapshot>` returns."""

    time: str
    unix_s: float
    monotonic_s: float
    lifecycle: str
    devices: dict[str, DeviceSnapshot]
    joints: dict[str, JointSnapshot]
    buses: dict[str, BusSnapshot]
    watchdog: WatchdogSnapshot
    shutdown_errors: list[str]


class LoopStats(TypedDict):
    """What :meth:`ControlLoop.stats() <canplug.loop.ControlLoop.stats>` returns."""

    target_hz: float
    rate_hz: float
    elapsed_s: float
    cycles: int
    overruns: int
    read_errors: int
    write_errors: int
    period_p50_us: float | None
    period_p99_us: float | None
    period_max_us: float | None


class TimingSnapshot(TypedDict):
    """The clocks' spin thresholds and the OS settings of ``timing``."""

    spin_threshold_us: float | None
    cycle_spin_threshold_us: float | None
    applied: dict[str, Any]
    warnings: list[str]


class BridgeStats(TypedDict):
    """The ROS 2 bridge's counters (:attr:`canplug.ros2.Ros2Bridge.stats`)."""

    command_messages: int
    """Command messages received."""
    commands_staged: int
    """Interface values staged on the system from them."""
    unknown_joints: int
    """Joint names in command messages that canplug does not drive."""
    other_bus_joints: int
    """Joint names in command messages of the configuration's other buses
    (``--bus``: another process drives them), skipped quietly."""
    refused: int
    """Command values refused for not being finite."""
    malformed: int
    """Command arrays dropped for not being as long as ``name``."""
    unsupported: int
    """Command values for an interface the joint lacks."""
    command_publishers: int
    """Command publishers matched now."""
    state_subscribers: int
    """Joint state subscribers matched now."""
    states_published: int
    states_superseded: int
    """Cycles whose states a newer cycle's replaced before the thread wrote them."""
    dynamic_published: int
    diagnostics_published: int
    watchdog_trips: int
    """Times the bridge applied the watchdog (publisher gone, command timeout)."""
    publish_errors: int
    """Writes (and takes) that failed: counted, never raised into the loop."""
    last_error: str | None


class Ros2Snapshot(BridgeStats):
    """The ROS 2 bridge in an app's snapshot: its node, its domain, whether
    (and why) it holds the command watchdog, and its counters."""

    node: str
    """The node's fully qualified name (``/canplug``)."""
    domain_id: int | None
    """The DDS domain (``None`` before the bridge started)."""
    held: str | None
    """Why the bridge holds the command watchdog (the command publisher went
    away, or no command for ``command_timeout_ms``), or ``None``."""


class AppSnapshot(SystemSnapshot):
    """What :meth:`App.snapshot() <canplug.app.App.snapshot>` returns: the
    system's snapshot with the loop and the timing."""

    loop: LoopStats
    timing: TimingSnapshot
    ros2: NotRequired[Ros2Snapshot]
    """With ROS 2 on (``canplug run --ros2``): the bridge."""


# ---- JSON --------------------------------------------------------------------

def _newest(streams: Mapping[str, Any], names: Sequence[str]) -> float | None:
    """The age of the newest frame of the named streams (``None``: none yet)."""
    ages = [age for name in names if (age := streams[name]["age_s"]) is not None]
    return min(ages) if ages else None


def finite(value: Any) -> Any:
    """``value`` with every non-finite float in it (NaN, the infinities) made
    ``None``, through dicts, lists and tuples."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(item) for item in value]
    return value


def to_json(snapshot: Any) -> str:
    """``snapshot`` as one line of strict JSON: a float that is not finite
    becomes ``null`` (the fast path dumps at once and only walks the object
    when the dump refused one)."""
    try:
        return json.dumps(snapshot, allow_nan=False, separators=(",", ":"))
    except ValueError:  # a NaN or an infinity somewhere: rare, so searched for only now
        return json.dumps(finite(snapshot), allow_nan=False, separators=(",", ":"))


def iso_utc(unix_s: float) -> str:
    """``unix_s`` as ISO 8601 in UTC, to the microsecond: ``2025-01-31T12:00:00.250000Z``."""
    return datetime.fromtimestamp(unix_s, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# ---- building ----------------------------------------------------------------

_BUS_COUNTERS = tuple(f.name for f in fields(BusCounters))  # every counter, a new one too
_bus_counters = attrgetter(*_BUS_COUNTERS)
_EVENTS = 10  # a bus's newest events in a snapshot


class _DevicePlan:
    """What a device's snapshot needs that does not change while it runs."""

    __slots__ = ("device", "name", "static", "streams", "monitors", "joint", "joint_states",
                 "device_states", "joint_commands", "joint_ages")

    def __init__(self, device: Device) -> None:
        self.device = device
        self.name = device.name
        self.static = {"type": device.device_type.name, "joint": device.joint,
                       "node_id": device.node_id}
        self.streams: list[tuple[RxStream, str, str, bool, Freshness]] = [
            (s, s.name, s.kind, s.counts_for_health, s.freshness) for s in device.streams]
        self.monitors = list(device.fault_monitors)
        self.joint = device.joint if device.has_joint else None
        scope = device.state_specs
        self.joint_states = [local for local, spec in scope.items() if spec.scope == "joint"]
        self.device_states = [local for local, spec in scope.items() if spec.scope != "joint"]
        self.joint_commands = [(local, f"command_{local}")
                               for local, spec in device.command_specs.items() if spec.scope == "joint"]
        # each joint interface's streams: its age is the newest frame's of any of them
        self.joint_ages = [(local, tuple(s.name for s in device.interface_sources[local]))
                           for local in device.interface_streams if scope[local].scope == "joint"]


class SnapshotSource(Protocol):
    """What a snapshot is made of: the parts of a
    :class:`~canplug.system.CanSystem` it reads (so this module need not
    know the system itself)."""

    @property
    def devices(self) -> Sequence[Device]:
        """The run-time devices."""
        ...

    @property
    def clock(self) -> Clock:
        """The system's clock."""
        ...

    @property
    def buses(self) -> Mapping[str, CanBus]:
        """The open buses by name."""
        ...

    @property
    def executors(self) -> Mapping[str, FrameExecutor]:
        """Each bus's frame executor."""
        ...

    @property
    def frames_deferred(self) -> Mapping[str, int]:
        """Per bus, devices that waited a cycle for the frame budget."""
        ...

    @property
    def watchdog(self) -> CommandWatchdog:
        """The command watchdog."""
        ...

    @property
    def rx_behind(self) -> Mapping[str, bool]:
        """Per bus, whether reads keep ending with frames queued."""
        ...

    @property
    def lifecycle(self) -> LifecycleState:
        """The lifecycle state."""
        ...

    @property
    def shutdown_errors(self) -> Sequence[str]:
        """What went wrong while shutting down."""
        ...


class SnapshotBuilder:
    """Builds :class:`SystemSnapshot` for one :class:`~canplug.system.CanSystem`
    (any :class:`SnapshotSource`).

    The devices' structure is read once, here; each :meth:`build` reads only
    what changes. Ages, ``has_fresh_rx`` and the counter sums are those of
    :meth:`Device.age_ns <canplug.device.Device.age_ns>`, :meth:`Device.has_fresh_rx
    <canplug.device.Device.has_fresh_rx>` and :meth:`Device.counters
    <canplug.device.Device.counters>`, made in one pass over the streams.
    """

    def __init__(self, system: SnapshotSource) -> None:
        self.system = system
        self.plans = [_DevicePlan(device) for device in system.devices]

    def build(self) -> SystemSnapshot:
        """The snapshot now: nothing in the system changes."""
        system = self.system
        now = system.clock.now_ns()
        unix_s = time.time()
        buses = system.buses
        devices: dict[str, DeviceSnapshot] = {}
        joints: dict[str, JointSnapshot] = {}
        fresh_by_bus: dict[str, bool] = {}
        isfinite = math.isfinite
        for plan in self.plans:
            device = plan.device
            streams: dict[str, StreamSnapshot] = {}
            missed = late = stale_events = lost_events = recoveries = 0
            oldest: int | None = None  # the stalest health stream's age
            never = False  # a health stream never received
            fresh = False
            health_streams = 0
            for stream, name, kind, counts, freshness in plan.streams:
                stamp = freshness.stamp_ns
                age = None if stamp is None else now - stamp
                counters = freshness.counters
                missed += counters.missed
                late += counters.late
                stale_events += counters.stale_events
                lost_events += counters.lost_events
                recoveries += counters.recoveries
                streams[name] = {"kind": kind, "health": freshness.state.value,  # type: ignore[typeddict-item]
                                 "counts_for_health": counts,
                                 "age_s": None if age is None else age / 1e9,
                                 "rx": stream.rx, "coalesced": stream.coalesced,
                                 "missed": counters.missed, "late": counters.late,
                                 "round_trip_s": (None if stream.round_trip_ns is None
                                                  else stream.round_trip_ns / 1e9)}
                if counts:
                    health_streams += 1
                    if age is None:
                        never = True
                    elif oldest is None or age > oldest:
                        oldest = age
                    if health_streams == 1:
                        fresh = True
                    if age is None or age > freshness.stale_timeout_ns:
                        fresh = False
            if never:
                oldest = None
            fault_names: list[str] = []
            fault_signals: dict[str, FaultSignalSnapshot] = {}
            faults = fault_changes = 0
            for monitor in plan.monitors:
                active = monitor.active
                fault_names.extend(active)
                faults += monitor.events
                fault_changes += monitor.changes
                fault_signals[monitor.name] = {"value": monitor.value, "active": active,
                                               "events": monitor.events}
            bus = buses.get(device.bus)
            entry: dict[str, Any] = {
                **plan.static,
                "health": device.health_state.value,
                "age_s": None if oldest is None else oldest / 1e9,
                # as the design article's has_fresh_rx: by age alone (health adds
                # missed replies and hysteresis)
                "has_fresh_rx": fresh,
                "transport_healthy": bus.healthy if bus is not None else False,
                "bus": device.bus,
                "rx": device.rx,
                "tx": device.tx,
                "unsent": device.unsent,
                "missed": missed,
                "late": late,
                "stale_events": stale_events,
                "lost_events": lost_events,
                "recoveries": recoveries,
                "on_stale": device.on_stale,
                "clamped": device.clamped,
                "rejected": device.rejected,
                "duplicates": device.duplicates,
                "out_of_order": device.out_of_order,
                "timestamp_steps": device.timestamp_steps,
                "unmatched": device.unmatched,
                "malformed": device.malformed,
                "out_of_range_rx": device.out_of_range_rx,
                "command_errors": device.command_errors,
                "feedback_errors": device.feedback_errors,
                "last_error": device.last_error,
                "fault": ", ".join(fault_names) if fault_names else None,
                "faults": faults,
                "fault_changes": fault_changes,
                "fault_signals": fault_signals,
                "streams": streams,
            }
            fresh_by_bus[device.bus] = fresh_by_bus.get(device.bus, True) and fresh
            state = device.state
            for local in plan.device_states:
                value = state[local]
                entry[local] = value if isfinite(value) else None
            if plan.joint is not None:
                joint = cast(dict[str, Any], joints.setdefault(plan.joint, {}))
                ages = {local: _newest(streams, names) for local, names in plan.joint_ages}
                joint["ages_s"] = ages
                if "position" in ages:
                    joint["age_s"] = ages["position"]
                else:
                    known = [a for a in ages.values() if a is not None]
                    joint["age_s"] = max(known) if known and len(known) == len(ages) else None
                for local in plan.joint_states:
                    value = state[local]
                    joint[local] = value if isfinite(value) else None
                commands = device.commands
                for local, key in plan.joint_commands:
                    value = commands[local]
                    joint[key] = value if isfinite(value) else None
            devices[plan.name] = cast(DeviceSnapshot, entry)
        deferred = system.frames_deferred
        trips = system.watchdog.trips
        bus_snapshots: dict[str, BusSnapshot] = {}
        for name, bus in buses.items():
            executor = system.executors[name]
            events = bus.events
            newest = list(events)[-_EVENTS:] if len(events) > _EVENTS else list(events)
            healthy = bus.healthy
            entry_bus: dict[str, Any] = dict(zip(_BUS_COUNTERS, _bus_counters(bus.counters)))
            entry_bus.update({
                "healthy": healthy, "last_error": bus.last_error,
                "rx_thread_error": bus.rx_thread_error,
                "rx_behind": system.rx_behind.get(name, False), "transport_healthy": healthy,
                "has_fresh_rx": fresh_by_bus.get(name, True), "up": bus.up,
                "deferred": deferred.get(name, 0),
                "events": [{"t_ns": e.t_ns, "kind": e.kind, "detail": e.detail} for e in newest],
                "watchdog_trips": trips, "tx_superseded": executor.frames_superseded,
                "tx_skipped": executor.frames_skipped, "plans_overlong": executor.plans_overlong})
            bus_snapshots[name] = cast(BusSnapshot, entry_bus)
        return {"time": iso_utc(unix_s), "unix_s": unix_s, "monotonic_s": now / 1e9,
                "lifecycle": system.lifecycle.value, "devices": devices, "joints": joints,
                "buses": bus_snapshots,
                "watchdog": cast(WatchdogSnapshot, system.watchdog.as_dict()),
                "shutdown_errors": list(system.shutdown_errors)}
