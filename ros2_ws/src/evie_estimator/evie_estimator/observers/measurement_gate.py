"""Robust measurement handling between the gap sensor and an observer: a spike told from a
real change, a stuck sensor, a sample without an echo.

Each sample is first filtered on trial (the estimator's ``update``; ``restore`` of its
``snapshot`` takes it back), which gives its innovation ``nu = y - C X-`` [m, m/s]. The gate
measures it per channel against the sensor's noise and the recent innovation scale,

    q = (nu_h / (sigma_h s_h))^2 + (nu_w / (sigma_w s_w))^2,

chi^2 with 2 dof when the model holds (``q > 25`` has probability 3.7e-6). The height's
scale ``s_h`` is the median ``|nu_h| / sigma_h`` of the last ``scale_window`` kept samples
over the Gaussian's 0.6745, at least 1: where the model fits worse (near the surface its
height predictions are 0.2 to 0.4 mm off for a while) every innovation is larger, and a spike
still stands out. The velocity's ``s_w`` follows the height's but only up to
``push_scale``: the velocity is the slope of 20 readings and carries every spike among them
(a fifth of the samples at 1 % spikes), so a scale learnt from the velocities kept would
follow the spikes it lets in (measured: it grew to 14 within 0.1 s); the height, one reading,
says when the model is off.
A known external force is in the prediction already (a model input), but a push is where the
model fits worst (on the shipped closed loop, velocity innovations of 10 sigma as a 5 N push
presses the body into the surface, against about 1 in free flight): from a change of the
known force by more than ``push_change`` until ``push_hold`` after the last such change,
both scales are at least ``push_scale`` (3.5: the contact's samples need about 3, q = 26 at
3 on one seed of eight; the spikes of those 0.4 s pass the more, the larger it is).

- **Spike or real change.** A sample with ``q <= spike_gate`` is filtered. One above is a
  *suspect*, held until the next sample judges it. Meanwhile it is filtered on its height
  alone (the velocity replaced by its prediction) when the height passes the gate: the
  velocity, a slope over 20 readings, carries every spike of its window, the height only its
  newest reading (measured on the shipped closed loop: an oracle that predicts every sample
  with a spike loses up to 51 points of Fd fit, one that keeps their heights none). Otherwise
  it is predicted. Had the suspect been real (a push, a buoyancy change, a bias step: they
  move the velocity and the following readings the same way), the next height, seen from
  that held state, would be off by ``m``: the suspect's velocity innovation carried one step,
  ``nu_w dt``, plus its height innovation when that was not taken, ``nu_h``; had it been a
  spike, by nothing. With the height's noise ``sigma = sigma_h s_h`` the log-likelihood ratio
  of the two is ``(e^2 - (e - m)^2) / (2 sigma^2)`` for the next height innovation ``e``;
  above ``CONFIRM_LLR`` the suspect was real (``changes_confirmed``): it is filtered whole
  after all and the next sample is judged again after it; else it was a spike
  (``spikes_rejected``; ``heights_kept`` counts the suspects whose height was filtered). A
  height jump the suspect's own velocity cannot have made (``KINEMATIC``) is never real. A
  confirmed change goes on for a while (the filter catches up over many samples): until the
  innovations are back within the gate, the samples that move the same way are filtered at
  once. The sample after a spike is a suspect from 2 sigma the other way (``TAIL_Q``). A
  suspect with no sample one step after it stays a spike. After ``max_rejections`` suspects
  in a row a sample is filtered whatever it says (``gate_forced``): the gate never blinds
  the observer for long.
- **Stuck.** ``stuck_samples`` heights in a row within ``stuck_tolerance`` of each other are
  a stuck sensor (Gaussian noise of sigma gives two readings within ``d`` with probability
  about ``d / (sigma sqrt(pi))``: 0 for bit-identical floats, 1 % for ``d = 0.9 um`` at
  0.05 mm); from the last of them on the samples are predicted until a height differs
  (``stuck_rejected``), and for the slope's 20 ms after that filtered on their height alone
  (their velocities still hold frozen readings: 130 mm/s off at a 1.4 mm jump). A reading
  capped at the sensor's maximum range repeats too.
- **No echo.** A sample whose height is ``+inf`` (REP 117's "no return") is a missing
  sample: ``ObserverRuntime`` predicts it without an update and counts it here (``no_echo``).

While every sample is refused (``blind_ns`` beyond the runtime's ``sensor_timeout``) the
estimates are STALE, as without samples. ``recent`` keeps the latest verdicts by stamp.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_ros_common.robot import HEIGHT_NOISE, RANGE_RATE_HZ, SLOPE_WINDOW, VELOCITY_NOISE

__all__ = ["GateConfig", "MeasurementGate", "GATE_COUNTS", "VERDICTS", "CONFIRM_LLR",
           "MEDIAN_ABS"]

#: The gate's counters (``ObserverRuntime.counts`` and the observer's /diagnostics).
GATE_COUNTS = ("spikes_rejected", "heights_kept", "changes_confirmed", "gate_forced",
               "stuck_rejected", "no_echo")
#: What ``recent`` records of a sample the gate did not simply filter.
VERDICTS = ("spike", "confirmed", "forced", "stuck")
#: Verdicts kept in ``recent``.
RECENT = 4096
#: [ns] how long a reading stays in the velocity's slope window (20 readings at 1 kHz): after
#: a stuck run ends, the velocities of this long still hold frozen readings.
SLOPE_SPAN_NS = round(SLOPE_WINDOW / RANGE_RATE_HZ * 1e9)
#: Median of |z| for a standard Gaussian z.
MEDIAN_ABS = 0.6745
#: Log-likelihood ratio of "real" over "spike", from the next height, above which a suspect
#: is real: odds of e^2 = 7.4 to 1, since spikes are far more common than unknown pushes. A
#: velocity-only spike whose real counterpart would have moved the height by m = 2.6 sigma
#: passes it 2 % of the time; a 1.5 N push (m about 3 sigma after one step) scores about 7.
CONFIRM_LLR = 2.0
#: A real change moves the height innovation from one sample to the next at most by twice
#: the velocity innovation times dt (the velocity changed within the step) plus this many
#: height sigmas: a suspect whose height jumped further (two multipath readings in a row,
#: 5 mm each, with a velocity of 70 mm/s) is a spike whatever the next height says.
KINEMATIC = 5.0
#: The sample after a spike is a suspect when its velocity innovation has the opposite sign
#: and exceeds this many sigma squared (2 sigma): the slope of 20 readings at 1 kHz holds a
#: reading in two 100 Hz samples, weighted (i - 9.5) and (i - 19.5) at its position i.
TAIL_Q = 4.0


@dataclass(frozen=True)
class GateConfig:
    """Thresholds of :class:`MeasurementGate`.

    Attributes
    ----------
    spike_gate : float
        ``q`` (chi^2, 2 dof, module docstring) above which a sample is a suspect; 0 turns
        the spike gate off.
    scale_window : int
        Kept samples whose median height innovation sets the height's recent scale.
    max_rejections : int
        Suspects in a row after which a sample is filtered anyway.
    stuck_samples : int
        Heights in a row within ``stuck_tolerance`` that make a stuck sensor; 0 = off.
    stuck_tolerance : float
        [m] largest difference of two heights that counts as the same reading.
    height_sigma, velocity_sigma : float
        [m], [m/s] the sensor's noise, the unit of each channel's innovation.
    push_change : float
        [N] a change of the known external force by more than this opens a push window.
    push_hold : float
        [s] how long after the last such change the window stays open.
    push_scale : float
        Least scale of each channel in a push window.
    """

    spike_gate: float = 25.0
    scale_window: int = 10
    max_rejections: int = 5
    stuck_samples: int = 3
    stuck_tolerance: float = 0.0
    height_sigma: float = HEIGHT_NOISE
    velocity_sigma: float = VELOCITY_NOISE
    push_change: float = 0.2
    push_hold: float = 0.3
    push_scale: float = 3.5

    def __post_init__(self) -> None:
        for name in ("spike_gate", "stuck_tolerance", "push_change", "push_hold"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        for name in ("height_sigma", "velocity_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.push_scale) and self.push_scale >= 1.0):
            raise ValueError(f"push_scale must be >= 1, got {self.push_scale}")
        if self.max_rejections < 1 or self.scale_window < 1 or self.stuck_samples < 0 \
                or self.stuck_samples == 1:
            raise ValueError(f"max_rejections and scale_window must be >= 1 and stuck_samples "
                             f"0 or >= 2, got {self.max_rejections}, {self.scale_window}, "
                             f"{self.stuck_samples}")


@dataclass(frozen=True)
class _Suspect:
    before: Any              # the estimator's snapshot at the suspect's prior
    y: tuple[float, float]
    u: NDArray[np.float64]
    stamp_ns: int
    nu: NDArray[np.float64]  # its innovation [m, m/s]
    sigma: float             # [m] the height's noise it was held with
    moved: float             # [m] how far the next height would be off were it real
    possible: bool           # whether a body could have made its height innovation
    tail: bool = False       # held as the sample after a spike


class MeasurementGate:
    """Decides, sample by sample, whether an estimator filters a measurement or predicts it.

    Parameters
    ----------
    config : GateConfig
    dt : float
        The estimator's step [s]: a suspect is judged by the sample one step after it.
    """

    def __init__(self, config: GateConfig, dt: float) -> None:
        self.config = config
        self._dt = dt
        self._dt_ns = round(dt * 1e9)
        self._counts = dict.fromkeys(GATE_COUNTS, 0)
        self.recent: deque[tuple[int, str]] = deque(maxlen=RECENT)
        self.reset()

    def reset(self) -> None:
        """Forget the held suspect, the scales and the stuck run, and take the next sample as
        it comes (a new time line, a new estimator, a prediction so long that the model has
        forgotten its state); the counts stay."""
        self._suspect: _Suspect | None = None
        self._rejected_run = 0
        self._last_height = math.nan
        self._same = 0
        self._newest: int | None = None
        self._kept: int | None = None
        self._sizes: deque[float] = deque(maxlen=self.config.scale_window)  # |nu_h| / sigma_h
        self._force = math.nan  # the known external force of the last sample [N]
        self._push_until: int | None = None  # end of the push window [ns]
        self._scales = (1.0, 1.0)
        self._start = True
        self._change = 0.0  # the direction of a confirmed change in progress (+-1, 0: none)
        self._slope_blind_until = -1  # [ns] the velocities up to then hold stuck readings
        self._last_nu_h = 0.0  # [m] the height innovation of the last sample kept
        self.kept = self.fresh = True

    # -- read-only state -------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Samples per verdict (:data:`GATE_COUNTS`)."""
        return dict(self._counts)

    @property
    def blind_ns(self) -> int:
        """[ns] from the last sample kept to the newest one judged (0 when that was kept)."""
        if self._newest is None or self._kept is None:
            return 0
        return self._newest - self._kept

    @property
    def scales(self) -> tuple[float, float]:
        """The height and velocity scales the last sample was measured with (>= 1)."""
        return self._scales

    def no_echo(self) -> None:
        """Count a sample without an echo (the runtime predicts it)."""
        self._counts["no_echo"] += 1

    # -- the pieces ------------------------------------------------------------------------
    def _verdict(self, stamp_ns: int, kind: str, count: str) -> None:
        self._counts[count] += 1
        self.recent.append((stamp_ns, kind))

    def _size(self, nu: ArrayLike) -> tuple[float, float]:
        cfg = self.config
        return abs(float(nu[0])) / cfg.height_sigma, abs(float(nu[1])) / cfg.velocity_sigma

    def _q(self, nu: ArrayLike) -> float:
        zh, zw = self._size(nu)
        sh, sw = self._scales
        return (zh / sh) ** 2 + (zw / sw) ** 2


    def _set_scales(self, stamp_ns: int, force: float | None) -> None:
        """Each channel's scale at this sample (module docstring)."""
        cfg = self.config
        if force is not None and math.isfinite(force):
            if abs(force - self._force) > cfg.push_change or (
                    math.isnan(self._force) and abs(force) > cfg.push_change):
                self._push_until = stamp_ns + round(cfg.push_hold * 1e9)
            self._force = force
        least = cfg.push_scale if (self._push_until is not None
                                   and stamp_ns <= self._push_until) else 1.0
        height = float(np.median(self._sizes)) / MEDIAN_ABS if self._sizes else 1.0
        self._scales = (max(least, height), max(least, min(height, self.config.push_scale)))

    def _keep(self, stamp_ns: int, X: NDArray[np.float64], nu: ArrayLike
              ) -> NDArray[np.float64]:
        self._sizes.append(self._size(nu)[0])
        self._last_nu_h = float(nu[0])
        self._rejected_run = 0
        self._kept = stamp_ns
        self.kept = self.fresh = True
        return X

    def _stuck(self, height: float, stamp_ns: int) -> bool:
        cfg = self.config
        if abs(height - self._last_height) <= cfg.stuck_tolerance:
            self._same += 1
        else:
            if 0 < cfg.stuck_samples <= self._same:  # a stuck run just ended
                self._slope_blind_until = stamp_ns + SLOPE_SPAN_NS
            self._same = 1
        self._last_height = height
        return 0 < cfg.stuck_samples <= self._same

    # -- one sample ------------------------------------------------------------------------
    def filter(self, obs: Any, ym: ArrayLike, u: ArrayLike, stamp_ns: int,
               force: float | None = None) -> NDArray[np.float64]:
        """Filter, half-filter or predict the sample ``ym = [h, w]`` stamped ``stamp_ns`` on
        ``obs``, an ``observers.estimates.Estimator`` at that sample's prior, under input ``u``;
        ``force`` [N] is the known external force of the sample (None without one).

        Returns the estimate ``X^ = [h, w, Fg, Fd]`` with the estimator advanced to the next
        sample: filtered whole (``kept``), filtered on its height alone (a suspect whose
        height passes the gate: ``fresh`` but not ``kept``), or predicted.
        """
        y = (float(ym[0]), float(ym[1]))
        u = np.asarray(u, dtype=float)
        self._set_scales(stamp_ns, force)
        self._newest = stamp_ns
        if self._kept is None:
            self._kept = stamp_ns
        suspect, self._suspect = self._suspect, None
        if suspect is not None and stamp_ns - suspect.stamp_ns != self._dt_ns:
            self._verdict(suspect.stamp_ns, "spike", "spikes_rejected")  # nothing to judge by
            suspect = None
        if self._stuck(y[0], stamp_ns):
            if suspect is not None:
                self._verdict(suspect.stamp_ns, "spike", "spikes_rejected")
            self._verdict(stamp_ns, "stuck", "stuck_rejected")
            self._rejected_run = 0
            self._change = 0.0
            self.kept = self.fresh = False
            return obs.predict(u)
        if stamp_ns < self._slope_blind_until:
            # frozen readings are still in this velocity's slope: its height alone (the
            # prediction drifted while the sensor was stuck, so no gate either)
            if suspect is not None:
                self._verdict(suspect.stamp_ns, "spike", "spikes_rejected")
            self._counts["heights_kept"] += 1
            self._kept, self.kept, self.fresh = stamp_ns, False, True
            return obs.update((y[0], float(obs.prior(u)[1])), u)
        before = obs.snapshot()
        X = obs.update(y, u)
        if self._start:  # no prediction to judge it by
            self._start = False
            return self._keep(stamp_ns, X, obs.innovation)
        if suspect is not None and self._real(obs, suspect):
            obs.restore(suspect.before)  # filter the suspect whole, then this sample after it
            obs.update(suspect.y, suspect.u)
            self._verdict(suspect.stamp_ns, "confirmed", "changes_confirmed")
            self._keep(suspect.stamp_ns, X, suspect.nu)
            self._change = math.copysign(1.0, self._moved(suspect.nu))
            before = obs.snapshot()
            X = obs.update(y, u)
            suspect = None
        elif suspect is not None:
            self._verdict(suspect.stamp_ns, "spike", "spikes_rejected")
        nu = np.array(obs.innovation, dtype=float)
        sigma = self.config.height_sigma * self._scales[0]
        # the spike's reading may still be in this velocity's slope window, weighted with
        # the opposite sign: then this sample is a suspect from 2 sigma on
        tail = (suspect is not None and not suspect.tail and nu[1] * suspect.nu[1] < 0.0
                and (nu[1] / (self.config.velocity_sigma * self._scales[1])) ** 2 > TAIL_Q)
        if not tail:
            if self.config.spike_gate <= 0.0 or self._q(nu) <= self.config.spike_gate:
                self._change = 0.0  # the innovations are back: a change in progress is over
                return self._keep(stamp_ns, X, nu)
            if self._change * self._moved(nu) > 0.0 and self._possible(nu, sigma, stamp_ns):
                return self._keep(stamp_ns, X, nu)  # a confirmed change going on that way
        if self._rejected_run >= self.config.max_rejections:
            self._verdict(stamp_ns, "forced", "gate_forced")
            return self._keep(stamp_ns, X, nu)
        return self._hold(obs, before, y, u, stamp_ns, nu, sigma, tail)

    def _hold(self, obs: Any, before: Any, y: tuple[float, float], u: NDArray[np.float64],
              stamp_ns: int, nu: NDArray[np.float64], sigma: float, tail: bool
              ) -> NDArray[np.float64]:
        """Hold the sample as the suspect: filtered on its height alone when the height
        passes the gate (the velocity replaced by its prediction: a velocity carries every
        spike of its 20 readings, the height only its newest), else predicted."""
        obs.restore(before)
        possible = self._possible(nu, sigma, stamp_ns)
        self._change = 0.0
        self._rejected_run += 1
        self.kept = False
        height_ok = (float(nu[0]) / sigma) ** 2 <= self.config.spike_gate
        if height_ok:
            X = obs.update((y[0], float(obs.prior(u)[1])), u)
            self._counts["heights_kept"] += 1
            self._sizes.append(self._size(nu)[0])
            self._last_nu_h = float(nu[0])
            self._kept = stamp_ns
            moved = float(nu[1]) * self._dt  # the height is in: only the velocity tells
        else:
            X = obs.predict(u)
            moved = self._moved(nu)
        self.fresh = height_ok
        self._suspect = _Suspect(before, y, u, stamp_ns, nu, sigma, moved, possible, tail)
        return X

    def _possible(self, nu: ArrayLike, sigma: float, stamp_ns: int) -> bool:
        """Whether a body could have made this innovation: a jump of the height innovation
        from the last kept one, a step before, that its own velocity cannot have made
        (``KINEMATIC``) is never real (an observer lagging a push has a large height
        innovation, but one that grows step by step). After a gap the prediction has drifted
        on its own: no such test."""
        if self._kept is None or stamp_ns - self._kept != self._dt_ns:
            return True
        jump = abs(float(nu[0]) - self._last_nu_h)
        return jump <= 2.0 * abs(float(nu[1])) * self._dt + KINEMATIC * sigma

    def _moved(self, nu: ArrayLike) -> float:
        """[m] the displacement an innovation stands for, carried one step on."""
        return float(nu[0] + nu[1] * self._dt)

    def _real(self, obs: Any, suspect: _Suspect) -> bool:
        """Whether this sample's height, filtered on the spike hypothesis (``obs`` holds that
        update), says the suspect was real (module docstring)."""
        if not suspect.possible:
            return False
        moved = suspect.moved
        seen = float(obs.innovation[0])
        var = suspect.sigma * suspect.sigma
        return (seen * seen - (seen - moved) ** 2) / (2.0 * var) > CONFIRM_LLR
