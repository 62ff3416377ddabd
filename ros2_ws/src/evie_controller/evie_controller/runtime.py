"""Estimates in, pump commands out, without ROS: the watchdog's verdict, then the law or the
safe voltage (the controller node and the offline tools run this)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from evie_estimator.observers.runtime import Status

from .factory import ControllerConfig
from .law import LawOutput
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
    """

    def __init__(self, law: Any, config: ControllerConfig, stamp_jump: float = 1.0,
                 timeline_confirm: int = 5) -> None:
        self.law = law
        self.config = config
        self.watchdog = Watchdog(config.estimate_timeout,
                                 config.estimate_timeout / WATCHDOG_TICKS_PER_TIMEOUT,
                                 stamp_jump, timeline_confirm)
        self._counts = dict.fromkeys(("estimates", "commands", "safe_commands", "bad_status",
                                      "v_max", "v_min", "slew", "deactivations"), 0)
        self.last: LawOutput | None = None
        self.last_X = np.full(4, math.nan)

    def reconfigure(self, law: Any, config: ControllerConfig) -> None:
        """Swap in a new law and configuration (a parameter change)."""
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
        out = self.law.update(X, external_force)
        if out.limited:
            self._counts[out.limited] += 1
        return self._sent(out, math.nan if self.law.mode == "constant" else self.law.setpoint)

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
