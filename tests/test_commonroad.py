"""Eq. (1) against an independent implementation: CommonRoad's single-track model
(`commonroad-vehicle-models`, ``vehiclemodels.vehicle_dynamics_st``, Althoff et al.).

CommonRoad's model has linear tyres with cornering stiffness ``mu C_S Fz`` per axle and one
``C_S`` for both axles, at a constant speed (input: steer rate and acceleration). Ours has brush
tyres of stiffness ``C_f``, ``C_r`` and wheel-speed states. They describe the same car when
``C_f / Fz_f = C_r / Fz_r = mu C_S`` (which makes it neutral-steer, K_us = 0), with no drag and
free-rolling wheels, in the linear range of the brush (small steer, high mu).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip(
    "vehiclemodels", reason="the reference model needs the PyPI package commonroad-vehicle-models"
)
from scipy.integrate import solve_ivp
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

from drifteval.vehicle import integrators
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import LC500

C_PER_LOAD = 10.0  # 1/rad: axle cornering stiffness per newton of axle load, both axles
MU = 1.0
DT = 1e-3
T_END = 3.0

_BASE = LC500.replace(drag_quad=0.0, drag_roll=0.0)
OURS = _BASE.replace(C_f=C_PER_LOAD * _BASE.Fz_front_static, C_r=C_PER_LOAD * _BASE.Fz_rear_static)


def commonroad_params():
    """CommonRoad's BMW 320i with our car's mass, inertia, geometry and cornering stiffness."""
    cr = parameters_vehicle2()
    cr.m, cr.I_z, cr.a, cr.b, cr.h_s = OURS.m, OURS.I_z, OURS.a, OURS.b, OURS.h_cg
    # vehicle_dynamics_st: mu = p_dy1, C_S = -p_ky1 / p_dy1, so mu C_S = -p_ky1
    cr.tire.p_dy1 = MU
    cr.tire.p_ky1 = -C_PER_LOAD
    return cr


def commonroad_run(V, delta):
    """Step steer held by a zero steer rate; ``(r, beta)`` each ``(n,)`` at ``DT`` spacing."""
    cr = commonroad_params()
    x0 = [0.0, 0.0, delta, V, 0.0, 0.0, 0.0]  # sx, sy, delta, v, psi, psidot, beta
    t_eval = np.arange(1, int(round(T_END / DT)) + 1) * DT
    sol = solve_ivp(lambda t, x: vehicle_dynamics_st(x, [0.0, 0.0], cr), (0.0, T_END), x0,
                    t_eval=t_eval, method="DOP853", rtol=1e-10, atol=1e-12)
    assert sol.success
    np.testing.assert_allclose(sol.y[3], V)  # constant speed, steer angle held
    np.testing.assert_allclose(sol.y[2], delta)
    return sol.y[5], sol.y[6]


@partial(jax.jit, static_argnames=("n_steps",))
def our_run(x0, u, n_steps):
    step = integrators.rk4(lambda x, u: st.derivative(OURS, x, u, 0.0, MU, MU), DT)

    def body(x, _):
        x = step(x, u)
        return x, x

    return jax.lax.scan(body, x0, None, length=n_steps)[1]


def test_commonroad_parameters_describe_our_axles():
    cr = commonroad_params()
    C_S = -cr.tire.p_ky1 / cr.tire.p_dy1
    g = 9.81
    assert cr.tire.p_dy1 * C_S * cr.m * g * cr.b / (cr.a + cr.b) == pytest.approx(OURS.C_f)
    assert cr.tire.p_dy1 * C_S * cr.m * g * cr.a / (cr.a + cr.b) == pytest.approx(OURS.C_r)
    assert OURS.K_us == pytest.approx(0.0, abs=1e-12)


# lateral acceleration ~0.2 m/s^2: the brush's softening Fy / (3 mu Fz) stays below 1 %
@pytest.mark.parametrize("V, delta", [(15.0, 0.002), (25.0, 0.001)])
def test_step_steer_matches_commonroad_single_track(V, delta):
    r_cr, beta_cr = commonroad_run(V, delta)
    X = np.asarray(our_run(st.steady_state(OURS, V, e=0.0), jnp.array([delta, 0.0, 0.0, 0.0]),
                           r_cr.size))
    r, beta = X[:, st.IR], X[:, st.IBETA]
    assert abs(X[-1, st.IV] - V) < 1e-3 * V  # free rolling, no drag: the speed holds too
    # whole trajectories: the rise and settling of the step response, then the steady state
    assert np.max(np.abs(r - r_cr)) < 0.01 * np.max(np.abs(r_cr))
    assert np.max(np.abs(beta - beta_cr)) < 0.03 * np.max(np.abs(beta_cr))
    # both at the neutral-steer steady state r = V delta / L, reached well within T_END
    assert r_cr[-1] == pytest.approx(V * delta / OURS.L, rel=1e-3)
    assert r[-1] == pytest.approx(V * delta / OURS.L, rel=0.01)
    # the test is not trivially passed by a slow start: half the steady yaw rate by 0.3 s
    assert r_cr[int(0.3 / DT)] > 0.5 * r_cr[-1]
