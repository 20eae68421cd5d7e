"""States and inputs of one run against ``s``, ice patches shaded (the paper's S2 figure).

Panels, top to bottom: speed ``V``, lateral error ``e - e_ref`` (with the lane bound at half a
lane), sideslip ``beta`` in degrees, yaw rate ``r`` (and the ESC's intended yaw rate when the
trace has it), steering ``delta``, and the torques (engine and the four brakes, kN m). Where the
trace has ``esc_active``, the ESC's interventions are marked on the yaw-rate panel. Works
headless: pyplot is imported inside the function and nothing is shown.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drifteval.plots.road import (
    AXLE_ORDER, FONTSIZE, PATCH_COLOURS, PATCH_LABELS, legend_and_title,
)

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

    from drifteval.scenario.scenarios import Scenario

FIGSIZE_IN = (3.5, 6.5)
BRAKE_STYLES = (
    ("tau_brake_fl_Nm", "brake fl", "tab:blue", "-"),
    ("tau_brake_fr_Nm", "brake fr", "tab:cyan", "--"),
    ("tau_brake_rl_Nm", "brake rl", "tab:red", "-"),
    ("tau_brake_rr_Nm", "brake rr", "tab:orange", "--"),
)


def run_title(trace: pd.DataFrame, scenario: Scenario) -> str:
    """``"MPC, S2, 25 m/s"``: the controller stored with the trace, the scenario, the speed; in
    S3 also the outcome (collision, clearance, off road, sideslip) if the metrics are stored."""
    controller = str(trace.attrs.get("controller") or "run").upper()
    title = f"{controller}, {scenario.kind.upper()}, {scenario.v_ref_mps:g} m/s"
    m = trace.attrs.get("metrics") or {}
    if scenario.other is not None and "collided" in m:
        title += (f": collided {'yes' if m['collided'] else 'no'}, min clearance "
                  f"{m.get('min_clearance_m') or 0.0:.2f} m, off road "
                  f"{m.get('max_off_road_m') or 0.0:.2f} m, max |beta| "
                  f"{m.get('max_abs_beta_deg') or 0.0:.0f} deg")
    return title


def plot_trace(trace: pd.DataFrame, scenario: Scenario, title: str | None = None) -> Figure:
    """Draw ``trace`` (a :func:`drifteval.sim.closed_loop.run` trace) into a new figure."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    s = trace["s_m"].to_numpy()
    rc = {"font.size": FONTSIZE, "axes.titlesize": FONTSIZE, "axes.labelsize": FONTSIZE,
          "legend.fontsize": FONTSIZE - 2, "xtick.labelsize": FONTSIZE,
          "ytick.labelsize": FONTSIZE}
    with plt.rc_context(rc):
        fig = plt.figure(figsize=FIGSIZE_IN, layout="constrained")
        axes = fig.subplots(6, 1, sharex=True)
        ax_v, ax_e, ax_beta, ax_r, ax_delta, ax_tau = axes

        ax_v.plot(s, trace["V_mps"], color="k", linewidth=0.9)
        ax_v.axhline(scenario.v_ref_mps, color="0.5", linewidth=0.6, linestyle=":")
        ax_v.set_ylabel("V [m/s]")

        ax_e.plot(s, trace["e_m"] - scenario.e_ref_m, color="k", linewidth=0.9)
        for bound in (-scenario.lane_half_width_m, scenario.lane_half_width_m):
            ax_e.axhline(bound, color="0.5", linewidth=0.6, linestyle=":")
        ax_e.set_ylabel(r"$e - e_\mathrm{ref}$ [m]")

        ax_beta.plot(s, np.degrees(trace["beta_rad"]), color="k", linewidth=0.9)
        ax_beta.set_ylabel(r"$\beta$ [deg]")

        ax_r.plot(s, trace["r_radps"], color="k", linewidth=0.9, label="r")
        if "esc_r_intended_radps" in trace:
            ax_r.plot(s, trace["esc_r_intended_radps"], color="tab:purple", linewidth=0.7,
                      linestyle="--", label=r"$r_\mathrm{intended}$")
        if "esc_active" in trace and trace["esc_active"].any():
            spans = _intervals(s, trace["esc_active"].to_numpy() > 0.5)
            for i, (a, b) in enumerate(spans):
                ax_r.axvspan(a, b, color="tab:purple", alpha=0.3, linewidth=0,
                             label="ESC active" if i == 0 else None)
        ax_r.set_ylabel("r [rad/s]")
        ax_r.legend(loc="upper right", frameon=False, ncol=3)

        ax_delta.plot(s, trace["delta_rad"], color="k", linewidth=0.9)
        ax_delta.set_ylabel(r"$\delta$ [rad]")

        ax_tau.plot(s, trace["tau_eng_Nm"] / 1e3, color="k", linewidth=0.9, label="engine")
        for column, label, colour, style in BRAKE_STYLES:
            if column in trace:
                ax_tau.plot(s, trace[column] / 1e3, color=colour, linestyle=style,
                            linewidth=0.8, label=label)
        ax_tau.set_ylabel(r"$\tau$ [kN m]")
        ax_tau.set_xlabel("s [m]")
        ax_tau.legend(loc="lower right", frameon=False, ncol=3)

        axles = [p.axle for p in scenario.patches]
        for ax in axes:
            for patch in scenario.patches:
                ax.axvspan(patch.start_m, patch.end_m, color=PATCH_COLOURS[patch.axle],
                           alpha=0.25, linewidth=0)
            ax.grid(True, linewidth=0.3, color="0.85")
        if s.size:
            ax_tau.set_xlim(float(np.min(s)), float(np.max(s)))
        handles = [Patch(color=PATCH_COLOURS[a], alpha=0.4, label=PATCH_LABELS[a])
                   for a in AXLE_ORDER if a in axles]
        legend_and_title(fig, handles, title)
    return fig


def _intervals(s: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """``[(s_start, s_end), ...]`` of the runs of True in ``mask``, each widened by half a
    sample on both sides so a single active sample still shows."""
    if not mask.any():
        return []
    ds = np.diff(s, prepend=s[0], append=s[-1])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    out = []
    for start, stop in zip(edges[::2], edges[1::2]):
        out.append((s[start] - 0.5 * ds[start], s[stop - 1] + 0.5 * ds[stop]))
    return out
