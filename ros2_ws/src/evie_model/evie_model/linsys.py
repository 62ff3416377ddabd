"""Discrete-time state-space helpers: matrix validation, block simulation, Markov parameters,
x0, NRMSE fit."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_model.errors import DataShapeError, ModelError

__all__ = [
    "finite_array",
    "simulate",
    "markov_parameters",
    "observability_matrix",
    "estimate_initial_state",
    "nrmse_fit",
]

# Samples per block of the block-recursive simulation (see simulate): long enough that numpy's
# per-call cost is amortised, short enough that A**T stays tame for slightly unstable A.
_SIM_BLOCK = 64


def finite_array(
    value: ArrayLike,
    shape: tuple[int, ...],
    name: str,
    error: type[Exception] = ModelError,
    *,
    reshape: bool = False,
    readonly: bool = False,
) -> NDArray[np.float64]:
    """``value`` as a new float array of ``shape`` with finite entries, else a named error.

    Parameters
    ----------
    value : array_like
    shape : tuple of int
        The shape it must have.
    name : str
        What it is, for the message (``"Al"``, ``"model u0"``).
    error : type
        The error to raise: ``ModelError`` (and subclasses) as ``error(name, reason)``,
        any other as ``error(f"{name}: {reason}")``.
    reshape : bool
        Accept any array of as many entries (a row for a vector, ...) and reshape it.
    readonly : bool
        Return the array read-only (the fields of the frozen models).

    Raises
    ------
    error
        ``value`` is not numeric, has another shape, or a NaN or infinite entry.
    """

    def fail(reason: str) -> Exception:
        if issubclass(error, ModelError):
            return error(name, reason)
        return error(f"{name}: {reason}")

    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise fail(f"must be numeric of shape {shape}: {exc}") from None
    if reshape and arr.size == int(np.prod(shape)):
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise fail(f"must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise fail("contains NaN or infinite values")
    if readonly:
        arr.flags.writeable = False
    return arr


def _check_abcd(A, B, C, D) -> tuple[np.ndarray, ...]:
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    n = A.shape[0]
    if A.ndim != 2 or A.shape != (n, n):
        raise DataShapeError(f"A must be square, got shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != n:
        raise DataShapeError(f"B must have {n} rows (the order of A), got shape {B.shape}")
    if C.ndim != 2 or C.shape[1] != n:
        raise DataShapeError(f"C must have {n} columns (the order of A), got shape {C.shape}")
    if D.shape != (C.shape[0], B.shape[1]):
        raise DataShapeError(f"D must have shape {(C.shape[0], B.shape[1])}, got {D.shape}")
    return A, B, C, D


def simulate(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    u: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    return_states: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Simulate ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]``.

    The recursion is evaluated in blocks of T samples, ``x[k+t] = A^t x[k] + sum_{s<t}
    A^(t-1-s) B u[k+s]``, so the Python loop runs N/T times and the rest is matrix products;
    the result equals the sample-by-sample recursion to rounding.

    Parameters
    ----------
    A, B, C, D : ndarray, shapes (n, n), (n, m), (l, n), (l, m)
    u : ndarray, shape (N, m)
        Inputs, one row per sample.
    x0 : ndarray, shape (n,), optional
        Initial state (zero when omitted).
    return_states : bool
        Also return the states x[0..N-1].

    Returns
    -------
    y : ndarray, shape (N, l)
    x : ndarray, shape (N, n)
        Only with ``return_states``.
    """
    A, B, C, D = _check_abcd(A, B, C, D)
    u = np.asarray(u, dtype=float)
    if u.ndim == 1 and B.shape[1] == 1:
        u = u[:, None]
    if u.ndim != 2 or u.shape[1] != B.shape[1]:
        raise DataShapeError(f"u must have shape (N, {B.shape[1]}), got {u.shape}")
    n, m = B.shape
    N = u.shape[0]
    x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(n)
    T = max(1, min(_SIM_BLOCK, N))
    nb = -(-N // T)
    ub = np.zeros((nb * T, m))
    ub[:N] = u
    ub = ub.reshape(nb, T * m)
    # Apow[t] = A^t, t = 0..T; K[t, :, s, :] = A^(t-1-s) B for s < t.
    Apow = np.empty((T + 1, n, n))
    Apow[0] = np.eye(n)
    for t in range(1, T + 1):
        Apow[t] = A @ Apow[t - 1]
    AB = Apow[:T] @ B  # (T, n, m): A^k B
    K = np.zeros((T + 1, n, T, m))
    for t in range(1, T + 1):
        K[t, :, :t, :] = AB[t - 1 :: -1].transpose(1, 0, 2)
    Xz = (ub @ K.reshape((T + 1) * n, T * m).T).reshape(nb, T + 1, n)
    starts = np.empty((nb, n))
    for b in range(nb):
        starts[b] = x
        x = Apow[T] @ x + Xz[b, T]
    X = np.einsum("tij,bj->bti", Apow[:T], starts) + Xz[:, :T]
    X = X.reshape(nb * T, n)[:N]
    y = X @ C.T + u @ D.T
    return (y, X) if return_states else y


def markov_parameters(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, count: int
) -> np.ndarray:
    """Impulse-response (Markov) parameters ``h[0] = D``, ``h[k] = C A^(k-1) B``.

    Returns
    -------
    ndarray, shape (count, l, m)
        Invariant under a change of state basis, so identified and true models compare directly.
    """
    A, B, C, D = _check_abcd(A, B, C, D)
    h = np.empty((count, C.shape[0], B.shape[1]))
    if count:
        h[0] = D
    AkB = B
    for k in range(1, count):
        h[k] = C @ AkB
        AkB = A @ AkB
    return h


def observability_matrix(A: np.ndarray, C: np.ndarray, count: int | None = None) -> np.ndarray:
    """Extended observability matrix ``[C; C A; ...; C A^(count-1)]``, shape (count*l, n).

    Built in blocks of T rows, ``C A^(bT + t) = (C A^t) (A^T)^b``, so long ones are cheap.
    """
    A = np.asarray(A, dtype=float)
    C = np.asarray(C, dtype=float)
    count = A.shape[0] if count is None else int(count)
    T = max(1, min(_SIM_BLOCK, count))
    head = np.empty((T, C.shape[0], A.shape[0]))
    CAk = C
    for t in range(T):
        head[t] = CAk
        CAk = CAk @ A
    AT = np.linalg.matrix_power(A, T)
    blocks = [head]
    for _ in range(1, -(-count // T)):
        blocks.append(blocks[-1] @ AT)
    return np.concatenate(blocks)[:count].reshape(count * C.shape[0], A.shape[0])


def estimate_initial_state(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    window: int | None = 1000,
) -> np.ndarray:
    """Least-squares initial state ``x0 = argmin sum_k |y[k] - C A^k x0 - y_zs[k]|^2``.

    ``y_zs`` is the zero-state response to ``u``. Only the first ``window`` samples are used
    (all when None): for a stable model the free response has died out by then, and the cost
    stays bounded for long records.

    Returns
    -------
    ndarray, shape (n,)
    """
    A, B, C, D = _check_abcd(A, B, C, D)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    N = u.shape[0] if window is None else min(u.shape[0], int(window))
    u, y = u[:N], y[:N]
    y_free = y - simulate(A, B, C, D, u)
    Ob = observability_matrix(A, C, N)
    x0, *_ = np.linalg.lstsq(Ob, y_free.reshape(-1), rcond=None)
    return x0


def nrmse_fit(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Fit per channel in percent, ``100 (1 - |y - y_hat| / |y - mean(y)|)`` (100 is perfect).

    Parameters
    ----------
    y, y_hat : ndarray, shape (N, l) or (N,)
        Measured and modelled signals, same units.

    Returns
    -------
    ndarray, shape (l,) (or a 0-d array for 1-D input); NaN for a constant channel.
    """
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    if y.shape != y_hat.shape:
        raise DataShapeError(f"y and y_hat differ in shape: {y.shape} vs {y_hat.shape}")
    num = np.linalg.norm(y - y_hat, axis=0)
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * (1.0 - num / np.where(den > 0, den, 1.0)), np.nan)
