"""The EDMDc sums of every cross-validation fold from one pass over the records.

A fold's fit (``dictionary_fit.identify_dictionary`` on its training records) needs, for one
dictionary, the normal equations of its steps (``dictionary_fit.NormalEquations``: the Gram
matrix of the centred and scaled regressors ``Z = [dX, du, dv]`` and targets ``Y = dX+``),
its operating point (the mean lifted state and input over its samples) and its sensor-noise
basis (``dictionary_fit.sensor_noise_basis``: the mean of ``j j^T`` of the dictionary's
Jacobian). Every one of these is a sum over samples or steps, and the training sets of five
folds overlap four fifths, so instead of lifting and summing each fold's records (five
passes), the records are lifted once and summed over the pieces between every fold's
boundaries (``Fold.spans``); a fold's sums are then the sum of its pieces.

The sums are taken about a reference (the mean over all records), so that centring on the
fold's own operating point ``c`` is a small correction, exact to rounding:

    sum (a - c)(a - c)^T = S - s d^T - d s^T + n d d^T,    d = c - ref,

with ``S``, ``s`` the sums of ``a - ref`` and ``n`` their count; ``std`` follows from the
diagonal about ``c`` as ``numpy.std`` computes it (about the steps' own mean).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_estimator.identification.dictionary_fit import NormalEquations, lift_records
from evie_model.dictionary import RbfDictionary
from evie_model.dictionary_model import DictionaryModel
from evie_model.lifted import OUTPUTS

__all__ = ["FoldSums", "fold_sums"]

FloatArray = NDArray[np.float64]


@dataclass
class _Sums:
    """Sums over a set of steps ``a = [X[k], u[k+1], v[k+1], X[k+1]] - ref`` and of samples
    ``b = [X, u] - ref`` with the Jacobian products ``jh jh^T``, ``jw jw^T``."""

    steps: int
    a: FloatArray
    aa: FloatArray
    samples: int
    b: FloatArray
    jh: FloatArray
    jw: FloatArray

    def __iadd__(self, other: _Sums) -> _Sums:
        self.steps += other.steps
        self.a = self.a + other.a
        self.aa = self.aa + other.aa
        self.samples += other.samples
        self.b = self.b + other.b
        self.jh = self.jh + other.jh
        self.jw = self.jw + other.jw
        return self


class FoldSums:
    """One fold's normal equations, operating point and sensor-noise basis for one
    dictionary (from ``_Sums``), from which the model of every ridge follows."""

    def __init__(self, sums: _Sums, ref: FloatArray, n: int, m: int) -> None:
        q = sums.a.size - 2 * n - m  # input observables
        self.x0 = ref[:n] + sums.b[:n] / sums.samples
        self.u0 = ref[n:n + m] + sums.b[n:n + m] / sums.samples
        ref_a = np.concatenate([ref[:n], ref[n:n + m], ref[n + m:], ref[:n]])
        mean_a = sums.a / sums.steps
        v0 = ref_a[n + m:n + m + q] + mean_a[n + m:n + m + q]
        c = np.concatenate([self.x0, self.u0, v0, self.x0])
        d = c - ref_a
        about = (sums.aa - np.outer(sums.a, d) - np.outer(d, sums.a)
                 + sums.steps * np.outer(d, d))
        mean = mean_a - d
        std = np.sqrt(np.clip(np.diag(about) / sums.steps - mean**2, 0.0, None))
        std = np.where(std > 0, std, 1.0)
        p = n + m + q
        sz, sy = std[:p], std[p:]
        self.eq = NormalEquations(
            gram=about[:p, :p] / np.outer(sz, sz), cross=about[:p, p:] / np.outer(sz, sy),
            yy=about[p:, p:] / np.outer(sy, sy), count=sums.steps, sz=sz, sy=sy, v0=v0, n=n,
            m=m)
        self.R = (sums.jh / sums.samples, sums.jw / sums.samples)

    def model(self, d: RbfDictionary, ridge: float, dt: float, inputs: tuple[str, ...]
              ) -> tuple[DictionaryModel, float]:
        """The fold's model for ``ridge`` (``identify_dictionary`` on the fold, with Q from
        the sums) and the spectral radius of its LS fit."""
        W, rho = self.eq.solve(ridge)
        Al, D, E = self.eq.unscaled(W)
        model = DictionaryModel(dt=dt, inputs=inputs, outputs=OUTPUTS, dictionary=d, Al=Al,
                                Bl=Al @ D, D=D, u0=self.u0, x0=self.x0, E=E, v0=self.eq.v0,
                                Q=self.eq.residual_covariance(W), R_height=self.R[0],
                                R_velocity=self.R[1])
        return model, rho


class _Lifted:
    """Records lifted by one dictionary, as step and sample rows about a reference."""

    def __init__(self, d: RbfDictionary, records: Sequence[Any], inputs: tuple[str, ...]):
        it = inputs.index("thrust")
        fi = inputs.index("external_force") if "external_force" in inputs else None
        Xs, us = lift_records(records, d, inputs)
        self.n, self.m = Xs[0].shape[1], us[0].shape[1]
        vs = [d.input_observables(X[:-1, 0], u[1:, fi]) if d.input_size and len(X) > 1
              else np.zeros((max(len(X) - 1, 0), d.input_size)) for X, u in zip(Xs, us,
                                                                                 strict=True)]
        ref_x, ref_u = np.vstack(Xs).mean(axis=0), np.vstack(us).mean(axis=0)
        v_all = np.vstack(vs)
        ref_v = v_all.mean(axis=0) if len(v_all) else np.zeros(d.input_size)
        self.ref = np.concatenate([ref_x, ref_u, ref_v])
        self.steps = [np.hstack([X[:-1] - ref_x, u[1:] - ref_u, v - ref_v, X[1:] - ref_x])
                      for X, u, v in zip(Xs, us, vs, strict=True)]
        self.samples = [np.hstack([X - ref_x, u - ref_u]) for X, u in zip(Xs, us, strict=True)]
        self.jacobians = []
        for r, u in zip(records, us, strict=True):
            J = d.jacobian(r.y[:, 0], r.y[:, 1], u[:, it])
            N = len(r)
            jh = np.hstack([np.ones((N, 1)), np.zeros((N, 1)), J[:, :, 0]])
            jw = np.hstack([np.zeros((N, 1)), np.ones((N, 1)), J[:, :, 1]])
            self.jacobians.append((jh, jw))

    def sums(self, i: int, steps: tuple[int, int], samples: tuple[int, int]) -> _Sums:
        """The sums of record ``i``'s steps ``steps[0]:steps[1]`` and samples
        ``samples[0]:samples[1]``."""
        a = self.steps[i][steps[0]:steps[1]]
        b = self.samples[i][samples[0]:samples[1]]
        jh, jw = (j[samples[0]:samples[1]] for j in self.jacobians[i])
        return _Sums(len(a), a.sum(axis=0), a.T @ a, len(b), b.sum(axis=0), jh.T @ jh,
                     jw.T @ jw)


def _pieces(edges: set[int]) -> list[tuple[int, int]]:
    cuts = sorted(edges)
    return [(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True) if hi > lo]


def fold_sums(d: RbfDictionary, records: Sequence[Any], folds: Sequence[Any],
              inputs: tuple[str, ...]) -> list[FoldSums]:
    """Each fold's ``FoldSums`` for dictionary ``d``: from one pass over ``records`` when the
    folds carry their ``spans`` into them (``validation.make_folds``), else from each fold's
    training records."""
    if not all(f.spans for f in folds):
        out = []
        for f in folds:
            parts = [r for r in f.train if len(r) >= 2]
            lifted = _Lifted(d, parts, inputs)
            total = _Sums(0, 0.0, 0.0, 0, 0.0, 0.0, 0.0)
            for i, r in enumerate(parts):
                total += lifted.sums(i, (0, len(r) - 1), (0, len(r)))
            out.append(FoldSums(total, lifted.ref, lifted.n, lifted.m))
        return out
    lifted = _Lifted(d, records, inputs)
    step_edges: dict[int, set[int]] = {}
    sample_edges: dict[int, set[int]] = {}
    for f in folds:
        for i, lo, hi in f.spans:
            step_edges.setdefault(i, set()).update((lo, hi - 1))
            sample_edges.setdefault(i, set()).update((lo, hi))
    step_pieces = {i: {p: lifted.sums(i, p, (0, 0)) for p in _pieces(e)}
                   for i, e in step_edges.items()}
    sample_pieces = {i: {p: lifted.sums(i, (0, 0), p) for p in _pieces(e)}
                     for i, e in sample_edges.items()}
    out = []
    for f in folds:
        total = _Sums(0, 0.0, 0.0, 0, 0.0, 0.0, 0.0)
        for i, lo, hi in f.spans:
            for (a, b), s in step_pieces[i].items():
                if lo <= a and b <= hi - 1:
                    total += s
            for (a, b), s in sample_pieces[i].items():
                if lo <= a and b <= hi:
                    total += s
        out.append(FoldSums(total, lifted.ref, lifted.n, lifted.m))
    return out
