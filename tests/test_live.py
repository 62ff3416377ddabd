"""`live`, the Foxglove bridge: a real stack (``stack --live PORT``, real nodes and a real
server) watched by two clients of the Foxglove WebSocket protocol: one on ``websockets``
(benchmarks/foxglove_client.py) offering ``foxglove.sdk.v1``, and the protocol's reference
client, ``@foxglove/ws-protocol`` from npm on node (tests/live_reference_client.cjs),
offering ``foxglove.websocket.v1``."""

from __future__ import annotations

import asyncio
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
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
from websockets.exceptions import InvalidStatus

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
ROOT = Path(__file__).resolve().parents[1]
#: The reference client's pinned npm packages (package.json, package-lock.json).
NPM_PINS = ROOT / "requirements" / "npm"
REFERENCE_CLIENT = Path(__file__).resolve().parent / "live_reference_client.cjs"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"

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
    """``stack SCENARIO --live PORT`` as a process on the test's domain (its output, stdout
    and stderr, in one)."""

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
        """Topics the bridge (its node evie_live_taps) has a subscription on, as this node's
        graph shows them now (None while it has not discovered the bridge)."""
        if "evie_live_taps" not in self.node.get_node_names():
            return None
        return sorted(t for t, _ in self.node.get_subscriber_names_and_types_by_node(
            "evie_live_taps", "/"))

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
    """Connect, check the channels, watch /evie/estimate for 150 messages, then
    unsubscribe."""
    client = await Client.open(stack.port)
    result = {"subprotocol": client.ws.subprotocol}
    await client.until_advertised(STACK_TYPES)
    result["channels"] = dict(client.channels)
    result["before"] = await graph.until_subscriptions(client, [])
    await client.subscribe(1, "/evie/estimate")
    result["during"] = await graph.until_subscriptions(client, ["/evie/estimate"])
    # 1.5 s at 100 Hz, however far a loaded machine holds the run behind real time
    await client.until_frames(150, timeout=60.0)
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
    assert len(frames) >= 150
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


# -- the protocol's reference client (node, @foxglove/ws-protocol) -------------------------

def _npm_install() -> Path:
    """``node_modules`` of the pinned packages (requirements/npm), installed by ``npm ci``
    into ``.cache/npm/<hash of the pins>`` the first time, then reused: one install per
    version of the pins, shared by the sessions and workers that run at once (a file lock),
    complete or absent (installed beside it, then renamed)."""
    pins = [NPM_PINS / "package.json", NPM_PINS / "package-lock.json"]
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in pins)).hexdigest()[:16]
    cache = ROOT / ".cache" / "npm"
    target = cache / digest
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (target / "node_modules").is_dir():
            return target / "node_modules"
        npm = shutil.which("npm")
        if npm is None:
            pytest.fail("node is installed but npm is not: the reference-client test needs "
                        "npm to install requirements/npm (Debian: apt-get install npm)")
        work = cache / f".{digest}.{os.getpid()}"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        for p in pins:
            shutil.copy(p, work / p.name)
        try:
            done = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"],
                                  cwd=work, capture_output=True, text=True, timeout=600)
        except subprocess.TimeoutExpired:
            shutil.rmtree(work, ignore_errors=True)
            pytest.fail("npm ci of requirements/npm took over 600 s (is the registry reachable?)")
        if done.returncode != 0:
            shutil.rmtree(work, ignore_errors=True)
            pytest.fail(f"npm ci of requirements/npm failed (exit {done.returncode}):\n"
                        f"{done.stderr[-3000:]}")
        work.rename(target)
    return target / "node_modules"


@pytest.fixture(scope="session")
def reference_client() -> tuple[str, dict[str, str]]:
    """(node, environment) to run tests/live_reference_client.cjs; skips where node is
    absent, fails (never skips) where it is present and the pinned packages cannot be had."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node (Node.js >= 20) is not installed: the test with the protocol's "
                    "reference client, @foxglove/ws-protocol, needs it (and npm)")
    version = subprocess.run([node, "--version"], capture_output=True, text=True).stdout
    major = int(version.strip().lstrip("v").split(".")[0] or 0)
    if major < 20:
        pytest.fail(f"node {version.strip()} is too old: @foxglove/rosmsg2-serialization, "
                    "which the reference-client test decodes with, needs Node.js >= 20")
    return node, dict(os.environ, NODE_PATH=str(_npm_install()))


def _json_value(value):
    """A value the reference client printed, as Python compares it: the strings it writes
    for non-finite floats as floats, 64-bit integers (strings) as ints."""
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_value(v) for v in value]
    if value in ("NaN", "Infinity", "-Infinity"):
        return float(value.replace("Infinity", "inf"))
    return value


def _fields(msg) -> dict:
    """A ROS message as nested plain values (the reference client's JSON shape)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: _fields(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    return msg


def _same(a, b) -> bool:
    """Equal, with NaN equal to NaN (the observer's external_force when it has none)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not _port_open(port):
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, f"nothing listens on port {port}"
        time.sleep(0.1)


def test_the_protocols_reference_client_decodes_the_estimates_of_the_run(
        tmp_path, ros_domain, reference_client):
    node, env = reference_client
    want = 150  # 1.5 s at 100 Hz
    # 20 s: under two busy loops the client's start and subscription took more than the 10 s
    # this run once lasted (it closed after 0 of 150 messages)
    stack = Stack(tmp_path, duration=20.0)
    try:
        _wait_for_port(stack.port, stack.proc)
        client = subprocess.run(
            [node, str(REFERENCE_CLIENT), f"ws://127.0.0.1:{stack.port}", "/evie/estimate",
             str(want), "30"], capture_output=True, text=True, env=env, timeout=120)
        stack.wait(timeout=90)
    finally:
        stack.close()
    assert client.returncode == 0, client.stderr
    events = [_json_value(json.loads(line)) for line in client.stdout.splitlines()]
    assert events[0] == {"event": "open", "protocol": LEGACY_SUBPROTOCOL}
    channels = {c["topic"]: c for e in events if e["event"] == "advertise"
                for c in e["channels"]}
    assert {"/evie/state", "/evie/estimate", "/diagnostics"} <= set(channels)
    for topic, channel in channels.items():
        type_name = STACK_TYPES[topic]
        assert (channel["schemaName"], channel["encoding"], channel["schemaEncoding"]) == \
            (type_name, "cdr", "ros2msg")
        assert channel["schema"] == message_definition(type_name)
    messages = [e["message"] for e in events if e["event"] == "message"]
    assert len(messages) == want
    recorded = _bag_estimates(stack.bag)
    stamps = []
    for msg in messages:
        stamp = msg["header"]["stamp"]
        stamps.append(stamp["sec"] * 1_000_000_000 + stamp["nanosec"])
        same = _fields(recorded[stamps[-1]])  # KeyError: a stamp the run never had
        assert _same(msg, same), (msg, same)  # every field, to the last bit
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert {m["status"] for m in messages} <= {0, 1, 2}


async def _handshake(port: int, offered: list[str] | None) -> str | None:
    """The subprotocol the bridge answers a client offering ``offered`` with, once the
    client has its advertisements (raises InvalidStatus when it refuses)."""
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=offered) as ws:
        client = Client(ws)
        await client.until_advertised(["/diagnostics"], timeout=10.0)
        assert client.channels["/diagnostics"]["schemaName"] == \
            "diagnostic_msgs/msg/DiagnosticArray"
        return ws.subprotocol


def test_each_client_is_answered_with_the_name_it_offered_sdk_first(ros_context):
    from evie_bringup.live.bridge import LiveBridge

    bridge = LiveBridge(port=0, context=ros_context)  # its own /diagnostics: one channel
    try:
        deadline = time.monotonic() + 10.0
        while "/diagnostics" not in bridge.advertised and time.monotonic() < deadline:
            bridge.discover()  # nothing spins the bridge here: its graph poll, by hand
        answers = {tuple(o): asyncio.run(_handshake(bridge.port, o)) for o in (
            [SUBPROTOCOL], [LEGACY_SUBPROTOCOL], [LEGACY_SUBPROTOCOL, SUBPROTOCOL],
            [SUBPROTOCOL, LEGACY_SUBPROTOCOL], ["other", LEGACY_SUBPROTOCOL])}
        refused = []
        for offered in (["other"], None):  # the SDK's own refusal, passed through
            with pytest.raises(InvalidStatus) as err:
                asyncio.run(_handshake(bridge.port, offered))
            refused.append(err.value.response.status_code)
    finally:
        bridge.destroy_node()
    assert answers == {
        (SUBPROTOCOL,): SUBPROTOCOL,
        (LEGACY_SUBPROTOCOL,): LEGACY_SUBPROTOCOL,
        (LEGACY_SUBPROTOCOL, SUBPROTOCOL): SUBPROTOCOL,
        (SUBPROTOCOL, LEGACY_SUBPROTOCOL): SUBPROTOCOL,
        ("other", LEGACY_SUBPROTOCOL): LEGACY_SUBPROTOCOL,
    }
    assert refused == [400, 400]
    with pytest.raises(ConnectionRefusedError):  # the front stopped with the bridge
        socket.create_connection(("127.0.0.1", bridge.port), timeout=5).close()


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
    """The loop's state rate, as the test's own subscriber receives /evie/state, for 3 s
    with a watcher that reads /evie/state, then 3 s with, besides it, a client subscribed to
    every channel that never reads (its socket fills; the server must drop, not wait). The
    watcher's frames are read in this process, beside the test's subscriber: one topic of
    them, so that this process keeps up on a loaded machine."""
    watcher = await Client.open(stack.port)
    await watcher.until_advertised(STACK_TYPES)
    await watcher.subscribe(1, "/evie/state")
    deadline = time.monotonic() + 30.0
    while not graph.states and time.monotonic() < deadline:  # until the simulator runs
        await watcher.read(0.1)
    await watcher.read(1.0)
    t0 = time.monotonic_ns()
    await watcher.read(3.0)
    t1 = time.monotonic_ns()
    # a small receive buffer: the kernel holds little for it, the server's backlog the rest
    sock = socket.create_connection(("127.0.0.1", stack.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck = Client(await connect(f"ws://127.0.0.1:{stack.port}", sock=sock, max_queue=1,
                                 subprotocols=[SUBPROTOCOL]))
    await stuck.until_advertised(STACK_TYPES)  # its last read
    for i, topic in enumerate(STACK_TYPES):
        await stuck.subscribe(i + 1, topic)
    await watcher.read(1.0)  # its socket buffers fill
    t2 = time.monotonic_ns()
    n2 = len(watcher.frames)
    await watcher.read(3.0)
    t3 = time.monotonic_ns()
    result = {"without": graph.state_rate(t0, t1), "with": graph.state_rate(t2, t3),
              "watcher_rate": (len(watcher.frames) - n2) / ((t3 - t2) * 1e-9),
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
    # and the watcher beside it was served all along
    assert rates["watcher_rate"] >= 0.8 * rates["with"], rates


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


def test_live_under_a_namespace_writes_that_robots_layout(tmp_path, ros_domain):
    import signal

    layout = tmp_path / "lab.json"
    live = subprocess.Popen([sys.executable, str(BIN / "live"), "--port", "0", "--namespace",
                             "lab", "--layout", str(layout)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not layout.exists() and live.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        live.send_signal(signal.SIGINT)
        out, err = live.communicate(timeout=30)
    finally:
        if live.poll() is None:
            live.kill()
            live.communicate()
    assert live.returncode == 0, err
    assert f"live: layout of /lab in {layout} (Foxglove: Layouts, import from file)" in \
        out.splitlines()
    assert _layout_topics(json.loads(layout.read_text())) == {
        "/lab/evie/state", "/lab/evie/truth", "/lab/evie/estimate", "/lab/evie/pump_cmd",
        "/diagnostics"}
    bad = subprocess.run([sys.executable, str(BIN / "live"), "--namespace", "2lab"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert bad.stderr.startswith("live: error: namespace must be /name") and \
        len(bad.stderr.strip().splitlines()) == 1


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


def _layout_topics(layout: dict) -> set[str]:
    """The robot topics the panels of a Foxglove layout name, and the inputs of its
    user scripts (their outputs, ``/studio_script/...``, are the client's own)."""
    configs = layout["configById"].values()
    shown = ({p["value"].split(".")[0] for c in configs for p in c.get("paths", [])}
             | {c["topicToRender"] for c in configs if "topicToRender" in c})
    scripts = [n["sourceCode"] for n in layout.get("userNodes", {}).values()]
    inputs = {t for code in scripts for t in re.findall(r'inputs = \["([^"]+)"\]', code)}
    assert scripts and inputs, "the layout's band script reads no topic"
    return {t for t in shown if not t.startswith("/studio_script/")} | inputs


def test_under_a_namespace_the_stack_serves_its_robots_topics_and_their_layout(
        tmp_path, ros_domain):
    stack = Stack(tmp_path, 6.0, "--namespace", "lab")
    want = ["/lab/evie/state", "/lab/evie/truth", "/lab/evie/estimate", "/lab/evie/pump_cmd",
            "/lab/clock", "/diagnostics"]
    try:
        channels = asyncio.run(_advertised(stack.port, want))
        out = stack.wait(timeout=90)
    finally:
        stack.close()
    assert set(want) <= set(channels)
    assert not {"/evie/state", "/evie/estimate"} & set(channels)
    assert channels["/lab/evie/estimate"]["schemaName"] == "evie_msgs/msg/GroundEffectEstimate"
    layout = tmp_path / "out" / "evie_live_lab.json"
    assert f"stack: Foxglove layout of this robot: {layout}" in out.splitlines()
    shown = _layout_topics(json.loads(layout.read_text()))
    # every panel shows a topic the bridge serves for this robot: none is left empty
    assert shown == {"/lab/evie/state", "/lab/evie/truth", "/lab/evie/estimate",
                     "/lab/evie/pump_cmd", "/diagnostics"}
    assert shown <= set(channels)
