"""Many scenarios through the ROS-free cores at once: ``simulate``'s lockstep loop over arrays
of runs, for a campaign's throughput.

Runs that share a design (the sample period and the run's length, the observer's and the
controller's parameters and model files; the setpoints may differ) are stepped together, in
the order :mod:`evie_bringup.runners.offline` steps one run: the truth and the measurement
of sample k, the estimate, the command answering it, the plant's step. The cores are the
single runs' batched twins (``evie_sim_node.batched``, ``evie_estimator.observers.batched``,
``evie_controller.batched``). Each run keeps its own robot, pushes, plant changes, sensor
noise and setpoints, and its numbers are the ones it gets alone to the last bits (numpy's
``exp`` and the order of a matrix product's sums may differ from the single run's in the
last bit; the tests compare them to 1e-9).

What a batch leaves to the one-at-a-time path (``run_offline``), with the reason as the
run's outcome (:class:`Deferred`): a scenario the batch does not step (an excitation, a
sensor with its own rate or latency, a plant family it has not, an estimator or a law
without a batched twin), one that fails to start, and a run that leaves the envelope
mid-run (a measurement the observer drops, an integration that
diverges): from then on the single run does what no array here does (predictions, STALE
estimates, the safe voltage, the error), so the whole run is given to it. The MPC is left to
it too: its QP (OSQP to a tolerance of 1e-6, in at most ``max_iter`` iterations) turns a
last-bit difference of its input into another plan (measured: a 5e-9 N difference of the
drag 0.15 s after a push grew to 2.5 mN within 0.2 s), so only the single run's own
arithmetic gives the single run's numbers; run alone, it costs a QP per step either way.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_bringup.errors import BringupError
from evie_bringup.runners.offline import (
    ControllerCore,
    ModelLoader,
    load_model_file,
    loop_values,
    schedule_forces,
)
from evie_bringup.runners.scenario import OBSERVER, SIM, Scenario, node_parameters

__all__ = ["BatchRun", "Deferred", "run_batched", "MAX_BATCH_BYTES"]

FloatArray = NDArray[np.float64]
#: [bytes] most memory a batch's recorded series may take (a batch of long runs is cut).
MAX_BATCH_BYTES = 256 * 2**20
_SERIES = 11  # float64 series recorded per sample and run


@dataclass
class BatchRun:
    """What one run of a batch carried, as the figures read it
    (``evie_bringup.analysis.metrics.Series.arrays``): one row a sample.

    Attributes
    ----------
    truth : ndarray, shape (n, 4)
        Stamp [ns], h [m], Fg [N], Fd [N] of /evie/truth.
    estimate : ndarray, shape (n, 6)
        Stamp [ns], Fg, Fd [N], status, sigma Fg, sigma Fd [N] of /evie/estimate.
    state : ndarray, shape (n,)
        The measured heights [m].
    command : ndarray, shape (n,)
        The pump commands [V].
    """

    truth: FloatArray
    estimate: FloatArray
    state: FloatArray
    command: FloatArray
    full: dict[str, FloatArray] | None = None  # with ``full=True``: every series (n, ...)


@dataclass(frozen=True)
class Deferred:
    """A run the batch gave to the one-at-a-time path, and why."""

    reason: str


@dataclass
class _Prepared:
    """One run, set up for a batch."""

    index: int
    scenario: Scenario
    setup: Any           # SimSetup
    runtime: Any         # SimRuntime, its forces scheduled
    observer_values: dict[str, Any]
    controller_values: dict[str, Any]
    key: str


def _prepare(index: int, scenario: Scenario) -> _Prepared | Deferred:
    """A run's simulator and parameters, or why it cannot be batched."""
    from evie_sim_node.batched import batch_support
    from evie_sim_node.sim_config import build_setup, make_runtime

    if scenario.controller_mode == "excitation":
        return Deferred("open loop (excitation)")
    try:
        params = node_parameters(scenario)
        setup = build_setup(params[SIM])
        why = batch_support(setup) or ("sensor faults" if setup.sensor.faults.active else "")
        if why:
            return Deferred(why)
        sim = make_runtime(setup)
        schedule_forces(sim, scenario)
        if OBSERVER not in params:
            return Deferred("no observer")
        ov, cv = loop_values(params)
    except (ValueError, BringupError) as exc:  # the single run says it the same way
        return Deferred(f"does not start: {str(exc).splitlines()[0]}")
    dt = setup.runtime.dt
    jump = min(ov["stamp_jump"], cv["stamp_jump"])
    if round(jump * 1e9) < round(dt * 1e9):
        return Deferred(f"stamp_jump {jump:g} s shorter than a sample")
    if cv["v_max"] > ov["voltage_limit"]:
        return Deferred("commands above the observer's voltage_limit")
    design = {k: v for k, v in cv.items() if k != "height_setpoint"}
    key = json.dumps([dt, setup.runtime.substeps, scenario.duration, ov, design],
                     sort_keys=True, default=str)
    return _Prepared(index, scenario, setup, sim, ov, cv, key)


def _steps(duration: float, dt: float) -> int:
    """Steps the lockstep loop takes: until ``k dt >= duration - 1e-9`` (offline's end)."""
    k = max(0, int(duration / dt) - 2)
    while not k * dt >= duration - 1e-9:
        k += 1
    return k


def _template(group: list[_Prepared], load: ModelLoader) -> tuple[Any, dict[int, str]]:
    """The group's controller design (a ``ControllerCore`` of the first run it starts for)
    and the runs left to the single path: those whose controller does not start or refuses
    one of their setpoints (the single run ends there with that error), and all of them when
    the law has no batched twin (run index -> why)."""
    from evie_controller.batched import law_support

    refused: dict[int, str] = {}
    template = None
    for p in group:
        try:
            if template is None:
                template = ControllerCore(p.controller_values,
                                          load(p.controller_values["model_file"]))
                why = law_support(template.runtime)
                if why:
                    return None, {q.index: why for q in group}
            law = template.runtime.law
            for height in [p.controller_values["height_setpoint"],
                           *(sp.height for sp in p.scenario.setpoints[1:])]:
                law.check_setpoint(height)
        except (ValueError, BringupError) as exc:
            refused[p.index] = f"does not start: {str(exc).splitlines()[0]}"
    return template, refused


def run_batched(scenarios: Sequence[Scenario], *, load: ModelLoader = load_model_file,
                full: bool = False) -> list[BatchRun | Deferred]:
    """Run every scenario, those that share a design together (module docstring).

    Returns, per scenario in order, its series (:class:`BatchRun`) or why the batch left it
    to the one-at-a-time path (:class:`Deferred`). Never raises for a run's own failure.
    ``full`` also keeps every series a run's messages carry (``BatchRun.full``: truth
    ``h, w, Fg, Fd, F_ext``; estimate ``X``, ``std``, ``status``, ``check``; measured
    ``hm, wm``; ``command``), to compare with the run alone.
    """
    out: list[BatchRun | Deferred | None] = [None] * len(scenarios)
    groups: dict[str, list[_Prepared]] = {}
    for i, scenario in enumerate(scenarios):
        prepared = _prepare(i, scenario)
        if isinstance(prepared, Deferred):
            out[i] = prepared
        else:
            groups.setdefault(prepared.key, []).append(prepared)
    for members in groups.values():
        template, refused = _template(members, load)
        for index, why in refused.items():
            out[index] = Deferred(why)
        group = [p for p in members if p.index not in refused]
        if not group:
            continue
        samples = _steps(group[0].scenario.duration, group[0].setup.runtime.dt) + 1
        per_run = samples * _SERIES * 8
        size = max(1, MAX_BATCH_BYTES // per_run)
        for start in range(0, len(group), size):
            chunk = group[start:start + size]
            try:
                results = _run_group(chunk, template, samples, load, full)
            except (ValueError, BringupError) as exc:  # the design refused: run them alone
                results = [Deferred(f"does not start: {str(exc).splitlines()[0]}")] * len(chunk)
            for p, r in zip(chunk, results, strict=True):
                out[p.index] = r
    return out  # type: ignore[return-value]


def _run_group(group: list[_Prepared], template: Any, samples: int, load: ModelLoader,
               full: bool) -> list[BatchRun | Deferred]:
    """Step one group to its end (offline's lockstep order, over the runs)."""
    from evie_controller.batched import BatchedController
    from evie_estimator.observers.batched import BatchedObserver
    from evie_estimator.observers.config import build_observer
    from evie_sim_node.batched import BatchedSim

    n = len(group)
    ov = group[0].observer_values
    observer = BatchedObserver(build_observer(ov, load(ov["model_file"])).runtime(), n)
    controller = BatchedController(template.runtime,
                                   [p.controller_values["height_setpoint"] for p in group],
                                   getattr(load(group[0].controller_values["model_file"]),
                                           "dictionary", None))
    sim = BatchedSim([p.runtime for p in group], [p.setup for p in group], samples)
    changes = _setpoint_changes(group, sim.dt, samples)
    t_ns = np.array([round(k * sim.dt * 1e9) for k in range(samples)], dtype=np.int64)
    rec = np.full((_SERIES - 1, samples, n), math.nan)
    H, FG, FD, EFG, EFD, ST, SFG, SFD, HM, V = rec
    deferred: dict[int, str] = {}
    more: dict[str, FloatArray] = {}
    if full:
        more = {k: np.full((samples, n) + shape, math.nan) for k, shape in (
            ("w", ()), ("ext", ()), ("X", (4,)), ("std", (4,)), ("check", ()), ("wm", ()))}
    v_prev = np.full(n, math.nan)
    for k in range(samples):
        t = k * sim.dt
        FG[k], FD[k] = sim.forces()
        H[k] = sim.h
        hm, wm, _, _ = sim.measurement(k)
        HM[k] = hm
        for i in np.nonzero(observer.unusable(hm, wm))[0].tolist():
            deferred.setdefault(i, f"its measurement left the observer's range at t = {t:g} s")
        for i, why in sim.failed.items():
            deferred.setdefault(i, why)
        for row, height in changes.get(k, ()):
            controller.set_setpoint(np.array([row]), np.array([height]))
        ext = sim.external
        X, std, status, check = observer.update(hm, wm, observer.inputs(v_prev, ext))
        for i in np.nonzero(observer.gated)[0].tolist():
            deferred.setdefault(i, f"the measurement gate held a sample at t = {t:g} s")
        EFG[k], EFD[k], ST[k], SFG[k], SFD[k] = X[:, 2], X[:, 3], status, std[:, 2], std[:, 3]
        if full:
            for key, value in (("w", sim.w), ("ext", ext), ("X", X), ("std", std),
                               ("check", check), ("wm", wm)):
                more[key][k] = value
        volts = controller.answer(t_ns[k] * 1e-9, X, status)
        V[k] = volts
        if k == samples - 1:
            break
        sim.command(volts)
        sim.step()
        v_prev = volts
    return _results(t_ns.astype(float), rec, more if full else None, deferred)


def _setpoint_changes(group: list[_Prepared], dt: float, samples: int
                      ) -> dict[int, list[tuple[int, float]]]:
    """The runs' setpoint changes: step -> [(row, height)], each at the first sample at or
    after its time."""
    changes: dict[int, list[tuple[int, float]]] = {}
    for row, p in enumerate(group):
        for sp in p.scenario.setpoints[1:]:
            k = max(0, int(sp.time / dt) - 2)
            while not sp.time <= k * dt + 1e-9:
                k += 1
            if k < samples:
                changes.setdefault(k, []).append((row, sp.height))
    return changes


def _results(stamps: FloatArray, rec: FloatArray, more: dict[str, FloatArray] | None,
             deferred: dict[int, str]) -> list[BatchRun | Deferred]:
    """Each run's series out of the group's arrays (``rec``: h, Fg, Fd, the estimates' Fg,
    Fd, status and sigmas, the measured height and the command, by sample and run), or why
    it was deferred; ``more`` the extra series of a full record."""
    H, FG, FD, EFG, EFD, ST, SFG, SFD, HM, V = rec
    results: list[BatchRun | Deferred] = []
    for i in range(rec.shape[2]):
        if i in deferred:
            results.append(Deferred(deferred[i]))
            continue
        results.append(BatchRun(
            truth=np.column_stack([stamps, H[:, i], FG[:, i], FD[:, i]]),
            estimate=np.column_stack([stamps, EFG[:, i], EFD[:, i], ST[:, i], SFG[:, i],
                                      SFD[:, i]]),
            state=HM[:, i].copy(), command=V[:, i].copy(),
            full={"h": H[:, i], "Fg": FG[:, i], "Fd": FD[:, i], "status": ST[:, i],
                  "hm": HM[:, i], "command": V[:, i],
                  **{k: v[:, i] for k, v in more.items()}} if more is not None else None))
    return results
