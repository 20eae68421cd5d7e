"""A Morris screening as something to read: its tables and figures written into the campaign
folder (``drifteval sensitivity FOLDER``), and its figures and headline table as one section.

The numbers are :mod:`drifteval.analysis.sensitivity`'s, the figures
:mod:`drifteval.plots.sensitivity`'s; this module decides which figures a screening gets (those
of the paper's headline outputs, :data:`~drifteval.analysis.sensitivity.HEADLINE`, handed to the
plots as data) and where they go. The command reads the whole study through this module, so
the analysis' error type and JSON form are importable from here too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drifteval.analysis.sensitivity import (HEADLINE, SensitivityError, SensitivityResult,
                                            analyse_folder, to_json, write_tables)

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

__all__ = ["ReportSection", "SensitivityError", "SensitivityResult", "report_section", "to_json",
           "write_sensitivity"]


@dataclass
class ReportSection:
    """What a report embeds: ``figures`` (name -> matplotlib Figure: one tornado and one
    mu*-sigma panel per headline output), ``table`` (:meth:`SensitivityResult.headline`) and
    ``notes``."""

    figures: dict[str, Figure]
    table: pd.DataFrame
    notes: list[str]


def report_section(folder: str | Path, *, top: int = 8,
                   result: SensitivityResult | None = None) -> ReportSection:
    """The screening's figures and headline table, for a report page."""
    from drifteval.plots.sensitivity import headline_figures

    result = result or analyse_folder(folder)
    return ReportSection(figures=headline_figures(result, HEADLINE, top=top),
                         table=result.headline(n=min(top, 5)), notes=list(result.notes))


def write_sensitivity(folder: str | Path, *, incomplete: str = "drop", figures: bool = True,
                      top: int = 8) -> tuple[SensitivityResult, list[Path]]:
    """Analyse the [sensitivity] campaign in ``folder`` and write its tables
    (``tables/sensitivity.{parquet,csv,md}``, ``tables/sensitivity_headline.md``) and, with
    ``figures``, the tornado and mu*-sigma figures of the headline outputs plus the
    reachability figure (``figures/*.png``). Returns the result and the paths written. For
    ``drifteval sensitivity FOLDER``."""
    folder = Path(folder)
    result = analyse_folder(folder, incomplete=incomplete)
    paths = write_tables(result, folder / "tables")
    if figures:
        import matplotlib.pyplot as plt

        from drifteval.plots.road import save_figure
        from drifteval.plots.sensitivity import plot_reachable, write_figures

        paths += write_figures(result, folder / "figures", HEADLINE, top=top)
        if {"rear_max_abs_beta_deg", "rear_max_abs_lat_err_m"} <= set(result.outputs.columns):
            fig = plot_reachable(result.outputs)
            paths.append(save_figure(fig, folder / "figures" / "reachable.png"))
            plt.close(fig)
    return result, paths
