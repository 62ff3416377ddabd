"""The gap sensor's faults through the real nodes: a lockstep stack run with spikes, dropouts
and a stuck reading, the observer's counts in /diagnostics, the faults in the bag's
/evie/truth and in its report, no escape; and a bad fault parameter refused at start."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message

from evie_bag import BagReader, read_arrays
from evie_bringup.analysis.report import write_report
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run
from evie_msgs.msg import SimTruth

SCENARIO = """
name: faults
duration: 3.0
mode: lockstep
rate_hz: 100.0
seed: 5
model_file: default
controller_mode: lqr
sim: {net_weight: 0.315, initial_height: 0.003}
observer: {external_force_topic: evie/truth}
setpoints: [{time: 0.0, height: 0.003}]
pushes: [{time: 1.0, force: -3.0, duration: 0.05}]
sensor_faults:
  spike_rate: 0.01
  spike_size: 0.005
  dropout_rate: 2.0
  dropout_length: 0.05
  stuck: [{time: 2.0, duration: 0.2}]
"""


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    path = tmp / "faults.yaml"
    path.write_text(SCENARIO)
    return run(load_scenario(path), tmp, progress=False).bag, tmp


def _observer_diagnostics(bag: Path) -> dict[str, str]:
    """The observer's last /diagnostics values in the bag (the stack records a final one)."""
    values: dict[str, str] = {}
    for msg in BagReader(str(bag)).messages(["/diagnostics"]):
        for status in deserialize_message(msg.data, DiagnosticArray).status:
            if status.name.startswith("evie_observer"):
                values = {kv.key: kv.value for kv in status.values}
    return values


def test_the_observer_counts_each_fault_in_diagnostics_and_the_loop_holds(faulty_run):
    bag, _ = faulty_run
    truth = read_arrays(bag, ["/evie/truth"])["/evie/truth"]
    bits = truth["sensor_fault"].astype(int)
    h = truth["height"]
    assert len(truth) == 301
    diag = _observer_diagnostics(bag)
    # every no-echo sample was taken as a missing sample, none as a bad input
    dropped = int(np.count_nonzero(bits & SimTruth.SENSOR_DROPOUT))
    assert dropped > 5 and int(diag["no_echo"]) == dropped
    assert int(diag["state_dropped_non_finite"]) == 0
    # the stuck reading (20 samples, some without an echo): the third repeat on predicted
    heights = read_arrays(bag, ["/evie/state"])["/evie/state"]["height"]
    heights = heights[np.isfinite(heights)]
    repeats = np.count_nonzero((heights[2:] == heights[1:-1]) & (heights[1:-1] == heights[:-2]))
    assert 10 <= repeats == int(diag["stuck_rejected"]) <= 18
    # a fifth of the samples carry a spike: most are judged spikes, their heights kept
    spiked = int(np.count_nonzero(bits & SimTruth.SENSOR_SPIKE))
    assert int(diag["spikes_rejected"]) >= 0.6 * spiked > 20
    assert int(diag["heights_kept"]) >= 0.5 * int(diag["spikes_rejected"])
    # the loop held: no escape, back to the setpoint after the push
    assert h.max() < 6e-3 and np.abs(h[truth.time() > 2.6] - 3e-3).max() < 0.6e-3


def test_the_report_shows_the_faults_of_the_truth(faulty_run, tmp_path):
    bag, _ = faulty_run
    metrics, paths = write_report(bag, tmp_path / "report")
    bits = read_arrays(bag, ["/evie/truth"])["/evie/truth"]["sensor_fault"].astype(int)
    assert metrics.sensor_faults["spike"] == np.count_nonzero(bits & SimTruth.SENSOR_SPIKE)
    assert metrics.sensor_faults["stuck"] > 0 and metrics.sensor_faults["bias"] == 0
    assert 4e-4 < metrics.measured_error_max < 6e-3  # a 5 mm spike
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert f"spike {metrics.sensor_faults['spike']}" in summary


def test_a_bad_fault_parameter_stops_the_simulator_in_one_line():
    # (the check across values, one length per stuck time, is the core's: test_sensor_faults)
    proc = subprocess.run([sys.executable, "-m", "evie_sim_node.sim_node", "--ros-args", "-p",
                           "sensor_stuck_times:=[1.0,2.0]"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "sensor_stuck_lengths: needs one length per stuck time" in lines[0]
