"""Paper's Fig. 10: a 5 N, 0.1 s push toward the surface at 12 V for four weight ratios."""

import numpy as np
import pytest

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import classify_push_response, equilibria
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.integrate import simulate_batch

BETAS = (1.6, 0.9, 0.5, 0.25)
T12 = 2.43e-3 * 144.0
PUSH_START, PUSH_LEN = 0.2, 0.1


@pytest.fixture(scope="module")
def responses():
    params = [PlantParams(net_weight=b * T12) for b in BETAS]
    eqs = [equilibria(p, 12.0) for p in params]
    h0 = np.array([e[0].height for e in eqs])
    push = ExternalForce()
    push.add_push(PUSH_START, PUSH_LEN, -5.0)
    # all four at once: one batch over parameter sets
    res = simulate_batch(params, np.stack([h0, np.zeros(4)]), 1e-3, 12.0, push,
                         duration=3.3, substeps=2)
    g = Plant(PlantParams()).ground
    h = np.linspace(1e-4, 0.02, 20000)
    film_edge = h[np.argmax(g.force(h, 12.0) < 0)]
    return res, eqs, film_edge


def classify(responses, i):
    res, eqs, film_edge = responses
    unstable = [e.height for e in eqs[i] if not e.stable]
    return classify_push_response(
        res.t, res.height[:, i], PUSH_START + PUSH_LEN, eqs[i][0].height, film_edge,
        unstable[0] if unstable else None,
    )


def test_the_push_presses_every_body_into_contact(responses):
    res = responses[0]
    assert np.all(res.height[(res.t > 0.25) & (res.t < 0.3)].min(axis=0) < 0.0)


def test_four_behaviours_in_order(responses):
    assert [classify(responses, i) for i in range(4)] == [
        "film",         # beta 1.6: settles on the film, never enters the venturi region
        "bounce",       # beta 0.9: one bounce into the venturi region, sucked back, settles
        "oscillation",  # beta 0.5: keeps oscillating through the window
        "escape",       # beta 0.25: thrown past the unstable equilibrium
    ]


def test_settled_cases_end_at_their_equilibrium(responses):
    res, eqs, _ = responses
    for i in (0, 1):
        assert res.height[-1, i] == pytest.approx(eqs[i][0].height, abs=5e-5)
    assert res.height[-1, 3] > 0.05  # escaped into free stream
