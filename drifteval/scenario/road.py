"""The two-lane rural road of the paper (Sec. IV-B, Fig. "fig_roadway").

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

Roads as data (:data:`ROAD_PRESETS`, :func:`road_preset`, :func:`road_from_knots`,
:func:`read_knots_csv`, :func:`road_from_segments`): the curvature is continuous by construction
(linear between knots), so a road given as segments must join a straight and an arc by a
clothoid; a bad value raises :class:`RoadError` naming the entry (``segments[2].length_m``).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping, NamedTuple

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
_PAPER_KNOTS = (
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

FT_M = 0.3048
MPH_MPS = 0.44704

# The mountain road: a 40 mph (64 km/h) two-lane rural road in mountainous terrain, to the rules
# NYSDOT HDM ch. 2 takes from the AASHTO Green Book (2011): the minimum radius at the design speed
# for emax = 8 %, the usual limit where snow and ice prevail (the scenarios drive on snow), from
# the Green Book's table of minimum radii for limiting e and f (Table 3-7): 444 ft (135.3 m) at
# 40 mph; 11 ft (3.35 m) lanes. The paper's 651 ft at 55 mph is no row of that table (55 mph:
# 1190 ft at emax 4 %, 960 ft at 8 %, 821 ft at 12 %), so it fixes no emax to carry over: its
# V^2 / (g R) = 0.31 is a 0.31 g curve at the design speed; this road's 0.24 g at 40 mph is the
# table's, a gentler curve for its speed than the paper's.
MOUNTAIN_ROAD_NAME = "mountain"
MOUNTAIN_DESIGN_SPEED_MPS = 40.0 * MPH_MPS  # 17.88 m/s
MOUNTAIN_MIN_RADIUS_M = 444.0 * FT_M  # 135.33 m
MOUNTAIN_LANE_WIDTH_M = 3.3528  # 11 ft
# Clothoids of 40 m: at least 2 s of travel at 40 mph (35.8 m, the Green Book's desirable spiral
# length) and below its maximum spiral length sqrt(24 p_max R) = 57 m (p_max = 1.0 m). Reverse
# curves pass from one radius to the other through one clothoid of 80 m (the same curvature rate).
_L = 40.0
_R = MOUNTAIN_MIN_RADIUS_M
_MOUNTAIN_SEGMENTS = (
    {"kind": "straight", "length_m": 50.0},
    {"kind": "clothoid", "length_m": _L, "to_radius_m": _R, "turn": "right"},
    {"kind": "arc", "length_m": 80.0},
    {"kind": "clothoid", "length_m": 2 * _L, "to_radius_m": _R, "turn": "left"},
    {"kind": "arc", "length_m": 100.0},
    {"kind": "clothoid", "length_m": _L, "to_straight": True},
    {"kind": "straight", "length_m": 60.0},
    {"kind": "clothoid", "length_m": _L, "to_radius_m": _R, "turn": "left"},
    {"kind": "arc", "length_m": 70.0},
    {"kind": "clothoid", "length_m": 2 * _L, "to_radius_m": _R, "turn": "right"},
    {"kind": "arc", "length_m": 100.0},
    {"kind": "clothoid", "length_m": _L, "to_straight": True},
    {"kind": "straight", "length_m": 50.0},
    {"kind": "clothoid", "length_m": _L, "to_radius_m": _R, "turn": "left"},
    {"kind": "arc", "length_m": 80.0},
    {"kind": "clothoid", "length_m": _L, "to_straight": True},
    # 1100 m: an 800 m run from anywhere in the first 200 m keeps the MPC's horizon on the road
    {"kind": "straight", "length_m": 110.0},
)

# Rules every road obeys (RoadError otherwise).
LANE_WIDTH_RANGE_M = (2.5, 5.0)  # narrower is no car lane (the car is 1.92 m wide), wider no lane
# Smallest radius anywhere: the path frame (plant, MPC, metrics) is singular at e = R (1 - kappa e
# = 0), and a run may stray up to abort_lat_err_m (20 m by default) before it is stopped, so a
# road needs R > 20 m with margin. The car's own limit L / tan(delta_max) (5 m for the LC500) is
# checked against the scenario's car.
MIN_ROAD_RADIUS_M = 30.0
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # used with fullmatch
ROAD_HASH_HEX = 12
SEGMENT_KINDS = ("straight", "clothoid", "arc")
TURNS = ("left", "right")
KNOTS_CSV_COLUMNS = ("s_m", "kappa_per_m")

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

    ``knots_s`` [m] strictly increasing from 0; ``knots_kappa`` [1/m] at those knots, every
    ``|kappa| <= 1 / MIN_ROAD_RADIUS_M``; ``lane_width_m`` in :data:`LANE_WIDTH_RANGE_M`;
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
        for i, k in enumerate(knots_kappa):
            if abs(k) * MIN_ROAD_RADIUS_M > 1.0:
                raise RoadError(f"knots_kappa[{i}]", _radius_text(k, None))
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
        same = (self.knots_s == _PAPER_S and self.knots_kappa == _PAPER_KAPPA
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


_PAPER_S = tuple(float(s) for s, _ in _PAPER_KNOTS)
_PAPER_KAPPA = tuple(k / MIN_RADIUS_M for _, k in _PAPER_KNOTS)


def paper_road() -> Road:
    """The paper's NY-DOT-based road: R_min = 198 m, clothoid transitions, 1000 m long."""
    return Road(knots_s=_PAPER_S, knots_kappa=_PAPER_KAPPA)


@functools.lru_cache(maxsize=1)
def mountain_road() -> Road:
    """The 40 mph mountain road: R_min = 135.3 m (444 ft), 3.35 m (11 ft) lanes, five curves left
    and right (two reverse curves) joined by clothoids, 1100 m long."""
    return road_from_segments(_MOUNTAIN_SEGMENTS, lane_width_m=MOUNTAIN_LANE_WIDTH_M,
                              name=MOUNTAIN_ROAD_NAME)


# Named roads: name -> a function that builds it (built on first use: the mountain road's check
# against the car's turning radius imports the car).
ROAD_PRESETS: Mapping[str, Callable[[], Road]] = MappingProxyType(
    {PAPER_ROAD_NAME: paper_road, MOUNTAIN_ROAD_NAME: mountain_road}
)


def road_preset(name: str) -> Road:
    """The road preset ``name`` (:data:`ROAD_PRESETS`)."""
    if name not in ROAD_PRESETS:
        raise RoadError("preset", f"unknown road preset {name!r}; presets: "
                        f"{', '.join(ROAD_PRESETS)}")
    return ROAD_PRESETS[name]()


def road_columns(road: Road | Mapping[str, Any]) -> dict[str, str]:
    """The run-row columns of a road (a :class:`Road` or its :meth:`Road.to_dict`):
    ``road_name`` and ``road_hash``."""
    if not isinstance(road, Road):
        road = Road(**dict(road))
    return {"road_name": road.name, "road_hash": road.hash()}


# -- roads as data -------------------------------------------------------------------------------


def min_turn_radius_m(vehicle=None) -> float:
    """The smallest radius the car can drive [m]: wheelbase / tan(delta_max) (kinematic
    single track; LC500 by default)."""
    if vehicle is None:
        from drifteval.vehicle.params import LC500 as vehicle
    return vehicle.L / math.tan(vehicle.delta_max)


def road_from_knots(
    knots: Iterable[tuple[float, float]],
    *,
    lane_width_m: float = LANE_WIDTH_M,
    n_lanes_each_way: int = 1,
    name: str | None = None,
    vehicle=None,
) -> Road:
    """A road from ``(s_m, kappa_per_m)`` knots: ``s`` from 0, strictly increasing; ``kappa > 0`` a
    left-hand curve, linear between knots. ``name``: None = ``"custom"`` (``"paper"`` if they are
    the paper's). ``vehicle``: the car whose turning radius bounds the curvature (LC500).
    Raises :class:`RoadError` with ``key`` ``knots``, ``knots[i].s_m``, ``knots[i].kappa_per_m``,
    ``lane_width_m``, ``n_lanes_each_way`` or ``name``."""
    try:
        rows = [tuple(k) for k in knots]
    except TypeError:
        raise RoadError("knots", f"knots must be (s_m, kappa_per_m) pairs, got {knots!r}") from None
    if len(rows) < 2:
        raise RoadError("knots", f"a road needs at least 2 knots (s_m, kappa_per_m), got "
                        f"{len(rows)}")
    r_car = min_turn_radius_m(vehicle)
    prev = None
    for i, row in enumerate(rows):
        if len(row) != 2:
            raise RoadError(f"knots[{i}]", f"a knot is a pair (s_m, kappa_per_m), got {row!r}")
        s = _number(f"knots[{i}].s_m", row[0])
        k = _number(f"knots[{i}].kappa_per_m", row[1])
        if i == 0 and s != 0.0:
            raise RoadError(f"knots[{i}].s_m", f"the first knot must be at s = 0 m, got {s:g}")
        if prev is not None and s <= prev:
            raise RoadError(f"knots[{i}].s_m", f"s must increase strictly: {s:g} m after "
                            f"{prev:g} m")
        _check_radius(f"knots[{i}].kappa_per_m", k, r_car)
        prev = s
    return Road(knots_s=tuple(float(r[0]) for r in rows),
                knots_kappa=tuple(float(r[1]) for r in rows),
                lane_width_m=_layout("lane_width_m", lane_width_m),
                n_lanes_each_way=n_lanes_each_way, name=name)


def read_knots_csv(path: str | Path) -> tuple[tuple[float, float], ...]:
    """The knots of a CSV file with a header and the columns ``s_m,kappa_per_m`` (any others are
    ignored), one knot a line: ``((s_m, kappa_per_m), ...)`` for :func:`road_from_knots`.
    Raises :class:`RoadError`: ``key`` ``path`` (no such file), ``header`` (a column missing),
    ``line N.s_m`` / ``line N.kappa_per_m`` (not a number, not finite, ``s`` not increasing
    strictly) or ``knots`` (fewer than 2)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise RoadError("path", f"no road knots file {str(path)!r}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise RoadError("path", f"cannot read road knots file {str(path)!r}: {err}") from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in KNOTS_CSV_COLUMNS if c not in header]
    if missing:
        got = ",".join(header) or "none"
        raise RoadError("header", f"road knots file {str(path)!r} needs the columns "
                        f"{','.join(KNOTS_CSV_COLUMNS)}, got {got}")
    knots: list[tuple[float, float]] = []
    for row in reader:
        row = {(k or "").strip(): v for k, v in row.items()}
        line = reader.line_num
        if all((v or "").strip() == "" for v in row.values() if isinstance(v, str)):
            continue  # a blank line
        values = []
        for column in KNOTS_CSV_COLUMNS:
            key = f"line {line}.{column}"
            raw = (row.get(column) or "").strip()
            try:
                value = float(raw)
            except ValueError:
                raise RoadError(key, f"{str(path)!r}: {raw!r} is not a number") from None
            if not math.isfinite(value):
                raise RoadError(key, f"{str(path)!r}: must be finite, got {raw!r}")
            values.append(value)
        if knots and values[0] <= knots[-1][0]:
            raise RoadError(f"line {line}.s_m", f"{str(path)!r}: s must increase strictly, got "
                            f"{values[0]:g} m after {knots[-1][0]:g} m")
        knots.append((values[0], values[1]))
    if len(knots) < 2:
        raise RoadError("knots", f"road knots file {str(path)!r} has {len(knots)} knot(s); a road "
                        f"needs at least 2")
    return tuple(knots)


_SEGMENT_KEYS = {
    "straight": ("kind", "length_m"),
    "clothoid": ("kind", "length_m", "to_radius_m", "to_curvature_per_m", "to_straight", "turn"),
    "arc": ("kind", "length_m", "radius_m", "turn"),
}


def road_from_segments(
    segments: Iterable[Mapping[str, Any]],
    *,
    lane_width_m: float = LANE_WIDTH_M,
    n_lanes_each_way: int = 1,
    name: str | None = None,
    vehicle=None,
) -> Road:
    """A road from its pieces in driving order, each a mapping with ``kind``:

    - ``{kind = "straight", length_m}``;
    - ``{kind = "clothoid", length_m, <target>}``: the curvature runs linearly to the target,
      one of ``to_radius_m`` with ``turn = "left" | "right"``, ``to_curvature_per_m`` (signed,
      > 0 left; 0 = straight) or ``to_straight = true``;
    - ``{kind = "arc", length_m, radius_m?, turn?}``: constant curvature; without ``radius_m`` it
      keeps the curvature the road has reached (a clothoid's end); with it (and ``turn``) that
      must be the curvature reached, since the curvature is continuous. Only the first segment
      may set a curvature of its own (the road then starts on the arc).

    Curvature never jumps: a straight after a curve, or an arc of another radius, needs a clothoid
    between them (refused otherwise, with a message saying so). The road starts straight unless
    its first segment is an arc. Radii must be at least :data:`MIN_ROAD_RADIUS_M` and at least
    the car's turning radius (:func:`min_turn_radius_m` of ``vehicle``, the LC500 by default).
    Raises :class:`RoadError` with ``key`` ``segments[i].<field>``."""
    try:
        items = list(segments)
    except TypeError:
        raise RoadError("segments", f"segments must be a list of tables, "
                        f"got {segments!r}") from None
    if not items:
        raise RoadError("segments", "a road needs at least one segment")
    r_car = min_turn_radius_m(vehicle)
    s, kappa = 0.0, 0.0
    knots = [(0.0, 0.0)]
    for i, seg in enumerate(items):
        at = f"segments[{i}]"
        if not isinstance(seg, Mapping):
            raise RoadError(at, f"a segment is a table with kind = {' | '.join(SEGMENT_KINDS)}, "
                            f"got {seg!r}")
        kind = seg.get("kind")
        if kind not in SEGMENT_KINDS:
            raise RoadError(f"{at}.kind", f"kind must be one of {', '.join(SEGMENT_KINDS)}, "
                            f"got {kind!r}")
        unknown = sorted(set(seg) - set(_SEGMENT_KEYS[kind]))
        if unknown:
            raise RoadError(f"{at}.{unknown[0]}", f"not a key of a {kind}; allowed: "
                            f"{', '.join(_SEGMENT_KEYS[kind])}")
        if "length_m" not in seg:
            raise RoadError(f"{at}.length_m", f"a {kind} needs length_m (> 0 m)")
        length = _number(f"{at}.length_m", seg["length_m"])
        if not length > 0.0:
            raise RoadError(f"{at}.length_m", f"length must be > 0 m, got {length:g}")
        if kind == "straight":
            if kappa != 0.0:
                raise RoadError(f"{at}.kind", f"a straight right after curvature "
                                f"{_curvature_text(kappa)} would make the curvature jump; put a "
                                f"clothoid with to_straight = true before it")
            target = 0.0
        elif kind == "clothoid":
            target = _clothoid_target(at, seg, r_car)
        else:
            target = _arc_curvature(at, seg, r_car, kappa, first=i == 0)
            if i == 0:
                knots[0] = (0.0, target)
        s += length
        kappa = target
        knots.append((s, kappa))
    return Road(knots_s=tuple(k[0] for k in knots), knots_kappa=tuple(k[1] for k in knots),
                lane_width_m=_layout("lane_width_m", lane_width_m),
                n_lanes_each_way=n_lanes_each_way, name=name)


def _clothoid_target(at: str, seg: Mapping[str, Any], r_car: float) -> float:
    given = [k for k in ("to_radius_m", "to_curvature_per_m", "to_straight") if k in seg]
    if len(given) != 1:
        raise RoadError(f"{at}.{given[1] if len(given) > 1 else 'to_radius_m'}",
                        f"a clothoid needs exactly one of to_radius_m (with turn), "
                        f"to_curvature_per_m or to_straight = true, got "
                        f"{', '.join(given) or 'none'}")
    which = given[0]
    if which != "to_radius_m" and "turn" in seg:
        raise RoadError(f"{at}.turn", f"turn goes with to_radius_m; {which} needs none "
                        f"(to_curvature_per_m is signed, > 0 left)")
    if which == "to_straight":
        if seg["to_straight"] is not True:
            raise RoadError(f"{at}.to_straight", f"to_straight must be true (or left out), got "
                            f"{seg['to_straight']!r}")
        return 0.0
    if which == "to_curvature_per_m":
        k = _number(f"{at}.to_curvature_per_m", seg["to_curvature_per_m"])
        _check_radius(f"{at}.to_curvature_per_m", k, r_car)
        return k
    return _signed_curvature(at, seg, "to_radius_m", r_car)


def _arc_curvature(at: str, seg: Mapping[str, Any], r_car: float, kappa: float, first: bool):
    if "radius_m" not in seg:
        if "turn" in seg:
            raise RoadError(f"{at}.turn", "turn goes with radius_m; an arc without radius_m "
                            "keeps the curvature reached (and its side)")
        if kappa == 0.0:
            raise RoadError(f"{at}.radius_m", "an arc on a straight needs radius_m and turn, or a "
                            "clothoid before it that reaches its radius")
        return kappa
    k = _signed_curvature(at, seg, "radius_m", r_car)
    if first or abs(k - kappa) <= 1e-9 * abs(k):
        return k if first else kappa  # the curvature reached, never a round-off step
    raise RoadError(f"{at}.radius_m", f"an arc of {_curvature_text(k)} right after "
                    f"{_curvature_text(kappa)} would make the curvature jump; put a clothoid "
                    f"before it (or leave radius_m out to keep the curvature)")


def _signed_curvature(at: str, seg: Mapping[str, Any], key: str, r_car: float) -> float:
    radius = _number(f"{at}.{key}", seg[key])
    if not radius > 0.0:
        raise RoadError(f"{at}.{key}", f"radius must be > 0 m, got {radius:g}")
    _check_radius(f"{at}.{key}", 1.0 / radius, r_car)
    turn = seg.get("turn")
    if turn not in TURNS:
        raise RoadError(f"{at}.turn", f"{key} needs turn = \"left\" or \"right\", got {turn!r}")
    return 1.0 / radius if turn == "left" else -1.0 / radius


def _check_radius(key: str, kappa: float, r_car: float | None) -> None:
    """A curvature is refused beyond the road-rules floor and beyond the car's turning circle."""
    if abs(kappa) * MIN_ROAD_RADIUS_M > 1.0 or (r_car is not None and abs(kappa) * r_car > 1.0):
        raise RoadError(key, _radius_text(kappa, r_car))


def _radius_text(kappa: float, r_car: float | None) -> str:
    radius = 1.0 / abs(kappa)
    if radius < MIN_ROAD_RADIUS_M:
        return (f"radius {radius:.4g} m (curvature {kappa:.4g} 1/m) is below the road minimum "
                f"{MIN_ROAD_RADIUS_M:g} m (the path frame is singular at e = R)")
    return (f"radius {radius:.4g} m (curvature {kappa:.4g} 1/m) is below the car's turning radius "
            f"{r_car:.4g} m (wheelbase / tan(delta_max))")


def _curvature_text(kappa: float) -> str:
    if kappa == 0.0:
        return "0 (straight)"
    return f"1/{1.0 / abs(kappa):.4g} m ({'left' if kappa > 0.0 else 'right'})"


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RoadError(key, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise RoadError(key, f"must be finite, got {value!r}")
    return float(value)


def _layout(key: str, value: Any) -> Any:
    """Lane width given as data: a number (the range is :class:`Road`'s to check)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RoadError(key, f"must be a number in [{LANE_WIDTH_RANGE_M[0]:g}, "
                        f"{LANE_WIDTH_RANGE_M[1]:g}] m, got {value!r}")
    return value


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


ROAD_TABLE_KEYS = ("preset", "knots", "knots_file", "segments", "lane_width_m",
                   "n_lanes_each_way", "name")


def road_from_table(table: Mapping[str, Any], *, base: str | Path = ".", vehicle=None) -> Road:
    """The road of a ``[road]`` table (a campaign spec's, or ``drifteval simulate --road
    FILE``'s): one of ``preset`` (:data:`ROAD_PRESETS`, the default ``"paper"``), ``knots``
    (``[[s_m, kappa_per_m], ...]``), ``knots_file`` (a CSV as :func:`read_knots_csv` reads it,
    relative to ``base``) or ``segments`` (:func:`road_from_segments`), with the optional
    ``lane_width_m``, ``n_lanes_each_way`` and ``name``. :class:`RoadError` whose ``key`` is
    the table's key (``segments[2].length_m``, ``knots_file``...)."""
    unknown = sorted(set(table) - set(ROAD_TABLE_KEYS))
    if unknown:
        raise RoadError(unknown[0], f"is not a [road] key; allowed: {', '.join(ROAD_TABLE_KEYS)}")
    forms = [k for k in ("preset", "knots", "knots_file", "segments") if k in table]
    if len(forms) > 1:
        raise RoadError(forms[1], f"a road is one of preset, knots, knots_file or segments, got "
                                  f"{' and '.join(forms)}")
    layout = {k: table[k] for k in ("lane_width_m", "n_lanes_each_way") if k in table}
    form = forms[0] if forms else "preset"
    if form == "preset":
        if "name" in table:
            raise RoadError("name", "names a road given by knots or segments; a preset has its "
                                    "own name")
        preset = table.get("preset", PAPER_ROAD_NAME)
        if not isinstance(preset, str):
            raise RoadError("preset", f"must be a preset name ({', '.join(ROAD_PRESETS)}), got "
                                      f"{preset!r}")
        road = road_preset(preset)
        if not layout:
            return road
        return road_from_knots(zip(road.knots_s, road.knots_kappa), vehicle=vehicle,
                               name=f"{preset}-{_layout_label(layout)}",
                               **{"lane_width_m": road.lane_width_m,
                                  "n_lanes_each_way": road.n_lanes_each_way,
                                  **layout})
    options = {**layout, "name": table.get("name"), "vehicle": vehicle}
    if form == "segments":
        segments = table["segments"]
        if not isinstance(segments, list) or not all(isinstance(s, Mapping) for s in segments):
            raise RoadError("segments", "must be a list of tables such as { kind = "
                                        "\"straight\", length_m = 100 }")
        return road_from_segments(segments, **options)
    if form == "knots_file":
        if not isinstance(table["knots_file"], str):
            raise RoadError("knots_file", f"must be a path, got {table['knots_file']!r}")
        try:
            knots = read_knots_csv(Path(base) / table["knots_file"])
        except RoadError as err:
            raise RoadError("knots_file", str(err)) from None
    else:
        knots = table["knots"]
        if not isinstance(knots, list) or not all(
                isinstance(k, (list, tuple)) and len(k) == 2 for k in knots):
            raise RoadError("knots", "must be a list of [s_m, kappa_per_m] pairs")
    return road_from_knots([tuple(k) for k in knots], **options)


def _layout_label(layout: Mapping[str, Any]) -> str:
    """``lanes3m`` for a 3 m lane width, ``2x`` for two lanes each way: a preset's name with
    another layout says so."""
    parts = []
    if "lane_width_m" in layout and isinstance(layout["lane_width_m"], (int, float)):
        parts.append(f"lanes{layout['lane_width_m']:g}m")
    if "n_lanes_each_way" in layout and isinstance(layout["n_lanes_each_way"], int):
        parts.append(f"{layout['n_lanes_each_way']}x")
    return "-".join(parts) or "layout"
