"""A run's scenario JSON and its id's canonical JSON, assembled from fixed text: the JSON of one
speed's scenario with its per-set parts (friction, car, oncoming car, loop, belief) left open,
filled per run by ``str.format`` with a few small dumps, instead of a Scenario, a dict and a
whole canonical encoding per run (an expansion of 10^6 runs makes 10^6 of them).

The strings are those of ``json.dumps(sort_keys=True)`` and
:func:`~drifteval.campaign.hashing.canonical_json` of the whole scenario: the run ids of
:func:`drifteval.campaign.expand.run_config` (checked against the plain path in
tests/test_campaign_spec.py).
"""

from __future__ import annotations

import json
import math
from typing import Any

from drifteval.campaign.hashing import canonical_json


class ScenarioTemplate:
    """The JSON of one speed's scenario with its per-set parts (:attr:`OPEN`, and ``loop`` and
    ``belief`` where the scenario has them) left open: :attr:`plain` as ``json.dumps`` writes
    it, :attr:`canon` and :attr:`canon_no_car` (the car left out, as
    :func:`~drifteval.campaign.expand.run_config` leaves out the default car) as
    :func:`canonical_json` does, each a format string of those keys."""

    OPEN = ("friction", "vehicle", "other")

    def __init__(self, scenario: dict[str, Any]) -> None:
        # "loop" and "belief" are open only where the scenario has them: a campaign without
        # [loop] keeps its JSON, a run whose controller knows the true car has no "belief"
        optional = tuple(key for key in ("loop", "belief") if key in scenario)
        marks = {key: f"\x00{key}\x00" for key in self.OPEN + optional}
        filled = {**scenario, **marks}
        self.plain = self._format(json.dumps(filled, sort_keys=True), marks)
        self.canon = self._format(canonical_json(filled), marks)
        no_car = {k: v for k, v in filled.items() if k != "vehicle"}
        self.canon_no_car = self._format(canonical_json(no_car), marks)

    @staticmethod
    def _format(text: str, marks: dict[str, str]) -> str:
        """``text`` as a format string: its braces doubled, each quoted mark ``{key}``."""
        text = text.replace("{", "{{").replace("}", "}}")
        for key, mark in marks.items():
            quoted = json.dumps(mark)
            if text.count(quoted) > 1:
                raise ValueError(f"the scenario holds {key!r} twice")
            text = text.replace(quoted, "{" + key + "}")
        return text


class FrictionFormat:
    """The friction's JSON for the campaign's patches (their axles fixed), as
    ``json.dumps(sort_keys=True)`` and as :func:`canonical_json` would write it (keys sorted:
    axle, length_m, mu, start_m; floats by ``repr``): one %-format each, filled per set."""

    def __init__(self, axles: list[str], lateral: bool = False) -> None:
        self.lateral = lateral  # patches with a side or a band: written by json, not a template
        self.plain = ('{"base_mu": %r, "patches": [' + ", ".join(
            '{"axle": "%s", "length_m": %%r, "mu": %%r, "start_m": %%r}' % a for a in axles)
            + "]}")
        self.canon = ('{"base_mu":%r,"patches":[' + ",".join(
            '{"axle":"%s","length_m":%%r,"mu":%%r,"start_m":%%r}' % a for a in axles) + "]}")

    def json(self, base_mu: float, patches: tuple[dict[str, Any], ...]) -> tuple[dict, dict]:
        if self.lateral:
            friction = {"base_mu": base_mu, "patches": list(patches)}
            return ({"friction": json.dumps(friction, sort_keys=True)},
                    {"friction": canonical_json(friction)})
        values = [base_mu]
        for p in patches:
            values += (p["length_m"], p["mu"], p["start_m"])
        if not all(map(math.isfinite, values)):
            raise ValueError("a drawn ice patch is not finite")  # validation makes this impossible
        values = tuple(values)
        return {"friction": self.plain % values}, {"friction": self.canon % values}
