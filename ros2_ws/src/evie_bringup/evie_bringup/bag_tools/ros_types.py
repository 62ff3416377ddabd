"""ROS glue shared by record and replay: message classes by name and QoS to and from evie_bag."""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from evie_bag import QosProfile as BagQos
from evie_bag import UnknownMessageTypeError
from evie_bag.qos import DURATION_INFINITE_NS
from evie_bag.schema import split_type_name

__all__ = [
    "RECORD_DEPTH",
    "REPLAY_DEPTH",
    "bag_qos",
    "message_class",
    "publisher_qos",
    "subscription_qos",
]

#: Subscription queue of the recorder. At 1 kHz this is one second of slack for a busy
#: executor; a smaller keep-last queue silently overwrites messages (publish never blocks).
RECORD_DEPTH = 1000

#: Publisher queue of replay; with --rate 0 a burst must not overwrite unsent messages.
REPLAY_DEPTH = 1000


def message_class(type_name: str) -> type:
    """The generated Python class of ``pkg/msg/Type`` (needed to create a publisher).

    Raises
    ------
    UnknownMessageTypeError
        If the package or the type is not installed for Python here.
    """
    package, namespace, name = split_type_name(type_name)
    try:
        module = importlib.import_module(f"{package}.{namespace}")
    except ImportError:
        raise UnknownMessageTypeError(
            type_name, f"package '{package}' is not installed here (no Python module "
            f"{package}.{namespace})"
        ) from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise UnknownMessageTypeError(type_name, f"{package}.{namespace} has no type {name}")
    return cls


def _ns(duration: Duration) -> int:
    return min(int(duration.nanoseconds), DURATION_INFINITE_NS)


def bag_qos(profile: QoSProfile) -> BagQos:
    """An offered profile from the graph (``get_publishers_info_by_topic``) as evie_bag data."""
    return BagQos(
        history=HistoryPolicy(profile.history).short_key,
        depth=int(profile.depth),
        reliability=ReliabilityPolicy(profile.reliability).short_key,
        durability=DurabilityPolicy(profile.durability).short_key,
        deadline_ns=_ns(profile.deadline),
        lifespan_ns=_ns(profile.lifespan),
        liveliness=LivelinessPolicy(profile.liveliness).short_key,
        liveliness_lease_duration_ns=_ns(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def subscription_qos(offered: Sequence[BagQos]) -> QoSProfile:
    """What the recorder requests, adapted to the offers as rosbag2 does.

    Reliable only if every publisher offers reliable, transient-local only if every one
    does (so that every publisher matches); keep-last ``RECORD_DEPTH``.
    """
    reliable = bool(offered) and all(p.reliability == "reliable" for p in offered)
    latched = bool(offered) and all(p.durability == "transient_local" for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=RECORD_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def publisher_qos(recorded: Sequence[BagQos]) -> QoSProfile:
    """What replay offers: the recorded publishers' reliability and durability when they agree.

    With no or disagreeing recorded profiles: reliable, volatile (rosbag2 falls back to its
    default too). History is keep-last ``REPLAY_DEPTH``; deadline and liveliness are left
    unset, as rosbag2's player does, so that every subscriber matches.
    """
    reliability = ReliabilityPolicy.RELIABLE
    durability = DurabilityPolicy.VOLATILE
    if recorded and len({(p.reliability, p.durability) for p in recorded}) == 1:
        if recorded[0].reliability == "best_effort":
            reliability = ReliabilityPolicy.BEST_EFFORT
        if recorded[0].durability == "transient_local":
            durability = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=REPLAY_DEPTH,
        reliability=reliability,
        durability=durability,
    )


def recorded_loop_qos() -> list[BagQos]:
    """What ``record`` writes for a publisher of the loop QoS (evie_ros_common.node.LOOP_QOS),
    for tools that write bags without a graph (``import``, ``simulate``).

    The graph reports a publisher's reliability, durability and liveliness, and history
    "unknown" with depth 0 and unset durations as infinite (DDS advertises neither history
    nor depth): for the loop QoS that is evie_bag's default profile with its reliability.
    """
    from evie_ros_common.node import LOOP_QOS

    return [BagQos(reliability=bag_qos(LOOP_QOS).reliability)]
