"""``/diagnostics`` from a system snapshot: one ``DiagnosticStatus`` per
device, and one for the bridge itself.

A device's level, from its health (``docs/health.md``) and faults:

======== ======================================================================
level    when
======== ======================================================================
ERROR    a fault is confirmed (the fault's names), or the device's bus is not
         healthy (the bus's last error)
STALE    ``lost``: no feedback for the lost timeout, or none yet
WARN     ``stale``: feedback older than the stale timeout, or replies missed
OK       ``ok``
======== ======================================================================

The key values are the snapshot's key figures (``health``, ``rx``, ``tx``,
``missed``, ``faults``, ``fault``, ``feedback_age_ms``, ``bus``, ...) and the
device-scoped state interfaces (``temperature``, ...), as text.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from canplug.ros2.cdr import Status, encode_diagnostic_array
from canplug.snapshot import DeviceSnapshot, SystemSnapshot

if TYPE_CHECKING:  # the message classes need DDS's binding: imported where they are built
    from canplug.ros2.messages import DiagnosticArray, DiagnosticStatus

# diagnostic_msgs/DiagnosticStatus's levels (canplug.ros2.messages has them too,
# with the binding; these need none: a bag or Foxglove writes diagnostics without DDS)
LEVEL_OK = 0
LEVEL_WARN = 1
LEVEL_ERROR = 2
LEVEL_STALE = 3

__all__ = ["device_level", "device_status", "bridge_status", "diagnostic_array",
           "diagnostic_array_cdr", "device_status_values", "diagnostic_statuses",
           "diagnostics_cdr"]

_KEYS = ("health", "rx", "tx", "missed", "faults", "fault", "feedback_age_ms", "bus", "type",
         "node_id", "joint", "transport_healthy", "stale_events", "lost_events", "recoveries",
         "command_errors", "last_error")
_KNOWN = set(DeviceSnapshot.__required_keys__) | set(DeviceSnapshot.__optional_keys__)


def _text(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else "nan"
    return str(value)


def _ms(seconds: float | None) -> str:
    return "none" if seconds is None else f"{seconds * 1e3:.1f}"


def device_level(device: DeviceSnapshot, bus_error: str | None = None) -> tuple[int, str]:
    """A device's diagnostic level and the message that says why."""
    if device["fault"]:
        return LEVEL_ERROR, f"fault: {device['fault']}"
    if not device["transport_healthy"]:
        return LEVEL_ERROR, f"bus {device['bus']}: {bus_error or 'not healthy'}"
    age = device["age_s"]
    if device["health"] == "lost":
        return LEVEL_STALE, ("lost: no feedback yet" if age is None
                             else f"lost: no feedback for {_ms(age)} ms")
    if device["health"] == "stale":
        return LEVEL_WARN, (f"stale: newest feedback {_ms(age)} ms old, {device['missed']} "
                            f"replies missed in all")
    return LEVEL_OK, "ok"


def device_status_values(name: str, device: DeviceSnapshot, *, node: str = "canplug",
                         bus_error: str | None = None) -> Status:
    """The ``DiagnosticStatus`` of device ``name`` as plain values (level,
    name ``<node>: <device>``, message, hardware id ``<type> node <id> on bus
    <bus>``, key values): what :func:`device_status` holds, with no DDS."""
    level, message = device_level(device, bus_error)
    entries: Mapping[str, Any] = device
    values: list[tuple[str, str]] = []
    for key in _KEYS:
        if key == "feedback_age_ms":
            values.append((key, _ms(device["age_s"])))
        else:
            values.append((key, _text(entries[key])))
    for key, value in entries.items():  # the device-scoped state interfaces
        if key not in _KNOWN:
            values.append((key, _text(value)))
    return (level, f"{node}: {name}", message,
            f"{device['type']} node {device['node_id']} on bus {device['bus']}", values)


def device_status(name: str, device: DeviceSnapshot, *, node: str = "canplug",
                  bus_error: str | None = None) -> DiagnosticStatus:
    """The ``DiagnosticStatus`` of device ``name``: ``<node>: <device>``,
    hardware id ``<type> node <id> on bus <bus>``."""
    from canplug.ros2.messages import DiagnosticStatus, KeyValue

    level, status_name, message, hardware_id, values = device_status_values(
        name, device, node=node, bus_error=bus_error)
    return DiagnosticStatus(level, status_name, message, hardware_id,
                            [KeyValue(k, v) for k, v in values])


def diagnostic_statuses(snapshot: SystemSnapshot, *, node: str) -> list[Status]:
    """One status per device of ``snapshot``, in its order, as plain values."""
    buses = snapshot["buses"]
    return [device_status_values(name, device, node=node,
                                 bus_error=buses[device["bus"]]["last_error"]
                                 if device["bus"] in buses else None)
            for name, device in snapshot["devices"].items()]


def diagnostics_cdr(snapshot: SystemSnapshot, *, node: str, stamp_ns: int,
                    extra: Sequence[Status] = ()) -> bytes:
    """The serialized ``DiagnosticArray`` of ``snapshot`` stamped
    ``stamp_ns`` (Unix time), its devices then ``extra``: the bytes
    :func:`diagnostic_array_cdr` gives for :func:`diagnostic_array`, with no
    DDS (a rosbag2 bag, Foxglove)."""
    sec, nanosec = (0, 0) if stamp_ns <= 0 else divmod(stamp_ns, 1_000_000_000)
    return encode_diagnostic_array(min(sec, 2**31 - 1), nanosec, "",
                                   [*diagnostic_statuses(snapshot, node=node), *extra])


def bridge_status(node: str, counters: Mapping[str, Any], held: str | None) -> DiagnosticStatus:
    """The bridge's own status: WARN while the watchdog holds the devices
    (``held`` says why), else OK; its counters as key values."""
    from canplug.ros2.messages import DiagnosticStatus, KeyValue

    if held is not None:
        level, message = LEVEL_WARN, f"commands held by the watchdog: {held}"
    elif not counters.get("command_publishers"):
        level, message = LEVEL_OK, "no command publisher"
    else:
        level, message = LEVEL_OK, "ok"
    return DiagnosticStatus(level, f"{node}: ros2 bridge", message, "canplug",
                            [KeyValue(k, _text(v)) for k, v in counters.items()])


def diagnostic_array(snapshot: SystemSnapshot, *, node: str, stamp_ns: int,
                     bridge: DiagnosticStatus | None = None) -> DiagnosticArray:
    """The whole ``DiagnosticArray`` of a snapshot, stamped ``stamp_ns``
    (Unix time): the devices in the snapshot's order, then ``bridge``."""
    from canplug.ros2.messages import DiagnosticArray, Header, time_of_ns

    buses = snapshot["buses"]
    status = [device_status(name, device, node=node,
                            bus_error=buses[device["bus"]]["last_error"] if device["bus"] in buses
                            else None)
              for name, device in snapshot["devices"].items()]
    if bridge is not None:
        status.append(bridge)
    return DiagnosticArray(Header(time_of_ns(stamp_ns), ""), status)


def diagnostic_array_cdr(array: DiagnosticArray) -> bytes:
    """``array`` serialized (:func:`~canplug.ros2.cdr.encode_diagnostic_array`:
    the bytes ``array.serialize()`` gives, at a fraction of its cost)."""
    stamp = array.header.stamp
    return encode_diagnostic_array(
        stamp.sec, stamp.nanosec, array.header.frame_id,
        [(s.level, s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
         for s in array.status])
