"""The observer runtime's status tracker: the status of its estimates and its counters.

The observer runtime (``evie_estimator.observers.runtime``) tells a :class:`StatusTracker`
what happens (a measurement accepted or filtered, an input dropped, a new time line, the
model check's verdict) and asks it for the status (``evie_model.status.Status``) of each
estimate it publishes. All times are [ns], on the node clock unless named wall.

The rules, first match wins:

``STALE``
    No measurement accepted for ``sensor_timeout`` [s] (node clock), or every one refused by
    the measurement gate for that long (its ``blind_ns``); an estimate that filtered a
    measurement of its own sample is never STALE. For diagnostics,
    :meth:`StatusTracker.wall_stale` is the same on the wall clock (a frozen simulator stops
    both its samples and its clock).
``MISMATCH``
    The online model check (``evie_estimator.observers.trust``) is in alarm at the last
    filtered sample: the model no longer fits the robot.
``DEGRADED``
    An input dropped within ``degraded_hold`` [s], the last normalised innovation squared
    above ``innovation_threshold``, or the last update out of the estimator's identified
    region (its ``out_of_range`` attribute).
``OK``
    Otherwise.

The counters (:class:`Counters`): measurements accepted, filtered out of the identified
region, superseded (under half a step after the last) and late (after their sample's
prediction went out), late inputs, open-loop predicted steps, new time lines, STALE
episodes (rising edges of STALE in the published estimates), and the drops by
``"<stream>.<reason>"`` (``evie_estimator.observers.inputs``: ``INPUT_STREAMS``,
``DROP_REASONS``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from evie_estimator.observers.inputs import DROP_REASONS, INPUT_STREAMS
from evie_model.status import Status

if TYPE_CHECKING:
    from evie_estimator.observers.runtime import RuntimeConfig

__all__ = ["Counters", "StatusTracker"]


@dataclass
class Counters:
    """What the runtime counts (the module docstring)."""

    accepted: int = 0
    superseded: int = 0
    predicted_steps: int = 0
    late_inputs: int = 0
    late_measurements: int = 0
    new_timelines: int = 0
    out_of_range: int = 0
    drops: dict[str, int] = field(
        default_factory=lambda: {f"{s}.{r}": 0 for s in INPUT_STREAMS for r in DROP_REASONS}
    )


class StatusTracker:
    """The status of one runtime's estimates, and its counters.

    Parameters
    ----------
    config : RuntimeConfig
        Its ``sensor_timeout``, ``degraded_hold`` and ``innovation_threshold``.
    """

    def __init__(self, config: RuntimeConfig) -> None:
        self.config = config
        #: The counters (the scheduler counts its own events there too).
        self.n = Counters()
        self.stale_events = 0
        self.out_of_range = False  # the last filtered update left the identified region
        self.mismatch = False  # the model check is in alarm at the last filtered sample
        self._was_stale = False
        self._last_drop: int | None = None
        self._last_rx: int | None = None  # node time of the last accepted measurement
        self._last_rx_wall: int | None = None

    # -- events ----------------------------------------------------------------------------
    def drop(self, stream: str, reason: str, now_ns: int) -> str:
        """Count a dropped input of ``stream`` at node time ``now_ns``; returns ``reason``."""
        self.n.drops[f"{stream}.{reason}"] += 1
        self._last_drop = now_ns
        return reason

    def received(self, now_ns: int, wall_ns: int) -> None:
        """A measurement accepted at node time ``now_ns``, wall time ``wall_ns``."""
        self._last_rx, self._last_rx_wall = now_ns, wall_ns

    def filtered(self, out_of_range: bool) -> None:
        """A measurement filtered; ``out_of_range``: its update left the estimator's
        identified region."""
        self.n.accepted += 1
        self.out_of_range = out_of_range
        self.n.out_of_range += out_of_range

    def restart(self) -> None:
        """A new time line: the filter starts afresh."""
        self.n.new_timelines += 1
        self.out_of_range = False
        self.mismatch = False

    # -- the status ------------------------------------------------------------------------
    def stale(self, now_ns: int, blind_ns: int) -> bool:
        """Whether estimates at node time ``now_ns`` are STALE (``blind_ns``: how long the
        measurement gate has refused every sample)."""
        timeout = self.config.sensor_timeout * 1e9  # without a sample, or every one refused
        return (self._last_rx is None or now_ns - self._last_rx > timeout
                or blind_ns > timeout)

    def wall_stale(self, wall_ns: int) -> bool:
        """Whether no measurement was accepted for ``sensor_timeout`` of wall time."""
        return (self._last_rx_wall is None
                or wall_ns - self._last_rx_wall > self.config.sensor_timeout * 1e9)

    def quality(self, now_ns: int, nis: float) -> Status:
        """MISMATCH, DEGRADED or OK at node time ``now_ns``, the last update's normalised
        innovation squared ``nis``."""
        if self.mismatch:
            return Status.MISMATCH
        recent_drop = (self._last_drop is not None
                       and now_ns - self._last_drop <= self.config.degraded_hold * 1e9)
        bad = recent_drop or nis > self.config.innovation_threshold or self.out_of_range
        return Status.DEGRADED if bad else Status.OK

    def published(self, now_ns: int, fresh: bool, nis: float, blind_ns: int) -> Status:
        """The status of an estimate published at node time ``now_ns`` (``fresh``: it
        filtered a measurement of its own sample, never STALE); counts STALE episodes."""
        status = (Status.STALE if not fresh and self.stale(now_ns, blind_ns)
                  else self.quality(now_ns, nis))
        if status is Status.STALE and not self._was_stale:
            self.stale_events += 1
        self._was_stale = status is Status.STALE
        return status

    @property
    def counts(self) -> dict[str, int]:
        """The counters but the drops (``Counters``), by name."""
        return {
            "accepted": self.n.accepted,
            "superseded": self.n.superseded,
            "late_measurements": self.n.late_measurements,
            "late_inputs": self.n.late_inputs,
            "predicted_steps": self.n.predicted_steps,
            "new_timelines": self.n.new_timelines,
            "stale_episodes": self.stale_events,
            "out_of_range": self.n.out_of_range,
        }

    @property
    def drops(self) -> dict[str, int]:
        """Dropped inputs, keyed ``"<stream>.<reason>"``."""
        return dict(self.n.drops)
