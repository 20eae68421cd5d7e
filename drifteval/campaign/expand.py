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
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from drifteval.campaign.hashing import RUN_ID_HEX, canonical_hash, canonical_json  # noqa: F401
from drifteval.campaign.spec import PATCH_PARAMETER, Campaign, Constant
from drifteval.scenario.friction import IcePatch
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


def _draw(dist, key: list[int]) -> float:
    """``dist`` sampled from ``default_rng(key)``; a constant needs no generator (the draws of
    every distribution are unchanged: a constant never consumed one)."""
    if isinstance(dist, Constant):
        return dist.value
    return dist.sample(np.random.default_rng(key))


def _patch_dicts(campaign: Campaign, i: int) -> list[dict[str, Any]]:
    """The patches of set ``i`` as the scenario's dicts (``IcePatch`` fields)."""
    return [
        {"axle": p.axle,
         "start_m": float(_draw(p.start_m, [campaign.seed, i, j, 0])),
         "length_m": float(_draw(p.length_m, [campaign.seed, i, j, 1])),
         "mu": float(_draw(p.mu, [campaign.seed, i, j, 2]))}
        for j, p in enumerate(campaign.patches)
    ]  # fmt: skip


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


def _apply_design(point: dict[str, float], patches: list[dict[str, Any]],
                  option_kinds: dict[str, dict[str, str]], options):
    """Split a design point into car fields, base_mu, patches, other-car fields and per-arm
    options (integer options rounded; ``option_kinds``: arm -> option -> declared kind)."""
    car, other, base_mu, patches, options = {}, {}, None, [dict(p) for p in patches], {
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
            j, field = PATCH_PARAMETER.fullmatch(name).groups()
            patches[int(j)][field] = float(value)
        elif head in options:  # an option of an arm
            kind = option_kinds[head].get(tail)
            options[head][tail] = int(round(value)) if kind == "int" else value
    return car, other, base_mu, tuple(patches), options


def _option_kinds(campaign: Campaign) -> dict[str, dict[str, str]]:
    """Declared kind of every option, per arm (read once per expansion, not per set)."""
    from drifteval.control.registry import resolve

    if campaign.sensitivity is None:
        return {}
    return {a.name: {o.name: o.kind for o in resolve(a.controller).options} for a in campaign.arms}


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


class _Template:
    """The JSON of one speed's scenario with its per-set parts left open, so a run's scenario
    JSON and its id's canonical JSON are a join of fixed pieces and three small dumps instead of
    a Scenario, a dict and a whole canonical encoding per run (10^6 runs must expand in
    seconds). ``run_id`` stays the hash of :func:`run_config`'s canonical JSON: this is the same
    string, assembled (checked against the plain path in tests/test_campaign_spec.py)."""

    OPEN = ("friction", "vehicle", "other")

    def __init__(self, scenario: dict[str, Any]) -> None:
        marks = {key: f"\x00{key}\x00" for key in self.OPEN}
        filled = {**scenario, **marks}
        self.plain = self._split(json.dumps(filled, sort_keys=True), marks)
        self.canon = self._split(canonical_json(filled), marks)
        no_car = {k: v for k, v in filled.items() if k != "vehicle"}
        self.canon_no_car = self._split(canonical_json(no_car), marks)

    @staticmethod
    def _split(text: str, marks: dict[str, str]) -> list[str | None]:
        """``text`` cut at the quoted marks: fixed pieces and the open keys' names between."""
        pieces: list[str | None] = [text]
        for key, mark in marks.items():
            quoted = json.dumps(mark)
            out: list[str | None] = []
            for piece in pieces:
                if piece is None or piece in marks or quoted not in piece:
                    out.append(piece)
                    continue
                head, tail = piece.split(quoted)
                out += [head, key, tail]
            pieces = out
        return pieces

    @staticmethod
    def join(pieces: list[str | None], values: dict[str, str]) -> str:
        return "".join(values[p] if p in values else p for p in pieces)


def _friction_json(base_mu: float, patches: list[dict[str, Any]]) -> tuple[dict, dict]:
    """The friction's JSON, as ``json.dumps(sort_keys=True)`` and as :func:`canonical_json`
    would write it (keys sorted: axle, length_m, mu, start_m; floats by ``repr``)."""
    if not all(math.isfinite(x) for p in patches for x in (p["start_m"], p["length_m"], p["mu"])):
        raise ValueError("a drawn ice patch is not finite")  # validation makes this impossible
    plain = ", ".join(f'{{"axle": "{p["axle"]}", "length_m": {p["length_m"]!r}, "mu": '
                      f'{p["mu"]!r}, "start_m": {p["start_m"]!r}}}' for p in patches)
    canon = ",".join(f'{{"axle":"{p["axle"]}","length_m":{p["length_m"]!r},"mu":{p["mu"]!r},'
                     f'"start_m":{p["start_m"]!r}}}' for p in patches)
    return ({"friction": f'{{"base_mu": {base_mu!r}, "patches": [{plain}]}}'},
            {"friction": f'{{"base_mu":{base_mu!r},"patches":[{canon}]}}'})


def _config_json(controller: str, options_canon: str, i: int, scenario_canon: str,
                 seed: int) -> str:  # fmt: skip
    """:func:`canonical_json` of :func:`run_config`, from its canonical parts (sorted keys)."""
    return (f'{{"controller":{json.dumps(controller)},"controller_options":{options_canon},'
            f'"ice_set":{float(i)!r},"scenario":{scenario_canon},"seed":{float(seed)!r}}}')


def iter_runs(campaign: Campaign) -> Iterator[RunSpec]:
    """Every run of ``campaign``, generated one at a time: by set, car grid point, [other] grid
    point and speed, and within them the costliest arms first (the order changes no result;
    ending on cheap runs keeps the pool's tail short)."""
    import hashlib

    costs = arm_cost(campaign)
    arms = sorted(campaign.arms, key=lambda a: -costs[a.name])  # stable: grid order within
    car0 = preset(campaign.vehicle_preset).to_dict()
    design_fields = tuple(n.partition(".")[2] for n, _, _ in (
        campaign.sensitivity.parameters if campaign.sensitivity else ()) if n.startswith("vehicle."))
    fields = tuple(sorted({*campaign.vehicle_fields, *design_fields}))
    base_options = {a.name: campaign.options_for(a.name) for a in arms}
    option_kinds = _option_kinds(campaign)
    scen_opts = dict(campaign.scenario_options)
    templates, other0, base_mu0 = {}, None, None
    for v in campaign.v_ref_mps:  # validated (spec), then opened
        scenario = make_scenario(campaign.kind, v, patches=(), **scen_opts).to_dict()
        templates[v] = _Template(scenario)
        other0, base_mu0 = scenario["other"], scenario["friction"]["base_mu"]
    dumps = json.dumps
    car_json: dict[tuple, tuple[str, str, bool]] = {}
    for i in range(campaign.sets):
        dpoint = design_point(campaign, i)
        design_json = dumps(dpoint, sort_keys=True) if dpoint else ""
        d_car, d_other, d_mu, patches, options = _apply_design(
            dpoint, _patch_dicts(campaign, i), option_kinds, base_options)  # fmt: skip
        options_plain = {name: dumps(o, sort_keys=True) for name, o in options.items()}
        options_canon = {name: canonical_json(o) for name, o in options.items()}
        drawn_other = {**other_set(campaign, i), **d_other}
        drawn_car = {**vehicle_set(campaign, i), **d_car}
        mu = base_mu_of_set(campaign, i) if d_mu is None else d_mu
        open_plain, open_canon = _friction_json(float(base_mu0 if mu is None else mu), patches)
        for car_point in campaign.vehicle_grid:
            changes = tuple(sorted((k, float(x)) for k, x in {**drawn_car, **car_point}.items()))
            if changes not in car_json:  # one car for every set unless the spec varies it
                if len(car_json) > 64:
                    car_json.clear()
                car = {**car0, **dict(changes)}
                car_json[changes] = (dumps(car, sort_keys=True), canonical_json(car),
                                     car == _DEFAULT_CAR)  # fmt: skip
            open_plain["vehicle"], open_canon["vehicle"], default_car = car_json[changes]
            for point in campaign.other_grid:
                if other0 is not None:
                    other = {**other0, **{k: float(x) for k, x in {**drawn_other, **point}.items()}}
                    open_plain["other"] = dumps(other, sort_keys=True)
                    open_canon["other"] = canonical_json(other)
                else:
                    open_plain["other"] = open_canon["other"] = "null"
                for v in campaign.v_ref_mps:
                    tmpl = templates[v]
                    scenario_json = tmpl.join(tmpl.plain, open_plain)
                    canon = tmpl.join(tmpl.canon_no_car if default_car else tmpl.canon,
                                      open_canon)  # fmt: skip
                    for arm in arms:
                        config = _config_json(arm.controller, options_canon[arm.name], i, canon,
                                              campaign.seed)  # fmt: skip
                        rid = hashlib.sha256(config.encode()).hexdigest()[:RUN_ID_HEX]
                        yield RunSpec(
                            run_id=rid, campaign=campaign.name, seed=campaign.seed,
                            ice_set=i, controller=arm.controller, v_ref_mps=float(v),
                            scenario_json=scenario_json,
                            controller_options_json=options_plain[arm.name],
                            trace_every=campaign.trace_every, arm=arm.name,
                            vehicle_preset=campaign.vehicle_preset, vehicle_fields=fields,
                            design_json=design_json,
                        )  # fmt: skip


def expand(campaign: Campaign) -> list[RunSpec]:
    """All runs of ``campaign`` as a list, in :func:`iter_runs` order."""
    return list(iter_runs(campaign))
