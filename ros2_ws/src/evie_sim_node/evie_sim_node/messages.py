"""The simulator's messages from its core's samples (no rclpy: the offline tools use them too)."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

from evie_msgs.msg import SimTruth, VerticalState
from evie_ros_common.stamps import set_stamp, to_stamp
from evie_sim_node.runtime import TruthSample
from evie_sim_node.sensors import Measurement

__all__ = ["sample_stamp", "fill_truth", "fill_state", "truth_message", "state_message",
           "clock_message"]


def sample_stamp(t: float) -> Time:
    """The header stamp of the sample at sim time ``t`` [s] (to the nanosecond)."""
    return to_stamp(round(t * 1e9))


def fill_truth(msg: SimTruth, s: TruthSample) -> SimTruth:
    """Set ``msg`` (a SimTruth the caller keeps and publishes again) to one sample."""
    set_stamp(msg.header.stamp, round(s.t * 1e9))
    msg.height = s.height
    msg.velocity = s.velocity
    msg.ground_force = s.ground_force
    msg.drag_force = s.drag_force
    msg.jet_force = s.jet_force
    msg.external_force = s.external_force
    msg.contact_force = s.contact_force
    msg.net_weight = s.net_weight
    msg.pump_voltage = s.pump_voltage
    msg.sensor_fault = s.sensor_fault
    msg.measured_height_error = s.measured_height_error
    msg.measured_velocity_error = s.measured_velocity_error
    return msg


def fill_state(msg: VerticalState, m: Measurement) -> VerticalState:
    """Set ``msg`` (a VerticalState the caller keeps) to one measurement."""
    set_stamp(msg.header.stamp, round(m.stamp * 1e9))
    msg.height = m.height
    msg.velocity = m.velocity
    msg.height_variance = m.height_variance
    msg.velocity_variance = m.velocity_variance
    return msg


def truth_message(s: TruthSample, frame_id: str) -> SimTruth:
    """/evie/truth of one sample (docs/conventions.md: inputs of the step that led to it)."""
    msg = SimTruth()
    msg.header.frame_id = frame_id
    return fill_truth(msg, s)


def state_message(m: Measurement, frame_id: str) -> VerticalState:
    """/evie/state of one measurement, stamped with its sample time."""
    msg = VerticalState()
    msg.header.frame_id = frame_id
    return fill_state(msg, m)


def clock_message(stamp: Time) -> Clock:
    """/clock at a sample's stamp."""
    return Clock(clock=stamp)
