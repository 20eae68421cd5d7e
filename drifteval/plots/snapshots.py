"""Snapshots of the two cars on the road (the paper's S3 figure, "fig_avoidado_svse").

Stacked panels, each a stretch of the road in global coordinates, rotated so that the road runs
left to right (a rigid rotation: distances and headings are true), with both cars drawn as their
body rectangles at a few instants (later instants darker) and their paths over the whole window.
A car's rectangle is aligned with its BODY heading and an arrow from its centre points along its
VELOCITY, so sideslip shows as the angle between the two; the ego's sideslip at each instant is
written next to it. The other car's ice patch is shaded in its lane. Works headless.

Default instants: a window around the closest approach (from 1.6 s before to 2.4 s after the
smallest clearance; for a run that ends sooner, e.g. at a collision, the 4 s before its end)
split into ``n_panels`` panels of ``per_panel`` instants each.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from drifteval.plots.compare import RC
from drifteval.plots.road import FONTSIZE

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

    from drifteval.scenario.scenarios import Scenario

EGO_COLOUR, OTHER_COLOUR = "tab:blue", "tab:red"
ICE_COLOUR = "tab:cyan"
WINDOW_S = (-1.6, 2.4)  # default window around the closest approach
MARGIN_M = 8.0
MIN_HALF_SPAN_M = 30.0  # a panel shows at least 60 m of road (a common scale, mostly)
REQUIRED = ("t_s", "X_m", "Y_m", "psi_rad", "vx_mps", "vy_mps", "beta_rad",
            "other_X_m", "other_Y_m", "other_psi_rad", "other_beta_rad")


def default_times(trace: pd.DataFrame, n_panels: int = 3, per_panel: int = 4) -> list[list[float]]:
    """Snapshot instants, one list per panel, picked from the trace's own instants."""
    t = trace["t_s"].to_numpy()
    if "clearance_m" in trace and np.isfinite(trace["clearance_m"]).any():
        t_c = float(t[int(np.nanargmin(trace["clearance_m"].to_numpy()))])
    else:
        t_c = float(t[int(np.argmin(np.hypot(trace["X_m"] - trace["other_X_m"],
                                             trace["Y_m"] - trace["other_Y_m"])))])
    # a run that ends early (at a collision) keeps the window's length, shifted back
    hi = min(t[-1], t_c + WINDOW_S[1])
    lo = max(t[0], hi - (WINDOW_S[1] - WINDOW_S[0]))
    wanted = np.linspace(lo, hi, n_panels * per_panel)
    picked = t[np.abs(t[None, :] - wanted[:, None]).argmin(axis=1)]
    return [list(map(float, chunk)) for chunk in np.array_split(picked, n_panels)]


def plot_snapshots(
    trace: pd.DataFrame,
    scenario: Scenario,
    times: Sequence[Sequence[float]] | Sequence[float] | None = None,
    n_panels: int = 3,
    per_panel: int = 4,
    title: str | None = None,
) -> Figure:
    """Draw the snapshots of a :func:`drifteval.sim.closed_loop.run` trace with another car.

    ``times``: instants in s, either one list per panel or a flat list (then split into
    ``n_panels``); each is drawn at the trace row nearest to it. None: :func:`default_times`.
    Raises ``ValueError`` for a trace without the other car's columns.
    """
    import matplotlib.pyplot as plt

    missing = [c for c in REQUIRED if c not in trace]
    if missing:
        raise ValueError(f"trace has no other car (missing columns {', '.join(missing)}); "
                         f"snapshots need an S3 run")
    panels = _panel_times(trace, times, n_panels, per_panel)
    car = scenario.vehicle  # the run's own car (both cars of S3 are the same car)
    half_size = (0.5 * car.body_length_m, 0.5 * car.body_width_m)
    rows = [_rows_at(trace, instants) for instants in panels]
    spans = [_cars_span_m(r) for r in rows]  # the length of road each panel needs
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(7.0, 1.9 * len(panels) + 0.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(len(panels), 1))
        for k, (ax, instants) in enumerate(zip(axes, panels)):
            half_span = max(0.5 * spans[k] + MARGIN_M + half_size[0], MIN_HALF_SPAN_M)
            view = _panel_view(scenario.road, rows[k])
            x_lo, x_hi, y_lo, y_hi = _panel_extent(scenario.road, rows[k], view, half_span,
                                                    half_size[0])
            _draw_road(ax, scenario.road, view, x_lo, x_hi)
            if scenario.other is not None:
                _draw_other_ice(ax, scenario.road, scenario.other.ice_patch, view, first=k == 0)
            _draw_paths(ax, trace, instants, view)
            _draw_cars(ax, rows[k], view, half_size)
            ax.set_xlim(x_lo, x_hi)
            ax.set_ylim(y_lo, y_hi)
            ax.set_aspect("equal", adjustable="box")
            ax.set_ylabel("[m]")
            ax.set_title(f"t = {instants[0]:.1f}-{instants[-1]:.1f} s, s = {view.s_mid:.0f} m",
                         loc="left")
            ax.grid(True, linewidth=0.3, color="0.9")
        axes[-1].set_xlabel("[m] along the road (view rotated; ego drives left to right)")
        handles = _legend_handles(scenario.other is not None)
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles),
                   frameon=False)
        if title:
            fig.suptitle(title)
    return fig


class PanelView(NamedTuple):
    """A panel's view of the road: global coordinates shifted to the cars' centre
    ``(cx, cy)`` and rotated by ``rot`` [rad] so that the road at ``s_mid`` runs along +x."""

    cx: float
    cy: float
    rot: float
    s_mid: float

    def __call__(self, X, Y):
        X, Y = np.asarray(X) - self.cx, np.asarray(Y) - self.cy
        return (X * np.cos(self.rot) - Y * np.sin(self.rot),
                X * np.sin(self.rot) + Y * np.cos(self.rot))


def _rows_at(trace: pd.DataFrame, instants: Sequence[float]) -> pd.DataFrame:
    """The trace rows nearest to ``instants``."""
    t = trace["t_s"].to_numpy()
    return trace.iloc[[int(np.abs(t - ti).argmin()) for ti in instants]]


def _cars_span_m(rows: pd.DataFrame) -> float:
    """The largest distance between any two car positions of ``rows`` (both cars)."""
    X, Y = np.r_[rows["X_m"], rows["other_X_m"]], np.r_[rows["Y_m"], rows["other_Y_m"]]
    return float(np.hypot(X[:, None] - X[None, :], Y[:, None] - Y[None, :]).max())


def _panel_view(road, rows: pd.DataFrame) -> PanelView:
    """The view centred on the cars of a panel, road direction along +x."""
    cx = float(np.mean(np.r_[rows["X_m"], rows["other_X_m"]]))
    cy = float(np.mean(np.r_[rows["Y_m"], rows["other_Y_m"]]))
    s_mid = float(road.xy_to_frenet(cx, cy)[0])
    return PanelView(cx, cy, -float(road.heading(s_mid)), s_mid)


def _panel_extent(road, rows: pd.DataFrame, view: PanelView, half_span: float,
                  half_length: float) -> tuple[float, float, float, float]:
    """``(x_lo, x_hi, y_lo, y_hi)`` of a panel: ``half_span`` either side of the cars, and
    vertically the road edges across that stretch and the cars."""
    ego_v = view(rows["X_m"], rows["Y_m"])
    oth_v = view(rows["other_X_m"], rows["other_Y_m"])
    px_all, py_all = np.r_[ego_v[0], oth_v[0]], np.r_[ego_v[1], oth_v[1]]
    x_mid = 0.5 * (px_all.min() + px_all.max())
    x_lo, x_hi = x_mid - half_span, x_mid + half_span
    s_in = np.linspace(view.s_mid + x_lo, view.s_mid + x_hi, 50)
    edge_y = np.r_[view(*road.frenet_to_xy(s_in, np.full_like(s_in, road.left_edge_m)))[1],
                   view(*road.frenet_to_xy(s_in, np.full_like(s_in, road.right_edge_m)))[1]]
    y_lo = min(edge_y.min(), py_all.min() - half_length) - 3.0
    y_hi = max(edge_y.max(), py_all.max() + half_length) + 1.5
    return x_lo, x_hi, y_lo, y_hi


def _draw_road(ax, road, view: PanelView, x_lo: float, x_hi: float) -> None:
    """Both road edges and the centre line, 20 m beyond the panel on each side."""
    s = np.linspace(view.s_mid + x_lo - 20.0, view.s_mid + x_hi + 20.0, 400)
    for e_line, style in ((road.left_edge_m, "-"), (road.right_edge_m, "-"),
                          (0.0, (0, (4, 3)))):
        ax.plot(*view(*road.frenet_to_xy(s, np.full_like(s, e_line))), color="k",
                linewidth=0.8 if style == "-" else 0.6, linestyle=style)


def _draw_other_ice(ax, road, patch, view: PanelView, first: bool) -> None:
    """The other car's ice patch, shaded across its lane (labelled in the first panel)."""
    from matplotlib.patches import Polygon

    si = np.linspace(patch.start_m, patch.end_m, 30)
    outer = view(*road.frenet_to_xy(si, np.full_like(si, road.left_edge_m)))
    inner = view(*road.frenet_to_xy(si, np.zeros_like(si)))
    ax.add_patch(Polygon(np.c_[np.r_[outer[0], inner[0][::-1]], np.r_[outer[1], inner[1][::-1]]],
                         color=ICE_COLOUR, alpha=0.35, linewidth=0,
                         label="ice (other car)" if first else None))


def _draw_paths(ax, trace: pd.DataFrame, instants: Sequence[float], view: PanelView) -> None:
    """Both cars' paths from 0.5 s before the panel's first instant to 0.5 s after its last."""
    t = trace["t_s"].to_numpy()
    window = (t >= instants[0] - 0.5) & (t <= instants[-1] + 0.5)
    for prefix, colour in (("", EGO_COLOUR), ("other_", OTHER_COLOUR)):
        ax.plot(*view(trace[f"{prefix}X_m"][window], trace[f"{prefix}Y_m"][window]),
                color=colour, linewidth=0.6, alpha=0.6)


def _draw_cars(ax, rows: pd.DataFrame, view: PanelView, half_size) -> None:
    """Both cars at each instant of ``rows``, later ones darker, the ego's time and sideslip
    written under it."""
    for i, (_, row) in enumerate(rows.iterrows()):
        alpha = 0.25 + 0.75 * (i + 1) / len(rows)
        for prefix, colour in (("", EGO_COLOUR), ("other_", OTHER_COLOUR)):
            _draw_car(ax, row, prefix, colour, alpha, half_size, view, view.rot)
        px, py = view(row["X_m"], row["Y_m"])
        ax.text(px, py - 2.6, f"{row['t_s']:.1f} s\n{np.degrees(row['beta_rad']):.0f}°",
                ha="center", va="top", fontsize=FONTSIZE - 2, color=EGO_COLOUR, zorder=6)


def _panel_times(trace: pd.DataFrame, times, n_panels: int, per_panel: int) -> list[list[float]]:
    """The instants of each panel (:func:`plot_snapshots`' ``times``), empty panels dropped;
    ValueError if none is left."""
    if times is None:
        panels = default_times(trace, n_panels, per_panel)
    elif len(times) and np.ndim(times[0]) == 0:
        panels = [list(map(float, c)) for c in np.array_split(np.asarray(times, float), n_panels)]
    else:
        panels = [list(map(float, c)) for c in times]
    panels = [p for p in panels if p]
    if not panels:
        raise ValueError("no snapshot instants")
    return panels


def _draw_car(ax, row, prefix: str, colour, alpha: float, half_size, view, rot: float) -> None:
    """One car (``prefix`` "" the ego, "other_" the other car) of a trace row: its body
    rectangle and an arrow along its velocity, in the panel's rotated ``view``."""
    from matplotlib.patches import Polygon

    half_l, half_w = half_size
    X, Y = row[f"{prefix}X_m"], row[f"{prefix}Y_m"]
    psi = row[f"{prefix}psi_rad"]
    corners_x = np.array([half_l, -half_l, -half_l, half_l])
    corners_y = np.array([half_w, half_w, -half_w, -half_w])
    gx = X + corners_x * np.cos(psi) - corners_y * np.sin(psi)
    gy = Y + corners_x * np.sin(psi) + corners_y * np.cos(psi)
    vx, vy = view(gx, gy)
    ax.add_patch(Polygon(np.c_[vx, vy], closed=True, facecolor=colour, edgecolor="k",
                         linewidth=0.5, alpha=alpha, zorder=4))
    chi = psi + row[f"{prefix}beta_rad"]  # velocity direction
    px, py = view(X, Y)
    ax.annotate("", xy=(px + 4.0 * np.cos(chi + rot), py + 4.0 * np.sin(chi + rot)),
                xytext=(px, py), zorder=5,
                arrowprops=dict(arrowstyle="->", color="k", linewidth=0.7, alpha=alpha))


def _legend_handles(with_ice: bool) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=EGO_COLOUR, linewidth=4, label="ego"),
               Line2D([], [], color=OTHER_COLOUR, linewidth=4, label="other car"),
               Line2D([], [], color="k", marker=r"$\rightarrow$", linestyle="none",
                      markersize=8, label="velocity (vs body: sideslip)")]
    if with_ice:
        handles.append(Patch(color=ICE_COLOUR, alpha=0.35, label="ice (other car)"))
    return handles
