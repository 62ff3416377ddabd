"""Session-wide test isolation for the EVIE workspace.

Every pytest session reserves its own ROS_DOMAIN_ID and keeps DDS discovery on this host, so
test nodes never hear another session's nodes. ``ros_domain`` gives a test a domain of its
own (for its in-process nodes and the processes it starts), ``ros_context`` a private rclpy
Context on it, as rclpy's own tests do. Reservations (``evie_ros_common.processes.
reserve_domain``) stay held for a while after a test and rotate through the ids, so the next
test never shares a domain with processes or DDS participants an earlier one is still
shutting down.

Under pytest-xdist (``make test``, ``make test-fast``: ``-n 2``) the workers share the
machine through a lock: a test marked ``solo`` (it asserts wall-clock timing: a loop's rate,
a latency, a timeout) runs with no other test beside it, so it sees no more load than it did
when the suite ran in one process; the other tests run two at a time.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import sys
import tempfile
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
    lock_dir = getattr(config, "_evie_lock_dir", None)
    if lock_dir is not None:  # the xdist controller, after its workers are gone
        shutil.rmtree(lock_dir, ignore_errors=True)


# -- solo tests under pytest-xdist ----------------------------------------------------------

_LOCK_KEY = "evie_lock_dir"


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    """(xdist controller) One lock directory for this run's workers, removed at the end."""
    config = node.config
    if getattr(config, "_evie_lock_dir", None) is None:
        config._evie_lock_dir = tempfile.mkdtemp(prefix="evie-pytest-lock-")
    node.workerinput[_LOCK_KEY] = config._evie_lock_dir


def _solo(item: pytest.Item) -> bool:
    return item.get_closest_marker("solo") is not None


class _MachineShare:
    """A worker's hold on the run's readers-writer lock: shared for a test, exclusive for a
    solo one.

    ``gate`` makes it fair: a solo test holds it while it waits for the tests running to
    end, so no worker starts another meanwhile (flock alone would let shared holders take
    turns for ever).
    """

    def __init__(self, lock_dir: str) -> None:
        # open for the worker's whole session (closed with the process)
        self._gate = open(os.path.join(lock_dir, "gate"), "a")
        self._run = open(os.path.join(lock_dir, "run"), "a")
        self.held: str | None = None  # "shared", "exclusive" or None

    def acquire(self, exclusive: bool) -> None:
        want = "exclusive" if exclusive else "shared"
        if self.held == want:
            return
        self.release()
        fcntl.flock(self._gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(self._run, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(self._gate, fcntl.LOCK_UN)
        self.held = want

    def release(self) -> None:
        if self.held is not None:
            fcntl.flock(self._run, fcntl.LOCK_UN)
            self.held = None


def pytest_configure(config: pytest.Config) -> None:
    lock_dir = getattr(config, "workerinput", {}).get(_LOCK_KEY)
    if lock_dir is not None:  # an xdist worker
        config._evie_share = _MachineShare(lock_dir)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """(xdist workers) The solo tests of a file last in it, one after another: each hands the
    machine on to the next, where apart each waited for the other worker's test to end."""
    if hasattr(config, "_evie_share"):
        files = {}
        for item in items:
            files.setdefault(item.nodeid.split("::", 1)[0], len(files))
        items.sort(key=lambda item: (files[item.nodeid.split("::", 1)[0]], _solo(item)))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    share = getattr(item.config, "_evie_share", None)
    if share is None:  # one process: every test runs alone already
        return (yield)
    share.acquire(exclusive=_solo(item))
    try:
        return (yield)
    finally:
        if not (_solo(item) and nextitem is not None and _solo(nextitem)):
            share.release()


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
