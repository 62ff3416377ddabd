"""Named errors of the model layer (the model forms and their file, the linear-system helpers,
the plant physics), under one base; each says which field, key or row and why."""

from __future__ import annotations

__all__ = [
    "EvieModelError",
    "DataShapeError",
    "IllConditionedError",
    "UnobservableError",
    "ModelError",
    "ModelFileError",
    "ParameterError",
    "GroundForceTableError",
]


class EvieModelError(ValueError):
    """Base class of every error this package raises on purpose."""


class DataShapeError(EvieModelError):
    """Arrays have the wrong number of dimensions, rows or channels."""


class IllConditionedError(EvieModelError):
    """A matrix that must be inverted is (numerically) singular: poor excitation or a bad C."""


class UnobservableError(EvieModelError):
    """The measured outputs do not observe the whole lifted state."""


class ModelError(EvieModelError):
    """A model's fields are inconsistent (shapes, non-finite values, dt <= 0)."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}")


class ModelFileError(ModelError):
    """A model file cannot be read or written; names the file, the offending key and why."""

    def __init__(self, key: str, reason: str, path: str | None = None) -> None:
        self.path = path
        ModelError.__init__(self, key, reason)
        if path is not None:
            self.args = (f"{path}: {key}: {reason}",)


class ParameterError(EvieModelError):
    """A plant, sensor or scenario parameter is invalid.

    Parameters
    ----------
    field : str
        Name of the offending parameter (as spelled in the dataclass / ROS parameter).
    reason : str
        Why the value is refused, e.g. ``"must be > 0, got -0.3"``.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"parameter '{field}': {reason}")


class GroundForceTableError(EvieModelError):
    """A ground-force table (CSV of h [m], Fg [N]) is malformed.

    Parameters
    ----------
    source : str
        File name (or ``"<array>"``) of the table.
    row : int or None
        1-based data row (after the header) that is wrong; None when the whole table is at
        fault (too few rows, wrong columns).
    reason : str
        What is wrong.
    """

    def __init__(self, source: str, row: int | None, reason: str) -> None:
        self.source = source
        self.row = row
        self.reason = reason
        where = f"row {row}" if row is not None else "table"
        super().__init__(f"ground-force table {source}: {where}: {reason}")
