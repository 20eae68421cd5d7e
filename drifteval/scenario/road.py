"""The roads as data: the presets (:data:`ROAD_PRESETS`: the paper's two-lane rural road of Sec.
IV-B, :func:`paper_road`, and the 40 mph :func:`mountain_road`), the builders of a road from its
knots (:func:`road_from_knots`, :func:`read_knots_csv`), from its segments
(:func:`road_from_segments`) or from a ``[road]`` table (:func:`road_from_table`), the car's
turning radius that bounds their curvature (:func:`min_turn_radius_m`), and a road's run-row
columns (:func:`road_columns`).

The curvature is continuous by construction (linear between knots), so a road given as segments
must join a straight and an arc by a clothoid; a bad value raises :class:`RoadError` naming the
entry (``segments[2].length_m``).

The geometry (:class:`Road`, its coordinates ``s, e, kappa, psi, X, Y``, its tables and the rules
every road obeys) is :mod:`drifteval.scenario.road_geometry`'s; its names import from here too.
"""

from __future__ import annotations

import csv
import functools
import math
import os
import stat
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping

from drifteval.scenario.road_geometry import (PAPER_KAPPA, PAPER_S, LANE_WIDTH_M,
                                              LANE_WIDTH_RANGE_M, MAX_ROAD_LENGTH_M,
                                              MIN_ROAD_RADIUS_M, PAPER_ROAD_NAME, Road,
                                              RoadError, radius_text, length_text)
# the geometry's names that callers import from here
from drifteval.scenario.road_geometry import (PAPER_KNOTS, CUSTOM_ROAD_NAME,  # noqa: F401
                                              MIN_RADIUS_M, NAME_PATTERN, ROAD_HASH_HEX,
                                              TABLE_STEP_M, Arc, RoadOutline, RoadTable,
                                              kappa_at)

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

# The words of a road given as data: segment kinds, turns, the columns of a knots file.
SEGMENT_KINDS = ("straight", "clothoid", "arc")
TURNS = ("left", "right")
KNOTS_CSV_COLUMNS = ("s_m", "kappa_per_m")
# Largest knots file: about 25 000 knots of 40 characters (a knot every 8 m of the longest road,
# MAX_ROAD_LENGTH_M). A spec check reads the file whole, and its knots travel in every run's
# scenario (its run id's hash, its row's metadata, its trace's), so 1 MiB of knots is 1 MiB in
# each run file.
MAX_KNOTS_FILE_BYTES = 1 << 20


def paper_road() -> Road:
    """The paper's NY-DOT-based road: R_min = 198 m, clothoid transitions, 1000 m long."""
    return Road(knots_s=PAPER_S, knots_kappa=PAPER_KAPPA)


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
    prev = prev_k = None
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
        if s > MAX_ROAD_LENGTH_M:
            raise RoadError(f"knots[{i}].s_m", f"{length_text(s)}, got s = {s:g}")
        _check_radius(f"knots[{i}].kappa_per_m", k, r_car)
        if prev is not None:
            _check_rate(f"knots[{i}].s_m", prev, prev_k, s, k)
        prev, prev_k = s, k
    return Road(knots_s=tuple(float(r[0]) for r in rows),
                knots_kappa=tuple(float(r[1]) for r in rows),
                lane_width_m=_layout("lane_width_m", lane_width_m),
                n_lanes_each_way=n_lanes_each_way, name=name)


def read_knots_csv(path: str | Path) -> tuple[tuple[float, float], ...]:
    """The knots of a CSV file with a header and the columns ``s_m,kappa_per_m`` (any others are
    ignored), one knot a line: ``((s_m, kappa_per_m), ...)`` for :func:`road_from_knots`.
    Raises :class:`RoadError`: ``key`` ``path`` (no such file, not a regular file, more than
    :data:`MAX_KNOTS_FILE_BYTES`), ``header`` (a column missing), ``line N.s_m`` /
    ``line N.kappa_per_m`` (not a number, not finite, ``s`` not increasing strictly or beyond
    :data:`MAX_ROAD_LENGTH_M`) or ``knots`` (fewer than 2)."""
    path = Path(path)
    text = _read_knots_file(path)
    try:
        return _knots_of_csv(text, path)
    except csv.Error as err:  # a field past the csv module's limit (128 KiB), a NUL byte...
        raise RoadError("path", f"road knots file {str(path)!r} does not read as CSV: "
                        f"{err}") from None


def _knots_of_csv(text: str, path: Path) -> tuple[tuple[float, float], ...]:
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
        if values[0] > MAX_ROAD_LENGTH_M:
            raise RoadError(f"line {line}.s_m", f"{str(path)!r}: {length_text(values[0])}, got "
                            f"s = {values[0]:g}")
        knots.append((values[0], values[1]))
    if len(knots) < 2:
        raise RoadError("knots", f"road knots file {str(path)!r} has {len(knots)} knot(s); a road "
                        f"needs at least 2")
    return tuple(knots)


def _read_knots_file(path: Path) -> str:
    """The text of a knots file: a regular file of at most :data:`MAX_KNOTS_FILE_BYTES`.
    Opened without blocking and checked on the open file, so a device (``/dev/zero``), a FIFO
    or a file swapped in after a check is refused, never read without end."""
    shown = repr(str(path))
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise RoadError("path", f"no road knots file {shown}") from None
    except OSError as err:
        raise RoadError("path", f"cannot read road knots file {shown}: "
                        f"{err.strerror or err}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a folder" if stat.S_ISDIR(mode) else "a device" if stat.S_ISCHR(mode)
                    or stat.S_ISBLK(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a socket"
                    if stat.S_ISSOCK(mode) else "not a file")
            raise RoadError("path", f"road knots file {shown} is {kind}, not a regular file "
                            f"(a CSV of s_m,kappa_per_m)")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(MAX_KNOTS_FILE_BYTES + 1)
    except OSError as err:
        raise RoadError("path", f"cannot read road knots file {shown}: "
                        f"{err.strerror or err}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_KNOTS_FILE_BYTES:
        raise RoadError("path", f"road knots file {shown} is larger than "
                        f"{MAX_KNOTS_FILE_BYTES} bytes (1 MiB), the most a knots file may hold")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise RoadError("path", f"cannot read road knots file {shown}: {err}") from None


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
        if s + length > MAX_ROAD_LENGTH_M:
            raise RoadError(f"{at}.length_m", f"{length_text(s + length)}, got {length:g} m for "
                            f"this segment")
        _check_rate(f"{at}.length_m", s, kappa, s + length, target)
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
        raise RoadError(key, radius_text(kappa, r_car))


def _check_rate(key: str, s0: float, kappa0: float, s1: float, kappa1: float) -> None:
    """The knot at ``s1`` lies beyond the one at ``s0`` in float64, and the curvature's rate
    between them is a float: knots closer than about 1e-300 m would overflow it, and every run
    on the road would start from NaN."""
    try:
        rate = (kappa1 - kappa0) / (s1 - s0)
    except (ZeroDivisionError, OverflowError):
        rate = math.inf
    if not math.isfinite(rate):
        raise RoadError(key, f"the next knot is {s1 - s0:g} m after s = {s0:g} m, too close for "
                        f"the curvature to change by {kappa1 - kappa0:g} 1/m (its rate overflows "
                        f"a float, or the step vanishes beside s): put the knots further apart")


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
            raise RoadError("knots_file", str(err).removeprefix("path: ")) from None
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
