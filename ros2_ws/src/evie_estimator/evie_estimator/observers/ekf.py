"""Extended Kalman filter on the simulator's true physics: the upper-bound baseline for Fg, Fd.

The EKF knows what the lifted observer has to learn from data: the plant of
``evie_model.plant.Plant`` (ground-force shape phi(h), drag law, contact, mass),

    dh/dt = w,    Sz dw/dt = -W_net + k_T V^2 + Fg(h, V) + Fd(h, w) + F_c(h, w) + F_ext + d,

with the state ``x = [h, w]``, or ``x = [h, w, d]`` with an unknown extra force ``d`` [N]
modelled as a random walk (so an unknown push is estimated rather than ignored). It
discretises the plant with RK4 over the model's ``dt`` (zero-order-hold inputs), linearises
the step map by finite differences, and measures ``[h, w]``. The force estimates are the
physics evaluated at the estimated state: ``Fg = Fg(h^, V)``, ``Fd = Fd(h^, w^)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import ObserverDesignError
from evie_estimator.observers.gains import HEIGHT_SIGMA, VELOCITY_SIGMA

__all__ = ["EKFConfig", "HeavePlant", "PhysicsEKF"]


class HeavePlant(Protocol):
    """What the EKF needs of a plant (``evie_model.plant.Plant`` is one; this package
    does not depend on the simulator)."""

    @property
    def sz(self) -> Any: ...

    @property
    def ground(self) -> Any: ...  # .scalar() -> fg(h, v_squared) [N]

    @property
    def drag(self) -> Any: ...  # .scalar() -> fd(h, w) [N]

    def scalar_accel(self) -> Any: ...  # acc(h, w, v_squared, f_ext) [m/s^2]

    def voltage(self, v: Any) -> Any: ...  # the voltage after the pump's limits [V]


@dataclass(frozen=True)
class EKFConfig:
    """Noise model and discretisation of the physics EKF.

    Attributes
    ----------
    height_sigma, velocity_sigma : float
        Sensor noise standard deviations [m], [m/s].
    accel_sigma : float
        Standard deviation of an unmodelled acceleration, constant over each step [m/s^2].
    disturbance : bool
        Estimate an unknown extra force ``d`` (random walk) as a third state.
    disturbance_rate : float
        Random-walk intensity of ``d`` [N/sqrt(s)]: its variance grows by
        ``disturbance_rate^2 dt`` per step.
    max_step : float
        Longest RK4 sub-step [s]; 1 ms like the simulator, which the squeeze film needs
        (its damping rate ``c0 / (hc^3 Sz)`` is about 800 1/s at contact).
    """

    height_sigma: float = HEIGHT_SIGMA
    velocity_sigma: float = VELOCITY_SIGMA
    accel_sigma: float = 0.02
    disturbance: bool = False
    disturbance_rate: float = 3.0
    max_step: float = 1e-3


class PhysicsEKF:
    """EKF of ``[h, w(, d)]`` on the true plant; estimates ``X = [h, w, Fg, Fd]``.

    Its covariance changes from sample to sample (``time_varying``), unlike the constant-gain
    observers'.

    Parameters
    ----------
    plant : HeavePlant
        The physics (e.g. ``evie_model.plant.Plant``, a single parameter set).
    dt : float
        Sample time [s].
    config : EKFConfig, optional

    Notes
    -----
    Inputs per sample are ``u[k] = [V, F_known]``, the pump voltage [V] (clipped to the
    plant's limits as the plant does) and the known external force [N] (0 when unknown) in
    effect at sample k, i.e. held over ``[t_k-1, t_k)``, the lifted model's convention. So a
    step first predicts sample k from sample k-1 with ``u[k]``, then corrects with the
    measurement, and evaluates ``Fg(h^, V[k])`` (the voltage in effect at ``t_k``, as
    ``/evie/truth`` reports it).
    """

    time_varying = True

    def __init__(self, plant: Any, dt: float, config: EKFConfig | None = None) -> None:
        cfg = config or EKFConfig()
        if not (math.isfinite(dt) and dt > 0):
            raise ObserverDesignError(f"dt must be positive, got {dt}")
        for name in (
            "height_sigma", "velocity_sigma", "accel_sigma", "disturbance_rate", "max_step"
        ):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v > 0):
                raise ObserverDesignError(f"{name} must be positive and finite, got {v}")
        self._plant = plant
        self._cfg = cfg
        self._dt = float(dt)
        self._substeps = max(1, math.ceil(self._dt / cfg.max_step - 1e-9))  # each <= max_step
        self._acc = plant.scalar_accel()
        self._fg = plant.ground.scalar()
        self._fd = plant.drag.scalar()
        self._isz = 1.0 / float(plant.sz)
        self._n = 3 if cfg.disturbance else 2
        n = self._n
        # Piecewise-constant acceleration noise, and the random walk of d.
        h = dt
        Q = np.zeros((n, n))
        Q[:2, :2] = cfg.accel_sigma**2 * np.array([[h**4 / 4, h**3 / 2], [h**3 / 2, h**2]])
        if cfg.disturbance:
            Q[2, 2] = cfg.disturbance_rate**2 * h
        self._Q = Q
        self._R = np.diag([cfg.height_sigma**2, cfg.velocity_sigma**2])
        self._H = np.eye(2, n)
        self._eps = np.array([1e-7, 1e-6, 1e-4])[:n]
        self._nu = np.zeros(2)
        self._Sinv = np.linalg.inv(self._R)
        self.reset((2e-3, 0.0))

    @property
    def dt(self) -> float:
        """Sample time [s]."""
        return self._dt

    @property
    def state(self) -> NDArray[np.float64]:
        """State estimate ``[h, w(, d)]`` of the last sample [m, m/s(, N)]."""
        return self._x.copy()

    @property
    def covariance(self) -> NDArray[np.float64]:
        """Its covariance."""
        return self._P.copy()

    @property
    def innovation(self) -> NDArray[np.float64]:
        """Last innovation ``ym - [h, w]^-`` [m, m/s]."""
        return self._nu.copy()

    @property
    def innovation_variance(self) -> NDArray[np.float64]:
        """Variance of the last height and velocity innovations [m^2, m^2/s^2]."""
        return np.diag(np.linalg.inv(self._Sinv)).copy()

    def variance(self, steps: int = 0) -> NDArray[np.float64]:
        """Variance of ``[h, w, Fg, Fd]`` of the last estimate (its own covariance, which
        ``predict`` propagates, whatever ``steps``); the forces' is not tracked (NaN)."""
        return np.array([self._P[0, 0], self._P[1, 1], np.nan, np.nan])

    @property
    def nis(self) -> float:
        """Normalised innovation squared of the last update."""
        return float(self._nu @ self._Sinv @ self._nu)

    @property
    def inputs(self) -> tuple[str, ...]:
        """Input names, in the order ``u`` must have: pump voltage [V], known force [N]."""
        return ("voltage", "external_force")

    @property
    def u0(self) -> NDArray[np.float64]:
        """Input assumed before any is known (the first sample's prior only): zeros."""
        return np.zeros(2)

    def reset(
        self, X0: ArrayLike, u: ArrayLike | None = None, P0: ArrayLike | None = None
    ) -> None:
        """Make ``X0[:2] = [h, w]`` the prior of the coming sample (``d`` starts at 0; forces
        in X0 are ignored, the physics gives them), with covariance ``P0`` (default: the
        sensor's)."""
        x = np.zeros(self._n)
        x[:2] = np.asarray(X0, dtype=float).ravel()[:2]
        if P0 is None:
            P0 = np.diag([self._cfg.height_sigma**2, self._cfg.velocity_sigma**2, 1.0][: self._n])
        self._x, self._P = x, np.array(P0, dtype=float)
        self._is_prior = True  # x is already for the coming sample: no step before it
        self._nu = np.zeros(2)

    def snapshot(self) -> tuple[Any, ...]:
        """The filter state, for ``restore`` (arrays are replaced, never modified in place)."""
        return self._x, self._P, self._nu, self._Sinv, self._is_prior

    def restore(self, snapshot: tuple[Any, ...]) -> None:
        """Go back to a state taken with ``snapshot``."""
        self._x, self._P, self._nu, self._Sinv, self._is_prior = snapshot

    def prior(self, u: ArrayLike) -> NDArray[np.float64]:
        """Prior estimate ``X^-`` of the coming sample under its input ``u`` (no advance)."""
        vsq = self._vsq(u[0])
        x = self._x if self._is_prior else self._step(self._x, vsq, float(u[1]))
        return self._forces(x, vsq)

    def _vsq(self, v: float) -> float:
        vc = float(self._plant.voltage(v))
        return vc * vc

    def _step(self, x: NDArray[np.float64], vsq: float, fext: float) -> NDArray[np.float64]:
        """RK4 over dt with held inputs (d held too)."""
        acc = self._acc
        f = fext + (x[2] if self._n == 3 else 0.0)
        h, w = float(x[0]), float(x[1])
        m = self._substeps
        s = self._dt / m
        for _ in range(m):
            k1h, k1w = w, acc(h, w, vsq, f)
            k2h, k2w = w + 0.5 * s * k1w, acc(h + 0.5 * s * k1h, w + 0.5 * s * k1w, vsq, f)
            k3h, k3w = w + 0.5 * s * k2w, acc(h + 0.5 * s * k2h, w + 0.5 * s * k2w, vsq, f)
            k4h, k4w = w + s * k3w, acc(h + s * k3h, w + s * k3w, vsq, f)
            h += s / 6.0 * (k1h + 2.0 * k2h + 2.0 * k3h + k4h)
            w += s / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        out = x.copy()
        out[0], out[1] = h, w
        return out

    def _propagate(self, vsq: float, fext: float) -> None:
        """Posterior of the last sample -> prior of this one (unless it is one already)."""
        if self._is_prior:
            self._is_prior = False
            return
        x = self._x
        x1 = self._step(x, vsq, fext)
        F = np.empty((self._n, self._n))
        for j in range(self._n):
            xp = x.copy()
            xp[j] += self._eps[j]
            F[:, j] = (self._step(xp, vsq, fext) - x1) / self._eps[j]
        self._x = x1
        self._P = F @ self._P @ F.T + self._Q

    def _forces(self, x: NDArray[np.float64], vsq: float) -> NDArray[np.float64]:
        hp = max(float(x[0]), 0.0)
        return np.array([x[0], x[1], self._fg(hp, vsq), self._fd(hp, float(x[1]))])

    def update(self, ym: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Sample with measurement ``ym = [h, w]`` [m, m/s] and input ``u = [V, F_known]`` in
        effect at it; returns ``X^ = [h, w, Fg, Fd]`` [m, m/s, N, N]."""
        vsq = self._vsq(u[0])
        self._propagate(vsq, float(u[1]))
        x, P = self._x, self._P
        nu = np.asarray(ym, dtype=float) - x[:2]
        Sinv = np.linalg.inv(P[:2, :2] + self._R)
        K = P[:, :2] @ Sinv
        self._x = x + K @ nu
        P = P - K @ P[:2, :]
        self._P = 0.5 * (P + P.T)
        self._nu, self._Sinv = nu, Sinv
        return self._forces(self._x, vsq)

    def predict(self, u: ArrayLike) -> NDArray[np.float64]:
        """Sample without a measurement: the predicted ``X^-`` under input ``u``."""
        vsq = self._vsq(u[0])
        self._propagate(vsq, float(u[1]))
        return self._forces(self._x, vsq)

    @property
    def disturbance(self) -> float:
        """Estimate of the unknown force ``d`` [N] (0 without the disturbance state)."""
        return float(self._x[2]) if self._n == 3 else 0.0

    def run(
        self, Ym: ArrayLike, U: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Filter a record: ``Ym`` (N, 2) [m, m/s], ``U`` (N, 2) = ``[V, F_known]`` in effect
        at each sample.

        Starts from the first measurement; a row with a NaN is predicted. Returns the
        estimates (N, 4) and the innovations (N, 2, NaN where missing).
        """
        Ym = np.asarray(Ym, dtype=float)
        U = np.asarray(U, dtype=float)
        N = Ym.shape[0]
        if N and np.all(np.isfinite(Ym[0])):
            self.reset(Ym[0])
        X = np.empty((N, 4))
        nu = np.full((N, 2), np.nan)
        for k in range(N):
            if np.all(np.isfinite(Ym[k])):
                X[k] = self.update(Ym[k], U[k])
                nu[k] = self._nu
            else:
                X[k] = self.predict(U[k])
        return X, nu
