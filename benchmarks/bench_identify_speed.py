"""How long ``identify`` takes as a user runs it: the installed command, no environment variables.

Two bags: the shipped 360 s excitation (``simulate scenarios/excitation.yaml``, as
docs/pipeline.md makes it) and a 40 s user-style excitation (``bench_identify``'s case A: 8
to 12 V, pushes every 4 s). Each is identified by the workspace's installed ``identify`` in a
child process whose environment has no BLAS thread variable (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS,
MKL_NUM_THREADS unset), timed on the wall clock with its CPU time and peak resident memory
(``os.wait4``). With ``--reference DIR`` (another checkout with its own ``scripts/env.sh`` and
install, e.g. the main branch), its ``identify`` runs on the same bags alternately with this
one, so both see the same load; the ratios are this / reference.

Targets (issue 32): at most 5 s on the wall for either bag, and memory as before (peak RSS at
most 1.1x the reference's). Timings on a shared machine move with its load, printed beside
them (the 1-minute load average at each run).

Run: python benchmarks/bench_identify_speed.py [--reference /work/main] [--repeats 3]
     [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXCITATION = ROOT / "ros2_ws" / "src" / "evie_bringup" / "scenarios" / "excitation.yaml"
BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
TARGET_WALL = 5.0     # [s]
TARGET_MEMORY = 1.1   # peak RSS against the reference's


@dataclass
class Run:
    wall: float       # [s]
    cpu: float        # [s] user + system
    rss_mb: float     # [MiB] peak resident set
    load: float       # 1-minute load average when it started
    code: int


_ENVIRONMENTS: dict[Path, dict[str, str]] = {}


def user_env(checkout: Path) -> dict[str, str]:
    """The environment of a shell that sourced ``checkout``'s env.sh, without any BLAS
    thread setting (taken once: sourcing runs processes of its own, which must not count
    in the timed run's figures)."""
    if checkout not in _ENVIRONMENTS:
        clean = {k: v for k, v in os.environ.items() if k not in BLAS_VARIABLES}
        script = f"source {shlex.quote(str(checkout / 'scripts' / 'env.sh'))} && env -0"
        out = subprocess.run(["bash", "-c", script], env=clean, capture_output=True,
                             check=True).stdout.decode()
        env = dict(item.split("=", 1) for item in out.split("\0") if "=" in item)
        _ENVIRONMENTS[checkout] = {k: v for k, v in env.items() if k not in BLAS_VARIABLES}
    return _ENVIRONMENTS[checkout]


def shell_run(checkout: Path, command: str) -> Run:
    """``command`` (split as a shell would) in ``checkout``'s environment; timed with its
    CPU time and peak memory (``os.wait4``: this process and what it ran, nothing else)."""
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(shlex.split(command), env=user_env(checkout),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode not in (0, 2):
        raise RuntimeError(f"{command}: exit {proc.returncode}: {err.strip()[-400:]}")
    return Run(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, load,
               proc.returncode)


def identify_command(checkout: Path, bag: Path, out: Path) -> str:
    exe = checkout / "ros2_ws" / "install" / "evie_estimator" / "lib" / "evie_estimator" / \
        "identify"
    return f"{shlex.quote(str(exe))} {shlex.quote(str(bag))} -o {shlex.quote(str(out))}"


def make_bags(out: Path) -> dict[str, Path]:
    """The two bags (kept in ``out`` and reused when there)."""
    bags = {"360 s (shipped excitation)": out / "excitation.mcap",
            "40 s (user excitation A)": out / "data" / "a40.mcap"}
    if not bags["360 s (shipped excitation)"].exists():
        simulate = ROOT / "ros2_ws" / "install" / "evie_bringup" / "lib" / "evie_bringup" / \
            "simulate"
        shell_run(ROOT, f"{simulate} {EXCITATION} -o {out} --quiet")
    if not bags["40 s (user excitation A)"].exists():
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import bench_identify

        (a40,) = [d for d in bench_identify.datasets() if d.key == "a40"]
        bench_identify.make_dataset(a40, out)
    return bags


def summary(runs: list[Run]) -> tuple[float, float, float, float]:
    """Median wall, median CPU, largest RSS, mean load."""
    return (statistics.median(r.wall for r in runs), statistics.median(r.cpu for r in runs),
            max(r.rss_mb for r in runs), statistics.fmean(r.load for r in runs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", type=Path, default=None,
                    help="another checkout (with scripts/env.sh and its install) to compare")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="folder for the bags (reused)")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_identify_speed-"))
    out.mkdir(parents=True, exist_ok=True)
    bags = make_bags(out)
    sides = {"this": ROOT}
    if args.reference is not None:
        sides["reference"] = args.reference.resolve()
    runs: dict[tuple[str, str], list[Run]] = {}
    for _ in range(max(1, args.repeats)):
        for case, bag in bags.items():
            for side, checkout in sides.items():  # alternately: both see the same load
                model = out / f"model_{side}.yaml"
                runs.setdefault((case, side), []).append(
                    shell_run(checkout, identify_command(checkout, bag, model)))
    print(f"identify as a user runs it (no BLAS variables), {args.repeats} runs each, "
          f"{os.cpu_count()} cores; median wall and CPU, largest peak RSS")
    print("| bag | side | wall [s] | CPU [s] | peak RSS [MiB] | load | exit |")
    print("|---|---|---|---|---|---|---|")
    for (case, side), rs in runs.items():
        wall, cpu, rss, load = summary(rs)
        print(f"| {case} | {side} | {wall:.2f} | {cpu:.2f} | {rss:.0f} | {load:.1f} | "
              f"{rs[0].code} |")
    print()
    print("| target | measured | verdict |")
    print("|---|---|---|")
    for case in bags:
        wall, cpu, rss, _ = summary(runs[(case, "this")])
        ok = "PASS" if wall <= TARGET_WALL else "MISS"
        print(f"| {case}: identify <= {TARGET_WALL:g} s | {wall:.2f} s wall ({cpu:.2f} s CPU) "
              f"| {ok} |")
        if "reference" in sides:
            rwall, rcpu, rrss, _ = summary(runs[(case, "reference")])
            print(f"| {case}: against the reference | wall {wall / rwall:.2f}x, CPU "
                  f"{cpu / rcpu:.2f}x ({rwall:.2f} s, {rcpu:.2f} s) | |")
            okm = "PASS" if rss <= TARGET_MEMORY * rrss else "MISS"
            print(f"| {case}: peak RSS <= {TARGET_MEMORY:g}x the reference's | {rss:.0f} "
                  f"against {rrss:.0f} MiB ({rss / rrss:.2f}x) | {okm} |")
    print(f"\nbags in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
