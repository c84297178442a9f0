"""The ros2_control side of the topic-based hardware interface, over DDS,
without ROS 2: for tests, benchmarks and CI on a machine with no ROS 2.

:class:`TopicBasedPeer` does on the wire what
``joint_state_topic_hardware_interface/JointStateTopicSystem`` does: it
publishes ``sensor_msgs/JointState`` commands on ``/robot_joint_commands``
with ``rclcpp::QoS(1)`` (reliable, volatile, keep last 1), stamped with the
wall clock, and subscribes ``/robot_joint_states`` with ``SensorDataQoS``
(best effort, keep last 5). It also subscribes ``/dynamic_joint_states`` and
``/diagnostics`` with ROS 2's default QoS, and both QoS profiles can be
replaced (the QoS-mismatch cases).

``python -m canplug.ros2.peer --domain N --drive j1=0.5,j2=-0.3`` runs it as
a process of its own: it waits for states, diagnostics and dynamic joint
states (``--no-wait-all``: states only), commands the targets as the
interface does (each control period, while a joint's state is not at its
command), and when every joint is within ``--tolerance`` prints what it saw
as one JSON line and exits, closing its participant (the command publisher
goes away: canplug's watchdog applies).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from cyclonedds.core import Qos

from canplug.ros2.dds import (
    Participant,
    default_qos,
    joint_command_qos,
    listener,
    matched_count,
    sensor_data_qos,
)
from canplug.ros2.messages import (
    DiagnosticArray,
    DynamicJointState,
    Header,
    JointState,
    JointStateReading,
    time_of_ns,
)

__all__ = ["TopicBasedPeer", "main"]


class TopicBasedPeer:
    """A DDS participant playing ros2_control's topic-based interface.

    ``state_qos`` / ``command_qos`` replace the interface's own
    (:func:`~canplug.ros2.dds.sensor_data_qos`,
    :func:`~canplug.ros2.dds.joint_command_qos`). ``on_state`` is called on
    Cyclone's thread with each JointState and the wall-clock nanoseconds it
    was taken at.
    """

    def __init__(self, domain: int, *, joint_states_topic: str = "/robot_joint_states",
                 joint_commands_topic: str = "/robot_joint_commands",
                 dynamic_joint_states_topic: str = "/dynamic_joint_states",
                 diagnostics_topic: str = "/diagnostics", state_qos: Qos | None = None,
                 command_qos: Qos | None = None, dds_config: str | None = None,
                 environ: Mapping[str, str] | None = None,
                 on_state: Callable[[JointState, int], None] | None = None) -> None:
        self._lock = threading.Lock()
        self.state: JointState | None = None
        """The newest joint state received."""
        self.states_received = 0
        self.dynamic: DynamicJointState | None = None
        self.dynamic_received = 0
        self.diagnostics: DiagnosticArray | None = None
        self.diagnostics_received = 0
        self.state_publishers = 0
        """canplug's state writers matched with this peer's reader, now."""
        self.command_subscribers = 0
        """Command readers matched with this peer's writer, now."""
        self._on_state = on_state
        self.participant = Participant(domain, config=dds_config, environ=environ)
        try:
            self.commands = self.participant.writer(
                joint_commands_topic, JointState,
                command_qos if command_qos is not None else joint_command_qos(JointState),
                listener(on_publication_matched=self._command_matched))
            # read with canplug's decoder: a subscriber as cheap as a C++ one, so that
            # on a small machine its CPU does not weigh on canplug's in a benchmark
            self._states = self.participant.reader(
                joint_states_topic, JointStateReading,
                state_qos if state_qos is not None else sensor_data_qos(JointState),
                listener(on_data_available=self._take_states,
                         on_subscription_matched=self._state_matched))
            self._dynamic = self.participant.reader(
                dynamic_joint_states_topic, DynamicJointState, default_qos(DynamicJointState),
                listener(on_data_available=self._take_dynamic))
            self._diagnostics = self.participant.reader(
                diagnostics_topic, DiagnosticArray, default_qos(DiagnosticArray),
                listener(on_data_available=self._take_diagnostics))
            self.command_subscribers = max(self.command_subscribers, matched_count(self.commands))
            self.state_publishers = max(self.state_publishers, matched_count(self._states))
        except BaseException:
            self.participant.close()
            raise

    # Cyclone's threads
    def _take_states(self, reader: Any) -> None:
        now = time.time_ns()
        for sample in reader.take(N=16):
            if isinstance(sample, JointState):
                with self._lock:
                    self.state = sample
                    self.states_received += 1
                if self._on_state is not None:
                    self._on_state(sample, now)

    def _take_dynamic(self, reader: Any) -> None:
        for sample in reader.take(N=16):
            if isinstance(sample, DynamicJointState):
                with self._lock:
                    self.dynamic = sample
                    self.dynamic_received += 1

    def _take_diagnostics(self, reader: Any) -> None:
        for sample in reader.take(N=16):
            if isinstance(sample, DiagnosticArray):
                with self._lock:
                    self.diagnostics = sample
                    self.diagnostics_received += 1

    def _state_matched(self, reader: Any, status: Any) -> None:
        self.state_publishers = int(status.current_count)

    def _command_matched(self, writer: Any, status: Any) -> None:
        self.command_subscribers = int(status.current_count)

    # the caller's thread
    def command(self, names: Sequence[str], position: Sequence[float] = (),
                velocity: Sequence[float] = (), effort: Sequence[float] = (),
                stamp_ns: int | None = None) -> None:
        """Publish one command message, as the interface's ``write()`` does
        (stamped with the wall clock unless ``stamp_ns`` is given)."""
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self.commands.write(JointState(Header(time_of_ns(stamp), ""), list(names),
                                       [float(v) for v in position], [float(v) for v in velocity],
                                       [float(v) for v in effort]))

    def positions(self) -> dict[str, float]:
        """The newest state's positions by joint name."""
        with self._lock:
            state = self.state
        return {} if state is None else dict(zip(state.name, state.position))

    def wait(self, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
        """Whether ``predicate()`` came true within ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while True:
            if predicate():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(poll_s)

    def close(self) -> None:
        """Close the participant (its endpoints go at once)."""
        self.participant.close()


def _targets(text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected joint=position, found {item!r}")
        out[name.strip()] = float(value)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Drive joints to targets as the topic-based interface would, report
    what was seen as one JSON line, exit (0: every joint reached)."""
    parser = argparse.ArgumentParser(prog="python -m canplug.ros2.peer", description=__doc__)
    parser.add_argument("--domain", type=int, required=True)
    parser.add_argument("--drive", type=_targets, required=True, help="j1=0.5,j2=-0.3")
    parser.add_argument("--tolerance", type=float, default=0.02, help="rad (default 0.02)")
    parser.add_argument("--rate", type=float, default=100.0, help="control rate, Hz (default 100)")
    parser.add_argument("--timeout", type=float, default=60.0, help="s (default 60)")
    parser.add_argument("--threshold", type=float, default=1e-5,
                        help="trigger_joint_command_threshold (default 1e-5)")
    parser.add_argument("--no-wait-all", dest="wait_all", action="store_false",
                        help="drive once states come, without waiting for diagnostics and "
                             "dynamic joint states")
    args = parser.parse_args(argv)
    peer = TopicBasedPeer(args.domain)
    report: dict[str, Any] = {"targets": args.drive}
    try:
        names = list(args.drive)
        got_states = peer.wait(lambda: all(n in peer.positions() for n in names), args.timeout)
        report["states_seen"] = got_states
        if args.wait_all:
            report["all_seen"] = peer.wait(
                lambda: peer.diagnostics_received > 0 and peer.dynamic_received > 0, args.timeout)
        report["first_positions"] = peer.positions()
        reached = False
        published = 0
        end = time.monotonic() + args.timeout
        period = 1.0 / args.rate
        while got_states and time.monotonic() < end:
            positions = peer.positions()
            error = sum(abs(positions.get(n, float("nan")) - args.drive[n]) for n in names)
            if error <= args.tolerance * len(names):
                reached = True
                break
            if error > args.threshold:  # as the interface: publish only when off target
                peer.command(names, [args.drive[n] for n in names])
                published += 1
            time.sleep(period)
        report.update(reached=reached, commands_published=published,
                      final_positions=peer.positions(), states_received=peer.states_received,
                      dynamic_received=peer.dynamic_received,
                      diagnostics_received=peer.diagnostics_received,
                      diagnostics=None if peer.diagnostics is None else
                      {s.name: [s.level, s.message] for s in peer.diagnostics.status},
                      dynamic_names=None if peer.dynamic is None else list(peer.dynamic.joint_names))
        print(json.dumps(report), flush=True)
        return 0 if reached else 1
    finally:
        peer.close()


if __name__ == "__main__":
    sys.exit(main())
