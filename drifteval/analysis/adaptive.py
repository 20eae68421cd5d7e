"""Campaigns whose sets are decided as they run: a falsification (``[search]``) and a
rare-event estimate (``[estimate]``), each a sequence of rounds of ordinary seeded runs.

A campaign with either section has no drawn sets of its own. Its runs come in **chains**, one
per speed and [loop] grid point; each chain decides its next points from the rows of its earlier
ones, and every point becomes a set of the campaign (``Campaign.points``: its values, which
arms run it, at which speed and grid point, and an estimate's sample columns), run by the
ordinary launch (:func:`drifteval.campaign.launch.launch`) into the ordinary folder. A round
gives each unfinished chain its next stage; a launch runs the round's missing runs; the rows
they stored decide the next round. Everything a round decides is a function of the spec and the
stored rows, so a stopped campaign resumes to the same points and rows, bit for bit: its
launches find the runs already stored and run the first round that misses some.

- **Estimate** (:mod:`drifteval.analysis.rare_plan`): the chain is a plan of stages, each
  ``runs_per_stage`` draws of the spec's random parameters; exploring stages are run by the
  driving arm alone, estimation stages by every arm of ``arms`` on the same draws.
- **Search**: an optuna sampler (CMA-ES, TPE, Sobol, random) seeded by ``[search] seed``
  asks ``batch`` points a round within each parameter's support and is told the runs' failure margins; ``runs`` points in all.

A run the harness lost (no metrics: ``worker_died``, ``timeout``, ``void``, an ``error`` before
the run started) has no margin: the round cannot be decided, and the campaign stops with an
error that names the runs (a resume with ``--retry-failed`` runs them again). A run the
controller ended (``solver_failed``) is judged on its metrics like any other.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np

from drifteval.analysis.proposals import Nominal
from drifteval.analysis.rare_events import Estimate
from drifteval.analysis.rare_plan import (NextStage, RareEventConfig, RareEventResult,
                                          StageRecord, final_estimate, plan_next)
from drifteval.campaign.expand import grid_labels, iter_run_keys
from drifteval.campaign.spec import Campaign, Choice
from drifteval.campaign.store import CampaignStore
from drifteval.sim.metrics import EVENTS, failure_margin

SEARCH_METHODS = ("cmaes", "tpe", "sobol", "random")
NORMAL_SEARCH_SDS = 4.0  # an unclipped normal is searched within mean +- 4 sd
# the columns a round's rows are read with: every margin, and the status to name lost runs
_MARGIN_COLUMNS = ["run_id", "arm", "status", "max_abs_beta_deg",
                   *(column for column, _ in EVENTS.values())]


class AdaptiveError(ValueError):
    """A search or an estimate that cannot go on (a lost run, a spec it cannot serve)."""


class Chain(NamedTuple):
    """One speed and [loop] grid point: the runs of one search or one estimate."""

    index: int
    v_ref_mps: float
    grid_point: str

    @property
    def label(self) -> str:
        return f"v_ref_mps={self.v_ref_mps:g}" + (f", {self.grid_point}" if self.grid_point else "")


def chains_of(campaign: Campaign) -> list[Chain]:
    """The chains of ``campaign``, speed by speed, grid point by grid point. A [vehicle] or
    [other] grid axis would pool several cars in one chain's margins: refused."""
    pooled = [f"[{name}]" for name, section in (("vehicle", campaign.vehicle),
                                                  ("other", campaign.other))
              if any(isinstance(v, tuple) for _, v in section)]
    if pooled:
        raise AdaptiveError(f"{campaign.source}: a search or an estimate runs one car and one "
                            f"oncoming car per speed: {' and '.join(pooled)} has a grid axis "
                            "(a list); make one campaign per grid point")
    labels = grid_labels(campaign)
    return [Chain(k, float(v), label) for k, (v, label) in
            enumerate((v, label) for v in campaign.v_ref_mps for label in labels)]


def nominal_of(campaign: Campaign) -> Nominal:
    """The spec's nominal density p over its random parameters, in their order."""
    return Nominal.from_fields(campaign.random_parameters())


def chain_seed(seed: int, chain: Chain) -> int:
    """A chain's own seed, from the section's seed and the chain's speed and grid point (not its
    position: adding a speed leaves the other chains' draws alone)."""
    key = [int(seed) % 2**63, zlib.crc32(chain.label.encode())]
    return int(np.random.SeedSequence(key).generate_state(1, np.uint32)[0])  # optuna's range


def events_of(campaign: Campaign) -> tuple[str, ...]:
    return tuple(campaign.failure.events)


# -- one round's bookkeeping ----------------------------------------------------------------------


@dataclass
class _Round:
    """The points a round adds, by chain, and the sets they take (positions in the points)."""

    first: int  # the set index of the round's first point
    by_chain: dict[int, range] = field(default_factory=dict)

    def add(self, points: list[dict[str, Any]], chain: int, new: list[dict[str, Any]]) -> None:
        """Append a chain's ``new`` points to ``points``, this round's sets of that chain."""
        self.by_chain[chain] = range(len(points), len(points) + len(new))
        points += new


class _Rows:
    """A round's rows, by set and arm: the failure margin of each."""

    def __init__(self, campaign: Campaign, store: CampaignStore, sets: range) -> None:
        keys = [k for k in iter_run_keys(campaign) if k.ice_set in sets]
        self.ids = {(k.ice_set, k.arm): k.run_id for k in keys}
        self.rows = {}
        if store.exists() and keys:  # a new folder holds no rows yet
            table = store.read_rows([k.run_id for k in keys], columns=_MARGIN_COLUMNS)
            self.rows = {r["run_id"]: r for r in table.to_pylist()}
        self.events = events_of(campaign)

    def missing(self) -> list[str]:
        return sorted(rid for rid in self.ids.values() if rid not in self.rows)

    def margins(self, sets: range, arm: str) -> np.ndarray:
        """The failure margins of ``arm``'s runs of ``sets``; :class:`AdaptiveError` naming the
        runs that have none."""
        rows = [self.rows[self.ids[(i, arm)]] for i in sets]
        out = np.array([failure_margin(r, self.events) for r in rows], dtype=float)
        lost = [f"{r['run_id']} ({r['status']})" for r, g in zip(rows, out) if not math.isfinite(g)]
        if lost:
            raise AdaptiveError(
                f"{len(lost)} run(s) of arm {arm!r} have no failure margin, so the next points "
                f"cannot be decided: {', '.join(lost[:5])}{' ...' if len(lost) > 5 else ''}; "
                "rerun them with: drifteval resume FOLDER --retry-failed")
        return out


def _round_rows(campaign: Campaign, store: CampaignStore, points: list[dict[str, Any]],
                first: int, run: Callable[[Campaign], bool] | None) -> _Rows | None:
    """The rows of the round whose points are ``points[first:]``: stored already, or run now by
    ``run`` (a launch of the campaign with every point so far); None if some are missing still
    (no ``run``, or the launch stopped: interrupted, or ``--max-runs``)."""
    with_points = campaign.with_points(tuple(points))
    sets = range(first, len(points))
    rows = _Rows(with_points, store, sets)
    if rows.missing():
        if run is None or not run(with_points):
            return None
        rows = _Rows(with_points, store, sets)
    return None if rows.missing() else rows


# -- estimates ------------------------------------------------------------------------------------


class ChainEstimate(NamedTuple):
    chain: Chain
    config: RareEventConfig
    result: RareEventResult | None  # None: not one stage has run
    history: list[StageRecord]  # the stages run, as the rows gave them back


def estimate_config(campaign: Campaign, chain: Chain, nominal: Nominal) -> RareEventConfig:
    est = campaign.estimate
    return RareEventConfig(nominal, arms=tuple(est.arms), method=est.method,
                           seed=chain_seed(est.seed, chain), runs_per_stage=est.runs_per_stage,
                           elite_fraction=est.elite_fraction,
                           target_rel_halfwidth=est.target_rel_halfwidth, max_runs=est.max_runs)


def _estimate_points(nxt: NextStage, nominal: Nominal, chain: Chain,
                     arms: tuple[str, ...]) -> list[dict[str, Any]]:
    """The points of one planned stage: each draw's values, scope and sample columns."""
    X = nxt.draws
    log_p, log_q = nominal.log_p(X), nxt.proposal.log_q(X)
    runs_by = list(arms) if nxt.action == "estimate" else [arms[0]]
    return [{"values": {k: _value(v) for k, v in values.items()}, "v_ref_mps": chain.v_ref_mps,
             "grid_point": chain.grid_point, "arms": runs_by, "stage": int(nxt.stage),
             "log_p": float(lp), "log_q": float(lq)}
            for values, lp, lq in zip(nominal.parameters(X), log_p, log_q)]


def advance_estimate(campaign: Campaign, store: CampaignStore,
                     run: Callable[[Campaign], bool] | None = None,
                     log: Callable[[str], None] = lambda text: None) -> list[ChainEstimate]:
    """Decide the estimate's rounds from the stored rows, and with ``run`` (a launch of the
    campaign with the points so far; False if it stopped before its runs were done) run each
    round's missing runs; without it, stop at the first round that misses runs (what
    ``drifteval estimate`` reports). Returns each chain's estimate so far."""
    nominal = nominal_of(campaign)
    chains = chains_of(campaign)
    configs = {c.index: estimate_config(campaign, c, nominal) for c in chains}
    history: dict[int, list[StageRecord]] = {c.index: [] for c in chains}
    points: list[dict[str, Any]] = []
    while True:
        planned = {c.index: plan_next(configs[c.index], history[c.index]) for c in chains}
        todo = [c for c in chains if planned[c.index].action != "done"]
        if not todo:
            break
        rnd = _Round(first=len(points))
        for c in todo:
            rnd.add(points, c.index,
                    _estimate_points(planned[c.index], nominal, c, configs[c.index].arms))
        rows = _round_rows(campaign, store, points, rnd.first, run)
        if rows is None:
            points = points[: rnd.first]
            break
        for c in todo:
            nxt, sets_c = planned[c.index], rnd.by_chain[c.index]
            arms = configs[c.index].arms
            margins = rows.margins(sets_c, arms[0])
            failed = ({arm: rows.margins(sets_c, arm) < 0.0 for arm in arms[1:]}
                      if nxt.action == "estimate" else {})
            history[c.index].append(nxt.record(margins, failed))
            log(_stage_line(c, nxt, margins, configs[c.index], history[c.index]))
    return [ChainEstimate(c, configs[c.index],
                          final_estimate(configs[c.index], history[c.index])
                          if history[c.index] else None, history[c.index]) for c in chains]


def _stage_line(chain: Chain, nxt: NextStage, margins: np.ndarray, config: RareEventConfig,
                history: list[StageRecord]) -> str:
    """Progress: the chain's stage, its level (exploring) or its estimate so far."""
    head = f"{chain.label}: stage {nxt.stage} ({nxt.action}, {len(margins)} draws)"
    if nxt.action == "explore":
        level = max(float(np.quantile(margins, config.elite_fraction)), 0.0)
        return f"{head}: level {level:.3g}, {int((margins < 0).sum())} failures"
    est = final_estimate(config, history).arms[config.driving_arm]
    return (f"{head}: P = {est.p:.3g} [{est.ci_low:.3g}, {est.ci_high:.3g}], "
            f"ESS {est.ess:.0f}, {est.failures} failures")


def estimate_rows(campaign: Campaign, estimates: list[ChainEstimate]) -> list[dict[str, Any]]:
    """One record per chain and arm (``drifteval estimate``'s lines, its JSON and the report's
    table): the estimate with its interval and diagnostics, and for each arm after the first
    its difference from the driving arm (``diff_*``) with the ratio (``ratio_*``)."""
    event = " or ".join(events_of(campaign))
    out = []
    for ce in estimates:
        chain, config, result = ce.chain, ce.config, ce.result
        base = {"v_ref_mps": chain.v_ref_mps, "grid_point": chain.grid_point, "event": event,
                "method": config.method}
        if result is None:
            for arm in config.arms:
                out.append({**base, "arm": arm, "status": "not started", "p": math.nan,
                            "ci_low": math.nan, "ci_high": math.nan, "runs": 0, "ess": math.nan})
            continue
        for arm in config.arms:
            est: Estimate = result.arms[arm]
            rec = {**base, "arm": arm, "status": result.status, **_estimate_fields(est)}
            if arm != config.driving_arm:
                diff = result.differences.get((arm, config.driving_arm))
                if diff is not None:
                    rec.update(diff_vs=config.driving_arm, diff=diff.difference,
                               diff_ci_low=diff.ci_low, diff_ci_high=diff.ci_high,
                               ratio=diff.ratio, ratio_ci_low=diff.ratio_ci_low,
                               ratio_ci_high=diff.ratio_ci_high)
                test = result.mcnemar.get((config.driving_arm, arm))
                if test is not None:
                    rec.update(mcnemar_b=test.b, mcnemar_c=test.c, mcnemar_p=test.p_value)
            rec.update(exploration_runs=result.exploration_runs,
                       estimation_runs=result.estimation_runs,
                       levels=list(result.levels))
            out.append(rec)
    return out


def _estimate_fields(est: Estimate) -> dict[str, Any]:
    return {"p": est.p, "ci_low": est.ci_low, "ci_high": est.ci_high, "runs": est.runs,
            "failures": est.failures, "ess": est.ess, "max_weight_share": est.max_weight_share,
            "cv": est.cv, "rel_halfwidth": est.rel_halfwidth, "plain_mc_runs": est.plain_mc_runs,
            "interval": est.interval, "warnings": list(est.warnings)}


# -- an estimate stage by stage (its figure) ------------------------------------------------------


class StageResult(NamedTuple):
    """A completed stage with the estimate after it: ``record`` (its kind, its draws, the
    driving arm's margins), ``runs`` the draws spent up to and including it, ``result``
    :func:`final_estimate` of the stages up to it (its ``levels[k]`` is exploring stage k's)."""

    record: StageRecord
    runs: int
    result: RareEventResult


class ChainStages(NamedTuple):
    chain: Chain
    config: RareEventConfig
    stages: list[StageResult]


def stage_results(config: RareEventConfig, history: list[StageRecord]) -> list[StageResult]:
    """Each stage of ``history`` with :func:`final_estimate` over the stages up to it. Pure."""
    n = config.runs_per_stage
    return [StageResult(record, (k + 1) * n, final_estimate(config, history[: k + 1]))
            for k, record in enumerate(history)]


def chain_stages(campaign: Campaign, store: CampaignStore) -> list[ChainStages]:
    """Each chain's stages as :func:`advance_estimate` replays them from the stored rows, up to
    the first stage whose runs are not all stored, each with the estimate after it. Reads the
    store only."""
    return [ChainStages(ce.chain, ce.config, stage_results(ce.config, ce.history))
            for ce in advance_estimate(campaign, store)]


# -- search ---------------------------------------------------------------------------------------


def search_space(campaign: Campaign) -> dict[str, tuple[float, float] | tuple[str, ...]]:
    """Each random parameter's search interval: its support (a normal without a clip: mean +-
    :data:`NORMAL_SEARCH_SDS` sd, clipped where it is clipped); a drawn side's choices."""
    space: dict[str, tuple] = {}
    for name, dist in campaign.random_parameters():
        if isinstance(dist, Choice):
            space[name] = tuple(dist.values)
            continue
        if hasattr(dist, "sd"):
            lo = max(dist.low, dist.mean - NORMAL_SEARCH_SDS * dist.sd)
            hi = min(dist.high, dist.mean + NORMAL_SEARCH_SDS * dist.sd)
        else:
            lo, hi = dist.low, dist.high
        space[name] = (float(lo), float(hi))
    return space


def _value(x: Any) -> float | str:
    """A point's value as stored: a side as its name, any other as a float."""
    return x if isinstance(x, str) else float(x)


def _sampler(method: str, seed: int):
    import optuna

    if method == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if method == "sobol":
        return optuna.samplers.QMCSampler(qmc_type="sobol", scramble=True, seed=seed)
    if method == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.CmaEsSampler(seed=seed)  # the package cmaes, a dependency


class ChainSearch(NamedTuple):
    chain: Chain
    points: list[dict[str, Any]]  # the chain's points, in the order asked
    margins: list[float]  # their failure margins (the search arm's), as told


def advance_search(campaign: Campaign, store: CampaignStore,
                   run: Callable[[Campaign], bool] | None = None,
                   log: Callable[[str], None] = lambda text: None) -> list[ChainSearch]:
    """The search's rounds (:func:`advance_estimate`'s contract): each chain's sampler asks
    ``batch`` points a round, the search arm runs them, the sampler is told their margins."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    spec = campaign.search
    chains = chains_of(campaign)
    space = search_space(campaign)
    dists = {name: optuna.distributions.CategoricalDistribution(list(bounds))
             if isinstance(bounds[0], str) else optuna.distributions.FloatDistribution(*bounds)
             for name, bounds in space.items()}
    studies = {c.index: optuna.create_study(
        direction="minimize", sampler=_sampler(spec.method, chain_seed(spec.seed, c)))
        for c in chains}
    told: dict[int, ChainSearch] = {c.index: ChainSearch(c, [], []) for c in chains}
    points: list[dict[str, Any]] = []
    while True:
        todo = [c for c in chains if len(told[c.index].points) < spec.runs]
        if not todo:
            break
        rnd, trials = _Round(first=len(points)), {}
        for c in todo:
            n = min(spec.batch, spec.runs - len(told[c.index].points))
            trials[c.index] = [studies[c.index].ask(dists) for _ in range(n)]
            rnd.add(points, c.index, [
                {"values": {k: _value(t.params[k]) for k in space}, "v_ref_mps": c.v_ref_mps,
                 "grid_point": c.grid_point, "arms": [spec.arm]} for t in trials[c.index]])
        rows = _round_rows(campaign, store, points, rnd.first, run)
        if rows is None:
            points = points[: rnd.first]
            break
        for c in todo:
            margins = rows.margins(rnd.by_chain[c.index], spec.arm)
            for trial, g in zip(trials[c.index], margins):
                studies[c.index].tell(trial, float(g))
            told[c.index].points.extend(points[i] for i in rnd.by_chain[c.index])
            told[c.index].margins.extend(float(g) for g in margins)
            best = min(told[c.index].margins)
            log(f"{c.label}: {len(told[c.index].points)} of {spec.runs} points, lowest margin "
                f"{best:.3g}, {sum(g < 0 for g in told[c.index].margins)} failures")
    return list(told.values())


# -- running ------------------------------------------------------------------------------------


def advance(campaign: Campaign, store: CampaignStore,
            run: Callable[[Campaign], bool] | None = None,
            log: Callable[[str], None] = lambda text: None):
    """:func:`advance_estimate` or :func:`advance_search`, as the spec says."""
    if campaign.estimate is not None:
        return advance_estimate(campaign, store, run, log)
    if campaign.search is not None:
        return advance_search(campaign, store, run, log)
    raise AdaptiveError(f"{campaign.source}: has neither [search] nor [estimate]")
