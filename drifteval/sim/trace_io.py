"""A run's trace as a Parquet file: the columns as float64, the scenario (ice patches included)
and the run's metrics and controller name as JSON in the schema's metadata."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd

from drifteval._io import atomic_write, json_safe
from drifteval.scenario.scenarios import Scenario

TRACE_META_KEY = b"drifteval.scenario"
TRACE_EXTRA_KEY = b"drifteval.run"


def write_trace(
    path: str | Path,
    trace: pd.DataFrame,
    scenario: Scenario,
    *,
    metrics: dict[str, Any] | None = None,
    controller: str | None = None,
) -> Path:
    """Write ``trace`` as Parquet with the scenario (ice patches included) as JSON in the schema
    metadata, plus the run's metrics and controller name; atomic (temporary file + rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # From the columns' arrays, not pa.Table.from_pandas (which costs about twice as much; the
    # index was never kept, and every column is float64, so read_trace gets the same frame back).
    table = pa.table({name: trace[name].to_numpy() for name in trace.columns})
    extra = {"controller": controller, "metrics": json_safe(metrics or {})}
    meta = {
        TRACE_META_KEY: json.dumps(scenario.to_dict()).encode(),
        TRACE_EXTRA_KEY: json.dumps(extra).encode(),
    }
    table = table.replace_schema_metadata(meta)
    # No dictionary pages: a float column rarely repeats enough for one, and trying costs about
    # as much as the rest of the write (the file is smaller without them, too).
    atomic_write(path, lambda f: pq.write_table(table, f, use_dictionary=False))
    return path


def read_trace(path: str | Path) -> tuple[pd.DataFrame, Scenario]:
    """Inverse of :func:`write_trace`: the trace and its scenario. The run's metrics and
    controller name (if stored) are in ``trace.attrs["metrics"]`` / ``["controller"]``."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if TRACE_META_KEY not in meta:
        raise ValueError(f"{path} is not a drifteval trace (no scenario in its metadata)")
    scenario = Scenario.from_dict(json.loads(meta[TRACE_META_KEY]))
    frame = table.to_pandas()
    extra = json.loads(meta.get(TRACE_EXTRA_KEY, b"{}"))
    frame.attrs["metrics"] = extra.get("metrics", {})
    frame.attrs["controller"] = extra.get("controller")
    return frame, scenario
