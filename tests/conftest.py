"""Fixtures the integration tests share (the session's ROS isolation is in the root
conftest.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest


@pytest.fixture
def closing() -> Iterator[Callable[[Any], Any]]:
    """``keep(obj)`` returns ``obj`` and closes it (``obj.close()``) after the test, newest
    first: the rigs of node tests, whatever the test's outcome."""
    made: list[Any] = []

    def keep(obj: Any) -> Any:
        made.append(obj)
        return obj

    yield keep
    for obj in reversed(made):
        obj.close()


#: The stack runs of test_stack.py that start the nodes as processes (15 to 30 s each).
_SLOW_STACK_RUNS = frozenset({
    "test_multi_process_lockstep_run_records_every_sample_once_from_the_start",
    "test_multi_process_stack_stops_on_sigterm_with_a_readable_bag",
    "test_the_node_processes_die_with_a_killed_stack",
})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the multi-process stack runs ``slow`` (``make test-fast`` leaves them out)."""
    for item in items:
        if item.path.name == "test_stack.py" and item.name in _SLOW_STACK_RUNS:
            item.add_marker(pytest.mark.slow)
