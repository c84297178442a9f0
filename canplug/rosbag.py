"""rosbag2 bags of a run (``canplug run --bag DIR``, ``canplug bag LOG CONFIG
DIR``), written with rosbags (the ``bag`` extra; no ROS install), so that
``ros2 bag``, Foxglove, PlotJuggler and rosbags itself open them.

A bag holds what the ROS 2 bridge publishes, under the same topic names,
types and message definitions (one source: :mod:`canplug.ros2`), so that a
live run and a bag look the same to a ROS tool:

- ``/robot_joint_states``, ``sensor_msgs/msg/JointState``: each cycle that
  brought new feedback, and at each status refresh;
- ``/dynamic_joint_states``, ``control_msgs/msg/DynamicJointState``: at the
  bridge's ``dynamic_joint_states_hz`` (50 Hz), and at each refresh;
- ``/diagnostics``, ``diagnostic_msgs/msg/DiagnosticArray``: at each status
  refresh (0.25 s by default), from its snapshot;
- ``/from_can_bus``, ``/to_can_bus``, ``can_msgs/msg/Frame``: every frame
  received, every frame sent.

The frames' topics are ros2_socketcan's: its receiver publishes what it
receives on ``from_can_bus`` and its sender sends what it takes on
``to_can_bus``, both ``can_msgs/msg/Frame`` with ``header.frame_id`` ``can``;
CAN FD frames on ``from_can_bus_fd`` / ``to_can_bus_fd`` as
``ros2_socketcan_msgs/msg/FdFrame``. One ros2_socketcan runs per interface,
so a configuration of several buses puts each bus's frames under a
namespace of its name (``/front/from_can_bus``); one bus has them at the top
(``/from_can_bus``). The ``ros2:`` section's namespace, when given, comes
first, as for the bridge's topics.

Stamps: a frame's header stamp and its log time are the frame's wall-clock
time (as ``--record`` writes it). A joint state's header stamp is the
wall-clock time of the newest feedback it holds (as the bridge stamps it),
its log time the wall-clock time of the cycle that read it. A message of a
status refresh is logged at the snapshot's ``unix_s``, so the snapshot and
the bag agree at that instant.

What the loop thread does: after each ``read()`` it copies the joints'
values (only when new feedback came) and, when due, every state interface,
packs them with :mod:`canplug.ros2.cdr` (a few µs) and queues the bytes; the
frames reach the bag through the bus taps of :mod:`canplug.recording`. The
recorder's writer thread hands both to rosbags.
"""

from __future__ import annotations

import math
import os
import re
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from canplug.errors import ConfigError
from canplug.ros2.cdr import DynamicJointStateEncoder, FrameEncoder, JointStateEncoder
from canplug.ros2_spec import Ros2Config
from canplug.ros2.diagnostics import diagnostics_cdr
from canplug.ros2.msgdefs import full_definition, type_hash
from canplug.ros2_spec import check_namespace, resolve_topic
from canplug.ros2.plan import dynamic_groups, resolve_topics, state_joints

if TYPE_CHECKING:
    import can

    from canplug.freshness import Freshness
    from canplug.interface_handles import StateHandle
    from canplug.snapshot import SystemSnapshot
    from canplug.system import CanSystem

__all__ = ["BAG_HINT", "STORAGES", "FRAME_TYPE", "FD_FRAME_TYPE", "BagLayout", "TopicSink",
           "RosBag", "StateSampler", "LiveSink", "LiveBag", "bag_layout", "require_rosbags",
           "ros2_config", "then"]

BAG_HINT: Final = 'pip install "canplug[bag]"'
STORAGES: Final = ("mcap", "sqlite3")
"""rosbag2's storage plugins, as ``ros2 bag record -s`` names them; MCAP is
rosbag2's default since Iron."""
FRAME_TYPE: Final = "can_msgs/msg/Frame"
FD_FRAME_TYPE: Final = "ros2_socketcan_msgs/msg/FdFrame"
JOINT_STATE: Final = "sensor_msgs/msg/JointState"
DYNAMIC_JOINT_STATE: Final = "control_msgs/msg/DynamicJointState"
DIAGNOSTIC_ARRAY: Final = "diagnostic_msgs/msg/DiagnosticArray"
_BAG_VERSION: Final = 9  # the metadata version rosbag2 of ROS 2 Jazzy writes
_NOT_NAME = re.compile(r"[^A-Za-z0-9_]")


def require_rosbags(what: str = "--bag") -> None:
    """Raise :class:`ConfigError` (one line naming the extra) when rosbags
    is not installed."""
    try:
        import rosbags.rosbag2  # noqa: F401
    except ImportError:
        raise ConfigError(f"{what} needs rosbags, which is not installed: {BAG_HINT}") from None


def ros2_config(spec: Any) -> Ros2Config:
    """The configuration's ``ros2:`` section (its topic names and
    namespace), or the bridge's defaults when it has none."""
    config = getattr(spec, "ros2", None)
    return config if isinstance(config, Ros2Config) else Ros2Config()


@dataclass(frozen=True)
class BagLayout:
    """A bag's topics: the bridge's (fully qualified names, as
    :func:`canplug.ros2.plan.resolve_topics` gives them) and, per bus, its
    frames' (``from_can_bus``, ``to_can_bus``, and the FD ones for a CAN FD
    bus)."""

    joint_states: str
    dynamic_joint_states: str
    diagnostics: str
    node: str
    buses: tuple[str, ...]
    frames: dict[str, tuple[str, str]]
    """Bus name -> (received topic, sent topic) of its classic frames."""
    fd_frames: dict[str, tuple[str, str]] = field(default_factory=dict)
    """Bus name -> (received, sent) of its CAN FD frames (FD buses only)."""
    dynamic_hz: float = 50.0

    def topics(self) -> list[tuple[str, str]]:
        """Every topic with its type, in the bag's order."""
        out = [(self.joint_states, JOINT_STATE), (self.dynamic_joint_states, DYNAMIC_JOINT_STATE),
               (self.diagnostics, DIAGNOSTIC_ARRAY)]
        for bus in self.buses:
            out.extend((topic, FRAME_TYPE) for topic in self.frames[bus])
            out.extend((topic, FD_FRAME_TYPE) for topic in self.fd_frames.get(bus, ()))
        return out


def _namespace_token(name: str) -> str:
    """A bus name as a ROS namespace token (letters, digits, ``_``; not
    starting with a digit)."""
    token = _NOT_NAME.sub("_", name) or "_"
    return f"_{token}" if token[0].isdigit() else token


def bag_layout(system: CanSystem, config: Ros2Config | None = None) -> BagLayout:
    """The topics of a bag of ``system`` (see the module's doc), under
    ``config``'s names and namespace (the bridge's defaults without)."""
    config = config if config is not None else Ros2Config()
    topics = resolve_topics(config)
    specs = system.spec.bus_specs
    frames: dict[str, tuple[str, str]] = {}
    fd_frames: dict[str, tuple[str, str]] = {}
    for spec in specs:
        base = "" if config.namespace == "/" else config.namespace
        namespace = check_namespace(base if len(specs) == 1
                                    else f"{base}/{_namespace_token(spec.name)}")
        frames[spec.name] = (resolve_topic("from_can_bus", namespace),
                             resolve_topic("to_can_bus", namespace))
        if spec.fd:
            fd_frames[spec.name] = (resolve_topic("from_can_bus_fd", namespace),
                                    resolve_topic("to_can_bus_fd", namespace))
    return BagLayout(topics["joint_states_topic"], topics["dynamic_joint_states_topic"],
                     topics["diagnostics_topic"], config.node_name,
                     tuple(s.name for s in specs), frames, fd_frames,
                     config.dynamic_joint_states_hz)


def _qos() -> Any:
    """The QoS rosbag2 records as offered: reliable, transient local, keep
    last 1, what the bridge publishes with (``canplug.ros2.dds.offered_qos``)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    never = QosTime(0x7FFFFFFF, 0xFFFFFFFF)  # rmw's "infinite" duration, as rosbag2 writes it
    return Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
               never, never, QosLiveliness.AUTOMATIC, never, False)


def _split_ns(ns: int) -> tuple[int, int]:
    """A ``builtin_interfaces/Time`` of Unix nanoseconds (before 1970: 0)."""
    if ns <= 0:
        return 0, 0
    sec, nanosec = divmod(ns, 1_000_000_000)
    return min(sec, 2**31 - 1), nanosec


class TopicSink:
    """Where a run's messages go, by topic (a rosbag2 bag, a Foxglove
    server): the frames of a :class:`~canplug.recording.Recorder` (as a
    python-can ``Listener``: each frame's ``channel`` the bus's index in
    ``layout.buses``, ``is_rx`` its direction) and the messages other
    threads :meth:`put`, all written by one thread (:meth:`write`,
    :meth:`frame`, :meth:`drain`, :meth:`stop`). A subclass writes."""

    def __init__(self, layout: BagLayout) -> None:
        self.layout = layout
        self.counts: Counter[str] = Counter()
        """Messages written, by topic."""
        self._queue: deque[tuple[str, int, bytes | dict[str, Any]]] = deque()
        self._frames = FrameEncoder()
        self.error: str | None = None
        """Why writing stopped (a full disk), if it did."""
        self.not_written = 0

    # ---- any thread ----------------------------------------------------------
    def put(self, topic: str, log_ns: int, data: bytes | dict[str, Any]) -> None:
        """Queue one message (serialized, or a JSON object) for the writing
        thread (one append)."""
        self._queue.append((topic, log_ns, data))

    # ---- the writing thread ------------------------------------------------
    def write(self, topic: str, log_ns: int, data: bytes | dict[str, Any]) -> None:
        """Write one message of ``topic`` logged at ``log_ns`` (Unix ns)."""
        raise NotImplementedError

    def wants(self, topic: str) -> bool:
        """Whether a message of ``topic`` would go anywhere (a bag: always)."""
        return True

    def frame(self, bus: str, stamp_ns: int, msg: can.Message, sent: bool) -> None:
        """Write one CAN frame of ``bus`` at its wall-clock ``stamp_ns``:
        ``can_msgs/msg/Frame`` (``ros2_socketcan_msgs/msg/FdFrame`` for CAN
        FD on an FD bus) on the bus's received or sent topic."""
        sec, nanosec = _split_ns(stamp_ns)
        fd = self.layout.fd_frames.get(bus)
        if msg.is_fd and fd is not None:
            topic = fd[0 if not sent else 1]
            if not self.wants(topic):
                return
            data = self._frames.fd(sec, nanosec, msg.arbitration_id, msg.is_extended_id,
                                   msg.is_error_frame, bytes(msg.data))
        else:
            topic = self.layout.frames[bus][0 if not sent else 1]
            if not self.wants(topic):
                return
            data = self._frames.classic(sec, nanosec, msg.arbitration_id, msg.is_remote_frame,
                                        msg.is_extended_id, msg.is_error_frame,
                                        min(msg.dlc, 8), bytes(msg.data))
        self.write(topic, stamp_ns, data)

    def on_message_received(self, msg: can.Message) -> None:
        """A frame from a :class:`~canplug.recording.Recorder`; the queued
        messages go first, in the order they came."""
        self.drain()
        channel = msg.channel
        index = channel if isinstance(channel, int) else 0
        self.frame(self.layout.buses[index], round(msg.timestamp * 1e9), msg, not msg.is_rx)

    def drain(self) -> None:
        """Write what :meth:`put` queued."""
        queue = self._queue
        while queue:
            topic, log_ns, data = queue.popleft()
            self.write(topic, log_ns, data)

    def stop(self) -> None:
        """Write what is queued and close."""
        self.drain()

    def close(self) -> None:
        """:meth:`stop`."""
        self.stop()


class RosBag(TopicSink):
    """A rosbag2 bag being written at ``path`` (a directory rosbags creates:
    ``metadata.yaml`` and the storage file), its topics those of ``layout``
    (see :class:`TopicSink` for who writes).

    :class:`ConfigError` (one line) for rosbags missing, an unknown
    ``storage``, or a path that exists (rosbags never writes over one)."""

    def __init__(self, path: str | Path, layout: BagLayout, *, storage: str = "mcap",
                 what: str = "--bag") -> None:
        require_rosbags(what)
        from rosbags.rosbag2 import StoragePlugin, Writer

        super().__init__(layout)
        if storage not in STORAGES:
            raise ConfigError(f"{what}: expected a storage of {', '.join(STORAGES)}, found "
                              f"{storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise ConfigError(f"{what} {self.path}: expected a new directory (a bag is written "
                              f"once, never over another), found one there")
        if not self.path.parent.is_dir():
            raise ConfigError(f"{what} {self.path}: expected an existing parent directory, "
                              f"found none at {self.path.parent}")
        if not os.access(self.path.parent, os.W_OK):
            raise ConfigError(f"{what} {self.path}: cannot create the bag: {self.path.parent} is "
                              f"not writable")
        self.storage = storage
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer: Any = Writer(self.path, version=_BAG_VERSION, storage_plugin=plugin)
        # opened by the thread that writes (sqlite3 binds a connection to its thread)
        self._connections: dict[str, Any] | None = None
        self._closed = False

    def write(self, topic: str, log_ns: int, data: bytes | dict[str, Any]) -> None:
        """Write one serialized message; after a failed write, count it instead."""
        if self.error is not None or self._closed or not isinstance(data, bytes):
            self.not_written += 1
            return
        try:
            connections = self._connections
            if connections is None:
                connections = self._open()
            self._writer.write(connections[topic], max(0, log_ns), data)
        except Exception as exc:  # a full disk: stop writing, say so once at the end
            self.error = f"writing {self.path} failed: {type(exc).__name__}: {exc}"
            self.not_written += 1
            return
        self.counts[topic] += 1

    def _open(self) -> dict[str, Any]:
        """Create the bag and its topics (on the writing thread's first write)."""
        writer = self._writer
        writer.open()
        qos = [_qos()]
        self._connections = {
            topic: writer.add_connection(topic, msgtype, msgdef=full_definition(msgtype),
                                         rihs01=type_hash(msgtype), offered_qos_profiles=qos)
            for topic, msgtype in self.layout.topics()}
        return self._connections

    def stop(self) -> None:
        """Write what is queued, then close the bag (rosbags writes its
        ``metadata.yaml``). Safe to call twice."""
        if self._closed:
            return
        self.drain()
        if self._connections is None and self.error is None:
            try:  # nothing was written: the bag is still made, with its topics
                self._open()
            except Exception as exc:
                self.error = f"creating {self.path} failed: {type(exc).__name__}: {exc}"
        self._closed = True
        if self._connections is None:
            return
        try:
            self._writer.close()
        except Exception as exc:
            self.error = self.error or f"closing {self.path} failed: {type(exc).__name__}: {exc}"

    close = stop

    def __enter__(self) -> RosBag:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class StateSampler:
    """The bag's messages of the system's state, taken in the control loop's
    thread: :meth:`cycle` after each ``read()``, :meth:`refresh` with each
    status snapshot. Each message is packed at once (the names and layouts
    are fixed: a few µs) and handed to ``put(topic, log_ns, data)``.

    What it writes follows the bridge's rules (:mod:`canplug.ros2.bridge`):
    a joint state holds the joints that have had feedback, each with its
    position, velocity and effort (NaN for one it lacks), stamped with the
    newest feedback's wall-clock time; the dynamic joint state holds every
    state interface of every joint and device."""

    def __init__(self, system: CanSystem, layout: BagLayout,
                 put: Callable[[str, int, bytes | dict[str, Any]], None], *,
                 devices: Mapping[str, str] | None = None, joint_hz: float | None = None) -> None:
        self.system = system
        self.layout = layout
        self._put = put
        # device name -> the topic of its JSON state (Foxglove's decoded signals per device)
        self._devices = [(d, devices[d.name]) for d in system.devices
                         if devices is not None and d.name in devices]
        joints = state_joints(system)
        self._joints: list[tuple[str, Freshness, tuple[StateHandle | None, ...]]] = [
            (name, device.freshness, handles) for name, device, handles in joints]
        self._stamps: list[int | None] = [None] * len(self._joints)
        self._encoders: dict[tuple[str, ...], JointStateEncoder] = {}
        groups = dynamic_groups(system)
        self._groups = [group.handles for group in groups]
        self._dynamic = DynamicJointStateEncoder([(g.name, g.interfaces) for g in groups])
        hz = layout.dynamic_hz
        self._dynamic_period_ns = None if not hz else round(1e9 / hz)
        self._next_dynamic_ns = 0
        # joint states at most this often (None: each cycle that brought feedback)
        self._joint_period_ns = None if not joint_hz else round(1e9 / joint_hz)
        self._next_joint_ns = 0
        self.cycles = 0

    # ---- per cycle ---------------------------------------------------------
    def cycle(self, now_ns: int | None = None, wall_offset_ns: int | None = None) -> None:
        """After a ``read()``: a joint state when any joint's feedback is
        newer than in the last one (at most every ``joint_hz``'s period, if
        given); a dynamic joint state (and each device's JSON state) when due.
        The diagnostics come with each status snapshot (:meth:`refresh`).
        ``now_ns`` is the system clock's time (default: now), and
        ``wall_offset_ns`` turns it into Unix time (default: the wall clock's
        offset now)."""
        now = self.system.clock.now_ns() if now_ns is None else now_ns
        offset = time.time_ns() - now if wall_offset_ns is None else wall_offset_ns
        self.cycles += 1
        joint_period = self._joint_period_ns
        if joint_period is None or now >= self._next_joint_ns:
            stamps = self._stamps
            changed = False
            for index, (_, freshness, _) in enumerate(self._joints):
                stamp = freshness.stamp_ns
                if stamp != stamps[index]:
                    stamps[index] = stamp
                    changed = True
            if changed:
                if joint_period is not None:
                    self._next_joint_ns = max(self._next_joint_ns + joint_period, now)
                self._joint_state(now + offset, offset)
        period = self._dynamic_period_ns
        if period is not None and now >= self._next_dynamic_ns:
            self._next_dynamic_ns = max(self._next_dynamic_ns + period, now)
            self._dynamic_state(now + offset)
            self._device_states(now, now + offset)

    __call__ = cycle

    def refresh(self, snapshot: Mapping[str, Any], now_ns: int | None = None,
                wall_offset_ns: int | None = None) -> None:
        """With a status snapshot (taken after the cycle's ``read()``, nothing
        read since): the joint state, dynamic joint state and diagnostics as
        they are, logged at the snapshot's ``unix_s`` (default; else at
        ``now_ns + wall_offset_ns``), so they agree with it."""
        if now_ns is not None and wall_offset_ns is not None:
            log_ns, offset = now_ns + wall_offset_ns, wall_offset_ns
        else:
            log_ns = round(float(snapshot["unix_s"]) * 1e9)
            offset = log_ns - round(float(snapshot["monotonic_s"]) * 1e9)
        self._joint_state(log_ns, offset)
        self._dynamic_state(log_ns)
        self._device_states(log_ns - offset, log_ns)
        self._diagnostics(snapshot, log_ns)

    # ---- the messages ----------------------------------------------------
    def _joint_state(self, log_ns: int, offset_ns: int) -> None:
        names: list[str] = []
        position: list[float] = []
        velocity: list[float] = []
        effort: list[float] = []
        newest = -1
        nan = math.nan
        for name, freshness, (p, v, e) in self._joints:
            stamp = freshness.stamp_ns
            if stamp is None:
                continue  # no feedback yet: left out, as the bridge does
            if stamp > newest:
                newest = stamp
            names.append(name)
            position.append(nan if p is None else p.value)
            velocity.append(nan if v is None else v.value)
            effort.append(nan if e is None else e.value)
        if newest < 0:
            return
        key = tuple(names)
        encoder = self._encoders.get(key)
        if encoder is None:
            encoder = self._encoders[key] = JointStateEncoder(key)
        sec, nanosec = _split_ns(newest + offset_ns)
        self._put(self.layout.joint_states, log_ns,
                  encoder.encode(sec, nanosec, position, velocity, effort))

    def _dynamic_state(self, log_ns: int) -> None:
        if not self._groups:
            return
        sec, nanosec = _split_ns(log_ns)
        values = [[h.value for h in handles] for handles in self._groups]
        self._put(self.layout.dynamic_joint_states, log_ns, self._dynamic.encode(sec, nanosec, values))

    def _device_states(self, now_ns: int, log_ns: int) -> None:
        """Each device's state interfaces (by local name, in their units),
        health and stream ages, as one JSON object per device."""
        for device, topic in self._devices:
            state: dict[str, Any] = {"health": device.health_state.value}
            for local, value in device.state.items():
                state[local] = value if math.isfinite(value) else None
            state["age_ms"] = {s.name: None if (age := s.freshness.age_ns(now_ns)) is None
                               else age / 1e6 for s in device.streams}
            self._put(topic, log_ns, state)

    def _diagnostics(self, snapshot: Mapping[str, Any], log_ns: int) -> None:
        system_snapshot: SystemSnapshot = snapshot  # type: ignore[assignment]
        self._put(self.layout.diagnostics, log_ns,
                  diagnostics_cdr(system_snapshot, node=self.layout.node, stamp_ns=log_ns))


def then(controller: Callable[[float, float], object] | None,
         after: Callable[[], object]) -> Callable[[float, float], None]:
    """A loop controller that runs ``controller`` (if any) and then ``after``
    (between ``read()`` and ``write()``: the cycle's state as read)."""
    def both(t: float, period: float) -> None:
        if controller is not None:
            controller(t, period)
        after()

    return both


class LiveSink:
    """A :class:`TopicSink` fed live: by a recorder's bus taps (the frames)
    and a :class:`StateSampler` in the loop (the states), both written by
    the recorder's writer thread, off the loop.

    :meth:`attach` the buses once the system is configured (before the
    first enable frame), run :attr:`sampler` after each ``read()`` (see
    :func:`then`) and :meth:`refresh` at each status snapshot; :meth:`close`
    after the shutdown, so the exit frames are in it."""

    def __init__(self, sink: TopicSink, system: CanSystem, *,
                 stamp: Callable[[], float] | None = None,
                 devices: Mapping[str, str] | None = None, path: str | Path = "sink",
                 joint_hz: float | None = None) -> None:
        from canplug.recording import Recorder

        self.sink = sink
        self.layout = sink.layout
        self.sampler = StateSampler(system, self.layout, sink.put, devices=devices,
                                    joint_hz=joint_hz)
        try:
            self.recorder = Recorder(path, self.layout.buses, writer=sink, stamp=stamp)
        except BaseException:
            sink.close()
            raise
        self.recorder.on_round = sink.drain

    def attach(self, buses: Sequence[Any]) -> None:
        """Tap the system's buses (see :meth:`Recorder.attach`)."""
        self.recorder.attach(buses)

    def refresh(self, snapshot: Mapping[str, Any]) -> None:
        """See :meth:`StateSampler.refresh`."""
        self.sampler.refresh(snapshot)

    def close(self) -> dict[str, int]:
        """Untap, write everything, close the sink; the messages per topic."""
        self.recorder.close()  # stops the sink too (it is the recorder's writer)
        return dict(self.sink.counts)


class LiveBag(LiveSink):
    """``canplug run --bag``: a :class:`RosBag` at ``path``, fed live."""

    def __init__(self, path: str | Path, system: CanSystem, *, storage: str = "mcap",
                 config: Ros2Config | None = None, stamp: Callable[[], float] | None = None) -> None:
        self.bag = RosBag(path, bag_layout(system, config), storage=storage)
        super().__init__(self.bag, system, stamp=stamp, path=path)
