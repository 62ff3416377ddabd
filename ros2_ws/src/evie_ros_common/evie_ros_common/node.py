"""A node's main and spin loop and the QoS of the loop topics.

Shared by the simulator, observer, controller and the stack. The EventsExecutor holds a 1 kHz
loop where the SingleThreadedExecutor skips ticks, but its ``spin()`` does not return on
SIGINT/SIGTERM (rclpy 7.1.6, measured here), so it is spun in short slices that let the
shutdown through.
"""

from __future__ import annotations

import gc
import signal
import sys
import threading
from collections.abc import Callable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from evie_ros_common.processes import die_with_parent

__all__ = ["LOOP_QOS", "freeze_heap", "run_node", "spin_until_shutdown"]

#: QoS of the loop topics (/evie/state, /evie/truth, /evie/estimate, /evie/pump_cmd, /clock).
#: Reliable: in lockstep the simulator advances one step per command, so a lost sample or
#: command would stall the loop. Keep-last 100: publishing never blocks, and a reader that is
#: descheduled for up to 100 ms (0.1 s at 1 kHz; depth 10 lost samples across processes at
#: 1 kHz on this 2-core machine) still gets every message. A reliable publisher also serves
#: best-effort subscribers.
LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE)


def freeze_heap() -> None:
    """Exempt everything alive now (modules, the model, the nodes) from garbage collection.

    A node's loop allocates as it runs, so Python's cyclic collector now and then scans the
    whole heap: 21 to 32 ms for an observer and a controller process (129,000 objects,
    measured here), 45 to 70 ms in a test process, a stall in which a 100 Hz loop misses its
    samples and the controller's watchdog sends safe commands (a 10 kHz flood of foreign
    messages made it happen within seconds). After ``gc.freeze()`` a full collection scans
    only what was allocated since: 0.0 ms.
    """
    gc.collect()
    gc.freeze()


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
    freeze_heap()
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
    die_with_parent()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = make()
    except start_errors as exc:
        print(f"{name}: cannot start: {exc}".splitlines()[0], file=sys.stderr)
        rclpy.try_shutdown()
        return failure_code
    return spin_until_shutdown(node, stop=stop)
