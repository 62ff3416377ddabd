"""Processes and DDS domains: ROS_DOMAIN_ID reservations, the discovery range, children that
die with the stack, and what a node process the stack starts gets (its environment, its
SROS2 enclave)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence

__all__ = ["PARENT_ENV", "SECURITY_ENV", "reserve_domain", "discovery_range", "child_env",
           "enclave_args", "die_with_parent", "stop_process", "stop_processes"]

#: Set by the stack in its children's environment to its own pid: such a node dies with it.
PARENT_ENV = "EVIE_PARENT_PID"
#: The ROS 2 security (SROS2) variables a node process must get as the stack got them: the
#: keystore, whether security is on, and Enforce or Permissive (docs/security.md).
SECURITY_ENV = ("ROS_SECURITY_KEYSTORE", "ROS_SECURITY_ENABLE", "ROS_SECURITY_STRATEGY")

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


def child_env(domain: int) -> dict[str, str]:
    """The environment of a node process the stack starts: this one's (so
    :data:`SECURITY_ENV`, the ROS and library paths, pass through unchanged) on ``domain``,
    with the stack's discovery range and :data:`PARENT_ENV`."""
    return dict(os.environ, ROS_DOMAIN_ID=str(domain),
                ROS_AUTOMATIC_DISCOVERY_RANGE=discovery_range(),
                **{PARENT_ENV: str(os.getpid())})


def enclave_args(namespace: str, node: str) -> list[str]:
    """``--enclave /NS/NODE``: the SROS2 enclave of stack process ``node`` under the robot's
    ``namespace`` (``/evie_sim`` under none). rcl reads it only when ROS_SECURITY_ENABLE is
    true; one enclave per process, so per-node permissions need one process per node."""
    return ["--enclave", "/" + "/".join(p for p in (namespace.strip("/"), node) if p)]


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
    return stop_processes([proc], timeout, signum)[0]


def stop_processes(procs: Sequence[subprocess.Popen], timeout: float = 10.0,
                   signum: int = signal.SIGTERM) -> list[int]:
    """:func:`stop_process` for several at once: each is sent ``signum`` first (they shut
    down side by side), then waited for until ``timeout`` seconds in all have passed (at
    least 0.1 s each), and killed if still running; returns their exit codes."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signum)
    deadline = time.monotonic() + timeout
    codes = []
    for proc in procs:
        try:
            codes.append(proc.wait(timeout=max(0.1, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            proc.kill()
            codes.append(proc.wait())
    return codes
