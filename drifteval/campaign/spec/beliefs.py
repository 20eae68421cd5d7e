"""What a spec's ``[belief]`` and its arms' ``belief`` tables may say, and what they give.

A belief is a model error as data (:mod:`drifteval.vehicle.belief`): per car field one change,
``{ relative = F }``, ``{ add = D }`` or ``{ value = V }``, each a number, a grid axis or a
distribution per set. The campaign's ``[belief]`` is every arm's unless the arm gives its own
(``[arms.X] belief = {...}``, ``{}`` for the true car). The checks that join it to other
sections are here: grid axes only in ``[belief]`` (a condition of every arm), a believed value
only for a field ``[vehicle]`` does not vary, a believed car that is a car at every corner of
the ranges, and no drawn belief where a search, an estimate or fixed sets give the sets.
"""

from __future__ import annotations

import itertools
from typing import Any

from drifteval.campaign.spec.types import Campaign, axis_ends, entry_json, fail, show
from drifteval.vehicle import belief as belief_model
from drifteval.vehicle import params as vehicle_params

Belief = tuple[tuple[str, tuple[str, Any]], ...]


def beliefs_of(table: Any) -> Belief | None:
    """A validated belief table as sorted ``(field, (op, entry))`` pairs; None for no table."""
    if table is None:
        return None
    return tuple(sorted((name, (getattr(table, name).op, getattr(table, name).entry))
                        for name in table.model_fields_set))


def check_beliefs(campaign: Campaign, source: str) -> None:
    """Refuse (:func:`~.types.fail`) the beliefs of ``campaign`` that cannot be run or
    paired; see the module's docstring."""
    gridded = [k for k, (_, e) in campaign.belief if isinstance(e, tuple)]
    varied = {k for k, v in campaign.vehicle if not _constant(v)}
    owners = [(("belief",), campaign.belief)] + [
        (("arms", a.name, "belief"), a.belief) for a in campaign.arms if a.belief is not None]
    for loc, belief in owners:
        for field, (op, entry) in belief:
            if loc[0] == "arms" and isinstance(entry, tuple):
                fail(source, (*loc, field), "an arm's belief takes a number or a distribution; a "
                     "grid axis is a condition of every arm: put it in [belief], got "
                     f"{{ {op} = {show(list(entry))} }}")
            if op == "value" and field in varied:
                fail(source, (*loc, field), "{ value = V } is refused for a field [vehicle] "
                     "varies (a grid axis or a distribution): the model error would differ "
                     "from car to car; give { relative = F } or { add = D }, got "
                     f"{{ value = {show(entry_json(entry))} }}")
        if loc[0] == "arms" and gridded:
            fail(source, loc, f"is refused while [belief] has grid axes ({', '.join(gridded)}): "
                 "at each of their points this arm's runs would repeat; give the arm a "
                 "condition of its own in [belief] instead, or drop its belief")
        _check_cars(campaign, belief, lambda field, loc=loc: (*loc, field), source)
    if campaign.sensitivity is not None:  # a screened belief is a relative factor
        for name, lo, hi in campaign.sensitivity.parameters:
            if name.startswith("belief."):
                field = name.partition(".")[2]
                _check_cars(campaign, ((field, ("relative", (lo, hi))),),
                            lambda _, name=name: ("sensitivity", "parameters", name), source)
    drawn = [(loc, k) for loc, belief in owners for k, (_, e) in belief
             if not isinstance(e, tuple) and not _constant(e)]
    given = ("[search]" if campaign.search is not None else
             "[estimate]" if campaign.estimate is not None else
             "[[fixed_sets]]" if campaign.fixed_sets else None)
    if drawn and given is not None:
        loc, field = drawn[0]
        fail(source, (*loc, field), f"a belief drawn per set is refused with {given}, whose "
             "sets give only the random parameters of [ice], [scenario], [vehicle], [other] "
             "and [loop]; give the belief as a number or a grid axis")


def _constant(entry: Any) -> bool:
    return not isinstance(entry, tuple) and entry.low == entry.high


def _check_cars(campaign: Campaign, belief: Belief, loc_of, source: str) -> None:
    """The believed car is a car at every end of the belief's and the true car's ranges
    (``loc_of(field)``: the location of a refusal)."""
    if not belief:
        return
    base = vehicle_params.preset(campaign.vehicle_preset)
    true_ends = [[(k, x) for x in axis_ends(v)] for k, v in campaign.vehicle]
    belief_ends = [[(k, (op, x)) for x in axis_ends(e)] for k, (op, e) in belief]
    for true_corner in itertools.product(*true_ends):
        try:
            car = base.replace(**dict(true_corner)).validate()
        except vehicle_params.VehicleParamError:
            continue  # the true car's own corners are the [vehicle] checks' part
        for corner in itertools.product(*belief_ends):
            try:
                belief_model.believed_car(car, dict(corner))
            except belief_model.BeliefError as err:
                field = err.field if err.field in dict(belief) else belief[0][0]
                fail(source, loc_of(field), f"{str(err).removeprefix(err.field + ': ')} (at "
                     f"{_corner_text(corner)}{' with the true ' if true_corner else ''}"
                     f"{_corner_text(true_corner)})")


def _corner_text(corner: tuple) -> str:
    return ", ".join(f"{k} {v[0]} {v[1]:g}" if isinstance(v, tuple) else f"{k} = {v:g}"
                     for k, v in corner)
