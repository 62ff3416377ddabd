"""One robot's topics read from a bag that may hold it under a namespace (or several robots).

A bag of ``stack --namespace NS`` holds ``/NS/evie/state``, ...; the readers (identify,
report, export, replay) name topics as under no namespace (``/evie/state``) and read them
through :func:`read_robot_arrays`, which finds the robot (``--namespace``, or the bag's only
one) and hands the arrays back keyed by those names.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from evie_bag import BagArrays, BagReader, bag_topics, reader_arrays
from evie_ros_common.topics import bag_namespace, robot_view, under

__all__ = ["bag_robot", "read_robot_arrays"]


def bag_robot(path: str | os.PathLike[str], namespace: str | None = None) -> str:
    """The namespace of the robot to read from the bag ``path`` (``""``: the root).

    Raises
    ------
    evie_ros_common.topics.NamespaceError
        ``namespace`` is not in the bag, or none was given and the bag holds several robots.
    evie_bag.BagError
        Missing or unreadable bag.
    """
    return bag_namespace(bag_topics(path), namespace, os.fspath(path))


def read_robot_arrays(path: str | os.PathLike[str], topics: Sequence[str],
                      namespace: str | None = None, *, missing_ok: bool = False,
                      **kwargs: Any) -> BagArrays:
    """:func:`evie_bag.read_arrays` of ``topics`` (named as under no namespace) for the robot
    :func:`bag_robot` finds, keyed by those names (the arrays' ``topic`` is the bag's);
    with ``missing_ok`` the topics the bag has not are left out.

    Raises
    ------
    evie_bag.TopicNotFoundError
        A topic is not in the bag for that robot (the message names the bag's topics).
    evie_ros_common.topics.NamespaceError
        As :func:`bag_robot`.
    """
    strict = kwargs.pop("strict", False)
    with BagReader(path, strict=strict) as reader:  # one scan finds the robot and reads it
        reader.ensure_scanned()
        in_bag = list(reader.channels)
        ns = bag_namespace(in_bag, namespace, os.fspath(path))
        wanted = [under(t, ns) for t in topics]
        if missing_ok:
            wanted = [t for t in wanted if t in in_bag]
        if kwargs.get("fields") is not None:
            kwargs["fields"] = {under(t, ns): f for t, f in kwargs["fields"].items()}
        arrays = reader_arrays(reader, wanted, **kwargs)
    return BagArrays(arrays.path, arrays.report, robot_view(arrays, ns))
