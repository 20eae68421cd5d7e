"""Scenarios as plain data: road, friction map, reference speed, run length, start state.

- **S1** (paper Sec. IV-A, V-A): too fast for the road, ``V_ref = 32 m/s`` on snow
  (``mu = 0.4`` everywhere); the sharpest curve allows about ``sqrt(mu g R_min) = 28 m/s``.
- **S2** (paper Sec. V-B, VI): ``V_ref = 25 m/s`` (55 mph) on snow with ice (``mu = 0.1``) on the
  front axle at ``s = 147 m``, the rear axle at 415 m and both axles at 600 m, 10 m each
  (:func:`drifteval.scenario.friction.paper_s2_patches`).

A run starts centred in the right lane (``e = e_ref_m``) at ``s = s0_m``, heading along the road,
at ``v0_mps`` (``None``: at ``V_ref``) with the wheels rolling, and ends when ``s`` has advanced
``distance_m`` (paper: 800 m) or ``|e| > abort_lat_err_m`` (paper: 20 m).

A :class:`Scenario` is a frozen value: a campaign varies it with ``dataclasses.replace`` or
``make_scenario(..., patches=...)``, and ``to_dict()`` / ``from_dict()`` round-trip it through
JSON (the ice patches included). Validation happens once, in ``__post_init__``, with a
``ValueError`` that names the field and the allowed values.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from drifteval.scenario.friction import ICE_MU, SNOW_MU, FrictionMap, IcePatch, paper_s2_patches
from drifteval.scenario.road import Road, paper_road

KINDS = ("s1", "s2")
DEFAULT_V_REF_MPS = {"s1": 32.0, "s2": 25.0}  # paper Sec. V-A, V-B
MAX_V_REF_MPS = 60.0  # typo guard (e.g. 90 for km/h); the car's wheels top out near 37 m/s
PLANT_DT_S = 0.001  # the control period must be a whole number of plant steps


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment, as data. Lengths in m, speeds in m/s, times in s."""

    kind: str
    v_ref_mps: float
    friction: FrictionMap
    road: Road = field(default_factory=paper_road)
    distance_m: float = 800.0  # paper Sec. VI-B
    abort_lat_err_m: float = 20.0  # paper Sec. VI-B: |e| > 20 m ends a run
    control_period_s: float = 0.02
    e_ref_m: float = -1.85  # centre of the right lane (design.md conventions)
    s0_m: float = 0.0
    v0_mps: float | None = None  # initial speed; None = v_ref_mps
    # Simulated-time limit (a car that stops on the road never reaches distance_m);
    # None = max(60 s, 4 distance_m / v_ref_mps).
    max_time_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"scenario kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not isinstance(self.friction, FrictionMap):
            raise ValueError(f"scenario friction must be a FrictionMap, got {self.friction!r}")
        if not isinstance(self.road, Road):
            raise ValueError(f"scenario road must be a Road, got {self.road!r}")
        _positive("v_ref_mps", self.v_ref_mps, MAX_V_REF_MPS, "m/s")
        if self.v0_mps is not None:
            _positive("v0_mps", self.v0_mps, MAX_V_REF_MPS, "m/s")
        if self.max_time_s is not None:
            _positive("max_time_s", self.max_time_s, None, "s")
        _positive("distance_m", self.distance_m, None, "m")
        _positive("abort_lat_err_m", self.abort_lat_err_m, None, "m")
        _positive("control_period_s", self.control_period_s, 1.0, "s")
        steps = self.control_period_s / PLANT_DT_S
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(
                f"scenario control_period_s must be a whole number of {PLANT_DT_S * 1e3:g} ms "
                f"plant steps, got {self.control_period_s!r}"
            )
        if not (math.isfinite(self.s0_m) and self.s0_m >= 0.0):
            raise ValueError(f"scenario s0_m must be >= 0 m, got {self.s0_m!r}")
        if self.s0_m + self.distance_m > self.road.length_m:
            raise ValueError(
                f"scenario s0_m + distance_m must be <= the road length {self.road.length_m:g} m, "
                f"got {self.s0_m:g} + {self.distance_m:g}"
            )
        lo, hi = self.road.right_edge_m, self.road.left_edge_m
        if not (math.isfinite(self.e_ref_m) and lo < self.e_ref_m < hi):
            raise ValueError(
                f"scenario e_ref_m must lie between the road edges ({lo:g}, {hi:g}) m, "
                f"got {self.e_ref_m!r}"
            )
        self.friction.validate_on_road(self.road)
        for name in ("v_ref_mps", "distance_m", "abort_lat_err_m", "control_period_s",
                     "e_ref_m", "s0_m"):  # fmt: skip
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("v0_mps", "max_time_s"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))

    # -- derived -------------------------------------------------------------------------------

    @property
    def patches(self) -> tuple[IcePatch, ...]:
        return self.friction.patches

    @property
    def initial_speed_mps(self) -> float:
        return self.v_ref_mps if self.v0_mps is None else self.v0_mps

    @property
    def time_limit_s(self) -> float:
        if self.max_time_s is not None:
            return self.max_time_s
        return max(60.0, 4.0 * self.distance_m / self.v_ref_mps)

    @property
    def s_end_m(self) -> float:
        return self.s0_m + self.distance_m

    @property
    def lane_half_width_m(self) -> float:
        return 0.5 * self.road.lane_width_m

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    # -- serialisation -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (floats, strings, lists; patches as dicts)."""
        return {
            "kind": self.kind,
            "v_ref_mps": self.v_ref_mps,
            "friction": {
                "base_mu": self.friction.base_mu,
                "patches": [dataclasses.asdict(p) for p in self.friction.patches],
            },
            "road": {
                "knots_s": list(self.road.knots_s),
                "knots_kappa": list(self.road.knots_kappa),
                "lane_width_m": self.road.lane_width_m,
                "n_lanes_each_way": self.road.n_lanes_each_way,
            },
            "distance_m": self.distance_m,
            "abort_lat_err_m": self.abort_lat_err_m,
            "control_period_s": self.control_period_s,
            "e_ref_m": self.e_ref_m,
            "s0_m": self.s0_m,
            "v0_mps": self.v0_mps,
            "max_time_s": self.max_time_s,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        """Inverse of :meth:`to_dict` (validates like the constructor)."""
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown scenario field(s) {', '.join(unknown)}; "
                f"allowed: {', '.join(sorted(known))}"
            )
        fric = data.get("friction", {})
        if isinstance(fric, dict):
            data["friction"] = FrictionMap(
                base_mu=fric.get("base_mu", SNOW_MU),
                patches=tuple(IcePatch(**p) for p in fric.get("patches", ())),
            )
        road = data.get("road")
        if isinstance(road, dict):
            data["road"] = Road(**road)
        return cls(**data)


def make_scenario(
    kind: str,
    v_ref_mps: float | None = None,
    patches: tuple[IcePatch, ...] | None = None,
    **overrides: Any,
) -> Scenario:
    """Scenario ``kind`` ("s1" or "s2") with the paper's defaults.

    ``v_ref_mps``: None = the paper's speed (S1 32 m/s, S2 25 m/s). ``patches``: None = the
    paper's (S1: none; S2: :func:`paper_s2_patches`); a tuple replaces them (``()``: no ice).
    ``overrides``: any other :class:`Scenario` field, and ``base_mu`` for the snow friction.
    """
    if kind not in KINDS:
        raise ValueError(f"scenario kind must be one of {', '.join(KINDS)}, got {kind!r}")
    allowed = {f.name for f in dataclasses.fields(Scenario)} - {"kind", "v_ref_mps"} | {"base_mu"}
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise ValueError(
            f"unknown scenario option(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(sorted(allowed))}"
        )
    base_mu = overrides.pop("base_mu", SNOW_MU)
    if "friction" in overrides and patches is not None:
        raise ValueError("give either patches or friction, not both")
    if "friction" not in overrides:
        if patches is None:
            patches = paper_s2_patches(mu=ICE_MU) if kind == "s2" else ()
        overrides["friction"] = FrictionMap(base_mu=base_mu, patches=tuple(patches))
    v = DEFAULT_V_REF_MPS[kind] if v_ref_mps is None else v_ref_mps
    return Scenario(kind=kind, v_ref_mps=v, **overrides)


def _positive(name: str, value: Any, upper: float | None, unit: str) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and value > 0.0 and (upper is None or value <= upper)
    if not ok:
        bound = f"> 0 {unit}" if upper is None else f"in (0, {upper:g}] {unit}"
        raise ValueError(f"scenario {name} must be {bound}, got {value!r}")
