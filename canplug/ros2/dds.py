"""DDS as ROS 2 (Jazzy, ``rmw_cyclonedds_cpp``) puts it on the wire.

- **Domain**: the configured id, else ``ROS_DOMAIN_ID``, else 0 (0 to 232).
- **Discovery range**: as ``rmw_cyclonedds_cpp`` turns ROS 2's settings
  into Cyclone configuration (:func:`domain_config`):
  ``ROS_LOCALHOST_ONLY=1`` (deprecated) or ``ROS_AUTOMATIC_DISCOVERY_RANGE=
  LOCALHOST``: multicast off, the participant index ``auto``, ``localhost``
  (and ``ROS_STATIC_PEERS``) as peers; ``OFF``: multicast off, no peers, a
  discovery tag of this process; ``SUBNET`` (the default): the static peers
  only; ``SYSTEM_DEFAULT``: nothing. ``CYCLONEDDS_URI`` then comes after that
  fragment, so the user's own Cyclone configuration has the last word.
- **Participant**: user data ``enclave=/;`` (ROS 2's graph counts a
  participant only with it).
- **Endpoints**: DDS topic ``rt/<fully qualified name>``, data representation
  XCDR1, user data ``typehash=RIHS01_<hex>;`` (``rmw_dds_common``'s
  ``encode_type_hash_for_user_data_qos``).
- **ros_discovery_info**: a ``ParticipantEntitiesInfo`` naming the node and
  the GUIDs of its readers and writers (reliable, transient local, depth 1),
  so that ``ros2 node list`` and ``ros2 topic info -v`` see the node.

The QoS profiles: the topic-based hardware interface's (:func:`sensor_data_qos`
for its state subscriber, :func:`joint_command_qos` for its command
publisher) and canplug's own, chosen to match more than that:
:func:`offered_qos` for what canplug publishes (reliable, transient local,
depth 1: a best-effort or reliable, volatile or transient-local subscriber
matches it), :func:`command_reader_qos` for the commands (reliable, volatile:
a reliable publisher matches, volatile or transient local, and a publisher
that stops is retransmitted its last command).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping
from typing import Any, TypeVar, cast

from cyclonedds.core import DDSException, Listener, Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from canplug.ros2_spec import MAX_DOMAIN_ID
from canplug.ros2.errors import Ros2Error
from canplug.ros2.messages import ROS_TYPE, Gid, Message, NodeEntitiesInfo, ParticipantEntitiesInfo
from canplug.ros2.msgdefs import type_hash
from canplug.ros2_spec import dds_topic

__all__ = ["Ros2Error", "DISCOVERY_TOPIC", "ENCLAVE_USER_DATA", "domain_id", "discovery_range",
           "domain_config", "loopback_config", "type_hash_user_data", "offered_qos",
           "command_reader_qos", "sensor_data_qos", "joint_command_qos", "default_qos",
           "discovery_qos", "listener", "matched_count", "serialized", "Participant"]

_log = logging.getLogger(__name__)

DISCOVERY_TOPIC = "ros_discovery_info"
"""The DDS topic of ROS 2's graph (no ``rt/`` prefix)."""
ENCLAVE_USER_DATA = b"enclave=/;"
"""A ROS 2 participant's user data (the root security enclave)."""
_RANGES = ("OFF", "LOCALHOST", "SUBNET", "SYSTEM_DEFAULT")
_MAX_AUTO_PARTICIPANT_INDEX = 32  # rmw_cyclonedds_cpp's choice for LOCALHOST

_T = TypeVar("_T", bound=Message)


def domain_id(configured: int | None, environ: Mapping[str, str] | None = None) -> int:
    """The domain: ``configured``, else ``ROS_DOMAIN_ID``, else 0.
    :class:`Ros2Error` for a ``ROS_DOMAIN_ID`` that is not 0 to 232."""
    if configured is not None:
        return configured
    env = os.environ if environ is None else environ
    text = env.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise Ros2Error(f"ROS_DOMAIN_ID: expected a domain id from 0 to {MAX_DOMAIN_ID}, "
                        f"found {text!r}")
    return value


def discovery_range(environ: Mapping[str, str] | None = None) -> str:
    """ROS 2's automatic discovery range as rcl reads it: ``LOCALHOST`` when
    ``ROS_LOCALHOST_ONLY=1``, else ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (unset:
    ``SUBNET``; a value rcl does not know: ``LOCALHOST``, with a warning)."""
    env = os.environ if environ is None else environ
    if env.get("ROS_LOCALHOST_ONLY", "").strip() == "1":
        return "LOCALHOST"
    value = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip()
    if not value:
        return "SUBNET"
    if value not in _RANGES:
        _log.warning("ROS_AUTOMATIC_DISCOVERY_RANGE: expected one of %s, found %r; assuming "
                     "LOCALHOST (as rcl does)", ", ".join(_RANGES), value)
        return "LOCALHOST"
    return value


def _peer(address: str) -> str:
    escaped = address.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")
    return f'<Peer address="{escaped}"/>'


def domain_config(environ: Mapping[str, str] | None = None) -> str | None:
    """The Cyclone DDS configuration ROS 2's discovery settings make, then
    ``CYCLONEDDS_URI`` (a file URL or XML: the user's own configuration,
    which overrides ours), comma-separated as Cyclone takes a list of
    fragments; ``None`` when both are empty (Cyclone's defaults)."""
    env = os.environ if environ is None else environ
    scope = discovery_range(env)
    peers = [p.strip() for p in env.get("ROS_STATIC_PEERS", "").split(";") if p.strip()]
    if scope == "SYSTEM_DEFAULT" or (scope == "OFF" and peers):
        if peers:
            _log.warning("ROS_STATIC_PEERS ignored: the discovery range is %s", scope)
        peers = []
    fragment = ""
    if scope == "LOCALHOST":
        fragment = ("<CycloneDDS><Domain><General><AllowMulticast>false</AllowMulticast></General>"
                    "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
                    f"<MaxAutoParticipantIndex>{_MAX_AUTO_PARTICIPANT_INDEX}</MaxAutoParticipantIndex>"
                    "<Peers>" + "".join(_peer(p) for p in ["localhost", *peers]) + "</Peers>"
                    "</Discovery></Domain></CycloneDDS>")
    elif scope == "OFF":
        fragment = ("<CycloneDDS><Domain><General><AllowMulticast>false</AllowMulticast></General>"
                    "<Discovery><ParticipantIndex>none</ParticipantIndex>"
                    f"<Tag>ros_discovery_off_{os.getpid()}</Tag></Discovery></Domain></CycloneDDS>")
    elif scope == "SUBNET" and peers:
        fragment = ("<CycloneDDS><Domain><Discovery><ParticipantIndex>auto</ParticipantIndex>"
                    f"<MaxAutoParticipantIndex>{_MAX_AUTO_PARTICIPANT_INDEX}</MaxAutoParticipantIndex>"
                    "<Peers>" + "".join(_peer(p) for p in peers) + "</Peers>"
                    "</Discovery></Domain></CycloneDDS>")
    user = env.get("CYCLONEDDS_URI", "").strip()
    parts = [p for p in (fragment, user) if p]
    return ",".join(parts) if parts else None


def loopback_config(max_participants: int = _MAX_AUTO_PARTICIPANT_INDEX) -> str:
    """A Cyclone DDS configuration that keeps DDS on this machine: the
    loopback interface only, multicast off, peers found on localhost by
    unicast (up to ``max_participants`` participants, the participant
    index ``auto``). For ``CYCLONEDDS_URI`` in tests and CI."""
    return ("<CycloneDDS><Domain Id=\"any\"><General><Interfaces>"
            "<NetworkInterface address=\"127.0.0.1\" multicast=\"false\"/></Interfaces>"
            "<AllowMulticast>false</AllowMulticast></General><Discovery>"
            "<ParticipantIndex>auto</ParticipantIndex>"
            f"<MaxAutoParticipantIndex>{max_participants}</MaxAutoParticipantIndex>"
            "<Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery></Domain></CycloneDDS>")


def type_hash_user_data(message: type[Message]) -> bytes:
    """``typehash=RIHS01_<hex>;``: an endpoint's user data for ``message``."""
    return f"typehash={type_hash(ROS_TYPE[message])};".encode()


def _xcdr1() -> Policy.DataRepresentation:
    return Policy.DataRepresentation(use_cdrv0_representation=True)


def offered_qos(message: type[Message]) -> Qos:
    """What canplug publishes with: reliable (a write never blocks: depth 1
    keeps only the newest sample), transient local, keep last 1."""
    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=0)),
               Policy.Durability.TransientLocal, Policy.History.KeepLast(1), _xcdr1(),
               Policy.Userdata(type_hash_user_data(message)))


def command_reader_qos(message: type[Message], depth: int = 16) -> Qos:
    """canplug's command subscription: reliable, volatile, keep last
    ``depth`` (several publishers' messages between two cycles all count)."""
    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
               Policy.Durability.Volatile, Policy.History.KeepLast(depth), _xcdr1(),
               Policy.Userdata(type_hash_user_data(message)))


def sensor_data_qos(message: type[Message]) -> Qos:
    """ROS 2's ``SensorDataQoS``: best effort, volatile, keep last 5 (the
    topic-based interface's state subscription)."""
    return Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
               Policy.History.KeepLast(5), _xcdr1(), Policy.Userdata(type_hash_user_data(message)))


def joint_command_qos(message: type[Message]) -> Qos:
    """``rclcpp::QoS(1)``: reliable, volatile, keep last 1 (the topic-based
    interface's command publisher)."""
    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
               Policy.Durability.Volatile, Policy.History.KeepLast(1), _xcdr1(),
               Policy.Userdata(type_hash_user_data(message)))


def default_qos(message: type[Message], depth: int = 10) -> Qos:
    """ROS 2's default QoS: reliable, volatile, keep last 10 (what a plain
    ``ros2 topic echo`` subscribes with)."""
    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
               Policy.Durability.Volatile, Policy.History.KeepLast(depth), _xcdr1(),
               Policy.Userdata(type_hash_user_data(message)))


def discovery_qos() -> Qos:
    """``ros_discovery_info``'s: reliable, transient local, keep last 1."""
    return offered_qos(ParticipantEntitiesInfo)


def listener(*, on_data_available: Callable[[Any], None] | None = None,
             on_subscription_matched: Callable[[Any, Any], None] | None = None,
             on_publication_matched: Callable[[Any, Any], None] | None = None,
             on_error: Callable[[str, BaseException], None] | None = None) -> Listener:
    """A Cyclone listener with the given callbacks, each run on one of
    Cyclone's threads and guarded: a callback for an entity being deleted
    (the binding hands it ``None``) is skipped, and an exception is given to
    ``on_error`` (callback name, exception) or logged, never raised into
    Cyclone's thread."""
    def guard(name: str, callback: Callable[..., None]) -> Callable[..., None]:
        def guarded(entity: Any, *status: Any) -> None:
            if entity is None:
                return
            try:
                callback(entity, *status)
            except Exception as exc:
                if on_error is not None:
                    on_error(name, exc)
                else:
                    _log.error("DDS %s callback failed: %s: %s", name, type(exc).__name__, exc)
        return guarded

    callbacks = {name: guard(name, callback) for name, callback in (
        ("on_data_available", on_data_available),
        ("on_subscription_matched", on_subscription_matched),
        ("on_publication_matched", on_publication_matched)) if callback is not None}
    made: Listener = cast(Any, Listener)(**callbacks)  # the binding's constructor is untyped
    return made


def matched_count(endpoint: Any) -> int:
    """How many remote endpoints a writer or reader is matched with now.

    Cyclone calls the publication- or subscription-matched listener given at
    an endpoint's creation for the matches made later, not for those made
    while it was created (with the endpoints its participant had discovered
    already): a subscriber that was there before canplug started would
    never be counted. So read the status once after creating the endpoint;
    the listener keeps the count from then on."""
    entity: Any = endpoint  # the binding's status getters are untyped
    if isinstance(endpoint, DataWriter):
        return int(entity.get_publication_matched_status().current_count)
    return int(entity.get_subscription_matched_status().current_count)


_SERIALIZED: dict[type[Any], type[Any]] = {}


def serialized(message: type[_T], data: bytes) -> _T:
    """A sample of ``message`` that is already ``data`` (its whole CDR
    serialization, as :mod:`canplug.ros2.cdr` makes it): a ``DataWriter`` of
    ``message`` takes it as one of its samples and writes those bytes (the
    binding's ``write()`` asks the sample to serialize itself)."""
    cls = _SERIALIZED.get(message)
    if cls is None:
        def serialize(self: Any, buffer: Any = None, endianness: Any = None,
                      use_version_2: bool | None = None) -> bytes:
            return bytes(self._canplug_cdr)

        cls = type(f"Serialized{message.__name__}", (message,), {"serialize": serialize})
        _SERIALIZED[message] = cls
    sample: _T = object.__new__(cls)
    object.__setattr__(sample, "_canplug_cdr", data)
    return sample


def _guid(entity: Any) -> bytes:
    return bytes(entity.guid.bytes)


class Participant:
    """One DDS participant, as a ROS 2 context: the domain opened with
    :func:`domain_config` (or joined, when this process has it open already),
    user data ``enclave=/;``, topics by their ROS 2 names, and the
    ``ros_discovery_info`` announcement of the nodes it hosts.

    :class:`Ros2Error` (one line) when the domain cannot be opened (no
    usable network interface, a bad ``CYCLONEDDS_URI``).
    """

    def __init__(self, domain: int, *, config: str | None = None,
                 environ: Mapping[str, str] | None = None) -> None:
        self.domain_id = domain
        if config is None:
            config = domain_config(environ)
        self._domain: Domain | None = None
        try:
            self._domain = Domain(domain, config)
        except DDSException as exc:
            if exc.code != DDSException.DDS_RETCODE_PRECONDITION_NOT_MET:
                raise Ros2Error(f"DDS: cannot open domain {domain}: {_reason(exc)} (check the "
                                f"network interfaces and CYCLONEDDS_URI)") from None
            # this process has the domain open already (another participant): join it
        try:
            self.participant = DomainParticipant(domain, qos=Qos(Policy.Userdata(ENCLAVE_USER_DATA)))
        except DDSException as exc:
            self._drop_domain()
            raise Ros2Error(f"DDS: cannot create a participant in domain {domain}: "
                            f"{_reason(exc)}") from None
        self.gid = _guid(self.participant)
        self._topics: dict[str, Topic[Any]] = {}
        self._entities: list[Any] = []  # readers and writers, deleted before the participant
        self.readers: dict[str, bytes] = {}
        """ROS topic -> GUID of each ROS reader (for ``ros_discovery_info``)."""
        self.writers: dict[str, bytes] = {}
        """ROS topic -> GUID of each ROS writer."""
        self._graph: DataWriter[Any] | None = None
        self._closed = False

    def _topic(self, name: str, message: type[Message]) -> Topic[Any]:
        topic = self._topics.get(name)
        if topic is None:
            try:
                topic = Topic(self.participant, name, cast(Any, message))
            except DDSException as exc:
                raise Ros2Error(f"DDS: cannot create topic {name}: {_reason(exc)}") from None
            self._topics[name] = topic
        return topic

    def writer(self, topic: str, message: type[Message], qos: Qos,
               listener: Listener | None = None) -> DataWriter[Any]:
        """A writer of ``message`` on ROS 2 topic ``topic`` (fully qualified)."""
        writer: DataWriter[Any] = DataWriter(self.participant, self._topic(dds_topic(topic), message),
                                            qos, listener=listener)
        self._entities.append(writer)
        self.writers[topic] = _guid(writer)
        return writer

    def reader(self, topic: str, message: type[Message], qos: Qos,
               listener: Listener | None = None) -> DataReader[Any]:
        """A reader of ``message`` on ROS 2 topic ``topic`` (fully qualified)."""
        reader: DataReader[Any] = DataReader(self.participant, self._topic(dds_topic(topic), message),
                                            qos, listener=listener)
        self._entities.append(reader)
        self.readers[topic] = _guid(reader)
        return reader

    def announce(self, node: str, namespace: str = "/") -> None:
        """Publish on ``ros_discovery_info`` that this participant hosts node
        ``namespace``/``node`` with every reader and writer made so far."""
        if self._graph is None:
            self._graph = DataWriter(self.participant,
                                     self._topic(DISCOVERY_TOPIC, ParticipantEntitiesInfo),
                                     discovery_qos())
        info = NodeEntitiesInfo(namespace, node, [Gid.of(g) for g in self.readers.values()],
                                [Gid.of(g) for g in self.writers.values()])
        self._graph.write(ParticipantEntitiesInfo(Gid.of(self.gid), [info]))

    def close(self) -> None:
        """Say the node is gone (an empty ``ros_discovery_info``, as a ROS 2
        node's destruction does), then delete the endpoints, the participant
        and the domain. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._graph is not None:
            _quietly(lambda: self._graph.write(ParticipantEntitiesInfo(Gid.of(self.gid), []))
                     if self._graph is not None else None)
            self._entities.append(self._graph)
            self._graph = None
        # endpoints first: each deletion tells the matched peers at once
        for entity in reversed(self._entities):
            _quietly(entity.__del__)
        self._entities.clear()
        for topic in self._topics.values():
            _quietly(topic.__del__)
        self._topics.clear()
        _quietly(self.participant.__del__)
        self._drop_domain()

    def _drop_domain(self) -> None:
        if self._domain is not None:
            _quietly(self._domain.__del__)
            self._domain = None


def _reason(exc: DDSException) -> str:
    """A DDS exception's reason, on one line, without the binding's suffix."""
    text = str(exc).split(" Occurred", 1)[0]
    return " ".join(text.split())


def _quietly(step: Callable[[], object]) -> None:
    try:
        step()
    except Exception as exc:  # closing must go on whatever one entity does
        _log.debug("DDS: closing: %s: %s", type(exc).__name__, exc)
