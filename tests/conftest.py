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

