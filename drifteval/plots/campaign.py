"""Figures of a campaign (paper Fig. "fig_mc_results" and what goes beyond it).

Input: the run rows of a campaign (:func:`drifteval.analysis.stats.load_runs`); only runs with
status ``ok`` are drawn (as in Table I).

- :func:`plot_boxes`: at one speed, box plots per controller of mean and max lateral error and
  max |beta| (the paper's 25 m/s figure), outliers (beyond 1.5 IQR) drawn as points and counted;
- :func:`plot_boxes_by_speed`: the same three metrics with every speed side by side;
- :func:`plot_paired`: max lateral error of MPC against ESC on the same ice set, per speed
  (below the diagonal: MPC did better on that friction environment);
- :func:`plot_vs_patch_length`: max lateral error against the length of the ice patch on one
  axle (the paper traces MPC's departures to rear patches longer than 14 m);
- :func:`write_campaign_figures`: all of them, PNG and SVG, into a folder.

A lateral-error axis turns logarithmic when the data spread over more than
:data:`LOG_RATIO` (departed runs reach 20 m while medians are centimetres); the tick labels
say so. One paper column wide (3.5 in), 8 pt, as :mod:`drifteval.plots.road`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drifteval.plots.compare import RC, colour_of
from drifteval.plots.road import legend_and_title

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

LOG_RATIO = 30.0
METRICS = (
    ("mean_abs_lat_err_m", r"mean $|e - e_\mathrm{ref}|$ [m]", True),
    ("max_abs_lat_err_m", r"max $|e - e_\mathrm{ref}|$ [m]", True),
    ("max_abs_beta_deg", r"max $|\beta|$ [deg]", False),
)
LANE_HALF_WIDTH_M = 1.85  # Table I's departure bound, drawn on the max-error axes


def _ok(runs: pd.DataFrame) -> pd.DataFrame:
    from drifteval.analysis.stats import ok_runs

    return ok_runs(runs)


def _controllers(runs: pd.DataFrame) -> list[str]:
    order = {"mpc": 0, "esc": 1}
    return sorted(runs["controller"].unique(), key=lambda c: (order.get(c, 9), c))


def _label(controller: str) -> str:
    return str(controller).upper()


def _maybe_log(ax, values: np.ndarray, allow: bool) -> None:
    v = values[np.isfinite(values) & (values > 0)]
    if allow and v.size and v.max() / max(np.median(v), 1e-9) > LOG_RATIO:
        ax.set_yscale("log")


def _lane_bound(ax, data) -> None:
    """The 1.85 m departure bound, where the errors come within half of it (else it would
    only squash the boxes)."""
    values = np.concatenate([np.asarray(d, float) for d in data]) if len(data) else np.array([])
    values = values[np.isfinite(values)]
    if values.size and values.max() > 0.5 * LANE_HALF_WIDTH_M:
        ax.axhline(LANE_HALF_WIDTH_M, color="0.4", linewidth=0.6, linestyle=":")


def _speed(v: float) -> str:
    return f"{v:g} m/s"


def plot_boxes(runs: pd.DataFrame, v_ref_mps: float, title: str | None = None) -> Figure:
    """Three box-plot panels (mean, max lateral error, max |beta|) at ``v_ref_mps``, one box per
    controller; points beyond the whiskers are the outliers, their count under each box."""
    import matplotlib.pyplot as plt

    ok = _ok(runs)
    at_v = ok[ok["v_ref_mps"] == v_ref_mps]
    ctrls = _controllers(at_v) if len(at_v) else []
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 2.3), layout="constrained")
        axes = fig.subplots(1, 3)
        for ax, (metric, ylabel, log_ok) in zip(axes, METRICS):
            data = [at_v.loc[at_v["controller"] == c, metric].dropna().to_numpy(float)
                    for c in ctrls]  # fmt: skip
            _boxes(ax, data, [_label(c) for c in ctrls], list(range(1, len(ctrls) + 1)),
                   [colour_of(_label(c), i) for i, c in enumerate(ctrls)])
            ax.set_title(ylabel, fontsize=RC["font.size"] - 1)
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, data)
            _maybe_log(ax, np.concatenate(data) if data else np.array([]), log_ok)
            ax.grid(True, axis="y", linewidth=0.3, color="0.85")
        n = len(at_v)
        fig.suptitle(title or f"$V_\\mathrm{{ref}}$ = {_speed(v_ref_mps)}, {n} ok runs")
    return fig


def _boxes(ax, data, labels, positions, colours, width=0.6) -> None:
    """Boxes with fliers, each in its controller colour; outlier counts below the axis."""
    if not data:
        ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
        return
    safe = [d if d.size else np.array([np.nan]) for d in data]
    bp = ax.boxplot(safe, positions=positions, widths=width, patch_artist=True,
                    tick_labels=labels, whis=1.5,
                    medianprops={"color": "k", "linewidth": 1.0},
                    flierprops={"marker": "o", "markersize": 2.5, "markeredgewidth": 0.5,
                                "markerfacecolor": "none"})  # fmt: skip
    for box, flier, c in zip(bp["boxes"], bp["fliers"], colours):
        box.set_facecolor(c)
        box.set_alpha(0.55)
        box.set_edgecolor(c)
        flier.set_markeredgecolor(c)
    for pos, flier in zip(positions, bp["fliers"]):
        k = len(flier.get_ydata())
        if k:
            ax.annotate(f"{k} out", (pos, 0), xycoords=("data", "axes fraction"),
                        xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                        fontsize=RC["font.size"] - 2, color="0.3")


def plot_boxes_by_speed(runs: pd.DataFrame, title: str | None = None) -> Figure:
    """The three metrics stacked; per speed a group with one box per controller."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    ok = _ok(runs)
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    ctrls = _controllers(ok) if len(ok) else []
    k = max(len(ctrls), 1)
    width = 0.8 / k
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 5.0), layout="constrained")
        axes = fig.subplots(3, 1, sharex=True)
        for ax, (metric, ylabel, log_ok) in zip(axes, METRICS):
            all_values = []
            for j, c in enumerate(ctrls):
                data = [ok.loc[(ok["controller"] == c) & (ok["v_ref_mps"] == v), metric]
                        .dropna().to_numpy(float) for v in speeds]  # fmt: skip
                pos = [i + (j - (k - 1) / 2) * width for i in range(len(speeds))]
                _boxes(ax, data, [""] * len(speeds), pos, [colour_of(_label(c), j)] * len(pos),
                       width=0.85 * width)
                all_values += list(data)
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, all_values)
            _maybe_log(ax, np.concatenate(all_values) if all_values else np.array([]), log_ok)
            ax.set_ylabel(ylabel)
            ax.grid(True, axis="y", linewidth=0.3, color="0.85")
        axes[-1].set_xticks(range(len(speeds)), [_speed(v) for v in speeds])
        axes[-1].set_xlabel(r"$V_\mathrm{ref}$")
        handles = [Patch(color=colour_of(_label(c), j), alpha=0.55, label=_label(c))
                   for j, c in enumerate(ctrls)]
        legend_and_title(fig, handles, title)
    return fig


def plot_paired(runs: pd.DataFrame, metric: str = "max_abs_lat_err_m", a: str = "mpc",
                b: str = "esc", title: str | None = None) -> Figure:  # fmt: skip
    """``metric`` of controller ``a`` (y) against ``b`` (x) on the same ice set, one marker
    colour per speed, log-log, with the diagonal."""
    import matplotlib.pyplot as plt

    ok = _ok(runs)
    markers = ("o", "s", "^", "D", "v", "P")
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 3.2), layout="constrained")
        ax = fig.subplots()
        values = []
        speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
        for i, v in enumerate(speeds):
            at_v = ok[ok["v_ref_mps"] == v]
            xa = at_v[at_v["controller"] == a].drop_duplicates("ice_set").set_index("ice_set")
            xb = at_v[at_v["controller"] == b].drop_duplicates("ice_set").set_index("ice_set")
            common = xa.index.intersection(xb.index)
            if not len(common):
                continue
            y, x = xa.loc[common, metric].to_numpy(float), xb.loc[common, metric].to_numpy(float)
            ax.scatter(x, y, s=9, marker=markers[i % len(markers)], facecolors="none",
                       edgecolors=f"C{i}", linewidths=0.7,
                       label=f"{_speed(v)} (n = {len(common)}, {_label(a)} lower in "
                             f"{int(np.sum(y < x))})")  # fmt: skip
            values += [x, y]
        name = dict((m, lab) for m, lab, _ in METRICS).get(metric, metric)
        if values:
            v = np.concatenate(values)
            v = v[np.isfinite(v) & (v > 0)]
            if v.size:
                lo, hi = v.min() / 1.5, v.max() * 1.5
                ax.plot([lo, hi], [lo, hi], color="0.4", linewidth=0.6, linestyle="--")
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.set_xlim(lo, hi)
                ax.set_ylim(lo, hi)
                ax.set_aspect("equal")
            ax.legend(loc="upper left", frameon=False, fontsize=RC["font.size"] - 2)
        ax.set_xlabel(f"{_label(b)}: {name}")
        ax.set_ylabel(f"{_label(a)}: {name}")
        ax.grid(True, which="major", linewidth=0.3, color="0.85")
        if title:
            ax.set_title(title)
    return fig


def plot_vs_patch_length(runs: pd.DataFrame, axle: str = "rear",
                         metric: str = "max_abs_lat_err_m",
                         title: str | None = None) -> Figure:  # fmt: skip
    """``metric`` against the length of the ice patch on ``axle`` (front, rear, both), one
    panel per speed, a colour per controller."""
    import matplotlib.pyplot as plt

    from drifteval.analysis.stats import patch_length

    ok = _ok(runs)
    ok = ok.assign(_length=patch_length(ok, axle)) if len(ok) else ok
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    ctrls = _controllers(ok) if len(ok) else []
    n = max(len(speeds), 1)
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 0.5 + 1.3 * n), layout="constrained")
        axes = np.atleast_1d(fig.subplots(n, 1, sharex=True, sharey=True))
        name = dict((m, lab) for m, lab, _ in METRICS).get(metric, metric)
        all_y = ok[metric].to_numpy(float) if len(ok) else np.array([])
        for ax, v in zip(axes, speeds):
            at_v = ok[ok["v_ref_mps"] == v]
            for j, c in enumerate(ctrls):
                sel = at_v[at_v["controller"] == c]
                ax.scatter(sel["_length"], sel[metric], s=8, color=colour_of(_label(c), j),
                           alpha=0.75, linewidths=0, label=_label(c))
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, [at_v[metric].to_numpy(float)])
            ax.set_ylabel(f"{_speed(v)}\n{name}", fontsize=RC["font.size"] - 1)
            ax.grid(True, linewidth=0.3, color="0.85")
        _maybe_log(axes[0], all_y, True)
        axes[0].legend(loc="upper left", frameon=False, ncol=max(1, len(ctrls)))
        where = "both axles" if axle == "both" else f"the {axle} axle"
        axes[-1].set_xlabel(f"length of the ice patch on {where} [m]")
        if title:
            fig.suptitle(title)
    return fig


def write_campaign_figures(runs: pd.DataFrame, out_dir: str | Path,
                           formats: tuple[str, ...] = ("png", "svg")) -> list[Path]:  # fmt: skip
    """Every campaign figure into ``out_dir``: ``boxes_<v>mps``, ``boxes_by_speed``,
    ``paired_max_lat_err``, ``max_lat_err_vs_<axle>_patch`` (each axle with patches); one file
    per format. Returns the paths written."""
    import matplotlib.pyplot as plt

    from drifteval.plots.road import save_figure

    out_dir = Path(out_dir)
    ok = _ok(runs)
    figures: list[tuple[str, Figure]] = []
    for v in sorted(ok["v_ref_mps"].unique()) if len(ok) else []:
        figures.append((f"boxes_{v:g}mps", plot_boxes(runs, v)))
    figures.append(("boxes_by_speed", plot_boxes_by_speed(runs)))
    ctrls = set(ok["controller"]) if len(ok) else set()
    if {"mpc", "esc"} <= ctrls:
        figures.append(("paired_max_lat_err", plot_paired(runs)))
    from drifteval.analysis.stats import patch_axles

    for axle in patch_axles(runs):
        figures.append((f"max_lat_err_vs_{axle}_patch", plot_vs_patch_length(runs, axle)))
    paths = []
    for name, fig in figures:
        for fmt in formats:
            paths.append(save_figure(fig, out_dir / f"{name}.{fmt}"))
        plt.close(fig)
    return paths
