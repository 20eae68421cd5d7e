"""A scenario's lanes and traffic follow its road: the lane centres are half a lane width either
side of the centreline (the ego in the lane it is given), an oncoming car may drive in any
scenario, a lane the road has not is refused, and the paper's road given by name keeps every
scenario's JSON (hashed into run ids) as it is without."""

import json

import pytest

from drifteval.scenario.road import (
    paper_road,
    road_columns,
    road_from_knots,
    road_preset,
)
from drifteval.scenario.scenarios import OtherVehicle, Scenario, ScenarioError, make_scenario


def test_the_paper_preset_keeps_every_run_id():
    """to_dict (hashed into run ids) is the same with the paper road given by name or not, and has
    no key the paper's scenarios did not have."""
    for kind in ("s1", "s2", "s3"):
        plain, named = make_scenario(kind), make_scenario(kind, road=road_preset("paper"))
        assert json.dumps(plain.to_dict()) == json.dumps(named.to_dict())
        assert make_scenario(kind, road="paper").to_dict() == plain.to_dict()
        d = plain.to_dict()
        assert set(d["road"]) == {"knots_s", "knots_kappa", "lane_width_m", "n_lanes_each_way"}
        assert "ego_lane" not in d and d["e_ref_m"] == -1.85
    s2 = make_scenario("s2", 25.0)
    assert s2.to_dict() == make_scenario("s2", 25.0, road=road_preset("paper")).to_dict()
    assert make_scenario("s3").other.lane_e_m == 1.85
    assert Scenario.from_dict(s2.to_dict()) == s2
    assert road_columns(s2.road) == {"road_name": "paper", "road_hash": paper_road().hash()}
    assert road_columns(s2.to_dict()["road"]) == road_columns(s2.road)


def test_lanes_follow_the_road():
    mountain = road_preset("mountain")
    sc = make_scenario("s3", road=mountain)
    assert sc.e_ref_m == pytest.approx(-0.5 * mountain.lane_width_m)
    assert sc.other.lane_e_m == pytest.approx(0.5 * mountain.lane_width_m)
    back = Scenario.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert back == sc and back.road.name == "mountain"
    # a new road moves the lane centres that were the old road's
    moved = make_scenario("s3").replace(road=mountain)
    assert moved.e_ref_m == sc.e_ref_m and moved.other.lane_e_m == sc.other.lane_e_m
    # two lanes each way: the ego in the inner lane of its direction
    four = road_from_knots([(0.0, 0.0), (1000.0, 0.0)], n_lanes_each_way=2, name="four-lane")
    inner = make_scenario("s2", road=four, ego_lane=2)
    assert inner.e_ref_m == pytest.approx(-1.85) and inner.to_dict()["ego_lane"] == 2
    assert make_scenario("s2", road=four).e_ref_m == pytest.approx(-3 * 1.85)
    assert Scenario.from_dict(inner.to_dict()) == inner


def test_an_oncoming_car_in_any_scenario():
    for kind in ("s1", "s2"):
        sc = make_scenario(kind, other={"ice_mu": 0.4})  # traffic on snow, no ice for it either
        assert isinstance(sc.other, OtherVehicle) and sc.kind == kind
        assert sc.to_dict()["other"]["lane_e_m"] == 1.85
        assert Scenario.from_dict(sc.to_dict()) == sc
        assert make_scenario(kind).other is None


def test_scenario_refuses_a_lane_the_road_has_not():
    with pytest.raises(ScenarioError) as err:
        make_scenario("s2", ego_lane=3)  # one lane each way: lanes 1 (ego) and 2 (oncoming)
    assert err.value.field == "ego_lane" and "[1, 2]" in str(err.value)
    with pytest.raises(ScenarioError) as err:
        make_scenario("s2", road="alps")
    assert err.value.field == "road"
