"""`ros2 run evie_sim_node sim_node`: the EVIE plant as a ROS 2 node (node name evie_sim)."""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
import rclpy.exceptions
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg

from evie_msgs.msg import PumpCommand, SimTruth, VerticalState
from evie_msgs.srv import ApplyForce, StartSimulation
from evie_sim_node.node_support import LOOP_QOS, run_node, stamp_ns

from .analysis import equilibria
from .errors import SimError
from .params import PlantParams
from .runtime import RuntimeConfig, SimRuntime, TruthSample
from .sensors import HEIGHT_NOISE, VELOCITY_NOISE, Measurement, SensorParams

__all__ = ["SimNode", "main", "NODE_PARAMETERS"]

#: Every topic uses the loop QoS (see evie_sim_node.node_support.LOOP_QOS).
QOS = LOOP_QOS
PUMP_TOPIC = "/evie/pump_cmd"


def _f(lo: float, hi: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


# name -> (default, description with unit, float range or None, read_only)
NODE_PARAMETERS: dict[str, tuple[Any, str, list | None, bool]] = {
    "mode": ("realtime", "realtime (wall-clock timer at rate_hz) or lockstep (one step per "
             "pump command, deterministic)", None, True),
    "rate_hz": (200.0, "[Hz] simulation output rate (truth, state, /clock)", _f(1.0, 5000.0),
                True),
    "max_step": (1e-3, "[s] largest RK4 step; each output step uses ceil(1/(rate_hz "
                 "max_step)) sub-steps", _f(1e-6, 2e-3), False),
    "initial_height": (-1.0, "[m] initial gap; negative = the film's stable equilibrium at "
                       "initial_voltage", _f(-1.0, 1.0), True),
    "initial_velocity": (0.0, "[m/s] initial dh/dt", _f(-10.0, 10.0), True),
    "initial_voltage": (12.0, "[V] pump voltage before the first command", _f(0.0, 1000.0),
                        False),
    "seed": (0, "seed of the sensor noise generator", None, True),
    "pump_timeout": (0.5, "[s] sim time without a pump command before pump_timeout_voltage "
                     "applies; 0 = never", _f(0.0, 3600.0), False),
    "pump_timeout_voltage": (8.5, "[V] fallback voltage after pump_timeout (the pump "
                             "driver's safe voltage: the controller's safe_voltage)",
                             _f(0.0, 1000.0), False),
    "sensor_height_noise": (HEIGHT_NOISE, "[m] sigma of the measured gap (the paper's "
                            "ultrasonic sensor: 0.05 mm)", _f(0.0, 1.0), True),
    "sensor_velocity_noise": (VELOCITY_NOISE, "[m/s] sigma of the measured velocity (a "
                              "20-sample least-squares slope of 1 kHz heights: "
                              "evie_sim_node.sensors.slope_noise)", _f(0.0, 10.0), True),
    "sensor_rate_hz": (0.0, "[Hz] /evie/state rate; 0 = every step", _f(0.0, 5000.0), True),
    "sensor_latency": (0.0, "[s] delay of /evie/state behind the sample it stamps",
                       _f(0.0, 10.0), True),
    "max_push_force": (50.0, "[N] largest |force| apply_force accepts, in sum over the pushes "
                       "acting at once", _f(0.0, 1e4), False),
    "max_push_duration": (10.0, "[s] longest push apply_force accepts", _f(0.0, 3600.0),
                          False),
    "lockstep_republish_period": (0.5, "[s] wall time; in lockstep, re-publish the current "
                                  "sample when no command came for this long (for nodes "
                                  "that joined after it was published); 0 = never (the "
                                  "stack: its start handshake loses no sample, and a bag "
                                  "must hold each sample once)", _f(0.0, 60.0), True),
    "diagnostics_period": (1.0, "[s] wall time between /diagnostics messages",
                           _f(0.05, 60.0), True),
    "frame_id": ("surface", "header frame_id of published messages", None, True),
    "autostart": (True, "start stepping at once; false = publish nothing and ignore pump "
                  "commands until /evie_sim/start (evie_msgs/StartSimulation), then start "
                  "once the endpoints it names have matched", None, True),
    "end_time": (0.0, "[s] sim time of the last step: the plant stops there and ignores "
                 "pump commands from then on; 0 = never", _f(0.0, 1e9), True),
    "start_settle": (0.25, "[s] wall time; once the endpoints have matched here, wait this "
                     "long before the first sample (DDS matches each side on its own: the "
                     "remote reader of a matched writer may still be matching)",
                     _f(0.0, 60.0), True),
    "start_match_timeout": (5.0, "[s] wall time; after /evie_sim/start, start anyway once "
                            "this long has passed, naming the unmatched endpoints",
                            _f(0.0, 600.0), True),
}

_PLANT_DOC = {
    "mass": "[kg] moving mass",
    "added_mass": "[kg] heave added mass",
    "plate_length": "[m] plate long axis",
    "plate_width": "[m] plate short axis",
    "reference_area": "[m^2] plate area at which the ground-force curve is defined",
    "k_thrust": "[N/V^2] pump thrust coefficient, T = k_T V^2",
    "v_ref": "[V] reference voltage of the ground-force curves",
    "v_min": "[V] lowest pump voltage (commands below are clamped)",
    "v_max": "[V] highest pump voltage (commands above are clamped)",
    "net_weight": "[N] weight minus buoyancy, positive toward the surface",
    "drag_model": "squeeze_quadratic | linear | quadratic | mixed",
    "drag_linear": "[N s/m] linear drag Z_w (linear, mixed)",
    "drag_quadratic": "[N s^2/m^2] quadratic drag Z_ww",
    "squeeze_c0": "[N s m^2] squeeze-film coefficient c0 in c0/(h+hc)^3",
    "squeeze_hc": "[m] squeeze-film gap offset hc",
    "ground_force": "ground-force family: jet | forward | table",
    "gf_pc": "[-] pressure-cushion amplitude Pc",
    "gf_lp": "[m] pressure-cushion decay length lp",
    "gf_s": "[-] suction amplitude S",
    "gf_ls": "[m] suction length ls",
    "gf_ff": "[-] fountain amplitude Ff",
    "gf_hf": "[m] fountain centre hf",
    "gf_wf": "[m] fountain width wf",
    "roughness": "[-] surface roughness factor eps_r (0 smooth)",
    "roughness_ref": "[-] roughness at which roughness_gain is defined",
    "roughness_gain": "[-] roughness modifier gain",
    "roughness_h": "[m] roughness modifier pivot height",
    "roughness_w": "[m] roughness modifier width",
    "forward_speed": "[m/s] forward speed (forward family)",
    "forward_speed_ref": "[m/s] speed at which forward_zero_crossing holds",
    "forward_zero_crossing": "[m] film/suction zero crossing at forward_speed_ref",
    "ground_force_table": "CSV (h [m], fg [N]) of the table family",
    "table_voltage": "[V] voltage at which the table was measured",
    "contact_stiffness": "[N/m] contact spring below h = 0",
    "contact_damping": "[N s/m] contact damper below h = 0",
    "travel_limit": "[m] rig travel limit (a stop like the contact); 0 = none",
}


@dataclass(frozen=True)
class _Config:
    plant: PlantParams
    runtime: RuntimeConfig
    sensor: SensorParams
    values: dict[str, Any]


def _build_config(values: dict[str, Any]) -> _Config:
    """Validate a full parameter dict (raises SimError naming the field)."""
    plant_values = {k: values[k] for k in PlantParams.field_names()}
    plant = PlantParams.from_dict(plant_values)
    if values["mode"] not in ("realtime", "lockstep"):
        raise SimError(f"parameter 'mode': must be realtime or lockstep, got {values['mode']!r}")
    if plant.ground_force == "table":
        from .ground_force import make_ground_force

        make_ground_force(plant)  # a bad table refuses here, naming the row
    runtime = RuntimeConfig(
        dt=1.0 / values["rate_hz"],
        max_step=values["max_step"],
        initial_voltage=values["initial_voltage"],
        pump_timeout=values["pump_timeout"],
        pump_timeout_voltage=values["pump_timeout_voltage"],
        max_push_force=values["max_push_force"],
        max_push_duration=values["max_push_duration"],
    )
    sensor = SensorParams(
        height_noise=values["sensor_height_noise"],
        velocity_noise=values["sensor_velocity_noise"],
        rate_hz=values["sensor_rate_hz"],
        latency=values["sensor_latency"],
    )
    return _Config(plant, runtime, sensor, dict(values))


def _stamp(t: float) -> Time:
    sec, nsec = divmod(int(round(t * 1e9)), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


class SimNode(Node):
    """Node ``evie_sim``: publishes /evie/state, /evie/truth, /clock, /diagnostics.

    Subscribes /evie/pump_cmd (evie_msgs/PumpCommand); serves /evie_sim/apply_force and
    /evie_sim/start.

    Modes
    -----
    realtime
        A steady-clock timer at ``rate_hz`` advances one step per tick and publishes.
    lockstep
        Deterministic: after start the node publishes the initial sample (t = 0); every
        received pump command is applied and the plant advances until the next /evie/state
        sample is due (one step when sensor_rate_hz is 0), publishing truth and /clock for
        every step, then that state. While no command arrives for
        ``lockstep_republish_period`` (wall time) the current sample is re-published, so a
        controller that joined late still gets one. A command answers the current sample
        (the last /evie/state published) when its header stamp is at or after that sample's;
        one stamped earlier answers a sample already answered (a duplicate, or a late answer
        to a re-published sample) and does not advance the plant, so exactly one command
        per sample steps it, however many senders (a controller's watchdog as well as its
        law) answer. An unstamped (zero) command therefore answers only the sample at t = 0.
        A refused command (NaN, infinite, negative) is counted and still
        advances one step with the previous voltage, so a faulty controller cannot stall the
        loop. Samples published before a subscriber has matched are lost (volatile
        durability): with ``autostart`` false the node waits for /evie_sim/start, then for
        the endpoints the request names and those on its own graph to match, then
        ``start_settle``, before it publishes the initial sample (the stack starts it so,
        and the bag then begins at t = 0 in every mode).

    Truth at t_k reports the voltage applied over [t_k-1, t_k). All stamps are sim time
    (starting at 0), which /clock carries; other nodes run with use_sim_time. QoS: see
    :data:`QOS`. Parameters: :data:`NODE_PARAMETERS` and the PlantParams fields (same names;
    ``travel_limit`` 0 = none), documented in config/sim.yaml.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("evie_sim", **kwargs)
        values: dict[str, Any] = {}
        for name, (default, doc, frange, ro) in NODE_PARAMETERS.items():
            desc = ParameterDescriptor(description=doc, read_only=ro)
            if frange:
                desc.floating_point_range = frange
            if name == "seed":
                desc.integer_range = [IntegerRange(from_value=0, to_value=2**31 - 1, step=1)]
            values[name] = self.declare_parameter(name, default, desc).value
        defaults = PlantParams()
        for name in PlantParams.field_names():
            default = getattr(defaults, name)
            if name == "travel_limit":
                default = 0.0
            desc = ParameterDescriptor(description=_PLANT_DOC[name])
            values[name] = self.declare_parameter(name, default, desc).value
        self._config = _build_config(values)  # raises SimError: main() reports it in one line
        cfg = self._config
        self._mode = values["mode"]
        self._frame = values["frame_id"]
        x0 = (values["initial_height"], values["initial_velocity"])
        if x0[0] < 0.0:
            eqs = [e for e in equilibria(cfg.plant, cfg.runtime.initial_voltage) if e.stable]
            off = [e for e in eqs if not e.in_contact]
            x0 = ((off or eqs)[0].height if eqs else 2e-3, x0[1])
        self._runtime = SimRuntime(cfg.plant, cfg.runtime, cfg.sensor,
                                   np.random.default_rng(values["seed"]), x0)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._state_pub = self.create_publisher(VerticalState, "/evie/state", QOS)
        self._truth_pub = self.create_publisher(SimTruth, "/evie/truth", QOS)
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QOS)
        self._pump_sub = self.create_subscription(PumpCommand, PUMP_TOPIC,
                                                  self._on_pump_cmd, QOS)
        self.create_service(ApplyForce, "/evie_sim/apply_force", self._on_apply_force)
        self.create_service(StartSimulation, "/evie_sim/start", self._on_start)

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._published = 0
        self._published_at_diag = 0
        self._diag_wall = time.monotonic()
        self._wall_start = self._diag_wall
        self._duplicates = 0
        self._ignored = 0  # pump commands before the start or after end_time
        self._end_time = values["end_time"]
        self._republished = 0
        self._last_cmd_wall = time.monotonic()
        self._failed = ""
        self.last_diagnostics: dict[str, str] = {}
        self._last_state: VerticalState | None = None
        self._last_truth: SimTruth | None = None
        self._started = False
        self._regime = self._runtime.truth().regime
        self._start_deadline: float | None = None  # set by a start request
        self._start_needs: dict[str, int] = {}  # topic -> endpoints to match first
        self._match_timeout = values["start_match_timeout"]
        self._settle = values["start_settle"]
        self._matched_at: float | None = None  # when every endpoint had matched here
        self._outputs = {"/evie/state": self._state_pub, "/evie/truth": self._truth_pub,
                         "/clock": self._clock_pub}
        if values["autostart"]:
            self._begin()
        else:
            self._start_timer = self.create_timer(0.02, self._poll_start, clock=steady)
        if self._mode == "realtime":
            self._tick_timer = self.create_timer(cfg.runtime.dt, self._on_tick, clock=steady)
        elif values["lockstep_republish_period"] > 0.0:
            self.create_timer(values["lockstep_republish_period"], self._on_republish,
                              clock=steady)
        self.create_timer(values["diagnostics_period"], self._on_diagnostics, clock=steady)

    # ------------------------------------------------------------------ parameters
    def _current_values(self) -> dict[str, Any]:
        return dict(self._config.values)

    def _validate_parameters(self, params: list[Parameter]) -> SetParametersResult:
        values = self._current_values()
        for p in params:
            values[p.name] = p.value
        try:
            _build_config(values)
        except SimError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        values = self._current_values()
        for p in params:
            values[p.name] = p.value
        self._config = _build_config(values)
        # swap whole objects once; the next step uses them
        self._runtime.set_params(self._config.plant)
        self._runtime.config = dataclasses.replace(self._config.runtime)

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
        known = (*self._outputs, PUMP_TOPIC)
        unknown = sorted(set(needs or {}) - set(known))
        if unknown:
            raise ValueError(f"/evie_sim/start: unknown topic(s) {', '.join(unknown)}; "
                             f"known: {', '.join(known)}")
        if self._started:
            return "already started"
        self._start_needs = dict(needs or {})
        if self._start_deadline is None:
            self._start_deadline = time.monotonic() + self._match_timeout
        waiting = self._waiting()
        if not waiting:
            return f"starting in {self._settle:g} s: every endpoint has matched"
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
        stall a lockstep loop until the re-publish)."""
        out = {t: (pub.get_subscription_count(), self.count_subscribers(t))
               for t, pub in self._outputs.items()}
        out[PUMP_TOPIC] = (self._pump_sub.get_publisher_count(),
                           self.count_publishers(PUMP_TOPIC))
        return out

    def _waiting(self) -> dict[str, tuple[int, int]]:
        """Topics not matched enough yet: (matched, needed)."""
        out = {}
        for t, (matched, on_graph) in self._matches().items():
            need = max(on_graph, self._start_needs.get(t, 0))
            if matched < need:
                out[t] = (matched, need)
        return out

    def _poll_start(self) -> None:
        if self._started or self._start_deadline is None:
            return
        waiting = self._waiting()
        now = time.monotonic()
        if not waiting:
            self._matched_at = self._matched_at or now
            if now - self._matched_at < self._settle:
                return
        elif now < self._start_deadline:
            self._matched_at = None
            return
        else:
            self.get_logger().warning("starting with unmatched endpoints: " + ", ".join(
                f"{t} {m}/{n}" for t, (m, n) in waiting.items()))
        self._start_timer.cancel()
        self._begin()

    def _begin(self) -> None:
        self._started = True
        self._last_cmd_wall = time.monotonic()
        self._publish_truth(self._runtime.truth())
        self._publish_state([self._runtime.initial_measurement()])

    # ------------------------------------------------------------------ callbacks
    def _on_pump_cmd(self, msg: PumpCommand) -> None:
        if not self._started or self._ended():
            self._ignored += 1
            return
        # The current sample is the last /evie/state published (there is one once started).
        if (self._mode == "lockstep"
                and stamp_ns(msg.header.stamp) < stamp_ns(self._last_state.header.stamp)):
            self._duplicates += 1
            return
        status = self._runtime.command(float(msg.voltage))
        if status == "refused":
            self.get_logger().warn(self._runtime.counters.last_refusal,
                                   throttle_duration_sec=1.0)
            if self._mode == "realtime":
                return
        self._last_cmd_wall = time.monotonic()
        if self._mode == "lockstep":
            self._advance_until_state()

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
        except SimError as exc:
            self._failed = str(exc)
            self.get_logger().error(f"simulation stopped: {exc}")
            return True
        self._publish_truth(truth)
        self._publish_state(due)
        return bool(due)

    def _on_republish(self) -> None:
        if not self._started or self._ended():
            return
        if time.monotonic() - self._last_cmd_wall < self._config.values[
                "lockstep_republish_period"]:
            return
        if self._last_truth is not None:
            self._clock_pub.publish(ClockMsg(clock=self._last_truth.header.stamp))
            self._truth_pub.publish(self._last_truth)
        if self._last_state is not None:
            self._state_pub.publish(self._last_state)
        self._republished += 1

    # ------------------------------------------------------------------ messages
    def _publish_truth(self, s: TruthSample) -> None:
        msg = SimTruth()
        msg.header.stamp = _stamp(s.t)
        msg.header.frame_id = self._frame
        msg.height = s.height
        msg.velocity = s.velocity
        msg.ground_force = s.ground_force
        msg.drag_force = s.drag_force
        msg.jet_force = s.jet_force
        msg.external_force = s.external_force
        msg.contact_force = s.contact_force
        msg.net_weight = s.net_weight
        msg.pump_voltage = s.pump_voltage
        self._clock_pub.publish(ClockMsg(clock=msg.header.stamp))
        self._truth_pub.publish(msg)
        self._last_truth = msg
        self._regime = s.regime
        self._published += 1

    def _publish_state(self, due: list[Measurement]) -> None:
        for m in due:
            msg = VerticalState()
            msg.header.stamp = _stamp(m.stamp)
            msg.header.frame_id = self._frame
            msg.height = m.height
            msg.velocity = m.velocity
            msg.height_variance = m.height_variance
            msg.velocity_variance = m.velocity_variance
            self._state_pub.publish(msg)
            self._last_state = msg

    def _on_diagnostics(self) -> None:
        now = time.monotonic()
        rt = self._runtime
        c = rt.counters
        rate = (self._published - self._published_at_diag) / max(now - self._diag_wall, 1e-9)
        self._published_at_diag, self._diag_wall = self._published, now
        wall = max(now - self._wall_start, 1e-9)
        status = DiagnosticStatus(name="evie_sim: plant", hardware_id="evie_sim")
        if self._failed:
            status.level, status.message = DiagnosticStatus.ERROR, self._failed
        elif not self._started:
            status.level = DiagnosticStatus.WARN
            status.message = ("waiting for /evie_sim/start" if self._start_deadline is None
                              else "waiting for endpoints to match")
        elif self._ended():
            status.level = DiagnosticStatus.OK
            status.message = f"stopped at end_time {self._end_time:g} s"
        elif rt.timed_out:
            status.level = DiagnosticStatus.WARN
            status.message = f"no pump command: {rt.config.pump_timeout_voltage} V fallback"
        elif c.refused:
            status.level = DiagnosticStatus.WARN
            status.message = f"{c.refused} pump commands refused; regime {self._regime}"
        else:
            status.level, status.message = DiagnosticStatus.OK, f"regime {self._regime}"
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
            "timeout_steps": c.timeout_steps,
            "pushes_applied": c.pushes,
            "pushes_refused": c.pushes_refused,
            "republished": self._republished,
            "last_refusal": c.last_refusal,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in fields.items()]
        self.last_diagnostics = {k: str(v) for k, v in fields.items()}
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = _stamp(rt.t)
        self._diag_pub.publish(msg)

    @property
    def runtime(self) -> SimRuntime:
        """The ROS-free runtime (for tests and composition)."""
        return self._runtime


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; exit 2 with one line when it cannot start."""
    return run_node(SimNode, "evie_sim",
                    (SimError, rclpy.exceptions.ParameterException, TypeError),
                    args=args, failure_code=2)


if __name__ == "__main__":
    sys.exit(main())
