"""``drifteval query``: read-only DuckDB SQL over one campaign folder.

The views: ``runs`` (the live row of every run, :meth:`CampaignStore.read_rows`; files that are
damaged or do not fit the campaign's columns are left out) and, if traces were stored and the
query names it, ``traces`` (every row of every trace file framed as Parquet, with its
``run_id``). A query can read these and any
file inside the campaign folder, and nothing else; it writes nothing. Three locks, each tested
on its own (tests/test_faults.py):

1. a statement check: every statement of ``sql`` must be a ``SELECT`` (so no ``COPY``,
   ``ATTACH``, ``CREATE``, ``INSTALL``, ``LOAD``, ``SET``, ``PRAGMA``, ``EXPORT``, ``CALL``...);
2. DuckDB's own sandbox once the views exist: ``allowed_directories`` = the campaign folder,
   ``enable_external_access = false`` (no file outside it, no extension installs or loads, no
   network), no automatic extension install or load, no spilling to a temporary folder;
3. ``lock_configuration = true``: a query cannot turn any of that back on.

A refused query raises :class:`QueryRefused` (one line); SQL errors are ``duckdb.Error``.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from drifteval.campaign.store import CampaignStore


class QueryRefused(ValueError):
    """A statement other than a read."""


def _statement_kinds(con, sql: str) -> list[str]:
    import duckdb

    kinds = []
    for statement in con.extract_statements(sql):
        kind = statement.type
        if kind != duckdb.StatementType.SELECT:
            kinds.append(kind.name)
    return kinds


def _good_traces(store: CampaignStore, files: list[Path], warn) -> list[Path]:
    """Those of the trace ``files`` framed as Parquet; one ``warn`` line for those left out."""
    bad = {path for path, _ in store.damaged_traces(files)}
    if bad and warn is not None:
        warn(f"warning: {len(bad)} damaged trace file(s) left out of the view 'traces' (the "
             f"next resume reruns their runs): {', '.join(sorted(p.name for p in bad)[:3])}"
             f"{' ...' if len(bad) > 3 else ''}")
    return [p for p in files if p not in bad]


def run_query(store: CampaignStore, sql: str, warn=None) -> pd.DataFrame:
    """The result of the last statement of ``sql`` (all must be ``SELECT``); ``warn`` gets a
    line about files left out of the views."""
    import duckdb

    folder = Path(store.folder).resolve()
    con = duckdb.connect(database=":memory:", config={"autoinstall_known_extensions": False,
                                                      "autoload_known_extensions": False})
    try:
        refused = _statement_kinds(con, sql)
        if refused:
            raise QueryRefused(f"queries are read-only: only SELECT statements are allowed, got "
                               f"{', '.join(dict.fromkeys(refused))}")
        con.register("runs", store.read_rows())
        # the traces view only for a query that names it: checking every trace file's frame
        # costs about 60 us a file, a query of the runs alone need not pay it
        all_files = store.trace_files() if "traces" in sql.lower() else []
        files = _good_traces(store, all_files, warn)
        if all_files and not files:  # every trace damaged: an empty view, not none
            con.execute("CREATE VIEW traces AS SELECT NULL::VARCHAR AS run_id WHERE false")
        if files:  # the files by name, not a pattern: the folder's name may hold * ? [ ]
            listed = ", ".join("'" + str(Path(p).resolve()).replace("'", "''") + "'"
                               for p in files)
            con.execute(
                "CREATE VIEW traces AS SELECT regexp_extract(filename, '([0-9a-f]{16})\\.parquet$',"
                f" 1) AS run_id, * EXCLUDE (filename) FROM read_parquet([{listed}], "
                "union_by_name = true, filename = true)"
            )
        allowed = str(folder).replace("'", "''") + "/"
        con.execute(f"SET allowed_directories = ['{allowed}']")
        con.execute("SET temp_directory = ''")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
        statements = con.extract_statements(sql)
        for statement in statements[:-1]:
            con.execute(statement)
        if not statements:
            return pd.DataFrame()
        return _frame(con, con.sql(statements[-1]).to_arrow_table())
    finally:
        con.close()


def _frame(con, table) -> pd.DataFrame:
    """``table`` (a result as Arrow) as DuckDB's ``df()`` makes it, a DATE as a date, except
    that a DOUBLE or FLOAT column with SQL NULLs is an object column holding None for them:
    ``df()`` makes them NaN, and a NULL would then pass for the NaN it is not
    (:func:`drifteval._io.json_exact`)."""
    import pyarrow as pa

    frame = con.from_arrow(table).df(date_as_object=True)
    for k, column in enumerate(table.columns):
        if pa.types.is_floating(column.type) and column.null_count:
            values = frame.iloc[:, k].astype(object)
            values[column.is_null().to_numpy(zero_copy_only=False)] = None
            frame.isetitem(k, values)
    return frame
