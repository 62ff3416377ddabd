"""Processes for benchmarks/bench_stack.py: the latency probe and the bare relay chain.

``python benchmarks/stack_probe.py probe ...`` subscribes (raw CDR, EventsExecutor) to
/evie/state, /evie/estimate and /evie/pump_cmd and stores, per message, its header stamp and
the system (wall) clock at reception, ``time.time_ns()``. It picks the measurement window
itself, by stamp: from ``warmup`` seconds after the loop closed (the later of the first
estimate and the first pump command: a controller starts with watchdog commands before the
observer is up) to ``seconds`` later (or ``tail`` before the run's end). At the window's
first and last state sample it reads utime + stime of the benchmark's process tree from
/proc (processes and threads); those two samples are left out of the latency figures, since
the /proc reads delay what follows them. SIGTERM (or SIGINT) writes everything to an
``.npz`` file and exits.

``python benchmarks/stack_probe.py relay --role ROLE ...`` is the reference: three rclpy nodes
passing evie_msgs of the stack's sizes, VerticalState -> GroundEffectEstimate ->
PumpCommand, with the stack's QoS (reliable, keep-last 10) and header stamps copied along the
chain. ``--role all`` runs the three in one process (one EventsExecutor), ``source``,
``estimate``, ``command`` one each (an EventsExecutor per process; ``--executor
single_threaded`` for rclpy.spin's SingleThreadedExecutor instead, to compare). The source
ticks on a steady-clock timer at the rate, as the simulator does in realtime mode, stamping
sample k with k / rate, and starts once the whole chain and the probe are matched; it sends
``seconds * rate`` samples and exits.

``python benchmarks/stack_probe.py ring --graph bare|stack --steps N`` is the floor of a
lockstep step, in one process (one EventsExecutor): a ring whose source publishes the next
sample when it receives the command answering the last one, as the lockstep simulator does,
with callbacks that only copy the stamp along. ``bare`` is the relay's three nodes closed
into a ring (state -> estimate -> command -> state). ``stack`` is the stack's graph with the
same do-nothing callbacks: the source publishes /clock, /evie/truth and /evie/state each
step; the observer also subscribes /evie/truth and /evie/pump_cmd and has a sim-time timer at
the step; observer, controller and recorder run on sim time (each its own /clock
subscription, rclpy's TimeSource); a recorder takes the five topics raw (keeping only their
sizes) and a director subscribes /clock. It prints one JSON line: the wall time per step
over the steps after the first tenth.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["cpu_snapshot", "descendants", "main"]

_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time right after the 4-byte CDR header
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _stat_fields(path: str) -> list[str]:
    # comm may hold spaces or parentheses: split after the last ')'
    return Path(path).read_text().rsplit(")", 1)[1].split()


def descendants(root: int, exclude: set[int]) -> list[int]:
    """``root`` and every process below it (by parent pid), minus ``exclude``."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parent[int(entry)] = int(_stat_fields(f"/proc/{entry}/stat")[1])
            except (OSError, IndexError, ValueError):
                continue  # exited meanwhile
    found, frontier = [root], [root]
    while frontier:
        frontier = [p for p, pp in parent.items() if pp in frontier]
        found += frontier
    return [p for p in found if p not in exclude]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def cpu_snapshot(pids: list[int]) -> dict[str, Any]:
    """utime + stime [clock ticks] of each process and of each of its threads, now."""
    out: dict[str, Any] = {"t": time.monotonic(), "procs": {}}
    for pid in pids:
        try:
            f = _stat_fields(f"/proc/{pid}/stat")
            tasks = {}
            for tid in os.listdir(f"/proc/{pid}/task"):
                try:
                    comm = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
                    tf = _stat_fields(f"/proc/{pid}/task/{tid}/stat")
                    tasks[tid] = [comm, int(tf[11]) + int(tf[12])]
                except OSError:
                    continue
        except OSError:
            continue
        out["procs"][str(pid)] = {"ticks": int(f[11]) + int(f[12]), "tasks": tasks,
                                  "cmdline": _cmdline(pid)}
    return out


# --------------------------------------------------------------------------------- probe
def _probe(args: argparse.Namespace) -> int:
    import numpy as np
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, VerticalState

    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("evie_bench_probe")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    warm = int(args.warmup * 1e9)
    length = int(args.seconds * 1e9)
    last = int((args.duration - args.tail) * 1e9)
    rx: dict[str, list[tuple[int, int]]] = {"state": [], "estimate": [], "pump_cmd": []}
    st: dict[str, Any] = {"first_cmd": None, "first_est": None, "closed": None, "end": None,
                          "pids": [], "snap": [], "end_stamp": None, "start_stamp": None}
    me = {os.getpid()}

    def on_state(data: bytes) -> None:
        t = time.time_ns()
        sec, nsec = _STAMP.unpack_from(data, 4)
        s = sec * 1_000_000_000 + nsec
        rx["state"].append((s, t))
        if st["start_stamp"] is None:
            if st["closed"] is not None and s >= st["closed"] + warm:
                st["snap"].append(cpu_snapshot(st["pids"]))
                st["start_stamp"] = s
                st["end"] = min(s + length, last)
        elif st["end_stamp"] is None and s >= st["end"]:
            st["snap"].append(cpu_snapshot(st["pids"]))
            st["end_stamp"] = s

    def loop_closed() -> None:
        if st["closed"] is None and st["first_cmd"] is not None and st["first_est"] is not None:
            st["closed"] = max(st["first_cmd"], st["first_est"])
            # the process tree is complete by now; found once, here, before the window opens
            st["pids"] = descendants(args.root_pid, me)

    def on_estimate(data: bytes) -> None:
        t = time.time_ns()
        sec, nsec = _STAMP.unpack_from(data, 4)
        s = sec * 1_000_000_000 + nsec
        rx["estimate"].append((s, t))
        if st["first_est"] is None:
            st["first_est"] = s
            loop_closed()

    def on_cmd(data: bytes) -> None:
        t = time.time_ns()
        sec, nsec = _STAMP.unpack_from(data, 4)
        s = sec * 1_000_000_000 + nsec
        rx["pump_cmd"].append((s, t))
        if st["first_cmd"] is None:
            st["first_cmd"] = s
            loop_closed()

    node.create_subscription(VerticalState, "/evie/state", on_state, qos, raw=True)
    node.create_subscription(GroundEffectEstimate, "/evie/estimate", on_estimate, qos,
                             raw=True)
    node.create_subscription(PumpCommand, "/evie/pump_cmd", on_cmd, qos, raw=True)
    executor = EventsExecutor()
    executor.add_node(node)
    print("ready", flush=True)
    try:
        while not stop:
            executor.spin_once(timeout_sec=0.1)
    finally:
        if st["start_stamp"] is not None and st["end_stamp"] is None:
            # the run ended before the window did: close it at the last sample
            st["snap"].append(cpu_snapshot(st["pids"]))
            st["end_stamp"] = rx["state"][-1][0]
        meta = {"start_stamp": st["start_stamp"], "end_stamp": st["end_stamp"],
                "closed": st["closed"], "snapshots": st["snap"], "clk_tck": _CLK_TCK}
        np.savez(args.out, meta=json.dumps(meta),
                 **{k: np.array(v, dtype=np.int64).reshape(-1, 2) for k, v in rx.items()})
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# --------------------------------------------------------------------------------- relay
def _relay(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, VerticalState

    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)

    class Source(Node):
        """VerticalState at ``rate`` on a steady timer, stamped k / rate, like the sim."""

        def __init__(self, rate: float, count: int) -> None:
            super().__init__("relay_source")
            self._pub = self.create_publisher(VerticalState, "/evie/state", qos)
            self._period = 1.0 / rate
            self._count, self.k, self.done = count, 0, False
            self._timer = None
            self._wait = self.create_timer(0.05, self._start_when_matched)

        def _start_when_matched(self) -> None:
            # hop 1 and the probe on /evie/state, hop 2 and the probe on /evie/estimate,
            # the probe on /evie/pump_cmd
            if (self.count_subscribers("/evie/state") >= 2
                    and self.count_subscribers("/evie/estimate") >= 2
                    and self.count_subscribers("/evie/pump_cmd") >= 1):
                self._wait.cancel()
                from rclpy.clock import Clock, ClockType

                self._timer = self.create_timer(self._period, self._tick,
                                                clock=Clock(clock_type=ClockType.STEADY_TIME))

        def _tick(self) -> None:
            msg = VerticalState()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(
                round(self.k * self._period * 1e9), 1_000_000_000)
            msg.header.frame_id = "surface"  # as the simulator stamps it (same size)
            msg.height, msg.velocity = 3e-3, 0.0
            msg.height_variance, msg.velocity_variance = 2.5e-9, 4e-6
            self._pub.publish(msg)
            self.k += 1
            if self.k >= self._count:
                self._timer.cancel()
                self.done = True

    class ToEstimate(Node):
        def __init__(self) -> None:
            super().__init__("relay_observer")
            self._pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate", qos)
            self.create_subscription(VerticalState, "/evie/state", self._on, qos)

        def _on(self, msg: VerticalState) -> None:
            out = GroundEffectEstimate()
            out.header.stamp = msg.header.stamp
            out.height, out.velocity = msg.height, msg.velocity
            self._pub.publish(out)

    class ToCommand(Node):
        def __init__(self) -> None:
            super().__init__("relay_controller")
            self._pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", qos)
            self.create_subscription(GroundEffectEstimate, "/evie/estimate", self._on, qos)

        def _on(self, msg: GroundEffectEstimate) -> None:
            out = PumpCommand()
            out.header.stamp = msg.header.stamp
            out.voltage, out.height_setpoint = 12.0, 3e-3
            self._pub.publish(out)

    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[Node] = []
    source = None
    if args.role in ("all", "source"):
        source = Source(args.rate, int(round(args.seconds * args.rate)))
        nodes.append(source)
    if args.role in ("all", "estimate"):
        nodes.append(ToEstimate())
    if args.role in ("all", "command"):
        nodes.append(ToCommand())
    if args.executor == "events":
        executor = EventsExecutor()
    else:  # what rclpy.spin uses (the sim and controller mains); for comparison only
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor()
    for n in nodes:
        executor.add_node(n)
    try:
        while not stop and not (source is not None and source.done):
            executor.spin_once(timeout_sec=0.1)
        drain = time.monotonic() + 0.5  # let the last samples through the chain
        while not stop and time.monotonic() < drain:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------------------------- ring
def _ring(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState

    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    stack = args.graph == "stack"
    sim_time = [Parameter("use_sim_time", value=True)] if stack else []
    dt_ns = 10_000_000

    class Source(Node):
        """Publishes sample k + 1 when the command stamped k arrives (lockstep)."""

        def __init__(self, steps: int) -> None:
            super().__init__("ring_sim")
            self._state = self.create_publisher(VerticalState, "/evie/state", qos)
            if stack:
                self._clock = self.create_publisher(Clock, "/clock", qos)
                self._truth = self.create_publisher(SimTruth, "/evie/truth", qos)
            self.create_subscription(PumpCommand, "/evie/pump_cmd", self._on_cmd, qos)
            self.steps, self.k, self.times = steps, 0, []
            self.done = False

        def publish_sample(self) -> None:
            sec, nsec = divmod(self.k * dt_ns, 1_000_000_000)
            if stack:
                clk = Clock()
                clk.clock.sec, clk.clock.nanosec = sec, nsec
                self._clock.publish(clk)
                truth = SimTruth()
                truth.header.stamp = clk.clock
                truth.header.frame_id = "surface"
                self._truth.publish(truth)
            msg = VerticalState()
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            msg.header.frame_id = "surface"
            msg.height, msg.velocity = 3e-3, 0.0
            self._state.publish(msg)
            self.times.append(time.perf_counter())

        def _on_cmd(self, msg: PumpCommand) -> None:
            if msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec != \
                    self.k * dt_ns:
                return
            self.k += 1
            if self.k > self.steps:
                self.done = True
                return
            self.publish_sample()

    class ToEstimate(Node):
        def __init__(self) -> None:
            super().__init__("ring_observer", parameter_overrides=sim_time)
            self._pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate", qos)
            self.create_subscription(VerticalState, "/evie/state", self._on, qos)
            if stack:
                self.create_subscription(SimTruth, "/evie/truth", lambda _m: None, qos)
                self.create_subscription(PumpCommand, "/evie/pump_cmd", lambda _m: None, qos)
                self.create_timer(dt_ns * 1e-9, lambda: None)  # on sim time

        def _on(self, msg: VerticalState) -> None:
            out = GroundEffectEstimate()
            out.header.stamp = msg.header.stamp
            out.height, out.velocity = msg.height, msg.velocity
            self._pub.publish(out)

    class ToCommand(Node):
        def __init__(self) -> None:
            super().__init__("ring_controller", parameter_overrides=sim_time)
            self._pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", qos)
            self.create_subscription(GroundEffectEstimate, "/evie/estimate", self._on, qos)

        def _on(self, msg: GroundEffectEstimate) -> None:
            out = PumpCommand()
            out.header.stamp = msg.header.stamp
            out.voltage, out.height_setpoint = 12.0, 3e-3
            self._pub.publish(out)

    class Recorder(Node):
        """Raw subscriptions to the five topics; each message's log time read from the
        node clock (sim time), as the recorder does, and its size kept."""

        def __init__(self) -> None:
            super().__init__("ring_recorder", parameter_overrides=sim_time)
            self.kept: list[tuple[int, int]] = []
            clock = self.get_clock()

            def on_message(data: bytes) -> None:
                self.kept.append((clock.now().nanoseconds, len(data)))

            for cls, topic in ((Clock, "/clock"), (SimTruth, "/evie/truth"),
                               (VerticalState, "/evie/state"),
                               (GroundEffectEstimate, "/evie/estimate"),
                               (PumpCommand, "/evie/pump_cmd")):
                self.create_subscription(cls, topic, on_message, qos, raw=True)

    class Director(Node):
        def __init__(self) -> None:
            super().__init__("ring_director")
            self.create_subscription(Clock, "/clock", lambda _m: None, qos)

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    source = Source(args.steps)
    nodes: list[Node] = [source, ToEstimate(), ToCommand()]
    if stack:
        nodes += [Recorder(), Director()]
    executor = EventsExecutor()
    for n in nodes:
        executor.add_node(n)
    try:
        # the ring's readers of /evie/state (observer, + recorder) and --readers more
        need = (2 if stack else 1) + args.readers
        deadline = time.monotonic() + 30.0
        while source.count_subscribers("/evie/state") < need and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        source.publish_sample()
        while not source.done and time.monotonic() < deadline + 600.0:
            executor.spin_once(timeout_sec=1.0)
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    t = source.times
    skip = len(t) // 10
    per_step = (t[-1] - t[skip]) / max(len(t) - 1 - skip, 1)
    print(json.dumps({"graph": args.graph, "steps": len(t) - 1, "per_step_s": per_step}))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command line: ``stack_probe.py probe|relay|ring ...``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe")
    p.add_argument("--out", required=True, help=".npz file written on SIGTERM")
    p.add_argument("--root-pid", type=int, required=True, help="process tree to measure")
    p.add_argument("--duration", type=float, required=True, help="[s] run length (stamps)")
    p.add_argument("--seconds", type=float, required=True, help="[s] window length")
    p.add_argument("--warmup", type=float, default=2.0, help="[s] after the first command")
    p.add_argument("--tail", type=float, default=1.0, help="[s] before the run's end")
    r = sub.add_parser("relay")
    r.add_argument("--role", choices=("all", "source", "estimate", "command"), required=True)
    r.add_argument("--rate", type=float, required=True, help="[Hz]")
    r.add_argument("--seconds", type=float, required=True, help="[s] samples / rate")
    r.add_argument("--executor", choices=("events", "single_threaded"), default="events")
    g = sub.add_parser("ring")
    g.add_argument("--graph", choices=("bare", "stack"), required=True)
    g.add_argument("--steps", type=int, default=3000)
    g.add_argument("--readers", type=int, default=0,
                   help="readers of /evie/state outside this process to wait for (a probe)")
    args = ap.parse_args(argv)
    return {"probe": _probe, "relay": _relay, "ring": _ring}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
