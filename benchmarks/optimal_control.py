r"""The clairvoyant optimum of a benchmark case: the best pump voltages for the true plant.

The physical limit a law is measured against in ``compare_controllers.py``. The plant is the
simulator's own (``evie_sim_node.integrate.simulate`` and ``integrate_step`` on
``evie_model.plant.Plant``: RK4 with ``ceil(dt / max_step)`` sub-steps and the pushes'
exact edges), sampled every ``dt`` with the voltage held over each step (zero-order hold).
The disturbance and the state are known exactly (no sensor, no observer); the commands are
those of the pump, the laws' ``ActuatorLimits``:

.. math::

    \min_{V_{k_0} \dots V_{n-2}} J = \sum_{k:\,t_k \ge t_0} |h_k - r|\,\Delta t
    \quad \text{s.t.} \quad x_{k+1} = F_k(x_k, V_k),\;
    v_{min} \le V_k \le v_{max},\; |V_k - V_{k-1}| \le \sigma \Delta t,

with ``t_0`` the disturbance's start (the first free command is that of sample ``k_0``; the
commands before it hold ``V_before``, the true hold voltage, so no command anticipates the
disturbance), ``J`` [m s] exactly the IAE the benchmark reports, and ``sigma`` the slew rate
[V/s].

It is solved by sequential linear programming with a trust region (exact in ``|e|``: no
smoothing): the step maps are linearised along the current trajectory (``A_k``, ``B_k`` by
central differences of ``integrate_step``, all steps in one batch), the L1 cost over the
linearised heights is one sparse linear program (``scipy.optimize.linprog``, HiGHS) in the
voltage changes with the voltage, slew and trust-region ``|dV_k| <= rho`` bounds, and a step
is kept only if the true plant's IAE falls (``rho`` grows when the linear prediction holds,
shrinks when it does not). Started from the best of the given voltage sequences (e.g. the
laws' own), so the optimum is never worse than any of them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import linprog

from evie_controller.actuator import ActuatorLimits
from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.disturbances import ExternalForce
from evie_sim_node.integrate import integrate_step, simulate, substeps_for

__all__ = ["OptimumProblem", "OptimumResult", "Replay", "solve_optimum", "pick_cases"]

FloatArray = NDArray[np.float64]

#: The linear program's states and slacks are in mm and mm/s (HiGHS's tolerances are absolute).
_MM = 1e3
#: [s] HiGHS's time limit on one linear program (a 30-case run stalled for minutes on one
#: case, not diagnosed further).
_LP_SECONDS = 5.0
#: Central-difference steps of the linearisation: height [m], velocity [m/s], voltage [V].
_FD = (1e-7, 1e-6, 1e-5)


@dataclass(frozen=True)
class OptimumProblem:
    """One case of the benchmark as an optimal-control problem.

    Attributes
    ----------
    params : PlantParams
        The true plant.
    external : ExternalForce
        The disturbance (known in advance).
    limits : ActuatorLimits
        The pump's voltage range [V] and slew rate [V/s].
    setpoint : float
        Height reference r [m]; the body starts there at rest.
    t_free : float
        [s] time of the first free command and of the first sample the IAE counts.
    duration : float
        [s] length of the run (samples ``0, dt, ..., duration``).
    v_before : float
        [V] command held before ``t_free`` (and before the start).
    reaction : int
        Samples after ``t_free`` before the first free command: 0 is the clairvoyant
        optimum (the command of the disturbance's own sample already answers it), 1 is the
        first command a feedback law could change (the disturbance shows in the sample after
        its start).
    dt, max_step : float
        Sample time and largest RK4 step [s] (the benchmark's 10 ms and 1 ms).
    """

    params: PlantParams
    external: ExternalForce
    limits: ActuatorLimits
    setpoint: float
    t_free: float
    duration: float
    v_before: float
    reaction: int = 0
    dt: float = 0.01
    max_step: float = 1e-3

    @property
    def n(self) -> int:
        """Samples of the run."""
        return int(round(self.duration / self.dt)) + 1

    @property
    def k0(self) -> int:
        """Index of the first counted sample."""
        return int(round(self.t_free / self.dt))

    @property
    def kf(self) -> int:
        """Index of the first free command."""
        return self.k0 + self.reaction

    @property
    def t(self) -> FloatArray:
        """Sample times [s], as ``evaluation.run_closed_loop`` builds them."""
        return np.arange(self.n) * self.dt

    def simulate(self, voltage: FloatArray) -> FloatArray:
        """True heights [m] at every sample under the commands ``voltage`` (one per sample;
        command k acts over ``[t_k, t_k+1)``, the last one acts on nothing)."""
        res = simulate(Plant(self.params), np.array([self.setpoint, 0.0]), self.t,
                       np.asarray(voltage[:-1], dtype=float), self.external,
                       substeps=substeps_for(self.dt, self.max_step))
        return np.asarray(res.x[0]), np.asarray(res.x[1])

    def iae(self, height: FloatArray) -> float:
        """``sum |h_k - r| dt`` over ``t_k >= t_free`` [m s] (the benchmark's IAE)."""
        after = self.t >= self.t_free
        return float(np.sum(np.abs(height[after] - self.setpoint)) * self.dt)

    def feasible(self, voltage: FloatArray) -> FloatArray:
        """``voltage`` [V] with the commands before ``kf`` at ``v_before`` and every later one
        moved into the voltage range and within one slew step of the previous one."""
        lim, v = self.limits, np.array(voltage, dtype=float)
        v = np.pad(v[:self.n], (0, max(0, self.n - v.size)), mode="edge")
        v[:self.kf] = self.v_before
        d = lim.slew_rate * self.dt
        prev = self.v_before
        for k in range(self.kf, self.n):
            v[k] = min(max(v[k], prev - d, lim.v_min), prev + d, lim.v_max)
            prev = v[k]
        return v


@dataclass
class OptimumResult:
    """The optimiser's answer.

    Attributes
    ----------
    voltage : ndarray, shape (n,)
        Optimal command per sample [V].
    iae : float
        Its IAE on the optimiser's simulation [m s].
    start : str
        Which starting sequence was best; ``start_iae`` its IAE [m s].
    start_iae : float
    iterations : int
        Linear programs solved.
    seconds : float
        Wall time of the solve [s].
    """

    voltage: FloatArray
    iae: float
    start: str
    start_iae: float
    iterations: int
    seconds: float


class Replay:
    """A voltage sequence played back as a law (``run_closed_loop``'s callable form): it
    ignores the estimate and sends command k at sample k."""

    def __init__(self, voltage: FloatArray, setpoint: float) -> None:
        self.voltage = float(voltage[0])  # in effect before the first command
        self.setpoint = float(setpoint)
        self._commands = np.asarray(voltage, dtype=float)
        self._k = 0

    def __call__(self, estimate: FloatArray) -> float:
        v = self._commands[min(self._k, self._commands.size - 1)]
        self._k += 1
        return float(v)


def _jacobians(p: OptimumProblem, h: FloatArray, w: FloatArray,
               v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``A_k`` (shape (m, 2, 2)) and ``B_k`` (shape (m, 2)) of the step maps
    ``x_{k+1} = F_k(x_k, V_k)`` for the free steps ``k = kf .. n-2``, by central differences
    (the voltage's one-sided at its limits), all steps at once on numpy arrays."""
    ks = np.arange(p.kf, p.n - 1)
    dh, dw, dv = _FD
    lim = p.limits
    vp, vm = np.minimum(v[ks] + dv, lim.v_max), np.maximum(v[ks] - dv, lim.v_min)
    zeros = np.zeros(ks.size)
    hs = h[ks] + np.array([[dh], [-dh], [0], [0], [0], [0]]) + zeros
    ws = w[ks] + np.array([[0], [0], [dw], [-dw], [0], [0]]) + zeros
    vs = np.vstack([v[ks]] * 4 + [vp, vm])
    t = p.t
    f_held = p.external.sample(t[ks])
    plant = Plant(p.params)
    sub = substeps_for(p.dt, p.max_step)
    h1, w1, _ = integrate_step(plant.accel, hs, ws, vs, f_held, 0.0, p.dt, sub)
    for j, k in enumerate(ks):
        if p.external.edges(float(t[k]), float(t[k + 1])):  # a push starts or ends inside
            h1[:, j], w1[:, j], _ = integrate_step(plant.accel, hs[:, j], ws[:, j], vs[:, j],
                                                   p.external, float(t[k]), float(t[k + 1]),
                                                   sub)
    x1 = np.stack([h1, w1])  # (2, 6, m)
    A = np.stack([(x1[:, 0] - x1[:, 1]) / (2 * dh), (x1[:, 2] - x1[:, 3]) / (2 * dw)], axis=-1)
    B = (x1[:, 4] - x1[:, 5]) / (vp - vm)
    return np.moveaxis(A, 1, 0), B.T


def _lp_step(p: OptimumProblem, h: FloatArray, v: FloatArray, A: FloatArray, B: FloatArray,
             rho: float) -> tuple[FloatArray, float] | None:
    """The trust-region linear program: voltage changes ``dV`` [V] of the free commands and
    the IAE [m s] it predicts on the linearised plant; None when HiGHS does not solve it
    within ``_LP_SECONDS``.

    Variables ``[dV_0..m-1, dh_1..m, dw_1..m, s_1..m]`` (command ``kf + i``; the state and
    the slack ``s_i >= |h + dh - r|`` of sample ``kf + i``; states and slacks in mm, mm/s),
    dynamics ``dx_i = A dx_{i-1} + B dV_{i-1}`` with
    ``dx_0 = 0`` as equalities.
    """
    m = A.shape[0]
    eye = sp.identity(m, format="csr")
    sub = sp.eye(m, k=-1, format="csr")
    # dynamics rows: dh_i - A00 dh_{i-1} - A01 dw_{i-1} - B0 dV_{i-1} = 0 (likewise dw)
    a = [sp.diags(A[1:, r, c], -1, shape=(m, m)) for r in (0, 1) for c in (0, 1)]
    zero = sp.csr_matrix((m, m))
    a_eq = sp.bmat([[-sp.diags(_MM * B[:, 0]), eye - a[0], -a[1], zero],
                    [-sp.diags(_MM * B[:, 1]), -a[2], eye - a[3], zero]], format="csr")
    e = _MM * (h[p.kf + 1:] - p.setpoint)
    d = p.limits.slew_rate * p.dt
    free = v[p.kf:p.n - 1]
    prev = np.concatenate([[p.v_before], free[:-1]])
    diff = eye - sub
    a_ub = sp.bmat([[None, eye, None, -eye], [None, -eye, None, -eye],
                    [diff, None, zero, None], [-diff, None, None, zero]], format="csr")
    b_ub = np.concatenate([-e, e, d - (free - prev), d + (free - prev)])
    lim = p.limits
    bounds = ([(max(-rho, lim.v_min - x), min(rho, lim.v_max - x)) for x in free]
              + [(None, None)] * (2 * m) + [(0.0, None)] * m)
    cost = np.concatenate([np.zeros(3 * m), np.full(m, p.dt)])
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=np.zeros(2 * m), bounds=bounds,
                  method="highs", options={"time_limit": _LP_SECONDS})
    if res.status != 0:
        return None
    fixed = np.sum(np.abs(h[p.k0:p.kf + 1] - p.setpoint)) * p.dt  # samples no command moves
    return res.x[:m], float(res.fun) / _MM + float(fixed)


def solve_optimum(p: OptimumProblem, starts: Mapping[str, FloatArray], *,
                  rho: float = 2.0, max_iter: int = 80, rtol: float = 1e-4,
                  stall: int = 8, max_seconds: float = 60.0) -> OptimumResult:
    """The IAE-optimal commands of `p`, from the best of `starts` (each made feasible).

    Parameters
    ----------
    p : OptimumProblem
    starts : mapping of name to ndarray
        Voltage sequences [V] to start from (one command per sample).
    rho : float
        Initial trust region [V] on each command's change.
    max_iter : int
        Linear programs at most.
    rtol, stall : float, int
        Stop once `stall` linear programs in a row lowered the IAE by less than `rtol` of it
        together (or ``rho`` falls below 1 uV, or the linear model predicts no gain).
    max_seconds : float
        [s] wall time after which no further linear program is started.
    """
    t0 = time.perf_counter()
    if not starts:
        raise ValueError("solve_optimum needs at least one start sequence")
    scored = {}
    for name, seq in starts.items():
        v = p.feasible(seq)
        scored[name] = (p.iae(p.simulate(v)[0]), v)
    start = min(scored, key=lambda k: scored[k][0])
    cost, v = scored[start]
    h, w = p.simulate(v)
    A, B = _jacobians(p, h, w, v)
    it = 0
    history = [cost]
    while it < max_iter and rho > 1e-6 and time.perf_counter() - t0 < max_seconds:
        if len(history) > stall and history[-stall - 1] - cost < rtol * cost:
            break
        it += 1
        step = _lp_step(p, h, v, A, B, rho)
        if step is None:  # not solved in time: a smaller trust region is an easier LP
            rho *= 0.3
            history.append(cost)
            continue
        dv, predicted = step
        gain = cost - predicted
        if gain <= 1e-12:
            break
        trial = p.feasible(np.concatenate([v[:p.kf], v[p.kf:-1] + dv, v[-1:]]))
        trial[-1] = trial[-2]
        h_t, w_t = p.simulate(trial)
        new = p.iae(h_t)
        ratio = (cost - new) / gain if gain > 0 else -1.0
        if new < cost:
            v, h, w, cost = trial, h_t, w_t, new
            A, B = _jacobians(p, h, w, v)
            if ratio > 0.75 and np.max(np.abs(dv)) > 0.9 * rho:
                rho *= 2.0
            elif ratio < 0.25:
                rho *= 0.5
        else:
            rho *= 0.3
        history.append(cost)
    v[-1] = v[-2]
    return OptimumResult(voltage=v, iae=cost, start=start, start_iae=scored[start][0],
                         iterations=it, seconds=time.perf_counter() - t0)


def pick_cases(kinds: list[str], size: list[float], n: int) -> list[int]:
    """``n`` case indices spread over the kinds and, within a kind, over the disturbance's
    size: the kinds in turn (first-seen order), each kind's share taken at the midpoints of
    equal quantile bins of ``size`` (two of a kind: its 25 % and 75 % sizes). Deterministic."""
    order = list(dict.fromkeys(kinds))
    share = [n // len(order) + (i < n % len(order)) for i in range(len(order))]
    picked = []
    for kind, m in zip(order, share, strict=True):
        idx = sorted((i for i, k in enumerate(kinds) if k == kind), key=lambda i: size[i])
        m = min(m, len(idx))
        picked += [idx[min(len(idx) - 1, int(math.floor((j + 0.5) * len(idx) / m)))]
                   for j in range(m)]
    return sorted(picked)


@dataclass
class CaseOptimum:
    """The optimum of one benchmark case and its check.

    Attributes
    ----------
    label, kind : str
        The case (``compare_controllers.Case.label`` and ``kind``).
    result : OptimumResult
    resimulated : float
        IAE [m s] of ``result.voltage`` played back on the benchmark's own closed-loop path
        (``evaluation.run_closed_loop``, the benchmark's metrics).
    """

    label: str
    kind: str
    result: OptimumResult
    resimulated: float


def _ratio(value: float, optimum: float) -> str:
    """``value / optimum`` as text; ``>1e3`` where the optimum is (nearly) zero."""
    return f"{value / optimum:.2f}" if value < 1e3 * optimum else ">1e3"


def print_optimum(optima: list[CaseOptimum]) -> None:
    """The optimum per case (IAE, start, linear programs, time) in markdown."""
    print("| case | optimum IAE [mm s] | re-simulated [mm s] | best start (its IAE) | LPs | "
          "time [s] |")
    print("|---|---|---|---|---|---|")
    for o in optima:
        r = o.result
        print(f"| {o.label} | {r.iae * 1e3:.3f} | {o.resimulated * 1e3:.3f} | {r.start} "
              f"({r.start_iae * 1e3:.3f}) | {r.iterations} | {r.seconds:.1f} |")
    total = sum(o.result.seconds for o in optima)
    print(f"\noptimum: {len(optima)} cases solved in {total:.1f} s "
          f"({total / max(1, len(optima)):.1f} s a case)")


def print_ratios(title: str, optima: list[CaseOptimum],
                 law_iae: Mapping[str, list[float]], reference: str = "pid",
                 target: tuple[str, float] = ("mpc", 1.5), goal: float = 0.75) -> None:
    """Every law's IAE as a ratio to the optimum's (re-simulated) IAE, per case and per kind
    of case (ratios of the sums), in markdown; then PASS/MISS for "`target` law within
    `target[1]` x the optimum" and what share of the `reference` law's IAE the optimum
    leaves (below `goal` x the reference, a law could reach a `goal` x target at all).

    `law_iae` holds each law's IAE [m s] on the same cases, in the same order.
    """
    names = list(law_iae)
    print(f"\n{title}\n")
    print("| case | optimum [mm s] | " + " | ".join(f"{n} [mm s] (x opt)" for n in names)
          + " |")
    print("|---" * (2 + len(names)) + "|")
    for i, o in enumerate(optima):
        cells = [f"{law_iae[n][i] * 1e3:.3f} ({_ratio(law_iae[n][i], o.resimulated)})"
                 for n in names]
        print(f"| {o.label} | {o.resimulated * 1e3:.3f} | " + " | ".join(cells) + " |")
    print("\n| kind | cases | optimum sum [mm s] | " + " | ".join(f"{n} / opt" for n in names)
          + f" | optimum / {reference} |")
    print("|---" * (4 + len(names)) + "|")
    kinds = list(dict.fromkeys(o.kind for o in optima)) + ["all"]
    for kind in kinds:
        idx = [i for i, o in enumerate(optima) if kind in ("all", o.kind)]
        opt = sum(optima[i].resimulated for i in idx)
        sums = {n: sum(law_iae[n][i] for i in idx) for n in names}
        share = f"{opt / sums[reference]:.3f}" if reference in sums else "-"
        print(f"| {kind} | {len(idx)} | {opt * 1e3:.3f} | "
              + " | ".join(_ratio(sums[n], opt) for n in names) + f" | {share} |")
    opt = sum(o.resimulated for o in optima)
    name, bound = target
    if name in law_iae:
        value = sum(law_iae[name]) / opt
        print(f"\n  {'PASS' if value <= bound else 'MISS'}  {name.upper()} IAE within "
              f"{bound} x the optimum's: {value:.2f} x")
    if reference in law_iae:
        share = opt / sum(law_iae[reference])
        verdict = ("within the limit" if share <= goal
                   else "beyond the limit found (unreachable unless a better optimum exists)")
        print(f"  the optimum's IAE is {share:.3f} x {reference.upper()}'s: a {goal} x "
              f"{reference.upper()} target is {verdict} on these cases (a law removes at most "
              f"{100 * (1 - share):.0f} % of {reference.upper()}'s IAE here, as far as the "
              f"optimiser found)")
