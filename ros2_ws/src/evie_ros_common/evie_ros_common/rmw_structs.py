"""rmw's and rcutils' structs as ctypes, and the gate that lets them reach rcl only where they
are the structs the installed headers define (no rclpy).

The trusted subscription (:mod:`evie_ros_common.trusted_subscription`) takes a message from
rcl itself (``rcl_take_serialized_message``), passing it these structs by pointer; rcl writes
into them. A layout copied by hand that no longer matches (an rmw upgrade: Humble's
``RMW_GID_STORAGE_SIZE`` was 24, Jazzy's is 16) would corrupt memory silently, so before the
first take, :func:`take_refusal` checks

1. rclpy's version: inside :data:`RCLPY_RANGE`, the releases whose rcl subscription object
   (its constructor, its ``pointer``) this was written and tested against;
2. the layout that ``evie_rmw_layout`` wrote when the workspace was built: the C compiler's
   ``sizeof`` and ``offsetof`` of every struct and field below, over the rmw and rcutils
   headers of that build, with their package versions;
3. that this process runs the rmw and rcutils the layout was computed from (same versions),
   and that every size and offset here equals the compiler's.

Any doubt (a file missing or unreadable, a version outside the range or other than the
build's, one byte of difference) is a reason to refuse, never a guess.
"""

from __future__ import annotations

import ctypes
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["RCLPY_RANGE", "GID_SIZE", "Allocator", "Bytes", "Gid", "MessageInfo", "STRUCTS",
           "parse_version", "read_layout", "layout_differences", "take_refusal"]

#: rclpy releases ``[from, to)`` whose rcl subscription object the take was checked on: the
#: Jazzy series (7.1.x; tested on 7.1.5 as the wheels' package.xml gives it, 7.1.6 on PyPI).
RCLPY_RANGE = ((7, 1, 0), (7, 2, 0))
#: RMW_GID_STORAGE_SIZE of Jazzy's rmw/types.h [bytes]; checked against the headers' value.
GID_SIZE = 16


class Allocator(ctypes.Structure):  # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class Bytes(ctypes.Structure):  # rcutils_uint8_array_t (= rcl_serialized_message_t)
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", Allocator)]


class Gid(ctypes.Structure):  # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p),
                ("data", ctypes.c_uint8 * GID_SIZE)]


class MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", Gid), ("from_intra_process", ctypes.c_bool)]


#: The C name of each struct, as evie_rmw_layout's probe names it.
STRUCTS: dict[str, type[ctypes.Structure]] = {
    "rmw_gid_t": Gid, "rmw_message_info_t": MessageInfo, "rcutils_allocator_t": Allocator,
    "rcutils_uint8_array_t": Bytes}


def parse_version(text: str) -> tuple[int, ...]:
    """``"7.1.5"`` -> ``(7, 1, 5)``.

    Raises
    ------
    ValueError
        Not a dotted version of integers.
    """
    if not isinstance(text, str) or not re.fullmatch(r"\d+(\.\d+){0,3}", text.strip()):
        raise ValueError(f"not a version: {text!r}")
    return tuple(int(p) for p in text.strip().split("."))


def read_layout(path: Path) -> dict[str, Any]:
    """The layout file evie_rmw_layout installed.

    Raises
    ------
    OSError, ValueError
        Missing, unreadable or not that file's format.
    """
    with open(path, encoding="utf-8") as f:
        doc = json.loads(f.read(1 << 16))
    if not isinstance(doc, dict) or doc.get("format") != "evie_rmw_layout" \
            or doc.get("version") != 1:
        raise ValueError(f"{path} is not an evie_rmw_layout file of version 1")
    return doc


def layout_differences(layout: Mapping[str, Any]) -> list[str]:
    """How the ctypes structs here differ from the compiler's ``layout`` (the file's
    ``layout`` entry); empty when every size, offset and constant agrees."""
    out = []
    constants = layout.get("constants", {})
    if constants.get("RMW_GID_STORAGE_SIZE") != GID_SIZE:
        out.append(f"RMW_GID_STORAGE_SIZE is {constants.get('RMW_GID_STORAGE_SIZE')} in the "
                   f"headers, {GID_SIZE} here")
    structs = layout.get("structs", {})
    for name, struct in STRUCTS.items():
        c = structs.get(name)
        if not isinstance(c, dict):
            out.append(f"{name} is not in the layout")
            continue
        if c.get("size") != ctypes.sizeof(struct):
            out.append(f"{name} is {c.get('size')} bytes in the headers, "
                       f"{ctypes.sizeof(struct)} here")
        fields = c.get("fields", {})
        mine = {f[0]: (getattr(struct, f[0]).offset, getattr(struct, f[0]).size)
                for f in struct._fields_}
        for field in sorted(set(fields) | set(mine)):
            theirs = tuple(fields[field]) if field in fields else None
            if theirs != mine.get(field):
                out.append(f"{name}.{field} is (offset, size) {theirs} in the headers, "
                           f"{mine.get(field)} here")
    return out


def take_refusal(rclpy_version: str | None, installed: Mapping[str, str | None],
                 layout_doc: Mapping[str, Any] | None) -> str | None:
    """Why the rcl take must not be used here, or None when every check passes.

    Parameters
    ----------
    rclpy_version : str or None
        The installed rclpy's version (its package.xml); None if unknown.
    installed : mapping
        ``{"rmw": version, "rcutils": version}`` of the packages this process runs (None:
        unknown).
    layout_doc : mapping or None
        :func:`read_layout`'s document; None when there is none.
    """
    lo, hi = RCLPY_RANGE
    span = f"{'.'.join(map(str, lo))} to below {'.'.join(map(str, hi))}"
    try:
        version = parse_version(rclpy_version) if rclpy_version is not None else None
    except ValueError:
        version = None
    if version is None:
        return "rclpy's version is unknown"
    if not lo <= version < hi:
        return f"rclpy {rclpy_version} is outside the releases it was checked on ({span})"
    if layout_doc is None:
        return "no rmw layout from the build (package evie_rmw_layout)"
    for pkg in ("rmw", "rcutils"):
        built = layout_doc.get(f"{pkg}_version")
        if installed.get(pkg) is None or installed.get(pkg) != built:
            return (f"the layout was computed from {pkg} {built} and this process runs "
                    f"{pkg} {installed.get(pkg)}: rebuild the workspace")
    diffs = layout_differences(layout_doc.get("layout", {}))
    if diffs:
        more = f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""
        return f"the structs differ from the installed headers: {diffs[0]}{more}"
    return None
