"""`ros2 run evie_sim_node sim_node`: the EVIE plant as a ROS 2 node (node name evie_sim)."""

from __future__ import annotations

import sys
import time
from typing import Any

import rclpy
import rclpy.exceptions
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg

from evie_model.errors import EvieModelError
from evie_msgs.msg import PumpCommand, SimTruth, VerticalState
from evie_msgs.srv import ApplyForce, StartSimulation
from evie_ros_common import diagnostics
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.node import LOOP_QOS, run_node
from evie_ros_common.node_params import ParameterChanges, declare, merge_changes
from evie_ros_common.stamps import stamp_ns
from evie_ros_common.topics import (
    APPLY_FORCE,
    CLOCK,
    DIAGNOSTICS,
    PUMP_CMD,
    ROBOT_CLOCK,
    START,
    STATE,
    TRUTH,
    resolve,
)
from evie_ros_common.trusted_subscription import (
    TakeRefusedError,
    TrustedSubscription,
    destroy_trusted,
)
from evie_sim_node.errors import SimError
from evie_sim_node.messages import clock_message, fill_state, fill_truth, sample_stamp
from evie_sim_node.runtime import SimRuntime, TruthSample
from evie_sim_node.sensors import Measurement
from evie_sim_node.sim_config import (
    SimSetup,
    StartGate,
    answers_sample,
    build_setup,
    initial_state,
    make_runtime,
    parameter_table,
)

__all__ = ["SimNode", "main"]

#: Every topic uses the loop QoS (see evie_ros_common.node.LOOP_QOS).
QOS = LOOP_QOS
PUMP_TOPIC = PUMP_CMD


class SimNode(ParameterChanges, Node):
    """Node ``evie_sim``: publishes /evie/state, /evie/truth, /clock, /diagnostics.

    Subscribes /evie/pump_cmd (evie_msgs/PumpCommand); serves /evie_sim/apply_force and
    /evie_sim/start (under the node's namespace: ``evie_ros_common.topics``). The physics,
    the set-up and the rules are the ROS-free core's (``runtime``, ``sim_config``); this
    class turns them into messages.

    Modes
    -----
    realtime
        A steady-clock timer at ``rate_hz`` advances one step per tick and publishes.
    lockstep
        Deterministic: after start the node publishes the initial sample (t = 0); every pump
        command that answers the current sample (``sim_config.answers_sample``: stamped with
        the last /evie/state published) is applied and the plant advances until
        the next /evie/state sample is due (one step when sensor_rate_hz is 0), publishing
        truth and /clock for every step, then that state; so exactly one command per sample
        steps it, however many senders answer. A refused command (NaN, infinite, negative)
        is counted and still advances one step with the previous voltage, so a faulty
        controller cannot stall the loop. While no command arrives for
        ``lockstep_republish_period`` (wall time; 0 = never) the current sample is
        re-published for nodes that joined late. With ``autostart`` false the node waits for
        /evie_sim/start, then for the endpoints to match (``sim_config.StartGate``), before
        it publishes the initial sample (the stack starts it so, and the bag then begins at
        t = 0 in every mode).

    Every sample follows docs/conventions.md. All stamps are sim time (starting at 0), which
    /clock carries; other nodes run with use_sim_time. Parameters: ``sim_config``'s table,
    documented in config/sim.yaml; a change is validated whole and applied whole.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("evie_sim", **kwargs)
        self._table = parameter_table()
        try:
            values = declare(self, self._table)
        except ParameterValueError as exc:
            raise SimError(f"parameter {exc}") from None
        self._setup = build_setup(values)  # SimError, EvieModelError: main() says it in one line
        for note in self._setup.notes:  # a safety limit the override let through
            self.get_logger().warning(note)
        for line in self._setup.derived:
            self.get_logger().info(line)
        v = self._setup.values
        self._mode = v["mode"]
        self._frame = v["frame_id"]
        self._end_time = v["end_time"]
        self._runtime = make_runtime(self._setup)
        self.watch_parameters()
        self._make_endpoints(v)
        self._reset_counters()
        self._start_timers(v)

    def _make_endpoints(self, v: dict[str, Any]) -> None:
        """The publishers, the pump command's trusted subscription and the services."""
        self._state_pub = self.create_publisher(VerticalState, STATE, QOS)
        self._truth_pub = self.create_publisher(SimTruth, TRUTH, QOS)
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK, QOS)
        # Under a namespace its time goes to /NS/clock too, which the stack's nodes of that
        # robot follow: the global /clock carries every simulator on the graph.
        self._clock_pubs = [self._clock_pub] + (
            [self.create_publisher(ClockMsg, ROBOT_CLOCK, QOS)]
            if resolve(ROBOT_CLOCK, self.get_namespace()) != CLOCK else [])
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, QOS)
        try:
            self._pump_sub = TrustedSubscription(self, PumpCommand, PUMP_TOPIC,
                                                 self._on_pump_cmd, QOS, v["pump_cmd_source"],
                                                 "pump_cmd_source")
        except TakeRefusedError as exc:
            self.destroy_node()
            raise SimError(str(exc)) from None
        self.create_service(ApplyForce, APPLY_FORCE, self._on_apply_force)
        self.create_service(StartSimulation, START, self._on_start)
        # Keyed by the resolved names (under the node's namespace), as the start requests.
        self._outputs = {p.topic_name: p for p in (self._state_pub, self._truth_pub,
                                                    *self._clock_pubs)}

    def _reset_counters(self) -> None:
        """The counts /diagnostics reports, the last samples and the reused messages."""
        self._published = self._published_at_diag = 0
        self._diag_wall = self._wall_start = self._last_cmd_wall = time.monotonic()
        self._duplicates = 0
        self._ignored = 0  # pump commands before the start or after end_time
        self._republished = 0
        self._failed = ""
        self.last_diagnostics: dict[str, str] = {}
        self._last_state: VerticalState | None = None
        self._last_truth: SimTruth | None = None
        self._truth_msg, self._state_msg, self._clock_msg = SimTruth(), VerticalState(), ClockMsg()
        for msg in (self._truth_msg, self._state_msg):
            msg.header.frame_id = self._frame
        self._started = False
        self._regime = self._runtime.truth().regime

    def _start_timers(self, v: dict[str, Any]) -> None:
        """Begin now (``autostart``) or wait for /evie_sim/start; the mode's step timer and
        the diagnostics timer (steady clock)."""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._gate = StartGate((*self._outputs, self._pump_sub.topic), v["start_settle"],
                               v["start_match_timeout"])
        if v["autostart"]:
            self._begin()
        else:
            self._start_timer = self.create_timer(0.02, self._poll_start, clock=steady)
        if self._mode == "realtime":
            self._tick_timer = self.create_timer(self._setup.runtime.dt, self._on_tick,
                                                 clock=steady)
        elif v["lockstep_republish_period"] > 0.0:
            self.create_timer(v["lockstep_republish_period"], self._on_republish,
                              clock=steady)
        self.create_timer(v["diagnostics_period"], self._on_diagnostics, clock=steady)

    # ------------------------------------------------------------------ parameters
    def _checked_changes(self, params: list[Parameter]) -> SimSetup:
        """The set-up the changed values give (raises ParameterValueError, SimError,
        EvieModelError)."""
        return build_setup(merge_changes(self._table, self._setup.values, params))

    def _apply_changes(self, pending: SimSetup) -> None:
        self._setup = pending
        # swap whole objects once; the next step uses them
        setup = self._setup
        self._runtime.schedule_plant_changes(setup.plant, list(setup.plant_changes))
        self._runtime.config = self._setup.runtime
        if self._failed:  # a diverged state is garbage: the body starts afresh, here and now
            h0, w0 = initial_state(self._setup)
            self._runtime.reset_state(h0, w0)
            self.get_logger().warning(f"simulation restarted at t = {self._runtime.t:g} s "
                                      f"from h = {h0:g} m, w = {w0:g} m/s")
            self._failed = ""
            if self._mode == "lockstep" and self._started and not self._ended():
                self._advance_until_state()  # the step that failed answered a sample

    # ------------------------------------------------------------------ start
    @property
    def started(self) -> bool:
        """True once the initial sample is out and the plant steps."""
        return self._started

    def request_start(self, needs: dict[str, int] | None = None) -> str:
        """Start once the endpoints have matched (``autostart`` false); idempotent.

        Parameters
        ----------
        needs : dict of str to int, optional
            Least endpoints to match per topic (subscriptions of an output, publishers of
            /evie/pump_cmd), as counted by the caller. Default: every endpoint this node's
            graph shows.

        Returns
        -------
        str
            What it waits for (the /evie_sim/start response).

        Raises
        ------
        ValueError
            A topic that is neither an output nor /evie/pump_cmd.
        """
        if self._started:
            return "already started"
        needs = {resolve(t, self.get_namespace()): n for t, n in (needs or {}).items()}
        self._gate.request(needs, time.monotonic())
        waiting = self._gate.waiting(self._matches())
        if not waiting:
            return f"starting in {self._gate.settle:g} s: every endpoint has matched"
        return "starting once these have matched (matched/needed): " + ", ".join(
            f"{t} {m}/{n}" for t, (m, n) in waiting.items())

    def _on_start(self, request: StartSimulation.Request, response: StartSimulation.Response
                  ) -> StartSimulation.Response:
        try:
            if len(request.topics) != len(request.min_matched):
                raise ValueError(f"/evie_sim/start: {len(request.topics)} topics but "
                                 f"{len(request.min_matched)} counts")
            response.message = self.request_start(dict(zip(request.topics,
                                                           request.min_matched, strict=True)))
            response.accepted = True
        except ValueError as exc:
            response.accepted, response.message = False, str(exc)
        return response

    def _matches(self) -> dict[str, tuple[int, int]]:
        """Per topic: (endpoints matched, endpoints on this node's graph): the subscriptions
        to each output, and the publishers of the pump command (a lost first command would
        stall a lockstep loop)."""
        out = {t: (pub.get_subscription_count(), self.count_subscribers(t))
               for t, pub in self._outputs.items()}
        out[self._pump_sub.topic] = (self._pump_sub.get_publisher_count(),
                                     self.count_publishers(self._pump_sub.topic))
        return out

    def _poll_start(self) -> None:
        if self._started:
            return
        matches = self._matches()
        verdict = self._gate.poll(matches, time.monotonic())
        if verdict is None:
            return
        if verdict == "timeout":
            self.get_logger().warning("starting with unmatched endpoints: " + ", ".join(
                f"{t} {m}/{n}" for t, (m, n) in self._gate.waiting(matches).items()))
        self._start_timer.cancel()
        self._begin()

    def _begin(self) -> None:
        self._started = True
        self._last_cmd_wall = time.monotonic()
        first = self._runtime.initial_measurement()  # before the truth that reports it
        self._publish_truth(self._runtime.truth())
        self._publish_state([first])

    def destroy_node(self) -> None:
        destroy_trusted(self)  # the input subscriptions are Waitables rclpy does not free
        super().destroy_node()

    # ------------------------------------------------------------------ callbacks
    def _on_pump_cmd(self, msg: PumpCommand) -> bool:
        """Take a pump command; return whether it was applied (the trusted-source rule locks
        onto the first publisher with an applied one)."""
        if not self._started or self._ended():
            self._ignored += 1
            return False
        # The current sample is the last /evie/state published (there is one once started).
        if self._mode == "lockstep" and not answers_sample(
                stamp_ns(msg.header.stamp), stamp_ns(self._last_state.header.stamp)):
            self._duplicates += 1
            return False
        status = self._runtime.command(float(msg.voltage))
        if status == "refused":
            self.get_logger().warn(self._runtime.counters.last_refusal,
                                   throttle_duration_sec=1.0)
            if self._mode == "realtime":
                return False
        self._last_cmd_wall = time.monotonic()
        if self._mode == "lockstep":
            self._advance_until_state()
        return status != "refused"

    def _on_apply_force(self, request: ApplyForce.Request,
                        response: ApplyForce.Response) -> ApplyForce.Response:
        accepted, message = self._runtime.request_push(
            float(request.force), float(request.duration), float(request.start_time),
            bool(request.persistent))
        response.accepted = accepted
        response.message = message
        if not accepted:
            self.get_logger().warn(f"apply_force refused: {message}",
                                   throttle_duration_sec=1.0)
        return response

    def _ended(self) -> bool:
        return self._end_time > 0.0 and self._runtime.t >= self._end_time - 1e-9

    def _on_tick(self) -> None:
        if self._failed or not self._started or self._ended():
            return
        self._step_and_publish()

    def _advance_until_state(self) -> None:
        # one step, or as many as the sensor's rate and latency need for the next sample
        for _ in range(100000):
            if self._failed or self._ended() or self._step_and_publish():
                return

    def _step_and_publish(self) -> bool:
        try:
            truth, due = self._runtime.step()
        except (SimError, EvieModelError) as exc:  # the plant's (evie_model) too
            self._failed = str(exc)
            self.get_logger().error(f"simulation stopped: {exc}")
            return True
        self._publish_truth(truth)
        self._publish_state(due)
        return bool(due)

    def _on_republish(self) -> None:
        if not self._started or self._ended():
            return
        if time.monotonic() - self._last_cmd_wall < self._setup.values[
                "lockstep_republish_period"]:
            return
        if self._last_truth is not None:
            for pub in self._clock_pubs:
                pub.publish(clock_message(self._last_truth.header.stamp))
            self._truth_pub.publish(self._last_truth)
        if self._last_state is not None:
            self._state_pub.publish(self._last_state)
        self._republished += 1

    # ------------------------------------------------------------------ messages
    def _publish_truth(self, s: TruthSample) -> None:
        # One message object per topic, refilled each step (publish serialises at once):
        # building three messages a step cost more than the plant's step itself.
        msg = fill_truth(self._truth_msg, s)
        self._clock_msg.clock = msg.header.stamp
        for pub in self._clock_pubs:
            pub.publish(self._clock_msg)
        self._truth_pub.publish(msg)
        self._last_truth = msg
        self._regime = s.regime
        self._published += 1

    def _publish_state(self, due: list[Measurement]) -> None:
        for m in due:
            msg = fill_state(self._state_msg, m)
            self._state_pub.publish(msg)
            self._last_state = msg

    def _on_diagnostics(self) -> None:
        now = time.monotonic()
        rt = self._runtime
        c = rt.counters
        rate = (self._published - self._published_at_diag) / max(now - self._diag_wall, 1e-9)
        self._published_at_diag, self._diag_wall = self._published, now
        wall = max(now - self._wall_start, 1e-9)
        if self._failed:
            level, message = diagnostics.ERROR, self._failed
        elif not self._started:
            level = diagnostics.WARN
            message = ("waiting for endpoints to match" if self._gate.requested
                       else "waiting for /evie_sim/start")
        elif self._ended():
            level, message = diagnostics.OK, f"stopped at end_time {self._end_time:g} s"
        elif rt.timed_out:
            level = diagnostics.WARN
            message = f"no pump command: {rt.config.pump_timeout_voltage:.3f} V fallback"
        elif c.refused:
            level = diagnostics.WARN
            message = f"{c.refused} pump commands refused; regime {self._regime}"
        else:
            level, message = diagnostics.OK, f"regime {self._regime}"
        fields = {
            "mode": self._mode,
            "regime": self._regime,
            "sim_time_s": f"{rt.t:.6f}",
            "steps": c.steps,
            "publish_rate_hz": f"{rate:.1f}",
            "target_rate_hz": f"{1.0 / rt.config.dt:.1f}",
            "realtime_factor": f"{rt.t / wall:.3f}",
            "height_m": f"{rt.h:.6e}",
            "velocity_m_s": f"{rt.w:.6e}",
            "pump_voltage_v": f"{rt.applied_voltage:.3f}",
            "commands_received": c.commands,
            "commands_refused": c.refused,
            "commands_clamped": c.clamped,
            "commands_duplicate": self._duplicates,
            "commands_ignored": self._ignored,
            "started": str(self._started).lower(),
            "pump_timeout_active": str(rt.timed_out).lower(),
            "pump_timeout_voltage_v": f"{rt.config.pump_timeout_voltage:.3f}",
            "timeout_steps": c.timeout_steps,
            "pushes_applied": c.pushes,
            "pushes_refused": c.pushes_refused,
            "republished": self._republished,
            "last_refusal": c.last_refusal,
            **self._pump_sub.diagnostics("commands"),
        }
        self.last_diagnostics = {k: str(v) for k, v in fields.items()}
        self._diag_pub.publish(diagnostics.diagnostic_array(
            diagnostics.status_name(self.get_fully_qualified_name(), "plant"),
            "evie_sim", level, message, fields, sample_stamp(rt.t)))

    @property
    def pump_input(self) -> TrustedSubscription:
        """The /evie/pump_cmd subscription (its source lock and counts)."""
        return self._pump_sub

    @property
    def runtime(self) -> SimRuntime:
        """The ROS-free runtime (for tests and composition)."""
        return self._runtime


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; exit 2 with one line when it cannot start."""
    return run_node(SimNode, "evie_sim",
                    (SimError, EvieModelError, rclpy.exceptions.ParameterException, TypeError),
                    args=args, failure_code=2)


if __name__ == "__main__":
    sys.exit(main())
