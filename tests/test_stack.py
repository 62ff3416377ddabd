"""The stack script: nodes started from Python, in one process and as separate processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from evie_bag import read_arrays
from evie_bag.errors import BagError
from evie_bringup.errors import StackError
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run
from evie_ros_common.processes import stop_process

SCENARIOS = Path(get_package_share_directory("evie_bringup")) / "scenarios"
NODE_EXECUTABLES = ("lib/evie_sim_node/sim_node", "lib/evie_estimator/observer_node",
                    "lib/evie_controller/controller_node")


def _scenario(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    return path


def _node_processes(domain: str) -> list[int]:
    """PIDs of EVIE node processes running on ROS_DOMAIN_ID ``domain``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().decode(errors="replace")
            environ = (proc / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if (any(exe in cmdline for exe in NODE_EXECUTABLES)
                and f"ROS_DOMAIN_ID={domain}".encode() in environ):
            pids.append(int(proc.name))
    return pids


EXCITATION = """
name: ex
duration: {duration}
mode: {mode}
rate_hz: 100.0
process: {process}
seed: 4
controller_mode: excitation
voltage_steps: [{{time: 0.0, voltage: 12.0}}, {{time: 1.0, voltage: 13.0}}]
sim: {{net_weight: 0.315, initial_height: 0.0027}}
pushes: [{{time: 1.5, force: -3.0, duration: 0.1}}]
"""


def test_in_process_excitation_run_records_every_step(tmp_path):
    scenario = load_scenario(_scenario(tmp_path, EXCITATION.format(
        duration=3.0, mode="lockstep", process="single")))
    result = run(scenario, tmp_path, progress=False)
    assert result.sim_time == pytest.approx(3.0)
    bag = read_arrays(result.bag, ["/evie/truth", "/evie/pump_cmd", "/evie/state"])
    assert bag.complete
    truth = bag["/evie/truth"]
    # Nothing lost: the recorder listened before the loop started, so the bag starts at step 0.
    np.testing.assert_array_equal(truth.stamp_ns[:5], np.arange(5) * 10_000_000)
    assert len(truth) >= 299
    applied = truth["pump_voltage"]
    t = truth.time()
    assert np.all(applied[(t > 0.05) & (t < 0.95)] == 12.0)
    assert np.all(applied[t > 1.05] == 13.0)
    # The scheduled push reached the simulator on sim time.
    pushed = t[truth["external_force"] != 0.0]
    # Scheduled before the start for [1.5, 1.6) s: the samples 1.51 to 1.60 s report it,
    # each for the step that led to it (docs/conventions.md).
    assert pushed.size == 10 and pushed[0] == pytest.approx(1.51, abs=1e-9)
    assert np.all(truth["external_force"][truth["external_force"] != 0] == -3.0)


def test_a_node_that_cannot_start_stops_the_run_with_its_name(tmp_path):
    # (a value outside a parameter's range is refused already when the scenario loads; a
    # ground-force table that is not there only when the simulator starts)
    text = EXCITATION.format(duration=2.0, mode="lockstep", process="single")
    text = text.replace("sim: {net_weight: 0.315", "sim: {ground_force: table, "
                        f"ground_force_table: {tmp_path / 'none.csv'}, net_weight: 0.315")
    with pytest.raises(StackError, match="evie_sim could not start.*none.csv"):
        run(load_scenario(_scenario(tmp_path, text)), tmp_path, progress=False)


def test_a_parameter_outside_its_range_is_refused_when_the_scenario_loads(tmp_path):
    from evie_bringup.errors import ScenarioError

    text = EXCITATION.format(duration=2.0, mode="lockstep", process="single")
    text = text.replace("sim: {net_weight: 0.315", "sim: {mass: -0.3, net_weight: 0.315")
    with pytest.raises(ScenarioError, match=r"sim.mass must be in \[0.001, 100\]"):
        load_scenario(_scenario(tmp_path, text))


@pytest.mark.parametrize("tool", ["stack", "simulate"])
def test_a_scenario_too_long_is_refused_before_anything_starts(tmp_path, tool):
    """duration 1e9 s was a traceback (a 745 GiB array) after the recorder had started,
    leaving a 5 KB bag: now one line, exit 1, nothing written."""
    text = EXCITATION.format(duration="1.0e+9", mode="lockstep", process="single")
    scenario = _scenario(tmp_path, text)
    out = tmp_path / "out"
    exe = Path(get_package_prefix("evie_bringup")) / f"lib/evie_bringup/{tool}"
    res = subprocess.run([sys.executable, str(exe), str(scenario), "-o", str(out)],
                         capture_output=True, text=True, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert "duration: 1e+09 s is more than the 3600 s a scenario may have" in lines[0]
    assert not out.exists() or not list(out.iterdir())


CLOSED_LOOP = """
name: loop
duration: {duration}
mode: {mode}
rate_hz: 100.0
process: {process}
seed: 5
model_file: default
controller_mode: lqr
sim: {{net_weight: 0.315, initial_height: 0.003}}
observer: {{external_force_topic: /evie/truth}}
setpoints: [{{time: 0.0, height: 0.003}}]
pushes: {pushes}
"""
PUSH_AT_2S = "[{time: 2.0, force: -5.0, duration: 0.1}]"


def test_in_process_stack_closes_the_loop_and_holds_the_setpoint_through_a_push(tmp_path):
    scenario = load_scenario(_scenario(tmp_path, CLOSED_LOOP.format(
        duration=8.0, mode="lockstep", process="single", pushes=PUSH_AT_2S)))
    result = run(scenario, tmp_path, progress=False)
    bag = read_arrays(result.bag, ["/evie/truth", "/evie/pump_cmd", "/evie/estimate"])
    truth, pump = bag["/evie/truth"], bag["/evie/pump_cmd"]
    t, h = truth.time(), truth["height"]
    # Lockstep: every sample recorded once, and one command of the law per sample, from the
    # first (the observer estimates a sample as soon as it arrives: no watchdog starts the
    # loop, and none of its safe commands lands in the bag).
    steps = np.arange(801) * 10_000_000
    np.testing.assert_array_equal(truth.stamp_ns, steps)
    np.testing.assert_array_equal(pump.stamp_ns, steps)
    assert np.all(np.isfinite(pump["voltage"]))
    assert np.all(pump["height_setpoint"] == 0.003)
    # Holds 3 mm before the push, is pressed into contact by it, and returns after it.
    before = h[(t > 1.0) & (t < 2.0)]
    assert np.max(np.abs(before - 0.003)) < 1e-4
    assert h[(t > 2.0) & (t < 2.3)].min() < 5e-4
    after = h[t > 6.0]
    assert np.max(np.abs(after - 0.003)) < 1e-4
    assert h.max() < 0.01  # never near the unstable equilibrium (27 mm at this weight)


@pytest.mark.solo
@pytest.mark.slow  # 8 s of realtime
def test_the_mpc_holds_the_realtime_loop_at_100_hz(tmp_path):
    """controller_mode mpc in the realtime stack (one process, the default 4 ms budget): a
    command for nearly every sample, the 3 mm setpoint held before the push and regained
    after it, and the solves (or, when a loaded machine makes one late, the shifted plan)
    counted in /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    from evie_bag import BagReader

    text = CLOSED_LOOP.format(duration=8.0, mode="realtime", process="single",
                              pushes=PUSH_AT_2S).replace("controller_mode: lqr",
                                                         "controller_mode: mpc")
    result = run(load_scenario(_scenario(tmp_path, text)), tmp_path, progress=False)
    bag = read_arrays(result.bag, ["/evie/truth", "/evie/pump_cmd"])
    truth, pump = bag["/evie/truth"], bag["/evie/pump_cmd"]
    t, h = truth.time(), truth["height"]
    assert len(truth) >= 0.9 * 800
    law_commands = np.isfinite(pump["height_setpoint"])  # not the watchdog's
    assert law_commands.sum() >= 0.9 * len(truth)
    assert np.max(np.abs(h[(t > 1.0) & (t < 2.0)] - 0.003)) < 1.5e-4
    assert h[(t > 2.0) & (t < 2.3)].min() < 5e-4  # pressed into contact by the push
    assert np.max(np.abs(h[t > 6.0] - 0.003)) < 2e-4
    values = {}
    for msg in BagReader(str(result.bag)).messages(["/diagnostics"]):
        for st in deserialize_message(msg.data, DiagnosticArray).status:
            if st.name == "evie_controller: control":
                values = {kv.key: kv.value for kv in st.values}
    solved, shifted, lqr = (int(values[f"mpc_{k}"]) for k in ("solved", "shifted", "lqr"))
    assert values["mode"] == "mpc" and solved >= 0.9 * (solved + shifted + lqr) > 500


def test_a_failed_configure_stops_the_run_with_the_node_and_its_reason(tmp_path):
    # The observer and the controller start unconfigured; the stack's configure of the
    # observer fails on a model file that is not there: the node says why on /diagnostics.
    text = CLOSED_LOOP.format(duration=2.0, mode="lockstep", process="single", pushes="[]")
    text = text.replace("model_file: default", f"model_file: {tmp_path / 'nope.yaml'}")
    with pytest.raises(StackError, match=r"^evie_observer: configure failed: model file "
                                         r".*nope.yaml does not exist$"):
        run(load_scenario(_scenario(tmp_path, text)), tmp_path, progress=False)


@pytest.mark.slow  # starts the nodes as processes (10 to 30 s)
def test_multi_process_stack_reports_the_transition_that_failed_in_one_line(tmp_path,
                                                                           ros_domain):
    # safe_voltage 15 V is inside its declared range (so the scenario loads) but beyond its
    # safety limit on the model: the controller's configure refuses it, after the
    # observer's succeeded.
    domain = str(ros_domain)
    text = CLOSED_LOOP.format(duration=2.0, mode="lockstep", process="multi", pushes="[]")
    text += "controller: {safe_voltage: 15.0}\n"
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    res = subprocess.run([sys.executable, str(stack), str(_scenario(tmp_path, text)), "-o",
                          str(tmp_path), "--domain-id", domain], capture_output=True,
                         text=True, timeout=120)
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("stack: error:")]
    assert res.returncode == 1 and len(errors) == 1, res.stderr
    assert errors[0].startswith("stack: error: evie_controller: configure failed: "
                                "safe_voltage = 15 is outside its safe range"), errors[0]
    deadline = time.monotonic() + 10.0
    while _node_processes(domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _node_processes(domain) == []


@pytest.mark.slow  # starts the nodes as processes (15 to 30 s)
def test_multi_process_lockstep_run_records_every_sample_once_from_the_start(tmp_path):
    # The simulator process starts only once the recorder and the loop's nodes have matched
    # its endpoints, and stops at the end; nothing is re-published, and no wall-clock
    # timeout answers a sample.
    scenario = load_scenario(_scenario(tmp_path, CLOSED_LOOP.format(
        duration=4.0, mode="lockstep", process="multi", pushes=PUSH_AT_2S)))
    result = run(scenario, tmp_path, progress=False)
    bag = read_arrays(result.bag, ["/evie/truth", "/evie/state", "/evie/estimate",
                                   "/evie/pump_cmd"])
    assert bag.complete, bag.report.line()
    steps = np.arange(401) * 10_000_000  # t = 0 .. 4 s: the simulator stops at the end
    # Each sample exactly once on every topic, and one command per sample, the law's: the
    # loop was closed through the observer from the first sample on.
    for topic in ("/evie/truth", "/evie/state", "/evie/estimate", "/evie/pump_cmd"):
        np.testing.assert_array_equal(bag[topic].stamp_ns, steps, err_msg=topic)
    pump = bag["/evie/pump_cmd"]
    assert np.all(pump["height_setpoint"] == 0.003)
    h = bag["/evie/truth"]["height"]
    assert np.max(np.abs(h[100:200] - 0.003)) < 1e-4  # holds 3 mm (1 to 2 s)


@pytest.mark.solo
@pytest.mark.slow  # starts the nodes as processes (15 to 30 s)
def test_multi_process_stack_stops_on_sigterm_with_a_readable_bag(tmp_path, ros_domain):
    domain = str(ros_domain)
    scenario = _scenario(tmp_path, CLOSED_LOOP.format(duration=120.0, mode="realtime",
                                                      process="multi", pushes="[]"))
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    proc = subprocess.Popen([sys.executable, str(stack), str(scenario), "-o", str(tmp_path),
                             "--domain-id", domain], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    started = time.monotonic()
    bag_path = tmp_path / "loop.mcap"
    try:
        deadline = time.monotonic() + 60.0
        while not bag_path.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert bag_path.exists(), "the stack did not start recording"
        while len(_node_processes(domain)) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(_node_processes(domain)) == 3  # sim, observer, controller: a process each
        # Let it run until the bag's closed chunks hold 8 s of simulation (the processes may
        # take seconds to start on a loaded machine: wait on the bag, not on the clock).
        while _recorded_span(bag_path) < 8.0 and time.monotonic() < deadline + 60.0:
            assert proc.poll() is None, "the stack stopped by itself"
            time.sleep(0.5)
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output
    deadline = time.monotonic() + 10.0
    while _node_processes(domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _node_processes(domain) == [], "stray node processes after the stack stopped"
    bag = read_arrays(bag_path, ["/evie/truth", "/evie/pump_cmd", "/evie/estimate"])
    assert bag.complete, bag.report.line()
    truth = bag["/evie/truth"]
    span = (truth.stamp_ns[-1] - truth.stamp_ns[0]) * 1e-9
    # At least the 8 s waited for; realtime falls behind the wall clock under load, never
    # ahead of it.
    assert 8.0 <= span < signalled - started
    assert len(truth) == pytest.approx(span * 100, rel=0.02)  # no sample lost in the bag
    # The loop was closed across processes: estimates and commands flowed all along. (In
    # realtime across processes the observer's sim-time timer fires once when two /clock
    # ticks arrive together, so a loaded machine skips some ticks: 86 % seen at load 5.)
    assert len(bag["/evie/estimate"]) > 0.75 * len(truth)
    assert len(bag["/evie/pump_cmd"]) > 0.75 * len(truth)
    # Held 3 mm once it had settled from its start. The second half of the run: under load
    # the realtime loop skips ticks and settles later (still 0.24 mm off 2 s in, seen at load 4).
    h = truth["height"][truth.time() > truth.time()[0] + span / 2]
    assert np.max(np.abs(h - 0.003)) < 2e-4


def _recorded_span(bag_path: Path) -> float:
    """Seconds of /evie/truth in the closed chunks of a bag still being written."""
    try:
        truth = read_arrays(bag_path, ["/evie/truth"])["/evie/truth"]
    except BagError:  # nothing readable yet (no chunk closed, no topic yet)
        return 0.0
    return (truth.stamp_ns[-1] - truth.stamp_ns[0]) * 1e-9 if len(truth) else 0.0


@pytest.mark.slow  # starts the nodes as processes (15 to 30 s)
def test_the_node_processes_die_with_a_killed_stack(tmp_path, ros_domain):
    """SIGKILL leaves the stack no chance to stop its children: they go with it anyway."""
    domain = str(ros_domain)
    scenario = _scenario(tmp_path, CLOSED_LOOP.format(duration=120.0, mode="realtime",
                                                      process="multi", pushes="[]"))
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    proc = subprocess.Popen([sys.executable, str(stack), str(scenario), "-o", str(tmp_path),
                             "--domain-id", domain], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while len(_node_processes(domain)) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, "the stack stopped by itself"
            time.sleep(0.1)
        assert len(_node_processes(domain)) == 3
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 10.0
    while _node_processes(domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    strays = _node_processes(domain)
    for pid in strays:  # leave nothing behind for the next test, even on failure
        os.kill(pid, signal.SIGKILL)
    assert strays == [], "node processes outlived the killed stack"


def _policy() -> dict[str, dict[str, set[str]]]:
    """evie_bringup's SROS2 policy: per enclave, the topics it may publish and subscribe to
    and the services it may serve (reply) and call (request)."""
    import xml.etree.ElementTree as ElementTree

    path = Path(get_package_share_directory("evie_bringup")) / "security/evie.policy.xml"
    out = {}
    for enclave in ElementTree.parse(path).getroot().iter("enclave"):
        rules = {"publish": set(), "subscribe": set(), "reply": set(), "request": set()}
        for group in enclave.iter():
            for kind in rules:
                if group.get(kind) == "ALLOW":
                    rules[kind] |= {e.text for e in group}
        out[enclave.get("path")] = rules
    return out


def test_the_security_policy_lets_one_node_publish_each_loop_input():
    policy = _policy()
    assert {e for e, r in policy.items() if "/evie/pump_cmd" in r["publish"]} == \
        {"/evie_controller"}
    assert {e for e, r in policy.items() if "/evie/state" in r["publish"]} == {"/evie_sim"}
    assert {e for e, r in policy.items() if "/evie/estimate" in r["publish"]} == \
        {"/evie_observer"}
    assert {e for e, r in policy.items() if "/evie_sim/apply_force" in r["request"]} == \
        {"/evie_stack"}
    assert set(policy) == {"/evie_sim", "/evie_observer", "/evie_controller", "/evie_stack",
                           "/evie_live"}


@pytest.mark.slow  # starts the nodes as processes (15 to 30 s)
def test_the_node_processes_get_the_ros_security_environment_and_an_enclave_each(
        tmp_path, ros_domain, ros_context, spin_until):
    """SROS2 (docs/security.md) needs every node process to see the keystore, the switch and
    the strategy the stack was started with, and its own enclave: read from what the
    started processes actually got (/proc/PID/environ and cmdline), security left off (the
    wheels' Fast DDS has no security plugins). And every topic and service the running
    nodes use is allowed in their enclave by the shipped policy (Enforce would refuse the
    rest)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    domain = str(ros_domain)
    scenario = _scenario(tmp_path, CLOSED_LOOP.format(duration=120.0, mode="realtime",
                                                      process="multi", pushes=PUSH_AT_2S))
    security = {"ROS_SECURITY_KEYSTORE": str(tmp_path / "keystore"),
                "ROS_SECURITY_ENABLE": "false", "ROS_SECURITY_STRATEGY": "Enforce"}
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    proc = subprocess.Popen([sys.executable, str(stack), str(scenario), "-o", str(tmp_path),
                             "--domain-id", domain], env={**os.environ, **security},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    probe = Node("security_probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(probe)
    got, used = {}, {}
    enclave_of = {"evie_sim": "/evie_sim", "evie_observer": "/evie_observer",
                  "evie_controller": "/evie_controller", "evie_director": "/evie_stack",
                  "evie_recorder": "/evie_stack"}
    try:
        deadline = time.monotonic() + 60.0
        while len(_node_processes(domain)) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, "the stack stopped by itself"
            time.sleep(0.1)
        for pid in _node_processes(domain):
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
            environ = dict(item.split("=", 1) for item in Path(f"/proc/{pid}/environ")
                           .read_bytes().decode(errors="replace").split("\0") if "=" in item)
            exe = next(a for a in argv if any(a.endswith(e) for e in NODE_EXECUTABLES))
            got[Path(exe).name] = (argv[argv.index("--enclave") + 1],
                                   {k: environ.get(k) for k in security})
        # the loop running: what each node publishes, subscribes to, serves and calls
        assert spin_until(executor, lambda: set(enclave_of) <= set(probe.get_node_names())
                          and len(probe.get_publisher_names_and_types_by_node(
                              "evie_controller", "/")) >= 3, 30.0)
        for node in enclave_of:
            used[node] = {
                "publish": probe.get_publisher_names_and_types_by_node(node, "/"),
                "subscribe": probe.get_subscriber_names_and_types_by_node(node, "/"),
                "reply": probe.get_service_names_and_types_by_node(node, "/"),
                "request": probe.get_client_names_and_types_by_node(node, "/")}
    finally:
        executor.shutdown()
        probe.destroy_node()
        stop_process(proc)
    assert got == {"sim_node": ("/evie_sim", security),
                   "observer_node": ("/evie_observer", security),
                   "controller_node": ("/evie_controller", security)}
    policy = _policy()
    for node, kinds in used.items():
        for kind, names in kinds.items():
            missing = {name for name, _ in names} - policy[enclave_of[node]][kind]
            assert not missing, (node, kind, missing)
    assert {n for n, _ in used["evie_controller"]["publish"]} >= {"/evie/pump_cmd"}
