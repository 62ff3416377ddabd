"""The trusted-source rule (evie_ros_common.sources), without ROS."""

from __future__ import annotations

import pytest

from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import coerce
from evie_ros_common.sources import RELOCK_CHECK_PERIOD, SourceLock, check_source, source_param

SIM, CTRL, FLOOD = b"s" * 16, b"c" * 16, b"f" * 16


class Graph:
    """Publisher GID -> fully qualified node name; a fake clock."""

    def __init__(self, **nodes: bytes) -> None:
        self.nodes = {gid: f"/{name}" for name, gid in nodes.items()}
        self.t = 0.0
        self.queries = 0

    def node_of(self, gid: bytes) -> str | None:
        self.queries += 1
        return self.nodes.get(gid)


def _feed(lock: SourceLock, gid: bytes, seqs, accepted: bool = True) -> list[bool]:
    out = []
    for seq in seqs:
        ok = lock.admit(gid, seq)
        if ok:
            lock.taken(gid, accepted)
        out.append(ok)
    return out


def test_lock_first_takes_the_first_accepted_publisher_and_counts_the_rest():
    g = Graph(evie_sim=SIM, flood=FLOOD)
    lock = SourceLock("", g.node_of, lambda: g.t)
    assert _feed(lock, FLOOD, [1, 2], accepted=False) == [True, True]  # NaN: no lock
    assert lock.locked is None
    assert _feed(lock, SIM, [1, 2, 3]) == [True] * 3
    assert lock.locked == SIM and lock.describe() == "locked on /evie_sim"
    assert _feed(lock, FLOOD, range(3, 1003)) == [False] * 1000
    assert (lock.counts.foreign, lock.counts.taken, lock.counts.lost) == (1000, 5, 0)
    assert g.queries <= 3  # the graph is asked at most once per RELOCK_CHECK_PERIOD


def test_sequence_gaps_are_lost_for_the_trusted_and_foreign_for_the_others():
    g = Graph(evie_sim=SIM, flood=FLOOD)
    lock = SourceLock("", g.node_of, lambda: g.t)
    _feed(lock, SIM, [1, 2, 5, 6, 6, 4, 10])  # 3, 4 and 7..9 never came; 6 and 4 repeats
    assert lock.counts.lost == 2 + 3
    _feed(lock, FLOOD, [1, 50, 100])
    assert lock.counts.foreign == 100  # the 97 that never arrived included


def test_the_lock_is_released_when_its_publisher_leaves_the_graph():
    g = Graph(evie_sim=SIM)
    lock = SourceLock("", g.node_of, lambda: g.t)
    _feed(lock, SIM, [1, 2])
    del g.nodes[SIM]  # the simulator restarts under a new GID
    new_sim = b"n" * 16
    g.nodes[new_sim] = "/evie_sim"
    g.t = 10.0
    assert _feed(lock, new_sim, [1, 2]) == [True, True]
    assert lock.locked == new_sim and lock.counts.locks == 2 and lock.counts.foreign == 0


def test_a_lock_on_a_publisher_still_in_the_graph_holds_against_a_second_one():
    g = Graph(evie_sim=SIM, other=FLOOD)
    lock = SourceLock("", g.node_of, lambda: g.t)
    _feed(lock, SIM, [1])
    for t in range(10):
        g.t = t * RELOCK_CHECK_PERIOD
        assert lock.admit(FLOOD, t + 1) is False
    assert lock.locked == SIM


@pytest.mark.parametrize("rule", ["evie_sim", "/evie_sim"])
def test_the_named_rule_trusts_that_node_only(rule):
    g = Graph(evie_sim=SIM, flood=FLOOD)
    lock = SourceLock(rule, g.node_of)
    assert _feed(lock, FLOOD, [1, 2], accepted=True) == [False, False]
    assert _feed(lock, SIM, [1, 2]) == [True, True]
    assert lock.counts.foreign == 2 and lock.locked is None
    assert g.queries == 2  # one verdict per publisher, kept


def test_the_named_rule_admits_a_publisher_the_graph_cannot_name_yet_without_a_verdict():
    g = Graph()
    lock = SourceLock("evie_sim", g.node_of)
    assert lock.admit(SIM, 1)  # discovery lag: not yet known, not refused
    g.nodes[SIM] = "/evie_sim"
    assert lock.admit(SIM, 2)
    g.nodes[FLOOD] = "/x"
    assert not lock.admit(FLOOD, 1)


def test_any_admits_everyone():
    lock = SourceLock("*")
    assert _feed(lock, SIM, [1]) + _feed(lock, FLOOD, [1]) == [True, True]
    assert lock.counts.foreign == 0 and lock.describe() == "any publisher"


@pytest.mark.parametrize("value", ["evie_sim", "/evie_sim", "/robot1/evie_sim", "", "*"])
def test_source_rules_that_parse(value):
    assert check_source("x", value) == value
    assert coerce("x", source_param("/evie/state"), value) == value


@pytest.mark.parametrize("value", ["robot1/evie_sim", "evie sim", "1sim", "/", "//a", "a*"])
def test_source_rules_that_do_not_parse_are_one_line(value):
    with pytest.raises(ParameterValueError, match=r"^x must be '', '\*', a node name") as exc:
        coerce("x", source_param("/evie/state"), value)
    assert "\n" not in str(exc.value)
