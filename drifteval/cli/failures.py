"""``drifteval estimate`` and ``drifteval failures``: how likely a controller is to fail, and
on which sets it did; and the rounds of a ``[search]`` or ``[estimate]`` campaign, which
``run`` and ``resume`` hand to :func:`run_adaptive`."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Annotated, Callable, Optional

import typer

from drifteval.cli._common import App, fail, one_line
from drifteval.cli._inputs import FolderArg, load_folder, read_store

app = App()

# The columns of `drifteval estimate`'s text lines (its JSON has every field).
ESTIMATE_COLUMNS = ("v_ref_mps", "grid_point", "arm", "event", "method", "status", "p",
                    "ci_low", "ci_high", "runs", "failures", "ess", "max_weight_share",
                    "plain_mc_runs", "diff", "diff_ci_low", "diff_ci_high", "ratio")


def run_adaptive(campaign, do_launch: Callable, folder: Path, max_runs: int | None = None):
    """Run a search's or an estimate's rounds (:func:`drifteval.analysis.adaptive.advance`), one
    launch a round (``do_launch(spec, max_runs=...)``), at most ``max_runs`` runs in all,
    printing each stage's progress on stderr, then its summary; the launch report with every
    round's runs counted (None if every round was already stored)."""
    from drifteval.analysis import adaptive
    from drifteval.campaign.pool import keep_workers
    from drifteval.campaign.store import CampaignStore

    reports = []
    t0 = time.perf_counter()

    launching = [0.0]  # the seconds spent in the launches (the runs and the folder's upkeep)

    def run(spec) -> bool:
        left = None if max_runs is None else max_runs - sum(r.n_ran for r in reports)
        if left is not None and left <= 0:
            return False
        start = time.perf_counter()
        reports.append(do_launch(spec, max_runs=left))
        launching[0] += time.perf_counter() - start
        return not reports[-1].interrupted

    try:
        with keep_workers():  # every round's launch on the same workers
            outcome = adaptive.advance(campaign, CampaignStore(folder), run,
                                       log=lambda text: typer.echo(text, err=True))
            decided = time.perf_counter()  # before the workers' shutdown, which is no deciding
    except (adaptive.AdaptiveError, ValueError) as err:
        fail(None, one_line(err))
    _print_outcome(campaign, outcome)
    total = time.perf_counter() - t0
    deciding = decided - t0 - launching[0]
    typer.echo(f"deciding the rounds (sampler, refits, weights, reading the rows) took "
               f"{deciding:.1f} s of the campaign's {total:.1f} s "
               f"({100.0 * deciding / total if total > 0 else 0.0:.1f} %), over "
               f"{len(reports)} launch(es)", err=True)
    if not reports:
        typer.echo("every round of this campaign was already run: nothing to run")
        return None
    return dataclasses.replace(reports[-1], n_ran=sum(r.n_ran for r in reports),
                               n_failed=sum(r.n_failed for r in reports),
                               elapsed_s=time.perf_counter() - t0)


def _print_outcome(campaign, outcome) -> None:
    from drifteval.analysis import adaptive

    if campaign.estimate is not None:
        rows = adaptive.estimate_rows(campaign, outcome)
        typer.echo(estimate_text(campaign, rows))
    else:
        for chain in outcome:
            failed = sum(g < 0 for g in chain.margins)
            best = min(chain.margins) if chain.margins else math.nan
            typer.echo(f"{chain.chain.label}: {len(chain.points)} points searched, {failed} "
                       f"failed, lowest margin {best:.4g}")
        typer.echo("list them with: drifteval failures FOLDER")


def estimate_text(campaign, rows: list[dict]) -> str:
    """The estimate's lines: one per chain and arm, then the warnings."""
    from drifteval.campaign.aggregate import format_frame
    import pandas as pd

    frame = pd.DataFrame([{c: r.get(c) for c in ESTIMATE_COLUMNS} for r in rows])
    est = campaign.estimate
    title = (f"{campaign.name}: P({' or '.join(campaign.failure.events)}) by {est.method} "
             f"({'driven by ' + est.arm + ', ' if est.method == 'ce' else ''}every arm on the "
             "same draws), 95 % intervals; diff and ratio: the arm against "
             f"{est.arm}")
    lines = [format_frame(frame, "text", title=title, digits=None)]
    for r in rows:
        for warning in r.get("warnings") or ():
            lines.append(f"warning: {r['arm']} at v_ref_mps={r['v_ref_mps']:g}"
                         f"{', ' + r['grid_point'] if r['grid_point'] else ''}: {warning}")
        if r.get("interval") and r.get("failures") == 0:
            lines.append(f"note: {r['arm']} at v_ref_mps={r['v_ref_mps']:g}: no failure seen; "
                         f"{r['interval']}")
    return "\n".join(lines)


@app.command()
def estimate(
    folder: FolderArg,
    json_out: Annotated[bool, typer.Option("--json", help="A JSON list of objects, one per "
                                           "grid point and arm, with every field.")] = False,
) -> None:
    """P(failure) of an [estimate] campaign per grid point and arm, from its stored rows.

    Each arm's probability of the spec's [failure] event with its 95 % interval, the effective
    sample size, the largest weight's share, the plain Monte Carlo runs that would give the same
    interval, and each arm's paired difference and ratio against the driving arm, with the
    warnings where the estimate cannot be trusted. Runs nothing: a partial campaign gives the
    estimate of its stages so far (drifteval resume FOLDER runs the rest)."""
    from drifteval.analysis import adaptive
    from drifteval.campaign.store import CampaignStore

    campaign = load_folder(folder, check_controllers=False)
    if campaign.estimate is None:
        fail("FOLDER", f"{folder} is not an [estimate] campaign (its spec has no [estimate])")
    try:
        outcome = read_store(folder, lambda: adaptive.advance(campaign, CampaignStore(folder)))
    except (adaptive.AdaptiveError, ValueError) as err:
        fail(None, one_line(err))
    rows = adaptive.estimate_rows(campaign, outcome)
    if json_out:
        from drifteval._io import json_safe

        typer.echo(json.dumps([json_safe(r) for r in rows], indent=2))
    else:
        typer.echo(estimate_text(campaign, rows))


@app.command()
def failures(
    folder: FolderArg,
    json_out: Annotated[bool, typer.Option("--json", help="A JSON list of the runs, each with "
                                           "its parameters.")] = False,
    export: Annotated[Optional[Path], typer.Option(
        "--export", metavar="FILE.toml", help="Write the listed runs as a campaign spec of "
        "fixed sets, which runs their scenarios again for every arm of the campaign.")] = None,
    closest: Annotated[int, typer.Option(
        "--closest", min=0, metavar="N", help="Also list the N closest calls (the lowest "
        "margins that did not fail).")] = 10,
) -> None:
    """The runs whose failure margin is negative, and the closest calls, lowest margin first.

    The margin is the spec's [failure] event's (default: the lane departure, half a lane minus
    the max lane error); each run is listed with the values of the spec's random parameters it
    ran with. Works on any campaign folder: drawn, searched or estimated sets."""
    from drifteval.analysis.failures import export_spec, ranked_runs, write_export
    from drifteval.campaign.store import CampaignStore

    campaign = load_folder(folder, check_controllers=False)
    if export is not None and export.suffix != ".toml":
        fail("--export", f"must end in .toml, got {str(export)!r}")
    runs = read_store(folder, lambda: ranked_runs(campaign, CampaignStore(folder),
                                                   closest=closest))
    if json_out:
        from drifteval._io import json_safe

        typer.echo(json.dumps([json_safe(r) for r in runs], indent=2))
    else:
        typer.echo(failures_text(campaign, runs))
    if export is not None:
        try:
            write_export(export, export_spec(campaign, runs))
        except (ValueError, OSError) as err:
            fail("--export", one_line(err))
        typer.echo(f"exported {len(runs)} run(s) as fixed sets: {export} "
                   f"(drifteval run {export})", err=True)


def failures_text(campaign, runs: list[dict]) -> str:
    n_failed = sum(r["failed"] for r in runs)
    head = (f"{campaign.name}: {n_failed} run(s) with a negative failure margin "
            f"({' or '.join(campaign.failure.events)}), and {len(runs) - n_failed} closest "
            "call(s)")
    lines = [head]
    for r in runs:
        params = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                           for k, v in r["parameters"].items())
        lines.append(f"{'FAILED' if r['failed'] else 'close '} {r['run_id']} {r['arm']} "
                     f"v={r['v_ref_mps']:g} set {r['ice_set']} margin {r['margin']:+.4g} "
                     f"({r['status']}): {params}")
    return "\n".join(lines)
