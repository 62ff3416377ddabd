"""What the observer runtime drives and what it publishes: the estimator interface and the
estimate.

:class:`Estimator` is the interface the runtime (``evie_estimator.observers.runtime``) drives
on the model grid: the lifted observer, the dictionary observer and the physics EKF satisfy
it. :class:`Estimate` is one estimate the runtime publishes, for one sample stamp: the state
``X = [h m, w m/s, Fg N, Fd N]``, its standard deviations in the same units, the last
innovation [m, m/s] and its normalised square (chi^2, 2 dof), the status
(``evie_estimator.observers.health``) and the model check's statistic over its threshold.
The observer node turns it into a message (``evie_estimator.observers.messages``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_model.status import Status

__all__ = ["Estimator", "Estimate"]


class Estimator(Protocol):
    """What the runtime drives: the lifted observer (``observer.LiftedObserver``), the
    dictionary observer (``dictionary_observer.DictionaryObserver``) and the physics EKF
    (``ekf.PhysicsEKF``) alike.

    ``u`` is the input of a sample (names ``inputs``, each a ``observers.inputs.ModelInput``
    value); ``reset`` makes ``X0`` the estimate of the coming sample; ``update`` and
    ``predict`` return the estimate ``X^[k] = [h, w, Fg, Fd]`` and advance to ``k + 1``;
    ``restore`` takes back a state that ``snapshot`` gave (of the estimator's own type,
    opaque to the runtime). ``variance(n)`` is the variance of ``X`` from its own error
    covariance ``n`` samples after the last update (0: at it), ``innovation_variance`` that
    of the height and velocity innovations (``evie_estimator.observers.trust``).
    Optionally an estimator has a bool attribute ``out_of_range``, read after each update
    (True: that update left the estimator's identified region).
    """

    @property
    def dt(self) -> float: ...

    @property
    def inputs(self) -> tuple[str, ...]: ...

    @property
    def u0(self) -> NDArray[np.float64]: ...

    @property
    def innovation(self) -> NDArray[np.float64]: ...

    @property
    def nis(self) -> float: ...

    @property
    def innovation_variance(self) -> NDArray[np.float64]: ...

    def variance(self, steps: int = 0) -> NDArray[np.float64]: ...

    def reset(self, X0: ArrayLike, u: ArrayLike | None = None) -> None: ...

    def prior(self, u: ArrayLike) -> NDArray[np.float64]: ...

    def update(self, ym: ArrayLike, u: ArrayLike) -> NDArray[np.float64]: ...

    def predict(self, u: ArrayLike) -> NDArray[np.float64]: ...

    def snapshot(self) -> Any: ...

    def restore(self, snapshot: Any) -> None: ...


@dataclass(frozen=True)
class Estimate:
    """One published estimate.

    Attributes
    ----------
    stamp_ns : int
        Sample time the estimate is for [ns].
    X : ndarray, shape (4,)
        ``[height m, velocity m/s, ground_force N, drag_force N]``.
    innovation : ndarray, shape (2,)
        Innovation of the last filtered measurement [m, m/s].
    nis : float
        Its normalised innovation squared.
    status : Status
    fresh : bool
        True if the estimate filtered a measurement of its own sample (False: prediction).
    external_force : float
        [N] the known external force of the step that ended at the sample, as the estimator
        was fed it; NaN without an external force stream (a controller's measured
        disturbance, `evie_controller.mpc`).
    std : ndarray, shape (4,)
        Standard deviations of ``X`` [m, m/s, N, N] (NaN where unknown).
    check : float
        The model check's statistic over its threshold at the last filtered sample
        (>= 1: in alarm; 0 during its warm-up).
    """

    stamp_ns: int
    X: NDArray[np.float64]
    innovation: NDArray[np.float64]
    nis: float
    status: Status
    fresh: bool
    external_force: float = math.nan
    std: NDArray[np.float64] = field(default_factory=lambda: np.full(4, math.nan))
    check: float = 0.0
