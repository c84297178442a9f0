"""The ``timing`` section: spin settings reach the clock, and the OS settings
(timer slack, PM QoS CPU latency, SCHED_FIFO, locked memory) are applied for
real, reported when refused, and undone on release.

The privileged settings are checked against the kernel's own view
(``/proc``, ``/dev/cpu_dma_latency``, ``sched_getscheduler``); where this
process may not change them the test is skipped, never faked.
"""

from __future__ import annotations

import os
import struct
import sys
import threading
from pathlib import Path

import pytest

from canplug import ConfigError, Registry, load_config_text
from canplug.app import build_app
from canplug.clock import MonotonicClock
from canplug.realtime import CPU_LATENCY_DEVICE, RealtimeSettings
from canplug.config_model import TimingSpec
from canplug.system import clock_for

from conftest import EXAMPLES

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux settings")


def _read_proc(name: str) -> str:
    return Path(f"/proc/self/{name}").read_text(encoding="ascii")


def _vm_locked_kib() -> int:
    for line in _read_proc("status").splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


def test_timing_section_reaches_the_clock() -> None:
    spec = load_config_text(
        "timing: {spin_quantile: 0.5, spin_max_us: 80}\n"
        "devices: [{name: m1, type: cubemars_ak80_9, node_id: 1}]\n"
    )
    clock = clock_for(spec.timing)
    for _ in range(256):
        clock.spin.observe(1_000_000)  # 1 ms late every time: the ceiling holds
    assert clock.spin.value_ns == 80_000
    fixed = clock_for(TimingSpec(spin_us=12.5))
    assert fixed.spin.fixed and fixed.spin.value_ns == 12_500
    cycle = clock_for(TimingSpec(cycle_spin_quantile=0.5, cycle_spin_max_us=300), cycle=True)
    for _ in range(256):
        cycle.spin.observe(1_000_000)
    assert cycle.spin.value_ns == 300_000


def test_defaults_bound_the_spin() -> None:
    spec = TimingSpec()
    assert (spec.spin_quantile, spec.spin_max_us, spec.timer_slack_ns) == (0.9, 200.0, 1)
    assert (spec.cycle_spin_quantile, spec.cycle_spin_max_us) == (0.99, 1000.0)
    assert spec.cpu_latency_us is None and spec.priority is None and not spec.lock_memory
    default = MonotonicClock()
    for _ in range(256):
        default.spin.observe(5_000_000)
    assert default.spin.value_ns == 200_000


@linux_only
def test_timer_slack_is_set_and_restored() -> None:
    if not Path("/proc/self/timerslack_ns").exists():
        pytest.skip("kernel without /proc/PID/timerslack_ns")
    before = int(_read_proc("timerslack_ns"))
    with RealtimeSettings(TimingSpec(timer_slack_ns=1234)) as settings:
        assert int(_read_proc("timerslack_ns")) == 1234
        assert settings.applied == {"timer_slack_ns": 1234}
        assert settings.warnings == []
    assert int(_read_proc("timerslack_ns")) == before


@linux_only
def test_cpu_latency_request_is_held_while_running() -> None:
    if not os.access(CPU_LATENCY_DEVICE, os.W_OK):
        pytest.skip(f"{CPU_LATENCY_DEVICE} is not writable here")

    def current() -> int:
        with open(CPU_LATENCY_DEVICE, "rb") as device:
            return int(struct.unpack("=i", device.read(4))[0])

    before = current()
    settings = RealtimeSettings(TimingSpec(cpu_latency_us=0, timer_slack_ns=None))
    assert settings.apply() == []
    try:
        assert current() == 0  # the kernel's aggregate target honours our request
        assert settings.as_dict()["applied"] == {"cpu_latency_us": 0}
    finally:
        settings.release()
    assert current() == before
    settings.release()  # idempotent


def test_an_out_of_range_latency_is_refused_at_load() -> None:
    with pytest.raises(ConfigError, match=r"timing\.cpu_latency_us: expected less than or equal to"):
        load_config_text("timing: {cpu_latency_us: 3000000000}\n"
                         "devices: [{name: m1, type: cubemars_ak80_9, node_id: 1}]\n")


def test_an_unavailable_latency_device_is_a_warning(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_device"
    settings = RealtimeSettings(TimingSpec(cpu_latency_us=0, timer_slack_ns=None), latency_device=str(missing))
    warnings = settings.apply()
    settings.release()
    assert settings.applied == {"cpu_latency_us": None}
    assert len(warnings) == 1
    assert warnings[0].startswith(f"timing.cpu_latency_us: not applied: cannot open {missing} (")
    assert "needs root or write access" in warnings[0]


@linux_only
def test_fifo_priority_is_applied_to_the_thread_and_undone() -> None:
    before = os.sched_getscheduler(0)
    settings = RealtimeSettings(TimingSpec(priority=10, timer_slack_ns=None))
    warnings = settings.apply()
    try:
        if warnings:
            assert settings.applied == {"priority": None}
            assert "SCHED_FIFO 10 refused" in warnings[0]
            pytest.skip("this process may not use SCHED_FIFO")
        reset_on_fork = getattr(os, "SCHED_RESET_ON_FORK", 0)
        assert os.sched_getscheduler(0) & ~reset_on_fork == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 10
        # a thread started now (an RX thread reopened, a plugin's) gets the normal policy
        seen: list[int] = []
        thread = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        thread.start()
        thread.join()
        assert seen == [before]
        assert settings.apply() == []  # a second apply changes nothing
    finally:
        settings.release()
    assert os.sched_getscheduler(0) == before


@linux_only
def test_memory_is_locked_and_unlocked() -> None:
    assert _vm_locked_kib() == 0
    settings = RealtimeSettings(TimingSpec(lock_memory=True, timer_slack_ns=None))
    warnings = settings.apply()
    try:
        if warnings:
            assert "mlockall refused" in warnings[0]
            pytest.skip("this process may not lock its memory")
        assert _vm_locked_kib() > 0
    finally:
        settings.release()
    assert _vm_locked_kib() == 0


def test_the_app_applies_timing_at_start_and_reports_it(tmp_path: Path, registry: Registry) -> None:
    text = (EXAMPLES / "arm4.yaml").read_text(encoding="utf-8")
    config = tmp_path / "arm4.yaml"
    missing = tmp_path / "no_latency_device"
    config.write_text(text.replace("channel: canplug-arm4", f"channel: rt-{tmp_path.name}")
                      + "timing: {spin_us: 40, cpu_latency_us: 0}\n", encoding="utf-8")
    app = build_app(config, registry)
    app.realtime.latency_device = str(missing)  # a refusal, wherever the test runs
    assert isinstance(app.system.clock, MonotonicClock)
    assert app.system.clock.spin.value_ns == 40_000
    warnings = app.start()
    try:
        app.loop.run(cycles=20)
        timing = app.snapshot()["timing"]
        assert timing["spin_threshold_us"] == timing["cycle_spin_threshold_us"] == 40.0
        assert timing["applied"]["cpu_latency_us"] is None
        assert timing["warnings"] == warnings
        assert len(warnings) == 1 and str(missing) in warnings[0]
    finally:
        app.stop()


@linux_only
def test_settings_the_os_refuses_are_warnings_and_nothing_is_left_applied() -> None:
    # Run as an unprivileged user for a moment (the effective uid only, so root
    # comes back after): every privileged setting is then really refused.
    if os.geteuid() != 0:
        pytest.skip("needs root to drop to an unprivileged user and back")
    import resource  # Unix only
    before = os.sched_getscheduler(0)
    settings = RealtimeSettings(TimingSpec(cpu_latency_us=0, priority=10, lock_memory=True,
                                           timer_slack_ns=None))
    memlock = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, memlock[1]))  # whatever the machine's limit
    os.seteuid(65534)  # nobody
    try:
        warnings = settings.apply()
        settings.release()
    finally:
        os.seteuid(0)
        resource.setrlimit(resource.RLIMIT_MEMLOCK, memlock)
    assert settings.applied == {"cpu_latency_us": None, "priority": None, "lock_memory": None}
    assert [w.split(":")[0] for w in warnings] == ["timing.cpu_latency_us", "timing.priority",
                                                    "timing.lock_memory"]
    assert "SCHED_FIFO 10 refused" in warnings[1] and "mlockall refused" in warnings[2]
    assert os.sched_getscheduler(0) == before
    assert _vm_locked_kib() == 0
