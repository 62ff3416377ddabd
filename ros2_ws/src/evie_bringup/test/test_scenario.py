"""Scenario files: loading, validation with named keys, the excitation profile."""

from pathlib import Path

import numpy as np
import pytest

from evie_bringup.errors import ScenarioError
from evie_bringup.runners.scenario import excitation_voltage, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(text)
    return path


def test_shipped_scenarios_load():
    paths = sorted(SCENARIOS.glob("*.yaml"))
    assert paths, "no scenarios shipped"
    for path in paths:
        scenario = load_scenario(path)
        assert scenario.duration > 0 and scenario.steps == round(scenario.duration *
                                                                  scenario.rate_hz)


def test_events_are_parsed_in_si_units(tmp_path):
    s = load_scenario(_write(tmp_path, """
name: t
duration: 10
rate_hz: 50
setpoints: [{time: 0, height: 0.003}, {time: 5, height: 0.004}]
pushes: [{time: 2, force: -5, duration: 0.1}]
buoyancy_changes: [{time: 7, delta: 0.2}]
"""))
    assert s.steps == 500
    assert [sp.height for sp in s.setpoints] == [0.003, 0.004]
    assert (s.pushes[0].force, s.pushes[0].duration) == (-5.0, 0.1)
    assert s.buoyancy_changes[0].delta == 0.2


@pytest.mark.parametrize(("text", "match"), [
    ("name: t\n", "missing key 'duration'"),
    ("name: t\nduration: -1\n", "duration: must be > 0"),
    ("name: t\nduration: 1\nmode: fast\n", "mode: must be one of"),
    ("name: t\nduration: 1\nwarp: 9\n", "unknown key"),
    ("name: t\nduration: 1\npushes: [{time: 2, force: -5, duration: 0.1}]\n",
     r"pushes\[0\].time: 2.0 s is outside"),
    ("name: t\nduration: 5\npushes: [{time: 2, force: .nan, duration: 0.1}]\n",
     r"pushes\[0\].force: must be a finite"),
    ("name: t\nduration: 5\nsetpoints: [{time: 3, height: 0.003}, {time: 1, height: 0.003}]\n",
     "must be sorted"),
    ("name: t\nduration: 5\ncontroller_mode: excitation\n", "needs 'excitation'"),
    ("[1, 2]\n", "must be a YAML mapping"),
])
def test_bad_scenarios_name_the_key(tmp_path, text, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(_write(tmp_path, text))


def test_missing_file_is_one_clear_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"scenario .*nope.yaml: cannot read"):
        load_scenario(tmp_path / "nope.yaml")


BOMB = "".join([
    "a: &a [x, x, x, x, x, x, x, x, x]\n",
    *(f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
      f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
      f"*{chr(97 + i)}]\n" for i in range(8)),
    "name: bomb\nduration: 1\n",
])


def test_file_inputs_are_bounded_before_anything_is_parsed(tmp_path):
    """A 1 KB alias bomb (9^9 strings), /dev/zero and a FIFO are refused in one line, at
    once, without reading more than the size cap."""
    import os
    import time

    from evie_bringup.runners.scenario import MAX_SCENARIO_BYTES

    bomb = _write(tmp_path, BOMB)
    assert bomb.stat().st_size < 1024
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:
        f.truncate(MAX_SCENARIO_BYTES + 1)
    for path, words in ((bomb, "YAML aliases"), (Path("/dev/zero"), "not a regular file"),
                        (fifo, "not a regular file"), (big, "1,048,577 bytes, more than")):
        t0 = time.perf_counter()
        with pytest.raises(ScenarioError, match=words) as info:
            load_scenario(path)
        assert time.perf_counter() - t0 < 5.0 and len(str(info.value)) < 300


@pytest.mark.parametrize(("text", "match"), [
    ("name: t\nduration: 1.0e+9\n", "duration: 1e[+]09 s is more than the 3600 s"),
    ("name: t\nduration: 1.0e+6\n", "duration: 1e[+]06 s is more than the 3600 s"),
    ("name: t\nduration: 10\nrate_hz: 1.0e+6\n", "rate_hz: 1e[+]06 Hz is more than the 5000"),
    ("name: t\nduration: 10\npushes:\n" + "- {time: 1.0, force: -1.0, duration: 0.01}\n"
     * 10_001, "pushes: 10,001 events, more than the 10,000"),
])
def test_sizes_of_a_run_are_bounded(tmp_path, text, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(_write(tmp_path, text))


def test_excitation_profile_is_seeded_and_within_range(tmp_path):
    text = """
name: ex
duration: 20
rate_hz: 100
controller_mode: excitation
excitation: {voltage: [9, 13], hold: [0.5, 1.0], dither: 0.0, seed: 3}
"""
    a = excitation_voltage(load_scenario(_write(tmp_path, text)))
    b = excitation_voltage(load_scenario(_write(tmp_path, text)))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2000,)
    assert 9.0 <= a.min() and a.max() <= 13.0
    levels = np.flatnonzero(np.diff(a)) + 1
    holds = np.diff(np.concatenate([[0], levels]))
    assert holds.min() >= 50 and holds.max() <= 100  # 0.5 to 1.0 s at 100 Hz


def test_voltage_steps_give_a_deterministic_profile(tmp_path):
    s = load_scenario(_write(tmp_path, """
name: steps
duration: 3
rate_hz: 10
controller_mode: excitation
voltage_steps: [{time: 0, voltage: 12}, {time: 1, voltage: 10}]
"""))
    v = excitation_voltage(s)
    np.testing.assert_array_equal(v, [12] * 10 + [10] * 20)


def test_plant_changes_reach_the_simulator_as_its_parameter(tmp_path):
    from evie_bringup.runners.scenario import SIM, node_parameters

    s = load_scenario(_write(tmp_path, """
name: worn
duration: 20.0
plant_changes:
  - {time: 10.0, k_thrust: 0.0017, gf_s: 1.5}
"""))
    assert s.plant_changes[0].time == 10.0
    assert s.plant_changes[0].values == {"k_thrust": 0.0017, "gf_s": 1.5}
    assert node_parameters(s)[SIM]["plant_changes"] == ["10.0 k_thrust=0.0017 gf_s=1.5"]


@pytest.mark.parametrize("text, match", [
    ("plant_changes: [{time: 1.0}]", r"plant_changes\[0\]: needs 'time'"),
    ("plant_changes: [{time: 1.0, wings: 2}]", "not a plant parameter"),
    ("plant_changes: [{time: 1.0, mass: -1.0}]", "mass"),
    ("plant_changes: [{time: 99.0, mass: 0.6}]", "outside the run"),
])
def test_bad_plant_changes_name_the_key(tmp_path, text, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(_write(tmp_path, f"name: x\nduration: 20.0\n{text}\n"))
