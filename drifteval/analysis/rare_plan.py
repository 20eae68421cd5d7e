"""The frozen-proposal estimate as the campaign layer drives it: a resumable plan of stages
(:func:`plan_next`: explore with the cross-entropy method until a level reaches 0, then
estimate from the frozen proposal, every arm on the same draws) and its result
(:func:`final_estimate`); the estimators themselves are :mod:`drifteval.analysis.rare_events`'.
Everything is a pure function of the configuration and the stages told so far, so a resume
that reads the stored rows back continues with the same stages."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from drifteval.analysis.proposals import Nominal, Proposal
from drifteval.analysis.rare_events import (CONFIDENCE, METHODS, Estimate, MarginFn, McNemar,
                                            PairedDifference, Stage, ce_step,
                                            check_ce_arguments, estimate, finite_margins,
                                            mcnemar_exact, paired_difference, plain_mc_estimate,
                                            stage_rng, weighted_estimate)

DEFENSIVE_SHARE = 0.1  # of p in the frozen proposal: every weight <= 10 (Hesterberg 1995)


@dataclass(frozen=True)
class RareEventConfig:
    """What the campaign layer estimates, and how (:func:`plan_next`); refused on construction
    when out of range (ValueError naming the argument).

    ``nominal``: p; ``arms``: the arms' names, the first (``driving_arm``) the one whose margins
    steer the exploration and the stopping rule; ``method``: ``"ce"`` (explore, then estimate
    from the frozen proposal) or ``"mc"`` (estimate from p from the first stage on);
    ``runs_per_stage``: draws per stage, exploring or estimating; ``elite_fraction``,
    ``smoothing``: :func:`ce_step`'s; ``defensive_share``: the share of p mixed into the frozen
    proposal; ``target_rel_halfwidth``: stop estimating once the driving arm's interval is that
    narrow with no warning; ``max_runs``: the draws of every stage, exploring and estimating (an
    estimation draw is run by every arm, and counted once); ``seed``: stage t draws from
    :func:`stage_rng` (seed, t)."""

    nominal: Nominal
    arms: tuple[str, ...] = ("arm",)
    method: str = "ce"
    seed: int = 0
    runs_per_stage: int = 1000
    elite_fraction: float = 0.1
    smoothing: float = 0.7
    defensive_share: float = DEFENSIVE_SHARE
    target_rel_halfwidth: float = 0.2
    max_runs: int = 100_000
    confidence: float = CONFIDENCE

    def __post_init__(self) -> None:
        check_ce_arguments(self.runs_per_stage, self.elite_fraction, self.max_runs,
                           self.smoothing)
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {self.method!r}")
        if not self.arms or len(set(self.arms)) != len(self.arms):
            raise ValueError(f"arms must be distinct names, at least one: {self.arms!r}")
        if not 0.0 <= self.defensive_share < 1.0:
            raise ValueError(f"defensive_share must be in [0, 1), not {self.defensive_share}")
        if not self.target_rel_halfwidth > 0.0:
            raise ValueError(f"target_rel_halfwidth must be > 0, not {self.target_rel_halfwidth}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), not {self.confidence}")

    @property
    def driving_arm(self) -> str:
        return self.arms[0]


class StageRecord(NamedTuple):
    """A completed stage as the store gives it back: ``kind`` ``"explore"`` or
    ``"estimate"``, ``stage`` its index t, ``proposal`` the JSON of the proposal its draws came
    from (:meth:`Proposal.to_json`), ``draws: (n, d)``, ``margins: (n,)`` the driving arm's,
    ``failed`` the other arms' failure indicators ``{arm: (n,) bool}`` (estimation stages; empty
    when exploring). The driving arm's failures are ``margins < 0``."""

    kind: str
    stage: int
    proposal: Mapping[str, Any]
    draws: np.ndarray
    margins: np.ndarray
    failed: Mapping[str, np.ndarray]


class NextStage(NamedTuple):
    """:func:`plan_next`'s answer: ``action`` ``"explore"`` (the driving arm runs ``draws``),
    ``"estimate"`` (every arm runs them) or ``"done"``; ``stage`` the index t, ``proposal`` and
    ``draws: (n, d)`` (None when done); ``reason`` when done: ``"converged"``, ``"max_runs"``
    (the budget ended the estimation) or ``"max_runs_exploring"`` (it ended the exploration:
    no failure region found)."""

    action: str
    stage: int
    proposal: Proposal | None = None
    draws: np.ndarray | None = None
    reason: str = ""

    def record(self, margins: np.ndarray,
               failed: Mapping[str, np.ndarray] | None = None) -> StageRecord:
        """This stage, run: the driving arm's ``margins`` and the other arms' ``failed``."""
        return StageRecord(self.action, self.stage, self.proposal.to_json(), self.draws,
                           np.asarray(margins, dtype=float),
                           {arm: np.asarray(f, dtype=bool) for arm, f in (failed or {}).items()})


class PlanState(NamedTuple):
    """The history replayed: the next stage's proposal (q_t exploring, q* once ``frozen``), the
    exploration's levels, and how many stages explored."""

    proposal: Proposal
    frozen: bool
    levels: tuple[float, ...]
    explored: int


class RareEventResult(NamedTuple):
    """:func:`final_estimate`'s answer: each arm's :class:`Estimate` (``runs``: the draws that
    arm ran); the :class:`PairedDifference` (a - b, with the ratio a / b) of every ordered pair
    of arms; the exact McNemar test of each pair (``"mc"`` only: on weighted draws it
    would test the proposal's chances, not p's); ``status``, :func:`plan_next`'s reason, or
    ``"running"``; the exploration's ``levels``; ``proposal``, the JSON of q* (None while
    exploring); the runs spent exploring and estimating."""

    arms: dict[str, Estimate]
    differences: dict[tuple[str, str], PairedDifference]
    mcnemar: dict[tuple[str, str], McNemar]
    status: str
    levels: tuple[float, ...]
    proposal: dict[str, Any] | None
    exploration_runs: int
    estimation_runs: int


def stored_history(history: Sequence[StageRecord]) -> list[StageRecord]:
    """``history`` with arrays where a store may give lists: ``draws`` and ``margins`` as
    floats, ``failed`` as booleans."""
    return [StageRecord(r.kind, int(r.stage), r.proposal, np.asarray(r.draws, dtype=float),
                        np.asarray(r.margins, dtype=float),
                        {arm: np.asarray(f, dtype=bool) for arm, f in r.failed.items()})
            for r in history]


def replay(config: RareEventConfig, history: Sequence[StageRecord]) -> PlanState:
    """Run the stage machine over ``history`` again, checking each stage against what the
    plan would have asked (index, kind, proposal, the draws of :func:`stage_rng`; ValueError
    otherwise). Exploring, each stage's :func:`ce_step` gives q_{t+1}; the first level at 0
    freezes q* = (its refit on that stage's failures) with the defensive share mixed in."""
    proposal, frozen, levels = config.nominal.proposal(), config.method == "mc", []
    for t, record in enumerate(history):
        check_record(config, record, t, "estimate" if frozen else "explore", proposal)
        if not frozen:
            step = ce_step(proposal, record.draws, record.margins, config.elite_fraction,
                           config.smoothing)
            levels.append(step.level)
            frozen = step.level == 0.0
            proposal = (step.proposal.with_defensive(config.defensive_share) if frozen
                        else step.proposal)
    return PlanState(proposal, frozen, tuple(levels), len(levels))


def check_record(config: RareEventConfig, record: StageRecord, t: int, kind: str,
                 proposal: Proposal) -> None:
    """Refuse a stored stage that is not the one the plan asked for (ValueError)."""
    n = config.runs_per_stage
    where = f"history stage {t}"
    if record.stage != t or record.kind != kind:
        raise ValueError(f"{where}: is {record.kind!r} stage {record.stage}, the plan asked for "
                         f"{kind!r} stage {t}")
    if config.nominal.proposal_from_json(record.proposal) != proposal:
        raise ValueError(f"{where}: its proposal is not the one the plan derives from the "
                         "stages before it (another seed or configuration?)")
    if not np.array_equal(record.draws, proposal.sample(stage_rng(config.seed, t), n)):
        raise ValueError(f"{where}: its draws are not its proposal's from stage_rng(seed, {t})")
    finite_margins(record.margins)
    if np.shape(record.margins) != (n,):
        raise ValueError(f"{where}: {np.shape(record.margins)} margins for {n} draws")
    others = set(config.arms[1:]) if kind == "estimate" else set()
    if set(record.failed) != others:
        raise ValueError(f"{where}: failure indicators for {sorted(record.failed)}, "
                         f"not {sorted(others)}")
    if any(np.shape(f) != (n,) for f in record.failed.values()):
        raise ValueError(f"{where}: a failure indicator does not have {n} entries")


def plan_next(config: RareEventConfig, history: Sequence[StageRecord]) -> NextStage:
    """What to run after ``history``, the completed stages in order. Pure: a function of
    (config, history) alone, so a resume that re-reads the stored stages continues exactly as
    the uninterrupted run would have.

    Exploring (``"ce"``): stage t draws from q_t (q_0 = p) and only the driving arm runs it;
    its level max(elite quantile of the margins, 0) reaching 0 freezes q* (:func:`replay`).
    Estimating: every stage draws from the same q* (p for ``"mc"``) and every arm runs it,
    until the driving arm's estimate over the estimation stages (:func:`final_estimate`) has a
    relative half-width <= the target and no warning (``"converged"``). Either phase ends
    when the next stage would pass ``max_runs``. Raises ValueError if ``history`` is not the
    stages this plan asked for (:func:`check_record`); holds no state, safe from any thread."""
    history = stored_history(history)
    return decide(config, history, replay(config, history))


def decide(config: RareEventConfig, history: Sequence[StageRecord],
           state: PlanState) -> NextStage:
    """:func:`plan_next` on a replayed history."""
    t, n = len(history), config.runs_per_stage
    estimating = history[state.explored:]
    if estimating:
        weights = estimation_weights(config, estimating, state.proposal)
        margins = np.concatenate([r.margins for r in estimating])
        driving = frozen_arm_estimate(config, weights, margins < 0, t * n, margins)
        if driving.rel_halfwidth <= config.target_rel_halfwidth and not driving.warnings:
            return NextStage("done", t, reason="converged")
    if (t + 1) * n > config.max_runs:
        return NextStage("done", t, reason="max_runs" if state.frozen else "max_runs_exploring")
    return NextStage("estimate" if state.frozen else "explore", t, state.proposal,
                     state.proposal.sample(stage_rng(config.seed, t), n))


def estimation_weights(config: RareEventConfig, records: Sequence[StageRecord],
                       proposal: Proposal) -> np.ndarray:
    """p/q* of every estimation draw, ``(N,)``, in stage order (ones for ``"mc"``)."""
    X = np.concatenate([r.draws for r in records])
    if config.method == "mc":
        return np.ones(len(X))
    return np.exp(config.nominal.log_p(X) - proposal.log_q(X))


def frozen_arm_estimate(config: RareEventConfig, weights: np.ndarray, failed: np.ndarray,
                        runs: int, margins: np.ndarray | None = None) -> Estimate:
    """One arm's estimate over the estimation draws: ``"mc"``, k/n with Clopper-Pearson;
    ``"ce"``, the plain IS average with the CLT interval (:func:`weighted_estimate`; no
    failure: the level bound if ``margins``, else the bound by the weights' supremum
    1 / defensive share). ``runs``: the draws this arm ran."""
    if config.method == "mc":
        return plain_mc_estimate(int(failed.sum()), len(failed), config.confidence)
    share = config.defensive_share
    label = f"importance sampling from the frozen CE proposal, {len(weights)} draws"
    return weighted_estimate(weights, failed, config.confidence, label, runs, margins,
                             max_weight=1.0 / share if share > 0 else None)


def final_estimate(config: RareEventConfig, history: Sequence[StageRecord]) -> RareEventResult:
    """Each arm's estimate from the estimation stages alone, and every pair's paired
    difference on the same draws and weights (:class:`RareEventResult`). Without an
    estimation stage (the budget ended the exploration), the driving arm gets the exploration
    stages' balance-heuristic estimate (:func:`estimate`; with no failure, its one-sided level
    bound) with a warning, and the other arms, which ran nothing, the trivial interval."""
    history = stored_history(history)
    state = replay(config, history)
    plan = decide(config, history, state)
    status = plan.reason if plan.action == "done" else "running"
    explored, n = state.explored * config.runs_per_stage, config.runs_per_stage
    estimating = history[state.explored:]
    q_star = state.proposal.to_json() if state.frozen else None
    if not estimating:
        why = "only the driving arm explores" if explored else "no stage has run"
        arms = {arm: not_run_estimate(arm, why, config.confidence) for arm in config.arms}
        if explored:
            arms[config.driving_arm] = exploration_estimate(config, history, state)
        return RareEventResult(arms, {}, {}, status, state.levels, q_star, explored, 0)
    weights = estimation_weights(config, estimating, state.proposal)
    margins = np.concatenate([r.margins for r in estimating])
    failed = {config.driving_arm: margins < 0}
    failed.update({arm: np.concatenate([r.failed[arm] for r in estimating])
                   for arm in config.arms[1:]})
    runs = len(estimating) * n
    arms = {config.driving_arm: frozen_arm_estimate(config, weights, failed[config.driving_arm],
                                                    len(history) * n, margins)}
    arms.update({arm: frozen_arm_estimate(config, weights, failed[arm], runs)
                 for arm in config.arms[1:]})
    pairs = list(itertools.combinations(config.arms, 2))
    differences = {(a, b): paired_difference(weights, failed[a], failed[b], config.confidence)
                   for a, b in itertools.permutations(config.arms, 2)}  # both ways: the ratios
    mcnemar = ({(a, b): mcnemar_exact(failed[a], failed[b]) for a, b in pairs}
               if config.method == "mc" else {})
    return RareEventResult(arms, differences, mcnemar, status, state.levels, q_star,
                           explored, runs)


def exploration_estimate(config: RareEventConfig, history: Sequence[StageRecord],
                         state: PlanState) -> Estimate:
    """The driving arm's estimate when no estimation stage ran: the exploration stages pooled
    by the balance heuristic (:func:`estimate`), with a warning that says why."""
    stages = [Stage(config.nominal.proposal_from_json(r.proposal), r.draws, r.margins)
              for r in history]
    est = estimate(stages, "balance", config.confidence)
    why = ("the budget ended the exploration before its level reached 0: the failure region "
           "was not found; estimate pooled from the exploration stages" if not state.frozen
           else "the budget left no estimation stage; estimate pooled from the exploration")
    return dataclasses.replace(est, warnings=(*est.warnings, why))


def not_run_estimate(arm: str, why: str, confidence: float = CONFIDENCE) -> Estimate:
    """An arm that ran no draw (``why`` says why): p unknown (nan), the trivial interval."""
    return Estimate(
        p=math.nan, ci_low=0.0, ci_high=1.0, standard_error=math.nan, rel_halfwidth=math.inf,
        runs=0, runs_in_estimate=0, failures=0, ess=0.0, max_weight_share=math.nan,
        cv=math.nan, plain_mc_runs=0.0, interval="not run: the trivial interval [0, 1]",
        warnings=(f"arm {arm} ran no draw: {why}",),
        confidence=confidence)


def run_plan(config: RareEventConfig, margin_fns: Mapping[str, MarginFn],
             history: Sequence[StageRecord] = ()) -> tuple[RareEventResult,
                                                           tuple[StageRecord, ...]]:
    """The campaign layer's loop with closed-form margins: :func:`plan_next` until done, each
    stage run by the driving arm (exploring) or by every arm (estimating, an arm failing where
    its margin is < 0), from ``history`` on (a resume). Returns :func:`final_estimate` and the
    whole history."""
    if set(margin_fns) != set(config.arms):
        raise ValueError(f"margin functions for {sorted(margin_fns)}, not {sorted(config.arms)}")
    history = list(history)
    while (step := plan_next(config, history)).action != "done":
        margins = margin_fns[config.driving_arm](step.draws)
        failed = ({arm: np.asarray(margin_fns[arm](step.draws)) < 0 for arm in config.arms[1:]}
                  if step.action == "estimate" else {})
        history.append(step.record(margins, failed))
    return final_estimate(config, history), tuple(history)
