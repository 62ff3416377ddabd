"""EVIE's nonlinear heave plant: state [h, w], input [V, F_ext], python-control updfcn form."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_model.drag import Drag, make_drag
from evie_model.ground_force import GroundForce, make_ground_force
from evie_model.plant_params import PlantParams, param_value

__all__ = ["Plant", "ForceBreakdown", "ScalarAccel"]

ArrayLike = float | np.ndarray
#: Scalar fast path ``acc(h, w, v_squared, f_ext) -> dw/dt`` [m/s^2] (v_squared after limits).
ScalarAccel = Callable[[float, float, float, float], float]


@dataclass(frozen=True)
class ForceBreakdown:
    """Vertical forces on the body [N], positive away from the surface (arrays or floats).

    ``net_weight`` is the magnitude W_net (it acts toward the surface, so it enters the sum
    with a minus sign); ``voltage`` is the pump voltage after the limits [V].
    """

    ground: np.ndarray
    drag: np.ndarray
    jet: np.ndarray
    external: np.ndarray
    contact: np.ndarray
    net_weight: np.ndarray
    voltage: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """Resultant ``-W_net + Fj + Fg + Fd + F_c + F_ext`` [N]."""
        return (
            self.jet + self.ground + self.drag + self.contact + self.external - self.net_weight
        )


class Plant:
    """EVIE's vertical (heave) dynamics near a surface.

    .. math::

        \\dot h = w, \\qquad
        S_z \\dot w = -W_{net} + F_j(V) + F_g(h, V) + F_d(h, w) + F_c(h, w) + F_{ext}

    with ``Sz = mass + added mass``, jet thrust ``Fj = T = k_T V^2`` (V clipped to
    [v_min, v_max]) pushing away from the surface, ground force ``Fg = T phi(h) A/A_ref``,
    drag Fd, and the contact spring-damper ``Fc = max(0, -k_c h - c_c w)`` for h < 0 (plus the
    same stop, mirrored, past the optional travel limit). Fg and Fd are evaluated at max(h, 0).

    Sign convention (the one that reproduces the paper's Fig. 10): the jet's reaction thrust
    and the ground force both act on the body; with ``W_net = beta T`` the static balance is
    ``phi(h*) = beta - 1``. beta > 1 gives one stable point on the film; beta < 1 also gives
    an unstable point beyond the suction peak, past which the net thrust ``T - W_net > 0``
    carries the body away (escape).

    Parameters
    ----------
    params : PlantParams or sequence of PlantParams
        One parameter set, or a batch: then every coefficient is an array of shape (n,) and
        states have shape (2, n) (or (2, ..., n)), one trajectory per parameter set.
    ground_force, drag : optional
        Override the families built from ``params`` (e.g. a TabulatedGroundForce built from
        arrays).
    """

    def __init__(
        self,
        params: PlantParams | Sequence[PlantParams] | None = None,
        ground_force: GroundForce | None = None,
        drag: Drag | None = None,
    ) -> None:
        if params is None:
            params = PlantParams()
        if not isinstance(params, PlantParams):
            params = tuple(params)
        self.params = params
        self.batch_size: int | None = None if isinstance(params, PlantParams) else len(params)
        self.ground = ground_force if ground_force is not None else make_ground_force(params)
        self.drag = drag if drag is not None else make_drag(params)
        pv = lambda name: param_value(params, name)  # noqa: E731
        self.sz = pv("mass") + pv("added_mass")
        self.k_thrust = pv("k_thrust")
        self.v_min = pv("v_min")
        self.v_max = pv("v_max")
        self.net_weight = pv("net_weight")
        self.contact_stiffness = pv("contact_stiffness")
        self.contact_damping = pv("contact_damping")
        self.travel_limit = pv("travel_limit")

    # ------------------------------------------------------------------ pieces
    def voltage(self, v: ArrayLike) -> np.ndarray:
        """Voltage actually applied [V]: v clipped to [v_min, v_max]."""
        return np.clip(np.asarray(v, dtype=float), self.v_min, self.v_max)

    def thrust(self, v: ArrayLike) -> np.ndarray:
        """Jet thrust ``T = k_T V^2`` [N] at command v [V] (after the limits).

        This is the identification input u_j of the lifted model.
        """
        vc = self.voltage(v)
        return self.k_thrust * vc * vc

    def contact_force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:
        """Contact (and travel-limit) spring-damper force [N]; zero inside the free range."""
        h = np.asarray(h, dtype=float)
        w = np.asarray(w, dtype=float)
        k, c = self.contact_stiffness, self.contact_damping
        fc = np.where(h < 0.0, np.maximum(0.0, -k * h - c * w), 0.0)
        if self.travel_limit is not None:
            over = h - self.travel_limit
            fc = fc + np.where(over > 0.0, np.minimum(0.0, -k * over - c * w), 0.0)
        return fc

    def forces(self, x: np.ndarray, u: np.ndarray) -> ForceBreakdown:
        """All forces at state x = [h, w] (m, m/s) and input u = [V, F_ext] (V, N).

        x and u have shape (2, ...) and broadcast against each other and the batch.
        """
        h, w = np.asarray(x[0], dtype=float), np.asarray(x[1], dtype=float)
        v = self.voltage(u[0])
        fext = np.asarray(u[1], dtype=float)
        hp = np.maximum(h, 0.0)
        jet = self.k_thrust * v * v
        shape = np.broadcast_shapes(h.shape, v.shape, fext.shape, np.shape(self.net_weight))
        return ForceBreakdown(
            ground=np.broadcast_to(self.ground.force(hp, v), shape),
            drag=np.broadcast_to(self.drag.force(hp, w), shape),
            jet=np.broadcast_to(jet, shape),
            external=np.broadcast_to(fext, shape),
            contact=np.broadcast_to(self.contact_force(h, w), shape),
            net_weight=np.broadcast_to(self.net_weight, shape),
            voltage=np.broadcast_to(v, shape),
        )

    def accel(self, h: ArrayLike, w: ArrayLike, v: ArrayLike, fext: ArrayLike) -> np.ndarray:
        """dw/dt [m/s^2] at gap h, velocity w, voltage v (clipped here) and push fext."""
        vc = self.voltage(v)
        hp = np.maximum(h, 0.0)
        total = (
            self.k_thrust * vc * vc
            + self.ground.force(hp, vc)
            + self.drag.force(hp, w)
            + self.contact_force(h, w)
            + fext
            - self.net_weight
        )
        return total / self.sz

    def f(
        self,
        t: float,
        x: np.ndarray,
        u: np.ndarray,
        params: Mapping[str, Any] | None = None,
    ) -> np.ndarray:
        """State derivative, python-control ``updfcn(t, x, u, params)`` convention.

        Parameters
        ----------
        t : float
            Time [s] (the plant is time-invariant).
        x : ndarray, shape (2, ...)
            [h (m), w (m/s)].
        u : ndarray, shape (2, ...)
            [V (V), F_ext (N)].
        params : mapping, optional
            PlantParams fields to override for this call (slow: rebuilds the plant); None or
            empty uses this plant.

        Returns
        -------
        ndarray, shape (2, ...)
            [dh/dt (m/s), dw/dt (m/s^2)].
        """
        plant = self
        if params:
            if not isinstance(self.params, PlantParams):
                raise TypeError("params overrides need a single-parameter-set plant")
            plant = Plant(self.params.replace(**dict(params)))
        x = np.asarray(x, dtype=float)
        a = plant.accel(x[0], x[1], u[0], u[1])
        return np.stack(np.broadcast_arrays(x[1], a))

    # ------------------------------------------------------------------ fast path
    def _scalar_parts(self) -> tuple[Any, Any, Callable[[float, float], float]]:
        """``fg(h, v_squared)``, ``fd(h, w)`` and the contact force ``fc(h, w)`` in pure
        Python (Fg and Fd take the gap clipped at 0, as :meth:`forces` does)."""
        if self.batch_size is not None:
            raise TypeError("the scalar path needs a single-parameter-set plant")
        k = float(self.contact_stiffness)
        c = float(self.contact_damping)
        lim = None if self.travel_limit is None else float(self.travel_limit)

        def fc(h: float, w: float) -> float:
            f = 0.0
            if h <= 0.0:
                f = -k * h - c * w
                if f < 0.0:
                    f = 0.0
            if lim is not None and h > lim:
                ft = -k * (h - lim) - c * w
                if ft < 0.0:
                    f += ft
            return f
        return self.ground.scalar(), self.drag.scalar(), fc

    def scalar_accel(self) -> ScalarAccel:
        """A pure-Python ``acc(h, w, v_squared, f_ext)`` for one trajectory.

        Same model as :meth:`accel` (tests check they agree to rounding), about 30x faster
        than numpy on scalars; ``v_squared`` is the squared voltage after the limits.
        """
        fg, fd, fc = self._scalar_parts()
        kt = float(self.k_thrust)
        wn = float(self.net_weight)
        isz = 1.0 / float(self.sz)

        def acc(h: float, w: float, vsq: float, fext: float) -> float:
            hp = h if h > 0.0 else 0.0
            return (kt * vsq + fg(hp, vsq) + fd(hp, w) + fc(h, w) + fext - wn) * isz
        return acc

    def scalar_forces(self) -> Callable[[float, float, float], tuple[float, float, float]]:
        """A pure-Python ``forces(h, w, v_squared) -> (Fg, Fd, Fc)`` [N] for one trajectory,
        the state-dependent part of :meth:`forces` (tests check they agree to rounding)."""
        fg, fd, fc = self._scalar_parts()

        def forces(h: float, w: float, vsq: float) -> tuple[float, float, float]:
            hp = h if h > 0.0 else 0.0
            return fg(hp, vsq), fd(hp, w), fc(h, w)
        return forces
