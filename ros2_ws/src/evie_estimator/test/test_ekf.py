"""Tests of the physics EKF baseline against the simulator's own plant and scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from evie_estimator.errors import ObserverDesignError
from evie_estimator.observers.ekf import EKFConfig, PhysicsEKF
from evie_estimator.observers.measurement_gate import GateConfig
from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
from evie_model.linsys import nrmse_fit
from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce, Push
from evie_sim_node.open_loop import simulate_scenario

DT = 0.01


@pytest.fixture(scope="module")
def run():
    """Push toward the surface at 0.5 s (-5 N, 0.1 s), a pump step at 1.5 s, 3 s at 100 Hz."""
    ext = ExternalForce([Push(0.5, 0.1, -5.0)])
    r = simulate_scenario(PlantParams(), DT, 3.0, [(0.0, 12.0), (1.5, 11.0)], ext, seed=4)
    r["Y"] = np.column_stack([r["height"], r["velocity"], r["ground_force"], r["drag_force"]])
    r["Ym"] = np.column_stack([r["meas_height"], r["meas_velocity"]])
    # the inputs of each sample: those of the step that led to it (docs/conventions.md)
    r["v_in"], r["f_in"] = r["voltage"], r["external_force"]
    r["push"] = r["external_force"] != 0.0
    return r


class TestPhysics:
    def test_prediction_is_the_simulators_plant(self, run):
        """Open loop, the EKF's RK4 step reproduces the simulator's trajectory and forces."""
        ekf = PhysicsEKF(Plant(PlantParams()), DT)
        ekf.reset(run["Y"][0])
        U = np.column_stack([run["v_in"], run["f_in"]])
        X = np.array([ekf.predict(u) for u in U[1:151]])  # sample k from k-1 with u[k]
        np.testing.assert_allclose(X[:, 0], run["height"][1:151], atol=1e-9)
        np.testing.assert_allclose(X[:, 1], run["velocity"][1:151], atol=1e-7)
        np.testing.assert_allclose(X[:, 2], run["ground_force"][1:151], atol=1e-6)
        np.testing.assert_allclose(X[:, 3], run["drag_force"][1:151], atol=1e-4)


class TestEstimates:
    def test_push_known_tracks_both_forces(self, run):
        ekf = PhysicsEKF(Plant(PlantParams()), DT)
        X, nu = ekf.run(run["Ym"], np.column_stack([run["v_in"], run["f_in"]]))
        fit = nrmse_fit(run["Y"], X)
        assert fit[2] > 95 and fit[3] > 90
        assert np.all(np.isfinite(X))
        # a consistent filter: normalised innovations of chi^2(2) mean about 2
        assert 1.0 < np.nanmean(np.sum(nu**2 / np.array([5e-5, 2e-3]) ** 2, axis=1)) < 4.0

    def test_push_unknown_is_estimated_by_the_disturbance_state(self, run):
        U = np.column_stack([run["v_in"], np.zeros_like(run["t"])])
        plain = PhysicsEKF(Plant(PlantParams()), DT)
        Xp, _ = plain.run(run["Ym"], U)
        ekf = PhysicsEKF(Plant(PlantParams()), DT, EKFConfig(disturbance=True))
        d = []
        X = np.empty_like(run["Y"])
        ekf.reset(run["Ym"][0])
        for k in range(len(U)):
            X[k] = ekf.update(run["Ym"][k], U[k])
            d.append(ekf.disturbance)
        d = np.array(d)
        # the push of -5 N is seen as d within its 0.1 s, and d returns to about 0 after
        assert d[run["push"]].min() < -3.0
        assert abs(np.median(d[run["t"] > 1.0])) < 0.05
        assert nrmse_fit(run["Y"][:, 2], X[:, 2]) > nrmse_fit(run["Y"][:, 2], Xp[:, 2])

    def test_runs_inside_the_observer_runtime(self, run):
        ekf = PhysicsEKF(Plant(PlantParams()), DT)
        # the gate off: this run's unknown push would be held a sample at a time
        # (test_measurement_gate), the comparison is of the runtime's plumbing
        rt = ObserverRuntime(ekf, RuntimeConfig(gate=GateConfig(spike_gate=0.0)))
        out = []
        for k in range(100):
            t = int(round(run["t"][k] * 1e9))
            if k:  # the command answering sample k - 1: the voltage of sample k
                rt.add_pump_voltage(t - 10_000_000, run["voltage"][k], t)
            rt.add_measurement(t, *run["Ym"][k], t, 0)
            (est,) = rt.poll(t, 0)
            out.append(est.X)
        Xb, _ = PhysicsEKF(Plant(PlantParams()), DT).run(
            run["Ym"][:100], np.column_stack([run["v_in"][:100], np.zeros(100)])
        )
        # (sample 0 has no command before it in the runtime: thrust 0 there, same filter state)
        np.testing.assert_allclose(np.array(out)[1:], Xb[1:], rtol=1e-9, atol=1e-12)


class TestConfig:
    @pytest.mark.parametrize(
        "field, value",
        [("height_sigma", 0.0), ("accel_sigma", -1.0), ("max_step", float("nan"))],
    )
    def test_refuses_bad_config(self, field, value):
        with pytest.raises(ObserverDesignError, match=field):
            PhysicsEKF(Plant(PlantParams()), DT, EKFConfig(**{field: value}))

    def test_snapshot_restore(self, run):
        ekf = PhysicsEKF(Plant(PlantParams()), DT)
        ekf.reset(run["Ym"][0])
        s = ekf.snapshot()
        a = ekf.update(run["Ym"][1], (12.0, 0.0))
        ekf.restore(s)
        np.testing.assert_array_equal(ekf.update(run["Ym"][1], (12.0, 0.0)), a)
