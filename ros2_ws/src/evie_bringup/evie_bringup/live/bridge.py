"""The live bridge: ROS topics as Foxglove WebSocket channels, raw CDR with its ros2msg schema.

What foxglove_bridge does (C++, not on PyPI), with the Foxglove SDK's server (foxglove-sdk):
each wanted topic is advertised, once it has a publisher, as a channel of encoding ``cdr``
whose schema (encoding ``ros2msg``) is the concatenated .msg text the bag writer puts in MCAP
(``evie_bag.schema.message_definition``), so Foxglove decodes the project's own messages
unchanged. A topic is subscribed to (raw: the CDR bytes as received, never decoded) only
while at least one client subscribes to its channel: a topic nobody watches costs nothing.
Clients of either subprotocol name, ``foxglove.sdk.v1`` and ``foxglove.websocket.v1``, are
served on the one port (``evie_bringup.live.front`` says how and why).

Messages are forwarded in batches, every ``flush_period`` (40 ms: 25 updates a second, a
video frame rate, for a view that plots the last seconds). The subscriptions live on a second
node that no executor spins, so a message waits in its DDS queue (keep-last ``LIVE_DEPTH``)
instead of waking the executor, and a flush takes all that waits and hands it to the server
back to back, so the server's sending thread and the front behind it wake about once a
batch instead of once a message. Those wake-ups, not the bytes, are most of what a message
costs: with one client showing the layout, the stack (the bridge a node of it) took 1.16x
its CPU without ``--live`` with batches every 20 ms and 1.03x every 40 ms in one run of
benchmarks/bench_live.py (docs/live.md). Each message keeps its own log time: its reception
time as DDS stamped it.

The server runs its own threads; its subscribe and unsubscribe callbacks only queue the event
and reset a stopped one-shot timer (the EventsExecutor, which keeps up with 1 kHz topics, has
no guard conditions), so every ROS subscription is created and destroyed on the executor's
thread, within ``WAKE_DELAY`` of the client's request. A client that does not read gets its
oldest messages dropped by the server (``message_backlog_size`` per client), never the
publisher blocked.
"""

from __future__ import annotations

import errno
import queue
import time
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import Any

import foxglove
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter

from evie_bag import UnknownMessageTypeError
from evie_bag.schema import message_definition, schema_name
from evie_bringup.bag_tools.ros_types import bag_qos, message_class, subscription_qos
from evie_bringup.errors import LiveError
from evie_bringup.live.demand import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_TOPICS, Demand
from evie_bringup.live.front import SubprotocolFront
from evie_ros_common import diagnostics

__all__ = ["FLUSH_PERIOD", "LIVE_DEPTH", "LiveBridge", "WAKE_DELAY"]

#: Keep-last depth of the bridge's subscriptions: what may wait between two flushes (a 1 kHz
#: topic queues 40 in ``FLUSH_PERIOD``), with slack for a busy executor; a topic faster than
#: 2.5 kHz loses messages to the viewer (never to anyone else).
LIVE_DEPTH = 100
#: [s] How often the waiting messages go to the server (module docstring).
FLUSH_PERIOD = 0.04
#: [s] How soon after a client's subscribe or unsubscribe the ROS subscription follows.
WAKE_DELAY = 0.005


class _Listener:
    """The server's listener (``foxglove.websocket.ServerListener``): queues each event and
    wakes the executor; it runs on the server's threads, so it touches nothing else."""

    def __init__(self, events: queue.SimpleQueue, wake: Callable[[], None]) -> None:
        self._events = events
        self._wake = wake

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._events.put((True, channel.topic, client.id))
        self._wake()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._events.put((False, channel.topic, client.id))
        self._wake()


def _serve(host: str, port: int, listener: _Listener,
           context: foxglove.Context) -> tuple[Any, SubprotocolFront]:
    """The SDK's server on a free loopback port behind a front on ``host:port``; bind
    failures as one-line LiveErrors."""
    server = foxglove.start_server(name="evie_live", host="127.0.0.1", port=0,
                                   server_listener=listener, context=context)
    try:
        return server, SubprotocolFront(host, port, server.port)
    except OSError as err:
        server.stop()
        if err.errno == errno.EADDRINUSE:
            raise LiveError(f"port {port} on {host} is taken (another bridge or "
                            f"foxglove_bridge?); choose another with --port") from None
        raise LiveError(f"cannot listen on {host}:{port}: {err.strerror or err}") from None


class _Tap:
    """One watched topic: its subscription and where its messages go."""

    __slots__ = ("cls", "log", "subscription", "take")

    def __init__(self, subscription: Any, cls: type, log: Callable[..., None]) -> None:
        self.subscription = subscription
        self.take = subscription.handle.take_message  # (CDR bytes, message info) or None
        self.cls = cls
        self.log = log


def _never(_: bytes) -> None:
    """The taps' callback, which nothing calls: no executor spins their node."""


class LiveBridge(Node):
    """Serves ``topics`` to Foxglove clients on ``ws://host:port`` (node ``evie_live``; its
    subscriptions are on node ``evie_live_taps``, which nothing spins).

    Parameters
    ----------
    topics : sequence of str
        Topics to advertise; relative names resolve in the node's namespace. Default: the
        stack's (``DEFAULT_TOPICS``).
    host : str
        Interface to listen on; loopback unless another is named.
    port : int
        TCP port; 0 takes a free one (``self.port`` says which).
    discovery_period : float
        [s] how often the graph is polled for wanted topics not advertised yet.
    flush_period : float
        [s] how often the messages received since the last flush go to the clients.

    Raises
    ------
    LiveError
        If the port is taken, the address cannot be bound or a topic name is invalid.
    """

    def __init__(self, topics: Sequence[str] = DEFAULT_TOPICS, *, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, discovery_period: float = 0.5,
                 flush_period: float = FLUSH_PERIOD, node_name: str = "evie_live",
                 **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.wanted = self._resolve(topics)
        self.skipped: dict[str, str] = {}  # topic -> why it is not advertised
        self.forwarded: dict[str, int] = {}  # messages sent to the server, per topic
        self._fg_context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._classes: dict[str, type] = {}
        self._taps: dict[str, _Tap] = {}
        # Never added to an executor: its subscriptions only queue (module docstring).
        self._tap_node = Node(f"{node_name}_taps", namespace=self.get_namespace(),
                              context=self.context, start_parameter_services=False,
                              enable_rosout=False, parameter_overrides=[
                                  Parameter("start_type_description_service", value=False)])
        self._demand = Demand()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._waker = self.create_timer(WAKE_DELAY, self._apply_events, autostart=False)
        self._flusher = self.create_timer(flush_period, self.flush, autostart=False)
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        try:
            self._server, self._front = _serve(host, port, _Listener(self._events, self._wake),
                                               self._fg_context)
        except LiveError:
            self._server = None
            self.destroy_node()
            raise
        self.host, self.port = host, self._front.port
        self._discovery = self.create_timer(discovery_period, self.discover)
        self.create_timer(1.0, self._publish_diagnostics)
        self.discover()

    def _resolve(self, topics: Sequence[str]) -> list[str]:
        resolved = []
        for topic in topics:
            try:
                resolved.append(self.resolve_topic_name(topic))
            except Exception as err:  # noqa: BLE001 - rclpy raises its own validation types
                super().destroy_node()
                reason = str(err).split(", at ")[0]  # rcl appends its source file
                raise LiveError(f"invalid topic name {topic!r}: {reason}") from None
        return resolved

    def _wake(self) -> None:
        try:
            self._waker.reset()
        except Exception:  # noqa: BLE001 - an event racing destroy_node(): nothing to wake
            pass

    # -- channels --------------------------------------------------------------------------

    def discover(self) -> None:
        """Advertise the wanted topics that have appeared since the last poll."""
        types = dict(self.get_topic_names_and_types())
        for topic in self.wanted:
            if topic in self._channels or topic in self.skipped or topic not in types:
                continue
            if len(types[topic]) != 1:
                self._skip(topic, f"has {len(types[topic])} types ({', '.join(types[topic])})")
                continue
            self._advertise(topic, types[topic][0])
        if len(self._channels) + len(self.skipped) == len(self.wanted):
            self._discovery.cancel()  # every topic is served: no more graph polling

    def _skip(self, topic: str, why: str) -> None:
        self.skipped[topic] = why
        self.get_logger().warning(f"not serving {topic}: {why}")

    def _advertise(self, topic: str, type_name: str) -> None:
        try:
            self._classes[topic] = message_class(type_name)
            schema = foxglove.Schema(name=schema_name(type_name), encoding="ros2msg",
                                     data=message_definition(type_name).encode())
        except UnknownMessageTypeError as err:
            self._skip(topic, str(err))
            return
        self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr",
                                                 context=self._fg_context)
        self.forwarded[topic] = 0

    @property
    def advertised(self) -> list[str]:
        """The topics served as channels."""
        return list(self._channels)

    @property
    def subscribed(self) -> list[str]:
        """The topics with a ROS subscription now (those a client watches)."""
        return list(self._taps)

    # -- subscriptions ---------------------------------------------------------------------

    def _apply_events(self) -> None:
        """Subscribe and unsubscribe as the clients did (on the executor's thread)."""
        self._waker.cancel()  # before draining: an event queued meanwhile resets it again
        while True:
            try:
                subscribe, topic, client = self._events.get_nowait()
            except queue.Empty:
                break
            if topic not in self._channels:
                continue
            if subscribe and self._demand.subscribe(topic, client):
                self._subscribe(topic)
            elif not subscribe and self._demand.unsubscribe(topic, client):
                self.flush()  # what it received still goes to the clients that remain
                self._tap_node.destroy_subscription(self._taps.pop(topic).subscription)
        if self._taps and self._flusher.is_canceled():
            self._flusher.reset()
        elif not self._taps:
            self._flusher.cancel()  # nothing watched: no wake-ups at all

    def _subscribe(self, topic: str) -> None:
        # The recorder's rule: reliable only if every publisher offers it, so all match.
        offered = [bag_qos(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
        qos = subscription_qos(offered)
        qos.depth = LIVE_DEPTH
        cls = self._classes[topic]
        # The callback never runs (nothing spins the node): flush() takes the messages.
        subscription = self._tap_node.create_subscription(cls, topic, _never, qos, raw=True)
        self._taps[topic] = _Tap(subscription, cls, self._channels[topic].base.log)

    def flush(self) -> None:
        """Send every message received since the last flush to the server, in the order they
        were received, each with its log time: its DDS reception time [ns] on the node's
        clock.

        All are taken first and then handed over back to back: the server's sending thread,
        woken by the first, finds most of the others already queued and sends them in the
        same wake-up, where taking and handing over in turn woke it (and the front's thread
        behind it) once a message.
        """
        batch = []
        for topic, tap in self._taps.items():
            take, cls, log = tap.take, tap.cls, tap.log
            before = len(batch)
            while (taken := take(cls, True)) is not None:
                data, info = taken
                batch.append((info["received_timestamp"], data, log))
            self.forwarded[topic] += len(batch) - before
        batch.sort(key=itemgetter(0))  # by reception time
        offset = self._clock_offset()
        for received, data, log in batch:
            log(data, received + offset, None)  # the bytes as they are

    def _clock_offset(self) -> int:
        """[ns] The node's clock minus the system clock DDS stamps receptions with: 0 without
        sim time, else the sim clock's lead now (a message's sim time of reception, to within
        how far the sim runs faster than real time over one flush period)."""
        if not self._use_sim_time:
            return 0
        return self.get_clock().now().nanoseconds - time.time_ns()

    @property
    def _use_sim_time(self) -> bool:
        return bool(self.get_parameter("use_sim_time").value)

    # -- health and closing ----------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        level = diagnostics.WARN if self.skipped else diagnostics.OK
        values = {"url": f"ws://{self.host}:{self.port}", "watched": len(self._taps)}
        values.update({f"clients {t}": self._demand.clients(t) for t in self._channels})
        values.update({f"forwarded {t}": n for t, n in self.forwarded.items()})
        values.update({f"skipped {t}": why for t, why in self.skipped.items()})
        self._diagnostics.publish(diagnostics.diagnostic_array(
            f"{self.get_name()}: foxglove bridge", f"ws://{self.host}:{self.port}", level,
            f"{len(self._channels)} channels, {len(self._taps)} watched", values,
            self.get_clock().now().to_msg()))

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels (idempotent)."""
        if self._server is not None:
            self._front.close()
            self._server.stop()
            self._server = None
            for channel in self._channels.values():
                channel.close()

    def destroy_node(self) -> None:
        """Stop the server, then destroy both nodes."""
        if getattr(self, "_server", None) is not None:
            self.close()
        self._tap_node.destroy_node()
        super().destroy_node()
