"""The believed car of each arm of a set: the scenario's ``belief`` part of a run.

A belief drawn per set comes from ``default_rng([seed, i, 500, crc32(field)])``, whatever the
arm: every arm and speed of set ``i`` believes the same drawn error (arms with the same
distribution draw the same value), so comparisons stay paired. A [belief] grid point gives the
fields of its axes; a [sensitivity] design point's ``belief.<field>`` is a relative factor for
every arm. A believed car equal to the true one is no belief: the run's scenario has no
``belief`` key, and its id is the id it has without [belief].
"""

from __future__ import annotations

import json
import zlib
from typing import Any

import numpy as np

from drifteval.campaign.hashing import canonical_json
from drifteval.campaign.spec.types import Campaign, Constant
from drifteval.vehicle.belief import believed_car
from drifteval.vehicle.params import VehicleParams

BELIEF_STREAM = 500


def belief_draw(seed: int, i: int, field: str, entry: Any) -> float:
    """A per-set belief's number in set ``i`` (a constant's value)."""
    if isinstance(entry, Constant):
        return entry.value
    return entry.sample(np.random.default_rng([seed, i, BELIEF_STREAM, zlib.crc32(field.encode())]))


def belief_label(campaign: Campaign, point: dict[str, float]) -> str:
    """A [belief] grid point's part of the grid label: ``belief.m=x1.1`` (relative),
    ``belief.a=+0.05`` (added), ``belief.m=1800`` (the value)."""
    ops = {k: op for k, (op, _) in campaign.belief}
    form = {"relative": "x{:g}", "add": "{:+g}", "value": "{:g}"}
    return ", ".join(f"belief.{k}={form[ops[k]].format(x)}" for k, x in point.items())


class ArmBeliefs:
    """Per set and [belief] grid point, each arm's believed car as the scenario's JSON parts
    ``(plain, canonical)``, or None where the arm believes the true car (cached by car and
    changes: one believed car serves every set that draws it)."""

    def __init__(self, campaign: Campaign) -> None:
        self.campaign = campaign
        self.beliefs = {a.name: campaign.belief_of(a.name) for a in campaign.arms}
        self._cars: dict[tuple, VehicleParams] = {}
        self._json: dict[tuple, tuple[str, str] | None] = {}

    def changes(self, arm: str, i: int, point: dict[str, float],
                design: dict[str, float]) -> dict[str, tuple[str, float]]:
        seed = self.campaign.seed
        out = {field: (op, point[field] if isinstance(entry, tuple) else
                       belief_draw(seed, i, field, entry))
               for field, (op, entry) in self.beliefs[arm]}
        out.update({field: ("relative", float(x)) for field, x in design.items()})
        return out

    def of_set(self, car: dict[str, Any], i: int, point: dict[str, float],
               design: dict[str, float]) -> dict[str, tuple[str, str] | None]:
        """Arm name -> the believed car's JSON parts (None: the true car) in set ``i`` at
        [belief] grid point ``point`` with the design's factors ``design``."""
        car_key = tuple(sorted(car.items()))
        true = self._cars.get(car_key)
        if true is None:
            if len(self._cars) > 64:
                self._cars.clear()
            true = self._cars[car_key] = VehicleParams.from_dict(car)
        out = {}
        for arm in self.beliefs:
            changes = self.changes(arm, i, point, design)
            key = (car_key, tuple(sorted(changes.items())))
            if key not in self._json:
                if len(self._json) > 4096:
                    self._json.clear()
                believed = believed_car(true, changes) if changes else None
                self._json[key] = None if believed is None else (
                    json.dumps(believed.to_dict(), sort_keys=True),
                    canonical_json(believed.to_dict()))
            out[arm] = self._json[key]
        return out
