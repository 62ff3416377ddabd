"""Core tests of plant changes during a run (no ROS): the parameter's lines, the schedule,
and the runtime stepping the changed plant from its time on."""

from __future__ import annotations

import pytest

from evie_model.plant_params import PlantParams
from evie_ros_common.errors import ParameterValueError
from evie_sim_node.errors import ParameterError, SimError
from evie_sim_node.plant_changes import format_plant_change, parse_plant_changes, schedule
from evie_sim_node.sim_config import build_setup, make_runtime


def test_lines_parse_into_sorted_checked_changes():
    changes = parse_plant_changes(["12.5 gf_s=1.5", "10 k_thrust=0.0017 mass=0.6"])
    assert [c.time for c in changes] == [10.0, 12.5]
    assert changes[0].values == {"k_thrust": 0.0017, "mass": 0.6}
    assert changes[1].values == {"gf_s": 1.5}


@pytest.mark.parametrize("line, match", [
    ("k_thrust=0.001", "must start with a time"),
    ("-1 mass=0.6", "must start with a time"),
    ("10", "changes nothing"),
    ("10 mass", "not name=value"),
    ("10 wings=2", "not a plant parameter"),
    ("10 mass=-1", "mass"),
    ("10 drag_model=magic", "drag_model"),
])
def test_a_bad_line_is_refused_in_one_line(line, match):
    with pytest.raises(ParameterValueError, match=match):
        parse_plant_changes([line])


def test_format_and_parse_agree():
    line = format_plant_change(10.0, {"k_thrust": 0.0017, "drag_model": "mixed"})
    (change,) = parse_plant_changes([line])
    assert change.time == 10.0 and change.values == {"k_thrust": 0.0017, "drag_model": "mixed"}


def test_each_change_builds_on_the_one_before():
    base = PlantParams(net_weight=0.315)
    sched = schedule(base, parse_plant_changes(["5 mass=0.6", "8 gf_s=1.5"]))
    assert sched[0][1].mass == 0.6 and sched[0][1].gf_s == base.gf_s
    assert sched[1][1].mass == 0.6 and sched[1][1].gf_s == 1.5
    with pytest.raises(ParameterError, match="plant change at 3 s"):
        schedule(base, parse_plant_changes(["3 v_max=0.0"]))


def test_the_runtime_steps_the_changed_plant_from_its_time_on():
    setup = build_setup({"rate_hz": 100.0, "net_weight": 0.315, "initial_height": 0.003,
                         "pump_timeout": 0.0, "plant_changes": ["0.05 k_thrust=0.0017"]})
    rt = make_runtime(setup)
    rt.command(12.0)
    jets = []
    for _ in range(10):
        truth, _ = rt.step()
        jets.append(truth.jet_force)
    # the step from 0.05 s on is the first with the worn pump: its truth is at 0.06 s
    assert jets[4] == pytest.approx(2.43e-3 * 144.0)
    assert jets[5] == pytest.approx(0.0017 * 144.0)
    assert rt.counters.plant_changes == 1


def test_a_bad_change_keeps_the_simulator_from_starting():
    with pytest.raises(SimError, match="plant_changes"):
        build_setup({"plant_changes": ["soon mass=1"]})
