"""What a campaign spec's models cannot check field by field: the checks that join its sections
(arms and the controllers they name, [report], [sensitivity], [search] and [estimate] against
the arms, what [failure] needs of the scenario, the random parameters a search, an estimate or
the [[fixed_sets]] address, the scenario built at every corner of the varied ranges, the patches
on its road), the :class:`Campaign` of a validated spec, and the checks of import-path
controllers a launch makes.

Every refusal is :func:`~.spec_types.fail` at a location, worded like the models' errors
(:func:`drifteval.campaign.spec_models.translate`): ``<file>: <key>: <what is allowed>``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Iterator

from drifteval.campaign.spec_types import (LOOP_SEED, MAX_LOOP_SEED, MAX_SETS, MAX_TIME_S,
                                           MIN_CONTINUOUS_MASS, PATCH_PARAMETER, Arm, Campaign,
                                           Choice, Constant, EstimateSpec, Failure, Normal,
                                           PatchSpec, Search, Sensitivity, SpecError, Uniform,
                                           fail, loop_jitter, show)
from drifteval.campaign.spec_beliefs import beliefs_of, check_beliefs
from drifteval.scenario import friction, scenarios
from drifteval.scenario import loop as loop_config
from drifteval.vehicle import params as vehicle_params


def campaign_of(spec: Any, source: str, text: str, *, load_code: bool = True) -> Campaign:
    """The :class:`Campaign` of ``spec`` (a validated
    :class:`~drifteval.campaign.spec_models.CampaignSpec`), checking what joins its sections;
    ``load_code``: see :func:`sensitivity_of`. Its scenarios and controllers are checked by
    :func:`check_campaign`."""
    road = road_of(spec.road, source)
    road_file = road_file_of(spec.road, source)
    _check_exclusive(spec, source)
    ice, screening = spec.ice, spec.sensitivity is not None
    staged = spec.search is not None or spec.estimate is not None
    fixed = spec.fixed_sets or []
    given_sets = ice is not None and "sets" in ice.model_fields_set
    if given_sets and screening:
        fail(source, ("ice", "sets"), "is the number of design points of [sensitivity]: remove it")
    if given_sets and staged:
        fail(source, ("ice", "sets"), f"must not be given with [{_staged_section(spec)}]: its "
             "stages decide how many sets there are; remove it")
    if given_sets and fixed and ice.sets != len(fixed):
        fail(source, ("ice", "sets"), f"must equal the number of [[fixed_sets]], {len(fixed)}, "
             f"or be left out; got {ice.sets}")
    if ice is not None and not (screening or staged or fixed or given_sets):
        fail(source, ("ice", "sets"), "is required")
    patches = tuple(PatchSpec(p.axle, p.start_m, p.length_m, ice.mu if p.mu is None else p.mu,
                              p.side, p.e_m) for p in (ice.patches if ice else ()))
    scen = spec.scenario
    options = sorted((k, getattr(scen, k)) for k in scen.model_fields_set - {"kind", "base_mu"})
    # [loop]: "latency_s", "noise.<channel>" and "bias.<channel>" entries, and the jitter
    loop = [(k, v) for k, v in _given(spec.loop) if k == "latency_s"]
    for what in ("noise", "bias"):
        loop += [(f"{what}.{k}", v) for k, v in _given(getattr(spec.loop, what, None))]
    jitter = spec.loop.jitter_s if spec.loop else None
    vehicle = spec.vehicle
    controller_options = tuple(sorted((name, tuple(sorted(opts.items())))
                                      for name, opts in spec.controller.items()))
    names = tuple(spec.grid.controller)
    belief = beliefs_of(spec.belief) or ()
    arms = arms_of(spec.arms, names, dict(controller_options), source, belief=belief)
    for name, _ in controller_options:
        if not any(a.controller == name for a in arms):
            fail(source, ("controller", name), "sets options of a controller no arm uses; "
                 f"arms' controllers: {', '.join(sorted({a.controller for a in arms}))}")
    baseline = spec.report.baseline if spec.report else None
    if baseline is not None and baseline not in names:
        fail(source, ("report", "baseline"), f"must be one of the arms {', '.join(names)}, "
             f"got {baseline!r}")
    sensitivity = sensitivity_of(spec.sensitivity, arms, len(patches), scen.kind, source,
                                 load_code=load_code)
    sets = ice.sets if ice else 1
    if sensitivity is not None:
        sets = sensitivity.n_points
        if sets > MAX_SETS:
            fail(source, ("sensitivity",), f"makes {sets} design points, more than {MAX_SETS}")
    if staged:
        sets = 0  # the engine adds the points it chose (Campaign.with_points)
    elif fixed:
        sets = len(fixed)
    campaign = Campaign(
        name=spec.campaign.name, seed=spec.campaign.seed, kind=scen.kind,
        scenario_options=tuple(options), sets=sets, patches=patches, controllers=names,
        v_ref_mps=tuple(spec.grid.v_ref_mps), controller_options=controller_options,
        trace_every=spec.campaign.trace_every, description=spec.campaign.description,
        other=_given(spec.other), arms=arms, arm_tables=tuple(sorted(spec.arms)),
        vehicle_preset=vehicle.preset if vehicle else vehicle_params.DEFAULT_PRESET,
        vehicle=_given(vehicle, skip="preset"), belief=belief, loop=tuple(sorted(loop)),
        loop_jitter=jitter,
        base_mu=scen.base_mu, baseline=baseline, run_timeout_s=spec.campaign.run_timeout_s,
        sensitivity=sensitivity, road=road, road_file=road_file, source=source, text=text,
        failure=failure_of(spec.failure, scen.kind, spec.other is not None, source),
        search=search_of(spec.search, names, spec.campaign.seed, source),
        estimate=estimate_of(spec.estimate, names, spec.campaign.seed, source))
    if staged:
        check_sampled(campaign, spec, source)
    if fixed:
        campaign = dataclasses.replace(campaign, fixed_sets=fixed_sets_of(campaign, spec, source))
    check_beliefs(campaign, source)
    return campaign


def _given(table: Any, skip: str = "") -> tuple[tuple[str, Any], ...]:
    """The sorted (key, value) pairs a spec gave in ``table`` (a model; None: none)."""
    keys = table.model_fields_set - {skip} if table is not None else ()
    return tuple(sorted((k, getattr(table, k)) for k in keys))


def check_campaign(campaign: Campaign, *, check_controllers: bool, load_code: bool) -> None:
    """The scenarios of ``campaign`` build at every corner of its ranges and, with
    ``check_controllers``, its arms' controllers from their options (an import-path arm's only
    with ``load_code``)."""
    check_scenarios(campaign)
    if check_controllers:
        code = {name for name, _ in code_arms(campaign)}
        check_controllers_of(campaign, [a for a in campaign.arms
                                        if load_code or a.name not in code])


# -- sections that join others ----------------------------------------------------------------


def road_of(raw: dict | None, source: str):
    """[road]: a :class:`~drifteval.scenario.road.Road` (None without the section), built by
    :func:`~drifteval.scenario.road.road_from_table`; a ``knots_file`` is read relative to the
    spec's folder (:func:`road_file_of`), and the road's knots are what the campaign stores (its
    manifest holds them, so the folder needs no file beside it). Inside :func:`stored_road` (a
    results folder's spec read back) a ``knots_file`` is never read: the road is the one the
    manifest stored, wherever the command runs and whatever the file now holds."""
    if raw is None:
        return None
    from drifteval.scenario import road as road_module

    stored = _STORED_ROAD.get()
    try:
        if stored is not _NOT_A_FOLDER and "knots_file" in raw:
            return _road_of_manifest(stored, source)
        return road_module.road_from_table(raw, base=_spec_folder(source))
    except road_module.RoadError as err:
        loc = tuple(int(i) if i else name for name, i in
                    re.findall(r"([^.\[\]]+)|\[(\d+)\]", err.key))  # "segments[0].length_m"
        fail(source, ("road", *loc), str(err).removeprefix(f"{err.key}: "))


def road_file_of(raw: dict | None, source: str) -> str | None:
    """The file a [road] table's ``knots_file`` names, as a path from here (None: no file, or a
    results folder's spec read back, whose road is the manifest's)."""
    given = (raw or {}).get("knots_file")
    if not isinstance(given, str) or _STORED_ROAD.get() is not _NOT_A_FOLDER:
        return None
    return str(_spec_folder(source) / given)


def _spec_folder(source: str) -> Path:
    """Where a spec's relative paths start: the folder of its file, else the current one."""
    return Path(source).parent if Path(source).suffix == ".toml" else Path(".")


def _road_of_manifest(stored: Any, source: str):
    """The road a results folder's manifest stored (a :meth:`Road.to_dict`)."""
    from drifteval.scenario import road as road_module

    if not isinstance(stored, dict):
        fail(source, ("road", "knots_file"), "the manifest stores no road for it (its 'spec' has "
             "no [road] knots): the folder is damaged; restore its manifest.json")
    try:
        return road_module.Road(**stored)
    except (TypeError, road_module.RoadError) as err:
        fail(source, ("road", "knots_file"), f"the road the manifest stores for it does not "
             f"read ({err}): the folder is damaged; restore its manifest.json")


# The road a results folder's manifest stored, while its spec is read back (:func:`stored_road`).
_NOT_A_FOLDER = object()
_STORED_ROAD: ContextVar[Any] = ContextVar("drifteval_stored_road", default=_NOT_A_FOLDER)


@contextmanager
def stored_road(road: dict | None) -> Iterator[None]:
    """Inside, a spec is a results folder's: its ``[road] knots_file`` is not read, the road
    is ``road`` (a :meth:`Road.to_dict`, what the folder's manifest stored; None: it stored
    none, which is damage): a folder stands alone."""
    token = _STORED_ROAD.set(road)
    try:
        yield
    finally:
        _STORED_ROAD.reset(token)


def arms_of(tables: dict, names: tuple[str, ...], ctrl_opts: dict, source: str, *,
            belief: tuple = ()) -> tuple[Arm, ...]:
    """One :class:`Arm` per name of the grid: an ``[arms.X]`` table or a bare controller
    (``belief``: the campaign's, which an arm without its own has)."""
    from drifteval.control.registry import ControllerError, resolve, valid_name

    for name in tables:
        if name not in names:
            fail(source, ("arms", name), f"is not in [grid].controller ({', '.join(names)}): "
                 "list it there or remove it")
    arms = []
    for name in names:
        if name in tables:
            if not valid_name(name):
                fail(source, ("arms", name), "an arm name is letters, digits, '.', '_' and '-' "
                     f"(at most 64), got {name!r}")
            table = tables[name]
            loc = ("arms", name, "controller")
            arm = Arm(name, table.controller, tuple(sorted(table.options.items())),
                      table.description, beliefs_of(table.belief))
        else:
            loc, arm = ("grid", "controller"), Arm(name, name)
        try:
            resolve(arm.controller)
        except ControllerError as err:
            fail(source, loc, str(err))
        arms.append(arm)
    seen: dict[tuple, str] = {}
    for arm in arms:
        same = (arm.controller, tuple(sorted({**dict(ctrl_opts.get(arm.controller, ())),
                                             **dict(arm.options)}.items())),
                belief if arm.belief is None else arm.belief)
        if same in seen:
            fail(source, ("grid", "controller"), f"arms {seen[same]!r} and {arm.name!r} are the "
                 f"same controller {arm.controller!r} with the same options and beliefs: they "
                 "would be the same runs")
        seen[same] = arm.name
    return tuple(arms)


def sensitivity_of(raw: Any, arms: tuple[Arm, ...], n_patches: int, kind: str, source: str, *,
                   load_code: bool = True) -> Sensitivity | None:
    """[sensitivity]: its parameter ranges (``[low, high]`` pairs, checked by the model), each
    inside what the parameter allows (a car field's bounds, an option's declaration, a
    friction's). ``load_code`` False: the range of an option of an import-path arm is taken as
    given (its declaration is code: :func:`check_code` checks it at the launch)."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import resolve

    if raw is None:
        return None
    arm_by_name = {a.name: a for a in arms}
    out = []
    for name, (lo, hi) in raw.parameters.items():
        loc = ("sensitivity", "parameters", name)
        shown = show([lo, hi])
        head, _, tail = name.partition(".")
        try:
            if head == "vehicle":
                for end in (lo, hi):
                    vehicle_params.check_field(tail, end)
            elif head == "belief":  # a relative factor on the true car's field
                if tail not in vehicle_params.FIELDS:
                    fail(source, loc, "belief.<field> must name a vehicle field; allowed: "
                         f"{', '.join(vehicle_params.FIELDS)}")
                if not lo > 0.0:
                    fail(source, loc, f"a belief is a relative factor here, > 0, got {shown}")
            elif head == "scenario" and tail == "base_mu":
                _mu_range(source, loc, lo, hi)
            elif head == "ice":
                m = PATCH_PARAMETER.fullmatch(name)
                if not m or int(m.group(1)) >= n_patches:
                    fail(source, loc, "must be ice.patches[j].start_m|length_m|mu with "
                         f"j < {n_patches}")
                if m.group(2) == "mu":
                    _mu_range(source, loc, lo, hi)
                elif lo < 0.0 or (m.group(2) == "length_m" and lo <= 0.0):
                    fail(source, loc, f"must be >= 0 m (length > 0), got {shown}")
            elif head == "loop":
                _loop_range(source, loc, tail, lo, hi, shown)
            elif head == "other":
                if kind != "s3":
                    fail(source, loc, "other.* parameters need kind s3")
                fields = [f.name for f in dataclasses.fields(scenarios.OtherVehicle)]
                if tail not in fields:
                    fail(source, loc, f"unknown oncoming-car field; allowed: {', '.join(fields)}")
            elif head in arm_by_name:
                if load_code or not resolve(arm_by_name[head].controller).is_import_path:
                    check_option_range(source, loc, arm_by_name[head], tail, lo, hi)
            else:
                fail(source, loc, "must be vehicle.<field>, belief.<field>, <arm>.<option>, "
                     "scenario.base_mu, "
                     "ice.patches[j].<field>, loop.<field> or other.<field>; arms: "
                     f"{', '.join(arm_by_name)}")
        except (vehicle_params.VehicleParamError, OptionError) as err:
            fail(source, loc, f"range {shown} leaves what is allowed: {err}")
        out.append((name, lo, hi))
    return Sensitivity(raw.method, raw.trajectories, raw.levels, tuple(out))


def _mu_range(source: str, loc: tuple, lo: float, hi: float) -> None:
    if not (lo > 0.0 and hi <= friction.MAX_MU):
        fail(source, loc, f"must be in (0, {friction.MAX_MU:g}] over its whole support, "
             f"got {show({'uniform': [lo, hi]})}")


def _loop_range(source: str, loc: tuple, tail: str, lo: float, hi: float, shown: str) -> None:
    what, _, channel = tail.partition(".")
    if tail == "latency_s":
        try:
            loop_config.check_drawn_latency(tail, lo, hi, shown)
        except loop_config.LoopError as err:
            fail(source, loc, str(err).removeprefix(f"{tail} "))
    elif what in ("noise", "bias") and channel:
        for end in (lo, hi):
            try:
                loop_config.check_channel(tail, channel, end, noise=what == "noise")
            except loop_config.LoopError as err:
                fail(source, loc, str(err).removeprefix(f"{tail}: ").removeprefix(f"{tail} "))
    else:
        fail(source, loc, "must be loop.latency_s, loop.noise.<channel> or loop.bias.<channel>; "
             f"channels: {', '.join(loop_config.CHANNELS)}")


def check_option_range(source: str, loc: tuple, arm: Arm, option: str, lo: float,
                       hi: float) -> None:
    """A [sensitivity] range ``[lo, hi]`` of ``option`` of ``arm`` is of a numeric option its
    controller declares, both ends allowed."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, resolve

    try:
        declared = {o.name: o for o in resolve(arm.controller).options}
    except ControllerError as err:
        fail(source, loc, str(err))
    if option not in declared or declared[option].kind not in ("float", "int"):
        numeric = [n for n, o in declared.items() if o.kind in ("float", "int")]
        fail(source, loc, f"unknown numeric option of arm {arm.name!r}; allowed: "
             f"{', '.join(numeric)}")
    try:
        for end in (lo, hi):
            declared[option].check(float(end) if declared[option].kind == "float" else end)
    except OptionError as err:
        fail(source, loc, f"range {show([lo, hi])} leaves what is allowed: {err}")


def _screened_arm(name: str, arms: tuple[str, ...]) -> str | None:
    """The arm a [sensitivity] parameter ``name`` screens an option of (None: another kind of
    parameter), in the order :func:`sensitivity_of` reads the names."""
    head, _, tail = name.partition(".")
    if head in ("vehicle", "ice", "loop", "other") or (head == "scenario" and tail == "base_mu"):
        return None
    return head if head in arms else None


def other_extremes(campaign: Campaign) -> list[dict[str, float]]:
    """Every corner of the [other] ranges (each field at its low or high end), so that joint
    constraints (e.g. S3's ice start and length together) are checked over the whole box."""
    return _corners(campaign.other)


def _corners(section: tuple[tuple[str, Any], ...]) -> list[dict[str, float]]:
    ends = [(k, sorted({min(x), max(x)}) if isinstance(x, tuple) else sorted({x.low, x.high}))
            for k, x in section]
    if not ends:
        return [{}]
    return [dict(zip([k for k, _ in ends], combo))
            for combo in itertools.product(*[e for _, e in ends])]


# -- how the sets are chosen: [failure], [search], [estimate], [[fixed_sets]] ----------------


DEFAULT_BATCH = 8  # [search] points per round
DEFAULT_STAGE_RUNS = 500  # [estimate] runs_per_stage
RANDOM_SECTIONS = ("[ice] patches (start_m, length_m, mu) or [ice] mu, [scenario] base_mu, "
                   "[vehicle], [other], [loop] latency_s, [loop.noise] or [loop.bias]")


def _staged_section(spec: Any) -> str:
    return "search" if spec.search is not None else "estimate"


def _check_exclusive(spec: Any, source: str) -> None:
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


# -- the scenarios and controllers of a campaign ----------------------------------------------


def check_scenarios(campaign: Campaign) -> None:
    """Build scenarios at every corner of the varied ranges: what Scenario rejects (e.g.
    ``s0_m + distance_m`` beyond the road, S3's ice off the road for some start and length, a
    car whose body is shorter than its wheelbase) becomes a spec error here, not a failed run."""
    from drifteval.scenario.scenarios import ScenarioError

    source = campaign.source
    base = vehicle_params.preset(campaign.vehicle_preset)
    mus = (None,) if campaign.base_mu is None else (campaign.base_mu.low, campaign.base_mu.high)
    for speed in campaign.v_ref_mps:
        for mu in mus:
            extra = {} if mu is None else {"base_mu": mu}
            try:
                scen = scenarios.make_scenario(campaign.kind, speed, patches=(),
                                               **campaign.scenario_kwargs(**extra))
            except ScenarioError as err:
                text = str(err)
                prefix = f"scenario {err.field} "
                text = text.removeprefix(prefix if text.startswith(prefix) else "scenario ")
                fail(source, ("scenario", *err.field.split(".")), text)
        if scen.max_time_s is None and scen.time_limit_s > MAX_TIME_S:
            fail(source, ("scenario", "max_time_s"), f"is not given, so a run at v_ref_mps = "
                 f"{speed:g} would last up to max(60 s, 4 distance_m / v_ref_mps) = "
                 f"{scen.time_limit_s:g} s, more than a run may ({MAX_TIME_S:g} s of simulated "
                 f"time): give max_time_s <= {MAX_TIME_S:g}")
        _check_loop_delay(campaign, scen)
        for other in other_extremes(campaign) if campaign.other else ():
            try:
                scenarios.make_scenario(campaign.kind, speed, patches=(),
                                        **campaign.scenario_kwargs(other=other))
            except ScenarioError as err:
                loc = tuple(err.field.split(".")) if "." in err.field else ("other",)
                fail(source, loc, f"{err} (with {show(other)})")
    for corner in _corners(campaign.vehicle):
        try:
            base.replace(**corner).validate()
        except vehicle_params.VehicleParamError as err:
            fail(source, ("vehicle", err.field), f"{err} (with {show(corner)})")
    _check_patches(campaign, scen.road)


def _check_loop_delay(campaign: Campaign, scen) -> None:
    """The longest delay of a command (the highest latency a run gets, rounded to the plant
    step, plus the jitter's) is shorter than the run ``scen``, as every run's Scenario
    requires."""
    latency = dict(campaign.loop).get("latency_s")
    design = {n: hi for n, _, hi in (campaign.sensitivity.parameters
                                     if campaign.sensitivity else ())}
    highest = (0.0 if latency is None else max(latency) if isinstance(latency, tuple) else
               latency.value if isinstance(latency, Constant) else
               loop_config.round_latency(latency.high))
    if "loop.latency_s" in design:
        highest = max(highest, loop_config.round_latency(design["loop.latency_s"]))
    jitter = 0.0 if campaign.loop_jitter is None else loop_jitter(campaign.loop_jitter).support[1]
    if highest + jitter < scen.time_limit_s:
        return
    key = ("sensitivity", "parameters", "loop.latency_s") if "loop.latency_s" in design else (
        ("loop", "latency_s") if latency is not None else ("loop", "jitter_s"))
    fail(campaign.source, key, f"can delay a command by {highest + jitter:g} s, not shorter "
         f"than the run's time limit {scen.time_limit_s:g} s at v_ref_mps = "
         f"{scen.v_ref_mps:g} ([scenario] max_time_s): a command must act before the run ends")


def _check_patches(campaign: Campaign, road) -> None:
    """Every draw of every patch (a [sensitivity] range in place of the patch's own) lies on
    ``road``."""
    source = campaign.source
    design = {n: (lo, hi) for n, lo, hi in (campaign.sensitivity.parameters
                                            if campaign.sensitivity else ())}
    for j, p in enumerate(campaign.patches):
        loc = ("ice", "patches", j)
        for field in ("start_m", "length_m"):
            if f"ice.patches[{j}].{field}" in design:
                p = dataclasses.replace(p, **{field: Uniform(*design[f"ice.patches[{j}].{field}"])})
        if p.start_m.low < 0.0:
            fail(source, (*loc, "start_m"), f"must be >= 0 m (the road runs from 0 to "
                 f"{road.length_m:g} m), got {show(p.start_m.to_json())}")
        end = p.start_m.high + p.length_m.high
        if end > road.length_m:
            fail(source, loc, f"can end at s = {end:g} m, beyond the road (s from 0 to "
                 f"{road.length_m:g} m): start_m + length_m must be <= {road.length_m:g}")
        if p.e_m is not None and not (road.right_edge_m <= p.e_m[0].low
                                      and p.e_m[1].high <= road.left_edge_m):
            fail(source, (*loc, "e_m"), f"can reach e = {p.e_m[0].low:g} .. "
                 f"{p.e_m[1].high:g} m, beyond the road (its edges are e = "
                 f"{road.right_edge_m:g} and {road.left_edge_m:g} m)")


def check_controllers_of(campaign: Campaign, arms: list[Arm] | None = None) -> None:
    """Each arm's (of ``arms``, default all) options pass its controller's declaration, and its
    factory builds a controller from them (the MPC's only builds an options object here)."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, make_controller

    arms = campaign.arms if arms is None else arms
    if not arms:
        return
    source = campaign.source
    scen = scenarios.make_scenario(campaign.kind, campaign.v_ref_mps[0], patches=(),
                                   **campaign.scenario_kwargs())
    for arm in arms:
        where = (("arms", arm.name, "options") if arm.name in campaign.arm_tables
                 else ("controller", arm.controller))
        try:
            make_controller(arm.controller, scen, **campaign.options_for(arm.name))
        except OptionError as err:
            fail(source, (*where, err.option), str(err).removeprefix(f"{err.option}: "))
        except ControllerError as err:
            if campaign.options_for(arm.name):
                fail(source, where, str(err))
            raise SpecError(source, f"arm {arm.name!r}", str(err)) from None  # no options
        except (TypeError, ValueError) as err:
            fail(source, where, f"rejected by the {arm.controller} factory: {err}")


def controller_option_names(name: str) -> tuple[str, ...]:
    """Declared option names of a controller (built-in or plugin); () if it cannot load."""
    from drifteval.control.registry import ControllerError, resolve

    try:
        return tuple(o.name for o in resolve(name).options)
    except ControllerError:
        return ()


# -- controllers that are code ----------------------------------------------------------------


def code_arms(campaign: Campaign) -> tuple[tuple[str, str], ...]:
    """``(arm, import path)`` of each arm whose controller is an import path: code, imported
    only by a launch."""
    return _import_paths((a.name, a.controller) for a in campaign.arms)


def code_arms_of_spec(spec: dict[str, Any] | None) -> tuple[tuple[str, str], ...]:
    """:func:`code_arms` of a normalised spec (:meth:`Campaign.to_dict`, a manifest's ``spec``
    or the manifest itself), read without parsing it again."""
    spec = (spec or {}).get("spec", spec) or {}
    tables = spec.get("arms") or {}
    pairs = []
    for name in (spec.get("grid") or {}).get("controller") or []:
        table = tables.get(name)
        ref = table.get("controller") if isinstance(table, dict) else name
        pairs.append((str(name), ref))
    return _import_paths(pairs)


def _import_paths(pairs) -> tuple[tuple[str, str], ...]:
    from drifteval.control.registry import ControllerError, resolve

    out = []
    for name, ref in pairs:
        try:
            if resolve(ref).is_import_path:
                out.append((name, ref))
        except ControllerError:
            pass  # not a controller at all: the spec's checks say so
    return tuple(out)


def code_note(arms: tuple[tuple[str, str], ...], *, listing: bool = False) -> str | None:
    """The one line a command that reads a spec or a folder without launching prints for the
    import-path ``arms`` (:func:`code_arms`), None without any; ``listing``: for the dry run's
    list of runs, which orders their runs as if their ``relative_cost`` were 1."""
    if not arms:
        return None
    refs = ", ".join(repr(r) for r in dict.fromkeys(r for _, r in arms))
    names = ", ".join(repr(a) for a, _ in arms)
    one = len(arms) == 1
    text = (f"note: {'arm' if one else 'arms'} {names} {'names' if one else 'name'} the import "
            f"path{'' if refs.count(',') == 0 else 's'} {refs}; {'it is' if one else 'they are'} "
            f"code and {'is' if one else 'are'} imported only when runs are launched, where "
            f"{'its' if one else 'their'} options are checked")
    if listing:
        text += (f"; this list orders {'its' if one else 'their'} runs as if the factory's "
                 "relative_cost were 1 (the launch may order them otherwise; the run ids are the "
                 "same)")
    return text


def import_line(arms: tuple[tuple[str, str], ...]) -> str | None:
    """The one line a launch prints before it imports the modules of the import-path ``arms``
    (:func:`code_arms`); None without any."""
    if not arms:
        return None
    modules: dict[str, list[str]] = {}
    for name, ref in arms:
        modules.setdefault(ref.partition(":")[0], []).append(name)
    listed = ", ".join(f"{m} (arm{'s' if len(a) > 1 else ''} {', '.join(a)})"
                       for m, a in modules.items())
    return f"importing the controller code the spec names: {listed}"


def check_code(campaign: Campaign) -> tuple[tuple[str, str], ...]:
    """Import the modules of the campaign's import-path arms and check those arms as
    :func:`~drifteval.campaign.spec.parse_campaign` with ``check_controllers="all"`` does: their
    [sensitivity] ranges against the options their factories declare, and each factory
    building a controller from the arm's options (:class:`SpecError` otherwise). A launch calls
    it before any run of a spec parsed with ``"installed"`` (or read back from a folder);
    returns :func:`code_arms`."""
    arms = code_arms(campaign)
    if not arms:
        return arms
    names = tuple(name for name, _ in arms)
    for name, lo, hi in campaign.sensitivity.parameters if campaign.sensitivity else ():
        arm = _screened_arm(name, names)
        if arm is not None:
            check_option_range(campaign.source, ("sensitivity", "parameters", name),
                               campaign.arm(arm), name.partition(".")[2], lo, hi)
    check_controllers_of(campaign, [campaign.arm(name) for name in names])
    return arms
