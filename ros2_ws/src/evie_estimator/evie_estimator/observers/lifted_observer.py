"""Luenberger and steady-state Kalman observer of Fg and Fd on the lifted model (state X = y).

The lifted model (``evie_model.lifted.LiftedModel``) has the outputs as its state,
``X = [height, velocity, ground_force, drag_force]`` in SI units, and inputs ``u`` (pump thrust
``k_T V^2`` and, where known, the external force) [N]. In coordinates centred on the
operating point, ``Xc = X - y0``, ``uc = u - u0``, the exact lifted form with feedthrough is

    Xc[k+1] = Al Xc[k] + (C B - Al D) uc[k] + D uc[k+1]

and the paper's form drops ``D``: ``Xc[k+1] = Al Xc[k] + Bl uc[k]``, ``Bl = C B``.

With ``z = Xc - D uc`` (``D = 0`` in the paper's form) both become one standard system

    z[k+1] = Al z[k] + Bl uc[k],    X[k] = y0 + z[k] + D uc[k],
    ym[k] = Cl X[k] + v[k],         Cl = [I2 0]   (measured height and velocity),

which this observer runs as a predictor-corrector pair with constant gains ``M`` (filter) and
``L`` (predictor):

    nu[k]       = ym[k] - Cl (y0 + z-[k] + D uc[k])          (innovation)
    X^[k]       = y0 + z-[k] + M nu[k] + D uc[k]             (estimate published at k)
    z-[k+1]     = Al z-[k] + Bl uc[k] + L nu[k]              (prior for k+1)

The error of the prior evolves with ``Al - L Cl``; gains are refused unless all its
eigenvalues lie strictly inside the unit circle. Gains are designed once
(``evie_estimator.observers.gains``) and folded with the model into one 10 x (6 + m) matrix,
so an update is a single matrix-vector product (about 2 us) and calls no python-control code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.gains import (
    CL,
    FilterVariance,
    ObserverConfig,
    ObserverGains,
    design_gains,
    lifted_noise,
)
from evie_model.lifted import OUTPUTS
from evie_model.linsys import finite_array

__all__ = ["LiftedObserver", "filter_record"]


def _vector(value: Any, n: int, name: str) -> NDArray[np.float64]:
    """A vector of ``n`` (zeros for None), given in any shape of ``n`` entries."""
    if value is None:
        return np.zeros(n)
    return finite_array(value, (n,), name, ObserverModelError, reshape=True)


class LiftedObserver:
    """Constant-gain observer of ``X = [h, w, Fg, Fd]`` from measured ``[h, w]``.

    Parameters
    ----------
    model : LiftedModel
        Lifted model (``dt``, ``inputs``, ``outputs``, ``Al``, ``Bl``, ``C``, ``D``, ``u0``,
        ``y0``, ``feedthrough``, noise covariances ``Q``, ``R``, ``S``).
    config : evie_estimator.observers.gains.ObserverConfig, optional
        Gain design; defaults to the steady-state Kalman gain.

    Notes
    -----
    Each step takes the input ``u[k]`` in effect at the sample (absolute SI, in the order of
    ``model.inputs``). ``update`` uses a measurement, ``predict`` runs without one (sensor
    outage); both return the estimate ``X^[k]`` and advance the prior to ``k + 1``.

    Raises
    ------
    ObserverModelError
        Outputs not ``OUTPUTS``, shapes or values bad.
    evie_estimator.errors.UnobservableError
        ``(Al, Cl)`` is not observable.
    ObserverDesignError, UnstableObserverError
        See ``evie_estimator.observers.gains.design_gains``.
    """

    def __init__(self, model: Any, config: ObserverConfig | None = None) -> None:
        self._model = model
        self._config = config or ObserverConfig()
        outputs = tuple(model.outputs)
        if outputs != OUTPUTS:
            raise ObserverModelError(f"model outputs are {outputs}, expected {OUTPUTS}")
        self._inputs = tuple(model.inputs)
        m = len(self._inputs)
        if m == 0:
            raise ObserverModelError("model has no inputs")
        dt = float(model.dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ObserverModelError(f"model dt must be positive, got {dt}")
        self._dt = dt
        self._Al = finite_array(model.Al, (4, 4), "Al", ObserverModelError)
        self._Bl = finite_array(model.Bl, (4, m), "Bl", ObserverModelError)
        D = finite_array(model.D, (4, m), "D", ObserverModelError)
        feed = model.feedthrough if self._config.feedthrough is None else self._config.feedthrough
        self._feedthrough = bool(feed)
        self._D = D if self._feedthrough else np.zeros_like(D)
        self._ClD = CL @ self._D
        self._u0 = _vector(model.u0, m, "u0")
        self._y0 = _vector(model.y0, 4, "y0")
        self._gains = design_gains(model, self._config)
        self._Sinv = np.linalg.inv(self._gains.innovation_cov)
        self.variance = self._filter_variance(model)
        self._G, self._c = self._step_matrix()
        self._z = np.zeros(4)
        self._nu = np.zeros(2)
        self.reset()

    def _filter_variance(self, model: Any) -> FilterVariance:
        """The estimate's variance from the gains' steady-state covariance: ``P + Rv - M S
        M^T`` at an update (the estimate is of ``y = z + D u + v``), ``P_n + Rv`` predicted."""
        g, cfg = self._gains, self._config
        if g.P is None:
            return FilterVariance(self._Al, np.zeros((4, 4)), None, None, range(4))
        nz = lifted_noise(model, cfg.height_sigma, cfg.velocity_sigma, cfg.process_noise)
        post = g.P + nz.Rv - g.M @ g.innovation_cov @ g.M.T
        return FilterVariance(self._Al, nz.Qz, g.P, post, range(4), np.diag(nz.Rv))

    # -- read-only views -------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Sample time of the model [s]."""
        return self._dt

    @property
    def innovation_variance(self) -> NDArray[np.float64]:
        """Steady-state variance of the height and velocity innovations [m^2, m^2/s^2]."""
        return np.diag(self._gains.innovation_cov)[:2].copy()

    @property
    def inputs(self) -> tuple[str, ...]:
        """Input names, in the order ``u`` must have."""
        return self._inputs

    @property
    def u0(self) -> NDArray[np.float64]:
        """The model's operating-point input (what the data were centred on)."""
        return self._u0.copy()

    @property
    def feedthrough(self) -> bool:
        """True for the exact lifted form with ``D``, False for the paper's ``D = 0`` form."""
        return self._feedthrough

    @property
    def gains(self) -> ObserverGains:
        """The constant gains in use."""
        return self._gains

    @property
    def config(self) -> ObserverConfig:
        """The design configuration."""
        return self._config

    @property
    def innovation(self) -> NDArray[np.float64]:
        """Last innovation ``ym - Cl X-`` [m, m/s] (zeros before the first update)."""
        return self._nu.copy()

    @property
    def nis(self) -> float:
        """Normalised innovation squared ``nu^T S^-1 nu`` of the last update (chi^2, 2 dof)."""
        return float(self._nu @ self._Sinv @ self._nu)

    # -- state -----------------------------------------------------------------------------
    def reset(self, X0: ArrayLike | None = None, u: ArrayLike | None = None) -> None:
        """Set the prior so that the estimate at the next step is ``X0`` under input ``u``.

        ``X0`` defaults to the operating point ``y0``; ``u`` to ``u0``.
        """
        X0 = self._y0 if X0 is None else _vector(X0, 4, "X0")
        uc = np.zeros_like(self._u0) if u is None else _vector(u, self._u0.size, "u") - self._u0
        self._z = X0 - self._y0 - self._D @ uc
        self._nu = np.zeros(2)

    def snapshot(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The filter state (prior and last innovation), for ``restore``.

        The arrays are never modified in place (every step makes new ones), so a snapshot
        is cheap and stays valid.
        """
        return self._z, self._nu

    def restore(self, snapshot: tuple[NDArray[np.float64], NDArray[np.float64]]) -> None:
        """Go back to a state taken with ``snapshot``."""
        self._z, self._nu = snapshot

    def prior(self, u: ArrayLike) -> NDArray[np.float64]:
        """The estimate at the current step before any measurement, ``X-[k]`` (no advance)."""
        uc = np.asarray(u, dtype=float) - self._u0
        return self._y0 + self._z + self._D @ uc

    def _step_matrix(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``[nu; X^; z-+] = G [z-; ym; u] + c``: a whole update as one matrix-vector product.

        From ``nu = ym - Cl (y0 + z + D uc)``, ``X^ = y0 + z + D uc + M nu`` and
        ``z-+ = Al z + Bl uc + L nu`` with ``uc = u - u0``.
        """
        M, L = self._gains.M, self._gains.L
        Nz = np.hstack([-CL, np.eye(2), -self._ClD])  # nu = Nz [z; ym; u] + n0
        n0 = -CL @ self._y0 + self._ClD @ self._u0
        Xz = np.hstack([np.eye(4), np.zeros((4, 2)), self._D]) + M @ Nz
        x0 = self._y0 - self._D @ self._u0 + M @ n0
        Zz = np.hstack([self._Al, np.zeros((4, 2)), self._Bl]) + L @ Nz
        z0 = -self._Bl @ self._u0 + L @ n0
        G = np.vstack([Nz, Xz, Zz])
        return G, np.concatenate([n0, x0, z0])

    def update(self, ym: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Use measurement ``ym = [h, w]`` [m, m/s] taken with input ``u`` in effect.

        Returns the estimate ``X^[k]`` [m, m/s, N, N] and advances the prior to ``k + 1``.
        """
        out = self._G @ np.concatenate((self._z, ym, u)) + self._c
        self._nu, self._z = out[:2], out[6:]
        return out[2:6]

    def predict(self, u: ArrayLike) -> NDArray[np.float64]:
        """Step without a measurement; returns ``X-[k]`` and advances the prior to ``k + 1``."""
        uc = np.asarray(u, dtype=float) - self._u0
        X = self._y0 + self._z + self._D @ uc
        self._z = self._Al @ self._z + self._Bl @ uc
        return X

    def run(
        self, Ym: ArrayLike, U: ArrayLike, X0: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Filter a whole record, sample by sample.

        Parameters
        ----------
        Ym : array_like, shape (N, 2)
            Measured height [m] and velocity [m/s]; a row with a NaN is a missing sample
            (prediction only).
        U : array_like, shape (N, m)
            Inputs in effect at each sample [N].
        X0 : array_like, shape (4,), optional
            Initial estimate; default: measured ``h, w`` of the first row with the forces of
            the operating point under the first input (``y0 + D (u[0] - u0)``), as
            ``ObserverRuntime`` starts.

        Returns
        -------
        X : ndarray, shape (N, 4)
            Estimates ``X^[k]``.
        innovations : ndarray, shape (N, 2)
            ``ym - Cl X-``; NaN where the sample was missing.
        """
        return filter_record(self, Ym, U, X0)


def filter_record(obs: Any, Ym: ArrayLike, U: ArrayLike, X0: ArrayLike | None = None
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Filter a whole record sample by sample: the ``run`` of the lifted and the dictionary
    observers.

    Parameters
    ----------
    obs : LiftedObserver or DictionaryObserver
    Ym : array_like, shape (N, 2)
        Measured height [m] and velocity [m/s]; a row with a NaN is a missing sample
        (prediction only).
    U : array_like, shape (N, m)
        Inputs in effect at each sample [N].
    X0 : array_like, optional
        Initial estimate; default: the observer's prior of the operating point under the
        first input with the measured ``h, w`` of the first row, as ``ObserverRuntime``
        starts.

    Returns
    -------
    X : ndarray, shape (N, 4)
    innovations : ndarray, shape (N, 2)
        NaN where the sample was missing.
    """
    Ym = np.asarray(Ym, dtype=float)
    U = np.asarray(U, dtype=float)
    if U.ndim == 1:
        U = U[:, None]
    N = Ym.shape[0]
    m = np.asarray(obs.u0).size
    if Ym.shape != (N, 2) or U.shape != (N, m):
        raise ObserverModelError(
            f"run needs Ym (N, 2) and U (N, {m}), got {Ym.shape}, {U.shape}"
        )
    if X0 is None and N:
        # As ObserverRuntime starts: the operating point, measured h and w.
        obs.reset()
        X0 = obs.prior(U[0])
        if np.all(np.isfinite(Ym[0])):
            X0[:2] = Ym[0]
    obs.reset(X0, U[0] if N else None)
    X = np.empty((N, 4))
    nu = np.full((N, 2), np.nan)
    for k in range(N):
        if np.all(np.isfinite(Ym[k])):
            X[k] = obs.update(Ym[k], U[k])
            nu[k] = obs.innovation
        else:
            X[k] = obs.predict(U[k])
    return X, nu
