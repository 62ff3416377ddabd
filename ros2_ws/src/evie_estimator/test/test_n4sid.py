"""N4SID core: Markov parameters of known systems, options, multi-experiment data, bad data."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from evie_estimator.errors import (
    ConstantInputError,
    DataShapeError,
    DataTooShortError,
    IdentificationError,
    IllConditionedError,
    NonFiniteDataError,
    OrderTooHighError,
)
from evie_estimator.identification.n4sid import auto_horizon, n4sid, select_order
from evie_model.linsys import (
    estimate_initial_state,
    markov_parameters,
    nrmse_fit,
    simulate,
)


def random_system(seed: int, n: int = 4, m: int = 2, ny: int = 4, feedthrough: bool = True,
                  radius: float = 0.9):
    """A random stable MIMO system with spectral radius ``radius``."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((ny, n))
    D = rng.standard_normal((ny, m)) if feedthrough else np.zeros((ny, m))
    return A, B, C, D


def markov_error(true, model, count: int = 40) -> float:
    """Largest Markov-parameter error relative to the largest true Markov parameter."""
    h0 = markov_parameters(*true, count)
    h1 = markov_parameters(model.A, model.B, model.C, model.D, count)
    return float(np.max(np.abs(h1 - h0)) / np.max(np.abs(h0)))


def data(system, N: int, seed: int, x0=None, noise: float = 0.0):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((N, system[1].shape[1]))
    y = simulate(*system, u, x0)
    if noise:
        y = y + noise * y.std(axis=0) * rng.standard_normal(y.shape)
    return u, y


class TestMarkovParameters:
    @pytest.mark.parametrize("feedthrough", [True, False])
    @pytest.mark.parametrize("weighting", ["n4sid", "moesp"])
    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_noise_free_exact(self, feedthrough, weighting, algorithm):
        system = random_system(1, feedthrough=feedthrough)
        u, y = data(system, 2000, seed=2)
        model = n4sid(u, y, feedthrough=feedthrough, weighting=weighting, center=False,
                      algorithm=algorithm)
        assert model.algorithm == algorithm
        assert model.order == 4  # read from the singular-value gap
        assert markov_error(system, model) < 1e-9
        if not feedthrough:
            assert np.all(model.D == 0.0)

    @pytest.mark.parametrize("feedthrough", [True, False])
    def test_noise_free_centred_and_scaled(self, feedthrough):
        # Offsets and channel scales spanning 1e-3..1e2, as height [m] vs force [N].
        A, B, C, D = random_system(3, feedthrough=feedthrough)
        sy = np.array([1e-3, 1e-2, 1.0, 1e2])
        su = np.array([0.3, 5.0])
        system = (A, B / su, sy[:, None] * C, sy[:, None] * D / su)
        u = su * np.random.default_rng(4).standard_normal((3000, 2))
        y = simulate(*system, u)
        u, y = u + [0.35, -1.0], y + [2e-3, 0.0, 0.5, -3.0]
        model = n4sid(u, y, order=4, feedthrough=feedthrough)
        h0 = markov_parameters(*system, 40)
        h1 = markov_parameters(model.A, model.B, model.C, model.D, 40)
        # Compare per channel pair: h / (sy_i / su_j) is unit-free.
        unit = sy[:, None] / su[None, :]
        err = np.max(np.abs(h1 - h0) / unit) / np.max(np.abs(h0) / unit)
        # Centring on sample means adds a small constant mode absent from a 4th-order fit.
        assert err < 1e-4
        np.testing.assert_allclose(model.u0, u.mean(axis=0))
        np.testing.assert_allclose(model.y0, y.mean(axis=0))
        np.testing.assert_allclose(model.u_scale, u.std(axis=0))

    @pytest.mark.parametrize("feedthrough", [True, False])
    @pytest.mark.parametrize("weighting", ["n4sid", "moesp", "cva"])
    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_mildly_noisy(self, feedthrough, weighting, algorithm):
        system = random_system(5, feedthrough=feedthrough)
        u, y = data(system, 4000, seed=6, noise=0.01)
        model = n4sid(u, y, order=4, feedthrough=feedthrough, weighting=weighting,
                      algorithm=algorithm)
        assert markov_error(system, model) < 5e-3

    def test_order_from_singular_values_on_noisy_data(self):
        system = random_system(7, n=3, ny=3)
        u, y = data(system, 4000, seed=8, noise=0.005)
        model = n4sid(u, y, max_order=8)
        assert model.order == 3
        assert select_order(model.singular_values, 8) == 3

    def test_single_input_single_output(self):
        system = random_system(9, n=2, m=1, ny=1)
        u, y = data(system, 1500, seed=10)
        model = n4sid(u[:, 0], y[:, 0], order=2, center=False)
        assert markov_error(system, model) < 1e-9

    def test_chunking_does_not_change_the_result(self):
        system = random_system(11)
        u, y = data(system, 3000, seed=12, noise=0.01)
        a = n4sid(u, y, order=4, horizon=8, chunk_size=37)
        b = n4sid(u, y, order=4, horizon=8, chunk_size=5000)
        h_a = markov_parameters(a.A, a.B, a.C, a.D, 30)
        h_b = markov_parameters(b.A, b.B, b.C, b.D, 30)
        np.testing.assert_allclose(h_a, h_b, atol=1e-10 * np.max(np.abs(h_b)))
        np.testing.assert_allclose(a.singular_values, b.singular_values, rtol=1e-10)


class TestExperimentsAndState:
    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_multiple_experiments_do_not_cross_boundaries(self, algorithm):
        system = random_system(13)
        rng = np.random.default_rng(14)
        us, ys, x0s = [], [], []
        for e in range(3):
            x0 = 3.0 * rng.standard_normal(4)
            u, y = data(system, 700 + 100 * e, seed=20 + e, x0=x0)
            us.append(u)
            ys.append(y)
            x0s.append(x0)
        model = n4sid(us, ys, order=4, center=False, algorithm=algorithm)
        assert model.n_samples == (700, 800, 900)
        assert model.n_columns == sum(N - 2 * model.horizon + 1 for N in model.n_samples)
        assert markov_error(system, model) < 1e-9
        # Per-experiment initial state: the model replays each experiment exactly.
        for u, y, x0 in zip(us, ys, model.x0, strict=True):
            np.testing.assert_allclose(model.simulate(u, x0), y, atol=1e-8 * np.abs(y).max())
        # Joining the records into one would put windows across the jumps: visibly worse.
        joined = n4sid(np.vstack(us), np.vstack(ys), order=4, center=False,
                       algorithm=algorithm)
        assert markov_error(system, joined) > 1e3 * markov_error(system, model)

    def test_initial_state_single_experiment(self):
        system = random_system(15)
        x0 = np.array([2.0, -1.0, 0.5, 3.0])
        u, y = data(system, 1500, seed=16, x0=x0)
        # No centring: sample means of a record with a transient are not an LTI operating
        # point (they leave a constant of (x[N] - x[0]) / N in the state equation).
        model = n4sid(u, y, order=4, center=False)
        y_hat = model.simulate(u, model.x0[0])
        assert np.all(nrmse_fit(y, y_hat) > 99.9999)
        assert not np.allclose(model.x0[0], 0.0)

    def test_estimate_initial_state_exact(self):
        system = random_system(17)
        x0 = np.array([1.0, 2.0, -3.0, 0.5])
        u, y = data(system, 300, seed=18, x0=x0)
        np.testing.assert_allclose(estimate_initial_state(*system, u, y), x0, atol=1e-9)

    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_noise_covariances_from_residuals(self, algorithm):
        # Pure white output noise: the innovation covariance R is the noise covariance and the
        # state noise Q is (relatively) negligible.
        system = random_system(19)
        u, y0 = data(system, 20000, seed=20)
        sigma = 0.05 * y0.std(axis=0)
        y = y0 + sigma * np.random.default_rng(21).standard_normal(y0.shape)
        model = n4sid(u, y, order=4, horizon=10, algorithm=algorithm)
        np.testing.assert_allclose(np.diag(model.R), sigma**2, rtol=0.15)
        assert model.Q.shape == (4, 4) and model.S.shape == (4, 4)
        np.testing.assert_allclose(model.R, model.R.T)
        assert np.min(np.linalg.eigvalsh(model.Q)) >= -1e-12

    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_noise_free_residuals_vanish(self, algorithm):
        system = random_system(22)
        u, y = data(system, 2000, seed=23)
        model = n4sid(u, y, order=4, center=False, algorithm=algorithm)
        assert np.max(np.abs(model.R)) < 1e-20 and np.max(np.abs(model.Q)) < 1e-20


class TestStabilityAndHorizon:
    @pytest.mark.parametrize("algorithm", ["states", "robust"])
    def test_enforce_stability_on_unstable_fit(self, algorithm):
        A, B, C, D = random_system(24, radius=1.01)
        u, y = data((A, B, C, D), 400, seed=25)
        free = n4sid(u, y, order=4, center=False, algorithm=algorithm)
        assert free.spectral_radius > 1.0 and not free.stability_enforced
        stable = n4sid(u, y, order=4, center=False, enforce_stability=True,
                       stability_radius=0.999, algorithm=algorithm)
        assert stable.stability_enforced
        assert stable.spectral_radius < 0.999

    def test_stable_fit_is_left_alone(self):
        system = random_system(26)
        u, y = data(system, 2000, seed=27)
        model = n4sid(u, y, order=4, center=False, enforce_stability=True)
        assert not model.stability_enforced
        assert markov_error(system, model) < 1e-9

    def test_auto_horizon(self):
        assert auto_horizon([50_000], m=2, ny=4, max_order=4) == 10
        assert auto_horizon([50_000], m=2, ny=4, max_order=60) == 16
        # Short data lower the horizon down to the least one the order allows.
        assert auto_horizon([60], m=2, ny=4, max_order=4) == 2
        with pytest.raises(DataTooShortError, match="record longer"):
            auto_horizon([20], m=2, ny=4, max_order=4)

    def test_memory_is_linear_not_quadratic(self):
        # 20k samples: one N x N float64 matrix would take 3.2 GB, an N x p Hankel 19 MB.
        system = random_system(28)
        u, y = data(system, 20_000, seed=29, noise=0.01)
        tracemalloc.start()
        try:
            n4sid(u, y, order=4, horizon=10, chunk_size=1024)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert peak < 8e6


class TestBadData:
    def setup_method(self):
        self.system = random_system(30)
        self.u, self.y = data(self.system, 1000, seed=31)

    def test_errors_are_value_errors(self):
        for cls in (DataShapeError, DataTooShortError, NonFiniteDataError, ConstantInputError,
                    OrderTooHighError, IllConditionedError):
            assert issubclass(cls, IdentificationError) and issubclass(cls, ValueError)

    def test_too_short(self):
        with pytest.raises(DataTooShortError, match=r"needs at least 40 per experiment"):
            n4sid(self.u[:30], self.y[:30], horizon=20)
        with pytest.raises(DataTooShortError, match="block-Hankel columns"):
            n4sid(self.u[:200], self.y[:200], horizon=20)
        with pytest.raises(DataTooShortError, match="experiment 1 has 25 samples"):
            n4sid([self.u, self.u[:25]], [self.y, self.y[:25]], horizon=20)

    def test_nan_and_inf(self):
        u = self.u.copy()
        u[17, 1] = np.nan
        with pytest.raises(NonFiniteDataError, match=r"experiment 0: u\[17, 1\] = nan"):
            n4sid(u, self.y)
        y = self.y.copy()
        y[5, 3] = np.inf
        with pytest.raises(NonFiniteDataError, match=r"y\[5, 3\] = inf.*interpolate"):
            n4sid([self.u, self.u], [self.y, y])

    def test_constant_input(self):
        u = self.u.copy()
        u[:, 1] = 0.35
        with pytest.raises(ConstantInputError, match=r"input 1 is constant.*excite it"):
            n4sid(u, self.y)

    def test_order_above_horizon(self):
        with pytest.raises(OrderTooHighError, match=r"order 12 needs horizon >= 4.*raise horizon"):
            n4sid(self.u, self.y, order=12, horizon=3)

    def test_order_above_data_rank(self):
        with pytest.raises(OrderTooHighError, match=r"data support.*rank 4"):
            n4sid(self.u, self.y, order=6, center=False)

    def test_not_persistently_exciting(self):
        u = self.u.copy()
        u[:, 1] = 2.0 * u[:, 0]
        y = simulate(*self.system, u)
        with pytest.raises(IllConditionedError, match="not persistently exciting"):
            n4sid(u, y, order=4)

    def test_cva_needs_noise(self):
        with pytest.raises(IllConditionedError, match="weighting='moesp'"):
            n4sid(self.u, self.y, order=4, weighting="cva", center=False)

    def test_shapes(self):
        with pytest.raises(DataShapeError, match="u has 1000 samples but y has 999"):
            n4sid(self.u, self.y[:-1])
        with pytest.raises(DataShapeError, match="2-D"):
            n4sid(self.u[None], self.y[None])
        with pytest.raises(DataShapeError, match="both as arrays"):
            n4sid(self.u, [self.y])
        with pytest.raises(DataShapeError, match="experiment 1 has 1 inputs"):
            n4sid([self.u, self.u[:, :1]], [self.y, self.y])
        with pytest.raises(DataShapeError, match="at least one input"):
            n4sid(self.u[:, :0], self.y)

    def test_bad_options(self):
        with pytest.raises(ValueError, match="weighting must be one of"):
            n4sid(self.u, self.y, weighting="pca")
        with pytest.raises(ValueError, match="algorithm must be one of"):
            n4sid(self.u, self.y, algorithm="pem")
        with pytest.raises(OrderTooHighError, match="at least 1"):
            n4sid(self.u, self.y, order=0)
