"""Single-track AWD model of the MPC, paper eq. (1).

State ``x: (9,)`` = ``[r, beta, V, dFz, omega_f, omega_r, s, dphi, e]``:
yaw rate (rad/s, + = left), sideslip at the CoM (rad, + = velocity left of the body axis),
speed at the CoM (m/s), longitudinal load transfer (N, + = load moved to the rear), front and
rear wheel speeds (rad/s), path position (m), heading error of the VELOCITY vector w.r.t. the
path (rad), lateral offset (m, + = left).

Input ``u: (4,)`` = ``[delta, tau_eng, tau_brake_f, tau_brake_r]``: steer angle (rad, + = left),
total engine torque at the wheels (N m, >= 0, split ``f_eng`` to the front), axle brake torques
(N m, <= 0).

``derivative(params, x, u, kappa, mu_f, mu_r) -> xdot`` is pure JAX (jit, vmap, jacfwd).
"""

from __future__ import annotations


from drifteval._jax import jnp
from drifteval.vehicle import tire
from drifteval.vehicle.params import G, VehicleParams

STATE_NAMES = ("r", "beta", "V", "dFz", "omega_f", "omega_r", "s", "dphi", "e")
INPUT_NAMES = ("delta", "tau_eng", "tau_brake_f", "tau_brake_r")
NX, NU = 9, 4
IR, IBETA, IV, IDFZ, IWF, IWR, IS, IDPHI, IE = range(NX)


def drag_force(p: VehicleParams, V, xp=jnp):
    """Body-x drag, negative-valued (opposes motion): quadratic air drag plus rolling resistance.
    The one copy of the formula: ``xp`` is the array module, ``jax.numpy`` in the models (traced)
    and ``numpy`` on the host (the Python ESC, a run's initial input); XLA's tanh may differ
    from numpy's in the last bit.

    The rolling part fades out below ~1 m/s so a car at rest is not pushed backwards.
    """
    return -(p.drag_quad * V**2 + p.drag_roll * xp.tanh(V / 1.0))


def axle_forces(p: VehicleParams, x, u, mu_f, mu_r):
    """Tyre forces ``(Fxf, Fyf, Fxr, Fyr)`` in each axle's wheel frame, eqs. (2)-(4)."""
    r, beta, V, dFz, omega_f, omega_r = x[IR], x[IBETA], x[IV], x[IDFZ], x[IWF], x[IWR]
    delta = u[0]
    vx, vy = V * jnp.cos(beta), V * jnp.sin(beta)
    # Front wheel-frame velocity (eq. (4): the lambda_f denominator and alpha_f).
    vfy_body = vy + p.a * r
    vf_wx = vx * jnp.cos(delta) + vfy_body * jnp.sin(delta)
    vf_wy = -vx * jnp.sin(delta) + vfy_body * jnp.cos(delta)
    lam_f, tan_af = tire.slips(vf_wx, vf_wy, omega_f, p.R_f, p.v_floor)
    lam_r, tan_ar = tire.slips(vx, vy - p.b * r, omega_r, p.R_r, p.v_floor)
    Fzf = p.m * G * p.b / p.L - dFz
    Fzr = p.m * G * p.a / p.L + dFz
    Fxf, Fyf = tire.forces(lam_f, tan_af, mu_f, Fzf, p.C_f, p.sigma_eps)
    Fxr, Fyr = tire.forces(lam_r, tan_ar, mu_r, Fzr, p.C_r, p.sigma_eps)
    return Fxf, Fyf, Fxr, Fyr


def derivative(p: VehicleParams, x, u, kappa, mu_f, mu_r):
    """``xdot: (9,)`` of eq. (1) at curvature ``kappa`` (1/m) and axle frictions ``mu_f, mu_r``."""
    r, beta, V, dFz, _, _, _, dphi, e = (x[i] for i in range(NX))
    delta, tau_eng, tau_bf, tau_br = u[0], u[1], u[2], u[3]
    Fxf, Fyf, Fxr, Fyr = axle_forces(p, x, u, mu_f, mu_r)
    F_drag = drag_force(p, V)
    cd, sd = jnp.cos(delta), jnp.sin(delta)
    cdb, sdb = jnp.cos(delta - beta), jnp.sin(delta - beta)
    cb, sb = jnp.cos(beta), jnp.sin(beta)
    V_safe = jnp.maximum(V, p.v_floor)  # beta is undefined at rest

    r_dot = (p.a * Fxf * sd + p.a * Fyf * cd - p.b * Fyr) / p.I_z
    beta_dot = (Fxf * sdb + Fyf * cdb - Fxr * sb + Fyr * cb - F_drag * sb) / (p.m * V_safe) - r
    V_dot = (Fxf * cdb - Fyf * sdb + Fxr * cb + Fyr * sb + F_drag * cb) / p.m
    dFz_dot = -p.K * (dFz - p.h_cg / p.L * (Fxr + Fxf * cd - Fyf * sd))
    omega_f_dot = (tau_eng * p.f_eng + tau_bf - Fxf * p.R_f) / p.I_wf
    omega_r_dot = (tau_eng * (1.0 - p.f_eng) + tau_br - Fxr * p.R_r) / p.I_wr
    s_dot = V * jnp.cos(dphi) / (1.0 - kappa * e)
    dphi_dot = beta_dot + r - kappa * s_dot
    e_dot = V * jnp.sin(dphi)
    return jnp.stack(
        [r_dot, beta_dot, V_dot, dFz_dot, omega_f_dot, omega_r_dot, s_dot, dphi_dot, e_dot]
    )


def steady_state(p: VehicleParams, V: float, e: float = -1.85, s: float = 0.0):
    """Straight-line state at speed ``V`` with wheels rolling at ``V/R`` (no slip)."""
    x = jnp.zeros(NX)
    return x.at[IV].set(V).at[IWF].set(V / p.R_f).at[IWR].set(V / p.R_r).at[IS].set(s).at[IE].set(e)
