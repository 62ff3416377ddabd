r"""Model predictive control on the lifted model: one small convex QP per step (OSQP).

The plant is the LQR's augmented one (`evie_controller.plant.augmented`): state
``s = [xi - xi*; u_prev - u*; z]`` in deviations from the reference's equilibrium, input the
thrust deviation ``v`` the command asks for. Over a horizon of N steps the law minimises the
LQR's own stage cost and, as terminal cost, the LQR's Riccati solution P,

.. math:: J = \sum_{k=0}^{N-1} \left(s_k^T Q s_k + 2 s_k^T N_c v_k + R v_k^2\right)
          + s_N^T P s_N + \rho\,\epsilon^2,

so that without active constraints the plan's first move is the LQR's (the Korda-Mezić
Koopman MPC on this project's lifted model). The constraints are those the pump and the film
impose, as constraints rather than clamps after the fact:

- thrust ``k_T v_min^2 <= u* + v_k <= k_T v_max^2`` (the decision variable is the thrust; the
  voltage ``sqrt(T / k_T)`` follows exactly);
- the slew: the first move within the thrusts the voltage can reach in one step,
  ``k_T (V_prev -+ slew dt)^2``; the later ones by at most ``k_T (2 v_max d + d^2)`` a step
  (``d = slew dt``, the largest thrust change a step can make);
- the stand-off, soft (slack ``epsilon >= 0`` weighted by ``rho``): every predicted height
  ``h_k = r + c^T s_k`` between ``contact_margin`` and ``height_max``.

The condensed QP (``s = Phi s_0 + Gamma V``) has constant Hessian and constraint matrix, built
once per design; each step updates the linear term and the bounds and warm-starts from the
previous plan shifted by one step. The solver's settings are deterministic (a fixed rho
update interval, ``max_iter`` instead of a time limit: OSQP's own adaptive interval and time
limit depend on the wall clock), so a run is the same in the stack and in ``simulate``.

A solve that fails or runs past ``time_budget`` never leaves the pump without a command: the
previous plan's next move, if it is within this step's bounds, else the LQR's answer (both
counted). OSQP was chosen by ``benchmarks/bench_mpc.py``: on this problem DAQP and quadprog
are faster (a median 7 and 16 us against 54 us) but failed 28 of one closed loop's 601 QPs;
OSQP left 1 unsolved within max_iter (p99 0.81 ms, within the 4 ms budget).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .actuator import ActuatorLimits, SetpointRange
from .errors import DesignError
from .law import ControlLaw
from .lqr import LqrDesign, LqrLaw, cost_matrices
from .plant import augmented

__all__ = ["MpcSettings", "MpcProblem", "MpcLaw", "FALLBACKS"]

FloatArray = NDArray[np.float64]
#: How a step's thrust was chosen: the QP, the previous plan shifted, or the LQR.
FALLBACKS = ("solved", "shifted", "lqr")


@dataclass(frozen=True)
class MpcSettings:
    """The MPC's parameters (the controller's ``mpc.*``).

    Attributes
    ----------
    horizon : int
        Steps N of the plan.
    contact_margin : float
        [m] lowest predicted height (soft).
    height_max : float
        [m] highest predicted height (soft). 50 mm by default: a bound at the unstable
        equilibrium (about 8 mm) is one the model cannot keep after a push away (it predicts
        heights it never saw), and it cost IAE (5.48 against 5.27 mm s) and one dip below
        the contact margin on compare_controllers' dictionary-model cases.
    soft_weight : float
        [1/m^2] rho on the squared stand-off violation.
    time_budget : float
        [s] wall time a solve may take before the fallback is used.
    max_iter : int
        OSQP iterations a solve may take.
    q_height, q_integral : float
        The MPC's own weights on the height error [1/m^2] and its integral [1/(m s)^2]
        (the other weights are the LQR's): 10 and 100 times the LQR's, which its constraints
        make affordable. On compare_controllers' 30 dictionary-model cases q_integral 1e13
        against 1e12 took the IAE from 0.95x to 0.87x the PID's (0.97x from 1.00x on the
        user-style second model, with 2 dips below the contact margin instead of 4); 3e13
        made the settling p90 3.4 s against the PID's 1.8 s.
    measured_disturbance : bool
        Take the estimate's known external force (``GroundEffectEstimate.external_force``,
        when the observer has an external force input) as a measured disturbance: it is
        taken off the state's feedthrough and predicted over the horizon through the
        model's external-force column.
    disturbance_decay : float
        How the known force is assumed to go on: ``dd_k = decay^k dd`` (1 holds it over
        the horizon, 0 takes it for the sample's step only).
    """

    horizon: int = 20
    contact_margin: float = 0.5e-3
    height_max: float = 5.0e-2
    soft_weight: float = 1.0e12
    time_budget: float = 0.004
    max_iter: int = 1000
    q_height: float = 1.0e9
    q_integral: float = 1.0e13
    measured_disturbance: bool = True
    disturbance_decay: float = 0.8

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 500:
            raise DesignError(f"mpc horizon must be in [1, 500], got {self.horizon}")
        if not 0.0 <= self.contact_margin < self.height_max:
            raise DesignError(f"mpc needs 0 <= contact_margin < height_max, got "
                              f"{self.contact_margin} and {self.height_max}")
        if not 0.0 <= self.disturbance_decay <= 1.0:
            raise DesignError(f"mpc disturbance_decay must be in [0, 1], got "
                              f"{self.disturbance_decay}")
        if not (self.soft_weight > 0.0 and self.time_budget > 0.0 and self.max_iter >= 1):
            raise DesignError("mpc soft_weight, time_budget and max_iter must be > 0")


class MpcProblem:
    """The condensed QP of a design over the horizon (matrices built once), and its solver.

    Variables ``x = [v_0 .. v_{N-1}, epsilon]``; ``solve(s0, r, u_star, bounds)`` returns the
    plan ``v`` or None when the solver did not finish (status, iterations or time).
    """

    def __init__(self, design: LqrDesign, limits: ActuatorLimits, settings: MpcSettings
                 ) -> None:
        import osqp
        from scipy import sparse

        plant, N = design.plant, settings.horizon
        Aa, Ba = augmented(plant, design.delay)
        Q, R, Nc = cost_matrices(plant, design.weights, design.delay)
        m = Aa.shape[0]
        Phi = np.zeros(((N + 1) * m, m))
        Gam = np.zeros(((N + 1) * m, N))
        Phi[:m] = np.eye(m)
        for k in range(N):
            Phi[(k + 1) * m:(k + 2) * m] = Aa @ Phi[k * m:(k + 1) * m]
            Gam[(k + 1) * m:(k + 2) * m] = Aa @ Gam[k * m:(k + 1) * m]
            Gam[(k + 1) * m:(k + 2) * m, k] += Ba[:, 0]
        Qb = np.kron(np.eye(N + 1), Q)
        Qb[N * m:, N * m:] = design.S
        Nb = np.zeros(((N + 1) * m, N))
        for k in range(N):
            Nb[k * m:(k + 1) * m, k] = Nc[:, 0]
        H = Gam.T @ Qb @ Gam + Gam.T @ Nb + Nb.T @ Gam + float(R[0, 0]) * np.eye(N)
        self._F = (Gam.T @ Qb + Nb.T) @ Phi  # linear term = 2 F s0
        psi, d_path = _disturbance_response(Aa, plant, N, settings.disturbance_decay)
        self._F_d = (Gam.T @ Qb + Nb.T) @ psi  # linear term of a known disturbance, 2 F_d dd
        # Height of every predicted sample: h_k - r = c^T s_k (s's h row and the feedthrough
        # of the previous command).
        c = np.zeros(m)
        c[0] = 1.0
        if design.delay:
            c[plant.n] = plant.D[0]
        C = np.zeros((N, (N + 1) * m))  # rows for s_1 .. s_N
        for k in range(1, N + 1):
            C[k - 1, k * m:(k + 1) * m] = c
        self._Ch_phi, self._Ch_gam = C @ Phi, C @ Gam
        self._Ch_d = C @ psi + plant.Dd[0] * d_path[1:]  # heights' response to dd
        self.n_var = N + 1
        P = np.zeros((N + 1, N + 1))
        P[:N, :N] = H
        P[N, N] = settings.soft_weight
        rate = np.zeros((N - 1, N + 1))
        for k in range(N - 1):
            rate[k, k], rate[k, k + 1] = -1.0, 1.0
        height = np.hstack([self._Ch_gam, np.ones((N, 1))])  # h + eps >= lo
        height_hi = np.hstack([self._Ch_gam, -np.ones((N, 1))])  # h - eps <= hi
        A = np.vstack([np.eye(N + 1), rate, height, height_hi])
        self._rows = (N + 1, N - 1, N, N)
        self.settings, self.limits, self.N = settings, limits, N
        d = limits.slew_rate * plant.dt
        self._rate = limits.k_thrust * (2.0 * limits.v_max * d + d * d)
        #: The QP ``min x^T hessian x / 2 + q^T x, lo <= constraints x <= hi`` (dense).
        self.hessian, self.constraints = 2.0 * P, A
        self._solver = osqp.OSQP()
        self._solver.setup(P=sparse.csc_matrix(2.0 * np.triu(P)), q=np.zeros(N + 1),
                           A=sparse.csc_matrix(A), l=-np.inf * np.ones(A.shape[0]),
                           u=np.inf * np.ones(A.shape[0]), verbose=False, warm_starting=True,
                           max_iter=settings.max_iter, eps_abs=1e-6, eps_rel=1e-6,
                           polishing=False, adaptive_rho_interval=25)

    def bounds(self, s0: FloatArray, r: float, u_star: float, first: tuple[float, float],
               dd: float = 0.0) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds of ``A x`` for a step (``first``: the first move's thrust
        interval, from the slew; ``dd``: the known external force's deviation [N])."""
        N, lim, st = self.N, self.limits, self.settings
        lo_v = np.full(N + 1, lim.thrust_min - u_star)
        hi_v = np.full(N + 1, lim.thrust_max - u_star)
        lo_v[0], hi_v[0] = first[0] - u_star, first[1] - u_star
        lo_v[N], hi_v[N] = 0.0, np.inf
        h_free = self._Ch_phi @ s0 + self._Ch_d * dd
        lo = np.concatenate([lo_v, np.full(N - 1, -self._rate), st.contact_margin - r - h_free,
                             np.full(N, -np.inf)])
        hi = np.concatenate([hi_v, np.full(N - 1, self._rate), np.full(N, np.inf),
                             st.height_max - r - h_free])
        return lo, hi

    def linear_term(self, s0: FloatArray, dd: float = 0.0) -> FloatArray:
        """``q`` of the QP ``min x^T hessian x / 2 + q^T x`` for the state ``s0`` and the
        known disturbance deviation ``dd``: ``2 (F s0 + F_d dd)`` on the moves, 0 on the
        slack."""
        q = np.zeros(self.n_var)
        q[:self.N] = 2.0 * (self._F @ s0 + self._F_d * dd)
        return q

    def solve(self, s0: FloatArray, lo: FloatArray, hi: FloatArray,
              warm: FloatArray | None, dd: float = 0.0) -> FloatArray | None:
        """The plan ``v`` for the state ``s0`` (and known disturbance deviation ``dd``)
        within ``lo <= A x <= hi``, or None."""
        self._solver.update(q=self.linear_term(s0, dd), l=lo, u=hi)
        if warm is not None:
            self._solver.warm_start(x=warm)
        t0 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        late = time.perf_counter() - t0 > self.settings.time_budget
        if res.info.status_val != 1 or late or not np.all(np.isfinite(res.x)):
            return None
        return np.asarray(res.x, dtype=float)


def _disturbance_response(Aa: FloatArray, plant: Any, N: int, decay: float
                          ) -> tuple[FloatArray, FloatArray]:
    r"""The predicted states' response to a known external force deviation ``dd`` of the
    sample's step, assumed to go on as ``dd_k = decay^k dd``.

    ``s_{k+1} = A_a s_k + B_a v_k + E dd_k`` with ``E = [B_d; 0; dt D_{d,h}]`` (the model's
    external-force column, nothing on the previous command, its feedthrough on the height
    the integrator sums). Returns ``psi``, shape ``((N+1) m,)``, the stacked ``s_0 .. s_N``
    of ``dd = 1``, and the path ``decay^k``, ``k = 0 .. N``.
    """
    m, n = Aa.shape[0], plant.n
    E = np.zeros(m)
    E[:n] = plant.Bd
    E[m - 1] = plant.dt * plant.Dd[0]
    path = decay ** np.arange(N + 1, dtype=float)
    psi = np.zeros((N + 1) * m)
    for k in range(N):
        psi[(k + 1) * m:(k + 2) * m] = Aa @ psi[k * m:(k + 1) * m] + E * path[k]
    return psi, path


class MpcLaw(LqrLaw):
    """The MPC law: an `LqrLaw` (same state, reference, integrator and anti-windup) whose
    request is the first move of the QP's plan (see the module docstring)."""

    mode = "mpc"
    affine_in_integrator = False

    def __init__(self, design: LqrDesign, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, settings: MpcSettings | None = None,
                 voltage: float | None = None, setpoint_rate: float = math.inf) -> None:
        super().__init__(design, limits, setpoints, setpoint, voltage, setpoint_rate)
        self.settings = settings or MpcSettings()
        self.problem = MpcProblem(design, limits, self.settings)
        self.counts = dict.fromkeys((*FALLBACKS, "measured"), 0)
        self._moves: FloatArray | None = None  # the plan's moves not yet taken
        self._limit = ""  # the bound the plan's first move rests on, for the anti-windup

    def _request(self, X: FloatArray) -> tuple[float, float]:
        lqr_u, integral_effect = super()._request(X)
        u_prev = self.thrust
        r = self._reference
        xi_s, u_s = self.reference_equilibrium()
        dd = self._disturbance_deviation()
        xi = self.plant.xi(X, u_prev) - self.plant.Dd * dd  # the known force's feedthrough
        s0 = np.concatenate([xi - xi_s, [u_prev - u_s, self.z]])
        lim = self.limits
        d = lim.slew_rate * self.plant.dt
        v_prev = self.actuator.voltage
        first = (lim.thrust(max(lim.v_min, v_prev - d)), lim.thrust(min(lim.v_max, v_prev + d)))
        lo, hi = self.problem.bounds(s0, r, u_s, first, dd)
        N = self.problem.N
        warm = None if self._moves is None else np.append(
            np.pad(self._moves, (0, N - len(self._moves)), mode="edge"), 0.0)
        plan = self.problem.solve(s0, lo, hi, warm, dd)
        if plan is None:
            self._limit = ""
            return self._fallback(lo, hi, u_s, lqr_u), integral_effect
        self._moves = plan[:N]
        self.counts["solved"] += 1
        # on the bounds where the solver's tolerance (1e-6) put it a hair outside
        move = float(np.clip(plan[0], lo[0], hi[0]))
        tol = 1e-6 * max(1.0, lim.thrust_max)
        self._limit = ("v_max" if move >= hi[0] - tol and lqr_u > u_s + move else
                       "v_min" if move <= lo[0] + tol and lqr_u < u_s + move else "")
        return u_s + move, integral_effect

    def _planned_limit(self) -> str:
        return self._limit

    def continue_from(self, other: ControlLaw) -> None:
        """As `ControlLaw.continue_from`, and the counts go on from a previous MPC's (a
        parameter change rebuilds the law: /diagnostics keeps counting the run's solves)."""
        super().continue_from(other)
        for how, n in getattr(other, "counts", {}).items():
            if how in self.counts:
                self.counts[how] += n

    def _disturbance_deviation(self) -> float:
        """The known external force's deviation from the model's operating point [N]; 0
        (the model's own assumption) when it is not known or not used."""
        d = self.disturbance
        if not (self.settings.measured_disturbance and math.isfinite(d)):
            return 0.0
        self.counts["measured"] += 1
        return d - self.plant.d0

    def _fallback(self, lo: FloatArray, hi: FloatArray, u_s: float, lqr_u: float) -> float:
        """The previous plan's next move if it has one that this step's bounds allow, else
        the LQR's."""
        moves = self._moves
        if moves is not None and len(moves) > 1 and lo[0] <= moves[1] <= hi[0]:
            self._moves = moves[1:]
            self.counts["shifted"] += 1
            return u_s + float(moves[1])
        self._moves = None
        self.counts["lqr"] += 1
        return lqr_u
