"""Rare-event estimators against closed forms: the cross-entropy importance sampler's intervals
cover the truth, proposals keep the nominal support, the exact intervals and tests equal
scipy's, and a stage resumed from its stored proposal continues as if never stopped."""

import functools
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from drifteval.analysis import rare_events as rare
from drifteval.analysis import rare_plan as plan
from drifteval.analysis.proposals import (CHOICE_FLOOR, BetaShape, ChoiceField,
                                          ClippedNormalField, DensityError, Nominal, NormalShape,
                                          UniformField)
from drifteval.campaign.spec.types import Choice, Constant, Normal, Uniform

REPEATS = 100  # seeded repeats of a coverage check
MIN_COVERED = 90  # of REPEATS: a 95 % interval that covers in fewer reports false precision
CE = dict(runs_per_stage=500, elite_fraction=0.1, target_rel_halfwidth=0.2, max_runs=50_000)


def standard_normals(d: int) -> Nominal:
    return Nominal.from_fields([(f"u{i}", Normal(0.0, 1.0)) for i in range(d)])


def linear_margin(b: float, d: int):
    """g(u) = b - a.u with a = (1, ..., 1) / sqrt(d), |a| = 1: P = Phi(-b) under N(0, I)."""
    a = np.ones(d) / math.sqrt(d)
    return lambda X: b - X @ a


def irwin_hall_sf(c: float, d: int) -> float:
    """P(U_1 + ... + U_d > c) for independent U(0, 1): the Irwin-Hall cdf at d - c."""
    x = d - c
    return sum((-1) ** k * math.comb(d, k) * (x - k) ** d
               for k in range(int(math.floor(x)) + 1)) / math.factorial(d)


def coverage(nominal, margin, truth, **ce):
    """How many of REPEATS seeded CE estimates' intervals contain ``truth``, and the results."""
    results = [rare.run_ce(nominal, margin, seed=seed, **{**CE, **ce}) for seed in range(REPEATS)]
    return sum(r.estimate.ci_low <= truth <= r.estimate.ci_high for r in results), results


@functools.lru_cache(maxsize=None)
def linear_coverage(b: float, d: int = 2):
    return coverage(standard_normals(d), linear_margin(b, d), float(stats.norm.sf(b)))


# ------------------------------------------------------------------ coverage on closed forms

@pytest.mark.parametrize("b", [2.0, 3.0, 4.5])
def test_linear_limit_state_intervals_cover_phi_of_minus_b(b):
    covered, results = linear_coverage(b)
    assert covered >= MIN_COVERED
    assert all(r.status == "converged" for r in results)


def test_ce_at_b45_needs_under_a_thousandth_of_the_plain_mc_runs():
    truth = float(stats.norm.sf(4.5))
    _, results = linear_coverage(4.5)
    for r in results:  # plain MC for the same relative half-width: 1.96^2 (1 - P) / (h^2 P)
        assert r.estimate.runs < 1e-3 * rare.runs_for_rel_halfwidth(truth, r.estimate.rel_halfwidth)


def test_three_dimensional_linear_limit_state_covers():
    covered, _ = coverage(standard_normals(3), linear_margin(3.0, 3), float(stats.norm.sf(3.0)))
    assert covered >= MIN_COVERED


def test_sum_of_uniforms_covers_the_irwin_hall_tail():
    d, c = 3, 2.8  # the corner U_1 + U_2 + U_3 > 2.8: P = 0.2^3 / 6
    nominal = Nominal.from_fields([(f"u{i}", Uniform(0.0, 1.0)) for i in range(d)])
    truth = irwin_hall_sf(c, d)
    assert truth == pytest.approx(0.2**3 / 6)
    covered, _ = coverage(nominal, lambda X: c - X.sum(axis=1), truth)
    assert covered >= MIN_COVERED


def test_clipped_normal_with_atoms_and_a_choice_covers():
    # mu ~ N(0.3, 0.1) clipped to [0.05, 0.55]; failure: mu > 0.54 on the left side. P(mu > t)
    # = 1 - Phi((t - m) / s), of which the atom at 0.55 holds 1 - Phi(2.5): three quarters
    nominal = Nominal.from_fields({"mu": Normal(0.3, 0.1, 0.05, 0.55), "v_mps": Constant(25.0),
                                   "side": Choice(("left", "right"))})
    assert nominal.names == ("mu", "side")
    truth = float(stats.norm.sf((0.54 - 0.3) / 0.1)) / 2

    def margin(X):  # < 0 iff mu > 0.54 and side == "left" (index 0)
        return np.maximum(0.54 - X[:, 0], np.where(X[:, 1] == 0, -1.0, 0.1))

    covered, results = coverage(nominal, margin, truth)
    assert covered >= MIN_COVERED
    on_atom = np.concatenate([s.draws[:, 0] == 0.55 for s in results[0].stages])
    assert on_atom.sum() > 100  # the proposals do draw the atom


def test_last_stage_pooling_covers_too():
    covered, _ = coverage(standard_normals(2), linear_margin(3.0, 2), float(stats.norm.sf(3.0)),
                          pooling="last")
    assert covered >= MIN_COVERED


# ------------------------------------------------------------------ exact intervals and tests

def test_clopper_pearson_covers_at_least_95_percent_on_a_binomial():
    for n in (30, 200):
        k = np.arange(n + 1)
        low, high = np.array([rare.clopper_pearson(int(i), n) for i in k]).T
        for p in np.linspace(0.002, 0.5, 60):  # exact coverage: sum of pmf over covering k
            covering = (low <= p) & (p <= high)
            assert stats.binom.pmf(k, n, p)[covering].sum() >= 0.95 - 1e-12


@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (0, 10), (3, 10), (10, 10), (1, 57),
                                  (19, 57), (56, 57), (0, 1000), (7, 1000), (1000, 1000)])
def test_clopper_pearson_equals_scipy(k, n):
    ci = stats.binomtest(k, n).proportion_ci(method="exact")
    assert rare.clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("b, c", [(0, 0), (0, 1), (1, 0), (0, 7), (3, 3), (2, 9), (10, 4),
                                  (25, 0), (40, 55)])
def test_mcnemar_equals_scipys_exact_binomial_test(b, c):
    both, neither = 5, 11  # concordant pairs: they do not enter the test
    fail_a = np.array([1] * b + [0] * c + [1] * both + [0] * neither, bool)
    fail_b = np.array([0] * b + [1] * c + [1] * both + [0] * neither, bool)
    test = rare.mcnemar_exact(fail_a, fail_b)
    assert (test.b, test.c) == (b, c)
    expected = 1.0 if b + c == 0 else stats.binomtest(b, b + c, 0.5).pvalue
    assert test.p_value == pytest.approx(expected, rel=1e-12)


def test_plain_mc_has_exact_intervals_and_a_one_sided_bound_at_zero():
    est = rare.plain_mc_estimate(0, 300)
    assert est.p == 0 and est.ci_high == pytest.approx(1 - 0.05 ** (1 / 300))
    assert any("no failure" in w for w in est.warnings)
    est = rare.run_mc(standard_normals(2), linear_margin(2.0, 2), runs=4000, seed=3)
    first = rare.run_ce(standard_normals(2), linear_margin(2.0, 2), runs_per_stage=4000,
                        max_runs=4000, seed=3).stages[0]
    assert est.failures == int(np.sum(first.margins < 0))  # run_mc draws CE's stage 0
    assert (est.ci_low, est.ci_high) == rare.clopper_pearson(est.failures, 4000)
    assert rare.runs_for_rel_halfwidth(1e-3, 0.3) == pytest.approx(42_640, rel=1e-3)


# ------------------------------------------------------------------ densities and proposals

def test_densities_integrate_to_one_with_the_atoms_at_the_clip_bounds():
    normal = ClippedNormalField("mu", 0.3, 0.1, 0.05, 0.55)
    for params in (NormalShape(0.3, 0.1), NormalShape(0.5, 0.2)):
        inside, _ = integrate.quad(lambda x: math.exp(normal.log_density(params, np.array([x]))[0]),
                                   0.05, 0.55, points=[0.3, 0.5])
        atoms = np.exp(normal.log_density(params, np.array([0.05, 0.55]))).sum()
        assert inside + atoms == pytest.approx(1.0, abs=1e-9)
    # at a bound p/q is the ratio of the atom masses
    ratio = np.exp(normal.log_density(NormalShape(0.3, 0.1), np.array([0.55]))
                   - normal.log_density(NormalShape(0.5, 0.2), np.array([0.55])))
    assert ratio[0] == pytest.approx(stats.norm.sf(2.5) / stats.norm.sf(0.25))
    uniform = UniformField("x", 2.0, 5.0)
    total, _ = integrate.quad(lambda x: math.exp(uniform.log_density(BetaShape(2.5, 0.7),
                                                                     np.array([x]))[0]), 2.0, 5.0)
    assert total == pytest.approx(1.0, abs=1e-6)


def test_a_refit_on_a_family_members_draws_recovers_it():
    rng = np.random.default_rng(0)
    uniform = UniformField("x", 2.0, 5.0)
    x = uniform.sample(BetaShape(2.0, 5.0), rng, 200_000)
    assert uniform.fit(x, np.ones_like(x)) == pytest.approx(BetaShape(2.0, 5.0), rel=0.03)
    normal = ClippedNormalField("y", 0.0, 1.0, -math.inf, math.inf)
    y = normal.sample(NormalShape(1.5, 2.0), rng, 200_000)
    assert normal.fit(y, np.ones_like(y)) == pytest.approx(NormalShape(1.5, 2.0), abs=0.02)
    assert normal.fit(y[:50] * 0.01, np.ones(50)).sd == 1.0  # never narrower than nominal
    choice = Nominal.from_fields({"side": Choice(("left", "right", "full"))}).fields[0]
    fitted = choice.fit(np.zeros(10), np.ones(10))  # only "left" in the elite
    assert fitted.probs == pytest.approx((1 - CHOICE_FLOOR + CHOICE_FLOOR / 3,
                                          CHOICE_FLOOR / 3, CHOICE_FLOOR / 3))


def test_rows_become_run_parameters_with_the_constants_and_the_choice_values():
    nominal = Nominal.from_fields([("mu", Uniform(0.1, 0.4)), ("v_mps", Constant(25.0)),
                                   ("side", Choice(("left", "right")))])
    assert nominal.dim == 2 and nominal.constants == (("v_mps", 25.0),)
    assert nominal.parameters(np.array([[0.2, 1.0]])) == [{"v_mps": 25.0, "mu": 0.2,
                                                           "side": "right"}]


@st.composite
def nominals(draw):
    fields = []
    for i in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["uniform", "normal", "choice"]))
        if kind == "uniform":
            low = draw(st.floats(-100, 100))
            fields.append((f"f{i}", Uniform(low, low + draw(st.floats(1e-3, 50)))))
        elif kind == "normal":
            mean, sd = draw(st.floats(-10, 10)), draw(st.floats(1e-2, 10))
            below = draw(st.one_of(st.just(math.inf), st.floats(0.05, 4)))
            above = draw(st.one_of(st.just(math.inf), st.floats(0.05, 4)))
            fields.append((f"f{i}", Normal(mean, sd, mean - below * sd, mean + above * sd)))
        else:
            fields.append((f"f{i}", Choice(tuple("abcde"[:draw(st.integers(1, 5))]))))
    return Nominal.from_fields(fields)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(nominal=nominals(), seed=st.integers(0, 2**32 - 1))
def test_a_proposal_never_leaves_the_nominal_support(nominal, seed):
    rng = np.random.default_rng(seed)
    q = nominal.proposal()
    for _ in range(4):  # refits on random elites: a few draws, one repeated draw, far weights
        X = q.sample(rng, 40)
        m = int(rng.integers(1, 6))
        elite = X[:m] if rng.random() < 0.7 else np.repeat(X[:1], m, axis=0)
        weights = np.exp(rng.normal(0.0, 5.0, m))
        q = q.refit(elite, weights, smoothing=float(rng.uniform(0.05, 1.0)))
    X = q.sample(rng, 500)
    assert nominal.in_support(X).all()
    for j, f in enumerate(nominal.fields):
        if isinstance(f, ChoiceField):  # only its values' indices
            assert set(np.unique(X[:, j])) <= set(range(len(f.values)))
    assert np.isfinite(q.log_q(nominal.proposal().sample(rng, 500))).all()
    assert np.isfinite(nominal.log_p(X)).all()


@pytest.mark.parametrize("dist, why", [
    (Normal(0.0, 0.0), "sd > 0"), (Normal(0.0, -1.0), "sd > 0"), (Normal(math.nan, 1.0), "sd > 0"),
    (Normal(0.0, 1.0, 50.0, 60.0), "on a bound"), (Normal(0.0, 1.0, 1.0, 1.0), "low < high"),
    (Normal(0.0, 1.0, 2.0, 1.0), "low < high"), (Uniform(1.0, 1.0), "low < high"),
    (Uniform(0.0, math.inf), "low < high"), (Choice(()), "at least one value"),
    ("fast", "not a Uniform"),
])
def test_a_distribution_without_a_density_is_refused_naming_the_field(dist, why):
    with pytest.raises(DensityError) as info:
        Nominal.from_fields({"v_mps": Uniform(20, 30), "ice.patches[0].mu": dist})
    message = str(info.value)
    assert message.startswith("ice.patches[0].mu: ") and why in message and "\n" not in message
    assert isinstance(info.value, ValueError)


# ------------------------------------------------------------------ determinism and resume

def test_the_same_seed_gives_bit_identical_results():
    nominal = Nominal.from_fields({"u0": Normal(0.0, 1.0), "x": Uniform(0.0, 1.0),
                                   "side": Choice(("left", "right"))})

    def margin(X):
        return 3.0 - X[:, 0] - X[:, 1] + 0.1 * X[:, 2]

    a, b = (rare.run_ce(nominal, margin, runs_per_stage=300, max_runs=6000, seed=11)
            for _ in range(2))
    assert a.estimate == b.estimate and a.levels == b.levels and a.proposal == b.proposal
    assert all(np.array_equal(s.draws, t.draws) and np.array_equal(s.margins, t.margins)
               for s, t in zip(a.stages, b.stages))
    assert rare.run_ce(nominal, margin, runs_per_stage=300, max_runs=6000,
                       seed=12).estimate != a.estimate


def test_a_stage_resumed_from_its_stored_proposal_continues_the_same():
    nominal = Nominal.from_fields({"mu": Normal(0.3, 0.1, 0.05, 0.55), "x": Uniform(0, 1),
                                   "side": Choice(("left", "right"))})

    def margin(X):
        return 0.5 - X[:, 0] - 0.05 * X[:, 1] + 0.02 * X[:, 2]

    in_process = rare.run_ce(nominal, margin, runs_per_stage=200, max_runs=800, seed=5)
    for t, stage in enumerate(in_process.stages[:-1]):
        stored = json.loads(json.dumps(stage.proposal.to_json()))  # what a store would keep
        rebuilt = nominal.proposal_from_json(stored)
        assert rebuilt == stage.proposal
        draws = rebuilt.sample(rare.stage_rng(5, t), 200)
        assert np.array_equal(draws, stage.draws)
        step = rare.ce_step(rebuilt, draws, margin(draws))
        assert step.proposal == in_process.stages[t + 1].proposal
        assert step.level == in_process.levels[t]
    with pytest.raises(DensityError, match="written for fields"):
        Nominal.from_fields({"mu": Uniform(0, 1)}).proposal_from_json(stored)


# ------------------------------------------------------------------ estimates and their checks

def test_a_lost_run_without_a_margin_is_refused():
    q = standard_normals(2).proposal()
    X = q.sample(rare.stage_rng(0, 0), 10)
    margins = linear_margin(2.0, 2)(X)
    margins[3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        rare.ce_step(q, X, margins)
    with pytest.raises(ValueError, match="not finite"):
        rare.estimate([rare.Stage(q, X, margins)])


def test_no_failure_gives_a_stated_upper_bound_above_the_truth():
    result = rare.run_ce(standard_normals(2), linear_margin(6.0, 2), runs_per_stage=300,
                         max_runs=900, seed=0)  # P = 1e-9: three stages cannot reach it
    est = result.estimate
    assert result.status == "max_runs" and est.failures == 0 and est.p == 0.0
    assert float(stats.norm.sf(6.0)) < est.ci_high < 1e-2
    assert "P(g < 0) <= P(g <=" in est.interval and est.warnings


def test_a_dominating_weight_and_a_small_ess_are_flagged():
    weights = np.array([1.0] * 30 + [100.0] + [1.0] * 969)
    failed = np.zeros(1000, bool)
    failed[:31] = True
    est = rare.weighted_estimate(weights, failed)
    assert est.p == pytest.approx(130 / 1000) and est.max_weight_share == pytest.approx(100 / 130)
    assert est.ess == pytest.approx(130**2 / (30 + 100**2))
    assert len(est.warnings) == 2


def test_identical_arms_differ_by_exactly_zero_with_zero_width():
    result = rare.run_ce(standard_normals(2), linear_margin(3.0, 2), seed=1, **CE)
    weights = rare.importance_weights(result.stages)
    failed = np.concatenate([s.margins for s in result.stages]) < 0
    diff = rare.paired_difference(weights, failed, failed.copy())
    assert (diff.difference, diff.ci_low, diff.ci_high) == (0.0, 0.0, 0.0)
    assert diff.ratio == pytest.approx(1.0) and diff.ratio_ci_high == pytest.approx(1.0)


def test_paired_difference_of_nested_failures_covers_the_known_difference():
    # arm a fails when a.u > 3, arm b when a.u > 3.5: P_a - P_b = Phi(-3) - Phi(-3.5) exactly
    truth = float(stats.norm.sf(3.0) - stats.norm.sf(3.5))
    ratio = float(stats.norm.sf(3.0) / stats.norm.sf(3.5))
    covered = ratio_covered = 0
    for seed in range(20):
        result = rare.run_ce(standard_normals(2), linear_margin(3.0, 2), seed=seed, **CE)
        X = np.concatenate([s.draws for s in result.stages])
        u = X @ (np.ones(2) / math.sqrt(2))
        diff = rare.paired_difference(rare.importance_weights(result.stages), u > 3.0, u > 3.5)
        covered += diff.ci_low <= truth <= diff.ci_high
        ratio_covered += diff.ratio_ci_low <= ratio <= diff.ratio_ci_high
    assert covered >= 17 and ratio_covered >= 17
    arms = rare.arm_estimates(rare.importance_weights(result.stages), {"a": u > 3.0, "b": u > 3.5})
    assert arms["a"].p - arms["b"].p == pytest.approx(diff.difference)


def test_paired_difference_with_unit_weights_is_the_difference_of_proportions():
    fail_a = np.array([1, 1, 0, 1, 0, 0, 1, 0], bool)
    fail_b = np.array([1, 0, 0, 0, 0, 1, 1, 0], bool)
    diff = rare.paired_difference(np.ones(8), fail_a, fail_b)
    d = fail_a.astype(float) - fail_b
    assert diff.difference == pytest.approx(1 / 8)
    assert diff.standard_error == pytest.approx(d.std(ddof=1) / math.sqrt(8))
    assert diff.ratio == pytest.approx(4 / 3)


# ------------------------------------------------------------------ the frozen-proposal plan

FROZEN = dict(runs_per_stage=1000, elite_fraction=0.1, target_rel_halfwidth=0.2,
              max_runs=50_000)  # the library's defaults, the budget aside


def frozen_runs(nominal, margin_fns, **config):
    """``run_plan`` over REPEATS seeds: a list of (result, history)."""
    arms = tuple(margin_fns)
    return [plan.run_plan(plan.RareEventConfig(nominal, arms, seed=seed, **{**FROZEN, **config}),
                          margin_fns) for seed in range(REPEATS)]


def covers(estimate, truth):
    return estimate.ci_low <= truth <= estimate.ci_high


def coverage_line(case, covered, results):
    """The figure docs/models.md quotes (shown by ``pytest -rP``)."""
    runs = [result.arms[next(iter(result.arms))].runs for result in results]
    print(f"{case}: {covered}/{len(results)} covered, runs mean {np.mean(runs):.0f} "
          f"[{min(runs)}, {max(runs)}]")


@functools.lru_cache(maxsize=None)
def frozen_linear(b: float):
    return frozen_runs(standard_normals(2), {"arm": linear_margin(b, 2)})


@pytest.mark.parametrize("b", [2.0, 3.0, 4.5])
def test_frozen_proposal_intervals_cover_phi_of_minus_b(b):
    truth = float(stats.norm.sf(b))
    runs = frozen_linear(b)
    covered = sum(covers(result.arms["arm"], truth) for result, _ in runs)
    coverage_line(f"frozen, linear b = {b}", covered, [result for result, _ in runs])
    assert covered >= MIN_COVERED
    for result, history in runs:
        assert result.status == "converged"
        estimating = [r for r in history if r.kind == "estimate"]
        assert all(r.proposal == result.proposal for r in estimating)  # q* is never refitted
        assert result.arms["arm"].runs_in_estimate == len(estimating) * 1000
        assert result.arms["arm"].runs == len(history) * 1000  # the exploration is paid for


def test_frozen_proposal_at_b45_needs_under_a_thousandth_of_the_plain_mc_runs():
    truth = float(stats.norm.sf(4.5))
    shares = [result.arms["arm"].runs  # exploration runs included
              / rare.runs_for_rel_halfwidth(truth, result.arms["arm"].rel_halfwidth)
              for result, _ in frozen_linear(4.5)]
    print(f"frozen, b = 4.5: runs / plain-MC runs for the same half-width: mean "
          f"{np.mean(shares):.2e}, max {max(shares):.2e}")
    assert max(shares) < 1e-3


def test_frozen_proposal_covers_the_irwin_hall_tail():
    d, c = 3, 2.8
    nominal = Nominal.from_fields([(f"u{i}", Uniform(0.0, 1.0)) for i in range(d)])
    runs = frozen_runs(nominal, {"arm": lambda X: c - X.sum(axis=1)})
    covered = sum(covers(result.arms["arm"], irwin_hall_sf(c, d)) for result, _ in runs)
    coverage_line("frozen, Irwin-Hall d = 3, c = 2.8", covered, [result for result, _ in runs])
    assert covered >= MIN_COVERED


def test_the_exploration_stops_at_the_first_level_at_zero_and_freezes_its_refit():
    config = plan.RareEventConfig(standard_normals(2), seed=4, **FROZEN)
    result, history = plan.run_plan(config, {"arm": linear_margin(4.5, 2)})
    explored = [r for r in history if r.kind == "explore"]
    assert [r.kind for r in history] == ["explore"] * len(explored) + ["estimate"] * (
        len(history) - len(explored))
    assert result.levels[-1] == 0.0 and all(level > 0 for level in result.levels[:-1])
    last = explored[-1]
    step = rare.ce_step(config.nominal.proposal_from_json(last.proposal), last.draws,
                        last.margins)
    assert result.proposal == step.proposal.with_defensive(plan.DEFENSIVE_SHARE).to_json()
    assert result.exploration_runs == 1000 * len(explored)


def test_paired_arms_on_the_same_draws_cover_their_known_difference():
    # arm a (driving) fails when a.u > 3, arm b when a.u > 3.5, nested in a's region
    p_a, p_b = float(stats.norm.sf(3.0)), float(stats.norm.sf(3.5))
    runs = frozen_runs(standard_normals(2), {"a": linear_margin(3.0, 2),
                                             "b": linear_margin(3.5, 2)})
    differences = [result.differences[("a", "b")] for result, _ in runs]
    covered = {"a": sum(covers(result.arms["a"], p_a) for result, _ in runs),
               "b": sum(covers(result.arms["b"], p_b) for result, _ in runs),
               "a - b": sum(d.ci_low <= p_a - p_b <= d.ci_high for d in differences),
               "a / b": sum(d.ratio_ci_low <= p_a / p_b <= d.ratio_ci_high for d in differences)}
    for what, n in covered.items():
        coverage_line(f"frozen, paired arms, {what}", n, [result for result, _ in runs])
    assert min(covered.values()) >= MIN_COVERED
    for result, _ in runs:  # the same draws and weights: the difference is that of the arms
        a, b = result.arms["a"], result.arms["b"]
        assert a.runs_in_estimate == b.runs_in_estimate == b.runs == result.estimation_runs
        assert a.p - b.p == pytest.approx(result.differences[("a", "b")].difference)
        assert b.failures <= a.failures and result.mcnemar == {}


def test_identical_frozen_arms_differ_by_exactly_zero():
    margin = linear_margin(3.0, 2)
    config = plan.RareEventConfig(standard_normals(2), ("a", "b"), seed=2, **FROZEN)
    result, _ = plan.run_plan(config, {"a": margin, "b": margin})
    diff = result.differences[("a", "b")]
    assert (diff.difference, diff.ci_low, diff.ci_high) == (0.0, 0.0, 0.0)
    assert result.arms["a"].p == result.arms["b"].p


def mixed_plan(seed=7, **config):
    """A small plan over a clipped normal, a uniform and a choice, with two arms."""
    nominal = Nominal.from_fields({"mu": Normal(0.3, 0.1, 0.05, 0.55), "x": Uniform(0, 1),
                                   "side": Choice(("left", "right"))})

    def margin(X):
        return 0.6 - X[:, 0] - 0.1 * X[:, 1] + 0.05 * X[:, 2]

    fns = {"mpc": margin, "esc": lambda X: margin(X) + 0.02}
    settings_ = dict(runs_per_stage=200, target_rel_halfwidth=0.15, max_runs=6000)
    return plan.RareEventConfig(nominal, ("mpc", "esc"), seed=seed,
                                **{**settings_, **config}), fns


def as_stored(record):
    """A stage as a store gives it back: JSON data, lists for arrays."""
    return plan.StageRecord(**json.loads(json.dumps({
        "kind": record.kind, "stage": record.stage, "proposal": record.proposal,
        "draws": record.draws.tolist(), "margins": record.margins.tolist(),
        "failed": {arm: f.tolist() for arm, f in record.failed.items()}})))


def test_a_plan_resumed_after_any_stage_continues_identically():
    config, fns = mixed_plan()
    result, history = plan.run_plan(config, fns)
    kinds = {r.kind for r in history}
    assert kinds == {"explore", "estimate"} and result.status == "converged"
    for k in range(len(history) + 1):
        stored = [as_stored(r) for r in history[:k]]
        step = plan.plan_next(config, stored)
        if k == len(history):
            assert (step.action, step.reason) == ("done", "converged")
            continue
        assert (step.action, step.stage) == (history[k].kind, k)
        assert step.proposal.to_json() == history[k].proposal
        assert np.array_equal(step.draws, history[k].draws)
        resumed, rest = plan.run_plan(config, fns, stored)
        assert len(rest) == len(history)
        assert all(a.kind == b.kind and a.proposal == b.proposal
                   and np.array_equal(a.draws, b.draws) and np.array_equal(a.margins, b.margins)
                   for a, b in zip(rest, history))
        assert resumed.arms == result.arms and resumed.differences == result.differences


def test_plan_next_refuses_a_history_that_is_not_its_own():
    config, fns = mixed_plan()
    _, history = plan.run_plan(config, fns)
    explore = next(r for r in history if r.kind == "explore")
    estimate = next(r for r in history if r.kind == "estimate")
    other_seed, _ = mixed_plan(seed=8)
    with pytest.raises(ValueError, match="history stage 0"):
        plan.plan_next(other_seed, [explore])
    with pytest.raises(ValueError, match="the plan asked for 'explore' stage 0"):
        plan.plan_next(config, [estimate._replace(stage=0)])
    until = history.index(estimate)
    with pytest.raises(ValueError, match="failure indicators for"):
        plan.plan_next(config, [*history[:until], estimate._replace(failed={})])
    with pytest.raises(ValueError, match="margin functions for"):
        plan.run_plan(config, {"mpc": fns["mpc"]})


def test_the_mc_method_draws_from_p_and_reports_the_exact_interval():
    config = plan.RareEventConfig(standard_normals(2), ("a", "b"), method="mc", seed=3,
                                  runs_per_stage=1000, max_runs=20_000)
    fns = {"a": linear_margin(2.0, 2), "b": linear_margin(2.2, 2)}
    result, history = plan.run_plan(config, fns)
    assert result.status == "converged" and result.levels == () and result.exploration_runs == 0
    assert all(r.kind == "estimate" and r.proposal == config.nominal.proposal().to_json()
               for r in history)
    X = np.concatenate([r.draws for r in history])
    failed = {arm: fn(X) < 0 for arm, fn in fns.items()}
    for arm, est in result.arms.items():
        k, n = int(failed[arm].sum()), len(X)
        assert (est.failures, est.runs) == (k, n)
        assert (est.ci_low, est.ci_high) == rare.clopper_pearson(k, n)
        assert "Clopper-Pearson" in est.interval
    assert result.arms["a"].rel_halfwidth <= 0.2
    assert result.mcnemar[("a", "b")] == rare.mcnemar_exact(failed["a"], failed["b"])
    assert result.differences[("a", "b")] == rare.paired_difference(np.ones(len(X)), failed["a"],
                                                                    failed["b"])


def test_a_budget_spent_exploring_gives_a_stated_bound_above_the_truth():
    config = plan.RareEventConfig(standard_normals(2), ("a", "b"), seed=0, runs_per_stage=300,
                                  max_runs=900)  # P = 1e-9: three stages cannot reach it
    result, history = plan.run_plan(config, {"a": linear_margin(6.0, 2),
                                             "b": linear_margin(5.0, 2)})
    assert result.status == "max_runs_exploring" and len(history) == 3
    assert result.proposal is None and result.differences == {} and result.estimation_runs == 0
    a, b = result.arms["a"], result.arms["b"]
    assert a.p == 0.0 and float(stats.norm.sf(6.0)) < a.ci_high < 1e-2 and a.runs == 900
    assert "P(g < 0) <= P(g <=" in a.interval
    assert any("no failure" in w for w in a.warnings)
    assert any("failure region was not found" in w for w in a.warnings)
    assert (b.ci_low, b.ci_high, b.runs) == (0.0, 1.0, 0) and b.warnings  # b ran nothing


def test_an_arm_without_failures_is_bounded_by_the_defensive_share():
    config = plan.RareEventConfig(standard_normals(2), ("a", "b"), seed=1, **FROZEN)
    result, _ = plan.run_plan(config, {"a": linear_margin(3.0, 2), "b": linear_margin(9.0, 2)})
    b = result.arms["b"]
    n = result.estimation_runs
    assert b.failures == 0 and b.p == 0.0
    assert b.ci_high == pytest.approx(rare.clopper_pearson_upper(0, n) / plan.DEFENSIVE_SHARE)


def test_a_defensive_share_bounds_every_weight_and_round_trips_as_data():
    nominal = standard_normals(2)
    far = nominal.proposal().refit(np.full((5, 2), 6.0), np.ones(5), smoothing=1.0)
    q = far.with_defensive(0.1)
    X = q.sample(np.random.default_rng(0), 20_000)
    weights = np.exp(nominal.log_p(X) - q.log_q(X))
    assert weights.max() <= 10.0 * (1 + 1e-12)
    assert np.mean(np.all(np.abs(X) < 3.0, axis=1)) == pytest.approx(0.1, abs=0.01)  # from p
    assert np.mean(weights) == pytest.approx(1.0, rel=0.05)  # E_q[p/q] = 1
    assert nominal.proposal_from_json(json.loads(json.dumps(q.to_json()))) == q
    assert "defensive" not in far.to_json()


@pytest.mark.parametrize("change, why", [
    (dict(method="is"), "method"), (dict(arms=("a", "a")), "arms"), (dict(arms=()), "arms"),
    (dict(defensive_share=1.0), "defensive_share"), (dict(target_rel_halfwidth=0.0), "target"),
    (dict(runs_per_stage=1), "runs_per_stage"), (dict(max_runs=10, runs_per_stage=20), "max_runs"),
])
def test_a_plan_config_out_of_range_is_refused_naming_the_argument(change, why):
    with pytest.raises(ValueError, match=why):
        plan.RareEventConfig(standard_normals(1), **change)
