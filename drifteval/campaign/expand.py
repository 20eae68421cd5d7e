"""Campaign -> runs: one :class:`RunSpec` per (set, grid point, speed, arm), each with a stable id.

- Set ``i`` is drawn from ``numpy.random.default_rng`` streams keyed by the campaign seed, ``i``
  and the quantity alone: patch ``j`` field ``f`` (0 start, 1 length, 2 mu) from
  ``[seed, i, j, f]``; the oncoming car's k-th field (S3) from ``[seed, i, 100 + k]``; a car
  field from ``[seed, i, 200, crc32(name)]``; the snow friction ``base_mu`` from
  ``[seed, i, 300]``; a [loop] value ``name`` from ``[seed, i, 400, crc32(name)]`` and the loop's
  noise and jitter seed from ``SeedSequence([seed, i, 401])``. So every arm and speed meets the
  same friction, the same car and the same sensor noise in set i
  (the paper's paired comparison), whatever the number of sets, the run order, the worker count
  or a resume; adding a patch or a car field, or turning a constant into a distribution, leaves
  the other draws alone.
- ``run_id`` is the first 16 hex digits of the SHA-256 of the canonical JSON
  (:mod:`drifteval.campaign.hashing`) of the run's configuration: the full scenario (road,
  friction with the drawn patches, run length, the car, ...), the controller reference with its
  options, the set index and the campaign seed. Neither the campaign's nor the arm's name is in
  it (renaming re-simulates nothing). A car equal to the LC500 default is left out of the hash,
  so the runs of specs written before the car was data keep their ids.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from drifteval.campaign.expand_beliefs import ArmBeliefs, belief_label
from drifteval.campaign.given_sets import (PointScope, apply_design, design_point, option_kinds,
                                          point_scope, sample_json, set_loop_seed)
# their old path: imported from here by callers of this module
from drifteval.campaign.given_sets import LOOP_SEED as LOOP_SEED, design as design
from drifteval.campaign.hashing import RUN_ID_HEX, canonical_hash, canonical_json
from drifteval.campaign.run_json import FrictionFormat, ScenarioTemplate
from drifteval.campaign.seeding import first_randoms, first_randoms_hold
from drifteval.campaign.spec import Campaign, Constant, Uniform, loop_jitter
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.loop import LoopConfig, round_latency
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.vehicle.params import LC500, preset

_DEFAULT_CAR = LC500.to_dict()


@dataclass(frozen=True)
class RunSpec:
    """Everything one worker needs for one run: small, picklable, JSON-able.

    ``scenario_json`` and ``controller_options_json`` are canonical JSON (so the dataclass stays
    hashable); use :attr:`scenario` and :attr:`controller_options` to read them.
    """

    run_id: str
    campaign: str
    seed: int
    ice_set: int
    controller: str
    v_ref_mps: float
    scenario_json: str
    controller_options_json: str = "{}"
    trace_every: int = 5
    arm: str = ""  # the arm's name ("" in runs stored before arms: the controller)
    vehicle_preset: str = "lc500"
    vehicle_fields: tuple[str, ...] = ()  # car fields the campaign sets (row columns)
    belief_fields: tuple[str, ...] = ()  # car fields some arm believes otherwise (row columns)
    design_json: str = ""  # the set's given values, {parameter: value}; "" if none
    grid_point: str = ""  # its point on the [loop] grid axes (grid_label)
    # an estimate's draw: {"sample_stage", "sample_log_p", "sample_log_q"} as JSON; "" if none
    sample_json: str = ""
    spin_limit_deg: float = 90.0  # [failure] spin_limit_deg: the row's margin_spun_deg

    @property
    def scenario(self) -> Scenario:
        return Scenario.from_dict(json.loads(self.scenario_json))

    @property
    def controller_options(self) -> dict[str, Any]:
        return json.loads(self.controller_options_json)

    @property
    def patches(self) -> list[dict[str, Any]]:
        return json.loads(self.scenario_json)["friction"]["patches"]

    @property
    def kind(self) -> str:
        return json.loads(self.scenario_json)["kind"]

    @property
    def arm_name(self) -> str:
        return self.arm or self.controller

    def config(self) -> dict[str, Any]:
        """What ``run_id`` hashes."""
        return run_config(json.loads(self.scenario_json), self.controller,
                          json.loads(self.controller_options_json), self.ice_set, self.seed)

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id, "campaign": self.campaign, "seed": self.seed,
            "ice_set": self.ice_set, "controller": self.controller, "v_ref_mps": self.v_ref_mps,
            "scenario": json.loads(self.scenario_json),
            "controller_options": json.loads(self.controller_options_json),
            "trace_every": self.trace_every, "arm": self.arm_name,
            "vehicle_preset": self.vehicle_preset, "vehicle_fields": list(self.vehicle_fields),
            "design_json": self.design_json, "grid_point": self.grid_point,
            "sample_json": self.sample_json, "spin_limit_deg": self.spin_limit_deg,
            **({"belief_fields": list(self.belief_fields)} if self.belief_fields else {}),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        data = dict(data)
        data["scenario_json"] = json.dumps(data.pop("scenario"), sort_keys=True)
        data["controller_options_json"] = json.dumps(data.pop("controller_options"),
                                                     sort_keys=True)
        data["vehicle_fields"] = tuple(data.get("vehicle_fields", ()))
        data["belief_fields"] = tuple(data.get("belief_fields", ()))
        return cls(**data)


def run_config(scenario: dict, controller: str, options: dict, ice_set: int,
               seed: int) -> dict[str, Any]:
    if scenario.get("vehicle") == _DEFAULT_CAR:  # ids of specs from before the car was data
        scenario = {k: v for k, v in scenario.items() if k != "vehicle"}
    return {"scenario": scenario, "controller": controller, "controller_options": options,
            "ice_set": ice_set, "seed": seed}


def run_id_of(config: dict[str, Any]) -> str:
    return canonical_hash(config)[:RUN_ID_HEX]


def _draw(dist, key: list[int]) -> float:
    """``dist`` sampled from ``default_rng(key)``; a constant needs no generator (the draws of
    every distribution are unchanged: a constant never consumed one)."""
    if isinstance(dist, Constant):
        return dist.value
    return dist.sample(np.random.default_rng(key))


def _patch_dicts(campaign: Campaign, i: int) -> list[dict[str, Any]]:
    """The patches of set ``i`` as the scenario's dicts (``IcePatch.to_dict``)."""
    return [
        {"axle": p.axle,
         "start_m": float(_draw(p.start_m, [campaign.seed, i, j, 0])),
         "length_m": float(_draw(p.length_m, [campaign.seed, i, j, 1])),
         "mu": float(_draw(p.mu, [campaign.seed, i, j, 2])),
         **_lateral(campaign.seed, i, j, p)}
        for j, p in enumerate(campaign.patches)
    ]


def _lateral(seed: int, i: int, j: int, p) -> dict[str, Any]:
    """A patch's drawn lateral extent (none for a full-width patch): ``side``, from
    ``default_rng([seed, i, j, 5])`` if it is a choice, and the band ``e_m`` from
    ``[seed, i, j, 3]`` and ``[seed, i, j, 4]``. Keys the full-width draws never used, so
    adding a side changes no other draw."""
    out: dict[str, Any] = {}
    if p.side != "full":
        out["side"] = p.side if isinstance(p.side, str) else _draw(p.side, [seed, i, j, 5])
    if p.e_m is not None:
        out["e_m"] = [float(_draw(p.e_m[0], [seed, i, j, 3])),
                      float(_draw(p.e_m[1], [seed, i, j, 4]))]
    return out


def ice_set(campaign: Campaign, i: int) -> tuple[IcePatch, ...]:
    """The patches of ice set ``i`` (0-based): a function of the seed, ``i`` and the patch specs."""
    if i < 0:
        raise ValueError(f"ice set index must be >= 0, got {i}")
    return tuple(IcePatch(**d) for d in _patch_dicts(campaign, i))


def other_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [other] distributions of set ``i`` (S3's oncoming car), drawn from
    ``default_rng([seed, i, 100 + k])`` for the k-th field in name order; constants as given.
    Grid axes (lists) are not included (see :attr:`Campaign.other_grid`)."""
    out = {}
    for k, (name, dist) in enumerate(campaign.other):
        if not isinstance(dist, tuple):
            out[name] = _draw(dist, [campaign.seed, i, 100 + k])
    return out


def vehicle_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [vehicle] distributions and constants of set ``i``: field ``name`` from
    ``default_rng([seed, i, 200, crc32(name)])``. Grid axes are not included."""
    out = {}
    for name, dist in campaign.vehicle:
        if not isinstance(dist, tuple):
            out[name] = _draw(dist, [campaign.seed, i, 200, zlib.crc32(name.encode())])
    return out


def base_mu_of_set(campaign: Campaign, i: int) -> float | None:
    """The snow friction of set ``i`` (``default_rng([seed, i, 300])``); None: the default."""
    if campaign.base_mu is None:
        return None
    return _draw(campaign.base_mu, [campaign.seed, i, 300])


# -- per-set draws, a block of sets at a time --------------------------------------------------
#
# A uniform draw of a block of sets is ``low + (high - low) * u`` with ``u`` the first random()
# of each set's Generator, computed without one (:mod:`drifteval.campaign.seeding`); the other
# forms are drawn by numpy's Generators, as :func:`_draw` draws them.

DRAW_BLOCK = 2048  # sets per block of draws
# Whether the fast draws give numpy's bits here: a name of this module, which _column reads,
# so that a test can take the Generators' path.
_fast_draws_hold = first_randoms_hold


def _column(seed: int, dist, suffix: tuple[int, ...], sets: range) -> list[float]:
    """``dist`` drawn for each set of ``sets`` from ``default_rng([seed, i, *suffix])``: the
    values of :func:`_draw`."""
    if isinstance(dist, Constant):
        return [dist.value] * len(sets)
    if isinstance(dist, Uniform) and _fast_draws_hold():
        low, span = dist.low, dist.high - dist.low
        return [low + span * u for u in first_randoms((seed,), sets, suffix)]
    return [_draw(dist, [seed, i, *suffix]) for i in sets]


class SetDraws(NamedTuple):
    """What set ``i`` drew: the patches (``IcePatch`` fields, before a design point), the
    [other] and [vehicle] distributions' values, the snow friction (None: the default), the
    [loop] distributions' values and the loop's seed (0 without a [loop])."""

    patches: list[dict[str, Any]]
    other: dict[str, float]
    vehicle: dict[str, float]
    base_mu: float | None
    loop: dict[str, float] = {}
    loop_seed: int = 0


def loop_seed(seed: int, i: int) -> int:
    """The noise and jitter seed of set ``i``: the same for every arm and speed."""
    return int(np.random.SeedSequence([seed, i, 401]).generate_state(1)[0])


def loop_config(campaign: Campaign, values: dict[str, float], seed: int) -> LoopConfig:
    """The scenario's loop of one set and [loop] grid point (``values``: latency_s,
    noise.<channel>, bias.<channel>); a drawn latency rounded to the plant step."""
    latency = round_latency(values.get("latency_s", 0.0))
    parts: dict[str, dict[str, float]] = {"noise": {}, "bias": {}}
    for name, value in values.items():
        head, _, channel = name.partition(".")
        if head in parts:
            parts[head][channel] = float(value)
    jitter = None if campaign.loop_jitter is None else loop_jitter(campaign.loop_jitter)
    return LoopConfig(latency_s=latency, jitter=jitter, noise=parts["noise"], bias=parts["bias"],
                      seed=seed)


def iter_set_draws(campaign: Campaign, sets: range | None = None,
                   block: int = DRAW_BLOCK) -> Iterator[SetDraws]:
    """The draws of each set of ``sets`` (default: all), as :func:`ice_set`, :func:`other_set`,
    :func:`vehicle_set` and :func:`base_mu_of_set` give them, computed ``block`` sets at a
    time."""
    sets = range(campaign.sets) if sets is None else sets
    seed = campaign.seed
    patch_sites = [(p.axle, (p.start_m, (j, 0)), (p.length_m, (j, 1)), (p.mu, (j, 2)))
                   for j, p in enumerate(campaign.patches)]
    other_sites = [(name, dist, (100 + k,)) for k, (name, dist) in enumerate(campaign.other)
                   if not isinstance(dist, tuple)]
    car_sites = [(name, dist, (200, zlib.crc32(name.encode()))) for name, dist in campaign.vehicle
                 if not isinstance(dist, tuple)]
    loop_sites = [(name, dist, (400, zlib.crc32(name.encode()))) for name, dist in campaign.loop
                  if not isinstance(dist, tuple)]
    has_loop = campaign.has_loop
    lateral = [p if p.lateral else None for p in campaign.patches]
    for first in range(sets.start, sets.stop, block):
        chunk = range(first, min(first + block, sets.stop))
        patches = [(axle, *(_column(seed, d, key, chunk) for d, key in fields))
                   for axle, *fields in patch_sites]
        others = [(name, _column(seed, d, key, chunk)) for name, d, key in other_sites]
        cars = [(name, _column(seed, d, key, chunk)) for name, d, key in car_sites]
        loops = [(name, _column(seed, d, key, chunk)) for name, d, key in loop_sites]
        mus = (_column(seed, campaign.base_mu, (300,), chunk) if campaign.base_mu is not None
               else [None] * len(chunk))
        for k in range(len(chunk)):
            yield SetDraws(
                [{"axle": axle, "start_m": float(s[k]), "length_m": float(length[k]),
                  "mu": float(mu[k]),
                  **(_lateral(seed, chunk[k], j, lateral[j]) if lateral[j] else {})}
                 for j, (axle, s, length, mu) in enumerate(patches)],
                {name: col[k] for name, col in others},
                {name: col[k] for name, col in cars},
                mus[k],
                {name: col[k] for name, col in loops},
                loop_seed(seed, chunk[k]) if has_loop else 0,
            )


def arm_cost(campaign: Campaign, *, load_code: bool = True) -> dict[str, float]:
    """Relative run time per arm (its controller's ``relative_cost``; 1 if it cannot load).
    ``load_code`` False: 1 for an arm that names an import path too, whose module is not
    imported for it (the order changes no run id)."""
    from drifteval.control.registry import ControllerError, resolve

    costs = {}
    for arm in campaign.arms:
        try:
            info = resolve(arm.controller)
            costs[arm.name] = 1.0 if info.is_import_path and not load_code else info.relative_cost
        except ControllerError:
            costs[arm.name] = 1.0
    return costs


class RunKey(NamedTuple):
    """A run's id and grid point, without what a worker needs to run it (cheaper to make: the
    expected runs and the dry run need only this)."""

    run_id: str
    arm: str
    controller: str
    v_ref_mps: float
    ice_set: int
    grid_point: str = ""

    @property
    def arm_name(self) -> str:
        return self.arm


def grid_label(loop: dict, belief: str = "") -> str:
    """A [loop] and [belief] grid point's label, ``"loop.latency_s=0.02"``, "" for a campaign
    without such grid axes: the summary's ``grid_point`` column (``belief``: the [belief]
    point's part, :func:`~.expand_beliefs.belief_label`). The loop's settings and the beliefs
    are conditions of the study, each with its own table rows; [vehicle] and [other] grid points
    are pooled in the summary (their values are row columns: ``drifteval query`` splits them)."""
    return ", ".join([f"loop.{k}={v:g}" for k, v in loop.items()] + ([belief] if belief else []))


def condition_grid(campaign: Campaign) -> list[tuple[dict, dict, str]]:
    """Every [loop] and [belief] grid point, ``(loop point, belief point, label)``, in
    expansion order (the loop's axes outermost)."""
    return [(loop, belief, grid_label(loop, belief_label(campaign, belief)))
            for loop in campaign.loop_grid for belief in campaign.belief_grid]


def grid_labels(campaign: Campaign) -> list[str]:
    """Every grid point's label, in expansion order."""
    return [label for _, _, label in condition_grid(campaign)]


class RunGroup(NamedTuple):
    """The runs of one set at one [vehicle] and [other] grid point: every speed and arm, one
    draw. ``patches``, ``base_mu`` and ``car`` (every field) are the scenario's, as the dry run
    lists them; ``runs`` are :class:`RunSpec` (or :class:`RunKey`)."""

    ice_set: int
    patches: tuple[dict[str, Any], ...]
    base_mu: float
    car: dict[str, Any]
    runs: list


def iter_runs(campaign: Campaign) -> Iterator[RunSpec]:
    """Every run of ``campaign``, generated one at a time: by set, car grid point, [other] grid
    point and speed, and within them the costliest arms first (the order changes no result;
    ending on cheap runs keeps the pool's tail short)."""
    for group in iter_run_groups(campaign):
        yield from group.runs


def iter_run_keys(campaign: Campaign) -> Iterator[RunKey]:
    """The :class:`RunKey` of every run of :func:`iter_runs`, in its order."""
    for group in iter_run_groups(campaign, specs=False):
        yield from group.runs


def iter_run_groups(campaign: Campaign, *, specs: bool = True) -> Iterator[RunGroup]:
    """The runs of :func:`iter_runs`, in its order, grouped by set and grid point; ``specs``:
    as :class:`RunSpec`, else as :class:`RunKey` (the same ids).

    Run specs are for running: their order reads each arm's ``relative_cost``, importing the
    module an import-path arm names. Run keys are for the dry run, ``status`` and the tables,
    which import no such module: those arms count as cost 1, so their keys may come in another
    order than their specs (with the same ids), and a [sensitivity] design that screens their
    options raises :class:`~drifteval.control.registry.CodeNotLoaded`
    (:func:`~.given_sets.option_kinds`).
    Built-in and entry-point arms are ordered alike either way."""
    expansion = _Expansion(campaign, specs)
    for i, drawn in enumerate(iter_set_draws(campaign)):
        given = expansion.set_values(i, drawn)
        parts = _OpenParts(*expansion.friction.json(given.base_mu, given.patches))
        for car_point in expansion.vehicle_grid:
            car = expansion.put_car(parts, given.car, car_point)
            for point in expansion.other_grid:
                expansion.put_other(parts, given.other, point)
                yield RunGroup(i, given.patches, given.base_mu, car,
                               expansion.point_runs(given, car, parts))


class _SetValues(NamedTuple):
    """What set ``i`` gives its runs: its draws, with a design point's or a given set's values
    in their place (:func:`~.given_sets.apply_design`), and the parts of its runs' ids and rows that are
    the set's."""

    index: int
    scope: PointScope | None  # a search's or an estimate's point: which runs it has
    arms: list  # (arm, options JSON, head of the id's JSON) per arm: _Expansion.arm_parts
    patches: tuple[dict[str, Any], ...]
    base_mu: float
    car: dict[str, float]  # the [vehicle] values, drawn or given
    other: dict[str, float]  # the [other] values, drawn or given
    loop: dict[str, float]  # the drawn [loop] values
    given_loop: dict[str, float]  # a design point's [loop] values, over the grid point's
    belief: dict[str, float]  # a design point's belief factors
    loop_seed: int  # the drawn noise and jitter seed
    design_json: str
    sample: str
    set_json: str  # the id's canonical JSON from the set index to its scenario


class _OpenParts:
    """The open parts of a run's scenario (:class:`~.run_json.ScenarioTemplate`), as
    ``json.dumps`` (:attr:`plain`) and :func:`canonical_json` (:attr:`canon`) write them; set
    part by part as the expansion goes through a set's grid points."""

    __slots__ = ("plain", "canon", "default_car")

    def __init__(self, plain: dict[str, str], canon: dict[str, str]) -> None:
        self.plain, self.canon = plain, canon
        self.default_car = False  # the car is LC500's default: left out of the id

    def put(self, key: str, value: Any) -> None:
        self.plain[key] = json.dumps(value, sort_keys=True)
        self.canon[key] = canonical_json(value)


class _Expansion:
    """What every run of one expansion of ``campaign`` shares, read once (the arms in cost
    order, each speed's scenario templates, the grid points), and the steps that make a set's
    runs from it; ``specs``: :class:`RunSpec` (True) or :class:`RunKey` (False)."""

    def __init__(self, campaign: Campaign, specs: bool) -> None:
        self.campaign, self.specs = campaign, specs
        costs = arm_cost(campaign, load_code=specs)
        self.arms = sorted(campaign.arms, key=lambda a: -costs[a.name])  # stable: grid order
        self.car0 = preset(campaign.vehicle_preset).to_dict()
        design_fields = tuple(n.partition(".")[2] for n, _, _ in (
            campaign.sensitivity.parameters if campaign.sensitivity else ())
            if n.startswith("vehicle."))
        self.fields = tuple(sorted({*campaign.vehicle_fields, *design_fields}))
        self.base_options = {a.name: campaign.options_for(a.name) for a in self.arms}
        self.option_kinds = option_kinds(campaign, load_code=specs)
        self.beliefs = ArmBeliefs(campaign) if campaign.has_belief else None
        self.speeds, self.other0, self.base_mu0 = self._speeds()
        self.vehicle_grid, self.other_grid = campaign.vehicle_grid, campaign.other_grid
        self.conditions = condition_grid(campaign)
        self.fixed_arms = (self.arm_parts(self.base_options) if campaign.sensitivity is None
                           else None)
        self.given_sets = bool(campaign.points or campaign.fixed_sets)  # values given, options not
        self.screen_seed = loop_seed(campaign.seed, 0) if campaign.has_loop else 0
        self.friction = FrictionFormat([p.axle for p in campaign.patches],
                                       any(p.lateral for p in campaign.patches))
        self.seed_json = f"{float(campaign.seed)!r}"
        self.spin_limit = float(campaign.failure.spin_limit_deg)
        self._cars: dict[tuple, tuple[str, str, bool, dict[str, Any]]] = {}

    def _speeds(self) -> tuple[list, Any, float]:
        """Per speed ``(v, template, template with a belief or None)``, and the scenario's
        oncoming car and snow friction before a set's values."""
        c = self.campaign
        loop0 = {"loop": LoopConfig()} if c.has_loop else {}
        speeds, other0, base_mu0 = [], None, None
        for v in c.v_ref_mps:  # validated (spec), then opened
            scenario = make_scenario(c.kind, v, patches=(), **c.scenario_kwargs(),
                                     **loop0).to_dict()
            believing = ScenarioTemplate({**scenario, "belief": {}}) if self.beliefs else None
            speeds.append((float(v), ScenarioTemplate(scenario), believing))
            other0, base_mu0 = scenario["other"], scenario["friction"]["base_mu"]
        return speeds, other0, base_mu0

    def arm_parts(self, options: dict[str, dict[str, Any]]) -> list[tuple[Any, str, str]]:
        """Per arm: the arm, its options' JSON and the head of its id's canonical JSON: the
        canonical JSON of :func:`run_config` (keys sorted: controller, controller_options,
        ice_set, scenario, seed) is ``head + set index + scenario + seed``."""
        dumps = json.dumps
        return [(arm, dumps(options[arm.name], sort_keys=True),
                 f'{{"controller":{dumps(arm.controller)},"controller_options":'
                 f'{canonical_json(options[arm.name])},"ice_set":') for arm in self.arms]

    def set_values(self, i: int, drawn: SetDraws) -> _SetValues:
        """Set ``i``'s values: its draws, or (a design point, a fixed set's, a search's point)
        the values it is given in their place, arms' options too."""
        c = self.campaign
        if self.fixed_arms is not None and not self.given_sets:  # the same options every set
            design_json, arms = "", self.fixed_arms
            d_car, d_other, d_loop, d_mu, patches = {}, {}, {}, None, tuple(drawn.patches)
            d_belief = {}
        else:
            dpoint = design_point(c, i)
            design_json = json.dumps(dpoint, sort_keys=True) if dpoint else ""
            d_car, d_other, d_loop, d_mu, patches, options, d_belief = apply_design(
                dpoint, drawn.patches, self.option_kinds, self.base_options)
            arms = self.fixed_arms if self.fixed_arms is not None else self.arm_parts(options)
        mu = drawn.base_mu if d_mu is None else d_mu
        return _SetValues(
            i, point_scope(c, i), arms, patches, float(self.base_mu0 if mu is None else mu),
            {**drawn.vehicle, **d_car}, {**drawn.other, **d_other}, drawn.loop, d_loop,
            d_belief, drawn.loop_seed, design_json, sample_json(c, i),
            f'{float(i)!r},"scenario":')

    def put_car(self, parts: _OpenParts, given: dict[str, float],
                car_point: dict[str, float]) -> dict[str, Any]:
        """Open the car of ``given`` values at ``car_point`` in ``parts``; the car (every
        field). Kept by its values: one car for every set unless the spec varies it."""
        changes = tuple(sorted((k, float(x)) for k, x in {**given, **car_point}.items()))
        if changes not in self._cars:
            if len(self._cars) > 64:
                self._cars.clear()
            car = {**self.car0, **dict(changes)}
            self._cars[changes] = (json.dumps(car, sort_keys=True), canonical_json(car),
                                   car == _DEFAULT_CAR, car)
        parts.plain["vehicle"], parts.canon["vehicle"], parts.default_car, car = (
            self._cars[changes])
        return car

    def put_other(self, parts: _OpenParts, given: dict[str, float],
                  point: dict[str, float]) -> None:
        """Open the oncoming car of ``given`` values at the [other] grid ``point`` in
        ``parts`` (``null`` where the scenario has none)."""
        if self.other0 is None:
            parts.plain["other"] = parts.canon["other"] = "null"
            return
        parts.put("other", {**self.other0, **{k: float(x)
                                              for k, x in {**given, **point}.items()}})

    def point_runs(self, s: _SetValues, car: dict[str, Any], parts: _OpenParts) -> list:
        """The runs of set ``s`` at one [vehicle] and [other] grid point (``car``, opened in
        ``parts``): every [loop] and [belief] grid point, speed and arm in its scope."""
        runs: list = []
        for loop_point, belief_point, label in self.conditions:
            if s.scope is not None and label != s.scope.grid_point:
                continue
            believed = (self.beliefs.of_set(car, s.index, belief_point, s.belief)
                        if self.beliefs else None)
            if self.campaign.has_loop:
                parts.put("loop", self.loop(s, loop_point).to_dict())
            for v, plain_tmpl, belief_tmpl in self.speeds:
                if s.scope is not None and v != s.scope.v_ref_mps:
                    continue
                in_scope = (s.arms if s.scope is None else
                            [a for a in s.arms if a[0].name in s.scope.arms])
                runs += self.speed_runs((plain_tmpl, belief_tmpl),
                                        _by_belief(in_scope, believed), parts, s, v, label)
        return runs

    def loop(self, s: _SetValues, loop_point: dict[str, float]) -> LoopConfig:
        """The loop of set ``s`` at a [loop] grid point; a screening's points share one noise
        stream (paired differences)."""
        seed = (set_loop_seed(self.campaign, s.index, s.loop_seed)
                if self.fixed_arms is not None else self.screen_seed)
        return loop_config(self.campaign, {**s.loop, **loop_point, **s.given_loop}, seed)

    def speed_runs(self, templates: tuple, groups: list, parts: _OpenParts, s: _SetValues,
                   v: float, label: str) -> list:
        """The runs of ``groups`` (arms grouped by their believed car's JSON parts,
        :func:`_by_belief`) at speed ``v`` of set ``s`` and grid point ``label``:
        ``templates`` the speed's scenario without and with a belief."""
        sha256, c = hashlib.sha256, self.campaign
        out: list = []
        for belief_json, arms_of_it in groups:
            tmpl = templates[0] if belief_json is None else templates[1]
            if belief_json is not None:
                parts.plain["belief"], parts.canon["belief"] = belief_json
            canon_format = tmpl.canon_no_car if parts.default_car else tmpl.canon
            tail = (f'{s.set_json}{canon_format.format_map(parts.canon)},'
                    f'"seed":{self.seed_json}}}')
            if not self.specs:
                out += [RunKey(sha256((head + tail).encode()).hexdigest()[:RUN_ID_HEX],
                               arm.name, arm.controller, v, s.index, label)
                        for arm, _, head in arms_of_it]
                continue
            scenario_json = tmpl.plain.format_map(parts.plain)
            out += [RunSpec(
                run_id=sha256((head + tail).encode()).hexdigest()[:RUN_ID_HEX],
                campaign=c.name, seed=c.seed, ice_set=s.index, controller=arm.controller,
                v_ref_mps=v, scenario_json=scenario_json, controller_options_json=options_plain,
                trace_every=c.trace_every, arm=arm.name, vehicle_preset=c.vehicle_preset,
                vehicle_fields=self.fields, belief_fields=c.belief_fields,
                design_json=s.design_json, grid_point=label, sample_json=s.sample,
                spin_limit_deg=self.spin_limit,
            ) for arm, options_plain, head in arms_of_it]
        return out


def _by_belief(arm_info: list, believed: dict | None) -> list[tuple[Any, list]]:
    """The arms of ``arm_info`` grouped by their believed car's JSON parts (None: the true
    car), in their order; one group of every arm without beliefs."""
    if believed is None:
        return [(None, arm_info)]
    groups: dict[Any, list] = {}
    for part in arm_info:
        groups.setdefault(believed[part[0].name], []).append(part)
    return list(groups.items())


def expand(campaign: Campaign) -> list[RunSpec]:
    """All runs of ``campaign`` as a list, in :func:`iter_runs` order."""
    return list(iter_runs(campaign))
