"""Declaring a parameter table (:mod:`evie_ros_common.param_table`) on a node, checking a set
of changes against it, and the nodes' on-set-parameters callback as a template
(:class:`ParameterChanges`)."""

from __future__ import annotations

import copy
import re
from collections.abc import Mapping, Sequence
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import AUTO, Param, coerce, quote

_REFUSED = re.compile(r"Invalid parameter value \((.*)\) for parameter", re.DOTALL)

__all__ = ["descriptor", "declare", "merge_changes", "ParameterChanges"]


def descriptor(spec: Param, managed: bool = False) -> ParameterDescriptor:
    """The ParameterDescriptor of a table entry: description, read-only, range, choices.

    On a ``managed`` (lifecycle) node a read-only entry is declared settable: it is fixed
    from configure to cleanup by the node's on-set callback instead
    (:mod:`evie_ros_common.lifecycle`), so that it can be corrected while unconfigured.
    """
    fixed = spec.read_only and managed
    text = spec.description + (" [fixed while configured]" if fixed else "")
    desc = ParameterDescriptor(description=text, read_only=spec.read_only and not managed)
    default = spec.default
    if spec.auto:  # 'auto' (a string) or a double: rclpy checks the range of a double
        desc.dynamic_typing = True
        desc.floating_point_range = [FloatingPointRange(from_value=float(spec.range[0]),
                                                        to_value=float(spec.range[1]),
                                                        step=0.0)]
        desc.additional_constraints = (f"'{AUTO}' or a number in [{spec.range[0]:g}, "
                                       f"{spec.range[1]:g}]")
        return desc
    if spec.range is not None and isinstance(default, int) and not isinstance(default, bool):
        desc.integer_range = [IntegerRange(from_value=int(spec.range[0]),
                                           to_value=int(spec.range[1]), step=1)]
    elif spec.range is not None and isinstance(default, float):
        desc.floating_point_range = [FloatingPointRange(from_value=float(spec.range[0]),
                                                        to_value=float(spec.range[1]),
                                                        step=0.0)]
    elif spec.range is not None:
        desc.additional_constraints = (f"every element in [{spec.range[0]:g}, "
                                       f"{spec.range[1]:g}]")
    if spec.choices:
        desc.additional_constraints = "one of: " + ", ".join(spec.choices)
    return desc


def _declared(node: Node, name: str, default: Any, desc: ParameterDescriptor,
              spec: Param) -> Any:
    """``node.declare_parameter(name, default, desc).value``; a string list through
    :func:`_declared_strings`."""
    if spec.item is str and isinstance(default, list | tuple):
        return _declared_strings(node, name, list(default), desc)
    return node.declare_parameter(name, default, desc).value


def _declared_strings(node: Node, name: str, default: list[str],
                      desc: ParameterDescriptor) -> list[str]:
    """A string-list parameter, always initialised.

    rclpy takes an empty default list for a byte array (and then refuses the strings given
    for it), and rcl reads an empty list in a params file as no value at all, which leaves
    a statically typed parameter uninitialised: its node's get_parameters service then
    answers nothing (``ros2 param dump`` fails). So the parameter is declared as a string
    array, writable; given ``default`` when no value came; and only then made read-only
    when its descriptor says so (``set_descriptor``).
    """
    writable = copy.deepcopy(desc)  # rclpy keeps the descriptor object it is given
    writable.read_only = False
    value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY, writable).value
    if value is None:
        node.set_parameters([Parameter(name, Parameter.Type.STRING_ARRAY, default)])
        value = default
    if desc.read_only:
        desc.type = writable.type
        node.set_descriptor(name, desc)
    return list(value)


def declare(node: Node, table: Mapping[str, Param],
            defaults: Mapping[str, Any] | None = None, managed: bool = False
            ) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node``; their values, coerced.

    ``defaults`` replaces some of the table's defaults (a node class whose keyword
    arguments are its parameters' defaults); values given to the node still win.
    ``managed``: see :func:`descriptor`.

    Raises
    ------
    ParameterValueError
        A value given at start (``--ros-args -p``, a params file, overrides) is bad; the
        message names it (rclpy itself refuses values outside a numeric range).
    """
    values = {}
    defaults = defaults or {}
    for name, spec in table.items():
        default = coerce(name, spec, defaults[name]) if name in defaults else spec.default
        try:
            value = _declared(node, name, default, descriptor(spec, managed), spec)
        except InvalidParameterValueException as exc:  # rclpy's own range check
            bounds = f" outside [{spec.range[0]:g}, {spec.range[1]:g}]" if spec.range else ""
            raise ParameterValueError(f"{name} = {_refused_value(exc)}{bounds}") from None
        except InvalidParameterTypeException:
            raise ParameterValueError(f"{name} must be a {type(spec.default).__name__}, "
                                      f"got another type") from None
        values[name] = coerce(name, spec, value)
    return values


def _refused_value(exc: InvalidParameterValueException) -> str:
    """The value rclpy refused, as its message gives it (rclpy keeps only the parameter's
    name in ``args``: ``Invalid parameter value (VALUE) for parameter. Reason: ...``)."""
    match = _REFUSED.match(str(exc.args[0]) if exc.args else "")
    return quote(match.group(1)).strip("'") if match else "(a value rclpy refused)"


def merge_changes(table: Mapping[str, Param], current: Mapping[str, Any],
                  params: Sequence[Parameter]) -> dict[str, Any]:
    """``current`` with the table's parameters among ``params`` changed, all or nothing.

    Parameters not in the table (``use_sim_time``) are left to rclpy, and so is a string
    list without a value: the declaration of :func:`_declared_strings`, whose value it sets
    right after.

    Raises
    ------
    ParameterValueError
        The first bad value: nothing of the request may be applied.
    """
    values = dict(current)
    for p in params:
        spec = table.get(p.name)
        if spec is not None and not (p.value is None and spec.item is str):
            values[p.name] = coerce(p.name, spec, p.value)
    return values


class ParameterChanges:
    """A node's parameter changes, checked as a whole before rclpy takes them and applied
    after: validate, hold as pending, apply.

    A node (a subclass beside ``rclpy.node.Node``) calls :meth:`watch_parameters` once and
    gives two hooks: ``_checked_changes(params)`` returns what to apply (raising a
    ``ValueError`` with a one-line reason refuses the whole set) and
    ``_apply_changes(pending)`` applies it. ``_change_refusal(params)`` may refuse a set
    before it is checked (a managed node: what its lifecycle state fixes). Every refusal is
    logged as a warning and counted in ``parameter_refusals``.
    """

    parameter_refusals = 0

    def watch_parameters(self) -> None:
        """Register the two callbacks (the node's constructor, once)."""
        self._pending_changes: Any = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)

    def _change_refusal(self, params: list[Parameter]) -> str | None:
        """Why ``params`` are refused before any check, or None (the default: never)."""
        return None

    def _checked_changes(self, params: list[Parameter]) -> Any:
        raise NotImplementedError

    def _apply_changes(self, pending: Any) -> None:
        raise NotImplementedError

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        reason = self._change_refusal(params)
        if reason is None:
            try:
                self._pending_changes = self._checked_changes(params)
                return SetParametersResult(successful=True)
            except ValueError as exc:  # the named errors: ParameterValueError, SimError, ...
                reason = str(exc)
        self._pending_changes = None
        self.parameter_refusals += 1
        self.get_logger().warning(f"parameter change refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        pending, self._pending_changes = self._pending_changes, None
        if pending is not None:
            self._apply_changes(pending)
