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
from evie_bringup.errors import StackError
from evie_bringup.scenario import load_scenario
from evie_bringup.stack import run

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
    # Requested at the 1.5 s tick, it starts at the next sample and lasts 0.1 s: the samples
    # 1.51 to 1.60 s report it, each for the step that follows it.
    assert pushed.size == 10 and pushed[0] == pytest.approx(1.51, abs=1e-9)
    assert np.all(truth["external_force"][truth["external_force"] != 0] == -3.0)


def test_a_node_that_cannot_start_stops_the_run_with_its_name(tmp_path):
    text = EXCITATION.format(duration=2.0, mode="lockstep", process="single")
    text = text.replace("sim: {net_weight: 0.315", "sim: {mass: -0.3, net_weight: 0.315")
    with pytest.raises(StackError, match="evie_sim could not start"):
        run(load_scenario(_scenario(tmp_path, text)), tmp_path, progress=False)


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
    # Lockstep: one command per sample, every sample recorded.
    assert len(truth) >= 799 and len(pump) >= 799
    assert np.all(np.isfinite(pump["voltage"]))
    # The controller runs before the simulator starts: its watchdog's safe voltage (open loop,
    # NaN setpoint, stamped 0) answers the first sample and so starts the lockstep loop; every
    # command after t = 0 tracks 3 mm, up to the end, where the simulator stops (safe commands
    # stamped 8 s answer no step).
    assert np.isnan(pump["height_setpoint"][0])
    run_cmds = (pump.stamp_ns > 0) & (pump.stamp_ns < 8_000_000_000)
    assert np.all(pump["height_setpoint"][run_cmds] == 0.003)
    # Holds 3 mm before the push, is pressed into contact by it, and returns after it.
    before = h[(t > 1.0) & (t < 2.0)]
    assert np.max(np.abs(before - 0.003)) < 1e-4
    assert h[(t > 2.0) & (t < 2.3)].min() < 5e-4
    after = h[t > 6.0]
    assert np.max(np.abs(after - 0.003)) < 1e-4
    assert h.max() < 0.01  # never near the unstable equilibrium (27 mm at this weight)


def test_multi_process_lockstep_run_records_every_sample_from_the_start(tmp_path):
    # The simulator process starts only once the recorder and the loop's nodes have matched
    # its endpoints, and stops at the end. Before, a 120 s lockstep bag lacked its first 21.8 s
    # (2,182 of 12,000 samples) and the observer its first 0.3 s; in other runs the loop ran on
    # the controller's watchdog for 1.1 s (the observer's subscription matched 3 s late), or
    # took two steps per sample (a watchdog command and the law's both stepped it).
    scenario = load_scenario(_scenario(tmp_path, CLOSED_LOOP.format(
        duration=4.0, mode="lockstep", process="multi", pushes=PUSH_AT_2S)))
    result = run(scenario, tmp_path, progress=False)
    bag = read_arrays(result.bag, ["/evie/truth", "/evie/state", "/evie/estimate",
                                   "/evie/pump_cmd"])
    assert bag.complete, bag.report.line()
    steps = np.arange(401) * 10_000_000  # t = 0 .. 4 s: the simulator stops at the end
    for topic in ("/evie/truth", "/evie/state"):
        np.testing.assert_array_equal(bag[topic].stamp_ns, steps, err_msg=topic)
    # One estimate per sample. The one for t = 0 may be missing: the observer is a process
    # of its own, whose side of the matching the simulator cannot see (seen once in 30 runs
    # on a loaded machine).
    estimates = bag["/evie/estimate"].stamp_ns
    np.testing.assert_array_equal(estimates, steps[len(steps) - len(estimates):])
    assert len(estimates) >= 400
    # The controller's watchdog answers the first sample (the observer's sim-time timer first
    # fires at 0.01 s), and under load may answer one of the next few while the nodes warm
    # up; from 0.1 s on every command is the law's: the loop was closed through the observer.
    pump = bag["/evie/pump_cmd"]
    # (Commands stamped at the end answer no step: the simulator stopped there, and the
    # watchdog sends safe ones once the estimates stop.)
    run_cmds = (pump.stamp_ns >= 100_000_000) & (pump.stamp_ns < steps[-1])
    assert np.all(pump["height_setpoint"][run_cmds] == 0.003)
    h = bag["/evie/truth"]["height"]
    assert np.max(np.abs(h[100:200] - 0.003)) < 1e-4  # holds 3 mm (1 to 2 s)


def test_multi_process_stack_stops_on_sigterm_with_a_readable_bag(tmp_path):
    domain = os.environ["ROS_DOMAIN_ID"]
    scenario = _scenario(tmp_path, CLOSED_LOOP.format(duration=120.0, mode="realtime",
                                                      process="multi", pushes="[]"))
    stack = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/stack"
    proc = subprocess.Popen([sys.executable, str(stack), str(scenario), "-o", str(tmp_path),
                             "--domain-id", domain], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    bag_path = tmp_path / "loop.mcap"
    try:
        deadline = time.monotonic() + 30.0
        while not bag_path.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert bag_path.exists(), "the stack did not start recording"
        while len(_node_processes(domain)) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(_node_processes(domain)) == 3  # sim, observer, controller: a process each
        time.sleep(10.0)  # let it run: realtime, 10 s
        assert proc.poll() is None, "the stack stopped by itself"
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
    # About 10 s of realtime simulation at 100 Hz; a heavily loaded 2-core machine lets the
    # wall-clock timer fall behind (6 s seen at load 6), never ahead.
    assert 5.0 < span < 13.0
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
