"""The live bridge's ROS-free parts: which topics clients watch, the subprotocol
negotiation of its front, and the layouts (the shipped one and one for any namespace)."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import pytest

from evie_bag.schema import message_definition
from evie_bringup.live.cli import layout_path, port_number
from evie_bringup.live.demand import DEFAULT_TOPICS, Demand
from evie_bringup.live.front import (
    LEGACY_SUBPROTOCOL,
    SDK_SUBPROTOCOL,
    negotiate,
    offered_subprotocols,
    rewrite_request,
    rewrite_response,
)
from evie_bringup.live.layout import layout_for, write_layout
from evie_ros_common.topics import NamespaceError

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


def _request(*protocol_lines: str) -> bytes:
    lines = ["GET / HTTP/1.1", "Host: 127.0.0.1:8765", "Upgrade: websocket",
             "Connection: Upgrade", "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
             *protocol_lines, "Sec-WebSocket-Version: 13"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


_ACCEPTED = (b"HTTP/1.1 101 Switching Protocols\r\nconnection: Upgrade\r\nupgrade: websocket\r\n"
             b"sec-websocket-protocol: foxglove.sdk.v1\r\n"
             b"sec-websocket-accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n\r\n")


class TestSubprotocols:
    def test_every_header_and_name_offered_counts_in_order(self):
        head = _request("Sec-WebSocket-Protocol: a, foxglove.websocket.v1",
                        "sec-websocket-protocol:b")
        assert offered_subprotocols(head) == ["a", LEGACY_SUBPROTOCOL, "b"]
        assert offered_subprotocols(_request()) == []

    @pytest.mark.parametrize("offered, chosen", [
        ([SDK_SUBPROTOCOL], SDK_SUBPROTOCOL),
        ([LEGACY_SUBPROTOCOL], LEGACY_SUBPROTOCOL),
        ([LEGACY_SUBPROTOCOL, SDK_SUBPROTOCOL], SDK_SUBPROTOCOL),
        (["x", LEGACY_SUBPROTOCOL], LEGACY_SUBPROTOCOL),
        (["x"], None), ([], None)])
    def test_the_sdk_name_is_preferred_then_the_old_one(self, offered, chosen):
        assert negotiate(offered) == chosen

    def test_an_old_name_client_is_asked_for_as_the_sdk_name_and_answered_with_its_own(self):
        head = _request("Sec-WebSocket-Protocol: foxglove.websocket.v1")
        request, answer = rewrite_request(head)
        assert answer == LEGACY_SUBPROTOCOL
        assert offered_subprotocols(request) == [SDK_SUBPROTOCOL]
        assert request.replace(b"foxglove.sdk.v1", b"foxglove.websocket.v1") == head
        response = rewrite_response(_ACCEPTED, answer)
        assert offered_subprotocols(response) == [LEGACY_SUBPROTOCOL]
        assert response.replace(b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n", b"") == \
            _ACCEPTED.replace(b"sec-websocket-protocol: foxglove.sdk.v1\r\n", b"")
        assert response.endswith(b"\r\n\r\n")

    @pytest.mark.parametrize("lines", [
        ["Sec-WebSocket-Protocol: foxglove.sdk.v1"],
        ["Sec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1"],
        ["Sec-WebSocket-Protocol: other"], []])
    def test_every_other_request_goes_to_the_sdk_as_it_came(self, lines):
        head = _request(*lines)
        assert rewrite_request(head) == (head, None)

    def test_a_refusal_is_passed_on_unchanged(self):
        refusal = (b"HTTP/1.1 400 Bad Request\r\ncontent-length: 46\r\n\r\n")
        assert rewrite_response(refusal, LEGACY_SUBPROTOCOL) == refusal


def _robot_paths(layout: dict) -> list[str]:
    configs = layout["configById"].values()
    return ([p["value"] for c in configs for p in c.get("paths", [])]
            + [c["topicToRender"] for c in configs if "topicToRender" in c])


class TestLayoutForANamespace:
    template = json.loads(LAYOUT.read_text())

    def test_every_robot_topic_moves_under_the_namespace_and_diagnostics_stays(self):
        lab = layout_for("lab", self.template)
        moved = _robot_paths(lab)
        assert len(moved) == len(_robot_paths(self.template)) >= 11
        for before, after in zip(_robot_paths(self.template), moved, strict=True):
            if before.startswith("/evie/"):
                assert after == "/lab" + before
            else:
                assert after == before == "/diagnostics"
        assert lab["layout"] == self.template["layout"]  # the same panels, in the same place
        assert layout_for("/a/b", self.template)["configById"]["Plot!height"]["paths"][0][
            "value"] == "/a/b/evie/state.height"

    def test_the_root_robots_is_the_shipped_one(self):
        assert layout_for("", self.template) == self.template
        assert layout_for("/", self.template) == self.template

    def test_a_bad_namespace_is_one_line(self):
        with pytest.raises(NamespaceError, match="namespace must be"):
            layout_for("2lab", self.template)

    def test_it_is_written_whole_and_named_for_its_robot(self, tmp_path):
        path = write_layout(layout_path(tmp_path, "/lab"), "/lab")
        assert path == tmp_path / "evie_live_lab.json"
        assert layout_path(tmp_path, "") == tmp_path / "evie_live.json"
        assert layout_path(tmp_path, "a/b") == tmp_path / "evie_live_a_b.json"
        assert json.loads(path.read_text())["configById"]["Plot!height"]["paths"][1][
            "value"] == "/lab/evie/estimate.height"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["evie_live_lab.json"]
        with pytest.raises(OSError):
            write_layout(tmp_path / "missing" / "x.json", "/lab")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["evie_live_lab.json"]
