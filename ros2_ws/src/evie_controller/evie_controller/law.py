"""The control laws' common base (`ControlLaw`): setpoint and rate-limited reference,
actuator limits, anti-windup, bumpless transfer and hold; the laws are in `lqr`, `pid`,
`mpc` and `constant`."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np
from numpy.typing import NDArray

from .actuator import Actuator, ActuatorLimits, LawOutput, SetpointRange
from .errors import LimitsError
from .plant import Equilibrium, LiftedPlant

__all__ = ["ControlLaw"]

FloatArray = NDArray[np.float64]


class ControlLaw(ABC):
    """Common interface of the laws: setpoint handling, limits, anti-windup, hold.

    A law is stepped once per estimate: ``update(X)`` with the lifted estimate
    ``X = [h, w, Fg, Fd]`` returns the voltage to apply until the next estimate.

    Parameters
    ----------
    plant : LiftedPlant
        Model (for the setpoint equilibria and, in subclasses, the design).
    limits : ActuatorLimits
        Pump limits.
    setpoints : SetpointRange
        Accepted setpoints.
    setpoint : float
        Initial height setpoint [m] (checked).
    voltage : float, optional
        Voltage applied before the first step [V]; defaults to the equilibrium voltage.
    setpoint_rate : float
        Largest rate [m/s] of the internal reference towards a new setpoint (``inf``: steps).
        A ramped reference keeps setpoint steps from overshooting.

    Raises
    ------
    SetpointError
        The initial setpoint is refused.
    """

    mode: str = ""
    integrates: bool = True
    #: The request is affine in the integrator and has no side effect (``take_over`` solves
    #: for the integrator); the MPC's is a QP solve.
    affine_in_integrator: bool = True
    #: Conditional integration (anti-windup); off only to show what it is for.
    anti_windup: bool = True

    def __init__(self, plant: LiftedPlant, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, voltage: float | None = None,
                 setpoint_rate: float = math.inf) -> None:
        if not setpoint_rate > 0.0:
            raise LimitsError(f"setpoint_rate must be > 0, got {setpoint_rate}")
        self.plant = plant
        self.limits = limits
        self.setpoints = setpoints
        self.setpoint_rate = float(setpoint_rate)
        self._target = setpoints.check(setpoint, plant, limits)
        self._reference = self._target.height
        # Equilibria are affine in the reference: keep two to interpolate each tick.
        e0, e1 = plant.equilibrium(0.0), plant.equilibrium(1.0)
        self._xi_a, self._xi_b = e0.xi, e1.xi - e0.xi
        self._u_a, self._u_b = e0.thrust, e1.thrust - e0.thrust
        v0 = limits.voltage(self._target.thrust) if voltage is None else voltage
        self.actuator = Actuator(limits, plant.dt, v0)
        self.z = 0.0  # integrated height error [m s]
        self.disturbance = math.nan  # the last step's known external force [N], NaN: none

    @property
    def setpoint(self) -> float:
        """Commanded height [m]."""
        return self._target.height

    @property
    def reference(self) -> float:
        """Internal (rate-limited) reference height [m]."""
        return self._reference

    @property
    def equilibrium(self) -> Equilibrium:
        """Model equilibrium of the commanded setpoint."""
        return self._target

    @property
    def voltage(self) -> float:
        """Last commanded voltage [V]."""
        return self.actuator.voltage

    @property
    def thrust(self) -> float:
        """Thrust of the last commanded voltage [N]."""
        return self.limits.thrust(self.actuator.voltage)

    def check_setpoint(self, height: float) -> Equilibrium:
        """Equilibrium of `height`, or ``SetpointError`` saying why it is refused."""
        return self.setpoints.check(height, self.plant, self.limits)

    def set_setpoint(self, height: float) -> None:
        """Change the setpoint (checked); the reference moves there at `setpoint_rate`."""
        self._target = self.check_setpoint(height)

    def continue_from(self, other: ControlLaw) -> None:
        """Take over another law's reference (so a ramp goes on) and, when both
        integrate, its integrator state (the learned disturbance)."""
        self._reference = other.reference
        if self.integrates and other.integrates:
            self.z = other.z

    def take_over(self, other: ControlLaw, X: FloatArray) -> None:
        """Take the pump over from ``other`` without a bump (bumpless transfer): its
        reference and last voltage, and, for a law whose request is affine in its
        integrator, the integrator state that makes this law's request at the estimate ``X``
        the thrust ``other`` commands now (so the first command is the same, and the laws
        part only as the state moves on); otherwise ``continue_from``."""
        self.continue_from(other)
        self.actuator.voltage = other.voltage
        if not (self.integrates and self.affine_in_integrator):
            return
        X = np.asarray(X, dtype=float)
        saved = self.z
        self.z = 0.0
        u0, _ = self._request(X)
        self.z = 1.0
        u1, _ = self._request(X)
        gain = u1 - u0  # d request / d z
        self.z = (other.thrust - u0) / gain if gain != 0.0 and math.isfinite(gain) else saved

    def reference_equilibrium(self) -> tuple[FloatArray, float]:
        """``(xi*, u*)`` of the current reference."""
        r = self._reference
        return self._xi_a + self._xi_b * r, self._u_a + self._u_b * r

    def update(self, X: FloatArray, disturbance: float = math.nan) -> LawOutput:
        """One step: estimate ``X = [h, w, Fg, Fd]`` (absolute SI) to a limited voltage.

        ``disturbance`` is the known external force [N] of the step that ended at the sample
        (NaN: not known); a law that predicts (`evie_controller.mpc`) takes it as a measured
        disturbance, the others ignore it."""
        X = np.asarray(X, dtype=float)
        self.disturbance = float(disturbance)
        step = self.setpoint_rate * self.plant.dt
        self._reference += min(max(self._target.height - self._reference, -step), step)
        request, integral_effect = self._request(X)
        out = self.actuator.command(request)
        if not self.integrates:
            return out
        # Anti-windup (conditional integration): skip the step that would push the
        # request further into the limit the actuator is already holding (or, for a law
        # that plans within the limits, the limit its plan rests on).
        pushing_up = integral_effect > 0.0
        limited = out.limited or self._planned_limit()
        blocked = (limited == "v_max" and pushing_up) or \
                  (limited == "v_min" and not pushing_up) or \
                  (out.limited == "slew" and (out.voltage < self.limits.voltage(request))
                   == pushing_up)
        if not blocked or not self.anti_windup:
            self.z += self.plant.dt * (X[0] - self._reference)
        return out

    def hold(self, voltage: float) -> LawOutput:
        """Apply `voltage` at once (watchdog); the integrator is frozen meanwhile."""
        return self.actuator.hold(voltage)

    def _planned_limit(self) -> str:
        """``"v_max"`` or ``"v_min"`` when the law's own plan holds its request on that limit
        (nothing then reaches the actuator's clamp); ``""`` for the laws that do not plan."""
        return ""

    @abstractmethod
    def _request(self, X: FloatArray) -> tuple[float, float]:
        """Thrust request [N] and the sign-carrying change of it one integration step makes."""
