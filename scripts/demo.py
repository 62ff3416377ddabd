"""`make demo`: the whole EVIE pipeline on this machine, from nothing to a report.

1. excitation run of the simulator (open-loop pump steps, pushes), recorded to MCAP;
2. N4SID identification of the lifted model from that bag;
3. closed-loop run (observer + LQR controller on the new model) with pushes, setpoint steps
   and a buoyancy change, recorded;
4. report of the closed-loop bag (plots and a markdown summary), with the paper's lifted form
   run over the same samples beside the shipped dictionary form;
5. the same closed loop under the PID and the MPC, beside the LQR's (a table and
   ``report/laws.png``).

It ends by printing where the bags, the model and the report are, and a short table.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from ament_index_python.packages import get_package_share_directory

from evie_bringup.analysis.laws import compare_laws
from evie_bringup.analysis.report import write_report
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run
from evie_estimator.identification.cli import main as identify_main


def _step(number: int, text: str) -> None:
    print(f"\n== {number}/5 {text}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output-dir", default="out/demo", help="where everything goes")
    args = parser.parse_args(argv)
    out = Path(args.output_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scenarios = Path(get_package_share_directory("evie_bringup")) / "scenarios"
    start = time.monotonic()

    _step(1, "excitation run (open-loop pump steps and pushes, lockstep sim)")
    excitation = run(load_scenario(scenarios / "excitation.yaml"), out)
    print(f"   {excitation.sim_time:.0f} s simulated in {excitation.wall_time:.1f} s -> "
          f"{excitation.bag}")

    _step(2, "identification of the dictionary-lifted model (and the paper's lifted form)")
    model = out / "model.yaml"
    code = identify_main([str(excitation.bag), "-o", str(model)])
    if code != 0:
        print("demo: identification failed", file=sys.stderr)
        return code

    _step(3, "closed-loop run on the identified model (pushes, setpoint steps, buoyancy)")
    closed = dataclasses.replace(load_scenario(scenarios / "closed_loop.yaml"),
                                 model_file=str(model))
    loop = run(closed, out)
    print(f"   {loop.sim_time:.0f} s simulated in {loop.wall_time:.1f} s -> {loop.bag}")

    _step(4, "report (the paper's form replayed over the same samples, beside the run's)")
    paper = {"model_file": str(model), "form": "paper", **closed.observer}
    metrics, paths = write_report(loop.bag, out / "report", compare={"paper form": paper})

    _step(5, "the same closed loop under the PID and the MPC (the controller node's modes)")
    bags = {"lqr": loop.bag}
    for mode in ("pid", "mpc"):
        other = run(dataclasses.replace(closed, name=f"closed_loop_{mode}",
                                        controller_mode=mode), out)
        print(f"   {mode}: {other.sim_time:.0f} s simulated in {other.wall_time:.1f} s -> "
              f"{other.bag}")
        bags[mode] = other.bag
    laws, laws_png = compare_laws(bags, out / "report")
    print(f"\nEVIE demo finished in {time.monotonic() - start:.0f} s")
    print(f"  excitation bag   {excitation.bag}")
    print(f"  identified model {model}")
    print(f"  closed-loop bag  {loop.bag}")
    print(f"  report           {out / 'report' / 'summary.md'}")
    print(f"  laws compared    {laws_png}")
    print()
    print(metrics.table())
    print()
    print(laws)
    return 0


if __name__ == "__main__":
    sys.exit(main())
