"""The MPC's QP solver, chosen by measured speed: OSQP (warm-started) against DAQP and
quadprog on the QPs of one closed loop, timed in the same run.

Usage: ``python benchmarks/bench_mpc.py [--horizon 20] [--node-seconds 20] [--node-rounds 2]``

The QPs are those the MPC law (``evie_controller.mpc``, on the shipped default model) solves
through the closed-loop test scenario (a -5 N push toward the surface and a setpoint step:
the thrust and stand-off constraints become active), recorded step by step from an offline
run (``simulate``'s cores). Each solver then solves the same sequence: OSQP as the law runs it
(its matrices set up once, each step's linear term and bounds updated, warm-started from the
previous plan shifted), DAQP (dual active set) and quadprog (Goldfarb-Idnani) on the dense
matrices. Printed: time per solve (median, p99, max), failures, and the largest difference of
the first move (the thrust the law sends) from quadprog's, the exact active-set answer; then
the time of one control step of the node's law, LQR against MPC, on the default model; and
the controller node's CPU at 100 Hz in the realtime stack, MPC against LQR (target <= 2x).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

CLOSED_LOOP = """
name: loop
duration: 6.0
mode: lockstep
rate_hz: 100.0
seed: 5
model_file: default
controller_mode: mpc
controller: {{mpc.horizon: {horizon}, mpc.time_budget: 1.0}}
sim: {{net_weight: 0.315, initial_height: 0.003}}
observer: {{external_force_topic: /evie/truth}}
setpoints: [{{time: 0.0, height: 0.003}}, {{time: 4.0, height: 0.0025}}]
pushes: [{{time: 1.0, force: -5.0, duration: 0.1}}]
"""


def record_qps(horizon: int) -> tuple[list, object]:
    """(s0, lo, hi, warm, dd) of every solve of the law through the scenario (dd: the known
    external force's deviation, a measured disturbance), and a problem."""
    import evie_controller.mpc as mpc
    from evie_bringup.runners.offline import run_offline
    from evie_bringup.runners.scenario import load_scenario

    qps, problems = [], []
    solve = mpc.MpcProblem.solve

    def recording(self, s0, lo, hi, warm, dd=0.0):
        qps.append((s0.copy(), lo.copy(), hi.copy(), None if warm is None else warm.copy(),
                    dd))
        problems.append(self)
        return solve(self, s0, lo, hi, warm, dd)

    mpc.MpcProblem.solve = recording
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "loop.yaml"
            path.write_text(CLOSED_LOOP.format(horizon=horizon))
            run_offline(load_scenario(path), lambda *a: None, progress=False)
    finally:
        mpc.MpcProblem.solve = solve
    return qps, problems


def main() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--node-seconds", type=float, default=20.0,
                    help="[s] window of each controller-node CPU run (0: skip them)")
    ap.add_argument("--node-rounds", type=int, default=2, help="LQR/MPC pairs of node runs")
    args = ap.parse_args()
    import daqp
    import quadprog

    qps, problems = record_qps(args.horizon)
    problem = problems[0]
    H, A = problem.hessian, problem.constraints
    n = H.shape[0]
    results: dict[str, list[tuple[float, float | None]]] = {"osqp": [], "daqp": [],
                                                             "quadprog": []}
    for s0, lo, hi, warm, dd in qps:
        f = problem.linear_term(s0, dd)
        t0 = time.perf_counter()
        x = problem.solve(s0, lo, hi, warm, dd)
        results["osqp"].append((time.perf_counter() - t0, None if x is None else x[0]))
        big = 1e30
        t0 = time.perf_counter()
        xd, _, flag, _ = daqp.solve(H, f, A, np.minimum(hi, big), np.maximum(lo, -big),
                                    np.zeros(len(lo), dtype=np.int32))
        results["daqp"].append((time.perf_counter() - t0, xd[0] if flag == 1 else None))
        keep_hi, keep_lo = np.isfinite(hi), np.isfinite(lo)
        C = np.vstack([-A[keep_hi], A[keep_lo]]).T
        b = np.concatenate([-hi[keep_hi], lo[keep_lo]])
        t0 = time.perf_counter()
        try:
            xq = quadprog.solve_qp(H + 1e-12 * np.eye(n), -f, C, b)[0]
            results["quadprog"].append((time.perf_counter() - t0, xq[0]))
        except ValueError:
            results["quadprog"].append((time.perf_counter() - t0, None))
    exact = np.array([np.nan if m is None else m for _, m in results["quadprog"]])
    print(f"{len(qps)} QPs of the MPC (horizon {args.horizon}, {n} variables, "
          f"{A.shape[0]} constraint rows) from one closed loop")
    print("| solver | median [us] | p99 [us] | max [us] | failed | max |first move - "
          "quadprog's| [N] |")
    print("|---|---|---|---|---|---|")
    for name, rows in results.items():
        t = np.array([r[0] for r in rows]) * 1e6
        first = np.array([np.nan if r[1] is None else r[1] for r in rows])
        failed = int(np.isnan(first).sum())
        dev = np.nanmax(np.abs(first - exact)) if name != "quadprog" else 0.0
        print(f"| {name} | {np.median(t):.0f} | {np.percentile(t, 99):.0f} | {t.max():.0f} | "
              f"{failed} | {dev:.2e} |")
    return args


def law_steps(n: int = 3000) -> None:
    """Time per control step of the node's law, LQR against MPC, on the shipped default model
    (the whole 29-state dictionary plant) and the same seeded estimates near 3 mm."""
    from evie_controller.config import build_law, configure
    from evie_controller.parameters import resolve_values
    from evie_controller.plant import LiftedPlant
    from evie_model.model_file import load_model, resolve_model_path

    model = load_model(resolve_model_path("default"))
    plant = LiftedPlant.from_lifted(model)
    rng = np.random.default_rng(3)
    times = {}
    for mode in ("lqr", "mpc"):
        law = build_law(configure(resolve_values({"mode": mode}), model).config, plant)
        X0 = np.array(law.equilibrium.X[:4], dtype=float)
        dt = []
        for k in range(n):
            X = X0 + rng.normal(size=4) * [2e-4, 2e-3, 5e-3, 5e-3] * (1 + (k // 500) % 3)
            t0 = time.perf_counter()
            law.update(X)
            dt.append(time.perf_counter() - t0)
        times[mode] = np.array(dt) * 1e3
    print(f"\nlaw step on the default model ({n} steps): "
          + "; ".join(f"{m} mean {t.mean():.3f} ms, p99 {np.percentile(t, 99):.3f} ms"
                      for m, t in times.items())
          + f"; MPC/LQR mean {times['mpc'].mean() / times['lqr'].mean():.0f}x "
          f"(a solve's p99 target: 2 ms)")


def node_cpu(seconds: float, rounds: int) -> None:
    """The controller node's CPU at 100 Hz, LQR against MPC: the stack in realtime, one
    process per node (``bench_stack.measure_stack``), the controller process's utime + stime
    over the window; the modes alternate ``rounds`` times so that both see the same load."""
    import shutil

    from bench_stack import measure_stack

    from evie_model.model_file import resolve_model_path

    workdir = Path(tempfile.mkdtemp(prefix="bench_mpc_node_"))
    try:
        model = Path(resolve_model_path("default"))  # the shipped model, as law_steps
        cpu: dict[str, list[float]] = {"lqr": [], "mpc": []}
        for _ in range(rounds):
            for mode in cpu:
                m = measure_stack(100.0, "multi", "realtime", seconds, 2.0, model, workdir,
                                  controller_mode=mode)
                cpu[mode].append(m.cpu.get("controller", float("nan")))
                print(f"  {mode}: controller {cpu[mode][-1]:.1f} % of a core, "
                      f"{m.achieved:.1f} Hz achieved", flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    lqr, mpc = float(np.mean(cpu["lqr"])), float(np.mean(cpu["mpc"]))
    ratio = mpc / lqr
    print(f"\ncontroller node at 100 Hz ({rounds} x {seconds:g} s each, realtime, one process "
          f"per node): LQR {lqr:.1f} %, MPC {mpc:.1f} % of a core; MPC/LQR {ratio:.2f}x "
          f"(target <= 2x: {'PASS' if ratio <= 2.0 else 'MISS'})")


if __name__ == "__main__":
    args = main()
    law_steps()
    if args.node_seconds > 0:
        node_cpu(args.node_seconds, args.node_rounds)
