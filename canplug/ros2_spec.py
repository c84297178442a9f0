"""The ``ros2:`` section of a configuration and ROS 2's naming rules: plain
data and pure functions, with no DDS (a layer of the ground, so that
:class:`~canplug.config_model.SystemSpec` holds the section and ``canplug
check`` checks it with no DDS installed; :mod:`canplug.ros2` builds on it).

The section, as a pydantic model validated field by field. What needs the
devices (a joint in ``gains`` that no device drives, a joint whose gains are
missing) is checked by :func:`canplug.ros2.plan.build_plan` against a built
system.

Example::

    ros2:
      domain_id: 7                      # else ROS_DOMAIN_ID, else 0
      namespace: /arm                   # the node is /arm/canplug
      joint_states_topic: /robot_joint_states
      joint_commands_topic: /robot_joint_commands
      dynamic_joint_states_hz: 50
      diagnostics_hz: 1
      command_timeout_ms: 100           # for controllers that stream
      gains:
        j1: {kp: 20, kd: 1}

ROS 2 names: validation as rcl and rmw validate them, and resolution to
the fully qualified name and to the DDS topic name.

The rules (rcl's ``rcl_validate_topic_name``, rmw's
``rmw_validate_full_topic_name``, ``rmw_validate_namespace`` and
``rmw_validate_node_name``):

- a topic name holds letters, digits, ``_`` and ``/``, may start with ``~``
  (the node's private namespace, then followed by ``/``) and may hold the
  substitutions ``{node}``, ``{ns}`` and ``{namespace}``; it is not empty,
  does not end with ``/``, has no ``//``, and no token (between slashes)
  starts with a digit;
- a namespace is absolute (a relative one is made so, as rclcpp does), holds
  letters, digits, ``_`` and ``/``, no ``//``, no trailing ``/`` unless it is
  ``/``, and no token starts with a digit;
- a node name holds letters, digits and ``_`` and does not start with a digit.

A fully qualified topic ``/a/b`` is the DDS topic ``rt/a/b``
(``ros_discovery_info`` is the one DDS topic ROS 2 uses without the prefix).
"""

from __future__ import annotations

import math
import re
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from canplug.device_type_spec import LocatedValueError

__all__ = ["MAX_DOMAIN_ID", "CARRIED", "Ros2Config", "MAX_TOPIC_LENGTH", "MAX_NAMESPACE_LENGTH",
           "MAX_NODE_NAME_LENGTH", "check_topic_name", "check_namespace", "check_node_name",
           "resolve_topic", "dds_topic"]


# ---- ROS 2 names -----------------------------------------------------------

MAX_TOPIC_LENGTH = 247
"""Longest fully qualified topic name (rmw's ``RMW_TOPIC_MAX_NAME_LENGTH``:
255 less room for the DDS prefix)."""
MAX_NAMESPACE_LENGTH = MAX_TOPIC_LENGTH - 2
"""Longest namespace (rmw's ``RMW_NAMESPACE_MAX_LENGTH``)."""
MAX_NODE_NAME_LENGTH = 255
"""Longest node name (rmw's ``RMW_NODE_NAME_MAX_NAME_LENGTH``)."""

_TOPIC_CHARS = re.compile(r"^[A-Za-z0-9_/~{}]*$")
_PATH_CHARS = re.compile(r"^[A-Za-z0-9_/]*$")
_NODE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SUBSTITUTIONS = ("{node}", "{ns}", "{namespace}")


def _tokens_problem(path: str) -> str | None:
    """What is wrong with the slash-separated tokens of ``path``, if anything."""
    if "//" in path:
        return "has '//' (an empty token)"
    for token in path.strip("/").split("/"):
        if token and token[0].isdigit():
            return f"has token {token!r}, which starts with a digit"
    return None


def check_topic_name(name: str) -> str:
    """``name`` if it is a valid ROS 2 topic name (absolute, relative or
    private), else :class:`ValueError` saying which rule it breaks."""
    where = f"expected a ROS 2 topic name, found {name!r}"
    if not name:
        raise ValueError(f"{where}: it is empty")
    if not _TOPIC_CHARS.match(name):
        bad = sorted({c for c in name if not _TOPIC_CHARS.match(c)})
        raise ValueError(f"{where}: it has {''.join(bad)!r} (letters, digits, '_' and '/' only)")
    if "~" in name[1:]:
        raise ValueError(f"{where}: '~' may only start it")
    if name.startswith("~") and len(name) > 1 and name[1] != "/":
        raise ValueError(f"{where}: '~' must be followed by '/'")
    stripped = name
    for substitution in _SUBSTITUTIONS:
        stripped = stripped.replace(substitution, "x")
    if "{" in stripped or "}" in stripped:
        raise ValueError(f"{where}: the substitutions are {', '.join(_SUBSTITUTIONS)}")
    if name.endswith("/"):
        raise ValueError(f"{where}: it ends with '/'")
    problem = _tokens_problem(stripped.lstrip("~"))
    if problem is not None:
        raise ValueError(f"{where}: it {problem}")
    return name


def check_namespace(namespace: str) -> str:
    """``namespace`` made absolute (``robot1`` -> ``/robot1``, ``""`` -> ``/``)
    if it is a valid ROS 2 namespace, else :class:`ValueError`."""
    absolute = namespace if namespace.startswith("/") else "/" + namespace
    where = f"expected a ROS 2 namespace, found {namespace!r}"
    if not _PATH_CHARS.match(absolute):
        bad = sorted({c for c in absolute if not _PATH_CHARS.match(c)})
        raise ValueError(f"{where}: it has {''.join(bad)!r} (letters, digits, '_' and '/' only)")
    if absolute != "/" and absolute.endswith("/"):
        raise ValueError(f"{where}: it ends with '/'")
    problem = _tokens_problem(absolute)
    if problem is not None:
        raise ValueError(f"{where}: it {problem}")
    if len(absolute) > MAX_NAMESPACE_LENGTH:
        raise ValueError(f"{where}: it is {len(absolute)} characters long, the most is "
                         f"{MAX_NAMESPACE_LENGTH}")
    return absolute


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS 2 node name, else :class:`ValueError`."""
    if not _NODE.match(name):
        raise ValueError(f"expected a ROS 2 node name (letters, digits and '_', not starting "
                         f"with a digit), found {name!r}")
    if len(name) > MAX_NODE_NAME_LENGTH:
        raise ValueError(f"expected a ROS 2 node name of at most {MAX_NODE_NAME_LENGTH} "
                         f"characters, found one of {len(name)}")
    return name


def resolve_topic(name: str, namespace: str = "/", node: str = "canplug") -> str:
    """The fully qualified name of topic ``name`` for node ``node`` in
    ``namespace``, as rcl expands it: ``/x`` stays, ``x`` is
    ``<namespace>/x``, ``~/x`` is ``<namespace>/<node>/x``; substitutions
    replaced. :class:`ValueError` if the result is not a valid name."""
    check_topic_name(name)
    namespace = check_namespace(namespace)
    check_node_name(node)
    base = "" if namespace == "/" else namespace
    expanded = (name.replace("{node}", node).replace("{namespace}", namespace)
                .replace("{ns}", namespace))
    if expanded.startswith("~"):
        expanded = f"{base}/{node}{expanded[1:]}"
    elif not expanded.startswith("/"):
        expanded = f"{base}/{expanded}"
    expanded = expanded.replace("//", "/")  # a substituted "/" namespace
    if len(expanded) > MAX_TOPIC_LENGTH:
        raise ValueError(f"expected a topic name of at most {MAX_TOPIC_LENGTH} characters, "
                         f"found {expanded!r} ({len(expanded)})")
    problem = _tokens_problem(expanded)
    if problem is not None:
        raise ValueError(f"expected a ROS 2 topic name, found {expanded!r}: it {problem}")
    return expanded


def dds_topic(fully_qualified: str) -> str:
    """The DDS topic of a fully qualified ROS 2 topic: ``/a/b`` -> ``rt/a/b``."""
    if not fully_qualified.startswith("/"):
        raise ValueError(f"expected a fully qualified topic name (starting with '/'), found "
                         f"{fully_qualified!r}")
    return "rt" + fully_qualified


# ---- the ros2: section -----------------------------------------------------

MAX_DOMAIN_ID = 232
"""The highest ROS 2 domain id: the RTPS port of a higher one passes 65535
(port 7400 + 250 x domain + ...)."""
CARRIED = ("position", "velocity", "effort")
"""The command interfaces a ``sensor_msgs/JointState`` carries; every other
one comes from ``gains``."""
_MAX_RATE_HZ = 10_000.0
_MAX_TIMEOUT_MS = 3_600_000.0
_MIN_TIMEOUT_MS = 0.1
_MAX_GAIN = 1e9


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() and abs(value) < 1e15 else repr(value)


def _at_most(high: float, unit: str) -> AfterValidator:
    def check(value: float) -> float:
        if value > high:
            raise ValueError(f"expected at most {_num(high)} {unit}, found {_num(value)}")
        return value
    return AfterValidator(check)


def _topic(value: str) -> str:
    return check_topic_name(value)


_Topic = Annotated[str, AfterValidator(_topic)]
_Rate = Annotated[float, Field(ge=0), _at_most(_MAX_RATE_HZ, "Hz")]


class Ros2Config(BaseModel):
    """The ``ros2:`` section: where canplug plays the robot side of
    ros2_control's topic-based hardware interface
    (``joint_state_topic_hardware_interface/JointStateTopicSystem``).

    Topic names follow ROS 2's naming rules; a relative one is resolved in
    ``namespace``. The defaults are the topic-based interface's own.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    domain_id: int | None = Field(default=None, strict=True)
    """The DDS domain; ``None``: ``ROS_DOMAIN_ID``, else 0."""
    namespace: str = "/"
    """The node's namespace (absolute; ``arm`` is taken as ``/arm``)."""
    node_name: str = "canplug"
    """The node ``ros2 node list`` shows."""
    joint_states_topic: _Topic = "/robot_joint_states"
    """Published every control cycle: ``sensor_msgs/JointState``."""
    joint_commands_topic: _Topic = "/robot_joint_commands"
    """Subscribed: ``sensor_msgs/JointState`` commands."""
    dynamic_joint_states_topic: _Topic = "/dynamic_joint_states"
    """Published at ``dynamic_joint_states_hz``: ``control_msgs/DynamicJointState``."""
    diagnostics_topic: _Topic = "/diagnostics"
    """Published at ``diagnostics_hz`` and on every health change:
    ``diagnostic_msgs/DiagnosticArray``."""
    dynamic_joint_states_hz: _Rate = 50.0
    """Rate of ``/dynamic_joint_states`` (0: not published)."""
    diagnostics_hz: Annotated[float, Field(gt=0), _at_most(_MAX_RATE_HZ, "Hz")] = 1.0
    """Rate of ``/diagnostics`` besides the health changes."""
    gains: dict[str, dict[str, float]] = Field(default_factory=dict)
    """Per joint, the command interfaces a JointState cannot carry (``kp``,
    ``kd``, ...): ``{j1: {kp: 20, kd: 1}}``."""
    command_timeout_ms: Annotated[float, Field(gt=0), _at_most(_MAX_TIMEOUT_MS, "ms")] | None = None
    """For a controller that streams: no command message for this long while
    a command publisher is matched applies the command watchdog. Leave unset
    for the topic-based interface, which publishes only when a command
    differs from the state (a robot at rest gets no messages)."""

    def for_bus(self, bus: str) -> Ros2Config:
        """The section for a process that runs only bus ``bus`` of the
        configuration (``--bus``): its node is ``canplug_<bus>`` (letters,
        digits and ``_`` of the bus's name), unless ``node_name`` is set, so
        that the processes of one robot are distinct nodes of the graph (a
        private topic, ``~/...``, is then each process's own)."""
        if "node_name" in self.model_fields_set:
            return self
        suffix = re.sub(r"[^A-Za-z0-9_]", "_", bus)
        return self.model_copy(update={"node_name": check_node_name(f"{self.node_name}_{suffix}")})

    @field_validator("domain_id")
    @classmethod
    def _domain(cls, value: int | None) -> int | None:
        if value is not None and not 0 <= value <= MAX_DOMAIN_ID:
            raise ValueError(f"expected a ROS 2 domain id from 0 to {MAX_DOMAIN_ID} (the RTPS "
                             f"ports of a higher one pass 65535), found {value}")
        return value

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        return check_namespace(value)

    @field_validator("node_name")
    @classmethod
    def _node_name(cls, value: str) -> str:
        return check_node_name(value)

    @field_validator("command_timeout_ms")
    @classmethod
    def _timeout(cls, value: float | None) -> float | None:
        if value is not None and value < _MIN_TIMEOUT_MS:
            raise ValueError(f"expected at least {_num(_MIN_TIMEOUT_MS)} ms, found {_num(value)}")
        return value

    @field_validator("gains")
    @classmethod
    def _gains(cls, value: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
        for joint, gains in value.items():
            if not joint:
                raise ValueError("expected a joint name, found ''")
            for interface, gain in gains.items():
                if interface in CARRIED:
                    raise LocatedValueError(
                        f"joint {joint!r}: {interface!r} comes from the command topic; gains hold "
                        f"the command interfaces a JointState cannot carry (kp, kd, ...)",
                        (joint, interface))
                if not math.isfinite(gain) or abs(gain) > _MAX_GAIN:
                    raise LocatedValueError(
                        f"joint {joint!r}: expected a finite {interface} of at most "
                        f"{_num(_MAX_GAIN)} in magnitude, found {gain!r}", (joint, interface))
        return value
