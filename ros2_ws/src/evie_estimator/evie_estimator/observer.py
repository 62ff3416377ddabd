"""Luenberger and steady-state Kalman observer of Fg and Fd on the lifted model (state X = y).

The lifted model (``evie_estimator.lifted.LiftedModel``) has the outputs as its state,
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
eigenvalues lie strictly inside the unit circle. Gains are designed once (``design_gains``)
and folded with the model into one 10 x (6 + m) matrix, so an update is a single
matrix-vector product (about 2 us) and calls no python-control code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import control
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import (
    ObserverDesignError,
    ObserverModelError,
    UnstableObserverError,
)
from evie_estimator.lifted import OUTPUTS, check_observable
from evie_estimator.linsys import finite_array

__all__ = [
    "CL",
    "OUTPUTS",
    "HEIGHT_SIGMA",
    "VELOCITY_SIGMA",
    "ObserverConfig",
    "ObserverGains",
    "LiftedNoise",
    "LiftedObserver",
    "lifted_noise",
    "kalman_gains",
    "pole_placement_gains",
    "design_gains",
    "filter_record",
]

#: Measurement matrix of the lifted state: height and velocity are measured.
CL: NDArray[np.float64] = np.hstack([np.eye(2), np.zeros((2, 2))])
#: Default height sensor noise [m] (DESIGN.md: distance sensor accuracy 0.05 mm).
HEIGHT_SIGMA: float = 5.0e-5
#: Default velocity noise [m/s]: the robot's velocity is the least-squares slope of 20 gap
#: readings at 1 kHz, 12 sigma_h^2 / (N (N^2 - 1) T^2) = (1.939 mm/s)^2 (docs/conventions.md).
VELOCITY_SIGMA: float = 1.939e-3

_STABILITY_MARGIN = 1.0 - 1e-9


@dataclass(frozen=True)
class ObserverConfig:
    """How the observer gain is designed.

    Attributes
    ----------
    gain : {"kalman", "poles"}
        ``kalman``: steady-state Kalman gain (``control.dlqe``) from the model's identified
        noise covariances lifted to output coordinates plus the sensor noise. ``poles``:
        Luenberger gain with the error-dynamics eigenvalues ``poles`` (``control.place``).
    poles : sequence of complex
        Four discrete-time poles, strictly inside the unit circle (``gain="poles"`` only);
        complex poles come in conjugate pairs, each pole at most twice.
    height_sigma : float
        Standard deviation of the height measurement noise [m].
    velocity_sigma : float
        Standard deviation of the velocity measurement noise [m/s].
    feedthrough : bool or None
        Use the exact lifted form with ``D`` (True) or the paper's ``D = 0`` form (False);
        None takes the model's own ``feedthrough`` flag.
    process_noise : sequence of float or None
        Override of the lifted process-noise covariance: 4 variances (diagonal) or 16 values
        (row-major 4x4) in output units [m^2, m^2/s^2, N^2, N^2]. None uses the model's
        identified ``C Q C^T``.
    disturbance_rate : float or None
        Dictionary form only (``evie_estimator.dictionary_observer``): random-walk intensity
        [N/sqrt(s)] of an unknown external force the observer estimates as an extra state
        (its variance grows by ``disturbance_rate^2 dt`` per step); 0 for none, None for that
        form's default (``dictionary_observer.DISTURBANCE_RATE``).
    """

    gain: Literal["kalman", "poles"] = "kalman"
    poles: tuple[complex, ...] = ()
    height_sigma: float = HEIGHT_SIGMA
    velocity_sigma: float = VELOCITY_SIGMA
    feedthrough: bool | None = None
    process_noise: tuple[float, ...] | None = None
    disturbance_rate: float | None = None


@dataclass(frozen=True)
class ObserverGains:
    """Constant observer gains and what they imply.

    Attributes
    ----------
    method : str
        ``kalman`` or ``poles``.
    M : ndarray, shape (4, 2)
        Filter gain: ``X^[k] = X-[k] + M nu[k]``.
    L : ndarray, shape (4, 2)
        Predictor gain: ``z-[k+1] = Al z-[k] + Bl uc[k] + L nu[k]``.
    poles : ndarray, shape (4,)
        Eigenvalues of the prior's error dynamics ``Al - L Cl``.
    P : ndarray, shape (4, 4), or None
        Steady-state covariance of the prior's error, when noise covariances are known.
    innovation_cov : ndarray, shape (2, 2)
        Steady-state innovation covariance ``Cl P Cl^T + Rm`` (``Rm`` alone if P is unknown).
    """

    method: str
    M: NDArray[np.float64]
    L: NDArray[np.float64]
    poles: NDArray[np.complex128]
    P: NDArray[np.float64] | None
    innovation_cov: NDArray[np.float64]


@dataclass(frozen=True)
class LiftedNoise:
    """Noise covariances of the lifted observer system (see ``lifted_noise``).

    Attributes
    ----------
    Qz : ndarray, shape (4, 4)
        Process noise of ``z = C x`` [output units squared].
    Rm : ndarray, shape (2, 2)
        Measurement noise of ``ym`` (model output residual plus sensor) [m^2, m^2/s^2].
    Nz : ndarray, shape (4, 2)
        Cross-covariance ``E{w_z v_m^T}``.
    Rv : ndarray, shape (4, 4)
        Output residual covariance ``R`` of ``y = C x + D u + v`` (zeros if not identified).
    """

    Qz: NDArray[np.float64]
    Rm: NDArray[np.float64]
    Nz: NDArray[np.float64]
    Rv: NDArray[np.float64]


def _vector(value: Any, n: int, name: str) -> NDArray[np.float64]:
    """A vector of ``n`` (zeros for None), given in any shape of ``n`` entries."""
    if value is None:
        return np.zeros(n)
    return finite_array(value, (n,), name, ObserverModelError, reshape=True)


def _psd(X: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    """Symmetrise ``X`` and refuse it unless positive semi-definite (up to round-off)."""
    Xs = 0.5 * (X + X.T)
    w = np.linalg.eigvalsh(Xs)
    if w.min() < -1e-9 * max(1.0, abs(w).max()):
        raise ObserverDesignError(f"{name} is not positive semi-definite (eigenvalues {w})")
    return Xs


def _fmt_eigs(eigs: ArrayLike) -> str:
    return ", ".join(f"{complex(e):.6g} (|.|={abs(complex(e)):.6f})" for e in np.ravel(eigs))


def lifted_noise(
    model: Any,
    height_sigma: float = HEIGHT_SIGMA,
    velocity_sigma: float = VELOCITY_SIGMA,
    process_noise: Sequence[float] | None = None,
) -> LiftedNoise:
    """Noise covariances of the lifted observer system.

    With latent noise ``x[k+1] = A x + B u + w``, ``y = C x + D u + v`` and
    ``cov([w; v]) = [[Q, S], [S^T, R]]`` (the model's identified covariances), the lifted
    state ``z = C x`` has process noise ``C w`` and the measurement ``ym = Cl y + e`` the noise
    ``Cl v + e`` with sensor noise ``e`` of covariance ``diag(sigma_h^2, sigma_w^2)``:

        Qz = C Q C^T,   Rm = Cl R Cl^T + diag(sigma_h^2, sigma_w^2),   Nz = C S Cl^T.

    Parameters
    ----------
    model : LiftedModel
        Needs ``C`` (4x4) and ``Q``, ``R``, ``S`` (latent, each possibly None).
    height_sigma, velocity_sigma : float
        Sensor noise standard deviations [m], [m/s]; both must be positive.
    process_noise : sequence of float, optional
        Replaces ``Qz``: 4 variances (diagonal) or 16 values (row-major 4x4).

    Raises
    ------
    ObserverDesignError
        If a sigma is not positive and finite, or there is no process noise at all (the model
        has no ``Q`` and no override is given).
    """
    for name, s in (("height_sigma", height_sigma), ("velocity_sigma", velocity_sigma)):
        if not (np.isfinite(s) and s > 0):
            raise ObserverDesignError(f"{name} must be positive and finite, got {s}")
    C = finite_array(model.C, (4, 4), "C", ObserverModelError)
    Rv = np.zeros((4, 4))
    Nz = np.zeros((4, 2))
    R = getattr(model, "R", None)
    if R is not None:
        Rv = _psd(finite_array(R, (4, 4), "R", ObserverModelError), "identified output noise R")
    Rm = Rv[:2, :2] + np.diag([height_sigma**2, velocity_sigma**2])
    if process_noise is not None:
        q = np.asarray(process_noise, dtype=float).ravel()
        if q.size == 4:
            Qz = np.diag(q)
        elif q.size == 16:
            Qz = q.reshape(4, 4)
        else:
            raise ObserverDesignError(
                f"process_noise needs 4 (diagonal) or 16 values, got {q.size}"
            )
        if not np.all(np.isfinite(Qz)):
            raise ObserverDesignError("process_noise has non-finite entries")
    else:
        Q = getattr(model, "Q", None)
        if Q is None:
            raise ObserverDesignError(
                "the model has no identified noise covariance Q: use gain 'poles' or give "
                "process_noise"
            )
        Qz = C @ finite_array(Q, (4, 4), "Q", ObserverModelError) @ C.T
        S = getattr(model, "S", None)
        if S is not None:
            Nz = C @ finite_array(S, (4, 4), "S", ObserverModelError) @ CL.T
    return LiftedNoise(
        Qz=_psd(Qz, "lifted process noise Qz"), Rm=_psd(Rm, "measurement noise Rm"), Nz=Nz, Rv=Rv
    )


def _check_stable(F: NDArray[np.float64], what: str) -> NDArray[np.complex128]:
    eigs = np.linalg.eigvals(F)
    if np.max(np.abs(eigs)) >= _STABILITY_MARGIN:
        raise UnstableObserverError(
            f"{what}: observer error dynamics not stable, eigenvalues {_fmt_eigs(eigs)}"
        )
    return eigs


def _prior_covariance(
    F: NDArray[np.float64],
    L: NDArray[np.float64],
    Qz: NDArray[np.float64],
    Rm: NDArray[np.float64],
    Nz: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Covariance of the prior's error ``e[k+1] = F e[k] + w[k] - L v[k]``, ``F = Al - L Cl``."""
    W = Qz + L @ Rm @ L.T - Nz @ L.T - L @ Nz.T
    W = 0.5 * (W + W.T)
    # Solve in states scaled to unit noise: metres and newtons differ by 1e3 or more, which
    # leaves the unscaled Kronecker system needlessly ill-conditioned.
    s = np.sqrt(np.clip(np.diag(W), np.finfo(float).tiny, None))
    Ps = scipy.linalg.solve_discrete_lyapunov(F * s[None, :] / s[:, None],
                                              W / np.outer(s, s))
    P = Ps * np.outer(s, s)
    return 0.5 * (P + P.T)


def kalman_gains(
    Al: ArrayLike,
    Qz: ArrayLike,
    Rm: ArrayLike,
    Nz: ArrayLike | None = None,
    Rv: ArrayLike | None = None,
    Cl: ArrayLike = CL,
) -> ObserverGains:
    """Steady-state Kalman gains of ``z[k+1] = Al z + Bl u + w``, ``ym = Cl z + vm``.

    ``control.dlqe`` has no cross-covariance, so correlated noise (``Nz = E{w vm^T}``) is
    first decorrelated, ``w = Nz Rm^-1 vm + w~``:

        A~ = Al - Nz Rm^-1 Cl,   Q~ = Qz - Nz Rm^-1 Nz^T,   L = L~ + Nz Rm^-1,

    which gives the predictor gain ``L = (Al P Cl^T + Nz) (Cl P Cl^T + Rm)^-1`` with ``P``
    the prior's error covariance. The estimate targets the output ``y = z + D u + v``
    itself, whose residual ``v`` (covariance ``Rv``) is part of the measured ``Cl y``, so the
    filter gain is ``M = (P + Rv) Cl^T (Cl P Cl^T + Rm)^-1``.

    Raises
    ------
    ObserverDesignError
        If the Riccati equation has no stabilising solution.
    UnstableObserverError
        If ``Al - L Cl`` is not stable (eigenvalues in the message).
    """
    Al = np.asarray(Al, dtype=float)
    Cl = np.asarray(Cl, dtype=float)
    n = Al.shape[0]
    Qz = _psd(np.asarray(Qz, dtype=float), "Qz")
    Rm = _psd(np.asarray(Rm, dtype=float), "Rm")
    if np.linalg.eigvalsh(Rm).min() <= 0:
        raise ObserverDesignError("measurement noise Rm must be positive definite")
    Nz = np.zeros((n, Cl.shape[0])) if Nz is None else np.asarray(Nz, dtype=float)
    Rv = np.zeros((n, n)) if Rv is None else np.asarray(Rv, dtype=float)
    K = Nz @ np.linalg.inv(Rm)
    Qt = Qz - K @ Nz.T
    # Round-off can push Q~ just below zero; its negative part is noise-free by construction.
    w, V = np.linalg.eigh(0.5 * (Qt + Qt.T))
    if w.min() < -1e-6 * max(1.0, abs(w).max()):
        raise ObserverDesignError(
            f"Qz - Nz Rm^-1 Nz^T is not positive semi-definite (eigenvalues {w}): the "
            "identified cross-covariance S is inconsistent with Q and R"
        )
    Qt = (V * np.clip(w, 0.0, None)) @ V.T
    Qt = 0.5 * (Qt + Qt.T)  # the product is symmetric only to round-off (dlqe checks)
    try:
        Lt, P, _ = control.dlqe(Al - K @ Cl, np.eye(n), Cl, Qt, Rm)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise ObserverDesignError(f"steady-state Kalman design failed: {exc}") from None
    P = 0.5 * (np.asarray(P) + np.asarray(P).T)
    L = np.asarray(Lt) + K
    poles = _check_stable(Al - L @ Cl, "Kalman gain")
    S = Cl @ P @ Cl.T + Rm
    Sinv = np.linalg.inv(S)
    return ObserverGains(
        method="kalman", M=(P + Rv) @ Cl.T @ Sinv, L=L, poles=poles, P=P, innovation_cov=S
    )


def pole_placement_gains(
    Al: ArrayLike,
    poles: Sequence[complex],
    noise: LiftedNoise | None = None,
    Cl: ArrayLike = CL,
) -> ObserverGains:
    """Luenberger gains placing the eigenvalues of the observer's error dynamics.

    The filter gain ``M`` is placed so that ``(I - M Cl) Al`` (the estimate's error
    dynamics, similar to ``Al - L Cl`` with ``L = Al M``) has eigenvalues ``poles``:
    ``M^T = place(Al^T, (Cl Al)^T, poles)``.

    Parameters
    ----------
    Al : array_like, shape (4, 4)
    poles : sequence of complex
        Four discrete-time poles, strictly inside the unit circle.
    noise : LiftedNoise, optional
        If given, the steady-state error covariance ``P`` is computed for the diagnostics
        (innovation covariance); otherwise the innovation covariance is the identity.

    Raises
    ------
    UnstableObserverError
        If a requested pole is on or outside the unit circle, or the placed dynamics are not
        stable (eigenvalues in the message).
    ObserverDesignError
        If the poles are not four, not in conjugate pairs, or cannot be placed.
    """
    Al = np.asarray(Al, dtype=float)
    Cl = np.asarray(Cl, dtype=float)
    p = np.asarray(poles, dtype=complex).ravel()
    n = Al.shape[0]
    if p.size != n:
        raise ObserverDesignError(f"poles: need {n} observer poles, got {p.size}")
    if not np.all(np.isfinite(p)):
        raise ObserverDesignError("poles must be finite")
    if np.max(np.abs(p)) >= _STABILITY_MARGIN:
        raise UnstableObserverError(
            f"requested observer poles not inside the unit circle: {_fmt_eigs(p)}"
        )
    if not np.allclose(np.sort_complex(p), np.sort_complex(p.conj())):
        raise ObserverDesignError("complex observer poles must come in conjugate pairs")
    try:
        Mt = control.place(Al.T, (Cl @ Al).T, p)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise ObserverDesignError(f"pole placement failed for poles {p}: {exc}") from None
    M = np.asarray(Mt).T
    L = Al @ M
    eigs = _check_stable(Al - L @ Cl, "placed gain")
    if noise is not None:
        P = _prior_covariance(Al - L @ Cl, L, noise.Qz, noise.Rm, noise.Nz)
        S = Cl @ P @ Cl.T + noise.Rm
    else:
        P, S = None, np.eye(Cl.shape[0])
    return ObserverGains(method="poles", M=M, L=L, poles=eigs, P=P, innovation_cov=S)


def design_gains(model: Any, config: ObserverConfig) -> ObserverGains:
    """Design the gains ``config`` asks for on ``model`` (a ``LiftedModel``).

    Kalman gains need noise covariances (the model's or ``config.process_noise``); pole
    placement uses them, when present, only for the innovation covariance.
    """
    Al = finite_array(model.Al, (4, 4), "Al", ObserverModelError)
    check_observable(Al, CL)  # UnobservableError (the package's) if h, w do not see X
    if config.gain == "kalman":
        nz = lifted_noise(model, config.height_sigma, config.velocity_sigma, config.process_noise)
        return kalman_gains(Al, nz.Qz, nz.Rm, nz.Nz, nz.Rv)
    if config.gain == "poles":
        nz = None
        if getattr(model, "Q", None) is not None or config.process_noise is not None:
            nz = lifted_noise(
                model, config.height_sigma, config.velocity_sigma, config.process_noise
            )
        return pole_placement_gains(Al, config.poles, nz)
    raise ObserverDesignError(f"gain must be 'kalman' or 'poles', got {config.gain!r}")


class LiftedObserver:
    """Constant-gain observer of ``X = [h, w, Fg, Fd]`` from measured ``[h, w]``.

    Parameters
    ----------
    model : LiftedModel
        Lifted model (``dt``, ``inputs``, ``outputs``, ``Al``, ``Bl``, ``C``, ``D``, ``u0``,
        ``y0``, ``feedthrough``, noise covariances ``Q``, ``R``, ``S``).
    config : ObserverConfig, optional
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
        See ``design_gains``.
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
        self._G, self._c = self._step_matrix()
        self._z = np.zeros(4)
        self._nu = np.zeros(2)
        self.reset()

    # -- read-only views -------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Sample time of the model [s]."""
        return self._dt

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
    """Filter a whole record sample by sample with an observer (``Estimator``): the ``run``
    of the lifted and the dictionary observers.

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
