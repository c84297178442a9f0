"""Foxglove live (``canplug run --foxglove [PORT]``): the run's channels
served by foxglove-sdk's WebSocket server (the ``foxglove`` extra), which
Foxglove (the app or app.foxglove.dev: *Open connection* -> *Foxglove
WebSocket* -> ``ws://127.0.0.1:8765``) and any client of its
``foxglove.sdk.v1`` protocol subscribe to.

The channels are the ROS 2 bridge's and the bag's (:mod:`canplug.rosbag`):
the same topics, ROS 2 types, ``.msg`` definitions (schema encoding
``ros2msg``) and CDR bytes (message encoding ``cdr``), so Foxglove's panels
read them as they read a ROS 2 robot's, plus one JSON channel per device
with its decoded signals:

- ``/robot_joint_states``: ``sensor_msgs/msg/JointState`` (at most
  :data:`JOINT_HZ` a second), cdr;
- ``/dynamic_joint_states``: ``control_msgs/msg/DynamicJointState``, cdr;
- ``/diagnostics``: ``diagnostic_msgs/msg/DiagnosticArray``, cdr;
- ``/canplug/devices/<device>``: a JSON schema ``canplug.Device.<device>``
  (its state interfaces with their units, health, each stream's age), json;
- ``/from_can_bus``, ``/to_can_bus`` (per bus, as the bag):
  ``can_msgs/msg/Frame``, cdr, with ``--foxglove-frames`` only.

Off the loop, as the bag: the loop thread packs the states (a few µs) and
queues them; the recorder's writer thread hands them to the server, whose
own (Rust) threads send them. The frames (8,000 to 16,000 a second on a busy
bus: what a plot of joints does not need) are served only when asked
(``--foxglove-frames``), through the bus taps; a frame channel nobody
subscribes to costs no encoding.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final

from canplug.errors import ConfigError, TransportError
from canplug.ros2_spec import Ros2Config
from canplug.ros2.msgdefs import full_definition
from canplug.ros2_spec import resolve_topic
from canplug.rosbag import FD_FRAME_TYPE, FRAME_TYPE, BagLayout, LiveSink, TopicSink, bag_layout

if TYPE_CHECKING:
    from canplug.system import CanSystem

__all__ = ["FOXGLOVE_HINT", "DEFAULT_PORT", "SUBPROTOCOL", "JOINT_HZ", "FoxgloveSink", "LiveFoxglove",
           "device_topics", "device_schema", "require_foxglove"]

FOXGLOVE_HINT: Final = 'pip install "canplug[foxglove]"'
DEFAULT_PORT: Final = 8765
"""Foxglove's WebSocket port."""
SUBPROTOCOL: Final = "foxglove.sdk.v1"
"""The WebSocket subprotocol foxglove-sdk's server speaks."""
JOINT_HZ: Final = 100.0
"""The most joint states a second Foxglove gets (a bag gets each cycle's):
more than a display draws, a tenth of a 1 kHz loop's packing."""


def require_foxglove(what: str = "--foxglove") -> None:
    """Raise :class:`ConfigError` (one line naming the extra) when
    foxglove-sdk is not installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise ConfigError(f"{what} needs foxglove-sdk, which is not installed: "
                          f"{FOXGLOVE_HINT}") from None


def device_topics(system: CanSystem, config: Ros2Config | None = None) -> dict[str, str]:
    """Each device's JSON channel: ``/<node>/devices/<device>`` (in the
    ``ros2:`` namespace, as the bridge's topics)."""
    config = config if config is not None else Ros2Config()
    return {d.name: resolve_topic(f"~/devices/{d.name}", config.namespace, config.node_name)
            for d in system.devices}


def device_schema(system: CanSystem, name: str) -> dict[str, Any]:
    """The JSON schema of device ``name``'s channel: each state interface a
    number (``null`` before its first frame) described by its unit."""
    device = system.device(name)
    properties: dict[str, Any] = {
        "health": {"type": "string", "enum": ["ok", "stale", "lost"]},
        "age_ms": {"type": "object", "description": "age of each feedback stream's newest frame, ms",
                   "properties": {s.name: {"type": ["number", "null"]} for s in device.streams}},
    }
    for local in device.state_specs:
        unit = device.state_units.get(local)
        properties[local] = {"type": ["number", "null"],
                             **({"description": unit} if unit else {})}
    return {"type": "object", "title": f"canplug.Device.{name}", "properties": properties}


class FoxgloveSink(TopicSink):
    """foxglove-sdk's WebSocket server on ``host:port`` (0: a free port) in
    a context of its own, with a channel per topic of ``layout`` and per
    device of ``devices`` (name -> topic, the schemas ``schemas``)."""

    def __init__(self, layout: BagLayout, devices: Mapping[str, str],
                 schemas: Mapping[str, dict[str, Any]], *, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", frames: bool = False) -> None:
        require_foxglove()
        import foxglove

        super().__init__(layout)
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="canplug", host=host, port=port,
                                                context=self._context)
        except Exception as exc:  # a port in use, a privileged one
            raise TransportError(f"--foxglove {port}: cannot serve on {host}: {exc}") from None
        self.host = host
        self.port: int = int(self.server.port)
        self._channels: dict[str, Any] = {}
        self.frames = frames
        """Whether the frames' channels are served (``--foxglove-frames``)."""
        for topic, msgtype in layout.topics():
            if not frames and msgtype in (FRAME_TYPE, FD_FRAME_TYPE):
                continue
            schema = foxglove.Schema(name=msgtype, encoding="ros2msg",
                                     data=full_definition(msgtype).encode())
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr",
                                                     context=self._context)
        self.device_topics = dict(devices)
        for name, topic in devices.items():
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=f"canplug.Device.{name}", encoding="jsonschema",
                                              data=json.dumps(schemas[name]).encode()),
                message_encoding="json", context=self._context)
        self._closed = False

    @property
    def url(self) -> str:
        """Where Foxglove connects: ``ws://127.0.0.1:PORT``."""
        return f"ws://{self.host}:{self.port}"

    def wants(self, topic: str) -> bool:
        """Whether a client subscribes to ``topic`` now."""
        channel = self._channels.get(topic)
        return channel is not None and bool(channel.has_sinks())

    def write(self, topic: str, log_ns: int, data: bytes | dict[str, Any]) -> None:
        """Log one message on its channel (nothing when nobody subscribes);
        an error is counted, never raised."""
        if self._closed:
            return
        channel = self._channels.get(topic)
        if channel is None or not channel.has_sinks():
            return
        try:
            channel.log(data if isinstance(data, bytes) else json.dumps(data).encode(),
                        log_time=max(0, log_ns))
        except Exception as exc:
            self.not_written += 1
            self.error = self.error or f"Foxglove: {type(exc).__name__}: {exc}"
            return
        self.counts[topic] += 1

    def stop(self) -> None:
        """Stop the server (clients see it close). Safe to call twice."""
        if self._closed:
            return
        self.drain()
        self._closed = True
        try:
            self.server.stop()
        except Exception as exc:
            self.error = self.error or f"Foxglove: stopping: {type(exc).__name__}: {exc}"

    close = stop


class LiveFoxglove(LiveSink):
    """``canplug run --foxglove``: a :class:`FoxgloveSink` fed live."""

    def __init__(self, system: CanSystem, *, port: int = DEFAULT_PORT,
                 config: Ros2Config | None = None, host: str = "127.0.0.1",
                 frames: bool = False) -> None:
        layout = bag_layout(system, config)
        topics = device_topics(system, config)
        schemas = {name: device_schema(system, name) for name in topics}
        self.foxglove = FoxgloveSink(layout, topics, schemas, port=port, host=host, frames=frames)
        super().__init__(self.foxglove, system, devices=topics, path=self.foxglove.url,
                         joint_hz=JOINT_HZ)

    def attach(self, buses: Sequence[Any]) -> None:
        """Tap the buses for the frames' channels, if they are served (else
        the frames cost nothing)."""
        if self.foxglove.frames:
            super().attach(buses)
