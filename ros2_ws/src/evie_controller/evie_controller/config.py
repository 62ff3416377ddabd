"""The controller's configuration without ROS: `ControllerConfig` (the node's parameters as
one value), the configuration a set of parameter values gives on a model (`configure`, with
the safe voltage it derives and checks), and the law a configuration builds (`build_law`,
`build_fallback`, and `build_controller` for both at once); shared by the node and the
offline tools."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from evie_model.model_file import check_node_dt, thrust_coefficient
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import AUTO

from .actuator import ActuatorLimits, SetpointRange
from .constant import ConstantLaw
from .errors import LimitsError
from .law import ControlLaw
from .lqr import LqrLaw, LqrWeights, design_lqr
from .metadata import input_delay, usable_setpoints
from .mpc import MpcLaw, MpcSettings
from .pid import PidGains, PidLaw
from .plant import DELAYS, LiftedPlant

__all__ = ["MODES", "MISMATCH_REACTIONS", "ControllerConfig", "Configured", "configure",
           "model_net_weight", "safe_voltage_of", "check_safe_voltage", "build_law",
           "build_fallback", "build_controller"]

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


@dataclass(frozen=True)
class Configured:
    """A configuration and where its model-derived parts came from (for the log line and
    /diagnostics)."""

    config: ControllerConfig
    region_note: str
    kt_origin: str
    delay_origin: str
    safety_note: str = ""  # a safety limit allow_unsafe_limits let through
    derived_note: str = ""  # what safe_voltage 'auto' became



def configure(v: Mapping[str, Any], model: Any) -> Configured:
    """The controller configuration of parameter values ``v`` on ``model`` (its k_T, input
    delay and identified operating region come from the model file unless set).

    Raises
    ------
    ControllerError
        (named subclasses) inconsistent limits, a timeout shorter than two model steps.
    """
    check_node_dt(model)
    source = model.source or {}
    k_t, kt_origin = thrust_coefficient(source, v["thrust_coefficient"])
    if v["input_delay"] < 0:
        delay, delay_origin = input_delay(source, 1)
    else:
        delay, delay_origin = v["input_delay"], "parameter"
    if v["estimate_timeout"] < 2.0 * model.dt:
        raise LimitsError(f"estimate_timeout {v['estimate_timeout']:g} s is shorter than two "
                          f"model steps ({2.0 * model.dt:g} s): every command would be the "
                          f"safe one")
    limits = ActuatorLimits(k_thrust=k_t, v_min=v["v_min"], v_max=v["v_max"],
                            slew_rate=v["slew_rate"])
    if v["setpoint_min"] >= v["setpoint_max"]:
        raise LimitsError("setpoint_min must be < setpoint_max")
    setpoints, note = usable_setpoints(source, v["setpoint_min"], v["setpoint_max"],
                                       v["voltage_margin"])
    safe, derived_note = safe_voltage_of(v["safe_voltage"], model, k_t, v["v_max"])
    safety_note = check_safe_voltage(safe, model, k_t, v["allow_unsafe_limits"])
    weights = LqrWeights(height=v["lqr.q_height"], velocity=v["lqr.q_velocity"],
                         ground_force=v["lqr.q_ground_force"],
                         drag_force=v["lqr.q_drag_force"], integral=v["lqr.q_integral"],
                         thrust=v["lqr.r_thrust"], thrust_rate=v["lqr.r_thrust_rate"])
    gains = PidGains(kp=v["pid.kp"], ki=v["pid.ki"], kd=v["pid.kd"])
    mpc = MpcSettings(horizon=v["mpc.horizon"], contact_margin=v["mpc.contact_margin"],
                      height_max=v["mpc.height_max"], soft_weight=v["mpc.soft_weight"],
                      time_budget=v["mpc.time_budget"], q_height=v["mpc.q_height"],
                      q_integral=v["mpc.q_integral"],
                      measured_disturbance=v["mpc.measured_disturbance"],
                      disturbance_decay=v["mpc.disturbance_decay"])
    config = ControllerConfig(
        mode=v["mode"], height_setpoint=v["height_setpoint"], weights=weights, gains=gains,
        limits=limits, setpoints=setpoints, setpoint_rate=v["setpoint_rate"],
        constant_voltage=v["constant_voltage"], safe_voltage=safe,
        estimate_timeout=v["estimate_timeout"], input_delay=delay, mpc=mpc,
        on_model_mismatch=v["on_model_mismatch"], mismatch_hold=v["mismatch_hold"])
    return Configured(config, note, kt_origin, delay_origin, safety_note, derived_note)



def model_net_weight(model: Any) -> float:
    """W_net [N] of the robot a model was identified on: its operating point is a mean of
    the data, where the forces balance, ``W_net = T0 + Fg0 + Fd0 + F_ext0``."""
    u0, y0 = dict(zip(model.inputs, model.u0, strict=True)), model.y0
    return float(u0.get("thrust", 0.0) + y0[2] + y0[3] + u0.get("external_force", 0.0))



def safe_voltage_of(value: float | str, model: Any, k_thrust: float,
                    v_max: float) -> tuple[float, str]:
    """``safe_voltage`` [V] and, when it is ``auto``, the line saying what it became: the
    model's safety limit (:func:`check_safe_voltage`'s) less
    :data:`evie_ros_common.safety.FALLBACK_THRUST_MARGIN` of thrust, at most ``v_max``."""
    if value != AUTO:
        return float(value), ""
    from evie_ros_common.safety import (
        FALLBACK_THRUST_MARGIN,
        derived_fallback,
        fallback_voltage_range,
    )

    w = model_net_weight(model)
    film, escape = fallback_voltage_range(w, k_thrust)
    volts = derived_fallback(escape, v_max)
    return volts, (f"safe_voltage auto: {volts:.3f} V (the model's W_net {w:.3g} N gives the "
                   f"limit {escape:.3f} V, less {FALLBACK_THRUST_MARGIN:.0%} of its thrust; "
                   f"it rides its film from {film:.2f} V)")



def check_safe_voltage(voltage: float, model: Any, k_thrust: float, allowed: bool) -> str:
    """The safety limit of ``safe_voltage`` (``evie_ros_common.safety``): at most the voltage
    that cannot throw the model's robot off its film, W_net - 30 %, with docs/design.md's fountain.

    Raises
    ------
    LimitsError
        Beyond it without ``allow_unsafe_limits``.
    """
    from evie_ros_common.safety import check_safe, fallback_voltage_range

    w = model_net_weight(model)
    film, escape = fallback_voltage_range(w, k_thrust)
    try:
        return check_safe("safe_voltage", voltage, (0.0, escape),
                          f"above it the pump alone can throw the robot off its film, the "
                          f"model's W_net {w:.3g} N - 30 %; it rides the film from "
                          f"{film:.2f} V", allowed)
    except ParameterValueError as exc:
        raise LimitsError(str(exc)) from None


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


def build_controller(values: Mapping[str, Any], model: Any, plant: LiftedPlant,
                     previous: ControlLaw | None = None) -> tuple[Configured, ControlLaw]:
    """The configuration of the resolved parameter values ``values`` on ``model``
    (`configure`) and the law it builds on ``plant``, from ``previous`` when given
    (`build_law`): what the controller node does on configure and on a parameter change,
    and what the offline runs do.

    Raises
    ------
    ControllerError
        (named subclasses) as `configure` and `build_law` raise.
    """
    setup = configure(values, model)
    return setup, build_law(setup.config, plant, previous=previous)
