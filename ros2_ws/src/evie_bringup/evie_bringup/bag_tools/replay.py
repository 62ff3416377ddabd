"""`ros2 run evie_bringup replay`: publish a bag's raw CDR messages with their recorded timing.

Usage::

    ros2 run evie_bringup replay FILE.mcap [--rate R] [--topics T ...] [--clock [HZ]]
        [--start S] [--loop] [--remap OLD:=NEW ...] [--delay S] [--quiet]

Messages go out in log-time order, each at ``(log_time - first_log_time) / rate`` after the
start (``--rate 0``: as fast as possible). ``--clock`` publishes /clock with the bag's time
(at HZ wall ticks, default 100, and before every message that moves it by a tick), so nodes
with ``use_sim_time`` follow the bag; a recorded /clock topic is then not replayed, so that
there is one clock. A truncated or damaged bag plays what is recoverable and says how much.

Typical use: replay ``/evie/state`` and ``/evie/pump_cmd`` into a fresh observer with another
model, and record its estimates to a new bag.

A bag of a robot under a namespace (``stack --namespace NS``) holds ``/NS/evie/state``, ...:
``--topics /evie/state`` then means the bag's only robot's (``--namespace NS`` names one of
several), and with ``--namespace`` and no ``--topics`` that robot's topics and the global ones
are played. Messages go out under their recorded names (``--remap`` renames them).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import rclpy
import rclpy.exceptions
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

from evie_bag import (
    BagError,
    BagReader,
    ReadReport,
    TopicNotFoundError,
    UnknownMessageTypeError,
)
from evie_bringup.bag_tools.cli_common import OneLineParser, ProgressLine, format_table
from evie_bringup.bag_tools.ros_types import message_class, publisher_qos
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.node_params import declare
from evie_ros_common.param_table import Param
from evie_ros_common.stamps import set_stamp
from evie_ros_common.topics import NamespaceError, bag_namespace, namespace_of, robot_view, under

__all__ = ["Replayer", "ReplaySummary", "main", "parse_remaps"]


@dataclass
class ReplaySummary:
    """What a replay published."""

    path: str
    counts: dict[str, int] = field(default_factory=dict)  # bag topic -> messages published
    wall_s: float = 0.0  # [s] wall time spent publishing
    bag_span_s: float = 0.0  # [s] log-time span played (one pass)
    passes: int = 0  # completed passes over the bag (more than 1 with loop)
    stopped: bool = False  # ended by stop() or shutdown before the bag was done
    report: ReadReport | None = None  # health of the last pass
    undecodable: dict[str, int] = field(default_factory=dict)  # topic -> skipped payloads
    first_undecodable: str = ""  # where the first one was

    @property
    def messages(self) -> int:
        """Messages published on all topics."""
        return sum(self.counts.values())

    @property
    def rate_msgs(self) -> float:
        """[msg/s] achieved publishing rate."""
        return self.messages / self.wall_s if self.wall_s > 0 else 0.0


def parse_remaps(items: Sequence[str]) -> dict[str, str]:
    """``["OLD:=NEW", ...]`` to ``{OLD: NEW}``.

    Raises
    ------
    BagError
        For an item without ``:=`` or with an empty side.
    """
    out: dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition(":=")
        if not sep or not old or not new:
            raise BagError(f"remap {item!r} is not OLD:=NEW")
        out[old] = new
    return out


#: The replayer's parameters (node evie_replay, all read only; the Replayer's keyword
#: arguments give their defaults).
REPLAY_PARAMETERS: dict[str, Param] = {
    "bag": Param("", "bag file", read_only=True),
    "rate": Param(1.0, "playback speed; 0 = as fast as possible", (0.0, 1000.0),
                  read_only=True),
    "topics": Param([], "topics to replay; empty: all", read_only=True, item=str),
    "clock": Param(0.0, "[Hz] /clock publication rate from the bag time; 0: none",
                   (0.0, 10000.0), read_only=True),
    "start": Param(0.0, "[s] offset from the bag's first message", (0.0, 1e9),
                   read_only=True),
    "loop": Param(False, "repeat", read_only=True),
    "remap": Param([], "OLD:=NEW topic renames", read_only=True, item=str),
}


class Replayer(Node):
    """Publishes a bag's messages (raw CDR) with the recorded timing scaled by ``rate``.

    Parameters (ROS parameters of node ``evie_replay``, all read only; the keyword arguments
    are their defaults and ``parameter_overrides`` win):

    bag : str
        The ``.mcap`` file.
    rate : float
        Playback speed, 1.0 recorded timing, 0 as fast as possible (0 to 1000).
    topics : list of str
        Topics to replay (default every topic the bag has).
    clock : float
        [Hz] publish /clock from the bag's time at this wall rate; 0 for no clock.
    start : float
        [s] skip this much of the bag from its first message.
    loop : bool
        Start over at the end until stopped.
    remap : list of str
        ``OLD:=NEW`` topic renames for the publishers.
    namespace : str, optional
        The robot to play (keyword only, not a ROS parameter): ``topics`` named as under no
        namespace (``/evie/state``) are its (``/NS/evie/state``); with no ``topics``, its
        topics and the global ones. None: ``topics`` of the bag's only robot, or every topic.

    Raises
    ------
    BagError
        (one line) missing or unreadable bag, a requested topic not in it, a requested
        topic's type not installed here (:class:`UnknownMessageTypeError` names it), or a
        bad parameter.
    """

    def __init__(
        self,
        bag: str = "",
        *,
        rate: float = 1.0,
        topics: Sequence[str] = (),
        clock: float = 0.0,
        start: float = 0.0,
        loop: bool = False,
        remap: Mapping[str, str] | None = None,
        namespace: str | None = None,
        node_name: str = "evie_replay",
        **kwargs: object,
    ) -> None:
        super().__init__(node_name, **kwargs)
        try:
            v = declare(self, REPLAY_PARAMETERS, {
                "bag": bag, "rate": float(rate), "topics": list(topics), "clock": float(clock),
                "start": float(start), "loop": bool(loop),
                "remap": [f"{k}:={w}" for k, w in (remap or {}).items()]})
        except ParameterValueError as exc:
            raise BagError(f"parameter {exc}") from None
        if not v["bag"]:
            raise BagError("no bag file given (parameter 'bag')")
        path = v["bag"]
        self.rate, self.clock_hz, self.start_offset_s = v["rate"], v["clock"], v["start"]
        self.loop = v["loop"]
        self.remap = parse_remaps(v["remap"])
        self.reader = BagReader(path)
        self.scan = self.reader.scan()
        self.skipped: dict[str, str] = {}
        self._classes: dict[str, type] = {}
        self._publishers_by_topic = self._make_publishers(
            self._robot_topics(v["topics"], namespace))
        self._clock_pub = self.create_publisher(Clock, "/clock", 10) if self.clock_hz else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.summary: ReplaySummary | None = None

    def _robot_topics(self, requested: Sequence[str], namespace: str | None) -> list[str]:
        """The bag topics ``requested`` names for the robot ``namespace`` (module docstring);
        a topic the bag has as named is taken as it is."""
        channels = self.reader.channels
        robot = [t for t in requested if t not in channels and namespace_of(t) == ""]
        if not robot and not (namespace is not None and not requested):
            return list(requested)
        ns = bag_namespace(channels, namespace, self.reader.path)
        if not requested:
            return list(robot_view({t: t for t in channels}, ns).values())
        return [under(t, ns) if t in robot or namespace is not None else t for t in requested]

    def _make_publishers(self, requested: Sequence[str]) -> dict[str, object]:
        channels = self.reader.channels
        explicit = bool(requested)
        selected = list(dict.fromkeys(requested)) if explicit else sorted(channels)
        missing = [t for t in selected if t not in channels]
        if missing:
            raise TopicNotFoundError(
                f"{', '.join(missing)} not in {self.reader.path}; topics: "
                f"{', '.join(sorted(channels)) or 'none'}"
            )
        pubs: dict[str, object] = {}
        for topic in selected:
            if self.clock_hz and topic == "/clock":
                self._skip(topic, "the bag's own /clock is replaced by --clock")
                continue
            channel = channels[topic]
            try:
                cls = message_class(channel.type_name or "<no schema>")
            except UnknownMessageTypeError as err:
                if explicit:
                    raise UnknownMessageTypeError(
                        err.type_name, f"{err.reason} (topic {topic})"
                    ) from None
                self._skip(topic, str(err))
                continue
            pubs[topic] = self.create_publisher(
                cls, self.remap.get(topic, topic), publisher_qos(channel.offered_qos)
            )
            self._classes[topic] = cls
        if not pubs:
            raise BagError(f"nothing to replay from {self.reader.path}: " + (
                "; ".join(f"{t}: {why}" for t, why in self.skipped.items()) or "no topics"))
        return pubs

    def _skip(self, topic: str, why: str) -> None:
        self.skipped[topic] = why
        self.get_logger().warning(f"not replaying {topic}: {why}")

    @property
    def topics(self) -> list[str]:
        """Bag topics that will be published."""
        return list(self._publishers_by_topic)

    def wait_for_subscribers(self, count: int = 1, timeout: float = 5.0) -> bool:
        """Wait until every publisher is matched by ``count`` subscriptions; True if so.

        A recorder discovers topics by polling, so a replay that starts at once loses what
        it publishes before the match (rosbag2's player has ``--delay`` for the same reason).
        """
        deadline = time.monotonic() + timeout
        while True:
            if all(p.get_subscription_count() >= count
                   for p in self._publishers_by_topic.values()):
                return True
            if time.monotonic() > deadline or self._stop.wait(0.02):
                return False

    # -- playing ---------------------------------------------------------------------------

    def _publish_clock(self, t_ns: int) -> None:
        msg = Clock()
        set_stamp(msg.clock, t_ns)
        self._clock_pub.publish(msg)

    def _sleep_until(self, due: float, origin_ns: int, wall0: float, last_clock_ns: int,
                     tick_wall: float, tick_bag_ns: int) -> int | None:
        """Sleep until ``due`` (monotonic), ticking /clock; the last tick [ns], None if stopped."""
        rate = self.rate
        while True:
            now = time.monotonic()
            if now >= due:
                return last_clock_ns
            if self._clock_pub is not None:
                bag_now = origin_ns + int((now - wall0) * rate * 1e9)
                if bag_now - last_clock_ns >= tick_bag_ns:
                    self._publish_clock(bag_now)
                    last_clock_ns = bag_now
                wait = min(due - now, tick_wall)
            else:
                wait = due - now
            if self._stop.wait(min(wait, 0.1)) or not self.context.ok():
                return None

    def _pass(
        self,
        summary: ReplaySummary,
        progress: Callable[[ReplaySummary, float], None] | None,
    ) -> bool:
        """One pass over the bag; False if stopped."""
        first = self.scan.start_ns
        if first is None:
            return True  # no message at all
        start_ns = first + int(self.start_offset_s * 1e9)
        pubs = self._publishers_by_topic
        counts = summary.counts
        stop, ok = self._stop, self.context.ok
        rate = self.rate
        clock = self._clock_pub is not None
        tick_wall = 1.0 / self.clock_hz if clock else 0.0
        tick_bag_ns = int(tick_wall * max(rate, 1.0) * 1e9) if clock else 0
        last_clock_ns = -(2**62)
        origin_ns = wall0 = None
        next_progress = time.monotonic() + 0.5
        n = 0
        for raw in self.reader.messages(list(pubs), start_ns=start_ns):
            t = raw.log_time_ns
            if origin_ns is None:
                origin_ns, wall0 = t, time.monotonic()
            if rate > 0.0:
                last_clock_ns = self._sleep_until(wall0 + (t - origin_ns) * 1e-9 / rate,
                                                  origin_ns, wall0, last_clock_ns, tick_wall,
                                                  tick_bag_ns)
                if last_clock_ns is None:
                    return False
            if clock and t - last_clock_ns >= tick_bag_ns:
                self._publish_clock(t)
                last_clock_ns = t
            try:  # a payload that does not decode would reach no subscriber: skip, count
                deserialize_message(raw.data, self._classes[raw.topic])
            except Exception:  # noqa: BLE001 - rclpy raises assorted errors for bad CDR
                _count_undecodable(summary, raw.topic, (t - origin_ns) * 1e-9)
                continue
            pubs[raw.topic].publish(raw.data)
            counts[raw.topic] = counts.get(raw.topic, 0) + 1
            n += 1
            if n & 255 == 0 or rate > 0.0:
                if stop.is_set() or not ok():
                    return False
                if progress is not None and time.monotonic() >= next_progress:
                    next_progress = time.monotonic() + 0.5
                    progress(summary, (t - origin_ns) * 1e-9)
        if origin_ns is not None:
            summary.bag_span_s = (t - origin_ns) * 1e-9
        return True

    def play(
        self, progress: Callable[[ReplaySummary, float], None] | None = None
    ) -> ReplaySummary:
        """Publish the bag (again and again with ``loop``) until done or :meth:`stop`.

        Parameters
        ----------
        progress : callable, optional
            Called about twice a second with the running summary and the bag time played [s].

        Returns
        -------
        ReplaySummary
            Also kept in ``self.summary``.
        """
        # the health of the bag: the scan's, then that of each finished pass (a pass cut
        # short by stop() read only part of the file, which says nothing about the bag)
        summary = ReplaySummary(path=self.reader.path, report=self.scan)
        self.summary = summary
        wall0 = time.monotonic()
        try:
            while True:
                finished = self._pass(summary, progress)
                if not finished:
                    summary.stopped = True
                    break
                summary.report = self.reader.report
                summary.passes += 1
                if not self.loop or self._stop.is_set():
                    break
        except rclpy.exceptions.RCLError:
            summary.stopped = True  # the context went down under a publish (shutdown)
        summary.wall_s = time.monotonic() - wall0
        return summary

    def start(self) -> None:
        """Play in a background thread (for use next to a spinning executor)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.play, name="evie_replay", daemon=True)
        self._thread.start()

    def wait(self, timeout: float | None = None) -> ReplaySummary | None:
        """Wait for a :meth:`start`-ed replay; the summary, or None if still playing."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                return None
        return self.summary

    def stop(self) -> None:
        """Ask the replay to stop at its next message (or wait) and join a started thread."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)

    def destroy_node(self) -> None:
        """Stop playing, release the bag, destroy the node."""
        self.stop()
        self.reader.close()
        super().destroy_node()


def _count_undecodable(summary: ReplaySummary, topic: str, at_s: float) -> None:
    """Count a payload that does not decode, and say where the first one was."""
    bad = summary.undecodable
    bad[topic] = bad.get(topic, 0) + 1
    if not summary.first_undecodable:
        summary.first_undecodable = f"{topic} at {at_s:.3f} s"


def summary_text(summary: ReplaySummary, remap: Mapping[str, str] | None = None) -> str:
    """The end-of-replay summary: messages per topic, wall time, achieved rate."""
    remap = remap or {}
    head = (
        f"{os.path.basename(summary.path)}: replayed {summary.messages:,} messages in "
        f"{summary.wall_s:.2f} s ({summary.rate_msgs:,.0f} msg/s), bag span "
        f"{summary.bag_span_s:.2f} s, {summary.passes} pass(es)"
        + (", stopped early" if summary.stopped else "")
    )
    rows = [
        (topic if topic not in remap else f"{topic} -> {remap[topic]}", f"{n:,}")
        for topic, n in summary.counts.items()
    ]
    text = head + ("\n" + format_table(("topic", "messages"), rows) if rows else "")
    if summary.report is not None and not summary.report.ok:
        text += "\n" + summary.report.line()
    if summary.undecodable:
        text += "\n" + undecodable_line(summary)
    return text


def undecodable_line(summary: ReplaySummary) -> str:
    """One line on the payloads that did not decode as their topic's type."""
    n = sum(summary.undecodable.values())
    per = ", ".join(f"{t} {k:,}" for t, k in summary.undecodable.items())
    return (f"{n:,} message(s) did not decode as their topic's type and were not published "
            f"({per}; the first: {summary.first_undecodable})")


def _parser() -> OneLineParser:
    p = OneLineParser(prog="replay", description="Replay a rosbag2-style MCAP bag.")
    p.add_argument("bag", help="bag file (.mcap)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="speed factor (default 1); 0 publishes as fast as possible")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC",
                   help="only these topics (default all)")
    p.add_argument("--clock", type=float, nargs="?", const=100.0, default=0.0, metavar="HZ",
                   help="publish /clock from the bag time (default 100 Hz when given)")
    p.add_argument("--start", type=float, default=0.0, metavar="S",
                   help="start S seconds into the bag")
    p.add_argument("--loop", action="store_true", help="repeat until interrupted")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="wait S seconds before playing (lets subscribers match)")
    p.add_argument("--remap", nargs="+", default=[], metavar="OLD:=NEW",
                   help="publish topic OLD as NEW")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--accept-damaged", action="store_true",
                   help="play what a truncated or damaged bag still holds (refused otherwise)")
    p.add_argument("--namespace", help="the robot to play (/NS/evie/...): --topics /evie/X "
                   "are its, and without --topics its topics and the global ones (default: "
                   "--topics of the bag's only robot, or every topic)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup replay``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args = parser.parse_args(rclpy.utilities.remove_ros_args(["replay", *argv])[1:])
    if not 0.0 <= args.rate <= 1000.0:
        parser.error(f"--rate {args.rate} is not in [0, 1000]")
    if args.start < 0.0:
        parser.error(f"--start {args.start} is negative")
    if args.clock < 0.0:
        parser.error(f"--clock {args.clock} Hz is negative")
    if args.delay < 0.0:
        parser.error(f"--delay {args.delay} is negative")
    rclpy.init(args=["replay", *argv])
    replayer = None
    try:
        replayer = Replayer(
            args.bag, rate=args.rate, topics=args.topics, clock=args.clock, start=args.start,
            loop=args.loop, remap=parse_remaps(args.remap), namespace=args.namespace,
        )
    except (BagError, NamespaceError, rclpy.exceptions.ParameterException) as err:
        print(f"replay: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    if not replayer.scan.ok:
        if not args.accept_damaged:
            print(f"replay: {replayer.scan.line()}; --accept-damaged plays what it holds",
                  file=sys.stderr)
            replayer.destroy_node()
            rclpy.try_shutdown()
            return 1
        print(f"replay: {replayer.scan.line()}", file=sys.stderr)
    scan = replayer.scan
    span = ((scan.end_ns or 0) - (scan.start_ns or 0)) * 1e-9
    line = ProgressLine(enabled=not args.quiet)

    def progress(summary: ReplaySummary, bag_s: float) -> None:
        line.show(f"replay: {bag_s:7.1f} / {span:.1f} s  {summary.messages:,} msgs")

    summary = ReplaySummary(path=args.bag)
    try:
        if args.delay:
            time.sleep(args.delay)
        summary = replayer.play(progress)
    except KeyboardInterrupt:
        summary = replayer.summary or summary
        summary.stopped = True
    finally:
        line.done()
        print(summary_text(summary, replayer.remap))
        replayer.destroy_node()
        rclpy.try_shutdown()
    if summary.undecodable:
        print(f"replay: {undecodable_line(summary)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
