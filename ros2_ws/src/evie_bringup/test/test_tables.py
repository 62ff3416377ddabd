"""Export tables: names, CSV written bit for bit, MATLAB structs with units, Parquet."""

from __future__ import annotations

import csv
import re

import numpy as np
import pytest

from evie_bringup.bag_tools.tables import matlab_name, table_names, topic_table, write_tables
from evie_bringup.errors import ExportError

IDENTIFIER = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")


@pytest.fixture
def table():
    """Three messages of a VerticalState-like topic with a NaN, a string and a bool."""
    fields = {
        "header.stamp.sec": np.array([0, 0, 1], dtype=np.int64),
        "header.stamp.nanosec": np.array([0, 10_000_000, 0], dtype=np.int64),
        "header.frame_id": np.array(["surface", "surface", "s,2"]),
        "height": np.array([0.0027031791882815106, np.nan, 1e-300]),
        "time": np.array([True, False, True]),  # a field named like the time column
    }
    return topic_table("evie_state", "/evie/state", "evie_msgs/msg/VerticalState",
                       np.array([5, 10_000_005, 1_000_000_005], dtype=np.int64),
                       np.array([0, 10_000_000, 1_000_000_000], dtype=np.int64),
                       fields, {"height": "m", "header.stamp.sec": ""})


class TestNames:
    def test_topics_become_distinct_matlab_identifiers(self):
        names = table_names(["/evie/truth", "/evie_truth", "/1st/topic", "/" + "x" * 80,
                             "/export_info"], reserved=["export_info"])
        assert names == {"/evie/truth": "evie_truth", "/evie_truth": "evie_truth_",
                         "/1st/topic": "t_1st_topic", "/" + "x" * 80: "x" * 63,
                         "/export_info": "export_info_"}
        assert all(IDENTIFIER.match(n) for n in names.values())

    def test_long_names_stay_within_63_when_suffixed(self):
        taken = {"a" * 63, "a" * 62 + "_"}
        assert matlab_name("a" * 70, taken) == "a" * 61 + "_2"


class TestFormats:
    def test_columns(self, table):
        assert [c.label for c in table.columns] == [
            "time [s]", "log_time [s]", "header.stamp.sec", "header.stamp.nanosec",
            "header.frame_id", "height [m]", "time_"]
        np.testing.assert_array_equal(table.columns[0].values, [0.0, 0.01, 1.0])
        np.testing.assert_array_equal(table.columns[1].values, [5e-9, 0.010000005, 1.000000005])

    def test_csv_reads_back_bit_for_bit(self, table, tmp_path):
        (path,) = write_tables([table], tmp_path, "csv", "bag", {})
        assert path.name == "evie_state.csv"
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        assert rows[0][5] == "height [m]" and len(rows) == 4
        got = [float(r[5]) for r in rows[1:]]
        assert got[0] == 0.0027031791882815106 and np.isnan(got[1]) and got[2] == 1e-300
        assert [r[4] for r in rows[1:]] == ["surface", "surface", "s,2"]
        assert [r[6] for r in rows[1:]] == ["1", "0", "1"]
        assert [int(r[3]) for r in rows[1:]] == [0, 10_000_000, 0]

    @pytest.mark.parametrize("text", ["=cmd|' /C calc'!A0", "+1+1", "-2+3", "@SUM(A1)",
                                      "\tx", "'quoted", "''", "surface", "a=b", ""])
    def test_csv_text_cells_never_run_as_formulas_and_read_back(self, tmp_path, text):
        from evie_bringup.bag_tools.tables import Column, Table, csv_text

        table = Table("t", (Column("frame", "", np.array([text, "plain"])),), "/t", "x/msg/T")
        (path,) = write_tables([table], tmp_path, "csv", "bag", {})
        with open(path, newline="") as f:
            cell = list(csv.reader(f))[1][0]
        assert not cell.startswith(("=", "+", "-", "@", "\t", "\r"))
        assert csv_text(cell) == text  # the round trip is exact

    def test_mat_has_a_struct_per_table_with_units(self, table, tmp_path):
        from scipy.io import loadmat

        (path,) = write_tables([table], tmp_path, "mat", "run", {"bag": "run.mcap", "ok": True})
        assert path.name == "run.mat"
        data = loadmat(path, simplify_cells=True)
        s = data["evie_state"]
        np.testing.assert_array_equal(s["height"], table.columns[5].values)
        np.testing.assert_array_equal(s["header_stamp_nanosec"], [0, 10_000_000, 0])
        assert s["header_stamp_nanosec"].dtype == np.int64
        assert list(s["header_frame_id"]) == ["surface", "surface", "s,2"]
        assert s["units"]["height"] == "m" and s["units"]["time"] == "s"
        assert all(IDENTIFIER.match(k) for k in s)
        assert data["export_info"]["bag"] == "run.mcap"
        raw = loadmat(path)["evie_state"]["height"][0, 0]
        assert raw.shape == (3, 1)  # column vectors, as iddata takes them

    def test_parquet_columns_carry_their_units(self, table, tmp_path):
        import pyarrow.parquet as pq

        (path,) = write_tables([table], tmp_path, "parquet", "bag", {"bag": "x.mcap"})
        read = pq.read_table(path)
        assert read.column_names[5] == "height [m]"
        np.testing.assert_array_equal(read.column("height [m]").to_numpy(),
                                      table.columns[5].values)
        field = read.schema.field("height [m]")
        assert field.metadata == {b"unit": b"m", b"field": b"height"}
        assert read.schema.metadata[b"topic"] == b"/evie/state"

    def test_unknown_format(self, table, tmp_path):
        with pytest.raises(ExportError, match="csv, mat, parquet"):
            write_tables([table], tmp_path, "xlsx", "bag", {})
