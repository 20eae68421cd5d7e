"""OSQP's settings for the MPC's QPs: as accurate as the SQP step needs, and reproducible."""

import numpy as np

from drifteval.control.mpc.controller import get_ocp
from drifteval.control.mpc.ocp import D_STAGE, NX, P_EREF, P_VREF
from drifteval.control.mpc.params import MPCParams
from drifteval.control.mpc.sqp import SQPSolver
from drifteval.scenario.road import paper_road
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import LC500

ROAD = paper_road()
# the strictest OSQP termination: a tight tolerance, the duality gap too (OSQP 1.x's defaults)
TIGHT = dict(osqp_eps=1e-6, osqp_check_dualgap=True, osqp_adaptive_rho=True,
             osqp_check_termination=10, osqp_alpha=1.6, osqp_scaling=10)


def _replans(mp: MPCParams, n: int = 12):
    """``n`` warm replans along a converged plan through the right-hand curve, each from a
    measurement off the plan (a lateral and a yaw disturbance): the scaled SQP steps."""
    ocp = get_ocp(LC500, mp, ROAD.knots_s, ROAD.knots_kappa)
    N = mp.N
    x0 = np.asarray(st.steady_state(LC500, 25.0, e=-1.85, s=300.0))
    u0 = np.array([0.0, 300.0, 0.0, 0.0])
    Z = np.tile(np.concatenate([x0, u0]), (N + 1, 1))
    Z[:, st.IS] = 300.0 + 25.0 * mp.dt_s * np.arange(N + 1)
    P = np.zeros((N + 1, 6))
    P[:, P_VREF], P[:, P_EREF] = 25.0, -1.85
    solver = SQPSolver(ocp)
    Z, info = solver.solve(Z, P, x0, u0, max_iters=15, step_tol=1e-6, osqp_max_iter=20000)
    assert info.status == "ok"
    rng = np.random.default_rng(3)
    steps, infos = [], []
    for _ in range(n):
        x = Z[0, :NX].copy()
        x[st.IE] += rng.normal(0, 0.2)
        x[st.IR] += rng.normal(0, 0.1)
        Z0 = Z.copy()
        Z0[0, :NX] = x
        Z1, info = solver.solve(Z0, P, x, Z0[0, NX:], max_iters=1, step_tol=0.0)
        steps.append(Z1 - Z0)
        infos.append(info)
        Z = Z1
    return steps, infos


def test_default_qp_steps_agree_with_the_strictest_solve():
    """The default ADMM settings stop by the residual test alone; the step they return is the
    strictest solve's to within 5e-3 in scaled units (5 mm, 5 mrad, 5 N m; measured: 1.4e-3,
    and 1.2e-2 with the former settings: adaptive rho, the duality-gap test)."""
    steps, infos = _replans(MPCParams())
    tight, tight_infos = _replans(MPCParams(**TIGHT).replace(osqp_max_iter=20000))
    assert all(i.status == "ok" and i.qp_capped == 0 for i in infos)
    assert all(i.status == "ok" for i in tight_infos)
    # the default needs fewer ADMM iterations than the strictest termination
    assert sum(i.osqp_iters for i in infos) < sum(i.osqp_iters for i in tight_infos)
    for a, b in zip(steps, tight):
        scaled = np.abs(a - b) / D_STAGE
        assert scaled.max() < 5e-3, scaled.max()


def test_same_qps_give_bit_identical_steps():
    """No setting depends on time (OSQP's default adaptive rho does, on the setup time)."""
    a, _ = _replans(MPCParams(), n=6)
    b, _ = _replans(MPCParams(), n=6)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
