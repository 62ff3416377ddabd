"""A scenario run by the ROS-free cores, sample by sample as the lockstep stack runs it.

The same scenario files, the same node parameters (``scenario.node_parameters``) and the same
cores as the nodes: ``evie_sim_node.sim_config`` and ``SimRuntime`` (the plant, its sensor and
pushes), ``evie_estimator.observers.config`` and ``ObserverRuntime`` (the observer),
``evie_controller.parameters``, ``evie_controller.config`` and ``ControllerRuntime`` (the law
and its watchdog). One sample of lockstep, in the nodes' order:

1. the simulator publishes /clock, /evie/truth and then /evie/state of sample k;
2. the observer takes the truth's external force (with ``external_force_topic:
   /evie/truth``) and the measurement, and estimates sample k (its inputs are all in);
3. the controller answers with the command stamped t_k (the law, or the safe voltage);
   an excitation run takes the scenario's voltage of sample k instead;
4. the simulator applies it and steps to the next sample.

Pushes and buoyancy changes are scheduled before the start with their exact times, as the
stack's director does; a setpoint change applies to the first sample at or after its time.
What differs from the stack, and why results can differ in closed loop (never in open loop,
where /evie/truth is the same to the last bit):

- the stack's director sets a new setpoint when /clock passes its time, through a parameter
  service, so the controller may still answer one or two samples with the old one;
- no /diagnostics: they report the processes' health on the wall clock, which an offline
  run has not;
- a message is logged at its sample's time, where the stack's recorder logs it at the sim
  time it arrives (the same, or the previous sample's).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evie_bringup.errors import BringupError
from evie_bringup.runners.scenario import (
    CONTROLLER,
    OBSERVER,
    SIM,
    Scenario,
    excitation_voltage,
    node_parameters,
)
from evie_ros_common.topics import TRUTH, resolve

__all__ = ["OfflineResult", "run_offline", "Emit", "ControllerCore", "ModelLoader",
           "load_model_file", "loop_values", "schedule_forces"]

#: ``emit(topic, message, log_time_ns)``: where the run's messages go.
Emit = Callable[[str, Any, int], None]
_TRUTH_TOPIC = resolve(TRUTH)


@dataclass
class OfflineResult:
    """What an offline run produced."""

    sim_time: float                # [s] simulated time reached
    wall_time: float               # [s]
    steps: int                     # simulator steps
    messages: dict[str, int] = field(default_factory=dict)  # per topic
    observer: Any = None           # the observer's runtime at the end (its counts), if any

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


def _node_values(params: dict[str, Any]) -> dict[str, Any]:
    """A node's parameters without rclpy's own (``use_sim_time``)."""
    return {k: v for k, v in params.items() if k != "use_sim_time"}


#: ``load(path) -> model``: how a run reads its model file (a campaign's worker keeps them).
ModelLoader = Callable[[str], Any]


def load_model_file(name: str) -> Any:
    """The model a node's ``model_file`` parameter names (``""`` or ``default``: the shipped
    one), read from its file."""
    from evie_model.model_file import load_model, resolve_model_path

    return load_model(resolve_model_path(name))


class ControllerCore:
    """The controller node's core as simulate runs it: its runtime on the parameter values
    ``values`` and ``model``, and what the node does on a ``height_setpoint`` change."""

    def __init__(self, values: dict[str, Any], model: Any) -> None:
        from evie_controller.config import build_controller
        from evie_controller.plant import LiftedPlant
        from evie_controller.runtime import ControllerRuntime

        self._plant = LiftedPlant.from_lifted(model)
        self._model, self._values = model, values
        self._build = build_controller
        setup, law = build_controller(values, model, self._plant)
        self.runtime = ControllerRuntime(law, setup.config, values["stamp_jump"],
                                         values["timeline_confirm"], self._plant)

    def set_setpoint(self, height: float) -> None:
        """What the controller node does on a ``height_setpoint`` parameter change."""
        values = {**self._values, "height_setpoint": height}
        setup, law = self._build(values, self._model, self._plant, previous=self.runtime.law)
        self._values = values
        self.runtime.reconfigure(law, setup.config)


def loop_values(params: dict[str, dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The observer's and the controller's resolved parameter values of a scenario's node
    parameters.

    Raises
    ------
    BringupError
        An observer external_force_topic the offline run cannot provide.
    """
    from evie_controller.parameters import resolve_values as controller_values
    from evie_estimator.observers.config import resolve_values as observer_values

    ov = observer_values(_node_values(params[OBSERVER]))
    if ov["external_force_topic"] not in ("", _TRUTH_TOPIC, TRUTH):
        raise BringupError(f"observer external_force_topic {ov['external_force_topic']}: "
                           f"offline, only {_TRUTH_TOPIC} (or none) exists")
    return ov, controller_values(_node_values(params[CONTROLLER]))


class _Loop:
    """Observer and controller cores as the two nodes wire them."""

    def __init__(self, scenario: Scenario, params: dict[str, dict[str, Any]],
                 load: ModelLoader) -> None:
        from evie_estimator.observers.config import build_observer

        ov, cv = loop_values(params)
        self.external = bool(ov["external_force_topic"])
        self.observer = build_observer(ov, load(ov["model_file"])).runtime()
        self._core = ControllerCore(cv, load(cv["model_file"]))
        self.controller = self._core.runtime
        self.setpoints = [(sp.time, sp.height) for sp in scenario.setpoints[1:]]

    def set_setpoint(self, height: float) -> None:
        """What the controller node does on a ``height_setpoint`` parameter change."""
        self._core.set_setpoint(height)


def run_offline(scenario: Scenario, emit: Emit, *, progress: bool = True,
                load: ModelLoader = load_model_file, messages: bool = True) -> OfflineResult:
    """Run ``scenario`` to its end through the cores; every message goes to ``emit``
    (``load`` reads the model files). With ``messages`` false no message is built: ``emit``
    gets the cores' own samples instead (a ``TruthSample``, a ``Measurement``, an
    ``Estimate``, a pump command's voltage [V]; no /clock), the same numbers.

    Raises
    ------
    BringupError
        A node's parameters or model that a node would refuse too (the same one-line
        reason), or a topic the offline run cannot provide.
    """
    params = node_parameters(scenario)
    sim, loop, frame = _start_cores(scenario, params, load)
    schedule_forces(sim, scenario)
    volts = excitation_voltage(scenario) if loop is None else None
    counts: dict[str, int] = {}

    def out(topic: str, msg: Any, t_ns: int) -> None:
        counts[topic] = counts.get(topic, 0) + 1
        emit(topic, msg, t_ns)

    publish_sample = _sample_publisher(out, loop, frame, messages)
    answer = _answerer(out, sim, loop, volts, scenario, messages)
    start = time.monotonic()
    _lockstep(scenario, sim, loop, publish_sample, answer, progress, start)
    return OfflineResult(sim.t, time.monotonic() - start, sim.counters.steps, counts,
                         loop.observer if loop is not None else None)


def _start_cores(scenario: Scenario, params: dict[str, dict[str, Any]],
                 load: ModelLoader) -> tuple[Any, _Loop | None, str]:
    """The simulator's runtime, the loop's cores (none for excitation) and the frame id."""
    from evie_sim_node.sim_config import build_setup, make_runtime

    try:
        setup = build_setup(params[SIM])
        sim = make_runtime(setup)
        loop = _Loop(scenario, params, load) if OBSERVER in params else None
    except ValueError as exc:  # the cores' named errors (SimError, ObserverError, ...)
        raise BringupError(str(exc)) from None
    return sim, loop, setup.values["frame_id"]


def schedule_forces(sim: Any, scenario: Scenario) -> None:
    """Give the simulator every push and buoyancy change with its exact time."""
    for p in scenario.pushes:
        ok, why = sim.request_push(p.force, p.duration, p.time)
        if not ok:
            raise BringupError(f"{SIM} refused the force at t = {p.time:g} s: {why}")
    for b in scenario.buoyancy_changes:
        ok, why = sim.request_push(-b.delta, 0.0, b.time, persistent=True)
        if not ok:
            raise BringupError(f"{SIM} refused the force at t = {b.time:g} s: {why}")


def _sample_publisher(out: Emit, loop: _Loop | None, frame: str,
                      messages: bool) -> Callable[[Any, list], None]:
    """``publish_sample(truth, due)``: a sample's messages out, and into the observer."""
    from evie_sim_node.messages import clock_message, sample_stamp, state_message, truth_message

    def publish_sample(truth: Any, due: list) -> None:
        t_ns = int(round(truth.t * 1e9))
        if messages:
            out("/clock", clock_message(sample_stamp(truth.t)), t_ns)
            out(_TRUTH_TOPIC, truth_message(truth, frame), t_ns)
        else:
            out(_TRUTH_TOPIC, truth, t_ns)
        if loop is not None and loop.external:  # (a SimTruth's float64: the same number)
            loop.observer.add_external_force(t_ns, truth.external_force, t_ns)
        for m in due:
            out("/evie/state", state_message(m, frame) if messages else m, t_ns)
            if loop is not None:
                loop.observer.add_measurement(int(round(m.stamp * 1e9)), m.height, m.velocity,
                                              t_ns, 0)

    return publish_sample


def _answerer(out: Emit, sim: Any, loop: _Loop | None, volts: np.ndarray | None,
              scenario: Scenario, messages: bool) -> Callable[[], float]:
    """``answer()``: the loop's (or the excitation's) commands for the current sample."""
    from evie_controller.messages import command_message
    from evie_estimator.observers.messages import estimate_message
    from evie_ros_common.stamps import to_stamp
    from evie_sim_node.messages import sample_stamp
    from evie_sim_node.sim_config import answers_sample

    def answer() -> float:
        """The command answering the current sample (all the loop's commands go out)."""
        t_ns = int(round(sim.t * 1e9))
        if loop is None:
            k = min(int(round(sim.t * scenario.rate_hz)), len(volts) - 1)  # as the driver
            volt = float(volts[k])
            out("/evie/pump_cmd", command_message(volt, sample_stamp(sim.t), math.nan)
                if messages else volt, t_ns)
            return volt
        voltage = math.nan
        for est in loop.observer.poll(t_ns, 0):
            out("/evie/estimate", estimate_message(est) if messages else est, t_ns)
            cmd = loop.controller.on_estimate(sim.t, est.stamp_ns * 1e-9, est.X,
                                              int(est.status), est.external_force)
            if cmd is None:
                continue
            volt = float(cmd.output.voltage)
            if messages:
                out("/evie/pump_cmd", command_message(volt, to_stamp(est.stamp_ns),
                                                      cmd.setpoint), t_ns)
            else:
                out("/evie/pump_cmd", volt, t_ns)
            loop.observer.add_pump_voltage(est.stamp_ns, volt, t_ns)
            if answers_sample(est.stamp_ns, t_ns):
                voltage = volt
        return voltage

    return answer


def _lockstep(scenario: Scenario, sim: Any, loop: _Loop | None,
              publish_sample: Callable[[Any, list], None], answer: Callable[[], float],
              progress: bool, start: float) -> None:
    """Answer and step sample by sample to the scenario's end (a progress line each second)."""
    import sys

    last_print = start
    end = scenario.duration
    first = sim.initial_measurement()  # before the truth that reports it
    publish_sample(sim.truth(), [first])
    while True:
        if loop is not None:
            while loop.setpoints and loop.setpoints[0][0] <= sim.t + 1e-9:
                loop.set_setpoint(loop.setpoints.pop(0)[1])
        voltage = answer()
        if sim.t >= end - 1e-9:
            break  # the simulator stops at the end: the last answer steps nothing
        if math.isnan(voltage):
            raise BringupError(f"no command answered the sample at t = {sim.t:.3f} s "
                               f"(the observer or the controller dropped it)")
        sim.command(voltage)
        while True:  # one step, or as many as the sensor's rate and latency need
            truth, due = sim.step()
            publish_sample(truth, due)
            if due or sim.t >= end - 1e-9:
                break
        if progress and time.monotonic() - last_print >= 1.0:
            last_print = time.monotonic()
            print(f"\r[{scenario.name}] sim t = {sim.t:7.2f} / {end:.2f} s "
                  f"({100.0 * sim.t / end:5.1f} %)", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
