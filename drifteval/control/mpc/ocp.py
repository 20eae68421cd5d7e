"""The MPC's optimal control problem (paper eq. (5)) and its QP linearisation in OSQP's order.

Notation (after trajax): the trajectory is ``Z: (N+1, 13)``, stage ``z_i = [x_i (9), u_i (4)]``
with the single-track state and input of :mod:`drifteval.vehicle.single_track`; the stage data
``P: (N+1, NP)`` holds what varies along the horizon (references, another vehicle's predicted
pose); the road's edges (``left``, ``right`` in ``e``) of the road-edge penalty are the OCP's
data (:attr:`OCP.edges_m`, from the scenario's road), so one compilation serves every road. The
decision vector of a QP is the step ``dz`` of the whole trajectory, stage-major (``z_0, z_1,
...``), in SCALED units ``dz_hat = dz / D`` (kN m, tens of m/s, ...) so that OSQP sees numbers
of order one.

QP rows (493 for N = 32):
- ``N*9`` implicit-trapezoid defects ``x_{i+1} - x_i - dt/2 (f_i + f_{i+1}) = 0``, linearised;
- 13 rows fixing ``(x_0, u_0) = (x_meas, u_meas)``;
- ``N*4`` input bounds on ``u_1..u_N``;
- ``N*2`` wheel-speed bounds ``0 <= omega_{f,r} <= omega_max`` on ``x_1..x_N``;
- only for a car with actuator limits the MPC plans with (:func:`actuator_rows`, after the
  rows above, so that without them the QP is the one above entry for entry): ``N`` steering
  rate rows ``|delta_{i+1} - delta_i| <= rate dt`` and ``N`` command rows per lagged input
  (:func:`lag_gains`).

Cost Hessian: Gauss-Newton ``2 J'J`` of the stacked least-squares residuals (all cost terms are
squares, the safety penalties included), so the QP is convex. Gradient: ``jax.grad`` of the cost.

The sparsity pattern comes from the STRUCTURE (dense 9x13 model-Jacobian blocks, 13x13 stage
Hessian blocks), never from the nonzeros of a first QP: at ``dphi = 0`` entries such as
d(sdot)/d(dphi) are exactly zero, and a pattern read off them breaks later (docs/design.md,
"OSQP's sparsity pattern comes from the structure").
Values are computed in JAX directly in CSC order, so the host side is a copy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache, partial
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from drifteval._jax import jax, jnp
from drifteval._precompiled import precompiled
from drifteval._pytree import pack, unpack
from drifteval.control.mpc.params import MPCParams
from drifteval.scenario.road import LANE_WIDTH_M, kappa_at
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import VehicleParams

NX, NU = st.NX, st.NU
NZ = NX + NU
# Stage data columns.
P_VREF, P_EREF, P_OBS_ON, P_OBS_S, P_OBS_E, P_OBS_THETA = range(6)
NP = 6
# Scaling of one stage's variables: state [r, beta, V, dFz, wf, wr, s, dphi, e], input
# [delta, tau_eng, tau_bf, tau_br] (typical magnitudes).
D_STAGE = np.array([1.0, 1.0, 10.0, 1000.0, 10.0, 10.0, 10.0, 1.0, 1.0, 0.1, 1000.0, 1000.0, 1000.0])
# Road edges (left, right) [m] where none are given: the paper's road (one 3.7 m lane each way).
PAPER_EDGES_M = (LANE_WIDTH_M, -LANE_WIDTH_M)


def input_bounds(vp: VehicleParams):
    lo = jnp.stack([-vp.delta_max, 0.0, -vp.tau_brake_f_max, -vp.tau_brake_r_max])
    hi = jnp.stack([vp.delta_max, vp.tau_eng_max, 0.0, 0.0])
    return lo, hi


class ActuatorRows(NamedTuple):
    """Which actuator rows the QP has: part of its structure, so of its compiled programs' keys.
    ``steer_rate``: the steering rate rows; ``lagged``: the inputs (single-track order, 0..3)
    whose lag bounds the command their planned values need. The default, none, is the QP of a
    car the MPC plans for as if its actuators were ideal."""

    steer_rate: bool = False
    lagged: tuple[int, ...] = ()

    @property
    def inputs(self) -> tuple[int, ...]:
        """The input of each block of ``N`` rows, in row order: the steering's rate rows first,
        then each lagged input's command rows."""
        return ((0,) if self.steer_rate else ()) + self.lagged


def actuator_rows(vp: VehicleParams, mp: MPCParams) -> ActuatorRows:
    """The actuator rows of the MPC ``mp`` planning for the car ``vp`` (concrete numbers): rate
    rows for a finite ``steer_rate_limit_radps`` (if ``mp.plan_steer_rate``), command rows for
    each input with a lag (if ``mp.plan_lags``). An ideal car gets none: its QP, its pattern
    and its compiled programs are the ones of the MPC without these options."""
    rate = bool(mp.plan_steer_rate) and math.isfinite(float(vp.steer_rate_limit_radps))
    lagged: tuple[int, ...] = ()
    if mp.plan_lags:
        lagged = (((0,) if float(vp.steer_tau_s) > 0.0 else ())
                  + ((1, 2, 3) if float(vp.torque_tau_s) > 0.0 else ()))
    return ActuatorRows(rate, lagged)


def lag_gains(vp: VehicleParams, dt: float):
    """``g = tau / (tau + dt)`` of each input ``(4,)``, for the command rows
    ``(1 - g) lo <= u_{i+1} - g u_i <= (1 - g) hi`` of a lagged input.

    The OCP's inputs are the APPLIED inputs (after the lag: an input filter whose state is the
    input itself). The controller drives the applied input along the plan's straight line from
    ``u_i`` to ``u_{i+1}`` (the first-order hold, each period's command inverting the lag); a
    lag ``a' = (c - a) / tau`` follows a ramp of slope ``k`` under the command ``c = a + tau k``,
    which lies beyond ``a`` in the direction of the move and is farthest at the ramp's end:
    ``c = u_{i+1} + tau (u_{i+1} - u_i) / dt`` (the lag's implicit-Euler step), the row divided
    by ``1 + tau / dt``. Within the actuator's bounds at every stage's end, the command is within
    them all along the plan; on the first stage too, whose first period's command (at the
    ramp's start) lies between the applied input and the row's. What it forbids: steering
    toward full lock faster than the lag allows (at 100 ms and 0.12 s stages, from 0 at most
    0.28 rad in one stage), and torques falling faster than the lag lets them (an engine torque
    cannot reach 0 faster than ``exp(-t / tau)`` even under a zero command)."""
    tau = jnp.stack([vp.steer_tau_s, vp.torque_tau_s, vp.torque_tau_s, vp.torque_tau_s])
    return tau / (tau + dt)


def _actuator_coo(N: int, rows: ActuatorRows, row0: int):
    """COO ``(rows, cols)`` of the actuator rows from row ``row0``: per block of ``N`` rows (one
    per input of ``rows.inputs``) and per stage ``i = 0..N-1``, the entries on ``u_i`` and
    ``u_{i+1}`` (in that order)."""
    r, c = [], []
    for b, j in enumerate(rows.inputs):
        i = np.arange(N)
        r.append(np.repeat(row0 + b * N + i, 2))
        c.append(np.stack([NZ * i + NX + j, NZ * (i + 1) + NX + j], axis=1).ravel())
    if not r:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    return np.concatenate(r), np.concatenate(c)


def _actuator_values(S: "Structure", vp: VehicleParams, dt: float):
    """The actuator rows' entries of A ``(2 N n_blocks,)`` in :func:`_actuator_coo`'s order, in
    scaled units (each row divided by its input's scale): ``(-1, 1)`` for a rate row,
    ``(-g, 1)`` for a command row."""
    if not S.rows.inputs:
        return jnp.zeros(0)
    g = lag_gains(vp, dt)
    coef = [jnp.ones(())] * int(S.rows.steer_rate) + [g[j] for j in S.rows.lagged]
    return jnp.concatenate([jnp.tile(jnp.stack([-c, jnp.ones(())]), S.N) for c in coef])


def _actuator_bounds(S: "Structure", vp: VehicleParams, dt: float, U):
    """Lower and upper bounds ``(N n_blocks,)`` of the actuator rows on the scaled step from the
    plan's inputs ``U: (N+1, 4)``.

    Rate rows: ``|delta_{i+1} - delta_i| <= rate dt`` for ``i = 0..N-1``, the first row bounding
    ``u_1`` against the pinned ``u_0`` (the applied steering where the command acts). The first
    stage lasts ``dt`` too, though only its first control period is executed before the next
    replan: the controller sends the first-order hold toward ``u_1``, which moves the steering
    by ``(period / dt) (delta_1 - delta_0)`` in that period, at the stage's own mean rate. So
    ``rate dt`` on the first stage is exactly what the car can do now (the controller clips the
    sent move to ``rate period`` all the same). ``rate period`` on it would mistake the replan
    interval for the stage length and hold the whole first stage to a sixth of the rate; a
    looser bound would let the plan count on a first move the car cannot make (both measured:
    docs/models.md, "The car's actuators in the plan")."""
    D_u = jnp.asarray(D_STAGE[NX:])
    lo_u, hi_u = input_bounds(vp)
    g = lag_gains(vp, dt)
    lo, hi = [], []
    if S.rows.steer_rate:
        step = vp.steer_rate_limit_radps * dt
        move = U[1:, 0] - U[:-1, 0]
        lo.append((-step - move) / D_u[0])
        hi.append((step - move) / D_u[0])
    for j in S.rows.lagged:
        c = U[1:, j] - g[j] * U[:-1, j]
        lo.append(((1.0 - g[j]) * lo_u[j] - c) / D_u[j])
        hi.append(((1.0 - g[j]) * hi_u[j] - c) / D_u[j])
    return lo, hi


def _csc_permutation(rows, cols, shape):
    """CSC structure of a COO pattern (no duplicates) and the permutation COO -> CSC order."""
    nnz = len(rows)
    m = sp.coo_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=shape).tocsc()
    m.sort_indices()
    if m.nnz != nnz:
        raise AssertionError("duplicate entries in a QP sparsity pattern")
    perm = m.data.astype(np.int64) - 1
    return perm, m.indices.copy(), m.indptr.copy()


def dynamics(vp: VehicleParams, mp: MPCParams, knots, x, u):
    """Single-track dynamics with the planning friction ``mp.mu_plan`` and the road's
    curvature at ``s``; ``knots = (knots_s, knots_kappa)``."""
    kappa = kappa_at(knots[0], knots[1], x[st.IS])
    return st.derivative(vp, x, u, kappa, mp.mu_plan, mp.mu_plan)


def stage_residual(mp: MPCParams, z, p, edges=PAPER_EDGES_M):
    """Weighted residuals of one stage, ``(n_res,)``; the stage cost is their squared norm.
    ``edges = (left, right)`` [m]: the road edges in ``e`` (the scenario's road's)."""
    x, u = z[:NX], z[NX:]
    e, V, dphi, beta, s = x[st.IE], x[st.IV], x[st.IDPHI], x[st.IBETA], x[st.IS]
    theta = dphi - beta  # body heading w.r.t. the road
    lc, rc = mp.circle_offset_m, mp.circle_radius_m
    offs = jnp.array([lc, -lc])
    e_c = e + offs * jnp.sin(theta)  # the two circle centres (2,)
    s_c = s + offs * jnp.cos(theta)
    # eq. (12) of Brown & Gerdes 2019: penetration of each circle beyond each edge
    pen_left = jax.nn.relu(e_c + rc - edges[0])
    pen_right = jax.nn.relu(edges[1] - (e_c - rc))
    # another vehicle's two circles (its pose in path coordinates), active when P_OBS_ON
    e_o = p[P_OBS_E] + offs * jnp.sin(p[P_OBS_THETA])
    s_o = p[P_OBS_S] + offs * jnp.cos(p[P_OBS_THETA])
    ds = s_c[:, None] - s_o[None, :]
    de = e_c[:, None] - e_o[None, :]
    dist = jnp.sqrt(ds**2 + de**2 + 1e-6)
    pen_obs = (jax.nn.relu(2.0 * rc - dist) * p[P_OBS_ON]).reshape(-1)
    # the optional sideslip bound, soft: an exceedance is penalised, never infeasible (with the
    # default bound of 180 deg this residual and its derivatives are exactly zero)
    beta_excess = jax.nn.relu(jnp.abs(beta) - jnp.deg2rad(mp.beta_max_deg))
    return jnp.concatenate([
        jnp.stack([
            jnp.sqrt(mp.W_e) * (e - p[P_EREF]),
            jnp.sqrt(mp.W_V) * (V - p[P_VREF]),
            jnp.sqrt(mp.W_dphi) * dphi,
            jnp.sqrt(mp.R_delta) * u[0],
        ]),
        jnp.sqrt(mp.R_tau) * u[1:],
        jnp.sqrt(mp.W_road) * jnp.concatenate([pen_left, pen_right]),
        jnp.sqrt(mp.W_collision) * pen_obs,
        jnp.sqrt(mp.W_beta) * beta_excess[None],
    ])


def rate_weights(mp: MPCParams):
    return jnp.stack([mp.S_delta, mp.S_tau, mp.S_tau, mp.S_tau])


def cost(mp: MPCParams, Z, P, edges=PAPER_EDGES_M):
    """Total cost of a trajectory ``Z: (N+1, 13)`` with stage data ``P: (N+1, NP)`` on a road
    with ``edges = (left, right)``."""
    res = jax.vmap(lambda z, p: stage_residual(mp, z, p, edges))(Z, P)
    udot = jnp.diff(Z[:, NX:], axis=0) / mp.dt_s
    return jnp.sum(res**2) + jnp.sum(rate_weights(mp) * udot**2)


def defects(vp: VehicleParams, mp: MPCParams, knots, Z):
    """Implicit-trapezoid defects ``(N, 9)`` (paper eq. (5)); zero on a consistent plan."""
    F = jax.vmap(partial(dynamics, vp, mp, knots))(Z[:, :NX], Z[:, NX:])
    return Z[1:, :NX] - Z[:-1, :NX] - 0.5 * mp.dt_s * (F[1:] + F[:-1])


# -- sparsity from the structure -------------------------------------------------------------------


def _dependency_pattern(fn, points, data):
    """Which outputs of ``fn(z, d): (13,) -> (m,)`` can depend on which input ``z``:
    ``(m, 13)`` bool, over the ``points: (n, 13)`` with data ``data: (n, k)``.

    A NaN tangent is pushed through ``jax.jvp`` along each input direction at each of the
    ``points: (n, 13)``: a structural dependency carries the NaN whatever the primal values
    (``0 * nan`` is nan, so an entry that merely VANISHES at a point, such as d(sdot)/d(dphi)
    at dphi = 0, is still found), and only a branch not taken (a ``max``, a clip, a
    relu) blocks it, which the spread of points covers. The union over the points is the
    pattern; tests check it against Jacobians at other points."""
    seeds = jnp.where(jnp.eye(NZ, dtype=bool), jnp.nan, 0.0)

    def one(z, d, t):
        return jnp.isnan(jax.jvp(lambda z: fn(z, d), (z,), (t,))[1])

    hits = jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(0, 0, None))
    return jnp.any(hits(points, data, seeds), axis=0).T  # (m, 13)


def _pattern_points(n: int, s_max: float) -> np.ndarray:
    """Stage points spread over (beyond) the driving range, every branch of the models taken."""
    rng = np.random.default_rng(20251216)
    lo = np.array([-2.0, -1.5, 0.2, -6e3, 0.0, 0.0, 0.0, -1.5, -6.0, -0.6, 0.0, -5e3, -4e3])
    hi = np.array([2.0, 1.5, 45.0, 6e3, 130.0, 130.0, s_max, 1.5, 6.0, 0.6, 5e3, 0.0, 0.0])
    return lo + (hi - lo) * rng.random((n, NZ))


@lru_cache(maxsize=None)
def model_patterns() -> tuple[np.ndarray, np.ndarray]:
    """Structural patterns of one stage: the model Jacobian ``d f / d z: (9, 13)`` and the cost
    residuals' Jacobian ``d r / d z: (n_res, 13)``.

    The car, the road and the weights are traced data, so the patterns are taken for every
    value of them: at the LC500 on the paper road, with a soft sideslip bound that binds and an
    obstacle that is present (a zero weight multiplies, never cuts, a dependency)."""
    model, residual = _model_patterns()
    return np.asarray(model), np.asarray(residual)


@precompiled
def _model_patterns():
    from drifteval.scenario.road import paper_road
    from drifteval.vehicle.params import LC500

    road = paper_road()
    knots = (jnp.asarray(road.knots_s), jnp.asarray(road.knots_kappa))
    mp = MPCParams(beta_max_deg=5.0)
    points = _pattern_points(512, road.length_m)
    model = _dependency_pattern(lambda z, d: dynamics(LC500, mp, knots, z[:NX], z[NX:]), points,
                                np.zeros((len(points), 1)))
    # an oncoming car near each point, at every distance from -8 to 8 m along the road
    obs = np.zeros((len(points), NP))
    obs[:, P_VREF], obs[:, P_EREF] = 25.0, -1.85
    obs[:, P_OBS_ON], obs[:, P_OBS_E], obs[:, P_OBS_THETA] = 1.0, 1.85, np.pi
    obs[:, P_OBS_S] = points[:, st.IS] + np.linspace(-8.0, 8.0, len(points))
    residual = _dependency_pattern(partial(stage_residual, mp), points, obs)
    return model, residual


class Structure(NamedTuple):
    """The fixed sparsity of the QP of ``N`` stages (:func:`structure`): sizes, the CSC patterns
    of P (upper triangle) and A with their COO->CSC permutations, and the constant parts."""

    N: int
    n_var: int  # QP variables, (N + 1) * 13
    n_con: int  # QP constraints
    A_perm: np.ndarray  # COO -> CSC order of A's values
    A_ind: np.ndarray  # CSC row indices and column pointers of A
    A_ptr: np.ndarray
    blk: tuple[np.ndarray, np.ndarray]  # (rows, cols) of a defect block's nonzeros in (9, 26)
    n_ident: int  # identity rows of A (z_0 fixed, input and wheel-speed bounds)
    P_perm: np.ndarray  # COO -> CSC order of P's values
    P_ind: np.ndarray
    P_ptr: np.ndarray
    P_lm: np.ndarray  # the Levenberg-Marquardt diagonal, in P's CSC order
    P_rate_unit: np.ndarray  # (4, nnz) input-rate Hessian per unit weight, in P's CSC order
    n_stage: int  # P's stage-block entries (before the rate coupling)
    n_cross: int  # P's (u_k, u_k+1) rate-coupling entries
    triu: tuple[np.ndarray, np.ndarray]  # (a, b) of a stage block's upper-triangle entries
    res_cols: np.ndarray  # the stage variables the cost reads
    hess_on_used: np.ndarray  # which stage entries lie in the Gauss-Newton block of res_cols
    hess_ab: tuple[np.ndarray, np.ndarray]  # their positions in that (used x used) block
    rows: ActuatorRows = ActuatorRows()  # the actuator rows, after every other row of A


def _a_pattern(N: int, model: np.ndarray, rows: ActuatorRows, n_con: int, n_var: int):
    """A's pattern: ``(blk_r, blk_c)`` of a defect block's nonzeros in ``(9, 26)``, the number
    of identity rows, and the CSC structure with its COO->CSC permutation. COO order: the
    defect blocks, the identity rows (``z_0`` fixed, input and wheel-speed bounds), the
    actuator rows (:func:`_actuator_coo`)."""
    half = model | np.eye(NX, NZ, dtype=bool)
    blk_r, blk_c = np.nonzero(np.concatenate([half, half], axis=1))  # (nnz,) into (9, 26)
    i = np.arange(N)[:, None]
    a_rows = [(NX * i + blk_r[None, :]).ravel()]
    a_cols = [(NZ * i + blk_c[None, :]).ravel()]
    row0 = N * NX
    ident_cols = list(range(NZ))  # z_0 fixed
    for k in range(1, N + 1):
        ident_cols += [NZ * k + NX + j for j in range(NU)]  # u_k bounds
    for k in range(1, N + 1):
        ident_cols += [NZ * k + st.IWF, NZ * k + st.IWR]  # omega bounds
    a_rows.append(row0 + np.arange(len(ident_cols)))
    a_cols.append(np.array(ident_cols))
    act_r, act_c = _actuator_coo(N, rows, row0 + len(ident_cols))
    if len(act_r):  # only then: without actuator rows the arrays are exactly the plain QP's
        a_rows.append(act_r)
        a_cols.append(act_c)
    a_rows, a_cols = np.concatenate(a_rows), np.concatenate(a_cols)
    perm, ind, ptr = _csc_permutation(a_rows, a_cols, (n_con, n_var))
    return blk_r, blk_c, len(ident_cols), perm, ind, ptr


def structure(N: int, lm_reg: float, rows: ActuatorRows = ActuatorRows()) -> Structure:
    """:func:`_structure`, one object per structure however it is asked for (``rows`` given
    or left out)."""
    return _structure(N, lm_reg, rows)


@lru_cache(maxsize=None)
def _structure(N: int, lm_reg: float, rows: ActuatorRows) -> Structure:
    """Fixed CSC patterns of P (upper triangle) and A for ``N`` stages, the COO->CSC
    permutations, and the constant parts: the identity rows of A, the Levenberg-Marquardt
    diagonal, and the input-rate Hessian pattern per unit weight (its weights are data).
    ``rows``: the actuator rows, appended after all others (none: the QP without them).

    Only structural nonzeros are stored (:func:`model_patterns`): a defect block
    ``[z_i, z_{i+1}]`` holds the model Jacobian's pattern plus the state identity (60 of
    117 entries per stage, with the LC500 model), a stage Hessian block the Gauss-Newton pattern
    of the variables the cost reads plus the diagonal (19 of 91 in the upper triangle). That
    halves OSQP's KKT matrix, and its factorisation and solves with it."""
    model, residual = model_patterns()
    used = residual.any(axis=0)  # the stage variables the cost reads
    n_var, n_con = (N + 1) * NZ, N * NX + NZ + N * NU + N * 2 + N * len(rows.inputs)
    # --- A: defect rows [z_i, z_{i+1}], then identity rows, then the actuator rows.
    blk_r, blk_c, n_ident, A_perm, A_ind, A_ptr = _a_pattern(N, model, rows, n_con, n_var)
    # --- P: stage blocks (upper triangle of the Gauss-Newton pattern and the diagonal), plus the
    # (u_k, u_{k+1}) rate coupling.
    gauss_newton = (residual.T.astype(int) @ residual.astype(int)) > 0  # of 2 J'J
    hess = np.triu(gauss_newton | np.eye(NZ, dtype=bool))
    a, b = np.nonzero(hess)
    k = np.arange(N + 1)[:, None]
    prow = [(NZ * k + a[None, :]).ravel()]
    pcol = [(NZ * k + b[None, :]).ravel()]
    kk = np.arange(N)[:, None]
    j = np.arange(NU)[None, :]
    prow.append((NZ * kk + NX + j).ravel())
    pcol.append((NZ * (kk + 1) + NX + j).ravel())
    prow, pcol = np.concatenate(prow), np.concatenate(pcol)
    P_perm, P_ind, P_ptr = _csc_permutation(prow, pcol, (n_var, n_var))
    # input-rate Hessian 2 S/dt^2 [[1, -1], [-1, 1]] per unit weight w_j = 2 S_j/dt^2 D_j^2
    n_stage = (N + 1) * len(a)
    rate_unit = np.zeros((NU, len(prow)))
    diag_pos = {(int(rr), int(cc)): q for q, (rr, cc) in enumerate(zip(prow, pcol)) if rr == cc}
    for kk_ in range(N + 1):
        for jj in range(NU):
            col = NZ * kk_ + NX + jj
            rate_unit[jj, diag_pos[(col, col)]] += (kk_ > 0) + (kk_ < N)
    for jj in range(NU):
        rate_unit[jj, n_stage + jj :: NU] = -1.0
    # Levenberg-Marquardt term on the scaled step: keeps SQP steps inside the region where
    # the linearised tyres mean something (full steps cycled between a locked and a rolling
    # wheel after an ice patch) and gives OSQP a strictly convex QP.
    lm = np.zeros(len(prow))
    for col in range(NZ * (N + 1)):
        lm[diag_pos[(col, col)]] += lm_reg
    res_cols = np.nonzero(used)[0]
    # the Hessian entries (a, b) as positions in the (used x used) Gauss-Newton block
    where_used = -np.ones(NZ, dtype=int)
    where_used[res_cols] = np.arange(len(res_cols))
    on_used = gauss_newton[a, b]
    return Structure(
        N=N, n_var=n_var, n_con=n_con,
        A_perm=A_perm, A_ind=A_ind, A_ptr=A_ptr, blk=(blk_r, blk_c),
        n_ident=n_ident, P_perm=P_perm, P_ind=P_ind, P_ptr=P_ptr,
        P_lm=lm[P_perm], P_rate_unit=rate_unit[:, P_perm], n_stage=n_stage, n_cross=N * NU,
        triu=(a, b), res_cols=res_cols,
        hess_on_used=on_used, hess_ab=(where_used[a[on_used]], where_used[b[on_used]]),
        rows=rows,
    )


def linearise(S: Structure, vp: VehicleParams, mp: MPCParams, knots, Z, P, x_meas, u_meas,
              edges=PAPER_EDGES_M):
    """QP data at the trajectory ``Z``: ``(Px, q, Ax, l, u, cost, max_defect)``, with ``Px``
    and ``Ax`` in CSC value order of the structure ``S``. Pure JAX in the vehicle ``vp``, the
    MPC's numbers ``mp`` and the road (``knots``, ``edges``), all traced: a new car, new weights
    or a new road never recompile.

    One forward-mode pass per function (``jacfwd`` with ``has_aux``): the model's values (for
    the defects) come with its Jacobian, and the stage residuals (for the cost and its exact
    gradient ``2 J' r``, the cost being their squared norm) with theirs, taken only along the
    variables the cost reads."""
    dt = mp.dt_s
    Dz = jnp.asarray(D_STAGE)
    Dx = Dz[:NX]

    # dynamics: model values and Jacobians at every node, (N+1, 9) and (N+1, 9, 13)
    def f(z):
        y = dynamics(vp, mp, knots, z[:NX], z[NX:])
        return y, y

    J, F = jax.vmap(jax.jacfwd(f, has_aux=True))(Z)
    E = jnp.eye(NX, NZ)
    blk0 = -E[None] - 0.5 * dt * J[:-1]
    blk1 = E[None] - 0.5 * dt * J[1:]
    blk = jnp.concatenate([blk0, blk1], axis=2)  # (N, 9, 26)
    blk = blk * jnp.tile(Dz, 2)[None, None, :] / Dx[None, :, None]
    br, bc = S.blk
    A_parts = [blk[:, br, bc].reshape(-1), jnp.ones(S.n_ident)]
    if S.rows.inputs:  # only then: without actuator rows the program is the plain QP's
        A_parts.append(_actuator_values(S, vp, dt))
    A_coo = jnp.concatenate(A_parts)
    Ax = A_coo[S.A_perm]

    # cost: stage residuals and their Jacobian along the variables the cost reads
    cols = S.res_cols

    def r(z_used, z, p):
        y = stage_residual(mp, z.at[cols].set(z_used), p, edges)
        return y, y

    Jr, R = jax.vmap(jax.jacfwd(r, has_aux=True))(Z[:, cols], Z, P)  # (N+1, n_res, n_used)
    Jr = Jr * Dz[cols][None, None, :]
    H = 2.0 * jnp.einsum("kra,krb->kab", Jr, Jr)  # Gauss-Newton, (N+1, n_used, n_used)
    ha, hb = S.hess_ab
    a, _ = S.triu
    on_used = np.nonzero(S.hess_on_used)[0]
    stage = jnp.zeros((Z.shape[0], len(a))).at[:, on_used].set(H[:, ha, hb])
    P_coo = jnp.concatenate([stage.reshape(-1), jnp.zeros(S.n_cross)])
    w_rate = 2.0 * rate_weights(mp) / dt**2 * Dz[NX:] ** 2
    Px = P_coo[S.P_perm] + S.P_lm + w_rate @ S.P_rate_unit
    U = Z[:, NX:]
    rate_cost, rate_grad = jax.value_and_grad(
        lambda U: jnp.sum(rate_weights(mp) * (jnp.diff(U, axis=0) / dt) ** 2)
    )(U)
    J_cost = jnp.sum(R**2) + rate_cost
    grad = jnp.zeros_like(Z).at[:, cols].set(2.0 * jnp.einsum("kra,kr->ka", Jr, R))
    q = (grad + jnp.zeros_like(Z).at[:, NX:].set(rate_grad * Dz[NX:])).reshape(-1)

    # constraint bounds on the scaled step
    d = (Z[1:, :NX] - Z[:-1, :NX] - 0.5 * dt * (F[1:] + F[:-1])) / Dx[None, :]
    l, u = _row_bounds(S, vp, dt, Z, d, x_meas, u_meas)
    return Px, q, Ax, l, u, J_cost, jnp.max(jnp.abs(d))


def _row_bounds(S: Structure, vp: VehicleParams, dt: float, Z, d, x_meas, u_meas):
    """Lower and upper bounds ``(n_con,)`` of every row on the scaled step at ``Z``, from the
    scaled defects ``d: (N, 9)``, in row order."""
    Dz = jnp.asarray(D_STAGE)
    Dx = Dz[:NX]
    lo_u, hi_u = input_bounds(vp)
    U = Z[1:, NX:]
    W = Z[1:, [st.IWF, st.IWR]]
    z0 = jnp.concatenate([x_meas, u_meas])
    fix = (z0 - Z[0]) / Dz
    l = [
        -d.reshape(-1), fix,
        ((lo_u[None, :] - U) / Dz[NX:][None, :]).reshape(-1),
        ((0.0 - W) / Dx[st.IWF]).reshape(-1),
    ]
    u = [
        -d.reshape(-1), fix,
        ((hi_u[None, :] - U) / Dz[NX:][None, :]).reshape(-1),
        ((vp.omega_max - W) / Dx[st.IWF]).reshape(-1),
    ]
    if S.rows.inputs:  # only then: without actuator rows the program is the plain QP's
        lo_act, hi_act = _actuator_bounds(S, vp, dt, Z[:, NX:])
        l, u = l + lo_act, u + hi_act
    return jnp.concatenate(l), jnp.concatenate(u)


def pack_data(vp: VehicleParams, mp: MPCParams, knots,
              edges=PAPER_EDGES_M) -> tuple[np.ndarray, tuple]:
    """The linearisation's constant arguments as one flat vector and its (hashable) layout:
    one argument to dispatch per replan instead of ~60 leaves. The static fields of ``mp`` the
    linearisation does not read are normalised away (the solver's settings, and the switches
    that act through the controller or through the structure, which keys the programs), so a
    change of them does not recompile."""
    return pack((vp, mp.replace(**_SOLVER_ONLY), knots, np.asarray(edges, dtype=float)))


_SOLVER_ONLY = dict(
    sqp_iters=1, sqp_iters_cold=1, sqp_step_tol=1e-3, osqp_eps=1e-3, osqp_warm_duals=True,
    osqp_max_iter=1, osqp_scaling=0, osqp_rho=1.0, osqp_adaptive_rho=True,
    osqp_check_dualgap=True, osqp_check_termination=10, osqp_alpha=1.6, compensate_latency=True,
    compensate_actuators=True, plan_steer_rate=True, plan_lags=True,
)


def linearise_packed(S: Structure, data, inp, layout):
    """:func:`linearise` with one input vector ``inp = [Z, P, x_meas, u_meas]`` (ravelled)
    and one output vector ``[Px, q, Ax, l, u, cost, max_defect]``: one transfer each way."""
    vp, mp, knots, edges = unpack(data, layout)
    N1 = S.N + 1
    Z = inp[: N1 * NZ].reshape(N1, NZ)
    P = inp[N1 * NZ : N1 * (NZ + NP)].reshape(N1, NP)
    x_meas = inp[N1 * (NZ + NP) : N1 * (NZ + NP) + NX]
    u_meas = inp[N1 * (NZ + NP) + NX :]
    Px, q, Ax, l, u, c, dmax = linearise(S, vp, mp, knots, Z, P, x_meas, u_meas, edges)
    return jnp.concatenate([Px, q, Ax, l, u, jnp.stack([c, dmax])])


def split_packed(S: Structure, out: np.ndarray):
    """The seven parts of :func:`linearise_packed`'s output (views)."""
    sizes = [len(S.P_perm), S.n_var, len(S.A_perm), S.n_con, S.n_con, 1, 1]
    parts, i = [], 0
    for n in sizes:
        parts.append(out[i : i + n])
        i += n
    return parts[:5] + [parts[5][0], parts[6][0]]


def _compiled(N: int, lm_reg: float, rows: ActuatorRows = ActuatorRows()) -> dict:
    """:func:`_compiled_for`, one set of programs per structure however it is asked for."""
    return _compiled_for(N, lm_reg, rows)


@lru_cache(maxsize=None)
def _compiled_for(N: int, lm_reg: float, rows: ActuatorRows) -> dict:
    """The jitted functions for one horizon length and set of actuator rows: one compilation
    serves every vehicle, weight set and road of that structure (the knots are data too; the
    rate limit and the lags are data of the rows)."""
    S = structure(N, lm_reg, rows)
    tag = f"N={N},lm_reg={float(lm_reg).hex()}"
    if rows.inputs:  # the plain QP keeps its tag (and its stored programs)
        tag += f",steer_rate={int(rows.steer_rate)},lagged={','.join(map(str, rows.lagged))}"
    return {
        # S is fixed by the source, (N, lm_reg) and the rows: the tag keys the stored programs
        "linearise": precompiled(partial(linearise_packed, S), static_argnames=("layout",),
                                 tag=tag, name=f"{__name__}.linearise_packed"),
        "cost": jax.jit(cost),
        "defects": jax.jit(defects),
    }


@dataclass(frozen=True)
class OCP:
    """The OCP of one vehicle and one MPC tuning on one road: a binding of the pure functions
    above to their data; cheap to build (the compiled functions are shared, see
    :func:`_compiled`). ``edges_m = (left, right)``: the road's edges [m] (``Road.left_edge_m``,
    ``Road.right_edge_m``)."""

    vp: VehicleParams
    mp: MPCParams
    knots_s: tuple[float, ...]
    knots_kappa: tuple[float, ...]
    edges_m: tuple[float, float] = PAPER_EDGES_M

    @cached_property
    def knots(self):
        return (jnp.asarray(self.knots_s, dtype=jnp.float64),
                jnp.asarray(self.knots_kappa, dtype=jnp.float64))

    @cached_property
    def edges(self):
        return jnp.asarray(self.edges_m, dtype=jnp.float64)

    def f(self, x, u):
        return dynamics(self.vp, self.mp, self.knots, x, u)

    @cached_property
    def rows(self) -> ActuatorRows:
        """The actuator rows of this car and tuning (:func:`actuator_rows`)."""
        return actuator_rows(self.vp, self.mp)

    @property
    def structure(self) -> Structure:
        return structure(self.mp.N, self.mp.sqp_lm_reg, self.rows)

    @property
    def n_var(self) -> int:
        return self.structure.n_var

    @property
    def n_con(self) -> int:
        return self.structure.n_con

    def csc(self, which: str, values) -> sp.csc_matrix:
        S = self.structure
        if which == "P":
            return sp.csc_matrix((values, S.P_ind, S.P_ptr), shape=(self.n_var, self.n_var))
        return sp.csc_matrix((values, S.A_ind, S.A_ptr), shape=(self.n_con, self.n_var))

    @property
    def _fns(self) -> dict:
        return _compiled(self.mp.N, self.mp.sqp_lm_reg, self.rows)

    @cached_property
    def packed(self):
        """``(data, layout)`` of :func:`pack_data`, the data on the device."""
        flat, layout = pack_data(self.vp, self.mp, self.knots, self.edges_m)
        return jnp.asarray(flat), layout

    @cached_property
    def _linearise(self):
        return self._fns["linearise"].bind(layout=self.packed[1])

    def linearise_vector(self, inp: np.ndarray) -> np.ndarray:
        """:func:`linearise_packed` on ``inp = [Z, P, x_meas, u_meas]``, as a host array."""
        return np.asarray(self._linearise(self.packed[0], inp))

    def jitted_linearise(self, Z, P, x_meas, u_meas):
        """``(Px, q, Ax, l, u, cost, max_defect)`` at ``Z`` (host arrays)."""
        inp = np.concatenate([np.ravel(Z), np.ravel(P), np.ravel(x_meas), np.ravel(u_meas)])
        return tuple(split_packed(self.structure, self.linearise_vector(inp.astype(float))))

    def jitted_cost(self, Z, P):
        return self._fns["cost"](self.mp, Z, P, self.edges)

    def jitted_defects(self, Z):
        return self._fns["defects"](self.vp, self.mp, self.knots, Z)
