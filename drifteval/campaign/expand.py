"""Campaign -> runs: one :class:`RunSpec` per (ice set, controller, speed), each with a stable id.

- Ice set ``i`` is drawn from ``numpy.random.default_rng([seed, i, j, f])`` for patch ``j`` and
  field ``f`` (0 start, 1 length, 2 mu): it depends on the campaign seed and ``i`` alone, so every
  controller and speed meets the same friction environments (the paper's paired comparison),
  whatever the number of sets, the run order, the worker count or a resume; adding a patch or
  turning a constant into a distribution leaves the other patches' draws alone.
- ``run_id`` is the first 16 hex digits of the SHA-256 of the canonical JSON (sorted keys, no
  spaces, every number a float) of the run's configuration: the full scenario (road, friction with
  the drawn patches, run length, ...), the controller with its options, the ice set index and the
  campaign seed. The campaign's name is not part of it (renaming a campaign re-simulates nothing).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from drifteval.campaign.spec import Campaign
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.scenarios import Scenario, make_scenario

RUN_ID_HEX = 16
# Relative cost of one run per controller, to start the slow ones first (shortest tail on the
# pool; the order changes no result).
CONTROLLER_COST = {"mpc": 10.0, "esc": 1.0}


def canonical_json(value: Any) -> str:
    """JSON with sorted keys, no whitespace and every number as a float (``25`` == ``25.0``)."""
    return json.dumps(_floats(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def canonical_hash(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


def _floats(value: Any) -> Any:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, dict):
        return {str(k): _floats(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_floats(v) for v in value]
    raise TypeError(f"not JSON data: {value!r}")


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
            "trace_every": self.trace_every,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        data = dict(data)
        data["scenario_json"] = json.dumps(data.pop("scenario"), sort_keys=True)
        data["controller_options_json"] = json.dumps(data.pop("controller_options"),
                                                     sort_keys=True)
        return cls(**data)


def run_config(scenario: dict, controller: str, options: dict, ice_set: int,
               seed: int) -> dict[str, Any]:  # fmt: skip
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


def expand(campaign: Campaign) -> list[RunSpec]:
    """All runs of ``campaign``, slowest first (see :data:`CONTROLLER_COST`), then by ice set,
    speed and the grid's controller order. S3 with [other]: every set crossed with every point
    of its grid."""
    runs = []
    for i in range(campaign.sets):
        patches = ice_set(campaign, i)
        drawn = other_set(campaign, i)
        for v, point in ((v, p) for p in campaign.other_grid for v in campaign.v_ref_mps):
            extra = {"other": {**drawn, **point}} if campaign.other else {}
            scenario = make_scenario(campaign.kind, v, patches=patches, **extra,
                                     **dict(campaign.scenario_options))  # fmt: skip
            scenario_dict = scenario.to_dict()
            for controller in campaign.controllers:
                options = campaign.options_for(controller)
                rid = run_id_of(run_config(scenario_dict, controller, options, i, campaign.seed))
                runs.append(RunSpec(
                    run_id=rid, campaign=campaign.name, seed=campaign.seed, ice_set=i,
                    controller=controller, v_ref_mps=float(v),
                    scenario_json=json.dumps(scenario_dict, sort_keys=True),
                    controller_options_json=json.dumps(options, sort_keys=True),
                    trace_every=campaign.trace_every,
                ))  # fmt: skip
    order = {c: k for k, c in enumerate(campaign.controllers)}
    runs.sort(key=lambda r: (-CONTROLLER_COST.get(r.controller, 1.0), r.ice_set, r.v_ref_mps,
                             order[r.controller]))  # fmt: skip
    return runs
