"""``drifteval plot trace | snapshots | compare | campaign | estimate``: figures from stored
results."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from drifteval.cli._common import App, bad_input, fail, one_line
from drifteval.cli._inputs import (FolderArg, Instants, SRange, figure_path, instants,
                                   load_folder, not_a_file, read_runs, read_store, s_range,
                                   trace_file, writing)
from drifteval.plots.compare import LAYOUTS
from drifteval.plots.road import FIGURE_SUFFIXES
from drifteval.plots.snapshots import WINDOW_S

app = App(help="Figures from stored traces and campaigns.")

FIGURE_FORMATS = tuple(s.lstrip(".") for s in FIGURE_SUFFIXES)
TraceArg = Annotated[Path, typer.Argument(
    metavar="TRACE", parser=trace_file, help="A trace written by 'drifteval simulate --trace'.")]
TracesArg = Annotated[list[Path], typer.Argument(
    metavar="TRACE...", parser=trace_file, help="Traces of the same scenario, e.g. an MPC and an "
    "ESC run ('simulate --trace').")]
FigureOpt = Annotated[Path, typer.Option(
    "--output", "-o", metavar="FILE", parser=figure_path, help="Figure file, .png or .svg.")]


def figure_formats(text: str) -> str:
    names = [f.strip().lower() for f in text.split(",") if f.strip()]
    if not names or any(f not in FIGURE_FORMATS for f in names):
        raise ValueError(f"must be {', '.join(FIGURE_FORMATS)} or {','.join(FIGURE_FORMATS)} "
                         f"(got {text!r})")
    return ",".join(names)


@app.command("trace")
def plot_trace_cmd(trace: TraceArg, output: FigureOpt = Path("trace.png")) -> None:
    """Plot V, e - e_ref, beta, r, delta and the torques against s, ice patches shaded."""
    from drifteval.plots.road import save_figure
    from drifteval.plots.trace import plot_trace, run_title

    ((frame, scenario_obj),) = read_runs([trace]).values()
    figure = plot_trace(frame, scenario_obj, title=run_title(frame, scenario_obj))
    with writing("--output", output):
        save_figure(figure, output)
    typer.echo(f"figure: {output}")


@app.command("snapshots")
def plot_snapshots_cmd(
    trace: Annotated[Path, typer.Argument(
        metavar="TRACE", parser=trace_file, help="An S3 trace written by 'drifteval simulate "
        "--scenario s3 --trace'.")],
    output: FigureOpt = Path("snapshots.png"),
    panels: Annotated[int, typer.Option(metavar="N", min=1, max=8,
                                         help="Number of stacked panels.")] = 3,
    times: Annotated[Optional[Instants], typer.Option(
        metavar="T1,T2,...", parser=instants, help="Snapshot instants in s, split evenly over "
        f"the panels; default: 4 per panel from {-WINDOW_S[0]:g} s before to {WINDOW_S[1]:g} s "
        "after the closest approach.")] = None,
) -> None:
    """Draw both cars on the road at several instants (the paper's S3 figure).

    Body rectangles along the body heading, arrows along the velocity, so sideslip shows."""
    from drifteval.plots.road import save_figure
    from drifteval.plots.snapshots import plot_snapshots
    from drifteval.plots.trace import run_title

    ((frame, scenario_obj),) = read_runs([trace]).values()
    with bad_input("TRACE", ValueError):
        figure = plot_snapshots(frame, scenario_obj, times=times,
                                n_panels=panels, title=run_title(frame, scenario_obj))
    with writing("--output", output):
        save_figure(figure, output)
    typer.echo(f"figure: {output}")


@app.command("compare")
def plot_compare_cmd(
    traces: TracesArg,
    output: FigureOpt = Path("compare.png"),
    layout: Annotated[Literal[tuple(LAYOUTS)], typer.Option(
        help="Panels: compare (V, e - e_ref, beta, r, delta), s1 (V, e - e_ref, delta, "
        "torques) or s2 (all six).")] = "compare",
    window: Annotated[Optional[SRange], typer.Option(
        "--range", metavar="S0:S1", parser=s_range,
        help="Only this stretch of s, e.g. 405:530.")] = None,
) -> None:
    """Overlay runs of the same scenario against s, ice shaded.

    MPC blue, ESC orange; with one trace, the paper's single-run layouts (--layout s1 or s2)."""
    from drifteval.plots.compare import plot_runs
    from drifteval.plots.road import save_figure

    loaded = read_runs(traces)
    scenario_obj = next(iter(loaded.values()))[1]
    title = f"{scenario_obj.kind.upper()}, {scenario_obj.v_ref_mps:g} m/s"
    fig = plot_runs({k: v[0] for k, v in loaded.items()}, scenario_obj, layout, window, title)
    with writing("--output", output):
        save_figure(fig, output)
    typer.echo(f"figure: {output}")


@app.command("campaign")
def plot_campaign_cmd(
    folder: FolderArg,
    output: Annotated[Path, typer.Option(
        "--output", "-o", metavar="DIR", parser=not_a_file,
        help="Folder for the figures.")] = Path("figures"),
    formats: Annotated[str, typer.Option(
        "--format", metavar=",".join(FIGURE_FORMATS), parser=figure_formats,
        help="Comma-separated figure formats.")] = ",".join(FIGURE_FORMATS),
) -> None:
    """All campaign figures: box plots and paired comparisons per arm and speed.

    Box plots of mean and max |e - e_ref| and max |beta| per arm at each speed (the paper's Monte
    Carlo figure) and across speeds, each arm against the baseline on the same ice sets, max
    |e - e_ref| against the rear patch length (S3: clearance and off-road against the oncoming
    car's parameters)."""
    from drifteval.analysis.stats import counted_runs, load_manifest, load_runs
    from drifteval.plots.campaign import write_campaign_figures

    load_folder(folder, check_controllers=False)
    runs = load_runs(folder)
    if not len(counted_runs(runs)):
        fail("FOLDER", f"{folder} has no finished runs with metrics yet (ok or ended by the controller)")
    spec = load_manifest(folder)
    with writing("--output", output):
        for path in write_campaign_figures(runs, output, tuple(formats.split(",")), spec=spec):
            typer.echo(f"figure: {path}")


@app.command("estimate")
def plot_estimate_cmd(folder: FolderArg, output: FigureOpt = Path("estimate.png")) -> None:
    """An [estimate] campaign stage by stage: P with its interval against the draws spent.

    A row per speed and grid point. Left: the driving arm's P(failure) and its 95 % interval
    after each stage (exploring stages shaded), the other arms' final P at the end; right: each
    stage's failure margins, the line 0 and each exploring stage's cross-entropy level."""
    from drifteval.analysis import adaptive
    from drifteval.campaign.store import CampaignStore
    from drifteval.plots.compare import arm_colours
    from drifteval.plots.estimate import plot_estimate
    from drifteval.plots.road import save_figure

    campaign = load_folder(folder, check_controllers=False)
    if campaign.estimate is None:
        fail("FOLDER", f"{folder} is not an [estimate] campaign (its spec has no [estimate])")
    try:
        stages = read_store(folder, lambda: adaptive.chain_stages(campaign,
                                                                   CampaignStore(folder)))
    except (adaptive.AdaptiveError, ValueError) as err:
        fail(None, one_line(err))
    figure = plot_estimate(stages, campaign.failure.events,
                           colours=arm_colours(list(campaign.controllers)),  # as the report's
                           title=f"{campaign.name}: P({' or '.join(campaign.failure.events)}) "
                                 "stage by stage, 95 % intervals")
    with writing("--output", output):
        save_figure(figure, output)
    typer.echo(f"figure: {output}")
