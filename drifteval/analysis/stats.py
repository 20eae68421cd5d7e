"""Statistics of a campaign beyond the paper's Table I: arms, confidence intervals, paired tests.

Notation, used by the report and the campaign figures as well:

- an **arm** is a named (controller, options) pair of the campaign grid (``mpc``,
  ``mpc-nodrift``, ``esc``, a plugin ``mylk``); every run row names its arm in ``arm`` and its
  controller reference in ``controller``. Rows written before arms existed have no ``arm``:
  there the controller is the arm (:func:`with_arm`, applied by every function here). Arms are
  listed in the spec's grid order (:func:`arm_order`);
- the **baseline** is the arm the others are compared with (:func:`baseline_arm`);
- a **unit** is one random environment driven by every arm at a speed: the ice set (with its
  car, ``vehicle_hash``) and, in S3, the oncoming car's grid point (the ``other_*`` columns
  that vary, :func:`pair_keys`). Paired statistics compare arms unit by unit.

Input is the table of run rows of a campaign folder (:func:`load_runs`, columns of
:func:`drifteval.campaign.schema.run_schema`). As in Table I (:mod:`drifteval.campaign.aggregate`)
a failed controller is an outcome, not a missing row: every row has an :func:`outcome`,

- ``ok``: status ``ok``;
- ``ended``: the controller or the plant ended the run (status ``solver_failed``, ``diverged``
  or ``error``, :data:`~drifteval.campaign.aggregate.ENDED_STATUSES`) and the row holds its
  metrics, computed by the closed loop up to the end (a spun-out MPC that failed its solve off
  the road is ``departed``);
- ``lost``: the harness lost the run (``worker_died``, ``timeout``) or its row holds no metrics
  (``max_abs_lat_err_m`` not finite, e.g. an ``error`` raised before the run started),

and every statistic is over the ok and the ended runs (:func:`counted_runs`), the ended ones
marked (``n_ended`` columns); lost runs are counted, never averaged, and drop their pair.

- :func:`median_ci`: the sample median with a percentile-bootstrap confidence interval
  (:func:`scipy.stats.bootstrap`, fixed seed, 2000 resamples by default). The percentile
  interval is used rather than BCa because the jackknife acceleration of BCa is unreliable for
  the median of small samples with ties (many runs share a saturated metric).
- :func:`proportion_ci`: the share of the counted (ok and ended) runs with an event (``|beta|
  > 10 deg``, departed, collided) and its exact (Clopper-Pearson) binomial interval
  (:mod:`drifteval.campaign.intervals`, whose functions this module re-exports, so the stored
  summary tables carry it too): the runs of a cell are independent
  draws of the same ice distribution, so the count is binomial; the interval covers the true
  share with at least the stated confidence for every n, however rare the event (a count of 0
  of 100 gives [0, 0.036]). :func:`with_exact_intervals` adds it beside every count of a
  summary table, :func:`count_ci` gives it as counts.
- :func:`paired_tests`: every arm against the baseline on the same units, per speed (a unit
  pairs when both its runs are counted: an ended run with its metrics; a lost run drops the
  pair): Wilcoxon
  signed-rank test on the paired differences ``arm - baseline`` (two-sided; zero differences
  dropped, ``zero_method="wilcox"``; :func:`scipy.stats.wilcoxon` chooses the exact or the
  normal distribution). With fewer than :data:`MIN_PAIRS` non-zero differences the smallest
  attainable two-sided p-value is above 0.05 (n = 5: 2/32 = 0.0625), so the test is not run and
  the row says ``n too small``. The p-values of the whole table (arms x speeds x metrics) are
  one family, corrected by Holm-Bonferroni (:func:`holm`).
- :func:`paired_event_tests`: the same pairs for the events the summary counts (departed,
  ``|beta| > 10 deg``, S3: collided): McNemar's exact test
  (:func:`drifteval.analysis.rare_events.mcnemar_exact`), the two-sided binomial test at 1/2 of
  ``b`` (the pairs where only the arm's run had the event) out of the ``b + c`` discordant
  pairs (``c``: only the baseline's); the concordant pairs say nothing about which arm fails
  more often. It assumes independent units and nothing of the two arms' marginal rates. Its
  p-value is exact (1 with no discordant pair); below :data:`MIN_PAIRS` discordant pairs the
  smallest attainable p, 2 / 2^(b + c), is above 0.05, so those tests are left out of the Holm
  family (Tarone 1990: a test that cannot reject would only make the correction of the others
  harsher). The family is this table's, apart from the Wilcoxon tests'.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterator, Mapping, NamedTuple, Sequence

import numpy as np
import pandas as pd

from drifteval.campaign.aggregate import (BETA_THRESHOLD_DEG, ENDED_STATUSES,
                                          METRICS_PRESENT_COLUMN)
from drifteval.campaign.intervals import (CONFIDENCE, COUNT_COLUMNS, interval_columns,  # noqa: F401
                                          proportion_ci, proportion_columns,
                                          with_exact_intervals)
from drifteval.campaign.spec import resolve_baseline

# Metric columns of the figures and confidence-interval tables, per campaign kind; the text is
# the plain-text label (the report and the figures format their own).
BOX_METRICS = {
    "mean_abs_lat_err_m": "mean |e - e_ref| [m]",
    "max_abs_lat_err_m": "max |e - e_ref| [m]",
    "max_abs_beta_deg": "max |beta| [deg]",
}
S3_BOX_METRICS = {
    "min_clearance_m": "min clearance to the oncoming car [m]",
    "max_off_road_m": "max off road [m]",
    "max_abs_beta_deg": "max |beta| [deg]",
}
PAIRED_METRICS = ("mean_abs_lat_err_m", "max_abs_lat_err_m")
S3_PAIRED_METRICS = ("min_clearance_m", "max_off_road_m")
KIND_BOX_METRICS = {"s1": BOX_METRICS, "s2": BOX_METRICS, "s3": S3_BOX_METRICS}
KIND_PAIRED_METRICS = {"s1": PAIRED_METRICS, "s2": PAIRED_METRICS, "s3": S3_PAIRED_METRICS}
# The outliers of a kind: (metric, largest first?); S3's worst runs came closest to the other car.
OUTLIER_METRIC = {"s1": ("max_abs_lat_err_m", True), "s2": ("max_abs_lat_err_m", True),
                  "s3": ("min_clearance_m", False)}
# The events of a kind's paired counts (McNemar), headline first.
KIND_EVENTS = {"s1": ("departed", "beta_over_10deg"), "s2": ("departed", "beta_over_10deg"),
               "s3": ("collided", "beta_over_10deg")}
MIN_PAIRS = 6
ALPHA = 0.05
N_RESAMPLES = 2000
SEED = 20250101
PAIRED_COLUMNS = ["v_ref_mps", "arm", "baseline", "metric", "n_pairs", "n_arm_ended",
                  "n_baseline_ended", "n_lost_pairs", "n_nonzero", "median_diff", "n_arm_lower",
                  "W", "p_value", "note", "p_holm", f"reject_holm_{ALPHA:g}"]
EVENT_PAIRED_COLUMNS = ["v_ref_mps", "arm", "baseline", "event", "n_pairs", "n_arm_ended",
                        "n_baseline_ended", "n_lost_pairs", "n_arm_events", "n_baseline_events",
                        "b_arm_only", "c_baseline_only", "p_value", "note", "p_holm",
                        f"reject_holm_{ALPHA:g}"]


# -- loading (one function each, so the source can be swapped) ----------------------------------


def load_runs(folder: str | Path) -> pd.DataFrame:
    """Every finished run row of the campaign folder ``folder`` (``runs/*.parquet``), one
    DataFrame with an ``arm`` column (:func:`with_arm`); no rows if none has finished."""
    from drifteval.campaign.store import CampaignStore

    return with_arm(CampaignStore(folder).read_rows().to_pandas())


def load_manifest(folder: str | Path) -> dict[str, Any]:
    """``manifest.json`` of the campaign folder (``FileNotFoundError`` if there is none)."""
    return json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))


def table_one(folder: str | Path) -> pd.DataFrame:
    """The campaign's summary table (:func:`drifteval.campaign.aggregate.summary_table`: Table I,
    or the S3 collision table) per speed and arm, with ``n_ok, n_ended, n_lost, n_failed, n_done,
    n_expected``."""
    from drifteval.campaign.aggregate import summary_table
    from drifteval.campaign.folder import load_folder_campaign
    from drifteval.campaign.store import CampaignStore

    return with_arm(summary_table(load_folder_campaign(folder, check_controllers=False),
                                  CampaignStore(folder)))


def outcome(runs: pd.DataFrame) -> pd.Series:
    """Each row's outcome (module docstring): ``ok`` (status ok), ``ended`` (a status of
    :data:`~drifteval.campaign.aggregate.ENDED_STATUSES` with a finite ``max_abs_lat_err_m``) or
    ``lost`` (anything else: ``worker_died``, ``timeout``, a row without metrics or status)."""
    if not len(runs) or "status" not in runs:
        return pd.Series("lost", index=runs.index, dtype=object)
    status = runs["status"]
    present = (pd.to_numeric(runs[METRICS_PRESENT_COLUMN], errors="coerce")
               if METRICS_PRESENT_COLUMN in runs else pd.Series(np.nan, index=runs.index))
    has_metrics = np.isfinite(present.to_numpy(dtype=float, na_value=np.nan))
    is_ok = status.eq("ok").fillna(False).to_numpy(dtype=bool)
    is_ended = status.isin(ENDED_STATUSES).fillna(False).to_numpy(dtype=bool) & has_metrics
    out = np.where(is_ok, "ok", np.where(is_ended, "ended", "lost"))
    return pd.Series(out, index=runs.index, dtype=object)


def counted_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """The rows every statistic is over: the ok and the ended runs (:func:`outcome`)."""
    if not len(runs) or "status" not in runs:
        return runs.iloc[0:0]
    return runs[outcome(runs).isin(("ok", "ended")).to_numpy()]


def lost_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """The rows left out of every statistic: harness-lost runs and rows without metrics."""
    if not len(runs) or "status" not in runs:
        return runs
    return runs[(outcome(runs) == "lost").to_numpy()]


# -- arms, baseline, campaign kind -------------------------------------------------------------


def with_arm(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` (run rows or a summary table) with an ``arm`` column: as stored, else (rows of a
    store older than arms) the ``controller``."""
    if "arm" in frame and frame["arm"].notna().all():
        return frame
    if "controller" not in frame:
        if not len(frame):
            return frame.assign(arm=pd.Series([], dtype=object))
        raise ValueError(f"run rows need an 'arm' or a 'controller' column, got columns "
                         f"{', '.join(map(str, frame.columns))}")
    if "arm" in frame:  # a folder holding rows from before and after arms
        return frame.assign(arm=frame["arm"].fillna(frame["controller"]))
    return frame.assign(arm=frame["controller"])


def _spec(manifest_or_spec: Mapping[str, Any] | None) -> Mapping[str, Any]:
    if not manifest_or_spec:
        return {}
    if "spec" in manifest_or_spec:
        return manifest_or_spec.get("spec") or {}
    return manifest_or_spec


def arm_order(manifest_or_spec: Mapping[str, Any] | None,
              runs: pd.DataFrame | None = None) -> list[str]:
    """The arms of the spec's grid in grid order (``[grid].controller``), then any other arm of
    ``runs`` sorted; without a spec, the arms of ``runs`` sorted."""
    grid = [str(a) for a in (_spec(manifest_or_spec).get("grid") or {}).get("controller") or []]
    seen = set(with_arm(runs)["arm"].dropna().astype(str)) if runs is not None else set()
    return grid + sorted(seen - set(grid))


def baseline_arm(manifest_or_spec: Mapping[str, Any] | None, arms: Sequence[str]) -> str:
    """The arm the others are compared with: the spec's ``[report] baseline``, else
    ``esc`` if it is an arm, else the last of ``arms`` (grid order;
    :func:`drifteval.campaign.spec.resolve_baseline`)."""
    given = (_spec(manifest_or_spec).get("report") or {}).get("baseline")
    if given:
        if arms and given not in arms:
            raise ValueError(f"[report].baseline must be one of the arms {', '.join(arms)}, "
                             f"got {given!r}")
        return str(given)
    if not arms:
        raise ValueError("no arms to choose a baseline from: the spec's grid and the runs name "
                         "none")
    return str(resolve_baseline(None, list(arms)))


def campaign_kind(manifest_or_spec: Mapping[str, Any] | None,
                  runs: pd.DataFrame | None = None) -> str:
    """The scenario kind (``s1``, ``s2``, ``s3``): the spec's ``[scenario] kind``, else the runs'
    ``scenario`` column, else ``s2``."""
    kind = (_spec(manifest_or_spec).get("scenario") or {}).get("kind")
    if not kind and runs is not None and "scenario" in runs and runs["scenario"].notna().any():
        kind = str(runs["scenario"].dropna().iloc[0])
    kind = kind or "s2"
    if kind not in KIND_BOX_METRICS:
        raise ValueError(f"campaign kind must be one of {', '.join(KIND_BOX_METRICS)}, "
                         f"got {kind!r}")
    return kind


def other_columns(runs: pd.DataFrame) -> list[str]:
    """The ``other_*`` columns (S3: the oncoming car) whose value differs between runs: its grid
    axes and per-set draws. Constant ones say nothing about pairing."""
    return sorted(c for c in runs.columns
                  if c.startswith("other_") and runs[c].dropna().nunique() > 1)


def loop_columns(runs: pd.DataFrame) -> list[str]:
    """The ``loop_*`` setting columns (a real loop: latency, noise, bias) whose value differs
    between runs: grid axes and per-set draws (the loop seed is the set's, not a setting)."""
    return sorted(c for c in runs.columns if c.startswith("loop_") and c != "loop_seed"
                  and runs[c].dropna().nunique() > 1)


def pair_keys(runs: pd.DataFrame) -> list[str]:
    """Columns that name a unit within one speed: ``ice_set``, ``vehicle_hash`` (when stored;
    the same car for every arm of a set), :func:`other_columns` and :func:`loop_columns`."""
    return (["ice_set"] + (["vehicle_hash"] if "vehicle_hash" in runs else [])
            + other_columns(runs) + loop_columns(runs))


# -- confidence intervals ------------------------------------------------------------------------


def median_ci(values, confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES,
              seed: int = SEED) -> tuple[float, float, float]:
    """``(median, low, high)`` of the finite ``values``: the sample median and its percentile
    bootstrap interval. NaNs for an empty sample; ``low = high = median`` for one value."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (math.nan, math.nan, math.nan)
    med = float(np.median(x))
    if x.size == 1 or np.all(x == x[0]):
        return (med, med, med)
    res = stats.bootstrap((x,), np.median, confidence_level=confidence, n_resamples=n_resamples,
                          method="percentile", rng=np.random.default_rng(seed), vectorized=True)
    ci = res.confidence_interval
    return (med, float(ci.low), float(ci.high))


def median_ci_table(runs: pd.DataFrame, metrics=tuple(BOX_METRICS),
                    arms: Sequence[str] | None = None, **kw) -> pd.DataFrame:
    """Per (speed, arm, metric) over the counted (ok and ended) runs, arms in the order ``arms``
    (default sorted): ``n`` (runs with a finite value), ``median``, ``ci_low``, ``ci_high`` (95%
    percentile bootstrap by default; ``kw`` go to :func:`median_ci`), ``n_ended`` (of the ``n``,
    the runs the controller or the plant ended)."""
    counted = with_arm(counted_runs(runs))
    ended = outcome(counted) == "ended"
    arms = list(arms) if arms is not None else arm_order(None, counted)
    out = []
    for v in sorted(counted["v_ref_mps"].unique()) if len(counted) else []:
        at_v = counted["v_ref_mps"] == v
        for arm in arms:
            sel = (at_v & (counted["arm"] == arm)).to_numpy()
            group = counted[sel]
            if not len(group):
                continue
            for m in metrics:
                med, lo, hi = median_ci(group[m], **kw)
                finite = np.isfinite(group[m].to_numpy(float))
                out.append({"v_ref_mps": float(v), "arm": arm, "metric": m,
                            "n": int(finite.sum()), "median": med, "ci_low": lo, "ci_high": hi,
                            "n_ended": int((finite & ended[sel].to_numpy()).sum())})
    return pd.DataFrame(out, columns=["v_ref_mps", "arm", "metric", "n", "median", "ci_low",
                                      "ci_high", "n_ended"])


def count_ci(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """:func:`proportion_ci`'s interval as counts, ``(low * n, high * n)``; NaNs for ``n = 0``."""
    _, low, high = proportion_ci(k, n, confidence)
    return (low * int(n), high * int(n))



# -- paired tests ----------------------------------------------------------------------------------


def wilcoxon_paired(a, b, min_pairs: int = MIN_PAIRS) -> dict[str, Any]:
    """Wilcoxon signed-rank test of the paired samples ``a`` and ``b`` (same length; pairs with
    a non-finite value are dropped). Keys: ``n_pairs``, ``n_nonzero``, ``median_diff``
    (median of ``a - b``), ``n_a_lower``, ``W``, ``p_value``, ``note`` ("" when tested)."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    keep = np.isfinite(a) & np.isfinite(b)
    d = a[keep] - b[keep]
    out: dict[str, Any] = {
        "n_pairs": int(d.size),
        "n_nonzero": int(np.count_nonzero(d)),
        "median_diff": float(np.median(d)) if d.size else math.nan,
        "n_a_lower": int(np.sum(d < 0)),
        "W": math.nan,
        "p_value": math.nan,
        "note": "",
    }
    if out["n_nonzero"] < min_pairs:
        out["note"] = (f"n too small ({out['n_nonzero']} non-zero differences, "
                       f"need {min_pairs})")
        return out
    res = stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided")
    out["W"], out["p_value"] = float(res.statistic), float(res.pvalue)
    return out


def holm(p_values) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values of one family of tests. With the ``m`` finite p-values
    sorted, ``p_(1) <= ... <= p_(m)``, the adjusted ``p_(i)`` is ``max_{j <= i} (m - j + 1)
    p_(j)``, at most 1; rejecting where it is ``<= alpha`` keeps the family-wise error rate at
    ``alpha``. NaN (a test not run) stays NaN and does not count in ``m``."""
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, np.nan)
    tested = np.flatnonzero(np.isfinite(p))
    order = tested[np.argsort(p[tested], kind="stable")]
    m = order.size
    out[order] = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    return out


class PairedUnits(NamedTuple):
    """One arm against the baseline at one speed: ``arm_rows`` and ``baseline_rows``, the two
    arms' counted runs of the units both have, indexed by unit (:func:`pair_keys`) in the same
    order, with an ``_ended`` column; ``n_lost_pairs``: the units of the speed where the arm's
    or the baseline's run is lost (no pair there)."""

    v_ref_mps: float
    arm: str
    arm_rows: pd.DataFrame
    baseline_rows: pd.DataFrame
    n_lost_pairs: int


def paired_units(runs: pd.DataFrame, baseline: str,
                 arms: Sequence[str]) -> Iterator[PairedUnits]:
    """Per speed (ascending) and arm of ``arms`` other than ``baseline`` (in that order): the
    units where both the arm's and the baseline's runs are counted (ok, or ended with their
    metrics, :func:`outcome`); a lost run drops its unit's pair."""
    runs = with_arm(runs)
    kinds = outcome(runs)
    keep = kinds.isin(("ok", "ended")).to_numpy()
    counted = runs[keep].assign(_ended=(kinds[keep] == "ended").to_numpy())
    lost = runs[(kinds == "lost").to_numpy()]
    keys = pair_keys(counted)
    for v in sorted(counted["v_ref_mps"].unique()) if len(counted) else []:
        at_v = counted[counted["v_ref_mps"] == v]
        lost_v = lost[lost["v_ref_mps"] == v] if len(lost) else lost

        def units(arm: str) -> pd.DataFrame:
            return at_v[at_v["arm"] == arm].drop_duplicates(keys).set_index(keys)

        def lost_units(arm: str) -> set:
            mine = lost_v[lost_v["arm"] == arm] if len(lost_v) else lost_v
            return {tuple(r) for r in mine.reindex(columns=keys).itertuples(index=False)}

        base, base_lost = units(baseline), lost_units(baseline)
        for arm in (a for a in arms if a != baseline):
            rows = units(arm)
            common = rows.index.intersection(base.index).sort_values()
            yield PairedUnits(float(v), arm, rows.loc[common], base.loc[common],
                              len(lost_units(arm) | base_lost))


def _arms_and_baseline(runs: pd.DataFrame, baseline: str | None,
                       arms: Sequence[str] | None) -> tuple[list[str], str]:
    arms = list(arms) if arms is not None else arm_order(None, counted_runs(with_arm(runs)))
    return arms, baseline if baseline is not None else baseline_arm(None, arms)


def paired_tests(runs: pd.DataFrame, baseline: str | None = None, metrics=PAIRED_METRICS,
                 arms: Sequence[str] | None = None,
                 min_pairs: int = MIN_PAIRS) -> pd.DataFrame:
    """Every arm of ``arms`` (default: the arms of ``runs``, sorted) other than ``baseline``
    (default :func:`baseline_arm` of ``arms``) against the baseline, per speed and metric,
    paired by unit (:func:`pair_keys`) over the units where both runs are counted: ok, or ended
    by the controller or the plant with their metrics (:func:`paired_units`); a lost run drops
    its unit's pair (:func:`wilcoxon_paired`; differences are ``arm - baseline``,
    ``n_arm_lower`` counts the units where the arm's value is lower). ``n_arm_ended``,
    ``n_baseline_ended``: of the ``n_pairs``, the pairs whose arm's (baseline's) run ended;
    ``n_lost_pairs``: the units of the speed where the arm's or the baseline's run is lost (no
    pair there). ``p_holm``: Holm-adjusted over every test of the table;
    ``reject_holm_0.05``: ``p_holm <= 0.05``."""
    arms, baseline = _arms_and_baseline(runs, baseline, arms)
    out = []
    for pair in paired_units(runs, baseline, arms):
        rows, base = pair.arm_rows, pair.baseline_rows
        for m in metrics:
            a, b = rows[m], base[m]
            used = (np.isfinite(a.to_numpy(float)) & np.isfinite(b.to_numpy(float)))
            res = wilcoxon_paired(a, b, min_pairs)
            res["n_arm_lower"] = res.pop("n_a_lower")
            out.append({"v_ref_mps": pair.v_ref_mps, "arm": pair.arm, "baseline": baseline,
                        "metric": m, **res,
                        "n_arm_ended": int(rows["_ended"].to_numpy()[used].sum()),
                        "n_baseline_ended": int(base["_ended"].to_numpy()[used].sum()),
                        "n_lost_pairs": pair.n_lost_pairs})
    table = pd.DataFrame(out, columns=PAIRED_COLUMNS[:-2])
    table["p_holm"] = holm(table["p_value"])
    table[f"reject_holm_{ALPHA:g}"] = table["p_holm"] <= ALPHA
    return table


def event_flags(runs: pd.DataFrame, event: str) -> np.ndarray:
    """``(len(runs),)`` bool: the runs that count in the summary's ``n_<event>``: ``departed``
    and ``collided`` are the rows' flags, ``beta_over_10deg`` is ``max_abs_beta_deg > 10``; a
    missing value is no event (as the summary's SQL counts it)."""
    if event == "beta_over_10deg":
        beta = pd.to_numeric(runs["max_abs_beta_deg"], errors="coerce").to_numpy(float)
        return np.nan_to_num(beta, nan=-np.inf) > BETA_THRESHOLD_DEG
    if event in ("departed", "collided"):
        return runs[event].eq(True).to_numpy(dtype=bool)
    raise ValueError(f"event must be one of departed, collided, beta_over_10deg, got {event!r}")


def paired_event_tests(runs: pd.DataFrame, baseline: str | None = None,
                       events: Sequence[str] = KIND_EVENTS["s2"],
                       arms: Sequence[str] | None = None,
                       min_discordant: int = MIN_PAIRS) -> pd.DataFrame:
    """McNemar's exact test of every arm against ``baseline`` per speed and event
    (:func:`event_flags`), on the pairs of :func:`paired_units` (the units the Wilcoxon tests
    pair): ``n_arm_events``, ``n_baseline_events``, the pairs whose arm's (baseline's) run had
    the event; ``b_arm_only``, ``c_baseline_only``, the discordant pairs where only the arm's
    (only the baseline's) run had it; ``p_value``, the two-sided exact binomial test of b out of
    b + c at 1/2 (:func:`~drifteval.analysis.rare_events.mcnemar_exact`; 1 when b + c = 0).
    ``p_holm``: Holm-adjusted over the tests of the table with at least ``min_discordant``
    discordant pairs (below it no p can reach 0.05; their ``p_holm`` is NaN and ``note`` says
    so). ``n_pairs``, ``n_arm_ended``, ``n_baseline_ended``, ``n_lost_pairs``: as in
    :func:`paired_tests`."""
    from drifteval.analysis.rare_events import mcnemar_exact

    arms, baseline = _arms_and_baseline(runs, baseline, arms)
    out = []
    for pair in paired_units(runs, baseline, arms):
        rows, base = pair.arm_rows, pair.baseline_rows
        for event in events:
            failed_arm, failed_base = event_flags(rows, event), event_flags(base, event)
            test = mcnemar_exact(failed_arm, failed_base)
            n_discordant = test.b + test.c
            note = ("" if n_discordant >= min_discordant else
                    f"{n_discordant} discordant pairs (< {min_discordant}): p cannot reach "
                    f"{ALPHA:g}, left out of the Holm family")
            out.append({"v_ref_mps": pair.v_ref_mps, "arm": pair.arm, "baseline": baseline,
                        "event": event, "n_pairs": len(rows),
                        "n_arm_ended": int(rows["_ended"].sum()),
                        "n_baseline_ended": int(base["_ended"].sum()),
                        "n_lost_pairs": pair.n_lost_pairs,
                        "n_arm_events": int(failed_arm.sum()),
                        "n_baseline_events": int(failed_base.sum()),
                        "b_arm_only": test.b, "c_baseline_only": test.c,
                        "p_value": test.p_value, "note": note})
    table = pd.DataFrame(out, columns=EVENT_PAIRED_COLUMNS[:-2])
    in_family = (table["b_arm_only"] + table["c_baseline_only"]) >= min_discordant
    table["p_holm"] = holm(table["p_value"].where(in_family))
    table[f"reject_holm_{ALPHA:g}"] = table["p_holm"] <= ALPHA
    return table


# -- ice patches, S3 grid points, outliers ---------------------------------------------------------


def patch_columns(runs: pd.DataFrame) -> list[int]:
    """Indices ``j`` of the ``patch<j>_*`` columns present."""
    js = {int(c[5:].split("_")[0]) for c in runs.columns
          if c.startswith("patch") and c[5:].split("_")[0].isdigit()}
    return sorted(js)


def patch_summary(row) -> str:
    """``front 147+9.3, rear 415+14.2, ...`` (start + length in m) of a run row."""
    parts = []
    for j in range(16):
        axle = row.get(f"patch{j}_axle")
        if axle is None or (isinstance(axle, float) and math.isnan(axle)):
            continue
        parts.append(f"{axle} {row.get(f'patch{j}_start_m'):g}+{row.get(f'patch{j}_length_m'):.1f}")
    return ", ".join(parts)


def other_summary(row, columns: Sequence[str]) -> str:
    """``ice_s_m 500, reaction_delay_s 0.25`` of a run row: its values of ``columns``
    (:func:`other_columns`), without the ``other_`` prefix."""
    return ", ".join(f"{c.removeprefix('other_')} {row.get(c):g}" for c in columns
                     if row.get(c) is not None and np.isfinite(row.get(c)))


def patch_length(runs: pd.DataFrame, axle: str) -> pd.Series:
    """Length of each run's (first) patch on ``axle`` (front, rear, both), NaN if it has none."""
    out = pd.Series(np.nan, index=runs.index)
    for j in reversed(patch_columns(runs)):
        if f"patch{j}_axle" in runs and f"patch{j}_length_m" in runs:
            on_axle = runs[f"patch{j}_axle"] == axle
            out = out.where(~on_axle, runs[f"patch{j}_length_m"])
    return out


def patch_axles(runs: pd.DataFrame) -> list[str]:
    """The axles that carry a patch in some run, in the order front, rear, both."""
    present = {a for j in patch_columns(runs) for a in runs[f"patch{j}_axle"].dropna().unique()}
    return [a for a in ("front", "rear", "both") if a in present]


def outliers(runs: pd.DataFrame, n: int = 10, metric: str = "max_abs_lat_err_m",
             largest: bool = True) -> pd.DataFrame:
    """The ``n`` runs (any status) with the largest ``metric`` (the smallest if not
    ``largest``, e.g. S3's ``min_clearance_m``), most extreme first."""
    if not len(runs):
        return runs
    return runs.sort_values(metric, ascending=not largest, na_position="last").head(n)

