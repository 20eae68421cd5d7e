"""Scenarios as data: the paper's S1/S2 values, serialisation, validation at the boundary."""

import dataclasses
import json
import re

import numpy as np
import pytest

from drifteval.scenario.friction import FrictionMap, IcePatch, paper_s2_patches
from drifteval.scenario.road import paper_road
from drifteval.scenario.scenarios import Scenario, make_scenario


def test_paper_defaults():
    s1, s2 = make_scenario("s1"), make_scenario("s2")
    assert (s1.v_ref_mps, s2.v_ref_mps) == (32.0, 25.0)
    assert s1.friction == FrictionMap(base_mu=0.4, patches=())
    assert s2.friction == FrictionMap(base_mu=0.4, patches=paper_s2_patches())
    assert [(p.axle, p.start_m, p.length_m, p.mu) for p in s2.patches] == [
        ("front", 147.0, 10.0, 0.1), ("rear", 415.0, 10.0, 0.1), ("both", 600.0, 10.0, 0.1)]
    for sc in (s1, s2):
        assert sc.distance_m == 800.0 and sc.abort_lat_err_m == 20.0
        assert sc.e_ref_m == pytest.approx(sc.road.e_ref_m) == -1.85
        assert sc.control_period_s == 0.02 and sc.s0_m == 0.0
        assert sc.initial_speed_mps == sc.v_ref_mps  # starts at V_ref
        assert sc.road == paper_road()


def test_patches_replace_or_remove():
    assert make_scenario("s2", 15.0, patches=()).patches == ()
    one = (IcePatch("rear", 300.0, 12.0),)
    assert make_scenario("s2", patches=one).patches == one
    assert make_scenario("s1", patches=one).patches == one  # a campaign may put ice on S1


def test_round_trip_through_json():
    rng = np.random.default_rng(7)  # a campaign's seeded patch set: plain values
    patches = tuple(IcePatch(axle, float(rng.uniform(100, 700)), float(rng.uniform(5, 15)))
                    for axle in ("front", "rear", "both"))
    sc = make_scenario("s2", 20.0, patches=patches, distance_m=700.0, v0_mps=18.0)
    back = Scenario.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert back == sc and hash(back) == hash(sc)
    assert dataclasses.replace(sc, v_ref_mps=15.0).v_ref_mps == 15.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(kind="s9"), "kind"),
        (dict(kind="s2", v_ref_mps=-3.0), "v_ref_mps"),
        (dict(kind="s2", v_ref_mps=0.0), "v_ref_mps"),
        (dict(kind="s2", v_ref_mps=float("nan")), "v_ref_mps"),
        (dict(kind="s2", patches=(IcePatch("rear", 995.0, 10.0),)), "not on the road"),
        (dict(kind="s2", distance_m=2000.0), "s0_m + distance_m"),
        (dict(kind="s2", control_period_s=0.0125), "control_period_s"),
        (dict(kind="s2", e_ref_m=-5.0), "e_ref_m"),
        (dict(kind="s2", abort_lat_err_m=0.0), "abort_lat_err_m"),
        (dict(kind="s2", wind_mps=3.0), "wind_mps"),
    ],
)
def test_bad_values_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        make_scenario(**kwargs)


def test_unknown_field_in_dict():
    data = make_scenario("s1").to_dict() | {"colour": "red"}
    with pytest.raises(ValueError, match="colour"):
        Scenario.from_dict(data)
