"""ROS 2 names: validation as rcl and rmw validate them, and resolution to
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

import re

__all__ = ["MAX_TOPIC_LENGTH", "MAX_NAMESPACE_LENGTH", "MAX_NODE_NAME_LENGTH", "check_topic_name",
           "check_namespace", "check_node_name", "resolve_topic", "dds_topic"]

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
