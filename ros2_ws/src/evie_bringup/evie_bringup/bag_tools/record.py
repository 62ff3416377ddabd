"""`ros2 run evie_bringup record`: record topics to a rosbag2-style MCAP bag (raw CDR).

Usage::

    ros2 run evie_bringup record -o run.mcap [TOPIC ...] [--overwrite]
        [--compression zstd|lz4|none] [--use-sim-time] [--quiet]

Without topics it records every ``/evie/*`` topic plus ``/clock`` and ``/diagnostics``
(under a namespace, ``--namespace NS`` or ``--ros-args -r __ns:=/NS``: every ``/NS/evie/*``
topic, the robot of that namespace, plus the same global two), subscribing to each as it
appears in the graph. SIGINT or SIGTERM closes the bag cleanly (summary, statistics, rosbag2
metadata); a killed recorder leaves every chunk closed until then (at most
``chunk_interval`` plus 0.1 s of messages are lost), and a file without a footer, which
every reader reports as incomplete.

In-process (the stack script)::

    recorder = Recorder("run.mcap", context=context)
    executor.add_node(recorder)
    ...
    summary = recorder.close()
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence

import rclpy
import rclpy.exceptions
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from evie_bag import (
    COMPRESSIONS,
    BagClosedError,
    BagError,
    BagWriter,
    UnknownMessageTypeError,
    WriteSummary,
)
from evie_bringup.bag_tools.cli_common import (
    OneLineParser,
    ProgressLine,
    format_bytes,
    format_table,
)
from evie_bringup.bag_tools.ros_types import bag_qos, message_class, subscription_qos
from evie_ros_common import diagnostics
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.node_params import declare, merge_changes
from evie_ros_common.param_table import Param
from evie_ros_common.topics import (
    CLOCK,
    DIAGNOSTICS,
    ROBOT_PREFIX,
    NamespaceError,
    check_namespace,
    resolve,
)

__all__ = ["DEFAULT_EXTRA_TOPICS", "DEFAULT_PREFIX", "Recorder", "main", "summary_text"]

#: The recorder's parameters (node evie_recorder; the Recorder's keyword arguments give the
#: defaults of the first five).
RECORDER_PARAMETERS: dict[str, Param] = {
    "output": Param("", "bag file (.mcap)", read_only=True),
    "topics": Param([], "topics to record; empty: /evie/*, /clock, /diagnostics",
                    read_only=True, item=str),
    "compression": Param("zstd", "chunk compression", read_only=True, choices=COMPRESSIONS),
    "overwrite": Param(False, "replace output", read_only=True),
    "chunk_interval": Param(0.5, "[s] longest wall time a chunk stays open (data lost on a "
                            "kill)", (0.05, 1.0), read_only=True),
    "discovery_period": Param(0.5, "[s] how often the graph is polled for new topics",
                              (0.05, 10.0)),
}

#: Without explicit topics, every topic under this prefix is recorded (under the recorder's
#: namespace: /NS/evie/) ...
DEFAULT_PREFIX = resolve(ROBOT_PREFIX)
#: ... and these.
DEFAULT_EXTRA_TOPICS = (CLOCK, DIAGNOSTICS)


class Recorder(Node):
    """Records topics to a bag as raw CDR, discovering topics as they appear.

    Parameters (ROS parameters of node ``evie_recorder``; the keyword arguments are their
    defaults, ``parameter_overrides`` win):

    output : str
        Bag file (``.mcap``). Read only.
    topics : list of str
        Topics to record; empty records every ``/evie/*`` topic, ``/clock`` and
        ``/diagnostics``. Read only.
    compression : str
        ``zstd``, ``lz4`` or ``none``. Read only.
    overwrite : bool
        Replace an existing output file. Read only.
    chunk_interval : float
        [s] maximum wall time a chunk stays open, 0.05 to 1.0. Read only.
    discovery_period : float
        [s] how often the graph is polled for new topics, 0.05 to 10.
    use_sim_time : bool
        Stamp log times with /clock instead of the system clock.

    Raises
    ------
    BagError
        If the output cannot be created (exists without ``overwrite``, missing directory) or a
        parameter is invalid; the message is one line.
    """

    def __init__(
        self,
        output: str = "",
        topics: Sequence[str] = (),
        *,
        compression: str = "zstd",
        overwrite: bool = False,
        chunk_interval: float = 0.5,
        node_name: str = "evie_recorder",
        **kwargs: object,
    ) -> None:
        super().__init__(node_name, **kwargs)
        self.add_on_set_parameters_callback(self._validate)
        try:
            v = declare(self, RECORDER_PARAMETERS, {
                "output": output, "topics": list(topics), "compression": compression,
                "overwrite": overwrite, "chunk_interval": float(chunk_interval)})
        except ParameterValueError as exc:
            raise BagError(f"parameter {exc}") from None
        if not v["output"]:
            raise BagError("no output file given (parameter 'output', or -o FILE.mcap)")
        ns = self.get_namespace()
        self._explicit = frozenset(resolve(t, ns) for t in v["topics"])
        self._prefix = resolve(ROBOT_PREFIX, ns)  # /evie/, or /NS/evie/ under a namespace
        self._writer = BagWriter(
            v["output"],
            compression=v["compression"],
            overwrite=v["overwrite"],
            chunk_interval=v["chunk_interval"],
            custom_data={"recorder": "evie_bringup record"},
        )
        self.output = self._writer.path
        self.error: str | None = None  # set when writing failed; the bag is then aborted
        self.skipped: dict[str, str] = {}  # topic -> why it is not recorded
        self._subs: dict[str, object] = {}
        self._lock = threading.Lock()
        self._summary: WriteSummary | None = None
        self._not_cdr = 0  # payloads too short to be CDR, refused
        try:
            self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
            self._flush_timer = self.create_timer(0.1, self._flush)
            self._discovery_timer = self.create_timer(
                v["discovery_period"], self.discover
            )
            self._diagnostics_timer = self.create_timer(1.0, self._publish_diagnostics)
            self.discover()
        except BaseException:
            # a recorder that never started leaves no file behind (it holds no message)
            self._writer.abort()
            os.remove(self.output)
            raise

    # -- parameters ------------------------------------------------------------------------

    def _validate(self, params: list[Parameter]) -> SetParametersResult:
        try:
            values = merge_changes(RECORDER_PARAMETERS, {}, params)
        except ParameterValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if "discovery_period" in values and hasattr(self, "_discovery_timer"):
            self._discovery_timer.timer_period_ns = int(values["discovery_period"] * 1e9)
        return SetParametersResult(successful=True)

    # -- topics ----------------------------------------------------------------------------

    def wanted(self, topic: str) -> bool:
        """True if ``topic`` is to be recorded."""
        if self._explicit:
            return topic in self._explicit
        return topic.startswith(self._prefix) or topic in DEFAULT_EXTRA_TOPICS

    def discover(self) -> None:
        """Subscribe to wanted topics that appeared since the last poll."""
        if self._summary is not None:
            return
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or topic in self.skipped or not self.wanted(topic):
                continue
            if len(types) != 1:
                self._skip(topic, f"has {len(types)} types ({', '.join(types)})")
                continue
            self._subscribe(topic, types[0])

    def _skip(self, topic: str, why: str) -> None:
        self.skipped[topic] = why
        self.get_logger().warning(f"not recording {topic}: {why}")

    def _subscribe(self, topic: str, type_name: str) -> None:
        try:
            cls = message_class(type_name)
            offered = [bag_qos(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
            self._writer.add_topic(topic, type_name, offered)
        except UnknownMessageTypeError as err:
            self._skip(topic, str(err))
            return
        except BagClosedError:
            return
        self._subs[topic] = self.create_subscription(
            cls, topic, self._callback(topic), subscription_qos(offered), raw=True
        )
        self.get_logger().info(f"recording {topic} ({type_name})")

    def _callback(self, topic: str) -> Callable[[bytes], None]:
        write = self._writer.write
        clock = self.get_clock()

        def on_message(data: bytes) -> None:
            if len(data) < 4:  # not CDR (which starts with a 4-byte header): never write it
                self._not_cdr += 1
                return
            try:
                write(topic, data, clock.now().nanoseconds)
            except BagClosedError:
                pass  # a message racing close()
            except OSError as err:
                self._fail(err)

        return on_message

    # -- health ----------------------------------------------------------------------------

    def _flush(self) -> None:
        try:
            self._writer.flush_if_due()
        except OSError as err:
            self._fail(err)

    def _fail(self, err: OSError) -> None:
        with self._lock:
            if self.error is not None:
                return
            self.error = f"writing {self.output} failed: {err.strerror or err}"
        self.get_logger().error(self.error + "; the bag is left incomplete")
        self._summary = self._writer.abort()

    @property
    def recording(self) -> dict[str, str]:
        """Topics being recorded and their types."""
        return self._writer.topics

    def unmatched(self) -> list[str]:
        """Recorded topics with a publisher on the graph that this subscription has not
        matched yet (its first messages would be lost)."""
        return [t for t, sub in self._subs.items()  # (the subscription's name: remapped)
                if sub.get_publisher_count() < self.count_publishers(sub.topic_name)]

    def counts(self) -> dict[str, int]:
        """Messages written so far per topic."""
        return self._writer.counts()

    @property
    def messages(self) -> int:
        """Messages written so far."""
        return self._writer.messages

    @property
    def file_bytes(self) -> int:
        """Bytes on disk so far."""
        return self._writer.file_bytes

    def _publish_diagnostics(self) -> None:
        if self.error:
            level, message = diagnostics.ERROR, self.error
        elif self.skipped:
            level, message = diagnostics.WARN, f"{len(self.skipped)} topics not recorded"
        else:
            level, message = diagnostics.OK, "recording"
        values = {"file": self.output, "messages": str(self.messages),
                  "file_bytes": str(self._writer.file_bytes),
                  "refused_not_cdr": str(self._not_cdr)}
        values.update({f"count {t}": str(n) for t, n in self.counts().items()})
        values.update({f"skipped {t}": why for t, why in self.skipped.items()})
        self._diagnostics.publish(diagnostics.diagnostic_array(
            diagnostics.status_name(self.get_fully_qualified_name(), "bag"),
            self.output, level, message, values,
            self.get_clock().now().to_msg()))

    # -- closing ---------------------------------------------------------------------------

    def close(self) -> WriteSummary:
        """Close the bag cleanly (idempotent); returns what was written.

        After a write failure the bag stays incomplete and the summary says so.
        """
        with self._lock:
            if self._summary is None:
                for timer in (self._flush_timer, self._discovery_timer):
                    timer.cancel()
                try:
                    self._summary = self._writer.close()
                except OSError as err:
                    self.error = f"closing {self.output} failed: {err.strerror or err}"
                    self._summary = self._writer.abort()
            return self._summary

    def destroy_node(self) -> None:
        """Close the bag, then destroy the node."""
        self.close()
        super().destroy_node()


def summary_text(summary: WriteSummary) -> str:
    """The end-of-recording summary: file, state, duration, size, and messages per topic."""
    state = "complete" if summary.complete else "INCOMPLETE (no footer)"
    duration = summary.duration_s
    head = (
        f"{summary.path}: {state}, {summary.messages:,} messages over {duration:.1f} s, "
        f"{format_bytes(summary.file_bytes)} ({summary.compression})"
    )
    rows = [
        (t.topic, t.type_name, f"{t.messages:,}", f"{t.rate_hz:.1f}" if t.rate_hz else "-")
        for t in summary.topics
    ]
    if not rows:
        return head + "\n(no topics recorded)"
    return head + "\n" + format_table(("topic", "type", "messages", "rate [Hz]"), rows)


def _parser() -> OneLineParser:
    p = OneLineParser(
        prog="record",
        description="Record topics to a rosbag2-style MCAP bag (raw CDR, chunked).",
    )
    p.add_argument("-o", "--output", required=True, help="bag file to write (FILE.mcap)")
    p.add_argument("topics", nargs="*", help="topics (default: /evie/*, /clock, /diagnostics)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.add_argument("--compression", choices=COMPRESSIONS, default="zstd",
                   help="chunk compression (default zstd)")
    p.add_argument("--use-sim-time", action="store_true",
                   help="log times from /clock (sim time) instead of the system clock")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--namespace", help="record the robot under this namespace (/NS/evie/*; "
                   "relative topics resolve under it)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup record``; returns the exit code.

    SIGINT and SIGTERM only ask the spin loop to stop between two callbacks (rclpy's own
    handler shut the context down under a callback that could still be writing: a stopped
    recorder then left a zero-length record in its last chunk, 1 run in 14); the bag is
    closed after the last callback has returned.
    """
    from rclpy.signals import SignalHandlerOptions

    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(rclpy.utilities.remove_ros_args(["record", *argv])[1:])
    if not args.output.endswith(".mcap"):
        print(f"record: error: output {args.output!r} must end in .mcap", file=sys.stderr)
        return 2
    stop = _stop_on_signals()
    rclpy.init(args=["record", *argv], signal_handler_options=SignalHandlerOptions.NO)
    recorder = _start_recorder(args)
    if recorder is None:
        return 1
    summary = _spin(recorder, args.quiet, stop)
    return 0 if summary.complete else 1


def _stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set (instead of rclpy's handler)."""
    import signal

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    return stop


def _start_recorder(args: argparse.Namespace) -> Recorder | None:
    """The command line's recorder, or None (after saying why and shutting rclpy down)."""
    try:
        overrides = [Parameter("use_sim_time", value=True)] if args.use_sim_time else []
        extra = {"namespace": check_namespace(args.namespace)} if args.namespace else {}
        return Recorder(
            args.output, args.topics, compression=args.compression,
            overwrite=args.overwrite, parameter_overrides=overrides, **extra,
        )
    except (BagError, NamespaceError, rclpy.exceptions.ParameterException) as err:
        print(f"record: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return None


def _spin(recorder: Recorder, quiet: bool, stop: threading.Event) -> WriteSummary:
    """Record until ``stop``, shutdown or a write failure; then close the bag and print it."""
    from rclpy.experimental import EventsExecutor

    executor = EventsExecutor()
    executor.add_node(recorder)
    progress = ProgressLine(enabled=not quiet)
    failed = Future()  # completed when writing fails, to leave the spin
    start = time.monotonic()

    def report() -> None:
        if recorder.error:
            failed.set_result(True)
            return
        progress.show(
            f"record: {os.path.basename(recorder.output)}  {time.monotonic() - start:6.1f} s  "
            f"{len(recorder.recording)} topics  {recorder.messages:,} msgs  "
            f"{format_bytes(recorder.file_bytes)}"
        )

    recorder.create_timer(1.0, report)
    try:
        # EventsExecutor (the one that keeps up with 1 kHz topics) is spun in short slices:
        # its spin_until_future_complete without a timeout does not return (rclpy 7.1.6)
        while rclpy.ok() and not failed.done() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        progress.done()
        summary = recorder.close()
        print(summary_text(summary))
        if recorder.error:
            print(f"record: {recorder.error}", file=sys.stderr)
        recorder.destroy_node()
        executor.shutdown(0)
        rclpy.try_shutdown()
    return summary


if __name__ == "__main__":
    sys.exit(main())
