"""The controller node's parameters without ROS: the table (`PARAMETERS`: defaults, units,
ranges) and its resolution (`resolve_values`); `evie_controller.config.configure` turns the
values into a configuration on a model. Shared by the node and the offline tools."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import AUTO, Param, resolve
from evie_ros_common.robot import K_THRUST
from evie_ros_common.sources import source_param

from .config import MISMATCH_REACTIONS, MODES, ControllerConfig
from .errors import LimitsError
from .lqr import LqrWeights
from .mpc import MpcSettings
from .pid import PidGains

__all__ = ["PARAMETERS", "resolve_values"]

#: Every parameter, its unit and its range (config/controller.yaml documents the defaults).
PARAMETERS: dict[str, Param] = {
    "autostart": Param(True, "configure and activate at start (a standalone node); false = "
                       "start unconfigured and wait for the lifecycle transitions (the "
                       "stack drives them through change_state)", read_only=True),
    "model_file": Param("", "lifted model YAML; '' = the shipped default model",
                         read_only=True),
    "mode": Param("lqr", "control law: lqr | pid | constant | mpc", choices=MODES),
    "height_setpoint": Param(3.0e-3, "[m] commanded gap; refused outside the usable range",
                              (0.0, 0.2)),
    "setpoint_min": Param(0.5e-3, "[m] configured lower setpoint limit (intersected with the "
                           "model's identified operating region)", (0.0, 0.2)),
    "setpoint_max": Param(20.0e-3, "[m] configured upper setpoint limit (intersected with the "
                           "model's identified operating region)", (0.0, 0.2)),
    "setpoint_rate": Param(0.002, "[m/s] rate limit of the reference on a setpoint change",
                            (1e-5, 10.0)),
    "voltage_margin": Param(1.0, "[V] headroom a setpoint's equilibrium voltage must keep "
                             "from each voltage limit", (0.0, 10.0)),
    "thrust_coefficient": Param(K_THRUST, "[N/V^2] pump k_T in thrust = k_T V^2, used when the "
                                 "model file does not record it (as the observer does)",
                                 (1e-6, 1.0)),
    "input_delay": Param(-1, "which model input a command is: 1 = the next sample's (the "
                          "observer's convention), 0 = this sample's, -1 = the model file's "
                          "source.input_delay, else 1", (-1, 1), read_only=True),
    "v_min": Param(0.0, "[V] lowest pump voltage", (0.0, 48.0)),
    "v_max": Param(15.0, "[V] highest pump voltage", (0.0, 48.0)),
    "slew_rate": Param(400.0, "[V/s] largest pump voltage change rate", (0.01, 1e6)),
    "lqr.q_height": Param(LqrWeights.height, "[1/m^2] LQR weight on height error",
                           (0.0, 1e16)),
    "lqr.q_velocity": Param(LqrWeights.velocity, "[s^2/m^2] LQR weight on velocity",
                             (0.0, 1e16)),
    "lqr.q_ground_force": Param(LqrWeights.ground_force, "[1/N^2] LQR weight on Fg deviation",
                                 (0.0, 1e16)),
    "lqr.q_drag_force": Param(LqrWeights.drag_force, "[1/N^2] LQR weight on Fd deviation",
                               (0.0, 1e16)),
    "lqr.q_integral": Param(LqrWeights.integral, "[1/(m s)^2] LQR weight on the integrated "
                             "height error", (1e-12, 1e20)),
    "lqr.r_thrust": Param(LqrWeights.thrust, "[1/N^2] LQR weight on thrust deviation",
                           (1e-12, 1e16)),
    "lqr.r_thrust_rate": Param(LqrWeights.thrust_rate, "[1/N^2] LQR weight on the thrust "
                                "change per sample", (0.0, 1e16)),
    "pid.kp": Param(PidGains.kp, "[N/m] PID proportional gain", (0.0, 1e7)),
    "pid.ki": Param(PidGains.ki, "[N/(m s)] PID integral gain", (0.0, 1e9)),
    "pid.kd": Param(PidGains.kd, "[N s/m] PID derivative gain (on estimated velocity)",
                     (0.0, 1e6)),
    "mpc.horizon": Param(MpcSettings.horizon, "steps of the MPC's plan", (1, 500)),
    "mpc.contact_margin": Param(MpcSettings.contact_margin, "[m] MPC: lowest predicted height "
                                "(a soft constraint)", (0.0, 0.1)),
    "mpc.height_max": Param(MpcSettings.height_max, "[m] MPC: highest predicted height (soft:"
                            " evie_controller.mpc says why 50 mm)", (1e-4, 1.0)),
    "mpc.soft_weight": Param(MpcSettings.soft_weight, "[1/m^2] MPC: weight of the squared "
                             "stand-off violation", (1e-6, 1e20)),
    "mpc.q_height": Param(MpcSettings.q_height, "[1/m^2] MPC weight on height error (the "
                          "other weights are lqr.*)", (1e-12, 1e16)),
    "mpc.q_integral": Param(MpcSettings.q_integral, "[1/(m s)^2] MPC weight on the "
                            "integrated height error", (1e-12, 1e20)),
    "mpc.measured_disturbance": Param(MpcSettings.measured_disturbance, "MPC: predict the "
                                      "estimate's known external force (when the observer "
                                      "has one) over the horizon"),
    "mpc.disturbance_decay": Param(MpcSettings.disturbance_decay, "MPC: the known force "
                                   "is assumed to go on as decay^k (1: held)", (0.0, 1.0)),
    "mpc.time_budget": Param(MpcSettings.time_budget, "[s] MPC: longest solve before the "
                             "fallback (the previous plan, then LQR)", (1e-5, 1.0)),
    "constant_voltage": Param(0.0, "[V] voltage of mode constant; 0 = the model's "
                               "equilibrium voltage of the setpoint", (0.0, 48.0)),
    "estimate_timeout": Param(0.1, "[s] no usable estimate for this long -> safe_voltage "
                              "(at least 2 model steps: a shorter one makes every command "
                              "the safe one)", (1e-3, 60.0)),
    "stamp_jump": Param(1.0, "[s] an estimate stamped this far after the last accepted one is "
                        "dropped (a forged stamp never reaches a pump command)",
                        (1e-3, 3600.0), read_only=True),
    "timeline_confirm": Param(5, "estimates in a row on a time line of their own (a restarted "
                              "observer) that start a new one", (1, 1000), read_only=True),
    "safe_voltage": Param(AUTO, "[V] pump voltage while estimates are stale or missing; "
                           "'auto' = from the model's operating point and k_T, 20 % of thrust "
                           "below its safety limit (at most the model's escape voltage "
                           "unless allow_unsafe_limits; config/controller.yaml says why)",
                           (0.0, 48.0), auto=True),
    "allow_unsafe_limits": Param(False, "take a safe_voltage that could throw the robot off "
                                 "its film (evie_ros_common.safety)", read_only=True),
    "on_model_mismatch": Param(ControllerConfig.on_model_mismatch, "while the observer says "
                               "the model no longer fits the robot (STATUS_MISMATCH): continue "
                               "(the law goes on), pid (the PID, on measured height and "
                               "velocity, takes over bumplessly) or safe (safe_voltage); "
                               "config/controller.yaml says why the default",
                               choices=MISMATCH_REACTIONS),
    "mismatch_hold": Param(ControllerConfig.mismatch_hold, "[s] of estimates without "
                           "MISMATCH before the law takes the pump back", (0.0, 600.0)),
    "estimate_source": source_param("/evie/estimate"),
}


def resolve_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """The defaults overridden by ``values``, each coerced.

    Raises
    ------
    LimitsError
        One line naming the parameter.
    """
    try:
        return resolve(PARAMETERS, values)
    except ParameterValueError as exc:
        raise LimitsError(f"parameter {exc}") from None
