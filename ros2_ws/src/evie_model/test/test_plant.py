"""Plant: the updfcn convention, force breakdown, contact and travel limit, scalar fast path."""

import numpy as np
import pytest

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams


@pytest.fixture
def plant():
    return Plant(PlantParams())


class TestDynamics:
    def test_f_convention_and_balance(self, plant):
        x = np.array([3e-3, 0.01])
        u = np.array([12.0, -0.2])
        dx = plant.f(0.0, x, u)
        fb = plant.forces(x, u)
        assert dx[0] == 0.01
        expected = (fb.jet + fb.ground + fb.drag + fb.external + fb.contact - fb.net_weight)
        assert dx[1] == pytest.approx(float(expected) / 1.48)
        assert float(fb.jet) == pytest.approx(2.43e-3 * 144)
        assert float(fb.contact) == 0.0
        assert float(fb.drag) < 0.0  # opposes the upward velocity

    def test_vectorised_states(self, plant):
        h = np.linspace(-1e-4, 0.03, 7)
        x = np.stack([h, np.full(7, -0.02)])
        dx = plant.f(0.0, x, np.array([12.0, 0.0]))
        assert dx.shape == (2, 7)
        for i in range(7):
            assert dx[1, i] == pytest.approx(plant.f(0.0, x[:, i], [12.0, 0.0])[1])

    def test_params_override_like_python_control(self, plant):
        x, u = np.array([3e-3, 0.0]), np.array([12.0, 0.0])
        heavier = plant.f(0.0, x, u, {"net_weight": 1.0})
        assert heavier[1] < plant.f(0.0, x, u)[1]

    def test_voltage_limits(self, plant):
        assert float(plant.thrust(20.0)) == pytest.approx(2.43e-3 * 15.0**2)
        assert float(plant.thrust(-1.0)) == 0.0
        fb = plant.forces(np.array([3e-3, 0.0]), np.array([20.0, 0.0]))
        assert float(fb.voltage) == 15.0


class TestContact:
    def test_contact_only_pushes(self, plant):
        assert float(plant.contact_force(-1e-4, 0.0)) == pytest.approx(5.0)
        # separating fast: the damper would pull, so the contact force is zero instead
        assert float(plant.contact_force(-1e-5, 1.0)) == 0.0
        assert float(plant.contact_force(1e-4, -1.0)) == 0.0

    def test_travel_limit(self):
        p = Plant(PlantParams(travel_limit=0.05))
        assert float(p.contact_force(0.051, 0.0)) == pytest.approx(-50.0)
        assert float(Plant(PlantParams()).contact_force(0.051, 0.0)) == 0.0


class TestScalarPath:
    @pytest.mark.parametrize(
        "params",
        [
            PlantParams(),
            PlantParams(roughness=0.008, travel_limit=0.02),
            PlantParams(drag_model="mixed", ground_force="forward"),
            PlantParams(drag_model="linear"),
            PlantParams(drag_model="quadratic"),
        ],
    )
    def test_scalar_matches_numpy(self, params):
        plant = Plant(params)
        acc = plant.scalar_accel()
        forces = plant.scalar_forces()
        for h, w, v, fe in [(-2e-5, -0.01, 12.0, -5.0), (1e-3, 0.02, 10.0, 0.0),
                            (8e-3, -0.1, 14.0, 0.3), (0.03, 0.05, 0.0, 0.0)]:
            ref = float(plant.accel(h, w, v, fe))
            assert acc(h, w, v * v, fe) == pytest.approx(ref, rel=1e-12, abs=1e-12)
            fb = plant.forces(np.array([h, w]), np.array([v, fe]))
            np.testing.assert_allclose(forces(h, w, v * v),
                                       [float(fb.ground), float(fb.drag), float(fb.contact)],
                                       rtol=1e-12, atol=1e-15)

    def test_batch_plant_broadcasts_parameters(self):
        ps = [PlantParams(net_weight=w) for w in (0.2, 0.4, 0.6)]
        batch = Plant(ps)
        x = np.array([[3e-3] * 3, [0.0] * 3])
        a = batch.f(0.0, x, np.array([12.0, 0.0]))[1]
        for i, p in enumerate(ps):
            assert a[i] == pytest.approx(Plant(p).f(0.0, x[:, i], [12.0, 0.0])[1])
        with pytest.raises(TypeError):
            batch.scalar_accel()
