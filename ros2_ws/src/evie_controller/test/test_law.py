"""Core tests of the runtime law: limits, slew, anti-windup, setpoints, watchdog (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evie_controller.actuator import Actuator, ActuatorLimits, SetpointRange
from evie_controller.config import ControllerConfig, build_law
from evie_controller.constant import ConstantLaw
from evie_controller.errors import LimitsError, SetpointError
from evie_controller.lqr import LqrLaw, LqrWeights, design_lqr
from evie_controller.pid import PidGains, PidLaw
from evie_controller.watchdog import Verdict, Watchdog

K_T = 2.43e-3


class TestActuator:
    def test_saturation_both_ends(self):
        lim = ActuatorLimits(k_thrust=K_T, v_min=2.0, v_max=12.0, slew_rate=1e9)
        act = Actuator(lim, 0.01, 6.0)
        hi = act.command(lim.thrust(20.0))
        assert (hi.voltage, hi.limited) == (12.0, "v_max")
        lo = act.command(-1.0)
        assert (lo.voltage, lo.limited) == (2.0, "v_min")
        ok = act.command(lim.thrust(7.0))
        assert ok.voltage == pytest.approx(7.0) and ok.limited == ""
        assert ok.thrust == pytest.approx(K_T * 49.0)

    def test_slew_limit(self):
        lim = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=15.0, slew_rate=100.0)
        act = Actuator(lim, 0.01, 5.0)
        out = [act.command(lim.thrust(15.0)) for _ in range(12)]
        v = [o.voltage for o in out]
        np.testing.assert_allclose(v[:10], 5.0 + np.arange(1, 11))
        assert out[0].limited == "slew" and v[-1] == 15.0

    def test_hold_ignores_slew(self):
        lim = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=15.0, slew_rate=1.0)
        act = Actuator(lim, 0.01, 14.0)
        assert act.hold(6.0).voltage == 6.0 and act.voltage == 6.0

    @pytest.mark.parametrize("kw", [dict(v_min=5.0, v_max=5.0), dict(v_min=-1.0),
                                    dict(k_thrust=0.0), dict(slew_rate=0.0)])
    def test_bad_limits(self, kw):
        with pytest.raises(LimitsError):
            ActuatorLimits(**kw)


class TestSetpoints:
    LIMITS = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=15.0)

    def test_outside_range_refused_with_reason(self, plant):
        rng = SetpointRange(1e-3, 6e-3)
        with pytest.raises(SetpointError, match=r"7\.000 mm outside the usable range"):
            rng.check(7e-3, plant, self.LIMITS)
        with pytest.raises(SetpointError, match="finite"):
            rng.check(math.nan, plant, self.LIMITS)

    def test_no_equilibrium_within_voltage_limits_refused(self, plant):
        # 1 N per 5 mm from u0 = 0.45 N: 6 mm needs 1.05 N = 20.8 V > 15 V
        rng = SetpointRange(0.0, 0.02, voltage_margin=0.5)
        with pytest.raises(SetpointError, match=r"no equilibrium within the voltage limits"):
            rng.check(6e-3, plant, self.LIMITS)
        # and 0.5 mm needs a negative thrust
        with pytest.raises(SetpointError, match="no equilibrium"):
            rng.check(0.5e-3, plant, self.LIMITS)
        assert rng.check(3e-3, plant, self.LIMITS).thrust == pytest.approx(plant.u0)

    def test_law_refuses_and_keeps_old_setpoint(self, plant):
        law = LqrLaw(design_lqr(plant), self.LIMITS, SetpointRange(1e-3, 5e-3), 3e-3)
        with pytest.raises(SetpointError):
            law.set_setpoint(9e-3)
        assert law.setpoint == 3e-3

    def test_reference_ramps_at_setpoint_rate(self, plant):
        law = LqrLaw(design_lqr(plant), self.LIMITS, SetpointRange(1e-3, 5e-3), 3e-3,
                     setpoint_rate=0.01)
        law.set_setpoint(2.5e-3)
        X = plant.equilibrium(3e-3).X
        refs = []
        for _ in range(8):
            law.update(X)
            refs.append(law.reference)
        np.testing.assert_allclose(refs[:5], 3e-3 - 1e-4 * np.arange(1, 6), atol=1e-12)
        assert refs[-1] == 2.5e-3


# Stiff weights on the known system, so that the disturbance below saturates the pump.
STIFF = LqrWeights(height=1e8, velocity=1e2, integral=1e9, thrust=1e2)


class TestAntiWindup:
    def test_integrator_does_not_wind_up_while_saturated(self, plant, system, loop):
        # A disturbance the pump cannot beat: thrust pinned at v_max for 20 s.
        lim = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=14.0, slew_rate=1e4)

        def integrator(anti_windup: bool) -> float:
            law = LqrLaw(design_lqr(plant, STIFF), lim, SetpointRange(0.0, 0.02, 0.0), 3e-3)
            law.anti_windup = anti_windup
            _, u = loop(law, system, 2000, force=-0.2)
            assert u[-1] == pytest.approx(lim.thrust_max)
            return law.z

        wound = integrator(False)
        assert wound < -0.05  # about -4 mm for 20 s
        assert abs(integrator(True)) < 1e-3 * abs(wound)

    def test_recovery_after_saturation_is_fast(self, plant, system, loop):
        lim = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=14.0, slew_rate=1e4)

        def overshoot(freeze: bool) -> float:
            law = LqrLaw(design_lqr(plant, STIFF), lim, SetpointRange(0.0, 0.02, 0.0), 3e-3)
            if not freeze:
                law.anti_windup = False
            loop(law, system, 1500, force=-0.2)  # saturated, height sags
            h, _ = loop(law, system, 1500, force=0.0)
            return float(np.max(h) - 3e-3)

        assert overshoot(True) < 0.5 * overshoot(False)


class TestPidAndConstant:
    LIMITS = ActuatorLimits(k_thrust=K_T, v_min=0.0, v_max=30.0, slew_rate=1e4)
    RANGE = SetpointRange(0.0, 0.02, voltage_margin=0.0)

    def test_pid_rejects_constant_disturbance(self, plant, system, loop):
        law = PidLaw(plant, PidGains(kp=20.0, ki=50.0, kd=1.0), self.LIMITS, self.RANGE, 3e-3)
        h, _ = loop(law, system, 6000, force=0.05)
        assert abs(h[-1] - 3e-3) < 1e-8

    def test_constant_law_holds_equilibrium_voltage_and_drifts(self, plant, system, loop):
        law = ConstantLaw(plant, self.LIMITS, self.RANGE, 3e-3)
        h, u = loop(law, system, 3000, force=0.05)
        np.testing.assert_allclose(u, plant.u0)
        assert abs(h[-1] - 3e-3) > 1e-3  # no feedback: the disturbance moves it

    def test_build_law_carries_state(self, plant):
        cfg = ControllerConfig(limits=self.LIMITS, setpoints=self.RANGE, mode="lqr")
        a = build_law(cfg, plant)
        a.z = 1.5e-4
        b = build_law(cfg.with_(weights=LqrWeights(height=1e9)), plant, previous=a)
        assert b.z == a.z and b.voltage == a.voltage
        c = build_law(cfg.with_(mode="pid"), plant, previous=b)
        assert isinstance(c, PidLaw) and c.z == a.z

    def test_config_checks(self):
        with pytest.raises(LimitsError, match="mode"):
            ControllerConfig(mode="bang-bang")
        with pytest.raises(LimitsError, match="safe_voltage"):
            ControllerConfig(safe_voltage=99.0)


class TestWatchdog:
    X = np.array([3e-3, 0.0, 0.1, 0.0])

    def test_good_estimates_control(self):
        wd = Watchdog(timeout=0.1)
        assert wd.on_estimate(0.0, 0.00, self.X, stale=False) is Verdict.CONTROL
        assert wd.on_estimate(0.01, 0.01, self.X, stale=False) is Verdict.CONTROL
        assert wd.counts["trips"] == 0

    def test_stale_and_non_finite_trip_and_recover(self):
        wd = Watchdog(timeout=0.1)
        assert wd.on_estimate(0.0, 0.0, self.X, stale=True) is Verdict.SAFE
        bad = self.X.copy()
        bad[2] = math.inf
        assert wd.on_estimate(0.01, 0.01, bad, stale=False) is Verdict.SAFE
        assert wd.on_estimate(0.02, 0.02, self.X, stale=False) is Verdict.CONTROL
        assert (wd.counts["stale"], wd.counts["non_finite"], wd.counts["trips"],
                wd.counts["recoveries"]) == (1, 1, 1, 1)

    def test_timeout(self):
        wd = Watchdog(timeout=0.1, tick=0.01)
        assert wd.on_tick(0.0) is None and wd.on_tick(5.0) is None  # not armed yet
        assert wd.on_estimate(0.05, 0.05, self.X, stale=False) is Verdict.CONTROL
        assert wd.armed
        assert wd.on_tick(0.13) is None
        assert wd.on_tick(0.145) is Verdict.SAFE  # gap + tick > timeout: never later than it
        assert wd.on_tick(0.16) is Verdict.SAFE
        assert wd.counts["timeouts"] == 1 and wd.counts["trips"] == 1
        assert wd.on_estimate(0.2, 0.2, self.X, stale=False) is Verdict.CONTROL
        assert wd.counts["recoveries"] == 1

    def test_out_of_order_dropped(self):
        wd = Watchdog(timeout=0.1)
        wd.on_estimate(0.0, 1.0, self.X, stale=False)
        assert wd.on_estimate(0.01, 1.0, self.X, stale=False) is Verdict.DROP
        assert wd.counts["out_of_order"] == 1

    def test_forged_future_stamp_is_dropped_and_changes_nothing(self):
        wd = Watchdog(timeout=0.1)
        wd.on_estimate(0.0, 1.0, self.X, stale=False)
        assert wd.on_estimate(0.01, 1000.0, self.X, stale=False) is Verdict.DROP
        assert wd.on_estimate(0.02, 1.01, self.X, stale=False) is Verdict.CONTROL
        assert wd.counts["future_stamp"] == 1

    def test_source_restarted_is_accepted_after_a_few_estimates(self):
        wd = Watchdog(timeout=10.0, timeline_confirm=3)
        wd.on_estimate(0.0, 50.0, self.X, stale=False)
        got = [wd.on_estimate(0.01 * k, 0.01 * k, self.X, stale=False) for k in range(1, 5)]
        assert got == [Verdict.DROP, Verdict.DROP, Verdict.CONTROL, Verdict.CONTROL]
        assert wd.counts["new_timelines"] == 1

    def test_source_restarted_with_earlier_clock_is_accepted_after_a_timeout(self):
        wd = Watchdog(timeout=0.1, tick=0.01)
        wd.on_estimate(0.0, 50.0, self.X, stale=False)
        assert wd.on_estimate(0.05, 0.01, self.X, stale=False) is Verdict.DROP
        assert wd.on_tick(0.2) is Verdict.SAFE
        assert wd.on_estimate(0.21, 0.02, self.X, stale=False) is Verdict.CONTROL
