"""The campaign report: one self-contained HTML page from a results folder, for any arms.

Sections: what was run (completeness ``n_done`` of ``n_expected``, run statuses, the arms and
the baseline); for an ``[estimate]`` campaign its estimate (the table ``drifteval estimate``
prints, its warnings, and the stage-by-stage figure of :mod:`drifteval.plots.estimate`, also
written to ``<report stem>_files/estimate.png``), for a ``[search]`` campaign its worst sets (the
runs ``drifteval failures`` lists, with their parameters, and the command that exports them),
each saying that the tables after it are over chosen sets, not a sample; the summary table of
the campaign's kind (S1, S2: the paper's Table I; S3: collisions with the oncoming car) with
each count's share of the counted runs and its exact (Clopper-Pearson) 95% interval, box plots
per speed, medians with bootstrap 95% confidence intervals, paired Wilcoxon tests of every arm
against the baseline on the same units with Holm-corrected p-values, the paired and patch-length (S3: oncoming-car parameter) figures,
McNemar's exact tests of the counted events on the same pairs (the discordant pairs b and c
shown, Holm-corrected as their own family), the outlier runs with links to their trace
figures, the failed runs (those the controller or the plant ended, counted, and the lost ones,
left out), provenance (manifest and run rows) and the spec. Arms, baseline, units and run
outcomes are those of :mod:`drifteval.analysis.stats`: every statistic is over the ok and the
ended runs (:func:`drifteval.analysis.stats.counted_runs`), and the page shows per arm the runs
by status and marks the ended ones wherever they are counted.

Python only gathers plain dicts and lists (:func:`report_context`); the Jinja2 template
``templates/report.html.j2`` (autoescaped) holds every word and the layout, and inlines
``templates/report.css``. Figures are embedded as base64 PNG, so the page is one file; the
outliers' trace figures are separate PNGs in ``<report stem>_files/`` next to the page, linked
relatively (a missing folder only breaks those links).

The report reads the folder only: a controller the spec names by an import path is code and is
not imported for it (:func:`build_report` says so on stderr, once).
"""

from __future__ import annotations

import base64
import io
import math
import re
import socket
import sys
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from drifteval.analysis import stats
from drifteval.campaign.aggregate import ENDED_STATUSES
from drifteval.campaign.store import utc_now

N_OUTLIERS = 10
TEMPLATES = Path(__file__).with_name("templates")
# trace figures of an earlier report of this name (also the pair_* names of reports before arms)
_FIGURE_NAME = re.compile(r"^((arms_)?[0-9a-f]{16}|pair_[0-9.]+mps_set[0-9]+)\.png$")
_FLAG_COLUMNS = {"s1": "departed", "s2": "departed", "s3": "collided"}
# the estimate's fields a chain without a completed stage has none of
_NOT_STARTED = {"failures": 0, "max_weight_share": math.nan, "plain_mc_runs": math.nan,
                "interval": "no stage has run yet", "warnings": []}


# -- formatting, as template filters -------------------------------------------------------------


def _finite(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _formatted(value: Any, spec: str) -> str:
    """``value`` in the format ``spec``, "–" where it is no finite number."""
    x = _finite(value)
    return "–" if x is None else format(x, spec)


def _num(value: Any, digits: int = 3) -> str:
    return _formatted(value, f".{digits}f")


def _speed(value: Any) -> str:
    return _formatted(value, "g")


def _signed(value: Any, digits: int = 3) -> str:
    return _formatted(value, f"+.{digits}f")


def _percent(value: Any) -> str:
    """A share as per cent: one decimal from 1% up, else two significant digits (a small
    interval bound is not rounded to 0)."""
    x = _finite(value)
    if x is None:
        return "–"
    pct = 100.0 * x
    if pct == 0.0:
        return "0%"
    return f"{pct:.1f}%" if pct >= 1.0 else f"{pct:.2g}%"


def _sig(value: Any, digits: int = 3) -> str:
    """A probability, a ratio or a difference to ``digits`` significant digits."""
    return _formatted(value, f".{digits}g")


def _count(value: Any) -> str:
    """A number of runs, rounded, with thousands separated."""
    return _formatted(value, ",.0f")


def _p(value: Any) -> str:
    p = _finite(value)
    if p is None:
        return "–"
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _when(stamp: Any) -> str:
    try:
        return pd.Timestamp(stamp).isoformat(timespec="seconds")
    except (TypeError, ValueError):
        return str(stamp)


def _duration(seconds: Any) -> str:
    x = _finite(seconds)
    if x is None:
        return "–"
    return f"{x / 3600:.2f} h" if x >= 3600 else f"{x / 60:.1f} min"


def _text(value: Any) -> str:
    """A cell of free text: None and NaN are empty."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return str(value)


def _digits(metric: str) -> int:
    return 1 if metric.endswith("_deg") else 3


def _png(fig) -> bytes:
    """``fig`` as PNG at 200 dpi (as :func:`drifteval.plots.road.save_figure` writes it),
    closed."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=200)
    plt.close(fig)
    return buf.getvalue()


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _png_data_uri(fig) -> str:
    return _data_uri(_png(fig))


# -- sections ------------------------------------------------------------------------------------


def _by_speed(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mark the first row of each speed (``first``), where the table draws a group line."""
    last = None
    for rec in records:
        rec["first"] = rec["v_ref_mps"] != last
        last = rec["v_ref_mps"]
    return records


def _summary(t1: pd.DataFrame, arms: list[str]) -> dict[str, Any]:
    skip = {"v_ref_mps", "arm", "controller"}
    if {"n_ended", "n_lost"} <= set(t1.columns):
        skip.add("n_failed")  # = n_ended + n_lost, both shown
    shares = {c: stats.proportion_columns(c) for c in stats.COUNT_COLUMNS
              if stats.proportion_columns(c)[0] in t1}  # count -> its share, low, high
    shown = {name for names in shares.values() for name in names}  # in the count's cell
    columns = [c for c in t1.columns if c not in skip and c not in shown]
    rank = {a: i for i, a in enumerate(arms)}
    t1 = t1.assign(_rank=t1["arm"].map(rank)).sort_values(["v_ref_mps", "_rank"], kind="stable")
    rows = []
    for _, r in t1.iterrows():
        cells = []
        for c in columns:
            cell = {"key": c, "value": r[c]}
            if c in shares:
                share, low, high = shares[c]
                cell.update(share=r[share], lo=r[low], hi=r[high])
            cells.append(cell)
        rows.append({"v_ref_mps": float(r["v_ref_mps"]), "arm": str(r["arm"]), "cells": cells})
    return {"columns": columns, "rows": _by_speed(rows)}


def _ci_rows(ci: pd.DataFrame, metrics: list[str]) -> list[dict[str, Any]]:
    rows = []
    for (v, arm), sel in ci.groupby(["v_ref_mps", "arm"], sort=False):
        sel = sel.set_index("metric")
        cells = [{"median": sel.loc[m, "median"], "lo": sel.loc[m, "ci_low"],
                  "hi": sel.loc[m, "ci_high"], "digits": _digits(m)} if m in sel.index else None
                 for m in metrics]
        n_ended = int(sel["n_ended"].max()) if "n_ended" in sel else 0
        rows.append({"v_ref_mps": float(v), "arm": str(arm), "n": int(sel["n"].max()),
                     "n_ended": n_ended, "cells": cells})
    return _by_speed(rows)


def _paired(pt: pd.DataFrame) -> dict[str, Any]:
    reject = f"reject_holm_{stats.ALPHA:g}"
    rows = [{"v_ref_mps": float(r["v_ref_mps"]), "arm": str(r["arm"]), "metric": r["metric"],
             "n_pairs": int(r["n_pairs"]), "n_nonzero": int(r["n_nonzero"]),
             "n_arm_ended": int(r["n_arm_ended"]), "n_baseline_ended": int(r["n_baseline_ended"]),
             "n_lost_pairs": int(r["n_lost_pairs"]),
             "median_diff": r["median_diff"], "n_arm_lower": int(r["n_arm_lower"]), "W": r["W"],
             "p": r["p_value"], "p_holm": r["p_holm"], "reject": bool(r[reject]),
             "note": r["note"]} for _, r in pt.iterrows()]
    return {"rows": _by_speed(rows), "n_tests": int(pt["p_value"].notna().sum()),
            "n_rows": len(pt), "n_speeds": int(pt["v_ref_mps"].nunique()),
            "n_arms": int(pt["arm"].nunique()), "n_metrics": int(pt["metric"].nunique())}


def _paired_events(pe: pd.DataFrame) -> dict[str, Any]:
    reject = f"reject_holm_{stats.ALPHA:g}"
    rows = [{"v_ref_mps": float(r["v_ref_mps"]), "arm": str(r["arm"]), "event": r["event"],
             "n_pairs": int(r["n_pairs"]), "n_arm_ended": int(r["n_arm_ended"]),
             "n_baseline_ended": int(r["n_baseline_ended"]),
             "n_lost_pairs": int(r["n_lost_pairs"]), "n_arm_events": int(r["n_arm_events"]),
             "n_baseline_events": int(r["n_baseline_events"]), "b": int(r["b_arm_only"]),
             "c": int(r["c_baseline_only"]), "p": r["p_value"], "p_holm": r["p_holm"],
             "reject": bool(r[reject]), "note": r["note"]} for _, r in pe.iterrows()]
    return {"rows": _by_speed(rows), "n_tests": int(pe["p_holm"].notna().sum()),
            "n_rows": len(pe)}


def _outlier_figures(folder: Path, runs: pd.DataFrame, top: pd.DataFrame, files_dir: Path,
                     kind: str, arms: list[str]) -> dict[str, dict[str, str]]:
    """Trace figure of each outlier and, when other arms' traces of the same unit exist, an
    overlay of every arm's run there (in the order ``arms``), into ``files_dir``: run_id ->
    {"trace" | "arms": file name}."""
    import matplotlib.pyplot as plt

    from drifteval.campaign.store import CampaignStore
    from drifteval.plots.compare import plot_runs
    from drifteval.plots.road import save_figure
    from drifteval.plots.trace import plot_trace
    from drifteval.sim.closed_loop import read_trace

    def load(run_id: str):
        path = store.trace_path(run_id)
        try:
            return read_trace(path, run_id=run_id) if path.is_file() else None
        except Exception:  # noqa: BLE001 - an unreadable trace only loses its figure
            return None

    store = CampaignStore(folder)
    if files_dir.is_dir():
        for old in files_dir.glob("*.png"):
            if _FIGURE_NAME.match(old.name):
                old.unlink()
    keys = ["v_ref_mps"] + stats.pair_keys(runs)
    overlays: dict[tuple, str] = {}  # one overlay per unit
    out: dict[str, dict[str, str]] = {}
    for _, r in top.iterrows():
        loaded = load(r["run_id"])
        if loaded is None:
            continue
        trace, scenario = loaded
        fig = plot_trace(trace, scenario, title=f"{r['arm']}, ice set {r['ice_set']}, "
                         f"{r['v_ref_mps']:g} m/s ({r['run_id']})")
        save_figure(fig, files_dir / f"{r['run_id']}.png")
        plt.close(fig)
        files = {"trace": f"{files_dir.name}/{r['run_id']}.png"}
        unit = tuple(r[k] for k in keys)
        if unit not in overlays:
            same = (runs[keys] == pd.Series(r[keys])).all(axis=1) & (runs["arm"] != r["arm"])
            traces = {str(r["arm"]): trace}
            for _, p in runs[same].iterrows():
                other = load(p["run_id"])
                if other is not None:
                    traces[str(p["arm"])] = other[0]
            if len(traces) > 1:
                name = f"arms_{r['run_id']}.png"
                traces = {a: traces[a] for a in arms if a in traces}
                fig = plot_runs(traces, scenario, layout="s1" if kind == "s1" else "s2",
                                title=f"ice set {r['ice_set']}, {r['v_ref_mps']:g} m/s")
                save_figure(fig, files_dir / name)
                plt.close(fig)
                overlays[unit] = f"{files_dir.name}/{name}"
        if unit in overlays:
            files["arms"] = overlays[unit]
        out[str(r["run_id"])] = files
    return out


def _outliers(folder: Path, out: Path, runs: pd.DataFrame, kind: str, arms: list[str], n: int,
              trace_figures: bool) -> dict[str, Any]:
    metric, largest = stats.OUTLIER_METRIC[kind]
    top = stats.outliers(runs, n, metric, largest)
    figures = {}
    if trace_figures and len(top):
        figures = _outlier_figures(folder, runs, top, out.parent / f"{out.stem}_files", kind,
                                   arms)
    others = stats.other_columns(runs)
    metrics = [metric] + [m for m in stats.KIND_BOX_METRICS[kind] if m != metric]
    flag = _FLAG_COLUMNS[kind]
    outcomes = stats.outcome(top).to_numpy()
    rows = []
    for k, (_, r) in enumerate(top.iterrows()):
        where = (stats.other_summary(r, others) if kind == "s3" else stats.patch_summary(r))
        rows.append({"run_id": str(r["run_id"]), "arm": str(r["arm"]),
                     "v_ref_mps": float(r["v_ref_mps"]), "ice_set": r["ice_set"],
                     "where": [w for w in where.split(", ") if w],
                     "values": [{"value": r.get(m), "digits": _digits(m)} for m in metrics],
                     "flag": bool(r.get(flag)) if _finite(r.get(flag)) is not None else False,
                     "status": _text(r.get("status")), "outcome": outcomes[k],
                     "links": figures.get(str(r["run_id"]), {})})
    return {"n": n, "metric": metric, "largest": largest, "metrics": metrics, "flag": flag,
            "rows": rows}


def _failed(runs: pd.DataFrame) -> dict[str, list[dict[str, Any]]]:
    """The finished runs whose status is not ok: ``ended`` (counted in every statistic, with
    their metrics) and ``lost`` (left out)."""
    bad = runs[runs["status"] != "ok"] if len(runs) else runs
    outcomes = stats.outcome(bad).to_numpy()
    metric = "max_abs_lat_err_m"
    out: dict[str, list[dict[str, Any]]] = {"ended": [], "lost": []}
    for k, (_, r) in enumerate(bad.iterrows()):
        out["ended" if outcomes[k] == "ended" else "lost"].append({
            "run_id": str(r["run_id"]), "arm": str(r["arm"]),
            "controller": _text(r.get("controller")), "v_ref_mps": float(r["v_ref_mps"]),
            "ice_set": r["ice_set"], "status": _text(r["status"]),
            "max_abs_lat_err_m": r.get(metric),
            "departed": bool(r.get("departed")) if _finite(r.get("departed")) is not None
            else None,
            "message": _text(r.get("message")) or _text(r.get("error"))})
    return out


def _by_status(frame: pd.DataFrame, lost: bool = False) -> list[dict[str, Any]]:
    """``[{"status", "n"}]`` of ``frame``'s rows, most first; ``lost`` rows of a status that
    ends a run with metrics are ``<status> without metrics`` (as in the Table I title)."""
    if not len(frame):
        return []
    status = frame["status"].fillna("no status")
    if lost:
        ended = status.isin(ENDED_STATUSES)
        status = status.where(~ended, status + " without metrics")
    counts = status.value_counts()
    return [{"status": str(k), "n": int(v)}
            for k, v in sorted(counts.items(), key=lambda kv: (-kv[1], str(kv[0])))]


def _provenance(manifest: dict[str, Any], runs: pd.DataFrame) -> list[dict[str, Any]]:
    def distinct(column: str) -> str:
        if column not in runs or not len(runs):
            return "–"
        return ", ".join(sorted({str(v) for v in runs[column].dropna()})) or "–"

    started = runs["started_at"].dropna() if "started_at" in runs else pd.Series([], dtype=object)
    wall = runs["wall_time_s"].sum() if "wall_time_s" in runs and len(runs) else math.nan
    items = [
        ("campaign", manifest.get("campaign", "?"), False),
        ("spec source", manifest.get("spec_source", "?"), True),
        ("spec hash", manifest.get("spec_hash", "?"), True),
        ("drifteval version (manifest)", manifest.get("drifteval_version", "?"), False),
        ("git commit (manifest)", manifest.get("git_commit"), True),
        ("created at", manifest.get("created_at", "?"), False),
        ("updated at", manifest.get("updated_at", "?"), False),
        ("hosts of the runs", distinct("host"), False),
        ("git commits of the runs", distinct("git_commit"), True),
        ("drifteval versions of the runs", distinct("drifteval_version"), False),
        ("spec hashes of the runs", distinct("spec_hash"), True),
        ("runs started", f"{_when(started.min())} to {_when(started.max())}"
                         if len(started) else "–", False),
        ("total run wall time", _duration(wall), False),
        ("report generated", f"{utc_now()} on {socket.gethostname()}", False),
    ]
    if "vehicle_preset" in runs:
        items.insert(11, ("vehicle presets of the runs", distinct("vehicle_preset"), False))
    if manifest.get("history"):
        items.append(("spec history", f"{len(manifest['history'])} earlier spec(s) extended",
                      False))
    return [{"label": k, "value": _text(v), "code": c} for k, v, c in items]


def _arms(arms: list[str], baseline: str, runs: pd.DataFrame,
          t1: pd.DataFrame) -> list[dict[str, Any]]:
    """Per arm its controllers and its finished runs by outcome: ok, ended (by the controller
    or the plant; counted, by status) and lost (left out, by status)."""
    out = []
    outcomes = stats.outcome(runs) if len(runs) else pd.Series([], dtype=object)
    for a in arms:
        sel = (runs["arm"] == a).to_numpy() if len(runs) else []
        mine = runs[sel] if len(runs) else runs
        kinds = outcomes[sel] if len(runs) else outcomes
        refs = sorted({str(c) for c in mine["controller"].dropna()}) if "controller" in mine else []
        if not refs and "controller" in t1:  # nothing finished yet: the table knows the grid
            refs = sorted({str(c) for c in t1.loc[t1["arm"] == a, "controller"].dropna()})
        ended = mine[(kinds == "ended").to_numpy()] if len(mine) else mine
        lost = mine[(kinds == "lost").to_numpy()] if len(mine) else mine
        out.append({"name": a, "controllers": refs,
                    "baseline": a == baseline, "n_done": len(mine),
                    "n_ok": int((kinds == "ok").sum()) if len(mine) else 0,
                    "n_ended": len(ended), "ended": _by_status(ended),
                    "n_lost": len(lost), "lost": _by_status(lost, lost=True)})
    return out


def _estimate(folder: Path, out: Path, campaign, colours: dict[str, str]) -> dict[str, Any]:
    """The section of an [estimate] campaign: the table of
    :func:`~drifteval.analysis.adaptive.estimate_rows` (what ``drifteval estimate`` prints),
    its warnings, and the figure of :mod:`drifteval.plots.estimate`, embedded and written to
    ``<out stem>_files/estimate.png``; ``error`` instead where the stages cannot be replayed
    (a lost run)."""
    from drifteval.analysis import adaptive
    from drifteval.campaign.store import CampaignStore, atomic_write_bytes
    from drifteval.plots.estimate import plot_estimate

    est = campaign.estimate
    section = {"event": " or ".join(campaign.failure.events), "method": est.method,
               "driving": est.arm, "arms": list(est.arms), "runs_per_stage": est.runs_per_stage,
               "elite_fraction": est.elite_fraction,
               "target_rel_halfwidth": est.target_rel_halfwidth, "max_runs": est.max_runs,
               "error": None, "rows": [], "warnings": [], "figure": None}
    store = CampaignStore(folder)
    try:
        rows = adaptive.estimate_rows(campaign, adaptive.advance(campaign, store))
        stages = adaptive.chain_stages(campaign, store)
    except (adaptive.AdaptiveError, ValueError) as err:
        section["error"] = str(err)
        return section
    for r in rows:
        where = f"{_speed(r['v_ref_mps'])} m/s" + (f", {r['grid_point']}" if r["grid_point"]
                                                  else "")
        section["warnings"] += [{"arm": r["arm"], "where": where, "text": w}
                                for w in r.get("warnings") or ()]
        section["rows"].append({**_NOT_STARTED, **r, "driving": r["arm"] == est.arm})
    section["grid"] = any(r["grid_point"] for r in rows)
    section["chains"] = [{"v_ref_mps": c.chain.v_ref_mps, "grid_point": c.chain.grid_point,
                          "stages": len(c.stages),
                          "exploring": sum(s.record.kind == "explore" for s in c.stages)}
                         for c in stages]
    _by_speed(section["rows"])
    fig = plot_estimate(stages, campaign.failure.events, colours=colours,
                        title=f"{campaign.name}: P({section['event']}) stage by stage, "
                              "95 % intervals")
    png, files_dir = _png(fig), out.parent / f"{out.stem}_files"
    files_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(files_dir / "estimate.png", png)
    section["figure"] = {"src": _data_uri(png), "file": f"{files_dir.name}/estimate.png"}
    return section


def _worst_sets(folder: Path, campaign) -> dict[str, Any]:
    """The section of a [search] campaign: the runs with a negative failure margin and the
    closest calls, lowest margin first, with their parameters
    (:func:`~drifteval.analysis.failures.ranked_runs`, what ``drifteval failures`` lists), the
    points searched per chain, and the command that exports them as fixed sets."""
    from drifteval.analysis.failures import CLOSEST, ranked_runs
    from drifteval.campaign.store import CampaignStore
    from drifteval.plots.estimate import margin_scale

    ranked = ranked_runs(campaign, CampaignStore(folder), closest=sys.maxsize)  # every run
    listed = [r for r in ranked if r["failed"]] + [r for r in ranked if not r["failed"]][:CLOSEST]
    scale, unit = margin_scale(campaign.failure.events)
    names = list(listed[0]["parameters"]) if listed else []
    chains: dict[tuple, dict[str, Any]] = {}
    for r in ranked:
        key = (r["v_ref_mps"], r["grid_point"])
        chain = chains.setdefault(key, {"v_ref_mps": r["v_ref_mps"], "grid_point": key[1],
                                        "points": 0, "failed": 0, "lowest": r["margin"] * scale})
        chain["points"] += 1
        chain["failed"] += int(r["failed"])
    return {"arm": campaign.search.arm, "method": campaign.search.method,
            "runs": campaign.search.runs, "event": " or ".join(campaign.failure.events),
            "unit": unit, "closest": CLOSEST, "parameters": names,
            "n_failed": sum(r["failed"] for r in listed),
            "chains": sorted(chains.values(), key=lambda c: (c["v_ref_mps"], c["grid_point"])),
            "rows": [{**r, "margin": r["margin"] * scale,
                      "values": [r["parameters"].get(n) for n in names]} for r in listed],
            "export": f"drifteval failures {folder} --export worst.toml"}


def _adaptive_campaign(folder: Path, manifest: dict[str, Any]):
    """The campaign of a folder whose spec has [estimate] or [search] (with the points run so
    far); None for any other, whose page has neither section."""
    from drifteval.campaign.folder import load_folder_campaign

    spec = manifest.get("spec") or {}
    if "estimate" not in spec and "search" not in spec:
        return None
    return load_folder_campaign(folder, check_controllers=False)


# -- the page ------------------------------------------------------------------------------------


def report_context(folder: str | Path, out: str | Path, n_outliers: int = N_OUTLIERS,
                   trace_figures: bool = True) -> dict[str, Any]:
    """Everything the template shows of the campaign folder ``folder``, as plain dicts, lists,
    strings and numbers (figures as data URIs); writes the outliers' trace figures to
    ``<out stem>_files/`` when ``trace_figures``."""
    from drifteval.plots import campaign as cplots

    folder, out = Path(folder), Path(out)
    manifest = stats.load_manifest(folder)
    runs = stats.load_runs(folder)
    t1 = stats.with_exact_intervals(stats.table_one(folder))
    kind = stats.campaign_kind(manifest, runs)
    arms = stats.arm_order(manifest, runs)
    arms += [a for a in dict.fromkeys(t1["arm"].astype(str)) if a not in arms]
    baseline = stats.baseline_arm(manifest, arms)
    colours = cplots.arm_colours(arms)
    counted = stats.counted_runs(runs)
    box_metrics = list(stats.KIND_BOX_METRICS[kind])
    paired_metrics = list(stats.KIND_PAIRED_METRICS[kind])
    statuses = runs["status"].value_counts().to_dict() if len(runs) else {}
    have_counted = set(counted["arm"]) if len(counted) else set()
    failed = _failed(runs)

    figures = [{**info, "src": _png_data_uri(fig)}
               for _, info, fig in cplots.campaign_figures(runs, manifest)]
    paired = paired_events = None
    if baseline in have_counted and have_counted - {baseline}:
        paired = _paired(stats.paired_tests(runs, baseline, paired_metrics, arms))
        paired_events = _paired_events(stats.paired_event_tests(
            runs, baseline, stats.KIND_EVENTS[kind], arms))
    spec = manifest.get("spec") or {}
    adaptive = _adaptive_campaign(folder, manifest)
    return {
        "name": manifest.get("campaign", folder.name),
        "description": (spec.get("campaign") or {}).get("description", ""),
        "kind": kind,
        "n_done": int(t1["n_done"].sum()), "n_expected": int(t1["n_expected"].sum()),
        "statuses": [{"status": k, "n": int(v)} for k, v in sorted(statuses.items())],
        "n_ended": len(failed["ended"]), "n_lost": len(failed["lost"]),
        "arms": _arms(arms, baseline, runs, t1),
        "colours": colours,
        "baseline": baseline,
        "baseline_given": bool((spec.get("report") or {}).get("baseline")),
        "estimate": (_estimate(folder, out, adaptive, colours)
                     if adaptive is not None and adaptive.estimate is not None else None),
        "search": (_worst_sets(folder, adaptive)
                   if adaptive is not None and adaptive.search is not None else None),
        "summary": _summary(t1, arms),
        "confidence": stats.CONFIDENCE,
        "n_resamples": stats.N_RESAMPLES, "seed": stats.SEED, "min_pairs": stats.MIN_PAIRS,
        "alpha": stats.ALPHA,
        "box_metrics": box_metrics,
        "ci_rows": _ci_rows(stats.median_ci_table(runs, box_metrics, arms), box_metrics),
        "paired_metrics": paired_metrics,
        "paired": paired,
        "paired_events": paired_events,
        "figures": figures,
        "outliers": _outliers(folder, out, runs, kind, arms, n_outliers, trace_figures),
        "files_dir": f"{out.stem}_files",
        "failed": failed,
        "provenance": _provenance(manifest, runs),
        "spec_text": manifest.get("spec_text", ""),
    }


def render_report(context: dict[str, Any]) -> str:
    """The HTML page of a :func:`report_context`."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True, keep_trailing_newline=True)
    env.filters.update(num=_num, signed=_signed, speed=_speed, pvalue=_p, percent=_percent,
                       sig=_sig, count=_count)
    return env.get_template("report.html.j2").render(**context)


def build_report(folder: str | Path, out: str | Path, n_outliers: int = N_OUTLIERS,
                 trace_figures: bool = True,
                 log: Callable[[str], None] | None = None) -> Path:
    """Write the HTML report of the campaign folder ``folder`` to ``out`` (and the outliers'
    trace figures to ``<out stem>_files/``). Returns ``out``. No import-path controller is
    imported (:class:`~drifteval.control.registry.CodeNotLoaded` if something would need one);
    ``log`` (default: stderr) gets the one-line note on the spec's import-path arms, if any."""
    from drifteval.campaign.spec import code_arms_of_spec, code_note
    from drifteval.campaign.store import atomic_write_bytes
    from drifteval.control.registry import no_import_paths

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    out = Path(out)
    note = code_note(code_arms_of_spec(stats.load_manifest(folder)))
    if note is not None:
        log(note)
    with no_import_paths():
        page = render_report(report_context(folder, out, n_outliers, trace_figures))
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, page.encode("utf-8"))
    return out
