"""Hangs and tracebacks at the edges (issue 20, item 5): a bus injected down
at the start is the one line of a bus that cannot open; start and shutdown
are bounded whatever the frame timeout; an output nobody reads is refused
before anything runs; checking scales to 10,000 devices, and counts past a
bound are one line. Timeouts here bound a hang; nothing asserts a duration."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from canplug import CanSystem, FakeClock, Registry, load_config_text
from canplug.bus import CanBus
from canplug.errors import ConfigError, TransportError
from canplug.executor import FrameExecutor, WritePlan, bounded_timeout

from conftest import EXAMPLES

HANG_S = 60.0  # a safety net against a hang: never a measurement


def _canplug(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=HANG_S, check=False)


def _write(tmp_path: Path, text: str, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ---- a bus down at the start ---------------------------------------------------------------

def test_an_injected_down_window_over_the_start_is_the_line_of_a_bus_that_cannot_open(
        tmp_path: Path, channel: str) -> None:
    config = _write(tmp_path, f"bus: {{interface: virtual, channel: {channel}, "
                              "inject: {down: [[0, 5]]}}\n"
                              "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
                              "simulate: true\n")
    result = _canplug(tmp_path, "run", str(config), "--duration", "0.2")
    assert result.returncode == 1, result.stderr
    assert result.stderr.splitlines() == [
        f"error: cannot open CAN bus interface='virtual' channel='{channel}': cannot open the bus "
        "(injected: bus gone)"]


def test_a_bus_factory_that_raises_is_the_same_one_line(registry: Registry, channel: str) -> None:
    def factory(spec: Any) -> can.BusABC:
        raise RuntimeError("adapter unplugged")

    spec = load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                            "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n")
    system = CanSystem(spec, registry.device_types, bus_factory=factory, watchdog_thread=False)
    with pytest.raises(TransportError) as info:
        system.configure()
    assert str(info.value) == (f"cannot open CAN bus interface='virtual' channel='{channel}': "
                               "RuntimeError: adapter unplugged")


# ---- bounded whatever the frame timeout ----------------------------------------------------

class _RecordingBus(can.BusABC):
    """A bus that takes every frame and notes how long each send may wait."""

    def __init__(self) -> None:
        self.timeouts: list[float | None] = []
        super().__init__(channel="recording")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.timeouts.append(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


@pytest.mark.parametrize("delay_ns", [0, 100_000], ids=["unpaced", "paced"])
def test_a_send_never_waits_past_its_plans_deadline(delay_ns: int) -> None:
    clock = FakeClock()
    inner = _RecordingBus()
    bus = CanBus(inner, name="b", clock=clock)
    try:
        executor = FrameExecutor(bus, clock)
        frames = [can.Message(arbitration_id=i, data=b"\x00") for i in range(3)]
        deadline = clock.now_ns() + 1_000_000  # 1 ms, with a 10 s frame timeout
        executor.execute(WritePlan.of(frames, inter_frame_delay_ns=delay_ns,
                                      frame_timeout_ns=10_000_000_000, deadline_ns=deadline))
        assert inner.timeouts and all(t is not None and t <= 0.001 for t in inner.timeouts), \
            inner.timeouts
    finally:
        bus.close()
    assert bounded_timeout(10.0, None, 0) == 10.0
    assert bounded_timeout(10.0, 5_000_000, 4_000_000) == pytest.approx(0.001)
    assert bounded_timeout(10.0, 5_000_000, 6_000_000) == 0.0


class _FullBus(can.BusABC):
    """A TX path that stays full: every send waits its whole timeout, then fails."""

    def __init__(self) -> None:
        super().__init__(channel="full")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        time.sleep(min(timeout or 0.0, HANG_S))
        raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_start_and_shutdown_are_bounded_whatever_the_frame_timeout(registry: Registry) -> None:
    text = ("tx: {frame_timeout_ms: 10000}\n"
            "devices:\n" + "".join(f"  - {{name: m{i}, type: cubemars_ak80_9, node_id: {i}}}\n"
                                   for i in range(1, 5)))
    system = CanSystem(load_config_text(text), registry.device_types,
                       bus_factory=lambda spec: _FullBus(), watchdog_thread=False)
    done: list[str] = []

    def lifecycle() -> None:
        system.configure()
        system.activate()  # four enable frames, each waiting 10 s: bounded in all
        system.shutdown()  # four exit frames: the same
        done.append(system.lifecycle.value)

    worker = threading.Thread(target=lifecycle, daemon=True)
    worker.start()
    worker.join(HANG_S)  # four frames of 10 s each way would be 80 s
    assert not worker.is_alive(), "activation or shutdown waited the frame timeout per frame"
    assert done == ["finalized"]


@pytest.mark.parametrize("extra", ["options: {rx_queue_size: 1}", "inject: {send_errors: [[0, 100000]]}"],
                         ids=["python-can-queue-of-1", "tx-path-full"])
def test_run_with_a_10_s_frame_timeout_ends(tmp_path: Path, channel: str, extra: str) -> None:
    config = _write(tmp_path, f"bus: {{interface: virtual, channel: {channel}, {extra}}}\n"
                              "tx: {frame_timeout_ms: 10000}\n"
                              "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n"
                              "  - {name: m2, type: cubemars_ak80_9, node_id: 2}\n"
                              "simulate: true\n")
    result = _canplug(tmp_path, "run", str(config), "--duration", "1", "--json")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert json.loads(result.stdout.splitlines()[-1])["lifecycle"] == "finalized"


# ---- outputs nobody reads -------------------------------------------------------------------

ARM4 = EXAMPLES / "arm4.yaml"
FIFO_LINE = ("a FIFO that no process reads: writing to it would wait for a reader for ever; "
             "expected a regular file, or a FIFO whose reader is started first")


def _fifo(tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    os.mkfifo(path)
    return path


@pytest.fixture
def arm4(tmp_path: Path, channel: str) -> Path:
    return _write(tmp_path, ARM4.read_text(encoding="utf-8").replace("canplug-arm4", channel),
                  "arm4.yaml")


@pytest.mark.parametrize(("option", "name"), [("--record", "frames.blf"), ("--log-file", "log.txt")])
def test_run_refuses_an_output_fifo_nobody_reads_before_any_device_is_enabled(
        tmp_path: Path, arm4: Path, option: str, name: str) -> None:
    fifo = _fifo(tmp_path, name)
    result = _canplug(tmp_path, "run", str(arm4), "--duration", "1", option, str(fifo))
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines()[-1] == f"error: {option} {fifo}: {FIFO_LINE}"
    assert result.stdout == ""  # no status: the loop never ran


def test_a_fifo_with_a_reader_is_written(tmp_path: Path, arm4: Path) -> None:
    fifo = _fifo(tmp_path, "log.txt")
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader, there before canplug starts
    got = bytearray()
    done = threading.Event()

    def drain() -> None:
        while not done.is_set():
            try:
                got.extend(os.read(reader, 65536))
            except BlockingIOError:
                time.sleep(0.01)

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    try:
        result = _canplug(tmp_path, "run", str(arm4), "--duration", "0.3", "--log-file", str(fifo),
                          "--json")
    finally:
        done.set()
        thread.join(HANG_S)
        os.close(reader)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1])["lifecycle"] == "finalized"


def test_offline_tools_refuse_an_output_fifo_nobody_reads(tmp_path: Path, arm4: Path) -> None:
    log = tmp_path / "run.asc"
    recorded = _canplug(tmp_path, "run", str(arm4), "--duration", "0.2", "--record", str(log))
    assert recorded.returncode == 0, recorded.stderr
    for option, argv in (("--csv", ["replay", str(log), str(arm4), "--csv"]),
                         ("OUT", ["export-dbc", str(arm4)])):
        fifo = _fifo(tmp_path, f"out-{option.strip('-')}")
        result = _canplug(tmp_path, *argv, str(fifo))
        assert result.returncode == 2, (option, result.stderr)
        assert result.stderr.splitlines()[-1] == f"error: {option} {fifo}: {FIFO_LINE}"


# ---- checking scales; counts past the bound are one line -----------------------------------

def test_devices_of_one_type_share_their_compiled_codecs(registry: Registry) -> None:
    text = ("buses:\n" + "".join(f"  - {{name: b{b}, interface: virtual, channel: share-{b}}}\n"
                                 for b in range(10))
            + "loop: {rate_hz: 10}\ndevices:\n"
            + "".join(f"  - {{name: d{b}_{n}, type: cubemars_ak80_9, node_id: {n}, bus: b{b}}}\n"
                      for b in range(10) for n in range(1, 51)))
    system = CanSystem(load_config_text(text), registry.device_types, watchdog_thread=False)
    codecs = {id(route.codec) for device in system.devices for route in device.routes()}
    assert len(system.devices) == 500
    assert len(codecs) == 2  # MIT_Command and MIT_Reply, compiled once for all 500


def test_ten_thousand_devices_over_a_hundred_buses_are_checked(tmp_path: Path) -> None:
    lines = ["loop: {rate_hz: 1}", "buses:"]
    lines += [f"  - {{name: b{b}, interface: virtual, channel: big-{b}}}" for b in range(100)]
    lines.append("devices:")
    lines += [f"  - {{name: d{b}_{n}, type: cubemars_ak80_9, node_id: {n}, bus: b{b}}}"
              for b in range(100) for n in range(1, 101)]
    config = _write(tmp_path, "\n".join(lines) + "\n")
    result = _canplug(tmp_path, "check", str(config))  # took 70 s; the figure: docs/performance.md
    assert result.returncode == 0, result.stderr
    assert "valid: 10000 device(s)" in result.stdout.splitlines()[0]


@pytest.mark.parametrize(("key", "count", "entry"), [
    ("devices", 20_001, "  - {{name: d{i}, type: cubemars_ak80_9, node_id: {i}}}"),
    ("buses", 1_001, "  - {{name: b{i}, interface: virtual, channel: c{i}}}"),
])
def test_counts_past_the_bound_are_one_line(tmp_path: Path, key: str, count: int, entry: str) -> None:
    body = "\n".join(entry.format(i=i) for i in range(count))
    devices = "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1, bus: b0}\n"
    config = _write(tmp_path, f"{key}:\n{body}\n" + ("" if key == "devices" else devices))
    from canplug.config import load_config

    with pytest.raises(ConfigError) as info:
        load_config(config)
    bound = "20,000" if key == "devices" else "1,000"
    assert str(info.value) == (f"{config}:1: {key}: expected at most {bound} {key} (canplug check "
                               f"and run are measured up to 10,000 devices), found {count:,}")
