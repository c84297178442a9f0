"""Prometheus metrics: ``canplug run --metrics-port`` scraped over HTTP
during a simulated run, and the translation of snapshots into metrics."""

from __future__ import annotations

import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from typing import IO, Any
from pathlib import Path

import pytest

from canplug import FakeClock, Registry
from canplug.app import build_app
from canplug.cli import main

from conftest import EXAMPLES

from canplug.metrics import MetricsServer, SnapshotCollector

# Every test but the one about its absence needs prometheus-client (the
# `metrics` extra, in `dev` too): without it they skip.
needs_prometheus = pytest.mark.skipif(
    __import__("importlib").util.find_spec("prometheus_client") is None,
    reason="prometheus-client is not installed (pip install \"canplug[metrics]\")")

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]
_DEADLINE_S = 120.0  # only so that a broken run fails instead of hanging; never a timing check


def _parse(text: str) -> tuple[Samples, dict[str, str]]:
    """(sample name + sorted labels -> value, family name -> type)."""
    from prometheus_client.parser import text_string_to_metric_families

    samples: Samples = {}
    types: dict[str, str] = {}
    for family in text_string_to_metric_families(text):
        types[family.name] = family.type
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return samples, types


def _scrape(url: str) -> tuple[Samples, dict[str, str]]:
    with urllib.request.urlopen(url, timeout=30) as response:
        assert response.status == 200
        assert response.headers["Content-Type"].startswith("text/plain")
        return _parse(response.read().decode("utf-8"))


def _exposition(snapshot: dict[str, object], interfaces: dict[str, list[str]] | None = None,
                units: Any = None, joint_units: Any = None) -> str:
    from prometheus_client import CollectorRegistry, generate_latest

    collector = SnapshotCollector(interfaces, units=units, joint_units=joint_units)
    collector.publish(snapshot)
    registry = CollectorRegistry(auto_describe=False)
    registry.register(collector)
    return generate_latest(registry).decode("utf-8")


def _snapshot(tmp_path: Path, registry: Registry, example: str) -> tuple[dict[str, object],
                                                                           dict[str, list[str]]]:
    import re

    text = (EXAMPLES / f"{example}.yaml").read_text(encoding="utf-8")
    text = re.sub(r"channel: ([\w-]+)", lambda m: f"channel: {m.group(1)}-m{tmp_path.name}", text)
    config = tmp_path / f"{example}.yaml"
    config.write_text(text, encoding="utf-8")
    app = build_app(config, registry, clock=FakeClock())
    try:
        app.start()
        app.loop.run(cycles=200)
        snapshot = app.snapshot()
    finally:
        app.stop()
    interfaces = {d.name: [n for n, s in d.state_specs.items() if s.scope == "device"]
                  for d in app.system.devices}
    _snapshot.units = {d.name: dict(d.state_units) for d in app.system.devices}  # type: ignore[attr-defined]
    return snapshot, interfaces


@pytest.fixture
def free_run(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``canplug run examples/arm4.yaml --metrics-port 0`` in a subprocess, and
    the URL it says it serves."""
    out = (tmp_path / "run.jsonl").open("w", encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, "-m", "canplug", "run", str(EXAMPLES / "arm4.yaml"), "--json",
         "--duration", "600", "--status-interval", "0.05", "--metrics-port", "0"],
        stdout=out, stderr=subprocess.PIPE, text=True)
    reader: threading.Thread | None = None
    try:
        assert proc.stderr is not None
        # A thread reads stderr: select() on a buffered text pipe misses the
        # lines already read into the buffer, so it could wait past the URL.
        lines_q: queue.Queue[str | None] = queue.Queue()

        def pump(stream: IO[str]) -> None:
            for text in stream:
                lines_q.put(text)
            lines_q.put(None)

        reader = threading.Thread(target=pump, args=(proc.stderr,), daemon=True)
        reader.start()
        url = None
        end = time.monotonic() + _DEADLINE_S
        lines = []
        while url is None and time.monotonic() < end:
            try:
                line = lines_q.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break  # the run ended before serving
            lines.append(line)
            if line.startswith("metrics: serving "):
                url = line.split()[-1]
        assert url is not None, f"no metrics URL printed: {lines}"
        assert url.startswith("http://127.0.0.1:") and url.endswith("/metrics")
        yield proc, url
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=_DEADLINE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if reader is not None:
            reader.join(timeout=_DEADLINE_S)  # EOF follows the exit
        if proc.stderr is not None and (reader is None or not reader.is_alive()):
            proc.stderr.close()
        out.close()


def _value(samples: Samples, name: str, **labels: str) -> float:
    return samples[(name, tuple(sorted(labels.items())))]


@needs_prometheus
def test_a_live_run_is_scraped_and_its_counters_grow(
        free_run: tuple[subprocess.Popen[str], str]) -> None:
    proc, url = free_run
    grown = ["canplug_loop_cycles_total", "canplug_device_rx_frames_total",
             "canplug_device_tx_frames_total", "canplug_bus_tx_frames_total",
             "canplug_stream_rx_frames_total"]
    labels = {"canplug_loop_cycles_total": {}, "canplug_device_rx_frames_total": {"device": "elbow"},
              "canplug_device_tx_frames_total": {"device": "elbow"},
              "canplug_bus_tx_frames_total": {"bus": "arm"},
              "canplug_stream_rx_frames_total": {"device": "elbow", "stream": "reply"}}
    end = time.monotonic() + _DEADLINE_S
    first, types = _scrape(url)
    while time.monotonic() < end:  # until the loop has published a snapshot with frames
        if first.get(("canplug_device_rx_frames_total", (("device", "elbow"),)), 0) > 0:
            break  # (before the first snapshot is published, nothing is served)
        time.sleep(0.05)
        first, types = _scrape(url)
    for name in grown:
        assert _value(first, name, **labels[name]) > 0, name
    second = first
    while time.monotonic() < end:  # a later snapshot: every one of them larger
        second, _ = _scrape(url)
        if all(_value(second, n, **labels[n]) > _value(first, n, **labels[n]) for n in grown):
            break
        time.sleep(0.05)
    for name in grown:
        assert _value(second, name, **labels[name]) > _value(first, name, **labels[name]), name
    assert proc.poll() is None, "the run ended while being scraped"
    # the names and types Prometheus expects
    assert types["canplug_device_rx_frames"] == "counter"
    assert types["canplug_bus_load_ratio"] == "gauge"
    assert 0 < _value(second, "canplug_bus_load_ratio", bus="arm") < 1.5
    assert _value(second, "canplug_lifecycle", state="active") == 1
    health = {s: _value(second, "canplug_device_health", device="wrist", state=s)
              for s in ("ok", "stale", "lost")}
    assert sorted(health.values()) == [0, 0, 1]
    assert _value(second, "canplug_loop_rate_hertz") > 0
    assert types["canplug_loop_period_seconds"] == "summary"
    assert ("canplug_stream_age_seconds", (("device", "wrist"), ("stream", "reply"))) in second
    assert _value(second, "canplug_snapshot_age_seconds") >= 0
    assert not any(name == "canplug_snapshot_value" for name, _ in second)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=_DEADLINE_S) == 130


@needs_prometheus
@pytest.mark.parametrize("example", ["arm4", "odrive2", "quadruped"])
def test_every_snapshot_field_has_a_proper_name(tmp_path: Path, registry: Registry,
                                                example: str) -> None:
    # A numeric field no table names would be served as canplug_snapshot_value{path}:
    # a field added to the snapshot fails here until it gets a name and a type.
    snapshot, interfaces = _snapshot(tmp_path, registry, example)
    samples, types = _parse(_exposition(snapshot, interfaces))
    unnamed = sorted(dict(labels)["path"] for name, labels in samples
                     if name == "canplug_snapshot_value")
    assert unnamed == []
    for family, kind in types.items():  # counters are *_total in the exposition, gauges not
        assert kind in ("counter", "gauge", "summary"), family
        assert family.startswith("canplug_")
        if kind == "gauge":
            assert not family.endswith("_total"), family
        # rates in hertz, never _hz; one unit per metric: no mixed family left
        assert not family.endswith("_hz"), family
        assert family not in ("canplug_joint_state", "canplug_joint_command",
                              "canplug_device_state", "canplug_timing_applied"), family
    assert types["canplug_loop_period_seconds"] == "summary"
    # each metric with an `interface` label has one unit: the ages, in seconds
    mixed = {name for name, labels in samples if "interface" in dict(labels)}
    assert mixed <= {"canplug_joint_interface_age_seconds"}, mixed


@needs_prometheus
def test_the_snapshot_values_are_served(tmp_path: Path, registry: Registry) -> None:
    snapshot, interfaces = _snapshot(tmp_path, registry, "quadruped")
    units = _snapshot.units  # type: ignore[attr-defined]
    samples, types = _parse(_exposition(snapshot, interfaces, units))
    devices = snapshot["devices"]
    assert isinstance(devices, dict)
    power = devices["power"]
    assert _value(samples, "canplug_device_rx_frames_total", device="power") == power["rx"]
    # one metric per interface, its unit in its name (Prometheus' base units)
    assert _value(samples, "canplug_device_firmware_minor", device="power") == 4
    assert _value(samples, "canplug_device_bus_voltage_volts", device="power") == power["bus_voltage"]
    assert _value(samples, "canplug_device_current_amperes", device="power") == power["current"]
    assert _value(samples, "canplug_device_temperature_celsius", device="power") == \
        power["temperature"]
    assert _value(samples, "canplug_device_state_of_charge_ratio", device="power") == \
        pytest.approx(power["state_of_charge"] / 100)
    assert _value(samples, "canplug_device_temperature_celsius", device="fl_hip") == \
        devices["fl_hip"]["temperature"]
    imu = devices["imu"]
    assert _value(samples, "canplug_device_orientation_w", device="imu") == imu["orientation.w"]
    assert _value(samples, "canplug_device_angular_velocity_z_radians_per_second", device="imu") \
        == imu["angular_velocity.z"]
    assert _value(samples, "canplug_device_linear_acceleration_z_meters_per_second_squared",
                  device="imu") == imu["linear_acceleration.z"]
    assert types["canplug_device_bus_voltage_volts"] == "gauge"
    assert _value(samples, "canplug_query_answers_total", device="power", query="firmware") == \
        power["queries"]["firmware"]["answered"]
    assert _value(samples, "canplug_device_info", device="imu", type="canplug_imu", node_id="1",
                  joint="imu", bus="front") == 1
    buses = snapshot["buses"]
    assert isinstance(buses, dict)
    assert _value(samples, "canplug_bus_load_ratio", bus="rear") == pytest.approx(
        buses["rear"]["load_percent_measured"] / 100)
    loop = snapshot["loop"]
    assert isinstance(loop, dict)
    # the period as a summary: quantiles 0.5, 0.99 and 1 (the longest), its count and sum
    assert _value(samples, "canplug_loop_period_seconds", quantile="0.5") == pytest.approx(
        loop["period_p50_us"] / 1e6)
    assert _value(samples, "canplug_loop_period_seconds", quantile="0.99") == pytest.approx(
        loop["period_p99_us"] / 1e6)
    assert _value(samples, "canplug_loop_period_seconds", quantile="1") == pytest.approx(
        loop["period_max_us"] / 1e6)
    assert _value(samples, "canplug_loop_period_seconds_count") == loop["cycles"] - 1
    assert _value(samples, "canplug_loop_period_seconds_sum") == pytest.approx(loop["elapsed_s"])
    assert types["canplug_loop_period_seconds"] == "summary"
    assert _value(samples, "canplug_loop_rate_hertz") == loop["rate_hz"]
    joints = snapshot["joints"]
    assert isinstance(joints, dict)
    fl_hip = joints["fl_hip"]
    assert _value(samples, "canplug_joint_position_radians", joint="fl_hip") == fl_hip["position"]
    assert _value(samples, "canplug_joint_velocity_radians_per_second", joint="fl_hip") == \
        fl_hip["velocity"]
    assert _value(samples, "canplug_joint_effort_newton_meters", joint="fl_hip") == fl_hip["effort"]
    assert _value(samples, "canplug_joint_command_position_radians", joint="fl_hip") == \
        fl_hip["command_position"]


@needs_prometheus
def test_an_unknown_field_is_still_served() -> None:
    samples, _ = _parse(_exposition({"devices": {"a": {"rx": 3, "new_counter": 7,
                                                       "streams": {}}},
                                     "brand_new": {"x": 1.5}}, {"a": []}))
    assert _value(samples, "canplug_device_rx_frames_total", device="a") == 3
    assert _value(samples, "canplug_snapshot_value", path="devices.a.new_counter") == 7
    assert _value(samples, "canplug_snapshot_value", path="brand_new.x") == 1.5


@needs_prometheus
def test_nothing_is_served_before_the_first_snapshot_then_the_newest() -> None:
    with MetricsServer(0) as server:
        assert server.url == f"http://127.0.0.1:{server.port}/metrics"
        samples, _ = _scrape(server.url)
        assert samples == {}
        server.publish({"loop": {"cycles": 5}})
        server.publish({"loop": {"cycles": 9}})
        samples, _ = _scrape(server.url)
        assert _value(samples, "canplug_loop_cycles_total") == 9


def test_metrics_without_prometheus_client_is_one_line(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "prometheus_client", None)  # import fails
    status = main(["run", str(EXAMPLES / "arm4.yaml"), "--duration", "0", "--metrics-port", "0"])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and 'pip install "canplug[metrics]"' in err, err


@needs_prometheus
def test_a_port_in_use_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "arm.yaml"
    config.write_text((EXAMPLES / "arm4.yaml").read_text(encoding="utf-8").replace(
        "channel: canplug-arm4", f"channel: busy-{tmp_path.name}"), encoding="utf-8")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        status = main(["run", str(config), "--duration", "0", "--json", "--metrics-port", str(port)])
    captured = capsys.readouterr()
    assert status == 1
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"--metrics-port {port}" in errors[0], captured.err
    assert "Traceback" not in captured.err


def test_a_bad_port_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(EXAMPLES / "arm4.yaml"), "--metrics-port", "70000"]) == 2
    assert "expected a port number 0..65535" in capsys.readouterr().err


@needs_prometheus
def test_the_last_scrape_sees_the_final_snapshot(tmp_path: Path) -> None:
    """Scraped until the process is gone: the last answer is the finalized
    system's (its final snapshot is served until a scrape has seen it), with
    the units in the names."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "canplug", "run", str(EXAMPLES / "arm4.yaml"), "--json",
         "--duration", "1", "--status-interval", "0.1", "--metrics-port", "0",
         "--metrics-linger", "30"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        url = next(line.split()[-1] for line in proc.stderr if line.startswith("metrics: serving"))
        last: Samples | None = None
        end = time.monotonic() + _DEADLINE_S
        while time.monotonic() < end:
            try:
                last, _ = _scrape(url)
            except OSError:  # refused: the server is gone, the process exiting
                break
            time.sleep(0.2)  # a scrape interval longer than the run's last moments
        assert proc.wait(timeout=_DEADLINE_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    assert last is not None
    assert _value(last, "canplug_lifecycle", state="finalized") == 1
    assert _value(last, "canplug_lifecycle", state="active") == 0
    assert ("canplug_joint_command_kp_newton_meters_per_radian", (("joint", "j1"),)) in last
    assert ("canplug_device_temperature_celsius", (("device", "elbow"),)) in last
