"""Roads as data: presets, knots, knot files and segments; the scenario's lanes follow the road;
the controllers drive any road, and the MPC's road-edge penalty uses the road's edges."""

import json

import numpy as np
import pytest

from drifteval.control.base import Measurement
from drifteval.control.mpc import ocp as ocp_mod
from drifteval.control.mpc.controller import make_mpc
from drifteval.scenario import road as road_mod
from drifteval.scenario.road import (
    MIN_RADIUS_M,
    MOUNTAIN_DESIGN_SPEED_MPS,
    Road,
    RoadError,
    min_turn_radius_m,
    paper_road,
    read_knots_csv,
    road_columns,
    road_from_knots,
    road_from_segments,
    road_preset,
)
from drifteval.scenario.scenarios import OtherVehicle, Scenario, ScenarioError, make_scenario
from drifteval.sim import closed_loop
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500

FT_M = 0.3048


def _paper_segments():
    """The paper's road, read off its knots (kappa in units of 1/198 m), as segments."""
    segments = []
    knots = road_mod._PAPER_KNOTS
    for (s0, k0), (s1, k1) in zip(knots[:-1], knots[1:]):
        length = s1 - s0
        if k0 == k1 == 0.0:
            segments.append({"kind": "straight", "length_m": length})
        elif k0 == k1:
            segments.append({"kind": "arc", "length_m": length})
        elif k1 == 0.0:
            segments.append({"kind": "clothoid", "length_m": length, "to_straight": True})
        else:
            segments.append({"kind": "clothoid", "length_m": length, "to_radius_m": MIN_RADIUS_M,
                             "turn": "left" if k1 > 0.0 else "right"})
    return segments


def test_paper_road_given_as_segments_is_the_paper_road():
    segments = _paper_segments()
    assert segments[:3] == [
        {"kind": "straight", "length_m": 60.0},
        {"kind": "clothoid", "length_m": 65.0, "to_radius_m": 198.0, "turn": "right"},
        {"kind": "arc", "length_m": 60.0},
    ]
    built, paper = road_from_segments(segments), paper_road()
    assert built.name == "paper" and built == paper
    np.testing.assert_allclose(built.knots_s, paper.knots_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(built.knots_kappa, paper.knots_kappa, rtol=0, atol=1e-15)
    s = np.linspace(-10.0, 1010.0, 2041)
    np.testing.assert_allclose(built.heading(s), paper.heading(s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.column_stack(built.xy(s)), np.column_stack(paper.xy(s)),
                               rtol=0, atol=1e-9)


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


def test_straight_road_no_ice_both_controllers_hold_the_lane():
    """On a straight road of 3.35 m lanes the ego's lane centre is -1.675 m and the ESC and the
    MPC hold it within a few centimetres."""
    straight = road_from_knots([(0.0, 0.0), (400.0, 0.0)], lane_width_m=3.35, name="straight")
    sc = make_scenario("s2", 25.0, patches=(), road=straight, distance_m=150.0)
    assert sc.e_ref_m == pytest.approx(-1.675)
    for controller in ("esc", "mpc"):
        out = closed_loop.run(sc, controller)
        assert out.status == "ok", (controller, out.message)
        assert out.metrics["max_abs_lat_err_m"] < 0.03, controller
        assert np.abs(out.trace["e_m"] + 1.675).max() < 0.03, controller


def test_steady_state_steering_on_an_arc_is_the_single_track_one():
    """On a 100 m arc at 12 m/s (dry, mu = 1) the ESC settles on delta = L/R + K_us a_y, R and
    a_y those of its own path (the lane centre, 1.85 m outside the centreline), within a tenth of
    the understeer term (the tyres' curvature at 0.15 g adds about 5 % of it)."""
    arc = road_from_segments([{"kind": "arc", "length_m": 600.0, "radius_m": 100.0,
                               "turn": "left"}], name="circle")
    sc = make_scenario("s2", 12.0, patches=(), road=arc, distance_m=400.0, base_mu=1.0)
    out = closed_loop.run(sc, "esc")
    assert out.status == "ok", out.message
    late = out.trace[out.trace["s_m"] > 200.0]  # after the transients
    assert late["delta_rad"].std() < 1e-6  # steady
    radius = 100.0 - sc.e_ref_m
    a_y = late["V_mps"].mean() ** 2 / radius
    understeer = LC500.K_us * a_y
    expected = LC500.L / radius + understeer
    assert abs(late["delta_rad"].mean() - expected) < 0.1 * understeer


def _plan(road_width_m: float) -> tuple[np.ndarray, object, tuple]:
    """The MPC's first (cold) plan on a straight road of one lane each way of this width, from
    the lane centre reference pulled to e = -2.7 m (the car starts there, its circles 1.2 m
    beyond a 3.0 m road's edge); returns the plan, the MPC's params and its OCP's edges."""
    road = road_from_knots([(0.0, 0.0), (300.0, 0.0)], lane_width_m=road_width_m,
                           name=f"straight-{road_width_m:g}")
    sc = make_scenario("s2", 15.0, patches=(), road=road, distance_m=100.0, e_ref_m=-2.7)
    ctl = make_mpc(sc)
    state = ctl.init(sc)
    x, u = closed_loop.initial_state(sc), closed_loop.initial_input(sc)
    meas = Measurement(0.0, np.asarray(dt.to_single_track(sc.vehicle, x)), x, u)
    _, state, _ = ctl.step(state, meas)
    return state.Z, ctl.mp, state.solver.ocp.edges_m


def _circle_extent(Z, mp):
    """Per stage, the lowest and highest ``e`` any of the car's two circles reaches."""
    theta = Z[:, 7] - Z[:, 1]
    offs = np.array([mp.circle_offset_m, -mp.circle_offset_m])
    e_c = Z[:, 8, None] + offs[None, :] * np.sin(theta)[:, None]
    return e_c.min(axis=1) - mp.circle_radius_m, e_c.max(axis=1) + mp.circle_radius_m


def test_mpc_plan_keeps_inside_the_edges_of_its_road():
    """On a road of 3.0 m lanes (edges at +-3.0 m, not the paper's 3.7 m) the plan brings the car
    inside the edges against a reference that pulls it out: from 2 s ahead its circles stay
    within 5 cm of the edges (the edge penalty is soft); on 3.7 m lanes the same plan lies 0.5 m
    beyond -3.0 m, where the old fixed edges let every road's plan go. No recompilation."""
    Z, mp, edges = _plan(3.0)
    assert edges == (3.0, -3.0)
    lo, hi = _circle_extent(Z, mp)
    assert lo[0] < -4.0  # the start is far out
    assert np.all(lo[16:] > -3.05) and np.all(hi < 3.0)
    assert np.all(np.abs(Z[16:, 8]) < 3.0 - mp.circle_radius_m + 0.05)
    compiled = ocp_mod._compiled(mp.N, mp.sqp_lm_reg)["linearise"]._cache_size()
    Z_wide, mp, edges = _plan(3.7)
    assert edges == (3.7, -3.7)
    assert np.all(_circle_extent(Z_wide, mp)[0][16:] < -3.5)
    # the edges are data: the other road reuses the compiled linearisation
    assert ocp_mod._compiled(mp.N, mp.sqp_lm_reg)["linearise"]._cache_size() == compiled


def _keyed(err, key):
    text = str(err.value)
    return err.value.key == key and key in text and "\n" not in text


SEG_STRAIGHT = {"kind": "straight", "length_m": 50.0}
SEG_TO_R = {"kind": "clothoid", "length_m": 40.0, "to_radius_m": 200.0, "turn": "left"}
SEG_ARC = {"kind": "arc", "length_m": 40.0}


@pytest.mark.parametrize(
    "segments, key, words",
    [
        ([{"kind": "straight", "length_m": 0.0}], "segments[0].length_m", "> 0 m, got 0"),
        ([SEG_STRAIGHT, {"kind": "arc", "length_m": -5.0, "radius_m": 100.0, "turn": "left"}],
         "segments[1].length_m", "> 0 m, got -5"),
        ([{"kind": "arc", "length_m": 10.0, "radius_m": 20.0, "turn": "left"}],
         "segments[0].radius_m", "below the road minimum 30 m"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 10.0, "to_curvature_per_m": -0.05}],
         "segments[1].to_curvature_per_m", "radius 20 m"),
        ([SEG_STRAIGHT, SEG_TO_R, SEG_ARC, SEG_STRAIGHT], "segments[3].kind",
         "would make the curvature jump"),
        ([SEG_STRAIGHT, SEG_TO_R, {"kind": "arc", "length_m": 40.0, "radius_m": 150.0,
                                   "turn": "left"}], "segments[2].radius_m", "curvature jump"),
        ([SEG_STRAIGHT, SEG_ARC], "segments[1].radius_m", "needs radius_m and turn"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 40.0}], "segments[1].to_radius_m",
         "exactly one of"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 40.0, "to_radius_m": 200.0}],
         "segments[1].turn", "needs turn"),
        ([{"kind": "bend", "length_m": 40.0}], "segments[0].kind", "one of straight"),
        ([{"kind": "straight", "length": 40.0}], "segments[0].length", "not a key"),
        ([{"kind": "straight", "length_m": "40"}], "segments[0].length_m", "must be a number"),
    ],
)
def test_bad_segments_name_the_entry(segments, key, words):
    with pytest.raises(RoadError) as err:
        road_from_segments(segments)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


def test_radius_below_the_cars_turning_circle_is_refused():
    car = LC500.replace(delta_max=0.05)  # a car that cannot steer: L / tan(0.05) = 57 m
    assert min_turn_radius_m(car) == pytest.approx(car.L / np.tan(0.05))
    with pytest.raises(RoadError) as err:
        road_from_segments([{"kind": "arc", "length_m": 10.0, "radius_m": 40.0, "turn": "right"}],
                           vehicle=car)
    assert _keyed(err, "segments[0].radius_m") and "turning radius 57.29 m" in str(err.value)
    road = road_from_segments([{"kind": "arc", "length_m": 1000.0, "radius_m": 40.0,
                                "turn": "right"}])
    with pytest.raises(ScenarioError) as serr:  # the scenario checks its own car
        make_scenario("s2", 10.0, patches=(), road=road, vehicle=car)
    assert serr.value.field == "road" and "turning radius" in str(serr.value)


@pytest.mark.parametrize(
    "kwargs, key, words",
    [
        ({"lane_width_m": 2.0}, "lane_width_m", "in [2.5, 5] m, got 2.0"),
        ({"lane_width_m": 5.5}, "lane_width_m", "in [2.5, 5] m, got 5.5"),
        ({"n_lanes_each_way": 0}, "n_lanes_each_way", ">= 1"),
        ({"n_lanes_each_way": 1.5}, "n_lanes_each_way", "whole number"),
        ({"name": "paper"}, "name", "names the paper's road"),
        ({"name": "two words"}, "name", "letters, digits"),
    ],
)
def test_bad_layout_names_the_field(kwargs, key, words):
    for build in (lambda **kw: road_from_knots([(0.0, 0.0), (100.0, 0.0)], **kw),
                  lambda **kw: road_from_segments([SEG_STRAIGHT], **kw)):
        with pytest.raises(RoadError) as err:
            build(**kwargs)
        assert _keyed(err, key) and words in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "knots, key, words",
    [
        ([(0.0, 0.0)], "knots", "at least 2 knots"),
        ([(0.0, 0.0), ("a", 0.0)], "knots[1].s_m", "must be a number"),
        ([(0.0, 0.0), (10.0, float("nan"))], "knots[1].kappa_per_m", "must be finite"),
        ([(0.0, 0.0), (10.0, 0.0), (5.0, 0.0)], "knots[2].s_m", "increase strictly: 5 m after 10"),
        ([(0.0, 0.0), (10.0, 0.0), (10.0, 0.0)], "knots[2].s_m", "increase strictly"),
        ([(5.0, 0.0), (10.0, 0.0)], "knots[0].s_m", "at s = 0 m"),
        ([(0.0, 0.0), (10.0, 0.1)], "knots[1].kappa_per_m", "below the road minimum"),
    ],
)
def test_bad_knots_name_the_knot(knots, key, words):
    with pytest.raises(RoadError) as err:
        road_from_knots(knots)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "text, key, words",
    [
        ("s_m,kappa_per_m\n0,0\nten,0\n", "line 3.s_m", "'ten' is not a number"),
        ("s_m,kappa_per_m\n0,0\n10,inf\n", "line 3.kappa_per_m", "must be finite"),
        ("s_m,kappa_per_m\n0,0\n10,0\n8,0\n", "line 4.s_m", "8 m after 10 m"),
        ("s_m,kappa_per_m\n0,0\n10,0\n10,0.001\n", "line 4.s_m", "increase strictly"),
        ("s_m,kappa_per_m\n0,0\n", "knots", "has 1 knot(s)"),
        ("s_m,curvature\n0,0\n10,0\n", "header", "needs the columns s_m,kappa_per_m"),
    ],
)
def test_bad_knot_files_name_the_line(tmp_path, text, key, words):
    path = tmp_path / "road.csv"
    path.write_text(text)
    with pytest.raises(RoadError) as err:
        read_knots_csv(path)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


def test_knot_file_round_trip_and_missing_file(tmp_path):
    path = tmp_path / "road.csv"
    road = road_preset("mountain")
    rows = "\n".join(f"{s!r},{k!r}" for s, k in zip(road.knots_s, road.knots_kappa))
    path.write_text("s_m,kappa_per_m\n" + rows + "\n\n")
    again = road_from_knots(read_knots_csv(path), lane_width_m=road.lane_width_m, name="mountain")
    assert again == road and again.hash() == road.hash()
    assert road_from_knots(read_knots_csv(path)).name == "custom"
    with pytest.raises(RoadError) as err:
        read_knots_csv(tmp_path / "nowhere.csv")
    assert _keyed(err, "path") and "no road knots file" in str(err.value)


def test_road_hash_and_name():
    paper, mountain = road_preset("paper"), road_preset("mountain")
    assert len(paper.hash()) == 12 and paper.hash() != mountain.hash()
    assert paper.hash() == Road(knots_s=paper.knots_s, knots_kappa=paper.knots_kappa).hash()
    renamed = Road(**{**mountain.to_dict(), "name": "pass"})
    assert renamed.hash() == mountain.hash() and renamed != mountain  # the hash is the content
    assert road_columns(mountain) == {"road_name": "mountain", "road_hash": mountain.hash()}
    assert paper_road().replace(lane_width_m=3.0).name == "custom"
    with pytest.raises(RoadError) as err:
        road_preset("alps")
    assert _keyed(err, "preset") and "paper, mountain" in str(err.value)


def test_scenario_refuses_a_lane_the_road_has_not():
    with pytest.raises(ScenarioError) as err:
        make_scenario("s2", ego_lane=3)  # one lane each way: lanes 1 (ego) and 2 (oncoming)
    assert err.value.field == "ego_lane" and "[1, 2]" in str(err.value)
    with pytest.raises(ScenarioError) as err:
        make_scenario("s2", road="alps")
    assert err.value.field == "road"


def test_mountain_preset_is_the_40_mph_design_and_drivable():
    """The mountain road's sharpest curve is AASHTO's minimum for 40 mph at emax = 8 % (444 ft),
    its lanes 11 ft; the ESC at 40 mph on snow drives 300 m of it (two curves and a reverse
    curve) without leaving its lane."""
    mountain = road_preset("mountain")
    assert mountain.min_radius_m == pytest.approx(444.0 * FT_M, rel=1e-12)
    assert mountain.lane_width_m == pytest.approx(11.0 * FT_M, rel=1e-12)
    assert mountain.length_m >= 1000.0
    sides = {arc.side for arc in mountain.arcs() if arc.radius_m == pytest.approx(444 * FT_M)}
    assert sides == {"left", "right"} and len(mountain.arcs()) == 5
    assert MOUNTAIN_DESIGN_SPEED_MPS == pytest.approx(17.88, abs=0.01)
    sc = make_scenario("s2", MOUNTAIN_DESIGN_SPEED_MPS, patches=(), road=mountain,
                       distance_m=300.0)
    out = closed_loop.run(sc, "esc")
    assert out.status == "ok", out.message
    assert out.metrics["max_off_road_m"] == 0.0 and not out.metrics["departed"]
    assert out.metrics["max_abs_lat_err_m"] < 0.5
