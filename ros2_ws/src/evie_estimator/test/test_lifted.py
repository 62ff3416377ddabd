"""Lifting to output coordinates: equations, both forms, absolute coordinates, refusals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evie_estimator.identification.lift import lift_identified
from evie_estimator.identification.n4sid import n4sid
from evie_model.errors import DataShapeError, IllConditionedError, ModelError, UnobservableError
from evie_model.lifted import OUTPUTS, LiftedModel, lift
from evie_model.linsys import simulate

U0 = np.array([0.35, 0.0])  # thrust [N], external force [N]
Y0 = np.array([1.5e-3, 0.0, 0.2, 0.0])  # height [m], velocity [m/s], forces [N]


def latent_system(seed: int, feedthrough: bool = True):
    """A random stable 4-state, 2-input, 4-output latent model."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((4, 2))
    C = rng.standard_normal((4, 4))
    D = rng.standard_normal((4, 2)) if feedthrough else np.zeros((4, 2))
    return A, B, C, D


@pytest.fixture
def system():
    return latent_system(1)


@pytest.fixture
def model(system):
    return lift(*system, dt=0.01, u0=U0, y0=Y0)


def latent_run(system, N: int = 400, seed: int = 2):
    """Absolute inputs and outputs of the latent model from a random initial state."""
    rng = np.random.default_rng(seed)
    du = rng.standard_normal((N, 2))
    dy = simulate(*system, du, rng.standard_normal(4))
    return U0 + du, Y0 + dy


class TestEquations:
    def test_al_bl(self, system, model):
        A, B, C, D = system
        np.testing.assert_allclose(model.Al, C @ A @ np.linalg.inv(C), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model.Bl, C @ B, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model.Bl1, C @ B - model.Al @ D, atol=1e-12)
        np.testing.assert_allclose(model.Bl2, D)
        paper = lift(*system, dt=0.01, feedthrough=False)
        np.testing.assert_allclose(paper.Bl1, C @ B, atol=1e-12)
        assert np.all(paper.Bl2 == 0.0)

    def test_feedthrough_form_reproduces_latent_outputs(self, system, model):
        u, y = latent_run(system)
        X = [y[0]]
        for k in range(len(u) - 1):
            X.append(model.step(X[-1], u[k], u[k + 1]))
        np.testing.assert_allclose(np.array(X), y, rtol=0, atol=1e-12 * np.abs(y).max())
        np.testing.assert_allclose(model.simulate(u, y[0]), y, rtol=0,
                                   atol=1e-12 * np.abs(y).max())

    def test_paper_form_exact_without_d_and_wrong_with_d(self, system):
        no_d = latent_system(3, feedthrough=False)
        u, y = latent_run(no_d)
        paper = lift(*no_d, dt=0.01, feedthrough=False, u0=U0, y0=Y0)
        np.testing.assert_allclose(paper.simulate(u, y[0]), y, atol=1e-12 * np.abs(y).max())
        # With D != 0, dropping it (the paper's form) misses the instantaneous response.
        u, y = latent_run(system)
        paper = lift(*system, dt=0.01, feedthrough=False, u0=U0, y0=Y0)
        err = np.abs(paper.simulate(u, y[0]) - y).max() / np.abs(y - Y0).max()
        assert err > 0.05

    def test_absolute_coordinates(self, model):
        # The operating point is an equilibrium of the lifted model, in absolute units.
        np.testing.assert_allclose(model.step(Y0, U0, U0), Y0, atol=1e-15)
        # Unit input step in deviation: X+ - y0 = Bl1 du + D du.
        du = np.array([0.1, -0.2])
        np.testing.assert_allclose(model.step(Y0, U0 + du, U0 + du) - Y0,
                                   model.Bl1 @ du + model.D @ du, atol=1e-15)

    def test_batched_step(self, model):
        rng = np.random.default_rng(4)
        X = Y0 + rng.standard_normal((5, 4))
        u = U0 + rng.standard_normal((5, 2))
        un = U0 + rng.standard_normal((5, 2))
        batch = model.step(X, u, un)
        assert batch.shape == (5, 4)
        for k in range(5):
            np.testing.assert_allclose(batch[k], model.step(X[k], u[k], un[k]))

    def test_feedthrough_step_needs_u_next(self, model, system):
        with pytest.raises(DataShapeError, match="needs u_next"):
            model.step(Y0, U0, None)
        paper = lift(*system, dt=0.01, feedthrough=False, u0=U0, y0=Y0)
        np.testing.assert_allclose(paper.step(Y0, U0, None), Y0, atol=1e-15)

    def test_measurement_matrix(self, model):
        np.testing.assert_array_equal(model.measurement_matrix(), np.hstack([np.eye(2),
                                                                              np.zeros((2, 2))]))
        assert model.output_index("ground_force") == 2
        with pytest.raises(ModelError, match="no 'pressure'"):
            model.output_index("pressure")


class TestRefusals:
    def test_ill_conditioned_c(self, system):
        A, B, C, D = system
        C_bad = C.copy()
        # Two outputs that (nearly) say the same thing.
        C_bad[3] = C_bad[2] + 1e-10 * np.array([1.0, -2.0, 0.5, 3.0])
        with pytest.raises(IllConditionedError, match=r"cond\(C\) = [0-9.]+e\+1[01] exceeds"):
            lift(A, B, C_bad, D, dt=0.01)

    def test_non_square_c(self, system):
        A, B, C, D = system
        with pytest.raises(DataShapeError, match="identify with order=3"):
            lift(A[:2, :2], B[:2], C[:3, :2], D[:3], dt=0.01, outputs=OUTPUTS[:3])

    def test_unobservable_from_height_and_velocity(self):
        # Forces evolve on their own: nothing of them reaches height and velocity.
        rng = np.random.default_rng(5)
        Al = np.zeros((4, 4))
        Al[:2, :2] = [[0.9, 0.05], [-0.1, 0.8]]
        Al[2:, 2:] = [[0.7, 0.1], [0.0, 0.6]]
        T = rng.standard_normal((4, 4))  # any latent basis: C = T
        A = np.linalg.inv(T) @ Al @ T
        with pytest.raises(UnobservableError, match=r"observability rank 2 of 4"):
            lift(A, rng.standard_normal((4, 2)), T, np.zeros((4, 2)), dt=0.01)

    def test_unknown_measured_output(self, system):
        with pytest.raises(DataShapeError, match="pressure"):
            lift(*system, dt=0.01, measured=("height", "pressure"))


class TestLiftedModel:
    def test_frozen_and_read_only(self, model):
        with pytest.raises(dataclasses.FrozenInstanceError):
            model.dt = 0.02
        with pytest.raises(ValueError, match="read-only"):
            model.Al[0, 0] = 1.0

    def test_validation(self, model):
        fields = {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}
        with pytest.raises(ModelError, match="dt: must be a finite sample time > 0"):
            LiftedModel(**{**fields, "dt": 0.0})
        Al = np.array(model.Al)
        Al[0, 1] += 1e-3
        with pytest.raises(ModelError, match="Al: is not C A C"):
            LiftedModel(**{**fields, "Al": Al})
        with pytest.raises(ModelError, match=r"B: must have shape \(4, 2\)"):
            LiftedModel(**{**fields, "B": np.zeros((4, 3))})
        with pytest.raises(ModelError, match="give all three"):
            LiftedModel(**{**fields, "Q": np.eye(4)})

    def test_lift_identified_carries_operating_point_and_noise(self, system):
        u, y = latent_run(system, N=3000)
        result = n4sid(u, y, order=4, center=True)
        model = lift_identified(result, dt=0.01, fit={"sim/height": 99.0},
                                source={"samples": 3000})
        np.testing.assert_allclose(model.u0, u.mean(axis=0))
        np.testing.assert_allclose(model.y0, y.mean(axis=0))
        assert model.feedthrough and model.Q is not None and model.fit["sim/height"] == 99.0
        # The lifted model replays the data it was identified from.
        X = model.simulate(u, y[0])
        rel = np.abs(X - y).max(axis=0) / np.abs(y - y.mean(axis=0)).max(axis=0)
        assert np.all(rel < 5e-3)
