"""Double-track AWD plant: the paper's simulator, "a double-track extension of the AWD model".

State ``x: (15,)`` =
``[X, Y, psi, vx, vy, r, dFz_x, dFz_y, omega_fl, omega_fr, omega_rl, omega_rr, s, e, theta]``:
global pose (m, m, rad; psi = body heading), body-frame velocity of the CoM (m/s, x forward,
y left), yaw rate (rad/s), longitudinal load transfer (N, + = to the rear axle, as eq. (1)),
lateral load transfer (N, + = to the right-hand wheels), the four wheel speeds (rad/s), and
path coordinates of the CoM: ``s`` (m), ``e`` (m, + = left) and the BODY heading error
``theta = psi - psi_road(s)`` (rad). The global pose keeps locating the car when it leaves the
road; the path coordinates are integrated with it (exact Frenet kinematics, valid for
``kappa e < 1``).

Input ``u: (6,)`` = ``[delta, tau_eng, tau_brake_fl, tau_brake_fr, tau_brake_rl, tau_brake_rr]``:
steer angle of both front wheels (rad), total engine torque at the wheels (N m, >= 0; split
``f_eng`` front / rear and evenly left / right), and one brake torque per wheel (N m, <= 0).

Each wheel has its own slip, load and friction ``mu: (4,)`` in the order fl, fr, rl, rr; the
same brush tyre as the MPC model with half the axle stiffness per wheel. Load transfer, both
longitudinal and lateral, is a first-order lag toward its quasi-static value (as eq. (1)).
"""

from __future__ import annotations


from drifteval._jax import jnp
from drifteval.vehicle import single_track
from drifteval.vehicle.params import G, VehicleParams

STATE_NAMES = (
    "X", "Y", "psi", "vx", "vy", "r", "dFz_x", "dFz_y",
    "omega_fl", "omega_fr", "omega_rl", "omega_rr", "s", "e", "theta",
)
INPUT_NAMES = ("delta", "tau_eng", "tau_brake_fl", "tau_brake_fr", "tau_brake_rl", "tau_brake_rr")
NX, NU = 15, 6
IX, IY, IPSI, IVX, IVY, IR, IDFZX, IDFZY = range(8)
IW = slice(8, 12)
IS, IE, ITHETA = 12, 13, 14
# A brake torque acts against the wheel's rotation; it fades out over this wheel speed so a
# locked wheel is held near rest instead of being driven backwards (regularisation, estimate).
BRAKE_OMEGA_EPS = 2.0  # rad/s


def wheel_positions(p: VehicleParams):
    """Body-frame wheel positions ``(x_i, y_i)``, each ``(4,)``, order fl, fr, rl, rr."""
    half = 0.5 * p.track_m
    return jnp.array([p.a, p.a, -p.b, -p.b]), jnp.array([half, -half, half, -half])


def wheel_s(p: VehicleParams, x, kappa):
    """Path position of each wheel, ``(4,)``: where it reads its friction."""
    xi, yi = wheel_positions(p)
    th = x[ITHETA]
    return x[IS] + (xi * jnp.cos(th) - yi * jnp.sin(th)) / (1.0 - kappa * x[IE])


def wheel_e(p: VehicleParams, x):
    """Lateral offset of each wheel from the centreline, ``(4,)`` (m, + = left): with ``wheel_s``
    where it reads its friction.

    The wheel's body-frame position ``(x_i, y_i)`` rotated by the heading error ``theta`` into
    the centreline's Frenet frame (tangent, normal) at the CoM's ``s`` (the path coordinates of
    e.g. Werling et al., ICRA 2010); its normal component adds to the CoM's ``e``, its tangent
    component is :func:`wheel_s`'s (there divided by the Frenet metric ``1 - kappa e``). Exact on
    a straight road; on a curve the normal at the wheel's own ``s`` differs by ``kappa x_i^2 / 2``
    to second order (1.5 m ahead on a 50 m radius: 2 cm, against a lane's 1.85 m half width)."""
    xi, yi = wheel_positions(p)
    th = x[ITHETA]
    return x[IE] + xi * jnp.sin(th) + yi * jnp.cos(th)


def wheel_se(p: VehicleParams, x, kappa):
    """``(wheel_s, wheel_e)``, each ``(4,)``: where each wheel reads its friction."""
    return wheel_s(p, x, kappa), wheel_e(p, x)


def wheel_loads(p: VehicleParams, x):
    """Normal load per wheel ``(4,)`` from the static split and both load-transfer states."""
    Fzf0, Fzr0 = p.m * G * p.b / p.L, p.m * G * p.a / p.L
    dx, dy = x[IDFZX], x[IDFZY]
    chi = p.roll_share_front
    return jnp.stack([
        0.5 * (Fzf0 - dx) - chi * dy,
        0.5 * (Fzf0 - dx) + chi * dy,
        0.5 * (Fzr0 + dx) - (1.0 - chi) * dy,
        0.5 * (Fzr0 + dx) + (1.0 - chi) * dy,
    ])


def steer_cos_sin(delta):
    """``cos`` and ``sin`` of each wheel's steer angle ``(4,)``: the front wheels' ``delta``,
    the rear wheels' 0 (exactly 1 and 0). One cosine and one sine, not four each: in the plant's
    inner loop the trigonometry is most of a step."""
    c, s = jnp.cos(delta), jnp.sin(delta)
    return jnp.stack([c, c, 1.0, 1.0]), jnp.stack([s, s, 0.0, 0.0])


def wheel_forces(p: VehicleParams, x, u, mu):
    """Wheel-frame tyre forces ``(Fx_w, Fy_w)``, each ``(4,)``, and the steer angle per wheel."""
    xi, yi = wheel_positions(p)
    vx, vy, r = x[IVX], x[IVY], x[IR]
    delta = jnp.array([1.0, 1.0, 0.0, 0.0]) * u[0]
    # velocity of each wheel centre in the body frame, then in its own (steered) frame
    vbx, vby = vx - r * yi, vy + r * xi
    cd, sd = steer_cos_sin(u[0])
    v_wx, v_wy = vbx * cd + vby * sd, -vbx * sd + vby * cd
    R = jnp.array([p.R_f, p.R_f, p.R_r, p.R_r])
    C = 0.5 * jnp.array([p.C_f, p.C_f, p.C_r, p.C_r])
    lam, tan_a = _slips(v_wx, v_wy, x[IW], R, p.v_floor)
    Fx_w, Fy_w = _forces(lam, tan_a, mu, wheel_loads(p, x), C, p.sigma_eps)
    return Fx_w, Fy_w, delta


# The tyre of :mod:`drifteval.vehicle.tire` (eqs. (2)-(4)), the same formulas arranged for the
# plant's inner loop: each division or square root whose value has several users becomes one
# reciprocal followed by products. XLA does not duplicate such "expensive" values into their
# users' fused kernels, so each one costs a kernel launch of its own, and at four wheels the
# launches, not the arithmetic, are most of the time of a plant step: fewer such values, fewer
# kernels. Equal to ``tire.slips`` / ``tire.forces`` to round-off (tests/test_plant.py).


def _slips(v_wx, v_wy, omega, R, v_floor):
    inv = 1.0 / jnp.maximum(jnp.abs(v_wx), v_floor)
    return (omega * R - v_wx) * inv, v_wy * inv


def _forces(lam, tan_alpha, mu, Fz, C, sigma_eps):
    sigma = jnp.sqrt(lam**2 + tan_alpha**2 + sigma_eps**2)
    mu_Fz = mu * jnp.maximum(Fz, 1.0)
    y = jnp.minimum(sigma, 3.0 * mu_Fz / C) * C
    F_per_sigma = (y - y**2 / (3.0 * mu_Fz) + y**3 / (27.0 * mu_Fz**2)) / sigma
    return lam * F_per_sigma, -tan_alpha * F_per_sigma


def derivative(p: VehicleParams, x, u, kappa, mu):
    """``xdot: (15,)`` at centreline curvature ``kappa`` (1/m, at the CoM's ``s``) and per-wheel
    friction ``mu: (4,)``."""
    xi, yi = wheel_positions(p)
    psi, vx, vy, r = x[IPSI], x[IVX], x[IVY], x[IR]
    Fx_w, Fy_w, _ = wheel_forces(p, x, u, mu)
    cd, sd = steer_cos_sin(u[0])  # as in wheel_forces: XLA computes it once
    Fx_b, Fy_b = Fx_w * cd - Fy_w * sd, Fx_w * sd + Fy_w * cd
    Fx_tyres, Fy_tyres = jnp.sum(Fx_b), jnp.sum(Fy_b)
    V = jnp.hypot(vx, vy)
    # Drag magnitude as eq. (1), but along the velocity: eq. (1)'s body-x drag would push a car
    # that has spun past |beta| = 90 deg faster backwards. Identical to first order in beta.
    F_drag = single_track.drag_force(p, V)  # negative
    V_safe = jnp.maximum(V, 1e-3)
    vx_dot = (Fx_tyres + F_drag * vx / V_safe) / p.m + r * vy
    vy_dot = (Fy_tyres + F_drag * vy / V_safe) / p.m - r * vx
    r_dot = jnp.sum(xi * Fy_b - yi * Fx_b) / p.I_z
    dFzx_dot = -p.K * (x[IDFZX] - p.h_cg / p.L * Fx_tyres)
    dFzy_dot = -p.K_lat * (x[IDFZY] - p.h_cg / p.track_m * Fy_tyres)

    omega = x[IW]
    f = p.f_eng
    tau_eng = u[1] * jnp.array([0.5 * f, 0.5 * f, 0.5 * (1 - f), 0.5 * (1 - f)])
    tau_brake = u[2:6] * jnp.tanh(omega / BRAKE_OMEGA_EPS)
    R = jnp.array([p.R_f, p.R_f, p.R_r, p.R_r])
    I_w = 0.5 * jnp.array([p.I_wf, p.I_wf, p.I_wr, p.I_wr])
    omega_dot = (tau_eng + tau_brake - Fx_w * R) / I_w

    th, e = x[ITHETA], x[IE]
    s_dot = (vx * jnp.cos(th) - vy * jnp.sin(th)) / (1.0 - kappa * e)
    e_dot = vx * jnp.sin(th) + vy * jnp.cos(th)
    th_dot = r - kappa * s_dot
    X_dot = vx * jnp.cos(psi) - vy * jnp.sin(psi)
    Y_dot = vx * jnp.sin(psi) + vy * jnp.cos(psi)
    return jnp.concatenate([
        jnp.stack([X_dot, Y_dot, r, vx_dot, vy_dot, r_dot, dFzx_dot, dFzy_dot]),
        omega_dot,
        jnp.stack([s_dot, e_dot, th_dot]),
    ])


def to_single_track(p: VehicleParams, x):
    """Measurement for the controllers: the single-track state ``(9,)`` of this plant state
    (axle-average wheel speeds, longitudinal load transfer, velocity heading error)."""
    vx, vy = x[IVX], x[IVY]
    beta = jnp.arctan2(vy, vx)
    w = x[IW]
    return jnp.stack([
        x[IR], beta, jnp.hypot(vx, vy), x[IDFZX], 0.5 * (w[0] + w[1]), 0.5 * (w[2] + w[3]),
        x[IS], x[ITHETA] + beta, x[IE],
    ])


def from_single_track(p: VehicleParams, x_st, X: float, Y: float, psi_road: float):
    """Plant state with the given single-track state at global position ``(X, Y)``;
    ``psi_road`` is the road heading at ``s``. Lateral load transfer starts at zero."""
    r, beta, V, dFz, wf, wr, s, dphi, e = (x_st[i] for i in range(9))
    theta = dphi - beta
    return jnp.array([
        X, Y, psi_road + theta, V * jnp.cos(beta), V * jnp.sin(beta), r, dFz, 0.0,
        wf, wf, wr, wr, s, e, theta,
    ])


def brake_split(u_st):
    """Plant input ``(6,)`` from a single-track input ``(4,)``: axle brakes split evenly L/R."""
    return jnp.stack([u_st[0], u_st[1], 0.5 * u_st[2], 0.5 * u_st[2], 0.5 * u_st[3], 0.5 * u_st[3]])
