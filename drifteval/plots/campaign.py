"""Figures of a campaign (paper Fig. "fig_mc_results" and what goes beyond it), for any arms.

Input: the run rows of a campaign (:func:`drifteval.analysis.stats.load_runs`); arms, the
baseline and the units an arm is paired on are those of :mod:`drifteval.analysis.stats`. The
runs Table I counts are drawn: the ok runs and the runs the controller or the plant ended, with
their metrics (:func:`drifteval.analysis.stats.counted_runs`; the titles and legends say how
many ended); lost runs (``worker_died``, ``timeout``, no metrics) are not. ``arms`` arguments give
the arm order (default sorted); each arm keeps one colour in every figure (:func:`arm_colours`).

- :func:`plot_boxes`: at one speed, box plots per arm of the kind's metrics (S1, S2: mean and
  max lateral error and max |beta|, the paper's 25 m/s figure; S3: min clearance to the oncoming
  car, max off road, max |beta|), outliers (beyond 1.5 IQR) drawn as points and counted;
- :func:`plot_boxes_by_speed`: the same metrics with every speed side by side;
- :func:`plot_paired`: a metric of arm ``a`` against arm ``b`` on the same units, per speed
  (below the diagonal: ``a`` did better in that environment);
- :func:`plot_vs_patch_length`: max lateral error against the length of the ice patch on one
  axle (the paper traces MPC's departures to rear patches longer than 14 m);
- :func:`plot_vs_other`: S3 metrics against a parameter of the oncoming car that varies;
- :func:`campaign_figures`: the figures of a campaign's kind, each with what it shows;
  :func:`write_campaign_figures`: all of them, PNG and SVG, into a folder.

A lateral-error axis turns logarithmic when the data spread over more than
:data:`LOG_RATIO` (departed runs reach 20 m while medians are centimetres); the tick labels
say so. One paper column wide (3.5 in), 8 pt, as :mod:`drifteval.plots.road`; wider with more
than two arms.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from drifteval.analysis import stats
from drifteval.plots.compare import RC, arm_colours
from drifteval.plots.road import legend_and_title

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

LOG_RATIO = 30.0
# metric -> (axis label, may turn logarithmic); clearance and off-road are 0 in many runs
LABELS = {
    "mean_abs_lat_err_m": (r"mean $|e - e_\mathrm{ref}|$ [m]", True),
    "max_abs_lat_err_m": (r"max $|e - e_\mathrm{ref}|$ [m]", True),
    "max_abs_beta_deg": (r"max $|\beta|$ [deg]", False),
    "min_clearance_m": ("min clearance [m]", False),
    "max_off_road_m": ("max off road [m]", False),
}
# kind -> (metric of the paired figures, its file-name stem)
PAIRED_FIGURE = {"s1": ("max_abs_lat_err_m", "max_lat_err"),
                 "s2": ("max_abs_lat_err_m", "max_lat_err"),
                 "s3": ("min_clearance_m", "min_clearance")}
LANE_HALF_WIDTH_M = 1.85  # Table I's departure bound, drawn on the max-error axes
MAX_WIDTH_IN = 7.16  # two paper columns
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _counted(runs: pd.DataFrame) -> pd.DataFrame:
    """The runs drawn: ok and ended (:func:`drifteval.analysis.stats.counted_runs`)."""
    return stats.with_arm(stats.counted_runs(runs))


def _n_ended(frame: pd.DataFrame) -> int:
    return int((stats.outcome(frame) == "ended").sum()) if len(frame) else 0


def _runs_label(frame: pd.DataFrame) -> str:
    """``12 runs`` / ``12 runs (2 ended)``: the runs drawn and how many the controller or the
    plant ended."""
    n_ended = _n_ended(frame)
    return f"{len(frame)} runs" + (f" ({n_ended} ended)" if n_ended else "")


def _order(ok: pd.DataFrame, arms: Sequence[str] | None) -> list[str]:
    return list(arms) if arms is not None else stats.arm_order(None, ok)


def _present(order: Sequence[str], frame: pd.DataFrame) -> list[str]:
    have = set(frame["arm"]) if len(frame) else set()
    return [a for a in order if a in have]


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


def _label(metric: str) -> str:
    return LABELS.get(metric, (metric, False))[0]


def plot_boxes(runs: pd.DataFrame, v_ref_mps: float,
               metrics: Sequence[str] = tuple(stats.BOX_METRICS),
               arms: Sequence[str] | None = None, title: str | None = None) -> Figure:
    """One box-plot panel per metric at ``v_ref_mps``, one box per arm with counted (ok or
    ended) runs; points beyond the whiskers are the outliers, their count under each box."""
    import matplotlib.pyplot as plt

    ok = _counted(runs)
    at_v = ok[ok["v_ref_mps"] == v_ref_mps]
    order = _order(ok, arms)
    colours = arm_colours(order)
    drawn = _present(order, at_v)
    width_in = min(MAX_WIDTH_IN, max(3.5, 0.5 * len(drawn) * len(metrics) + 0.5))
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(width_in, 2.3 + (0.3 if len(drawn) > 2 else 0.0)),
                         layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, len(metrics)))
        for ax, metric in zip(axes, metrics):
            data = [at_v.loc[at_v["arm"] == a, metric].dropna().to_numpy(float) for a in drawn]
            _boxes(ax, data, [str(a) for a in drawn], list(range(1, len(drawn) + 1)),
                   [colours[a] for a in drawn])
            if len(drawn) > 2:
                plt.setp(ax.get_xticklabels(), rotation=40, ha="right")
            ax.set_title(_label(metric), fontsize=RC["font.size"] - 1)
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, data)
            _maybe_log(ax, np.concatenate(data) if data else np.array([]),
                       LABELS.get(metric, ("", False))[1])
            ax.grid(True, axis="y", linewidth=0.3, color="0.85")
        fig.suptitle(title or f"$V_\\mathrm{{ref}}$ = {_speed(v_ref_mps)}, {_runs_label(at_v)}")
    return fig


def _boxes(ax, data, labels, positions, colours, width=0.6) -> None:
    """Boxes with fliers, each in its arm's colour; outlier counts below the axis."""
    if not data:
        ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
        return
    safe = [d if d.size else np.array([np.nan]) for d in data]
    bp = ax.boxplot(safe, positions=positions, widths=width, patch_artist=True,
                    tick_labels=labels, whis=1.5,
                    medianprops={"color": "k", "linewidth": 1.0},
                    flierprops={"marker": "o", "markersize": 2.5, "markeredgewidth": 0.5,
                                "markerfacecolor": "none"})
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


def plot_boxes_by_speed(runs: pd.DataFrame,
                        metrics: Sequence[str] = tuple(stats.BOX_METRICS),
                        arms: Sequence[str] | None = None,
                        title: str | None = None) -> Figure:
    """The metrics stacked; per speed a group with one box per arm."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    ok = _counted(runs)
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    order = _order(ok, arms)
    colours = arm_colours(order)
    drawn = _present(order, ok)
    k = max(len(drawn), 1)
    width = 0.8 / k
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 0.6 + 1.5 * len(metrics)), layout="constrained")
        axes = np.atleast_1d(fig.subplots(len(metrics), 1, sharex=True))
        for ax, metric in zip(axes, metrics):
            all_values = []
            for j, a in enumerate(drawn):
                data = [ok.loc[(ok["arm"] == a) & (ok["v_ref_mps"] == v), metric]
                        .dropna().to_numpy(float) for v in speeds]
                pos = [i + (j - (k - 1) / 2) * width for i in range(len(speeds))]
                _boxes(ax, data, [""] * len(speeds), pos, [colours[a]] * len(pos),
                       width=0.85 * width)
                all_values += list(data)
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, all_values)
            _maybe_log(ax, np.concatenate(all_values) if all_values else np.array([]),
                       LABELS.get(metric, ("", False))[1])
            ax.set_ylabel(_label(metric))
            ax.grid(True, axis="y", linewidth=0.3, color="0.85")
        axes[-1].set_xticks(range(len(speeds)), [_speed(v) for v in speeds])
        axes[-1].set_xlabel(r"$V_\mathrm{ref}$")
        handles = [Patch(color=colours[a], alpha=0.55, label=str(a)) for a in drawn]
        legend_and_title(fig, handles, title)
    return fig


def plot_paired(runs: pd.DataFrame, metric: str, a: str, b: str,
                title: str | None = None) -> Figure:
    """``metric`` of arm ``a`` (y) against arm ``b`` (x) on the same units
    (:func:`drifteval.analysis.stats.pair_keys`), one marker per speed, with the diagonal;
    log-log when the values are positive and spread over more than :data:`LOG_RATIO`."""
    import matplotlib.pyplot as plt

    ok = _counted(runs)
    keys = stats.pair_keys(ok)
    markers = ("o", "s", "^", "D", "v", "P")
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 3.2), layout="constrained")
        ax = fig.subplots()
        values = []
        speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
        for i, v in enumerate(speeds):
            at_v = ok[ok["v_ref_mps"] == v]
            xa = at_v[at_v["arm"] == a].drop_duplicates(keys).set_index(keys)
            xb = at_v[at_v["arm"] == b].drop_duplicates(keys).set_index(keys)
            common = xa.index.intersection(xb.index)
            if not len(common):
                continue
            y, x = xa.loc[common, metric].to_numpy(float), xb.loc[common, metric].to_numpy(float)
            n_ended = _n_ended(xa.loc[common]) + _n_ended(xb.loc[common])
            ax.scatter(x, y, s=9, marker=markers[i % len(markers)], facecolors="none",
                       edgecolors=f"C{i}", linewidths=0.7,
                       label=f"{_speed(v)} (n = {len(common)}, {a} lower in "
                             f"{int(np.sum(y < x))}"
                             f"{f', {n_ended} ended runs' if n_ended else ''})")
            values += [x, y]
        v = np.concatenate(values) if values else np.array([])
        v = v[np.isfinite(v)]
        if v.size:
            if v.min() > 0 and v.max() / v.min() > LOG_RATIO:
                lo, hi = v.min() / 1.5, v.max() * 1.5
                ax.set_xscale("log")
                ax.set_yscale("log")
            else:
                pad = 0.05 * max(v.max() - v.min(), 1e-3)
                lo, hi = v.min() - pad, v.max() + pad
            ax.plot([lo, hi], [lo, hi], color="0.4", linewidth=0.6, linestyle="--")
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
            ax.set_aspect("equal")
            ax.legend(loc="upper left", frameon=False, fontsize=RC["font.size"] - 2)
        ax.set_xlabel(f"{b}: {_label(metric)}")
        ax.set_ylabel(f"{a}: {_label(metric)}")
        ax.grid(True, which="major", linewidth=0.3, color="0.85")
        if title:
            ax.set_title(title)
    return fig


def plot_vs_patch_length(runs: pd.DataFrame, axle: str = "rear",
                         metric: str = "max_abs_lat_err_m", arms: Sequence[str] | None = None,
                         title: str | None = None) -> Figure:
    """``metric`` against the length of the ice patch on ``axle`` (front, rear, both), one
    panel per speed, a colour per arm."""
    import matplotlib.pyplot as plt

    ok = _counted(runs)
    ok = ok.assign(_length=stats.patch_length(ok, axle)) if len(ok) else ok
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    order = _order(ok, arms)
    colours = arm_colours(order)
    drawn = _present(order, ok)
    n = max(len(speeds), 1)
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 0.5 + 1.3 * n), layout="constrained")
        axes = np.atleast_1d(fig.subplots(n, 1, sharex=True, sharey=True))
        all_y = ok[metric].to_numpy(float) if len(ok) else np.array([])
        for ax, v in zip(axes, speeds):
            at_v = ok[ok["v_ref_mps"] == v]
            for a in drawn:
                sel = at_v[at_v["arm"] == a]
                ax.scatter(sel["_length"], sel[metric], s=8, color=colours[a], alpha=0.75,
                           linewidths=0, label=str(a))
            if metric == "max_abs_lat_err_m":
                _lane_bound(ax, [at_v[metric].to_numpy(float)])
            ax.set_ylabel(f"{_speed(v)}\n{_label(metric)}", fontsize=RC["font.size"] - 1)
            ax.grid(True, linewidth=0.3, color="0.85")
        _maybe_log(axes[0], all_y, LABELS.get(metric, ("", False))[1])
        axes[0].legend(loc="upper left", frameon=False, ncol=max(1, min(len(drawn), 4)))
        where = "both axles" if axle == "both" else f"the {axle} axle"
        axes[-1].set_xlabel(f"length of the ice patch on {where} [m]")
        if title:
            fig.suptitle(title)
    return fig


def plot_vs_other(runs: pd.DataFrame, column: str,
                  metrics: Sequence[str] = stats.S3_PAIRED_METRICS,
                  arms: Sequence[str] | None = None,
                  title: str | None = None) -> Figure:
    """S3: each of ``metrics`` (columns of panels) against the oncoming car's parameter
    ``column`` (an ``other_*`` column), one row of panels per speed; a colour per arm, its runs
    as points (side by side at a grid value) and its median per value as a line."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    ok = _counted(runs)
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    order = _order(ok, arms)
    colours = arm_colours(order)
    drawn = _present(order, ok)
    grid = np.unique(ok[column].dropna().to_numpy(float)) if len(ok) else np.array([])
    step = float(np.min(np.diff(grid))) if grid.size > 1 else 1.0
    dodge = 0.5 * step / max(len(drawn), 1)  # arms side by side within a grid step
    n = max(len(speeds), 1)
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 0.7 + 1.4 * n), layout="constrained")
        axes = np.atleast_2d(fig.subplots(n, len(metrics), sharex=True, squeeze=False))
        for row, v in zip(axes, speeds):
            at_v = ok[ok["v_ref_mps"] == v]
            for ax, metric in zip(row, metrics):
                for j, a in enumerate(drawn):
                    sel = at_v[at_v["arm"] == a]
                    x = sel[column].to_numpy(float) + (j - (len(drawn) - 1) / 2) * dodge
                    ax.scatter(x, sel[metric], s=7, color=colours[a], alpha=0.6, linewidths=0)
                    med = sel.groupby(column)[metric].median()
                    ax.plot(med.index.to_numpy(float), med.to_numpy(float), color=colours[a],
                            linewidth=0.9)
                ax.set_title(f"{_speed(v)}: {_label(metric)}", fontsize=RC["font.size"] - 1)
                ax.grid(True, linewidth=0.3, color="0.85")
        for ax in axes[-1]:
            ax.set_xlabel(column.removeprefix("other_"))
        handles = [Line2D([], [], color=colours[a], marker="o", markersize=3, label=str(a))
                   for a in drawn]
        legend_and_title(fig, handles, title)
    return fig


def _safe(name: str) -> str:
    return _UNSAFE.sub("_", str(name))


def campaign_figures(runs: pd.DataFrame, spec: Mapping[str, Any] | None = None,
                     ) -> Iterator[tuple[str, dict[str, Any], Figure]]:
    """The figures of the campaign, lazily: ``(file stem, what it shows, figure)``. ``spec``
    (the manifest or its ``spec``) gives the kind, the arm order and the baseline; without it
    they come from ``runs`` (:mod:`drifteval.analysis.stats`). What it shows is a dict with
    ``kind`` (``boxes``, ``boxes_by_speed``, ``paired``, ``vs_patch``, ``vs_other``) and the
    figure's ``v_ref_mps``, ``arm``, ``baseline``, ``metric``, ``axle`` or ``column``. The caller
    closes each figure."""
    kind = stats.campaign_kind(spec, runs)
    ok = _counted(runs)
    arms = stats.arm_order(spec, runs)
    metrics = tuple(stats.KIND_BOX_METRICS[kind])
    speeds = sorted(ok["v_ref_mps"].unique()) if len(ok) else []
    for v in speeds:
        yield (f"boxes_{v:g}mps", {"kind": "boxes", "v_ref_mps": float(v)},
               plot_boxes(runs, v, metrics, arms))
    if len(speeds) > 1:
        yield ("boxes_by_speed", {"kind": "boxes_by_speed"},
               plot_boxes_by_speed(runs, metrics, arms))
    if not len(ok):
        return
    baseline = stats.baseline_arm(spec, arms)
    metric, stem = PAIRED_FIGURE[kind]
    with_runs = set(ok["arm"])
    for arm in (a for a in arms if a != baseline and {a, baseline} <= with_runs):
        yield (f"paired_{stem}_{_safe(arm)}_vs_{_safe(baseline)}",
               {"kind": "paired", "arm": arm, "baseline": baseline, "metric": metric},
               plot_paired(runs, metric, arm, baseline))
    if kind == "s3":
        for column in stats.other_columns(ok):
            yield (f"s3_vs_{column.removeprefix('other_')}", {"kind": "vs_other", "column": column},
                   plot_vs_other(runs, column, arms=arms))
        return
    for axle in stats.patch_axles(ok):
        yield (f"max_lat_err_vs_{axle}_patch", {"kind": "vs_patch", "axle": axle},
               plot_vs_patch_length(runs, axle, arms=arms))


def write_campaign_figures(runs: pd.DataFrame, out_dir: str | Path,
                           formats: tuple[str, ...] = ("png", "svg"),
                           spec: Mapping[str, Any] | None = None,
                           log: Callable[[str], None] | None = None) -> list[Path]:
    """Every figure of :func:`campaign_figures` into ``out_dir``: ``boxes_<v>mps``,
    ``boxes_by_speed`` (more than one speed), ``paired_<metric>_<arm>_vs_<baseline>`` (each arm
    but the baseline), ``max_lat_err_vs_<axle>_patch`` (S1, S2: each axle with patches) or
    ``s3_vs_<parameter>`` (S3: each varying parameter of the oncoming car); one file per format.
    Returns the paths written. The figures need no controller: one the spec names by an import
    path is code and is not imported (``log``, default stderr, gets a one-line note on it)."""
    import matplotlib.pyplot as plt

    from drifteval.campaign.spec import code_arms_of_spec, code_note
    from drifteval.control.registry import no_import_paths
    from drifteval.plots.road import save_figure

    note = code_note(code_arms_of_spec(dict(spec) if spec is not None else None))
    if note is not None:
        (log or (lambda text: print(text, file=sys.stderr, flush=True)))(note)
    out_dir = Path(out_dir)
    paths = []
    with no_import_paths():
        for name, _, fig in campaign_figures(runs, spec):
            for fmt in formats:
                paths.append(save_figure(fig, out_dir / f"{name}.{fmt}"))
            plt.close(fig)
    return paths
