"""`Ros2Bridge`: canplug as the robot side of ros2_control's topic-based
hardware interface, over DDS, off the control loop.

The control loop calls :meth:`Ros2Bridge.update` once per cycle, between
``read()`` and ``write()`` (it is a :data:`~canplug.loop.Controller`, so
``ControlLoop(system, rate, bridge)`` runs it). Its cost is O(joints) and it
never waits on DDS:

- **commands** wait in Cyclone's reader cache (its own threads put them
  there, no Python involved) until ``update()`` takes them (1 µs when there
  are none), reads them with :func:`~canplug.ros2.cdr.decode_joint_state`,
  checks them (a name canplug does not know is counted and warned about
  once, a value that is not finite is refused and counted, an array not as
  long as ``name`` is dropped) and stages the newest value of each
  interface on the command interfaces (``set_command``'s path: the clamp
  policies apply at encoding as for any command). A Python callback would
  have waited for the interpreter lock while the loop works
  (``docs/ros2.md``). Gains (``kp``, ``kd``, ...) come from the
  configuration, set once at :meth:`~Ros2Bridge.start`;
- **states**: ``update()`` copies each joint's position, velocity and effort
  (NaN for an interface a joint lacks) and writes them itself
  (``publish="inline"``, the default: the writer is reliable with a depth of
  1 and no blocking time, so a write never waits for a subscriber) or hands
  them to a publisher thread (``"thread"``: a newer cycle's states replace
  ones not yet written, counted). Every message is packed by
  :mod:`canplug.ros2.cdr` (4 joints: 2 µs), not by the binding's
  serializer; inline is the default because the thread, sharing the
  interpreter lock with a loop that is busy when awake, got to write a
  fraction of the cycles and held the lock when the loop wanted it
  (``benchmarks/ros2.py``, ``docs/ros2.md``). The
  JointState is stamped with the wall-clock time of the newest feedback it
  holds; a joint that never had feedback is left out;
- ``/dynamic_joint_states`` (every state interface of every joint and
  device) at ``dynamic_joint_states_hz``; ``/diagnostics`` (a status per
  device, and the bridge's) at ``diagnostics_hz`` and in the cycle a
  device's health, fault or bus health changes.

The command publisher's liveliness is the watchdog: when the last matched
publisher of the command topic goes away (the reader's subscription-matched
status), :meth:`CanSystem.trip_watchdog <canplug.CanSystem.trip_watchdog>`
applies the devices' ``on_watchdog`` actions at once, from that thread, and
holds: ``write()`` commands nothing, every joint goes back to idle, until a
command arrives after the trip, which releases the hold (the next
``write()`` re-enables the devices).
With ``command_timeout_ms``, no command for that long while a publisher is
matched does the same (for controllers that stream).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping
from typing import Any, Literal

from canplug import CanSystem, CommandHandle
from canplug.ros2_spec import Ros2Config
from canplug.ros2.cdr import DynamicJointStateEncoder, JointStateEncoder
from canplug.ros2.dds import (
    Participant,
    command_reader_qos,
    domain_id,
    listener,
    matched_count,
    offered_qos,
    serialized,
)
from canplug.ros2.errors import Ros2Error
from canplug.ros2.diagnostics import bridge_status, diagnostic_array, diagnostic_array_cdr
from canplug.ros2.messages import (
    DiagnosticArray,
    DynamicJointState,
    JointState,
    JointStateReading,
    MalformedSample,
)
from canplug.ros2.plan import BridgePlan, JointPlan, build_plan
from canplug.snapshot import BridgeStats, Ros2Snapshot, SystemSnapshot

__all__ = ["PublishMode", "BridgeStats", "Ros2Bridge"]

_log = logging.getLogger(__name__)

PublishMode = Literal["thread", "inline"]
"""Who writes the states: a publisher thread, or ``update()`` itself."""

_NAN = float("nan")
_CARRIED = ("position", "velocity", "effort")


class _StateJob:
    __slots__ = ("stamp_ns", "names", "position", "velocity", "effort")

    def __init__(self, stamp_ns: int, names: tuple[str, ...], position: list[float],
                 velocity: list[float], effort: list[float]) -> None:
        self.stamp_ns = stamp_ns
        self.names = names
        self.position = position
        self.velocity = velocity
        self.effort = effort


def _stamp(unix_ns: int) -> tuple[int, int]:
    """A ``builtin_interfaces/Time``'s (sec, nanosec) of Unix nanoseconds (before 1970: 0)."""
    if unix_ns <= 0:
        return 0, 0
    sec, nanosec = divmod(unix_ns, 1_000_000_000)
    return min(sec, 2**31 - 1), nanosec


class Ros2Bridge:
    """The ROS 2 bridge of one :class:`~canplug.CanSystem`.

    Build it (the ``ros2:`` section is checked against the system: a
    :class:`~canplug.ConfigError` for what does not fit, no DDS opened), then
    :meth:`start` it once the system is configured (DDS opened: a
    :class:`~canplug.ros2.Ros2Error` if it cannot be), call
    :meth:`update` once per control cycle, and :meth:`close` it when the
    loop has stopped. ``environ`` stands in for ``os.environ`` (``ROS_*``,
    ``CYCLONEDDS_URI``); ``dds_config`` replaces the Cyclone configuration
    the environment would make. ``other_joints``: the joints of the
    configuration's other buses, which other processes run (``--bus``): a
    command naming them is skipped quietly (``other_bus_joints``), not
    unknown.
    """

    def __init__(self, system: CanSystem, config: Ros2Config | None = None, *,
                 publish: PublishMode = "inline", environ: Mapping[str, str] | None = None,
                 dds_config: str | None = None, other_joints: Iterable[str] = ()) -> None:
        if publish not in ("thread", "inline"):
            raise ValueError(f"Ros2Bridge: expected publish 'thread' or 'inline', found {publish!r}")
        self.system = system
        self.config = config if config is not None else Ros2Config()
        self.plan: BridgePlan = build_plan(system, self.config, other_joints=other_joints)
        self.publish_mode: PublishMode = publish
        self._environ = environ
        self._dds_config = dds_config
        self.domain_id: int | None = None
        self.participant: Participant | None = None
        plan = self.plan
        self._commanded: dict[str, JointPlan] = plan.commanded
        self._other_joints = plan.other_joints
        self._joint_of: dict[CommandHandle, JointPlan] = {
            handle: joint for joint in plan.joints for handle in joint.commands.values()}
        self._driven: set[str] = set()  # joints a ROS command drives (gains on), since idle
        # per published joint, looked up once: its name, its device's main feedback
        # stream's freshness (its stamp is the feedback's arrival), its three state handles
        self._published = [(j.name, j.device.freshness, *j.states) for j in plan.joints
                           if any(s is not None for s in j.states)]
        self._devices = plan.devices
        clock = system.clock
        self._clock = clock
        self._lock = threading.Lock()  # the trip state (any thread) and the publisher's slots
        self._generation = 0  # bumped by each trip: commands from before it release nothing
        self._seen_generation = 0
        self._tripped: str | None = None  # why the bridge holds the watchdog, if it does
        self._last_command_ns: int | None = None  # the newest valid command's arrival, since armed
        self._timeout_ns = (None if self.config.command_timeout_ms is None
                            else round(self.config.command_timeout_ms * 1e6))
        self._warned: set[tuple[str, str]] = set()
        self._closing = False
        self._started = False
        # the publisher thread's slots, under _lock
        self._state_job: _StateJob | None = None
        self._dynamic_job: tuple[int, list[list[float]]] | None = None
        self._diag_job: tuple[int, SystemSnapshot, dict[str, Any], str | None] | None = None
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._stop = False
        dynamic_hz = self.config.dynamic_joint_states_hz
        self._dynamic_period_ns = None if dynamic_hz == 0 else round(1e9 / dynamic_hz)
        self._diag_period_ns = round(1e9 / self.config.diagnostics_hz)
        self._next_dynamic_ns = 0
        self._next_diag_ns = 0
        self._health: list[tuple[object, bool, bool]] = []
        self._watched: list[tuple[Any, Any]] = []
        # the messages sent every cycle, laid out once (canplug.ros2.cdr): by the joints in them
        self._state_encoders: dict[tuple[str, ...], JointStateEncoder] = {}
        self._dynamic_encoder = DynamicJointStateEncoder(
            [(group.name, group.interfaces) for group in plan.dynamic])
        self._counts: dict[str, int] = {
            "command_messages": 0, "commands_staged": 0, "unknown_joints": 0,
            "other_bus_joints": 0, "refused": 0,
            "malformed": 0, "unsupported": 0, "command_publishers": 0, "state_subscribers": 0,
            "states_published": 0, "states_superseded": 0, "dynamic_published": 0,
            "diagnostics_published": 0, "watchdog_trips": 0, "publish_errors": 0}
        self._last_error: str | None = None

    # ---- lifecycle -------------------------------------------------------
    def start(self) -> None:
        """Put every joint to idle (its device type's zero command, see
        :func:`~canplug.ros2.plan.idle_values`), open DDS (the domain, the
        node's endpoints, its ``ros_discovery_info``) and, with
        ``publish="thread"``, start the publisher thread.
        :class:`~canplug.ros2.Ros2Error` (one line) if DDS cannot be opened."""
        if self._started:
            raise Ros2Error("Ros2Bridge.start: started already")
        plan = self.plan
        self._idle()
        self.domain_id = domain_id(self.config.domain_id, self._environ)
        participant = Participant(self.domain_id, config=self._dds_config, environ=self._environ)
        self.participant = participant
        try:
            self._states_writer = participant.writer(
                plan.joint_states_topic, JointState, offered_qos(JointState),
                listener(on_publication_matched=self._on_state_matched,
                         on_error=self._callback_failed))
            self._dynamic_writer = (participant.writer(plan.dynamic_joint_states_topic,
                                                       DynamicJointState,
                                                       offered_qos(DynamicJointState))
                                    if self._dynamic_period_ns is not None else None)
            self._diag_writer = participant.writer(plan.diagnostics_topic, DiagnosticArray,
                                                   offered_qos(DiagnosticArray))
            # taken by update() (an empty take costs 1 µs; a callback would wait for the
            # interpreter lock the loop holds while it works)
            self._reader = participant.reader(
                plan.joint_commands_topic, JointStateReading, command_reader_qos(JointState),
                listener(on_subscription_matched=self._on_command_matched,
                         on_error=self._callback_failed))
            participant.announce(plan.node, plan.namespace)
            # the peers matched while the endpoints were created get no callback: count them now
            self._counts["state_subscribers"] = max(self._counts["state_subscribers"],
                                                    matched_count(self._states_writer))
            self._counts["command_publishers"] = max(self._counts["command_publishers"],
                                                     matched_count(self._reader))
        except BaseException:
            participant.close()
            self.participant = None
            raise
        self._started = True
        if self.publish_mode == "thread":
            self._thread = threading.Thread(target=self._publisher, name="canplug-ros2", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the publisher thread and close DDS (the peers see the node
        and its endpoints go at once). Closing is not a reason to apply the
        watchdog: the system's own shutdown makes the devices safe. Safe to
        call twice."""
        self._closing = True
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop = True
            self._wake.set()
            thread.join(timeout=5.0)
        participant, self.participant = self.participant, None
        if participant is not None:
            participant.close()

    def __enter__(self) -> Ros2Bridge:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---- the control loop's side -----------------------------------------
    def update(self, t: float | None = None, period: float | None = None) -> None:
        """Once per control cycle, between ``read()`` and ``write()``: stage
        the newest commands, apply the command timeout, hand the states on;
        ``/dynamic_joint_states`` and ``/diagnostics`` when due. Never waits
        on DDS. ``t`` and ``period`` (seconds) are accepted as a controller's."""
        if not self._started or self._closing:
            return
        now = self._clock.now_ns()
        if self._generation != self._seen_generation:
            self._seen_generation = self._generation
            self._idle()
        self._take_commands(now)
        if (self._timeout_ns is not None and self._last_command_ns is not None
                and self._tripped is None and now - self._last_command_ns > self._timeout_ns):
            self._trip(f"no command on {self.plan.joint_commands_topic} for "
                       f"{(now - self._last_command_ns) / 1e6:.1f} ms (command_timeout_ms "
                       f"{self.config.command_timeout_ms:g})")
        offset = time.time_ns() - now
        self._publish_states(offset)
        if self._dynamic_period_ns is not None and now >= self._next_dynamic_ns:
            self._next_dynamic_ns = max(self._next_dynamic_ns + self._dynamic_period_ns, now)
            values = [[h.value for h in group.handles] for group in self.plan.dynamic]
            self._hand_on("dynamic", (now + offset, values))
        if now >= self._next_diag_ns or self._health_changed():
            self._next_diag_ns = now + self._diag_period_ns
            self._hand_on("diagnostics", (now + offset, self.system.snapshot(), self.stats_dict(),
                                          self._tripped))

    __call__ = update

    def _idle(self) -> None:
        """Every joint back to its idle values (see :func:`~canplug.ros2.plan.idle_values`):
        at the start, and when the watchdog applied."""
        for joint in self.plan.joints:
            for local, value in joint.idle.items():
                handle = joint.commands.get(local) or joint.gain_handles[local]
                handle.value = value
        self._driven.clear()

    def _take_commands(self, now: int) -> None:
        """Stage what arrived on the command topic since the last cycle: per
        interface the newest value; checked (see :meth:`_checked`)."""
        generation = self._generation  # before the take: a trip after it releases nothing
        try:
            samples = self._reader.take(N=64)
        except Exception as exc:  # DDS must not stop the loop: counted, warned once
            self._counts["publish_errors"] += 1
            self._last_error = f"take commands: {type(exc).__name__}: {exc}"
            self._warn_once("take", "commands", f"taking commands failed: {exc} (counted)")
            return
        if not samples:
            return
        batch = self._checked(samples)
        if not batch:
            return
        driven = self._driven
        for handle, value in batch.items():
            joint = self._joint_of[handle]
            if joint.name not in driven:  # its first command since idle: its gains on
                driven.add(joint.name)
                for local, gain in joint.gains.items():
                    joint.gain_handles[local].value = gain
            handle.value = value
        self._counts["commands_staged"] += len(batch)
        self._last_command_ns = now
        with self._lock:
            release = self._tripped is not None and generation == self._generation
            if release:
                self._tripped = None
        if release:
            self.system.release_watchdog()
            _log.info("ros2: commands again on %s: the watchdog is released",
                      self.plan.joint_commands_topic)

    def _checked(self, samples: list[Any]) -> dict[CommandHandle, float]:
        """The command values of ``samples``, per interface the newest: a name
        no device drives is counted and warned about once, a value that is
        not finite refused, an array not as long as ``name`` dropped, a sample
        that is not a JointState counted as malformed."""
        batch: dict[CommandHandle, float] = {}
        counts = self._counts
        for sample in samples:
            if isinstance(sample, MalformedSample):
                counts["malformed"] += 1
                self._warn_once("malformed", "sample", f"a command sample is not a JointState: "
                                f"{sample.error} (counted)")
                continue
            if not isinstance(sample, JointState):
                continue  # a publisher's unregistration, not data
            counts["command_messages"] += 1
            names = sample.name
            arrays: list[tuple[str, list[float]]] = []
            for local, values in zip(_CARRIED, (sample.position, sample.velocity, sample.effort)):
                if not values:
                    continue
                if len(values) != len(names):
                    counts["malformed"] += 1
                    self._warn_once("malformed", local,
                                    f"a command's {local} holds {len(values)} values for "
                                    f"{len(names)} names: dropped (counted)")
                    continue
                arrays.append((local, values))
            for index, name in enumerate(names):
                joint = self._commanded.get(name)
                if joint is None:
                    if name in self._other_joints:
                        counts["other_bus_joints"] += 1  # another process's, not unknown
                        continue
                    counts["unknown_joints"] += 1
                    self._warn_once("unknown", name, f"a command names joint {name!r}, which no "
                                    f"device drives here: ignored (counted; known: "
                                    f"{sorted(self._commanded)})")
                    continue
                for local, values in arrays:
                    handle = joint.commands.get(local)
                    if handle is None:
                        counts["unsupported"] += 1
                        self._warn_once("unsupported", f"{name}/{local}",
                                        f"joint {name!r} has no {local} command interface: "
                                        f"its {local} commands are ignored (counted)")
                        continue
                    value = values[index]
                    if not math.isfinite(value):
                        counts["refused"] += 1
                        self._warn_once("refused", f"{name}/{local}",
                                        f"joint {name!r}: {local} command {value!r} refused "
                                        f"(not finite; counted, warned once)")
                        continue
                    batch[handle] = float(value)
        return batch

    def _publish_states(self, offset_ns: int) -> None:
        if not self._counts["state_subscribers"] and self.publish_mode == "inline":
            return  # nobody listens: a write would only feed the transient-local history
        names: list[str] = []
        position: list[float] = []
        velocity: list[float] = []
        effort: list[float] = []
        newest = -1
        nan = _NAN
        for name, freshness, p, v, e in self._published:
            stamp = freshness.stamp_ns
            if stamp is None:
                continue  # no feedback yet: the subscriber keeps its own initial value
            if stamp > newest:
                newest = stamp
            names.append(name)
            position.append(nan if p is None else p.value)
            velocity.append(nan if v is None else v.value)
            effort.append(nan if e is None else e.value)
        if newest < 0:
            return
        self._hand_on("states", _StateJob(newest + offset_ns, tuple(names), position, velocity,
                                          effort))

    def _health_changed(self) -> bool:
        """Whether a device's health, fault or bus health changed since the
        last cycle (O(devices))."""
        if not self._health:
            buses = self.system.buses
            self._watched = [(d, buses[d.bus]) for d in self._devices if d.bus in buses]
            self._health = [(None, False, False)] * len(self._watched)
        changed = False
        health = self._health
        for index, (device, bus) in enumerate(self._watched):
            key = (device.health_state, device.fault_code != 0, bus.healthy)
            if key != health[index]:
                health[index] = key
                changed = True
        return changed

    def _hand_on(self, kind: str, job: Any) -> None:
        if self.publish_mode == "inline":
            self._write(kind, job)
            return
        with self._lock:
            if kind == "states":
                if self._state_job is not None:
                    self._counts["states_superseded"] += 1
                self._state_job = job
            elif kind == "dynamic":
                self._dynamic_job = job
            else:
                self._diag_job = job
        self._wake.set()

    # ---- writing -----------------------------------------------------------
    def _publisher(self) -> None:
        """The publisher thread: waits to be woken, writes what is newest."""
        while not self._stop:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                state, self._state_job = self._state_job, None
                dynamic, self._dynamic_job = self._dynamic_job, None
                diag, self._diag_job = self._diag_job, None
            if state is not None:
                self._write("states", state)
            if dynamic is not None:
                self._write("dynamic", dynamic)
            if diag is not None:
                self._write("diagnostics", diag)

    def _write(self, kind: str, job: Any) -> None:
        """Pack one message and write it; an error is counted, never raised
        (the loop must not stop for DDS)."""
        try:
            if kind == "states":
                encoder = self._state_encoders.get(job.names)
                if encoder is None:
                    encoder = self._state_encoders[job.names] = JointStateEncoder(job.names)
                sec, nanosec = _stamp(job.stamp_ns)
                data = encoder.encode(sec, nanosec, job.position, job.velocity, job.effort)
                self._states_writer.write(serialized(JointState, data))
                self._counts["states_published"] += 1
            elif kind == "dynamic":
                stamp_ns, values = job
                if self._dynamic_writer is not None:
                    sec, nanosec = _stamp(stamp_ns)
                    data = self._dynamic_encoder.encode(sec, nanosec, values)
                    self._dynamic_writer.write(serialized(DynamicJointState, data))
                    self._counts["dynamic_published"] += 1
            else:
                stamp_ns, snapshot, counters, held = job
                array = diagnostic_array(snapshot, node=self.plan.node, stamp_ns=stamp_ns,
                                         bridge=bridge_status(self.plan.node, counters, held))
                self._diag_writer.write(serialized(DiagnosticArray, diagnostic_array_cdr(array)))
                self._counts["diagnostics_published"] += 1
        except Exception as exc:
            self._counts["publish_errors"] += 1
            self._last_error = f"{kind}: {type(exc).__name__}: {exc}"
            if ("write", kind) not in self._warned:
                self._warned.add(("write", kind))
                _log.warning("ros2: writing %s failed: %s (counted; warned once)", kind, exc)

    # ---- DDS callbacks (Cyclone's threads) ---------------------------------
    def _callback_failed(self, name: str, exc: BaseException) -> None:
        self._last_error = f"{name}: {type(exc).__name__}: {exc}"
        self._warn_once("callback", name, f"DDS {name} failed: {type(exc).__name__}: {exc} "
                        f"(warned once)")

    def _on_command_matched(self, reader: Any, status: Any) -> None:
        count = int(status.current_count)
        self._counts["command_publishers"] = count
        if self._closing or count != 0 or status.current_count_change >= 0:
            return
        self._trip(f"the last command publisher of {self.plan.joint_commands_topic} went away")

    def _on_state_matched(self, writer: Any, status: Any) -> None:
        self._counts["state_subscribers"] = int(status.current_count)

    def _trip(self, reason: str) -> None:
        """Apply the watchdog now and hold it (any thread)."""
        with self._lock:
            self._generation += 1
            self._tripped = reason
            self._last_command_ns = None  # the timeout re-arms with the next command
        try:  # what came before the trip is dropped: it must not release the hold
            self._reader.take(N=1024)
        except Exception as exc:
            self._last_error = f"drop commands: {type(exc).__name__}: {exc}"
        self._counts["watchdog_trips"] += 1
        try:
            self.system.trip_watchdog(f"ros2: {reason}")
        except Exception as exc:  # a DDS thread must not die of it; the hold is set all the same
            self._last_error = f"trip_watchdog: {type(exc).__name__}: {exc}"
            _log.error("ros2: applying the watchdog failed: %s", exc)

    def _warn_once(self, kind: str, key: str, message: str) -> None:
        if (kind, key) not in self._warned:
            self._warned.add((kind, key))
            _log.warning("ros2: %s", message)

    # ---- reporting ---------------------------------------------------------
    @property
    def held(self) -> str | None:
        """Why the bridge holds the watchdog (publisher gone, timeout), or ``None``."""
        return self._tripped

    @property
    def stats(self) -> BridgeStats:
        """The bridge's counters."""
        counts = self._counts
        return {"command_messages": counts["command_messages"],
                "commands_staged": counts["commands_staged"],
                "unknown_joints": counts["unknown_joints"],
                "other_bus_joints": counts["other_bus_joints"], "refused": counts["refused"],
                "malformed": counts["malformed"], "unsupported": counts["unsupported"],
                "command_publishers": counts["command_publishers"],
                "state_subscribers": counts["state_subscribers"],
                "states_published": counts["states_published"],
                "states_superseded": counts["states_superseded"],
                "dynamic_published": counts["dynamic_published"],
                "diagnostics_published": counts["diagnostics_published"],
                "watchdog_trips": counts["watchdog_trips"],
                "publish_errors": counts["publish_errors"], "last_error": self._last_error}

    def stats_dict(self) -> dict[str, Any]:
        """:attr:`stats` as a plain dict (the bridge's diagnostic key values)."""
        return dict(self.stats)

    @property
    def node(self) -> str:
        """The node's fully qualified name (``/canplug``, ``/arm/canplug_front``)."""
        namespace = self.plan.namespace
        return f"{'' if namespace == '/' else namespace}/{self.plan.node}"

    def snapshot(self) -> Ros2Snapshot:
        """The bridge in an app's snapshot (``ros2``): node, domain, hold, counters."""
        return {"node": self.node, "domain_id": self.domain_id, "held": self._tripped,
                **self.stats}
