"""What controllers believe, as campaign data: the believed car reaches the controller (its
factory, its init), the plant keeps the true car, the draws are paired per set, a spec
without [belief] keeps its runs, and bad beliefs are refused in one line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drifteval.campaign.expand import expand, iter_run_keys, run_id_of
from drifteval.campaign.launch import launch
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.campaign.store import CampaignStore
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.sim import closed_loop
from drifteval.vehicle.belief import BeliefError, believed_car, parse_change
from drifteval.vehicle.params import LC500
from tests.belief_plugins import make_constant

ROOT = Path(__file__).resolve().parents[1]

SPEC = """
[campaign]
name = "beliefs"
seed = 11

[scenario]
kind = "s2"
distance_m = {distance}

[ice]
sets = {sets}
mu = 0.1
patches = [ {{ axle = "front", start_m = 100, length_m = {{ uniform = [5, 15] }} }} ]
{belief}
{exact}
[grid]
controller = {arms}
v_ref_mps = [15, 20]
"""

BELIEF = """
[belief]
m = { relative = { uniform = [0.9, 1.1] } }
C_r = { relative = 0.8 }
a = { add = 0.05 }
"""


def spec(belief=BELIEF, exact="belief = {}", sets=3, distance=120, controller="esc",
         arms=None):
    """The campaign of SPEC: the arm ``controller`` and, unless ``exact`` is None, an arm
    "exact" of the same controller whose table holds ``exact``."""
    if arms is None:
        arms = [controller] + ([] if exact is None else ["exact"])
    table = "" if exact is None else f'[arms.exact]\ncontroller = "{controller}"\n{exact}\n'
    return parse_campaign(SPEC.format(belief=belief, exact=table, sets=sets, distance=distance,
                                      controller=controller, arms=json.dumps(arms)))


def scenario_of(run) -> dict:
    return json.loads(run.scenario_json)


def test_an_arm_that_believes_the_true_car_keeps_the_ids_of_a_spec_without_belief():
    plain = {(r.ice_set, r.v_ref_mps): r.run_id
             for r in expand(spec(belief="", exact="", arms=["exact"]))}
    with_belief = expand(spec())
    exact = {(r.ice_set, r.v_ref_mps): r.run_id for r in with_belief if r.arm_name == "exact"}
    assert exact == plain
    assert all("belief" not in scenario_of(r) for r in with_belief if r.arm_name == "exact")
    # a belief equal to the truth is no belief: the same ids as none at all
    unit = expand(spec(belief="[belief]\nm = { relative = 1.0 }\n", exact=None))
    none = expand(spec(belief="", exact=None))
    assert sorted(r.run_id for r in unit) == sorted(r.run_id for r in none)
    # and the believing arm's ids are new, each run id the hash of its configuration
    believing = [r for r in with_belief if r.arm_name != "exact"]
    assert not {r.run_id for r in believing} & set(plain.values())
    assert all(run_id_of(r.config()) == r.run_id for r in with_belief)
    assert sorted(k.run_id for k in iter_run_keys(spec())) == sorted(r.run_id for r in with_belief)


def test_a_set_believes_one_drawn_car_for_every_arm_speed_and_set_count():
    def believed(campaign):
        out = {}
        for r in expand(campaign):
            belief = scenario_of(r).get("belief")
            if belief is not None:
                out.setdefault(r.ice_set, set()).add(json.dumps(belief, sort_keys=True))
        return out

    three, five = believed(spec(sets=3)), believed(spec(sets=5))
    assert all(len(cars) == 1 for cars in five.values())  # both speeds, one car
    assert {i: three[i] for i in range(3)} == {i: five[i] for i in range(3)}
    cars = [json.loads(next(iter(five[i]))) for i in range(5)]
    factors = [car["m"] / LC500.m for car in cars]
    assert len(set(factors)) == 5 and all(0.9 <= f <= 1.1 for f in factors)
    for car in cars:  # the constant changes, b following a
        assert car["C_r"] == pytest.approx(0.8 * LC500.C_r)
        assert car["a"] == pytest.approx(LC500.a + 0.05)
        assert car["a"] + car["b"] == pytest.approx(LC500.a + LC500.b, abs=1e-12)


def test_the_controller_gets_the_believed_car_and_the_plant_keeps_the_true_one(tmp_path):
    campaign = spec(sets=2, controller="tests.belief_plugins:make_teller")
    launch(campaign, tmp_path, jobs=1)
    rows = CampaignStore(tmp_path / "beliefs").read_rows().to_pandas()
    assert len(rows) == 8 and set(rows["status"]) == {"ok"}
    for col in ("m", "C_r", "a", "b"):  # what the factory and init got is the row's belief
        assert (rows[f"told_factory_{col}"] == rows[f"belief_{col}"]).all()
        assert (rows[f"told_init_{col}"] == rows[f"belief_{col}"]).all()
    exact = rows[rows["arm"] == "exact"]
    assert (exact["belief_m"] == LC500.m).all() and (exact["belief_C_r"] == LC500.C_r).all()
    believing = rows[rows["arm"] != "exact"]
    assert (believing["belief_C_r"] == 0.8 * LC500.C_r).all()
    assert believing.groupby("ice_set")["belief_m"].nunique().eq(1).all()
    assert believing["belief_m"].nunique() == 2
    assert rows["vehicle_hash"].nunique() == 1  # one true car in every run


def _steady_yaw_rate(scenario):
    out = closed_loop.run(scenario, make_constant(scenario, delta=0.02, torque=250.0),
                          trace_every=1)
    window = out.trace[(out.trace.t_s > 5.0) & (out.trace.t_s < 7.0)]
    return window.V_mps.mean(), window.r_radps.mean(), out


def _linear_steady_state(car, V, delta=0.02):
    """The single-track steady yaw rate of a constant steer: r = V delta / (L + K_us V^2)."""
    return V * delta / (car.L + car.K_us * V * V)


def test_the_plant_drives_the_true_car_on_its_steady_arc():
    true = make_scenario("s2", 10.0, patches=(), distance_m=300)
    believing = true.replace(belief=believed_car(true.vehicle, {"C_r": ("relative", 0.5)}))
    V, r, out = _steady_yaw_rate(believing)
    assert r == pytest.approx(_linear_steady_state(true.vehicle, V), rel=0.03)
    assert abs(r / _linear_steady_state(believing.belief, V) - 1.0) > 0.2
    # the trace is the true car's, bit for bit: the belief reached no part of the plant
    assert out.trace.equals(_steady_yaw_rate(true)[2].trace)


def test_a_scenario_keeps_its_belief_through_its_json():
    sc = make_scenario("s2", 20.0).replace(belief=LC500.replace(m=2200.0))
    back = Scenario.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert back == sc and back.controller_view().vehicle.m == 2200.0
    assert back.controller_view().belief is None and sc.vehicle.m == LC500.m
    assert "belief" not in make_scenario("s2", 20.0).to_dict()


@pytest.mark.parametrize("text, parsed", [
    ("m=1.1", ("m", "relative", 1.1)), ("a+=0.05", ("a", "add", 0.05)),
    ("a-=0.05", ("a", "add", -0.05)), ("m:=1800", ("m", "value", 1800.0)),
])
def test_a_command_line_belief_reads_in_each_form(text, parsed):
    assert parse_change(text) == parsed


@pytest.mark.parametrize("changes, words", [
    ({"zz": ("relative", 1.0)}, "zz: is not a vehicle field"),
    ({"m": ("relative", 0.0)}, "m: a relative factor must be > 0, got 0"),
    ({"m": ("add", -3000.0)}, "the believed car's m would be -952"),
    ({"a": ("value", 3.0)}, "b would be -0.133 (b and a follow each other"),
    ({"a": ("add", 0.1), "b": ("add", 0.1)}, "must keep the wheelbase a + b = 2.867 m"),
    ({"steer_tau_s": ("add", -0.1)}, "steer_tau_s must be in [0, 10]"),
])
def test_a_belief_that_is_no_car_is_refused(changes, words):
    with pytest.raises(BeliefError, match=None) as err:
        believed_car(LC500, changes)
    assert words in str(err.value)


@pytest.mark.parametrize("belief, exact, key, words", [
    ("[belief]\nzz = { relative = 1.1 }\n", "", "[belief].zz", "unknown key; allowed in "
     "[belief]: m, I_z"),
    ("[belief]\nm = 1.1\n", "", "[belief].m", "must be one of { relative = F }, { add = D } or "
     "{ value = V }"),
    ("[belief]\nm = { relative = { uniform = [-0.5, 1] } }\n", "", "[belief].m",
     "a relative factor must be > 0 over the whole support"),
    ("[belief]\nm = { add = -3000 }\n", "", "[belief].m", "the believed car's m would be -952"),
    ("[belief]\na = { add = 0.05 }\nb = { add = 0.05 }\n", "", "[belief].a",
     "must keep the wheelbase"),
    ("[belief]\nm = { relative = [0.9, 1.1] }\n", "belief = {}", "[arms.exact].belief",
     "is refused while [belief] has grid axes (m)"),
    ("", "belief = { m = { relative = [0.9, 1.1] } }", "[arms.exact].belief.m",
     "a grid axis is a condition of every arm: put it in [belief]"),
    ("[vehicle]\nm = [1900, 2100]\n[belief]\nm = { value = 2000 }\n", "", "[belief].m",
     "{ value = V } is refused for a field [vehicle] varies"),
])
def test_a_bad_belief_in_a_spec_is_one_line_naming_the_key(belief, exact, key, words):
    exact = exact or None
    with pytest.raises(SpecError) as err:
        spec(belief=belief, exact=exact)
    text = str(err.value)
    assert f": {key}: " in text and words in text and "\n" not in text


def test_a_belief_grid_axis_is_a_condition_with_its_own_label():
    campaign = spec(belief="[belief]\nC_f = { relative = [0.75, 1.25] }\n", exact=None, sets=2)
    runs = expand(campaign)
    assert campaign.n_runs == len(runs) == 2 * 2 * 2
    assert {r.grid_point for r in runs} == {"belief.C_f=x0.75", "belief.C_f=x1.25"}
    for r in runs:
        factor = float(r.grid_point.rpartition("x")[2])
        assert scenario_of(r)["belief"]["C_f"] == pytest.approx(factor * LC500.C_f)


def test_simulate_takes_beliefs_and_refuses_bad_ones_in_one_line():
    cli = [sys.executable, "-m", "drifteval.cli", "simulate", "--scenario", "s2", "--speed",
           "20", "--json"]
    ok = subprocess.run([*cli, "--belief", "C_r=0.8", "--belief", "a+=0.05"], cwd=ROOT,
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    row = json.loads(ok.stdout)
    assert row["belief_C_r"] == pytest.approx(0.8 * LC500.C_r)
    assert row["belief_b"] == pytest.approx(LC500.b - 0.05)
    bad = subprocess.run([*cli, "--belief", "m=-1"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--belief m: a relative factor must be > 0, got -1" in bad.stderr
