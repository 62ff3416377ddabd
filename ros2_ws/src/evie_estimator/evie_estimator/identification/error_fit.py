"""The model's own error, fitted on the held-out parts of the cross-validation.

Each held-out record's observer run (``validation.cross_validate`` with ``held``) gives the
errors ``e = X^ - y`` of the estimates and the innovations ``nu``, beside the filter's own
variances. ``fit_error_model`` fits, per output and per measured channel, the variance model
of ``evie_model.error_model`` by maximum likelihood,

    min_{a, c}  sum_k  log(a p_k + psi_k^T c) + e_k^2 / (a p_k + psi_k^T c),   a, c >= 0

(a Gaussian likelihood, ``p_k`` the filter's own variance; L-BFGS-B from the non-negative
least-squares fit of ``e^2``), then the factor ``kappa`` that makes the
+-2 sigma band hold 95 % of the held-out errors (they are heavier-tailed than a Gaussian),
and the null statistics of the online check's window statistic at a few window lengths: its
mean and variance, and its upper tail (the 99th percentile and the mean excess over it: the
held-out windows are heavier-tailed than any chi^2 of their mean and variance; the shipped
excitation's 99.9th percentile is 1.3 times the scaled chi^2's 1-in-3600 quantile).
The first ``SKIP`` seconds of every held-out part are left out: the observer starts there
from the operating point, a transient the node has once, not every second.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from evie_estimator.observers.model_check import AFTER_REGION, window_statistics
from evie_model.error_model import ErrorModel, feature_matrix

__all__ = ["HeldOutRun", "fit_error_model", "SKIP", "COVERAGE", "CHECK_WINDOWS"]

#: [s] of each held-out part's start left out of the fit (the observer's start-up).
SKIP = 1.0
#: Share of held-out errors the +-2 sigma band is scaled to hold.
COVERAGE = 0.95
#: [s] window lengths the check's null moments are measured at.
CHECK_WINDOWS = (0.25, 0.5, 1.0, 2.0, 4.0)
_MIN_SAMPLES = 200


@dataclass(frozen=True)
class HeldOutRun:
    """One held-out record as its fold's observer estimated it.

    Attributes
    ----------
    y : ndarray, shape (N, 4)
        The truth ``[h, w, Fg, Fd]``.
    estimate : ndarray, shape (N, 4)
        The observer's estimates.
    innovation : ndarray, shape (N, 2)
        Its height and velocity innovations (NaN where a sample was predicted).
    push : ndarray, shape (N,)
        The known external force it was fed [N].
    variance : ndarray, shape (4,)
        The filter's own variance of a fresh estimate [output units^2].
    innovation_variance : ndarray, shape (2,)
        The filter's innovation variance [m^2, m^2/s^2].
    dt : float
        [s].
    out_of_region : ndarray of bool, shape (N,)
        Samples whose measured height lies outside the model's identified region (the
        dictionary's height range): the check counts them apart.
    """

    y: np.ndarray
    estimate: np.ndarray
    innovation: np.ndarray
    push: np.ndarray
    variance: np.ndarray
    innovation_variance: np.ndarray
    dt: float
    out_of_region: np.ndarray | None = None


def _ml_variance(e2: np.ndarray, Phi: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """``a, c >= 0`` of ``var = a p + Phi c`` by Gaussian maximum likelihood (module
    docstring)."""
    scale = max(float(np.mean(e2)), 1e-300)  # in units of the mean square: well conditioned
    e2s = e2 / scale
    A = np.column_stack([p / scale, Phi])
    x0 = scipy.optimize.nnls(A, e2s)[0] + 1e-6
    floor = 1e-9 * float(np.mean(A[:, 0])) if np.mean(A[:, 0]) > 0 else 1e-12

    def nll(x: np.ndarray) -> tuple[float, np.ndarray]:
        v = np.maximum(A @ x, floor)
        return float(np.sum(np.log(v) + e2s / v)), A.T @ (1.0 / v - e2s / v**2)

    res = scipy.optimize.minimize(nll, x0, jac=True, method="L-BFGS-B",
                                  bounds=[(0.0, None)] * A.shape[1])
    x = np.maximum(res.x, 0.0)
    return float(x[0]), x[1:] * scale


def fit_error_model(runs: Sequence[HeldOutRun]) -> ErrorModel | None:
    """The error model of one form from its held-out runs (module docstring); None when
    they hold too few samples (fewer than 200 past each part's start) to fit it."""
    rows = []
    for r in runs:
        skip = int(round(SKIP / r.dt))
        n = len(r.y)
        if n <= skip + 2:
            continue
        Phi = feature_matrix(r.estimate, r.push, r.dt)
        ok = np.all(np.isfinite(r.innovation), axis=1) & np.all(np.isfinite(r.estimate), axis=1)
        ok[:skip] = False
        rows.append((r, Phi, ok))
    total = sum(int(ok.sum()) for _, _, ok in rows)
    if total < _MIN_SAMPLES:
        return None
    Phi = np.vstack([P[ok] for _, P, ok in rows])
    err = np.vstack([(r.estimate - r.y)[ok] for r, _, ok in rows])
    pvar = np.vstack([np.broadcast_to(r.variance, (int(ok.sum()), 4)) for r, _, ok in rows])
    nu = np.vstack([r.innovation[ok] for r, _, ok in rows])
    svar = np.vstack([np.broadcast_to(r.innovation_variance, (int(ok.sum()), 2))
                      for r, _, ok in rows])
    out_coef, out_a, scale, widths = np.zeros((4, Phi.shape[1])), np.ones(4), np.ones(4), []
    for j in range(4):
        out_a[j], out_coef[j] = _ml_variance(err[:, j] ** 2, Phi, pvar[:, j])
        sigma = np.sqrt(np.maximum(out_a[j] * pvar[:, j] + Phi @ out_coef[j], 1e-300))
        zq = float(np.quantile(np.abs(err[:, j]) / sigma, COVERAGE))
        scale[j] = zq / 2.0 if zq > 0 else 1.0
        rms = float(np.sqrt(np.mean(err[:, j] ** 2)))
        widths.append(float(np.median(4.0 * scale[j] * sigma) / rms) if rms > 0 else math.nan)
    fits = [_ml_variance(nu[:, i] ** 2, Phi, svar[:, i]) for i in range(2)]
    in_b = np.array([f[0] for f in fits])
    in_coef = np.vstack([f[1] for f in fits])
    summary = {"samples": int(total), "coverage": COVERAGE, "width_over_rms": widths}
    em = ErrorModel(out_coef, out_a, scale, in_coef, in_b, {}, summary)
    return ErrorModel(out_coef, out_a, scale, in_coef, in_b, _check_null(rows, em), summary)


def _check_null(rows: list, em: ErrorModel) -> dict:
    """The check's window statistic on the held-out innovations normalised by ``em``: its
    mean and variance at each of ``CHECK_WINDOWS`` (in samples)."""
    dt = rows[0][0].dt
    z_runs = []
    for r, Phi, ok in rows:
        s = em.innovation_filter * r.innovation_variance[None, :] + Phi @ em.innovation_coef.T
        z = r.innovation / np.sqrt(s)
        oor = np.zeros(len(z), bool) if r.out_of_region is None else r.out_of_region
        z_runs.append((z[ok], oor[ok]))
    windows, means, variances, q99s, tails = [], [], [], [], []
    for seconds in CHECK_WINDOWS:
        w = max(3, int(round(seconds / dt)))
        after = int(round(AFTER_REGION / dt))
        stats = np.concatenate([window_statistics(z, w, oor, after) for z, oor in z_runs])
        if stats.size < 10:
            continue
        q99 = float(np.quantile(stats, 0.99))
        windows.append(w)
        means.append(float(stats.mean()))
        variances.append(float(stats.var()))
        q99s.append(q99)
        tails.append(max(float(np.mean(stats[stats > q99] - q99)), 1e-9 * q99))
    if not windows:
        return {}
    return {"windows": windows, "mean": means, "var": variances, "q99": q99s, "tail": tails}
