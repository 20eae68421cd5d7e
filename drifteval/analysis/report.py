"""The campaign report: one self-contained HTML page from a results folder.

Sections: what was run (the spec as written, completeness ``n_done`` of ``n_expected``, run
statuses), provenance (manifest: spec hash, drifteval version, git commit, dates; hosts and
commits found in the run rows), the paper's Table I, box plots per speed, medians with
bootstrap 95% confidence intervals, paired Wilcoxon tests MPC vs ESC on the same ice sets
(:mod:`drifteval.analysis.stats`), the paired and patch-length scatter plots, the outlier runs
(largest max lateral error) with links to their trace figures, and the failed runs.

Figures are embedded as base64 PNG, so the page is one file; the outliers' trace figures are
separate PNGs in ``<report stem>_files/`` next to the page, linked relatively (a missing folder
only breaks those links). No template engine: escaped f-strings.
"""

from __future__ import annotations

import base64
import html
import io
import math
import re
import socket
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pandas as pd

from drifteval.analysis import stats

N_OUTLIERS = 10
_FIGURE_NAME = re.compile(r"^([0-9a-f]{16}|pair_[0-9.]+mps_set[0-9]+)(_pair)?\.png$")
CSS = """
body { font: 15px/1.5 -apple-system, "Segoe UI", "DejaVu Sans", Helvetica, Arial, sans-serif;
       color: #1d1d1f; max-width: 1000px; margin: 2em auto; padding: 0 1.2em; }
h1 { font-size: 1.7em; margin-bottom: 0.1em; }
h2 { font-size: 1.3em; margin-top: 2em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; }
h3 { font-size: 1.05em; margin-top: 1.4em; }
.sub { color: #555; margin-top: 0; }
.badge { display: inline-block; padding: 0.05em 0.55em; border-radius: 0.6em; font-size: 0.85em;
         font-weight: 600; vertical-align: middle; }
.complete { background: #e3f4e6; color: #17692b; }
.partial { background: #fde8d7; color: #9a4a07; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.92em; }
th, td { padding: 0.28em 0.7em; border-bottom: 1px solid #e4e4e4; text-align: left;
         vertical-align: top; }
th { background: #f5f5f7; font-weight: 600; border-bottom: 1px solid #ccc; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
td.num, .nowrap { white-space: nowrap; }
tr.group td { border-top: 2px solid #bbb; }
.mpc { color: #1f77b4; font-weight: 600; }
.esc { color: #d46a00; font-weight: 600; }
pre { background: #f7f7f9; border: 1px solid #e4e4e4; padding: 0.8em; overflow-x: auto;
      font-size: 0.85em; }
code { font-size: 0.92em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; max-width: 720px; }
.figs { display: flex; flex-wrap: wrap; gap: 1.2em; }
.figs figure { flex: 0 1 460px; margin: 0.4em 0; }
.note { color: #555; font-size: 0.9em; max-width: 800px; }
.sig { font-weight: 600; }
"""
METRIC_NAMES = {
    "mean_abs_lat_err_m": "mean |e − e<sub>ref</sub>| [m]",
    "max_abs_lat_err_m": "max |e − e<sub>ref</sub>| [m]",
    "max_abs_beta_deg": "max |β| [deg]",
}


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return _esc(value)
    if not math.isfinite(x):
        return "–"
    if x == int(x) and abs(x) < 1e6 and digits == 0:
        return f"{int(x)}"
    return f"{x:.{digits}f}"


def _p(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _when(stamp: Any) -> str:
    try:
        return _esc(pd.Timestamp(stamp).isoformat(timespec="seconds"))
    except (TypeError, ValueError):
        return _esc(stamp)


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "–"
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def _ctrl(name: str) -> str:
    c = str(name).lower()
    cls = f' class="{c}"' if c in ("mpc", "esc") else ""
    return f"<span{cls}>{_esc(str(name).upper())}</span>"


def _png_data_uri(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=200)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _figure(fig, caption: str, width_px: int = 460) -> str:
    return (f'<figure><img alt="{_esc(caption)}" style="width:{width_px}px" '
            f'src="{_png_data_uri(fig)}"><figcaption>{caption}</figcaption></figure>')


def _table(header: list[str], rows: list[list[str]], numeric: list[bool],
           group_rows: set[int] | None = None) -> str:  # fmt: skip
    """``header`` and cells are HTML already."""
    th = "".join(f'<th class="num">{h}</th>' if n else f"<th>{h}</th>"
                 for h, n in zip(header, numeric))  # fmt: skip
    body = []
    for i, row in enumerate(rows):
        cls = ' class="group"' if group_rows and i in group_rows else ""
        tds = "".join(f'<td class="num">{c}</td>' if n else f"<td>{c}</td>"
                      for c, n in zip(row, numeric))  # fmt: skip
        body.append(f"<tr{cls}>{tds}</tr>")
    return f"<table><thead><tr>{th}</tr></thead><tbody>{''.join(body)}</tbody></table>"


# -- sections ------------------------------------------------------------------------------------


def _provenance(manifest: dict[str, Any], runs: pd.DataFrame) -> str:
    def distinct(column: str) -> str:
        if column not in runs or not len(runs):
            return "–"
        values = sorted({str(v) for v in runs[column].dropna()})
        return ", ".join(_esc(v) for v in values) or "–"

    started = runs["started_at"].dropna() if "started_at" in runs else pd.Series([], dtype=object)
    wall = runs["wall_time_s"].sum() if "wall_time_s" in runs and len(runs) else float("nan")
    items = [
        ("campaign", _esc(manifest.get("campaign", "?"))),
        ("spec source", f"<code>{_esc(manifest.get('spec_source', '?'))}</code>"),
        ("spec hash", f"<code>{_esc(manifest.get('spec_hash', '?'))}</code>"),
        ("drifteval version (manifest)", _esc(manifest.get("drifteval_version", "?"))),
        ("git commit (manifest)", f"<code>{_esc(manifest.get('git_commit'))}</code>"),
        ("created at", _esc(manifest.get("created_at", "?"))),
        ("updated at", _esc(manifest.get("updated_at", "?"))),
        ("hosts of the runs", distinct("host")),
        ("git commits of the runs", f"<code>{distinct('git_commit')}</code>"),
        ("drifteval versions of the runs", distinct("drifteval_version")),
        ("spec hashes of the runs", f"<code>{distinct('spec_hash')}</code>"),
        ("runs started", f"{_when(started.min())} to {_when(started.max())}"
                         if len(started) else "–"),
        ("total run wall time", _duration(wall)),
        ("report generated", f"{datetime.now(timezone.utc).isoformat(timespec='seconds')} on "
                             f"{_esc(socket.gethostname())}"),
    ]  # fmt: skip
    if manifest.get("history"):
        items.append(("spec history", f"{len(manifest['history'])} earlier spec(s) extended"))
    rows = [[f"<b>{k}</b>", v] for k, v in items]
    return _table(["item", "value"], rows, [False, False])


def _table_one(t1: pd.DataFrame) -> str:
    header = ["V<sub>ref</sub> [m/s]", "controller", "median " + METRIC_NAMES["mean_abs_lat_err_m"],
              "median " + METRIC_NAMES["max_abs_lat_err_m"], "N<sub>|β|max &gt; 10°</sub>",
              "N<sub>depart</sub>", "ok", "failed", "done", "expected"]  # fmt: skip
    rows, groups, last_v = [], set(), None
    for i, r in enumerate(t1.itertuples(index=False)):
        if last_v is not None and r.v_ref_mps != last_v:
            groups.add(i)
        rows.append([_num(r.v_ref_mps, 0) if r.v_ref_mps != last_v else "", _ctrl(r.controller),
                     _num(r.median_mean_abs_lat_err_m), _num(r.median_max_abs_lat_err_m),
                     str(r.n_beta_over_10deg), str(r.n_departed), str(r.n_ok), str(r.n_failed),
                     str(r.n_done), str(r.n_expected)])  # fmt: skip
        last_v = r.v_ref_mps
    return _table(header, rows, [True, False] + [True] * 8, groups)


def _ci_table(ci: pd.DataFrame) -> str:
    metrics = list(stats.BOX_METRICS)
    header = ["V<sub>ref</sub> [m/s]", "controller", "n"] + [
        f"median {METRIC_NAMES[m]} [95% CI]" for m in metrics]
    rows, groups, last_v = [], set(), None
    keys = ci[["v_ref_mps", "controller"]].drop_duplicates()
    keys = keys.assign(_o=keys["controller"].map({"mpc": 0, "esc": 1}).fillna(9))
    for i, (v, c) in enumerate(keys.sort_values(["v_ref_mps", "_o", "controller"])
                               [["v_ref_mps", "controller"]].itertuples(index=False)):
        sel = ci[(ci.v_ref_mps == v) & (ci.controller == c)].set_index("metric")
        cells = []
        for m in metrics:
            if m not in sel.index:
                cells.append("–")
                continue
            r = sel.loc[m]
            d = 1 if m.endswith("_deg") else 3
            cells.append(f"{_num(r['median'], d)} "
                         f"[{_num(r['ci_low'], d)}, {_num(r['ci_high'], d)}]")
        if last_v is not None and v != last_v:
            groups.add(i)
        n = int(sel["n"].max()) if len(sel) else 0
        rows.append([_num(v, 0) if v != last_v else "", _ctrl(c), str(n)] + cells)
        last_v = v
    return _table(header, rows, [True, False, True] + [True] * len(metrics), groups)


def _paired_table(pt: pd.DataFrame) -> str:
    header = ["V<sub>ref</sub> [m/s]", "metric", "pairs", "non-zero", "median MPC − ESC [m]",
              "MPC lower", "W", "p (two-sided)", "note"]  # fmt: skip
    rows, groups, last_v = [], set(), None
    for i, r in enumerate(pt.itertuples(index=False)):
        if last_v is not None and r.v_ref_mps != last_v:
            groups.add(i)
        p = r.p_value
        p_txt = _p(p)
        if math.isfinite(p) and p < 0.05:
            p_txt = f'<span class="sig">{p_txt}</span>'
        rows.append([_num(r.v_ref_mps, 0) if r.v_ref_mps != last_v else "",
                     METRIC_NAMES.get(r.metric, _esc(r.metric)), str(r.n_pairs), str(r.n_nonzero),
                     f"{r.median_diff:+.3f}" if math.isfinite(r.median_diff) else "–",
                     f"{r.n_a_lower} of {r.n_pairs}", _num(r.W, 1), p_txt, _esc(r.note)])
        last_v = r.v_ref_mps
    return _table(header, rows, [True, False, True, True, True, True, True, True, False], groups)


def _outlier_figures(folder: Path, runs: pd.DataFrame, top: pd.DataFrame,
                     files_dir: Path) -> dict[str, dict[str, str]]:  # fmt: skip
    """Trace figure of each outlier (and an overlay with the other controller on the same ice
    set and speed, when both traces exist) into ``files_dir``: run_id -> {kind: file name}."""
    import matplotlib.pyplot as plt

    from drifteval.campaign.store import CampaignStore
    from drifteval.plots.compare import plot_runs
    from drifteval.plots.road import save_figure
    from drifteval.plots.trace import plot_trace
    from drifteval.sim.closed_loop import read_trace

    store = CampaignStore(folder)
    if files_dir.is_dir():  # figures of an earlier report of this name, not of this one
        for old in files_dir.glob("*.png"):
            if _FIGURE_NAME.match(old.name):
                old.unlink()
    out: dict[str, dict[str, str]] = {}
    written: set[str] = set()  # one overlay per (speed, ice set)
    for r in top.itertuples(index=False):
        path = store.trace_path(r.run_id)
        if not path.is_file():
            continue
        try:
            trace, scenario = read_trace(path)
        except Exception:  # noqa: BLE001 - an unreadable trace only loses its figure
            continue
        files: dict[str, str] = {}
        title = (f"{str(r.controller).upper()}, ice set {r.ice_set}, "
                 f"{r.v_ref_mps:g} m/s ({r.run_id})")
        fig = plot_trace(trace, scenario, title=title)
        save_figure(fig, files_dir / f"{r.run_id}.png")
        plt.close(fig)
        files["trace"] = f"{files_dir.name}/{r.run_id}.png"
        partner = runs[(runs.v_ref_mps == r.v_ref_mps) & (runs.ice_set == r.ice_set)
                       & (runs.controller != r.controller)]  # fmt: skip
        traces = {str(r.controller).upper(): trace}
        for p in partner.itertuples(index=False):
            pp = store.trace_path(p.run_id)
            if pp.is_file():
                try:
                    traces[str(p.controller).upper()] = read_trace(pp)[0]
                except Exception:  # noqa: BLE001
                    pass
        if len(traces) > 1:
            order = sorted(traces, key=lambda k: {"MPC": 0, "ESC": 1}.get(k, 9))
            pair_name = f"pair_{r.v_ref_mps:g}mps_set{r.ice_set}.png"
            if pair_name not in written:
                fig = plot_runs({k: traces[k] for k in order}, scenario, layout="s2",
                                title=f"ice set {r.ice_set}, {r.v_ref_mps:g} m/s")
                save_figure(fig, files_dir / pair_name)
                plt.close(fig)
                written.add(pair_name)
            files["pair"] = f"{files_dir.name}/{pair_name}"
        out[r.run_id] = files
    return out


def _outlier_table(top: pd.DataFrame, figures: dict[str, dict[str, str]]) -> str:
    header = ["run", "controller", "V<sub>ref</sub> [m/s]", "ice set",
              "ice patches<br>(start+length, m)",
              METRIC_NAMES["max_abs_lat_err_m"], METRIC_NAMES["mean_abs_lat_err_m"],
              METRIC_NAMES["max_abs_beta_deg"], "departed", "status", "figures"]  # fmt: skip
    rows = []
    for _, r in top.iterrows():
        links = figures.get(r["run_id"], {})
        parts = []
        if "trace" in links:
            parts.append(f'<a href="{_esc(links["trace"])}">trace</a>')
        if "pair" in links:
            parts.append(f'<a href="{_esc(links["pair"])}">both controllers</a>')
        rows.append([f"<code>{_esc(r['run_id'])}</code>", _ctrl(r["controller"]),
                     _num(r["v_ref_mps"], 0), _esc(r["ice_set"]),
                     "<br>".join(f'<span class="nowrap">{_esc(x)}</span>'
                                 for x in stats.patch_summary(r).split(", ")),
                     _num(r["max_abs_lat_err_m"]), _num(r["mean_abs_lat_err_m"]),
                     _num(r["max_abs_beta_deg"], 1), "yes" if bool(r.get("departed")) else "no",
                     _esc(r.get("status")),
                     f'<span class="nowrap">{" · ".join(parts) or "no trace stored"}</span>'])
    return _table(header, rows, [False, False, True, True, False, True, True, True, False, False,
                                 False])  # fmt: skip


def _failed_table(runs: pd.DataFrame) -> str:
    bad = runs[runs["status"] != "ok"] if len(runs) else runs
    if not len(bad):
        return "<p>None: every finished run ended with status <code>ok</code>.</p>"
    rows = [[f"<code>{_esc(r['run_id'])}</code>", _ctrl(r["controller"]), _num(r["v_ref_mps"], 0),
             _esc(r["ice_set"]), _esc(r["status"]), _esc(r.get("message") or r.get("error") or "")]
            for _, r in bad.iterrows()]  # fmt: skip
    return _table(["run", "controller", "V<sub>ref</sub> [m/s]", "ice set", "status", "message"],
                  rows, [False, False, True, True, False, False])  # fmt: skip


# -- the page ------------------------------------------------------------------------------------


def build_report(folder: str | Path, out: str | Path, n_outliers: int = N_OUTLIERS,
                 trace_figures: bool = True) -> Path:  # fmt: skip
    """Write the HTML report of the campaign folder ``folder`` to ``out`` (and the outliers'
    trace figures to ``<out stem>_files/``). Returns ``out``."""
    from drifteval.plots import campaign as cplots

    folder, out = Path(folder), Path(out)
    manifest = stats.load_manifest(folder)
    runs = stats.load_runs(folder)
    t1 = stats.table_one(folder)
    ok = stats.ok_runs(runs)
    name = manifest.get("campaign", folder.name)
    desc = (manifest.get("spec") or {}).get("campaign", {}).get("description", "")
    n_done, n_expected = int(t1["n_done"].sum()), int(t1["n_expected"].sum())
    complete = n_done == n_expected
    badge = (f'<span class="badge complete">complete: {n_done} of {n_expected} runs</span>'
             if complete else
             f'<span class="badge partial">PARTIAL: {n_done} of {n_expected} runs</span>')
    statuses = runs["status"].value_counts().to_dict() if len(runs) else {}
    status_txt = ", ".join(f"{v} {_esc(k)}" for k, v in sorted(statuses.items())) or "none"

    parts = [f"<h1>Campaign <code>{_esc(name)}</code></h1>",
             f'<p class="sub">{_esc(desc)}</p>' if desc else "",
             f"<p>{badge} &nbsp; finished runs by status: {status_txt}. Statistics are over the "
             f"runs with status <code>ok</code> (as Table I); failed runs are listed at the end."
             f"</p>"]  # fmt: skip

    parts.append("<h2>Table I</h2>")
    parts.append('<p class="note">Medians over the runs of each speed and controller of the '
                 "time-averaged and the maximum lateral error from the centre of the right lane, "
                 "and the counts of runs with max |β| above 10° and of lane departures "
                 "(max |e − e<sub>ref</sub>| &gt; 1.85 m), as in the paper's Table I.</p>")
    parts.append(_table_one(t1))

    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    parts.append("<h2>Distributions</h2>")
    figs = [_figure(cplots.plot_boxes(runs, v),
                    f"V<sub>ref</sub> = {v:g} m/s: box plots per controller (box: quartiles, "
                    f"line: median, whiskers: 1.5 IQR, circles: outliers, counted under each "
                    f"box). Dotted: the 1.85 m lane bound.") for v in speeds]  # fmt: skip
    parts.append(f'<div class="figs">{"".join(figs)}</div>' if figs else "<p>No ok runs.</p>")
    if len(speeds) > 1:
        parts.append(_figure(cplots.plot_boxes_by_speed(runs),
                             "All speeds side by side. A logarithmic axis means the values span "
                             "more than a factor 30.", width_px=460))  # fmt: skip

    parts.append("<h2>Medians with bootstrap 95% confidence intervals</h2>")
    parts.append(f'<p class="note">Percentile bootstrap of the median, {stats.N_RESAMPLES} '
                 f"resamples, fixed seed ({stats.SEED}); over the ok runs of each speed and "
                 "controller. Non-overlapping intervals are a conservative sign of a real "
                 "difference; the paired tests below use the pairing by ice set and are more "
                 "sensitive.</p>")  # fmt: skip
    parts.append(_ci_table(stats.median_ci_table(runs)))

    ctrls = set(ok["controller"]) if len(ok) else set()
    parts.append("<h2>Paired tests: MPC vs ESC on the same ice sets</h2>")
    if {"mpc", "esc"} <= ctrls:
        parts.append('<p class="note">Per speed, the ice sets where both controllers\' runs are '
                     "ok are paired; Wilcoxon signed-rank test of the differences MPC − ESC "
                     "(two-sided, zero differences dropped). A negative median difference means "
                     f"MPC has the smaller error. With fewer than {stats.MIN_PAIRS} non-zero "
                     "differences no two-sided p-value can fall below 0.05, so the test is not "
                     "run. Bold: p &lt; 0.05 (not corrected for the number of tests).</p>")
        parts.append(_paired_table(stats.paired_tests(runs)))
        parts.append('<div class="figs">'
                     + _figure(cplots.plot_paired(runs),
                               "Max lateral error of MPC against ESC on the same ice set: "
                               "points below the diagonal are ice sets where MPC did better.")
                     + "".join(_figure(cplots.plot_vs_patch_length(runs, axle),
                                       f"Max lateral error (whole run) against the length of the "
                                       f"{axle}{' axles' if axle == 'both' else '-axle'} ice "
                                       f"patch." + (" The paper traces MPC's departures at 25 m/s "
                                                    "to rear patches longer than 14 m."
                                                    if axle == "rear" else ""))
                               for axle in stats.patch_axles(runs))
                     + "</div>")  # fmt: skip
    else:
        parts.append("<p>Needs runs of both <code>mpc</code> and <code>esc</code>.</p>")

    parts.append(f"<h2>Outliers: the {n_outliers} largest max lateral errors</h2>")
    top = stats.outliers(runs, n_outliers)
    figures: dict[str, dict[str, str]] = {}
    if trace_figures and len(top):
        files_dir = out.parent / f"{out.stem}_files"
        figures = _outlier_figures(folder, runs, top, files_dir)
    parts.append('<p class="note">Any status. Links open the run\'s trace (states and inputs '
                 "against s, ice shaded) and the same ice set and speed driven by the other "
                 f"controller; the figures are in <code>{_esc(out.stem)}_files/</code> next to "
                 "this page.</p>")
    parts.append(_outlier_table(top, figures) if len(top) else "<p>No runs.</p>")

    parts.append("<h2>Failed runs</h2>")
    parts.append(_failed_table(runs))

    parts.append("<h2>Provenance</h2>")
    parts.append(_provenance(manifest, runs))
    parts.append("<h2>Spec</h2>")
    parts.append(f"<pre>{_esc(manifest.get('spec_text', ''))}</pre>")

    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>drifteval report: {_esc(name)}</title><style>{CSS}</style></head>"
            f"<body>\n{chr(10).join(p for p in parts if p)}\n</body></html>\n")  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    from drifteval.campaign.store import atomic_write_bytes

    atomic_write_bytes(out, page.encode("utf-8"))
    return out
