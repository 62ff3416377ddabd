"""`ros2 run evie_bringup live`: watch a run in Foxglove (a Foxglove WebSocket bridge).

Usage::

    ros2 run evie_bringup live [--port 8765] [--host 127.0.0.1] [--topics T ...]
        [--ros-args -r __ns:=/NS]

Then, in Foxglove: Open connection > Foxglove WebSocket > ``ws://localhost:8765``, and import
the layout ``share/evie_bringup/layouts/evie_live.json``. SIGINT or SIGTERM stops it.

``stack --live [PORT]`` starts it as a child process (``spawn``) and stops it with the nodes.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException

from evie_bringup.bag_tools.cli_common import OneLineParser
from evie_bringup.errors import LiveError
from evie_bringup.live.demand import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_TOPICS
from evie_ros_common.processes import child_env, die_with_parent

__all__ = ["DEFAULT_PORT", "check_port", "main", "port_number", "spawn"]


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
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup live``; returns the exit code."""
    from rclpy.signals import SignalHandlerOptions

    from evie_bringup.live.bridge import LiveBridge  # foxglove only here: stack imports spawn

    die_with_parent()  # under the stack: gone with it, however it ends
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(rclpy.utilities.remove_ros_args(["live", *argv])[1:])
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    rclpy.init(args=["live", *argv], signal_handler_options=SignalHandlerOptions.NO)
    try:
        bridge = LiveBridge(args.topics, host=args.host, port=args.port)
    except LiveError as err:
        print(f"live: error: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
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


# -- as a child process of the stack ---------------------------------------------------------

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


def spawn(port: int, domain: int, ros_args: Sequence[str] = ()) -> subprocess.Popen:
    """Start ``live --port PORT`` as a process on ROS domain ``domain`` that dies with this
    one, after checking the port, so that a taken port stops a run before it starts, in one
    line. Stop it with ``evie_ros_common.processes.stop_process(child, signum=SIGINT)``.

    Raises
    ------
    LiveError
        If the port is taken or cannot be bound.
    """
    from ament_index_python.packages import get_package_prefix

    check_port(port)
    path = os.path.join(get_package_prefix("evie_bringup"), "lib", "evie_bringup", "live")
    args = [sys.executable, path, "--port", str(port)]
    if ros_args:
        args += ["--ros-args", *ros_args]
    return subprocess.Popen(args, env=child_env(domain), start_new_session=True)


if __name__ == "__main__":
    sys.exit(main())
