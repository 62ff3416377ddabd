"""`ros2 run evie_estimator observer_node`: onboard estimates of Fg and Fd (node evie_observer)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from evie_estimator.dictionary_model import DictionaryModel
from evie_estimator.dictionary_observer import DictionaryObserver
from evie_estimator.model_file import resolve_model_path, thrust_coefficient
from evie_estimator.observer import LiftedObserver, ObserverConfig
from evie_estimator.observer_errors import ObserverModelError
from evie_estimator.observer_runtime import Estimate, ObserverRuntime, RuntimeConfig, Status
from evie_estimator.observers import make_observer
from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState
from evie_sim_node.node_support import LOOP_QOS, run_node, stamp_ns

__all__ = ["ObserverNode", "main", "PARAMETERS"]

_ESTIMATORS = ("lifted", "ekf")
_FORMS = ("model", "feedthrough", "paper", "dictionary")
_GAINS = ("kalman", "poles")
_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_EXTERNAL_TYPES = ("evie_msgs/msg/SimTruth", "geometry_msgs/msg/WrenchStamped")
_LEVEL = {Status.OK: DiagnosticStatus.OK, Status.DEGRADED: DiagnosticStatus.WARN,
          Status.STALE: DiagnosticStatus.ERROR}


@dataclass(frozen=True)
class _Param:
    default: Any
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()


# Every parameter, its unit and range; config/observer.yaml documents the same defaults.
PARAMETERS: dict[str, _Param] = {
    "model_file": _Param("", "lifted model YAML; '' or 'default' = the model shipped in "
                         "share/evie_estimator/models/default.yaml", read_only=True),
    "estimator": _Param("lifted", "lifted (the identified lifted model, default) or ekf (EKF "
                        "on the simulator's default physics: an upper-bound baseline)",
                        read_only=True, choices=_ESTIMATORS),
    "ekf_disturbance": _Param(False, "estimator ekf: also estimate an unknown extra force as a "
                              "random walk (for runs where the push is not known)",
                              read_only=True),
    "ekf_plant_file": _Param("", "estimator ekf: the plant's parameters (evie_sim_node "
                             "PlantParams YAML, flat or the simulator's params file); '' = the "
                             "simulator's defaults", read_only=True),
    "period": _Param(0.0, "[s] timer period; 0 = the model's dt. Any other value must equal "
                     "the model's dt, or the node does not start", (0.0, 10.0), True),
    "form": _Param("model", "form: model (the file's), dictionary (a dictionary-lifted "
                   "model file), feedthrough (exact, with D) or paper (D = 0) of the lifted "
                   "model (the file's, or the one a dictionary file carries)",
                   choices=_FORMS),
    "gain": _Param("kalman", "kalman (steady-state, identified noise) or poles (placement)",
                   choices=_GAINS),
    "poles": _Param([0.6, 0.6, 0.7, 0.7], "discrete observer poles (4, real, |p| < 1) for "
                    "gain 'poles'"),
    "height_sigma": _Param(5e-5, "[m] height sensor noise sigma", (1e-9, 1.0)),
    "velocity_sigma": _Param(1.939e-3, "[m/s] velocity sensor noise sigma", (1e-9, 10.0)),
    "process_noise": _Param([0.0, 0.0, 0.0, 0.0], "lifted process-noise variances [m^2, "
                            "m^2/s^2, N^2, N^2]; all 0 = the model's identified C Q C^T"),
    "sensor_timeout": _Param(0.1, "[s] no accepted /evie/state for this long: predict only, "
                             "status STALE", (1e-3, 60.0)),
    "input_timeout": _Param(0.02, "[s] wall time; longest wait for a sample's inputs (the "
                            "command answering the previous sample, the known force of this "
                            "one) before it is filtered with the inputs at hand",
                            (0.0, 10.0), True),
    "stamp_jump": _Param(1.0, "[s] a stamp this far ahead of the newest accepted one is "
                         "dropped as future_stamp", (1e-3, 3600.0)),
    "timeline_confirm": _Param(5, "measurements in a row on a time line of their own (older "
                               "or far newer stamps) that restart the filter on it (a "
                               "restarted source)", (1, 1000)),
    "height_min": _Param(-0.005, "[m] lowest physically possible height", (-1.0, 10.0)),
    "height_max": _Param(0.2, "[m] highest physically possible height", (-1.0, 10.0)),
    "velocity_min": _Param(-2.0, "[m/s] lowest physically possible velocity", (-100.0, 100.0)),
    "velocity_max": _Param(2.0, "[m/s] highest physically possible velocity", (-100.0, 100.0)),
    "voltage_limit": _Param(48.0, "[V] pump commands with |V| above are dropped", (0.0, 1e3)),
    "innovation_threshold": _Param(25.0, "normalised innovation squared (chi^2, 2 dof) above "
                                   "which the status is DEGRADED", (0.0, 1e12)),
    "thrust_coefficient": _Param(2.43e-3, "[N/V^2] pump k_T in thrust = k_T V^2, used when the "
                                 "model file does not record it", (1e-9, 10.0)),
    "external_force_topic": _Param("", "known external force input; '' = none (zero)",
                                   read_only=True),
    "external_force_type": _Param("evie_msgs/msg/SimTruth", "message type of the external "
                                  "force topic: SimTruth (field external_force) or "
                                  "WrenchStamped (force.z)", read_only=True,
                                  choices=_EXTERNAL_TYPES),
    "input_reliability": _Param("reliable", "QoS reliability of the input subscriptions: "
                                "reliable (lossless, needs reliable publishers) or "
                                "best_effort (also matches best-effort sensor drivers)",
                                read_only=True, choices=tuple(_RELIABILITY)),
    "input_depth": _Param(100, "keep-last depth of the input subscriptions [messages]",
                          (1, 1000), True),
}
_DESIGN = ("form", "gain", "poles", "height_sigma", "velocity_sigma", "process_noise")


class ObserverNode(Node):
    """Node ``evie_observer``: ``/evie/state`` + ``/evie/pump_cmd`` in, ``/evie/estimate`` out.

    A timer at the model's dt steps the core (``ObserverRuntime`` around the model's observer);
    callbacks only convert messages. Keyword arguments go to ``Node`` (tests pass
    ``context=`` and ``parameter_overrides=``).

    Raises
    ------
    ValueError
        (named subclasses) the model file is missing, malformed or incompatible, or a
        parameter is inconsistent; ``OSError`` if the model file cannot be read.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("evie_observer", **kwargs)
        for name, p in PARAMETERS.items():
            desc = ParameterDescriptor(description=p.description, read_only=p.read_only)
            if p.range is not None and isinstance(p.default, float):
                desc.floating_point_range = [FloatingPointRange(
                    from_value=float(p.range[0]), to_value=float(p.range[1]))]
            elif p.range is not None:
                desc.integer_range = [IntegerRange(from_value=int(p.range[0]),
                                                   to_value=int(p.range[1]))]
            if p.choices:
                desc.additional_constraints = "one of: " + ", ".join(p.choices)
            self.declare_parameter(name, p.default, desc)
        v = self._values = {name: self.get_parameter(name).value for name in PARAMETERS}
        for name, p in PARAMETERS.items():
            if p.choices and v[name] not in p.choices:
                raise ObserverModelError(f"parameter {name}: {v[name]!r} is not one of "
                                         f"{', '.join(p.choices)}")
        from evie_estimator.model_file import load_model

        self.model_path = resolve_model_path(v["model_file"])
        if not self.model_path.is_file():
            raise ObserverModelError(f"model file {self.model_path} does not exist")
        self.model = load_model(self.model_path)
        if v["period"] and not math.isclose(v["period"], self.model.dt, rel_tol=1e-9):
            raise ObserverModelError(
                f"model dt {self.model.dt} s does not match the timer period {v['period']} s")
        self._kt, self._kt_source = thrust_coefficient(self.model.source or {},
                                                       v["thrust_coefficient"])
        self._ext_topic = v["external_force_topic"]
        self._runtime = ObserverRuntime(self._make_estimator(v), self._runtime_config(v),
                                        external="sample" if self._ext_topic else None)
        self._pending: tuple[dict[str, Any], Any, RuntimeConfig] | None = None

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=v["input_depth"],
                         reliability=_RELIABILITY[v["input_reliability"]])
        # Output: the loop QoS (lockstep must not lose an estimate; see LOOP_QOS).
        self._pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate", LOOP_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(VerticalState, "/evie/state", self._on_state, qos)
        self.create_subscription(PumpCommand, "/evie/pump_cmd", self._on_pump, qos)
        self._rx = {"state": 0, "pump_cmd": 0, "external_force": 0}
        if self._ext_topic:
            if v["external_force_type"] == "evie_msgs/msg/SimTruth":
                self.create_subscription(SimTruth, self._ext_topic, self._on_truth, qos)
            else:
                from geometry_msgs.msg import WrenchStamped

                self.create_subscription(WrenchStamped, self._ext_topic, self._on_wrench, qos)
        self._published = self._ticks = 0
        self._last: Estimate | None = None
        self._window = _Window()
        # Estimates go out as soon as a sample's inputs are in (the callbacks poll). The timer
        # on the node clock (sim time under use_sim_time) publishes predictions through a
        # sensor outage; the steady one-shot closes a wait for a late input; diagnostics run
        # on the steady clock, so that they still flow when sim time stalls.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.model.dt, self._on_tick)
        self._wait_timer = self.create_timer(max(v["input_timeout"], 1e-4), self._on_wait,
                                             clock=steady)
        self._wait_timer.cancel()
        self._last_tick_wall = time.monotonic()
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._apply)
        self.get_logger().info(
            f"model {self.model_path} (dt {self.model.dt} s, inputs {self.model.inputs}), "
            f"{self._describe()}, k_T {self._kt:.4g} N/V^2 from the {self._kt_source}")

    # ---------------------------------------------------------------- configuration
    def _make_estimator(self, v: dict[str, Any]) -> Any:
        if v["estimator"] == "ekf":
            from evie_estimator.ekf import EKFConfig, PhysicsEKF
            from evie_sim_node.params import PlantParams
            from evie_sim_node.plant import Plant

            plant_file = v["ekf_plant_file"]
            params = PlantParams.from_yaml(plant_file) if plant_file else PlantParams()
            return PhysicsEKF(Plant(params), self.model.dt, EKFConfig(
                height_sigma=v["height_sigma"], velocity_sigma=v["velocity_sigma"],
                disturbance=v["ekf_disturbance"]))
        model = self.model
        if isinstance(model, DictionaryModel) and v["form"] in ("feedthrough", "paper"):
            model = model.lifted  # the lifted N4SID model the file carries along
            if model is None:
                raise ObserverModelError(f"form {v['form']!r}: {self.model_path} holds a "
                                         "dictionary-lifted model without a lifted one")
        elif not isinstance(model, DictionaryModel) and v["form"] == "dictionary":
            raise ObserverModelError(f"form 'dictionary': {self.model_path} holds a lifted "
                                     "(N4SID, 4-state) model, no dictionary")
        form = {"model": None, "feedthrough": True, "paper": False, "dictionary": None}[
            v["form"]]
        q = tuple(float(x) for x in v["process_noise"])
        dictionary = isinstance(model, DictionaryModel)
        if dictionary and any(q):
            raise ObserverModelError("process_noise (4 variances) is for the 4-state lifted "
                                     "forms; the dictionary form uses the model's Q")
        cfg = ObserverConfig(
            gain=v["gain"], poles=tuple(float(p) for p in v["poles"]),
            height_sigma=v["height_sigma"], velocity_sigma=v["velocity_sigma"],
            feedthrough=form, process_noise=None if not any(q) else q)
        return make_observer(model, cfg)

    def _runtime_config(self, v: dict[str, Any]) -> RuntimeConfig:
        for lo, hi in (("height_min", "height_max"), ("velocity_min", "velocity_max")):
            if not v[lo] < v[hi]:
                raise ObserverModelError(f"{lo} must be < {hi}, got {v[lo]} and {v[hi]}")
        return RuntimeConfig(
            sensor_timeout=v["sensor_timeout"], height_range=(v["height_min"], v["height_max"]),
            velocity_range=(v["velocity_min"], v["velocity_max"]),
            innovation_threshold=v["innovation_threshold"], thrust_coefficient=self._kt,
            voltage_limit=v["voltage_limit"], input_timeout=v["input_timeout"],
            stamp_jump=v["stamp_jump"], timeline_confirm=v["timeline_confirm"])

    def _describe(self) -> str:
        est = self._runtime.observer
        if isinstance(est, LiftedObserver):
            form = "feedthrough" if est.feedthrough else "paper (D = 0)"
            poles = ", ".join(f"{abs(p):.4f}" for p in est.gains.poles)
            return f"{form} form, {est.gains.method} gain, |poles| {poles}"
        if isinstance(est, DictionaryObserver):
            return (f"dictionary form ({est.model.method}, {est.model.n_states} states), "
                    f"kalman gain, |poles| max {max(abs(p) for p in est.gains.poles):.4f}")
        return "physics EKF baseline"

    def _validate(self, params: list[Parameter]) -> SetParametersResult:
        values = dict(self._values)
        for p in params:
            if p.name not in PARAMETERS:
                continue  # use_sim_time and the like
            spec = PARAMETERS[p.name]
            value = p.value
            if isinstance(spec.default, float) and p.type_ == Parameter.Type.INTEGER:
                value = float(value)
            if isinstance(spec.default, list):
                value = [float(x) for x in value] if value is not None else []
                if len(value) != len(spec.default):
                    return self._refuse(f"{p.name} needs {len(spec.default)} values")
            elif not isinstance(value, type(spec.default)) or isinstance(value, bool):
                return self._refuse(f"{p.name} must be a {type(spec.default).__name__}")
            if spec.choices and value not in spec.choices:
                return self._refuse(f"{p.name} must be one of {', '.join(spec.choices)}")
            values[p.name] = value
        try:
            cfg = self._runtime_config(values)
            redesign = any(values[k] != self._values[k] for k in _DESIGN)
            est = self._make_estimator(values) if redesign else None
        except ValueError as exc:  # the package's named errors (ObserverError and kin)
            return self._refuse(str(exc))
        self._pending = (values, est, cfg)
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        self._pending = None
        self.get_logger().warning(f"parameter change refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _apply(self, params: list[Parameter]) -> None:
        if self._pending is None:
            return
        values, est, cfg = self._pending
        self._pending = None
        self._values = values
        self._runtime.reconfigure(observer=est, config=cfg)
        if est is not None:
            self.get_logger().info(f"observer redesigned: {self._describe()}")

    # ---------------------------------------------------------------- inputs
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_state(self, msg: VerticalState) -> None:
        self._rx["state"] += 1
        self._runtime.add_measurement(stamp_ns(msg.header.stamp), msg.height, msg.velocity,
                                      self._now(), time.monotonic_ns())
        self._poll()

    def _on_pump(self, msg: PumpCommand) -> None:
        self._rx["pump_cmd"] += 1
        self._runtime.add_pump_voltage(stamp_ns(msg.header.stamp), msg.voltage, self._now())
        self._poll()

    def _on_truth(self, msg: SimTruth) -> None:
        self._rx["external_force"] += 1
        self._runtime.add_external_force(stamp_ns(msg.header.stamp), msg.external_force,
                                         self._now())
        self._poll()

    def _on_wrench(self, msg: Any) -> None:
        self._rx["external_force"] += 1
        self._runtime.add_external_force(stamp_ns(msg.header.stamp), msg.wrench.force.z,
                                         self._now())
        self._poll()

    # ---------------------------------------------------------------- estimates
    def _poll(self) -> None:
        for est in self._runtime.poll(self._now(), time.monotonic_ns()):
            self._publish(est)
        if self._runtime.pending:
            self._wait_timer.reset()  # closes the wait if the input never comes

    def _on_wait(self) -> None:
        self._wait_timer.cancel()
        self._poll()

    def _on_tick(self) -> None:
        self._ticks += 1
        self._last_tick_wall = time.monotonic()
        self._poll()

    def _publish(self, est: Estimate) -> None:
        X = est.X
        msg = GroundEffectEstimate()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(est.stamp_ns, 1_000_000_000)
        msg.status = int(est.status)
        msg.height, msg.velocity = float(X[0]), float(X[1])
        msg.ground_force, msg.drag_force = float(X[2]), float(X[3])
        msg.innovation_height = float(est.innovation[0])
        msg.innovation_velocity = float(est.innovation[1])
        self._pub.publish(msg)
        self._published += 1
        self._last = est
        self._window.add(est)

    # ---------------------------------------------------------------- introspection
    @property
    def runtime(self) -> ObserverRuntime:
        """The core in use (read-only use: tests and diagnostics)."""
        return self._runtime

    @property
    def received(self) -> dict[str, int]:
        """Messages received per input stream."""
        return dict(self._rx)

    @property
    def ticks(self) -> int:
        """Timer periods so far."""
        return self._ticks

    @property
    def published(self) -> int:
        """Estimates published so far."""
        return self._published

    def _publish_diagnostics(self) -> None:
        rt = self._runtime
        last = self._last
        w = self._window.take()
        if last is None:
            level, message = DiagnosticStatus.WARN, "waiting for the first /evie/state"
            status = Status.STALE
        else:
            status = rt.wall_status(self._now(), time.monotonic_ns())
            level = _LEVEL[status]
            message = {Status.OK: "estimating", Status.STALE: "no measurement: predicting",
                       Status.DEGRADED: "inputs dropped, large innovations or out of "
                                        "range"}[status]
        values = {
            "status": status.name,
            "estimator": self._describe(),
            "model_file": str(self.model_path),
            "dt [s]": f"{self.model.dt:g}",
            "thrust_coefficient [N/V^2]": f"{self._kt:.6g} ({self._kt_source})",
            "external_force_topic": self._ext_topic or "(none: zero)",
            "published": str(self._published),
            "seconds since last tick (steady)": f"{time.monotonic() - self._last_tick_wall:.3f}",
            "estimate rate [Hz]": f"{w['rate']:.2f}",
            "innovation_height_rms [m]": f"{w['nu_h']:.6g}",
            "innovation_velocity_rms [m/s]": f"{w['nu_w']:.6g}",
            "nis_mean": f"{w['nis']:.4g}",
        }
        for name, n in self._rx.items():
            values[f"{name}_received"] = str(n)
            values[f"{name}_rate [Hz]"] = f"{self._window.rate(name, n):.2f}"
        for key, n in rt.drops.items():
            stream, reason = key.split(".")
            values[f"{stream}_dropped_{reason}"] = str(n)
        for key, n in rt.counts.items():
            values[key] = str(n)
        st = DiagnosticStatus(level=level, name="evie_observer: estimator", message=message,
                              hardware_id="evie")
        st.values = [KeyValue(key=k, value=val) for k, val in values.items()]
        array = DiagnosticArray(status=[st])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


class _Window:
    """Per-diagnostics-period aggregates: estimate rate, innovation RMS, NIS, input rates."""

    def __init__(self) -> None:
        self._t = self._t_start = time.monotonic()
        self._n = self._fresh = 0
        self._s = [0.0, 0.0, 0.0]
        self._prev: dict[str, tuple[float, int]] = {}

    def add(self, est: Estimate) -> None:
        self._n += 1
        if est.fresh:
            self._fresh += 1
            self._s[0] += float(est.innovation[0]) ** 2
            self._s[1] += float(est.innovation[1]) ** 2
            self._s[2] += est.nis

    def rate(self, name: str, count: int) -> float:
        now = time.monotonic()
        t0, c0 = self._prev.get(name, (self._t_start, 0))
        self._prev[name] = (now, count)
        return (count - c0) / (now - t0) if now > t0 else 0.0

    def take(self) -> dict[str, float]:
        now = time.monotonic()
        f = max(self._fresh, 1)
        out = {"rate": self._n / max(now - self._t, 1e-9),
               "nu_h": math.sqrt(self._s[0] / f), "nu_w": math.sqrt(self._s[1] / f),
               "nis": self._s[2] / f}
        self._t, self._n, self._fresh, self._s = now, 0, 0, [0.0, 0.0, 0.0]
        return out


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; a node that cannot start prints one line and exits 1."""
    return run_node(ObserverNode, "evie_observer", (ValueError, OSError, ParameterException),
                    args=args)


if __name__ == "__main__":
    sys.exit(main())
