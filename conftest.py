"""Session-wide test isolation for the EVIE workspace.

Every pytest session reserves its own ROS_DOMAIN_ID and keeps DDS discovery on this host, so
test nodes never hear another session's nodes. ``ros_domain`` gives a test a domain of its
own (for its in-process nodes and the processes it starts), ``ros_context`` a private rclpy
Context on it, as rclpy's own tests do. Reservations (``evie_ros_common.processes.
reserve_domain``) stay held for a while after a test and rotate through the ids, so the next
test never shares a domain with processes or DDS participants an earlier one is still
shutting down.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from evie_ros_common.processes import reserve_domain

# The offline evaluation harness the target tests share with the benchmarks
# (benchmarks/evaluation.py) is not shipped in a package: tests import it from there.
sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))

# Held for the whole session: the reserved id is released in pytest_unconfigure.
_session_domain = reserve_domain()
os.environ["ROS_DOMAIN_ID"] = str(_session_domain.__enter__())
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def pytest_report_header(config: pytest.Config) -> str:
    return f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', 'unset')}"


def pytest_unconfigure(config: pytest.Config) -> None:
    _session_domain.__exit__(None, None, None)


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A ROS_DOMAIN_ID for this test alone, also set in the environment of the processes
    it starts."""
    with reserve_domain() as domain:
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        yield domain


@pytest.fixture
def ros_context(ros_domain: int) -> Iterator[object]:
    """A private, initialised rclpy Context on the test's own domain, shut down after it.

    A node another test left behind in this process (an executor keeps destroyed nodes'
    entities alive until it shuts down) can never feed this test's nodes.
    """
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture(scope="session")
def spin_until() -> Callable[..., bool]:
    """Spin an executor until ``predicate()`` is true or ``timeout`` seconds pass.

    Stateless, so session-scoped: module-scoped fixtures use it too.

    Returns the predicate's final value, so a test asserts on it: a bounded wait, never a
    bare sleep.
    """
    import time

    def _spin(executor, predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return bool(predicate())
            executor.spin_once(timeout_sec=0.01)
        return True

    return _spin
