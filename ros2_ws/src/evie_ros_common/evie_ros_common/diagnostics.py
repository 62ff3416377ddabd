"""One way to build a node's /diagnostics message (there is no diagnostic_updater on PyPI)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

__all__ = ["OK", "WARN", "ERROR", "STALE", "diagnostic_array", "status_name"]

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


def status_name(node: str, task: str) -> str:
    """A status name ``"<node>: <task>"`` from the node's fully qualified name: under no
    namespace ``evie_sim: plant``, under ``/r1`` ``r1/evie_sim: plant``, so that the robots
    sharing the global /diagnostics are told apart."""
    return f"{node.lstrip('/')}: {task}"


def diagnostic_array(name: str, hardware_id: str, level: bytes, message: str,
                     values: Mapping[str, Any], stamp: Time) -> DiagnosticArray:
    """A DiagnosticArray with one status: ``values`` become key/value pairs (``str()`` of
    each value), in their order."""
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
