"""BagWriter writes rosbag2's MCAP form, closes chunks on a deadline, never fakes completion."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from evie_bag import (
    BagClosedError,
    BagError,
    BagExistsError,
    BagNotFoundError,
    BagReader,
    BagWriter,
    QosProfile,
    type_description_hash,
)

STATE = "evie_msgs/msg/VerticalState"


class FakeClock:
    """Injectable wall clock [s]."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _summary(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return reader.get_header(), reader.get_summary(), list(reader.iter_metadata())


class TestLayout:
    def test_header_channels_schemas(self, small_bag):
        header, summary, _ = _summary(small_bag)
        assert header.profile == "ros2"
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"/evie/state", "/evie/pump_cmd"}
        state = channels["/evie/state"]
        assert state.message_encoding == "cdr"
        assert state.metadata["topic_type_hash"] == type_description_hash(STATE)
        assert yaml.safe_load(state.metadata["offered_qos_profiles"])[0]["reliability"] == (
            "reliable"
        )
        schema = summary.schemas[state.schema_id]
        assert (schema.name, schema.encoding) == (STATE, "ros2msg")
        assert summary.statistics.message_count == 75
        assert summary.statistics.channel_message_counts[state.id] == 50

    def test_rosbag2_metadata_has_every_field(self, small_bag):
        _, _, metadata = _summary(small_bag)
        (record,) = [m for m in metadata if m.name == "rosbag2"]
        body = yaml.safe_load(record.metadata["serialized_metadata"])
        assert list(body) == [
            "version", "storage_identifier", "duration", "starting_time", "message_count",
            "topics_with_message_count", "compression_format", "compression_mode",
            "relative_file_paths", "files", "custom_data", "ros_distro",
        ]
        assert body["version"] == 9 and body["storage_identifier"] == "mcap"
        assert body["message_count"] == 75
        assert body["duration"] == {"nanoseconds": 49 * 1_000_000}
        assert body["starting_time"] == {"nanoseconds_since_epoch": 100_000_000_000}
        topics = {t["topic_metadata"]["name"]: t for t in body["topics_with_message_count"]}
        meta = topics["/evie/pump_cmd"]["topic_metadata"]
        assert topics["/evie/pump_cmd"]["message_count"] == 25
        assert list(meta) == [
            "name", "type", "serialization_format", "offered_qos_profiles",
            "type_description_hash",
        ]
        assert meta["offered_qos_profiles"][0]["depth"] == 5
        assert body["files"] == [{
            "path": "small.mcap",
            "starting_time": {"nanoseconds_since_epoch": 100_000_000_000},
            "duration": {"nanoseconds": 49_000_000},
            "message_count": 75,
        }]
        reader = BagReader(small_bag)
        assert reader.rosbag2_metadata is None  # filled by the first pass
        reader.scan()
        assert reader.rosbag2_metadata == body

    def test_no_rosbag2_metadata_in_a_killed_recording(self, small_bag, tmp_path):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(small_bag.read_bytes()[: small_bag.stat().st_size // 2])
        reader = BagReader(cut)
        reader.scan()
        assert not reader.report.complete and reader.rosbag2_metadata is None

    @pytest.mark.parametrize("compression, stored", [("zstd", "zstd"), ("lz4", "lz4"),
                                                     ("none", "")])
    def test_compressions(self, tmp_path, encode, state, compression, stored):
        path = tmp_path / f"{compression}.mcap"
        with BagWriter(path, compression=compression) as w:
            w.add_topic("/evie/state", STATE)
            for i in range(20):
                w.write("/evie/state", encode(STATE, state(i)), i)
        _, summary, _ = _summary(path)
        assert {c.compression for c in summary.chunk_indexes} == {stored}
        reader = BagReader(path)
        assert [m.log_time_ns for m in reader.messages()] == list(range(20))
        assert reader.report.ok
        assert reader.report.compressions == [stored or "none"]

    def test_bad_compression(self, tmp_path):
        with pytest.raises(BagError, match="zstd, lz4, none"):
            BagWriter(tmp_path / "x.mcap", compression="gzip")


class TestChunkDeadline:
    def test_chunks_close_after_interval_and_survive_a_kill(self, tmp_path, encode, state):
        clock = FakeClock()
        path = tmp_path / "live.mcap"
        w = BagWriter(path, chunk_interval=0.5, monotonic=clock)
        w.add_topic("/evie/state", STATE)
        for i in range(10):  # 10 messages 0.1 s apart: the chunk closes at the 6th
            clock.now = 0.1 * i
            w.write("/evie/state", encode(STATE, state(i)), i)
        # a process killed now leaves exactly what is on disk: copy it as a kill would
        shutil.copy(path, tmp_path / "killed.mcap")
        reader = BagReader(tmp_path / "killed.mcap")
        got = [m.log_time_ns for m in reader.messages()]
        assert got == list(range(6))
        assert not reader.report.complete and reader.report.chunks == 1
        w.close()

    def test_flush_if_due_closes_a_quiet_chunk(self, tmp_path, encode, state):
        clock = FakeClock()
        w = BagWriter(tmp_path / "quiet.mcap", chunk_interval=0.5, monotonic=clock)
        w.add_topic("/evie/state", STATE)
        w.write("/evie/state", encode(STATE, state(0)), 0)
        clock.now = 0.4
        assert not w.flush_if_due()
        clock.now = 0.6
        assert w.flush_if_due()
        assert not w.flush_if_due()  # nothing open any more
        reader = BagReader(tmp_path / "quiet.mcap")
        assert len(list(reader.messages())) == 1
        w.close()


class TestFailure:
    def test_existing_file_refused(self, small_bag):
        before = small_bag.read_bytes()
        with pytest.raises(BagExistsError, match="exists.*--overwrite"):
            BagWriter(small_bag)
        assert small_bag.read_bytes() == before

    def test_overwrite(self, small_bag, encode, state):
        with BagWriter(small_bag, overwrite=True) as w:
            w.add_topic("/evie/state", STATE)
            w.write("/evie/state", encode(STATE, state(0)), 7)
        assert [m.log_time_ns for m in BagReader(small_bag).messages()] == [7]

    def test_missing_directory(self, tmp_path):
        with pytest.raises(BagNotFoundError, match="cannot create"):
            BagWriter(tmp_path / "no" / "dir.mcap")

    def test_exception_leaves_an_incomplete_bag_with_its_data(self, tmp_path, encode, state):
        path = tmp_path / "failed.mcap"
        with pytest.raises(RuntimeError), BagWriter(path) as w:
            w.add_topic("/evie/state", STATE)
            for i in range(5):
                w.write("/evie/state", encode(STATE, state(i)), i)
            raise RuntimeError("recorder failed")
        reader = BagReader(path)
        assert len(list(reader.messages())) == 5
        assert not reader.report.complete
        assert "no footer" in reader.report.line()
        with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017  any MCAP error
            make_reader(f).get_summary()

    def test_write_after_close(self, small_bag, tmp_path):
        w = BagWriter(tmp_path / "c.mcap")
        w.add_topic("/evie/state", STATE)
        w.close()
        assert w.close().complete  # idempotent
        with pytest.raises(BagClosedError):
            w.write("/evie/state", b"\x00\x01\x00\x00", 0)

    def test_unknown_topic_and_type_clash(self, tmp_path):
        with BagWriter(tmp_path / "t.mcap") as w:
            w.add_topic("/evie/state", STATE, [QosProfile()])
            assert w.add_topic("/evie/state", STATE) == 1
            with pytest.raises(BagError, match="already in the bag"):
                w.add_topic("/evie/state", "evie_msgs/msg/PumpCommand")
            with pytest.raises(BagError, match="not added"):
                w.write("/evie/other", b"", 0)


class TestOrder:
    def test_messages_come_in_log_time_order(self, tmp_path, encode, state):
        clock = FakeClock()
        path = tmp_path / "order.mcap"
        data = encode(STATE, state(0))
        with BagWriter(path, chunk_interval=1.0, monotonic=clock) as w:
            w.add_topic("/evie/state", STATE)
            # out of order inside the first chunk, and the second chunk overlaps the first
            for k, t in enumerate([5, 1, 3, 2, 9, 4, 6, 8]):
                clock.now = 0.3 * k
                w.write("/evie/state", data, t)
        assert [m.log_time_ns for m in BagReader(path).messages()] == [1, 2, 3, 4, 5, 6, 8, 9]

    def test_time_window_and_topic_filter(self, small_bag):
        reader = BagReader(small_bag)
        t0 = 100_000_000_000
        got = list(reader.messages(["/evie/pump_cmd"], start_ns=t0 + 10_000_000,
                                   end_ns=t0 + 20_000_000))
        assert [m.log_time_ns - t0 for m in got] == [10_000_001 + 2_000_000 * k for k in range(5)]
        assert {m.topic for m in got} == {"/evie/pump_cmd"}
