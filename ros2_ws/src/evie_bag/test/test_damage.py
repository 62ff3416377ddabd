"""Truncated, corrupt and foreign files: read what is recoverable and say so, or fail clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evie_bag import (
    BagDamagedError,
    BagFormatError,
    BagNotFoundError,
    BagReader,
    BagWriter,
    read_arrays,
)

STATE = "evie_msgs/msg/VerticalState"


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def chunked_bag(tmp_path: Path, encode, state) -> Path:
    """200 messages in 4 chunks of 50 (one chunk per 0.5 s of fake wall time)."""
    clock = FakeClock()
    path = tmp_path / "chunked.mcap"
    with BagWriter(path, chunk_interval=0.485, monotonic=clock) as w:
        w.add_topic("/evie/state", STATE)
        for i in range(200):
            clock.now = 0.01 * i  # the 50th write of a chunk passes its deadline
            w.write("/evie/state", encode(STATE, state(i)), 1_000 + i)
    return path


def _chunk_offsets(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes]


class TestTruncated:
    def test_every_cut_reads_a_prefix_and_never_raises(self, chunked_bag, tmp_path):
        data = chunked_bag.read_bytes()
        cut_path = tmp_path / "cut.mcap"
        last = -1
        header_end = 8 + 9 + int.from_bytes(data[9:17], "little")
        for cut in range(header_end, len(data), 97):
            cut_path.write_bytes(data[:cut])
            reader = BagReader(cut_path)
            times = [m.log_time_ns for m in reader.messages()]
            assert times == list(range(1_000, 1_000 + len(times)))  # a prefix, in order
            assert len(times) >= last
            last = len(times)
            assert not reader.report.complete
            assert "incomplete" in reader.report.line()

    def test_cut_inside_last_chunk_keeps_closed_chunks(self, chunked_bag, tmp_path):
        data = chunked_bag.read_bytes()
        offsets = _chunk_offsets(chunked_bag)
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: offsets[3] + 40])
        reader = BagReader(cut)
        assert len(list(reader.messages())) == 150
        report = reader.report
        assert (report.chunks, report.bad_chunks, report.stopped_at) == (3, 0, offsets[3])
        assert "cut off" in report.line() and "150 messages" in report.line()

    def test_strict_mode_raises_one_clear_error(self, chunked_bag, tmp_path):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(chunked_bag.read_bytes()[:-100])
        with pytest.raises(BagDamagedError, match="cut.mcap: .*") as info:
            read_arrays(cut, strict=True)
        assert info.value.report is not None

    def test_arrays_of_a_truncated_bag(self, chunked_bag, tmp_path):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(chunked_bag.read_bytes()[: _chunk_offsets(chunked_bag)[2]])
        arrays = read_arrays(cut)
        assert not arrays.complete
        height = arrays["/evie/state"]["height"]
        expected = 1e-3 * np.arange(100.0)
        expected[3] = np.nan
        np.testing.assert_array_equal(height, expected)


class TestCorrupt:
    def test_flipped_byte_skips_one_chunk(self, chunked_bag, tmp_path):
        data = bytearray(chunked_bag.read_bytes())
        offsets = _chunk_offsets(chunked_bag)
        data[offsets[1] + 200] ^= 0xFF  # inside the second chunk's compressed records
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(bytes(data))
        reader = BagReader(bad)
        times = [m.log_time_ns for m in reader.messages()]
        assert times == list(range(1_000, 1_050)) + list(range(1_100, 1_200))
        assert reader.report.complete and not reader.report.ok
        assert reader.report.bad_chunks == 1
        assert "corrupt chunk" in reader.report.line()

    def test_garbage_record_header_stops_the_walk(self, chunked_bag, tmp_path):
        data = bytearray(chunked_bag.read_bytes())
        offsets = _chunk_offsets(chunked_bag)
        data[offsets[2]] = 0x42  # a reserved opcode where the third chunk starts
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(bytes(data))
        reader = BagReader(bad)
        assert len(list(reader.messages())) == 100
        assert reader.report.stopped_at == offsets[2]
        assert "corrupt record header" in reader.report.line()


class TestNotABag:
    def test_random_bytes(self, tmp_path):
        path = tmp_path / "random.mcap"
        path.write_bytes(np.random.default_rng(4).bytes(5000))
        with pytest.raises(BagFormatError, match="random.mcap is not an MCAP file"):
            BagReader(path)

    def test_magic_then_random_bytes(self, tmp_path):
        path = tmp_path / "fake.mcap"
        path.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(5).bytes(5000))
        with pytest.raises(BagFormatError, match="no Header record"):
            BagReader(path)

    def test_empty_file(self, tmp_path):
        path = tmp_path / "empty.mcap"
        path.touch()
        with pytest.raises(BagFormatError, match="empty"):
            read_arrays(path)

    def test_missing_file_and_directory(self, tmp_path):
        with pytest.raises(BagNotFoundError, match="does not exist"):
            BagReader(tmp_path / "nope.mcap")
        with pytest.raises(BagNotFoundError, match="directory"):
            BagReader(tmp_path)

    def test_cut_inside_header(self, tmp_path, chunked_bag):
        path = tmp_path / "stub.mcap"
        path.write_bytes(chunked_bag.read_bytes()[:20])
        with pytest.raises(BagFormatError, match="stub.mcap ends inside its Header"):
            BagReader(path)

    def test_header_only(self, tmp_path, chunked_bag):
        # a recorder killed before its first chunk: readable, empty, incomplete
        path = tmp_path / "header.mcap"
        path.write_bytes(chunked_bag.read_bytes()[:60])
        reader = BagReader(path)
        assert list(reader.messages()) == []
        assert not reader.report.complete


def _chunk_record(records: bytes, declared: int, compression: str = "zstd") -> bytes:
    """An MCAP Chunk record (opcode 0x06) holding ``records`` compressed, declaring
    ``declared`` decompressed bytes (no CRC)."""
    import struct

    c = compression.encode()
    body = (struct.pack("<QQQI", 1_050, 1_099, declared, 0) + struct.pack("<I", len(c)) + c
            + struct.pack("<Q", len(records)) + records)
    return struct.pack("<BQ", 0x06, len(body)) + body


def _replace_second_chunk(bag: Path, out: Path, record: bytes) -> Path:
    import struct

    data = bag.read_bytes()
    start = _chunk_offsets(bag)[1]
    (length,) = struct.unpack("<Q", data[start + 1:start + 9])
    out.write_bytes(data[:start] + record + data[start + 9 + length:])
    return out


class TestBombs:
    """Chunks whose decompressed size is a lie or too large are skipped before the memory is
    taken (a 271 KB zstd bomb declaring 3 GiB ran `info` for 76 s at 3.1 GB)."""

    def test_a_chunk_declaring_gigabytes_is_skipped_unread(self, chunked_bag, tmp_path):
        import resource
        import time

        import zstandard

        bomb = _chunk_record(zstandard.compress(b"\0" * 1024), 3 * 1024 ** 3)
        bad = _replace_second_chunk(chunked_bag, tmp_path / "bomb.mcap", bomb)
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        reader = BagReader(bad)
        times = [m.log_time_ns for m in reader.messages()]
        assert time.perf_counter() - t0 < 2.0
        assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB
        assert times == list(range(1_000, 1_050)) + list(range(1_100, 1_200))
        assert reader.report.bad_chunks == 1
        assert "declares 3,221,225,472 bytes decompressed, more than the 67,108,864" in \
            reader.report.line()

    @pytest.mark.parametrize("compression", ["zstd", "lz4"])
    def test_a_chunk_that_decompresses_past_its_declared_size_is_stopped(
            self, chunked_bag, tmp_path, compression):
        import lz4.frame
        import zstandard

        zeros = b"\0" * (200 * 1024 * 1024)  # 200 MiB in a few hundred kB
        packed = zstandard.compress(zeros) if compression == "zstd" else \
            lz4.frame.compress(zeros)
        del zeros
        bad = _replace_second_chunk(chunked_bag, tmp_path / "liar.mcap",
                                    _chunk_record(packed, 1024, compression))
        reader = BagReader(bad)
        assert len(list(reader.messages())) == 150
        assert "1,025+ bytes after decompression, 1,024 announced" in reader.report.line()
