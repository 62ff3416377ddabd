"""info, export and import on a bag of the simulator (issue 16).

What is shown:

- ``export`` (csv, with the rig log) then ``import`` of a simulated bag gives a bag from which
  identification reads the same arrays and builds the same model (matrices to 1e-9); the
  imported channels carry the recorder's schemas, type hashes and QoS metadata; replay and
  report take the imported bag;
- ``info`` gives the bag's counts, rates and health, for a complete and for a cut bag;
- ``export`` writes the bag's values with their units as CSV, MATLAB and Parquet, honours
  topics and the time window, refuses a damaged bag unless told, and never leaves a partial
  output;
- bad rig logs get one line naming file, line and column, exit code 2, and no bag; the
  shipped example log imports and identifies.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from evie_bag import BagReader, read_arrays
from evie_bringup.analysis.report import write_report
from evie_bringup.bag_tools.export import export_bag
from evie_bringup.bag_tools.info import bag_info, format_info
from evie_bringup.bag_tools.rig_import import import_rig_log
from evie_bringup.errors import ExportError
from evie_bringup.runners.scenario import load_scenario
from evie_bringup.runners.stack import run
from evie_estimator.identification.pipeline import identify
from evie_estimator.identification.records import DEFAULT_K_THRUST, read_bag

# [s] of the shipped excitation scenario (identification's run): 30 s is about 1 MB of
# messages, two chunks or more by size alone (768 KiB), however fast the recorder runs
DURATION = 30.0
SAMPLES = 3001  # 30 s at 100 Hz, t = 0 included
EVIE = ("/evie/truth", "/evie/state", "/evie/pump_cmd")
MATRICES = ("A", "B", "C", "D", "Al", "Bl")


def _exe(name: str) -> list[str]:
    """The installed executable, where `ros2 run evie_bringup NAME` finds it."""
    return [sys.executable, str(Path(get_package_prefix("evie_bringup")) / "lib" /
                                "evie_bringup" / name)]


def _run(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_exe(name) + list(args), capture_output=True, text=True, timeout=120)


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _cut(bag: Path, path: Path) -> Path:
    """``bag`` cut inside its last chunk: the earlier chunks whole (something to recover),
    the summary gone. The file's half, used before, fell inside the first chunk whenever
    the recorder, fast enough, closed the run in one or two chunks (0 messages recovered)."""
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 2, "the bag needs two chunks to lose one"
    last = chunks[-1]
    path.write_bytes(bag.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    return path


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory) -> Path:
    """The first DURATION seconds of the excitation run that identification uses."""
    full = load_scenario(Path(get_package_share_directory("evie_bringup")) / "scenarios" /
                         "excitation.yaml")
    scenario = dataclasses.replace(
        full, name="tools_run", duration=DURATION,
        pushes=tuple(p for p in full.pushes if p.time + p.duration < DURATION))
    return run(scenario, tmp_path_factory.mktemp("sim"), progress=False).bag


@pytest.fixture(scope="module")
def imported(sim_bag, tmp_path_factory) -> Path:
    """The simulated bag through the command lines: export --rig-log (csv), then import."""
    tmp = tmp_path_factory.mktemp("round_trip")
    out = _run("export", str(sim_bag), "-o", str(tmp / "csv"), "--rig-log")
    assert out.returncode == 0, out.stderr
    bag = tmp / "imported.mcap"
    done = _run("import", str(tmp / "csv" / "rig_log.csv"), "-o", str(bag))
    assert done.returncode == 0, done.stderr
    assert "velocity from the log" in done.stdout
    return bag


class TestRoundTrip:
    def test_identify_reads_the_same_arrays_and_builds_the_same_model(self, sim_bag,
                                                                      imported):
        a, b = read_bag(sim_bag), read_bag(imported)
        assert [len(r) for r in a] == [len(r) for r in b] == [SAMPLES - 1]
        for ra, rb in zip(a, b, strict=True):
            np.testing.assert_array_equal(rb.t, ra.t)
            np.testing.assert_array_equal(rb.u, ra.u)
            np.testing.assert_array_equal(rb.y, ra.y)
        ia, ib = identify(a), identify(b)
        for name in MATRICES:  # the lifted N4SID model
            np.testing.assert_allclose(getattr(ib.exact_model, name),
                                       getattr(ia.exact_model, name), rtol=0, atol=1e-9,
                                       err_msg=name)
        for name in ("Al", "Bl", "D", "E", "x0", "Q"):  # the dictionary-lifted one (default)
            np.testing.assert_allclose(getattr(ib.model, name), getattr(ia.model, name),
                                       rtol=0, atol=1e-9, err_msg=f"dictionary {name}")

    def test_imported_channels_are_written_as_the_recorder_writes_them(self, sim_bag,
                                                                       imported):
        sim, imp = BagReader(sim_bag), BagReader(imported)
        sim.scan()
        assert imp.scan().ok
        assert set(imp.channels) == {"/clock", *EVIE}
        for topic in EVIE:
            a, b = sim.channels[topic], imp.channels[topic]
            assert (b.type_name, b.schema_text, b.schema_encoding, b.message_encoding) == (
                a.type_name, a.schema_text, a.schema_encoding, a.message_encoding)
            assert b.metadata == a.metadata  # topic_type_hash and offered_qos_profiles
        custom = imp.rosbag2_metadata["custom_data"]
        assert custom["recorder"] == "evie_bringup import"
        assert custom["import.velocity"] == "from the log"

    def test_imported_truth_follows_the_time_base(self, sim_bag, imported):
        sim = read_arrays(sim_bag, list(EVIE))
        imp = read_arrays(imported, list(EVIE))
        cmd = sim["/evie/pump_cmd"]["voltage"]
        np.testing.assert_array_equal(imp["/evie/pump_cmd"]["voltage"], cmd)
        np.testing.assert_array_equal(imp["/evie/pump_cmd"].stamp_ns, sim["/evie/truth"].stamp_ns)
        truth = imp["/evie/truth"]
        # the applied voltage of sample k + 1 is the command of sample k
        np.testing.assert_array_equal(truth["pump_voltage"][1:], cmd[:-1])
        assert np.isnan(truth["pump_voltage"][0])
        np.testing.assert_allclose(truth["jet_force"][1:], DEFAULT_K_THRUST * cmd[:-1] ** 2,
                                   rtol=1e-15)
        for name in ("height", "velocity", "ground_force", "drag_force", "external_force"):
            np.testing.assert_array_equal(truth[name], sim["/evie/truth"][name], err_msg=name)
        np.testing.assert_array_equal(imp["/evie/state"]["height"], truth["height"])
        np.testing.assert_array_equal(truth.log_time_ns, truth.stamp_ns)


class TestImportedBagInTheTools:
    def test_report(self, imported, tmp_path):
        metrics, paths = write_report(imported, tmp_path / "report")
        assert metrics.complete and metrics.messages["/evie/truth"] == SAMPLES
        assert metrics.duration == pytest.approx(DURATION, abs=1e-9)
        assert sorted(p.name for p in paths) == ["forces.png", "overview.png", "summary.md"]

    def test_replay(self, imported, ros_context):
        from evie_bringup.bag_tools.replay import Replayer

        replayer = Replayer(str(imported), context=ros_context, rate=0.0,
                            topics=["/evie/state", "/evie/pump_cmd"])
        try:
            summary = replayer.play()
        finally:
            replayer.destroy_node()
        assert summary.counts == {"/evie/state": SAMPLES, "/evie/pump_cmd": SAMPLES}
        assert summary.bag_span_s == pytest.approx(DURATION)


class TestInfo:
    def test_json_counts_rates_and_health(self, sim_bag):
        out = _run("info", str(sim_bag), "--json")
        assert out.returncode == 0, out.stderr
        info = json.loads(out.stdout)
        arrays = read_arrays(sim_bag)
        assert info["info_version"] == 1 and info["storage_identifier"] == "mcap"
        assert (info["complete"], info["ok"], info["compression"]) == (True, True, ["zstd"])
        assert info["size_bytes"] == sim_bag.stat().st_size
        assert info["ros_distro"] == "jazzy" and info["serialization_formats"] == ["cdr"]
        topics = {t["name"]: t for t in info["topics"]}
        assert {t: v["count"] for t, v in topics.items()} == {t: len(a) for t, a in
                                                              arrays.items()}
        assert info["messages"] == sum(len(a) for a in arrays.values())
        truth = topics["/evie/truth"]
        assert truth["type"] == "evie_msgs/msg/SimTruth" and truth["count"] == SAMPLES
        assert truth["rate_hz"] == pytest.approx(100.0)
        assert (truth["start_ns"], truth["end_ns"]) == (0, int(DURATION * 1e9))
        assert info["duration_s"] == pytest.approx(
            (info["end_ns"] - info["start_ns"]) * 1e-9)
        assert info["custom_data"] == {"recorder": "evie_bringup record"}

    def test_text_has_ros2_bag_info_lines(self, sim_bag):
        text = format_info(bag_info(sim_bag))
        assert "Storage id:        mcap" in text
        assert (f"Topic: /evie/truth | Type: evie_msgs/msg/SimTruth | Count: {SAMPLES} | "
                "Rate: 100.0 Hz | Serialization Format: cdr") in text
        assert text.splitlines()[-1] == "State:             complete"

    def test_cut_bag_says_what_was_recovered(self, sim_bag, tmp_path):
        cut = _cut(sim_bag, tmp_path / "cut.mcap")
        info = bag_info(cut)
        reader = BagReader(cut)
        recovered = sum(1 for _ in reader.messages())
        assert (info["complete"], info["ok"], info["messages"]) == (False, False, recovered)
        assert 0 < recovered < bag_info(sim_bag)["messages"] and info["ros_distro"] is None
        assert info["recovered"]["stopped_at"] == reader.report.stopped_at
        assert format_info(info).splitlines()[-1].startswith(
            f"State:             incomplete; recovered {recovered:,} messages")

    def test_not_a_bag_is_one_line_exit_2(self, tmp_path):
        path = tmp_path / "notes.mcap"
        path.write_text("not a bag\n")
        out = _run("info", str(path))
        assert out.returncode == 2 and out.stdout == ""
        assert _one_line(out.stderr) == f"info: {path} is not an MCAP file (no MCAP magic at " \
                                        "its start)"


class TestExport:
    @pytest.mark.slow
    def test_csv_mat_and_parquet_hold_the_bag_values_and_units(self, sim_bag, tmp_path):
        import pyarrow.parquet as pq
        from scipy.io import loadmat

        truth = read_arrays(sim_bag, ["/evie/truth"])["/evie/truth"]
        for fmt in ("csv", "mat", "parquet"):
            info = export_bag(sim_bag, tmp_path / fmt, fmt=fmt)
            table = {t["topic"]: t for t in info["tables"]}["/evie/truth"]
            assert table["rows"] == SAMPLES and table["name"] == "evie_truth"
            units = {c["name"]: c["unit"] for c in table["columns"]}
            assert (units["time"], units["height"], units["ground_force"]) == ("s", "m", "N")
            assert json.loads((tmp_path / fmt / "export.json").read_text()) == info
        with open(tmp_path / "csv" / "evie_truth.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        np.testing.assert_array_equal([float(r["height [m]"]) for r in rows], truth["height"])
        np.testing.assert_array_equal([float(r["time [s]"]) for r in rows], truth.stamp_ns / 1e9)
        mat = loadmat(tmp_path / "mat" / f"{sim_bag.stem}.mat", simplify_cells=True)
        np.testing.assert_array_equal(mat["evie_truth"]["pump_voltage"], truth["pump_voltage"])
        assert mat["evie_truth"]["units"]["pump_voltage"] == "V"
        assert mat["export_info"]["ok"] == 1
        par = pq.read_table(tmp_path / "parquet" / "evie_truth.parquet")
        np.testing.assert_array_equal(par.column("drag_force [N]").to_numpy(),
                                      truth["drag_force"])

    def test_topics_and_window(self, sim_bag, tmp_path):
        info = export_bag(sim_bag, tmp_path / "w", topics=["/evie/state"], start_s=1.0,
                          end_s=2.0)
        assert [t["topic"] for t in info["tables"]] == ["/evie/state"]
        with open(tmp_path / "w" / "evie_state.csv", newline="") as f:
            times = [float(r["time [s]"]) for r in csv.DictReader(f)]
        np.testing.assert_array_equal(times, np.arange(100, 200) / 100)
        assert sorted(p.name for p in (tmp_path / "w").iterdir()) == ["evie_state.csv",
                                                                      "export.json"]

    def test_damaged_bag_is_refused_unless_accepted(self, sim_bag, tmp_path):
        cut = _cut(sim_bag, tmp_path / "cut.mcap")
        out = _run("export", str(cut), "-o", str(tmp_path / "out"))
        assert out.returncode == 2
        line = _one_line(out.stderr)
        assert line.startswith("export: cut.mcap: incomplete; recovered ")
        assert line.endswith("--accept-damaged exports what was recovered")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap"]  # nothing written
        info = export_bag(cut, tmp_path / "out", accept_damaged=True)
        recovered = read_arrays(cut)
        assert not info["complete"] and info["report"] == recovered.report.line()
        rows = {t["topic"]: t["rows"] for t in info["tables"]}
        assert rows == {t: len(a) for t, a in recovered.items()}

    def test_output_in_the_way_and_failures_leave_nothing(self, sim_bag, tmp_path,
                                                          monkeypatch):
        busy = tmp_path / "busy"
        busy.mkdir()
        (busy / "keep.txt").write_text("mine")
        with pytest.raises(ExportError, match="exists and is not an empty directory"):
            export_bag(sim_bag, busy)
        assert [p.name for p in busy.iterdir()] == ["keep.txt"]

        from evie_bringup.bag_tools import tables

        written = []

        def full_disk(table, path):
            if written:
                raise OSError(28, "No space left on device")
            written.append(path)
            path.write_text("partial")
            return path

        monkeypatch.setattr(tables, "write_csv", full_disk)
        with pytest.raises(OSError, match="No space left"):
            export_bag(sim_bag, tmp_path / "new")
        assert written and sorted(p.name for p in tmp_path.iterdir()) == ["busy"]


BAD_LOGS = [
    ("time [s],height [m],pump_voltage [V],drag_force [N]\n0,1,12,0\n",
     "line 1, column 'ground_force': missing from the header"),
    ("time [s],height [m],pump_voltage [V],ground_force [N],drag_force [N]\n"
     "0,0.002,12,0,0\n0.01,0.002,twelve,0,0\n", "line 3, column 'pump_voltage': 'twelve' is "
     "not a number"),
    ("# rig 1\ntime [ms],height [mm],pump_voltage [V],ground_force [N],drag_force [N]\n"
     "0,2,12,0,0\n10,2,12,0,0\n10,2,12,0,0\n", "line 5, column 'time': 10.0 ms does not "
     "increase"),
    ("time [s],height [cm],pump_voltage [V],ground_force [N],drag_force [N]\n0,2,12,0,0\n",
     "line 1, column 'height': unknown unit 'cm'"),
]


class TestImport:
    @pytest.mark.parametrize(("text", "message"), BAD_LOGS,
                             ids=["missing", "not_a_number", "time", "unit"])
    def test_bad_log_is_one_line_exit_2_and_no_bag(self, tmp_path, text, message):
        log = tmp_path / "rig.csv"
        log.write_text(text)
        out = _run("import", str(log), "-o", str(tmp_path / "rig.mcap"))
        assert out.returncode == 2
        assert _one_line(out.stderr).startswith(f"import: {log}: {message}")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.csv"]

    def test_existing_bag_is_kept(self, tmp_path):
        log = tmp_path / "rig.csv"
        log.write_text(BAD_LOGS[1][0].replace("twelve", "12"))
        bag = tmp_path / "rig.mcap"
        bag.write_bytes(b"precious")
        out = _run("import", str(log), "-o", str(bag))
        assert out.returncode == 2 and "exists" in _one_line(out.stderr)
        assert bag.read_bytes() == b"precious"

    def test_shipped_example_imports_and_identifies(self, tmp_path):
        example = Path(get_package_share_directory("evie_bringup")) / "examples" / \
            "rig_log_example.csv"
        assert example.stat().st_size < 300_000
        summary, samples, ignored = import_rig_log(example, tmp_path / "example.mcap",
                                                   k_thrust=DEFAULT_K_THRUST)
        assert summary.complete and ignored == []
        assert {t.topic: t.messages for t in summary.topics} == {
            "/clock": 3001, "/evie/truth": 3001, "/evie/state": 3001, "/evie/pump_cmd": 3001}
        assert samples.notes["velocity"].startswith("derived from height: Savitzky-Golay")
        ident = identify(read_bag(tmp_path / "example.mcap"))
        q = ident.search.chosen.n_rbf  # the dictionary chosen by validation
        assert ident.exact_model.Al.shape == (4, 4) and ident.model.n_states == 4 + 3 * q + 1
        # The rig's own height and velocity feed validation (the bag's /evie/state).
        assert ident.source["validation"]["observer_fed"] == "measured"
        assert ident.exact_fit["observer/height"] > 95.0
        assert ident.dictionary_fit["observer/ground_force"] > 80.0
        # 30 s: the verdict asks for more
        assert ident.verdict[-1].startswith("verdict: record about 60 s more")


@pytest.mark.slow
def test_ten_short_experiments_identify_with_whole_records_held_out(tmp_path):
    """The many-short-records path of docs/identify.md: ten 6 s rig logs (the script), imported one
    by one, identified in one call: each log is its own record and whole logs are held
    out, so the short records are judged on all of their samples."""
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "scripts" / "make_push_release_logs.py"
    spec = importlib.util.spec_from_file_location("make_push_release_logs", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    logs = mod.write_logs(tmp_path / "drops", 10, 110)
    assert len(logs) == 10 and all(p.read_text().startswith("# Push-and-release") for p in logs)
    records = []
    for log in logs:
        import_rig_log(log, log.with_suffix(".mcap"), k_thrust=DEFAULT_K_THRUST)
        records += read_bag(log.with_suffix(".mcap"))
    ident = identify(records)
    src = ident.model.source
    assert len(ident.estimation) == 10
    assert src["validation"]["scheme"] == "5-fold leave-records-out"
    assert src["validation"]["observer_fed"] == "measured"
    assert src["samples"]["validation"] == src["samples"]["estimation"] == 6000
    # measured: Fg 97.3 %, Fd 75.8 % (0.14 N RMS) on held-out whole experiments
    assert ident.model.fit["observer/ground_force"] >= 95.0
    assert ident.model.fit["observer/drag_force"] >= 65.0
    assert ident.model.fit["observer_rms/drag_force"] < 0.2


@pytest.mark.parametrize(("module", "words"), [
    ("info", ["--json", "info_version", "recovered"]),
    ("export", ["--format", "parquet", "--accept-damaged", "--rig-log", "--start"]),
    ("rig_import", ["Savitzky-Golay", "--window", "pump_voltage", "--allow-missing", "mm"]),
])
def test_help_names_the_options(module, words, capsys):
    import importlib

    main = importlib.import_module(f"evie_bringup.bag_tools.{module}").main
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for word in words:
        assert word in text, word
