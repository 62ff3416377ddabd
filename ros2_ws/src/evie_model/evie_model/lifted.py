"""The lifted ground-effect model: latent N4SID model moved to output coordinates X = y.

With a square, invertible C (order n = number of outputs, y = [h, w, Fg, Fd]), the latent
model ``x+ = A x + B u``, ``y = C x + D u`` becomes, with the state X = y,

    X[k+1] = Al X[k] + (C B - Al D) u[k] + D u[k+1],      Al = C A C^-1,  Bl = C B

(exact, "feedthrough form"; from x = C^-1 (y - D u)), or the paper's form with D dropped,

    X[k+1] = Al X[k] + C B u[k].

All of it in deviation coordinates around the operating point (u0, y0); the public methods of
:class:`LiftedModel` take and return ABSOLUTE SI values and subtract/add u0, y0 themselves.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from evie_model.errors import (
    DataShapeError,
    IllConditionedError,
    ModelError,
    UnobservableError,
)
from evie_model.fields import (
    check_covariance,
    check_fit,
    check_names,
    check_seconds,
    check_source,
)
from evie_model.linsys import finite_array, simulate

__all__ = [
    "OUTPUTS",
    "INPUTS",
    "MEASURED",
    "LiftedModel",
    "lift",
    "check_observable",
]

OUTPUTS: tuple[str, ...] = ("height", "velocity", "ground_force", "drag_force")
INPUTS: tuple[str, ...] = ("thrust", "external_force")
MEASURED: tuple[str, ...] = ("height", "velocity")

# Largest cond(C) accepted: inverting C loses about log10(cond) of float64's 16 digits.
MAX_COND_C = 1e8
# Observability: a PBH margin (check_observable) below this counts as an unobservable mode;
# an exactly hidden mode shows the eigenvalue's rounding (1e-15..1e-10), real ones 1e-4+.
_OBSERVABILITY_TOL = 1e-8
# Relative tolerance of the consistency checks Al C = C A and Bl = C B.
_CONSISTENCY_RTOL = 1e-6


#: The model forms an error model may be kept for (``uncertainty``).
ERROR_FORMS = ("dictionary", "feedthrough", "paper")


def _uncertainty(value) -> dict:
    """A model's error models by form (``evie_model.error_model``), a copy;
    plain mappings (as a model file holds them) are read."""
    from evie_model.error_model import ErrorModel

    if not isinstance(value, Mapping):
        raise ModelError("uncertainty", "must be a mapping of model form to error model")
    out = {}
    for form, em in value.items():
        if form not in ERROR_FORMS:
            raise ModelError("uncertainty", f"{form!r} is not a model form "
                             f"({', '.join(ERROR_FORMS)})")
        out[form] = em if isinstance(em, ErrorModel) else ErrorModel.from_dict(em)
    return out


def _close(a: np.ndarray, b: np.ndarray) -> tuple[bool, float]:
    diff = float(np.max(np.abs(a - b))) if a.size else 0.0
    scale = max(float(np.max(np.abs(a))) if a.size else 0.0, float(np.max(np.abs(b))), 1e-300)
    return diff <= _CONSISTENCY_RTOL * scale, diff / scale


@dataclass(frozen=True, eq=False)
class LiftedModel:
    """Identified latent model and its lift to output coordinates (shared by observer/controller).

    Matrices are in deviation coordinates and unscaled SI units; the arrays are read-only.
    ``step`` and ``simulate`` take and return absolute SI values (they handle u0, y0).

    Attributes
    ----------
    dt : float
        Sample time [s].
    inputs : tuple of str, length m
        Input names, e.g. ``("thrust", "external_force")`` [N].
    outputs : tuple of str, length n
        Output names, ``("height", "velocity", "ground_force", "drag_force")`` [m, m/s, N, N].
    A, B, C, D : ndarray, shapes (n, n), (n, m), (n, n), (n, m)
        Latent model ``x+ = A x + B du``, ``dy = C x + D du`` (du = u - u0, dy = y - y0).
    Al, Bl : ndarray, shapes (n, n), (n, m)
        ``Al = C A C^-1``, ``Bl = C B``.
    feedthrough : bool
        True: exact lifted form with D (``step`` uses ``u_next``); False: the paper's D = 0
        form ``X+ = Al X + C B u``.
    u0, y0 : ndarray, shapes (m,), (n,)
        Operating point the data were centred on [SI].
    Q, R, S : ndarray or None, shapes (n, n), (n, n), (n, n)
        Latent process-noise, output-noise and cross covariances [SI]; None if not identified.
    fit : dict of str to float
        Validation fit in % NRMSE, keyed like ``"sim/ground_force"``.
    source : dict
        Where the data came from (files, commands, dates, samples); plain YAML-able values.
    uncertainty : dict of str to ErrorModel
        The held-out error of the forms this model runs as (``feedthrough``, ``paper``:
        ``evie_model.error_model``); empty for a model identified before.
    """

    dt: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Al: np.ndarray
    Bl: np.ndarray
    feedthrough: bool
    u0: np.ndarray
    y0: np.ndarray
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    S: np.ndarray | None = None
    fit: dict[str, float] = field(default_factory=dict)
    source: dict = field(default_factory=dict)
    uncertainty: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        setf = object.__setattr__
        dt = check_seconds(self.dt)
        setf(self, "dt", dt)
        inputs = check_names("inputs", self.inputs)
        outputs = check_names("outputs", self.outputs)
        setf(self, "inputs", inputs)
        setf(self, "outputs", outputs)
        if not isinstance(self.feedthrough, bool | np.bool_):
            raise ModelError("feedthrough", f"must be true or false, got {self.feedthrough!r}")
        setf(self, "feedthrough", bool(self.feedthrough))
        n, m = len(outputs), len(inputs)
        shapes = {"A": (n, n), "B": (n, m), "C": (n, n), "D": (n, m), "Al": (n, n),
                  "Bl": (n, m), "u0": (m,), "y0": (n,)}
        for key, shape in shapes.items():
            setf(self, key, finite_array(getattr(self, key), shape, key, readonly=True))
        noise = (self.Q, self.R, self.S)
        if any(x is None for x in noise) and not all(x is None for x in noise):
            raise ModelError("Q/R/S", "give all three noise covariances or none")
        if self.Q is not None:
            setf(self, "Q", check_covariance("Q", self.Q, (n, n), True))
            setf(self, "R", check_covariance("R", self.R, (n, n), True))
            setf(self, "S", check_covariance("S", self.S, (n, n), False))
        ok, rel = _close(self.Al @ self.C, self.C @ self.A)
        if not ok:
            raise ModelError("Al", f"is not C A C^-1 (relative mismatch {rel:.3g} in Al C = C A)")
        ok, rel = _close(self.Bl, self.C @ self.B)
        if not ok:
            raise ModelError("Bl", f"is not C B (relative mismatch {rel:.3g})")
        setf(self, "fit", check_fit(self.fit))
        setf(self, "source", check_source(self.source))
        setf(self, "uncertainty", _uncertainty(self.uncertainty))

    def with_(self, **changes: object) -> LiftedModel:
        """A copy with ``changes`` (validated again)."""
        kw = {f: getattr(self, f) for f in self.__dataclass_fields__}
        kw.update(changes)
        return LiftedModel(**kw)

    @property
    def n_states(self) -> int:
        """Lifted state dimension n = number of outputs."""
        return len(self.outputs)

    @property
    def Bl1(self) -> np.ndarray:  # noqa: N802 (matrix name, as in the literature)
        """Input matrix of u[k]: ``C B - Al D`` (feedthrough form) or ``C B`` (paper form)."""
        return self.Bl - self.Al @ self.D if self.feedthrough else self.Bl

    @property
    def Bl2(self) -> np.ndarray:  # noqa: N802
        """Input matrix of u[k+1]: D (feedthrough form) or zeros (paper form)."""
        return self.D if self.feedthrough else np.zeros_like(self.D)

    def output_index(self, name: str) -> int:
        """Index of an output (= lifted state component) by name."""
        try:
            return self.outputs.index(name)
        except ValueError:
            raise ModelError("outputs", f"has no {name!r}; outputs are {self.outputs}") from None

    def measurement_matrix(self, measured: Sequence[str] = MEASURED) -> np.ndarray:
        """Cl selecting the measured outputs from X, e.g. [I2 0] for (height, velocity)."""
        Cl = np.zeros((len(measured), self.n_states))
        for r, name in enumerate(measured):
            Cl[r, self.output_index(name)] = 1.0
        return Cl

    def step(self, X: np.ndarray, u: np.ndarray, u_next: np.ndarray | None) -> np.ndarray:
        """One lifted step in ABSOLUTE SI coordinates.

        ``X[k+1] = y0 + Al (X[k] - y0) + Bl1 (u[k] - u0) + Bl2 (u[k+1] - u0)``.

        Parameters
        ----------
        X : ndarray, shape (n,) or (..., n)
            Absolute lifted state = outputs [m, m/s, N, N] at step k.
        u : ndarray, shape (m,) or (..., m)
            Absolute input at step k [N].
        u_next : ndarray or None
            Absolute input at step k+1; required in the feedthrough form, ignored otherwise.

        Returns
        -------
        ndarray, same shape as X: absolute X[k+1].
        """
        X = np.asarray(X, dtype=float)
        du = np.asarray(u, dtype=float) - self.u0
        Xn = self.y0 + (X - self.y0) @ self.Al.T + du @ self.Bl1.T
        if self.feedthrough:
            if u_next is None:
                raise DataShapeError(
                    "the feedthrough form needs u_next (the input at k+1); pass it, or use a "
                    "model lifted with feedthrough=False"
                )
            Xn = Xn + (np.asarray(u_next, dtype=float) - self.u0) @ self.D.T
        return Xn

    def simulate(self, u: np.ndarray, X0: np.ndarray | None = None) -> np.ndarray:
        """Lifted free-run trajectory in ABSOLUTE SI coordinates.

        Parameters
        ----------
        u : ndarray, shape (N, m)
            Absolute inputs [N].
        X0 : ndarray, shape (n,), optional
            Absolute X[0]; the operating point y0 when omitted.

        Returns
        -------
        ndarray, shape (N, n): X[0..N-1] with X[k+1] = step(X[k], u[k], u[k+1]).
        """
        u = np.asarray(u, dtype=float)
        du = u - self.u0
        n = self.n_states
        D2 = self.D if self.feedthrough else np.zeros_like(self.D)
        X0 = self.y0 if X0 is None else np.asarray(X0, dtype=float)
        # xi = X - D2 u obeys xi+ = Al xi + Bl u (the lifted form rearranged), X = xi + D2 u.
        xi0 = X0 - self.y0 - D2 @ du[0]
        return self.y0 + simulate(self.Al, self.Bl, np.eye(n), D2, du, xi0)


def _distinct_eigenvalues(A: np.ndarray) -> tuple[list, np.ndarray]:
    """The eigenvalues of a real ``A`` as the PBH test needs them, and how many each stands
    for: one of each complex-conjugate pair (the PBH matrix of the conjugate has the same
    singular values; 2) and the real ones as reals (a real SVD, about four times cheaper
    than a complex one; 1)."""
    eig = np.linalg.eigvals(A)
    real = eig.imag == 0
    lams = [*eig[real].real, *eig[eig.imag > 0]]
    return lams, np.array([1] * int(real.sum()) + [2] * int((eig.imag > 0).sum()))


def check_observable(
    Al: np.ndarray, Cl: np.ndarray, measured: Sequence[str] = MEASURED
) -> float:
    """Raise UnobservableError unless (Al, Cl) is observable; returns the rank margin.

    The Popov-Belevitch-Hautus test: (A, C) is observable iff ``[A - lambda I; C]`` has full
    column rank at every eigenvalue ``lambda`` of A. It is taken after balancing A (a
    diagonal similarity, ``scipy.linalg.matrix_balance``, so state units do not decide it)
    and with the rows of C normalised; the margin is the smallest, over the eigenvalues, of
    ``sigma_min([A - lambda I; C]) / ||[A; C]||``. Unlike the rank of
    ``[C; C A; ...; C A^(n-1)]``, it stays meaningful for large lifted states: with 36
    states and a spectral radius of 1.8 the powers span ten decades and that matrix looked
    rank-deficient (margin 6e-12) for a model whose every mode the measurements see
    (PBH margin 2e-3).
    """
    A = np.asarray(Al, dtype=float)
    n = A.shape[0]
    Ab, scale = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    T = scale[0]  # Ab = T^-1 A T, T = diag(scale)
    Cb = np.asarray(Cl, dtype=float) * T
    rows = np.linalg.norm(Cb, axis=1)
    Cb = Cb / np.where(rows > 0, rows, 1.0)[:, None]
    norm = max(float(np.linalg.norm(np.vstack([Ab, Cb]), 2)), 1e-300)
    lams, count = _distinct_eigenvalues(Ab)
    margins = np.array([
        np.linalg.svd(np.vstack([Ab - lam * np.eye(n), Cb]), compute_uv=False)[-1] / norm
        for lam in lams
    ])
    margin = float(margins.min()) if n else 1.0
    if margin < _OBSERVABILITY_TOL:
        hidden = int(np.sum(count[margins < _OBSERVABILITY_TOL]))
        raise UnobservableError(
            f"(Al, Cl) is not observable from {tuple(measured)}: observability rank "
            f"{n - hidden} of {n} (PBH margin {margin:.3g}); the other outputs do not act on "
            "the measured ones in this model: re-identify with excitation that couples them, "
            "or measure more outputs"
        )
    return margin


def lift(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    *,
    dt: float,
    inputs: Sequence[str] = INPUTS,
    outputs: Sequence[str] = OUTPUTS,
    feedthrough: bool = True,
    u0: np.ndarray | None = None,
    y0: np.ndarray | None = None,
    Q: np.ndarray | None = None,
    R: np.ndarray | None = None,
    S: np.ndarray | None = None,
    fit: Mapping[str, float] | None = None,
    source: Mapping | None = None,
    measured: Sequence[str] = MEASURED,
    max_cond: float = MAX_COND_C,
) -> LiftedModel:
    """Lift a latent model to output coordinates: ``Al = C A C^-1``, ``Bl = C B``.

    Parameters
    ----------
    A, B, C, D : ndarray
        Latent model in deviation coordinates, SI units; C must be square (order = outputs).
    dt : float
        Sample time [s].
    inputs, outputs : sequence of str
        Channel names, in the order of the columns of B / rows of C.
    feedthrough : bool
        Exact form with D (True) or the paper's D = 0 form (False; lifting a model with
        D != 0 this way drops D, which is an approximation: identify with
        ``feedthrough=False`` for a consistent paper-form model).
    u0, y0 : ndarray, optional
        Operating point [SI]; zeros when omitted.
    Q, R, S : ndarray, optional
        Latent noise covariances.
    fit, source : mapping, optional
        Stored with the model (see :class:`LiftedModel`).
    measured : sequence of str
        Outputs the observer measures; (Al, Cl) must be observable.
    max_cond : float
        Largest accepted condition number of C.

    Raises
    ------
    DataShapeError
        C is not square (identify with order = number of outputs).
    IllConditionedError
        cond(C) > max_cond (reported).
    UnobservableError
        (Al, Cl) is not observable.
    """
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    outputs, inputs = tuple(outputs), tuple(inputs)
    _check_liftable(B, C, inputs, outputs, max_cond)
    Al = C @ A @ np.linalg.inv(C)
    Bl = C @ B
    check_observable(Al, _selection(measured, outputs), measured)
    n, m = len(outputs), len(inputs)
    return LiftedModel(
        dt=dt, inputs=inputs, outputs=outputs, A=A, B=B, C=C, D=D, Al=Al, Bl=Bl,
        feedthrough=feedthrough,
        u0=np.zeros(m) if u0 is None else u0, y0=np.zeros(n) if y0 is None else y0,
        Q=Q, R=R, S=S,
        fit=dict(fit or {}), source=dict(source or {}),
    )


def _check_liftable(B: np.ndarray, C: np.ndarray, inputs: tuple[str, ...],
                    outputs: tuple[str, ...], max_cond: float) -> None:
    """Refuse a latent model ``lift`` cannot invert C of: shapes, names, cond(C)."""
    if C.ndim != 2 or C.shape[0] != C.shape[1]:
        raise DataShapeError(
            f"C must be square to lift (order = number of outputs = {C.shape[0]}), got shape "
            f"{C.shape}: identify with order={C.shape[0]}"
        )
    if C.shape[0] != len(outputs):
        raise DataShapeError(f"C has {C.shape[0]} rows but {len(outputs)} output names")
    if B.ndim != 2 or B.shape[1] != len(inputs):
        raise DataShapeError(f"B has shape {B.shape} but there are {len(inputs)} input names")
    cond = float(np.linalg.cond(C))
    if not cond <= max_cond:
        raise IllConditionedError(
            f"cond(C) = {cond:.3g} exceeds {max_cond:.3g}: the outputs {outputs} are (nearly) "
            "linearly dependent in this model, so X = y does not determine the latent state; "
            "check for a constant or duplicated output channel, or re-identify with richer "
            "excitation"
        )


def _selection(measured: Sequence[str], outputs: tuple[str, ...]) -> np.ndarray:
    """Cl: the rows of the identity over ``outputs`` that pick the ``measured`` ones."""
    unknown = [name for name in measured if name not in outputs]
    if unknown:
        raise DataShapeError(f"measured outputs {unknown} are not among the outputs {outputs}")
    Cl = np.zeros((len(measured), len(outputs)))
    for r, name in enumerate(measured):
        Cl[r, outputs.index(name)] = 1.0
    return Cl

