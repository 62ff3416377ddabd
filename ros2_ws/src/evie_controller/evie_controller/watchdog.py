"""Estimate watchdog: decides when the law may run and when the pump must go to safe voltage."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from numpy.typing import ArrayLike

from evie_model.timebase import TimeLine

from .errors import LimitsError

__all__ = ["Verdict", "Watchdog"]


class Verdict(Enum):
    """What to do with one estimate (or with the lack of one)."""

    CONTROL = "control"          # run the law on it
    SAFE = "safe"                # output safe_voltage
    DROP = "drop"                # ignore it (out of order), keep the last output


@dataclass
class Watchdog:
    """Estimate supervision on a monotonic clock.

    An estimate is unusable when its status is STALE (the observer predicts without
    measurements), when any of ``[h, w, Fg, Fd]`` is not finite, or when none has arrived
    for `timeout` seconds once one has (the watchdog guards an established link: before the
    first estimate the controller sends nothing); then the output goes to safe voltage.
    Estimate stamps must lie on one time line (``evie_model.timebase.TimeLine``): an
    estimate stamped no later than the last accepted one (a duplicate, reordered) or more
    than `stamp_jump` after it (a forged stamp) is dropped, so it can never end up in a
    pump command; `timeline_confirm` estimates in a row on a line of their own (a restarted
    source) start a new line, and so does the first estimate after a timeout. Normal control
    resumes with the first usable estimate. Times are seconds of a monotonic clock the
    caller supplies (the node uses the steady clock, so a stalled simulation clock cannot
    stall the watchdog).

    Attributes
    ----------
    timeout : float
        Largest gap between usable estimates [s].
    tick : float
        Period [s] at which the caller runs `on_tick`; the timeout trips when the gap plus
        one tick exceeds `timeout`, so the safe output is never later than `timeout`.
    stamp_jump : float
        Largest step between the stamps of two estimates [s].
    timeline_confirm : int
        Estimates in a row on a time line of their own that start a new one.
    counts : dict of str to int
        ``stale`` (STALE status), ``non_finite``, ``out_of_order`` (old stamps),
        ``future_stamp``, ``new_timelines``, ``timeouts`` (episodes without any estimate),
        ``degraded`` (used, but flagged by the observer), ``trips`` (changes to safe output),
        ``recoveries`` (back to control).
    """

    timeout: float
    tick: float = 0.0
    stamp_jump: float = 1.0
    timeline_confirm: int = 5
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("stale", "non_finite", "out_of_order", "future_stamp", "new_timelines", "timeouts",
         "degraded", "trips", "recoveries"), 0))
    tripped: bool = False
    _last_arrival: float | None = None
    _timed_out: bool = False
    _line: TimeLine | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timeout) and self.timeout > 0.0):
            raise LimitsError(f"estimate timeout must be > 0, got {self.timeout}")
        self._line = TimeLine(round(self.stamp_jump * 1e9), self.timeline_confirm)

    @property
    def armed(self) -> bool:
        """True once an estimate has arrived: from then on a silence trips the timeout."""
        return self._last_arrival is not None

    def on_estimate(self, now: float, stamp: float, X: ArrayLike, stale: bool,
                    degraded: bool = False) -> Verdict:
        """Judge one estimate received at `now` with sample time `stamp` [s]."""
        verdict = self._line.check(round(stamp * 1e9))
        if verdict == "old_stamp":
            self.counts["out_of_order"] += 1
            return Verdict.DROP
        if verdict == "future_stamp":
            self.counts["future_stamp"] += 1
            return Verdict.DROP
        if verdict == "new_timeline":
            self.counts["new_timelines"] += 1
        self._last_arrival = now
        self._timed_out = False
        if not all(map(math.isfinite, X)):
            self.counts["non_finite"] += 1
            return self._trip()
        if stale:
            self.counts["stale"] += 1
            return self._trip()
        if degraded:
            self.counts["degraded"] += 1
        if self.tripped:
            self.tripped = False
            self.counts["recoveries"] += 1
        return Verdict.CONTROL

    def on_tick(self, now: float) -> Verdict | None:
        """Check the gap since the last estimate; ``SAFE`` once it exceeds `timeout`.

        Returns ``SAFE`` on every tick while timed out (the node republishes the safe
        command so a pump that missed one still gets it), else ``None`` (also before the
        first estimate).
        """
        if self._last_arrival is None:
            return None
        if now - self._last_arrival + self.tick <= self.timeout:
            return None
        if not self._timed_out:
            self._timed_out = True
            self.counts["timeouts"] += 1
            # After an outage the source may have restarted with an earlier clock (a new
            # simulation): its next estimate starts a new time line.
            self._line = TimeLine(self._line.jump_ns, self.timeline_confirm)
        return self._trip()

    def _trip(self) -> Verdict:
        if not self.tripped:
            self.tripped = True
            self.counts["trips"] += 1
        return Verdict.SAFE
