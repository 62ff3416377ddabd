"""Stamp conversions between ``builtin_interfaces/Time`` and integer nanoseconds.

No rclpy here: the simulator's message builders, which the offline tools use too, need them.
"""

from __future__ import annotations

from typing import Any

from builtin_interfaces.msg import Time

__all__ = ["set_stamp", "stamp_ns", "to_stamp"]

_NS_PER_S = 1_000_000_000


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (a header stamp) as integer nanoseconds."""
    return stamp.sec * _NS_PER_S + stamp.nanosec


def set_stamp(stamp: Any, t_ns: int) -> None:
    """Set ``stamp`` (a ``builtin_interfaces/Time``, e.g. the header of a message that is
    refilled and published again each step) to ``t_ns`` [ns] in place."""
    stamp.sec, stamp.nanosec = divmod(int(t_ns), _NS_PER_S)


def to_stamp(t_ns: int) -> Time:
    """Integer nanoseconds as a new ``builtin_interfaces/Time``."""
    stamp = Time()
    set_stamp(stamp, t_ns)
    return stamp
