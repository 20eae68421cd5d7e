"""Geometry of a road given by its curvature (drifteval.scenario.road), on the paper's road:
its layout, a continuous and bounded curvature, heading and position as the integrals of
curvature, a straight road and a circle in closed form, the Frenet projection round trip, the
edges a lane width from the centre, the same curvature under jit."""

import numpy as np
import pytest

from drifteval.scenario.road import MIN_RADIUS_M, Road, kappa_at, paper_road


@pytest.fixture(scope="module")
def road():
    return paper_road()


def test_layout(road):
    assert road.length_m >= 900.0
    assert road.right_edge_m == pytest.approx(-3.7)
    assert road.left_edge_m == pytest.approx(3.7)
    assert road.e_ref_m == pytest.approx(-1.85)
    assert road.oncoming_lane_m == pytest.approx(1.85)
    assert road.min_radius_m == pytest.approx(198.0)


def test_curvature_continuous_and_bounded(road):
    tab = road.table()
    assert np.max(np.diff(tab.s)) <= 0.5
    # Steepest clothoid: 1/198 per 60 m; adjacent samples may differ by no more than that slope.
    max_slope = (1.0 / MIN_RADIUS_M) / 60.0
    assert np.max(np.abs(np.diff(tab.kappa))) <= max_slope * np.max(np.diff(tab.s)) + 1e-15
    assert np.max(np.abs(tab.kappa)) <= 1.0 / 198.0 + 1e-12
    s_fine = np.linspace(-50.0, road.length_m + 50.0, 20001)
    assert np.max(np.abs(road.kappa(s_fine))) <= 1.0 / 198.0 + 1e-12


def test_curve_directions_at_s2_patches(road):
    # Front patch on a right-hand arc, rear and both-axle patches on left-hand arcs.
    assert road.kappa(147.0) < 0.0
    assert road.kappa(415.0) > 0.0
    assert road.kappa(600.0) > 0.0
    # Each patch lies on the constant-radius part, 10 m long.
    for start in (147.0, 415.0, 600.0):
        k = road.kappa(np.linspace(start, start + 10.0, 11))
        assert np.allclose(np.abs(k), 1.0 / 198.0)


def test_heading_is_integral_of_curvature(road):
    s = np.linspace(0.0, road.length_m, 200001)  # 5 mm steps
    k = np.interp(s, road.knots_s, road.knots_kappa)
    psi_cumsum = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))])
    assert np.max(np.abs(road.heading(s) - psi_cumsum)) < 1e-9
    tab = road.table()
    assert tab.psi[0] == 0.0 and tab.X[0] == 0.0 and tab.Y[0] == 0.0
    assert np.allclose(tab.psi, road.heading(tab.s), atol=1e-12)


def test_position_consistent_with_heading(road):
    s = np.linspace(1.0, road.length_m - 1.0, 5001)
    h = 1e-3
    x_plus, y_plus = road.xy(s + h)
    x_minus, y_minus = road.xy(s - h)
    psi = road.heading(s)
    assert np.max(np.abs((x_plus - x_minus) / (2 * h) - np.cos(psi))) < 1e-4
    assert np.max(np.abs((y_plus - y_minus) / (2 * h) - np.sin(psi))) < 1e-4


def test_positions_match_independent_fine_integration(road):
    s = np.linspace(0.0, road.length_m, 100001)  # 1 cm steps, trapezoid
    psi = road.heading(s)
    ds = np.diff(s)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(psi[1:]) + np.cos(psi[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(psi[1:]) + np.sin(psi[:-1])) * ds)])
    xr, yr = road.xy(s)
    assert np.max(np.hypot(xr - x, yr - y)) < 1e-5


def test_straight_road_is_the_x_axis():
    straight = Road(knots_s=(0.0, 500.0), knots_kappa=(0.0, 0.0))
    x, y = straight.frenet_to_xy(np.array([10.0, 250.0]), np.array([2.0, -3.0]))
    assert np.allclose(x, [10.0, 250.0]) and np.allclose(y, [2.0, -3.0])


def test_constant_curvature_road_is_a_circle():
    radius = 198.0
    circle = Road(knots_s=(0.0, 600.0), knots_kappa=(1.0 / radius, 1.0 / radius))
    s = np.linspace(0.0, 600.0, 301)
    x, y = circle.xy(s)
    # Left-hand circle from the origin heading +X: centre at (0, R).
    assert np.max(np.abs(np.hypot(x, y - radius) - radius)) < 1e-9
    # Positive e is towards the centre of a left-hand curve.
    xe, ye = circle.frenet_to_xy(s, np.full_like(s, 5.0))
    assert np.allclose(np.hypot(xe, ye - radius), radius - 5.0, atol=1e-9)


def test_projection_round_trip(road):
    rng = np.random.default_rng(0)
    s = rng.uniform(5.0, 990.0, 2000)
    e = rng.uniform(-20.0, 20.0, 2000)
    x, y = road.frenet_to_xy(s, e)
    s_back, e_back = road.xy_to_frenet(x, y)
    assert np.max(np.abs(s_back - s)) < 1e-3
    assert np.max(np.abs(e_back - e)) < 1e-3
    # Shapes are preserved.
    s2, e2 = road.xy_to_frenet(x.reshape(40, 50), y.reshape(40, 50))
    assert s2.shape == (40, 50) and e2.shape == (40, 50)


def test_edges_are_lane_width_from_centre(road):
    outline = road.edges_xy(step_m=5.0)
    assert np.allclose(np.hypot(*(outline.left - outline.centre).T), 3.7)
    assert np.allclose(np.hypot(*(outline.right - outline.centre).T), 3.7)
    _, e_left = road.xy_to_frenet(outline.left[:, 0], outline.left[:, 1])
    _, e_right = road.xy_to_frenet(outline.right[:, 0], outline.right[:, 1])
    assert np.allclose(e_left, 3.7, atol=1e-6) and np.allclose(e_right, -3.7, atol=1e-6)


def test_kappa_in_jit_matches_numpy(road):
    import jax
    import jax.numpy as jnp

    s = np.linspace(-20.0, road.length_m + 20.0, 4001)
    expected = road.kappa(s)
    fn = road.kappa_fn()
    assert np.allclose(np.asarray(jax.jit(fn)(jnp.asarray(s))), expected, rtol=0, atol=1e-15)
    got = np.asarray(jax.jit(road.kappa)(jnp.asarray(s)))
    assert np.allclose(got, expected, rtol=0, atol=1e-15)
    knots_s, knots_k = jnp.asarray(road.knots_s), jnp.asarray(road.knots_kappa)
    out = jax.jit(kappa_at)(knots_s, knots_k, jnp.asarray(s))
    assert out.dtype == jnp.float64
    assert np.allclose(np.asarray(out), expected, rtol=0, atol=1e-15)


def test_bad_knots_rejected():
    with pytest.raises(ValueError, match="increase"):
        Road(knots_s=(0.0, 10.0, 5.0), knots_kappa=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="as many"):
        Road(knots_s=(0.0, 10.0), knots_kappa=(0.0,))
