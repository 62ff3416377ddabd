"""Closed loop without ROS: the simulator's plant core + the observer core + the controller law.

The model is identified in the test from the plant simulator (evaluation:
open-loop excitation like the stack's excitation scenario -> N4SID -> lift, and the
dictionary-lifted model from the same data: every test runs with both), on the stack's
plant: W_net = 0.315 N (beta = 0.9 at 12 V), so 3 mm needs about 12.9 V and a push away can
make the constant-voltage robot escape past the unstable equilibrium (about 23 mm).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from evaluation import identify_from_plant, run_closed_loop, settling_time

from evie_controller.actuator import ActuatorLimits, SetpointRange
from evie_controller.constant import ConstantLaw
from evie_controller.errors import SetpointError
from evie_controller.lqr import LqrLaw, design_lqr
from evie_controller.metadata import usable_setpoints
from evie_controller.pid import PidGains, PidLaw
from evie_controller.plant import LiftedPlant
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import equilibria
from evie_sim_node.disturbances import ExternalForce

W_NET = 0.315
PARAMS = PlantParams(net_weight=W_NET)
H0 = 3.0e-3
BAND = 1.0e-4  # [m] the +/-0.1 mm the loop must hold
RATE = 0.002  # [m/s] the node's default setpoint_rate
LIMITS = ActuatorLimits(k_thrust=PARAMS.k_thrust, v_min=0.0, v_max=15.0, slew_rate=400.0)


@pytest.fixture(scope="module", params=["feedthrough", "dictionary"])
def model(request):
    """The lifted N4SID model and the dictionary-lifted one, same data."""
    return identify_from_plant(PARAMS, duration=60.0, seed=1, form=request.param)


@pytest.fixture(scope="module")
def plant(model):
    return LiftedPlant.from_lifted(model)


@pytest.fixture(scope="module")
def setpoints(model):
    return usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0]


def make_law(mode, plant, setpoints, setpoint=H0):
    if mode == "lqr":
        return LqrLaw(design_lqr(plant), LIMITS, setpoints, setpoint, setpoint_rate=RATE)
    if mode == "pid":
        return PidLaw(plant, PidGains(), LIMITS, setpoints, setpoint, setpoint_rate=RATE)
    return ConstantLaw(plant, LIMITS, setpoints, setpoint)


def push(start, force, duration=0.1):
    ext = ExternalForce()
    ext.add_push(start, duration, force)
    return ext


def unstable_height(voltage):
    """The plant's unstable equilibrium at `voltage` (inf when there is none)."""
    eq = [e.height for e in equilibria(PARAMS, voltage) if not e.stable and not e.in_contact]
    return eq[0] if eq else math.inf


@pytest.mark.parametrize("mode", ["lqr", "pid"])
def test_holds_3_mm(model, plant, setpoints, mode):
    run = run_closed_loop(PARAMS, model, make_law(mode, plant, setpoints), 5.0, seed=11)
    e = run.error()[run.t >= 1.0]
    assert np.max(np.abs(e)) < BAND
    assert abs(np.mean(e)) < 1e-5  # integral action: no offset from model error


@pytest.mark.parametrize("mode", ["lqr", "pid"])
def test_push_toward_surface_returns_within_band(model, plant, setpoints, mode):
    run = run_closed_loop(PARAMS, model, make_law(mode, plant, setpoints), 6.0,
                          external=push(1.0, -5.0), seed=12)
    assert run.height.min() < 0.5e-3  # the push really reaches the film / surface
    ts = settling_time(run.t, run.error(), 1.1, BAND)
    assert ts < 3.0, f"{mode}: back within +/-0.1 mm only {ts:.2f} s after the push"


def test_push_away_escapes_at_constant_voltage_but_not_under_control(model, plant, setpoints):
    # The constant-voltage robot holds the true 3 mm equilibrium voltage of the plant.
    v_hold = math.sqrt(PARAMS.net_weight / (PARAMS.k_thrust * (1.0 + _phi(H0))))
    const = ConstantLaw(plant, LIMITS, setpoints, H0, voltage=v_hold, constant_voltage=v_hold)
    open_loop = run_closed_loop(PARAMS, model, const, 8.0, external=push(1.0, 5.0), seed=13)
    h_unstable = unstable_height(v_hold)
    assert 0.015 < h_unstable < 0.03
    assert open_loop.height[-1] > h_unstable  # escaped and did not come back
    for mode in ("lqr", "pid"):
        run = run_closed_loop(PARAMS, model, make_law(mode, plant, setpoints), 8.0,
                              external=push(1.0, 5.0), seed=13)
        assert run.height.max() > h_unstable  # pushed just as far out ...
        assert settling_time(run.t, run.error(), 1.1, BAND) < 6.0  # ... and brought back


def test_setpoint_steps_across_usable_range(model, plant, setpoints):
    law = make_law("lqr", plant, setpoints)
    usable = [h for h in np.arange(0.2e-3, 8e-3, 0.1e-3) if _accepted(law, h)]
    lo, hi = min(usable), max(usable)
    assert lo < 1.5e-3 and 3.2e-3 < hi < 4.0e-3  # voltage-limited above 3 mm at 15 V
    with pytest.raises(SetpointError, match="no equilibrium within the voltage limits"):
        law.check_setpoint(hi + 0.3e-3)
    steps = [(0.0, H0), (5.0, lo), (10.0, hi), (15.0, 2.0e-3), (20.0, hi)]
    run = run_closed_loop(PARAMS, model, law, 25.0, setpoints=steps[1:], seed=14)
    for (t0, h), (t1, _) in zip(steps, steps[1:] + [(25.0, None)], strict=True):
        seg = (run.t >= t0) & (run.t < t1)
        v_final = run.voltage[seg][-1]
        # never past the unstable equilibrium of the voltage it settles at
        assert run.height[seg].max() < unstable_height(v_final)
        assert abs(run.error()[seg][-50:]).max() < BAND, f"step to {h * 1e3:.2f} mm"
    # and the upward steps do not overshoot by more than the band
    up = (run.t >= 10.0) & (run.t < 15.0)
    assert run.height[up].max() < hi + 2 * BAND


@pytest.mark.parametrize("change", [+0.3, -0.3])
@pytest.mark.parametrize("mode", ["lqr", "pid"])
def test_net_weight_change_without_steady_error(model, plant, setpoints, mode, change):
    ext = ExternalForce()
    ext.add_offset(1.0, -change * W_NET)  # heavier = an extra force toward the surface
    run = run_closed_loop(PARAMS, model, make_law(mode, plant, setpoints), 5.0, external=ext,
                          seed=15)
    tail = run.error()[run.t >= 4.0]
    assert abs(tail.mean()) < 1e-5 and np.abs(tail).max() < BAND
    v_needed = math.sqrt((1 + change) * W_NET / (PARAMS.k_thrust * (1.0 + _phi(H0))))
    assert abs(run.voltage[run.t >= 4.0].mean() - v_needed) < 0.1


def test_constant_voltage_has_steady_error_under_weight_change(model, plant, setpoints):
    ext = ExternalForce()
    ext.add_offset(1.0, -0.3 * W_NET)
    run = run_closed_loop(PARAMS, model, make_law("constant", plant, setpoints), 5.0,
                          external=ext, seed=15)
    assert abs(run.error()[run.t >= 4.0].mean()) > 3 * BAND


def _phi(h):
    from evie_model.plant import Plant

    p = Plant(PARAMS)
    fb = p.forces(np.array([h, 0.0]), np.array([12.0, 0.0]))
    return float(fb.ground / fb.jet)


def _accepted(law, h):
    try:
        law.check_setpoint(h)
    except SetpointError:
        return False
    return True


def test_usable_range_comes_from_the_model(model):
    lo, hi = model.source["operating_region"]["height"]
    rng = usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0]
    assert rng.h_min == max(lo, 0.5e-3) and rng.h_max == hi
    assert isinstance(rng, SetpointRange)


def test_optimum_keeps_the_pump_limits_and_beats_the_pid():
    """benchmarks/optimal_control on a 1.5 s case (a -3 N, 80 ms push at 0.2 s): the
    optimiser's voltages keep the range and the slew, replay on run_closed_loop to its own
    IAE, and beat the PID it started from."""
    from optimal_control import OptimumProblem, Replay, solve_optimum

    model = identify_from_plant(PARAMS, duration=60.0, seed=1)
    law = make_law("pid", LiftedPlant.from_lifted(model),
                   usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0])
    pid = run_closed_loop(PARAMS, model, law, 1.5, external=push(0.2, -3.0, 0.08),
                          x0=(H0, 0.0), seed=21)
    pid_iae = float(np.sum(np.abs(pid.error()[pid.t >= 0.2])) * 0.01)
    v_hold = math.sqrt(PARAMS.net_weight / (PARAMS.k_thrust * (1.0 + _phi(H0))))
    problem = OptimumProblem(PARAMS, push(0.2, -3.0, 0.08), LIMITS, H0, 0.2, 1.5, v_hold)
    res = solve_optimum(problem, {"pid": pid.voltage}, max_iter=12)
    v = res.voltage
    assert v.shape == (151,) and np.all((v >= 0.0) & (v <= 15.0))
    assert np.max(np.abs(np.diff(np.concatenate([[v_hold], v])))) <= 4.0 + 1e-9
    np.testing.assert_allclose(v[:20], v_hold)  # nothing moves before the push
    replay = run_closed_loop(PARAMS, model, Replay(v, H0), 1.5,
                             external=push(0.2, -3.0, 0.08), x0=(H0, 0.0), seed=21)
    np.testing.assert_allclose(replay.voltage, v)
    replay_iae = float(np.sum(np.abs(replay.error()[replay.t >= 0.2])) * 0.01)
    assert replay_iae == pytest.approx(res.iae, rel=1e-9)
    assert res.start == "pid" and res.iae <= res.start_iae
    assert replay_iae < 0.8 * pid_iae, (replay_iae, pid_iae)
