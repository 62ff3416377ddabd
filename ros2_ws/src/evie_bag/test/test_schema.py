"""Schema text and type hashes match the installed definitions in rosbag2's layout."""

from __future__ import annotations

import json
import os

import pytest
from ament_index_python.packages import get_package_share_directory

from evie_bag import (
    UnknownMessageTypeError,
    field_units,
    message_definition,
    schema_name,
    type_description_hash,
)
from evie_bag.schema import SEPARATOR


def _msg(pkg: str, name: str) -> str:
    with open(os.path.join(get_package_share_directory(pkg), "msg", name + ".msg")) as f:
        return f.read()


def _msg_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("MSG: ")]


class TestDefinition:
    def test_vertical_state_is_own_text_then_header_then_time(self):
        expected = (
            _msg("evie_msgs", "VerticalState")
            + f"\n{SEPARATOR}\nMSG: std_msgs/Header\n"
            + _msg("std_msgs", "Header")
            + f"\n{SEPARATOR}\nMSG: builtin_interfaces/Time\n"
            + _msg("builtin_interfaces", "Time")
        )
        assert message_definition("evie_msgs/msg/VerticalState") == expected

    def test_separators_are_exactly_80(self):
        text = message_definition("diagnostic_msgs/msg/DiagnosticArray")
        bars = [line for line in text.splitlines() if set(line) == {"="}]
        assert bars and all(len(line) == 80 for line in bars)

    def test_dependencies_depth_first_sorted_and_package_local_names(self):
        text = message_definition("diagnostic_msgs/msg/DiagnosticArray")
        assert _msg_lines(text) == [
            "MSG: diagnostic_msgs/DiagnosticStatus",
            "MSG: diagnostic_msgs/KeyValue",
            "MSG: std_msgs/Header",
            "MSG: builtin_interfaces/Time",
        ]

    def test_shared_dependencies_appear_once(self):
        # Transform, Twist and Wrench all use Vector3
        names = _msg_lines(message_definition("sensor_msgs/msg/MultiDOFJointState"))
        assert len(names) == len(set(names))
        assert names.count("MSG: geometry_msgs/Vector3") == 1
        assert "MSG: geometry_msgs/Quaternion" in names

    def test_short_name_gives_same_text(self):
        assert message_definition("std_msgs/Header") == message_definition("std_msgs/msg/Header")
        assert schema_name("std_msgs/Header") == "std_msgs/msg/Header"

    def test_both_independent_parsers_accept_it(self):
        from mcap_ros2._dynamic import generate_dynamic
        from rosbags.typesys import get_types_from_msg

        text = message_definition("evie_msgs/msg/SimTruth")
        assert "evie_msgs/msg/SimTruth" in generate_dynamic("evie_msgs/msg/SimTruth", text)
        assert "evie_msgs/msg/SimTruth" in get_types_from_msg(text, "evie_msgs/msg/SimTruth")


class TestHash:
    def test_hash_matches_installed_json(self):
        path = os.path.join(get_package_share_directory("evie_msgs"), "msg", "SimTruth.json")
        with open(path) as f:
            hashes = {h["type_name"]: h["hash_string"] for h in json.load(f)["type_hashes"]}
        digest = type_description_hash("evie_msgs/msg/SimTruth")
        assert digest == hashes["evie_msgs/msg/SimTruth"]
        assert digest.startswith("RIHS01_") and len(digest) == 7 + 64


class TestUnknown:
    def test_missing_package_is_named(self):
        with pytest.raises(UnknownMessageTypeError, match="nosuch_msgs/msg/Thing.*not installed"):
            message_definition("nosuch_msgs/msg/Thing")

    def test_missing_type_in_installed_package(self):
        with pytest.raises(UnknownMessageTypeError, match="evie_msgs/msg/NoSuch"):
            message_definition("evie_msgs/msg/NoSuch")

    def test_malformed_name(self):
        with pytest.raises(UnknownMessageTypeError, match="pkg/msg/Type"):
            schema_name("not a type")

    def test_hash_of_missing_package(self):
        with pytest.raises(UnknownMessageTypeError, match="nosuch_msgs"):
            type_description_hash("nosuch_msgs/msg/Thing")


class TestUnits:
    def test_units_of_the_evie_types_from_their_schema(self):
        units = field_units("evie_msgs/msg/SimTruth", message_definition("evie_msgs/msg/SimTruth"))
        assert units == {
            "header.stamp.sec": "", "header.stamp.nanosec": "", "header.frame_id": "",
            "height": "m", "velocity": "m/s", "ground_force": "N", "drag_force": "N",
            "jet_force": "N", "external_force": "N", "contact_force": "N", "net_weight": "N",
            "pump_voltage": "V", "sensor_fault": "", "measured_height_error": "m",
            "measured_velocity_error": "m/s",
        }
        state = field_units("evie_msgs/msg/VerticalState",
                            message_definition("evie_msgs/msg/VerticalState"))
        assert (state["height_variance"], state["velocity_variance"]) == ("m^2", "m^2/s^2")

    def test_constants_arrays_defaults_and_missing_definitions(self):
        text = (
            "# a foreign type: only its schema is known\n"
            "uint8 MODE_A=1  # [V] a constant, not a field\n"
            "uint8 MODE_B = 2\n"
            "float64 gain 2.5  # [N/m] with a default value\n"
            "float32[3] xyz  # [m] an array, not a column\n"
            "Inner inner\n"
            "other_pkg/Missing lost\n"
            "string<=8 label  # no unit here [m]\n"
            f"{SEPARATOR}\n"
            "MSG: foreign_msgs/Inner\n"
            "int32 count  # [ ]\n"
            "float64 t  #[s]\n"
        )
        assert field_units("foreign_msgs/msg/Thing", text) == {
            "gain": "N/m", "inner.count": "", "inner.t": "s", "label": "",
        }
