"""Core tests of the estimates' uncertainty and the online model check (no ROS): the error
model and its file form, its fit on held-out data, the windowed check, and the runtime's
bands and MISMATCH status on the shipped model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from evie_estimator.errors import ObserverDesignError
from evie_estimator.identification.error_fit import HeldOutRun, fit_error_model
from evie_estimator.observers.model_check import (
    VOLTAGE_MARGIN,
    CheckConfig,
    ModelCheck,
    input_band,
    null_moments,
    window_statistics,
)
from evie_estimator.observers.runtime import ObserverRuntime
from evie_estimator.observers.trust import error_model_of
from evie_model.error_model import FEATURES, ErrorModel, feature_matrix
from evie_model.errors import ModelError, ModelFileError
from evie_model.model_file import load_model, resolve_model_path, save_model
from evie_model.status import Status

NF = len(FEATURES)


def _error_model(check: dict | None = None) -> ErrorModel:
    coef = np.zeros((4, NF))
    coef[3, 0] = 1e-4  # drag error grows with velocity
    return ErrorModel(coef, np.ones(4), np.full(4, 0.9), np.zeros((2, NF)), np.ones(2),
                      check or {}, {"samples": 1000})


class TestErrorModel:
    def test_round_trip_through_plain_values(self):
        em = _error_model({"windows": [50, 100], "mean": [96.0, 196.0], "var": [200.0, 400.0]})
        back = ErrorModel.from_dict(em.to_dict())
        np.testing.assert_array_equal(back.output_coef, em.output_coef)
        np.testing.assert_array_equal(back.output_scale, em.output_scale)
        assert back.check == em.check and back.summary == {"samples": 1000}

    def test_variance_is_the_weighed_filter_variance_plus_the_features(self):
        em = _error_model()
        psi = np.zeros(NF)
        psi[0] = 4.0  # (w / 10 mm/s)^2: w = 20 mm/s
        var = em.output_variance(psi, np.full(4, 1e-4))
        np.testing.assert_allclose(var, 0.81 * np.array([1e-4, 1e-4, 1e-4, 1e-4 + 4e-4]))

    @pytest.mark.parametrize("doc, match", [
        ({"features": ["one"]}, "features must be"),
        ({"features": list(FEATURES), "feature_scales": {}}, "feature_scales"),
    ])
    def test_a_foreign_feature_set_is_refused(self, doc, match):
        with pytest.raises(ModelError, match=match):
            ErrorModel.from_dict(doc)

    def test_negative_coefficients_are_refused(self):
        with pytest.raises(ModelError, match="finite and >= 0"):
            ErrorModel(-np.ones((4, NF)), np.ones(4), np.ones(4), np.zeros((2, NF)), np.ones(2))

    def test_the_push_memory_decays_with_its_time_constant(self):
        X = np.zeros((200, 4))
        push = np.zeros(200)
        push[10] = 2.0
        psi = feature_matrix(X, push, 0.01)
        memory = psi[:, FEATURES.index("after_push")]
        assert memory[10] == pytest.approx(4.0)
        assert memory[60] == pytest.approx(4.0 * math.exp(-0.5 / 0.5))  # 0.5 s later


class TestModelFile:
    def test_the_shipped_model_carries_an_error_model_per_form(self):
        model = load_model(resolve_model_path("default"))
        assert set(model.uncertainty) == {"dictionary"}
        assert set(model.lifted.uncertainty) == {"feedthrough", "paper"}
        em = model.uncertainty["dictionary"]
        assert em.check["windows"] and all(s > 0 for s in em.output_scale)

    def test_saved_and_loaded_unchanged(self, tmp_path):
        model = load_model(resolve_model_path("default"))
        path = save_model(model, tmp_path / "m.yaml")
        back = load_model(path)
        np.testing.assert_array_equal(back.uncertainty["dictionary"].output_coef,
                                      model.uncertainty["dictionary"].output_coef)
        assert "uncertainty:" in path.read_text()

    def test_a_model_without_one_loads_and_says_so(self, tmp_path):
        model = load_model(resolve_model_path("default"))
        old = model.with_(uncertainty={}, lifted=model.lifted.with_(uncertainty={}))
        back = load_model(save_model(old, tmp_path / "old.yaml"))
        assert back.uncertainty == {}
        em, note = error_model_of(back, "dictionary")
        assert "no error model" in note
        rms = back.fit["observer_rms/drag_force"]
        assert em.output_variance(np.zeros(NF), np.zeros(4))[3] == pytest.approx(rms**2)

    def test_a_broken_error_model_names_the_key(self, tmp_path):
        path = save_model(load_model(resolve_model_path("default")), tmp_path / "m.yaml")
        path.write_text(path.read_text().replace("output_scale:", "output_scalex:", 1))
        with pytest.raises(ModelFileError, match="uncertainty"):
            load_model(path)


class TestFit:
    def test_it_recovers_a_heteroscedastic_error_and_scales_to_95_percent(self):
        rng = np.random.default_rng(3)
        n = 20_000
        w = rng.uniform(-0.03, 0.03, n)  # the previous estimate's velocity drives the error
        X = np.zeros((n, 4))
        X[:, 1] = np.roll(w, -1)  # row k's feature comes from X[k - 1]
        psi_w = (w / 0.01) ** 2
        sd = np.sqrt(1e-6 + 1e-4 * psi_w)
        y = X + np.column_stack([rng.normal(0, 1e-5, n), rng.normal(0, 1e-4, n),
                                 rng.normal(0, 1e-3, n), rng.normal(0, 1.0, n) * sd])
        run = HeldOutRun(y=y, estimate=X, innovation=rng.standard_normal((n, 2)) * 1e-3,
                         push=np.zeros(n), variance=np.array([1e-10, 1e-8, 1e-6, 1e-6]),
                         innovation_variance=np.array([1e-6, 1e-6]), dt=0.01)
        em = fit_error_model([run])
        assert em.output_coef[3, 0] == pytest.approx(1e-4, rel=0.1)
        # the +-2 sigma band holds 95 % of the errors it was fitted on
        Phi = feature_matrix(X, np.zeros(n), 0.01)
        var = em.output_scale[3] ** 2 * (em.output_filter[3] * run.variance[3]
                                         + Phi @ em.output_coef[3])
        inside = np.abs(X[100:, 3] - y[100:, 3]) <= 2.0 * np.sqrt(var[100:])
        assert np.mean(inside) == pytest.approx(0.95, abs=0.01)
        assert em.summary["samples"] == n - 100

    def test_too_few_samples_give_none(self):
        z = np.zeros((150, 4))
        run = HeldOutRun(z, z, np.zeros((150, 2)), np.zeros(150), np.ones(4), np.ones(2), 0.01)
        assert fit_error_model([run]) is None


class TestCheck:
    def test_the_recursion_equals_the_batch_statistic(self):
        rng = np.random.default_rng(1)
        z = rng.standard_normal((1500, 2))
        out = rng.random(1500) < 0.01
        check = ModelCheck(CheckConfig(window=1.0, warmup=0.0), 0.01)
        T = []
        for (a, b), o in zip(z, out, strict=True):
            check.update(a, b, bool(o))
            T.append(check.statistic)
        np.testing.assert_allclose(T[99:], window_statistics(z, 100, out, 50), atol=1e-9)

    def test_unit_noise_meets_its_null_moments(self):
        z = np.random.default_rng(2).standard_normal((200_000, 2))
        T = window_statistics(z, 100)
        mean, var = null_moments(100)
        assert T.mean() == pytest.approx(mean, rel=0.01)
        assert T.var() == pytest.approx(var, rel=0.1)

    def test_the_threshold_follows_the_false_alarm_rate(self):
        rare = ModelCheck(CheckConfig(false_alarm_rate=0.1), 0.01)
        often = ModelCheck(CheckConfig(false_alarm_rate=10.0), 0.01)
        assert rare.threshold > often.threshold
        # Gaussian innovations: T is chi^2 with 2 (W - 2) dof, the quantile of p = 1 s / 1 h
        mean, var = null_moments(100)
        expected = var / (2 * mean) * stats.chi2.isf(1.0 / 3600.0, 2 * mean**2 / var)
        assert ModelCheck(CheckConfig(false_alarm_rate=1.0), 0.01).threshold == \
            pytest.approx(expected)
        assert expected == pytest.approx(stats.chi2.isf(1.0 / 3600.0, 196))
        assert math.isinf(ModelCheck(CheckConfig(false_alarm_rate=0.0), 0.01).threshold)

    def test_a_bias_and_its_decay_do_not_alarm_a_spread_does(self):
        rng = np.random.default_rng(4)
        check = ModelCheck(CheckConfig(warmup=0.0), 0.01)
        for k in range(300):  # an unknown force: innovations biased, decaying
            check.update(rng.standard_normal() + 3.0 * math.exp(-k / 80), rng.standard_normal())
            assert not check.alarm
        alarmed = []
        for _ in range(150):  # the dynamics misfit: innovations twice as wide
            alarmed.append(check.update(2.0 * rng.standard_normal(), 2.0 * rng.standard_normal()))
        assert any(alarmed) and check.reason == "innovations" and check.alarms == 1

    def test_a_whole_window_outside_the_region_alarms(self):
        check = ModelCheck(CheckConfig(warmup=0.0), 0.01)
        for _ in range(99):
            assert not check.update(0.0, 0.0, True)
        assert check.update(0.0, 0.0, True) and check.reason == "out_of_region"

    def test_the_voltage_band_is_the_identified_voltages_widened_in_the_inputs_units(self):
        region = (9.0, 13.0)
        judge = CheckConfig(outside_voltage="judge", voltage_region=region)
        assert input_band(judge, ("thrust",), 2e-3) is None
        assert input_band(CheckConfig(outside_voltage="skip"), ("thrust",), 2e-3) is None
        # auto: skip on a model identified short of a closed loop's 9 to 15 V, else judge
        assert input_band(CheckConfig(voltage_region=region), ("thrust",), 2e-3) is not None
        assert input_band(CheckConfig(voltage_region=(8.5, 15.5)), ("thrust",), 2e-3) is None
        skip = CheckConfig(outside_voltage="skip", voltage_region=region)
        i, lo, hi = input_band(skip, ("external_force", "thrust"), 2e-3)
        assert i == 1
        assert lo == pytest.approx(2e-3 * (9.0 - VOLTAGE_MARGIN) ** 2)
        assert hi == pytest.approx(2e-3 * (13.0 + VOLTAGE_MARGIN) ** 2)
        assert input_band(skip, ("voltage",), 2e-3) == (0, 9.0 - VOLTAGE_MARGIN,
                                                       13.0 + VOLTAGE_MARGIN)
        with pytest.raises(ObserverDesignError, match="outside_voltage must be one of"):
            CheckConfig(outside_voltage="ignore")

    def test_no_alarm_during_the_warmup(self):
        check = ModelCheck(CheckConfig(warmup=3.0), 0.01)
        for _ in range(299):
            assert not check.update(10.0, -10.0)
        assert not check.ready
        check.update(0.0, 0.0)
        assert check.ready


class TestRuntime:
    """The shipped model's observer, fed a consistent and a biased record."""

    @pytest.fixture
    def runtime(self):
        from evie_estimator.observers.config import build_observer, resolve_values

        # the records are noise-free: every height repeats, which the measurement gate takes
        # for a stuck sensor
        v = resolve_values({"external_force_topic": "evie/truth", "stuck_samples": 0})
        return build_observer(v, load_model(resolve_model_path("default"))).runtime()

    @staticmethod
    def _feed(rt: ObserverRuntime, heights: np.ndarray, volts: float = 12.0) -> list:
        out = []
        for k, h in enumerate(heights):
            t = k * 10_000_000
            rt.add_pump_voltage(t - 10_000_000, volts, t)
            rt.add_external_force(t, 0.0, t)
            rt.add_measurement(t, float(h), float(np.gradient(heights)[k] / 0.01), t, 0)
            out += rt.poll(t, 0)
        return out

    def test_every_estimate_has_finite_bands(self, runtime):
        est = self._feed(runtime, np.full(300, 2.9e-3))
        std = np.array([e.std for e in est])
        assert np.all(np.isfinite(std)) and np.all(std > 0)
        assert std[-1, 2] < 0.02 and std[-1, 3] < 0.1  # [N]: narrow at rest

    def test_a_prediction_widens_the_band(self, runtime):
        self._feed(runtime, np.full(200, 2.9e-3))
        trust = runtime.trust
        assert np.all(trust.predicted_std(10) > trust.std)

    def test_innovations_the_model_cannot_explain_raise_mismatch(self, runtime):
        rng = np.random.default_rng(5)
        h = 2.9e-3 + 0.4e-3 * rng.standard_normal(900)  # 8 times the sensor's noise
        est = self._feed(runtime, h)
        status = [e.status for e in est]
        # after the 4 s warm-up, not before
        assert Status.MISMATCH in status[400:] and Status.MISMATCH not in status[:399]
        assert runtime.trust.check.alarms >= 1

    @pytest.mark.parametrize("mode, volts, reason", [
        ("judge", 12.0, "innovations"), ("skip", 12.0, "innovations"),
        ("judge", 5.0, "innovations"), ("skip", 5.0, "out_of_region"),
        ("auto", 5.0, "innovations")])  # auto judges the shipped model: it covers 9 to 15 V
    def test_skip_leaves_the_samples_outside_the_identified_voltages_unjudged(
            self, mode, volts, reason):
        from evie_estimator.observers.config import build_observer, resolve_values

        # the shipped model was identified on 8.5 to 15.5 V: 5 V lies outside
        v = resolve_values({"external_force_topic": "evie/truth", "stuck_samples": 0,
                            "model_check.outside_voltage": mode})
        rt = build_observer(v, load_model(resolve_model_path("default"))).runtime()
        h = 2.9e-3 + 0.4e-3 * np.random.default_rng(5).standard_normal(900)
        status = [e.status for e in self._feed(rt, h, volts)]
        assert Status.MISMATCH in status[400:]
        check = rt.trust.check
        assert check.reason == reason
        # skipped: the window held no judged innovation at all
        assert (check.statistic == 0.0) == (reason == "out_of_region")

    def test_a_rate_of_zero_switches_the_check_off(self):
        from evie_estimator.observers.config import build_observer, resolve_values

        v = resolve_values({"external_force_topic": "evie/truth",
                            "model_check.false_alarm_rate": 0.0})
        rt = build_observer(v, load_model(resolve_model_path("default"))).runtime()
        h = 2.9e-3 + 0.4e-3 * np.random.default_rng(5).standard_normal(900)
        assert Status.MISMATCH not in {e.status for e in self._feed(rt, h)}
