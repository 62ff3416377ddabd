"""How far to trust each estimate: its standard deviations and the online model check.

``EstimateTrust`` sits beside an estimator in ``ObserverRuntime``. At every filtered sample
it takes the estimate, the known push and the innovation, and gives

- the standard deviation of ``[h, w, Fg, Fd]``: the filter's own variance (``variance``,
  fresh or predicted ``n`` steps) combined with the model's held-out error at the sample's
  features (``evie_estimator.models.error_model``):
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

from evie_estimator.models.error_model import AFTER_PUSH, FEATURES, ErrorModel, feature_vector
from evie_estimator.models.lifted import OUTPUTS
from evie_estimator.observers.model_check import CheckConfig, ModelCheck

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
        rms_filter = np.square(rms)
        return (_ConstantError(rms_filter),
                "the model file has no error model (identified before estimates carried "
                "one): the bands add its held-out RMS error, and the model check is not "
                "calibrated; identify the model again for calibrated bands")
    return None, ("the model file has no error model and no held-out figures: the bands are "
                  "the filter's own, and the model check is not calibrated")


class _ConstantError(ErrorModel):
    """The fallback of a model file without an error model: ``P_jj + rms_j^2``."""

    def __init__(self, rms_sq: NDArray[np.float64]) -> None:
        super().__init__(np.zeros((4, len(FEATURES))), np.ones(4), np.ones(4),
                         np.zeros((2, len(FEATURES))), np.ones(2))
        object.__setattr__(self, "_rms_sq", np.asarray(rms_sq, dtype=float))

    def output_variance(self, psi: NDArray[np.float64], filter_var: NDArray[np.float64]
                        ) -> NDArray[np.float64]:
        return filter_var + self._rms_sq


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
        # the EKF's innovation variance changes from sample to sample; the others' is fixed
        self._varying = bool(getattr(estimator, "time_varying", False))
        self._s = estimator.innovation_variance
        self._em = error_model
        null: Mapping | None = error_model.check if error_model is not None else None
        self.check = ModelCheck(check, float(estimator.dt), null)
        self._psi = np.zeros(len(FEATURES))
        self._decay = math.exp(-float(estimator.dt) / AFTER_PUSH)
        self._prev: NDArray[np.float64] | None = None
        self._before: NDArray[np.float64] | None = None
        self.std = np.full(4, math.nan)
        self.z = np.zeros(2)

    def restart(self) -> None:
        """The filter restarted: no previous estimate, the check's warm-up again."""
        self._prev = self._before = None
        self._psi[:] = 0.0
        self.check.restart()

    def _std(self, steps: int) -> NDArray[np.float64]:
        var = self._variance(steps)
        if self._em is not None:
            var = self._em.output_variance(self._psi, var)
        return np.sqrt(var)

    def on_update(self, X: NDArray[np.float64], push: float, innovation: NDArray[np.float64],
                  out_of_region: bool) -> bool:
        """A filtered sample: its estimate ``X``, known push [N] and innovation [m, m/s].

        Sets ``std`` (of this estimate) and ``z`` (the normalised innovation) and returns
        whether the check is in alarm.
        """
        prev = X if self._prev is None else self._prev
        before = prev if self._before is None else self._before
        feature_vector(prev, before, push, self._decay, self._psi)
        s = self._estimator.innovation_variance if self._varying else self._s
        if self._em is not None:
            s = self._em.innovation_variance(self._psi, s)
        self.z = np.asarray(innovation, dtype=float) / np.sqrt(s)
        self.std = self._std(0)
        self._before, self._prev = prev, np.asarray(X, dtype=float)
        return self.check.update(float(self.z[0]), float(self.z[1]), out_of_region)

    def predicted_std(self, steps: int) -> NDArray[np.float64]:
        """The standard deviations of an estimate predicted ``steps`` samples past the last
        filtered one (the band widens through an outage)."""
        return self._std(steps)
