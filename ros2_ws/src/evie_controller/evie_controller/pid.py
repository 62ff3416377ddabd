"""PID-on-height baseline in the same interface as the LQR law."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .actuator import ActuatorLimits, SetpointRange
from .errors import DesignError
from .law import ControlLaw
from .plant import LiftedPlant, check_closed_loop

__all__ = ["PidGains", "PidLaw"]


@dataclass(frozen=True)
class PidGains:
    r"""PID gains on the height error, derivative taken on the estimated velocity.

    .. math:: u = u^*(r) - k_p\,(h - r) - k_i\,z - k_d\,w, \qquad z(k+1) = z(k) + dt\,(h - r).

    Attributes
    ----------
    kp : float
        Proportional gain [N/m].
    ki : float
        Integral gain [N/(m s)].
    kd : float
        Derivative gain [N s/m] (on ``w``, not on the error, so setpoint steps do not kick).
    """

    kp: float = 200.0
    ki: float = 800.0
    kd: float = 10.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise DesignError(f"PID gain {name} must be finite and >= 0, got {value}")

    def equivalent_state_gain(self, plant: LiftedPlant, delay: int = 1) -> NDArray[np.float64]:
        """The gain on the augmented state ``s = [xi; p; z]`` of
        `evie_controller.plant.augmented`.

        With ``delay = 1``, ``h = xi_h + D_h p`` and ``w = xi_w + D_w p`` give
        ``K = [k_p, k_d, 0, 0, k_p D_h + k_d D_w, k_i]``. With ``delay = 0`` the law is
        implicit in the command; solved, ``K = [k_p, k_d, 0, 0, 0, k_i] / (1 + k_p D_h +
        k_d D_w)``.
        """
        n = plant.n
        K = np.zeros(n + 2)
        K[0], K[1], K[-1] = self.kp, self.kd, self.ki
        if delay:
            K[n] = self.kp * plant.D[0] + self.kd * plant.D[1]
            return K
        return K / (1.0 + self.kp * plant.D[0] + self.kd * plant.D[1])


class PidLaw(ControlLaw):
    """PID on height with the model's equilibrium thrust as feedforward.

    The closed loop of these gains on the model (with the input `delay` of
    `evie_controller.plant.augmented`) is checked at construction, like an LQR design:
    unstable gains are refused with the eigenvalues (``UnstableDesignError``).
    """

    mode = "pid"

    def __init__(self, plant: LiftedPlant, gains: PidGains, limits: ActuatorLimits,
                 setpoints: SetpointRange, setpoint: float, voltage: float | None = None,
                 setpoint_rate: float = math.inf, delay: int = 1) -> None:
        self.gains = gains
        self.eigenvalues = check_closed_loop(plant, gains.equivalent_state_gain(plant, delay),
                                             delay)
        super().__init__(plant, limits, setpoints, setpoint, voltage, setpoint_rate)

    def _request(self, X: NDArray[np.float64]) -> tuple[float, float]:
        g = self.gains
        _, u_s = self.reference_equilibrium()
        e = X[0] - self._reference
        return u_s - g.kp * e - g.kd * X[1] - g.ki * self.z, -g.ki * e
