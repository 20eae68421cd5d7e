"""Campaign -> runs: one :class:`RunSpec` per (set, grid point, speed, arm), each with a stable id.

- Set ``i`` is drawn from ``numpy.random.default_rng`` streams keyed by the campaign seed, ``i``
  and the quantity alone: patch ``j`` field ``f`` (0 start, 1 length, 2 mu) from
  ``[seed, i, j, f]``; the oncoming car's k-th field (S3) from ``[seed, i, 100 + k]``; a car
  field from ``[seed, i, 200, crc32(name)]``; the snow friction ``base_mu`` from
  ``[seed, i, 300]``. So every arm and speed meets the same friction and the same car in set i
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

import json
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from drifteval.campaign.hashing import RUN_ID_HEX, canonical_hash, canonical_json  # noqa: F401
from drifteval.campaign.spec import Campaign
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.vehicle.params import LC500, VehicleParams, preset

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
    design_json: str = ""  # a [sensitivity] design point, {parameter: value}; "" if none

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
            "design_json": self.design_json,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        data = dict(data)
        data["scenario_json"] = json.dumps(data.pop("scenario"), sort_keys=True)
        data["controller_options_json"] = json.dumps(data.pop("controller_options"),
                                                     sort_keys=True)
        data["vehicle_fields"] = tuple(data.get("vehicle_fields", ()))
        return cls(**data)


def run_config(scenario: dict, controller: str, options: dict, ice_set: int,
               seed: int) -> dict[str, Any]:  # fmt: skip
    if scenario.get("vehicle") == _DEFAULT_CAR:  # ids of specs from before the car was data
        scenario = {k: v for k, v in scenario.items() if k != "vehicle"}
    return {"scenario": scenario, "controller": controller, "controller_options": options,
            "ice_set": ice_set, "seed": seed}  # fmt: skip


def run_id_of(config: dict[str, Any]) -> str:
    return canonical_hash(config)[:RUN_ID_HEX]


def ice_set(campaign: Campaign, i: int) -> tuple[IcePatch, ...]:
    """The patches of ice set ``i`` (0-based): a function of the seed, ``i`` and the patch specs."""
    if i < 0:
        raise ValueError(f"ice set index must be >= 0, got {i}")
    patches = []
    for j, p in enumerate(campaign.patches):
        start, length, mu = (dist.sample(np.random.default_rng([campaign.seed, i, j, f]))
                             for f, dist in enumerate((p.start_m, p.length_m, p.mu)))  # fmt: skip
        patches.append(IcePatch(axle=p.axle, start_m=start, length_m=length, mu=mu))
    return tuple(patches)


def other_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [other] distributions of set ``i`` (S3's oncoming car), drawn from
    ``default_rng([seed, i, 100 + k])`` for the k-th field in name order; constants as given.
    Grid axes (lists) are not included (see :attr:`Campaign.other_grid`)."""
    out = {}
    for k, (name, dist) in enumerate(campaign.other):
        if not isinstance(dist, tuple):
            out[name] = dist.sample(np.random.default_rng([campaign.seed, i, 100 + k]))
    return out


def vehicle_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [vehicle] distributions and constants of set ``i``: field ``name`` from
    ``default_rng([seed, i, 200, crc32(name)])``. Grid axes are not included."""
    out = {}
    for name, dist in campaign.vehicle:
        if not isinstance(dist, tuple):
            key = [campaign.seed, i, 200, zlib.crc32(name.encode())]
            out[name] = dist.sample(np.random.default_rng(key))
    return out


def base_mu_of_set(campaign: Campaign, i: int) -> float | None:
    """The snow friction of set ``i`` (``default_rng([seed, i, 300])``); None: the default."""
    if campaign.base_mu is None:
        return None
    return campaign.base_mu.sample(np.random.default_rng([campaign.seed, i, 300]))


_DESIGNS: dict[str, np.ndarray] = {}


def design(campaign: Campaign) -> np.ndarray:
    """The [sensitivity] design, ``(n_points, k)``: SALib's Morris trajectories (r of them,
    ``levels`` grid levels) seeded by the campaign seed, so a resume or another worker gets the
    same points. Computed once per process and spec."""
    from SALib.sample import morris

    sens = campaign.sensitivity
    key = campaign.spec_hash()
    if key not in _DESIGNS:
        problem = {"num_vars": len(sens.parameters), "names": [n for n, _, _ in sens.parameters],
                   "bounds": [[lo, hi] for _, lo, hi in sens.parameters]}  # fmt: skip
        _DESIGNS[key] = morris.sample(problem, N=sens.trajectories, num_levels=sens.levels,
                                      seed=campaign.seed % 2**32)  # fmt: skip
    return _DESIGNS[key]


def design_point(campaign: Campaign, i: int) -> dict[str, float]:
    """Parameter values of set ``i`` of a [sensitivity] campaign ({} without one)."""
    if campaign.sensitivity is None:
        return {}
    row = design(campaign)[i]
    return {name: float(x) for (name, _, _), x in zip(campaign.sensitivity.parameters, row)}


def _apply_design(point: dict[str, float], patches: tuple[IcePatch, ...], arms, options):
    """Split a design point into car fields, base_mu, patches, other-car fields and per-arm
    options (integer options rounded)."""
    import dataclasses
    import re

    from drifteval.control.registry import resolve

    car, other, base_mu, patches, options = {}, {}, None, list(patches), {
        k: dict(v) for k, v in options.items()}  # fmt: skip
    for name, value in point.items():
        head, _, tail = name.partition(".")
        if head == "vehicle":
            car[tail] = value
        elif head == "other":
            other[tail] = value
        elif head == "scenario":
            base_mu = value
        elif head == "ice":
            j, field = re.fullmatch(r"ice\.patches\[(\d+)\]\.(\w+)", name).groups()
            patches[int(j)] = dataclasses.replace(patches[int(j)], **{field: value})
        elif head in options:  # an option of an arm of this cost group
            kinds = {o.name: o.kind for o in resolve(next(a.controller for a in arms
                                                           if a.name == head)).options}
            options[head][tail] = int(round(value)) if kinds.get(tail) == "int" else value
    return car, other, base_mu, tuple(patches), options


def arm_cost(campaign: Campaign) -> dict[str, float]:
    """Relative run time per arm (its controller's ``relative_cost``; 1 if it cannot load)."""
    from drifteval.control.registry import ControllerError, resolve

    costs = {}
    for arm in campaign.arms:
        try:
            costs[arm.name] = resolve(arm.controller).relative_cost
        except ControllerError:
            costs[arm.name] = 1.0
    return costs


def iter_runs(campaign: Campaign) -> Iterator[RunSpec]:
    """Every run of ``campaign``, generated one at a time: the costliest arms first (shortest
    tail on the pool; the order changes no result), then by set, car grid point, [other] grid
    point, speed and the grid's arm order."""
    costs = arm_cost(campaign)
    by_cost = sorted({-c for c in costs.values()})
    car0 = preset(campaign.vehicle_preset)
    design_fields = tuple(n.partition(".")[2] for n, _, _ in (
        campaign.sensitivity.parameters if campaign.sensitivity else ()) if n.startswith("vehicle."))
    fields = tuple(sorted({*campaign.vehicle_fields, *design_fields}))
    for neg_cost in by_cost:
        arms = [a for a in campaign.arms if -costs[a.name] == neg_cost]
        arm_options = {a.name: campaign.options_for(a.name) for a in arms}
        for i in range(campaign.sets):
            dpoint = design_point(campaign, i)
            design_json = json.dumps(dpoint, sort_keys=True) if dpoint else ""
            d_car, d_other, d_mu, patches, options = _apply_design(
                dpoint, ice_set(campaign, i), campaign.arms, arm_options)  # fmt: skip
            options_json = {name: json.dumps(o, sort_keys=True) for name, o in options.items()}
            drawn_other = {**other_set(campaign, i), **d_other}
            drawn_car = {**vehicle_set(campaign, i), **d_car}
            mu = base_mu_of_set(campaign, i) if d_mu is None else d_mu
            extra_mu = {} if mu is None else {"base_mu": mu}
            for car_point in campaign.vehicle_grid:
                car = car0.replace(**drawn_car, **car_point) if fields else car0
                for point in campaign.other_grid:
                    extra = ({"other": {**drawn_other, **point}} if campaign.other or drawn_other
                             else {})  # fmt: skip
                    for v in campaign.v_ref_mps:
                        scenario = make_scenario(campaign.kind, v, patches=patches, vehicle=car,
                                                 **extra, **extra_mu,
                                                 **dict(campaign.scenario_options))  # fmt: skip
                        scenario_dict = scenario.to_dict()
                        scenario_json = json.dumps(scenario_dict, sort_keys=True)
                        for arm in arms:
                            rid = run_id_of(run_config(scenario_dict, arm.controller,
                                                       options[arm.name], i, campaign.seed))
                            yield RunSpec(
                                run_id=rid, campaign=campaign.name, seed=campaign.seed,
                                ice_set=i, controller=arm.controller, v_ref_mps=float(v),
                                scenario_json=scenario_json,
                                controller_options_json=options_json[arm.name],
                                trace_every=campaign.trace_every, arm=arm.name,
                                vehicle_preset=campaign.vehicle_preset, vehicle_fields=fields,
                                design_json=design_json,
                            )  # fmt: skip


def expand(campaign: Campaign) -> list[RunSpec]:
    """All runs of ``campaign`` as a list, in :func:`iter_runs` order."""
    return list(iter_runs(campaign))
