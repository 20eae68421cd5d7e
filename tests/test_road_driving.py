"""The controllers drive any road: both hold the lane of a straight road, the ESC's steady
steering on an arc is the single-track one, the MPC's plan keeps inside the edges of its own
road (its road-edge penalty takes the road's edges as data), and the ESC drives the mountain
preset at its design speed without leaving its lane. Closed-loop runs of 100-400 m."""

import numpy as np
import pytest

from drifteval.control.base import Measurement
from drifteval.control.mpc import ocp as ocp_mod
from drifteval.control.mpc.controller import make_mpc
from drifteval.scenario.road import (
    MOUNTAIN_DESIGN_SPEED_MPS,
    road_from_knots,
    road_from_segments,
    road_preset,
)
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500

FT_M = 0.3048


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
    beyond -3.0 m, so the edges are the road's, not fixed ones. No recompilation."""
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
