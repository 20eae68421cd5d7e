"""Ice with a lateral extent: a patch on one wheel track gives split mu, full-width patches are
unchanged to the bit, and old patch dicts read and serialise as before."""

import dataclasses
import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drifteval import _precompiled
from drifteval.bench import plant as bench_plant
from drifteval.scenario.friction import (
    FULL_WIDTH_E_M,
    FrictionMap,
    IcePatch,
    mu_at_jax,
    paper_s2_patches,
    validate_on_road,
)
from drifteval.scenario.road import paper_road
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.sim import closed_loop, plant
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500 as P

MU_COLUMNS = ["mu_fl", "mu_fr", "mu_rl", "mu_rr"]
PATCH_S0, PATCH_LEN = 50.0, 40.0
OLD_FIELDS = ("axle", "start_m", "length_m", "mu")


def _scenario(*patches, **kw):
    return make_scenario("s2", 20.0, patches=tuple(patches), distance_m=150.0, **kw)


def _numeric(trace):
    return trace.select_dtypes(include=[np.number])


def _assert_traces_bit_equal(a, b):
    ta, tb = _numeric(a), _numeric(b)
    assert list(ta.columns) == list(tb.columns)
    assert ta.shape == tb.shape
    np.testing.assert_array_equal(ta.to_numpy().view(np.uint64), tb.to_numpy().view(np.uint64))


def _wheel_se_of_trace(trace, road):
    """Each recorded row's wheel ``(s, e)``, ``(n, 4)`` each, from the plant's own formulas."""
    x = np.zeros((len(trace), dt.NX))
    x[:, dt.IS], x[:, dt.IE], x[:, dt.ITHETA] = trace.s_m, trace.e_m, trace.theta_rad
    kappa = road.kappa(trace.s_m.to_numpy())
    ws, we = jax.vmap(partial(dt.wheel_se, P))(jnp.asarray(x), jnp.asarray(kappa))
    return np.asarray(ws), np.asarray(we)


def _on_patch_rows(trace):
    """Rows with all four wheels inside the patch's s range (0.5 m margin)."""
    s = trace.s_m
    return trace[(s > PATCH_S0 + P.b + 0.5) & (s < PATCH_S0 + PATCH_LEN - P.a - 0.5)]


# -- split mu in the closed loop -----------------------------------------------------------------


@pytest.fixture(scope="module")
def side_runs():
    return {
        side: closed_loop.run(_scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side=side)), "esc")
        for side in ("left", "right")
    }


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_patch_under_one_track_lowers_only_that_sides_wheels(side_runs, side):
    out = side_runs[side]
    assert out.status == "ok"
    on = _on_patch_rows(out.trace)
    assert len(on) >= 10  # about 2 s on the patch, a row every 0.1 s
    iced, dry = (["mu_fl", "mu_rl"], ["mu_fr", "mu_rr"])[:: 1 if side == "left" else -1]
    assert (on[iced] == 0.1).all().all(), on[iced]
    assert (on[dry] == 0.4).all().all(), on[dry]
    # before the patch and after it every wheel is on snow
    tr = out.trace
    off = tr[(tr.s_m < PATCH_S0 - P.a - 0.5) | (tr.s_m > PATCH_S0 + PATCH_LEN + P.b + 0.5)]
    assert len(off) > 0 and (off[MU_COLUMNS] == 0.4).all().all()


@pytest.mark.parametrize("side", ["left", "right"])
def test_trace_friction_is_the_host_map_at_each_wheels_s_and_e(side_runs, side):
    out = side_runs[side]
    sc = _scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side=side))
    ws, we = _wheel_se_of_trace(out.trace, sc.road)
    lane = dict(e_ref_m=sc.e_ref_m, lane_width_m=sc.road.lane_width_m)
    expect = np.column_stack([
        sc.friction.mu_at(ws[:, i], "front" if i < 2 else "rear", we[:, i], **lane)
        for i in range(4)
    ])
    np.testing.assert_array_equal(out.trace[MU_COLUMNS].to_numpy(), expect)
    # the wheels were where the sides say: left tracks above the lane centre, right below it
    assert np.all(we[:, [0, 2]] > sc.e_ref_m) and np.all(we[:, [1, 3]] < sc.e_ref_m)


def test_sides_follow_the_scenarios_lane_centre():
    """The closed loop resolves a side with the scenario's ``e_ref_m``: a car kept 0.95 m left of
    the road's right-lane centre has its right wheels at about -1.7 m, inside the right half of
    its own lane ([-2.75, -0.9) m) and outside that of the road's right lane ([-3.7, -1.85) m)."""
    sc = _scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side="right"), e_ref_m=-0.9)
    on = _on_patch_rows(closed_loop.run(sc, "esc").trace)
    assert len(on) >= 10
    assert (on[["mu_fr", "mu_rr"]] == 0.1).all().all()
    assert (on[["mu_fl", "mu_rl"]] == 0.4).all().all()


def test_host_controller_path_records_split_mu_too():
    """A host-side controller (the bench's lane keeper): the per-period host path and its trace."""
    sc = _scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side="left"))
    out = closed_loop.run(sc, bench_plant.LaneKeeper(sc))
    on = _on_patch_rows(out.trace)
    assert len(on) >= 5
    assert (on[["mu_fl", "mu_rl"]] == 0.1).all().all()
    assert (on[["mu_fr", "mu_rr"]] == 0.4).all().all()


@pytest.mark.parametrize(
    "band", [(-1.85 - 0.4, -1.85 + 0.4), (0.0, 3.7)], ids=["between-the-tracks", "oncoming-lane"]
)
def test_a_band_covering_neither_wheel_track_changes_nothing(band):
    base = closed_loop.run(_scenario(), "esc")
    banded = closed_loop.run(_scenario(IcePatch("both", PATCH_S0, PATCH_LEN, e_m=band)), "esc")
    _, we = _wheel_se_of_trace(banded.trace, paper_road())
    assert np.all((we < band[0]) | (we >= band[1]))  # the premise: no wheel entered the band
    _assert_traces_bit_equal(banded.trace, base.trace)
    for key, value in base.metrics.items():
        if key != "wall_time_s" and isinstance(value, float) and not np.isnan(value):
            assert banded.metrics[key] == value, key


# -- full-width patches: bit for bit what the by-s reading gives ---------------------------------


def test_full_width_closed_loop_is_bit_identical_to_the_by_s_reading(monkeypatch):
    """Table I's S2 (paper patches) through the device ESC and a host controller, with the plant
    reading friction by (s, e) and, recompiled, by s alone as before the lateral extent."""
    sc = make_scenario("s2", 25.0)
    assert all(p.full_width for p in sc.patches)

    def runs():
        host = bench_plant.LaneKeeper(sc)
        return [closed_loop.run(sc, "esc").trace, closed_loop.run(sc, host).trace]

    by_se = runs()
    left = _scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side="left"))
    try:
        with monkeypatch.context() as m:
            m.setattr(plant, "wheel_mu", plant.wheel_mu_by_s)
            m.setenv(_precompiled.ENV, "0")  # a stored program would not see the patch
            jax.clear_caches()  # retrace every jitted loop with the by-s reading
            _precompiled.clear()
            by_s = runs()
            # the by-s reading was live: it ignores the side, all four wheels are on the ice
            on = _on_patch_rows(closed_loop.run(left, "esc").trace)
            assert (on[MU_COLUMNS] == 0.1).all().all()
    finally:
        jax.clear_caches()
        _precompiled.clear()
    for a, b in zip(by_se, by_s):
        _assert_traces_bit_equal(a, b)
    assert (by_se[0][MU_COLUMNS] == 0.1).any().all()  # the ice did act on every wheel


def test_full_width_plant_is_bit_identical_to_the_by_s_reading():
    """plant.advance against the benchmark's by-s copy (the program plant.advance compiled to
    before patches had a lateral extent), 4 s through the bench's scenario."""
    p, road, env, x0 = bench_plant.bench_scenario()
    by_s = bench_plant._advance_by_s()
    u = jnp.asarray(bench_plant._lane_keeping_input(p, road, np.asarray(x0)))
    xa = xb = x0
    for _ in range(200):
        u_next = jnp.asarray(bench_plant._lane_keeping_input(p, road, np.asarray(xa)))
        xa = plant.advance(p, env, xa, u, u_next, 20)
        xb = by_s(p, env, xb, u, u_next, 20)
        u = u_next
        np.testing.assert_array_equal(np.asarray(xa).view(np.uint64),
                                      np.asarray(xb).view(np.uint64))


def test_full_width_wheel_mu_equals_by_s_for_any_state_nan_included():
    rng = np.random.default_rng(7)
    road = paper_road()
    patches = tuple(IcePatch(("front", "rear", "both")[i % 3], float(rng.uniform(0, 900)),
                             float(rng.uniform(1, 30)), float(rng.uniform(0.05, 1.0)))
                    for i in range(8))
    env = plant.make_env(road, FrictionMap(0.4, patches))
    x = np.zeros((400, dt.NX))
    x[:, dt.IS] = rng.uniform(-10, 1000, 400)
    x[:, dt.IE] = rng.uniform(-20, 20, 400)
    x[:, dt.ITHETA] = rng.uniform(-np.pi, np.pi, 400)
    x[::37, dt.IE] = np.nan  # a diverged state: the lateral test must not drop the patch
    a = jax.vmap(partial(plant.wheel_mu, P, env))(jnp.asarray(x))
    b = jax.vmap(partial(plant.wheel_mu_by_s, P, env))(jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.any(np.asarray(a) < 0.4)


def test_a_band_over_the_whole_road_is_the_full_width_patch():
    road = paper_road()
    whole = (road.right_edge_m, road.left_edge_m)
    full = closed_loop.run(_scenario(IcePatch("both", PATCH_S0, PATCH_LEN)), "esc")
    band = closed_loop.run(_scenario(IcePatch("both", PATCH_S0, PATCH_LEN, e_m=whole)), "esc")
    _assert_traces_bit_equal(band.trace, full.trace)
    assert (_on_patch_rows(full.trace)[MU_COLUMNS] == 0.1).all().all()


def test_the_other_cars_full_width_map_reads_as_before():
    sc = make_scenario("s3")
    env = plant.make_env(sc.road, sc.other.friction(sc.friction.base_mu), e_ref_m=sc.e_ref_m)
    arrays = env.friction
    assert float(arrays.e_lo[0]) == -FULL_WIDTH_E_M and float(arrays.e_hi[0]) == FULL_WIDTH_E_M
    patch = sc.other.ice_patch
    x = np.zeros(dt.NX)
    x[dt.IE] = sc.other.lane_e_m
    for s in np.linspace(patch.start_m - 5.0, patch.end_m + 5.0, 41):
        xs = jnp.asarray(x).at[dt.IS].set(s)
        np.testing.assert_array_equal(plant.wheel_mu(P, env, xs), plant.wheel_mu_by_s(P, env, xs))


# -- the wheel's lateral position ------------------------------------------------------------------


@pytest.mark.parametrize("s_cg, tol", [(20.0, 1e-9), (90.0, 0.01)], ids=["straight", "arc"])
def test_wheel_se_is_where_the_wheel_is(s_cg, tol):
    """Against the wheel's global position projected onto the centreline: exact on a straight,
    within ``kappa x_i^2 / 2`` (6 mm at 198 m) on the arc."""
    road = paper_road()
    e_cg, theta = -1.6, 0.15
    X, Y = road.frenet_to_xy(s_cg, e_cg)
    psi = float(road.heading(s_cg)) + theta
    xi, yi = (np.asarray(v) for v in dt.wheel_positions(P))
    Xw = X + xi * np.cos(psi) - yi * np.sin(psi)
    Yw = Y + xi * np.sin(psi) + yi * np.cos(psi)
    s_true, e_true = road.xy_to_frenet(Xw, Yw)
    x = jnp.zeros(dt.NX).at[dt.IS].set(s_cg).at[dt.IE].set(e_cg).at[dt.ITHETA].set(theta)
    ws, we = dt.wheel_se(P, x, float(road.kappa(s_cg)))
    np.testing.assert_allclose(np.asarray(we), e_true, atol=tol, rtol=0)
    np.testing.assert_allclose(np.asarray(ws), s_true, atol=tol, rtol=0)
    np.testing.assert_array_equal(np.asarray(ws), np.asarray(dt.wheel_s(P, x, road.kappa(s_cg))))
    assert np.all(np.asarray(we)[[0, 2]] > np.asarray(we)[[1, 3]])  # left wheels at larger e


# -- host and jax agree ----------------------------------------------------------------------------


def test_host_mu_at_matches_mu_at_jax_with_bands():
    rng = np.random.default_rng(3)
    lane = dict(e_ref_m=-1.85, lane_width_m=3.7)
    patches = (
        IcePatch("both", 10.0, 30.0, 0.1, side="left"),
        IcePatch("front", 20.0, 10.0, 0.2, side="right"),
        IcePatch("rear", 0.0, 50.0, 0.3, e_m=(-0.5, 1.5)),
        IcePatch("both", 35.0, 10.0, 0.05),
    )
    fmap = FrictionMap(0.4, patches)
    arrays = fmap.to_arrays(**lane)
    s = np.concatenate([rng.uniform(-5, 55, 3000), [p.start_m for p in patches],
                        [p.end_m for p in patches]])
    e = rng.uniform(-4, 4, s.size)
    e[: 4 * 6] = np.repeat([-1.85, 0.0, -3.7, -0.5, 1.5, 1.0], 4)  # band edges
    f = jax.jit(mu_at_jax)
    for front, axle in ((1.0, "front"), (0.0, "rear")):
        got = np.asarray(f(arrays, jnp.asarray(s), front, jnp.asarray(e)))
        np.testing.assert_array_equal(got, fmap.mu_at(s, axle, e, **lane))
        # without e: by axle, every patch over the full width, as before
        np.testing.assert_array_equal(np.asarray(f(arrays, jnp.asarray(s), front)),
                                      fmap.mu_at(s, axle))
    # a left-track patch: left of the lane centre iced, right of it not
    assert fmap.mu_at(15.0, "rear", -1.0, **lane) == 0.1
    assert fmap.mu_at(15.0, "rear", -2.7, **lane) == 0.4
    assert fmap.mu_at(15.0, "rear", 0.0, **lane) == 0.3  # outside the lane: the band e_m only


def test_sides_follow_the_lane_passed_to_make_env():
    road = paper_road()
    fmap = FrictionMap(0.4, (IcePatch("both", 0.0, 10.0, side="right"),))
    ego = plant.make_env(road, fmap).friction  # default: the road's right-lane centre
    assert (float(ego.e_lo[0]), float(ego.e_hi[0])) == (-3.7, -1.85)
    other = plant.make_env(road, fmap, e_ref_m=road.oncoming_lane_m).friction
    assert (float(other.e_lo[0]), float(other.e_hi[0])) == (0.0, 1.85)


# -- serialisation -------------------------------------------------------------------------------


def test_old_patch_dicts_round_trip_and_serialise_as_before():
    patches = (*paper_s2_patches(), IcePatch("rear", 415.0, 12.5, 0.15), IcePatch("both", 1, 2))
    for p in patches:
        old = {name: getattr(p, name) for name in OLD_FIELDS}  # asdict before side / e_m
        assert p.to_dict() == old and list(p.to_dict()) == list(OLD_FIELDS)
        assert {k: v for k, v in dataclasses.asdict(p).items() if k in OLD_FIELDS} == old
        assert IcePatch(**old) == p and IcePatch(**json.loads(json.dumps(old))) == p
        assert IcePatch(**old).side == "full" and IcePatch(**old).e_m is None


def test_new_patch_dicts_round_trip():
    for p in (IcePatch("both", 50.0, 40.0, side="left"), IcePatch("front", 5.0, 1.0, 0.2, "right"),
              IcePatch("rear", 0.0, 3.0, e_m=(-1.0, 0.5))):
        d = p.to_dict()
        assert ("side" in d) == (p.side != "full") and ("e_m" in d) == (p.e_m is not None)
        back = IcePatch(**json.loads(json.dumps(d)))
        assert back == p and hash(back) == hash(p)
    assert IcePatch("rear", 0.0, 3.0, e_m=[-1, 0.5]).e_m == (-1.0, 0.5)


def test_scenario_json_keeps_old_patch_dicts_and_carries_sides():
    """Run ids hash the scenario's JSON: a full-width patch must serialise as its four fields
    (``Scenario.to_dict`` writes ``IcePatch.to_dict``), a side must survive the round trip."""
    d = make_scenario("s2", 25.0).to_dict()
    assert d["friction"]["patches"] == [
        {name: getattr(p, name) for name in OLD_FIELDS} for p in paper_s2_patches()
    ]
    split = _scenario(IcePatch("both", PATCH_S0, PATCH_LEN, side="left"))
    back = Scenario.from_dict(json.loads(json.dumps(split.to_dict())))
    assert back.patches == split.patches and back.patches[0].side == "left"


# -- validation ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field, shown",
    [
        (dict(side="middle"), "side", "'middle'"),
        (dict(side="LEFT"), "side", "'LEFT'"),
        (dict(e_m=(1.0, 1.0)), "e_m", "(1.0, 1.0)"),
        (dict(e_m=(2.0, -1.0)), "e_m", "(2.0, -1.0)"),
        (dict(e_m=(float("nan"), 1.0)), "e_m", "nan"),
        (dict(e_m=(0.0, float("inf"))), "e_m", "inf"),
        (dict(e_m=(0.0,)), "e_m", "(0.0,)"),
        (dict(e_m="wide"), "e_m", "'wide'"),
        (dict(side="left", e_m=(0.0, 1.0)), "side or e_m", "'left'"),
    ],
)
def test_patch_rejects_bad_lateral_extents(kwargs, field, shown):
    with pytest.raises(ValueError) as err:
        IcePatch("both", 0.0, 10.0, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg and field in msg and shown in msg, msg


def test_sides_need_the_lane_to_become_bands():
    fmap = FrictionMap(0.4, (IcePatch("both", 0.0, 10.0, side="left"),))
    with pytest.raises(ValueError, match="side 'left' needs the ego lane"):
        fmap.to_arrays()
    with pytest.raises(ValueError, match="side 'left' needs the ego lane"):
        fmap.mu_at(5.0, "front", -1.0)
    with pytest.raises(ValueError, match="lane_width_m"):
        fmap.to_arrays(e_ref_m=-1.85, lane_width_m=0.0)
    fmap.to_arrays(e_ref_m=-1.85, lane_width_m=3.7)  # with the lane: fine
    FrictionMap(0.4, (IcePatch("both", 0.0, 10.0, e_m=(-1.0, 0.0)),)).to_arrays()  # no lane needed


def test_bands_must_lie_on_the_road():
    road = paper_road()  # edges at -3.7 and +3.7 m, 1000 m long
    validate_on_road([IcePatch("both", 0.0, 10.0, e_m=(-3.7, 3.7))], road)
    sides = [IcePatch("both", 0.0, 10.0, side="left"), IcePatch("rear", 1.0, 2.0, side="right")]
    validate_on_road(sides, road)
    for patch in (IcePatch("both", 10.0, 5.0, e_m=(3.0, 4.0)),  # past the left edge
                  IcePatch("both", 10.0, 5.0, e_m=(-5.0, -4.0)),  # wholly beyond the right edge
                  IcePatch("both", 10.0, 5.0, e_m=(-3.71, 0.0))):
        with pytest.raises(ValueError) as err:
            validate_on_road([patch], road)
        msg = str(err.value)
        assert "e_m" in msg and "edges" in msg and "\n" not in msg, msg
    # a side's band is the ego lane's half: off the road if the lane centre is too near an edge
    with pytest.raises(ValueError, match="side 'right' covers e from -4.55 to -2.7 m"):
        validate_on_road([IcePatch("both", 10.0, 5.0, side="right")], road, e_ref_m=-2.7)
    with pytest.raises(ValueError, match="not on the road"):
        validate_on_road([IcePatch("both", 995.0, 10.0, side="left")], road)
    with pytest.raises(ValueError, match="not on the road"):
        FrictionMap(0.4, (IcePatch("both", -1.0, 10.0, e_m=(0.0, 1.0)),)).validate_on_road(road)
