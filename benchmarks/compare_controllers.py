"""LQR vs PID vs constant voltage over seeded random disturbances.

Each case holds a 3 mm setpoint on the simulator's plant (the stack's W_net = 0.315 N unless
--net-weight) and applies one random disturbance at t = 1 s: a push toward the surface
(1 to 5 N, 50 to 100 ms), a push away from it (1 to 5 N, 20 to 100 ms) or a net-weight change
(+/-10 to 30 %). Plant core + observer core + law run without ROS
(evaluation); every draw and the sensor noise are seeded. The constant-voltage
baseline holds the plant's true 3 mm equilibrium voltage (its best case). Metrics, on the true
height after the disturbance starts: peak |h - 3 mm|; settling time into +/-0.1 mm for good
(inf if not settled at the end); IAE = integral of |h - 3 mm| dt; escape = the run ends past
the plant's unstable equilibrium of the law's final voltage (or in free stream).

    python benchmarks/compare_controllers.py [--cases 60] [--seed 7] [--model FILE]
                                             [--lqr Q_H,Q_W,Q_G,Q_D,Q_Z,R,R_D]
                                             [--form feedthrough|dictionary]
                                             [--reduction full|outputs]

``--form dictionary`` identifies the dictionary-lifted model from the same 60 s and runs
its observer; ``--reduction`` says what the LQR is designed on then: the whole
lifted state (``full``, the estimate lifted through the dictionary) or its 4-output part
linearised at the operating point (``outputs``; ``LiftedPlant.from_lifted``).

    python benchmarks/compare_controllers.py ... [--optimum-cases 6] [--optimum-reaction 0]
                                             [--known-external]
                                             [--second-model | --no-second-model]
                                             [--second-seed 11]

The same comparison (every law, every target, the same tuning) runs again on a second model,
identified the same way from a user-style 90 s excitation (``USER_EXCITATION``; on unless
``--no-second-model``). Then ``--optimum-cases`` cases, spread over the kinds and sizes
(``optimal_control.pick_cases``), get their clairvoyant optimum: the IAE-optimal pump voltages
of the true plant with the disturbance and the state known, within the laws' voltage range
and slew (``optimal_control``; ``--optimum-reaction 1`` frees the commands only from the
sample after the disturbance's start, as early as a feedback law can answer), started from
every law's voltages on both models, checked by replaying them on ``run_closed_loop``. Each
law's IAE is printed as a ratio to it, per case and per kind, with PASS/MISS for "MPC within
1.5 x the optimum" and the share of the PID's IAE no law can remove.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace

import numpy as np
from evaluation import identify_from_plant, run_closed_loop, settling_time
from optimal_control import (
    CaseOptimum,
    OptimumProblem,
    Replay,
    pick_cases,
    print_optimum,
    print_ratios,
    solve_optimum,
)

from evie_controller.actuator import ActuatorLimits
from evie_controller.constant import ConstantLaw
from evie_controller.lqr import LqrLaw, LqrWeights, design_lqr
from evie_controller.metadata import usable_setpoints
from evie_controller.mpc import MpcLaw, MpcSettings
from evie_controller.pid import PidGains, PidLaw
from evie_controller.plant import REDUCTIONS, LiftedPlant
from evie_model.model_file import thrust_coefficient
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import equilibria
from evie_sim_node.disturbances import ExternalForce

H0 = 3.0e-3
BAND = 1.0e-4
T_DIST = 1.0
DURATION = 8.0
#: The pump limits every law and the optimum work within (evie_controller's defaults).
LIMITS = ActuatorLimits(v_min=0.0, v_max=15.0, slew_rate=400.0)
#: A user's identification run on a rig (the second model): fewer, longer-held levels in a
#: narrower band, less dither and fewer pushes than the shipped excitation's defaults
#: (evaluation.identification_data: 9 to 15 V, 0.4 to 2.5 s, 0.15 V, a push every 2 s).
USER_EXCITATION = {"voltage": (10.0, 14.0), "hold": (2.0, 6.0), "dither": 0.05,
                   "push_every": 3.0}


@dataclass(frozen=True)
class Case:
    kind: str          # toward | away | weight
    force: float       # [N] push force, or net-weight change [N] (positive: heavier)
    duration: float    # [s] push duration (0 for a weight change)
    seed: int          # sensor noise seed

    def external(self) -> ExternalForce:
        ext = ExternalForce()
        if self.kind == "weight":
            ext.add_offset(T_DIST, -self.force)
        else:
            ext.add_push(T_DIST, self.duration, self.force)
        return ext

    def label(self) -> str:
        if self.kind == "weight":
            return f"weight {self.force:+.3f} N"
        return f"{self.kind} {self.force:+.2f} N {self.duration * 1e3:.0f} ms"


def draw_cases(n: int, rng: np.random.Generator, w_net: float) -> list[Case]:
    kinds = ["toward", "away", "weight"]
    cases = []
    for i in range(n):
        kind = kinds[i % 3]
        if kind == "toward":
            c = Case(kind, -rng.uniform(1.0, 5.0), rng.uniform(0.05, 0.1), int(rng.integers(1e9)))
        elif kind == "away":
            c = Case(kind, rng.uniform(1.0, 5.0), rng.uniform(0.02, 0.1), int(rng.integers(1e9)))
        else:
            frac = rng.uniform(0.1, 0.3) * rng.choice([-1.0, 1.0])
            c = Case(kind, frac * w_net, 0.0, int(rng.integers(1e9)))
        cases.append(c)
    return cases


def true_hold_voltage(params: PlantParams, h: float) -> float:
    """Voltage whose stable film equilibrium is at `h` (bisection on the plant's equilibria)."""
    lo, hi = params.v_min + 1e-6, params.v_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        eq = [e.height for e in equilibria(params, mid) if e.stable and not e.in_contact]
        if eq and eq[0] > h:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def unstable_height(params: PlantParams, voltage: float) -> float:
    eq = [e.height for e in equilibria(params, voltage) if not e.stable and not e.in_contact]
    return eq[0] if eq else math.inf


def metrics(params: PlantParams, run) -> dict[str, float]:
    after = run.t >= T_DIST
    e = run.error()
    v_end = float(run.voltage[-1])
    escaped = run.height[-1] > min(unstable_height(params, v_end), 0.08)
    return {
        "lowest": float(np.min(run.height[after])),
        "peak": float(np.max(np.abs(e[after]))),
        "settle": settling_time(run.t, e, T_DIST, BAND),
        "iae": float(np.sum(np.abs(e[after])) * (run.t[1] - run.t[0])),
        "escaped": bool(escaped),
    }


def _weights(text: str) -> LqrWeights:
    q = [float(x) for x in text.split(",")]
    return LqrWeights(height=q[0], velocity=q[1], ground_force=q[2], drag_force=q[3],
                      integral=q[4], thrust=q[5], thrust_rate=q[6])


def _quantile(x: np.ndarray, q: float) -> float:
    """Empirical quantile that keeps inf (not settled) as inf (nearest rank)."""
    xs = np.sort(x)
    return float(xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))])


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--model", help="lifted model YAML (default: identified here, 60 s)")
    ap.add_argument("--net-weight", type=float, default=0.315)
    ap.add_argument("--lqr", metavar="Q_H,Q_W,Q_G,Q_D,Q_Z,R,R_D",
                    help="LQR weights (default: the node's defaults, design.LqrWeights)")
    ap.add_argument("--mpc", metavar="Q_H,Q_W,Q_G,Q_D,Q_Z,R,R_D",
                    help="the MPC's weights (default: the node's: the LQR's with "
                    "mpc.q_height and mpc.q_integral)")
    ap.add_argument("--horizon", type=int, default=MpcSettings.horizon, help="MPC horizon")
    ap.add_argument("--laws", default="lqr,pid,mpc,constant", help="which laws to run")
    ap.add_argument("--height-max", type=float, default=MpcSettings.height_max,
                    help="MPC's highest predicted height [m]")
    ap.add_argument("--per-case", action="store_true", help="print every case")
    ap.add_argument("--form", choices=("feedthrough", "dictionary"), default="feedthrough",
                    help="model identified here (without --model)")
    ap.add_argument("--reduction", choices=REDUCTIONS, default="full",
                    help="design plant of a dictionary-lifted model (default full)")
    ap.add_argument("--optimum-cases", type=int, default=6,
                    help="cases (spread over the kinds) whose clairvoyant optimum is solved; "
                    "0: none")
    ap.add_argument("--optimum-reaction", type=int, default=0,
                    help="samples after the disturbance's start before the optimum's first "
                    "free command (0: clairvoyant; 1: as early as a feedback law)")
    ap.add_argument("--second-model", action=argparse.BooleanOptionalAction, default=True,
                    help="also compare on a model identified from a user-style 90 s "
                    "excitation (USER_EXCITATION; default on)")
    ap.add_argument("--second-seed", type=int, default=11, help="seed of that excitation")
    ap.add_argument("--known-external", action="store_true",
                    help="feed the applied force to the observer, and from it to the MPC as a "
                    "measured disturbance (default: the laws do not know it)")
    return ap


def _first_model(args: argparse.Namespace, params: PlantParams) -> tuple[object, str]:
    if args.model:
        from evie_model.model_file import load_model

        return load_model(args.model), args.model
    model = identify_from_plant(params, duration=60.0, seed=1, form=args.form)
    return model, f"identify_from_plant(60 s, seed 1, {args.form})"


def _second_model(args: argparse.Namespace, params: PlantParams) -> tuple[object, str]:
    model = identify_from_plant(params, duration=90.0, seed=args.second_seed,
                                form=args.form, **USER_EXCITATION)
    return model, (f"identify_from_plant(90 s, seed {args.second_seed}, {args.form}, "
                   f"user excitation {USER_EXCITATION})")


def _laws(args: argparse.Namespace, params: PlantParams, model, v_hold: float):
    """The laws' factories on `model` (the same tuning whatever the model) and the LQR."""
    plant = LiftedPlant.from_lifted(model, reduction=args.reduction)
    k_t = thrust_coefficient(model.source, params.k_thrust)[0]
    limits = replace(LIMITS, k_thrust=k_t)
    setpoints = usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0]
    weights = _weights(args.lqr) if args.lqr else LqrWeights()
    design = design_lqr(plant, weights)
    mpc = MpcSettings(horizon=args.horizon, height_max=args.height_max, time_budget=1.0)
    mpc_weights = _weights(args.mpc) if args.mpc else replace(
        weights, height=mpc.q_height, integral=mpc.q_integral)  # what the node's mpc mode does
    mpc_design = design_lqr(plant, mpc_weights)
    laws = {
        "lqr": lambda: LqrLaw(design, limits, setpoints, H0, setpoint_rate=0.002),
        "pid": lambda: PidLaw(plant, PidGains(), limits, setpoints, H0, setpoint_rate=0.002),
        "mpc": lambda: MpcLaw(mpc_design, limits, setpoints, H0, mpc, setpoint_rate=0.002),
        "constant": lambda: ConstantLaw(plant, limits, setpoints, H0, voltage=v_hold,
                                        constant_voltage=v_hold),
    }
    return {k: v for k, v in laws.items() if k in args.laws.split(",")}, design, plant.n


def _run(params, model, law, case: Case, known_external: bool = False):
    return run_closed_loop(params, model, law, DURATION, external=case.external(),
                           x0=(H0, 0.0), seed=case.seed, stop_height=1.0,
                           known_external=known_external)


def _compare(args, params, model, origin: str, cases: list[Case], keep: list[int]):
    """Every law on every case: prints the table and the targets; returns the metrics and
    the voltages of the cases in `keep` (law -> case index -> commands)."""
    t0 = time.perf_counter()
    v_hold = true_hold_voltage(params, H0)
    laws, design, n_states = _laws(args, params, model, v_hold)
    results: dict[str, list[dict[str, float]]] = {k: [] for k in laws}
    voltages: dict[str, dict[int, np.ndarray]] = {k: {} for k in laws}
    for i, case in enumerate(cases):
        for name, make in laws.items():
            run = _run(params, model, make(), case, args.known_external)
            m = metrics(params, run)
            results[name].append(m)
            if i in keep:
                voltages[name][i] = run.voltage
            if args.per_case:
                print(f"{case.label():28s} {name:8s} peak {m['peak'] * 1e3:8.3f} mm  settle "
                      f"{m['settle']:6.2f} s  IAE {m['iae'] * 1e3:8.3f} mm s  "
                      f"{'ESCAPED' if m['escaped'] else ''}")
    wall = time.perf_counter() - t0
    print(f"\n{len(cases)} cases (seed {args.seed}; {sum(c.kind == 'toward' for c in cases)} "
          f"toward, {sum(c.kind == 'away' for c in cases)} away, "
          f"{sum(c.kind == 'weight' for c in cases)} weight), plant W_net = {args.net_weight} N, "
          f"setpoint {H0 * 1e3:.1f} mm, model {origin}, design on {n_states} states, "
          f"constant voltage {v_hold:.3f} V; LQR K = {np.array2string(design.K, precision=3)}, "
          f"|z|max {design.spectral_radius:.4f}; {wall:.1f} s wall\n")
    _table(cases, results)
    if "mpc" in results and "pid" in results:
        _targets(results["mpc"], results["pid"])
    return results, voltages


def _table(cases: list[Case], results: dict[str, list[dict[str, float]]]) -> None:
    print("| disturbance | law | peak dev. median / max [mm] | settled in +/-0.1 mm | "
          "settling median / p90 [s] | IAE mean [mm s] | escapes |")
    print("|---|---|---|---|---|---|---|")
    for kind in ("toward", "away", "weight", "all"):
        idx = [i for i, c in enumerate(cases) if kind == "all" or c.kind == kind]
        for name, rows in results.items():
            rs = [rows[i] for i in idx]
            peak = np.array([r["peak"] for r in rs]) * 1e3
            settle = np.array([r["settle"] for r in rs])
            iae = np.array([r["iae"] for r in rs]) * 1e3
            ok = np.isfinite(settle)
            med, p90 = _quantile(settle, 0.5), _quantile(settle, 0.9)
            print(f"| {kind} | {name} | {np.median(peak):.3f} / {peak.max():.1f} | "
                  f"{ok.sum()}/{len(rs)} | {med:.2f} / {p90:.2f} | {iae.mean():.2f} | "
                  f"{sum(r['escaped'] for r in rs)} |")


def _optimum(args, params, model, cases: list[Case], keep: list[int],
             starts: list[dict[str, dict[int, np.ndarray]]]) -> list[CaseOptimum]:
    """The clairvoyant optimum of the cases in `keep`, started from every law's voltages
    (of every model) and the hold voltage, checked on the benchmark's own path."""
    v_hold = true_hold_voltage(params, H0)
    out = []
    for i in keep:
        case = cases[i]
        problem = OptimumProblem(params, case.external(), LIMITS, H0, T_DIST, DURATION,
                                 v_hold, reaction=args.optimum_reaction)
        seqs = {"hold": np.full(problem.n, v_hold)}
        for m, by_law in enumerate(starts):
            seqs.update({f"{law}@{m + 1}": v[i] for law, v in by_law.items()})
        res = solve_optimum(problem, seqs)
        check = metrics(params, _run(params, model, Replay(res.voltage, H0), case))["iae"]
        out.append(CaseOptimum(case.label(), case.kind, res, check))
        print(f"optimum {len(out)}/{len(keep)}: {case.label()}, IAE {res.iae * 1e3:.3f} mm s, "
              f"{res.seconds:.1f} s", file=sys.stderr, flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    params = PlantParams(net_weight=args.net_weight)
    cases = draw_cases(args.cases, np.random.default_rng(args.seed), args.net_weight)
    size = [abs(c.force) * (c.duration or 1.0) for c in cases]
    keep = pick_cases([c.kind for c in cases], size, args.optimum_cases)
    models = [_first_model(args, params)]
    if args.second_model:
        models.append(_second_model(args, params))
    compared = [_compare(args, params, m, origin, cases, keep) for m, origin in models]
    if keep:
        optima = _optimum(args, params, models[0][0], cases, keep, [v for _, v in compared])
        print(f"\nClairvoyant optimum (reaction {args.optimum_reaction} samples) of "
              f"{len(keep)} cases {keep}:\n")
        print_optimum(optima)
        for (_, origin), (results, _) in zip(models, compared, strict=True):
            print_ratios(f"IAE against the optimum, model {origin}:", optima,
                         {n: [rows[i]["iae"] for i in keep] for n, rows in results.items()})
    return 0


def _targets(mpc: list[dict[str, float]], pid: list[dict[str, float]]) -> None:
    """Issue 24's targets of the MPC against the PID on the same cases, PASS or MISS."""
    def col(rs: list[dict[str, float]], key: str) -> np.ndarray:
        return np.array([r[key] for r in rs])

    margin = MpcSettings.contact_margin
    below = [m["lowest"] < margin <= p["lowest"] for m, p in zip(mpc, pid, strict=True)]
    checks = [
        ("IAE mean <= 0.75 x PID's", col(mpc, "iae").mean(), 0.75 * col(pid, "iae").mean(),
         1e3, "mm s"),
        ("settling p90 <= PID's", _quantile(col(mpc, "settle"), 0.9),
         _quantile(col(pid, "settle"), 0.9), 1.0, "s"),
        ("peak deviation median <= PID's", float(np.median(col(mpc, "peak"))),
         float(np.median(col(pid, "peak"))), 1e3, "mm"),
        ("escapes = 0", float(sum(r["escaped"] for r in mpc)), 0.0, 1.0, ""),
        ("below the contact margin where PID is not = 0", float(sum(below)), 0.0, 1.0, ""),
    ]
    print("\nMPC targets (issue 24):")
    for name, value, limit, scale, unit in checks:
        verdict = "PASS" if value <= limit + 1e-12 else "MISS"
        print(f"  {verdict}  {name}: {value * scale:.3f} against {limit * scale:.3f} {unit}")


if __name__ == "__main__":
    sys.exit(main())
