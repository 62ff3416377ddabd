"""``ros2 run evie_bringup info BAG``: what ``ros2 bag info`` prints, and whether the bag is whole.

No ``ros2 bag`` on PyPI, so this is its ``info`` for rosbag2-style MCAP bags, read with
evie_bag (one pass over the file, no decoding, no ROS graph). Besides rosbag2's lines it gives
each topic's rate, the chunk compression, and the bag's health: complete (closed by its
writer), or what was recovered from a damaged or cut one.

``--json`` prints one JSON object for scripts. Its keys are stable (``info_version`` 1):

- ``info_version`` (1), ``path``, ``files`` (file names), ``size_bytes``,
  ``storage_identifier`` ("mcap"), ``profile`` ("ros2" for rosbag2 bags), ``ros_distro``
  (from the rosbag2 metadata record, null without one), ``compression`` (list of chunk
  compressions: "zstd", "lz4", "none"), ``serialization_formats`` (list, "cdr" for ROS 2);
- ``messages``, ``start_ns``, ``end_ns`` (first and last log time [ns], null if empty),
  ``duration_s`` [s];
- ``complete`` (the writer closed the bag: footer found), ``ok`` (complete and nothing
  skipped), ``report`` (the one-line health report), ``recovered`` (``bytes_read``,
  ``chunks``, ``bad_chunks``, ``skipped_records``, ``orphan_messages``, ``stopped_at``,
  ``problems``);
- ``topics``: a list, by name, of ``name``, ``type``, ``count``, ``rate_hz`` (messages
  after the first over the topic's own span, 0 for fewer than two), ``serialization_format``,
  ``type_hash``, ``start_ns``, ``end_ns``, ``bytes`` (CDR payload);
- ``custom_data``: the rosbag2 metadata's ``custom_data`` (what recorded or imported the bag).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from evie_bag import BagError, BagReader, TopicSummary
from evie_bringup.bag_tools.cli_common import OneLineParser, format_bytes

__all__ = ["INFO_VERSION", "bag_info", "format_info", "main"]

#: Version of the ``--json`` layout; bumped only if a key changes meaning or goes away.
INFO_VERSION = 1


def bag_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Everything ``info`` prints, as the ``--json`` mapping (see the module notes).

    Raises
    ------
    evie_bag.BagError
        Missing file, not an MCAP file, or a file with nothing readable (one-line message).
    """
    with BagReader(path) as reader:
        counts: dict[str, list[int]] = {}  # topic -> [count, bytes, first ns, last ns]
        for m in reader.messages():
            c = counts.get(m.topic)
            if c is None:
                counts[m.topic] = [1, len(m.data), m.log_time_ns, m.log_time_ns]
            else:
                c[0] += 1
                c[1] += len(m.data)
                c[3] = m.log_time_ns
        report = reader.report
        assert report is not None
        meta = reader.rosbag2_metadata or {}
        topics = []
        for name in sorted(reader.channels):
            channel = reader.channels[name]
            n, size, first, last = counts.get(name, [0, 0, None, None])
            rate = TopicSummary(name, channel.type_name, n, size, first or 0, last or 0).rate_hz
            topics.append({
                "name": name, "type": channel.type_name, "count": n, "rate_hz": rate,
                "serialization_format": channel.message_encoding,
                "type_hash": channel.type_hash, "start_ns": first, "end_ns": last,
                "bytes": size,
            })
        start, end = report.start_ns, report.end_ns
        return {
            "info_version": INFO_VERSION,
            "path": reader.path,
            "files": [os.path.basename(reader.path)],
            "size_bytes": reader.file_bytes,
            "storage_identifier": "mcap",
            "profile": reader.profile,
            "ros_distro": meta.get("ros_distro"),
            "compression": list(report.compressions),
            "serialization_formats": sorted({t["serialization_format"] for t in topics}),
            "messages": report.messages,
            "start_ns": start,
            "end_ns": end,
            "duration_s": (end - start) / 1e9 if start is not None else 0.0,
            "complete": report.complete,
            "ok": report.ok,
            "report": report.line(),
            "recovered": {
                "bytes_read": report.bytes_read, "chunks": report.chunks,
                "bad_chunks": report.bad_chunks, "skipped_records": report.skipped_records,
                "orphan_messages": report.orphan_messages, "stopped_at": report.stopped_at,
                "problems": list(report.problems),
            },
            "topics": topics,
            "custom_data": dict(meta.get("custom_data") or {}),
        }


def _when(ns: int | None) -> str:
    """``Jan  1 1970 00:00:20.000000000 (20.000000000)``: local time, as rosbag2 prints it."""
    if ns is None:
        return "-"
    sec, nsec = divmod(ns, 1_000_000_000)
    return f"{time.strftime('%b %e %Y %H:%M:%S', time.localtime(sec))}.{nsec:09d} " \
           f"({sec}.{nsec:09d})"


def format_info(info: dict[str, Any]) -> str:
    """The text ``info`` prints: ``ros2 bag info``'s lines, then rates and the bag's state."""
    pad = 19  # rosbag2 aligns values after "Topic information: "
    lines = [
        ("Files:", ", ".join(info["files"])),
        ("Bag size:", f"{format_bytes(info['size_bytes'])} ({info['size_bytes']:,} bytes)"),
        ("Storage id:", info["storage_identifier"]),
        ("ROS Distro:", info["ros_distro"] or "unknown (no rosbag2 metadata)"),
        ("Compression:", ", ".join(info["compression"]) or "none (no chunk)"),
        ("Duration:", f"{info['duration_s']:.9f}s"),
        ("Start:", _when(info["start_ns"])),
        ("End:", _when(info["end_ns"])),
        ("Messages:", str(info["messages"])),
    ]
    text = [f"{key:<{pad}}{value}" for key, value in lines]
    topics = info["topics"]
    for i, t in enumerate(topics):
        rate = f"{t['rate_hz']:.1f} Hz" if t["rate_hz"] else "-"
        head = "Topic information:" if i == 0 else ""
        text.append(f"{head:<{pad}}Topic: {t['name']} | Type: {t['type']} | Count: {t['count']}"
                    f" | Rate: {rate} | Serialization Format: {t['serialization_format']}")
    if not topics:
        text.append(f"{'Topic information:':<{pad}}(no topics)")
    state = "complete" if info["ok"] else info["report"].split(": ", 1)[-1]
    text.append(f"{'State:':<{pad}}{state}")
    return "\n".join(text)


def _parser() -> OneLineParser:
    p = OneLineParser(
        prog="info",
        description="Print what `ros2 bag info` prints about a rosbag2-style MCAP bag "
                    "(duration, start and end, size, storage id, compression, messages per "
                    "topic with type, count, rate and serialization format), and whether the "
                    "bag is complete or what was recovered from a damaged one.",
        epilog="--json prints one JSON object with stable keys (info_version 1): "
               "info_version, path, files, size_bytes, storage_identifier, profile, ros_distro, "
               "compression, serialization_formats, messages, start_ns, end_ns, duration_s, "
               "complete, ok, report, recovered{bytes_read, chunks, bad_chunks, "
               "skipped_records, orphan_messages, stopped_at, problems}, topics[{name, type, "
               "count, rate_hz, serialization_format, type_hash, start_ns, end_ns, bytes}], "
               "custom_data. Exit code 0 when the bag was read (damaged or not), 2 when it "
               "cannot be read at all.",
    )
    p.add_argument("bag", help="bag file (.mcap)")
    p.add_argument("--json", action="store_true", help="one JSON object for scripts")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup info``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        info = bag_info(args.bag)
    except BagError as err:
        print(f"info: {err}", file=sys.stderr)
        return 2
    try:
        print(json.dumps(info, indent=2) if args.json else format_info(info), flush=True)
    except BrokenPipeError:
        # a reader that stopped early (info BAG | head): no traceback, and none at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
