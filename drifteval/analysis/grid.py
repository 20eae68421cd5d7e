"""A campaign's grid points compared: Table I and the paired tests per point of its [loop] axes.

A campaign with [loop] grid axes (lists, e.g. ``[loop] latency_s = [0, 0.02, 0.04]``) runs
every set at every point; its summary
(:func:`drifteval.campaign.aggregate.summary_table`) has a row per speed, arm and
``grid_point``. Here the paired tests against the baseline arm are made per grid point and
speed (:func:`drifteval.analysis.stats.paired_tests` on that point's runs), Holm-corrected over
the whole table, and a figure shows each arm's median max lateral error and departures along
one numeric axis (:func:`drifteval.plots.grid.plot_along_axis`).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pandas as pd

from drifteval.analysis import stats

_POINT = re.compile(r"\s*([^=,]+)=([^,]+)")


def axes_of(labels) -> dict[str, list[float]]:
    """The grid axes of ``grid_point`` labels (``"loop.latency_s=0.02, vehicle.m=1900"``):
    ``{axis: sorted distinct values}``."""
    axes: dict[str, set[float]] = {}
    for label in labels:
        for name, value in _POINT.findall(label or ""):
            axes.setdefault(name.strip(), set()).add(float(value))
    return {name: sorted(values) for name, values in axes.items()}


def point_value(label: str, axis: str) -> float:
    """The value of ``axis`` in a ``grid_point`` label (nan if it has none)."""
    for name, value in _POINT.findall(label or ""):
        if name.strip() == axis:
            return float(value)
    return float("nan")


def row_points(runs: pd.DataFrame, summary: pd.DataFrame) -> pd.Series:
    """Each run row's ``grid_point`` (from the summary's labels and the rows' setting columns:
    ``loop.latency_s`` -> ``loop_latency_s``, ``vehicle.m`` -> ``vehicle_m``, ...)."""
    labels = list(dict.fromkeys(summary["grid_point"]))
    out = pd.Series("", index=runs.index, dtype=object)
    for label in labels:
        mask = np.ones(len(runs), dtype=bool)
        for name, value in _POINT.findall(label):
            column = name.strip().replace(".", "_")
            if column not in runs:
                mask[:] = False
                break
            mask &= np.isclose(pd.to_numeric(runs[column], errors="coerce").to_numpy(float),
                               float(value), rtol=0.0, atol=1e-9)
        out[mask] = label
    return out


def paired_by_point(runs: pd.DataFrame, summary: pd.DataFrame,
                    baseline: str | None = None) -> pd.DataFrame:
    """:func:`~drifteval.analysis.stats.paired_tests` per grid point (a ``grid_point`` column
    first), ``p_holm`` and the rejections recomputed over the whole table."""
    points = row_points(runs, summary)
    parts = []
    for label in dict.fromkeys(summary["grid_point"]):
        mine = runs[(points == label).to_numpy()]
        if len(mine):
            parts.append(stats.paired_tests(mine, baseline).assign(grid_point=label))
    if not parts:
        return pd.DataFrame(columns=["grid_point", *stats.PAIRED_COLUMNS])
    table = pd.concat(parts, ignore_index=True)
    table["p_holm"] = stats.holm(table["p_value"])
    table[f"reject_holm_{stats.ALPHA:g}"] = table["p_holm"] <= stats.ALPHA
    return table[["grid_point", *[c for c in table.columns if c != "grid_point"]]]


def study(campaign, store, runs: pd.DataFrame, baseline: str | None = None) -> dict[str, Any]:
    """The summary per grid point and the paired tests of a campaign (``store`` its folder's,
    ``runs`` its rows, :func:`drifteval.analysis.stats.load_runs`); ``ValueError`` for a
    campaign without grid axes or a baseline that is not one of its arms."""
    from drifteval.campaign.aggregate import summary_table

    summary = summary_table(campaign, store)
    if "grid_point" not in summary:
        raise ValueError(f"{campaign.name} has no [loop] grid axes (lists): 'drifteval table' "
                         "and 'drifteval report' compare its arms")
    arms = list(dict.fromkeys(summary["arm"]))
    base = baseline or campaign.baseline_arm
    if base not in arms:
        raise ValueError(f"baseline {base!r} is not an arm of {campaign.name}; arms: "
                         f"{', '.join(arms)}")
    return {"summary": summary, "paired": paired_by_point(runs, summary, base), "baseline": base}
