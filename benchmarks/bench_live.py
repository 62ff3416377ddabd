"""Benchmark of `live`, the Foxglove bridge: its CPU and added latency against the recorder's,
and what it adds to the stack's CPU.

What runs (a fresh ROS_DOMAIN_ID, discovery on this host, every process on the venv's
interpreter):

1. Traffic alone. A publisher process sends /evie/state-like traffic (VerticalState, the
   loop QoS, stamped with the system clock at publishing) at 100 Hz and at 1 kHz. At each
   rate, one after the other on the same traffic: the bridge (``live --topics /evie/state``)
   with one client subscribed (the protocol client in benchmarks/foxglove_client.py, in this
   process), the bridge with no client, and the recorder (``record /evie/state``, the
   reference: the other tool that takes every message raw). CPU is utime + stime of the
   tool's process over ``--seconds`` (from /proc), in % of one core. Latency: the client's
   receive time minus the message's header stamp, for the bridge; the bag's log time (the
   recorder's receive time) minus the stamp, for the recorder: that is DDS's own delivery,
   so the bridge's *added* latency is the difference of the two medians (most of it the wait
   for the next batch: the bridge forwards every ``FLUSH_PERIOD``, 40 ms).
2. The stack. ``stack SCENARIO --live PORT`` in realtime at 100 Hz (sim, observer, LQR
   controller, recorder and, with ``--live``, the bridge, all in one process): with one
   client subscribed to what the shipped layout shows (/evie/state, /evie/truth,
   /evie/estimate, /evie/pump_cmd, /diagnostics), and with no client, each run at the same
   time as a stack without ``--live`` (on its own domain): this machine is shared and never
   idle, and two runs of one way one after the other differ by more than the bridge costs.
   CPU is utime + stime of each stack's process tree over the same ``--seconds`` of wall
   time (from 2 s of sim time on, read off /clock by a probe node in this process), in % of
   one core and per simulated second (the work per unit of the loop's progress, which a
   stack that falls behind real time under load does not inflate). Target (issue 36): with
   one client, <= 1.2x the stack without ``--live`` (CPU per simulated second; the median of
   the ``--rounds`` pairs' ratios, as a round in which the machine's other work hits one
   stack of a pair harder than the other moves a mean by more than the bridge costs; the
   mean is printed beside it).

Run: python benchmarks/bench_live.py [--seconds 8] [--rounds 2]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from foxglove_client import Client  # noqa: E402
from stack_probe import cpu_snapshot, descendants  # noqa: E402

BIN = None  # the evie_bringup executables, set in main()
_TICKS = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ticks(pids: list[int]) -> int:
    return sum(p["ticks"] for p in cpu_snapshot(pids)["procs"].values())


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


# ------------------------------------------------------------------------ the publisher
def _publish(rate: float) -> int:
    """The traffic: VerticalState at ``rate`` Hz, stamped with the system clock, until killed."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    from evie_msgs.msg import VerticalState
    from evie_ros_common.node import LOOP_QOS

    rclpy.init()
    node = Node("bench_live_source")
    pub = node.create_publisher(VerticalState, "/evie/state", LOOP_QOS)
    msg = VerticalState(height=0.003, velocity=0.0)

    def tick() -> None:
        now = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.height = 0.003 + 1e-4 * np.sin(now * 1e-9)
        pub.publish(msg)

    node.create_timer(1.0 / rate, tick)
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    return 0


# ------------------------------------------------------------------------ 1. traffic alone
async def _bridge_run(rate: float, seconds: float, watch: bool) -> dict:
    port = _free_port()
    proc = _start([str(BIN / "live"), "--port", str(port), "--topics", "/evie/state"])
    try:
        client = await Client.open(port)
        await client.until_advertised(["/evie/state"])
        if watch:
            await client.subscribe(1, "/evie/state")
            await client.until_frames(1)
        await client.read(1.0)  # warm-up
        n0, c0, t0 = len(client.frames), _cpu_ticks([proc.pid]), time.monotonic()
        await client.read(seconds)
        c1, t1 = _cpu_ticks([proc.pid]), time.monotonic()
        frames = client.frames[n0:]
        await client.ws.close()
    finally:
        _stop(proc)
    lat = [(recv - _stamp_ns(cdr)) * 1e-6 for _, _, cdr, recv in frames]
    return {"cpu": 100.0 * (c1 - c0) / _TICKS / (t1 - t0), "n": len(frames),
            "rate": len(frames) / (t1 - t0), **_percentiles(lat)}


def _recorder_run(rate: float, seconds: float, tmp: Path) -> dict:
    from evie_bag import BagReader

    bag = tmp / f"rec_{rate:.0f}.mcap"
    proc = _start([str(BIN / "record"), "-o", str(bag), "--overwrite", "--quiet",
                   "/evie/state"])
    time.sleep(4.0)  # start-up and discovery, then the 1 s warm-up
    c0, t0, w0 = _cpu_ticks([proc.pid]), time.monotonic(), time.time_ns()
    time.sleep(seconds)
    c1, t1, w1 = _cpu_ticks([proc.pid]), time.monotonic(), time.time_ns()
    _stop(proc)
    lat = []
    with BagReader(bag) as reader:
        for raw in reader.messages(topics=["/evie/state"]):
            if w0 <= raw.log_time_ns < w1:
                lat.append((raw.log_time_ns - _stamp_ns(raw.data)) * 1e-6)
    return {"cpu": 100.0 * (c1 - c0) / _TICKS / (t1 - t0), "n": len(lat),
            "rate": len(lat) / (t1 - t0), **_percentiles(lat)}


def _stamp_ns(cdr: bytes) -> int:
    sec, nanosec = np.frombuffer(cdr, dtype="<i4", count=2, offset=4)
    return int(sec) * 1_000_000_000 + int(np.uint32(nanosec))


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"median": float("nan"), "p99": float("nan")}
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99))}


def bench_traffic(rates: list[float], seconds: float) -> None:
    print("\n1. /evie/state-like traffic, one tool at a time on the same publisher")
    print(f"{'rate':>6}  {'tool':<22} {'CPU %core':>9} {'msgs/s':>7} {'lat med':>8} "
          f"{'p99 [ms]':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for rate in rates:
            source = _start([__file__, "--publish", str(rate)])
            try:
                time.sleep(3.0)
                rows = {"bridge, 1 client": asyncio.run(_bridge_run(rate, seconds, True)),
                        "bridge, no client": asyncio.run(_bridge_run(rate, seconds, False)),
                        "recorder (reference)": _recorder_run(rate, seconds, Path(tmp))}
            finally:
                _stop(source)
            for name, r in rows.items():
                print(f"{rate:6.0f}  {name:<22} {r['cpu']:9.1f} {r['rate']:7.0f} "
                      f"{r['median']:8.3f} {r['p99']:8.3f}")
            b, rec = rows["bridge, 1 client"], rows["recorder (reference)"]
            print(f"{'':6}  bridge / recorder: CPU {b['cpu'] / rec['cpu']:.2f}x; added latency "
                  f"(bridge's client minus the recorder's DDS delivery) median "
                  f"{b['median'] - rec['median']:.3f} ms, p99 {b['p99'] - rec['p99']:.3f} ms")


# ------------------------------------------------------------------------ 2. the stack
SCENARIO = """
name: bench_live
duration: {duration}
mode: realtime
rate_hz: 100.0
process: single
seed: 5
controller_mode: lqr
sim: {{net_weight: 0.315, initial_height: 0.003}}
observer: {{external_force_topic: evie/truth}}
setpoints: [{{time: 0.0, height: 0.003}}]
"""


def layout_topics() -> list[str]:
    """The topics the shipped Foxglove layout shows: what a client showing it subscribes to."""
    import json

    from ament_index_python.packages import get_package_share_directory

    path = Path(get_package_share_directory("evie_bringup")) / "layouts" / "evie_live.json"
    config = json.loads(path.read_text())["configById"].values()
    topics = {p["value"].split(".")[0] for c in config for p in c.get("paths", [])}
    return sorted(topics | {c["topicToRender"] for c in config if "topicToRender" in c})


class _SimClock:
    """A probe node on the run's domain: the latest /clock [s] (sim time)."""

    def __init__(self, domain: int, name: str = "bench_live_clock") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock

        self.t = -1.0
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node(name, context=self.context)
        self.node.create_subscription(Clock, "/clock", self._on, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on(self, msg) -> None:
        self.t = msg.clock.sec + msg.clock.nanosec * 1e-9

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


BASE, IDLE, WATCHED = "without --live", "--live, no client", "--live, 1 client"


async def _stack_pair(way: str, seconds: float, tmp: Path,
                      domains: list[int]) -> tuple[tuple, tuple]:
    """The stack without ``--live`` and the stack ``way`` at the same time, each on its own
    domain, so that the machine's load (shared, never idle) weighs on both alike: for each,
    (CPU of its process tree [% of one core], CPU per simulated second [ms/s]) over the same
    ``seconds`` of wall time, from sim t = 2 s of the slower."""
    scenario = tmp / "bench_live.yaml"
    scenario.write_text(SCENARIO.format(duration=seconds + 8.0))
    port = _free_port()
    clocks = [_SimClock(d, f"bench_live_clock_{k}") for k, d in enumerate(domains)]
    procs = []
    for k, domain in enumerate(domains):
        args = [str(BIN / "stack"), str(scenario), "-o", str(tmp / str(k)),
                "--domain-id", str(domain)]
        procs.append(_start(args + (["--live", str(port)] if k else [])))
    client = None
    try:
        if way == WATCHED:
            client = await Client.open(port)
            topics = layout_topics()
            await client.until_advertised(topics)
            for i, topic in enumerate(topics):
                await client.subscribe(i + 1, topic)
        wait = client.read if client else asyncio.sleep
        while min(c.t for c in clocks) < 2.0:
            await wait(0.05)
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("a stack exited before the measurement")
        trees = [descendants(p.pid, set()) for p in procs]
        c0, s0, t0 = [_cpu_ticks(t) for t in trees], [c.t for c in clocks], time.monotonic()
        await wait(seconds)
        c1, s1, t1 = [_cpu_ticks(t) for t in trees], [c.t for c in clocks], time.monotonic()
        if client is not None:
            await client.ws.close()
    finally:
        for p in procs:
            p.wait(timeout=60)
        for c in clocks:
            c.close()
    figures = []
    for k in range(2):
        cpu_s = (c1[k] - c0[k]) / _TICKS
        figures.append((100.0 * cpu_s / (t1 - t0), 1000.0 * cpu_s / (s1[k] - s0[k])))
    return figures[0], figures[1]


def bench_stack(seconds: float, rounds: int) -> None:
    from evie_ros_common.processes import reserve_domain

    runs: dict[str, list[tuple[tuple, tuple]]] = {IDLE: [], WATCHED: []}
    with tempfile.TemporaryDirectory() as tmp, reserve_domain() as d0, reserve_domain() as d1:
        for _ in range(rounds):
            for way in (WATCHED, IDLE):
                runs[way].append(asyncio.run(_stack_pair(way, seconds, Path(tmp), [d0, d1])))
    print("\n2. the stack at 100 Hz realtime (one process, the bridge a node of it), each way "
          "at the same time as one without --live")
    for way in (WATCHED, IDLE):
        pairs = runs[way]
        ratios = [w[1] / b[1] for b, w in pairs]
        for name, k in ((BASE, 0), (way, 1)):
            core = statistics.mean(p[k][0] for p in pairs)
            per_sim = statistics.mean(p[k][1] for p in pairs)
            print(f"  {name:<20} {core:5.1f} % of a core, {per_sim:5.0f} ms CPU per "
                  f"simulated s (rounds: {', '.join(f'{p[k][1]:.0f}' for p in pairs)})")
        print(f"  {way} / {BASE}: median {statistics.median(ratios):.2f}x, mean "
              f"{statistics.mean(ratios):.2f}x (rounds: {', '.join(f'{r:.2f}' for r in ratios)})")
    ratio = statistics.median(w[1] / b[1] for b, w in runs[WATCHED])
    print(f"  with one client showing the layout: {ratio:.2f}x the stack without --live, the "
          f"median of the pairs (target <= 1.2x: {'PASS' if ratio <= 1.2 else 'MISS'})")


def main() -> int:
    global BIN
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="measurement per figure")
    parser.add_argument("--rounds", type=int, default=2, help="stack runs per way")
    parser.add_argument("--only", choices=("traffic", "stack"), help="one part only")
    parser.add_argument("--publish", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        return _publish(args.publish)
    from ament_index_python.packages import get_package_prefix

    from evie_ros_common.processes import reserve_domain

    BIN = Path(get_package_prefix("evie_bringup")) / "lib" / "evie_bringup"
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if args.only != "stack":
        with reserve_domain() as domain:
            os.environ["ROS_DOMAIN_ID"] = str(domain)
            bench_traffic([100.0, 1000.0], args.seconds)
    if args.only != "traffic":
        bench_stack(args.seconds, args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
