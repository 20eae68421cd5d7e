"""Launch or resume a campaign: spec -> runs -> pool -> store -> tables.

:func:`launch` takes the folder's lock, checks the spec and the code against the folder's
manifest, sets damaged run files aside, runs what is missing (and, with ``retry_failed``, what did
not end ``ok``), writes each result as it arrives, compacts the run files once there are many,
and rebuilds ``tables/summary.*`` at the end, also after an interruption.

Resume is the same call with the same spec: finished runs are skipped. A changed spec is refused
with the list of differences, unless ``extend`` and the change only adds runs: more ice sets, more
speeds, more controllers (with options for the new controllers only). Other code (drifteval's
sources, or a version of python, jax, jaxlib, numpy, scipy, osqp, pyarrow or duckdb) is refused
with what changed, unless ``allow_code_change``: the manifest then keeps the earlier provenance
in its ``provenance_history`` and the tables say "mixed provenance".

Each run has a wall-clock limit (:func:`run_timeout`): ``run_timeout_s``, else the spec's
``[campaign] run_timeout_s``, else one derived from the spec.

Nothing stored is changed by a launch that fails before it runs anything (a damaged manifest, a
folder that is not writable, a full disk): :class:`~drifteval.campaign.store.StoreError`.
"""

from __future__ import annotations

import math
import re
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple

from drifteval.campaign import provenance
from drifteval.campaign.choices import EXECUTORS, executor_name
from drifteval._deprecation import warn_deprecated
from drifteval.campaign.errors import CampaignError, LaunchArgumentError
from drifteval.campaign.expand import RunSpec
from drifteval.campaign.folder import (DEFAULT_RESULTS, campaign_folder, check_against_folder,
                                       check_provenance, new_manifest)
# the names a launch's callers read from here; they live in folder and planning
from drifteval.campaign.folder import load_folder_campaign as load_folder_campaign
from drifteval.campaign.planning import Plan, plan, run_source
from drifteval.campaign.planning import dry_run_lines as dry_run_lines
from drifteval.campaign.spec import Campaign
from drifteval.campaign.store import CampaignStore, StoreError, utc_now
# LockError: raised by a launch, imported from here by its callers
from drifteval.campaign.store import LockError as LockError

# A Dask scheduler's address: protocol://host:port (distributed's comm protocols).
_SCHEDULER_ADDRESS = re.compile(r"(tcp|tls|inproc|ucx|ws|wss)://\S+")


def check_launch_arguments(backend: str | None = None, scheduler: str | None = None,
                           jax_cache: str | Path | None = None,
                           run_timeout_s: float | None = None, *,
                           executor: str | None = None) -> str:
    """``executor``'s name in :data:`EXECUTORS` (default ``local``; ``loky``, its former name,
    is ``local``); :class:`LaunchArgumentError` unless ``executor`` is one of them or an alias
    of one, ``scheduler`` and ``jax_cache`` come only with ``dask``, ``scheduler`` is an
    address like ``tcp://HOST:PORT`` and ``run_timeout_s`` is a number of seconds > 0.

    ``backend``, the first argument, is the former name of ``executor`` (deprecated: a
    :class:`DeprecationWarning`)."""
    choice = _Choice.of(executor, backend)
    if backend is not None:
        warn_deprecated("check_launch_arguments(backend=...)",
                        "check_launch_arguments(executor=...)")
    return _checked_arguments(choice, scheduler, jax_cache, run_timeout_s)


class _Choice(NamedTuple):
    """The executor a caller chose, and the word its errors name it by: ``executor``, or
    ``backend`` where the caller used that former name."""

    name: str
    word: str

    @classmethod
    def of(cls, executor: str | None, backend: str | None) -> _Choice:
        if executor is not None and backend is not None:
            raise TypeError("give executor or its former name backend, not both")
        if backend is not None:
            return cls(backend, "backend")
        return cls("local" if executor is None else executor, "executor")


def _checked_arguments(choice: _Choice, scheduler: str | None, jax_cache: str | Path | None,
                       run_timeout_s: float | None) -> str:
    """:func:`check_launch_arguments` of an executor chosen as ``choice``."""
    name = executor_name(choice.name)
    if name is None:
        raise LaunchArgumentError(choice.word, f"must be one of {', '.join(EXECUTORS)} "
                                               f"(got {choice.name!r})")
    for argument, value in (("scheduler", scheduler), ("jax_cache", jax_cache)):
        if value is not None and name != "dask":
            raise LaunchArgumentError(argument, f"needs the {choice.word} dask")
    if scheduler is not None and _SCHEDULER_ADDRESS.fullmatch(scheduler) is None:
        raise LaunchArgumentError("scheduler", f"must be an address like tcp://HOST:PORT "
                                               f"(got {scheduler!r})")
    if run_timeout_s is not None and not (math.isfinite(run_timeout_s) and run_timeout_s > 0):
        raise LaunchArgumentError("run_timeout_s", f"must be a number of seconds > 0 "
                                                   f"(got {run_timeout_s:g})")
    return name


@dataclass
class LaunchReport:
    folder: Path
    n_expected: int
    n_done_before: int  # finished runs found in the folder at the start
    n_selected: int  # runs this launch set out to run
    n_ran: int
    n_failed: int
    interrupted: bool
    elapsed_s: float
    notes: list[str] = field(default_factory=list)
    table: Any = None  # the summary (pandas DataFrame) written to tables/
    n_workers: int | None = None  # worker processes (dask: the cluster's worker threads)
    run_timeout_s: float | None = None
    n_quarantined: int = 0  # damaged run files set aside by this launch


def run_timeout(campaign: Campaign, run_timeout_s: float | None = None) -> float:
    """The wall-clock limit of one run: ``run_timeout_s``, else ``[campaign] run_timeout_s``,
    else :data:`TIMEOUT_FACTOR` times the expected wall time of the longest run plus
    :data:`TIMEOUT_START_S`.

    The expected wall time is the run's simulated-time limit (``max_time_s``, by default
    ``max(60 s, 4 distance_m / v_ref_mps)``: a run never simulates longer) divided by
    :data:`REAL_TIME_FACTOR`, a conservative speed of the slowest built-in controller (the MPC's
    closed loop, one SQP iteration per 20 ms control step plus the 1 ms plant, runs faster than
    real time; ESC's much faster). ``TIMEOUT_START_S`` covers the first run of a worker, which
    compiles (docs/design.md, "Compilation on a worker's first run")."""
    if run_timeout_s is not None:
        return float(run_timeout_s)
    from_spec = getattr(campaign, "run_timeout_s", None)
    if from_spec is not None:
        return float(from_spec)
    from drifteval.scenario.scenarios import make_scenario

    longest = 0.0
    for v in campaign.v_ref_mps:
        try:
            scen = make_scenario(campaign.kind, v, patches=(), **campaign.scenario_kwargs())
            longest = max(longest, float(scen.time_limit_s))
        except (TypeError, ValueError):
            longest = max(longest, 60.0)
    return TIMEOUT_FACTOR * longest / REAL_TIME_FACTOR + TIMEOUT_START_S


REAL_TIME_FACTOR = 1.0  # simulated s per wall s assumed for the slowest run (conservative)
TIMEOUT_FACTOR = 20.0
TIMEOUT_START_S = 120.0


def launch(
    campaign: Campaign,
    results: str | Path = DEFAULT_RESULTS,
    *,
    jobs: int,
    extend: bool = False,
    retry_failed: bool = False,
    max_runs: int | None = None,
    progress=None,
    log: Callable[[str], None] | None = None,
    executor: str | None = None,
    scheduler: str | None = None,
    jax_cache: str | Path | None = None,
    run_timeout_s: float | None = None,
    allow_code_change: bool = False,
    folder: str | Path | None = None,
    backend: str | None = None,
) -> LaunchReport:
    """Run the campaign's missing runs into ``results/<name>/``, or into ``folder`` (a resume
    of that folder, whatever its name: ``campaign`` is then its manifest's).

    ``executor``: where the runs go, ``local`` (the default: ``jobs`` worker processes on this
    machine; ``loky``, its former name, is an alias) or ``dask`` (the Dask cluster at
    ``scheduler``, or a local one of ``jobs`` processes if None; ``jax_cache``: the workers'
    compilation cache; :mod:`drifteval.campaign.pool.dask`). ``backend`` is its former name
    (deprecated). ``run_timeout_s``: the wall-clock limit of one run (default:
    :func:`run_timeout`).

    The steps: the arguments and the spec's code checked; the folder locked; the spec and the
    code reconciled with its manifest (:func:`_reconcile`); damaged files set aside
    (:func:`_tidy`); the plan made and the manifest written (:func:`_plan_and_record`); the runs
    dispatched, each result stored as it arrives (:func:`_dispatch`); the run files compacted
    and the tables written (:func:`_finish`).

    Raises :class:`LaunchArgumentError` for arguments that do not fit
    (:func:`check_launch_arguments`),
    :class:`LockError` if another process uses the folder, :class:`CampaignError` if the
    spec or the code conflicts with the folder's and :class:`StoreError` if the folder cannot be
    read or written; in these cases nothing was run, and nothing stored was changed.
    """
    choice = _Choice.of(executor, backend)
    if backend is not None:
        warn_deprecated("launch(backend=...)", "launch(executor=...)")
    options = LaunchOptions(
        jobs=jobs, extend=extend, retry_failed=retry_failed, max_runs=max_runs,
        executor=_checked_arguments(choice, scheduler, jax_cache, run_timeout_s),
        scheduler=scheduler, jax_cache=jax_cache, run_timeout_s=run_timeout_s,
        allow_code_change=allow_code_change, resuming=folder is not None)
    _check_code(campaign)
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    store = CampaignStore(folder if folder is not None
                          else campaign_folder(campaign, results))
    with _prestarted(options), _locked(store) as stale_note:
        campaign, state = _reconcile(campaign, store, options, stale_note)
        for note in state.notes:
            log(note)
        bad_traces, n_quarantined = _tidy(store, log)
        the_plan = _plan_and_record(campaign, store, results, state, bad_traces, options)
        n_todo = the_plan.n_todo if max_runs is None else min(max_runs, the_plan.n_todo)
        todo = the_plan.todo() if max_runs is None else islice(the_plan.todo(), max_runs)
        limit = run_timeout(campaign, run_timeout_s)
        log(_plan_line(campaign, the_plan, n_todo, store.folder))
        outcome, n_workers = _dispatch(todo, n_todo, options,
                                       _result_writer(campaign, store, state.prov), store,
                                       progress=progress, run_timeout_s=limit, log=log)
        table, late_interrupt = _finish(campaign, store, log)
    return LaunchReport(folder=store.folder, n_expected=the_plan.n_expected,
                        n_done_before=len(the_plan.done), n_selected=n_todo,
                        n_ran=outcome.n_done, n_failed=outcome.n_failed,
                        interrupted=outcome.interrupted or late_interrupt,
                        elapsed_s=time.perf_counter() - t0,
                        notes=state.notes, table=table, n_workers=n_workers,
                        run_timeout_s=limit, n_quarantined=n_quarantined)


@dataclass(frozen=True)
class LaunchOptions:
    """A launch's choices, its arguments checked (:func:`check_launch_arguments`)."""

    jobs: int
    extend: bool
    retry_failed: bool
    max_runs: int | None
    executor: str  # "local" or "dask"
    scheduler: str | None
    jax_cache: str | Path | None
    run_timeout_s: float | None
    allow_code_change: bool
    resuming: bool  # the campaign is a folder's own (drifteval resume)


class FolderState(NamedTuple):
    """The folder as a launch found it (:func:`_reconcile`): its manifest (None: a new
    folder), this process's provenance, the notes on an extension of the spec and on a change
    of the code (None: neither), and every note to show."""

    manifest: dict[str, Any] | None
    prov: dict[str, Any]
    extend_note: str | None
    prov_note: str | None
    notes: list[str]


def _check_code(campaign: Campaign) -> None:
    """Import and check the campaign's import-path arms (a spec parsed "installed" or read
    back from a folder has not imported its code yet); :class:`CampaignError` otherwise."""
    from drifteval.campaign.spec import SpecError, check_code

    try:
        check_code(campaign)
    except SpecError as err:
        raise CampaignError(str(err)) from None


@contextmanager
def _prestarted(options: LaunchOptions) -> Iterator[None]:
    """Local workers started before the body (they import while the folder is read and the
    spec expanded), and those no pool took ended after it."""
    from drifteval.campaign.pool import discard_prestarted, prestart

    if options.executor != "dask" and (options.max_runs is None or options.max_runs > 1):
        prestart(options.jobs)
    try:
        yield
    finally:
        discard_prestarted()  # those no pool took (nothing to run, or an error before)


@contextmanager
def _locked(store: CampaignStore) -> Iterator[str | None]:
    """The folder's lock held inside; yields the note on a stale lock it took over (None:
    none). A launch that fails leaves no folder behind that it made."""
    created = _first_missing(store.folder)  # the folders this launch makes (None: none)
    try:
        stale_note = store.acquire_lock()
    except StoreError:
        if created:
            _remove_if_empty(store.folder, created)
        raise
    ok = False
    try:
        yield stale_note
        ok = True
    finally:
        store.release_lock()
        if not ok and created:
            _remove_if_empty(store.folder, created)


def _reconcile(campaign: Campaign, store: CampaignStore, options: LaunchOptions,
               stale_note: str | None) -> tuple[Campaign, FolderState]:
    """The campaign against the folder's manifest (:func:`check_against_folder`,
    :func:`check_provenance`): the campaign (the folder's own where the same spec is stored
    under another name, with a note) and the folder's state."""
    notes: list[str] = []
    manifest = store.read_manifest() if store.exists() else None
    prov = provenance.current()
    extend_note = check_against_folder(campaign, store, extend=options.extend,
                                       manifest=manifest, resuming=options.resuming)
    if manifest is not None and manifest["spec"] != campaign.to_dict() and not extend_note:
        # the same spec under another name (a renamed or copied folder): the folder's own
        campaign = load_folder_campaign(store.folder)
        notes.append(f"{store.folder} holds this spec as the campaign {campaign.name!r} "
                     f"(its manifest): its runs go on under that name")
    prov_note = (check_provenance(manifest, prov, folder=store.folder,
                                  allow_code_change=options.allow_code_change)
                 if manifest is not None else None)
    notes += [n for n in (stale_note, extend_note, prov_note) if n]
    return campaign, FolderState(manifest, prov, extend_note, prov_note, notes)


def _tidy(store: CampaignStore, log: Callable[[str], None]) -> tuple[set[str], int]:
    """Clear what interrupted writers left, compact, and set damaged files aside: the runs
    whose traces are damaged (to run again) and how many files were quarantined."""
    n_tmp = store.clean_tmp()
    if n_tmp:
        log(f"removed {n_tmp} temporary file(s) left by an interrupted writer")
    n_before = len(store.quarantined_files())
    store.compact(log=log)  # also sets damaged run files aside
    bad_traces = store.quarantine_traces(log=log)
    return bad_traces, len(store.quarantined_files()) - n_before


def _plan_and_record(campaign: Campaign, store: CampaignStore, results: str | Path,
                     state: FolderState, bad_traces: set[str], options: LaunchOptions) -> Plan:
    """The launch's :class:`Plan` (the runs with a damaged trace to run again), with the
    manifest, the expected runs and a search's or an estimate's sets so far written for the
    readers of the folder."""
    from drifteval.campaign.aggregate import write_expected

    the_plan = plan(campaign, results, retry_failed=options.retry_failed, store=store,
                    runs=run_source(campaign))
    the_plan.rerun = bad_traces & the_plan.done
    _record_manifest(campaign, store, state.manifest, state.prov, the_plan.n_expected,
                     extended=bool(state.extend_note), new_code=bool(state.prov_note))
    write_expected(campaign, store, the_plan.expected)
    if campaign.points:
        store.write_points(list(campaign.points))
    return the_plan


def _result_writer(campaign: Campaign, store: CampaignStore,
                   prov: dict[str, Any]) -> Callable[[Any, RunSpec], None]:
    """The pool's ``on_result``: each result stored as it arrives, with the spec's hash and
    this process's provenance."""
    spec_hash = campaign.spec_hash()

    def on_result(result, spec: RunSpec) -> None:
        store.write_result(result, spec, spec_hash=spec_hash, provenance=prov)

    return on_result


def _finish(campaign: Campaign, store: CampaignStore,
            log: Callable[[str], None]) -> tuple[Any, bool]:
    """Compact the run files and write the tables: ``(the summary, whether a Ctrl-C came
    meanwhile)``. A Ctrl-C from here on (a second one, pressed while the first one's stop
    ends) waits for them, then counts as an interruption: raised, it would cut them short, or
    interrupt their DuckDB query with an error of its own."""
    from drifteval.campaign.aggregate import write_summary
    from drifteval.campaign.pool import defer_interrupts

    with defer_interrupts() as held:
        _compact(store, log)
        table = write_summary(campaign, store)
    return table, held.requested


def _record_manifest(campaign: Campaign, store: CampaignStore, manifest: dict | None,
                     prov: dict, n_expected: int, *, extended: bool, new_code: bool) -> None:
    """Write a new folder's manifest, or record in the existing one an extension of the spec
    (its former spec in ``history``) or a change of code (``provenance_history``)."""
    if manifest is None:
        store.write_manifest(new_manifest(campaign, n_expected, prov))
        return
    if not (extended or new_code):
        return
    if extended:
        manifest.setdefault("history", []).append({"spec_hash": manifest["spec_hash"],
                                                   "spec_text": manifest["spec_text"],
                                                   "replaced_at": utc_now()})
        manifest.update(spec_source=campaign.source, spec_text=campaign.text,
                        spec=campaign.to_dict(), spec_hash=campaign.spec_hash(),
                        n_runs=n_expected)
    if new_code:
        manifest.setdefault("provenance_history", []).append(
            {**provenance.of_manifest(manifest), "replaced_at": utc_now()})
        manifest.update(provenance=prov, mixed_provenance=True,
                        drifteval_version=prov["drifteval_version"],
                        git_commit=prov["git_commit"], source_hash=prov["source_hash"])
    manifest["updated_at"] = utc_now()
    store.write_manifest(manifest)


def _plan_line(campaign: Campaign, the_plan, n_todo: int, folder: Path) -> str:
    """``NAME: 600 runs, 100 done (3 failed, to retry), 500 to run -> FOLDER``."""
    failed = the_plan.failed
    again = [f"{len(failed)} failed, to retry"] if failed else []
    again += [f"{len(the_plan.rerun)} with a damaged trace"] if the_plan.rerun else []
    again_text = f" ({'; '.join(again)})" if again else ""
    return (f"{campaign.name}: {the_plan.n_expected} runs, {len(the_plan.done)} done"
            f"{again_text}, {n_todo} to run -> {folder}")


def _dispatch(todo, n_todo: int, options: LaunchOptions, on_result, store: CampaignStore, *,
              progress, run_timeout_s: float, log: Callable[[str], None]) -> tuple[Any, int]:
    """Run ``todo`` (``n_todo`` runs) on the pool, on a Dask cluster for the executor
    ``dask``, each result to ``on_result``: ``(PoolOutcome, the number of workers)``. If it
    fails or is interrupted, the run files written so far are compacted before it raises."""
    from drifteval.campaign.pool import PoolOutcome, run_pool

    if not n_todo:
        return PoolOutcome(0, 0, False, 0.0), options.jobs
    given = dict(on_result=on_result, progress=progress, total=n_todo,
                 run_timeout_s=run_timeout_s)
    try:
        if options.executor == "dask":
            from drifteval.campaign.pool.dask import dask_parallel

            with dask_parallel(options.scheduler, jobs=options.jobs, jax_cache=options.jax_cache,
                               log=log) as n_workers:
                return run_pool(todo, jobs=n_workers, **given), n_workers
        return run_pool(todo, jobs=options.jobs, **given), options.jobs
    except BaseException:
        _compact(store, log)
        raise


def _compact(store: CampaignStore, log: Callable[[str], None]) -> None:
    try:
        store.compact(log=log)
    except StoreError as err:  # the loose files stay: the next launch compacts them
        log(f"warning: {err}")


def _first_missing(folder: Path) -> Path | None:
    """The outermost folder on the way to ``folder`` that does not exist yet (``folder`` itself,
    or a ``--results`` folder above it), None if ``folder`` exists."""
    missing = None
    for path in (folder, *folder.parents):
        if path.exists():
            break
        missing = path
    return missing


def _remove_if_empty(folder: Path, created: Path) -> None:
    """A launch that failed on a new folder leaves nothing behind: ``folder``'s own empty
    subfolders, then it and the folders above it up to ``created``, the outermost one the
    launch made, while they are empty."""
    try:
        for sub in ("runs/parts", "runs", "traces", "tables", "quarantine"):
            if (folder / sub).is_dir() and not any((folder / sub).iterdir()):
                (folder / sub).rmdir()
        for path in (folder, *folder.parents):
            if not path.is_dir() or any(path.iterdir()):
                break
            path.rmdir()
            if path == created:
                break
    except OSError:
        pass
