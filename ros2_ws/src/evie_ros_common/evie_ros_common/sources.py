"""Which publisher an input topic is taken from: the trusted-source rule, ROS-free.

A loop input (``/evie/state``, ``/evie/pump_cmd``, ``/evie/estimate``, the known external
force) has one publisher that the loop is meant to hear. Any other process may publish on the
same topic (a test tool, a bag played by mistake, a flood); its messages are *foreign*: they
are counted and dropped before they are decoded, so a flood costs the loop the receive only.

The rule is set per input by a string (a node's ``<input>_source`` parameter):

``""`` (the default)
    Lock onto the first publisher one of whose messages the node accepts (a valid value on a
    valid stamp), then take that publisher only. When it leaves the graph (the simulator was
    restarted) the lock is released and the next accepted message locks again.
``"NAME"`` or ``"/NS/NAME"``
    Only publishers of the node of that name (fully qualified when it starts with ``/``).
``"*"``
    Every publisher (the first round's behaviour: tools that feed one input from several).

Publishers are told apart by their GID, which the middleware gives with every message.
Messages the trusted publisher sent that never arrived (a keep-last queue overwritten, a lost
sample) show as gaps in its publication sequence numbers and are counted as ``lost``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import Param, quote

__all__ = ["ANY", "LOCK_FIRST", "RELOCK_CHECK_PERIOD", "SourceCounts", "SourceLock",
           "check_source", "source_param"]

ANY = "*"
LOCK_FIRST = ""
#: How often [s] foreign traffic may make the lock ask the graph whether its publisher is
#: still there (a graph query costs about as much as a few messages).
RELOCK_CHECK_PERIOD = 0.5
#: Verdicts kept per lock (one entry per publisher GID seen): a process that creates
#: publishers in a loop cannot grow the cache without bound.
MAX_KNOWN = 256


def check_source(name: str, value: str) -> str:
    """``value`` if it is a source rule (``""``, ``"*"``, ``name`` or ``/ns/name``), else
    ``ParameterValueError`` naming ``name``."""
    if value in (ANY, LOCK_FIRST):
        return value
    body = value[1:] if value.startswith("/") else value
    parts = body.split("/")
    if not all(p and (p[0].isalpha() or p[0] == "_")
               and all(c.isalnum() or c == "_" for c in p) for p in parts) \
            or (len(parts) > 1 and not value.startswith("/")):
        raise ParameterValueError(f"{name} must be '', '*', a node name or /namespace/name, "
                                  f"got {quote(value)}")
    return value


def source_param(what: str) -> Param:
    """The read-only ``<input>_source`` parameter of an input carrying ``what``."""
    return Param(LOCK_FIRST, f"publisher trusted for {what}: '' = lock onto the first one "
                 "whose message is accepted, '*' = any, or a node name (/ns/name with a "
                 "namespace); other publishers' messages are counted as foreign and dropped "
                 "undecoded", read_only=True, check=check_source)


@dataclass
class SourceCounts:
    """What one input has seen (for /diagnostics)."""

    #: messages from the trusted publisher, handed to the node
    taken: int = 0
    #: messages from any other publisher, dropped undecoded (with those of them that never
    #: arrived: its sequence-number gaps)
    foreign: int = 0
    #: the trusted publisher's messages that never arrived (its sequence-number gaps)
    lost: int = 0
    #: admitted messages that did not decode (raw bytes forged on the topic's type)
    undecodable: int = 0
    #: locks taken (more than one: the trusted publisher was replaced)
    locks: int = 0


class SourceLock:
    """The trusted-source rule of one input (see the module docstring).

    Parameters
    ----------
    rule : str
        ``""``, ``"*"`` or a node name (:func:`check_source`).
    node_of : callable, optional
        ``node_of(gid)``: the fully qualified name (``/ns/name``) of the node that owns the
        publisher ``gid`` now, ``""`` while the graph does not know its name yet, None when
        the graph has no such publisher. Needed for the named rule and for releasing a lock.
    clock : callable
        Monotonic time [s].
    """

    def __init__(self, rule: str, node_of: Callable[[bytes], str | None] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        import time

        self.rule = check_source("source", rule)
        self._node_of = node_of or (lambda gid: None)
        self._clock = clock or time.monotonic
        self.counts = SourceCounts()
        self.locked: bytes | None = None
        self.locked_node = ""
        self._verdicts: dict[bytes, bool] = {}
        self._last_seq: dict[bytes, int] = {}
        self._next_check = 0.0

    # -- per message -----------------------------------------------------------------------
    def admit(self, gid: bytes, sequence: int) -> bool:
        """Whether message ``sequence`` of publisher ``gid`` is to be decoded and handed over.

        Foreign messages are counted here, with the ones of the same publisher that never
        arrived (its sequence-number gaps); so are the trusted publisher's lost ones. Under
        the lock-first rule a message while nothing is locked is admitted as a candidate:
        :meth:`taken` then locks onto its sender if the node accepted it.
        """
        gap = self._gap(gid, sequence)
        if self._trusted(gid):
            self.counts.lost += gap
            return True
        self.counts.foreign += 1 + gap
        return False

    def _gap(self, gid: bytes, sequence: int) -> int:
        last = self._last_seq.get(gid)
        if last is None and len(self._last_seq) >= MAX_KNOWN:
            self._last_seq.clear()
        if last is not None and sequence <= last:
            return 0  # a repeat or a reordering: no gap, and keep the newest
        self._last_seq[gid] = sequence
        return 0 if last is None else sequence - last - 1

    def _trusted(self, gid: bytes) -> bool:
        if self.rule == ANY or gid == self.locked:
            return True
        if self.rule == LOCK_FIRST:
            if self.locked is not None:
                self._maybe_release()
            return self.locked is None
        verdict = self._verdicts.get(gid)
        if verdict is None:
            name = self._node_of(gid)
            if not name:  # the graph does not know it (yet): no verdict to keep
                return True
            verdict = self._matches(name)
            if len(self._verdicts) >= MAX_KNOWN:
                self._verdicts.clear()
            self._verdicts[gid] = verdict
        return verdict

    def taken(self, gid: bytes, accepted: bool) -> None:
        """Book a message :meth:`admit` let through and whether the node accepted it (the
        lock-first rule locks onto the first publisher whose message was accepted)."""
        self.counts.taken += 1
        if self.rule == LOCK_FIRST and self.locked is None and accepted:
            self.locked = gid
            self.locked_node = self._node_of(gid) or ""
            self.counts.locks += 1

    # -- the lock --------------------------------------------------------------------------
    def _matches(self, node: str) -> bool:
        if self.rule.startswith("/"):
            return node == self.rule
        return node.rsplit("/", 1)[-1] == self.rule

    def _maybe_release(self) -> None:
        """Release the lock if its publisher has left the graph (checked at most every
        ``RELOCK_CHECK_PERIOD``)."""
        now = self._clock()
        if now < self._next_check:
            return
        self._next_check = now + RELOCK_CHECK_PERIOD
        if self.locked is not None and self._node_of(self.locked) is None:
            self.locked, self.locked_node = None, ""

    def describe(self) -> str:
        """The rule and what it holds now, for /diagnostics."""
        if self.rule == ANY:
            return "any publisher"
        if self.rule != LOCK_FIRST:
            return f"node {self.rule}"
        if self.locked is None:
            return "first valid publisher (none yet)"
        if not self.locked_node:
            self.locked_node = self._node_of(self.locked) or ""
        return f"locked on {self.locked_node or 'a publisher not in the graph'}"
