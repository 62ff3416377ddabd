"""`live`, the Foxglove bridge: a real stack (``stack --live PORT``, real nodes and a real
server in its child process) watched by a client of the Foxglove WebSocket protocol on
``websockets`` (benchmarks/foxglove_client.py, which says why its subprotocol is
``foxglove.sdk.v1``)."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
from ament_index_python.packages import get_package_prefix
from foxglove_client import SUBPROTOCOL, Client  # benchmarks/, shared with bench_live.py
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from websockets.asyncio.client import connect

from evie_bag import BagReader
from evie_bag.schema import message_definition
from evie_msgs.msg import GroundEffectEstimate, VerticalState
from evie_ros_common.node import LOOP_QOS
from evie_ros_common.stamps import stamp_ns

STACK_TYPES = {
    "/evie/state": "evie_msgs/msg/VerticalState",
    "/evie/truth": "evie_msgs/msg/SimTruth",
    "/evie/estimate": "evie_msgs/msg/GroundEffectEstimate",
    "/evie/pump_cmd": "evie_msgs/msg/PumpCommand",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
BIN = Path(get_package_prefix("evie_bringup")) / "lib" / "evie_bringup"

SCENARIO = """
name: live
duration: {duration}
mode: realtime
rate_hz: 100.0
process: single
seed: 3
controller_mode: lqr
sim: {{net_weight: 0.315, initial_height: 0.003}}
observer: {{external_force_topic: evie/truth}}
setpoints: [{{time: 0.0, height: 0.003}}]
pushes: [{{time: 2.0, force: -3.0, duration: 0.1}}]
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """``stack SCENARIO --live PORT`` as a process on the test's domain."""

    def __init__(self, tmp_path: Path, duration: float, *extra: str) -> None:
        path = tmp_path / "live.yaml"
        path.write_text(SCENARIO.format(duration=duration))
        self.port = _free_port()
        self.bag = tmp_path / "out" / "live.mcap"
        self.proc = subprocess.Popen(
            [sys.executable, str(BIN / "stack"), str(path), "-o", str(tmp_path / "out"),
             "--domain-id", os.environ["ROS_DOMAIN_ID"], "--live", str(self.port), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def wait(self, timeout: float) -> str:
        out, _ = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, out
        return out

    def stop(self, timeout: float) -> str:
        """SIGTERM, the stack's normal stop on request: nodes stopped, bag closed, exit 0."""
        assert self.proc.poll() is None, "the stack ended before it was stopped"
        self.proc.send_signal(signal.SIGTERM)
        return self.wait(timeout)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


class Graph:
    """A plain node on the test's domain: who subscribes to what, and /evie/estimate and
    /evie/state as a plain subscriber hears them (with the wall time of each)."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = Node("live_test_graph", context=self.context)
        self.states: list[int] = []  # wall ns of each /evie/state received
        self.node.create_subscription(VerticalState, "/evie/state",
                                      lambda m: self.states.append(time.monotonic_ns()),
                                      LOOP_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def bridge_subscriptions(self) -> list[str] | None:
        """Topics the bridge node (evie_live) has a subscription on, as this node's graph
        shows them now (None while it has not discovered the bridge)."""
        if "evie_live" not in self.node.get_node_names():
            return None
        return sorted(t for t, _ in self.node.get_subscriber_names_and_types_by_node(
            "evie_live", "/"))

    async def until_subscriptions(self, client: Client, want: list[str],
                                  timeout: float = 10.0) -> list[str] | None:
        """The bridge's subscriptions once they are ``want`` (or after ``timeout``; discovery
        lags the bridge), reading ``client`` meanwhile."""
        deadline = time.monotonic() + timeout
        while (now := self.bridge_subscriptions()) != want and time.monotonic() < deadline:
            await client.read(0.1)
        return now

    def state_rate(self, start_ns: int, end_ns: int) -> float:
        """[Hz] /evie/state samples received between two monotonic times."""
        n = sum(start_ns <= t < end_ns for t in self.states)
        return n / ((end_ns - start_ns) * 1e-9)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _bag_estimates(path: Path) -> dict[int, GroundEffectEstimate]:
    """The run's /evie/estimate messages from its bag, by header stamp [ns]."""
    out = {}
    with BagReader(path) as bag:
        for raw in bag.messages(topics=["/evie/estimate"]):
            msg = deserialize_message(raw.data, GroundEffectEstimate)
            out[stamp_ns(msg.header.stamp)] = msg
    return out


async def _watch_estimates(stack: Stack, graph: Graph) -> dict:
    """Connect, check the channels, watch /evie/estimate for 2 s, then unsubscribe."""
    client = await Client.open(stack.port)
    result = {"subprotocol": client.ws.subprotocol}
    await client.until_advertised(STACK_TYPES)
    result["channels"] = dict(client.channels)
    result["before"] = await graph.until_subscriptions(client, [])
    await client.subscribe(1, "/evie/estimate")
    result["during"] = await graph.until_subscriptions(client, ["/evie/estimate"])
    await client.until_frames(1)  # the simulator starts once the stack is all up
    await client.read(2.0)
    await client.unsubscribe(1)
    result["after"] = await graph.until_subscriptions(client, [])
    await client.read(0.2)  # frames already in flight when the subscription went
    n = len(client.frames)
    await client.read(1.0)
    result["after_unsubscribe"] = len(client.frames) - n
    result["frames"] = client.frames[:n]
    await client.ws.close()
    return result


@pytest.fixture
def graph(ros_domain):
    g = Graph()
    yield g
    g.close()


@pytest.mark.solo
@pytest.mark.slow  # a 14 s realtime stack: alone, it would be a third of make test-fast
def test_a_client_sees_the_channels_and_the_observers_very_estimates(tmp_path, graph):
    stack = Stack(tmp_path, duration=14.0)
    try:
        seen = asyncio.run(_watch_estimates(stack, graph))
        stack.wait(timeout=90)
    finally:
        stack.close()
    with pytest.raises(ConnectionRefusedError):  # the bridge stopped with the stack
        socket.create_connection(("127.0.0.1", stack.port), timeout=5).close()
    assert seen["subprotocol"] == SUBPROTOCOL
    for topic, type_name in STACK_TYPES.items():
        channel = seen["channels"][topic]
        assert (channel["schemaName"], channel["encoding"], channel["schemaEncoding"]) == \
            (type_name, "cdr", "ros2msg")
        assert channel["schema"] == message_definition(type_name)  # what the bag holds
    # lazy: no subscription before a client asks, one while it watches, none after
    assert seen["before"] == []
    assert seen["during"] == ["/evie/estimate"]
    assert seen["after"] == []
    assert seen["after_unsubscribe"] == 0
    frames = seen["frames"]
    assert len(frames) >= 100  # 2 s at 100 Hz, with a generous margin
    assert {f[0] for f in frames} == {1}
    recorded = _bag_estimates(stack.bag)
    for _, log_time, cdr, received in frames:
        msg = deserialize_message(cdr, GroundEffectEstimate)
        same = recorded[stamp_ns(msg.header.stamp)]  # KeyError: a stamp the run never had
        assert (msg.status, msg.height, msg.velocity, msg.ground_force, msg.drag_force) == \
            (same.status, same.height, same.velocity, same.ground_force, same.drag_force)
        assert 0 < received - log_time < 1_000_000_000  # log time = the bridge's receive time
    stamps = [stamp_ns(deserialize_message(f[2], GroundEffectEstimate).header.stamp)
              for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def _tcp_queues(local_port: int, remote_port: int) -> tuple[int, int]:
    """(send queue, receive queue) [bytes] of the IPv4 TCP socket local_port -> remote_port
    (/proc/net/tcp)."""
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            fields = line.split()
            local, remote, queues = fields[1], fields[2], fields[4]
            if (int(local.split(":")[1], 16), int(remote.split(":")[1], 16)) == \
                    (local_port, remote_port):
                tx, rx = queues.split(":")
                return int(tx, 16), int(rx, 16)
    raise AssertionError(f"no TCP socket {local_port} -> {remote_port}")


async def _stuck_client_rates(stack: Stack, graph: Graph) -> dict:
    """The loop's state rate for 3 s with no client, then 3 s with a client subscribed to
    every channel that never reads (its socket fills; the server must drop, not wait): as
    the test's own subscriber receives /evie/state. A watcher that reads stays connected
    throughout, so both windows have the bridge up."""
    watcher = await Client.open(stack.port)
    await watcher.until_advertised(STACK_TYPES)
    deadline = time.monotonic() + 30.0
    while not graph.states and time.monotonic() < deadline:  # until the simulator runs
        await watcher.read(0.1)
    await watcher.read(1.0)
    t0 = time.monotonic_ns()
    await asyncio.sleep(3.0)
    t1 = time.monotonic_ns()
    # a small receive buffer: the kernel holds little for it, the server's backlog the rest
    sock = socket.create_connection(("127.0.0.1", stack.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck = Client(await connect(f"ws://127.0.0.1:{stack.port}", sock=sock, max_queue=1,
                                 subprotocols=[SUBPROTOCOL]))
    await stuck.until_advertised(STACK_TYPES)  # its last read
    for i, topic in enumerate(STACK_TYPES):
        await stuck.subscribe(i + 1, topic)
    await asyncio.sleep(1.0)  # its socket buffers fill
    t2 = time.monotonic_ns()
    await asyncio.sleep(3.0)
    t3 = time.monotonic_ns()
    result = {"without": graph.state_rate(t0, t1), "with": graph.state_rate(t2, t3),
              "watched": await graph.until_subscriptions(watcher, sorted(STACK_TYPES))}
    # the kernel's view of the stuck connection: bytes the server could not send yet
    result["server_unsent"] = _tcp_queues(stack.port, sock.getsockname()[1])[0]
    await stuck.ws.close()
    await watcher.ws.close()
    return result


@pytest.mark.solo
@pytest.mark.slow
def test_a_client_that_never_reads_does_not_slow_the_loop(tmp_path, graph):
    # stopped once both windows are measured (it ran 16 s of sim, half of it after them)
    stack = Stack(tmp_path, duration=120.0)
    try:
        rates = asyncio.run(_stuck_client_rates(stack, graph))
        stack.stop(timeout=90)
    finally:
        stack.close()
    assert rates["watched"] == sorted(STACK_TYPES)  # it was really served every topic
    # and it was really stuck: its socket full, the server's side of it holding unsent bytes
    assert rates["server_unsent"] > 0, rates
    assert rates["without"] > 70.0  # realtime at 100 Hz (a loaded machine skips some ticks)
    assert rates["with"] >= 0.8 * rates["without"], rates


def test_a_taken_port_is_one_line_and_a_non_zero_exit(ros_domain):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        live = subprocess.run([sys.executable, str(BIN / "live"), "--port", str(port)],
                              capture_output=True, text=True, timeout=60)
        stack = subprocess.run([sys.executable, str(BIN / "stack"), "--live", str(port)],
                               capture_output=True, text=True, timeout=60)
    assert live.returncode == 1
    assert live.stderr.strip() == (f"live: error: port {port} on 127.0.0.1 is taken (another "
                                   f"bridge or foxglove_bridge?); choose another with --port")
    assert stack.returncode == 1
    assert stack.stderr.strip().splitlines()[-1].startswith(
        f"stack: error: port {port} on 127.0.0.1 is taken")


def _port_open(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


@pytest.mark.slow
def test_the_bridge_dies_with_a_killed_stack(tmp_path, ros_domain):
    stack = Stack(tmp_path, duration=120.0)
    try:
        deadline = time.monotonic() + 60
        while not _port_open(stack.port) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _port_open(stack.port)
        stack.proc.kill()
        stack.proc.communicate()
        deadline = time.monotonic() + 10
        while _port_open(stack.port) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _port_open(stack.port)
    finally:
        stack.close()


def test_relative_topics_are_served_in_the_bridges_namespace(ros_context, spin_until):
    from rclpy.experimental import EventsExecutor

    from evie_bringup.live.bridge import LiveBridge

    bridge = LiveBridge(port=0, namespace="/lab", context=ros_context)
    source = Node("source", namespace="/lab", context=ros_context)
    source.create_publisher(VerticalState, "evie/state", LOOP_QOS)
    source.create_publisher(VerticalState, "/evie/state", LOOP_QOS)  # another robot's
    executor = EventsExecutor(context=ros_context)
    for node in (bridge, source):
        executor.add_node(node)
    try:
        assert spin_until(executor, lambda: "/lab/evie/state" in bridge.advertised, 10.0)
        assert "/clock" in bridge.wanted and "/evie/state" not in bridge.wanted
        bridge.discover()  # the other robot's /evie/state is on the graph too: not served
        assert "/evie/state" in dict(bridge.get_topic_names_and_types())
        assert "/evie/state" not in bridge.advertised
        assert "/diagnostics" in bridge.advertised  # the bridge's own, global
    finally:
        executor.shutdown()
        bridge.destroy_node()
        source.destroy_node()


def test_a_bad_topic_name_is_one_line(ros_context):
    from evie_bringup.errors import LiveError
    from evie_bringup.live.bridge import LiveBridge

    with pytest.raises(LiveError, match=r"^invalid topic name 'bad name': .*alphanumerics") as e:
        LiveBridge(["bad name"], port=0, context=ros_context)
    assert "\n" not in str(e.value) and ".c:" not in str(e.value)


async def _advertised(port: int, topics: list[str]) -> dict:
    client = await Client.open(port)
    await client.until_advertised(topics)
    await client.ws.close()
    return client.channels


def test_under_a_namespace_the_stack_serves_its_robots_topics(tmp_path, ros_domain):
    stack = Stack(tmp_path, 6.0, "--namespace", "lab")
    want = ["/lab/evie/state", "/lab/evie/estimate", "/lab/evie/pump_cmd", "/lab/clock",
            "/diagnostics"]
    try:
        channels = asyncio.run(_advertised(stack.port, want))
        stack.wait(timeout=90)
    finally:
        stack.close()
    assert set(want) <= set(channels)
    assert not {"/evie/state", "/evie/estimate"} & set(channels)
    assert channels["/lab/evie/estimate"]["schemaName"] == "evie_msgs/msg/GroundEffectEstimate"
