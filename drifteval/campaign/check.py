"""``drifteval check DIR``: read every file of a campaign folder and say what the next launch
would repair, changing nothing.

What it reads, and what each finding costs (the next ``drifteval resume DIR`` does the repair):

- the manifest (it must read, and its spec must parse: else nothing can resume the folder;
  the road of a ``knots_file`` is the manifest's, never the file's);
- every run file and part, in full (:meth:`CampaignStore.scan` with ``full``): a damaged one,
  or one that does not fit the campaign's columns, is set aside and its runs run again;
- every trace, in full: a damaged one, or one that is the trace of another run than its name
  says, is set aside and its run runs again (a run is deterministic, so its row and trace come
  back as they were); a trace set aside earlier whose run has not run again yet is listed too;
- temporary files of a killed writer (removed), a lock left by a dead process (taken over),
  run files of no run of the spec (left alone), runs not done yet (run; not a repair).

A finding is one line; :attr:`Check.repairs` counts those the next launch acts on, so a clean
folder is ``repairs == 0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pyarrow.parquet as pq

from drifteval.campaign.store import CampaignStore


@dataclass
class Check:
    """What :func:`check_folder` found: ``lines`` to print, ``repairs`` the next launch makes."""

    lines: list[str] = field(default_factory=list)
    repairs: int = 0

    def repair(self, line: str) -> None:
        self.lines.append(line)
        self.repairs += 1


def check_folder(store: CampaignStore) -> Check:
    """Read every file of ``store``'s folder (:class:`~drifteval.campaign.store.StoreError`
    for a manifest or a spec that does not read: nothing else can be checked then)."""
    from drifteval.campaign.aggregate import expected_runs
    from drifteval.campaign.folder import load_folder_campaign

    out = Check()
    campaign = load_folder_campaign(store.folder, check_controllers=False)
    tmp = [p for d in (store.folder, store.runs_dir, store.parts_dir, store.traces_dir,
                       store.tables_dir, store.quarantine_dir) if d.is_dir()
           for p in d.glob(".*.tmp")]
    if tmp:
        out.repair(f"{len(tmp)} temporary file(s) of an interrupted writer: would be removed")
    holder = store.lock_holder()
    if holder:
        out.lines.append(f"in use by pid {holder.get('pid')} on {holder.get('host')}: a launch "
                         f"is running, files may change while this reads them")
    elif store.lock_path.exists():
        out.lines.append("a lock file of a process that no longer runs: the next launch takes "
                         "it over")
    scan = store.scan(full=True)
    for path in scan.parts:  # scan reads a part's ids; read every column too
        try:
            pq.read_table(path, use_threads=False)
        except Exception as err:  # noqa: BLE001 - any reader error is a damaged part
            scan.damaged.append((path, " ".join(str(err).split())[:160]))
    for path, why in scan.damaged:
        out.repair(f"{path.relative_to(store.folder)}: {why}: would be set aside in quarantine/ "
                   f"and its runs run again")
    for path, why in store.damaged_traces(full=True):
        out.repair(f"{path.relative_to(store.folder)}: {why}: would be set aside in quarantine/ "
                   f"and its run run again")
    for run_id in sorted(store.traces_to_redo()):
        out.repair(f"run {run_id}: its trace was set aside: would run again")
    expected = expected_runs(campaign, store)
    ids = set(expected["run_id"].to_pylist())
    done = store.done_ids() - {p.stem for p, _ in scan.damaged}
    stray = done - ids
    if stray:
        out.lines.append(f"{len(stray)} run file(s) of no run of this spec: left as they are")
    left = len(ids - done)
    if left:
        out.lines.append(f"{left} of {len(ids)} runs not done yet (not damage): the next "
                         f"launch runs them")
    n_files = len(scan.parts) + len(scan.loose) + len(scan.damaged) + len(store.trace_files())
    head = (f"{campaign.name}: {n_files} file(s) read in full, "
            + (f"{out.repairs} thing(s) to repair (drifteval resume {store.folder} repairs "
               f"them)" if out.repairs else "nothing to repair"))
    out.lines.insert(0, head)
    return out

