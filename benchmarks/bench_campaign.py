"""Campaign throughput, batch size, scaling, engine overhead, memory and parity, as ratios
timed in one run.

Usage: ``python benchmarks/bench_campaign.py [--runs 256] [--seconds 40] [--mpc-runs 16]
[--big 0] [--shipped]``

The runs are the shipped closed-loop scenario cut to ``--seconds`` (pushes kept inside it),
with the net weight and the first push drawn, under LQR and under PID. Measured here, in
the same process and run (each figure a ratio of two timings of this run):

- ``one at a time``: runs called one after the other in this process (``run_batch(...,
  batched=False)``: ``simulate``'s cores, one run at a time): the reference;
- ``batched, B runs``: the same runs through the batched loop in this process, B runs
  stepped together; throughput per core against one at a time (target >= 10x for LQR and
  PID), and the B that maximises it;
- ``campaign 1 worker`` / ``2 workers``: the same runs through ``run_campaign`` (Dask,
  parts on disk, everything); overhead = campaign-1-worker cost per run / batched in this
  process at the engine's batch size (target <= 1.1), scaling = 2 workers / 1 worker runs
  per second (target >= 1.8);
- MPC: ``--mpc-runs`` runs one at a time against batched (a QP per run per step inside the
  batch; target >= 3x);
- ``--big N``: a campaign of N runs of ``--seconds`` on 2 workers: wall time (target 10,000
  runs of 40 s in <= 10 min) and the peak RSS of the campaign process (target < 1 GB) and of
  its workers;
- ``--shipped``: both shipped campaigns (``campaigns/*.yaml``) through the engine on 2
  workers, batched and one at a time: every figure of every run equal to 1e-9.

The machine is shared: ``uptime`` is printed first and last.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import subprocess
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "ros2_ws/src/evie_bringup/scenarios/closed_loop.yaml"
SHIPPED = sorted((ROOT / "ros2_ws/src/evie_bringup/campaigns").glob("*.yaml"))
SIZES = (16, 64, 128, 256, 512)


def _campaign(folder: Path, runs: int, seconds: float, mode: str) -> Path:
    base = yaml.safe_load(SCENARIO.read_text())
    base["duration"] = seconds
    base["pushes"] = [p for p in base["pushes"] if p["time"] + p["duration"] < seconds]
    base["setpoints"] = [s for s in base["setpoints"] if s["time"] < seconds]
    base["buoyancy_changes"] = [b for b in base["buoyancy_changes"] if b["time"] < seconds]
    base["model_file"] = "default"
    base["controller_mode"] = mode
    (folder / f"base_{mode}.yaml").write_text(yaml.safe_dump(base))
    draws = {"sim.net_weight": {"uniform": [0.30, 0.34]}}
    if base["pushes"]:
        draws["pushes[0].force"] = {"uniform": [-5.0, 2.0]}
    spec = {"name": f"bench_{mode}", "scenario": f"base_{mode}.yaml", "seed": 1, "runs": runs,
            "draws": draws}
    path = folder / f"bench_{mode}_{runs}_{seconds:g}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _direct(spec, n: int) -> float:
    """Seconds per run, one at a time."""
    from evie_bringup.campaigns.runner import run_batch

    return _timed(run_batch, spec, range(n), False) / n


def _batched(spec, n: int, size: int) -> tuple[float, int]:
    """Seconds per run, batched ``size`` at a time, and how many runs were stepped in the
    batch (the rest went alone: the measurement gate would hold one of their samples)."""
    from evie_bringup.campaigns.runner import run_batch

    t, stepped = 0.0, 0
    for i in range(0, n, size):
        t0 = time.perf_counter()
        rows = run_batch(spec, list(range(i, min(n, i + size))))
        t += time.perf_counter() - t0
        stepped += sum(str(r.get("path", "")).startswith("batch") for r in rows)
    return t / n, stepped


def _engine(path: Path, out: Path, workers: int, batched: bool = True):
    from evie_bringup.campaigns.engine import run_campaign
    from evie_bringup.campaigns.spec import load_campaign

    run = run_campaign(load_campaign(path), out, workers=workers, batched=batched)
    assert run.failed == 0, f"{run.failed} runs failed"
    return run


def _mark(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _laws(folder: Path, args) -> None:
    from evie_bringup.campaigns.runner import run_batch
    from evie_bringup.campaigns.spec import load_campaign

    for mode in ("lqr", "pid"):
        path = _campaign(folder, args.runs, args.seconds, mode)
        spec = load_campaign(path)
        run_batch(spec, [0])  # imports and the model file's first load
        run_batch(spec, [0], False)
        direct = _direct(spec, args.direct_runs)
        sizes = [s for s in SIZES if s <= args.runs]
        measured = {s: _batched(spec, args.runs, s) for s in sizes}
        per = {s: m[0] for s, m in measured.items()}
        best = min(per, key=per.get)
        print(f"\n### {mode.upper()}: {args.runs} closed loops of {args.seconds:g} s")
        print("| way | s/run | runs/s on one core | per core against one at a time | "
              "stepped in the batch |")
        print("|---|---|---|---|---|")
        print(f"| one at a time ({args.direct_runs} runs, reference) | {direct:.4f} | "
              f"{1 / direct:.2f} | 1.00x | |")
        for s in sizes:
            print(f"| batched, {s} runs at once | {per[s]:.4f} | {1 / per[s]:.2f} | "
                  f"{direct / per[s]:.2f}x | {measured[s][1]} of {args.runs} |")
        print(f"throughput per core against one at a time: {direct / per[best]:.2f}x at the "
              f"best batch size {best} (target >= 10x) {_mark(direct / per[best] >= 10)}")
        if mode != "lqr":
            continue
        one = _engine(path, folder / f"one_{mode}", 1)
        two = _engine(path, folder / f"two_{mode}", 2)
        size = min(256, args.runs)
        ref, _ = _batched(spec, args.runs, size)
        c1 = one.wall_time / args.runs
        print(f"campaign 1 worker: {c1:.4f} s/run; 2 workers: {two.wall_time / args.runs:.4f}"
              f" s/run")
        print(f"engine overhead (1 worker / batched in-process at {size} runs a task): "
              f"{c1 / ref:.3f} (target <= 1.1) {_mark(c1 / ref <= 1.1)}")
        print(f"scaling (2 workers / 1 worker runs per second): "
              f"{one.wall_time / two.wall_time:.2f} (target >= 1.8) "
              f"{_mark(one.wall_time / two.wall_time >= 1.8)}")


def _mpc(folder: Path, args) -> None:
    from evie_bringup.campaigns.runner import run_batch
    from evie_bringup.campaigns.spec import load_campaign

    spec = load_campaign(_campaign(folder, args.mpc_runs, args.seconds, "mpc"))
    run_batch(spec, [0])
    run_batch(spec, [0], False)
    direct = _direct(spec, args.mpc_runs)
    batched, _ = _batched(spec, args.mpc_runs, args.mpc_runs)
    print(f"\n### MPC: {args.mpc_runs} closed loops of {args.seconds:g} s")
    print(f"one at a time {direct:.4f} s/run, batched ({args.mpc_runs} at once) "
          f"{batched:.4f} s/run: {direct / batched:.2f}x per core (target >= 3x) "
          f"{_mark(direct / batched >= 3)}")


def _big(folder: Path, args) -> None:
    path = _campaign(folder, args.big, args.seconds, "lqr")
    t0 = time.perf_counter()
    run = _engine(path, folder / "big", 2)
    wall = time.perf_counter() - t0
    client = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    target = 600.0 * args.big / 10_000 * 40.0 / args.seconds
    print(f"\n### {args.big} runs of {args.seconds:g} s on 2 workers")
    print(f"wall {wall:.0f} s ({wall / 60:.1f} min; runs {run.wall_time:.0f} s after a "
          f"{run.warmup:.1f} s warm-up); {args.big / run.wall_time:.1f} runs/s; 10,000 "
          f"such runs: {10_000 * wall / args.big / 60:.1f} min (target <= 10 min) "
          f"{_mark(wall <= target)}")
    print(f"peak RSS: campaign process {client:.0f} MB (target < 1024 MB) "
          f"{_mark(client < 1024)}; the largest worker process {workers:.0f} MB")


def _shipped(folder: Path) -> None:
    from evie_bringup.campaigns.results import PartStore, read_table, write_table
    from evie_bringup.campaigns.spec import load_campaign

    print("\n### shipped campaigns: batched against one at a time (2 workers each)")
    for path in SHIPPED:
        spec = load_campaign(path)
        tables = []
        took = []
        for way, batched in (("b", True), ("s", False)):
            out = folder / f"{way}_{path.stem}"
            t0 = time.perf_counter()
            _engine(path, out, 2, batched=batched)
            took.append(time.perf_counter() - t0)
            write_table(spec, PartStore(out).rows(), out / "runs.parquet")
            tables.append(read_table(out / "runs.parquet"))
        worst, differ, paths = 0.0, 0, {}
        for ra, rb in zip(*tables, strict=True):
            way = ra["path"].split(":")[0]
            paths[way] = paths.get(way, 0) + 1
            for key, va in ra.items():
                vb = rb[key]
                if key == "path":
                    continue
                if isinstance(va, float) and isinstance(vb, float):
                    if math.isnan(va) and math.isnan(vb):
                        continue
                    d = abs(va - vb) / max(1.0, abs(vb))
                    worst = max(worst, d)
                    differ += d > 1e-9
                elif va != vb:
                    differ += 1
        print(f"{path.name}: {len(tables[0])} runs (paths {paths}); batched {took[0]:.0f} s, "
              f"one at a time {took[1]:.0f} s ({took[1] / took[0]:.1f}x); largest difference "
              f"{worst:.2e} (relative, absolute below 1); {differ} figures beyond 1e-9 "
              f"{_mark(differ == 0)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--direct-runs", type=int, default=12)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--mpc-runs", type=int, default=16)
    ap.add_argument("--big", type=int, default=0)
    ap.add_argument("--shipped", action="store_true")
    ap.add_argument("--skip-laws", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"load: {_uptime()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if not args.skip_laws:
            _laws(folder, args)
        if args.mpc_runs:
            _mpc(folder, args)
        if args.shipped:
            _shipped(folder)
        if args.big:
            _big(folder, args)
    print(f"\nload: {_uptime()}")


if __name__ == "__main__":
    main()
