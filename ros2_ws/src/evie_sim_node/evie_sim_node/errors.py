"""Named errors of the EVIE simulator core: every refusal says which field or row and why.

The plant physics (``evie_model``: parameters, ground force, drag) raises the model layer's
``evie_model.errors.ParameterError`` and ``GroundForceTableError``; a sensor, scenario or
simulator parameter raises this package's :class:`ParameterError`, which is both a
:class:`SimError` and the model layer's ``ParameterError``."""

from __future__ import annotations

from evie_model import errors as _model

__all__ = ["SimError", "ParameterError"]


class SimError(ValueError):
    """Base of every error the simulator core raises on bad input."""


class ParameterError(SimError, _model.ParameterError):
    """A sensor, scenario or simulator parameter is invalid.

    Parameters
    ----------
    field : str
        Name of the offending parameter (as spelled in the dataclass / ROS parameter).
    reason : str
        Why the value is refused, e.g. ``"must be > 0, got -0.3"``.
    """
