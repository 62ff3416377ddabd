"""What the controller reads from a model file's metadata: operating region, input delay.

k_T comes from :func:`evie_model.model_file.thrust_coefficient`, as the observer's does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from .actuator import SetpointRange
from .errors import LimitsError

__all__ = ["identified_height_range", "usable_setpoints", "input_delay"]



def identified_height_range(source: Mapping[str, Any]) -> tuple[float, float] | None:
    """Height range [m] the model was identified on, from its ``source`` metadata.

    A linear model says nothing about where it stops being true, so the setpoint limits of a
    robot come from the data the model was fitted to: the identification records the range
    of heights it saw, and a setpoint outside it is extrapolation. Accepted forms, first
    match wins: ``source["operating_region"]["height"] = [lo, hi]``,
    ``source["height_range"] = [lo, hi]``, ``source["operating_region"] = {"height_min": lo,
    "height_max": hi}``. None when the model does not say (then only the configured limits
    apply).

    Raises
    ------
    LimitsError
        The metadata is present but not two finite numbers ``lo < hi``.
    """
    region = source.get("operating_region")
    value: Any = None
    if isinstance(region, Mapping):
        if "height" in region:
            value = region["height"]
        elif "height_min" in region and "height_max" in region:
            value = (region["height_min"], region["height_max"])
    if value is None and "height_range" in source:
        value = source["height_range"]
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise LimitsError(f"model operating region must be [h_min, h_max] in m, got "
                          f"{value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise LimitsError(f"model operating region must have h_min < h_max, got {value!r}")
    return lo, hi


def usable_setpoints(source: Mapping[str, Any], h_min: float, h_max: float,
                     voltage_margin: float) -> tuple[SetpointRange, str]:
    """Intersect the configured ``[h_min, h_max]`` with the model's operating region.

    Returns
    -------
    SetpointRange
        The accepted setpoints.
    str
        Where the limits came from (for diagnostics and refusals).

    Raises
    ------
    LimitsError
        The intersection is empty.
    """
    region = identified_height_range(source)
    if region is None:
        return SetpointRange(h_min, h_max, voltage_margin), "configured limits only"
    lo, hi = max(h_min, region[0]), min(h_max, region[1])
    if not lo < hi:
        raise LimitsError(
            f"configured setpoint limits [{h_min * 1e3:.3f}, {h_max * 1e3:.3f}] mm do not "
            f"overlap the model's operating region [{region[0] * 1e3:.3f}, "
            f"{region[1] * 1e3:.3f}] mm")
    return SetpointRange(lo, hi, voltage_margin), (
        f"model operating region [{region[0] * 1e3:.3f}, {region[1] * 1e3:.3f}] mm "
        f"within configured [{h_min * 1e3:.3f}, {h_max * 1e3:.3f}] mm")


def input_delay(source: Mapping[str, Any], fallback: int) -> tuple[int, str]:
    """Which model input a command is (see `evie_controller.plant.augmented`).

    ``source["input_delay"]`` (0 or 1) when the identification recorded how it aligned the
    pump command with the samples, else `fallback`. Returns the value and its origin.

    Raises
    ------
    LimitsError
        The recorded value is not 0 or 1.
    """
    if "input_delay" not in source:
        return int(fallback), "parameter"
    v = source["input_delay"]
    if isinstance(v, bool) or v not in (0, 1):
        raise LimitsError(f"model source.input_delay must be 0 or 1, got {v!r}")
    return int(v), "model file"
