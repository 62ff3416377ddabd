"""Discrete LQR servo with integral action on the lifted ground-effect model: its weights,
the cost they make on the augmented plant, the design (python-control) and the law."""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np
from numpy.typing import NDArray

from .actuator import ActuatorLimits, SetpointRange
from .errors import DesignError
from .law import ControlLaw
from .plant import LiftedPlant, augmented, check_closed_loop

__all__ = [
    "LqrWeights",
    "LqrDesign",
    "cost_matrices",
    "design_lqr",
    "LqrLaw",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LqrWeights:
    r"""LQR weights in the lifted output coordinates (Bryson: 1 / largest acceptable value^2).

    Cost per sample, in deviations from the setpoint equilibrium,

    .. math:: J = \sum_k q_h\,dh^2 + q_w\,dw^2 + q_g\,dF_g^2 + q_d\,dF_d^2
              + q_z\,z^2 + r\,du^2 + r_d\,(u_k - u_{k-1})^2,
              \qquad z(k+1) = z(k) + dt\,(h(k) - h^*).

    Attributes
    ----------
    height : float
        q_h [1/m^2]; 1e8 weighs a 0.1 mm error as one unit.
    velocity : float
        q_w [s^2/m^2]; 0 by default: velocity is not an objective, and weighting it buys
        damping with the observer's velocity noise (measured on the stack's plant: the
        height noise rose from 0.030 to 0.05 mm for q_w = 1e8).
    ground_force, drag_force : float
        q_g, q_d [1/N^2]; 0 by default (the forces are states, not objectives).
    integral : float
        q_z [1/(m s)^2] on the integrated height error z [m s]; 1e11.
    thrust : float
        r [1/N^2] on the thrust deviation du [N]; 2e5 (about 2 mN per unit). Together with
        q_h and q_z this was chosen on the stack's plant (W_net 0.315 N, 3 mm, sensor noise
        0.05 mm / 2 mm/s) as the best trade between push recovery and noise: lower r
        recovers faster but passes more sensor noise to the pump and the height.
    thrust_rate : float
        r_d [1/N^2] on the change of thrust per sample [N]; 0 by default (on the stack's
        plant it slowed recovery without lowering the noise).
    """

    height: float = 1.0e8
    velocity: float = 0.0
    ground_force: float = 0.0
    drag_force: float = 0.0
    integral: float = 1.0e11
    thrust: float = 2.0e5
    thrust_rate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("height", "velocity", "ground_force", "drag_force", "integral", "thrust",
                     "thrust_rate"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise DesignError(f"LQR weight {name} must be finite and >= 0, got {value}")
        if self.thrust <= 0.0:
            raise DesignError(f"LQR weight thrust must be > 0, got {self.thrust}")
        if self.integral <= 0.0:
            raise DesignError("LQR weight integral must be > 0 (integral action is required)")

    @property
    def q_matrix(self) -> FloatArray:
        """Diagonal weight on ``[h, w, Fg, Fd]``."""
        return np.diag([self.height, self.velocity, self.ground_force, self.drag_force])


@dataclass(frozen=True)
class LqrDesign:
    r"""A stabilising LQR servo with integral action on the height error.

    Law, in deviations from the setpoint equilibrium ``(xi*, u*)`` (see `augmented` for the
    state ``s``): ``u_cmd = u* - K s``.

    Attributes
    ----------
    plant : LiftedPlant
        The model the design is for.
    weights : LqrWeights
        Weights used.
    delay : int
        Input delay of the design (see `augmented`).
    K : ndarray, shape (n + 2,)
        Gain on ``s = [xi; p; z]`` [N per unit of each state; N/(m s) on z].
    eigenvalues : ndarray, shape (n + 2,)
        Closed-loop eigenvalues of the augmented system (all inside the unit circle).
    S : ndarray
        Riccati solution (from python-control).
    """

    plant: LiftedPlant
    weights: LqrWeights
    delay: int
    K: FloatArray
    eigenvalues: NDArray[np.complex128]
    S: FloatArray

    @property
    def k_state(self) -> FloatArray:
        """Gain on ``xi - xi*`` [N per unit of each lifted state]."""
        return self.K[:self.plant.n]

    @property
    def k_previous(self) -> float:
        """Gain on the previous command ``u_prev - u*`` [-]."""
        return float(self.K[self.plant.n])

    @property
    def k_integral(self) -> float:
        """Integral gain [N/(m s)]."""
        return float(self.K[-1])

    @property
    def spectral_radius(self) -> float:
        """Largest closed-loop eigenvalue modulus (< 1)."""
        return float(np.max(np.abs(self.eigenvalues)))


def cost_matrices(plant: LiftedPlant, weights: LqrWeights, delay: int
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(Q, R, N) on ``(s, v)`` equal to the cost on the lifted output, z, level and rate."""
    n = plant.n
    Qx = np.zeros((n, n))  # weights on the outputs; none on observables (a whole lifted plant)
    Qx[:4, :4] = weights.q_matrix
    M = np.zeros((n, n + 2))  # lifted output deviation dX = M s (+ D v without delay)
    M[:, :n] = np.eye(n)
    N = np.zeros((n + 2, 1))
    R = np.array([[weights.thrust + weights.thrust_rate]])
    if delay:
        M[:, n] = plant.D
    else:
        N[:, 0] = M.T @ Qx @ plant.D
        R = R + plant.D @ Qx @ plant.D
    Q = M.T @ Qx @ M
    Q[n + 1, n + 1] += weights.integral
    # rate term r_d (v - p)^2 = r_d v^2 - 2 r_d p v + r_d p^2
    Q[n, n] += weights.thrust_rate
    N[n, 0] -= weights.thrust_rate
    return Q, R, N


def design_lqr(plant: LiftedPlant, weights: LqrWeights | None = None, delay: int = 1,
               max_radius: float = 1.0 - 1e-9) -> LqrDesign:
    r"""Design the LQR servo with ``control.dlqr`` on the augmented plant.

    The weights act on the lifted output ``dX = xi + D du`` (``du`` the model input of the
    sample), on z, on the command and on its rate, so the design is exactly LQR on the
    lifted coordinates, feedthrough included: with ``delay = 1``, ``dX = [I, D, 0] s``
    gives ``Q_s = M' Q M``; with ``delay = 0`` the feedthrough of the command itself becomes
    ``dlqr``'s cross term ``N = M' Q D`` and ``R + D' Q D``; the rate term
    ``r_d (v - p)^2`` adds ``r_d`` to ``Q_pp`` and ``R`` and ``-r_d`` to ``N_p``.

    Parameters
    ----------
    plant : LiftedPlant
        Thrust channel of the lifted model.
    weights : LqrWeights, optional
        Defaults to ``LqrWeights()``.
    delay : {1, 0}
        Which model input the command is (see `augmented`).
    max_radius : float
        Largest accepted closed-loop eigenvalue modulus.

    Raises
    ------
    DesignError
        python-control cannot solve the Riccati equation (not stabilisable / detectable).
    UnstableDesignError
        A closed-loop eigenvalue has modulus >= `max_radius`; the eigenvalues are listed.
    """
    weights = weights or LqrWeights()
    Aa, Ba = augmented(plant, delay)
    Q, R, N = cost_matrices(plant, weights, delay)
    try:
        K, S, E = control.dlqr(Aa, Ba, Q, R, N)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise DesignError(f"LQR design failed (augmented plant not stabilisable?): {exc}") from exc
    K = np.asarray(K, dtype=float).reshape(-1)
    # Eigenvalues recomputed from the gain actually used, not only trusted from dare.
    eig = check_closed_loop(plant, K, delay, max_radius)
    return LqrDesign(plant=plant, weights=weights, delay=delay, K=K, eigenvalues=eig,
                     S=np.asarray(S, dtype=float))


class LqrLaw(ControlLaw):
    r"""LQR servo ``u = u*(r) - K s`` on the design's gain.

    ``s = [xi - xi*; u_prev - u*; z]``, with ``xi = X - y0 - D (u_prev - u0)``: the observer
    forms its estimate of a sample with the latest pump command stamped before it, which is
    this law's previous output, so subtracting that feedthrough gives the latent state
    exactly (see `LiftedPlant`).
    """

    mode = "lqr"

    def __init__(self, design: LqrDesign, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, voltage: float | None = None,
                 setpoint_rate: float = math.inf) -> None:
        self.design = design
        super().__init__(design.plant, limits, setpoints, setpoint, voltage, setpoint_rate)
        # The gains, and K xi* = K xi*_a + K xi*_b r (affine in the reference), once.
        self._k = design.k_state.copy()
        self._k_prev, self._k_int = design.k_previous, design.k_integral
        self._k_xi_a, self._k_xi_b = float(self._k @ self._xi_a), float(self._k @ self._xi_b)

    def _request(self, X: FloatArray) -> tuple[float, float]:
        u_prev = self.thrust
        r = self._reference
        u_s = self._u_a + self._u_b * r
        k_dxi = float(self._k @ self.plant.xi(X, u_prev)) - self._k_xi_a - self._k_xi_b * r
        u = u_s - k_dxi - self._k_prev * (u_prev - u_s) - self._k_int * self.z
        return u, -self._k_int * (X[0] - r)
