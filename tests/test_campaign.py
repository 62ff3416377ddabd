"""Campaigns on real Dask: a LocalCluster of worker processes, a scheduler and workers started
here as processes (one killed mid-campaign), and a campaign process killed and resumed."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evie_bringup.campaigns.engine import run_campaign
from evie_bringup.campaigns.results import read_table
from evie_bringup.campaigns.runner import run_batch
from evie_bringup.campaigns.spec import load_campaign

SCENARIO = """
name: short
duration: 2.5
rate_hz: 100.0
mode: lockstep
seed: 1
sim: {net_weight: 0.315, initial_height: 0.003}
observer: {external_force_topic: /evie/truth}
setpoints: [{time: 0.0, height: 0.003}]
pushes: [{time: 1.0, force: -2.0, duration: 0.1}]
"""
CAMPAIGN = """
name: t
scenario: short.yaml
seed: 5
runs: {runs}
grid:
  sim.net_weight: [0.31, 0.33]
draws:
  pushes[0].force: {{uniform: [-4.0, 4.0]}}
  sim.sensor_height_noise: {{choice: [5.0e-5, 1.0e-4]}}
"""
CAMPAIGN_EXE = Path(sys.executable).parent / "dask"


def _campaign(tmp_path: Path, runs: int) -> Path:
    (tmp_path / "short.yaml").write_text(SCENARIO)
    path = tmp_path / "c.yaml"
    path.write_text(CAMPAIGN.format(runs=runs))
    return path


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "evie_bringup.campaigns.cli", *args,
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kwargs)


def _same_rows(a: list[dict], b: list[dict], tol: float = 0.0) -> None:
    """The same rows, to the last bit (``tol`` 0: the same path) or to ``tol`` (a batched
    run against the run alone: numpy's exp and sums may differ in the last bit)."""
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for key in ra:
            va, vb = ra[key], rb[key]
            if isinstance(va, float) and va != va:
                assert vb != vb, (ra.get("run"), key)
            elif isinstance(va, float) and tol:
                assert va == pytest.approx(vb, rel=tol, abs=tol), (ra.get("run"), key, va, vb)
            else:
                assert va == vb, (ra.get("run"), key, va, vb)


@pytest.mark.slow
def test_a_local_cluster_of_two_processes_gives_the_serial_table(tmp_path):
    spec = load_campaign(_campaign(tmp_path, runs=10))
    assert spec.n_runs == 20
    serial = run_batch(spec, range(20))
    assert sum(r["failed"] for r in serial) == 0
    run = run_campaign(spec, tmp_path / "out", workers=2, batch_size=3)
    assert (run.ran, run.failed, run.workers) == (20, 0, 2)
    from evie_bringup.campaigns.results import PartStore

    _same_rows(PartStore(tmp_path / "out").rows(), serial)
    # the same figures to the last bit: a run depends only on its index and the campaign
    assert {r["outcome"] for r in serial} <= {"ok", "contact", "escape"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scheduler(port: int, env: dict) -> subprocess.Popen:
    return subprocess.Popen([str(CAMPAIGN_EXE), "scheduler", "--host", "127.0.0.1", "--port",
                             str(port), "--no-dashboard"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _workers(address: str, n: int, env: dict) -> list[subprocess.Popen]:
    workers = [subprocess.Popen([str(CAMPAIGN_EXE), "worker", address, "--nthreads", "1",
                                 "--no-nanny", "--no-dashboard"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
               for _ in range(n)]
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.wait_for_workers(n, timeout=60)
    return workers


def _wait_for_parts(out: Path, n: int, campaign: subprocess.Popen) -> None:
    """Until ``n`` parts are on disk (bounded: 120 s), the campaign still running."""
    deadline = time.monotonic() + 120
    while len(list((out / "parts").glob("part-*.parquet"))) < n:
        assert campaign.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)


def _parts(out: Path) -> dict[str, int]:
    """The parts on disk, by name, with their modification times [ns]."""
    return {p.name: p.stat().st_mtime_ns for p in (out / "parts").glob("part-*.parquet")}


def _resumed(resumed: subprocess.Popen, out: Path, kept: dict[str, int], runs: int,
             ran: int) -> list[dict]:
    """Check a ``--resume`` run: it ran ``ran`` runs, left the ``kept`` parts untouched and
    wrote a table of ``runs`` rows, each run once; the rows."""
    stdout, stderr = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, stderr
    assert f"{ran} runs this call" in stdout
    for name, mtime in kept.items():  # the finished batches were kept, not run again
        assert (out / "parts" / name).stat().st_mtime_ns == mtime
    rows = read_table(out / "runs.parquet")
    assert [r["run"] for r in rows] == list(range(runs))  # each exactly once
    return rows


@pytest.mark.slow
def test_a_cluster_started_here_loses_a_worker_and_every_run_is_in_the_table_once(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    procs = [_scheduler(port, env)]
    try:
        workers = _workers(address, 2, env)
        procs += workers
        path = _campaign(tmp_path, runs=15)
        out = tmp_path / "out"
        campaign = _cli(str(path), "-o", str(out), "--scheduler", address,
                        "--batch-size", "1", "--keep-bags", "none")
        _wait_for_parts(out, 4, campaign)
        workers[0].kill()  # mid-campaign: its running task goes to the other worker
        stdout, stderr = campaign.communicate(timeout=300)
        assert campaign.returncode == 0, stderr
        rows = read_table(out / "runs.parquet")
        assert [r["run"] for r in rows] == list(range(30))  # each once, none lost
        assert sum(r["failed"] for r in rows) == 0
        assert "30 runs" in stdout
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)


@pytest.mark.slow
def test_a_campaign_killed_with_sigkill_resumes_without_losing_or_repeating_a_run(tmp_path):
    path = _campaign(tmp_path, runs=20)
    out = tmp_path / "out"
    first = _cli(str(path), "-o", str(out), "--workers", "1", "--batch-size", "2",
                 "--keep-bags", "none", start_new_session=True)
    _wait_for_parts(out, 3, first)
    os.killpg(first.pid, signal.SIGKILL)  # the campaign and its cluster's processes
    first.wait(timeout=30)
    kept = _parts(out)
    assert 3 <= len(kept) < 20 and not (out / "runs.parquet").exists()
    again = _cli(str(path), "-o", str(out))
    assert again.wait(timeout=60) == 1  # without --resume: refused, nothing touched
    assert "--resume" in again.stderr.read()
    resumed = _cli(str(path), "-o", str(out), "--workers", "1", "--resume",
                   "--keep-bags", "none")
    rows = _resumed(resumed, out, kept, 40, 40 - 2 * len(kept))
    serial = run_batch(load_campaign(path), [0, 17, 39])
    _same_rows([rows[0], rows[17], rows[39]], serial)


def test_bad_input_is_one_line_and_writes_nothing(tmp_path):
    path = _campaign(tmp_path, runs=2)
    bad = tmp_path / "bad.yaml"
    bad.write_text(path.read_text().replace("sim.net_weight", "sim.net_wieght"))
    out = tmp_path / "out"
    p = _cli(str(bad), "-o", str(out))
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1 and err.strip().count("\n") == 0
    assert "sim.net_wieght: not a parameter of the sim node" in err and not out.exists()
    p = _cli(str(path), "-o", str(out), "--scheduler", f"tcp://127.0.0.1:{_free_port()}")
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1 and "cannot be reached" in err and not out.exists()
    assert err.strip().count("\n") == 0, err


@pytest.mark.slow
def test_the_outputs_of_a_campaign(tmp_path):
    path = _campaign(tmp_path, runs=3)
    out = tmp_path / "out"
    p = _cli(str(path), "-o", str(out), "--workers", "2")
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    import pyarrow.parquet as pq

    table = pq.read_table(out / "runs.parquet")
    assert table.num_rows == 6
    assert table.schema.field("height_error_rms").metadata[b"unit"] == b"m"
    assert table.schema.field("sim.net_weight").metadata[b"unit"] == b"N"
    assert json.loads(table.schema.metadata[b"varied"]) == [
        "sim.net_weight", "pushes[0].force", "sim.sensor_height_noise"]
    summary = (out / "summary.md").read_text()
    assert "## Worst runs" in summary and "ros2 run evie_bringup simulate" in summary
    assert len(list((out / "plots").glob("*.png"))) == 4  # three keys and a heat map
    rows = read_table(out / "runs.parquet")
    failed = [r["run"] for r in rows if r["outcome"] != "ok"]
    assert sorted(int(b.stem.split("-")[1]) for b in (out / "bags").glob("*.mcap")) == failed
    # a worst run's scenario file replays it: the same figures from the file alone
    from evie_bringup.analysis.metrics import METRIC_UNITS
    from evie_bringup.campaigns.runner import scenario_metrics
    from evie_bringup.runners.scenario import load_scenario

    worst = sorted((out / "scenarios").glob("run-*.yaml"))[-1]
    row = rows[int(worst.stem.split("-")[1])]
    _same_rows([scenario_metrics(load_scenario(worst))],
               [{k: row[k] for k in METRIC_UNITS}], tol=1e-9 if row["path"] == "batch" else 0)


@pytest.mark.slow
def test_a_scheduler_killed_mid_campaign_stops_it_in_one_line_and_a_new_one_resumes_it(
        tmp_path):
    """SIGKILL of the Dask scheduler: the campaign says so in one line and exits 1 with its
    finished parts whole; --resume on a new scheduler (new workers) runs only the rest."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    path = _campaign(tmp_path, runs=15)
    out = tmp_path / "out"
    procs: list[subprocess.Popen] = []
    try:
        port = _free_port()
        address = f"tcp://127.0.0.1:{port}"
        scheduler = _scheduler(port, env)
        procs.append(scheduler)
        procs += _workers(address, 1, env)
        campaign = _cli(str(path), "-o", str(out), "--scheduler", address,
                        "--batch-size", "1", "--keep-bags", "none")
        _wait_for_parts(out, 3, campaign)
        scheduler.kill()
        stdout, stderr = campaign.communicate(timeout=120)
        assert campaign.returncode == 1, stderr
        lines = stderr.strip().splitlines()
        assert len(lines) == 1, stderr
        assert lines[0].startswith(f"campaign: lost the scheduler {address}")
        assert "--resume" in lines[0] and "Traceback" not in stderr
        assert not (out / "runs.parquet").exists()
        kept = _parts(out)
        assert 3 <= len(kept) < 30
        from evie_bringup.campaigns.results import PartStore

        before = PartStore(out).rows()  # every part reads back whole
        assert len(before) == len(kept) and len({r["run"] for r in before}) == len(kept)
        for p in procs:
            p.kill()
            p.wait(timeout=30)
        procs.clear()

        port = _free_port()
        address = f"tcp://127.0.0.1:{port}"
        procs.append(_scheduler(port, env))
        procs += _workers(address, 1, env)
        resumed = _cli(str(path), "-o", str(out), "--scheduler", address, "--resume",
                       "--keep-bags", "none")
        rows = _resumed(resumed, out, kept, 30, 30 - len(kept))
        assert sum(r["failed"] for r in rows) == 0
        first = min(r["run"] for r in before)
        _same_rows([rows[first]], run_batch(load_campaign(path), [first]))
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)
