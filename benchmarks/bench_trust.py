"""Estimates that know when they are wrong: calibration of the bands, the online model check
and the controller's reaction, measured on closed loops the observer never saw.

    python benchmarks/bench_trust.py [--out out/bench_trust] [--jobs 2] [--quick]

Every run is a scenario through ``simulate``'s cores (``evie_bringup.runners.offline``: the
three nodes' runtimes, their parameters and messages), seeded. Two models: the shipped one
(``default``) and a user-style one that the benchmark identifies itself, with ``identify``'s
defaults, from its own 90 s excitation (10 to 14 V held 2 to 6 s, 0.05 V dither, a push every
3 s, seed 11). Their runs are drawn over the envelope the models were identified for: net
weight 0.29 to 0.34 N, four pushes toward (1 to 5 N, 0.1 s) or away from the surface (1 to
3 N, 20 ms: the excitations' pushes away; a longer one throws the robot out of the region
the models know) at drawn times, sensor noise x1 to x2 (the observer told of it, as a lab sets
it up), a setpoint step from 3 mm to 2.5 or 3.2 mm.

1. **Calibration** (cases the observer never saw): the share of the true Fg and Fd the +-2
   sigma band holds (target 90 to 98 % in every case) and its median full width against the
   RMS error (target <= 3).
2. **Nominal**: runs of 30 s over the envelope; a false alarm is any MISMATCH estimate
   (target: at most 1 run in 100 with one).
3. **Mismatch**: the plant differs from the model (pump k_T -30 %, suction x1.5 and x0.6,
   roughness 0.5, drag x2, a model identified on another robot, forced and weak models),
   from the start or from 10 s on (``plant_changes``). Required: detection in >= 95 % of the
   runs whose Fg or Fd fit (after the change) is below 50 %, or that escape or stay pinned;
   after a mid-run change, detection within 2 s of the first push or setpoint step that
   follows it (median and p95 printed); no alarm in >= 95 % of the runs whose estimates stay
   good (Fg >= 90 %, Fd >= 75 %) with the robot's weight +-40 % or its mass x2.
4. **Reaction**: the mismatch runs again with ``on_model_mismatch`` continue, pid and safe,
   and with the PID alone: no escape and no pinning with pid where the PID alone holds.
5. **What the measurements can tell apart**: at rest (no push or setpoint step within 2 s)
   the innovations of the cases, and how far the check's statistic moves there.

Printed: every table, then PASS/MISS per target. The bench of the check's cost is
``benchmarks/bench_observer.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import math
import multiprocessing
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from evie_ros_common.robot import CONTACT_HEIGHT, ESCAPE_HEIGHT

ROOT = Path(__file__).resolve().parents[1]
BASE_SCENARIO = ROOT / "ros2_ws/src/evie_bringup/scenarios/closed_loop.yaml"
DURATION = 30.0          # [s] each closed loop
CHANGE_AT = 10.0         # [s] mid-run plant changes
REST = 2.0               # [s] "at rest": no push or setpoint step for this long before
PIN_TIME = 2.0           # [s] in contact (h < CONTACT_HEIGHT) for longer: pinned
#: The plant changes that spoil the estimates (PlantParams fields), and those that do not.
MISMATCHES = {
    "pump k_T -30 %": {"k_thrust": 0.7 * 2.43e-3},
    "suction x1.5": {"gf_s": 1.5},
    "suction x0.6": {"gf_s": 0.6},
    "roughness 0.5": {"roughness": 0.5},
    "drag x2": {"drag_quadratic": 22.6, "squeeze_c0": 3.0e-7},
}
HARMLESS = {
    "weight +40 %": {"net_weight_factor": 1.4},
    "weight -40 %": {"net_weight_factor": 0.6},
    "mass x2": {"mass": 0.6},
}


@dataclass(frozen=True)
class Run:
    """One closed loop: its scenario mapping and what it is for."""

    group: str
    case: str
    model: str
    seed: int
    mapping: dict
    change_at: float = 0.0      # [s] the plant change (0: from the start, or none)
    events: tuple[float, ...] = ()  # [s] push and setpoint step times


@dataclass
class Row:
    """What one run gave."""

    run: Run
    fg_fit: float = math.nan
    fd_fit: float = math.nan
    fg_cov: float = math.nan
    fd_cov: float = math.nan
    fg_width: float = math.nan   # median 4 sigma / RMS error
    fd_width: float = math.nan
    first_alarm: float = math.nan
    alarms: int = 0
    check_max: float = math.nan  # the check's largest statistic / threshold (after a change)
    escaped: bool = False
    pinned: bool = False
    height_rms: float = math.nan
    rest: dict = field(default_factory=dict)
    error: str = ""


# -- models ----------------------------------------------------------------------------


def _excitation(name: str, duration: float, seed: int, sim: dict, every: float = 3.0,
                voltage: tuple[float, float] = (10.0, 14.0)) -> dict:
    """A user's excitation run (fewer, longer-held levels than the shipped one)."""
    rng = np.random.default_rng(seed + 1000)
    pushes, t = [], 1.0
    while t < duration - 1.0:
        toward = len(pushes) % 2 == 0
        f = -rng.uniform(1.0, 5.0) if toward else rng.uniform(1.0, 3.0)
        pushes.append({"time": round(t, 3), "force": round(float(f), 3),
                       "duration": 0.1 if toward else 0.02})
        t += rng.uniform(0.5, 1.5) * every
    return {"name": name, "duration": duration, "mode": "lockstep", "rate_hz": 100.0,
            "seed": seed, "controller_mode": "excitation",
            "excitation": {"voltage": list(voltage), "hold": [2.0, 6.0], "dither": 0.05,
                           "seed": seed + 7},
            "sim": {"initial_height": 0.003, **sim},
            "pushes": pushes}


def _identify(bag: Path, model: Path, options: Sequence[str]) -> tuple[int, str]:
    from evie_estimator.identification.cli import main as identify_main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = identify_main([str(bag), "-o", str(model), *options])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
    return code, (err.getvalue() or out.getvalue()).strip().splitlines()[-1:]


def make_model(out: Path, name: str, duration: float, seed: int, sim: dict,
               options: Sequence[str] = ()) -> Path:
    """Simulate an excitation and identify a model on it (cached in ``out``)."""
    from evie_bringup.runners.scenario import scenario_from_mapping
    from evie_bringup.runners.simulate import simulate_to_bag

    model = out / "models" / f"{name}.yaml"
    if model.exists():
        return model
    model.parent.mkdir(parents=True, exist_ok=True)
    bag = out / "models" / f"{name}.mcap"
    sc = scenario_from_mapping(_excitation(name, duration, seed, sim), BASE_SCENARIO)
    simulate_to_bag(sc, bag, progress=False)
    code, why = _identify(bag, model, options)
    if code != 0 or not model.exists():
        raise SystemExit(f"bench_trust: identify refused {name}: {why}")
    return model


def models(out: Path) -> dict[str, str]:
    """The benchmark's models: name -> model_file."""
    return {
        "shipped": "default",
        "user": str(make_model(out, "user_90s", 90.0, 11, {"net_weight": 0.315})),
    }


def odd_models(out: Path) -> dict[str, str]:
    """Models that do not fit the robot at all: another robot's, forced and weak ones."""
    return {
        "another robot": str(make_model(out, "other_robot_90s", 90.0, 12,
                                        {"net_weight": 0.25, "gf_s": 1.4, "mass": 0.45})),
        "n_rbf 14 on 40 s": str(make_model(out, "forced_40s", 40.0, 13, {"net_weight": 0.315},
                                           ["--n-rbf", "14", "--ridge", "1e-6", "--allow-weak",
                                            "--allow-unstable"])),
    }


# -- scenarios -------------------------------------------------------------------------


def envelope_run(group: str, case: str, model: str, model_file: str, seed: int,
                 plant: dict | None = None, change_at: float = 0.0,
                 controller: dict | None = None, pushes: bool = True) -> Run:
    """A 30 s closed loop drawn over the envelope (module docstring), seeded by ``seed``."""
    base = yaml.safe_load(BASE_SCENARIO.read_text())
    rng = np.random.default_rng(seed)
    weight = float(rng.uniform(0.29, 0.34))
    noise = float(rng.uniform(1.0, 2.0))
    plist, t = [], float(rng.uniform(2.5, 4.0))
    while pushes and t < DURATION - 2.0 and len(plist) < 4:
        if rng.random() < 0.6:
            plist.append({"time": round(t, 3), "force": round(-float(rng.uniform(1, 5)), 3),
                          "duration": 0.1})
        else:
            plist.append({"time": round(t, 3), "force": round(float(rng.uniform(1, 3)), 3),
                          "duration": 0.02})
        t += float(rng.uniform(3.0, 8.0))
    step_at = round(float(rng.uniform(5.0, DURATION - 4.0)), 2)
    step = 3.2e-3 if rng.random() < 0.5 else 2.5e-3
    sim = {"net_weight": weight, "initial_height": 0.003,
           "sensor_height_noise": 5e-5 * noise, "sensor_velocity_noise": 1.939e-3 * noise}
    changes = dict(plant or {})
    if "net_weight_factor" in changes:
        changes["net_weight"] = weight * changes.pop("net_weight_factor")
    mapping = copy.deepcopy(base)
    mapping.update(name=f"{group}-{case}-{model}-{seed}", duration=DURATION, seed=seed,
                   model_file=model_file, pushes=plist, buoyancy_changes=[],
                   setpoints=[{"time": 0.0, "height": 0.003},
                              {"time": step_at, "height": round(step, 6)}])
    mapping["sim"] = {**base.get("sim", {}), **sim}
    # the observer is told its sensor's noise, as a lab sets it up
    mapping["observer"] = {**base.get("observer", {}), "height_sigma": 5e-5 * noise,
                           "velocity_sigma": 1.939e-3 * noise, **OBSERVER}
    mapping["controller"] = dict(controller or {})
    if changes:
        mapping["plant_changes"] = [{"time": change_at, **changes}]
    events = tuple(sorted([p["time"] for p in plist] + [step_at]))
    return Run(group, case, model, seed, mapping, change_at, events)


# -- one run ---------------------------------------------------------------------------


def _fit(x: np.ndarray, xh: np.ndarray) -> float:
    den = np.linalg.norm(x - x.mean())
    return float(100.0 * (1.0 - np.linalg.norm(x - xh) / den)) if den > 0 else math.nan


def execute(run: Run) -> Row:
    """Run one scenario through simulate's cores and reduce it to a Row."""
    from evie_bringup.runners.offline import run_offline
    from evie_bringup.runners.scenario import scenario_from_mapping
    from evie_ros_common.stamps import stamp_ns

    row = Row(run)
    tr, es = [], []

    def emit(topic: str, msg: Any, t: int) -> None:
        if topic.endswith("evie/truth"):
            tr.append((stamp_ns(msg.header.stamp), msg.height, msg.ground_force,
                       msg.drag_force))
        elif topic.endswith("evie/estimate"):
            es.append((stamp_ns(msg.header.stamp), msg.ground_force, msg.drag_force,
                       msg.status, msg.ground_force_std, msg.drag_force_std,
                       msg.innovation_height, msg.innovation_velocity, msg.model_check))

    try:
        run_offline(scenario_from_mapping(run.mapping, BASE_SCENARIO), emit, progress=False)
    except Exception as exc:  # noqa: BLE001 - a run that cannot run is a row that says why
        row.error = f"{type(exc).__name__}: {exc}".splitlines()[0][:200]
        return row
    truth, est = np.array(tr, dtype=float), np.array(es, dtype=float)
    index = {int(s): i for i, s in enumerate(truth[:, 0])}
    rows = np.array([index.get(int(s), -1) for s in est[:, 0]])
    est, truth_e = est[rows >= 0], truth[rows[rows >= 0]]
    t = est[:, 0] * 1e-9
    after = t >= run.change_at
    for j, name in ((1, "fg"), (2, "fd")):
        x, xh, sd = truth_e[after, j + 1], est[after, j], est[after, j + 3]
        err = xh - x
        rms = float(np.sqrt(np.mean(err**2)))
        setattr(row, f"{name}_fit", _fit(x, xh))
        setattr(row, f"{name}_cov", float(np.mean(np.abs(err) <= 2.0 * sd)))
        setattr(row, f"{name}_width", float(np.median(4.0 * sd) / rms) if rms > 0 else math.nan)
    flagged = np.nonzero(est[:, 3] == 3)[0]
    row.check_max = float(np.max(est[after, 8])) if after.any() else math.nan
    row.first_alarm = float(t[flagged[0]]) if flagged.size else math.nan
    row.alarms = int(flagged.size)
    h, th = truth[:, 1], truth[:, 0] * 1e-9
    row.escaped = bool(np.any(h > ESCAPE_HEIGHT))
    row.pinned = bool(np.count_nonzero((h < CONTACT_HEIGHT) & (th >= run.change_at)) * 0.01
                      > PIN_TIME)
    sp = np.full_like(th, 3e-3)
    for s in run.mapping["setpoints"]:
        sp[th >= s["time"]] = s["height"]
    row.height_rms = float(np.sqrt(np.mean((h - sp) ** 2)))
    ev = np.array(run.events)
    quiet = np.array([not np.any((ev <= tk) & (ev > tk - REST)) for tk in t]) & \
        (t >= max(run.change_at, 0.0) + REST) & (t > 3.0)
    if quiet.any():
        row.rest = {"nu_h_rms": float(np.sqrt(np.mean(est[quiet, 6] ** 2))),
                    "nu_w_mean": float(np.mean(est[quiet, 7])),
                    "nu_w_rms": float(np.sqrt(np.mean(est[quiet, 7] ** 2))),
                    "check_max": float(np.max(est[quiet, 8])),
                    "check_median": float(np.median(est[quiet, 8]))}
    return row


def run_all(runs: Sequence[Run], jobs: int) -> list[Row]:
    """Every run in a pool of ``jobs`` processes (progress on stderr)."""
    ctx = multiprocessing.get_context("fork")
    start = time.monotonic()
    rows = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
        for i, row in enumerate(ex.map(execute, runs, chunksize=2), 1):
            rows.append(row)
            if i % 20 == 0 or i == len(runs):
                print(f"  {i}/{len(runs)} runs, {time.monotonic() - start:.0f} s",
                      file=sys.stderr, flush=True)
    return rows


# -- reports ---------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %" if math.isfinite(x) else "-"


def calibration(rows: Sequence[Row]) -> bool:
    print("\n## 1. Calibration: +-2 sigma bands on closed loops the observer never saw\n")
    print("| model | case | Fg fit | Fg band holds | width / RMS | Fd fit | Fd band holds "
          "| width / RMS |")
    print("|---|---|---|---|---|---|---|---|")
    ok = True
    for r in rows:
        print(f"| {r.run.model} | {r.run.seed} | {r.fg_fit:.1f} % | {_pct(r.fg_cov)} | "
              f"{r.fg_width:.2f} | {r.fd_fit:.1f} % | {_pct(r.fd_cov)} | {r.fd_width:.2f} |")
        ok &= all(0.90 <= c <= 0.98 for c in (r.fg_cov, r.fd_cov))
        ok &= all(w <= 3.0 for w in (r.fg_width, r.fd_width))
    cov = [c for r in rows for c in (r.fg_cov, r.fd_cov)]
    wid = [w for r in rows for w in (r.fg_width, r.fd_width)]
    print(f"\ncoverage {100 * min(cov):.1f} to {100 * max(cov):.1f} %, width / RMS "
          f"{min(wid):.2f} to {max(wid):.2f}: {verdict(ok)} (90 to 98 %, <= 3, every case)")
    return ok


def nominal(rows: Sequence[Row]) -> bool:
    alarmed = [r for r in rows if r.alarms]
    print("\n## 2. Nominal runs: false alarms\n")
    for model in sorted({r.run.model for r in rows}):
        sel = [r for r in rows if r.run.model == model]
        n = sum(bool(r.alarms) for r in sel)
        print(f"- {model}: {n} of {len(sel)} runs of {DURATION:g} s with a MISMATCH estimate")
    ok = len(alarmed) <= len(rows) / 100.0
    print(f"\n{len(alarmed)} of {len(rows)} runs alarmed: {verdict(ok)} (<= 1 per 100 runs)")
    for r in alarmed:
        print(f"  - {r.run.model} seed {r.run.seed}: first alarm at {r.first_alarm:.2f} s, "
              f"{r.alarms} estimates")
    return ok


def _bad(r: Row) -> bool:
    return r.escaped or r.pinned or r.fg_fit < 50.0 or r.fd_fit < 50.0


def _good(r: Row) -> bool:
    return not (r.escaped or r.pinned) and r.fg_fit >= 90.0 and r.fd_fit >= 75.0


def _delay(r: Row) -> float:
    """First alarm after a mid-run change, from the first push or setpoint step after it."""
    after = [e for e in r.run.events if e >= r.run.change_at]
    if not after or not math.isfinite(r.first_alarm):
        return math.inf
    return r.first_alarm - after[0]


def mismatch(rows: Sequence[Row]) -> list[bool]:
    print("\n## 3. Mismatch: the plant is not the model's\n")
    print("| case | when | runs | Fg fit (median) | Fd fit (median) | bad | detected of bad "
          "| good | alarmed of good | alarmed |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    keys = sorted({(r.run.case, r.run.change_at > 0) for r in rows})
    for case, mid in keys:
        sel = [r for r in rows if r.run.case == case and (r.run.change_at > 0) == mid]
        bad, good = [r for r in sel if _bad(r)], [r for r in sel if _good(r)]
        print(f"| {case} | {'mid-run' if mid else 'start'} | {len(sel)} | "
              f"{np.median([r.fg_fit for r in sel]):.1f} % | "
              f"{np.median([r.fd_fit for r in sel]):.1f} % | {len(bad)} | "
              f"{sum(bool(r.alarms) for r in bad)} | {len(good)} | "
              f"{sum(bool(r.alarms) for r in good)} | {sum(bool(r.alarms) for r in sel)} |")
    bad = [r for r in rows if _bad(r)]
    detected = sum(bool(r.alarms) for r in bad) / max(1, len(bad))
    ok1 = detected >= 0.95
    print(f"\ndetected {sum(bool(r.alarms) for r in bad)} of {len(bad)} bad runs "
          f"({_pct(detected)}): {verdict(ok1)} (>= 95 %)")
    for r in bad:
        if not r.alarms:
            print(f"  - missed: {r.run.case} ({r.run.model}, seed {r.run.seed}, "
                  f"{'mid-run' if r.run.change_at else 'start'}): Fg {r.fg_fit:.1f} %, "
                  f"Fd {r.fd_fit:.1f} %{', pinned' if r.pinned else ''}"
                  f"{', escaped' if r.escaped else ''}")
    mid = [r for r in bad if r.run.change_at > 0]
    delays = np.array([_delay(r) for r in mid])
    fin = delays[np.isfinite(delays)]
    ok2 = bool(mid) and bool(np.all(delays <= 2.0))  # earlier than the event: at the change
    if fin.size:
        print(f"delay after a mid-run change, from the first push or setpoint step after it: "
              f"median {np.median(fin):.2f} s, p95 {np.percentile(fin, 95):.2f} s, "
              f"{int(np.sum(~np.isfinite(delays)))} never: {verdict(ok2)} (<= 2 s)")
    harmless = [r for r in rows if r.run.case in HARMLESS and _good(r)]
    quiet = sum(not r.alarms for r in harmless) / max(1, len(harmless))
    ok3 = quiet >= 0.95
    print(f"no alarm in {sum(not r.alarms for r in harmless)} of {len(harmless)} runs whose "
          f"estimates stay good with weight +-40 % or mass x2 ({_pct(quiet)}): "
          f"{verdict(ok3)} (>= 95 %)")
    others = [r for r in rows if r.run.case not in HARMLESS and _good(r)]
    if others:
        print(f"(for information: the other changes left the estimates good in {len(others)} "
              f"runs; the check alarmed in {sum(bool(r.alarms) for r in others)} of them)")
    return [ok1, ok2, ok3]


def reaction(rows: Sequence[Row]) -> bool:
    print("\n## 4. Reaction: on_model_mismatch\n")
    print("| reaction | runs | escaped | pinned | height error RMS (median) |")
    print("|---|---|---|---|---|")
    by = {}
    for r in rows:
        by.setdefault(r.run.group, []).append(r)
    for group, sel in sorted(by.items()):
        print(f"| {group} | {len(sel)} | {sum(r.escaped for r in sel)} | "
              f"{sum(r.pinned for r in sel)} | {np.median([r.height_rms for r in sel]) * 1e3:.3f}"
              f" mm |")
    pid_alone = {(r.run.case, r.run.model, r.run.seed, r.run.change_at): r
                 for r in by.get("react pid alone", [])}
    fails = [r for r in by.get("react pid", [])
             if (r.escaped or r.pinned)
             and not (lambda a: a is None or a.escaped or a.pinned)(
                 pid_alone.get((r.run.case, r.run.model, r.run.seed, r.run.change_at)))]
    ok = not fails
    print(f"\nruns where pid escaped or stayed pinned but the PID alone held: {len(fails)}: "
          f"{verdict(ok)} (0)")
    return ok


RATES = (0.1, 1.0, 3.0, 10.0, 30.0, 100.0)


def _threshold_ratio(model_file: str, rate: float) -> float:
    """The check's threshold at ``rate`` over its threshold at the default rate, for the
    model ``model_file`` (a run alarms at ``rate`` when its check_max exceeds this)."""
    from evie_estimator.observers.model_check import CheckConfig, ModelCheck
    from evie_model.model_file import load_model, resolve_model_path

    model = load_model(resolve_model_path(model_file))
    null = model.uncertainty["dictionary"].check if model.uncertainty else None
    at = ModelCheck(CheckConfig(false_alarm_rate=rate), model.dt, null).threshold
    return at / ModelCheck(CheckConfig(), model.dt, null).threshold


def operating_points(nominal_rows: Sequence[Row], mismatch_rows: Sequence[Row],
                     files: dict[str, str]) -> None:
    """What each false-alarm rate would give: nominal runs alarmed, bad runs detected, good
    runs with a harmless change alarmed (from each run's largest check statistic)."""
    print("\n## The check's operating points: model_check.false_alarm_rate\n")
    print("| model | rate [1/h] | threshold / default's | nominal runs alarmed | bad runs "
          "detected | good runs (weight, mass) alarmed |")
    print("|---|---|---|---|---|---|")
    for model, file in files.items():
        nom = [r for r in nominal_rows if r.run.model == model]
        bad = [r for r in mismatch_rows if r.run.model == model and _bad(r)]
        good = [r for r in mismatch_rows if r.run.model == model and _good(r)
                and r.run.case in HARMLESS]
        for rate in RATES:
            f = _threshold_ratio(file, rate)

            def share(rows: Sequence[Row], f: float = f) -> str:
                return (f"{sum(r.check_max >= f for r in rows)} of {len(rows)}" if rows
                        else "-")

            print(f"| {model} | {rate:g} | {f:.3f} | {share(nom)} | {share(bad)} | "
                  f"{share(good)} |")


def separability(rows: Sequence[Row]) -> None:
    print("\n## 5. At rest (no push or setpoint step within 2 s): what the measurements say\n")
    print("| case | runs | height innovation RMS | velocity innovation mean | RMS | check "
          "statistic / threshold (median, max) |")
    print("|---|---|---|---|---|---|")
    for case in sorted({r.run.case for r in rows}):
        sel = [r.rest for r in rows if r.run.case == case and r.rest]
        if not sel:
            continue
        print(f"| {case} | {len(sel)} | {np.mean([s['nu_h_rms'] for s in sel]) * 1e3:.4f} mm | "
              f"{np.mean([s['nu_w_mean'] for s in sel]) * 1e3:+.3f} mm/s | "
              f"{np.mean([s['nu_w_rms'] for s in sel]) * 1e3:.3f} mm/s | "
              f"{np.median([s['check_median'] for s in sel]):.2f}, "
              f"{np.max([s['check_max'] for s in sel]):.2f} |")


# -- main ------------------------------------------------------------------------------


def plan(args: argparse.Namespace, mods: dict[str, str], odd: dict[str, str]
         ) -> dict[str, list[Run]]:
    n_cal, n_nom, n_mis = (3, 10, 2) if args.quick else (6, 60, 4)
    out: dict[str, list[Run]] = {"calibration": [], "nominal": [], "mismatch": [],
                                 "reaction": []}
    for m, f in mods.items():
        out["calibration"] += [envelope_run("calibration", "nominal", m, f, 500 + i)
                               for i in range(n_cal)]
        out["nominal"] += [envelope_run("nominal", "nominal", m, f, 1000 + i)
                           for i in range(n_nom)]
        for case, change in {**MISMATCHES, **HARMLESS}.items():
            for when in (0.0, CHANGE_AT):
                out["mismatch"] += [envelope_run("mismatch", case, m, f, 2000 + i, change,
                                                 when) for i in range(n_mis)]
    for m, f in odd.items():
        out["mismatch"] += [envelope_run("mismatch", m, m, f, 3000 + i) for i in range(n_mis)]
    react = [r for r in out["mismatch"] if r.case in MISMATCHES and r.model == "shipped"]
    for group, ctl in (("react continue", {"on_model_mismatch": "continue"}),
                       ("react pid", {"on_model_mismatch": "pid"}),
                       ("react safe", {"on_model_mismatch": "safe"}),
                       ("react pid alone", {"mode": "pid"})):
        for r in react:
            mapping = copy.deepcopy(r.mapping)
            mapping["controller"] = {**mapping["controller"], **ctl}
            if "mode" in ctl:
                mapping["controller_mode"] = "pid"
                mapping["controller"].pop("mode")
            out["reaction"].append(Run(group, r.case, r.model, r.seed, mapping, r.change_at,
                                       r.events))
    return out


SECTIONS = ("calibration", "nominal", "mismatch", "reaction")
#: Observer parameters every run gets (``--observer``).
OBSERVER: dict[str, object] = {}


def _save(results: dict[str, list[Row]], path: Path) -> None:
    """Every row, for a later look (``rows.json``)."""
    import json

    def plain(r: Row) -> dict:
        run = r.run
        return {"group": run.group, "case": run.case, "model": run.model, "seed": run.seed,
                "change_at": run.change_at, "events": list(run.events),
                **{k: v for k, v in vars(r).items() if k != "run"}}

    path.write_text(json.dumps({k: [plain(r) for r in v] for k, v in results.items()},
                               indent=1, default=float))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_trust")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="fewer runs (a smoke test)")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                    help="the sections to run")
    ap.add_argument("--observer", nargs="+", default=[], metavar="KEY=VALUE",
                    help="observer parameters for every run (e.g. spike_gate=0)")
    args = ap.parse_args(argv)
    OBSERVER.update({k: yaml.safe_load(v) for k, v in (a.split("=", 1) for a in args.observer)})
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    mods, odd = models(args.out), odd_models(args.out)
    print(f"# bench_trust: models {', '.join(f'{k} ({v})' for k, v in mods.items())}; "
          f"odd models {', '.join(odd)} (made in {time.monotonic() - t0:.0f} s)")
    runs = {k: v for k, v in plan(args, mods, odd).items() if k in args.only}
    results = {k: run_all(v, args.jobs) for k, v in runs.items()}
    _save(results, args.out / "rows.json")
    for rows in results.values():
        for r in rows:
            if r.error:
                print(f"run {r.run.group}/{r.run.case}/{r.run.model}/{r.run.seed}: {r.error}")
    verdicts = {}
    if "calibration" in results:
        verdicts["calibration"] = calibration(results["calibration"])
    if "nominal" in results:
        verdicts["nominal"] = nominal(results["nominal"])
    if "mismatch" in results:
        det, delay, quiet = mismatch(results["mismatch"])
        verdicts.update({"detection": det, "delay": delay, "no alarm when good": quiet})
    if "reaction" in results:
        verdicts["reaction"] = reaction(results["reaction"])
    if "nominal" in results and "mismatch" in results:
        operating_points(results["nominal"], results["mismatch"], mods)
    separability(results.get("mismatch", []) + results.get("nominal", []))
    print(f"\n## Targets ({sum(len(v) for v in runs.values())} runs in "
          f"{time.monotonic() - t0:.0f} s)\n")
    for k, ok in verdicts.items():
        print(f"- {k}: {verdict(ok)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
