"""What the EVIE nodes share: the QoS of the loop topics, and spinning until Ctrl-C/SIGTERM.

Shared by the simulator, observer, controller and the stack (the estimator, controller and
bringup packages depend on this one). The EventsExecutor holds a 1 kHz loop where the
SingleThreadedExecutor skips ticks, but its ``spin()`` does not return on SIGINT/SIGTERM
(rclpy 7.1.6, measured here), so it is spun in short slices that let the shutdown through.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

__all__ = ["LOOP_QOS", "PARENT_ENV", "discovery_range", "reserve_domain", "run_node",
           "spin_until_shutdown", "stamp_ns"]

#: Set by the stack in its children's environment to its own pid: such a node dies with it.
PARENT_ENV = "EVIE_PARENT_PID"

#: QoS of the loop topics (/evie/state, /evie/truth, /evie/estimate, /evie/pump_cmd, /clock).
#: Reliable: in lockstep the simulator advances one step per command, so a lost sample or
#: command would stall the loop. Keep-last 100: publishing never blocks, and a reader that is
#: descheduled for up to 100 ms (0.1 s at 1 kHz; depth 10 lost samples across processes at
#: 1 kHz on this 2-core machine) still gets every message. A reliable publisher also serves
#: best-effort subscribers.
LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE)


# ROS_DOMAIN_ID reservations: a held TCP port 32768 + id per id, as ament's
# domain_coordinator does (so the two never hand out the same id on a host at once).
_PORT_BASE = 32768
_cooling: list[tuple[float, socket.socket]] = []
_next_domain = [os.getpid()]


@contextlib.contextmanager
def reserve_domain(cool_down: float = 10.0) -> Iterator[int]:
    """Reserve a ROS_DOMAIN_ID (1 to 100) that no other process on this host holds.

    Unlike ``domain_coordinator.domain_id`` (which hands the lowest free id out again at
    once), an id stays reserved for ``cool_down`` seconds after the block ends, while the
    processes and DDS participants that used it shut down, and successive reservations of
    one process rotate through the ids from a start that differs between processes: a new
    user of an id never hears the last one's nodes.

    Raises
    ------
    RuntimeError
        Every id is held.
    """
    now = time.monotonic()
    for item in [c for c in _cooling if c[0] <= now]:
        item[1].close()
        _cooling.remove(item)
    for _ in range(100):
        domain = _next_domain[0] % 100 + 1
        _next_domain[0] += 1
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(("", _PORT_BASE + domain))
        except OSError:
            sock.close()
            continue
        break
    else:
        raise RuntimeError("no free ROS_DOMAIN_ID (1 to 100) on this host")
    try:
        yield domain
    finally:
        _cooling.append((time.monotonic() + cool_down, sock))


def discovery_range() -> str:
    """The stack's DDS discovery range: this host, unless ``EVIE_DISCOVERY_RANGE`` says
    otherwise (an inherited ``ROS_AUTOMATIC_DISCOVERY_RANGE`` does not count: a ROS setup
    elsewhere may have exported SUBNET)."""
    return os.environ.get("EVIE_DISCOVERY_RANGE", "LOCALHOST")


def _die_with_parent() -> None:
    """Under the stack (``EVIE_PARENT_PID`` set), ask the kernel for SIGTERM when the stack
    dies, however it dies (SIGKILL included), and exit at once if it is already gone."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != int(parent):  # it died before the request took effect
        raise SystemExit(0)


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (a header stamp) as integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def spin_until_shutdown(node: Node, slice_sec: float = 0.1,
                        stop: threading.Event | None = None) -> int:
    """Spin ``node`` until ``stop`` is set or its context shuts down; return exit code 0.

    The node is destroyed and the context shut down after the last callback has returned,
    so no callback ever publishes on an invalidated context. A callback that still races an
    outside shutdown is a normal stop, not a crash; any error while the context is up
    propagates.
    """
    context = node.context
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    try:
        while context.ok() and not (stop is not None and stop.is_set()):
            executor.spin_once(timeout_sec=slice_sec)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if context.ok():
            raise
    finally:
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0


def run_node(make: Callable[[], Node], name: str,
             start_errors: tuple[type[BaseException], ...], *,
             args: Sequence[str] | None = None, failure_code: int = 1) -> int:
    """An executable's ``main``: init, construct with ``make``, spin until Ctrl-C/SIGTERM.

    A node that cannot start (one of ``start_errors`` from its constructor: a bad parameter,
    a bad model file) prints ``<name>: cannot start: <why>`` on one line and returns
    ``failure_code``. SIGINT and SIGTERM are handled here instead of by rclpy, whose handler
    shuts the context down at once, under a callback that may be publishing (the executor
    then logs a FATAL traceback): they only ask the spin loop to stop after the current
    slice, and exit 0.
    """
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    _die_with_parent()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = make()
    except start_errors as exc:
        print(f"{name}: cannot start: {exc}".splitlines()[0], file=sys.stderr)
        rclpy.try_shutdown()
        return failure_code
    return spin_until_shutdown(node, stop=stop)
