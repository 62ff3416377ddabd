"""Tests of the observer runtime: estimates on arrival, input alignment, gating, time lines,
outages, status."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.gains import ObserverConfig
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_estimator.observers.measurement_gate import GateConfig
from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
from evie_model.lifted import LiftedModel, lift
from evie_model.status import Status
from evie_model.timebase import TimeLine

DT = 0.01
DT_NS = 10_000_000
KT = 2.43e-3


@pytest.fixture(scope="module")
def model() -> LiftedModel:
    """A random stable model scaled to EVIE's ranges: mm gaps, cm/s, tenths of a newton."""
    rng = np.random.default_rng(1)
    V = rng.normal(size=(4, 4))
    A = V @ np.diag([0.98, 0.93, 0.85, 0.6]) @ np.linalg.inv(V)
    T = np.diag([1e-3, 1e-2, 0.1, 0.1])  # output scales [m, m/s, N, N]
    G = 0.03 * rng.normal(size=(4, 4))
    return lift(
        A, 0.3 * rng.normal(size=(4, 2)), T @ (rng.normal(size=(4, 4)) + 2 * np.eye(4)),
        T @ (0.5 * rng.normal(size=(4, 2))), dt=DT, u0=np.array([0.3, 0.0]),
        y0=np.array([2e-3, 0.0, 0.1, 0.0]), Q=G @ G.T + 1e-4 * np.eye(4),
        R=T @ np.diag([1e-6, 1e-6, 1e-3, 1e-3]) @ T, S=np.zeros((4, 4)),
    )


@pytest.fixture(scope="module")
def record(model):
    """Voltages, external forces and measured h, w of a noisy run of the model, N = 400."""
    rng = np.random.default_rng(2)
    N = 400
    V = np.repeat(rng.uniform(9.0, 13.0, N // 40), 40)
    F = np.repeat(rng.normal(size=N // 50), 50)
    U = np.column_stack([KT * V**2, F])
    x = np.zeros(4)
    Ym = np.empty((N, 2))
    for k in range(N):
        du = U[k] - model.u0
        Ym[k] = (model.y0 + model.C @ x + model.D @ du)[:2] + rng.normal(size=2) * [5e-5, 2e-3]
        x = model.A @ x + model.B @ du + 0.01 * rng.normal(size=4)
    assert np.abs(Ym[:, 0]).max() < 0.02 and np.abs(Ym[:, 1]).max() < 0.5
    return V, F, U, Ym


OPEN = RuntimeConfig(height_range=(-1.0, 1.0), velocity_range=(-10.0, 10.0))
WALL = 10**12  # a wall clock far from any timeout unless a test moves it


def _runtime(model, cfg=OPEN) -> ObserverRuntime:
    return ObserverRuntime(LiftedObserver(model), cfg, external="sample")


def _inputs(rt, V, F, k, t):
    """Sample k's inputs: the command answering the previous sample, the force of this one."""
    assert rt.add_pump_voltage(t - DT_NS // 2, V[k], t) is None
    assert rt.add_external_force(t, F[k], t) is None


def _sample(rt, V, F, Ym, k, wall=WALL):
    """Inputs and measurement of sample k (at t = (k + 1) dt); the estimates it releases."""
    t = (k + 1) * DT_NS
    _inputs(rt, V, F, k, t)
    assert rt.add_measurement(t, *Ym[k], t, wall) is None
    return rt.poll(t, wall)


class TestFiltering:
    def test_equals_the_batch_observer_with_missing_samples(self, model, record):
        V, F, U, Ym = record
        rt = _runtime(model)
        missing = np.arange(len(Ym)) % 7 == 3
        out = []
        for k in range(len(Ym)):
            t = (k + 1) * DT_NS
            _inputs(rt, V, F, k, t)
            if not missing[k]:
                assert rt.add_measurement(t, *Ym[k], t, WALL) is None
            out += rt.poll(t, WALL)  # the sample's estimate at once, or nothing yet
            out += rt.poll(t + DT_NS, WALL)  # a step later: the missing sample's prediction
        assert [e.stamp_ns for e in out] == [(k + 1) * DT_NS for k in range(len(Ym))]
        assert [e.fresh for e in out] == list(~missing)
        Yb = Ym.copy()
        Yb[missing] = np.nan
        Xb, _ = LiftedObserver(model).run(Yb, U)
        np.testing.assert_allclose(np.array([e.X for e in out]), Xb, rtol=1e-12, atol=1e-12)
        assert rt.counts["predicted_steps"] == 2 * missing.sum()  # published, then bridged

    def test_estimates_do_not_depend_on_arrival_order_or_polling(self, model, record):
        """Inputs before or after the sample, polled after every message or rarely: the
        same estimates (what makes bag replay exact)."""
        V, F, U, Ym = record
        rng = np.random.default_rng(3)
        runs = []
        for shuffle in (False, True):
            rt = _runtime(model)
            got = {}
            for k in range(len(Ym)):
                t = (k + 1) * DT_NS
                msgs = [(rt.add_pump_voltage, (t - DT_NS // 2, V[k], t)),
                        (rt.add_external_force, (t, F[k], t)),
                        (rt.add_measurement, (t, *Ym[k], t, WALL))]
                order = rng.permutation(3) if shuffle else range(3)
                for i in order:
                    add, args = msgs[i]
                    assert add(*args) is None
                    if not shuffle or rng.random() < 0.5:
                        got.update({e.stamp_ns: e.X for e in rt.poll(t, WALL)})
                got.update({e.stamp_ns: e.X for e in rt.poll(t, WALL)})
            runs.append(got)
        assert runs[0].keys() == runs[1].keys() and len(runs[0]) == len(Ym)
        for s in runs[0]:
            np.testing.assert_allclose(runs[0][s], runs[1][s], rtol=1e-12, atol=1e-15)

    def test_a_sample_waits_for_its_inputs_then_takes_what_it_has(self, model, record):
        V, F, U, Ym = record
        cfg = dataclasses.replace(OPEN, input_timeout=0.02)
        rt = _runtime(model, cfg)
        for k in range(5):
            _sample(rt, V, F, Ym, k)
        t = 6 * DT_NS
        rt.add_external_force(t, F[5], t)
        rt.add_measurement(t, *Ym[5], t, WALL)  # the command answering sample 5 is late
        assert rt.poll(t, WALL) == [] and rt.pending == 1
        assert rt.poll(t, WALL + 19_000_000) == []  # waiting, under input_timeout
        (late,) = rt.poll(t, WALL + 21_000_000)  # then filtered with the last command
        assert late.fresh and late.stamp_ns == t and rt.counts["late_inputs"] == 1
        U_late = U[:6].copy()
        U_late[5, 0] = U[4, 0]
        Xb, _ = LiftedObserver(model).run(Ym[:6], U_late)
        np.testing.assert_allclose(late.X, Xb[5], rtol=1e-12)

    def test_late_measurement_is_published_as_a_correction(self, model, record):
        V, F, U, Ym = record
        rt = _runtime(model)
        out = []
        for k in range(10):
            out += _sample(rt, V, F, Ym, k)
        for k in range(10, 13):  # inputs only: samples 11 to 13 are predicted a step late
            t = (k + 1) * DT_NS
            _inputs(rt, V, F, k, t)
            out += rt.poll(t + DT_NS, WALL)
        assert [e.stamp_ns for e in out[-3:]] == [11 * DT_NS, 12 * DT_NS, 13 * DT_NS]
        assert not any(e.fresh for e in out[-3:])
        late = []
        for k in range(10, 13):  # now their measurements come, late
            rt.add_measurement((k + 1) * DT_NS, *Ym[k], 14 * DT_NS, WALL)
            late += rt.poll(14 * DT_NS, WALL)
        assert [e.stamp_ns for e in late] == [11 * DT_NS, 12 * DT_NS, 13 * DT_NS]
        assert all(e.fresh for e in late) and rt.counts["late_measurements"] == 3
        (e14,) = _sample(rt, V, F, Ym, 13)  # the next new sample: newer than every one before
        assert e14.stamp_ns == 14 * DT_NS
        # the late samples were filtered: the filter goes on exactly as in batch
        Xb, _ = LiftedObserver(model).run(Ym[:14], U[:14])
        np.testing.assert_allclose(np.array([e.X for e in late]), Xb[10:13], rtol=1e-12)
        np.testing.assert_allclose(e14.X, Xb[13], rtol=1e-12)

    def test_faster_sensor_is_decimated_to_the_model_grid(self, model, record):
        V, F, U, Ym = record
        rt = _runtime(model)
        for k in range(50):
            t = (k + 1) * DT_NS
            _sample(rt, V, F, Ym, k)
            rt.add_measurement(t + DT_NS // 3, *Ym[k], t, WALL)  # an extra sample a third later
            assert rt.poll(t, WALL) == []
        assert rt.counts["superseded"] == 50 and rt.counts["accepted"] == 50

    def test_long_gap_is_bridged_with_bounded_work(self, model, record):
        V, F, U, Ym = record
        cfg = dataclasses.replace(OPEN, max_predict_steps=100, stamp_jump=10**5)
        rt = _runtime(model, cfg)
        _sample(rt, V, F, Ym, 0)
        t = 10**6 * DT_NS  # about 2.8 hours later
        rt.add_pump_voltage(t - DT_NS, 12.0, t)
        rt.add_external_force(t, 0.0, t)
        rt.add_measurement(t, *Ym[1], t, WALL)
        (e,) = rt.poll(t, WALL)
        assert e.fresh and e.stamp_ns == t and np.all(np.isfinite(e.X))
        assert rt.counts["predicted_steps"] == 100


class TestGatingAndStatus:
    def _started(self, model, record, cfg=None):
        V, F, U, Ym = record
        rt = _runtime(model, cfg or dataclasses.replace(
            OPEN, height_range=(-0.005, 0.2), velocity_range=(-2.0, 2.0), sensor_timeout=0.05,
            degraded_hold=0.1, innovation_threshold=1e9))
        for k in range(10):
            (e,) = _sample(rt, V, F, Ym, k)
            assert e.status is Status.OK
        return rt

    @pytest.mark.parametrize(
        "h, w, reason",
        [
            (float("nan"), 0.0, "non_finite"),
            (0.0, float("inf"), "non_finite"),
            (1.0, 0.0, "out_of_range"),
            (-0.01, 0.0, "out_of_range"),
            (1e-3, 5.0, "out_of_range"),
        ],
    )
    def test_bad_measurements_are_dropped_and_counted(self, model, record, h, w, reason):
        V, F, U, Ym = record
        rt = self._started(model, record)
        before = rt.last.X
        t = 11 * DT_NS
        _inputs(rt, V, F, 10, t)
        assert rt.add_measurement(t, h, w, t, WALL) == reason
        (e,) = rt.poll(t + DT_NS, WALL)  # predicted a step later
        assert rt.drops[f"state.{reason}"] == 1 and sum(rt.drops.values()) == 1
        assert not e.fresh and np.all(np.isfinite(e.X)) and e.status is Status.DEGRADED
        assert np.abs(e.X - before).max() < 1.0
        # DEGRADED for degraded_hold after the drop, then OK with good data
        for k in range(11, 30):
            (e,) = _sample(rt, V, F, Ym, k)
        assert e.status is Status.OK

    def test_old_stamps_and_bad_inputs_are_dropped(self, model, record):
        rt = self._started(model, record)
        now = 11 * DT_NS
        assert rt.add_measurement(10 * DT_NS, 1e-3, 0.0, now, WALL) == "old_stamp"
        assert rt.add_measurement(5 * DT_NS, 1e-3, 0.0, now, WALL) == "old_stamp"
        assert rt.add_pump_voltage(3 * DT_NS, 10.0, now) == "old_stamp"
        assert rt.add_pump_voltage(12 * DT_NS, float("nan"), now) == "non_finite"
        assert rt.add_pump_voltage(12 * DT_NS, 1e3, now) == "out_of_range"
        assert rt.add_external_force(2 * DT_NS, 1.0, now) == "old_stamp"
        d = rt.drops
        assert d["state.old_stamp"] == 2 and d["pump_cmd.old_stamp"] == 1
        assert d["pump_cmd.non_finite"] == 1 and d["pump_cmd.out_of_range"] == 1
        assert d["external_force.old_stamp"] == 1

    def test_a_forged_future_stamp_blinds_nothing(self, model, record):
        """One state and one command stamped 1000 s ahead: dropped; the real samples go on
        (they were all dropped as old behind a forged stamp before)."""
        V, F, U, Ym = record
        rt = self._started(model, record)
        future = 1000 * 10**9
        assert rt.add_measurement(future, *Ym[10], 11 * DT_NS, WALL) == "future_stamp"
        assert rt.add_pump_voltage(future, 12.0, 11 * DT_NS) == "future_stamp"
        assert rt.add_external_force(future, 3.0, 11 * DT_NS) == "future_stamp"
        for k in range(10, 40):
            (e,) = _sample(rt, V, F, Ym, k)
            assert e.fresh and e.stamp_ns == (k + 1) * DT_NS
        Xb, _ = LiftedObserver(model).run(Ym[:40], U[:40])
        np.testing.assert_allclose(e.X, Xb[39], rtol=1e-12)

    def test_a_restarted_source_starts_a_new_time_line(self, model, record):
        V, F, U, Ym = record
        rt = self._started(model, record, dataclasses.replace(OPEN, timeline_confirm=5))
        out = []
        for k in range(8):  # the source restarts at t = 0 (stamps behind the time line)
            t = k * DT_NS
            rt.add_pump_voltage(t - DT_NS // 2, V[k], t)
            rt.add_external_force(t, F[k], t)
            reason = rt.add_measurement(t, *Ym[k], t, WALL)
            assert reason == (None if k >= 4 else "old_stamp"), k
            out += rt.poll(t, WALL)
        assert rt.counts["new_timelines"] == 1
        assert [e.stamp_ns for e in out] == [k * DT_NS for k in range(4, 8)]

    def test_time_line_needs_consecutive_stamps_of_its_own(self):
        line = TimeLine(jump_ns=10, confirm=3)
        assert [line.check(s) for s in (100, 101, 50, 102, 51, 52)] == [
            "ok", "ok", "old_stamp", "ok", "old_stamp", "old_stamp"]
        assert line.check(53) == "new_timeline" and line.newest == 53
        assert line.check(500) == "future_stamp" and line.check(54) == "ok"

    def test_stale_after_timeout_and_recovery(self, model, record):
        V, F, U, Ym = record
        rt = self._started(model, record)  # sensor_timeout 0.05 s, last sample at 10 dt
        preds = []
        for k in range(10, 20):  # no measurements; the node clock goes on
            t = (k + 1) * DT_NS
            _inputs(rt, V, F, k, t)
            preds += rt.poll(t, WALL)
        # a step late each; stale once more than 50 ms passed since the last sample (100 ms)
        assert [e.stamp_ns for e in preds] == [(11 + j) * DT_NS for j in range(9)]
        assert [e.status for e in preds[:4]] == [Status.OK] * 4
        assert all(e.status is Status.STALE for e in preds[4:])
        assert all(not e.fresh and np.all(np.isfinite(e.X)) for e in preds)
        (e,) = _sample(rt, V, F, Ym, 20)
        assert e.fresh and e.status is Status.OK and e.stamp_ns == 21 * DT_NS
        assert rt.counts["stale_episodes"] == 1

    def test_wall_status_sees_a_frozen_source(self, model, record):
        rt = self._started(model, record)  # sensor_timeout 0.05 s
        now = 10 * DT_NS  # the simulator froze: its clock stands still
        assert rt.wall_status(now, WALL + 40_000_000) is Status.OK
        assert rt.wall_status(now, WALL + 60_000_000) is Status.STALE

    def test_large_innovations_degrade(self, model, record):
        V, F, U, Ym = record
        # the spike gate off: a 5 mm jump is a spike to it (test_measurement_gate)
        rt = self._started(model, record, dataclasses.replace(
            OPEN, innovation_threshold=13.8, gate=GateConfig(spike_gate=0.0)))
        t = 11 * DT_NS
        _inputs(rt, V, F, 10, t)
        rt.add_measurement(t, Ym[10, 0] + 0.005, Ym[10, 1], t, WALL)
        (e,) = rt.poll(t, WALL)
        assert e.fresh and e.nis > 13.8 and e.status is Status.DEGRADED

    def test_nothing_before_the_first_measurement(self, model):
        rt = _runtime(model)
        rt.add_pump_voltage(DT_NS, 10.0, DT_NS)
        assert rt.poll(5 * DT_NS, WALL) == [] and not rt.started
        assert rt.status(DT_NS) is Status.STALE


class TestSetup:
    def test_refuses_unknown_inputs(self, model):
        fields = {k: getattr(model, k) for k in model.__dataclass_fields__}
        bad = LiftedModel(**{**fields, "inputs": ("thrust", "wind")})
        with pytest.raises(ObserverModelError, match="wind"):
            ObserverRuntime(LiftedObserver(bad), OPEN)

    def test_thrust_is_kt_v_squared_of_the_command_before_the_sample(self, model):
        rt = ObserverRuntime(LiftedObserver(model), dataclasses.replace(OPEN,
                             thrust_coefficient=2e-3))
        assert rt.add_pump_voltage(5 * DT_NS, 10.0, 5 * DT_NS) is None
        assert rt.input_gate.inputs_at(6 * DT_NS)[0] == pytest.approx(0.2)
        # at its own stamp it is not yet in effect: the operating point's thrust is
        assert rt.input_gate.inputs_at(5 * DT_NS)[0] == model.u0[0]
        assert rt.input_gate.inputs_at(6 * DT_NS)[1] == 0.0  # no external force stream: zero

    def test_reconfigure_swaps_gains_without_a_jump(self, model, record):
        V, F, U, Ym = record
        rt = _runtime(model)
        for k in range(100):
            _sample(rt, V, F, Ym, k)
        _inputs(rt, V, F, 100, 101 * DT_NS)
        (prior,) = rt.poll(102 * DT_NS, WALL)  # predicted
        new = LiftedObserver(model, ObserverConfig(gain="poles", poles=(0.5, 0.5, 0.6, 0.6)))
        rt.reconfigure(observer=new)
        assert rt.observer is new
        (e,) = _sample(rt, V, F, Ym, 101)
        assert e.stamp_ns == 102 * DT_NS and np.abs(e.X - prior.X).max() < 0.5


class TestHostileStreams:
    def test_bad_values_with_advancing_stamps_do_not_move_the_time_line(self, model, record):
        """NaN states stamped ever later (an attacker) are dropped without taking the time
        line with them: the real samples after them are still on it."""
        V, F, U, Ym = record
        rt = _runtime(model)
        for k in range(10):
            _sample(rt, V, F, Ym, k)
        t = 10 * DT_NS
        for j in range(5, 2005):  # up to 20 s ahead, 10 ms apart: each within stamp_jump
            assert rt.add_measurement(t + j * DT_NS, float("nan"), 0.0, t, WALL) == "non_finite"
        assert rt.pending == 0  # none of them stands for the next sample: none is answered
        for k in range(10, 20):
            (e,) = _sample(rt, V, F, Ym, k)
            assert e.fresh and e.stamp_ns == (k + 1) * DT_NS
        assert rt.drops["state.non_finite"] == 2000 and rt.drops["state.old_stamp"] == 0

    def test_a_bad_next_sample_is_answered_once(self, model, record):
        V, F, U, Ym = record
        rt = _runtime(model)
        for k in range(10):
            _sample(rt, V, F, Ym, k)
        t = 11 * DT_NS
        _inputs(rt, V, F, 10, t)
        for _ in range(50):  # the same bad sample over and over
            rt.add_measurement(t, float("nan"), 0.0, t, WALL)
        out = rt.poll(t, WALL)
        assert [e.stamp_ns for e in out] == [t] and not out[0].fresh

    def test_predictions_follow_the_samples_clock_not_the_nodes(self, model, record):
        """An observer on the system clock, fed samples stamped in sim time from 0 (started
        by hand next to a simulator): a missing sample is predicted a step late on the
        samples' own time base, never hundreds at once."""
        V, F, U, Ym = record
        rt = _runtime(model)
        wall_epoch = 1_797_000_000 * 10**9  # the node's clock: the system time
        for k in range(10):
            t = (k + 1) * DT_NS
            _inputs(rt, V, F, k, t)
            rt.add_measurement(t, *Ym[k], wall_epoch + t, WALL)
            assert len(rt.poll(wall_epoch + t, WALL)) == 1
        _inputs(rt, V, F, 10, 11 * DT_NS)  # sample 11 does not come
        assert rt.poll(wall_epoch + 11 * DT_NS, WALL) == []
        (e,) = rt.poll(wall_epoch + 12 * DT_NS, WALL)
        assert e.stamp_ns == 11 * DT_NS and not e.fresh
