"""Named errors of the shared node plumbing, under one base."""

from __future__ import annotations

from pathlib import Path

__all__ = ["RosCommonError", "ParameterValueError", "FileRefusedError"]


class RosCommonError(ValueError):
    """Base class of every error this package raises on purpose."""


class ParameterValueError(RosCommonError):
    """A parameter value of the wrong type, outside its range or not one of its choices.

    ``reason`` is the message without the name (``"must be > 0, got -1"``): a caller with a
    named error of its own says ``f"{key}: {reason}"``.
    """

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = message if reason is None else reason


class FileRefusedError(RosCommonError):
    """A file that cannot be read as the small text file it should be; the message names the
    path and why (``reason``), and never quotes the file."""

    def __init__(self, what: str, path: Path, reason: str) -> None:
        super().__init__(f"{what} {path}: {reason}")
        self.path = path
        self.reason = reason
