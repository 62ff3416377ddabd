"""Estimates in, pump commands out, without ROS: the watchdog's verdict, then the law or the
safe voltage (the controller node and the offline tools run this).

While the observer says the model no longer fits the robot (MISMATCH estimates), the
``on_model_mismatch`` reaction takes over: ``continue`` (the law goes on), ``pid`` (the PID,
which feeds back the measured height and velocity only, takes the pump over bumplessly:
``ControlLaw.take_over``) or ``safe`` (the safe voltage); once no estimate has been MISMATCH
for ``mismatch_hold`` seconds of their stamps, the law takes the pump back, bumplessly too.
Each switch is counted (``mismatch_switches``, ``mismatch_returns``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from evie_model.status import Status

from .actuator import LawOutput
from .config import ControllerConfig, build_fallback
from .watchdog import Verdict, Watchdog

__all__ = ["Command", "ControllerRuntime", "WATCHDOG_TICKS_PER_TIMEOUT"]

#: Watchdog checks per timeout: the safe command goes out at most one tick before the timeout.
WATCHDOG_TICKS_PER_TIMEOUT = 10
_STATUSES = {int(s) for s in Status}


@dataclass(frozen=True)
class Command:
    """One pump command: the law's output and the setpoint it tracks [m] (NaN when open loop
    or safe)."""

    output: LawOutput
    setpoint: float


class ControllerRuntime:
    """The controller's per-estimate logic.

    An estimate is judged by the :class:`~evie_controller.watchdog.Watchdog` (a STALE or
    unknown status, a non-finite value or a stamp off the time line is unusable); a usable
    one runs the law, an unusable one the safe voltage, a dropped one nothing. Times are
    seconds of a monotonic clock the caller supplies; stamps are the estimates' [s].

    Parameters
    ----------
    law : ControlLaw
    config : ControllerConfig
    stamp_jump, timeline_confirm : see Watchdog
    plant : LiftedPlant, optional
        The model the PID fallback is built on (``on_model_mismatch: pid``); without it the
        ``pid`` reaction goes on with the law.

    Raises
    ------
    UnstableDesignError
        The PID fallback's closed loop on the model is not stable.
    """

    def __init__(self, law: Any, config: ControllerConfig, stamp_jump: float = 1.0,
                 timeline_confirm: int = 5, plant: Any = None) -> None:
        self.law = law
        self.config = config
        self._plant = plant
        self.fallback = build_fallback(config, plant, law) if plant is not None else None
        self.reacting = False  # the mismatch reaction has the pump
        self._last_mismatch = -math.inf  # stamp of the last MISMATCH estimate [s]
        self.watchdog = Watchdog(config.estimate_timeout,
                                 config.estimate_timeout / WATCHDOG_TICKS_PER_TIMEOUT,
                                 stamp_jump, timeline_confirm)
        self._counts = dict.fromkeys(("estimates", "commands", "safe_commands", "bad_status",
                                      "v_max", "v_min", "slew", "deactivations",
                                      "mismatch_estimates", "mismatch_switches",
                                      "mismatch_returns"), 0)
        self.last: LawOutput | None = None
        self.last_X = np.full(4, math.nan)

    def reconfigure(self, law: Any, config: ControllerConfig) -> None:
        """Swap in a new law and configuration (a parameter change); a fallback in charge
        goes on from its own state."""
        if self._plant is not None:
            previous = self.fallback if self.reacting and self.fallback is not None else law
            self.fallback = build_fallback(config, self._plant, previous)
        if self.reacting and config.on_model_mismatch == "continue":
            self.reacting = False
        self.law, self.config = law, config
        self.watchdog.timeout = config.estimate_timeout
        self.watchdog.tick = config.estimate_timeout / WATCHDOG_TICKS_PER_TIMEOUT

    @property
    def counts(self) -> dict[str, int]:
        """Commands and estimates seen, merged with the watchdog's counters."""
        return {**self._counts, **self.watchdog.counts}

    def on_estimate(self, now: float, stamp: float, X: ArrayLike, status: int,
                    external_force: float = math.nan) -> Command | None:
        """The command answering an estimate ``X = [h, w, Fg, Fd]`` of sample ``stamp``,
        with its observer status (``Status``) and the known external force of that sample
        [N] (NaN: the observer has none); None when it is dropped."""
        self._counts["estimates"] += 1
        X = np.asarray(X, dtype=float)
        known = status in _STATUSES
        if not known:
            self._counts["bad_status"] += 1
        verdict = self.watchdog.on_estimate(now, stamp, X,
                                            stale=status == Status.STALE or not known,
                                            degraded=status == Status.DEGRADED)
        if verdict is Verdict.DROP:
            return None
        self.last_X = X
        if verdict is Verdict.SAFE:
            return self._sent(self.law.hold(self.config.safe_voltage), math.nan)
        law = self._in_charge(stamp, X, status == Status.MISMATCH)
        if law is None:
            return self._sent(self.law.hold(self.config.safe_voltage), math.nan)
        out = law.update(X, external_force)
        if out.limited:
            self._counts[out.limited] += 1
        return self._sent(out, math.nan if law.mode == "constant" else law.setpoint)

    def _in_charge(self, stamp: float, X: np.ndarray, mismatch: bool) -> Any:
        """The law that answers this estimate (None: the safe voltage), switching in and out
        of the mismatch reaction (module docstring)."""
        reaction = self.config.on_model_mismatch
        if mismatch:
            self._counts["mismatch_estimates"] += 1
            self._last_mismatch = stamp
        if reaction == "continue":
            return self.law
        fallback = self.fallback if reaction == "pid" else None
        if mismatch and not self.reacting:
            self.reacting = True
            self._counts["mismatch_switches"] += 1
            if fallback is not None:
                fallback.take_over(self.law, X)
        elif (self.reacting and not mismatch
              and stamp - self._last_mismatch >= self.config.mismatch_hold - 1e-9):
            self.reacting = False
            self._counts["mismatch_returns"] += 1
            self.law.take_over(fallback if fallback is not None else self.law, X)
            return self.law
        if not self.reacting:
            return self.law
        if reaction == "safe":
            return None
        return fallback if fallback is not None else self.law

    def on_tick(self, now: float) -> Command | None:
        """The safe command while the estimates have stopped (the watchdog's timeout)."""
        if self.watchdog.on_tick(now) is Verdict.SAFE:
            return self._sent(self.law.hold(self.config.safe_voltage), math.nan)
        return None

    def stop(self) -> Command:
        """The last command before the controller stops commanding (a lifecycle deactivate or
        shutdown): the pump to ``safe_voltage`` at once (counted as ``deactivations``)."""
        self._counts["deactivations"] += 1
        return self._sent(self.law.hold(self.config.safe_voltage), math.nan)

    def _sent(self, out: LawOutput, setpoint: float) -> Command:
        self.last = out
        self._counts["commands"] += 1
        if out.limited == "hold":
            self._counts["safe_commands"] += 1
        return Command(out, setpoint)
