"""safe_voltage 'auto': derived from the model's operating point and k_T, 20 % of thrust below
the safety limit, for every robot the paper's Fig. 10 weights describe; a value that is set
is checked against that limit as before."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from evie_controller.config import configure, model_net_weight
from evie_controller.errors import LimitsError
from evie_controller.parameters import resolve_values
from evie_model.model_file import load_model, resolve_model_path
from evie_ros_common.robot import K_THRUST
from evie_ros_common.safety import FALLBACK_THRUST_MARGIN, fallback_voltage_range

#: W_net / T(12 V) of the paper's four Fig. 10 behaviours (docs/design.md).
FIG10_BETAS = (0.25, 0.5, 0.9, 1.6)


@pytest.fixture(scope="module")
def model():
    return load_model(resolve_model_path("default"))


def _weighing(model, net_weight: float):
    """``model`` with its operating point moved to a robot of ``net_weight`` [N]: the mean
    thrust makes up the force balance W_net = T0 + Fg0 + Fd0 + F_ext0."""
    u0 = np.array(model.u0, dtype=float)
    u0[list(model.inputs).index("thrust")] += net_weight - model_net_weight(model)
    return replace(model, u0=u0)


def test_the_shipped_model_gets_twenty_percent_of_thrust_below_its_limit(model):
    setup = configure(resolve_values({}), model)
    _, escape = fallback_voltage_range(model_net_weight(model), setup.config.limits.k_thrust)
    assert escape == pytest.approx(8.868, abs=1e-3)
    assert setup.config.safe_voltage == pytest.approx(math.sqrt(0.8) * escape, rel=1e-12)
    assert setup.config.safe_voltage == pytest.approx(7.932, abs=1e-3)
    assert setup.derived_note.startswith("safe_voltage auto: 7.932 V") and not \
        setup.safety_note


@pytest.mark.parametrize("beta", FIG10_BETAS)
def test_every_fig10_weight_configures_with_the_default(model, beta):
    w = beta * K_THRUST * 12.0**2
    heavier = _weighing(model, w)
    assert model_net_weight(heavier) == pytest.approx(w, rel=1e-12)
    config = configure(resolve_values({}), heavier).config
    film, escape = fallback_voltage_range(w, config.limits.k_thrust)
    assert (config.safe_voltage / escape) ** 2 == pytest.approx(1.0 - FALLBACK_THRUST_MARGIN,
                                                                rel=1e-12)
    assert film < config.safe_voltage < escape  # on the film, and it cannot escape
    if beta < 0.9:  # the old default 8.5 V is refused for the lighter robots
        with pytest.raises(LimitsError, match="safe_voltage = 8.5 is outside its safe range"):
            configure(resolve_values({"safe_voltage": 8.5}), heavier)


def test_a_value_that_is_set_is_checked_as_before(model):
    assert configure(resolve_values({"safe_voltage": 8.0}), model).config.safe_voltage == 8.0
    assert configure(resolve_values({"safe_voltage": 8}), model).config.safe_voltage == 8.0
    with pytest.raises(LimitsError, match=r"safe_voltage = 9 is outside its safe range "
                                          r"\[0, 8.868\]"):
        configure(resolve_values({"safe_voltage": 9.0}), model)
    assert configure(resolve_values({"safe_voltage": 9.0, "allow_unsafe_limits": True}),
                     model).safety_note


@pytest.mark.parametrize("value", ["fast", "Auto", -1.0, 49.0, True, [8.0], math.nan])
def test_anything_else_is_one_line_naming_the_parameter(value):
    with pytest.raises(LimitsError, match=r"^parameter safe_voltage must be 'auto' or a "
                                          r"number in \[0, 48\], got "):
        resolve_values({"safe_voltage": value})


def test_the_pump_limit_caps_the_derived_value(model):
    config = configure(resolve_values({"v_max": 7.0}), model).config
    assert config.safe_voltage == 7.0
