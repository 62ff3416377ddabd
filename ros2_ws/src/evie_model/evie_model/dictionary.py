"""The generic dictionary of observables g(h, w, T): Gaussian RBFs in height times {1, T, w}.

For the dictionary-lifted model (``evie_model.dictionary_model``) the lifted state is
``X = [h, w, Fg, Fd, g(h, w, T)]``: the four outputs and p observables, functions of what the
robot measures (gap h [m], velocity w [m/s]) and of the thrust T [N] it commands. The
dictionary is generic, no physics formula: with ``r_i(h) = exp(-((h - c_i) / s_i)^2 / 2)``,
``t = T / T_s`` and ``v = w / w_s`` (scales that make every observable of order one),

    g = [r_1 f, r_2 f, ..., r_q f, e],      f = [1, t, v] (the ``products``, in that order),
                                            e = [v |v|]   (the ``extras``),

so p = q * len(products) + len(extras), centre-major (``r_1, r_1 t, r_1 v, r_2, ...``). The
centres are log-spaced over the identified heights (dense near the surface, where the
forces change fastest), each width the local spacing of the centres.

The same RBFs lift the known push into the model's input (``input_products``): with
``f_e = F_ext / F_s``, the q input observables of the step from t_k to t_k+1 are

    v[k+1] = r(h[k]) f_e[k+1],

the RBFs of the sample the step starts from times the push over the step (a push moves
the velocity, and so the drag, by an amount that depends on where it starts). They are
functions of a measured height and a known input, so the model stays linear in its state.

Every number that defines g is in :meth:`RbfDictionary.to_dict`, which the model file stores:
a reader rebuilds g from it alone, and the file's ``check`` evaluation lets them verify it.
The dictionary was identified on ``height_range``; :meth:`RbfDictionary.measure` clamps a
height outside it to the nearest edge and says so (the observer counts it and the runtime
reports the estimate DEGRADED), so it is never extrapolated silently.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_model.errors import DataShapeError, ModelError
from evie_ros_common import param_table
from evie_ros_common.errors import ParameterValueError

__all__ = [
    "KIND",
    "PRODUCTS",
    "EXTRAS",
    "INPUT_PRODUCTS",
    "RbfDictionary",
    "generic_dictionary",
]

#: The dictionary kind this module builds and reads.
KIND = "gaussian_rbf_products"
#: Factors an RBF may be multiplied by: 1, the scaled thrust t = T / T_s, the scaled velocity
#: v = w / w_s.
PRODUCTS: tuple[str, ...] = ("one", "thrust", "velocity")
#: Observables outside the RBF products: ``velocity_abs_velocity`` = v |v|.
EXTRAS: tuple[str, ...] = ("velocity_abs_velocity",)
#: Known inputs the RBFs lift into the model's input (module docstring).
INPUT_PRODUCTS: tuple[str, ...] = ("external_force",)
_EQUATION = ("g = [r_1 f, ..., r_q f, extras], r_i = exp(-((h - c_i)/s_i)^2 / 2), "
             "f = products of [1, T/thrust_scale, w/velocity_scale], "
             "velocity_abs_velocity = (w/velocity_scale) |w/velocity_scale|; "
             "input observables of the step k -> k+1: r_i(h[k]) F_ext[k+1]/force_scale "
             "for input_products [external_force]; "
             "h outside height_range is clamped to it (and reported)")
_KEYS = ("kind", "equation", "height_range", "centres", "widths", "products", "extras",
         "input_products", "thrust_scale", "velocity_scale", "force_scale", "names",
         "input_names", "check")
_OPTIONAL_KEYS = ("equation", "check", "names", "input_names", "input_products",
                  "force_scale")


def _positive(key: str, value: object) -> float:
    """``value`` > 0 (param_table, the one validator), or a ModelError naming ``key``."""
    try:
        return param_table.positive(key, value)
    except ParameterValueError as exc:
        raise ModelError(key, exc.reason) from None


def _vector(key: str, value: object) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(key, f"must be a list of numbers: {exc}") from None
    if arr.ndim != 1 or arr.size == 0:
        raise ModelError(key, f"must be a non-empty list of numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(key, "contains NaN or infinite values")
    arr.flags.writeable = False
    return arr


def _names(key: str, value: object, known: tuple[str, ...], allow_empty: bool) -> tuple:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ModelError(key, f"must be a list of names from {list(known)}, got {value!r}")
    names = tuple(value)
    bad = [n for n in names if n not in known]
    if bad or len(set(names)) != len(names) or (not names and not allow_empty):
        raise ModelError(key, f"must be distinct names from {list(known)}, got {list(names)}")
    return names


@dataclass(frozen=True, eq=False)
class RbfDictionary:
    """Gaussian RBFs in height times {1, thrust, velocity}, plus v|v| (module docstring).

    Attributes
    ----------
    centres : ndarray, shape (q,)
        RBF centres c_i [m], increasing.
    widths : ndarray, shape (q,)
        RBF standard deviations s_i [m], > 0.
    products : tuple of str
        Factors of every RBF, a subset of ``PRODUCTS`` in the order they appear in g.
    extras : tuple of str
        Observables after the products, a subset of ``EXTRAS``.
    thrust_scale : float
        T_s [N]: the thrust factor is ``T / T_s``.
    velocity_scale : float
        w_s [m/s]: the velocity factor is ``w / w_s``.
    height_range : (float, float)
        Heights the dictionary was identified on [m]; outside it g is evaluated at the edge
        and the evaluation is reported out of range.
    input_products : tuple of str
        Known inputs lifted by the RBFs into the model input, a subset of
        ``INPUT_PRODUCTS`` (module docstring); may be empty.
    force_scale : float
        F_s [N]: the push factor of the input observables is ``F_ext / F_s``.
    """

    centres: NDArray[np.float64]
    widths: NDArray[np.float64]
    products: tuple[str, ...]
    extras: tuple[str, ...]
    thrust_scale: float
    velocity_scale: float
    height_range: tuple[float, float]
    input_products: tuple[str, ...] = ()
    force_scale: float = 1.0

    def __post_init__(self) -> None:
        setf = object.__setattr__
        c = _vector("dictionary.centres", self.centres)
        s = _vector("dictionary.widths", self.widths)
        if s.shape != c.shape:
            raise ModelError("dictionary.widths",
                             f"has {s.size} values for {c.size} centres")
        if np.any(s <= 0):
            raise ModelError("dictionary.widths", "must all be > 0 [m]")
        if np.any(np.diff(c) <= 0):
            raise ModelError("dictionary.centres", "must be strictly increasing [m]")
        setf(self, "centres", c)
        setf(self, "widths", s)
        setf(self, "products", _names("dictionary.products", self.products, PRODUCTS, False))
        setf(self, "extras", _names("dictionary.extras", self.extras, EXTRAS, True))
        setf(self, "thrust_scale", _positive("dictionary.thrust_scale", self.thrust_scale))
        setf(self, "velocity_scale", _positive("dictionary.velocity_scale",
                                               self.velocity_scale))
        setf(self, "input_products", _names("dictionary.input_products", self.input_products,
                                            INPUT_PRODUCTS, True))
        setf(self, "force_scale", _positive("dictionary.force_scale", self.force_scale))
        rng = self.height_range
        if isinstance(rng, str) or not isinstance(rng, Sequence | np.ndarray) or len(rng) != 2:
            raise ModelError("dictionary.height_range", f"must be [low, high] in m, got {rng!r}")
        lo, hi = (float(x) for x in rng)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ModelError("dictionary.height_range",
                             f"must be finite with low < high, got {list(rng)}")
        setf(self, "height_range", (lo, hi))
        # Precomputed for measure(): r = exp(-(h a - b)^2 / 2), a = 1/s, b = c/s.
        setf(self, "_a", 1.0 / s)
        setf(self, "_b", c / s)
        setf(self, "_pidx", tuple(PRODUCTS.index(p) for p in self.products))

    # -- shape and names -------------------------------------------------------------------
    @property
    def n_rbf(self) -> int:
        """Number of RBFs q."""
        return int(self.centres.size)

    @property
    def size(self) -> int:
        """Number of observables p = q * len(products) + len(extras)."""
        return self.n_rbf * len(self.products) + len(self.extras)

    @property
    def input_size(self) -> int:
        """Number of input observables q * len(input_products)."""
        return self.n_rbf * len(self.input_products)

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the input observables, e.g. ``rbf0[k]*external_force[k+1]``."""
        return tuple(f"rbf{i}[k]*{u}[k+1]" for u in self.input_products
                     for i in range(self.n_rbf))

    def rbf(self, h: ArrayLike) -> NDArray[np.float64]:
        """The RBFs ``r_i(h)`` [-] of heights h (clamped to ``height_range``), (N, q)."""
        h = np.clip(np.atleast_1d(np.asarray(h, dtype=float)), *self.height_range)
        return np.exp(-0.5 * ((h[:, None] - self.centres) / self.widths) ** 2)

    def input_observables(self, h_prev: ArrayLike, force_next: ArrayLike
                          ) -> NDArray[np.float64]:
        """``v[k+1] = r(h[k]) F_ext[k+1] / F_s`` for many steps, shape (N, input_size).

        Parameters
        ----------
        h_prev : array_like, shape (N,)
            Height of the sample each step starts from [m].
        force_next : array_like, shape (N,)
            External force of the step (the input of the sample it ends at) [N].
        """
        f = np.atleast_1d(np.asarray(force_next, dtype=float))
        if not self.input_products:
            return np.zeros((f.size, 0))
        return self.rbf(h_prev) * (f / self.force_scale)[:, None]

    @property
    def names(self) -> tuple[str, ...]:
        """Observable names in the order of g, e.g. ``rbf0``, ``rbf0*thrust``, ``vel|vel|``."""
        suffix = {"one": "", "thrust": "*thrust", "velocity": "*velocity"}
        out = [f"rbf{i}{suffix[p]}" for i in range(self.n_rbf) for p in self.products]
        return tuple(out + ["velocity*|velocity|" for _ in self.extras])

    # -- evaluation ------------------------------------------------------------------------
    def _inputs(self, h: ArrayLike, w: ArrayLike, T: ArrayLike) -> tuple[NDArray, ...]:
        h, w, T = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (h, w, T))
        if not (h.ndim == w.ndim == T.ndim == 1 and h.shape == w.shape == T.shape):
            raise DataShapeError(f"h, w and thrust must be 1-D of one length, got {h.shape}, "
                                 f"{w.shape}, {T.shape}")
        return h, w, T

    def in_range(self, h: ArrayLike) -> NDArray[np.bool_]:
        """True where ``h`` [m] lies inside ``height_range``."""
        lo, hi = self.height_range
        h = np.asarray(h, dtype=float)
        return (h >= lo) & (h <= hi)

    def evaluate(self, h: ArrayLike, w: ArrayLike, T: ArrayLike,
                 clamp: bool = True) -> NDArray[np.float64]:
        """g at many samples.

        Parameters
        ----------
        h, w, T : array_like, shape (N,)
            Height [m], velocity [m/s] and thrust [N] of each sample.
        clamp : bool
            Evaluate heights outside ``height_range`` at the nearest edge (as the observer
            does); False evaluates the formula as it stands (for plots of the extrapolation).

        Returns
        -------
        ndarray, shape (N, p)
        """
        h, w, T = self._inputs(h, w, T)
        if clamp:
            h = np.clip(h, *self.height_range)
        r = np.exp(-0.5 * ((h[:, None] - self.centres) / self.widths) ** 2)
        f = np.column_stack([np.ones_like(h), T / self.thrust_scale,
                             w / self.velocity_scale])[:, self._pidx]
        g = (r[:, :, None] * f[:, None, :]).reshape(h.size, -1)
        v = w / self.velocity_scale
        extras = [v * np.abs(v) for _ in self.extras]
        return np.column_stack([g, *extras]) if extras else g

    def jacobian(self, h: ArrayLike, w: ArrayLike, T: ArrayLike) -> NDArray[np.float64]:
        """Derivatives of g with respect to the measured height and velocity.

        Inside ``height_range`` (outside it the clamped g does not depend on h; the
        derivative there is that of the edge, which is what a noise model wants).

        Returns
        -------
        ndarray, shape (N, p, 2)
            ``[..., 0] = dg/dh`` [1/m], ``[..., 1] = dg/dw`` [s/m].
        """
        h, w, T = self._inputs(h, w, T)
        h = np.clip(h, *self.height_range)
        z = (h[:, None] - self.centres) / self.widths
        r = np.exp(-0.5 * z * z)
        dr = -r * z / self.widths
        t, v = T / self.thrust_scale, w / self.velocity_scale
        one, zero = np.ones_like(h), np.zeros_like(h)
        f = np.column_stack([one, t, v])[:, self._pidx]
        df_w = np.column_stack([zero, zero, one / self.velocity_scale])[:, self._pidx]
        n = h.size
        J = np.empty((n, self.size, 2))
        k = self.n_rbf * len(self.products)
        J[:, :k, 0] = (dr[:, :, None] * f[:, None, :]).reshape(n, -1)
        J[:, :k, 1] = (r[:, :, None] * df_w[:, None, :]).reshape(n, -1)
        for j, _ in enumerate(self.extras):
            J[:, k + j, 0] = 0.0
            J[:, k + j, 1] = 2.0 * np.abs(v) / self.velocity_scale
        return J

    def measure_rows(self, h: NDArray[np.float64], w: NDArray[np.float64],
                     T: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """What :meth:`measurer` computes for one sample, for many at once (a batch of
        runs; the same arithmetic, element by element): g (N, p) of the measured heights
        (clamped to ``height_range``), velocities and thrusts, the RBFs r(h) (N, q) and
        whether each height was clamped."""
        lo, hi = self.height_range
        n = len(h)
        hc = np.minimum(np.maximum(h, lo), hi)
        a, b = self._a, self._b
        E = np.column_stack([-0.5 * a * a, a * b, -0.5 * b * b])
        r = np.exp(np.einsum("nk,jk->nj", np.column_stack([hc * hc, hc, np.ones(n)]), E))
        v = w * (1.0 / self.velocity_scale)
        f = np.column_stack([np.ones(n), T * (1.0 / self.thrust_scale), v])
        g = (r[:, :, None] * f[:, None, list(self._pidx)]).reshape(n, -1)
        if self.extras:
            g = np.hstack([g, (v * np.abs(v))[:, None]])
        return g, r, hc != h

    def measurer(self, out: NDArray[np.float64] | None = None) -> _Measurer:
        """A fast evaluator of ``[h, w, g]`` for one sample (the observer's update), writing
        into ``out`` (shape ``(2 + p,)``; a new buffer when None)."""
        return _Measurer(self, out)

    # -- description -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain YAML-able description; :meth:`from_dict` rebuilds the same dictionary.

        Includes ``names`` and a ``check`` evaluation at the heights ``c_i + s_i / 2`` (each
        RBF on its slope there, so every centre and width shows), so a reader who rebuilds g
        from the numbers can verify the result.
        """
        lo, hi = self.height_range
        h = [float(x) for x in np.clip(self.centres + 0.5 * self.widths, lo, hi)]
        w = [0.5 * self.velocity_scale] * len(h)
        T = [1.1 * self.thrust_scale] * len(h)
        return {
            "kind": KIND,
            "equation": _EQUATION,
            "height_range": [lo, hi],
            "centres": [float(x) for x in self.centres],
            "widths": [float(x) for x in self.widths],
            "products": list(self.products),
            "extras": list(self.extras),
            "input_products": list(self.input_products),
            "thrust_scale": float(self.thrust_scale),
            "velocity_scale": float(self.velocity_scale),
            "force_scale": float(self.force_scale),
            "names": list(self.names),
            "input_names": list(self.input_names),
            "check": {"height": h, "velocity": w, "thrust": T,
                      "values": [[float(x) for x in row] for row in self.evaluate(h, w, T)]},
        }

    @classmethod
    def from_dict(cls, doc: object) -> RbfDictionary:
        """Rebuild from :meth:`to_dict` output, verifying ``names`` and ``check``.

        Raises
        ------
        ModelError
            With the key (``dictionary.<field>``) and why: a missing or unknown key, another
            kind, bad numbers, or names / check values that the numbers do not reproduce.
        """
        if not isinstance(doc, Mapping):
            raise ModelError("dictionary", f"must be a mapping, got {type(doc).__name__}")
        missing = [k for k in _KEYS if k not in doc and k not in _OPTIONAL_KEYS]
        if missing:
            raise ModelError(f"dictionary.{missing[0]}", "missing")
        unknown = sorted(str(k) for k in doc if k not in _KEYS)
        if unknown:
            raise ModelError(f"dictionary.{unknown[0]}",
                             f"unknown key (known: {', '.join(_KEYS)})")
        if doc["kind"] != KIND:
            raise ModelError("dictionary.kind", f"must be {KIND!r}, got {doc['kind']!r}")
        d = cls(centres=doc["centres"], widths=doc["widths"], products=doc["products"],
                extras=doc["extras"], thrust_scale=doc["thrust_scale"],
                velocity_scale=doc["velocity_scale"], height_range=doc["height_range"],
                input_products=doc.get("input_products", ()),
                force_scale=doc.get("force_scale", 1.0))
        for key, built in (("names", d.names), ("input_names", d.input_names)):
            if key in doc and list(doc[key]) != list(built):
                raise ModelError(f"dictionary.{key}",
                                 f"list {len(doc[key])} entries, the description builds "
                                 f"{len(built)}: {list(built)[:4]}...")
        if doc.get("check") is not None:
            d._verify(doc["check"])
        return d

    def _verify(self, check: object) -> None:
        key = "dictionary.check"
        if not isinstance(check, Mapping) or set(check) != {"height", "velocity", "thrust",
                                                             "values"}:
            raise ModelError(key, "must map height, velocity, thrust and values")
        try:
            values = np.array(check["values"], dtype=float)
            g = self.evaluate(check["height"], check["velocity"], check["thrust"])
        except (TypeError, ValueError, DataShapeError) as exc:
            raise ModelError(key, f"is not numeric or not one value per point: {exc}") from None
        if values.shape != g.shape:
            raise ModelError(key, f"has values of shape {values.shape}, the dictionary gives "
                                  f"{g.shape}")
        err = np.abs(values - g)
        if not float(err.max()) <= 1e-9 * max(1.0, float(np.max(np.abs(g)))):
            k, i = np.unravel_index(int(np.argmax(err)), err.shape)
            raise ModelError(key, f"observable {self.names[i]} at {check['height'][k]:.6g} m "
                                  f"evaluates to {g[k, i]:.12g}, the file says "
                                  f"{values[k, i]:.12g}: the numbers do not rebuild the "
                                  "dictionary the model was identified with")


class _Measurer:
    """``[h, w, g(h, w, T)]`` of one sample written into a caller's buffer, with the clamp
    flag: the observer's update, so a handful of numpy calls on arrays of q elements.

    The RBF exponents are one matrix-vector product, ``-(h a_i - b_i)^2 / 2 = E [h^2, h, 1]``
    with ``E_i = [-a_i^2 / 2, a_i b_i, -b_i^2 / 2]`` (a = 1/s, b = c/s), and the products one
    outer product into a view of the buffer.
    """

    __slots__ = ("_E", "_ph", "_lo", "_hi", "_f", "_out", "_grid", "_it", "_iw", "_subset",
                 "_extra", "_r", "_rcol")

    def __init__(self, d: RbfDictionary, out: NDArray[np.float64] | None = None) -> None:
        a, b = d._a, d._b
        self._E = np.column_stack([-0.5 * a * a, a * b, -0.5 * b * b])
        self._ph = np.ones(3)
        self._lo, self._hi = d.height_range
        self._it, self._iw = 1.0 / d.thrust_scale, 1.0 / d.velocity_scale
        self._subset = None if d.products == PRODUCTS else list(d._pidx)
        self._f = np.ones(len(PRODUCTS))
        if out is None:
            out = np.empty(2 + d.size)
        if out.shape != (2 + d.size,):
            raise DataShapeError(f"measurement buffer must have shape ({2 + d.size},), got "
                                 f"{out.shape}")
        self._out = out
        k = d.n_rbf * len(d.products)
        self._grid = out[2:2 + k].reshape(d.n_rbf, len(d.products))
        self._extra = bool(d.extras)
        self._r = np.empty(d.n_rbf)
        self._rcol = self._r.reshape(-1, 1)

    @property
    def rbf(self) -> NDArray[np.float64]:
        """The RBFs ``r(h)`` of the last call (a buffer the next call overwrites)."""
        return self._r

    def __call__(self, h: float, w: float, T: float) -> tuple[NDArray[np.float64], bool]:
        """Write ``[h, w, g]`` into the buffer (returned); True if h was clamped."""
        hc = min(max(h, self._lo), self._hi)
        ph = self._ph
        ph[0] = hc * hc
        ph[1] = hc
        np.exp(np.dot(self._E, ph), out=self._r)
        f = self._f
        f[1] = T * self._it
        v = w * self._iw
        f[2] = v
        np.multiply(self._rcol, f if self._subset is None else f[self._subset],
                    out=self._grid)
        out = self._out
        out[0] = h
        out[1] = w
        if self._extra:
            out[-1] = v * abs(v)
        return out, hc != h


def generic_dictionary(
    heights: ArrayLike,
    thrusts: ArrayLike,
    velocities: ArrayLike,
    *,
    n_rbf: int = 10,
    offset: float = 2e-4,
    width: float = 1.0,
    products: Sequence[str] = PRODUCTS,
    extras: Sequence[str] = EXTRAS,
    input_products: Sequence[str] = INPUT_PRODUCTS,
    forces: ArrayLike | None = None,
) -> RbfDictionary:
    """The default dictionary for identification data.

    Centres ``c_i = (h_min + offset) (r^i) - offset``, i = 0..q-1, log-spaced so that
    ``c_0 = h_min`` and ``c_(q-1) = h_max`` (the data's extreme heights); each width is
    ``width`` times the mean distance to the neighbouring centres. ``height_range`` is the
    data's range widened by the outermost widths (noise on a measured height at the edge
    stays inside). Scales: ``T_s`` the mean thrust, ``w_s`` the velocity's standard
    deviation.

    Parameters
    ----------
    heights, thrusts, velocities : array_like, shape (N,)
        Identification data [m, N, m/s].
    n_rbf : int
        Number of RBFs q (>= 2).
    offset : float
        [m] > 0; the smaller, the denser the centres near ``h_min`` (the surface).
    width : float
        Width factor (> 0) on the centre spacing.
    products, extras, input_products : sequence of str
        See ``PRODUCTS``, ``EXTRAS`` and ``INPUT_PRODUCTS``.
    forces : array_like, shape (N,), optional
        External forces of the data [N]: ``F_s`` is the largest |F| (1 N without).
    """
    h = np.asarray(heights, dtype=float).ravel()
    T = np.asarray(thrusts, dtype=float).ravel()
    w = np.asarray(velocities, dtype=float).ravel()
    if not (h.size and h.size == T.size == w.size):
        raise DataShapeError(f"heights, thrusts and velocities need one length > 0, got "
                             f"{h.size}, {T.size}, {w.size}")
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(T)) and np.all(np.isfinite(w))):
        raise DataShapeError("identification data for the dictionary contain NaN or inf")
    if int(n_rbf) < 2:
        raise ModelError("n_rbf", f"must be at least 2, got {n_rbf}")
    offset = _positive("offset", offset)
    width = _positive("width", width)
    lo, hi = float(h.min()), float(h.max())
    if not hi > lo:
        raise DataShapeError(f"the heights never change ({lo} m): excite the plant")
    if lo + offset <= 0:
        raise ModelError("offset", f"must exceed -min(height) = {-lo:.3g} m, got {offset}")
    c = np.geomspace(lo + offset, hi + offset, int(n_rbf)) - offset
    gaps = np.diff(c)
    s = width * np.concatenate([[gaps[0]], 0.5 * (gaps[1:] + gaps[:-1]), [gaps[-1]]])
    t_s = float(np.mean(np.abs(T))) or 1.0
    w_s = float(np.std(w)) or 1.0
    f_s = float(np.max(np.abs(forces))) if forces is not None and np.size(forces) else 0.0
    return RbfDictionary(centres=c, widths=s, products=tuple(products), extras=tuple(extras),
                         thrust_scale=t_s, velocity_scale=w_s,
                         height_range=(lo - float(s[0]), hi + float(s[-1])),
                         input_products=tuple(input_products), force_scale=f_s or 1.0)
