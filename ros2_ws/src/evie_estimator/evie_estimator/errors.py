"""Named errors of the estimator package (identification, the observers and their node), under
one base; each says what to change. The model forms and their file raise the model layer's
errors (``evie_model.errors``); identification's data-shape and conditioning errors are those
of the model layer too, so one ``except`` of ``evie_model.errors.DataShapeError`` takes both."""

from __future__ import annotations

from evie_model import errors as _model

__all__ = [
    "EstimatorError",
    "IdentificationError",
    "DataShapeError",
    "DataTooShortError",
    "DataTooLongError",
    "NonFiniteDataError",
    "ConstantInputError",
    "OrderTooHighError",
    "IllConditionedError",
    "ObserverError",
    "ObserverModelError",
    "ObserverDesignError",
    "UnstableObserverError",
    "UnstableModelError",
    "WeakModelError",
]


class EstimatorError(ValueError):
    """Base class of every error this package raises on purpose."""


class IdentificationError(EstimatorError):
    """The data or the model cannot give a trustworthy identification."""


class DataShapeError(IdentificationError, _model.DataShapeError):
    """Input/output arrays have the wrong number of dimensions, rows or channels (an
    identification error, and the model layer's ``DataShapeError``)."""


class DataTooShortError(IdentificationError):
    """An experiment is too short for the block-Hankel horizon (or there are too few columns)."""


class DataTooLongError(IdentificationError):
    """More data than identify takes (``identification.MAX_SAMPLES``)."""


class NonFiniteDataError(IdentificationError):
    """A sample is NaN or infinite."""


class ConstantInputError(IdentificationError):
    """An input channel never changes, so its effect cannot be identified."""


class OrderTooHighError(IdentificationError):
    """The requested model order exceeds what the horizon or the data support."""


class IllConditionedError(IdentificationError, _model.IllConditionedError):
    """A matrix that must be inverted is (numerically) singular: poor excitation (an
    identification error, and the model layer's ``IllConditionedError``)."""


class UnstableModelError(IdentificationError):
    """An identified model whose Al has a spectral radius at or above 1 (and that the
    stabilisation could not fix): refused unless asked for."""


class WeakModelError(IdentificationError):
    """An identified model whose deployment-like validation is too poor to hand to the
    robot: refused unless asked for."""


class ObserverError(EstimatorError):
    """An error of the observer cores, the EKF baseline or the observer node."""


class ObserverModelError(ObserverError):
    """The lifted model cannot drive the observer (shapes, output or input names,
    non-finite values, dt not matching the observer's period, (Al, Cl) unobservable)."""


class ObserverDesignError(ObserverError):
    """The observer gain cannot be designed (bad poles, noise covariances missing or not
    positive semi-definite, Riccati equation without a stabilising solution)."""


class UnstableObserverError(ObserverDesignError):
    """The observer error dynamics are not stable; the message lists the eigenvalues."""
