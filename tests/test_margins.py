"""Failure margins (drifteval.sim.metrics, "Failure margins"): signed, continuous, and negative
exactly when the event happened, in hand-made geometry and over real runs of every scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drifteval._jax import jnp
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop, metrics
from drifteval.vehicle.params import LC500
from tests.helpers import double_track_state

L, W = LC500.body_length_m, LC500.body_width_m


@pytest.mark.parametrize("dx, dy, want", [
    (L - 0.3, 0.0, -0.3),  # nose to nose, 0.3 m deep
    (0.0, W - 0.25, -0.25),  # side by side, 0.25 m deep
    (L + 0.4, 0.0, 0.4),  # apart: the clearance
])
def test_the_signed_distance_of_two_bodies(dx, dy, want):
    ego, other = double_track_state(), double_track_state(X=dx, Y=dy)
    got = metrics.signed_distance(ego[None], other[None], LC500, LC500)[0]
    assert got == pytest.approx(want, abs=1e-12)
    A = metrics.body_rectangle_jax(jnp.asarray(ego), LC500)
    B = metrics.body_rectangle_jax(jnp.asarray(other), LC500)
    gap, overlap = metrics.rectangle_clearance_jax(A, B)
    assert float(gap) == pytest.approx(want, abs=1e-12) and bool(overlap) == (want < 0)


def test_the_hand_made_pass_margins():
    t = np.arange(5.0)
    ego = np.stack([double_track_state(X=10.0 * k, vx=10.0, e=-1.85, s=10.0 * k) for k in range(5)])
    hit = np.stack([double_track_state(X=40.0 - 10.0 * k, Y=1.0, psi=np.pi, vx=10.0)
                    for k in range(5)])
    kw = dict(e_ref_m=-1.85, lane_half_width_m=1.85, abort_lat_err_m=20.0, left_edge_m=3.7,
              right_edge_m=-3.7, params=LC500)
    m = metrics.state_metrics(t, ego, X_other=hit, **kw)
    assert m["collided"] and m["margin_collided_m"] == pytest.approx(-(W - 1.0))
    assert m["min_clearance_m"] == 0.0
    assert m["margin_departed_m"] == pytest.approx(1.85)
    assert m["margin_off_road_m"] == pytest.approx(3.7 - 1.85 - W / 2)  # the right corners
    assert m["margin_spun_deg"] == 90.0
    alone = metrics.state_metrics(t, ego, **kw)
    assert math.isnan(alone["margin_collided_m"])


# Real runs, each event seen and not seen: the ESC on S2 (a corner beyond the edge), on S2 fast
# on thin snow (departs, leaves the road, spins past 90 deg), in S3 (hits the other car) and in
# S3 with an other car that keeps its lane (no ice for it: it passes).
RUNS = [
    ("s2", 25.0, {}),
    ("s2", 30.0, {"base_mu": 0.25}),
    ("s3", 25.0, {"distance_m": 250.0}),
    ("s3", 25.0, {"distance_m": 250.0, "other": {"ice_mu": 0.4}}),
]


@pytest.fixture(scope="module")
def outcomes():
    return [closed_loop.run(make_scenario(kind, v, **kw), "esc").metrics for kind, v, kw in RUNS]


@pytest.mark.slow
def test_margins_are_negative_exactly_when_the_event_happened(outcomes):
    seen = {event: set() for event in metrics.EVENTS}
    for m in outcomes:
        for event, (column, _) in metrics.EVENTS.items():
            if math.isnan(m[column]):
                assert event == "collided" and not m["collided"]
                continue
            happened = metrics.event_happened(m, event)
            assert (m[column] < 0.0) == happened, (event, m[column])
            seen[event].add(happened)
    assert all(seen[e] == {True, False} for e in seen), seen  # each case was met


@pytest.mark.slow
def test_a_stricter_spin_limit_moves_only_the_spin_margin(outcomes):
    m = outcomes[1]
    limit = m["max_abs_beta_deg"] - 1.0
    assert metrics.spin_margin(m["max_abs_beta_deg"], limit) == pytest.approx(-1.0)
    assert metrics.event_happened(m, "spun", limit)
