"""A campaign's runs through the ROS-free cores that ``simulate`` uses, one row each.

A worker calls :func:`run_batch` with the spec and a list of run indices; each run is the
spec's scenario mapping of that index, run by ``evie_bringup.runners.offline.run_offline``
(the simulator's, observer's and controller's runtimes, sample by sample as the lockstep
stack runs them) and reduced to one row: the run's index, seed, varied values, figures
(:mod:`.metrics`) and its ``outcome``: ``ok``, ``contact`` (it touched the surface),
``escape`` (it left the film) or ``error`` (it could not run: ``error`` says why in one line).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from evie_bringup.campaigns.metrics import METRIC_UNITS, Series, run_metrics
from evie_bringup.campaigns.spec import CampaignSpec

__all__ = ["run_batch", "run_one", "scenario_metrics", "scenario_of"]


def scenario_of(spec: CampaignSpec, index: int) -> Any:
    """The Scenario of run ``index``."""
    from evie_bringup.runners.scenario import scenario_from_mapping

    return scenario_from_mapping(spec.run_mapping(index), spec.base_path)


def _collector(series: Series) -> Any:
    """An ``emit`` for run_offline that keeps what the figures need of each message."""
    from evie_ros_common.stamps import stamp_ns

    def emit(topic: str, msg: Any, t_ns: int) -> None:
        if topic == "/evie/truth":
            series.truth.append((stamp_ns(msg.header.stamp), msg.height, msg.ground_force,
                                 msg.drag_force))
        elif topic == "/evie/estimate":
            series.estimate.append((stamp_ns(msg.header.stamp), msg.ground_force,
                                    msg.drag_force, msg.status, msg.ground_force_std,
                                    msg.drag_force_std))
        elif topic == "/evie/state":
            series.state.append(msg.height)
        elif topic == "/evie/pump_cmd":
            series.command.append(msg.voltage)
    return emit


def _limits(scenario: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """The controller's voltage limits and the observer's height range of a scenario."""
    from evie_bringup.runners.scenario import node_table
    from evie_ros_common.param_table import resolve

    def values(node: str, given: dict[str, Any]) -> dict[str, Any]:
        return resolve(node_table(node), {k: v for k, v in given.items()
                                          if k != "use_sim_time"})

    cv, ov = values("controller", scenario.controller), values("observer", scenario.observer)
    return (cv["v_min"], cv["v_max"]), (ov["height_min"], ov["height_max"])


def scenario_metrics(scenario: Any) -> dict[str, Any]:
    """One scenario run through simulate's cores, reduced to its figures (:mod:`.metrics`)."""
    from evie_bringup.runners.offline import run_offline

    series = Series()
    run_offline(scenario, _collector(series), progress=False)
    volts, heights = _limits(scenario)
    return run_metrics(
        series, dt=1.0 / scenario.rate_hz,
        setpoints=[(s.time, s.height) for s in scenario.setpoints],
        default_setpoint=scenario.controller.get("height_setpoint", 3e-3),
        pushes=[(p.time, p.time + p.duration) for p in scenario.pushes],
        duration=scenario.duration, voltage_limits=volts, height_range=heights)


def run_one(spec: CampaignSpec, index: int) -> dict[str, Any]:
    """Run ``index`` of the campaign, as one row (never raises for a run that fails: its
    ``error`` says why, in one line)."""
    row: dict[str, Any] = {"run": index, "seed": spec.seed_of(index),
                           **{k: v for k, v in spec.run_values(index).items()}}
    try:
        row.update(scenario_metrics(scenario_of(spec, index)))
        outcome = "escape" if row["escaped"] else "contact" if row["contact_time"] > 0 \
            else "ok"
        row.update(outcome=outcome, failed=False, error="")
    except Exception as exc:  # noqa: BLE001 - one run's failure is its row, not the campaign's
        row.update({k: None for k in METRIC_UNITS})
        row.update(outcome="error", failed=True,
                   error=f"{type(exc).__name__}: {exc}".splitlines()[0][:300])
    return row


def run_batch(spec: CampaignSpec, indices: Sequence[int]) -> list[dict[str, Any]]:
    """Rows of the runs ``indices``, in that order (a Dask task)."""
    return [run_one(spec, i) for i in indices]
