"""Rig logs: columns and units to SI, one-line errors, the time base, velocity filters."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from evie_bringup.bag_tools.rig_log import (
    bag_samples,
    derive_velocity,
    read_rig_log,
    rig_log_columns,
    write_rig_log,
)
from evie_bringup.errors import RigLogError

FULL = "time [s],height [m],pump_voltage [V],ground_force [N],drag_force [N]\n"


def _log(tmp_path: Path, text: str, name: str = "log.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


class TestRead:
    def test_units_convert_to_si_and_comments_and_extra_columns_drop_out(self, tmp_path):
        path = _log(tmp_path, (
            "\ufeff# rig 2, run 14 (a spreadsheet's byte order mark first)\n"
            "time [ms], height [mm],velocity [mm/s],pump_voltage [V],ground_force,"
            "drag_force [N],temperature [degC],external_force [N]\n"
            "0,2.5,-1,12,0.5,-0.01,21.5,0\n"
            "# the pump stalled here\n"
            "10,2.25,-2,12.5,0.25,-0.02,21.6,-3\n"
        ))
        log = read_rig_log(path)
        np.testing.assert_array_equal(log.stamp_ns, [0, 10_000_000])
        np.testing.assert_array_equal(log.t, [0.0, 0.01])
        np.testing.assert_allclose(log.columns["height"], [2.5e-3, 2.25e-3], rtol=1e-15)
        np.testing.assert_allclose(log.columns["velocity"], [-1e-3, -2e-3], rtol=1e-15)
        np.testing.assert_array_equal(log.columns["ground_force"], [0.5, 0.25])  # no unit: SI
        np.testing.assert_array_equal(log.columns["external_force"], [0.0, -3.0])
        assert log.units == {"time": "ms", "height": "mm", "velocity": "mm/s",
                             "pump_voltage": "V", "ground_force": "", "drag_force": "N",
                             "external_force": "N"}
        assert log.ignored == ["temperature [degC]"]

    def test_values_read_back_bit_for_bit(self, tmp_path):
        h = 0.0027031791882815106
        path = _log(tmp_path, FULL + f"0.0,{h!r},13.7,-0.04,nan\n0.01,{h!r},13.8,-0.05,0.0\n")
        log = read_rig_log(path)
        assert log.columns["height"][0] == h
        assert math.isnan(log.columns["drag_force"][0])

    @pytest.mark.parametrize(("text", "where", "what"), [
        ("time [s],height [m]\n0,1\n", "line 1, column 'pump_voltage'",
         "missing from the header .*--allow-missing"),
        ("time [s],height [cm]\n0,1\n", "line 1, column 'height'",
         r"unknown unit 'cm' \(accepted: m, mm\)"),
        ("time [s],time [ms],height\n0,0,1\n", "line 1, column 'time'", "appears twice"),
        (FULL + "0,1,12,0,0\n0.1,abc,12,0,0\n", "line 3, column 'height'",
         "'abc' is not a number"),
        (FULL + "0,1,12,0,0\n0.1,1,,0,0\n", "line 3, column 'pump_voltage'", "empty cell"),
        (FULL + "0,1,12,0,0\n0.1,1,12,0\n", "line 3", "4 cells, the header has 5"),
        (FULL + "0,1,12,0,0\n\n0.2,1,12,0,0\n0.2,1,12,0,0\n", "line 5, column 'time'",
         r"0.2 s does not increase \(the row before has 0.2 s\)"),
        (FULL + "-0.1,1,12,0,0\n", "line 2, column 'time'", "(-0.1|inf) is not a time >= 0"),
        (FULL + "inf,1,12,0,0\n", "line 2, column 'time'", "'inf' is not a finite number"),
        (FULL + "0,1,12,0,0\n0.1,nan,12,0,0\n", "line 3, column 'height'",
         "'nan' is not a finite number"),
        (FULL + "0,1,12,0,0\n0.1,1,12,-Infinity,0\n", "line 3, column 'ground_force'",
         "'-Infinity' is not a finite number"),  # a NaN force is "not measured", inf is not
        (FULL + "0,1,12,0,0\n0.1," + "9" * 500 + "x,12,0,0\n", "line 3, column 'height'",
         r"'9{79}\.\.\. \(501 characters\) is not a number"),
    ])
    def test_bad_input_is_one_line_naming_file_line_and_column(self, tmp_path, text, where,
                                                               what):
        path = _log(tmp_path, text)
        with pytest.raises(RigLogError, match=f"^{path}: {where}: {what}") as info:
            read_rig_log(path)
        assert "\n" not in str(info.value)

    def test_a_fifo_or_a_huge_file_is_refused_before_it_is_opened(self, tmp_path):
        import os

        from evie_bringup.bag_tools.rig_log import MAX_LOG_BYTES

        fifo = tmp_path / "pipe.csv"
        os.mkfifo(fifo)  # opening it to read would block until a writer comes
        with pytest.raises(RigLogError, match=r"rig log .*pipe.csv: not a regular file"):
            read_rig_log(fifo)
        big = tmp_path / "big.csv"
        with open(big, "wb") as f:
            f.truncate(MAX_LOG_BYTES + 1)  # sparse: no disk used
        with pytest.raises(RigLogError, match="268,435,457 bytes, more than the 268,435,456"):
            read_rig_log(big)

    def test_empty_files(self, tmp_path):
        with pytest.raises(RigLogError, match="no header row"):
            read_rig_log(_log(tmp_path, "# nothing\n\n"))
        with pytest.raises(RigLogError, match="no samples after the header"):
            read_rig_log(_log(tmp_path, FULL))
        with pytest.raises(RigLogError, match="does not exist"):
            read_rig_log(tmp_path / "nope.csv")

    def test_allow_missing_needs_only_time_and_height(self, tmp_path):
        log = read_rig_log(_log(tmp_path, "time,height\n0,1\n1,2\n"), allow_missing=True)
        assert set(log.columns) == {"height"}
        with pytest.raises(RigLogError, match="column 'height': missing"):
            read_rig_log(_log(tmp_path, "time,velocity\n0,1\n"), allow_missing=True)


class TestWrite:
    def test_a_written_log_reads_back(self, tmp_path):
        cols = {"time": np.array([0.0, 0.01, 0.02]), "pump_voltage": np.array([12.0, 12.5, 13.0]),
                "ground_force": np.array([0.1, 0.2, -0.3]), "drag_force": np.zeros(3),
                "external_force": np.array([0.0, -2.5, 0.0])}
        path = tmp_path / "w.csv"
        rows = write_rig_log(path, cols, np.array([2.5e-3, 2.4e-3, 2.3e-3]),
                             header="# made by a test\n")
        log = read_rig_log(path)
        assert rows == 3 and path.read_text().startswith("# made by a test\n")
        np.testing.assert_allclose(log.columns["height"], [2.5e-3, 2.4e-3, 2.3e-3], rtol=1e-12)
        for name in ("pump_voltage", "ground_force", "external_force"):
            np.testing.assert_allclose(log.columns[name], cols[name], rtol=1e-12)
        assert "velocity" not in log.columns  # import derives it


class TestTimeBase:
    def test_voltage_is_the_command_at_its_row_and_the_applied_voltage_of_the_next(
            self, tmp_path):
        path = _log(tmp_path, FULL + "0,1,10,0.1,0\n0.01,1,11,0.2,0\n0.02,1,12,0.3,0\n")
        s = bag_samples(read_rig_log(path), k_thrust=2e-3, velocity_filter="central")
        np.testing.assert_array_equal(s.command, [10.0, 11.0, 12.0])
        np.testing.assert_array_equal(s.pump_voltage, [np.nan, 10.0, 11.0])
        np.testing.assert_allclose(s.jet_force, [np.nan, 0.2, 0.242], rtol=1e-15)
        np.testing.assert_array_equal(s.external_force, [0.0, 0.0, 0.0])  # not in the log
        np.testing.assert_array_equal(s.ground_force, [0.1, 0.2, 0.3])
        assert s.notes["external_force"] == "not in the log: 0 N assumed (nothing pushed)"
        assert s.notes["velocity"].startswith("derived from height: central difference")

    def test_missing_columns_are_nan_and_give_no_commands(self, tmp_path):
        log = read_rig_log(_log(tmp_path, "time,height\n0,1\n1,2\n"), allow_missing=True)
        s = bag_samples(log, k_thrust=2e-3, velocity_filter="central")
        assert np.isnan(s.command).all() and np.isnan(s.ground_force).all()
        assert np.isnan(s.drag_force).all() and np.isnan(s.jet_force).all()
        np.testing.assert_array_equal(s.velocity, [1.0, 1.0])

    def test_rig_log_columns_take_the_last_command_at_or_before_each_sample(self):
        stamps = np.array([0, 10, 20, 20, 30], dtype=np.int64)  # 20 republished
        truth = {name: np.arange(5.0) for name in
                 ("height", "velocity", "ground_force", "drag_force", "external_force")}
        cols = rig_log_columns(truth, stamps, np.array([7.0, 8.0, 9.0]),
                               np.array([25, 10, 5], dtype=np.int64))
        assert list(cols) == ["time", "height", "velocity", "pump_voltage", "ground_force",
                              "drag_force", "external_force"]
        np.testing.assert_array_equal(cols["time"], [0.0, 1e-8, 2e-8, 3e-8])
        np.testing.assert_array_equal(cols["pump_voltage"], [np.nan, 8.0, 8.0, 7.0])
        np.testing.assert_array_equal(cols["height"], [0.0, 1.0, 2.0, 4.0])


class TestVelocity:
    def test_savgol_is_exact_for_constant_acceleration(self):
        t = np.arange(50) * 0.01
        h = 3e-3 + 0.02 * t - 0.5 * 0.4 * t ** 2
        np.testing.assert_allclose(derive_velocity(t, h, "savgol", 9), 0.02 - 0.4 * t,
                                   atol=1e-12)

    def test_central_difference_on_an_uneven_grid(self):
        t = np.array([0.0, 0.01, 0.025, 0.03, 0.05])
        np.testing.assert_allclose(derive_velocity(t, 2e-3 - 0.1 * t, "central"),
                                   np.full(5, -0.1), atol=1e-12)

    def test_savgol_refuses_what_it_cannot_do(self):
        t = np.array([0.0, 0.01, 0.025, 0.03, 0.05])
        with pytest.raises(RigLogError, match="evenly spaced.*--velocity-filter central"):
            derive_velocity(t, t, "savgol", 3)
        with pytest.raises(RigLogError, match="--window 4 must be odd"):
            derive_velocity(np.arange(9.0), np.arange(9.0), "savgol", 4)
        with pytest.raises(RigLogError, match="--window 11 is longer than the log"):
            derive_velocity(np.arange(9.0), np.arange(9.0), "savgol", 11)
