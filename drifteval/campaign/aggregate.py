"""Tables from ``runs/*.parquet``: the paper's Table I, campaign status, SQL queries.

Table I (paper Sec. VI-B) per ``(v_ref_mps, controller)``: the median over runs of
``mean_abs_lat_err_m`` and of ``max_abs_lat_err_m``, the number of runs with
``max_abs_beta_deg > 10`` and with ``departed`` (``max |e - e_ref| > 1.85 m``). Medians and counts
are over the runs with status ``ok`` (a run stopped at 20 m lateral error is ``ok`` and
``departed``); ``n_failed`` runs (``diverged``, ``solver_failed``, ``error``) are left out and
counted, and ``n_done`` of ``n_expected`` says how complete the campaign is, so a partial
campaign never passes for a complete one. Tables are derived data: always rebuilt from ``runs/``.

S3 campaigns (an oncoming car, paper Sec. V-C) get their own summary per ``(v_ref_mps,
controller)``: the number of runs that ``collided``, the median ``min_clearance_m`` (0 for a
collision) and ``max_off_road_m``, and the runs with ``max_abs_beta_deg > 10``, with the same
``n_ok``, ``n_failed``, ``n_done``, ``n_expected``.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from drifteval.campaign.expand import expand
from drifteval.campaign.spec import Campaign
from drifteval.campaign.store import CampaignStore, atomic_write_bytes, atomic_write_parquet

BETA_THRESHOLD_DEG = 10.0  # Table I: N_{|beta|max > 10 deg}
TABLE_FORMATS = ("text", "md", "csv", "json")
QUERY_FORMATS = ("text", "csv", "json")
SUMMARY_SCHEMA = pa.schema([
    ("v_ref_mps", pa.float64()), ("controller", pa.string()),
    ("median_mean_abs_lat_err_m", pa.float64()), ("median_max_abs_lat_err_m", pa.float64()),
    ("n_beta_over_10deg", pa.int64()), ("n_departed", pa.int64()),
    ("n_ok", pa.int64()), ("n_failed", pa.int64()), ("n_done", pa.int64()),
    ("n_expected", pa.int64()),
])  # fmt: skip


S3_SUMMARY_SCHEMA = pa.schema([
    ("v_ref_mps", pa.float64()), ("controller", pa.string()),
    ("n_collided", pa.int64()), ("median_min_clearance_m", pa.float64()),
    ("median_max_off_road_m", pa.float64()), ("n_beta_over_10deg", pa.int64()),
    ("n_ok", pa.int64()), ("n_failed", pa.int64()), ("n_done", pa.int64()),
    ("n_expected", pa.int64()),
])  # fmt: skip


def summary_schema(campaign: Campaign) -> pa.Schema:
    return S3_SUMMARY_SCHEMA if campaign.kind == "s3" else SUMMARY_SCHEMA


def expected_runs(campaign: Campaign) -> pd.DataFrame:
    runs = expand(campaign)
    return pd.DataFrame({"run_id": [r.run_id for r in runs],
                         "controller": [r.controller for r in runs],
                         "v_ref_mps": [r.v_ref_mps for r in runs]})  # fmt: skip


def summary_table(campaign: Campaign, store: CampaignStore) -> pd.DataFrame:
    """Table I of the campaign's finished runs, one row per (speed, controller) of its grid."""
    expected = expected_runs(campaign)
    rows = store.read_rows(set(expected["run_id"])).to_pandas()
    out = []
    for v in sorted(campaign.v_ref_mps):
        for c in campaign.controllers:
            n_expected = int(((expected.v_ref_mps == v) & (expected.controller == c)).sum())
            sel = rows[(rows.v_ref_mps == v) & (rows.controller == c)] if len(rows) else rows
            ok = sel[sel.status == "ok"] if len(sel) else sel
            if campaign.kind == "s3":
                out.append({
                    "v_ref_mps": v, "controller": c,
                    "n_collided": int(ok["collided"].astype(bool).sum()) if len(ok) else 0,
                    "median_min_clearance_m": _median(ok, "min_clearance_m"),
                    "median_max_off_road_m": _median(ok, "max_off_road_m"),
                    "n_beta_over_10deg": int((ok["max_abs_beta_deg"] > BETA_THRESHOLD_DEG).sum())
                    if len(ok) else 0,
                    "n_ok": len(ok), "n_failed": len(sel) - len(ok), "n_done": len(sel),
                    "n_expected": n_expected,
                })  # fmt: skip
                continue
            out.append({
                "v_ref_mps": v, "controller": c,
                "median_mean_abs_lat_err_m": _median(ok, "mean_abs_lat_err_m"),
                "median_max_abs_lat_err_m": _median(ok, "max_abs_lat_err_m"),
                "n_beta_over_10deg": int((ok["max_abs_beta_deg"] > BETA_THRESHOLD_DEG).sum())
                if len(ok) else 0,
                "n_departed": int(ok["departed"].astype(bool).sum()) if len(ok) else 0,
                "n_ok": len(ok), "n_failed": len(sel) - len(ok), "n_done": len(sel),
                "n_expected": n_expected,
            })  # fmt: skip
    return pd.DataFrame(out, columns=summary_schema(campaign).names)


def _median(frame: pd.DataFrame, column: str) -> float:
    values = frame[column].to_numpy(dtype=float) if len(frame) else np.array([])
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else float("nan")


def write_summary(campaign: Campaign, store: CampaignStore) -> pd.DataFrame:
    """Rebuild ``tables/summary.{parquet,md,csv}``."""
    table = summary_table(campaign, store)
    atomic_write_parquet(store.tables_dir / "summary.parquet",
                         pa.Table.from_pandas(table, schema=summary_schema(campaign),
                                              preserve_index=False))  # fmt: skip
    atomic_write_bytes(store.tables_dir / "summary.md",
                       (format_frame(table, "md", title=table_title(campaign, table)) + "\n").encode())
    atomic_write_bytes(store.tables_dir / "summary.csv", format_frame(table, "csv").encode())
    return table


def table_title(campaign: Campaign, table: pd.DataFrame) -> str:
    done, expected = int(table.n_done.sum()), int(table.n_expected.sum())
    state = "complete" if done == expected else "PARTIAL"
    failed = int(table.n_failed.sum())
    what = "S3 collisions" if campaign.kind == "s3" else "Table I"
    return (f"{campaign.name}: {what}, {done} of {expected} runs ({state}); medians and counts "
            f"over ok runs{f', {failed} failed runs left out' if failed else ''}")


def status_table(campaign: Campaign, store: CampaignStore) -> pd.DataFrame:
    """Per (controller, speed): expected, done by status, left to run."""
    expected = expected_runs(campaign)
    rows = store.read_rows(set(expected["run_id"])).to_pandas()
    statuses = sorted(set(rows.status)) if len(rows) else []
    statuses = ["ok"] + [s for s in statuses if s != "ok"]
    out = []
    for c in campaign.controllers:
        for v in sorted(campaign.v_ref_mps):
            n_expected = int(((expected.v_ref_mps == v) & (expected.controller == c)).sum())
            sel = rows[(rows.v_ref_mps == v) & (rows.controller == c)] if len(rows) else rows
            rec: dict[str, Any] = {"controller": c, "v_ref_mps": v, "n_expected": n_expected}
            for s in statuses:
                rec[s] = int((sel.status == s).sum()) if len(sel) else 0
            rec["left"] = n_expected - len(sel)
            out.append(rec)
    return pd.DataFrame(out)


def query(store: CampaignStore, sql: str) -> pd.DataFrame:
    """Run DuckDB ``sql`` over the view ``runs`` (every run row of the folder) and, if traces
    were stored, ``traces`` (every trace row, with its ``run_id``)."""
    import duckdb

    con = duckdb.connect(database=":memory:")
    rows = store.read_rows()
    con.register("runs", rows)
    if any(store.traces_dir.glob("*.parquet")) if store.traces_dir.is_dir() else False:
        pattern = str(store.traces_dir / "*.parquet").replace("'", "''")
        con.execute(
            "CREATE VIEW traces AS SELECT regexp_extract(filename, '([0-9a-f]{16})\\.parquet$', 1)"
            f" AS run_id, * EXCLUDE (filename) FROM read_parquet('{pattern}', "
            "union_by_name = true, filename = true)"
        )  # fmt: skip
    try:
        return con.execute(sql).df()
    finally:
        con.close()


# -- formats -----------------------------------------------------------------------------------


def format_frame(frame: pd.DataFrame, fmt: str, *, title: str | None = None,
                 digits: int | None = 3) -> str:  # fmt: skip
    """``frame`` as ``text`` (aligned columns), ``md`` (pipe table), ``csv`` or ``json`` (a list
    of records; NaN as null). ``digits``: decimals of floats in text and md (None: 6
    significant digits); csv and json keep full precision."""
    if fmt == "csv":
        return frame.to_csv(index=False)
    if fmt == "json":
        records = [{k: _json_value(v) for k, v in rec.items()}
                   for rec in frame.to_dict(orient="records")]  # fmt: skip
        return json.dumps(records, indent=1, allow_nan=False)
    if fmt not in ("text", "md"):
        raise ValueError(f"format must be one of {', '.join(TABLE_FORMATS)}, got {fmt!r}")
    header = [str(c) for c in frame.columns]
    body = [[_cell(v, digits) for v in rec] for rec in frame.itertuples(index=False)]
    numeric = [pd.api.types.is_numeric_dtype(frame[c]) and not pd.api.types.is_bool_dtype(frame[c])
               for c in frame.columns]  # fmt: skip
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
                                    for w, num in zip(widths, numeric)) + "|")  # fmt: skip
        lines += ["| " + line(r, " | ") + " |" for r in body]
    else:
        if title:
            lines.append(title)
        lines.append(line(header, "  "))
        lines.append("  ".join("-" * w for w in widths))
        lines += [line(r, "  ") for r in body]
    return "\n".join(lines)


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


def _json_value(value: Any) -> Any:
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, pd.Timestamp):
        return value.isoformat()
    if value is pd.NaT or value is None:
        return None
    return value
