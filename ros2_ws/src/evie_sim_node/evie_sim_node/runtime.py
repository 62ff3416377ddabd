"""The simulator's step-by-step runtime (commands, timeout, pushes, sensor), ROS-free."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import regime
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.errors import ParameterError
from evie_sim_node.integrate import integrate_step, substeps_for
from evie_sim_node.sensors import Measurement, Sensor, SensorParams

__all__ = ["StepConfig", "TruthSample", "Counters", "SimRuntime"]

#: [m], [m/s]: a state beyond this is a diverged integration, not a body in water.
_STATE_BOUND = (100.0, 1000.0)


#: [V] highest pump command taken (the upper end of the controller's v_max range); above it a
#: command is refused, not clamped.
COMMAND_LIMIT = 48.0


@dataclass(frozen=True)
class StepConfig:
    """Stepping and safety settings of :class:`SimRuntime`.

    Attributes
    ----------
    dt : float
        Output step [s] (1 / rate_hz).
    max_step : float
        Largest RK4 step [s]; each output step uses ceil(dt / max_step) sub-steps.
    initial_voltage : float
        Pump voltage before the first command [V].
    pump_timeout : float
        Sim-time [s] without a command after which ``pump_timeout_voltage`` applies; 0 = never.
    pump_timeout_voltage : float
        Fallback voltage [V]: the pump driver's safe voltage (8.5 V, the controller's).
    max_push_force, max_push_duration : float
        Largest |force| [N] and duration [s] an apply_force request may ask for.
    """

    dt: float = 1e-3
    max_step: float = 1e-3
    initial_voltage: float = 12.0
    pump_timeout: float = 0.5
    pump_timeout_voltage: float = 8.5
    max_push_force: float = 50.0
    max_push_duration: float = 10.0

    def __post_init__(self) -> None:
        for name in ("dt", "max_step", "max_push_force", "max_push_duration"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ParameterError(name, f"must be finite and > 0, got {v}")
        for name in ("initial_voltage", "pump_timeout", "pump_timeout_voltage"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ParameterError(name, f"must be finite and >= 0, got {v}")

    @property
    def substeps(self) -> int:
        """RK4 sub-steps per output step."""
        return substeps_for(self.dt, self.max_step)


@dataclass(frozen=True)
class TruthSample:
    """Exact state and forces at sim time ``t`` (fields of evie_msgs/SimTruth, SI), and what
    the gap sensor's sample taken then was: its fault bits (``sensor_faults.SENSOR_*``) and
    its measured-minus-true height [m] and velocity [m/s] (NaN: no sample, or no echo)."""

    t: float
    height: float
    velocity: float
    ground_force: float
    drag_force: float
    jet_force: float
    external_force: float
    contact_force: float
    net_weight: float
    pump_voltage: float
    regime: str
    sensor_fault: int = 0
    measured_height_error: float = math.nan
    measured_velocity_error: float = math.nan


@dataclass
class Counters:
    """What the runtime has seen (reported in /diagnostics)."""

    steps: int = 0
    commands: int = 0
    refused: int = 0
    clamped: int = 0
    timeout_steps: int = 0
    pushes: int = 0
    pushes_refused: int = 0
    plant_changes: int = 0
    last_refusal: str = ""
    extra: dict[str, int] = field(default_factory=dict)


class SimRuntime:
    """Advance the plant one output step at a time, as the simulator node does.

    The voltage commanded at step k applies over [t_k, t_k+1) (zero-order hold). A truth
    sample at t_k reports the state at t_k and, for every input (voltage, jet force,
    external force), the mean over the step that ended at t_k (docs/conventions.md); its
    ground force is computed with that step's voltage. A push starts and ends at its exact
    times, wherever they fall inside a step.

    Parameters
    ----------
    params : PlantParams
    config : StepConfig
    sensor : SensorParams
    rng : numpy.random.Generator
        Sensor noise source.
    x0 : (float, float)
        Initial [h (m), w (m/s)].
    """

    def __init__(
        self,
        params: PlantParams,
        config: StepConfig,
        sensor: SensorParams,
        rng: np.random.Generator,
        x0: tuple[float, float],
    ) -> None:
        self.config = config
        self.counters = Counters()
        self.external = ExternalForce()
        self.sensor = Sensor(sensor, rng, config.dt)
        self.t = 0.0
        self.h, self.w = float(x0[0]), float(x0[1])
        self.set_params(params)
        self.command_voltage = float(self.plant.voltage(config.initial_voltage))
        self.applied_voltage = self.command_voltage
        self.step_external = 0.0  # mean external force over the last step [N]
        self.last_command_t = 0.0
        self.timed_out = False
        self._changes: list[tuple[float, PlantParams]] = []

    def schedule_plant_changes(self, plant: PlantParams,
                               changes: list[tuple[float, PlantParams]]) -> None:
        """Step ``plant``, and from each ``(time [s], plant)`` on that one: a change takes
        effect from the first step that starts at or after its time
        (``evie_sim_node.plant_changes``); one already due applies now (a parameter set
        mid-run rebuilds the schedule)."""
        self._changes = sorted(changes, key=lambda c: c[0])
        while self._changes and self._changes[0][0] <= self.t + 1e-9:
            plant = self._changes.pop(0)[1]
        self.set_params(plant)

    def reset_state(self, h: float, w: float) -> None:
        """Put the body at ``(h, w)`` [m, m/s] at the current time (after a divergence)."""
        self.h, self.w = float(h), float(w)

    def set_params(self, params: PlantParams) -> None:
        """Swap the plant (between steps)."""
        self.params = params
        self.plant = Plant(params)
        self._acc = self.plant.scalar_accel()
        self._forces = self.plant.scalar_forces()
        # the voltage limits as floats: a scalar clamp costs a tenth of np.clip's call
        self._v_lo, self._v_hi = float(self.plant.v_min), float(self.plant.v_max)
        self._k_thrust = float(self.plant.k_thrust)
        self._net_weight = float(self.plant.net_weight)

    def _limited(self, voltage: float) -> float:
        """``voltage`` [V] clamped to the pump's limits."""
        return min(max(voltage, self._v_lo), self._v_hi)

    # ------------------------------------------------------------------ inputs
    def command(self, voltage: float) -> str:
        """Take a pump command [V]: ``"ok"``, ``"clamped"`` (to the limits) or ``"refused"``.

        NaN, infinite and negative voltages, and voltages above ``COMMAND_LIMIT``, are refused
        (the previous command stays): no controller here sends them, so they are faults or
        forgeries, not commands to clamp (a 1 kHz flood of 1e9 V was applied as 15 V on a
        third of the steps).
        """
        c = self.counters
        c.commands += 1
        if not math.isfinite(voltage) or voltage < 0.0 or voltage > COMMAND_LIMIT:
            c.refused += 1
            c.last_refusal = (f"voltage {voltage:g} refused (non-finite, negative or above "
                              f"{COMMAND_LIMIT:g} V)")
            return "refused"
        self.last_command_t = self.t
        limited = self._limited(voltage)
        self.command_voltage = limited
        if limited != voltage:
            c.clamped += 1
            return "clamped"
        return "ok"

    def request_push(self, force: float, duration: float, start: float | None = None,
                     persistent: bool = False) -> tuple[bool, str]:
        """Schedule a push of ``force`` [N] for ``duration`` [s] from sim time ``start`` [s].

        ``start`` None, or at or before the current sample time, starts it at once: over the
        step after the current sample, whose truth is already out, so the next sample
        reports it. ``persistent`` makes it a force step with no end (a buoyancy change;
        ``duration`` is then ignored). Refused: non-finite values, a duration outside
        (0, max_push_duration], and a force that, added to the pushes and force steps acting
        at once anywhere on its interval (``ExternalForce.peak_force_sum``), would exceed
        max_push_force: ten persistent steps of max_push_force each are one accepted, nine
        refused.
        """
        cfg = self.config
        begin = self.t if start is None or start <= self.t else float(start)
        end = math.inf if persistent else begin + duration
        if not (math.isfinite(force) and math.isfinite(begin)
                and (persistent or math.isfinite(duration))):
            reason = f"force {force} N / duration {duration} s / start {start} s must be finite"
        elif not persistent and not 0.0 < duration <= cfg.max_push_duration:
            reason = f"duration {duration} s must be in (0, {cfg.max_push_duration}] s"
        elif abs(force) + (acting := self.external.peak_force_sum(begin, end)) \
                > cfg.max_push_force:
            reason = (f"|force| {abs(force)} N"
                      + (f" with {acting:g} N of pushes and force steps already acting then"
                         if acting else "")
                      + f" exceeds max_push_force {cfg.max_push_force} N")
        else:
            self.external.prune(self.t)
            if persistent:
                self.external.add_offset(begin, force)
                what = f"force step {force} N from t = {begin:.6f} s on"
            else:
                self.external.add_push(begin, duration, force)
                what = f"push {force} N for {duration} s from t = {begin:.6f} s"
            self.counters.pushes += 1
            return True, what
        self.counters.pushes_refused += 1
        return False, reason

    # ------------------------------------------------------------------ stepping
    def step(self) -> tuple[TruthSample, list[Measurement]]:
        """Advance one output step; returns the truth at the new time and due measurements."""
        cfg = self.config
        timeout = cfg.pump_timeout > 0.0 and self.t - self.last_command_t >= cfg.pump_timeout
        self.timed_out = timeout
        v = self.command_voltage
        if timeout:
            v = self._limited(cfg.pump_timeout_voltage)
            self.counters.timeout_steps += 1
        t0 = self.t
        while self._changes and self._changes[0][0] <= t0 + 1e-9:  # the robot changed
            self.set_params(self._changes.pop(0)[1])
            self.counters.plant_changes += 1
        t1 = (self.counters.steps + 1) * cfg.dt  # no drift from summing dt
        h, w, f_mean = integrate_step(self._acc, self.h, self.w, v * v, self.external, t0, t1,
                                      cfg.substeps)
        if not (abs(h) <= _STATE_BOUND[0] and abs(w) <= _STATE_BOUND[1]):  # NaN fails too
            raise ParameterError("max_step", f"the integration diverged at t = {t1:g} s "
                                 f"(h {h:.3g} m, w {w:.3g} m/s); lower max_step")
        self.h, self.w = h, w
        self.counters.steps += 1
        self.t = t1
        self.applied_voltage = v
        self.step_external = f_mean
        due = self.sensor.step(self.t, h, w)
        return self.truth(), due

    def truth(self) -> TruthSample:
        """Truth at the current time: the state now, the inputs of the step that led here."""
        v = self.applied_voltage
        vsq = v * v
        ground, drag, contact = self._forces(self.h, self.w, vsq)
        jet = self._k_thrust * vsq
        fault, dh, dw = self.sensor.sample
        return TruthSample(
            t=self.t,
            height=self.h,
            velocity=self.w,
            ground_force=ground,
            drag_force=drag,
            jet_force=jet,
            external_force=self.step_external,
            contact_force=contact,
            net_weight=self._net_weight,
            pump_voltage=v,
            regime=regime(ground, self.h, jet),
            sensor_fault=fault,
            measured_height_error=dh,
            measured_velocity_error=dw,
        )

    def initial_measurement(self) -> Measurement:
        """A measurement of the initial state (published before the first step; take it
        before the initial :meth:`truth`, which reports its error)."""
        due = self.sensor.step(self.t, self.h, self.w)
        if due:
            return due[0]
        p = self.sensor.params
        return Measurement(self.t, self.h, self.w, p.height_noise**2, p.velocity_noise**2)
