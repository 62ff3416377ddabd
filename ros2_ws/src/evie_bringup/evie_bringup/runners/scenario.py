"""Scenario files: what one run of the stack does, on which time base, with which events.

A scenario is a YAML mapping (see ``scenarios/*.yaml``); every time is simulation time [s] from
the start of the run, every force [N] is vertical and positive away from the surface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evie_bringup.errors import ScenarioError
from evie_ros_common import param_table
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.topics import NamespaceError, check_namespace, namespace_of

__all__ = [
    "BuoyancyChange",
    "Excitation",
    "Push",
    "Scenario",
    "SetpointChange",
    "VoltageStep",
    "excitation_voltage",
    "load_scenario",
    "node_parameters",
    "node_table",
    "scenario_from_mapping",
    "SIM",
    "OBSERVER",
    "CONTROLLER",
    "LOCKSTEP_WAIT",
]

#: The nodes' names.
SIM, OBSERVER, CONTROLLER = "evie_sim", "evie_observer", "evie_controller"
#: [s] wall time; the observer's input_timeout and the controller's estimate_timeout in
#: lockstep runs: long enough for any pause of a loaded machine, short enough that a dead
#: observer still puts the pump on its safe voltage.
LOCKSTEP_WAIT = 2.0
#: [s] the MPC's solve budget in lockstep runs (the largest its parameter takes).
LOCKSTEP_MPC_BUDGET = 1.0

MODES = ("lockstep", "realtime")
PROCESSES = ("single", "multi")
CONTROLLER_MODES = ("lqr", "pid", "constant", "mpc", "excitation")


@dataclass(frozen=True)
class SetpointChange:
    """From ``time`` [s] on, the controller holds ``height`` [m]."""

    time: float
    height: float


@dataclass(frozen=True)
class Push:
    """A push of ``force`` [N] (positive away from the surface) for ``duration`` [s]."""

    time: float
    force: float
    duration: float


@dataclass(frozen=True)
class BuoyancyChange:
    """From ``time`` [s] on, the net weight changes by ``delta`` [N] (positive: heavier).

    Applied to the simulator as a constant external force of ``-delta`` until the run ends.
    """

    time: float
    delta: float


@dataclass(frozen=True)
class PlantChange:
    """From ``time`` [s] on, the plant's parameters ``values`` (the simulator's plant
    parameter names), nobody told: ``evie_sim_node.plant_changes``."""

    time: float
    values: dict[str, Any]


@dataclass(frozen=True)
class VoltageStep:
    """Open-loop pump voltage ``voltage`` [V] from ``time`` [s] on (excitation runs)."""

    time: float
    voltage: float


@dataclass(frozen=True)
class Excitation:
    """Open-loop excitation for identification: random voltage steps plus dither.

    The pump voltage is piecewise constant, stepping at random times (holds drawn uniformly
    from ``hold`` [s]) to levels drawn uniformly from ``voltage`` [V], with white Gaussian
    dither of standard deviation ``dither`` [V] added every sample. Pushes come from the
    scenario's ``pushes`` list. ``seed`` makes the draw repeatable.
    """

    voltage: tuple[float, float]
    hold: tuple[float, float]
    dither: float
    seed: int


#: Bounds of a scenario, checked before anything is allocated or started: the file's size
#: [bytes] (the shipped excitation, 90 pushes, is 6 KiB), the run's length [s] (an hour: at
#: 100 Hz 360,000 samples, a zstd bag of about 60 MB), the rate (the simulator's bound), and
#: the events of each kind.
MAX_SCENARIO_BYTES = 1024 * 1024
MAX_DURATION = 3600.0
MAX_RATE_HZ = 5000.0
MAX_EVENTS = 10_000


@dataclass(frozen=True)
class Scenario:
    """One run of the stack.

    Attributes
    ----------
    name : str
        Short name, used for default output file names.
    duration : float
        Simulated time to run [s].
    mode : str
        ``lockstep`` (deterministic, as fast as the loop allows) or ``realtime``.
    rate_hz : float
        Simulator output rate and control rate [Hz].
    process : str
        ``single`` (every node in one executor) or ``multi`` (one process per node).
    seed : int
        Seed of the simulator's sensor noise.
    model_file : str
        Lifted model for observer and controller: a path (relative to the scenario file) or
        ``default`` for the model shipped with evie_estimator.
    controller_mode : str
        ``lqr``, ``pid``, ``constant`` or ``excitation`` (open-loop voltage profile, no
        observer or controller needed).
    setpoints, pushes, buoyancy_changes, voltage_steps : tuple
        Scheduled events, sorted by time.
    plant_changes : tuple of PlantChange
        Changes of the plant during the run (a worn pump, another surface), sorted by
        time; the simulator's ``plant_changes`` parameter.
    excitation : Excitation or None
        Random open-loop profile (``controller_mode: excitation``).
    sensor_faults : dict
        The simulated gap sensor's faults, as the simulator parameters they set
        (``sensor_spike_rate``, ...; the file's ``sensor_faults`` mapping, see
        :data:`SENSOR_FAULT_KEYS`); the ``sim`` overrides may not set them again.
    sim, observer, controller : dict
        Extra ROS parameters for each node, passed through unchanged.
    record : bool
        Record every /evie/* topic, /clock and /diagnostics to MCAP.
    compression : str
        ``zstd``, ``lz4`` or ``none``.
    namespace : str
        The robot's namespace (``evie2`` or ``/evie2``; stored as ``/evie2``): every node
        runs under it, so its ``/evie/...`` topics and services become ``/evie2/evie/...``
        (``/clock`` and ``/diagnostics`` stay global). ``""``: none, today's names.
    """

    name: str
    duration: float
    mode: str = "lockstep"
    rate_hz: float = 100.0
    process: str = "single"
    seed: int = 0
    model_file: str = "default"
    controller_mode: str = "lqr"
    setpoints: tuple[SetpointChange, ...] = ()
    pushes: tuple[Push, ...] = ()
    buoyancy_changes: tuple[BuoyancyChange, ...] = ()
    voltage_steps: tuple[VoltageStep, ...] = ()
    plant_changes: tuple[PlantChange, ...] = ()
    excitation: Excitation | None = None
    sensor_faults: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)
    observer: dict[str, Any] = field(default_factory=dict)
    controller: dict[str, Any] = field(default_factory=dict)
    record: bool = True
    compression: str = "zstd"
    namespace: str = ""
    base_dir: Path = Path(".")

    def __post_init__(self) -> None:
        _positive("duration", self.duration)
        _positive("rate_hz", self.rate_hz)
        _at_most("duration", self.duration, MAX_DURATION, "s")
        _at_most("rate_hz", self.rate_hz, MAX_RATE_HZ, "Hz")
        for key in _TIMED_KEYS:
            if len(getattr(self, key)) > MAX_EVENTS:
                raise ScenarioError(f"{key}: {len(getattr(self, key)):,} events, more than the "
                                    f"{MAX_EVENTS:,} a scenario may have")
        _choice("mode", self.mode, MODES)
        _choice("process", self.process, PROCESSES)
        _choice("controller_mode", self.controller_mode, CONTROLLER_MODES)
        _choice("compression", self.compression, ("zstd", "lz4", "none"))
        try:
            object.__setattr__(self, "namespace", check_namespace(self.namespace))
        except NamespaceError as exc:
            raise ScenarioError(str(exc)) from None
        if self.controller_mode == "excitation" and not (self.excitation or self.voltage_steps):
            raise ScenarioError("controller_mode 'excitation' needs 'excitation' or "
                                "'voltage_steps'")
        for key in _TIMED_KEYS:
            events = getattr(self, key)
            times = [e.time for e in events]
            if times != sorted(times):
                raise ScenarioError(f"{key}: events must be sorted by time, got {times}")
            for i, t in enumerate(times):
                if not 0.0 <= t <= self.duration:
                    raise ScenarioError(f"{key}[{i}].time: {t} s is outside the run "
                                        f"[0, {self.duration}] s")
        for i, p in enumerate(self.pushes):
            _finite(f"pushes[{i}].force", p.force)
            _positive(f"pushes[{i}].duration", p.duration)
        for i, s in enumerate(self.setpoints):
            _positive(f"setpoints[{i}].height", s.height)

    @property
    def steps(self) -> int:
        """Number of simulator steps in the run."""
        return int(round(self.duration * self.rate_hz))

    def model_path(self) -> Path:
        """The lifted model file this scenario uses, as an absolute path."""
        if self.model_file == "default":
            from evie_model.model_file import resolve_model_path

            return resolve_model_path("default")
        path = Path(self.model_file)
        return path if path.is_absolute() else (self.base_dir / path).resolve()


def _at_most(key: str, value: float, limit: float, unit: str) -> None:
    if not value <= limit:
        raise ScenarioError(f"{key}: {value:g} {unit} is more than the {limit:g} {unit} a "
                            f"scenario may have")


def _checked(check: Any, key: str, *args: Any) -> Any:
    """``check(key, value, ...)`` of :mod:`evie_ros_common.param_table` (the one validator),
    its refusal as a ScenarioError."""
    try:
        return check(key, *args)
    except ParameterValueError as exc:
        raise ScenarioError(f"{key}: {exc.reason}") from None


def _finite(key: str, value: Any) -> float:
    return _checked(param_table.finite, key, value)


def _positive(key: str, value: Any) -> float:
    return _checked(param_table.positive, key, value)


def _choice(key: str, value: Any, choices: tuple[str, ...]) -> str:
    return _checked(param_table.choice, key, value, choices)


def _pair(key: str, value: Any) -> tuple[float, float]:
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        raise ScenarioError(f"{key}: must be a [low, high] pair, got {value!r}")
    low, high = (float(v) for v in value)
    _finite(key, low)
    _finite(key, high)
    if not low <= high:
        raise ScenarioError(f"{key}: low {low} must not exceed high {high}")
    return low, high


#: The scenario's keys of events at times.
_TIMED_KEYS = ("setpoints", "pushes", "buoyancy_changes", "voltage_steps", "plant_changes")
_EVENT_TYPES = {
    "setpoints": (SetpointChange, ("time", "height")),
    "pushes": (Push, ("time", "force", "duration")),
    "buoyancy_changes": (BuoyancyChange, ("time", "delta")),
    "voltage_steps": (VoltageStep, ("time", "voltage")),
}
#: Every key a scenario file may have.
SCENARIO_KEYS = _TOP_KEYS = {
    "name", "duration", "mode", "rate_hz", "process", "seed", "model_file", "controller_mode",
    "excitation", "sensor_faults", "sim", "observer", "controller", "record", "compression",
    "namespace", "plant_changes", *_EVENT_TYPES}
#: The keys of a scenario's ``sensor_faults`` mapping and the simulator parameter each sets
#: (``stuck`` is a list of ``{time, duration}`` [s], ``bias`` one ``{time [s], step [m]}``).
SENSOR_FAULT_KEYS = {
    "spike_rate": "sensor_spike_rate", "spike_size": "sensor_spike_size",
    "dropout_rate": "sensor_dropout_rate", "dropout_length": "sensor_dropout_length",
    "max_range": "sensor_max_range", "stuck": ("sensor_stuck_times", "sensor_stuck_lengths"),
    "bias": ("sensor_bias_time", "sensor_bias_step"),
}


def _sensor_faults(raw: Any) -> dict[str, Any]:
    """The simulator parameters of a scenario's ``sensor_faults`` mapping, each checked
    against the simulator's table (an error names the scenario key)."""
    from evie_sim_node.sim_config import parameter_table

    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ScenarioError("sensor_faults: must be a mapping of "
                            f"{', '.join(SENSOR_FAULT_KEYS)}")
    unknown = sorted(set(raw) - set(SENSOR_FAULT_KEYS))
    if unknown:
        raise ScenarioError(f"sensor_faults: unknown key(s) {', '.join(unknown)}; known: "
                            f"{', '.join(SENSOR_FAULT_KEYS)}")
    values: dict[str, Any] = {}
    for key, value in raw.items():
        if key == "stuck":
            events = _events("sensor_faults.stuck", value, ("time", "duration"))
            if events:
                values["sensor_stuck_times"] = [e["time"] for e in events]
                values["sensor_stuck_lengths"] = [e["duration"] for e in events]
        elif key == "bias":
            if not isinstance(value, dict) or set(value) != {"time", "step"}:
                raise ScenarioError(f"sensor_faults.bias: needs exactly the keys time, step, "
                                    f"got {value!r}")
            values["sensor_bias_time"], values["sensor_bias_step"] = value["time"], \
                value["step"]
        else:
            values[SENSOR_FAULT_KEYS[key]] = value
    table = parameter_table()
    names = {v: k for k, v in SENSOR_FAULT_KEYS.items() if isinstance(v, str)}
    names.update({"sensor_stuck_times": "stuck[].time", "sensor_stuck_lengths":
                  "stuck[].duration", "sensor_bias_time": "bias.time",
                  "sensor_bias_step": "bias.step"})
    for name, value in values.items():  # coerced: an int for a float is a float to ROS
        try:
            values[name] = param_table.coerce(name, table[name], value)
        except ParameterValueError as exc:
            raise ScenarioError(f"sensor_faults.{names[name]}: {exc.reason}") from None
    return values


def _events(key: str, raw: Any, fields: tuple[str, ...] | None = None) -> tuple:
    """The events of list ``key``: of its ``_EVENT_TYPES`` class, or with ``fields`` given,
    mappings of those fields (each a finite float)."""
    cls, fields = (_EVENT_TYPES[key] if fields is None else (dict, fields))
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ScenarioError(f"{key}: must be a list of mappings")
    events = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or set(item) != set(fields):
            raise ScenarioError(f"{key}[{i}]: needs exactly the keys {', '.join(fields)}, "
                                f"got {item!r}")
        for name in fields:
            _finite(f"{key}[{i}].{name}", item[name])
        events.append(cls(**{name: float(item[name]) for name in fields}))
    return tuple(events)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario YAML file.

    Raises
    ------
    ScenarioError
        The file is missing or not YAML, a key is unknown, or a value is invalid; the message
        names the key.
    """
    from evie_ros_common.errors import FileRefusedError
    from evie_ros_common.files import read_yaml_file

    path = Path(path)
    try:  # a FIFO, a device, a huge file or an alias bomb: refused before it is parsed
        raw = read_yaml_file(path, MAX_SCENARIO_BYTES, "scenario")
    except FileRefusedError as exc:
        raise ScenarioError(str(exc)) from None
    return scenario_from_mapping(raw, path)


def scenario_from_mapping(raw: Any, path: Path) -> Scenario:
    """A scenario from the mapping a scenario file holds (``path`` names it in messages and
    its folder resolves relative model files): what :func:`load_scenario` does after
    reading, and what a campaign does with each run's mapping.

    Raises
    ------
    ScenarioError
        A key is unknown or missing, or a value is invalid; the message names the key.
    """
    path = Path(path)
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: a scenario must be a YAML mapping")
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise ScenarioError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("name", "duration"):
        if key not in raw:
            raise ScenarioError(f"{path}: missing key '{key}'")
    kwargs: dict[str, Any] = {k: raw[k] for k in raw if k not in _EVENT_TYPES}
    for key in _EVENT_TYPES:
        kwargs[key] = _events(key, raw.get(key))
    kwargs["plant_changes"] = _plant_changes(raw.get("plant_changes"))
    kwargs["sensor_faults"] = _sensor_faults(raw.get("sensor_faults"))
    both = sorted(set(kwargs["sensor_faults"]) & set(kwargs.get("sim") or {}))
    if both:
        raise ScenarioError(f"sim.{both[0]}: set by sensor_faults already; give it once")
    if raw.get("excitation") is not None:
        ex = raw["excitation"]
        if not isinstance(ex, dict) or set(ex) - {"voltage", "hold", "dither", "seed"}:
            raise ScenarioError("excitation: needs keys voltage, hold, dither, seed")
        kwargs["excitation"] = Excitation(
            voltage=_pair("excitation.voltage", ex.get("voltage")),
            hold=_pair("excitation.hold", ex.get("hold")),
            dither=float(ex.get("dither", 0.0)),
            seed=int(ex.get("seed", 0)),
        )
    for key in ("sim", "observer", "controller"):
        if not isinstance(kwargs.get(key, {}), dict):
            raise ScenarioError(f"{key}: must be a mapping of ROS parameters")
        _check_node_parameters(key, kwargs.get(key, {}))
    try:
        return Scenario(base_dir=path.resolve().parent, **kwargs)
    except TypeError as exc:  # a value of the wrong type for a field
        raise ScenarioError(f"{path}: {exc}") from exc


def _plant_changes(raw: Any) -> tuple[PlantChange, ...]:
    """The ``plant_changes`` list: mappings of ``time`` and plant parameters, each checked
    by the simulator's own rule (``evie_sim_node.plant_changes``)."""
    from evie_sim_node.plant_changes import format_plant_change

    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ScenarioError("plant_changes: must be a list of mappings")
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or "time" not in item or len(item) < 2:
            raise ScenarioError(f"plant_changes[{i}]: needs 'time' and at least one plant "
                                f"parameter, got {param_table.quote(item)}")
        time = _finite(f"plant_changes[{i}].time", item["time"])
        values = {k: v for k, v in item.items() if k != "time"}
        try:
            format_plant_change(time, values)
        except ParameterValueError as exc:
            raise ScenarioError(f"plant_changes[{i}]: {exc}") from None
        out.append(PlantChange(time, values))
    return tuple(out)


def node_table(key: str) -> dict:
    """The parameter table of node ``key`` (sim, observer or controller)."""
    if key == "sim":
        from evie_sim_node.sim_config import parameter_table

        return parameter_table()
    if key == "observer":
        from evie_estimator.observers.config import PARAMETERS
    else:
        from evie_controller.parameters import PARAMETERS
    return PARAMETERS


def _check_node_parameters(key: str, values: dict[str, Any]) -> None:
    """A node's overrides against its parameter table, before anything starts, so that stack
    and simulate refuse a bad one alike (``use_sim_time`` is rclpy's)."""
    from evie_ros_common.errors import ParameterValueError
    from evie_ros_common.param_table import coerce

    table = node_table(key)
    for name, value in values.items():
        if name == "use_sim_time":
            continue
        if name not in table:
            raise ScenarioError(f"{key}.{name}: not a parameter of the node")
        try:
            coerce(f"{key}.{name}", table[name], value)
        except ParameterValueError as exc:
            raise ScenarioError(str(exc)) from None


def excitation_voltage(scenario: Scenario) -> np.ndarray:
    """Open-loop pump voltage for every simulator step of an excitation scenario [V].

    ``voltage_steps`` give a deterministic profile; an ``excitation`` block adds random steps
    and dither on top (it replaces the steps where both are given). Returns an array of
    ``scenario.steps`` voltages, one per step of ``1 / rate_hz`` seconds.
    """
    n = scenario.steps
    dt = 1.0 / scenario.rate_hz
    t = np.arange(n) * dt
    volts = np.zeros(n)
    for step in scenario.voltage_steps:
        volts[t >= step.time - 1e-12] = step.voltage
    ex = scenario.excitation
    if ex is not None:
        from evie_sim_node.open_loop import random_level_voltage

        volts = random_level_voltage(n, dt, ex.voltage, ex.hold, ex.dither,
                                     np.random.default_rng(ex.seed))
        volts = np.clip(volts, 0.0, None)
    return volts


def node_parameters(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """ROS parameters of each node for ``scenario`` (scenario overrides win).

    The simulator drives /clock; observer and controller run on that sim time, so lockstep and
    realtime runs share one time base. It starts paused (``autostart`` false): ``run`` starts
    it once the recorder listens, and it publishes its first sample once every subscription
    has matched, so that no node and no bag misses the start. It stops stepping at the
    scenario's end (``end_time``), so that the recorder can take in the last samples.
    """
    first_setpoint = scenario.setpoints[0].height if scenario.setpoints else None
    sim = {"mode": scenario.mode, "rate_hz": scenario.rate_hz, "seed": scenario.seed,
           "autostart": False, "end_time": scenario.duration}
    if scenario.plant_changes:
        from evie_sim_node.plant_changes import format_plant_change

        sim["plant_changes"] = [format_plant_change(c.time, c.values)
                                for c in scenario.plant_changes]
    observer: dict[str, Any] = {}
    controller: dict[str, Any] = {}
    if scenario.mode == "lockstep":
        # Sim time stands still while the loop computes: no wall-clock timeout may put a
        # safe command, a late-input guess or a re-published sample into a deterministic run
        # (a loaded machine pauses a process for tens of milliseconds). The start handshake
        # loses no sample, and every input of a sample comes before the next one.
        sim["lockstep_republish_period"] = 0.0
        observer["input_timeout"] = LOCKSTEP_WAIT
        controller["estimate_timeout"] = LOCKSTEP_WAIT
        # nor may a slow MPC solve: its fallback (the shifted plan) would make the run
        # depend on the machine's load
        controller["mpc.time_budget"] = LOCKSTEP_MPC_BUDGET
    params: dict[str, dict[str, Any]] = {SIM: {**sim, **scenario.sensor_faults,
                                               **scenario.sim}}
    if scenario.controller_mode != "excitation":
        model = str(scenario.model_path())
        params[OBSERVER] = {"use_sim_time": True, "model_file": model, **observer,
                            **scenario.observer}
        controller.update({"use_sim_time": True, "model_file": model,
                           "mode": scenario.controller_mode})
        if first_setpoint is not None:
            controller["height_setpoint"] = first_setpoint
        params[CONTROLLER] = {**controller, **scenario.controller}
        _check_relative(params[OBSERVER], "external_force_topic", scenario.namespace)
    return params


def _check_relative(values: dict[str, Any], name: str, namespace: str) -> None:
    """Refuse a robot topic given absolute (``/evie/truth``) to a robot under a namespace: it
    would not move with the robot, so it would hear another one (``evie/truth`` does)."""
    topic = values.get(name, "")
    if namespace and isinstance(topic, str) and namespace_of(topic) == "":
        raise ScenarioError(f"observer.{name}: {topic} is absolute and stays outside the "
                            f"namespace {namespace}; write it relative ({topic[1:]})")
