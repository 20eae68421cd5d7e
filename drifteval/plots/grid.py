"""Arms along a numeric grid axis (e.g. the loop latency): median max lateral error and
departures per arm, one column of panels per speed (:mod:`drifteval.analysis.grid`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drifteval.analysis.grid import point_value
from drifteval.plots.compare import RC, arm_colours

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure


def plot_along_axis(summary: "pd.DataFrame", axis: str, *, title: str = "") -> "Figure":
    """``summary`` (a summary table with ``grid_point``) against ``axis``: the median of
    ``max |e - e_ref|`` (top) and the runs that left the lane, of the runs counted (bottom),
    a line per arm; ended runs count (a controller that fails is not spared)."""
    import matplotlib.pyplot as plt

    frame = summary.assign(_x=[point_value(p, axis) for p in summary["grid_point"]])
    frame = frame[np.isfinite(frame["_x"])]
    speeds = sorted(frame["v_ref_mps"].unique())
    arms = list(dict.fromkeys(frame["arm"]))
    colours = arm_colours(arms)
    scale, unit = (1e3, "ms") if axis.endswith("_s") else (1.0, "")
    with plt.rc_context(RC):
        fig, axes = plt.subplots(2, len(speeds), figsize=(4.2 * len(speeds), 6.0), squeeze=False,
                                 sharex=True, constrained_layout=True)
        for j, v in enumerate(speeds):
            at_v = frame[frame["v_ref_mps"] == v]
            for arm in arms:
                mine = at_v[at_v["arm"] == arm].sort_values("_x")
                x = mine["_x"].to_numpy() * scale
                counted = (mine["n_ok"] + mine["n_ended"]).to_numpy()
                share = np.where(counted > 0, mine["n_departed"] / np.maximum(counted, 1), np.nan)
                kw = dict(color=colours[arm], marker="o", label=arm)
                axes[0, j].plot(x, mine["median_max_abs_lat_err_m"], **kw)
                axes[1, j].plot(x, 100.0 * share, **kw)
            axes[0, j].axhline(1.85, color="0.5", lw=0.8, ls="--")
            axes[0, j].set_title(f"V_ref = {v:g} m/s")
            axes[0, j].set_ylabel("median max |e - e_ref| [m]")
            axes[0, j].set_yscale("log")
            axes[1, j].set_ylabel("runs that left the lane [%]")
            axes[1, j].set_xlabel(f"{axis} [{unit}]" if unit else axis)
            axes[1, j].set_ylim(-3, 103)
        axes[0, 0].legend(loc="best", fontsize=8)
        if title:
            fig.suptitle(title)
    return fig
