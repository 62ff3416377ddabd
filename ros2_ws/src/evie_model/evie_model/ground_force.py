"""Ground-force families Fg(h, V): analytic jet, forward motion, and tabulated (PCHIP) curves."""

from __future__ import annotations

import bisect
import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import PchipInterpolator

from evie_model.errors import GroundForceTableError, ParameterError
from evie_model.plant_params import PlantParams, param_value
from evie_ros_common.errors import FileRefusedError
from evie_ros_common.files import read_text_file
from evie_ros_common.robot import K_THRUST

#: Largest ground-force table file [bytes] (a CFD curve of thousands of rows is 100 kB).
MAX_TABLE_BYTES = 2**20

__all__ = [
    "GroundForce",
    "JetGroundForce",
    "ForwardMotionGroundForce",
    "TabulatedGroundForce",
    "make_ground_force",
]

ArrayLike = float | np.ndarray
#: Scalar fast path: ``fg(h, v_squared) -> Fg`` [N] with h [m] >= 0 and V^2 [V^2].
ScalarForce = Callable[[float, float], float]


class GroundForce:
    """Interface of a ground-force family (vertical, positive away from the surface).

    ``force(h, v)`` is vectorised: h [m] and v [V] broadcast (numpy arrays or floats); heights
    below 0 are evaluated at 0 (the contact model takes over there). ``phi(h)`` is the
    dimensionless shape ``Fg / (k_T V^2 A/A_ref)``.
    """

    def phi(self, h: ArrayLike) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def force(self, h: ArrayLike, v: ArrayLike) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def scalar(self) -> ScalarForce:  # pragma: no cover - interface
        """A pure-Python ``fg(h, v_squared)`` for one trajectory (coefficients must be scalars)."""
        raise NotImplementedError


class JetGroundForce(GroundForce):
    """Analytic jet ground force of docs/design.md.

    .. math::

        F_g(h, V) = k_T V^2 \\frac{A}{A_{ref}} \\varphi(h), \\qquad
        \\varphi(h) = P_c e^{-h/l_p} - S M_r(h) \\frac{h}{l_s} e^{1 - h/l_s}
                     + F_f e^{-((h - h_f)/w_f)^2}

    with the roughness modifier
    :math:`M_r = 1 + g (\\epsilon_r/\\epsilon_{ref}) \\tanh((h_r - h)/w_r)` (1 when smooth):
    roughness strengthens suction below h_r and weakens it above (paper's Fig. 8).
    Since ``T = k_T V^2`` this is ``Fg_ref(h) (V/V_ref)^2`` (Fig. 5: Fg/V^2 is one curve).

    Parameters
    ----------
    k_thrust : float or ndarray
        k_T [N/V^2].
    area_ratio : float or ndarray
        A / A_ref [-].
    pc, lp, s, ls, ff, hf, wf : float or ndarray
        Shape constants: Pc [-], lp [m], S [-], ls [m], Ff [-], hf [m], wf [m].
    roughness, roughness_ref, roughness_gain, roughness_h, roughness_w : float or ndarray
        eps_r [-], eps_ref [-], g [-], h_r [m], w_r [m].

    Arrays (shape (n,)) give one curve per trajectory of a batch.
    """

    def __init__(
        self,
        k_thrust: ArrayLike = K_THRUST,
        area_ratio: ArrayLike = 1.0,
        pc: ArrayLike = 2.0,
        lp: ArrayLike = 2.5e-3,
        s: ArrayLike = 1.0,
        ls: ArrayLike = 6e-3,
        ff: ArrayLike = 0.15,
        hf: ArrayLike = 45e-3,
        wf: ArrayLike = 15e-3,
        roughness: ArrayLike = 0.0,
        roughness_ref: ArrayLike = 0.008,
        roughness_gain: ArrayLike = 0.25,
        roughness_h: ArrayLike = 8e-3,
        roughness_w: ArrayLike = 4e-3,
    ) -> None:
        self.k_thrust = k_thrust
        self.area_ratio = area_ratio
        self.pc, self.lp, self.s, self.ls = pc, lp, s, ls
        self.ff, self.hf, self.wf = ff, hf, wf
        self.rough_amp = roughness_gain * np.asarray(roughness) / roughness_ref
        if np.ndim(self.rough_amp) == 0:
            self.rough_amp = float(self.rough_amp)
        self.roughness_h, self.roughness_w = roughness_h, roughness_w

    @classmethod
    def from_params(cls, params: PlantParams | Sequence[PlantParams]) -> JetGroundForce:
        """Build from one PlantParams or a batch of them."""
        return cls(**_jet_kwargs(params))

    def roughness_modifier(self, h: ArrayLike) -> np.ndarray:
        """M_r(h) [-]: > 1 below h_r (stronger suction), < 1 above (weaker)."""
        h = np.maximum(h, 0.0)
        return 1.0 + self.rough_amp * np.tanh((self.roughness_h - h) / self.roughness_w)

    def phi(self, h: ArrayLike) -> np.ndarray:
        """Dimensionless shape phi(h) [-]; phi(0) = Pc (+ a negligible fountain tail)."""
        h = np.maximum(h, 0.0)
        x = h / self.ls
        z = (h - self.hf) / self.wf
        return (
            self.pc * np.exp(-h / self._lp())
            - self.s * self.roughness_modifier(h) * x * np.exp(1.0 - x)
            + self.ff * np.exp(-z * z)
        )

    def force(self, h: ArrayLike, v: ArrayLike) -> np.ndarray:
        """Fg [N] at gap h [m] and pump voltage v [V]."""
        v = np.asarray(v, dtype=float)
        return self.k_thrust * v * v * self.area_ratio * self.phi(h)

    def _lp(self) -> ArrayLike:
        return self.lp

    def scalar(self) -> ScalarForce:
        c = [self.k_thrust, self.area_ratio, self.pc, self._lp(), self.s, self.ls, self.ff,
             self.hf, self.wf, self.rough_amp, self.roughness_h, self.roughness_w]
        if any(np.ndim(v) for v in c):
            raise ParameterError("params", "the scalar path needs scalar coefficients")
        kt, ar, pc, lp, s, ls, ff, hf, wf, ra, rh, rw = (float(v) for v in c)
        gain = kt * ar
        ilp, ils, iwf, irw = 1.0 / lp, 1.0 / ls, 1.0 / wf, 1.0 / rw
        exp, tanh = math.exp, math.tanh

        if ra == 0.0:
            def fg(h: float, vsq: float) -> float:
                x = h * ils
                z = (h - hf) * iwf
                return gain * vsq * (pc * exp(-h * ilp) - s * x * exp(1.0 - x)
                                     + ff * exp(-z * z))
        else:
            def fg(h: float, vsq: float) -> float:
                x = h * ils
                z = (h - hf) * iwf
                mr = 1.0 + ra * tanh((rh - h) * irw)
                return gain * vsq * (pc * exp(-h * ilp) - s * mr * x * exp(1.0 - x)
                                     + ff * exp(-z * z))
        return fg


class ForwardMotionGroundForce(JetGroundForce):
    """Jet family while moving forward at speed U (paper's Fig. 2).

    Forward motion sweeps fluid through the gap and thins the pressure cushion: the film
    decay length shrinks as

    .. math:: l_p(U) = \\frac{l_p}{1 + a (U/U_{ref})^2},

    with ``a`` chosen at construction so that at ``U = U_ref`` the film/suction zero crossing
    (phi = 0) sits at ``h0_ref`` (1.5 mm for 0.5 m/s by default, instead of about 2.5 mm at
    rest). The suction and fountain terms are those of the jet family; U = 0 gives it back.
    This interpretation is ours (the paper gives only the zero crossing).

    Parameters
    ----------
    speed, speed_ref : float
        U and U_ref [m/s].
    zero_crossing_ref : float
        Zero crossing h0_ref [m] at U_ref.
    **jet : Any
        JetGroundForce parameters.
    """

    def __init__(
        self,
        speed: float = 0.5,
        speed_ref: float = 0.5,
        zero_crossing_ref: float = 1.5e-3,
        **jet: Any,
    ) -> None:
        super().__init__(**jet)
        h0 = zero_crossing_ref
        x0 = h0 / self.ls
        suction = self.s * self.roughness_modifier(h0) * x0 * np.exp(1.0 - x0)
        z = (h0 - self.hf) / self.wf
        ratio = (suction - self.ff * np.exp(-z * z)) / self.pc
        if np.any(ratio <= 0.0) or np.any(ratio >= 1.0):
            raise ParameterError(
                "forward_zero_crossing",
                f"no film decay length puts phi = 0 at {h0} m with these suction constants",
            )
        lp_ref = -h0 / np.log(ratio)
        a = self.lp / lp_ref - 1.0
        denom = 1.0 + a * (np.asarray(speed) / speed_ref) ** 2
        if np.any(denom <= 0.0):
            raise ParameterError("forward_speed", f"too large for this fit, got {speed}")
        self.speed = speed
        lp_u = self.lp / denom
        self.lp_forward = float(lp_u) if np.ndim(lp_u) == 0 else lp_u

    @classmethod
    def from_params(cls, params: PlantParams | Sequence[PlantParams]) -> ForwardMotionGroundForce:
        return cls(
            speed=param_value(params, "forward_speed"),
            speed_ref=param_value(params, "forward_speed_ref"),
            zero_crossing_ref=param_value(params, "forward_zero_crossing"),
            **_jet_kwargs(params),
        )

    def _lp(self) -> ArrayLike:
        return self.lp_forward


class TabulatedGroundForce(GroundForce):
    """Ground force from a measured or CFD table (h_i, Fg_i) at voltage V_tab.

    .. math:: F_g(h, V) = \\frac{A}{A_{ref}} \\left(\\frac{V}{V_{tab}}\\right)^2 P(h)

    where P is the monotone piecewise-cubic (PCHIP) interpolant of the table: it never
    overshoots between samples. Outside the table h is clamped to [h_1, h_n] (so end the table
    where Fg has died out). ``phi = P / (k_T V_tab^2)``.

    Parameters
    ----------
    h, fg : ndarray
        Heights [m] (strictly increasing, >= 0, at least 4) and forces [N].
    v_ref : float
        V_tab [V].
    k_thrust : float
        k_T [N/V^2], only for ``phi``.
    area_ratio : float or ndarray
        A / A_ref [-].
    source : str
        Name used in error messages.
    """

    def __init__(
        self,
        h: Sequence[float] | np.ndarray,
        fg: Sequence[float] | np.ndarray,
        v_ref: float = 12.0,
        k_thrust: float = K_THRUST,
        area_ratio: ArrayLike = 1.0,
        source: str = "<array>",
    ) -> None:
        h = np.asarray(h, dtype=float)
        fg = np.asarray(fg, dtype=float)
        _check_table(h, fg, source)
        self.h = h
        self.fg = fg
        self.v_ref = float(v_ref)
        self.k_thrust = float(k_thrust)
        self.area_ratio = area_ratio
        self.source = source
        self._pchip = PchipInterpolator(h, fg, extrapolate=False)

    @classmethod
    def from_csv(
        cls,
        path: str | Path,
        v_ref: float = 12.0,
        k_thrust: float = K_THRUST,
        area_ratio: ArrayLike = 1.0,
    ) -> TabulatedGroundForce:
        """Load a CSV with a header ``h,fg`` (units may follow, e.g. ``h [m],fg [N]``).

        Lines starting with ``#`` are comments. Raises GroundForceTableError naming the row
        for non-numeric, NaN, negative or unsorted heights and for wrong column counts.
        """
        source = str(path)
        try:
            text = read_text_file(path, MAX_TABLE_BYTES, "ground-force table")
        except FileRefusedError as exc:
            raise GroundForceTableError(source, None, exc.reason) from None
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        rows = list(csv.reader(lines))
        if not rows:
            raise GroundForceTableError(source, None, "empty (need a header h,fg and rows)")
        header = [c.strip().lower() for c in rows[0]]
        names = [c.split("[")[0].split("(")[0].strip() for c in header]
        if names != ["h", "fg"]:  # (never quote the file: it may be anything the path named)
            raise GroundForceTableError(
                source, None, f"the first line must be the header 'h,fg' (m, N), with "
                f"{len(header)} column(s) it is not"
            )
        hs: list[float] = []
        fs: list[float] = []
        for i, row in enumerate(rows[1:], start=1):
            if len(row) != 2:
                raise GroundForceTableError(source, i, f"needs 2 columns, got {len(row)}")
            for j, (cell, out) in enumerate(((row[0], hs), (row[1], fs))):
                try:
                    out.append(float(cell))
                except ValueError:
                    raise GroundForceTableError(
                        source, i, f"column {('h', 'fg')[j]} is not a number") from None
        return cls(hs, fs, v_ref=v_ref, k_thrust=k_thrust, area_ratio=area_ratio, source=source)

    @classmethod
    def from_params(cls, params: PlantParams | Sequence[PlantParams]) -> TabulatedGroundForce:
        return cls.from_csv(
            param_value(params, "ground_force_table"),
            v_ref=float(np.mean(param_value(params, "table_voltage"))),
            k_thrust=float(np.mean(param_value(params, "k_thrust"))),
            area_ratio=_area_ratio(params),
        )

    def table_force(self, h: ArrayLike) -> np.ndarray:
        """P(h) [N]: the interpolated table at V_tab, h clamped to the table's range."""
        return self._pchip(np.clip(h, self.h[0], self.h[-1]))

    def phi(self, h: ArrayLike) -> np.ndarray:
        return self.table_force(h) / (self.k_thrust * self.v_ref**2)

    def force(self, h: ArrayLike, v: ArrayLike) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return self.area_ratio * (v / self.v_ref) ** 2 * self.table_force(h)

    def scalar(self) -> ScalarForce:
        if np.ndim(self.area_ratio):
            raise ParameterError("params", "the scalar path needs scalar coefficients")
        xs = [float(x) for x in self.h]
        coef = [tuple(float(c) for c in col) for col in self._pchip.c.T]
        lo, hi, last = xs[0], xs[-1], len(xs) - 2
        scale = float(self.area_ratio) / self.v_ref**2
        right = bisect.bisect_right

        def fg(h: float, vsq: float) -> float:
            if h <= lo:
                h = lo
            elif h >= hi:
                h = hi
            i = right(xs, h) - 1
            if i > last:
                i = last
            a, b, c, d = coef[i]
            dx = h - xs[i]
            return scale * vsq * (((a * dx + b) * dx + c) * dx + d)
        return fg


def make_ground_force(params: PlantParams | Sequence[PlantParams]) -> GroundForce:
    """The ground-force family named by ``params.ground_force`` (one set or a batch)."""
    family = param_value(params, "ground_force")
    if family == "jet":
        return JetGroundForce.from_params(params)
    if family == "forward":
        return ForwardMotionGroundForce.from_params(params)
    return TabulatedGroundForce.from_params(params)


def _area_ratio(params: PlantParams | Sequence[PlantParams]) -> ArrayLike:
    length = param_value(params, "plate_length")
    width = param_value(params, "plate_width")
    return np.pi / 4.0 * length * width / param_value(params, "reference_area")


def _jet_kwargs(params: PlantParams | Sequence[PlantParams]) -> dict[str, Any]:
    names = ("pc", "lp", "s", "ls", "ff", "hf", "wf")
    kw = {n: param_value(params, "gf_" + n) for n in names}
    for n in ("roughness", "roughness_ref", "roughness_gain", "roughness_h", "roughness_w"):
        kw[n] = param_value(params, n)
    kw["k_thrust"] = param_value(params, "k_thrust")
    kw["area_ratio"] = _area_ratio(params)
    return kw


def _check_table(h: np.ndarray, fg: np.ndarray, source: str) -> None:
    if h.ndim != 1 or fg.shape != h.shape:
        raise GroundForceTableError(source, None, "h and fg must be 1-D of equal length")
    for i in range(h.size):
        if not (math.isfinite(h[i]) and math.isfinite(fg[i])):
            raise GroundForceTableError(source, i + 1, f"non-finite value ({h[i]}, {fg[i]})")
        if h[i] < 0.0:
            raise GroundForceTableError(source, i + 1, f"height must be >= 0, got {h[i]}")
        if i and h[i] <= h[i - 1]:
            raise GroundForceTableError(
                source, i + 1, f"heights must increase strictly ({h[i]} after {h[i - 1]})"
            )
    if h.size < 4:
        raise GroundForceTableError(source, None, f"needs at least 4 rows, got {h.size}")
