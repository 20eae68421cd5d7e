"""Prediction of another car over the MPC horizon, for the OCP's collision cost (paper Sec. V-C).

The MPC "has knowledge of the other vehicle's current velocity and position states and assumes
constant linear and rotational accelerations" over the horizon (paper Sec. V-C; a
simplification, Sec. VII). Here the accelerations are held constant in the road's path frame,
the frame of the OCP's obstacle columns: from the other car's plant state ``x: (15,)`` and its
derivative ``xdot: (15,)`` now (:class:`drifteval.control.base.OtherMeasurement`),

    q(t) = q0 + qdot0 tau + qddot0 tau^2 / 2,   q = (s, e, theta),   tau = min(t, t_stop),

``theta`` being its body heading relative to the road (near ``pi`` for an oncoming car).
``qdot0`` is read off ``xdot``; ``qddot0`` follows from ``xdot`` by differentiating the path
kinematics of :mod:`drifteval.vehicle.double_track` once more (:func:`path_accelerations`).
Speed clamp: with its tangential acceleration ``a = dV/dt`` now, a braking car stops at
``t_stop = V0 / -a`` and stays there (it does not reverse); ``t_stop = inf`` otherwise.

Why the path frame and not the global one: a car that holds its lane has ``edot = eddot = 0`` on
any curve, so it is predicted in its lane exactly; a global constant-acceleration (or constant
turn-rate) model sends a car entering a clothoid off its lane, 1.2-1.6 m toward the ego lane
2 s ahead and up to 9 m at the end of the 3.84 s horizon (measured on S3 without ice). With the
3.7 m between lane centres (the paper's road) against the 3.06 m that the OCP's two pairs of
circles need, that phantom threat made the MPC brake and swerve for a car that never left its
lane. The price: a car sliding straight across a curve is a straight line in the global frame
that the parabola in ``e`` only approximates (errors of 0.1-0.3 m 1 s ahead, 1-2 m 2 s ahead in
S3's slide).
"""

from __future__ import annotations

import numpy as np

from drifteval.control.base import Measurement
from drifteval.control.mpc.ocp import P_OBS_E, P_OBS_ON, P_OBS_S, P_OBS_THETA
from drifteval.scenario.road import Road
from drifteval.vehicle import double_track as dt

V_STOPPED_MPS = 0.05  # below this the other car is treated as standing still


def kappa_slope(road: Road, s: float) -> float:
    """``dkappa/ds`` [1/m^2] of the piecewise-linear curvature at ``s`` (0 beyond the ends)."""
    ks, kk = np.asarray(road.knots_s), np.asarray(road.knots_kappa)
    if not ks[0] <= s < ks[-1]:
        return 0.0
    i = int(np.searchsorted(ks, s, side="right") - 1)
    return float((kk[i + 1] - kk[i]) / (ks[i + 1] - ks[i]))


def path_accelerations(road: Road, x: np.ndarray, xdot: np.ndarray) -> np.ndarray:
    """``(sddot, eddot, thetaddot)`` of a plant state ``x`` moving with ``xdot`` (both ``(15,)``).

    From ``sdot = (vx cos th - vy sin th) / (1 - kappa e)``, ``edot = vx sin th + vy cos th``,
    ``thdot = r - kappa sdot`` with ``kappa = kappa(s)``, differentiated in time.
    """
    vx, vy, th, e, s = x[dt.IVX], x[dt.IVY], x[dt.ITHETA], x[dt.IE], x[dt.IS]
    vx_dot, vy_dot, r_dot = xdot[dt.IVX], xdot[dt.IVY], xdot[dt.IR]
    s_dot, e_dot, th_dot = xdot[dt.IS], xdot[dt.IE], xdot[dt.ITHETA]
    kappa, kappa_s = float(road.kappa(s)), kappa_slope(road, s)
    c, sn = np.cos(th), np.sin(th)
    num = vx * c - vy * sn
    num_dot = vx_dot * c - vy_dot * sn - (vx * sn + vy * c) * th_dot
    den = 1.0 - kappa * e
    den_dot = -(kappa_s * s_dot * e + kappa * e_dot)
    s_ddot = (num_dot * den - num * den_dot) / den**2
    e_ddot = vx_dot * sn + vy_dot * c + (vx * c - vy * sn) * th_dot
    th_ddot = r_dot - kappa_s * s_dot**2 - kappa * s_ddot
    return np.array([s_ddot, e_ddot, th_ddot])


def predict(
    road: Road, x: np.ndarray, xdot: np.ndarray, dt_s: float, n_stages: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted ``(s, e, theta)``, each ``(n_stages + 1,)``, at ``t = 0, dt_s, ...``; stage 0
    is the measured pose. ``x, xdot: (15,)`` plant state and its derivative."""
    x = np.asarray(x, dtype=float)
    xdot = np.asarray(xdot, dtype=float)
    vx, vy = x[dt.IVX], x[dt.IVY]
    V0 = float(np.hypot(vx, vy))
    if V0 < V_STOPPED_MPS:
        t_stop = 0.0
    else:
        a = (vx * xdot[dt.IVX] + vy * xdot[dt.IVY]) / V0
        t_stop = V0 / -a if a < 0.0 else np.inf
    tau = np.minimum(dt_s * np.arange(n_stages + 1), t_stop)[:, None]
    q0 = x[[dt.IS, dt.IE, dt.ITHETA]]
    q_dot = xdot[[dt.IS, dt.IE, dt.ITHETA]]
    q_ddot = path_accelerations(road, x, xdot)
    q = q0 + q_dot * tau + 0.5 * q_ddot * tau**2
    return q[:, 0], q[:, 1], q[:, 2]


class ObstaclePredictor:
    """The MPC's obstacle hook ``(P, meas) -> P``: fills the ``P_OBS_*`` columns of the stage
    data ``P: (N+1, NP)`` from :func:`predict`, or switches the collision cost off
    (``P_OBS_ON = 0``) when the measurement has no other car."""

    def __init__(self, road: Road, n_stages: int, dt_s: float) -> None:
        self.road, self.n_stages, self.dt_s = road, n_stages, dt_s

    def __call__(self, P: np.ndarray, meas: Measurement) -> np.ndarray:
        P = np.array(P, dtype=float, copy=True)
        if meas.other is None:
            P[:, P_OBS_ON] = 0.0
            return P
        s, e, theta = predict(self.road, meas.other.x_plant, meas.other.xdot, self.dt_s,
                              self.n_stages)
        P[:, P_OBS_ON] = 1.0
        P[:, P_OBS_S], P[:, P_OBS_E], P[:, P_OBS_THETA] = s, e, theta
        return P
