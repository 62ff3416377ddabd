"""The lifecycle node the observer and the controller are built on (rclpy.lifecycle).

``configure`` loads and checks what the node needs and creates its topics; a failure is one
line, logged, published on /diagnostics (the ``change_state`` service carries no reason) and
leaves the node unconfigured, alive, ready for another ``configure`` once a parameter is
fixed. ``activate`` and ``deactivate`` switch the node's managed publishers and its inputs
(:mod:`evie_ros_common.lifecycle` has the rules); ``cleanup`` and ``shutdown`` release what
``configure`` made. /diagnostics runs from construction to destruction, in every state.
``autostart`` (a parameter of each node) configures and activates in the constructor, so a
standalone node starts as a plain one did, and a failed configure raises there (its main
then says why in one line and exits non-zero).

The state is rclpy's: rclpy 7.1.6 has no public getter for it, so it is read through the
node's own ``get_state`` service handler (found in ``Node.services``, called directly, no
message sent), and so are the transitions ``change_state`` may take
(``get_available_transitions``'s handler). No copy of the state is kept, and no private
attribute of rclpy's lifecycle is read or set.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.parameter import Parameter

from evie_ros_common import diagnostics
from evie_ros_common.lifecycle import Lifecycle, ManagedState
from evie_ros_common.node_params import ParameterChanges
from evie_ros_common.param_table import Param
from evie_ros_common.topics import DIAGNOSTICS

__all__ = ["ManagedNode"]

_SUCCESS, _FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class ManagedNode(ParameterChanges, LifecycleNode):
    """A lifecycle node whose parameters are a table (:mod:`evie_ros_common.param_table`).

    Subclasses implement ``_configure`` (raise with a one-line reason), ``_activate``,
    ``_deactivate`` (called while the managed publishers still publish), ``_release`` (undo
    whatever part of ``_configure`` was done) and ``_status`` (level, message and values of
    /diagnostics while configured), and the hooks of :class:`ParameterChanges`. The table's
    read-only parameters are declared settable and fixed while configured
    (:meth:`Lifecycle.refusal`).
    """

    def __init__(self, name: str, table: Mapping[str, Param], diagnostics_task: str,
                 **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self._table = table
        # rclpy's lifecycle services, by their last name: their handlers are rclpy's own
        services = {s.srv_name.rsplit("/", 1)[-1]: s for s in self.services}
        self._get_state = services["get_state"].callback
        self._get_transitions = services["get_available_transitions"].callback
        self._state_query = (GetState.Request(), GetState.Response())
        self.lifecycle = Lifecycle.with_fixed(self._rclpy_state,
                                              (n for n, p in table.items() if p.read_only))
        self._start_error: BaseException | None = None
        self._autostarting = False  # a failure is then raised, and said once, by the caller
        self._diag_name = diagnostics.status_name(self.get_fully_qualified_name(),
                                                  diagnostics_task)
        # change_state refuses a transition the state has not (rclpy 7.1.6 raises RCLError
        # there, out of the executor's spin, which stops the node): its handler, wrapped
        change = services["change_state"]
        self._change_state = change.callback
        change.callback = self._on_change_state
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        # On the steady clock: diagnostics flow when sim time stalls, and in every state.
        self.create_timer(1.0, self.publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    # ---------------------------------------------------------------- start
    def autostart(self) -> None:
        """Configure and activate now; a failed configure raises its error (node destroyed)."""
        self._autostarting = True
        try:
            configured = self.trigger_configure() == _SUCCESS
        finally:
            self._autostarting = False
        if not configured:
            error = self._start_error or RuntimeError(self.lifecycle.error)
            self.destroy_node()
            raise error
        self.trigger_activate()

    def _rclpy_state(self) -> ManagedState:
        """The state rclpy's state machine is in now (its get_state handler's answer)."""
        label = self._get_state(*self._state_query).current_state.label
        return ManagedState(label)

    def parameter_values(self) -> dict[str, Any]:
        """The table's parameters as the node holds them now."""
        return {name: self.get_parameter(name).value for name in self._table}

    def _change_refusal(self, params: list[Parameter]) -> str | None:
        """Why this lifecycle state refuses a change of ``params``, or None."""
        return self.lifecycle.refusal(p.name for p in params)

    # ---------------------------------------------------------------- transitions
    def _on_change_state(self, request: ChangeState.Request,
                         response: ChangeState.Response) -> ChangeState.Response:
        """``change_state``, refusing a transition the current state does not have: rclpy
        7.1.6 raises RCLError there, out of the executor's spin, which stops the node."""
        t = request.transition
        available = [d.transition for d in self._get_transitions(
            GetAvailableTransitions.Request(),
            GetAvailableTransitions.Response()).available_transitions]
        if not any((t.label == a.label) if t.label else (t.id == a.id) for a in available):
            self.get_logger().warning(
                f"change_state: no transition {t.label or t.id} from "
                f"{self.lifecycle.state.value} (available: "
                f"{', '.join(a.label for a in available) or 'none'})")
            response.success = False
            return response
        return self._change_state(request, response)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._start_error = None
        try:
            self._configure()
        except Exception as exc:  # noqa: BLE001 - any failure leaves the node unconfigured
            self._start_error = exc
            self._release()
            return self._failed("configure", exc, state)
        return self._entered(ManagedState.INACTIVE)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._activate()
        except Exception as exc:  # noqa: BLE001 - stays inactive, with the reason
            return self._failed("activate", exc, state)
        super().on_activate(state)  # the managed publishers publish from now on
        return self._entered(ManagedState.ACTIVE)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        super().on_deactivate(state)
        return self._entered(ManagedState.INACTIVE)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        super().on_cleanup(state)
        return self._entered(ManagedState.UNCONFIGURED)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if state.label == ManagedState.ACTIVE.value:  # shut down from active: deactivated first
            self._deactivate()  # (the controller's last command: the safe voltage)
            super().on_deactivate(state)
        self._release()
        return self._entered(ManagedState.FINALIZED)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return self._entered(ManagedState.UNCONFIGURED)

    def _entered(self, state: ManagedState) -> TransitionCallbackReturn:
        """A transition callback succeeded: rclpy enters ``state`` once it returns, so its
        /diagnostics go out for ``state`` now."""
        self.lifecycle.succeeded()
        self.get_logger().info(f"lifecycle: {state.value}")
        self.publish_diagnostics(state)
        return _SUCCESS

    def _failed(self, transition: str, exc: BaseException,
                previous: LifecycleState) -> TransitionCallbackReturn:
        """A transition callback failed: rclpy goes back to ``previous`` once it returns."""
        line = self.lifecycle.failed(transition, str(exc) or type(exc).__name__)
        if not self._autostarting:
            self.get_logger().error(line)
        self.publish_diagnostics(ManagedState(previous.label))
        return _FAILURE

    # ---------------------------------------------------------------- diagnostics
    def publish_diagnostics(self, state: ManagedState | None = None) -> None:
        """Publish this node's /diagnostics status now (the timer does, once a second), in
        ``state`` (default: rclpy's state now; a transition callback names the one it
        leads to)."""
        state = self.lifecycle.state if state is None else state
        configured = state in (ManagedState.INACTIVE, ManagedState.ACTIVE)
        level, message, values = (self._status() if configured
                                  else (diagnostics.WARN, "", {}))
        level, message = self.lifecycle.summary(level, message, state)
        self._diag_pub.publish(diagnostics.diagnostic_array(
            self._diag_name, "evie", level, message,
            {**self.lifecycle.values(state), **values}, self.get_clock().now().to_msg()))

    # ---------------------------------------------------------------- the node's part
    def _configure(self) -> None:
        raise NotImplementedError

    def _activate(self) -> None:
        raise NotImplementedError

    def _deactivate(self) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError

    def _status(self) -> tuple[bytes, str, dict[str, str]]:
        raise NotImplementedError
