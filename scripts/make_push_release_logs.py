"""Ten short push-and-release experiments as rig logs: the many-short-records example.

A rig that cannot run a long excitation records many short experiments instead, as the
paper's did: the robot riding its film at one pump level, pushed to the surface and
released, then pushed away (``evie_sim_node.open_loop.push_and_release``). Each is
simulated for 6 s by ``simulate``'s ROS-free cores and written as a rig log (height as the
simulated sensor measured it, in mm; no velocity; the commanded voltage and the forces), one
CSV file per experiment, for ``import`` and then one ``identify`` call over all the bags
(docs/identify.md).

Run: python scripts/make_push_release_logs.py DIR [--count 10] [--seed 110]
(after scripts/setup.sh; source scripts/env.sh)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

DURATION = 6.0  # [s] of each experiment
HEADER = """\
# Push-and-release experiment {i} of {n} (scripts/make_push_release_logs.py, seed {seed}):
# pump held at {level:.2f} V, pushed {f1:+.2f} N for {d1:.0f} ms at 1 s and {f2:+.2f} N for
# {d2:.0f} ms at 3.5 s; height as the simulated sensor measured it (0.05 mm noise).
"""


def experiment_scenario(i: int, level: float, ext, seed: int) -> dict:
    """The scenario (the stack's format) of experiment ``i``: an excitation run at one level."""
    return {"name": f"push_release_{i:02d}", "duration": DURATION, "mode": "lockstep",
            "rate_hz": 100.0, "seed": seed + i, "controller_mode": "excitation",
            "excitation": {"voltage": [level, level], "hold": [0.4, 2.5], "dither": 0.15,
                           "seed": seed + 100 + i},
            "sim": {"net_weight": 0.315, "initial_height": 0.0027},
            "pushes": [{"time": p.start, "force": p.force, "duration": p.duration}
                       for p in ext.pushes]}


def write_logs(folder: Path, count: int = 10, seed: int = 110) -> list[Path]:
    """Simulate ``count`` experiments and write their rig logs into ``folder``."""
    from evie_bag import read_arrays
    from evie_bringup.bag_tools.rig_log import rig_log_columns, write_rig_log
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag
    from evie_sim_node.open_loop import push_and_release

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    runs = push_and_release(count, np.random.default_rng(seed))
    with tempfile.TemporaryDirectory() as tmp:
        for i, (level, ext) in enumerate(runs, start=1):
            doc = experiment_scenario(i, level, ext, seed)
            spec = Path(tmp) / f"{doc['name']}.yaml"
            spec.write_text(yaml.safe_dump(doc, sort_keys=False))
            bag = Path(tmp) / f"{doc['name']}.mcap"
            simulate_to_bag(load_scenario(spec), bag, progress=False)
            arrays = read_arrays(bag, ["/evie/truth", "/evie/state", "/evie/pump_cmd"])
            truth, state, pump = (arrays[t] for t in ("/evie/truth", "/evie/state",
                                                       "/evie/pump_cmd"))
            cols = rig_log_columns(truth.fields, truth.stamp_ns, pump["voltage"],
                                   pump.stamp_ns)
            (p1, p2) = ext.pushes
            header = HEADER.format(i=i, n=count, seed=seed, level=level, f1=p1.force,
                                   d1=1e3 * p1.duration, f2=p2.force, d2=1e3 * p2.duration)
            path = folder / f"{doc['name']}.csv"
            write_rig_log(path, cols, state["height"], header=header)
            paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="where the CSV files go")
    ap.add_argument("--count", type=int, default=10, help="experiments (10)")
    ap.add_argument("--seed", type=int, default=110, help="seed of the draws (110)")
    args = ap.parse_args(argv)
    paths = write_logs(args.folder, args.count, args.seed)
    print(f"wrote {len(paths)} rig logs of {DURATION:g} s to {args.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
