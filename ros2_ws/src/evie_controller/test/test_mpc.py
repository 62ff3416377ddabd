"""The MPC law on the shipped default model: the LQR's moves while nothing binds, the pump's
and the film's limits as constraints, and a command every step when the solver fails."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from evie_controller.config import build_law, configure
from evie_controller.errors import DesignError
from evie_controller.mpc import MpcLaw, MpcSettings
from evie_controller.parameters import resolve_values
from evie_controller.plant import LiftedPlant
from evie_model.model_file import load_model, resolve_model_path


@pytest.fixture(scope="module")
def model():
    return load_model(resolve_model_path("default"))


def _law(model, mode: str, **params):
    config = configure(resolve_values({"mode": mode, **params}), model).config
    return build_law(config, LiftedPlant.from_lifted(model))


def _offset(law, dh: float) -> np.ndarray:
    X = np.array(law.equilibrium.X[:4], dtype=float)
    X[0] += dh
    return X


def test_without_active_constraints_the_plan_starts_with_the_lqr_move(model):
    # the LQR of the MPC's weights; a budget no loaded machine misses (the fallback is
    # tested below)
    mpc = _law(model, "mpc", **{"mpc.time_budget": 1.0})
    lqr = _law(model, "lqr", **{"lqr.q_height": mpc.settings.q_height,
                                "lqr.q_integral": mpc.settings.q_integral})
    assert isinstance(mpc, MpcLaw)
    for _ in range(30):  # 0.05 mm high: small moves, within every limit
        a, b = lqr.update(_offset(lqr, 0.05e-3)), mpc.update(_offset(mpc, 0.05e-3))
        assert b.voltage == pytest.approx(a.voltage, abs=2e-4)
        assert b.limited == a.limited == ""
    assert mpc.counts["solved"] == 30 and mpc.counts["lqr"] == 0


def test_the_pump_limits_are_constraints_not_clamps(model):
    """Far below the setpoint the LQR asks for more thrust than 15 V gives and is clamped;
    the MPC's request is within the slew's reach from the first step."""
    lqr, mpc = _law(model, "lqr"), _law(model, "mpc", **{"mpc.time_budget": 1.0})
    v0 = mpc.actuator.voltage
    a, b = lqr.update(_offset(lqr, -2.5e-3)), mpc.update(_offset(mpc, -2.5e-3))
    lim = mpc.limits
    assert a.limited in ("v_max", "v_min", "slew") and a.requested_thrust > lim.thrust_max
    d = lim.slew_rate * mpc.plant.dt
    reach = (lim.thrust(max(lim.v_min, v0 - d)), lim.thrust(min(lim.v_max, v0 + d)))
    assert abs(b.voltage - v0) <= d + 1e-9
    assert lim.thrust_min - 1e-9 <= b.requested_thrust <= lim.thrust_max + 1e-9
    assert reach[0] <= lim.thrust(b.voltage) <= reach[1] + 1e-9
    assert b.limited == ""  # nothing left to clamp: the plan already respected the pump


def test_a_failed_solve_falls_back_to_the_previous_plan_then_to_the_lqr(model):
    """Every solve late (a budget no solve meets): the 3-step plan's two remaining moves,
    then the LQR's answer, each counted; a command every step."""
    mpc = _law(model, "mpc", **{"mpc.horizon": 3})
    lqr = _law(model, "lqr")
    mpc.update(_offset(mpc, 0.2e-3))
    plan = mpc._moves.copy()
    mpc.problem.settings = replace(mpc.problem.settings, time_budget=1e-12)
    u_s = mpc.reference_equilibrium()[1]
    outs = [mpc.update(_offset(mpc, 0.2e-3)) for _ in range(4)]
    assert mpc.counts == {"solved": 1, "shifted": 2, "lqr": 2, "measured": 0}
    assert [o.requested_thrust for o in outs[:2]] == pytest.approx(list(u_s + plan[1:]),
                                                                   abs=1e-12)
    for o in outs[2:]:  # the LQR's request of that state
        lqr.actuator.voltage, lqr.z, lqr._reference = mpc.actuator.voltage, mpc.z, \
            mpc.reference
        assert np.isfinite(o.voltage)


def test_the_mpc_parameters_are_checked(model):
    with pytest.raises(DesignError, match="contact_margin < height_max"):
        MpcSettings(contact_margin=5e-3, height_max=4e-3)
    with pytest.raises(ValueError, match=r"mpc.horizon must be in \[1, 500\]"):
        resolve_values({"mode": "mpc", "mpc.horizon": 0})


def test_a_known_external_force_is_predicted_through_the_models_own_column(model):
    """The heights the QP predicts for a known push (no move planned) are the lifted model's
    own: xi+ = A xi + B p + B_d dd_k, h = y0 + xi + D p + D_d dd_k, dd_k = decay^k dd."""
    mpc = _law(model, "mpc", **{"mpc.horizon": 8, "mpc.disturbance_decay": 0.5})
    plant, prob, st = mpc.plant, mpc.problem, mpc.settings
    assert np.abs(plant.Bd).max() > 0.0  # the shipped model has the external-force input
    N, n = prob.N, plant.n
    rng = np.random.default_rng(3)
    s0 = np.concatenate([rng.normal(0.0, 1e-4, n), [0.01, 1e-5]])
    r, u_s, dd = 3e-3, mpc.reference_equilibrium()[1], 2.0
    lo, _ = prob.bounds(s0, r, u_s, (0.0, 1.0), dd)
    h_qp = st.contact_margin - r - lo[2 * N:3 * N] + r  # h_k, k = 1 .. N
    xi, p, h = s0[:n].copy(), s0[n], []
    for k in range(N):
        xi = plant.A @ xi + plant.B * p + plant.Bd * dd * 0.5 ** k
        p = 0.0  # the planned moves are all zero (the thrust at u*)
        h.append(r + xi[0] + plant.D[0] * p + plant.Dd[0] * dd * 0.5 ** (k + 1))
    assert h_qp == pytest.approx(h, abs=1e-12)
    lo0, _ = prob.bounds(s0, r, u_s, (0.0, 1.0), 0.0)
    assert np.abs(lo0[2 * N:3 * N] - lo[2 * N:3 * N]).max() > 1e-6  # the push moves them


def test_the_measured_disturbance_changes_the_move_only_when_it_is_known(model):
    """NaN (the observer has no external force input), the operating point's own force, or
    ``mpc.measured_disturbance`` off: the same move as without; a known 3 N push away: a
    different one, counted."""
    def first(**kw):
        disturbance = kw.pop("disturbance", float("nan"))
        law = _law(model, "mpc", **{"mpc.time_budget": 1.0, **kw})
        return law.update(_offset(law, 0.2e-3), disturbance).requested_thrust, law

    base, _ = first()
    d0 = LiftedPlant.from_lifted(model).d0
    assert first(disturbance=d0)[0] == pytest.approx(base, abs=1e-9)
    off, law = first(disturbance=3.0, **{"mpc.measured_disturbance": False})
    assert off == pytest.approx(base, abs=1e-9) and law.counts["measured"] == 0
    known, law = first(disturbance=3.0)
    assert abs(known - base) > 1e-3 and law.counts["measured"] == 1


def test_the_counts_go_on_when_a_parameter_change_rebuilds_the_law(model):
    first = _law(model, "mpc", **{"mpc.time_budget": 1.0})
    for _ in range(5):
        first.update(_offset(first, 0.05e-3))
    config = configure(resolve_values({"mode": "mpc", "mpc.time_budget": 1.0,
                                       "height_setpoint": 0.0025}), model).config
    second = build_law(config, LiftedPlant.from_lifted(model), first)
    second.update(_offset(second, 0.05e-3))
    assert second.counts["solved"] == 6 and second.setpoint == 0.0025
