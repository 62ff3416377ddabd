"""The simulator's messages from its core's samples (no rclpy: the offline tools use them too)."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

from evie_msgs.msg import SimTruth, VerticalState

from .runtime import TruthSample
from .sensors import Measurement

__all__ = ["sample_stamp", "truth_message", "state_message", "clock_message"]


def sample_stamp(t: float) -> Time:
    """The header stamp of the sample at sim time ``t`` [s] (to the nanosecond)."""
    sec, nanosec = divmod(int(round(t * 1e9)), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def truth_message(s: TruthSample, frame_id: str) -> SimTruth:
    """/evie/truth of one sample (docs/conventions.md: inputs of the step that led to it)."""
    msg = SimTruth(height=s.height, velocity=s.velocity, ground_force=s.ground_force,
                   drag_force=s.drag_force, jet_force=s.jet_force,
                   external_force=s.external_force, contact_force=s.contact_force,
                   net_weight=s.net_weight, pump_voltage=s.pump_voltage)
    msg.header.stamp = sample_stamp(s.t)
    msg.header.frame_id = frame_id
    return msg


def state_message(m: Measurement, frame_id: str) -> VerticalState:
    """/evie/state of one measurement, stamped with its sample time."""
    msg = VerticalState(height=m.height, velocity=m.velocity,
                        height_variance=m.height_variance,
                        velocity_variance=m.velocity_variance)
    msg.header.stamp = sample_stamp(m.stamp)
    msg.header.frame_id = frame_id
    return msg


def clock_message(stamp: Time) -> Clock:
    """/clock at a sample's stamp."""
    return Clock(clock=stamp)
