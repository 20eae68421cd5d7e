"""``drifteval run``, ``resume``, ``status``, ``table``, ``query``: campaigns and their tables.

:func:`drifteval.campaign.launch.launch` checks its own arguments
(:class:`~drifteval.campaign.launch.LaunchArgumentError`, mapped to the option by
:data:`LAUNCH_OPTIONS`), the spec, the folder and the code; this module prints what it reports.

A controller named by an import path is code (:mod:`drifteval.control.registry`): ``run`` and
``resume`` say which modules they import, once, then import and check them before any run;
``run --dry-run``, ``status``, ``table`` and ``query`` import none of them (a note says so, and
one that needs such code to answer says that instead, exit code 2).
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from itertools import islice
from pathlib import Path
from typing import Annotated, Iterator, Literal, Optional

import typer

from drifteval.campaign.choices import EXECUTORS, QUERY_FORMATS, TABLE_FORMATS, executor_name
from drifteval.cli._common import App, bad_input, fail, one_line
from drifteval.cli._inputs import FolderArg, load_folder, not_a_file, read_store

app = App()

LAUNCH_OPTIONS = {"executor": "--executor", "backend": "--backend", "scheduler": "--scheduler",
                  "jax_cache": "--jax-cache", "run_timeout_s": "--run-timeout"}
JobsOpt = Annotated[Optional[int], typer.Option(
    "--jobs", "-j", metavar="N", min=1, help="Worker processes (one per core, each pinned to "
    "its own core); default: the number of cores.")]
RetryOpt = Annotated[bool, typer.Option(
    "--retry-failed", help="Also rerun finished runs whose status is not ok.")]
MaxRunsOpt = Annotated[Optional[int], typer.Option(
    "--max-runs", metavar="N", min=0, help="Run at most N of the remaining runs, then stop.")]


def executor_choice(text: str) -> str:
    """An executor's name, ``loky`` (the local executor's former name) read as ``local``."""
    name = executor_name(text)
    if name is None:
        raise ValueError(f"must be one of {', '.join(EXECUTORS)} (got {text!r})")
    return name


ExecutorOpt = Annotated[Optional[str], typer.Option(
    "--executor", metavar=f"<{'|'.join(EXECUTORS)}>", parser=executor_choice, help="Where the "
    "runs go. local (the default): worker processes on this machine (also accepted as loky, "
    "its former name); dask: a Dask cluster (extra 'dask', see --scheduler), this process "
    "still the only writer of the results.")]
# --executor's former name, for one more release (a deprecation line on stderr)
BackendOpt = Annotated[Optional[str], typer.Option(
    "--backend", metavar=f"<{'|'.join(EXECUTORS)}>", parser=executor_choice, hidden=True,
    help="Deprecated: the former name of --executor.")]
SchedulerOpt = Annotated[Optional[str], typer.Option(
    "--scheduler", metavar="tcp://HOST:PORT", help="With --executor dask: the Dask scheduler's "
    "address; default: a local cluster of --jobs worker processes on 127.0.0.1.")]
JaxCacheOpt = Annotated[Optional[Path], typer.Option(
    "--jax-cache", metavar="DIR", parser=not_a_file, help="With --executor dask: the workers' "
    "JAX compilation cache, e.g. on shared storage; default: each worker's "
    "DRIFTEVAL_JAX_CACHE or ~/.cache/drifteval/jax.")]
RunTimeoutOpt = Annotated[Optional[float], typer.Option(
    "--run-timeout", metavar="SECONDS", help="Wall-clock limit of one run: a run past it has "
    "its worker killed and ends as 'timeout'; default: the spec's [campaign] run_timeout_s, "
    "else 20x the run's simulated-time limit plus 120 s. A batch of N ESC runs gets N times "
    "the limit. On a Dask cluster the run's thread is stopped instead (a call stuck in C "
    "keeps its thread until it returns).")]
AllowCodeChangeOpt = Annotated[bool, typer.Option(
    "--allow-code-change", help="Resume or extend a folder run with other drifteval sources "
    "or package versions; the manifest keeps both and the tables say 'mixed provenance'.")]
ResultsOpt = Annotated[Path, typer.Option(
    metavar="DIR", parser=not_a_file, help="Results folder; the campaign goes to "
    "DIR/<name>/.")]


def load_spec(path: Path):
    """The spec at ``path``, its import-path arms not imported yet (:func:`import_code`)."""
    from drifteval.campaign.spec import CHECK_INSTALLED, SpecError, load_campaign

    with bad_input(None, SpecError):
        return load_campaign(path, check_controllers=CHECK_INSTALLED)


def import_code(campaign) -> None:
    """Before a launch: name the modules of the campaign's import-path arms on stderr (one
    line), then import them and check those arms' options (bad input otherwise)."""
    from drifteval.campaign.spec import SpecError, check_code, code_arms, import_line

    line = import_line(code_arms(campaign))
    if line is None:
        return
    typer.echo(line, err=True)
    with bad_input(None, SpecError):
        check_code(campaign)


@contextmanager
def without_code(campaign, *, listing: bool = False) -> Iterator[None]:
    """For a command that only reads: the note on the campaign's import-path arms (stderr, one
    line), then the body with no import path importable; one that needs such code to answer is
    bad input (exit code 2)."""
    from drifteval.campaign.spec import code_arms, code_note
    from drifteval.control.registry import CodeNotLoaded, no_import_paths

    note = code_note(code_arms(campaign), listing=listing)
    if note is not None:
        typer.echo(note, err=True)
    with bad_input(None, CodeNotLoaded), no_import_paths():
        yield


def launch_and_report(campaign, results: Path, *, jobs: int | None = None, extend: bool = False,
                      retry_failed: bool = False, max_runs: int | None = None,
                      executor: str | None = None, scheduler: str | None = None,
                      jax_cache: Path | None = None, run_timeout: float | None = None,
                      allow_code_change: bool = False, folder: Path | None = None,
                      backend: str | None = None) -> None:
    """Launch (:func:`drifteval.campaign.launch.launch`), then print Table I and the rate;
    ``folder``: resume that folder (whatever its name). ``backend``: the former name of
    ``executor`` (deprecated; the launch's messages then name ``--backend``)."""
    from drifteval.campaign.aggregate import format_frame, table_title
    from drifteval.campaign.errors import CampaignError, LaunchArgumentError
    from drifteval.campaign.intervals import interval_columns
    from drifteval.campaign.launch import campaign_folder, launch
    from drifteval.campaign.pool import default_jobs
    from drifteval.campaign.store import LockError, StoreError

    n_jobs = jobs or default_jobs()
    chosen = executor or backend or "local"
    again = "" if chosen == "local" else (
        f" --executor {chosen}" + (f" --scheduler {scheduler}" if scheduler else ""))
    # the former name goes to the launch as given, so that its messages name the option typed
    named = {"executor": executor} if backend is None else {"backend": backend}

    def do_launch(spec, max_runs=max_runs):
        return launch(spec, results, jobs=n_jobs, extend=extend, retry_failed=retry_failed,
                      max_runs=max_runs, scheduler=scheduler, jax_cache=jax_cache,
                      run_timeout_s=run_timeout, allow_code_change=allow_code_change,
                      folder=folder, **named)

    try:
        if campaign.search is not None or campaign.estimate is not None:
            from drifteval.cli.failures import run_adaptive

            report = run_adaptive(campaign, do_launch, folder or campaign_folder(campaign, results),
                                  max_runs=max_runs)
            if report is None:  # nothing ran: the stages were all stored
                return
        else:
            report = do_launch(campaign)
    except LaunchArgumentError as err:
        fail(LAUNCH_OPTIONS[err.argument], str(err))
    except (CampaignError, StoreError) as err:
        fail(None, one_line(err))
    except OSError as err:  # e.g. a full disk outside the store's own writes
        fail(None, f"{err.strerror or err}{f' ({err.filename})' if err.filename else ''}; the "
                   f"runs stored so far are kept")
    except LockError as err:
        fail(None, str(err), code=1)
    except KeyboardInterrupt:
        fail(None, f"interrupted; finished runs are kept, resume with: drifteval resume "
                   f"{folder or campaign_folder(campaign, results)}{again}",
             code=130)
    rate = report.n_ran / report.elapsed_s * 3600.0 if report.elapsed_s > 0 and report.n_ran else 0
    if campaign.search is None and campaign.estimate is None:  # printed its own summary
        typer.echo(format_frame(report.table, "text", title=table_title(campaign, report.table),
                                significant=interval_columns(report.table)))
        typer.echo(f"tables: {report.folder / 'tables'}/summary.{{parquet,md,csv}}")
    typer.echo(f"this launch: {report.n_ran} run(s) finished ({report.n_failed} failed) in "
               f"{report.elapsed_s:.1f} s on {report.n_workers or n_jobs} worker(s)"
               + (f", {rate:.0f} runs/hour" if rate else ""))
    if report.interrupted:
        typer.echo(f"interrupted: {int(report.table.n_done.sum())} runs done of "
                   f"{report.n_expected}, resume with: drifteval resume {report.folder}{again}",
                   err=True)
        raise typer.Exit(code=130)


def _launch_options(ctx: typer.Context) -> dict:
    """The options 'run' and 'resume' share, as given; a deprecation line on stderr for
    ``--backend``, the former name of ``--executor`` (bad input with both)."""
    from drifteval._deprecation import deprecation_message

    if ctx.params["backend"] is not None:
        if ctx.params["executor"] is not None:
            fail("--backend", "is the former name of --executor: give only --executor")
        typer.echo(f"warning: {deprecation_message('--backend', '--executor')}", err=True)
    return {name: ctx.params[name] for name in ("jobs", "retry_failed", "max_runs", "executor",
                                                "backend", "scheduler", "jax_cache",
                                                "run_timeout", "allow_code_change")}


@app.command("run")
def run_cmd(
    ctx: typer.Context,
    spec: Annotated[Path, typer.Argument(
        metavar="SPEC", help="Campaign spec (TOML), e.g. campaigns/paper-table1.toml.")],
    results: ResultsOpt = Path("results"),
    jobs: JobsOpt = None,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="List the runs (id, arm, speed, ice set, done or not, ice patches, "
        "varied car fields); run nothing, write nothing.")] = False,
    extend: Annotated[bool, typer.Option(
        "--extend", help="Accept a spec that only adds runs (ice sets, speeds, controllers) to "
        "the folder's.")] = False,
    retry_failed: RetryOpt = False,
    max_runs: MaxRunsOpt = None,
    executor: ExecutorOpt = None,
    scheduler: SchedulerOpt = None,
    jax_cache: JaxCacheOpt = None,
    run_timeout: RunTimeoutOpt = None,
    allow_code_change: AllowCodeChangeOpt = False,
    backend: BackendOpt = None,
) -> None:
    """Run a campaign, then print its Table I.

    Every (ice set, arm, speed) of the spec on a pool of workers, one Parquet row per run under
    DIR/<name>/runs/. Running it again resumes it."""
    options = _launch_options(ctx)
    campaign = load_spec(spec)
    if dry_run:
        from drifteval.campaign.planning import dry_run_lines

        with without_code(campaign, listing=True):
            lines = dry_run_lines(campaign, results, retry_failed=retry_failed)
            while True:  # streamed, a block at a time: a spec of 10^6 runs prints 10^6 lines
                block = list(islice(lines, 4096))
                if not block:
                    return
                sys.stdout.write("\n".join(block) + "\n")
    import_code(campaign)
    launch_and_report(campaign, results, extend=extend, **options)


@app.command()
def resume(
    ctx: typer.Context,
    folder: FolderArg,
    jobs: JobsOpt = None,
    retry_failed: RetryOpt = False,
    max_runs: MaxRunsOpt = None,
    executor: ExecutorOpt = None,
    scheduler: SchedulerOpt = None,
    jax_cache: JaxCacheOpt = None,
    run_timeout: RunTimeoutOpt = None,
    allow_code_change: AllowCodeChangeOpt = False,
    backend: BackendOpt = None,
) -> None:
    """Resume a campaign from its folder (the spec stored in its manifest): run what is left."""
    options = _launch_options(ctx)
    campaign = load_folder(folder)  # its import-path arms not imported yet
    import_code(campaign)
    launch_and_report(campaign, folder.parent, folder=folder, **options)


@app.command()
def status(folder: FolderArg) -> None:
    """Runs done by status, arm and speed, what is left, damaged and quarantined run files."""
    from drifteval.campaign.aggregate import status_lines
    from drifteval.campaign.store import CampaignStore

    campaign = load_folder(folder, check_controllers=False)
    with without_code(campaign):
        lines = read_store(folder, lambda: status_lines(campaign, CampaignStore(folder)))
    typer.echo("\n".join(lines))


@app.command()
def table(
    folder: FolderArg,
    fmt: Annotated[Literal[TABLE_FORMATS], typer.Option("--format", help="Output format.")] = "text",
) -> None:
    """The paper's Table I per (speed, arm).

    Median mean and max |e - e_ref|, runs with max |beta| > 10 deg, runs that left the lane,
    runs done of runs expected (S3: collisions, clearance, off road); each count's share of the
    counted runs with its exact (Clopper-Pearson) 95% interval (p_departed, p_departed_ci_low,
    p_departed_ci_high, ...)."""
    from drifteval.campaign.aggregate import format_frame, summary_table, table_title
    from drifteval.campaign.intervals import interval_columns, with_exact_intervals
    from drifteval.campaign.store import CampaignStore

    campaign = load_folder(folder, check_controllers=False)
    with without_code(campaign):
        frame = read_store(folder, lambda: with_exact_intervals(
            summary_table(campaign, CampaignStore(folder))))
    title = table_title(campaign, frame) if fmt in ("text", "md") else None
    typer.echo(format_frame(frame, fmt, title=title, significant=interval_columns(frame)))


@app.command()
def query(
    folder: FolderArg,
    sql: Annotated[str, typer.Argument(
        metavar="SQL", help="One DuckDB SELECT over the views 'runs' (one row per run) and "
        "'traces' (every trace row, with run_id).")],
    fmt: Annotated[Literal[QUERY_FORMATS], typer.Option("--format", help="Output format.")] = "text",
) -> None:
    """Query the run rows with one read-only SQL SELECT.

    For example: drifteval query results/smoke "SELECT arm, median(max_abs_lat_err_m) FROM runs
    WHERE v_ref_mps = 25 GROUP BY arm".

    Every value is written exactly (docs/interfaces.md, section 3). json: integers of any width
    as numbers, a DECIMAL of over 15 digits as text, NaN and infinities as "nan", "inf" and
    "-inf", null only for NULL, dates and times as ISO 8601 text (TIMETZ with its offset),
    INTERVAL as an ISO 8601 duration that keeps its months (P1M), BLOB as base64. csv: each cell
    is that form, a LIST, STRUCT or MAP as its JSON text; NULL is an empty cell, an empty text
    is ""."""
    import duckdb

    from drifteval.campaign.aggregate import format_cells
    from drifteval.campaign.query import QueryRefused, format_result, read_exact, text_cells
    from drifteval.campaign.spec import code_arms_of_spec, code_note
    from drifteval.campaign.store import CampaignStore, StoreError
    from drifteval.control.registry import no_import_paths

    store = CampaignStore(folder)
    if not store.exists():  # no manifest is needed to query, but a folder of no campaign is bad
        load_folder(folder, check_controllers=False)
    try:
        manifest = store.read_manifest()
    except (StoreError, OSError) as err:  # the rows are still there to read
        manifest = None
        typer.echo(f"warning: {one_line(err)}; this query reads the run files without it",
                   err=True)
    note = code_note(code_arms_of_spec(manifest))
    if note is not None:
        typer.echo(note, err=True)
    with bad_input(None, QueryRefused), bad_input("SQL", duckdb.Error), no_import_paths():
        result = read_exact(store, sql, warn=lambda line: typer.echo(line, err=True))
    if fmt == "text":
        typer.echo(format_cells(result.columns, text_cells(result), result.numeric, "text",
                                digits=None))
    else:
        typer.echo(format_result(result, fmt))
