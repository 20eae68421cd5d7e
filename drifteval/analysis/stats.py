"""Statistics of a campaign beyond the paper's Table I: confidence intervals and paired tests.

Input is the table of run rows of a campaign folder (:func:`load_runs`: one row per finished
run, columns of :func:`drifteval.campaign.store.run_schema`: ``run_id, controller, v_ref_mps,
ice_set, patch<j>_*``, the metrics ``mean_abs_lat_err_m, max_abs_lat_err_m, max_abs_beta_deg,
departed, ...``, ``status``). As in Table I (:mod:`drifteval.campaign.aggregate`), every
statistic is over the runs with status ``ok``; failed runs are counted, never averaged.

- :func:`median_ci`: the sample median with a percentile-bootstrap confidence interval
  (:func:`scipy.stats.bootstrap`, fixed seed, 2000 resamples by default). The percentile
  interval is used rather than BCa because the jackknife acceleration of BCa is unreliable for
  the median of small samples with ties (many runs share a saturated metric).
- :func:`paired_tests`: MPC vs ESC on the SAME ice sets (the campaign gives every controller the
  same random friction environments), per speed: Wilcoxon signed-rank test on the paired
  differences ``MPC - ESC`` (two-sided; zero differences dropped, ``zero_method="wilcox"``;
  :func:`scipy.stats.wilcoxon` chooses the exact or the normal distribution). With fewer than
  :data:`MIN_PAIRS` non-zero differences the smallest attainable two-sided p-value is above
  0.05 (n = 5: 2/32 = 0.0625), so the test is not run and the row says ``n too small``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

BOX_METRICS = {
    "mean_abs_lat_err_m": "mean |e - e_ref| [m]",
    "max_abs_lat_err_m": "max |e - e_ref| [m]",
    "max_abs_beta_deg": "max |beta| [deg]",
}
PAIRED_METRICS = ("mean_abs_lat_err_m", "max_abs_lat_err_m")
MIN_PAIRS = 6
N_RESAMPLES = 2000
SEED = 20250101


# -- loading (one function each, so the source can be swapped) ----------------------------------


def load_runs(folder: str | Path) -> pd.DataFrame:
    """Every finished run row of the campaign folder ``folder`` (``runs/*.parquet``), one
    DataFrame; empty (no columns guaranteed) if none has finished."""
    from drifteval.campaign.store import CampaignStore

    return CampaignStore(folder).read_rows().to_pandas()


def load_manifest(folder: str | Path) -> dict[str, Any]:
    """``manifest.json`` of the campaign folder (``FileNotFoundError`` if there is none)."""
    return json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))


def table_one(folder: str | Path) -> pd.DataFrame:
    """The campaign's Table I (:func:`drifteval.campaign.aggregate.summary_table`): medians and
    counts per speed and controller, with ``n_ok, n_failed, n_done, n_expected``."""
    from drifteval.campaign.aggregate import summary_table
    from drifteval.campaign.launch import load_folder_campaign
    from drifteval.campaign.store import CampaignStore

    return summary_table(load_folder_campaign(folder), CampaignStore(folder))


def ok_runs(runs: pd.DataFrame) -> pd.DataFrame:
    if not len(runs) or "status" not in runs:
        return runs.iloc[0:0]
    return runs[runs["status"] == "ok"]


# -- confidence intervals of medians -------------------------------------------------------------


def median_ci(values, confidence: float = 0.95, n_resamples: int = N_RESAMPLES,
              seed: int = SEED) -> tuple[float, float, float]:  # fmt: skip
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


def median_ci_table(runs: pd.DataFrame, metrics=tuple(BOX_METRICS), **kw) -> pd.DataFrame:
    """Per (speed, controller, metric) over the ok runs: ``n``, ``median``, ``ci_low``,
    ``ci_high`` (95% percentile bootstrap by default; ``kw`` go to :func:`median_ci`)."""
    ok = ok_runs(runs)
    out = []
    if len(ok):
        for (v, c), group in ok.groupby(["v_ref_mps", "controller"], sort=True):
            for m in metrics:
                med, lo, hi = median_ci(group[m], **kw)
                out.append({"v_ref_mps": float(v), "controller": c, "metric": m,
                            "n": int(np.isfinite(group[m].to_numpy(float)).sum()),
                            "median": med, "ci_low": lo, "ci_high": hi})  # fmt: skip
    return pd.DataFrame(out, columns=["v_ref_mps", "controller", "metric", "n", "median",
                                      "ci_low", "ci_high"])  # fmt: skip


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
                       f"need {min_pairs})")  # fmt: skip
        return out
    res = stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided")
    out["W"], out["p_value"] = float(res.statistic), float(res.pvalue)
    return out


def paired_tests(runs: pd.DataFrame, metrics=PAIRED_METRICS, a: str = "mpc", b: str = "esc",
                 min_pairs: int = MIN_PAIRS) -> pd.DataFrame:  # fmt: skip
    """Per speed and metric: controller ``a`` vs ``b`` paired by ``ice_set`` over the ice sets
    where both runs are ok (:func:`wilcoxon_paired`; differences are ``a - b``)."""
    ok = ok_runs(runs)
    out = []
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    for v in speeds:
        at_v = ok[ok["v_ref_mps"] == v]
        ra = at_v[at_v["controller"] == a].drop_duplicates("ice_set").set_index("ice_set")
        rb = at_v[at_v["controller"] == b].drop_duplicates("ice_set").set_index("ice_set")
        common = ra.index.intersection(rb.index).sort_values()
        for m in metrics:
            res = wilcoxon_paired(ra.loc[common, m], rb.loc[common, m], min_pairs)
            out.append({"v_ref_mps": float(v), "metric": m, **res})
    return pd.DataFrame(out, columns=["v_ref_mps", "metric", "n_pairs", "n_nonzero",
                                      "median_diff", "n_a_lower", "W", "p_value", "note"])


# -- outliers ------------------------------------------------------------------------------------


def patch_columns(runs: pd.DataFrame) -> list[int]:
    """Indices ``j`` of the ``patch<j>_*`` columns present."""
    js = {int(c[5:].split("_")[0]) for c in runs.columns
          if c.startswith("patch") and c[5:].split("_")[0].isdigit()}  # fmt: skip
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


def outliers(runs: pd.DataFrame, n: int = 10, metric: str = "max_abs_lat_err_m") -> pd.DataFrame:
    """The ``n`` runs with the largest ``metric`` (any status), largest first."""
    if not len(runs):
        return runs
    return runs.sort_values(metric, ascending=False, na_position="last").head(n)
