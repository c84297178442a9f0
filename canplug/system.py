"""`CanSystem`: the ros2_control-like hardware interface over CAN.

Lifecycle: ``configure()`` opens the bus and attaches the RX observers,
``activate()`` sends each device's ``on_activate`` actions (enter motor mode,
closed-loop control), ``deactivate()`` its ``on_deactivate`` actions,
``shutdown()`` closes everything. Each control cycle calls ``read(time,
period)``, then the controller sets command interfaces, then ``write(time,
period)``. ``act(device, action)`` sends a named action at any time the
system is configured.

Which commands go out in which cycle is :mod:`canplug.tx_scheduler`'s business;
the command watchdog is :mod:`canplug.watchdog`'s. Shutdown sends every exit
frame it can, whatever one device, plugin or driver does, and closes every
bus.
"""

from __future__ import annotations

import logging
import sys
import threading
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import can

from canplug.bus import CanBus
from canplug.bus_open import cannot_open, check_bus_specs, open_python_can_bus
from canplug.clock import Clock, MonotonicClock, is_real_time
from canplug.config_model import BusSpec, SystemSpec, TimingSpec
from canplug.device import Device
from canplug.device_build import build_devices
from canplug.device_parts import Command
from canplug.device_type import DeviceType
from canplug.errors import ConfigError, LifecycleError, TransportError, exception_text
from canplug.executor import ExecuteResult, FrameExecutor, WritePlan, execute_interleaved
from canplug.fault_injection import FaultSchedule, FaultyBus
from canplug.freshness import Health
from canplug.interface_handles import CommandHandle, StateHandle
from canplug.lifecycle import LifecycleState, ReturnType
from canplug.routing import masked_observers, rx_observers
from canplug.snapshot import SnapshotBuilder, SystemSnapshot
from canplug.tx_scheduler import TxScheduler
from canplug.watchdog import CommandWatchdog

if TYPE_CHECKING:
    from canplug.device_type_spec import LifecycleEvent

__all__ = ["ReturnType", "LifecycleState", "BusFactory", "CanSystem", "StateHandle", "CommandHandle"]


BusFactory = Callable[[BusSpec], can.BusABC]
"""Opens the python-can bus of a :class:`BusSpec` (injectable for tests)."""


def _open_bus(spec: BusSpec) -> can.BusABC:
    return open_python_can_bus(interface=spec.interface, channel=spec.channel,
                               bitrate=spec.bitrate, options=dict(spec.options),
                               fd=spec.fd, data_bitrate=spec.data_bitrate)


_Owners = dict[str, Sequence[Device | None]]
"""Per bus, the owner of each frame of a plan (``None``: nobody to tell)."""

_BEHIND_AFTER_READS = 100
"""Reads in a row that end with frames still queued before a bus is behind."""
RX_BUDGET_US = 500.0
"""The receive budget of one ``read()`` when ``rx.time_budget_us`` is not set
(at least: see :meth:`CanSystem.rx_budget_ns`)."""
RX_BUDGET_SHARE = 0.25
"""With ``rx.time_budget_us`` not set, the share of the period given to
``read()`` its receive budget may grow to."""

_log = logging.getLogger("canplug.system")

_SHUTDOWN_BUDGET_NS = 1_000_000_000
"""How long deactivation may spend sending exit frames, in all: a bus that
takes every frame's timeout must not hold the others' frames, nor the exit."""

_ACTIVATION_BUDGET_NS = 1_000_000_000
"""How long activation may spend sending enable frames, in all: whatever
``tx.frame_timeout_ms`` is, a TX path that stays full cannot hold the start
(frames that would start later are skipped, counted, and ``activate()``
returns ``ERROR``)."""


def clock_for(timing: TimingSpec, *, cycle: bool = False) -> MonotonicClock:
    """The real clock with ``timing``'s spin threshold settings: those of the
    waits between paced frames, or with ``cycle`` those of the control loop's
    wait for its next cycle."""
    fixed = None if timing.spin_us is None else round(timing.spin_us * 1000)
    if cycle:
        return MonotonicClock(fixed, spin_quantile=timing.cycle_spin_quantile,
                              spin_ceiling_ns=round(timing.cycle_spin_max_us * 1000))
    return MonotonicClock(fixed, spin_quantile=timing.spin_quantile,
                          spin_ceiling_ns=round(timing.spin_max_us * 1000))


class CanSystem:
    """A set of CAN devices behind ``read()`` / ``write()``.

    Construction builds the devices from the configuration and the device
    types (:func:`~canplug.device_build.build_devices`: DBC messages and
    signals, wire-id collisions, the devices' address spaces; the buses'
    arguments, :func:`~canplug.bus_open.check_bus_specs`) without touching a
    bus, so it is also the check behind ``canplug check``.
    """

    def __init__(
        self,
        spec: SystemSpec,
        device_types: Mapping[str, DeviceType],
        *,
        clock: Clock | None = None,
        bus_factory: BusFactory | None = None,
        watchdog_thread: bool = True,
    ) -> None:
        self.spec = spec
        self.clock: Clock = clock if clock is not None else clock_for(spec.timing)
        self.cycle_clock: Clock = clock if clock is not None else clock_for(spec.timing, cycle=True)
        """The clock of a control loop's wait for its next cycle (same time base)."""
        self._bus_factory = bus_factory if bus_factory is not None else _open_bus
        self.lifecycle = LifecycleState.UNCONFIGURED
        check_bus_specs(spec)
        self.devices: list[Device] = build_devices(spec, device_types)
        self.buses: dict[str, CanBus] = {}
        self.executors: dict[str, FrameExecutor] = {}
        self.fault_schedules: dict[str, FaultSchedule] = {}
        self._states: dict[str, float] = {}
        self._commands: dict[str, tuple[Device, str]] = {}
        self._state_aliases: dict[str, str] = {}  # an old name of a renamed state interface -> its new one
        self._aliases_warned: set[str] = set()
        # per bus: its devices, each with its state bindings (full name, local), read
        # under the bus's lock
        on_bus: dict[str, list[Device]] = {b.name: [] for b in spec.bus_specs}
        for device in self.devices:
            on_bus[device.bus].append(device)
        self._per_bus: list[tuple[str, list[Device], list[tuple[Device, list[tuple[str, str]]]]]] = [
            (b.name, on_bus[b.name], []) for b in spec.bus_specs]
        self._bind_interfaces()
        self._polled: list[CanBus] = []
        self._behind: dict[str, int] = {}
        self.rx_behind: dict[str, bool] = {b.name: False for b in spec.bus_specs}
        """Per bus, whether reads keep ending before the queue is empty (a
        backlog growing: raise ``rx.time_budget_us`` / ``max_frames_per_read``,
        or lower the traffic); logged once."""
        self.scheduler = TxScheduler(
            self.devices, [d.divider(spec.loop.rate_hz) for d in spec.devices], spec.loop.rate_hz,
            {b.name: b.max_frames_per_cycle for b in spec.bus_specs
             if b.max_frames_per_cycle is not None})
        self.cycle = 0
        self._scheduled_tx = spec.tx.mode == "scheduled"
        self._tx_delay_ns = round(spec.tx.inter_frame_delay_us * 1e3)
        self._tx_timeout_ns = round(spec.tx.frame_timeout_ms * 1e6)
        budget_us = spec.rx.time_budget_us
        self._rx_budget_fixed = budget_us is not None
        self._rx_budget_ns = round((RX_BUDGET_US if budget_us is None else budget_us) * 1e3)
        self._rx_max = spec.rx.max_frames_per_read
        self._rx_turn = 0  # which polled bus a read() drains first: each in turn
        self._last_read_ns: int | None = None
        self.last_write: ExecuteResult | None = None
        self.read_errors = 0
        self.write_errors = 0
        self.shutdown_errors: list[str] = []
        """What went wrong while shutting down (a driver or plugin that raised);
        shutdown carried on past each."""
        self._tx_lock = threading.Lock()
        timeout = spec.tx.command_timeout_ms
        self.watchdog = CommandWatchdog(None if timeout is None else round(timeout * 1e6))
        self._watchdog_thread = watchdog_thread
        self._saved_switch_interval: float | None = None

    def _bind_interfaces(self) -> None:
        """Name every interface; two of one name (a device-scope ``p/position``
        and joint ``p``'s position) would each hide the other."""
        owners: dict[str, tuple[int, str]] = {}
        bindings_of = {name: bindings for name, _, bindings in self._per_bus}
        for index, device in enumerate(self.devices):
            per_bus = bindings_of[device.bus]
            bindings: list[tuple[str, str]] = []
            per_bus.append((device, bindings))
            for kind, specs in (("state", device.state_specs), ("command", device.command_specs)):
                for local, iface in specs.items():
                    full = device.interface_name(local, iface)
                    key = f"{kind}:{full}"
                    if key in owners and owners[key][1] != device.name:
                        raise ConfigError(
                            f"{kind} interface {full!r} of device {device.name!r} is also one of "
                            f"device {owners[key][1]!r} (devices[{owners[key][0]}]); expected unique "
                            f"interface names: rename the joint or the device",
                            key_path=f"devices[{index}].joint" if iface.scope == "joint"
                            else f"devices[{index}].name")
                    owners[key] = (index, device.name)
                    if kind == "state":
                        self._states[full] = device.state[local]
                        bindings.append((full, local))
                    else:
                        self._commands[full] = (device, local)
            for old, new in device.device_type.spec.state_interface_aliases.items():
                target = device.state_specs[new]
                self._state_aliases[device.interface_name(old, target)] = \
                    device.interface_name(new, target)

    # ---- validation ----------------------------------------------------
    # ---- lifecycle -----------------------------------------------------
    def _require(self, *states: LifecycleState) -> None:
        if self.lifecycle not in states:
            names = " or ".join(s.value for s in states)
            raise LifecycleError(f"expected lifecycle state {names}, found {self.lifecycle.value}")

    def configure(self) -> ReturnType:
        """Open every bus and attach observers. Raises
        :class:`~canplug.errors.TransportError` if a bus cannot open (the
        buses already opened are closed again)."""
        self._require(LifecycleState.UNCONFIGURED)
        if self.spec.simulate and self._bus_factory is _open_bus:
            self._note_unsimulated()  # (a bus factory of the caller's own: the caller's business)
        try:
            for bus_spec in self.spec.bus_specs:
                opener = self._opener(bus_spec)
                first, longest = bus_spec.reopen_backoff_s
                try:
                    opened = opener()
                except TransportError:
                    raise
                except Exception as exc:  # a factory of one's own, an injected down window:
                    # the same one line as python-can's own failure to open
                    raise cannot_open(bus_spec.interface, bus_spec.channel, exc) from None
                bus = CanBus(opened, name=bus_spec.name, clock=self.clock, reopen=opener,
                             backoff_initial_s=first, backoff_max_s=longest,
                             bitrate=bus_spec.bitrate, data_bitrate=bus_spec.data_bitrate,
                             coalesce=self.spec.rx.coalesce)
                self.buses[bus.name] = bus
                self.executors[bus.name] = FrameExecutor(bus, self.clock, on_unsent=self._on_unsent)
        except BaseException:
            self._close_buses()
            self.buses.clear()
            self.executors.clear()
            raise
        for bus_name, route, handler, coalesce, flush in rx_observers(self.devices):
            self.buses[bus_name].add_observer(route.wire_id, route.extended, handler,
                                              coalesce=coalesce, flush=flush)
        for bus_name, route, handler, by, flush_by in masked_observers(self.devices):
            self.buses[bus_name].add_masked_observer(route.wire_id, route.extended,
                                                     route.key_mask, handler, coalesce=by,
                                                     flush=flush_by)
        if self.spec.rx.mode == "thread":
            interval = self.spec.rx.switch_interval_us
            if interval is not None:
                # the receive threads must get the GIL while the loop spins on a deadline
                self._saved_switch_interval = sys.getswitchinterval()
                sys.setswitchinterval(interval / 1e6)
            for bus in self.buses.values():
                bus.start_rx_thread()
        self._polled = [bus for bus in self.buses.values() if not bus.rx_threaded]
        wall = is_real_time(self.clock)
        for device in self.devices:  # a scheduled plan's frames outlive write(): never reused
            device.reuse_frames = not self._scheduled_tx and self.buses[device.bus].reads_frames_only
            device.wall_stamps = wall
        self.lifecycle = LifecycleState.INACTIVE
        return ReturnType.OK

    def _note_unsimulated(self) -> None:
        """``simulate: true``, but nothing listens on a virtual bus it is about
        to open (a simulation opens its side first): a bare ``CanSystem``
        simulates nothing itself, which a user of it should hear once."""
        import can.interfaces.virtual as virtual

        with virtual.channels_lock:
            empty = [b.name for b in self.spec.bus_specs
                     if b.interface == "virtual" and not virtual.channels.get(b.channel)]
        if empty:
            _log.warning("simulate: true, but nothing simulates the devices on bus %s: a "
                         "CanSystem talks to its buses as they are; canplug.build_app() assembles "
                         "the simulated devices too (or canplug.sim.simulate_system before "
                         "configure())", ", ".join(empty))

    def _opener(self, bus_spec: BusSpec) -> Callable[[], can.BusABC]:
        """How to open (and later reopen) a bus, with its fault injection if any."""
        factory = self._bus_factory
        inject = bus_spec.inject
        if inject is None:
            return lambda: factory(bus_spec)
        schedule = FaultSchedule(self.clock, origin_ns=self.clock.now_ns(), down=inject.down,
                                 send_error_windows=inject.send_errors,
                                 recv_error_windows=inject.recv_errors)
        self.fault_schedules[bus_spec.name] = schedule
        return lambda: FaultyBus(factory(bus_spec), schedule)

    def activate(self) -> ReturnType:
        """Send every device's ``on_activate`` actions; commands flow from now on."""
        self._require(LifecycleState.INACTIVE)
        # active first: whatever happens while the enable frames go out, shutdown()
        # then deactivates, so no device is left enabled by a half-done activation
        self.lifecycle = LifecycleState.ACTIVE
        self.watchdog.note_write(self.clock.now_ns())
        self.watchdog.release()  # an activation ends a hold (trip_watchdog)
        result = self._send_lifecycle("activate")
        if self._watchdog_thread:
            self.watchdog.start(self.check_watchdog)
        return result

    def deactivate(self, *, timeout_s: float | None = None) -> ReturnType:
        """Send every device's ``on_deactivate`` actions (on every bus, within
        ``timeout_s`` in all, 1 s by default, whatever one bus or device does);
        ``write()`` sends nothing after."""
        self._require(LifecycleState.ACTIVE)
        self.lifecycle = LifecycleState.INACTIVE  # first: a write() racing us sends nothing more
        self._guard("stop the watchdog", self.watchdog.stop)
        with self._tx_lock:
            # nothing of the last plan may follow the deactivation frames
            for name, executor in self.executors.items():
                self._guard(f"cancel the plan of bus {name}", executor.cancel)
            budget = _SHUTDOWN_BUDGET_NS if timeout_s is None else round(max(0.0, timeout_s) * 1e9)
            deadline = self.clock.now_ns() + budget
            return self._execute(self._lifecycle_frames("deactivate"), deadline_ns=deadline)

    def shutdown(self, *, timeout_s: float | None = None) -> ReturnType:
        """Deactivate if active (the exit frames, within ``timeout_s``: see
        :meth:`deactivate`), then close every bus. Safe to call twice; never
        raises for what a driver or plugin does (see :attr:`shutdown_errors`)."""
        result = ReturnType.OK
        try:
            if self.lifecycle is LifecycleState.ACTIVE:
                result = self.deactivate(timeout_s=timeout_s)
        except Exception as exc:  # one fault must not leave the buses open
            self.shutdown_errors.append(f"deactivate: {type(exc).__name__}: {exception_text(exc)}")
            result = ReturnType.ERROR
        finally:
            self._close_buses()
            if self._saved_switch_interval is not None:
                sys.setswitchinterval(self._saved_switch_interval)
                self._saved_switch_interval = None
            self.lifecycle = LifecycleState.FINALIZED
        return result

    def _close_buses(self) -> None:
        for name, bus in self.buses.items():
            self._guard(f"close bus {name}", bus.close)

    def _guard(self, what: str, step: Callable[[], object]) -> bool:
        """Run one step of a shutdown; note what it raised and carry on."""
        try:
            step()
        except Exception as exc:
            self.shutdown_errors.append(f"{what}: {type(exc).__name__}: {exception_text(exc)}")
            return False
        return True

    def __enter__(self) -> CanSystem:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.shutdown()

    def _lifecycle_frames(self, event: LifecycleEvent) -> dict[str, list[can.Message]]:
        frames: dict[str, list[can.Message]] = {}
        now = self.clock.now_ns()
        for device in self.devices:
            try:
                with self.buses[device.bus].lock:  # the replies owed are the receive path's too
                    out = device.lifecycle_messages(event, now)
            except Exception as exc:  # one device's fault costs that device's frames only
                self.shutdown_errors.append(f"{event} frames of {device.name}: "
                                            f"{type(exc).__name__}: {exception_text(exc)}")
                continue
            if out:
                frames.setdefault(device.bus, []).extend(out)
        return frames

    def _send_lifecycle(self, event: LifecycleEvent) -> ReturnType:
        with self._tx_lock:
            deadline = self.clock.now_ns() + _ACTIVATION_BUDGET_NS
            return self._execute(self._lifecycle_frames(event), deadline_ns=deadline)

    def _plan(self, frames: list[can.Message], deadline_ns: int | None = None,
              owners: Sequence[Device | None] | None = None) -> WritePlan:
        return WritePlan.of(frames, inter_frame_delay_ns=self._tx_delay_ns,
                            frame_timeout_ns=self._tx_timeout_ns, deadline_ns=deadline_ns,
                            owners=owners or ())

    def _on_unsent(self, owner: Device, frame: can.Message) -> None:
        """A frame of a plan was not sent (skipped, superseded, refused)."""
        with self.buses[owner.bus].lock:  # the reply expectation is the receive path's too
            owner.withdraw_frame(frame)
        self.scheduler.first_in_line(owner)  # who lost a frame goes first next cycle

    def _execute(self, frames: dict[str, list[can.Message]], *, scheduled: bool = False,
                 deadline_ns: int | None = None,
                 owners: _Owners | None = None) -> ReturnType:
        """Send each bus's frames as one plan on that bus's executor; ``owners``
        (per bus, one per frame) are the devices told of frames not sent.
        Several buses' blocking plans go together, the buses taking turns, a
        different one first each cycle (a deadline then cuts each alike);
        scheduled plans are each submitted. A
        bus whose executor raises costs that bus's frames, never another's."""
        jobs = [(name, self.executors[name], self._plan(bus_frames, deadline_ns,
                                                        None if owners is None else owners.get(name)))
                for name, bus_frames in frames.items() if bus_frames]
        if not jobs:
            return ReturnType.OK
        ok = True
        if scheduled or len(jobs) == 1:
            for bus_name, executor, plan in jobs:
                try:
                    # submit() sends only what is due now; its later frames are judged by release_tx()
                    result = executor.submit(plan) if scheduled else executor.execute(plan)
                except Exception as exc:
                    self.shutdown_errors.append(f"send on bus {bus_name}: {type(exc).__name__}: {exception_text(exc)}")
                    ok = False
                    continue
                self.last_write = result
                ok = ok and result.ok
            return ReturnType.OK if ok else ReturnType.ERROR
        # a different bus leads each cycle: the round a deadline cuts short
        # then falls on each bus in turn
        lead = self.cycle % len(jobs)
        jobs = jobs[lead:] + jobs[:lead]
        try:
            results = execute_interleaved([(executor, plan) for _, executor, plan in jobs], self.clock)
        except Exception as exc:
            self.shutdown_errors.append(f"send on buses {[n for n, _, _ in jobs]}: "
                                        f"{type(exc).__name__}: {exception_text(exc)}")
            return ReturnType.ERROR
        for result in results:
            self.last_write = result
            ok = ok and result.ok
        return ReturnType.OK if ok else ReturnType.ERROR

    # ---- cyclic --------------------------------------------------------
    def read(self, time: float | None = None, period: float | None = None) -> ReturnType:
        """Drain received frames into the cache and refresh the state interfaces.

        Never blocks. ``time`` and ``period`` (seconds) are accepted for
        ros2_control parity; freshness uses the system's own monotonic clock.
        Judges every device's freshness (see :mod:`canplug.freshness`). Returns
        ``ERROR`` when a bus reported a receive failure, or a device whose
        ``on_stale`` policy is ``error`` is not ``ok``.
        """
        self._require(LifecycleState.INACTIVE, LifecycleState.ACTIVE)
        self._drain(period)
        ok = True
        for bus in self.buses.values():
            ok = ok and bus.rx_healthy
        now = self.clock.now_ns()
        states = self._states
        for bus_name, devices, bindings in self._per_bus:
            with self.buses[bus_name].lock:  # a receive thread may be writing the cache
                for device in devices:
                    if device.health(now) is not Health.OK and device.on_stale == "error":
                        ok = False
                for device, names in bindings:
                    if device.dirty:  # only what changed since the last read() is copied
                        device.dirty = False
                        state = device.state
                        for full, local in names:
                            states[full] = state[local]
        if not ok:
            self.read_errors += 1
        return ReturnType.OK if ok else ReturnType.ERROR

    _SLICE = 64
    """Frames a bus gives in one turn when several share one read()'s budget."""

    def rx_budget_ns(self, period: float | None = None) -> int:
        """How long one ``read()`` may drain, for a cycle of ``period``
        seconds: ``rx.time_budget_us`` when configured, else 500 µs or a
        quarter of the period when that is longer (a loop that cannot hold its
        rate has the time to drain what its longer cycles bring: 128
        actuators on 32 buses reply more than 500 µs drains)."""
        if self._rx_budget_fixed or period is None or not period > 0:
            return self._rx_budget_ns
        return max(self._rx_budget_ns, round(min(period, 1.0) * RX_BUDGET_SHARE * 1e9))

    def _drain(self, period: float | None = None) -> None:
        """Drain the polled buses within one time budget (:meth:`rx_budget_ns`
        of ``period``, or of the time since the last read when longer):
        in turns of at most :attr:`_SLICE` frames, so a backlog on one bus does
        not take the others' time, each at most ``max_frames_per_read``, a
        different bus first each read (a budget too short for all cuts each
        bus in turn, never the same ones). A bus whose reads keep ending with
        frames left, or that a read did not reach, is marked behind (logged
        once)."""
        polled = self._polled
        if not polled:
            return
        now = self.clock.now_ns()
        last, self._last_read_ns = self._last_read_ns, now
        if last is not None and not self._rx_budget_fixed:
            # the cycle as it really is: the period given, or the time since the
            # last read() when longer (a loop of the caller's own gives none)
            since = (now - last) / 1e9
            period = since if period is None or not period >= since else period
        budget = self.rx_budget_ns(period)
        if len(polled) == 1:
            polled[0].poll_rx(self._rx_max, budget)
            emptied = polled if polled[0].drained else []
        else:
            clock = self.clock
            end = clock.now_ns() + budget
            left = {bus.name: self._rx_max for bus in polled}
            first = self._rx_turn % len(polled)
            self._rx_turn = first + 1
            active = polled[first:] + polled[:first]
            emptied = []
            while active:
                for bus in tuple(active):
                    remaining = end - clock.now_ns()
                    if remaining <= 0:
                        active.clear()
                        break
                    taken = bus.poll_rx(min(self._SLICE, left[bus.name]), remaining)
                    left[bus.name] -= taken
                    if bus.drained:
                        emptied.append(bus)
                    if bus.drained or not left[bus.name]:
                        active.remove(bus)
        for bus in polled:
            if bus in emptied:
                self._behind[bus.name] = 0
                continue
            runs = self._behind[bus.name] = self._behind.get(bus.name, 0) + 1
            if runs >= _BEHIND_AFTER_READS and not self.rx_behind[bus.name]:
                self.rx_behind[bus.name] = True
                _log.warning("bus %s: %d reads in a row ended with frames still queued (a "
                             "backlog): raise rx.time_budget_us or rx.max_frames_per_read, or "
                             "lower the traffic", bus.name, runs)

    @property
    def tx_scheduled(self) -> bool:
        """Whether TX mode is ``scheduled`` (frames released after ``write()`` returns)."""
        return self._scheduled_tx

    def write(self, time: float | None = None, period: float | None = None, *,
              deadline_ns: int | None = None) -> ReturnType:
        """Encode the staged commands into a plan and send it.

        A command whose interfaces are unset or not finite is not sent this
        cycle. Outside the active state nothing is sent. ``period`` (seconds),
        when given, bounds the plan: frames not started within it are skipped.
        ``deadline_ns`` (on this system's clock) bounds it instead: the latest
        time a frame may start, such as just before the next cycle of the
        caller's loop. In TX mode ``scheduled`` each ``write()`` supersedes
        whatever the previous plans left unsent, on every bus. Returns
        ``ERROR`` if a frame was not sent, or a device's command failed to
        encode (its plugin raised, say: that device sends nothing this cycle,
        the others carry on).
        """
        self._require(LifecycleState.INACTIVE, LifecycleState.ACTIVE)
        if self.lifecycle is not LifecycleState.ACTIVE:
            return ReturnType.OK
        cycle = self.cycle
        self.cycle = cycle + 1
        failed = False
        with self._tx_lock:
            if self.lifecycle is not LifecycleState.ACTIVE:
                return ReturnType.OK  # deactivated while we waited for the lock
            self.watchdog.note_write(self.clock.now_ns())
            held = self.watchdog.held  # trip_watchdog(): nothing is commanded until released
            if self._scheduled_tx:
                # What the last plan left unsent is superseded now, before this
                # cycle's frames are built, so that a device whose command never
                # left is not then judged to have missed its reply.
                for executor in self.executors.values():
                    executor.cancel()
            if self.watchdog.rearm():
                for device in self.devices:  # the watchdog disabled them: enable before commanding
                    if device.command_messages:
                        device.require_reenable()
            frames: dict[str, list[can.Message]] = {}
            owners: _Owners = {}
            now = self.clock.now_ns()  # when this cycle's frames go out: their replies are owed from then

            def build(device: Device, commands: Sequence[Command]) -> list[can.Message]:
                nonlocal failed
                out = device.frames_for_cycle(commands, now)
                failed = failed or device.cycle_failed
                return out

            for bus_name, bus_frames, bus_owners in () if held else self.scheduler.build(
                    cycle, build, lambda name: self.buses[name].lock):
                if bus_frames:
                    frames[bus_name] = bus_frames
                    owners[bus_name] = bus_owners
            if frames:
                deadline = deadline_ns
                if deadline is None and period is not None:
                    deadline = self.clock.now_ns() + round(period * 1e9)
                result = self._execute(frames, scheduled=self._scheduled_tx, deadline_ns=deadline,
                                       owners=owners)
                failed = failed or result is not ReturnType.OK
        if not self.watchdog.thread_ok:
            failed = True  # the watchdog's own thread failed: no thread may fail silently
        if failed:
            self.write_errors += 1
            return ReturnType.ERROR
        return ReturnType.OK

    @property
    def frames_deferred(self) -> dict[str, int]:
        """Per bus, devices that waited a cycle for the bus's frame budget."""
        return {b.name: self.scheduler.frames_deferred.get(b.name, 0) for b in self.spec.bus_specs}

    @property
    def watchdog_tripped(self) -> bool:
        """Whether the watchdog fired and the devices are not yet re-enabled."""
        return self.watchdog.tripped

    @property
    def watchdog_trips(self) -> int:
        """How often the command watchdog fired."""
        return self.watchdog.trips

    @property
    def last_write_ns(self) -> int:
        """When ``write()`` (or ``activate()``) last ran, on the system's clock."""
        return self.watchdog.last_write_ns

    def check_watchdog(self) -> bool:
        """Fire the command watchdog if ``write()`` has not been called for
        ``tx.command_timeout_ms``: send every device's zero command and
        ``on_watchdog`` actions, once, from the caller's thread. Returns
        whether it fired. The next ``write()`` sends the ``on_recover``
        actions before commanding again."""
        if not self.watchdog.enabled or self.lifecycle is not LifecycleState.ACTIVE:
            return False
        with self._tx_lock:
            if self.lifecycle is not LifecycleState.ACTIVE or not self.watchdog.expire(self.clock.now_ns()):
                return False
            self._send_safe_frames()
            return True

    def trip_watchdog(self, reason: str) -> bool:
        """Apply the command watchdog now, whatever ``tx.command_timeout_ms``
        (a command publisher went away): every device's zero command and
        ``on_watchdog`` actions, once, from the caller's thread (any thread),
        counted as a timeout's trip is; ``reason`` says why in the log. It
        then holds: ``write()`` commands nothing until :meth:`release_watchdog`
        (or the next :meth:`activate`), after which the next ``write()``
        re-enables the devices (``on_recover``) before commanding them.
        Returns whether frames went out now (``False`` when not active, or
        when the watchdog had fired already: it holds from now on all the same)."""
        if self.lifecycle is not LifecycleState.ACTIVE:
            return False
        with self._tx_lock:
            if self.lifecycle is not LifecycleState.ACTIVE or not self.watchdog.trip(reason):
                return False
            self._send_safe_frames()
            return True

    def release_watchdog(self) -> None:
        """End the hold of :meth:`trip_watchdog`: the next ``write()``
        re-enables the devices (``on_recover``), then commands them."""
        with self._tx_lock:
            self.watchdog.release()

    @property
    def watchdog_held(self) -> bool:
        """Whether :meth:`trip_watchdog` holds the devices (nothing commanded)."""
        return self.watchdog.held

    def _send_safe_frames(self) -> None:
        """Every device's watchdog frames, the plans left unsent cancelled
        (the caller holds the TX lock)."""
        frames: dict[str, list[can.Message]] = {}
        now = self.clock.now_ns()  # the replies they owe are owed from now
        for device in self.devices:
            with self.buses[device.bus].lock:
                frames.setdefault(device.bus, []).extend(device.safe_frames(now))
        for executor in self.executors.values():
            executor.cancel()
        self._execute(frames)

    def act(self, device: str, action: str) -> ExecuteResult:
        """Send ``device``'s action ``action`` now (zero the encoder, clear
        errors, ...), from the caller's thread, whatever the lifecycle state
        once configured; returns what the bus took of it. :class:`KeyError`
        for an unknown device or action."""
        self._require(LifecycleState.INACTIVE, LifecycleState.ACTIVE)
        target = self.device(device)
        with self.buses[target.bus].lock:
            frame = target.action_frame(action, self.clock.now_ns())
        with self._tx_lock:
            return self.executors[target.bus].execute(self._plan([frame]))

    def next_tx_due_ns(self) -> int | None:
        """When the next scheduled frame is due (TX mode ``scheduled``), or ``None``."""
        dues = [d for e in self.executors.values() if (d := e.next_due_ns()) is not None]
        return min(dues) if dues else None

    def release_tx(self) -> ReturnType:
        """Send the scheduled frames that are due; ``ERROR`` if a send failed."""
        failed = 0
        for executor in self.executors.values():
            failed += executor.release_due().failed
        return ReturnType.ERROR if failed else ReturnType.OK

    # ---- interfaces ----------------------------------------------------
    @property
    def state_interface_names(self) -> list[str]:
        """All state interfaces, ``<joint>/position`` style."""
        return list(self._states)

    @property
    def command_interface_names(self) -> list[str]:
        """All command interfaces, ``<joint>/position`` style."""
        return list(self._commands)

    def state_name(self, name: str) -> str:
        """The state interface ``name`` stands for: itself, or for an old
        name a device type keeps (``imu/orientation_x``), the new one
        (``imu/orientation.x``), with a :class:`FutureWarning` the first time
        each old name is used. :class:`KeyError` for a name neither is."""
        if name in self._states:
            return name
        new = self._state_aliases.get(name)
        if new is None:
            raise KeyError(f"no state interface {name!r}; known: {sorted(self._states)}")
        if name not in self._aliases_warned:
            self._aliases_warned.add(name)
            warnings.warn(f"state interface {name!r} is now called {new!r}; the old name works "
                          f"for one more release", FutureWarning, stacklevel=3)
        return new

    def get_state(self, name: str) -> float:
        """Value of a state interface as of the last ``read()`` (NaN before
        feedback). An old name of a renamed interface works, with a warning
        (see :meth:`state_name`)."""
        try:
            return self._states[name]
        except KeyError:
            return self._states[self.state_name(name)]

    def set_command(self, name: str, value: float) -> None:
        """Set a command interface; NaN clears it (its command is then not sent)."""
        try:
            device, local = self._commands[name]
        except KeyError:
            raise KeyError(f"no command interface {name!r}; known: {sorted(self._commands)}") from None
        device.stage(local, float(value))

    def get_command(self, name: str) -> float:
        """Current value of a command interface."""
        device, local = self._commands[name]
        return device.commands[local]

    def state_handle(self, name: str) -> StateHandle:
        """A state interface by reference, for a control loop: its ``.value`` is
        :meth:`get_state`'s without the look-up by name."""
        return StateHandle(self.state_name(name), self._states)

    def command_handle(self, name: str) -> CommandHandle:
        """A command interface by reference, for a control loop: setting its
        ``.value`` is :meth:`set_command` without the look-up by name."""
        try:
            device, local = self._commands[name]
        except KeyError:
            raise KeyError(f"no command interface {name!r}; known: {sorted(self._commands)}") from None
        return CommandHandle(name, device.commands, local)

    def device(self, name: str) -> Device:
        """The run-time device called ``name``."""
        for device in self.devices:
            if device.name == name:
                return device
        raise KeyError(f"no device {name!r}; known: {sorted(d.name for d in self.devices)}")

    # ---- snapshot ------------------------------------------------------
    def snapshot(self) -> SystemSnapshot:
        """A JSON-ready picture of devices, joints and buses right now, typed
        (:class:`~canplug.snapshot.SystemSnapshot`; every field in
        ``docs/snapshot.md``). It changes nothing: each device's health is as
        the last :meth:`read` judged it. What does not change while the system
        runs is looked up on the first call only."""
        builder: SnapshotBuilder | None = getattr(self, "_snapshot_builder", None)
        if builder is None:
            builder = SnapshotBuilder(self)
            self._snapshot_builder = builder
        return builder.build()


