"""Open-loop baseline: a constant voltage through the same limits as the feedback laws."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .actuator import ActuatorLimits, SetpointRange
from .law import ControlLaw
from .plant import LiftedPlant

__all__ = ["ConstantLaw"]

FloatArray = NDArray[np.float64]


class ConstantLaw(ControlLaw):
    """Open loop: hold one voltage (the model's equilibrium voltage of the setpoint, or a
    given one), through the same limits. The baseline that shows what feedback buys."""

    mode = "constant"
    integrates = False

    def __init__(self, plant: LiftedPlant, limits: ActuatorLimits, setpoints: SetpointRange,
                 setpoint: float, voltage: float | None = None,
                 constant_voltage: float | None = None) -> None:
        super().__init__(plant, limits, setpoints, setpoint, voltage)
        self.constant_voltage = constant_voltage

    def _request(self, X: FloatArray) -> tuple[float, float]:
        if self.constant_voltage is not None:
            return self.limits.thrust(self.constant_voltage), 0.0
        return self._target.thrust, 0.0
