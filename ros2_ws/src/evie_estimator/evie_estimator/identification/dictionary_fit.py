"""Identification of the dictionary-lifted model: EDMDc least squares or N4SID, noise model.

From records of outputs ``y[k] = [h, w, Fg, Fd]`` and inputs ``u[k]`` (docs/conventions.md),
the lifted states are ``X[k] = [y[k], g(h[k], w[k], T[k])]`` (``DictionaryModel.lift``).

``edmdc``: ridge least squares of the one-step map, in columns scaled to unit variance,

    dX[k+1] = Al dX[k] + D du[k+1] + E dv[k+1],        (so Bl = Al D)

over every step (k, k+1) inside one record, with the input observables
``v[k+1] = r(h[k]) F_ext[k+1] / F_s`` of the dictionary. Fg and Fd are (nearly) linear in the
observables, so the regressors are collinear; the ridge ``ridge * N`` keeps the fit well
posed and makes it generalise: measured over seven excitation realisations (the shipped one
and six of the same statistics), 1e-4 kept the closed-loop scenario's Fd fit at 77 % or more
in every one, where 1e-8 fell to 57 % in one.

``n4sid``: ``evie_estimator.identification.n4sid`` with the observables as extra outputs (order n
= 4 + p, so C is square), lifted to output coordinates by ``evie_model.lifted.lift``.

Stability (``project_stable``): a least-squares fit is not stable by construction; with
few data or many observables its ``Al`` can have eigenvalues outside the unit circle (the
harmful models of a short excitation with many RBFs), and the observer and the controller's
design would inherit them. When the spectral radius reaches ``STABLE_RADIUS`` the
eigenvalues of ``Al`` are projected radially onto that circle, ``lambda' = lambda min(1,
rho_max / |lambda|)`` (eigenvectors kept), and the input matrices ``D``, ``E`` are refitted by
the same ridge least squares with ``Al`` fixed: the "eigenvalue projection, then refit B" of
stable subspace and Koopman identification (as MATLAB's ``n4sid`` stabilises a model by moving
its unstable poles, Ljung, *System Identification*, 2nd ed., sec. 10.4; a constrained least
squares such as Lacy and Bernstein 2003 keeps the fit optimal under the constraint, at the
cost of a semidefinite program). A stable fit is left untouched, so the method costs nothing
on data that already give a stable model.

Noise model of both: ``Q`` the covariance of the lifted one-step residuals on the
identification data, optionally out of fold (``q_folds``: the residuals of each contiguous
fold under the model fitted without it, which include the model's generalisation error);
``R_height``, ``R_velocity`` from the dictionary's Jacobian (see
``evie_model.dictionary_model``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evie_estimator.errors import DataTooShortError, IdentificationError
from evie_estimator.identification.n4sid import n4sid
from evie_model.dictionary import INPUT_PRODUCTS, RbfDictionary, generic_dictionary
from evie_model.dictionary_model import METHODS, DictionaryModel
from evie_model.lifted import INPUTS, OUTPUTS, lift

__all__ = [
    "DEFAULT_RIDGE",
    "STABLE_RADIUS",
    "spectral_radius",
    "project_stable",
    "solve_scaled",
    "NormalEquations",
    "lift_records",
    "dictionary_for",
    "fit_edmdc",
    "fit_n4sid",
    "one_step_residuals",
    "process_noise",
    "sensor_noise_basis",
    "identify_dictionary",
]

#: Ridge of the EDMDc least squares, relative to the number of steps (scaled columns).
DEFAULT_RIDGE = 1e-4
#: Largest spectral radius of ``Al`` kept as fitted; a fit at or above it is projected onto
#: it (``project_stable``). 0.999 is a time constant of 10 s at dt = 10 ms: slower than any
#: mode of the film (the slowest of the shipped model, 1.19 s, has |z| 0.9916).
STABLE_RADIUS = 0.999
FloatArray = NDArray[np.float64]


def spectral_radius(A: FloatArray) -> float:
    """``max |eig(A)|`` (inf when A is not finite)."""
    if not np.all(np.isfinite(A)):
        return float("inf")
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def project_stable(A: FloatArray, radius: float = STABLE_RADIUS) -> FloatArray:
    """``A`` with every eigenvalue outside the circle ``radius`` moved radially onto it.

    ``A' = V diag(lambda min(1, radius / |lambda|)) V^-1`` with ``A = V diag(lambda) V^-1``;
    complex pairs move together, so ``A'`` is real. When the eigenvectors are too close to
    dependent for that (a defective ``A``), ``A' = A radius / rho(A)``.
    """
    lam, V = np.linalg.eig(A)
    mag = np.abs(lam)
    scale = np.where(mag > radius, radius / np.where(mag > 0, mag, 1.0), 1.0)
    if np.linalg.cond(V) < 1e10:
        As = np.real((V * (lam * scale)) @ np.linalg.inv(V))
        if spectral_radius(As) <= radius * (1 + 1e-9):
            return As
    return A * (radius / max(spectral_radius(A), radius))


def solve_scaled(gram: FloatArray, cross: FloatArray, count: int, ridge: float, n: int,
                 scales: tuple[FloatArray, FloatArray], radius: float | None = STABLE_RADIUS
                 ) -> tuple[FloatArray, float]:
    """The EDMDc ridge solution in scaled columns, stabilised when it must be.

    Parameters
    ----------
    gram, cross : ndarray, shapes (p, p), (p, n)
        ``Zs^T Zs`` and ``Zs^T Ys`` of the scaled regressors ``Zs = [dX, du, dv] / s_z`` and
        targets ``Ys = dX+ / s_y`` (sums over the steps used).
    count : int
        Number of steps in the sums (the ridge is ``ridge * count``).
    n : int
        The state columns are the first n of Z.
    scales : (s_z, s_y)
        Column scales, shapes (p,) and (n,).
    radius : float or None
        ``STABLE_RADIUS``, or None to keep an unstable fit.

    Returns
    -------
    W : ndarray, shape (n, p)
        ``Ys ~ Zs W^T``; ``Al = W[:, :n] s_y / s_z``.
    rho : float
        Spectral radius of the least-squares ``Al`` before any projection.
    """
    sz, sy = scales
    p = gram.shape[0]
    reg = float(ridge) * count * np.eye(p)
    W = np.linalg.solve(gram + reg, cross).T
    Al = W[:, :n] * sy[:, None] / sz[None, :n]
    rho = spectral_radius(Al)
    if radius is not None and rho >= radius and np.isfinite(rho):
        Wx = project_stable(Al, radius) * sz[None, :n] / sy[:, None]
        r = slice(n, p)
        rhs = cross[r] - gram[r, :n] @ Wx.T
        Wr = np.linalg.solve(gram[r, r] + reg[r, r], rhs).T if p > n else np.zeros((n, 0))
        W = np.hstack([Wx, Wr])
    return W, rho


def _pairs(Xs: Sequence[FloatArray], us: Sequence[FloatArray], dictionary: RbfDictionary,
           force_index: int | None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Regressors ``X[k]``, ``u[k+1]``, ``v[k+1]`` and targets ``X[k+1]`` of every step
    inside one record (``v[k+1] = r(h[k]) F[k+1] / F_s``, the input observables)."""
    Xk, un, Xn = [], [], []
    for X, u in zip(Xs, us, strict=True):
        if len(X) < 2:
            continue
        Xk.append(X[:-1])
        un.append(u[1:])
        Xn.append(X[1:])
    if not Xk:
        raise DataTooShortError("no record has two samples or more")
    Xk, un, Xn = np.vstack(Xk), np.vstack(un), np.vstack(Xn)
    if dictionary.input_size:
        vn = dictionary.input_observables(Xk[:, 0], un[:, force_index])
    else:
        vn = np.zeros((len(Xk), 0))
    return Xk, un, vn, Xn


@dataclass(frozen=True)
class NormalEquations:
    """The EDMDc least squares of a set of steps in scaled columns: with
    ``Z = [dX, du, dv]`` (centred on the operating point, v on its mean) and ``Y = dX+``, each
    column divided by its standard deviation (1 where it is constant),

        gram = Zs^T Zs,   cross = Zs^T Ys,   yy = Ys^T Ys   over ``count`` steps.

    ``fit_edmdc`` solves them once; the dictionary search solves one set for every ridge.
    """

    gram: FloatArray
    cross: FloatArray
    yy: FloatArray
    count: int
    sz: FloatArray
    sy: FloatArray
    v0: FloatArray
    n: int
    m: int

    @classmethod
    def of(cls, steps: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
           operating_point: tuple[FloatArray, FloatArray],
           rows: NDArray[np.intp] | None = None) -> NormalEquations:
        """The sums of ``steps`` (``_pairs``), or of the steps ``rows`` of them."""
        Xk, un, vn, Xn = steps
        x0, u0 = operating_point
        v0 = vn.mean(axis=0) if vn.shape[1] else np.zeros(0)
        if rows is not None:
            Xk, un, vn, Xn = Xk[rows], un[rows], vn[rows], Xn[rows]
        Z = np.hstack([Xk - x0, un - u0, vn - v0])
        Y = Xn - x0
        sz, sy = Z.std(axis=0), Y.std(axis=0)
        sz, sy = np.where(sz > 0, sz, 1.0), np.where(sy > 0, sy, 1.0)
        Zs, Ys = Z / sz, Y / sy
        return cls(Zs.T @ Zs, Zs.T @ Ys, Ys.T @ Ys, len(Zs), sz, sy, v0, Xk.shape[1],
                   un.shape[1])

    def solve(self, ridge: float, radius: float | None = STABLE_RADIUS
              ) -> tuple[FloatArray, float]:
        """``solve_scaled`` of these sums: the scaled solution W and rho of its LS Al."""
        return solve_scaled(self.gram, self.cross, self.count, ridge, self.n,
                            (self.sz, self.sy), radius)

    def unscaled(self, W: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``Al, D, E`` in SI units of a scaled solution ``W``."""
        W = W * self.sy[:, None] / self.sz[None, :]
        n, m = self.n, self.m
        return W[:, :n], W[:, n:n + m], W[:, n + m:]

    def residual_covariance(self, W: FloatArray) -> FloatArray:
        """Covariance of the one-step residuals of ``W`` in SI units (from the sums alone:
        ``R^T R = yy - W cross - cross^T W^T + W gram W^T``)."""
        res = self.yy - W @ self.cross - self.cross.T @ W.T + W @ self.gram @ W.T
        return 0.5 * (res + res.T) / self.count * np.outer(self.sy, self.sy)


def lift_records(records: Sequence, dictionary: RbfDictionary, inputs: Sequence[str]
                 ) -> tuple[list[FloatArray], list[FloatArray]]:
    """Lifted states ``X = [y, g(h, w, T)]`` and inputs of every record (``Record``)."""
    it = tuple(inputs).index("thrust")
    Xs = [np.column_stack([r.y, dictionary.evaluate(r.y[:, 0], r.y[:, 1], r.u[:, it])])
          for r in records]
    return Xs, [np.asarray(r.u, dtype=float) for r in records]


def dictionary_for(records: Sequence, n_rbf: int, *, offset: float = 2e-4, width: float = 1.0,
                   input_products: Sequence[str] = INPUT_PRODUCTS,
                   inputs: Sequence[str] = INPUTS) -> RbfDictionary:
    """The generic dictionary (``generic_dictionary``) of ``n_rbf`` RBFs over all
    ``records``; input products only when the inputs have an external force."""
    inputs = tuple(inputs)
    y = np.vstack([r.y for r in records])
    u = np.vstack([r.u for r in records])
    fi = inputs.index("external_force") if "external_force" in inputs else None
    return generic_dictionary(y[:, 0], u[:, inputs.index("thrust")], y[:, 1], n_rbf=n_rbf,
                              offset=offset, width=width,
                              input_products=input_products if fi is not None else (),
                              forces=u[:, fi] if fi is not None else None)


def fit_edmdc(steps: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
              operating_point: tuple[FloatArray, FloatArray], *,
              ridge: float = DEFAULT_RIDGE, rows: NDArray[np.intp] | None = None,
              radius: float | None = STABLE_RADIUS, info: dict | None = None
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """EDMDc: ``dX[k+1] = Al dX[k] + D du[k+1] + E dv[k+1]`` by ridge least squares.

    Parameters
    ----------
    steps : (Xk, un, vn, Xn)
        Regressors and targets of every step (``_pairs``): shapes (N, n), (N, m),
        (N, q_in), (N, n).
    operating_point : (x0, u0)
        State and input the data are centred on; v is centred on its mean.
    ridge : float
        Ridge ``ridge * steps`` on the regressors scaled to unit variance (>= 0).
    rows : ndarray of int, optional
        Use only these steps (cross-validation); all when None.
    radius : float or None
        Stabilise a fit whose ``Al`` reaches this spectral radius (``solve_scaled``); None
        keeps it as fitted.
    info : dict, optional
        Receives ``rho_fit`` (the spectral radius of the least-squares ``Al``) and
        ``stabilised`` (whether it was projected).

    Returns
    -------
    Al, D, E : ndarray, shapes (n, n), (n, m), (n, q_in)
    v0 : ndarray, shape (q_in,)
    """
    eq = NormalEquations.of(steps, operating_point, rows)
    W, rho = eq.solve(ridge, radius)
    if info is not None:
        info.update(rho_fit=rho, stabilised=bool(radius is not None and rho >= radius))
    return (*eq.unscaled(W), eq.v0)


def fit_n4sid(Xs: Sequence[FloatArray], us: Sequence[FloatArray], *,
              horizon: int | None = 3) -> tuple[FloatArray, FloatArray, FloatArray,
                                                FloatArray, FloatArray]:
    """N4SID with the observables as extra outputs (order n), lifted to X = y.

    The outputs are divided by their standard deviations first, so that the conditioning
    of C that ``lift`` checks is that of the model, not of the units (metres next to
    observables of order one); the lifted matrices are scaled back,
    ``Al = S Al_s S^-1``, ``Bl = S Bl_s``, ``D = S D_s``.

    Returns
    -------
    Al, Bl, D : ndarray
        ``Al = C A C^-1``, ``Bl = C B``, ``D`` (n x n, n x m, n x m).
    x0, u0 : ndarray
        Operating point.

    Raises
    ------
    IllConditionedError, UnobservableError, ...
        From ``n4sid`` and ``lift`` (named, with what to change).
    """
    n = Xs[0].shape[1]
    sd = np.vstack(Xs).std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    res = n4sid(list(us), [X / sd for X in Xs], order=n, horizon=horizon, feedthrough=True)
    names = tuple(f"x{i}" for i in range(n))
    lm = lift(res.A, res.B, res.C, res.D, dt=1.0,
              inputs=tuple(f"u{j}" for j in range(us[0].shape[1])), outputs=names,
              measured=names, u0=res.u0, y0=res.y0)
    Al = lm.Al * sd[:, None] / sd[None, :]
    return Al, lm.Bl * sd[:, None], lm.D * sd[:, None], lm.y0 * sd, lm.u0


def one_step_residuals(model: DictionaryModel, Xs: Sequence[FloatArray],
                       us: Sequence[FloatArray]) -> FloatArray:
    """``X[k+1] - model.step(X[k], u[k], u[k+1])`` over every step inside a record."""
    out = [X[1:] - model.step(X[:-1], u[:-1], u[1:])
           for X, u in zip(Xs, us, strict=True) if len(X) >= 2]
    return np.vstack(out)


def process_noise(model: DictionaryModel, Xs: Sequence[FloatArray], us: Sequence[FloatArray],
                  *, folds: int = 0, ridge: float = DEFAULT_RIDGE) -> FloatArray:
    """Q: covariance of the lifted one-step residuals.

    ``folds = 0``: the residuals of ``model`` on its own data. ``folds >= 2`` (EDMDc):
    out of fold, each contiguous block of steps predicted by the model fitted on the others
    (which adds its generalisation error).
    """
    if folds < 2:
        r = one_step_residuals(model, Xs, us)
        return r.T @ r / len(r)
    steps = _pairs(Xs, us, model.dictionary, model.force_index)
    Xk, un, vn, Xn = steps
    edges = np.linspace(0, len(Xk), int(folds) + 1).astype(int)
    res = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        keep = np.r_[0:a, b:len(Xk)]
        Al, D, E, v0 = fit_edmdc(steps, (model.x0, model.u0), ridge=ridge, rows=keep)
        res.append((Xn[a:b] - model.x0) - (Xk[a:b] - model.x0) @ Al.T
                   - (un[a:b] - model.u0) @ D.T - (vn[a:b] - v0) @ E.T)
    r = np.vstack(res)
    return r.T @ r / len(r)


def sensor_noise_basis(dictionary: RbfDictionary, h: FloatArray, w: FloatArray,
                       T: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``R_height = E{j_h j_h^T}``, ``R_velocity = E{j_w j_w^T}`` of ``m = [h, w, g]``.

    ``j_h = dm/dh`` and ``j_w = dm/dw`` at each sample (first-order propagation of
    independent height and velocity noise), averaged over the samples.
    """
    J = dictionary.jacobian(h, w, T)
    N = J.shape[0]
    jh = np.hstack([np.ones((N, 1)), np.zeros((N, 1)), J[:, :, 0]])
    jw = np.hstack([np.zeros((N, 1)), np.ones((N, 1)), J[:, :, 1]])
    return jh.T @ jh / N, jw.T @ jw / N


def identify_dictionary(
    records: Sequence,
    *,
    dt: float,
    method: str = "edmdc",
    dictionary: RbfDictionary | None = None,
    n_rbf: int = 10,
    offset: float = 2e-4,
    width: float = 1.0,
    ridge: float = DEFAULT_RIDGE,
    radius: float | None = STABLE_RADIUS,
    q_folds: int = 0,
    horizon: int | None = 3,
    input_products: Sequence[str] = INPUT_PRODUCTS,
    inputs: Sequence[str] = INPUTS,
    source: dict | None = None,
) -> DictionaryModel:
    """Identify a ``DictionaryModel`` from records.

    Parameters
    ----------
    records : sequence of evie_estimator.identification.records.Record
        Estimation data on the model grid (``u`` (N, m), ``y`` (N, 4)).
    dt : float
        Sample time [s].
    method : {"edmdc", "n4sid"}
    dictionary : RbfDictionary, optional
        The observables; default ``generic_dictionary`` of the data with ``n_rbf``,
        ``offset`` and ``width``.
    ridge : float
        EDMDc ridge (see ``fit_edmdc``).
    radius : float or None
        Spectral radius at which the EDMDc fit is stabilised (``project_stable``); None
        keeps an unstable fit. ``source`` records ``rho_fit`` and ``stabilised``.
    q_folds : int
        Out-of-fold residuals for Q (``process_noise``); 0 = in-sample.
    horizon : int or None
        N4SID block rows (``method="n4sid"``).
    input_products : sequence of str
        Inputs the RBFs lift into the model input (see ``evie_model.dictionary``):
        ``("external_force",)`` by default, ``()`` for none; EDMDc only (N4SID ignores it).
    inputs : sequence of str
        Input names (must contain ``thrust``).
    source : dict, optional
        Provenance stored with the model.
    """
    if method not in METHODS:
        raise IdentificationError(f"method must be one of {', '.join(METHODS)}, got "
                                  f"{method!r}")
    recs = [r for r in records if len(r) >= 2]
    if not recs:
        raise DataTooShortError("no estimation record has two samples or more")
    inputs = tuple(inputs)
    it = inputs.index("thrust")
    y_all = np.vstack([r.y for r in recs])
    u_all = np.vstack([r.u for r in recs])
    fi = inputs.index("external_force") if "external_force" in inputs else None
    if dictionary is None:
        dictionary = dictionary_for(
            recs, n_rbf, offset=offset, width=width, inputs=inputs,
            input_products=input_products if method == "edmdc" else ())
    Xs, us = lift_records(recs, dictionary, inputs)
    x0, u0 = np.vstack(Xs).mean(axis=0), u_all.mean(axis=0)
    E = v0 = None
    info: dict = {}
    if method == "edmdc":
        Al, D, E, v0 = fit_edmdc(_pairs(Xs, us, dictionary, fi), (x0, u0), ridge=ridge,
                                 radius=radius, info=info)
        Bl = Al @ D
    else:
        if dictionary.input_size:
            raise IdentificationError("method n4sid has no input observables: give a "
                                      "dictionary without input_products")
        Al, Bl, D, x0, u0 = fit_n4sid(Xs, us, horizon=horizon)
    Rh, Rw = sensor_noise_basis(dictionary, y_all[:, 0], y_all[:, 1], u_all[:, it])
    meta = {"method": method, "ridge": float(ridge), "q_folds": int(q_folds),
            **({"rho_fit": float(info["rho_fit"]), "stabilised": info["stabilised"]}
               if info else {}), **(source or {})}
    if method == "n4sid":
        meta["horizon"] = horizon
    model = DictionaryModel(dt=dt, inputs=inputs, outputs=OUTPUTS, dictionary=dictionary,
                            Al=Al, Bl=Bl, D=D, u0=u0, x0=x0, E=E, v0=v0, R_height=Rh,
                            R_velocity=Rw, method=method, source=meta)
    Q = process_noise(model, Xs, us, folds=q_folds if method == "edmdc" else 0, ridge=ridge)
    return model.with_(Q=Q)
