"""``ros2 run evie_bringup campaign CAMPAIGN.yaml -o DIR``: many closed-loop runs on Dask.

Writes ``DIR/runs.parquet`` (one row per run, units in the column metadata),
``DIR/summary.md``, ``DIR/plots/``, the worst runs as single scenarios in ``DIR/scenarios/``
(each with the ``simulate`` command that replays it) and, with ``--keep-bags``, their bags in
``DIR/bags/``. ``DIR/parts/`` holds the batches as they finish: ``--resume`` goes on from
them after Ctrl-C, a SIGKILL or a lost worker.
"""

from __future__ import annotations

import sys
from pathlib import Path

from evie_bringup.bag_tools.cli_common import OneLineParser, ProgressLine
from evie_bringup.errors import BringupError

__all__ = ["main"]

KEEP_BAGS = ("failed", "all", "none")


def _parser() -> OneLineParser:
    p = OneLineParser(prog="campaign", description=__doc__.split("\n\n")[0].strip("`"))
    p.add_argument("campaign", type=Path, help="campaign file (YAML; format: evie_bringup."
                   "campaigns.spec, examples in the package's campaigns/)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    p.add_argument("--scheduler", help="an existing Dask scheduler, tcp://HOST:8786 (default:"
                   " a LocalCluster of this machine's cores)")
    p.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one "
                   "per core)")
    p.add_argument("--batch-size", type=int, help="runs per Dask task (default: from the "
                   "measured cost of a run, 100 ms or more: batched, an even share per worker "
                   "of at most 512 runs stepped together)")
    p.add_argument("--one-at-a-time", action="store_true", help="run every run alone "
                   "through simulate's cores, as before the batched loop (the runs' figures "
                   "are the same; the rows' path says which ran them)")
    p.add_argument("--resume", action="store_true", help="go on with the campaign in DIR: "
                   "run only what is missing")
    p.add_argument("--keep-bags", choices=KEEP_BAGS, default="failed", help="write the bags "
                   "of the failed runs (contact, escape or error; default), of all, or none")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def _finish(spec, out: Path, run, keep_bags: str) -> str:
    """The table, the worst runs' scenarios, the bags, the summary and the plots."""
    from evie_bringup.campaigns.results import PartStore, write_table
    from evie_bringup.campaigns.summary import (
        worst_runs,
        write_plots,
        write_scenario,
        write_summary,
    )

    rows = PartStore(out).rows()
    if len(rows) != spec.n_runs or [r["run"] for r in rows] != list(range(spec.n_runs)):
        raise BringupError(f"{out}: {len(rows)} rows for {spec.n_runs} runs (parts damaged?)")
    write_table(spec, rows, out / "runs.parquet")
    failed = [r for r in rows if r["outcome"] != "ok"]
    replay = {r["run"]: write_scenario(spec, r["run"], out / "scenarios")
              for r in {r["run"]: r for r in worst_runs(rows) + failed}.values()}
    bags = {"failed": [r["run"] for r in failed], "all": [r["run"] for r in rows],
            "none": []}[keep_bags]
    _write_bags(spec, bags, out / "bags")
    timing = (f"{run.ran} runs this call in {run.wall_time:.1f} s on {run.workers} workers "
              f"({run.rate:.2f} runs/s, after a {run.warmup:.1f} s warm-up)" if run.ran
              else "every run was on disk already")
    write_summary(spec, rows, out, timing=timing, replay=replay)
    write_plots(spec, rows, out)
    n_fail = sum(r["outcome"] != "ok" for r in rows)
    return f"{spec.n_runs} runs, {n_fail} failed (contact, escape or error); {timing}"


def _write_bags(spec, runs: list[int], folder: Path) -> None:
    """The bags of ``runs`` (simulate's, one per run); a run that cannot run has none."""
    from evie_bringup.campaigns.runner import scenario_of
    from evie_bringup.runners.simulate import simulate_to_bag

    for index in runs:
        path = folder / f"run-{index:07d}.mcap"
        if path.exists():
            continue
        folder.mkdir(parents=True, exist_ok=True)
        try:
            simulate_to_bag(scenario_of(spec, index), path, progress=False)
        except BringupError:
            continue


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from evie_bringup.campaigns.engine import run_campaign
    from evie_bringup.campaigns.spec import load_campaign

    line = ProgressLine(enabled=not args.quiet)
    try:
        spec = load_campaign(args.campaign)
        run = run_campaign(spec, args.output, scheduler=args.scheduler, workers=args.workers,
                           batch_size=args.batch_size, resume=args.resume,
                           batched=not args.one_at_a_time,
                           progress=lambda d, n, f, r: line.show(
                               f"{d}/{n} runs, {f} failed to run, {r:.2f} runs/s"))
        line.done()
        print(_finish(spec, args.output, run, args.keep_bags))
    except BringupError as exc:
        print(f"campaign: {exc}".splitlines()[0], file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ncampaign: interrupted; the finished batches are in "
              f"{args.output / 'parts'}: go on with --resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
