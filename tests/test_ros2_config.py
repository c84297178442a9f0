"""The ``ros2:`` section's model, ROS 2's naming rules, and the plan the
bridge makes of a system: no DDS needed (these run without the extra)."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from canplug import CanSystem, ConfigError, Registry, load_config_text
from canplug.ros2_spec import Ros2Config
from canplug.ros2_spec import (
    check_namespace,
    check_node_name,
    check_topic_name,
    dds_topic,
    resolve_topic,
)
from canplug.ros2.plan import build_plan
from conftest import arm_yaml

GAINS = {f"j{i}": {"kp": 20.0, "kd": 1.0} for i in range(1, 5)}


def _error(**fields: object) -> str:
    with pytest.raises(ValidationError) as info:
        Ros2Config(**fields)  # type: ignore[arg-type]
    errors = info.value.errors()
    assert len(errors) == 1, errors
    return f"{'.'.join(str(p) for p in errors[0]['loc'])}: {errors[0]['msg']}"


# ---- names ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["/robot_joint_states", "robot_joint_states", "~/commands",
                                  "a/b_c/d1", "/{node}/x", "~"])
def test_valid_topic_names(name: str) -> None:
    assert check_topic_name(name) == name


@pytest.mark.parametrize(("name", "why"), [
    ("", "it is empty"),
    ("/a b", "' '"),
    ("/a-b", "'-'"),
    ("/a/", "ends with '/'"),
    ("/a//b", "'//'"),
    ("/1abc", "starts with a digit"),
    ("/a/2b", "starts with a digit"),
    ("a~b", "'~' may only start it"),
    ("~x", "'~' must be followed by '/'"),
    ("/{robot}/x", "substitutions"),
])
def test_invalid_topic_names_say_which_rule(name: str, why: str) -> None:
    with pytest.raises(ValueError, match="expected a ROS 2 topic name") as info:
        check_topic_name(name)
    assert why in str(info.value)


def test_namespaces_are_made_absolute_and_checked() -> None:
    assert check_namespace("") == "/"
    assert check_namespace("arm") == "/arm"
    assert check_namespace("/robot1/arm") == "/robot1/arm"
    for bad, why in [("/arm/", "ends with '/'"), ("/a//b", "'//'"), ("/9arm", "digit"),
                     ("/a.b", "'.'")]:
        with pytest.raises(ValueError, match=why):
            check_namespace(bad)


def test_node_names() -> None:
    assert check_node_name("canplug_arm") == "canplug_arm"
    for bad in ["", "1node", "a/b", "a-b"]:
        with pytest.raises(ValueError, match="expected a ROS 2 node name"):
            check_node_name(bad)


def test_resolution_as_rcl_expands_names() -> None:
    assert resolve_topic("/robot_joint_states", "/arm") == "/robot_joint_states"
    assert resolve_topic("robot_joint_states", "/arm") == "/arm/robot_joint_states"
    assert resolve_topic("robot_joint_states", "/") == "/robot_joint_states"
    assert resolve_topic("~/states", "/arm", "canplug") == "/arm/canplug/states"
    assert resolve_topic("~/states", "/", "canplug") == "/canplug/states"
    assert resolve_topic("{node}/states", "/arm", "canplug") == "/arm/canplug/states"
    assert dds_topic("/arm/robot_joint_states") == "rt/arm/robot_joint_states"
    with pytest.raises(ValueError, match="fully qualified"):
        dds_topic("robot_joint_states")
    with pytest.raises(ValueError, match="at most 247"):
        resolve_topic("/" + "a" * 300)


# ---- the model -------------------------------------------------------------------------

def test_defaults_are_the_topic_based_interfaces() -> None:
    config = Ros2Config()
    assert config.joint_states_topic == "/robot_joint_states"
    assert config.joint_commands_topic == "/robot_joint_commands"
    assert config.dynamic_joint_states_topic == "/dynamic_joint_states"
    assert config.diagnostics_topic == "/diagnostics"
    assert config.domain_id is None and config.namespace == "/" and config.node_name == "canplug"
    assert config.diagnostics_hz == 1.0 and config.command_timeout_ms is None


def test_domain_id_bounds() -> None:
    assert Ros2Config(domain_id=0).domain_id == 0
    assert Ros2Config(domain_id=232).domain_id == 232
    assert "expected a ROS 2 domain id from 0 to 232 (the RTPS ports of a higher one pass " \
        "65535), found 233" in _error(domain_id=233)
    assert "from 0 to 232" in _error(domain_id=-1)
    assert _error(domain_id=True).startswith("domain_id")  # strict: true is not domain 1


def test_bad_names_are_located() -> None:
    assert _error(joint_states_topic="/a//b").startswith("joint_states_topic: Value error, "
                                                         "expected a ROS 2 topic name")
    assert _error(joint_commands_topic="/cmd/").startswith("joint_commands_topic:")
    assert _error(namespace="/arm/").startswith("namespace:")
    assert _error(node_name="9lives").startswith("node_name:")


def test_rates_gains_and_timeout() -> None:
    assert Ros2Config(dynamic_joint_states_hz=0).dynamic_joint_states_hz == 0  # off
    assert "greater than 0" in _error(diagnostics_hz=0)
    assert "at most 10000 Hz" in _error(dynamic_joint_states_hz=20_000)
    assert "at least 0.1 ms" in _error(command_timeout_ms=0.01)
    assert "finite" in _error(gains={"j1": {"kp": math.inf}})
    assert "comes from the command topic" in _error(gains={"j1": {"position": 1.0}})
    assert _error(unknown_key=1).startswith("unknown_key: Extra inputs are not permitted")


# ---- the plan over a system ---------------------------------------------------------------

@pytest.fixture
def system(registry: Registry, channel: str) -> CanSystem:
    """Four AK actuators (kp, kd among their command interfaces), not configured."""
    return CanSystem(load_config_text(arm_yaml(channel)), registry.device_types)


def test_plan_of_four_mit_joints(system: CanSystem) -> None:
    plan = build_plan(system, Ros2Config(namespace="arm", joint_states_topic="states",
                                         gains=GAINS))
    assert plan.joint_states_topic == "/arm/states"
    assert plan.joint_commands_topic == "/robot_joint_commands"
    assert [j.name for j in plan.joints] == ["j1", "j2", "j3", "j4"]
    j1 = plan.joints[0]
    assert [h.name if h is not None else None for h in j1.states] == [
        "j1/position", "j1/velocity", "j1/effort"]
    assert sorted(j1.commands) == ["effort", "position", "velocity"]
    assert j1.gains == {"kp": 20.0, "kd": 1.0}
    assert sorted(j1.gain_handles) == ["kd", "kp"]
    # idle: the AK's zero command, gains included (limp, but it answers)
    assert j1.idle == {"position": 0.0, "velocity": 0.0, "effort": 0.0, "kp": 0.0, "kd": 0.0}
    assert [(g.name, g.interfaces) for g in plan.dynamic[:2]] == [
        ("j1", ("position", "velocity", "effort")), ("m1", ("temperature", "error_code"))]
    assert sorted(plan.commanded) == ["j1", "j2", "j3", "j4"]


def test_a_joint_that_needs_gains_and_has_none(system: CanSystem) -> None:
    gains = {k: v for k, v in GAINS.items() if k != "j3"}
    with pytest.raises(ConfigError) as info:
        build_plan(system, Ros2Config(gains=gains))
    assert str(info.value) == (
        "ros2.gains.j3: joint 'j3' needs kp, kd (command interfaces a JointState cannot carry): "
        "expected ros2.gains.j3: {kp: ..., kd: ...}")
    partial = dict(GAINS, j2={"kp": 5.0})
    with pytest.raises(ConfigError, match=r"ros2.gains.j2: joint 'j2' needs kd "):
        build_plan(system, Ros2Config(gains=partial))


def test_gains_the_joint_does_not_take(system: CanSystem) -> None:
    gains = dict(GAINS, j1={"kp": 1.0, "kd": 1.0, "ki": 3.0})
    with pytest.raises(ConfigError, match=r"^ros2.gains.j1: joint 'j1' has no command interface ki"):
        build_plan(system, Ros2Config(gains=gains))


def test_gains_of_a_joint_no_device_drives(system: CanSystem) -> None:
    with pytest.raises(ConfigError, match=r"^ros2.gains.elbow: expected a joint of a device "
                                          r"\(\['j1', 'j2', 'j3', 'j4'\]\), found 'elbow'"):
        build_plan(system, Ros2Config(gains=dict(GAINS, elbow={"kp": 1.0})))


def test_a_topic_that_does_not_resolve(system: CanSystem) -> None:
    long_ns = "/" + "n" * 200
    with pytest.raises(ConfigError, match=r"^ros2.joint_states_topic: expected a topic name of at most"):
        build_plan(system, Ros2Config(namespace=long_ns, joint_states_topic="x" * 60, gains=GAINS))


def test_without_the_extra_one_line_names_it() -> None:
    """No cyclonedds: the model still works; the bridge says how to install it."""
    import subprocess
    import sys

    script = ("import sys; sys.modules['cyclonedds'] = None\n"
              "import canplug.ros2 as ros2\n"
              "ros2.Ros2Config(domain_id=3)\n"
              "try:\n    ros2.Ros2Bridge\nexcept ros2.Ros2Error as exc:\n    print(exc)\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ('ROS 2 needs Cyclone DDS, which is not installed: pip install '
                                     '"canplug[ros2]" (from a checkout: pip install ".[ros2]")')


def test_a_process_per_bus_is_a_node_of_its_own(system: CanSystem) -> None:
    """``--bus NAME``: the node is canplug_NAME (the name made a node name)
    unless node_name is set; a private topic is then each process's own."""
    config = Ros2Config(joint_states_topic="~/robot_joint_states", gains=GAINS)
    front = config.for_bus("front")
    assert front.node_name == "canplug_front" and front.gains == config.gains
    assert build_plan(system, front).joint_states_topic == "/canplug_front/robot_joint_states"
    assert build_plan(system, front).joint_commands_topic == "/robot_joint_commands"
    assert config.for_bus("can-1.left").node_name == "canplug_can_1_left"
    named = Ros2Config(node_name="legs", gains=GAINS)
    assert named.for_bus("front") is named


def test_gains_of_another_buses_joints(system: CanSystem) -> None:
    """With --bus, the section's gains of the other buses' joints are theirs."""
    config = Ros2Config(gains={**GAINS, "rear_knee": {"kp": 1.0, "kd": 0.1}})
    with pytest.raises(ConfigError, match=r"^ros2.gains.rear_knee: expected a joint of a device"):
        build_plan(system, config)
    plan = build_plan(system, config, other_joints=["rear_knee", "rear_hip"])
    assert plan.other_joints == frozenset({"rear_knee", "rear_hip"})
    assert sorted(plan.commanded) == ["j1", "j2", "j3", "j4"]
