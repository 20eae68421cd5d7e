"""``drifteval analyze stability | grid | sides`` and ``drifteval report``: analyses of stored
runs, and of S3's escape sides."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from drifteval.cli._common import App, bad_input, fail, one_line
from drifteval.cli._inputs import (FolderArg, Instants, JsonOpt, KeyValue, SRange, as_dict,
                                   controller_options, ending_in, figure_path, instants,
                                   key_value, load_folder, read_runs, read_store, s_range,
                                   trace_file, writing)
from drifteval.vehicle.params import DEFAULT_PRESET, PRESETS

app = App(help="Analyses of stored runs, and of S3's escape sides.")
report_app = App()  # 'drifteval report', a command of its own


@app.command("stability")
def analyze_stability_cmd(
    traces: Annotated[list[Path], typer.Argument(
        metavar="TRACE...", parser=trace_file, help="Traces of the same scenario ('simulate "
        "--trace --trace-every 1' for every control step), e.g. an MPC and an ESC run.")],
    output: Annotated[Optional[Path], typer.Option(
        "--output", "-o", metavar="FILE", parser=ending_in(".parquet"), help="Write the per-step table (all "
        "traces, column 'label') to this .parquet file.")] = None,
    plot: Annotated[Optional[Path], typer.Option(
        metavar="FILE", parser=figure_path, help="Figure of max Re(eig), d rdot/d delta and d betadot/d delta "
        "against s (.png or .svg).")] = None,
    window: Annotated[Optional[SRange], typer.Option(
        metavar="S0:S1", parser=s_range, help="Stretch of s to summarise and plot; default: "
        "from the first rear-axle patch to 105 m after it (S2: 415:520), else the whole "
        "run.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Local stability and steering authority along runs (paper Sec. VI-A).

    The single-track model linearised at every logged state and input, with the friction under
    each axle: the largest Re(eig) of A over [r, beta, V, dFz, omega_f, omega_r] (> 0: locally
    unstable), d rdot/d delta and d betadot/d delta. Prints how long each run is unstable and
    which has the larger steering authority where."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from drifteval._io import atomic_write
    from drifteval.analysis import stability

    loaded = read_runs(traces)
    tables, summary = stability.analyse_runs(loaded, tuple(window) if window else None)
    if output is not None:
        table = pa.Table.from_pandas(stability.per_step_table(tables), preserve_index=False)
        with writing("--output", output):
            atomic_write(output, lambda f: pq.write_table(table, f))
    if plot is not None:
        from drifteval.plots.compare import around, plot_stability
        from drifteval.plots.road import save_figure

        scenario_obj = next(iter(loaded.values()))[1]
        figure = plot_stability(tables, scenario_obj, around(summary["s_window_m"]))
        with writing("--plot", plot):
            save_figure(figure, plot)
    typer.echo(json.dumps(summary, indent=1) if as_json else stability.format_summary(summary))
    for what, path in (("table", output), ("figure", plot)):
        if path is not None and not as_json:
            typer.echo(f"{what}: {path}")


@report_app.command("report")
def report_cmd(
    folder: FolderArg,
    output: Annotated[Path, typer.Option(
        "--output", "-o", metavar="FILE", parser=ending_in(".html", ".htm"), help="The HTML page; outlier "
        "trace figures go to <stem>_files/ next to it.")] = Path("report.html"),
    outliers: Annotated[int, typer.Option(
        metavar="N", min=0, help="How many outlier runs (largest max |e - e_ref|) to "
        "list.")] = 10,
    trace_figures: Annotated[bool, typer.Option(
        help="Draw the outliers' trace figures (needs the stored traces).")] = True,
) -> None:
    """One self-contained HTML page of a campaign, with its statistics.

    Spec, provenance, Table I (S3: collisions), box plots, bootstrap 95% CIs of the medians,
    binomial CIs of the counts, Wilcoxon signed-rank tests of every arm against the baseline on
    the same ice sets (Holm-corrected), the outlier runs with their trace figures, the failed
    runs."""
    from drifteval.pages.report import build_report
    from drifteval.control.registry import ControllerError

    load_folder(folder, check_controllers=False)  # read only: its import paths stay unimported
    with writing("--output", output), bad_input("FOLDER", ControllerError):
        path = build_report(folder, output, n_outliers=outliers, trace_figures=trace_figures)
    typer.echo(f"report: {path}")


@app.command("grid")
def analyze_grid_cmd(
    folder: FolderArg,
    axis: Annotated[Optional[str], typer.Option(
        metavar="AXIS", help="The grid axis of the figure, e.g. loop.latency_s; default: the "
        "campaign's only numeric axis.")] = None,
    plot: Annotated[Optional[Path], typer.Option(
        metavar="FILE", parser=figure_path, help="Figure of each arm's median max lateral "
        "error and departures along AXIS (.png or .svg).")] = None,
    baseline: Annotated[Optional[str], typer.Option(
        metavar="ARM", help="The arm every other is tested against; default: the spec's "
        "[report] baseline (esc).")] = None,
    fmt: Annotated[Literal["text", "md", "csv"], typer.Option(
        "--format", help="Output format.")] = "text",
) -> None:
    """Table I and the paired tests per grid point of a campaign with [loop] grid axes.

    For a campaign whose [loop] section has lists (every set run at every point, e.g.
    latency_s = [0, 0.02, 0.04]): the summary per speed, arm and grid point, and
    per grid point and speed each arm against the baseline on the same ice sets (Wilcoxon
    signed-rank, Holm-corrected over the whole table). Runs the controller ended count with
    their metrics; runs the harness lost are left out."""
    from drifteval.analysis import grid
    from drifteval.analysis.stats import load_runs
    from drifteval.campaign.aggregate import format_frame, table_title
    from drifteval.campaign.store import CampaignStore
    from drifteval.cli._common import fail

    from drifteval.campaign.spec import code_arms, code_note

    campaign = load_folder(folder, check_controllers=False)
    note = code_note(code_arms(campaign))
    if note is not None:
        typer.echo(note, err=True)
    runs = read_store(folder, lambda: load_runs(folder))
    try:
        result = read_store(folder, lambda: grid.study(campaign, CampaignStore(folder), runs,
                                                       baseline))
    except ValueError as err:
        fail("--baseline" if "baseline" in str(err) else "FOLDER", str(err))
    summary, paired = result["summary"], result["paired"]
    axes = grid.axes_of(summary["grid_point"])
    if axis is None and plot is not None:
        if len(axes) != 1:
            fail("--axis", f"the campaign has grid axes {', '.join(axes)}: name one")
        axis = next(iter(axes))
    if axis is not None and axis not in axes:
        fail("--axis", f"{axis!r} is not a grid axis of {campaign.name}; axes: {', '.join(axes)}")
    title = table_title(campaign, summary) if fmt != "csv" else None
    typer.echo(format_frame(summary, fmt, title=title))
    shown = paired[["grid_point", "v_ref_mps", "arm", "metric", "n_pairs", "n_arm_ended",
                    "n_baseline_ended", "median_diff", "n_arm_lower", "p_value", "p_holm",
                    "reject_holm_0.05"]]
    typer.echo("")
    typer.echo(format_frame(shown, fmt, title=f"paired against {result['baseline']}, per grid "
                            "point and speed (Wilcoxon, Holm over the table)"
                            if fmt != "csv" else None))
    if plot is not None:
        from drifteval.plots.grid import plot_along_axis
        from drifteval.plots.road import save_figure

        done, expected = int(summary.n_done.sum()), int(summary.n_expected.sum())
        short = f"{campaign.name}: {done} of {expected} runs; ended runs counted"
        figure = plot_along_axis(summary, axis, title=short)
        with writing("--plot", plot):
            save_figure(figure, plot)
        typer.echo(f"figure: {plot}")


SIDE_COLUMNS = ["t_s", "s_m", "e_m", "J_left", "J_right", "right_over_left", "cheaper", "mpc_side",
                "mpc_plan_cost"]


def preset_name(text: str) -> str:
    """A name of :data:`drifteval.vehicle.params.PRESETS`."""
    if text not in PRESETS:
        raise ValueError(f"must be one of {', '.join(PRESETS)} (got {text!r})")
    return text


@app.command("sides")
def analyze_sides_cmd(
    presets: Annotated[Optional[list[str]], typer.Option(
        "--vehicle-preset", metavar="NAME", parser=preset_name, help=f"A car to run (repeatable): "
        f"{', '.join(PRESETS)}; default {DEFAULT_PRESET}.")] = None,
    times: Annotated[Optional[Instants], typer.Option(
        metavar="T1,T2,...", parser=instants, help="The instants in s; default: from the first "
        "control step at which the MPC's plan meets the other car's prediction to the closest "
        "approach, every --every.")] = None,
    every: Annotated[float, typer.Option(
        metavar="S", min=0.01, max=5.0, help="Spacing of the default instants.")] = 0.2,
    iters: Annotated[Optional[int], typer.Option(
        metavar="N", min=1, max=1000, help="SQP iterations per side and start; default 150 "
        "(s3_sides.SQP_ITERS).")] = None,
    option: Annotated[Optional[list[KeyValue]], typer.Option(
        "--option", metavar="KEY=VALUE", parser=key_value, help="An MPC option (repeatable), "
        "as 'drifteval simulate --controller mpc --option' takes it.")] = None,
    plot: Annotated[Optional[Path], typer.Option(
        metavar="FILE", parser=figure_path, help="Figure of both sides' costs and the MPC's "
        "plan's against the time since the threat, a panel per car (.png or .svg).")] = None,
    fmt: Annotated[Literal["text", "md", "csv"], typer.Option(
        "--format", help="Output format.")] = "text",
) -> None:
    """S3's escapes compared: the optimal cost of the best left and the best right plan.

    For each car the MPC drives S3 once (recorded, unchanged); then at each instant its own OCP
    (paper eq. (5)) is solved from the recorded state with each side of the oncoming car forced
    (drifteval.analysis.s3_sides). Prints per car and instant both costs, their ratio, the
    cheaper side and the side the MPC took, then a row per car. Slow: each instant and side
    takes up to two SQP solves (from the MPC's warm start and from that side's previous
    plan), each a guide phase and up to --iters iterations."""
    from drifteval.analysis import s3_sides
    from drifteval.campaign.aggregate import format_frame
    from drifteval.scenario.options import scenario_from_options

    mpc_options = controller_options("mpc", as_dict("--option", option))
    results = {}
    for preset in dict.fromkeys(presets or [DEFAULT_PRESET]):
        scenario_obj = scenario_from_options("s3", vehicle_preset=preset)
        try:
            results[preset] = s3_sides.compare_sides(
                scenario_obj, times_s=times, every_s=every, label=preset,
                iters=iters or s3_sides.SQP_ITERS, **mpc_options)
        except ValueError as err:  # the MPC never met the other car: no decision to compare
            fail("--vehicle-preset", f"{preset}: {one_line(err)}")
        costs = s3_sides.side_costs(results[preset])[SIDE_COLUMNS]
        typer.echo(format_frame(costs, fmt, title=f"{preset}: best left and right plans' costs"
                                if fmt != "csv" else None))
        typer.echo("")
    typer.echo(format_frame(s3_sides.summary_table(results), fmt,
                            title="per car" if fmt != "csv" else None))
    if plot is not None:
        from drifteval.plots.road import save_figure
        from drifteval.plots.s3_sides import plot_costs

        figure = plot_costs(results)
        with writing("--plot", plot):
            save_figure(figure, plot)
        typer.echo(f"figure: {plot}")
