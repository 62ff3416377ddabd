"""The dictionary-lifted form: dictionary, model, identification, observer (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from evie_estimator.errors import ObserverDesignError
from evie_estimator.identification.dictionary_fit import (
    fit_edmdc,
    identify_dictionary,
    one_step_residuals,
)
from evie_estimator.identification.pipeline import identify
from evie_estimator.identification.records import Record, records_from_arrays
from evie_estimator.identification.validation import evaluate
from evie_estimator.observers.dictionary_observer import DictionaryObserver
from evie_estimator.observers.gains import ObserverConfig
from evie_estimator.observers.measurement_gate import GateConfig
from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
from evie_model.dictionary import RbfDictionary, generic_dictionary
from evie_model.dictionary_model import DictionaryModel
from evie_model.errors import ModelError, UnobservableError
from evie_model.lifted import OUTPUTS
from evie_model.status import Status

DT = 0.01
DT_NS = 10_000_000
KT = 2.43e-3


def small_dictionary(**kw) -> RbfDictionary:
    args = dict(centres=[0.0, 1e-3, 3e-3], widths=[5e-4, 1e-3, 2e-3],
                products=("one", "thrust", "velocity"), extras=("velocity_abs_velocity",),
                thrust_scale=0.35, velocity_scale=0.01, height_range=(-2e-4, 5e-3),
                input_products=("external_force",), force_scale=5.0)
    args.update(kw)
    return RbfDictionary(**args)


def plant_record(duration: float, seed: int) -> tuple[Record, dict]:
    """The simulator's plant (beta 0.9 at 12 V) under random voltage levels with dither and
    alternating pushes, as records of the identification (docs/conventions.md)."""
    from evie_model.plant_params import PlantParams
    from evie_sim_node.open_loop import alternating_pushes, random_level_voltage, simulate_scenario

    rng = np.random.default_rng(seed)
    v = random_level_voltage(int(round(duration / DT)) + 1, DT, (9.0, 15.0), (0.4, 2.5), 0.15,
                             rng)
    ext = alternating_pushes(duration, rng)
    run = simulate_scenario(PlantParams(net_weight=0.315), DT, duration, v, ext, seed=seed,
                            x0=(2.7e-3, 0.0))
    y = np.column_stack([run[name] for name in OUTPUTS])
    (rec,) = records_from_arrays(run["t"], run["voltage"], run["external_force"], y)
    return rec, run


@pytest.fixture(scope="module")
def data():
    est, _ = plant_record(90.0, seed=4)
    val, run = plant_record(30.0, seed=5)
    return est, val, run


@pytest.fixture(scope="module")
def ident(data):
    est, val, _ = data
    return identify([est], validation=[val], form="dictionary",
                    dictionary_options={"n_rbf": 10, "ridge": 1e-4})


@pytest.fixture(scope="module")
def model(ident):
    return ident.model


class TestDictionary:
    def test_evaluate_is_the_written_formula(self):
        d = small_dictionary()
        h, w, T = 1.2e-3, 4e-3, 0.4
        g = d.evaluate([h], [w], [T])[0]
        t, v = T / 0.35, w / 0.01
        expected = []
        for c, s in zip(d.centres, d.widths, strict=True):
            r = math.exp(-0.5 * ((h - c) / s) ** 2)
            expected += [r, r * t, r * v]
        expected.append(v * abs(v))
        np.testing.assert_allclose(g, expected, rtol=1e-14)
        assert d.size == 10 and d.names[:4] == ("rbf0", "rbf0*thrust", "rbf0*velocity",
                                               "rbf1")
        assert d.names[-1] == "velocity*|velocity|"

    def test_jacobian_matches_finite_differences(self):
        d = small_dictionary()
        h, w, T = np.array([0.3e-3, 2.2e-3]), np.array([-0.02, 0.005]), np.array([0.3, 0.45])
        J = d.jacobian(h, w, T)
        for j, (dh, dw) in enumerate(((1e-9, 0.0), (0.0, 1e-8))):
            num = (d.evaluate(h + dh, w + dw, T) - d.evaluate(h - dh, w - dw, T)) \
                / (2 * (dh + dw))
            np.testing.assert_allclose(J[:, :, j], num, rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize(("h", "clamped", "flag"), [
        (1.7e-3, 1.7e-3, False), (-3e-4, -2e-4, True), (9e-3, 5e-3, True),
        (-2e-4, -2e-4, False)])
    def test_measurer_equals_evaluate_and_clamps_out_of_range(self, h, clamped, flag):
        d = small_dictionary()
        m = d.measurer()
        buf, out = m(h, 0.003, 0.41)
        assert out is flag
        assert (buf[0], buf[1]) == (h, 0.003)  # the measurement itself is not clamped
        np.testing.assert_allclose(buf[2:], d.evaluate([clamped], [0.003], [0.41])[0],
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(m.rbf, d.rbf([clamped])[0], rtol=1e-12, atol=1e-15)

    def test_input_observables_are_the_rbfs_of_the_step_start_times_the_push(self):
        d = small_dictionary()
        v = d.input_observables([1e-3, 2e-3], [-2.5, 0.0])
        np.testing.assert_allclose(v[0], d.rbf([1e-3])[0] * (-2.5 / 5.0))
        np.testing.assert_array_equal(v[1], np.zeros(3))
        assert d.input_names[0] == "rbf0[k]*external_force[k+1]"

    def test_description_round_trip_is_exact(self):
        d = small_dictionary()
        back = RbfDictionary.from_dict(yaml.safe_load(yaml.safe_dump(d.to_dict())))
        for key in ("centres", "widths"):
            np.testing.assert_array_equal(getattr(back, key), getattr(d, key))
        for key in ("products", "extras", "input_products", "thrust_scale", "velocity_scale",
                    "force_scale", "height_range", "names"):
            assert getattr(back, key) == getattr(d, key)

    @pytest.mark.parametrize(("edit", "key"), [
        (lambda doc: doc["widths"].__setitem__(1, doc["widths"][1] * 1.001), "dictionary.check"),
        (lambda doc: doc["names"].pop(), "dictionary.names"),
        (lambda doc: doc.__setitem__("kind", "polynomial"), "dictionary.kind"),
        (lambda doc: doc.__setitem__("colour", "red"), "dictionary.colour"),
        (lambda doc: doc["widths"].__setitem__(0, -1e-4), "dictionary.widths"),
        (lambda doc: doc["centres"].reverse(), "dictionary.centres"),
        (lambda doc: doc.__setitem__("products", ["one", "voltage"]), "dictionary.products"),
        (lambda doc: doc.pop("thrust_scale"), "dictionary.thrust_scale"),
    ])
    def test_a_description_that_does_not_rebuild_is_named(self, edit, key):
        doc = small_dictionary().to_dict()
        edit(doc)
        with pytest.raises(ModelError) as info:
            RbfDictionary.from_dict(doc)
        assert info.value.key == key

    def test_generic_dictionary_spans_the_data_log_spaced(self):
        rng = np.random.default_rng(2)
        h = rng.uniform(-5e-5, 9e-3, 500)
        d = generic_dictionary(h, rng.uniform(0.2, 0.5, 500), rng.normal(0, 0.01, 500),
                               n_rbf=8, offset=2e-4, forces=[0.0, -4.0, 2.0])
        assert d.centres[0] == pytest.approx(h.min()) and d.centres[-1] == pytest.approx(
            h.max())
        ratios = (d.centres[1:] + 2e-4) / (d.centres[:-1] + 2e-4)
        np.testing.assert_allclose(ratios, ratios[0])
        assert d.height_range == pytest.approx((h.min() - d.widths[0], h.max() + d.widths[-1]))
        assert d.force_scale == 4.0 and d.size == 25 and d.input_size == 8


class TestDictionaryModel:
    def test_matrices_that_do_not_fit_the_dictionary_are_named(self, model):
        with pytest.raises(ModelError, match=r"describes 31 observables .* but Al has shape "
                                             r"\(34, 34\)") as info:
            model.with_(Al=model.Al[:-1, :-1])
        assert info.value.key == "dictionary"
        with pytest.raises(ModelError, match="input observables") as info:
            model.with_(E=model.E[:, :-1])
        assert info.value.key == "dictionary"

    def test_step_is_the_lifted_equation(self, model, data):
        _, val, _ = data
        X = model.lift(val.y, val.u)
        k = 1234
        v = model.dictionary.input_observables([X[k, 0]], [val.u[k + 1, 1]])[0]
        expected = (model.x0 + model.Al @ (X[k] - model.x0)
                    + (model.Bl - model.Al @ model.D) @ (val.u[k] - model.u0)
                    + model.D @ (val.u[k + 1] - model.u0) + model.E @ (v - model.v0))
        np.testing.assert_allclose(model.step(X[k], val.u[k], val.u[k + 1]), expected,
                                   rtol=1e-12, atol=1e-15)

    def test_free_run_is_the_repeated_step(self, model, data):
        _, val, _ = data
        u = val.u[:400]
        assert np.any(u[:, 1] != 0)  # a push in it: the input observables matter
        X0 = model.lift(val.y[:1], u[:1])[0]
        sim = model.simulate(u, X0)
        X = X0
        for k in range(399):
            X = model.step(X, u[k], u[k + 1])
        np.testing.assert_allclose(sim[-1], X, rtol=1e-10, atol=1e-12)


class TestIdentification:
    def test_edmdc_recovers_an_exact_linear_map(self):
        rng = np.random.default_rng(3)
        n, m, q, N = 6, 2, 3, 400
        A = 0.5 * rng.standard_normal((n, n)) / np.sqrt(n)
        D, E = rng.standard_normal((n, m)), rng.standard_normal((n, q))
        x0, u0 = rng.standard_normal(n), rng.standard_normal(m)
        Xk, un, vn = rng.standard_normal((N, n)), rng.standard_normal((N, m)), \
            rng.standard_normal((N, q))
        v0 = vn.mean(axis=0)
        Xn = x0 + (Xk - x0) @ A.T + (un - u0) @ D.T + (vn - v0) @ E.T
        Al, Dh, Eh, v0h = fit_edmdc((Xk, un, vn, Xn), (x0, u0), ridge=0.0)
        for got, want in ((Al, A), (Dh, D), (Eh, E), (v0h, v0)):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11)

    def test_the_model_reproduces_its_own_reported_fit(self, ident, model, data):
        _, val, _ = data
        assert evaluate(ident.dictionary_model, [val]) == ident.dictionary_fit
        for key, value in ident.dictionary_fit.items():
            assert model.fit[key] == value
        # ... and the observer run by hand gives the stored observer fit.
        from evie_model.linsys import nrmse_fit

        X, _ = DictionaryObserver(model).run(val.y[:, :2], val.u)
        fit = nrmse_fit(val.y, X)
        assert fit[2] == pytest.approx(model.fit["observer/ground_force"], abs=1e-9)
        assert fit[3] == pytest.approx(model.fit["observer/drag_force"], abs=1e-9)
        # The dictionary form far ahead of the lifted N4SID model on the same data.
        assert model.fit["observer/ground_force"] >= 95.0
        assert model.fit["observer/ground_force"] > model.fit["feedthrough/observer/"
                                                              "ground_force"] + 20.0

    def test_noise_model_is_the_residuals_and_the_propagated_sensor_noise(self, model, data):
        est, _, _ = data
        X = model.lift(est.y, est.u)
        r = one_step_residuals(model, [X], [est.u])
        np.testing.assert_allclose(model.Q, r.T @ r / len(r), rtol=1e-10, atol=1e-300)
        # R_height = E{j_h j_h^T}, the derivative taken by finite differences here.
        d = model.dictionary
        h, w, T = est.y[:, 0], est.y[:, 1], est.u[:, 0]
        dh = 1e-9
        jg = (d.evaluate(h + dh, w, T) - d.evaluate(h - dh, w, T)) / (2 * dh)
        jh = np.column_stack([np.ones_like(h), np.zeros_like(h), jg])
        np.testing.assert_allclose(model.R_height, jh.T @ jh / len(h), rtol=1e-4,
                                   atol=1e-6 * np.abs(model.R_height).max())
        assert model.R_velocity[1, 1] == 1.0 and model.R_height[0, 0] == 1.0

    def test_n4sid_method_is_an_option(self, data):
        est, val, _ = data
        m = identify_dictionary([est], dt=DT, method="n4sid")
        assert m.method == "n4sid" and m.dictionary.input_size == 0
        X, _ = DictionaryObserver(m).run(val.y[:, :2], val.u)
        assert np.all(np.isfinite(X))


def reference_run(model: DictionaryModel, obs: DictionaryObserver, Ym, U):
    """The textbook predictor-corrector on the model's matrices and the observer's gain M,
    with the unknown force d as the last state (it acts as the external-force input, its
    input observables at the operating point's height)."""
    idx = np.array(model.measured)
    M = obs.gains.M
    d = model.dictionary
    fi = model.force_index
    X = np.empty((len(Ym), 4))
    post = None
    for k in range(len(Ym)):
        g = d.evaluate([Ym[k, 0]], [Ym[k, 1]], [U[k, 0]])[0]
        meas = np.concatenate([Ym[k], g])
        if post is None:  # the first prior: measured h, w, forces and g of the operating point
            prior = np.append(model.x0, 0.0)
            prior[:2] = Ym[k]
            prior[4:-1] = g
        else:
            v = d.input_observables([np.clip(Ym[k - 1, 0], *d.height_range)], [U[k, 1]])[0]
            v_d = d.input_observables([model.x0[0]], [post[-1]])[0]  # at the operating point
            Xp = (model.x0 + model.Al @ (post[:-1] - model.x0)
                  + model.Bl1 @ (U[k - 1] - model.u0) + model.D @ (U[k] - model.u0)
                  + model.E @ (v - model.v0) + (model.Bl1 + model.D)[:, fi] * post[-1]
                  + model.E @ v_d)
            prior = np.append(Xp, post[-1])
        post = prior + M @ (meas - prior[idx])
        X[k] = post[:4]
    return X


class TestObserver:
    def test_equals_the_batch_reference(self, model, data):
        _, val, run = data
        Ym = np.column_stack([run["meas_height"], run["meas_velocity"]])[:600]
        U = val.u[:600]
        obs = DictionaryObserver(model)
        X, _ = obs.run(Ym, U, X0=np.concatenate([Ym[0], model.x0[2:4],
                                                  model.dictionary.evaluate(
                                                      Ym[:1, 0], Ym[:1, 1], U[:1, 0])[0]]))
        Xr = reference_run(model, obs, Ym, U)
        np.testing.assert_allclose(X, Xr, rtol=1e-9, atol=1e-12)
        assert np.any(U[:, 1] != 0) and obs.disturbance != 0.0

    def test_a_nan_is_gated_before_the_dictionary(self, model, data):
        _, val, run = data
        Ym = np.column_stack([run["meas_height"], run["meas_velocity"]])[:200].copy()
        U = val.u[:200].copy()
        Ym[50] = (np.nan, 0.0)
        a = DictionaryObserver(model)
        X, nu = a.run(Ym, U)
        assert np.all(np.isfinite(X)) and np.isnan(nu[50]).all()
        b = DictionaryObserver(model)
        b.run(Ym[:50], U[:50])  # finite: the array pass, the same arithmetic to rounding
        np.testing.assert_allclose(b.update(Ym[50], U[50]), X[50], rtol=1e-12,
                                   atol=1e-15)  # gated: predicted
        assert b.gated_count == 1 and np.all(np.isfinite(b.snapshot()[0]))
        # A non-finite input takes the operating point's value instead.
        c1, c2 = DictionaryObserver(model), DictionaryObserver(model)
        x1 = c1.update(Ym[0], (np.nan, U[0, 1]))
        x2 = c2.update(Ym[0], (model.u0[0], U[0, 1]))
        np.testing.assert_array_equal(x1, x2)
        assert np.all(np.isfinite(c1.snapshot()[0]))

    def test_out_of_range_is_flagged_and_counted(self, model):
        obs = DictionaryObserver(model)
        lo, hi = model.dictionary.height_range
        u = model.u0
        obs.update((0.5 * (lo + hi), 0.0), u)
        assert not obs.out_of_range
        obs.update((hi + 1e-3, 0.0), u)
        assert obs.out_of_range and obs.out_of_range_count == 1
        obs.update((lo - 1e-4, 0.0), u)
        assert obs.out_of_range and obs.out_of_range_count == 2
        obs.update((0.5 * (lo + hi), 0.0), u)
        assert not obs.out_of_range and obs.out_of_range_count == 2

    def test_reset_lifts_four_values_through_the_dictionary(self, model):
        obs = DictionaryObserver(model)
        u = np.array([0.4, 0.0])
        obs.reset([2.5e-3, 0.01, 0.1, 0.0], u)
        X = obs.prior_state(u)
        np.testing.assert_allclose(X[:4], [2.5e-3, 0.01, 0.1, 0.0], atol=1e-15)
        np.testing.assert_allclose(X[4:], model.dictionary.evaluate([2.5e-3], [0.01],
                                                                    [0.4])[0], atol=1e-12)

    def test_refuses_an_unobservable_model_and_other_gains(self, model):
        n = model.n_states
        # Forces that never act on the measured states cannot be observed from them.
        Al = np.array(model.Al)
        Al[:, 2:4] = 0.0
        Al[2:4, :] = 0.0
        Al[2, 2] = Al[3, 3] = 0.5
        with pytest.raises(UnobservableError, match="not observable"):
            DictionaryObserver(model.with_(Al=Al))
        with pytest.raises(ObserverDesignError, match="Kalman gain only"):
            DictionaryObserver(model, ObserverConfig(gain="poles", poles=(0.5,) * 4))
        with pytest.raises(ObserverDesignError, match="D = 0"):
            DictionaryObserver(model, ObserverConfig(feedthrough=False))
        with pytest.raises(ObserverDesignError, match=f"{n} \\(diagonal\\)"):
            DictionaryObserver(model, ObserverConfig(process_noise=(1.0,) * 4))

    def test_error_dynamics_are_stable(self, model):
        obs = DictionaryObserver(model)
        assert np.max(np.abs(obs.gains.poles)) < 1.0
        # the lifted state and the unknown force, corrected by h, w and the observables
        assert obs.gains.M.shape == (model.n_states + 1, model.n_states - 2)
        plain = DictionaryObserver(model, ObserverConfig(disturbance_rate=0.0))
        assert plain.gains.M.shape == (model.n_states, model.n_states - 2)

    def test_an_unknown_constant_force_is_estimated(self, model):
        # At rest at 2.5 mm under the operating point's thrust, the model's own steady
        # state; an unknown 0.05 N then shifts it: the disturbance estimate picks it up.
        obs = DictionaryObserver(model)
        u = np.array([model.u0[0], 0.0])
        for _ in range(3):
            obs.update((2.5e-3, 0.0), u)
        d0 = obs.disturbance
        ref = DictionaryObserver(model)
        known = np.array([model.u0[0], 0.05])
        for _ in range(3):
            ref.update((2.5e-3, 0.0), known)
        # the same measurements with a known push of 0.05 N: d differs by about that much
        for _ in range(600):
            obs.update((2.5e-3, 0.0), u)
            ref.update((2.5e-3, 0.0), known)
        assert obs.disturbance - ref.disturbance == pytest.approx(0.05, rel=0.05)
        assert abs(d0) < 0.05


class TestRuntime:
    def test_an_update_out_of_range_is_degraded_and_counted(self, model):
        # No innovation threshold and no gate (the heights repeat, and one jumps): the status
        # is the range alone.
        cfg = RuntimeConfig(thrust_coefficient=KT, sensor_timeout=10.0,
                            innovation_threshold=1e12,
                            gate=GateConfig(spike_gate=0.0, stuck_samples=0))
        rt = ObserverRuntime(DictionaryObserver(model), cfg)
        lo, hi = model.dictionary.height_range
        heights = [2.5e-3] * 5 + [hi + 2e-3] + [2.5e-3] * 3
        statuses = []
        for k, h in enumerate(heights, start=1):
            t = k * DT_NS
            rt.add_pump_voltage(t - DT_NS, 12.0, t)
            assert rt.add_measurement(t, h, 0.0, t, t) is None
            (est,) = rt.poll(t, t)
            statuses.append(est.status)
        assert statuses[5] is Status.DEGRADED
        assert all(s is Status.OK for i, s in enumerate(statuses) if i != 5)
        assert rt.counts["out_of_range"] == 1
