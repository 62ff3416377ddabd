"""Bring managed nodes up through their lifecycle services, in order (Nav2's lifecycle manager
does the same): configure each, then activate each, and stop at the first failure with the
node's name and its reason.

``lifecycle_msgs/srv/ChangeState`` answers only ``success``; the reason of a failure comes
from the node's /diagnostics (``transition_error``, :mod:`evie_ros_common.lifecycle`), which
it publishes at once when a transition fails (and once a second after).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node

from evie_bringup.errors import StackError
from evie_ros_common.lifecycle import ERROR_KEY
from evie_ros_common.topics import DIAGNOSTICS

__all__ = ["LifecycleManager"]

#: (label, transition id, the primary state it leads to), in the order of a bring-up.
_STEPS = (("configure", Transition.TRANSITION_CONFIGURE, State.PRIMARY_STATE_INACTIVE),
          ("activate", Transition.TRANSITION_ACTIVATE, State.PRIMARY_STATE_ACTIVE))
#: [s] how long a call waits for its answer before the node's state is asked (and the call
#: made again): longer than a transition takes on a loaded machine (about 2 s for the
#: observer's configure).
RETRY = 5.0


class LifecycleManager:
    """Drives the nodes ``names`` (in that order) through ``<name>/change_state``.

    Parameters
    ----------
    node : rclpy.node.Node
        A node spun by the caller's executor, in the managed nodes' namespace: it holds the
        clients and the /diagnostics subscription until :meth:`close`.
    names : sequence of str
        The managed nodes, in the order they come up.
    spin : callable
        ``spin()`` spins the executor once, briefly, and raises if the run must stop (a
        node process exited).
    """

    def __init__(self, node: Node, names: Sequence[str], spin: Callable[[], None]) -> None:
        self._node = node
        self._names = list(names)
        self._spin = spin
        # Relative names: the nodes are in ``node``'s namespace (the robot's), and so are
        # their lifecycle services; their /diagnostics statuses are named ``ns/name: task``.
        self._change = {n: node.create_client(ChangeState, f"{n}/change_state")
                        for n in names}
        self._get = {n: node.create_client(GetState, f"{n}/get_state") for n in names}
        ns = node.get_namespace().rstrip("/")
        self._by_status = {f"{ns}/{n}".lstrip("/"): n for n in names}
        self._errors: dict[str, str] = {}
        self._diagnostics = node.create_subscription(DiagnosticArray, DIAGNOSTICS,
                                                     self._on_diagnostics, 10)

    def bring_up(self, timeout: float = 30.0, settle: float = 0.5) -> None:
        """Configure every node, then activate every node, each in order.

        ``settle`` [s]: how long to wait after the services appear before the first call (a
        response can be lost while the client's reply reader is still matching; a call left
        unanswered for ``RETRY`` s is followed by the node's state, and asked again only if
        the node is not where it would have led).

        Raises
        ------
        StackError
            ``<node>: <transition> failed: <reason>``, or a node that does not answer.
        """
        self._wait_for_services(timeout)
        self._spin_for(settle)
        for label, transition, goal in _STEPS:
            for name in self._names:
                self._transition(name, label, transition, goal, timeout)

    def close(self) -> None:
        """Destroy the clients and the subscription."""
        for client in (*self._change.values(), *self._get.values()):
            self._node.destroy_client(client)
        self._node.destroy_subscription(self._diagnostics)

    # ---------------------------------------------------------------- steps
    def _wait_for_services(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for name in self._names:
            for client in (self._change[name], self._get[name]):
                while not client.service_is_ready():
                    if time.monotonic() > deadline:
                        raise StackError(f"{name}: {client.srv_name} not available after "
                                         f"{timeout:.0f} s (is it a lifecycle node?)")
                    self._spin()

    def _transition(self, name: str, label: str, transition: int, goal: int,
                    timeout: float) -> None:
        self._errors.pop(name, None)
        request = ChangeState.Request(transition=Transition(id=transition))
        deadline = time.monotonic() + timeout
        while True:
            answer = self._call(self._change[name], request, deadline, timeout)
            if answer is not None:
                if not answer.success:
                    raise StackError(f"{name}: {self._reason(name, label)}")
                break
            # No answer yet: the node may be busy with the transition, or its answer was lost
            # (a reply reader still matching, under load). Where it stands says which: at the
            # goal, the transition happened; else it is asked again.
            if self._state(name, deadline, timeout).id == goal:
                return
        state = self._state(name, deadline, timeout)
        if state.id != goal:
            raise StackError(f"{name}: {label} answered success but the node is "
                             f"{state.label}")

    def _state(self, name: str, deadline: float, timeout: float) -> State:
        """The node's lifecycle state, asked again every ``RETRY`` s until ``deadline`` (a
        question without side effects)."""
        while True:
            answer = self._call(self._get[name], GetState.Request(), deadline, timeout)
            if answer is not None:
                return answer.current_state

    def _call(self, client: object, request: object, deadline: float, timeout: float
              ) -> object | None:
        """The answer to ``request``; None after ``RETRY`` s without one.

        Raises
        ------
        StackError
            Still no answer at ``deadline`` (monotonic [s], ``timeout`` after the step
            began).
        """
        future = client.call_async(request)
        give_up = min(deadline, time.monotonic() + RETRY)
        while not future.done():
            if time.monotonic() > deadline:
                raise StackError(f"no answer from {client.srv_name} after {timeout:.0f} s")
            if time.monotonic() > give_up:
                client.remove_pending_request(future)
                return None
            self._spin()
        return future.result()

    def _reason(self, name: str, label: str, wait: float = 3.0) -> str:
        """The node's one line on /diagnostics about the failure (``wait`` [s] at most)."""
        deadline = time.monotonic() + wait
        while name not in self._errors and time.monotonic() < deadline:
            self._spin()
        return self._errors.get(name, f"{label} failed (no reason on /diagnostics)")

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        for status in array.status:
            name = self._by_status.get(status.name.split(":", 1)[0])
            if name is None:
                continue
            error = next((kv.value for kv in status.values if kv.key == ERROR_KEY), "")
            if error:
                self._errors[name] = error

    def _spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._spin()
