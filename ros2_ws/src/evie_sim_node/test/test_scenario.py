"""simulate_scenario: the offline data path for identification (no ROS)."""

import numpy as np
import pytest

from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.integrate import substeps_for
from evie_sim_node.open_loop import (
    alternating_pushes,
    prbs_voltage,
    push_and_release,
    random_level_voltage,
    simulate_scenario,
    step_schedule,
)


def test_signals_are_consistent_and_seeded():
    p = PlantParams()
    push = ExternalForce()
    push.add_push(0.5, 0.1, -2.0)
    volts = prbs_voltage(2.0, 1e-3, mean=12.0, amplitude=0.5, rng=np.random.default_rng(3))
    a = simulate_scenario(p, 1e-3, 2.0, volts, push, seed=4)
    b = simulate_scenario(p, 1e-3, 2.0, volts, push, seed=4)
    n = 2001
    for key in ("t", "height", "velocity", "ground_force", "drag_force", "jet_force",
                "external_force", "contact_force", "voltage", "meas_height"):
        assert a[key].shape == (n,), key
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_allclose(a["jet_force"], 2.43e-3 * a["voltage"] ** 2)
    np.testing.assert_allclose(
        a["total_force"],
        a["jet_force"] + a["ground_force"] + a["drag_force"] + a["contact_force"]
        + a["external_force"] - a["net_weight"], atol=1e-12)
    # Newton on the sampled truth: finite-difference velocity matches the acceleration
    acc_fd = np.gradient(a["velocity"], a["t"])
    assert np.median(np.abs(acc_fd - a["acceleration"])) < 0.02
    assert a["external_force"][550] == -2.0
    noise = a["meas_height"] - a["height"]
    assert np.std(noise) == pytest.approx(5e-5, rel=0.1)
    c = simulate_scenario(p, 1e-3, 2.0, volts, push, seed=5)
    assert not np.array_equal(a["meas_height"], c["meas_height"])
    np.testing.assert_array_equal(a["height"], c["height"])


def test_starts_at_the_film_point_and_follows_step_schedule():
    d = simulate_scenario(PlantParams(), 5e-3, 1.0, [(0.0, 12.0), (0.5, 10.0)])
    assert d["height"][0] == pytest.approx(1.4555e-3, abs=1e-6)
    assert abs(d["velocity"][:90]).max() < 1e-6
    assert d["voltage"][50] == 12.0 and d["voltage"][150] == 10.0
    assert step_schedule([(0.0, 1.0), (1.0, 2.0)])(-1.0) == 1.0
    assert substeps_for(5e-3, 1e-3) == 5 and substeps_for(1e-3, 1e-3) == 1


def test_excitation_levels_holds_and_dither():
    dt = 0.01
    bare = random_level_voltage(6000, dt, (9.0, 15.0), (0.4, 2.5), 0.0,
                                np.random.default_rng(7))
    assert bare.min() >= 9.0 and bare.max() <= 15.0
    steps = np.flatnonzero(np.diff(bare)) + 1
    holds = np.diff(np.concatenate([[0], steps])) * dt
    assert holds.min() >= 0.4 - dt / 2 and holds.max() <= 2.5 + dt / 2
    dithered = random_level_voltage(6000, dt, (9.0, 15.0), (0.4, 2.5), 0.15,
                                    np.random.default_rng(7))
    assert np.std(dithered - bare) == pytest.approx(0.15, rel=0.05)  # same levels, plus dither
    volts = prbs_voltage(2.0, 1e-3, mean=12.0, amplitude=0.5, rng=np.random.default_rng(3))
    assert set(np.unique(volts)) == {11.5, 12.5} and volts[0] == 12.5


def test_push_and_release_experiments():
    runs = push_and_release(10, np.random.default_rng(3))
    again = push_and_release(10, np.random.default_rng(3))
    assert len(runs) == 10
    for (level, ext), (level2, ext2) in zip(runs, again, strict=True):
        assert 9.0 <= level <= 15.0 and level == level2 and ext.pushes == ext2.pushes
        toward, away = ext.pushes
        assert toward.start == 1.0 and 2.0 <= -toward.force <= 5.0
        assert 0.05 <= toward.duration <= 0.1
        assert away.start == 3.5 and 1.0 <= away.force <= 3.0
        assert 0.015 <= away.duration <= 0.025
    assert len({lv for lv, _ in runs}) == 10  # every experiment its own level


def test_alternating_pushes():
    ext = alternating_pushes(60.0, np.random.default_rng(2))
    pushes = ext.pushes
    assert pushes[0].start == 1.0 and pushes[-1].start < 59.5
    assert all(p.force < 0 for p in pushes[0::2]) and all(p.force > 0 for p in pushes[1::2])
    assert all(1.0 <= -p.force <= 5.0 and 0.05 <= p.duration <= 0.1 for p in pushes[0::2])
    assert all(1.0 <= p.force <= 3.5 and 0.015 <= p.duration <= 0.025 for p in pushes[1::2])
    gaps = np.diff([p.start for p in pushes])
    assert gaps.min() >= 1.0 and gaps.max() <= 3.0
