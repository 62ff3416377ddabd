"""`ros2 run evie_estimator observer_node`: onboard estimates of Fg and Fd (node evie_observer)."""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.config import (
    DESIGN_PARAMETERS,
    PARAMETERS,
    build_observer,
    identified_voltages,
    make_estimator,
    resolve_values,
    runtime_config,
    safety_note,
)
from evie_estimator.observers.dictionary_observer import DictionaryObserver
from evie_estimator.observers.estimates import Estimate
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_estimator.observers.messages import fill_estimate
from evie_estimator.observers.runtime import ObserverRuntime
from evie_model.model_file import resolve_model_path
from evie_model.status import Status
from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState
from evie_ros_common import diagnostics
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.managed_node import ManagedNode
from evie_ros_common.node import LOOP_QOS, run_node
from evie_ros_common.node_params import declare, merge_changes
from evie_ros_common.stamps import stamp_ns
from evie_ros_common.topics import ESTIMATE, PUMP_CMD, STATE
from evie_ros_common.trusted_subscription import TrustedSubscription, destroy_trusted

__all__ = ["ObserverNode", "main"]


_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_LEVEL = {Status.OK: diagnostics.OK, Status.DEGRADED: diagnostics.WARN,
          Status.MISMATCH: diagnostics.ERROR, Status.STALE: diagnostics.ERROR}


class ObserverNode(ManagedNode):
    """Node ``evie_observer``: ``/evie/state`` + ``/evie/pump_cmd`` in, ``/evie/estimate`` out.

    A lifecycle node (:class:`evie_ros_common.managed_node.ManagedNode`): ``configure`` loads
    the model, designs the observer and creates the topics; ``activate`` starts estimating
    (from a fresh filter) and publishing; ``deactivate`` stops both; ``cleanup`` and
    ``shutdown`` release the model and the topics. With ``autostart`` (the default) the
    constructor configures and activates. A timer at the model's dt steps the core
    (``ObserverRuntime`` around ``LiftedObserver``); callbacks only convert messages.
    Keyword arguments go to ``Node`` (tests pass ``context=`` and ``parameter_overrides=``).

    Raises
    ------
    ValueError
        (named subclasses) with ``autostart``: the model file is missing, malformed or
        incompatible, or a parameter is inconsistent; ``OSError`` if the model file cannot
        be read. Without it only a start value outside its declared range raises.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("evie_observer", PARAMETERS, "estimator", **kwargs)
        self._values = self._declare_parameters()
        self._released()
        self._rx = {"state": 0, "pump_cmd": 0, "external_force": 0}
        self._published = self._ticks = 0
        self.watch_parameters()
        if self._values["autostart"]:
            self.autostart()

    def _declare_parameters(self) -> dict[str, Any]:
        """Declare the node's parameters (rclpy checks each declared range)."""
        try:
            return declare(self, PARAMETERS, managed=True)
        except ParameterValueError as exc:
            raise ObserverModelError(f"parameter {exc}") from None

    # ---------------------------------------------------------------- lifecycle
    def _configure(self) -> None:
        """Resolve the parameters, load the model, build the core, create topics and timers."""
        v = self._values = resolve_values(self.parameter_values())
        self._build_core(v)
        self._wire_topics(v)
        self._start(v)

    def _activate(self) -> None:
        """Estimate from a fresh filter (a reactivated node does not carry an old one on)."""
        rt, setup = self._runtime, self._setup
        self._runtime = ObserverRuntime(rt.observer, rt.config, setup.external,
                                        setup.error_model)
        self._last = None
        self._window = _Window()

    def _deactivate(self) -> None:
        self._wait_timer.cancel()

    def _release(self) -> None:
        """Free the subscriptions, the publisher, the timers and the model."""
        destroy_trusted(self)
        for timer in self._timers_made:
            self.destroy_timer(timer)
        if self._pub is not None:
            self.destroy_lifecycle_publisher(self._pub)
        self._released()

    def _released(self) -> None:
        """What configure makes, as before it (or after cleanup)."""
        self.model = self.model_path = self._runtime = self._pub = None
        self._timers_made: list[Any] = []
        self._inputs: dict[str, TrustedSubscription] = {}
        self._last: Estimate | None = None

    def _build_core(self, v: dict[str, Any]) -> None:
        """Load the model and build the observer core (``ObserverRuntime``) on it."""
        from evie_model.model_file import load_model

        path = resolve_model_path(v["model_file"])
        if not path.is_file():
            raise ObserverModelError(f"model file {path} does not exist")
        self.model, self.model_path = load_model(path), path
        self._setup = build_observer(v, self.model)
        self._kt, self._kt_origin = self._setup.k_thrust, self._setup.k_thrust_origin
        self._ext_topic = v["external_force_topic"]
        self._runtime = self._setup.runtime()

    def _wire_topics(self, v: dict[str, Any]) -> None:
        """Create the estimate publisher (managed) and the input subscriptions."""
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=v["input_depth"],
                         reliability=_RELIABILITY[v["input_reliability"]])
        # Output: the loop QoS (lockstep must not lose an estimate; see LOOP_QOS).
        self._pub = self.create_lifecycle_publisher(GroundEffectEstimate, ESTIMATE,
                                                    LOOP_QOS)
        self._msg = GroundEffectEstimate()
        self._inputs = {"state": TrustedSubscription(self, VerticalState, STATE,
                                                     self._on_state, qos, v["state_source"],
                                                     "state_source"),
                        "pump_cmd": TrustedSubscription(self, PumpCommand, PUMP_CMD,
                                                        self._on_pump, qos,
                                                        v["pump_cmd_source"],
                                                        "pump_cmd_source")}
        if self._ext_topic:
            if v["external_force_type"] == "evie_msgs/msg/SimTruth":
                ext_type, on_ext = SimTruth, self._on_truth
            else:
                from geometry_msgs.msg import WrenchStamped

                ext_type, on_ext = WrenchStamped, self._on_wrench
            self._inputs["external_force"] = TrustedSubscription(
                self, ext_type, self._ext_topic, on_ext, qos, v["external_force_source"],
                "external_force_source")

    def _start(self, v: dict[str, Any]) -> None:
        """Create the timers, and log what runs."""
        self._window = _Window()
        # Estimates go out as soon as a sample's inputs are in (the callbacks poll). The timer
        # on the node clock (sim time under use_sim_time) publishes predictions through a
        # sensor outage; the steady one-shot closes a wait for a late input. (Diagnostics
        # run on the steady clock too, in every state: ManagedNode.)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._wait_timer = self.create_timer(max(v["input_timeout"], 1e-4), self._on_wait,
                                             clock=steady)
        self._wait_timer.cancel()
        self._timers_made = [self.create_timer(self.model.dt, self._on_tick), self._wait_timer]
        self._last_tick_wall = time.monotonic()
        self.get_logger().info(
            f"model {self.model_path} (dt {self.model.dt} s, inputs {self.model.inputs}), "
            f"{self._describe()}, k_T {self._kt:.4g} N/V^2 from the {self._kt_origin}")
        note = safety_note(self._values)
        if note:  # a safety limit allow_unsafe_limits let through
            self.get_logger().warning(note)
        for note in self._setup.notes:  # e.g. a model file without an error model
            self.get_logger().warning(note)

    # ---------------------------------------------------------------- configuration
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

    def _checked_changes(self, params: list[Parameter]) -> tuple:
        """The new values, and the estimator and runtime configuration they ask for (None,
        None while unconfigured: the next configure uses the values)."""
        values = resolve_values(merge_changes(PARAMETERS, self._values, params))
        if not self.lifecycle.configured:
            return values, None, None
        cfg = runtime_config(values, self._kt, identified_voltages(self.model))
        redesign = any(values[k] != self._values[k] for k in DESIGN_PARAMETERS)
        return values, make_estimator(values, self.model) if redesign else None, cfg

    def _apply_changes(self, pending: tuple) -> None:
        values, est, cfg = pending
        self._values = values
        if cfg is None:
            return
        self._runtime.reconfigure(observer=est, config=cfg)
        if est is not None:
            self.get_logger().info(f"observer redesigned: {self._describe()}")

    # ---------------------------------------------------------------- inputs
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def destroy_node(self) -> None:
        destroy_trusted(self)  # the input subscriptions are Waitables rclpy does not free
        super().destroy_node()

    # Each input handler returns whether the runtime accepted the message (the trusted-source
    # rule locks onto the first publisher with an accepted one).
    def _on_state(self, msg: VerticalState) -> bool:
        if not self.lifecycle.take():
            return False
        self._rx["state"] += 1
        now = self._now()
        dropped = self._runtime.add_measurement(stamp_ns(msg.header.stamp), msg.height,
                                                msg.velocity, now, time.monotonic_ns())
        self._poll(now)
        return dropped is None

    def _on_pump(self, msg: PumpCommand) -> bool:
        if not self.lifecycle.take():
            return False
        self._rx["pump_cmd"] += 1
        now = self._now()
        dropped = self._runtime.add_pump_voltage(stamp_ns(msg.header.stamp), msg.voltage, now)
        self._poll(now)
        return dropped is None

    def _on_truth(self, msg: SimTruth) -> bool:
        return self._on_external(msg.header.stamp, msg.external_force)

    def _on_wrench(self, msg: Any) -> bool:
        return self._on_external(msg.header.stamp, msg.wrench.force.z)

    def _on_external(self, stamp: Any, force: float) -> bool:
        if not self.lifecycle.take():
            return False
        self._rx["external_force"] += 1
        now = self._now()
        dropped = self._runtime.add_external_force(stamp_ns(stamp), force, now)
        self._poll(now)
        return dropped is None

    # ---------------------------------------------------------------- estimates
    def _poll(self, now: int | None = None) -> None:
        rt = self._runtime
        for est in rt.poll(self._now() if now is None else now, time.monotonic_ns()):
            self._publish(est)
        if rt.pending:
            self._wait_timer.reset()  # closes the wait if the input never comes

    def _on_wait(self) -> None:
        self._wait_timer.cancel()
        if self.lifecycle.active:
            self._poll()

    def _on_tick(self) -> None:
        if not self.lifecycle.active:
            return
        self._ticks += 1
        self._last_tick_wall = time.monotonic()
        self._poll()

    def _publish(self, est: Estimate) -> None:
        self._pub.publish(fill_estimate(self._msg, est))  # one message, refilled
        self._published += 1
        self._last = est
        self._window.add(est)

    # ---------------------------------------------------------------- introspection
    @property
    def runtime(self) -> ObserverRuntime | None:
        """The core in use, None while unconfigured (read-only use: tests and diagnostics)."""
        return self._runtime

    @property
    def inputs(self) -> dict[str, TrustedSubscription]:
        """The input subscriptions by stream (their source locks and counts)."""
        return dict(self._inputs)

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

    def _status(self) -> tuple[bytes, str, dict[str, str]]:
        """The estimator's /diagnostics while configured (ManagedNode publishes them)."""
        rt = self._runtime
        last = self._last
        w = self._window.take()
        if last is None:
            level, message = diagnostics.WARN, "waiting for the first /evie/state"
            status = Status.STALE
        else:
            status = rt.wall_status(self._now(), time.monotonic_ns())
            level = _LEVEL[status]
            message = {Status.OK: "estimating", Status.STALE: "no measurement: predicting",
                       Status.DEGRADED: "inputs dropped, large innovations or out of "
                                        "range",
                       Status.MISMATCH: "the model no longer fits the robot "
                                        f"({rt.trust.check.reason or 'innovations'})"}[status]
        values = {
            "status": status.name,
            "estimator": self._describe(),
            "model_file": str(self.model_path),
            "dt [s]": f"{self.model.dt:g}",
            "thrust_coefficient [N/V^2]": f"{self._kt:.6g} ({self._kt_origin})",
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
        for name, sub in self._inputs.items():
            values.update(sub.diagnostics(name))
        for key, n in rt.drops.items():
            stream, reason = key.split(".")
            values[f"{stream}_dropped_{reason}"] = str(n)
        for key, n in rt.counts.items():
            values[key] = str(n)
        values.update(_check_values(rt.trust.check, last))
        return level, message, values


def _check_values(check: Any, last: Estimate | None) -> dict[str, str]:
    """The model check's and the bands' part of /diagnostics (the last estimate's bands)."""
    std = last.std if last is not None else [math.nan] * 4
    return {
        "model_check": "alarm" if check.alarm else ("clear" if check.ready else "warming up"),
        "model_check_reason": check.reason or "-",
        "model_check_ratio": f"{check.ratio:.4g}",
        "model_check_threshold": f"{check.threshold:.6g}",
        "model_check_calibrated": str(check.calibrated).lower(),
        "model_check_alarms": str(check.alarms),
        "model_check_flagged": str(check.flagged),
        "model_check_checked": str(check.checked),
        "height_std [m]": f"{std[0]:.4g}", "velocity_std [m/s]": f"{std[1]:.4g}",
        "ground_force_std [N]": f"{std[2]:.4g}", "drag_force_std [N]": f"{std[3]:.4g}",
    }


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
