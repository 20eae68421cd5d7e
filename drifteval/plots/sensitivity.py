"""Figures of a Morris screening (:mod:`drifteval.analysis.sensitivity`).

- :func:`plot_tornado`: the parameters of one arm and output as horizontal bars of ``mu_star``
  (largest on top) with the bootstrap interval ``mu_star_conf`` as error bars; a bar is filled
  when the effect has one sign (``|mu| >= 0.8 mu_star``: raising the parameter moves the output
  one way, the sign is written next to it) and hatched when it changes sign;
- :func:`plot_mu_star_sigma`: ``sigma`` against ``mu_star`` (Morris's own diagram): far right =
  important; above the line ``sigma = mu_star`` = non-linear or interacting;
- :func:`headline_figures`: both for every headline output it is given (the paper's S2 run:
  :data:`drifteval.analysis.sensitivity.HEADLINE`, passed in by the caller), named
  ``tornado_<arm>_<output>`` and ``mustar_sigma_<arm>_<output>``.

Sizes and fonts as :mod:`drifteval.plots.compare` (one paper column, 3.5 in wide, 8 pt); pyplot
is imported inside the functions (headless).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drifteval.plots.compare import RC

if TYPE_CHECKING:
    from collections.abc import Iterable

    from matplotlib.figure import Figure

    from drifteval.analysis.sensitivity import SensitivityResult

WIDTH_IN = 3.5
ONE_SIGN = 0.8  # |mu| / mu_star above which an effect counts as monotone
UNITS = {"_deg": "deg", "_m": "m"}
ARM_COLOURS = {"mpc": "tab:blue", "esc": "tab:orange"}


def _unit(output: str) -> str:
    for suffix, unit in UNITS.items():
        if output.endswith(suffix):
            return unit
    return "-"


def _label(output: str) -> str:
    text = output.replace("_max_abs_beta_deg", r" max $|\beta|$").replace(
        "_max_abs_lat_err_m", r" max $|e - e_\mathrm{ref}|$").replace(
        "_max_off_road_m", " max off road")
    text = {"max_abs_beta_deg": r"max $|\beta|$", "max_abs_lat_err_m": r"max $|e-e_\mathrm{ref}|$",
            "max_off_road_m": "max off road", "departed": "departed (0/1)"}.get(text, text)
    return text


def _select(result: SensitivityResult, arm: str, output: str, top: int | None):
    table = result.top(arm, output, n=top or 10**6)
    return table.iloc[::-1]  # largest on top of a barh


def plot_tornado(result: SensitivityResult, arm: str, output: str, *, top: int | None = 10,
                 paper: float | None = None, ax=None) -> Figure:
    """Tornado of ``mu_star`` for ``arm``'s ``output``, the ``top`` largest (None: all)."""
    import matplotlib.pyplot as plt

    t = _select(result, arm, output, top)
    with plt.rc_context(RC):
        if ax is None:
            fig, ax = plt.subplots(figsize=(WIDTH_IN, 0.6 + 0.17 * max(len(t), 1)),
                                   layout="constrained")
        else:
            fig = ax.figure
        y = np.arange(len(t))
        colour = ARM_COLOURS.get(arm, "tab:green")
        for yi, row in zip(y, t.itertuples(index=False)):
            one_sign = abs(row.mu) >= ONE_SIGN * row.mu_star if row.mu_star > 0 else True
            ax.barh(yi, row.mu_star, color=colour if one_sign else "white", edgecolor=colour,
                    hatch=None if one_sign else "////", height=0.7)
            ax.errorbar(row.mu_star, yi, xerr=row.mu_star_conf, color="k", lw=0.6, capsize=1.5)
            if one_sign and row.mu_star > 0:
                ax.text(row.mu_star + row.mu_star_conf, yi, " +" if row.mu > 0 else " -",
                        va="center", fontsize=RC["font.size"] - 1)
        ax.set_yticks(y, list(t["parameter"]))
        unit = _unit(output)
        n = int(t["n_trajectories"].iloc[0]) if len(t) else 0
        ax.set_xlabel(rf"$\mu^*$ [{unit} per range], r = {n}")
        title = f"{arm.upper()} {_label(output)}"
        if paper is not None:
            title += f", paper {paper:g} {unit}"
        ax.set_title(title)
        right = float((t["mu_star"] + t["mu_star_conf"]).max()) if len(t) else 1.0
        ax.set_xlim(0.0, 1.12 * max(right, 1e-12))
    return fig


def plot_mu_star_sigma(result: SensitivityResult, arm: str, output: str, *, label_top: int = 6,
                       ax=None) -> Figure:
    """Morris's ``sigma`` against ``mu_star`` for ``arm``'s ``output``, the ``label_top``
    largest labelled; the line ``sigma = mu_star`` drawn."""
    import matplotlib.pyplot as plt

    t = result.top(arm, output, n=10**6)
    with plt.rc_context(RC):
        if ax is None:
            fig, ax = plt.subplots(figsize=(WIDTH_IN, 2.6), layout="constrained")
        else:
            fig = ax.figure
        colour = ARM_COLOURS.get(arm, "tab:green")
        ax.errorbar(t["mu_star"], t["sigma"], xerr=t["mu_star_conf"], fmt="o", ms=3,
                    color=colour, ecolor="0.6", elinewidth=0.6, capsize=0)
        top = max(float(t["mu_star"].max() + t["mu_star_conf"].max()), float(t["sigma"].max()),
                  1e-12) if len(t) else 1.0
        ax.plot([0, top], [0, top], color="0.5", lw=0.6, ls="--")
        for row in t.head(label_top).itertuples(index=False):
            ax.annotate(row.parameter, (row.mu_star, row.sigma), fontsize=RC["font.size"] - 2,
                        xytext=(2, 2), textcoords="offset points")
        unit = _unit(output)
        ax.set_xlabel(rf"$\mu^*$ [{unit}]")
        ax.set_ylabel(rf"$\sigma$ [{unit}]")
        ax.set_xlim(0.0, 1.25 * top)  # room for the labels
        ax.set_ylim(bottom=0.0)
        ax.set_title(f"{arm.upper()} {_label(output)}")
    return fig


def headline_figures(result: SensitivityResult,
                     headline: Iterable[tuple[str, str, float | None]], *,
                     top: int = 8) -> dict[str, Figure]:
    """A tornado and a mu*-sigma figure per output of ``headline`` present in ``result``:
    ``(arm, output, paper value or None)`` triples, the paper's value written in the tornado's
    title."""
    figures = {}
    for arm, output, paper in headline:
        if not len(result.top(arm, output, 1)):
            continue
        figures[f"tornado_{arm}_{output}"] = plot_tornado(result, arm, output, top=top,
                                                          paper=paper)
        figures[f"mustar_sigma_{arm}_{output}"] = plot_mu_star_sigma(result, arm, output)
    return figures


def write_figures(result: SensitivityResult, out_dir,
                  headline: Iterable[tuple[str, str, float | None]], *, top: int = 8,
                  suffixes: tuple[str, ...] = (".png",)) -> list:
    """:func:`headline_figures` into ``out_dir`` (one file per figure and suffix); the paths."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    from drifteval.plots.road import save_figure

    paths = []
    for name, fig in headline_figures(result, headline, top=top).items():
        for suffix in suffixes:
            paths.append(save_figure(fig, Path(out_dir) / f"{name}{suffix}"))
        plt.close(fig)
    return paths


def plot_reachable(outputs, *, trials=None, paper_beta_deg: float = 40.0,
                   paper_mpc_err_m: float = 0.37, paper_esc_err_m: float = 1.6) -> Figure:
    """Where the paper's S2 rear-patch point lies against what drifteval's runs reach.

    Left: MPC max |beta| against MPC max |e - e_ref| after the rear patch, one point per run of
    the screening (``outputs``: :func:`drifteval.analysis.sensitivity.run_outputs`) and per
    calibration trial (``trials``: a trials table, :mod:`drifteval.analysis.calibration`),
    the paper's (40 deg, 0.37 m) as a star. Right: ESC against MPC max |e - e_ref| after the
    rear patch (same design point), the paper's (0.37 m, 1.6 m)."""
    import matplotlib.pyplot as plt

    mpc = outputs[outputs["arm"] == "mpc"].set_index("ice_set")
    esc = outputs[outputs["arm"] == "esc"].set_index("ice_set")
    with plt.rc_context(RC):
        fig, (a, b) = plt.subplots(1, 2, figsize=(2 * WIDTH_IN, 2.6), layout="constrained")
        a.scatter(mpc["rear_max_abs_lat_err_m"], mpc["rear_max_abs_beta_deg"], s=6,
                  color="tab:blue", alpha=0.5, label="screening runs")
        both = mpc.join(esc, lsuffix="_mpc", rsuffix="_esc", how="inner")
        b.scatter(both["rear_max_abs_lat_err_m_mpc"], both["rear_max_abs_lat_err_m_esc"], s=6,
                  color="tab:purple", alpha=0.5, label="screening runs")
        if trials is not None and len(trials):
            a.scatter(trials["out:s2_mpc_rear_max_abs_lat_err_m"],
                      trials["out:s2_mpc_rear_max_abs_beta_deg"], s=10, marker="s",
                      facecolor="none", edgecolor="k", lw=0.6, label="calibration trials")
            b.scatter(trials["out:s2_mpc_rear_max_abs_lat_err_m"],
                      trials["out:s2_esc_rear_max_abs_lat_err_m"], s=10, marker="s",
                      facecolor="none", edgecolor="k", lw=0.6, label="calibration trials")
        a.scatter([paper_mpc_err_m], [paper_beta_deg], marker="*", s=120, color="tab:red",
                  zorder=5, label="paper")
        b.scatter([paper_mpc_err_m], [paper_esc_err_m], marker="*", s=120, color="tab:red",
                  zorder=5, label="paper")
        a.set_xlabel(r"MPC max $|e - e_\mathrm{ref}|$ after the rear patch [m]")
        a.set_ylabel(r"MPC max $|\beta|$ after the rear patch [deg]")
        b.set_xlabel(r"MPC max $|e - e_\mathrm{ref}|$ after the rear patch [m]")
        b.set_ylabel(r"ESC max $|e - e_\mathrm{ref}|$ [m]")
        for ax in (a, b):
            ax.set_xscale("log")
            ax.legend(frameon=False, loc="best")
    return fig
