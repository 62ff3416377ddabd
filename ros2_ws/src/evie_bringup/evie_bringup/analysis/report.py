"""Reports of recorded runs: the plots a researcher expects and a markdown summary of metrics.

``ros2 run evie_bringup report BAG.mcap -o DIR`` writes ``DIR/overview.png`` (height, velocity,
pump voltage and disturbance on one time axis, the gap sensor's faults marked), ``DIR/forces.png``
(Fg and Fd, estimated against true, as in the paper's Figs. 14-15, with the estimates' +-2
sigma bands and the spans the online model check flagged MISMATCH) and ``DIR/summary.md``
(with the samples of each sensor fault /evie/truth records). It reads the bag with evie_bag and
needs no running ROS graph.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from evie_bringup.analysis.metrics import (
    ESTIMATE,
    PUMP,
    STATE,
    TRUTH,
    RunMetrics,
    run_metrics,
)
from evie_model.status import Status
from evie_ros_common.robot import ESCAPE_HEIGHT

__all__ = ["main", "write_report"]

def _plot(arrays, out_dir: Path, compare: Mapping[str, Any] | None = None) -> list[Path]:
    """Write the overview and the forces figures into ``out_dir``; their paths."""
    import matplotlib

    matplotlib.use("Agg")

    origin = arrays.start_ns or 0
    series = {topic: (a, a.time(origin_ns=origin)) for topic, a in arrays.items() if len(a)}

    def line(ax, topic, field, scale=1.0, **kw):
        if topic in series and field in series[topic][0]:
            a, t = series[topic]
            y = a[field] * scale
            ax.plot(t, np.where(np.isfinite(y), y, np.nan), **kw)  # no echo: +inf, a gap

    def faults(ax):
        """The true height at the samples of each gap-sensor fault, as marks."""
        from evie_sim_node.sensor_faults import FAULT_NAMES

        if TRUTH not in series or "sensor_fault" not in series[TRUTH][0]:
            return
        a, t = series[TRUTH]
        bits = a["sensor_fault"].astype(np.int64)
        for bit, name in FAULT_NAMES.items():
            sel = (bits & bit) > 0
            if not sel.any():
                continue
            if name == "bias":  # a state from then on, not an event: where it starts
                ax.axvline(t[sel][0], color="0.3", lw=0.8, ls="-.", label="sensor: bias step")
            else:
                ax.plot(t[sel], a["height"][sel] * 1e3, ls="", marker="|", ms=4,
                        label=f"sensor: {name}")

    est = series.get(ESTIMATE)
    return [_overview(line, arrays.path, out_dir / "overview.png", faults),
            _forces(line, origin, compare, out_dir / "forces.png", est)]


def _overview(line: Callable[..., None], bag: str, path: Path,
              faults: Callable[[Any], None]) -> Path:
    """Height (and the gap sensor's faults), velocity, pump voltage and disturbance on one
    time axis, saved to ``path``."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    ax = axes[0]
    line(ax, STATE, "height", 1e3, color="0.6", lw=0.6, label="measured")
    line(ax, TRUTH, "height", 1e3, color="k", lw=1.2, label="true")
    line(ax, ESTIMATE, "height", 1e3, color="tab:blue", lw=0.9, ls="--", label="estimated")
    line(ax, PUMP, "height_setpoint", 1e3, color="tab:red", lw=1.0, ls=":", label="setpoint")
    faults(ax)
    ax.set_ylabel("height [mm]")
    ax = axes[1]
    line(ax, STATE, "velocity", 1e3, color="0.6", lw=0.6, label="measured")
    line(ax, TRUTH, "velocity", 1e3, color="k", lw=1.2, label="true")
    line(ax, ESTIMATE, "velocity", 1e3, color="tab:blue", lw=0.9, ls="--", label="estimated")
    ax.set_ylabel("velocity [mm/s]")
    ax = axes[2]
    line(ax, PUMP, "voltage", color="tab:green", lw=1.0, label="commanded")
    line(ax, TRUTH, "pump_voltage", color="k", lw=0.8, ls="--", label="applied")
    ax.set_ylabel("pump [V]")
    ax = axes[3]
    line(ax, TRUTH, "external_force", color="tab:purple", lw=1.0, label="external force")
    ax.set_ylabel("disturbance [N]")
    ax.set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"EVIE run: {Path(bag).name}")
    fig.tight_layout()
    path = save_figure(fig, path)
    plt.close(fig)
    return path


def _band(ax, t: np.ndarray, est: Any, force: str, color: str) -> None:
    """The +-2 sigma band of an estimate, where it has one."""
    std = f"{force}_std"
    if std in est and np.isfinite(est[std]).any():
        ax.fill_between(t, est[force] - 2.0 * est[std], est[force] + 2.0 * est[std],
                        color=color, alpha=0.2, lw=0, label="+-2 sigma")


def _flagged(ax, t: np.ndarray, est: Any) -> None:
    """Shade the spans the model check flagged MISMATCH."""
    if "status" not in est:
        return
    flagged = np.asarray(est["status"]) == Status.MISMATCH
    edges = np.diff(np.concatenate([[0], flagged.astype(int), [0]]))
    for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
        ax.axvspan(t[a], t[b - 1], color="tab:red", alpha=0.12, lw=0,
                   label="model check: MISMATCH" if a == np.nonzero(edges == 1)[0][0] else None)


def _forces(line: Callable[..., None], origin: int, compare: Mapping[str, Any] | None,
            path: Path, est: tuple[Any, np.ndarray] | None = None) -> Path:
    """Fg and Fd, estimated (by each observer, with its +-2 sigma band) against true, the
    run's MISMATCH spans shaded; saved to ``path``."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, force, label in ((axes[0], "ground_force", "Fg [N]"),
                             (axes[1], "drag_force", "Fd [N]")):
        if est is not None:
            _band(ax, est[1], est[0], force, "tab:blue")
            _flagged(ax, est[1], est[0])
        line(ax, TRUTH, force, color="k", lw=1.2, label="true")
        line(ax, ESTIMATE, force, color="tab:blue", lw=0.9, ls="--",
             label="estimated, the run's observer" if compare else "estimated")
        for (name, other), color in zip((compare or {}).items(),
                                        ("tab:orange", "tab:green", "tab:red"), strict=False):
            ax.plot(other.time(origin), other[force], color=color, lw=0.8, ls=":",
                    label=f"estimated, {name}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    fig.suptitle("Ground force and drag: observer estimate against truth")
    fig.tight_layout()
    path = save_figure(fig, path)
    plt.close(fig)
    return path


def save_figure(fig, path: Path) -> Path:
    # Write beside the target and rename, so an interrupted report leaves no half PNG.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".png")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    try:
        fig.savefig(tmp, dpi=110)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a report is for sharing
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_report(bag: str | Path, out_dir: str | Path, escape_height: float = ESCAPE_HEIGHT,
                 accept_damaged: bool = False, compare: Mapping[str, Mapping] | None = None,
                 namespace: str | None = None) -> tuple[RunMetrics, list[Path]]:
    """Read ``bag`` and write plots and ``summary.md`` to ``out_dir``; return the metrics.

    ``compare`` maps a label to observer node parameters: that observer is run over the
    bag's samples (``evie_bringup.analysis.reobserve``) and shown beside the recorded one.
    ``namespace`` names the robot to report on (``/NS/evie/...``; default: the bag's only
    one).

    Everything is made in a temporary folder beside ``out_dir`` and moved in at the end, so
    a failure leaves nothing behind (not even an empty ``out_dir``).

    Raises
    ------
    evie_bag.BagError
        The bag cannot be read, or is truncated or damaged and ``accept_damaged`` is false
        (the message says what was recovered).
    evie_ros_common.topics.NamespaceError
        ``namespace`` is not in the bag, or none was given and it holds several robots.
    """
    import shutil
    import tempfile

    from evie_bag import BagDamagedError
    from evie_estimator.bags import read_robot_arrays

    arrays = read_robot_arrays(bag, (STATE, TRUTH, ESTIMATE, PUMP), namespace,
                               missing_ok=True)
    if not arrays.complete and not accept_damaged:
        raise BagDamagedError(f"{arrays.report.line()}; --accept-damaged reports on it")
    from evie_bringup.analysis.reobserve import reobserve

    others = {label: reobserve(arrays, params) for label, params in (compare or {}).items()}
    metrics = run_metrics(arrays, escape_height, others)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.report-"))
    try:
        made = _plot(arrays, tmp, others)
        counts = "\n".join(f"| `{t}` | {n} |" for t, n in sorted(metrics.messages.items()))
        text = (f"# Run report: {Path(bag).name}\n\n{metrics.table()}\n\n"
                f"## Messages\n\n| topic | messages |\n|---|---|\n{counts}\n\n"
                f"## Plots\n\n" + "\n".join(f"![{p.stem}]({p.name})" for p in made) + "\n")
        if not arrays.complete:
            text += f"\nNote: {arrays.report.line()}\n"
        (tmp / "summary.md").write_text(text)
        (tmp / "summary.md").chmod(0o644)
        out_dir.mkdir(exist_ok=True)
        paths = []
        for p in [*made, tmp / "summary.md"]:
            os.replace(p, out_dir / p.name)
            paths.append(out_dir / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return metrics, paths


def main(argv: list[str] | None = None) -> int:
    """Command line: ``report BAG.mcap -o DIR [--escape-height M]``."""
    from evie_bag import BagError
    from evie_ros_common.topics import NamespaceError

    parser = argparse.ArgumentParser(prog="report", description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="recorded .mcap bag")
    parser.add_argument("-o", "--output-dir", required=True, help="where plots and summary go")
    parser.add_argument("--escape-height", type=float, default=ESCAPE_HEIGHT,
                        help=f"[m] height counted as an escape (default {ESCAPE_HEIGHT})")
    parser.add_argument("--accept-damaged", action="store_true",
                        help="report on what a truncated or damaged bag still holds")
    parser.add_argument("--namespace", help="the robot to report on (/NS/evie/...; default: "
                        "the bag's only robot)")
    args = parser.parse_args(argv)
    try:
        metrics, paths = write_report(args.bag, args.output_dir, args.escape_height,
                                      args.accept_damaged, namespace=args.namespace)
    except (BagError, NamespaceError, OSError) as exc:
        print(f"report: error: {exc}", file=sys.stderr)
        return 1
    print(metrics.table())
    for path in paths:
        print(f"report: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
