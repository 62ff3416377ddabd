"""One closed-loop run's figures, from the series its messages carry. ROS-free (numpy).

Every figure is of the true plant (``/evie/truth``) against what the loop was asked and what
it estimated, on the run's sample times ``t_k``:

- height error ``e_k = h_k - r_k`` against the setpoint in effect ``r_k``: RMS and max |e|
  [m];
- contact: time with ``h < CONTACT_HEIGHT`` [s]; escape: whether ``h > ESCAPE_HEIGHT`` ever,
  and when first [s] (NaN if never);
- settling after each push: from the push's end, the time until ``|e|`` stays within
  ``SETTLE_BAND`` up to the next push or the end [s] (NaN if it never does);
- estimates: fit ``100 (1 - ||x - x^|| / ||x - mean x||)`` [%] and RMS error [N] of Fg and
  Fd, over the samples estimated;
- pump saturation: time with the command at ``v_min`` or ``v_max`` [s];
- observer: estimates DEGRADED and STALE, and measurements outside its height range (what
  it counts as ``out_of_range``);
- trust in the estimates: the time of the first MISMATCH estimate (the online model check's
  first alarm, NaN if none) and the share of estimates MISMATCH; the share of the truth the
  +-2 sigma band of Fg and of Fd holds (``coverage``) and the band's median full width
  ``4 sigma`` [N].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["CONTACT_HEIGHT", "ESCAPE_HEIGHT", "SETTLE_BAND", "METRIC_UNITS", "Series",
           "run_metrics", "figures"]

#: Below this gap [m] the robot touches the surface.
CONTACT_HEIGHT = 0.2e-3
#: Above this gap [m] the robot has left the film (past the unstable equilibrium).
ESCAPE_HEIGHT = 25e-3
#: Settled: |h - setpoint| within this [m].
SETTLE_BAND = 0.1e-3
# GroundEffectEstimate.STATUS_STALE, STATUS_DEGRADED, STATUS_MISMATCH
_STALE, _DEGRADED, _MISMATCH = 1, 2, 3

#: Each metric column and its unit (the table's column metadata).
METRIC_UNITS = {
    "height_error_rms": "m", "height_error_max": "m", "contact_time": "s",
    "escaped": "", "escape_time": "s", "settling_max": "s", "settling_mean": "s",
    "unsettled_pushes": "", "fg_fit": "%", "fd_fit": "%", "fg_rmse": "N", "fd_rmse": "N",
    "saturation_time": "s", "degraded_estimates": "", "stale_estimates": "",
    "out_of_range": "", "samples": "", "first_alarm_time": "s", "mismatch_share": "",
    "fg_band_coverage": "", "fd_band_coverage": "", "fg_band_width": "N",
    "fd_band_width": "N",
}


@dataclass
class Series:
    """What a run's messages carried, appended sample by sample (stamps in ns)."""

    truth: list[tuple[int, float, float, float]] = field(default_factory=list)  # h, Fg, Fd
    # Fg, Fd, status, sigma Fg, sigma Fd
    estimate: list[tuple[int, float, float, int, float, float]] = field(default_factory=list)
    state: list[float] = field(default_factory=list)  # measured heights
    command: list[float] = field(default_factory=list)  # voltages

    def arrays(self) -> tuple[NDArray[np.float64], ...]:
        """(truth, estimate) as float arrays, one row a sample."""
        return (np.array(self.truth, dtype=float).reshape(-1, 4),
                np.array(self.estimate, dtype=float).reshape(-1, 6))


def _setpoints(t: NDArray[np.float64], changes: Sequence[tuple[float, float]],
               default: float) -> NDArray[np.float64]:
    r = np.full_like(t, default)
    for time, height in changes:
        r[t >= time - 1e-12] = height
    return r


def _settling(t: NDArray[np.float64], err: NDArray[np.float64],
              windows: Sequence[tuple[float, float]]) -> list[float]:
    """Per (from, to) window: time from ``from`` until |err| stays within SETTLE_BAND."""
    out = []
    for start, stop in windows:
        sel = (t >= start) & (t < stop)
        ts, outside = t[sel], np.abs(err[sel]) > SETTLE_BAND
        if ts.size == 0:
            out.append(math.nan)
        elif not outside.any():
            out.append(0.0)
        elif outside[-1]:
            out.append(math.nan)
        else:
            last = int(np.nonzero(outside)[0][-1])
            out.append(float(ts[last + 1] - start))
    return out


def _fit(x: NDArray[np.float64], xhat: NDArray[np.float64]) -> tuple[float, float]:
    """Fit [%] (``evie_model.linsys.nrmse_fit``) and RMS error of an estimate."""
    from evie_model.linsys import nrmse_fit

    if x.size == 0:
        return math.nan, math.nan
    return float(nrmse_fit(x, xhat)), float(np.linalg.norm(x - xhat)) / math.sqrt(x.size)


def run_metrics(series: Series, *, dt: float, setpoints: Sequence[tuple[float, float]],
                default_setpoint: float, pushes: Sequence[tuple[float, float]],
                duration: float, voltage_limits: tuple[float, float],
                height_range: tuple[float, float]) -> dict[str, Any]:
    """The figures of one run (keys: :data:`METRIC_UNITS`).

    Parameters
    ----------
    series : Series
        The run's samples.
    dt : float
        Sample period [s].
    setpoints : sequence of (time [s], height [m])
        Setpoint changes; ``default_setpoint`` [m] before the first.
    pushes : sequence of (start [s], end [s])
        The pushes, in time order.
    duration : float
        The run's length [s].
    voltage_limits : (float, float)
        The controller's v_min, v_max [V].
    height_range : (float, float)
        The observer's physically possible heights [m].
    """
    truth, est = series.arrays()
    return figures(truth, est, np.array(series.state, dtype=float),
                   np.array(series.command, dtype=float), dt=dt, setpoints=setpoints,
                   default_setpoint=default_setpoint, pushes=pushes, duration=duration,
                   voltage_limits=voltage_limits, height_range=height_range)


def figures(truth: NDArray[np.float64], est: NDArray[np.float64],
            measured: NDArray[np.float64], volts: NDArray[np.float64], *, dt: float,
            setpoints: Sequence[tuple[float, float]], default_setpoint: float,
            pushes: Sequence[tuple[float, float]], duration: float,
            voltage_limits: tuple[float, float], height_range: tuple[float, float]
            ) -> dict[str, Any]:
    """:func:`run_metrics` of a run's series as arrays (``Series.arrays``, the measured
    heights and the commands): what a batched run hands over, no message built."""
    t, h = truth[:, 0] * 1e-9, truth[:, 1]
    err = h - _setpoints(t, setpoints, default_setpoint)
    above = np.nonzero(h > ESCAPE_HEIGHT)[0]
    starts = [p[0] for p in pushes[1:]] + [duration + dt] if pushes else []
    settle = _settling(t, err, [(end, nxt) for (_, end), nxt in zip(pushes, starts,
                                                                     strict=True)])
    known = [s for s in settle if math.isfinite(s)]
    by_stamp = {int(row[0]): i for i, row in enumerate(truth)}
    rows = [by_stamp.get(int(s)) for s in est[:, 0]]
    have = np.array([r is not None for r in rows], dtype=bool)
    idx = np.array([r for r in rows if r is not None], dtype=int)
    fg_fit, fg_rmse = _fit(truth[idx, 2], est[have, 1])
    fd_fit, fd_rmse = _fit(truth[idx, 3], est[have, 2])
    lo, hi = voltage_limits
    status = est[:, 3].astype(int)
    flagged = np.nonzero(status == _MISMATCH)[0]
    measured = measured[measured != np.inf]  # no echo (a sensor dropout): no reading at all
    return {
        "height_error_rms": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        "height_error_max": float(np.max(np.abs(err))) if err.size else math.nan,
        "contact_time": float(np.count_nonzero(h < CONTACT_HEIGHT) * dt),
        "escaped": bool(above.size),
        "escape_time": float(t[above[0]]) if above.size else math.nan,
        "settling_max": max(known) if known else math.nan,
        "settling_mean": float(np.mean(known)) if known else math.nan,
        "unsettled_pushes": len(settle) - len(known),
        "fg_fit": fg_fit, "fd_fit": fd_fit, "fg_rmse": fg_rmse, "fd_rmse": fd_rmse,
        "saturation_time": float(np.count_nonzero((volts <= lo + 1e-9) | (volts >= hi - 1e-9))
                                 * dt),
        "degraded_estimates": int(np.count_nonzero(status == _DEGRADED)),
        "stale_estimates": int(np.count_nonzero(status == _STALE)),
        "out_of_range": int(np.count_nonzero((measured < height_range[0])
                                             | (measured > height_range[1]))),
        "samples": int(t.size),
        "first_alarm_time": float(est[flagged[0], 0] * 1e-9) if flagged.size else math.nan,
        "mismatch_share": float(flagged.size / max(1, len(status))),
        **_band("fg", truth[idx, 2], est[have, 1], est[have, 4]),
        **_band("fd", truth[idx, 3], est[have, 2], est[have, 5]),
    }


def _band(name: str, x: NDArray[np.float64], xhat: NDArray[np.float64],
          sigma: NDArray[np.float64]) -> dict[str, float]:
    """Coverage of ``x`` by ``xhat +- 2 sigma`` and the band's median full width [N] (NaN
    without a band)."""
    ok = np.isfinite(sigma)
    if not ok.any():
        return {f"{name}_band_coverage": math.nan, f"{name}_band_width": math.nan}
    inside = np.abs(x[ok] - xhat[ok]) <= 2.0 * sigma[ok]
    return {f"{name}_band_coverage": float(np.mean(inside)),
            f"{name}_band_width": float(np.median(4.0 * sigma[ok]))}
