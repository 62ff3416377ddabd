"""Session-wide test isolation for the EVIE workspace.

Every pytest session reserves its own ROS_DOMAIN_ID (ament's domain_coordinator holds a local
port per id, so concurrent sessions on this host never share one) and keeps DDS discovery on
this host, so test nodes never hear another session's nodes. ``ros_context`` gives each test a
private rclpy Context, as rclpy's own tests do, on a domain reserved for that test alone.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

import domain_coordinator
import pytest

# Held for the whole session: the reserved id is released in pytest_unconfigure.
_domain = domain_coordinator.domain_id()
os.environ["ROS_DOMAIN_ID"] = str(_domain.__enter__())
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def pytest_report_header(config: pytest.Config) -> str:
    return f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', 'unset')}"


def pytest_unconfigure(config: pytest.Config) -> None:
    _domain.__exit__(None, None, None)


@pytest.fixture
def ros_context() -> Iterator[object]:
    """A private, initialised rclpy Context on a domain of its own, shut down after the test.

    Each test gets a fresh domain id (reserved like the session's), so a node another test
    left behind in this process (an executor keeps destroyed nodes' entities alive until it
    shuts down) can never feed this test's nodes. Subprocesses use the session's
    ROS_DOMAIN_ID.
    """
    import rclpy

    with domain_coordinator.domain_id() as domain:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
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
