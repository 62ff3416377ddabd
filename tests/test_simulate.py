"""`simulate`: scenarios through the ROS-free cores, against the lockstep stack."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix

from evie_bag import read_arrays
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.simulate import simulate_to_bag
from evie_bringup.runners.stack import run

# Pushes that start and end inside steps, away from and toward the surface, and a buoyancy
# change: everything that has to land on the same instants in both runs.
EXCITATION = """
name: ex
duration: 12.0
mode: lockstep
rate_hz: 100.0
process: single
seed: 3
controller_mode: excitation
excitation: {voltage: [9.0, 15.0], hold: [0.4, 2.5], dither: 0.15, seed: 5}
sim: {net_weight: 0.315, initial_height: 0.0027}
pushes:
  - {time: 2.0031, force: -2.8, duration: 0.078}
  - {time: 5.853, force: 2.1, duration: 0.0213}
  - {time: 8.5, force: -1.7, duration: 0.137}
buoyancy_changes: [{time: 10.0, delta: 0.02}]
"""

CLOSED_LOOP = """
name: loop
duration: 6.0
mode: lockstep
rate_hz: 100.0
process: single
seed: 5
model_file: default
controller_mode: lqr
sim: {net_weight: 0.315, initial_height: 0.003}
observer: {external_force_topic: /evie/truth}
setpoints: [{time: 0.0, height: 0.003}, {time: 4.0, height: 0.0025}]
pushes: [{time: 1.0, force: -5.0, duration: 0.1}]
"""


def _scenario(tmp_path: Path, text: str):
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    return load_scenario(path)


@pytest.fixture(scope="module")
def excitation_bags(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ex")
    scenario = _scenario(tmp, EXCITATION)
    stack = run(scenario, tmp / "stack", progress=False).bag
    offline = tmp / "offline" / "ex.mcap"
    offline.parent.mkdir()
    simulate_to_bag(scenario, offline, progress=False)
    return stack, offline


def test_open_loop_truth_is_identical_to_the_lockstep_stack(excitation_bags):
    stack, offline = (read_arrays(b) for b in excitation_bags)
    for topic in ("/evie/truth", "/evie/state", "/evie/pump_cmd"):
        a, b = stack[topic], offline[topic]
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns, err_msg=topic)
        assert len(a) == 1201, topic
    truth_a, truth_b = stack["/evie/truth"], offline["/evie/truth"]
    for field in ("height", "velocity", "ground_force", "drag_force", "jet_force",
                  "external_force", "contact_force", "net_weight", "pump_voltage"):
        np.testing.assert_allclose(truth_b[field], truth_a[field], rtol=0, atol=1e-9,
                                   err_msg=field)
    # the pushes' exact impulse, and the buoyancy step, are in both
    applied = -2.8 * 0.078 + 2.1 * 0.0213 - 1.7 * 0.137 - 0.02 * 2.0
    assert np.sum(truth_b["external_force"]) * 0.01 == pytest.approx(applied, abs=1e-9)


def test_identify_builds_the_same_model_from_either_bag(excitation_bags):
    from evie_estimator.identification.pipeline import identify
    from evie_estimator.identification.records import read_bag

    a, b = (identify(read_bag(bag)) for bag in excitation_bags)
    for name in ("A", "B", "C", "D", "Al", "Bl"):  # the lifted N4SID model
        np.testing.assert_allclose(getattr(b.exact_model, name), getattr(a.exact_model, name),
                                   rtol=0, atol=1e-9, err_msg=name)
    for name in ("Al", "Bl", "D", "E", "x0", "Q"):  # the dictionary-lifted one (the default)
        np.testing.assert_allclose(getattr(b.model, name), getattr(a.model, name), rtol=0,
                                   atol=1e-9, err_msg=f"dictionary {name}")


@pytest.mark.slow
def test_closed_loop_agrees_with_the_stack(tmp_path):
    scenario = _scenario(tmp_path, CLOSED_LOOP)
    stack = read_arrays(run(scenario, tmp_path / "stack", progress=False).bag)
    path = tmp_path / "loop.mcap"
    result = simulate_to_bag(scenario, path, progress=False)
    offline = read_arrays(path)
    assert result.steps == 600 and result.messages["/evie/estimate"] == 601
    for topic in ("/evie/truth", "/evie/state", "/evie/estimate", "/evie/pump_cmd"):
        np.testing.assert_array_equal(offline[topic].stamp_ns, stack[topic].stamp_ns,
                                      err_msg=topic)
    # to the sensor-noise level (in one process the director sets the setpoint at the same
    # sample as simulate does, and the runs are the same to the last bit)
    dh = np.abs(offline["/evie/truth"]["height"] - stack["/evie/truth"]["height"])
    assert dh.max() < 5e-5
    setpoint = offline["/evie/pump_cmd"]["height_setpoint"]
    t = offline["/evie/pump_cmd"].time()
    assert np.all(setpoint[t < 4.0] == 0.003) and np.all(setpoint[t >= 4.0] == 0.0025)


def _simulate(*args: str) -> subprocess.CompletedProcess:
    exe = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/simulate"
    return subprocess.run([sys.executable, str(exe), *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("edit, message", [
    (("seed: 3", "seed: 3\nwind: 2.0"), "wind"),
    (("duration: 12.0", "duration: -1.0"), "duration"),
    (("net_weight: 0.315", "net_weight: 1.0e+9"), "sim.net_weight must be in [-100, 100]"),
    (("net_weight: 0.315", "net_weight: heavy"), "sim.net_weight must be a float"),
    (("seed: 5}", "seed: 5}\nobserver: {gain: magic}"), "observer.gain must be one of"),
])
@pytest.mark.slow
def test_a_scenario_it_cannot_run_gets_the_stacks_one_line_and_no_bag(tmp_path, edit,
                                                                      message):
    path = tmp_path / "bad.yaml"
    path.write_text(EXCITATION.replace(*edit))
    out = tmp_path / "out"
    res = _simulate(str(path), "-o", str(out), "--quiet")
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert lines[0].startswith("simulate: error: ") and message in lines[0]
    assert not out.exists() or list(out.iterdir()) == []
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    ref = subprocess.run([sys.executable, str(stack), str(path), "-o", str(tmp_path / "s")],
                         capture_output=True, text=True, timeout=120)
    ref_lines = [ln for ln in ref.stderr.splitlines() if ln.strip()]
    assert ref.returncode == 1
    assert ref_lines[-1].removeprefix("stack: error: ") == lines[0].removeprefix(
        "simulate: error: ")


@pytest.mark.slow
def test_command_line_run_and_progress(tmp_path):
    path = tmp_path / "ex.yaml"
    path.write_text(EXCITATION.replace("duration: 12.0", "duration: 2.0").split("pushes:")[0])
    res = _simulate(str(path), "-o", str(tmp_path / "out"))
    assert res.returncode == 0, res.stderr
    assert "x real time" in res.stdout
    bag = read_arrays(tmp_path / "out" / "ex.mcap")
    assert bag.complete and len(bag["/evie/truth"]) == 201
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ex.mcap"]


_WITHOUT_ROS = """
import sys
from evie_bringup.runners.offline import run_offline
from evie_bringup.runners.scenario import load_scenario
scenario = load_scenario(sys.argv[1])
topics = set()
result = run_offline(scenario, lambda topic, msg, t_ns: topics.add(topic), progress=False)
print(sorted(topics))
print("rclpy" in sys.modules, "rclpy.node" in sys.modules)
"""


def test_simulate_runs_the_closed_loop_without_rclpy():
    """The offline run builds every topic's messages (the three cores' own builders) and
    never imports rclpy: it used to pull it in through the observer's and controller's
    node modules."""
    scenario = Path(get_package_prefix("evie_bringup")) / \
        "share/evie_bringup/scenarios/closed_loop.yaml"
    out = subprocess.run([sys.executable, "-c", _WITHOUT_ROS, str(scenario)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    topics, modules = out.strip().splitlines()[-2:]
    assert "/evie/estimate" in topics and "/evie/pump_cmd" in topics
    assert modules == "False False"


@pytest.mark.slow
def test_the_mpc_law_runs_the_stacks_loop_and_the_offline_one_alike(tmp_path):
    """controller_mode mpc through the real nodes (one process, lockstep) and through
    simulate: the same commands to the sensor-noise level, the push recovered, every command
    the QP's or the shifted plan's (no LQR fallback), counted in the controller's
    /diagnostics. The observer takes the truth's external force (the scenario's
    external_force_topic), which each estimate carries to the MPC as a measured
    disturbance."""
    # a time budget no loaded machine misses: a late solve's fallback would differ by run
    scenario = _scenario(tmp_path, CLOSED_LOOP.replace(
        "controller_mode: lqr", "controller_mode: mpc\ncontroller: {mpc.time_budget: 0.5}"))
    bag = run(scenario, tmp_path / "stack", progress=False).bag
    stack = read_arrays(bag)
    path = tmp_path / "loop.mcap"
    simulate_to_bag(scenario, path, progress=False)
    offline = read_arrays(path)
    h = stack["/evie/truth"]["height"]
    t = stack["/evie/truth"].time()
    assert np.all(np.abs(h[(t > 3.0) & (t < 4.0)] - 0.003) < 1e-4)  # recovered, settled
    dh = np.abs(offline["/evie/truth"]["height"] - h)
    assert dh.max() < 5e-5
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    from evie_bag import BagReader

    values = {}
    for msg in BagReader(str(bag)).messages(["/diagnostics"]):
        for st in deserialize_message(msg.data, DiagnosticArray).status:
            if st.name == "evie_controller: control":
                values = {kv.key: kv.value for kv in st.values}
    assert values["mode"] == "mpc" and int(values["mpc_solved"]) > 0
    assert int(values["mpc_measured"]) == int(values["mpc_solved"]) + int(
        values["mpc_shifted"]) + int(values["mpc_lqr"])  # every step had the force
    est, truth = stack["/evie/estimate"], stack["/evie/truth"]
    f_est = dict(zip(est.time().round(3), est["external_force"], strict=True))
    pushed = [(tt, f) for tt, f in zip(t.round(3), truth["external_force"], strict=True)
              if f != 0.0]
    assert len(pushed) >= 5 and all(f_est[tt] == pytest.approx(f) for tt, f in pushed)
    # a rare solve that ends inaccurate or late takes the previous plan's next move (its
    # job, counted); none fell back to the LQR
    assert values["mpc_lqr"] == "0" and int(values["mpc_shifted"]) <= 2


#: W_net / T(12 V) of the paper's four Fig. 10 behaviours (docs/design.md): at T = 0.35 N.
FIG10_WEIGHTS = {0.25: 0.0875, 0.5: 0.175, 0.9: 0.315, 1.6: 0.56}


@pytest.mark.parametrize("sim", [f"{{net_weight: {w}}}" for w in FIG10_WEIGHTS.values()]
                         + ["{roughness: 0.5}"],
                         ids=[f"beta{b}" for b in FIG10_WEIGHTS] + ["rough"])
def test_every_fig10_weight_and_a_rough_surface_run_with_the_default_fallbacks(tmp_path,
                                                                             sim):
    """No fallback voltage set: the simulator derives its own from the plant, the controller
    its own from the model; neither refuses (round two refused 0.175 N and roughness 0.5)."""
    text = CLOSED_LOOP.replace("duration: 6.0", "duration: 1.0").replace(
        "sim: {net_weight: 0.315, initial_height: 0.003}", f"sim: {sim}").replace(
        "pushes: [{time: 1.0, force: -5.0, duration: 0.1}]", "pushes: []").replace(
        ", {time: 4.0, height: 0.0025}", "")
    bag = tmp_path / "run.mcap"
    simulate_to_bag(_scenario(tmp_path, text), bag, progress=False)
    arrays = read_arrays(bag)
    assert len(arrays["/evie/truth"]) == 101 and len(arrays["/evie/pump_cmd"]) == 101
    assert np.all(np.isfinite(arrays["/evie/truth"]["height"]))
