"""``drifteval query``: read-only DuckDB SQL over one campaign folder, and its result written
exactly.

The views: ``runs`` (the live row of every run, :meth:`CampaignStore.read_rows`; files that are
damaged or do not fit the campaign's columns are left out) and, if traces were stored and the
query names it, ``traces`` (every row of every trace file framed as Parquet, with its
``run_id``). A query can read these and any
file inside the campaign folder, and nothing else; it writes nothing. Three locks, each tested
on its own (tests/test_faults.py):

1. a statement check: ``sql`` is one statement, a ``SELECT`` (so no ``COPY``, ``ATTACH``,
   ``CREATE``, ``INSTALL``, ``LOAD``, ``SET``, ``PRAGMA``, ``EXPORT``, ``CALL``...);
2. DuckDB's own sandbox once the views exist: ``allowed_directories`` = the campaign folder,
   ``enable_external_access = false`` (no file outside it, no extension installs or loads, no
   network), no automatic extension install or load, no spilling to a temporary folder;
3. ``lock_configuration = true``: a query cannot turn any of that back on.

A refused query raises :class:`QueryRefused` (one line naming what was refused); SQL errors are
``duckdb.Error``.

The output forms (:func:`read_exact`, then :func:`format_result` or :func:`text_cells`), the
same in every format and at every depth of a LIST, ARRAY, STRUCT or MAP. Where DuckDB's own
Python value would lose something (an INTERVAL's months, a TIMESTAMP_NS's nanoseconds, an
infinite DATE) the value is turned into its form in SQL, before it leaves DuckDB:

- integers of every width (HUGEINT, UHUGEINT included) are numbers with every digit; a DECIMAL
  of up to 15 digits (which a double holds exactly) is a number, a wider one and a BIGNUM are
  text of every digit (``"123456789012345678901234567.123456789"``);
- FLOAT and DOUBLE are numbers; NaN and +-infinity are the text ``nan``, ``inf``, ``-inf``;
- DATE, TIME, TIME_NS, TIMETZ and TIMESTAMP of every precision are ISO 8601 text as DuckDB
  writes it (``2024-01-02T03:04:05.123456789``, ``12:34:56+05:30``; ``infinity`` and
  ``-infinity``); a TIMESTAMPTZ is the instant in UTC (``2024-01-02T01:04:05+00:00``);
- INTERVAL is an ISO 8601 duration in the form of PostgreSQL's ``intervalstyle = iso_8601``:
  months, days and microseconds kept apart, each part with its own sign (``P1M``,
  ``P1Y2M-3DT-1H-30M-0.5S``, ``PT0S``);
- BLOB is base64 text (RFC 4648, padded); UUID, ENUM, BIT and JSON are their text;
- LIST and ARRAY are arrays, STRUCT an object (an unnamed STRUCT an array), MAP an object whose
  keys are the keys' forms as text (``{"1": "one"}``), or, for keys that are themselves
  lists, structs or maps, an array of ``{"key": ..., "value": ...}``; UNION is its member's
  value, as text if one of its members has a form in text;
- SQL NULL is JSON ``null``, an empty CSV cell and ``-`` in text.

CSV writes each cell as the value's JSON form: text as itself, a number, ``true``/``false``,
``nan``, a LIST, STRUCT or MAP as its compact JSON text; an empty cell is NULL and an empty
text is ``""``; quotes as RFC 4180 has them.
"""

from __future__ import annotations

import json
import math
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import pandas as pd

from drifteval._io import json_exact
from drifteval.campaign.store import CampaignStore


class QueryRefused(ValueError):
    """A statement other than a read, or other than one statement."""


class QueryResult(NamedTuple):
    """A query's result in the forms of the module docstring, before formatting."""

    columns: list[str]
    numeric: list[bool]  # per column: a number type (right-aligned in text)
    rows: list[tuple]  # Python values; json_exact gives each its output form


def run_query(store: CampaignStore, sql: str, warn=None) -> pd.DataFrame:
    """The result of ``sql`` (one ``SELECT``) as a frame of DuckDB's Python conversion (a
    number where DuckDB makes one, HUGEINT as a float); ``warn`` gets a line about files left
    out of the views. :func:`read_exact` keeps every value as it is."""
    with _session(store, sql, warn) as (con, statement):
        return _frame(con, con.sql(statement).to_arrow_table())


def read_exact(store: CampaignStore, sql: str, warn=None) -> QueryResult:
    """The result of ``sql`` (one ``SELECT``) with every value in the form of the module
    docstring; ``warn`` as for :func:`run_query`."""
    with _session(store, sql, warn) as (con, statement):
        relation = con.sql(statement)
        types = relation.types
        # the names made unique as DuckDB does for a subquery (a, a_1), and for JSON's records
        columns = relation.query("drifteval_result", "SELECT * FROM drifteval_result").columns
        inner = [f"c{k}" for k in range(len(columns))]  # by position, whatever the names
        forms = ", ".join(_exact_form(t, c) or c for t, c in zip(types, inner))
        listed = ", ".join(inner)
        rows = relation.query("drifteval_result", f"SELECT {forms} FROM drifteval_result AS "
                                                  f"result({listed})").fetchall()
    return QueryResult(list(columns), [t.id in _NUMBERS for t in types], rows)


def format_result(result: QueryResult, fmt: str) -> str:
    """``result`` as ``json`` (a list of records) or ``csv``, each value in its form of the
    module docstring (``text``: :func:`text_cells`)."""
    if fmt == "json":
        records = [dict(zip(result.columns, (json_exact(v) for v in row))) for row in result.rows]
        return json.dumps(records, indent=1, allow_nan=False)
    if fmt == "csv":
        lines = [result.columns] + [[_csv_cell(v) for v in row] for row in result.rows]
        return "\n".join(",".join(_csv_quoted(c) for c in line) for line in lines)
    raise ValueError(f"format must be json or csv, got {fmt!r}")


def text_cells(result: QueryResult) -> Iterator[list[Any]]:
    """The rows of ``result`` for :func:`drifteval.campaign.aggregate.format_cells`: a float or
    a bool as it writes them (floats to 6 significant digits with ``digits=None``), NaN as
    ``nan`` (not the ``-`` of NULL), anything else as its CSV text."""
    for row in result.rows:
        yield [_text_cell(v) for v in row]


# -- the session: one checked statement, the views, the sandbox ------------------------------------


@contextmanager
def _session(store: CampaignStore, sql: str, warn) -> Iterator[tuple[Any, Any]]:
    """A locked-down connection with the views and the output macros, and the one statement of
    ``sql``; :class:`QueryRefused` before any view is made if ``sql`` is not one ``SELECT``."""
    import duckdb

    folder = Path(store.folder).resolve()
    con = duckdb.connect(database=":memory:", config={"autoinstall_known_extensions": False,
                                                      "autoload_known_extensions": False})
    try:
        statements = con.extract_statements(sql)
        refused = [_statement_name(s) for s in statements
                   if s.type != duckdb.StatementType.SELECT]
        if refused:
            names = list(dict.fromkeys(refused))
            raise QueryRefused(f"{' and '.join(names)} {'is' if len(names) == 1 else 'are'} not "
                               f"allowed: a query is read-only, one SELECT statement over the "
                               f"views runs and traces")
        if len(statements) != 1:
            raise QueryRefused(f"one SQL statement per query, got {len(statements)}"
                               + (": run them one at a time, or join them in one SELECT "
                                  "(UNION ALL, WITH)" if statements else ""))
        con.register("runs", store.read_rows())
        # the traces view only for a query that names it: checking every trace file's frame
        # reads each file, which a query of the runs alone need not pay for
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
        for macro in _MACROS:
            con.execute(macro)
        allowed = str(folder).replace("'", "''") + "/"
        con.execute(f"SET allowed_directories = ['{allowed}']")
        con.execute("SET temp_directory = ''")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
        yield con, statements[0]
    finally:
        con.close()


_LEADING_COMMENTS = re.compile(r"(?:\s+|--[^\n]*(?:\n|$)|/\*.*?\*/)*", re.S)


def _statement_name(statement) -> str:
    """The refused ``statement``'s kind as its SQL says it: DuckDB gives INSTALL and LOAD one
    kind (LOAD) and a PIVOT the kind MULTI, so those are named by their first words."""
    kind = statement.type.name
    if kind in ("LOAD", "MULTI"):
        text = statement.query[_LEADING_COMMENTS.match(statement.query).end():]
        words = re.match(r"(?:FORCE\s+)?[A-Za-z]+", text, re.I)
        if words:
            return " ".join(words.group(0).upper().split())
    return kind.replace("_", " ")


def _good_traces(store: CampaignStore, files: list[Path], warn) -> list[Path]:
    """Those of the trace ``files`` framed as Parquet; one ``warn`` line for those left out."""
    bad = {path for path, _ in store.damaged_traces(files)}
    if bad and warn is not None:
        warn(f"warning: {len(bad)} damaged trace file(s) left out of the view 'traces' (the "
             f"next resume reruns their runs): {', '.join(sorted(p.name for p in bad)[:3])}"
             f"{' ...' if len(bad) > 3 else ''}")
    return [p for p in files if p not in bad]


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


# -- the output forms ---------------------------------------------------------------------------

_NUMBERS = {"tinyint", "smallint", "integer", "bigint", "hugeint", "utinyint", "usmallint",
            "uinteger", "ubigint", "uhugeint", "float", "double", "decimal", "bignum"}
_EXACT_DECIMAL_DIGITS = 15  # every decimal of up to 15 digits is one double's shortest text
_TEXT = "CAST({} AS VARCHAR)"
_LEAVES = {
    "interval": "drifteval_interval({})",
    "date": _TEXT, "time": _TEXT, "time_ns": _TEXT, "time with time zone": _TEXT,
    "timestamp": "drifteval_timestamp({})", "timestamp_s": "drifteval_timestamp({})",
    "timestamp_ms": "drifteval_timestamp({})", "timestamp_ns": "drifteval_timestamp({})",
    "timestamp with time zone": "drifteval_timestamptz({})",
}
_NESTED = {"list", "array", "struct", "tuple", "map"}

# DuckDB's text of a TIMESTAMP with a 'T' for its first space (a date BC ends in ' (BC)');
# an INTERVAL's parts as datepart gives them: the months split into years and months, the
# microseconds into hours, minutes and microseconds, each part with the sign it has
_MACROS = (
    r"CREATE TEMP MACRO drifteval_timestamp(x) AS "
    r"regexp_replace(CAST(x AS VARCHAR), '^(\S+) (\S+)', '\1T\2')",
    r"CREATE TEMP MACRO drifteval_timestamptz(x) AS "
    r"regexp_replace(CAST(timezone('UTC', x) AS VARCHAR), '^(\S+) (\S+)', '\1T\2+00:00')",
    "CREATE TEMP MACRO drifteval_seconds(us) AS concat(CASE WHEN us < 0 THEN '-' END, "
    "abs(us) // 1000000, CASE WHEN abs(us) % 1000000 <> 0 THEN "
    "'.' || rtrim(lpad(CAST(abs(us) % 1000000 AS VARCHAR), 6, '0'), '0') END, 'S')",
    "CREATE TEMP MACRO drifteval_duration(y, mo, d, h, mi, us) AS "
    "CASE WHEN y = 0 AND mo = 0 AND d = 0 AND h = 0 AND mi = 0 AND us = 0 THEN 'PT0S' ELSE "
    "concat('P', CASE WHEN y <> 0 THEN y || 'Y' END, CASE WHEN mo <> 0 THEN mo || 'M' END, "
    "CASE WHEN d <> 0 THEN d || 'D' END, CASE WHEN h <> 0 OR mi <> 0 OR us <> 0 THEN 'T' END, "
    "CASE WHEN h <> 0 THEN h || 'H' END, CASE WHEN mi <> 0 THEN mi || 'M' END, "
    "CASE WHEN us <> 0 THEN drifteval_seconds(us) END) END",
    "CREATE TEMP MACRO drifteval_interval(x) AS CASE WHEN x IS NOT NULL THEN drifteval_duration("
    "datepart('year', x), datepart('month', x), datepart('day', x), datepart('hour', x), "
    "datepart('minute', x), datepart('microseconds', x)) END",
)


def _exact_form(kind, x: str, depth: int = 0) -> str | None:
    """SQL of the value ``x`` (of DuckDB type ``kind``) in its output form, None where DuckDB's
    Python value of it is already exact (json_exact gives it its form)."""
    children = kind.children if kind.id in _NESTED | {"decimal", "union"} else []
    if kind.id in _LEAVES:
        return _LEAVES[kind.id].format(x)
    if kind.id == "decimal":
        return _TEXT.format(x) if dict(children)["precision"] > _EXACT_DECIMAL_DIGITS else None
    if kind.id in ("list", "array"):
        item = f"v{depth}"
        inner = _exact_form(dict(children)["child"], item, depth + 1)
        return None if inner is None else f"list_transform({x}, lambda {item}: {inner})"
    if kind.id in ("struct", "tuple"):
        fields = [(name, f"struct_extract({x}, {_sql_text(name) if name else k + 1})", t)
                  for k, (name, t) in enumerate(children)]
        forms = [(name, _exact_form(t, field, depth + 1) or field) for name, field, t in fields]
        if all(form == field for (_, form), (_, field, _) in zip(forms, fields)):
            return None
        if kind.id == "tuple":
            return f"CASE WHEN {x} IS NOT NULL THEN row({', '.join(f for _, f in forms)}) END"
        packed = ", ".join(f"{_sql_name(name)} := {form}" for name, form in forms)
        return f"CASE WHEN {x} IS NOT NULL THEN struct_pack({packed}) END"
    if kind.id == "map":
        entry = f"e{depth}"
        key_type, value_type = dict(children)["key"], dict(children)["value"]
        key = _exact_form(key_type, f"{entry}.key", depth + 1)
        value = _exact_form(value_type, f"{entry}.value", depth + 1)
        entries = (f"list_transform(map_entries({x}), lambda {entry}: struct_pack(key := "
                   f"{key or entry + '.key'}, value := {value or entry + '.value'}))")
        if key_type.id in _NESTED:  # Python has no dict of such keys: a list of entries
            return entries
        return None if key is None and value is None else f"map_from_entries({entries})"
    if kind.id == "union":  # children[0] is the tag; then one text type for every member
        members = [(tag, f"union_extract({x}, {_sql_text(tag)})", t) for tag, t in children[1:]]
        forms = [(tag, _exact_form(t, member, depth + 1), member) for tag, member, t in members]
        if all(form is None for _, form, _ in forms):
            return None
        whens = " ".join(f"WHEN {_sql_text(tag)} THEN {_TEXT.format(form or member)}"
                         for tag, form, member in forms)
        return f"CASE union_tag({x}) {whens} END"
    return None


def _sql_text(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _sql_name(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _csv_cell(value: Any) -> str | None:
    """A CSV cell: the JSON form of ``value`` as text, None for NULL."""
    # the common scalars first, as json.dumps writes them: a query may return millions
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float) and math.isfinite(value):
        return repr(value)
    form = json_exact(value)
    return form if isinstance(form, str) else json.dumps(form, separators=(",", ":"),
                                                         allow_nan=False)


_QUOTED = re.compile('[",\n\r]')


def _csv_quoted(cell: str | None) -> str:
    """``cell`` quoted as RFC 4180 has it, an empty text as ``""`` (an empty cell is NULL)."""
    if cell is None:
        return ""
    if cell == "" or _QUOTED.search(cell):
        return '"' + cell.replace('"', '""') + '"'
    return cell


def _text_cell(value: Any) -> Any:
    if isinstance(value, float):
        return "nan" if value != value else value
    if value is None or isinstance(value, bool):
        return value
    return _csv_cell(value)
