"""Scenario S3 (paper Sec. V-C): the oncoming car, its prediction, the collision geometry, and
what the MPC and the ESC baseline do when it slides into the ego lane."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from drifteval.cli import app
from drifteval.control.base import Command
from drifteval.control.mpc.obstacle import path_accelerations, predict
from drifteval.scenario.road import Road, paper_road
from drifteval.scenario.scenarios import OtherVehicle, Scenario, make_scenario
from drifteval.sim import metrics
from drifteval.sim.closed_loop import read_trace, run
from drifteval.sim.other_vehicle import HumanDriver, initial_state
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500
from tests.helpers import double_track_state

runner = CliRunner()
L, W = LC500.body_length_m, LC500.body_width_m


class Parked:
    """An ego that brakes to a stop at once and stays there (out of the other car's way)."""

    name = "parked"
    u = np.array([0.0, 0.0, -2250.0, -2250.0, -1500.0, -1500.0])

    def init(self, scenario):
        return None

    def step(self, state, meas):
        return Command(self.u, self.u), state, {}

    def summary(self, state):
        return {}


def other_alone(**other):
    """The other car's trace with the ego parked near s = 70 m, far from it."""
    scenario = make_scenario("s3", other=other, s0_m=0.0, distance_m=900.0, max_time_s=22.0)
    outcome = run(scenario, Parked(), trace_every=1)
    assert outcome.status == "ok" and outcome.message.startswith("time limit"), outcome.message
    return outcome.trace, scenario


# -- the other car and its driver ---------------------------------------------------------------


def test_other_car_starts_in_its_lane_heading_against_the_road():
    sc = make_scenario("s3")
    x = initial_state(sc)
    assert x[dt.IE] == pytest.approx(sc.other.lane_e_m) and sc.other.lane_e_m > 0.0
    assert x[dt.ITHETA] == pytest.approx(np.pi)
    # both cars at their initial speeds would meet at the encounter point
    t_ego = (sc.other.encounter_s_m - sc.s0_m) / sc.v_ref_mps
    assert (x[dt.IS] - sc.other.encounter_s_m) / sc.other.v0_mps == pytest.approx(t_ego)
    X, Y = paper_road().frenet_to_xy(x[dt.IS], x[dt.IE])
    assert (x[dt.IX], x[dt.IY]) == pytest.approx((float(X), float(Y)))


def test_own_frame_is_the_road_driven_backwards():
    sc = make_scenario("s3")
    driver = HumanDriver(sc)
    x = initial_state(sc)
    own = driver.own_frame(x)
    assert own[dt.IS] == pytest.approx(sc.road.length_m - x[dt.IS])
    assert own[dt.IE] == pytest.approx(-sc.other.lane_e_m)  # its right lane
    assert own[dt.ITHETA] == pytest.approx(0.0, abs=1e-12)


@pytest.fixture(scope="module")
def slide():
    return other_alone()


def test_other_car_holds_its_lane_without_ice():
    trace, _ = other_alone(ice_mu=0.4)  # the "ice" patch as grippy as the snow
    before = trace[trace["other_s_m"] > 330.0]  # through the whole left-hand curve (ego frame)
    assert np.abs(before["other_e_m"] - 1.85).max() < 0.3
    assert before["other_panic"].max() == 0.0
    assert before["other_V_mps"].min() > 24.0


def test_other_car_slides_into_the_ego_lane_on_ice_and_steers_back(slide):
    trace, sc = slide
    o = sc.other
    on_road = trace[trace["other_s_m"] > o.ice_s_m]
    assert np.abs(on_road["other_e_m"] - o.lane_e_m).max() < 0.2  # before the ice: its lane
    e = trace["other_e_m"].to_numpy()
    i_min = int(np.argmin(e))
    assert e[i_min] < -1.0  # deep in the ego lane (e < 0)
    assert e[-1] > e[i_min] + 1.5  # steered back toward its lane afterwards
    # panic: from reaction_delay_s after both axles are on ice, braking, engine off
    t = trace["t_s"].to_numpy()
    both_on_ice = (trace[["mu_fl", "mu_fr", "mu_rl", "mu_rr"]].to_numpy() < 0.4).all(axis=1)
    panic = trace["other_panic"].to_numpy() > 0.5
    assert not both_on_ice.any()  # the ego's own wheels never see the other car's ice
    t_panic = t[np.argmax(panic)]
    s_other = trace["other_s_m"].to_numpy()
    # rear axle reaches the ice one wheelbase after the front, at about 25 m/s
    t_rear_on_ice = t[np.argmax(s_other <= o.ice_s_m - LC500.b)]
    assert t_panic == pytest.approx(t_rear_on_ice + o.reaction_delay_s, abs=0.08)
    assert (trace["other_brake_Nm"].to_numpy()[panic] < 0.0).all()
    assert trace["other_V_mps"].iloc[-1] < 0.6 * o.v0_mps  # braking


# -- prediction -----------------------------------------------------------------------------------


def test_prediction_of_a_braking_car_stops_instead_of_reversing():
    straight = Road(knots_s=(0.0, 1000.0), knots_kappa=(0.0, 0.0))
    for theta, sign in ((0.0, 1.0), (np.pi, -1.0)):  # along the road and oncoming
        x = double_track_state(vx=10.0, s=500.0, theta=theta, psi=theta)
        xdot = np.zeros(dt.NX)
        xdot[dt.IVX] = -5.0  # stops after 2 s, 10 m on
        xdot[dt.IS], xdot[dt.IE] = sign * 10.0, 0.0
        s, e, th = predict(straight, x, xdot, 0.12, 32)
        t = 0.12 * np.arange(33)
        travelled = sign * (s - 500.0)
        expected = np.where(t < 2.0, 10.0 * t - 2.5 * t**2, 10.0)
        np.testing.assert_allclose(travelled, expected, atol=1e-9)
        assert np.all(np.diff(travelled) >= -1e-12)
        np.testing.assert_allclose(e, 0.0, atol=1e-12)
        np.testing.assert_allclose(th, theta, atol=1e-12)


def test_prediction_keeps_a_lane_keeping_car_in_its_lane_on_a_curve():
    road = paper_road()
    kappa = 1.0 / 198.0  # on the left-hand arc 385-455 m
    V, e0, s0 = 25.0, 1.85, 450.0
    s_dot = -V / (1.0 - kappa * e0)
    x = double_track_state(vx=V, r=kappa * s_dot, s=s0, e=e0, theta=np.pi)
    xdot = np.zeros(dt.NX)
    xdot[dt.IS] = s_dot
    np.testing.assert_allclose(path_accelerations(road, x, xdot), 0.0, atol=1e-12)
    s, e, th = predict(road, x, xdot, 0.12, 10)  # stays on the arc
    np.testing.assert_allclose(e, e0, atol=1e-12)
    np.testing.assert_allclose(s, s0 + s_dot * 0.12 * np.arange(11), atol=1e-9)


def test_path_accelerations_agree_with_the_plant_along_a_slide():
    """The second derivatives of (s, e, theta) match finite differences of the plant's own
    path rates along a simulated trajectory of the sliding car."""
    import jax.numpy as jnp

    from drifteval.sim import plant

    sc = make_scenario("s3")
    road = sc.road
    env = plant.make_env(road, sc.other.friction())
    x = initial_state(sc)
    x[dt.IS] = sc.other.ice_s_m - 5.0  # on the ice, sliding
    u = np.array([-0.2, 0.0, -300.0, -300.0, -200.0, -200.0])

    def f(x):
        return np.asarray(dt.derivative(LC500, jnp.asarray(x), u,
                                        plant.kappa_at(env, x[dt.IS]),
                                        plant.wheel_mu(LC500, env, jnp.asarray(x))))

    xdot = f(x)
    h = 1e-4
    fd = (f(x + h * xdot)[[dt.IS, dt.IE, dt.ITHETA]]
          - f(x - h * xdot)[[dt.IS, dt.IE, dt.ITHETA]]) / (2 * h)
    np.testing.assert_allclose(path_accelerations(road, x, xdot), fd, rtol=1e-4, atol=1e-6)


# -- collision geometry ---------------------------------------------------------------------------


def box(X, Y, psi):
    return metrics.body_rectangle(double_track_state(X=X, Y=Y, psi=psi)[None], LC500)


def test_rectangle_clearance_of_known_geometry():
    A = box(0.0, 0.0, 0.0)
    cases = [
        (box(10.0, 0.0, 0.0), 10.0 - L),  # nose to nose
        (box(10.0, 0.0, np.pi), 10.0 - L),  # head on, oncoming
        (box(0.0, 3.0, 0.0), 3.0 - W),  # side by side
        (box(5.0, 3.0, 0.0), np.hypot(5.0 - L, 3.0 - W)),  # corner to corner
        (box(6.0, 0.0, np.pi / 2), 6.0 - L / 2 - W / 2),  # T-bone
    ]
    for B, expected in cases:
        assert metrics.rectangle_clearance(A, B)[0] == pytest.approx(expected)
        assert metrics.rectangle_clearance(B, A)[0] == pytest.approx(expected)
        assert not metrics.rectangles_overlap(A, B)[0]
    for B in (box(4.0, 0.0, 0.0), box(0.0, 1.5, 0.3), box(2.0, 2.0, np.pi / 4)):
        assert metrics.rectangles_overlap(A, B)[0]
        assert metrics.rectangle_clearance(A, B)[0] == 0.0


def test_separating_axis_needs_both_rectangles_axes():
    """Boxes whose axis-aligned bounds overlap but that do not touch: only B's own (rotated)
    edge normal separates them."""
    A = box(0.0, 0.0, 0.0)
    # B at 45 deg beyond A's front-left corner, its long side facing the corner
    c = np.array([L / 2, W / 2]) + (W / 2 + 0.3) * np.array([1.0, 1.0]) / np.sqrt(2.0)
    B = box(c[0], c[1], -np.pi / 4)
    assert not metrics.rectangles_overlap(A, B)[0]
    assert metrics.rectangle_clearance(A, B)[0] == pytest.approx(0.3)


def test_clearance_against_a_brute_force_oracle():
    rng = np.random.default_rng(5)
    n = 60
    A = metrics.body_rectangle(np.stack([
        double_track_state(psi=p) for p in rng.uniform(-np.pi, np.pi, n)]), LC500)
    B = metrics.body_rectangle(np.stack([
        double_track_state(X=x, Y=y, psi=p) for x, y, p in zip(
            rng.uniform(-7, 7, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n))]), LC500)
    got = metrics.rectangle_clearance(A, B)
    u = np.linspace(0.0, 1.0, 200, endpoint=False)[:, None]

    def boundary(P):  # (4 * 200, 2) points on the outline
        return np.concatenate([P[k] + u * (P[(k + 1) % 4] - P[k]) for k in range(4)])

    def inside(pts, P):  # points strictly inside convex CCW polygon P
        edges = np.roll(P, -1, axis=0) - P
        cross = edges[None, :, 0] * (pts[:, None, 1] - P[None, :, 1]) - edges[None, :, 1] * (
            pts[:, None, 0] - P[None, :, 0])
        return np.all(cross > 0.0, axis=1)

    for i in range(n):
        a, b = boundary(A[i]), boundary(B[i])
        overlap = inside(a, B[i]).any() or inside(b, A[i]).any()
        brute = 0.0 if overlap else np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))
        assert got[i] == pytest.approx(brute, abs=2e-2)
        assert metrics.rectangles_overlap(A[i:i + 1], B[i:i + 1])[0] == (got[i] == 0.0)


def test_collision_metrics_of_a_hand_made_pass():
    t = np.arange(5.0)
    ego = np.stack([double_track_state(X=10.0 * k, vx=10.0, e=-1.85, s=10.0 * k) for k in range(5)])
    close = np.stack([double_track_state(X=40.0 - 10.0 * k, Y=3.5, psi=np.pi, vx=10.0)
                      for k in range(5)])
    hit = np.stack([double_track_state(X=40.0 - 10.0 * k, Y=1.0, psi=np.pi, vx=10.0)
                    for k in range(5)])
    kw = dict(e_ref_m=-1.85, lane_half_width_m=1.85, abort_lat_err_m=20.0, left_edge_m=3.7,
              right_edge_m=-3.7, params=LC500)
    m = metrics.state_metrics(t, ego, X_other=close, **kw)
    assert m["collided"] is False and m["min_clearance_m"] == pytest.approx(3.5 - W)
    m = metrics.state_metrics(t, ego, X_other=hit, **kw)
    assert m["collided"] is True and m["min_clearance_m"] == 0.0
    alone = metrics.state_metrics(t, ego, **kw)
    assert alone["collided"] is False and np.isnan(alone["min_clearance_m"])


# -- scenario data ---------------------------------------------------------------------------------


@pytest.mark.parametrize("failure", ["raises", "nan"])
def test_a_failing_other_driver_ends_the_run_with_an_error_not_an_exception(monkeypatch, failure):
    """The other car's driver is a car's driver like the ego's controller: its failure is the
    run's status and message, at the instant it failed, with the rows up to it kept."""
    step = HumanDriver.step

    def failing(self, state, t, x, mu, u_applied):
        cmd, state, info = step(self, state, t, x, mu, u_applied)
        if t < 1.0 - 1e-9:
            return cmd, state, info
        if failure == "raises":
            raise RuntimeError("driver gave up")
        return Command(cmd.u_start, np.full(dt.NU, np.nan)), state, info

    monkeypatch.setattr(HumanDriver, "step", failing)
    out = run(make_scenario("s3", distance_m=100.0), Parked(), trace_every=1)
    assert out.status == "error" and out.metrics["status"] == "error"
    expected = ("other car's driver step failed at t = 1.00 s" if failure == "raises"
                else "other car's driver returned a non-finite command at t = 1.00 s")
    assert out.message.startswith(expected), out.message
    assert out.metrics["sim_time_s"] == pytest.approx(1.0)
    assert out.trace.t_s.iloc[-1] == pytest.approx(1.0)
    assert np.isfinite(out.trace[["other_s_m", "other_e_m"]].to_numpy()).all()


def test_s3_round_trips_and_validates():
    sc = make_scenario("s3", other={"ice_s_m": 480.0, "reaction_delay_s": 0.2})
    assert Scenario.from_dict(json.loads(json.dumps(sc.to_dict()))) == sc
    assert sc.patches == ()  # the ego drives on snow; the ice is the other car's
    assert sc.other.friction().patches[0].axle == "both"
    with pytest.raises(ValueError, match="brake_level"):
        OtherVehicle(brake_level=1.5)
    with pytest.raises(ValueError, match="beyond the road"):
        make_scenario("s3", s0_m=0.0, other={"encounter_s_m": 600.0})
    with pytest.raises(ValueError, match="past its ice"):
        make_scenario("s3", other={"ice_s_m": 568.0})  # it would start on the ice
    with pytest.raises(ValueError, match="needs an other vehicle"):
        Scenario(kind="s3", v_ref_mps=25.0, friction=sc.friction)
    with pytest.raises(ValueError, match="unknown other-vehicle"):
        make_scenario("s3", other={"delay": 0.2})


# -- closed loop -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mpc_s3():
    return run(make_scenario("s3"), "mpc", trace_every=5)


@pytest.fixture(scope="module")
def esc_s3():
    return run(make_scenario("s3"), "esc", trace_every=5)


@pytest.mark.slow
def test_mpc_avoids_the_oncoming_car_by_drifting_and_returns_to_its_lane(mpc_s3):
    m, trace = mpc_s3.metrics, mpc_s3.trace
    assert mpc_s3.status == "ok" and "reached" in mpc_s3.message
    assert m["collided"] is False and m["min_clearance_m"] > 0.0
    assert m["max_abs_beta_deg"] > 20.0  # the avoidance is a drift, not a lane change
    assert m["max_abs_lat_err_m"] > 2.0  # it left its lane to get past
    assert abs(trace["e_m"].iloc[-1] - (-1.85)) < 0.3  # and came back
    assert m["mpc_max_consecutive_fallbacks"] < 5


@pytest.mark.slow
def test_esc_is_blind_to_the_oncoming_car_and_hits_it(esc_s3):
    m = esc_s3.metrics
    assert esc_s3.status == "ok" and esc_s3.message.startswith("collision")
    assert m["collided"] is True and m["min_clearance_m"] == 0.0
    assert m["max_abs_lat_err_m"] < 0.3  # it kept its lane to the impact
    trace = esc_s3.trace
    assert trace["other_e_m"].iloc[-1] < 0.0  # where it was hit: in the ego lane


@pytest.mark.slow
def test_cli_simulate_s3_and_plot_snapshots(tmp_path):
    trace = tmp_path / "run.parquet"
    result = runner.invoke(app, ["simulate", "--scenario", "s3", "--controller", "esc",
                                 "--other-delay", "0.3", "--other-ice-s", "495",
                                 "--trace", str(trace), "--json"])
    assert result.exit_code == 0, result.output
    row = json.loads(result.stdout)
    assert row["scenario"] == "s3" and row["collided"] is True
    assert row["min_clearance_m"] == 0.0
    frame, sc = read_trace(trace)
    assert sc.other.reaction_delay_s == 0.3 and sc.other.ice_s_m == 495.0
    assert {"other_X_m", "other_psi_rad", "other_e_m", "clearance_m"} <= set(frame.columns)
    png = tmp_path / "s3.png"
    result = runner.invoke(app, ["plot", "snapshots", str(trace), "-o", str(png)])
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 20_000


def test_cli_rejects_bad_other_car_values(tmp_path):
    result = runner.invoke(app, ["simulate", "--scenario", "s3", "--other-brake", "2"])
    assert result.exit_code == 2 and "brake_level" in result.stderr
    assert "Traceback" not in result.output


def test_plot_snapshots_rejects_a_trace_without_another_car(tmp_path):
    from drifteval.sim.closed_loop import write_trace

    sc = make_scenario("s2", 25.0, distance_m=20.0)
    out = run(sc, Parked(), trace_every=1)
    path = write_trace(tmp_path / "s2.parquet", out.trace, sc)
    result = runner.invoke(app, ["plot", "snapshots", str(path), "-o", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "no other car" in result.stderr


# -- campaign --------------------------------------------------------------------------------------

S3_SPEC = """
[campaign]
name = "s3-mini"
seed = 7

[scenario]
kind = "s3"

[other]
ice_s_m = [495, 500]
reaction_delay_s = { uniform = [0.2, 0.3] }

[ice]
sets = 1

[grid]
controller = ["esc"]
v_ref_mps = [25]
"""


def test_s3_campaign_spec_expands_its_grid_with_seeded_draws():
    from drifteval.campaign.expand import expand, other_set
    from drifteval.campaign.spec import SpecError, parse_campaign

    camp = parse_campaign(S3_SPEC, "mini.toml")
    runs = expand(camp)
    assert camp.n_runs == len(runs) == 2
    others = [r.scenario.other for r in runs]
    assert sorted(o.ice_s_m for o in others) == [495.0, 500.0]
    delay = other_set(camp, 0)["reaction_delay_s"]
    assert 0.2 <= delay <= 0.3 and all(o.reaction_delay_s == delay for o in others)
    assert other_set(camp, 0) == other_set(parse_campaign(S3_SPEC, "again.toml"), 0)
    assert len({r.run_id for r in runs}) == 2
    s2 = parse_campaign(S3_SPEC.replace('kind = "s3"', 'kind = "s2"'), "mini.toml")
    assert s2.other == camp.other  # traffic on S2's road: the same oncoming car, drawn alike
    with pytest.raises(SpecError, match=r"\[other\]\.ice: unknown key"):
        parse_campaign(S3_SPEC.replace("ice_s_m =", "ice ="), "mini.toml")


@pytest.mark.slow
def test_s3_campaign_table_counts_collisions(tmp_path):
    spec = tmp_path / "mini.toml"
    spec.write_text(S3_SPEC)
    result = runner.invoke(app, ["run", str(spec), "--results", str(tmp_path), "--jobs", "1"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["table", str(tmp_path / "s3-mini"), "--format", "json"])
    assert result.exit_code == 0, result.output
    (row,) = json.loads(result.stdout)
    assert row["controller"] == "esc" and row["n_done"] == row["n_expected"] == 2
    assert row["n_collided"] == 2 and row["median_min_clearance_m"] == 0.0
    assert {"median_max_off_road_m", "n_beta_over_10deg", "n_ok", "n_failed"} <= set(row)
