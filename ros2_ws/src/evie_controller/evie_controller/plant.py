"""The lifted ground-effect model as the controller designs on it: the thrust channel of a
lifted model (`LiftedPlant`), its equilibria, and the plant augmented with the previous
command and the height-error integrator that every law's closed loop is checked on."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from evie_model.linsys import finite_array

from .errors import DesignError, SetpointError, UnstableDesignError

__all__ = [
    "REDUCTIONS",
    "LiftedLike",
    "LiftedPlant",
    "Equilibrium",
    "augmented",
    "DELAYS",
    "check_closed_loop",
    "STATE_NAMES",
]

STATE_NAMES = ("height", "velocity", "ground_force", "drag_force")
#: How a dictionary-lifted model becomes a design plant (see `LiftedPlant.from_lifted`).
REDUCTIONS = ("outputs", "full")

FloatArray = NDArray[np.float64]


class LiftedLike(Protocol):
    """What the design reads from ``evie_model.lifted.LiftedModel``."""

    dt: float
    inputs: Sequence[str]
    outputs: Sequence[str]
    Al: Any
    Bl: Any
    D: Any
    feedthrough: bool
    u0: Any
    y0: Any
    source: Mapping[str, Any]


@dataclass(frozen=True)
class Equilibrium:
    """A steady state of the lifted model for a height setpoint (absolute SI).

    Attributes
    ----------
    height : float
        Setpoint [m].
    X : ndarray, shape (4,)
        Lifted state ``[h, w, Fg, Fd]`` at the steady state [m, m/s, N, N].
    thrust : float
        Steady thrust command u_j [N].
    xi : ndarray, shape (4,)
        Feedthrough-free state ``xi = X - y0 - D (u - u0)`` (see `LiftedPlant`).
    """

    height: float
    X: FloatArray
    thrust: float
    xi: FloatArray


@dataclass(frozen=True)
class LiftedPlant:
    r"""The lifted model restricted to the thrust input, in the form the controller designs on.

    The lifted feedthrough model in deviations from the operating point ``(u0, y0)``, with
    ``dX = X - y0`` and ``du = u - u0``, reads

    .. math:: dX(k+1) = A_l\,dX(k) + (B_l - A_l D)\,du(k) + D\,du(k+1).

    The term ``D du(k+1)`` makes ``X`` a poor state for feedback: the next state depends on
    the next input. Subtracting the feedthrough gives a proper state with no lag and no
    matrix inversion,

    .. math:: \xi = dX - D\,du, \qquad \xi(k+1) = A_l\,\xi(k) + B_l\,du(k),
              \qquad dX = \xi + D\,du,

    which is exactly ``xi = C x`` for the latent N4SID state x, so it needs neither
    ``C^-1`` (whose conditioning the lifting has to police) nor the latent matrices, and every
    component keeps the unit of the output it belongs to (m, m/s, N, N). For the paper's
    ``D = 0`` form (``feedthrough`` false) ``xi = dX``.

    Attributes
    ----------
    dt : float
        Sample time [s].
    A : ndarray, shape (n, n)
        ``Al``.
    B : ndarray, shape (n,)
        Column of ``Bl`` for the thrust input [per N].
    D : ndarray, shape (n,)
        Thrust feedthrough column of ``D`` (zeros when the model has none) [per N].
    y0 : ndarray, shape (n,)
        Output operating point [m, m/s, N, N].
    u0 : float
        Thrust at the operating point [N].
    Bd : ndarray, shape (n,)
        Column of ``Bl`` for the external force, zeros when the model has no such input.
    Dd : ndarray, shape (n,)
        Its feedthrough column of ``D`` (zeros without feedthrough or such input).
    d0 : float
        [N] the external force at the operating point.
    observables : callable or None
        For a plant on the whole dictionary-lifted state (n = 4 + p): ``g(h, w, thrust)``,
        the dictionary, which lifts a 4-value estimate ``[h, w, Fg, Fd]`` to the state
        (see `xi`). None for a 4-state plant.
    """

    dt: float
    A: FloatArray
    B: FloatArray
    D: FloatArray
    y0: FloatArray
    u0: float
    Bd: FloatArray = field(default_factory=lambda: np.zeros(4))
    observables: Any = None
    Dd: FloatArray | None = None
    d0: float = 0.0

    def __post_init__(self) -> None:
        if self.Dd is None:
            object.__setattr__(self, "Dd", np.zeros_like(self.Bd))

    @classmethod
    def from_lifted(cls, model: LiftedLike, thrust_input: str = "thrust",
                    reduction: str = "full") -> LiftedPlant:
        """Take the thrust channel of a lifted model, checking names, shapes and values.

        A dictionary-lifted model (``evie_model.dictionary_model.DictionaryModel``,
        state ``[h, w, Fg, Fd, g]``) gives, by `reduction`:

        ``"outputs"``
            Its 4-output part on the dictionary: with the observables written as the
            dictionary linearised at the operating point (``g ~ g* + G_h dh + G_w dw +
            G_T du_T``), the output rows of the lifted model become a 4-state model
            ``dy+ = (A_yy + A_yg G) dy + (Bl1_y + A_yg G_T) du + D_y du+ + A_yg c``, whose
            constant ``c = g* - x0_g`` is absorbed into the operating point
            (``y0 + (I - A)^-1 A_yg c``). The law then works on ``[h, w, Fg, Fd]``.
        ``"full"`` (default)
            The whole n-state model; `xi` lifts each estimate through the dictionary with
            the thrust it was formed with.

        Raises
        ------
        DesignError
            Outputs not ``[h, w, Fg, Fd]``, no input named `thrust_input`, wrong shapes,
            non-finite entries, ``dt <= 0`` or an unknown `reduction`.
        """
        outputs, inputs, j = _thrust_channel(model, thrust_input, reduction)
        dictionary = getattr(model, "dictionary", None)
        n = len(outputs) + (dictionary.size if dictionary is not None else 0)
        m = len(inputs)

        def read(key: str, shape: tuple[int, ...]) -> FloatArray:
            return finite_array(getattr(model, key), shape, f"model {key}", DesignError,
                                reshape=True)

        Al, Bl, u0 = read("Al", (n, n)), read("Bl", (n, m)), read("u0", (m,))
        D = read("D", (n, m)) if model.feedthrough else np.zeros((n, m))
        y0 = read("x0" if dictionary is not None else "y0", (n,))
        dt = float(model.dt)
        if not (np.isfinite(dt) and dt > 0.0):
            raise DesignError(f"model dt must be > 0, got {dt}")
        observables = None
        if dictionary is not None:
            if reduction == "outputs":
                Al, Bl, D, y0 = _outputs_part(Al, Bl, D, y0, u0, j, dictionary)
            else:
                observables = _observables(dictionary)
        others = [k for k in range(m) if k != j]
        zeros = np.zeros(Al.shape[0])
        Bd = Bl[:, others[0]].copy() if others else zeros
        Dd = D[:, others[0]].copy() if others else zeros
        d0 = float(u0[others[0]]) if others else 0.0
        return cls(dt=dt, A=Al, B=Bl[:, j].copy(), D=D[:, j].copy(), y0=y0, u0=float(u0[j]),
                   Bd=Bd, observables=observables, Dd=Dd, d0=d0)

    @property
    def n(self) -> int:
        """State dimension (4, or 4 + p on a whole dictionary-lifted model)."""
        return self.A.shape[0]

    def xi(self, X: FloatArray, thrust: float) -> FloatArray:
        """Feedthrough-free state ``xi = X - y0 - D (thrust - u0)``.

        Parameters
        ----------
        X : ndarray, shape (4,) or (n,)
            Lifted estimate ``[h, w, Fg, Fd]`` (absolute SI); on a whole dictionary-lifted
            plant it is extended by the observables ``g(h, w, thrust)``.
        thrust : float
            Thrust [N] that the feedthrough part of `X` was formed with (the thrust of the
            step that ended at the sample, which the observables use too).
        """
        X = np.asarray(X, dtype=float)
        if self.observables is not None and X.shape[0] != self.n:
            X = np.concatenate([X, self.observables(float(X[0]), float(X[1]), thrust)])
        return X - self.y0 - self.D * (thrust - self.u0)

    def output(self, xi: FloatArray, thrust: float) -> FloatArray:
        """Lifted output ``X = y0 + xi + D (thrust - u0)`` (absolute SI)."""
        return self.y0 + xi + self.D * (thrust - self.u0)

    def equilibrium(self, height: float) -> Equilibrium:
        r"""Steady state of the model holding ``h = height`` with the external force at u0.

        Solves the square system

        .. math:: (I - A_l)\,\xi^* - B\,du^* = 0, \qquad
                  \xi^*_h + D_h\,du^* = height - y_{0,h}.

        Raises
        ------
        SetpointError
            The system is singular: the model has no steady state that sets the height
            (an integrator or a zero of thrust-to-height at z = 1).
        """
        n = self.n
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = np.eye(n) - self.A
        M[:n, n] = -self.B
        M[n, 0] = 1.0
        M[n, n] = self.D[0]
        rhs = np.zeros(n + 1)
        rhs[n] = height - self.y0[0]
        if np.linalg.cond(M) > 1e12:
            raise SetpointError(
                f"the model has no steady state at h = {height * 1e3:.3f} mm "
                f"(steady-state matrix is singular, cond {np.linalg.cond(M):.2e})")
        sol = np.linalg.solve(M, rhs)
        xi, du = sol[:n], float(sol[n])
        thrust = self.u0 + du
        return Equilibrium(height=float(height), X=self.output(xi, thrust), thrust=thrust,
                           xi=xi)


DELAYS = (0, 1)


def augmented(plant: LiftedPlant, delay: int = 1) -> tuple[FloatArray, FloatArray]:
    r"""Plant plus the previous command and the height-error integrator, ``s+ = Aa s + Ba v``.

    State ``s = [xi; p; z]`` with ``p = u_prev - u0`` the previous command and ``z`` the
    integrated height error [m s]; ``v`` is the command sent now (deviation). ``delay`` says
    which model input ``v`` is:

    * ``delay = 1`` (default): the model's ``u(k)`` is the command in effect *before*
      sample k, i.e. ``p``; the command sent now is ``u(k+1)``. This is the observer's
      convention (it forms the estimate of sample k with the latest command stamped
      strictly before k) and the physical one of the ROS loop: the sample at k ends the
      interval the previous command drove, and ``D u(k+1)`` is the effect the new command
      has at the next sample.

      .. math:: \xi^+ = A_l\,\xi + B\,p, \quad p^+ = v, \quad
                z^+ = z + dt\,(\xi_h + D_h\,p).

    * ``delay = 0``: the command sent at k is the model's ``u(k)`` (a model identified with
      the command aligned to the sample it is computed from):

      .. math:: \xi^+ = A_l\,\xi + B\,v, \quad p^+ = v, \quad
                z^+ = z + dt\,(\xi_h + D_h\,v).

    ``p`` is in the state in both cases so that the command rate ``v - p`` can be weighted.
    Built here rather than with ``dlqr(..., integral_action=...)``, which integrates
    ``C x`` without the feedthrough ``D_h`` and without ``dt``.
    """
    if delay not in DELAYS:
        raise DesignError(f"input delay must be 0 or 1 samples, got {delay!r}")
    n = plant.n
    Aa = np.zeros((n + 2, n + 2))
    Ba = np.zeros((n + 2, 1))
    Aa[:n, :n] = plant.A
    Aa[n + 1, 0] = plant.dt
    Aa[n + 1, n + 1] = 1.0
    Ba[n, 0] = 1.0
    if delay:
        Aa[:n, n] = plant.B
        Aa[n + 1, n] = plant.dt * plant.D[0]
    else:
        Ba[:n, 0] = plant.B
        Ba[n + 1, 0] = plant.dt * plant.D[0]
    return Aa, Ba


def check_closed_loop(plant: LiftedPlant, K: FloatArray, delay: int = 1,
                      max_radius: float = 1.0 - 1e-9) -> NDArray[np.complex128]:
    """Eigenvalues of the augmented closed loop ``Aa - Ba K`` for a gain on ``s``.

    Raises
    ------
    UnstableDesignError
        A closed-loop eigenvalue has modulus >= `max_radius`.
    """
    Aa, Ba = augmented(plant, delay)
    eig = np.linalg.eigvals(Aa - Ba @ np.asarray(K, dtype=float).reshape(1, -1))
    if not np.all(np.isfinite(eig)) or np.max(np.abs(eig)) >= max_radius:
        raise UnstableDesignError(
            "closed loop is not stable: eigenvalues " + _format_eigs(eig)
            + f" (|z| max {np.max(np.abs(eig)):.6f} >= {max_radius})")
    return np.sort_complex(eig)


def _thrust_channel(model: LiftedLike, thrust_input: str, reduction: str
                    ) -> tuple[tuple[str, ...], tuple[str, ...], int]:
    """The model's outputs and inputs and the thrust's index, names and `reduction` checked."""
    outputs = tuple(model.outputs)
    if outputs != STATE_NAMES:
        raise DesignError(f"model outputs must be {list(STATE_NAMES)}, got {list(outputs)}")
    inputs = tuple(model.inputs)
    if thrust_input not in inputs:
        raise DesignError(f"model has no input {thrust_input!r} (inputs: {list(inputs)})")
    if reduction not in REDUCTIONS:
        raise DesignError(f"reduction must be one of {list(REDUCTIONS)}, got {reduction!r}")
    return outputs, inputs, inputs.index(thrust_input)


def _observables(dictionary: Any) -> Callable[[float, float, float], FloatArray]:
    """``g(h, w, thrust)`` of the dictionary for one estimate (`LiftedPlant.observables`)."""
    # The one-sample evaluator the observer uses (same clamping as evaluate):
    # the batch path costs 50 us a call, this one under 10.
    measure = dictionary.measurer()

    def observables(h: float, w: float, thrust: float) -> FloatArray:
        return measure(h, w, thrust)[0][2:]

    return observables


def _format_eigs(eig: NDArray[np.complex128]) -> str:
    return "[" + ", ".join(f"{z.real:.4f}{z.imag:+.4f}j" for z in np.sort_complex(eig)) + "]"


def _outputs_part(Al: FloatArray, Bl: FloatArray, D: FloatArray, x0: FloatArray,
                  u0: FloatArray, j: int, dictionary: Any
                  ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The 4-output part of a dictionary-lifted model (see `LiftedPlant.from_lifted`)."""
    q = len(STATE_NAMES)
    h0, w0, T0 = float(x0[0]), float(x0[1]), float(u0[j])
    g0 = dictionary.evaluate([h0], [w0], [T0])[0]
    J = dictionary.jacobian([h0], [w0], [T0])[0]  # (p, 2): d/dh, d/dw
    dT = 1e-3 * max(abs(T0), 1e-3)  # g is affine in the thrust: the difference is exact
    GT = (dictionary.evaluate([h0], [w0], [T0 + dT])[0] - g0) / dT
    G = np.zeros((J.shape[0], q))
    G[:, :2] = J
    Ayy, Ayg = Al[:q, :q], Al[:q, q:]
    A4 = Ayy + Ayg @ G
    B1 = Bl[:q] - Al[:q] @ D  # input matrix of u[k] (rows of the outputs)
    B1[:, j] += Ayg @ GT
    D4 = D[:q].copy()
    c = g0 - x0[q:]
    shift = np.linalg.solve(np.eye(q) - A4, Ayg @ c)
    return A4, B1 + A4 @ D4, D4, x0[:q] + shift
