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
