"""A run's trace as a Parquet file: the columns as float64, the scenario (ice patches included)
and the run's metrics and controller name as JSON in the schema's metadata, and the id of the
run it belongs to (a campaign's trace) under its own key, so that a trace under another run's
name is told apart from that run's (:func:`trace_run_id`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drifteval._io import atomic_write, json_safe
from drifteval.scenario.scenarios import Scenario

if TYPE_CHECKING:  # pandas is imported by the readers and writers of traces, not by a check
    import pandas as pd

TRACE_META_KEY = b"drifteval.scenario"
TRACE_EXTRA_KEY = b"drifteval.run"
TRACE_RUN_ID_KEY = b"drifteval.run_id"


def write_trace(
    path: str | Path,
    trace: pd.DataFrame,
    scenario: Scenario,
    *,
    metrics: dict[str, Any] | None = None,
    controller: str | None = None,
    run_id: str | None = None,
) -> Path:
    """Write ``trace`` as Parquet with the scenario (ice patches included) as JSON in the schema
    metadata, plus the run's metrics, controller name and ``run_id`` (a campaign's trace: the
    run it belongs to); atomic (temporary file + rename)."""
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
    if run_id is not None:
        meta[TRACE_RUN_ID_KEY] = run_id.encode()
    table = table.replace_schema_metadata(meta)
    # No dictionary pages: a float column rarely repeats enough for one, and trying costs about
    # as much as the rest of the write (the file is smaller without them, too).
    atomic_write(path, lambda f: pq.write_table(table, f, use_dictionary=False))
    return path


def read_trace(path: str | Path, *, run_id: str | None = None) -> tuple[pd.DataFrame, Scenario]:
    """Inverse of :func:`write_trace`: the trace and its scenario. The run's metrics and
    controller name (if stored) are in ``trace.attrs["metrics"]`` / ``["controller"]``, the run
    it names (:func:`trace_run_id`) in ``trace.attrs["run_id"]``. ``run_id``: the run the
    trace must belong to (a campaign's ``traces/<run_id>.parquet``); ValueError if it names
    another or none."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if TRACE_META_KEY not in meta:
        raise ValueError(f"{path} is not a drifteval trace (no scenario in its metadata)")
    named = _named_run(meta)
    if run_id is not None and named != run_id:
        raise ValueError(f"{path} is {_whose(named)}, not run {run_id}'s")
    scenario = Scenario.from_dict(json.loads(meta[TRACE_META_KEY]))
    frame = table.to_pandas()
    extra = json.loads(meta.get(TRACE_EXTRA_KEY, b"{}"))
    frame.attrs["metrics"] = extra.get("metrics", {})
    frame.attrs["controller"] = extra.get("controller")
    frame.attrs["run_id"] = named
    return frame, scenario


def trace_run_id(path: str | Path) -> str | None:
    """The run the trace file ``path`` belongs to, None if it names none (a trace of
    ``drifteval simulate``): its ``drifteval.run_id`` metadata or, in a campaign's trace
    written before traces had that key, the ``run_id`` of the row stored in its metadata (every
    campaign trace has carried its row). Reads the footer only, and finds the entry by its bytes
    (:func:`_footer_entry`; tens of microseconds, cheap enough for every launch and query); a
    footer written otherwise is parsed. OSError, ``pyarrow.ArrowException`` or ValueError (a
    file not framed as Parquet: the magic bytes at both ends, a footer that fits the file) for a
    file that does not read."""
    footer = _footer(Path(path))
    meta = {key: value for key in (TRACE_RUN_ID_KEY, TRACE_EXTRA_KEY)
            if (value := _footer_entry(footer, key)) is not None}
    if not meta:
        import pyarrow.parquet as pq

        meta = pq.read_metadata(path).metadata or {}
    return _named_run(meta)


def _footer_entry(footer: bytes, key: bytes) -> bytes | None:
    """The value of ``key`` in a Parquet footer's key-value metadata (None: not found), read as
    Parquet's Thrift compact encoding writes a KeyValue: field 1, a binary (header byte 0x18),
    the key's length as a varint and the key; field 2 (0x18), the value's length and the value.
    No other part of a trace's footer holds those bytes: JSON and base64 values hold no 0x18
    byte, and a column's name is no key with a dot."""
    marker = b"\x18" + _varint(len(key)) + key + b"\x18"
    at = footer.find(marker)
    if at < 0:
        return None
    pos, length, shift = at + len(marker), 0, 0
    while pos < len(footer):
        byte = footer[pos]
        pos += 1
        length |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            value = footer[pos:pos + length]
            return value if len(value) == length else None
    return None


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def _footer(path: Path) -> bytes:
    """The Thrift-encoded footer of a Parquet file (``PAR1 ... <footer> <length: 4 bytes>
    PAR1``); ValueError saying why for a file not framed so."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < 12:
            raise ValueError(f"{size} bytes, too short for Parquet")
        f.seek(0)
        head = f.read(4)
        f.seek(size - 8)
        tail = f.read(8)
        if head != b"PAR1" or tail[4:] != b"PAR1":
            raise ValueError("not a Parquet file (no magic bytes)")
        length = int.from_bytes(tail[:4], "little")
        if length > size - 12:
            raise ValueError("truncated (its footer does not fit)")
        f.seek(size - 8 - length)
        return f.read(length)


def _named_run(meta: dict[bytes, bytes]) -> str | None:
    if TRACE_RUN_ID_KEY in meta:
        return meta[TRACE_RUN_ID_KEY].decode("utf-8", errors="replace")
    try:
        metrics = json.loads(meta.get(TRACE_EXTRA_KEY, b"{}")).get("metrics") or {}
    except (ValueError, AttributeError):
        return None
    run_id = metrics.get("run_id") if isinstance(metrics, dict) else None
    return run_id if isinstance(run_id, str) else None


def _whose(run_id: str | None) -> str:
    return "a trace of no campaign run" if run_id is None else f"the trace of run {run_id}"
