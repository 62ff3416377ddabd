"""Campaign throughput, scaling, engine overhead and memory, as ratios timed in one run.

Usage: ``python benchmarks/bench_campaign.py [--runs 40] [--seconds 40] [--memory-runs 0]``

The runs are the shipped closed-loop scenario cut to ``--seconds`` (pushes kept inside it),
with the net weight and the first push drawn. Measured here, in the same process and run:

- ``direct``: the runs called one at a time in this process (``runner.run_batch``, the
  ROS-free cores ``simulate`` uses): the reference, runs per second of one core;
- ``campaign 1 worker`` and ``campaign 2 workers``: the same runs through ``run_campaign``
  on a LocalCluster of 1 and 2 worker processes (tasks, parts on disk, everything);
- ratios: overhead = direct / campaign-1-worker cost per run (target <= 1.1), scaling =
  2 workers / 1 worker runs per second (target >= 1.8 on 2 cores), and the throughput per core
  against ``direct`` (target >= 10x: needs runs stepped as arrays, see the README);
- ``--memory-runs N``: peak RSS of this process (the client) through a campaign of N short
  (1 s) runs on 2 workers: results stream to disk, so it must not grow with N (target < 500 MB
  for 10,000).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import yaml

SCENARIO = Path(__file__).resolve().parents[1] / "ros2_ws/src/evie_bringup/scenarios" / \
    "closed_loop.yaml"


def _campaign(folder: Path, runs: int, seconds: float) -> Path:
    base = yaml.safe_load(SCENARIO.read_text())
    base["duration"] = seconds
    base["pushes"] = [p for p in base["pushes"] if p["time"] + p["duration"] < seconds]
    base["setpoints"] = [s for s in base["setpoints"] if s["time"] < seconds]
    base["buoyancy_changes"] = [b for b in base["buoyancy_changes"] if b["time"] < seconds]
    base["model_file"] = "default"
    (folder / "base.yaml").write_text(yaml.safe_dump(base))
    draws = {"sim.net_weight": {"uniform": [0.30, 0.34]}}
    if base["pushes"]:
        draws["pushes[0].force"] = {"uniform": [-5.0, 2.0]}
    spec = {"name": "bench", "scenario": "base.yaml", "seed": 1, "runs": runs,
            "draws": draws}
    path = folder / f"bench_{runs}_{seconds:g}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _timed_campaign(path: Path, out: Path, workers: int) -> float:
    from evie_bringup.campaigns.engine import run_campaign
    from evie_bringup.campaigns.spec import load_campaign

    run = run_campaign(load_campaign(path), out, workers=workers)
    assert run.failed == 0
    return run.wall_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--memory-runs", type=int, default=0)
    args = ap.parse_args()
    from evie_bringup.campaigns.runner import run_batch
    from evie_bringup.campaigns.spec import load_campaign

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = _campaign(folder, args.runs, args.seconds)
        spec = load_campaign(path)
        run_batch(spec, [0])  # imports and the model file's first load
        t0 = time.perf_counter()
        run_batch(spec, range(spec.n_runs))
        direct = time.perf_counter() - t0
        one = _timed_campaign(path, folder / "one", 1)
        two = _timed_campaign(path, folder / "two", 2)
        n = spec.n_runs
        print(f"{n} closed loops of {args.seconds:g} s")
        print("| way | wall [s] | runs/s | s/run |")
        print("|---|---|---|---|")
        for name, wall in (("direct, one at a time (reference)", direct),
                           ("campaign, 1 worker", one), ("campaign, 2 workers", two)):
            print(f"| {name} | {wall:.2f} | {n / wall:.2f} | {wall / n:.3f} |")
        print(f"engine overhead (1 worker / direct cost per run): {one / direct:.3f} "
              f"(target <= 1.1)")
        print(f"scaling (2 workers / 1 worker runs per second): {one / two:.2f} "
              f"(target >= 1.8)")
        print(f"throughput per core against one at a time: {direct / one:.2f}x "
              f"(target >= 10x)")
        per_run = two / n
        print(f"10,000 such runs: {10_000 * per_run / 60:.1f} min on this machine's 2 workers;"
              f" on a cluster of N cores about {10_000 * direct / n / 60:.0f}/N min")
        if args.memory_runs:
            mpath = _campaign(folder, args.memory_runs, 1.0)
            t0 = time.perf_counter()
            _timed_campaign(mpath, folder / "memory", 2)
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"memory: {args.memory_runs} runs of 1 s in {time.perf_counter() - t0:.0f} s,"
                  f" peak RSS of the campaign process {rss:.0f} MB (target < 500 MB)")


if __name__ == "__main__":
    main()
