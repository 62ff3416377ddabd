"""What a managed (lifecycle) node does in each state, without ROS: the rules the observer
and the controller share.

The states are ROS 2's primary states (design article "Managed nodes"): ``unconfigured``
(nothing loaded), ``inactive`` (configured: model loaded, law or filter designed, topics
created, but no input acts and nothing is published), ``active`` (estimating or commanding)
and ``finalized``. The rules:

- an input acts only while ``active``; otherwise it is counted and ignored (an inactive node
  locks onto no publisher either);
- a parameter marked read-only in the node's table is fixed from ``configure`` to
  ``cleanup``: it can be set while the node is unconfigured (then the next ``configure``
  uses it; the one way to fix a bad ``model_file`` without restarting the process), and is
  refused with the reason in any other state;
- /diagnostics runs in every state; it carries the state and the reason of the last failed
  transition (cleared by the next successful one), which is how a lifecycle manager learns
  why a ``change_state`` answered ``success: false`` (the service carries no reason).

The state itself is not kept here: :class:`Lifecycle` asks its node's state machine each
time (``state_of``; rclpy's, in :mod:`evie_ros_common.managed_node`), so the two can never
disagree. Between primary states the machine is in a transition state (``configuring``,
...): no input acts then and nothing counts as configured.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum

from evie_ros_common import diagnostics

__all__ = ["ManagedState", "Lifecycle", "STATE_KEY", "ERROR_KEY", "IGNORED_KEY"]

#: /diagnostics keys: the lifecycle state, the last failed transition's reason and the inputs
#: ignored while not active.
STATE_KEY = "lifecycle_state"
ERROR_KEY = "transition_error"
IGNORED_KEY = "inputs_ignored_not_active"


class ManagedState(Enum):
    """A lifecycle state (its label is ROS 2's): the four primary states, and the transition
    states a node passes through between them."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    CONFIGURING = "configuring"
    CLEANINGUP = "cleaningup"
    SHUTTINGDOWN = "shuttingdown"
    ACTIVATING = "activating"
    DEACTIVATING = "deactivating"
    ERRORPROCESSING = "errorprocessing"


@dataclass
class Lifecycle:
    """The rules that depend on a managed node's state, and what its transitions left.

    Attributes
    ----------
    state_of : callable
        ``state_of() -> ManagedState``: the node's state now (its state machine's).
    error : str
        ``"<transition> failed: <reason>"`` of the last failed transition; "" after a
        successful one.
    ignored : int
        Input messages that arrived while the node was not active.
    """

    state_of: Callable[[], ManagedState]
    error: str = ""
    ignored: int = 0
    _fixed: frozenset[str] = field(default_factory=frozenset)

    @classmethod
    def with_fixed(cls, state_of: Callable[[], ManagedState], names: Iterable[str]) -> Lifecycle:
        """A lifecycle of the node whose state ``state_of`` gives, whose parameters ``names``
        are fixed while configured."""
        return cls(state_of=state_of, _fixed=frozenset(names))

    @property
    def state(self) -> ManagedState:
        return self.state_of()

    @property
    def active(self) -> bool:
        return self.state is ManagedState.ACTIVE

    @property
    def configured(self) -> bool:
        """True while inactive or active: what configure made exists."""
        return self.state in (ManagedState.INACTIVE, ManagedState.ACTIVE)

    def succeeded(self) -> None:
        """A transition succeeded: the last failure no longer stands."""
        self.error = ""

    def failed(self, transition: str, reason: str) -> str:
        """A transition failed for ``reason`` (the node's state is unchanged); the line."""
        first = str(reason).strip().splitlines()
        self.error = f"{transition} failed: {first[0] if first else 'no reason given'}"
        return self.error

    def take(self) -> bool:
        """Whether an input message acts now (counted as ignored when not)."""
        if self.active:
            return True
        self.ignored += 1
        return False

    def refusal(self, names: Iterable[str]) -> str | None:
        """Why a change of the parameters ``names`` is refused in this state, or None."""
        fixed = sorted(set(names) & self._fixed)
        state = self.state
        if not fixed or state is ManagedState.UNCONFIGURED:
            return None
        return (f"{', '.join(fixed)} can only change while the node is unconfigured (it is "
                f"{state.value}: deactivate and cleanup, set it, configure again)")

    def summary(self, level: bytes, message: str,
                state: ManagedState | None = None) -> tuple[bytes, str]:
        """The /diagnostics level and message in ``state`` (default: now): the node's own
        while active, the state's otherwise (an error level after a failed transition)."""
        state = self.state if state is None else state
        if self.error:
            return diagnostics.ERROR, self.error
        if state is ManagedState.ACTIVE:
            return level, message
        waiting = {ManagedState.UNCONFIGURED: "unconfigured: waiting for configure",
                   ManagedState.INACTIVE: "inactive: configured, waiting for activate",
                   ManagedState.FINALIZED: "finalized: shut down"}.get(state, f"{state.value}")
        return diagnostics.WARN, waiting

    def values(self, state: ManagedState | None = None) -> dict[str, str]:
        """The /diagnostics values in ``state`` (default: now)."""
        state = self.state if state is None else state
        return {STATE_KEY: state.value, ERROR_KEY: self.error, IGNORED_KEY: str(self.ignored)}
