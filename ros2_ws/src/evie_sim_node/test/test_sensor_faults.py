"""The gap sensor's faults: spikes, dropouts, stuck readings, a bias step, the maximum range;
their rates, their seeding, and a fault-free run unchanged to the bit."""

import hashlib
import math
import struct

import numpy as np
import pytest

from evie_model.plant_params import PlantParams
from evie_ros_common.robot import RANGE_RATE_HZ, SLOPE_WINDOW
from evie_sim_node.errors import ParameterError, SimError
from evie_sim_node.runtime import SimRuntime, StepConfig
from evie_sim_node.sensor_faults import (
    SENSOR_BIAS,
    SENSOR_CAPPED,
    SENSOR_DROPOUT,
    SENSOR_SPIKE,
    SENSOR_STUCK,
    SensorFaults,
)
from evie_sim_node.sensors import Sensor, SensorParams
from evie_sim_node.sim_config import build_setup, make_runtime

DT = 0.01  # the shipped scenarios' 100 Hz
T = 1.0 / RANGE_RATE_HZ
N = SLOPE_WINDOW
S = N * (N * N - 1) / 12.0  # sum of (i - (N - 1) / 2)^2 over the window: 665


def _samples(faults, truth=lambda t: (3e-3, 0.0), seconds=2.0, seed=1, noise=True, dt=DT):
    """(t, height, velocity, fault bits, height error, velocity error) of every sample."""
    params = SensorParams(faults=faults) if noise else SensorParams(
        height_noise=0.0, velocity_noise=0.0, faults=faults)
    sensor = Sensor(params, np.random.default_rng(seed), dt)
    rows = []
    for k in range(round(seconds / dt)):
        t = k * dt
        (m,) = sensor.step(t, *truth(t))
        rows.append((t, m.height, m.velocity, *sensor.sample))
    return np.array(rows)


class TestWithoutFaults:
    def test_the_samples_are_those_of_the_code_before_the_faults(self):
        """A stored figure: the truth and every measurement of a 5 s open-loop run with a push,
        hashed; the same digest as before the faults existed (main at bdfd536)."""
        rt = SimRuntime(PlantParams(net_weight=0.315), StepConfig(dt=DT, pump_timeout=0.0),
                        SensorParams(), np.random.default_rng(7), (2.7e-3, 0.0))
        rt.request_push(-3.0, 0.1, 1.0)
        vals = []
        for _ in range(500):
            truth, due = rt.step()
            vals += [truth.height, truth.velocity] + [x for m in due
                                                      for x in (m.height, m.velocity)]
        digest = hashlib.sha256(struct.pack(f"{len(vals)}d", *vals)).hexdigest()[:16]
        assert digest == "03e31c782901d252"

    def test_the_noise_is_the_generators_draws_one_pair_a_sample(self):
        rows = _samples(SensorFaults(), seconds=1.0, seed=3)
        z = np.random.default_rng(3).standard_normal((100, 2))
        np.testing.assert_array_equal(rows[:, 1], 3e-3 + 5e-5 * z[:, 0])
        np.testing.assert_array_equal(rows[:, 2], 0.0 + 1.939e-3 * z[:, 1])
        assert not rows[:, 3].any()

    def test_faults_that_touch_nothing_leave_every_sample_as_it_was(self):
        # a maximum range far above the gap and a bias step after the run
        quiet = SensorFaults(max_range=0.05, bias_time=100.0, bias_step=1e-3)
        assert quiet.active
        np.testing.assert_array_equal(_samples(quiet)[:, 1:3],
                                      _samples(SensorFaults())[:, 1:3])


class TestSpikes:
    def test_rate_size_and_sign_at_the_sensors_own_rate(self):
        # sampled at 1 kHz every sample's height is one reading
        rows = _samples(SensorFaults(spike_rate=0.01, spike_size=5e-3), seconds=20.0,
                        dt=T, seed=5)
        dh = rows[:, 4]
        spiked = np.abs(dh) > 2.5e-3
        n = spiked.size
        assert abs(spiked.mean() - 0.01) < 4 * math.sqrt(0.01 * 0.99 / n)
        np.testing.assert_allclose(np.abs(dh[spiked]), 5e-3, atol=5 * 5e-5)
        assert 0.4 < np.mean(dh[spiked] > 0) < 0.6
        assert np.all(rows[spiked, 3].astype(int) & SENSOR_SPIKE)

    def test_a_spike_shows_in_the_velocity_of_two_samples_with_the_slopes_weights(self):
        """Noise-free: a 100 Hz sample's velocity error is size (i - 9.5) / (S T) for a spike
        at position i of its window, so each spike gives two errors of opposite sign."""
        rows = _samples(SensorFaults(spike_rate=0.01, spike_size=5e-3), seconds=4.0,
                        noise=False)
        dw = rows[:, 5]
        per_position = 5e-3 / (S * T)  # 7.52 mm/s a position
        hit = np.abs(dw) > 1e-12
        ratio = np.abs(dw[hit]) / per_position
        # half-integer weights (single spikes) or sums of them (two spikes in a window)
        assert np.all(np.abs(ratio * 2 - np.round(ratio * 2)) < 1e-6)
        assert np.abs(dw).max() <= 2 * 9.5 * per_position + 1e-9
        assert 0.1 < hit.mean() < 0.25  # about 20 readings' worth of windows at 1 %
        flagged = rows[:, 3].astype(int) & SENSOR_SPIKE > 0
        assert np.all(flagged[hit]) and np.mean(np.abs(rows[:, 4]) > 1e-3) < 0.03


class TestDropouts:
    def test_no_echo_is_reported_as_rep_117_says_and_the_rate_holds(self):
        f = SensorFaults(dropout_rate=0.5, dropout_length=0.1)
        rows = _samples(f, seconds=100.0, seed=9)
        gone = ~np.isfinite(rows[:, 1])
        assert np.all(rows[gone, 1] == math.inf) and np.all(np.isnan(rows[gone, 2]))
        assert np.all(rows[gone, 3].astype(int) & SENSOR_DROPOUT)
        assert np.all(np.isnan(rows[gone, 4]))  # the truth has no error for no reading
        starts = np.count_nonzero(gone[1:] & ~gone[:-1])
        # exponential gaps of mean 2 s between 0.1 s dropouts: about 100 / 2.1 of them
        assert 30 < starts < 65
        # each one 10 samples, or 11 when the slope has under half its window after it (or
        # two of them close enough to run together)
        lengths = np.diff(np.flatnonzero(np.diff(gone.astype(int))))[::2]
        assert lengths.min() >= 10 and np.mean(np.isin(lengths, (10, 11))) > 0.9

    def test_a_slope_over_a_part_of_its_window_has_its_larger_noise(self):
        f = SensorFaults(dropout_rate=0.5, dropout_length=0.1)
        sensor = Sensor(SensorParams(faults=f), np.random.default_rng(9), DT)
        variances = set()
        for k in range(4000):
            (m,) = sensor.step(k * DT, 3e-3, 0.0)
            if math.isfinite(m.height):
                variances.add(round(m.velocity_variance / 1.939e-3**2, 6))
        # the full window (1) and windows of 10 to 19 readings: N (N^2 - 1) / (n (n^2 - 1))
        ratios = {round(N * (N**2 - 1) / (n * (n**2 - 1)), 6) for n in range(10, N + 1)}
        assert variances <= ratios and 1.0 in variances and max(variances) > 5.0


class TestStuckBiasRange:
    def test_a_stuck_reading_repeats_bit_for_bit_and_its_slope_is_flat(self):
        f = SensorFaults(stuck_times=(1.0,), stuck_lengths=(0.5,))
        rows = _samples(f, truth=lambda t: (3e-3 + 1e-3 * t, 1e-3))
        t = rows[:, 0]
        during = (t >= 1.0) & (t < 1.5)
        assert len(set(rows[during, 1])) == 1  # one value, to the bit
        flat = (t >= 1.0 + N * T) & (t < 1.5)
        assert np.all(rows[flat, 2] == 0.0)
        assert np.all(rows[during, 3].astype(int) & SENSOR_STUCK)
        assert not rows[t >= 1.5 + N * T, 3].any()  # over once its readings have left
        assert rows[during, 1][0] == pytest.approx(3e-3 + 1e-3, abs=3e-4)

    def test_the_bias_step_offsets_every_reading_from_its_time_on(self):
        f = SensorFaults(bias_time=1.0, bias_step=3e-4)
        rows, clean = _samples(f, noise=False), _samples(SensorFaults(), noise=False)
        t = rows[:, 0]
        after = t >= 1.0 + N * T
        np.testing.assert_allclose(rows[after, 1] - clean[after, 1], 3e-4, rtol=0, atol=1e-15)
        assert np.all(rows[after, 2] == 0.0)
        assert np.all(rows[t >= 1.0, 3].astype(int) & SENSOR_BIAS)
        assert not rows[t < 1.0, 3].any()
        step = (t >= 1.0) & ~after  # the slope sees the step: a velocity transient
        assert np.abs(rows[step, 2]).max() > 10e-3

    def test_readings_beyond_the_maximum_range_read_it(self):
        f = SensorFaults(max_range=10e-3)
        rows = _samples(f, truth=lambda t: (5e-3 + 5e-3 * t, 5e-3))
        far = rows[:, 0] > 1.1
        assert np.all(rows[far, 1] == 10e-3) and np.all(rows[:, 1] <= 10e-3)
        assert np.all(rows[far, 3].astype(int) & SENSOR_CAPPED)


class TestSeeding:
    FAULTS = SensorFaults(spike_rate=0.01, spike_size=5e-3, dropout_rate=1.0,
                          dropout_length=0.05)

    def test_a_seed_gives_one_run_and_another_another(self):
        a, b, c = (_samples(self.FAULTS, seed=s) for s in (4, 4, 5))
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a[:, 3], c[:, 3])

    def test_each_fault_has_its_own_stream(self):
        """Spikes fall on the same readings with or without dropouts (and the noise is the
        fault-free run's wherever no fault touches a sample)."""
        both = _samples(self.FAULTS, seed=4)
        spikes = _samples(SensorFaults(spike_rate=0.01, spike_size=5e-3), seed=4)
        clean = _samples(SensorFaults(), seed=4)
        ok = both[:, 3] == 0
        np.testing.assert_array_equal(both[ok, 1:3], clean[ok, 1:3])
        echo = np.isfinite(both[:, 1]) & (both[:, 3].astype(int) & SENSOR_DROPOUT == 0)
        near = np.convolve(~np.isfinite(both[:, 1]), np.ones(5), "same") > 0
        keep = echo & ~near  # windows untouched by a dropout
        np.testing.assert_array_equal(both[keep, 1:3], spikes[keep, 1:3])


class TestSetup:
    def test_the_runtime_reports_the_faults_in_the_truth(self):
        setup = build_setup({"rate_hz": 100.0, "seed": 3, "net_weight": 0.315,
                             "initial_height": 2.7e-3, "pump_timeout": 0.0,
                             "sensor_stuck_times": [0.5], "sensor_stuck_lengths": [0.2],
                             "sensor_dropout_rate": 2.0, "sensor_dropout_length": 0.05})
        rt = make_runtime(setup)
        first = rt.initial_measurement()
        assert rt.truth().measured_height_error == pytest.approx(first.height - 2.7e-3)
        rows = []
        for _ in range(100):
            truth, (m,) = rt.step()
            rows.append((truth.sensor_fault, truth.measured_height_error, m.height - truth.height))
        bits = np.array([r[0] for r in rows])
        assert np.any(bits & SENSOR_STUCK) and np.any(bits & SENSOR_DROPOUT)
        ok = np.isfinite([r[2] for r in rows])
        np.testing.assert_array_equal(np.array([r[1] for r in rows])[ok],
                                      np.array([r[2] for r in rows])[ok])

    @pytest.mark.parametrize(("values", "match"), [
        ({"sensor_spike_rate": 2.0}, r"sensor_spike_rate must be in \[0, 1\], got 2"),
        ({"sensor_stuck_times": [1.0, 2.0]}, "sensor_stuck_lengths: needs one length per stuck "
                                             "time: 2 times, 1 lengths"),
        ({"sensor_bias_step": 1.0}, r"sensor_bias_step must be in \[-0.1, 0.1\]"),
        ({"sensor_stuck_lengths": []}, "sensor_stuck_lengths needs 1 to 1,000 values"),
        ({"sensor_dropout_rate": -1.0}, "sensor_dropout_rate"),
    ])
    def test_bad_values_are_refused_in_one_line_naming_the_parameter(self, values, match):
        with pytest.raises(SimError, match=match) as info:
            build_setup(values)
        assert "\n" not in str(info.value)

    def test_the_faults_refuse_what_they_cannot_be(self):
        with pytest.raises(ParameterError, match="spike_rate"):
            SensorFaults(spike_rate=float("nan"))
        with pytest.raises(ParameterError, match="window"):
            SensorFaults(window=1)
        assert SensorFaults(stuck_times=(1.0, 2.0), stuck_lengths=(0.0, 0.5)).stuck_times \
            == (2.0,)  # a zero-length episode is none
