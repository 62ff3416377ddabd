"""N simulator runs stepped at once, as arrays over runs: ``SimRuntime``'s plant, pushes,
plant changes and sensor. ROS-free (numpy).

Each run is set up by its own :class:`~evie_sim_node.runtime.SimRuntime` (the one
``simulate`` would step: initial state, pushes and buoyancy changes scheduled, plant changes,
the sensor's seeded generator), and :class:`BatchedSim` then steps all of them together on
their common output grid ``t_k = k dt``:

- the plant: the same RK4 sub-steps (:func:`evie_sim_node.integrate.rk4_heave`) on arrays of
  shape (N,), with every coefficient an array over the runs (the same arithmetic, term by
  term, as :meth:`evie_model.plant.Plant.scalar_accel`: only ``exp`` may differ in the
  last bit); a run whose external force jumps inside a step (a push starts or ends, a
  buoyancy change) is stepped alone that step by :func:`~evie_sim_node.integrate.integrate_step`
  with its own scalar plant, exactly as the single run splits its sub-steps there;
- plant changes: from the first step that starts at or after their time, per run;
- the sensor: every run's noise drawn up front from its own generator, in the order the
  single run draws it (two standard normals per sample, sample 0 first), so each run gets
  the numbers it gets alone;
- commands: clamped to each run's pump limits when taken (the plant in effect then).

What a batch does not step (:func:`batch_support` says which and why): a sensor with its own
rate or latency, a tabulated ground force, a drag model other than the default squeeze film
plus quadratic, the rig's travel limit. A run whose state diverges is marked ``failed`` with
the single run's message and frozen; the others go on. The pump's timeout never acts in a
lockstep loop (every sample is answered before the plant steps), so it is not modelled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_model.ground_force import ForwardMotionGroundForce, JetGroundForce, make_ground_force
from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.integrate import integrate_step, rk4_heave
from evie_sim_node.runtime import _STATE_BOUND, SimRuntime
from evie_sim_node.sim_config import SimSetup

__all__ = ["BatchedSim", "batch_support", "plant_support"]

FloatArray = NDArray[np.float64]
#: The coefficients of one run's plant, in the order :func:`_coefficients` stacks them.
_COEFFS = ("kt", "gain", "pc", "ilp", "s", "ils", "ff", "hf", "iwf", "ra", "rh", "irw", "c0",
           "hc", "zww", "k", "c", "wn", "isz", "v_lo", "v_hi")


def plant_support(params: PlantParams) -> str:
    """Why a batch cannot step this plant ("" when it can)."""
    if params.ground_force not in ("jet", "forward"):
        return f"ground_force {params.ground_force}"
    if params.drag_model != "squeeze_quadratic":
        return f"drag_model {params.drag_model}"
    if params.travel_limit is not None:
        return "travel_limit"
    return ""


def batch_support(setup: SimSetup) -> str:
    """Why a batch cannot step the simulator of ``setup`` ("" when it can): its sensor and
    every plant it runs (the plant changes' too)."""
    if setup.sensor.rate_hz > 0.0 and round(1.0 / (setup.sensor.rate_hz * setup.runtime.dt)) > 1:
        return f"sensor_rate_hz {setup.sensor.rate_hz:g}"
    if round(setup.sensor.latency / setup.runtime.dt) != 0:
        return f"sensor_latency {setup.sensor.latency:g}"
    for plant in (setup.plant, *(p for _, p in setup.plant_changes)):
        why = plant_support(plant)
        if why:
            return why
    return ""


def _coefficients(params: PlantParams) -> list[float]:
    """One run's coefficients (:data:`_COEFFS`), computed as the scalar plant computes them."""
    plant = Plant(params)
    gf = make_ground_force(params)
    assert isinstance(gf, JetGroundForce)  # batch_support refused the others
    kt, ar = float(gf.k_thrust), float(gf.area_ratio)
    lp = gf.lp_forward if isinstance(gf, ForwardMotionGroundForce) else gf.lp
    drag = plant.drag
    return [float(plant.k_thrust), kt * ar, float(gf.pc), 1.0 / float(lp), float(gf.s),
            1.0 / float(gf.ls), float(gf.ff), float(gf.hf), 1.0 / float(gf.wf),
            float(gf.rough_amp), float(gf.roughness_h), 1.0 / float(gf.roughness_w),
            float(drag.c0), float(drag.hc), float(drag.quadratic_coefficient),
            float(plant.contact_stiffness), float(plant.contact_damping),
            float(plant.net_weight), 1.0 / float(plant.sz), float(plant.v_min),
            float(plant.v_max)]


class BatchedSim:
    """The simulators of N runs, stepped together (module docstring).

    Parameters
    ----------
    runtimes : sequence of SimRuntime
        One per run, fresh (at t = 0) with its forces scheduled, all with the same output
        step and sub-steps.
    setups : sequence of SimSetup
        Their configurations (the plant changes to come).
    samples : int
        Samples each run will take (the noise drawn up front: ``samples`` pairs).

    Attributes
    ----------
    t : float
        [s] the current sample time, ``k dt``.
    h, w : ndarray, shape (N,)
        [m, m/s] the state now.
    applied : ndarray, shape (N,)
        [V] the voltage of the step that ended now.
    external : ndarray, shape (N,)
        [N] the mean external force of that step.
    failed : dict of int to str
        Runs whose integration diverged (the single run stops there with an error), and
        when.
    """

    def __init__(self, runtimes: Sequence[SimRuntime], setups: Sequence[SimSetup],
                 samples: int) -> None:
        if not runtimes:
            raise ValueError("a batch needs at least one run")
        cfg = runtimes[0].config
        for r in runtimes:
            if r.config.dt != cfg.dt or r.config.substeps != cfg.substeps or r.t != 0.0:
                raise ValueError("a batch's runs must share dt and sub-steps and start at 0")
        self.n = len(runtimes)
        self.dt, self.substeps = cfg.dt, cfg.substeps
        self.steps = 0
        self.t = 0.0
        self._runtimes = list(runtimes)
        self.h = np.array([r.h for r in runtimes])
        self.w = np.array([r.w for r in runtimes])
        self._coef = np.array([_coefficients(r.params) for r in runtimes]).T.copy()
        self._scalar = [r.plant.scalar_accel() for r in runtimes]
        self._ra_any = bool(np.any(self._coef[_COEFFS.index("ra")] != 0.0))
        self.command_voltage = np.array([r.command_voltage for r in runtimes])
        self.applied = np.array([r.applied_voltage for r in runtimes])
        self.external = np.array([r.step_external for r in runtimes])
        # per run: the plant changes still to come, as (step index, params)
        self._changes: dict[int, list[tuple[int, int, PlantParams]]] = {}
        for i, s in enumerate(setups):
            for when, params in s.plant_changes:
                if when > 1e-9:  # (one due at the start is in the runtime's plant already)
                    k = self._first_step_at(when)
                    self._changes.setdefault(k, []).append((i, k, params))
        self._f0, self._edges = self._force_table(samples)
        sensors = [r.sensor for r in runtimes]
        self._noise = np.stack([s.rng.standard_normal((samples, 2)) for s in sensors], axis=1)
        self._sigma_h = np.array([s.params.height_noise for s in sensors])
        self._sigma_w = np.array([s.params.velocity_noise for s in sensors])
        self._var = (self._sigma_h ** 2, self._sigma_w ** 2)
        self.failed: dict[int, str] = {}

    def _first_step_at(self, when: float) -> int:
        """The first step ``k`` whose start ``k dt`` is at or after ``when`` (within the
        runtime's 1e-9 s)."""
        k = max(0, int(math.floor(when / self.dt)) - 1)
        while not when <= k * self.dt + 1e-9:
            k += 1
        return k

    def _force_table(self, samples: int) -> tuple[FloatArray, dict[int, list[int]]]:
        """Each run's external force at each step's start, (steps, N), and the steps in
        which a run's force jumps (step -> runs)."""
        steps = max(samples - 1, 1)
        t = np.arange(steps) * self.dt
        f0 = np.empty((steps, self.n))
        edges: dict[int, list[int]] = {}
        for i, r in enumerate(self._runtimes):
            ext = r.external
            f0[:, i] = ext.sample(t)
            times = {x for p in ext.pushes for x in (p.start, p.start + p.duration)} | {
                o.start for o in ext.offsets}
            for e in sorted(times):
                k0 = int(math.floor(e / self.dt))
                for k in range(max(0, k0 - 1), min(steps, k0 + 2)):
                    if ext.edges(k * self.dt, (k + 1) * self.dt) and i not in edges.get(k, ()):
                        edges.setdefault(k, []).append(i)
        return f0, edges

    # ------------------------------------------------------------------ the plant
    def _accel_of(self, q: FloatArray) -> Any:
        """``acc(h, w, q, f_ext)`` [m/s^2] of every run over a step whose squared voltage
        is ``q``: term by term as ``Plant.scalar_accel`` (the products with ``q`` taken
        once, a contact term only when a run is at or below the surface)."""
        (kt, gain, pc, ilp, s, ils, ff, hf, iwf, ra, rh, irw, c0, hc, zww, k, c, wn, isz,
         _, _) = self._coef
        jet, gq, nilp = kt * q, gain * q, -ilp
        rough = self._ra_any

        def acc(h: FloatArray, w: FloatArray, _q: Any, fext: FloatArray) -> FloatArray:
            hp = np.maximum(h, 0.0)
            x = hp * ils
            z = (hp - hf) * iwf
            suction = s * (1.0 + ra * np.tanh((rh - hp) * irw)) if rough else s
            e = suction * x
            e *= np.exp(1.0 - x)
            fg = np.exp(hp * nilp)
            fg *= pc
            fg -= e
            z *= z
            np.negative(z, out=z)
            e = np.exp(z, out=z)
            e *= ff
            fg += e
            fg *= gq
            g = hp + hc
            g3 = g * g
            g3 *= g
            fd = np.abs(w)
            fd *= zww
            fd += c0 / g3
            fd *= w
            a = jet + fg
            a -= fd
            if (h <= 0.0).any():
                a += np.where(h <= 0.0, np.maximum(-k * h - c * w, 0.0), 0.0)
            a += fext
            a -= wn
            a *= isz
            return a
        return acc

    def forces(self) -> tuple[FloatArray, FloatArray]:
        """(Fg, Fd) [N] of every run now, with the voltage of the step that ended now (the
        truth's ``ground_force`` and ``drag_force``)."""
        (_, gain, pc, ilp, s, ils, ff, hf, iwf, ra, rh, irw, c0, hc, zww, *_) = self._coef
        h, w, vsq = self.h, self.w, self.applied * self.applied
        hp = np.maximum(h, 0.0)
        x = hp * ils
        z = (hp - hf) * iwf
        suction = s * (1.0 + ra * np.tanh((rh - hp) * irw)) if self._ra_any else s
        fg = gain * vsq * (pc * np.exp(-hp * ilp) - suction * x * np.exp(1.0 - x)
                           + ff * np.exp(-z * z))
        g = hp + hc
        return fg, -(c0 / (g * g * g) + zww * np.abs(w)) * w

    # ------------------------------------------------------------------ inputs
    def command(self, voltage: FloatArray) -> None:
        """Take every run's pump command [V] (finite, in [0, COMMAND_LIMIT]: the loop's
        controllers send nothing else), clamped to its pump's limits."""
        self.command_voltage = np.minimum(np.maximum(voltage, self._coef[-2]), self._coef[-1])

    def measurement(self, sample: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The sensor's reading of every run now, sample ``sample``: height [m], velocity
        [m/s] and their variances."""
        nh, nw = self._noise[sample, :, 0], self._noise[sample, :, 1]
        return self.h + self._sigma_h * nh, self.w + self._sigma_w * nw, *self._var

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance every run one output step (module docstring)."""
        k = self.steps
        t0 = self.t
        t1 = (k + 1) * self.dt
        for i, _, params in self._changes.pop(k, ()):
            self._coef[:, i] = _coefficients(params)
            self._scalar[i] = Plant(params).scalar_accel()
            self._ra_any = self._ra_any or self._coef[_COEFFS.index("ra"), i] != 0.0
        v = self.command_voltage
        q = v * v
        f = self._f0[k]
        h, w = self.h, self.w
        sub = (t1 - t0) / self.substeps
        acc = self._accel_of(q)
        with np.errstate(all="ignore"):
            for _ in range(self.substeps):
                h, w = rk4_heave(acc, h, w, q, f, sub)
        f_mean = f.copy()
        for i in self._edges.get(k, ()):
            h[i], w[i], f_mean[i] = integrate_step(self._scalar[i], float(self.h[i]),
                                                   float(self.w[i]), float(q[i]),
                                                   self._runtimes[i].external, t0, t1,
                                                   self.substeps)
        bad = ~((np.abs(h) <= _STATE_BOUND[0]) & (np.abs(w) <= _STATE_BOUND[1]))
        for i in np.nonzero(bad)[0].tolist():
            if i not in self.failed:
                self.failed[i] = f"the integration diverged at t = {t1:g} s"
            h[i], w[i] = self.h[i], self.w[i]  # frozen: its numbers stay finite
        self.h, self.w = h, w
        self.steps = k + 1
        self.t = t1
        self.applied = v
        self.external = f_mean
