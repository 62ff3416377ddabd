"""The robot's figures that both sides use: one home for the pump and the sensors.

The simulator (the plant's nominal parameters, its sensor) and the robot side (the observer's
noise model, the controller's and identify's k_T fallback) read these; nothing else writes
the numbers. ROS-free. Sources: docs/design.md (the paper's pump and distance sensor).
"""

from __future__ import annotations

import math

__all__ = ["K_THRUST", "HEIGHT_NOISE", "RANGE_RATE_HZ", "SLOPE_WINDOW", "VELOCITY_NOISE",
           "CONTACT_HEIGHT", "ESCAPE_HEIGHT", "VOLTAGE_SPAN", "narrow_voltages", "slope_noise"]

#: Pump thrust coefficient k_T [N/V^2] in T = k_T V^2 (T = 0.35 N at 12 V).
K_THRUST = 2.43e-3
#: sigma of the gap sensor [m]: the paper's ultrasonic distance sensor, 0.05 mm accuracy.
HEIGHT_NOISE = 5e-5
#: Sampling rate of that sensor on the robot [Hz] (an assumption: the paper gives none).
RANGE_RATE_HZ = 1000.0
#: Samples in the least-squares slope that gives the velocity (20 ms at RANGE_RATE_HZ).
SLOPE_WINDOW = 20
#: Gap [m] below which the robot touches the surface (in contact).
CONTACT_HEIGHT = 0.2e-3
#: Gap [m] above which the ground effect is gone (free stream): past the venturi region
#: (docs/design.md: suction at about 5 to 25 mm) a robot that gets there has left its film.
ESCAPE_HEIGHT = 25e-3
#: (low, high) [V]: the voltage range a closed loop uses (the controller reaches it when it
#: rejects a push or a change of buoyancy); a model identified on less extrapolates there.
VOLTAGE_SPAN = (9.0, 15.0)


def narrow_voltages(low: float, high: float) -> bool:
    """Whether pump voltages from ``low`` to ``high`` [V] fall short of ``VOLTAGE_SPAN`` by
    more than 0.5 V at either end (an excitation, or a model identified on it, that leaves
    part of a closed loop's range to extrapolation)."""
    return low > VOLTAGE_SPAN[0] + 0.5 or high < VOLTAGE_SPAN[1] - 0.5


def slope_noise(height_noise: float, rate_hz: float, window: int) -> float:
    """sigma [m/s] of a velocity taken as the least-squares slope of ``window`` heights.

    The robot has no velocity sensor: it fits a line to the last N = ``window`` gap
    readings, taken every ``T = 1/rate_hz`` with independent noise sigma_h, and reports its
    slope. The slope of a least-squares line through N equally spaced points has variance

        sigma_w^2 = 12 sigma_h^2 / (N (N^2 - 1) T^2),

    so 0.05 mm at 1 kHz over 20 ms (N = 20) gives 1.94 mm/s. Such a slope lags the true
    velocity by (N - 1) T / 2 (9.5 ms) and its errors are correlated from one output sample
    to the next; the simulator's sensor reports the true velocity plus white noise of this
    sigma, so it is a little kinder than the robot.

    Raises
    ------
    ValueError
        Fewer than 2 samples, a rate that is not positive or a negative noise.
    """
    if window < 2 or not (rate_hz > 0.0 and height_noise >= 0.0):
        raise ValueError(f"window: a slope needs >= 2 samples at a rate > 0, got {window} at "
                         f"{rate_hz} Hz")
    n = float(window)
    return height_noise * math.sqrt(12.0 / (n * (n * n - 1.0))) * rate_hz


#: sigma of the velocity [m/s]: the slope of SLOPE_WINDOW heights at RANGE_RATE_HZ, to the
#: micrometre per second (1.939e-3).
VELOCITY_NOISE = round(slope_noise(HEIGHT_NOISE, RANGE_RATE_HZ, SLOPE_WINDOW), 6)
