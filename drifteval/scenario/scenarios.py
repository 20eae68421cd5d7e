"""Scenarios as plain data: road, friction map, reference speed, run length, start state.

- **S1** (paper Sec. IV-A, V-A): too fast for the road, ``V_ref = 32 m/s`` on snow
  (``mu = 0.4`` everywhere); the sharpest curve allows about ``sqrt(mu g R_min) = 28 m/s``.
- **S2** (paper Sec. V-B, VI): ``V_ref = 25 m/s`` (55 mph) on snow with ice (``mu = 0.1``) on the
  front axle at ``s = 147 m``, the rear axle at 415 m and both axles at 600 m, 10 m each
  (:func:`drifteval.scenario.friction.paper_s2_patches`).
- **S3** (paper Sec. V-C, VII): ``V_ref = 25 m/s`` on snow, no ice for the ego; an oncoming car
  (:class:`OtherVehicle`) drives toward it in the left lane (``e = +1.85 m``, heading ``theta``
  near ``pi``, ``s`` decreasing) at 25 m/s, meets an ice patch on both axles where the two cars
  approach each other on the left-hand curve (ego frame; a right-hand curve for the other car,
  so it slides to ITS left, into the ego lane), panic-brakes after a reaction delay and steers
  back toward its lane. The ice lies in the oncoming lane only, so it is a friction map of the
  other car alone (:meth:`OtherVehicle.friction`); the ego drives on snow.

The road is data (:mod:`drifteval.scenario.road`: the paper's, a preset such as ``"mountain"``,
knots or segments); the ego drives in lane ``ego_lane`` (1 = the rightmost), whose centre is
``e_ref_m`` unless given, and the oncoming car's lane centre ``other.lane_e_m`` is the leftmost
lane's unless given, both from the road's lane width (the paper's road: -1.85 and +1.85 m). Any
kind may have an oncoming car (``other``); S3 always has one.

A run starts centred in its lane (``e = e_ref_m``) at ``s = s0_m``, heading along the road,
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

from drifteval.scenario.friction import (
    ICE_MU,
    SNOW_MU,
    FrictionMap,
    IcePatch,
    paper_s2_patches,
    validate_on_road,
)
from drifteval.scenario.loop import LoopConfig, LoopError
from drifteval.scenario.road import Road, RoadError, min_turn_radius_m, paper_road, road_preset
from drifteval.vehicle.params import LC500, VehicleParams

KINDS = ("s1", "s2", "s3")


class ScenarioError(ValueError):
    """A bad scenario value; ``field`` names it (``"other.ice_s_m"`` for the oncoming car's),
    so callers never parse the message."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)
DEFAULT_V_REF_MPS = {"s1": 32.0, "s2": 25.0, "s3": 25.0}  # paper Sec. V-A, V-B, V-C
# S3's ego run: start at 200 m (end of the right-hand curve), so that the other car starts at
# 570 m, 70 m before the latest ice a campaign sweeps; the encounter comes 7.4 s into the run;
# stop 195 m after it (the ego has recovered its lane by then; paper Fig. "fig_avoidado_svse").
S3_EGO_S0_M = 200.0
S3_DISTANCE_M = 380.0


@dataclass(frozen=True)
class OtherVehicle:
    """The oncoming car of S3: where it drives, where it meets the ice, how its driver reacts.

    It is the same car as the ego (same plant parameters). Its start is derived so that the two
    cars would pass each other at ``encounter_s_m`` if both kept their initial speeds
    (:meth:`Scenario.other_start_s_m`). Its front axle reaches the ice at ``ice_s_m`` (it drives
    toward decreasing ``s``): the patch covers ``[ice_s_m - ice_length_m, ice_s_m)`` on both
    axles. The driver model is :mod:`drifteval.sim.other_vehicle`.
    """

    v0_mps: float = 25.0  # paper Sec. V-C; also its cruise-control set speed
    # Where the two cars would meet at constant speeds: on the ego's left-hand arc (385-455 m),
    # "as the vehicles are approaching each other on a curved section of the road" (Sec. V-C).
    encounter_s_m: float = 385.0
    # centre of its own lane; None = the road's leftmost lane (the paper's road: 1.85 m, the
    # ego's left lane), set by the Scenario
    lane_e_m: float | None = None
    # Ice (estimates; the paper gives neither place nor length): its front axle reaches it at
    # 500 m, at the start of its right-hand curve (the ego's clothoid 455-520 m), 4.6 s before
    # the nominal encounter; 30 m, so both axles slide for about 1 s. On snow the car has
    # barely more lateral grip than the curve needs at 25 m/s, so it keeps drifting out after
    # the patch while braking; about 3 s later it is in the middle of the ego lane and turning
    # back toward its own lane as the ego arrives (checked in tests/test_s3.py).
    ice_s_m: float = 500.0
    ice_length_m: float = 30.0
    ice_mu: float = 0.1  # paper Sec. IV-C
    # Driver (estimates; the paper describes the reaction qualitatively): reaction time from
    # both axles on the ice to the panic response (0.2-0.3 s, a typical human reaction); panic
    # brake torque as a fraction of the brake limits (no ABS; 0.15 decelerates at about 0.3 g on snow without
    # locking, about 0.4 locks the wheels and the car slides straight off the road); steering
    # back toward its lane centre, rad per m of lateral offset.
    reaction_delay_s: float = 0.25
    brake_level: float = 0.15
    steer_gain_radpm: float = 0.3

    def __post_init__(self) -> None:
        _positive("other v0_mps", self.v0_mps, MAX_V_REF_MPS, "m/s")
        _positive("other ice_length_m", self.ice_length_m, None, "m")
        _positive("other ice_mu", self.ice_mu, 1.5, "")
        for name in ("encounter_s_m", "lane_e_m", "ice_s_m"):
            value = getattr(self, name)
            if name == "lane_e_m" and value is None:
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ScenarioError(
                    f"other.{name}", f"scenario other {name} must be a finite number, got {value!r}"
                )
        if not (math.isfinite(self.reaction_delay_s) and 0.0 <= self.reaction_delay_s <= 5.0):
            raise ScenarioError(
                "other.reaction_delay_s",
                f"scenario other reaction_delay_s must be in [0, 5] s, "
                f"got {self.reaction_delay_s!r}"
            )
        if not (math.isfinite(self.brake_level) and 0.0 <= self.brake_level <= 1.0):
            raise ScenarioError(
                "other.brake_level",
                f"scenario other brake_level must be in [0, 1] (fraction of the brake limits), "
                f"got {self.brake_level!r}"
            )
        if not (math.isfinite(self.steer_gain_radpm) and 0.0 <= self.steer_gain_radpm <= 10.0):
            raise ScenarioError(
                "other.steer_gain_radpm",
                f"scenario other steer_gain_radpm must be in [0, 10] rad/m, "
                f"got {self.steer_gain_radpm!r}"
            )
        for f in dataclasses.fields(self):
            if getattr(self, f.name) is not None:
                object.__setattr__(self, f.name, float(getattr(self, f.name)))

    @property
    def ice_patch(self) -> IcePatch:
        return IcePatch("both", self.ice_s_m - self.ice_length_m, self.ice_length_m, self.ice_mu)

    def friction(self, base_mu: float = SNOW_MU) -> FrictionMap:
        """The friction the other car drives on: the snow baseline and its ice patch."""
        return FrictionMap(base_mu=base_mu, patches=(self.ice_patch,))

    def replace(self, **changes: Any) -> OtherVehicle:
        return dataclasses.replace(self, **changes)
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
    # centre of the ego's lane; None = the centre of lane ego_lane (the paper's road: -1.85 m)
    e_ref_m: float | None = None
    s0_m: float = 0.0
    v0_mps: float | None = None  # initial speed; None = v_ref_mps
    # Simulated-time limit (a car that stops on the road never reaches distance_m);
    # None = max(60 s, 4 distance_m / v_ref_mps).
    max_time_s: float | None = None
    other: OtherVehicle | None = None  # the oncoming car (S3); None = alone on the road
    # The car (tyres included): the plant, the controller's model and every analysis read it
    # from here. The oncoming car of S3 is the same car.
    vehicle: VehicleParams = LC500
    # The control loop's latency, jitter and sensor noise (drifteval.scenario.loop); None = the
    # paper's ideal loop (perfect sensing, a command acts at once).
    loop: LoopConfig | None = None
    # The ego's lane, counted from the right edge: 1 = the rightmost (the paper's), up to
    # road.n_lanes (2 n_lanes_each_way; the lanes beyond n_lanes_each_way are the oncoming ones).
    ego_lane: int = 1
    # The car the controller is built with (drifteval.vehicle.belief): its factory, init and
    # device policy see it as ``vehicle`` (:meth:`controller_view`); the plant, the metrics and
    # the trace use ``vehicle``. None: the controller knows the true car.
    belief: VehicleParams | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.vehicle, VehicleParams):
            raise ScenarioError("vehicle", f"scenario vehicle must be a VehicleParams, got {self.vehicle!r}")
        self.vehicle.validate()
        if self.belief is not None:
            if not isinstance(self.belief, VehicleParams):
                raise ScenarioError("belief", f"scenario belief must be a VehicleParams or None, "
                                    f"got {self.belief!r}")
            self.belief.validate()
        self._validate()
        if self.loop is not None:
            if isinstance(self.loop, dict):
                try:
                    object.__setattr__(self, "loop", LoopConfig.from_dict(self.loop))
                except LoopError as err:
                    raise ScenarioError(err.field, str(err)) from None
            if not isinstance(self.loop, LoopConfig):
                raise ScenarioError("loop", f"scenario loop must be a LoopConfig, got {self.loop!r}")
            if self.loop.max_delay_s >= self.time_limit_s:
                raise ScenarioError("loop.latency_s", f"scenario loop delay {self.loop.max_delay_s:g} s "
                                    f"must be shorter than the run ({self.time_limit_s:g} s)")
        if self.kind == "s3" and self.other is None:
            raise ScenarioError("other", "scenario s3 needs an other vehicle (other=OtherVehicle(...))")
        if self.other is not None:
            if not isinstance(self.other, OtherVehicle):
                raise ScenarioError("other", f"scenario other must be an OtherVehicle, got {self.other!r}")
            try:
                validate_on_road((self.other.ice_patch,), self.road)
            except ValueError as err:
                raise ScenarioError("other.ice_s_m", f"scenario other car's ice: {err}") from None
            s_other = self.other_start_s_m
            if not self.s0_m < s_other <= self.road.length_m:
                raise ScenarioError(
                    "other.encounter_s_m",
                    f"scenario other vehicle would start at s = {s_other:g} m, beyond the road "
                    f"(ego at {self.s0_m:g} m, road length {self.road.length_m:g} m); move "
                    f"encounter_s_m or s0_m"
                )
            if s_other - self.other.ice_s_m < 5.0:
                raise ScenarioError(
                    "other.ice_s_m",
                    f"scenario other vehicle would start at s = {s_other:g} m, at or past its ice "
                    f"(reached at ice_s_m = {self.other.ice_s_m:g} m; it drives toward "
                    f"decreasing s); move ice_s_m below {s_other - 5.0:g} m or start it earlier"
                )
            lo, hi = self.road.right_edge_m, self.road.left_edge_m
            if not lo < self.other.lane_e_m < hi:
                raise ScenarioError(
                    "other.lane_e_m",
                    f"scenario other lane_e_m must lie between the road edges ({lo:g}, {hi:g}) m, "
                    f"got {self.other.lane_e_m!r}"
                )

    @property
    def other_start_s_m(self) -> float:
        """Start ``s`` of the other car: both cars at their initial speeds would pass each other
        at ``other.encounter_s_m``."""
        if self.other is None:
            raise ValueError("scenario has no other vehicle")
        t_meet = (self.other.encounter_s_m - self.s0_m) / self.initial_speed_mps
        return self.other.encounter_s_m + self.other.v0_mps * t_meet

    def _validate(self) -> None:
        if self.kind not in KINDS:
            raise ScenarioError("kind", f"scenario kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not isinstance(self.friction, FrictionMap):
            raise ScenarioError("friction", f"scenario friction must be a FrictionMap, got {self.friction!r}")
        if not isinstance(self.road, Road):
            raise ScenarioError("road", f"scenario road must be a Road, got {self.road!r}")
        lanes = self.road.n_lanes
        if isinstance(self.ego_lane, bool) or not isinstance(self.ego_lane, int) \
                or not 1 <= self.ego_lane <= lanes:
            raise ScenarioError("ego_lane", f"scenario ego_lane must be a whole number in [1, "
                                f"{lanes}] (1 = the rightmost lane), got {self.ego_lane!r}")
        if self.e_ref_m is None:
            object.__setattr__(self, "e_ref_m", self.road.lane_centre_m(self.ego_lane))
        other = self.other
        if isinstance(other, OtherVehicle) and other.lane_e_m is None:
            object.__setattr__(self, "other", other.replace(lane_e_m=self.road.oncoming_lane_m))
        r_car = min_turn_radius_m(self.vehicle)
        if self.road.min_radius_m < r_car:
            raise ScenarioError("road", f"scenario road's smallest radius "
                                f"{self.road.min_radius_m:.4g} m is below the car's turning "
                                f"radius {r_car:.4g} m (wheelbase / tan(delta_max))")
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
            raise ScenarioError(
                "control_period_s",
                f"scenario control_period_s must be a whole number of {PLANT_DT_S * 1e3:g} ms "
                f"plant steps, got {self.control_period_s!r}"
            )
        if not (math.isfinite(self.s0_m) and self.s0_m >= 0.0):
            raise ScenarioError("s0_m", f"scenario s0_m must be >= 0 m, got {self.s0_m!r}")
        if self.s0_m + self.distance_m > self.road.length_m:
            raise ScenarioError(
                "distance_m",
                f"scenario s0_m + distance_m must be <= the road length {self.road.length_m:g} m, "
                f"got {self.s0_m:g} + {self.distance_m:g}"
            )
        lo, hi = self.road.right_edge_m, self.road.left_edge_m
        if not (math.isfinite(self.e_ref_m) and lo < self.e_ref_m < hi):
            raise ScenarioError(
                "e_ref_m",
                f"scenario e_ref_m must lie between the road edges ({lo:g}, {hi:g}) m, "
                f"got {self.e_ref_m!r}"
            )
        try:
            self.friction.validate_on_road(self.road, e_ref_m=self.e_ref_m)
        except ValueError as err:
            raise ScenarioError("friction", str(err)) from None
        self._validate_start()
        for name in ("v_ref_mps", "distance_m", "abort_lat_err_m", "control_period_s",
                     "e_ref_m", "s0_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("v0_mps", "max_time_s"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))

    def _validate_start(self) -> None:
        """Refuse a run that would end at its start: its lane beyond the abort distance, a run
        shorter than one control period, or an oncoming car that starts inside the ego car.
        (The closed loop marks any other run that ends before its first period ``void``.)"""
        if abs(self.e_ref_m) >= self.abort_lat_err_m:
            raise ScenarioError(
                "abort_lat_err_m",
                f"scenario abort_lat_err_m {self.abort_lat_err_m:g} m must exceed the ego lane's "
                f"offset |e_ref_m| = {abs(self.e_ref_m):g} m from the road's reference line "
                "(a run aborts when |e| passes it, so every run would abort at its start): "
                "raise it or choose a lane nearer the reference line"
            )
        travel = self.initial_speed_mps * self.control_period_s
        if self.distance_m < travel:
            raise ScenarioError(
                "distance_m",
                f"scenario distance_m must cover at least one control period at the initial "
                f"speed ({travel:g} m), got {self.distance_m:g}"
            )
        if self.max_time_s is not None and self.max_time_s < self.control_period_s:
            raise ScenarioError(
                "max_time_s",
                f"scenario max_time_s must be at least one control period "
                f"({self.control_period_s:g} s), got {self.max_time_s:g}"
            )
        other = self.other
        if other is None:
            return
        gap_s = abs(self.other_start_s_m - self.s0_m)
        gap_e = abs(other.lane_e_m - self.e_ref_m)
        car = self.vehicle
        if gap_s < car.body_length_m and gap_e < car.body_width_m:
            raise ScenarioError(
                "other.encounter_s_m",
                f"scenario other car would start inside the ego car (at s = "
                f"{self.other_start_s_m:g} m, e = {other.lane_e_m:g} m; the ego at s = "
                f"{self.s0_m:g} m, e = {self.e_ref_m:g} m): its encounter_s_m "
                f"{other.encounter_s_m:g} m must lie ahead of the ego's start"
            )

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

    def controller_view(self) -> Scenario:
        """The scenario as its controller is given it: the believed car as ``vehicle`` (itself
        when the controller knows the true car)."""
        if self.belief is None:
            return self
        return dataclasses.replace(self, vehicle=self.belief, belief=None)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with ``changes``. A new road or lane moves ``e_ref_m`` and the oncoming car's
        ``lane_e_m`` with it where they were the old lane centres (unless ``changes`` sets
        them)."""
        if "road" in changes or "ego_lane" in changes:
            if "e_ref_m" not in changes and self.e_ref_m == self.road.lane_centre_m(self.ego_lane):
                changes["e_ref_m"] = None
            other = changes.get("other", self.other)
            if ("other" not in changes and other is not None
                    and other.lane_e_m == self.road.oncoming_lane_m):
                changes["other"] = other.replace(lane_e_m=None)
        return dataclasses.replace(self, **changes)

    # -- serialisation -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (floats, strings, lists; patches as dicts)."""
        return {
            "kind": self.kind,
            "v_ref_mps": self.v_ref_mps,
            "friction": {
                "base_mu": self.friction.base_mu,
                "patches": [p.to_dict() for p in self.friction.patches],
            },
            "road": self.road.to_dict(),
            "distance_m": self.distance_m,
            "abort_lat_err_m": self.abort_lat_err_m,
            "control_period_s": self.control_period_s,
            "e_ref_m": self.e_ref_m,
            "s0_m": self.s0_m,
            "v0_mps": self.v0_mps,
            "max_time_s": self.max_time_s,
            "other": None if self.other is None else dataclasses.asdict(self.other),
            "vehicle": self.vehicle.to_dict(),
            **({} if self.loop is None else {"loop": self.loop.to_dict()}),
            **({} if self.ego_lane == 1 else {"ego_lane": self.ego_lane}),
            **({} if self.belief is None else {"belief": self.belief.to_dict()}),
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
            try:
                data["road"] = Road(**road)
            except RoadError as err:
                raise ScenarioError(f"road.{err.key}", str(err)) from None
            except TypeError as err:
                raise ScenarioError("road", f"scenario road: {err}") from None
        other = data.get("other")
        if isinstance(other, dict):
            data["other"] = OtherVehicle(**other)
        vehicle = data.get("vehicle")  # traces written before the car was data: LC500
        if isinstance(vehicle, dict):
            data["vehicle"] = VehicleParams.from_dict(vehicle)
        if isinstance(data.get("belief"), dict):
            data["belief"] = VehicleParams.from_dict(data["belief"])
        return cls(**data)


def make_scenario(
    kind: str,
    v_ref_mps: float | None = None,
    patches: tuple[IcePatch, ...] | None = None,
    **overrides: Any,
) -> Scenario:
    """Scenario ``kind`` ("s1", "s2" or "s3") with the paper's defaults.

    ``v_ref_mps``: None = the paper's speed (S1 32 m/s, S2 and S3 25 m/s). ``patches``: None =
    the paper's (S1, S3: none for the ego; S2: :func:`paper_s2_patches`); a tuple replaces them
    (``()``: no ice). ``overrides``: any other :class:`Scenario` field, and ``base_mu`` for the
    snow friction. ``road`` may also name a preset (``"paper"``, ``"mountain"``:
    :data:`drifteval.scenario.road.ROAD_PRESETS`); ``e_ref_m`` and the oncoming car's ``lane_e_m``
    follow its lanes unless given. ``other``: an oncoming car in any kind, an
    :class:`OtherVehicle` or a dict of its fields to change (e.g. ``other={"ice_s_m": 470.0}``;
    ``{"ice_mu": 0.4}`` on snow: traffic without ice). S3 defaults: ``other = OtherVehicle()``,
    ``s0_m = S3_EGO_S0_M``, ``distance_m = S3_DISTANCE_M``.
    """
    if kind not in KINDS:
        raise ScenarioError("kind", f"scenario kind must be one of {', '.join(KINDS)}, got {kind!r}")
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
    road = overrides.get("road")
    if isinstance(road, str):
        try:
            overrides["road"] = road_preset(road)
        except RoadError as err:
            raise ScenarioError("road", str(err)) from None
    other = overrides.get("other")
    if isinstance(other, dict) or (other is None and kind == "s3"):
        try:
            overrides["other"] = OtherVehicle(**(other or {}))
        except TypeError:
            allowed_other = ", ".join(f.name for f in dataclasses.fields(OtherVehicle))
            raise ValueError(
                f"unknown other-vehicle option(s) in {sorted(other)}; allowed: {allowed_other}"
            ) from None
    if kind == "s3":
        overrides.setdefault("s0_m", S3_EGO_S0_M)
        overrides.setdefault("distance_m", S3_DISTANCE_M)
    return Scenario(kind=kind, v_ref_mps=v, **overrides)


def _positive(name: str, value: Any, upper: float | None, unit: str) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and value > 0.0 and (upper is None or value <= upper)
    if not ok:
        bound = f"> 0 {unit}" if upper is None else f"in (0, {upper:g}] {unit}"
        raise ScenarioError(name.replace("other ", "other."), f"scenario {name} must be {bound}, got {value!r}")
