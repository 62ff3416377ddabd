"""Every observer form side by side on the same held-out data, with the references.

Forms: the dictionary-lifted model (EDMDc, the default, and N4SID on the observables), the
lifted N4SID model with feedthrough, and the paper's D = 0 form, all identified by
``evie_estimator.identification.pipeline.identify`` with its defaults (cross-validation and the
dictionary search inside the data it is given) from the first 75 % of the shipped excitation
run (``evie_bringup/scenarios/excitation.yaml`` made by the simulator core without ROS, as
``fit_ceiling.py`` makes it); references: the physics EKF (it knows the plant's equations)
and the best estimator linear in the raw h, w, thrust and push (``fit_ceiling.fir_bound``,
in-sample on the held-out part, 1 s of memory).

Columns (fit % NRMSE unless said): Fg, Fd, Fd over the samples below 0.2 mm, Fd rms error
[N] overall and below 0.2 mm, on

- ``excitation``: the held-out last 25 % of the excitation run;
- ``closed loop``: the shipped ``scenarios/closed_loop.yaml`` (3 mm, a 5 N push into the
  surface, a push away, setpoint steps, a buoyancy change, the push known to the observer)
  reproduced by ``evaluation.run_closed_loop`` (benchmarks/evaluation.py) with the default form's
  observer and LQR on the model from the excitation run; every estimator is fed the same
  recorded measurements and inputs (as ``make demo`` replays the bag into a second
  observer).

Rows per case: measured h, w with the simulator's sensor noise (default), and the true h, w
(``--true``) into the same observers (designed for the sensor noise) and into observers
designed for a sensor ten times better ("matched"). Then PASS/MISS against the estimation
targets (``TARGETS``, as ``tests/test_observer_targets.py`` checks them), and the update cost
per sample of the dictionary and the lifted observer [us] (best of 5 in this process, the
same run).

Run: python benchmarks/bench_observer_forms.py [--method edmdc|n4sid] [--excitation FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fit_ceiling as fc  # noqa: E402 (the peer benchmark's helpers)
from evaluation import run_scenario  # noqa: E402

from evie_bringup.runners.scenario import load_scenario  # noqa: E402
from evie_estimator.errors import IdentificationError  # noqa: E402
from evie_estimator.identification.dictionary_fit import identify_dictionary  # noqa: E402
from evie_estimator.identification.pipeline import identify  # noqa: E402
from evie_estimator.identification.records import (  # noqa: E402
    records_from_arrays,
    split_holdout,
)
from evie_estimator.observers.ekf import PhysicsEKF  # noqa: E402
from evie_estimator.observers.factory import make_observer  # noqa: E402
from evie_estimator.observers.gains import (  # noqa: E402
    HEIGHT_SIGMA,
    VELOCITY_SIGMA,
    ObserverConfig,
)
from evie_model.errors import EvieModelError  # noqa: E402
from evie_model.lifted import OUTPUTS  # noqa: E402
from evie_model.linsys import nrmse_fit  # noqa: E402
from evie_model.plant import Plant  # noqa: E402

CLOSED_LOOP = fc.SCENARIO.parent / "closed_loop.yaml"
DT = 0.01
LOW = 2e-4  # [m] the near-surface split of Fd
#: The estimation targets: (case, estimate) -> least fit %
TARGETS = {("excitation", "noisy", "Fg"): 97.0, ("excitation", "noisy", "Fd"): 70.0,
           ("closed loop", "noisy", "Fg"): 95.0, ("closed loop", "noisy", "Fd"): 78.0,
           ("excitation", "true", "Fd"): 85.0, ("closed loop", "true", "Fd"): 90.0}
MATCHED = 0.1  # sensor sigmas of the "matched" design, relative to the simulator's


def scores(y: np.ndarray, X: np.ndarray) -> dict[str, float]:
    """Fg, Fd fit [%], Fd fit below LOW, Fd rms [N] overall and below LOW."""
    fg, fd = nrmse_fit(y[:, 2:4], X[:, 2:4])
    low = y[:, 0] < LOW
    e = y[:, 3] - X[:, 3]
    fit_low = float(nrmse_fit(y[low, 3], X[low, 3])) if low.sum() > 2 else float("nan")
    return {"Fg": float(fg), "Fd": float(fd), "Fd<0.2": fit_low,
            "rms": float(np.sqrt(np.mean(e**2))),
            "rms<0.2": float(np.sqrt(np.mean(e[low] ** 2))) if low.any() else float("nan")}


def excitation_data(path: Path, method: str, options: dict) -> dict:
    """Identification on the first 75 % of an excitation run; the held-out rest."""
    run = fc.excitation_run(DT, path)
    y = np.column_stack([run[name] for name in OUTPUTS])
    meas_all = np.column_stack([run["meas_height"], run["meas_velocity"]])
    recs = records_from_arrays(run["t"], run["voltage"], run["external_force"], y,
                               measured=meas_all)
    # identify's defaults (cross-validation, the dictionary search) on the first 75 %; the
    # last 25 % stays unseen for the figures below.
    (est,), (val,) = split_holdout(recs, fc.HOLDOUT)
    ident = identify([est], dt=DT, method=method, dictionary_options=options)
    first = len(run["t"]) - len(est) - len(val)
    meas = np.column_stack([run["meas_height"], run["meas_velocity"]])[first + len(est):]
    other = "n4sid" if method == "edmdc" else "edmdc"
    models = {f"dictionary ({method})": ident.dictionary_model}
    try:
        alt = identify_dictionary(list(ident.estimation), dt=DT, method=other, **options)
        models[f"dictionary ({other})"] = alt.with_(source=ident.dictionary_model.source)
    except (IdentificationError, EvieModelError) as exc:
        # shown, not fatal: it is the option, not the default
        print(f"dictionary ({other}): not identified: {exc}")
    models.update({"feedthrough": ident.exact_model, "paper": ident.paper_model})
    return {"ident": ident, "models": models, "val": val, "meas": meas,
            "params": fc.plant_params(load_scenario(path))}


def estimator_runs(models: dict, params, y: np.ndarray, meas: np.ndarray, u: np.ndarray,
                   volts: np.ndarray, sigma: float) -> dict[str, np.ndarray]:
    """Estimates of every form and of the EKF from one record (measurements ``meas``)."""
    cfg = ObserverConfig(height_sigma=sigma * HEIGHT_SIGMA,
                         velocity_sigma=sigma * VELOCITY_SIGMA)
    out = {name: make_observer(m, cfg).run(meas, u)[0] for name, m in models.items()}
    from evie_estimator.observers.ekf import EKFConfig

    ekf = PhysicsEKF(Plant(params), DT, EKFConfig(height_sigma=cfg.height_sigma,
                                                  velocity_sigma=cfg.velocity_sigma))
    out["physics EKF"] = ekf.run(meas, np.column_stack([volts, u[:, 1]]))[0]
    return out


def closed_loop(model, observer=None) -> tuple:
    """The shipped closed-loop scenario with ``model``'s observer (or ``observer``) and LQR."""
    return run_scenario(load_scenario(CLOSED_LOOP), model, observer=observer)


def update_cost(models: dict, meas: np.ndarray, u: np.ndarray) -> dict[str, float]:
    """Best-of-5 time per ``update`` [us] of each model's observer on the same samples."""
    out = {}
    for name, m in models.items():
        obs = make_observer(m)
        n = min(len(meas), 4000)
        best = np.inf
        for _ in range(5):
            obs.reset()
            t0 = time.perf_counter()
            for k in range(n):
                obs.update(meas[k], u[k])
            best = min(best, (time.perf_counter() - t0) / n)
        out[name] = best * 1e6
    return out


def _row(label: str, s: dict[str, float]) -> str:
    return (f"| {label} | {s['Fg']:.1f} | {s['Fd']:.1f} | {s['Fd<0.2']:.1f} | "
            f"{s['rms']:.3f} | {s['rms<0.2']:.3f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", choices=("edmdc", "n4sid"), default="edmdc",
                    help="identification of the default dictionary form (the other is "
                         "shown too)")
    ap.add_argument("--excitation", type=Path, default=fc.SCENARIO,
                    help="excitation scenario (default: the shipped one)")
    ap.add_argument("--n-rbf", type=int, default=None, help="dictionary RBFs (default: the "
                    "identification's)")
    ap.add_argument("--q-folds", type=int, default=None, help="out-of-fold Q (default: "
                    "the identification's)")
    args = ap.parse_args(argv)
    options = {k: v for k, v in (("n_rbf", args.n_rbf), ("q_folds", args.q_folds))
               if v is not None}
    t0 = time.perf_counter()
    ex = excitation_data(args.excitation, args.method, options)
    models, val, meas = ex["models"], ex["val"], ex["meas"]
    default = models[f"dictionary ({args.method})"]
    print(f"excitation {args.excitation.name}: {len(ex['ident'].estimation[0])} samples "
          f"identify, {len(val)} held out; dictionary {default.dictionary.n_rbf} RBFs x "
          f"{len(default.dictionary.products)} + {len(default.dictionary.extras)}, "
          f"n = {default.n_states} states; samples below 0.2 mm: "
          f"{100 * np.mean(val.y[:, 0] < LOW):.1f} % (excitation)")
    table: dict[tuple[str, str], dict[str, dict[str, float]]] = {}
    cases = {"noisy": (meas, 1.0), "true": (val.y[:, :2], 1.0),
             "true, matched": (val.y[:, :2], MATCHED)}
    for case, (ym, sigma) in cases.items():
        est = estimator_runs(models, ex["params"], val.y, ym, val.u, val.voltage, sigma)
        table[("excitation", case)] = {k: scores(val.y, X) for k, X in est.items()}
        if case != "true, matched":
            lags = int(round(1.0 / DT))
            b = fc.fir_bound(np.column_stack([ym, val.u]), val.y[:, 2:4], lags)
            table[("excitation", case)]["linear bound (in-sample)"] = {
                "Fg": float(b[0]), "Fd": float(b[1]), "Fd<0.2": np.nan, "rms": np.nan,
                "rms<0.2": np.nan}

    run, cl_params = closed_loop(default)
    y_cl = np.column_stack([run.height, run.velocity, run.ground_force, run.drag_force])
    # The observer's inputs in the loop (evaluation.run_closed_loop): k_T V^2 of the
    # command in effect over each step, and the known push.
    u_cl = np.column_stack([cl_params.k_thrust * run.sample_voltage**2, run.external])
    cl_cases = {"noisy": (run.measured, 1.0), "true": (y_cl[:, :2], 1.0),
                "true, matched": (y_cl[:, :2], MATCHED)}
    for case, (ym, sigma) in cl_cases.items():
        est = estimator_runs(models, cl_params, y_cl, ym, u_cl, run.sample_voltage, sigma)
        table[("closed loop", case)] = {k: scores(y_cl, X) for k, X in est.items()}
    own = scores(y_cl, run.estimate)

    for (where, case), rows in table.items():
        print(f"\n{where}, h and w {case}:\n")
        print("| estimator | Fg % | Fd % | Fd % below 0.2 mm | Fd rms [N] | "
              "Fd rms below 0.2 mm [N] |")
        print("|---|---|---|---|---|---|")
        for name, s in rows.items():
            print(_row(name, s))
    print(f"\n(closed loop: {len(y_cl)} samples, {100 * np.mean(y_cl[:, 0] < LOW):.1f} % "
          f"below 0.2 mm; the loop's own estimates: Fg {own['Fg']:.1f} %, Fd "
          f"{own['Fd']:.1f} %; height error rms {1e3 * np.sqrt(np.mean(run.error()**2)):.3f}"
          f" mm)")

    name = f"dictionary ({args.method})"
    print("\ntargets (default form):\n")
    print("| target | measured | verdict |")
    print("|---|---|---|")
    for (where, case, what), goal in TARGETS.items():
        for c in ((case,) if case == "noisy" else (case, "true, matched")):
            v = table[(where, c)][name][what]
            print(f"| {where}, h w {c}, {what} >= {goal:g} % | {v:.1f} | "
                  f"{'PASS' if v >= goal else 'MISS'} |")

    cost = update_cost({name: default, "feedthrough": models["feedthrough"]}, meas, val.u)
    print(f"\nupdate cost: dictionary {cost[name]:.1f} us, lifted (feedthrough) "
          f"{cost['feedthrough']:.1f} us, ratio {cost[name] / cost['feedthrough']:.2f} "
          f"(best of 5, this process)")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
