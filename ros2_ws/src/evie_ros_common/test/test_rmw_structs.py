"""The gate of the rcl take (evie_ros_common.rmw_structs): the ctypes structs against the
layout the build's C compiler wrote, and every doubt refused."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_share_directory

from evie_ros_common.rmw_structs import (
    layout_differences,
    parse_version,
    read_layout,
    take_refusal,
)


@pytest.fixture(scope="module")
def built() -> dict:
    """The layout evie_rmw_layout computed from this workspace's rmw headers."""
    return read_layout(Path(get_package_share_directory("evie_rmw_layout"))
                       / "rmw_layout.json")


def _installed(doc: dict) -> dict:
    return {"rmw": doc["rmw_version"], "rcutils": doc["rcutils_version"]}


def test_the_structs_here_are_the_installed_headers(built):
    assert layout_differences(built["layout"]) == []
    assert built["layout"]["structs"]["rmw_message_info_t"]["size"] == 64
    assert take_refusal("7.1.5", _installed(built), built) is None
    assert take_refusal("7.1.6", _installed(built), built) is None


@pytest.mark.parametrize(("version", "why"), [
    ("9.1.2", "rclpy 9.1.2 is outside the releases it was checked on (7.1.0 to below 7.2.0)"),
    ("7.2.0", "rclpy 7.2.0 is outside"),
    ("7.0.9", "rclpy 7.0.9 is outside"),
    ("10.0.0", "rclpy 10.0.0 is outside"),
    (None, "rclpy's version is unknown"),
    ("7.1.x", "rclpy's version is unknown"),
])
def test_an_rclpy_outside_the_checked_releases_is_refused(built, version, why):
    assert why in take_refusal(version, _installed(built), built)


def test_a_layout_from_other_headers_is_refused(built):
    humble = copy.deepcopy(built)  # rmw_gid_t of Humble: 24 bytes of GID
    humble["layout"]["constants"]["RMW_GID_STORAGE_SIZE"] = 24
    humble["layout"]["structs"]["rmw_gid_t"]["size"] = 32
    humble["layout"]["structs"]["rmw_gid_t"]["fields"]["data"] = [8, 24]
    humble["layout"]["structs"]["rmw_message_info_t"]["size"] = 72
    humble["layout"]["structs"]["rmw_message_info_t"]["fields"]["publisher_gid"] = [32, 32]
    humble["layout"]["structs"]["rmw_message_info_t"]["fields"]["from_intra_process"] = [64, 1]
    diffs = layout_differences(humble["layout"])
    assert diffs[0] == "RMW_GID_STORAGE_SIZE is 24 in the headers, 16 here"
    assert "rmw_gid_t is 32 bytes in the headers, 24 here" in diffs
    assert "rmw_message_info_t.publisher_gid is (offset, size) (32, 32) in the headers, " \
           "(32, 24) here" in diffs
    why = take_refusal("7.1.5", _installed(humble), humble)
    assert why.startswith("the structs differ from the installed headers: "
                          "RMW_GID_STORAGE_SIZE is 24") and "(and 5 more)" in why
    one_field = copy.deepcopy(built)
    del one_field["layout"]["structs"]["rcutils_uint8_array_t"]["fields"]["allocator"]
    assert layout_differences(one_field["layout"]) == [
        "rcutils_uint8_array_t.allocator is (offset, size) None in the headers, (24, 40) here"]


def test_a_layout_of_another_build_or_none_is_refused(built):
    why = take_refusal("7.1.5", {"rmw": "7.3.3", "rcutils": built["rcutils_version"]}, built)
    assert why == (f"the layout was computed from rmw {built['rmw_version']} and this process "
                   f"runs rmw 7.3.3: rebuild the workspace")
    assert "runs rcutils None" in take_refusal(
        "7.1.5", {"rmw": built["rmw_version"], "rcutils": None}, built)
    assert take_refusal("7.1.5", _installed(built), None) == \
        "no rmw layout from the build (package evie_rmw_layout)"


def test_a_file_that_is_not_a_layout_is_refused(tmp_path):
    path = tmp_path / "rmw_layout.json"
    path.write_text(json.dumps({"format": "something", "version": 1}))
    with pytest.raises(ValueError, match="is not an evie_rmw_layout file"):
        read_layout(path)
    path.write_text("{not json")
    with pytest.raises(ValueError):
        read_layout(path)
    with pytest.raises(OSError):
        read_layout(tmp_path / "missing.json")


def test_versions_parse_as_integers():
    assert parse_version("7.1.5") == (7, 1, 5) and parse_version(" 10.0 ") == (10, 0)
    with pytest.raises(ValueError):
        parse_version("7.1.5-1")
