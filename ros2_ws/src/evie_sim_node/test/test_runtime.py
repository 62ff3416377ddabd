"""SimRuntime (the node's ROS-free core): same numbers as simulate(), command and push rules."""

import math

import numpy as np
import pytest

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.errors import ParameterError
from evie_sim_node.integrate import simulate
from evie_sim_node.runtime import SimRuntime, StepConfig
from evie_sim_node.sensors import SensorParams


def make(**cfg):
    return SimRuntime(PlantParams(), StepConfig(**cfg), SensorParams(),
                      np.random.default_rng(0), (1.5e-3, 0.0))


def test_steps_match_offline_simulate():
    rt = make(dt=2e-3, max_step=1e-3, pump_timeout=0.0)
    volts = 12.0 + np.sin(np.arange(400) * 0.03)
    rt.step()  # t = 0.002
    assert rt.request_push(-3.0, 0.0371, start=0.0053)[0]  # starts and ends inside steps
    hs = [1.5e-3, rt.h]
    for k in range(1, 400):
        rt.command(float(volts[k]))
        hs.append(rt.step()[0].height)
    push = ExternalForce()
    push.add_push(0.0053, 0.0371, -3.0)
    v = np.concatenate([[12.0], volts[1:], [volts[-1]]])
    ref = simulate(Plant(PlantParams()), [1.5e-3, 0.0], np.arange(401) * 2e-3, v, push,
                   substeps=2)
    # equal to rounding (the offline grid differs from k * dt in the last bit)
    np.testing.assert_allclose(np.array(hs), ref.height, rtol=1e-11, atol=1e-16)


def test_command_rules_and_timeout():
    rt = make(dt=1e-3, pump_timeout=0.01, pump_timeout_voltage=10.0)
    assert rt.command(math.nan) == "refused" and rt.command(-1.0) == "refused"
    assert rt.command(math.inf) == "refused"
    assert rt.command(20.0) == "clamped" and rt.command_voltage == 15.0
    assert rt.command(11.0) == "ok"
    # a forged or faulty 1e9 V is no command to clamp: refused, the last one stays
    assert rt.command(1e9) == "refused" and rt.command_voltage == 11.0
    assert "above 48 V" in rt.counters.last_refusal
    c = rt.counters
    assert (c.commands, c.refused, c.clamped) == (6, 4, 1)
    truths = [rt.step()[0] for _ in range(15)]
    assert truths[5].pump_voltage == 11.0
    assert truths[-1].pump_voltage == 10.0 and rt.timed_out  # no command for 10 ms
    rt.command(12.0)
    assert rt.step()[0].pump_voltage == 12.0 and not rt.timed_out


def test_push_rules():
    rt = make(max_push_force=10.0, max_push_duration=1.0)
    assert rt.request_push(-5.0, 0.1)[0]
    for force, duration, match in [(20.0, 0.1, "max_push_force"), (1.0, 2.0, "duration"),
                                   (math.nan, 0.1, "finite"), (1.0, 0.0, "duration")]:
        ok, msg = rt.request_push(force, duration)
        assert not ok and match in msg
    assert rt.counters.pushes == 1 and rt.counters.pushes_refused == 4
    assert rt.step()[0].external_force == -5.0


def test_overlapping_pushes_are_limited_in_sum():
    rt = make(max_push_force=50.0)
    accepted = [rt.request_push(-20.0, 0.1, start=0.05)[0] for _ in range(4)]
    assert accepted == [True, True, False, False]  # -40 N acting; -60 N would exceed 50 N
    ok, msg = rt.request_push(-20.0, 0.1, start=0.15)  # after the first two have ended
    assert ok, msg
    ok, msg = rt.request_push(15.0, 0.01, start=0.12)  # overlaps both groups: |-40 + 15| ok?
    assert not ok and "40 N of pushes and force steps already acting" in msg  # magnitudes


def test_force_steps_count_against_the_limit_with_the_pushes():
    """Ten persistent +50 N steps and a 50 N push were all accepted (550 N): now the first
    step takes the whole 50 N, and neither a second step nor a push fits beside it."""
    rt = make(max_push_force=50.0)
    steps = [rt.request_push(50.0, 0.0, start=0.1 * i, persistent=True)[0]
             for i in range(10)]
    assert steps == [True] + [False] * 9
    ok, msg = rt.request_push(50.0, 0.05, start=2.0)
    assert not ok and "with 50 N of pushes and force steps already acting" in msg
    # a push before the step starts still fits; one that overlaps its start does not
    rt2 = make(max_push_force=50.0)
    assert rt2.request_push(-30.0, 0.0, start=1.0, persistent=True)[0]
    assert rt2.request_push(-30.0, 0.1, start=0.5)[0]
    assert not rt2.request_push(-30.0, 0.1, start=0.95)[0]
    assert not rt2.request_push(25.0, 0.0, start=0.2, persistent=True)[0]  # 30 + 25 > 50
    assert rt2.counters.pushes == 2 and rt2.counters.pushes_refused == 2


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
@pytest.mark.parametrize("duration", [0.013, 0.025, 0.137])
def test_truth_impulse_equals_the_applied_impulse(rate_hz, duration):
    dt = 1.0 / rate_hz
    rt = make(dt=dt, max_step=1e-3, pump_timeout=0.0)
    for _ in range(3):
        rt.step()
    start = rt.t + 0.3 * dt  # inside a step
    assert rt.request_push(-2.0, duration, start=start)[0]
    assert rt.request_push(1.0, duration)[0]  # at once: from the current sample
    impulse = sum(rt.step()[0].external_force * dt for _ in range(int(0.4 * rate_hz)))
    assert impulse == pytest.approx((-2.0 + 1.0) * duration, abs=1e-9)


def test_config_validation_and_substeps():
    assert StepConfig(dt=5e-3, max_step=1e-3).substeps == 5
    assert StepConfig(dt=1e-3, max_step=1e-3).substeps == 1
    with pytest.raises(ParameterError, match="pump_timeout"):
        StepConfig(pump_timeout=-1.0)
    with pytest.raises(ParameterError, match="dt"):
        StepConfig(dt=0.0)


@pytest.mark.parametrize(("fallback", "escapes"), [(8.5, False), (8.92, False), (12.0, True),
                                                   (15.0, True)])
def test_the_safe_fallback_keeps_the_film_through_a_push_away(fallback, escapes):
    """With nobody commanding the pump, the fallback voltage and a +3 N push for 50 ms away
    from the surface: at or below the safety limit (8.92 V for W_net 0.315 N) the robot is
    thrown to about 2 cm and falls back onto its film; at 12 and 15 V it leaves for good."""
    from evie_model.plant_params import PlantParams
    from evie_sim_node.analysis import fallback_voltage_range

    params = PlantParams(net_weight=0.315)
    assert fallback_voltage_range(params)[1] == pytest.approx(8.923, abs=1e-3)
    rt = SimRuntime(params, StepConfig(dt=0.01, pump_timeout=0.05,
                                          pump_timeout_voltage=fallback, initial_voltage=12.0),
                    SensorParams(), np.random.default_rng(0), (2.7e-3, 0.0))
    assert rt.request_push(3.0, 0.05, start=1.0)[0]
    heights = [rt.step()[0].height for _ in range(800)]  # 8 s, no command after the start
    assert (heights[-1] > 25e-3) == escapes, heights[-1]
    if not escapes:
        assert heights[-1] < 2e-3 and max(heights) < 25e-3
