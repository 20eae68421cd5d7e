"""Tables from the run rows: the paper's Table I, campaign status, the forms tables and query
results are written in (text, md, csv, json).

Table I (paper Sec. VI-B) per ``(v_ref_mps, arm)`` (an arm is a named controller with its
options; a spec or rows from before arms: the controller): the median over runs of
``mean_abs_lat_err_m`` and of ``max_abs_lat_err_m``, the number of runs with
``max_abs_beta_deg > 10`` and with ``departed`` (``max |e - e_ref| > 1.85 m``).

A failed controller is an outcome, not a missing row. Every run row falls in one of three
outcomes (:func:`outcome_sql`, and :func:`drifteval.analysis.stats.outcome` for DataFrames):

- ``ok``: status ``ok`` (a run stopped at 20 m lateral error is ``ok`` and ``departed``);
- **ended**: the controller or the plant ended the run, status in :data:`ENDED_STATUSES`
  (``solver_failed``, ``diverged``, ``error``), with metrics: the closed loop computes them over
  the run up to its end, so an MPC that spun off the road and then failed its solve is
  ``departed`` with its real ``max_abs_lat_err_m``;
- **lost**: the harness lost the run (``worker_died``, ``timeout``, any other status) or its
  row holds no metrics (``max_abs_lat_err_m`` not finite: an ``error`` raised before the run
  started, e.g. a controller that could not be built).

Medians and counts are over the ok and the ended runs; the ended ones are counted apart in
``n_ended``, the lost ones are left out and counted in ``n_lost``; ``n_failed = n_ended +
n_lost`` (every finished run whose status is not ``ok``, its meaning before ended runs were
counted), and ``n_done`` of ``n_expected`` says how complete the campaign is, so a partial
campaign never passes for a complete one. The title (:func:`table_title`) says how many runs
ended and how many were left out, by status. A table over rows of more than one code version
(``--allow-code-change``) says "mixed provenance" in its title. Tables are derived data: always
rebuilt from the rows.

Every count has its share of the counted runs with its exact (Clopper-Pearson) interval
(:func:`drifteval.campaign.intervals.with_exact_intervals`: ``p_departed``,
``p_departed_ci_low``, ``p_departed_ci_high``, ...), in ``tables/summary.*``
(:func:`write_summary`), ``drifteval table`` and the report; the title says so
(:func:`table_title`, from ``frame.attrs["interval"]``) and text and md write those shares to 3
significant digits (:func:`format_frame`'s ``significant``).

S3 campaigns (an oncoming car, paper Sec. V-C) get their own summary per ``(v_ref_mps, arm)``:
the number of runs that ``collided``, the median ``min_clearance_m`` (0 for a collision) and
``max_off_road_m``, and the runs with ``max_abs_beta_deg > 10``, over the same runs and with the
same ``n_ok``, ``n_ended``, ``n_lost``, ``n_failed``, ``n_done``, ``n_expected``.

The counting is DuckDB SQL over the columns it needs (read from the compacted parts and the loose
run files, :meth:`CampaignStore.read_rows`) joined with the expected runs
(:func:`expected_runs`: the spec's run ids with their grid point, cached in the folder as
``expected.parquet`` by each launch and by the first reader after a change of the sources, so
``table`` and ``status`` need not expand the spec).
"""

from __future__ import annotations

import json
import math
from typing import Any, Callable, Collection, Iterator

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from drifteval._io import json_exact, json_safe

if TYPE_CHECKING:  # pandas is imported where a frame is made: `status` needs none
    import pandas as pd
from drifteval.campaign.choices import QUERY_FORMATS, TABLE_FORMATS  # noqa: F401
from drifteval.campaign.spec import Campaign
from drifteval.campaign.store import (TIMEOUT, WORKER_DIED, CampaignStore, StoreError,
                                      atomic_write_bytes, atomic_write_parquet)

BETA_THRESHOLD_DEG = 10.0  # Table I: N_{|beta|max > 10 deg}
# Statuses of a run the controller or the plant ended (drifteval.sim.closed_loop.STATUSES but
# ok): the closed loop still computes its metrics up to the end, so the run counts.
ENDED_STATUSES = ("solver_failed", "diverged", "error")
# Statuses of a run the harness lost (no metrics): left out of every statistic.
LOST_STATUSES = (WORKER_DIED, TIMEOUT)
# The metric whose presence says a row holds metrics (every closed-loop run computes it).
METRICS_PRESENT_COLUMN = "max_abs_lat_err_m"
OUTCOMES = ("ok", "ended", "lost")
SUMMARY_SCHEMA = pa.schema([
    ("v_ref_mps", pa.float64()), ("arm", pa.string()), ("controller", pa.string()),
    ("median_mean_abs_lat_err_m", pa.float64()), ("median_max_abs_lat_err_m", pa.float64()),
    ("n_beta_over_10deg", pa.int64()), ("n_departed", pa.int64()),
    ("n_ok", pa.int64()), ("n_ended", pa.int64()), ("n_lost", pa.int64()),
    ("n_failed", pa.int64()), ("n_done", pa.int64()), ("n_expected", pa.int64()),
])


S3_SUMMARY_SCHEMA = pa.schema([
    ("v_ref_mps", pa.float64()), ("arm", pa.string()), ("controller", pa.string()),
    ("n_collided", pa.int64()), ("median_min_clearance_m", pa.float64()),
    ("median_max_off_road_m", pa.float64()), ("n_beta_over_10deg", pa.int64()),
    ("n_ok", pa.int64()), ("n_ended", pa.int64()), ("n_lost", pa.int64()),
    ("n_failed", pa.int64()), ("n_done", pa.int64()), ("n_expected", pa.int64()),
])
EXPECTED_SCHEMA = pa.schema([("run_id", pa.string()), ("arm", pa.string()),
                             ("controller", pa.string()), ("v_ref_mps", pa.float64()),
                             ("ice_set", pa.int64()), ("grid_point", pa.string())])
GRID_POINT = pa.field("grid_point", pa.string())  # a summary's column with grid axes
_ROW_COLUMNS = ["run_id", "status", "mean_abs_lat_err_m", "max_abs_lat_err_m", "max_abs_beta_deg",
                "departed", "collided", "min_clearance_m", "max_off_road_m"]


def _sql_list(values) -> str:
    return ", ".join("'" + str(v).replace("'", "''") + "'" for v in values)


def outcome_sql(alias: str = "r") -> str:
    """DuckDB expression of the outcome (``ok``, ``ended``, ``lost``) of a row of the table
    ``alias``: :data:`ENDED_STATUSES` count as ended only with metrics (a finite
    :data:`METRICS_PRESENT_COLUMN`); any other status but ``ok``, or none, is lost."""
    status, present = f"{alias}.status", f"{alias}.{METRICS_PRESENT_COLUMN}"
    return (f"CASE WHEN {status} = 'ok' THEN 'ok' "
            f"WHEN {status} IN ({_sql_list(ENDED_STATUSES)}) AND {present} IS NOT NULL "
            f"AND isfinite(CAST({present} AS DOUBLE)) THEN 'ended' ELSE 'lost' END")


def summary_schema(campaign: Campaign) -> pa.Schema:
    """The summary's columns: with [loop] grid axes (lists) a ``grid_point`` column after
    ``arm``, one row per speed, arm and grid point."""
    schema = S3_SUMMARY_SCHEMA if campaign.kind == "s3" else SUMMARY_SCHEMA
    return schema.insert(2, GRID_POINT) if has_grid_points(campaign) else schema


def has_grid_points(campaign: Campaign) -> bool:
    return (len(getattr(campaign, "loop_grid", [{}]))
            * len(getattr(campaign, "belief_grid", [{}]))) > 1


def arm_names(campaign: Campaign) -> tuple[str, ...]:
    return tuple(getattr(campaign, "arm_names", campaign.controllers))


# -- expected runs -----------------------------------------------------------------------------


def _expected_key(campaign: Campaign) -> dict[str, Any]:
    from drifteval.campaign.provenance import source_hash

    key = {"spec_hash": campaign.spec_hash(), "source_hash": source_hash()}
    if campaign.points:  # a search's or an estimate's sets so far: not in the spec
        from drifteval.campaign.hashing import canonical_hash

        key["points_hash"] = canonical_hash(list(campaign.points))
    return key


def expected_runs(campaign: Campaign, store: CampaignStore | None = None, *,
                  runs: Callable[[], Iterator[Any]] | None = None) -> pa.Table:
    """The campaign's runs as a table (:data:`EXPECTED_SCHEMA`, run order): ``store``'s cached
    ``expected.parquet`` if it was made for this spec and these sources, else from ``runs()``
    (default: the expansion, then cached in ``store``, a campaign folder, for the next reader:
    after a change of the sources only the first ``table`` or ``status`` expands the spec.
    Writing it needs no lock (one atomic rename of what any process with these sources would
    write; a folder that cannot be written is only read)."""
    key = _expected_key(campaign) if store is not None else None
    if store is not None:
        cached = store.read_expected(key)
        if cached is not None and cached.schema.names == EXPECTED_SCHEMA.names:
            return cached
    expanded = runs is None  # the spec's own runs: worth caching (a caller's ``runs`` is not)
    if expanded:
        from drifteval.campaign.expand import iter_run_keys

        def runs():
            return iter_run_keys(campaign)
    cols: dict[str, list] = {name: [] for name in EXPECTED_SCHEMA.names}
    for r in runs():
        cols["run_id"].append(r.run_id)
        cols["arm"].append(getattr(r, "arm", None) or r.controller)
        cols["controller"].append(r.controller)
        cols["v_ref_mps"].append(r.v_ref_mps)
        cols["ice_set"].append(r.ice_set)
        cols["grid_point"].append(getattr(r, "grid_point", ""))
    table = pa.table(cols, schema=EXPECTED_SCHEMA)
    if expanded and store is not None and store.exists():
        try:
            store.write_expected(table, key)
        except (StoreError, OSError):
            pass  # a read-only folder: expand again next time
    return table


def write_expected(campaign: Campaign, store: CampaignStore, table: pa.Table) -> None:
    """Cache ``table`` (:func:`expected_runs`) in the folder unless it is there already."""
    key = _expected_key(campaign)
    if store.read_expected(key) is None:
        store.write_expected(table, key)


# -- summary and status ------------------------------------------------------------------------


def _rows_for_sql(store: CampaignStore, extra: list[str] = ()) -> pa.Table:
    from drifteval.campaign.provenance import COMPARED

    wanted = _ROW_COLUMNS + list(COMPARED) + list(extra)
    rows = store.read_rows(columns=wanted)
    for name in wanted:  # columns no file has (rows from before they existed)
        if name not in rows.column_names:
            rows = rows.append_column(name, pa.nulls(rows.num_rows, pa.string()))
    return rows


def _connect(**tables: pa.Table):
    import duckdb

    con = duckdb.connect(database=":memory:")
    for name, table in tables.items():
        con.register(name, table)
    return con


def _grid_order(campaign: Campaign, first: str, records: list[dict[str, Any]]) -> list[int]:
    """The order of ``records`` (dicts with ``arm``, ``v_ref_mps`` and maybe ``grid_point``)
    in grid order: the grid point (in expansion order), then ``first`` (``v_ref_mps`` or
    ``arm``), then the other."""
    arms = {a: k for k, a in enumerate(arm_names(campaign))}
    points: dict[Any, int] = {}
    if records and "grid_point" in records[0]:
        from drifteval.campaign.expand import grid_labels

        points = {p: k for k, p in enumerate(dict.fromkeys(grid_labels(campaign)))}

    def key(i: int) -> tuple:
        r = records[i]
        arm = arms.get(r["arm"], len(arms))
        pair = (r["v_ref_mps"], arm) if first == "v_ref_mps" else (arm, r["v_ref_mps"])
        return (points.get(r.get("grid_point"), len(points)), *pair)

    return sorted(range(len(records)), key=key)


def _ordered(frame: pd.DataFrame, campaign: Campaign, first: str) -> pd.DataFrame:
    """``frame``'s rows in grid order (:func:`_grid_order`)."""
    order = _grid_order(campaign, first, frame.to_dict(orient="records"))
    return frame.iloc[order].reset_index(drop=True)


def _n_provenances(con) -> int:
    from drifteval.campaign.provenance import COMPARED

    cols = ", ".join(COMPARED)
    return con.execute(f"SELECT count(*) FROM (SELECT DISTINCT {cols} FROM rows r JOIN expected e "
                       f"USING (run_id))").fetchone()[0]


def summary_table(campaign: Campaign, store: CampaignStore, *,
                  expected: pa.Table | None = None) -> pd.DataFrame:
    """Table I of the campaign's finished runs, one row per (speed, arm) of its grid: medians
    and counts over the ok and the ended runs, the lost ones counted (module docstring).
    ``frame.attrs``: ``n_provenances``, the number of code versions its rows come from;
    ``ended_by_status`` and ``lost_by_status``, ``{status: runs}`` over the whole table (a lost
    row of an ended status is named ``<status> without metrics``)."""
    expected = expected if expected is not None else expected_runs(campaign, store)
    rows = _rows_for_sql(store)
    con = _connect(expected=expected, rows=rows)
    counted = "r._outcome IN ('ok', 'ended')"  # the runs every median and count is over

    def median(column: str) -> str:
        return f"median(r.{column}) FILTER (WHERE {counted} AND isfinite(r.{column}))"

    if campaign.kind == "s3":
        metrics = (f"count(*) FILTER (WHERE {counted} AND r.collided) AS n_collided, "
                   f"{median('min_clearance_m')} AS median_min_clearance_m, "
                   f"{median('max_off_road_m')} AS median_max_off_road_m, ")
    else:
        metrics = (f"{median('mean_abs_lat_err_m')} AS median_mean_abs_lat_err_m, "
                   f"{median('max_abs_lat_err_m')} AS median_max_abs_lat_err_m, ")
    departed = ("" if campaign.kind == "s3"
                else f"count(*) FILTER (WHERE {counted} AND r.departed) AS n_departed,")
    sql = f"""
        WITH r AS (SELECT *, {outcome_sql("rows")} AS _outcome FROM rows)
        SELECT e.v_ref_mps, e.arm, e.grid_point, first(e.controller) AS controller, {metrics}
          count(*) FILTER (WHERE {counted} AND r.max_abs_beta_deg > {BETA_THRESHOLD_DEG})
              AS n_beta_over_10deg,
          {departed}
          count(*) FILTER (WHERE r._outcome = 'ok') AS n_ok,
          count(*) FILTER (WHERE r._outcome = 'ended') AS n_ended,
          count(*) FILTER (WHERE r._outcome = 'lost') AS n_lost,
          count(r.run_id) - count(*) FILTER (WHERE r._outcome = 'ok') AS n_failed,
          count(r.run_id) AS n_done,
          count(*) AS n_expected
        FROM expected e LEFT JOIN r USING (run_id)
        GROUP BY e.v_ref_mps, e.arm, e.grid_point"""
    by_status = f"""
        SELECT {outcome_sql("rows")} AS outcome, rows.status, count(*) AS n
        FROM rows JOIN expected e USING (run_id)
        WHERE rows.status IS NULL OR rows.status <> 'ok'
        GROUP BY 1, 2 ORDER BY 1, 3 DESC, 2"""
    try:
        frame = con.execute(sql).df()
        statuses = con.execute(by_status).fetchall()
        n_prov = _n_provenances(con)
    finally:
        con.close()
    frame = _ordered(frame, campaign, "v_ref_mps")
    schema = summary_schema(campaign)
    frame = frame[schema.names]
    for field in schema:
        if pa.types.is_integer(field.type):
            frame[field.name] = frame[field.name].astype("int64")
        elif pa.types.is_floating(field.type):
            frame[field.name] = frame[field.name].astype("float64")
    frame.attrs["n_provenances"] = int(n_prov)
    for what in ("ended", "lost"):
        frame.attrs[f"{what}_by_status"] = {
            _status_label(status, outcome): int(n) for outcome, status, n in statuses
            if outcome == what}
    return frame


def _status_label(status: str | None, outcome: str) -> str:
    """How the title names the runs of ``status``: a lost row of an ended status is one without
    metrics."""
    if status is None:
        return "no status"
    if outcome == "lost" and status in ENDED_STATUSES:
        return f"{status} without metrics"
    return status


def write_summary(campaign: Campaign, store: CampaignStore) -> pd.DataFrame:
    """Rebuild ``tables/summary.{parquet,md,csv}``: the summary with its counts' exact
    intervals (:func:`~drifteval.campaign.intervals.with_exact_intervals`)."""
    from drifteval.campaign.intervals import interval_columns, with_exact_intervals

    table = with_exact_intervals(summary_table(campaign, store))
    shares = interval_columns(table)
    schema = summary_schema(campaign)
    for name in shares:
        schema = schema.append(pa.field(name, pa.float64()))
    atomic_write_parquet(store.tables_dir / "summary.parquet",
                         pa.Table.from_pandas(table, schema=schema, preserve_index=False))
    text = format_frame(table, "md", title=table_title(campaign, table), significant=shares)
    atomic_write_bytes(store.tables_dir / "summary.md", (text + "\n").encode())
    atomic_write_bytes(store.tables_dir / "summary.csv", format_frame(table, "csv").encode())
    return table


def table_title(campaign: Campaign, table: pd.DataFrame) -> str:
    """The table's title: name, completeness, which runs the medians and counts are over (ok and
    controller-ended, with the ended runs by status) and how many lost runs were left out (by
    status), the intervals it holds (``table.attrs["interval"]``, if any), and mixed
    provenance. The by-status breakdowns come from ``table.attrs`` (:func:`summary_table`); a
    table without them gives the numbers only."""
    done, expected = int(table.n_done.sum()), int(table.n_expected.sum())
    state = "complete" if done == expected else "PARTIAL"
    if "n_ended" in table and "n_lost" in table:
        ended, lost = int(table.n_ended.sum()), int(table.n_lost.sum())
    else:  # a table of before ended runs counted: every failed run was left out
        ended, lost = 0, int(table.n_failed.sum())
    what = "S3 collisions" if campaign.kind == "s3" else "Table I"
    interval = f"; {table.attrs['interval']}" if table.attrs.get("interval") else ""
    if campaign.estimate is not None or campaign.search is not None:  # chosen sets, not drawn
        interval += ("; NOT A SAMPLE: an estimate's weighted draws, see drifteval estimate"
                     if campaign.estimate is not None else
                     "; NOT A SAMPLE: a search's points, see drifteval failures")
    n_prov = int(table.attrs.get("n_provenances", 1))
    mixed = (f"; MIXED PROVENANCE: rows of {n_prov} code versions (manifest.json "
             f"provenance_history)" if n_prov > 1 else "")

    def breakdown(key: str, n: int) -> str:
        parts = table.attrs.get(key) or {}
        if not n or not parts:
            return ""
        return " (" + ", ".join(f"{s} {k}" for s, k in parts.items()) + ")"

    return (f"{campaign.name}: {what}, {done} of {expected} runs ({state}); medians and counts "
            f"over ok and controller-ended runs, {ended} ended"
            f"{breakdown('ended_by_status', ended)}; {lost} lost run{'s' if lost != 1 else ''} "
            f"left out{breakdown('lost_by_status', lost)}{interval}{mixed}")


def _status_counts(campaign: Campaign, store: CampaignStore,
                   expected: pa.Table) -> tuple[list[str], list[tuple]]:
    """:func:`status_table`'s columns and rows (in grid order), without pandas."""
    rows = store.read_rows(columns=["run_id", "status"])
    con = _connect(expected=expected, rows=rows)
    try:
        statuses = [s for (s,) in con.execute(
            "SELECT DISTINCT r.status FROM rows r JOIN expected e USING (run_id) "
            "WHERE r.status IS NOT NULL ORDER BY 1").fetchall()]
        statuses = ["ok"] + [s for s in statuses if s != "ok"]
        counts = ", ".join(f"count(*) FILTER (WHERE r.status = '{s.replace(chr(39), chr(39) * 2)}')"
                           f" AS \"{s}\"" for s in statuses)
        result = con.execute(f"""
            SELECT e.arm, first(e.controller) AS controller, e.v_ref_mps,
                   count(*) AS n_expected, {counts}, count(*) - count(r.run_id) AS "left"
            FROM expected e LEFT JOIN rows r USING (run_id)
            GROUP BY e.arm, e.v_ref_mps""")
        columns = [d[0] for d in result.description]
        records = result.fetchall()
    finally:
        con.close()
    order = _grid_order(campaign, "arm", [dict(zip(columns, r)) for r in records])
    return columns, [records[i] for i in order]


def status_table(campaign: Campaign, store: CampaignStore, *,
                 expected: pa.Table | None = None) -> pd.DataFrame:
    """Per (arm, speed): expected, done by status, left to run."""
    import pandas as pd

    expected = expected if expected is not None else expected_runs(campaign, store)
    columns, records = _status_counts(campaign, store, expected)
    frame = pd.DataFrame.from_records(records, columns=columns)
    for column in frame.columns:
        if column not in ("arm", "controller", "v_ref_mps"):
            frame[column] = frame[column].astype("int64")
    return frame


def status_lines(campaign: Campaign, store: CampaignStore) -> list[str]:
    """What ``drifteval status`` prints: runs done of expected by status, whether a launch is
    running, the :func:`status_table`, damaged, quarantined and stray run files, and how to
    resume."""
    expected = expected_runs(campaign, store)
    columns, records = _status_counts(campaign, store, expected)
    holder = store.lock_holder()
    state = (f"running (pid {holder.get('pid')} on {holder.get('host')} since "
             f"{holder.get('started_at')})" if holder else "not running")

    def total(column: str) -> int:
        k = columns.index(column)
        return sum(int(r[k]) for r in records)

    n_expected, left = total("n_expected"), total("left")
    statuses = [c for c in columns if c not in ("arm", "controller", "v_ref_mps", "n_expected",
                                                "left")]
    by_status = ", ".join(f"{s} {total(s)}" for s in statuses)
    numeric = [c not in ("arm", "controller") for c in columns]
    lines = [f"{campaign.name}: {n_expected - left} of {n_expected} runs done ({by_status}), "
             f"{left} left; {state}", format_cells(columns, records, numeric, "text")]
    scan = store.scan()
    if scan.damaged:
        misfits = sum("does not fit" in why for _, why in scan.damaged)
        which = f", {misfits} of them not fitting the campaign's columns" if misfits else ""
        lines.append(f"{len(scan.damaged)} damaged run file(s){which} counted as not done (the "
                     f"next launch moves them to {store.quarantine_dir} and reruns them): "
                     + ", ".join(p.name for p, _ in scan.damaged[:5])
                     + (" ..." if len(scan.damaged) > 5 else ""))
    traces = [p.name for p, _ in store.damaged_traces()] + sorted(
        f"{i}.parquet" for i in store.traces_to_redo())
    if traces:
        lines.append(f"{len(traces)} run(s) with a damaged or set-aside trace (the next launch "
                     f"reruns them): " + ", ".join(traces[:5])
                     + (" ..." if len(traces) > 5 else ""))
    if scan.quarantined:
        lines.append(f"{scan.quarantined} damaged file(s) set aside in {store.quarantine_dir}")
    stray = len(store.done_ids() - set(expected["run_id"].to_pylist()))
    if stray:
        lines.append(f"{stray} run file(s) in {store.runs_dir} are not runs of this spec")
    if left:
        lines.append(f"resume with: drifteval resume {store.folder}")
    return lines


# -- formats -----------------------------------------------------------------------------------


def format_frame(frame: pd.DataFrame, fmt: str, *, title: str | None = None,
                 digits: int | None = 3, exact: bool = False,
                 significant: Collection[str] = ()) -> str:
    """``frame`` as ``text`` (aligned columns), ``md`` (pipe table), ``csv`` or ``json`` (a list
    of records; NaN as null: in a table a NaN is a missing value, a median over no runs).
    ``exact`` (a query's result, which keeps SQL NULL apart from NaN): json as
    :func:`drifteval._io.json_exact` has it, ``"inf"``, ``"-inf"`` and ``"nan"`` for the
    non-finite floats and null only for NULL. ``digits``: decimals of floats in text and md
    (None: 6 significant digits); ``significant``: columns whose floats text and md write to 3
    significant digits instead (small shares and their interval bounds, which fixed decimals
    would write as 0); csv and json keep full precision."""
    if fmt == "csv":
        return frame.to_csv(index=False)
    if fmt == "json":
        records = (json_exact if exact else json_safe)(frame.to_dict(orient="records"))
        return json.dumps(records, indent=1, allow_nan=False)
    if fmt not in ("text", "md"):
        raise ValueError(f"format must be one of {', '.join(TABLE_FORMATS)}, got {fmt!r}")
    import pandas as pd

    numeric = [pd.api.types.is_numeric_dtype(frame[c]) and not pd.api.types.is_bool_dtype(frame[c])
               for c in frame.columns]
    return format_cells(list(frame.columns), frame.itertuples(index=False), numeric, fmt,
                        title=title, digits=digits, significant=significant)


def format_cells(columns: list, records, numeric: list[bool], fmt: str, *,
                 title: str | None = None, digits: int | None = 3,
                 significant: Collection[str] = ()) -> str:
    """Rows ``records`` of ``columns`` as ``text`` (aligned, ``numeric`` columns to the right)
    or ``md`` (a pipe table); cells as :func:`format_frame` writes them."""
    header = [str(c) for c in columns]
    three = [c in significant for c in columns]
    body = [[_significant_cell(v) if sig else _cell(v, digits) for v, sig in zip(rec, three)]
            for rec in records]
    widths = [max([len(h)] + [len(r[k]) for r in body]) for k, h in enumerate(header)]

    def line(cells, sep):
        parts = [c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric)]
        return sep.join(parts).rstrip()

    lines = []
    if fmt == "md":
        if title:
            lines += [f"**{title}**", ""]
        lines.append("| " + line(header, " | ") + " |")
        lines.append("|" + "|".join(("-" * (w + 1) + ":") if num else ("-" * (w + 2))
                                    for w, num in zip(widths, numeric)) + "|")
        lines += ["| " + line(r, " | ") + " |" for r in body]
    else:
        if title:
            lines.append(title)
        lines.append(line(header, "  "))
        lines.append("  ".join("-" * w for w in widths))
        lines += [line(r, "  ") for r in body]
    return "\n".join(lines)


def _significant_cell(value: Any) -> str:
    """A float to 3 significant digits (0.000253, 0.0545, 1); other values as :func:`_cell`."""
    if isinstance(value, (float, np.floating)) and math.isfinite(value):
        return f"{float(value):.3g}"
    return _cell(value, 3)


def _cell(value: Any, digits: int | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if digits is None:
            return f"{value:.6g}"
        if not math.isfinite(value) or abs(value) >= 1e6:
            return f"{value:.4g}"
        return f"{value:g}" if value == int(value) else f"{value:.{digits}f}"
    return str(value)
