"""Steady-state Kalman observer on the dictionary-lifted model: Fg, Fd from measured h, w, T.

The model (``evie_model.dictionary_model``) is linear in ``X = [h, w, Fg, Fd, g]``; the
observer measures every state but the two forces, computing the observables from the
measured height and velocity and the thrust of the sample (docs/conventions.md),

    m[k] = [h_m, w_m, g(h_m, w_m, T[k])] = Cm X[k] + v[k],    cov(v) = R (sensor noise
                                                              through the dictionary).

With ``dX = X - x0``, ``du = u - u0`` and the prior of sample k written ``dX-[k] = z[k] +
D du[k] + E r(h_m[k-1]) F[k] / F_s`` (z holds everything known before the input of sample
k; the last term is the model's input observables ``v[k] = r(h[k-1]) F[k] / F_s``, formed
with the RBFs of the measured height of the sample before, and is zero without a push), one
update is

    nu[k]   = m[k] - x0_m - Cm dX-[k]                          (innovation)
    dX^[k]  = dX-[k] + M nu[k]                                 (estimate published at k)
    z[k+1]  = Al dX^[k] + (Bl - Al D) du[k] - E v0 (+ b_d d^)  (prior part for k+1)

with ``M = P Cm^T (Cm P Cm^T + R)^-1`` the steady-state filter gain
(``observer_design.kalman_gains``: ``control.dlqe`` on (Al, Cm, Q, R)), designed once; the
error dynamics ``Al - Al M Cm`` must be stable. All of it is folded into one matrix G, so an
update is the dictionary evaluation (``RbfDictionary.measurer``) and one matrix-vector product
``[nu_hw; X^; z+] = G [z; m; u; 1]``.

An unknown external force (a push the observer is not told of, a change of buoyancy) is
not in the model; without help the filter would explain it by a biased height (the
observables pin the forces to the measured h, w: 0.13 mm under a 30 % change of the net
weight). So the observer also estimates it, ``d`` [N], a random walk of intensity
``disturbance_rate`` that acts as the model's external-force input does (``b_d = (Bl1 + D)``
column plus its input observables at the operating point's height), and the error dynamics
above are those of the augmented pair ``([[Al, b_d], [0, 1]], [Cm, 0])``; ``disturbance`` is
its estimate.

Gating: a measurement with a NaN or infinite height or velocity is not used (the sample is
predicted, ``gated_count`` counts it), and a non-finite input is replaced by the operating point,
so a NaN never enters the state. A height outside the dictionary's identified range is
clamped to it for the observables and reported: ``out_of_range`` is True after such an
update (``ObserverRuntime`` makes that estimate DEGRADED and counts it).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import ObserverDesignError, ObserverModelError
from evie_estimator.observers.gains import (
    FilterVariance,
    ObserverConfig,
    ObserverGains,
    kalman_gains,
)
from evie_estimator.observers.lifted_observer import filter_record
from evie_model.dictionary_model import DictionaryModel
from evie_model.lifted import OUTPUTS, check_observable
from evie_model.linsys import finite_array

__all__ = ["DictionaryObserver", "R_FLOOR", "DISTURBANCE_RATE"]

#: Relative floor on the diagonal of R: the Jacobian average is (numerically) rank deficient
#: where observables barely move with the sensor noise, and the Riccati equation needs R > 0.
R_FLOOR = 1e-6
#: Default random-walk intensity of the unknown external force [N/sqrt(s)]. Measured
#: (benchmarks/bench_observer_forms.py and a 30 % unknown change of the net weight under the
#: LQR): 0.01 takes the height bias from 0.13 to 0.003 mm at no cost in fit; larger rates let
#: d absorb model error too (0.3: excitation Fg -0.7, Fd -4.5 points). 0.03 takes in a
#: payload put on mid-run (40 % of the net weight) within the model check's window, so the
#: check does not take it for a misfit, and keeps the demo's fits (Fg 96.9 %, Fd 85.3 % on
#: benchmarks/bench_trust.py's scenario, as at 0.01); at 0.1 the check no longer sees a 30 %
#: weaker pump (the force state absorbs its transients too).
DISTURBANCE_RATE = 0.03
_NOUT = len(OUTPUTS)


class DictionaryObserver:
    """Constant-gain Kalman observer of ``[h, w, Fg, Fd]`` on a ``DictionaryModel``.

    Satisfies ``evie_estimator.observers.estimates.Estimator``.

    Parameters
    ----------
    model : DictionaryModel
        Needs ``Q`` and the sensor-noise propagation ``R_height``, ``R_velocity`` (or a
        ``process_noise`` override for Q).
    config : ObserverConfig, optional
        ``height_sigma``, ``velocity_sigma`` (the sensor noise R is designed for),
        ``process_noise`` (None, or n variances, or n * n values row-major, replacing Q).
        ``gain`` must be ``kalman``; ``feedthrough`` must be None or True (the form is the
        model's).

    Raises
    ------
    ObserverModelError
        Not a DictionaryModel, or non-finite matrices.
    evie_estimator.errors.UnobservableError
        ``(Al, Cm)`` is not observable (the forces do not act on the measured states).
    ObserverDesignError, UnstableObserverError
        The gain cannot be designed or its error dynamics are unstable (eigenvalues given).
    """

    def __init__(self, model: DictionaryModel, config: ObserverConfig | None = None) -> None:
        cfg, rate = self._checked_config(model, config)
        self._model, self._config = model, cfg
        Aa, Qa, Cm, idx = self._augmented(model, cfg, rate)
        self._design_gains(model, cfg, Aa, Qa, Cm)
        self._store_step(model, Cm, idx)
        self._init_buffers(model)
        self.reset()

    @staticmethod
    def _checked_config(model: DictionaryModel, config: ObserverConfig | None
                        ) -> tuple[ObserverConfig, float]:
        """The design configuration, checked, and the unknown force's random-walk rate."""
        if not isinstance(model, DictionaryModel):
            raise ObserverModelError(f"DictionaryObserver needs a DictionaryModel, got "
                                     f"{type(model).__name__}")
        cfg = config or ObserverConfig()
        if cfg.gain != "kalman":
            raise ObserverDesignError(f"the dictionary form has the steady-state Kalman gain "
                                      f"only, got gain {cfg.gain!r}")
        if cfg.feedthrough is False:
            raise ObserverDesignError("the dictionary form has no D = 0 variant (feedthrough "
                                      "false is the paper's form of a lifted N4SID model)")
        for name in ("height_sigma", "velocity_sigma"):
            s = getattr(cfg, name)
            if not (math.isfinite(s) and s > 0):
                raise ObserverDesignError(f"{name} must be positive and finite, got {s}")
        rate = DISTURBANCE_RATE if cfg.disturbance_rate is None else cfg.disturbance_rate
        if not (math.isfinite(rate) and rate >= 0):
            raise ObserverDesignError(f"disturbance_rate must be finite and >= 0, got {rate}")
        return cfg, rate

    def _augmented(self, model: DictionaryModel, cfg: ObserverConfig, rate: float
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                              NDArray[np.intp]]:
        """Aa, Qa, Cm of the model with the unknown force as a state, and the measured rows."""
        n, m = model.n_states, model.n_inputs
        self._fi = model.force_index
        nd = 1 if rate > 0 and self._fi is not None else 0
        self._n, self._m, self._nd = n, m, nd
        na = n + nd
        idx = np.array(model.measured)
        self._nm = idx.size
        self._Al = finite_array(model.Al, (n, n), "Al", ObserverModelError)
        self._disturbance_input(model)
        Aa = np.zeros((na, na))
        Aa[:n, :n] = self._Al
        Qa = np.zeros((na, na))
        Qa[:n, :n] = self._process_noise(model, cfg)
        if nd:
            Aa[:n, n] = self._bd
            Aa[n, n] = 1.0
            Qa[n, n] = rate**2 * model.dt
        return Aa, Qa, np.eye(na)[idx], idx

    def _disturbance_input(self, model: DictionaryModel) -> None:
        """The input columns: ``Bl1``, the input observables' E / F_s and the unknown force's."""
        self._Bl1 = model.Bl1
        d = model.dictionary
        self._Es = model.E / d.force_scale if d.input_size else None
        # The unknown force acts as the external-force input of this and the next sample,
        # its input observables taken at the operating point's height (a slow, small force:
        # the height-dependent part is the known push's, ``_push_term``).
        self._bd = np.zeros(self._n)
        if self._nd:
            self._bd = (self._Bl1 + model.D)[:, self._fi]
            if self._Es is not None:
                self._bd = self._bd + self._Es @ d.rbf([model.x0[0]])[0]

    def _design_gains(self, model: DictionaryModel, cfg: ObserverConfig,
                      Aa: NDArray[np.float64], Qa: NDArray[np.float64],
                      Cm: NDArray[np.float64]) -> None:
        """The steady-state Kalman gain of (Aa, Cm), observability checked, and S_hw^-1."""
        check_observable(Aa, Cm, model.measured_names)
        R = model.measurement_noise(cfg.height_sigma, cfg.velocity_sigma)
        R = R + R_FLOOR * np.diag(np.diag(R)) + 1e-300 * np.eye(self._nm)
        g = self._gains = kalman_gains(Aa, Qa, R, Cl=Cm)
        S_hw = g.innovation_cov[:2, :2]
        self._Sinv = np.linalg.inv(S_hw)
        # the estimate's variance: P - M S M^T at an update, the prior propagated predicted
        self.variance = FilterVariance(Aa, Qa, g.P, g.P - g.M @ g.innovation_cov @ g.M.T,
                                       range(_NOUT))

    def _store_step(self, model: DictionaryModel, Cm: NDArray[np.float64],
                    idx: NDArray[np.intp]) -> None:
        """The operating point, the model terms an update uses and the step matrix G."""
        self._x0 = model.x0.copy()
        self._u0 = model.u0.copy()
        self._D = model.D.copy()
        self._it = model.thrust_index
        self._Ev0 = model.E @ model.v0
        self._G = self._step_matrix(Cm[:, :self._n], idx)

    def _init_buffers(self, model: DictionaryModel) -> None:
        """The operand of G and the filter's state, counters and flags (before ``reset``)."""
        na, m = self._n + self._nd, self._m
        # x = [z (n + nd) | m (nm) | u (m) | 1]: the operand of G, reused from step to step.
        self._x = np.zeros(na + self._nm + m + 1)
        self._x[-1] = 1.0
        self._measure = model.dictionary.measurer(self._x[na:na + self._nm])
        self._xu = self._x[na + self._nm:-1]
        self._lo, self._hi = model.dictionary.height_range
        self._z = np.zeros(na)
        # r(h_m) of the last sample (clamped measured height), for the input observables of
        # the coming step; None after a reset (the prior holds them already)
        self._rp: NDArray[np.float64] | None = None
        self._nu = np.zeros(2)
        self._oor = False
        self.out_of_range_count = 0
        self.gated_count = 0

    @staticmethod
    def _process_noise(model: DictionaryModel, cfg: ObserverConfig) -> NDArray[np.float64]:
        n = model.n_states
        if cfg.process_noise is not None:
            q = np.asarray(cfg.process_noise, dtype=float).ravel()
            if q.size == n:
                return np.diag(q)
            if q.size == n * n:
                return q.reshape(n, n)
            raise ObserverDesignError(f"process_noise needs {n} (diagonal) or {n * n} values "
                                      f"for this {n}-state dictionary model, got {q.size}")
        if model.Q is None:
            raise ObserverDesignError("the model has no identified process noise Q: give "
                                      "process_noise")
        if model.R_height is None:
            raise ObserverDesignError("the model has no sensor-noise propagation (R_height, "
                                      "R_velocity): re-identify it")
        return np.array(model.Q)

    def _step_matrix(self, Cm: NDArray[np.float64], idx: NDArray[np.intp]
                     ) -> NDArray[np.float64]:
        """G with ``[nu_hw; X^ (4, absolute); z+] = G [z; m; u; 1]`` (module docstring);
        ``z = [z_X; d]`` with the unknown force's prior when it is estimated."""
        n, nd, nm, m = self._n, self._nd, self._nm, self._m
        na = n + nd
        D, u0, x0, M = self._D, self._u0, self._x0, self._gains.M
        cols = na + nm + m + 1
        iu = slice(na + nm, na + nm + m)
        # prior dX- = z_X + D (u - u0); d- = z_d
        Xp = np.zeros((na, cols))
        Xp[:, :na] = np.eye(na)
        Xp[:n, iu] = D
        Xp[:n, -1] = -D @ u0
        # nu = m - x0_m - Cm dX-
        Nu = -Cm @ Xp[:n]
        Nu[:, na:na + nm] += np.eye(nm)
        Nu[:, -1] -= x0[idx]
        Xh = Xp + M @ Nu  # [dX^; d^]
        Zn = self._Al @ Xh[:n]
        if nd:
            Zn += np.outer(self._bd, Xh[n])
        Zn[:, iu] += self._Bl1
        Zn[:, -1] -= self._Bl1 @ u0 + self._Ev0
        out4 = Xh[:_NOUT].copy()
        out4[:, -1] += x0[:_NOUT]
        return np.vstack([Nu[:2], out4, Zn, Xh[n:]])

    # -- read-only views -------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Sample time of the model [s]."""
        return self._model.dt

    @property
    def inputs(self) -> tuple[str, ...]:
        """Input names, in the order ``u`` must have."""
        return self._model.inputs

    @property
    def u0(self) -> NDArray[np.float64]:
        """The model's operating-point input."""
        return self._u0.copy()

    @property
    def model(self) -> DictionaryModel:
        """The model observed."""
        return self._model

    @property
    def config(self) -> ObserverConfig:
        """The design configuration."""
        return self._config

    @property
    def gains(self) -> ObserverGains:
        """The constant gains (``M`` (n + 1) x (2 + p) with the unknown force, ``poles`` of
        the augmented ``Aa - L Cm``)."""
        return self._gains

    @property
    def innovation(self) -> NDArray[np.float64]:
        """Height and velocity part of the last innovation [m, m/s]."""
        return self._nu.copy()

    @property
    def innovation_variance(self) -> NDArray[np.float64]:
        """Steady-state variance of the height and velocity innovations [m^2, m^2/s^2]."""
        return np.diag(self._gains.innovation_cov)[:2].copy()

    @property
    def nis(self) -> float:
        """``nu_hw^T S_hw^-1 nu_hw`` of the last update (chi^2, 2 dof, as the lifted
        observer's, so one DEGRADED threshold serves both)."""
        nu = self._nu
        return float(nu @ self._Sinv @ nu)

    @property
    def disturbance(self) -> float:
        """Estimate of the unknown external force [N] (0 when it is not estimated)."""
        return float(self._z[self._n]) if self._nd else 0.0

    @property
    def out_of_range(self) -> bool:
        """True if the last update clamped the measured height to the dictionary's range."""
        return self._oor

    # -- state -----------------------------------------------------------------------------
    def _full(self, X0: ArrayLike, u: NDArray[np.float64]) -> NDArray[np.float64]:
        X0 = np.asarray(X0, dtype=float).ravel()
        if X0.size == self._n:
            return X0.copy()
        if X0.size != _NOUT:
            raise ObserverModelError(f"X0 needs {_NOUT} or {self._n} values, got {X0.size}")
        g = self._model.dictionary.evaluate([X0[0]], [X0[1]], [u[self._it]])[0]
        return np.concatenate([X0, g])

    def _safe_u(self, u: ArrayLike | None) -> NDArray[np.float64]:
        if u is None:
            return self._u0.copy()
        u = np.asarray(u, dtype=float)
        if u.shape != (self._m,):
            raise ObserverModelError(f"u must have {self._m} values, got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            u = np.where(np.isfinite(u), u, self._u0)
        return u

    def reset(self, X0: ArrayLike | None = None, u: ArrayLike | None = None) -> None:
        """Set the prior so that the estimate at the next step is ``X0`` under input ``u``.

        ``X0`` is ``[h, w, Fg, Fd]`` (the observables follow from h, w and the thrust of
        ``u``) or the whole lifted state; default the operating point ``x0``; ``u``
        defaults to ``u0``.
        """
        uu = self._safe_u(u)
        X = self._x0 if X0 is None else self._full(X0, uu)
        # X is the prior of the coming sample with its push in it already: no v term.
        self._z = np.concatenate([X - self._x0 - self._D @ (uu - self._u0), np.zeros(self._nd)])
        self._rp = None
        self._nu = np.zeros(2)
        self._oor = False

    def snapshot(self) -> tuple:
        """The filter state, for ``restore`` (its arrays are never modified in place)."""
        return self._z, self._rp, self._nu, self._oor

    def restore(self, snapshot: tuple) -> None:
        """Go back to a state taken with ``snapshot``."""
        self._z, self._rp, self._nu, self._oor = snapshot

    def _push_term(self, force: float) -> NDArray[np.float64] | None:
        """``E r(h_m[k-1]) F[k] / F_s`` of the coming sample (the input observables of the
        known push), None when it is zero."""
        if self._rp is None or force == 0.0:
            return None
        return (self._Es @ self._rp) * force

    def _prior_dev(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        dX = self._z[:self._n] + self._D @ (u - self._u0)
        if self._fi is not None:
            push = self._push_term(float(u[self._fi]))
            if push is not None:
                dX = dX + push
        return dX

    def prior(self, u: ArrayLike) -> NDArray[np.float64]:
        """The estimate ``[h, w, Fg, Fd]`` of the coming sample before its measurement."""
        return self._x0[:_NOUT] + self._prior_dev(self._safe_u(u))[:_NOUT]

    def prior_state(self, u: ArrayLike) -> NDArray[np.float64]:
        """The whole lifted prior ``X-`` (n,) of the coming sample under input ``u``."""
        return self._x0 + self._prior_dev(self._safe_u(u))

    def update(self, ym: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Use measurement ``ym = [h, w]`` [m, m/s] of the sample whose input is ``u``.

        Returns ``X^ = [h, w, Fg, Fd]`` [m, m/s, N, N] and advances to the next sample. A
        non-finite h or w is gated (prediction only, ``gated_count``).
        """
        h, w = float(ym[0]), float(ym[1])
        if not (math.isfinite(h) and math.isfinite(w)):
            self.gated_count += 1
            return self.predict(u)
        x = self._x
        xu = self._xu
        xu[:] = u
        for i in range(self._m):  # scalar checks: cheaper than numpy on two values
            if not math.isfinite(xu[i]):
                xu[i] = self._u0[i]
        n = self._n
        push = self._push_term(xu[self._fi]) if self._fi is not None else None
        x[:n + self._nd] = self._z
        if push is not None:  # a known push: its input observables (else none to add)
            x[:n] += push
        _, oor = self._measure(h, w, xu[self._it])
        out = self._G @ x
        self._nu, self._z = out[:2], out[6:]
        if self._Es is not None:
            self._rp = self._measure.rbf.copy()
        self._oor = oor
        if oor:
            self.out_of_range_count += 1
        return out[2:6]

    def predict(self, u: ArrayLike) -> NDArray[np.float64]:
        """Step without a measurement; returns ``X-[k]`` and advances to ``k + 1``."""
        uu = self._safe_u(u)
        uc = uu - self._u0
        dX = self._prior_dev(uu)
        z = self._Al @ dX + self._Bl1 @ uc - self._Ev0
        if self._nd:
            z = np.concatenate([z + self._bd * self._z[self._n], self._z[self._n:]])
        self._z = z
        if self._Es is not None:  # the RBFs of the predicted height
            self._rp = self._model.dictionary.rbf([self._x0[0] + dX[0]])[0]
        self._oor = False
        return self._x0[:_NOUT] + dX[:_NOUT]

    def run(self, Ym: ArrayLike, U: ArrayLike, X0: ArrayLike | None = None
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Filter a whole record sample by sample (as ``LiftedObserver.run``).

        Parameters
        ----------
        Ym : array_like, shape (N, 2)
            Measured height [m] and velocity [m/s]; a row with a NaN is predicted.
        U : array_like, shape (N, m)
            Inputs of each sample [N].
        X0 : array_like, shape (4,) or (n,), optional
            First estimate; default the operating point with the first row's measured h, w
            (as ``ObserverRuntime`` starts).

        Returns
        -------
        X : ndarray, shape (N, 4)
        innovations : ndarray, shape (N, 2), NaN where the sample was predicted.

        A record with every measurement and input finite (the usual case) is filtered in
        one pass of array operations (``_run_finite``), the same arithmetic as ``update``
        sample by sample (to rounding); one with gaps goes sample by sample.
        """
        Ym = np.asarray(Ym, dtype=float)
        U = np.asarray(U, dtype=float)
        if (Ym.ndim == 2 and U.ndim == 2 and len(Ym) and Ym.shape == (len(U), 2)
                and U.shape[1] == self._m and np.isfinite(Ym).all() and np.isfinite(U).all()):
            if X0 is None:
                self.reset()
                X0 = self.prior(U[0])
                X0[:2] = Ym[0]
            self.reset(X0, U[0])
            return self._run_finite(Ym, U)
        return filter_record(self, Ym, U, X0)

    def _run_finite(self, Ym: NDArray[np.float64], U: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``update`` over a whole finite record from the current prior (``run``).

        With ``c[k] = G [0; m[k]; u[k]; 1] + G_z [E r(h_m[k-1]) F[k] / F_s; 0]`` formed for
        every sample at once (the measurements and the known pushes do not depend on the
        estimate), an update is ``out[k] = G_z z[k] + c[k]``, ``z[k+1] = out[k][6:]``: the
        only sequential part is the recursion ``z[k+1] = F z[k] + c[k][6:]``.
        """
        n, nd = self._n, self._nd
        na = n + nd
        N = len(Ym)
        d = self._model.dictionary
        lo, hi = self._lo, self._hi
        hc = np.clip(Ym[:, 0], lo, hi)
        g = d.evaluate(hc, Ym[:, 1], U[:, self._it], clamp=False)
        ops = np.column_stack([Ym, g, U, np.ones(N)])
        G = self._G
        Gz = G[:, :na]
        c = ops @ G[:, na:].T
        r = None
        if self._Es is not None:
            r = d.rbf(hc)
            push = np.zeros((N, n))
            F = U[1:, self._fi]
            push[1:] = (r[:-1] @ self._Es.T) * F[:, None]
            if self._rp is not None:  # a prior that carries the RBFs of a sample before
                push[0] = (self._Es @ self._rp) * U[0, self._fi]
            c += push @ Gz[:, :n].T
        Fz = np.ascontiguousarray(Gz[6:])
        cz = c[:, 6:]
        Z = np.empty((N + 1, na))
        z = self._z.copy()
        Z[0] = z
        for k in range(N):
            z = Fz @ z + cz[k]
            Z[k + 1] = z
        out = Z[:-1] @ Gz[:6].T + c[:, :6]
        self._z = Z[-1].copy()
        self._nu = out[-1, :2].copy()
        if r is not None:
            self._rp = r[-1].copy()
        oor = (Ym[:, 0] < lo) | (Ym[:, 0] > hi)
        self.out_of_range_count += int(oor.sum())
        self._oor = bool(oor[-1])
        return out[:, 2:6], out[:, :2]
