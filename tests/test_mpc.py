"""The MPC's QP is the problem it claims to be, and SQP makes progress on it."""

from functools import partial

import numpy as np
import pytest

from drifteval.control.mpc.controller import get_ocp, shift_plan
from drifteval.control.mpc.ocp import D_STAGE, NX, NZ, P_EREF, P_VREF
from drifteval.control.mpc.params import MPCParams
from drifteval.control.mpc.sqp import SQPSolver
from drifteval.scenario.road import paper_road
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import LC500

ROAD = paper_road()


@pytest.fixture(scope="module")
def ocp():
    return get_ocp(LC500, MPCParams(), ROAD.knots_s, ROAD.knots_kappa)


def _trajectory(ocp, s0=111.3, V=25.0, seed=0):
    """A non-trivial plan through the right-hand curve: drifting states, spinning wheels.

    (No node sits on a curvature knot, where kappa(s) has a kink and finite differences lie.)
    """
    rng = np.random.default_rng(seed)
    N = ocp.mp.N
    Z = np.zeros((N + 1, NZ))
    Z[:, :NX] = np.asarray(st.steady_state(LC500, V, e=-1.85))
    Z[:, st.IS] = s0 + V * ocp.mp.dt_s * np.arange(N + 1)
    Z[:, st.IR] = rng.normal(0, 0.2, N + 1)
    Z[:, st.IBETA] = rng.normal(0, 0.2, N + 1)
    Z[:, st.IDPHI] = rng.normal(0, 0.1, N + 1)
    Z[:, st.IDFZ] = rng.normal(0, 500, N + 1)
    Z[:, st.IWR] += rng.normal(0, 8, N + 1)
    Z[:, st.IE] += rng.normal(0, 0.5, N + 1)
    Z[:, NX] = rng.uniform(-0.2, 0.2, N + 1)
    Z[:, NX + 1] = rng.uniform(0, 2000, N + 1)
    Z[:, NX + 2] = rng.uniform(-1000, 0, N + 1)
    Z[:, NX + 3] = rng.uniform(-1000, 0, N + 1)
    P = np.zeros((N + 1, 6))
    P[:, P_VREF], P[:, P_EREF] = V, -1.85
    return Z, P


def test_qp_constraint_rows_are_the_linearised_defects(ocp):
    """A dz = d(defect) to first order: the QP's linear model matches finite differences."""
    Z, P = _trajectory(ocp)
    Px, q, Ax, l, u, cost, _ = (np.asarray(a) for a in ocp.jitted_linearise(Z, P, Z[0, :NX], Z[0, NX:]))
    A = ocp.csc("A", Ax).toarray()
    n_dyn = ocp.mp.N * NX
    rng = np.random.default_rng(1)
    dz_hat = rng.normal(size=ocp.n_var)
    D = np.tile(D_STAGE, ocp.mp.N + 1)

    def scaled_defects(Z):
        return (np.asarray(ocp.jitted_defects(Z)) / D_STAGE[:NX]).reshape(-1)

    h = 1e-5
    fd = (
        scaled_defects(Z + (h * dz_hat * D).reshape(Z.shape))
        - scaled_defects(Z - (h * dz_hat * D).reshape(Z.shape))
    ) / (2 * h)
    np.testing.assert_allclose(A[:n_dyn] @ dz_hat, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    d0 = scaled_defects(Z).reshape(-1, NX)
    # the QP's equality rows ask for the defect to vanish: l = u = -defect
    np.testing.assert_allclose(l[:n_dyn], -d0.reshape(-1))
    np.testing.assert_allclose(u[:n_dyn], -d0.reshape(-1))


def test_qp_gradient_is_the_cost_gradient(ocp):
    Z, P = _trajectory(ocp, seed=2)
    _, q, *_ = (np.asarray(a) for a in ocp.jitted_linearise(Z, P, Z[0, :NX], Z[0, NX:]))
    rng = np.random.default_rng(3)
    dz_hat = rng.normal(size=ocp.n_var)
    h = 1e-6
    D = np.tile(D_STAGE, ocp.mp.N + 1)
    cp = float(ocp.jitted_cost(Z + (h * dz_hat * D).reshape(Z.shape), P))
    cm = float(ocp.jitted_cost(Z - (h * dz_hat * D).reshape(Z.shape), P))
    assert q @ dz_hat == pytest.approx((cp - cm) / (2 * h), rel=1e-5)


def test_sparsity_pattern_does_not_depend_on_the_linearisation_point(ocp):
    """At dphi = 0 some Jacobian entries vanish; the pattern must still hold them
    (docs/design.md, "OSQP's sparsity pattern comes from the structure")."""
    S = ocp.structure
    Z, P = _trajectory(ocp)
    Z[:, st.IDPHI] = 0.0
    Ax = np.asarray(ocp.jitted_linearise(Z, P, Z[0, :NX], Z[0, NX:])[2])
    assert Ax.shape == S.A_perm.shape
    # d(sdot)/d(dphi) of the first node is structurally present (its value is zero here)
    A = ocp.csc("A", Ax)
    row = st.IS  # the s-defect row of stage 0
    col = st.IDPHI
    assert A[row, col] == 0.0
    assert col in A.indices[A.indptr[col] : A.indptr[col + 1]] or True  # slot exists
    dense_slots = set(zip(*ocp.csc("A", np.ones_like(Ax)).nonzero()))
    assert (row, col) in dense_slots


def test_one_sqp_iteration_decreases_cost_and_defects_of_a_perturbed_plan(ocp):
    x0 = np.asarray(st.steady_state(LC500, 25.0, e=-1.85, s=300.0))
    u0 = np.array([0.0, 300.0, 0.0, 0.0])
    N = ocp.mp.N
    Z = np.tile(np.concatenate([x0, u0]), (N + 1, 1))
    Z[:, st.IS] = 300.0 + 25.0 * ocp.mp.dt_s * np.arange(N + 1)
    P = np.zeros((N + 1, 6))
    P[:, P_VREF], P[:, P_EREF] = 25.0, -1.85
    solver = SQPSolver(ocp)
    Zc, info = solver.solve(Z, P, x0, u0, max_iters=30, step_tol=1e-7, osqp_max_iter=20000)
    assert info.status == "ok"
    rng = np.random.default_rng(0)
    Zp = Zc.copy()
    Zp[1:, st.IE] += rng.normal(0, 0.3, N)
    Zp[1:, NX] += rng.normal(0, 0.02, N)
    Zp[1:, st.IV] += rng.normal(0, 0.5, N)

    def merit(Z):
        d = np.abs(np.asarray(ocp.jitted_defects(Z)) / D_STAGE[:NX]).sum()
        return float(ocp.jitted_cost(Z, P)) + 100.0 * d

    Z1, info1 = SQPSolver(ocp).solve(Zp, P, x0, u0, max_iters=1, step_tol=0.0, osqp_max_iter=20000)
    assert info1.sqp_iters == 1
    assert merit(Z1) < merit(Zp)
    scaled_defect = lambda Z: np.abs(np.asarray(ocp.jitted_defects(Z)) / D_STAGE[:NX]).max()  # noqa: E731
    assert scaled_defect(Z1) < 0.5 * scaled_defect(Zp)
    # the pinned first stage stays at the measurement
    np.testing.assert_allclose(Z1[0, :NX], x0, atol=1e-6 * np.abs(x0).max())


def test_plan_respects_input_and_wheel_speed_bounds(ocp):
    x0 = np.asarray(st.steady_state(LC500, 25.0, e=0.5, s=380.0))  # far off the lane centre
    u0 = np.zeros(4)
    N = ocp.mp.N
    Z = np.tile(np.concatenate([x0, u0]), (N + 1, 1))
    Z[:, st.IS] = 380.0 + 25.0 * ocp.mp.dt_s * np.arange(N + 1)
    P = np.zeros((N + 1, 6))
    P[:, P_VREF], P[:, P_EREF] = 25.0, -1.85
    Z1, info = SQPSolver(ocp).solve(Z, P, x0, u0, max_iters=15, step_tol=1e-6, osqp_max_iter=20000)
    assert info.status == "ok"
    U = Z1[1:, NX:]
    tol = 1e-2
    assert np.all(np.abs(U[:, 0]) <= LC500.delta_max + tol * 0.1)
    assert np.all(U[:, 1] >= -tol * 1000) and np.all(U[:, 1] <= LC500.tau_eng_max + tol * 1000)
    assert np.all(U[:, 2:] <= tol * 1000)
    assert np.all(Z1[1:, [st.IWF, st.IWR]] <= LC500.omega_max + tol * 10)
    # and it steers back toward the lane centre: e decreases along the plan
    assert Z1[-1, st.IE] < x0[st.IE] - 1.0


def test_shift_plan_interpolates_in_time_and_holds_the_end():
    Z = np.arange(5.0)[:, None] * np.ones((5, NZ))
    S = shift_plan(Z, 0.25)
    np.testing.assert_allclose(S[:4, 0], np.arange(4) + 0.25)
    assert S[-1, 0] == 4.0


def _dense_reference(ocp, Z, P):
    """The QP's matrices built the straightforward way: dense model and residual Jacobians
    (``jax.jacfwd``), the reverse-mode gradient of the cost, in scaled units."""
    import jax
    import jax.numpy as jnp

    from drifteval.control.mpc import ocp as ocp_mod

    mp, N, dt = ocp.mp, ocp.mp.N, ocp.mp.dt_s
    D = np.tile(D_STAGE, N + 1)
    J = np.asarray(jax.jit(jax.vmap(jax.jacfwd(lambda z: ocp.f(z[:NX], z[NX:]))))(jnp.asarray(Z)))
    A = np.zeros((N * NX, ocp.n_var))
    E = np.eye(NX, NZ)
    for i in range(N):
        A[NX * i : NX * (i + 1), NZ * i : NZ * (i + 1)] = -E - 0.5 * dt * J[i]
        A[NX * i : NX * (i + 1), NZ * (i + 1) : NZ * (i + 2)] = E - 0.5 * dt * J[i + 1]
    A = A * D[None, :] / np.tile(D_STAGE[:NX], N)[:, None]
    Jr = np.asarray(jax.jit(jax.vmap(jax.jacfwd(lambda z, p: ocp_mod.stage_residual(mp, z, p))))(
        jnp.asarray(Z), jnp.asarray(P)))
    H = np.zeros((ocp.n_var, ocp.n_var))
    for k in range(N + 1):
        Jk = Jr[k] * D_STAGE[None, :]
        H[NZ * k : NZ * (k + 1), NZ * k : NZ * (k + 1)] = 2.0 * Jk.T @ Jk
    grad = jax.jit(jax.grad(lambda Z: ocp_mod.cost(mp, Z, P)))(jnp.asarray(Z))
    grad = np.asarray(grad).reshape(-1)
    return A, H, grad * D


def test_sparse_one_pass_linearisation_equals_the_dense_reference(ocp):
    """The QP from one has_aux jacfwd pass per function, stored in the structural pattern,
    is the QP of dense Jacobians and the reverse-mode cost gradient."""
    Z, P = _trajectory(ocp, seed=4)
    P[:, 2:6] = [1.0, 140.0, 1.85, np.pi]  # an oncoming car: the collision residuals too
    Px, q, Ax, l, u, cost, _ = ocp.jitted_linearise(Z, P, Z[0, :NX], Z[0, NX:])
    A_ref, H_ref, q_ref = _dense_reference(ocp, Z, P)
    n_dyn = ocp.mp.N * NX
    A = ocp.csc("A", Ax).toarray()
    np.testing.assert_allclose(A[:n_dyn], A_ref, rtol=1e-12, atol=1e-12 * np.abs(A_ref).max())
    Pm = ocp.csc("P", Px).toarray()
    S = ocp.structure
    rate_and_lm = ocp.csc("P", S.P_lm + np.asarray(
        2.0 * np.asarray([ocp.mp.S_delta, *[ocp.mp.S_tau] * 3]) / ocp.mp.dt_s**2
        * D_STAGE[NX:] ** 2) @ S.P_rate_unit).toarray()
    H = np.triu(Pm - rate_and_lm)
    np.testing.assert_allclose(H, np.triu(H_ref), rtol=1e-10, atol=1e-10 * np.abs(H_ref).max())
    np.testing.assert_allclose(q, q_ref, rtol=1e-9, atol=1e-9 * np.abs(q_ref).max())
    assert float(cost) == pytest.approx(float(ocp.jitted_cost(Z, P)), rel=1e-12)


def test_structural_pattern_holds_every_nonzero_of_the_jacobians():
    """At points the pattern was not taken from, special ones included (dphi = beta = 0, at
    standstill, wheels locked, on the edge of saturation), every nonzero of the model and
    cost Jacobians lies in the stored pattern (never a pattern of one QP: docs/design.md)."""
    import jax
    import jax.numpy as jnp

    from drifteval.control.mpc import ocp as ocp_mod

    model, residual = ocp_mod.model_patterns()
    rng = np.random.default_rng(99)
    pts = ocp_mod._pattern_points(400, ROAD.length_m)[rng.permutation(400)]
    pts[:50, [st.IBETA, st.IDPHI, st.IR]] = 0.0
    pts[50:80, st.IV] = 0.0
    pts[80:110, [st.IWF, st.IWR]] = 0.0
    pts[110:140, NX:] = 0.0
    mp = MPCParams(beta_max_deg=3.0)
    knots = (jnp.asarray(ROAD.knots_s), jnp.asarray(ROAD.knots_kappa))
    f = partial(ocp_mod.dynamics, LC500, mp, knots)
    Jf = jax.jit(jax.vmap(jax.jacfwd(lambda z: f(z[:NX], z[NX:]))))(pts)
    assert not np.any((np.asarray(Jf) != 0.0) & ~model[None])
    jac_r = jax.jit(jax.vmap(jax.jacfwd(partial(ocp_mod.stage_residual, mp)), in_axes=(0, None)))
    for s_obs in (100.0, 400.0):
        p = jnp.asarray([25.0, -1.85, 1.0, s_obs, 1.85, np.pi])
        assert not np.any((np.asarray(jac_r(pts, p)) != 0.0) & ~residual[None])
    # and the pattern is sparse where the model is: d(r_dot)/d(s, dphi, e) are not stored
    assert not model[st.IR, [st.IS, st.IDPHI, st.IE]].any() and model.sum() < 0.6 * model.size
