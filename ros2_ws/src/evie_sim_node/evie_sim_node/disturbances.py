"""External vertical forces: scheduled pushes and constant offsets (e.g. a buoyancy change)."""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from evie_ros_common import param_table
from evie_ros_common.errors import ParameterValueError
from evie_sim_node.errors import ParameterError

__all__ = ["Push", "Offset", "ExternalForce"]


def _finite(name: str, value: float) -> float:
    """``value`` as a finite float (param_table, the one validator), or a ParameterError."""
    try:
        return param_table.finite(name, value)
    except ParameterValueError as exc:
        raise ParameterError(name, exc.reason) from None


@dataclass(frozen=True)
class Push:
    """A rectangular push ``force`` [N] on ``[start, start + duration)`` [s].

    Positive force pushes away from the surface (the paper's test pushes are -5 N, 0.1 s).
    """

    start: float
    duration: float
    force: float

    def __post_init__(self) -> None:
        _finite("start", self.start)
        _finite("force", self.force)
        if not _finite("duration", self.duration) > 0.0:
            raise ParameterError("duration", f"must be > 0, got {self.duration}")

    @property
    def end(self) -> float:
        """End time [s] (exclusive)."""
        return self.start + self.duration


@dataclass(frozen=True)
class Offset:
    """A constant force step ``force`` [N] from ``start`` [s] on (buoyancy change, tether)."""

    start: float
    force: float

    def __post_init__(self) -> None:
        _finite("start", self.start)
        _finite("force", self.force)


class ExternalForce:
    """Sum of a constant, offset steps and pushes: ``F_ext(t)`` [N], piecewise constant.

    The force is kept as a step table (the times where it jumps and the value from each on),
    rebuilt when a push or an offset is added, so that a lookup is a bisection whatever the
    number of pushes.

    Parameters
    ----------
    pushes : iterable of Push
    offsets : iterable of Offset
    constant : float
        Always-on force [N].
    """

    def __init__(
        self,
        pushes: Iterable[Push] = (),
        offsets: Iterable[Offset] = (),
        constant: float = 0.0,
    ) -> None:
        self._pushes: list[Push] = list(pushes)
        self._offsets: list[Offset] = list(offsets)
        self.constant = _finite("constant", constant)
        self._rebuild()

    @property
    def pushes(self) -> tuple[Push, ...]:
        """The scheduled pushes."""
        return tuple(self._pushes)

    @property
    def offsets(self) -> tuple[Offset, ...]:
        """The force steps."""
        return tuple(self._offsets)

    def _rebuild(self) -> None:
        times = sorted({o.start for o in self._offsets}
                       | {x for p in self._pushes for x in (p.start, p.end)})
        self._times = times
        self._values = [self._direct(t) for t in times]

    def _direct(self, t: float) -> float:
        f = self.constant
        for o in self._offsets:
            if t >= o.start:
                f += o.force
        for p in self._pushes:
            if p.start <= t < p.end:
                f += p.force
        return f

    def add_push(self, start: float, duration: float, force: float) -> Push:
        """Schedule a push; returns it."""
        push = Push(float(start), float(duration), float(force))
        self._pushes.append(push)
        self._rebuild()
        return push

    def add_offset(self, start: float, force: float) -> Offset:
        """Add a force step from ``start`` on; returns it."""
        offset = Offset(float(start), float(force))
        self._offsets.append(offset)
        self._rebuild()
        return offset

    def at(self, t: float) -> float:
        """F_ext(t) [N]; a push counts on ``start <= t < start + duration``."""
        i = bisect.bisect_right(self._times, t)
        return self._values[i - 1] if i else self.constant

    def sample(self, t: np.ndarray) -> np.ndarray:
        """F_ext at every time of ``t`` [s] (vectorised :meth:`at`)."""
        t = np.asarray(t, dtype=float)
        values = np.concatenate([[self.constant], self._values])
        return values[np.searchsorted(np.asarray(self._times), t, side="right")]

    def edges(self, t0: float, t1: float) -> list[float]:
        """Times strictly inside ``(t0, t1)`` where F_ext may jump (push starts and ends,
        offset steps), sorted; between two of them the force is constant."""
        lo = bisect.bisect_right(self._times, t0)
        hi = bisect.bisect_left(self._times, t1)
        return self._times[lo:hi]

    def pieces(self, t0: float, t1: float) -> list[tuple[float, float]]:
        """``[(length [s], force [N]), ...]``: F_ext on ``[t0, t1)`` as constant pieces.

        The lengths add up to ``t1 - t0``; each force holds on its whole piece.
        """
        cuts = [t0, *self.edges(t0, t1), t1]
        return [(b - a, self.at(a)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]

    def impulse(self, t0: float, t1: float) -> float:
        """Integral of F_ext over ``[t0, t1)`` [N s], exact for pushes of any start and
        duration."""
        return sum(length * f for length, f in self.pieces(t0, t1))

    def mean(self, t0: float, t1: float) -> float:
        """Mean F_ext over ``[t0, t1)`` [N]: what a sample reports for the step that ends at
        it (docs/conventions.md)."""
        return self.impulse(t0, t1) / (t1 - t0)

    def peak_force_sum(self, t0: float, t1: float) -> float:
        """Largest ``|sum of the pushes and force steps acting at once|`` on ``[t0, t1)``
        [N] (``t1`` may be inf, for a new force step with no end; the constant is left out):
        what a new push or step on that interval would add to. Overlaps shorter than 1 ns (a
        push ending at 0.05 + 0.1 s, the next starting at 0.15 s) do not count."""
        cuts = [t0, *self.edges(t0, t1), t1]
        return max((abs(sum(o.force for o in self._offsets if o.start <= a)
                        + sum(p.force for p in self._pushes if p.start <= a < p.end))
                    for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b - a > 1e-9),
                   default=0.0)

    def prune(self, t: float) -> None:
        """Forget pushes that ended before ``t`` (keeps a long-running node's list short)."""
        kept = [p for p in self._pushes if p.end > t]
        if len(kept) != len(self._pushes):
            self._pushes = kept
            self._rebuild()

    def active_pushes(self, t: float) -> int:
        """Number of pushes acting at ``t``."""
        return sum(1 for p in self._pushes if p.start <= t < p.end)
