"""The observer's parameters and set-up without ROS: the table, the estimator it designs, the
runtime configuration; shared by the observer node and the offline tools."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.estimates import Estimator
from evie_estimator.observers.factory import make_observer
from evie_estimator.observers.gains import ObserverConfig
from evie_estimator.observers.measurement_gate import GateConfig
from evie_estimator.observers.model_check import OUTSIDE_VOLTAGE, CheckConfig
from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
from evie_estimator.observers.trust import error_model_of
from evie_model.dictionary_model import DictionaryModel
from evie_model.error_model import ErrorModel
from evie_model.lifted import LiftedModel
from evie_model.model_file import check_node_dt, thrust_coefficient
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import Param, resolve
from evie_ros_common.robot import HEIGHT_NOISE, K_THRUST, VELOCITY_NOISE
from evie_ros_common.sources import source_param

__all__ = ["ESTIMATORS", "FORMS", "GAINS", "RELIABILITIES", "EXTERNAL_TYPES", "PARAMETERS",
           "DESIGN_PARAMETERS", "resolve_values", "make_estimator", "runtime_config",
           "external_kind", "check_period", "ObserverSetup", "build_observer", "error_form",
           "identified_voltages"]

ESTIMATORS = ("lifted", "ekf")
FORMS = ("model", "feedthrough", "paper", "dictionary")
GAINS = ("kalman", "poles")
RELIABILITIES = ("reliable", "best_effort")
EXTERNAL_TYPES = ("evie_msgs/msg/SimTruth", "geometry_msgs/msg/WrenchStamped")

#: Every parameter, its unit and range; config/observer.yaml documents the same defaults.
PARAMETERS: dict[str, Param] = {
    "autostart": Param(True, "configure and activate at start (a standalone node); false = "
                       "start unconfigured and wait for the lifecycle transitions (the "
                       "stack drives them through change_state)", read_only=True),
    "model_file": Param("", "lifted model YAML; '' or 'default' = the model shipped in "
                         "share/evie_model/models/default.yaml", read_only=True),
    "estimator": Param("lifted", "lifted (the identified lifted model, default) or ekf (EKF "
                        "on the simulator's default physics: an upper-bound baseline)",
                        read_only=True, choices=ESTIMATORS),
    "ekf_disturbance": Param(False, "estimator ekf: also estimate an unknown extra force as a "
                              "random walk (for runs where the push is not known)",
                              read_only=True),
    "ekf_plant_file": Param("", "estimator ekf: the plant's parameters (evie_model "
                             "PlantParams YAML, flat or the simulator's params file); '' = the "
                             "simulator's defaults", read_only=True),
    "period": Param(0.0, "[s] timer period; 0 = the model's dt. Any other value must equal "
                     "the model's dt, or the node does not start", (0.0, 10.0), True),
    "form": Param("model", "form: model (the file's), dictionary (a dictionary-lifted "
                  "model file), feedthrough (exact, with D) or paper (D = 0) of the lifted "
                  "model (the file's, or the one a dictionary file carries)", choices=FORMS),
    "gain": Param("kalman", "kalman (steady-state, identified noise) or poles (placement)",
                   choices=GAINS),
    "poles": Param([0.6, 0.6, 0.7, 0.7], "discrete observer poles (4, real, |p| < 1) for "
                    "gain 'poles'"),
    "height_sigma": Param(HEIGHT_NOISE, "[m] height sensor noise sigma", (1e-9, 1.0)),
    "velocity_sigma": Param(VELOCITY_NOISE, "[m/s] velocity sensor noise sigma", (1e-9, 10.0)),
    "process_noise": Param([0.0, 0.0, 0.0, 0.0], "lifted process-noise variances [m^2, "
                            "m^2/s^2, N^2, N^2]; all 0 = the model's identified C Q C^T"),
    "sensor_timeout": Param(0.1, "[s] no accepted /evie/state for this long: predict only, "
                             "status STALE", (1e-3, 60.0)),
    "input_timeout": Param(0.02, "[s] wall time; longest wait for a sample's inputs (the "
                            "command answering the previous sample, the known force of this "
                            "one) before it is filtered with the inputs at hand",
                            (0.0, 10.0), True),
    "stamp_jump": Param(1.0, "[s] a stamp this far ahead of the newest accepted one is "
                         "dropped as future_stamp", (1e-3, 3600.0)),
    "timeline_confirm": Param(5, "measurements in a row on a time line of their own (older "
                               "or far newer stamps) that restart the filter on it (a "
                               "restarted source)", (1, 1000)),
    "height_min": Param(-0.005, "[m] lowest physically possible height", (-1.0, 10.0)),
    "height_max": Param(0.2, "[m] highest physically possible height", (-1.0, 10.0)),
    "velocity_min": Param(-2.0, "[m/s] lowest physically possible velocity", (-100.0, 100.0)),
    "velocity_max": Param(2.0, "[m/s] highest physically possible velocity", (-100.0, 100.0)),
    "voltage_limit": Param(48.0, "[V] pump commands with |V| above are dropped", (0.0, 1e3)),
    "innovation_threshold": Param(25.0, "normalised innovation squared (chi^2, 2 dof) above "
                                   "which the status is DEGRADED; at most 100 unless "
                                   "allow_unsafe_limits", (0.0, 1e12)),
    "spike_gate": Param(25.0, "normalised innovation squared (chi^2, 2 dof: each channel "
                        "against its sensor sigma and its recent scale) above which a "
                        "measurement is a suspect spike: predicted, and judged by the next "
                        "height (a spike, or a real change filtered one sample late); 0 = "
                        "no spike gate", (0.0, 1e6)),
    "gate_scale_window": Param(10, "kept measurements whose median height innovation sets "
                               "the height's recent scale", (1, 1000)),
    "gate_max_rejections": Param(5, "suspect spikes in a row after which a measurement is "
                                 "filtered anyway", (1, 1000)),
    "gate_push_change": Param(0.2, "[N] a change of the known external force by more than "
                              "this opens a push window (the model fits worst then)",
                              (0.0, 1e4)),
    "gate_push_hold": Param(0.3, "[s] a push window stays open this long after the last "
                            "such change", (0.0, 60.0)),
    "gate_push_scale": Param(3.5, "least scale of each channel's innovation in a push "
                             "window", (1.0, 1e3)),
    "stuck_samples": Param(3, "heights in a row within stuck_tolerance that make a stuck "
                           "sensor (predicted until a height differs); 0 = off, else >= 2",
                           (0, 1000)),
    "stuck_tolerance": Param(0.0, "[m] largest difference of two heights that counts as the "
                             "same reading (0: bit-identical)", (0.0, 0.01)),
    "thrust_coefficient": Param(K_THRUST, "[N/V^2] pump k_T in thrust = k_T V^2, used when the "
                                 "model file does not record it", (1e-9, 10.0)),
    "external_force_topic": Param("", "known external force input; '' = none (zero)",
                                   read_only=True),
    "allow_unsafe_limits": Param(False, "take an innovation_threshold above 100 (the status "
                                 "would no longer flag a model mismatch)", read_only=True),
    "external_force_type": Param("evie_msgs/msg/SimTruth", "message type of the external "
                                  "force topic: SimTruth (field external_force) or "
                                  "WrenchStamped (force.z)", read_only=True,
                                  choices=EXTERNAL_TYPES),
    "input_reliability": Param("reliable", "QoS reliability of the input subscriptions: "
                                "reliable (lossless, needs reliable publishers) or "
                                "best_effort (also matches best-effort sensor drivers)",
                                read_only=True, choices=RELIABILITIES),
    "input_depth": Param(1000, "keep-last depth of the input subscriptions [messages]: "
                         "deep enough to take a burst of 10,000 bad messages in a second "
                         "without losing one (a subscriber sees no event when its queue "
                         "overflows: measured with Fast DDS 2.14)", (1, 10000), True),
    "model_check.false_alarm_rate": Param(
        10.0, "[1/h] false alarms per hour, on running like identify's held-out data (a push "
        "every few seconds), with a model that fits: the online model check's threshold "
        "follows from it (evie_estimator.observers.model_check; config/observer.yaml says "
        "why 10); 0 = no check", (0.0, 3600.0)),
    "model_check.window": Param(1.0, "[s] sliding window of the model check (a transient "
                                "of the robot lasts about this long)", (0.05, 60.0)),
    "model_check.warmup": Param(4.0, "[s] no model-check alarm this long after the filter "
                                "starts or restarts (its own start-up transient)",
                                (0.0, 600.0)),
    "model_check.outside_voltage": Param(
        "auto", "judge: the model check judges every sample; skip: not the samples whose "
        "pump voltage lies outside the voltages the model was identified on (its file's "
        "source.operating_region), a whole window of them alarms out_of_region; auto: skip "
        "for a model identified on less than a closed loop's 9 to 15 V, judge for the "
        "others (docs/trust.md)", choices=OUTSIDE_VOLTAGE),
    "state_source": source_param("/evie/state"),
    "pump_cmd_source": source_param("/evie/pump_cmd"),
    "external_force_source": source_param("the external force topic"),
}

#: Parameters whose change needs a new estimator (a new gain design).
DESIGN_PARAMETERS = ("form", "gain", "poles", "height_sigma", "velocity_sigma",
                     "process_noise")


#: Largest innovation_threshold without the override: NIS of a 10-sigma innovation.
SAFE_INNOVATION = 100.0


def resolve_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """The defaults overridden by ``values``, each coerced and the pairs checked.

    Raises
    ------
    ObserverModelError
        One line naming the parameter.
    """
    try:
        v = resolve(PARAMETERS, values)
    except ParameterValueError as exc:
        raise ObserverModelError(f"parameter {exc}") from None
    for lo, hi in (("height_min", "height_max"), ("velocity_min", "velocity_max")):
        if not v[lo] < v[hi]:
            raise ObserverModelError(f"{lo} must be < {hi}, got {v[lo]} and {v[hi]}")
    if v["stuck_samples"] == 1:
        raise ObserverModelError("parameter stuck_samples must be 0 (off) or >= 2 (one "
                                 "height is always the same as itself), got 1")
    safety_note(v)
    return v


def safety_note(v: Mapping[str, Any]) -> str:
    """The observer's safety limit (``evie_ros_common.safety``): ``innovation_threshold`` at
    most ``SAFE_INNOVATION``; "" within it, the line when ``allow_unsafe_limits`` lets it
    through.

    Raises
    ------
    ObserverModelError
        Beyond it without ``allow_unsafe_limits``.
    """
    from evie_ros_common.safety import check_safe

    try:
        return check_safe("innovation_threshold", v["innovation_threshold"],
                          (0.0, SAFE_INNOVATION), "a 10-sigma innovation of one measured "
                          "channel is a fault, not noise; above it DEGRADED never flags a "
                          "model mismatch", v["allow_unsafe_limits"])
    except ParameterValueError as exc:
        raise ObserverModelError(f"parameter {exc}") from None


def make_estimator(v: Mapping[str, Any], model: LiftedModel | DictionaryModel) -> Estimator:
    """The estimator the parameters ask for, designed on ``model``.

    ``estimator: ekf`` runs the plant physics of the model layer (``evie_model.plant``, the
    simulator's own; the EKF is a baseline for simulated runs). ``form``: ``model`` is the
    file's own form, ``dictionary`` needs a dictionary-lifted model, ``feedthrough`` and
    ``paper`` run the lifted model (the file's, or the one a dictionary file carries).

    Raises
    ------
    ValueError
        (named subclasses) a design the model cannot carry: unobservable, unstable poles, a
        form the model file does not hold.
    """
    if v["estimator"] == "ekf":
        from evie_estimator.observers.ekf import EKFConfig, PhysicsEKF
        from evie_model.plant import Plant
        from evie_model.plant_params import PlantParams

        plant_file = v["ekf_plant_file"]
        params = PlantParams.from_yaml(plant_file) if plant_file else PlantParams()
        return PhysicsEKF(Plant(params), model.dt, EKFConfig(
            height_sigma=v["height_sigma"], velocity_sigma=v["velocity_sigma"],
            disturbance=v["ekf_disturbance"]))
    if isinstance(model, DictionaryModel) and v["form"] in ("feedthrough", "paper"):
        if model.lifted is None:
            raise ObserverModelError(f"form {v['form']!r}: the model file holds a "
                                     "dictionary-lifted model without a lifted one")
        model = model.lifted  # the lifted N4SID model the file carries along
    elif not isinstance(model, DictionaryModel) and v["form"] == "dictionary":
        raise ObserverModelError("form 'dictionary': the model file holds a lifted (N4SID, "
                                 "4-state) model, no dictionary")
    form = {"model": None, "feedthrough": True, "paper": False, "dictionary": None}[
        v["form"]]
    q = tuple(float(x) for x in v["process_noise"])
    if isinstance(model, DictionaryModel) and any(q):
        raise ObserverModelError("process_noise (4 variances) is for the 4-state lifted "
                                 "forms; the dictionary form uses the model's Q")
    cfg = ObserverConfig(
        gain=v["gain"], poles=tuple(float(p) for p in v["poles"]),
        height_sigma=v["height_sigma"], velocity_sigma=v["velocity_sigma"],
        feedthrough=form, process_noise=None if not any(q) else q)
    return make_observer(model, cfg)


def runtime_config(v: Mapping[str, Any], thrust_coefficient: float,
                   voltage_region: tuple[float, float] | None = None) -> RuntimeConfig:
    """The runtime's gating and timing from the parameters (``thrust_coefficient`` [N/V^2]:
    the model file's k_T, or the parameter; ``voltage_region`` [V]: the model's identified
    pump voltages, :func:`identified_voltages`)."""
    return RuntimeConfig(
        sensor_timeout=v["sensor_timeout"], height_range=(v["height_min"], v["height_max"]),
        velocity_range=(v["velocity_min"], v["velocity_max"]),
        innovation_threshold=v["innovation_threshold"], thrust_coefficient=thrust_coefficient,
        voltage_limit=v["voltage_limit"], input_timeout=v["input_timeout"],
        stamp_jump=v["stamp_jump"], timeline_confirm=v["timeline_confirm"],
        check=CheckConfig(false_alarm_rate=v["model_check.false_alarm_rate"],
                          window=v["model_check.window"], warmup=v["model_check.warmup"],
                          outside_voltage=v["model_check.outside_voltage"],
                          voltage_region=voltage_region),
        gate=GateConfig(spike_gate=v["spike_gate"], scale_window=v["gate_scale_window"],
                        max_rejections=v["gate_max_rejections"],
                        stuck_samples=v["stuck_samples"], stuck_tolerance=v["stuck_tolerance"],
                        height_sigma=v["height_sigma"], velocity_sigma=v["velocity_sigma"],
                        push_change=v["gate_push_change"], push_hold=v["gate_push_hold"],
                        push_scale=v["gate_push_scale"]))


def identified_voltages(model: LiftedModel | DictionaryModel) -> tuple[float, float] | None:
    """[V] the pump voltages ``model`` was identified on (its file's
    ``source.operating_region.voltage``), or None where the file does not say."""
    region = ((model.source or {}).get("operating_region") or {}).get("voltage")
    try:
        lo, hi = (float(x) for x in region)
    except (TypeError, ValueError):
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi else None


def error_form(v: Mapping[str, Any], model: LiftedModel | DictionaryModel) -> str:
    """The form the parameters run ``model`` as: ``dictionary``, ``feedthrough`` or
    ``paper`` (the one whose error model the bands use)."""
    if v["form"] in ("feedthrough", "paper"):
        return v["form"]
    if isinstance(model, DictionaryModel):
        return "dictionary"
    return "feedthrough" if model.feedthrough else "paper"


@dataclass(frozen=True)
class ObserverSetup:
    """Everything an observer runs on, built once from the parameters and the model: what
    the node, ``simulate`` and ``reobserve`` share (``build_observer``).

    Attributes
    ----------
    model : LiftedModel or DictionaryModel
    estimator : Estimator
    config : RuntimeConfig
    external : str or None
        How a known external force stream is stamped (``external_kind``).
    error_model : ErrorModel or None
        The held-out error of the form that runs (the bands and the check's calibration).
    k_thrust : float
        [N/V^2] pump k_T, and ``k_thrust_origin`` where it came from.
    notes : tuple of str
        What to say once at start (a model file without an error model).
    """

    model: LiftedModel | DictionaryModel
    estimator: Estimator
    config: RuntimeConfig
    external: str | None
    error_model: ErrorModel | None
    k_thrust: float
    k_thrust_origin: str
    notes: tuple[str, ...] = ()

    def runtime(self) -> ObserverRuntime:
        """A fresh runtime on this setup (no filter state yet)."""
        return ObserverRuntime(self.estimator, self.config, self.external, self.error_model)


def build_observer(v: Mapping[str, Any], model: LiftedModel | DictionaryModel
                   ) -> ObserverSetup:
    """The observer the resolved parameters ``v`` ask for, on ``model``: its period checked,
    k_T from the model file (else the parameter), the estimator designed, the runtime's
    configuration and the form's error model.

    Raises
    ------
    ValueError
        (named subclasses) as ``check_period`` and ``make_estimator``.
    """
    check_period(v, model)
    kt, kt_origin = thrust_coefficient(model.source or {}, v["thrust_coefficient"])
    estimator = make_estimator(v, model)
    notes: tuple[str, ...] = ()
    error_model = None
    if v["estimator"] != "ekf":
        error_model, note = error_model_of(model, error_form(v, model))
        notes = (note,) if note else ()
    return ObserverSetup(model, estimator, runtime_config(v, kt, identified_voltages(model)),
                         external_kind(v),
                         error_model, kt, kt_origin, notes)


def external_kind(v: Mapping[str, Any]) -> str | None:
    """How the known external force stream is stamped: every supported source reports the
    force of a sample at its stamp (docs/conventions.md); None without one."""
    return "sample" if v["external_force_topic"] else None


def check_period(v: Mapping[str, Any], model: LiftedModel | DictionaryModel) -> None:
    """The model's dt must be one the node can run, and ``period`` 0 or that dt.

    Raises
    ------
    ObserverModelError, ModelFileError
    """
    check_node_dt(model)
    if v["period"] and not math.isclose(v["period"], model.dt, rel_tol=1e-9):
        raise ObserverModelError(
            f"model dt {model.dt} s does not match the timer period {v['period']} s")
