"""The snapshot: typed (every field of the TypedDicts in a live snapshot and in
docs/snapshot.md, and no other), built cheaply yet as the devices judge
(ages, freshness, counters), timestamped, and always strict JSON whatever
non-finite float gets into it."""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, get_type_hints

import pytest

from canplug import FakeClock, Registry
from canplug.app import App, build_app
from canplug.snapshot import (AppSnapshot, BridgeStats, BusEventSnapshot, BusSnapshot,
                              DeviceSnapshot, FaultSignalSnapshot, JointSnapshot, LoopStats,
                              QuerySnapshot, Ros2Snapshot, StreamSnapshot, SystemSnapshot,
                              ThreadSnapshot, TimingSnapshot, WatchdogSnapshot, finite, iso_utc,
                              to_json)

DOCS = Path(__file__).resolve().parent.parent / "docs" / "snapshot.md"
TYPED = (AppSnapshot, BridgeStats, BusEventSnapshot, BusSnapshot, DeviceSnapshot,
         FaultSignalSnapshot, JointSnapshot, LoopStats, QuerySnapshot, Ros2Snapshot,
         StreamSnapshot, SystemSnapshot, ThreadSnapshot, TimingSnapshot, WatchdogSnapshot)


def mixed_config(channel: str, m2: str = "") -> str:
    """Two actuators (one with a fault from 50 ms on), an IMU (broadcasts)
    and a power board (queries) on one bus, a command watchdog thread."""
    return (f"bus: {{name: can0, interface: virtual, channel: {channel}, bitrate: 1000000}}\n"
            "loop: {rate_hz: 1000}\n"
            "tx: {command_timeout_ms: 200}\n"
            "devices:\n"
            "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1,"
            " sim: {fault: [[0.05, 1]]}}\n"
            f"  - {{name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2{m2}}}\n"
            "  - {name: imu, type: canplug_imu, node_id: 1}\n"
            "  - {name: power, type: canplug_power_board, node_id: 1}\n"
            "simulate: true\n")


@pytest.fixture
def make_app(tmp_path: Path, registry: Registry, channel: str) -> Iterator[Any]:
    apps: list[App] = []
    names = itertools.count()

    def make(m2: str = "", clock: FakeClock | None = None) -> App:
        path = tmp_path / f"mixed{next(names)}.yaml"
        path.write_text(mixed_config(f"{channel}-{path.stem}", m2), encoding="utf-8")
        app = build_app(path, registry, clock=clock if clock is not None else FakeClock())
        apps.append(app)
        return app

    yield make
    for app in apps:
        app.stop()


@pytest.fixture
def running(make_app: Any) -> App:
    """The mixed system after 200 cycles under a fake clock."""
    app: App = make_app()
    app.start()
    app.loop.run(cycles=200)
    return app


def keys(typed: type) -> set[str]:
    return set(get_type_hints(typed))


# ---- typed -------------------------------------------------------------------

def test_a_live_snapshot_has_every_typed_field_and_no_other(running: App) -> None:
    snapshot = running.snapshot()
    assert set(snapshot) == keys(AppSnapshot) - {"ros2"}  # ROS 2 off (tests/test_ros2_cli.py: on)
    assert set(running.system.snapshot()) == keys(SystemSnapshot)
    assert set(snapshot["loop"]) == keys(LoopStats)
    assert set(snapshot["timing"]) == keys(TimingSnapshot)
    assert set(snapshot["watchdog"]) == keys(WatchdogSnapshot)
    thread = snapshot["watchdog"]["thread"]
    assert thread is not None and set(thread) == keys(ThreadSnapshot)
    for name, device in snapshot["devices"].items():
        states = {local for local, spec in running.system.device(name).state_specs.items()
                  if spec.scope != "joint"}
        typed = keys(DeviceSnapshot) - ({"queries"} if name != "power" else set())
        assert set(device) == typed | states, name
        for stream in device["streams"].values():
            assert set(stream) == keys(StreamSnapshot)
        for fault in device["fault_signals"].values():
            assert set(fault) == keys(FaultSignalSnapshot)
    queries = snapshot["devices"]["power"]["queries"]
    assert queries and all(set(q) == keys(QuerySnapshot) for q in queries.values())
    assert snapshot["devices"]["m1"]["fault"] is not None  # the simulated fault, confirmed
    for joint in snapshot["joints"].values():
        assert keys(JointSnapshot) <= set(joint)
        assert "position" in joint and "command_position" in joint
    bus = snapshot["buses"]["can0"]
    assert set(bus) == keys(BusSnapshot)
    assert bus["events"] == [] or set(bus["events"][0]) == keys(BusEventSnapshot)


def test_the_docs_list_every_field() -> None:
    text = DOCS.read_text(encoding="utf-8")
    documented = set(re.findall(r"^\| `([a-z0-9_<>]+)` \|", text, flags=re.MULTILINE))
    documented |= set(re.findall(r"`([a-z0-9_]+)`", text))  # the prose of small parts
    missing = {f"{typed.__name__}.{key}" for typed in TYPED for key in keys(typed)
               if key not in documented}
    assert not missing, f"fields of the snapshot not in docs/snapshot.md: {sorted(missing)}"


# ---- as the devices judge ---------------------------------------------------------

def test_ages_freshness_and_counters_are_the_devices_own(make_app: Any) -> None:
    # m2 goes silent from 20 to 120 ms: stale, lost, then back; at each cycle the
    # snapshot says what the device's own methods say
    clock = FakeClock()
    app: App = make_app(", sim: {silent: [[0.02, 0.12]]}", clock)
    system = app.system
    snapshot = system.snapshot()  # before configure: no bus yet, every age unknown
    assert snapshot["buses"] == {} and snapshot["devices"]["m2"]["age_s"] is None
    app.start()
    seen = set()
    for _ in range(300):
        app.loop.run(cycles=1)
        snapshot = system.snapshot()
        now = clock.now_ns()
        assert snapshot["monotonic_s"] == now / 1e9
        for device in system.devices:
            entry = snapshot["devices"][device.name]
            age = device.age_ns(now)
            assert entry["age_s"] == (None if age is None else age / 1e9)
            assert entry["has_fresh_rx"] is device.has_fresh_rx(now)
            counters = device.counters()
            assert (entry["missed"], entry["stale_events"], entry["lost_events"],
                    entry["recoveries"]) == (counters.missed, counters.stale_events,
                                             counters.lost_events, counters.recoveries)
            assert entry["health"] == device.health_state.value
            assert entry["fault"] == device.fault
            assert entry["faults"] == device.faults
            for stream in device.streams:
                age = stream.freshness.age_ns(now)
                assert entry["streams"][stream.name]["age_s"] == (None if age is None else age / 1e9)
        bus = snapshot["buses"]["can0"]
        assert bus["has_fresh_rx"] is all(d.has_fresh_rx(now) for d in system.devices)
        seen.add(snapshot["devices"]["m2"]["health"])
    assert seen == {"ok", "stale", "lost"}
    assert snapshot["devices"]["m2"]["recoveries"] >= 1


# ---- time --------------------------------------------------------------------------

def test_each_snapshot_carries_wall_clock_and_monotonic_time(running: App) -> None:
    before = datetime.now(timezone.utc).timestamp()
    snapshot = running.snapshot()
    after = datetime.now(timezone.utc).timestamp()
    assert before <= snapshot["unix_s"] <= after
    parsed = datetime.fromisoformat(snapshot["time"])
    assert snapshot["time"].endswith("Z") and parsed.utcoffset() is not None
    assert parsed.utcoffset().total_seconds() == 0  # type: ignore[union-attr]
    assert abs(parsed.timestamp() - snapshot["unix_s"]) < 1e-6
    assert snapshot["monotonic_s"] == running.system.clock.now_ns() / 1e9


def test_iso_utc() -> None:
    assert iso_utc(0.25) == "1970-01-01T00:00:00.250000Z"
    assert iso_utc(1_738_324_800.0) == "2025-01-31T12:00:00.000000Z"


# ---- strict JSON -------------------------------------------------------------------

def strict_loads(text: str) -> Any:
    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} in the JSON")

    return json.loads(text, parse_constant=refuse)


def numeric_paths(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Every place a number is (an int may be a float another time), bools aside."""
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield path
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from numeric_paths(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from numeric_paths(item, (*path, index))


def at(value: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        value = value[key]
    return value


def put(value: Any, path: tuple[Any, ...], new: Any) -> None:
    at(value, path[:-1])[path[-1]] = new


def test_a_non_finite_float_anywhere_is_null_in_the_json(running: App) -> None:
    snapshot = running.snapshot()
    paths = list(numeric_paths(snapshot))
    assert len(paths) > 200  # devices, streams, joints, buses, loop, queries, timing
    for path, bad in zip(paths, itertools.cycle((math.nan, math.inf, -math.inf))):
        broken = copy.deepcopy(snapshot)
        put(broken, path, bad)
        line = to_json(broken)
        assert "\n" not in line
        assert at(strict_loads(line), path) is None, path
    # all at once, and inside a list and a tuple too
    broken = copy.deepcopy(snapshot)
    for path in paths:
        put(broken, path, math.nan)
    broken["shutdown_errors"] = [math.inf, (math.nan, 1.5)]  # type: ignore[list-item]
    parsed = strict_loads(to_json(broken))
    assert parsed["shutdown_errors"] == [None, [None, 1.5]]
    assert all(at(parsed, path) is None for path in paths)


def test_non_finite_values_at_their_sources_never_reach_the_json(
        running: App, monkeypatch: pytest.MonkeyPatch) -> None:
    system = running.system
    for device in system.devices:
        for index, local in enumerate(device.state):
            device.state[local] = (math.nan, math.inf, -math.inf)[index % 3]
        for local in device.commands:
            device.commands[local] = math.inf
    bus = system.buses["can0"]
    monkeypatch.setattr(bus.counters, "wire_bits", math.inf)
    real_stats = running.loop.stats

    def stats() -> LoopStats:
        out = real_stats()
        out.update(rate_hz=math.nan, period_p50_us=math.inf, period_p99_us=-math.inf,
                   period_max_us=math.nan, target_hz=math.inf)
        return out

    monkeypatch.setattr(running.loop, "stats", stats)
    running.realtime.applied["cpu_latency_us"] = math.nan
    snapshot = running.snapshot()
    # the interfaces are made None in the snapshot itself, as before
    for name, device in snapshot["devices"].items():
        for local, spec in system.device(name).state_specs.items():
            if spec.scope != "joint":
                assert device[local] is None, (name, local)  # type: ignore[literal-required]
    for joint in snapshot["joints"].values():
        assert joint["position"] is None and joint["command_position"] is None  # type: ignore[typeddict-item]
    parsed = strict_loads(to_json(snapshot))
    assert parsed["buses"]["can0"]["wire_bits"] is None
    assert parsed["buses"]["can0"]["load_percent_measured"] is None
    assert parsed["loop"]["rate_hz"] is None and parsed["loop"]["period_p99_us"] is None
    assert parsed["timing"]["applied"]["cpu_latency_us"] is None


def test_finite_leaves_everything_else_alone() -> None:
    value = {"a": [1, 2.5, True, None, "x", {"b": math.nan}], "c": (math.inf,)}
    assert finite(value) == {"a": [1, 2.5, True, None, "x", {"b": None}], "c": [None]}
    assert to_json({"a": 1.0}) == '{"a":1.0}'
