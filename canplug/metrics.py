"""Prometheus metrics of a running system, served from the snapshots the
control loop already publishes.

``canplug run CONFIG --metrics-port PORT`` serves, on 127.0.0.1, every
counter and gauge of the status snapshot (``canplug run --json``'s lines)
with Prometheus' naming conventions: counters end in ``_total``, units are in
the names (``_seconds``, ``_ratio``, ``_hz``, ``_bits_total``), labels say
which device, bus, stream, query or joint (``canplug_device_rx_frames_total
{device="elbow"}``, ``canplug_bus_load_ratio{bus="arm"}``,
``canplug_device_health{device="elbow",state="ok"} 1``).

Collection costs the loop nothing: the HTTP thread never reads live engine
state. The loop's status refresh builds a snapshot (every
``--status-interval``) and hands it to :meth:`SnapshotCollector.publish`,
which keeps a reference to the newest (one assignment); a scrape translates
that snapshot, which nobody changes once published. So the values are as old
as the newest snapshot (``canplug_snapshot_age_seconds`` says how old).

A numeric field of the snapshot this module does not know (a field added
later) is still served, as ``canplug_snapshot_value{path="..."}`` of type
unknown, until it is given a proper name here.

Needs the ``metrics`` extra (``pip install "canplug[metrics]"``,
prometheus-client); :func:`require_prometheus` says so in one line.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from socketserver import ThreadingMixIn
from typing import TYPE_CHECKING, Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from canplug.errors import ConfigError

if TYPE_CHECKING:
    from prometheus_client.metrics_core import Metric

__all__ = ["INSTALL_HINT", "require_prometheus", "SnapshotCollector", "MetricsServer",
           "snapshot_metrics", "metric_name", "Units"]

INSTALL_HINT = 'pip install "canplug[metrics]"'

Snapshot = Mapping[str, Any]
"""A status snapshot as ``App.snapshot()`` returns it (JSON-ready dicts)."""


def require_prometheus() -> None:
    """Raise :class:`ConfigError` (one line naming the extra) when
    prometheus-client is not installed."""
    try:
        import prometheus_client  # noqa: F401
    except ImportError:
        raise ConfigError(f"--metrics-port needs prometheus-client, which is not installed: "
                          f"{INSTALL_HINT}") from None


# ---- what each snapshot field is ----------------------------------------------
# field -> (metric name, kind, help); kind: "counter" (name without _total), "gauge",
# "flag" (a bool as 0/1), or a scale factor for gauges in other units ("us": µs -> s,
# "ns": ns -> s, "percent": % -> ratio).

_Spec = tuple[str, str, str]

_LOOP: dict[str, _Spec] = {
    "target_hz": ("canplug_loop_target_rate_hertz", "gauge", "Loop rate asked for."),
    "rate_hz": ("canplug_loop_rate_hertz", "gauge", "Loop rate achieved over the run."),
    "cycles": ("canplug_loop_cycles", "counter", "Control cycles run."),
    "overruns": ("canplug_loop_overruns", "counter", "Cycles that ended after the next was due."),
    "read_errors": ("canplug_loop_read_errors", "counter", "Cycles whose read() did not return OK."),
    "write_errors": ("canplug_loop_write_errors", "counter",
                     "Cycles whose write() did not return OK."),
    "elapsed_s": ("canplug_loop_elapsed_seconds", "gauge",
                  "Time from the first cycle's start to the newest one's."),
}

_TIME: dict[str, _Spec] = {
    "unix_s": ("canplug_snapshot_timestamp_seconds", "gauge",
               "Wall-clock time of the snapshot, seconds since the Unix epoch."),
    "monotonic_s": ("canplug_snapshot_monotonic_seconds", "gauge",
                    "The system clock's monotonic time of the snapshot."),
}

_DEVICE: dict[str, _Spec] = {
    "rx": ("canplug_device_rx_frames", "counter", "Frames taken from the device."),
    "tx": ("canplug_device_tx_frames", "counter", "Frames sent to the device."),
    "unsent": ("canplug_device_unsent_frames", "counter",
               "Frames of the device's cycles that did not go out."),
    "missed": ("canplug_device_missed_replies", "counter",
               "Expected replies (and failed queries) that did not come."),
    "late": ("canplug_device_late_replies", "counter",
             "Replies that came after the next frame owing one had gone out."),
    "stale_events": ("canplug_device_stale_events", "counter", "Stream transitions to stale."),
    "lost_events": ("canplug_device_lost_events", "counter", "Stream transitions to lost."),
    "recoveries": ("canplug_device_recoveries", "counter", "Stream recoveries to ok."),
    "clamped": ("canplug_device_clamped_values", "counter",
                "Command values clamped to their signal's range."),
    "rejected": ("canplug_device_rejected_commands", "counter",
                 "Commands not sent: a value out of range on a rejecting interface."),
    "duplicates": ("canplug_device_duplicate_frames", "counter", "Frames received twice."),
    "out_of_order": ("canplug_device_out_of_order_frames", "counter",
                     "Frames older than the newest taken."),
    "timestamp_steps": ("canplug_device_timestamp_steps", "counter",
                        "Steps of the receive timestamp clock."),
    "unmatched": ("canplug_device_unmatched_frames", "counter",
                  "Frames on the device's ids that matched no stream."),
    "malformed": ("canplug_device_malformed_frames", "counter", "Frames that did not decode."),
    "out_of_range_rx": ("canplug_device_out_of_range_frames", "counter",
                        "Frames carrying a value outside its signal's range."),
    "command_errors": ("canplug_device_command_errors", "counter",
                       "Commands the device type's conversion failed on."),
    "feedback_errors": ("canplug_device_feedback_errors", "counter",
                        "Frames the device type's conversion failed on."),
    "faults": ("canplug_device_fault_events", "counter", "Confirmed faults."),
    "fault_changes": ("canplug_device_fault_changes", "counter",
                      "Changes of a fault signal's value, confirmed or not."),
    "age_s": ("canplug_device_age_seconds", "gauge",
              "Age of the stalest health stream's newest frame."),
    "has_fresh_rx": ("canplug_device_fresh_rx", "flag",
                     "1 when every health stream's newest frame is younger than its stale timeout."),
    "transport_healthy": ("canplug_device_transport_healthy", "flag", "1 when the device's bus is healthy."),
}
_DEVICE_TEXT = {"type", "joint", "bus", "node_id", "health", "on_stale", "last_error", "fault",
                "fault_signals", "streams", "queries"}  # labels, states, or sections of their own

_STREAM: dict[str, _Spec] = {
    "age_s": ("canplug_stream_age_seconds", "gauge", "Age of the stream's newest frame."),
    "rx": ("canplug_stream_rx_frames", "counter", "Frames of the stream."),
    "coalesced": ("canplug_stream_coalesced_frames", "counter",
                  "Frames of the stream a drain found behind a newer one, not decoded."),
    "missed": ("canplug_stream_missed", "counter", "Replies or query answers that did not come."),
    "late": ("canplug_stream_late", "counter",
             "Replies that came after the next frame owing one had gone out."),
    "round_trip_s": ("canplug_stream_round_trip_seconds", "gauge",
                     "Running mean of the replies' round trip, send to drain."),
    "counts_for_health": ("canplug_stream_counts_for_health", "flag",
                          "1 when the stream's freshness makes the device's health."),
}

_QUERY: dict[str, _Spec] = {
    "sent": ("canplug_query_requests", "counter", "Query requests sent, retries included."),
    "answered": ("canplug_query_answers", "counter", "Answers in time."),
    "retries": ("canplug_query_retries", "counter", "Requests sent again after a timeout."),
    "failed": ("canplug_query_failures", "counter", "Rounds whose every attempt timed out."),
    "late": ("canplug_query_late_answers", "counter", "Answers after their timeout."),
    "send_errors": ("canplug_query_send_errors", "counter", "Requests the TX path refused."),
    "skipped": ("canplug_query_skipped_rounds", "counter", "Rounds never asked."),
    "in_flight": ("canplug_query_in_flight", "flag", "1 while a request awaits its answer."),
}

_BUS: dict[str, _Spec] = {
    "rx": ("canplug_bus_rx_frames", "counter", "Frames received (through the filters)."),
    "decoded": ("canplug_bus_decoded_frames", "counter", "Frames a device took."),
    "unknown_id": ("canplug_bus_unknown_id_frames", "counter", "Frames on no device's id."),
    "malformed": ("canplug_bus_malformed_frames", "counter", "Frames that did not decode."),
    "error_frames": ("canplug_bus_error_frames", "counter", "CAN error frames."),
    "remote": ("canplug_bus_remote_frames", "counter", "Remote (RTR) frames received."),
    "dispatch_errors": ("canplug_bus_dispatch_errors", "counter", "Frames a handler raised on."),
    "coalesced": ("canplug_bus_coalesced_frames", "counter",
                  "Frames a drain found older than another of their wire id and node, not decoded."),
    "filtered": ("canplug_bus_filtered_frames", "counter", "Frames the bus's filters rejected."),
    "rx_errors": ("canplug_bus_rx_errors", "counter", "Failed receive calls."),
    "rx_thread_errors": ("canplug_bus_rx_thread_errors", "counter",
                         "Exceptions the receive thread caught."),
    "tx": ("canplug_bus_tx_frames", "counter", "Frames sent."),
    "tx_errors": ("canplug_bus_tx_errors", "counter", "Frames the bus refused."),
    "tx_retries": ("canplug_bus_tx_retries", "counter", "Sends retried after a transient error."),
    "tx_wait_max_ns": ("canplug_bus_tx_wait_max_seconds", "ns",
                       "Longest a send waited for the TX path to take its frame."),
    "reopens": ("canplug_bus_reopens", "counter", "Times the bus was opened again."),
    "reopen_failures": ("canplug_bus_reopen_failures", "counter", "Failed reopen attempts."),
    "wire_bits": ("canplug_bus_wire_bits", "counter",
                  "Nominal bits of every frame received or sent (bus time used x bitrate)."),
    "deferred": ("canplug_bus_deferred_frames", "counter",
                 "Commands deferred by the per-cycle frame budget."),
    "tx_superseded": ("canplug_bus_tx_superseded_frames", "counter",
                      "Scheduled frames a newer plan replaced."),
    "tx_skipped": ("canplug_bus_tx_skipped_frames", "counter",
                   "Frames skipped past their plan's deadline."),
    "plans_overlong": ("canplug_bus_overlong_plans", "counter",
                       "Write plans longer than their deadline allowed."),
    "healthy": ("canplug_bus_healthy", "flag", "1 when the last receive and send succeeded."),
    "up": ("canplug_bus_up", "flag", "1 while the bus is open."),
    "rx_behind": ("canplug_bus_rx_behind", "flag",
                  "1 when reads keep ending with frames still queued (a backlog)."),
    "has_fresh_rx": ("canplug_bus_fresh_rx", "flag", "1 when every device of the bus has fresh feedback."),
    "load_percent_measured": ("canplug_bus_load_ratio", "percent",
                              "Bus load measured over the run (nominal bits / bitrate)."),
    "load_percent_budget": ("canplug_bus_budget_load_ratio", "percent",
                            "Bus load the configuration's budget expects."),
}
_BUS_TEXT = {"last_error", "rx_thread_error", "events",
             "transport_healthy",  # the same value as healthy
             "watchdog_trips"}  # the system's watchdog, served once as canplug_watchdog_trips_total

_ROS2: dict[str, _Spec] = {
    "command_messages": ("canplug_ros2_command_messages", "counter", "ROS 2 command messages received."),
    "commands_staged": ("canplug_ros2_commands_staged", "counter",
                        "Command interface values staged from ROS 2 commands."),
    "unknown_joints": ("canplug_ros2_unknown_joints", "counter",
                       "Joint names in ROS 2 commands that no device drives."),
    "other_bus_joints": ("canplug_ros2_other_bus_joints", "counter",
                         "Joint names in ROS 2 commands of the configuration's other buses (--bus)."),
    "refused": ("canplug_ros2_refused_values", "counter", "ROS 2 command values not finite."),
    "malformed": ("canplug_ros2_malformed", "counter", "ROS 2 command arrays or samples dropped."),
    "unsupported": ("canplug_ros2_unsupported_values", "counter",
                    "ROS 2 command values for an interface the joint lacks."),
    "command_publishers": ("canplug_ros2_command_publishers", "gauge", "Command publishers matched."),
    "state_subscribers": ("canplug_ros2_state_subscribers", "gauge", "Joint state subscribers matched."),
    "states_published": ("canplug_ros2_states_published", "counter", "Joint states written."),
    "states_superseded": ("canplug_ros2_states_superseded", "counter",
                          "Cycles whose states a newer cycle's replaced before they were written."),
    "dynamic_published": ("canplug_ros2_dynamic_published", "counter", "Dynamic joint states written."),
    "diagnostics_published": ("canplug_ros2_diagnostics_published", "counter",
                              "Diagnostic arrays written."),
    "watchdog_trips": ("canplug_ros2_watchdog_trips", "counter",
                       "Times the ROS 2 bridge applied the command watchdog."),
    "publish_errors": ("canplug_ros2_errors", "counter", "DDS writes and takes that failed."),
}

_PERIOD_QUANTILES = (("period_p50_us", "0.5"), ("period_p99_us", "0.99"), ("period_max_us", "1"))
"""The loop's period percentiles, as the quantiles of one summary
(``canplug_loop_period_seconds``; quantile 1 is the longest)."""

_UNIT_NAMES: dict[str, tuple[str, float]] = {
    "rad": ("radians", 1.0), "rad/s": ("radians_per_second", 1.0),
    "rad/s²": ("radians_per_second_squared", 1.0), "N·m": ("newton_meters", 1.0),
    "N·m/rad": ("newton_meters_per_radian", 1.0), "N·m·s/rad": ("newton_meter_seconds_per_radian", 1.0),
    "N": ("newtons", 1.0), "m": ("meters", 1.0), "m/s": ("meters_per_second", 1.0),
    "m/s²": ("meters_per_second_squared", 1.0), "V": ("volts", 1.0), "A": ("amperes", 1.0),
    "W": ("watts", 1.0), "°C": ("celsius", 1.0), "%": ("ratio", 0.01), "s": ("seconds", 1.0),
    "ms": ("seconds", 1e-3), "us": ("seconds", 1e-6), "µs": ("seconds", 1e-6), "Hz": ("hertz", 1.0),
    "deg": ("degrees", 1.0), "rev": ("revolutions", 1.0), "rpm": ("revolutions_per_minute", 1.0),
}
"""An interface's unit -> the metric name's unit suffix (Prometheus' base
units: a percentage becomes a ratio) and the factor to it."""
_JOINT_UNITS = {"position": "rad", "velocity": "rad/s", "effort": "N·m"}  # canplug's contract
_NOT_NAME = re.compile(r"[^a-zA-Z0-9_]")


def metric_name(prefix: str, interface: str, unit: str | None) -> tuple[str, float]:
    """The metric of one interface, its one unit in the name as Prometheus
    has it: ``canplug_joint`` + ``position`` in ``rad`` ->
    ``canplug_joint_position_radians``; ``orientation.x`` (no unit) ->
    ``..._orientation_x``; ``state_of_charge`` in ``%`` -> ``..._ratio``
    (values times 0.01). Returns the name and the factor to its unit."""
    base = f"{prefix}_{_NOT_NAME.sub('_', interface)}"
    if unit is None:
        return base, 1.0
    known = _UNIT_NAMES.get(unit)
    if known is None:  # a unit of its own: spelled out as well as a name can
        return f"{base}_{_NOT_NAME.sub('_', unit).strip('_').lower()}", 1.0
    suffix, factor = known
    return (base if base.endswith(f"_{suffix}") else f"{base}_{suffix}"), factor


_HEALTH_STATES = ("ok", "stale", "lost")
_DEVICE_NAMES = ({spec[0] for spec in _DEVICE.values()}
                 | {"canplug_device_info", "canplug_device_health", "canplug_device_fault_code",
                    "canplug_device_fault_signal_events", "canplug_device_fault_active"})
_JOINT_NAMES = {"canplug_joint_age_seconds", "canplug_joint_interface_age_seconds"}
_LIFECYCLE_STATES = ("unconfigured", "inactive", "active", "finalized")


class _Families:
    """The metric families of one scrape, created as first used."""

    def __init__(self) -> None:
        from prometheus_client.core import (CounterMetricFamily, GaugeMetricFamily,
                                            UnknownMetricFamily)

        self._types = {"counter": CounterMetricFamily, "gauge": GaugeMetricFamily,
                       "unknown": UnknownMetricFamily}
        self._families: dict[str, Any] = {}

    def add(self, name: str, kind: str, doc: str, labels: Mapping[str, str], value: float) -> None:
        family = self._families.get(name)
        if family is None:
            family = self._types[kind](name, doc, labels=list(labels))
            self._families[name] = family
        family.add_metric(list(labels.values()), float(value))

    def summary(self, name: str, doc: str, quantiles: Iterable[tuple[str, float]], count: float,
                total: float) -> None:
        """A summary: its quantiles (``"0.5"``, ...), ``_count`` and ``_sum``."""
        from prometheus_client.metrics_core import Metric

        family = Metric(name, doc, "summary")
        for quantile, value in quantiles:
            family.add_sample(name, {"quantile": quantile}, value)
        family.add_sample(f"{name}_count", {}, count)
        family.add_sample(f"{name}_sum", {}, total)
        self._families[name] = family

    def values(self) -> Iterable[Metric]:
        return self._families.values()


def _number(value: Any) -> float | None:
    """A snapshot value as a sample value: numbers (booleans 0/1); ``None``
    (unknown, or NaN written as null) and text give none."""
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    if isinstance(value, int | float):
        return float(value)
    return None


def _section(out: _Families, entry: Mapping[str, Any], table: Mapping[str, _Spec],
             labels: Mapping[str, str], skip: set[str], path: str,
             rest: Callable[[str, Any], bool] | None = None) -> None:
    for key, value in entry.items():
        spec = table.get(key)
        if spec is None:
            if key in skip or (rest is not None and rest(key, value)):
                continue
            _unknown(out, f"{path}.{key}", value)
            continue
        number = _number(value)
        if number is None:
            continue
        name, kind, doc = spec
        if kind == "us":
            number, kind = number / 1e6, "gauge"
        elif kind == "ns":
            number, kind = number / 1e9, "gauge"
        elif kind == "percent":
            number, kind = number / 100.0, "gauge"
        elif kind == "flag":
            kind = "gauge"
        out.add(name, kind, doc, labels, number)


def _unknown(out: _Families, path: str, value: Any) -> None:
    """A numeric field no table names, served as it is (nested ones too)."""
    if isinstance(value, Mapping):
        for key, inner in value.items():
            _unknown(out, f"{path}.{key}", inner)
        return
    number = _number(value)
    if number is not None:
        out.add("canplug_snapshot_value", "unknown",
                "A numeric snapshot field canplug's metrics do not name yet, by its path.",
                {"path": path}, number)


def _states(out: _Families, name: str, doc: str, labels: Mapping[str, str], states: Iterable[str],
            current: Any) -> None:
    """One 0/1 sample per possible state (the current one 1)."""
    for state in states:
        out.add(name, "gauge", doc, {**labels, "state": state}, 1.0 if current == state else 0.0)


Units = Mapping[str, Mapping[str, str | None]]
"""Per device (or joint), each of its interfaces' units."""


def snapshot_metrics(snapshot: Snapshot, state_interfaces: Mapping[str, Iterable[str]] | None = None,
                     age_s: float | None = None,
                     pause: Callable[[], object] | None = None, *,
                     units: Units | None = None, joint_units: Units | None = None) -> list[Metric]:
    """The metric families of one snapshot.

    ``state_interfaces`` names, per device, its device-scope state interfaces
    (``temperature``), which the snapshot puts among the device's counters:
    each is served as a metric of its own, its unit in its name
    (``canplug_device_temperature_celsius{device}``, see
    :func:`metric_name`; ``units``: per device, each interface's unit);
    without it, any unnamed numeric device field is. A joint's interfaces
    are ``canplug_joint_position_radians{joint}``, ...,
    ``canplug_joint_command_kp_newton_meters_per_radian{joint}``
    (``joint_units``: per joint, its state and ``command_*`` interfaces'
    units; position, velocity and effort are rad, rad/s and N·m without).
    ``age_s``: how old the snapshot is. ``pause`` is called after each
    device, joint and bus (to let other threads run)."""
    pause = pause if pause is not None else _nothing
    out = _Families()
    if age_s is not None:
        out.add("canplug_snapshot_age_seconds", "gauge",
                "How old the snapshot these values come from is.", {}, age_s)
    for key, value in snapshot.items():
        if key == "loop":
            _section(out, value, _LOOP, {}, {q for q, _ in _PERIOD_QUANTILES}, "loop")
            _period_summary(out, value)
        elif key == "lifecycle":
            _states(out, "canplug_lifecycle", "The system's lifecycle state.", {},
                    _LIFECYCLE_STATES, value)
        elif key == "devices":
            for name, device in value.items():
                _device(out, name, device, None if state_interfaces is None
                        else set(state_interfaces.get(name, ())),
                        {} if units is None else units.get(name, {}))
                pause()
        elif key == "joints":
            for joint, entry in value.items():
                _joint(out, joint, entry, {} if joint_units is None else joint_units.get(joint, {}))
                pause()
        elif key == "buses":
            for bus, entry in value.items():
                _section(out, entry, _BUS, {"bus": bus}, _BUS_TEXT, f"buses.{bus}")
                pause()
        elif key == "watchdog":
            _section(out, value, {
                "trips": ("canplug_watchdog_trips", "counter", "Command watchdog trips."),
                "tripped": ("canplug_watchdog_tripped", "flag", "1 while the watchdog holds the devices safe."),
                "held": ("canplug_watchdog_held", "flag",
                         "1 while the watchdog is held on purpose (a ROS 2 command publisher gone)."),
            }, {}, {"thread", "held_reason"}, "watchdog")
        elif key == "ros2":
            _section(out, value, _ROS2, {}, {"node", "domain_id", "held", "last_error"}, "ros2")
            out.add("canplug_ros2_held", "gauge",
                    "1 while the ROS 2 bridge holds the command watchdog.", {},
                    0.0 if value.get("held") is None else 1.0)
        elif key == "timing":
            _timing(out, value)
        elif key in _TIME:
            _section(out, {key: value}, _TIME, {}, set(), "")
        elif key in ("shutdown_errors", "time"):
            continue  # text
        else:
            _unknown(out, key, value)
    return list(out.values())


def _period_summary(out: _Families, loop: Mapping[str, Any]) -> None:
    """The loop's period as a Prometheus summary: its p50, p99 and longest
    over the recent window as quantiles 0.5, 0.99 and 1, ``_count`` the
    periods measured and ``_sum`` their total (seconds)."""
    cycles = _number(loop.get("cycles"))
    elapsed = _number(loop.get("elapsed_s"))
    if cycles is None or elapsed is None:
        return
    quantiles = [(q, float(v) / 1e6) for key, q in _PERIOD_QUANTILES
                 if (v := _number(loop.get(key))) is not None]
    out.summary("canplug_loop_period_seconds",
                "Time between cycle starts: the recent window's quantiles (1: the longest).",
                quantiles, max(0.0, cycles - 1), elapsed)


def _nothing() -> None:
    return None


def _yield_gil() -> None:
    time.sleep(0)  # releases the GIL: a loop thread that wants it takes it now


def _device(out: _Families, name: str, device: Mapping[str, Any],
            interfaces: set[str] | None, units: Mapping[str, str | None]) -> None:
    labels = {"device": name}
    out.add("canplug_device_info", "gauge", "A device: its type, node id, joint, bus (always 1).",
            {**labels, "type": str(device.get("type", "")), "node_id": str(device.get("node_id", "")),
             "joint": str(device.get("joint", "")), "bus": str(device.get("bus", ""))}, 1.0)
    _states(out, "canplug_device_health", "The device's health (1 for its current state).",
            labels, _HEALTH_STATES, device.get("health"))

    def state_interface(key: str, value: Any) -> bool:
        if interfaces is not None and key not in interfaces:
            return False
        if isinstance(value, bool) or not isinstance(value, int | float | type(None)):
            return False
        if value is not None:
            unit = units.get(key)
            metric, factor = metric_name("canplug_device", key, unit)
            if metric in _DEVICE_NAMES:  # an interface named as a metric of canplug's own
                metric, factor = metric_name("canplug_device_interface", key, unit)
            out.add(metric, "gauge", f"A device's state interface {key}"
                    + (f" ({unit})." if unit else "."), labels, float(value) * factor)
        return True

    _section(out, device, _DEVICE, labels, _DEVICE_TEXT, f"devices.{name}", state_interface)
    for stream, entry in device.get("streams", {}).items():
        stream_labels = {**labels, "stream": stream}
        _states(out, "canplug_stream_health", "A feedback stream's freshness (1 for its state).",
                stream_labels, _HEALTH_STATES, entry.get("health"))
        _section(out, entry, _STREAM, stream_labels, {"kind", "health"},
                 f"devices.{name}.streams.{stream}")
    for query, entry in device.get("queries", {}).items():
        _section(out, entry, _QUERY, {**labels, "query": query}, set(),
                 f"devices.{name}.queries.{query}")
    for signal, entry in device.get("fault_signals", {}).items():
        signal_labels = {**labels, "signal": signal}
        value = _number(entry.get("value"))
        if value is not None:
            out.add("canplug_device_fault_code", "gauge",
                    "A fault signal's confirmed value (0: none).", signal_labels, value)
        events = _number(entry.get("events"))
        if events is not None:
            out.add("canplug_device_fault_signal_events", "counter",
                    "Confirmed faults of one fault signal.", signal_labels, events)
        for fault in entry.get("active", ()):
            out.add("canplug_device_fault_active", "gauge", "A confirmed fault, active now (1).",
                    {**signal_labels, "fault": str(fault)}, 1.0)


def _joint(out: _Families, joint: str, entry: Mapping[str, Any],
           units: Mapping[str, str | None]) -> None:
    labels = {"joint": joint}
    for key, value in entry.items():
        if key == "ages_s":
            for interface, age in value.items():
                number = _number(age)
                if number is not None:
                    out.add("canplug_joint_interface_age_seconds", "gauge",
                            "Age of the frame a joint's state interface comes from.",
                            {**labels, "interface": interface}, number)
            continue
        number = _number(value)
        if key == "age_s":
            if number is not None:
                out.add("canplug_joint_age_seconds", "gauge", "Age of the joint's position.",
                        labels, number)
        elif isinstance(value, Mapping):
            _unknown(out, f"joints.{joint}.{key}", value)
        elif number is not None:
            local = key.removeprefix("command_")
            unit = units.get(key, _JOINT_UNITS.get(local))
            metric, factor = metric_name("canplug_joint", key, unit)
            if metric in _JOINT_NAMES:
                metric, factor = metric_name("canplug_joint_interface", key, unit)
            what = "command" if key.startswith("command_") else "state"
            out.add(metric, "gauge", f"A joint's {what} interface {local}"
                    + (f" ({unit})." if unit else "."), labels, number * factor)


def _timing(out: _Families, timing: Mapping[str, Any]) -> None:
    for key, value in timing.items():
        number = _number(value)
        if key in ("spin_threshold_us", "cycle_spin_threshold_us"):
            if number is not None:
                out.add(f"canplug_timing_{key.removesuffix('_us')}_seconds", "gauge",
                        "The clock's spin threshold (paced-frame waits, or the cycle wait).",
                        {}, number / 1e6)
        elif key == "applied":
            for setting, applied in value.items():
                number = _number(applied)
                if number is not None:  # None: the OS refused it
                    name = str(setting)
                    unit = "us" if name.endswith("_us") else None
                    metric, factor = metric_name("canplug_timing_applied",
                                                 name.removesuffix("_us"), unit)
                    out.add(metric, "gauge", f"The timing setting {name} as the OS took it.",
                            {}, number * factor)
        elif key != "warnings":
            _unknown(out, f"timing.{key}", value)


class SnapshotCollector:
    """A Prometheus collector serving the newest published snapshot.

    :meth:`publish` (the loop's side) only keeps a reference; :meth:`collect`
    (the HTTP thread's) translates it. A published snapshot must not be
    changed afterwards (``App.snapshot()`` builds a new one each time)."""

    def __init__(self, state_interfaces: Mapping[str, Iterable[str]] | None = None, *,
                 clock: Callable[[], float] = time.monotonic, units: Units | None = None,
                 joint_units: Units | None = None) -> None:
        self._interfaces = ({name: tuple(names) for name, names in state_interfaces.items()}
                            if state_interfaces is not None else None)
        self._units = units
        self._joint_units = joint_units
        self._clock = clock
        self._newest: tuple[Snapshot, float] | None = None
        self.final_scraped = threading.Event()
        """Set once a scrape has served a snapshot of a finalized system."""

    def publish(self, snapshot: Snapshot) -> None:
        """Make ``snapshot`` the one scrapes serve (one reference assignment)."""
        self._newest = (snapshot, self._clock())

    def collect(self) -> Iterator[Metric]:
        """The families of the newest snapshot (none before the first).

        The HTTP thread shares the GIL with the control loop: translating and
        formatting a snapshot of ten devices takes a few milliseconds of
        Python, which would hold the loop's wake-up for as long. So it lets
        the GIL go after each device and before each family it hands on (the
        exposition formats each as it comes): the loop waits for one
        family's work at most, not a scrape's."""
        newest = self._newest
        if newest is None:
            return
        snapshot, when = newest
        for family in snapshot_metrics(snapshot, self._interfaces, self._clock() - when,
                                       pause=_yield_gil, units=self._units,
                                       joint_units=self._joint_units):
            _yield_gil()
            yield family
        if snapshot.get("lifecycle") == "finalized":
            self.final_scraped.set()


class _Quiet(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        """No line per request on stderr."""


class _Server(ThreadingMixIn, WSGIServer):
    daemon_threads = True  # a scrape in progress does not hold the exit


class MetricsServer:
    """An HTTP server of ``/metrics`` on ``host:port`` (port 0: any free one),
    in a thread of its own, for the snapshots given to :meth:`publish`."""

    def __init__(self, port: int, *, host: str = "127.0.0.1",
                 state_interfaces: Mapping[str, Iterable[str]] | None = None,
                 units: Units | None = None, joint_units: Units | None = None) -> None:
        require_prometheus()
        from prometheus_client import CollectorRegistry, make_wsgi_app

        self.collector = SnapshotCollector(state_interfaces, units=units, joint_units=joint_units)
        registry = CollectorRegistry(auto_describe=False)
        registry.register(self.collector)
        self._httpd = make_server(host, port, make_wsgi_app(registry), _Server, handler_class=_Quiet)
        self.host = host
        self.port: int = self._httpd.server_address[1]
        """The port served (the one the OS chose, for port 0)."""
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="canplug-metrics",
                                        daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """Where the metrics are: ``http://127.0.0.1:PORT/metrics``."""
        return f"http://{self.host}:{self.port}/metrics"

    def publish(self, snapshot: Snapshot) -> None:
        """See :meth:`SnapshotCollector.publish`."""
        self.collector.publish(snapshot)

    def linger(self, timeout_s: float) -> bool:
        """Keep serving until a scrape has seen the final snapshot (a
        finalized system's), at most ``timeout_s``; whether one did."""
        return self.collector.final_scraped.wait(max(0.0, timeout_s))

    def close(self) -> None:
        """Stop serving and close the socket (idempotent)."""
        if self._thread.is_alive():
            self._httpd.shutdown()
            self._thread.join()
        self._httpd.server_close()

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
