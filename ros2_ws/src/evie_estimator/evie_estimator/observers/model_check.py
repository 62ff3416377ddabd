"""Online check of the model against the robot: a windowed test of the innovations.

When the model fits, the innovations normalised by their variance (``ErrorModel``:
the filter's ``S`` plus the model's held-out innovation error) scatter like unit noise; when
the robot differs from its model (a worn pump, another surface) the observer mispredicts
every transient the robot goes through, and they scatter more. At rest the estimator's
unknown-force state explains most changes (a lighter robot and a stronger suction look the
same there), and an unknown force step (a payload) biases the innovations for a while,
a bias that decays as the estimator takes the force in, without spreading them. So the
statistic is the scatter about the window's own straight line,

    T[k] = sum_{i in window} ||z_i - (zbar + zdot tau_i)||^2,   z_i = nu_i / sqrt(var_nu_i),

over the last ``W`` samples (2 channels, ``tau_i`` the sample's time from the window's centre,
``zbar``, ``zdot`` each channel's least-squares line): a bias from an unknown force and its
decay do not count (measured: a 40 % heavier payload put on mid-run raised the scatter about
the mean to 1.15 times the threshold, about the line to less), a misfit of the dynamics does.
With unit Gaussian z it is chi^2 with 2 (W - 2) dof. The real innovations
are heavier-tailed and correlated, so identify measures T's null distribution on held-out
data (``ErrorModel.check``), and the threshold is its quantile at the tail probability a
window may have for the false-alarm rate asked for,

    p = rate [1/h] * window [s] / 3600 s       (one alarm per hour: p = 2.8e-4 at 1 s):

beyond the held-out 99th percentile, an exponential tail (``q99 + tail ln(0.01 / p)``, tail
the mean excess over q99), where the data are too few for the quantile itself; without
those, the scaled chi^2 with the held-out mean and variance (Satterthwaite), ``a chi^2_nu``,
``a = var / (2 mean)``, ``nu = 2 mean^2 / var``; without any, the Gaussian one.

An alarm also comes when the robot has been outside the region the model was identified on
for a whole window (pinned to the surface, or off its film): no model of the film holds
there. A sample outside it, and the ``AFTER_REGION`` seconds after one, count for that rule
only: their innovations enter the window as zero (a push pressing the robot into contact and
its rebound are not a misfit of the film's dynamics; measured on 30 nominal closed loops of
benchmarks/bench_trust.py: the two runs whose 4.8 and 5.0 N pushes reached contact took the
scatter to 1.17 and 1.39 times the threshold with those samples, 0.83 and 0.90 without, and
no mismatch case moved). With ``outside_voltage`` ``skip`` a sample whose pump voltage lies
outside the voltages identify saw counts as outside the region too (``input_band``). The
check starts once a window has filled after the filter's start (its own start-up transient
is not the robot's) and ``warmup`` has passed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from evie_estimator.errors import ObserverDesignError
from evie_ros_common.robot import narrow_voltages

__all__ = ["CheckConfig", "ModelCheck", "null_moments", "window_statistics", "CLIP",
           "AFTER_REGION", "OUTSIDE_VOLTAGE", "VOLTAGE_MARGIN", "input_band", "tau_squares"]

#: Largest contribution of one normalised innovation channel to T [-]: a single wild sample
#: (a sensor fault the gate let through) is not a window of misfit.
CLIP = 25.0
#: [s] after a sample outside the identified region its innovations are not judged either.
AFTER_REGION = 0.5
#: What the check does with a sample whose pump voltage lies outside the voltages the model
#: was identified on (``CheckConfig.outside_voltage``).
OUTSIDE_VOLTAGE = ("auto", "judge", "skip")
#: [V] how far past the identified voltages a command still counts as inside them.
VOLTAGE_MARGIN = 0.25


@dataclass(frozen=True)
class CheckConfig:
    """Settings of the online model check.

    Attributes
    ----------
    false_alarm_rate : float
        [1/h] alarms per hour of running with a model that fits; the window's threshold
        follows from it. 0 switches the check off.
    window : float
        [s] length of the sliding window.
    warmup : float
        [s] after the filter starts (or restarts on a new time line), no alarm for this long
        (and not before a whole window has filled).
    outside_voltage : str
        ``judge``: every sample's innovations count. ``skip``: a sample whose pump voltage
        lies more than ``VOLTAGE_MARGIN`` outside ``voltage_region`` counts as outside the
        identified region (not judged; a whole window of them alarms ``out_of_region``):
        a model identified on a narrow voltage range mispredicts where the controller
        drives the pump beyond it (docs/trust.md, Measured). ``auto``: ``skip`` for a
        model whose voltages fall short of a closed loop's
        (``evie_ros_common.robot.narrow_voltages``), ``judge`` for the others.
    voltage_region : (float, float) or None
        [V] the pump voltages the model was identified on (the model file's
        ``source.operating_region.voltage``); None: unknown, every sample is judged.
    """

    false_alarm_rate: float = 10.0
    window: float = 1.0
    warmup: float = 4.0
    outside_voltage: str = "auto"
    voltage_region: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.false_alarm_rate) and self.false_alarm_rate >= 0):
            raise ObserverDesignError(f"false_alarm_rate must be >= 0 per hour, got "
                                      f"{self.false_alarm_rate}")
        if not (math.isfinite(self.window) and self.window > 0):
            raise ObserverDesignError(f"check window must be > 0 s, got {self.window}")
        if not (math.isfinite(self.warmup) and self.warmup >= 0):
            raise ObserverDesignError(f"check warmup must be >= 0 s, got {self.warmup}")
        if self.outside_voltage not in OUTSIDE_VOLTAGE:
            raise ObserverDesignError(f"outside_voltage must be one of "
                                      f"{', '.join(OUTSIDE_VOLTAGE)}, got "
                                      f"{self.outside_voltage!r}")


def input_band(config: CheckConfig, inputs: tuple[str, ...], k_thrust: float
               ) -> tuple[int, float, float] | None:
    """The model input the check's voltage region bounds, and its bounds: ``(index, low,
    high)`` in the input's units (thrust ``k_T V^2`` [N], or voltage [V]), the identified
    voltages widened by ``VOLTAGE_MARGIN``; None when every sample is judged
    (``outside_voltage`` ``judge``, or ``auto`` on a model identified on a closed loop's
    range; no region known; no pump input)."""
    if config.outside_voltage == "judge" or config.voltage_region is None:
        return None
    lo, hi = config.voltage_region
    if config.outside_voltage == "auto" and not narrow_voltages(lo, hi):
        return None
    lo, hi = max(0.0, lo - VOLTAGE_MARGIN), hi + VOLTAGE_MARGIN
    if "thrust" in inputs:
        return inputs.index("thrust"), k_thrust * lo * lo, k_thrust * hi * hi
    if "voltage" in inputs:
        return inputs.index("voltage"), lo, hi
    return None


def tau_squares(samples: int) -> float:
    """``sum tau_i^2`` over a window of ``samples`` (tau from the window's centre)."""
    return samples * (samples * samples - 1) / 12.0


def excluded(out_of_region: NDArray[np.bool_], after: int) -> NDArray[np.bool_]:
    """The samples the statistic does not judge: outside the region, or within ``after``
    samples after such a sample."""
    out = np.asarray(out_of_region, dtype=bool).copy()
    for k in np.nonzero(out_of_region)[0]:
        out[k:k + after + 1] = True
    return out


def window_statistics(z: NDArray[np.float64], samples: int,
                      out_of_region: NDArray[np.bool_] | None = None,
                      after: int = 0) -> NDArray[np.float64]:
    """T of every full window of ``samples`` rows of normalised innovations ``z`` (N, 2)
    (module docstring; each channel clipped at ``sqrt(CLIP)``, zero where not finite and
    where ``out_of_region`` or up to ``after`` samples after it), as :class:`ModelCheck`
    computes it sample by sample."""
    z = np.asarray(z, dtype=float)
    if len(z) < samples:
        return np.zeros(0)
    zc = np.clip(np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0), -math.sqrt(CLIP),
                 math.sqrt(CLIP))
    if out_of_region is not None:
        zc[excluded(out_of_region, after)] = 0.0
    i = np.arange(len(zc), dtype=float)[:, None]
    c0 = np.vstack([np.zeros(2), np.cumsum(zc, axis=0)])
    c1 = np.vstack([np.zeros(2), np.cumsum(i * zc, axis=0)])
    c2 = np.concatenate([[0.0], np.cumsum(np.sum(zc * zc, axis=1))])
    s0 = c0[samples:] - c0[:-samples]
    s1 = c1[samples:] - c1[:-samples]
    s2 = c2[samples:] - c2[:-samples]
    centre = (np.arange(samples - 1, len(zc), dtype=float) - (samples - 1) / 2.0)[:, None]
    st = s1 - centre * s0  # sum of tau z
    return (s2 - np.sum(s0 * s0, axis=1) / samples
            - np.sum(st * st, axis=1) / tau_squares(samples))


def null_moments(samples: int) -> tuple[float, float]:
    """Mean and variance of T for unit Gaussian innovations: chi^2 with 2 (W - 2) dof."""
    dof = 2.0 * (samples - 2)
    return dof, 2.0 * dof


class ModelCheck:
    """The windowed innovation check of one observer (module docstring).

    Parameters
    ----------
    config : CheckConfig
    dt : float
        [s] the model's sample time.
    null : mapping, optional
        ``ErrorModel.check``: ``windows`` (window lengths [samples]), ``mean`` and ``var``
        (T's moments at each, on held-out data). Missing: the moments of unit Gaussian
        innovations (``null_moments``), and ``calibrated`` is False.
    """

    def __init__(self, config: CheckConfig, dt: float, null: Mapping | None = None) -> None:
        self.config = config
        self.samples = max(3, int(round(config.window / dt)))
        self._after = int(round(AFTER_REGION / dt))
        self._unjudged = 0  # samples still to come that are not judged
        self._warmup = max(self.samples, int(round(config.warmup / dt)))
        mean, var, self.calibrated = self._moments(null)
        self.null_mean, self.null_var = mean, var
        self.threshold = self._threshold(mean, var, config.false_alarm_rate, config.window,
                                         self._tail(null))
        # the window as rings (the newest at (i - 1) % W), and its sums: z_h, z_w, k z_h,
        # k z_w (k the place in the window, 0 the oldest), |z|^2; the sums are recomputed
        # from the rings once a window (no drift from adding and taking off for hours)
        w = self.samples
        self._zh, self._zw, self._out = [0.0] * w, [0.0] * w, [False] * w
        self._cap = math.sqrt(CLIP)
        self._tau_squares = tau_squares(w)
        self._reset_window()
        self.statistic = 0.0
        self.alarm = False
        self.reason = ""
        self.alarms = 0          # alarms raised (rising edges)
        self.flagged = 0         # updates in alarm
        self.checked = 0         # updates past the warm-up

    def _moments(self, null: Mapping | None) -> tuple[float, float, bool]:
        """T's null mean and variance at this window: the held-out ones interpolated (log
        in the window length; scaled beyond them), else the Gaussian ones."""
        if null and null.get("windows"):
            w = np.asarray(null["windows"], dtype=float)
            m = np.asarray(null["mean"], dtype=float)
            v = np.asarray(null["var"], dtype=float)
            if w.size == m.size == v.size and np.all(w > 1) and np.all(m > 0) and np.all(v > 0):
                x = math.log(self.samples)
                # per-sample mean and variance change slowly with W: interpolate those
                mean = float(np.interp(x, np.log(w), m / w)) * self.samples
                var = float(np.interp(x, np.log(w), v / w)) * self.samples
                return mean, var, True
        mean, var = null_moments(self.samples)
        return mean, var, False

    def _tail(self, null: Mapping | None) -> tuple[float, float] | None:
        """The held-out q99 and tail scale at this window (interpolated per sample, as the
        moments), or None."""
        if not (null and null.get("q99") and null.get("tail")):
            return None
        w = np.asarray(null["windows"], dtype=float)
        x = math.log(self.samples)
        q99 = float(np.interp(x, np.log(w), np.asarray(null["q99"], dtype=float) / w))
        tail = float(np.interp(x, np.log(w), np.asarray(null["tail"], dtype=float) / w))
        return q99 * self.samples, tail * self.samples

    @staticmethod
    def _threshold(mean: float, var: float, rate: float, window: float,
                   tail: tuple[float, float] | None = None) -> float:
        if rate <= 0:
            return math.inf
        p = min(0.5, rate * window / 3600.0)
        if tail is not None and p < 0.01:
            q99, scale = tail
            return float(q99 + scale * math.log(0.01 / p))
        a, dof = var / (2.0 * mean), 2.0 * mean * mean / var
        return float(a * stats.chi2.isf(p, dof))

    def _reset_window(self) -> None:
        w = self.samples
        self._zh[:], self._zw[:], self._out[:] = [0.0] * w, [0.0] * w, [False] * w
        self._s = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._i = 0  # updates since the window started
        self._n_out = 0
        self._unjudged = 0  # samples still to come that are not judged
        self._since_start = 0

    def restart(self) -> None:
        """Forget the window (the filter restarted): the warm-up begins again."""
        self._reset_window()
        self.statistic = 0.0
        self.alarm = False
        self.reason = ""

    def _recompute(self) -> None:
        """The window's sums afresh from the rings (k = 0 the oldest sample)."""
        w, i = self.samples, self._i
        order = [(i + k) % w for k in range(w)]
        zh = [self._zh[j] for j in order]
        zw = [self._zw[j] for j in order]
        self._s = [sum(zh), sum(zw), sum(k * v for k, v in enumerate(zh)),
                   sum(k * v for k, v in enumerate(zw)),
                   sum(a * a + b * b for a, b in zip(zh, zw, strict=True))]

    def update(self, z_h: float, z_w: float, out_of_region: bool = False) -> bool:
        """Take the normalised innovations of one filtered sample (and whether its update
        left the identified region); returns whether the check is in alarm."""
        cap = self._cap
        judged = self._unjudged == 0 and not out_of_region
        if out_of_region:
            self._unjudged = self._after
        elif not judged:
            self._unjudged -= 1
        zh = (z_h if -cap <= z_h <= cap else (cap if z_h > cap else -cap)) \
            if judged and z_h == z_h else 0.0  # (NaN != NaN: not finite, not judged)
        zw = (z_w if -cap <= z_w <= cap else (cap if z_w > cap else -cap)) \
            if judged and z_w == z_w else 0.0
        w, i, s = self.samples, self._i, self._s
        j = i % w
        n = min(i, w)  # samples in the window before this one
        if n == w:  # the oldest leaves: every other sample's place moves down by one
            oh, ow = self._zh[j], self._zw[j]
            s[0] -= oh
            s[1] -= ow
            s[2] -= s[0]
            s[3] -= s[1]
            s[4] -= oh * oh + ow * ow
            self._n_out -= self._out[j]
            n -= 1
        self._zh[j], self._zw[j], self._out[j] = zh, zw, out_of_region
        s[0] += zh
        s[1] += zw
        s[2] += n * zh
        s[3] += n * zw
        s[4] += zh * zh + zw * zw
        self._n_out += out_of_region
        n += 1
        self._i = i + 1
        if self._i % w == 0:
            self._recompute()
        self._since_start += 1
        centre = (n - 1) / 2.0
        th, tw = s[2] - centre * s[0], s[3] - centre * s[1]
        tau2 = self._tau_squares if n == w else tau_squares(n)
        trend = (th * th + tw * tw) / tau2 if n > 1 else 0.0
        stat = s[4] - (s[0] * s[0] + s[1] * s[1]) / n - trend
        self.statistic = stat if stat > 0.0 else 0.0
        was = self.alarm
        self.alarm, self.reason = False, ""
        if self._since_start >= self._warmup:
            self.checked += 1
            if self._n_out >= self.samples:
                self.alarm, self.reason = True, "out_of_region"
            elif self.statistic > self.threshold:
                self.alarm, self.reason = True, "innovations"
        self.flagged += self.alarm
        self.alarms += self.alarm and not was
        return self.alarm

    @property
    def ready(self) -> bool:
        """True once the warm-up has passed (the check judges from then on)."""
        return self._since_start >= self._warmup

    @property
    def ratio(self) -> float:
        """``T / threshold`` of the last update (>= 1: in alarm by the innovations)."""
        return self.statistic / self.threshold if self.threshold > 0 else math.inf
