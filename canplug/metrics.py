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
           "snapshot_metrics"]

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
# "percent": % -> ratio).

_Spec = tuple[str, str, str]

_LOOP: dict[str, _Spec] = {
    "target_hz": ("canplug_loop_target_rate_hz", "gauge", "Loop rate asked for."),
    "rate_hz": ("canplug_loop_rate_hz", "gauge", "Loop rate achieved over the run."),
    "cycles": ("canplug_loop_cycles", "counter", "Control cycles run."),
    "overruns": ("canplug_loop_overruns", "counter", "Cycles that ended after the next was due."),
    "read_errors": ("canplug_loop_read_errors", "counter", "Cycles whose read() did not return OK."),
    "write_errors": ("canplug_loop_write_errors", "counter",
                     "Cycles whose write() did not return OK."),
    "period_p50_us": ("canplug_loop_period_p50_seconds", "us", "Median cycle period."),
    "period_p99_us": ("canplug_loop_period_p99_seconds", "us", "99th percentile cycle period."),
    "period_max_us": ("canplug_loop_period_max_seconds", "us", "Longest cycle period."),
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

_HEALTH_STATES = ("ok", "stale", "lost")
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


def snapshot_metrics(snapshot: Snapshot, state_interfaces: Mapping[str, Iterable[str]] | None = None,
                     age_s: float | None = None,
                     pause: Callable[[], object] | None = None) -> list[Metric]:
    """The metric families of one snapshot.

    ``state_interfaces`` names, per device, its device-scope state interfaces
    (``temperature``), which the snapshot puts among the device's counters:
    they are served as ``canplug_device_state{device,interface}``; without it,
    any unnamed numeric device field is. ``age_s``: how old the snapshot is.
    ``pause`` is called after each device, joint and bus (to let other
    threads run)."""
    pause = pause if pause is not None else _nothing
    out = _Families()
    if age_s is not None:
        out.add("canplug_snapshot_age_seconds", "gauge",
                "How old the snapshot these values come from is.", {}, age_s)
    for key, value in snapshot.items():
        if key == "loop":
            _section(out, value, _LOOP, {}, set(), "loop")
        elif key == "lifecycle":
            _states(out, "canplug_lifecycle", "The system's lifecycle state.", {},
                    _LIFECYCLE_STATES, value)
        elif key == "devices":
            for name, device in value.items():
                _device(out, name, device, None if state_interfaces is None
                        else set(state_interfaces.get(name, ())))
                pause()
        elif key == "joints":
            for joint, entry in value.items():
                _joint(out, joint, entry)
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


def _nothing() -> None:
    return None


def _yield_gil() -> None:
    time.sleep(0)  # releases the GIL: a loop thread that wants it takes it now


def _device(out: _Families, name: str, device: Mapping[str, Any],
            interfaces: set[str] | None) -> None:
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
            out.add("canplug_device_state", "gauge", "A device-scope state interface.",
                    {**labels, "interface": key}, float(value))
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


def _joint(out: _Families, joint: str, entry: Mapping[str, Any]) -> None:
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
        elif key.startswith("command_"):
            if number is not None:
                out.add("canplug_joint_command", "gauge", "A joint's command interface.",
                        {**labels, "interface": key.removeprefix("command_")}, number)
        elif isinstance(value, Mapping):
            _unknown(out, f"joints.{joint}.{key}", value)
        elif number is not None:
            out.add("canplug_joint_state", "gauge", "A joint's state interface.",
                    {**labels, "interface": key}, number)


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
                    out.add("canplug_timing_applied", "gauge",
                            "A timing setting the OS took, in its configuration units.",
                            {"setting": str(setting)}, number)
        elif key != "warnings":
            _unknown(out, f"timing.{key}", value)


class SnapshotCollector:
    """A Prometheus collector serving the newest published snapshot.

    :meth:`publish` (the loop's side) only keeps a reference; :meth:`collect`
    (the HTTP thread's) translates it. A published snapshot must not be
    changed afterwards (``App.snapshot()`` builds a new one each time)."""

    def __init__(self, state_interfaces: Mapping[str, Iterable[str]] | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._interfaces = ({name: tuple(names) for name, names in state_interfaces.items()}
                            if state_interfaces is not None else None)
        self._clock = clock
        self._newest: tuple[Snapshot, float] | None = None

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
                                       pause=_yield_gil):
            _yield_gil()
            yield family


class _Quiet(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        """No line per request on stderr."""


class _Server(ThreadingMixIn, WSGIServer):
    daemon_threads = True  # a scrape in progress does not hold the exit


class MetricsServer:
    """An HTTP server of ``/metrics`` on ``host:port`` (port 0: any free one),
    in a thread of its own, for the snapshots given to :meth:`publish`."""

    def __init__(self, port: int, *, host: str = "127.0.0.1",
                 state_interfaces: Mapping[str, Iterable[str]] | None = None) -> None:
        require_prometheus()
        from prometheus_client import CollectorRegistry, make_wsgi_app

        self.collector = SnapshotCollector(state_interfaces)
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
