"""RK4: 4th-order convergence, scalar and batch paths agree, input handling."""

import numpy as np
import pytest

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.errors import ParameterError
from evie_sim_node.integrate import rk4_step, simulate, simulate_batch


def test_rk4_step_on_harmonic_oscillator():
    f = lambda t, x, u: np.array([x[1], -x[0]])  # noqa: E731
    x = np.array([1.0, 0.0])
    n = 100
    for k in range(n):
        x = rk4_step(f, k * 2 * np.pi / n, x, None, 2 * np.pi / n)
    np.testing.assert_allclose(x, [1.0, 0.0], atol=2e-6)


def test_rk4_converges_at_fourth_order_on_the_plant():
    # released 2 mm above the film point: a smooth nonlinear transient (no contact)
    plant = Plant(PlantParams(net_weight=0.9 * 0.34992))
    x0 = [4.7e-3, 0.0]
    ref = simulate(plant, x0, 1e-2, duration=0.5, substeps=256).x[:, -1]
    errors = []
    for sub in (1, 2, 4):
        end = simulate(plant, x0, 1e-2, duration=0.5, substeps=sub).x[:, -1]
        errors.append(np.abs(end - ref)[0])
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates > 3.6) and np.all(rates < 4.6), (errors, rates)


def test_scalar_and_batch_paths_agree():
    plant = Plant(PlantParams())
    push = ExternalForce()
    push.add_push(0.1, 0.1, -5.0)
    single = simulate(plant, [1.5e-3, 0.0], 1e-3, 12.0, push, duration=0.5, substeps=2)
    batch = simulate(plant, np.array([[1.5e-3, 2e-3], [0.0, 0.0]]), 1e-3, 12.0, push,
                     duration=0.5, substeps=2)
    np.testing.assert_allclose(batch.x[:, :, 0], single.x, rtol=1e-10, atol=1e-15)
    assert batch.x.shape == (2, 501, 2)
    assert single.external[150] == -5.0 and single.external[250] == 0.0


def test_batch_over_parameter_sets_matches_single_runs():
    ps = [PlantParams(net_weight=w, mass=m) for w, m in ((0.3, 0.3), (0.5, 0.35), (0.56, 0.25))]
    volts = np.linspace(11.0, 13.0, 301)
    res = simulate_batch(ps, [2e-3, 0.0], 1e-3, volts, duration=0.3)
    for i, p in enumerate(ps):
        one = simulate(Plant(p), [2e-3, 0.0], 1e-3, volts, duration=0.3)
        np.testing.assert_allclose(res.x[:, :, i], one.x, rtol=1e-9, atol=1e-14)


def test_inputs_callable_and_array_and_bad_grid():
    plant = Plant(PlantParams())
    a = simulate(plant, [1.5e-3, 0.0], 1e-3, lambda t: 12.0 if t < 0.1 else 13.0,
                 duration=0.2)
    b = simulate(plant, [1.5e-3, 0.0], np.arange(201) * 1e-3,
                 np.where(np.arange(201) < 100, 12.0, 13.0))
    np.testing.assert_allclose(a.x, b.x, atol=1e-15)
    assert a.voltage[150] == 13.0
    fb = a.forces()
    assert fb.jet.shape == (201,)
    with pytest.raises(ParameterError, match="t"):
        simulate(plant, [1e-3, 0.0], [0.0, 0.2, 0.1])
    with pytest.raises(ParameterError, match="voltage"):
        simulate(plant, [1e-3, 0.0], 1e-3, np.ones(7), duration=0.2)
    with pytest.raises(ParameterError, match="substeps"):
        simulate(plant, [1e-3, 0.0], 1e-3, duration=0.2, substeps=0)
