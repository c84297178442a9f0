"""The ``ros2:`` section of a configuration, as a pydantic model.

Plain data, validated field by field, with no DDS import: ``canplug check``
checks the section without opening DDS. What needs the devices (a joint in
``gains`` that no device drives, a joint whose gains are missing) is checked
by :func:`canplug.ros2.plan.build_plan` against a built system.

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
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from canplug.ros2.names import check_namespace, check_node_name, check_topic_name

__all__ = ["MAX_DOMAIN_ID", "CARRIED", "Ros2Config"]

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

    domain_id: int | None = Field(default=None, ge=0, le=MAX_DOMAIN_ID, strict=True)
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
                    raise ValueError(
                        f"joint {joint!r}: {interface!r} comes from the command topic; gains hold "
                        f"the command interfaces a JointState cannot carry (kp, kd, ...)")
                if not math.isfinite(gain) or abs(gain) > _MAX_GAIN:
                    raise ValueError(f"joint {joint!r}: expected a finite {interface} of at most "
                                     f"{_num(_MAX_GAIN)} in magnitude, found {gain!r}")
        return value
