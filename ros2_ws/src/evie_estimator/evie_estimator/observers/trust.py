"""How far to trust each estimate: its standard deviations and the online model check.

``EstimateTrust`` sits beside an estimator in ``ObserverRuntime``. At every filtered sample
it takes the estimate, the known push and the innovation, and gives

- the standard deviation of ``[h, w, Fg, Fd]``: the filter's own variance (``variance``,
  fresh or predicted ``n`` steps) combined with the model's held-out error at the sample's
  features (``evie_model.error_model``):
  ``sigma_j = kappa_j sqrt(P_jj + c_j^T psi)``;
- the innovations normalised by their variance ``S_ii + d_i^T psi``, which feed the windowed
  check (``evie_estimator.observers.model_check``).

A model file without an error model (identified before it existed) still works: the band is
the filter's variance plus the held-out RMS error of the model's ``fit`` figures
(``observer_rms/<output>``), where it has them, and the check takes unit Gaussian
innovations; ``note`` says so once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evie_estimator.observers.model_check import CheckConfig, ModelCheck
from evie_model.error_model import AFTER_PUSH, FEATURES, ErrorModel, feature_vector
from evie_model.lifted import OUTPUTS

__all__ = ["EstimateTrust", "error_model_of"]


def error_model_of(model: Any, form: str) -> tuple[ErrorModel | None, str]:
    """The error model of ``form`` in a model file's ``model``, else a fallback from its fit
    figures (or None), and a note that says which ("" when the file has it).

    Parameters
    ----------
    model : LiftedModel or DictionaryModel
        The file's model: its own ``uncertainty`` (a mapping of form name to
        ``ErrorModel``), or for a lifted form of a dictionary file its ``lifted`` model's,
        and the ``fit`` figures identify wrote.
    form : str
        ``dictionary``, ``feedthrough`` or ``paper``.
    """
    lifted = getattr(model, "lifted", None)
    carrier = lifted if form != "dictionary" and lifted is not None else model
    found = (getattr(carrier, "uncertainty", None) or {}).get(form)
    if found is not None:
        return found, ""
    own = "dictionary" if hasattr(model, "dictionary") else (
        "feedthrough" if getattr(model, "feedthrough", True) else "paper")
    prefix = "" if form == own else f"{form}/"
    fit = getattr(model, "fit", {}) or {}
    rms = [fit.get(f"{prefix}observer_rms/{o}") for o in OUTPUTS]
    if all(isinstance(r, float) and math.isfinite(r) for r in rms):
        # the filter's own variance plus the RMS error, as a constant (no feature says more)
        n = len(FEATURES)
        return (ErrorModel(np.zeros((4, n)), np.ones(4), np.ones(4), np.zeros((2, n)),
                           np.ones(2), output_floor=np.square(rms)),
                "the model file has no error model (identified before estimates carried "
                "one): the bands add its held-out RMS error, and the model check is not "
                "calibrated; identify the model again for calibrated bands")
    return None, ("the model file has no error model and no held-out figures: the bands are "
                  "the filter's own, and the model check is not calibrated")


class EstimateTrust:
    """Bands and the model check of one estimator (module docstring).

    Parameters
    ----------
    estimator : Estimator
        Needs ``variance(steps)`` and ``innovation_variance`` (every estimator here has
        them).
    error_model : ErrorModel or None
        The model's held-out error (``error_model_of``); None: the filter's variance alone.
    check : CheckConfig
    """

    def __init__(self, estimator: Any, error_model: ErrorModel | None,
                 check: CheckConfig) -> None:
        self._estimator = estimator
        self._variance = estimator.variance
        # the EKF's variances change from sample to sample; the others' are fixed
        self._varying = bool(getattr(estimator, "time_varying", False))
        self._s = estimator.innovation_variance
        self._p0 = self._variance(0)
        self._em = error_model
        # var = k_f P + floor + (the rows of M) psi, and s = b S + (the rows below) psi: one
        # matrix-vector product a sample
        em, nf = error_model, len(FEATURES)
        k2 = em.output_scale**2 if em is not None else np.ones(4)
        self._kf = k2 * em.output_filter if em is not None else np.ones(4)
        self._floor = em.output_floor if em is not None else np.zeros(4)
        self._b = em.innovation_filter if em is not None else np.ones(2)
        self._M = (np.vstack([k2[:, None] * em.output_coef, em.innovation_coef])
                   if em is not None else np.zeros((6, nf)))
        self._base = self._kf * self._p0 + self._floor  # the fresh estimate's constant part
        null: Mapping | None = error_model.check if error_model is not None else None
        self.check = ModelCheck(check, float(estimator.dt), null)
        self._psi = np.zeros(len(FEATURES))
        self._decay = math.exp(-float(estimator.dt) / AFTER_PUSH)
        self._prev: NDArray[np.float64] | None = None
        self._before: NDArray[np.float64] | None = None
        self.std = np.full(4, math.nan)
        self.z = (0.0, 0.0)

    def restart(self) -> None:
        """The filter restarted: no previous estimate, the check's warm-up again."""
        self._prev = self._before = None
        self._psi[:] = 0.0
        self.check.restart()

    def _std(self, steps: int) -> NDArray[np.float64]:
        return np.sqrt(self._kf * self._variance(steps) + self._floor + self._M[:4] @ self._psi)

    def on_update(self, X: NDArray[np.float64], push: float, innovation: NDArray[np.float64],
                  out_of_region: bool) -> bool:
        """A filtered sample: its estimate ``X``, known push [N] and innovation [m, m/s].

        Sets ``std`` (of this estimate) and ``z`` (the normalised innovation) and returns
        whether the check is in alarm.
        """
        prev = X if self._prev is None else self._prev
        before = prev if self._before is None else self._before
        psi = feature_vector(prev, before, push, self._decay, self._psi)
        if self._varying:
            self._s, self._p0 = self._estimator.innovation_variance, self._variance(0)
            self._base = self._kf * self._p0 + self._floor
        v = self._M @ psi
        s_h = self._b[0] * self._s[0] + v[4]
        s_w = self._b[1] * self._s[1] + v[5]
        z_h, z_w = float(innovation[0]) / math.sqrt(s_h), float(innovation[1]) / math.sqrt(s_w)
        self.z = (z_h, z_w)
        self.std = np.sqrt(self._base + v[:4])
        self._before, self._prev = prev, X
        return self.check.update(z_h, z_w, out_of_region)

    def predicted_std(self, steps: int) -> NDArray[np.float64]:
        """The standard deviations of an estimate predicted ``steps`` samples past the last
        filtered one (the band widens through an outage)."""
        return self._std(steps)
