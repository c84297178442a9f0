"""Background threads: PeriodicThread, and the QueryThread built on it."""

from __future__ import annotations

import threading

import can
import pytest

from canplug import CanSystem, Registry, load_config_text
from canplug.periodic_thread import MAX_INTERVAL_S, PeriodicThread
from canplug.query_scheduler import QueryScheduler, QueryThread


def test_periodic_thread_calls_until_stopped() -> None:
    calls = threading.Semaphore(0)
    thread = PeriodicThread("test", 0.001, calls.release)
    thread.start()
    try:
        assert all(calls.acquire(timeout=5.0) for _ in range(3))  # it keeps calling
    finally:
        thread.stop()
    assert not any(t.name == "canplug-test" for t in threading.enumerate())


def test_periodic_thread_rejects_a_bad_interval() -> None:
    with pytest.raises(ValueError, match="expected interval_s > 0, got 0"):
        PeriodicThread("x", 0, lambda: None)


def test_query_thread_sends_queries_for_a_users_own_loop(registry: Registry, channel: str,
                                                         listener_bus: can.BusABC) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n  - {name: power, type: canplug_power_board, node_id: 1}\n")
    system = CanSystem(load_config_text(text), registry.device_types)
    system.configure()
    system.activate()
    scheduler = QueryScheduler(system)
    scheduler.start()
    thread = QueryThread(scheduler, 0.001)
    thread.start()
    try:
        frames = [listener_bus.recv(timeout=5.0) for _ in range(2)]
    finally:
        thread.stop()
        system.shutdown()
    kinds = [(f.arbitration_id, f.is_remote_frame) for f in frames if f is not None]
    # nobody answers: the status query (a remote frame on PWR_Status, 0x401), then its
    # retry after the 20 ms timeout, while the firmware query waits (one in flight)
    assert kinds == [(0x401, True), (0x401, True)]
    assert scheduler.counters("power", "status").retries >= 1


def test_a_work_that_raises_is_recorded_and_the_calls_go_on() -> None:
    calls = threading.Semaphore(0)
    faults = [KeyError("j1/position"), ZeroDivisionError("division by zero")]

    def work() -> None:
        calls.release()
        if faults:
            raise faults.pop(0)

    thread = PeriodicThread("test", 0.001, work)
    thread.start()
    try:
        assert all(calls.acquire(timeout=5.0) for _ in range(4))  # it kept calling
        assert thread.alive
    finally:
        thread.stop()
    assert thread.failures == 2
    assert thread.failure == "ZeroDivisionError: division by zero"
    assert thread.as_dict() == {"alive": False, "failures": 2,
                                "failure": "ZeroDivisionError: division by zero"}


def test_a_work_that_ends_the_thread_is_recorded() -> None:
    def work() -> None:
        raise SystemExit(4)

    thread = PeriodicThread("test", 0.001, work)
    thread.start()
    thread._thread.join(timeout=5.0)
    try:
        assert not thread.alive
        assert (thread.failures, thread.failure) == (1, "thread ended: SystemExit: 4")
    finally:
        thread.stop()


@pytest.mark.parametrize("interval_s", [1e20 / 4e3, float("inf"), 1e308])
def test_a_huge_interval_is_bounded(interval_s: float) -> None:
    # command_timeout_ms: 1e20 made the watchdog's Event.wait raise OverflowError
    thread = PeriodicThread("test", interval_s, lambda: None)
    assert thread.interval_s == MAX_INTERVAL_S
    thread.start()
    try:
        assert thread.alive
    finally:
        thread.stop()
    assert thread.failures == 0

