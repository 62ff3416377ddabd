"""The Foxglove layout of the live view, for a robot under any namespace (ROS-free).

The shipped layout (``share/evie_bringup/layouts/evie_live.json``) names the root robot's
topics (``/evie/state``, ...). A robot under ``/NS`` publishes ``/NS/evie/...``, so its
layout is the same panels with every robot topic moved under ``/NS``; ``/diagnostics``
stays global (``evie_ros_common.topics.under``). ``live --layout FILE`` and ``stack --live``
write it (docs/live.md).
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

from evie_ros_common.topics import check_namespace, under

__all__ = ["LAYOUT_NAME", "layout_for", "shipped_layout", "write_layout"]

#: The layout's file name, in the package's share/ and beside a run's bag.
LAYOUT_NAME = "evie_live.json"


def shipped_layout() -> dict[str, Any]:
    """The installed layout of the root robot (``share/evie_bringup/layouts``)."""
    from ament_index_python.packages import get_package_share_directory

    path = Path(get_package_share_directory("evie_bringup")) / "layouts" / LAYOUT_NAME
    return json.loads(path.read_text())


def _moved(path: str, namespace: str) -> str:
    """A message path (``/evie/state.height``) or a bare topic with its topic under
    ``namespace``."""
    topic, dot, field = path.partition(".")
    return under(topic, namespace) + dot + field


def layout_for(namespace: str, template: dict[str, Any] | None = None) -> dict[str, Any]:
    """``template`` (default: the shipped layout) with every robot topic its panels name
    moved under ``namespace``: plotted paths (``paths[].value``) and the topics a panel
    renders (``topicToRender``); the root namespace gives the template unchanged.

    Raises
    ------
    NamespaceError
        ``namespace`` is not a ROS namespace.
    """
    namespace = check_namespace(namespace)
    layout = copy.deepcopy(shipped_layout() if template is None else template)
    for config in layout["configById"].values():
        for series in config.get("paths", []):
            series["value"] = _moved(series["value"], namespace)
        if "topicToRender" in config:
            config["topicToRender"] = _moved(config["topicToRender"], namespace)
    return layout


def write_layout(path: str | Path, namespace: str) -> Path:
    """Write the layout of the robot under ``namespace`` to ``path`` (written beside it and
    renamed: never half a file); returns the path.

    Raises
    ------
    NamespaceError
        ``namespace`` is not a ROS namespace.
    OSError
        The file cannot be written (nothing is left behind).
    """
    path = Path(path)
    text = json.dumps(layout_for(namespace), indent=2) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
