"""Core tests of the reaction to a model mismatch (on_model_mismatch) and of the bumpless
take-over between laws (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evie_controller.actuator import ActuatorLimits, SetpointRange
from evie_controller.config import ControllerConfig, build_fallback, build_law
from evie_controller.errors import LimitsError
from evie_controller.runtime import ControllerRuntime
from evie_model.status import Status

from .conftest import DT, Y0, known_system, lifted_plant

LIMITS = ActuatorLimits(k_thrust=2.43e-3, v_min=0.0, v_max=15.0, slew_rate=400.0)


@pytest.fixture
def plant():
    return lifted_plant(*known_system())


def _config(reaction: str, hold: float = 0.5, mode: str = "lqr") -> ControllerConfig:
    return ControllerConfig(mode=mode, height_setpoint=Y0[0], limits=LIMITS,
                            setpoints=SetpointRange(1e-3, 8e-3), safe_voltage=8.5,
                            on_model_mismatch=reaction, mismatch_hold=hold)


def _runtime(plant, reaction: str, hold: float = 0.5, mode: str = "lqr") -> ControllerRuntime:
    config = _config(reaction, hold, mode)
    return ControllerRuntime(build_law(config, plant), config, plant=plant)


def _estimate(k: int, h: float = Y0[0]) -> np.ndarray:
    return np.array([h + 1e-4 * math.sin(0.3 * k), 1e-3 * math.cos(0.3 * k), Y0[2], Y0[3]])


def _drive(rt: ControllerRuntime, statuses: list[Status], t0: int = 0) -> list:
    return [rt.on_estimate((t0 + k) * DT, (t0 + k) * DT, _estimate(t0 + k), int(s))
            for k, s in enumerate(statuses)]


class TestTakeOver:
    def test_the_pid_takes_over_the_lqr_without_a_bump(self, plant):
        config = _config("pid")
        lqr = build_law(config, plant)
        for k in range(50):  # the LQR's state moves on
            lqr.update(_estimate(k))
        pid = build_fallback(config, plant)
        X = _estimate(50)
        pid.take_over(lqr, X)
        v_lqr = lqr.voltage
        out = pid.update(X)
        assert out.voltage == pytest.approx(v_lqr, abs=1e-6)  # the same command
        assert pid.reference == lqr.reference

    def test_the_lqr_takes_back_from_the_pid_without_a_bump(self, plant):
        config = _config("pid")
        pid = build_fallback(config, plant)
        for k in range(50):
            pid.update(_estimate(k))
        lqr = build_law(config, plant)
        X = _estimate(50)
        lqr.take_over(pid, X)
        assert lqr.update(X).voltage == pytest.approx(pid.voltage, abs=1e-6)

    def test_no_fallback_for_the_pid_itself_or_other_reactions(self, plant):
        assert build_fallback(_config("pid", mode="pid"), plant) is None
        assert build_fallback(_config("safe"), plant) is None
        assert build_fallback(_config("continue"), plant) is None


class TestReaction:
    def test_continue_keeps_the_law_and_counts_the_estimates(self, plant):
        rt = _runtime(plant, "continue")
        cmds = _drive(rt, [Status.OK] * 5 + [Status.MISMATCH] * 10)
        assert all(c.output.limited != "hold" for c in cmds)
        assert rt.counts["mismatch_estimates"] == 10
        assert rt.counts["mismatch_switches"] == 0 and not rt.reacting

    def test_pid_takes_over_and_gives_back_after_the_hold(self, plant):
        rt = _runtime(plant, "pid", hold=0.5)
        before = _drive(rt, [Status.OK] * 20)
        during = _drive(rt, [Status.MISMATCH] * 30, 20)
        assert rt.reacting and rt.counts["mismatch_switches"] == 1
        assert rt.fallback is not None and rt.fallback.mode == "pid"
        # the first command of the PID equals the law's last but for the slew of one step
        assert abs(during[0].output.voltage - before[-1].output.voltage) <= 400.0 * DT + 1e-9
        # the last MISMATCH is stamped 0.49 s: the law is back at 0.99 s, not before
        _drive(rt, [Status.OK] * 49, 50)
        assert rt.reacting and rt.counts["mismatch_returns"] == 0
        _drive(rt, [Status.OK], 99)
        assert not rt.reacting and rt.counts["mismatch_returns"] == 1

    def test_a_new_mismatch_during_the_hold_restarts_it(self, plant):
        rt = _runtime(plant, "pid", hold=0.5)
        _drive(rt, [Status.MISMATCH] * 5)
        _drive(rt, [Status.OK] * 30, 5)
        _drive(rt, [Status.MISMATCH] * 2, 35)
        _drive(rt, [Status.OK] * 45, 37)
        assert rt.reacting  # 0.45 s clear since the last MISMATCH: still in the hold
        _drive(rt, [Status.OK] * 10, 82)
        assert not rt.reacting
        assert rt.counts["mismatch_switches"] == 1 and rt.counts["mismatch_returns"] == 1

    def test_safe_commands_the_safe_voltage_then_resumes(self, plant):
        rt = _runtime(plant, "safe", hold=0.2)
        cmds = _drive(rt, [Status.MISMATCH] * 10)
        assert {c.output.voltage for c in cmds} == {8.5}
        assert all(c.output.limited == "hold" for c in cmds)
        after = _drive(rt, [Status.OK] * 30, 10)
        assert after[-1].output.limited != "hold" and not rt.reacting
        # bumpless: the law starts from the safe voltage
        assert abs(after[20].output.voltage - 8.5) <= 400.0 * DT + 1e-9

    def test_a_setpoint_change_while_the_pid_holds_keeps_it_in_charge(self, plant):
        rt = _runtime(plant, "pid", hold=10.0)
        _drive(rt, [Status.MISMATCH] * 20)
        config = _config("pid", hold=10.0).with_(height_setpoint=2.5e-3)
        rt.reconfigure(build_law(config, plant, previous=rt.law), config)
        assert rt.reacting and rt.fallback.setpoint == pytest.approx(2.5e-3)
        cmd = _drive(rt, [Status.MISMATCH], 20)[0]
        assert cmd.setpoint == pytest.approx(2.5e-3)


def test_bad_reactions_are_refused_in_one_line():
    with pytest.raises(LimitsError, match="on_model_mismatch must be one of"):
        ControllerConfig(on_model_mismatch="panic")
    with pytest.raises(LimitsError, match="mismatch_hold"):
        ControllerConfig(mismatch_hold=-1.0)
