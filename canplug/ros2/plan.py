"""What the ROS 2 bridge publishes and takes, worked out once from a
system and its ``ros2:`` section, with no DDS: the joints and their
interface handles, the gains, the layout of ``/dynamic_joint_states``, the
fully qualified topic names. :func:`build_plan` is also the check behind
``canplug check`` (one located :class:`~canplug.ConfigError` per problem).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from canplug import CanSystem, CommandHandle, ConfigError, Device, StateHandle
from canplug.ros2_spec import CARRIED, Ros2Config
from canplug.ros2_spec import resolve_topic

__all__ = ["JointPlan", "DynamicGroup", "BridgePlan", "build_plan", "idle_values",
           "resolve_topics", "state_joints", "dynamic_groups"]


@dataclass(eq=False)
class JointPlan:
    """One joint: its device, the handles of its position, velocity and
    effort state interfaces (``None`` for one it lacks, published as NaN),
    the handles of the command interfaces a JointState carries
    (``commands``) and of those it cannot (``gain_handles``, set from
    ``gains``), and ``idle``: what the joint is given before its first ROS
    command and after the watchdog applied (see :func:`idle_values`)."""

    name: str
    device: Device
    states: tuple[StateHandle | None, StateHandle | None, StateHandle | None]
    commands: dict[str, CommandHandle] = field(default_factory=dict)
    gain_handles: dict[str, CommandHandle] = field(default_factory=dict)
    gains: dict[str, float] = field(default_factory=dict)
    idle: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class DynamicGroup:
    """One entry of ``/dynamic_joint_states``: a joint or a device, its
    state interfaces' local names and their handles."""

    name: str
    interfaces: tuple[str, ...]
    handles: tuple[StateHandle, ...]


@dataclass(eq=False)
class BridgePlan:
    """Everything the bridge needs from the system, looked up once."""

    config: Ros2Config
    namespace: str
    node: str
    joint_states_topic: str
    joint_commands_topic: str
    dynamic_joint_states_topic: str
    diagnostics_topic: str
    joints: list[JointPlan]
    """Every joint with a joint-scoped state or command interface, in device order."""
    devices: list[Device]
    dynamic: list[DynamicGroup]
    other_joints: frozenset[str] = frozenset()
    """Joints of the configuration's other buses (``--bus``): another
    process drives them; a command naming them is theirs, not unknown."""

    @property
    def commanded(self) -> dict[str, JointPlan]:
        """The joints a command message can move, by name."""
        return {j.name: j for j in self.joints if j.commands}


_TOPICS = ("joint_states_topic", "joint_commands_topic", "dynamic_joint_states_topic",
           "diagnostics_topic")


def build_plan(system: CanSystem, config: Ros2Config, *,
               other_joints: Iterable[str] = ()) -> BridgePlan:
    """The plan of ``config`` over ``system`` (built, not necessarily
    configured). :class:`~canplug.ConfigError` (key path ``ros2...``) for a
    topic that does not resolve, a joint whose command interfaces a
    JointState cannot carry have no gains, a gain for an interface the joint
    lacks, or gains for a joint no device drives. ``other_joints``: the
    joints of the configuration's other buses, run by other processes
    (``--bus``): their gains are theirs."""
    others = frozenset(other_joints)
    topics = resolve_topics(config)
    states = set(system.state_interface_names)
    commands = set(system.command_interface_names)
    joints: list[JointPlan] = []
    for device in system.devices:
        if not device.has_joint:
            continue
        joint = device.joint
        handles = tuple(system.state_handle(f"{joint}/{local}") if f"{joint}/{local}" in states
                        else None for local in CARRIED)
        plan = JointPlan(joint, device, (handles[0], handles[1], handles[2]))
        own = [local for local, spec in device.command_specs.items()
               if spec.scope == "joint" and f"{joint}/{local}" in commands]
        for local in own:
            handle = system.command_handle(f"{joint}/{local}")
            (plan.commands if local in CARRIED else plan.gain_handles)[local] = handle
        configured = config.gains.get(joint, {})
        needed = [local for local in own if local not in CARRIED]
        unknown = sorted(set(configured) - set(needed))
        if unknown:
            raise ConfigError(f"joint {joint!r} has no command interface {', '.join(unknown)}; "
                              f"expected gains among {needed or 'none (it takes none)'}",
                              key_path=f"ros2.gains.{joint}")
        missing = [local for local in needed if local not in configured]
        if plan.commands and missing:
            example = ", ".join(f"{local}: ..." for local in missing)
            raise ConfigError(f"joint {joint!r} needs {', '.join(missing)} (command interfaces a "
                              f"JointState cannot carry): expected ros2.gains.{joint}: {{{example}}}",
                              key_path=f"ros2.gains.{joint}")
        plan.gains = {local: float(configured[local]) for local in needed if local in configured}
        plan.idle = idle_values(device, {**plan.commands, **plan.gain_handles}, plan.gains)
        joints.append(plan)
    known = {j.name for j in joints}
    for joint in config.gains:
        if joint not in known and joint not in others:
            raise ConfigError(f"expected a joint of a device ({sorted(known)}), found {joint!r}",
                              key_path=f"ros2.gains.{joint}")
    return BridgePlan(config, config.namespace, config.node_name, topics["joint_states_topic"],
                      topics["joint_commands_topic"], topics["dynamic_joint_states_topic"],
                      topics["diagnostics_topic"], joints, list(system.devices),
                      dynamic_groups(system), others - known)


def resolve_topics(config: Ros2Config) -> dict[str, str]:
    """The fully qualified name of each of the bridge's topics
    (``joint_states_topic``, ``joint_commands_topic``,
    ``dynamic_joint_states_topic``, ``diagnostics_topic``): the names a ROS
    tool sees, for the bridge, a rosbag2 bag and Foxglove alike.
    :class:`~canplug.ConfigError` (key path ``ros2.<key>``) for one that does
    not resolve."""
    topics: dict[str, str] = {}
    for key in _TOPICS:
        try:
            topics[key] = resolve_topic(getattr(config, key), config.namespace, config.node_name)
        except ValueError as exc:
            raise ConfigError(str(exc), key_path=f"ros2.{key}") from None
    return topics


def state_joints(system: CanSystem) -> list[tuple[str, Device, tuple[StateHandle | None, ...]]]:
    """The joints ``/robot_joint_states`` carries, in device order: each
    joint with a position, velocity or effort state interface, its device
    and those three handles (``None`` for one it lacks: published as NaN)."""
    states = set(system.state_interface_names)
    out: list[tuple[str, Device, tuple[StateHandle | None, ...]]] = []
    for device in system.devices:
        if not device.has_joint:
            continue
        handles = tuple(system.state_handle(f"{device.joint}/{local}")
                        if f"{device.joint}/{local}" in states else None for local in CARRIED)
        if any(h is not None for h in handles):
            out.append((device.joint, device, handles))
    return out


def idle_values(device: Device, handles: dict[str, CommandHandle],
                gains: dict[str, float]) -> dict[str, float]:
    """What a joint is given while no ROS command drives it (before the
    first, and after the watchdog applied): its device type's zero command
    where it has one (an AK actuator: every interface 0, gains included, so
    it is limp and answers; an ODrive in velocity mode: velocity 0), else the
    configured gain, else the interface's value before any command (a
    position without a default is unset, and its command is then not sent:
    the device does what it does by itself, an ODrive keeps broadcasting)."""
    zero = device.zero_command
    return {local: zero[local] if local in zero else gains.get(local, handle.value)
            for local, handle in handles.items()}


def dynamic_groups(system: CanSystem) -> list[DynamicGroup]:
    """``/dynamic_joint_states``' layout: each state interface under its
    prefix (the joint, or the device for a device-scoped one), in the
    system's order, as joint_state_broadcaster groups them."""
    grouped: dict[str, list[str]] = {}
    for name in system.state_interface_names:
        prefix, _, local = name.rpartition("/")
        grouped.setdefault(prefix, []).append(local)
    return [DynamicGroup(prefix, tuple(locals_),
                         tuple(system.state_handle(f"{prefix}/{local}") for local in locals_))
            for prefix, locals_ in grouped.items()]
