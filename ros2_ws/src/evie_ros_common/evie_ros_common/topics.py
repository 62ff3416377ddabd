"""The loop's topic and service names, relative to a robot's namespace (ROS-free).

The nodes use the relative names below, so ROS resolves them under the node's namespace:
with none they are exactly the interface's ``/evie/state``, ``/evie/truth``, ...; a node
started under ``/NS`` (``--ros-args -r __ns:=/NS``, ``stack --namespace NS``) uses
``/NS/evie/state``, ... and serves ``/NS/evie_sim/start``. ``/clock`` and ``/diagnostics``
are absolute: they stay global, as in ROS 2 practice. Tools without a node (bags, simulate)
resolve a name with :func:`resolve`, and find the robot a bag holds with :func:`bag_namespace`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TypeVar

from evie_ros_common.errors import RosCommonError
from evie_ros_common.param_table import quote

__all__ = ["APPLY_FORCE", "CLOCK", "DIAGNOSTICS", "ESTIMATE", "LOOP_TOPICS", "NamespaceError",
           "PUMP_CMD", "ROBOT_CLOCK", "ROBOT_PREFIX", "START", "STATE", "TRUTH", "bag_namespace",
           "check_namespace", "clock_remap", "namespace_of", "resolve", "robot_namespaces",
           "robot_view", "under"]

T = TypeVar("T")

#: The robot's topics (relative: resolved under the node's namespace).
STATE, TRUTH, ESTIMATE, PUMP_CMD = "evie/state", "evie/truth", "evie/estimate", "evie/pump_cmd"
LOOP_TOPICS = (STATE, TRUTH, ESTIMATE, PUMP_CMD)
#: Every robot topic starts with this, under its namespace.
ROBOT_PREFIX = "evie/"
#: The simulator's services (relative, like the topics).
APPLY_FORCE, START = "evie_sim/apply_force", "evie_sim/start"
#: Global topics (absolute: never under a robot's namespace).
CLOCK, DIAGNOSTICS = "/clock", "/diagnostics"
#: The robot's own sim time (relative): ``/clock`` itself under no namespace. Under one, the
#: simulator publishes its time on both, and the stack's nodes follow ``/NS/clock``
#: (:func:`clock_remap`): two simulators on one global /clock would each drive both
#: robots' time.
ROBOT_CLOCK = "clock"
#: rmw's limit on a namespace (RMW_NAMESPACE_MAX_LENGTH in rmw/validate_namespace.h).
MAX_NAMESPACE = 255


class NamespaceError(RosCommonError):
    """A namespace that ROS would refuse; the message is one line and quotes it."""


def check_namespace(value: str) -> str:
    """``value`` as an absolute namespace: ``"evie2"`` and ``"/evie2"`` give ``"/evie2"``,
    ``""`` and ``"/"`` give ``""`` (the root: today's names).

    Raises
    ------
    NamespaceError
        Not a ROS namespace: tokens of letters, digits and underscores, none starting with a
        digit, separated by single ``/`` (ROS's own rule), at most 255 characters.
    """
    if not isinstance(value, str):
        raise NamespaceError(f"namespace must be a string, got {quote(value)}")
    body = value[1:] if value.startswith("/") else value
    if not body:
        return ""
    tokens = body.split("/")
    if len(value) > MAX_NAMESPACE or not all(_token(t) for t in tokens):
        raise NamespaceError("namespace must be /name or /name/name (letters, digits and "
                             "underscores, no token starting with a digit, no '~' or '{}'), "
                             f"got {quote(value)}")
    return "/" + body


def _token(text: str) -> bool:
    return bool(text) and not text[0].isdigit() and all(
        c.isascii() and (c.isalnum() or c == "_") for c in text)


def resolve(name: str, namespace: str = "") -> str:
    """The absolute name of ``name`` under ``namespace`` (as ROS resolves it for a node
    there): an absolute name is unchanged, ``resolve("evie/state", "evie2")`` is
    ``"/evie2/evie/state"``.

    Raises
    ------
    NamespaceError
        ``namespace`` is not a namespace (:func:`check_namespace`).
    """
    if name.startswith("/"):
        return name
    return f"{check_namespace(namespace)}/{name}"


def under(topic: str, namespace: str) -> str:
    """A root robot topic moved under ``namespace`` (``under("/evie/state", "/evie2")`` is
    ``"/evie2/evie/state"``); any other topic (``/clock``) unchanged.

    Raises
    ------
    NamespaceError
        ``namespace`` is not a namespace (:func:`check_namespace`).
    """
    return resolve(topic[1:], namespace) if namespace_of(topic) == "" else topic


def clock_remap(namespace: str) -> list[str]:
    """The ``--ros-args`` remap that makes a node under ``namespace`` follow its robot's
    clock (``-r /clock:=/NS/clock``); none under no namespace."""
    robot = resolve(ROBOT_CLOCK, namespace)
    return [] if robot == CLOCK else ["-r", f"{CLOCK}:={robot}"]


def namespace_of(topic: str) -> str | None:
    """The robot namespace of a robot topic (``"/evie2/evie/state"`` -> ``"/evie2"``,
    ``"/evie/state"`` -> ``""``); None for any other topic (``/clock``)."""
    head, sep, _ = topic.rpartition("/" + ROBOT_PREFIX)
    if not sep or not topic.startswith("/"):
        return None
    return head


def robot_namespaces(topics: Iterable[str]) -> list[str]:
    """The namespaces of the robots whose topics are in ``topics``, sorted (``""``: the
    root)."""
    return sorted({ns for ns in map(namespace_of, topics) if ns is not None})


def bag_namespace(topics: Iterable[str], namespace: str | None = None,
                  where: str = "the bag") -> str:
    """The namespace of the robot to read from a bag whose topics are ``topics``.

    Parameters
    ----------
    topics : iterable of str
        The bag's topics.
    namespace : str, optional
        The robot asked for (``--namespace``); None: the bag's only robot.
    where : str
        The bag, as messages name it.

    Raises
    ------
    NamespaceError
        The namespace asked for is not one or has no topic in the bag, or none was asked
        for and the bag holds several robots (the message lists them).
    """
    found = robot_namespaces(topics)
    shown = ", ".join(ns or "/" for ns in found) or "none"
    if namespace is not None:
        ns = check_namespace(namespace)
        if ns not in found:
            raise NamespaceError(f"{where} has no robot under namespace {ns or '/'}; "
                                 f"robots: {shown}")
        return ns
    if len(found) > 1:
        raise NamespaceError(f"{where} holds several robots ({shown}); name one with "
                             f"--namespace")
    return found[0] if found else ""


def robot_view(by_topic: Mapping[str, T], namespace: str) -> dict[str, T]:
    """``by_topic`` (topic -> anything) as the robot under ``namespace`` sees it, keyed by
    today's names: ``/NS/evie/state`` becomes ``/evie/state``; the global topics stay, the
    other robots' topics are left out."""
    ns = check_namespace(namespace)
    out = {}
    for topic, value in by_topic.items():
        owner = namespace_of(topic)
        if owner is None:
            out[topic] = value
        elif owner == ns:
            out[topic[len(ns):]] = value
    return out
