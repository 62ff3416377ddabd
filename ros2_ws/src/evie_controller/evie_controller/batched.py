"""N controller runtimes on one design, answering their estimates at once as arrays over runs.

The twin of :class:`~evie_controller.runtime.ControllerRuntime` for the LQR and the PID laws
(``LqrLaw``, ``PidLaw``), in a lockstep loop where every estimate is on the time line and
usable (finite, not STALE: what the watchdog lets through to the law):

- the law's step (``ControlLaw.update``): the reference's ramp toward the setpoint, the
  request (the LQR servo on the feedthrough-free state, with the dictionary's observables of
  the estimate on a whole dictionary-lifted plant; or the PID on the estimated height and
  velocity), the actuator's voltage limits and slew (``Actuator.command``), the conditional
  integration;
- the ``on_model_mismatch`` reaction (``continue``, ``pid`` with its bumpless take-over both
  ways, ``safe``) and ``mismatch_hold``;
- setpoint changes, as the controller node applies a ``height_setpoint`` change: the law
  rebuilt from the previous one (its voltage, reference and integrator go on), the fallback
  from the law (or from itself while it has the pump).

Every run keeps its own law state (voltage, reference, integrator, setpoint), so the runs of
a batch differ in their robots, pushes, noise and setpoints, not in the design.
:func:`law_support` says which laws a batch answers this way (the MPC solves a QP per run:
the batched loop keeps a ``ControllerRuntime`` per run for it).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_model.status import Status

from .lqr import LqrLaw
from .mpc import MpcLaw
from .pid import PidLaw
from .runtime import ControllerRuntime

__all__ = ["BatchedController", "law_support"]

FloatArray = NDArray[np.float64]
_NONE, _VMAX, _VMIN, _SLEW = 0, 1, 2, 3


def law_support(runtime: ControllerRuntime) -> str:
    """Why a batch cannot answer with this runtime's law as arrays ("" when it can)."""
    law = runtime.law
    if isinstance(law, MpcLaw) or not isinstance(law, LqrLaw | PidLaw):
        return f"mode {law.mode}"
    if not law.anti_windup:
        return "anti_windup off"
    return ""


class _Laws:
    """One law's state in every run, and its step (``ControlLaw.update``) over them."""

    def __init__(self, law: Any, n: int, dictionary: Any) -> None:
        self.law = law
        self.pid = isinstance(law, PidLaw)
        lim = law.limits
        self.k, self.v_min, self.v_max = lim.k_thrust, lim.v_min, lim.v_max
        self.t_min, self.t_max = lim.thrust_min, lim.thrust_max
        self.slew_step = lim.slew_rate * law.plant.dt
        self.dt = law.plant.dt
        self.ref_step = law.setpoint_rate * law.plant.dt
        self.u_a, self.u_b = law._u_a, law._u_b
        plant = law.plant
        if self.pid:
            g = law.gains
            self.kp, self.ki, self.kd = g.kp, g.ki, g.kd
        else:
            self.gain, self.k_prev, self.k_int = law._k, law._k_prev, law._k_int
            self.k_xi_a, self.k_xi_b = law._k_xi_a, law._k_xi_b
            self.y0, self.D, self.u0 = plant.y0, plant.D, plant.u0
            self.dictionary = dictionary if plant.observables is not None else None
        self.V = np.zeros(n)
        self.ref = np.zeros(n)
        self.z = np.zeros(n)
        self.target = np.zeros(n)

    def thrust(self, rows: Any = slice(None)) -> FloatArray:
        """``k V^2`` of the last command [N]."""
        V = self.V[rows]
        return self.k * V * V

    def request(self, X: FloatArray, rows: Any, z: FloatArray | float | None = None
                ) -> tuple[FloatArray, FloatArray]:
        """The law's ``_request`` in ``rows`` (integrator ``z``, default its own)."""
        z = self.z[rows] if z is None else z
        r = self.ref[rows]
        if self.pid:
            u_s = self.u_a + self.u_b * r
            e = X[:, 0] - r
            return u_s - self.kp * e - self.kd * X[:, 1] - self.ki * z, -self.ki * e
        u_prev = self.thrust(rows)
        u_s = self.u_a + self.u_b * r
        Xf = X
        if self.dictionary is not None:
            g, _, _ = self.dictionary.measure_rows(X[:, 0], X[:, 1], u_prev)
            Xf = np.hstack([X, g])
        xi = Xf - self.y0 - self.D * (u_prev - self.u0)[:, None]
        k_dxi = np.einsum("nk,k->n", xi, self.gain) - self.k_xi_a - self.k_xi_b * r
        u = u_s - k_dxi - self.k_prev * (u_prev - u_s) - self.k_int * z
        return u, -self.k_int * (X[:, 0] - r)

    def update(self, X: FloatArray, rows: NDArray[np.intp]) -> FloatArray:
        """One step in ``rows``: returns their voltages [V]."""
        ref = self.ref[rows]
        self.ref[rows] = ref + np.minimum(np.maximum(self.target[rows] - ref, -self.ref_step),
                                          self.ref_step)
        req, effect = self.request(X, rows)
        # Actuator.command
        with np.errstate(invalid="ignore"):
            v_req = np.where(req > 0.0, np.sqrt(np.maximum(req, 0.0) / self.k), 0.0)
        v = np.minimum(np.maximum(v_req, self.v_min), self.v_max)
        limited = np.where(req > self.t_max, _VMAX, np.where(req < self.t_min, _VMIN, _NONE))
        V = self.V[rows]
        slewed = np.abs(v - V) > self.slew_step
        v = np.where(slewed, V + np.copysign(self.slew_step, v - V), v)
        limited = np.where(slewed, _SLEW, limited)
        self.V[rows] = v
        # the conditional integration
        up = effect > 0.0
        blocked = (((limited == _VMAX) & up) | ((limited == _VMIN) & ~up)
                   | ((limited == _SLEW) & ((v < v_req) == up)))
        self.z[rows] = np.where(blocked, self.z[rows],
                                self.z[rows] + self.dt * (X[:, 0] - self.ref[rows]))
        return v

    def take_over(self, other: _Laws, X: FloatArray, rows: NDArray[np.intp]) -> None:
        """``ControlLaw.take_over`` in ``rows``: ``other``'s reference, integrator and
        voltage, then the integrator that makes this law's request ``other``'s thrust."""
        if other is not self:
            self.ref[rows] = other.ref[rows]
            self.z[rows] = other.z[rows]
            self.V[rows] = other.V[rows]
        saved = self.z[rows]
        u0, _ = self.request(X, rows, 0.0)
        u1, _ = self.request(X, rows, 1.0)
        gain = u1 - u0
        with np.errstate(divide="ignore", invalid="ignore"):
            solved = (other.thrust(rows) - u0) / gain
        self.z[rows] = np.where((gain != 0.0) & np.isfinite(gain), solved, saved)


class BatchedController:
    """The controller runtimes of N runs on one design (module docstring).

    Parameters
    ----------
    runtime : ControllerRuntime
        A fresh runtime of the design (law, configuration, fallback): the template.
    setpoints : sequence of float
        [m] each run's initial height setpoint (checked by the law's setpoint range).
    dictionary : RbfDictionary or None
        The model's dictionary, for a law on the whole dictionary-lifted state.

    Raises
    ------
    ValueError
        A law :func:`law_support` refuses.
    SetpointError
        A setpoint the law refuses.
    """

    def __init__(self, runtime: ControllerRuntime, setpoints: Any, dictionary: Any = None
                 ) -> None:
        why = law_support(runtime)
        if why:
            raise ValueError(why)
        n = len(setpoints)
        self.n = n
        cfg = runtime.config
        self.reaction, self.hold = cfg.on_model_mismatch, cfg.mismatch_hold
        self.safe_voltage = float(np.clip(cfg.safe_voltage, cfg.limits.v_min,
                                          cfg.limits.v_max))
        self.main = _Laws(runtime.law, n, dictionary)
        fb = runtime.fallback if self.reaction == "pid" else None
        self.fallback = _Laws(fb, n, dictionary) if fb is not None else None
        law = runtime.law
        for i, h in enumerate(setpoints):
            eq = law.check_setpoint(float(h))
            v0 = law.limits.voltage(eq.thrust)
            self.main.V[i] = float(np.clip(v0, law.limits.v_min, law.limits.v_max))
            self.main.ref[i] = self.main.target[i] = eq.height
        if self.fallback is not None:  # built from the law (build_fallback(previous=law))
            self._fallback_from_law(np.arange(n))
        self.reacting = np.zeros(n, dtype=bool)
        self._last_mismatch = np.full(n, -math.inf)

    def _fallback_from_law(self, rows: NDArray[np.intp]) -> None:
        fb, law = self.fallback, self.main
        fb.V[rows], fb.ref[rows], fb.z[rows] = law.V[rows], law.ref[rows], law.z[rows]
        fb.target[rows] = law.target[rows]

    def check_setpoint(self, height: float) -> None:
        """Raise ``SetpointError`` if the law refuses ``height`` [m]."""
        self.main.law.check_setpoint(float(height))

    def set_setpoint(self, rows: NDArray[np.intp], heights: FloatArray) -> None:
        """New setpoints [m] in ``rows`` (``_Loop.set_setpoint`` of simulate: the law and the
        fallback rebuilt, their states going on)."""
        self.main.target[rows] = heights
        if self.fallback is not None:
            calm = rows[~self.reacting[rows]]
            self._fallback_from_law(calm)
            self.fallback.target[rows] = heights

    def answer(self, stamp: float, X: FloatArray, status: NDArray[np.int64]) -> FloatArray:
        """The voltage [V] answering every run's estimate ``X`` (N, 4) of sample ``stamp``
        [s] with its observer status."""
        n = self.n
        mismatch = status == int(Status.MISMATCH)
        self._last_mismatch = np.where(mismatch, stamp, self._last_mismatch)
        volts = np.empty(n)
        if self.reaction == "continue":
            volts[:] = self.main.update(X, np.arange(n))
            return volts
        enter = mismatch & ~self.reacting
        leave = (self.reacting & ~mismatch
                 & (stamp - self._last_mismatch >= self.hold - 1e-9))
        fb = self.fallback
        if enter.any() and fb is not None:
            rows = np.nonzero(enter)[0]
            fb.take_over(self.main, X[rows], rows)
        if leave.any():
            rows = np.nonzero(leave)[0]
            self.main.take_over(fb if fb is not None else self.main, X[rows], rows)
        self.reacting = (self.reacting | enter) & ~leave
        by_fallback = self.reacting if fb is not None else np.zeros(n, dtype=bool)
        safe = self.reacting & (self.reaction == "safe")
        by_law = ~(by_fallback | safe)
        for laws, mask in ((self.main, by_law), (fb, by_fallback)):
            if laws is not None and mask.any():
                rows = np.nonzero(mask)[0]
                volts[rows] = laws.update(X[rows], rows)
        if safe.any():
            self.main.V[safe] = self.safe_voltage
            volts[safe] = self.safe_voltage
        return volts
