"""The stack's node processes: the executables it starts (one process per node), their
``--ros-args``, and the checks its waits make on them (a child that exits stops the run)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from evie_bringup.errors import StackError
from evie_bringup.runners.scenario import CONTROLLER, OBSERVER, SIM
from evie_ros_common.processes import child_env, enclave_args
from evie_ros_common.topics import check_namespace, clock_remap

__all__ = ["EXECUTABLES", "remaps", "ros_args", "spawn_nodes", "check_children",
           "wait_for_service"]

EXECUTABLES = {
    SIM: ("evie_sim_node", "sim_node"),
    OBSERVER: ("evie_estimator", "observer_node"),
    CONTROLLER: ("evie_controller", "controller_node"),
}

#: [s] How long a client waits after its service appears before the first call. A server
#: drops a response (rmw "failed to send response (timeout)") when its reply writer has not
#: yet matched the client's reply reader, which can lag the client's own view of the service
#: under load; an apply_force call is not idempotent, so it cannot just be sent again.
_SERVICE_SETTLE = 0.5


def remaps(namespace: str, node: str) -> list[str]:
    """The ``--ros-args`` remaps of stack node ``node`` under ``namespace``: the namespace
    and, for every node but the simulator (which publishes both), its robot's clock
    (``evie_ros_common.topics.clock_remap``)."""
    namespace = check_namespace(namespace)
    if not namespace:
        return []
    return ["-r", f"__ns:={namespace}", *(clock_remap(namespace) if node != SIM else [])]


def ros_args(params: dict[str, Any], namespace: str = "", node: str = "") -> list[str]:
    """A node process's ``--ros-args``: its remaps, its SROS2 enclave, its parameters."""
    args = ["--ros-args", *remaps(namespace, node), *enclave_args(namespace, node)]
    for name, value in params.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, (list, tuple)):
            text = "[" + ",".join(str(v) for v in value) + "]"
        else:
            text = str(value)
        args += ["-p", f"{name}:={text}"]
    return args


def spawn_nodes(params: dict[str, dict[str, Any]], domain: int,
           namespace: str = "") -> dict[str, subprocess.Popen]:
    from ament_index_python.packages import get_package_prefix

    env = child_env(domain)  # the SROS2 variables among what passes through
    children = {}
    for name, node_params in params.items():
        package, exe = EXECUTABLES[name]
        path = Path(get_package_prefix(package)) / "lib" / package / exe
        # The console scripts' shebang is the venv interpreter; run it explicitly so the
        # wheels' bootstrapper sees the same sys.executable.
        argv = [sys.executable, str(path), *ros_args(node_params, namespace, name)]
        children[name] = subprocess.Popen(argv, env=env, start_new_session=True)
    return children


def wait_for_service(executor: Any, client: Any, children: dict[str, subprocess.Popen],
                      deadline: float, timeout: float) -> None:
    """Spin until ``client``'s service is ready, then ``_SERVICE_SETTLE`` more (a child that
    exits fails, and so does passing ``deadline``, a monotonic time)."""
    while not client.service_is_ready():
        check_children(children, "at start")
        if time.monotonic() > deadline:
            raise StackError(f"{SIM}: {client.srv_name} not available after {timeout:.0f} s")
        executor.spin_once(timeout_sec=0.02)
    settled = time.monotonic() + _SERVICE_SETTLE
    while time.monotonic() < settled:
        check_children(children, "at start")
        executor.spin_once(timeout_sec=0.02)


def check_children(children: dict[str, subprocess.Popen], when: str) -> None:
    for name, child in children.items():
        if child.poll() is not None:
            raise StackError(f"{name} exited with code {child.returncode} {when}")
