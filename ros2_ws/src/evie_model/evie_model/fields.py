"""Checks of the fields every model form's file carries: names, sample time, covariances,
fit figures, provenance (the lifted and the dictionary form read them alike).

Each takes the value as the file holds it and returns it checked and typed, or raises
:class:`evie_model.errors.ModelError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from evie_model.errors import ModelError
from evie_model.linsys import finite_array

__all__ = ["check_names", "check_covariance", "check_seconds", "check_fit", "check_source"]


def check_names(key: str, value) -> tuple[str, ...]:
    """A list of unique non-empty names (inputs, outputs), else ModelError(key)."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ModelError(key, f"must be a list of names, got {type(value).__name__}")
    names = tuple(value)
    if not names or not all(isinstance(s, str) and s for s in names):
        raise ModelError(key, f"must be a non-empty list of non-empty strings, got {value!r}")
    if len(set(names)) != len(names):
        raise ModelError(key, f"names must be unique, got {list(names)}")
    return names


def check_covariance(key: str, value, shape: tuple[int, int], symmetric: bool) -> np.ndarray:
    """A finite ``shape`` matrix, read-only; ``symmetric``: also symmetric and positive
    semi-definite (a covariance), else ModelError(key)."""
    arr = finite_array(value, shape, key, readonly=True)
    if symmetric:
        scale = max(float(np.max(np.abs(arr))), np.finfo(float).tiny)
        if np.max(np.abs(arr - arr.T)) > 1e-9 * scale:
            raise ModelError(key, "must be symmetric (it is a covariance)")
        if np.min(np.linalg.eigvalsh(arr)) < -1e-9 * scale:
            raise ModelError(key, "must be positive semi-definite (it is a covariance)")
    return arr


def check_seconds(value) -> float:
    """A model's sample time [s]: a finite number > 0, else ModelError("dt")."""
    try:
        dt = float(value)
    except (TypeError, ValueError):
        raise ModelError("dt", f"must be a number of seconds, got {value!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ModelError("dt", f"must be a finite sample time > 0 s, got {value!r}")
    return dt


def check_fit(value) -> dict[str, float]:
    """A model's fit mapping, names to finite % figures, else ModelError("fit")."""
    if not isinstance(value, Mapping):
        raise ModelError("fit", "must be a mapping of names to % figures")
    fit = {}
    for k, v in value.items():
        if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, int | float):
            raise ModelError("fit", f"entry {k!r}: {v!r} must map a name to a number (%)")
        if not math.isfinite(v):
            raise ModelError("fit", f"entry {k!r} is not finite ({v!r})")
        fit[k] = float(v)
    return fit


def check_source(value) -> dict:
    """A model's provenance mapping (a copy), else ModelError("source")."""
    if not isinstance(value, Mapping):
        raise ModelError("source", "must be a mapping (files, commands, dates, samples)")
    return dict(value)
