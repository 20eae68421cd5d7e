"""The rows of a campaign folder: their schema, and the reading and checking of the files that
hold them (:mod:`drifteval.campaign.store` keeps the folder; this module knows no folder).

- The harness's columns and their fixed types (:func:`run_schema`, :func:`fixed_type`,
  :data:`REQUIRED_COLUMNS`, what a run file must have to count), and the campaign's declared
  schema (:class:`CampaignSchema`): every other column with the type of the first stored row
  that has it; two types fit when the readers' permissive concatenation merges them
  (:func:`_promotable`, :func:`concat_rows`).
- A run's row as a table of that schema (:func:`run_row_table`), and the row stored instead when a
  column would not fit (:func:`refused_row`).
- The checks of a run file and a compacted part (:func:`check_run_file`,
  :func:`check_part_file`; a trace's are :func:`drifteval.sim.trace_io.trace_run_id`'s), the
  readers of their tables, and the live row of each run among the tables read
  (:func:`live_rows`).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from drifteval.campaign.provenance import PACKAGES
from drifteval.sim.metrics import METRIC_COLUMNS
from drifteval.sim.status import RunStatus

_CONFIG = [
    ("run_id", pa.string()), ("campaign", pa.string()), ("scenario", pa.string()),
    ("arm", pa.string()), ("controller", pa.string()), ("v_ref_mps", pa.float64()),
    ("ice_set", pa.int64()), ("seed", pa.int64()),
]
_BOOL_METRICS = {"departed", "aborted", "collided"}
_STATUS = [("status", pa.string()), ("error", pa.string()), ("message", pa.string())]
_PROVENANCE = [
    ("drifteval_version", pa.string()), ("spec_hash", pa.string()), ("git_commit", pa.string()),
    ("source_hash", pa.string()), ("python_version", pa.string()),
    *((f"{name}_version", pa.string()) for name in PACKAGES),
    ("host", pa.string()), ("worker_pid", pa.int64()), ("worker_core", pa.int64()),
    ("worker_core_shared", pa.bool_()), ("started_at", pa.timestamp("us", tz="UTC")),
    # the run's share of its call's wall time, and the call: how many runs it simulated
    # together, and the first one's run id (drifteval.campaign.runner.batch_columns)
    ("wall_time_s", pa.float64()), ("batch_size", pa.int64()), ("batch_id", pa.string()),
]


def metric_fields() -> list[tuple[str, pa.DataType]]:
    """The metric columns of ``drifteval simulate`` (status and wall time are placed apart)."""
    return [(name, pa.bool_() if name in _BOOL_METRICS else pa.float64())
            for name in METRIC_COLUMNS if name not in ("status", "wall_time_s")]


# What a run file must have to count (provenance columns grew over time and may be missing, as
# the failure margins, which rows stored before them lack: they read as null).
REQUIRED_COLUMNS = tuple(name for name, _ in _CONFIG + metric_fields() + _STATUS
                         if name != "arm" and not name.startswith("margin_"))


def run_schema(n_patches: int, extra: dict[str, Any] | None = None) -> pa.Schema:
    """Schema of a run row: configuration, ``patch<j>_{axle,start_m,length_m,mu}``, metrics,
    status, provenance, then the other keys of the row (the controller's own summary keys, the
    arm and vehicle columns; ``extra``, sorted by name)."""
    fields = list(_CONFIG)
    for j in range(n_patches):
        fields += [(f"patch{j}_axle", pa.string()), (f"patch{j}_start_m", pa.float64()),
                   (f"patch{j}_length_m", pa.float64()), (f"patch{j}_mu", pa.float64())]
    fields += metric_fields() + _STATUS + _PROVENANCE
    known = {name for name, _ in fields}
    for name in sorted(extra or {}):
        if name not in known:
            fields.append((name, _extra_type(extra[name])))
    return pa.schema(fields)


def _extra_type(value: Any) -> pa.DataType:
    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, (int, float)):
        return pa.float64()
    return pa.string()


_FIXED_TYPES = {name: run_schema(0).field(name).type for name in run_schema(0).names}
_PATCH_TYPES = {"axle": pa.string(), "start_m": pa.float64(), "length_m": pa.float64(),
                "mu": pa.float64()}
_PATCH_COLUMN = re.compile(r"patch[0-9]+_(axle|start_m|length_m|mu)")


def fixed_type(name: str) -> pa.DataType | None:
    """The type the harness fixes for the column ``name`` (None: fixed by the first row)."""
    if name in _FIXED_TYPES:
        return _FIXED_TYPES[name]
    match = _PATCH_COLUMN.fullmatch(name)
    return _PATCH_TYPES[match.group(1)] if match else None


def _promotable(a: pa.DataType, b: pa.DataType) -> bool:
    """Whether columns of types ``a`` and ``b`` read as one (a null column, integers beside
    floats, timestamps of two units: what the readers' permissive concatenation merges)."""
    if pa.types.is_null(a) or pa.types.is_null(b):
        return True
    try:
        pa.unify_schemas([pa.schema([("c", a)]), pa.schema([("c", b)])],
                         promote_options="permissive")
    except (pa.ArrowTypeError, pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return False
    return True


class CampaignSchema:
    """The campaign's declared row schema: the harness's columns of :func:`run_schema` with
    their fixed types, and every other column (the controllers' ``<namespace>_*`` columns, the
    car's, the loop's...) with the type of the first stored row that has it. A row or a file
    that does not fit it would wedge every reader of the folder (a column cannot be a string in
    one file and a number in another), so it is refused before it is written and set aside when
    found (:meth:`drifteval.campaign.store.CampaignStore.scan`)."""

    def __init__(self) -> None:
        self.types: dict[str, pa.DataType] = {}
        self.origin: dict[str, str] = {}  # column -> the run or file that fixed its type
        self._fitting: list[pa.Schema] = []  # schemas added (rows of one arm share one)

    def misfit(self, schema: pa.Schema) -> tuple[str, str] | None:
        """``(column, why)`` for the first column of ``schema`` that does not fit, or None."""
        if any(schema.equals(known) for known in self._fitting):  # a C++ compare, not a loop
            return None
        for f in schema:
            want = fixed_type(f.name)
            origin = "the harness"
            if want is None:
                want = self.types.get(f.name)
                origin = self.origin.get(f.name, "")
            if want is None or f.type == want or _promotable(f.type, want):
                continue
            return f.name, f"column {f.name!r} is {f.type}, the campaign's is {want} (fixed " \
                           f"by {origin})"
        return None

    def add(self, schema: pa.Schema, origin: str) -> None:
        """Declare the columns of ``schema`` not declared yet (check :meth:`misfit` first)."""
        if any(schema.equals(known) for known in self._fitting):
            return
        if len(self._fitting) < 64:
            self._fitting.append(schema)
        for f in schema:
            if fixed_type(f.name) is None and f.name not in self.types and \
                    not pa.types.is_null(f.type):
                self.types[f.name] = f.type
                self.origin[f.name] = origin


# -- rows and files --------------------------------------------------------------------------------


def run_row_table(row: dict[str, Any], run_spec) -> pa.Table:
    """One run's row as a one-row table of :func:`run_schema` for its patches, with the
    columns of the row's other keys."""
    n_patches = len(run_spec.patches)
    base = set(run_schema(n_patches).names)
    schema = run_schema(n_patches, {k: v for k, v in row.items() if k not in base})
    return pa.Table.from_pylist([{name: row.get(name) for name in schema.names}], schema=schema)


def check_run_file(path: Path, *, full: bool = False,
                   schema: CampaignSchema | None = None) -> str | None:
    """Why the run file ``path`` does not count (None: it does): it does not read, lacks a
    :data:`REQUIRED_COLUMNS` column, holds another run than its name says or (``schema``, which
    a good file then extends) does not fit the campaign's :class:`CampaignSchema`."""
    try:
        f = pq.ParquetFile(path)
        missing = _missing_columns(f)
        if missing:
            return missing
        if f.metadata.num_rows != 1:
            return f"{f.metadata.num_rows} rows, not 1"
        ids = (f.read(use_threads=False) if full else f.read(columns=["run_id"],
                                                              use_threads=False))["run_id"]
        if ids[0].as_py() != path.stem:
            return f"holds run {ids[0].as_py()!r}"
        return _fits(f.schema_arrow, schema, f"run {path.stem}")
    except FileNotFoundError:
        return None if not path.exists() else "vanished"
    except (OSError, pa.ArrowException, ValueError, IndexError) as err:
        return error_reason(err)


def check_part_file(path: Path, *, schema: CampaignSchema | None = None) -> str | None:
    """Why the compacted part ``path`` does not count (None: it does); ``schema`` as for
    :func:`check_run_file`."""
    try:
        f = pq.ParquetFile(path)
        missing = _missing_columns(f)
        if missing:
            return missing
        f.read(columns=["run_id", "status"], use_threads=False)
        return _fits(f.schema_arrow, schema, path.name)
    except FileNotFoundError:
        return None if not path.exists() else "vanished"
    except (OSError, pa.ArrowException, ValueError) as err:
        return error_reason(err)


def _fits(file_schema: pa.Schema, schema: CampaignSchema | None, origin: str) -> str | None:
    if schema is None:
        return None
    misfit = schema.misfit(file_schema)
    if misfit is not None:
        return f"does not fit the campaign's columns: {misfit[1]}"
    schema.add(file_schema, origin)
    return None


def refused_row(row: dict[str, Any], column: str, why: str) -> dict[str, Any]:
    """``row`` as an ``error`` without ``column``, whose type does not fit the campaign's."""
    row = {k: v for k, v in row.items() if k != column}
    message = (f"controller {row.get('controller')!r} of arm {row.get('arm')!r}: {why}; a "
               f"reported key keeps its type from run to run, so the run's {column!r} was "
               f"not stored")
    row.update(status=RunStatus.ERROR.value, error=message, message=message)
    return row


def _missing_columns(f: pq.ParquetFile) -> str | None:
    """Which :data:`REQUIRED_COLUMNS` the file lacks, as a reason (None: it has them all)."""
    names = set(f.schema_arrow.names)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if not missing:
        return None
    return f"no column {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}"


def error_reason(err: BaseException) -> str:
    """``err`` as a damaged file's reason: one line of at most 160 characters."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def load_run_file(path: Path) -> tuple[pa.Table | None, str | None]:
    """(table, None) for a good run file, (None, why) for a damaged one (read once, fully)."""
    try:
        table = pq.ParquetFile(path).read(use_threads=False)
    except FileNotFoundError:
        return None, "vanished"
    except (OSError, pa.ArrowException, ValueError) as err:
        return None, error_reason(err)
    names = set(table.column_names)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        return None, f"no column {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}"
    if table.num_rows != 1:
        return None, f"{table.num_rows} rows, not 1"
    if table["run_id"][0].as_py() != path.stem:
        return None, f"holds run {table['run_id'][0].as_py()!r}"
    return table, None


def read_loose_file(path: Path, columns: list[str] | None = None
                    ) -> tuple[pa.Table, pa.Schema] | None:
    """A loose run file's table (all columns, or those of ``columns`` it has) and the file's
    schema; None if it is damaged or gone. With ``columns`` only they are read (the checks of
    :func:`load_run_file` on the footer and the run id): an adaptive campaign reads a few
    columns of every round's runs."""
    if columns is None:
        table = load_run_file(path)[0]
        return None if table is None else (table, table.schema)
    try:
        with pq.ParquetFile(path) as f:
            schema = f.schema_arrow
            names = set(schema.names)
            if any(c not in names for c in REQUIRED_COLUMNS) or f.metadata.num_rows != 1:
                return None
            table = f.read(columns=[c for c in columns if c in names], use_threads=False)
    except (OSError, pa.ArrowException, ValueError):
        return None
    if "run_id" not in table.column_names or table["run_id"][0].as_py() != path.stem:
        return None
    return table, schema


def read_parquet_columns(path: Path, columns: list[str] | None) -> pa.Table:
    """``columns`` of one Parquet file (those it has; None: all). Read as one file, not through
    ``pq.read_table``'s datasets, which import pandas: ``status`` reads rows without it."""
    with pq.ParquetFile(path) as f:
        if columns is None:
            return f.read()
        names = set(f.schema_arrow.names)
        return f.read(columns=[c for c in columns if c in names])


def read_part_ids(part: Path) -> list[str]:
    """The run ids of a part ([] if it is damaged or gone)."""
    table = read_part(part, ["run_id"])
    return [] if table is None else table["run_id"].to_pylist()


def read_part(part: Path, columns: list[str] | None) -> pa.Table | None:
    """A part's table (``columns`` of them that exist), None if it is damaged or gone."""
    try:
        return read_parquet_columns(part, columns)
    except (OSError, pa.ArrowException, ValueError):
        return None


def concat_rows(tables: list[pa.Table]) -> pa.Table:
    """``tables`` as one, their types promoted where they differ (a column a file lacks)."""
    return tables[0] if len(tables) == 1 else pa.concat_tables(tables, promote_options="permissive")


def live_rows(table: pa.Table) -> pa.Table:
    """One row per run id, the last one in ``table`` (later files shadow earlier ones), sorted
    by run id."""
    import numpy as np

    ids = np.asarray(table["run_id"].to_pylist(), dtype=object)
    if ids.size == 0:
        return table
    reversed_ids = ids[::-1]
    _, first = np.unique(reversed_ids.astype(str), return_index=True)  # sorted by id
    keep = ids.size - 1 - first
    if keep.size == ids.size and np.all(np.diff(keep) > 0):
        return table
    # the indices as Arrow's own buffer: pa.array's type inference imports pandas
    keep = np.ascontiguousarray(keep, dtype=np.int64)
    return table.take(pa.Array.from_buffers(pa.int64(), len(keep), [None, pa.py_buffer(keep)]))
