"""Runtime control laws: LQR servo and constant voltage, with saturation, slew and anti-windup."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evie_ros_common.robot import K_THRUST

from .errors import LimitsError, SetpointError
from .lqr import LqrDesign
from .plant import Equilibrium, LiftedPlant

__all__ = [
    "ActuatorLimits",
    "SetpointRange",
    "LawOutput",
    "Actuator",
    "ControlLaw",
    "LqrLaw",
    "ConstantLaw",
]

FloatArray = NDArray[np.float64]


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


class LqrLaw(ControlLaw):
    r"""LQR servo ``u = u*(r) - K s`` on the design's gain.

    ``s = [xi - xi*; u_prev - u*; z]``, with ``xi = X - y0 - D (u_prev - u0)``: the observer
    forms its estimate of a sample with the latest pump command stamped before it, which is
    this law's previous output, so subtracting that feedthrough gives the latent state
    exactly (see `LiftedPlant`).
    """

    mode = "lqr"

    def __init__(self, design: LqrDesign, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, voltage: float | None = None,
                 setpoint_rate: float = math.inf) -> None:
        self.design = design
        super().__init__(design.plant, limits, setpoints, setpoint, voltage, setpoint_rate)
        # The gains, and K xi* = K xi*_a + K xi*_b r (affine in the reference), once.
        self._k = design.k_state.copy()
        self._k_prev, self._k_int = design.k_previous, design.k_integral
        self._k_xi_a, self._k_xi_b = float(self._k @ self._xi_a), float(self._k @ self._xi_b)

    def _request(self, X: FloatArray) -> tuple[float, float]:
        u_prev = self.thrust
        r = self._reference
        u_s = self._u_a + self._u_b * r
        k_dxi = float(self._k @ self.plant.xi(X, u_prev)) - self._k_xi_a - self._k_xi_b * r
        u = u_s - k_dxi - self._k_prev * (u_prev - u_s) - self._k_int * self.z
        return u, -self._k_int * (X[0] - r)


class ConstantLaw(ControlLaw):
    """Open loop: hold one voltage (the model's equilibrium voltage of the setpoint, or a
    given one), through the same limits. The baseline that shows what feedback buys."""

    mode = "constant"
    integrates = False

    def __init__(self, plant: LiftedPlant, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, voltage: float | None = None,
                 constant_voltage: float | None = None) -> None:
        super().__init__(plant, limits, setpoints, setpoint, voltage)
        self.constant_voltage = constant_voltage

    def _request(self, X: FloatArray) -> tuple[float, float]:
        if self.constant_voltage is not None:
            return self.limits.thrust(self.constant_voltage), 0.0
        return self._target.thrust, 0.0
