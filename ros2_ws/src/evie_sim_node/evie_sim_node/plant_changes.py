"""Changes of the plant during a run: the robot or the surface no longer what it was.

A worn pump, another hull, a heavier payload: from a time on, some of the plant's parameters
take new values, and nobody tells the observer or the controller (a known force step is a
``buoyancy_change``, which the simulator reports in ``external_force``). The simulator node's
parameter ``plant_changes`` holds them as strings, one per change, so that the scenario's
changes reach the node like every other parameter and act at the same instants in the stack
and in ``simulate``:

    "<time s> <name>=<value> [<name>=<value> ...]"     e.g. "10.0 k_thrust=0.0017 gf_s=1.5"

with ``name`` a plant parameter (``PlantParams``; the same ranges as at start). A change
applies from the first simulator step that starts at or after its time (on the output grid:
a change at 10.0 s in a 100 Hz run acts over [10.00, 10.01) on); the safety limits of the
fallback voltage were checked for the robot at start, not for what it becomes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from evie_model.errors import ParameterError as PlantParameterError
from evie_model.plant_params import PlantParams, plant_parameter_table
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import coerce, quote
from evie_sim_node.errors import ParameterError

__all__ = ["PlantChange", "parse_plant_changes", "format_plant_change", "schedule"]


@dataclass(frozen=True)
class PlantChange:
    """From ``time`` [s] on, the plant parameters ``values`` (names of ``PlantParams``)."""

    time: float
    values: Mapping[str, Any]


def _checked_values(where: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """``raw`` coerced by the plant's parameter table (names, types, ranges)."""
    table = plant_parameter_table()
    if not raw:
        raise ParameterValueError(f"{where}: changes nothing (give name=value pairs)",
                                  "changes nothing")
    out = {}
    for name, value in raw.items():
        if name not in table:
            raise ParameterValueError(f"{where}: {quote(name)} is not a plant parameter",
                                      "not a plant parameter")
        out[name] = coerce(f"{where}: {name}", table[name], value)
    return out


def parse_plant_changes(lines: Sequence[str]) -> tuple[PlantChange, ...]:
    """The changes of the ``plant_changes`` parameter (module docstring), sorted by time.

    Raises
    ------
    ParameterValueError
        A line that is not ``time name=value ...``, a negative or non-finite time, an unknown
        name or a value outside its range (the message quotes the line).
    """
    changes = []
    for i, line in enumerate(lines):
        where = f"plant_changes[{i}]"
        parts = str(line).split()
        try:
            time = float(parts[0]) if parts else float("nan")
        except ValueError:
            time = float("nan")
        if not time >= 0.0 or time == float("inf"):
            raise ParameterValueError(f"{where}: {quote(line)} must start with a time >= 0 "
                                      f"[s]", "bad time")
        pairs = {}
        for part in parts[1:]:
            name, sep, value = part.partition("=")
            if not sep or not name:
                raise ParameterValueError(f"{where}: {quote(part)} is not name=value",
                                          "not name=value")
            pairs[name] = _number_or_text(value)
        changes.append(PlantChange(time, _checked_values(where, pairs)))
    return tuple(sorted(changes, key=lambda c: c.time))


def _number_or_text(value: str) -> Any:
    """A ``name=value`` value as the table's coercion expects it (numbers as floats)."""
    try:
        return float(value)
    except ValueError:
        return value


def format_plant_change(time: float, values: Mapping[str, Any]) -> str:
    """The parameter string of one change (what a scenario's ``plant_changes`` entry becomes).

    Raises
    ------
    ParameterValueError
        A name or value the plant does not take.
    """
    checked = _checked_values(f"plant change at {time:g} s", values)
    return " ".join([repr(float(time))] + [f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}"
                                           for k, v in checked.items()])


def schedule(plant: PlantParams, changes: Sequence[PlantChange]
             ) -> tuple[tuple[float, PlantParams], ...]:
    """The plant in effect from each change's time on: each change applied to the one before.

    Raises
    ------
    ParameterError
        A change that makes an invalid plant (e.g. ``v_max`` below ``v_min``).
    """
    out = []
    current = plant
    for change in changes:
        try:
            current = current.replace(**change.values)
        except PlantParameterError as exc:
            raise ParameterError(exc.field, f"{exc.reason} (plant change at "
                                 f"{change.time:g} s)") from None
        out.append((float(change.time), current))
    return tuple(out)
