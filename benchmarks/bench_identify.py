"""Can a user trust ``identify`` on their own data? Own excitation runs in, closed loop out.

The benchmark makes its own identification data with its own seeds (never the shipped
scenarios' seeds): excitation scenarios written as YAML in the output folder, loaded with
``evie_bringup.runners.scenario.load_scenario`` and run to bags by ``simulate``'s ROS-free cores
(``evie_bringup.runners.simulate.simulate_to_bag``). Each case identifies its bags with the
``identify`` command's shipped defaults (``evie_estimator.identification.cli.main``, in-process; a
non-zero exit is a refusal, a legitimate outcome), then runs the model in the shipped
closed-loop scenario (``scenarios/closed_loop.yaml`` with ``model_file`` set to it) through
the same cores and scores the recorded ``/evie/estimate`` against ``/evie/truth``.

Cases (sensor seeds 101.., excitation seeds 201.., push seeds 301..; W_net 0.315 N and
h0 2.7 mm unless said):

- ``40 s, 8-12 V``, two realisations A and B, identify defaults;
- the same with ``--n-rbf N``: N = 4..16 on A, 12, 14, 16 on B (``--quick``: 4, 7, 10, 14,
  16 on A only);
- ``90 s, 8-12 V``; ``180 s, 10-14 V``; ``180 s, 9-15 V`` on a lighter robot (0.30 N);
- ten 6 s push-and-release experiments (a held level drawn in 9..15 V, one push toward the
  surface at 1 s and one away at 3.5 s), all ten bags in one ``identify`` call;
- timing: ``identify`` on the shipped 360 s excitation run, against ``simulate_to_bag`` of
  that scenario in the same process (run alone, after the other cases).

Printed: the main table (identify exit, the report's own observer fit, the closed loop's
Fg / Fd fit [% NRMSE], its highest true height, the time spent below 0.4 mm, the height
error rms against the setpoint, identify's wall time), then the targets (``TARGETS``,
``AGREEMENT``, the no-harm rule) with PASS/MISS. Each case runs in its own process
(``spawn``), so the figures (all but the wall times) are the same whatever ``--jobs``.

Run: python benchmarks/bench_identify.py [--quick] [--jobs N] [--out DIR [--keep]] [--verbose]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.util
import io
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from evie_ros_common.robot import ESCAPE_HEIGHT

SCENARIOS = (Path(__file__).resolve().parents[1] / "ros2_ws" / "src" / "evie_bringup"
             / "scenarios")
CLOSED_LOOP = SCENARIOS / "closed_loop.yaml"
SHIPPED_EXCITATION = SCENARIOS / "excitation.yaml"

#: The identify report's own observer figures (model.fit keys, % NRMSE on held-out data).
REPORT_FG = "observer/ground_force"
REPORT_FD = "observer/drag_force"
#: Optional extras, printed when a model has them: model.fit keys of the observer's force
#: figures beyond the two above (``observer/ground_force_rms``, ``observer_rms/drag_force``
#: ...), and these model.source entries (their ``chosen``, or ``enough`` and last line).
REPORT_FORCES = ("ground_force", "drag_force")
SOURCE_EXTRAS = ("dictionary_search", "data_verdict")

TRUTH, ESTIMATE, PUMP_CMD = "/evie/truth", "/evie/estimate", "/evie/pump_cmd"
SETPOINT_FIELD = "height_setpoint"  # evie_msgs/PumpCommand

NET_WEIGHT = 0.315      # [N]
INITIAL_HEIGHT = 0.0027  # [m]
HOLD = (0.4, 2.5)        # [s] excitation level holds
DITHER = 0.15            # [V]
PUSH_EVERY = 4.0         # [s] mean gap of alternating_pushes
EXCITATION_SEED = 100    # excitation seed = sensor seed + this
PUSH_SEED = 200          # push seed = sensor seed + this

PIN_HEIGHT = 0.4e-3      # [m] below it the robot sits on the surface
PIN_FRACTION = 20.0      # [%] of the run below PIN_HEIGHT: pinned
#: Closed-loop targets per case group: (least Fg fit, least Fd fit) [%].
TARGETS = {"40 s": (94.0, 75.0), "long": (96.0, 85.0), "experiments": (95.0, 80.0)}
AGREEMENT = 10.0         # [points] |report - closed loop| per force
HARMLESS_FD = 50.0       # [%] least closed-loop Fd fit of a model identify let through


# -- data ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dataset:
    """One excitation run. ``seed`` seeds the sensor noise; the excitation draws from
    ``seed + EXCITATION_SEED``, the pushes (when ``pushes`` is None) from ``seed +
    PUSH_SEED`` with ``alternating_pushes``. ``pushes`` are (time, force, duration)."""

    key: str
    duration: float
    voltage: tuple[float, float]
    seed: int
    net_weight: float = NET_WEIGHT
    initial_height: float = INITIAL_HEIGHT
    pushes: tuple[tuple[float, float, float], ...] | None = None
    push_every: float = PUSH_EVERY


def drawn_pushes(duration: float, seed: int, every: float = PUSH_EVERY
                 ) -> list[tuple[float, float, float]]:
    """``alternating_pushes(duration, default_rng(seed), every=every)`` as tuples."""
    from evie_sim_node.open_loop import alternating_pushes

    ext = alternating_pushes(duration, np.random.default_rng(seed), every=every)
    return [(p.start, p.force, p.duration) for p in ext.pushes]


def scenario_dict(ds: Dataset) -> dict[str, Any]:
    """The excitation scenario of ``ds``, as the YAML mapping load_scenario reads."""
    pushes = ds.pushes if ds.pushes is not None else drawn_pushes(
        ds.duration, ds.seed + PUSH_SEED, ds.push_every)
    return {
        "name": ds.key, "duration": ds.duration, "mode": "lockstep", "rate_hz": 100.0,
        "seed": ds.seed, "controller_mode": "excitation",
        "excitation": {"voltage": list(ds.voltage), "hold": list(HOLD), "dither": DITHER,
                       "seed": ds.seed + EXCITATION_SEED},
        "sim": {"net_weight": ds.net_weight, "initial_height": ds.initial_height},
        "pushes": [{"time": float(t), "force": float(f), "duration": float(d)}
                   for t, f, d in pushes],
    }


def bag_path(out: Path, key: str) -> Path:
    return out / "data" / f"{key}.mcap"


def make_dataset(ds: Dataset, out: Path) -> Path:
    """Write ``ds``'s scenario, simulate it to its bag; returns the bag."""
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag

    path = out / "data" / f"{ds.key}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(scenario_dict(ds), sort_keys=False))
    bag = bag_path(out, ds.key)
    simulate_to_bag(load_scenario(path), bag, progress=False)
    return bag


def push_release_experiments(n: int = 10, seed: int = 110) -> list[Dataset]:
    """``n`` 6 s experiments (``evie_sim_node.open_loop.push_and_release``): a held level
    drawn in 9..15 V (dither on top), a push toward the surface at 1 s (2..5 N, 50..100 ms),
    one away at 3.5 s (1..3 N, 15..25 ms)."""
    from evie_sim_node.open_loop import push_and_release

    out = []
    for i, (v, ext) in enumerate(push_and_release(n, np.random.default_rng(seed))):
        pushes = tuple((p.start, p.force, p.duration) for p in ext.pushes)
        out.append(Dataset(f"push_release_{i + 1:02d}", 6.0, (v, v), seed + 1 + i,
                           pushes=pushes))
    return out


def datasets(every: float = PUSH_EVERY) -> list[Dataset]:
    """Every dataset the cases use (the timing case makes its own); pushes every ``every``
    seconds on average in the excitation runs."""
    return [
        Dataset("a40", 40.0, (8.0, 12.0), 101, push_every=every),
        Dataset("b40", 40.0, (8.0, 12.0), 102, push_every=every),
        Dataset("c90", 90.0, (8.0, 12.0), 103, push_every=every),
        Dataset("d180", 180.0, (10.0, 14.0), 104, push_every=every),
        Dataset("e180_light", 180.0, (9.0, 15.0), 105, net_weight=0.30, push_every=every),
        *push_release_experiments(),
    ]


# -- cases --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One identify call on ``bags`` (dataset keys) with ``options``, then the closed loop.
    ``group`` picks the targets: a key of TARGETS, ``n_rbf`` or ``timing``."""

    key: str
    label: str
    group: str
    bags: tuple[str, ...]
    options: tuple[str, ...] = ()


def n_rbf_cases(quick: bool) -> list[Case]:
    runs = {"a40": (4, 7, 10, 14, 16)} if quick else {"a40": tuple(range(4, 17)),
                                                      "b40": (12, 14, 16)}
    return [Case(f"{bag}_rbf{n}", f"40 s, 8-12 V, --n-rbf {n} ({bag[0].upper()})", "n_rbf",
                 (bag,), ("--n-rbf", str(n)))
            for bag, ns in runs.items() for n in ns]


def cases(quick: bool) -> list[Case]:
    """The identification cases in table order (the timing case comes after them)."""
    experiments = tuple(d.key for d in push_release_experiments())
    return [
        Case("a40", "40 s, 8-12 V (A)", "40 s", ("a40",)),
        Case("b40", "40 s, 8-12 V (B)", "40 s", ("b40",)),
        *n_rbf_cases(quick),
        Case("c90", "90 s, 8-12 V", "long", ("c90",)),
        Case("d180", "180 s, 10-14 V", "long", ("d180",)),
        Case("e180_light", "180 s, 9-15 V, lighter robot", "long", ("e180_light",)),
        Case("push_release", "ten 6 s push-and-release experiments", "experiments",
             experiments),
    ]


@dataclass
class Result:
    """What one case gave. ``exit_code`` None: identify never ran (an error, ``error``)."""

    case: Case
    exit_code: int | None = None
    refusal: str = ""                # identify's stderr line when it refused
    report: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)  # SOURCE_EXTRAS of the model
    loop: dict[str, float] | None = None
    loop_refusal: str = ""           # simulate_to_bag's message when the stack refused
    identify_wall: float = float("nan")
    stdout: str = ""
    error: str = ""                  # a traceback: the benchmark or the code broke
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def wrote_model(self) -> bool:
        return self.exit_code == 0 and bool(self.report)


def identify(bags: Sequence[Path], model: Path, options: Sequence[str]) -> tuple[int, str,
                                                                                  str, float]:
    """``identify BAGS -o MODEL OPTIONS`` in-process: (exit code, stdout, stderr, wall [s])."""
    from evie_estimator.identification.cli import main as identify_main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = identify_main([*map(str, bags), "-o", str(model), *options])
        except SystemExit as exc:  # argparse refuses an option
            code = exc.code if isinstance(exc.code, int) else 2
    return code, out.getvalue(), err.getvalue(), time.perf_counter() - t0


def last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "(no message)"


def report_figures(model: Path) -> tuple[dict[str, float], dict[str, str]]:
    """The report's observer figures from the model file (REPORT_FG, REPORT_FD, then any
    other observer force figure of model.fit) and notes from its SOURCE_EXTRAS."""
    from evie_model.model_file import load_model

    loaded = load_model(model)
    fit = loaded.fit
    figures = {REPORT_FG: float(fit[REPORT_FG]), REPORT_FD: float(fit[REPORT_FD])}
    figures.update({k: float(v) for k, v in fit.items()
                    if k.split("/")[0].startswith("observer") and k not in figures
                    and any(f in k for f in REPORT_FORCES)})
    source = loaded.source if isinstance(loaded.source, dict) else {}
    notes = {k: _note(source[k]) for k in SOURCE_EXTRAS if k in source}
    return figures, notes


def _note(value: Any) -> str:
    """One line of a model.source entry: its ``chosen``, or ``enough`` and its last line."""
    if isinstance(value, dict) and "chosen" in value:
        return str(value["chosen"])
    if isinstance(value, dict) and "lines" in value:
        lines = value["lines"] or [""]
        return f"enough {value.get('enough')}: {lines[-1]}"
    return str(value)[:160]


def closed_loop_bag(model: Path, out: Path, key: str) -> Path:
    """The shipped closed-loop scenario on ``model``, simulated to a bag; returns it.

    Raises BringupError when the stack refuses the model or the scenario."""
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag

    raw = yaml.safe_load(CLOSED_LOOP.read_text())
    raw["model_file"] = str(model.resolve())
    path = out / "loop" / f"{key}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    bag = path.with_suffix(".mcap")
    simulate_to_bag(load_scenario(path), bag, progress=False)
    return bag


def _at_equal_stamps(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the samples of topics ``a`` and ``b`` with the same header stamp."""
    _, ia, ib = np.intersect1d(a.stamp_ns, b.stamp_ns, assume_unique=True,
                               return_indices=True)
    return ia, ib


def loop_metrics(bag: Path) -> dict[str, float]:
    """Fg, Fd fit [%] of the estimate, max true height [mm], time below PIN_HEIGHT [%] and,
    when the commands carry it, the height error rms against the setpoint [mm]."""
    from evie_bag import read_arrays
    from evie_model.linsys import nrmse_fit

    arrays = read_arrays(bag, topics=[TRUTH, ESTIMATE, PUMP_CMD])
    truth, est, cmd = arrays[TRUTH], arrays[ESTIMATE], arrays[PUMP_CMD]
    it, ie = _at_equal_stamps(truth, est)
    h = truth["height"]
    out = {name: float(nrmse_fit(truth[f"{name}_force"][it], est[f"{name}_force"][ie]))
           for name in ("ground", "drag")}
    out.update(max_h=1e3 * float(np.max(h)), below=100.0 * float(np.mean(h < PIN_HEIGHT)),
               h_err_rms=float("nan"))
    if SETPOINT_FIELD in cmd:
        it, ic = _at_equal_stamps(truth, cmd)
        e = h[it] - cmd[SETPOINT_FIELD][ic]
        e = e[np.isfinite(e)]
        if e.size:
            out["h_err_rms"] = 1e3 * float(np.sqrt(np.mean(e**2)))
    return out


def identify_and_loop(res: Result, bags: Sequence[Path], out: Path) -> Result:
    """Fill ``res``: identify ``bags`` with the case's options, then the closed loop."""
    from evie_bringup.errors import BringupError

    model = out / "models" / f"{res.case.key}.yaml"
    model.parent.mkdir(parents=True, exist_ok=True)
    code, stdout, stderr, res.identify_wall = identify(bags, model, res.case.options)
    res.exit_code, res.stdout = code, stdout + stderr
    if code != 0:
        res.refusal = last_line(stderr)
        return res
    res.report, res.notes = report_figures(model)
    try:
        res.loop = loop_metrics(closed_loop_bag(model, out, res.case.key))
    except BringupError as exc:
        res.loop_refusal = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return res


def guarded(work: Callable[[Result], Result], case: Case) -> Result:
    """``work(Result(case))``, a traceback kept in ``error`` instead of raised."""
    res = Result(case)
    try:
        return work(res)
    except Exception:  # noqa: BLE001  one broken case must not hide the others
        res.error = traceback.format_exc()
        return res


def run_case(case: Case, out: Path) -> Result:
    """One identification case on its prepared bags (a worker process)."""
    bags = [bag_path(out, key) for key in case.bags]
    return guarded(lambda res: identify_and_loop(res, bags, out), case)


TIMING_CASE = Case("shipped", "shipped excitation, 360 s (timing)", "timing", ("shipped",))


def run_timing(out: Path) -> Result:
    """simulate_to_bag of the shipped excitation, then identify on it, both timed; then
    the closed loop of that model, as for every case."""
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag

    def work(res: Result) -> Result:
        bag = bag_path(out, "shipped")
        bag.parent.mkdir(parents=True, exist_ok=True)
        scenario = load_scenario(SHIPPED_EXCITATION)
        t0 = time.perf_counter()
        simulate_to_bag(scenario, bag, progress=False)
        res.timing = {"simulate": time.perf_counter() - t0, "sim_time": scenario.duration}
        identify_and_loop(res, [bag], out)
        res.timing["identify"] = res.identify_wall
        return res

    return guarded(work, TIMING_CASE)


# -- running --------------------------------------------------------------------------------


def pool_map(fn: Callable, items: Sequence, out: Path, jobs: int) -> list:
    """``[fn(item, out) for item in items]``, each call in a fresh spawned process (a line
    on stderr as each ends)."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as ex:
        futures = {ex.submit(fn, item, out): item for item in items}
        for done, f in enumerate(as_completed(futures), 1):
            print(f"  [{done}/{len(items)}] {fn.__name__}: {_name(futures[f])}",
                  file=sys.stderr, flush=True)
        return [f.result() for f in futures]


def _name(item: Any) -> str:
    return getattr(item, "label", None) or getattr(item, "key", None) or str(item)


def run_all(case_list: list[Case], out: Path, jobs: int, every: float) -> list[Result]:
    """Data first, then the cases, then the timing case alone."""
    needed = {key for c in case_list for key in c.bags}
    pool_map(make_dataset, [d for d in datasets(every) if d.key in needed], out, jobs)
    results = pool_map(run_case, case_list, out, jobs)
    return results + pool_map(timing_task, [TIMING_CASE], out, 1)


def timing_task(_: Case, out: Path) -> Result:
    """run_timing in pool_map's form."""
    return run_timing(out)


# -- printing -------------------------------------------------------------------------------


def _pair(a: float, b: float) -> str:
    return f"{a:.1f} / {b:.1f}"


def status(res: Result) -> str:
    """Why a case has no closed-loop figures, or ''."""
    if res.error:
        return f"error: {last_line(res.error)}"
    if res.exit_code != 0:
        return f"refused: {res.refusal}"
    if res.loop is None:
        return f"refused by the stack: {res.loop_refusal}"
    return ""


def main_row(res: Result) -> str:
    rep = _pair(res.report[REPORT_FG], res.report[REPORT_FD]) if res.report else "-"
    why = status(res)
    if res.loop is None:
        loop = why or "-"
        rest = "- | - | -"
    else:
        m = res.loop
        loop = _pair(m["ground"], m["drag"])
        rest = f"{m['max_h']:.2f} | {m['below']:.1f} | {m['h_err_rms']:.3f}"
    code = "-" if res.exit_code is None else str(res.exit_code)
    return (f"| {res.case.label} | {code} | {rep} | {loop} | {rest} | "
            f"{res.identify_wall:.2f} |")


def print_main(results: list[Result]) -> None:
    print("| case | identify exit | report Fg / Fd | closed loop Fg / Fd | max h [mm] | "
          "time below 0.4 mm [%] | height error rms [mm] | identify wall [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for res in results:
        print(main_row(res))


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def fit_rows(results: list[Result]) -> list[tuple[str, str, str]]:
    """Closed-loop Fg / Fd against TARGETS, one row per case of a target group."""
    rows = []
    for res in results:
        if res.case.group not in TARGETS:
            continue
        fg_min, fd_min = TARGETS[res.case.group]
        target = f"{res.case.label}: closed loop Fg >= {fg_min:g} %, Fd >= {fd_min:g} %"
        if res.loop is None:
            rows.append((target, status(res), "MISS"))
            continue
        fg, fd = res.loop["ground"], res.loop["drag"]
        rows.append((target, _pair(fg, fd), verdict(fg >= fg_min and fd >= fd_min)))
    return rows


def agreement_rows(results: list[Result]) -> list[tuple[str, str, str]]:
    """|report - closed loop| <= AGREEMENT for Fg and Fd, every case that wrote a model."""
    rows = []
    for res in results:
        if not res.wrote_model:
            continue
        target = f"{res.case.label}: report agrees, |dFg|, |dFd| <= {AGREEMENT:g}"
        if res.loop is None:
            rows.append((target, status(res), "MISS"))
            continue
        dg = abs(res.report[REPORT_FG] - res.loop["ground"])
        dd = abs(res.report[REPORT_FD] - res.loop["drag"])
        rows.append((target, _pair(dg, dd), verdict(dg <= AGREEMENT and dd <= AGREEMENT)))
    return rows


def harm_rows(results: list[Result]) -> list[tuple[str, str, str]]:
    """Every --n-rbf model: refused by identify, or harmless in the closed loop."""
    rows = []
    for res in results:
        if res.case.group != "n_rbf":
            continue
        target = (f"{res.case.label}: refused, or Fd >= {HARMLESS_FD:g} %, no escape, "
                  f"not pinned")
        if res.exit_code not in (0, None) and not res.error:
            rows.append((target, status(res), "PASS"))
        elif res.loop is None:
            rows.append((target, status(res), "MISS"))
        else:
            m = res.loop
            escaped, pinned = m["max_h"] > 1e3 * ESCAPE_HEIGHT, m["below"] > PIN_FRACTION
            measured = (f"Fd {m['drag']:.1f} %, max h {m['max_h']:.2f} mm, "
                        f"{m['below']:.1f} % below 0.4 mm")
            ok = m["drag"] >= HARMLESS_FD and not escaped and not pinned
            rows.append((target, measured, verdict(ok)))
    return rows


def print_targets(results: list[Result]) -> None:
    print("| target | measured | verdict |")
    print("|---|---|---|")
    for rows in (fit_rows(results), agreement_rows(results), harm_rows(results)):
        for target, measured, v in rows:
            print(f"| {target} | {measured} | {v} |")


def print_timing(res: Result) -> None:
    t = res.timing
    if "identify" not in t:
        print(f"timing: not measured ({status(res) or 'no timing'})")
        return
    print(f"timing, shipped excitation ({t['sim_time']:.0f} s): simulate_to_bag "
          f"{t['simulate']:.2f} s, identify {t['identify']:.2f} s, identify / simulate "
          f"{t['identify'] / t['simulate']:.2f} (same process, run alone)")


def print_extras(results: list[Result]) -> None:
    """The report's further observer figures and the SOURCE_EXTRAS notes, where a model
    file has any."""
    lines = []
    for res in results:
        extra = {k: v for k, v in res.report.items() if k not in (REPORT_FG, REPORT_FD)}
        if extra:
            lines.append(f"  {res.case.label}: " + ", ".join(f"{k} {v:.4g}"
                                                              for k, v in extra.items()))
        lines += [f"  {res.case.label}: {k}: {v}" for k, v in res.notes.items()]
    if lines:
        print("\nreport extras (model.fit, model.source):")
        print("\n".join(lines))


def print_details(results: list[Result], verbose: bool) -> None:
    for res in results:
        if res.error:
            print(f"\n--- {res.case.label}: the case broke ---\n{res.error}")
        elif verbose:
            options = " ".join(res.case.options) or "(defaults)"
            print(f"\n--- {res.case.label}: identify {options} ---\n{res.stdout}")


def print_datasets(case_list: list[Case], every: float) -> None:
    needed = {key for c in case_list for key in c.bags}
    print("datasets (excitation, hold 0.4..2.5 s, dither 0.15 V; seeds: sensor / "
          "excitation / pushes):")
    for d in datasets(every):
        if d.key not in needed:
            continue
        pushes = "own" if d.pushes is not None else \
            f"{d.seed + PUSH_SEED} (every {d.push_every:g} s)"
        print(f"  {d.key}: {d.duration:g} s, {d.voltage[0]:.2f}-{d.voltage[1]:.2f} V, "
              f"W_net {d.net_weight:g} N, h0 {1e3 * d.initial_height:g} mm, seeds {d.seed} / "
              f"{d.seed + EXCITATION_SEED} / {pushes}"
              + (f", pushes {_pushes(d.pushes)}" if d.pushes is not None else ""))


def _pushes(pushes: tuple[tuple[float, float, float], ...]) -> str:
    return ", ".join(f"{f:+.2f} N {1e3 * d:.0f} ms at {t:g} s" for t, f, d in pushes)


PACKAGES = ("evie_bag", "evie_bringup", "evie_controller", "evie_estimator", "evie_msgs",
            "evie_ros_common", "evie_sim_node")


def sources_digest() -> str:
    """sha256 (12 hex digits) of the Python source of the packages as they would be imported:
    the code under test (the workspace is a symlink install, so an edit during the run
    changes what later cases run)."""
    h = hashlib.sha256()
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)
        roots = list(spec.submodule_search_locations or []) if spec else []
        for root in roots:
            for path in sorted(Path(root).rglob("*.py")):
                h.update(f"{name}/{path.relative_to(root)}".encode() + b"\0"
                         + path.read_bytes())
    return h.hexdigest()[:12]


def print_sources(before: str, after: str) -> None:
    if before == after:
        print(f"sources (the packages' *.py): sha256 {before}, unchanged during the run")
    else:
        print(f"WARNING: the sources changed during the run (sha256 {before} -> {after}): "
              "the cases may have run on different code; run again")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer --n-rbf cases")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for scenarios, bags and models (default: a temporary one, "
                         "removed at the end unless --keep; a given one is kept)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    ap.add_argument("--verbose", action="store_true", help="print every identify report")
    ap.add_argument("--push-every", type=float, default=PUSH_EVERY,
                    help=f"mean gap of the excitation runs' pushes [s] (default {PUSH_EVERY:g}, "
                         "as the shipped excitation; 2 is identification_data's)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the workers inherit it
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_identify-"))
    out.mkdir(parents=True, exist_ok=True)
    case_list = cases(args.quick)
    digest = sources_digest()
    t0 = time.perf_counter()
    print(f"bench_identify: {len(case_list) + 1} cases, --jobs {args.jobs}, files in {out}",
          file=sys.stderr, flush=True)
    try:
        results = run_all(case_list, out.resolve(), max(1, args.jobs), args.push_every)
        print_main(results)
        print()
        print_targets(results)
        print()
        print_timing(results[-1])
        print()
        print_datasets(case_list, args.push_every)
        print_sources(digest, sources_digest())
        print_extras(results)
        print_details(results, args.verbose)
    finally:
        if args.out is None and not args.keep:
            shutil.rmtree(out, ignore_errors=True)
        else:
            print(f"\nfiles in {out}")
    print(f"\n{time.perf_counter() - t0:.0f} s wall, --jobs {args.jobs}")
    return 1 if any(r.error for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
