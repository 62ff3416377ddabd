"""``ros2 run evie_bringup export BAG -o DIR``: a bag's topics as tables for MATLAB, pandas, ...

One table per topic (see :mod:`evie_bringup.bag_tools.tables` for the columns and formats): a time
column in seconds from the header stamp, the log time, and every scalar field flattened to a
dotted name with its unit, read from the ``# [unit]`` comments of the definitions the bag
carries (no message package needed). ``--rig-log`` adds ``rig_log``, the run in the form
``import`` reads (:mod:`evie_bringup.bag_tools.rig_log`), so a simulated run and a rig
run go through the same path.

The output appears whole or not at all: the files are written into a temporary directory
next to DIR, which is renamed to DIR at the end; a failure removes it. DIR must not exist or
be empty. Besides the tables, DIR holds ``export.json``: the bag, its health, the window and,
per table, its file, topic, type, rows and columns with units.

A damaged or incomplete bag (a killed recorder, a cut file) is refused with one line saying
what is recoverable, unless ``--accept-damaged``: the tables then hold what was recovered and
``export.json`` (and ``export_info`` in MATLAB) says so, because a table, once out of the
bag, no longer shows that it is incomplete.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evie_bag import (
    BagArrays,
    BagError,
    BagReader,
    ChannelInfo,
    ReadReport,
    field_units,
    read_arrays,
)
from evie_bringup.bag_tools.cli_common import OneLineParser
from evie_bringup.bag_tools.rig_log import COLUMNS, rig_log_columns
from evie_bringup.bag_tools.tables import (
    FORMATS,
    Column,
    Table,
    table_names,
    topic_table,
    write_tables,
)
from evie_bringup.errors import BringupError, ExportError
from evie_ros_common.topics import (
    NamespaceError,
    bag_namespace,
    namespace_of,
    robot_view,
    under,
)

__all__ = ["EXPORT_VERSION", "export_bag", "main"]

#: Version of ``export.json``'s layout.
EXPORT_VERSION = 1
TRUTH, PUMP = "/evie/truth", "/evie/pump_cmd"
RIG_LOG = "rig_log"


def _check_output(out: Path) -> None:
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise ExportError(f"{out} exists and is not an empty directory; give a new one")
    if not out.parent.is_dir():
        raise ExportError(f"cannot create {out}: {out.parent} is not a directory")


def export_bag(
    bag: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    fmt: str = "csv",
    topics: Sequence[str] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    rig_log: bool = False,
    accept_damaged: bool = False,
    namespace: str | None = None,
) -> dict[str, Any]:
    """Export ``bag`` into the new directory ``out``; returns what ``export.json`` holds.

    Parameters
    ----------
    bag : str or os.PathLike
        The ``.mcap`` bag.
    out : str or os.PathLike
        Output directory; must not exist, or be empty.
    fmt : {"csv", "mat", "parquet"}
        File format.
    topics : sequence of str, optional
        Topics to export (default all).
    start_s, end_s : float, optional
        [s] keep messages logged in ``[start_s, end_s)`` after the bag's first message.
    rig_log : bool
        Also write ``rig_log`` from ``/evie/truth`` and ``/evie/pump_cmd``.
    accept_damaged : bool
        Export what a damaged or incomplete bag holds instead of refusing it.
    namespace : str, optional
        The robot (``/NS/evie/...``): by default only its topics and the global ones are
        exported, and ``rig_log`` is its run. None: every topic; ``rig_log`` from the bag's
        only robot.

    Raises
    ------
    evie_bag.BagError
        Missing or unreadable bag, unknown topic, undecodable type.
    evie_ros_common.topics.NamespaceError
        ``namespace`` not in the bag; ``rig_log`` and no namespace in a bag of several robots.
    ExportError
        Output in the way, damaged bag without ``accept_damaged``, a bad window, parquet
        without pyarrow, ``rig_log`` without the topics it needs.
    """
    out = Path(out)
    _check_arguments(fmt, start_s, end_s)
    _check_output(out)
    report, channels = _scan(bag, accept_damaged)
    topics, rig = _robot(bag, channels, topics, namespace, rig_log)
    selected, wanted = _topics_to_read(bag, channels, topics, rig)
    arrays = read_arrays(bag, wanted, **_window(report.start_ns, start_s, end_s))
    tables = _tables(arrays, channels, selected, rig)
    info = _export_info(bag, fmt, report, start_s, end_s, tables)
    _write_atomically(out, tables, fmt, Path(bag).stem, info)
    return info


def _check_arguments(fmt: str, start_s: float | None, end_s: float | None) -> None:
    """Refuse an unknown format or a bad window."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    if start_s is not None and start_s < 0:
        raise ExportError(f"--start {start_s} s is negative")
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise ExportError(f"--end {end_s} s is not after --start {start_s} s")


def _scan(bag: str | os.PathLike[str],
          accept_damaged: bool) -> tuple[ReadReport, dict[str, ChannelInfo]]:
    """The bag's health and channels; a damaged bag is refused unless ``accept_damaged``."""
    with BagReader(bag) as reader:
        report = reader.scan()
        channels = dict(reader.channels)
    if not report.ok and not accept_damaged:
        raise ExportError(f"{report.line()}; --accept-damaged exports what was recovered")
    return report, channels


def _robot(bag: str | os.PathLike[str], channels: dict[str, ChannelInfo],
           topics: Sequence[str] | None, namespace: str | None,
           rig_log: bool) -> tuple[Sequence[str] | None, tuple[str, str] | None]:
    """The topics to export and the rig log's truth and pump topics (None: no rig log) for
    the robot ``namespace`` names, or the bag's only one: with a namespace and no ``topics``
    its topics and the global ones; a topic named as under no namespace (``/evie/state``)
    that the bag has not is the robot's."""
    root = [t for t in topics or () if t not in channels and namespace_of(t) == ""]
    if not (rig_log or namespace is not None or root):
        return topics, None
    ns = bag_namespace(channels, namespace, os.fspath(bag))
    if topics is not None:
        topics = [t if t in channels else under(t, ns) for t in topics]
    elif namespace is not None:
        topics = list(robot_view({t: t for t in channels}, ns).values())
    return topics, (under(TRUTH, ns), under(PUMP, ns)) if rig_log else None


def _topics_to_read(bag: str | os.PathLike[str], channels: dict[str, ChannelInfo],
                    topics: Sequence[str] | None,
                    rig_log: tuple[str, str] | None) -> tuple[list[str], list[str]]:
    """The topics to export as tables, and those to read (with the truth and pump topics
    ``rig_log`` names, when given)."""
    selected = list(channels) if topics is None else list(dict.fromkeys(topics))
    wanted = list(selected)
    if rig_log:
        missing = [t for t in rig_log if t not in channels]
        if missing:
            raise ExportError(f"--rig-log needs {' and '.join(missing)}, which "
                              f"{Path(bag).name} lacks")
        wanted += [t for t in rig_log if t not in wanted]
    return selected, wanted


def _window(bag_start_ns: int | None, start_s: float | None,
            end_s: float | None) -> dict[str, int | None]:
    """``read_arrays``' log-time window from the offsets after the bag's first message."""
    origin = bag_start_ns or 0
    return {
        "start_ns": None if start_s is None else origin + round(start_s * 1e9),
        "end_ns": None if end_s is None else origin + round(end_s * 1e9),
    }


def _tables(arrays: BagArrays, channels: dict[str, ChannelInfo], selected: list[str],
            rig_log: tuple[str, str] | None) -> list[Table]:
    """One table per selected topic, with its units, and ``rig_log`` (from the truth and
    pump topics it names) if asked for."""
    names = table_names(selected, reserved=["export_info", RIG_LOG] if rig_log else
                        ["export_info"])
    tables = [
        topic_table(names[t], t, arrays[t].type_name, arrays[t].log_time_ns,
                    arrays[t].stamp_ns, arrays[t].fields,
                    field_units(channels[t].type_name, channels[t].schema_text))
        for t in selected
    ]
    if rig_log:
        truth, pump = (arrays[t] for t in rig_log)
        columns = rig_log_columns(truth.fields, truth.stamp_ns, pump["voltage"], pump.stamp_ns)
        tables.append(Table(RIG_LOG, tuple(Column(n, COLUMNS[n], v)
                                           for n, v in columns.items())))
    return tables


def _export_info(bag: str | os.PathLike[str], fmt: str, report: ReadReport,
                 start_s: float | None, end_s: float | None,
                 tables: list[Table]) -> dict[str, Any]:
    """What ``export.json`` holds (each table's file is added when written)."""
    return {
        "export_version": EXPORT_VERSION,
        "bag": os.path.abspath(bag),
        "format": fmt,
        "complete": report.complete,
        "ok": report.ok,
        "report": report.line(),
        "bag_start_ns": report.start_ns,
        "window_s": [start_s, end_s],
        "tables": [
            {"name": t.name, "topic": t.topic, "type": t.type_name, "rows": len(t),
             "columns": [{"name": c.name, "unit": c.unit, "label": c.label} for c in t.columns]}
            for t in tables
        ],
    }


def _mat_info(info: dict[str, Any]) -> dict[str, Any]:
    """``export.json`` in what savemat stores (no None, no lists of mappings)."""
    return {
        "bag": info["bag"], "complete": info["complete"], "ok": info["ok"],
        "report": info["report"],
        "bag_start_ns": info["bag_start_ns"] if info["bag_start_ns"] is not None else -1,
        "window_s": [float("nan") if w is None else w for w in info["window_s"]],
        "tables": {t["name"]: {"topic": t["topic"], "type": t["type"], "rows": t["rows"]}
                   for t in info["tables"]},
    }


def _write_atomically(out: Path, tables: list[Table], fmt: str, stem: str,
                      info: dict[str, Any]) -> None:
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.export-"))
    try:
        files = write_tables(tables, tmp, fmt, stem, _mat_info(info) if fmt == "mat" else info)
        for i, entry in enumerate(info["tables"]):
            entry["file"] = files[0 if fmt == "mat" else i].name  # mat: one file for all
        (tmp / "export.json").write_text(json.dumps(info, indent=2) + "\n")
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; an export is for sharing
        os.rename(tmp, out)  # replaces an empty directory, never a full one
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _parser() -> OneLineParser:
    p = OneLineParser(
        prog="export",
        description="Export a bag's topics as tables: one per topic, with a time column in "
                    "seconds (header stamp) and the log time, and every scalar field "
                    "flattened to a dotted name with its unit (from the bag's message "
                    "definitions). csv: DIR/TOPIC.csv; mat: one MATLAB file DIR/BAG.mat with "
                    "a struct per topic (units in .units); parquet: DIR/TOPIC.parquet. "
                    "DIR/export.json lists the tables, units and the bag's health.",
        epilog="The output directory appears complete or not at all. A damaged or incomplete "
               "bag is refused unless --accept-damaged. Exit code 2 for bad input.",
    )
    p.add_argument("bag", help="bag file (.mcap)")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="output directory (new, or empty)")
    p.add_argument("--format", choices=FORMATS, default="csv",
                   help="csv (default), mat (MATLAB, scipy.io.savemat) or parquet (pyarrow)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    p.add_argument("--start", type=float, metavar="S",
                   help="[s] from S seconds after the bag's first message")
    p.add_argument("--end", type=float, metavar="S",
                   help="[s] up to (not including) S seconds after the bag's first message")
    p.add_argument("--rig-log", action="store_true",
                   help="also write rig_log: /evie/truth and /evie/pump_cmd as the rig log "
                        "that `import` reads (time, height, velocity, pump_voltage, "
                        "ground_force, drag_force, external_force)")
    p.add_argument("--accept-damaged", action="store_true",
                   help="export what a damaged or incomplete bag holds instead of refusing")
    p.add_argument("--namespace", help="the robot (/NS/evie/...): only its topics and the "
                   "global ones, and --rig-log from it (default: every topic; --rig-log from "
                   "the bag's only robot)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup export``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        info = export_bag(args.bag, args.output, fmt=args.format, topics=args.topics,
                          start_s=args.start, end_s=args.end, rig_log=args.rig_log,
                          accept_damaged=args.accept_damaged, namespace=args.namespace)
    except (BagError, BringupError, NamespaceError, OSError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("export: interrupted; nothing written", file=sys.stderr)
        return 130
    if not info["ok"]:
        print(f"export: {info['report']}", file=sys.stderr)
    files = sorted({t["file"] for t in info["tables"]})
    rows = sum(t["rows"] for t in info["tables"])
    print(f"export: {len(info['tables'])} tables, {rows:,} rows -> {args.output}/ "
          f"({', '.join(files)}, export.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
