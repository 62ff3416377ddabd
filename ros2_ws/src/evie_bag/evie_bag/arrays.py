"""Bag topics as numpy arrays (log time + one column per scalar field), decoded with rosbags
(or, for a topic of fixed layout, read at once: ``flat_cdr``)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import BagError, BagFormatError, TopicNotFoundError, UnknownMessageTypeError
from .flat_cdr import NotFlat, flat_columns
from .reader import BagReader, ChannelInfo, RawMessage, ReadReport

__all__ = [
    "BagArrays",
    "TopicArrays",
    "decoded_messages",
    "decoder_for",
    "read_arrays",
    "reader_arrays",
]

Decoder = Callable[[bytes], Any]


def _typestore(channel: ChannelInfo) -> tuple[Any, str]:
    """A rosbags typestore with the channel's type registered from the bag's schema, and
    the type's name.

    Raises
    ------
    UnknownMessageTypeError, BagFormatError
        As :func:`decoder_for`.
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    name = channel.type_name or "<no schema>"
    if channel.message_encoding != "cdr":
        raise BagFormatError(
            f"topic {channel.topic} is encoded as {channel.message_encoding!r}, not cdr"
        )
    if channel.schema_encoding != "ros2msg" or not channel.schema_text.strip():
        raise UnknownMessageTypeError(
            name,
            f"the bag holds no ros2msg definition for topic {channel.topic} "
            f"(schema encoding {channel.schema_encoding!r})",
        )
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_msg(channel.schema_text, name))
    except Exception as err:  # noqa: BLE001  rosbags raises assorted parse errors
        raise UnknownMessageTypeError(
            name, f"its definition in the bag cannot be parsed ({type(err).__name__}: {err})"
        ) from None
    if name not in store.types:
        raise UnknownMessageTypeError(name, "its definition in the bag does not define it")
    return store, name


def decoder_for(channel: ChannelInfo) -> Decoder:
    """A CDR decoder for a channel, built by rosbags from the schema stored in the bag.

    No message package needs to be installed: the bag carries the definitions. rosbags'
    deserializer (code generated per type) rather than mcap_ros2's: the same arrays, to the
    bit and dtype, and ``read_arrays`` of the 360 s excitation bag 1.3x faster (1.15 s
    against 1.52 s of CPU, best of 4 in one run, when the decoder was swapped;
    ``benchmarks/bench_bag_libraries.py`` times it against the libraries' own readers).

    Raises
    ------
    UnknownMessageTypeError
        If the bag has no usable ``ros2msg`` definition for the channel's type.
    BagFormatError
        If the channel is not CDR encoded.
    """
    store, name = _typestore(channel)

    def decode(data: bytes) -> Any:
        return store.deserialize_cdr(data, name)

    return decode


def decoded_messages(
    reader: BagReader, topics: Iterable[str] | None = None, **window: int | None
) -> Iterator[tuple[RawMessage, Any]]:
    """``(raw, decoded)`` pairs in log-time order; ``window`` is ``start_ns``/``end_ns``.

    Raises
    ------
    UnknownMessageTypeError
        At the first message of a topic whose type cannot be decoded.
    BagFormatError
        If a message does not decode with its schema (corrupt payload), naming the topic.
    """
    decoders: dict[str, Decoder] = {}
    for raw in reader.messages(topics, **window):
        decode = decoders.get(raw.topic)
        if decode is None:
            decode = decoders[raw.topic] = decoder_for(reader.channels[raw.topic])
        yield raw, _decoded(decode, reader.channels[raw.topic], raw.data, raw.log_time_ns)


def _decoded(decode: Decoder, channel: ChannelInfo, data: bytes, log_time_ns: int) -> Any:
    """``decode(data)``, a corrupt payload as a BagFormatError naming the topic and time."""
    try:
        return decode(data)
    except Exception as err:  # noqa: BLE001  the CDR reader raises struct/index errors
        raise BagFormatError(
            f"a {channel.type_name} message on {channel.topic} at log time "
            f"{log_time_ns} ns does not decode ({type(err).__name__}: {err})"
        ) from None


def _columns(value: Any, prefix: str = "") -> Iterator[tuple[str, tuple[str, ...]]]:
    """Dotted names and attribute paths of a decoded message's scalar leaves (lists dropped)."""
    for f in dataclasses.fields(value):
        name = f.name
        if name.startswith("__"):  # rosbags' __msgtype__
            continue
        child = getattr(value, name)
        dotted = prefix + name
        if dataclasses.is_dataclass(child):
            for sub, path in _columns(child, dotted + "."):
                yield sub, (name, *path)
        elif isinstance(child, bool | int | float | str):
            yield dotted, (name,)


def _get(value: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        value = getattr(value, name)
    return value


@dataclass(frozen=True)
class TopicArrays:
    """One topic's messages as columns, in log-time order.

    ``fields`` maps dotted field names (``height``, ``header.stamp.sec``) to 1-D arrays of
    length ``len(self)``: float64 for float fields (NaN kept), int64 for integers, bool, or
    str. Fields that are lists (``status[]`` of DiagnosticArray) are not columns; read those
    with :func:`decoded_messages`.
    """

    topic: str
    type_name: str
    log_time_ns: np.ndarray  # int64 [ns] recorder clock (sim time when /clock drove it)
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.fields[name]
        except KeyError:
            raise BagError(
                f"{self.topic} ({self.type_name}) has no field {name!r}; "
                f"fields: {', '.join(self.fields) or 'none'}"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self.fields

    @property
    def names(self) -> list[str]:
        """Column names."""
        return list(self.fields)

    @property
    def stamp_ns(self) -> np.ndarray | None:
        """``header.stamp`` as int64 [ns], None if the type has no header."""
        sec = self.fields.get("header.stamp.sec")
        nsec = self.fields.get("header.stamp.nanosec")
        if sec is None or nsec is None:
            return None
        return sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)

    def time(self, source: str = "stamp", origin_ns: int | None = None) -> np.ndarray:
        """Time of each message [s] as float64, from ``header.stamp`` or the log time.

        Parameters
        ----------
        source : {"stamp", "log"}
            ``stamp`` is the physical sample time the publisher wrote (falls back to the log
            time for types without a header); ``log`` is when the recorder received it.
        origin_ns : int, optional
            [ns] subtracted before converting, for precision (e.g. the bag's first log time);
            by default times are absolute.
        """
        if source not in ("stamp", "log"):
            raise BagError(f"time source {source!r} is not 'stamp' or 'log'")
        ns = self.stamp_ns if source == "stamp" else None
        if ns is None:
            ns = self.log_time_ns
        return (ns - (origin_ns or 0)).astype(np.float64) * 1e-9


class BagArrays(dict[str, TopicArrays]):
    """Topic name to :class:`TopicArrays`, plus the :class:`ReadReport` of the pass.

    ``complete`` is False for a bag recovered from a killed or failed recorder; the arrays
    then hold everything that was readable (``report.line()`` says how much).
    """

    def __init__(self, path: str, report: ReadReport, topics: Mapping[str, TopicArrays]):
        super().__init__(topics)
        self.path = path
        self.report = report

    @property
    def complete(self) -> bool:
        """True if the bag was closed cleanly and read without damage."""
        return self.report.ok

    @property
    def start_ns(self) -> int | None:
        """[ns] earliest log time over the returned topics, None if they are empty."""
        firsts = [int(t.log_time_ns[0]) for t in self.values() if len(t)]
        return min(firsts) if firsts else None


def read_arrays(
    path: str | os.PathLike[str],
    topics: Sequence[str] | None = None,
    *,
    fields: Mapping[str, Sequence[str]] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    strict: bool = False,
) -> BagArrays:
    """Load topics of a bag into numpy arrays; no ROS graph or message package is needed.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` bag.
    topics : sequence of str, optional
        Topics to load (default: every topic in the bag). Each must be in the bag.
    fields : mapping of topic to field names, optional
        Only these columns for a topic (dotted names such as ``header.stamp.sec``); default
        every scalar field.
    start_ns, end_ns : int, optional
        [ns] keep messages with ``start_ns <= log_time < end_ns``.
    strict : bool
        Raise :class:`~evie_bag.errors.BagDamagedError` for a truncated or corrupt bag
        instead of returning what is recoverable.

    Returns
    -------
    BagArrays
        ``arrays["/evie/truth"]["height"]`` is a float64 array [m]; ``.log_time_ns`` and
        ``.time()`` give the times; ``arrays.report`` says whether the bag was complete.

    Raises
    ------
    BagNotFoundError, BagFormatError
        Missing file, not an MCAP file, or an undecodable message.
    TopicNotFoundError
        A requested topic is not in the bag (the message lists those that are).
    UnknownMessageTypeError
        The bag holds no usable definition for a requested topic's type.
    BagError
        A requested field is not in the topic's type.
    """
    with BagReader(path, strict=strict) as reader:
        return reader_arrays(reader, topics, fields=fields, start_ns=start_ns, end_ns=end_ns)


def reader_arrays(
    reader: BagReader,
    topics: Sequence[str] | None = None,
    *,
    fields: Mapping[str, Sequence[str]] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> BagArrays:
    """:func:`read_arrays` of a bag already open (scanned once, by this call or before it:
    a caller that looked at its channels first reads the file twice, not three times)."""
    reader.ensure_scanned()
    available = dict(reader.channels)
    wanted = _requested(reader, available, topics)
    times, payloads = _collect(reader, wanted, start_ns, end_ns)
    result: dict[str, TopicArrays] = {
        topic: TopicArrays(topic=topic, type_name=available[topic].type_name,
                           log_time_ns=np.asarray(times[topic], dtype=np.int64),
                           fields=_fields(available[topic], payloads[topic], times[topic],
                                          fields))
        for topic in wanted
    }
    assert reader.report is not None
    return BagArrays(reader.path, reader.report, result)


def _requested(reader: BagReader, available: dict[str, ChannelInfo],
               topics: Sequence[str] | None) -> list[str]:
    """The topics to read, each checked to be in the bag with a decodable type."""
    wanted = list(available) if topics is None else list(dict.fromkeys(topics))
    missing = [t for t in wanted if t not in available]
    if missing:
        state = "" if reader.report is None or reader.report.ok else " (bag is damaged)"
        raise TopicNotFoundError(
            f"{', '.join(missing)} not in {reader.path}{state}; topics: "
            f"{', '.join(sorted(available)) or 'none'}"
        )
    for topic in wanted:
        decoder_for(available[topic])  # fail before the pass for an undecodable type
    return wanted


def _collect(reader: BagReader, wanted: list[str], start_ns: int | None,
             end_ns: int | None) -> tuple[dict[str, list[int]], dict[str, list[bytes]]]:
    """One pass over the bag: per topic, the log times and the CDR payloads."""
    times: dict[str, list[int]] = {t: [] for t in wanted}
    payloads: dict[str, list[bytes]] = {t: [] for t in wanted}
    for raw in reader.messages(wanted, start_ns=start_ns, end_ns=end_ns):
        times[raw.topic].append(raw.log_time_ns)
        payloads[raw.topic].append(raw.data)
    return times, payloads


def _fields(channel: ChannelInfo, payloads: list[bytes], times: list[int],
            fields: Mapping[str, Sequence[str]] | None) -> dict[str, np.ndarray]:
    """One topic's columns: read at once where the payloads have a fixed layout
    (:mod:`.flat_cdr`), else decoded message by message."""
    if not payloads:
        return {}
    store, name = _typestore(channel)

    def decode(i: int) -> Any:
        return _decoded(lambda d: store.deserialize_cdr(d, name), channel, payloads[i],
                        times[i])

    cols = _select(channel.topic, channel, decode(0), fields)
    try:
        return flat_columns(store.fielddefs, name, payloads, cols, decode)
    except NotFlat:
        pass
    values: list[list[Any]] = [[] for _ in cols]
    for i in range(len(payloads)):
        msg = decode(i)
        for column, (_, attr_path) in zip(values, cols, strict=True):
            column.append(_get(msg, attr_path))
    return {col: np.asarray(v) for (col, _), v in zip(cols, values, strict=True)}


def _select(
    topic: str,
    channel: ChannelInfo,
    msg: Any,
    fields: Mapping[str, Sequence[str]] | None,
) -> list[tuple[str, tuple[str, ...]]]:
    cols = list(_columns(msg))
    if fields is None or topic not in fields:
        return cols
    by_name = dict(cols)
    unknown = [f for f in fields[topic] if f not in by_name]
    if unknown:
        raise BagError(
            f"{topic} ({channel.type_name}) has no field {', '.join(map(repr, unknown))}; "
            f"fields: {', '.join(by_name)}"
        )
    return [(f, by_name[f]) for f in fields[topic]]
