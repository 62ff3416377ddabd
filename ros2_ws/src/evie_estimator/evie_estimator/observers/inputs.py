"""The inputs an estimator's model may have, by name.

An estimator (``evie_estimator.observers.runtime.Estimator``) names its model inputs in
``inputs``, each one of :class:`ModelInput`, each at most once:

``"thrust"``
    The pump thrust ``k_T V^2`` [N] of the command answering the sample before.
``"voltage"``
    That command's pump voltage [V] (the physics EKF).
``"external_force"``
    The known external force [N] of the sample, positive away from the surface (0 without
    an external force stream).

(Not to be confused with ``evie_model.timebase.InputKind``: how a stamped stream is
stamped, ``"command"`` or ``"sample"``.)
"""

from __future__ import annotations

from enum import Enum

__all__ = ["ModelInput", "KNOWN_INPUTS"]


class ModelInput(Enum):
    """An estimator's model input (the module docstring); its value is its name."""

    THRUST = "thrust"
    VOLTAGE = "voltage"
    EXTERNAL_FORCE = "external_force"


#: Input names an estimator may ask for: pump thrust ``k_T V^2`` [N], pump voltage [V]
#: (the physics EKF), known external force [N].
KNOWN_INPUTS: tuple[str, ...] = tuple(m.value for m in ModelInput)
