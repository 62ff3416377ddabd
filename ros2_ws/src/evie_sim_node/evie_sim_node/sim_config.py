"""The simulator's parameters and set-up without ROS: the table, validation, initial state,
the runtime, the start gate and the lockstep rule, shared by the node and the offline tools."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_model.errors import ParameterError as PlantParameterError
from evie_model.plant_params import PlantParams, plant_parameter_table
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import AUTO, Param, resolve
from evie_ros_common.sources import source_param
from evie_sim_node.analysis import equilibria
from evie_sim_node.errors import ParameterError, SimError
from evie_sim_node.plant_changes import parse_plant_changes, schedule
from evie_sim_node.runtime import SimRuntime, StepConfig
from evie_sim_node.sensor_faults import SensorFaults
from evie_sim_node.sensors import HEIGHT_NOISE, VELOCITY_NOISE, SensorParams

__all__ = ["MODES", "NODE_PARAMETERS", "SimSetup", "StartGate", "answers_sample",
           "build_setup", "initial_state", "make_runtime", "parameter_table", "sensor_faults"]

MODES = ("realtime", "lockstep")

#: The simulator node's own parameters (the plant's come from PlantParams: see
#: :func:`parameter_table`).
NODE_PARAMETERS: dict[str, Param] = {
    "mode": Param("realtime", "realtime (wall-clock timer at rate_hz) or lockstep (one step "
                  "per pump command, deterministic)", read_only=True, choices=MODES),
    "rate_hz": Param(200.0, "[Hz] simulation output rate (truth, state, /clock)",
                     (1.0, 5000.0), read_only=True),
    "max_step": Param(1e-3, "[s] largest RK4 step; each output step uses ceil(1/(rate_hz "
                      "max_step)) sub-steps (at most 1000)", (1e-5, 2e-3)),
    "initial_height": Param(-1.0, "[m] initial gap; negative = the film's stable equilibrium "
                            "at initial_voltage", (-1.0, 1.0), read_only=True),
    "initial_velocity": Param(0.0, "[m/s] initial dh/dt", (-10.0, 10.0), read_only=True),
    "initial_voltage": Param(12.0, "[V] pump voltage before the first command", (0.0, 1000.0)),
    "seed": Param(0, "seed of the sensor noise generator", (0, 2**31 - 1), read_only=True),
    "pump_timeout": Param(0.5, "[s] sim time without a pump command before "
                          "pump_timeout_voltage applies; 0 = never", (0.0, 3600.0)),
    "pump_timeout_voltage": Param(AUTO, "[V] fallback voltage after pump_timeout (the pump "
                                  "driver's safe voltage); 'auto' = from the plant, 20 % of "
                                  "thrust below its safety limit (evie_ros_common.safety)",
                                  (0.0, 1000.0), auto=True),
    "sensor_height_noise": Param(HEIGHT_NOISE, "[m] sigma of the measured gap (the paper's "
                                 "ultrasonic sensor: 0.05 mm)", (0.0, 1.0), read_only=True),
    "sensor_velocity_noise": Param(VELOCITY_NOISE, "[m/s] sigma of the measured velocity (a "
                                   "20-sample least-squares slope of 1 kHz heights: "
                                   "evie_sim_node.sensors.slope_noise)", (0.0, 10.0),
                                   read_only=True),
    "sensor_rate_hz": Param(0.0, "[Hz] /evie/state rate; 0 = every step", (0.0, 5000.0),
                            read_only=True),
    "sensor_latency": Param(0.0, "[s] delay of /evie/state behind the sample it stamps",
                            (0.0, 10.0), read_only=True),
    # the gap sensor's faults (evie_sim_node.sensor_faults), all off by default
    "sensor_spike_rate": Param(0.0, "[-] probability that a gap reading (the sensor reads at "
                               "1 kHz) is a multipath echo, off by +-sensor_spike_size; 0 = "
                               "none", (0.0, 1.0), read_only=True),
    "sensor_spike_size": Param(5e-3, "[m] how far a multipath reading is off (either sign, "
                               "equal odds)", (0.0, 1.0), read_only=True),
    "sensor_dropout_rate": Param(0.0, "[1/s] dropouts (no echo: /evie/state height +inf, "
                                 "velocity NaN) per second of good readings, on average; 0 = "
                                 "none", (0.0, 100.0), read_only=True),
    "sensor_dropout_length": Param(0.1, "[s] length of each dropout", (0.0, 60.0),
                                   read_only=True),
    "sensor_stuck_times": Param([0.0], "[s] sim times at which the gap reading sticks "
                                "(repeats the reading before it, bit for bit), one per "
                                "sensor_stuck_lengths", (0.0, 1e9), read_only=True,
                                any_length=True),
    "sensor_stuck_lengths": Param([0.0], "[s] length of each stuck episode; 0 = none (the "
                                  "default [0.0]: ROS 2 gives an empty list no type)",
                                  (0.0, 3600.0), read_only=True, any_length=True),
    "sensor_bias_time": Param(0.0, "[s] sim time from which every gap reading is "
                              "sensor_bias_step off (a transducer shifted in a bump)",
                              (0.0, 1e9), read_only=True),
    "sensor_bias_step": Param(0.0, "[m] offset of the gap readings from sensor_bias_time on; "
                              "0 = none", (-0.1, 0.1), read_only=True),
    "sensor_max_range": Param(0.0, "[m] largest gap reading (a farther surface reads this); "
                              "0 = no limit", (0.0, 100.0), read_only=True),
    "max_push_force": Param(50.0, "[N] largest |force| apply_force accepts, in sum over the "
                            "pushes acting at once", (0.0, 1e4)),
    "max_push_duration": Param(10.0, "[s] longest push apply_force accepts", (0.0, 3600.0)),
    "allow_unsafe_limits": Param(False, "take a pump_timeout_voltage that can throw the plant "
                                 "off its film, or a max_push_force above 50 N "
                                 "(evie_ros_common.safety)", read_only=True),
    "lockstep_republish_period": Param(0.5, "[s] wall time; in lockstep, re-publish the "
                                       "current sample when no command came for this long "
                                       "(for nodes that joined after it was published); 0 = "
                                       "never (the stack: its start handshake loses no "
                                       "sample, and a bag must hold each sample once)",
                                       (0.0, 60.0), read_only=True),
    "diagnostics_period": Param(1.0, "[s] wall time between /diagnostics messages",
                                (0.05, 60.0), read_only=True),
    "frame_id": Param("surface", "header frame_id of published messages", read_only=True),
    "plant_changes": Param([], "changes of the plant during the run, nobody told: each "
                           "'<time s> <name>=<value> ...' with plant parameter names "
                           "(evie_sim_node.plant_changes), from the first step at or after "
                           "the time", read_only=True, item=str),
    "pump_cmd_source": source_param("/evie/pump_cmd"),
    "autostart": Param(True, "start stepping at once; false = publish nothing and ignore pump "
                       "commands until /evie_sim/start (evie_msgs/StartSimulation), then "
                       "start once the endpoints it names have matched", read_only=True),
    "end_time": Param(0.0, "[s] sim time of the last step: the plant stops there and ignores "
                      "pump commands from then on; 0 = never", (0.0, 1e9), read_only=True),
    "start_settle": Param(0.25, "[s] wall time; once the endpoints have matched here, wait "
                          "this long before the first sample (DDS matches each side on its "
                          "own: the remote reader of a matched writer may still be matching)",
                          (0.0, 60.0), read_only=True),
    "start_match_timeout": Param(5.0, "[s] wall time; after /evie_sim/start, start anyway "
                                 "once this long has passed, naming the unmatched endpoints",
                                 (0.0, 600.0), read_only=True),
}

#: Most RK4 sub-steps per output step: a smaller max_step (13 steps/s at 1e-6) is refused.
MAX_SUBSTEPS = 1000


def parameter_table() -> dict[str, Param]:
    """Every parameter of the simulator node: its own and the plant's."""
    return {**NODE_PARAMETERS, **plant_parameter_table()}


@dataclass(frozen=True)
class SimSetup:
    """A validated simulator configuration."""

    plant: PlantParams
    runtime: StepConfig
    sensor: SensorParams
    values: dict[str, Any]
    notes: tuple[str, ...] = ()  # the safety limits allow_unsafe_limits let through
    derived: tuple[str, ...] = ()  # the values 'auto' gave, one line each
    plant_changes: tuple[tuple[float, PlantParams], ...] = ()  # (from time [s], plant)


def build_setup(values: Mapping[str, Any]) -> SimSetup:
    """Validate a parameter set (defaults for what it lacks).

    Raises
    ------
    SimError
        A bad value, naming the parameter (a ParameterError, or a ParameterValueError
        turned into one).
    """
    try:
        full = resolve(parameter_table(), values)
    except ParameterValueError as exc:
        raise SimError(f"parameter {exc}") from None
    try:
        plant = PlantParams.from_dict({k: full[k] for k in PlantParams.field_names()})
    except PlantParameterError as exc:  # the plant's own (evie_model): a SimError here too
        raise ParameterError(exc.field, exc.reason) from None
    if plant.ground_force == "table":
        from evie_model.ground_force import make_ground_force

        make_ground_force(plant)  # a bad table refuses here, naming the row
    fallback, derived = pump_fallback(plant, full["pump_timeout_voltage"])
    runtime = StepConfig(
        dt=1.0 / full["rate_hz"],
        max_step=full["max_step"],
        initial_voltage=full["initial_voltage"],
        pump_timeout=full["pump_timeout"],
        pump_timeout_voltage=fallback,
        max_push_force=full["max_push_force"],
        max_push_duration=full["max_push_duration"],
    )
    try:
        notes = safety_notes(plant, runtime, full["allow_unsafe_limits"])
    except ParameterValueError as exc:
        raise SimError(f"parameter {exc}") from None
    if runtime.substeps > MAX_SUBSTEPS:
        raise SimError(f"parameter max_step: {full['max_step']:g} s needs {runtime.substeps} "
                       f"RK4 sub-steps per {runtime.dt:g} s step (at most {MAX_SUBSTEPS})")
    sensor = SensorParams(
        height_noise=full["sensor_height_noise"],
        velocity_noise=full["sensor_velocity_noise"],
        rate_hz=full["sensor_rate_hz"],
        latency=full["sensor_latency"],
        faults=sensor_faults(full),
    )
    try:
        changes = schedule(plant, parse_plant_changes(full["plant_changes"]))
    except ParameterValueError as exc:
        raise SimError(f"parameter {exc}") from None
    return SimSetup(plant, runtime, sensor, full, tuple(notes), derived, changes)


def pump_fallback(plant: PlantParams, value: float | str) -> tuple[float, tuple[str, ...]]:
    """``pump_timeout_voltage`` [V] and, when it is ``auto``, the line saying what it became:
    the plant's safety limit less :data:`evie_ros_common.safety.FALLBACK_THRUST_MARGIN` of
    thrust (``derived_fallback``), at most the pump's ``v_max``."""
    if value != AUTO:
        return float(value), ()
    from evie_ros_common.safety import FALLBACK_THRUST_MARGIN, derived_fallback
    from evie_sim_node.analysis import fallback_voltage_range

    film, escape = fallback_voltage_range(plant)
    volts = derived_fallback(escape, plant.v_max)
    return volts, (f"pump_timeout_voltage auto: {volts:.3f} V (the plant's limit "
                   f"{escape:.3f} V less {FALLBACK_THRUST_MARGIN:.0%} of its thrust; it rides "
                   f"its film from {film:.2f} V)",)


def sensor_faults(full: Mapping[str, Any]) -> SensorFaults:
    """The gap sensor's faults of a resolved parameter set (``sensor_*``).

    Raises
    ------
    SimError
        A check across values (one length per stuck time), naming the parameter.
    """
    try:
        return SensorFaults(
            spike_rate=full["sensor_spike_rate"], spike_size=full["sensor_spike_size"],
            dropout_rate=full["sensor_dropout_rate"],
            dropout_length=full["sensor_dropout_length"],
            stuck_times=tuple(full["sensor_stuck_times"]),
            stuck_lengths=tuple(full["sensor_stuck_lengths"]),
            bias_time=full["sensor_bias_time"], bias_step=full["sensor_bias_step"],
            max_range=full["sensor_max_range"])
    except ParameterError as exc:
        raise SimError(f"parameter sensor_{exc.field}: {exc.reason}") from None


#: [N] largest max_push_force without the override: ten times the paper's 5 N test push.
SAFE_PUSH_FORCE = 50.0


def safety_notes(plant: PlantParams, runtime: StepConfig, allowed: bool) -> list[str]:
    """The safety limits of the simulator's parameters (``evie_ros_common.safety``): the
    pump driver's fallback voltage must not be able to throw this plant off its film with
    nobody controlling it (``analysis.fallback_voltage_range``), and pushes stay within
    ``SAFE_PUSH_FORCE``.

    Returns the lines of the limits the override let through.

    Raises
    ------
    ParameterValueError
        A value beyond its limit without ``allow_unsafe_limits``.
    """
    from evie_ros_common.safety import check_safe
    from evie_sim_node.analysis import fallback_voltage_range

    notes = []
    if runtime.pump_timeout > 0:
        film, escape = fallback_voltage_range(plant)
        notes.append(check_safe(
            "pump_timeout_voltage", runtime.pump_timeout_voltage, (0.0, escape),
            f"above it the pump alone can throw the robot off its film, W_net "
            f"{plant.net_weight:g} N - 30 %; it rides the film from {film:.2f} V", allowed))
    notes.append(check_safe("max_push_force", runtime.max_push_force, (0.0, SAFE_PUSH_FORCE),
                            "ten times the paper's 5 N test push", allowed))
    return [n for n in notes if n]


def initial_state(setup: SimSetup) -> tuple[float, float]:
    """``(h, w)`` at t = 0: ``initial_height`` [m], or where it is negative the film's
    stable equilibrium at ``initial_voltage`` (the lowest stable point off the surface; 2 mm
    if the plant has none)."""
    h0, w0 = setup.values["initial_height"], setup.values["initial_velocity"]
    if h0 >= 0.0:
        return float(h0), float(w0)
    stable = [e for e in equilibria(setup.plant, setup.runtime.initial_voltage) if e.stable]
    off = [e for e in stable if not e.in_contact]
    return ((off or stable)[0].height if stable else 2e-3), float(w0)


def make_runtime(setup: SimSetup) -> SimRuntime:
    """The stepping core of this configuration, at its initial state, noise seeded."""
    runtime = SimRuntime(setup.plant, setup.runtime, setup.sensor,
                         np.random.default_rng(setup.values["seed"]), initial_state(setup))
    runtime.schedule_plant_changes(setup.plant, list(setup.plant_changes))
    return runtime


def answers_sample(command_ns: int, sample_ns: int) -> bool:
    """The lockstep rule: a command answers the current sample (and steps the plant) when it
    is stamped with that sample; one stamped earlier answers a sample already answered (a
    duplicate, a late answer to a re-published sample), one stamped later answers a sample
    that does not exist yet (a forged stamp, or a controller not on the simulator's clock).
    Stamps are integer nanoseconds passed on unchanged, so the comparison is exact."""
    return command_ns == sample_ns


class StartGate:
    """When a paused simulator (``autostart`` false) may publish its first sample.

    After a start request it waits until every endpoint has matched (at least the number the
    request names per topic, and every one its own graph shows), then ``settle`` seconds
    more (the remote side of a DDS match may lag); after ``match_timeout`` seconds it starts
    anyway. Times are seconds of a monotonic clock the caller supplies.
    """

    def __init__(self, topics: tuple[str, ...], settle: float, match_timeout: float) -> None:
        self.topics = topics
        self.settle = settle
        self.match_timeout = match_timeout
        self.requested = False
        self._needs: dict[str, int] = {}
        self._deadline = math.inf
        self._matched_at: float | None = None

    def request(self, needs: Mapping[str, int], now: float) -> None:
        """A start request naming the least endpoints per topic (idempotent: the first
        request's deadline holds).

        Raises
        ------
        ValueError
            A topic the simulator has not.
        """
        unknown = sorted(set(needs) - set(self.topics))
        if unknown:
            raise ValueError(f"/evie_sim/start: unknown topic(s) {', '.join(unknown)}; "
                             f"known: {', '.join(self.topics)}")
        self._needs = dict(needs)
        if not self.requested:
            self._deadline = now + self.match_timeout
        self.requested = True

    def waiting(self, matches: Mapping[str, tuple[int, int]]) -> dict[str, tuple[int, int]]:
        """Topics not matched enough: ``(matched, needed)``; ``matches`` gives per topic
        ``(matched here, endpoints on this node's graph)``."""
        out = {}
        for topic, (matched, on_graph) in matches.items():
            need = max(on_graph, self._needs.get(topic, 0))
            if matched < need:
                out[topic] = (matched, need)
        return out

    def poll(self, matches: Mapping[str, tuple[int, int]], now: float) -> str | None:
        """None while waiting; ``"matched"`` or ``"timeout"`` once the simulator may start."""
        if not self.requested:
            return None
        if not self.waiting(matches):
            self._matched_at = self._matched_at if self._matched_at is not None else now
            return "matched" if now - self._matched_at >= self.settle else None
        self._matched_at = None
        return "timeout" if now >= self._deadline else None
