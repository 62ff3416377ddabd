"""Named errors of the bringup tools (scenarios, stack, reports, bag export and import)."""

__all__ = [
    "BringupError", "ExportError", "LiveError", "RigLogError", "ScenarioError", "StackError",
]


class BringupError(ValueError):
    """Base class of every error the bringup tools raise on bad input."""


class ScenarioError(BringupError):
    """A scenario file is missing, malformed, or holds an invalid value (the key is named)."""


class StackError(BringupError):
    """The stack could not start or a node stopped the run."""


class RigLogError(BringupError):
    """A rig log cannot be imported; the message names the file, and the line and column."""


class ExportError(BringupError):
    """A bag cannot be exported as asked (output in the way, damaged bag, missing library)."""


class LiveError(BringupError):
    """The live bridge cannot start (port taken, address not available, bad topic name)."""
