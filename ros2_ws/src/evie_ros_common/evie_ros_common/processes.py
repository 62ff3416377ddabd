"""Processes and DDS domains: ROS_DOMAIN_ID reservations, the discovery range, children that
die with the stack."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

__all__ = ["PARENT_ENV", "reserve_domain", "discovery_range", "die_with_parent", "stop_process"]

#: Set by the stack in its children's environment to its own pid: such a node dies with it.
PARENT_ENV = "EVIE_PARENT_PID"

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


def die_with_parent() -> None:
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


def stop_process(proc: subprocess.Popen, timeout: float = 10.0,
                 signum: int = signal.SIGTERM) -> int:
    """Send ``signum`` to ``proc`` unless it has exited, wait up to ``timeout`` seconds, then
    kill it; returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(signum)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
