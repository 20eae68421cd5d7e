"""How a campaign spec's sets are chosen, and the checks of the sections that choose them:
[failure] (what a failure is, which a search or an estimate looks for), [search], [estimate]
and [[fixed_sets]], each against the arms and the random parameters it addresses
(:meth:`~.types.Campaign.random_parameters`); at most one of them, or [sensitivity], per spec.

Every refusal is :func:`~.types.fail` at a location, as in :mod:`.checks`.
"""

from __future__ import annotations

import math
from typing import Any

from drifteval.campaign.spec.types import (LOOP_SEED, MAX_LOOP_SEED, MIN_CONTINUOUS_MASS,
                                           PATCH_PARAMETER, Campaign, Choice, Constant,
                                           EstimateSpec, Failure, Normal, Search, Uniform, fail,
                                           show)


DEFAULT_BATCH = 8  # [search] points per round
DEFAULT_STAGE_RUNS = 500  # [estimate] runs_per_stage
RANDOM_SECTIONS = ("[ice] patches (start_m, length_m, mu) or [ice] mu, [scenario] base_mu, "
                   "[vehicle], [other], [loop] latency_s, [loop.noise] or [loop.bias]")


def staged_section(spec: Any) -> str:
    """The section, ``search`` or ``estimate``, whose stages decide the sets of ``spec``."""
    return "search" if spec.search is not None else "estimate"


def check_exclusive(spec: Any, source: str) -> None:
    """At most one way of choosing the sets: [sensitivity], [search], [estimate] or
    [[fixed_sets]] (or none: random sets)."""
    given = [name for name in ("sensitivity", "search", "estimate", "fixed_sets")
             if getattr(spec, name) is not None]
    if len(given) < 2:
        return
    first, second = given[:2]
    what = {"sensitivity": "[sensitivity] (a screening design)",
            "search": "[search] (a falsification)", "estimate": "[estimate] (a rare-event "
            "estimate)", "fixed_sets": "[[fixed_sets]] (given sets)"}
    header = "[[fixed_sets]]" if first == "fixed_sets" else f"[{first}]"
    fail(source, (second,), f"cannot be given with {header}: each decides the sets of the "
         f"campaign; give either {what[first]} or {what[second]}")


def failure_of(raw: Any, kind: str, has_other: bool, source: str) -> Failure:
    """[failure]: its events (``collided`` only where there is another car to collide with)
    and the sideslip limit of ``spun``."""
    if raw is None:
        return Failure()
    events = tuple(raw.event)
    if "collided" in events and kind != "s3" and not has_other:
        fail(source, ("failure", "event"), f"'collided' needs an oncoming car (kind = \"s3\" or "
             f"an [other] section), got kind {kind!r} without [other]")
    return Failure(events, float(raw.spin_limit_deg))


def _one_arm(source: str, loc: tuple, given: str | None, names: tuple[str, ...]) -> str:
    if given is None:
        return names[0]
    if given not in names:
        fail(source, loc, f"must be one of the arms {', '.join(names)}, got {given!r}")
    return given


def search_of(raw: Any, names: tuple[str, ...], seed: int, source: str) -> Search | None:
    """[search]: its arm (default the grid's first), its batch (default 8, at most ``runs``)
    and its seed (default the campaign's)."""
    if raw is None:
        return None
    arm = _one_arm(source, ("search", "arm"), raw.arm, names)
    batch = min(DEFAULT_BATCH, raw.runs) if raw.batch is None else raw.batch
    if batch > raw.runs:
        fail(source, ("search", "batch"), f"must be at most runs ({raw.runs}): a round asks "
             f"no more points than the search makes, got {batch}")
    return Search(arm, raw.method, raw.runs, batch, seed if raw.seed is None else raw.seed)


def estimate_of(raw: Any, names: tuple[str, ...], seed: int,
                source: str) -> EstimateSpec | None:
    """[estimate]: its driving arm (default the grid's first) and the arms that run on its
    draws (default all; the driving arm first, then grid order), a stage no larger than
    ``max_runs``."""
    if raw is None:
        return None
    arm = _one_arm(source, ("estimate", "arm"), raw.arm, names)
    given = names if raw.arms is None else tuple(raw.arms)
    unknown = [a for a in given if a not in names]
    if unknown:
        fail(source, ("estimate", "arms"), f"must be arms of [grid].controller "
             f"({', '.join(names)}), got {unknown[0]!r}")
    if arm not in given:
        fail(source, ("estimate", "arms"), f"must include the driving arm {arm!r} ([estimate] "
             f"arm{'' if raw.arm else ', by default the first arm of the grid'}), got "
             f"{show(list(given))}")
    arms = (arm, *(a for a in names if a in given and a != arm))
    stage = (min(DEFAULT_STAGE_RUNS, raw.max_runs) if raw.runs_per_stage is None
             else raw.runs_per_stage)
    if stage > raw.max_runs:
        fail(source, ("estimate", "runs_per_stage"), f"must be at most max_runs "
             f"({raw.max_runs}), got {stage}")
    return EstimateSpec(arm, arms, raw.method, stage, float(raw.elite_fraction),
                        float(raw.target_rel_halfwidth), raw.max_runs,
                        seed if raw.seed is None else raw.seed)


def parameter_location(name: str, spec: Any) -> tuple:
    """Where in the spec the random parameter ``name`` (:meth:`Campaign.random_parameters`)
    was written: a patch's ``mu`` from [ice] mu is ``("ice", "mu")``."""
    m = PATCH_PARAMETER.fullmatch(name)
    if m:
        j, field = int(m.group(1)), m.group(2)
        if field == "mu" and spec.ice.patches[j].mu is None:
            return ("ice", "mu")
        return ("ice", "patches", j, field)
    return tuple(name.split("."))


def check_sampled(campaign: Campaign, spec: Any, source: str) -> None:
    """What a [search] or an [estimate] samples: at least one random parameter, each with a
    density, and no patch whose band is drawn (a drawn side is a categorical parameter)."""
    section = "search" if campaign.search is not None else "estimate"
    params = campaign.random_parameters()
    if not params:
        fail(source, (section,), f"has no random parameter to {section} over: give a "
             f"distribution ({{ uniform = [low, high] }} or {{ normal = [mean, sd], clip = "
             f"[low, high] }}) in {RANDOM_SECTIONS}")
    for name, dist in params:
        problem = density_problem(dist)
        if problem:
            fail(source, parameter_location(name, spec), f"has no density to {section} over "
                 f"({name}): {problem}, got {show(dist.to_json())}")
    for j, p in enumerate(campaign.patches):
        if p.e_m is not None:
            fail(source, ("ice", "patches", j, "e_m"), f"a band cannot be searched or estimated "
                 f"over yet ([{section}]): give one side (full, left or right), got "
                 f"{show([d.to_json() for d in p.e_m])}")


def density_problem(dist: Any) -> str | None:
    """Why ``dist`` (a Uniform or a Normal) has no density to sample or weigh, or None."""
    if isinstance(dist, Uniform) and not dist.low < dist.high:
        return "a uniform needs low < high (a point is a constant: write the number)"
    if isinstance(dist, Normal):
        if not dist.sd > 0.0:
            return "a normal needs sd > 0 (sd 0 is a constant: write the number)"
        if not dist.low < dist.high:
            return "its clip needs low < high (a point is a constant: write the number)"
        inside = _continuous_mass(dist)
        if inside < MIN_CONTINUOUS_MASS:
            return (f"{inside:.1e} of its mass lies inside its clip, all the rest on a bound "
                    f"(at least {MIN_CONTINUOUS_MASS:g} must lie inside: move the mean or "
                    "widen the clip)")
    return None


def _continuous_mass(dist: Normal) -> float:
    """Phi(b) - Phi(a) of the clip's standardised ends, on the side of the mean the clip lies
    on, so a far tail does not cancel to 0 before it must."""
    a, b = (dist.low - dist.mean) / dist.sd, (dist.high - dist.mean) / dist.sd
    if a > 0.0:  # Phi(-a) - Phi(-b)
        return 0.5 * (math.erfc(a / math.sqrt(2.0)) - math.erfc(b / math.sqrt(2.0)))
    return 0.5 * (math.erfc(-b / math.sqrt(2.0)) - math.erfc(-a / math.sqrt(2.0)))


def fixed_sets_of(campaign: Campaign, spec: Any, source: str
                  ) -> tuple[tuple[tuple[str, float], ...], ...]:
    """[[fixed_sets]]: each set gives every random parameter a value inside its distribution's
    support (a drawn side one of its choice's sides), and (with a [loop]) may give its noise
    seed ``loop.seed``; no patch's band may be drawn (a set could not give it)."""
    params = dict(campaign.random_parameters())
    allowed = [*params, *([LOOP_SEED] if campaign.has_loop else [])]
    for j, p in enumerate(campaign.patches):
        if p.e_m is not None and not all(isinstance(d, Constant) for d in p.e_m):
            fail(source, ("ice", "patches", j, "e_m"), "a band drawn per set cannot be given by "
                 "[[fixed_sets]] yet: give its ends as numbers, got "
                 f"{show([d.to_json() for d in p.e_m])}")
    out = []
    for k, values in enumerate(spec.fixed_sets):
        for name, value in values.items():
            loc = ("fixed_sets", k, name)
            if name == LOOP_SEED:
                if not campaign.has_loop:
                    fail(source, loc, "needs a [loop] section: it is the noise and jitter seed "
                         "of the set's runs")
                if not (isinstance(value, int) and 0 <= value <= MAX_LOOP_SEED):
                    fail(source, loc, f"must be an integer in [0, {MAX_LOOP_SEED}], got "
                         f"{show(value)}")
            elif name not in params:
                fail(source, loc, "is not a random parameter of the spec; allowed: "
                     f"{', '.join(allowed) if allowed else 'none (the spec draws nothing)'}")
            elif isinstance(params[name], Choice):
                if value not in params[name].values:
                    fail(source, loc, f"must be one of the sides of its choice "
                         f"{show(params[name].to_json())}, got {show(value)}")
            elif isinstance(value, str):
                fail(source, loc, f"must be a finite number, got {show(value)}")
            elif not params[name].low <= value <= params[name].high:
                dist = params[name]
                fail(source, loc, f"must be inside the support [{dist.low:g}, {dist.high:g}] of "
                     f"its distribution {show(dist.to_json())}, got {show(value)}")
        missing = [name for name in params if name not in values]
        if missing:
            fail(source, ("fixed_sets", k), "must give every random parameter of the spec; "
                 f"missing: {', '.join(missing)}")
        out.append(tuple(sorted((name, value if name == LOOP_SEED or isinstance(value, str)
                                 else float(value)) for name, value in values.items())))
    return tuple(out)
