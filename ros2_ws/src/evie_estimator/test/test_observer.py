"""Tests of the lifted observer core and its gain design: gains against closed forms, both
lifted forms, refusals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evie_estimator.errors import ObserverDesignError, ObserverModelError, UnstableObserverError
from evie_estimator.observers.gains import (
    CL,
    ObserverConfig,
    kalman_gains,
    lifted_noise,
    pole_placement_gains,
)
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_model.errors import UnobservableError
from evie_model.lifted import LiftedModel, lift

DT = 0.01


def _random_model(seed: int = 1, feedthrough: bool = True, noise: bool = True) -> LiftedModel:
    """A stable, observable 4-state, 2-input latent model lifted to output coordinates."""
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(4, 4))
    A = V @ np.diag([0.98, 0.93, 0.85, 0.6]) @ np.linalg.inv(V)
    B = rng.normal(size=(4, 2))
    C = rng.normal(size=(4, 4)) + 2 * np.eye(4)
    D = 0.5 * rng.normal(size=(4, 2))
    kw = {}
    if noise:
        G = 0.03 * rng.normal(size=(4, 4))
        kw = dict(
            Q=G @ G.T + 1e-4 * np.eye(4),
            R=np.diag([1e-6, 1e-6, 1e-3, 1e-3]),
            S=1e-5 * rng.normal(size=(4, 4)),
        )
    return lift(
        A, B, C, D, dt=DT, feedthrough=feedthrough,
        u0=np.array([0.3, 0.0]), y0=np.array([1e-3, 0.0, 0.1, 0.0]), **kw,
    )


def _simulate(model: LiftedModel, N: int, seed: int, noise: bool = True, sigma=(5e-5, 2e-3)):
    """Latent model with its own noise (or none) and sensor noise: inputs, true y, measured."""
    rng = np.random.default_rng(seed)
    U = model.u0 + np.column_stack([
        np.repeat(rng.uniform(-0.2, 0.2, N // 50 + 1), 50)[:N],
        np.repeat(rng.normal(size=N // 80 + 1), 80)[:N],
    ])
    x = np.zeros(4)
    Y = np.empty((N, 4))
    if noise:
        cov = np.block([[model.Q, model.S], [model.S.T, model.R]])
        WV = rng.multivariate_normal(np.zeros(8), cov, size=N)
    else:
        WV = np.zeros((N, 8))
    for k in range(N):
        du = U[k] - model.u0
        Y[k] = model.y0 + model.C @ x + model.D @ du + WV[k, 4:]
        x = model.A @ x + model.B @ du + WV[k, :4]
    Ym = Y[:, :2] + rng.normal(size=(N, 2)) * np.asarray(sigma)
    return U, Y, Ym


def _riccati_iteration(Al, Qz, Rm, Nz, iters=5000):
    """Textbook a-priori covariance recursion with correlated noise, run to convergence."""
    P = np.eye(4)
    for _ in range(iters):
        S = CL @ P @ CL.T + Rm
        L = (Al @ P @ CL.T + Nz) @ np.linalg.inv(S)
        P = Al @ P @ Al.T + Qz - L @ S @ L.T
    S = CL @ P @ CL.T + Rm
    return P, (Al @ P @ CL.T + Nz) @ np.linalg.inv(S), S


class TestKalman:
    def test_the_gain_is_python_controls_dlqe_to_the_bit(self):
        """``_dlqe`` computes what ``control.dlqe`` computes (without importing it)."""
        import control

        from evie_estimator.observers.gains import _dlqe

        rng = np.random.default_rng(4)
        V = rng.normal(size=(6, 6))
        A = V @ np.diag([0.99, 0.95, 0.9, 0.7, -0.3, 0.2]) @ np.linalg.inv(V)
        C = rng.normal(size=(2, 6))
        G = rng.normal(size=(6, 6))
        Q, R = G @ G.T * 1e-3, np.array([[2.0, 0.3], [0.3, 1.0]]) * 1e-4
        L, P = _dlqe(A, C, Q, R)
        Lc, Pc, _ = control.dlqe(A, np.eye(6), C, Q, R)
        np.testing.assert_array_equal(L, Lc)
        np.testing.assert_array_equal(P, Pc)

    def test_matches_riccati_iteration_with_cross_covariance(self):
        model = _random_model()
        nz = lifted_noise(model, 5e-5, 5e-3)
        assert np.abs(nz.Nz).max() > 0
        g = kalman_gains(model.Al, nz.Qz, nz.Rm, nz.Nz, nz.Rv)
        P, L, S = _riccati_iteration(model.Al, nz.Qz, nz.Rm, nz.Nz)
        np.testing.assert_allclose(g.P, P, rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(g.L, L, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(g.innovation_cov, S, rtol=1e-8)
        np.testing.assert_allclose(g.M, (P + nz.Rv) @ CL.T @ np.linalg.inv(S), rtol=1e-6)
        np.testing.assert_allclose(
            np.sort_complex(g.poles), np.sort_complex(np.linalg.eigvals(model.Al - L @ CL)),
            atol=1e-9,
        )
        assert np.abs(g.poles).max() < 1

    def test_lifted_noise_maps_latent_covariances(self):
        model = _random_model()
        nz = lifted_noise(model, 2e-5, 3e-3)
        np.testing.assert_allclose(nz.Qz, model.C @ model.Q @ model.C.T)
        np.testing.assert_allclose(nz.Nz, model.C @ model.S @ CL.T)
        np.testing.assert_allclose(nz.Rm, model.R[:2, :2] + np.diag([4e-10, 9e-6]))
        nz = lifted_noise(model, 2e-5, 3e-3, process_noise=[1, 2, 3, 4])
        np.testing.assert_allclose(nz.Qz, np.diag([1.0, 2, 3, 4]))

    def test_innovations_are_white_with_the_predicted_covariance(self):
        model = _random_model()
        U, Y, Ym = _simulate(model, 20000, seed=7)
        obs = LiftedObserver(model)
        X, nu = obs.run(Ym, U)
        nu = nu[200:]
        S = obs.gains.innovation_cov
        np.testing.assert_allclose(np.cov(nu.T), S, rtol=0.08, atol=0.08 * np.sqrt(np.outer(
            np.diag(S), np.diag(S))).max())
        # normalised innovations: mean chi^2(2) = 2, lag-1 autocorrelation about 0
        e = nu @ np.linalg.cholesky(np.linalg.inv(S))
        assert np.mean(np.sum(e**2, axis=1)) == pytest.approx(2.0, rel=0.05)
        for j in range(2):
            assert abs(np.corrcoef(e[1:, j], e[:-1, j])[0, 1]) < 0.05

    def test_estimates_forces_of_a_noisy_system(self):
        model = _random_model()
        U, Y, Ym = _simulate(model, 5000, seed=3)
        X, _ = LiftedObserver(model).run(Ym, U)
        err = (X - Y)[100:]
        # within a few predicted standard deviations; far better than the signal spread
        assert np.all(np.std(err, axis=0) < 0.2 * np.std(Y[100:], axis=0))

    def test_no_noise_model_needs_process_noise(self):
        model = _random_model(noise=False)
        with pytest.raises(ObserverDesignError, match="no identified noise covariance"):
            LiftedObserver(model)
        obs = LiftedObserver(model, ObserverConfig(process_noise=(1e-8, 1e-6, 1e-4, 1e-4)))
        assert np.abs(obs.gains.poles).max() < 1

    @pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan")])
    def test_refuses_bad_sensor_sigma(self, sigma):
        with pytest.raises(ObserverDesignError, match="height_sigma"):
            LiftedObserver(_random_model(), ObserverConfig(height_sigma=sigma))


class TestPolePlacement:
    @pytest.mark.parametrize(
        "poles", [(0.5, 0.55, 0.6, 0.65), (0.3, 0.3, 0.7, 0.7), (0.5 + 0.2j, 0.5 - 0.2j, 0.8, 0.4)]
    )
    def test_places_the_error_dynamics(self, poles):
        model = _random_model()
        g = pole_placement_gains(model.Al, poles)
        want = np.sort_complex(np.asarray(poles, dtype=complex))
        # posterior error (I - M Cl) Al and prior error Al - L Cl, L = Al M: same spectrum
        got_post = np.sort_complex(np.linalg.eigvals((np.eye(4) - g.M @ CL) @ model.Al))
        got_prior = np.sort_complex(np.linalg.eigvals(model.Al - g.L @ CL))
        np.testing.assert_allclose(got_post, want, atol=1e-6)
        np.testing.assert_allclose(got_prior, want, atol=1e-6)

    def test_error_decays_with_the_placed_rate(self):
        model = _random_model(noise=False)
        cfg = ObserverConfig(gain="poles", poles=(0.5, 0.5, 0.6, 0.6))
        U, Y, Ym = _simulate(model, 200, seed=2, noise=False, sigma=(0.0, 0.0))
        obs = LiftedObserver(model, cfg)
        X, _ = obs.run(Ym, U, X0=model.y0 + np.array([0.0, 0.0, 1.0, -1.0]))
        err = np.abs(X - Y).max(axis=1)
        assert err[0] > 0.1
        # slowest placed pole 0.6, a double one: |e[k]| ~ k 0.6^k
        rate = (err[50] / err[20]) ** (1 / 30)
        assert 0.58 < rate < 0.66
        assert err[100] < 1e-12

    def test_noise_covariances_give_the_innovation_size(self):
        model = _random_model()
        cfg = ObserverConfig(gain="poles", poles=(0.2, 0.25, 0.3, 0.35))
        obs = LiftedObserver(model, cfg)
        U, Y, Ym = _simulate(model, 20000, seed=11)
        _, nu = obs.run(Ym, U)
        np.testing.assert_allclose(
            np.var(nu[200:], axis=0), np.diag(obs.gains.innovation_cov), rtol=0.1
        )

    @pytest.mark.parametrize("poles", [(1.2, 0.5, 0.5, 0.5), (0.5, 0.5, -1.0, 0.5)])
    def test_refuses_poles_outside_the_unit_circle(self, poles):
        with pytest.raises(UnstableObserverError, match="eigenvalues|unit circle") as info:
            LiftedObserver(_random_model(), ObserverConfig(gain="poles", poles=poles))
        assert f"{max(poles, key=abs):.6g}" in str(info.value)

    def test_refuses_wrong_count_and_unpaired_complex_poles(self):
        model = _random_model()
        with pytest.raises(ObserverDesignError, match="need 4"):
            pole_placement_gains(model.Al, (0.5, 0.5, 0.5))
        with pytest.raises(ObserverDesignError, match="conjugate"):
            pole_placement_gains(model.Al, (0.5 + 0.1j, 0.5, 0.5, 0.5))

    def test_refuses_an_unstable_kalman_design(self):
        # A fixed gain that destabilises the error dynamics is reported with its eigenvalues.
        model = _random_model()
        with pytest.raises(UnstableObserverError, match=r"eigenvalues .*\|\.\|="):
            from evie_estimator.observers.gains import _check_stable

            _check_stable(model.Al + 0.5 * np.eye(4), "test gain")


class TestLiftedForms:
    @pytest.mark.parametrize("feedthrough", [True, False])
    def test_prediction_is_the_models_lifted_step(self, feedthrough):
        model = _random_model(feedthrough=feedthrough)
        rng = np.random.default_rng(5)
        U = model.u0 + rng.normal(size=(50, 2))
        X0 = model.y0 + rng.normal(size=4)
        obs = LiftedObserver(model)
        assert obs.feedthrough is feedthrough
        obs.reset(X0, U[0])
        X = np.array([obs.predict(u) for u in U])
        np.testing.assert_allclose(X, model.simulate(U, X0), rtol=1e-10, atol=1e-10)
        Xs = [X0]
        for k in range(len(U) - 1):
            Xs.append(model.step(Xs[-1], U[k], U[k + 1]))
        np.testing.assert_allclose(X, np.array(Xs), rtol=1e-10, atol=1e-10)

    def test_feedthrough_form_is_exact_and_paper_form_is_not(self):
        model = _random_model()
        U, Y, Ym = _simulate(model, 400, seed=4, noise=False, sigma=(0.0, 0.0))
        cfg = ObserverConfig(process_noise=(1e-6,) * 4, height_sigma=1e-6, velocity_sigma=1e-6)
        X_ft, _ = LiftedObserver(model, cfg).run(Ym, U)
        X_d0, _ = LiftedObserver(model, dataclasses.replace(cfg, feedthrough=False)).run(Ym, U)
        err_ft = np.abs(X_ft - Y)[100:].max(axis=0)
        err_d0 = np.abs(X_d0 - Y)[100:].max(axis=0)
        assert np.all(err_ft < 1e-6)
        assert err_d0[2:].min() > 1e3 * err_ft[2:].max()

    def test_missing_samples_are_predicted(self):
        model = _random_model()
        U, Y, Ym = _simulate(model, 300, seed=9)
        Ym[100:110] = np.nan
        obs = LiftedObserver(model)
        X, nu = obs.run(Ym, U)
        assert np.all(np.isfinite(X))
        assert np.all(np.isnan(nu[100:110])) and np.all(np.isfinite(nu[110:]))
        obs2 = LiftedObserver(model)
        X2, _ = obs2.run(Ym[:100], U[:100])
        np.testing.assert_allclose(X[:100], X2)  # same filter up to the gap
        pred = [obs2.predict(u) for u in U[100:110]]
        np.testing.assert_allclose(X[100:110], pred)


class TestModelChecks:
    def test_refuses_wrong_outputs(self):
        m = _random_model()
        bad = LiftedModel(**{**_fields(m), "outputs": ("velocity", "height", "ground_force",
                                                         "drag_force")})
        with pytest.raises(ObserverModelError, match="outputs"):
            LiftedObserver(bad)

    def test_refuses_unobservable_model(self):
        A = np.diag([0.9, 0.8, 0.7, 0.6])
        A[0, 1] = 0.01
        B = np.ones((4, 2))
        kw = dict(dt=DT, inputs=("thrust", "external_force"),
                  outputs=("height", "velocity", "ground_force", "drag_force"), A=A, B=B,
                  C=np.eye(4), D=np.zeros((4, 2)), Al=A, Bl=B, feedthrough=True,
                  u0=np.zeros(2), y0=np.zeros(4))
        with pytest.raises(UnobservableError, match="not observable"):
            LiftedObserver(LiftedModel(**kw), ObserverConfig(process_noise=(1, 1, 1, 1)))

    def test_nis_and_innovation(self):
        model = _random_model()
        obs = LiftedObserver(model)
        obs.reset(model.y0, model.u0)
        X = obs.update(model.y0[:2] + np.array([1e-4, 0.0]), model.u0)
        np.testing.assert_allclose(obs.innovation, [1e-4, 0.0])
        S = obs.gains.innovation_cov
        assert obs.nis == pytest.approx(1e-8 * np.linalg.inv(S)[0, 0])
        assert X[0] > model.y0[0]


def _fields(m: LiftedModel) -> dict:
    return {k: getattr(m, k) for k in m.__dataclass_fields__}
