"""N observer runtimes on one estimator design, stepped at once as arrays over runs. ROS-free.

The twin of :class:`~evie_estimator.observers.runtime.ObserverRuntime` in a lockstep loop
where every sample is measured and its inputs are in when it is filtered (``simulate``'s
order: the truth's external force, the measurement, then the command answering it): each
sample of each run is filtered at once, as the runtime filters it, and gives the estimate
the runtime would publish, with what the runtime adds to it:

- the filter's update: the dictionary observer's (:class:`~.dictionary_observer.
  DictionaryObserver`: the observables of the measured height, velocity and thrust, the
  known push's input observables, one product with its step matrix) or the lifted
  observer's (:class:`~.lifted_observer.LiftedObserver`), as one matrix product over the
  runs; each run's first sample is filtered by the estimator itself (its reset from the
  operating point and the measured h, w);
- the bands (:class:`~.trust.EstimateTrust`): the features of the previous estimates and
  the push, the error model's variances, the standard deviations;
- the windowed model check (:class:`~.model_check.ModelCheck`): its running sums, updated in
  the same order, the unjudged samples after one out of the region, the warm-up;
- the status: MISMATCH while the check is in alarm, DEGRADED for an innovation above the
  threshold or an update out of the dictionary's height range, else OK.

What it does not do, and tells the loop so that it can give such a run to the one-at-a-time
path: a measurement the runtime drops (outside the observer's height or velocity range, not
finite; :meth:`BatchedObserver.unusable`), which the runtime answers with a prediction and
then STALE estimates; and a sample the measurement gate
(:class:`~.measurement_gate.MeasurementGate`) would not simply keep (``gated``, after each
update): a suspect spike or a stuck reading. While the gate keeps every sample its state is
the recent height innovations, the push window and the run of equal heights; :class:`_GatePass`
keeps those as arrays and tells the first sample it would hold.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_estimator.observers.dictionary_observer import DictionaryObserver
from evie_estimator.observers.inputs import ModelInput
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_estimator.observers.measurement_gate import MEDIAN_ABS, GateConfig
from evie_estimator.observers.model_check import CLIP, ModelCheck, input_band, tau_squares
from evie_estimator.observers.runtime import RuntimeConfig
from evie_model.error_model import AFTER_PUSH, FEATURES, feature_rows
from evie_model.status import Status

__all__ = ["BatchedObserver", "BatchedCheck", "estimator_support"]

FloatArray = NDArray[np.float64]


def _rows(A: FloatArray, M: FloatArray) -> FloatArray:
    """``A @ M.T``, each row by the same loop whatever the number of rows (einsum, not
    BLAS, whose kernels for a matrix of N rows may sum a row otherwise than for N + 1): a
    run's numbers do not depend on the batch it is in."""
    return np.einsum("nk,jk->nj", A, M)


def estimator_support(estimator: Any) -> str:
    """Why a batch cannot run this estimator ("" when it can): the physics EKF's gains
    change from sample to sample."""
    if isinstance(estimator, DictionaryObserver | LiftedObserver):
        return ""
    return f"estimator {type(estimator).__name__}"


class BatchedCheck:
    """:class:`~.model_check.ModelCheck` of N runs that started together (one update per
    sample each, so the window's count and index are the same for all)."""

    def __init__(self, check: ModelCheck, n: int) -> None:
        self.samples, self.threshold = check.samples, check.threshold
        self._after = check._after
        self._warmup = check._warmup
        W = self.samples
        self._zh, self._zw = np.zeros((W, n)), np.zeros((W, n))
        self._out = np.zeros((W, n), dtype=bool)
        self._s = [np.zeros(n) for _ in range(5)]
        self._n_out = np.zeros(n, dtype=np.int64)
        self._unjudged = np.zeros(n, dtype=np.int64)
        self._i = 0
        self._count = 0  # samples in the window
        self.statistic = np.zeros(n)
        self.alarm = np.zeros(n, dtype=bool)

    @property
    def ready(self) -> bool:
        """Past the warm-up (every run alike)."""
        return self._i >= self._warmup

    @property
    def ratio(self) -> FloatArray:
        """``T / threshold`` of the last update."""
        if self.threshold > 0:
            return self.statistic / self.threshold
        return np.full_like(self.statistic, math.inf)

    def update(self, z_h: FloatArray, z_w: FloatArray, out_of_region: NDArray[np.bool_]
               ) -> NDArray[np.bool_]:
        """One filtered sample of every run (``ModelCheck.update``, element by element)."""
        cap = math.sqrt(CLIP)
        self._unjudged = np.where(out_of_region, self._after + 1, self._unjudged)
        judged = self._unjudged == 0
        self._unjudged = np.maximum(0, self._unjudged - 1)
        with np.errstate(invalid="ignore"):
            zh = np.where(np.isfinite(z_h) & judged, np.clip(z_h, -cap, cap), 0.0)
            zw = np.where(np.isfinite(z_w) & judged, np.clip(z_w, -cap, cap), 0.0)
        s, i, W = self._s, self._i, self.samples
        slot = i % W
        s[0] += zh
        s[1] += zw
        s[2] += i * zh
        s[3] += i * zw
        s[4] += zh * zh + zw * zw
        self._n_out += out_of_region
        n = self._count + 1
        if n > W:  # the sample of W updates ago leaves the window
            oh, ow = self._zh[slot], self._zw[slot]
            j = i - W
            s[0] -= oh
            s[1] -= ow
            s[2] -= j * oh
            s[3] -= j * ow
            s[4] -= oh * oh + ow * ow
            self._n_out -= self._out[slot]
            n -= 1
        self._zh[slot], self._zw[slot], self._out[slot] = zh, zw, out_of_region
        self._count = n
        self._i += 1
        centre = i - (n - 1) / 2.0
        th, tw = s[2] - centre * s[0], s[3] - centre * s[1]
        trend = (th * th + tw * tw) / tau_squares(n) if n > 1 else 0.0
        self.statistic = np.maximum(0.0, s[4] - (s[0] * s[0] + s[1] * s[1]) / n - trend)
        if self._i >= self._warmup:
            self.alarm = (self._n_out >= W) | (self.statistic > self.threshold)
        else:
            self.alarm = np.zeros_like(self.alarm)
        return self.alarm


class _GatePass:
    """Whether the measurement gate keeps each run's sample, while it has kept all of them
    (``MeasurementGate.filter`` with no suspect held, no stuck run, no change in progress:
    its scales from the last ``scale_window`` height innovations and the push window, ``q``
    against ``spike_gate``, equal heights in a row)."""

    def __init__(self, config: GateConfig, n: int) -> None:
        self.config = config
        self._sizes = np.zeros((n, config.scale_window))
        self._count = 0
        self._force = np.full(n, math.nan)
        self._push_until = np.full(n, -1, dtype=np.int64)
        self._last_h = np.full(n, math.nan)
        self._same = np.zeros(n, dtype=np.int64)

    def keeps(self, stamp_ns: int, h: FloatArray, nu: FloatArray, force: FloatArray | None
              ) -> NDArray[np.bool_]:
        """The runs whose sample stamped ``stamp_ns`` (height ``h`` [m], innovation ``nu``
        (N, 2)) the gate keeps whole; ``force`` [N] the known external force (None: no
        stream)."""
        cfg = self.config
        if force is not None:
            with np.errstate(invalid="ignore"):
                opens = (np.abs(force - self._force) > cfg.push_change) | (
                    np.isnan(self._force) & (np.abs(force) > cfg.push_change))
            opens &= np.isfinite(force)
            self._push_until[opens] = stamp_ns + round(cfg.push_hold * 1e9)
            self._force = np.where(np.isfinite(force), force, self._force)
        least = np.where(stamp_ns <= self._push_until, cfg.push_scale, 1.0)
        size_h = np.abs(nu[:, 0]) / cfg.height_sigma
        if self._count:
            height = np.median(self._sizes[:, :min(self._count, cfg.scale_window)],
                               axis=1) / MEDIAN_ABS
        else:
            height = np.ones(len(h))
        s_h = np.maximum(least, height)
        s_w = np.maximum(least, np.minimum(height, cfg.push_scale))
        q = (size_h / s_h) ** 2 + (np.abs(nu[:, 1]) / cfg.velocity_sigma / s_w) ** 2
        same = np.abs(h - self._last_h) <= cfg.stuck_tolerance
        self._same = np.where(same, self._same + 1, 1)
        self._last_h = h.copy()
        keep = ~((cfg.stuck_samples > 0) & (self._same >= cfg.stuck_samples))
        if self._count and cfg.spike_gate > 0.0:  # the first sample is kept as it comes
            keep &= q <= cfg.spike_gate
        self._sizes[:, self._count % cfg.scale_window] = size_h
        self._count += 1
        return keep


class BatchedObserver:
    """The observer runtimes of N runs on one design (module docstring).

    Parameters
    ----------
    runtime : ObserverRuntime
        A fresh runtime of the design (its estimator, configuration, known-force stream and
        error model): the template every run follows.
    n : int
        Runs.

    Raises
    ------
    ValueError
        An estimator a batch cannot run (:func:`estimator_support`).
    """

    def __init__(self, runtime: Any, n: int) -> None:
        obs = runtime.observer
        why = estimator_support(obs)
        if why:
            raise ValueError(why)
        self._obs, self.n = obs, n
        self.config: RuntimeConfig = runtime.config
        self.external = runtime.input_gate.external is not None
        names = tuple(obs.inputs)
        self._kinds = [ModelInput(x) for x in names]
        self._u0 = np.asarray(obs.u0, dtype=float)
        self._i_push = names.index("external_force") if "external_force" in names else None
        self._dictionary = isinstance(obs, DictionaryObserver)
        self._terms()
        trust = runtime.trust
        self._em = trust._em
        self._var0 = obs.variance(0)
        self._s = np.asarray(obs.innovation_variance, dtype=float)
        self._decay = math.exp(-float(obs.dt) / AFTER_PUSH)
        self._psi = np.zeros((n, len(FEATURES)))
        self._prev: FloatArray | None = None
        self._before: FloatArray | None = None
        self.check = BatchedCheck(trust.check, n)
        self._band = input_band(self.config.check, names, self.config.thrust_coefficient)
        self._Z: FloatArray | None = None
        self._RP: FloatArray | None = None
        self._gate = _GatePass(self.config.gate, n)
        self._k = 0
        #: The runs whose last sample the measurement gate would not have kept whole.
        self.gated = np.zeros(n, dtype=bool)

    def _terms(self) -> None:
        """What one update multiplies, read from the estimator (its ``update`` is the twin
        of :meth:`_update`)."""
        o = self._obs
        self._G = o._G
        self._Sinv = o._Sinv
        if self._dictionary:
            self._n_x = o._n
            self._fi, self._it, self._Es = o._fi, o._it, o._Es
            self._dict = o.model.dictionary
            self._q = self._dict.n_rbf
        else:
            self._c = o._c

    def inputs(self, voltage: FloatArray, force: FloatArray) -> FloatArray:
        """The estimator's input of every run's sample, (N, m): the thrust ``k_T V^2`` of
        the command answering the sample before (NaN: none yet, the operating point's) and
        the known external force of the sample (0 without a stream)."""
        self._known = np.asarray(force, dtype=float)  # the gate's push window reads it
        u = np.tile(self._u0, (self.n, 1))
        kt = self.config.thrust_coefficient
        for j, kind in enumerate(self._kinds):
            if kind is ModelInput.EXTERNAL_FORCE:
                u[:, j] = force if self.external else 0.0
                continue
            value = kt * voltage * voltage if kind is ModelInput.THRUST else voltage
            u[:, j] = np.where(np.isfinite(voltage), value, u[:, j])
        return u

    def unusable(self, h: FloatArray, w: FloatArray) -> NDArray[np.bool_]:
        """The measurements the runtime would drop (outside its ranges, not finite)."""
        lo_h, hi_h = self.config.height_range
        lo_w, hi_w = self.config.velocity_range
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(h) & np.isfinite(w) & (lo_h <= h) & (h <= hi_h) & (lo_w <= w)
                  & (w <= hi_w))
        return ~ok

    def _first(self, h: FloatArray, w: FloatArray, u: FloatArray
               ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Every run's first sample, filtered by the estimator itself (as the runtime
        starts: the operating point's prior with the measured h, w)."""
        obs = self._obs
        X, NU = np.empty((self.n, 4)), np.empty((self.n, 2))
        oor = np.zeros(self.n, dtype=bool)
        Z, RP = [], []
        for i in range(self.n):
            obs.reset()
            X0 = obs.prior(u[i])
            X0[:2] = (h[i], w[i])
            obs.reset(X0, u[i])
            X[i] = obs.update((float(h[i]), float(w[i])), u[i])
            NU[i] = obs.innovation
            snap = obs.snapshot()
            Z.append(snap[0])
            if self._dictionary:
                RP.append(snap[1] if snap[1] is not None else np.zeros(self._q))
                oor[i] = bool(obs.out_of_range)
        self._Z = np.array(Z)
        if self._dictionary and self._Es is not None:
            self._RP = np.array(RP)
        return X, NU, oor

    def _update(self, h: FloatArray, w: FloatArray, u: FloatArray
                ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Every run's update (the estimator's ``update``, over the runs)."""
        n = self.n
        if not self._dictionary:
            out = _rows(np.hstack([self._Z, h[:, None], w[:, None], u]), self._G) + self._c
            self._Z = out[:, 6:]
            return out[:, 2:6], out[:, :2], np.zeros(n, dtype=bool)
        Z = self._Z
        if self._fi is not None and self._Es is not None:
            push = _rows(self._RP, self._Es) * u[:, self._fi][:, None]
            Z = Z.copy()
            Z[:, :self._n_x] += push
        g, r, clamped = self._dict.measure_rows(h, w, u[:, self._it])
        cols = [Z, h[:, None], w[:, None], g]
        out = _rows(np.hstack([*cols, u, np.ones((n, 1))]), self._G)
        self._Z = out[:, 6:]
        if self._Es is not None:
            self._RP = r
        return out[:, 2:6], out[:, :2], clamped

    def update(self, h: FloatArray, w: FloatArray, u: FloatArray
               ) -> tuple[FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
        """Filter every run's measurement ``(h, w)`` [m, m/s] of the coming sample with its
        input ``u`` (:meth:`inputs`).

        Returns
        -------
        X : ndarray, shape (N, 4)
            The estimates ``[h, w, Fg, Fd]``.
        std : ndarray, shape (N, 4)
            Their standard deviations.
        status : ndarray of int, shape (N,)
            ``Status`` values.
        check : ndarray, shape (N,)
            The model check's ratio (0 in its warm-up).
        """
        first = self._Z is None
        X, NU, oor = (self._first if first else self._update)(h, w, u)
        nis = np.einsum("ni,ij,nj->n", NU, self._Sinv, NU)
        force = self._known if self.external else None
        stamp = round(self._k * float(self._obs.dt) * 1e9)
        self.gated = ~self._gate.keeps(stamp, h, NU, force)
        self._k += 1
        # the bands (EstimateTrust.on_update)
        prev = X if self._prev is None else self._prev
        before = prev if self._before is None else self._before
        push = u[:, self._i_push] if self._i_push is not None else np.zeros(self.n)
        feature_rows(prev, before, push, self._decay, self._psi)
        s = self._s
        if self._em is not None:
            s = self._em.innovation_variances(self._psi, s)
            var = self._em.output_variances(self._psi, self._var0)
        else:
            var = np.broadcast_to(self._var0, (self.n, 4))
        z = NU / np.sqrt(s)
        std = np.sqrt(var)
        self._before, self._prev = prev, X
        band = self._band  # outside the identified voltages: not judged (outside_voltage)
        outside = oor if band is None else oor | ~((band[1] <= u[:, band[0]])
                                                   & (u[:, band[0]] <= band[2]))
        alarm = self.check.update(z[:, 0], z[:, 1], outside)
        bad = (nis > self.config.innovation_threshold) | oor
        status = np.where(alarm, int(Status.MISMATCH),
                          np.where(bad, int(Status.DEGRADED), int(Status.OK)))
        check = self.check.ratio if self.check.ready else np.zeros(self.n)
        return X, std, status, check
