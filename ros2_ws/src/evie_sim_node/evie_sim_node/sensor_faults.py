"""Faults of the ultrasonic gap sensor, on its own reading time line: multipath spikes,
dropouts, stuck readings, a bias step and the maximum range.

The robot's sensor takes a gap reading every ``T = 1 / reading_rate_hz`` (1 kHz) and its driver
publishes, at each /evie/state sample t_k, the newest reading as the height and the
least-squares slope of the last ``N = window`` (20) readings as the velocity
(docs/pipeline.md, "What a sample means"). The fault-free sensor (``sensors.Sensor``) gives
the noise of both directly.
With faults, the readings of a sample's window are rebuilt around that fault-free sample, a
line through its height with its velocity as slope,

    c_j = h_m - w_m (t_k - j T),      j = j_k - N + 1 ... j_k,

the faults are applied to each reading ``r_j``, and the driver's outputs are taken again:
``h = r_(j_k)``, ``w = w_m + slope_j(r_j - c_j)`` (the slope is linear, so a line's readings
give back ``w_m`` exactly and only the faults add to it). A sample whose window holds no fault
keeps the fault-free values to the bit, so a run's noise draws never shift.

- **Spike** (multipath echo): a reading is off by ``+-spike_size`` (equal odds), each reading
  with probability ``spike_rate``. The height shows it when it is the newest reading; the
  velocity shows it while it is in the window, weighted ``(i - (N - 1) / 2) / (S T)`` at
  position i (S = N (N^2 - 1) / 12 = 665): up to 14.3 /s, 71 mm/s for 5 mm, with opposite
  signs in the two windows of a 100 Hz driver that hold it.
- **Dropout** (no echo): readings missing for ``dropout_length``, starting at random after
  exponential intervals of good readings of mean ``1 / dropout_rate``. A sample whose newest
  reading is missing, or whose window holds fewer than half of its readings (too few for the
  slope), reports ``height = +inf`` and ``velocity = NaN``: REP 117's "no return" for a range
  reading, so the loop keeps its sample clock and the observer can tell "no echo" from a
  broken message. A slope over n < N readings has the larger noise
  ``sigma_w sqrt(N (N^2 - 1) / (n (n^2 - 1)))`` (``robot.slope_noise``).
- **Stuck**: from each ``stuck_times`` on for its ``stuck_lengths``, the sensor repeats the
  last reading before it, bit for bit; a window of stuck readings has slope 0.
- **Bias step**: from ``bias_time`` on every reading is ``bias_step`` higher (the transducer
  moved in a bump); unobservable from the gap alone.
- **Maximum range**: readings above ``max_range`` read ``max_range`` (0: no limit).

Every random draw comes from generators spawned from the sensor's own (``Generator.spawn``:
the noise stream is not drawn from), one per kind of fault, so spikes fall on the same readings
with or without dropouts. ``SENSOR_*`` are the bits of ``evie_msgs/SimTruth.sensor_fault``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from evie_ros_common.robot import RANGE_RATE_HZ, SLOPE_WINDOW
from evie_sim_node.errors import ParameterError

__all__ = ["SensorFaults", "GapFaults", "FaultedSample", "SENSOR_SPIKE", "SENSOR_DROPOUT",
           "SENSOR_STUCK", "SENSOR_BIAS", "SENSOR_CAPPED", "FAULT_NAMES"]

#: Bits of ``SimTruth.sensor_fault`` (the message's ``SENSOR_*`` constants).
SENSOR_SPIKE = 1      # a multipath reading in the sample's window (height if newest)
SENSOR_DROPOUT = 2    # no echo: the sample reports height +inf, velocity NaN
SENSOR_STUCK = 4      # a frozen reading in the sample's window (height if newest)
SENSOR_BIAS = 8       # the readings carry the bias step
SENSOR_CAPPED = 16    # the newest reading is capped at the maximum range
#: Each bit's name, in bit order.
FAULT_NAMES = {SENSOR_SPIKE: "spike", SENSOR_DROPOUT: "dropout", SENSOR_STUCK: "stuck",
               SENSOR_BIAS: "bias", SENSOR_CAPPED: "capped"}


def _number(name: str, value: object, low: float = 0.0, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) \
            or not math.isfinite(value) or not low <= value <= high:
        raise ParameterError(name, f"must be a finite number in [{low:g}, {high:g}], got "
                             f"{value!r}")
    return float(value)


@dataclass(frozen=True)
class SensorFaults:
    """What goes wrong with the gap sensor (all off by default).

    Attributes
    ----------
    spike_rate : float
        [-] probability that a reading is a multipath echo (0.01: 1 % of the readings).
    spike_size : float
        [m] how far a spike reading is off (either sign).
    dropout_rate : float
        [1/s] dropouts per second of good readings, on average (0: none).
    dropout_length : float
        [s] length of each dropout.
    stuck_times, stuck_lengths : tuple of float
        [s] start and length of each stuck episode (zero-length episodes are none).
    bias_time : float
        [s] sim time from which ``bias_step`` applies.
    bias_step : float
        [m] offset of every reading from ``bias_time`` on (0: none).
    max_range : float
        [m] largest reading (0: no limit).
    reading_rate_hz : float
        [Hz] the sensor's own reading rate (:data:`~evie_ros_common.robot.RANGE_RATE_HZ`).
    window : int
        Readings in the driver's velocity slope (:data:`~evie_ros_common.robot.SLOPE_WINDOW`).
    """

    spike_rate: float = 0.0
    spike_size: float = 0.0
    dropout_rate: float = 0.0
    dropout_length: float = 0.0
    stuck_times: tuple[float, ...] = ()
    stuck_lengths: tuple[float, ...] = ()
    bias_time: float = 0.0
    bias_step: float = 0.0
    max_range: float = 0.0
    reading_rate_hz: float = RANGE_RATE_HZ
    window: int = SLOPE_WINDOW

    def __post_init__(self) -> None:
        for name, high in (("spike_rate", 1.0), ("spike_size", math.inf),
                           ("dropout_rate", math.inf), ("dropout_length", math.inf),
                           ("bias_time", math.inf), ("max_range", math.inf)):
            object.__setattr__(self, name, _number(name, getattr(self, name), 0.0, high))
        object.__setattr__(self, "bias_step", _number("bias_step", self.bias_step, -math.inf))
        if not (isinstance(self.window, int) and self.window >= 2):
            raise ParameterError("window", f"a slope needs >= 2 readings, got {self.window!r}")
        rate = _number("reading_rate_hz", self.reading_rate_hz)
        if rate <= 0.0:
            raise ParameterError("reading_rate_hz", f"must be > 0, got {rate:g}")
        times = tuple(_number(f"stuck_times[{i}]", v) for i, v in enumerate(self.stuck_times))
        lengths = tuple(_number(f"stuck_lengths[{i}]", v)
                        for i, v in enumerate(self.stuck_lengths))
        if len(times) != len(lengths):
            raise ParameterError("stuck_lengths", f"needs one length per stuck time: "
                                 f"{len(times)} times, {len(lengths)} lengths")
        episodes = sorted((t, n) for t, n in zip(times, lengths, strict=True) if n > 0.0)
        object.__setattr__(self, "stuck_times", tuple(t for t, _ in episodes))
        object.__setattr__(self, "stuck_lengths", tuple(n for _, n in episodes))

    @property
    def active(self) -> bool:
        """True when any fault can happen."""
        return bool((self.spike_rate > 0.0 and self.spike_size > 0.0)
                    or (self.dropout_rate > 0.0 and self.dropout_length > 0.0)
                    or self.stuck_times or self.bias_step != 0.0 or self.max_range > 0.0)


@dataclass(frozen=True)
class FaultedSample:
    """The driver's output for one sample with a fault in its window.

    ``height`` [m] (+inf: no echo), ``velocity`` [m/s] (NaN: no echo), ``velocity_variance``
    [m^2/s^2] (larger over a window missing readings) and ``fault`` (``SENSOR_*`` bits).
    """

    height: float
    velocity: float
    velocity_variance: float
    fault: int


class GapFaults:
    """The fault schedule of one run and the driver's outputs under it.

    Parameters
    ----------
    faults : SensorFaults
    rng : numpy.random.Generator
        The sensor's generator; the fault draws come from generators spawned from it.
    """

    def __init__(self, faults: SensorFaults, rng: np.random.Generator) -> None:
        self.faults = faults
        self._T = 1.0 / faults.reading_rate_hz
        self._N = faults.window
        self._min_valid = (faults.window + 1) // 2
        spike_rng, dropout_rng = rng.spawn(2)
        self._spike_rng, self._dropout_rng = spike_rng, dropout_rng
        # upcoming readings of each kind, generated lazily in time order: (index, offset [m])
        # and (first, end) reading index intervals
        self._spikes: deque[tuple[int, float]] = deque()
        self._last_spike = -1
        self._dropouts: deque[tuple[int, int]] = deque()
        self._dropout_end = 0
        rate = faults.reading_rate_hz
        self._stuck = [(round(t * rate), round((t + n) * rate))
                       for t, n in zip(faults.stuck_times, faults.stuck_lengths, strict=True)]
        self._frozen: dict[int, float] = {}  # stuck episode -> the reading it repeats
        self._bias_from = math.ceil(faults.bias_time * rate - 1e-9) if faults.bias_step \
            else None
        self._spiky = faults.spike_rate > 0.0 and faults.spike_size > 0.0
        self._drops = faults.dropout_rate > 0.0 and faults.dropout_length > 0.0
        self._drop_len = max(1, round(faults.dropout_length * rate)) if self._drops else 0

    # -- the schedule ------------------------------------------------------------------------
    def _extend(self, newest: int) -> None:
        """Draw the spikes and dropouts up to reading ``newest``; forget what is out of every
        later window."""
        oldest = newest - self._N + 1
        f = self.faults
        while self._spiky and self._last_spike <= newest:
            self._last_spike += int(self._spike_rng.geometric(f.spike_rate))
            sign = 1.0 if self._spike_rng.random() < 0.5 else -1.0
            self._spikes.append((self._last_spike, sign * f.spike_size))
        while self._spikes and self._spikes[0][0] < oldest:
            self._spikes.popleft()
        while self._drops and self._dropout_end <= newest:
            gap = self._dropout_rng.exponential(1.0 / f.dropout_rate)
            start = self._dropout_end + max(1, round(gap * f.reading_rate_hz))
            self._dropout_end = start + self._drop_len
            self._dropouts.append((start, self._dropout_end))
        while self._dropouts and self._dropouts[0][1] <= oldest:
            self._dropouts.popleft()

    def _touches(self, oldest: int, newest: int, height: float, velocity: float) -> bool:
        """Whether any fault can touch the readings ``oldest..newest`` (a cheap test)."""
        if self._spikes and self._spikes[0][0] <= newest:
            return True
        if self._dropouts and self._dropouts[0][0] <= newest:
            return True
        if self._bias_from is not None and self._bias_from <= newest:
            return True
        if any(a <= newest and b > oldest for a, b in self._stuck):
            return True
        reach = abs(velocity) * self._N * self._T
        return self.faults.max_range > 0.0 and height + reach >= self.faults.max_range

    # -- the driver --------------------------------------------------------------------------
    def apply(self, t: float, height: float, velocity: float, velocity_noise: float,
              velocity_sigma: float) -> FaultedSample | None:
        """The sample at ``t`` [s] under the faults, None when none touches it.

        Parameters
        ----------
        t : float
            Sample time [s]; its newest reading is the one at or just before it.
        height, velocity : float
            The fault-free measurement [m, m/s] (true value plus noise).
        velocity_noise : float
            The noise in ``velocity`` [m/s] (rescaled for a window missing readings).
        velocity_sigma : float
            sigma of the fault-free velocity [m/s].
        """
        T, N, f = self._T, self._N, self.faults
        newest = math.floor(t / T + 1e-6)
        self._extend(newest)
        oldest = newest - N + 1
        if not self._touches(oldest, newest, height, velocity):
            return None
        j = np.arange(oldest, newest + 1)
        valid = np.ones(N, dtype=bool)
        for a, b in self._dropouts:
            valid &= (j < a) | (j >= b)
        n = int(valid.sum())
        ratio = 1.0 if n == N else math.sqrt(N * (N * N - 1.0) / max(n * (n * n - 1.0), 1.0))
        slope = velocity + velocity_noise * (ratio - 1.0)
        clean = height - slope * ((newest - j) * T)  # the newest: height itself
        reading = clean.copy()
        spiked = np.zeros(N, dtype=bool)
        for index, offset in self._spikes:
            if index <= newest:
                reading[index - oldest] += offset
                spiked[index - oldest] = True
        fault = 0
        if self._bias_from is not None and self._bias_from <= newest:
            reading[j >= self._bias_from] += f.bias_step
            fault |= SENSOR_BIAS
        top = f.max_range or math.inf
        capped = bool(reading[-1] > top)
        np.minimum(reading, top, out=reading)
        stuck = np.zeros(N, dtype=bool)
        for e, (a, b) in enumerate(self._stuck):
            if a <= newest and b > oldest:
                if e not in self._frozen:  # the last reading before it
                    self._frozen[e] = self._before(a, newest, reading, height, slope)
                sel = (j >= a) & (j < b)
                reading[sel] = self._frozen[e]
                stuck |= sel
        if (stuck & valid).any():
            fault |= SENSOR_STUCK
        if capped and not stuck[-1]:
            fault |= SENSOR_CAPPED
        if (spiked & valid & ~stuck).any():
            fault |= SENSOR_SPIKE
        if not valid[-1] or n < self._min_valid:
            return FaultedSample(math.inf, math.nan, math.inf, fault | SENSOR_DROPOUT)
        if fault == 0 and n == N:
            return None  # touched nothing (a maximum range the readings stayed below)
        r = reading[valid]
        if r.max() == r.min():
            w = 0.0  # identical readings: a flat line
        else:  # the line's slope plus the faults' (the slope is linear in the readings)
            tc = j[valid] - j[valid].mean()
            dev = r - clean[valid]
            w = slope + float(tc @ (dev - dev.mean()) / (tc @ tc)) / T
        return FaultedSample(float(reading[-1]), w, (velocity_sigma * ratio) ** 2, fault)

    def _before(self, first: int, newest: int, reading: np.ndarray, height: float,
                slope: float) -> float:
        """The reading just before stuck episode ``first``: from this window when it holds
        it, else the fault-free line taken back to it (a sensor slower than 1 / window)."""
        k = first - 1 - (newest - self._N + 1)
        if k >= 0:
            return float(reading[k])
        value = height - slope * (newest - first + 1) * self._T
        if self._bias_from is not None and first - 1 >= self._bias_from:
            value += self.faults.bias_step
        return min(value, self.faults.max_range or math.inf)
