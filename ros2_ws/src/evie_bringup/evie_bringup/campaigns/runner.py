"""A campaign's runs through the ROS-free cores that ``simulate`` uses, one row each.

A worker calls :func:`run_batch` with the spec and a list of run indices; each run is the
spec's scenario mapping of that index. By default the runs go through the batched loop
(``evie_bringup.runners.batched``: the runs that share a design stepped together as arrays,
each with the numbers it gets alone) and their figures come straight from its arrays; a run
the batch leaves to the one-at-a-time path (a feature it does not step, or a run that leaves
its envelope) is run by ``evie_bringup.runners.offline.run_offline`` (the simulator's,
observer's and controller's runtimes, sample by sample as the lockstep stack runs them), as
every run is with ``batched=False``. Each is reduced to one row: the run's index, seed,
varied values, figures (:mod:`.metrics`), its ``outcome``: ``ok``, ``contact`` (it touched
the surface), ``escape`` (it left the film) or ``error`` (it could not run: ``error`` says
why in one line), and ``path``: ``batch``, or ``single`` and why (``single: sensor_rate_hz
200``). A worker reads each model file once (:func:`load_model_cached`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from evie_bringup.analysis.metrics import METRIC_UNITS, Series, figures, series_metrics
from evie_bringup.campaigns.spec import CampaignSpec

__all__ = ["run_batch", "run_one", "scenario_metrics", "scenario_of", "load_model_cached"]

#: This process's models, by resolved path and the file's size and modification time.
_MODELS: dict[tuple[str, int, int], Any] = {}


def load_model_cached(name: str) -> Any:
    """The model a ``model_file`` parameter names, read once per process (again when the
    file changes)."""
    from evie_model.model_file import load_model, resolve_model_path

    path = resolve_model_path(name)
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _MODELS:
        _MODELS[key] = load_model(path)
    return _MODELS[key]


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


def _raw_collector(series: Series) -> Any:
    """The same for ``run_offline(messages=False)``: the cores' samples, the same numbers."""

    def emit(topic: str, sample: Any, t_ns: int) -> None:
        if topic == "/evie/truth":
            series.truth.append((round(sample.t * 1e9), sample.height, sample.ground_force,
                                 sample.drag_force))
        elif topic == "/evie/estimate":
            series.estimate.append((sample.stamp_ns, float(sample.X[2]), float(sample.X[3]),
                                    int(sample.status), float(sample.std[2]),
                                    float(sample.std[3])))
        elif topic == "/evie/state":
            series.state.append(sample.height)
        elif topic == "/evie/pump_cmd":
            series.command.append(sample)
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


def _figure_args(scenario: Any) -> dict[str, Any]:
    """What :func:`.metrics.figures` needs of a scenario besides its series."""
    volts, heights = _limits(scenario)
    return dict(dt=1.0 / scenario.rate_hz,
                setpoints=[(s.time, s.height) for s in scenario.setpoints],
                default_setpoint=scenario.controller.get("height_setpoint", 3e-3),
                pushes=[(p.time, p.time + p.duration) for p in scenario.pushes],
                duration=scenario.duration, voltage_limits=volts, height_range=heights)


def scenario_metrics(scenario: Any, messages: bool = True) -> dict[str, Any]:
    """One scenario run through simulate's cores, reduced to its figures (:mod:`.metrics`);
    ``messages`` false: no message built (the same figures)."""
    from evie_bringup.runners.offline import run_offline

    series = Series()
    run_offline(scenario, (_collector if messages else _raw_collector)(series),
                progress=False, load=load_model_cached, messages=messages)
    return series_metrics(series, **_figure_args(scenario))


def _row(spec: CampaignSpec, index: int) -> dict[str, Any]:
    return {"run": index, "seed": spec.seed_of(index),
            **{k: v for k, v in spec.run_values(index).items()}}


def _finished(row: dict[str, Any], figures: dict[str, Any], path: str) -> dict[str, Any]:
    row.update(figures)
    outcome = "escape" if row["escaped"] else "contact" if row["contact_time"] > 0 else "ok"
    row.update(outcome=outcome, failed=False, error="", path=path)
    return row


def _error(row: dict[str, Any], exc: Exception, path: str) -> dict[str, Any]:
    row.update({k: None for k in METRIC_UNITS})
    row.update(outcome="error", failed=True,
               error=f"{type(exc).__name__}: {exc}".splitlines()[0][:300], path=path)
    return row


def run_one(spec: CampaignSpec, index: int, why: str = "") -> dict[str, Any]:
    """Run ``index`` of the campaign alone (the one-at-a-time path), as one row (never
    raises for a run that fails: its ``error`` says why, in one line); ``why`` the batch
    left it to this path (then no message is built: the same figures, sooner)."""
    path = f"single: {why}" if why else "single"
    row = _row(spec, index)
    try:
        return _finished(row, scenario_metrics(scenario_of(spec, index), messages=not why),
                         path)
    except Exception as exc:  # noqa: BLE001 - one run's failure is its row, not the campaign's
        return _error(row, exc, path)


def run_batch(spec: CampaignSpec, indices: Sequence[int], batched: bool = True
              ) -> list[dict[str, Any]]:
    """Rows of the runs ``indices``, in that order (a Dask task): through the batched loop
    (module docstring), or each alone (``batched`` false)."""
    if not batched:
        return [run_one(spec, i) for i in indices]
    from evie_bringup.runners.batched import BatchRun, run_batched

    scenarios: dict[int, Any] = {}
    rows: dict[int, dict[str, Any]] = {}
    for i in indices:
        try:
            scenarios[i] = scenario_of(spec, i)
        except Exception:  # noqa: BLE001 - run alone, it says why in its row
            rows[i] = run_one(spec, i)
    order = list(scenarios)
    for i, result in zip(order, run_batched([scenarios[i] for i in order],
                                            load=load_model_cached), strict=True):
        if isinstance(result, BatchRun):
            try:
                figs = figures(result.truth, result.estimate, result.state, result.command,
                               **_figure_args(scenarios[i]))
                rows[i] = _finished(_row(spec, i), figs, "batch")
            except Exception as exc:  # noqa: BLE001
                rows[i] = _error(_row(spec, i), exc, "batch")
        else:
            rows[i] = run_one(spec, i, result.reason)
    return [rows[i] for i in indices]
