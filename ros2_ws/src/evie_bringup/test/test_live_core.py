"""The live bridge's ROS-free parts: which topics clients watch, and the shipped layout."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import pytest

from evie_bag.schema import message_definition
from evie_bringup.live.cli import port_number
from evie_bringup.live.demand import DEFAULT_TOPICS, Demand

LAYOUT = Path(__file__).resolve().parents[1] / "layouts" / "evie_live.json"
TYPES = {
    "/evie/state": "evie_msgs/msg/VerticalState",
    "/evie/truth": "evie_msgs/msg/SimTruth",
    "/evie/estimate": "evie_msgs/msg/GroundEffectEstimate",
    "/evie/pump_cmd": "evie_msgs/msg/PumpCommand",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


class TestDemand:
    def test_a_topic_is_watched_from_its_first_client_to_its_last(self):
        d = Demand()
        assert d.subscribe("/a", 1) is True
        assert d.subscribe("/a", 2) is False
        assert d.watched() == {"/a"} and d.clients("/a") == 2
        assert d.unsubscribe("/a", 1) is False
        assert d.unsubscribe("/a", 2) is True
        assert d.watched() == set() and d.clients("/a") == 0

    def test_repeated_and_unknown_events_change_nothing(self):
        d = Demand()
        assert d.subscribe("/a", 1) is True
        assert d.subscribe("/a", 1) is False
        assert d.unsubscribe("/a", 7) is False
        assert d.unsubscribe("/b", 1) is False
        assert d.unsubscribe("/a", 1) is True
        assert d.unsubscribe("/a", 1) is False

    def test_topics_are_independent(self):
        d = Demand()
        d.subscribe("/a", 1)
        d.subscribe("/b", 1)
        assert d.unsubscribe("/a", 1) is True
        assert d.watched() == {"/b"}


def test_the_default_topics_are_the_stacks_with_evie_ones_relative():
    assert {t.lstrip("/") for t in DEFAULT_TOPICS} == {t.lstrip("/") for t in TYPES} | {"clock"}
    assert all(not t.startswith("/") for t in DEFAULT_TOPICS if t.startswith("evie"))


@pytest.mark.parametrize("text, port", [("0", 0), ("8765", 8765), ("65535", 65535)])
def test_port_numbers(text, port):
    assert port_number(text) == port


@pytest.mark.parametrize("text, match", [("-1", "outside 0 to 65535"),
                                         ("65536", "outside"), ("ws", "not a number")])
def test_bad_port_numbers_are_one_line(text, match):
    with pytest.raises(argparse.ArgumentTypeError, match=match):
        port_number(text)


def _fields(type_name: str) -> set[str]:
    """Field names of a message's own definition (before its first dependency)."""
    own = message_definition(type_name).split("\n" + "=" * 80)[0]
    return {m.group(1) for m in re.finditer(r"^\s*\S+\s+(\w+)\s*(?:#.*)?$", own, re.M)}


class TestLayout:
    layout = json.loads(LAYOUT.read_text())

    def _panels(self, node) -> list[str]:
        if isinstance(node, str):
            return [node]
        return self._panels(node["first"]) + self._panels(node["second"])

    def test_every_panel_of_the_tree_is_configured_once(self):
        panels = self._panels(self.layout["layout"])
        assert sorted(panels) == sorted(self.layout["configById"])

    def test_every_plotted_path_is_a_field_of_a_stack_topic(self):
        paths = [p["value"] for c in self.layout["configById"].values()
                 for p in c.get("paths", [])]
        assert len(paths) >= 10
        for path in paths:
            topic, field = path.split(".", 1)
            assert field in _fields(TYPES[topic]), path

    def test_it_shows_height_forces_against_truth_voltage_and_status(self):
        paths = {p["value"] for c in self.layout["configById"].values()
                 for p in c.get("paths", [])}
        assert {"/evie/estimate.height", "/evie/truth.height",
                "/evie/estimate.ground_force", "/evie/truth.ground_force",
                "/evie/estimate.drag_force", "/evie/truth.drag_force",
                "/evie/pump_cmd.voltage", "/evie/estimate.status"} <= paths
        assert self.layout["configById"]["DiagnosticSummary!diagnostics"]["topicToRender"] == \
            "/diagnostics"
