"""Estimates that know when they are wrong, through the real nodes and simulate's cores: the
bands on every estimate, the online model check raising MISMATCH when the robot changes
under the model (scenario plant_changes), and the controller's PID taking over and giving
back (on_model_mismatch), in the lockstep and the realtime stack."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evie_bag import BagReader, read_arrays
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run

MISMATCH = 3  # GroundEffectEstimate.STATUS_MISMATCH

#: The shipped closed loop's robot; from 5 s on its suction is 1.5 times the model's (another
#: hull), and two pushes into the surface show it. The controller's PID takes over.
SCENARIO = """
name: suction
duration: {duration}
mode: {mode}
rate_hz: 100.0
process: single
seed: 7
controller_mode: lqr
sim: {{net_weight: 0.315, initial_height: 0.003}}
observer: {{external_force_topic: evie/truth}}
controller: {{on_model_mismatch: pid, mismatch_hold: {hold}}}
setpoints: [{{time: 0.0, height: 0.003}}]
pushes:
  - {{time: 2.5, force: -3.0, duration: 0.1}}
  - {{time: 6.0, force: -3.0, duration: 0.1}}
  - {{time: 8.0, force: -3.0, duration: 0.1}}
plant_changes: [{{time: {change}, gf_s: 1.5}}]
"""


def _scenario(tmp_path: Path, **kw) -> Path:
    path = tmp_path / "scenario.yaml"
    path.write_text(SCENARIO.format(**kw))
    return path


def _controller_diagnostics(bag: Path) -> dict[str, str]:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    values: dict[str, str] = {}
    for msg in BagReader(str(bag)).messages(["/diagnostics"]):
        for st in deserialize_message(msg.data, DiagnosticArray).status:
            if st.name == "evie_controller: control":
                values = {kv.key: kv.value for kv in st.values}
    return values


def _check(bag: Path, change: float) -> tuple[np.ndarray, np.ndarray]:
    """The estimates' bands are finite throughout; no MISMATCH before the change, some
    after. Returns (estimate times, statuses)."""
    arrays = read_arrays(bag, ["/evie/estimate", "/evie/truth"])
    est = arrays["/evie/estimate"]
    t, status = est.time(origin_ns=arrays.start_ns), est["status"]
    for field in ("height_std", "velocity_std", "ground_force_std", "drag_force_std"):
        assert np.all(np.isfinite(est[field])) and np.all(est[field] > 0), field
    assert not np.any(status[t < change] == MISMATCH)
    assert np.any(status[t >= change] == MISMATCH)
    return t, status


def test_simulate_flags_the_changed_surface_and_its_bands_hold_the_truth_before(tmp_path):
    from evie_bringup.runners.simulate import simulate_to_bag

    bag = tmp_path / "run.mcap"
    simulate_to_bag(load_scenario(_scenario(tmp_path, duration=10.0, mode="lockstep",
                                            hold=3.0, change=5.0)), bag, progress=False)
    t, _ = _check(bag, 5.0)
    arrays = read_arrays(bag, ["/evie/estimate", "/evie/truth"])
    est, truth = arrays["/evie/estimate"], arrays["/evie/truth"]
    _, ti, ei = np.intersect1d(truth.stamp_ns, est.stamp_ns, return_indices=True)
    before = est.time(origin_ns=arrays.start_ns)[ei] < 5.0
    err = est["ground_force"][ei] - truth["ground_force"][ti]
    inside = np.abs(err) <= 2.0 * est["ground_force_std"][ei]
    assert inside[before].mean() > 0.9   # the model fits: the band holds the truth
    assert inside[~before].mean() < 0.5  # another surface: it does not, and MISMATCH says so


@pytest.mark.slow  # 10 s of lockstep through the nodes
def test_the_lockstep_stack_hands_the_pump_to_the_pid_and_back(tmp_path):
    result = run(load_scenario(_scenario(tmp_path, duration=10.0, mode="lockstep",
                                         hold=0.5, change=5.0)), tmp_path, progress=False)
    t, status = _check(result.bag, 5.0)
    values = _controller_diagnostics(result.bag)
    switches, returns = int(values["mismatch_switches"]), int(values["mismatch_returns"])
    assert switches >= 1 and returns >= switches - 1
    assert int(values["mismatch_estimates"]) == int(np.count_nonzero(status == MISMATCH))
    truth = read_arrays(result.bag, ["/evie/truth"])["/evie/truth"]
    assert truth["height"].max() < 0.01  # held on its film throughout


@pytest.mark.slow  # 9 s of realtime
def test_the_realtime_stack_hands_the_pump_to_the_pid(tmp_path):
    result = run(load_scenario(_scenario(tmp_path, duration=9.0, mode="realtime",
                                         hold=30.0, change=5.0)), tmp_path, progress=False)
    _check(result.bag, 5.0)
    values = _controller_diagnostics(result.bag)
    assert int(values["mismatch_switches"]) == 1 and int(values["mismatch_returns"]) == 0
    pump = read_arrays(result.bag, ["/evie/pump_cmd"])["/evie/pump_cmd"]
    assert np.isfinite(pump["height_setpoint"]).mean() > 0.9  # the PID's, not safe commands
