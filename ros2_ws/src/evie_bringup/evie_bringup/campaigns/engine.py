"""Running a campaign on Dask: batches of runs as tasks, results streamed to disk.

By default a ``LocalCluster`` of worker processes (one thread each: the cores are
single-threaded numpy) on this machine; with ``scheduler`` an existing cluster
(``tcp://HOST:8786``), whose workers need this workspace installed and sourced. The client
submits one task per batch of runs (:func:`evie_bringup.campaigns.runner.run_batch`), writes
each batch's rows as a part the moment it comes back (:class:`.results.PartStore`), and shows
runs done, failed and the rate. A worker that dies takes its tasks with it and the scheduler
runs them again elsewhere; a batch's part is written once, by the client, so no run is lost
or counted twice. A scheduler that dies (SIGKILL, its host lost) cancels every task: the
campaign then stops with one line (:class:`SchedulerLostError`), its finished parts whole, and
resuming (``resume=True``) on any scheduler runs only the runs without a part.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evie_bringup.campaigns.results import PartStore
from evie_bringup.campaigns.runner import run_batch, run_one
from evie_bringup.campaigns.spec import CampaignError, CampaignSpec

__all__ = ["CampaignRun", "SchedulerLostError", "batches", "fingerprint", "run_campaign",
           "connect"]

#: How long to wait for an existing scheduler [s].
CONNECT_TIMEOUT = 10.0
#: How long closing the client may take once its scheduler is gone [s].
CLOSE_TIMEOUT = 5.0


class SchedulerLostError(CampaignError):
    """The scheduler went away mid-campaign; the parts written so far are whole."""


@dataclass
class CampaignRun:
    """What one call of :func:`run_campaign` did."""

    total: int           # runs in the campaign
    ran: int             # runs this call (the others were on disk already)
    failed: int          # runs (of this call) whose row has an error
    wall_time: float     # [s] of the runs, after the warm-up
    workers: int         # workers the cluster had
    warmup: float = 0.0  # [s] each worker's first run: imports, the model files

    @property
    def rate(self) -> float:
        """Runs per wall second of this call."""
        return self.ran / self.wall_time if self.wall_time > 0 else math.nan


def fingerprint(spec: CampaignSpec) -> dict[str, Any]:
    """What identifies a campaign's results: its files' contents, seed and size."""
    digest = hashlib.sha256()
    for path in (spec.path, spec.base_path):
        digest.update(Path(path).read_bytes())
    return {"name": spec.name, "file": str(Path(spec.path).resolve()), "seed": spec.seed,
            "runs": spec.n_runs, "sha256": digest.hexdigest()}


def batches(indices: Sequence[int], size: int) -> list[list[int]]:
    """``indices`` in consecutive batches of at most ``size``."""
    return [list(indices[i:i + size]) for i in range(0, len(indices), size)]


def _prepare(spec: CampaignSpec, out: Path, resume: bool) -> PartStore:
    """The output directory: new, or (resume) holding this campaign's parts."""
    store = PartStore(out)
    marker = out / "campaign.json"
    mine = fingerprint(spec)
    if marker.exists():
        if not resume:
            raise CampaignError(f"{out} already holds a campaign: --resume to go on with it, "
                                f"or another -o")
        theirs = json.loads(marker.read_text())
        if theirs != mine:
            raise CampaignError(f"{out} holds another campaign ({theirs.get('name')}, "
                                f"{theirs.get('runs')} runs, different files or seed)")
    elif out.exists() and any(out.iterdir()):
        raise CampaignError(f"{out} exists and is not a campaign's output: choose another -o")
    out.mkdir(parents=True, exist_ok=True)
    store.create()
    tmp = marker.with_name(".campaign.json.tmp")
    tmp.write_text(json.dumps(mine, indent=1) + "\n")
    os.replace(tmp, marker)
    return store


def connect(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    """A Dask client and the cluster it started (None for an existing ``scheduler``).

    Raises
    ------
    CampaignError
        The scheduler cannot be reached within CONNECT_TIMEOUT.
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # (inherited by local workers)
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT), None
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"scheduler {scheduler} cannot be reached: "
                                f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                                ) from None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _batch_size(pending: int, workers: int, size: int | None) -> int:
    """``size``, or about eight batches a worker (progress and balance) of at most 25 runs."""
    if size:
        return size
    return max(1, min(25, math.ceil(pending / max(1, 8 * workers))))


def run_campaign(spec: CampaignSpec, out: Path, *, scheduler: str | None = None,
                 workers: int | None = None, batch_size: int | None = None,
                 resume: bool = False,
                 progress: Callable[[int, int, int, float], None] | None = None
                 ) -> CampaignRun:
    """Run every run of ``spec`` without a part in ``out`` on Dask; write their parts.

    ``progress(done, total, failed, rate)`` is called as batches come back.

    Raises
    ------
    CampaignError
        ``out`` holds something else, or the scheduler cannot be reached (then nothing is
        written).
    SchedulerLostError
        The scheduler was lost mid-campaign (Dask cancels every task with
        ``scheduler-connection-lost``): the parts written so far stay.
    KeyboardInterrupt
        Ctrl-C: the parts written so far stay; the client and cluster are closed.
    """
    client, cluster = connect(scheduler, workers)
    ran = 0
    try:
        store = _prepare(spec, Path(out), resume)
        done = store.done()
        pending = [i for i in range(spec.n_runs) if i not in done]
        n_workers = max(1, len(client.scheduler_info().get("workers", {})) or (workers or 1))
        size = _batch_size(len(pending), n_workers, batch_size)
        failed = 0
        warm = time.monotonic()
        if pending:  # every worker imports the cores and reads the models once, untimed
            client.run(run_one, spec, pending[0])
        start = time.monotonic()
        if pending:
            from distributed import as_completed

            spec_future = client.scatter(spec, broadcast=True)
            futures = [client.submit(run_batch, spec_future, b, pure=False)
                       for b in batches(pending, size)]
            for future in as_completed(futures):
                rows = future.result()
                store.write(rows)
                ran += len(rows)
                failed += sum(bool(r["failed"]) for r in rows)
                if progress is not None:
                    elapsed = time.monotonic() - start
                    progress(len(done) + ran, spec.n_runs, failed, ran / max(elapsed, 1e-9))
                future.release()
        return CampaignRun(total=spec.n_runs, ran=ran, failed=failed,
                           wall_time=time.monotonic() - start, workers=n_workers,
                           warmup=start - warm)
    except (CancelledError, OSError) as exc:
        if client.status == "running":  # a task's own error, the scheduler still there
            raise
        # Dask cancels every future when the scheduler connection drops (the client then
        # keeps trying to reconnect, logging each failure): stop here instead, with the
        # parts on disk.
        logging.getLogger("distributed.client").setLevel(logging.CRITICAL)
        where = scheduler or "of the local cluster"
        raise SchedulerLostError(
            f"lost the scheduler {where} after {ran} runs of this call "
            f"({getattr(exc, 'reason', None) or type(exc).__name__}); the finished batches "
            f"are in {Path(out) / 'parts'}: go on with --resume on a running scheduler"
        ) from None
    finally:
        client.close(timeout=CLOSE_TIMEOUT)
        if cluster is not None:
            cluster.close()
