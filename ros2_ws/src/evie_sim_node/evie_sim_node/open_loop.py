"""Offline scenarios without ROS: a voltage schedule and pushes in, every signal out as arrays."""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.analysis import equilibria
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.errors import ParameterError
from evie_sim_node.integrate import simulate, substeps_for
from evie_sim_node.sensors import SensorParams, measure_series

__all__ = ["simulate_scenario", "step_schedule", "held_levels", "prbs_voltage",
           "random_level_voltage", "alternating_pushes", "push_and_release", "substeps_for"]

VoltageSchedule = float | np.ndarray | Callable[[float], float] | Sequence[tuple[float, float]]


def step_schedule(steps: Sequence[tuple[float, float]]) -> Callable[[float], float]:
    """Piecewise-constant voltage from ``[(t0, V0), (t1, V1), ...]`` (t increasing) [s, V].

    Before t0 the first voltage applies.
    """
    times = [float(s[0]) for s in steps]
    volts = [float(s[1]) for s in steps]
    if not times or any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise ParameterError("voltage_schedule", "steps need strictly increasing times")

    def v(t: float) -> float:
        return volts[max(bisect.bisect_right(times, t) - 1, 0)]
    return v


def held_levels(n: int, dt: float, hold: tuple[float, float], level: Callable[[], float],
                rng: np.random.Generator) -> np.ndarray:
    """A piecewise-constant signal of ``n`` samples ``dt`` [s] apart.

    Each level, ``level()``, is held for a time drawn uniformly from ``hold`` [s] (at least
    one sample); ``rng`` draws the hold before each call of ``level``, so a ``level`` that
    draws from the same generator interleaves with it (hold, level, hold, level, ...).
    """
    out = np.empty(n)
    k = 0
    while k < n:
        span = max(1, int(round(rng.uniform(*hold) / dt)))
        out[k:k + span] = level()
        k += span
    return out


def prbs_voltage(
    duration: float,
    dt: float,
    mean: float = 12.0,
    amplitude: float = 1.0,
    min_hold: float = 0.05,
    max_hold: float = 0.5,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Random binary excitation around ``mean`` [V] for identification, one value per sample.

    Levels ``mean +/- amplitude`` (alternating, ``+`` first) held for a random time in
    [min_hold, max_hold] [s]; ``rng`` defaults to ``np.random.default_rng(0)``. Length
    ``round(duration/dt) + 1``.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    signs = itertools.cycle((1.0, -1.0))
    return held_levels(int(round(duration / dt)) + 1, dt, (min_hold, max_hold),
                       lambda: mean + next(signs) * amplitude, rng)


def random_level_voltage(n: int, dt: float, voltage: tuple[float, float],
                         hold: tuple[float, float], dither: float,
                         rng: np.random.Generator) -> np.ndarray:
    """Random held-level pump voltage [V], ``n`` samples ``dt`` [s] apart: the excitation of
    identification runs (evie_bringup's ``excitation`` scenarios, the offline evaluation).

    Levels drawn uniformly from ``voltage`` [V], each held for a time drawn uniformly from
    ``hold`` [s] (:func:`held_levels`), plus white Gaussian dither of standard deviation
    ``dither`` [V] on every sample (drawn after the levels, also when ``dither`` is 0, so the
    generator's state afterwards does not depend on it).
    """
    volts = held_levels(n, dt, hold, lambda: rng.uniform(*voltage), rng)
    return volts + dither * rng.standard_normal(n)


def alternating_pushes(duration: float, rng: np.random.Generator, *,
                       toward: tuple[float, float] = (1.0, 5.0),
                       away: tuple[float, float] = (1.0, 3.5),
                       every: float = 2.0) -> ExternalForce:
    """Random pushes of an identification run, alternating toward and away from the surface.

    The first at t = 1 s, then one every ``every`` [s] on average (gaps uniform in 0.5 to 1.5
    times it), none in the last 0.5 s of ``duration`` [s]: toward the surface ``toward`` [N]
    (magnitude, uniform) for 50 to 100 ms, away from it ``away`` [N] for 15 to 25 ms (short
    enough that the open-loop robot does not escape past the unstable equilibrium).
    """
    ext = ExternalForce()
    t, to_surface = 1.0, True
    while t < duration - 0.5:
        if to_surface:
            ext.add_push(t, float(rng.uniform(0.05, 0.1)), -float(rng.uniform(*toward)))
        else:
            ext.add_push(t, float(rng.uniform(0.015, 0.025)), float(rng.uniform(*away)))
        to_surface = not to_surface
        t += float(rng.uniform(0.5, 1.5)) * every
    return ext


def push_and_release(n: int, rng: np.random.Generator, *,
                     voltage: tuple[float, float] = (9.0, 15.0),
                     toward: tuple[float, float] = (2.0, 5.0),
                     away: tuple[float, float] = (1.0, 3.0)) -> list[tuple[float, ExternalForce]]:
    """``n`` short experiments as a rig runs them: the robot riding its film at one pump
    level, pushed to the surface and released, then pushed away and released.

    Each is a level drawn uniformly from ``voltage`` [V], a push toward the surface at 1 s
    (``toward`` [N], magnitude, uniform; 50 to 100 ms) and one away from it at 3.5 s
    (``away`` [N]; 15 to 25 ms, short enough not to escape the film), drawn from ``rng`` in
    that order. Returns ``(level, pushes)`` per experiment; 6 s shows both responses die out.
    """
    out = []
    for _ in range(int(n)):
        level = float(rng.uniform(*voltage))
        ext = ExternalForce()
        force, duration = -float(rng.uniform(*toward)), float(rng.uniform(0.05, 0.1))
        ext.add_push(1.0, duration, force)
        force, duration = float(rng.uniform(*away)), float(rng.uniform(0.015, 0.025))
        ext.add_push(3.5, duration, force)
        out.append((level, ext))
    return out


def simulate_scenario(
    params: PlantParams,
    dt: float,
    duration: float,
    voltage_schedule: VoltageSchedule = 12.0,
    external_force: ExternalForce | float | Callable[[float], float] | np.ndarray | None = None,
    seed: int = 0,
    *,
    x0: Sequence[float] | None = None,
    sensor: SensorParams | None = None,
    max_step: float = 1e-3,
) -> dict[str, Any]:
    """Simulate one run and return every signal identification and evaluation need.

    Parameters
    ----------
    params : PlantParams
    dt : float
        Output (sample) period [s].
    duration : float
        Length [s]; the grid is ``0, dt, ..., round(duration/dt) dt``.
    voltage_schedule : float, array, callable or [(t, V), ...]
        Pump voltage commands [V]: a constant, one per sample (command k acts over
        ``[t_k, t_k+1)``), a function of time read at each sample, or steps (see
        :func:`step_schedule`). Clipped to [v_min, v_max].
    external_force : ExternalForce, float, callable, array or None
        F_ext [N], positive away from the surface.
    seed : int
        Seed of the sensor noise (``np.random.default_rng(seed)``).
    x0 : (h, w), optional
        Initial state [m, m/s]. Default: the film's stable equilibrium at the first voltage,
        or 2 mm at rest when there is none.
    sensor : SensorParams, optional
        Noise model of ``meas_*`` (default SensorParams()).
    max_step : float
        Largest RK4 step [s]; sub-steps are added when dt is larger.

    Returns
    -------
    dict
        ``t`` [s], ``height`` [m], ``velocity`` [m/s], ``voltage`` [V applied],
        ``thrust`` = ``jet_force`` = k_T V^2 [N], ``ground_force``, ``drag_force``,
        ``external_force``, ``contact_force``, ``net_weight``, ``total_force`` [N],
        ``acceleration`` [m/s^2] (all shape (n,), the truth at each sample as /evie/truth
        reports it: the inputs are those of the step that ends at the sample, see
        docs/conventions.md; ``total_force`` and ``acceleration`` are the values just
        before t_k, with that step's inputs); ``meas_t``,
        ``meas_height``, ``meas_velocity`` (noisy, at the sensor rate); ``dt``, ``seed``,
        ``params`` (dict).
    """
    if isinstance(voltage_schedule, list | tuple) and voltage_schedule and np.ndim(
        voltage_schedule[0]
    ) == 1:
        voltage_schedule = step_schedule(voltage_schedule)  # type: ignore[arg-type]
    if external_force is None:
        external_force = 0.0
    plant = Plant(params)
    if x0 is None:
        v0 = voltage_schedule(0.0) if callable(voltage_schedule) else np.ravel(voltage_schedule)[0]
        stable = [e for e in equilibria(plant, float(v0)) if e.stable and not e.in_contact]
        x0 = (stable[0].height, 0.0) if stable else (2e-3, 0.0)
    res = simulate(
        plant, np.asarray(x0, dtype=float), dt, voltage_schedule, external_force,
        duration=duration, substeps=substeps_for(dt, max_step),
    )
    fb = res.forces()
    rng = np.random.default_rng(seed)
    meas = measure_series(res.t, res.height, res.velocity, sensor or SensorParams(), rng)
    total = np.asarray(fb.total)
    return {
        "t": res.t,
        "height": res.height,
        "velocity": res.velocity,
        "voltage": np.asarray(fb.voltage),
        "thrust": np.asarray(fb.jet),
        "jet_force": np.asarray(fb.jet),
        "ground_force": np.asarray(fb.ground),
        "drag_force": np.asarray(fb.drag),
        "external_force": np.asarray(fb.external),
        "contact_force": np.asarray(fb.contact),
        "net_weight": np.asarray(fb.net_weight),
        "total_force": total,
        "acceleration": total / params.sz,
        "meas_t": meas["stamp"],
        "meas_height": meas["height"],
        "meas_velocity": meas["velocity"],
        "dt": float(dt),
        "seed": int(seed),
        "params": params.to_dict(),
    }
