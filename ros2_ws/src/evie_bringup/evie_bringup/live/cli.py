"""`ros2 run evie_bringup live`: watch a run in Foxglove (a Foxglove WebSocket bridge).

Usage::

    ros2 run evie_bringup live [--port 8765] [--host 127.0.0.1] [--topics T ...]
        [--namespace NS] [--layout FILE]

Then, in Foxglove (or Lichtblick, or any client of the Foxglove WebSocket protocol, under
either of its names): Open connection > Foxglove WebSocket > ``ws://localhost:8765``, and
import a layout: ``--layout FILE`` writes the one of the bridge's robot (its panels name
``/NS/evie/...``); the root robot's is ``share/evie_bringup/layouts/evie_live.json``.
SIGINT or SIGTERM stops it.

``stack --live [PORT]`` runs the same bridge as a node of its own process, and writes the
layout of its robot beside the bag.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import socket
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException

from evie_bringup.bag_tools.cli_common import OneLineParser
from evie_bringup.errors import LiveError
from evie_bringup.live.demand import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_TOPICS
from evie_ros_common.topics import NamespaceError, check_namespace, clock_remap

__all__ = ["DEFAULT_PORT", "check_port", "layout_path", "main", "port_number"]


def port_number(text: str) -> int:
    """A TCP port from the command line, 0 to 65535 (0: any free port); an argparse type
    (``live --port``, ``stack --live``) whose error argparse prints as it is."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port {text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} is outside 0 to 65535")
    return port


def _parser() -> OneLineParser:
    p = OneLineParser(prog="live", description=__doc__.splitlines()[0])
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT,
                   help=f"TCP port (default {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"interface to listen on (default {DEFAULT_HOST}, this machine only; "
                        "0.0.0.0 for every interface)")
    p.add_argument("--topics", nargs="+", default=list(DEFAULT_TOPICS), metavar="TOPIC",
                   help="topics to serve (default: the stack's, relative ones in the node's "
                        "namespace)")
    p.add_argument("--namespace", metavar="NS",
                   help="serve the robot under NS (/NS/evie/..., and its clock /NS/clock), as "
                        "stack --namespace runs it; the same as --ros-args -r __ns:=/NS")
    p.add_argument("--layout", metavar="FILE",
                   help="write the Foxglove layout of the bridge's robot to FILE (its panels "
                        "name /NS/evie/...)")
    return p


def layout_path(directory: str | os.PathLike, namespace: str) -> Path:
    """Where a run in ``directory`` keeps the layout of its robot under ``namespace``:
    ``evie_live.json`` for the root robot, ``evie_live_NS.json`` under ``/NS``.

    Raises
    ------
    NamespaceError
        ``namespace`` is not a ROS namespace.
    """
    from evie_bringup.live.layout import LAYOUT_NAME

    robot = check_namespace(namespace).strip("/").replace("/", "_")
    stem, suffix = os.path.splitext(LAYOUT_NAME)
    return Path(directory) / (f"{stem}_{robot}{suffix}" if robot else LAYOUT_NAME)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup live``; returns the exit code."""
    from rclpy.signals import SignalHandlerOptions

    from evie_bringup.live.bridge import LiveBridge  # foxglove only here: stack imports this
    from evie_bringup.live.layout import write_layout

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args = parser.parse_args(rclpy.utilities.remove_ros_args(["live", *argv])[1:])
    try:
        ns = check_namespace(args.namespace or "")
    except NamespaceError as err:
        parser.error(str(err))
    ros_args = ["--ros-args", "-r", f"__ns:={ns}", *clock_remap(ns)] if ns else []
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    rclpy.init(args=["live", *argv, *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    try:
        bridge = LiveBridge(args.topics, host=args.host, port=args.port)
    except LiveError as err:
        print(f"live: error: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    if args.layout is not None:
        try:
            path = write_layout(args.layout, bridge.get_namespace())
        except OSError as err:
            print(f"live: error: cannot write the layout {args.layout}: "
                  f"{err.strerror or err}", file=sys.stderr)
            bridge.destroy_node()
            rclpy.try_shutdown()
            return 1
        print(f"live: layout of {bridge.get_namespace()} in {path} (Foxglove: Layouts, "
              f"import from file)", flush=True)
    print(f"live: serving {len(bridge.wanted)} topics on ws://{bridge.host}:{bridge.port} "
          f"(Foxglove: open connection, Foxglove WebSocket)", flush=True)
    _spin(bridge, stop)
    return 0


def _spin(bridge: Any, stop: threading.Event) -> None:
    from rclpy.experimental import EventsExecutor

    executor = EventsExecutor()
    executor.add_node(bridge)
    try:
        # spun in short slices, as record does (EventsExecutor's blocking spin never returns)
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        bridge.destroy_node()
        executor.shutdown(0)
        rclpy.try_shutdown()


# -- for the stack ---------------------------------------------------------------------------

def check_port(port: int, host: str = DEFAULT_HOST) -> None:
    """Raise LiveError (one line) if ``host:port`` cannot be listened on now."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise LiveError(f"port {port} on {host} is taken (another bridge or "
                                f"foxglove_bridge?); choose another with --live PORT") from None
            raise LiveError(f"cannot listen on {host}:{port}: {err.strerror}") from None


if __name__ == "__main__":
    sys.exit(main())
