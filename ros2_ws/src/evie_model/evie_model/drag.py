"""Hydrodynamic heave drag models Fd(h, w): linear, quadratic, mixed, squeeze film + quadratic."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from evie_model.errors import ParameterError
from evie_model.plant_params import PlantParams, param_value

__all__ = [
    "Drag",
    "LinearDrag",
    "QuadraticDrag",
    "MixedDrag",
    "SqueezeFilmQuadraticDrag",
    "make_drag",
]

ArrayLike = float | np.ndarray
#: Scalar fast path ``fd(h, w) -> Fd`` [N], h >= 0 [m], w [m/s].
ScalarDrag = Callable[[float, float], float]


class Drag:
    """Interface: ``force(h, w)`` [N], vectorised, opposing w (positive away from the surface).

    ``linear_coefficient(h)`` is dFd/dw at w = 0 negated [N s/m] (the part of the drag that a
    linearisation keeps); ``quadratic_coefficient`` is Z_ww [N s^2/m^2].
    """

    quadratic_coefficient: ArrayLike = 0.0

    def force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def linear_coefficient(self, h: ArrayLike) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def scalar(self) -> ScalarDrag:  # pragma: no cover - interface
        raise NotImplementedError


def _scalar_coeffs(*values: ArrayLike) -> list[float]:
    if any(np.ndim(v) for v in values):
        raise ParameterError("params", "the scalar path needs scalar coefficients")
    return [float(v) for v in values]


class LinearDrag(Drag):
    """``Fd = -Z_w w`` [N]; Z_w [N s/m]."""

    def __init__(self, zw: ArrayLike) -> None:
        self.zw = zw

    def force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:
        return -self.zw * np.asarray(w, dtype=float)

    def linear_coefficient(self, h: ArrayLike) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.zw, dtype=float), np.shape(h)).copy()

    def scalar(self) -> ScalarDrag:
        (zw,) = _scalar_coeffs(self.zw)
        return lambda h, w: -zw * w


class QuadraticDrag(Drag):
    """``Fd = -Z_ww |w| w`` [N]; Z_ww [N s^2/m^2]. Its linearisation at w = 0 has no damping."""

    def __init__(self, zww: ArrayLike) -> None:
        self.quadratic_coefficient = zww

    def force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        return -self.quadratic_coefficient * np.abs(w) * w

    def linear_coefficient(self, h: ArrayLike) -> np.ndarray:
        return np.zeros(np.shape(h))

    def scalar(self) -> ScalarDrag:
        (zww,) = _scalar_coeffs(self.quadratic_coefficient)
        return lambda h, w: -zww * abs(w) * w


class MixedDrag(Drag):
    """``Fd = -(Z_w + Z_ww |w|) w`` [N]."""

    def __init__(self, zw: ArrayLike, zww: ArrayLike) -> None:
        self.zw = zw
        self.quadratic_coefficient = zww

    def force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        return -(self.zw + self.quadratic_coefficient * np.abs(w)) * w

    def linear_coefficient(self, h: ArrayLike) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.zw, dtype=float), np.shape(h)).copy()

    def scalar(self) -> ScalarDrag:
        zw, zww = _scalar_coeffs(self.zw, self.quadratic_coefficient)
        return lambda h, w: -(zw + zww * abs(w)) * w


class SqueezeFilmQuadraticDrag(Drag):
    """Squeeze film plus quadratic drag (default).

    .. math:: F_d = -\\frac{c_0}{(h + h_c)^3} w - Z_{ww} |w| w

    Reynolds' squeeze-film law for the water under the plate dominates at tiny gaps (linear
    in w); bluff-body drag dominates further out. h is taken as max(h, 0), so in contact the
    film coefficient is its maximum ``c0 / hc^3``.

    Parameters
    ----------
    c0 : float or ndarray
        [N s m^2].
    hc : float or ndarray
        [m], > 0.
    zww : float or ndarray
        [N s^2/m^2].
    """

    def __init__(self, c0: ArrayLike, hc: ArrayLike, zww: ArrayLike) -> None:
        self.c0 = c0
        self.hc = hc
        self.quadratic_coefficient = zww

    def linear_coefficient(self, h: ArrayLike) -> np.ndarray:
        g = np.maximum(h, 0.0) + self.hc
        return self.c0 / (g * g * g)

    def force(self, h: ArrayLike, w: ArrayLike) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        return -(self.linear_coefficient(h) + self.quadratic_coefficient * np.abs(w)) * w

    def scalar(self) -> ScalarDrag:
        c0, hc, zww = _scalar_coeffs(self.c0, self.hc, self.quadratic_coefficient)

        def fd(h: float, w: float) -> float:
            g = h + hc
            return -(c0 / (g * g * g) + zww * abs(w)) * w
        return fd


def make_drag(params: PlantParams | Sequence[PlantParams]) -> Drag:
    """The drag model named by ``params.drag_model`` (one set or a batch)."""
    model = param_value(params, "drag_model")
    zw = param_value(params, "drag_linear")
    zww = param_value(params, "drag_quadratic")
    if model == "linear":
        return LinearDrag(zw)
    if model == "quadratic":
        return QuadraticDrag(zww)
    if model == "mixed":
        return MixedDrag(zw, zww)
    return SqueezeFilmQuadraticDrag(
        param_value(params, "squeeze_c0"), param_value(params, "squeeze_hc"), zww
    )
