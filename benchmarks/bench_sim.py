"""Benchmark of the EVIE plant integrator: fixed-step RK4 against scipy's solve_ivp.

Two problems, both a 5 N, 0.1 s push toward the surface at 12 V sampled at 1 kHz:
1. one trajectory of 10 s (beta = 0.9): real-time factor of the scalar RK4 path;
2. a batch of 1,000 trajectories of 10 s (beta from 0.6 to 1.6, start heights spread):
   trajectory-steps per second of the numpy-broadcast RK4 path.
Each RK4 run is compared with scipy solve_ivp (RK45, the same right-hand side as a fast
Python closure) at the loosest tolerance whose error is no larger than RK4's, error measured
against DOP853 at rtol 1e-12 on the 1 kHz grid.
3. ``simulate`` (the ROS-free cores, the fast path for identification data) on the shipped
   excitation and closed-loop scenarios, against the lockstep stack in one process, both
   timed in this run; real-time factors and their ratio.
Run: python benchmarks/bench_sim.py [--scenario-seconds S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.integrate import simulate, simulate_batch

T12 = 2.43e-3 * 144.0
DT, DURATION, PUSH = 1e-3, 10.0, (1.0, 0.1, -5.0)


def push_force() -> ExternalForce:
    f = ExternalForce()
    f.add_push(*PUSH)
    return f


def solve_ivp_run(params: PlantParams, x0, t, method, rtol, atol):
    """solve_ivp on the same plant, integrated piecewise across the push edges."""
    acc = Plant(params).scalar_accel()
    vsq = 144.0
    edges = [t[0], PUSH[0], PUSH[0] + PUSH[1], t[-1]]
    out = np.empty((2, t.size))
    x = np.asarray(x0, dtype=float)
    for a, b, fe in zip(edges[:-1], edges[1:], (0.0, PUSH[2], 0.0), strict=True):
        mask = (t >= a) & (t <= b)
        sol = solve_ivp(lambda _t, y, fe=fe: (y[1], acc(y[0], y[1], vsq, fe)), (a, b), x,
                        method=method, t_eval=t[mask], rtol=rtol, atol=atol)
        out[:, mask] = sol.y
        x = sol.y[:, -1]
    return out


def matched_solve_ivp(params, x0, t, ref, target):
    """Loosest RK45 tolerance with error <= target; returns (rtol, error, seconds)."""
    best = None
    for rtol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        t0 = time.perf_counter()
        y = solve_ivp_run(params, x0, t, "RK45", rtol, rtol * 1e-3)
        sec = time.perf_counter() - t0
        err = float(np.max(np.abs(y[0] - ref[0])))
        best = (rtol, err, sec)
        if err <= target:
            break
    return best


def bench_single() -> list[tuple[str, str, str, str]]:
    p = PlantParams(net_weight=0.9 * T12)
    x0 = [2.6983e-3, 0.0]
    plant = Plant(p)
    t = np.arange(int(round(DURATION / DT)) + 1) * DT
    ref = solve_ivp_run(p, x0, t, "DOP853", 1e-12, 1e-15)
    rows = []
    for sub in (1, 2):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            res = simulate(plant, x0, t, 12.0, push_force(), substeps=sub)
            times.append(time.perf_counter() - t0)
        sec = min(times)
        err = float(np.max(np.abs(res.height - ref[0])))
        rows.append((f"RK4 scalar, {sub} sub-step(s)", f"{err:.2e}", f"{sec:.4f}",
                     f"{DURATION / sec:.0f}x real time"))
        if sub == 1:
            target = err
    rtol, err, sec = matched_solve_ivp(p, x0, t, ref, target)
    rows.append((f"solve_ivp RK45 rtol={rtol:.0e}", f"{err:.2e}", f"{sec:.4f}",
                 f"{DURATION / sec:.0f}x real time"))
    return rows


def bench_batch(n: int, n_check: int) -> list[tuple[str, str, str, str]]:
    rng = np.random.default_rng(0)
    betas = rng.uniform(0.6, 1.6, n)
    params = [PlantParams(net_weight=b * T12) for b in betas]
    h0 = rng.uniform(1.5e-3, 4e-3, n)
    x0 = np.stack([h0, np.zeros(n)])
    t = np.arange(int(round(DURATION / DT)) + 1) * DT
    steps = n * (t.size - 1)
    t0 = time.perf_counter()
    res = simulate_batch(params, x0, t, 12.0, push_force(), substeps=1)
    sec = time.perf_counter() - t0
    idx = np.linspace(0, n - 1, n_check).astype(int)
    refs = {i: solve_ivp_run(params[i], x0[:, i], t, "DOP853", 1e-12, 1e-15) for i in idx}
    err = max(float(np.max(np.abs(res.height[:, i] - refs[i][0]))) for i in idx)
    rows = [(f"RK4 batch of {n} (numpy)", f"{err:.2e}", f"{sec:.2f}",
             f"{steps / sec:.3g} traj-steps/s")]
    # solve_ivp one trajectory at a time at the matched tolerance, timed on the checked ones
    total, worst, rtol_used = 0.0, 0.0, 0.0
    for i in idx:
        rtol, e, s = matched_solve_ivp(params[i], x0[:, i], t, refs[i], err)
        total, worst, rtol_used = total + s, max(worst, e), max(rtol_used, rtol)
    per = total / idx.size
    rows.append((f"solve_ivp RK45 (<= rtol {rtol_used:.0e}), x{n} est.", f"{worst:.2e}",
                 f"{per * n:.1f}", f"{(t.size - 1) / per:.3g} traj-steps/s"))
    return rows


def bench_scenarios(seconds: float) -> list[tuple[str, str, str, str]]:
    """simulate and the lockstep stack on the shipped scenarios, cut to ``seconds``."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from ament_index_python.packages import get_package_share_directory

    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag
    from evie_bringup.runners.stack import run

    share = Path(get_package_share_directory("evie_bringup")) / "scenarios"
    rows = []
    for name in ("excitation", "closed_loop"):
        sc = load_scenario(share / f"{name}.yaml")
        sc = dataclasses.replace(
            sc, duration=min(seconds, sc.duration),
            pushes=tuple(p for p in sc.pushes if p.time < seconds),
            setpoints=tuple(p for p in sc.setpoints if p.time < seconds),
            buoyancy_changes=tuple(b for b in sc.buoyancy_changes if b.time < seconds))
        with tempfile.TemporaryDirectory() as tmp:
            offline = simulate_to_bag(sc, Path(tmp) / "offline.mcap", progress=False)
            stack = run(sc, Path(tmp), process="single", progress=False)
        ratio = offline.real_time_factor / stack.real_time_factor
        rows.append((f"simulate {name} ({sc.duration:g} s)", "same truth as the stack",
                     f"{offline.wall_time:.2f}", f"{offline.real_time_factor:.1f}x real time"))
        rows.append((f"stack lockstep {name} (same run)", "", f"{stack.wall_time:.2f}",
                     f"{stack.real_time_factor:.1f}x real time (simulate {ratio:.1f}x "
                     f"faster)"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000, help="trajectories in the batch")
    ap.add_argument("--check", type=int, default=4, help="batch members checked by solve_ivp")
    ap.add_argument("--scenario-seconds", type=float, default=60.0,
                    help="sim time of the simulate / stack comparison [s]")
    args = ap.parse_args()
    print("EVIE plant: 10 s at 1 kHz output, 5 N / 0.1 s push at 12 V; error = max |h - h_ref| "
          "vs DOP853 rtol 1e-12 [m]")
    header = ("method", "max error [m]", "wall [s]", "speed")
    rows = (bench_single() + bench_batch(args.batch, args.check)
            + bench_scenarios(args.scenario_seconds))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    for r in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
    print("targets: single >= 200x real time; 1,000 x 10 s batch < 10 s")


if __name__ == "__main__":
    main()
