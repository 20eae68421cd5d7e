"""Runs overlaid against ``s`` (MPC blue, ESC orange, as the paper), ice patches shaded.

- :func:`plot_runs`: states and inputs of one or more runs of the same scenario, panels chosen
  by a layout: ``"s1"`` (V, e - e_ref, delta, torques: paper Fig. "fig_slowdown_states_ctls"),
  ``"s2"`` (V, e - e_ref, beta, r, delta, torques: Fig. "fig_icepatch_states_ctls") or
  ``"compare"`` (V, e - e_ref, beta, r, delta: Fig. "fig_icepatch_compare_states").
- :func:`plot_stability`: largest real part of the eigenvalues of A, ``d rdot / d delta`` and
  ``d betadot / d delta`` (:func:`drifteval.analysis.stability.stability_table`; Fig.
  "fig_icepatch_compare_stab_ctl").

Same sizes and fonts as :mod:`drifteval.plots.road` and :mod:`drifteval.plots.trace` (one paper
column, 3.5 in wide, 8 pt). Works headless: pyplot is imported inside the functions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from drifteval.plots.road import AXLE_ORDER, FONTSIZE, PATCH_COLOURS, PATCH_LABELS

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

    from drifteval.scenario.scenarios import Scenario

CONTROLLER_COLOURS = {"MPC": "tab:blue", "ESC": "tab:orange"}
LAYOUTS = {
    "s1": ("V", "e", "delta", "tau"),
    "s2": ("V", "e", "beta", "r", "delta", "tau"),
    "compare": ("V", "e", "beta", "r", "delta"),
}
PANEL_HEIGHT_IN = 1.05
RC = {"font.size": FONTSIZE, "axes.titlesize": FONTSIZE, "axes.labelsize": FONTSIZE,
      "legend.fontsize": FONTSIZE - 1, "xtick.labelsize": FONTSIZE, "ytick.labelsize": FONTSIZE}


def arm_colours(arms: Sequence[str]) -> dict[str, str]:
    """One colour (hex) per arm: the paper's for ``mpc`` and ``esc``, the other arms the
    remaining colours of matplotlib's tab10 cycle in the order of ``arms``."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    fixed = {a: to_hex(CONTROLLER_COLOURS[str(a).upper()]) for a in arms
             if str(a).upper() in CONTROLLER_COLOURS}
    free = [to_hex(c) for c in colormaps["tab10"].colors if to_hex(c) not in fixed.values()]
    rest = [a for a in arms if a not in fixed]
    return {a: fixed.get(a) or free[rest.index(a) % len(free)] for a in arms}


def label_colours(labels) -> dict[str, str]:
    """The colour of each run label: that of its arm (the label's first word) by
    :func:`arm_colours`, so an arm has the same colour here as in the campaign figures."""
    arm = {label: (str(label).split() or [""])[0].lower() for label in labels}
    colours = arm_colours(list(dict.fromkeys(arm.values())))
    return {label: colours[arm[label]] for label in labels}


def run_labels(controllers: list[str | None], names: list[str]) -> list[str]:
    """The legend label of each run: its controller in upper case (``names[i]``, the file
    name, without one), followed by the file name where two runs share a label."""
    first = [str(c or n).upper() for c, n in zip(controllers, names)]
    return [f if first.count(f) == 1 else f"{f} ({n})" for f, n in zip(first, names)]


def around(s_window: tuple[float, float], margin: float = 0.1) -> tuple[float, float]:
    """``s_window`` widened by ``margin`` of its length on each side, to show what led in and
    out of it."""
    pad = margin * (s_window[1] - s_window[0])
    return (s_window[0] - pad, s_window[1] + pad)


def _shade(ax, scenario: Scenario, s_range) -> None:
    for patch in scenario.patches:
        if s_range is None or (patch.end_m >= s_range[0] and patch.start_m <= s_range[1]):
            ax.axvspan(patch.start_m, patch.end_m, color=PATCH_COLOURS[patch.axle], alpha=0.25,
                       linewidth=0)


def _patch_legend(fig, scenario: Scenario, s_range) -> None:
    from matplotlib.patches import Patch

    axles = [p.axle for p in scenario.patches
             if s_range is None or (p.end_m >= s_range[0] and p.start_m <= s_range[1])]
    handles = [Patch(color=PATCH_COLOURS[a], alpha=0.4, label=PATCH_LABELS[a])
               for a in AXLE_ORDER if a in axles]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)


def _clip(frame: pd.DataFrame, s_range):
    if s_range is None:
        return frame
    s = frame["s_m"]
    return frame[(s >= s_range[0]) & (s <= s_range[1])]


# the state panels of plot_runs: panel -> the line it draws of a trace (of scenario)
STATE_LINES = {
    "V": lambda tr, scenario: tr["V_mps"],
    "e": lambda tr, scenario: tr["e_m"] - scenario.e_ref_m,
    "beta": lambda tr, scenario: np.degrees(tr["beta_rad"]),
    "r": lambda tr, scenario: tr["r_radps"],
    "delta": lambda tr, scenario: tr["delta_rad"],
}
PANEL_YLABELS = {"V": "V [m/s]", "e": r"$e - e_\mathrm{ref}$ [m]", "beta": r"$\beta$ [deg]",
                 "r": "r [rad/s]", "delta": r"$\delta$ [rad]", "tau": r"$\tau$ [kN m]"}
BRAKE_COLUMNS = ("tau_brake_fl_Nm", "tau_brake_fr_Nm", "tau_brake_rl_Nm", "tau_brake_rr_Nm")


def plot_runs(traces: dict[str, pd.DataFrame], scenario: Scenario, layout: str = "compare",
              s_range: tuple[float, float] | None = None, title: str | None = None) -> Figure:
    """Overlay ``traces`` (label -> :func:`drifteval.sim.closed_loop.run` trace, all of
    ``scenario``) in the panels of ``layout`` (:data:`LAYOUTS`), optionally only over
    ``s_range = (s_min, s_max)``. With one trace the torque panel shows the engine and all four
    brakes; with several, each run's engine (solid) and total brake torque (dashed)."""
    import matplotlib.pyplot as plt

    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not traces:
        raise ValueError("need at least one trace")
    panels = LAYOUTS[layout]
    single = len(traces) == 1
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 0.6 + PANEL_HEIGHT_IN * len(panels)), layout="constrained")
        axes = fig.subplots(len(panels), 1, sharex=True)
        ax_of = dict(zip(panels, np.atleast_1d(axes)))
        colours = label_colours(traces)
        for label, trace in traces.items():
            tr = _clip(trace, s_range)
            colour = "k" if single else colours[label]
            _draw_states(ax_of, tr, scenario, colour, label)
            if "tau" in ax_of:
                if single:
                    _draw_each_torque(ax_of["tau"], tr)
                else:
                    _draw_engine_and_brakes(ax_of["tau"], tr, colour, label)
        _label_panels(ax_of, scenario, single)
        for ax in ax_of.values():
            _shade(ax, scenario, s_range)
            ax.grid(True, linewidth=0.3, color="0.85")
        last = ax_of[panels[-1]]
        last.set_xlabel("s [m]")
        if s_range is not None:
            last.set_xlim(*s_range)
        if not single:
            ax_of[panels[0]].legend(loc="best", frameon=False, ncol=len(traces))
        _patch_legend(fig, scenario, s_range)
        if title:
            fig.suptitle(title)
    return fig


def _draw_states(ax_of: dict, tr: pd.DataFrame, scenario: Scenario, colour, label: str) -> None:
    """One run's line in each state panel of ``ax_of`` (:data:`STATE_LINES`)."""
    s = tr["s_m"].to_numpy()
    for panel, line in STATE_LINES.items():
        if panel in ax_of:
            ax_of[panel].plot(s, line(tr, scenario), color=colour, linewidth=0.9, label=label)


def _draw_each_torque(ax, tr: pd.DataFrame) -> None:
    """A single run's engine torque and each wheel's brake torque [kN m]."""
    from drifteval.plots.trace import BRAKE_STYLES

    s = tr["s_m"].to_numpy()
    ax.plot(s, tr["tau_eng_Nm"] / 1e3, color="k", linewidth=0.9, label="engine")
    for column, name, colour, style in BRAKE_STYLES:
        if column in tr:
            ax.plot(s, tr[column] / 1e3, color=colour, linestyle=style, linewidth=0.8, label=name)


def _draw_engine_and_brakes(ax, tr: pd.DataFrame, colour, label: str) -> None:
    """One of several runs' engine torque (solid) and total brake torque (dashed) [kN m]."""
    s = tr["s_m"].to_numpy()
    brake = sum(tr[col] for col in BRAKE_COLUMNS)
    ax.plot(s, tr["tau_eng_Nm"] / 1e3, color=colour, linewidth=0.9, label=f"{label} engine")
    ax.plot(s, brake / 1e3, color=colour, linewidth=0.8, linestyle="--",
            label=f"{label} brakes")


def _label_panels(ax_of: dict, scenario: Scenario, single: bool) -> None:
    """Each panel's y label; the reference speed and the lane's half width as dotted lines; the
    torque panel's legend."""
    if "V" in ax_of:
        ax_of["V"].axhline(scenario.v_ref_mps, color="0.5", linewidth=0.6, linestyle=":")
    if "e" in ax_of:
        for bound in (-scenario.lane_half_width_m, scenario.lane_half_width_m):
            ax_of["e"].axhline(bound, color="0.5", linewidth=0.6, linestyle=":")
    for panel, ax in ax_of.items():
        ax.set_ylabel(PANEL_YLABELS[panel])
    if "tau" in ax_of:
        # framed and placed where it hides least: the torques fill most of the panel
        ax_of["tau"].legend(loc="best", ncol=3 if single else 2, fontsize=FONTSIZE - 2,
                            frameon=True, framealpha=0.85, edgecolor="none",
                            handlelength=1.5, columnspacing=0.8, borderpad=0.2)


def plot_stability(tables: dict[str, pd.DataFrame], scenario: Scenario,
                   s_range: tuple[float, float] | None = None,
                   title: str | None = None) -> Figure:
    """Three panels against ``s``: largest Re(eig) of A over the vehicle states (zero line =
    the stability boundary, unstable stretches shaded per run), ``d rdot / d delta`` and
    ``d betadot / d delta``; one line per ``tables`` entry (label -> stability table)."""
    import matplotlib.pyplot as plt

    from drifteval.analysis.stability import spans

    with plt.rc_context(RC):
        fig = plt.figure(figsize=(3.5, 3.9), layout="constrained")
        ax_eig, ax_r, ax_b = fig.subplots(3, 1, sharex=True)
        n = len(tables)
        colours = label_colours(tables)
        for i, (label, table) in enumerate(tables.items()):
            tb = _clip(table, s_range)
            s = tb["s_m"].to_numpy()
            c = colours[label]
            ax_eig.plot(s, tb["max_real_eig_1ps"], color=c, linewidth=0.9, label=label)
            ax_r.plot(s, tb["drdot_ddelta_1ps2"], color=c, linewidth=0.9, label=label)
            ax_b.plot(s, tb["dbetadot_ddelta_1ps"], color=c, linewidth=0.9, label=label)
            # unstable stretches as a thin bar per run along the top of the eigenvalue panel
            for sp in spans(tb["t_s"], s, tb["unstable"].to_numpy(dtype=bool)):
                ax_eig.axvspan(sp.s_start_m, sp.s_end_m, ymin=1.0 - 0.05 * (i + 1),
                               ymax=1.0 - 0.05 * i, color=c,
                               alpha=0.8, linewidth=0)
        ax_eig.axhline(0.0, color="k", linewidth=0.6)
        ax_eig.set_ylabel(r"max Re$(\lambda_A)$ [1/s]")
        ax_r.set_ylabel(r"$\partial\dot r/\partial\delta$ [1/s$^2$]")
        ax_b.set_ylabel(r"$\partial\dot\beta/\partial\delta$ [1/s]")
        ax_b.set_xlabel("s [m]")
        for ax in (ax_eig, ax_r, ax_b):
            _shade(ax, scenario, s_range)
            ax.grid(True, linewidth=0.3, color="0.85")
        if s_range is not None:
            ax_b.set_xlim(*s_range)
        ax_eig.legend(loc="upper right", frameon=False, ncol=max(1, n),
                      bbox_to_anchor=(1.0, 0.9))
        _patch_legend(fig, scenario, s_range)
        if title:
            fig.suptitle(title)
    return fig
