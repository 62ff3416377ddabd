"""The measurement gate: a spike rejected, pushes of 1 to 5 N kept, a stuck sensor flagged, a
sample without an echo predicted; on the shipped model, fed by the simulator's sensor."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.config import make_estimator, resolve_values, runtime_config
from evie_estimator.observers.measurement_gate import GateConfig, MeasurementGate
from evie_estimator.observers.runtime import ObserverRuntime
from evie_model.model_file import load_model, resolve_model_path
from evie_model.plant_params import PlantParams
from evie_model.status import Status
from evie_ros_common.robot import K_THRUST
from evie_sim_node.runtime import SimRuntime, StepConfig
from evie_sim_node.sensor_faults import SENSOR_DROPOUT, SENSOR_SPIKE, SensorFaults
from evie_sim_node.sensors import SensorParams

DT = 0.01
VOLTAGE = 12.0
#: The shipped model's robot (its excitation's weight) and its film at 12 V.
PLANT = PlantParams(net_weight=0.315)
FILM = 2.698e-3
#: Pushes toward the surface, 1 to 5 N for 50 ms, 0.8 s apart.
PUSHES = [(1.0 + 0.8 * i, -float(f), 0.05) for i, f in enumerate(range(1, 6))]


@pytest.fixture(scope="module")
def model():
    return load_model(resolve_model_path("default"))


@dataclass
class Run:
    runtime: ObserverRuntime
    t: np.ndarray
    X: np.ndarray            # the published estimates, (n, 4)
    truth: np.ndarray        # true h, w, Fg, Fd
    fault: np.ndarray        # the truth's sensor_fault bits
    fresh: np.ndarray
    status: np.ndarray

    def verdicts(self, kind: str) -> np.ndarray:
        """Sample times [s] the gate gave ``kind``."""
        return np.array([s * 1e-9 for s, k in self.runtime.gate.recent if k == kind])


def _run(model, faults=None, pushes=(), known=False, seconds=5.0, seed=2,
         observer=None, tamper=None) -> Run:
    """Open loop at 12 V, the simulator's sensor into the observer's runtime as the nodes wire
    them; ``tamper(k, height, velocity)`` may change sample k's measurement."""
    v = resolve_values({**(observer or {}),
                        "external_force_topic": "evie/truth" if known else ""})
    rt = ObserverRuntime(make_estimator(v, model), runtime_config(v, K_THRUST),
                         "sample" if known else None)
    sim = SimRuntime(PLANT, StepConfig(dt=DT, pump_timeout=0.0, initial_voltage=VOLTAGE),
                     SensorParams(faults=faults or SensorFaults()), np.random.default_rng(seed),
                     (FILM, 0.0))
    for start, force, duration in pushes:
        assert sim.request_push(force, duration, start)[0]
    rows = []
    m = sim.initial_measurement()
    truth = sim.truth()
    for k in range(round(seconds / DT)):
        t_ns = round(truth.t * 1e9)
        h, w = (m.height, m.velocity) if tamper is None else tamper(k, m.height, m.velocity)
        if k:
            rt.add_pump_voltage(t_ns - round(DT * 1e9), VOLTAGE, t_ns)
        rt.add_external_force(t_ns, truth.external_force, t_ns)
        rt.add_measurement(t_ns, h, w, t_ns, t_ns)
        (est,) = rt.poll(t_ns, t_ns)
        rows.append((truth.t, *est.X, truth.height, truth.velocity, truth.ground_force,
                     truth.drag_force, truth.sensor_fault, est.fresh, int(est.status)))
        sim.command(VOLTAGE)
        truth, (m,) = sim.step()
    a = np.array(rows)
    return Run(rt, a[:, 0], a[:, 1:5], a[:, 5:9], a[:, 9].astype(int), a[:, 10].astype(bool),
               a[:, 11].astype(int))


def _in_pushes(t: np.ndarray, after: float = 0.5) -> np.ndarray:
    """Samples from each push's start until ``after`` seconds after its end."""
    return np.any([(t >= s) & (t <= s + d + after) for s, _, d in PUSHES], axis=0)


class TestSpikes:
    def test_a_spike_is_predicted_and_leaves_no_trace(self, model):
        """A 5 mm multipath reading at 2 s, as the driver reports it (the height, and the
        velocity through the newest reading's slope weight 14.3 /s): the gate predicts that
        sample, and from the next one on the estimates are the clean run's to the noise (that
        run filtered the sample); without the gate the same reading moves Fd by a quarter of
        a newton."""
        k_spike = 200

        def spike(k, h, w):
            return (h + 5e-3, w + 5e-3 * 9.5 / 665 / 1e-3) if k == k_spike else (h, w)

        clean = _run(model, seconds=3.0)
        gated = _run(model, seconds=3.0, tamper=spike)
        ungated = _run(model, seconds=3.0, tamper=spike, observer={"spike_gate": 0.0})
        assert gated.runtime.counts["spikes_rejected"] == 1
        assert not gated.fresh[k_spike] and gated.fresh[k_spike + 1]
        trace = np.abs(gated.X[k_spike + 1:] - clean.X[k_spike + 1:]).max(axis=0)
        assert np.all(trace < [2e-5, 2e-4, 3e-3, 1e-2]), trace  # h, w (the noise), Fg, Fd
        assert np.abs(ungated.X[k_spike:, 3] - clean.X[k_spike:, 3]).max() > 0.2

    def test_one_percent_of_spikes_is_rejected_and_the_heights_are_kept(self, model):
        """1 % of the readings 5 mm off: a fifth of the samples carry one (the velocity is a
        slope over 20 readings); the gate judges nearly all of them spikes, filters most on
        their height alone, calls hardly a clean sample a spike, and the drag estimate is as
        good as without the spikes (the same readings unguarded: 60 times worse)."""
        f = SensorFaults(spike_rate=0.01, spike_size=5e-3)
        run = _run(model, faults=f, seconds=6.0)
        clean = _run(model, seconds=6.0)
        ungated = _run(model, faults=f, seconds=6.0, observer={"spike_gate": 0.0})
        spiked = run.fault & SENSOR_SPIKE > 0
        assert 0.1 < spiked.mean() < 0.3
        judged = {round(t / DT) for t in run.verdicts("spike")}
        assert np.mean([k in judged for k in np.flatnonzero(spiked)]) > 0.85
        false = judged - set(np.flatnonzero(spiked))  # clean samples called spikes (the
        assert len(false) <= 2, false                  # tail rule's 2 sigma, now and then)
        counts = run.runtime.counts
        assert counts["heights_kept"] > 0.8 * counts["spikes_rejected"]

        def fd_rms(r: Run) -> float:
            return float(np.sqrt(np.mean((r.X[:, 3] - r.truth[:, 3]) ** 2)))

        assert fd_rms(run) < 1.2 * fd_rms(clean) and fd_rms(ungated) > 10 * fd_rms(clean)


class TestPushes:
    @pytest.mark.parametrize("known", [False, True], ids=["unknown", "known"])
    def test_pushes_of_1_to_5_newtons_are_kept(self, model, known):
        """None of the samples from a push's start to 0.5 s after its end is judged a spike:
        without the known force the larger pushes make suspects, and the next height confirms
        each; with it they are in the prediction."""
        run = _run(model, pushes=PUSHES, known=known)
        spikes = run.verdicts("spike")
        assert not np.any(_in_pushes(spikes)), spikes
        assert run.truth[:, 0].min() < 0.3e-3  # the 5 N push pressed it to the surface
        confirmed = run.runtime.counts["changes_confirmed"]
        assert confirmed == 0 if known else confirmed >= 1

    def test_a_known_push_during_spikes_is_kept(self, model):
        """With 1 % spikes, no sample whose window holds none is called a spike from a push's
        start to 0.5 s after it (the shipped configuration: the observer knows the force)."""
        f = SensorFaults(spike_rate=0.01, spike_size=5e-3)
        run = _run(model, faults=f, pushes=PUSHES, known=True)
        clean_samples = [t for t in run.verdicts("spike")
                         if not run.fault[round(t / DT)] & SENSOR_SPIKE]
        assert not np.any(_in_pushes(np.array(clean_samples))), clean_samples


class TestStuckAndDropouts:
    def test_a_stuck_sensor_is_predicted_and_stale_after_sensor_timeout(self, model):
        f = SensorFaults(stuck_times=(2.0,), stuck_lengths=(0.5,))
        run = _run(model, faults=f, seconds=3.5)
        during = (run.t >= 2.0) & (run.t < 2.5)
        counts = run.runtime.counts
        assert counts["stuck_rejected"] == during.sum() - 2  # the third repeat on
        assert not run.fresh[during][2:].any()
        # the observer predicts through it, drifting toward the model's own equilibrium at
        # 12 V (0.16 mm from the plant's in 0.5 s), not toward the frozen reading
        assert np.abs(run.X[during, 0] - run.truth[during, 0]).max() < 0.25e-3
        stale = run.status == Status.STALE
        assert stale[during].sum() == during.sum() - 2 - 10  # after 0.1 s of refusals
        assert not stale[run.t >= 2.5].any()

    def test_no_echo_is_a_missing_sample_predicted_not_a_dropped_input(self, model):
        f = SensorFaults(dropout_rate=1.0, dropout_length=0.05)
        run = _run(model, faults=f, seconds=5.0)
        gone = run.fault & SENSOR_DROPOUT > 0
        counts = run.runtime.counts
        assert gone.sum() > 10 and counts["no_echo"] == gone.sum()
        assert not run.fresh[gone].any() and run.fresh[~gone].all()
        assert run.runtime.drops["state.non_finite"] == 0
        assert not np.any(run.status == Status.DEGRADED)  # a dropout is not a bad input
        # predicted through, within 0.1 mm of the truth
        assert np.abs(run.X[gone, 0] - run.truth[gone, 0]).max() < 0.1e-3


class TestConfig:
    @pytest.mark.parametrize(("values", "match"), [
        ({"stuck_samples": 1}, "stuck_samples must be 0 .off. or >= 2"),
        ({"spike_gate": -1.0}, r"spike_gate must be in \[0, 1e\+06\]"),
        ({"gate_push_scale": 0.5}, r"gate_push_scale must be in \[1, 1000\]"),
    ])
    def test_bad_values_are_one_line(self, values, match):
        with pytest.raises(ObserverModelError, match=match) as info:
            resolve_values(values)
        assert "\n" not in str(info.value)

    def test_the_gate_refuses_what_it_cannot_be(self):
        with pytest.raises(ValueError, match="height_sigma"):
            GateConfig(height_sigma=0.0)
        with pytest.raises(ValueError, match="stuck_samples"):
            GateConfig(stuck_samples=1)
        gate = MeasurementGate(GateConfig(), DT)
        assert gate.counts == dict.fromkeys(gate.counts, 0) and gate.blind_ns == 0
        assert math.isclose(gate.scales[0], 1.0) and gate.kept
