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
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

from drifteval.campaign import provenance
from drifteval.campaign.choices import BACKENDS, backend_name
from drifteval.campaign.errors import CampaignError, LaunchArgumentError
from drifteval.campaign.expand import RunSpec
from drifteval.campaign.spec import Campaign, parse_campaign
from drifteval.campaign.store import MANIFEST_FORMAT, CampaignStore, LockError, StoreError  # noqa: F401

DEFAULT_RESULTS = Path("results")
# A Dask scheduler's address: protocol://host:port (distributed's comm protocols).
_SCHEDULER_ADDRESS = re.compile(r"(tcp|tls|inproc|ucx|ws|wss)://\S+")


def check_launch_arguments(backend: str = "local", scheduler: str | None = None,
                           jax_cache: str | Path | None = None,
                           run_timeout_s: float | None = None) -> str:
    """``backend``'s name in :data:`BACKENDS` (``local`` for its former name ``loky``);
    :class:`LaunchArgumentError` unless ``backend`` is one of them or an alias of one,
    ``scheduler`` and ``jax_cache`` come only with ``dask``, ``scheduler`` is an address like
    ``tcp://HOST:PORT`` and ``run_timeout_s`` is a number of seconds > 0."""
    name = backend_name(backend)
    if name is None:
        raise LaunchArgumentError("backend", f"must be one of {', '.join(BACKENDS)} "
                                             f"(got {backend!r})")
    backend = name
    for argument, value in (("scheduler", scheduler), ("jax_cache", jax_cache)):
        if value is not None and backend != "dask":
            raise LaunchArgumentError(argument, "needs the backend dask")
    if scheduler is not None and _SCHEDULER_ADDRESS.fullmatch(scheduler) is None:
        raise LaunchArgumentError("scheduler", f"must be an address like tcp://HOST:PORT "
                                               f"(got {scheduler!r})")
    if run_timeout_s is not None and not (math.isfinite(run_timeout_s) and run_timeout_s > 0):
        raise LaunchArgumentError("run_timeout_s", f"must be a number of seconds > 0 "
                                                   f"(got {run_timeout_s:g})")
    return backend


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


def campaign_folder(campaign: Campaign, results: str | Path = DEFAULT_RESULTS) -> Path:
    return Path(results) / campaign.name


def load_folder_campaign(folder: str | Path, *, check_controllers: bool = True) -> Campaign:
    """The campaign a results folder was run with (its manifest's spec; ``check_controllers``:
    see :func:`~drifteval.campaign.spec.parse_campaign`)."""
    store = CampaignStore(folder)
    if not store.exists():
        raise CampaignError(f"{folder} is not a campaign folder (no manifest.json)")
    manifest = store.read_manifest()
    if not isinstance(manifest.get("spec_text"), str):
        raise StoreError(f"{store.manifest_path} is damaged (no spec_text); nothing was changed: "
                         "restore it, or move the folder away to start afresh")
    from drifteval.campaign.spec import stored_road

    with stored_road(manifest["spec"].get("road")):
        campaign = parse_campaign(manifest["spec_text"],
                                  source=f"{store.manifest_path} (spec_text)",
                                  check_controllers=check_controllers)
    if campaign.search is not None or campaign.estimate is not None:
        campaign = campaign.with_points(tuple(store.read_points()))  # the sets run so far
    return campaign


def spec_diff(old: dict[str, Any], new: dict[str, Any], where: str = "") -> list[str]:
    """Differences of two normalised specs as ``[section].key: old -> new`` lines."""
    out = []
    for key in sorted(set(old) | set(new), key=str):
        path = f"{where}.{key}" if where else f"[{key}]"
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += spec_diff(a, b, path)
        elif a != b:
            out.append(f"{path}: {a!r} -> {b!r}")
    return out


def same_but_name(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether two normalised specs differ at most in ``[campaign].name``."""
    def unnamed(spec: dict[str, Any]) -> dict[str, Any]:
        section = spec.get("campaign")
        if not isinstance(section, dict):
            return spec
        return {**spec, "campaign": {k: v for k, v in section.items() if k != "name"}}

    return unnamed(old) == unnamed(new)


def _extension_problems(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Why ``new`` is not ``old`` plus runs (empty list: it is)."""
    problems = []
    rest_old = {k: v for k, v in old.items() if k not in ("ice", "grid", "controller")}
    rest_new = {k: v for k, v in new.items() if k not in ("ice", "grid", "controller")}
    for rest in (rest_old, rest_new):  # a new description changes no run
        rest["campaign"] = {k: v for k, v in rest["campaign"].items() if k != "description"}
    problems += spec_diff(rest_old, rest_new)
    ice_old = {k: v for k, v in old["ice"].items() if k != "sets"}
    ice_new = {k: v for k, v in new["ice"].items() if k != "sets"}
    problems += spec_diff({"ice": ice_old}, {"ice": ice_new})
    if new["ice"]["sets"] < old["ice"]["sets"]:
        problems.append(f"[ice].sets: {old['ice']['sets']} -> {new['ice']['sets']} (fewer)")
    for key in ("controller", "v_ref_mps"):
        missing = [x for x in old["grid"][key] if x not in new["grid"][key]]
        if missing:
            problems.append(f"[grid].{key}: drops {missing}")
    for name in old["grid"]["controller"]:
        a, b = old["controller"].get(name, {}), new["controller"].get(name, {})
        if a != b:
            problems += spec_diff({"controller": {name: a}}, {"controller": {name: b}})
    return problems


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _manifest(campaign: Campaign, n_runs: int, prov: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": MANIFEST_FORMAT,
        "campaign": campaign.name,
        "spec_source": campaign.source,
        "spec_text": campaign.text,
        "spec": campaign.to_dict(),
        "spec_hash": campaign.spec_hash(),
        "n_runs": n_runs,
        "drifteval_version": prov["drifteval_version"],
        "git_commit": prov["git_commit"],
        "source_hash": prov["source_hash"],
        "provenance": prov,
        "provenance_history": [],
        "created_at": _now(),
        "updated_at": _now(),
        "history": [],
    }


def check_provenance(manifest: dict[str, Any], prov: dict[str, Any], *, folder: Path,
                     allow_code_change: bool) -> str | None:
    """Raise :class:`CampaignError` if ``prov`` (this process) differs from the provenance the
    folder was run with, unless ``allow_code_change``; then a note saying what changed."""
    changed = provenance.changes(provenance.of_manifest(manifest), prov)
    if not changed:
        return None
    if not allow_code_change:
        raise CampaignError(f"{folder} was run with other code: {'; '.join(changed)}; resuming "
                            f"would mix rows of two code versions: run it with the code it was "
                            f"started with, use another --results folder, or pass "
                            f"--allow-code-change to mix them (the tables will say so)")
    return f"mixing provenance in {folder} (--allow-code-change): {'; '.join(changed)}"


def run_timeout(campaign: Campaign, run_timeout_s: float | None = None) -> float:
    """The wall-clock limit of one run: ``run_timeout_s``, else ``[campaign] run_timeout_s``,
    else :data:`TIMEOUT_FACTOR` times the expected wall time of the longest run plus
    :data:`TIMEOUT_START_S`.

    The expected wall time is the run's simulated-time limit (``max_time_s``, by default
    ``max(60 s, 4 distance_m / v_ref_mps)``: a run never simulates longer) divided by
    :data:`REAL_TIME_FACTOR`, a conservative speed of the slowest built-in controller (the MPC's
    closed loop ran about 2-4x faster than real time on this machine's 2 cores, one SQP iteration
    of ~1.5 ms per 20 ms step plus the 1 ms plant; ESC about 20x). ``TIMEOUT_START_S`` covers the
    first run of a worker, which compiles (docs/design.md, "Compilation on a worker's first
    run")."""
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


def check_against_folder(campaign: Campaign, store: CampaignStore, *, extend: bool,
                         manifest: dict[str, Any] | None = None,
                         resuming: bool = False) -> str | None:
    """Raise :class:`CampaignError` if the folder holds another spec that ``extend`` does not
    allow; a note if the spec will be extended. A folder whose manifest names another campaign
    (a renamed or copied folder) is accepted only for the same spec under the other name
    (:func:`same_but_name`). ``resuming``: the spec is the folder's own (``drifteval resume``),
    so the hints name what resume can do."""
    if manifest is None:
        if not store.exists():
            return None
        manifest = store.read_manifest()
    old, new = manifest["spec"], campaign.to_dict()
    if old == new:
        return None
    named = old.get("campaign", {}).get("name") if isinstance(old.get("campaign"), dict) else None
    if named != campaign.name:
        if same_but_name(old, new):
            return None
        raise CampaignError(f"{store.folder} holds the campaign {named!r} (its manifest), not "
                            f"{campaign.name!r}, and the specs differ in more than the name: "
                            f"{'; '.join(spec_diff(old, new))}; use another --results folder")
    diffs = _with_files(spec_diff(old, new), campaign)
    problems = _with_files(_extension_problems(old, new), campaign)
    where = f"{store.folder} was started with a different spec"
    if resuming:
        where = (f"{store.manifest_path} holds two different specs (its 'spec' and its "
                 f"'spec_text')")
    if not extend:
        hint = ("; it only adds runs: rerun with --extend to add them" if not problems else
                "; use another [campaign].name (or another --results folder) for a new campaign")
        if resuming:
            hint = ("; restore the manifest, or add the runs with 'drifteval run SPEC --results "
                    f"{store.folder.parent} --extend' from the spec you want")
        raise CampaignError(f"{where}: {'; '.join(diffs)}{hint}")
    if problems:
        raise CampaignError(f"{where}, and --extend only allows added ice sets, speeds or "
                            f"controllers: {'; '.join(problems)}")
    return f"extending {store.folder}: {'; '.join(diffs)}"


def _with_files(diffs: list[str], campaign: Campaign) -> list[str]:
    """``diffs`` saying, on the first ``[road]`` line, the file the spec's road was read from:
    a changed knots file shows as a changed road."""
    if campaign.road_file is None:
        return diffs
    for k, line in enumerate(diffs):
        if line.startswith("[road]"):
            return [*diffs[:k], f"{line} (the spec's [road] knots_file {campaign.road_file} "
                                f"is not the file the folder was started with)", *diffs[k + 1:]]
    return diffs


@dataclass
class Plan:
    """What a launch of ``campaign`` on its folder would do."""

    n_expected: int
    done: set[str]  # expected runs with a row
    failed: set[str]  # of which not ok, when retrying failures (else empty)
    runs: Callable[[], Iterator[RunSpec]]  # the campaign's runs, in run order, afresh each call
    expected: Any = None  # pyarrow Table: run_id, controller, arm, v_ref_mps, ice_set
    rerun: set[str] = field(default_factory=set)  # done, but their trace was damaged

    def todo(self) -> Iterator[RunSpec]:
        again = self.failed | self.rerun
        return (r for r in self.runs() if r.run_id not in self.done or r.run_id in again)

    @property
    def n_todo(self) -> int:
        return self.n_expected - len(self.done) + len(self.failed | self.rerun)


def run_source(campaign: Campaign) -> Callable[[], Iterator[RunSpec]]:
    """A function that yields the campaign's runs afresh: streamed by ``expand.iter_runs`` where
    it exists, else the list of :func:`expand.expand`, made once and kept."""
    from drifteval.campaign import expand as expand_module

    iter_runs = getattr(expand_module, "iter_runs", None)
    if iter_runs is not None:
        return lambda: iter_runs(campaign)
    runs = expand_module.expand(campaign)
    return lambda: iter(runs)


def plan(campaign: Campaign, results: str | Path = DEFAULT_RESULTS, *, retry_failed: bool = False,
         store: CampaignStore | None = None, runs=None) -> Plan:
    """The expected runs, those done and (``retry_failed``) those failed, of ``campaign`` in its
    folder under ``results``."""
    from drifteval.campaign.aggregate import expected_runs

    store = store or CampaignStore(campaign_folder(campaign, results))
    runs = runs or run_source(campaign)
    expected = expected_runs(campaign, store, runs=runs)
    ids = set(expected["run_id"].to_pylist())
    done = store.done_ids() & ids
    failed = _failed(store, done) if retry_failed else set()
    return Plan(n_expected=len(ids), done=done, failed=failed, runs=runs, expected=expected)


def _failed(store: CampaignStore, ids: set[str]) -> set[str]:
    """Those of the stored runs ``ids`` whose status is not ``ok``."""
    if not ids:
        return set()
    rows = store.read_rows(ids, columns=["run_id", "status"])
    return {i for i, s in zip(rows["run_id"].to_pylist(), rows["status"].to_pylist())
            if s != "ok"}


def dry_run_lines(campaign: Campaign, results: str | Path = DEFAULT_RESULTS, *,
                  retry_failed: bool = False) -> Iterator[str]:
    """What a launch would run, as text lines, streamed and writing nothing (a spec of 10^6
    runs gives 10^6 lines): a header; per run its id, arm, speed, ice set, state (``done``,
    ``todo``, ``failed`` with ``retry_failed``), patches and the car fields the spec varies;
    a count of the runs; a warning where the folder holds a spec that differs."""
    folder = campaign_folder(campaign, results)
    store = CampaignStore(folder)
    try:
        note = check_against_folder(campaign, store, extend=True)
    except (CampaignError, StoreError) as err:
        note = f"warning: {' '.join(str(err).split())}"
    if campaign.staged:  # its sets are decided by its stages: those run so far are listed
        campaign = campaign.with_points(tuple(store.read_points()) if store.exists() else ())
        staged = ("[estimate]: up to max_runs draws a chain, every arm of 'arms' on its "
                  "estimation draws" if campaign.estimate is not None else
                  "[search]: 'runs' points a chain, run by its arm")
        note = "; ".join(x for x in (note, f"the sets are decided round by round ({staged}): "
                                          "listed are those decided so far") if x)
    # the folder's run ids, not the expected table, say what is done: one pass over the runs
    done = store.done_ids()
    failed = _failed(store, done) if retry_failed else set()
    car_fields = tuple(campaign.vehicle_fields)
    if campaign.sensitivity is not None:
        car_fields += tuple(n.split(".", 1)[1] for n, _, _ in campaign.sensitivity.parameters
                            if n.startswith("vehicle.") and n.split(".", 1)[1] not in car_fields)
    show_mu = campaign.base_mu is not None
    extra = " ".join([*(["base_mu"] if show_mu else []), *car_fields])
    yield (f"{'run_id':16}  {'arm':14}  {'v_ref_mps':>9}  {'ice_set':>7}  {'state':6}  "
           f"patches (axle:start_m+length_m@mu){'  ' + extra if extra else ''}")
    from drifteval.campaign.expand import iter_run_groups

    n_expected = n_done = n_todo = 0
    arm_speed: dict[tuple[str, float], str] = {}
    for group in iter_run_groups(campaign, specs=False):  # a set's runs share its draws
        described = " ".join(f"{p['axle']}:{p['start_m']:.2f}+{p['length_m']:.2f}@{p['mu']:g}"
                             + _lateral_text(p) for p in group.patches) or "-"
        values = ([f"{group.base_mu:.4g}"] if show_mu else []) + [
            f"{name}={group.car[name]:.6g}" for name in car_fields]
        described += ("  " + " ".join(values)) if values else ""
        ice = f"{group.ice_set:7d}"
        for r in group.runs:
            state = "failed" if r.run_id in failed else "done" if r.run_id in done else "todo"
            n_expected += 1
            n_done += state != "todo"
            n_todo += state != "done"
            key = (r.arm_name, r.v_ref_mps)
            if key not in arm_speed:
                arm_speed[key] = f"{r.arm_name:14}  {r.v_ref_mps:9g}"
            yield f"{r.run_id:16}  {arm_speed[key]}  {ice}  {state:6}  {described}"
    points = (len(campaign.vehicle_grid) * len(campaign.other_grid) * len(campaign.loop_grid)
              * len(campaign.belief_grid))
    grid = f" x {points} grid points" if points > 1 else ""
    yield (f"{campaign.name}: {n_expected} runs ({campaign.sets} sets x "
           f"{len(campaign.v_ref_mps)} speeds x {len(campaign.arm_names)} arms{grid}), "
           f"{n_done} done, {n_todo} to run -> {folder}")
    if note:
        yield note


def _lateral_text(patch: dict[str, Any]) -> str:
    """A drawn patch's lateral extent in a dry run's line: ``/left``, ``/e=-1.5..0.5``."""
    if "e_m" in patch:
        return f"/e={patch['e_m'][0]:g}..{patch['e_m'][1]:g}"
    return f"/{patch['side']}" if "side" in patch else ""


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
    backend: str = "local",
    scheduler: str | None = None,
    jax_cache: str | Path | None = None,
    run_timeout_s: float | None = None,
    allow_code_change: bool = False,
    folder: str | Path | None = None,
) -> LaunchReport:
    """Run the campaign's missing runs into ``results/<name>/``, or into ``folder`` (a resume
    of that folder, whatever its name: ``campaign`` is then its manifest's).

    ``backend``: ``local`` (``jobs`` worker processes on this machine; ``loky``, its former
    name, is an alias) or ``dask`` (the Dask cluster at ``scheduler``, or a local one of
    ``jobs`` processes if None; ``jax_cache``: the workers' compilation cache;
    :mod:`drifteval.campaign.dask_backend`). ``run_timeout_s``: the wall-clock limit of one run
    (default: :func:`run_timeout`).

    Raises :class:`LaunchArgumentError` for arguments that do not fit
    (:func:`check_launch_arguments`),
    :class:`LockError` if another process uses the folder, :class:`CampaignError` if the
    spec or the code conflicts with the folder's and :class:`StoreError` if the folder cannot be
    read or written; in these cases nothing was run, and nothing stored was changed.
    """
    backend = check_launch_arguments(backend, scheduler, jax_cache, run_timeout_s)
    from itertools import islice

    from drifteval.campaign.spec import SpecError, check_code

    try:  # a spec parsed "installed" or read back from a folder has not imported its code yet
        check_code(campaign)
    except SpecError as err:
        raise CampaignError(str(err)) from None

    from drifteval.campaign.aggregate import write_expected, write_summary
    from drifteval.campaign.pool import defer_interrupts, discard_prestarted, prestart

    if backend != "dask" and (max_runs is None or max_runs > 1):
        prestart(jobs)  # the workers import while the folder is read and the spec expanded

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    resuming = folder is not None
    store = CampaignStore(folder if resuming else campaign_folder(campaign, results))
    created = _first_missing(store.folder)  # the folders this launch makes (None: none)
    notes: list[str] = []
    try:
        stale_note = store.acquire_lock()
    except StoreError:
        if created:
            _remove_if_empty(store.folder, created)
        raise
    ok = False
    try:
        campaign, manifest, prov, extend_note, prov_note = _reconcile(
            campaign, store, extend=extend, resuming=resuming,
            allow_code_change=allow_code_change, notes=notes)
        notes += [n for n in (stale_note, extend_note, prov_note) if n]
        for note in notes:
            log(note)
        bad_traces, n_quarantined = _tidy(store, log)
        runs = run_source(campaign)
        the_plan = plan(campaign, results, retry_failed=retry_failed, store=store, runs=runs)
        the_plan.rerun = bad_traces & the_plan.done
        _record_manifest(campaign, store, manifest, prov, the_plan.n_expected,
                         extended=bool(extend_note), new_code=bool(prov_note))
        write_expected(campaign, store, the_plan.expected)
        if campaign.points:  # a search's or an estimate's sets so far, for the readers
            store.write_points(list(campaign.points))
        n_todo = the_plan.n_todo if max_runs is None else min(max_runs, the_plan.n_todo)
        todo = the_plan.todo() if max_runs is None else islice(the_plan.todo(), max_runs)
        spec_hash = campaign.spec_hash()
        limit = run_timeout(campaign, run_timeout_s)

        def on_result(result, spec):
            store.write_result(result, spec, spec_hash=spec_hash, provenance=prov)

        log(_plan_line(campaign, the_plan, n_todo, store.folder))
        try:
            outcome, n_workers = _dispatch(todo, n_todo, jobs=jobs, backend=backend,
                                           scheduler=scheduler, jax_cache=jax_cache,
                                           on_result=on_result, progress=progress,
                                           run_timeout_s=limit, log=log)
        except BaseException:
            _compact(store, log)
            raise
        # A Ctrl-C from here on (a second one, pressed while the first one's stop ends) waits
        # for the compaction and the tables, then counts as an interruption: raised, it would
        # cut them short, or interrupt their DuckDB query with an error of its own.
        with defer_interrupts() as held:
            _compact(store, log)
            table = write_summary(campaign, store)
        ok = True
    finally:
        discard_prestarted()  # those no pool took (nothing to run, or an error before)
        store.release_lock()
        if not ok and created:
            _remove_if_empty(store.folder, created)
    return LaunchReport(folder=store.folder, n_expected=the_plan.n_expected,
                        n_done_before=len(the_plan.done), n_selected=n_todo,
                        n_ran=outcome.n_done, n_failed=outcome.n_failed,
                        interrupted=outcome.interrupted or held.requested,
                        elapsed_s=time.perf_counter() - t0,
                        notes=notes, table=table, n_workers=n_workers, run_timeout_s=limit,
                        n_quarantined=n_quarantined)


def _reconcile(campaign: Campaign, store: CampaignStore, *, extend: bool, resuming: bool,
               allow_code_change: bool, notes: list[str]):
    """The campaign against the folder's manifest (:func:`check_against_folder`,
    :func:`check_provenance`): ``(campaign, manifest, provenance, extend_note, prov_note)``,
    the campaign the folder's own where the same spec is stored under another name (a note
    added to ``notes``)."""
    manifest = store.read_manifest() if store.exists() else None
    prov = provenance.current()
    extend_note = check_against_folder(campaign, store, extend=extend, manifest=manifest,
                                       resuming=resuming)
    if manifest is not None and manifest["spec"] != campaign.to_dict() and not extend_note:
        # the same spec under another name (a renamed or copied folder): the folder's own
        campaign = load_folder_campaign(store.folder)
        notes.append(f"{store.folder} holds this spec as the campaign {campaign.name!r} "
                     f"(its manifest): its runs go on under that name")
    prov_note = (check_provenance(manifest, prov, folder=store.folder,
                                  allow_code_change=allow_code_change)
                 if manifest is not None else None)
    return campaign, manifest, prov, extend_note, prov_note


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


def _record_manifest(campaign: Campaign, store: CampaignStore, manifest: dict | None,
                     prov: dict, n_expected: int, *, extended: bool, new_code: bool) -> None:
    """Write a new folder's manifest, or record in the existing one an extension of the spec
    (its former spec in ``history``) or a change of code (``provenance_history``)."""
    if manifest is None:
        store.write_manifest(_manifest(campaign, n_expected, prov))
        return
    if not (extended or new_code):
        return
    if extended:
        manifest.setdefault("history", []).append({"spec_hash": manifest["spec_hash"],
                                                   "spec_text": manifest["spec_text"],
                                                   "replaced_at": _now()})
        manifest.update(spec_source=campaign.source, spec_text=campaign.text,
                        spec=campaign.to_dict(), spec_hash=campaign.spec_hash(),
                        n_runs=n_expected)
    if new_code:
        manifest.setdefault("provenance_history", []).append(
            {**provenance.of_manifest(manifest), "replaced_at": _now()})
        manifest.update(provenance=prov, mixed_provenance=True,
                        drifteval_version=prov["drifteval_version"],
                        git_commit=prov["git_commit"], source_hash=prov["source_hash"])
    manifest["updated_at"] = _now()
    store.write_manifest(manifest)


def _plan_line(campaign: Campaign, the_plan, n_todo: int, folder: Path) -> str:
    """``NAME: 600 runs, 100 done (3 failed, to retry), 500 to run -> FOLDER``."""
    failed = the_plan.failed
    again = [f"{len(failed)} failed, to retry"] if failed else []
    again += [f"{len(the_plan.rerun)} with a damaged trace"] if the_plan.rerun else []
    again_text = f" ({'; '.join(again)})" if again else ""
    return (f"{campaign.name}: {the_plan.n_expected} runs, {len(the_plan.done)} done"
            f"{again_text}, {n_todo} to run -> {folder}")


def _dispatch(todo, n_todo: int, *, jobs: int, backend: str, scheduler, jax_cache, on_result,
              progress, run_timeout_s: float, log: Callable[[str], None]):
    """Run ``todo`` on the pool (on a Dask cluster for backend ``dask``): ``(PoolOutcome,
    the number of workers)``."""
    from drifteval.campaign.pool import PoolOutcome, run_pool

    if not n_todo:
        return PoolOutcome(0, 0, False, 0.0), jobs
    if backend == "dask":
        from drifteval.campaign.dask_backend import dask_parallel

        with dask_parallel(scheduler, jobs=jobs, jax_cache=jax_cache, log=log) as n_workers:
            return run_pool(todo, jobs=n_workers, on_result=on_result, progress=progress,
                            total=n_todo, run_timeout_s=run_timeout_s), n_workers
    return run_pool(todo, jobs=jobs, on_result=on_result, progress=progress, total=n_todo,
                    run_timeout_s=run_timeout_s), jobs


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
