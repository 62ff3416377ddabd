"""Height and velocity sensors: seeded Gaussian noise, a sampling rate, a fixed latency and the
gap sensor's faults (``sensor_faults``)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from evie_ros_common import robot
from evie_ros_common.robot import HEIGHT_NOISE, RANGE_RATE_HZ, SLOPE_WINDOW, VELOCITY_NOISE
from evie_sim_node.errors import ParameterError
from evie_sim_node.sensor_faults import GapFaults, SensorFaults

__all__ = ["SensorParams", "Measurement", "Sensor", "measure_series", "slope_noise",
           "HEIGHT_NOISE", "VELOCITY_NOISE", "RANGE_RATE_HZ", "SLOPE_WINDOW"]

def slope_noise(height_noise: float, rate_hz: float, window: int) -> float:
    """sigma [m/s] of a velocity taken as the least-squares slope of ``window`` heights
    (:func:`evie_ros_common.robot.slope_noise`), refused as a ParameterError."""
    try:
        return robot.slope_noise(height_noise, rate_hz, window)
    except ValueError as exc:
        raise ParameterError("window", str(exc).split(": ", 1)[-1]) from None


@dataclass(frozen=True)
class SensorParams:
    """Sensor model.

    Attributes
    ----------
    height_noise : float
        sigma of the gap sensor [m]; :data:`HEIGHT_NOISE` (the paper's 0.05 mm accuracy).
    velocity_noise : float
        sigma of the velocity [m/s]; :data:`VELOCITY_NOISE`, derived in :func:`slope_noise`
        (1.94 mm/s).
    rate_hz : float
        Sampling rate [Hz]; 0 = every simulation step.
    latency : float
        Delay [s] from the physical sample to its delivery (the stamp stays the sample time).
    force_noise : float
        sigma of a force sensor [N]; 0.005 (the paper's repeatability), for rig-like data.
    faults : SensorFaults
        The gap sensor's faults (none by default).
    """

    height_noise: float = HEIGHT_NOISE
    velocity_noise: float = VELOCITY_NOISE
    rate_hz: float = 0.0
    latency: float = 0.0
    force_noise: float = 0.005
    faults: SensorFaults = field(default_factory=SensorFaults)

    def __post_init__(self) -> None:
        for name in ("height_noise", "velocity_noise", "rate_hz", "latency", "force_noise"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParameterError(name, f"must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0.0:
                raise ParameterError(name, f"must be finite and >= 0, got {value}")
            object.__setattr__(self, name, float(value))
        if not isinstance(self.faults, SensorFaults):
            raise ParameterError("faults", f"must be a SensorFaults, got {self.faults!r}")


@dataclass(frozen=True)
class Measurement:
    """One delivered sample: ``stamp`` [s] is the physical sample time."""

    stamp: float
    height: float
    velocity: float
    height_variance: float
    velocity_variance: float


class Sensor:
    """Streaming sensor for a simulator stepping at ``dt``.

    Samples every ``round(1/(rate_hz dt))``-th step (every step when rate_hz = 0 or faster
    than the simulation), adds N(0, sigma^2) noise drawn from ``rng``, applies the gap
    sensor's faults (``sensor_faults.GapFaults``, whose draws never come from the noise
    stream) and delivers each sample ``latency`` seconds later (rounded to whole steps).
    ``sample`` holds what the sample taken at the last step was: its ``SENSOR_*`` fault bits
    and its measured-minus-true height and velocity (NaN without a reading).

    Parameters
    ----------
    params : SensorParams
    rng : numpy.random.Generator
        Source of all noise (seed it for reproducible runs).
    dt : float
        Simulation step [s].
    """

    def __init__(self, params: SensorParams, rng: np.random.Generator, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ParameterError("dt", f"must be > 0, got {dt}")
        self.params = params
        self.rng = rng
        self.dt = dt
        rate = params.rate_hz
        self.decimation = 1 if rate <= 0.0 else max(1, round(1.0 / (rate * dt)))
        self.delay_steps = int(round(params.latency / dt))
        self._queue: deque[tuple[int, Measurement]] = deque()
        self._step = 0
        self._faults = GapFaults(params.faults, rng) if params.faults.active else None
        self.sample: tuple[int, float, float] = (0, math.nan, math.nan)

    def step(self, t: float, h: float, w: float) -> list[Measurement]:
        """Feed the true state at step time t; returns the samples due now (maybe none)."""
        p = self.params
        self.sample = (0, math.nan, math.nan)
        if self._step % self.decimation == 0:
            nh, nw = self.rng.standard_normal(2)
            m = Measurement(
                stamp=t,
                height=h + p.height_noise * nh,
                velocity=w + p.velocity_noise * nw,
                height_variance=p.height_noise**2,
                velocity_variance=p.velocity_noise**2,
            )
            fault = 0
            if self._faults is not None:
                out = self._faults.apply(t, m.height, m.velocity, p.velocity_noise * nw,
                                         p.velocity_noise)
                if out is not None:
                    fault = out.fault
                    m = Measurement(t, out.height, out.velocity, m.height_variance,
                                    out.velocity_variance)
            no_echo = not math.isfinite(m.height)
            self.sample = (fault, math.nan if no_echo else m.height - h,
                           math.nan if no_echo else m.velocity - w)
            self._queue.append((self._step + self.delay_steps, m))
        due = []
        while self._queue and self._queue[0][0] <= self._step:
            due.append(self._queue.popleft()[1])
        self._step += 1
        return due


def measure_series(
    t: np.ndarray, h: np.ndarray, w: np.ndarray, params: SensorParams, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Noisy measurements of a whole trajectory (offline counterpart of :class:`Sensor`).

    Returns ``stamp`` (sample times), ``height``, ``velocity`` at the sensor rate, and
    ``arrival`` = stamp + latency. Fault-free: ``params.faults`` is not applied.
    """
    t = np.asarray(t, dtype=float)
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    dec = 1 if params.rate_hz <= 0.0 else max(1, round(1.0 / (params.rate_hz * dt)))
    idx = np.arange(0, t.size, dec)
    noise = rng.standard_normal((idx.size, 2))
    return {
        "stamp": t[idx],
        "height": np.asarray(h)[idx] + params.height_noise * noise[:, 0],
        "velocity": np.asarray(w)[idx] + params.velocity_noise * noise[:, 1],
        "arrival": t[idx] + params.latency,
    }
