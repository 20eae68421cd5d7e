"""The figure of an ``[estimate]`` campaign: one row of two panels per chain (speed and [loop]
grid point), from :func:`drifteval.analysis.adaptive.chain_stages`.

- Left: the driving arm's P(failure) after each stage with its 95 % interval, against the
  draws spent so far (:func:`~drifteval.analysis.rare_plan.final_estimate` of the stages up
  to it, so the last point is the table's). Exploring stages (shaded; open markers) give the
  estimate pooled over the exploration by the balance heuristic; estimating stages (filled)
  the importance-sampling estimate over the estimation stages so far. With no failure seen, P = 0 and a down-pointing marker stands at the
  one-sided upper bound. The other arms, which ran the estimation draws only, have their final
  P with its interval to the right of the last stage. The axis is logarithmic when the values
  span more than a factor :data:`LOG_RATIO`; a lower bound at or below 0 then ends at the
  axis' foot.
- Right: the driving arm's failure margins, stage by stage over the same draws axis (a box of
  the quartiles with whiskers to 1.5 IQR, and every draw as a point), the line 0 below which a
  run failed, and each exploring stage's cross-entropy level (the elite quantile of its
  margins, floored at 0), to which the next proposal was refitted.

Sizes and fonts as :mod:`drifteval.plots.compare` (8 pt), two paper columns wide; an arm keeps
its colour of the campaign figures (:func:`drifteval.plots.compare.arm_colours`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from drifteval.plots.compare import RC, arm_colours
from drifteval.sim.metrics import EVENTS, MARGIN_UNITS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from drifteval.analysis.adaptive import ChainStages

LOG_RATIO = 10.0
WIDTH_IN = 7.16  # two paper columns
ROW_HEIGHT_IN = 2.5
EXPLORING_COLOUR = "0.45"
# translucent, so that a failure under an exploring stage shows as both
EXPLORING_SHADE = (0.5, 0.5, 0.5, 0.16)
FAILURE_SHADE = (0.84, 0.15, 0.16, 0.11)
LEVEL_COLOUR = "tab:red"


def margin_scale(events: Sequence[str]) -> tuple[float, str]:
    """``(factor, unit)``: a failure margin as :func:`drifteval.sim.metrics.failure_margin`
    gives it (each event's margin over its unit's weight in
    :data:`~drifteval.sim.metrics.MARGIN_UNITS`) times ``factor`` reads in ``unit``: one
    event's margin in that event's own unit, several events' on the common scale."""
    units = list(dict.fromkeys(EVENTS[e][1] for e in events))
    if len(units) == 1:
        return MARGIN_UNITS[units[0]], units[0]
    alike = ", ".join(f"{MARGIN_UNITS[u]:g} {u}" for u in units if u != "m")
    return 1.0, f"m; {alike} count as 1 m"


def plot_estimate(chains: Sequence[ChainStages], events: Sequence[str], *,
                  colours: Mapping[str, str] | None = None,
                  title: str | None = None) -> Figure:
    """The estimate's figure (the module docstring): a row per chain of ``chains``; ``events``
    the spec's failure events (their names and the margin's unit); ``colours`` by arm
    (default :func:`arm_colours` of the first chain's arms; the report passes the grid's)."""
    import matplotlib.pyplot as plt

    arms = list(chains[0].config.arms) if chains else []
    colours = dict(colours or arm_colours(arms))
    event = " or ".join(events)
    drawn: set[str] = set()  # what the legend explains
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(WIDTH_IN, 0.8 + ROW_HEIGHT_IN * max(len(chains), 1)),
                         layout="constrained")
        axes = np.atleast_2d(fig.subplots(max(len(chains), 1), 2, squeeze=False))
        for (ax_p, ax_m), cs in zip(axes, chains):
            if not cs.stages:
                for ax in (ax_p, ax_m):
                    ax.text(0.5, 0.5, "no stage has run yet", ha="center", va="center",
                            transform=ax.transAxes)
                ax_p.set_title(_chain_title(cs), loc="left")
                continue
            drawn |= _probability_panel(ax_p, cs, colours, event)
            drawn |= _margins_panel(ax_m, cs, colours, events)
        handles = _legend(drawn, arms, colours)
        if handles:
            fig.legend(handles=handles, loc="outside lower center",
                       ncol=min(len(handles), 4), frameon=False)
        fig.suptitle(title or f"P({event}) stage by stage; 95 % intervals")
    return fig


def _legend(drawn: set[str], arms: Sequence[str], colours: Mapping[str, str]) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    driving = arms[0] if arms else ""
    entries = {
        "explore": Line2D([], [], color=EXPLORING_COLOUR, marker="o", markerfacecolor="white",
                          ls="", label=f"{driving} exploring: pooled estimate"),
        "estimate": Line2D([], [], color=colours.get(driving, "k"), marker="o", ls="",
                           label=f"{driving} estimating"),
        **{f"final {a}": Line2D([], [], color=colours.get(a, "k"), marker="s", ls="",
                                label=f"{a}, final") for a in arms[1:]},
        "bound": Line2D([], [], color="0.3", marker="v", markerfacecolor="white", ls="",
                        label="upper bound (no failure)"),
        "level": Line2D([], [], color=LEVEL_COLOUR, lw=1.5, label="CE level of the stage"),
        "exploring": Patch(color=EXPLORING_SHADE, label="exploring stages"),
        "failure": Patch(color=FAILURE_SHADE, label="failure: margin < 0"),
    }
    return [handle for key, handle in entries.items() if key in drawn]


def _chain_title(cs: ChainStages) -> str:
    where = f"$V_\\mathrm{{ref}}$ = {cs.chain.v_ref_mps:g} m/s"
    return where + (f", {cs.chain.grid_point}" if cs.chain.grid_point else "")


def _explored_runs(cs: ChainStages) -> int:
    return sum(s.record.kind == "explore" for s in cs.stages) * cs.config.runs_per_stage


def _shade_exploration(ax, cs: ChainStages) -> set[str]:
    explored = _explored_runs(cs)
    if explored:
        ax.axvspan(0, explored, color=EXPLORING_SHADE, zorder=0, lw=0)
    return {"exploring"} if explored else set()


def _probability_panel(ax, cs: ChainStages, colours: Mapping[str, str], event: str) -> set[str]:
    driving = cs.config.driving_arm
    final = cs.stages[-1].result
    marks = []  # (x, estimate, colour, filled, marker, legend key)
    for s in cs.stages:
        exploring = s.record.kind == "explore"
        marks.append((s.runs, s.result.arms[driving],
                      EXPLORING_COLOUR if exploring else colours.get(driving, "k"),
                      not exploring, "o", s.record.kind))
    last = cs.stages[-1].runs
    step = 0.045 * last
    for j, arm in enumerate(cs.config.arms[1:], start=1):
        est = final.arms[arm]
        if est.runs and np.isfinite(est.p):
            marks.append((last + j * step, est, colours.get(arm, "k"), True, "s", f"final {arm}"))
    values = np.array([v for _, e, *_ in marks for v in (e.p, e.ci_low, e.ci_high)], float)
    positive = values[np.isfinite(values) & (values > 0)]
    log = positive.size > 0 and positive.max() / positive.min() > LOG_RATIO
    foot = positive.min() / 2.0 if log else 0.0
    drawn = set()
    for x, est, colour, filled, marker, key in marks:
        face = colour if filled else "white"
        low = max(est.ci_low, foot) if np.isfinite(est.ci_low) else foot
        if est.p > 0:
            ax.errorbar([x], [est.p], yerr=[[est.p - low], [est.ci_high - est.p]], color=colour,
                        marker=marker, markerfacecolor=face, markersize=4, capsize=2, lw=0.9)
            drawn.add(key)
        else:  # no failure: the one-sided bound, P below it
            ax.plot([x, x], [foot, est.ci_high], color=colour, lw=0.6, alpha=0.6)
            ax.plot([x], [est.ci_high], color=colour, marker="v", markerfacecolor=face,
                    markersize=5, ls="")
            drawn |= {"bound", key}
    if log:
        ax.set_yscale("log")
        ax.set_ylim(bottom=foot)
    ax.set_xlim(0, last + max(len(cs.config.arms), 1.5) * step)
    ax.set_xlabel("draws spent (runs of the driving arm)")
    ax.set_ylabel(f"P({event})")
    ax.grid(True, axis="y", linewidth=0.3, color="0.85")
    est = final.arms[driving]
    told = (f"no failure, P $\\leq$ {est.ci_high:.3g}" if est.p == 0 else
            f"{est.p:.3g} [{est.ci_low:.3g}, {est.ci_high:.3g}]")
    ax.set_title(f"{_chain_title(cs)}\n{driving} {told}\n{final.status}, "
                 f"{final.exploration_runs} exploring and {final.estimation_runs} estimating "
                 "draws", loc="left")  # three lines: a grid point's label is long
    return drawn | _shade_exploration(ax, cs)


def _margins_panel(ax, cs: ChainStages, colours: Mapping[str, str],
                   events: Sequence[str]) -> set[str]:
    driving, n = cs.config.driving_arm, cs.config.runs_per_stage
    scale, unit = margin_scale(events)
    rng = np.random.default_rng(0)  # the strip's jitter only
    levels = scale * np.asarray(cs.stages[-1].result.levels, float)
    drawn = {"failure"}
    for k, s in enumerate(cs.stages):
        exploring = s.record.kind == "explore"
        colour = EXPLORING_COLOUR if exploring else colours.get(driving, "k")
        centre, margins = (k + 0.5) * n, scale * np.asarray(s.record.margins, float)
        box = ax.boxplot([margins], positions=[centre], widths=0.7 * n, showfliers=False,
                         whis=1.5, patch_artist=True, manage_ticks=False,
                         medianprops={"color": "k", "linewidth": 0.9},
                         whiskerprops={"color": colour}, capprops={"color": colour})
        box["boxes"][0].set(facecolor=colour, alpha=0.25, edgecolor=colour)
        jitter = rng.uniform(-0.3, 0.3, margins.size) * n
        ax.scatter(centre + jitter, margins, s=2.0, color=colour, alpha=0.5, lw=0,
                   rasterized=True)
        if exploring and k < len(levels):
            ax.hlines(levels[k], k * n + 0.08 * n, (k + 1) * n - 0.08 * n, color=LEVEL_COLOUR,
                      lw=1.5, zorder=3)
            drawn.add("level")
    ax.axhline(0.0, color="k", lw=0.8)
    bottom = min(ax.get_ylim()[0], -0.05 * abs(ax.get_ylim()[1]))
    ax.axhspan(bottom, 0.0, color=FAILURE_SHADE, zorder=0.5, lw=0)
    ax.set_ylim(bottom=bottom)
    ax.set_xlim(0, len(cs.stages) * n)
    ax.set_xlabel("draws spent (each stage's draws)")
    ax.set_ylabel(f"{driving}'s failure margin [{unit}]")
    ax.grid(True, axis="y", linewidth=0.3, color="0.85")
    ax.set_title(f"{driving}'s failure margins\n{len(cs.stages)} stages of {n} draws",
                 loc="left")
    return drawn | _shade_exploration(ax, cs)
