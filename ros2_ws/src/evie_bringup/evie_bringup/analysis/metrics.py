"""A run's figures: one home for them, ROS-free (numpy).

Two entry points share the arithmetic (fits, the bands' coverage, the model check's flags):
:func:`series_metrics` (and :func:`figures`) of a run as the campaign steps it, from the
series its messages carry or the batch's arrays, and :func:`run_metrics` (:class:`RunMetrics`)
of a recorded run, from a bag's arrays (``report``, ``laws``).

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_model.status import Status
from evie_ros_common.robot import CONTACT_HEIGHT, ESCAPE_HEIGHT

__all__ = ["SETTLE_BAND", "METRIC_UNITS", "Series", "series_metrics", "figures",
           "RunMetrics", "run_metrics", "setpoint_in_force", "STATE", "TRUTH", "ESTIMATE",
           "PUMP"]

#: Settled: |h - setpoint| within this [m].
SETTLE_BAND = 0.1e-3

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


def series_metrics(series: Series, *, dt: float, setpoints: Sequence[tuple[float, float]],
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
    """:func:`series_metrics` of a run's series as arrays (``Series.arrays``, the measured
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
    share, first = _flagged(status)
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
        "degraded_estimates": int(np.count_nonzero(status == Status.DEGRADED)),
        "stale_estimates": int(np.count_nonzero(status == Status.STALE)),
        "out_of_range": int(np.count_nonzero((measured < height_range[0])
                                             | (measured > height_range[1]))),
        "samples": int(t.size),
        "first_alarm_time": float(est[first, 0] * 1e-9) if first is not None else math.nan,
        "mismatch_share": share,
        **_band("fg", truth[idx, 2], est[have, 1], est[have, 4]),
        **_band("fd", truth[idx, 3], est[have, 2], est[have, 5]),
    }


def _flagged(status: NDArray[np.int64]) -> tuple[float, int | None]:
    """The share of estimates the model check flagged MISMATCH, and the index of the first
    (None: none)."""
    flagged = np.nonzero(status == Status.MISMATCH)[0]
    return float(flagged.size / max(1, len(status))), int(flagged[0]) if flagged.size else None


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


# -- a recorded run (a bag's arrays) ---------------------------------------------------

# The robot's topics as under no namespace (a namespaced bag's are read under these names).
STATE, TRUTH, ESTIMATE, PUMP = "/evie/state", "/evie/truth", "/evie/estimate", "/evie/pump_cmd"


@dataclass(frozen=True)
class RunMetrics:
    """Figures of one recorded run (NaN where the bag lacks the topics they need).

    Attributes
    ----------
    duration : float
        [s] from the first to the last /evie/truth sample.
    messages : dict[str, int]
        Messages per topic in the bag.
    height_rms_error, height_max_error : float
        [m] true height minus the controller's setpoint, over closed-loop samples.
    ground_force_fit, drag_force_fit : float
        [%] NRMSE fit of the observer's Fg and Fd against /evie/truth, matched by stamp.
    height_fit : float
        [%] the same for the estimated height.
    escapes : int
        Number of times the true height crossed ``escape_height`` upward.
    max_height : float
        [m] largest true height.
    complete : bool
        False when the bag was recovered from a killed recorder.
    ground_force_coverage, drag_force_coverage : float
        [-] share of the true Fg and Fd inside the estimates' +-2 sigma band (NaN without
        bands: a bag recorded before estimates carried them).
    mismatch_share : float
        [-] share of the estimates the model check flagged MISMATCH.
    first_mismatch : float
        [s] from the first /evie/truth sample to the first MISMATCH estimate (NaN: none).
    sensor_faults : dict[str, int]
        /evie/truth samples whose gap-sensor sample had each fault (``spike``, ``dropout``,
        ``stuck``, ``bias``, ``capped``; empty for a bag whose truth does not say).
    measured_error_rms, measured_error_max : float
        [m] the measured minus the true height, over the samples with a reading.
    """

    duration: float
    messages: dict[str, int]
    height_rms_error: float
    height_max_error: float
    ground_force_fit: float
    drag_force_fit: float
    height_fit: float
    escapes: int
    max_height: float
    escape_height: float
    complete: bool
    compared: dict[str, tuple[float, float]] = field(default_factory=dict)
    ground_force_coverage: float = math.nan
    drag_force_coverage: float = math.nan
    mismatch_share: float = math.nan
    first_mismatch: float = math.nan
    sensor_faults: dict[str, int] = field(default_factory=dict)
    measured_error_rms: float = math.nan
    measured_error_max: float = math.nan

    def table(self) -> str:
        """The metrics as a markdown table."""
        rows = [
            ("duration", f"{self.duration:.2f} s"),
            ("height error RMS", _mm(self.height_rms_error)),
            ("height error max", _mm(self.height_max_error)),
        ]
        own = ", the run's observer" if self.compared else ""
        rows += [(f"Fg estimate fit{own}", _pct(self.ground_force_fit)),
                 (f"Fd estimate fit{own}", _pct(self.drag_force_fit))]
        for label, (fg, fd) in self.compared.items():
            rows += [(f"Fg estimate fit, {label}", _pct(fg)),
                     (f"Fd estimate fit, {label}", _pct(fd))]
        if self.sensor_faults:
            faults = ", ".join(f"{k} {n}" for k, n in self.sensor_faults.items() if n)
            rows += [("sensor faults (samples, /evie/truth)", faults or "none"),
                     ("measured minus true height RMS / max",
                      f"{_mm(self.measured_error_rms)} / {_mm(self.measured_error_max)}")]
        rows += [
            ("Fg +-2 sigma band holds the truth", _pct(100 * self.ground_force_coverage)),
            ("Fd +-2 sigma band holds the truth", _pct(100 * self.drag_force_coverage)),
            ("estimates MISMATCH (model check)", _pct(100 * self.mismatch_share)),
            ("first MISMATCH", "none" if not math.isfinite(self.first_mismatch)
             else f"{self.first_mismatch:.2f} s"),
            ("height estimate fit", _pct(self.height_fit)),
            (f"escapes (h > {self.escape_height * 1e3:.0f} mm)", str(self.escapes)),
            ("max height", _mm(self.max_height)),
            ("bag complete", "yes" if self.complete else "no (recovered)"),
        ]
        lines = ["| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in rows]
        return "\n".join(lines)


def _mm(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * 1e3:.3f} mm"


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.1f} %"


def _finite_fit(y: np.ndarray, y_hat: np.ndarray) -> float:
    """NRMSE fit [%] over the finite pairs; NaN if fewer than two or y is constant."""
    ok = np.isfinite(y) & np.isfinite(y_hat)
    if ok.sum() < 2:
        return math.nan
    return _fit(y[ok], y_hat[ok])[0]


def _matched(truth_ns: np.ndarray, est_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into truth and estimate of samples with the same stamp."""
    _, ti, ei = np.intersect1d(truth_ns, est_ns, assume_unique=False, return_indices=True)
    return ti, ei


def setpoint_in_force(truth, pump) -> np.ndarray:
    """[m] the controller's setpoint at each /evie/truth sample: that of the last pump
    command stamped at or before it (NaN before the first, and for open-loop commands)."""
    idx = np.searchsorted(pump.stamp_ns, truth.stamp_ns, side="right") - 1
    return np.where(idx >= 0, pump["height_setpoint"][np.clip(idx, 0, None)], math.nan)


def run_metrics(arrays, escape_height: float = ESCAPE_HEIGHT,
                compare: Mapping[str, Any] | None = None) -> RunMetrics:
    """Compute :class:`RunMetrics` from :func:`evie_bag.read_arrays` output (and the
    estimates of other observers on the same run, by label)."""
    nan = math.nan
    truth = arrays.get(TRUTH)
    messages = {topic: len(a) for topic, a in arrays.items()}
    duration = rms = emax = fg = fd = fh = hmax = nan
    trust = {}
    escapes = 0
    if truth is not None and len(truth):
        t_ns = truth.stamp_ns
        h = truth["height"]
        duration = float((t_ns[-1] - t_ns[0]) * 1e-9)
        hmax = float(np.nanmax(h))
        above = h > escape_height
        escapes = int(np.count_nonzero(above[1:] & ~above[:-1]) + int(above[0]))
        pump = arrays.get(PUMP)
        if pump is not None and len(pump) and "height_setpoint" in pump:
            err = h - setpoint_in_force(truth, pump)
            err = err[np.isfinite(err)]
            if err.size:
                rms = float(np.sqrt(np.mean(err ** 2)))
                emax = float(np.max(np.abs(err)))
        est = arrays.get(ESTIMATE)
        if est is not None and len(est):
            ti, ei = _matched(t_ns, est.stamp_ns)
            if ti.size:
                fg = _finite_fit(truth["ground_force"][ti], est["ground_force"][ei])
                fd = _finite_fit(truth["drag_force"][ti], est["drag_force"][ei])
                fh = _finite_fit(h[ti], est["height"][ei])
                trust = _trust(truth, est, ti, ei)
    compared = {}
    for label, other in (compare or {}).items():
        ti, ei = _matched(truth.stamp_ns, other.stamp_ns) if truth is not None else ([], [])
        compared[label] = ((_finite_fit(truth["ground_force"][ti], other["ground_force"][ei]),
                            _finite_fit(truth["drag_force"][ti], other["drag_force"][ei]))
                           if len(ti) else (nan, nan))
    return RunMetrics(duration, messages, rms, emax, fg, fd, fh, escapes, hmax, escape_height,
                      bool(arrays.complete), compared, **trust, **_sensor_faults(truth))


def _trust(truth, est, ti: np.ndarray, ei: np.ndarray) -> dict[str, float]:
    """The bands' coverage and the model check's flags of matched estimates."""
    out: dict[str, float] = {}
    for force, name in (("ground_force", "fg"), ("drag_force", "fd")):
        std = f"{force}_std"
        if std in est:
            band = _band(name, truth[force][ti], est[force][ei], est[std][ei])
            out[f"{force}_coverage"] = band[f"{name}_band_coverage"]
    if "status" in est:
        share, first = _flagged(np.asarray(est["status"]))
        out["mismatch_share"] = share
        out["first_mismatch"] = (float((est.stamp_ns[first] - truth.stamp_ns[0]) * 1e-9)
                                 if first is not None else math.nan)
    return out


def _sensor_faults(truth) -> dict[str, Any]:
    """Samples per gap-sensor fault, and the RMS and largest measured-minus-true height [m]
    (nothing for a bag recorded before /evie/truth carried them)."""
    from evie_sim_node.sensor_faults import FAULT_NAMES

    if truth is None or not len(truth) or "sensor_fault" not in truth:
        return {}
    bits = truth["sensor_fault"].astype(np.int64)
    out: dict[str, Any] = {"sensor_faults": {name: int(np.count_nonzero(bits & bit))
                                             for bit, name in FAULT_NAMES.items()}}
    err = truth["measured_height_error"]
    err = err[np.isfinite(err)]
    if err.size:
        out["measured_error_rms"] = float(np.sqrt(np.mean(err**2)))
        out["measured_error_max"] = float(np.max(np.abs(err)))
    return out
