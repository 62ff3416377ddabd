"""The CDR payloads of one topic decoded as numpy columns at once, where their layout is fixed.

A message of a flat type (primitives, strings and nested messages of them; no arrays or
sequences) has its fields at the same byte offsets in every payload of the same length
whose strings have the same lengths, as the messages of a recorded topic do (one
``frame_id``). Decoding message by message costs about 28 us each with rosbags' generated
deserializer (the 360 s excitation bag's 108,000 messages: about 3 s of CPU); read as
strided views of the payloads stacked into one byte array, a column costs one copy.

The layout is that of plain little-endian CDR (ROS 2's ``CDR_LE``, XCDR1): after the
4-byte encapsulation header, each primitive aligned to its size relative to the data that
follows the header, a string as its uint32 length (with the terminating NUL) and its bytes.
It is worked out from the type's definition (the bag's, parsed by rosbags) and the string
lengths of the first payload of each group, and checked: every payload of a group must have
the same header and string lengths, and the first and last of each group must decode to the
same values with rosbags. Anything else (a big-endian payload, arrays, sequences, a wide
string, a check that fails) is not flat, and the caller decodes message by message.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["NotFlat", "flat_columns"]

#: dtype and size of each CDR primitive (little endian).
_PRIMITIVES = {
    "bool": ("?", 1), "byte": ("u1", 1), "char": ("u1", 1), "octet": ("u1", 1),
    "int8": ("i1", 1), "uint8": ("u1", 1), "int16": ("<i2", 2), "uint16": ("<u2", 2),
    "int32": ("<i4", 4), "uint32": ("<u4", 4), "int64": ("<i8", 8), "uint64": ("<u8", 8),
    "float32": ("<f4", 4), "float64": ("<f8", 8),
}
_HEADER = 4                   # encapsulation header bytes
_CDR_LE = b"\x00\x01"         # its first two bytes for little-endian CDR
_NAME, _BASE = 2, 1           # rosbags' Nodetype values of a nested message and a primitive
_MAX_LAYOUTS = 64             # more layouts in one topic: decoded one by one


class NotFlat(Exception):  # noqa: N818  a signal to the caller, never shown to a user
    """The payloads cannot be read as fixed-layout columns: decode them one by one."""


def _align(pos: int, size: int) -> int:
    """``pos`` rounded up to a multiple of ``size`` counted from the end of the header."""
    return _HEADER + -(-(pos - _HEADER) // size) * size


def _layout(fielddefs: Any, type_name: str, data: bytes, pos: int, prefix: str,
            out: list[tuple[str, int, str]]) -> int:
    """Append ``(dotted name, offset, dtype)`` of every leaf of ``type_name`` read from
    ``data`` at ``pos``; a string's dtype is ``"string:N"`` (N bytes with the NUL). Returns
    the offset after it."""
    for name, (kind, detail) in fielddefs[type_name][1]:
        dotted = prefix + name
        if kind == _NAME:
            pos = _layout(fielddefs, detail, data, pos, dotted + ".", out)
            continue
        if kind != _BASE:
            raise NotFlat(f"{dotted} is an array or a sequence")
        prim = detail[0]
        if prim == "string":
            pos = _align(pos, 4)
            if pos + 4 > len(data):
                raise NotFlat("payload shorter than its layout")
            n = int.from_bytes(data[pos:pos + 4], "little")
            out.append((dotted, pos, f"string:{n}"))
            pos += 4 + n
            continue
        if prim not in _PRIMITIVES:
            raise NotFlat(f"{dotted} is a {prim}")
        dtype, size = _PRIMITIVES[prim]
        pos = _align(pos, size)
        out.append((dotted, pos, dtype))
        pos += size
    return pos


def _string_lengths_match(rows: np.ndarray, layout: list[tuple[str, int, str]]
                          ) -> np.ndarray:
    """Which payloads ``rows`` (uint8, one a row) have the string lengths of ``layout``."""
    ok = np.ones(len(rows), dtype=bool)
    for _, off, dtype in layout:
        if dtype.startswith("string:"):
            n = int(dtype.split(":")[1])
            ok &= rows[:, off:off + 4].copy().view("<u4").ravel() == n
    return ok


def _group_columns(rows: np.ndarray, layout: list[tuple[str, int, str]]
                   ) -> dict[str, np.ndarray | list[str]]:
    """The columns of payloads ``rows`` (uint8, one payload a row) of one layout."""
    cols: dict[str, np.ndarray | list[str]] = {}
    for name, off, dtype in layout:
        if dtype.startswith("string:"):
            n = int(dtype.split(":")[1])
            if n <= 1:  # the empty string (its NUL only)
                cols[name] = [""] * len(rows)
                continue
            raw = rows[:, off + 4:off + 3 + n].copy().view(f"S{n - 1}").ravel()
            if np.any(rows[:, off + 3 + n] != 0):
                raise NotFlat("a string without its NUL")
            values, index = np.unique(raw, return_inverse=True)
            if any(len(v) != n - 1 for v in values):
                raise NotFlat("a string with a NUL inside")  # 'S' would drop it
            try:
                text = [v.decode("utf-8") for v in values]
            except UnicodeDecodeError:
                raise NotFlat("a string that is not UTF-8") from None
            cols[name] = [text[i] for i in index.ravel()]
            continue
        size = np.dtype(dtype).itemsize
        cols[name] = rows[:, off:off + size].copy().view(dtype).ravel()
    return cols


def _as_column(parts: list[np.ndarray | list[str]]) -> np.ndarray:
    """One column from its groups' parts, with the dtype ``np.asarray`` gives the values
    decoded one by one: int64 for integers, float64 for floats, bool, str."""
    if isinstance(parts[0], list):
        return np.asarray([s for p in parts for s in p])
    col = np.concatenate(parts)
    if col.dtype.kind in "iu":
        if col.dtype == np.uint64 and col.size and col.max() > np.iinfo(np.int64).max:
            raise NotFlat("uint64 beyond int64")
        return col.astype(np.int64)
    if col.dtype.kind == "f":
        return col.astype(np.float64)
    return col


def _same(a: Any, b: Any) -> bool:
    """Equal values (NaN equal to NaN)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def flat_columns(fielddefs: Any, type_name: str, payloads: Sequence[bytes],
                 columns: Sequence[tuple[str, tuple[str, ...]]],
                 decode: Callable[[int], Any]) -> dict[str, np.ndarray]:
    """The ``columns`` of every payload, as the arrays their one-by-one decoding would give.

    Parameters
    ----------
    fielddefs : mapping
        rosbags' ``Typestore.fielddefs`` with ``type_name`` registered.
    payloads : sequence of bytes
        The topic's CDR messages, in order.
    columns : sequence of (dotted name, attribute path)
        The columns wanted (``arrays._select``).
    decode : callable
        ``decode(i)``: payload ``i`` decoded by rosbags (raising the caller's error for a
        corrupt one); used on the first and last payload of each layout to check it.

    Raises
    ------
    NotFlat
        The payloads have no fixed layout this reader checks.
    """
    if not payloads:
        raise NotFlat("no payloads")
    lengths = np.fromiter((len(p) for p in payloads), dtype=np.int64, count=len(payloads))
    parts: dict[str, list] = {name: [] for name, _ in columns}
    order = []
    pending = np.arange(len(payloads))
    while pending.size:  # one layout at a time: the first pending payload's
        if len(order) == _MAX_LAYOUTS:
            raise NotFlat("too many layouts")
        first = payloads[pending[0]]
        layout: list[tuple[str, int, str]] = []
        if first[:2] != _CDR_LE or _layout(fielddefs, type_name, first, _HEADER, "",
                                            layout) > len(first):
            raise NotFlat("not little-endian CDR, or shorter than its layout")
        same = pending[lengths[pending] == len(first)]
        rows = np.frombuffer(b"".join(payloads[i] for i in same), dtype=np.uint8)
        rows = rows.reshape(len(same), len(first))
        match = _string_lengths_match(rows, layout) & np.all(
            rows[:, :2] == np.frombuffer(_CDR_LE, dtype=np.uint8), axis=1)
        idx, rows = same[match], rows[match]
        cols = _group_columns(rows, layout)
        for k in {0, len(idx) - 1}:
            msg = decode(int(idx[k]))
            for name, path in columns:
                value = msg
                for attr in path:
                    value = getattr(value, attr)
                if name not in cols or not _same(value, cols[name][k].item()
                                                 if isinstance(cols[name], np.ndarray)
                                                 else cols[name][k]):
                    raise NotFlat(f"{name} does not match its decoding")
        for name, _ in columns:
            parts[name].append(cols[name])
        order.append(idx)
        pending = pending[~np.isin(pending, idx)]
    if len(order) == 1:
        return {name: _as_column(p) for name, p in parts.items()}
    back = np.argsort(np.concatenate(order), kind="stable")
    return {name: _as_column(p)[back] for name, p in parts.items()}
