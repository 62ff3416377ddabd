"""Robots under namespaces: the real nodes' names, two stacks on one domain, the bag tools.

With no namespace the names are exactly the interface's (/evie/state, /evie_sim/start, ...);
under one (``--ros-args -r __ns:=/NS``, ``stack --namespace NS``) every robot topic and
service moves under it and /clock and /diagnostics stay global (docs/design.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from evie_bag import BagReader, BagWriter, decoded_messages, read_arrays
from evie_bringup.analysis.metrics import run_metrics
from evie_bringup.analysis.report import write_report
from evie_bringup.bag_tools.replay import Replayer
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.simulate import simulate_to_bag
from evie_bringup.runners.stack import run
from evie_estimator.bags import read_robot_arrays
from evie_estimator.identification.records import read_bag
from evie_ros_common.topics import NamespaceError

BIN = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup"
ROBOT = ("/evie/state", "/evie/truth", "/evie/estimate", "/evie/pump_cmd")
#: Topics every node has whatever its namespace (rclpy's own), and its services' last names.
ROS_OWN = {"/parameter_events", "/rosout"}
ROS_SERVICES = {"describe_parameters", "get_parameter_types", "get_parameters",
                "list_parameters", "set_parameters", "set_parameters_atomically",
                "get_type_description"}
#: What the lifecycle nodes (observer, controller) add, rcl_lifecycle's: a topic and the
#: services of each, under its name.
LIFECYCLE_TOPICS = {"/evie_observer/transition_event", "/evie_controller/transition_event"}
LIFECYCLE_SERVICES = {f"/{node}/{srv}" for node in ("evie_observer", "evie_controller")
                      for srv in ("change_state", "get_state", "get_available_states",
                                  "get_available_transitions", "get_transition_graph")}

CLOSED_LOOP = """
name: loop
duration: {duration}
mode: lockstep
rate_hz: 100.0
process: {process}
seed: 5
controller_mode: lqr
sim: {{net_weight: 0.315, initial_height: 0.003{sim}}}
observer: {{external_force_topic: evie/truth{observer}}}
controller: {{{controller}}}
setpoints: [{{time: 0.0, height: 0.003}}, {{time: 2.5, height: 0.0025}}]
pushes: [{{time: 1.0, force: -3.0, duration: 0.1}}]
"""


def _scenario(path: Path, duration: float = 4.0, process: str = "single", sim: str = "",
              observer: str = "", controller: str = "") -> Path:
    path.write_text(CLOSED_LOOP.format(duration=duration, process=process, sim=sim,
                                       observer=observer, controller=controller))
    return path


def _graph(node: Node) -> tuple[set[str], set[str]]:
    """Topic and service names on ``node``'s graph (the services rclpy gives every node
    left out)."""
    topics = {name for name, _ in node.get_topic_names_and_types()}
    services = {name for name, _ in node.get_service_names_and_types()
                if name.rsplit("/", 1)[-1] not in ROS_SERVICES}
    return topics, services


def _loop_nodes(ctx, namespace: str | None = None) -> list[Node]:
    from evie_controller.controller_node import ControllerNode
    from evie_estimator.observer_node import ObserverNode
    from evie_sim_node.sim_node import SimNode

    args = None if namespace is None else ["--ros-args", "-r", f"__ns:={namespace}"]
    from rclpy.parameter import Parameter

    paused = [Parameter("autostart", value=False)]
    return [SimNode(context=ctx, cli_args=args, parameter_overrides=paused),
            ObserverNode(context=ctx, cli_args=args), ControllerNode(context=ctx, cli_args=args)]


def _until_graph(executor, probe: Node, want_topics: set[str], want_services: set[str],
                 spin_until) -> tuple[set[str], set[str]]:
    def seen() -> bool:
        topics, services = _graph(probe)
        return want_topics <= topics and want_services <= services

    assert spin_until(executor, seen, timeout=20.0), _graph(probe)
    return _graph(probe)


def test_no_namespace_gives_exactly_todays_names(ros_context, spin_until):
    nodes = _loop_nodes(ros_context)
    probe = Node("probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        for n in [*nodes, probe]:
            executor.add_node(n)
        want = {*ROBOT, "/clock", "/diagnostics", *LIFECYCLE_TOPICS}
        services = {"/evie_sim/apply_force", "/evie_sim/start"}
        topics, found = _until_graph(executor, probe, want, services | LIFECYCLE_SERVICES,
                                     spin_until)
        assert topics == want | ROS_OWN
        assert {s for s in found if s.startswith("/evie_sim/")} == services
        assert {s for s in found if s.startswith(("/evie_observer/", "/evie_controller/"))} \
            == LIFECYCLE_SERVICES
        assert [n.get_fully_qualified_name() for n in nodes] == [
            "/evie_sim", "/evie_observer", "/evie_controller"]
    finally:
        executor.shutdown()
        for n in [*nodes, probe]:
            n.destroy_node()


def test_ros_args_namespace_moves_the_nodes_topics_and_services(ros_context, spin_until):
    nodes = _loop_nodes(ros_context, "/evie2")
    probe = Node("probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        for n in [*nodes, probe]:
            executor.add_node(n)
        moved = {f"/evie2{t}" for t in (*ROBOT, *LIFECYCLE_TOPICS)}
        services = {"/evie2/evie_sim/apply_force", "/evie2/evie_sim/start"}
        lifecycle = {f"/evie2{s}" for s in LIFECYCLE_SERVICES}
        topics, found = _until_graph(executor, probe,
                                     moved | {"/clock", "/evie2/clock", "/diagnostics"},
                                     services | lifecycle, spin_until)
        assert {s for s in found if s.startswith("/evie2/evie_sim/")} == services
        # nothing of these nodes left at the root, asked of each node (the domain's graph
        # can still hold an earlier user's participant for a while after its id was freed)
        own = {(t, kind) for n in nodes for kind, names in (
            ("pub", probe.get_publisher_names_and_types_by_node(n.get_name(), "/evie2")),
            ("sub", probe.get_subscriber_names_and_types_by_node(n.get_name(), "/evie2")))
            for t, _ in names}
        own_topics = {t for t, _ in own}
        assert own_topics <= moved | {"/clock", "/evie2/clock", "/diagnostics"} | ROS_OWN
        assert moved <= own_topics | topics
        servers = {name for n in nodes for name, _ in probe.get_service_names_and_types_by_node(
            n.get_name(), "/evie2") if name.rsplit("/", 1)[-1] not in ROS_SERVICES}
        assert not {s for s in servers if not s.startswith("/evie2/")}
        # the inputs subscribe under the namespace too (not only the publishers moved): the
        # observer to the state, the controller to the estimate, sim and observer to the pump
        inputs = {"/evie2/evie/state": 1, "/evie2/evie/estimate": 1, "/evie2/evie/pump_cmd": 2}
        assert spin_until(executor, lambda: all(probe.count_subscribers(t) == n
                                                for t, n in inputs.items()), timeout=20.0)
        assert probe.count_subscribers("/evie/state") == 0
    finally:
        executor.shutdown()
        for n in [*nodes, probe]:
            n.destroy_node()


def test_the_installed_sim_node_moves_with_ros_args(ros_domain, ros_context, spin_until):
    exe = Path(get_package_prefix("evie_sim_node")) / "lib/evie_sim_node/sim_node"
    proc = subprocess.Popen([sys.executable, str(exe), "--ros-args", "-r", "__ns:=/evie2",
                             "-p", "autostart:=false"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    probe = Node("probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(probe)
    try:
        topics, services = _until_graph(
            executor, probe, {"/evie2/evie/state", "/evie2/evie/truth", "/clock"},
            {"/evie2/evie_sim/start", "/evie2/evie_sim/apply_force"}, spin_until)
        # (the graph learns node names apart from the endpoints, sometimes later)
        assert spin_until(executor, lambda: ("evie_sim", "/evie2")
                          in probe.get_node_names_and_namespaces(), timeout=20.0)
        # asked of the node itself: the domain may still show an earlier user's root sim
        def by_node() -> tuple[set[str], set[str]]:
            return ({t for t, _ in probe.get_publisher_names_and_types_by_node(
                        "evie_sim", "/evie2")},
                    {n for n, _ in probe.get_service_names_and_types_by_node(
                        "evie_sim", "/evie2")})

        # (the node's own endpoints reach the graph one by one, too)
        assert spin_until(executor, lambda: {"/evie2/evie/state", "/evie2/evie/truth"}
                          <= by_node()[0] and "/evie2/evie_sim/start" in by_node()[1],
                          timeout=20.0), by_node()
        pubs, servers = by_node()
        assert "/evie/state" not in pubs and "/evie_sim/start" not in servers
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        executor.shutdown()
        probe.destroy_node()


@pytest.mark.parametrize(("tool", "extra"), [
    ("stack", ["--namespace", "1robot"]),
    ("simulate", ["--namespace", "r 1"]),
    ("record", ["-o", "x.mcap", "--namespace", "/a//b"]),
])
def test_a_bad_namespace_is_one_line(tmp_path, ros_domain, tool, extra):
    args = [sys.executable, str(BIN / tool)]
    if tool != "record":
        args += [str(_scenario(tmp_path / "s.yaml")), "-o", str(tmp_path / "out")]
    res = subprocess.run([*args, *extra], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode != 0 and len(lines) == 1, res.stderr
    assert "namespace must be /name or /name/name" in lines[0]
    assert not (tmp_path / "out").exists() and not (tmp_path / "x.mcap").exists()


def test_a_bad_namespace_key_and_an_absolute_robot_topic_are_refused(tmp_path):
    from evie_bringup.errors import ScenarioError

    path = _scenario(tmp_path / "s.yaml")
    path.write_text(path.read_text() + "namespace: '9'\n")
    with pytest.raises(ScenarioError, match="namespace must be /name"):
        load_scenario(path)
    path = _scenario(tmp_path / "t.yaml")
    text = path.read_text().replace("external_force_topic: evie/truth",
                                    "external_force_topic: /evie/truth")
    path.write_text(text + "namespace: r1\n")
    with pytest.raises(ScenarioError, match=r"/evie/truth is absolute and stays outside the "
                                            r"namespace /r1; write it relative \(evie/truth\)"):
        simulate_to_bag(load_scenario(path), tmp_path / "t.mcap", progress=False)


def test_a_recorder_under_a_namespace_records_its_robot_and_the_global_topics(
        tmp_path, ros_context, spin_until):
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock

    from evie_bringup.bag_tools.record import Recorder
    from evie_msgs.msg import VerticalState

    robots = {ns: Node("robot", namespace=ns, context=ros_context) for ns in ("r1", "r2")}
    pubs = [robots["r1"].create_publisher(Clock, "/clock", 10),
            robots["r1"].create_publisher(DiagnosticArray, "/diagnostics", 10)]
    pubs += [n.create_publisher(VerticalState, "evie/state", 10) for n in robots.values()]
    rec = Recorder(str(tmp_path / "r1.mcap"), ["evie/state"], namespace="r1",
                   context=ros_context)
    every = Recorder(str(tmp_path / "all.mcap"), namespace="r1", node_name="rec_all",
                     context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        for n in [*robots.values(), rec, every]:
            executor.add_node(n)
        def recording() -> bool:
            for r in (rec, every):
                r.discover()
            seen = {t for t, _ in every.get_topic_names_and_types()}  # r2's too, not taken
            return ("/r2/evie/state" in seen
                    and set(every.recording) == {"/clock", "/diagnostics", "/r1/evie/state"}
                    and set(rec.recording) == {"/r1/evie/state"})

        assert spin_until(executor, recording, timeout=20.0), (every.recording, rec.recording)
    finally:
        executor.shutdown()
        for n in [rec, every]:
            n.close()
        for n in [*robots.values(), rec, every]:
            n.destroy_node()


# -- bag tools on namespaced bags (written by simulate, the stack's ROS-free twin) ----------

@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    """The same closed loop simulated at the root, under /r1, and both robots in one bag."""
    tmp = tmp_path_factory.mktemp("ns_bags")
    scenario = load_scenario(_scenario(tmp / "s.yaml", duration=3.0))
    out = {}
    for ns in ("", "r1", "r2"):
        import dataclasses

        out[ns] = tmp / f"loop{ns or '_root'}.mcap"
        simulate_to_bag(dataclasses.replace(scenario, namespace=ns), out[ns], progress=False)
    out["both"] = tmp / "both.mcap"
    _merge([out["r1"], out["r2"]], out["both"])
    return out


def _merge(sources: list[Path], target: Path) -> None:
    """One bag of the robots of ``sources`` (each source's /clock once)."""
    from evie_bringup.bag_tools.ros_types import recorded_loop_qos

    writer = BagWriter(target)
    for i, src in enumerate(sources):
        with BagReader(src) as reader:
            reader.ensure_scanned()
            topics = [t for t in reader.channels if t != "/clock" or i == 0]
            for t in topics:
                writer.add_topic(t, reader.channels[t].type_name, recorded_loop_qos())
            for m in reader.messages(topics=topics):
                writer.write(m.topic, m.data, m.log_time_ns)
    writer.close()


def test_simulate_writes_the_robot_under_its_namespace(bags):
    with BagReader(bags["r1"]) as r:
        r.ensure_scanned()
        assert set(r.channels) == {"/clock", *(f"/r1{t}" for t in ROBOT)}
    root, r1 = read_arrays(bags[""]), read_arrays(bags["r1"])
    for t in ROBOT:  # the same run, to the bit, under other names
        field = "voltage" if t == "/evie/pump_cmd" else "height"
        np.testing.assert_array_equal(r1[f"/r1{t}"][field], root[t][field], err_msg=t)
        np.testing.assert_array_equal(r1[f"/r1{t}"].stamp_ns, root[t].stamp_ns, err_msg=t)


def test_identify_reads_the_only_robot_or_the_one_named(bags):
    (root,) = read_bag(bags[""])
    (auto,) = read_bag(bags["r1"])
    (named,) = read_bag(bags["both"], namespace="r2")
    for rec in (auto, named):
        np.testing.assert_array_equal(rec.y, root.y)
        np.testing.assert_array_equal(rec.u, root.u)
    with pytest.raises(NamespaceError, match=r"holds several robots \(/r1, /r2\)"):
        read_bag(bags["both"])


def test_identify_cli_says_in_one_line_which_robots_a_bag_holds(bags, tmp_path):
    exe = Path(get_package_prefix("evie_estimator")) / "lib/evie_estimator/identify"
    res = subprocess.run([sys.executable, str(exe), str(bags["both"]), "-o",
                          str(tmp_path / "m.yaml")], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "holds several robots (/r1, /r2); name one with --namespace" in lines[0]
    assert not (tmp_path / "m.yaml").exists()


def test_report_on_a_namespaced_bag_equals_the_root_one(bags, tmp_path):
    root, _ = write_report(bags[""], tmp_path / "root")
    r1, _ = write_report(bags["r1"], tmp_path / "r1")
    r2, _ = write_report(bags["both"], tmp_path / "r2", namespace="/r2")
    for m in (r1, r2):
        assert m.height_rms_error == root.height_rms_error > 0.0
        assert (m.ground_force_fit, m.drag_force_fit) == (root.ground_force_fit,
                                                          root.drag_force_fit)
    res = subprocess.run([sys.executable, str(BIN / "report"), str(bags["both"]), "-o",
                          str(tmp_path / "none")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "name one with --namespace" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "none").exists()


def test_export_and_info_on_a_namespaced_bag(bags, tmp_path):
    res = subprocess.run([sys.executable, str(BIN / "export"), str(bags["both"]), "-o",
                          str(tmp_path / "r1"), "--namespace", "r1", "--rig-log"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    info = json.loads((tmp_path / "r1" / "export.json").read_text())
    assert sorted(t["topic"] for t in info["tables"] if t["topic"]) == sorted(
        ["/clock", *(f"/r1{t}" for t in ROBOT)])
    res = subprocess.run([sys.executable, str(BIN / "export"), str(bags[""]), "-o",
                          str(tmp_path / "root"), "--rig-log"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert ((tmp_path / "r1" / "rig_log.csv").read_text()
            == (tmp_path / "root" / "rig_log.csv").read_text())
    res = subprocess.run([sys.executable, str(BIN / "export"), str(bags["r1"]), "-o",
                          str(tmp_path / "one"), "--topics", "/evie/truth"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr  # the bag's only robot's truth
    info = json.loads((tmp_path / "one" / "export.json").read_text())
    assert [t["topic"] for t in info["tables"]] == ["/r1/evie/truth"]
    res = subprocess.run([sys.executable, str(BIN / "info"), str(bags["both"]), "--json"],
                         capture_output=True, text=True, timeout=60)
    topics = {t["name"] for t in json.loads(res.stdout)["topics"]}
    assert {"/r1/evie/state", "/r2/evie/state", "/clock"} <= topics


def test_replay_takes_the_robot_of_a_namespaced_bag(bags, ros_context):
    rep = Replayer(str(bags["r1"]), topics=["/evie/state", "/evie/pump_cmd"], rate=0.0,
                   context=ros_context)
    try:
        assert rep.topics == ["/r1/evie/state", "/r1/evie/pump_cmd"]
    finally:
        rep.destroy_node()
    rep = Replayer(str(bags["both"]), namespace="r2", rate=0.0, context=ros_context)
    try:
        assert sorted(rep.topics) == sorted(["/clock", *(f"/r2{t}" for t in ROBOT)])
    finally:
        rep.destroy_node()
    with pytest.raises(NamespaceError, match="holds several robots"):
        Replayer(str(bags["both"]), topics=["/evie/state"], context=ros_context)


# -- two robots on one domain at the same time -------------------------------------------

def _last_status(bag: Path) -> dict[str, dict[str, str]]:
    """The last /diagnostics status of each node in ``bag``: name -> values."""
    out: dict[str, dict[str, str]] = {}
    with BagReader(bag) as reader:
        for _, msg in decoded_messages(reader, ["/diagnostics"]):
            for s in msg.status:
                out[s.name] = {kv.key: kv.value for kv in s.values}
    return out


@pytest.mark.slow  # three stacks, one of them a process per node (about a minute)
def test_two_stacks_on_one_domain_each_close_their_own_loop(tmp_path, ros_domain):
    # r1: one process, every input trusting a named node of its own namespace (/ns/name);
    # r2: a process per node, the default lock-first rule. The same loop as the single stack.
    named = {"sim": ", pump_cmd_source: /r1/evie_controller",
             "observer": ", state_source: /r1/evie_sim, pump_cmd_source: /r1/evie_controller",
             "controller": "estimate_source: /r1/evie_observer"}
    scenarios = {"r1": _scenario(tmp_path / "r1.yaml", **named),
                 "r2": _scenario(tmp_path / "r2.yaml", process="multi")}
    procs = {ns: subprocess.Popen(
        [sys.executable, str(BIN / "stack"), str(path), "-o", str(tmp_path / ns),
         "--domain-id", str(ros_domain), "--namespace", ns],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for ns, path in scenarios.items()}
    outputs = {ns: p.communicate(timeout=400)[0] for ns, p in procs.items()}
    for ns, p in procs.items():
        assert p.returncode == 0, outputs[ns][-2000:]
    single = run(load_scenario(scenarios["r2"]), tmp_path / "single", progress=False,
                 domain_id=ros_domain, process="single")

    steps = np.arange(401) * 10_000_000
    rms = {}
    for ns in ("r1", "r2"):
        bag = tmp_path / ns / "loop.mcap"
        with BagReader(bag) as reader:
            reader.ensure_scanned()
            topics = set(reader.channels)
        # only its own robot's topics, and the global two
        assert topics == {"/clock", "/diagnostics", *(f"/{ns}{t}" for t in ROBOT)}
        arrays = read_arrays(bag, ["/clock", *(f"/{ns}{t}" for t in ROBOT)])
        assert arrays.complete
        # every sample once: nothing from the other robot crossed (its /clock neither: the
        # recorder follows the robot's own /NS/clock)
        for t in ("/clock", *(f"/{ns}{t}" for t in ROBOT)):
            stamps = (arrays[t]["clock.sec"] * 1_000_000_000 + arrays[t]["clock.nanosec"]
                      if t == "/clock" else arrays[t].stamp_ns)
            np.testing.assert_array_equal(stamps, steps, err_msg=f"{ns} {t}")
        setpoints = arrays[f"/{ns}/evie/pump_cmd"]["height_setpoint"]
        assert setpoints[0] == 0.003 and setpoints[-1] == 0.0025  # its director's setpoints
        status = _last_status(bag)
        for node, inputs in (("evie_sim: plant", ("commands",)),
                             ("evie_observer: estimator", ("state", "pump_cmd",
                                                           "external_force")),
                             ("evie_controller: control", ("estimates",))):
            values = status[f"{ns}/{node}"]
            for name in inputs:
                assert values[f"{name} foreign"] == "0", (ns, node, name)
        rms[ns] = run_metrics(read_robot_arrays(bag, ROBOT)).height_rms_error
    assert status["r1/evie_observer: estimator"]["state source"] == "node /r1/evie_sim"
    single_rms = run_metrics(read_robot_arrays(single.bag, ROBOT)).height_rms_error
    assert single_rms > 1e-5
    for ns in ("r1", "r2"):
        assert abs(rms[ns] - single_rms) <= 0.10 * single_rms, (rms, single_rms)
    # simulate --namespace writes what the stack does (the stack adds /diagnostics)
    import dataclasses

    sim_bag = tmp_path / "sim.mcap"
    simulate_to_bag(dataclasses.replace(load_scenario(scenarios["r1"]), namespace="r1"),
                    sim_bag, progress=False)
    with BagReader(sim_bag) as reader:
        reader.ensure_scanned()
        assert set(reader.channels) == {"/clock", *(f"/r1{t}" for t in ROBOT)}
