"""The dictionary-lifted model: a linear model in X = [h, w, Fg, Fd, g(h, w, T)].

The state holds the four outputs and the p observables of an ``RbfDictionary`` (functions of
the measured height and velocity and of the known thrust; docs/conventions.md: ``g[k] =
g(h[k], w[k], T[k])`` with ``T[k]`` the thrust of the step that ends at t_k). In coordinates
centred on the operating point, ``dX = X - x0``, ``du = u - u0``,

    dX[k+1] = Al dX[k] + (Bl - Al D) du[k] + D du[k+1] + E (v[k+1] - v0),

the lifted form of ``evie_model.lifted`` with n = 4 + p states, plus the dictionary's
input observables ``v[k+1] = r(h[k]) F_ext[k+1] / F_s`` (``RbfDictionary.input_observables``:
the RBFs of the sample a step starts from times the push over the step; none when the
dictionary has no ``input_products``, and zero whenever there is no push). Least squares
(EDMDc) identifies ``dX[k+1] = Al dX[k] + D du[k+1] + E dv[k+1]`` (so ``Bl = Al D``): the
step from t_k to t_k+1 is driven by the input of sample k+1. N4SID on the outputs and
observables gives ``Al``, ``Bl``, ``D`` (and no E). The observer measures ``[h, w, g]``
(all but Fg and Fd), computing g from the measured h, w and the thrust it commanded
(``evie_estimator.observers.dictionary_observer``).

Noise model: ``Q`` the covariance of the lifted one-step residuals on the identification
data; the measurement noise of ``[h, w, g]`` is the sensor noise propagated through the
dictionary, ``R = sigma_h^2 R_height + sigma_w^2 R_velocity`` with ``R_height = E{j_h j_h^T}``
and ``R_velocity = E{j_w j_w^T}`` the averages over the identification samples of the
derivatives ``j = d[h, w, g]/dh`` and ``d[h, w, g]/dw``, so that the observer can be designed
for any sensor sigmas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_model.dictionary import RbfDictionary
from evie_model.errors import DataShapeError, ModelError
from evie_model.fields import (
    check_covariance,
    check_fit,
    check_names,
    check_seconds,
    check_source,
)
from evie_model.lifted import (
    MEASURED,
    OUTPUTS,
    LiftedModel,
    _uncertainty,
)
from evie_model.linsys import finite_array

__all__ = ["DictionaryModel", "METHODS"]

#: Identification methods of the dictionary-lifted model.
METHODS: tuple[str, ...] = ("edmdc", "n4sid")


@dataclass(frozen=True, eq=False)
class DictionaryModel:
    """Linear model in the dictionary-lifted state (module docstring); read-only arrays.

    Attributes
    ----------
    dt : float
        Sample time [s].
    inputs : tuple of str, length m
        Input names, ``("thrust", "external_force")`` [N]; ``thrust`` is required (g uses it).
    outputs : tuple of str
        ``OUTPUTS``: the first four states [m, m/s, N, N].
    dictionary : RbfDictionary
        The observables g, p of them.
    Al, Bl, D : ndarray, shapes (n, n), (n, m), (n, m)
        Lifted matrices, n = 4 + p (see the module docstring).
    u0 : ndarray, shape (m,)
        Input operating point [N].
    x0 : ndarray, shape (n,)
        State operating point (outputs and observables) the data were centred on.
    E : ndarray, shape (n, q_in), or None
        Input matrix of the input observables (q_in = ``dictionary.input_size``); None is
        zeros.
    v0 : ndarray, shape (q_in,), or None
        Their operating point; None is zeros.
    Q : ndarray, shape (n, n), or None
        Process-noise covariance of dX (one-step residuals).
    R_height, R_velocity : ndarray, shape (2 + p, 2 + p), or None
        Sensor-noise propagation (module docstring); both or neither.
    method : str
        ``edmdc`` or ``n4sid`` (``METHODS``).
    fit : dict of str to float
        Validation fit [% NRMSE], keyed like ``"observer/ground_force"``.
    source : dict
        Provenance (plain YAML values).
    lifted : evie_model.lifted.LiftedModel or None
        The 4-state lifted N4SID model identified from the same data, carried along so that
        one model file serves the feedthrough and the paper's forms too (the observer node's
        ``form``); None when not given.
    uncertainty : dict of str to ErrorModel
        The held-out error of the ``dictionary`` form (``evie_model.error_model``;
        the lifted model carries its own forms'); empty for a model identified before.
    """

    dt: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    dictionary: RbfDictionary
    Al: NDArray[np.float64]
    Bl: NDArray[np.float64]
    D: NDArray[np.float64]
    u0: NDArray[np.float64]
    x0: NDArray[np.float64]
    E: NDArray[np.float64] | None = None
    v0: NDArray[np.float64] | None = None
    Q: NDArray[np.float64] | None = None
    R_height: NDArray[np.float64] | None = None
    R_velocity: NDArray[np.float64] | None = None
    method: str = "edmdc"
    fit: dict[str, float] = field(default_factory=dict)
    source: dict = field(default_factory=dict)
    lifted: LiftedModel | None = None
    uncertainty: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        setf = object.__setattr__
        self._check_names()
        n, m, qi = self._check_sizes()
        self._store_arrays(n, m, qi)
        self._store_noise(n)
        setf(self, "fit", check_fit(self.fit))
        setf(self, "source", check_source(self.source))
        setf(self, "uncertainty", _uncertainty(self.uncertainty))
        self._check_lifted()

    def _check_names(self) -> None:
        """Check and store dt, inputs and outputs; check the dictionary's type and method."""
        setf = object.__setattr__
        setf(self, "dt", check_seconds(self.dt))
        inputs, outputs = check_names("inputs", self.inputs), check_names("outputs", self.outputs)
        if outputs != OUTPUTS:
            raise ModelError("outputs", f"must be {list(OUTPUTS)}, got {list(outputs)}")
        if "thrust" not in inputs:
            raise ModelError("inputs", f"need 'thrust' (the dictionary uses it), got "
                                       f"{list(inputs)}")
        setf(self, "inputs", inputs)
        setf(self, "outputs", outputs)
        if not isinstance(self.dictionary, RbfDictionary):
            raise ModelError("dictionary", f"must be an RbfDictionary, got "
                                           f"{type(self.dictionary).__name__}")
        if self.method not in METHODS:
            raise ModelError("method", f"must be one of {list(METHODS)}, got {self.method!r}")

    def _check_sizes(self) -> tuple[int, int, int]:
        """States n, inputs m, input observables q_in; Al and E checked against the dictionary."""
        p = self.dictionary.size
        n, m = len(OUTPUTS) + p, len(self.inputs)
        Al = np.asarray(self.Al, dtype=object)
        if Al.ndim != 2 or Al.shape != (n, n):
            raise ModelError(
                "dictionary", f"describes {p} observables ({self.dictionary.n_rbf} RBFs x "
                f"{len(self.dictionary.products)} products + {len(self.dictionary.extras)} "
                f"extra), so the state has 4 + {p} = {n} components, but Al has shape "
                f"{Al.shape}")
        qi = self.dictionary.input_size
        E = None if self.E is None else np.asarray(self.E, dtype=object)
        if E is not None and (E.ndim != 2 or E.shape[1] != qi):
            raise ModelError(
                "dictionary", f"describes {qi} input observables ({self.dictionary.n_rbf} RBFs "
                f"x {len(self.dictionary.input_products)} input products), but E has shape "
                f"{E.shape}")
        if qi and "external_force" not in self.inputs:
            raise ModelError("inputs", f"need 'external_force' (the dictionary's input "
                                       f"observables use it), got {list(self.inputs)}")
        return n, m, qi

    def _store_arrays(self, n: int, m: int, qi: int) -> None:
        """Store the matrices and operating points finite and read-only (E, v0 None: zeros)."""
        setf = object.__setattr__
        if self.E is None:
            setf(self, "E", np.zeros((n, qi)))
        if self.v0 is None:
            setf(self, "v0", np.zeros(qi))
        shapes = {"Al": (n, n), "Bl": (n, m), "D": (n, m), "u0": (m,), "x0": (n,),
                  "E": (n, qi), "v0": (qi,)}
        for key, shape in shapes.items():
            setf(self, key, finite_array(getattr(self, key), shape, key, readonly=True))

    def _store_noise(self, n: int) -> None:
        """Store Q and the sensor-noise propagations as checked covariances (both R or none)."""
        setf = object.__setattr__
        if self.Q is not None:
            setf(self, "Q", check_covariance("Q", self.Q, (n, n), True))
        pair = (self.R_height, self.R_velocity)
        if any(x is None for x in pair) and not all(x is None for x in pair):
            raise ModelError("R_height/R_velocity", "give both sensor-noise propagations or "
                                                    "neither")
        if self.R_height is not None:
            nm = 2 + self.dictionary.size
            setf(self, "R_height", check_covariance("R_height", self.R_height, (nm, nm), True))
            setf(self, "R_velocity", check_covariance("R_velocity", self.R_velocity, (nm, nm),
                                                 True))

    def _check_lifted(self) -> None:
        """Check the carried lifted model: a LiftedModel with this dt, inputs and outputs."""
        if self.lifted is not None:
            if not isinstance(self.lifted, LiftedModel):
                raise ModelError("lifted", f"must be a LiftedModel, got "
                                           f"{type(self.lifted).__name__}")
            if (self.lifted.inputs, self.lifted.outputs) != (self.inputs, self.outputs) or not \
                    math.isclose(self.lifted.dt, self.dt, rel_tol=1e-12):
                raise ModelError("lifted", "must have the same dt, inputs and outputs")

    # -- shape and names -------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Lifted state dimension n = 4 + p."""
        return self.Al.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs m."""
        return len(self.inputs)

    @property
    def observables(self) -> tuple[str, ...]:
        """Names of the observables (the states after the four outputs)."""
        return self.dictionary.names

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of every state: the outputs, then the observables."""
        return self.outputs + self.observables

    @property
    def measured(self) -> tuple[int, ...]:
        """Indices of the measured states: height, velocity and every observable."""
        return (0, 1, *range(len(OUTPUTS), self.n_states))

    @property
    def measured_names(self) -> tuple[str, ...]:
        """Names of the measured states."""
        return MEASURED + self.observables

    @property
    def thrust_index(self) -> int:
        """Index of the thrust among the inputs."""
        return self.inputs.index("thrust")

    @property
    def force_index(self) -> int | None:
        """Index of the external force among the inputs (None without one)."""
        return self.inputs.index("external_force") if "external_force" in self.inputs else None

    def input_observables(self, h_prev: ArrayLike, u_next: ArrayLike) -> NDArray[np.float64]:
        """``v[k+1]`` of steps starting at heights ``h_prev`` [m] with inputs ``u_next``.

        Shapes (N,) and (N, m); returns (N, q_in).
        """
        u_next = np.atleast_2d(np.asarray(u_next, dtype=float))
        if not self.dictionary.input_size:
            return np.zeros((u_next.shape[0], 0))
        return self.dictionary.input_observables(h_prev, u_next[:, self.force_index])

    @property
    def y0(self) -> NDArray[np.float64]:
        """Output part of the operating point [m, m/s, N, N]."""
        return self.x0[: len(OUTPUTS)]

    @property
    def feedthrough(self) -> bool:
        """Always True: the form has the input of the next sample (``D``)."""
        return True

    @property
    def Bl1(self) -> NDArray[np.float64]:  # noqa: N802 (matrix name, as in the literature)
        """Input matrix of u[k]: ``Bl - Al D``."""
        return self.Bl - self.Al @ self.D

    @property
    def Bl2(self) -> NDArray[np.float64]:  # noqa: N802
        """Input matrix of u[k+1]: ``D``."""
        return self.D

    def measurement_noise(self, height_sigma: float, velocity_sigma: float
                          ) -> NDArray[np.float64]:
        """``R = sigma_h^2 R_height + sigma_w^2 R_velocity`` of the measured ``[h, w, g]``.

        Raises
        ------
        ModelError
            The model has no sensor-noise propagation.
        """
        if self.R_height is None:
            raise ModelError("R_height", "the model has no sensor-noise propagation")
        return height_sigma**2 * self.R_height + velocity_sigma**2 * self.R_velocity

    # -- trajectories ----------------------------------------------------------------------
    def lift(self, y: ArrayLike, u: ArrayLike, clamp: bool = True) -> NDArray[np.float64]:
        """Lifted states ``[y, g(h, w, T)]`` of sample-indexed outputs and inputs.

        Parameters
        ----------
        y : array_like, shape (N, 4)
            ``[h, w, Fg, Fd]`` [m, m/s, N, N].
        u : array_like, shape (N, m)
            Inputs of each sample (the thrust of the step that ends at it) [N].
        clamp : bool
            Clamp heights to the dictionary's range (as the observer does).

        Returns
        -------
        ndarray, shape (N, n)
        """
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
        if y.ndim != 2 or y.shape[1] != len(OUTPUTS) or u.shape != (y.shape[0], self.n_inputs):
            raise DataShapeError(f"lift needs y (N, 4) and u (N, {self.n_inputs}), got "
                                 f"{y.shape} and {u.shape}")
        g = self.dictionary.evaluate(y[:, 0], y[:, 1], u[:, self.thrust_index], clamp=clamp)
        return np.column_stack([y, g])

    def step(self, X: ArrayLike, u: ArrayLike, u_next: ArrayLike) -> NDArray[np.float64]:
        """``X[k+1] = x0 + Al dX + Bl1 du + D du_next + E (v_next - v0)``, absolute SI.

        ``X`` of shape (n,) or (N, n), ``u`` and ``u_next`` of shape (m,) or (N, m); the
        input observables ``v_next`` are formed from the height in ``X``.
        """
        X = np.asarray(X, dtype=float)
        one = X.ndim == 1
        X2 = np.atleast_2d(X)
        du = np.atleast_2d(np.asarray(u, dtype=float)) - self.u0
        dn = np.atleast_2d(np.asarray(u_next, dtype=float)) - self.u0
        v = self.input_observables(X2[:, 0], dn + self.u0) - self.v0
        out = self.x0 + (X2 - self.x0) @ self.Al.T + du @ self.Bl1.T + dn @ self.D.T \
            + v @ self.E.T
        return out[0] if one else out

    def simulate(self, u: ArrayLike, X0: ArrayLike | None = None) -> NDArray[np.float64]:
        """Free run ``X[0..N-1]`` from ``X0`` (default ``x0``) in absolute SI.

        Parameters
        ----------
        u : array_like, shape (N, m)
        X0 : array_like, shape (n,), optional

        Returns
        -------
        ndarray, shape (N, n)
        """
        from evie_model.linsys import simulate

        u = np.asarray(u, dtype=float)
        X0 = self.x0 if X0 is None else np.asarray(X0, dtype=float)
        if self.dictionary.input_size and np.any(u[:, self.force_index] != 0):
            X = np.empty((u.shape[0], self.n_states))
            X[0] = X0
            for k in range(u.shape[0] - 1):  # v depends on the simulated height
                X[k + 1] = self.step(X[k], u[k], u[k + 1])
            return X
        du = u - self.u0
        # xi = dX - D du obeys xi+ = Al xi + Bl du - E v0; dX = xi + D du. The constant is an
        # extra input of one.
        n = self.n_states
        xi0 = X0 - self.x0 - self.D @ du[0]
        Bx = np.column_stack([self.Bl, -self.E @ self.v0])
        ux = np.column_stack([du, np.ones(len(du))])
        Dx = np.column_stack([self.D, np.zeros(n)])
        return self.x0 + simulate(self.Al, Bx, np.eye(n), Dx, ux, xi0)

    def with_(self, **changes: object) -> DictionaryModel:
        """A copy with ``changes`` (validated again)."""
        kw = {f: getattr(self, f) for f in self.__dataclass_fields__}
        kw.update(changes)
        return DictionaryModel(**kw)

