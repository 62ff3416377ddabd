"""Fixed-step RK4 integration with sub-steps, for one trajectory or a broadcast batch."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_model.plant import ForceBreakdown, Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.errors import ParameterError

__all__ = ["rk4_step", "rk4_heave", "substeps_for", "integrate_step", "simulate", "simulate_batch",
           "SimResult", "InputLike"]

#: An input signal. The pump voltage: a constant, one command per output sample (value k acts
#: over [t_k, t_k+1); shape (n_t,) or (n_t - 1,), optionally with a trailing batch axis), or a
#: callable of time read at each sample t_k. The external force: the same, a callable read at
#: every RK4 sub-step start, or an ExternalForce (integrated exactly, sub-steps split at its
#: jumps).
InputLike = float | np.ndarray | Callable[[float], Any] | ExternalForce


def rk4_step(
    f: Callable[[float, np.ndarray, np.ndarray], np.ndarray],
    t: float,
    x: np.ndarray,
    u: np.ndarray,
    dt: float,
) -> np.ndarray:
    """One classical Runge-Kutta step with the input held (zero-order hold).

    .. math::

        k_1 = f(t, x, u),\\; k_2 = f(t + dt/2, x + dt k_1/2, u),\\;
        k_3 = f(t + dt/2, x + dt k_2/2, u),\\; k_4 = f(t + dt, x + dt k_3, u)

        x(t + dt) = x + dt (k_1 + 2 k_2 + 2 k_3 + k_4) / 6

    Local error O(dt^5), global O(dt^4).
    """
    k1 = f(t, x, u)
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1, u)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2, u)
    k4 = f(t + dt, x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_heave(
    acc: Callable[..., Any], h: Any, w: Any, q: Any, fe: Any, dt: float
) -> tuple[Any, Any]:
    """One RK4 step of the heave dynamics ``dh/dt = w``, ``dw/dt = acc(h, w, q, fe)``.

    :func:`rk4_step` written out for the two states, without building arrays: the same
    stages, for floats (the scalar loop and the node's runtime, about 2 us a step) and for
    numpy arrays (the batch loop) alike. ``q`` and ``fe`` (the pump input as ``acc`` takes
    it, and the external force [N]) are held over the step.
    """
    hd = 0.5 * dt
    a1 = acc(h, w, q, fe)
    w2 = w + hd * a1
    a2 = acc(h + hd * w, w2, q, fe)
    w3 = w + hd * a2
    a3 = acc(h + hd * w2, w3, q, fe)
    w4 = w + dt * a3
    a4 = acc(h + dt * w3, w4, q, fe)
    d6 = dt / 6.0
    return h + d6 * (w + 2.0 * (w2 + w3) + w4), w + d6 * (a1 + 2.0 * (a2 + a3) + a4)


def substeps_for(dt: float, max_step: float) -> int:
    """RK4 sub-steps per output step of ``dt`` [s] so that each is at most ``max_step``."""
    return max(1, math.ceil(dt / max_step - 1e-9))


def integrate_step(
    acc: Callable[..., Any],
    h: Any,
    w: Any,
    q: Any,
    external: ExternalForce | Callable[[float], Any] | Any,
    t0: float,
    t1: float,
    substeps: int,
) -> tuple[Any, Any, Any]:
    """Integrate one output step ``[t0, t1)`` with the pump input ``q`` held.

    ``substeps`` equal RK4 steps (:func:`rk4_heave`). An :class:`ExternalForce` is integrated
    exactly: a sub-step in which it jumps (a push starts or ends) is split at the jump, so a
    push of any start and duration delivers its exact impulse. A callable force is read at
    each sub-step start; anything else is a force held over the step (a float, or an array
    for a batch).

    Returns
    -------
    h, w : float or ndarray
        State at ``t1`` [m, m/s].
    f_mean : float or ndarray
        Mean external force over the step [N] (what the sample at ``t1`` reports).
    """
    span = t1 - t0
    sub = span / substeps
    if isinstance(external, ExternalForce):
        if not external.edges(t0, t1):  # constant over the step: the common, fast case
            f = external.at(t0)
            for _ in range(substeps):
                h, w = rk4_heave(acc, h, w, q, f, sub)
            return h, w, f
        for j in range(substeps):
            a = t0 + j * sub
            b = t1 if j == substeps - 1 else a + sub
            for length, f in external.pieces(a, b):
                h, w = rk4_heave(acc, h, w, q, f, length)
        return h, w, external.mean(t0, t1)
    if callable(external):
        total = 0.0
        for j in range(substeps):
            f = external(t0 + j * sub)
            h, w = rk4_heave(acc, h, w, q, f, sub)
            total = total + f
        return h, w, total / substeps
    for _ in range(substeps):
        h, w = rk4_heave(acc, h, w, q, external, sub)
    return h, w, external


@dataclass
class SimResult:
    """Sampled trajectory of :func:`simulate`.

    Attributes
    ----------
    t : ndarray, shape (n_t,)
        Output times [s].
    x : ndarray, shape (2, n_t, *batch)
        States [h (m), w (m/s)] at ``t`` (python-control's (states, times) layout).
    voltage : ndarray, shape (n_t, *batch)
        Voltage applied over the step that ends at each sample, after the limits [V]
        (docs/conventions.md; sample 0: the voltage in effect before the start).
    external : ndarray, shape (n_t, *batch)
        Mean external force over the step that ends at each sample [N] (sample 0: over the
        step before the start).
    plant : Plant
        The plant that produced it (for :meth:`forces`).
    """

    t: np.ndarray
    x: np.ndarray
    voltage: np.ndarray
    external: np.ndarray
    plant: Plant

    @property
    def height(self) -> np.ndarray:
        """h [m], shape (n_t, *batch)."""
        return self.x[0]

    @property
    def velocity(self) -> np.ndarray:
        """w [m/s], shape (n_t, *batch)."""
        return self.x[1]

    def forces(self) -> ForceBreakdown:
        """Force breakdown [N] at every sample (Fg at h_k with the voltage of sample k)."""
        u = np.stack(np.broadcast_arrays(self.voltage, self.external))
        return self.plant.forces(self.x, u)


def _grid(t: float | Sequence[float] | np.ndarray, duration: float | None) -> np.ndarray:
    if np.ndim(t) == 0:
        dt = float(t)
        if not dt > 0.0 or not np.isfinite(dt):
            raise ParameterError("dt", f"must be a finite step > 0, got {t}")
        if duration is None or not duration > 0.0:
            raise ParameterError("duration", "a positive duration is needed with a scalar dt")
        n = int(round(duration / dt))
        return np.arange(n + 1) * dt
    grid = np.asarray(t, dtype=float)
    if grid.ndim != 1 or grid.size < 2 or not np.all(np.isfinite(grid)):
        raise ParameterError("t", "must be a finite 1-D grid of at least 2 times")
    if np.any(np.diff(grid) <= 0.0):
        raise ParameterError("t", "must increase strictly")
    return grid


def _commands(voltage: InputLike, grid: np.ndarray) -> np.ndarray:
    """One voltage command per output interval, shape (n_t - 1, *batch) [V]."""
    n_int = grid.size - 1
    if callable(voltage):
        return np.asarray([voltage(float(t)) for t in grid[:-1]], dtype=float)
    arr = np.asarray(voltage, dtype=float)
    if arr.ndim == 0:
        return np.full(n_int, float(arr))
    if arr.shape[0] not in (n_int, grid.size):
        raise ParameterError("voltage", f"needs {grid.size} samples (one per time), got "
                             f"{arr.shape[0]}")
    return arr[:n_int]


def _external_steps(external: InputLike, grid: np.ndarray) -> Any:
    """The external force in the form :func:`integrate_step` takes, per interval k."""
    if isinstance(external, ExternalForce) or callable(external):
        return lambda k: external
    arr = np.asarray(external, dtype=float)
    if arr.ndim == 0:
        return lambda k: float(arr)
    if arr.shape[0] not in (grid.size - 1, grid.size):
        raise ParameterError("external", f"needs {grid.size} samples (one per time), got "
                             f"{arr.shape[0]}")
    return lambda k: arr[k]


def _external_before(external: InputLike, grid: np.ndarray) -> Any:
    """What sample 0 reports: the mean force over the step before the start."""
    if isinstance(external, ExternalForce):
        return external.mean(grid[0] - (grid[1] - grid[0]), grid[0])
    if callable(external):
        return external(float(grid[0]))
    arr = np.asarray(external, dtype=float)
    return float(arr) if arr.ndim == 0 else arr[0]


def simulate(
    plant: Plant,
    x0: Sequence[float] | np.ndarray,
    t: float | Sequence[float] | np.ndarray,
    voltage: InputLike = 12.0,
    external: InputLike = 0.0,
    *,
    duration: float | None = None,
    substeps: int = 1,
    initial_voltage: float | None = None,
) -> SimResult:
    """Integrate the plant with fixed-step RK4, ``substeps`` steps per output interval.

    Parameters
    ----------
    plant : Plant
        One parameter set or a batch.
    x0 : array_like, shape (2,) or (2, *batch)
        Initial [h (m), w (m/s)]. A batch broadcasts against the plant's batch.
    t : float or array_like
        Output grid [s] (strictly increasing), or a step dt [s] together with ``duration``.
    voltage : InputLike
        Pump voltage commands [V] (clipped to the plant limits): command k acts over
        ``[t_k, t_k+1)``, as a controller's command stamped t_k does.
    external : InputLike
        External force [N].
    duration : float, optional
        Length [s] when ``t`` is a step.
    substeps : int
        RK4 steps per output interval (>= 1).
    initial_voltage : float, optional
        Voltage in effect before the start [V], which sample 0 reports; default the first
        command.

    Returns
    -------
    SimResult
        Sample-indexed as every topic is (docs/conventions.md): ``voltage[k]`` and
        ``external[k]`` cover the step that ends at ``t_k``.

    Notes
    -----
    A single trajectory (x0 of shape (2,) and a single-parameter plant) runs a pure-Python
    loop on :meth:`Plant.scalar_accel` (about 2 us per RK4 step); anything batched runs the
    same :func:`integrate_step` on numpy arrays, all trajectories per step at once.
    """
    if int(substeps) != substeps or substeps < 1:
        raise ParameterError("substeps", f"must be an integer >= 1, got {substeps}")
    substeps = int(substeps)
    grid = _grid(t, duration)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape[:1] != (2,) or not np.all(np.isfinite(x0)):
        raise ParameterError("x0", f"must be finite with shape (2, ...), got shape {x0.shape}")
    commands = _commands(voltage, grid)
    ext_at = _external_steps(external, grid)
    scalar = plant.batch_size is None and x0.ndim == 1 and commands.ndim == 1 and np.ndim(
        ext_at(0)) == 0
    if scalar:
        x, f_mean = _run_scalar(plant, x0, grid, plant.voltage(commands), ext_at, substeps)
    else:  # Plant.accel applies the voltage limits (they may differ across the batch)
        x, f_mean = _run_batch(plant, x0, grid, commands, ext_at, substeps)
    batch = x.shape[2:]
    v0 = commands[:1] if initial_voltage is None else np.full(commands[:1].shape,
                                                              float(initial_voltage))
    v_samples = _expand(np.concatenate([v0, commands], axis=0), grid.size, batch)
    f0 = np.broadcast_to(_external_before(external, grid), np.shape(f_mean[0]))
    f_samples = np.concatenate([f0[None], f_mean], axis=0)
    return SimResult(
        t=grid,
        x=x,
        voltage=plant.voltage(v_samples),
        external=_expand(f_samples, grid.size, batch),
        plant=plant,
    )


def _expand(values: np.ndarray, n_t: int, batch: tuple[int, ...]) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values.reshape((n_t,) + (1,) * len(batch))
    return np.broadcast_to(values, (n_t,) + batch).copy()


def _run_scalar(
    plant: Plant,
    x0: np.ndarray,
    grid: np.ndarray,
    commands: np.ndarray,
    ext_at: Callable[[int], Any],
    substeps: int,
) -> tuple[np.ndarray, np.ndarray]:
    acc = plant.scalar_accel()
    vsq = (commands * commands).tolist()
    times = grid.tolist()
    n_t = grid.size
    hs = [0.0] * n_t
    ws = [0.0] * n_t
    fs = [0.0] * (n_t - 1)
    h, w = float(x0[0]), float(x0[1])
    hs[0], ws[0] = h, w
    for k in range(n_t - 1):
        h, w, fs[k] = integrate_step(acc, h, w, vsq[k], ext_at(k), times[k], times[k + 1],
                                     substeps)
        hs[k + 1] = h
        ws[k + 1] = w
    return np.array([hs, ws]), np.array(fs, dtype=float)


def _run_batch(
    plant: Plant,
    x0: np.ndarray,
    grid: np.ndarray,
    commands: np.ndarray,
    ext_at: Callable[[int], Any],
    substeps: int,
) -> tuple[np.ndarray, np.ndarray]:
    shape = np.broadcast_shapes(
        x0.shape[1:], commands.shape[1:], np.shape(ext_at(0)), np.shape(plant.net_weight)
    )
    h = np.broadcast_to(x0[0], shape).astype(float)
    w = np.broadcast_to(x0[1], shape).astype(float)
    out = np.empty((2, grid.size) + shape)
    f_mean = np.empty((grid.size - 1,) + shape)
    out[0, 0], out[1, 0] = h, w
    acc = plant.accel
    for k in range(grid.size - 1):
        h, w, f_mean[k] = integrate_step(acc, h, w, commands[k], ext_at(k), float(grid[k]),
                                         float(grid[k + 1]), substeps)
        out[0, k + 1], out[1, k + 1] = h, w
    return out, f_mean


def simulate_batch(
    params: Sequence[PlantParams],
    x0: Sequence[float] | np.ndarray,
    t: float | Sequence[float] | np.ndarray,
    voltage: InputLike = 12.0,
    external: InputLike = 0.0,
    *,
    duration: float | None = None,
    substeps: int = 1,
) -> SimResult:
    """:func:`simulate` for many parameter sets at once (one trajectory each).

    ``x0`` of shape (2,) starts all of them alike; (2, n) gives each its own start. Array
    inputs may carry a trailing batch axis: shape (n_t, n).
    """
    return simulate(
        Plant(list(params)), x0, t, voltage, external, duration=duration, substeps=substeps
    )
