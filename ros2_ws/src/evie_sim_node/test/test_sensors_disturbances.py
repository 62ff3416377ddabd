"""Sensors (seeded noise, rate, latency) and external forces (pushes, offsets)."""

import numpy as np
import pytest

from evie_sim_node.disturbances import ExternalForce, Push
from evie_sim_node.errors import ParameterError
from evie_sim_node.sensors import Sensor, SensorParams, measure_series


class TestSensor:
    def test_seeded_noise_statistics_and_reproducibility(self):
        def run(seed):
            s = Sensor(SensorParams(), np.random.default_rng(seed), 1e-3)
            return np.array([[m.height, m.velocity] for k in range(4000)
                             for m in s.step(k * 1e-3, 2e-3, 0.0)])
        a, b, c = run(7), run(7), run(8)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c)
        assert np.std(a[:, 0]) == pytest.approx(5e-5, rel=0.05)
        assert np.mean(a[:, 0]) == pytest.approx(2e-3, abs=3e-6)
        assert np.std(a[:, 1]) == pytest.approx(2e-3, rel=0.05)

    def test_rate_and_latency(self):
        s = Sensor(SensorParams(rate_hz=100.0, latency=0.005, height_noise=0.0,
                                velocity_noise=0.0), np.random.default_rng(0), 1e-3)
        delivered = {}
        for k in range(100):
            for m in s.step(k * 1e-3, float(k), 0.0):
                delivered[k] = m
        assert sorted(delivered) == list(range(5, 100, 10))
        m = delivered[15]
        assert m.stamp == pytest.approx(0.010) and m.height == 10.0
        assert m.height_variance == 0.0

    def test_measure_series(self):
        t = np.arange(1000) * 1e-3
        out = measure_series(t, np.zeros(1000), np.zeros(1000),
                             SensorParams(rate_hz=250.0, latency=0.002),
                             np.random.default_rng(1))
        assert out["stamp"].size == 250
        np.testing.assert_allclose(out["arrival"] - out["stamp"], 0.002)

    def test_bad_sensor_params(self):
        with pytest.raises(ParameterError, match="latency"):
            SensorParams(latency=-1.0)
        with pytest.raises(ParameterError, match="height_noise"):
            SensorParams(height_noise=float("nan"))


class TestExternalForce:
    def test_pushes_and_offsets(self):
        f = ExternalForce(constant=0.1)
        f.add_push(1.0, 0.1, -5.0)
        f.add_offset(2.0, 0.05)  # buoyancy change
        assert f.at(0.5) == pytest.approx(0.1)
        assert f.at(1.0) == pytest.approx(-4.9)
        assert f.at(1.1) == pytest.approx(0.1)  # end is exclusive
        assert f.at(3.0) == pytest.approx(0.15)
        t = np.array([0.5, 1.05, 3.0])
        np.testing.assert_allclose(f.sample(t), [f.at(x) for x in t])
        assert f.active_pushes(1.05) == 1
        f.prune(1.5)
        assert f.pushes == () and f.at(3.0) == pytest.approx(0.15)

    def test_bad_push(self):
        with pytest.raises(ParameterError, match="duration"):
            Push(0.0, 0.0, 1.0)
        with pytest.raises(ParameterError, match="force"):
            Push(0.0, 1.0, float("inf"))
