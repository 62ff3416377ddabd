"""`ros2 run evie_controller controller_node`: pump voltage from the observer's estimate."""

from __future__ import annotations

import sys
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from evie_controller.config import ControllerConfig, build_controller, build_law
from evie_controller.errors import LimitsError
from evie_controller.messages import command_message
from evie_controller.parameters import PARAMETERS, resolve_values
from evie_controller.plant import LiftedPlant
from evie_controller.runtime import ControllerRuntime
from evie_model.model_file import resolve_model_path
from evie_msgs.msg import GroundEffectEstimate, PumpCommand
from evie_ros_common import diagnostics
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.managed_node import ManagedNode
from evie_ros_common.node import LOOP_QOS, run_node
from evie_ros_common.node_params import declare, merge_changes
from evie_ros_common.stamps import stamp_ns
from evie_ros_common.topics import ESTIMATE, PUMP_CMD
from evie_ros_common.trusted_subscription import TrustedSubscription, destroy_trusted

__all__ = ["ControllerNode", "main"]


# Both control topics use the loop QoS (reliable, keep-last 100: evie_ros_common.node).
CONTROL_QOS = LOOP_QOS


class ControllerNode(ManagedNode):
    """Node ``evie_controller``: ``/evie/estimate`` in, ``/evie/pump_cmd`` out, one per estimate.

    A lifecycle node (:class:`evie_ros_common.managed_node.ManagedNode`): ``configure`` loads
    the model, designs the law and creates the topics; ``activate`` starts commanding (a
    fresh watchdog; a reactivated node designs its law afresh); ``deactivate`` commands
    ``safe_voltage`` once and stops; ``cleanup`` and ``shutdown`` release the model and the
    topics. With ``autostart`` (the default) the constructor configures and activates. All
    arithmetic is in the core (`evie_controller.plant`, the laws, `.watchdog`, `.runtime`);
    this class turns messages and parameters into core calls. Keyword arguments go to
    ``Node`` (tests pass ``context=`` and ``parameter_overrides=``).

    Raises
    ------
    ValueError
        (named subclasses) with ``autostart``: the model file is missing or malformed, the
        model cannot be designed on, or the parameters are inconsistent; ``OSError`` if the
        model file cannot be read. Without it only a start value outside its declared range
        raises.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("evie_controller", PARAMETERS, "control", **kwargs)
        try:
            self._values = declare(self, PARAMETERS, managed=True)
        except ParameterValueError as exc:
            raise LimitsError(f"parameter {exc}") from None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._released()
        self.watch_parameters()
        if self._values["autostart"]:
            self.autostart()

    # ---------------------------------------------------------------- lifecycle
    def _configure(self) -> None:
        """Resolve the parameters, load the model, design the law, create the topics."""
        from evie_model.model_file import load_model

        self._values = resolve_values(self.parameter_values())
        path = resolve_model_path(self._values["model_file"])
        self.model = load_model(path)
        self.model_path = path
        self.plant = LiftedPlant.from_lifted(self.model)
        self._setup, self._law = build_controller(self._values, self.model, self.plant)
        self._config = self._setup.config
        self._runtime = self._new_runtime()
        self._pub = self.create_lifecycle_publisher(PumpCommand, PUMP_CMD, CONTROL_QOS)
        self._msg = PumpCommand()  # refilled for every command
        self._estimates = TrustedSubscription(self, GroundEffectEstimate, ESTIMATE,
                                              self._on_estimate, CONTROL_QOS,
                                              self._values["estimate_source"],
                                              "estimate_source")
        # Watchdog on the steady clock: it guards the link from the observer, so a stalled
        # (sim) clock must not stall it. (Diagnostics too, in every state: ManagedNode.)
        self._wd_timer = self.create_timer(self._runtime.watchdog.tick,
                                           self._on_watchdog_tick, clock=self._steady)
        self.get_logger().info(
            f"model {path} (dt {self.plant.dt} s), mode {self._config.mode}, setpoint "
            f"{self._config.height_setpoint * 1e3:.3f} mm, setpoints "
            f"{self._setup.region_note}, k_T {self._config.limits.k_thrust:.4g} N/V^2 from the "
            f"{self._setup.kt_origin}, input delay {self._config.input_delay} from the "
            f"{self._setup.delay_origin}")
        if self._setup.safety_note:  # a safety limit allow_unsafe_limits let through
            self.get_logger().warning(self._setup.safety_note)
        if self._setup.derived_note:
            self.get_logger().info(self._setup.derived_note)

    def _new_runtime(self) -> ControllerRuntime:
        return ControllerRuntime(self._law, self._config, self._values["stamp_jump"],
                                 self._values["timeline_confirm"], self.plant)

    def _activate(self) -> None:
        """Command from a fresh watchdog; after a deactivate, from a law designed afresh (its
        integrator and reference do not carry over the pause)."""
        if self._runtime.counts["commands"]:
            self._law = build_law(self._config, self.plant)
        self._runtime = self._new_runtime()

    def _deactivate(self) -> None:
        """The last command: safe_voltage, once (the publisher still publishes)."""
        cmd = self._runtime.stop()
        self._pub.publish(command_message(cmd.output.voltage, self.get_clock().now().to_msg(),
                                          cmd.setpoint))

    def _release(self) -> None:
        """Free the subscription, the publisher, the watchdog timer and the model."""
        destroy_trusted(self)
        if self._wd_timer is not None:
            self.destroy_timer(self._wd_timer)
        if self._pub is not None:
            self.destroy_lifecycle_publisher(self._pub)
        self._released()

    def _released(self) -> None:
        """What configure makes, as before it (or after cleanup)."""
        self.model = self.model_path = self.plant = self._setup = self._config = None
        self._law = self._runtime = self._pub = self._estimates = self._wd_timer = None

    # ---------------------------------------------------------------- configuration
    def _checked_changes(self, params: list[Parameter]) -> tuple:
        """The new values, and the set-up and law they ask for (None, None while
        unconfigured: the next configure uses the values)."""
        values = resolve_values(merge_changes(PARAMETERS, self._values, params))
        if not self.lifecycle.configured:
            return values, None, None
        setup, law = build_controller(values, self.model, self.plant, previous=self._law)
        return values, setup, law

    def _apply_changes(self, pending: tuple) -> None:
        values, setup, law = pending
        if setup is None:
            self._values = values
            return
        config = setup.config
        timeout_changed = config.estimate_timeout != self._config.estimate_timeout
        self._values, self._setup, self._config, self._law = values, setup, config, law
        self._runtime.reconfigure(law, config)
        if timeout_changed:
            self._wd_timer.cancel()
            self.destroy_timer(self._wd_timer)
            self._wd_timer = self.create_timer(self._runtime.watchdog.tick,
                                               self._on_watchdog_tick, clock=self._steady)

    # ---------------------------------------------------------------- control
    def _now(self) -> float:
        return self._steady.now().nanoseconds * 1e-9

    def destroy_node(self) -> None:
        destroy_trusted(self)  # the input subscriptions are Waitables rclpy does not free
        super().destroy_node()

    def _on_estimate(self, msg: GroundEffectEstimate) -> bool:
        """Answer an estimate; return whether it was used (not dropped by the watchdog, nor
        ignored while the node is not active)."""
        if not self.lifecycle.take():
            return False
        X = (msg.height, msg.velocity, msg.ground_force, msg.drag_force)
        cmd = self._runtime.on_estimate(self._now(), stamp_ns(msg.header.stamp) * 1e-9, X,
                                        msg.status, msg.external_force)
        if cmd is None:
            return False
        self._pub.publish(command_message(cmd.output.voltage, msg.header.stamp, cmd.setpoint,
                                          self._msg))
        return True

    def _on_watchdog_tick(self) -> None:
        if not self.lifecycle.active:
            return
        cmd = self._runtime.on_tick(self._now())
        if cmd is not None:
            self._pub.publish(command_message(cmd.output.voltage,
                                              self.get_clock().now().to_msg(), cmd.setpoint))

    # ---------------------------------------------------------------- introspection
    @property
    def estimates(self) -> TrustedSubscription | None:
        """The /evie/estimate subscription (its source lock and counts)."""
        return self._estimates

    @property
    def law(self) -> Any:
        """The law in use (read-only use: tests and diagnostics)."""
        return self._law

    @property
    def config(self) -> ControllerConfig:
        """The configuration in use."""
        return self._config

    @property
    def counts(self) -> dict[str, int]:
        """The runtime's counters (the watchdog's among them; none while unconfigured) and
        refused parameter sets."""
        counts = self._runtime.counts if self._runtime is not None else {}
        return {**counts, "refused_parameters": self.parameter_refusals}

    def _status(self) -> tuple[bytes, str, dict[str, str]]:
        """The controller's /diagnostics while configured (ManagedNode publishes them)."""
        wd = self._runtime.watchdog
        last = self._runtime.last
        law = self._law
        if wd.tripped:
            level, message = diagnostics.ERROR, "estimates unusable: safe voltage"
        elif last is not None and last.limited in ("v_max", "v_min"):
            level, message = diagnostics.WARN, f"pump saturated at {last.limited}"
        elif last is None:
            level, message = diagnostics.WARN, "no estimate yet"
        else:
            level, message = diagnostics.OK, f"{law.mode} control"
            if self._runtime.reacting:
                level = diagnostics.WARN
                message = (f"model mismatch: {self._config.on_model_mismatch} in charge "
                           f"(law {law.mode})")
        v_eq = self._config.limits.voltage(law.equilibrium.thrust)
        values = {
            "mode": law.mode,
            "height_setpoint [m]": f"{law.setpoint:.6g}",
            "reference [m]": f"{law.reference:.6g}",
            "height estimate [m]": f"{self._runtime.last_X[0]:.6g}",
            "voltage [V]": f"{law.voltage:.4g}",
            "limited": last.limited if last is not None else "",
            "integrator [m s]": f"{law.z:.6g}",
            "equilibrium voltage [V]": f"{v_eq:.4g}",
            "setpoint range [m]": f"[{law.setpoints.h_min:.6g}, {law.setpoints.h_max:.6g}]",
            "setpoint range source": self._setup.region_note,
            "k_T [N/V^2]": f"{self._config.limits.k_thrust:.6g} ({self._setup.kt_origin})",
            "safe voltage [V]": f"{self._config.safe_voltage:.4g}",
            "input delay": f"{self._config.input_delay} ({self._setup.delay_origin})",
            "model_file": str(self.model_path),
        }
        if law.mode == "lqr":
            values["closed-loop spectral radius"] = f"{law.design.spectral_radius:.6f}"
        values.update({k: str(v) for k, v in self.counts.items()})
        values.update(self._estimates.diagnostics("estimates"))
        for how, n in getattr(law, "counts", {}).items():  # the MPC's solves and fallbacks
            values[f"mpc_{how}"] = str(n)
        return level, message, values


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; a node that cannot start prints one line and exits 1."""
    return run_node(ControllerNode, "evie_controller", (ValueError, OSError, ParameterException),
                    args=args)


if __name__ == "__main__":
    sys.exit(main())
