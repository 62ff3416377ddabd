"""Campaign files and run figures, without Dask or ROS (evie_bringup.campaigns)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from evie_bringup.analysis.metrics import Series, series_metrics
from evie_bringup.campaigns.spec import CampaignError, load_campaign

SCENARIO = """
name: short
duration: 3.0
rate_hz: 100.0
seed: 1
sim: {net_weight: 0.315, initial_height: 0.003}
setpoints: [{time: 0.0, height: 0.003}]
pushes: [{time: 1.0, force: -2.0, duration: 0.1}]
"""


def _write(tmp_path: Path, body: str) -> Path:
    (tmp_path / "short.yaml").write_text(SCENARIO)
    path = tmp_path / "c.yaml"
    path.write_text("name: c\nscenario: short.yaml\n" + body)
    return path


def test_runs_are_the_grid_times_the_draws_and_depend_on_their_index_only(tmp_path):
    spec = load_campaign(_write(tmp_path, """
seed: 3
runs: 4
grid: {sim.net_weight: [0.30, 0.32]}
draws:
  pushes[0].force: {uniform: [-5.0, 5.0]}
  sim.sensor_height_noise: {choice: [5.0e-5, 1.0e-4]}
  controller.pid.kp: {loguniform: [10.0, 1000.0]}
"""))
    assert spec.n_runs == 8 and spec.varied[0] == "sim.net_weight"
    values = [spec.run_values(i) for i in range(8)]
    assert [v["sim.net_weight"] for v in values] == [0.30] * 4 + [0.32] * 4
    assert all(-5.0 <= v["pushes[0].force"] <= 5.0 for v in values)
    assert all(10.0 <= v["controller.pid.kp"] <= 1000.0 for v in values)
    assert len({v["pushes[0].force"] for v in values}) == 4  # 4 draws, the same per point
    for i in range(4):  # paired: both weights meet the same pushes and the same noise
        assert {k: v for k, v in values[i].items() if k != "sim.net_weight"} == \
            {k: v for k, v in values[i + 4].items() if k != "sim.net_weight"}
        assert spec.run_mapping(i)["seed"] == spec.run_mapping(i + 4)["seed"]
    assert spec.run_values(5) == values[5]  # the same again, in any order
    mapping = spec.run_mapping(5)
    assert mapping["pushes"][0]["force"] == values[5]["pushes[0].force"]
    assert mapping["sim"]["net_weight"] == 0.32 and mapping["sim"]["initial_height"] == 0.003
    assert mapping["seed"] != spec.run_mapping(4)["seed"]


@pytest.mark.parametrize(("body", "match"), [
    ("grid: {sim.no_such: [1]}", r"^sim.no_such: not a parameter of the sim node$"),
    ("draws: {sim.net_weight: {uniform: [0.3, 200.0]}}",
     r"^sim.net_weight = 200.0: sim.net_weight must be in \[-100, 100\]"),
    ("draws: {controller.mode: {choice: [lqr, mpc2]}}", r"controller.mode must be one of"),
    ("grid: {'pushes[3].force': [1.0]}", r"^pushes\[3\].force: the base scenario has 1 pushes"),
    ("grid: {'pushes[0].push': [1.0]}", r"^pushes\[0\].push: pushes have the fields"),
    ("grid: {duration: [-1.0]}", r"duration: must be > 0"),
    ("draws: {duration: {normal: [1, 2]}}", r"^draws.duration: must be one of"),
    ("draws: {duration: {loguniform: [0.0, 2.0]}}", r"needs lo <= hi and lo > 0"),
    ("grid: {sim.net_weight: [0.3]}\ndraws: {sim.net_weight: {uniform: [0.3, 0.4]}}",
     r"in both grid and draws"),
    ("runs: 0", r"^runs: must be an integer >= 1"),
    ("wat: 1", r"unknown key\(s\) wat"),
    ("grid: {name: [x]}", r"^name: not a key a campaign can vary"),
])
def test_a_campaign_that_cannot_run_is_refused_in_one_line(tmp_path, body, match):
    with pytest.raises(CampaignError, match=match) as exc:
        load_campaign(_write(tmp_path, body))
    assert "\n" not in str(exc.value)


def test_a_campaign_file_that_is_not_a_regular_file_is_refused(tmp_path):
    import os

    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(CampaignError, match="not a regular file"):
        load_campaign(fifo)


def _series(h: np.ndarray, dt: float = 0.01) -> Series:
    s = Series()
    for k, hk in enumerate(h):
        t_ns = round(k * dt * 1e9)
        s.truth.append((t_ns, float(hk), 0.5 + 0.01 * k, 0.1 * math.sin(k)))
        # MISMATCH (3) from 2.0 s on; the Fd band misses its 0.01 N error until 1.5 s
        s.estimate.append((t_ns, 0.5 + 0.01 * k, 0.1 * math.sin(k) + 0.01, 3 if k >= 200 else 0,
                           0.001, 0.004 if k < 150 else 0.006))
        s.state.append(float(hk))
        s.command.append(15.0 if k < 3 else 10.0)
    return s


def test_run_figures_of_a_known_trajectory():
    h = np.full(300, 3e-3)
    h[100:110] = 0.1e-3          # 0.1 s in contact after the push at 1.0-1.1 s
    h[110:150] = 3.5e-3          # 0.5 mm off until 1.5 s
    out = series_metrics(_series(h), dt=0.01, setpoints=[(0.0, 3e-3)], default_setpoint=3e-3,
                      pushes=[(1.0, 1.1)], duration=3.0, voltage_limits=(0.0, 15.0),
                      height_range=(-0.005, 0.2))
    assert out["contact_time"] == pytest.approx(0.10)
    assert not out["escaped"] and math.isnan(out["escape_time"])
    assert out["settling_max"] == pytest.approx(0.4)  # from 1.1 s to 1.5 s
    assert out["height_error_max"] == pytest.approx(2.9e-3)
    assert out["fg_fit"] == pytest.approx(100.0) and out["fg_rmse"] == pytest.approx(0.0)
    assert out["fd_rmse"] == pytest.approx(0.01)
    assert out["saturation_time"] == pytest.approx(0.03)
    assert out["samples"] == 300 and out["out_of_range"] == 0
    assert out["first_alarm_time"] == pytest.approx(2.0)
    assert out["mismatch_share"] == pytest.approx(100 / 300)
    assert out["fg_band_coverage"] == 1.0 and out["fd_band_coverage"] == pytest.approx(0.5)
    assert out["fg_band_width"] == pytest.approx(0.004)
    assert out["fd_band_width"] == pytest.approx(0.020)


def test_an_escape_is_found_and_timed_and_its_push_never_settles():
    h = np.full(300, 3e-3)
    h[150:] = np.linspace(3e-3, 0.3, 150)  # leaves the film from 1.5 s
    out = series_metrics(_series(h), dt=0.01, setpoints=[], default_setpoint=3e-3,
                      pushes=[(1.0, 1.1)], duration=3.0, voltage_limits=(0.0, 15.0),
                      height_range=(-0.005, 0.2))
    assert out["escaped"] and out["escape_time"] == pytest.approx(1.62)  # h > 25 mm at 1.62 s
    assert out["unsettled_pushes"] == 1 and math.isnan(out["settling_max"])
    assert out["out_of_range"] == int(np.count_nonzero(h > 0.2))


def test_a_run_without_pushes_has_no_settling_figures():
    out = series_metrics(_series(np.full(100, 3e-3)), dt=0.01, setpoints=[],
                      default_setpoint=3e-3, pushes=[], duration=1.0,
                      voltage_limits=(0.0, 15.0), height_range=(-0.005, 0.2))
    assert math.isnan(out["settling_max"]) and out["unsettled_pushes"] == 0
    assert out["height_error_max"] == pytest.approx(0.0) and out["contact_time"] == 0.0
