"""Controller configuration (the node's parameters as one value) and the law it builds."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .actuator import ActuatorLimits, SetpointRange
from .constant import ConstantLaw
from .errors import LimitsError
from .law import ControlLaw
from .lqr import LqrLaw, LqrWeights, design_lqr
from .mpc import MpcLaw, MpcSettings
from .pid import PidGains, PidLaw
from .plant import DELAYS, LiftedPlant

__all__ = ["MODES", "MISMATCH_REACTIONS", "ControllerConfig", "build_law", "build_fallback"]

MODES = ("lqr", "pid", "constant", "mpc")
#: What the controller does while the observer says the model no longer fits the robot
#: (``GroundEffectEstimate.STATUS_MISMATCH``): go on with its law, switch to the PID (which
#: feeds back the measured height and velocity only), or command the safe voltage.
MISMATCH_REACTIONS = ("continue", "pid", "safe")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a law is built from (one swap on a parameter change).

    Attributes
    ----------
    mode : str
        ``lqr``, ``pid``, ``constant`` or ``mpc``.
    height_setpoint : float
        [m].
    weights : LqrWeights
        LQR weights.
    gains : PidGains
        PID gains.
    limits : ActuatorLimits
        Pump limits.
    setpoints : SetpointRange
        Accepted setpoints (already intersected with the model's operating region).
    setpoint_rate : float
        Reference rate limit [m/s].
    constant_voltage : float
        Voltage of ``constant`` mode [V]; 0 means the model's equilibrium voltage.
    safe_voltage : float
        Watchdog voltage [V], inside the voltage limits.
    estimate_timeout : float
        [s].
    input_delay : int
        Which model input a command is (1: the next sample's, the observer's convention;
        0: this sample's); see `evie_controller.plant.augmented`.
    mpc : MpcSettings
        Horizon, stand-off constraints and solver budget of mode ``mpc`` (its costs are the
        LQR weights).
    on_model_mismatch : str
        ``MISMATCH_REACTIONS``: the reaction to MISMATCH estimates.
    mismatch_hold : float
        [s] of estimates without MISMATCH (their stamps) before the law takes over again.
    """

    mode: str = "lqr"
    height_setpoint: float = 3.0e-3
    weights: LqrWeights = LqrWeights()
    gains: PidGains = PidGains()
    limits: ActuatorLimits = ActuatorLimits()
    setpoints: SetpointRange = SetpointRange(1.0e-3, 8.0e-3)
    setpoint_rate: float = 0.002
    constant_voltage: float = 0.0
    safe_voltage: float = 0.0
    estimate_timeout: float = 0.1
    input_delay: int = 1
    mpc: MpcSettings = MpcSettings()
    on_model_mismatch: str = "pid"
    mismatch_hold: float = 3.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise LimitsError(f"mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.on_model_mismatch not in MISMATCH_REACTIONS:
            raise LimitsError(f"on_model_mismatch must be one of {list(MISMATCH_REACTIONS)}, "
                              f"got {self.on_model_mismatch!r}")
        if not (math.isfinite(self.mismatch_hold) and self.mismatch_hold >= 0.0):
            raise LimitsError(f"mismatch_hold must be >= 0 s, got {self.mismatch_hold}")
        lim = self.limits
        if not lim.v_min <= self.safe_voltage <= lim.v_max:
            raise LimitsError(f"safe_voltage {self.safe_voltage} V outside the voltage limits "
                              f"[{lim.v_min}, {lim.v_max}] V")
        if self.constant_voltage != 0.0 and not lim.v_min <= self.constant_voltage <= lim.v_max:
            raise LimitsError(f"constant_voltage {self.constant_voltage} V outside the voltage "
                              f"limits [{lim.v_min}, {lim.v_max}] V")
        if self.input_delay not in DELAYS:
            raise LimitsError(f"input_delay must be 0 or 1, got {self.input_delay!r}")
        if not (math.isfinite(self.estimate_timeout) and self.estimate_timeout > 0.0):
            raise LimitsError(f"estimate_timeout must be > 0, got {self.estimate_timeout}")

    def with_(self, **changes: object) -> ControllerConfig:
        """A copy with `changes` applied (validated again)."""
        return replace(self, **changes)


def build_law(config: ControllerConfig, plant: LiftedPlant,
              previous: ControlLaw | None = None) -> ControlLaw:
    """Design (if needed) and build the law of `config`.

    With `previous`, the new law starts from its voltage and integrator state, so a
    parameter change does not bump the pump (the slew limit smooths the rest).

    Raises
    ------
    DesignError, UnstableDesignError
        The LQR design or the PID closed loop on the model is refused.
    SetpointError
        The setpoint is refused.
    LimitsError
        Inconsistent limits.
    """
    c = config
    v0 = previous.voltage if previous is not None else None
    law: ControlLaw
    if c.mode == "lqr":
        law = LqrLaw(design_lqr(plant, c.weights, c.input_delay), c.limits, c.setpoints,
                     c.height_setpoint, v0, c.setpoint_rate)
    elif c.mode == "mpc":
        weights = replace(c.weights, height=c.mpc.q_height, integral=c.mpc.q_integral)
        law = MpcLaw(design_lqr(plant, weights, c.input_delay), c.limits, c.setpoints,
                     c.height_setpoint, c.mpc, v0, c.setpoint_rate)
    elif c.mode == "pid":
        law = PidLaw(plant, c.gains, c.limits, c.setpoints, c.height_setpoint, v0,
                     c.setpoint_rate, c.input_delay)
    else:
        law = ConstantLaw(plant, c.limits, c.setpoints, c.height_setpoint, v0,
                          c.constant_voltage or None)
    if previous is not None:
        law.continue_from(previous)
    return law


def build_fallback(config: ControllerConfig, plant: LiftedPlant,
                   previous: ControlLaw | None = None) -> ControlLaw | None:
    """The law that takes over while the model no longer fits (``on_model_mismatch: pid``):
    the PID of ``config``'s gains, whose feedback is the measured height and velocity alone;
    None when the reaction is another or the law is the PID already.

    Raises
    ------
    UnstableDesignError
        The PID's closed loop on the model is not stable (refused like the law itself).
    """
    if config.on_model_mismatch != "pid" or config.mode == "pid":
        return None
    c = config
    law = PidLaw(plant, c.gains, c.limits, c.setpoints, c.height_setpoint,
                 previous.voltage if previous is not None else None, c.setpoint_rate,
                 c.input_delay)
    if previous is not None:
        law.continue_from(previous)
    return law
