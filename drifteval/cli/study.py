"""``drifteval sensitivity`` and ``drifteval calibrate``: the studies that explain the numbers.

A sensitivity study is an ordinary campaign with a ``[sensitivity]`` section (run it with
``drifteval run``); this command analyses its finished runs. A calibration is a search over a
few parameters against the paper's single-run numbers, every trial's runs stored as campaigns.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from drifteval.cli._common import App, bad_input, fail
from drifteval.cli._inputs import FolderArg, JsonOpt, not_a_file, writing

app = App()


@app.command("sensitivity")
def sensitivity_cmd(
    folder: FolderArg,
    incomplete: Annotated[Literal["drop", "refuse"], typer.Option(
        help="A Morris trajectory with a failed or missing run: leave it out (drop, said in "
             "the notes) or refuse the analysis.")] = "drop",
    figures: Annotated[bool, typer.Option(
        "--figures/--no-figures", help="Draw the tornado and mu*-sigma figures.")] = True,
    top: Annotated[int, typer.Option(min=1, max=50, help="Parameters per figure.")] = 8,
    as_json: JsonOpt = False,
) -> None:
    """Morris elementary effects (SALib) of a finished [sensitivity] campaign: for every arm and
    headline output, mu* (mean absolute effect over the parameter's whole range), its
    confidence interval and sigma. Writes tables/sensitivity.* and figures/ in the folder."""
    from drifteval.pages import sensitivity
    from drifteval.campaign.errors import CampaignError
    from drifteval.campaign.store import StoreError

    from drifteval.campaign.spec import code_arms_of_spec, code_note

    if (folder / "manifest.json").is_file():  # the note on its import paths, never imported
        from drifteval.analysis.stats import load_manifest

        note = code_note(code_arms_of_spec(load_manifest(folder)))
        if note is not None:
            typer.echo(note, err=True)
    with bad_input("FOLDER", sensitivity.SensitivityError, CampaignError, StoreError,
                   FileNotFoundError), writing("FOLDER", folder / "tables"), \
            writing("FOLDER", folder / "figures"):
        result, paths = sensitivity.write_sensitivity(folder, incomplete=incomplete,
                                                      figures=figures, top=top)
    if as_json:
        typer.echo(sensitivity.to_json(result))
        return
    from drifteval.campaign.aggregate import format_frame

    typer.echo(format_frame(result.headline(n=5), "text", title="top parameters per output"))
    for note in result.notes:
        typer.echo(f"note: {note}")
    for path in paths:
        typer.echo(f"wrote: {path}")


@app.command("calibrate")
def calibrate_cmd(
    spec: Annotated[Path, typer.Argument(metavar="SPEC", help="A calibration spec, e.g. "
                                         "campaigns/calibration-lc500-paper.toml.")],
    results: Annotated[Path, typer.Option(parser=not_a_file,
                                          help="Results folder.")] = Path("results"),
    trials: Annotated[Optional[int], typer.Option(
        min=1, max=10_000, help="Trials to reach (default: the spec's); resumes a stopped "
                                "study.")] = None,
) -> None:
    """Calibrate parameters against the paper's single-run numbers (optuna TPE, seeded,
    resumable); every trial's runs are stored as campaigns under results/calibration-<name>/."""
    from drifteval.analysis import calibration
    from drifteval.campaign.errors import CampaignError

    errors = (calibration.CalibrationError, CampaignError, FileNotFoundError)
    with bad_input("SPEC", *errors):
        study = calibration.load_calibration(spec)
    with bad_input("SPEC", *errors), writing("--results", results):
        try:
            report = calibration.calibrate(study, results, trials=trials, log=typer.echo)
        except KeyboardInterrupt:
            fail(None, f"interrupted; completed trials and the runs of the current one are kept, "
                       f"resume with: drifteval calibrate {spec}", code=130)
    typer.echo(f"{report.n_complete} trials complete in {report.folder}; best trial "
               f"{report.best_number} (objective {report.best_value}); CPU {report.cpu_s:.0f} s")
    for name, value in report.best_values.items():
        typer.echo(f"  {name} = {value:.6g}")
    for note in report.notes:
        typer.echo(f"note: {note}")
