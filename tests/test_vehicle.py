"""Single-track model, eq. (1): the checks a vehicle engineer would make."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drifteval.vehicle import integrators
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import G, LC500

DT = 1e-3  # s; the plant's step, stable above ~2 m/s for the wheel modes
NO_DRAG = LC500.replace(drag_quad=0.0, drag_roll=0.0)
# Mirror image in the road's centreline: lateral quantities change sign.
MIRROR_X = np.array([-1, -1, 1, 1, 1, 1, 1, -1, -1], dtype=float)  # r, beta, dphi, e
MIRROR_U = np.array([-1, 1, 1, 1], dtype=float)  # delta


@partial(jax.jit, static_argnames=("n_steps",))
def rollout(p, x0, u, kappa, mu, n_steps):
    """RK4 of eq. (1) at constant input, curvature and friction; ``(n_steps, 9)``."""
    step = integrators.rk4(lambda x, u: st.derivative(p, x, u, kappa, mu, mu), DT)

    def body(x, _):
        x = step(x, u)
        return x, x

    return jax.lax.scan(body, x0, None, length=n_steps)[1]


def rotating_mass(p):
    """Translational equivalent of the wheels' inertia, kg."""
    return p.I_wf / p.R_f**2 + p.I_wr / p.R_r**2


# -- straight coast-down --------------------------------------------------------------------------


def test_coast_down_decelerates_by_drag_alone_and_wheels_keep_rolling():
    p = LC500
    V0 = 25.0
    x0 = st.steady_state(p, V0, e=0.0)
    u0 = jnp.zeros(st.NU)
    # In pure rolling the tyres carry nothing: the only force is drag.
    xdot0 = np.asarray(st.derivative(p, x0, u0, 0.0, 0.4, 0.4))
    assert float(xdot0[st.IV]) == pytest.approx(float(st.drag_force(p, V0)) / p.m, rel=1e-9)
    np.testing.assert_allclose(np.asarray(xdot0[[st.IR, st.IBETA, st.IDPHI, st.IE]]), 0.0, atol=0)

    X = np.asarray(rollout(p, x0, u0, 0.0, 0.4, 4000))
    V = X[:, st.IV]
    assert np.all(np.isfinite(X))
    assert V[-1] < V0 - 0.5  # it did slow down
    # The wheels slow down with the car, so the road must hold their spin back with a small
    # forward tyre force -I_w Vdot / R^2 per axle, which returns the wheels' energy to the car:
    # the drag decelerates the car plus its rotating inertia.
    V_dot = np.gradient(V, DT)[100:-1]
    drag = np.asarray(st.drag_force(p, V[100:-1]))
    np.testing.assert_allclose(V_dot, drag / (p.m + rotating_mass(p)), rtol=1e-2)
    # ... and that is a measurable 3 % less than drag/m: the check can tell the two apart.
    assert np.all(np.abs(V_dot - drag / p.m) > 0.02 * np.abs(drag / p.m))
    # Rolling without slip: |omega R - V| < 1e-3 V on both axles, no yaw, no drift off the line.
    assert np.max(np.abs(X[:, st.IWF] * p.R_f - V) / V) < 1e-3
    assert np.max(np.abs(X[:, st.IWR] * p.R_r - V) / V) < 1e-3
    np.testing.assert_allclose(X[:, [st.IR, st.IBETA, st.IDPHI, st.IE]], 0.0, atol=1e-12)
    # Load transfer follows that (forward) tyre force, h/L * Fx_tyres, after its 0.1 s lag; drag
    # acts at the CoM in eq. (1) and moves no load.
    Fx_tyres = -rotating_mass(p) * V_dot[-1]
    assert X[-1, st.IDFZ] > 0
    assert X[-1, st.IDFZ] == pytest.approx(p.h_cg / p.L * Fx_tyres, rel=0.05)


# -- steady-state yaw-rate gain -------------------------------------------------------------------


@pytest.mark.parametrize("V0", [15.0, 25.0])
def test_steady_state_yaw_rate_gain_matches_linear_bicycle(V0):
    p = NO_DRAG
    delta = 0.003  # rad, lateral acceleration < 0.04 g: the brush is linear at mu = 1
    X = np.asarray(rollout(p, st.steady_state(p, V0, e=0.0), jnp.array([delta, 0, 0, 0]), 0.0,
                           1.0, 6000))
    r, V = X[:, st.IR], X[:, st.IV]
    assert abs(r[-1] - r[-1001]) < 1e-4 * abs(r[-1])  # steady
    gain = r[-1] / delta
    linear = V[-1] / (p.L + p.K_us * V[-1] ** 2)
    assert gain == pytest.approx(linear, rel=0.02)
    # The car understeers (K_us > 0): the gain lies clearly below the neutral V/L.
    assert p.K_us > 0
    assert gain < 0.8 * V[-1] / p.L
    # Sideslip of the linear bicycle, through the rear slip angle beta - b r / V = -m V r a /
    # (L C_r) (beta itself is a small difference of two terms at 15 m/s and amplifies the brush
    # tyre's slight softening, Fy / (3 mu Fz) ~ 0.6 %, to ~4 %).
    alpha_r = X[-1, st.IBETA] - p.b * r[-1] / V[-1]
    assert alpha_r == pytest.approx(-p.m * V[-1] * r[-1] * p.a / (p.L * p.C_r), rel=0.02)


# -- mirror symmetry ------------------------------------------------------------------------------


def random_state(rng, p=LC500):
    """A state anywhere in the operating envelope, drifting ones included."""
    V = rng.uniform(3.0, 30.0)
    return np.array([
        rng.uniform(-1.0, 1.0), rng.uniform(-0.6, 0.6), V, rng.uniform(-3000.0, 3000.0),
        V / p.R_f * rng.uniform(0.7, 1.3), V / p.R_r * rng.uniform(0.5, 2.0),
        rng.uniform(0.0, 900.0), rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0),
    ])


def random_input(rng, p=LC500):
    return np.array([
        rng.uniform(-p.delta_max, p.delta_max), rng.uniform(0.0, p.tau_eng_max),
        rng.uniform(-p.tau_brake_f_max, 0.0), rng.uniform(-p.tau_brake_r_max, 0.0),
    ])


def test_mirror_image_has_mirrored_derivative_exactly():
    rng = np.random.default_rng(0)
    f = jax.jit(lambda x, u, kappa, mu_f, mu_r: st.derivative(LC500, x, u, kappa, mu_f, mu_r))
    for _ in range(200):
        x, u = random_state(rng), random_input(rng)
        kappa = rng.uniform(-0.01, 0.01)
        mu_f, mu_r = rng.uniform(0.1, 1.0, 2)
        xdot = np.asarray(f(x, u, kappa, mu_f, mu_r))
        xdot_mirror = np.asarray(f(MIRROR_X * x, MIRROR_U * u, -kappa, mu_f, mu_r))
        assert np.all(np.isfinite(xdot))
        np.testing.assert_array_equal(xdot_mirror, MIRROR_X * xdot)
    # a turn does turn: a left steer gives a left yaw acceleration from straight running
    x = st.steady_state(LC500, 20.0)
    assert float(f(x, jnp.array([0.05, 0, 0, 0]), 0.0, 0.4, 0.4)[st.IR]) > 0


# -- JAX Jacobians vs finite differences ---------------------------------------------------------


def central_difference(fun, z, rel_step=1e-6):
    h = rel_step * np.maximum(1.0, np.abs(z))
    cols = []
    for i in range(z.size):
        dz = np.zeros(z.size)
        dz[i] = h[i]
        cols.append((np.asarray(fun(z + dz)) - np.asarray(fun(z - dz))) / (2.0 * h[i]))
    return np.stack(cols, axis=1)


R0 = LC500.R_r
JACOBIAN_CASES = {
    # gentle left curve, both tyres linear
    "cornering": ([0.08, 0.01, 20.0, 300.0, 20 / R0 * 1.01, 20 / R0 * 1.02, 100.0, 0.02, -1.8],
                  [0.04, 800.0, -100.0, 0.0]),
    # power-on drift: beta 0.3, rear wheels spinning 60 % fast, rear tyre saturated
    "drift": ([0.6, 0.3, 15.0, 1500.0, 15 / R0 * 0.99, 15 / R0 * 1.6, 400.0, 0.3, -1.0],
              [-0.2, 3000.0, 0.0, 0.0]),
    # the mirror-image drift with brakes on
    "drift_right": ([-0.4, -0.35, 12.0, 800.0, 12 / R0, 12 / R0 * 1.4, 300.0, -0.3, 0.5],
                    [0.3, 2500.0, 0.0, -200.0]),
    # braking in a turn, front wheels 20 % slow
    "trail_brake": ([0.2, -0.05, 18.0, -2000.0, 18 / R0 * 0.8, 18 / R0 * 0.97, 50.0, -0.05, -2.5],
                    [0.1, 0.0, -2500.0, -800.0]),
}


KAPPA_JAC, MU_JAC = 1.0 / 198.0, 0.4
f_jac = jax.jit(lambda x, u: st.derivative(LC500, x, u, KAPPA_JAC, MU_JAC, MU_JAC))
dfdx, dfdu = jax.jit(jax.jacfwd(f_jac, argnums=0)), jax.jit(jax.jacfwd(f_jac, argnums=1))


@pytest.mark.parametrize("case", list(JACOBIAN_CASES))
def test_jacobians_agree_with_central_differences(case):
    p, f = LC500, f_jac
    x, u = (np.array(v, dtype=float) for v in JACOBIAN_CASES[case])
    A, B = np.asarray(dfdx(x, u)), np.asarray(dfdu(x, u))
    A_fd = central_difference(lambda z: f(z, u), x)
    B_fd = central_difference(lambda z: f(x, z), u)
    for J, J_fd in ((A, A_fd), (B, B_fd)):
        # rtol 1e-5 per entry; entries far below their row's scale compared at that scale
        atol = 1e-7 * np.max(np.abs(J), axis=1, keepdims=True)
        assert np.all(np.abs(J - J_fd) <= 1e-5 * np.abs(J_fd) + atol)
    if case.startswith("drift"):
        Fxf, Fyf, Fxr, Fyr = st.axle_forces(p, jnp.asarray(x), jnp.asarray(u), MU_JAC, MU_JAC)
        Fzr = p.Fz_rear_static + x[st.IDFZ]
        assert float(jnp.hypot(Fxr, Fyr)) == pytest.approx(MU_JAC * Fzr, rel=1e-9)  # saturated


# -- brush saturation at the axle -----------------------------------------------------------------


@pytest.mark.parametrize("beta", [0.0, 0.3])
def test_large_slip_saturates_the_axle_at_mu_fz(beta):
    p = LC500
    V, dFz, mu = 15.0, 1200.0, 0.4
    # rear wheels spinning at twice road speed (lambda = 1), front wheels locked (lambda = -1)
    x = jnp.array([0.0, beta, V, dFz, 0.0, 2 * V / p.R_r, 0.0, 0.0, 0.0])
    Fxf, Fyf, Fxr, Fyr = (float(F) for F in st.axle_forces(p, x, jnp.zeros(4), mu, mu))
    Fzf, Fzr = p.Fz_front_static - dFz, p.Fz_rear_static + dFz
    assert np.hypot(Fxr, Fyr) == pytest.approx(mu * Fzr, rel=1e-12)
    assert np.hypot(Fxf, Fyf) == pytest.approx(mu * Fzf, rel=1e-12)
    assert Fxr > 0 > Fxf  # drive and brake force
    if beta == 0.0:
        assert Fxr == pytest.approx(mu * Fzr, rel=1e-9)
        assert Fxf == pytest.approx(-mu * Fzf, rel=1e-9)


def test_full_throttle_on_ice_accelerates_at_mu_g():
    """Full torque spins both axles up; then the car gains speed at the friction limit mu g."""
    p = NO_DRAG
    mu, V0 = 0.1, 10.0
    u = jnp.array([0.0, p.tau_eng_max, 0.0, 0.0])
    X = np.asarray(rollout(p, st.steady_state(p, V0, e=0.0), u, 0.0, mu, 1000))
    lam_r = (X[:, st.IWR] * p.R_r - X[:, st.IV]) / X[:, st.IV]
    lam_f = (X[:, st.IWF] * p.R_f - X[:, st.IV]) / X[:, st.IV]
    assert lam_r[-1] > 1.0 and lam_f[-1] > 0.5  # both axles spin
    V_dot = np.gradient(X[:, st.IV], DT)[-200:-1]
    np.testing.assert_allclose(V_dot, mu * G, rtol=1e-3)
    # total load is conserved under load transfer, so mu (Fzf + Fzr) = mu m g whatever dFz is,
    # and the load moved to the rear approaches h/L * m * mu g
    assert X[-1, st.IDFZ] == pytest.approx(p.h_cg / p.L * p.m * mu * G, rel=0.01)


def test_only_the_front_wheels_steer_and_their_trigonometry_is_the_steer_angle_s():
    from drifteval.vehicle.double_track import steer_cos_sin

    for delta in (-0.6, -1e-9, 0.0, 0.3, 1.2):
        c, s = (np.asarray(a) for a in steer_cos_sin(jnp.float64(delta)))
        np.testing.assert_allclose(c[:2], np.cos(delta), rtol=1e-15)
        np.testing.assert_allclose(s[:2], np.sin(delta), rtol=1e-15, atol=1e-300)
        assert list(c[2:]) == [1.0, 1.0] and list(s[2:]) == [0.0, 0.0]  # exactly
