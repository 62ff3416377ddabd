"""Core tests of the LQR design on a known linear lifted system (no ROS)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from evie_controller.actuator import ActuatorLimits, SetpointRange
from evie_controller.errors import DesignError, SetpointError, UnstableDesignError
from evie_controller.lqr import LqrLaw, LqrWeights, cost_matrices, design_lqr
from evie_controller.pid import PidGains, PidLaw
from evie_controller.plant import LiftedPlant, augmented, check_closed_loop
from evie_model.lifted import lift


class TestDesign:
    @pytest.mark.parametrize("delay", [1, 0])
    def test_gain_solves_the_riccati_equation(self, plant, delay):
        w = LqrWeights()
        d = design_lqr(plant, w, delay)
        Aa, Ba = augmented(plant, delay)
        Q, R, N = cost_matrices(plant, w, delay)
        S = d.S
        G = R + Ba.T @ S @ Ba
        K = np.linalg.solve(G, Ba.T @ S @ Aa + N.T)
        residual = Aa.T @ S @ Aa - (Aa.T @ S @ Ba + N) @ K + Q - S
        np.testing.assert_allclose(K.ravel(), d.K, rtol=1e-8)
        assert np.max(np.abs(residual)) < 1e-6 * np.max(np.abs(S))

    @pytest.mark.parametrize("delay", [1, 0])
    def test_cost_is_the_lifted_output_cost(self, plant, delay):
        # s' Q s + 2 s' N v + v' R v equals dX' Qx dX + q_z z^2 + r v^2 for any s, v.
        w = LqrWeights(ground_force=3.0, drag_force=5.0, thrust_rate=7.0)
        Q, R, N = cost_matrices(plant, w, delay)
        rng = np.random.default_rng(4)
        s, v = rng.standard_normal(plant.n + 2), rng.standard_normal()
        du = s[plant.n] if delay else v
        dX = s[:plant.n] + plant.D * du
        expected = (dX @ w.q_matrix @ dX + w.integral * s[-1] ** 2 + w.thrust * v ** 2
                    + w.thrust_rate * (v - s[plant.n]) ** 2)
        got = s @ Q @ s + 2 * v * (s @ N[:, 0]) + R[0, 0] * v ** 2
        assert got == pytest.approx(expected, rel=1e-12)

    @pytest.mark.parametrize("delay", [1, 0])
    def test_eigenvalues_are_those_of_the_closed_loop_and_stable(self, plant, delay):
        d = design_lqr(plant, delay=delay)
        Aa, Ba = augmented(plant, delay)
        eig = np.sort_complex(np.linalg.eigvals(Aa - Ba @ d.K[None, :]))
        np.testing.assert_allclose(eig, d.eigenvalues, atol=1e-9)
        assert d.spectral_radius < 1.0

    def test_heavier_height_weight_gives_a_stiffer_loop(self, plant):
        soft = design_lqr(plant, LqrWeights(height=1e6))
        stiff = design_lqr(plant, LqrWeights(height=1e10))
        assert stiff.k_state[0] > soft.k_state[0] > 0.0

    def test_unstable_result_refused_with_eigenvalues(self, plant):
        with pytest.raises(UnstableDesignError, match=r"eigenvalues \[.*j") as err:
            design_lqr(plant, max_radius=0.5)
        assert "not stable" in str(err.value)

    def test_unstabilisable_model_refused(self, plant):
        dead = LiftedPlant(dt=plant.dt, A=np.diag([1.02, 0.9, 0.8, 0.7]),
                           B=np.array([0, 1.0, 1, 1]), D=np.zeros(4), y0=plant.y0, u0=plant.u0)
        with pytest.raises(DesignError, match="stabilisable"):
            design_lqr(dead)

    def test_bad_weights_refused(self):
        with pytest.raises(DesignError, match="thrust"):
            LqrWeights(thrust=0.0)
        with pytest.raises(DesignError, match="height"):
            LqrWeights(height=float("nan"))

    def test_pid_gains_checked_on_the_model(self, plant):
        for delay in (0, 1):
            check_closed_loop(plant, PidGains(kp=20.0, ki=50.0, kd=1.0)
                              .equivalent_state_gain(plant, delay), delay)
        limits = ActuatorLimits(v_min=0.0, v_max=30.0)
        with pytest.raises(UnstableDesignError, match="eigenvalues"):
            PidLaw(plant, PidGains(kp=1e5, ki=0.0, kd=0.0), limits,
                   SetpointRange(0.0, 0.01), 3e-3)


class TestLiftedPlant:
    def test_xi_recursion_reproduces_lifted_model_step(self, model, plant):
        # xi = X - y0 - D du obeys xi+ = Al xi + B du: the same trajectory LiftedModel.step
        # gives in the feedthrough form X+ = Al X + (Bl - Al D) du + D du+.
        rng = np.random.default_rng(3)
        u = np.column_stack([model.u0[0] + 0.1 * rng.standard_normal(50), np.zeros(50)])
        X = model.y0 + np.array([1e-4, 0.0, 0.01, 0.0])
        xi = plant.xi(X, u[0, 0])
        for k in range(49):
            X = model.step(X, u[k], u[k + 1])
            xi = plant.A @ xi + plant.B * (u[k, 0] - plant.u0)
            np.testing.assert_allclose(plant.output(xi, u[k + 1, 0]), X, atol=1e-12)

    def test_from_lifted_checks_names(self, system):
        A, B, C, D = system
        m = lift(A, B, C, D, dt=0.01, inputs=("pump", "external_force"))
        with pytest.raises(DesignError, match="no input 'thrust'"):
            LiftedPlant.from_lifted(m)

    def test_from_lifted_refuses_bad_matrices(self, model):
        fields = vars(model)
        bad = SimpleNamespace(**{**fields, "Al": np.full((4, 4), np.nan)})
        with pytest.raises(DesignError, match="model Al: contains NaN"):
            LiftedPlant.from_lifted(bad)
        bad = SimpleNamespace(**{**fields, "u0": np.zeros(3)})
        with pytest.raises(DesignError, match=r"model u0: must have shape \(2,\)"):
            LiftedPlant.from_lifted(bad)
        row = SimpleNamespace(**{**fields, "u0": model.u0[None, :]})  # any layout of m values
        assert LiftedPlant.from_lifted(row).u0 == LiftedPlant.from_lifted(model).u0

    def test_paper_form_has_no_feedthrough(self, system):
        A, B, C, D = system
        m = lift(A, B, C, D, dt=0.01, feedthrough=False)
        np.testing.assert_array_equal(LiftedPlant.from_lifted(m).D, np.zeros(4))


class TestEquilibrium:
    def test_equilibrium_is_a_fixed_point_of_the_lifted_model(self, plant):
        eq = plant.equilibrium(4e-3)
        assert eq.X[0] == pytest.approx(4e-3, abs=1e-12)
        du = eq.thrust - plant.u0
        np.testing.assert_allclose(plant.A @ eq.xi + plant.B * du, eq.xi, atol=1e-12)
        np.testing.assert_allclose(eq.X, plant.output(eq.xi, eq.thrust), atol=1e-15)

    def test_dc_gain_of_known_system(self, plant):
        # 1 N of thrust moves the height 5 mm (by construction of known_system)
        e1, e2 = plant.equilibrium(3e-3), plant.equilibrium(8e-3)
        assert e2.thrust - e1.thrust == pytest.approx(1.0, rel=1e-9)

    def test_model_with_integrator_has_no_steady_state(self, plant):
        A = np.eye(4)
        p = LiftedPlant(dt=plant.dt, A=A, B=np.ones(4), D=np.zeros(4), y0=plant.y0, u0=plant.u0)
        with pytest.raises(SetpointError, match="no steady state"):
            p.equilibrium(3e-3)


class TestLqrLoopOnKnownSystem:
    LIMITS = ActuatorLimits(k_thrust=2.43e-3, v_min=0.0, v_max=30.0, slew_rate=1e4)
    RANGE = SetpointRange(0.0, 0.02, voltage_margin=0.0)

    @pytest.mark.parametrize("delay", [1, 0])
    def test_tracks_setpoint_and_rejects_constant_disturbance(self, plant, system, loop,
                                                               delay):
        law = LqrLaw(design_lqr(plant, delay=delay), self.LIMITS, self.RANGE, 3e-3)
        h, u = loop(law, system, 3000, force=0.05, delay=delay)
        assert abs(h[-1] - 3e-3) < 1e-9  # integral action: no steady error
        assert np.max(np.abs(np.diff(u[-100:]))) < 1e-9

    @pytest.mark.parametrize("delay", [1, 0])
    def test_closed_loop_decays_at_the_designed_rate(self, make_system, make_plant, loop,
                                                     delay):
        # A strong feedthrough (Fg responds to the pump at once) is handled exactly: the
        # simulated loop decays like the design's slowest eigenvalue, not slower.
        A, B, C, D = make_system(feedthrough=2.0)
        plant = make_plant(A, B, C, D)
        d = design_lqr(plant, delay=delay)
        law = LqrLaw(d, self.LIMITS, self.RANGE, 3e-3)
        x0 = np.linalg.solve(C, np.array([1e-3, 0, 0, 0]))
        h, _ = loop(law, (A, B, C, D), 401, x0=x0, delay=delay)
        err = np.abs(h - 3e-3)
        assert err[400] / err[0] < 10.0 * d.spectral_radius ** 400

    def test_setpoint_step_settles(self, plant, system, loop):
        law = LqrLaw(design_lqr(plant), self.LIMITS, self.RANGE, 3e-3)
        loop(law, system, 500)
        law.set_setpoint(6e-3)
        h, _ = loop(law, system, 3000)
        assert abs(h[-1] - 6e-3) < 1e-8
