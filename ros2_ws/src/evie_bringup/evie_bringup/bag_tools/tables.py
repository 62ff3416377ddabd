"""Tables of bag topics (time columns, one column per scalar field, units) and their files.

One :class:`Table` per topic: ``time`` [s] (the header stamp; the log time for types without a
header), ``log_time`` [s] (when the recorder received the message), then every scalar field
by its dotted name (``header.stamp.sec``, ``height``) with its unit from the bag's schema.
Formats:

- ``csv``: ``NAME.csv`` per table; header cells ``height [m]`` (no brackets without a unit);
  floats written in full (Python's shortest exact form, so a value reads back bit for bit;
  ``nan``), integers as integers, booleans as 1 and 0. A text cell a spreadsheet would run
  as a formula (one that begins with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return)
  is written with a leading ``'``, and so is one that begins with ``'`` itself, so that
  :func:`csv_text` (drop one leading ``'``) gives the text back exactly: a frame id of
  ``=cmd|' /C calc'!A0`` is the cell ``'=cmd|' /C calc'!A0``.
- ``mat``: one MATLAB file (``scipy.io.savemat``, format 5) with one struct per table, named
  like the CSV file; each struct has one column vector per column (dots become ``_``:
  ``header_stamp_sec``; text becomes a cell array) and ``units``, a struct of unit strings by
  the same names. A column that would be called ``units`` is ``units_``.
- ``parquet``: ``NAME.parquet`` per table (pyarrow), columns named as in the CSV header, each
  with ``unit`` and ``field`` in its field metadata.

Seconds are ``ns / 1e9``, exact to the nanosecond up to about 26 days of time; for a wall
clock stamp the ``header.stamp.sec`` and ``header.stamp.nanosec`` columns are the exact ones.
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evie_bringup.errors import ExportError

__all__ = [
    "FORMATS",
    "csv_cell",
    "csv_text",
    "Column",
    "Table",
    "matlab_name",
    "table_names",
    "topic_table",
    "write_tables",
]

#: Export formats.
FORMATS = ("csv", "mat", "parquet")

# MATLAB identifiers: a letter, then letters, digits or underscores; namelengthmax is 63.
_MATLAB_MAX = 63


@dataclass(frozen=True)
class Column:
    """One column: its name (a dotted field name, ``time`` or ``log_time``), unit and values."""

    name: str
    unit: str
    values: np.ndarray

    @property
    def label(self) -> str:
        """The CSV and Parquet column name: ``height [m]``, or the name without a unit."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name


@dataclass(frozen=True)
class Table:
    """A table to export: ``name`` is its file stem and MATLAB struct name."""

    name: str
    columns: tuple[Column, ...]
    topic: str = ""  # the bag topic ("" for a derived table such as the rig log)
    type_name: str = ""

    def __len__(self) -> int:
        return int(self.columns[0].values.shape[0]) if self.columns else 0


def matlab_name(text: str, taken: set[str] | frozenset[str] = frozenset()) -> str:
    """A valid MATLAB identifier for ``text``, not in ``taken``.

    Characters other than letters, digits and ``_`` become ``_``; a name that does not start
    with a letter gets ``t_`` in front; names are cut to 63 characters; a taken name gets
    ``_`` (then ``_2``, ``_3``, ...) appended.
    """
    name = re.sub(r"\W", "_", text.strip("/"), flags=re.ASCII) or "t"
    if not name[0].isalpha():
        name = "t_" + name
    name = name[:_MATLAB_MAX]
    candidate, k = name, 1
    while candidate in taken:
        suffix = "_" if k == 1 else f"_{k}"
        candidate = name[: _MATLAB_MAX - len(suffix)] + suffix
        k += 1
    return candidate


def table_names(topics: Sequence[str], reserved: Sequence[str] = ()) -> dict[str, str]:
    """Topic -> table name (``/evie/truth`` -> ``evie_truth``), distinct and MATLAB-valid."""
    taken = set(reserved)
    out = {}
    for topic in topics:
        out[topic] = matlab_name(topic, taken)
        taken.add(out[topic])
    return out


def topic_table(name: str, topic: str, type_name: str, log_time_ns: np.ndarray,
                stamp_ns: np.ndarray | None, fields: Mapping[str, np.ndarray],
                units: Mapping[str, str]) -> Table:
    """The table of one topic (see the module notes for its columns).

    Parameters
    ----------
    log_time_ns, stamp_ns : ndarray of int64
        [ns] log times, and header stamps (None for a type without a header).
    fields : mapping of str to ndarray
        Dotted field name -> column, as :class:`evie_bag.TopicArrays` holds them.
    units : mapping of str to str
        Dotted field name -> unit (:func:`evie_bag.field_units`).
    """
    columns = [
        Column("time", "s", (log_time_ns if stamp_ns is None else stamp_ns) / 1e9),
        Column("log_time", "s", log_time_ns / 1e9),
    ]
    taken = {"time", "log_time"}
    for field, values in fields.items():
        label = field
        while label in taken:  # a field called time or log_time
            label += "_"
        taken.add(label)
        columns.append(Column(label, units.get(field, ""), values))
    return Table(name, tuple(columns), topic, type_name)


#: First characters of a text cell that a spreadsheet reads as a formula (OWASP's CSV
#: injection list), and the quote that escapes them.
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r", "'")


def csv_cell(text: str) -> str:
    """``text`` as a CSV cell no spreadsheet runs: a leading ``'`` before a formula start."""
    return "'" + text if text.startswith(_FORMULA_START) else text


def csv_text(cell: str) -> str:
    """The text of a cell :func:`csv_cell` wrote (the inverse: one leading ``'`` dropped)."""
    return cell[1:] if cell.startswith("'") else cell


def _cells(values: np.ndarray) -> list[Any]:
    if values.dtype.kind == "b":
        return values.astype(np.int8).tolist()
    if values.dtype.kind in "USO":
        return [csv_cell(str(v)) for v in values.tolist()]
    return values.tolist()  # Python floats print in their shortest exact form


def write_csv(table: Table, path: Path) -> Path:
    """``table`` as a CSV file at ``path``."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow([c.label for c in table.columns])
        writer.writerows(zip(*(_cells(c.values) for c in table.columns), strict=True))
    return path


def _matlab_value(values: np.ndarray) -> np.ndarray:
    if values.dtype.kind in "US":
        return np.asarray(values.tolist(), dtype=object)  # a cell array of char
    return values


def write_mat(tables: Sequence[Table], path: Path, info: Mapping[str, Any]) -> Path:
    """All tables in one MATLAB file: a struct per table, and ``info`` as ``export_info``.

    ``info`` values must be what ``scipy.io.savemat`` stores (numbers, strings, nested
    mappings); ``export_info`` is a reserved name (:func:`table_names`).
    """
    from scipy.io import savemat

    data: dict[str, Any] = {}
    for table in tables:
        struct: dict[str, Any] = {}
        units: dict[str, str] = {}
        taken = {"units"}
        for column in table.columns:
            key = matlab_name(column.name.replace(".", "_"), taken)
            taken.add(key)
            struct[key] = _matlab_value(column.values)
            units[key] = column.unit
        struct["units"] = units
        data[table.name] = struct
    data["export_info"] = dict(info)
    savemat(path, data, oned_as="column", long_field_names=True, do_compression=True)
    return path


def write_parquet(table: Table, path: Path, metadata: Mapping[str, str]) -> Path:
    """``table`` as a Parquet file (pyarrow), with ``metadata`` in the file's schema.

    Raises
    ------
    ExportError
        If pyarrow is not installed.
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ExportError(
            "--format parquet needs pyarrow, which is not installed here "
            "(pip install pyarrow; csv and mat need nothing more)"
        ) from None
    fields, arrays = [], []
    for column in table.columns:
        array = pa.array(column.values)
        fields.append(pa.field(column.label, array.type,
                               metadata={"unit": column.unit, "field": column.name}))
        arrays.append(array)
    schema = pa.schema(fields, metadata=dict(metadata))
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), path)
    return path


def write_tables(tables: Sequence[Table], directory: Path, fmt: str, stem: str,
                 info: Mapping[str, Any]) -> list[Path]:
    """Write ``tables`` into ``directory`` in format ``fmt``; the files written.

    ``stem`` names the single MATLAB file (``STEM.mat``); ``info`` is stored with the data
    (``export_info`` in MATLAB, the schema metadata in Parquet, as JSON text).
    """
    if fmt == "csv":
        return [write_csv(t, directory / f"{t.name}.csv") for t in tables]
    if fmt == "mat":
        return [write_mat(tables, directory / f"{stem}.mat", info)]
    if fmt == "parquet":
        meta = {"evie_export": json.dumps(dict(info), sort_keys=True)}
        paths = []
        for t in tables:
            paths.append(write_parquet(t, directory / f"{t.name}.parquet",
                                       {**meta, "topic": t.topic, "type": t.type_name}))
        return paths
    raise ExportError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
