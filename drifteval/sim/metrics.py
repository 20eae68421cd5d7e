"""Run metrics from the plant-rate state history (paper Sec. VI-B, Table I).

Inputs: ``t: (N,)`` s and ``X: (N, 15)`` double-track plant states
(:mod:`drifteval.vehicle.double_track` order) at every plant step of the run, the initial state
included; in S3 also the other car's states ``X_other: (N, 15)`` at the same instants. Column
names are the contract with the campaign tables; units are in the names.

Collisions (S3): each body is its ``body_length_m x body_width_m`` rectangle centred on the CoM
and aligned with the body heading ``psi``, in the global frame (exact, also off the road). Two
rectangles overlap unless one of their four edge normals separates them (separating axis
theorem); the clearance between disjoint rectangles is the smallest vertex-to-edge distance.

Failure margins: every event a run can fail by has a signed, continuous margin, positive when
safe and negative exactly when the event happened (:data:`EVENTS`), so a search can minimise it
and an estimator can rank runs by it:

- ``margin_departed_m``: half a lane minus the max lane error (``departed`` iff negative);
- ``margin_off_road_m``: the smallest distance of a body corner inside the road edges over the
  run, minus the largest distance beyond them once a corner left the road (off the road iff
  ``max_off_road_m > 0`` iff negative);
- ``margin_collided_m``: the signed distance between the two bodies at their closest: the
  clearance while apart, minus the penetration depth (the least overlap along the separating
  axis theorem's axes) once they overlapped (``collided`` iff negative; nan alone). A body
  touching exactly counts as a collision at margin 0, a case of probability zero;
- ``margin_spun_deg``: a sideslip limit (default :data:`SPIN_LIMIT_DEG`, a campaign's
  ``[failure] spin_limit_deg``) minus the max ``|beta|`` (spun iff negative).
"""


from __future__ import annotations

import math
from collections import namedtuple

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
    "margin_departed_m",  # the failure margins (module docstring): negative iff the event
    "margin_off_road_m",
    "margin_collided_m",
    "margin_spun_deg",
    "min_speed_mps",
    "distance_m",  # path length covered, s_end - s_start
    "sim_time_s",
    "wall_time_s",
    "status",  # ok | diverged | error | solver_failed | void
)
SPIN_LIMIT_DEG = 90.0  # the default sideslip limit of the event "spun"
# The failure events: each event's margin column and its unit (the module docstring).
EVENTS = {"departed": ("margin_departed_m", "m"), "off_road": ("margin_off_road_m", "m"),
          "collided": ("margin_collided_m", "m"), "spun": ("margin_spun_deg", "deg")}


# What one unit of each margin's unit weighs in a failure margin over several events: 10 deg of
# sideslip weigh as 1 m of lateral distance (a car sliding 10 deg further is about as close to
# losing it as one 1 m nearer the lane's edge: a stated convention, not a physical law).
MARGIN_UNITS = {"m": 1.0, "deg": 10.0}


def failure_margin(row, events: tuple[str, ...]) -> float:
    """The margin of the failure "any of ``events``": the smallest of their margins, each in
    its unit (:data:`MARGIN_UNITS`); negative exactly when one of them happened. NaN when a
    margin is missing (a run with no metrics)."""
    margins = []
    for event in events:
        column, unit = EVENTS[event]
        value = row[column]
        value = math.nan if value is None else float(value)
        if math.isnan(value):
            return math.nan
        margins.append(value / MARGIN_UNITS[unit])
    return min(margins)


def spin_margin(max_abs_beta_deg: float, spin_limit_deg: float = SPIN_LIMIT_DEG) -> float:
    """``margin_spun_deg``: the sideslip limit minus the max ``|beta|``."""
    return float(spin_limit_deg - max_abs_beta_deg)


def event_happened(row, event: str, spin_limit_deg: float = SPIN_LIMIT_DEG) -> bool:
    """Whether a row's metrics say ``event`` happened, from its flags and maxima (not from its
    margin): what the margins' sign is tested against."""
    if event == "departed":
        return bool(row["departed"])
    if event == "off_road":
        return bool(row["max_off_road_m"] > 0.0)
    if event == "collided":
        return bool(row["collided"])
    if event == "spun":
        return bool(row["max_abs_beta_deg"] > spin_limit_deg)
    raise ValueError(f"unknown event {event!r}: one of {', '.join(EVENTS)}")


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
    max_beta_deg = float(np.degrees(np.max(np.abs(beta))))
    beyond = _max_beyond(X, left_edge_m, right_edge_m, params)
    if X_other is None:
        collided, min_clearance, margin_collided = False, float("nan"), float("nan")
    else:
        X_other = np.asarray(X_other, dtype=float)
        if X_other.shape != X.shape:
            raise ValueError(f"X_other must have the shape of X {X.shape}, got {X_other.shape}")
        signed = signed_distance(X, X_other, params, params_other or params)
        margin_collided = float(np.min(signed))
        collided, min_clearance = bool(margin_collided <= 0.0), max(0.0, margin_collided)
    return {
        "mean_abs_lat_err_m": mean_lat,
        "max_abs_lat_err_m": max_lat,
        "max_abs_beta_deg": max_beta_deg,
        "departed": bool(max_lat > lane_half_width_m),
        "aborted": bool(np.max(np.abs(X[:, dt.IE])) > abort_lat_err_m),
        "max_off_road_m": max(0.0, beyond),
        "collided": collided,
        "min_clearance_m": min_clearance,
        "margin_departed_m": float(lane_half_width_m - max_lat),
        "margin_off_road_m": -beyond,
        "margin_collided_m": margin_collided,
        "margin_spun_deg": spin_margin(max_beta_deg),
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
    return max(0.0, _max_beyond(X, left_edge_m, right_edge_m, params))


def _max_beyond(X, left_edge_m: float, right_edge_m: float, params: VehicleParams) -> float:
    """Largest signed distance [m] of a body corner beyond a road edge (negative: inside)."""
    e_c = corner_offsets(np.asarray(X, dtype=float), params)
    return float(np.max(np.maximum(e_c - left_edge_m, right_edge_m - e_c)))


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


def penetration_depth(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """How deep convex quadrilaterals ``A, B: (N, 4, 2)`` overlap, ``(N,)``: the least overlap of
    their projections on the unit edge normals of both (separating axis theorem); <= 0 where
    one axis separates them."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    depth = np.full(A.shape[0], np.inf)
    for poly in (A, B):
        edges = np.roll(poly, -1, axis=1) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
        pa = np.einsum("nkd,njd->nkj", normals, A)
        pb = np.einsum("nkd,njd->nkj", normals, B)
        overlap = np.minimum(pa.max(-1) - pb.min(-1), pb.max(-1) - pa.min(-1))
        depth = np.minimum(depth, overlap.min(-1))
    return depth


def signed_distance(
    X: np.ndarray, X_other: np.ndarray, params: VehicleParams, params_other: VehicleParams
) -> np.ndarray:
    """The two bodies' signed distance at every instant, ``(N,)`` [m]: the clearance while they
    are apart, minus the penetration depth while they overlap."""
    A, B = body_rectangle(X, params), body_rectangle(X_other, params_other)
    return np.where(rectangles_overlap(A, B), -np.maximum(penetration_depth(A, B), 0.0),
                    rectangle_clearance(A, B))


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
    "min_gap",  # smallest signed distance to the other car's body (inf without one)
    "n_states",  # states accumulated, the initial one included
)
N_ACC = len(ACC_FIELDS)
LIMIT_FIELDS = ("e_ref_m", "left_edge_m", "right_edge_m")
# Where each field is in ``acc`` and in ``lim``.
_ACC = namedtuple("AccIndex", ACC_FIELDS)(*range(N_ACC))
_LIM = namedtuple("LimitIndex", LIMIT_FIELDS)(*range(len(LIMIT_FIELDS)))


def _state_terms(x, lim, params: VehicleParams):
    """Per-state terms ``(l, |beta|, |e|, beyond, V)`` of one plant state ``x: (15,)``, JAX."""
    from drifteval._jax import jnp

    e, th = x[dt.IE], x[dt.ITHETA]
    half_l, half_w = 0.5 * params.body_length_m, 0.5 * params.body_width_m
    xc = jnp.stack([half_l, half_l, -half_l, -half_l])
    yc = jnp.stack([half_w, -half_w, half_w, -half_w])
    e_c = e + xc * jnp.sin(th) + yc * jnp.cos(th)
    beyond = jnp.max(jnp.maximum(e_c - lim[_LIM.left_edge_m], lim[_LIM.right_edge_m] - e_c))
    return (
        jnp.abs(e - lim[_LIM.e_ref_m]),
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
        acc[_ACC.lat_sum] + 0.5 * (lat + acc[_ACC.lat_prev]), lat,
        jnp.maximum(acc[_ACC.max_lat], lat), jnp.maximum(acc[_ACC.max_abs_beta], beta),
        jnp.maximum(acc[_ACC.max_abs_e], abs_e), jnp.maximum(acc[_ACC.max_beyond], beyond),
        jnp.minimum(acc[_ACC.min_speed], speed), jnp.minimum(acc[_ACC.min_gap], gap),
        acc[_ACC.n_states] + 1.0,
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
    a = dict(zip(ACC_FIELDS, np.asarray(acc, dtype=float)))
    n = int(round(a["n_states"]))
    duration = dt_s * (n - 1)  # as state_metrics' t[-1] - t[0] with t = dt_s * arange(n)
    mean_lat = float(a["lat_sum"] * dt_s / duration) if duration > 0.0 else float(a["lat_prev"])
    max_lat = float(a["max_lat"])
    max_beta_deg = float(np.degrees(a["max_abs_beta"]))
    return {
        "mean_abs_lat_err_m": mean_lat,
        "max_abs_lat_err_m": max_lat,
        "max_abs_beta_deg": max_beta_deg,
        "departed": bool(max_lat > lane_half_width_m),
        "aborted": bool(a["max_abs_e"] > abort_lat_err_m),
        "max_off_road_m": float(max(0.0, a["max_beyond"])),
        "collided": bool(other and a["min_gap"] <= 0.0),
        "min_clearance_m": float(max(0.0, a["min_gap"])) if other else float("nan"),
        "margin_departed_m": float(lane_half_width_m - max_lat),
        "margin_off_road_m": float(-a["max_beyond"]),
        "margin_collided_m": float(a["min_gap"]) if other else float("nan"),
        "margin_spun_deg": spin_margin(max_beta_deg),
        "min_speed_mps": float(a["min_speed"]),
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
    """The signed distance (:func:`signed_distance`) of two quadrilaterals ``A, B: (4, 2)`` and
    whether they overlap: ``(gap, overlap)``, gap minus the penetration depth where they
    overlap. JAX."""
    from drifteval._jax import jnp

    def separated(poly):
        edges = jnp.roll(poly, -1, axis=0) - poly
        normals = jnp.stack([-edges[:, 1], edges[:, 0]], axis=-1)  # (4, 2)
        pa, pb = normals @ A.T, normals @ B.T  # (4 axes, 4 vertices)
        return jnp.any((pa.min(-1) > pb.max(-1)) | (pb.min(-1) > pa.max(-1)))

    overlap = ~(separated(A) | separated(B))

    def depth(poly):  # the least overlap of the projections on poly's unit edge normals
        edges = jnp.roll(poly, -1, axis=0) - poly
        normals = jnp.stack([-edges[:, 1], edges[:, 0]], axis=-1)
        normals = normals / jnp.maximum(jnp.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
        pa, pb = normals @ A.T, normals @ B.T
        return jnp.min(jnp.minimum(pa.max(-1) - pb.min(-1), pb.max(-1) - pa.min(-1)))

    def point_segment(P, S0, S1):
        d = S1 - S0  # (1, 4, 2)
        length2 = jnp.maximum(jnp.sum(d * d, axis=-1), 1e-12)
        u = jnp.clip(jnp.sum((P - S0) * d, axis=-1) / length2, 0.0, 1.0)
        return jnp.linalg.norm(P - (S0 + u[..., None] * d), axis=-1)

    d_ab = point_segment(A[:, None], B[None], jnp.roll(B, -1, axis=0)[None])
    d_ba = point_segment(B[:, None], A[None], jnp.roll(A, -1, axis=0)[None])
    dist = jnp.minimum(d_ab.min(), d_ba.min())
    inside = jnp.maximum(jnp.minimum(depth(A), depth(B)), 0.0)
    return jnp.where(overlap, -inside, dist), overlap
