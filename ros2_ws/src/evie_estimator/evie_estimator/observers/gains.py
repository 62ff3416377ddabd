"""Gain design of the lifted observer: noise lifted to output coordinates, the steady-state
Kalman gain (with correlated noise), pole placement.

The lifted observer (``evie_estimator.observers.lifted_observer``) runs

    z[k+1] = Al z[k] + Bl uc[k] + w[k],    ym[k] = Cl X[k] + v[k],    Cl = [I2 0],

as a predictor-corrector pair with a filter gain ``M`` and a predictor gain ``L``; the
prior's error evolves with ``Al - L Cl``. This module designs ``M`` and ``L`` once, from the
model's identified noise covariances (``kalman_gains``: python-control's ``dlqe``
computation, ``_dlqe``) or from chosen error-dynamics eigenvalues (``pole_placement_gains``,
``control.place``), and refuses gains unless every eigenvalue of ``Al - L Cl`` lies strictly
inside the unit circle. The dictionary observer uses ``kalman_gains`` on its larger state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import (
    ObserverDesignError,
    ObserverModelError,
    UnstableObserverError,
)
from evie_model.lifted import check_observable
from evie_model.linsys import finite_array
from evie_ros_common.robot import HEIGHT_NOISE, VELOCITY_NOISE

__all__ = [
    "CL",
    "HEIGHT_SIGMA",
    "VELOCITY_SIGMA",
    "ObserverConfig",
    "ObserverGains",
    "LiftedNoise",
    "lifted_noise",
    "kalman_gains",
    "pole_placement_gains",
    "design_gains",
    "FilterVariance",
]

#: Measurement matrix of the lifted state: height and velocity are measured.
CL: NDArray[np.float64] = np.hstack([np.eye(2), np.zeros((2, 2))])
#: Default height sensor noise [m] (the robot's sensor, evie_ros_common.robot: 0.05 mm).
HEIGHT_SIGMA: float = HEIGHT_NOISE
#: Default velocity noise [m/s]: the robot's velocity is the least-squares slope of 20 gap
#: readings at 1 kHz, 12 sigma_h^2 / (N (N^2 - 1) T^2) = (1.939 mm/s)^2 (evie_ros_common.robot).
VELOCITY_SIGMA: float = VELOCITY_NOISE

_STABILITY_MARGIN = 1.0 - 1e-9


@dataclass(frozen=True)
class ObserverConfig:
    """How the observer gain is designed.

    Attributes
    ----------
    gain : {"kalman", "poles"}
        ``kalman``: steady-state Kalman gain (``dlqe``) from the model's identified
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
        Dictionary form only (``evie_estimator.observers.dictionary_observer``): random-walk
        intensity [N/sqrt(s)] of an unknown external force the observer estimates as an extra state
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
    Rv, Rm = _output_noise(model, height_sigma, velocity_sigma)
    if process_noise is not None:
        Qz, Nz = _process_noise_override(process_noise), np.zeros((4, 2))
    else:
        Qz, Nz = _identified_process_noise(model, C)
    return LiftedNoise(
        Qz=_psd(Qz, "lifted process noise Qz"), Rm=_psd(Rm, "measurement noise Rm"), Nz=Nz, Rv=Rv
    )


def _output_noise(model: Any, height_sigma: float, velocity_sigma: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rv, the identified output noise (zeros without R), and Rm with the sensor noise."""
    Rv = np.zeros((4, 4))
    R = getattr(model, "R", None)
    if R is not None:
        Rv = _psd(finite_array(R, (4, 4), "R", ObserverModelError), "identified output noise R")
    return Rv, Rv[:2, :2] + np.diag([height_sigma**2, velocity_sigma**2])


def _process_noise_override(process_noise: Sequence[float]) -> NDArray[np.float64]:
    """Qz from ``process_noise``: 4 variances (diagonal) or 16 values (row-major 4x4)."""
    q = np.asarray(process_noise, dtype=float).ravel()
    if q.size == 4:
        Qz = np.diag(q)
    elif q.size == 16:
        Qz = q.reshape(4, 4)
    else:
        raise ObserverDesignError(f"process_noise needs 4 (diagonal) or 16 values, got {q.size}")
    if not np.all(np.isfinite(Qz)):
        raise ObserverDesignError("process_noise has non-finite entries")
    return Qz


def _identified_process_noise(model: Any, C: NDArray[np.float64]
                              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Qz = C Q C^T and Nz = C S Cl^T (zeros without S) from the model's latent noise."""
    Nz = np.zeros((4, 2))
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
    return Qz, Nz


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


def _dlqe(A: NDArray[np.float64], C: NDArray[np.float64], Q: NDArray[np.float64],
          R: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The steady-state Kalman predictor gain ``L`` and prior covariance ``P`` of
    ``x+ = A x + w``, ``y = C x + v`` (``cov w = Q``, ``cov v = R``):

        P = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + Q,   L = A P C^T (C P C^T + R)^-1.

    What ``control.dlqe(A, I, C, Q, R)`` returns, computed as python-control computes it
    without slycot (``mateqn.dare`` with scipy: ``scipy.linalg.solve_discrete_are`` of the
    dual problem, then ``scipy.linalg.solve``), to the bit (``test_observer.py``) but without
    importing python-control: its import loads scipy.signal, scipy.stats and matplotlib,
    about 1.5 s of CPU, which was half of ``identify`` on 40 s of data. The controller's
    designs stay python-control's.
    """
    P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    Lt = scipy.linalg.solve(C @ P @ C.T + R, C @ P @ A.T)
    return Lt.T, P


def kalman_gains(
    Al: ArrayLike,
    Qz: ArrayLike,
    Rm: ArrayLike,
    Nz: ArrayLike | None = None,
    Rv: ArrayLike | None = None,
    Cl: ArrayLike = CL,
) -> ObserverGains:
    """Steady-state Kalman gains of ``z[k+1] = Al z + Bl u + w``, ``ym = Cl z + vm``.

    ``dlqe`` has no cross-covariance, so correlated noise (``Nz = E{w vm^T}``) is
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
        Lt, P = _dlqe(Al - K @ Cl, Cl, Qt, Rm)
    except (ValueError, np.linalg.LinAlgError) as exc:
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
    import control  # only here: its import costs about 1.5 s (see _dlqe)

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


class FilterVariance:
    """Variance of the filter's estimate of the outputs, fresh or predicted for a few steps.

    With the steady-state prior covariance ``P`` (of the state one step after an update),
    the estimate published at an update has the posterior covariance ``P_post``; one that
    predicts ``n >= 1`` samples past the last update has ``P_n + extra``, with

        P_1 = P,    P_{n+1} = A P_n A^T + Q

    (no measurement in between) and ``extra`` the output residual the state does not hold
    (the lifted form's ``Rv``). Only the diagonal of the output rows is kept, computed once
    per ``n`` and cached (an outage is rare; a tick is a lookup).

    Parameters
    ----------
    A, Q : ndarray, shape (n, n)
        The filter's state transition and process noise (with its augmented states).
    P, P_post : ndarray, shape (n, n)
        Prior and posterior steady-state covariances; None: unknown (NaN variances).
    rows : sequence of int
        The output rows ``[h, w, Fg, Fd]`` of the state.
    extra : ndarray, shape (len(rows),), optional
        Added to every predicted variance.
    """

    def __init__(self, A: ArrayLike, Q: ArrayLike, P: ArrayLike | None,
                 P_post: ArrayLike | None, rows: Sequence[int],
                 extra: ArrayLike | None = None, max_steps: int = 1000) -> None:
        self._rows = np.asarray(rows, dtype=int)
        self._A = np.asarray(A, dtype=float)
        self._Q = np.asarray(Q, dtype=float)
        self._extra = np.zeros(len(self._rows)) if extra is None else np.asarray(extra, float)
        self._max = int(max_steps)
        if P is None or P_post is None:
            self._cache = [np.full(len(self._rows), np.nan)]
            self._P = None
            return
        post = np.diag(np.asarray(P_post, dtype=float))[self._rows]
        self._P = np.asarray(P, dtype=float)
        self._cache = [np.clip(post, 0.0, None),
                       np.clip(np.diag(self._P)[self._rows], 0.0, None) + self._extra]

    def __call__(self, steps: int = 0) -> NDArray[np.float64]:
        """Diagonal variance of the outputs ``steps`` samples after the last update (0: at
        it) [output units^2]."""
        if self._P is None:
            return self._cache[0]
        steps = min(max(int(steps), 0), self._max)
        while len(self._cache) <= steps:  # the covariance is propagated once per n
            self._P = self._A @ self._P @ self._A.T + self._Q
            self._cache.append(np.clip(np.diag(self._P)[self._rows], 0.0, None) + self._extra)
        return self._cache[steps]
