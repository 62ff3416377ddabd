"""MIMO subspace identification (N4SID, Van Overschee & De Moor) with memory linear in N.

Model identified (deviation coordinates around the operating point ``u0``, ``y0``)::

    x[k+1] = A x[k] + B (u[k] - u0) + w[k]
    y[k] - y0 = C x[k] + D (u[k] - u0) + v[k],      E[[w; v][w; v]^T] = [[Q, S], [S^T, R]]

Algorithm (Van Overschee & De Moor, *Subspace Identification for Linear Systems*, 1996):

1. Centre and scale each channel; stack the block-Hankel matrix H = [Uf; Up; Yp; Yf] of
   2i block rows (i = horizon) with one column per time window, experiment by experiment, so
   no column straddles two experiments.
2. Accumulate the R factor of the QR decomposition of H^T chunk by chunk
   (R <- qr([R; H_chunk^T]), by LAPACK dtpqrt): only a chunk x p block and R are held at
   once, p = 2 i (m + l),
   so memory is linear in N and no N x N (or N x p) matrix is ever formed. L = R^T / sqrt(j)
   is the LQ factor of H: every projection below is a product of blocks of L.
3. Oblique projection O_i = Yf /_Uf Wp = Lw Wp (one triangular solve, as Uf comes first),
   weighted SVD (N4SID, MOESP or CVA weights), order from the singular values,
   Gamma_i = U_1 S_1^(1/2).
4. ``algorithm="states"`` (default; their Algorithm 1, as SIPPY and nfoursid): the state
   estimate x(t) = Gamma_i^+ Lw w_p(t) of every past window w_p(t) (a second, chunked pass
   over the data), then [x(t+1); y(t)] = [A B; C D] [x(t); u(t)] + residual by least squares
   on the R factor of [x(t), u(t), x(t+1), y(t)].
   ``algorithm="robust"`` (their robust combined algorithm, sec. 4.3.3 and subid.m): A, C
   from [Gamma_(i-1)^+ Z_(i+1); Y_(i|i)] = [A; C] Gamma_i^+ Z_i + K Uf + residual,
   Z_i = Yf / [Wp; Uf]; then Gamma_i rebuilt from A, C and B, D from the same equation with
   K expressed through B and D. D = 0 without feedthrough in both.
5. Q, S, R from the residuals; optional stability by Maciejowski's shifted observability
   matrix; per-experiment initial state by least squares.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dtpqrt, dtrcon

from evie_estimator.errors import (
    ConstantInputError,
    DataShapeError,
    DataTooShortError,
    IllConditionedError,
    NonFiniteDataError,
    OrderTooHighError,
)
from evie_model.linsys import estimate_initial_state, observability_matrix, simulate

__all__ = ["N4SIDResult", "n4sid", "auto_horizon", "select_order", "WEIGHTINGS", "ALGORITHMS"]

WEIGHTINGS = ("n4sid", "moesp", "cva")
ALGORITHMS = ("states", "robust")

# Relative singular-value level below which a direction counts as numerically absent. Data are
# scaled to unit variance, so 1e-10 sits far above rounding (~1e-15) and far below any real
# signal or noise component.
_RANK_TOL = 1e-10
# Columns of the block-Hankel matrix per row, at least: fewer and the projections are mostly
# estimation noise.
_MIN_COLUMNS_PER_ROW = 2
# Horizon chosen when none is given (capped by the data length, raised for high orders).
_DEFAULT_HORIZON = 10


@dataclass(frozen=True, eq=False)
class N4SIDResult:
    """An identified model, in deviation coordinates and unscaled SI units.

    Attributes
    ----------
    A, B, C, D : ndarray, shapes (n, n), (n, m), (l, n), (l, m)
        ``x[k+1] = A x[k] + B (u[k] - u0)``, ``y[k] = y0 + C x[k] + D (u[k] - u0)``.
    u0, y0 : ndarray, shapes (m,), (l,)
        Operating point the data were centred on (zeros without centring).
    u_scale, y_scale : ndarray, shapes (m,), (l,)
        Per-channel scales used during the fit (already undone in A..D, Q, R, S).
    Q, R, S : ndarray, shapes (n, n), (l, l), (n, l)
        Covariances of process noise w, output noise v and their cross term, from residuals.
    x0 : tuple of ndarray, shape (n,) each
        Least-squares initial state of each experiment.
    singular_values : ndarray, shape (l i,)
        Of the weighted oblique projection; the order is read from their gap.
    order, horizon : int
    feedthrough : bool
        Whether D was estimated (otherwise D = 0).
    weighting, algorithm : str
        One of ``WEIGHTINGS``, one of ``ALGORITHMS``.
    stability_enforced : bool
        True when the least-squares A was unstable and was replaced by a stable estimate.
    n_samples : tuple of int
        Samples per experiment.
    n_columns : int
        Block-Hankel columns used (sum over experiments of N_e - 2 i + 1).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    u0: np.ndarray
    y0: np.ndarray
    u_scale: np.ndarray
    y_scale: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    x0: tuple[np.ndarray, ...]
    singular_values: np.ndarray
    order: int
    horizon: int
    feedthrough: bool
    weighting: str
    stability_enforced: bool
    n_samples: tuple[int, ...]
    n_columns: int
    algorithm: str = "states"
    info: dict = field(default_factory=dict)

    @property
    def spectral_radius(self) -> float:
        """Largest eigenvalue modulus of A (below 1 for a stable model)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Free-run simulation in absolute SI coordinates.

        Parameters
        ----------
        u : ndarray, shape (N, m)
            Absolute inputs (SI).
        x0 : ndarray, shape (n,), optional
            Initial latent state (deviation coordinates); zero when omitted.

        Returns
        -------
        ndarray, shape (N, l): absolute outputs ``y0 + C x + D (u - u0)``.
        """
        u = np.asarray(u, dtype=float)
        return self.y0 + simulate(self.A, self.B, self.C, self.D, u - self.u0, x0)


def _as_experiments(u, y) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Normalise one array or a sequence of arrays per side into lists of 2-D float arrays."""
    single = isinstance(u, np.ndarray)
    if single != isinstance(y, np.ndarray):
        raise DataShapeError(
            "pass u and y both as arrays (one experiment) or both as lists (one per experiment)"
        )
    us = [u] if single else list(u)
    ys = [y] if single else list(y)
    if not us:
        raise DataShapeError("no experiments given: pass arrays u (N, m) and y (N, l)")
    if len(us) != len(ys):
        raise DataShapeError(
            f"{len(us)} input experiments but {len(ys)} output experiments: pass one y per u"
        )
    out_u, out_y = [], []
    for e, (ue, ye) in enumerate(zip(us, ys, strict=True)):
        ue = np.asarray(ue, dtype=float)
        ye = np.asarray(ye, dtype=float)
        ue = ue[:, None] if ue.ndim == 1 else ue
        ye = ye[:, None] if ye.ndim == 1 else ye
        if ue.ndim != 2 or ye.ndim != 2:
            raise DataShapeError(
                f"experiment {e}: u and y must be 2-D (samples x channels), "
                f"got shapes {ue.shape} and {ye.shape}"
            )
        if ue.shape[0] != ye.shape[0]:
            raise DataShapeError(
                f"experiment {e}: u has {ue.shape[0]} samples but y has {ye.shape[0]}: "
                "resample both onto the same time base"
            )
        if ue.shape[1] == 0:
            raise DataShapeError("no input channels: this N4SID needs at least one input")
        if out_u and (ue.shape[1], ye.shape[1]) != (out_u[0].shape[1], out_y[0].shape[1]):
            raise DataShapeError(
                f"experiment {e} has {ue.shape[1]} inputs and {ye.shape[1]} outputs, "
                f"experiment 0 has {out_u[0].shape[1]} and {out_y[0].shape[1]}"
            )
        for name, arr in (("u", ue), ("y", ye)):
            bad = ~np.isfinite(arr)
            if bad.any():
                k, ch = np.argwhere(bad)[0]
                raise NonFiniteDataError(
                    f"experiment {e}: {name}[{k}, {ch}] = {arr[k, ch]} ({int(bad.sum())} "
                    "non-finite samples): drop or interpolate them, or split the experiment "
                    "at the gap"
                )
        out_u.append(ue)
        out_y.append(ye)
    return out_u, out_y


def auto_horizon(n_samples: Sequence[int], m: int, ny: int, max_order: int) -> int:
    """Horizon i (block rows of past and future) chosen from the data size and order.

    ``i = max(ceil(max_order / l) + 1, 10)``, lowered while the block-Hankel matrix would have
    fewer than ``2 * 2 i (m + l)`` columns or an experiment fewer than 2 i samples; never
    below ``ceil(max_order / l) + 1``, the least that lets Gamma_(i-1) hold ``max_order``
    states.

    Raises
    ------
    DataTooShortError
        When even the least horizon does not fit the data.
    """
    i_min = math.ceil(max_order / ny) + 1
    for i in range(max(i_min, _DEFAULT_HORIZON), i_min - 1, -1):
        if _horizon_fits(n_samples, m, ny, i):
            return i
    raise DataTooShortError(
        f"{sum(n_samples)} samples in {len(n_samples)} experiment(s) (shortest "
        f"{min(n_samples)}) are too few for order {max_order} with {ny} outputs: the least "
        f"horizon {i_min} needs experiments of at least {2 * i_min} samples and "
        f"{_min_columns(m, ny, i_min)} block-Hankel columns in total; record longer "
        "experiments or lower the order"
    )


def _min_columns(m: int, ny: int, i: int) -> int:
    return _MIN_COLUMNS_PER_ROW * 2 * i * (m + ny)


def _horizon_fits(n_samples: Sequence[int], m: int, ny: int, i: int) -> bool:
    if min(n_samples) < 2 * i:
        return False
    return sum(N - 2 * i + 1 for N in n_samples) >= _min_columns(m, ny, i)


def select_order(singular_values: np.ndarray, max_order: int) -> int:
    """Order at the largest gap of the singular values, ``argmax_k log(s_k / s_(k+1))``.

    Only orders 1..max_order are candidates; values below the rank tolerance count as zero,
    so exact (noise-free) data give their true order.
    """
    s = np.asarray(singular_values, dtype=float)
    max_order = min(max_order, s.size - 1)
    floor = max(s[0] * _RANK_TOL, np.finfo(float).tiny)
    logs = np.log(np.maximum(s[: max_order + 1], floor))
    return int(np.argmax(logs[:-1] - logs[1:]) + 1)


def _hankel_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """View of the block-Hankel matrix, transposed: row k = [x[k], x[k+1], ..., x[k+rows-1]]."""
    w = np.lib.stride_tricks.sliding_window_view(x, rows, axis=0)  # (j, ch, rows)
    return w.transpose(0, 2, 1)  # (j, rows, ch): flattening gives block-row order


def _r_factor(us, ys, i: int, chunk: int) -> tuple[np.ndarray, int]:
    """R factor of the QR of H^T, H = [Uf; Up; Yp; Yf], accumulated over column chunks.

    Uf comes first so that Pi_Uf^perp is "drop the first m i columns" of L = R^T and the
    oblique projection needs one triangular solve (MOESP's R32 R22^-1). Once R is square,
    each chunk is folded in with LAPACK's triangular-pentagonal QR (dtpqrt), which keeps
    R's zeros: 2 c p^2 flops per chunk of c columns, against 2 (c + p) p^2 for a QR of
    [R; chunk], and no copy of R.
    """
    m, ny = us[0].shape[1], ys[0].shape[1]
    mi = m * i
    p = 2 * i * (m + ny)
    R = np.zeros((0, p))
    n_cols = 0
    buf = np.empty((chunk, p), order="F")
    nb = min(16, p)  # dtpqrt block size (16 to 32 fastest for p = 240; 64 is 15 % slower)
    for ue, ye in zip(us, ys, strict=True):
        hu, hy = _hankel_rows(ue, 2 * i), _hankel_rows(ye, 2 * i)
        j = hu.shape[0]
        n_cols += j
        for k in range(0, j, chunk):
            c = min(chunk, j - k)
            rows = buf if c == chunk else np.empty((c, p), order="F")
            win = hu[k : k + c].reshape(c, -1)  # [Up, Uf] per window
            rows[:, :mi] = win[:, mi:]
            rows[:, mi : 2 * mi] = win[:, :mi]
            rows[:, 2 * mi :] = hy[k : k + c].reshape(c, -1)
            if R.shape[0] < p:  # until R is square: plain QR of the stack
                R = np.linalg.qr(np.vstack([R, rows]), mode="r")
                if R.shape[0] == p:
                    R = np.asfortranarray(R)
            else:
                R, _, _, info = dtpqrt(0, nb, R, rows, overwrite_a=1, overwrite_b=1)
                if info != 0:  # pragma: no cover - LAPACK argument error
                    raise IllConditionedError(f"LAPACK dtpqrt failed (info {info})")
    R = np.triu(R)  # dtpqrt leaves its reflectors below the diagonal
    if R.shape[0] < p:
        R = np.vstack([R, np.zeros((p - R.shape[0], p))])
    return R, n_cols


def _tri_rcond(T: np.ndarray) -> float:
    """Reciprocal condition estimate (1-norm) of a lower-triangular matrix, O(n^2)."""
    rcond, info = dtrcon(T, norm="1", uplo="L", diag="N")
    return float(rcond) if info == 0 else 0.0


def _pinv(M: np.ndarray) -> np.ndarray:
    return np.linalg.pinv(M, rcond=_RANK_TOL)


def _clip_spectrum(A: np.ndarray, radius: float) -> np.ndarray:
    """Move eigenvalues outside ``radius`` radially onto it (conjugate pairs stay pairs)."""
    lam, V = np.linalg.eig(A)
    mag = np.abs(lam)
    lam = np.where(mag > radius, lam * (radius / np.maximum(mag, 1e-300)), lam)
    return np.real(V @ np.diag(lam) @ np.linalg.inv(V))


def n4sid(
    u: np.ndarray | Sequence[np.ndarray],
    y: np.ndarray | Sequence[np.ndarray],
    order: int | None = None,
    *,
    horizon: int | None = None,
    feedthrough: bool = True,
    center: bool = True,
    scale: bool = True,
    weighting: str = "n4sid",
    algorithm: str = "states",
    max_order: int = 10,
    enforce_stability: bool = False,
    stability_radius: float = 0.9999,
    x0_window: int | None = 1000,
    chunk_size: int = 384,
) -> N4SIDResult:
    """Identify ``x[k+1] = A x + B u``, ``y = C x + D u`` from input/output data (N4SID).

    Parameters
    ----------
    u : ndarray (N, m) or sequence of them
        Inputs in SI units, one row per sample; a sequence means several experiments, which
        are centred and scaled together but never joined across their boundaries.
    y : ndarray (N, l) or sequence of them
        Outputs, same sample times as ``u``.
    order : int, optional
        Model order n; chosen from the singular-value gap (up to ``max_order``) when None.
    horizon : int, optional
        Block rows i of past and of future; see :func:`auto_horizon` when None.
    feedthrough : bool
        Estimate D (True) or fix D = 0.
    center, scale : bool
        Subtract each channel's mean (the operating point u0, y0) / divide by its standard
        deviation before fitting. The returned matrices are always in unscaled SI units.
    weighting : {"n4sid", "moesp", "cva"}
        SVD weights: N4SID W1 = I, W2 = I; MOESP W1 = I, W2 = Pi_Uf^perp; CVA additionally
        W1 = (Yf/Uf^perp (Yf/Uf^perp)^T)^(-1/2) (needs noisy outputs).
    algorithm : {"states", "robust"}
        How A, B, C, D follow from Gamma_i: "states" estimates the state sequence
        x(t) = Gamma_i^+ O_i-map applied to each past window and solves
        [x(t+1); y(t)] = [A B; C D] [x(t); u(t)] by least squares (Van Overschee & De Moor's
        Algorithm 1, what SIPPY and nfoursid do; on plant-like data it simulates slightly
        better); "robust" is their robust combined algorithm (unbiased for coloured inputs,
        works in L coordinates only, no second pass over the data).
    max_order : int
        Largest order considered when ``order`` is None.
    enforce_stability : bool
        When the least-squares A has spectral radius >= ``stability_radius``, replace it by
        Maciejowski's guaranteed-stable estimate ``A = Gamma_i^+ [Gamma_i(l:, :); 0]`` (then
        clip any eigenvalue still outside the radius) and re-estimate B, D.
    x0_window : int or None
        Samples per experiment used for the initial-state estimate (all when None).
    chunk_size : int
        Block-Hankel columns folded into R per step; memory is about 8 (chunk + p) p bytes.
        Small chunks stay in cache: for p = 240, R of 2k samples takes 7.3 ms with 384,
        8.3 ms with 512 and 14 ms with 2048.

    Returns
    -------
    N4SIDResult

    Raises
    ------
    DataShapeError, NonFiniteDataError, ConstantInputError, DataTooShortError,
    OrderTooHighError, IllConditionedError
        Each message says what to change.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    us, ys = _as_experiments(u, y)
    m, ny = us[0].shape[1], ys[0].shape[1]
    n_samples = tuple(ue.shape[0] for ue in us)
    if order is not None and order < 1:
        raise OrderTooHighError(f"order must be at least 1, got {order}")
    us_s, ys_s, (u0, y0, su, sy) = _normalise(us, ys, center, scale)
    i = _horizon(n_samples, m, ny, order, horizon, max_order)

    R, j = _r_factor(us_s, ys_s, i, chunk_size)
    L = R.T / math.sqrt(j)
    Lw, WOW, W1_inv, input_rcond = _oblique_projection(L, m, ny, i, weighting)
    Gam, sv, n = _extended_observability(WOW, W1_inv, ny, i, order, max_order)
    A, B, C, D, cov, stability_enforced = _system_matrices(
        algorithm, L, Lw, Gam, us_s, ys_s, i, feedthrough, enforce_stability, stability_radius,
        chunk_size,
    )
    B, C, D, Q, S, Rn = _unscale(B, C, D, cov, n, su, sy)
    x0 = tuple(
        estimate_initial_state(A, B, C, D, ue - u0, ye - y0, x0_window)
        for ue, ye in zip(us, ys, strict=True)
    )
    return N4SIDResult(
        A=A, B=B, C=C, D=D, u0=u0, y0=y0, u_scale=su, y_scale=sy, Q=Q, R=Rn, S=S, x0=x0,
        singular_values=sv, order=n, horizon=i, feedthrough=feedthrough, weighting=weighting,
        stability_enforced=stability_enforced, n_samples=n_samples, n_columns=j,
        algorithm=algorithm, info={"input_condition": 1.0 / input_rcond},
    )


def _system_matrices(algorithm: str, L: np.ndarray, Lw: np.ndarray, Gam: np.ndarray,
                     us: list[np.ndarray], ys: list[np.ndarray], i: int, feedthrough: bool,
                     enforce_stability: bool, radius: float, chunk_size: int):
    """Scaled A, B, C, D, residual covariance and stability flag from Gamma_i by ``algorithm``."""
    if algorithm == "robust":
        m, ny = us[0].shape[1], ys[0].shape[1]
        return _fit_robust(L, Gam, i, m, ny, feedthrough, enforce_stability, radius)
    Kx = _pinv(Gam) @ Lw  # state at time k + i from the past window starting at k
    # Rows of the state regression are narrow (2n + m + l values): bigger chunks.
    return _fit_states(us, ys, Kx, Gam, i, feedthrough, enforce_stability, radius,
                       max(chunk_size, 4096))


def _unscale(B: np.ndarray, C: np.ndarray, D: np.ndarray, cov: np.ndarray, n: int,
             su: np.ndarray, sy: np.ndarray):
    """B, C, D and the noise covariances Q, S, R in SI units: the scaling undone."""
    Qs, Ss, Rs = cov[:n, :n], cov[:n, n:], cov[n:, n:]
    # u_s = (u - u0)/su, y_s = (y - y0)/sy.
    B = B / su
    D = (sy[:, None] * D) / su
    C = sy[:, None] * C
    Q = 0.5 * (Qs + Qs.T)
    S = Ss * sy
    Rn = sy[:, None] * Rs * sy
    Rn = 0.5 * (Rn + Rn.T)
    return B, C, D, Q, S, Rn


def _normalise(us: list[np.ndarray], ys: list[np.ndarray], center: bool, scale: bool):
    """Stage 1: the operating point (u0, y0) and scales (su, sy) over every experiment, and
    the experiments in those coordinates; a constant input is refused (nothing to identify
    its effect from)."""
    m, ny = us[0].shape[1], ys[0].shape[1]
    total = sum(ue.shape[0] for ue in us)
    u_all_mean = np.mean(np.vstack(us), axis=0)
    y_all_mean = np.mean(np.vstack(ys), axis=0)
    u_std = np.sqrt(sum(((ue - u_all_mean) ** 2).sum(axis=0) for ue in us) / total)
    y_std = np.sqrt(sum(((ye - y_all_mean) ** 2).sum(axis=0) for ye in ys) / total)
    for c in range(m):
        if u_std[c] <= 1e-12 * max(1.0, abs(u_all_mean[c])):
            raise ConstantInputError(
                f"input {c} is constant (value {u_all_mean[c]:.6g}, std {u_std[c]:.3g}) over "
                "all experiments: excite it (steps, PRBS, dither) or remove it from the inputs"
            )
    u0 = u_all_mean if center else np.zeros(m)
    y0 = y_all_mean if center else np.zeros(ny)
    su = u_std if scale else np.ones(m)
    sy = np.where(y_std > 0, y_std, 1.0) if scale else np.ones(ny)
    return ([(ue - u0) / su for ue in us], [(ye - y0) / sy for ye in ys], (u0, y0, su, sy))


def _horizon(n_samples: tuple[int, ...], m: int, ny: int, order: int | None,
             horizon: int | None, max_order: int) -> int:
    """Stage 2: the block rows i (chosen from the data, or checked against them)."""
    if horizon is None:
        i = auto_horizon(n_samples, m, ny, order if order is not None else max_order)
    else:
        i = int(horizon)
        if i < 2:
            raise OrderTooHighError(f"horizon must be at least 2, got {i}")
        short = [e for e, N in enumerate(n_samples) if N < 2 * i]
        if short:
            e = short[0]
            raise DataTooShortError(
                f"experiment {e} has {n_samples[e]} samples; horizon {i} needs at least "
                f"{2 * i} per experiment: record longer, drop it, or lower horizon"
            )
        cols = sum(N - 2 * i + 1 for N in n_samples)
        if cols < _min_columns(m, ny, i):
            raise DataTooShortError(
                f"{sum(n_samples)} samples give {cols} block-Hankel columns; horizon {i} with "
                f"{m} inputs and {ny} outputs needs at least {_min_columns(m, ny, i)}: record "
                "more data or lower horizon"
            )
    if order is not None and order > ny * (i - 1):
        raise OrderTooHighError(
            f"order {order} needs horizon >= {math.ceil(order / ny) + 1} with {ny} outputs "
            f"(Gamma_(i-1) must have >= order rows), got horizon {i}: raise horizon or lower "
            "order"
        )
    return i


def _oblique_projection(L: np.ndarray, m: int, ny: int, i: int, weighting: str):
    """Stage 3: the oblique projection O_i = Yf /_Uf Wp in L coordinates and its weighted
    form; returns ``(Lw, W1 O_i W2, W1^-1 or None, rcond of the input block)``.

    A row r of L stands for the signal r Q^T. Rows: Uf (0:mi), Wp = [Up; Yp] (mi:a), Yf
    (a:). Dropping the first mi columns is Pi_Uf^perp, so
    O_i = (Yf/Uf^perp) (Wp/Uf^perp)^+ Wp = Lw Wp with Lw = L[Yf, Wp] L[Wp, Wp]^-1.
    """
    mi, li = m * i, ny * i
    a = 2 * mi + li  # first row of Yf
    # Persistency of excitation: the input block rows must have full rank.
    Lu = L[: 2 * mi, : 2 * mi]
    input_rcond = _tri_rcond(Lu)
    if input_rcond <= _RANK_TOL:
        s_u = np.linalg.svd(Lu, compute_uv=False)
        rank = int(np.sum(s_u > _RANK_TOL * s_u[0]))
        raise IllConditionedError(
            f"inputs are not persistently exciting of order {2 * i} (block-Hankel input rank "
            f"{rank} of {2 * mi}, condition {s_u[0] / max(s_u[-1], 1e-300):.3g}): use richer "
            "excitation (PRBS, multisine, dither on every input), more samples, or a shorter "
            "horizon"
        )
    Rpp = L[mi:a, mi:a]
    Rfp = L[a:, mi:a]
    if _tri_rcond(Rpp) > _RANK_TOL:
        Lw = solve_triangular(Rpp, Rfp.T, trans="T", lower=True, check_finite=False).T
    else:  # (nearly) noise-free data: the past outputs are dependent, use the pseudo-inverse
        Lw = Rfp @ _pinv(Rpp)
    Ob = Lw @ L[mi:a, :a]  # O_i = Yf /_Uf Wp; its columns beyond a are zero
    if weighting == "n4sid":
        return Lw, Ob, None, input_rcond
    WOW = Ob[:, mi:]  # O_i Pi_Uf^perp
    if weighting == "moesp":
        return Lw, WOW, None, input_rcond
    Rw = np.linalg.qr(L[a:, mi:].T, mode="r")[:li, :li]  # cva
    sw = np.linalg.svd(Rw, compute_uv=False)
    if sw[-1] <= 1e-8 * sw[0]:
        raise IllConditionedError(
            f"CVA weighting needs the future outputs to be noisy beyond the inputs "
            f"(condition {sw[0] / max(sw[-1], 1e-300):.3g}); use weighting='moesp' "
            "for (nearly) noise-free data"
        )
    return Lw, np.linalg.solve(Rw.T, WOW), Rw.T, input_rcond


def _extended_observability(WOW: np.ndarray, W1_inv: np.ndarray | None, ny: int, i: int,
                            order: int | None, max_order: int):
    """Stage 4: the SVD of the weighted projection, the order (given, or from the gap) and
    Gamma_i = W1^-1 U_n S_n^(1/2); returns ``(Gamma_i, singular values, n)``."""
    Us, sv, _ = np.linalg.svd(WOW, full_matrices=False)
    rank = int(np.sum(sv > _RANK_TOL * sv[0])) if sv[0] > 0 else 0
    if order is None:
        n = select_order(sv, min(max_order, ny * (i - 1)))
    else:
        n = order
        if n > rank:
            raise OrderTooHighError(
                f"order {n} is above what the data support: singular value {n} is "
                f"{sv[n - 1] / sv[0]:.3g} of the first (rank {rank}); lower the order to "
                f"<= {rank} or excite more dynamics"
            )
    Gam = Us[:, :n] * np.sqrt(sv[:n])
    return (Gam if W1_inv is None else W1_inv @ Gam), sv, n


def _stabilise(A: np.ndarray, Gam: np.ndarray, ny: int, radius: float) -> np.ndarray:
    """Maciejowski's A = Gamma^+ [Gamma(ny:, :); 0] (|eig| < 1), clipped to ``radius``."""
    n = A.shape[0]
    A = _pinv(Gam) @ np.vstack([Gam[ny:], np.zeros((ny, n))])
    if np.max(np.abs(np.linalg.eigvals(A))) >= radius:
        A = _clip_spectrum(A, radius * (1 - 1e-9))
    return A


def _fit_robust(L, Gam, i, m, ny, feedthrough, enforce_stability, radius):
    """A, C then B, D by the robust algorithm, in L coordinates (no pass over the data)."""
    n = Gam.shape[1]
    mi, li = m * i, ny * i
    a = 2 * mi + li
    c = a + ny
    Zi = np.zeros((li, c))
    Zi[:, :a] = L[a:, :a]  # Yf / [Wp; Uf]
    Zi1 = L[a + ny :, :c]  # Y_(i+1|2i-1) / [Wp+; Uf-]
    Yii = L[a : a + ny, :c]
    Uf = L[:mi, :c]

    Lhs = np.vstack([_pinv(Gam[:-ny]) @ Zi1, Yii])
    Rhs = np.vstack([_pinv(Gam) @ Zi, Uf])
    s_rhs = np.linalg.svd(Rhs, compute_uv=False)
    if s_rhs[-1] <= _RANK_TOL * s_rhs[0]:
        raise IllConditionedError(
            f"state and future inputs are collinear (condition "
            f"{s_rhs[0] / max(s_rhs[-1], 1e-300):.3g}) for order {n}: lower the order or "
            "excite the system more"
        )
    sol = np.linalg.lstsq(Rhs.T, Lhs.T, rcond=None)[0].T
    A, C = sol[:n, :n], sol[n:, :n]
    stability_enforced = False
    if enforce_stability and np.max(np.abs(np.linalg.eigvals(A))) >= radius:
        stability_enforced = True
        A, C = _stabilise(A, Gam, ny, radius), Gam[:ny]
    B, D, resid = _estimate_bd(A, C, Zi, Zi1, Yii, Uf, i, m, ny, feedthrough)
    return A, B, C, D, resid @ resid.T, stability_enforced


def _state_r_factor(us, ys, Kx, i, chunk):
    """R factor of Z = [x(t), u(t), x(t+1), y(t)], t = i..N-2 of every experiment.

    x(t) = Kx [u(t-i..t-1); y(t-i..t-1)] is the state estimate from the past window, so every
    sample from i on gets a state (not only the N - 2i + 1 Hankel columns); rows never pair
    states of two experiments. Returns R (square) and the number of rows.
    """
    n = Kx.shape[0]
    m, ny = us[0].shape[1], ys[0].shape[1]
    w = 2 * n + m + ny
    R = np.zeros((0, w))
    rows = 0
    for ue, ye in zip(us, ys, strict=True):
        hu, hy = _hankel_rows(ue, i), _hankel_rows(ye, i)  # window k covers k..k+i-1
        pairs = ue.shape[0] - i - 1  # t = i..N-2, window k = t - i
        rows += pairs
        Ku, Ky = Kx[:, : i * m], Kx[:, i * m :]
        for k0 in range(0, pairs, chunk):
            k1 = min(pairs, k0 + chunk)
            X = hu[k0 : k1 + 1].reshape(k1 + 1 - k0, -1) @ Ku.T
            X += hy[k0 : k1 + 1].reshape(k1 + 1 - k0, -1) @ Ky.T
            Z = np.hstack([X[:-1], ue[k0 + i : k1 + i], X[1:], ye[k0 + i : k1 + i]])
            R = np.linalg.qr(np.vstack([R, Z]), mode="r")
    if R.shape[0] < w:
        R = np.vstack([R, np.zeros((w - R.shape[0], w))])
    return R, rows


def _lsq(Rz: np.ndarray, regressors: list[int], targets: list[int]):
    """Least squares of Z[:, targets] on Z[:, regressors] from Z's R factor alone.

    Z = Q Rz with orthonormal Q, so the problem and its residual carry over to Rz's columns.
    Returns the coefficients (targets x regressors) and the residual (rows of Rz x targets).
    """
    X, T = Rz[:, regressors], Rz[:, targets]
    coef = np.linalg.lstsq(X, T, rcond=None)[0]
    return coef.T, T - X @ coef


def _fit_states(us, ys, Kx, Gam, i, feedthrough, enforce_stability, radius, chunk):
    """A, B, C, D by least squares on the estimated state sequence (N4SID Algorithm 1)."""
    n = Kx.shape[0]
    m, ny = us[0].shape[1], ys[0].shape[1]
    Rz, rows = _state_r_factor(us, ys, Kx, i, chunk)
    ix, iu = list(range(n)), list(range(n, n + m))
    ixn = list(range(n + m, 2 * n + m))
    iy = list(range(2 * n + m, 2 * n + m + ny))
    s_reg = np.linalg.svd(Rz[:, ix + iu], compute_uv=False)
    if s_reg[-1] <= _RANK_TOL * s_reg[0]:
        raise IllConditionedError(
            f"estimated states and inputs are collinear (condition "
            f"{s_reg[0] / max(s_reg[-1], 1e-300):.3g}) for order {n}: lower the order or "
            "excite the system more"
        )
    AB, res_x = _lsq(Rz, ix + iu, ixn)
    A, B = AB[:, :n], AB[:, n:]
    if feedthrough:
        CD, res_y = _lsq(Rz, ix + iu, iy)
        C, D = CD[:, :n], CD[:, n:]
    else:
        C, res_y = _lsq(Rz, ix, iy)
        D = np.zeros((ny, m))
    stability_enforced = False
    if enforce_stability and np.max(np.abs(np.linalg.eigvals(A))) >= radius:
        stability_enforced = True
        A = _stabilise(A, Gam, ny, radius)
        # B for the fixed A: regress x(t+1) - A x(t) on u(t).
        target = Rz[:, ixn] - Rz[:, ix] @ A.T
        coef = np.linalg.lstsq(Rz[:, iu], target, rcond=None)[0]
        B, res_x = coef.T, target - Rz[:, iu] @ coef
    resid = np.hstack([res_x, res_y])
    return A, B, C, D, resid.T @ resid / rows, stability_enforced


def _estimate_bd(A, C, Zi, Zi1, Yii, Uf, i, m, ny, feedthrough):
    """B, D by least squares with Gamma rebuilt from A, C; returns B, D and the residual.

    The state equations in L coordinates read P = K(B, D) Uf + residual with
    P = [Gamma_(i-1)^+ Z_(i+1); Y_(i|i)] - [A; C] Gamma_i^+ Z_i and
    K(B, D) = [B; D] E_1 + [Gamma_(i-1)^+ H_(i-1) E_2; 0] - [A; C] Gamma_i^+ H_i,
    H_k the block-Toeplitz matrix of Markov parameters (D on the diagonal), E_1 = [I_m 0],
    E_2 = [0 I_(m(i-1))]. K is linear in (B, D): its matrix is built column by column.
    """
    n = A.shape[0]
    Gam = observability_matrix(A, C, i)
    Gp, Gmp = _pinv(Gam), _pinv(Gam[:-ny])
    AC = np.vstack([A, C])
    P = np.vstack([Gmp @ Zi1, Yii]) - AC @ (Gp @ Zi)
    CA = Gam.reshape(i, ny, n)  # CA[k] = C A^k

    def k_of(Bm: np.ndarray, Dm: np.ndarray) -> np.ndarray:
        markov = [Dm] + [CA[k] @ Bm for k in range(i - 1)]
        H = np.zeros((ny * i, m * i))
        for r in range(i):
            for s in range(r + 1):
                H[r * ny : (r + 1) * ny, s * m : (s + 1) * m] = markov[r - s]
        K = -AC @ (Gp @ H)
        K[:, :m] += np.vstack([Bm, Dm])
        K[:n, m:] += Gmp @ H[: ny * (i - 1), : m * (i - 1)]
        return K

    params = [("B", r, q) for q in range(m) for r in range(n)]
    if feedthrough:
        params += [("D", r, q) for q in range(m) for r in range(ny)]
    design = np.empty((P.size, len(params)))
    for k, (which, r, q) in enumerate(params):
        Bm, Dm = np.zeros((n, m)), np.zeros((ny, m))
        (Bm if which == "B" else Dm)[r, q] = 1.0
        design[:, k] = (k_of(Bm, Dm) @ Uf).ravel()
    theta = np.linalg.lstsq(design, P.ravel(), rcond=None)[0]
    B, D = np.zeros((n, m)), np.zeros((ny, m))
    for k, (which, r, q) in enumerate(params):
        (B if which == "B" else D)[r, q] = theta[k]
    resid = P - k_of(B, D) @ Uf
    return B, D, resid
