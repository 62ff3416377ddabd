"""Runs of one scenario under different control laws, side by side: a table and a plot.

`make demo` runs its closed loop with the LQR, the PID and the MPC and shows them here. The
figures are read from each run's bag (the true height of ``/evie/truth`` against the
setpoint of ``/evie/pump_cmd``, the commanded voltage), so they hold for the stack's runs
and for ``simulate``'s alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evie_bringup.analysis.metrics import PUMP, TRUTH, run_metrics, setpoint_in_force
from evie_bringup.analysis.report import save_figure

__all__ = ["LawFigures", "law_figures", "compare_laws"]

#: [V] a command this close to the pump's range ends is counted as at the limit (the MPC's
#: plans reach a limit to its solver's tolerance, about 1e-5 V).
_AT_LIMIT = 1e-3


@dataclass(frozen=True)
class LawFigures:
    """One run's control figures.

    Attributes
    ----------
    height_rms_error, height_max_error : float
        [m] true height minus the setpoint in force (`metrics.RunMetrics`).
    iae : float
        [m s] integral of ``|h - setpoint|`` over the run.
    lowest_height : float
        [m] the smallest true height (the film's margin).
    at_limit : float
        Fraction of the pump commands at 0 V or at ``v_max``.
    escapes : int
        Crossings of the report's escape height.
    """

    height_rms_error: float
    height_max_error: float
    iae: float
    lowest_height: float
    at_limit: float
    escapes: int


def law_figures(arrays, v_max: float = 15.0) -> LawFigures:
    """`LawFigures` of a run from `evie_bag.read_arrays` output (needs ``/evie/truth`` and
    ``/evie/pump_cmd``)."""
    m = run_metrics(arrays)
    truth, pump = arrays[TRUTH], arrays[PUMP]
    t_ns, h = truth.stamp_ns, truth["height"]
    err = np.abs(h - setpoint_in_force(truth, pump))
    ok = np.isfinite(err)
    dt = np.diff(t_ns, prepend=t_ns[0]) * 1e-9
    v = pump["voltage"]
    at_limit = float(np.mean((v <= _AT_LIMIT) | (v >= v_max - _AT_LIMIT))) if len(v) else 0.0
    return LawFigures(m.height_rms_error, m.height_max_error, float(np.sum(err[ok] * dt[ok])),
                      float(np.min(h)), at_limit, m.escapes)


def compare_laws(bags: Mapping[str, str | Path], out_dir: str | Path
                 ) -> tuple[str, Path]:
    """The markdown table of each law's run (label -> bag) and a plot of their heights and
    pump voltages, written to ``out_dir/laws.png``; returns both."""
    from evie_bag import read_arrays

    arrays = {label: read_arrays(bag, [TRUTH, PUMP]) for label, bag in bags.items()}
    rows = ["| law | height error RMS | max | IAE | lowest height | pump at a limit | "
            "escapes |", "|---|---|---|---|---|---|---|"]
    for label, a in arrays.items():
        f = law_figures(a)
        rows.append(f"| {label} | {f.height_rms_error * 1e3:.3f} mm | "
                    f"{f.height_max_error * 1e3:.3f} mm | {f.iae * 1e3:.2f} mm s | "
                    f"{f.lowest_height * 1e3:.3f} mm | {f.at_limit * 100:.1f} % | "
                    f"{f.escapes} |")
    return "\n".join(rows), _plot(arrays, Path(out_dir) / "laws.png")


def _plot(arrays: Mapping[str, object], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    first = next(iter(arrays.values()))
    origin = first.start_ns or 0
    pump = first[PUMP]
    axes[0].plot(pump.time(origin_ns=origin), pump["height_setpoint"] * 1e3, color="k",
                 lw=0.8, ls=":", label="setpoint")
    for label, a in arrays.items():
        axes[0].plot(a[TRUTH].time(origin_ns=origin), a[TRUTH]["height"] * 1e3, lw=0.9,
                     label=label)
        axes[1].plot(a[PUMP].time(origin_ns=origin), a[PUMP]["voltage"], lw=0.8, label=label)
    axes[0].set_ylabel("true height [mm]")
    axes[1].set_ylabel("pump command [V]")
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("One scenario under each control law")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    path = save_figure(fig, path)
    plt.close(fig)
    return path
