"""The estimation targets on the ROS-free cores, on fixed seeds (the benchmark's data).

The shipped excitation scenario (``evie_bringup/scenarios/excitation.yaml``) is run by the
simulator core; ``identify`` fits every form on its first 75 %. The dictionary form's
observer, fed the measured height and velocity (the simulator's sensor noise), must reach
Fg >= 97 %, Fd >= 70 % on the held-out 25 %, and, on the shipped closed-loop scenario
(``scenarios/closed_loop.yaml``, which the identification never saw: the LQR on the same
model holds 3 mm through a 5 N push into the surface, a push away, setpoint steps and a
buoyancy change) Fg >= 95 %, Fd >= 78 %. ``benchmarks/bench_observer_forms.py`` prints the
same figures with every form and the references side by side.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evie_estimator.observers.factory import make_observer
from evie_estimator.observers.gains import HEIGHT_SIGMA, VELOCITY_SIGMA, ObserverConfig
from evie_model.lifted import OUTPUTS
from evie_model.linsys import nrmse_fit

SCENARIOS = Path(__file__).resolve().parents[1] / "ros2_ws" / "src" / "evie_bringup" / \
    "scenarios"
DT = 0.01


@pytest.fixture(scope="module")
def excitation():
    from evaluation import scenario_excitation

    from evie_bringup.runners.scenario import excitation_voltage, load_scenario
    from evie_estimator.identification.pipeline import identify
    from evie_estimator.identification.records import records_from_arrays, split_holdout

    sc = load_scenario(SCENARIOS / "excitation.yaml")
    run = scenario_excitation(sc, excitation_voltage(sc), DT)
    y = np.column_stack([run[name] for name in OUTPUTS])
    meas_all = np.column_stack([run["meas_height"], run["meas_velocity"]])
    recs = records_from_arrays(run["t"], run["voltage"], run["external_force"], y,
                               measured=meas_all)
    # identify's defaults on the first 75 % (bench_observer_forms.py); the rest unseen
    (est,), (val,) = split_holdout(recs, 0.25)
    ident = identify([est], dt=DT)
    first = len(run["t"]) - len(est) - len(val)
    meas = np.column_stack([run["meas_height"], run["meas_velocity"]])[first + len(est):]
    return ident, val, meas


@pytest.fixture(scope="module")
def closed_loop(excitation):
    from evaluation import run_scenario

    from evie_bringup.runners.scenario import load_scenario

    ident, _, _ = excitation
    run, params = run_scenario(load_scenario(SCENARIOS / "closed_loop.yaml"), ident.model)
    y = np.column_stack([run.height, run.velocity, run.ground_force, run.drag_force])
    u = np.column_stack([params.k_thrust * run.sample_voltage**2, run.external])
    return run, y, u


def _fit(y: np.ndarray, X: np.ndarray) -> tuple[float, float]:
    fg, fd = nrmse_fit(y[:, 2:4], X[:, 2:4])
    return float(fg), float(fd)


@pytest.mark.slow
class TestTargets:
    def test_the_default_form_is_the_dictionary(self, excitation):
        ident, _, _ = excitation
        assert ident.form == "dictionary" and ident.model.method == "edmdc"

    def test_excitation_held_out_with_sensor_noise(self, excitation):
        ident, val, meas = excitation
        fg, fd = _fit(val.y, make_observer(ident.model).run(meas, val.u)[0])
        assert fg >= 97.0 and fd >= 70.0, (fg, fd)  # measured 97.4 / 79.2
        # the lifted N4SID form on the same samples, for scale (measured 67 / 36)
        fg4, fd4 = _fit(val.y, make_observer(ident.exact_model).run(meas, val.u)[0])
        assert fg > fg4 + 20.0 and fd > fd4 + 20.0

    def test_closed_loop_scenario_never_seen_with_sensor_noise(self, closed_loop):
        run, y, _ = closed_loop
        fg, fd = _fit(y, run.estimate)
        assert fg >= 95.0 and fd >= 78.0, (fg, fd)  # measured 96.4 / 86.2
        assert np.sqrt(np.mean(run.error()[run.t >= 1.0] ** 2)) < 1e-3  # it held the height

    def test_true_height_and_velocity_into_an_observer_designed_for_them(self, excitation,
                                                                          closed_loop):
        # The true-h, w targets, with the observer designed for a sensor ten times
        # better than the simulator's (designed for the simulator's own noise and fed true
        # h, w it reaches Fd 79 % / 87 %: the benchmark's "true" rows).
        ident, val, _ = excitation
        run, y, u = closed_loop
        cfg = ObserverConfig(height_sigma=0.1 * HEIGHT_SIGMA,
                             velocity_sigma=0.1 * VELOCITY_SIGMA)
        _, fd_exc = _fit(val.y, make_observer(ident.model, cfg).run(val.y[:, :2], val.u)[0])
        _, fd_cl = _fit(y, make_observer(ident.model, cfg).run(y[:, :2], u)[0])
        assert fd_exc >= 85.0 and fd_cl >= 90.0, (fd_exc, fd_cl)  # measured 96.4 / 96.9
