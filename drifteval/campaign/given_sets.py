"""The sets of a campaign whose values are given rather than drawn: a [sensitivity] design
point (:func:`design`, SALib's Morris trajectories), a search's or an estimate's point
(``campaign.points``, with the speed, grid point and arms it is run at: :func:`point_scope`)
or a ``[[fixed_sets]]`` entry (with its own noise seed: :func:`set_loop_seed`).
:func:`apply_design` splits such values into what each part of a run's scenario and each arm's
options take; :mod:`drifteval.campaign.expand` puts them in place of the set's draws.

A fixed set's ``loop.seed`` is :data:`LOOP_SEED` (the spec's name for it).
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple

import numpy as np

from drifteval.campaign.spec import LOOP_SEED, PATCH_PARAMETER, PATCH_SIDE, Campaign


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
                   "bounds": [[lo, hi] for _, lo, hi in sens.parameters]}
        _DESIGNS[key] = morris.sample(problem, N=sens.trajectories, num_levels=sens.levels,
                                      seed=campaign.seed % 2**32)
    return _DESIGNS[key]


def design_point(campaign: Campaign, i: int) -> dict[str, float | str]:
    """The values set ``i`` is given instead of its draws ({} for a set that keeps them): a
    [sensitivity] design point, a search's or an estimate's point (``campaign.points``) or a
    fixed set (``[[fixed_sets]]``, its ``loop.seed`` apart: :func:`set_loop_seed`)."""
    if campaign.points:
        return dict(campaign.points[i]["values"])
    if campaign.fixed_sets:
        return {k: v for k, v in campaign.fixed_sets[i] if k != LOOP_SEED}
    if campaign.sensitivity is None:
        return {}
    row = design(campaign)[i]
    return {name: float(x) for (name, _, _), x in zip(campaign.sensitivity.parameters, row)}


def set_loop_seed(campaign: Campaign, i: int, drawn: int) -> int:
    """The loop's noise seed of set ``i``: a fixed set's own ``loop.seed``, else ``drawn``."""
    if campaign.fixed_sets:
        return int(dict(campaign.fixed_sets[i]).get(LOOP_SEED, drawn))
    return drawn


class PointScope(NamedTuple):
    """Which runs of a point's set there are: a search's or an estimate's point is run at one
    speed and [loop] grid point, by some arms (its stage's)."""

    v_ref_mps: float
    grid_point: str
    arms: frozenset[str]


def point_scope(campaign: Campaign, i: int) -> PointScope | None:
    """The scope of set ``i`` (None: every speed, grid point and arm, as any other set)."""
    if not campaign.points:
        return None
    point = campaign.points[i]
    return PointScope(float(point["v_ref_mps"]), point["grid_point"], frozenset(point["arms"]))


def sample_json(campaign: Campaign, i: int) -> str:
    """An estimate's point's sample columns as JSON ("" for any other set)."""
    if not campaign.points or "stage" not in campaign.points[i]:
        return ""
    point = campaign.points[i]
    return json.dumps({"sample_stage": int(point["stage"]), "sample_log_p": point["log_p"],
                       "sample_log_q": point["log_q"]}, sort_keys=True)


def apply_design(point: dict[str, float], patches: list[dict[str, Any]],
                  option_kinds: dict[str, dict[str, str]], options):
    """Split a design point into car fields, base_mu, patches, other-car fields, [loop] values,
    per-arm options (integer options rounded; ``option_kinds``: arm -> option -> declared
    kind) and belief factors."""
    car, other, loop, base_mu, patches, options = {}, {}, {}, None, [dict(p) for p in patches], {
        k: dict(v) for k, v in options.items()}
    belief = {}
    for name, value in point.items():
        head, _, tail = name.partition(".")
        if head == "vehicle":
            car[tail] = value
        elif head == "belief":
            belief[tail] = value
        elif head == "loop":
            loop[tail] = value
        elif head == "other":
            other[tail] = value
        elif head == "scenario":
            base_mu = value
        elif head == "ice" and PATCH_SIDE.fullmatch(name):  # a side of a Choice
            patches[int(PATCH_SIDE.fullmatch(name).group(1))]["side"] = str(value)
        elif head == "ice":
            j, field = PATCH_PARAMETER.fullmatch(name).groups()
            patches[int(j)][field] = float(value)
        elif head in options:  # an option of an arm
            kind = option_kinds[head].get(tail)
            options[head][tail] = int(round(value)) if kind == "int" else value
    return car, other, loop, base_mu, tuple(patches), options, belief


def option_kinds(campaign: Campaign, *, load_code: bool = True) -> dict[str, dict[str, str]]:
    """Declared kind of every option, per arm (read once per expansion, not per set); ``{}``
    for an arm the design does not screen. ``load_code`` False: an import-path arm whose options
    the design screens raises :class:`~drifteval.control.registry.CodeNotLoaded` (its integer
    options are rounded, which changes the run ids, and only its code declares which they are)."""
    from drifteval.control.registry import CodeNotLoaded, resolve

    if campaign.sensitivity is None:
        return {}
    screened = {n.partition(".")[0] for n, _, _ in campaign.sensitivity.parameters}
    kinds = {}
    for a in campaign.arms:
        info = resolve(a.controller)
        if a.name not in screened:
            kinds[a.name] = {}
        elif info.is_import_path and not load_code:
            raise CodeNotLoaded(
                f"[sensitivity] screens options of arm {a.name!r}, whose run ids depend on the "
                f"kinds its controller declares; it names the import path {a.controller!r}, "
                "code imported only when runs are launched (drifteval run or resume)")
        else:
            kinds[a.name] = {o.name: o.kind for o in info.options}
    return kinds
