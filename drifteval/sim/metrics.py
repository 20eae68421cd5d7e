"""Run metrics from the plant-rate state history (paper Sec. VI-B, Table I).

Inputs: ``t: (N,)`` s and ``X: (N, 15)`` double-track plant states
(:mod:`drifteval.vehicle.double_track` order) at every plant step of the run, the initial state
included; in S3 also the other car's states ``X_other: (N, 15)`` at the same instants. Column
names are the contract with the campaign tables; units are in the names.

Collisions (S3): each body is its ``body_length_m x body_width_m`` rectangle centred on the CoM
and aligned with the body heading ``psi``, in the global frame (exact, also off the road). Two
rectangles overlap unless one of their four edge normals separates them (separating axis
theorem); the clearance between disjoint rectangles is the smallest vertex-to-edge distance.
"""


from __future__ import annotations

import numpy as np

from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import VehicleParams

METRIC_COLUMNS = (
    "mean_abs_lat_err_m",  # time average of |e - e_ref| (Table I, mean lane error)
    "max_abs_lat_err_m",  # Table I, max lane error
    "max_abs_beta_deg",  # Table I counts runs with > 10 deg
    "departed",  # max |e - e_ref| > half a lane (1.85 m on the paper's road): Table I's N_depart
    "aborted",  # |e| exceeded the abort bound (20 m): the run stopped early
    "max_off_road_m",  # largest distance of a body corner beyond a road edge; 0 if never
    "collided",  # the two cars' body rectangles overlapped at some instant (S3; False alone)
    "min_clearance_m",  # smallest gap between the two bodies, 0 if they touched (nan alone)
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
    X_other: np.ndarray | None = None,
    params_other: VehicleParams | None = None,
) -> dict[str, float | bool]:
    """Every metric of :data:`METRIC_COLUMNS` that follows from the states (not ``wall_time_s``
    or ``status``). ``t`` need not be uniform; averages are trapezoidal in time. ``X_other``:
    the other car's states at the same instants (``params_other``: its parameters, default
    ``params``); None = no other car (``collided`` False, ``min_clearance_m`` nan)."""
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
    if X_other is None:
        collided, min_clearance = False, float("nan")
    else:
        X_other = np.asarray(X_other, dtype=float)
        if X_other.shape != X.shape:
            raise ValueError(f"X_other must have the shape of X {X.shape}, got {X_other.shape}")
        gap = clearance(X, X_other, params, params_other or params)
        collided, min_clearance = bool(np.any(gap <= 0.0)), float(np.min(gap))
    return {
        "mean_abs_lat_err_m": mean_lat,
        "max_abs_lat_err_m": max_lat,
        "max_abs_beta_deg": float(np.degrees(np.max(np.abs(beta)))),
        "departed": bool(max_lat > lane_half_width_m),
        "aborted": bool(np.max(np.abs(X[:, dt.IE])) > abort_lat_err_m),
        "max_off_road_m": max_off_road(X, left_edge_m, right_edge_m, params),
        "collided": collided,
        "min_clearance_m": min_clearance,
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


# -- two bodies -----------------------------------------------------------------------------------


def body_rectangle(X: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Global corners of the body rectangle, ``(N, 4, 2)``, counter-clockwise (front-left,
    rear-left, rear-right, front-right), from plant states ``X: (N, 15)``."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    half_l, half_w = 0.5 * params.body_length_m, 0.5 * params.body_width_m
    xc = np.array([half_l, -half_l, -half_l, half_l])
    yc = np.array([half_w, half_w, -half_w, -half_w])
    c, s = np.cos(X[:, dt.IPSI : dt.IPSI + 1]), np.sin(X[:, dt.IPSI : dt.IPSI + 1])
    gx = X[:, dt.IX : dt.IX + 1] + xc * c - yc * s
    gy = X[:, dt.IY : dt.IY + 1] + xc * s + yc * c
    return np.stack([gx, gy], axis=-1)


def rectangles_overlap(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Whether convex quadrilaterals ``A, B: (N, 4, 2)`` overlap (touching counts), ``(N,)``:
    separating axis theorem over the edge normals of both."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    separated = np.zeros(A.shape[0], dtype=bool)
    for poly in (A, B):
        edges = np.roll(poly, -1, axis=1) - poly  # (N, 4, 2)
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
        pa = np.einsum("nkd,njd->nkj", normals, A)  # (N, 4 axes, 4 vertices)
        pb = np.einsum("nkd,njd->nkj", normals, B)
        gap = (pa.min(-1) > pb.max(-1)) | (pb.min(-1) > pa.max(-1))
        separated |= gap.any(-1)
    return ~separated


def _point_segment_distance(P: np.ndarray, S0: np.ndarray, S1: np.ndarray) -> np.ndarray:
    """Distance of points ``P: (N, 4, 1, 2)`` to segments ``S0 -> S1: (N, 1, 4, 2)``, (N, 4, 4)."""
    d = S1 - S0
    length2 = np.maximum(np.sum(d * d, axis=-1), 1e-12)
    u = np.clip(np.sum((P - S0) * d, axis=-1) / length2, 0.0, 1.0)
    closest = S0 + u[..., None] * d
    return np.linalg.norm(P - closest, axis=-1)


def rectangle_clearance(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Smallest distance between convex quadrilaterals ``A, B: (N, 4, 2)``, 0 where they
    overlap, ``(N,)``. For disjoint convex polygons the nearest pair of points always has a
    vertex of one of them, so vertex-to-edge distances both ways suffice."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    d_ab = _point_segment_distance(A[:, :, None], B[:, None], np.roll(B, -1, axis=1)[:, None])
    d_ba = _point_segment_distance(B[:, :, None], A[:, None], np.roll(A, -1, axis=1)[:, None])
    dist = np.minimum(d_ab.min(axis=(1, 2)), d_ba.min(axis=(1, 2)))
    return np.where(rectangles_overlap(A, B), 0.0, dist)


def clearance(
    X: np.ndarray, X_other: np.ndarray, params: VehicleParams, params_other: VehicleParams
) -> np.ndarray:
    """Gap between the two cars' bodies at every instant, ``(N,)`` [m]; 0 while they overlap."""
    return rectangle_clearance(body_rectangle(X, params), body_rectangle(X_other, params_other))


# -- running metrics on the device ----------------------------------------------------------------
#
# The closed loop never keeps the plant-rate history: every plant step updates a few running
# sums, maxima and minima (a flat vector, :data:`ACC_FIELDS`), inside the same jitted function
# that integrates the plant. :func:`from_accumulators` turns them into the metrics of
# :func:`state_metrics` (the same formulas; the sums are taken in time order instead of numpy's
# pairwise order, a round-off difference). ``lim`` is :data:`LIMIT_FIELDS` as an array.

ACC_FIELDS = (
    "lat_sum",  # sum over steps of (l_k + l_{k-1}) / 2, l = |e - e_ref| (trapezoid, unit dt)
    "lat_prev",  # l at the last state
    "max_lat",  # max l
    "max_abs_beta",  # max |atan2(vy, vx)|, rad
    "max_abs_e",  # max |e| (the abort test)
    "max_beyond",  # max distance of a body corner beyond a road edge (negative: inside)
    "min_speed",
    "min_gap",  # smallest body clearance to the other car (inf without one)
    "n_states",  # states accumulated, the initial one included
)
N_ACC = len(ACC_FIELDS)
LIMIT_FIELDS = ("e_ref_m", "left_edge_m", "right_edge_m")


def limits_array(e_ref_m: float, left_edge_m: float, right_edge_m: float):
    return np.array([e_ref_m, left_edge_m, right_edge_m], dtype=float)


def _state_terms(x, lim, params: VehicleParams):
    """Per-state terms ``(l, |beta|, |e|, beyond, V)`` of one plant state ``x: (15,)``, JAX."""
    from drifteval._jax import jnp

    e, th = x[dt.IE], x[dt.ITHETA]
    half_l, half_w = 0.5 * params.body_length_m, 0.5 * params.body_width_m
    xc = jnp.stack([half_l, half_l, -half_l, -half_l])
    yc = jnp.stack([half_w, -half_w, half_w, -half_w])
    e_c = e + xc * jnp.sin(th) + yc * jnp.cos(th)
    beyond = jnp.max(jnp.maximum(e_c - lim[1], lim[2] - e_c))
    return (
        jnp.abs(e - lim[0]),
        jnp.abs(jnp.arctan2(x[dt.IVY], x[dt.IVX])),
        jnp.abs(e),
        beyond,
        jnp.hypot(x[dt.IVX], x[dt.IVY]),
    )


def init_accumulators(x, lim, params: VehicleParams, gap=None):
    """Accumulators ``(N_ACC,)`` holding the initial state ``x: (15,)`` (and the initial body
    clearance ``gap`` to another car, None: alone). JAX."""
    from drifteval._jax import jnp

    lat, beta, abs_e, beyond, speed = _state_terms(x, lim, params)
    gap = jnp.inf if gap is None else gap
    zero = 0.0 * lat
    return jnp.stack([zero, lat, lat, beta, abs_e, beyond, speed, gap + zero, 1.0 + zero])


def accumulate(acc, x, lim, params: VehicleParams, gap=None):
    """``acc`` after one more state ``x: (15,)`` (clearance ``gap`` to the other car). JAX."""
    from drifteval._jax import jnp

    lat, beta, abs_e, beyond, speed = _state_terms(x, lim, params)
    gap = jnp.inf if gap is None else gap
    return jnp.stack([
        acc[0] + 0.5 * (lat + acc[1]), lat,
        jnp.maximum(acc[2], lat), jnp.maximum(acc[3], beta), jnp.maximum(acc[4], abs_e),
        jnp.maximum(acc[5], beyond), jnp.minimum(acc[6], speed), jnp.minimum(acc[7], gap),
        acc[8] + 1.0,
    ])


def from_accumulators(
    acc: np.ndarray,
    x_first: np.ndarray,
    x_last: np.ndarray,
    *,
    dt_s: float,
    lane_half_width_m: float,
    abort_lat_err_m: float,
    other: bool,
) -> dict[str, float | bool]:
    """The metrics of :func:`state_metrics` from accumulators ``acc: (N_ACC,)`` over states at a
    uniform step ``dt_s``; ``x_first, x_last: (15,)`` the first and last state."""
    acc = np.asarray(acc, dtype=float)
    n = int(round(acc[8]))
    duration = dt_s * (n - 1)  # as state_metrics' t[-1] - t[0] with t = dt_s * arange(n)
    mean_lat = float(acc[0] * dt_s / duration) if duration > 0.0 else float(acc[1])
    max_lat = float(acc[2])
    return {
        "mean_abs_lat_err_m": mean_lat,
        "max_abs_lat_err_m": max_lat,
        "max_abs_beta_deg": float(np.degrees(acc[3])),
        "departed": bool(max_lat > lane_half_width_m),
        "aborted": bool(acc[4] > abort_lat_err_m),
        "max_off_road_m": float(max(0.0, acc[5])),
        "collided": bool(other and acc[7] <= 0.0),
        "min_clearance_m": float(acc[7]) if other else float("nan"),
        "min_speed_mps": float(acc[6]),
        "distance_m": float(x_last[dt.IS] - x_first[dt.IS]),
        "sim_time_s": float(duration),
    }


def body_rectangle_jax(x, params: VehicleParams):
    """:func:`body_rectangle` of one state ``x: (15,)``: corners ``(4, 2)``. JAX."""
    from drifteval._jax import jnp

    half_l, half_w = 0.5 * params.body_length_m, 0.5 * params.body_width_m
    xc = jnp.stack([half_l, -half_l, -half_l, half_l])
    yc = jnp.stack([half_w, half_w, -half_w, -half_w])
    c, s = jnp.cos(x[dt.IPSI]), jnp.sin(x[dt.IPSI])
    return jnp.stack([x[dt.IX] + xc * c - yc * s, x[dt.IY] + xc * s + yc * c], axis=-1)


def rectangle_clearance_jax(A, B):
    """:func:`rectangle_clearance` of two quadrilaterals ``A, B: (4, 2)``: ``(gap, overlap)``,
    gap 0 where they overlap. JAX."""
    from drifteval._jax import jnp

    def separated(poly):
        edges = jnp.roll(poly, -1, axis=0) - poly
        normals = jnp.stack([-edges[:, 1], edges[:, 0]], axis=-1)  # (4, 2)
        pa, pb = normals @ A.T, normals @ B.T  # (4 axes, 4 vertices)
        return jnp.any((pa.min(-1) > pb.max(-1)) | (pb.min(-1) > pa.max(-1)))

    overlap = ~(separated(A) | separated(B))

    def point_segment(P, S0, S1):
        d = S1 - S0  # (1, 4, 2)
        length2 = jnp.maximum(jnp.sum(d * d, axis=-1), 1e-12)
        u = jnp.clip(jnp.sum((P - S0) * d, axis=-1) / length2, 0.0, 1.0)
        return jnp.linalg.norm(P - (S0 + u[..., None] * d), axis=-1)

    d_ab = point_segment(A[:, None], B[None], jnp.roll(B, -1, axis=0)[None])
    d_ba = point_segment(B[:, None], A[None], jnp.roll(A, -1, axis=0)[None])
    dist = jnp.minimum(d_ab.min(), d_ba.min())
    return jnp.where(overlap, 0.0, dist), overlap
