"""Are the identification data enough, and if not, what to record: coverage and a verdict.

What the data cover, measured on all estimation records: heights against the dictionary's
centres, time in contact (below ``CONTACT_HEIGHT``) and in free stream (above
``ESCAPE_HEIGHT``), the pump voltage and the pushes, and the number of samples per
identified parameter. The verdict compares them with what a closed loop on the robot asks
of a model (measured with ``benchmarks/bench_identify.py``: models from less than
``ENOUGH_SECONDS`` of excitation, or from a voltage range narrower than
``evie_ros_common.robot.VOLTAGE_SPAN``,
estimate the drag force of a closed loop markedly worse) and says what to add.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_ros_common.robot import CONTACT_HEIGHT, ESCAPE_HEIGHT, VOLTAGE_SPAN, narrow_voltages

__all__ = ["ENOUGH_SECONDS", "WORKING_HEIGHTS",
           "Coverage", "coverage", "verdict"]

#: [s] of excitation below which the verdict asks for more.
ENOUGH_SECONDS = 90.0
#: (low, high) [m]: heights a stand-off controller holds (the shipped closed loop: 2.5 to
#: 3 mm); a thin band there asks for more data, a thin band elsewhere is only shown.
WORKING_HEIGHTS = (1e-3, 5e-3)
_BAND_SHARE = 0.02   # a height band between centres with less than this share is "thin"
_PUSHES_WANTED = 10  # pushes toward the surface (the closed loop's hardest moments)
_STRONG_PUSH = 4.0   # [N]
_PUSH_LONGEST = 1.0  # [s] a departure of the external force longer than this is an offset


@dataclass(frozen=True)
class Coverage:
    """What the estimation data cover (``coverage``)."""

    seconds: float
    samples: int
    records: int
    contact_share: float
    free_stream_share: float
    height_pct: tuple[float, float]
    voltage_pct: tuple[float, float]
    pushes_toward: int
    pushes_away: int
    strongest_toward: float
    thin_bands: tuple[tuple[float, float, float], ...]
    samples_per_parameter: float


def _pushes(t: np.ndarray, force: np.ndarray) -> tuple[int, int, float]:
    """Number of pushes toward (F < 0) and away (F > 0) and the strongest toward [N].

    A push leaves the force's level and comes back to it within ``_PUSH_LONGEST``; a level
    that does not come back is an offset (a change of buoyancy), the new level.
    """
    f = np.asarray(force, dtype=float)
    toward = away = 0
    strongest = 0.0
    k, level = 1, f[0] if f.size else 0.0
    while k < f.size:
        if abs(f[k] - level) <= 1e-9:
            k += 1
            continue
        back = np.flatnonzero(np.abs(f[k:] - level) <= 1e-9)
        end = k + int(back[0]) if back.size else f.size
        if back.size and t[end] - t[k] <= _PUSH_LONGEST:
            dev = f[k:end] - level
            peak = float(dev[np.argmax(np.abs(dev))])
            toward, away = toward + (peak < 0), away + (peak > 0)
            strongest = max(strongest, -peak)
            k = end
        else:
            level = f[min(k + 1, f.size - 1)]  # the new level (k may be a partial step)
            k += 1
    return toward, away, strongest


def coverage(records: Sequence[Any], centres: np.ndarray | None = None,
             parameters: int = 0) -> Coverage:
    """Coverage of ``records`` (``Record``: y, u, voltage, t).

    Parameters
    ----------
    centres : ndarray, optional
        The dictionary's RBF centres [m]: the height bands between neighbours are counted.
    parameters : int
        Identified parameters of the model (for samples per parameter).
    """
    h = np.concatenate([r.y[:, 0] for r in records])
    v = np.concatenate([r.voltage for r in records])
    seconds = float(sum(r.t[-1] - r.t[0] for r in records if len(r) > 1))
    toward = away = 0
    strongest = 0.0
    for r in records:
        a, b, s = _pushes(r.t, r.u[:, 1]) if r.u.shape[1] > 1 else (0, 0, 0.0)
        toward, away, strongest = toward + a, away + b, max(strongest, s)
    thin = []
    if centres is not None and len(centres) > 1:
        for lo, hi in zip(centres[:-1], centres[1:], strict=True):
            share = float(np.mean((h >= lo) & (h < hi)))
            if share < _BAND_SHARE and lo >= CONTACT_HEIGHT:
                thin.append((float(lo), float(hi), share))
    vf = v[np.isfinite(v)]
    v_pct = tuple(float(x) for x in np.percentile(vf, [2, 98])) if vf.size else (math.nan,) * 2
    return Coverage(seconds=seconds, samples=int(h.size), records=len(records),
                    contact_share=float(np.mean(h < CONTACT_HEIGHT)),
                    free_stream_share=float(np.mean(h > ESCAPE_HEIGHT)),
                    height_pct=tuple(float(x) for x in np.percentile(h, [2, 98])),
                    voltage_pct=v_pct, pushes_toward=toward, pushes_away=away,
                    strongest_toward=strongest, thin_bands=tuple(thin),
                    samples_per_parameter=h.size / parameters if parameters else math.nan)


def verdict(cov: Coverage, figures: dict[str, float]) -> tuple[bool, list[str]]:
    """Whether the data are enough, and the report's lines (coverage, then what to record).

    Parameters
    ----------
    figures : dict
        The chosen model's validation figures (``validation.evaluate`` keys).
    """
    lines = [
        f"data: {cov.seconds:.0f} s in {cov.records} record(s), {cov.samples} samples "
        f"({cov.samples_per_parameter:.0f} per identified parameter); heights "
        f"{cov.height_pct[0] * 1e3:.2f} to {cov.height_pct[1] * 1e3:.2f} mm (2nd to 98th "
        f"pct), {100 * cov.contact_share:.1f} % in contact (< {CONTACT_HEIGHT * 1e3:.1f} mm), "
        f"{100 * cov.free_stream_share:.1f} % in free stream (> {ESCAPE_HEIGHT * 1e3:.0f}"
        f" mm); voltage {cov.voltage_pct[0]:.1f} to {cov.voltage_pct[1]:.1f} V; pushes "
        f"{cov.pushes_toward} toward the surface (strongest {cov.strongest_toward:.1f} N), "
        f"{cov.pushes_away} away"]
    rms, p95 = figures.get("observer_rms/drag_force"), figures.get("observer_p95/drag_force")
    if rms is not None and p95 is not None:
        lines.append(f"Fd validation error {rms:.3f} N RMS, {p95:.3f} N at the 95th "
                     f"percentile; Fg {figures.get('observer_rms/ground_force', math.nan):.4f}"
                     f" N RMS, {figures.get('observer_p95/ground_force', math.nan):.4f} N")
    for lo, hi, share in cov.thin_bands:
        lines.append(f"heights {lo * 1e3:.2f} to {hi * 1e3:.2f} mm seen in "
                     f"{100 * share:.1f} % of samples")
    todo = []
    lo_v, hi_v = VOLTAGE_SPAN
    narrow = narrow_voltages(*cov.voltage_pct)
    if cov.seconds < ENOUGH_SECONDS:
        more = f"record about {max(10, round((ENOUGH_SECONDS - cov.seconds) / 10) * 10)} s more"
        todo.append(more + (f" between {lo_v:g} and {hi_v:g} V" if narrow else ""))
    elif narrow:
        todo.append(f"widen the excitation to {lo_v:g} to {hi_v:g} V (the closed loop uses "
                    f"it; outside the data the model extrapolates)")
    if cov.pushes_toward < _PUSHES_WANTED or cov.strongest_toward < _STRONG_PUSH:
        todo.append(f"push toward the surface more often ({cov.pushes_toward} pushes, want "
                    f"{_PUSHES_WANTED} or more, up to 5 N)")
    if cov.contact_share > 0.1:
        todo.append("the body sits on the surface too long: weaker pushes toward it or more "
                    "voltage")
    if cov.free_stream_share > 0.02:
        todo.append("the body left the film: shorter pushes away from the surface")
    w_lo, w_hi = WORKING_HEIGHTS
    working = [(lo, hi) for lo, hi, _ in cov.thin_bands if lo < w_hi and hi > w_lo]
    if working:
        lo, hi = min(b[0] for b in working), max(b[1] for b in working)
        todo.append(f"record more between {lo * 1e3:.1f} and {hi * 1e3:.1f} mm (hold the "
                    f"voltage levels that ride there longer)")
    enough = not todo
    lines.append("verdict: the data are enough" if enough else "verdict: " + "; ".join(todo))
    return enough, lines
