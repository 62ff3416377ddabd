"""PlantParams: docs/design.md's defaults, validation naming the field, YAML and dict loading."""

import math

import pytest

from evie_model.errors import EvieModelError, ParameterError
from evie_model.plant_params import PlantParams


class TestDefaults:
    def test_design_values(self):
        p = PlantParams()
        assert p.sz == pytest.approx(1.48)
        assert p.plate_area == pytest.approx(0.0189, abs=1e-4)
        assert p.area_ratio == pytest.approx(1.0)
        assert p.thrust(12.0) == pytest.approx(0.35, abs=0.001)
        assert p.beta() == pytest.approx(1.6, abs=0.01)

    def test_thrust_is_clipped_to_limits(self):
        p = PlantParams()
        assert p.thrust(100.0) == pytest.approx(p.k_thrust * p.v_max**2)
        assert p.thrust(-3.0) == 0.0


class TestValidation:
    @pytest.mark.parametrize(
        ("field", "value", "match"),
        [
            ("mass", -0.3, r"mass.*must be in \[0.001, 100\]"),
            ("net_weight", 1e9, r"net_weight.*\[-100, 100\]"),  # diverged the integrator
            ("added_mass", math.nan, "added_mass.*finite"),
            ("v_max", 0.0, "v_max"),
            ("v_max", -1.0, "v_max"),
            ("k_thrust", math.inf, "k_thrust.*finite"),
            ("roughness", -0.1, r"roughness.*\[0, 1\]"),
            ("drag_model", "cubic", "drag_model.*one of"),
            ("ground_force", "magic", "ground_force.*one of"),
            ("mass", "heavy", "mass.*number"),
            ("travel_limit", -0.05, "travel_limit"),
        ],
    )
    def test_bad_value_names_field(self, field, value, match):
        with pytest.raises(ParameterError, match=match) as info:
            PlantParams(**{field: value})
        assert info.value.field == field
        assert isinstance(info.value, EvieModelError) and isinstance(info.value, ValueError)

    def test_v_max_must_exceed_v_min(self):
        with pytest.raises(ParameterError, match="v_max.*v_min"):
            PlantParams(v_min=10.0, v_max=8.0)

    def test_table_family_needs_a_path(self):
        with pytest.raises(ParameterError, match="ground_force_table"):
            PlantParams(ground_force="table")

    def test_replace_validates(self):
        p = PlantParams().replace(mass=0.5)
        assert p.mass == 0.5 and p.sz == pytest.approx(1.68)
        with pytest.raises(ParameterError, match="mass"):
            p.replace(mass=-1.0)
        with pytest.raises(ParameterError, match="bogus"):
            p.replace(bogus=1.0)


class TestLoading:
    def test_from_dict_unknown_key(self):
        with pytest.raises(ParameterError, match="wingspan"):
            PlantParams.from_dict({"wingspan": 2.0})

    def test_from_dict_travel_limit_zero_is_none(self):
        assert PlantParams.from_dict({"travel_limit": 0.0}).travel_limit is None
        assert PlantParams.from_dict({"travel_limit": 0.05}).travel_limit == 0.05

    def test_round_trip_dict(self):
        p = PlantParams(mass=0.4, roughness=0.008)
        assert PlantParams.from_dict(p.to_dict()) == p

    def test_from_yaml_flat_and_ros(self, tmp_path):
        flat = tmp_path / "plant.yaml"
        flat.write_text("mass: 0.4\nnet_weight: 0.3\n")
        assert PlantParams.from_yaml(flat).mass == 0.4
        ros = tmp_path / "sim.yaml"
        ros.write_text("evie_sim:\n  ros__parameters:\n    rate_hz: 500.0\n    mass: 0.35\n")
        assert PlantParams.from_yaml(ros).mass == 0.35

    def test_from_yaml_bad_value_and_missing_file(self, tmp_path):
        bad = tmp_path / "bad.yaml"
        bad.write_text("mass: .nan\n")
        with pytest.raises(ParameterError, match="mass"):
            PlantParams.from_yaml(bad)
        with pytest.raises(ParameterError, match="cannot read"):
            PlantParams.from_yaml(tmp_path / "nope.yaml")

    def test_shipped_config_loads(self):
        from pathlib import Path

        # the simulator's shipped parameters (its package beside this one in ros2_ws/src)
        cfg = Path(__file__).resolve().parents[2] / "evie_sim_node" / "config" / "sim.yaml"
        assert PlantParams.from_yaml(cfg) == PlantParams()
