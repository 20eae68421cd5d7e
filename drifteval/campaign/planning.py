"""What a launch would do: the expected runs of a campaign in its folder, those done, failed or
with a damaged trace (:class:`Plan`), and the dry run's lines (:func:`dry_run_lines`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from drifteval.campaign.errors import CampaignError
from drifteval.campaign.expand import RunSpec
from drifteval.campaign.folder import DEFAULT_RESULTS, campaign_folder, check_against_folder
from drifteval.campaign.spec import Campaign
from drifteval.campaign.store import CampaignStore, StoreError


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
