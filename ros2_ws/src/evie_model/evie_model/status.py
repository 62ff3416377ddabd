"""The status of an estimate, shared by the observer that sets it and the controller that
reads it."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Status"]


class Status(IntEnum):
    """Estimate status; the values are ``evie_msgs/GroundEffectEstimate.STATUS_*``."""

    OK = 0
    STALE = 1
    DEGRADED = 2
    MISMATCH = 3
