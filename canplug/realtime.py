"""Real-time process settings for the control loop (Linux), held and undone.

What a ros2_control node asks of the OS before its loop, from Python: a 1 ns
timer slack, a PM QoS CPU wake-up latency request, ``SCHED_FIFO`` for the
loop's thread, and locked memory. Each setting is optional (``timing:`` in the
configuration, :class:`~canplug.config_model.TimingSpec`); one the OS refuses is
reported as a warning (returned, and logged by ``canplug.realtime``) and in
:meth:`RealtimeSettings.as_dict`, never fatal:
the loop still runs, less precisely, and the user sees why.

Why each helps (measured on the project's VM in ``docs/performance.md``):
the timer slack lets a sleep wake within ~30 µs instead of ~85 µs; the PM QoS
request keeps an idle CPU polling instead of halting, so a wake-up needs no
exit from a deep idle state (median ~30 µs to ~18 µs here, far more on bare
metal with C6 states); ``SCHED_FIFO`` puts the loop ahead of every normal
task; locked memory keeps page faults out of the loop.
"""

from __future__ import annotations

import ctypes
import logging
import os
import struct
import sys
import threading
from typing import Any

from canplug.clock import _libc, reduce_timer_slack  # libc, looked up once
from canplug.config_model import TimingSpec

__all__ = ["CPU_LATENCY_DEVICE", "RealtimeSettings"]

CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""Linux PM QoS interface: a request holds while the file stays open."""

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_DEFAULT_TIMER_SLACK_NS = 0  # prctl: 0 restores the thread's default slack

_log = logging.getLogger(__name__)




class RealtimeSettings:
    """Applies a :class:`TimingSpec`'s OS settings to this process and thread,
    and restores the previous state on :meth:`release`.

    Use as a context manager around the loop, from the thread that runs it:
    the scheduling policy and the timer slack are per thread. Threads started
    afterwards inherit the timer slack but not ``SCHED_FIFO``
    (``SCHED_RESET_ON_FORK``). ``applied`` maps each requested setting to what
    took effect; ``warnings`` says what the OS refused and how to allow it.
    :meth:`apply` a second time does nothing; :meth:`release` restores the
    policy of the thread that applied it, and should be called from that
    thread for the timer slack to be restored too.
    """

    def __init__(self, spec: TimingSpec, *, latency_device: str = CPU_LATENCY_DEVICE) -> None:
        self.spec = spec
        self.latency_device = latency_device
        self.applied: dict[str, Any] = {}
        self.warnings: list[str] = []
        self._latency_fd: int | None = None
        self._previous_policy: tuple[int, int, int] | None = None  # thread id, policy, priority
        self._slack_set = False
        self._slack_done = False
        self._locked = False
        self._applied = False

    def __enter__(self) -> RealtimeSettings:
        self.apply()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()

    def apply(self) -> list[str]:
        """Apply every requested setting; return the warnings for those refused."""
        if self._applied:
            return list(self.warnings)
        self._applied = True
        spec = self.spec
        self.apply_timer_slack()
        if spec.cpu_latency_us is not None:
            self._hold_cpu_latency(spec.cpu_latency_us)
        if spec.priority is not None:
            self._set_priority(spec.priority)
        if spec.lock_memory:
            self._lock_memory()
        return list(self.warnings)

    def apply_timer_slack(self) -> None:
        """Set only the timer slack (if asked and not yet set): before starting
        threads, so that they inherit it; :meth:`apply` does it too."""
        slack = self.spec.timer_slack_ns
        if slack is None or self._slack_done:
            return
        self._slack_done = True
        self._slack_set = reduce_timer_slack(slack)
        self._note("timer_slack_ns", slack if self._slack_set else None,
                   "prctl(PR_SET_TIMERSLACK) is not available on this OS")

    def release(self) -> None:
        """Undo what :meth:`apply` did (idempotent)."""
        self._applied = False
        if self._latency_fd is not None:
            os.close(self._latency_fd)  # closing the file withdraws the request
            self._latency_fd = None
        if self._previous_policy is not None:
            thread, policy, priority = self._previous_policy
            self._previous_policy = None
            try:
                os.sched_setscheduler(thread, policy, os.sched_param(priority))
            except OSError:
                pass  # dropping back to a normal policy needs no privilege; nothing left to do
        if self._locked:
            libc = _libc()
            if libc is not None:
                libc.munlockall()
            self._locked = False
        if self._slack_set:
            reduce_timer_slack(_DEFAULT_TIMER_SLACK_NS)
            self._slack_set = False
        self._slack_done = False

    def as_dict(self) -> dict[str, Any]:
        """What was asked and what took effect (``None``: refused), for the
        snapshot; it stays a record of the run after :meth:`release`."""
        return {"applied": dict(self.applied), "warnings": list(self.warnings)}

    # ---- one setting each -------------------------------------------------
    def _note(self, key: str, value: Any, refusal: str) -> None:
        self.applied[key] = value
        if value is None:
            self.warnings.append(f"timing.{key}: not applied: {refusal}")
            _log.warning("%s", self.warnings[-1])
        else:
            _log.debug("timing.%s: applied (%s)", key, value)

    def _hold_cpu_latency(self, latency_us: int) -> None:
        try:
            fd = os.open(self.latency_device, os.O_WRONLY)
        except OSError as exc:
            self._note("cpu_latency_us", None,
                       f"cannot open {self.latency_device} ({exc.strerror}); needs root or write access "
                       "(e.g. a udev rule)")
            return
        try:
            os.write(fd, struct.pack("=i", latency_us))
        except (OSError, struct.error) as exc:
            os.close(fd)
            reason = exc.strerror if isinstance(exc, OSError) else str(exc)
            self._note("cpu_latency_us", None, f"writing {self.latency_device} failed ({reason})")
            return
        self._latency_fd = fd
        self._note("cpu_latency_us", latency_us, "")

    def _set_priority(self, priority: int) -> None:
        if not hasattr(os, "sched_setscheduler"):
            self._note("priority", None, "SCHED_FIFO is not available on this OS")
            return
        thread = threading.get_native_id()
        previous = (thread, os.sched_getscheduler(thread), os.sched_getparam(thread).sched_priority)
        # reset on fork: threads and processes started later get the normal policy back
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        try:
            os.sched_setscheduler(thread, policy, os.sched_param(priority))
        except OSError as exc:
            self._note("priority", None,
                       f"SCHED_FIFO {priority} refused ({exc.strerror}); needs root, CAP_SYS_NICE or "
                       "an rtprio limit (/etc/security/limits.conf)")
            return
        self._previous_policy = previous
        self._note("priority", priority, "")

    def _lock_memory(self) -> None:
        libc = _libc() if sys.platform.startswith("linux") else None
        if libc is None:
            self._note("lock_memory", None, "mlockall is not available on this OS")
            return
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            self._note("lock_memory", None,
                       f"mlockall refused ({os.strerror(err)}); needs root, CAP_IPC_LOCK or a memlock limit")
            return
        self._locked = True
        self._note("lock_memory", True, "")
