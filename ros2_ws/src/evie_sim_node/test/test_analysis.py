"""Equilibria vs a brute-force scan, the paper's linear/pseudo-linear models, venturi fit."""

import numpy as np
import pytest

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import (
    equilibria,
    linearise,
    pseudo_linear,
    regime,
    rms_velocity,
    stable_equilibrium,
    static_force,
    venturi_fit,
    venturi_parabola_fit,
)
from evie_sim_node.errors import ParameterError
from evie_sim_node.integrate import simulate

T12 = 2.43e-3 * 144.0


def brute_force_roots(params, voltage, h_max=0.2, n=400001):
    h = np.linspace(0.0, h_max, n)
    f = static_force(params, h, voltage)
    i = np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)[0]
    # linear interpolation inside each bracket
    return h[i] - f[i] * (h[i + 1] - h[i]) / (f[i + 1] - f[i]), -(f[i + 1] - f[i])


class TestEquilibria:
    @pytest.mark.parametrize("beta", [1.6, 1.2, 0.9, 0.5, 0.25])
    @pytest.mark.parametrize("roughness", [0.0, 0.008])
    def test_match_brute_force_scan(self, beta, roughness):
        p = PlantParams(net_weight=beta * T12, roughness=roughness)
        found = [e for e in equilibria(p, 12.0) if not e.in_contact]
        roots, slopes = brute_force_roots(p, 12.0)
        assert len(found) == len(roots) > 0
        for e, r, s in zip(found, roots, slopes, strict=True):
            assert e.height == pytest.approx(r, abs=2e-7)
            assert e.stable == (s > 0)
            assert abs(float(static_force(p, e.height, 12.0))) < 1e-9

    def test_counts_and_positions_per_beta(self):
        heights = {}
        for beta in (1.6, 0.9, 0.5, 0.25):
            eqs = equilibria(PlantParams(net_weight=beta * T12), 12.0)
            heights[beta] = [(round(e.height * 1e3, 2), e.stable) for e in eqs]
        assert heights[1.6] == [(1.46, True)]  # on the film, no unstable point
        for beta in (0.9, 0.5, 0.25):  # a stable film point and an unstable one further out
            (h_s, s1), (h_u, s2) = heights[beta]
            assert s1 and not s2 and h_s < h_u
        # a lighter body rides higher and its unstable point comes closer
        assert heights[0.9][0][0] < heights[0.5][0][0] < heights[0.25][0][0]
        assert heights[0.9][1][0] > heights[0.5][1][0] > heights[0.25][1][0]

    def test_stable_point_dynamics_figures(self):
        eq = stable_equilibrium(PlantParams(), 12.0)
        assert eq.natural_frequency == pytest.approx(np.sqrt(eq.stiffness / 1.48))
        assert 0.0 < eq.damping_ratio < 1.0
        assert eq.ground_force == pytest.approx(0.56 - T12, abs=1e-9)

    def test_resting_in_contact(self):
        eqs = equilibria(PlantParams(net_weight=2.0), 12.0)
        assert eqs[0].in_contact and eqs[0].height < 0 and eqs[0].stable
        with pytest.raises(ParameterError, match="no stable equilibrium"):
            stable_equilibrium(PlantParams(net_weight=2.0), 12.0)


@pytest.fixture(scope="module")
def runs():
    p = PlantParams(net_weight=0.9 * T12)
    eq = stable_equilibrium(p, 12.0)
    t = np.arange(0, 5.0 + 1e-9, 2e-3)
    nl = simulate(Plant(p), [eq.height + 3e-3, 0.0], t, 12.0, substeps=2)
    lin = linearise(p, eq).initial_response([3e-3, 0.0], t)
    pl_model = pseudo_linear(p, eq, rms_velocity(nl.velocity))
    pl = pl_model.initial_response([3e-3, 0.0], t)
    return t, nl.height - eq.height, lin[0], pl[0], pl_model


class TestFig13:
    """Released 3 mm above the stable point (beta = 0.9, 12 V)."""

    def test_linearised_model_does_not_decay(self, runs):
        t, _, lin, _, _ = runs
        assert np.abs(lin[t > 4.0]).max() == pytest.approx(3e-3, rel=1e-3)

    def test_pseudo_linear_converges_smoothly(self, runs):
        t, _, _, pl, model = runs
        assert np.abs(pl[t > 4.0]).max() < 0.02 * 3e-3
        # a single exponential envelope: every half-swing shrinks by the same factor
        peaks = np.abs(pl[1:-1][(np.abs(pl[1:-1]) > np.abs(pl[:-2]))
                               & (np.abs(pl[1:-1]) >= np.abs(pl[2:]))])
        ratios = peaks[1:6] / peaks[:5]
        assert np.ptp(ratios) < 0.02 * ratios.mean()
        assert np.all(np.real(np.linalg.eigvals(model.A)) < 0)

    def test_nonlinear_model_shows_damped_asymmetric_oscillation(self, runs):
        t, nl, _, pl, _ = runs
        crossings = np.count_nonzero(np.sign(nl[:-1]) * np.sign(nl[1:]) < 0)
        assert crossings >= 4
        assert np.abs(nl[t > 4.0]).max() < 0.1 * 3e-3
        # the stiff film side stops the fall sooner than a linear model predicts
        assert abs(nl.min()) < abs(pl.min()) - 0.3e-3


class TestVenturiFit:
    def test_parabola_of_the_default_well(self):
        fit = venturi_fit(PlantParams(), 12.0)
        assert fit.curvature > 0
        assert 6e-3 < fit.h_vertex < 10e-3
        assert fit.f_vertex == pytest.approx(-0.30, abs=0.02)
        assert fit.rms_residual < 0.1 * abs(fit.f_vertex)

    def test_exact_on_a_parabola(self):
        h = np.linspace(0, 0.02, 201)
        fit = venturi_parabola_fit(h, -0.3 + 4000.0 * (h - 8e-3) ** 2, (4e-3, 12e-3))
        assert fit.h_vertex == pytest.approx(8e-3)
        assert fit.curvature == pytest.approx(4000.0)
        assert fit.rms_residual < 1e-12

    def test_no_suction_refused(self):
        with pytest.raises(ParameterError, match="no suction"):
            venturi_parabola_fit(np.linspace(0, 1, 10), np.ones(10))


def test_linear_model_input_gain_matches_finite_difference():
    p = PlantParams()
    eq = stable_equilibrium(p, 12.0)
    m = linearise(p, eq)
    dv = 1e-5
    dfdv = (static_force(p, eq.height, 12.0 + dv) - static_force(p, eq.height, 12.0 - dv)) / (
        2 * dv
    )
    assert m.B[1, 0] == pytest.approx(float(dfdv) / 1.48, rel=1e-6)
    assert m.A[1, 1] == 0.0 and m.A[1, 0] == pytest.approx(-eq.stiffness / 1.48)
    assert m.to_control().nstates == 2


def test_regime_names():
    assert regime(0.5, -1e-4, T12) == "contact"
    assert regime(0.2, 1e-3, T12) == "film"
    assert regime(-0.2, 8e-3, T12) == "venturi"
    assert regime(0.02, 45e-3, T12) == "fountain"
    assert regime(1e-4, 0.1, T12) == "free_stream"
