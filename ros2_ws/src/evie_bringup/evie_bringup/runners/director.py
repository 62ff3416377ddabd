"""The nodes the stack runs in its own process to play a scenario: the director (pushes,
buoyancy changes and setpoint steps at their times, and the end of the run) and, for an
identification run, the open-loop excitation driver."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import time
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from evie_bringup.errors import StackError
from evie_bringup.runners.node_processes import check_children, wait_for_service
from evie_bringup.runners.scenario import CONTROLLER, SIM, Scenario
from evie_controller.messages import command_message
from evie_msgs.msg import PumpCommand, VerticalState
from evie_msgs.srv import ApplyForce
from evie_ros_common.node import LOOP_QOS
from evie_ros_common.stamps import stamp_ns
from evie_ros_common.topics import APPLY_FORCE, PUMP_CMD, ROBOT_CLOCK, STATE

__all__ = ["Director", "ExcitationDriver"]

# The excitation driver's topics use the nodes' loop QoS (lockstep may drop nothing).
CONTROL_QOS = LOOP_QOS

# rosgraph_msgs/Clock in CDR: the 4-byte encapsulation header, then int32 sec, uint32 nanosec.
CLOCK_CDR = struct.Struct("<4xiI")


class ExcitationDriver(Node):
    """Open-loop pump driver for identification runs.

    Publishes one PumpCommand per received /evie/state sample, the scenario's voltage for that
    sample's step, so the simulator's lockstep mode advances exactly one step per sample.
    """

    def __init__(self, voltages: np.ndarray, rate_hz: float, **kwargs: Any) -> None:
        super().__init__("evie_excitation", **kwargs)
        self._volts = np.asarray(voltages, dtype=float)
        self._rate = float(rate_hz)
        self._pub = self.create_publisher(PumpCommand, PUMP_CMD, CONTROL_QOS)
        self.create_subscription(VerticalState, STATE, self._on_state, CONTROL_QOS)

    def _on_state(self, msg: VerticalState) -> None:
        k = min(round(stamp_ns(msg.header.stamp) * 1e-9 * self._rate), len(self._volts) - 1)
        self._pub.publish(command_message(float(self._volts[k]), msg.header.stamp, math.nan))


class Director(Node):
    """Plays the scenario's events and says when the run is over.

    Pushes and buoyancy changes go to the simulator before it starts, each with its exact
    start time (ApplyForce ``start_time``; a buoyancy change is a persistent force step of
    ``-delta`` N), so that they act at the same instants in every run, whatever the
    machine's speed. Setpoint changes are applied when /clock (the simulator drives it)
    passes their time, as a parameter set on the controller.
    """

    def __init__(self, scenario: Scenario, controller: Node | None = None,
                 progress: bool = True, **kwargs: Any) -> None:
        super().__init__("evie_director", **kwargs)
        self.scenario = scenario
        self.sim_time = 0.0
        self.steps = 0
        self.done = False
        self.failures: list[str] = []
        self._controller = controller
        self._progress = progress
        self._last_print = 0.0
        self._events = [(sp.time, sp.height) for sp in scenario.setpoints[1:]]
        self._force = self.create_client(ApplyForce, APPLY_FORCE)
        self._param_client = None
        if controller is None and scenario.controller_mode != "excitation":
            from rcl_interfaces.srv import SetParameters

            self._param_client = self.create_client(SetParameters,
                                                    f"{CONTROLLER}/set_parameters")
        # Raw: the director reads two integers of every /clock message; taking it as CDR
        # spares building a message object each step. Its robot's clock: /clock, or /NS/clock
        # under a namespace (another robot's simulator may drive the global one).
        self.create_subscription(Clock, ROBOT_CLOCK, self._on_clock, 10, raw=True)

    def schedule_forces(self, executor: Any, children: dict[str, subprocess.Popen],
                        timeout: float = 15.0) -> None:
        """Send every push and buoyancy change to the simulator (before it starts).

        Raises
        ------
        StackError
            The service did not come up, or the simulator refused a request.
        """
        s = self.scenario
        requests = [ApplyForce.Request(force=p.force, duration=p.duration,
                                       start_time=p.time) for p in s.pushes]
        requests += [ApplyForce.Request(force=-b.delta, start_time=b.time, persistent=True)
                     for b in s.buoyancy_changes]
        if not requests:
            return
        deadline = time.monotonic() + timeout
        wait_for_service(executor, self._force, children, deadline, timeout)
        for request in requests:
            future = self._force.call_async(request)
            while not future.done():
                check_children(children, "at start")
                if time.monotonic() > deadline:
                    raise StackError(f"{SIM}: no answer from {self._force.srv_name}")
                executor.spin_once(timeout_sec=0.02)
            if not future.result().accepted:
                raise StackError(f"{SIM} refused the force at t = {request.start_time:g} s: "
                                 f"{future.result().message}")

    def _on_clock(self, data: bytes) -> None:
        if len(data) < CLOCK_CDR.size:
            return
        sec, nanosec = CLOCK_CDR.unpack_from(data)
        self.sim_time = sec + nanosec * 1e-9
        self.steps += 1
        while self._events and self._events[0][0] <= self.sim_time + 1e-9:
            self._set_setpoint(self._events.pop(0)[1])
        if self.sim_time >= self.scenario.duration - 1e-9:
            self.done = True
        if self._progress:
            now = time.monotonic()
            if now - self._last_print >= 1.0 or self.done:
                self._last_print = now
                pct = 100.0 * min(self.sim_time / self.scenario.duration, 1.0)
                print(f"\r[{self.scenario.name}] sim t = {self.sim_time:7.2f} / "
                      f"{self.scenario.duration:.2f} s ({pct:5.1f} %)", end="",
                      file=sys.stderr, flush=True)

    def _set_setpoint(self, height: float) -> None:
        param = Parameter("height_setpoint", Parameter.Type.DOUBLE, height)
        if self._controller is not None:
            result = self._controller.set_parameters([param])[0]
            if not result.successful:
                self.failures.append(f"setpoint {height} m refused: {result.reason}")
        elif self._param_client is not None and self._param_client.service_is_ready():
            from rcl_interfaces.srv import SetParameters

            self._param_client.call_async(
                SetParameters.Request(parameters=[param.to_parameter_msg()]))
        else:
            self.failures.append(f"controller parameters unavailable at t = {self.sim_time:.3f}")
