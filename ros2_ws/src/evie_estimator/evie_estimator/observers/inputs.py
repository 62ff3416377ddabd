"""The observer runtime's input gate: which stamped inputs and measurements it takes.

The observer runtime (``evie_estimator.observers.runtime``) hands every message to an
:class:`InputGate` first. The gate holds the input streams and the time line, and says, for
each message, whether it is taken and, if not, why (``DROP_REASONS``); the runtime counts the
drops (``evie_estimator.observers.health``) and schedules what was taken.

The rules:

- a measurement whose height is ``+inf`` has no echo (REP 117): a missing sample; one whose
  height or velocity [m, m/s] is not finite, or outside ``height_range`` or
  ``velocity_range``, is unusable (``non_finite``, ``out_of_range``). Neither moves the
  time line on;
- a usable measurement must lie on the time line (``evie_model.timebase.TimeLine``): older
  than the newest accepted one is ``old_stamp``, more than ``stamp_jump`` [s] ahead of it
  ``future_stamp``; ``timeline_confirm`` of them in a row on a time line of their own start
  a new one (``new_timeline``: a restarted source);
- a pump command [V] must be finite, ``|V| <= voltage_limit``, stamped at most
  ``stamp_jump`` ahead of the newest measurement (a command answers a sample the observer
  has seen) and not older than the newest command held; a known external force [N] the
  same, without the voltage limit (and it is ignored without an external force stream).

The input of a sample follows the project's one alignment rule (``evie_model.timebase``):
the pump command answering the sample before gives its thrust ``k_T V^2`` [N] or its
voltage [V]; the known external force of the sample is stamped as its stream says
(``"command"`` or ``"sample"``), 0 without a stream. An input no stream has told yet is the
model's operating point ``u0``.

An estimator names its model inputs in ``inputs`` (``evie_estimator.observers.estimates.
Estimator``), each one of :class:`ModelInput`, each at most once:

``"thrust"``
    The pump thrust ``k_T V^2`` [N] of the command answering the sample before.
``"voltage"``
    That command's pump voltage [V] (the physics EKF).
``"external_force"``
    The known external force [N] of the sample, positive away from the surface.

(Not to be confused with ``evie_model.timebase.InputKind``: how a stamped stream is
stamped, ``"command"`` or ``"sample"``.)
"""

from __future__ import annotations

import math
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evie_estimator.errors import ObserverModelError
from evie_model.timebase import InputHold, InputKind, TimeLine

if TYPE_CHECKING:
    from evie_estimator.observers.runtime import RuntimeConfig

__all__ = ["ModelInput", "KNOWN_INPUTS", "DROP_REASONS", "INPUT_STREAMS", "InputGate"]


class ModelInput(Enum):
    """An estimator's model input (the module docstring); its value is its name."""

    THRUST = "thrust"
    VOLTAGE = "voltage"
    EXTERNAL_FORCE = "external_force"


#: Input names an estimator may ask for: pump thrust ``k_T V^2`` [N], pump voltage [V]
#: (the physics EKF), known external force [N].
KNOWN_INPUTS: tuple[str, ...] = tuple(m.value for m in ModelInput)
#: Why an input was dropped.
DROP_REASONS: tuple[str, ...] = ("non_finite", "out_of_range", "old_stamp", "future_stamp")
#: Input streams the runtime counts drops of.
INPUT_STREAMS: tuple[str, ...] = ("state", "pump_cmd", "external_force")


class InputGate:
    """The input streams and the time line of one runtime, and the rules that gate them.

    Parameters
    ----------
    config : RuntimeConfig
        Its ranges, ``voltage_limit``, ``thrust_coefficient``, ``stamp_jump`` and
        ``timeline_confirm``.
    external : {"sample", "command"} or None
        How the known external force stream is stamped; None: no such stream.
    names : tuple of str
        The estimator's input names (:meth:`set_inputs`).
    u0 : array_like
        Its operating point's input.

    Raises
    ------
    ObserverModelError
        If a name is not in ``KNOWN_INPUTS``, or one is there twice.
    """

    def __init__(self, config: RuntimeConfig, external: InputKind | None,
                 names: tuple[str, ...], u0: ArrayLike) -> None:
        self.set_inputs(names, u0)
        self.config = config
        #: How the known external force stream is stamped (None: no such stream).
        self.external = external
        self._voltage = InputHold("command", math.nan)
        self._force = InputHold(external, 0.0) if external is not None else None
        #: The measurements' time line (``evie_model.timebase.TimeLine``).
        self.timeline = TimeLine(round(config.stamp_jump * 1e9), config.timeline_confirm)

    def set_inputs(self, names: tuple[str, ...], u0: ArrayLike) -> None:
        """Take an estimator's input names and its operating point ``u0``.

        Raises
        ------
        ObserverModelError
            If a name is not in ``KNOWN_INPUTS``, or one is there twice.
        """
        unknown = [n for n in names if n not in KNOWN_INPUTS]
        if unknown or len(set(names)) != len(names):
            raise ObserverModelError(
                f"model inputs {names}: the observer knows only {KNOWN_INPUTS}, each once"
            )
        self._kinds = [ModelInput(n) for n in names]
        self._u0 = np.asarray(u0, dtype=float)
        self._i_push = names.index("external_force") if "external_force" in names else None

    def reconfigure(self, config: RuntimeConfig) -> None:
        """A new config; the time line keeps its newest stamp."""
        self.config = config
        self.timeline = TimeLine(round(config.stamp_jump * 1e9), config.timeline_confirm,
                                 self.timeline.newest)

    def clear(self) -> None:
        """Forget every held input (a new time line)."""
        self._voltage.clear()
        if self._force is not None:
            self._force.clear()

    # -- the verdicts ----------------------------------------------------------------------
    def measurement(self, stamp_ns: int, height: float, velocity: float) -> str:
        """The verdict on a measurement [ns, m, m/s]: ``"no_echo"``, ``"non_finite"`` or
        ``"out_of_range"`` (unusable: the time line is not asked), else the time line's:
        ``"ok"``, ``"new_timeline"``, ``"old_stamp"`` or ``"future_stamp"``."""
        if height == math.inf:
            return "no_echo"
        if not (math.isfinite(height) and math.isfinite(velocity)):
            return "non_finite"
        lo_h, hi_h = self.config.height_range
        lo_w, hi_w = self.config.velocity_range
        if not (lo_h <= height <= hi_h and lo_w <= velocity <= hi_w):
            return "out_of_range"
        return self.timeline.check(stamp_ns)

    def pump_voltage(self, stamp_ns: int, voltage: float) -> str | None:
        """Take a pump command [V] stamped with the sample it answers: None, or the drop
        reason."""
        if not math.isfinite(voltage):
            return "non_finite"
        if abs(voltage) > self.config.voltage_limit:
            return "out_of_range"
        if self._ahead(stamp_ns):
            return "future_stamp"
        if not self._voltage.push(stamp_ns, voltage):
            return "old_stamp"
        return None

    def external_force(self, stamp_ns: int, force: float) -> str | None:
        """Take a known external force [N]: None (also without an external stream, which
        ignores it), or the drop reason."""
        if self._force is None:
            return None
        if not math.isfinite(force):
            return "non_finite"
        if self._ahead(stamp_ns):
            return "future_stamp"
        if not self._force.push(stamp_ns, force):
            return "old_stamp"
        return None

    def _ahead(self, stamp_ns: int) -> bool:
        """Whether an input is stamped more than ``stamp_jump`` ahead of the newest
        measurement."""
        newest = self.timeline.newest
        return newest is not None and stamp_ns > newest + self.timeline.jump_ns

    # -- the inputs of a sample ------------------------------------------------------------
    def inputs_at(self, t_ns: int) -> NDArray[np.float64]:
        """The estimator's input of the sample stamped ``t_ns`` (the model's operating point
        for what no stream has told yet)."""
        u = self._u0.copy()
        for i, kind in enumerate(self._kinds):
            if kind is ModelInput.EXTERNAL_FORCE:
                u[i] = self._force.value_at(t_ns) if self._force is not None else 0.0
                continue
            v = self._voltage.value_at(t_ns)
            if math.isfinite(v):
                u[i] = self.config.thrust_coefficient * v * v if kind is ModelInput.THRUST \
                    else v
        return u

    def covers(self, t_ns: int, previous_ns: int | None) -> bool:
        """Whether the inputs of the sample stamped ``t_ns`` are in (``previous_ns``: the
        sample before it)."""
        if not self._voltage.covers(t_ns, previous_ns):
            return False
        return self._force is None or self._force.covers(t_ns, previous_ns)

    def known_force(self, t_ns: int) -> float | None:
        """The known external force of the sample stamped ``t_ns`` [N]; None without an
        external force stream."""
        return self._force.value_at(t_ns) if self._force is not None else None

    def push(self, u: NDArray[np.float64]) -> float:
        """The external force in an input ``u`` [N]; 0 if the estimator has no such
        input."""
        return float(u[self._i_push]) if self._i_push is not None else 0.0
