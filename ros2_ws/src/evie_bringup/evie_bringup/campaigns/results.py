"""A campaign's results on disk: one Parquet part per finished batch, the table, the summary.

``DIR/parts/part-FIRST.parquet`` holds the rows of the batch whose first run is ``FIRST``,
written under a temporary name and renamed, so a part is whole or absent: a campaign killed
at any point (SIGKILL included) resumes from the parts there are, and a run is never in two
(a batch is written once, by the client, whichever worker finished it). ``runs.parquet`` is
the parts' rows sorted by run, each column with its ``unit`` in its field metadata and the
campaign in the schema's.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from evie_bringup.analysis.metrics import METRIC_UNITS
from evie_bringup.campaigns.spec import CampaignSpec

__all__ = ["PartStore", "write_table", "read_table"]

_FIXED_UNITS = {"run": "", "seed": "", "outcome": "", "failed": "", "error": "", "path": ""}


class PartStore:
    """The ``parts/`` folder of a campaign's output directory."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory) / "parts"

    def create(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)

    def done(self) -> set[int]:
        """Run indices whose rows are on disk."""
        import pyarrow.parquet as pq

        runs: set[int] = set()
        for path in sorted(self.directory.glob("part-*.parquet")):
            runs.update(pq.read_table(path, columns=["run"]).column("run").to_pylist())
        return runs

    def write(self, rows: Sequence[dict[str, Any]]) -> Path:
        """Write one batch's rows (atomically); returns the part's path."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = self.directory / f"part-{rows[0]['run']:07d}.parquet"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        pq.write_table(pa.Table.from_pylist(list(rows)), tmp)
        os.replace(tmp, path)
        return path

    def rows(self) -> list[dict[str, Any]]:
        """Every row on disk, sorted by run."""
        import pyarrow.parquet as pq

        out: list[dict[str, Any]] = []
        for path in sorted(self.directory.glob("part-*.parquet")):
            out.extend(pq.read_table(path).to_pylist())
        return sorted(out, key=lambda r: r["run"])


def _units(spec: CampaignSpec) -> dict[str, str]:
    units = dict(_FIXED_UNITS)
    for key in spec.varied:
        units[key] = _key_unit(spec, key)
    units.update(METRIC_UNITS)
    return units


def _key_unit(spec: CampaignSpec, key: str) -> str:
    """A varied key's unit: a node parameter's from its description (``[N] ...``)."""
    if "." in key and "[" not in key.split(".")[0]:
        from evie_bringup.runners.scenario import node_table

        node, name = key.split(".", 1)
        desc = node_table(node)[name].description
        return desc[1:desc.index("]")] if desc.startswith("[") else ""
    field = key.rsplit(".", 1)[-1]
    return {"force": "N", "time": "s", "duration": "s", "height": "m", "delta": "N",
            "voltage": "V", "rate_hz": "Hz"}.get(field, "")


def write_table(spec: CampaignSpec, rows: Iterable[dict[str, Any]], path: Path) -> Path:
    """``rows`` as ``path`` (Parquet, atomically): units in the column metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = list(rows)
    units = _units(spec)
    table = pa.Table.from_pylist(rows)
    fields = [f.with_metadata({"unit": units.get(f.name, "")}) for f in table.schema]
    meta = {"campaign": spec.name, "campaign_file": str(spec.path), "seed": str(spec.seed),
            "runs": str(spec.n_runs), "varied": json.dumps(spec.varied)}
    table = table.cast(pa.schema(fields, metadata=meta))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``runs.parquet``."""
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def finite(values: Iterable[Any]) -> list[float]:
    """The finite numbers among ``values``."""
    return [float(v) for v in values if v is not None and isinstance(v, int | float)
            and math.isfinite(v)]
