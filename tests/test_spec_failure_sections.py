"""The spec's failure sections: [failure], [search], [estimate] and [[fixed_sets]]. Each bad
input is one line naming the file, the key, the value and what is allowed (exit 2, nothing
written); the defaults are the documented ones; the random parameters a search, an estimate or
a fixed set addresses are the spec's distributions, named as [sensitivity] names them; a spec
without the new sections is the campaign it was. Parse-only: nothing is simulated."""

import math
import re
import tomllib
from pathlib import Path

import pytest
from scipy import stats
from typer.testing import CliRunner

from drifteval.campaign.spec import (FAILURE_EVENTS, LOOP_SEED, Campaign, EstimateSpec, Failure,
                                     Normal, Search, SpecError, Uniform, campaign_from_data,
                                     load_campaign, parse_campaign)
from drifteval.cli import app
from drifteval.sim import metrics

REPO = Path(__file__).resolve().parent.parent
SOURCE = "spec.toml"

HEAD = """
[campaign]
name = "t"
seed = 11

[scenario]
kind = "s2"
distance_m = 200
"""
GRID = """
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [20]
"""
LENGTH = '{ axle = "front", start_m = 50, length_m = { uniform = [5, 15] } }'


def ice(*patches: str, head: str = "") -> str:
    return f"\n[ice]\n{head}mu = 0.1\npatches = [{', '.join(patches)}]\n"


BASE = HEAD + ice(LENGTH) + GRID  # one random parameter: ice.patches[0].length_m
PLAIN = HEAD + ice(LENGTH, head="sets = 2\n") + GRID  # random sets


def refused(text: str) -> str:
    with pytest.raises(SpecError) as err:
        parse_campaign(text, SOURCE)
    return str(err.value)


# (case, spec, the whole message after "<file>: ")
BAD = [
    # [failure]
    ("unknown event", PLAIN + "[failure]\nevent = 'crashed'\n",
     "[failure].event: must be one of departed, off_road, collided, spun or a non-empty list of "
     "them, got 'crashed'"),
    ("unknown event in a list", PLAIN + "[failure]\nevent = ['spun', 'crashed']\n",
     "[failure].event: must be one of departed, off_road, collided, spun or a non-empty list of "
     "them, got ['spun', 'crashed']"),
    ("empty event list", PLAIN + "[failure]\nevent = []\n",
     "[failure].event: must be one of departed, off_road, collided, spun or a non-empty list of "
     "them, got []"),
    ("event not a name", PLAIN + "[failure]\nevent = 3\n",
     "[failure].event: must be one of departed, off_road, collided, spun or a non-empty list of "
     "them, got 3"),
    ("repeated event", PLAIN + "[failure]\nevent = ['spun', 'departed', 'spun']\n",
     "[failure].event: must not repeat a value, got 'spun' twice in ['spun', 'departed', "
     "'spun']"),
    ("collided without another car", PLAIN + "[failure]\nevent = ['departed', 'collided']\n",
     "[failure].event: 'collided' needs an oncoming car (kind = \"s3\" or an [other] section), "
     "got kind 's2' without [other]"),
    ("spin limit 0", PLAIN + "[failure]\nspin_limit_deg = 0\n",
     "[failure].spin_limit_deg: must be in (0, 180] deg, got 0"),
    ("spin limit beyond 180", PLAIN + "[failure]\nspin_limit_deg = 181\n",
     "[failure].spin_limit_deg: must be in (0, 180] deg, got 181"),
    ("unknown failure key", PLAIN + "[failure]\nevents = 'spun'\n",
     "[failure].events: unknown key; allowed in [failure]: event, spin_limit_deg"),
    # [search]
    ("unknown search method", BASE + "[search]\nruns = 10\nmethod = 'bayes'\n",
     "[search].method: must be one of cmaes, tpe, sobol, random, got 'bayes'"),
    ("unknown search arm", BASE + "[search]\nruns = 10\narm = 'pid'\n",
     "[search].arm: must be one of the arms mpc, esc, got 'pid'"),
    ("no runs", BASE + "[search]\n", "[search].runs: is required"),
    ("zero runs", BASE + "[search]\nruns = 0\n",
     "[search].runs: must be an integer in [1, 100000], got 0"),
    ("too many runs", BASE + "[search]\nruns = 100001\n",
     "[search].runs: must be an integer in [1, 100000], got 100001"),
    ("zero batch", BASE + "[search]\nruns = 10\nbatch = 0\n",
     "[search].batch: must be an integer in [1, 100000], got 0"),
    ("batch above runs", BASE + "[search]\nruns = 10\nbatch = 11\n",
     "[search].batch: must be at most runs (10): a round asks no more points than the search "
     "makes, got 11"),
    ("negative search seed", BASE + "[search]\nruns = 10\nseed = -1\n",
     "[search].seed: must be an integer in [0, 9223372036854775807], got -1"),
    # [estimate]
    ("unknown estimate method", BASE + "[estimate]\nmethod = 'subset'\n",
     "[estimate].method: must be one of ce, mc, got 'subset'"),
    ("unknown estimate arm", BASE + "[estimate]\narm = 'pid'\n",
     "[estimate].arm: must be one of the arms mpc, esc, got 'pid'"),
    ("unknown arm in arms", BASE + "[estimate]\narms = ['mpc', 'pid']\n",
     "[estimate].arms: must be arms of [grid].controller (mpc, esc), got 'pid'"),
    ("arms without the driving arm", BASE + "[estimate]\narm = 'esc'\narms = ['mpc']\n",
     "[estimate].arms: must include the driving arm 'esc' ([estimate] arm), got ['mpc']"),
    ("arms without the default driving arm", BASE + "[estimate]\narms = ['esc']\n",
     "[estimate].arms: must include the driving arm 'mpc' ([estimate] arm, by default the first "
     "arm of the grid), got ['esc']"),
    ("repeated arm", BASE + "[estimate]\narms = ['mpc', 'mpc']\n",
     "[estimate].arms: must not repeat a value, got 'mpc' twice in ['mpc', 'mpc']"),
    ("empty arms", BASE + "[estimate]\narms = []\n",
     "[estimate].arms: must be a non-empty list of arm names, got []"),
    ("elite fraction above 0.5", BASE + "[estimate]\nelite_fraction = 0.6\n",
     "[estimate].elite_fraction: must be in (0, 0.5], got 0.6"),
    ("elite fraction 0", BASE + "[estimate]\nelite_fraction = 0\n",
     "[estimate].elite_fraction: must be in (0, 0.5], got 0"),
    ("stage below 20", BASE + "[estimate]\nruns_per_stage = 19\n",
     "[estimate].runs_per_stage: must be an integer in [20, 10000000], got 19"),
    ("stage above max_runs", BASE + "[estimate]\nruns_per_stage = 600\nmax_runs = 500\n",
     "[estimate].runs_per_stage: must be at most max_runs (500), got 600"),
    ("half-width 1", BASE + "[estimate]\ntarget_rel_halfwidth = 1\n",
     "[estimate].target_rel_halfwidth: must be in (0, 1), got 1"),
    ("half-width 0", BASE + "[estimate]\ntarget_rel_halfwidth = 0\n",
     "[estimate].target_rel_halfwidth: must be in (0, 1), got 0"),
    ("max_runs below 20", BASE + "[estimate]\nmax_runs = 10\n",
     "[estimate].max_runs: must be an integer in [20, 10000000], got 10"),
    ("max_runs above 10^7", BASE + "[estimate]\nmax_runs = 10000001\n",
     "[estimate].max_runs: must be an integer in [20, 10000000], got 10000001"),
    # what joins them
    ("search and estimate", BASE + "[search]\nruns = 10\n[estimate]\n",
     "[estimate]: cannot be given with [search]: each decides the sets of the campaign; give "
     "either [search] (a falsification) or [estimate] (a rare-event estimate)"),
    ("search and sensitivity",
     BASE + "[search]\nruns = 10\n[sensitivity]\nparameters = { 'vehicle.C_r' = [8e4, 1.4e5] }\n",
     "[search]: cannot be given with [sensitivity]: each decides the sets of the campaign; give "
     "either [sensitivity] (a screening design) or [search] (a falsification)"),
    ("estimate and sensitivity",
     BASE + "[estimate]\n[sensitivity]\nparameters = { 'vehicle.C_r' = [8e4, 1.4e5] }\n",
     "[estimate]: cannot be given with [sensitivity]: each decides the sets of the campaign; "
     "give either [sensitivity] (a screening design) or [estimate] (a rare-event estimate)"),
    ("sets with search", HEAD + ice(LENGTH, head="sets = 4\n") + GRID + "[search]\nruns = 10\n",
     "[ice].sets: must not be given with [search]: its stages decide how many sets there are; "
     "remove it"),
    ("sets with estimate", HEAD + ice(LENGTH, head="sets = 4\n") + GRID + "[estimate]\n",
     "[ice].sets: must not be given with [estimate]: its stages decide how many sets there are; "
     "remove it"),
    ("nothing random to search",
     HEAD + ice('{ axle = "front", start_m = 50, length_m = 10 }') + GRID + "[search]\nruns = 3\n",
     "[search]: has no random parameter to search over: give a distribution ({ uniform = [low, "
     "high] } or { normal = [mean, sd], clip = [low, high] }) in [ice] patches (start_m, "
     "length_m, mu) or [ice] mu, [scenario] base_mu, [vehicle], [other], [loop] latency_s, "
     "[loop.noise] or [loop.bias]"),
    ("nothing random to estimate", HEAD + GRID + "[vehicle]\nm = [1900, 2048]\n[estimate]\n",
     "[estimate]: has no random parameter to estimate over: give a distribution ({ uniform = "
     "[low, high] } or { normal = [mean, sd], clip = [low, high] }) in [ice] patches (start_m, "
     "length_m, mu) or [ice] mu, [scenario] base_mu, [vehicle], [other], [loop] latency_s, "
     "[loop.noise] or [loop.bias]"),
    ("a uniform point",
     HEAD + ice('{ axle = "front", start_m = 50, length_m = { uniform = [5, 5] } }') + GRID
     + "[search]\nruns = 3\n",
     "[ice].patches[0].length_m: has no density to search over (ice.patches[0].length_m): a "
     "uniform needs low < high (a point is a constant: write the number), got { uniform = [5, "
     "5] }"),
    ("a uniform point from [ice] mu",
     HEAD + "\n[ice]\nmu = { uniform = [0.1, 0.1] }\npatches = [" + LENGTH + "]\n" + GRID
     + "[estimate]\n",
     "[ice].mu: has no density to estimate over (ice.patches[0].mu): a uniform needs low < high "
     "(a point is a constant: write the number), got { uniform = [0.1, 0.1] }"),
    ("a normal of sd 0",
     HEAD + ice('{ axle = "front", start_m = { normal = [50, 0], clip = [40, 60] }, '
                'length_m = 10 }') + GRID + "[estimate]\n",
     "[ice].patches[0].start_m: has no density to estimate over (ice.patches[0].start_m): a "
     "normal needs sd > 0 (sd 0 is a constant: write the number), got { normal = [50, 0], "
     "clip = [40, 60] }"),
    ("a clip that is a point",
     BASE + "[vehicle]\nh_cg = { normal = [0.48, 0.01], clip = [0.5, 0.5] }\n[estimate]\n",
     "[vehicle].h_cg: has no density to estimate over (vehicle.h_cg): its clip needs low < high "
     "(a point is a constant: write the number), got { normal = [0.48, 0.01], clip = [0.5, "
     "0.5] }"),
    ("a clip that cuts off all the mass",
     BASE + "[vehicle]\nh_cg = { normal = [0.48, 0.001], clip = [0.55, 0.56] }\n[estimate]\n",
     "[vehicle].h_cg: has no density to estimate over (vehicle.h_cg): 0.0e+00 of its mass lies "
     "inside its clip, all the rest on a bound (at least 1e-12 must lie inside: move the mean or "
     "widen the clip), got { normal = [0.48, 0.001], clip = [0.55, 0.56] }"),
    ("a band with estimate",
     HEAD + ice(LENGTH, '{ axle = "both", start_m = 100, length_m = 10, e_m = [-1, 0] }') + GRID
     + "[estimate]\n",
     "[ice].patches[1].e_m: a band cannot be searched or estimated over yet ([estimate]): give "
     "one side (full, left or right), got [-1, 0]"),
    # [[fixed_sets]]
    ("fixed sets and search", BASE + "[search]\nruns = 3\n[[fixed_sets]]\n"
                              "'ice.patches[0].length_m' = 10\n",
     "[fixed_sets]: cannot be given with [search]: each decides the sets of the campaign; give "
     "either [search] (a falsification) or [[fixed_sets]] (given sets)"),
    ("fixed sets and estimate", BASE + "[estimate]\n[[fixed_sets]]\n"
                                "'ice.patches[0].length_m' = 10\n",
     "[fixed_sets]: cannot be given with [estimate]: each decides the sets of the campaign; give "
     "either [estimate] (a rare-event estimate) or [[fixed_sets]] (given sets)"),
    ("fixed sets and sensitivity",
     BASE + "[sensitivity]\nparameters = { 'vehicle.C_r' = [8e4, 1.4e5] }\n[[fixed_sets]]\n"
            "'ice.patches[0].length_m' = 10\n",
     "[fixed_sets]: cannot be given with [sensitivity]: each decides the sets of the campaign; "
     "give either [sensitivity] (a screening design) or [[fixed_sets]] (given sets)"),
    ("sets not the number of fixed sets",
     PLAIN + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n",
     "[ice].sets: must equal the number of [[fixed_sets]], 1, or be left out; got 2"),
    ("a name that is not a random parameter",
     BASE + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n'ice.patches[0].start_m' = 50\n",
     "[fixed_sets][0].'ice.patches[0].start_m': is not a random parameter of the spec; allowed: "
     "ice.patches[0].length_m"),
    ("a value outside the support",
     BASE + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n[[fixed_sets]]\n"
            "'ice.patches[0].length_m' = 15.5\n",
     "[fixed_sets][1].'ice.patches[0].length_m': must be inside the support [5, 15] of its "
     "distribution { uniform = [5, 15] }, got 15.5"),
    ("a value outside a clip",
     BASE + "[vehicle]\nh_cg = { normal = [0.48, 0.03], clip = [0.4, 0.56] }\n[[fixed_sets]]\n"
            "'ice.patches[0].length_m' = 10\n'vehicle.h_cg' = 0.39\n",
     "[fixed_sets][0].'vehicle.h_cg': must be inside the support [0.4, 0.56] of its distribution "
     "{ normal = [0.48, 0.03], clip = [0.4, 0.56] }, got 0.39"),
    ("a set missing a parameter",
     BASE + "[vehicle]\nC_r = { uniform = [9e4, 1.3e5] }\n[[fixed_sets]]\n"
            "'ice.patches[0].length_m' = 10\n",
     "[fixed_sets][0]: must give every random parameter of the spec; missing: vehicle.C_r"),
    ("a loop seed without a loop",
     BASE + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n'loop.seed' = 3\n",
     "[fixed_sets][0].'loop.seed': needs a [loop] section: it is the noise and jitter seed of the "
     "set's runs"),
    ("a loop seed that is no integer",
     BASE + "[loop.noise]\ne_m = 0.03\n[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n"
            "'loop.seed' = 3.5\n",
     "[fixed_sets][0].'loop.seed': must be an integer in [0, 4294967295], got 3.5"),
    ("a loop seed of 2^32",
     BASE + "[loop.noise]\ne_m = 0.03\n[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n"
            "'loop.seed' = 4294967296\n",
     "[fixed_sets][0].'loop.seed': must be an integer in [0, 4294967295], got 4294967296"),
    ("a value that is text", BASE + "[[fixed_sets]]\n'ice.patches[0].length_m' = '10'\n",
     "[fixed_sets][0].'ice.patches[0].length_m': must be a finite number, got '10'"),
    ("a value that is infinite", BASE + "[[fixed_sets]]\n'ice.patches[0].length_m' = inf\n",
     "[fixed_sets][0].'ice.patches[0].length_m': must be a finite number, got inf"),
    ("an unquoted dotted name", BASE + "[[fixed_sets]]\nvehicle.C_r = 1e5\n",
     "[fixed_sets][0].vehicle: must be a finite number; a parameter name is a quoted key, "
     "\"vehicle.C_r\" = 1.0e5, got { C_r = 100000 }"),
    ("no fixed set", "fixed_sets = []\n" + BASE,
     "[fixed_sets]: must be a non-empty list of tables ([[fixed_sets]]), each mapping parameter "
     "names to numbers (a drawn side to one of its sides), got []"),
    ("a fixed set that is no table", "fixed_sets = [1]\n" + BASE,
     "[fixed_sets][0]: must be a table, got 1"),
    ("a fixed set without its drawn side",
     HEAD + ice(LENGTH, '{ axle = "both", start_m = 100, length_m = 10, '
                        'side = { choice = ["left", "right"] } }') + GRID
     + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n",
     "[fixed_sets][0]: must give every random parameter of the spec; missing: "
     "ice.patches[1].side"),
    ("a side not of its choice",
     HEAD + ice(LENGTH, '{ axle = "both", start_m = 100, length_m = 10, '
                        'side = { choice = ["left", "right"] } }') + GRID
     + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n'ice.patches[1].side' = 'full'\n",
     "[fixed_sets][0].'ice.patches[1].side': must be one of the sides of its choice { choice = "
     "['left', 'right'] }, got 'full'"),
    ("a number for a drawn side",
     HEAD + ice(LENGTH, '{ axle = "both", start_m = 100, length_m = 10, '
                        'side = { choice = ["left", "right"] } }') + GRID
     + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n'ice.patches[1].side' = 1\n",
     "[fixed_sets][0].'ice.patches[1].side': must be one of the sides of its choice { choice = "
     "['left', 'right'] }, got 1"),
    ("a drawn band with fixed sets",
     HEAD + ice(LENGTH, '{ axle = "both", start_m = 100, length_m = 10, '
                        'e_m = [-1, { uniform = [0, 0.5] }] }') + GRID
     + "[[fixed_sets]]\n'ice.patches[0].length_m' = 10\n",
     "[ice].patches[1].e_m: a band drawn per set cannot be given by [[fixed_sets]] yet: give its "
     "ends as numbers, got [-1, { uniform = [0, 0.5] }]"),
]


@pytest.mark.parametrize("case, text, expected", BAD, ids=[c for c, _, _ in BAD])
def test_a_bad_section_is_one_line_naming_the_key_and_what_is_allowed(case, text, expected):
    assert refused(text) == f"{SOURCE}: {expected}"


@pytest.mark.parametrize("case, text, expected", BAD[::4], ids=[c for c, _, _ in BAD[::4]])
def test_a_bad_section_exits_2_with_one_line_and_writes_nothing(tmp_path, case, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    results = tmp_path / "results"
    result = CliRunner().invoke(app, ["run", str(path), "--dry-run", "--results", str(results)])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [f"Error: {path}: {expected}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


# -- what a parse gives ---------------------------------------------------------------------


def test_the_events_are_the_metrics_events_and_the_defaults_the_metrics_limit():
    assert FAILURE_EVENTS == tuple(metrics.EVENTS) == ("departed", "off_road", "collided", "spun")
    assert Failure() == Failure(("departed",), metrics.SPIN_LIMIT_DEG) == Failure(("departed",),
                                                                                  90.0)
    plain = parse_campaign(PLAIN)
    assert (plain.failure, plain.search, plain.estimate, plain.fixed_sets, plain.points) == (
        Failure(), None, None, (), ())


def test_a_failure_is_one_event_or_any_of_a_list():
    one = parse_campaign(PLAIN + "[failure]\nevent = 'spun'\nspin_limit_deg = 45\n")
    assert one.failure == Failure(("spun",), 45.0)
    many = parse_campaign(PLAIN + "[failure]\nevent = ['off_road', 'departed']\n")
    assert many.failure == Failure(("off_road", "departed"), 90.0)
    # another car to collide with: S3's own, or [other] traffic on S2's road
    other = parse_campaign(PLAIN + "[other]\nreaction_delay_s = 0.2\n[failure]\n"
                                   "event = 'collided'\n")
    assert other.failure.events == ("collided",)
    s3 = parse_campaign(HEAD.replace('"s2"', '"s3"').replace("distance_m = 200\n", "") + GRID
                        + "[failure]\nevent = 'collided'\n")
    assert s3.failure.events == ("collided",)


def test_the_default_failure_is_the_campaign_without_the_section():
    given = parse_campaign(PLAIN + "[failure]\nevent = 'departed'\nspin_limit_deg = 90\n")
    assert given == parse_campaign(PLAIN) and given.spec_hash() == parse_campaign(PLAIN).spec_hash()
    assert "failure" not in given.to_dict()
    other = parse_campaign(PLAIN + "[failure]\nspin_limit_deg = 60\n")
    assert other.to_dict()["failure"] == {"event": ["departed"], "spin_limit_deg": 60.0}
    assert other.spec_hash() != given.spec_hash()


def test_search_defaults():
    search = parse_campaign(BASE + "[search]\nruns = 200\n")
    assert search.search == Search(arm="mpc", method="tpe", runs=200, batch=8, seed=11)
    assert (search.sets, search.n_runs, search.staged) == (0, 0, True)
    assert search.to_dict()["search"] == {"arm": "mpc", "method": "tpe", "runs": 200,
                                          "batch": 8, "seed": 11}
    # a round never asks for more points than the search makes
    assert parse_campaign(BASE + "[search]\nruns = 5\n").search.batch == 5
    given = parse_campaign(BASE + "[search]\narm = 'esc'\nmethod = 'sobol'\nruns = 64\n"
                                  "batch = 16\nseed = 3\n")
    assert given.search == Search("esc", "sobol", 64, 16, 3)


def test_estimate_defaults_and_the_order_of_its_arms():
    grid = GRID.replace('["mpc", "esc"]', '["mpc", "mpc-nodrift", "esc"]')
    arms = "[arms.mpc-nodrift]\ncontroller = 'mpc'\noptions = { beta_max_deg = 10 }\n"
    spec = HEAD + ice(LENGTH) + grid + arms
    default = parse_campaign(spec + "[estimate]\n")
    assert default.estimate == EstimateSpec(
        arm="mpc", arms=("mpc", "mpc-nodrift", "esc"), method="ce", runs_per_stage=500,
        elite_fraction=0.1, target_rel_halfwidth=0.3, max_runs=5000, seed=11)
    assert default.sets == 0 and default.to_dict()["ice"]["sets"] == 0
    # the driving arm first, then the others in grid order, whatever order they were given in
    driven = parse_campaign(spec + "[estimate]\narm = 'esc'\narms = ['mpc', 'esc']\n")
    assert driven.estimate.arms == ("esc", "mpc")
    assert parse_campaign(spec + "[estimate]\narm = 'esc'\n").estimate.arms == (
        "esc", "mpc", "mpc-nodrift")
    # a stage is never larger than the whole budget
    assert parse_campaign(spec + "[estimate]\nmax_runs = 200\n").estimate.runs_per_stage == 200
    mc = parse_campaign(spec + "[estimate]\nmethod = 'mc'\nruns_per_stage = 20\nmax_runs = 20\n"
                               "elite_fraction = 0.5\ntarget_rel_halfwidth = 0.05\nseed = 4\n")
    assert mc.estimate == EstimateSpec("mpc", ("mpc", "mpc-nodrift", "esc"), "mc", 20, 0.5, 0.05,
                                       20, 4)


def test_the_points_are_the_engines_not_the_specs():
    search = parse_campaign(BASE + "[search]\nruns = 200\n")
    scope = {"v_ref_mps": 20.0, "grid_point": "", "arms": ["mpc"]}  # as the engine writes them
    points = ({"values": {"ice.patches[0].length_m": 7.5}, **scope},
              {"values": {"ice.patches[0].length_m": 12.0}, **scope})
    chosen = search.with_points(points)
    assert (chosen.points, chosen.sets, search.sets) == (points, 2, 0)
    assert chosen.to_dict() == search.to_dict() and chosen.spec_hash() == search.spec_hash()
    # a search's point is run by the search arm alone: 2 runs, not 2 sets x 2 arms
    assert chosen.n_runs == 2 and chosen.search == search.search


# the specs from before the failure sections (the studies of those sections use them)
SHIPPED = sorted(p for p in (REPO / "campaigns").glob("*.toml") if "calibration" not in p.name
                 and not {"[failure]", "[search]", "[estimate]"} & set(p.read_text().split()))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_campaign_is_the_campaign_it_was(path):
    campaign = load_campaign(path, check_controllers=False)
    assert not {"failure", "search", "estimate", "fixed_sets"} & set(campaign.to_dict())
    assert (campaign.failure, campaign.search, campaign.estimate, campaign.fixed_sets) == (
        Failure(), None, None, ())


def test_the_random_parameters_of_table_i_are_the_three_patch_lengths():
    paper = load_campaign(REPO / "campaigns" / "paper-table1.toml", check_controllers=False)
    assert paper.random_parameters() == tuple(
        (f"ice.patches[{j}].length_m", Uniform(5.0, 15.0)) for j in range(3))


RICH = """
[campaign]
name = "rich"
seed = 5

[scenario]
kind = "s3"
base_mu = { normal = [0.4, 0.02], clip = [0.35, 0.45] }

[ice]
mu = { uniform = [0.08, 0.12] }
patches = [
  { axle = "rear", start_m = { uniform = [220, 240] }, length_m = 10, mu = 0.1 },
  { axle = "front", start_m = 300, length_m = { normal = [10, 2], clip = [5, 15] } },
]

[other]
reaction_delay_s = { uniform = [0.2, 0.3] }
ice_s_m = [490, 500]
brake_level = { uniform = [0.6, 0.9] }

[vehicle]
m = [1900, 2048]
h_cg = { normal = [0.48, 0.03], clip = [0.4, 0.56] }
C_r = { uniform = [100e3, 130e3] }
I_z = 3675

[loop]
latency_s = { uniform = [0, 0.02] }
jitter_s = { uniform = [0, 0.002] }

[loop.noise]
r_radps = { uniform = [0.002, 0.005] }
e_m = { uniform = [0.01, 0.03] }
V_mps = 0.05

[loop.bias]
e_m = { normal = [0, 0.01], clip = [-0.03, 0.03] }
beta_deg = { uniform = [-0.1, 0.1] }

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [20]
"""

RICH_ORDER = ["ice.patches[0].start_m", "ice.patches[1].length_m", "ice.patches[1].mu",
              "scenario.base_mu", "vehicle.C_r", "vehicle.h_cg",
              "other.brake_level", "other.reaction_delay_s", "loop.latency_s",
              "loop.noise.e_m", "loop.noise.r_radps", "loop.bias.beta_deg", "loop.bias.e_m"]


def test_the_random_parameters_are_the_drawn_fields_in_the_documented_order():
    rich = parse_campaign(RICH + "[estimate]\n")
    assert [name for name, _ in rich.random_parameters()] == RICH_ORDER
    # constants, grid axes and the per-step jitter are not drawn per set
    assert all(isinstance(d, (Uniform, Normal)) for _, d in rich.random_parameters())
    assert dict(rich.random_parameters())["ice.patches[1].mu"] == Uniform(0.08, 0.12)  # [ice] mu


def test_every_random_parameter_is_a_name_a_screening_applies():
    # [sensitivity] parameter names are what a design point sets (expand's design points): a
    # random parameter with its support as the range is a valid screening of the same spec
    rich = parse_campaign(RICH + "[estimate]\n")
    ranges = ", ".join(f'"{name}" = [{d.low!r}, {d.high!r}]' for name, d in
                       rich.random_parameters())
    screened = parse_campaign(RICH + f"[sensitivity]\nparameters = {{ {ranges} }}\n")
    assert [n for n, _, _ in screened.sensitivity.parameters] == RICH_ORDER


@pytest.mark.parametrize("low, accepted", [(7.0, True), (7.1, False)])
def test_a_clip_must_hold_1e_12_of_the_mass_inside(low, accepted):
    # N(0, 1) clipped to [low, low + 10]: inside it lies the upper tail, norm.sf(low)
    inside = stats.norm.sf(low) - stats.norm.sf(low + 10.0)
    assert (inside > 1e-12) == accepted
    text = (BASE + f"[loop.bias]\ne_m = {{ normal = [0, 0.01], clip = [{low / 100}, "
                   f"{(low + 10) / 100}] }}\n[estimate]\n")
    if accepted:
        assert parse_campaign(text).estimate is not None
    else:
        assert f"{inside:.1e} of its mass lies inside its clip" in refused(text)


# -- fixed sets -----------------------------------------------------------------------------


FIXED = BASE + """
[vehicle]
C_r = { uniform = [100e3, 130e3] }

[[fixed_sets]]
"vehicle.C_r" = 120e3
"ice.patches[0].length_m" = 12.5

[[fixed_sets]]
"ice.patches[0].length_m" = 5
"vehicle.C_r" = 100e3
"""


def test_fixed_sets_are_sorted_pairs_one_set_each():
    fixed = parse_campaign(FIXED)
    assert fixed.sets == 2 and fixed.n_runs == 2 * 2
    assert fixed.fixed_sets == ((("ice.patches[0].length_m", 12.5), ("vehicle.C_r", 120e3)),
                                (("ice.patches[0].length_m", 5.0), ("vehicle.C_r", 100e3)))
    assert fixed.to_dict()["fixed_sets"] == [{"ice.patches[0].length_m": 12.5,
                                              "vehicle.C_r": 120e3},
                                             {"ice.patches[0].length_m": 5.0,
                                              "vehicle.C_r": 100e3}]
    # [ice] sets may say how many there are
    head = HEAD + ice(LENGTH, head="sets = 2\n")
    assert parse_campaign(FIXED.replace(HEAD + ice(LENGTH), head)) == fixed


def test_fixed_sets_round_trip_through_to_dict_and_a_reparse():
    fixed = parse_campaign(FIXED)
    again = campaign_from_data(fixed.to_dict())
    assert again == fixed and again.to_dict() == fixed.to_dict()
    assert again.spec_hash() == fixed.spec_hash()
    # and through the TOML a spec given as data is written as
    reread = parse_campaign(again.text)
    assert reread == fixed and tomllib.loads(again.text)["fixed_sets"] == fixed.to_dict()[
        "fixed_sets"]


def test_a_fixed_set_keeps_its_loop_seed_as_an_integer():
    looped = parse_campaign(BASE + "[loop.noise]\ne_m = 0.03\n[[fixed_sets]]\n"
                                   "'ice.patches[0].length_m' = 10\n'loop.seed' = 4294967295\n")
    seed = dict(looped.fixed_sets[0])[LOOP_SEED]
    assert seed == 2**32 - 1 and isinstance(seed, int)


# -- the documented fragments ---------------------------------------------------------------


DOC = (REPO / "docs" / "interfaces.md").read_text()
FRAGMENTS = re.findall(r"```toml fragment\n(.*?)```", DOC, flags=re.S)
TABLE_I = (REPO / "campaigns" / "paper-table1.toml").read_text()
PAPER = TABLE_I.replace("sets = 100", "#")  # sets chosen by the stages or given


def test_the_documented_fragments_parse_as_documented():
    failure, search, estimate, fixed = FRAGMENTS
    assert parse_campaign(TABLE_I + failure).failure == Failure(("departed", "spun"), 60.0)
    assert parse_campaign(PAPER + search).search == Search("mpc", "tpe", 200, 8, 7)
    assert parse_campaign(PAPER + estimate).estimate == EstimateSpec(
        "mpc", ("mpc", "esc"), "ce", 500, 0.1, 0.3, 5000, 7)
    rerun = parse_campaign(PAPER + "[loop.noise]\ne_m = 0.03\n" + fixed)
    assert rerun.sets == 2 and dict(rerun.fixed_sets[0])[LOOP_SEED] == 1234
    assert [name for name, _ in rerun.fixed_sets[1]] == [
        name for name, _ in rerun.random_parameters()]
    assert math.isclose(dict(rerun.fixed_sets[1])["ice.patches[2].length_m"], 15.0)
    assert isinstance(rerun, Campaign)
