"""One way to build a node's /diagnostics message (there is no diagnostic_updater on PyPI)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

__all__ = ["OK", "WARN", "ERROR", "STALE", "diagnostic_array"]

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


def diagnostic_array(name: str, hardware_id: str, level: bytes, message: str,
                     values: Mapping[str, Any], stamp: Time) -> DiagnosticArray:
    """A DiagnosticArray with one status: ``values`` become key/value pairs (``str()`` of
    each value), in their order."""
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
