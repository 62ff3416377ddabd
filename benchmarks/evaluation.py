"""Offline closed loop without ROS: the simulator's plant core, the observer core and a law.

Used by the closed-loop tests and by the benchmarks (``compare_controllers.py``,
``bench_observer_forms.py``, ...); not shipped in a package (the tests find it through the
repository's root ``conftest.py``). Every physical and estimation piece is the other packages'
own code (``evie_sim_node``: the simulator node's stepping core ``SimRuntime`` with its plant,
RK4, sensor and pushes, which ``offline`` runs too; ``evie_estimator`` N4SID, lifting and
observer; ``evie_controller`` laws). Where ``offline`` runs the three nodes' runtimes with
their parameters and messages, this loop takes any law or estimator object and wires one
sample period the way the ROS loop does:

1. the sensor samples the true ``(h, w)`` at ``t_k`` (seeded noise);
2. the observer forms ``X^[k]`` with the inputs of sample k, those of the step that led to it
   (docs/conventions.md: the previous command, and the mean external force over the step);
3. the law turns ``X^[k]`` into the voltage ``V_k``;
4. the plant integrates ``[t_k, t_k+1)`` with ``V_k`` held and the external force as scheduled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_controller.law import ControlLaw

__all__ = [
    "ClosedLoopRun",
    "default_law",
    "run_closed_loop",
    "run_scenario",
    "identification_data",
    "identify_from_plant",
    "scenario_params",
    "scenario_excitation",
    "settling_time",
]

FloatArray = NDArray[np.float64]


@dataclass
class ClosedLoopRun:
    """Sampled closed-loop trajectory (all arrays shape (N,), sample k at ``t[k]``).

    Attributes
    ----------
    t : ndarray
        [s].
    height, velocity : ndarray
        True state at ``t`` [m, m/s].
    voltage : ndarray
        Voltage commanded at ``t`` and held to the next sample [V] (a command, not a sample
        input: the plant applies ``voltage[k]`` over the step after ``t[k]``).
    estimate : ndarray, shape (N, 4)
        Observer estimate ``[h, w, Fg, Fd]`` the command was computed from.
    setpoint : ndarray
        Commanded height [m].
    external : ndarray
        Mean external force over the step that ends at ``t`` [N].
    limited : list of str
        The law's limit flag per sample.
    measured : ndarray, shape (N, 2)
        The sensor's height and velocity at ``t`` (what the observer was given) [m, m/s].
    sample_voltage : ndarray
        Voltage command in effect over the step that ends at ``t`` (the sample's input, the
        previous command) [V].
    ground_force, drag_force : ndarray
        True ground force (with the voltage of the step that ends at ``t``) and drag at ``t``
        [N], as /evie/truth reports them.
    """

    t: FloatArray
    height: FloatArray
    velocity: FloatArray
    voltage: FloatArray
    estimate: FloatArray
    setpoint: FloatArray
    external: FloatArray
    limited: list[str] = field(default_factory=list)
    measured: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    sample_voltage: FloatArray = field(default_factory=lambda: np.zeros(0))
    ground_force: FloatArray = field(default_factory=lambda: np.zeros(0))
    drag_force: FloatArray = field(default_factory=lambda: np.zeros(0))

    def error(self) -> FloatArray:
        """Height error ``h - setpoint`` [m]."""
        return self.height - self.setpoint


def run_closed_loop(
    params: Any,
    model: Any,
    law: ControlLaw | Callable[[FloatArray], float],
    duration: float,
    *,
    external: Any = None,
    setpoints: Sequence[tuple[float, float]] = (),
    x0: Sequence[float] | None = None,
    seed: int = 0,
    sensor: Any = None,
    observer_config: Any = None,
    known_external: bool = False,
    max_step: float = 1e-3,
    stop_height: float = 0.15,
    observer: Any = None,
) -> ClosedLoopRun:
    """Simulate plant + observer + law for `duration` seconds at the observer's ``dt``.

    Parameters
    ----------
    params : evie_model.plant_params.PlantParams
        The true plant.
    model : evie_model.lifted.LiftedModel or DictionaryModel or None
        Model the observer runs (and the law was designed on); None when `observer` is
        given.
    law : ControlLaw
        The controller (its setpoint is changed by `setpoints`).
    duration : float
        [s].
    external : evie_sim_node.disturbances.ExternalForce, optional
        Pushes and offsets (e.g. a net-weight change is an offset of ``-delta``).
    setpoints : sequence of (time [s], height [m])
        Setpoint changes (``law.set_setpoint``; a refused one raises ``SetpointError``).
    x0 : (h, w), optional
        Initial true state; default the law's setpoint at rest.
    seed : int
        Sensor noise seed.
    sensor : evie_sim_node.sensors.SensorParams, optional
        Sensor model (default noise of the simulator).
    observer_config : evie_estimator.observers.lifted_observer.ObserverConfig, optional
        Observer design (default: steady-state Kalman with the sensor's noise sigmas, as the
        observer node is configured for the simulator).
    known_external : bool
        Feed the applied external force to the observer (as in the paper), else zero.
    max_step : float
        Largest RK4 step [s].
    stop_height : float
        Stop early once the body is this far out [m] (an escape; the rest is free stream).
    observer : evie_estimator.observers.estimates.Estimator, optional
        The estimator to run (a lifted or dictionary observer, the physics EKF); default the
        model's own observer (``evie_estimator.observers.factory.make_observer``) with
        `observer_config`. Its ``inputs`` say what it is fed: ``thrust`` (k_T V^2),
        ``voltage`` and ``external_force``.
    """
    from evie_estimator.observers.factory import make_observer
    from evie_estimator.observers.gains import ObserverConfig
    from evie_sim_node.disturbances import ExternalForce
    from evie_sim_node.runtime import SimRuntime, StepConfig
    from evie_sim_node.sensors import SensorParams

    dt = float(model.dt if observer is None else observer.dt)
    sensor = sensor or SensorParams()
    # The observer node's defaults: its sensor sigmas are the simulator's sensor noise.
    config = observer_config or ObserverConfig(height_sigma=sensor.height_noise,
                                               velocity_sigma=sensor.velocity_noise)
    obs = make_observer(model, config) if observer is None else observer
    inputs = tuple(obs.inputs)
    i_thrust = inputs.index("thrust") if "thrust" in inputs else None
    i_volt = inputs.index("voltage") if "voltage" in inputs else None
    i_ext = inputs.index("external_force") if "external_force" in inputs else None
    schedule = sorted(setpoints)
    n = int(round(duration / dt)) + 1
    out = {k: np.full(n, math.nan) for k in ("h", "w", "v", "r", "f", "mh", "mw", "vs", "fg",
                                             "fd")}
    est = np.full((n, 4), math.nan)
    limited: list[str] = []
    setpoint = getattr(law, "setpoint", math.nan)
    x_start = (setpoint, 0.0) if x0 is None else (float(x0[0]), float(x0[1]))
    v_prev = float(getattr(law, "voltage", 0.0))
    # The simulator node's stepping core, commanded every sample (no pump timeout).
    sim = SimRuntime(params, StepConfig(dt=dt, max_step=max_step, initial_voltage=v_prev,
                                           pump_timeout=0.0),
                     sensor, np.random.default_rng(seed), x_start)
    sim.external = external if external is not None else ExternalForce()
    k_thrust = float(params.k_thrust)
    u = np.array(obs.u0, dtype=float)
    m = sim.initial_measurement()
    truth = sim.truth()
    last = n
    for k in range(n):
        t = k * dt
        while schedule and schedule[0][0] <= t + 1e-9:
            _, height = schedule.pop(0)
            law.set_setpoint(height)
        if i_thrust is not None:
            u[i_thrust] = k_thrust * v_prev * v_prev
        if i_volt is not None:
            u[i_volt] = v_prev
        if i_ext is not None:
            u[i_ext] = truth.external_force if known_external else 0.0
        if k == 0:
            X0 = obs.prior(u)
            X0[:2] = (m.height, m.velocity)
            obs.reset(X0, u)
        X = obs.update((m.height, m.velocity), u)
        if isinstance(law, ControlLaw):
            # the known force of this sample's step, as the observer was fed it
            res = law.update(X, u[i_ext] if known_external and i_ext is not None else math.nan)
            v, flag = res.voltage, res.limited
            setpoint = law.setpoint
        else:
            v, flag = float(law(X)), ""
        for key, value in (("h", truth.height), ("w", truth.velocity), ("v", v),
                           ("r", setpoint), ("f", truth.external_force), ("mh", m.height),
                           ("mw", m.velocity), ("vs", v_prev), ("fg", truth.ground_force),
                           ("fd", truth.drag_force)):
            out[key][k] = value
        est[k] = X
        limited.append(flag)
        if k == n - 1 or truth.height > stop_height:
            last = k + 1
            break
        sim.command(v)
        truth, (m,) = sim.step()
        v_prev = v
    sl = slice(0, last)
    return ClosedLoopRun(t=np.arange(n)[sl] * dt, height=out["h"][sl], velocity=out["w"][sl],
                         voltage=out["v"][sl], estimate=est[sl], setpoint=out["r"][sl],
                         external=out["f"][sl], limited=limited,
                         measured=np.column_stack([out["mh"][sl], out["mw"][sl]]),
                         sample_voltage=out["vs"][sl],
                         ground_force=out["fg"][sl], drag_force=out["fd"][sl])


def default_law(model: Any, setpoint: float, mode: str = "lqr") -> ControlLaw:
    """The controller node's law with its default parameters (config/controller.yaml) on
    ``model``: setpoints limited to the model's operating region within 0.5 to 20 mm with
    1 V of margin, k_T and the input delay from the model's ``source``.

    Parameters
    ----------
    model : LiftedModel or DictionaryModel
    setpoint : float
        Initial height setpoint [m].
    mode : {"lqr", "pid", "constant"}
    """
    from evie_controller.actuator import ActuatorLimits
    from evie_controller.config import ControllerConfig, build_law
    from evie_controller.metadata import input_delay, usable_setpoints
    from evie_controller.plant import LiftedPlant
    from evie_model.model_file import thrust_coefficient

    defaults = ControllerConfig()
    k_t = thrust_coefficient(model.source, defaults.limits.k_thrust)[0]
    limits = ActuatorLimits(k_thrust=k_t, v_min=defaults.limits.v_min,
                            v_max=defaults.limits.v_max, slew_rate=defaults.limits.slew_rate)
    config = defaults.with_(
        mode=mode, height_setpoint=setpoint, limits=limits,
        setpoints=usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0],
        input_delay=input_delay(model.source, 1)[0])
    return build_law(config, LiftedPlant.from_lifted(model))


def run_scenario(scenario: Any, model: Any, *, observer: Any = None,
                 seed: int | None = None) -> tuple[ClosedLoopRun, Any]:
    """A closed-loop scenario (``evie_bringup.runners.scenario.Scenario``) run by
    `run_closed_loop`.

    The scenario's plant (its ``sim`` parameters that are PlantParams fields), initial
    height, pushes, buoyancy changes (an external force of ``-delta`` from their time on),
    setpoints and sensor seed; the observer fed the known push when the scenario gives the
    observer an ``external_force_topic``; the controller node's default law
    (`default_law`, the scenario's ``controller_mode``) on `model`.

    Returns
    -------
    ClosedLoopRun
    evie_model.plant_params.PlantParams
        The plant it ran.
    """
    params = scenario_params(scenario)
    steps = [(s.time, s.height) for s in scenario.setpoints]
    h0 = steps[0][1] if steps else 3.0e-3
    law = default_law(model, h0, scenario.controller_mode)
    run = run_closed_loop(
        params, model, law, scenario.duration, external=_scenario_external(scenario),
        setpoints=steps[1:], x0=(scenario.sim.get("initial_height", h0), 0.0),
        seed=scenario.seed if seed is None else seed,
        known_external=bool(scenario.observer.get("external_force_topic")), observer=observer)
    return run, params


def settling_time(t: FloatArray, error: FloatArray, t_from: float, band: float) -> float:
    """Time after `t_from` [s] from which ``|error| <= band`` holds to the end [s].

    ``inf`` when the error is outside the band at the last sample (never settles).
    """
    t = np.asarray(t)
    e = np.abs(np.asarray(error))
    after = t >= t_from - 1e-12
    outside = np.nonzero(after & (e > band))[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == t.size - 1:
        return math.inf
    return float(t[last + 1] - t_from)


def identification_data(params: Any, dt: float, duration: float,
                        rng: np.random.Generator, *, voltage: tuple[float, float] = (9.0, 15.0),
                        hold: tuple[float, float] = (0.4, 2.5), dither: float = 0.15,
                        push_every: float = 2.0) -> tuple[FloatArray, FloatArray]:
    """Open-loop excitation of the true plant, as model inputs and outputs.

    The stack's excitation scenario in short (evie_bringup ``scenarios/excitation.yaml``):
    random voltage levels (uniform in `voltage` [V], held uniform in `hold` [s]) plus white
    dither [V] (``evie_sim_node.open_loop.random_level_voltage``), and a push every
    `push_every` seconds on average, alternating toward the surface (1 to 5 N for 50 to
    100 ms) and away from it (1 to 3.5 N for 15 to 25 ms, short enough that the open-loop
    robot does not escape: ``alternating_pushes``), all drawn from `rng`. Sample-indexed as
    /evie/truth is (docs/conventions.md): the input of sample k is the thrust and the mean
    external force over ``[t_k-1, t_k)``, and the ground force at k is ``Fg(h_k)`` under that
    voltage.

    Returns
    -------
    u : ndarray, shape (N, 2)
        ``[thrust, external_force]`` [N].
    y : ndarray, shape (N, 4)
        ``[h, w, Fg, Fd]`` [m, m/s, N, N].
    """
    from evie_sim_node.open_loop import alternating_pushes, random_level_voltage, simulate_scenario

    n = int(round(duration / dt)) + 1
    volts = random_level_voltage(n, dt, voltage, hold, dither, rng)
    ext = alternating_pushes(duration, rng, every=push_every)
    run = simulate_scenario(params, dt, duration, volts, ext, seed=int(rng.integers(2**31)))
    u = np.column_stack([run["jet_force"], run["external_force"]])
    y = np.column_stack([run["height"], run["velocity"], run["ground_force"],
                         run["drag_force"]])
    return u, y


def scenario_params(scenario: Any) -> Any:
    """The plant of a scenario (``evie_bringup.runners.scenario.Scenario``): its ``sim`` parameters
    that are PlantParams fields (the others, e.g. ``initial_height``, are the node's), as the
    simulator node takes them."""
    from evie_sim_node.sim_config import build_setup

    return build_setup(scenario.sim).plant


def _scenario_external(scenario: Any) -> Any:
    """A scenario's pushes and buoyancy changes (an external force of ``-delta`` from their
    time on) as one ``ExternalForce``, as the stack schedules them on the simulator."""
    from evie_sim_node.disturbances import ExternalForce

    ext = ExternalForce()
    for p in scenario.pushes:
        ext.add_push(p.time, p.duration, p.force)
    for b in scenario.buoyancy_changes:
        ext.add_offset(b.time, -b.delta)
    return ext


def scenario_excitation(scenario: Any, voltages: Any, dt: float) -> dict:
    """An open-loop scenario run by the simulator core (``simulate_scenario``) at ``dt``.

    Parameters
    ----------
    scenario : evie_bringup.runners.scenario.Scenario
        Its plant, pushes and buoyancy changes, initial height, sensor seed and duration.
    voltages : array_like
        One command per scenario sample (``evie_bringup.runners.scenario.excitation_voltage``),
        each held until the next (repeated to ``dt`` when the model is faster).
    dt : float
        Sample time [s].

    Returns
    -------
    dict
        ``simulate_scenario``'s signals (sample-indexed as /evie/truth).
    """
    from evie_sim_node.open_loop import simulate_scenario

    hold = max(1, int(round((1.0 / scenario.rate_hz) / dt)))
    n = int(round(scenario.duration / dt)) + 1
    schedule = np.repeat(np.asarray(voltages, dtype=float), hold)[:n]
    schedule = np.pad(schedule, (0, n - schedule.size), mode="edge")
    x0 = (scenario.sim["initial_height"], 0.0) if "initial_height" in scenario.sim else None
    return simulate_scenario(scenario_params(scenario), dt, scenario.duration, schedule,
                             _scenario_external(scenario), seed=scenario.seed, x0=x0)


def identify_from_plant(params: Any, dt: float = 0.01, duration: float = 60.0, seed: int = 0,
                        form: str = "feedthrough", **excitation: Any) -> Any:
    """A model of the true plant from `identification_data`, with the identified height
    range (2nd to 98th percentile) stored as ``source["operating_region"]["height"]``.

    ``form="feedthrough"``: N4SID (order 4, with feedthrough) -> lift, a ``LiftedModel``;
    ``form="dictionary"``: the dictionary-lifted model (EDMDc,
    ``evie_estimator.identification.dictionary_fit.identify_dictionary``), a ``DictionaryModel``.

    Returns
    -------
    evie_model.lifted.LiftedModel or
    evie_model.dictionary_model.DictionaryModel
    """
    from evie_estimator.identification.lift import lift_identified
    from evie_estimator.identification.n4sid import n4sid

    u, y = identification_data(params, dt, duration, np.random.default_rng(seed), **excitation)
    lo, hi = np.percentile(y[:, 0], [2.0, 98.0])
    source = {"generator": "evaluation.identify_from_plant",
              "seed": int(seed), "duration": float(duration), "samples": int(u.shape[0]),
              "k_thrust": float(params.k_thrust), "input_delay": 1,
              "operating_region": {"height": [float(lo), float(hi)]}}
    if form == "dictionary":
        from evie_estimator.identification.dictionary_fit import identify_dictionary
        from evie_estimator.identification.records import Record

        volts = np.sqrt(u[:, 0] / float(params.k_thrust))
        rec = Record(np.arange(len(u)) * dt, u, y, "plant", volts)
        return identify_dictionary([rec], dt=dt, source=source)
    if form != "feedthrough":
        raise ValueError(f"form must be 'feedthrough' or 'dictionary', got {form!r}")
    result = n4sid(u, y, order=4, feedthrough=True)
    return lift_identified(result, dt=dt, source=source)
