"""What the live bridge serves, and which topics Foxglove clients watch (ROS-free)."""

from __future__ import annotations

from evie_ros_common.topics import CLOCK, DIAGNOSTICS, LOOP_TOPICS

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_TOPICS", "Demand"]

DEFAULT_HOST = "127.0.0.1"  # loopback: another interface only when asked for (--host)
DEFAULT_PORT = 8765  # foxglove_bridge's

#: The stack's topics (``evie_ros_common.topics``). The loop's are relative, so a bridge
#: started in the stack's namespace (``--ros-args -r __ns:=/NS``) finds them under
#: ``/NS/evie/...``; ``/clock`` and ``/diagnostics`` are global (``stack --namespace`` also
#: remaps the bridge's ``/clock`` to its robot's, as it does for every node but the simulator).
DEFAULT_TOPICS = (*LOOP_TOPICS, DIAGNOSTICS, CLOCK)


class Demand:
    """The clients subscribed to each topic, from the server's subscribe and unsubscribe
    events; a topic is watched while at least one client subscribes to it.

    A client that subscribes twice (or unsubscribes what it never subscribed) changes nothing,
    so the answers stay right whatever order the events come in.
    """

    def __init__(self) -> None:
        self._clients: dict[str, set[int]] = {}

    def subscribe(self, topic: str, client: int) -> bool:
        """Record that ``client`` subscribes to ``topic``; True if it is the first client."""
        clients = self._clients.setdefault(topic, set())
        first = not clients
        clients.add(client)
        return first

    def unsubscribe(self, topic: str, client: int) -> bool:
        """Record that ``client`` left ``topic``; True if no client watches it any more."""
        clients = self._clients.get(topic)
        if not clients or client not in clients:
            return False
        clients.discard(client)
        if clients:
            return False
        del self._clients[topic]
        return True

    def watched(self) -> set[str]:
        """The topics at least one client subscribes to."""
        return set(self._clients)

    def clients(self, topic: str) -> int:
        """How many clients subscribe to ``topic``."""
        return len(self._clients.get(topic, ()))
