"""A node's parameters as one ROS-free table: type, default, range, unit, meaning, read-only.

Each package writes its table once (a dict of :class:`Param`) next to its core, where the
offline tools read it too; :mod:`evie_ros_common.node_params` declares it on a node as
``ParameterDescriptor``\\ s with the ranges (so every ROS client sees them and rclpy enforces
them), and both coerce values with :func:`coerce`. This module never imports rclpy.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from evie_ros_common.errors import ParameterValueError

__all__ = ["AUTO", "Param", "MAX_ITEMS", "MAX_STRING", "QUOTE_LIMIT", "quote", "coerce",
           "defaults", "resolve", "finite", "positive", "choice"]

#: Longest string parameter [characters]: every string parameter here is a path (PATH_MAX is
#: 4096 on Linux), a topic, a frame or a choice. A longer one is refused before it is kept.
MAX_STRING = 4096
#: Longest echo of a value in an error message [characters].
QUOTE_LIMIT = 80
#: Most items of a string-list parameter (topics, remaps).
MAX_ITEMS = 1000
#: The value of a number parameter the node derives itself (:attr:`Param.auto`).
AUTO = "auto"


def quote(value: Any, limit: int = QUOTE_LIMIT) -> str:
    """``repr(value)`` cut to ``limit`` characters (with how long it was), for messages: a
    refusal never echoes a megabyte back into the log."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = f"{len(value):,} characters" if isinstance(value, str) else f"{len(text):,} " \
        "characters as text"
    return f"{text[:limit]}... ({size})"


@dataclass(frozen=True)
class Param:
    """One parameter.

    Attributes
    ----------
    default : bool, int, float, str or list of float
        The value when none is given; its type is the parameter's type (an int given for a
        float is converted, a list must keep the default's length).
    description : str
        What it means, starting with its unit in brackets (``"[s] ..."``) when it has one.
    range : (float, float) or None
        Inclusive bounds of a number (and of every element of a list).
    read_only : bool
        Set at start only.
    choices : tuple of str
        The allowed values of a string.
    item : type
        Of a list: ``float`` (a fixed-length list of numbers, the default's length) or
        ``str`` (a list of strings of any length up to ``MAX_ITEMS``).
    auto : bool
        A number (a float in ``range``) or the string :data:`AUTO`: the node derives the
        value itself (from the plant, the model). Its default is then ``AUTO``; on a node it
        is declared with dynamic typing, so ``-p name:=8.0`` and ``name: auto`` both work.
    check : callable, optional
        ``check(name, value)``, called after the type and range checks: returns the value or
        raises ``ParameterValueError`` (a string with a grammar, such as a source rule).
    """

    default: Any
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()
    check: Callable[[str, Any], Any] | None = None
    item: type = float
    auto: bool = False

    def __post_init__(self) -> None:
        if self.auto and (self.range is None or self.default != AUTO):
            raise ValueError(f"an auto parameter needs a range and the default {AUTO!r}")
        coerce("default", self, self.default)  # a table that contradicts itself fails early


def _refuse(name: str, reason: str) -> ParameterValueError:
    return ParameterValueError(f"{name} {reason}", reason)


def _number(name: str, value: Any, kind: type, spec: Param) -> float | int:
    # numbers.Real: numpy's scalars too (an np.float32 from an array is a number here)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _refuse(name, f"must be a {kind.__name__} (a number), got {quote(value)}")
    if kind is int and not isinstance(value, numbers.Integral):
        raise _refuse(name, f"must be an integer, got {quote(value)}")
    value = kind(value)
    if kind is float and not math.isfinite(value):
        raise _refuse(name, f"must be finite, got {value}")
    if spec.range is not None and not spec.range[0] <= value <= spec.range[1]:
        raise _refuse(name, f"must be in [{spec.range[0]:g}, {spec.range[1]:g}], got "
                      f"{value:g}")
    return value


def coerce(name: str, spec: Param, value: Any) -> Any:
    """``value`` as ``spec``'s type, checked against its range or choices (and its
    ``check``).

    Raises
    ------
    ParameterValueError
        One line naming the parameter and what is wrong (``reason``: the same without the
        name).
    """
    value = _typed(name, spec, value)
    return spec.check(name, value) if spec.check is not None else value


def _string(name: str, spec: Param, value: Any) -> str:
    if not isinstance(value, str):
        raise _refuse(name, f"must be a string, got {quote(value)}")
    if len(value) > MAX_STRING:
        raise _refuse(name, f"has {len(value):,} characters, more than the {MAX_STRING} a "
                      f"string parameter may have: {quote(value)}")
    if spec.choices and value not in spec.choices:
        raise _refuse(name, f"must be one of {', '.join(spec.choices)}, got {quote(value)}")
    return value


def _auto_or_number(name: str, spec: Param, value: Any) -> float | str:
    if isinstance(value, str) and value == AUTO:
        return AUTO
    lo, hi = spec.range
    if isinstance(value, bool) or not isinstance(value, numbers.Real) \
            or not math.isfinite(value) or not lo <= value <= hi:
        raise _refuse(name, f"must be '{AUTO}' or a number in [{lo:g}, {hi:g}], got "
                      f"{quote(value)}")
    return float(value)


def _typed(name: str, spec: Param, value: Any) -> Any:
    if spec.auto:
        return _auto_or_number(name, spec, value)
    default = spec.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise _refuse(name, f"must be true or false, got {quote(value)}")
        return value
    if isinstance(default, int | float):
        return _number(name, value, type(default), spec)
    if isinstance(default, str):
        return _string(name, spec, value)
    if isinstance(default, list | tuple):
        if isinstance(value, str) or not hasattr(value, "__len__"):
            what = "strings" if spec.item is str else f"{len(default)} numbers"
            raise _refuse(name, f"must be a list of {what}")
        if spec.item is str:
            if len(value) > MAX_ITEMS:
                raise _refuse(name, f"has {len(value):,} items, more than {MAX_ITEMS:,}")
            return [_string(f"{name}[{i}]", spec, v) for i, v in enumerate(value)]
        if len(value) != len(default):
            raise _refuse(name, f"needs {len(default)} values, got {len(value)}")
        return [_number(f"{name}[{i}]", float(v) if isinstance(v, int) and not
                        isinstance(v, bool) else v, float, spec) for i, v in enumerate(value)]
    raise _refuse(name, f"unsupported parameter type {type(default).__name__}")


# -- the checks of values that are not node parameters (scenario keys, model options) -------
def finite(name: str, value: Any) -> float:
    """``value`` as a finite float, else ``ParameterValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) \
            or not math.isfinite(value):
        raise _refuse(name, f"must be a finite number, got {quote(value)}")
    return float(value)


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0, else ``ParameterValueError`` naming ``name``."""
    value = finite(name, value)
    if not value > 0.0:
        raise _refuse(name, f"must be > 0, got {value:g}")
    return value


def choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """``value`` if it is one of ``choices``, else ``ParameterValueError`` naming ``name``."""
    if not isinstance(value, str) or value not in choices:
        raise _refuse(name, f"must be one of {', '.join(choices)}, got {quote(value)}")
    return value


def defaults(table: Mapping[str, Param]) -> dict[str, Any]:
    """Every parameter's default."""
    return {name: spec.default for name, spec in table.items()}


def resolve(table: Mapping[str, Param], values: Mapping[str, Any]) -> dict[str, Any]:
    """The defaults overridden by ``values``, each coerced.

    Raises
    ------
    ParameterValueError
        A value is bad, or names no parameter of the table.
    """
    unknown = sorted(set(values) - set(table))
    if unknown:
        raise ParameterValueError(f"unknown parameter(s) {', '.join(unknown)}")
    out = defaults(table)
    for name, value in values.items():
        out[name] = coerce(name, table[name], value)
    return out

