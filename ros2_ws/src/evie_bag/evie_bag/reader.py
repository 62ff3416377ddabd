"""Reading rosbag2-style MCAP bags, complete or not: raw messages in log-time order, and health.

Records are parsed by the ``mcap`` library (``mcap.records``: ``Header``, ``Schema``,
``Channel``, ``Chunk``, ``Statistics``, ``Metadata``, ``Footer``, ``Message``; chunks are
decompressed and CRC-checked by ``mcap.stream_reader.get_chunk_data_stream``). What this module
adds is what the library lacks, because the bags that matter most after a failure are the ones
without a summary section (a killed recorder leaves closed chunks and no footer), and the
library's readers either need that summary or stop at the first damaged byte:

- the walk over the file frames each record itself and checks it before the library reads it:
  a file that ends inside a record (killed recorder, cut file) gives everything before; the
  report says where the file ends and that it was not closed;
- a chunk whose CRC, compression or inner records are wrong is skipped and counted, and the
  walk goes on with the next record;
- a record header that cannot be right (reserved opcode, impossible length) stops the walk
  there, as nothing after it can be framed (the library would skip a reserved opcode's
  "record" and read garbage after it);
- no MCAP magic, or nothing readable at all: :class:`~evie_bag.errors.BagFormatError`;
- every pass fills a :class:`ReadReport` saying how much was read and why it stopped.

Messages inside a chunk are framed here with one ``struct`` call each, not with the library's
``Message.read``: that reads five fields through a stream object per message, which made a full
pass over a bag of small messages about five times slower (``benchmarks/bench_bags.py``).

Messages come in log-time order: each chunk's messages are sorted, and chunks are merged on
the assumption that chunk start times never decrease in file order (true for any recorder
whose clock does not run backwards); messages of equal log time keep their file order.
"""

from __future__ import annotations

import bisect
import io
import os
import stat
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Any, NamedTuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import MAGIC_SIZE, read_magic

from .errors import BagDamagedError, BagError, BagFormatError, BagNotFoundError
from .qos import QosProfile, parse_offered_qos_profiles

__all__ = [
    "MAX_CHUNK_DECOMPRESSED",
    "MAX_BAG_DECOMPRESSED",
    "decompress_chunk",
    "BagReader",
    "ChannelInfo",
    "RawMessage",
    "ReadReport",
    "bag_topics",
]

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_RECORD_HEAD_SIZE = _RECORD_HEAD.size
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_MESSAGE_HEAD_SIZE = _MESSAGE_HEAD.size
_LOG_TIME = itemgetter(0)
_COMPRESSIONS = ("", "zstd", "lz4")  # what decompress_chunk decompresses
#: Largest decompressed chunk read [bytes]: 85 times the 768 KiB the recorder closes a chunk
#: at (evie_bag.writer); a chunk that declares more, or decompresses to more than it
#: declares, is skipped as corrupt before the memory is taken (a 271 KB zstd bomb declaring
#: 3 GiB ran `info` for 76 s at 3.1 GB).
MAX_CHUNK_DECOMPRESSED = 64 * 1024 * 1024
#: Largest sum of decompressed chunks a bag may have [bytes]; the walk stops there.
MAX_BAG_DECOMPRESSED = 4 * 1024 * 1024 * 1024


def decompress_chunk(chunk: Chunk) -> bytes:
    """The records of ``chunk``, decompressed to at most what it declares and CRC-checked.

    The output is bounded twice: a declared size over ``MAX_CHUNK_DECOMPRESSED`` is refused
    before anything is decompressed, and the decompressor is read through a stream of at
    most the declared size plus one byte (a zstd frame can announce a size of its own,
    which ``zstandard.decompress`` would allocate).

    Raises
    ------
    ValueError
        Unsupported compression, a size over the limit or unlike the declared one, a CRC
        mismatch, or a codec error.
    """
    declared = int(chunk.uncompressed_size)
    if chunk.compression not in _COMPRESSIONS:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if declared > MAX_CHUNK_DECOMPRESSED:
        raise ValueError(f"it declares {declared:,} bytes decompressed, more than the "
                         f"{MAX_CHUNK_DECOMPRESSED:,} a chunk may have")
    if chunk.compression == "zstd":
        import zstandard

        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)) as r:
            data = r.read(declared + 1)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=declared + 1)
    else:
        data = bytes(chunk.data)
    if len(data) != declared:
        raise ValueError(f"{len(data):,}{'+' if len(data) > declared else ''} bytes after "
                         f"decompression, {declared:,} announced")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("the decompressed records do not match the chunk's CRC")
    return data

# Records whose body the walk reads; every other known record (indexes, attachments, DataEnd,
# SummaryOffset) is skipped unread.
_PARSED = {
    Opcode.HEADER: Header,
    Opcode.FOOTER: Footer,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.MESSAGE: Message,
    Opcode.CHUNK: Chunk,
    Opcode.STATISTICS: Statistics,
    Opcode.METADATA: Metadata,
}
_KNOWN = frozenset(int(op) for op in Opcode)


def _record_name(opcode: int) -> str:
    try:
        return "".join(part.title() for part in Opcode(opcode).name.split("_"))
    except ValueError:
        return "user"  # opcodes 0x80 and above are the application's own


class _ExactStream(ReadDataStream):
    """A data stream that raises at a short read instead of returning fewer bytes.

    A corrupt length field inside a record then fails the record instead of silently
    truncating a string or schema text.
    """

    def __init__(self, data: bytes) -> None:
        super().__init__(io.BytesIO(data))

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _parse(opcode: int, body: bytes) -> Any:
    """The library's record for one record body (the bytes after opcode and length)."""
    stream = _ExactStream(body)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return _PARSED[opcode].read(stream)


class RawMessage(NamedTuple):
    """One message as stored: CDR bytes and times [ns]."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """One topic of the bag (an MCAP channel and its schema)."""

    channel_id: int
    topic: str
    type_name: str  # schema name, pkg/msg/Type ("" if the channel has no schema)
    message_encoding: str  # "cdr" for ROS 2
    schema_encoding: str  # "ros2msg" for rosbag2 bags, "" if none
    schema_text: str
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def type_hash(self) -> str:
        """``RIHS01_...`` from the channel's ``topic_type_hash``, "" if absent."""
        return self.metadata.get("topic_type_hash", "")

    @property
    def offered_qos(self) -> list[QosProfile]:
        """The recorded publishers' QoS (``offered_qos_profiles``), [] if absent or unreadable."""
        try:
            return parse_offered_qos_profiles(self.metadata.get("offered_qos_profiles", ""))
        except BagError:
            return []


@dataclass
class ReadReport:
    """What one pass over a bag read, and what it could not.

    ``complete`` means the footer and closing magic were found (the writer closed the bag);
    ``ok`` additionally means no chunk or record had to be skipped.
    """

    path: str
    file_bytes: int
    bytes_read: int = 0  # offset up to which records were framed
    complete: bool = False
    messages: int = 0  # messages found (all topics, before topic or time filters)
    chunks: int = 0  # chunks read
    bad_chunks: int = 0  # chunks skipped as corrupt
    skipped_records: int = 0  # other records skipped as corrupt
    orphan_messages: int = 0  # messages whose channel record was lost
    stopped_at: int | None = None  # offset where framing failed, None if it did not
    start_ns: int | None = None  # earliest log time found [ns]
    end_ns: int | None = None  # latest log time found [ns]
    problems: list[str] = field(default_factory=list)
    statistics_messages: int | None = None  # message count the writer's Statistics claims
    compressions: list[str] = field(default_factory=list)  # chunk compressions seen ("none")
    decompressed_bytes: int = 0  # sum of the chunks' decompressed records

    @property
    def ok(self) -> bool:
        """True for a cleanly closed bag read without skipping anything."""
        return self.complete and not self.problems

    def line(self) -> str:
        """One line for a user: complete, or how much was recovered and why."""
        name = os.path.basename(self.path)
        if self.ok:
            return (
                f"{name}: complete, {self.messages:,} messages in {self.chunks} chunks, "
                f"{self.file_bytes:,} bytes"
            )
        state = "complete but damaged" if self.complete else "incomplete"
        text = (
            f"{name}: {state}; recovered {self.messages:,} messages from {self.chunks} chunks, "
            f"{self.bytes_read:,} of {self.file_bytes:,} bytes"
        )
        if self.problems:
            text += "; " + "; ".join(self.problems[:3])
            if len(self.problems) > 3:
                text += f"; and {len(self.problems) - 3} more problems"
        return text


class _Walk:
    """One pass over the file; yields chunk starts and messages, fills the report."""

    def __init__(self, reader: BagReader, report: ReadReport, strict: bool) -> None:
        self.reader = reader
        self.report = report
        self.strict = strict
        self.halted = False  # the bag's decompressed bytes reached MAX_BAG_DECOMPRESSED

    def problem(self, text: str) -> None:
        self.report.problems.append(text)
        if self.strict:
            raise BagDamagedError(f"{os.path.basename(self.report.path)}: {text}", self.report)

    def span(self, first: int, last: int) -> None:
        report = self.report
        if report.start_ns is None or first < report.start_ns:
            report.start_ns = first
        if report.end_ns is None or last > report.end_ns:
            report.end_ns = last

    def records(self) -> Iterator[tuple]:
        """Yield ('chunk', start_ns, [messages]) and ('msg', message) in file order.

        A message is ``(log_time, publish_time, channel_id, sequence, data)``; a chunk's
        messages come sorted by log time.
        """
        reader = self.reader
        report = self.report
        pos = MAGIC_SIZE
        while True:
            head = self.head(pos)
            if head is None:
                return
            opcode, length = head
            start = pos + _RECORD_HEAD_SIZE
            end = start + length
            if opcode in _PARSED:
                try:
                    record = _parse(opcode, reader._read(start, length))
                except (McapError, struct.error, UnicodeDecodeError, ValueError) as err:
                    report.skipped_records += 1
                    self.problem(
                        f"skipped a corrupt {_record_name(opcode)} record at byte {pos:,} "
                        f"({type(err).__name__}{f': {err}' if str(err) else ''})"
                    )
                else:
                    if isinstance(record, Chunk):
                        yield from self.chunk(record, pos)
                        if self.halted:
                            report.stopped_at = pos
                            return
                    elif isinstance(record, Message):
                        report.messages += 1
                        self.span(record.log_time, record.log_time)
                        yield ("msg", (record.log_time, record.publish_time, record.channel_id,
                                       record.sequence, record.data))
                    elif isinstance(record, Footer):
                        self.footer(pos, end)
                        return
                    else:
                        reader._add(record, report)
            pos = end

    def head(self, pos: int) -> tuple[int, int] | None:
        """Opcode and length of the record at ``pos``; None (reported) if the walk ends there."""
        size = self.reader.file_bytes
        report = self.report
        report.bytes_read = pos
        if pos == size:
            self.problem(f"no footer: the file ends at byte {size:,} (never closed)")
            return None
        if pos + _RECORD_HEAD_SIZE > size:
            report.stopped_at = pos
            self.problem(f"file ends inside a record header at byte {pos:,} (cut off)")
            return None
        opcode, length = _RECORD_HEAD.unpack(self.reader._read(pos, _RECORD_HEAD_SIZE))
        start = pos + _RECORD_HEAD_SIZE
        if opcode not in _KNOWN and opcode < 0x80:
            report.stopped_at = pos
            self.problem(f"corrupt record header at byte {pos:,} (opcode 0x{opcode:02x})")
            return None
        if length > size - start:
            report.stopped_at = pos
            self.problem(
                f"file ends inside a {_record_name(opcode)} record at byte {pos:,} "
                f"({length:,} bytes announced, {size - start:,} left; cut off)"
            )
            return None
        return opcode, length

    def footer(self, pos: int, end: int) -> None:
        """The footer ends the walk: the bag is complete if the closing magic follows it."""
        report = self.report
        report.bytes_read = end
        if self.closing_magic(end):
            report.bytes_read = end + MAGIC_SIZE
            report.complete = True
        else:
            self.problem(f"footer at byte {pos:,} lacks the closing magic")

    def closing_magic(self, at: int) -> bool:
        try:
            return read_magic(_ExactStream(self.reader._read(at, MAGIC_SIZE)))
        except (InvalidMagic, EndOfFile):
            return False

    def chunk(self, chunk: Chunk, pos: int) -> Iterator[tuple]:
        try:
            if self.report.decompressed_bytes + chunk.uncompressed_size > MAX_BAG_DECOMPRESSED:
                self.halted = True
                self.problem(f"the chunk at byte {pos:,} would take the bag past the "
                             f"{MAX_BAG_DECOMPRESSED:,} decompressed bytes a bag may have; "
                             f"stopped there")
                return
            data = decompress_chunk(chunk)
            self.report.decompressed_bytes += len(data)
            messages = self.reader._chunk_records(data)
        except Exception as err:  # noqa: BLE001  any codec error means a corrupt chunk
            self.report.bad_chunks += 1
            self.problem(f"skipped a corrupt chunk at byte {pos:,} ({type(err).__name__}: {err})")
            return
        report = self.report
        report.chunks += 1
        report.messages += len(messages)
        compression = chunk.compression or "none"
        if compression not in report.compressions:
            report.compressions.append(compression)
        messages.sort(key=_LOG_TIME)
        if messages:
            self.span(messages[0][0], messages[-1][0])
        yield ("chunk", chunk.message_start_time, messages)


class BagReader:
    """A bag opened for reading; works with no ROS graph and no message package installed.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.mcap`` file.
    strict : bool
        Raise :class:`~evie_bag.errors.BagDamagedError` at the first damage instead of
        recovering what can be read.

    Raises
    ------
    BagNotFoundError
        If the file does not exist or cannot be read.
    BagFormatError
        If it is empty or does not start with the MCAP magic and a Header record.

    Notes
    -----
    ``channels``, ``profile`` and ``metadata`` are filled by the first pass over the file
    (:meth:`scan`, :meth:`messages`, or any reading); :meth:`scan` runs one if needed. Each
    pass reads with positional reads of its own, so passes never disturb one another.
    """

    def __init__(self, path: str | os.PathLike[str], *, strict: bool = False) -> None:
        self.path = os.fspath(path)
        self.strict = strict
        try:
            self._fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            raise BagNotFoundError(f"{self.path} does not exist") from None
        except OSError as err:
            raise BagNotFoundError(f"cannot read {self.path}: {err.strerror}") from None
        try:
            st = os.fstat(self._fd)
            if stat.S_ISDIR(st.st_mode):  # os.open opens a directory without complaint
                raise BagNotFoundError(
                    f"{self.path} is a directory; give the .mcap file inside it"
                )
            self.file_bytes = st.st_size  # [bytes] size when opened
            self.profile = self._header()
        except BaseException:
            self.close()
            raise
        self.channels: dict[str, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.report: ReadReport | None = None
        self._schemas: dict[int, tuple[str, str, str]] = {}
        self._by_id: dict[int, ChannelInfo] = {}
        self._scanned = False

    def _header(self) -> str:
        """The Header record's profile, after checking the magic."""
        if self.file_bytes == 0:
            raise BagFormatError(f"{self.path} is empty (0 bytes): not an MCAP bag")
        try:
            read_magic(_ExactStream(self._read(0, MAGIC_SIZE)))
        except (InvalidMagic, EndOfFile, struct.error):
            raise BagFormatError(
                f"{self.path} is not an MCAP file (no MCAP magic at its start)"
            ) from None
        head = self._read(MAGIC_SIZE, _RECORD_HEAD_SIZE)
        if len(head) < _RECORD_HEAD_SIZE:
            raise BagFormatError(f"{self.path} ends inside its Header record (cut off): "
                                 "nothing to read")
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode != Opcode.HEADER:
            raise BagFormatError(
                f"{self.path} is not a readable MCAP file (no Header record after the magic)"
            )
        if length > self.file_bytes - MAGIC_SIZE - _RECORD_HEAD_SIZE:
            raise BagFormatError(f"{self.path} ends inside its Header record (cut off): "
                                 "nothing to read")
        try:
            header = _parse(opcode, self._read(MAGIC_SIZE + _RECORD_HEAD_SIZE, length))
        except (McapError, struct.error, UnicodeDecodeError, ValueError):
            raise BagFormatError(
                f"{self.path} is not a readable MCAP file (corrupt Header record)"
            ) from None
        return header.profile

    def _read(self, offset: int, length: int) -> bytes:
        return os.pread(self._fd, length, offset)

    def close(self) -> None:
        """Release the file."""
        fd, self._fd = getattr(self, "_fd", -1), -1
        if fd >= 0:
            os.close(fd)

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def rosbag2_metadata(self) -> dict[str, Any] | None:
        """The ``rosbag2`` metadata record (metadata.yaml's body) as a mapping, or None.

        rosbag2 and this package's writer store it on a clean close only; a bag from another
        writer, or from a killed recorder, has none. Filled by the first pass, like ``channels``.
        """
        text = self.metadata.get("rosbag2", {}).get("serialized_metadata")
        if not text:
            return None
        try:
            body = yaml.safe_load(text)
        except yaml.YAMLError:
            return None
        return body if isinstance(body, dict) else None

    # -- records ---------------------------------------------------------------------------

    def _add(self, record: Any, report: ReadReport) -> None:
        """Register a Schema, Channel, Metadata or Statistics record of the walk."""
        if isinstance(record, Schema):
            self._add_schema(record)
        elif isinstance(record, Channel):
            self._add_channel(record)
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Statistics):
            report.statistics_messages = record.message_count

    def _add_schema(self, schema: Schema) -> None:
        text = schema.data.decode("utf-8")
        self._schemas.setdefault(schema.id, (schema.name, schema.encoding, text))

    def _add_channel(self, channel: Channel) -> None:
        if channel.id in self._by_id:
            return  # repeated in the summary section
        name, schema_encoding, text = self._schemas.get(channel.schema_id, ("", "", ""))
        info = ChannelInfo(channel.id, channel.topic, name, channel.message_encoding,
                           schema_encoding, text, dict(channel.metadata))
        self._by_id[channel.id] = info
        self.channels.setdefault(channel.topic, info)

    def _chunk_records(self, data: bytes) -> list[tuple]:
        """Parse a decompressed chunk; schemas and channels are registered, messages returned."""
        out: list[tuple] = []
        pos, size = 0, len(data)
        unpack_head, unpack_msg = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        while pos < size:
            opcode, length = unpack_head(data, pos)
            body, end = pos + 9, pos + 9 + length
            if end > size:
                raise ValueError(f"record at chunk offset {pos} overruns the chunk")
            if opcode == 0x05:  # Message (plain ints: comparing with an IntEnum is slower)
                cid, seq, log, pub = unpack_msg(data, body)
                out.append((log, pub, cid, seq, data[body + 22 : end]))
            elif opcode == 0x03:
                self._add_schema(_parse(opcode, data[body:end]))
            elif opcode == 0x04:
                self._add_channel(_parse(opcode, data[body:end]))
            pos = end
        return out

    # -- passes ----------------------------------------------------------------------------

    def _new_report(self) -> ReadReport:
        self.report = ReadReport(path=self.path, file_bytes=self.file_bytes)
        return self.report

    def _finish(self, report: ReadReport) -> None:
        if report.orphan_messages:
            report.problems.append(
                f"{report.orphan_messages:,} messages skipped: their channel record was lost"
            )
        stats = report.statistics_messages
        if report.complete and stats is not None and stats != report.messages:
            report.problems.append(
                f"statistics say {stats:,} messages, {report.messages:,} were readable"
            )
        self._scanned = True

    def _ordered(
        self, walk: _Walk, wanted: set[str] | None
    ) -> Iterator[tuple[int, int, int, int, bytes]]:
        """Merge the walk's messages into log-time order (see the module notes)."""
        pending: list[tuple] = []
        by_id = self._by_id
        report = walk.report

        def keep(batch: list[tuple]) -> list[tuple]:
            out = []
            for m in batch:
                channel = by_id.get(m[2])
                if channel is None:
                    report.orphan_messages += 1
                elif wanted is None or channel.topic in wanted:
                    out.append(m)
            return out

        for item in walk.records():
            if item[0] == "chunk":
                batch = keep(item[2])
                if pending:
                    # nothing at or after this chunk's start can come before it: release
                    cut = bisect.bisect_left(pending, item[1], key=_LOG_TIME)
                    yield from pending[:cut]
                    del pending[:cut]
                if pending and batch and batch[0][0] < pending[-1][0]:
                    pending = sorted(pending + batch, key=_LOG_TIME)  # two sorted runs: O(n)
                else:
                    pending.extend(batch)
                continue
            batch = keep([item[1]])
            if not batch:
                continue
            m = batch[0]
            if pending and m[0] < pending[-1][0]:
                bisect.insort_right(pending, m, key=_LOG_TIME)
            else:
                pending.append(m)
            if len(pending) > 8192:
                # messages outside chunks (an unchunked file): reorder within a bounded window
                yield from pending[:4096]
                del pending[:4096]
        yield from pending

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[RawMessage]:
        """Raw messages (CDR bytes) in log-time order; the report is final when this ends.

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics (all by default). Topics absent from the bag are not an error
            here; use :meth:`scan` to check first.
        start_ns, end_ns : int, optional
            [ns] keep ``start_ns <= log_time < end_ns``.

        Raises
        ------
        BagDamagedError
            In strict mode, at the first damage.
        """
        wanted = None if topics is None else set(topics)
        report = self._new_report()
        walk = _Walk(self, report, self.strict)
        by_id = self._by_id
        lo = -1 if start_ns is None else start_ns
        hi = 2**64 if end_ns is None else end_ns
        try:
            for log, pub, cid, seq, data in self._ordered(walk, wanted):
                if lo <= log < hi:
                    yield RawMessage(by_id[cid].topic, log, pub, seq, data)
        finally:
            self._finish(report)

    def scan(self) -> ReadReport:
        """Read the whole file once (no decoding) and return the report; fills ``channels``."""
        report = self._new_report()
        walk = _Walk(self, report, self.strict)
        by_id = self._by_id
        for item in walk.records():
            batch = item[2] if item[0] == "chunk" else [item[1]]
            report.orphan_messages += sum(1 for m in batch if m[2] not in by_id)
        self._finish(report)
        return report

    def ensure_scanned(self) -> None:
        """Run :meth:`scan` unless a pass already filled ``channels``."""
        if not self._scanned:
            self.scan()


def bag_topics(path: str | os.PathLike[str]) -> list[str]:
    """The topics of the bag ``path`` (its channels: one pass over the file, no decoding).

    Raises
    ------
    BagNotFoundError, BagFormatError
        Missing file, or not an MCAP file.
    """
    with BagReader(path) as reader:
        reader.ensure_scanned()
        return list(reader.channels)
