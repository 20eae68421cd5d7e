"""Exact intervals of the counts a summary table holds, so ``tables/summary.*`` carry them as
``drifteval table`` and the report do (the statistics of :mod:`drifteval.analysis` build on
these; a campaign layer cannot import them from there).

- :func:`clopper_pearson`: the exact two-sided interval of a binomial proportion, from the beta
  quantiles (Clopper and Pearson, 1934), the reference scipy's ``binomtest(...).
  proportion_ci(method="exact")`` also computes.
- :func:`proportion_ci`: a count's share with that interval; :func:`with_exact_intervals` adds
  ``p_<event>``, ``p_<event>_ci_low`` and ``p_<event>_ci_high`` beside every count column
  ``n_<event>`` of a summary, out of its counted runs (``n_ok + n_ended``).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

CONFIDENCE = 0.95
# Count columns of the summary tables (aggregate.SUMMARY_SCHEMA, S3_SUMMARY_SCHEMA), out of the
# counted runs n_ok + n_ended; the event of n_<event> is a run's flag.
COUNT_COLUMNS = ("n_beta_over_10deg", "n_departed", "n_collided")


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided interval of a binomial proportion, k of n, from
    the beta quantiles: [B(a/2; k, n - k + 1), B(1 - a/2; k + 1, n - k)], a = 1 - confidence,
    with 0 at k = 0 and 1 at k = n."""
    from scipy import stats

    alpha = 1.0 - confidence
    low = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return low, high


def proportion_ci(k: int, n: int,
                  confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(k / n, low, high)``: the share of ``k`` runs out of ``n`` and its exact
    (Clopper-Pearson) two-sided interval (:func:`clopper_pearson`; 0 at k = 0, 1 at k = n).
    NaNs for ``n = 0`` (no counted run: no estimate, as a median over no runs); ValueError
    unless ``0 <= k <= n``."""
    k, n = int(k), int(n)
    if not 0 <= k <= n:
        raise ValueError(f"a count must be in [0, n] = [0, {n}], got {k}")
    if n == 0:
        return (math.nan, math.nan, math.nan)
    low, high = clopper_pearson(k, n, confidence)
    return (k / n, low, high)


def proportion_columns(count: str) -> tuple[str, str, str]:
    """The columns :func:`with_exact_intervals` adds for the count column ``n_<event>``:
    ``p_<event>``, ``p_<event>_ci_low``, ``p_<event>_ci_high``."""
    p = "p_" + count.removeprefix("n_")
    return (p, f"{p}_ci_low", f"{p}_ci_high")


def interval_columns(frame) -> list[str]:
    """The columns of ``frame`` (a table or a list of names) that :func:`with_exact_intervals`
    adds (shares and bounds)."""
    return [name for c in COUNT_COLUMNS for name in proportion_columns(c) if name in frame]


def with_exact_intervals(summary: pd.DataFrame, confidence: float = CONFIDENCE) -> pd.DataFrame:
    """``summary`` (a Table I or S3 table) with, after its columns, for each of its
    :data:`COUNT_COLUMNS` ``n_<event>``: ``p_<event>`` (the share of the counted runs, ``n_ok +
    n_ended``; ``n_ok`` in a table without ``n_ended``) and ``p_<event>_ci_low``,
    ``p_<event>_ci_high`` (its exact Clopper-Pearson interval, :func:`proportion_ci`; NaN where
    no run is counted). ``attrs["interval"]`` names the interval (the table's title says it)."""
    out = summary.copy()
    n = summary["n_ok"] + (summary["n_ended"] if "n_ended" in summary else 0)
    for col in (c for c in COUNT_COLUMNS if c in summary):
        cis = np.array([proportion_ci(k, m, confidence) for k, m in zip(summary[col], n)],
                       dtype=float).reshape(-1, 3)
        for name, values in zip(proportion_columns(col), cis.T):
            out[name] = values
    out.attrs["interval"] = (f"p_* with exact (Clopper-Pearson) {confidence:.0%} intervals, "
                             "out of n_ok + n_ended")
    return out
