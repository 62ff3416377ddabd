"""Start the EVIE stack from Python (no `launch` here): sim, observer, controller, recorder.

``ros2 run evie_bringup stack [SCENARIO.yaml]`` runs one scenario either in one process (every
node in one EventsExecutor, which holds a 1 kHz loop where the SingleThreadedExecutor skips
ticks) or as one process per node (the ``ros2 run``-layout executables, parameters passed with
``--ros-args -p``). Either way the run gets its own ROS_DOMAIN_ID and keeps DDS discovery on this
host. The observer and the controller are lifecycle nodes started with ``autostart`` off: the
stack configures both, then activates both (observer first) through their ``change_state``
services, and a failed transition stops the run with the node's name and reason
(``lifecycle_manager``). Ctrl-C or SIGTERM stops everything and closes the bag cleanly; a node
that dies stops the run with its name and a non-zero exit.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from evie_bringup.errors import BringupError, StackError
from evie_bringup.live import cli as live_cli
from evie_bringup.runners.director import Director, ExcitationDriver
from evie_bringup.runners.node_processes import (
    check_children,
    remaps,
    spawn_nodes,
    wait_for_service,
)
from evie_bringup.runners.scenario import (
    CONTROLLER,
    OBSERVER,
    SIM,
    Scenario,
    excitation_voltage,
    load_scenario,
    node_parameters,
)
from evie_msgs.srv import StartSimulation
from evie_ros_common.node import freeze_heap
from evie_ros_common.processes import (
    discovery_range,
    enclave_args,
    reserve_domain,
    stop_processes,
)
from evie_ros_common.topics import (
    CLOCK,
    DIAGNOSTICS,
    ESTIMATE,
    PUMP_CMD,
    ROBOT_CLOCK,
    START,
    STATE,
    TRUTH,
    resolve,
)

__all__ = ["RunResult", "main", "run"]

#: The lifecycle nodes, in the order the stack configures and activates them.
MANAGED = (OBSERVER, CONTROLLER)
#: The SROS2 enclave of the stack's own process (docs/security.md): its director, its
#: recorder, and in one process every node.
STACK_ENCLAVE = "evie_stack"


@dataclass
class RunResult:
    """What a finished run produced."""

    scenario: Scenario
    bag: Path | None
    sim_time: float                # [s] simulated time reached
    wall_time: float               # [s]
    steps: int                     # simulator steps seen on /clock
    messages: dict[str, int] = field(default_factory=dict)  # per topic, when recorded

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("inf")


@contextlib.contextmanager
def _domain(domain_id: int | None) -> Iterator[int]:
    if domain_id is not None:
        yield domain_id
        return
    with reserve_domain() as reserved:
        yield reserved


def _under(namespace: str, context: Any, node: str = "") -> dict[str, Any]:
    """Keyword arguments of in-process stack node ``node`` under ``namespace`` (as
    :func:`remaps` for a process)."""
    args = remaps(namespace, node)
    return {"context": context, "cli_args": ["--ros-args", *args] if args else None}


def _make_nodes(scenario: Scenario, params: dict[str, dict[str, Any]],
                context: Any) -> dict[str, Node]:
    """Construct the in-process nodes; a node that cannot start raises with its name."""
    from evie_sim_node.sim_node import SimNode

    def overrides(name: str) -> list[Parameter]:
        return [Parameter(k, value=v) for k, v in params[name].items()]

    def where(name: str) -> dict[str, Any]:
        return _under(scenario.namespace, context, name)

    nodes: dict[str, Node] = {}
    try:
        nodes[SIM] = SimNode(**where(SIM), parameter_overrides=overrides(SIM))
        if OBSERVER in params:
            from evie_estimator.observer_node import ObserverNode

            nodes[OBSERVER] = ObserverNode(**where(OBSERVER),
                                           parameter_overrides=overrides(OBSERVER))
        if CONTROLLER in params:
            from evie_controller.controller_node import ControllerNode

            nodes[CONTROLLER] = ControllerNode(**where(CONTROLLER),
                                               parameter_overrides=overrides(CONTROLLER))
    except Exception as exc:  # noqa: BLE001 - any start failure stops the run with its node
        name = next((n for n in (SIM, OBSERVER, CONTROLLER) if n in params and n not in nodes),
                    "?")
        for node in nodes.values():
            node.destroy_node()
        raise StackError(f"{name} could not start: {exc}") from exc
    return nodes


def run(scenario: Scenario, output_dir: Path, *, process: str | None = None,
        domain_id: int | None = None, progress: bool = True,
        bag_name: str | None = None, overwrite: bool = True,
        namespace: str | None = None, live: int | None = None) -> RunResult:
    """Run ``scenario`` to its end and return what it produced.

    Parameters
    ----------
    scenario : Scenario
        The run.
    output_dir : Path
        Where the bag goes (``<name>.mcap`` unless ``bag_name``).
    process : {"single", "multi"}, optional
        Overrides the scenario's choice.
    domain_id : int, optional
        ROS_DOMAIN_ID to use; by default a free one is reserved for the run.
    namespace : str, optional
        Overrides the scenario's: the robot's namespace (every node, topic and service of
        the run under it; ``/clock`` and ``/diagnostics`` stay global).
    live : int, optional
        Serve the run to Foxglove on this port (``evie_bringup.live``, a node of this
        process), and write the layout of its robot to ``output_dir``
        (``live_cli.layout_path``).

    Raises
    ------
    StackError
        A node could not start or died during the run (its name is in the message).
    """
    process = process or scenario.process
    if namespace is not None:
        scenario = dataclasses.replace(scenario, namespace=namespace)  # checked there
    ns = scenario.namespace
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    bag = output_dir / (bag_name or f"{scenario.name}.mcap") if scenario.record else None
    params = _managed(node_parameters(scenario))
    # The stack keeps DDS discovery on this host unless EVIE_DISCOVERY_RANGE says otherwise.
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range()
    with _domain(domain_id) as domain:
        context = rclpy.Context()
        # The stack's own participant (recorder, director, in-process nodes): its enclave.
        rclpy.init(args=["stack", "--ros-args", *enclave_args(ns, STACK_ENCLAVE)],
                   context=context, domain_id=domain)
        children: dict[str, subprocess.Popen] = {}
        recorder = bridge = None
        executor = EventsExecutor(context=context)
        start = time.monotonic()
        try:
            if live is not None:
                bridge = _live_bridge(live, output_dir, ns, context, progress)
                executor.add_node(bridge)
            if bag is not None:
                recorder = _make_recorder(scenario, bag, context, overwrite)  # under ns
                executor.add_node(recorder)
            nodes = _make_nodes(scenario, params, context) if process == "single" else {}
            for node in nodes.values():  # spun from now on: their lifecycle services answer
                executor.add_node(node)
            director = Director(scenario, controller=nodes.get(CONTROLLER), progress=progress,
                                context=context, namespace=ns)
            executor.add_node(director)
            if process == "multi":
                _spawn_nodes(director, recorder, params, domain, children, executor)
            else:
                _bring_up(executor, director, params, children)
            if scenario.controller_mode == "excitation":
                nodes["evie_excitation"] = ExcitationDriver(excitation_voltage(scenario),
                                                            scenario.rate_hz, context=context,
                                                            namespace=ns)
            if recorder is not None:
                _wait_for_topics(recorder, _expected_topics(params, ns), children)
            if "evie_excitation" in nodes:
                executor.add_node(nodes["evie_excitation"])
            _run_to_end(executor, director, nodes, children, recorder, OBSERVER in params)
        finally:
            if bridge is not None:
                bridge.close()  # its clients disconnected before the nodes stop
            summary = _shut_down(executor, children, recorder, context, progress)
    wall = time.monotonic() - start
    messages = {t.topic: t.messages for t in summary.topics} if summary is not None else {}
    return RunResult(scenario, bag, director.sim_time, wall, director.steps, messages)


def _live_bridge(port: int, output_dir: Path, ns: str, context: Any, progress: bool) -> Node:
    """The Foxglove bridge of ``stack --live``, after writing the layout of the run's robot
    beside its bag (``live_cli.layout_path``).

    It is a node of the stack's own process, on its executor: the loop's messages reach it
    inside the process (DDS's intra-process delivery: no transport, no receiving thread) and
    wait in its queues until it forwards them, every 40 ms, in one batch
    (``evie_bringup.live.bridge``). As a process of its own it cost about a third more of
    the stack's CPU with one client watching (docs/live.md has the figures).
    """
    from evie_bringup.live.bridge import LiveBridge  # foxglove only with --live
    from evie_bringup.live.layout import write_layout

    live_cli.check_port(port)  # the stack's own one line (--live PORT)
    path = live_cli.layout_path(output_dir, ns)
    try:
        write_layout(path, ns)
    except OSError as err:
        raise StackError(f"cannot write the Foxglove layout {path}: "
                         f"{err.strerror or err}") from None
    if progress:
        print(f"stack: Foxglove layout of this robot: {path}", file=sys.stderr)
    return LiveBridge(port=port, **_under(ns, context, "evie_live"))


def _make_recorder(scenario: Scenario, bag: Path, context: Any, overwrite: bool) -> Any:
    """The run's recorder, writing ``bag``."""
    from evie_bringup.bag_tools.record import Recorder

    # Log times on sim time: the bag then orders and paces by the physics.
    return Recorder(str(bag), overwrite=overwrite, compression=scenario.compression,
                    **_under(scenario.namespace, context, "evie_recorder"),
                    parameter_overrides=[Parameter("use_sim_time", value=True)])


def _managed(params: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The nodes' parameters with the managed ones' ``autostart`` off: the stack drives their
    lifecycle transitions itself (``_bring_up``)."""
    return {name: {**p, "autostart": False} if name in MANAGED else p
            for name, p in params.items()}


def _bring_up(executor: Any, director: Director, params: dict[str, dict[str, Any]],
              children: dict[str, subprocess.Popen]) -> None:
    """Configure, then activate, the observer and the controller (that order) through their
    lifecycle services; a failed transition stops the run with the node and the reason."""
    from evie_bringup.runners.lifecycle_manager import LifecycleManager

    names = [n for n in MANAGED if n in params]
    if not names:
        return

    def spin() -> None:
        check_children(children, "at start")
        executor.spin_once(timeout_sec=0.02)

    manager = LifecycleManager(director, names, spin)
    try:
        manager.bring_up()
    finally:
        manager.close()


def _spawn_nodes(director: Director, recorder: Any, params: dict[str, dict[str, Any]],
                 domain: int, children: dict[str, subprocess.Popen], executor: Any) -> None:
    """Start one process per node into ``children``, the simulator's last."""
    # Observer and controller first, configured and activated: a realtime simulator steps
    # from its start, so it starts only once the nodes that close the loop are up.
    loop = {n: p for n, p in params.items() if n != SIM}
    ns = director.get_namespace()
    children.update(spawn_nodes(loop, domain, ns))
    _wait_for_nodes(director, set(loop), children)
    _bring_up(executor, director, params, children)
    if recorder is not None and loop:
        # Their topics now: the simulator process then takes a second or two
        # to start, in which they discover the recorder's readers (a writer that
        # has not matched a reader yet does not send it the first estimate).
        _wait_for_topics(recorder, _expected_topics(params, ns) - _sim_topics(ns), children)
    children.update(spawn_nodes({SIM: params[SIM]}, domain, ns))


def _run_to_end(executor: Any, director: Director, nodes: dict[str, Node],
                children: dict[str, subprocess.Popen], recorder: Any, estimates: bool) -> None:
    """Schedule the forces, start the simulator, spin to the end and let the bag catch up."""
    director.schedule_forces(executor, children)
    freeze_heap()  # (as each node process does: no collector stall in the loop)
    if SIM in nodes:
        nodes[SIM].request_start(_start_needs(director))
    else:
        _start_simulator(executor, director, children)
    _spin_until_done(executor, director, children, director.scenario)
    if recorder is not None:
        _drain(executor, recorder, director, estimates)
        _final_diagnostics(executor, recorder, nodes)
    if director.failures:
        raise StackError("; ".join(director.failures))


def _shut_down(executor: Any, children: dict[str, subprocess.Popen], recorder: Any,
               context: Any, progress: bool) -> Any:
    """Stop the executor and the processes, close the bag, destroy the nodes; the bag's summary."""
    executor.shutdown()
    stop_processes(list(children.values()), timeout=5.0, signum=signal.SIGINT)
    summary = recorder.close() if recorder is not None else None
    for node in list(executor.get_nodes()):
        node.destroy_node()
    rclpy.try_shutdown(context=context)
    if progress:
        print(file=sys.stderr)
    return summary




def _sim_topics(ns: str) -> set[str]:
    """The simulator's topics, resolved under the run's namespace ``ns``."""
    return {resolve(t, ns) for t in (CLOCK, STATE, TRUTH, DIAGNOSTICS)}


def _expected_topics(params: dict[str, dict[str, Any]], ns: str) -> set[str]:
    topics = _sim_topics(ns) | {resolve(PUMP_CMD, ns)}
    return topics | ({resolve(ESTIMATE, ns)} if OBSERVER in params else set())


def _wait_for_topics(recorder: Any, topics: set[str], children: dict[str, subprocess.Popen],
                     timeout: float = 15.0) -> None:
    """Let the recorder subscribe to every stack topic before the simulator starts.

    The recorder's subscriptions must also have matched every publisher already on the graph
    (observer and controller are up before the simulator starts). The simulator waits
    (``autostart`` false) until it is asked to start and its own endpoints have matched, so
    the bag starts at step 0 in one process and in several.
    """
    deadline = time.monotonic() + timeout
    while not topics <= set(recorder.recording) or recorder.unmatched():
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(topics - set(recorder.recording)))
            if missing:
                raise StackError(f"recorder: no publisher of {missing} after {timeout:.0f} s")
            raise StackError(f"recorder: publishers of {', '.join(recorder.unmatched())} "
                             f"not matched after {timeout:.0f} s")
        check_children(children, "at start")
        recorder.discover()
        time.sleep(0.02)


def _start_needs(node: Node) -> dict[str, int]:
    """Endpoints the simulator must match before its first sample, counted on ``node``'s graph.

    The stack process has known the observer, the controller and its own nodes for a while;
    a simulator process just started may not have discovered them all yet (seen: the
    observer's subscription about 3 s late, so that the loop ran on the controller's watchdog
    meanwhile and the bag had no estimate for the first 1.1 s).
    """
    ns = node.get_namespace()
    needs = {resolve(t, ns): node.count_subscribers(resolve(t, ns))
             for t in (STATE, TRUTH, CLOCK, ROBOT_CLOCK)}
    needs[resolve(PUMP_CMD, ns)] = node.count_publishers(resolve(PUMP_CMD, ns))
    return needs


def _start_simulator(executor: Any, node: Node, children: dict[str, subprocess.Popen],
                     timeout: float = 15.0) -> None:
    """Call /evie_sim/start of a simulator process with the endpoints it must match first.

    The call is repeated every second until answered: right after discovery a service's
    response can be lost while the client's reply reader is still matching, and the start
    is idempotent.
    """
    client = node.create_client(StartSimulation, START)
    needs = _start_needs(node)
    request = StartSimulation.Request(topics=list(needs), min_matched=list(needs.values()))
    try:
        deadline = time.monotonic() + timeout
        wait_for_service(executor, client, children, deadline, timeout)
        future, sent = None, 0.0
        while future is None or not future.done():
            check_children(children, "at start")
            if time.monotonic() > deadline:
                raise StackError(f"{SIM}: no answer from {client.srv_name} after "
                                 f"{timeout:.0f} s")
            if time.monotonic() - sent > 1.0:
                future, sent = client.call_async(request), time.monotonic()
            executor.spin_once(timeout_sec=0.02)
        if not future.result().accepted:
            raise StackError(f"{SIM}: {future.result().message}")
    finally:
        node.destroy_client(client)




def _wait_for_nodes(node: Node, names: set[str], children: dict[str, subprocess.Popen],
                    timeout: float = 60.0) -> None:
    """Wait until the child nodes ``names`` are on the graph under ``node``'s namespace
    (another robot's nodes of the same names do not count; a child that exits fails)."""
    deadline = time.monotonic() + timeout
    while not names <= (here := _nodes_in(node)):
        check_children(children, "at start")
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(names - here))
            raise StackError(f"{missing} did not come up within {timeout:.0f} s")
        time.sleep(0.05)


def _nodes_in(node: Node) -> set[str]:
    """Names of the nodes on ``node``'s graph in its namespace."""
    return {name for name, ns in node.get_node_names_and_namespaces()
            if ns == node.get_namespace()}


def _spin_until_done(executor: Any, director: Director,
                     children: dict[str, subprocess.Popen], scenario: Scenario) -> None:
    # A stall guard: if sim time stops advancing for this long (wall clock), something died.
    stall_limit = 20.0
    last_progress, last_time = time.monotonic(), -1.0
    while not director.done:
        executor.spin_once(timeout_sec=0.05)
        check_children(children, f"at sim t = {director.sim_time:.3f} s")
        if director.sim_time != last_time:
            last_time, last_progress = director.sim_time, time.monotonic()
        elif time.monotonic() - last_progress > stall_limit:
            raise StackError(f"no progress for {stall_limit:.0f} s at sim t = "
                             f"{director.sim_time:.3f} s (is the simulator running?)")


def _drain(executor: Any, recorder: Any, director: Director, estimates: bool,
           quiet: float = 0.05, limit: float = 2.0) -> None:
    """Spin until the recorder has every sample the stopped loop still had in flight.

    The simulator stops at the scenario's end. The bag is complete once it holds one /clock
    and one /evie/truth per step the director saw, the sample topics have been quiet for
    ``quiet`` seconds since, and (with an observer) there is an estimate per state sample;
    ``limit`` seconds at most (a realtime observer that skipped a tick). It does not wait
    longer: ``estimate_timeout`` (0.1 s) after the last estimate the controller's watchdog
    sends safe commands, which belong to no step of the run.
    """
    deadline = time.monotonic() + limit
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        n = recorder.counts()
        now = tuple(n.get(resolve(t, director.scenario.namespace), 0)
                    for t in (CLOCK, TRUTH, STATE, ESTIMATE))
        if now != last:
            last, since = now, time.monotonic()
        elif (now[0] >= director.steps and now[1] >= director.steps
              and (not estimates or now[3] >= now[2])
              and time.monotonic() - since >= quiet):
            return
        executor.spin_once(timeout_sec=0.005)


def _final_diagnostics(executor: Any, recorder: Any, nodes: dict[str, Node],
                       limit: float = 1.0) -> None:
    """The in-process managed nodes' /diagnostics once more at the end, recorded: the bag's
    last status of each holds its totals (its timer ticks once a second of wall time, and a
    lockstep run can end within a second of its start)."""
    managed = [nodes[name] for name in MANAGED if name in nodes]
    if not managed:
        return
    before = recorder.counts().get(DIAGNOSTICS, 0)
    for node in managed:
        node.publish_diagnostics()
    deadline = time.monotonic() + limit
    while (recorder.counts().get(DIAGNOSTICS, 0) < before + len(managed)
           and time.monotonic() < deadline):
        executor.spin_once(timeout_sec=0.005)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Command line: ``stack [SCENARIO.yaml] [-o DIR] [--process single|multi]
    [--namespace NS]``."""
    parser = argparse.ArgumentParser(prog="stack", description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", help="scenario YAML (default: closed_loop)")
    parser.add_argument("-o", "--output-dir", default="out", help="where the bag goes")
    parser.add_argument("--process", choices=("single", "multi"), help="override the scenario")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: a free one)")
    parser.add_argument("--namespace", help="run the robot under this namespace (/NS/evie/...; "
                        "overrides the scenario's; /clock and /diagnostics stay global)")
    parser.add_argument("--live", nargs="?", const=live_cli.DEFAULT_PORT, metavar="PORT",
                        type=live_cli.port_number, help="serve the run to Foxglove (8765)")
    args = parser.parse_args(argv)
    path = args.scenario
    if path is None:
        from ament_index_python.packages import get_package_share_directory

        path = Path(get_package_share_directory("evie_bringup")) / "scenarios/closed_loop.yaml"
    # SIGTERM stops the run like Ctrl-C: the finally blocks stop the nodes and close the bag.
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        result = run(load_scenario(path), Path(args.output_dir), process=args.process,
                     domain_id=args.domain_id, namespace=args.namespace, live=args.live)
    except BringupError as exc:
        print(f"stack: error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        # A requested stop is a normal end of a run: the bag is closed and complete.
        print("stack: stopped on request; nodes stopped, bag closed", file=sys.stderr)
        return 0
    print(f"stack: {result.scenario.name}: {result.sim_time:.2f} s simulated in "
          f"{result.wall_time:.2f} s ({result.real_time_factor:.1f}x real time)")
    if result.bag is not None:
        print(f"stack: bag {result.bag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
