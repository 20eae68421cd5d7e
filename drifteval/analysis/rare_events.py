"""Failure probabilities of rare events: plain Monte Carlo, and importance sampling with a
cross-entropy (CE) proposal; exact tests of paired binary outcomes.

Notation (the densities and the layout of ``X`` are :mod:`drifteval.analysis.proposals`'):

- ``X: (n, d)`` a batch of runs' random parameters, ``g: (n,)`` their margins: ``g >= 0`` safe,
  ``g < 0`` failed. The quantity is P = Pr_p[g(X) < 0] under the nominal density p.
- a **stage** is one batch drawn from one proposal q_t, with its margins. Its draws are
  ``q_t.sample(stage_rng(seed, t), n_t)``, so the campaign layer runs them as ordinary seeded
  runs; everything here is a pure function of (seed, stage index, the stages told so far),
  holding no state a resume could lose.

The CE stage machine (Rubinstein & Kroese 2004; de Boer et al. 2005), one call per stage:
``ce_step(q_t, X_t, g_t) -> (q_{t+1}, level_t)``, with level_t = max(rho-quantile of g_t, 0)
and q_{t+1} the weighted refit on the draws with ``g <= level_t``, weights p/q_t (what makes the
refit target p restricted to the failures rather than the failures' empirical law).

Two estimates from those stages:

- **Frozen proposal** (:mod:`drifteval.analysis.rare_plan`, the campaign layer's): CE
  stages explore, run by the driving arm alone, until a level reaches 0; their refit, mixed
  with a defensive share of p (Hesterberg 1995), is frozen as q*. Further stages all draw from
  q*, every arm runs them, and the estimate is the plain IS average over those stages alone,
  weights p/q*: unbiased, since q* was fixed before any of its draws, and every arm gets the
  same draws and weights (paired comparisons). ``method="mc"`` is the same loop with q* = p.
- **Pooled stages** (:func:`run_ce`, :func:`estimate`): every stage's draws weighed by the
  balance heuristic (Veach & Guibas 1995), w(x) = p(x) / sum_j (n_j / N) q_j(x), N = sum_j n_j;
  the first stage is p itself, so every weight is at most N / n_0 (a defensive mixture at no
  extra runs). ``pooling="last"`` weighs the last stage alone, w = p / q_T. Consistent, not
  exactly unbiased: the later proposals were fitted on the earlier draws.

The interval is the CLT on the weighted indicator ``w 1{g < 0}``; its assumptions (finite
variance, enough effective failures) are checked and reported as warnings (:class:`Estimate`).
Plain Monte Carlo: p = k / n with the exact Clopper-Pearson interval. Paired arms: each arm's
estimate with the same weights, the difference of two arms from the per-draw difference of
their weighted indicators, and the exact McNemar test. docs/models.md (Rare-event estimates)
argues the choices.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np
from scipy import special, stats

from drifteval.analysis.proposals import Nominal, Proposal
from drifteval.campaign.intervals import clopper_pearson

CONFIDENCE = 0.95
MIN_ESS = 50.0  # below it the CLT interval of a weighted estimate is flagged
MAX_WEIGHT_SHARE = 0.10  # one failure weight above this share of the estimate is flagged
LEVEL_BOUND_DRAWS = 20  # no failure: P <= P(g <= the 20th smallest margin), estimated
POOLINGS = ("balance", "last")


class Stage(NamedTuple):
    """One CE stage as the store holds it: the proposal its draws came from, ``draws: (n, d)``
    and ``margins: (n,)``."""

    proposal: Proposal
    draws: np.ndarray
    margins: np.ndarray


class CEStep(NamedTuple):
    """What a stage teaches: the next proposal, the stage's level and its elite's size."""

    proposal: Proposal
    level: float
    elite: int


@dataclass(frozen=True)
class Estimate:
    """A failure probability with its interval and the checks of its assumptions.

    ``p``, ``ci_low``, ``ci_high``: the estimate and its ``confidence`` interval (``interval``
    says which; with no failure seen ``p = 0`` and ``ci_high`` is a one-sided upper bound);
    ``standard_error``; ``rel_halfwidth``: the interval's half-width over ``p``; ``runs``: the
    runs spent (every stage's); ``runs_in_estimate``: those it weighs; ``failures``: failed
    draws among them; ``ess``: Kish's effective sample size of the failure weights,
    (sum w)^2 / sum w^2 over the failed draws (equal weights: the number of failures);
    ``max_weight_share``: the largest failure weight over their sum; ``cv``:
    standard_error / p; ``plain_mc_runs``: the plain-MC runs that give the same relative
    half-width, z^2 (1 - p) / (h^2 p); ``warnings``: why not to trust the interval, if so."""

    p: float
    ci_low: float
    ci_high: float
    standard_error: float
    rel_halfwidth: float
    runs: int
    runs_in_estimate: int
    failures: int
    ess: float
    max_weight_share: float
    cv: float
    plain_mc_runs: float
    interval: str
    warnings: tuple[str, ...] = ()
    confidence: float = CONFIDENCE


class PairedDifference(NamedTuple):
    """Arm a minus arm b on the same weighted draws: P_a - P_b with its CLT interval, and the
    ratio P_a / P_b with a delta-method interval (nan when P_b = 0)."""

    difference: float
    ci_low: float
    ci_high: float
    standard_error: float
    ratio: float
    ratio_ci_low: float
    ratio_ci_high: float


class McNemar(NamedTuple):
    """Exact McNemar test: ``b`` pairs where only arm a failed, ``c`` where only arm b did, and
    the two-sided exact binomial p-value of b out of b + c at 1/2."""

    b: int
    c: int
    p_value: float


class CEResult(NamedTuple):
    """:func:`run_ce`'s answer: the estimate, every stage, each stage's level, the proposal the
    next stage would draw from, and ``status``: ``"converged"`` (target half-width reached
    with no warning) or ``"max_runs"`` (budget spent first)."""

    estimate: Estimate
    stages: tuple[Stage, ...]
    levels: tuple[float, ...]
    proposal: Proposal
    status: str


def stage_rng(seed: int, stage: int) -> np.random.Generator:
    """The generator of stage ``stage``'s draws: ``default_rng([seed, stage])``."""
    return np.random.default_rng([seed, stage])


def z_value(confidence: float, sides: int = 2) -> float:
    """The normal quantile of a ``confidence`` interval with ``sides`` (1 or 2) open ends."""
    return float(stats.norm.ppf(1.0 - (1.0 - confidence) / sides))


def finite_margins(margins: np.ndarray) -> np.ndarray:
    """``margins`` as floats; raises ValueError if one is not finite: a lost run has no margin,
    and leaving it out would bias the estimate toward the runs that finished (rerun it)."""
    margins = np.asarray(margins, dtype=float)
    if not np.isfinite(margins).all():
        bad = np.flatnonzero(~np.isfinite(margins))
        raise ValueError(f"{len(bad)} margins are not finite (first at draw {bad[0]}): "
                         "every draw needs the margin of a finished run")
    return margins


# ---------------------------------------------------------------------------- the CE stage

def ce_level(margins: np.ndarray, elite_fraction: float) -> float:
    """The stage's level: the ``elite_fraction``-quantile of ``margins`` (a margin that was
    drawn, ``inverted_cdf``), not below 0."""
    return max(float(np.quantile(margins, elite_fraction, method="inverted_cdf")), 0.0)


def ce_step(proposal: Proposal, draws: np.ndarray, margins: np.ndarray,
            elite_fraction: float = 0.1, smoothing: float = 0.7) -> CEStep:
    """One CE stage: q_{t+1} refitted (:meth:`Proposal.refit`) on the draws with ``g <= level``,
    weighted by p / q_t, and smoothed ``q_{t+1} = s q_new + (1 - s) q_t``. Pure: the same
    (proposal, draws, margins) give the same step, in process or after a resume."""
    margins = finite_margins(margins)
    level = ce_level(margins, elite_fraction)
    elite = margins <= level
    log_w = proposal.nominal.log_p(draws[elite]) - proposal.log_q(draws[elite])
    weights = np.exp(log_w - log_w.max())  # the refit needs only their ratios
    return CEStep(proposal.refit(draws[elite], weights, smoothing), level, int(elite.sum()))


# ---------------------------------------------------------------------------- the estimate

def importance_weights(stages: Sequence[Stage], pooling: str = "balance") -> np.ndarray:
    """The likelihood-ratio weights of the draws the estimate uses: every stage's, in stage
    order, by the balance heuristic p / sum_j (n_j / N) q_j (``"balance"``), or the last
    stage's, p / q_T (``"last"``)."""
    if pooling not in POOLINGS:
        raise ValueError(f"pooling must be one of {POOLINGS}, not {pooling!r}")
    nominal = stages[-1].proposal.nominal
    if pooling == "last":
        X = stages[-1].draws
        return np.exp(nominal.log_p(X) - stages[-1].proposal.log_q(X))
    X = np.concatenate([s.draws for s in stages])
    share = np.array([len(s.draws) for s in stages], dtype=float) / len(X)
    log_q = np.stack([s.proposal.log_q(X) for s in stages])  # (stages, N)
    log_mixture = special.logsumexp(log_q, axis=0, b=share[:, None])
    return np.exp(nominal.log_p(X) - log_mixture)


def estimate(stages: Sequence[Stage], pooling: str = "balance",
             confidence: float = CONFIDENCE) -> Estimate:
    """P from the stages' draws (:func:`importance_weights`), with the CLT interval on the
    weighted indicator (:func:`weighted_estimate`); with no failure seen, a one-sided upper
    bound from a level the draws did reach (:func:`level_bound`)."""
    weights = importance_weights(stages, pooling)
    used = stages if pooling == "balance" else stages[-1:]
    margins = finite_margins(np.concatenate([s.margins for s in used]))
    label = (f"importance sampling, balance heuristic over {len(stages)} stages"
             if pooling == "balance" else f"importance sampling, last of {len(stages)} stages")
    return weighted_estimate(weights, margins < 0, confidence, label,
                             runs=sum(len(s.draws) for s in stages), margins=margins)


def weighted_estimate(weights: np.ndarray, failed: np.ndarray, confidence: float = CONFIDENCE,
                      label: str = "importance sampling", runs: int | None = None,
                      margins: np.ndarray | None = None,
                      max_weight: float | None = None) -> Estimate:
    """P = mean(w 1{failed}) over ``weights, failed: (N,)``, with its CLT interval (the low end
    clipped at 0) and the checks: Kish ESS of the failure weights, the largest one's share.
    No failure: p = 0 and a one-sided upper bound, :func:`level_bound` if ``margins`` are
    given, else :func:`sup_weight_bound` (with ``max_weight``, a known supremum of p/q, if
    given). ``runs``: the runs spent, default ``N``."""
    weights, failed = np.asarray(weights, dtype=float), np.asarray(failed, dtype=bool)
    n = len(weights)
    runs = n if runs is None else runs
    if not failed.any():
        high, how = (level_bound(weights, margins, confidence) if margins is not None
                     else sup_weight_bound(weights, confidence, max_weight))
        return no_failure_estimate(high, how, runs, n, confidence)
    y = weights * failed
    p, se = float(y.mean()), float(y.std(ddof=1) / math.sqrt(n))
    z = z_value(confidence)
    w_fail = weights[failed]
    ess = float(w_fail.sum() ** 2 / (w_fail**2).sum())
    share = float(w_fail.max() / w_fail.sum())
    h = z * se / p
    return Estimate(
        p=p, ci_low=max(p - z * se, 0.0), ci_high=p + z * se, standard_error=se,
        rel_halfwidth=h, runs=runs, runs_in_estimate=n, failures=int(failed.sum()), ess=ess,
        max_weight_share=share, cv=se / p, plain_mc_runs=plain_mc_equivalent(p, se),
        interval=f"{label}; {confidence:.0%} CLT interval on the weighted indicator",
        warnings=weight_warnings(ess, share), confidence=confidence)


def plain_mc_equivalent(p: float, standard_error: float) -> float:
    """The plain-MC runs with this relative half-width: z^2 (1 - p) / (h^2 p) with
    h = z se / p, i.e. p (1 - p) / se^2 (inf when se = 0)."""
    return p * (1.0 - p) / standard_error**2 if standard_error > 0 else math.inf


def weight_warnings(ess: float, share: float) -> tuple[str, ...]:
    """Why the CLT interval of a weighted estimate is not to be trusted: too few effective
    failures (:data:`MIN_ESS`), or one draw carrying the estimate (:data:`MAX_WEIGHT_SHARE`)."""
    out = []
    if ess < MIN_ESS:
        out.append(f"Kish ESS of the failure weights is {ess:.1f} < {MIN_ESS:g}: "
                   "the CLT interval is not to be trusted")
    if share > MAX_WEIGHT_SHARE:
        out.append(f"one draw carries {share:.0%} of the estimate (> {MAX_WEIGHT_SHARE:.0%}): "
                   "the CLT interval is not to be trusted")
    return tuple(out)


def no_failure_estimate(upper: float, how: str, runs: int, n: int,
                        confidence: float) -> Estimate:
    """The estimate when no draw failed: p = 0, ``ci_high`` the one-sided bound ``upper``
    obtained as ``how`` says."""
    return Estimate(
        p=0.0, ci_low=0.0, ci_high=upper, standard_error=math.nan, rel_halfwidth=math.inf,
        runs=runs, runs_in_estimate=n, failures=0, ess=0.0, max_weight_share=math.nan,
        cv=math.inf, plain_mc_runs=0.0, interval=how, confidence=confidence,
        warnings=("no failure seen: p = 0 and ci_high is a one-sided upper bound (interval)",))


def level_bound(weights: np.ndarray, margins: np.ndarray,
                confidence: float = CONFIDENCE) -> tuple[float, str]:
    """An upper bound on P when no draw failed. {g < 0} lies inside {g <= L} for any L >= 0,
    so P <= P(g <= L); L is the :data:`LEVEL_BOUND_DRAWS`-th smallest margin drawn (a level
    the draws reached, as the CE levels are) and P(g <= L) is estimated with the same weights,
    bound = its estimate + z_one-sided * its standard error. Conservative by the event's
    inclusion; approximate in that L is chosen from the draws and the CLT is used on
    few draws."""
    level = float(np.sort(margins)[min(LEVEL_BOUND_DRAWS, len(margins)) - 1])
    y = weights * (margins <= level)
    bound = float(y.mean() + z_value(confidence, 1) * y.std(ddof=1) / math.sqrt(len(y)))
    how = (f"one-sided {confidence:.0%} bound: P(g < 0) <= P(g <= {level:.4g}), the weighted "
           "estimate of the latter + z standard errors")
    return min(bound, 1.0), how


def sup_weight_bound(weights: np.ndarray, confidence: float = CONFIDENCE,
                     max_weight: float | None = None) -> tuple[float, str]:
    """An upper bound on P when no draw failed and no margins are known: P = E_q[w 1{fail}]
    <= sup(w) Q(fail), with Q(fail) bounded by the one-sided Clopper-Pearson bound of 0 out of
    N (the rule of three, about 3 / N) and sup(w) by ``max_weight`` if known (1 / alpha for a
    defensive share alpha: a true bound), else by the largest weight drawn (a true bound when
    the weights are bounded by the pooling with the nominal stage, N / n_0)."""
    n = len(weights)
    sup, which = ((float(weights.max()), "largest weight drawn") if max_weight is None
                  else (float(max_weight), "supremum of the weights"))
    bound = sup * clopper_pearson_upper(0, n, confidence)
    how = (f"one-sided {confidence:.0%} bound: {which} x Clopper-Pearson upper bound "
           f"of 0 failures in {n} draws")
    return min(bound, 1.0), how


# ---------------------------------------------------------------------------- plain MC

def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """The one-sided exact upper bound of k of n; at k = 0 it is 1 - (1 - confidence)^(1/n)."""
    if k == 0:
        return 1.0 - (1.0 - confidence) ** (1.0 / n)
    return 1.0 if k == n else float(stats.beta.ppf(confidence, k + 1, n - k))


def runs_for_rel_halfwidth(p: float, rel_halfwidth: float,
                           confidence: float = CONFIDENCE) -> float:
    """Plain-MC runs for a relative half-width h at ``confidence``: z^2 (1 - p) / (h^2 p)
    (p = 1e-3, h = 0.3: about 42,700)."""
    return z_value(confidence) ** 2 * (1.0 - p) / (rel_halfwidth**2 * p)


def plain_mc_estimate(failures: int, runs: int, confidence: float = CONFIDENCE) -> Estimate:
    """p = k / n with the exact Clopper-Pearson interval (two-sided; one-sided upper bound
    1 - (1 - confidence)^(1/n) when k = 0). ``ess`` is k; ``plain_mc_runs`` is n."""
    k, n = int(failures), int(runs)
    if k == 0:
        how = f"plain Monte Carlo; one-sided {confidence:.0%} Clopper-Pearson bound, 0 of {n}"
        return no_failure_estimate(clopper_pearson_upper(0, n, confidence), how, n, n, confidence)
    p = k / n
    low, high = clopper_pearson(k, n, confidence)
    se = math.sqrt(p * (1.0 - p) / n)
    return Estimate(
        p=p, ci_low=low, ci_high=high, standard_error=se, rel_halfwidth=(high - low) / (2 * p),
        runs=n, runs_in_estimate=n, failures=k, ess=float(k), max_weight_share=1.0 / k,
        cv=se / p, plain_mc_runs=float(n), confidence=confidence,
        interval=f"plain Monte Carlo; {confidence:.0%} Clopper-Pearson interval")


# ---------------------------------------------------------------------------- paired arms

def arm_estimates(weights: np.ndarray, failed: Mapping[str, np.ndarray],
                  confidence: float = CONFIDENCE) -> dict[str, Estimate]:
    """Each arm's P on the same weighted draws: ``failed[arm]: (N,)`` its failure indicators,
    ``weights: (N,)`` the draws' weights (:func:`importance_weights`). A proposal fitted to one
    arm's failures may cover another's poorly: read each arm's ESS and warnings."""
    return {arm: weighted_estimate(weights, f, confidence, f"importance sampling, arm {arm}")
            for arm, f in failed.items()}


def paired_difference(weights: np.ndarray, failed_a: np.ndarray, failed_b: np.ndarray,
                      confidence: float = CONFIDENCE) -> PairedDifference:
    """P_a - P_b from the per-draw differences d_i = w_i (1a_i - 1b_i): their mean, with the
    CLT interval on them (the pairing cancels what both arms share; identical arms give exactly
    0 and a zero width). The ratio R = P_a / P_b with the delta-method standard error
    sd(y_a - R y_b) / (sqrt(N) P_b), its low end clipped at 0."""
    w = np.asarray(weights, dtype=float)
    y_a, y_b = w * np.asarray(failed_a, bool), w * np.asarray(failed_b, bool)
    n, z = len(w), z_value(confidence)
    d = y_a - y_b
    diff, se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(n))
    p_a, p_b = float(y_a.mean()), float(y_b.mean())
    ratio = ratio_se = math.nan
    if p_b > 0:
        ratio = p_a / p_b
        ratio_se = float((y_a - ratio * y_b).std(ddof=1) / (math.sqrt(n) * p_b))
    return PairedDifference(diff, diff - z * se, diff + z * se, se, ratio,
                            max(ratio - z * ratio_se, 0.0), ratio + z * ratio_se)


def mcnemar_exact(failed_a: np.ndarray, failed_b: np.ndarray) -> McNemar:
    """Exact McNemar test of paired binary outcomes (the same draws, two arms): b = pairs
    where only a failed, c = only b; p = min(1, 2 Binom(min(b, c); b + c, 1/2)), the two-sided
    exact binomial test at 1/2 (1 when there is no discordant pair)."""
    a, b_ = np.asarray(failed_a, bool), np.asarray(failed_b, bool)
    b, c = int(np.sum(a & ~b_)), int(np.sum(~a & b_))
    if b + c == 0:
        return McNemar(b, c, 1.0)
    return McNemar(b, c, min(1.0, 2.0 * float(stats.binom.cdf(min(b, c), b + c, 0.5))))


# ---------------------------------------------------------------------------- drivers

MarginFn = Callable[[np.ndarray], np.ndarray]  # X: (n, d) -> g: (n,)


def run_ce(nominal: Nominal, margin_fn: MarginFn, runs_per_stage: int = 1000,
           elite_fraction: float = 0.1, target_rel_halfwidth: float = 0.2,
           max_runs: int = 100_000, seed: int = 0, smoothing: float = 0.7,
           pooling: str = "balance", confidence: float = CONFIDENCE) -> CEResult:
    """CE importance sampling, stage after stage (:func:`stage_rng`, :func:`ce_step`,
    :func:`estimate`), until the estimate's relative half-width is at most
    ``target_rel_halfwidth`` with no warning (``"converged"``) or the next stage would pass
    ``max_runs`` (``"max_runs"``). A closed-form margin here; a campaign runs the same pieces."""
    check_ce_arguments(runs_per_stage, elite_fraction, max_runs, smoothing)
    proposal, stages, levels = nominal.proposal(), [], []
    result, status = None, "max_runs"
    for t in itertools.count():
        if (t + 1) * runs_per_stage > max_runs:
            break
        draws = proposal.sample(stage_rng(seed, t), runs_per_stage)
        margins = np.asarray(margin_fn(draws), dtype=float)
        stages.append(Stage(proposal, draws, margins))
        step = ce_step(proposal, draws, margins, elite_fraction, smoothing)
        proposal = step.proposal
        levels.append(step.level)
        if result is not None or (margins < 0).any():  # from the first failure on, every stage
            result = estimate(stages, pooling, confidence)
            if result.rel_halfwidth <= target_rel_halfwidth and not result.warnings:
                status = "converged"
                break
    if result is None:  # no failure seen: the level bound
        result = estimate(stages, pooling, confidence)
    return CEResult(result, tuple(stages), tuple(levels), proposal, status)


def check_ce_arguments(runs_per_stage: int, elite_fraction: float, max_runs: int,
                       smoothing: float) -> None:
    """Refuse :func:`run_ce` arguments outside their ranges (ValueError naming the argument)."""
    if runs_per_stage < 2:
        raise ValueError(f"runs_per_stage must be >= 2, not {runs_per_stage}")
    if not 0.0 < elite_fraction < 1.0:
        raise ValueError(f"elite_fraction must be in (0, 1), not {elite_fraction}")
    if max_runs < runs_per_stage:
        raise ValueError(f"max_runs ({max_runs}) must allow one stage of {runs_per_stage}")
    if not 0.0 < smoothing <= 1.0:
        raise ValueError(f"smoothing must be in (0, 1], not {smoothing}")


def run_mc(nominal: Nominal, margin_fn: MarginFn, runs: int, seed: int = 0,
           confidence: float = CONFIDENCE) -> Estimate:
    """Plain Monte Carlo: ``runs`` draws from p (the draws of CE's stage 0 for the same seed),
    with the Clopper-Pearson interval (:func:`plain_mc_estimate`)."""
    draws = nominal.proposal().sample(stage_rng(seed, 0), runs)
    failures = int(np.sum(np.asarray(margin_fn(draws)) < 0))
    return plain_mc_estimate(failures, runs, confidence)


# ---------------------------------------------------------------------------- the frozen plan

METHODS = ("ce", "mc")
