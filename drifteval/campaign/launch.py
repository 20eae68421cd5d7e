"""Launch or resume a campaign: spec -> runs -> pool -> store -> tables.

:func:`launch` takes the folder's lock, checks the spec against the folder's manifest, runs what
is missing (and, with ``retry_failed``, what did not end ``ok``), writes each result as it
arrives, and rebuilds ``tables/summary.*`` at the end, also after an interruption.

Resume is the same call with the same spec: finished runs are skipped. A changed spec is refused
with the list of differences, unless ``extend`` and the change only adds runs: more ice sets, more
speeds, more controllers (with options for the new controllers only).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import drifteval
from drifteval.campaign.expand import RunSpec, expand
from drifteval.campaign.spec import Campaign, parse_campaign
from drifteval.campaign.store import CampaignStore, LockError, git_commit, source_hash

DEFAULT_RESULTS = Path("results")
BACKENDS = ("loky", "dask")


class CampaignError(RuntimeError):
    """The campaign cannot go ahead (spec changed, folder not a campaign); nothing was run."""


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


def campaign_folder(campaign: Campaign, results: str | Path = DEFAULT_RESULTS) -> Path:
    return Path(results) / campaign.name


def load_folder_campaign(folder: str | Path) -> Campaign:
    """The campaign a results folder was run with (its manifest's spec)."""
    store = CampaignStore(folder)
    if not store.exists():
        raise CampaignError(f"{folder} is not a campaign folder (no manifest.json)")
    manifest = store.read_manifest()
    return parse_campaign(manifest["spec_text"], source=f"{store.manifest_path} (spec_text)")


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


def _manifest(campaign: Campaign, n_runs: int, commit: str | None,
              sources: str | None) -> dict[str, Any]:  # fmt: skip
    return {
        "format": 1,
        "campaign": campaign.name,
        "spec_source": campaign.source,
        "spec_text": campaign.text,
        "spec": campaign.to_dict(),
        "spec_hash": campaign.spec_hash(),
        "n_runs": n_runs,
        "drifteval_version": drifteval.__version__,
        "git_commit": commit,
        "source_hash": sources,
        "created_at": _now(),
        "updated_at": _now(),
        "history": [],
    }


def check_against_folder(campaign: Campaign, store: CampaignStore, *, extend: bool) -> str | None:
    """Raise :class:`CampaignError` if the folder holds another spec that ``extend`` does not
    allow; a note if the spec will be extended."""
    if not store.exists():
        return None
    manifest = store.read_manifest()
    old, new = manifest["spec"], campaign.to_dict()
    if old == new:
        return None
    diffs = spec_diff(old, new)
    problems = _extension_problems(old, new)
    where = f"{store.folder} was started with a different spec"
    if not extend:
        hint = ("; it only adds runs: rerun with --extend to add them" if not problems else
                "; use another [campaign].name (or another --results folder) for a new campaign")
        raise CampaignError(f"{where}: {'; '.join(diffs)}{hint}")
    if problems:
        raise CampaignError(f"{where}, and --extend only allows added ice sets, speeds or "
                            f"controllers: {'; '.join(problems)}")  # fmt: skip
    return f"extending {store.folder}: {'; '.join(diffs)}"


def plan(campaign: Campaign, results: str | Path = DEFAULT_RESULTS, *,
         retry_failed: bool = False) -> tuple[list[RunSpec], set[str], set[str]]:  # fmt: skip
    """(all runs, ids done, ids failed) for ``campaign`` in its folder under ``results``."""
    runs = expand(campaign)
    store = CampaignStore(campaign_folder(campaign, results))
    done = store.done_ids() & {r.run_id for r in runs}
    failed: set[str] = set()
    if retry_failed and done:
        rows = store.read_rows(done).select(["run_id", "status"]).to_pylist()
        failed = {r["run_id"] for r in rows if r["status"] != "ok"}
    return runs, done, failed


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
    backend: str = "loky",
    scheduler: str | None = None,
    jax_cache: str | Path | None = None,
) -> LaunchReport:
    """Run the campaign's missing runs into ``results/<name>/``.

    ``backend``: ``loky`` (``jobs`` worker processes on this machine) or ``dask`` (the Dask
    cluster at ``scheduler``, or a local one of ``jobs`` processes if None; ``jax_cache``: the
    workers' compilation cache; :mod:`drifteval.campaign.dask_backend`).

    Raises :class:`LockError` if another process uses the folder and :class:`CampaignError` if
    the spec conflicts with the folder's; in both cases nothing was run or written.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)} (got {backend!r})")
    from drifteval.campaign.aggregate import write_summary
    from drifteval.campaign.pool import run_pool

    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    store = CampaignStore(campaign_folder(campaign, results))
    notes: list[str] = []
    stale_note = store.acquire_lock()
    try:
        extend_note = check_against_folder(campaign, store, extend=extend)
        notes += [n for n in (stale_note, extend_note) if n]
        for note in notes:
            log(note)
        n_tmp = store.clean_tmp()
        if n_tmp:
            log(f"removed {n_tmp} temporary file(s) left by an interrupted writer")
        commit, sources = git_commit(), source_hash()
        runs, done, failed = plan(campaign, results, retry_failed=retry_failed)
        if not store.exists():
            store.write_manifest(_manifest(campaign, len(runs), commit, sources))
        elif extend_note:
            manifest = store.read_manifest()
            manifest["history"].append({"spec_hash": manifest["spec_hash"],
                                        "spec_text": manifest["spec_text"],
                                        "replaced_at": _now()})  # fmt: skip
            manifest.update(spec_source=campaign.source, spec_text=campaign.text,
                            spec=campaign.to_dict(), spec_hash=campaign.spec_hash(),
                            n_runs=len(runs), updated_at=_now())  # fmt: skip
            store.write_manifest(manifest)
        todo = [r for r in runs if r.run_id not in done or r.run_id in failed]
        if max_runs is not None:
            todo = todo[:max_runs]
        spec_hash = campaign.spec_hash()
        by_id = {r.run_id: r for r in runs}

        def on_result(result):
            store.write_result(result, by_id[result.run_id], spec_hash=spec_hash,
                               git_commit=commit, source_hash=sources)  # fmt: skip

        log(f"{campaign.name}: {len(runs)} runs, {len(done)} done"
            f"{f' ({len(failed)} failed, to retry)' if failed else ''}, {len(todo)} to run "
            f"-> {store.folder}")  # fmt: skip
        n_workers = jobs
        if todo and backend == "dask":
            from drifteval.campaign.dask_backend import dask_parallel

            with dask_parallel(scheduler, jobs=jobs, jax_cache=jax_cache, log=log) as n_workers:
                outcome = run_pool(todo, jobs=n_workers, on_result=on_result, progress=progress)
        elif todo:
            outcome = run_pool(todo, jobs=jobs, on_result=on_result, progress=progress)
        else:
            from drifteval.campaign.pool import PoolOutcome

            outcome = PoolOutcome(0, 0, False, 0.0)
        table = write_summary(campaign, store)
    finally:
        store.release_lock()
    return LaunchReport(folder=store.folder, n_expected=len(runs), n_done_before=len(done),
                        n_selected=len(todo), n_ran=outcome.n_done, n_failed=outcome.n_failed,
                        interrupted=outcome.interrupted, elapsed_s=time.perf_counter() - t0,
                        notes=notes, table=table, n_workers=n_workers)  # fmt: skip
