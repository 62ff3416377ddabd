"""The loop's names under a namespace (evie_ros_common.topics), without ROS."""

from __future__ import annotations

import pytest

from evie_ros_common.topics import (
    APPLY_FORCE,
    CLOCK,
    DIAGNOSTICS,
    LOOP_TOPICS,
    START,
    NamespaceError,
    bag_namespace,
    check_namespace,
    clock_remap,
    namespace_of,
    resolve,
    robot_namespaces,
    robot_view,
    under,
)


class TestNames:
    def test_no_namespace_gives_the_interface_names(self):
        assert [resolve(t) for t in LOOP_TOPICS] == [
            "/evie/state", "/evie/truth", "/evie/estimate", "/evie/pump_cmd"]
        assert (resolve(APPLY_FORCE), resolve(START)) == ("/evie_sim/apply_force",
                                                          "/evie_sim/start")
        assert [resolve(t, "/") for t in LOOP_TOPICS] == [resolve(t) for t in LOOP_TOPICS]

    def test_a_namespace_moves_the_robot_and_not_the_global_topics(self):
        assert resolve("evie/state", "evie2") == "/evie2/evie/state"
        assert resolve(START, "/a/b") == "/a/b/evie_sim/start"
        assert (resolve(CLOCK, "evie2"), resolve(DIAGNOSTICS, "evie2")) == ("/clock",
                                                                          "/diagnostics")
        assert under("/evie/truth", "r1") == "/r1/evie/truth"
        assert under("/clock", "r1") == "/clock"
        assert under("/r2/evie/truth", "r1") == "/r2/evie/truth"  # not a root robot topic

    def test_the_clock_remap_only_under_a_namespace(self):
        assert clock_remap("") == []
        assert clock_remap("r1") == ["-r", "/clock:=/r1/clock"]


class TestCheckNamespace:
    @pytest.mark.parametrize(("value", "expected"), [
        ("", ""), ("/", ""), ("evie2", "/evie2"), ("/evie2", "/evie2"), ("/a/b_1", "/a/b_1")])
    def test_valid(self, value, expected):
        assert check_namespace(value) == expected

    @pytest.mark.parametrize("value", [
        "1robot", "/a//b", "/a/", "a b", "r-1", "~/x", "{ns}", "/ä", "x" * 300, 5])
    def test_invalid_is_one_line_that_quotes_it(self, value):
        with pytest.raises(NamespaceError, match="namespace must be ") as err:
            check_namespace(value)
        assert "\n" not in str(err.value) and repr(value)[:20] in str(err.value)


class TestBags:
    ONE = ["/clock", "/r1/evie/state", "/r1/evie/truth", "/diagnostics"]
    TWO = ONE + ["/r2/evie/state"]

    def test_namespace_of(self):
        assert namespace_of("/evie/state") == ""
        assert namespace_of("/r1/evie/state") == "/r1"
        assert namespace_of("/a/b/evie/pump_cmd") == "/a/b"
        assert namespace_of("/clock") is None and namespace_of("/evie_sim/start") is None

    def test_the_only_robot_is_found(self):
        assert robot_namespaces(self.TWO) == ["/r1", "/r2"]
        assert bag_namespace(self.ONE) == "/r1"
        assert bag_namespace(["/evie/state", "/clock"]) == ""
        assert bag_namespace(["/clock"]) == ""  # no robot at all: the readers say what lacks

    def test_several_robots_need_a_name(self):
        with pytest.raises(NamespaceError, match=r"x.mcap holds several robots \(/r1, /r2\); "
                                                 r"name one with --namespace"):
            bag_namespace(self.TWO, where="x.mcap")
        assert bag_namespace(self.TWO, "r2") == "/r2"

    def test_a_namespace_not_in_the_bag_is_refused(self):
        with pytest.raises(NamespaceError, match="no robot under namespace /r3; robots: /r1"):
            bag_namespace(self.ONE, "r3")

    def test_robot_view_keys_one_robot_by_todays_names(self):
        view = robot_view({t: i for i, t in enumerate(self.TWO)}, "r1")
        assert view == {"/clock": 0, "/evie/state": 1, "/evie/truth": 2, "/diagnostics": 3}
