"""The library's log: one record per transition (health, faults, bus loss and
reopen, watchdog, refused OS settings), named, and none per frame; ``canplug
run --log-file`` keeps them in full beside the stderr lines."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.config_model import TimingSpec
from canplug.realtime import RealtimeSettings
from canplug.sim import Simulation, simulate_system

from conftest import arm_yaml


def two_actuators(channel: str, m1: str = "", m2: str = "", bus: str = "") -> str:
    return (f"bus: {{name: can0, interface: virtual, channel: {channel}, bitrate: 1000000{bus}}}\n"
            "loop: {rate_hz: 1000}\n"
            "devices:\n"
            f"  - {{name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1{m1}}}\n"
            f"  - {{name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2{m2}}}\n"
            "simulate: true\n")


class Rig:
    """A system and its inline simulator under a fake clock, 1 ms cycles."""

    def __init__(self, text: str, registry: Registry, *, simulate: bool = True) -> None:
        self.clock = FakeClock()
        self.system = CanSystem(load_config_text(text), registry.device_types, clock=self.clock,
                                watchdog_thread=False)
        self.sim: Simulation | None = simulate_system(self.system) if simulate else None
        self.system.configure()
        self.system.activate()
        for device in self.system.devices:
            if f"{device.joint}/position" in self.system.command_interface_names:
                self.system.set_command(f"{device.joint}/position", 0.0)

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.clock.advance(0.001)
            self.system.read()
            self.system.write()
            if self.sim is not None:
                self.sim.pump()

    def close(self) -> None:
        self.system.shutdown()
        if self.sim is not None:
            self.sim.close()


@pytest.fixture
def rigs(registry: Registry) -> Iterator[list[Rig]]:
    made: list[Rig] = []
    yield made
    for rig in made:
        rig.close()


@pytest.fixture
def log(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.DEBUG, logger="canplug")
    return caplog


def canplug_records(caplog: pytest.LogCaptureFixture, text: str = "") -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name.startswith("canplug") and text in r.getMessage()]


def test_a_silent_device_logs_stale_lost_and_recovery_once_each(
        channel: str, registry: Registry, rigs: list[Rig], log: pytest.LogCaptureFixture) -> None:
    # m2 answers nothing from 50 to 650 ms: stale (20 ms), lost (500 ms), then back
    rig = Rig(two_actuators(channel, m2=", sim: {silent: [[0.05, 0.65]]}"), registry)
    rigs.append(rig)
    rig.run(900)
    m2 = [(r.levelname, r.getMessage()) for r in canplug_records(log, "device m2")
          if r.levelno >= logging.INFO]
    assert len(m2) == 3, m2
    (stale_level, stale), (lost_level, lost), (ok_level, ok) = m2
    assert stale_level == lost_level == "WARNING" and ok_level == "INFO"
    assert stale.startswith("device m2, stream reply: stale: ")
    assert re.match(r"device m2, stream reply: lost: no frame for [\d.]+ ms \(lost timeout 500\.0 ms\)$",
                    lost), lost
    assert re.match(r"device m2, stream reply: ok again \(was lost; not ok for [\d.]+ ms; 3 good frames\)$",
                    ok), ok
    assert all(r.name == "canplug.health" for r in canplug_records(log, "device m2"))
    # the healthy device: only its first ok, at DEBUG
    assert [(r.levelname, r.getMessage()) for r in canplug_records(log, "device m1")] == [
        ("DEBUG", "device m1, stream reply: ok (first frames)")]
    device = rig.system.device("m2")
    counters = device.counters()
    assert (counters.stale_events, counters.lost_events, counters.recoveries) == (1, 1, 1)


def test_a_healthy_run_logs_nothing_per_frame(
        channel: str, registry: Registry, rigs: list[Rig], log: pytest.LogCaptureFixture) -> None:
    rig = Rig(two_actuators(channel), registry)
    rigs.append(rig)
    rig.run(100)
    assert canplug_records(log)  # the first ok of each stream, at DEBUG
    log.clear()
    rig.run(2000)  # 4000 frames each way
    assert rig.system.device("m1").rx > 2000
    assert canplug_records(log) == []


def test_a_device_never_heard_from_is_logged_once(
        channel: str, registry: Registry, rigs: list[Rig], log: pytest.LogCaptureFixture) -> None:
    rig = Rig(arm_yaml(channel, 1).replace("simulate: true\n", ""), registry, simulate=False)
    rigs.append(rig)
    rig.run(400)
    assert canplug_records(log) == []  # not yet its lost timeout (500 ms)
    rig.run(2000)
    records = canplug_records(log, "device m1")
    assert [(r.levelname, r.getMessage()) for r in records] == [
        ("WARNING", "device m1, stream reply: lost: nothing received in 501.0 ms")]


def test_faults_confirmed_and_cleared_are_logged_once(
        channel: str, registry: Registry, rigs: list[Rig], log: pytest.LogCaptureFixture) -> None:
    rig = Rig(two_actuators(channel, m1=", sim: {fault: [[0.05, 1], [0.15, 0]]}"), registry)
    rigs.append(rig)
    rig.run(300)
    faults = [(r.levelname, r.getMessage()) for r in canplug_records(log) if r.name == "canplug.faults"]
    assert len(faults) == 2, faults
    assert faults[0][0] == "WARNING" and faults[0][1].startswith("device m1: fault ")
    assert "confirmed by 2 frames" in faults[0][1]
    assert faults[1][0] == "INFO" and re.match(r"device m1: fault \w+ cleared \(was .+\)$", faults[1][1])
    assert rig.system.device("m1").faults == 1


def test_bus_loss_failed_reopens_and_the_reopen_are_logged(
        channel: str, registry: Registry, rigs: list[Rig], log: pytest.LogCaptureFixture) -> None:
    rig = Rig(two_actuators(channel, bus=", inject: {down: [[0.05, 0.5]]}"), registry)
    rigs.append(rig)
    rig.run(1500)
    bus = [(r.levelname, r.getMessage()) for r in canplug_records(log) if r.name == "canplug.bus"]
    assert bus[0][1].startswith("bus can0 lost: ") and "reopening in 0.1 s" in bus[0][1]
    failed = [m for _, m in bus if "reopen failed" in m]
    counters = rig.system.buses["can0"].counters
    assert len(failed) == counters.reopen_failures >= 1
    assert bus[-1] == ("WARNING", "bus can0 reopened (reopen 1)")
    assert len(bus) == 2 + len(failed)


def test_watchdog_trips_are_logged(channel: str, registry: Registry, rigs: list[Rig],
                                   log: pytest.LogCaptureFixture) -> None:
    text = arm_yaml(channel, 1, extra="tx: {command_timeout_ms: 50}\n").replace("simulate: true\n", "")
    rig = Rig(text, registry, simulate=False)
    rigs.append(rig)
    rig.run(3)
    rig.clock.advance(0.060)
    assert rig.system.check_watchdog()
    assert not rig.system.check_watchdog()  # once per silence
    rig.run(1)
    records = [(r.levelname, r.getMessage()) for r in canplug_records(log) if r.name == "canplug.watchdog"]
    assert len(records) == 2, records
    assert records[0][0] == "WARNING" and records[0][1].startswith(
        "command watchdog fired: no write() for 60.0 ms (tx.command_timeout_ms 50)")
    assert records[1][0] == "INFO" and "re-enabled" in records[1][1]


def test_refused_os_settings_are_logged(tmp_path: Path, log: pytest.LogCaptureFixture) -> None:
    settings = RealtimeSettings(TimingSpec(cpu_latency_us=0), latency_device=str(tmp_path / "none"))
    warnings = settings.apply()
    settings.release()
    records = [r for r in canplug_records(log) if r.name == "canplug.realtime"
               and r.levelno == logging.WARNING]
    assert [r.getMessage() for r in records] == warnings
    assert warnings and warnings[0].startswith("timing.cpu_latency_us: not applied: cannot open")


# ---- canplug run --log-file ---------------------------------------------------------

def test_run_log_file_keeps_full_records_beside_the_stderr_lines(tmp_path: Path, channel: str) -> None:
    config = tmp_path / "silent.yaml"
    # m2 answers for 0.6 s first: on a loaded machine the first cycles can come
    # 0.1 s or more after the simulation's time zero, and a device silent from
    # its first cycle is "lost: nothing received", never "stale"
    config.write_text(two_actuators(f"{channel}-logfile", m2=", sim: {silent: [[0.6, 1.2]]}"),
                      encoding="utf-8")
    log_file = tmp_path / "run.log"
    result = subprocess.run(
        [sys.executable, "-m", "canplug", "run", config.name, "--duration", "2.0", "--json",
         "--log-file", log_file.name], cwd=tmp_path, capture_output=True, text=True, timeout=120,
        check=False)
    assert result.returncode == 0, result.stderr
    records = log_file.read_text(encoding="utf-8").splitlines()
    stamp = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z"
    assert all(re.match(rf"{stamp} (DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+ \[[^]]+\]: ", r)
               for r in records), records
    m2 = [r for r in records if "device m2, stream reply" in r]
    assert any(re.match(rf"{stamp} WARNING canplug.health \[MainThread\]: device m2, stream reply: "
                        r"stale: ", r) for r in m2), records
    assert any(" WARNING canplug.health [MainThread]: device m2, stream reply: lost: " in r for r in m2)
    assert any(" INFO canplug.health [MainThread]: device m2, stream reply: ok again " in r for r in m2)
    # stderr: the same warnings as one line each, the INFO records not (--log-level warning)
    assert "warning: canplug.health: device m2, stream reply: stale: " in result.stderr
    assert "ok again" not in result.stderr
    assert "Traceback" not in result.stderr


def test_run_log_file_that_cannot_be_written_is_one_error_line(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "canplug", "run", "x.yaml", "--log-file",
         str(tmp_path / "missing" / "run.log")], cwd=tmp_path, capture_output=True, text=True,
        timeout=60, check=False)
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--log-file" in lines[0]
    assert "cannot append to" in lines[0] and "No such file or directory" in lines[0]
