"""The observer's messages from its core's estimates (no rclpy: the offline tools use them too,
as they do the simulator's own messages module)."""

from __future__ import annotations

from evie_estimator.observers.estimates import Estimate
from evie_msgs.msg import GroundEffectEstimate
from evie_ros_common.stamps import set_stamp

__all__ = ["fill_estimate", "estimate_message"]


def fill_estimate(msg: GroundEffectEstimate, est: Estimate) -> GroundEffectEstimate:
    """Set ``msg`` (one the caller keeps and publishes again) to a core estimate, stamped
    with its sample."""
    h, w, fg, fd = est.X.tolist()
    nu_h, nu_w = est.innovation.tolist()
    set_stamp(msg.header.stamp, est.stamp_ns)
    msg.status = int(est.status)
    msg.height, msg.velocity, msg.ground_force, msg.drag_force = h, w, fg, fd
    msg.innovation_height, msg.innovation_velocity = nu_h, nu_w
    msg.external_force = est.external_force
    msg.height_std, msg.velocity_std, msg.ground_force_std, msg.drag_force_std = est.std.tolist()
    msg.model_check = est.check
    return msg


def estimate_message(est: Estimate) -> GroundEffectEstimate:
    """/evie/estimate of one core estimate, stamped with its sample."""
    return fill_estimate(GroundEffectEstimate(), est)
