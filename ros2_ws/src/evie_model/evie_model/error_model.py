"""A model's own error, as identify measured it on held-out data: how wide an estimate's band is.

The observer's error covariance (``evie_estimator.observers.gains``) says how far the
estimate strays from the model's own output when the model is right; it does not know how
wrong the model is. identify measures that on data the model never saw (the cross-validation
folds, the estimator's ``error_fit``): the held-out errors of the observer's
estimates and its innovations. Both are strongly heteroscedastic (a drag estimate is off by
newtons during a push into the surface and by millinewtons at rest), so the error variance
is a function of where the robot is, from features of the sample known before its update:

    psi[k] = [(w^[k-1] / w_s)^2, (Fd^[k-1] / F_s)^2, ((Fd^[k-1] - Fd^[k-2]) / F_s)^2,
              (F_ext[k] / F_e)^2, exp(-max(h^[k-1], 0) / h_s), m[k]],
    m[k] = max(exp(-dt / tau) m[k-1], (F_ext[k] / F_e)^2)

(``FEATURES``, ``FEATURE_SCALES``: the previous estimate's velocity, drag and drag change,
the known push of the sample, the nearness of the surface, and the last push's square held
and decaying with ``tau`` = ``AFTER_PUSH`` seconds: a push into the surface leaves the
robot in contact and rebounding for about that long, where the model errs most). For each
output j and each measured channel i

    var_e_j[k] = kappa_j^2 (a_j P_jj[k] + c_j^T psi[k])    (estimate error, output units^2)
    var_nu_i[k] = b_i S_ii + d_i^T psi[k]                     (innovation, m^2, m^2/s^2)

with ``a, b, c, d >= 0`` fitted by maximum likelihood on the held-out errors (Gaussian), and
``kappa_j`` the factor that makes +-2 sigma hold 95 % of them. The filter's own variance
``P_jj`` (constant between updates, growing through an outage) is weighed, not taken as it
is: its steady state averages the identified process noise over pushes and rest alike, so
at rest it overstates the drag's error tenfold (the shipped model: 0.065 N against 0.010 N
held out), and the features say when the error is large instead. ``check`` holds the null
statistics of the online model check (``evie_estimator.observers.model_check``) on the same
held-out innovations.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_model.errors import ModelError

__all__ = ["FEATURES", "FEATURE_SCALES", "ErrorModel", "feature_vector", "feature_rows",
           "feature_matrix"]

#: The features, in the order of the coefficients' columns.
FEATURES: tuple[str, ...] = ("velocity", "drag", "drag_change", "push", "near_surface",
                              "after_push")
#: Their scales: velocity [m/s], drag and drag change [N], push [N], nearness [m], the time
#: constant of the push's memory [s].
FEATURE_SCALES: dict[str, float] = {"velocity": 0.01, "drag": 0.1, "drag_change": 0.1,
                                    "push": 1.0, "near_surface": 0.5e-3, "after_push": 0.5}
AFTER_PUSH = FEATURE_SCALES["after_push"]
_N_PSI = len(FEATURES)
_WS, _FS, _FC, _FE, _HS = (FEATURE_SCALES[k] for k in FEATURES[:5])


def feature_vector(previous: ArrayLike, before: ArrayLike, push: float, decay: float,
                   out: NDArray[np.float64]) -> NDArray[np.float64]:
    """``psi`` of a sample (module docstring), in place in ``out`` (which holds the sample
    before's, for the push's memory): from the estimate ``[h, w, Fg, Fd]`` of the sample
    before (``previous``), the one before that (``before``), the known push [N] of the sample
    (0 without one) and the memory's decay per sample ``exp(-dt / AFTER_PUSH)``."""
    psi = out
    h, w, fd = float(previous[0]), float(previous[1]), float(previous[3])
    psi[0] = (w / _WS) ** 2
    psi[1] = (fd / _FS) ** 2
    psi[2] = ((fd - float(before[3])) / _FC) ** 2
    psi[3] = (push / _FE) ** 2 if math.isfinite(push) else 0.0
    psi[4] = math.exp(-max(h, 0.0) / _HS) if math.isfinite(h) else 1.0
    psi[5] = max(decay * psi[5], psi[3])
    return psi


def feature_rows(previous: NDArray[np.float64], before: NDArray[np.float64],
                 push: NDArray[np.float64], decay: float, out: NDArray[np.float64]
                 ) -> NDArray[np.float64]:
    """:func:`feature_vector` of many runs at once, each row a run's sample: ``previous``
    and ``before`` (N, 4), ``push`` (N,), ``out`` (N, len(FEATURES)) in place (the same
    arithmetic, element by element)."""
    h, w, fd = previous[:, 0], previous[:, 1], previous[:, 3]
    out[:, 0] = (w / _WS) ** 2
    out[:, 1] = (fd / _FS) ** 2
    out[:, 2] = ((fd - before[:, 3]) / _FC) ** 2
    out[:, 3] = np.where(np.isfinite(push), (push / _FE) ** 2, 0.0)
    with np.errstate(invalid="ignore"):
        out[:, 4] = np.where(np.isfinite(h), np.exp(-np.maximum(h, 0.0) / _HS), 1.0)
    out[:, 5] = np.maximum(decay * out[:, 5], out[:, 3])
    return out


def feature_matrix(X: ArrayLike, push: ArrayLike, dt: float) -> NDArray[np.float64]:
    """``psi`` of every sample of one record's estimates ``X`` (N, 4) and known pushes (N,)
    at sample time ``dt`` [s]: row k from ``X[k-1]`` and ``X[k-2]`` (the first rows repeat
    the first estimate), as ``feature_vector`` makes them sample by sample."""
    X = np.asarray(X, dtype=float)
    push = np.nan_to_num(np.asarray(push, dtype=float).ravel())
    prev = np.vstack([X[:1], X[:-1]])
    before = np.vstack([prev[:1], prev[:-1]])
    h, w, fd = prev[:, 0], prev[:, 1], prev[:, 3]
    p2 = (push / _FE) ** 2
    memory = np.empty_like(p2)
    decay, m = math.exp(-dt / AFTER_PUSH), 0.0
    for k, p in enumerate(p2.tolist()):  # a peak hold: not a linear filter
        m = max(decay * m, p)
        memory[k] = m
    return np.column_stack([
        (w / _WS) ** 2, (fd / _FS) ** 2, ((fd - before[:, 3]) / _FC) ** 2,
        p2, np.exp(-np.clip(np.nan_to_num(h), 0.0, None) / _HS), memory])


def _array(value: Any, shape: tuple[int, ...], name: str, nonneg: bool) -> NDArray[np.float64]:
    try:
        a = np.array(value, dtype=float).reshape(shape)
    except (TypeError, ValueError):
        raise ModelError("uncertainty", f"{name} must be {shape} numbers") from None
    if not np.all(np.isfinite(a)) or (nonneg and np.any(a < 0)):
        raise ModelError("uncertainty", f"{name} must be finite{' and >= 0' if nonneg else ''}")
    return a


@dataclass(frozen=True, eq=False)
class ErrorModel:
    """The held-out error of one model form (module docstring); read-only arrays.

    Attributes
    ----------
    output_coef : ndarray, shape (4, len(FEATURES))
        ``c_j`` of ``[h, w, Fg, Fd]`` [output units^2 per feature unit], >= 0.
    output_filter : ndarray, shape (4,)
        ``a_j``, the weight of the filter's own variance [-], >= 0.
    output_scale : ndarray, shape (4,)
        ``kappa_j`` [-], > 0.
    innovation_coef : ndarray, shape (2, len(FEATURES))
        ``d_i`` of the height and velocity innovations [m^2, m^2/s^2], >= 0.
    innovation_filter : ndarray, shape (2,)
        ``b_i``, the weight of the filter's innovation variance [-], >= 0.
    output_floor : ndarray, shape (4,)
        A variance added to every estimate's [output units^2]: zeros for a fitted model;
        the held-out RMS error squared for the fallback of a model file without an error
        model (``evie_estimator.observers.trust.error_model_of``).
    check : dict of str to list of float
        Null statistics of the online check's window statistic (``model_check``) at each of
        the window lengths ``windows`` [samples], on held-out data: its ``mean`` and ``var``,
        its 99th percentile ``q99`` and ``tail``, the mean excess over q99 (an exponential
        tail); empty: none measured.
    summary : dict
        What the fit saw (samples, the held-out coverage and width), plain YAML values.
    """

    output_coef: NDArray[np.float64]
    output_filter: NDArray[np.float64]
    output_scale: NDArray[np.float64]
    innovation_coef: NDArray[np.float64]
    innovation_filter: NDArray[np.float64]
    check: dict[str, list[float]] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    output_floor: NDArray[np.float64] = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self) -> None:
        setf = object.__setattr__
        setf(self, "output_coef", _array(self.output_coef, (4, _N_PSI), "output_coef", True))
        setf(self, "output_filter", _array(self.output_filter, (4,), "output_filter", True))
        setf(self, "output_scale", _array(self.output_scale, (4,), "output_scale", True))
        setf(self, "innovation_coef", _array(self.innovation_coef, (2, _N_PSI),
                                             "innovation_coef", True))
        setf(self, "innovation_filter", _array(self.innovation_filter, (2,),
                                               "innovation_filter", True))
        setf(self, "output_floor", _array(self.output_floor, (4,), "output_floor", True))
        if np.any(self.output_scale <= 0):
            raise ModelError("uncertainty", "output_scale must be > 0")
        for a in (self.output_coef, self.output_filter, self.output_scale,
                  self.innovation_coef, self.innovation_filter, self.output_floor):
            a.flags.writeable = False
        check = {str(k): [float(x) for x in v] for k, v in dict(self.check).items()}
        if check and (not {"windows", "mean", "var"} <= set(check)
                      or set(check) - {"windows", "mean", "var", "q99", "tail"}
                      or len({len(v) for v in check.values()}) != 1
                      or any(not (math.isfinite(x) and x > 0) for v in check.values()
                             for x in v)):
            raise ModelError("uncertainty", "check must hold windows, mean and var (and q99, "
                             "tail): lists of "
                             "positive numbers of one length")
        setf(self, "check", check)

    def output_variance(self, psi: NDArray[np.float64], filter_var: NDArray[np.float64]
                        ) -> NDArray[np.float64]:
        """``kappa^2 (a_j P_jj + c_j^T psi) + floor_j`` of ``[h, w, Fg, Fd]`` [output
        units^2]."""
        return (self.output_scale**2 * (self.output_filter * filter_var + self.output_coef @ psi)
                + self.output_floor)

    def innovation_variance(self, psi: NDArray[np.float64], filter_var: NDArray[np.float64]
                            ) -> NDArray[np.float64]:
        """``b_i S_ii + d_i^T psi`` of the height and velocity innovations [m^2, m^2/s^2]."""
        return self.innovation_filter * filter_var + self.innovation_coef @ psi

    def output_variances(self, psi: NDArray[np.float64], filter_var: NDArray[np.float64]
                         ) -> NDArray[np.float64]:
        """:meth:`output_variance` of many samples, ``psi`` (N, len(FEATURES)) -> (N, 4)."""
        return (self.output_scale**2 * (self.output_filter * filter_var
                                        + np.einsum("nk,jk->nj", psi, self.output_coef))
                + self.output_floor)

    def innovation_variances(self, psi: NDArray[np.float64], filter_var: NDArray[np.float64]
                             ) -> NDArray[np.float64]:
        """:meth:`innovation_variance` of many samples, ``psi`` (N, len(FEATURES)) ->
        (N, 2)."""
        return self.innovation_filter * filter_var + np.einsum("nk,jk->nj", psi,
                                                                 self.innovation_coef)

    def to_dict(self) -> dict:
        """Plain YAML values (the model file's ``uncertainty`` entry of a form)."""
        return {"features": list(FEATURES),
                "feature_scales": {k: float(v) for k, v in FEATURE_SCALES.items()},
                "output_coef": self.output_coef.tolist(),
                "output_filter": self.output_filter.tolist(),
                "output_scale": self.output_scale.tolist(),
                "innovation_coef": self.innovation_coef.tolist(),
                "innovation_filter": self.innovation_filter.tolist(),
                "output_floor": self.output_floor.tolist(),
                "check": {k: list(v) for k, v in self.check.items()},
                "summary": dict(self.summary)}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ErrorModel:
        """The inverse of :meth:`to_dict`.

        Raises
        ------
        ModelError
            Missing keys, another feature set, bad numbers.
        """
        if not isinstance(doc, Mapping):
            raise ModelError("uncertainty", "each form's entry must be a mapping")
        if list(doc.get("features", [])) != list(FEATURES):
            raise ModelError("uncertainty", f"features must be {list(FEATURES)}, got "
                             f"{doc.get('features')!r}")
        scales = doc.get("feature_scales", {})
        if not isinstance(scales, Mapping) or any(
                not math.isclose(float(scales.get(k, math.nan)), v) for k, v in
                FEATURE_SCALES.items()):
            raise ModelError("uncertainty", f"feature_scales must be {FEATURE_SCALES}")
        keys = ("output_coef", "output_filter", "output_scale", "innovation_coef",
                "innovation_filter")
        missing = [k for k in keys if k not in doc]
        if missing:
            raise ModelError("uncertainty", f"missing {', '.join(missing)}")
        summary = doc.get("summary") or {}
        check = doc.get("check") or {}
        if not isinstance(summary, Mapping) or not isinstance(check, Mapping):
            raise ModelError("uncertainty", "check and summary must be mappings")
        return cls(*(doc[k] for k in keys), dict(check), dict(summary),
                   doc.get("output_floor", np.zeros(4)))
