"""What a campaign found: ``summary.md``, the plots, and the worst runs as scenarios to replay.

Per varied key the runs are grouped (by value for a grid or a choice, in ``BINS`` equal-count
bins of a drawn number) and each group gets its escape and contact probabilities; the first
two varied keys also get a heat map of the escape probability. The worst runs (errors, then
escapes, contacts, then the largest height error) are written as single scenarios
``scenarios/run-NNNNNNN.yaml`` with the ``simulate`` command that replays each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from evie_bringup.campaigns.results import finite
from evie_bringup.campaigns.spec import CampaignSpec

__all__ = ["BINS", "WORST", "groups", "write_summary", "write_plots", "write_scenario",
           "worst_runs"]

BINS = 5
WORST = 10
_RANK = {"error": 0, "escape": 1, "contact": 2, "ok": 3}


def _binned(spec: CampaignSpec, key: str) -> bool:
    """Whether ``key`` is drawn from a range (binned), not from a grid or a choice."""
    return key in spec.draws and spec.draws[key].kind != "choice"


def groups(rows: Sequence[dict[str, Any]], key: str, drawn: bool
           ) -> list[tuple[str, list[dict[str, Any]]]]:
    """(label, rows) per value of ``key``, or per equal-count bin of a number drawn from a
    range (``drawn``)."""
    values = [r[key] for r in rows]
    numeric = drawn and all(isinstance(v, int | float) and not isinstance(v, bool)
                            for v in values)
    if not numeric:
        out: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            out.setdefault(f"{r[key]:.6g}" if isinstance(r[key], float) else str(r[key]),
                           []).append(r)
        return list(out.items())
    edges = np.quantile(np.array(values, dtype=float), np.linspace(0.0, 1.0, BINS + 1))
    out2 = []
    for i in range(BINS):
        lo, hi = edges[i], edges[i + 1]
        sel = [r for r in rows if (lo <= r[key] < hi) or (i == BINS - 1 and r[key] == hi)]
        if sel:
            out2.append((f"[{lo:.4g}, {hi:.4g}]", sel))
    return out2


def _rates(rows: Sequence[dict[str, Any]]) -> tuple[float, float, float]:
    """Escape and contact probability and the median height error RMS of ``rows``."""
    ran = [r for r in rows if not r["failed"]]
    if not ran:
        return math.nan, math.nan, math.nan
    esc = sum(r["outcome"] == "escape" for r in ran) / len(ran)
    con = sum((r["contact_time"] or 0.0) > 0.0 for r in ran) / len(ran)
    rms = finite(r["height_error_rms"] for r in ran)
    return esc, con, float(np.median(rms)) if rms else math.nan


def _trust(rows: Sequence[dict[str, Any]]) -> tuple[float, float, float]:
    """Share of runs the model check alarmed in, and the median coverage of the Fg and Fd
    bands, of ``rows``."""
    ran = [r for r in rows if not r["failed"]]
    if not ran:
        return math.nan, math.nan, math.nan
    alarmed = sum(math.isfinite(r.get("first_alarm_time") or math.nan) for r in ran) / len(ran)
    cov = [finite(r.get(f"{f}_band_coverage") for r in ran) for f in ("fg", "fd")]
    return (alarmed, *(float(np.median(c)) if c else math.nan for c in cov))


def worst_runs(rows: Sequence[dict[str, Any]], n: int = WORST) -> list[dict[str, Any]]:
    """The ``n`` worst runs: errors, escapes, contacts, then by largest height error."""
    return sorted(rows, key=lambda r: (_RANK[r["outcome"]],
                                       -(r["height_error_max"] or 0.0)))[:n]


def write_scenario(spec: CampaignSpec, index: int, folder: Path) -> Path:
    """Run ``index`` as a single scenario file in ``folder`` (a relative model file made
    absolute, so the file runs from anywhere)."""
    mapping = spec.run_mapping(index)
    model = mapping.get("model_file", "default")
    if model != "default" and not Path(model).is_absolute():
        mapping["model_file"] = str((spec.base_path.parent / model).resolve())
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"run-{index:07d}.yaml"
    path.write_text(f"# run {index} of campaign {spec.name} ({spec.path})\n"
                    + yaml.safe_dump(mapping, sort_keys=False))
    return path


def _table(rows: Sequence[dict[str, Any]], key: str, drawn: bool) -> list[str]:
    lines = [f"### {key}", "", "| value | runs | escape | contact | median height RMS [mm] "
             "| model check alarmed | Fg band holds (median) | Fd band holds (median) |",
             "|---|---|---|---|---|---|---|---|"]
    for label, sel in groups(rows, key, drawn):
        esc, con, rms = _rates(sel)
        alarmed, fg, fd = _trust(sel)
        lines.append(f"| {label} | {len(sel)} | {esc:.1%} | {con:.1%} | {rms * 1e3:.3f} "
                     f"| {alarmed:.1%} | {fg:.1%} | {fd:.1%} |")
    return lines + [""]


def write_summary(spec: CampaignSpec, rows: Sequence[dict[str, Any]], out: Path, *,
                  timing: str, replay: dict[int, Path]) -> Path:
    """``out/summary.md``: totals, the probabilities per varied key, the worst runs."""
    esc, con, rms = _rates(rows)
    alarmed, fg, fd = _trust(rows)
    errors = [r for r in rows if r["failed"]]
    lines = [f"# Campaign {spec.name}", "",
             f"{len(rows)} runs of {spec.base_path.name} ({spec.path.name}, seed {spec.seed});"
             f" {timing}.", "",
             f"- escape (h > 25 mm): {esc:.1%}; contact (h < 0.2 mm): {con:.1%}; median "
             f"height error RMS {rms * 1e3:.3f} mm",
             f"- where the estimates can be trusted: the online model check alarmed in "
             f"{alarmed:.1%} of the runs; the +-2 sigma bands held {fg:.1%} of the true Fg and "
             f"{fd:.1%} of the true Fd (medians over the runs)",
             f"- runs that could not run: {len(errors)}", ""]
    for key in spec.varied:
        lines += _table(rows, key, _binned(spec, key))
    lines += ["## Worst runs", "", "| run | outcome | max height error [mm] | "
              f"{' | '.join(spec.varied)} | replay |", "|---" * (4 + len(spec.varied)) + "|"]
    for r in worst_runs(rows):
        vals = " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])
                          for k in spec.varied)
        err = r["height_error_max"]
        cmd = (f"`ros2 run evie_bringup simulate {replay[r['run']]} -o replay`"
               if r["run"] in replay else "")
        lines.append(f"| {r['run']} | {r['outcome']} | "
                     f"{'' if err is None else f'{err * 1e3:.3f}'} | {vals} | {cmd} |")
    if errors:
        lines += ["", "## Errors", ""] + [f"- run {r['run']}: {r['error']}"
                                          for r in errors[:20]]
    path = out / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def write_plots(spec: CampaignSpec, rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Escape and contact probability over each varied key, and a heat map of the escape
    probability over the first two (PNG files in ``out/plots``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = out / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for key in spec.varied:
        grouped = groups(rows, key, _binned(spec, key))
        rates = [_rates(sel) for _, sel in grouped]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        x = np.arange(len(grouped))
        ax.plot(x, [r[0] for r in rates], "o-", label="escape")
        ax.plot(x, [r[1] for r in rates], "s-", label="contact")
        ax.set_xticks(x, [g[0] for g in grouped], rotation=30, fontsize=7)
        ax.set(xlabel=key, ylabel="probability", ylim=(-0.05, 1.05), title=spec.name)
        ax.legend()
        fig.tight_layout()
        paths.append(folder / f"probability_{_safe(key)}.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    if len(spec.varied) >= 2:
        paths.append(_heatmap(spec, rows, folder, plt))
    return paths


def _heatmap(spec: CampaignSpec, rows: Sequence[dict[str, Any]], folder: Path,
             plt: Any) -> Path:
    a, b = spec.varied[:2]
    ga, gb = groups(rows, a, _binned(spec, a)), groups(rows, b, _binned(spec, b))
    grid = np.full((len(gb), len(ga)), np.nan)
    for i, (_, sel_a) in enumerate(ga):
        ids = {r["run"] for r in sel_a}
        for j, (_, sel_b) in enumerate(gb):
            both = [r for r in sel_b if r["run"] in ids]
            if both:
                grid[j, i] = _rates(both)[0]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    im = ax.imshow(grid, origin="lower", vmin=0.0, vmax=1.0, cmap="magma", aspect="auto")
    ax.set_xticks(range(len(ga)), [g[0] for g in ga], rotation=30, fontsize=7)
    ax.set_yticks(range(len(gb)), [g[0] for g in gb], fontsize=7)
    ax.set(xlabel=a, ylabel=b, title=f"{spec.name}: escape probability")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    path = folder / f"heatmap_{_safe(a)}_{_safe(b)}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _safe(key: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in key).strip("_")
