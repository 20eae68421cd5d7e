"""The geometry of a road: :class:`Road` (a piecewise-linear curvature profile and its lanes),
its curvature, heading and centreline, and the path frame; the paper's two-lane rural road (Sec.
IV-B, Fig. "fig_roadway") is the :class:`Road` of its knots, named ``"paper"``.
:mod:`drifteval.scenario.road` holds the presets and the roads given as data.

Notation (docs/design.md, "Road coordinates and signs"):

- ``s`` [m]: arc length along the road centreline, from 0 to ``length_m``.
- ``e`` [m]: lateral offset from the centreline, positive to the LEFT. Two 3.7 m lanes, road edges
  at ``e = -3.7`` and ``e = +3.7``; the ego vehicle drives in the right lane, ``e_ref = -1.85``.
- ``kappa`` [1/m]: centreline curvature, ``kappa > 0`` is a LEFT-hand curve.
- ``psi`` [rad]: centreline heading, ``psi(0) = 0`` (the road starts at the origin heading +X),
  ``dpsi/ds = kappa``.
- ``X, Y`` [m]: global position, ``dX/ds = cos psi``, ``dY/ds = sin psi``.
- Frenet to global: ``X = Xc(s) - e sin psi(s)``, ``Y = Yc(s) + e cos psi(s)``.

The curvature is piecewise linear in ``s`` (straights, clothoid transitions, circular arcs), so the
heading is piecewise quadratic and is evaluated in closed form; ``X, Y`` come from Simpson's rule on
a 0.25 m table and cubic Hermite interpolation between table nodes (tangents known exactly).
Beyond the ends the road continues with its end curvature (``jnp.interp`` clamps the same way).

``kappa`` runs on numpy arrays and inside ``jax.jit``; everything else here is numpy.

Every road obeys :data:`LANE_WIDTH_RANGE_M`, :data:`MIN_ROAD_RADIUS_M` and
:data:`MAX_ROAD_LENGTH_M` and is named by :data:`NAME_PATTERN`: :class:`Road` checks them itself
and raises :class:`RoadError`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

# NY DOT Highway Design Manual ch. 2: 55 mph non-NHS local-rural road, minimum radius 651 ft
# (198 m), 12 ft (3.7 m) lanes (paper Sec. IV-B).
MIN_RADIUS_M = 198.0
LANE_WIDTH_M = 3.7

# Knots of the piecewise-linear curvature, kappa in units of 1/MIN_RADIUS_M.
# - right-hand curve 60-250 m: S2's front-axle patch at 147 m lies on its arc (125-185 m);
# - left-hand curves 320-520 m and 535-710 m: S2's rear patch at 415 m and both-axle patch at 600 m
#   lie on their arcs (385-455 m, 595-645 m) (paper Sec. V-B);
# - 60-70 m clothoids, cf. AASHTO Green Book spiral lengths for 55 mph and R = 198 m;
# - 1000 m long, so an 800 m run (paper Sec. VI-B) still has the MPC's 96 m horizon on the road.
PAPER_KNOTS = (
    (0.0, 0.0),
    (60.0, 0.0),
    (125.0, -1.0),
    (185.0, -1.0),
    (250.0, 0.0),
    (320.0, 0.0),
    (385.0, 1.0),
    (455.0, 1.0),
    (520.0, 0.0),
    (535.0, 0.0),
    (595.0, 1.0),
    (645.0, 1.0),
    (710.0, 0.0),
    (1000.0, 0.0),
)
PAPER_ROAD_NAME = "paper"
CUSTOM_ROAD_NAME = "custom"  # the name of a road given without one (not the paper's road)

# Rules every road obeys (RoadError otherwise).
LANE_WIDTH_RANGE_M = (2.5, 5.0)  # narrower is no car lane (the car is 1.92 m wide), wider no lane
# Smallest radius anywhere: the path frame (plant, MPC, metrics) is singular at e = R (1 - kappa e
# = 0), and a run may stray up to abort_lat_err_m (20 m by default) before it is stopped, so a
# road needs R > 20 m with margin. The car's own limit L / tan(delta_max) (5 m for the LC500) is
# checked against the scenario's car.
MIN_ROAD_RADIUS_M = 30.0
# Longest road: a campaign's run lasts at most 3600 s of simulated time (its max_time_s, given
# or derived from its distance and speed) and the car tops out near 37 m/s (omega_max R =
# 100 rad/s x 0.368 m), so no run drives 133 km; 200 km holds that with room for the MPC's
# horizon. Every run builds the road's centreline table (a node every TABLE_STEP_M, five float64
# columns): 800 001 nodes, 31 MiB kept and 62 MiB at the peak while it is built, in 0.3 s.
# A 1e12 m road would ask for 29 TiB.
MAX_ROAD_LENGTH_M = 200_000.0
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # used with fullmatch
ROAD_HASH_HEX = 12

TABLE_STEP_M = 0.25


class RoadError(ValueError):
    """A bad road value; ``key`` names the entry (``lane_width_m``, ``segments[2].length_m``,
    ``knots[3].kappa_per_m``, ``line 5.s_m`` of a knots file), so callers never parse the
    one-line message, which gives the value and what is allowed."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


class RoadTable(NamedTuple):
    """Dense samples of the centreline, all of shape ``(n,)``, spacing ``TABLE_STEP_M`` or less."""

    s: np.ndarray
    kappa: np.ndarray
    psi: np.ndarray
    X: np.ndarray
    Y: np.ndarray


class Arc(NamedTuple):
    """A stretch of constant, non-zero curvature between two knots."""

    start_m: float
    end_m: float
    kappa_1pm: float  # > 0: a left-hand curve

    @property
    def radius_m(self) -> float:
        return 1.0 / abs(self.kappa_1pm)

    @property
    def side(self) -> str:
        return "left" if self.kappa_1pm > 0.0 else "right"


class RoadOutline(NamedTuple):
    """Centreline and edges in global coordinates, each ``(n, 2)`` with columns ``X, Y``."""

    centre: np.ndarray
    left: np.ndarray
    right: np.ndarray


def kappa_at(knots_s, knots_kappa, s):
    """Curvature at ``s`` [1/m] by linear interpolation of the knots; jax-traceable.

    Clamps to the end values outside ``[knots_s[0], knots_s[-1]]``. ``s`` may be a scalar or an
    array of any shape; the knots are 1-D arrays (close over them as ``jnp`` constants).
    """
    from drifteval._jax import jnp

    # Sum of clipped ramps instead of jnp.interp: the same piecewise-linear function, but a
    # few fused vector ops with no search, about 3x cheaper inside the plant's RK4 loop, and
    # with a well-defined derivative in s for the MPC's linearisation.
    knots_s = jnp.asarray(knots_s)
    knots_kappa = jnp.asarray(knots_kappa)
    seg = jnp.diff(knots_s)
    slope = jnp.diff(knots_kappa) / seg
    s_ = jnp.expand_dims(jnp.asarray(s), -1)
    return knots_kappa[0] + jnp.sum(slope * jnp.clip(s_ - knots_s[:-1], 0.0, seg), axis=-1)


@dataclass(frozen=True)
class Road:
    """Centreline curvature as a piecewise-linear profile, plus the lane layout.

    ``knots_s`` [m] strictly increasing from 0 to at most :data:`MAX_ROAD_LENGTH_M`;
    ``knots_kappa`` [1/m] at those knots, every ``|kappa| <= 1 / MIN_ROAD_RADIUS_M``;
    ``lane_width_m`` in :data:`LANE_WIDTH_RANGE_M`;
    ``n_lanes_each_way >= 1``. ``name``: None = ``"paper"`` for the paper's road (its knots and
    lanes), ``"custom"`` for any other; ``"paper"`` names the paper's road only. Bad values raise
    :class:`RoadError`.
    """

    knots_s: tuple[float, ...]
    knots_kappa: tuple[float, ...]
    lane_width_m: float = LANE_WIDTH_M
    n_lanes_each_way: int = 1
    name: str | None = None

    def __post_init__(self) -> None:
        try:
            knots_s = tuple(float(v) for v in self.knots_s)
            knots_kappa = tuple(float(v) for v in self.knots_kappa)
        except (TypeError, ValueError):
            raise RoadError("knots_s", f"Road knots must be numbers, got {self.knots_s!r} and "
                            f"{self.knots_kappa!r}") from None
        if len(knots_s) != len(knots_kappa) or len(knots_s) < 2:
            raise RoadError(
                "knots_s",
                f"Road needs at least 2 knots and as many kappa values as s values, "
                f"got {len(knots_s)} s and {len(knots_kappa)} kappa"
            )
        if not (np.all(np.isfinite(knots_s)) and np.all(np.isfinite(knots_kappa))):
            raise RoadError("knots_s", "Road knots must be finite")
        if knots_s[0] != 0.0 or np.any(np.diff(knots_s) <= 0.0):
            raise RoadError("knots_s", f"Road knots_s must start at 0 and increase strictly, "
                            f"got {knots_s}")
        if knots_s[-1] > MAX_ROAD_LENGTH_M:
            raise RoadError("knots_s", length_text(knots_s[-1]))
        with np.errstate(over="ignore"):
            if not np.all(np.isfinite(np.diff(knots_kappa) / np.diff(knots_s))):
                raise RoadError("knots_s", "Road knots are too close: the curvature's rate "
                                "between two of them overflows a float")
        for i, k in enumerate(knots_kappa):
            if abs(k) * MIN_ROAD_RADIUS_M > 1.0:
                raise RoadError(f"knots_kappa[{i}]", radius_text(k, None))
        lo, hi = LANE_WIDTH_RANGE_M
        width = self.lane_width_m
        if isinstance(width, bool) or not isinstance(width, (int, float)) or not lo <= width <= hi:
            raise RoadError("lane_width_m", f"lane width must be in [{lo:g}, {hi:g}] m, "
                            f"got {width!r}")
        lanes = self.n_lanes_each_way
        if isinstance(lanes, bool) or not isinstance(lanes, (int, float)) or lanes != int(lanes) \
                or lanes < 1:
            raise RoadError("n_lanes_each_way", f"n_lanes_each_way must be a whole number >= 1 "
                            f"(a two-way road), got {lanes!r}")
        object.__setattr__(self, "knots_s", knots_s)
        object.__setattr__(self, "knots_kappa", knots_kappa)
        object.__setattr__(self, "lane_width_m", float(width))
        object.__setattr__(self, "n_lanes_each_way", int(lanes))
        default = self.default_name
        name = default if self.name is None else self.name
        if not (isinstance(name, str) and NAME_PATTERN.fullmatch(name)):
            raise RoadError("name", f"road name must be letters, digits, '.', '_' or '-' (not "
                            f"first), got {name!r}")
        if name == PAPER_ROAD_NAME and default != PAPER_ROAD_NAME:
            raise RoadError("name", f"{PAPER_ROAD_NAME!r} names the paper's road (its knots, "
                            f"{LANE_WIDTH_M:g} m lanes, one each way); give this road another name")
        object.__setattr__(self, "name", name)

    @property
    def default_name(self) -> str:
        """The name of this road when none is given: ``"paper"`` for the paper's layout."""
        same = (self.knots_s == PAPER_S and self.knots_kappa == PAPER_KAPPA
                and self.lane_width_m == LANE_WIDTH_M and self.n_lanes_each_way == 1)
        return PAPER_ROAD_NAME if same else CUSTOM_ROAD_NAME

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields; ``name`` only where it is not :attr:`default_name` (the paper's
        road keeps the four keys it always had: run ids hash them)."""
        out: dict[str, Any] = {
            "knots_s": list(self.knots_s),
            "knots_kappa": list(self.knots_kappa),
            "lane_width_m": self.lane_width_m,
            "n_lanes_each_way": self.n_lanes_each_way,
        }
        if self.name != self.default_name:
            out["name"] = self.name
        return out

    def hash(self) -> str:
        """Short content hash of the knots and the lanes (not the name): a row's ``road_hash``."""
        data = {k: v for k, v in self.to_dict().items() if k != "name"}
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:ROAD_HASH_HEX]

    def replace(self, **changes: Any) -> Road:
        """A copy with ``changes``; the name is given anew (None: the default of the result)
        unless ``changes`` has one."""
        changes.setdefault("name", None if self.name == self.default_name else self.name)
        return dataclasses.replace(self, **changes)

    # -- layout ---------------------------------------------------------------------------------

    @property
    def length_m(self) -> float:
        return self.knots_s[-1]

    @property
    def left_edge_m(self) -> float:
        return self.n_lanes_each_way * self.lane_width_m

    @property
    def right_edge_m(self) -> float:
        return -self.n_lanes_each_way * self.lane_width_m

    @property
    def n_lanes(self) -> int:
        """Lanes across the road, both directions."""
        return 2 * self.n_lanes_each_way

    def lane_centre_m(self, lane: int) -> float:
        """Centre ``e`` [m] of lane ``lane``, counted from the right edge: 1 = the rightmost (the
        ego direction's outer lane), :attr:`n_lanes` = the leftmost (the oncoming outer lane)."""
        if isinstance(lane, bool) or not isinstance(lane, int) or not 1 <= lane <= self.n_lanes:
            raise RoadError("lane", f"lane must be a whole number in [1, {self.n_lanes}] (1 = "
                            f"rightmost), got {lane!r}")
        return self.right_edge_m + (lane - 0.5) * self.lane_width_m

    @property
    def e_ref_m(self) -> float:
        """Centre of the ego (rightmost) lane."""
        return self.right_edge_m + 0.5 * self.lane_width_m

    @property
    def oncoming_lane_m(self) -> float:
        """Centre of the oncoming traffic's (leftmost) lane."""
        return self.left_edge_m - 0.5 * self.lane_width_m

    @property
    def min_radius_m(self) -> float:
        kappa_max = max(abs(k) for k in self.knots_kappa)
        return float("inf") if kappa_max == 0.0 else 1.0 / kappa_max

    def arcs(self) -> list[Arc]:
        """The circular arcs of the centreline (the stretches between clothoids and straights)."""
        knots = list(zip(self.knots_s, self.knots_kappa))
        return [Arc(s0, s1, k0) for (s0, k0), (s1, k1) in zip(knots[:-1], knots[1:])
                if k0 == k1 and k0 != 0.0]

    # -- curvature ------------------------------------------------------------------------------

    def kappa(self, s):
        """Curvature [1/m] at ``s``: numpy in, numpy out; jax array or tracer in, jax out."""
        from drifteval._jax import jax

        if isinstance(s, jax.Array):
            return kappa_at(self._knots_jnp()[0], self._knots_jnp()[1], s)
        return np.interp(s, self.knots_s, self.knots_kappa)

    def kappa_fn(self) -> Callable:
        """A jax-traceable ``s -> kappa`` with the knots baked in as float64 constants."""
        knots_s, knots_kappa = self._knots_jnp()
        return functools.partial(kappa_at, knots_s, knots_kappa)

    def _knots_jnp(self):
        from drifteval._jax import jnp

        return (
            jnp.asarray(self.knots_s, dtype=jnp.float64),
            jnp.asarray(self.knots_kappa, dtype=jnp.float64),
        )

    # -- geometry (numpy) -----------------------------------------------------------------------

    def table(self) -> RoadTable:
        """The dense centreline table, computed once per road."""
        return _table(self.knots_s, self.knots_kappa, TABLE_STEP_M)

    def heading(self, s) -> np.ndarray:
        """Centreline heading psi [rad] at ``s``, exact (piecewise-quadratic in ``s``)."""
        return _heading_exact(self.knots_s, self.knots_kappa, _knot_headings(self), s)

    def xy(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Centreline position ``(Xc, Yc)`` [m] at ``s`` (any shape)."""
        s = np.asarray(s, dtype=float)
        tab = self.table()
        inside = np.clip(s, 0.0, self.length_m)
        i = np.clip(np.searchsorted(tab.s, inside, side="right") - 1, 0, tab.s.size - 2)
        h = tab.s[i + 1] - tab.s[i]
        t = (inside - tab.s[i]) / h
        # Cubic Hermite with the exact tangents (cos psi, sin psi) at the nodes.
        h00 = (1.0 + 2.0 * t) * (1.0 - t) ** 2
        h10 = t * (1.0 - t) ** 2
        h01 = t**2 * (3.0 - 2.0 * t)
        h11 = t**2 * (t - 1.0)
        c0, s0 = np.cos(tab.psi[i]), np.sin(tab.psi[i])
        c1, s1 = np.cos(tab.psi[i + 1]), np.sin(tab.psi[i + 1])
        x = h00 * tab.X[i] + h10 * h * c0 + h01 * tab.X[i + 1] + h11 * h * c1
        y = h00 * tab.Y[i] + h10 * h * s0 + h01 * tab.Y[i + 1] + h11 * h * s1
        # Beyond the ends: an arc (or straight) with the end curvature, as kappa() clamps.
        before, after = s < 0.0, s > self.length_m
        if np.any(before):
            dx, dy = _arc_offset(tab.psi[0], tab.kappa[0], s - 0.0)
            x = np.where(before, tab.X[0] + dx, x)
            y = np.where(before, tab.Y[0] + dy, y)
        if np.any(after):
            dx, dy = _arc_offset(tab.psi[-1], tab.kappa[-1], s - self.length_m)
            x = np.where(after, tab.X[-1] + dx, x)
            y = np.where(after, tab.Y[-1] + dy, y)
        return x, y

    def frenet_to_xy(self, s, e) -> tuple[np.ndarray, np.ndarray]:
        """Global ``(X, Y)`` [m] of the point at path coordinates ``(s, e)``; broadcasts."""
        s, e = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(e, dtype=float))
        xc, yc = self.xy(s)
        psi = self.heading(s)
        return xc - e * np.sin(psi), yc + e * np.cos(psi)

    def xy_to_frenet(self, X, Y, *, tol_m: float = 1e-10, max_iter: int = 20):
        """Project global points onto the centreline: ``(s, e)`` [m], same shape as ``X``.

        Nearest table node, then Newton on ``(P - C(s)) . T(s) = 0`` whose derivative is
        ``-(1 - kappa e)``; unique while ``|e| < 1/|kappa|`` (198 m on the paper road).
        """
        from scipy.spatial import cKDTree

        X, Y = np.broadcast_arrays(np.asarray(X, dtype=float), np.asarray(Y, dtype=float))
        shape = X.shape
        px, py = X.ravel(), Y.ravel()
        tab = self.table()
        _, idx = _kdtree(self.knots_s, self.knots_kappa, TABLE_STEP_M, cKDTree).query(
            np.column_stack([px, py])
        )
        s = tab.s[idx]
        for _ in range(max_iter):
            xc, yc = self.xy(s)
            psi = self.heading(s)
            dx, dy = px - xc, py - yc
            along = dx * np.cos(psi) + dy * np.sin(psi)
            e = -dx * np.sin(psi) + dy * np.cos(psi)
            step = along / (1.0 - self.kappa(s) * e)
            s = s + step
            if np.max(np.abs(step), initial=0.0) < tol_m:
                break
        xc, yc = self.xy(s)
        psi = self.heading(s)
        e = -(px - xc) * np.sin(psi) + (py - yc) * np.cos(psi)
        return s.reshape(shape), e.reshape(shape)

    def edges_xy(self, step_m: float = 1.0) -> RoadOutline:
        """Centreline and road edges as polylines sampled every ``step_m`` for plotting."""
        n = int(np.ceil(self.length_m / step_m)) + 1
        s = np.linspace(0.0, self.length_m, n)
        centre = np.column_stack(self.xy(s))
        left = np.column_stack(self.frenet_to_xy(s, np.full_like(s, self.left_edge_m)))
        right = np.column_stack(self.frenet_to_xy(s, np.full_like(s, self.right_edge_m)))
        return RoadOutline(centre=centre, left=left, right=right)


# The paper's knots in 1/m: a Road of them with the paper's lanes is named "paper"
# (Road.default_name); drifteval.scenario.road.paper_road builds it.
PAPER_S = tuple(float(s) for s, _ in PAPER_KNOTS)
PAPER_KAPPA = tuple(k / MIN_RADIUS_M for _, k in PAPER_KNOTS)


def length_text(s_m: float) -> str:
    """Why a road reaching ``s = s_m`` is refused (:data:`MAX_ROAD_LENGTH_M`)."""
    return (f"the road would be {s_m:.6g} m long, more than the longest road allowed, "
            f"{MAX_ROAD_LENGTH_M:.6g} m (a run drives at most 3600 s at up to 37 m/s)")


def radius_text(kappa: float, r_car: float | None) -> str:
    """Why curvature ``kappa`` is refused: below the road minimum, else below the car's turning
    radius ``r_car`` (:class:`Road`'s check and the builders' of :mod:`drifteval.scenario.road`)."""
    radius = 1.0 / abs(kappa)
    if radius < MIN_ROAD_RADIUS_M:
        return (f"radius {radius:.4g} m (curvature {kappa:.4g} 1/m) is below the road minimum "
                f"{MIN_ROAD_RADIUS_M:g} m (the path frame is singular at e = R)")
    return (f"radius {radius:.4g} m (curvature {kappa:.4g} 1/m) is below the car's turning radius "
            f"{r_car:.4g} m (wheelbase / tan(delta_max))")


# -- helpers (cached on the hashable knot tuples) ----------------------------------------------


def _heading_exact(knots_s, knots_kappa, knot_psi, s) -> np.ndarray:
    ks = np.asarray(knots_s)
    kk = np.asarray(knots_kappa)
    s = np.asarray(s, dtype=float)
    i = np.clip(np.searchsorted(ks, s, side="right") - 1, 0, ks.size - 2)
    ds = s - ks[i]
    slope = (kk[i + 1] - kk[i]) / (ks[i + 1] - ks[i])
    psi = knot_psi[i] + kk[i] * ds + 0.5 * slope * ds**2
    # Clamped curvature outside the knots: heading grows linearly with the end value.
    psi = np.where(s < ks[0], knot_psi[0] + kk[0] * (s - ks[0]), psi)
    psi = np.where(s > ks[-1], knot_psi[-1] + kk[-1] * (s - ks[-1]), psi)
    return psi


@functools.lru_cache(maxsize=32)
def _knot_headings_cached(knots_s, knots_kappa) -> np.ndarray:
    ks = np.asarray(knots_s)
    kk = np.asarray(knots_kappa)
    # Exact integral of a linear function over each segment: trapezoid.
    increments = 0.5 * (kk[1:] + kk[:-1]) * np.diff(ks)
    psi = np.concatenate([[0.0], np.cumsum(increments)])
    psi.setflags(write=False)
    return psi


def _knot_headings(road: Road) -> np.ndarray:
    return _knot_headings_cached(road.knots_s, road.knots_kappa)


@functools.lru_cache(maxsize=32)
def _table(knots_s, knots_kappa, step_m) -> RoadTable:
    ks = np.asarray(knots_s)
    # Grid with every knot on it, spacing <= step_m, so no sample straddles a kink in kappa.
    pieces = [
        np.linspace(a, b, int(np.ceil((b - a) / step_m)) + 1)[:-1] for a, b in zip(ks[:-1], ks[1:])
    ]
    s = np.concatenate(pieces + [ks[-1:]])
    knot_psi = _knot_headings_cached(knots_s, knots_kappa)
    psi = _heading_exact(knots_s, knots_kappa, knot_psi, s)
    psi_mid = _heading_exact(knots_s, knots_kappa, knot_psi, 0.5 * (s[1:] + s[:-1]))
    h = np.diff(s)
    # Simpson's rule per interval with the exact heading at the midpoint.
    dx = h / 6.0 * (np.cos(psi[:-1]) + 4.0 * np.cos(psi_mid) + np.cos(psi[1:]))
    dy = h / 6.0 * (np.sin(psi[:-1]) + 4.0 * np.sin(psi_mid) + np.sin(psi[1:]))
    x = np.concatenate([[0.0], np.cumsum(dx)])
    y = np.concatenate([[0.0], np.cumsum(dy)])
    kappa = np.interp(s, knots_s, knots_kappa)
    for arr in (s, kappa, psi, x, y):
        arr.setflags(write=False)
    return RoadTable(s=s, kappa=kappa, psi=psi, X=x, Y=y)


@functools.lru_cache(maxsize=32)
def _kdtree(knots_s, knots_kappa, step_m, tree_cls):
    tab = _table(knots_s, knots_kappa, step_m)
    return tree_cls(np.column_stack([tab.X, tab.Y]))


def _arc_offset(psi0, kappa0, d):
    """Displacement after arc length ``d`` on a constant-curvature arc from heading ``psi0``."""
    t = kappa0 * d
    sinc = np.sinc(t / np.pi)  # sin(t)/t
    cosc = 0.5 * t * np.sinc(t / (2.0 * np.pi)) ** 2  # (1 - cos t)/t
    dx = d * (np.cos(psi0) * sinc - np.sin(psi0) * cosc)
    dy = d * (np.sin(psi0) * sinc + np.cos(psi0) * cosc)
    return dx, dy
