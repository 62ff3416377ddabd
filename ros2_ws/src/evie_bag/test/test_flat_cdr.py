"""Topics of fixed layout are read at once (flat_cdr) to the same arrays, value and dtype, as
decoding them one by one; anything else is decoded one by one."""

from __future__ import annotations

import numpy as np
import pytest

from evie_bag import BagFormatError, BagReader, BagWriter, decoded_messages, read_arrays
from evie_bag.arrays import _typestore
from evie_bag.flat_cdr import NotFlat, flat_columns

#: A type of every primitive, a string and a nested message (not installed anywhere).
ALL_KINDS = """\
std_msgs/Header header
bool flag
int8 a
uint8 b
int16 c
uint16 d
int32 e
uint32 f
int64 g
uint64 h
float32 x
float64 y
string label
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
TYPE = "foreign_msgs/msg/AllKinds"


def _value(i: int) -> dict:
    return {"header": {"stamp": {"sec": i, "nanosec": 7 * i}, "frame_id": "f" * (i % 3)},
            "flag": i % 2 == 0, "a": -i, "b": i % 256, "c": -300 * i, "d": 3 * i,
            "e": -70_000 * i, "f": 70_000 * i, "g": -(2**40) * i, "h": 2**41 * i,
            "x": 0.1 * i, "y": float("nan") if i == 5 else -2.5 * i,
            "label": "é" if i % 4 == 0 else "plain"}


@pytest.fixture
def kinds_bag(tmp_path):
    """40 messages of ALL_KINDS whose string lengths vary (several layouts)."""
    from mcap_ros2._dynamic import serialize_dynamic

    enc = serialize_dynamic(TYPE, ALL_KINDS)[TYPE]
    path = tmp_path / "kinds.mcap"
    with BagWriter(path) as w:
        w.add_topic("/kinds", TYPE, definition=ALL_KINDS, type_hash="")
        for i in range(40):
            w.write("/kinds", bytes(enc(_value(i))), 1000 + i)
    return path


def _one_by_one(path, topic):
    """Every column as ``np.asarray`` of the values decoded message by message."""
    msgs = [msg for _, msg in decoded_messages(BagReader(path), [topic])]
    cols = {}
    arrays = read_arrays(path, [topic])[topic]
    for name in arrays.names:
        values = []
        for m in msgs:
            v = m
            for attr in name.split("."):
                v = getattr(v, attr)
            values.append(v)
        cols[name] = np.asarray(values)
    return arrays, cols


def test_every_kind_reads_as_decoded_one_by_one(kinds_bag, monkeypatch):
    import evie_bag.arrays as arrays_module

    read_at_once = []

    def spy(*args, **kwargs):
        out = flat_columns(*args, **kwargs)
        read_at_once.append(len(out))
        return out

    monkeypatch.setattr(arrays_module, "flat_columns", spy)
    arrays, want = _one_by_one(kinds_bag, "/kinds")
    assert read_at_once  # several layouts, read at once all the same
    assert len(arrays) == 40 and len(arrays.names) == 15
    for name, col in want.items():
        got = arrays[name]
        assert got.dtype == col.dtype, name
        np.testing.assert_array_equal(got, col, err_msg=name)
    assert np.isnan(arrays["y"][5]) and arrays["label"][4] == "é"
    assert arrays["h"].dtype == np.int64 and arrays["x"][3] == np.float32(0.3)


def test_the_layout_is_checked_against_the_decoder(kinds_bag):
    with BagReader(kinds_bag) as reader:
        reader.ensure_scanned()
        channel = reader.channels["/kinds"]
        payloads = [m.data for m in reader.messages(["/kinds"])]
    store, name = _typestore(channel)

    def decode(i):
        return store.deserialize_cdr(payloads[i], name)

    cols = [("y", ("y",))]
    got = flat_columns(store.fielddefs, name, payloads, cols, decode)["y"]
    assert got[1] == -2.5

    def lying(i):  # a decoder that disagrees with the bytes: the reader must not trust them
        msg = decode(i)
        msg.y = 99.0
        return msg

    with pytest.raises(NotFlat, match="does not match"):
        flat_columns(store.fielddefs, name, payloads, cols, lying)
    big_endian = [b"\x00\x00" + p[2:] for p in payloads]
    with pytest.raises(NotFlat, match="little-endian"):
        flat_columns(store.fielddefs, name, big_endian, cols, decode)


def test_a_sequence_type_is_decoded_one_by_one(tmp_path, encode):
    path = tmp_path / "diag.mcap"
    diag = "diagnostic_msgs/msg/DiagnosticArray"
    with BagWriter(path) as w:
        w.add_topic("/diagnostics", diag)
        for i in range(3):
            w.write("/diagnostics", encode(diag, {
                "header": {"stamp": {"sec": i, "nanosec": 0}, "frame_id": "d"},
                "status": [{"level": 0, "name": "n" * i, "message": "", "hardware_id": "",
                            "values": []}]}), 10 + i)
    assert read_arrays(path)["/diagnostics"]["header.stamp.sec"].tolist() == [0, 1, 2]
    with BagReader(path) as reader:
        reader.ensure_scanned()
        store, name = _typestore(reader.channels["/diagnostics"])
        payloads = [m.data for m in reader.messages()]
    with pytest.raises(NotFlat, match="array or a sequence"):
        flat_columns(store.fielddefs, name, payloads, [], lambda i: None)


def test_a_corrupt_payload_is_named_as_before(tmp_path, encode, state):
    path = tmp_path / "cut.mcap"
    with BagWriter(path) as w:
        w.add_topic("/evie/state", "evie_msgs/msg/VerticalState")
        for i in range(5):
            data = encode("evie_msgs/msg/VerticalState", state(i))
            w.write("/evie/state", data[:20] if i == 3 else data, 100 + i)
    with pytest.raises(BagFormatError, match=r"/evie/state at log time 103 ns does not "
                                             r"decode"):
        read_arrays(path)
