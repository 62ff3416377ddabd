"""The layering docs/architecture.md draws, checked on the source: which package may import
which, which modules may import rclpy, and no import cycle between modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "ros2_ws" / "src"
PACKAGES = ("evie_ros_common", "evie_bag", "evie_model", "evie_sim_node", "evie_estimator",
            "evie_controller", "evie_bringup")
#: What each package may import of the others (evie_msgs is the interface: anyone may).
MAY_IMPORT = {
    "evie_ros_common": set(),
    "evie_bag": set(),
    "evie_model": {"evie_ros_common"},
    "evie_sim_node": {"evie_ros_common", "evie_model"},
    "evie_estimator": {"evie_ros_common", "evie_bag", "evie_model"},
    "evie_controller": {"evie_ros_common", "evie_model"},
    "evie_bringup": {"evie_ros_common", "evie_bag", "evie_model", "evie_sim_node",
                     "evie_estimator", "evie_controller"},
}
#: Imports a module may make inside a function only (optional: they say what to install);
#: none today (the physics EKF baseline runs evie_model's plant, a dependency).
OPTIONAL: dict[str, set[str]] = {}
#: The one part of rclpy a core may use: CDR serialisation of the messages a tool writes to
#: a bag (simulate, import); it starts no node and needs no context.
SERIALIZATION = "rclpy.serialization"
#: The modules that are ROS glue; every other shipped module is a ROS-free core.
ROS_MODULES = {
    "evie_ros_common.node", "evie_ros_common.node_params",
    "evie_ros_common.trusted_subscription", "evie_ros_common.processes",
    "evie_ros_common.managed_node",
    "evie_sim_node.sim_node", "evie_estimator.observer_node",
    "evie_controller.controller_node",
    "evie_bringup.runners.stack", "evie_bringup.runners.director",
    "evie_bringup.runners.lifecycle_manager",
    "evie_bringup.bag_tools.record",
    "evie_bringup.bag_tools.replay", "evie_bringup.bag_tools.ros_types",
    "evie_bringup.live.bridge", "evie_bringup.live.cli",
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        root = SRC / pkg / pkg
        for path in root.rglob("*.py"):
            rel = path.relative_to(root.parent).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            out[name] = path
    return out


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


MODULES = _modules()


def test_the_modules_are_found():
    assert len(MODULES) > 60 and "evie_estimator.identification.pipeline" in MODULES


@pytest.mark.parametrize("pkg", PACKAGES)
def test_a_package_imports_only_the_layers_below_it(pkg):
    bad = []
    for name, path in MODULES.items():
        if name.split(".")[0] != pkg:
            continue
        top = _imports(path, top_level_only=True)
        for imp in sorted(_imports(path)):
            other = imp.split(".")[0]
            if other not in PACKAGES or other == pkg or other in MAY_IMPORT[pkg]:
                continue
            if other in OPTIONAL.get(name, ()) and imp not in top:
                continue
            bad.append(f"{name} imports {imp}")
    assert not bad, bad


def test_only_the_ros_glue_imports_rclpy():
    assert ROS_MODULES <= set(MODULES)
    bad = sorted(name for name, path in MODULES.items() if name not in ROS_MODULES
                 and any((i == "rclpy" or i.startswith("rclpy."))
                         and not i.startswith(SERIALIZATION) for i in _imports(path)))
    assert not bad, f"ROS-free cores that import rclpy: {bad}"


def test_no_import_cycle_between_modules():
    graph = {name: {i for i in _imports(path, top_level_only=True) if i in MODULES}
             for name, path in MODULES.items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, trail: list[str]) -> bool:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle.extend(trail[trail.index(nxt):] + [node, nxt] if nxt in trail
                             else [node, nxt])
                return True
            if state.get(nxt) is None and visit(nxt, trail + [node]):
                return True
        state[node] = 2
        return False

    assert not any(visit(n, []) for n in sorted(graph) if n not in state), cycle
