"""Double-track plant on the paper road (drifteval.sim.plant): the checks a vehicle engineer would
make of the simulator the controllers are scored in."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drifteval.scenario.friction import FrictionMap, IcePatch, paper_s2_patches
from drifteval.scenario.road import paper_road
from drifteval.sim import plant
from drifteval.vehicle import double_track as dtk
from drifteval.vehicle import integrators
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import G, LC500

P = LC500  # one static params object: one compilation of plant.advance for the whole file
CHUNK_STEPS = 20  # plant.advance(..., n_steps=20): the closed loop's 20 ms chunk at 1 ms
E_REF = -1.85


@pytest.fixture(scope="module")
def road():
    return paper_road()


def plant_state(road, V, s, e=E_REF, r=0.0, beta=0.0):
    """Plant state ``(15,)`` and its single-track twin ``(9,)``: wheels rolling at V/R, velocity
    along the road (dphi = 0), so the body heads at theta = -beta to it."""
    x_st = st.steady_state(P, V, e=e, s=s).at[st.IR].set(r).at[st.IBETA].set(beta)
    X, Y = road.frenet_to_xy(s, e)
    return dtk.from_single_track(P, x_st, float(X), float(Y), float(road.heading(s))), x_st


def run(env, x, u, seconds, dt_s=plant.DT_PLANT_S):
    """Hold plant input ``u: (6,)``; the state after every chunk, ``(n_chunks + 1, 15)``."""
    out = [np.asarray(x)]
    for _ in range(int(round(seconds / (CHUNK_STEPS * dt_s)))):
        x = plant.advance(P, env, x, u, u, CHUNK_STEPS, dt_s)
        out.append(np.asarray(x))
    return np.array(out)


def beta_of(X):
    return np.arctan2(X[..., dtk.IVY], X[..., dtk.IVX])


# -- agreement with the single-track model in the linear range -----------------------------------


@partial(jax.jit, static_argnames=("n_steps",))
def single_track_rollout(env, x0, u, mu, n_steps):
    step = integrators.rk4(
        lambda x, u: st.derivative(P, x, u, plant.kappa_at(env, x[st.IS]), mu, mu),
        plant.DT_PLANT_S,
    )

    def body(x, _):
        x = step(x, u)
        return x, x

    return jax.lax.scan(body, x0, None, length=n_steps)[1]


def test_double_track_with_zero_track_width_is_the_single_track_model():
    """Shrink the track to nothing and the two wheels of an axle become one wheel with the whole
    axle's stiffness, load and inertia: the plant's derivative must then be eq. (1)'s, at any
    state (drifting, spinning, braking), path kinematics included. Drag is off here: the plant
    applies it along the velocity, eq. (1) along the body x axis (equal only at beta = 0; the
    drag itself is checked in test_plant_drag_acts_along_the_velocity)."""
    p = P.replace(track_m=1e-9, drag_quad=0.0, drag_roll=0.0)
    rng = np.random.default_rng(4)
    f_dt = jax.jit(lambda x, u, kappa, mu: dtk.derivative(p, x, u, kappa, mu))
    f_st = jax.jit(lambda x, u, kappa, mu: st.derivative(p, x, u, kappa, mu[0], mu[2]))
    for _ in range(50):
        V = rng.uniform(5.0, 30.0)
        x_st = jnp.array([
            rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5), V, rng.uniform(-2000.0, 2000.0),
            V / P.R_f * rng.uniform(0.8, 1.2), V / P.R_r * rng.uniform(0.7, 1.8),
            rng.uniform(0.0, 900.0), rng.uniform(-0.4, 0.4), rng.uniform(-3.0, 3.0),
        ])
        u_st = jnp.array([rng.uniform(-0.5, 0.5), rng.uniform(0.0, 4000.0),
                          rng.uniform(-3000.0, 0.0), rng.uniform(-2000.0, 0.0)])
        kappa = rng.uniform(-0.005, 0.005)
        mu_f, mu_r = rng.uniform(0.1, 1.0, 2)
        mu = jnp.array([mu_f, mu_f, mu_r, mu_r])
        x = dtk.from_single_track(p, x_st, 0.0, 0.0, rng.uniform(-3.0, 3.0))
        xd = np.asarray(f_dt(x, dtk.brake_split(u_st), kappa, mu))
        want = np.asarray(f_st(x_st, u_st, kappa, mu))
        vx, vy = float(x[dtk.IVX]), float(x[dtk.IVY])
        got = np.array([
            xd[dtk.IR],
            (vx * xd[dtk.IVY] - vy * xd[dtk.IVX]) / V**2,  # beta_dot
            (vx * xd[dtk.IVX] + vy * xd[dtk.IVY]) / V,  # V_dot
            xd[dtk.IDFZX], xd[dtk.IW][0], xd[dtk.IW][2], xd[dtk.IS],
            xd[dtk.ITHETA] + (vx * xd[dtk.IVY] - vy * xd[dtk.IVX]) / V**2,  # dphi = theta + beta
            xd[dtk.IE],
        ])
        scale = np.maximum(np.abs(want), 1e-6 * np.array([1, 1, 1, 1e4, 1e2, 1e2, 10, 1, 10]))
        np.testing.assert_array_less(np.abs(got - want), 1e-6 * scale)
        np.testing.assert_allclose(xd[dtk.IW][1], xd[dtk.IW][0], rtol=1e-7)


@pytest.mark.parametrize("V0, delta", [(15.0, 0.015), (25.0, 0.006)])
def test_double_track_matches_single_track_in_linear_range(road, V0, delta):
    env = plant.make_env(road, FrictionMap(base_mu=1.0))  # high grip: brush in its linear range
    x0, x0_st = plant_state(road, V0, s=5.0)  # on the first straight
    u = jnp.array([delta, 0.0, 0.0, 0.0])
    X = run(env, x0, dtk.brake_split(u), 2.0)[1:]
    X_st = np.asarray(single_track_rollout(env, x0_st, u, 1.0, 2000))
    X_st = X_st[CHUNK_STEPS - 1 :: CHUNK_STEPS]  # the same 20 ms instants
    X_dt = np.array([np.asarray(dtk.to_single_track(P, jnp.asarray(x))) for x in X])
    assert X_dt.shape == X_st.shape
    for i in (st.IR, st.IBETA):
        scale = np.max(np.abs(X_st[:, i]))
        assert scale > 0.0
        assert np.max(np.abs(X_dt[:, i] - X_st[:, i])) < 0.05 * scale
    # the turn is a real one: the car has reached its steady yaw rate
    assert X_st[-1, st.IR] == pytest.approx(
        X_st[-1, st.IV] / (P.L + P.K_us * X_st[-1, st.IV] ** 2) * delta, rel=0.05
    )
    # ... and the lateral load transfer the single-track model leaves out is there, outward (+ =
    # to the right-hand wheels in a left turn), h/track * m * a_y
    a_y = X_st[-1, st.IV] * X_st[-1, st.IR]
    assert X[-1, dtk.IDFZY] == pytest.approx(P.h_cg / P.track_m * P.m * a_y, rel=0.05)


def test_mirror_image_has_mirrored_derivative():
    """Reflect the car and the road in the X axis: left and right wheels swap, lateral quantities
    change sign. Equal to rounding (the wheel sums run in another order)."""
    perm = np.array([0, 1, 2, 3, 4, 5, 6, 7, 9, 8, 11, 10, 12, 13, 14])  # swap L/R wheels
    sign = np.ones(dtk.NX)
    sign[[dtk.IY, dtk.IPSI, dtk.IVY, dtk.IR, dtk.IDFZY, dtk.IE, dtk.ITHETA]] = -1.0
    u_perm, u_sign = np.array([0, 1, 3, 2, 5, 4]), np.array([-1.0, 1, 1, 1, 1, 1])
    mu_perm = np.array([1, 0, 3, 2])

    def mirror_x(x):
        return sign * x[perm]

    f = jax.jit(lambda x, u, kappa, mu: dtk.derivative(P, x, u, kappa, mu))
    rng = np.random.default_rng(5)
    for _ in range(50):
        V = rng.uniform(3.0, 30.0)
        x = np.concatenate([
            rng.uniform(-500.0, 500.0, 2), rng.uniform(-3.0, 3.0, 1),
            V * np.array([np.cos(b := rng.uniform(-0.6, 0.6)), np.sin(b)]),
            rng.uniform(-1.0, 1.0, 1), rng.uniform(-2000.0, 2000.0, 2),
            V / P.R_f * rng.uniform(0.7, 1.3, 2), V / P.R_r * rng.uniform(0.5, 2.0, 2),
            rng.uniform(0.0, 900.0, 1), rng.uniform(-3.0, 3.0, 1), rng.uniform(-0.5, 0.5, 1),
        ])
        u = np.concatenate([[rng.uniform(-0.5, 0.5), rng.uniform(0.0, 4000.0)],
                            rng.uniform(-2000.0, 0.0, 4)])
        kappa, mu = rng.uniform(-0.01, 0.01), rng.uniform(0.1, 1.0, 4)
        xdot = np.asarray(f(x, u, kappa, mu))
        xdot_m = np.asarray(f(mirror_x(x), u_sign * u[u_perm], -kappa, mu[mu_perm]))
        np.testing.assert_allclose(xdot_m, mirror_x(xdot), rtol=1e-12, atol=1e-9)


def test_braking_the_left_wheels_yaws_the_car_left():
    """Differential braking, the ESC's actuator: a braking force F on the left-hand wheels
    turns the car left with the yaw moment F * track / 2."""
    V = 20.0
    x = jnp.zeros(dtk.NX).at[dtk.IVX].set(V)
    slow = 0.95  # left wheels 5 % slow, right ones rolling: only the left ones carry force
    x = x.at[dtk.IW].set(V / P.R_f * jnp.array([slow, 1.0, slow, 1.0]))
    Fx_w, Fy_w, _ = dtk.wheel_forces(P, x, jnp.zeros(dtk.NU), jnp.full(4, 0.4))
    Fx_w, Fy_w = np.asarray(Fx_w), np.asarray(Fy_w)
    assert Fx_w[0] < 0 and Fx_w[2] < 0 and Fx_w[1] == 0 and Fx_w[3] == 0
    np.testing.assert_allclose(Fy_w, 0.0, atol=1e-9)
    r_dot = float(dtk.derivative(P, x, jnp.zeros(dtk.NU), 0.0, jnp.full(4, 0.4))[dtk.IR])
    assert r_dot > 0
    assert r_dot == pytest.approx(-(Fx_w[0] + Fx_w[2]) * 0.5 * P.track_m / P.I_z, rel=1e-12)


def test_wheel_loads_balance_weight_pitch_and_roll():
    """Quasi-static load transfer: the four loads carry the weight, and their moments about the
    CoM balance the tyre forces acting h_cg below it (braking loads the front, a left turn loads
    the right-hand wheels)."""
    rng = np.random.default_rng(3)
    xi, yi = (np.asarray(v) for v in dtk.wheel_positions(P))
    for _ in range(20):
        Fx, Fy = rng.uniform(-6000.0, 6000.0, 2)  # total tyre force on the body, N
        x = jnp.zeros(dtk.NX).at[dtk.IDFZX].set(P.h_cg / P.L * Fx)
        x = x.at[dtk.IDFZY].set(P.h_cg / P.track_m * Fy)  # the lags' targets, dFz*_dot = 0
        Fz = np.asarray(dtk.wheel_loads(P, x))
        assert np.sum(Fz) == pytest.approx(P.m * G, rel=1e-12)
        assert np.sum(Fz * xi) == pytest.approx(-P.h_cg * Fx, abs=1e-6)
        assert np.sum(Fz * yi) == pytest.approx(-P.h_cg * Fy, abs=1e-6)
        if Fy > 0:  # turning left: right-hand wheels (fr, rr) gain
            assert Fz[1] > Fz[0] and Fz[3] > Fz[2]


# -- ice on one axle in a steady left turn ------------------------------------------------------

ARC_S = 390.0  # on the left-hand arc 385-455 m, kappa = +1/198 (paper_road)
PATCH_S, PATCH_LEN = 415.0, 10.0  # scenario S2's rear-patch position
V_TURN = 20.0  # 0.2 g on the arc: half the grip of snow


@pytest.fixture(scope="module")
def left_turn_runs(road):
    """Open-loop steady left turn (linear steady-state steer) through an ice patch on the rear
    axle, on the front axle, and with no ice. Returns ``{name: X (n, 15)}`` every 20 ms."""
    kappa = float(road.kappa(ARC_S))
    assert kappa == pytest.approx(1.0 / 198.0)
    r0 = V_TURN * kappa
    beta0 = r0 * (P.b / V_TURN - P.m * P.a * V_TURN / (P.L * P.C_r))  # linear bicycle
    delta = kappa * (P.L + P.K_us * V_TURN**2)
    x0, _ = plant_state(road, V_TURN, ARC_S, r=r0, beta=beta0)
    u = dtk.brake_split(jnp.array([delta, 0.0, 0.0, 0.0]))
    runs = {}
    for name, patches in [
        ("none", ()),
        ("rear", (IcePatch("rear", PATCH_S, PATCH_LEN, 0.1),)),
        ("front", (IcePatch("front", PATCH_S, PATCH_LEN, 0.1),)),
    ]:
        runs[name] = run(plant.make_env(road, FrictionMap(0.4, patches)), x0, u, 2.5)
    runs["kappa"] = kappa
    return runs


def test_rear_ice_in_a_left_turn_oversteers(left_turn_runs):
    none, rear, kappa = left_turn_runs["none"], left_turn_runs["rear"], left_turn_runs["kappa"]
    # the rear wheels reach the patch at s = PATCH_S + b; until then no wheel may feel it
    before = none[:, dtk.IS] < PATCH_S + P.b - 0.1
    assert before.sum() > 50
    np.testing.assert_array_equal(rear[before], none[before])
    # without ice the turn is steady and gentle, the yaw rate at or below kinematic V kappa
    r_kin = none[:, dtk.IVX] * kappa
    assert np.max(np.abs(beta_of(none))) < np.radians(1.0)
    assert np.all(none[before.sum() :, dtk.IR] < 1.02 * r_kin[before.sum() :])
    # with the rear on ice the tail steps out: the body yaws into the turn faster than the path
    # turns (r well above V kappa) and the velocity swings to the RIGHT of the body axis, beta < 0
    assert np.max(rear[:, dtk.IR]) > 2.0 * np.max(r_kin)
    beta_rear = beta_of(rear)
    assert np.min(beta_rear) < -np.radians(5.0)
    assert np.max(np.abs(beta_rear)) > 5.0 * np.max(np.abs(beta_of(none)))
    # sideslip keeps growing after the patch (open loop, no countersteer): a developing spin
    after = rear[:, dtk.IS] > PATCH_S + PATCH_LEN + P.b
    assert np.all(np.diff(beta_rear[after]) < 0)


def test_front_ice_in_a_left_turn_understeers_and_runs_wide(left_turn_runs):
    none, front, kappa = left_turn_runs["none"], left_turn_runs["front"], left_turn_runs["kappa"]
    s_front = front[:, dtk.IS] + P.a  # the front wheels' path position (theta ~ 0, e ~ -2 m)
    on_patch = (s_front > PATCH_S + 2.0) & (s_front < PATCH_S + PATCH_LEN)
    assert on_patch.sum() > 10
    # the front axle cannot hold the steer's lateral force: the yaw rate drops well below V kappa
    r_kin = front[:, dtk.IVX] * kappa
    assert np.all(front[on_patch, dtk.IR] < 0.8 * r_kin[on_patch])
    assert np.min(front[:, dtk.IR]) < 0.5 * np.min(none[:, dtk.IR])
    # no spin: the sideslip stays small
    assert np.max(np.abs(beta_of(front))) < np.radians(2.0)
    # ... and the car runs wide, to the OUTSIDE of the curve. The curve turns left (kappa > 0),
    # its outside is to the right, and e is positive to the left: e falls below the no-ice line.
    de = front[:, dtk.IE] - none[:, dtk.IE]
    assert np.all(de <= 1e-9)
    assert de[-1] < -0.3
    # the oversteering rear-ice car, yawing into the turn, ends up further inside
    assert left_turn_runs["rear"][-1, dtk.IE] > front[-1, dtk.IE]


# -- low speed and the step size ----------------------------------------------------------------


def full_brakes():
    """Every wheel at its axle's maximum brake torque (split L/R)."""
    return dtk.brake_split(jnp.array([0.0, 0.0, -P.tau_brake_f_max, -P.tau_brake_r_max]))


def test_brake_to_a_stop_is_stable_at_1ms(road):
    env = plant.make_env(road, FrictionMap())  # snow, mu 0.4
    x0, _ = plant_state(road, 10.0, s=5.0)
    X = run(env, x0, full_brakes(), 5.0)
    assert np.all(np.isfinite(X))
    V = np.hypot(X[:, dtk.IVX], X[:, dtk.IVY])
    assert V[-1] < 0.5 and abs(X[-1, dtk.IVX]) < 0.05  # at rest, not creeping backwards
    assert np.all(np.diff(X[:, dtk.IS]) >= -1e-9)  # never rolls back
    assert np.min(X[:, dtk.IW]) > -0.01  # no wheel spins backwards
    assert np.all(X[-1, dtk.IW] < 0.1)
    # while the locked wheels slide, the car decelerates at the friction limit (plus drag)
    sliding = (V > 3.0) & (np.arange(len(V)) > 5)
    V_dot = np.gradient(V, CHUNK_STEPS * plant.DT_PLANT_S)
    drag = np.asarray(st.drag_force(P, V))
    np.testing.assert_allclose(V_dot[sliding], -0.4 * G + drag[sliding] / P.m, rtol=5e-3)
    # the stop itself takes the distance of that deceleration, integral of V dV / |V_dot|
    V_grid = np.linspace(0.0, 10.0, 2001)
    decel = 0.4 * G - np.asarray(st.drag_force(P, V_grid)) / P.m
    expected = np.trapezoid(V_grid / decel, V_grid)
    assert X[-1, dtk.IS] - X[0, dtk.IS] == pytest.approx(expected, rel=0.02)
    # and a quarter of the step stops in the same place
    X_ref = run(env, x0, full_brakes(), 5.0, dt_s=plant.DT_PLANT_S / 4)
    assert X[-1, dtk.IS] == pytest.approx(X_ref[-1, dtk.IS], abs=0.01)


def test_launch_from_rest_is_stable_at_1ms(road):
    env = plant.make_env(road, FrictionMap())
    x0, _ = plant_state(road, 0.0, s=5.0)
    u = jnp.array([0.0, 1500.0, 0.0, 0.0, 0.0, 0.0])
    X = run(env, x0, u, 2.0)
    X_ref = run(env, x0, u, 2.0, dt_s=plant.DT_PLANT_S / 4)
    assert np.all(np.isfinite(X))
    assert np.all(np.diff(X[:, dtk.IVX]) > 0)  # smooth, no slip oscillation
    np.testing.assert_allclose(X[-1], X_ref[-1], rtol=1e-6, atol=1e-6)
    # torque well below the grip limit: the wheels roll and the car, with its wheels' inertia,
    # accelerates at (tau / R + drag) / (m + I_w / R^2)
    V = X[:, dtk.IVX]
    V_dot = np.gradient(V, CHUNK_STEPS * plant.DT_PLANT_S)[5:-1]
    m_eff = P.m + P.I_wf / P.R_f**2 + P.I_wr / P.R_r**2
    drag = np.asarray(st.drag_force(P, V[5:-1]))
    np.testing.assert_allclose(V_dot, (1500.0 / P.R_r + drag) / m_eff, rtol=1e-2)


def test_1ms_agrees_with_quarter_step_reference_in_a_normal_manoeuvre(road):
    """Weaving with throttle, then braking, at 20 m/s into the first curve. The input is
    piecewise linear on the 20 ms grid, so both step sizes see exactly the same input."""
    env = plant.make_env(road, FrictionMap())
    x0, _ = plant_state(road, 20.0, s=40.0)
    chunk_s = CHUNK_STEPS * plant.DT_PLANT_S
    t_grid = np.arange(0.0, 3.0 + 1e-9, chunk_s)
    U_grid = np.zeros((t_grid.size, dtk.NU))
    U_grid[:, 0] = 0.02 + 0.02 * np.sin(np.pi * t_grid)
    U_grid[:, 1] = np.where(t_grid < 2.0, 1500.0 + 1000.0 * np.sin(0.6 * np.pi * t_grid), 0.0)
    U_grid[:, 2:] = np.where(t_grid[:, None] >= 2.0, -400.0, 0.0)

    def u_at(t):
        return jnp.asarray([np.interp(t, t_grid, U_grid[:, j]) for j in range(dtk.NU)])

    finals = []
    for dt_s in (plant.DT_PLANT_S, plant.DT_PLANT_S / 4):
        T = CHUNK_STEPS * dt_s
        x = x0
        for k in range(int(round(3.0 / T))):
            x = plant.advance(P, env, x, u_at(k * T), u_at((k + 1) * T), CHUNK_STEPS, dt_s)
        finals.append(np.asarray(x))
    x1, x_ref = finals
    assert x_ref[dtk.IS] > 95.0 and abs(x_ref[dtk.IR]) > 0.05  # went somewhere, turning
    np.testing.assert_allclose(x1[[dtk.IX, dtk.IY, dtk.IS, dtk.IE]],
                               x_ref[[dtk.IX, dtk.IY, dtk.IS, dtk.IE]], atol=1e-4)
    np.testing.assert_allclose(x1[[dtk.IPSI, dtk.ITHETA]], x_ref[[dtk.IPSI, dtk.ITHETA]], atol=1e-6)
    np.testing.assert_allclose(x1[dtk.IVX : dtk.IR + 1], x_ref[dtk.IVX : dtk.IR + 1], atol=1e-5)
    np.testing.assert_allclose(x1[dtk.IW], x_ref[dtk.IW], rtol=1e-6)


# -- global pose and path coordinates ----------------------------------------------------------


def test_global_pose_and_path_coordinates_agree(road):
    """Lane keeping through the right-hand curve and S2's front and rear patches (the rear one
    makes the car slide), 540 m at 20 m/s: the integrated (s, e, theta) stay the projection of
    the integrated (X, Y, psi) on the road."""
    env = plant.make_env(road, FrictionMap(patches=paper_s2_patches()))
    x, _ = plant_state(road, 20.0, s=0.0)
    X = [np.asarray(x)]
    for _ in range(1350):
        xn = X[-1]
        steer = (P.L * float(road.kappa(xn[dtk.IS])) - 0.05 * (xn[dtk.IE] - E_REF)
                 - 0.5 * xn[dtk.ITHETA])
        tau = max(0.0, 800.0 + 2000.0 * (20.0 - xn[dtk.IVX]))
        u = jnp.array([steer, tau, 0.0, 0.0, 0.0, 0.0])
        x = plant.advance(P, env, x, u, u, CHUNK_STEPS)
        X.append(np.asarray(x))
    X = np.array(X)
    assert X[-1, dtk.IS] > 500.0
    assert np.max(np.abs(np.degrees(beta_of(X)))) > 10.0  # a real slide on the rear patch
    s, e = road.xy_to_frenet(X[:, dtk.IX], X[:, dtk.IY])
    np.testing.assert_allclose(X[:, dtk.IS], s, atol=1e-3)
    np.testing.assert_allclose(X[:, dtk.IE], e, atol=1e-3)
    np.testing.assert_allclose(X[:, dtk.IPSI] - road.heading(s), X[:, dtk.ITHETA], atol=1e-6)
    # the single-track measurement reads the same geometry: dphi = theta + beta
    x_st = np.asarray(dtk.to_single_track(P, jnp.asarray(X[-1])))
    assert x_st[st.IDPHI] == pytest.approx(X[-1, dtk.ITHETA] + beta_of(X[-1]), abs=1e-12)


# -- friction read under each wheel --------------------------------------------------------------


wheel_mu = jax.jit(partial(plant.wheel_mu, P))  # (env, x) -> mu (4,)


@pytest.fixture(scope="module")
def both_axle_patch_env(road):
    return plant.make_env(road, FrictionMap(0.4, (IcePatch("both", 30.0, 10.0, 0.1),)))


def test_front_wheels_reach_a_patch_before_the_rear_wheels(road, both_axle_patch_env):
    env = both_axle_patch_env
    x0, _ = plant_state(road, 20.0, s=0.0, e=0.0)  # on the straight, heading along the road

    def mu_at_cg(s_cg):
        return np.asarray(wheel_mu(env, x0.at[dtk.IS].set(s_cg)))

    eps = 1e-6
    ice, snow = [0.1] * 2, [0.4] * 2
    np.testing.assert_array_equal(mu_at_cg(30.0 - P.a - eps), snow + snow)
    np.testing.assert_array_equal(mu_at_cg(30.0 - P.a + eps), ice + snow)  # fronts on, rears not
    np.testing.assert_array_equal(mu_at_cg(30.0 + P.b - eps), ice + snow)
    np.testing.assert_array_equal(mu_at_cg(30.0 + P.b + eps), ice + ice)
    np.testing.assert_array_equal(mu_at_cg(40.0 - P.a - eps), ice + ice)
    np.testing.assert_array_equal(mu_at_cg(40.0 - P.a + eps), snow + ice)  # fronts off first
    np.testing.assert_array_equal(mu_at_cg(40.0 + P.b + eps), snow + snow)
    # an axle's patch is felt by that axle's wheels only
    one_axle = FrictionMap(0.4, (IcePatch("front", 30.0, 10.0, 0.1), IcePatch("rear", 45.0, 5.0)))
    env_one = plant.make_env(road, one_axle)
    for s_cg in np.linspace(20.0, 55.0, 141):
        mu = np.asarray(wheel_mu(env_one, x0.at[dtk.IS].set(s_cg)))
        np.testing.assert_array_equal(mu[:2], one_axle.mu_front(s_cg + P.a))
        np.testing.assert_array_equal(mu[2:], one_axle.mu_rear(s_cg - P.b))


def test_a_yawed_car_enters_a_patch_with_one_side_first(road, both_axle_patch_env):
    env = both_axle_patch_env
    x0, _ = plant_state(road, 20.0, s=0.0, e=0.0)
    theta = 0.2  # body pointing left of the road: the right-hand wheels are further along
    x0 = x0.at[dtk.ITHETA].set(theta).at[dtk.IPSI].set(theta)
    half = 0.5 * P.track_m
    s_fr = P.a * np.cos(theta) + half * np.sin(theta)  # front right, ahead of the CoM along s
    s_fl = P.a * np.cos(theta) - half * np.sin(theta)
    mid = 30.0 - 0.5 * (s_fr + s_fl)  # CoM position where only the front-right wheel is on ice
    mu = np.asarray(wheel_mu(env, x0.at[dtk.IS].set(mid)))
    np.testing.assert_array_equal(mu, [0.4, 0.1, 0.4, 0.4])


def test_wheel_s_on_a_curve_scales_with_the_offset(road):
    """On the left arc a wheel's path position advances by its body offset over 1 - kappa e:
    on the outside of the curve (e < 0) the same metre of car covers less of the centreline."""
    env = plant.make_env(road, FrictionMap(0.4, (IcePatch("front", 420.0, 10.0, 0.1),)))
    kappa, e = 1.0 / 198.0, -3.0
    x0, _ = plant_state(road, 20.0, s=400.0, e=e)
    lead = P.a / (1.0 - kappa * e)
    assert lead < P.a
    for s_cg, expect in ((420.0 - lead - 1e-6, 0.4), (420.0 - lead + 1e-6, 0.1)):
        mu = np.asarray(wheel_mu(env, x0.at[dtk.IS].set(s_cg)))
        np.testing.assert_array_equal(mu, [expect, expect, 0.4, 0.4])


def test_plant_drag_acts_along_the_velocity():
    """At any sideslip, even a car sliding backwards, drag removes speed and never adds it."""
    p = P.replace(track_m=1e-9)
    for beta in (0.0, 0.7, 2.5):
        V = 20.0
        x_st = jnp.array([0.0, beta, V, 0.0, 0.0, 0.0, 100.0, beta, -1.85])
        x = dtk.from_single_track(p, x_st, 0.0, 0.0, 0.0)
        xd = np.asarray(dtk.derivative(p, x, jnp.zeros(6), 0.0, jnp.full(4, 1e-9)))
        vx, vy = float(x[dtk.IVX]), float(x[dtk.IVY])
        V_dot = (vx * xd[dtk.IVX] + vy * xd[dtk.IVY]) / V
        drag = float(st.drag_force(p, V)) / p.m
        assert V_dot == pytest.approx(drag, rel=1e-3)


def test_plant_tyre_arrangement_equals_the_tyre_model():
    """The plant's tyre (reciprocals and products, for fewer kernels per RK4 step) is
    eqs. (2)-(4) of drifteval.vehicle.tire to round-off, in and beyond saturation and at rest."""
    from drifteval.vehicle import tire

    rng = np.random.default_rng(5)
    n = 4000
    v_wx, v_wy = rng.uniform(-40, 40, n), rng.normal(0, 5, n)
    v_wx[:200] = rng.uniform(-1, 1, 200)  # under the slip floor
    omega, R = rng.uniform(-10, 120, n), 0.368
    mu, Fz, C = rng.uniform(0.05, 1.0, n), rng.uniform(-100, 8000, n), rng.uniform(2e4, 7e4, n)
    lam, tan_a = dtk._slips(v_wx, v_wy, omega, R, 2.0)
    lam_ref, tan_ref = tire.slips(v_wx, v_wy, omega, R, 2.0)
    np.testing.assert_allclose(lam, lam_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(tan_a, tan_ref, rtol=1e-13, atol=1e-15)
    lam, tan_a = lam_ref, tan_ref
    lam = np.where(rng.random(n) < 0.05, 0.0, lam)  # zero slip
    Fx, Fy = dtk._forces(lam, tan_a, mu, Fz, C, 1e-6)
    Fx_ref, Fy_ref = tire.forces(lam, tan_a, mu, Fz, C, 1e-6)
    scale = np.abs(mu * np.maximum(Fz, 1.0))
    np.testing.assert_allclose(Fx, Fx_ref, rtol=1e-12, atol=1e-12 * scale.max())
    np.testing.assert_allclose(Fy, Fy_ref, rtol=1e-12, atol=1e-12 * scale.max())
