"""The pump as the laws drive it: thrust and voltage limits (`ActuatorLimits`), the setpoints
they allow (`SetpointRange`), and saturation with slew-rate limit (`Actuator`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evie_ros_common.robot import K_THRUST

from .errors import LimitsError, SetpointError
from .plant import Equilibrium, LiftedPlant

__all__ = [
    "ActuatorLimits",
    "SetpointRange",
    "LawOutput",
    "Actuator",
]


@dataclass(frozen=True)
class ActuatorLimits:
    """Pump model and limits: thrust ``u_j = k_thrust V^2``, ``V`` in ``[v_min, v_max]``.

    Attributes
    ----------
    k_thrust : float
        Thrust coefficient [N/V^2].
    v_min, v_max : float
        Voltage limits [V], ``0 <= v_min < v_max``.
    slew_rate : float
        Largest voltage change per second [V/s] (``inf`` for none).
    """

    k_thrust: float = K_THRUST
    v_min: float = 0.0
    v_max: float = 15.0
    slew_rate: float = 400.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k_thrust) and self.k_thrust > 0.0):
            raise LimitsError(f"k_thrust must be finite and > 0, got {self.k_thrust}")
        if not (math.isfinite(self.v_min) and math.isfinite(self.v_max)
                and 0.0 <= self.v_min < self.v_max):
            raise LimitsError(f"need 0 <= v_min < v_max, got v_min={self.v_min}, "
                              f"v_max={self.v_max}")
        if not self.slew_rate > 0.0:
            raise LimitsError(f"slew_rate must be > 0, got {self.slew_rate}")

    def thrust(self, voltage: float) -> float:
        """Thrust ``k_thrust V^2`` [N]."""
        return self.k_thrust * voltage * voltage

    def voltage(self, thrust: float) -> float:
        """Voltage ``sqrt(u / k_thrust)`` [V] (0 for a non-positive thrust), not clipped."""
        return math.sqrt(thrust / self.k_thrust) if thrust > 0.0 else 0.0

    @property
    def thrust_min(self) -> float:
        """Least thrust [N]."""
        return self.thrust(self.v_min)

    @property
    def thrust_max(self) -> float:
        """Largest thrust [N]."""
        return self.thrust(self.v_max)



@dataclass(frozen=True)
class SetpointRange:
    """Heights the controller accepts as setpoints.

    A setpoint is accepted when it lies in ``[h_min, h_max]`` (the model's identified
    operating region intersected with the configured limits, see
    `evie_controller.region`) and the model's equilibrium thrust for it lies inside the
    actuator range with `voltage_margin` of headroom on both sides, so the loop keeps
    authority to reject disturbances.

    Attributes
    ----------
    h_min, h_max : float
        Height limits [m].
    voltage_margin : float
        Headroom [V] kept between the equilibrium voltage and each voltage limit.
    """

    h_min: float
    h_max: float
    voltage_margin: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.h_min) and math.isfinite(self.h_max)
                and self.h_min < self.h_max):
            raise LimitsError(f"need h_min < h_max, got [{self.h_min}, {self.h_max}]")
        if not (math.isfinite(self.voltage_margin) and self.voltage_margin >= 0.0):
            raise LimitsError(f"voltage_margin must be >= 0, got {self.voltage_margin}")

    def check(self, height: float, plant: LiftedPlant, limits: ActuatorLimits) -> Equilibrium:
        """Return the model equilibrium for `height`, or raise why it is refused.

        Raises
        ------
        SetpointError
            Non-finite, outside ``[h_min, h_max]``, no model steady state, or the
            equilibrium voltage is outside ``[v_min + margin, v_max - margin]``.
        """
        if not math.isfinite(height):
            raise SetpointError(f"setpoint must be finite, got {height}")
        if not self.h_min <= height <= self.h_max:
            raise SetpointError(
                f"setpoint {height * 1e3:.3f} mm outside the usable range "
                f"[{self.h_min * 1e3:.3f}, {self.h_max * 1e3:.3f}] mm")
        eq = plant.equilibrium(height)
        v_eq = limits.voltage(eq.thrust)
        lo, hi = limits.v_min + self.voltage_margin, limits.v_max - self.voltage_margin
        if eq.thrust <= 0.0 or not lo <= v_eq <= hi:
            raise SetpointError(
                f"setpoint {height * 1e3:.3f} mm has no equilibrium within the voltage "
                f"limits: needs thrust {eq.thrust:.4f} N = {v_eq:.2f} V, usable "
                f"[{lo:.2f}, {hi:.2f}] V")
        return eq



@dataclass(frozen=True)
class LawOutput:
    """One control step.

    Attributes
    ----------
    voltage : float
        Commanded pump voltage [V] after saturation and slew limit.
    thrust : float
        Thrust of that voltage, ``k_thrust V^2`` [N].
    requested_thrust : float
        Thrust the law asked for before the limits [N].
    limited : str
        ``""``, ``"v_max"``, ``"v_min"``, ``"slew"`` or ``"hold"`` (watchdog output).
    """

    voltage: float
    thrust: float
    requested_thrust: float
    limited: str



class Actuator:
    """Saturation to ``[v_min, v_max]`` and slew-rate limit, in the voltage domain.

    Parameters
    ----------
    limits : ActuatorLimits
        Limits.
    dt : float
        Time between commands [s].
    voltage : float
        Voltage applied before the first command [V].
    """

    def __init__(self, limits: ActuatorLimits, dt: float, voltage: float) -> None:
        self.limits = limits
        self.dt = float(dt)
        self.voltage = float(np.clip(voltage, limits.v_min, limits.v_max))

    def command(self, thrust_request: float) -> LawOutput:
        """Turn a thrust request [N] into a limited voltage; remember it."""
        lim = self.limits
        v_req = lim.voltage(thrust_request)
        v = min(max(v_req, lim.v_min), lim.v_max)
        limited = ""
        if thrust_request > lim.thrust_max:
            limited = "v_max"
        elif thrust_request < lim.thrust_min:
            limited = "v_min"
        step = lim.slew_rate * self.dt
        if abs(v - self.voltage) > step:
            v = self.voltage + math.copysign(step, v - self.voltage)
            limited = "slew"
        self.voltage = v
        return LawOutput(voltage=v, thrust=lim.thrust(v), requested_thrust=thrust_request,
                         limited=limited)

    def hold(self, voltage: float) -> LawOutput:
        """Apply `voltage` at once (clipped, no slew limit): the watchdog's fault reaction."""
        v = float(np.clip(voltage, self.limits.v_min, self.limits.v_max))
        self.voltage = v
        u = self.limits.thrust(v)
        return LawOutput(voltage=v, thrust=u, requested_thrust=u, limited="hold")
