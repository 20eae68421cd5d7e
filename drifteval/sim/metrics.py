"""Run metrics from the plant-rate state history (paper Sec. VI-B, Table I).

Inputs: ``t: (N,)`` s and ``X: (N, 15)`` double-track plant states
(:mod:`drifteval.vehicle.double_track` order) at every plant step of the run, the initial state
included. Column names are the contract with the campaign tables; units are in the names.
"""

from __future__ import annotations

import numpy as np

from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import VehicleParams

METRIC_COLUMNS = (
    "mean_abs_lat_err_m",  # time average of |e - e_ref| (Table I, mean lane error)
    "max_abs_lat_err_m",  # Table I, max lane error
    "max_abs_beta_deg",  # Table I counts runs with > 10 deg
    "departed",  # max |e - e_ref| > half a lane (1.85 m): Table I's N_depart
    "aborted",  # |e| exceeded the abort bound (20 m): the run stopped early
    "max_off_road_m",  # largest distance of a body corner beyond a road edge; 0 if never
    "min_speed_mps",
    "distance_m",  # path length covered, s_end - s_start
    "sim_time_s",
    "wall_time_s",
    "status",  # ok | diverged | error | solver_failed
)


def state_metrics(
    t: np.ndarray,
    X: np.ndarray,
    *,
    e_ref_m: float,
    lane_half_width_m: float,
    abort_lat_err_m: float,
    left_edge_m: float,
    right_edge_m: float,
    params: VehicleParams,
) -> dict[str, float | bool]:
    """Every metric of :data:`METRIC_COLUMNS` that follows from the states (not ``wall_time_s``
    or ``status``). ``t`` need not be uniform; averages are trapezoidal in time."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != dt.NX or X.shape[0] != t.shape[0] or t.size == 0:
        raise ValueError(f"need t: (N,) and X: (N, {dt.NX}) with N >= 1, got {t.shape}, {X.shape}")
    lat_err = np.abs(X[:, dt.IE] - e_ref_m)
    duration = t[-1] - t[0]
    if duration > 0.0:
        mean_lat = float(np.sum(0.5 * (lat_err[1:] + lat_err[:-1]) * np.diff(t)) / duration)
    else:
        mean_lat = float(lat_err[0])
    max_lat = float(np.max(lat_err))
    beta = np.arctan2(X[:, dt.IVY], X[:, dt.IVX])
    return {
        "mean_abs_lat_err_m": mean_lat,
        "max_abs_lat_err_m": max_lat,
        "max_abs_beta_deg": float(np.degrees(np.max(np.abs(beta)))),
        "departed": bool(max_lat > lane_half_width_m),
        "aborted": bool(np.max(np.abs(X[:, dt.IE])) > abort_lat_err_m),
        "max_off_road_m": max_off_road(X, left_edge_m, right_edge_m, params),
        "min_speed_mps": float(np.min(np.hypot(X[:, dt.IVX], X[:, dt.IVY]))),
        "distance_m": float(X[-1, dt.IS] - X[0, dt.IS]),
        "sim_time_s": float(duration),
    }


def corner_offsets(X: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Lateral offset ``e`` of the four body corners, ``(N, 4)``.

    The body is a ``body_length_m x body_width_m`` rectangle centred on the CoM (estimate: the
    LC 500's overhangs are not public). A corner at body coordinates ``(xc, yc)`` sits at
    ``e + xc sin(theta) + yc cos(theta)``; this ignores the road's curvature over half a body
    length, an error of ``xc^2 kappa / 2``, under 1.5 cm at ``R = 198 m``.
    """
    half_l, half_w = 0.5 * params.body_length_m, 0.5 * params.body_width_m
    xc = np.array([half_l, half_l, -half_l, -half_l])
    yc = np.array([half_w, -half_w, half_w, -half_w])
    th = X[:, dt.ITHETA : dt.ITHETA + 1]
    return X[:, dt.IE : dt.IE + 1] + xc * np.sin(th) + yc * np.cos(th)


def max_off_road(
    X: np.ndarray, left_edge_m: float, right_edge_m: float, params: VehicleParams
) -> float:
    """Largest distance [m] of any body corner beyond a road edge over the run; 0 if never."""
    e_c = corner_offsets(np.asarray(X, dtype=float), params)
    beyond = np.maximum(e_c - left_edge_m, right_edge_m - e_c)
    return float(max(0.0, np.max(beyond)))
