"""The MPC's optimal control problem (paper eq. (5)) and its QP linearisation in OSQP's order.

Notation (after trajax): the trajectory is ``Z: (N+1, 13)``, stage ``z_i = [x_i (9), u_i (4)]``
with the single-track state and input of :mod:`drifteval.vehicle.single_track`; the stage data
``P: (N+1, NP)`` holds what varies along the horizon (references, another vehicle's predicted
pose). The decision vector of a QP is the step ``dz`` of the whole trajectory, stage-major
(``z_0, z_1, ...``), in SCALED units ``dz_hat = dz / D`` (kN m, tens of m/s, ...) so that OSQP
sees numbers of order one.

QP rows (493 for N = 32):
- ``N*9`` implicit-trapezoid defects ``x_{i+1} - x_i - dt/2 (f_i + f_{i+1}) = 0``, linearised;
- 13 rows fixing ``(x_0, u_0) = (x_meas, u_meas)``;
- ``N*4`` input bounds on ``u_1..u_N``;
- ``N*2`` wheel-speed bounds ``0 <= omega_{f,r} <= omega_max`` on ``x_1..x_N``.

Cost Hessian: Gauss-Newton ``2 J'J`` of the stacked least-squares residuals (all cost terms are
squares, the safety penalties included), so the QP is convex. Gradient: ``jax.grad`` of the cost.

The sparsity pattern comes from the STRUCTURE (dense 9x13 model-Jacobian blocks, 13x13 stage
Hessian blocks), never from the nonzeros of a first QP: at ``dphi = 0`` entries such as
d(sdot)/d(dphi) are exactly zero, and a pattern read off them breaks later (design.md).
Values are computed in JAX directly in CSC order, so the host side is a copy.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from drifteval.control.mpc.params import MPCParams
from drifteval.scenario.road import kappa_at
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
ROAD_LEFT_M, ROAD_RIGHT_M = 3.7, -3.7


def input_bounds(vp: VehicleParams):
    lo = jnp.stack([-vp.delta_max, 0.0, -vp.tau_brake_f_max, -vp.tau_brake_r_max])
    hi = jnp.stack([vp.delta_max, vp.tau_eng_max, 0.0, 0.0])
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


def stage_residual(mp: MPCParams, z, p):
    """Weighted residuals of one stage, ``(n_res,)``; the stage cost is their squared norm."""
    x, u = z[:NX], z[NX:]
    e, V, dphi, beta, s = x[st.IE], x[st.IV], x[st.IDPHI], x[st.IBETA], x[st.IS]
    theta = dphi - beta  # body heading w.r.t. the road
    lc, rc = mp.circle_offset_m, mp.circle_radius_m
    offs = jnp.array([lc, -lc])
    e_c = e + offs * jnp.sin(theta)  # the two circle centres (2,)
    s_c = s + offs * jnp.cos(theta)
    # eq. (12) of Brown & Gerdes 2019: penetration of each circle beyond each edge
    pen_left = jax.nn.relu(e_c + rc - ROAD_LEFT_M)
    pen_right = jax.nn.relu(ROAD_RIGHT_M - (e_c - rc))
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
    ])  # fmt: skip


def rate_weights(mp: MPCParams):
    return jnp.stack([mp.S_delta, mp.S_tau, mp.S_tau, mp.S_tau])


def cost(mp: MPCParams, Z, P):
    """Total cost of a trajectory ``Z: (N+1, 13)`` with stage data ``P: (N+1, NP)``."""
    res = jax.vmap(partial(stage_residual, mp))(Z, P)
    udot = jnp.diff(Z[:, NX:], axis=0) / mp.dt_s
    return jnp.sum(res**2) + jnp.sum(rate_weights(mp) * udot**2)


def defects(vp: VehicleParams, mp: MPCParams, knots, Z):
    """Implicit-trapezoid defects ``(N, 9)`` (paper eq. (5)); zero on a consistent plan."""
    F = jax.vmap(partial(dynamics, vp, mp, knots))(Z[:, :NX], Z[:, NX:])
    return Z[1:, :NX] - Z[:-1, :NX] - 0.5 * mp.dt_s * (F[1:] + F[:-1])


@lru_cache(maxsize=None)
def structure(N: int, lm_reg: float) -> dict:
    """Fixed CSC patterns of P (upper triangle) and A for ``N`` stages, the COO->CSC
    permutations, and the constant parts: the identity rows of A, the Levenberg-Marquardt
    diagonal, and the input-rate Hessian pattern per unit weight (its weights are data)."""
    n_var, n_con = (N + 1) * NZ, N * NX + NZ + N * NU + N * 2
    # --- A: defect rows with dense [z_i, z_{i+1}] blocks, then identity rows.
    i, r, c = np.meshgrid(np.arange(N), np.arange(NX), np.arange(2 * NZ), indexing="ij")
    rows = [(NX * i + r).ravel()]
    cols = [(NZ * i + c).ravel()]
    row0 = N * NX
    ident_cols = list(range(NZ))  # z_0 fixed
    for k in range(1, N + 1):
        ident_cols += [NZ * k + NX + j for j in range(NU)]  # u_k bounds
    for k in range(1, N + 1):
        ident_cols += [NZ * k + st.IWF, NZ * k + st.IWR]  # omega bounds
    rows.append(row0 + np.arange(len(ident_cols)))
    cols.append(np.array(ident_cols))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    A_perm, A_ind, A_ptr = _csc_permutation(rows, cols, (n_con, n_var))
    # --- P: 13x13 upper-triangular stage blocks, plus the (u_k, u_{k+1}) rate coupling.
    a, b = np.triu_indices(NZ)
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
    return dict(
        n_var=n_var, n_con=n_con,
        A_perm=A_perm, A_ind=A_ind, A_ptr=A_ptr,
        n_ident=len(ident_cols), P_perm=P_perm, P_ind=P_ind, P_ptr=P_ptr,
        P_lm=lm[P_perm], P_rate_unit=rate_unit[:, P_perm], n_stage=n_stage, n_cross=N * NU,
        triu=(a, b),
    )  # fmt: skip


def linearise(S: dict, vp: VehicleParams, mp: MPCParams, knots, Z, P, x_meas, u_meas):
    """QP data at the trajectory ``Z``: ``(Px, q, Ax, l, u, cost, max_defect)``, with ``Px``
    and ``Ax`` in CSC value order of the structure ``S``. Pure JAX in the vehicle ``vp`` and the
    MPC's numbers ``mp`` (both traced: a new car or new weights never recompile)."""
    dt = mp.dt_s
    Dz = jnp.asarray(D_STAGE)
    Dx = Dz[:NX]
    # dynamics: model Jacobians at every node (N+1, 9, 13)
    J = jax.vmap(jax.jacfwd(lambda z: dynamics(vp, mp, knots, z[:NX], z[NX:])))(Z)
    E = jnp.eye(NX, NZ)
    blk0 = -E[None] - 0.5 * dt * J[:-1]
    blk1 = E[None] - 0.5 * dt * J[1:]
    blk = jnp.concatenate([blk0, blk1], axis=2)  # (N, 9, 26)
    blk = blk * jnp.tile(Dz, 2)[None, None, :] / Dx[None, :, None]
    A_coo = jnp.concatenate([blk.reshape(-1), jnp.ones(S["n_ident"])])
    Ax = A_coo[S["A_perm"]]
    # cost: Gauss-Newton Hessian of the stage residuals, exact gradient of the whole cost
    Jr = jax.vmap(jax.jacfwd(partial(stage_residual, mp)))(Z, P) * Dz[None, None, :]
    H = 2.0 * jnp.einsum("kra,krb->kab", Jr, Jr)  # (N+1, 13, 13)
    a, b = S["triu"]
    P_coo = jnp.concatenate([H[:, a, b].reshape(-1), jnp.zeros(S["n_cross"])])
    w_rate = 2.0 * rate_weights(mp) / dt**2 * Dz[NX:] ** 2
    Px = P_coo[S["P_perm"]] + S["P_lm"] + w_rate @ S["P_rate_unit"]
    J_cost, grad = jax.value_and_grad(partial(cost, mp))(Z, P)
    q = (grad * Dz[None, :]).reshape(-1)
    # constraint bounds on the scaled step
    d = defects(vp, mp, knots, Z) / Dx[None, :]
    lo_u, hi_u = input_bounds(vp)
    U = Z[1:, NX:]
    W = Z[1:, [st.IWF, st.IWR]]
    z0 = jnp.concatenate([x_meas, u_meas])
    fix = (z0 - Z[0]) / Dz
    l = jnp.concatenate([
        -d.reshape(-1), fix,
        ((lo_u[None, :] - U) / Dz[NX:][None, :]).reshape(-1),
        ((0.0 - W) / Dx[st.IWF]).reshape(-1),
    ])  # fmt: skip
    u = jnp.concatenate([
        -d.reshape(-1), fix,
        ((hi_u[None, :] - U) / Dz[NX:][None, :]).reshape(-1),
        ((vp.omega_max - W) / Dx[st.IWF]).reshape(-1),
    ])  # fmt: skip
    return Px, q, Ax, l, u, J_cost, jnp.max(jnp.abs(d))


@lru_cache(maxsize=None)
def _compiled(N: int, lm_reg: float) -> dict:
    """The jitted functions for one horizon length: one compilation serves every vehicle,
    weight set and road of that length (the knots are data too)."""
    S = structure(N, lm_reg)
    return {
        "linearise": jax.jit(partial(linearise, S)),
        "cost": jax.jit(cost),
        "defects": jax.jit(defects),
    }


@dataclass(frozen=True)
class OCP:
    """The OCP of one vehicle and one MPC tuning on one road: a binding of the pure functions
    above to their data; cheap to build (the compiled functions are shared, see
    :func:`_compiled`)."""

    vp: VehicleParams
    mp: MPCParams
    knots_s: tuple[float, ...]
    knots_kappa: tuple[float, ...]

    @cached_property
    def knots(self):
        return (jnp.asarray(self.knots_s, dtype=jnp.float64),
                jnp.asarray(self.knots_kappa, dtype=jnp.float64))  # fmt: skip

    def f(self, x, u):
        return dynamics(self.vp, self.mp, self.knots, x, u)

    @property
    def structure(self) -> dict:
        return structure(self.mp.N, self.mp.sqp_lm_reg)

    @property
    def n_var(self) -> int:
        return self.structure["n_var"]

    @property
    def n_con(self) -> int:
        return self.structure["n_con"]

    def csc(self, which: str, values) -> sp.csc_matrix:
        S = self.structure
        if which == "P":
            return sp.csc_matrix((values, S["P_ind"], S["P_ptr"]), shape=(self.n_var, self.n_var))
        return sp.csc_matrix((values, S["A_ind"], S["A_ptr"]), shape=(self.n_con, self.n_var))

    @property
    def _fns(self) -> dict:
        return _compiled(self.mp.N, self.mp.sqp_lm_reg)

    def jitted_linearise(self, Z, P, x_meas, u_meas):
        return self._fns["linearise"](self.vp, self.mp, self.knots, Z, P, x_meas, u_meas)

    def jitted_cost(self, Z, P):
        return self._fns["cost"](self.mp, Z, P)

    def jitted_defects(self, Z):
        return self._fns["defects"](self.vp, self.mp, self.knots, Z)
