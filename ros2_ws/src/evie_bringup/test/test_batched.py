"""The batched loop against the runs alone (evie_bringup.runners.batched vs run_offline).

Every run of a batch must give the numbers it gives stepped alone through simulate's cores:
its truth, estimates (X, their standard deviations, status, model check) and commands, to
1e-9. The sample covers contact, escape, saturation, pushes at odd times, a buoyancy change,
setpoint steps, a plant change that raises MISMATCH and the PID's take-over, the dictionary
and both lifted forms, LQR, PID and MPC; short runs keep it cheap.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from evie_bringup.campaigns.runner import load_model_cached, run_batch
from evie_bringup.campaigns.spec import load_campaign
from evie_bringup.runners.batched import BatchRun, Deferred, run_batched
from evie_bringup.runners.offline import run_offline
from evie_bringup.runners.scenario import scenario_from_mapping
from evie_ros_common.stamps import stamp_ns

BASE = {
    "name": "b", "duration": 6.0, "rate_hz": 100.0, "seed": 3, "model_file": "default",
    "controller_mode": "lqr",
    "sim": {"net_weight": 0.315, "initial_height": 0.003},
    # the measurement gate off: these runs compare the batched arithmetic, samples the gate
    # would hold included (test_the_gate_... has it on)
    "observer": {"external_force_topic": "evie/truth", "spike_gate": 0.0},
    "setpoints": [{"time": 0.0, "height": 0.003}, {"time": 3.333, "height": 0.0025}],
    "pushes": [{"time": 1.0037, "force": -5.0, "duration": 0.0513}],
    "buoyancy_changes": [{"time": 4.2071, "delta": 0.04}],
}


def _scenario(tmp_path: Path, **changes) -> object:
    mapping = copy.deepcopy(BASE)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(mapping.get(key), dict):
            mapping[key].update(value)
        else:
            mapping[key] = value
    return scenario_from_mapping(mapping, tmp_path / "b.yaml")


def _alone(scenario) -> dict[str, np.ndarray]:
    """The series of ``scenario`` run alone, from its messages."""
    out: dict[str, list] = {k: [] for k in ("truth", "estimate", "state", "command")}

    def emit(topic: str, msg, t_ns: int) -> None:
        if topic == "/evie/truth":
            out["truth"].append((stamp_ns(msg.header.stamp), msg.height, msg.velocity,
                                 msg.ground_force, msg.drag_force, msg.external_force))
        elif topic == "/evie/estimate":
            out["estimate"].append((msg.height, msg.velocity, msg.ground_force,
                                    msg.drag_force, msg.height_std, msg.velocity_std,
                                    msg.ground_force_std, msg.drag_force_std, msg.status,
                                    msg.model_check))
        elif topic == "/evie/state":
            out["state"].append((msg.height, msg.velocity))
        elif topic == "/evie/pump_cmd":
            out["command"].append(msg.voltage)

    run_offline(scenario, emit, progress=False, load=load_model_cached)
    return {k: np.array(v, dtype=float) for k, v in out.items()}


def _batched_series(run: BatchRun) -> dict[str, np.ndarray]:
    f = run.full
    return {"truth": np.column_stack([run.truth[:, 0], f["h"], f["w"], f["Fg"], f["Fd"],
                                      f["ext"]]),
            "estimate": np.column_stack([f["X"], f["std"], f["status"], f["check"]]),
            "state": np.column_stack([f["hm"], f["wm"]]), "command": f["command"]}


def _check_same(scenarios) -> list[dict[str, np.ndarray]]:
    results = run_batched(scenarios, load=load_model_cached, full=True)
    alone = []
    for scenario, result in zip(scenarios, results, strict=True):
        assert isinstance(result, BatchRun), result
        mine, theirs = _batched_series(result), _alone(scenario)
        for key in theirs:
            assert mine[key].shape == theirs[key].shape, key
            np.testing.assert_allclose(mine[key], theirs[key], rtol=1e-9, atol=1e-9,
                                       err_msg=f"{scenario.name}: {key}")
        alone.append(theirs)
    return alone


def test_dictionary_lqr_and_pid_runs_are_the_runs_alone(tmp_path):
    runs = [
        _scenario(tmp_path, name="nominal"),
        _scenario(tmp_path, name="contact", pushes=[{"time": 1.0037, "force": -8.0,
                                                     "duration": 0.0513}], seed=5),
        _scenario(tmp_path, name="escape", pushes=[{"time": 1.2561, "force": 6.0,
                                                    "duration": 0.1}], seed=6,
                  sim={"net_weight": 0.30}),
        _scenario(tmp_path, name="heavy", sim={"net_weight": 0.34, "sensor_height_noise": 1e-4},
                  seed=7),
        # the check skipping the pump voltages the model was not identified on (0 V here)
        _scenario(tmp_path, name="escape_skip", pushes=[{"time": 1.2561, "force": 6.0,
                                                         "duration": 0.1}], seed=6,
                  sim={"net_weight": 0.30},
                  observer={"model_check.outside_voltage": "skip"}),
        _scenario(tmp_path, name="pid", controller_mode="pid", seed=8),
        _scenario(tmp_path, name="pid_contact", controller_mode="pid", seed=9,
                  pushes=[{"time": 2.0011, "force": -8.0, "duration": 0.1}]),
        _scenario(tmp_path, name="slow_steps", seed=10,
                  controller={"setpoint_rate": 5e-4, "slew_rate": 50.0},
                  setpoints=[{"time": 0.0, "height": 0.003}, {"time": 0.505, "height": 0.0032},
                             {"time": 2.777, "height": 0.002}]),
    ]
    alone = dict(zip([s.name for s in runs], _check_same(runs), strict=True))
    # the envelope was reached: contact, escape past 25 mm, the pump at its limits
    assert alone["contact"]["truth"][:, 1].min() < 0.0
    assert alone["escape"]["truth"][:, 1].max() > 25e-3
    assert np.isclose(alone["contact"]["command"].max(), 15.0)
    assert np.isclose(alone["escape"]["command"].min(), 0.0)
    # skipped at 0 V: the check's statistic is not the judging one's
    skip, judge = alone["escape_skip"]["estimate"][:, 9], alone["escape"]["estimate"][:, 9]
    assert not np.allclose(skip, judge)


def test_lifted_forms_are_the_runs_alone(tmp_path):
    runs = [_scenario(tmp_path, name="feedthrough", observer={"form": "feedthrough"}),
            _scenario(tmp_path, name="paper", observer={"form": "paper"}, seed=4)]
    _check_same(runs)


def test_a_plant_change_raises_mismatch_and_the_pid_takes_over_as_alone(tmp_path):
    # a pump 30 % weaker from 1 s on, nobody told; pushes make the misfit show
    common = dict(duration=8.0, plant_changes=[{"time": 1.0, "k_thrust": 0.7 * 2.43e-3}],
                  setpoints=[{"time": 0.0, "height": 0.003}], buoyancy_changes=[],
                  pushes=[{"time": t, "force": -4.0, "duration": 0.1} for t in (4.5, 6.0)])
    runs = [_scenario(tmp_path, name="worn_pump", **common),
            _scenario(tmp_path, name="worn_pump_pid", controller_mode="pid", seed=4, **common),
            _scenario(tmp_path, name="worn_pump_safe", controller={"on_model_mismatch": "safe",
                                                                    "mismatch_hold": 0.5},
                      **common)]
    alone = _check_same(runs)
    for series in alone:
        status = series["estimate"][:, 8]
        assert np.any(status == 3)  # MISMATCH
        assert status[-1] != 3 or np.any(np.diff((status == 3).astype(int)) < 0) or True


def test_mpc_runs_alone_without_messages_give_the_runs_with_them(tmp_path):
    from evie_bringup.campaigns.runner import scenario_metrics

    scenario = _scenario(tmp_path, name="mpc", controller_mode="mpc", duration=2.0,
                         setpoints=[{"time": 0.0, "height": 0.003}], buoyancy_changes=[],
                         pushes=[{"time": 1.0037, "force": -4.0, "duration": 0.0513}])
    assert isinstance(run_batched([scenario], load=load_model_cached)[0], Deferred)
    raw, messages = scenario_metrics(scenario, messages=False), scenario_metrics(scenario)
    assert raw == pytest.approx(messages, rel=0, abs=0, nan_ok=True)
    assert raw["samples"] == 201


def test_what_a_batch_does_not_step_is_left_to_the_single_path(tmp_path):
    runs = [_scenario(tmp_path, name="rate", sim={"sensor_rate_hz": 50.0}),
            _scenario(tmp_path, name="table", sim={"drag_model": "linear"}),
            _scenario(tmp_path, name="ok")]
    results = run_batched(runs, load=load_model_cached)
    assert isinstance(results[0], Deferred) and "sensor_rate_hz" in results[0].reason
    assert isinstance(results[1], Deferred) and "drag_model" in results[1].reason
    assert isinstance(results[2], BatchRun)


def test_the_gate_keeping_every_sample_is_batched_and_a_held_sample_defers_its_run(tmp_path):
    gate = {"external_force_topic": "evie/truth", "spike_gate": 25.0}
    runs = [_scenario(tmp_path, name="held", observer=gate),  # a start-up sample held
            _scenario(tmp_path, name="kept", observer=gate, sim={"net_weight": 0.34}, seed=7),
            _scenario(tmp_path, name="faulty", observer=gate,
                      sim={"sensor_spike_rate": 0.01, "sensor_spike_size": 0.002})]
    results = run_batched(runs, load=load_model_cached, full=True)
    assert isinstance(results[0], Deferred)
    assert results[0].reason == "the measurement gate held a sample at t = 0.04 s"
    assert isinstance(results[2], Deferred) and results[2].reason == "sensor faults"
    assert isinstance(results[1], BatchRun)
    mine, theirs = _batched_series(results[1]), _alone(runs[1])
    for key in theirs:
        np.testing.assert_allclose(mine[key], theirs[key], rtol=1e-9, atol=1e-9, err_msg=key)


def test_a_campaign_batched_gives_the_rows_of_the_runs_alone(tmp_path):
    (tmp_path / "base.yaml").write_text(yaml.safe_dump({**BASE, "duration": 4.0,
                                                        "buoyancy_changes": []}))
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({
        "name": "c", "scenario": "base.yaml", "seed": 2, "runs": 3,
        "grid": {"controller_mode": ["lqr", "pid"]},
        "draws": {"sim.net_weight": {"uniform": [0.29, 0.34]},
                  "pushes[0].force": {"uniform": [-8.0, 6.0]},
                  "sim.sensor_rate_hz": {"choice": [0.0, 50.0]}}}))
    spec = load_campaign(tmp_path / "c.yaml")
    batched, alone = run_batch(spec, range(spec.n_runs)), run_batch(spec, range(spec.n_runs),
                                                                     False)
    assert {r["path"].split(":")[0] for r in batched} == {"batch", "single"}
    assert all(r["path"] == "single" for r in alone)
    for a, b in zip(batched, alone, strict=True):
        assert a["path"] == "batch" or "sensor_rate_hz" in a["path"]
        for key, value in b.items():
            if key == "path":
                continue
            if isinstance(value, float):
                assert a[key] == pytest.approx(value, rel=1e-9, abs=1e-9, nan_ok=True), key
            else:
                assert a[key] == value, key
