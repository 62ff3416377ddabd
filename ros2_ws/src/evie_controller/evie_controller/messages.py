"""The controller's messages (no rclpy: the offline tools use them too, as they do the
simulator's own messages module)."""

from __future__ import annotations

from typing import Any

from evie_msgs.msg import PumpCommand

__all__ = ["command_message"]


def command_message(voltage: float, stamp: Any, setpoint: float,
                    msg: PumpCommand | None = None) -> PumpCommand:
    """/evie/pump_cmd: ``voltage`` [V] stamped with the sample it answers, tracking
    ``setpoint`` [m] (NaN when open loop or safe); into ``msg`` when given (a message the
    caller keeps and publishes again)."""
    cmd = PumpCommand() if msg is None else msg
    cmd.voltage, cmd.height_setpoint = float(voltage), float(setpoint)
    cmd.header.stamp.sec, cmd.header.stamp.nanosec = stamp.sec, stamp.nanosec
    return cmd
