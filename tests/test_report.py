"""Run reports: metrics from a recorded closed-loop bag, plots, summary, bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix

from evie_bag import read_arrays
from evie_bringup.analysis.metrics import run_metrics
from evie_bringup.analysis.report import write_report
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run
from evie_model.linsys import nrmse_fit

SCENARIO = """
name: report_run
duration: 6.0
mode: lockstep
rate_hz: 100.0
seed: 9
model_file: default
controller_mode: lqr
sim: {net_weight: 0.315, initial_height: 0.003}
observer: {external_force_topic: /evie/truth}
setpoints: [{time: 0.0, height: 0.003}, {time: 3.0, height: 0.0025}]
pushes: [{time: 1.0, force: -3.0, duration: 0.05}]
"""


@pytest.fixture(scope="module")
def closed_loop_bag(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("report")
    path = tmp / "s.yaml"
    path.write_text(SCENARIO)
    return run(load_scenario(path), tmp, progress=False).bag


def test_metrics_match_the_bag(closed_loop_bag):
    arrays = read_arrays(closed_loop_bag)
    m = run_metrics(arrays)
    truth, est, pump = arrays["/evie/truth"], arrays["/evie/estimate"], arrays["/evie/pump_cmd"]
    assert m.complete and m.escapes == 0
    assert m.messages["/evie/truth"] == len(truth) >= 599
    assert m.duration == pytest.approx((truth.stamp_ns[-1] - truth.stamp_ns[0]) * 1e-9)
    assert m.max_height == pytest.approx(truth["height"].max())
    # Fits, recomputed independently on the samples both topics share (matched by stamp).
    common, ti, ei = np.intersect1d(truth.stamp_ns, est.stamp_ns, return_indices=True)
    assert common.size > 0.95 * len(truth)
    fg = float(nrmse_fit(truth["ground_force"][ti], est["ground_force"][ei]))
    assert m.ground_force_fit == pytest.approx(fg)
    # Height error against the setpoint in force: 3 mm, then 2.5 mm from t = 3 s.
    t = truth.time()
    setpoint = np.where(t <= 3.0 + 0.015, 0.003, 0.0025)
    closed = np.isin(truth.stamp_ns, pump.stamp_ns[np.isfinite(pump["height_setpoint"])])
    err = (truth["height"] - setpoint)[closed & (np.abs(t - 3.0) > 0.015)]
    assert m.height_max_error >= np.max(np.abs(err)) - 1e-9
    assert m.height_rms_error == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=0.05)
    assert 5e-4 < m.height_max_error < 4e-3  # the 3 N push presses it into contact


def test_escape_counting_uses_the_threshold(closed_loop_bag):
    arrays = read_arrays(closed_loop_bag)
    low = run_metrics(arrays, escape_height=0.0028)
    assert low.escapes >= 1  # the height crosses 2.8 mm upward at least once
    assert run_metrics(arrays).escapes == 0


def test_report_writes_plots_and_summary(closed_loop_bag, tmp_path):
    metrics, paths = write_report(closed_loop_bag, tmp_path / "rep")
    names = sorted(p.name for p in paths)
    assert names == ["forces.png", "overview.png", "summary.md"]
    for png in (tmp_path / "rep").glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 20_000
    summary = (tmp_path / "rep" / "summary.md").read_text()
    assert f"| escapes (h > 25 mm) | {metrics.escapes} |" in summary
    assert f"{metrics.ground_force_fit:.1f} %" in summary
    assert "| `/evie/truth` |" in summary
    assert not list((tmp_path / "rep").glob(".*"))  # no temporary files left
    # the bands: recomputed from the bag, and written in the summary
    arrays = read_arrays(closed_loop_bag)
    truth, est = arrays["/evie/truth"], arrays["/evie/estimate"]
    _, ti, ei = np.intersect1d(truth.stamp_ns, est.stamp_ns, return_indices=True)
    inside = (np.abs(est["drag_force"][ei] - truth["drag_force"][ti])
              <= 2.0 * est["drag_force_std"][ei])
    assert metrics.drag_force_coverage == pytest.approx(inside.mean())
    assert 0.85 < metrics.drag_force_coverage <= 1.0
    assert metrics.mismatch_share == 0.0 and np.isnan(metrics.first_mismatch)
    assert f"| Fd +-2 sigma band holds the truth | {100 * inside.mean():.1f} % |" in summary
    assert "| first MISMATCH | none |" in summary


def test_report_command_fails_in_one_line_on_a_bad_bag(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all" * 10)
    exe = Path(get_package_prefix("evie_bringup")) / "lib/evie_bringup/report"
    result = subprocess.run([sys.executable, str(exe), str(bad), "-o", str(tmp_path / "r")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("report: error:"), result.stderr


def test_reobserving_the_bag_with_the_runs_own_parameters_gives_the_recorded_estimates(
        closed_loop_bag):
    """The observer core over the bag's samples, with the parameters the stack gave the
    observer node, is that node: the same estimates, sample by sample (so another form run
    this way is what its node would have published)."""
    from evie_bringup.analysis.reobserve import reobserve
    from evie_bringup.runners.scenario import OBSERVER, node_parameters

    arrays = read_arrays(closed_loop_bag)
    scenario_path = closed_loop_bag.parent / "s.yaml"
    params = node_parameters(load_scenario(scenario_path))[OBSERVER]
    again = reobserve(arrays, params)
    est = arrays["/evie/estimate"]
    np.testing.assert_array_equal(again.stamp_ns, est.stamp_ns)
    for name in ("height", "velocity", "ground_force", "drag_force", "height_std",
                 "velocity_std", "ground_force_std", "drag_force_std", "model_check"):
        np.testing.assert_allclose(again[name], est[name], rtol=1e-12, atol=1e-15,
                                   err_msg=name)
    np.testing.assert_array_equal(again["status"], est["status"])


def test_report_compares_another_form_side_by_side(closed_loop_bag, tmp_path):
    from evie_model.model_file import resolve_model_path

    paper = {"model_file": str(resolve_model_path("default")), "form": "paper",
             "external_force_topic": "/evie/truth"}
    metrics, paths = write_report(closed_loop_bag, tmp_path / "r", compare={"paper form": paper})
    fg, fd = metrics.compared["paper form"]
    assert 0.0 < fg < metrics.ground_force_fit and fd < metrics.drag_force_fit
    assert "Fg estimate fit, paper form" in metrics.table()
    assert (tmp_path / "r" / "forces.png").stat().st_size > 10_000


def test_laws_are_compared_from_their_bags(closed_loop_bag, tmp_path):
    """The law table's figures, recomputed from the bag: IAE against the setpoint in force,
    the lowest true height, the share of commands at a pump limit; one plot of them all."""
    from evie_bringup.analysis.laws import compare_laws, law_figures

    arrays = read_arrays(closed_loop_bag)
    f = law_figures(arrays)
    truth, pump = arrays["/evie/truth"], arrays["/evie/pump_cmd"]
    idx = np.searchsorted(pump.stamp_ns, truth.stamp_ns, side="right") - 1
    err = np.abs(truth["height"] - pump["height_setpoint"][np.clip(idx, 0, None)])
    err[idx < 0] = np.nan
    ok = np.isfinite(err)
    assert f.iae == pytest.approx(float(np.sum(err[ok]) * 0.01), rel=0.02)
    assert f.lowest_height == pytest.approx(truth["height"].min())
    v = pump["voltage"]
    assert f.at_limit == pytest.approx(np.mean((v <= 1e-3) | (v >= 15.0 - 1e-3)))
    assert 0.0 < f.at_limit < 0.2  # the 3 N push saturates the pump for a while
    assert f.height_rms_error == pytest.approx(run_metrics(arrays).height_rms_error)
    table, png = compare_laws({"a": closed_loop_bag, "b": closed_loop_bag}, tmp_path)
    rows = table.splitlines()[2:]
    assert [r.split("|")[1].strip() for r in rows] == ["a", "b"]
    assert rows[0].split("|")[2:] == rows[1].split("|")[2:]
    assert f"{f.iae * 1e3:.2f} mm s" in rows[0]
    assert png == tmp_path / "laws.png" and png.stat().st_size > 10_000


def test_export_writes_the_estimates_bands_with_their_units(closed_loop_bag, tmp_path):
    import csv

    from evie_bringup.bag_tools.export import export_bag

    info = export_bag(closed_loop_bag, tmp_path / "csv", topics=["/evie/estimate"])
    (table,) = info["tables"]
    units = {c["name"]: c["unit"] for c in table["columns"]}
    assert (units["height_std"], units["ground_force_std"], units["drag_force_std"]) == \
        ("m", "N", "N")
    est = read_arrays(closed_loop_bag, ["/evie/estimate"])["/evie/estimate"]
    with open(tmp_path / "csv" / f"{table['name']}.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    np.testing.assert_array_equal([float(r["drag_force_std [N]"]) for r in rows],
                                  est["drag_force_std"])
